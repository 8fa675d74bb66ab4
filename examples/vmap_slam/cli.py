"""vmap-slam: run vMAP on a sequence, then mesh or render the map from its checkpoint.

    vmap-slam run --data.preset tiny --out outputs/vmap_tiny     # built-in synthetic scene
    vmap-slam run --data replica --data.path ~/data/room_0 --out outputs/room_0
    vmap-slam run --resume outputs/room_0                         # continue an interrupted run
    vmap-slam mesh outputs/room_0 --transforms edit.json          # meshes, optionally recomposed
    vmap-slam render outputs/room_0 --frames 0 50 --transforms edit.json

Every field of :class:`~vmap_slam.config.VMapConfig` is an option of ``run`` (``--lr``,
``--iters-per-frame``, ``--box aabb`` …); ``vmap-slam run --help`` lists them with their defaults.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
import tyro

import batchfield as bf
from batchfield.mesh import Mesh as BfMesh

from .association import AssociationReport
from .config import VMapConfig
from .data import (
    ExternalMasks,
    ExternalPoses,
    ImapReplicaReader,
    PrefetchLoader,
    Realism,
    ReplicaReader,
    ScanNetReader,
    TumReader,
    generate,
)
from .evaluate import (
    add_common_means,
    evaluate,
    format_table,
    format_view_table,
    load_ground_truth,
    load_reconstruction,
    meshes_by_ground_truth_id,
    novel_view_metrics,
    relabel_to_exact_ids,
    visible_objects,
)
from .mapper import FRAME_LOG_COLUMNS, Mapper, Recompose

log = logging.getLogger("vmap_slam")

READERS = {
    "replica": ReplicaReader,
    "replica-imap": ImapReplicaReader,
    "scannet": ScanNetReader,
    "tum": TumReader,
}
Format = Literal["synthetic", "replica", "replica-imap", "scannet", "tum"]
LogLevel = Literal["debug", "info", "warning", "error"]


@dataclass
class DataArgs:
    """Where the frames come from."""

    format: Annotated[Format, tyro.conf.arg(aliases=("--data",))] = "synthetic"
    """synthetic: the built-in scene (generated and cached); otherwise the layout of --data.path."""
    path: Path | None = None
    """the sequence folder (Replica, iMAP-Replica, ScanNet or TUM layout)."""
    preset: str = "default"
    """synthetic preset: tiny (20 frames), default (200), many (300, 50 objects), clutter."""
    seed: int = 0
    """synthetic scene seed."""
    realism: Realism = field(default_factory=Realism)
    """synthetic sensor / segmenter imperfections (all off by default)."""
    frames: int | None = None
    """use only the first N frames."""
    poses: Path | None = None
    """external camera poses (TUM trajectory format, e.g. from ORB-SLAM3)."""
    masks: Path | None = None
    """external per-frame instance masks (a folder of PNG + JSON, see docs/vmap_data.md)."""


@dataclass
class Run:
    """Map a sequence: meshes, renders, timings, checkpoints and a summary in --out."""

    data: DataArgs = field(default_factory=DataArgs)
    config: Annotated[VMapConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=VMapConfig)
    out: Path = Path("outputs/vmap")
    """the run folder."""
    device: str = "cpu"
    """cpu, cuda or cuda:N."""
    checkpoint_every: int = 50
    """frames between checkpoints (one is always written at the end)."""
    resume: Path | None = None
    """continue the interrupted run in this folder from its checkpoint (other options are ignored)."""
    views: int = 3
    """render the final map at this many evenly spaced poses of the sequence."""
    progress: bool = True
    """show a progress bar (frames/s, objects, loss)."""
    log_level: LogLevel = "info"


@dataclass
class Mesh:
    """Extract per-object meshes (and the background's) from a run's checkpoint."""

    run: tyro.conf.Positional[Path]
    out: Path | None = None
    """where to write the PLY files (default: RUN/meshes)."""
    voxel: float | None = None
    """marching-cubes voxel in metres (default: the run's mesh_voxel)."""
    transforms: Path | None = None
    """a JSON of edits per object id (see `vmap-slam render --help`)."""
    device: str = "cpu"
    log_level: LogLevel = "info"


@dataclass
class Render:
    """Render RGB, depth and object ids from a run's checkpoint (any pose; objects can be moved
    or removed)."""

    run: tyro.conf.Positional[Path]
    frames: list[int] = field(default_factory=list)
    """frame numbers of the sequence whose poses to render from (default: 3 evenly spaced)."""
    pose: Path | None = None
    """a text file with a 4x4 world-from-camera matrix (OpenCV axes), instead of --frames."""
    transforms: Path | None = None
    """a JSON of edits per object id: "remove" (or null) hides it; a 4x4 world transform (4 rows)
    moves it; {"rotation_deg": [rx, ry, rz], "translation": [x, y, z]} turns it about its box
    centre (x, then y, then z) and then shifts it."""
    scale: float = 1.0
    """image size relative to the sequence's camera."""
    out: Path | None = None
    """where to write the PNGs and depth/instance arrays (default: RUN/renders_custom)."""
    device: str = "cpu"
    log_level: LogLevel = "info"


@dataclass
class Eval:
    """Accuracy, completion and completion ratio (scene and object level) of a run's meshes or any
    folder of meshes against ground truth (vMAP / iMAP / NICE-SLAM convention)."""

    meshes: tyro.conf.Positional[Path]
    """a run folder or a folder of PLY meshes (object_<id>.ply are used per object)."""
    gt: Path | None = None
    """the ground-truth folder (synthetic scene or Replica); default: the run's synthetic scene."""
    scene_samples: int = 200_000
    object_samples: int = 10_000
    seed: int = 0
    novel: bool = True
    """also render held-out views (the synthetic scene's novel/ folder) from a run's checkpoint and
    report depth L1, PSNR and SSIM."""
    out: Path | None = None
    """where to write eval.json and eval.md (default: the meshes folder)."""
    log_level: LogLevel = "info"


@dataclass
class Compare:
    """Run vMAP, iMAP* and TSDF-Fusion on the same frames and print the paper's Table 2."""

    data: DataArgs = field(default_factory=DataArgs)
    config: Annotated[VMapConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=VMapConfig)
    methods: tuple[Literal["vmap", "imap", "tsdf"], ...] = ("vmap", "imap", "tsdf")
    out: Path = Path("outputs/compare")
    """one run folder per method inside, and compare.json / compare.md."""
    gt: Path | None = None
    """ground truth for recorded data (default: the synthetic scene's)."""
    tsdf_voxel: float = 0.01
    """TSDF-Fusion voxel (m)."""
    tsdf_truncation: float = 0.04
    """TSDF-Fusion truncation (m)."""
    scene_samples: int = 200_000
    object_samples: int = 10_000
    novel: bool = True
    """also render the held-out views (the synthetic scene's novel/ folder) of vMAP and iMAP*."""
    device: str = "cpu"
    progress: bool = True
    log_level: LogLevel = "info"


Command = (
    Annotated[Run, tyro.conf.subcommand("run")]
    | Annotated[Mesh, tyro.conf.subcommand("mesh")]
    | Annotated[Render, tyro.conf.subcommand("render")]
    | Annotated[Eval, tyro.conf.subcommand("eval")]
    | Annotated[Compare, tyro.conf.subcommand("compare")]
)


# ---------------------------------------------------------------------------------------- helpers


def fused_kernel_status(device: torch.device) -> dict:
    """Whether the fields ran in batchfield's fused CPU kernel, and if not, why."""
    if torch.device(device).type != "cpu":
        return {"used": False, "reason": f"device {device} (the kernel is CPU-only)"}
    kernel = bf.fused.fused_kernel()
    return {"used": kernel is not None, "reason": None if kernel else bf.fused.fused_kernel_error()}


def open_reader(data: DataArgs):
    """The reader for ``data`` (generating the synthetic scene if needed), with external poses and
    masks applied. Returns ``(reader, root)``."""
    if data.format == "synthetic":
        if data.path is not None:
            raise ValueError(
                "--data.path is for recorded sequences; give --data replica|replica-imap|scannet|tum"
            )
        root = generate(data.preset, data.seed, realism=data.realism)
        reader = ReplicaReader(root)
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
    return reader, root


def _device(name: str) -> torch.device:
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


def _setup_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper()), format="%(asctime)s %(levelname)s %(message)s"
    )
    logging.getLogger("vmap_slam").setLevel(getattr(logging, level.upper()))


def object_metrics(meshes: dict, root: Path) -> dict:
    """Object-level metrics of the run's object meshes against the synthetic scene's ground truth
    (:func:`vmap_slam.evaluate.evaluate`, 10k samples per object, KD-tree distances)."""
    gt = load_ground_truth(root)
    result = evaluate(
        {i: m for i, m in meshes.items() if not m.is_empty}, BfMesh(), gt, scene_samples=0
    )
    return result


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


def _palette(n: int) -> np.ndarray:
    palette = np.random.default_rng(7).integers(40, 255, size=(n + 2, 3)).astype(np.uint8)
    palette[0] = 50
    return palette


def save_view(view: dict[str, np.ndarray], path: Path, palette: np.ndarray) -> None:
    """A PNG panel ``RGB | depth (near = bright) | object ids`` and the raw depth/ids as ``.npz``."""
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    depth = view["depth"]
    grey = (255 * (1 - np.clip(depth / max(float(depth.max()), 1e-6), 0, 1))).astype(np.uint8)
    ids = palette[np.clip(view["instance"], 0, len(palette) - 1)]
    panel = np.concatenate([view["rgb"], np.stack([grey] * 3, -1), ids], axis=1)
    Image.fromarray(panel).save(path.with_suffix(".png"))
    np.savez_compressed(path.with_suffix(".npz"), depth=depth, instance=view["instance"])


def write_meshes(mapper: Mapper, folder: Path, edit: Recompose | None = None) -> dict:
    """Per-object ``object_<id>.ply``, ``background.ply`` (iMAP mode: ``scene.ply``) and
    ``combined.ply``; returns the object meshes."""
    meshes = mapper.meshes(edit)
    scene = mapper.scene_mesh()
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


def load_edit(path: Path | None, mapper: Mapper) -> Recompose | None:
    """Parse a recomposition JSON (see :class:`Render`) against the map's objects."""
    if path is None:
        return None
    try:
        spec = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: cannot read the transforms JSON ({err})") from None
    if not isinstance(spec, dict):
        raise ValueError(f"{path}: expected an object mapping object ids to edits")
    edit = Recompose()
    for key, value in spec.items():
        try:
            instance = int(key)
        except ValueError:
            raise ValueError(f"{path}: {key!r} is not an object id") from None
        if instance not in mapper.objects:
            raise ValueError(
                f"{path}: object {instance} is not in the map ({sorted(mapper.objects)})"
            )
        if value is None or value == "remove":
            edit.remove.add(instance)
        elif isinstance(value, list):
            m = np.asarray(value, dtype=np.float64)
            if m.shape != (4, 4):
                raise ValueError(f"{path}: object {instance}: a matrix must be 4x4, got {m.shape}")
            edit.move[instance] = m
        elif isinstance(value, dict):
            unknown = set(value) - {"rotation_deg", "translation"}
            if unknown:
                raise ValueError(f"{path}: object {instance}: unknown keys {sorted(unknown)}")
            rot = _euler_xyz(np.radians(np.asarray(value.get("rotation_deg", [0, 0, 0]), float)))
            shift = np.asarray(value.get("translation", [0, 0, 0]), float)
            if shift.shape != (3,):
                raise ValueError(f"{path}: object {instance}: translation must have 3 numbers")
            c = mapper.objects[instance].box.centre
            m = np.eye(4)
            m[:3, :3], m[:3, 3] = rot, c - rot @ c + shift
            edit.move[instance] = m
        else:
            raise ValueError(f"{path}: object {instance}: expected 'remove', a 4x4 list or a dict")
    return edit


def _euler_xyz(angles: np.ndarray) -> np.ndarray:
    if angles.shape != (3,):
        raise ValueError(f"rotation_deg must have 3 numbers, got {angles.shape}")
    out = np.eye(3)
    for axis, a in enumerate(angles):
        c, s = math.cos(a), math.sin(a)
        r = np.eye(3)
        i, j = [(1, 2), (0, 2), (0, 1)][axis]
        r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
        if axis == 1:
            r[i, j], r[j, i] = s, -s
        out = r @ out
    return out


#: the value a setting had in effect before it existed, for checkpoints written without it
LEGACY_SETTINGS = {"normalisation": "box", "background_normalisation": "box"}


def load_run(folder: Path, device: torch.device) -> tuple[Mapper, dict]:
    """The mapper and run description saved in ``folder/checkpoint.pt``."""
    path = Path(folder) / "checkpoint.pt"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: is {folder} a vmap-slam run folder?")
    saved = bf.load_state(path)
    try:
        # settings added since: a checkpoint without them ran with their old behaviour
        config = dict(saved["mapper"]["config"])
        for f in dataclasses.fields(VMapConfig):
            if f.name not in config:
                config[f.name] = LEGACY_SETTINGS.get(f.name, f.default)
        saved["mapper"]["config"] = config
        mapper = Mapper(VMapConfig(**config), device)
        mapper.load_state_dict(saved["mapper"])
        return mapper, saved["run"]
    except (KeyError, TypeError) as err:
        raise ValueError(
            f"{path} is not a checkpoint of this vmap-slam version (no or unexpected entry {err})"
        ) from None


def _data_from(run: dict) -> DataArgs:
    data = dict(run["data"])
    data["realism"] = Realism(**data["realism"])
    for key in ("path", "poses", "masks"):
        data[key] = Path(data[key]) if data[key] is not None else None
    return DataArgs(**data)


# ---------------------------------------------------------------------------------------- commands
def run(args: Run) -> dict:
    """Map the sequence and write the run folder; returns the summary."""
    device = _device(args.device)
    if args.resume is not None:  # continue an interrupted run from its last checkpoint
        mapper, saved_run = load_run(args.resume, device)
        data, out = _data_from(saved_run), Path(args.resume)
        checkpoint_every, views = saved_run["checkpoint_every"], saved_run["views"]
        log.info("resuming %s after frame %d", out, mapper.frames_seen)
    else:
        data, out, checkpoint_every = args.data, args.out, args.checkpoint_every
        views = args.views
        mapper = Mapper(dataclasses.replace(args.config), device)
    reader, root = open_reader(data)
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
        "checkpoint_every": checkpoint_every,
        "views": views,
    }
    cam = reader.camera
    log.info(
        "vMAP (%s mode) on %s: %d frames, %dx%d, device %s",
        mapper.cfg.mode,
        root,
        n,
        cam.width,
        cam.height,
        device,
    )
    out.mkdir(parents=True, exist_ok=True)
    report = AssociationReport() if synthetic and mapper.cfg.association == "predicted" else None
    gt_folder = root / "gt_instance"
    t_start = time.perf_counter()
    bar = _progress(n, mapper.frames_seen, args.progress)
    frames = iter(PrefetchLoader(reader, range(mapper.frames_seen, n)))
    while True:
        t0 = time.perf_counter()
        frame = next(frames, None)
        if frame is None:
            break
        wait = time.perf_counter() - t0
        row = mapper.add_frame(frame)
        row["data_s"] = wait
        row["total_s"] += wait
        if report is not None:
            report.update(
                _gt_instance(gt_folder, frame.index, frame.instance),
                mapper.frames[mapper.live].instance,
            )
        if mapper.frames_seen % checkpoint_every == 0 or mapper.frames_seen == n:
            bf.save_state({"mapper": mapper.state_dict(), "run": saved_run}, out / "checkpoint.pt")
        if bar is not None:
            bar.update(1)
            bar.set_postfix(objects=len(mapper.objects), loss=f"{row['loss']:.4f}", refresh=False)
        log.debug("frame %d: %s", frame.index, row)
    if bar is not None:
        bar.close()
    refinement = None
    if mapper.cfg.refine_steps > 0 and mapper.frames_seen == n and not mapper.refined:
        refinement = mapper.refine(mapper.cfg.refine_steps)
        log.info(
            "refined every object for %d steps on all its keyframes in %.1f s",
            refinement["steps"],
            refinement["seconds"],
        )
        bf.save_state({"mapper": mapper.state_dict(), "run": saved_run}, out / "checkpoint.pt")
    seconds = time.perf_counter() - t_start
    if report is not None:
        # association was only scored on the frames mapped in this process; a resumed run keeps
        # the first part's counts in the checkpoint folder
        _merge_report(out / "association.json", report)

    meshes = write_meshes(mapper, out / "meshes")
    bf.save_bank(
        mapper.objects_bank,
        out / "objects.pt",
        extra={
            "instances": {str(o.instance): o.slot for o in mapper.objects.values()},
            "boxes": {str(o.instance): o.box.to_json() for o in mapper.objects.values()},
        },
    )
    bf.save_bank(mapper.background_bank, out / "background.pt")
    palette = _palette(max(mapper.objects, default=0))
    for i in np.linspace(0, n - 1, views).round().astype(int) if views > 0 else []:
        f = reader[int(i)]
        save_view(
            mapper.render_view(f.pose, f.camera), out / "renders" / f"view_{int(i):05d}", palette
        )
    (out / "boxes.json").write_text(
        json.dumps(
            {
                str(o.instance): {"class_id": o.class_id, "kind": mapper.cfg.box, **o.box.to_json()}
                for o in mapper.objects.values()
            },
            indent=1,
        )
    )
    (out / "config.json").write_text(
        json.dumps(
            {
                "batchfield": bf.__version__,
                "torch": torch.__version__,
                "device": str(device),
                # batchfield's fused CPU kernel for the object / background fields (docs/fused.md)
                "fused_kernel": fused_kernel_status(device),
                "run": saved_run,
                "config": dataclasses.asdict(mapper.cfg),
            },
            indent=1,
        )
    )
    log_rows = mapper.frame_log
    if log_rows:
        keys = [*FRAME_LOG_COLUMNS[:2], "data_s", *FRAME_LOG_COLUMNS[2:]]
        lines = [",".join(keys)] + [
            ",".join(f"{r.get(k, 0.0):.6g}" for k in keys) for r in log_rows
        ]
        (out / "timings.csv").write_text("\n".join(lines) + "\n")
    params = mapper.objects_bank.parameters_per_model()
    step_s = [r["training_s"] + r["sampling_s"] for r in log_rows]
    summary = {
        "data": str(root),
        "mode": mapper.cfg.mode,
        "device": str(device),
        "frames": n,
        "objects": len(mapper.objects),
        "steps": mapper.steps,
        "seconds": seconds,
        "ms_per_frame": 1000 * float(np.median([r["total_s"] for r in log_rows]))
        if log_rows
        else 0.0,
        "ms_per_step": 1000 * float(np.median(step_s)) / max(mapper.cfg.iters_per_frame, 1)
        if log_rows
        else 0.0,
        "params_per_object": params,
        "bytes_per_object": 4 * params,
    }
    if refinement is not None:
        summary["refinement"] = refinement
    # fields whose steps were skipped for a NaN / inf gradient (weights kept): {object id: steps}
    summary["skipped_objects"] = {str(i): n for i, n in mapper.skipped_objects().items()}
    if (out / "association.json").exists() and report is not None:
        summary["association"] = json.loads((out / "association.json").read_text())
    if synthetic:
        result = object_metrics(ground_truth_ids(meshes, out), root)
        summary["per_object"] = result["objects"]
        summary["unobserved_objects"] = result["unobserved"]
        for key, value in (result["object_mean"] or {}).items():
            summary[f"object_{key}"] = value
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    log.info(
        "%d frames, %d objects in %.1f s: median %.0f ms per frame, %.1f ms per step; %d parameters (%.1f KB) per object",
        n,
        summary["objects"],
        seconds,
        summary["ms_per_frame"],
        summary["ms_per_step"],
        params,
        4 * params / 1000,
    )
    if "object_accuracy" in summary:
        log.info(
            "object-level: accuracy %.2f cm, completion %.2f cm, completion ratio <1 cm %.1f%%, <5 cm %.1f%%",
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
    return summary


def _gt_instance(folder: Path, index: int, fallback: np.ndarray) -> np.ndarray:
    from PIL import Image

    path = folder / f"gt_instance_{index}.png"
    return np.asarray(Image.open(path)).astype(np.int64) if path.exists() else fallback


def _merge_report(path: Path, report: AssociationReport) -> None:
    if path.exists():  # counts of an interrupted first part
        old = json.loads(path.read_text()).get("counts", {})
        for key, n in old.get("pairs", {}).items():
            g, m = map(int, key.split(","))
            report.pairs[(g, m)] = report.pairs.get((g, m), 0) + n
        report.gt_pixels += old.get("gt_pixels", 0)
        report.unassigned_pixels += old.get("unassigned_pixels", 0)
    counts = {
        "pairs": {f"{g},{m}": n for (g, m), n in report.pairs.items()},
        "gt_pixels": report.gt_pixels,
        "unassigned_pixels": report.unassigned_pixels,
    }
    path.write_text(json.dumps({**report.summary(), "counts": counts}, indent=1))


def _progress(total: int, done: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=done, unit="frame", dynamic_ncols=True, file=sys.stderr)


def mesh(args: Mesh) -> dict:
    """Write meshes of a run's map (optionally recomposed); returns ``{object id: vertices}``."""
    mapper, _ = load_run(args.run, _device(args.device))
    if args.voxel is not None:
        mapper.cfg = dataclasses.replace(mapper.cfg, mesh_voxel=args.voxel)
    out = args.out or Path(args.run) / "meshes"
    meshes = write_meshes(mapper, out, load_edit(args.transforms, mapper))
    log.info("wrote %d object meshes to %s", sum(not m.is_empty for m in meshes.values()), out)
    return {i: len(m.vertices) for i, m in meshes.items()}


def render(args: Render) -> list[Path]:
    """Render a run's map at sequence poses or a given pose; returns the written PNGs."""
    mapper, saved_run = load_run(args.run, _device(args.device))
    edit = load_edit(args.transforms, mapper)
    reader, _ = open_reader(_data_from(saved_run))
    camera = reader.camera.scaled(args.scale) if args.scale != 1.0 else reader.camera
    out = args.out or Path(args.run) / "renders_custom"
    if args.pose is not None:
        try:
            pose = np.loadtxt(args.pose, dtype=np.float64).reshape(4, 4)
        except ValueError as err:
            raise ValueError(
                f"--pose {args.pose}: expected 16 numbers (a 4x4 matrix): {err}"
            ) from None
        poses = [("pose", pose)]
    else:
        n = saved_run["frames"]
        picks = args.frames or np.linspace(0, n - 1, 3).round().astype(int).tolist()
        for i in picks:
            if not 0 <= i < len(reader):
                raise ValueError(
                    f"--frames: frame {i} is outside the sequence (0..{len(reader) - 1})"
                )
        poses = [(f"frame_{i:05d}", reader[i].pose) for i in picks]
    palette = _palette(max(mapper.objects, default=0))
    written = []
    for name, pose in poses:
        view = mapper.render_view(pose, camera, edit=edit)
        save_view(view, out / name, palette)
        written.append(out / f"{name}.png")
    log.info("wrote %d views to %s", len(written), out)
    return written


def _novel_views(run_folder: Path, gt_root: Path) -> dict:
    mapper, _ = load_run(run_folder, torch.device("cpu"))
    return novel_view_metrics(mapper.render_view, ReplicaReader(gt_root / "novel"))


def evaluate_command(args: Eval) -> dict:
    """Evaluate meshes against ground truth; writes ``eval.json`` and ``eval.md``."""
    folder = Path(args.meshes)
    gt_root = args.gt
    if gt_root is None:
        config = folder / "config.json"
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
    )
    out = args.out or (folder if folder.is_dir() else folder.parent)
    out.mkdir(parents=True, exist_ok=True)
    table = format_table({folder.name: result})
    if args.novel and (folder / "checkpoint.pt").exists() and (Path(gt_root) / "novel").is_dir():
        result["novel_views"] = _novel_views(folder, Path(gt_root))
        table += "\n\nHeld-out views:\n\n" + format_view_table({folder.name: result["novel_views"]})
    (out / "eval.json").write_text(json.dumps(result, indent=1))
    (out / "eval.md").write_text(table + "\n")
    log.info("evaluation against %s:\n%s", gt_root, table)
    if result["unobserved"]:
        log.info("objects never reconstructed: %s", result["unobserved"])
    return result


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


def compare(args: Compare) -> dict:
    """Map with each method, evaluate all against the same ground truth, write the table."""
    if args.gt is None and args.data.format != "synthetic":
        raise ValueError("compare on recorded data needs its ground truth: --gt FOLDER")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    reader, root = open_reader(args.data)
    gt = load_ground_truth(args.gt or root)
    n = len(reader) if args.data.frames is None else min(args.data.frames, len(reader))
    rows, timing, novel = {}, {}, {}
    for method in args.methods:
        t0 = time.perf_counter()
        folder = out / method
        if method in ("vmap", "imap"):
            config = dataclasses.replace(args.config, mode=method)
            run(
                Run(
                    data=args.data,
                    config=config,
                    out=folder,
                    device=args.device,
                    views=0,
                    progress=args.progress,
                    log_level=args.log_level,
                )
            )
            objects, scene = load_reconstruction(folder)
            objects = ground_truth_ids(objects, folder)  # predicted association: map ids
            if method == "imap":
                objects = {}  # one scene model: objects are cropped from its mesh
        else:
            from .baselines import TSDFFusion

            fusion = TSDFFusion(args.tsdf_voxel, args.tsdf_truncation, args.config.max_depth)
            bar = _progress(n, 0, args.progress)
            exact_ids = Path(root) / "gt_instance"
            for frame in PrefetchLoader(reader, range(n)):
                if exact_ids.is_dir():  # shuffled ids: give the baseline perfect association
                    exact = _gt_instance(exact_ids, frame.index, frame.instance)
                    frame = dataclasses.replace(
                        frame, instance=relabel_to_exact_ids(frame.instance, exact)
                    )
                fusion.integrate(frame)
                if bar is not None:
                    bar.update(1)
            if bar is not None:
                bar.close()
            scene, objects = fusion.meshes()
            (folder / "meshes").mkdir(parents=True, exist_ok=True)
            scene.write_ply(folder / "meshes" / "scene.ply")
            for i, m in objects.items():
                if not m.is_empty:
                    m.write_ply(folder / "meshes" / f"object_{i}.ply")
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
        )
        log.info("%s: mapped and evaluated in %.0f s", method, timing[method])
    visible = visible_objects(
        _gt_instance(Path(root) / "gt_instance", f.index, f.instance)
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
    }
    (out / "compare.json").write_text(json.dumps(result, indent=1))
    (out / "compare.md").write_text(
        f"{n} frames of {root}; the last row is the paper's Replica result (different data).\n\n"
        + table
        + "\n"
    )
    log.info("comparison on %d frames of %s:\n%s", n, root, table)
    return result


def main(argv: list[str] | None = None):
    """Entry point of ``vmap-slam`` and ``python -m vmap_slam``; returns the command's result."""
    args = tyro.cli(Command, args=argv, prog="vmap-slam", description=__doc__.splitlines()[0])
    _setup_logging(args.log_level)
    command = {Run: run, Mesh: mesh, Render: render, Eval: evaluate_command, Compare: compare}[
        type(args)
    ]
    try:
        return command(args)
    except (ValueError, FileNotFoundError) as err:
        log.error("%s", err)
        raise SystemExit(2) from err


def entry() -> None:
    """The console script: runs :func:`main` and exits 0 (errors exit 2 with a message)."""
    main()
