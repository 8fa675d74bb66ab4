"""A run's third phase: every output of a mapped sequence written into the staging folder —
meshes, banks, renders, boxes, config, trajectory, timings, association counts and the summary —
and the helpers ``vmap-slam mesh`` / ``eval`` / ``compare`` share with it."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

import batchfield as bf

from .association import AssociationReport
from .evaluate import evaluate, load_ground_truth, meshes_by_ground_truth_id
from .fields import Recompose
from .mapper import FRAME_LOG_COLUMNS, Mapper
from .outputs import palette, save_view
from .run_folder import _move_into_place, _remove
from .sources import fused_kernel_status
from .trajectory import trajectory_errors

if TYPE_CHECKING:
    from .plan import MapOutcome, RunPlan

log = logging.getLogger("vmap_slam")

__all__ = [
    "ground_truth_ids",
    "log_summary",
    "object_metrics",
    "replace_folder",
    "summarise",
    "write_meshes",
    "write_outputs",
]


def write_meshes(mapper: Mapper, folder: Path, edit: Recompose | None = None) -> dict:
    """Per-object ``object_<id>.ply``, ``background.ply`` (iMAP mode: ``scene.ply``) and
    ``combined.ply`` into ``folder``; returns the object meshes."""
    meshes = mapper.meshes(edit)
    scene = mapper.scene_mesh()
    folder.mkdir(parents=True, exist_ok=True)
    parts = []
    for instance, mesh in meshes.items():
        if not mesh.is_empty:
            mesh.write_ply(folder / f"object_{instance}.ply")
            parts.append(mesh)
    if not scene.is_empty:
        scene.write_ply(folder / ("scene.ply" if mapper.cfg.mode == "imap" else "background.ply"))
        parts.append(scene)
    if parts:
        offsets = np.cumsum([0] + [len(m.vertices) for m in parts])[:-1]
        bf.mesh.Mesh(
            np.concatenate([m.vertices for m in parts]),
            np.concatenate([m.faces + o for m, o in zip(parts, offsets)]),
            np.concatenate(
                [
                    m.colours
                    if m.colours is not None
                    else np.full((len(m.vertices), 3), 0.5, np.float32)
                    for m in parts
                ]
            ),
        ).write_ply(folder / "combined.ply")
    return meshes


def replace_folder(target: Path, fill) -> Any:
    """Write a folder under a temporary name with ``fill(tmp_folder)`` and only then rename it over
    ``target`` (a failure leaves ``target`` as it was). Returns what ``fill`` returns."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.new")
    _remove(tmp)
    try:
        result = fill(tmp)
    except BaseException:
        _remove(tmp)
        raise
    _move_into_place(tmp, target)
    return result


def object_metrics(meshes: dict, root: Path) -> dict:
    """Object-level metrics of the run's object meshes against the synthetic scene's ground truth
    (:func:`vmap_slam.evaluate.evaluate`, 10k samples per object, KD-tree distances)."""
    gt = load_ground_truth(root)
    return evaluate(
        {i: m for i, m in meshes.items() if not m.is_empty}, bf.mesh.Mesh(), gt, scene_samples=0
    )


def ground_truth_ids(meshes: dict, folder: Path) -> dict:
    """A run's object meshes keyed by ground-truth id: as they are with ground-truth ids; with
    predicted association (the run's ``association.json``), by the object each map object covers
    most (:func:`~vmap_slam.evaluate.meshes_by_ground_truth_id`)."""
    path, config = Path(folder) / "association.json", Path(folder) / "config.json"
    predicted = (
        config.exists()
        and json.loads(config.read_text()).get("config", {}).get("association") == "predicted"
    )
    if not (predicted and path.exists()):
        return meshes
    report = AssociationReport.from_counts(json.loads(path.read_text()).get("counts", {}))
    return meshes_by_ground_truth_id(meshes, report.stands_for())


def write_outputs(plan: RunPlan, outcome: MapOutcome) -> dict:
    """Every output into the staging folder; returns the summary (also written there)."""
    mapper, stage = plan.mapper, plan.folder.stage
    if plan.report is not None:
        bf.io.write_atomic(
            stage / "association.json",
            json.dumps({**plan.report.summary(), "counts": plan.report.counts()}, indent=1),
        )
    bf.io.write_atomic(
        stage / "config.json",
        json.dumps(
            {
                "batchfield": bf.__version__,
                "torch": torch.__version__,
                "device": str(plan.device),
                # batchfield's fused CPU kernel for the object / background fields (docs/fused.md)
                "fused_kernel": fused_kernel_status(plan.device),
                "run": plan.saved_run,
                "config": dataclasses.asdict(mapper.cfg),
            },
            indent=1,
        ),
    )
    meshes = write_meshes(mapper, stage / "meshes")
    bf.save_bank(
        mapper.objects_bank,
        stage / "objects.pt",
        extra={
            "instances": {str(o.instance): o.slot for o in mapper.objects.values()},
            "boxes": {str(o.instance): o.box.to_json() for o in mapper.objects.values()},
        },
    )
    bf.save_bank(mapper.background_bank, stage / "background.pt")
    colours = palette(max(mapper.objects, default=0))
    n = plan.frames
    for i in np.linspace(0, n - 1, plan.views).round().astype(int) if plan.views > 0 else []:
        f = plan.reader[int(i)]
        save_view(
            mapper.render_view(f.pose, f.camera), stage / "renders" / f"view_{int(i):05d}", colours
        )
    bf.io.write_atomic(
        stage / "boxes.json",
        json.dumps(
            {
                str(o.instance): {
                    "class_id": o.class_id,
                    **(
                        {"class_name": plan.class_names[o.class_id]}
                        if o.class_id in plan.class_names
                        else {}
                    ),
                    "kind": mapper.cfg.box,
                    **o.box.to_json(),
                }
                for o in mapper.objects.values()
            },
            indent=1,
        ),
    )
    bf.io.write_atomic(
        stage / "trajectory.json",
        json.dumps(
            {
                "frames": [i for i, _ in plan.poses],
                "poses": [p.tolist() for _, p in plan.poses],  # camera-to-world, OpenCV axes
                "tracking": mapper.cfg.tracking,
                # with --tracking odometry, the sequence's own (true) poses where it has them
                **(
                    {"true_poses": [p.tolist() for p in plan.true_poses]} if plan.true_poses else {}
                ),
                # with the pose graph (--tracking-pose-graph): the optimised trajectory
                **(
                    {"optimised_poses": outcome.pose_graph[0].tolist()}
                    if outcome.pose_graph is not None
                    else {}
                ),
            }
        ),
    )
    if mapper.frame_log:
        lines = [",".join(FRAME_LOG_COLUMNS)] + [
            ",".join(f"{r.get(k, 0.0):.6g}" for k in FRAME_LOG_COLUMNS) for r in mapper.frame_log
        ]
        bf.io.write_atomic(stage / "timings.csv", "\n".join(lines) + "\n")
    summary = summarise(plan, outcome, meshes)
    bf.io.write_atomic(stage / "summary.json", json.dumps(summary, indent=2))
    return summary


def summarise(plan: RunPlan, outcome: MapOutcome, meshes: dict) -> dict:
    """The run's ``summary.json``: sizes, speed, skipped fields, association and (synthetic
    scenes) object-level metrics."""
    mapper, log_rows = plan.mapper, plan.mapper.frame_log
    step_s = [r["training_s"] + r["sampling_s"] for r in log_rows]
    sizes = mapper.objects_bank.bytes_per_model()
    summary: dict[str, Any] = {
        "data": str(plan.root),
        "mode": mapper.cfg.mode,
        "device": str(plan.device),
        "frames": plan.frames,
        "objects": len(mapper.objects),
        "steps": mapper.steps,
        "seconds": outcome.seconds,
        "ms_per_frame": 1000 * float(np.median([r["total_s"] for r in log_rows]))
        if log_rows
        else 0.0,
        "ms_per_step": 1000 * float(np.median(step_s)) / max(mapper.cfg.iters_per_frame, 1)
        if log_rows
        else 0.0,
        "params_per_object": mapper.objects_bank.parameters_per_model(),
        "bytes_per_object": sizes["params"],
        # fields whose steps were skipped for a NaN / inf gradient (weights kept): {id: steps}
        "skipped_objects": {str(i): k for i, k in mapper.skipped_objects().items()},
    }
    if plan.tracker is not None:
        summary["tracking"] = tracking_summary(plan, outcome)
    if outcome.refinement is not None:
        summary["refinement"] = outcome.refinement
    if plan.report is not None:
        summary["association"] = plan.report.summary()
    if plan.synthetic:
        result = object_metrics(ground_truth_ids(meshes, plan.folder.stage), plan.root)
        summary["per_object"] = result["objects"]
        summary["unobserved_objects"] = result["unobserved"]
        for key, value in (result["object_mean"] or {}).items():
            summary[f"object_{key}"] = value
    return summary


def tracking_summary(plan: RunPlan, outcome: MapOutcome) -> dict:
    """A tracked run's ``summary.json["tracking"]``: the mode, the median milliseconds per frame
    of tracking (next to mapping's), the frames the odometry lost, and — where the sequence has
    true poses — the trajectory errors (:func:`vmap_slam.trajectory.trajectory_errors`, metres and
    degrees) of the online poses; with the pose graph, ``pose_graph``: its keyframes, loop
    closures, seconds and (with true poses) the optimised trajectory's errors."""
    assert plan.tracker is not None
    rows = plan.mapper.frame_log
    out: dict[str, Any] = {
        "mode": plan.mapper.cfg.tracking,
        "ms_per_frame": 1000 * float(np.median([r.get("tracking_s", 0.0) for r in rows]))
        if rows
        else 0.0,
        "mapping_ms_per_frame": 1000
        * float(np.median([r["total_s"] - r.get("tracking_s", 0.0) - r["data_s"] for r in rows]))
        if rows
        else 0.0,
        "lost_frames": plan.tracker.lost,
        "refined_frames": plan.tracker.refined,
        "weighted_frames": plan.tracker.weighted,
    }
    truth = None
    if plan.true_poses and len(plan.true_poses) == len(plan.poses):
        truth = np.stack(plan.true_poses)
        out.update(trajectory_errors(np.stack([p for _, p in plan.poses]), truth))
    if outcome.pose_graph is not None:
        poses, stats = outcome.pose_graph
        out["pose_graph"] = dict(stats)
        if truth is not None and len(poses) == len(truth):
            out["pose_graph"].update(trajectory_errors(poses, truth))
    return out


def log_summary(summary: dict, out: Path) -> None:
    log.info(
        "%d frames, %d objects in %.1f s: median %.0f ms per frame, %.1f ms per step; "
        "%d parameters (%.1f KB) per object",
        summary["frames"],
        summary["objects"],
        summary["seconds"],
        summary["ms_per_frame"],
        summary["ms_per_step"],
        summary["params_per_object"],
        summary["bytes_per_object"] / 1000,
    )
    if summary["skipped_objects"]:
        log.warning(
            "steps skipped for a non-finite gradient (object id: steps): %s",
            summary["skipped_objects"],
        )
    if "tracking" in summary and "ate_rmse" in summary["tracking"]:
        t = summary["tracking"]
        log.info(
            "tracking: ATE %.2f cm (RMSE, max %.2f), RPE %.2f cm / %.2f deg per frame, %.0f ms per "
            "frame, %d frames lost",
            100 * t["ate_rmse"],
            100 * t["ate_max"],
            100 * t["rpe_trans_rmse"],
            t["rpe_rot_rmse_deg"],
            t["ms_per_frame"],
            t["lost_frames"],
        )
    if "object_accuracy" in summary:
        log.info(
            "object-level: accuracy %.2f cm, completion %.2f cm, completion ratio <1 cm %.1f%%, "
            "<5 cm %.1f%%",
            100 * summary["object_accuracy"],
            100 * summary["object_completion"],
            100 * summary["object_completion_ratio_1cm"],
            100 * summary["object_completion_ratio_5cm"],
        )
    if "association" in summary:
        a = summary["association"]
        log.info(
            "association: %.1f%% of pixels right, %d splits, %d merges",
            100 * a["pixel_accuracy"],
            a["splits"],
            a["merges"],
        )
    log.info("wrote %s", out)
