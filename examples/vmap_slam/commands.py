"""``vmap-slam mesh``, ``render`` and ``eval``: what can be done with a finished run folder."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

import batchfield as bf
from batchfield.io import FolderLock

from .data import ReplicaReader
from .evaluate import (
    evaluate,
    format_observed,
    format_table,
    format_view_table,
    frame_views,
    load_ground_truth,
    load_reconstruction,
    novel_view_metrics,
)
from .outputs import palette, save_view
from .recompose import load_edit
from .resume import data_from, load_run
from .run_folder import LOCK, check_committed
from .sources import open_reader, parse_device
from .trajectory import trajectory_errors
from .writers import ground_truth_ids, replace_folder, write_meshes

if TYPE_CHECKING:
    from .args import EvalArgs, MeshArgs, RenderArgs

log = logging.getLogger("vmap_slam")


def mesh(args: MeshArgs) -> dict:
    """Write meshes of a run's map (optionally recomposed); returns ``{object id: vertices}``.

    The default folder (``RUN/meshes``) is replaced only once every mesh is written, holding the
    run folder's lock (a run in progress there makes this fail at once, naming it)."""
    mapper, _ = load_run(args.run, parse_device(args.device))
    if args.voxel is not None:
        mapper.cfg = dataclasses.replace(mapper.cfg, mesh_voxel=args.voxel)
    if args.box_scale is not None:
        mapper.cfg = dataclasses.replace(mapper.cfg, mesh_box_scale=args.box_scale)
    if args.cavities is not None:
        mapper.cfg = dataclasses.replace(mapper.cfg, mesh_cavities=args.cavities)
    if args.keep_near is not None:
        mapper.cfg = dataclasses.replace(mapper.cfg, mesh_keep_near=args.keep_near)
    if args.free_space is not None:
        mapper.cfg = dataclasses.replace(mapper.cfg, mesh_free_space=args.free_space)
    edit = load_edit(args.transforms, mapper)
    if args.out is None:  # into the run folder: not while a run holds it
        out = Path(args.run) / "meshes"
        with FolderLock(args.run, what="run folder", name=LOCK):
            meshes = replace_folder(out, lambda tmp: write_meshes(mapper, tmp, edit))
    else:
        out = Path(args.out)
        meshes = write_meshes(mapper, out, edit)
    log.info("wrote %d object meshes to %s", sum(not m.is_empty for m in meshes.values()), out)
    return {i: len(m.vertices) for i, m in meshes.items()}


def render(args: RenderArgs) -> list[Path]:
    """Render a run's map at sequence poses or a given pose; returns the written PNGs."""
    mapper, saved_run = load_run(args.run, parse_device(args.device))
    edit = load_edit(args.transforms, mapper)
    reader, _ = open_reader(data_from(saved_run))
    camera = reader.camera.scaled(args.scale) if args.scale != 1.0 else reader.camera
    out = Path(args.out) if args.out is not None else Path(args.run) / "renders_custom"
    if args.pose is not None:
        poses = [("pose", read_pose(args.pose))]
    else:
        n = saved_run["frames"]
        picks = args.frames or np.linspace(0, n - 1, 3).round().astype(int).tolist()
        for i in picks:
            if not 0 <= i < len(reader):
                raise ValueError(
                    f"--frames: frame {i} is outside the sequence (0..{len(reader) - 1})"
                )
        poses = [(f"frame_{i:05d}", reader[i].pose) for i in picks]
    colours = palette(max(mapper.objects, default=0))

    def fill(folder: Path) -> list[Path]:
        written = []
        for name, pose in poses:
            save_view(mapper.render_view(pose, camera, edit=edit), folder / name, colours)
            written.append(out / f"{name}.png")
        return written

    if args.out is None:  # into the run folder: not while a run holds it
        with FolderLock(args.run, what="run folder", name=LOCK):
            written = replace_folder(out, fill)
    else:
        written = fill(out)
    log.info("wrote %d views to %s", len(written), out)
    return written


def read_pose(path: Path) -> np.ndarray:
    """A 4×4 world-from-camera matrix from a text file (``ValueError`` naming the file)."""
    from .data.frames import check_pose

    try:
        pose = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as err:
        raise ValueError(f"--pose {path}: expected 16 numbers (a 4x4 matrix): {err}") from None
    if pose.size != 16:
        raise ValueError(f"--pose {path}: expected 16 numbers (a 4x4 matrix), got {pose.size}")
    pose = pose.reshape(4, 4)
    check_pose(pose, f"--pose {path}")
    return pose


def _novel_views(run_folder: Path, gt_root: Path) -> dict:
    mapper, _ = load_run(run_folder, torch.device("cpu"))
    return novel_view_metrics(mapper.render_view, ReplicaReader(gt_root / "novel"))


def run_views(folder: Path) -> list | None:
    """The frames a run folder was mapped from, as :func:`vmap_slam.evaluate.frame_views` (the
    sequence's own depth and poses), for the completion over the observed part; ``None`` where
    the sequence cannot be read or has no true poses."""
    try:
        saved = json.loads((Path(folder) / "config.json").read_text())["run"]
        reader, _ = open_reader(data_from(saved))
        n = len(json.loads((Path(folder) / "trajectory.json").read_text())["poses"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        log.info(
            "no completion over the observed part: the run's frames are not readable (%s)", err
        )
        return None
    if not getattr(reader, "has_poses", True):
        return None
    return frame_views(reader[k] for k in range(min(n, len(reader))))


def tracking_errors(folder: Path) -> dict | None:
    """A tracked run's trajectory errors (:func:`vmap_slam.trajectory.trajectory_errors`) from
    its ``trajectory.json`` — with its pose graph's trajectory, those of that one under
    ``"pose_graph"`` — ; ``None`` for a run with given poses or a sequence without true ones."""
    path = Path(folder) / "trajectory.json"
    if not path.is_file():
        return None
    saved = json.loads(path.read_text())
    if not saved.get("true_poses"):
        return None
    truth = np.asarray(saved["true_poses"])
    errors = trajectory_errors(np.asarray(saved["poses"]), truth)
    if saved.get("optimised_poses") and len(saved["optimised_poses"]) == len(truth):
        errors["pose_graph"] = trajectory_errors(np.asarray(saved["optimised_poses"]), truth)
    return errors


def evaluate_command(args: EvalArgs) -> dict:
    """Evaluate meshes against ground truth; writes ``eval.json`` and ``eval.md``."""
    folder = Path(args.meshes)
    if not folder.exists():
        raise FileNotFoundError(f"{folder} does not exist")
    if folder.is_dir():
        check_committed(folder)
    gt_root = args.gt
    config = folder / "config.json"
    if gt_root is None:
        if not config.exists():
            raise ValueError(f"{folder} is not a run folder: give the ground truth with --gt")
        run_info = json.loads(config.read_text())["run"]
        if run_info["data"]["format"] != "synthetic":
            raise ValueError(f"{folder} ran on recorded data: give its ground truth with --gt")
        gt_root = Path(run_info["root"])
    objects, scene = load_reconstruction(folder)
    objects = ground_truth_ids(objects, folder)
    result = evaluate(
        objects,
        scene,
        load_ground_truth(gt_root),
        scene_samples=args.scene_samples,
        object_samples=args.object_samples,
        seed=args.seed,
        views=run_views(folder) if folder.is_dir() and config.exists() else None,
    )
    out = args.out or (folder if folder.is_dir() else folder.parent)
    out.mkdir(parents=True, exist_ok=True)
    table = format_table({folder.name: result})
    observed = format_observed({folder.name: result})
    if observed is not None:
        table += "\n\nCompletion over the part of each object's surface the frames observed:\n\n"
        table += observed
    if args.novel and (folder / "checkpoint.pt").exists() and (Path(gt_root) / "novel").is_dir():
        result["novel_views"] = _novel_views(folder, Path(gt_root))
        table += "\n\nHeld-out views:\n\n" + format_view_table({folder.name: result["novel_views"]})
    tracked = tracking_errors(folder) if folder.is_dir() else None
    if tracked is not None:
        result["tracking"] = tracked
        table += (
            f"\n\nTracking ({len(json.loads((folder / 'trajectory.json').read_text())['poses'])}"
            f" frames): ATE {100 * tracked['ate_rmse']:.2f} cm RMSE (max "
            f"{100 * tracked['ate_max']:.2f}), RPE {100 * tracked['rpe_trans_rmse']:.2f} cm / "
            f"{tracked['rpe_rot_rmse_deg']:.2f} deg per frame"
            + (
                f"; after the pose graph ATE {100 * tracked['pose_graph']['ate_rmse']:.2f} cm RMSE"
                f" (max {100 * tracked['pose_graph']['ate_max']:.2f})"
                if "pose_graph" in tracked
                else ""
            )
        )
    bf.io.write_atomic(out / "eval.json", json.dumps(result, indent=1))
    bf.io.write_atomic(out / "eval.md", table + "\n")
    log.info("evaluation against %s:\n%s", gt_root, table)
    if result["unobserved"]:
        log.info("objects never reconstructed: %s", result["unobserved"])
    return result


__all__ = ["evaluate_command", "mesh", "read_pose", "render", "tracking_errors"]
