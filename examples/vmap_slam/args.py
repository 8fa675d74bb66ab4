"""The arguments of every ``vmap-slam`` command, each checked when it is parsed (one line naming
the flag at fault). :mod:`vmap_slam.cli` parses them and dispatches; the commands
(:mod:`vmap_slam.runner`, :mod:`vmap_slam.commands`, :mod:`vmap_slam.comparison`) take them."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

from .config import VMapConfig
from .data import Realism
from .data.synthetic import PRESETS
from .viewer import ViewerArgs

Format = Literal["synthetic", "replica", "replica-imap", "scannet", "tum"]
LogLevel = Literal["debug", "info", "warning", "error"]


def _positive(value: float | None, flag: str) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise ValueError(f"{flag} must be a finite number > 0, got {value}")


def _at_least(value: int | None, low: int, flag: str) -> None:
    if value is not None and value < low:
        raise ValueError(f"{flag} must be >= {low}, got {value}")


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

    def __post_init__(self) -> None:
        _at_least(self.frames, 1, "--data.frames")
        _at_least(self.seed, 0, "--data.seed")
        if self.format == "synthetic" and self.preset not in PRESETS:
            raise ValueError(
                f"--data.preset {self.preset!r} is not a preset; choose one of {sorted(PRESETS)}"
            )


@dataclass
class RunArgs:
    """Map a sequence: meshes, renders, timings, checkpoints and a summary in --out."""

    data: DataArgs = field(default_factory=DataArgs)
    config: Annotated[VMapConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=VMapConfig)
    out: Path = Path("outputs/vmap")
    """the run folder."""
    device: str = "cpu"
    """cpu, cuda or cuda:N."""
    checkpoint_every: int = 50
    """frames between checkpoints (one is always written at the end)."""
    overwrite: bool = False
    """replace the outputs of an earlier run in --out (without it a non-empty --out is refused)."""
    resume: Path | None = None
    """continue the interrupted run in this folder from its checkpoint (its saved settings are
    used; other options given are ignored, with a warning)."""
    views: int = 3
    """render the final map at this many evenly spaced poses of the sequence."""
    progress: bool = True
    """show a progress bar (frames/s, objects, loss)."""
    viewer: ViewerArgs = field(default_factory=ViewerArgs)
    """watch the map grow in Rerun: `--viewer` (native viewer), `--viewer.web`, `--viewer.save`."""
    log_level: LogLevel = "info"
    """how much to log: debug, info, warning or error."""

    def __post_init__(self) -> None:
        _at_least(self.checkpoint_every, 1, "--checkpoint-every")
        _at_least(self.views, 0, "--views")


@dataclass
class MeshArgs:
    """Extract per-object meshes (and the background's) from a run's checkpoint."""

    run: tyro.conf.Positional[Path]
    out: Path | None = None
    """where to write the PLY files (default: RUN/meshes)."""
    voxel: float | None = None
    """marching-cubes voxel in metres (default: the run's mesh_voxel)."""
    box_scale: float | None = None
    """extract each object's mesh in its box scaled by this (default: the run's mesh_box_scale)."""
    cavities: Literal["keep", "fill", "fill-scene"] | None = None
    """hollows inside an object's mesh (see `vmap-slam run --help`, --mesh-cavities; default:
    the run's setting)."""
    keep_near: float | None = None
    """keep only the faces of an object's mesh within this many metres of a point observed on it
    (see `vmap-slam run --help`, --mesh-keep-near; 0: every face; default: the run's setting)."""
    free_space: float | None = None
    """cut the faces of an object's mesh that the kept frames show to be free space, by this
    margin in metres (see `vmap-slam run --help`, --mesh-free-space; 0: off; default: the run's
    setting)."""
    transforms: Path | None = None
    """a JSON of edits per object id (see `vmap-slam render --help`)."""
    device: str = "cpu"
    log_level: LogLevel = "info"
    """how much to log: debug, info, warning or error."""

    def __post_init__(self) -> None:
        _positive(self.voxel, "--voxel")
        if self.free_space is not None and not (
            math.isfinite(self.free_space) and self.free_space >= 0
        ):
            raise ValueError(
                f"--free-space must be a finite number of metres >= 0 (0: off), "
                f"got {self.free_space!r}"
            )
        if self.keep_near is not None and not (
            math.isfinite(self.keep_near) and self.keep_near >= 0
        ):
            raise ValueError(
                f"--keep-near must be a finite number of metres >= 0 (0: every face), "
                f"got {self.keep_near!r}"
            )
        if self.box_scale is not None and not (
            math.isfinite(self.box_scale) and self.box_scale >= 1
        ):
            raise ValueError(
                f"--box-scale must be a finite number >= 1 (the mesh box at least the object's "
                f"box), got {self.box_scale}"
            )


@dataclass
class RenderArgs:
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
    """how much to log: debug, info, warning or error."""

    def __post_init__(self) -> None:
        _positive(self.scale, "--scale")
        for i in self.frames:
            _at_least(i, 0, "--frames")
        if self.pose is not None and self.frames:
            raise ValueError("give either --pose or --frames, not both")


@dataclass
class EvalArgs:
    """Accuracy, completion and completion ratio (scene and object level) of a run's meshes or any
    folder of meshes against ground truth (vMAP / iMAP / NICE-SLAM convention)."""

    meshes: tyro.conf.Positional[Path]
    """a run folder or a folder of PLY meshes (object_<id>.ply are used per object)."""
    gt: Path | None = None
    """the ground-truth folder (synthetic scene or Replica); default: the run's synthetic scene."""
    scene_samples: int = 200_000
    """points sampled on the reconstructed and the true scene mesh for the scene-level metrics
    (0: object level only)."""
    object_samples: int = 10_000
    """points sampled on each object's reconstructed and true mesh."""
    seed: int = 0
    """seed of the point sampling."""
    novel: bool = True
    """also render held-out views (the synthetic scene's novel/ folder) from a run's checkpoint and
    report depth L1, PSNR and SSIM."""
    out: Path | None = None
    """where to write eval.json and eval.md (default: the meshes folder)."""
    log_level: LogLevel = "info"
    """how much to log: debug, info, warning or error."""

    def __post_init__(self) -> None:
        _at_least(self.scene_samples, 0, "--scene-samples")
        _at_least(self.object_samples, 1, "--object-samples")


@dataclass
class CompareArgs:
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
    overwrite: bool = False
    """replace the method folders of an earlier comparison in --out."""
    device: str = "cpu"
    progress: bool = True
    log_level: LogLevel = "info"
    """how much to log: debug, info, warning or error."""

    def __post_init__(self) -> None:
        if not self.methods or len(set(self.methods)) != len(self.methods):
            raise ValueError(f"--methods must name each method once, got {list(self.methods)}")
        _positive(self.tsdf_voxel, "--tsdf-voxel")
        _positive(self.tsdf_truncation, "--tsdf-truncation")
        _at_least(self.scene_samples, 0, "--scene-samples")
        _at_least(self.object_samples, 1, "--object-samples")


@dataclass
class ViewArgs:
    """Replay a finished run folder (meshes, boxes, trajectory, renders) in Rerun."""

    run: tyro.conf.Positional[Path]
    viewer: ViewerArgs = field(default_factory=ViewerArgs)
    """where to show it: with none of --viewer.live, --viewer.web and --viewer.save given, the
    native viewer opens; `--viewer.web` serves it to a browser, `--viewer.save FILE.rrd` records
    it (--viewer.mesh-every does not apply to a replay: it shows the run's final meshes)."""
    overwrite: bool = False
    """replace an existing --viewer.save file."""
    log_level: LogLevel = "info"
    """how much to log: debug, info, warning or error."""


__all__ = [
    "CompareArgs",
    "DataArgs",
    "EvalArgs",
    "Format",
    "LogLevel",
    "MeshArgs",
    "RenderArgs",
    "RunArgs",
    "ViewArgs",
]
