"""``vmap-slam compare``: vMAP, iMAP* and TSDF-Fusion on the same frames, scored alike (the paper's
Table 2), over each method's own objects and over the objects every method reconstructed."""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

import batchfield as bf

from .commands import _novel_views, tracking_errors
from .data import PrefetchLoader
from .evaluate import (
    add_common_means,
    evaluate,
    format_observed,
    format_table,
    format_view_table,
    frame_views,
    load_ground_truth,
    load_reconstruction,
    relabel_to_exact_ids,
    visible_objects,
)
from .outputs import progress_bar
from .run_folder import RunFolder
from .runner import run
from .sources import exact_poses, gt_instance, open_reader, true_pose
from .tracking import Tracker
from .trajectory import trajectory_errors
from .writers import ground_truth_ids, replace_folder

if TYPE_CHECKING:
    from batchfield.mesh import Mesh

    from .args import CompareArgs

log = logging.getLogger("vmap_slam")

#: the paper's Table 2 (Replica, object level averaged over objects) for reference
PAPER_REPLICA = {
    "vMAP (paper, Replica)": {
        "scene": {"completion": 0.0239, "completion_ratio_5cm": 0.9299},
        "object_mean": {
            "accuracy": 0.0223,
            "completion": 0.0144,
            "completion_ratio_1cm": 0.6923,
            "completion_ratio_5cm": 0.9455,
        },
    }
}


def _tsdf(args: CompareArgs, reader, root: Path, n: int, folder: Path):
    """TSDF-Fusion on the first ``n`` frames: its objects and scene meshes, and with
    ``--tracking odometry`` its trajectory errors (it tracks the frames as ``vmap-slam run``
    does, with the same settings; ``None`` otherwise)."""
    from .baselines import TSDFFusion

    fusion = TSDFFusion(args.tsdf_voxel, args.tsdf_truncation, args.config.max_depth)
    bar = progress_bar(n, 0, args.progress)
    exact_ids = Path(root) / "gt_instance"
    tracker = None
    if args.config.tracking == "odometry":
        tracker = Tracker.from_config(reader.camera, args.config)
    has_poses = bool(getattr(reader, "has_poses", True))
    exact = exact_poses(root) if has_poses else None
    tracked, truth = [], []
    for k, frame in enumerate(PrefetchLoader(reader, range(n))):
        if exact_ids.is_dir():  # shuffled ids: give the baseline perfect association
            exact_id = gt_instance(exact_ids, frame.index, frame.instance)
            frame = dataclasses.replace(
                frame, instance=relabel_to_exact_ids(frame.instance, exact_id)
            )
        if tracker is not None:
            true = true_pose(frame, exact, has_poses)
            frame = dataclasses.replace(frame, pose=tracker.track(frame, k, first_pose=true))
            tracked.append(frame.pose)
            truth.append(true)
        fusion.integrate(frame)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    scene, objects = fusion.meshes()

    def fill(meshes: Path) -> None:
        meshes.mkdir(parents=True)
        scene.write_ply(meshes / "scene.ply")
        for i, m in objects.items():
            if not m.is_empty:
                m.write_ply(meshes / f"object_{i}.ply")

    replace_folder(folder / "meshes", fill)
    errors = None
    if tracker is not None and has_poses:
        errors = trajectory_errors(np.stack(tracked), np.stack(truth))
        if args.config.tracking_pose_graph:
            optimised, _ = tracker.optimise(reader)
            errors["pose_graph"] = trajectory_errors(optimised, np.stack(truth))
    return objects, scene, errors


def stored_reconstruction(folder: Path, method: str) -> tuple[dict, Mesh]:
    """A method's meshes in its ``compare`` folder as they are scored: ``(objects by
    ground-truth id, scene)``. vMAP's object ids are mapped to the ground truth's (a predicted
    association numbers them itself); the ``imap`` method's objects are ``{}`` (one scene model: each object
    is cropped from its mesh); TSDF-Fusion's are its own object meshes."""
    objects, scene = load_reconstruction(folder)
    if method == "vmap":
        objects = ground_truth_ids(objects, folder)
    elif method == "imap":
        objects = {}
    return objects, scene


def compare(args: CompareArgs) -> dict:
    """Map with each method, evaluate all against the same ground truth, write the table."""
    from .args import RunArgs
    from .baselines import open3d_unavailable

    if args.gt is None and args.data.format != "synthetic":
        raise ValueError("compare on recorded data needs its ground truth: --gt FOLDER")
    if "tsdf" in args.methods and (reason := open3d_unavailable()):
        raise ImportError(f"--methods tsdf: {reason}")
    out = Path(args.out)
    # every method's folder is checked before any of them runs
    for method in args.methods:
        RunFolder(out / method, overwrite=args.overwrite)
    reader, root = open_reader(args.data)
    gt = load_ground_truth(args.gt or root)
    n = len(reader) if args.data.frames is None else min(args.data.frames, len(reader))
    out.mkdir(parents=True, exist_ok=True)
    rows, timing, novel, tracking = {}, {}, {}, {}
    # every method is scored over the part of each object the frames observed too
    observed_by = (
        frame_views(reader[k] for k in range(n)) if getattr(reader, "has_poses", True) else None
    )
    for method in args.methods:
        t0 = time.perf_counter()
        folder = out / method
        if method in ("vmap", "imap"):
            run(
                RunArgs(
                    data=args.data,
                    config=dataclasses.replace(args.config, mode=method),
                    out=folder,
                    overwrite=args.overwrite,
                    device=args.device,
                    views=0,
                    progress=args.progress,
                    log_level=args.log_level,
                )
            )
            objects, scene = stored_reconstruction(folder, method)
            tracking[method] = tracking_errors(folder)
        else:
            objects, scene, tracking[method] = _tsdf(args, reader, root, n, folder)
        views = None
        if args.novel and method in ("vmap", "imap") and (Path(root) / "novel").is_dir():
            views = _novel_views(folder, Path(root))
        timing[method] = time.perf_counter() - t0
        novel[method] = views
        rows[method] = evaluate(
            objects,
            scene,
            gt,
            scene_samples=args.scene_samples,
            object_samples=args.object_samples,
            views=observed_by,
        )
        log.info("%s: mapped and evaluated in %.0f s", method, timing[method])
    visible = visible_objects(
        gt_instance(Path(root) / "gt_instance", f.index, f.instance)
        for f in PrefetchLoader(reader, range(n))
    )
    for r in rows.values():
        r["visible"] = visible
    common = add_common_means(rows)
    table = (
        "Object means over each method's own objects:\n\n"
        + format_table({**rows, **PAPER_REPLICA})
        + f"\n\nObject means over the {len(common)} objects every method reconstructed "
        f"({', '.join(map(str, common)) or 'none'}):\n\n"
        + format_table(rows, mean="object_mean_common")
    )
    observed = format_observed(rows, mean="object_mean_common")
    if observed is not None:
        table += (
            "\n\nCompletion over the part of each object's surface the frames observed (the "
            "same common objects):\n\n" + observed
        )
    if any(tracking.values()):
        table += "\n\nTracking (--tracking odometry; each method tracked the frames itself):\n\n"
        table += (
            "| method | ATE RMSE cm | ATE max cm | RPE cm / deg per frame "
            "| after the pose graph: ATE RMSE cm |\n|---|---|---|---|---|\n"
        )
        for method, e in tracking.items():
            if e is not None:
                graph = f"{100 * e['pose_graph']['ate_rmse']:.2f}" if "pose_graph" in e else "-"
                table += (
                    f"| {method} | {100 * e['ate_rmse']:.2f} | {100 * e['ate_max']:.2f} | "
                    f"{100 * e['rpe_trans_rmse']:.2f} / {e['rpe_rot_rmse_deg']:.2f} | {graph} |\n"
                )
        table = table.rstrip("\n")
    if any(novel.values()):
        table += "\n\nHeld-out views (TSDF-Fusion has no renderer here):\n\n" + format_view_table(
            novel
        )
    result = {
        "frames": n,
        "data": str(root),
        "common_objects": common,
        "visible_objects": visible,
        "seconds": timing,
        "methods": rows,
        "novel_views": novel,
        "tracking": tracking if any(tracking.values()) else None,
    }
    bf.io.write_atomic(out / "compare.json", json.dumps(result, indent=1))
    bf.io.write_atomic(
        out / "compare.md",
        f"{n} frames of {root}; the last row is the paper's Replica result (different data).\n\n"
        + table
        + "\n",
    )
    log.info("comparison on %d frames of %s:\n%s", n, root, table)
    return result


__all__ = ["PAPER_REPLICA", "compare", "stored_reconstruction"]
