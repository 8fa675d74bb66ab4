"""vMAP's pre-generated Replica format: reader (and the writer the synthetic generator uses).

Layout of a sequence folder::

    rgb/rgb_{i}.png                              8-bit RGB
    depth/depth_{i}.png                          16-bit, metres × 1000 (0 = invalid)
    semantic_instance/semantic_instance_{i}.png  16-bit instance ids (65535 = unknown, an extension)
    semantic_class/semantic_class_{i}.png        16-bit class ids
    traj_w_c.txt                                 one row-major 4×4 camera-to-world per line
    camera.json                                  optional intrinsics (default: vMAP's Replica camera)

Instances whose class is one of Replica's background classes are merged into the background
(instance 0).
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from batchfield.rays import PinholeCamera

from .frames import BACKGROUND, UNKNOWN, Frame, check_pose

#: Replica class ids merged into the background: beams, blinds, curtains, ceiling, floor, pillar,
#: vent, wall, wall-plug, window, rug, switch (as in vMAP's released code)
REPLICA_BACKGROUND_CLASSES = (5, 12, 30, 31, 40, 60, 92, 93, 95, 97, 98, 79)
DEPTH_SCALE = 1000.0
UNKNOWN_U16 = 65535
REPLICA_CAMERA = PinholeCamera(fx=600.0, fy=600.0, cx=599.5, cy=339.5, width=1200, height=680)


def write_replica_frame(root: Path, i: int, images: dict[str, np.ndarray]) -> None:
    """Write one frame's images (keys rgb, depth, instance, semantic) in the Replica layout."""
    for sub in ("rgb", "depth", "semantic_instance", "semantic_class"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    Image.fromarray(images["rgb"]).save(root / "rgb" / f"rgb_{i}.png")
    depth = np.round(np.clip(images["depth"], 0, 65.535) * DEPTH_SCALE).astype(np.uint16)
    Image.fromarray(depth).save(root / "depth" / f"depth_{i}.png")
    inst = np.where(images["instance"] < 0, UNKNOWN_U16, images["instance"]).astype(np.uint16)
    Image.fromarray(inst).save(root / "semantic_instance" / f"semantic_instance_{i}.png")
    Image.fromarray(images["semantic"].astype(np.uint16)).save(
        root / "semantic_class" / f"semantic_class_{i}.png"
    )
    if "gt_instance" in images:  # exact ids beside noisy / shuffled ones (synthetic data only)
        (root / "gt_instance").mkdir(exist_ok=True)
        gt = images["gt_instance"].astype(np.uint16)
        Image.fromarray(gt).save(root / "gt_instance" / f"gt_instance_{i}.png")


def write_replica_meta(root: Path, poses: np.ndarray, camera: PinholeCamera) -> None:
    """Write ``traj_w_c.txt`` and ``camera.json``."""
    np.savetxt(root / "traj_w_c.txt", poses.reshape(len(poses), 16), fmt="%.10f")
    (root / "camera.json").write_text(
        json.dumps({k: getattr(camera, k) for k in ("fx", "fy", "cx", "cy", "width", "height")})
    )


def _read_png(path: Path, bits: int, channels: int) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"missing image {path}")
    try:
        with Image.open(path) as im:
            arr = np.asarray(im)
    except Exception as err:
        raise ValueError(f"cannot read image {path}: {err}") from None
    if bits == 8 and arr.dtype != np.uint8:
        raise ValueError(f"{path} must be an 8-bit image, got {arr.dtype}")
    if bits == 16 and arr.dtype not in (np.uint16, np.int32, np.uint8):
        raise ValueError(f"{path} must be a 16-bit image, got {arr.dtype}")
    if bits == 16 and arr.dtype == np.uint8:
        raise ValueError(f"{path} must be a 16-bit image, got 8-bit")
    if channels == 3 and (arr.ndim != 3 or arr.shape[2] < 3):
        raise ValueError(f"{path} must be an RGB image, got shape {arr.shape}")
    if channels == 1 and arr.ndim != 2:
        raise ValueError(f"{path} must be a single-channel image, got shape {arr.shape}")
    return arr[..., :3] if channels == 3 else arr


class ReplicaReader(Sequence[Frame]):
    """Frames of a sequence in vMAP's Replica format (random access, ``len()``).

    Args:
        root: the sequence folder.
        camera: intrinsics (default: ``camera.json`` in the folder, else vMAP's Replica camera).
        background_classes: class ids merged into the background.

    Raises:
        FileNotFoundError / ValueError: naming the missing folder or file, a count mismatch between
            images and poses, a bad pose (non-finite or not rigid), or an image of the wrong kind.
    """

    def __init__(
        self,
        root: str | Path,
        camera: PinholeCamera | None = None,
        background_classes: Sequence[int] = REPLICA_BACKGROUND_CLASSES,
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"Replica sequence folder {self.root} does not exist")
        for sub in ("rgb", "depth", "semantic_instance", "semantic_class"):
            if not (self.root / sub).is_dir():
                raise FileNotFoundError(f"{self.root}: missing folder {sub}/")
        traj = self.root / "traj_w_c.txt"
        if not traj.is_file():
            raise FileNotFoundError(f"{self.root}: missing trajectory traj_w_c.txt")
        try:
            rows = np.loadtxt(traj, ndmin=2)
        except ValueError as err:
            raise ValueError(f"{traj}: unreadable trajectory: {err}") from None
        if rows.shape[1] != 16:
            raise ValueError(
                f"{traj}: each line must hold 16 numbers (a row-major 4x4), got {rows.shape[1]}"
            )
        self.poses = rows.reshape(-1, 4, 4)
        for i, pose in enumerate(self.poses):
            check_pose(pose, f"{traj} line {i + 1}")
        n_rgb = len(list((self.root / "rgb").glob("rgb_*.png")))
        if n_rgb != len(self.poses):
            raise ValueError(
                f"{self.root}: {n_rgb} images in rgb/ but {len(self.poses)} poses in traj_w_c.txt"
            )
        if camera is None:
            cam_file = self.root / "camera.json"
            camera = (
                PinholeCamera(**json.loads(cam_file.read_text()))
                if cam_file.is_file()
                else REPLICA_CAMERA
            )
        self.camera = camera
        self.background_classes = np.asarray(list(background_classes), dtype=np.int64)
        #: frame timestamps (the format has none: the frame index)
        self.timestamps = np.arange(len(self.poses), dtype=np.float64)

    def __len__(self) -> int:
        return len(self.poses)

    def __getitem__(self, i: int) -> Frame:  # type: ignore[override]
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for {len(self)} frames")
        i = i % len(self)
        r = self.root
        rgb = _read_png(r / "rgb" / f"rgb_{i}.png", 8, 3)
        depth = _read_png(r / "depth" / f"depth_{i}.png", 16, 1).astype(np.float32) / DEPTH_SCALE
        inst = _read_png(r / "semantic_instance" / f"semantic_instance_{i}.png", 16, 1).astype(
            np.int64
        )
        cls = _read_png(r / "semantic_class" / f"semantic_class_{i}.png", 16, 1).astype(np.int32)
        H, W = self.camera.height, self.camera.width
        for name, arr in (
            ("rgb", rgb),
            ("depth", depth),
            ("semantic_instance", inst),
            ("semantic_class", cls),
        ):
            if arr.shape[:2] != (H, W):
                raise ValueError(
                    f"{r / name}: frame {i} is {arr.shape[1]}x{arr.shape[0]}, the camera is {W}x{H}"
                )
        unknown = inst == UNKNOWN_U16
        inst = np.where(np.isin(cls, self.background_classes), BACKGROUND, inst)
        inst = np.where(unknown, UNKNOWN, inst).astype(np.int32)
        return Frame(
            np.ascontiguousarray(rgb),
            depth,
            inst,
            cls,
            self.poses[i].astype(np.float64),
            self.camera,
            i,
            float(i),
        )

    def __iter__(self) -> Iterator[Frame]:
        return (self[i] for i in range(len(self)))
