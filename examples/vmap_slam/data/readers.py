"""Readers for the iMAP/NICE-SLAM Replica layout, ScanNet and TUM RGB-D, and wrappers that take
poses from an external trajectory (TUM format, as ORB-SLAM3 writes it) or masks from an offline
2-D instance segmenter.

Every reader is a sequence of :class:`~frames.Frame` (``len()``, random access). Problems in the
data give one clear error naming the file; where a real dataset needs it (ScanNet's invalid poses)
frames are skipped and the skips are logged with a count.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from batchfield.rays import PinholeCamera

from .frames import UNKNOWN, Frame, check_pose
from .replica import REPLICA_CAMERA, UNKNOWN_U16, _read_png

log = logging.getLogger(__name__)

#: TUM RGB-D cameras (640×480)
TUM_CAMERAS = {
    "fr1": PinholeCamera(517.3, 516.5, 318.6, 255.3, 640, 480),
    "fr2": PinholeCamera(520.9, 521.0, 325.1, 249.7, 640, 480),
    "fr3": PinholeCamera(535.4, 539.2, 320.1, 247.6, 640, 480),
}
#: NYU40 classes of ScanNet's label-filt merged into the background: wall, floor, window, blinds,
#: curtain, floor mat, ceiling
SCANNET_BACKGROUND_CLASSES = (1, 2, 9, 13, 16, 20, 22)


def _require(path: Path, what: str) -> Path:
    if not path.exists():
        raise FileNotFoundError(f"missing {what}: {path}")
    return path


def _read_rgb(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    _require(path, "colour image")
    try:
        with Image.open(path) as im:
            im = im.convert("RGB")
            if size is not None and im.size != size:
                im = im.resize(size, Image.BILINEAR)
            return np.asarray(im, dtype=np.uint8).copy()
    except OSError as err:
        raise ValueError(f"cannot read image {path}: {err}") from None


def _check_size(path: Path, arr: np.ndarray, camera: PinholeCamera) -> None:
    if arr.shape[:2] != (camera.height, camera.width):
        raise ValueError(
            f"{path} is {arr.shape[1]}x{arr.shape[0]}, the camera is {camera.width}x{camera.height}"
        )


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """``[..., 4]`` quaternions ``(qx, qy, qz, qw)`` → ``[..., 3, 3]`` rotations (normalised first)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def read_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read ``timestamp tx ty tz qx qy qz qw`` lines (``#`` comments) → ``(times [N], poses [N, 4, 4])``.

    Raises:
        ValueError: naming the file and line for malformed or non-finite entries.
    """
    path = _require(Path(path), "trajectory")
    times, poses = [], []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            vals = np.array([float(v) for v in line.split()])
        except ValueError:
            raise ValueError(f"{path} line {n}: not numbers: {line[:60]!r}") from None
        if vals.shape != (8,) or not np.isfinite(vals).all() or np.linalg.norm(vals[4:]) < 1e-9:
            raise ValueError(
                f"{path} line {n}: expected 'timestamp tx ty tz qx qy qz qw' with finite values"
            )
        pose = np.eye(4)
        pose[:3, :3] = quaternion_to_matrix(vals[4:])
        pose[:3, 3] = vals[1:4]
        times.append(vals[0])
        poses.append(pose)
    if not poses:
        raise ValueError(f"{path}: no poses")
    return np.array(times), np.stack(poses)


def write_tum_trajectory(path: str | Path, times: np.ndarray, poses: np.ndarray) -> None:
    """Write poses in TUM format (rotation → quaternion)."""
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, pose in zip(times, poses):
        q = _matrix_to_quaternion(pose[:3, :3])
        lines.append(" ".join(f"{v:.9f}" for v in [t, *pose[:3, 3], *q]))
    Path(path).write_text("\n".join(lines) + "\n")


def _matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    w = np.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = np.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2
    y = np.sqrt(max(0.0, 1 - r[0, 0] + r[1, 1] - r[2, 2])) / 2
    z = np.sqrt(max(0.0, 1 - r[0, 0] - r[1, 1] + r[2, 2])) / 2
    x = np.copysign(x, r[2, 1] - r[1, 2])
    y = np.copysign(y, r[0, 2] - r[2, 0])
    z = np.copysign(z, r[1, 0] - r[0, 1])
    return np.array([x, y, z, w])


def associate(a: np.ndarray, b: np.ndarray, max_dt: float = 0.02) -> np.ndarray:
    """For each time in ``a``, the index of the nearest time in ``b`` within ``max_dt`` (−1 if none)."""
    order = np.argsort(b)
    bs = b[order]
    pos = np.clip(np.searchsorted(bs, a), 1, len(bs) - 1) if len(bs) > 1 else np.zeros(len(a), int)
    cand = np.stack([pos - 1, pos], -1) if len(bs) > 1 else pos[:, None]
    dt = np.abs(bs[cand] - a[:, None])
    best = cand[np.arange(len(a)), dt.argmin(-1)]
    return np.where(dt.min(-1) <= max_dt, order[best], -1)


def _blank_labels(camera: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
    shape = (camera.height, camera.width)
    return np.zeros(shape, np.int32), np.zeros(shape, np.int32)


class ImapReplicaReader(Sequence[Frame]):
    """Replica in the iMAP / NICE-SLAM layout: ``results/frame{i:06d}.jpg``,
    ``results/depth{i:06d}.png`` (16-bit, metres × 6553.5), ``traj.txt`` (row-major 4×4
    camera-to-world per line). There are no instance masks (iMAP mode, or :class:`ExternalMasks`)."""

    DEPTH_SCALE = 6553.5

    def __init__(self, root: str | Path, camera: PinholeCamera = REPLICA_CAMERA) -> None:
        self.root = Path(root)
        results = _require(self.root / "results", "folder")
        traj = _require(self.root / "traj.txt", "trajectory")
        rows = np.loadtxt(traj, ndmin=2)
        if rows.shape[1] != 16:
            raise ValueError(f"{traj}: each line must hold 16 numbers, got {rows.shape[1]}")
        self.poses = rows.reshape(-1, 4, 4)
        for i, pose in enumerate(self.poses):
            check_pose(pose, f"{traj} line {i + 1}")
        n = len(list(results.glob("frame*.jpg")))
        if n != len(self.poses):
            raise ValueError(f"{results}: {n} colour images but {len(self.poses)} poses in {traj}")
        self.camera = camera
        self.timestamps = np.arange(len(self.poses), dtype=np.float64)

    def __len__(self) -> int:
        return len(self.poses)

    def __getitem__(self, i: int) -> Frame:  # type: ignore[override]
        if not 0 <= i < len(self):
            raise IndexError(f"frame {i} out of range for {len(self)} frames")
        rgb_path = self.root / "results" / f"frame{i:06d}.jpg"
        depth_path = self.root / "results" / f"depth{i:06d}.png"
        rgb = _read_rgb(rgb_path)
        depth = _read_png(depth_path, 16, 1).astype(np.float32) / self.DEPTH_SCALE
        _check_size(rgb_path, rgb, self.camera)
        _check_size(depth_path, depth, self.camera)
        inst, sem = _blank_labels(self.camera)
        return Frame(rgb, depth, inst, sem, self.poses[i].copy(), self.camera, i, float(i))


class ScanNetReader(Sequence[Frame]):
    """ScanNet exported from ``.sens``: ``color/{i}.jpg`` (resized to the depth resolution),
    ``depth/{i}.png`` (16-bit mm), ``pose/{i}.txt``, ``intrinsic/intrinsic_depth.txt``,
    ``instance-filt/{i}.png`` and ``label-filt/{i}.png``; background classes merged.

    Frames whose pose is not finite (ScanNet marks lost tracking with ``-inf``) are skipped; the
    number skipped is logged and kept in :attr:`skipped`.
    """

    def __init__(
        self, root: str | Path, background_classes: Sequence[int] = SCANNET_BACKGROUND_CLASSES
    ) -> None:
        self.root = Path(root)
        for sub in ("color", "depth", "pose", "intrinsic"):
            _require(self.root / sub, "folder")
        k_path = _require(self.root / "intrinsic" / "intrinsic_depth.txt", "intrinsics")
        K = np.loadtxt(k_path)
        if K.shape not in ((4, 4), (3, 3)):
            raise ValueError(f"{k_path}: expected a 3x3 or 4x4 matrix, got {K.shape}")
        ids = sorted(int(p.stem) for p in (self.root / "depth").glob("*.png"))
        if not ids:
            raise ValueError(f"{self.root / 'depth'}: no depth images")
        with Image.open(self.root / "depth" / f"{ids[0]}.png") as im:
            W, H = im.size
        self.camera = PinholeCamera(
            float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), W, H
        )
        self.ids, self.poses, self.skipped = [], [], 0
        for i in ids:
            pose = np.loadtxt(_require(self.root / "pose" / f"{i}.txt", "pose"))
            if pose.shape != (4, 4) or not np.isfinite(pose).all():
                self.skipped += 1
                continue
            check_pose(pose, str(self.root / "pose" / f"{i}.txt"), tol=1e-3)
            self.ids.append(i)
            self.poses.append(pose)
        if self.skipped:
            log.warning("%s: skipped %d frames with invalid poses", self.root, self.skipped)
        self.timestamps = np.array(self.ids, dtype=np.float64)
        self.background_classes = np.asarray(list(background_classes))

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, k: int) -> Frame:  # type: ignore[override]
        if not 0 <= k < len(self):
            raise IndexError(f"frame {k} out of range for {len(self)} frames")
        i, cam = self.ids[k], self.camera
        rgb = _read_rgb(self.root / "color" / f"{i}.jpg", size=(cam.width, cam.height))
        depth_path = self.root / "depth" / f"{i}.png"
        depth = _read_png(depth_path, 16, 1).astype(np.float32) / 1000.0
        _check_size(depth_path, depth, cam)
        inst, sem = _blank_labels(cam)
        inst_path, label_path = (
            self.root / "instance-filt" / f"{i}.png",
            self.root / "label-filt" / f"{i}.png",
        )
        if inst_path.exists() and label_path.exists():
            inst = self._label(inst_path).astype(np.int32)
            sem = self._label(label_path).astype(np.int32)
            inst = np.where(np.isin(sem, self.background_classes), 0, inst).astype(np.int32)
        return Frame(rgb, depth, inst, sem, np.asarray(self.poses[k], np.float64), cam, i, float(i))

    def _label(self, path: Path) -> np.ndarray:
        with Image.open(path) as im:
            arr = np.asarray(im)
        if arr.ndim != 2:
            raise ValueError(f"{path} must be a single-channel label image, got shape {arr.shape}")
        if arr.shape != (self.camera.height, self.camera.width):  # labels come at colour resolution
            with Image.open(path) as im:
                arr = np.asarray(im.resize((self.camera.width, self.camera.height), Image.NEAREST))
        return arr


def _read_list(path: Path) -> tuple[np.ndarray, list[str]]:
    times, names = [], []
    for n, line in enumerate(_require(path, "file list").read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            times.append(float(parts[0]))
            names.append(parts[1])
        except (IndexError, ValueError):
            raise ValueError(f"{path} line {n}: expected 'timestamp filename'") from None
    return np.array(times), names


class TumReader(Sequence[Frame]):
    """TUM RGB-D: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt``; colour, depth and poses are
    associated by timestamp within ``max_dt`` (20 ms); depth is 16-bit metres × 5000.

    Args:
        root: the sequence folder.
        camera: intrinsics or a preset name (``"fr1"``, ``"fr2"``, ``"fr3"``; default: guessed from
            the folder name, else fr1).
    """

    DEPTH_SCALE = 5000.0

    def __init__(
        self, root: str | Path, camera: PinholeCamera | str | None = None, max_dt: float = 0.02
    ) -> None:
        self.root = Path(root)
        if camera is None:
            camera = next((k for k in TUM_CAMERAS if k in self.root.name), "fr1")
        self.camera = TUM_CAMERAS[camera] if isinstance(camera, str) else camera
        rgb_t, self.rgb_files = _read_list(self.root / "rgb.txt")
        depth_t, depth_files = _read_list(self.root / "depth.txt")
        pose_t, poses = read_tum_trajectory(self.root / "groundtruth.txt")
        d_idx = associate(rgb_t, depth_t, max_dt)
        p_idx = associate(rgb_t, pose_t, max_dt)
        keep = np.nonzero((d_idx >= 0) & (p_idx >= 0))[0]
        if len(keep) == 0:
            raise ValueError(
                f"{self.root}: no colour image has depth and a pose within {max_dt * 1000:.0f} ms"
            )
        self.times = self.timestamps = rgb_t[keep]
        self.rgb_files = [self.rgb_files[k] for k in keep]
        self.depth_files = [depth_files[d_idx[k]] for k in keep]
        self.poses = poses[p_idx[keep]]

    def __len__(self) -> int:
        return len(self.times)

    def __getitem__(self, k: int) -> Frame:  # type: ignore[override]
        if not 0 <= k < len(self):
            raise IndexError(f"frame {k} out of range for {len(self)} frames")
        rgb_path, depth_path = self.root / self.rgb_files[k], self.root / self.depth_files[k]
        rgb = _read_rgb(rgb_path)
        depth = _read_png(depth_path, 16, 1).astype(np.float32) / self.DEPTH_SCALE
        _check_size(rgb_path, rgb, self.camera)
        _check_size(depth_path, depth, self.camera)
        inst, sem = _blank_labels(self.camera)
        return Frame(
            rgb, depth, inst, sem, self.poses[k].copy(), self.camera, k, float(self.times[k])
        )


class ExternalPoses(Sequence[Frame]):
    """Frames of ``reader`` with poses from a TUM-format trajectory (e.g. ORB-SLAM3's), associated
    by timestamp within ``max_dt``; frames without a pose are dropped (count in :attr:`dropped`)."""

    def __init__(
        self, reader: Sequence[Frame], trajectory: str | Path, max_dt: float = 0.02
    ) -> None:
        self.reader = reader
        self.camera = getattr(reader, "camera", None)
        times, self.poses = read_tum_trajectory(trajectory)
        if hasattr(reader, "timestamps"):
            frame_times = np.asarray(reader.timestamps, dtype=np.float64)
        else:
            frame_times = np.array([reader[k].timestamp for k in range(len(reader))])
        idx = associate(frame_times, times, max_dt)
        self.frames = np.nonzero(idx >= 0)[0]
        self.pose_index = idx[self.frames]
        self.dropped = len(reader) - len(self.frames)
        if self.dropped:
            log.warning(
                "%s: %d frames have no pose within %.0f ms", trajectory, self.dropped, max_dt * 1000
            )

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, k: int) -> Frame:  # type: ignore[override]
        f = self.reader[int(self.frames[k])]
        f.pose = self.poses[self.pose_index[k]].copy()
        return f


class ExternalMasks(Sequence[Frame]):
    """Frames of ``reader`` with instance masks from an offline 2-D instance segmenter.

    Format of ``folder``: per frame index ``i``, ``{i:06d}.png`` — 16-bit instance ids (0 background,
    65535 unknown) — and ``{i:06d}.json`` — ``{"instances": [{"id": 3, "class_id": 56,
    "class_name": "chair", "score": 0.91}, …]}``. Instances below ``min_score`` become background;
    the semantic image takes each instance's ``class_id``.
    """

    def __init__(self, reader: Sequence[Frame], folder: str | Path, min_score: float = 0.0) -> None:
        self.camera = getattr(reader, "camera", None)
        self.reader, self.folder, self.min_score = (
            reader,
            _require(Path(folder), "mask folder"),
            min_score,
        )

    def __len__(self) -> int:
        return len(self.reader)

    def __getitem__(self, k: int) -> Frame:  # type: ignore[override]
        f = self.reader[k]
        png, meta_path = self.folder / f"{f.index:06d}.png", self.folder / f"{f.index:06d}.json"
        ids = _read_png(png, 16, 1).astype(np.int64)
        _check_size(png, ids, f.camera)
        try:
            meta = json.loads(_require(meta_path, "mask labels").read_text())
            entries = {int(e["id"]): e for e in meta["instances"]}
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{meta_path}: malformed labels ({err})") from None
        inst = np.where(ids == UNKNOWN_U16, UNKNOWN, ids)
        sem = np.zeros_like(inst)
        for i in np.unique(inst):
            if i <= 0:
                continue
            e = entries.get(int(i))
            if e is None:
                raise ValueError(f"{png}: instance {i} has no entry in {meta_path}")
            if float(e.get("score", 1.0)) < self.min_score:
                inst = np.where(inst == i, 0, inst)
            else:
                sem = np.where(inst == i, int(e["class_id"]), sem)
        f.instance, f.semantic = inst.astype(np.int32), sem.astype(np.int32)
        return f
