"""Readers for the iMAP/NICE-SLAM Replica layout, ScanNet and TUM RGB-D, and wrappers that take
poses from an external trajectory (TUM format, as ORB-SLAM3 writes it) or masks from an offline
2-D instance segmenter.

Every reader is a sequence of :class:`~frames.Frame` (``len()``, random access). Problems in the
data give one clear, one-line error (``ValueError``, or ``FileNotFoundError`` for a missing file)
naming the file and, where it helps, the line or JSON key. Where a real dataset needs it frames are
dropped — ScanNet's invalid poses, TUM frames without depth or pose within ``max_dt``, frames without
an external pose — and each reader then warns once (:class:`DroppedFramesWarning`) with the count
and the reason; a sequence with no frame left is an error.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from batchfield.rays import PinholeCamera

from .frames import UNLABELLED, Frame, check_pose
from .replica import (
    REPLICA_CAMERA,
    UNKNOWN_U16,
    _as_int,
    _image_error,
    _is_number,
    _read_json,
    _read_number_rows,
    _read_png,
    _read_pose_lines,
    _read_text,
    _show,
    read_camera_json,
)

#: TUM RGB-D cameras (640×480)
TUM_CAMERAS = {
    "fr1": PinholeCamera(517.3, 516.5, 318.6, 255.3, 640, 480),
    "fr2": PinholeCamera(520.9, 521.0, 325.1, 249.7, 640, 480),
    "fr3": PinholeCamera(535.4, 539.2, 320.1, 247.6, 640, 480),
}
#: NYU40 classes of ScanNet's label-filt merged into the background: wall, floor, window, blinds,
#: curtain, floor mat, ceiling
SCANNET_BACKGROUND_CLASSES = (1, 2, 9, 13, 16, 20, 22)


class DroppedFramesWarning(UserWarning):
    """A reader dropped frames (the message gives the count and the reason)."""


def _warn_dropped(where: object, dropped: int, total: int, reason: str) -> None:
    warnings.warn(
        f"{where}: {dropped} of {total} frames dropped: {reason}",
        DroppedFramesWarning,
        stacklevel=3,
    )


def _require(path: Path, what: str) -> Path:
    if not path.exists():
        raise FileNotFoundError(f"missing {what}: {path}")
    return path


def _require_folder(path: Path, what: str) -> Path:
    _require(path, what)
    if not path.is_dir():
        raise ValueError(f"{path}: expected a folder (the {what}), found a file")
    return path


def _read_rgb(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    _require(path, "colour image")
    try:
        with Image.open(path) as im:
            im.load()
            im = im.convert("RGB")
            if size is not None and im.size != size:
                im = im.resize(size, Image.BILINEAR)
            return np.asarray(im, dtype=np.uint8).copy()
    except Exception as err:
        raise _image_error(path, err) from None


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
    path = Path(path)
    times, poses = [], []
    for n, line in enumerate(_read_text(path, "trajectory").splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            vals = np.array([float(v) for v in line.split()])
        except ValueError:
            raise ValueError(f"{path} line {n}: not numbers: {line[:60]!r}") from None
        if vals.shape != (8,) or not np.isfinite(vals).all():
            raise ValueError(
                f"{path} line {n}: expected 8 finite numbers 'timestamp tx ty tz qx qy qz qw', "
                f"got {vals.size} {'numbers' if np.isfinite(vals).all() else 'with inf/NaN'}"
            )
        if np.linalg.norm(vals[4:]) < 1e-9:
            raise ValueError(f"{path} line {n}: the quaternion qx qy qz qw is zero")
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
    camera-to-world per line). There are no instance masks (iMAP mode, or :class:`ExternalMasks`).

    Raises:
        FileNotFoundError / ValueError: naming the missing folder or file, a ``traj.txt`` line that
            is not 16 finite numbers forming a rigid transform, a count mismatch between images and
            poses, or (reading a frame) an image that cannot be decoded or has the wrong size.
    """

    DEPTH_SCALE = 6553.5

    def __init__(self, root: str | Path, camera: PinholeCamera = REPLICA_CAMERA) -> None:
        self.root = _require_folder(Path(root), "iMAP Replica sequence folder")
        results = _require_folder(self.root / "results", "results folder")
        traj = _require(self.root / "traj.txt", "trajectory")
        self.poses = _read_pose_lines(traj)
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


def _read_scannet_intrinsics(path: Path) -> np.ndarray:
    """``intrinsic_depth.txt``: a 3×3 or 4×4 matrix with finite entries and positive focal lengths."""
    rows = _read_number_rows(_require(path, "intrinsics"), "intrinsics")
    if len(rows) not in (3, 4):
        raise ValueError(f"{path}: expected a 3x3 or 4x4 matrix, got {len(rows)} lines of numbers")
    for n, values in rows:
        if values.size != len(rows):
            raise ValueError(
                f"{path} line {n}: expected {len(rows)} numbers (a {len(rows)}x{len(rows)} "
                f"matrix), got {values.size}"
            )
        if not np.isfinite(values).all():
            raise ValueError(f"{path} line {n}: intrinsics must be finite (inf or NaN found)")
    K = np.stack([values for _, values in rows])
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(
            f"{path}: focal lengths must be positive, got fx={K[0, 0]:g} (line {rows[0][0]}), "
            f"fy={K[1, 1]:g} (line {rows[1][0]})"
        )
    return K


class ScanNetReader(Sequence[Frame]):
    """ScanNet exported from ``.sens``: ``color/{i}.jpg`` (resized to the depth resolution),
    ``depth/{i}.png`` (16-bit mm), ``pose/{i}.txt``, ``intrinsic/intrinsic_depth.txt``,
    ``instance-filt/{i}.png`` and ``label-filt/{i}.png``; background classes merged.

    Frames whose pose is not finite (ScanNet marks lost tracking with ``-inf``) are dropped, with one
    :class:`DroppedFramesWarning` giving the count; the count is kept in :attr:`skipped`.

    A folder without ``pose/`` is a sequence with no poses: :attr:`has_poses` is ``False``, every
    frame's pose is the identity (a placeholder), and ``vmap-slam run`` needs ``--tracking
    odometry`` or ``--data.poses`` for it.

    Raises:
        FileNotFoundError / ValueError: naming the missing folder or file, a depth image whose name
            is not a frame number, an intrinsics or pose file that does not parse (file and line),
            a finite pose that is not rigid, no frame left after dropping invalid poses, or
            (reading a frame) an image that cannot be decoded or has the wrong size, or an
            instance image without its label image (or the other way round).
    """

    def __init__(
        self, root: str | Path, background_classes: Sequence[int] = SCANNET_BACKGROUND_CLASSES
    ) -> None:
        self.root = _require_folder(Path(root), "ScanNet sequence folder")
        #: whether the sequence has poses of its own (a ``pose/`` folder)
        self.has_poses = (self.root / "pose").is_dir()
        for sub in ("color", "depth", "intrinsic") + (("pose",) if self.has_poses else ()):
            _require_folder(self.root / sub, f"{sub}/ folder")
        K = _read_scannet_intrinsics(self.root / "intrinsic" / "intrinsic_depth.txt")
        ids = []
        for p in (self.root / "depth").glob("*.png"):
            if not p.stem.isdigit():
                raise ValueError(f"{p}: ScanNet depth images are named by frame number ({{i}}.png)")
            ids.append(int(p.stem))
        ids.sort()
        if not ids:
            raise ValueError(f"{self.root / 'depth'}: no depth images")
        H, W = _read_png(self.root / "depth" / f"{ids[0]}.png", 16, 1).shape
        self.camera = PinholeCamera(
            float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), W, H
        )
        self.ids, self.poses, self.skipped = [], [], 0
        for i in ids:
            if not self.has_poses:
                self.ids.append(i)
                self.poses.append(np.eye(4))
                continue
            path = _require(self.root / "pose" / f"{i}.txt", "pose")
            rows = _read_number_rows(path, "pose")
            if len(rows) != 4 or any(values.size != 4 for _, values in rows):
                raise ValueError(
                    f"{path}: expected a 4x4 camera-to-world matrix (4 lines of 4 numbers), "
                    f"got {len(rows)} lines with {[values.size for _, values in rows]} numbers"
                )
            pose = np.stack([values for _, values in rows])
            if not np.isfinite(pose).all():  # ScanNet's mark for lost tracking
                self.skipped += 1
                continue
            check_pose(pose, str(path), tol=1e-3)
            self.ids.append(i)
            self.poses.append(pose)
        if not self.ids:
            raise ValueError(
                f"{self.root}: no frame left after dropping invalid poses "
                f"(all {len(ids)} files in pose/ hold inf or NaN)"
            )
        if self.skipped:
            _warn_dropped(
                self.root,
                self.skipped,
                len(ids),
                "invalid pose (inf or NaN in pose/*.txt, ScanNet's mark for lost tracking)",
            )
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
        if inst_path.exists() != label_path.exists():
            have, lack = (inst_path, label_path) if inst_path.exists() else (label_path, inst_path)
            raise FileNotFoundError(f"missing label image: {lack} (its pair {have} exists)")
        if inst_path.exists():
            inst = self._label(inst_path).astype(np.int32)
            sem = self._label(label_path).astype(np.int32)
            inst = np.where(np.isin(sem, self.background_classes), 0, inst).astype(np.int32)
        return Frame(rgb, depth, inst, sem, np.asarray(self.poses[k], np.float64), cam, i, float(i))

    def _label(self, path: Path) -> np.ndarray:
        size = (self.camera.width, self.camera.height)
        try:
            with Image.open(path) as im:
                im.load()
                if im.size != size:  # labels come at colour resolution
                    im = im.resize(size, Image.NEAREST)
                arr = np.asarray(im)
        except Exception as err:
            raise _image_error(path, err) from None
        if arr.ndim != 2 or arr.dtype.kind not in "ui":
            raise ValueError(
                f"{path} must be a single-channel integer label image, got {arr.dtype} {arr.shape}"
            )
        return arr


def _read_list(path: Path) -> tuple[np.ndarray, list[str]]:
    times, names = [], []
    for n, line in enumerate(_read_text(path, "file list").splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            t = float(parts[0])
            name = parts[1]
        except (IndexError, ValueError):
            raise ValueError(f"{path} line {n}: expected 'timestamp filename'") from None
        if not math.isfinite(t):
            raise ValueError(f"{path} line {n}: the timestamp must be finite, got {parts[0]}")
        times.append(t)
        names.append(name)
    if not names:
        raise ValueError(f"{path}: no entries (expected 'timestamp filename' lines)")
    return np.array(times), names


class TumReader(Sequence[Frame]):
    """TUM RGB-D: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt``; colour, depth and poses are
    associated by timestamp within ``max_dt`` (20 ms); depth is 16-bit metres × 5000. Colour frames
    without a depth image or a pose within ``max_dt`` are dropped, with one
    :class:`DroppedFramesWarning` giving the counts (kept in :attr:`dropped`).

    The intrinsics: ``camera`` if given, else the folder's ``camera.json`` (``fx fy cx cy width
    height``, as the Replica layout's) if it has one, else the TUM preset the folder name names.

    A folder without ``groundtruth.txt`` (your own capture) is a sequence with no poses:
    :attr:`has_poses` is ``False``, every frame's pose is the identity (a placeholder), and
    ``vmap-slam run`` needs ``--tracking odometry`` or ``--data.poses`` for it.

    Args:
        root: the sequence folder.
        camera: intrinsics or a preset name (``"fr1"``, ``"fr2"``, ``"fr3"``; default: guessed from
            the folder name, else fr1).

    Raises:
        FileNotFoundError / ValueError: naming the missing folder or file, a list or trajectory
            line that does not parse (file and line), an empty list, no frame left after the
            association, or (reading a frame) an image that cannot be decoded or has the wrong size.
    """

    DEPTH_SCALE = 5000.0

    def __init__(
        self, root: str | Path, camera: PinholeCamera | str | None = None, max_dt: float = 0.02
    ) -> None:
        self.root = _require_folder(Path(root), "TUM sequence folder")
        if camera is None and (self.root / "camera.json").is_file():
            camera = read_camera_json(self.root / "camera.json")
        if camera is None:
            camera = next((k for k in TUM_CAMERAS if k in self.root.name), "fr1")
        if isinstance(camera, str) and camera not in TUM_CAMERAS:
            raise ValueError(
                f"unknown TUM camera {camera!r}: expected one of {sorted(TUM_CAMERAS)}"
            )
        self.camera = TUM_CAMERAS[camera] if isinstance(camera, str) else camera
        rgb_t, self.rgb_files = _read_list(self.root / "rgb.txt")
        depth_t, depth_files = _read_list(self.root / "depth.txt")
        #: whether the sequence has poses of its own (a ``groundtruth.txt``)
        self.has_poses = (self.root / "groundtruth.txt").exists()
        d_idx = associate(rgb_t, depth_t, max_dt)
        if self.has_poses:
            pose_t, poses = read_tum_trajectory(self.root / "groundtruth.txt")
            p_idx = associate(rgb_t, pose_t, max_dt)
        else:
            poses = np.eye(4)[None].repeat(len(rgb_t), 0)
            p_idx = np.arange(len(rgb_t))
        keep = np.nonzero((d_idx >= 0) & (p_idx >= 0))[0]
        ms = f"{max_dt * 1000:.0f} ms"
        no_depth, no_pose = int((d_idx < 0).sum()), int((p_idx < 0).sum())
        counts = ", ".join(
            [f"{no_depth} without a depth image"] * bool(no_depth)
            + [f"{no_pose} without a ground-truth pose"] * bool(no_pose)
        )
        counts = f"{counts} within {ms}"
        if len(keep) == 0:
            raise ValueError(
                f"{self.root}: no frame left: no colour image has a depth image and a pose within "
                f"{ms} ({len(rgb_t)} in rgb.txt: {counts})"
            )
        self.dropped = len(rgb_t) - len(keep)
        if self.dropped:
            _warn_dropped(self.root, self.dropped, len(rgb_t), counts)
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
    by timestamp within ``max_dt``; frames without a pose are dropped, with one
    :class:`DroppedFramesWarning` giving the count (kept in :attr:`dropped`).

    Raises:
        FileNotFoundError / ValueError: naming the trajectory: missing, a line that does not parse,
            or no pose within ``max_dt`` of any frame.
    """

    def __init__(
        self, reader: Sequence[Frame], trajectory: str | Path, max_dt: float = 0.02
    ) -> None:
        self.reader = reader
        self.camera = getattr(reader, "camera", None)
        self.has_poses = True
        times, self.poses = read_tum_trajectory(trajectory)
        if hasattr(reader, "timestamps"):
            frame_times = np.asarray(reader.timestamps, dtype=np.float64)
        else:
            frame_times = np.array([reader[k].timestamp for k in range(len(reader))])
        idx = associate(frame_times, times, max_dt)
        self.frames = np.nonzero(idx >= 0)[0]
        self.pose_index = idx[self.frames]
        self.dropped = len(reader) - len(self.frames)
        ms = f"{max_dt * 1000:.0f} ms"
        if len(self.frames) == 0:
            span = (
                f"frame times {frame_times.min():.3f}..{frame_times.max():.3f}"
                if len(frame_times)
                else "no frames"
            )
            raise ValueError(
                f"{trajectory}: no pose within {ms} of any frame ({len(reader)} frames, "
                f"{len(times)} poses; {span}, pose times {times.min():.3f}..{times.max():.3f})"
            )
        if self.dropped:
            _warn_dropped(trajectory, self.dropped, len(reader), f"no pose within {ms}")

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, k: int) -> Frame:  # type: ignore[override]
        f = self.reader[int(self.frames[k])]
        f.pose = self.poses[self.pose_index[k]].copy()
        return f


def _mask_labels(path: Path) -> dict[int, tuple[int, float]]:
    """``{"instances": [{"id", "class_id", "score"?, ...}]}`` → ``{id: (class_id, score)}``; any
    problem names the file and the entry."""
    meta = _read_json(path, "mask labels")
    if not isinstance(meta, dict) or "instances" not in meta:
        got = "no key 'instances'" if isinstance(meta, dict) else type(meta).__name__
        raise ValueError(f'{path}: expected an object {{"instances": [...]}}, got {got}')
    if not isinstance(meta["instances"], list):
        raise ValueError(f"{path}: 'instances' must be a list, got {_show(meta['instances'])}")
    labels: dict[int, tuple[int, float]] = {}
    for j, e in enumerate(meta["instances"]):
        where = f"{path}: instances[{j}]"
        if not isinstance(e, dict):
            raise ValueError(f"{where} must be an object, got {_show(e)}")
        for key in ("id", "class_id"):
            if key not in e:
                raise ValueError(
                    f"{where}: missing key {key!r} (entries need 'id' and 'class_id'; "
                    "'score' and 'class_name' are optional)"
                )
        i, c = _as_int(e["id"]), _as_int(e["class_id"])
        if i is None or not 1 <= i < UNKNOWN_U16:
            raise ValueError(
                f"{where}: key 'id' must be an integer in 1..{UNKNOWN_U16 - 1}, got {_show(e['id'])}"
            )
        if c is None or c < 0:
            raise ValueError(
                f"{where}: key 'class_id' must be a non-negative integer, got {_show(e['class_id'])}"
            )
        score = e.get("score", 1.0)
        if not _is_number(score) or not math.isfinite(score):
            raise ValueError(f"{where}: key 'score' must be a finite number, got {_show(score)}")
        if i in labels:
            raise ValueError(f"{where}: id {i} appears twice")
        labels[i] = (c, float(score))
    return labels


class ExternalMasks(Sequence[Frame]):
    """Frames of ``reader`` with instance masks from an offline 2-D instance segmenter.

    Format of ``folder``: per frame index ``i``, ``{i:06d}.png`` — 16-bit instance ids (0 background,
    65535 unknown) — and ``{i:06d}.json`` — ``{"instances": [{"id": 3, "class_id": 56,
    "class_name": "chair", "score": 0.91}, …]}``. Instances below ``min_score`` become background;
    the semantic image takes each instance's ``class_id``.

    Raises:
        FileNotFoundError / ValueError: naming the missing folder or file, a mask image that cannot
            be decoded, is not 16-bit or has the wrong size, a JSON syntax error (line and column),
            an entry without ``id`` or ``class_id`` or with a non-integer one, a non-numeric
            ``score``, a repeated id, or an id in the image without an entry.
    """

    def __init__(self, reader: Sequence[Frame], folder: str | Path, min_score: float = 0.0) -> None:
        self.camera = getattr(reader, "camera", None)
        self.has_poses = bool(getattr(reader, "has_poses", True))
        self.reader, self.folder, self.min_score = (
            reader,
            _require_folder(Path(folder), "mask folder"),
            min_score,
        )

    def __len__(self) -> int:
        return len(self.reader)

    def __getitem__(self, k: int) -> Frame:  # type: ignore[override]
        f = self.reader[k]
        png, meta_path = self.folder / f"{f.index:06d}.png", self.folder / f"{f.index:06d}.json"
        ids = _read_png(png, 16, 1).astype(np.int64)
        _check_size(png, ids, f.camera)
        entries = _mask_labels(_require(meta_path, "mask labels"))
        inst = np.where(ids == UNKNOWN_U16, UNLABELLED, ids)
        sem = np.zeros_like(inst)
        for i in np.unique(inst):
            if i <= 0:
                continue
            e = entries.get(int(i))
            if e is None:
                raise ValueError(f"{png}: instance {i} has no entry in {meta_path}")
            class_id, score = e
            if score < self.min_score:
                inst = np.where(inst == i, 0, inst)
            else:
                sem = np.where(inst == i, class_id, sem)
        f.instance, f.semantic = inst.astype(np.int32), sem.astype(np.int32)
        return f
