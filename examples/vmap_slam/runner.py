"""``vmap-slam run`` in four phases, with run folders that a failed or repeated run never damages.

1. **plan** (:func:`plan_run`): resolve and check every argument, path and input before any work —
   the device, the output folder (a fresh run refuses a non-empty one unless ``--overwrite``), the
   checkpoint to resume, the sequence (at least one frame after filtering) — and make sure the
   output folder can be written.
2. **map** (:func:`map_sequence`): the frame loop, checkpoints every ``--checkpoint-every`` frames,
   the optional refinement.
3. **write** (:func:`write_outputs`): meshes, banks, renders, boxes, config, timings, association
   counts and the summary (:func:`summarise`).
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
import json
import logging
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

import batchfield as bf

from .association import AssociationReport
from .config import VMapConfig
from .data import (
    ExternalMasks,
    ExternalPoses,
    Frame,
    ImapReplicaReader,
    PrefetchLoader,
    Realism,
    ReplicaReader,
    ScanNetReader,
    TumReader,
    generate,
)
from .evaluate import evaluate, load_ground_truth, meshes_by_ground_truth_id
from .mapper import FRAME_LOG_COLUMNS, Mapper, Recompose
from .outputs import palette, save_view
from .run_folder import (
    PARTIAL,
    RUN_OUTPUTS,
    RunFolder,
    _move_into_place,
    _remove,
    check_committed,
)

if TYPE_CHECKING:
    from .args import DataArgs, RunArgs
    from .viewer import ViewerArgs

log = logging.getLogger("vmap_slam")

READERS = {
    "replica": ReplicaReader,
    "replica-imap": ImapReplicaReader,
    "scannet": ScanNetReader,
    "tum": TumReader,
}

#: the value a setting had in effect before it existed, for checkpoints written without it
LEGACY_SETTINGS = {
    "normalisation": "box",
    "background_normalisation": "box",
    "free_space": "ray",
    "unknown_free_margin": None,
    "unknown_free_guard": 0,
    "mesh_keep_near": 0.0,
}


# ---------------------------------------------------------------------------------------- inputs
def parse_device(name: str) -> torch.device:
    """``--device`` as a torch device that exists here (``ValueError`` naming the flag if not)."""
    try:
        device = torch.device(name)
    except RuntimeError as err:
        raise ValueError(f"--device {name!r} is not a device ({err})") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {name}: this torch build sees no CUDA device")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"--device {name}: only {torch.cuda.device_count()} CUDA devices")
    elif device.type != "cpu":
        raise ValueError(f"--device {name}: expected cpu, cuda or cuda:N")
    return device


def open_reader(data: DataArgs) -> tuple[Sequence[Frame], Path]:
    """The reader for ``data`` (generating the synthetic scene if needed), with external poses and
    masks applied. Returns ``(reader, root)``."""
    if data.format == "synthetic":
        if data.path is not None:
            raise ValueError(
                "--data.path is for recorded sequences; give --data replica|replica-imap|scannet|tum"
            )
        root = generate(data.preset, data.seed, realism=data.realism)
        reader: Sequence[Frame] = ReplicaReader(root)
    else:
        if data.path is None:
            raise ValueError(f"--data {data.format} needs --data.path (the sequence folder)")
        root = Path(data.path).expanduser()
        if not root.is_dir():
            raise FileNotFoundError(f"--data.path {root} is not a folder")
        reader = READERS[data.format](root)
    if data.poses:
        reader = ExternalPoses(reader, data.poses)
    if data.masks:
        reader = ExternalMasks(reader, data.masks)
    if len(reader) == 0:
        raise ValueError(f"{root}: the sequence holds no frames")
    return reader, root


def fused_kernel_status(device: torch.device) -> dict:
    """Whether the fields ran in batchfield's fused CPU kernel, and if not, why."""
    if torch.device(device).type != "cpu":
        return {"used": False, "reason": f"device {device} (the kernel is CPU-only)"}
    kernel = bf.fused.fused_kernel()
    return {"used": kernel is not None, "reason": None if kernel else bf.fused.fused_kernel_error()}


# ---------------------------------------------------------------------------------------- run folders
def find_checkpoint(folder: Path) -> Path:
    """The checkpoint a resume of ``folder`` continues from: an interrupted run's staged one if
    there is one, else the finished run's."""
    folder = Path(folder)
    staged = folder / PARTIAL / "checkpoint.pt"
    return staged if staged.is_file() else folder / "checkpoint.pt"


def load_run(
    folder: Path, device: torch.device, checkpoint: Path | None = None
) -> tuple[Mapper, dict]:
    """The mapper and run description saved in a run folder's checkpoint (``checkpoint``, default
    ``folder/checkpoint.pt``). The run description holds the progress counters under
    ``"progress"`` (absent in checkpoints of older versions)."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise NotADirectoryError(f"{folder} is a file, not a vmap-slam run folder")
    if checkpoint is None:
        check_committed(folder)
    path = Path(checkpoint) if checkpoint is not None else folder / "checkpoint.pt"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: is {folder} a vmap-slam run folder?")
    saved = bf.load_state(path)
    try:
        # settings added since: a checkpoint without them ran with their old behaviour
        config = dict(saved["mapper"]["config"])
        for f in dataclasses.fields(VMapConfig):
            if f.name not in config:
                config[f.name] = LEGACY_SETTINGS.get(f.name, f.default)
        unknown = sorted(set(config) - {f.name for f in dataclasses.fields(VMapConfig)})
        if unknown:
            raise ValueError(f"{path} was written by a newer vmap-slam (settings {unknown})")
        saved["mapper"]["config"] = config
        mapper = Mapper(VMapConfig(**config), device)
        mapper.load_state_dict(saved["mapper"])
        run = dict(saved["run"])
        run["progress"] = saved.get("progress")
        return mapper, run
    except (KeyError, TypeError) as err:
        raise ValueError(
            f"{path} is not a checkpoint of this vmap-slam version (no or unexpected entry {err})"
        ) from None


def data_from(run: dict) -> DataArgs:
    """The ``DataArgs`` a run was started with (from its saved description)."""
    from .args import DataArgs

    data = dict(run["data"])
    data["realism"] = Realism(**data["realism"])
    for key in ("path", "poses", "masks"):
        data[key] = Path(data[key]) if data[key] is not None else None
    return DataArgs(**data)


# ---------------------------------------------------------------------------------------- plan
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

    @property
    def out(self) -> Path:
        return self.folder.out


#: RunArgs fields that ``--resume`` takes from the checkpoint instead
RESUMED_FROM_CHECKPOINT = ("data", "config", "out", "checkpoint_every", "views", "overwrite")


def ignored_on_resume(args: RunArgs) -> list[str]:
    """The options given with ``--resume`` that the checkpoint's saved settings override."""
    from .args import RunArgs

    default = RunArgs()
    ignored = []
    for name in RESUMED_FROM_CHECKPOINT:
        mine, theirs = getattr(args, name), getattr(default, name)
        if dataclasses.is_dataclass(mine):
            a, b = dataclasses.asdict(mine), dataclasses.asdict(theirs)
            prefix = "--data." if name == "data" else "--"
            ignored += [f"{prefix}{k.replace('_', '-')}" for k in a if a[k] != b[k]]
        elif mine != theirs:
            ignored.append(f"--{name.replace('_', '-')}")
    return ignored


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
    folder.prepare()
    try:
        viewer = open_viewer(args.viewer, args.overwrite)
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
    )


def check_same_sequence(
    reader: Sequence[Frame], root: Path, frames_seen: int, mapped: dict
) -> None:
    """Refuse to resume a run on a sequence that is not the one it mapped: fewer frames than it
    mapped, another length than it had, or another first or last mapped frame (index or pose).

    Raises:
        ValueError: naming the sequence and the difference.
    """
    start = f"--resume: the sequence {root} changed since the run's checkpoint"
    if len(reader) < frames_seen:
        raise ValueError(f"{start}: it holds {len(reader)} frames, the run mapped {frames_seen}")
    length = (mapped.get("sequence") or {}).get("length")
    if length is not None and length != len(reader):
        raise ValueError(f"{start}: it held {length} frames, it holds {len(reader)} now")
    poses = mapped.get("poses") or []
    if frames_seen == 0 or len(poses) != frames_seen:
        return  # (a checkpoint of an older version: nothing to compare)
    for k in sorted({0, frames_seen - 1}):
        frame = reader[k]
        index, pose = int(poses[k][0]), np.asarray(poses[k][1], np.float64)
        if int(frame.index) != index or not np.array_equal(np.asarray(frame.pose), pose):
            raise ValueError(
                f"{start}: its frame {k} is now frame {int(frame.index)} with another pose than "
                f"the mapped frame {index}"
            )


def open_viewer(args: ViewerArgs, overwrite: bool = False) -> Any:
    """The run's :class:`~vmap_slam.viewer.MapViewer` (``None`` unless asked for); Rerun missing is
    an :class:`ImportError` that says what to install."""
    if not args.enabled:
        return None
    from .viewer import MapViewer

    return MapViewer(args, palette(1022), overwrite=overwrite)


# ---------------------------------------------------------------------------------------- map
@dataclass
class MapOutcome:
    seconds: float  #: wall time of this process's frames and refinement
    refinement: dict | None  #: ``Mapper.refine``'s report when it ran in this process


def _checkpoint(plan: RunPlan) -> None:
    bf.save_state(
        {
            "mapper": plan.mapper.state_dict(),
            "run": plan.saved_run,
            "progress": {
                "depth_frames": plan.depth_frames,
                "association": plan.report.counts() if plan.report is not None else None,
                "poses": [[i, p.tolist()] for i, p in plan.poses],
            },
        },
        plan.folder.stage / "checkpoint.pt",
    )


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
        row = mapper.add_frame(frame)
        row["data_s"] = wait
        row["total_s"] += wait
        plan.poses.append((int(frame.index), np.asarray(frame.pose, np.float64)))
        if plan.viewer is not None:
            plan.viewer.frame(frame, mapper, row)
        if plan.depth_frames is not None and bool((frame.depth > mapper.cfg.min_depth).any()):
            plan.depth_frames += 1
        if plan.report is not None:
            plan.report.update(
                gt_instance(gt_folder, frame.index, frame.instance),
                mapper.frames[mapper.live].instance,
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
    return MapOutcome(time.perf_counter() - t_start, refinement)


# ---------------------------------------------------------------------------------------- write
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


def gt_instance(folder: Path, index: int, fallback: np.ndarray) -> np.ndarray:
    """The exact instance ids of frame ``index`` (a synthetic scene's ``gt_instance/``), or
    ``fallback`` when the scene has none (ids not shuffled)."""
    from PIL import Image

    path = folder / f"gt_instance_{index}.png"
    return np.asarray(Image.open(path)).astype(np.int64) if path.exists() else fallback


def progress_bar(total: int, done: int, enabled: bool):
    """A tqdm bar on stderr (``None`` when disabled)."""
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=done, unit="frame", dynamic_ncols=True, file=sys.stderr)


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
                str(o.instance): {"class_id": o.class_id, "kind": mapper.cfg.box, **o.box.to_json()}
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


# ---------------------------------------------------------------------------------------- summarise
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
            plan.viewer.finish(plan.mapper)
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


__all__ = [
    "LEGACY_SETTINGS",
    "PARTIAL",
    "RUN_OUTPUTS",
    "MapOutcome",
    "RunFolder",
    "RunInterrupted",
    "RunPlan",
    "check_same_sequence",
    "data_from",
    "find_checkpoint",
    "fused_kernel_status",
    "gt_instance",
    "ignored_on_resume",
    "load_run",
    "map_sequence",
    "open_reader",
    "parse_device",
    "plan_run",
    "progress_bar",
    "replace_folder",
    "run",
    "summarise",
    "write_meshes",
    "write_outputs",
]
