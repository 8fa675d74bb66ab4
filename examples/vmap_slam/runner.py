"""``vmap-slam run`` in four phases, with run folders that a failed or repeated run never damages.

1. **plan** (:func:`vmap_slam.plan.plan_run`): resolve and check every argument, path and input
   before any work — the device, the output folder (a fresh run refuses a non-empty one unless
   ``--overwrite``), the checkpoint to resume, the sequence (at least one frame after filtering) —
   and make sure the output folder can be written.
2. **map** (:func:`map_sequence`, this module): the frame loop, checkpoints every
   ``--checkpoint-every`` frames, the optional refinement.
3. **write** (:func:`vmap_slam.writers.write_outputs`): meshes, banks, renders, boxes, config,
   timings, association counts and the summary (:func:`vmap_slam.writers.summarise`).
4. **commit** (:meth:`~vmap_slam.run_folder.RunFolder.commit`): move the outputs into place.

The run holds its folder's lock from the plan to the commit. Until the commit, everything a run
writes — its checkpoints included — lives in the run folder's ``.vmap-partial/`` staging folder,
so an error, a crash or a ``kill -9`` at any frame leaves the folder's previous contents
byte-identical. An interrupted run continues with ``vmap-slam run --resume OUT`` from the staged
checkpoint; a run that failed before its first checkpoint leaves nothing behind. The commit is
journaled (:mod:`vmap_slam.run_folder`): a crash during it leaves a folder that ``--resume``
completes and every other command refuses.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import TYPE_CHECKING

import numpy as np

import batchfield as bf

from .data import Frame, PrefetchLoader
from .outputs import progress_bar
from .plan import MapOutcome, RunPlan, plan_run
from .sources import gt_instance, true_pose
from .writers import log_summary, write_outputs

if TYPE_CHECKING:
    from .args import RunArgs

log = logging.getLogger("vmap_slam")

__all__ = ["RunInterrupted", "map_sequence", "run"]


def _checkpoint(plan: RunPlan) -> None:
    bf.save_state(
        {
            "mapper": plan.mapper.state_dict(),
            "run": plan.saved_run,
            "progress": {
                "depth_frames": plan.depth_frames,
                "association": plan.report.counts() if plan.report is not None else None,
                "poses": [[i, p.tolist()] for i, p in plan.poses],
                "true_poses": [p.tolist() for p in plan.true_poses],
                "read_poses": [p.tolist() for p in plan.read_poses],
                "tracking": plan.tracker.state_dict() if plan.tracker is not None else None,
            },
        },
        plan.folder.stage / "checkpoint.pt",
    )


def track(plan: RunPlan, frame: Frame) -> tuple[Frame, np.ndarray | None, float]:
    """The frame as the map takes it — with ``--tracking odometry`` at its tracked pose — with
    its true pose (``None`` where the sequence has none) and the seconds tracking took."""
    true = true_pose(frame, plan.exact_poses, plan.has_poses)
    if plan.tracker is None:
        return frame, true, 0.0
    t0 = time.perf_counter()
    pose = plan.tracker.track(frame, plan.mapper.frames_seen, first_pose=true)
    return dataclasses.replace(frame, pose=pose), true, time.perf_counter() - t0


def map_sequence(plan: RunPlan) -> MapOutcome:
    """The frame loop (from where a resumed run stopped), checkpoints into the staging folder,
    then the optional refinement.

    Raises:
        ValueError: when no frame of the sequence had valid depth, or (vMAP mode) when no object
            was mapped: nothing would be written but an empty map.
    """
    mapper, n = plan.mapper, plan.frames
    cam = plan.reader.camera  # type: ignore[attr-defined]
    log.info(
        "vMAP (%s mode) on %s: %d frames, %dx%d, device %s",
        mapper.cfg.mode,
        plan.root,
        n,
        cam.width,
        cam.height,
        plan.device,
    )
    gt_folder = plan.root / "gt_instance"
    t_start = time.perf_counter()
    bar = progress_bar(n, mapper.frames_seen, plan.progress)
    frames = iter(PrefetchLoader(plan.reader, range(mapper.frames_seen, n)))
    while True:
        t0 = time.perf_counter()
        frame = next(frames, None)
        if frame is None:
            break
        wait = time.perf_counter() - t0
        if plan.tracker is not None:
            plan.read_poses.append(np.asarray(frame.pose, np.float64))
        frame, true_pose, tracking_s = track(plan, frame)
        row = mapper.add_frame(frame)
        row["data_s"], row["tracking_s"] = wait, tracking_s
        row["total_s"] += wait + tracking_s
        plan.poses.append((int(frame.index), np.asarray(frame.pose, np.float64)))
        if true_pose is not None and plan.tracker is not None:
            plan.true_poses.append(true_pose)
        if plan.viewer is not None:
            tracked = plan.tracker is not None
            plan.viewer.frame(frame, mapper, row, true_pose=true_pose if tracked else None)
        if plan.depth_frames is not None and bool((frame.depth > mapper.cfg.min_depth).any()):
            plan.depth_frames += 1
        if plan.report is not None:
            plan.report.update(
                gt_instance(gt_folder, frame.index, frame.instance),
                mapper.frames[mapper.live_frame].instance,
            )
        if mapper.frames_seen % plan.checkpoint_every == 0 or mapper.frames_seen == n:
            _checkpoint(plan)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(objects=len(mapper.objects), loss=f"{row['loss']:.4f}", refresh=False)
        log.debug("frame %d: %s", frame.index, row)
    if bar is not None:
        bar.close()
    if plan.depth_frames == 0:
        raise ValueError(
            f"{plan.root}: none of the {n} frames has valid depth (every depth image is empty or "
            f"at most --min-depth {mapper.cfg.min_depth}): nothing can be mapped"
        )
    if mapper.cfg.mode == "vmap" and not mapper.objects:
        raise ValueError(
            f"{plan.root}: no object was mapped in {n} frames (no instance mask covered "
            f"{mapper.cfg.min_points} pixels of valid depth, or every object's box was too small "
            "to train on): check the masks, the depth images and their scale, and the poses"
        )
    refinement = None
    if mapper.cfg.refine_steps > 0 and not mapper.refined:
        refinement = mapper.refine(mapper.cfg.refine_steps)
        log.info(
            "refinement: %d steps over every keyframe in %.1f s",
            refinement["steps"],
            refinement["seconds"],
        )
        _checkpoint(plan)
    if not (plan.folder.stage / "checkpoint.pt").exists():  # (a resumed, finished run)
        _checkpoint(plan)
    pose_graph = None
    if plan.tracker is not None and mapper.cfg.tracking_pose_graph:
        pose_graph = plan.tracker.optimise(plan.reader)  # type: ignore[arg-type]
        log.info(
            "pose graph: %d keyframes, %d loop closures, %.1f s",
            pose_graph[1]["keyframes"],
            pose_graph[1]["loop_closures"],
            pose_graph[1]["seconds"],
        )
    return MapOutcome(time.perf_counter() - t_start, refinement, pose_graph)


class RunInterrupted(KeyboardInterrupt):
    """A run stopped by Ctrl-C (SIGINT); its one-line message says what was kept and how to go
    on (``vmap-slam`` prints it and exits 130)."""


def run(args: RunArgs) -> dict:
    """Plan, map, write and commit a run (see the module docstring); returns the summary."""
    plan = plan_run(args)
    try:
        outcome = map_sequence(plan)
        summary = write_outputs(plan, outcome)
        plan.folder.commit()
        if plan.viewer is not None:
            graph = outcome.pose_graph
            plan.viewer.finish(plan.mapper, optimised=None if graph is None else graph[0])
    except KeyboardInterrupt:
        line = plan.folder.abandon(say=False)
        if plan.viewer is not None:
            plan.viewer.close()
        raise RunInterrupted(f"interrupted: {line}") from None
    except BaseException:
        plan.folder.abandon()
        if plan.viewer is not None:
            plan.viewer.close()
        raise
    log_summary(summary, plan.out)
    return summary
