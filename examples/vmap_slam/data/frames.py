"""The one frame type every reader produces, and a small prefetching loader."""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from batchfield.rays import PinholeCamera

#: instance id of the background, and of pixels whose instance is not labelled (e.g. mask
#: borders); not to be confused with :data:`batchfield.losses.UNKNOWN`, a pixel's *state* for
#: one model (made from these ids: ``UNLABELLED`` pixels are ``UNKNOWN`` to every model)
BACKGROUND, UNLABELLED = 0, -1


@dataclass
class Frame:
    """One RGB-D frame with instance masks and its camera.

    Attributes:
        rgb: ``uint8 [H, W, 3]``.
        depth: ``float32 [H, W]`` z-depth in metres, 0 where invalid.
        instance: ``int32 [H, W]``, 0 = background, −1 = unknown, > 0 = object instances.
        semantic: ``int32 [H, W]`` semantic class ids.
        pose: ``float64 [4, 4]`` camera-to-world (OpenCV camera axes).
        camera: pinhole intrinsics.
        index: frame number in the sequence.
        timestamp: seconds (the frame index when the format has none).
    """

    rgb: np.ndarray
    depth: np.ndarray
    instance: np.ndarray
    semantic: np.ndarray
    pose: np.ndarray
    camera: PinholeCamera
    index: int
    timestamp: float

    def __post_init__(self) -> None:
        H, W = self.camera.height, self.camera.width
        checks = (
            ("rgb", self.rgb, np.uint8, (H, W, 3)),
            ("depth", self.depth, np.float32, (H, W)),
            ("instance", self.instance, np.int32, (H, W)),
            ("semantic", self.semantic, np.int32, (H, W)),
            ("pose", self.pose, np.float64, (4, 4)),
        )
        for name, value, dtype, shape in checks:
            if not isinstance(value, np.ndarray) or value.dtype != dtype or value.shape != shape:
                got = (
                    f"{value.dtype} {value.shape}"
                    if isinstance(value, np.ndarray)
                    else type(value).__name__
                )
                raise ValueError(
                    f"frame {self.index}: {name} must be {np.dtype(dtype)} {shape}, got {got}"
                )
        check_pose(self.pose, f"frame {self.index}")
        if not np.isfinite(self.depth).all() or (self.depth < 0).any():
            raise ValueError(f"frame {self.index}: depth must be finite and non-negative")


def check_pose(pose: np.ndarray, where: str, tol: float = 1e-4, what: str = "pose") -> None:
    """Raise a ValueError naming ``where`` (and ``what``) unless ``pose`` is a finite rigid 4×4
    transform: an orthonormal rotation of determinant 1, a last row ``0 0 0 1``."""
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise ValueError(f"{where}: {what} must be a finite 4x4 matrix")
    rot = pose[:3, :3]
    if (
        np.abs(rot @ rot.T - np.eye(3)).max() > tol
        or abs(np.linalg.det(rot) - 1) > tol
        or np.abs(pose[3] - [0, 0, 0, 1]).max() > tol
    ):
        raise ValueError(
            f"{where}: {what} is not a rigid transform (rotation not orthonormal or last row not "
            "0 0 0 1)"
        )


class PrefetchLoader:
    """Iterate over frames while a background thread reads the next ones (disk reads overlap training).

    Args:
        frames: a reader (any sequence of frames).
        indices: which frames, in order (default: all).
        depth: how many frames to read ahead.
    """

    def __init__(
        self, frames: Sequence[Frame], indices: Iterable[int] | None = None, depth: int = 4
    ) -> None:
        self.frames = frames
        self.indices = list(range(len(frames))) if indices is None else list(indices)
        self.depth = max(1, depth)

    def __len__(self) -> int:
        return len(self.indices)

    def __iter__(self) -> Iterator[Frame]:
        q: queue.Queue = queue.Queue(maxsize=self.depth)
        stop = threading.Event()
        done = object()

        def work() -> None:
            try:
                for i in self.indices:
                    if stop.is_set():
                        return
                    q.put(self.frames[i])
                q.put(done)
            except BaseException as err:  # hand reader errors to the consumer
                q.put(err)

        thread = threading.Thread(target=work, daemon=True)
        thread.start()
        try:
            while True:
                item = q.get()
                if item is done:
                    return
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()
            while thread.is_alive():
                try:
                    q.get_nowait()
                except queue.Empty:
                    thread.join(timeout=0.05)
