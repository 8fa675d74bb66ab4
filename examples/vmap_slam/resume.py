"""Reading a run folder back: its checkpoint (an interrupted run's staged one first), the mapper
and run description in it (settings added since take the value they had before they existed), the
options ``--resume`` takes from the checkpoint, and the check that a resumed run reads the sequence
it mapped."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

import batchfield as bf

from .args import DataArgs, RunArgs
from .config import VMapConfig
from .data import Frame, Realism
from .mapper import Mapper
from .run_folder import PARTIAL, check_committed

__all__ = [
    "LEGACY_SETTINGS",
    "RESUMED_FROM_CHECKPOINT",
    "check_same_sequence",
    "data_from",
    "find_checkpoint",
    "ignored_on_resume",
    "load_run",
]

#: the value a setting had in effect before it existed, for checkpoints written without it
LEGACY_SETTINGS = {
    "normalisation": "box",
    "background_normalisation": "box",
    "free_space": "ray",
    "unknown_free_margin": None,
    "unknown_free_guard": 0,
    "mesh_keep_near": 0.0,
    "mesh_free_space": 0.0,
    "tracking_motion": "none",
    "tracking_pose_graph": False,
    "tracking_model": 0,
    "tracking_noise_weights": False,
    "tracking_noise_weights_beyond": None,
    "tracking_smooth_depth": 0,
    "object_keyframe_new_surface": 0.0,
    "keyframe_window": "latest",
    "object_mask_share": 0.0,
}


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
    data = dict(run["data"])
    data["realism"] = Realism(**data["realism"])
    for key in ("path", "poses", "masks"):
        data[key] = Path(data[key]) if data[key] is not None else None
    return DataArgs(**data)


#: RunArgs fields that ``--resume`` takes from the checkpoint instead
RESUMED_FROM_CHECKPOINT = ("data", "config", "out", "checkpoint_every", "views", "overwrite")


def ignored_on_resume(args: RunArgs) -> list[str]:
    """The options given with ``--resume`` that the checkpoint's saved settings override."""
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
