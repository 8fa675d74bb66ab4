"""A run's first phase: every argument, path and input resolved and checked before any work
(:func:`plan_run`), into the :class:`RunPlan` the frame loop and the writers share."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from .association import AssociationReport
from .data import Frame
from .mapper import Mapper
from .outputs import palette
from .resume import check_same_sequence, data_from, find_checkpoint, ignored_on_resume, load_run
from .run_folder import RunFolder
from .sources import class_names, exact_poses, open_reader, parse_device
from .tracking import Tracker

if TYPE_CHECKING:
    from .args import RunArgs
    from .viewer import ViewerArgs

log = logging.getLogger("vmap_slam")

__all__ = ["MapOutcome", "RunPlan", "open_viewer", "plan_run"]


@dataclass
class RunPlan:
    """Everything a run needs, resolved and checked (:func:`plan_run`)."""

    folder: RunFolder
    device: torch.device
    mapper: Mapper
    reader: Sequence[Frame]
    root: Path
    frames: int  #: frames to map (the sequence, cut to ``--data.frames``)
    synthetic: bool
    checkpoint_every: int
    views: int
    saved_run: dict  #: the run description stored in every checkpoint
    report: AssociationReport | None  #: pixel-level association scoring (synthetic, predicted)
    depth_frames: int | None  #: frames with valid depth mapped so far (None: unknown, old run)
    progress: bool
    poses: list = dataclasses.field(default_factory=list)  #: (frame index, [4, 4] pose) so far
    viewer: Any = None  #: a :class:`~vmap_slam.viewer.MapViewer`, when one was asked for
    class_names: dict[int, str] = dataclasses.field(default_factory=dict)  #: class id → name
    tracker: Tracker | None = None  #: with ``--tracking odometry``
    has_poses: bool = True  #: whether the sequence has camera poses of its own (the truth)
    exact_poses: np.ndarray | None = None  #: a synthetic scene's exact poses, when noise was added
    true_poses: list = dataclasses.field(default_factory=list)  #: tracked runs: true poses so far
    read_poses: list = dataclasses.field(default_factory=list)  #: tracked runs: poses as read

    @property
    def out(self) -> Path:
        return self.folder.out


@dataclass
class MapOutcome:
    seconds: float  #: wall time of this process's frames and refinement
    refinement: dict | None  #: ``Mapper.refine``'s report when it ran in this process
    #: with ``--tracking odometry`` and its pose graph: ``Tracker.optimise``'s poses and report
    pose_graph: tuple[np.ndarray, dict] | None = None


def plan_run(args: RunArgs) -> RunPlan:
    """Resolve and check everything before any work; creates (only) the output folder's staging
    folder, after every other check passed."""
    device = parse_device(args.device)
    if args.resume is not None:
        resume = Path(args.resume).expanduser()
        if not resume.is_dir():
            raise FileNotFoundError(
                f"--resume {resume} "
                + ("is a file, not a run folder" if resume.exists() else "does not exist")
            )
        folder = RunFolder(resume, resume=True)
        folder.lock()  # (and completes an interrupted commit)
    else:
        folder = RunFolder(args.out, overwrite=args.overwrite)
    try:
        return _plan(args, device, folder)
    except BaseException:
        folder.abandon(say=False)
        raise


def _plan(args: RunArgs, device: torch.device, folder: RunFolder) -> RunPlan:
    mapped: dict | None = None  # what a resumed run's checkpoint says about its sequence
    if args.resume is not None:
        ignored = ignored_on_resume(args)
        if ignored:
            log.warning("--resume uses the run's saved settings: ignoring %s", ", ".join(ignored))
        checkpoint = find_checkpoint(folder.out)
        mapper, saved_run = load_run(folder.out, device, checkpoint)
        data = data_from(saved_run)
        checkpoint_every, views = saved_run["checkpoint_every"], saved_run["views"]
        progress_state = saved_run.pop("progress", None) or {}
        mapped = {"sequence": saved_run.get("sequence"), "poses": progress_state.get("poses")}
        if mapper.cfg.tracking != "none" and mapped["poses"]:
            # a tracked run mapped its estimates: compare the poses the sequence gave
            read = progress_state.get("read_poses") or []
            mapped["poses"] = [[i, p] for (i, _), p in zip(mapped["poses"], read)]
        log.info("resuming %s after frame %d (%s)", folder.out, mapper.frames_seen, checkpoint)
    else:
        data, checkpoint_every, views = args.data, args.checkpoint_every, args.views
        mapper = Mapper(dataclasses.replace(args.config), device)
        progress_state = {"depth_frames": 0}
    reader, root = open_reader(data)
    if mapped is not None:
        check_same_sequence(reader, root, mapper.frames_seen, mapped)
    n = len(reader) if data.frames is None else min(data.frames, len(reader))
    synthetic = data.format == "synthetic"
    saved_run = {
        "data": {
            **dataclasses.asdict(data),
            **{
                k: str(v) if v is not None else None
                for k, v in (("path", data.path), ("poses", data.poses), ("masks", data.masks))
            },
        },
        "root": str(root),
        "frames": n,
        "sequence": {"length": len(reader)},
        "checkpoint_every": checkpoint_every,
        "views": views,
    }
    report = None
    if synthetic and mapper.cfg.association == "predicted":
        counts = progress_state.get("association")
        report = AssociationReport.from_counts(counts) if counts else AssociationReport()
    if args.viewer.enabled:  # bad input found before any folder is made: no Rerun, a
        from .viewer import check_save, probe, rerun_module  # recording that would replace a

        rerun_module()  # file or cannot be written, a web port another program holds
        check_save(args.viewer, args.overwrite)
        probe(args.viewer)
    names = class_names(root)
    has_poses = bool(getattr(reader, "has_poses", True))
    cfg = mapper.cfg
    if not has_poses and cfg.tracking == "none":
        raise ValueError(
            f"{root}: the sequence has no camera poses: give --tracking odometry (track them "
            "from the RGB-D frames) or --data.poses FILE (a TUM-format trajectory)"
        )
    tracker = None
    if cfg.tracking == "odometry":
        tracker = Tracker.from_config(reader.camera, cfg)  # type: ignore[attr-defined]
        if progress_state.get("tracking"):
            tracker.load_state_dict(progress_state["tracking"], reader)
    folder.prepare()
    try:
        viewer = open_viewer(args.viewer, args.overwrite, names)
    except BaseException:  # (Rerun failed after all: the folder is left as it was)
        folder.abandon(say=False)
        raise
    return RunPlan(
        folder=folder,
        device=device,
        mapper=mapper,
        reader=reader,
        root=Path(root),
        frames=n,
        synthetic=synthetic,
        checkpoint_every=checkpoint_every,
        views=views,
        saved_run=saved_run,
        report=report,
        depth_frames=progress_state.get("depth_frames"),
        progress=args.progress,
        poses=[(int(i), np.asarray(p)) for i, p in progress_state.get("poses", [])],
        viewer=viewer,
        class_names=names,
        tracker=tracker,
        has_poses=has_poses,
        exact_poses=exact_poses(root) if has_poses else None,
        true_poses=[np.asarray(p, np.float64) for p in progress_state.get("true_poses") or []],
        read_poses=[np.asarray(p, np.float64) for p in progress_state.get("read_poses") or []],
    )


def open_viewer(
    args: ViewerArgs, overwrite: bool = False, class_names: dict[int, str] | None = None
) -> Any:
    """The run's :class:`~vmap_slam.viewer.MapViewer` (``None`` unless asked for); Rerun missing is
    an :class:`ImportError` that says what to install."""
    if not args.enabled:
        return None
    from .viewer import MapViewer

    return MapViewer(args, palette(1022), overwrite=overwrite, class_names=class_names)
