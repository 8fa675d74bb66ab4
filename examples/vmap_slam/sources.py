"""Where a run reads from and runs on: ``--device`` checked, ``--data`` opened as a reader (the
synthetic scene generated when needed; external poses and masks applied), a synthetic scene's exact
instance ids, and whether the fields ran in batchfield's fused CPU kernel."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

import batchfield as bf

from .data import (
    ExternalMasks,
    ExternalPoses,
    Frame,
    ImapReplicaReader,
    ReplicaReader,
    ScanNetReader,
    TumReader,
    generate,
)

if TYPE_CHECKING:
    from .args import DataArgs

__all__ = ["READERS", "fused_kernel_status", "gt_instance", "open_reader", "parse_device"]

READERS = {
    "replica": ReplicaReader,
    "replica-imap": ImapReplicaReader,
    "scannet": ScanNetReader,
    "tum": TumReader,
}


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


def class_names(root: Path) -> dict[int, str]:
    """The semantic class names of a sequence, ``{class id: name}``, where the sequence gives
    them (a synthetic scene's ``scene.json``); empty where it does not (objects are then labelled
    by their class id)."""
    path = Path(root) / "scene.json"
    try:
        classes = json.loads(path.read_text()).get("classes", {}) if path.is_file() else {}
        return {int(i): str(name) for name, i in classes.items()}
    except (OSError, ValueError, TypeError, AttributeError):
        return {}


def exact_poses(root: Path) -> np.ndarray | None:
    """A synthetic scene's exact camera poses ``[N, 4, 4]`` (its ``traj_gt.txt``, written when
    pose noise was added to ``traj_w_c.txt``), or ``None``: the sequence's poses are the truth."""
    path = Path(root) / "traj_gt.txt"
    if not path.is_file():
        return None
    return np.loadtxt(path, dtype=np.float64).reshape(-1, 4, 4)


def true_pose(frame: Frame, exact: np.ndarray | None, has_poses: bool = True) -> np.ndarray | None:
    """The frame's true camera-to-world pose (float64): from ``exact`` (:func:`exact_poses`) where
    the sequence has exact ones, else the frame's own; ``None`` for a sequence with no poses."""
    if not has_poses:
        return None
    return np.asarray(exact[int(frame.index)] if exact is not None else frame.pose, np.float64)


def fused_kernel_status(device: torch.device) -> dict:
    """Whether the fields ran in batchfield's fused CPU kernel, and if not, why."""
    if torch.device(device).type != "cpu":
        return {"used": False, "reason": f"device {device} (the kernel is CPU-only)"}
    kernel = bf.fused.fused_kernel()
    return {"used": kernel is not None, "reason": None if kernel else bf.fused.fused_kernel_error()}


def gt_instance(folder: Path, index: int, fallback: np.ndarray) -> np.ndarray:
    """The exact instance ids of frame ``index`` (a synthetic scene's ``gt_instance/``), or
    ``fallback`` when the scene has none (ids not shuffled)."""
    from PIL import Image

    path = folder / f"gt_instance_{index}.png"
    return np.asarray(Image.open(path)).astype(np.int64) if path.exists() else fallback
