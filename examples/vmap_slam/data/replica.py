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
import math
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from batchfield.rays import PinholeCamera

from .frames import BACKGROUND, UNLABELLED, Frame, check_pose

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


#: the keys of ``camera.json`` (all required)
CAMERA_KEYS = ("fx", "fy", "cx", "cy", "width", "height")


def _one_line(err: object) -> str:
    """``str(err)`` on one line (library messages sometimes span several)."""
    return " ".join(str(err).split())


def _image_error(path: Path, err: Exception) -> ValueError:
    """``cannot read image PATH: REASON`` (the path PIL puts in its messages left out)."""
    reason = _one_line(err).replace(repr(str(path)), "").replace(str(path), "").strip(" :")
    return ValueError(f"cannot read image {path}: {reason or type(err).__name__}")


def _show(value: object) -> str:
    """A short JSON rendering of ``value`` for error messages."""
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _as_int(value: object) -> int | None:
    """``value`` as an int if it is a JSON integer (``7`` or ``7.0``), else None (bools excluded)."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return value
    if isinstance(value, float) and math.isfinite(value) and value == int(value):
        return int(value)
    return None


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _read_text(path: Path, what: str) -> str:
    """The text of ``path``; FileNotFoundError if missing, ValueError (naming it) if unreadable."""
    if not path.exists():
        raise FileNotFoundError(f"missing {what}: {path}")
    if not path.is_file():
        raise ValueError(f"{path}: expected a file (the {what}), found a folder")
    try:
        return path.read_text()
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: the {what} is not a text file ({err.reason})") from None
    except OSError as err:
        raise ValueError(f"{path}: cannot read the {what} ({_one_line(err.strerror)})") from None


def _no_duplicates(pairs: list[tuple[str, object]]) -> dict:
    out: dict = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"key {key!r} appears twice")
        out[key] = value
    return out


def _read_json(path: Path, what: str) -> object:
    """Parse ``path`` as JSON; syntax errors and duplicate keys name the file (and line/column)."""
    text = _read_text(path, what)
    try:
        return json.loads(text, object_pairs_hook=_no_duplicates)
    except json.JSONDecodeError as err:
        raise ValueError(
            f"{path}: invalid JSON at line {err.lineno} column {err.colno}: {err.msg}"
        ) from None
    except (ValueError, RecursionError) as err:
        raise ValueError(f"{path}: invalid {what}: {_one_line(err)}") from None


def _read_number_rows(path: Path, what: str) -> list[tuple[int, np.ndarray]]:
    """The lines of a whitespace-separated text file of numbers as ``(line number, float64 values)``;
    blank lines and ``#`` comments are skipped, anything else that is not a number names the line."""
    rows = []
    for n, line in enumerate(_read_text(path, what).splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        try:
            values = np.array([float(v) for v in line.split()], dtype=np.float64)
        except ValueError:
            raise ValueError(f"{path} line {n}: not numbers: {line[:60]!r}") from None
        rows.append((n, values))
    return rows


def _read_pose_lines(path: Path, what: str = "trajectory", tol: float = 1e-4) -> np.ndarray:
    """Poses ``[N, 4, 4]`` from a file with one row-major 4×4 camera-to-world per line; a line that
    is not 16 finite numbers forming a rigid transform raises a ValueError naming file and line."""
    poses = []
    for n, values in _read_number_rows(path, what):
        if values.shape != (16,):
            raise ValueError(
                f"{path} line {n}: expected 16 numbers (a row-major 4x4 camera-to-world), "
                f"got {len(values)}"
            )
        if not np.isfinite(values).all():
            raise ValueError(f"{path} line {n}: pose has non-finite values (inf or NaN)")
        pose = values.reshape(4, 4)
        check_pose(pose, f"{path} line {n}", tol)
        poses.append(pose)
    if not poses:
        raise ValueError(f"{path}: no poses in the {what}")
    return np.stack(poses)


def read_camera_json(path: str | Path) -> PinholeCamera:
    """Intrinsics from ``camera.json``: an object with exactly the keys ``fx fy cx cy width height``.

    Raises:
        FileNotFoundError: the file is missing.
        ValueError: naming the file and the problem: a JSON syntax error (line and column), unknown
            or missing keys (with the allowed ones), a value that is not a finite number, a focal
            length that is not positive, a width or height that is not a positive integer.
    """
    path = Path(path)
    data = _read_json(path, "camera intrinsics")
    allowed = ", ".join(CAMERA_KEYS)
    if not isinstance(data, dict):
        raise ValueError(
            f"{path}: expected a JSON object with the keys {allowed}, got {type(data).__name__}"
        )
    unknown = sorted(set(data) - set(CAMERA_KEYS))
    missing = [k for k in CAMERA_KEYS if k not in data]
    if unknown or missing:
        problems = []
        if unknown:
            problems.append("unknown key(s) " + ", ".join(map(repr, unknown)))
        if missing:
            problems.append("missing key(s) " + ", ".join(map(repr, missing)))
        raise ValueError(f"{path}: {'; '.join(problems)} (allowed keys: {allowed})")
    for key in CAMERA_KEYS:
        value = data[key]
        if not _is_number(value):
            raise ValueError(f"{path}: key {key!r} must be a number, got {_show(value)}")
        if not math.isfinite(value):
            raise ValueError(f"{path}: key {key!r} must be finite, got {value}")
    for key in ("fx", "fy"):
        if not data[key] > 0:
            raise ValueError(
                f"{path}: key {key!r} (a focal length) must be positive, got {data[key]}"
            )
    size = {}
    for key in ("width", "height"):
        size[key] = _as_int(data[key])
        if size[key] is None or size[key] < 1:
            raise ValueError(f"{path}: key {key!r} must be a positive integer, got {data[key]}")
    return PinholeCamera(
        fx=float(data["fx"]),
        fy=float(data["fy"]),
        cx=float(data["cx"]),
        cy=float(data["cy"]),
        width=size["width"],
        height=size["height"],
    )


def _read_png(path: Path, bits: int, channels: int) -> np.ndarray:
    """An 8-bit RGB (``channels=3``) or 16-bit single-channel image; any problem names the file."""
    if not path.exists():
        raise FileNotFoundError(f"missing image {path}")
    if not path.is_file():
        raise ValueError(f"cannot read image {path}: not a file")
    try:
        with Image.open(path) as im:
            im.load()
            mode = im.mode
            arr = np.asarray(im)
    except Exception as err:
        raise _image_error(path, err) from None
    if arr.dtype.kind == "u" and arr.dtype.itemsize == 2:
        arr = arr.astype(np.uint16, copy=False)  # big-endian 16-bit modes → native
    if bits == 8 and arr.dtype != np.uint8:
        raise ValueError(f"{path} must be an 8-bit image, got {arr.dtype}")
    if bits == 16 and arr.dtype == np.uint8:
        raise ValueError(f"{path} must be a 16-bit image, got 8-bit")
    if bits == 16 and arr.dtype not in (np.uint16, np.int32):
        raise ValueError(f"{path} must be a 16-bit image, got {arr.dtype}")
    if bits == 16 and arr.dtype == np.int32 and arr.size and (arr.min() < 0 or arr.max() > 65535):
        raise ValueError(f"{path} must be a 16-bit image, got 32-bit values outside 0..65535")
    if channels == 3 and (arr.ndim != 3 or arr.shape[2] < 3 or mode not in ("RGB", "RGBA", "RGBX")):
        raise ValueError(f"{path} must be an RGB image, got mode {mode} shape {arr.shape}")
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
            images and poses, a bad trajectory line (not 16 finite numbers, or not rigid), a bad
            ``camera.json`` (:func:`read_camera_json`), or an image of the wrong kind or size.

    A folder without ``traj_w_c.txt`` is a sequence with no poses: :attr:`has_poses` is
    ``False``, every frame's pose is the identity (a placeholder), and ``vmap-slam run`` needs
    ``--tracking odometry`` or ``--data.poses`` for it.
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
        n_rgb = len(list((self.root / "rgb").glob("rgb_*.png")))
        #: whether the sequence has poses of its own (a ``traj_w_c.txt``)
        self.has_poses = traj.is_file()
        if self.has_poses:
            self.poses = _read_pose_lines(traj)
        elif n_rgb == 0:
            raise FileNotFoundError(f"{self.root}: no images rgb/rgb_*.png (and no traj_w_c.txt)")
        else:
            self.poses = np.eye(4)[None].repeat(n_rgb, 0)
        if n_rgb != len(self.poses):
            raise ValueError(
                f"{self.root}: {n_rgb} images in rgb/ but {len(self.poses)} poses in traj_w_c.txt"
            )
        if camera is None:
            cam_file = self.root / "camera.json"
            camera = read_camera_json(cam_file) if cam_file.exists() else REPLICA_CAMERA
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
                    f"{r / name / f'{name}_{i}.png'}: frame {i} is {arr.shape[1]}x{arr.shape[0]}, "
                    f"the camera is {W}x{H}"
                )
        unknown = inst == UNKNOWN_U16
        inst = np.where(np.isin(cls, self.background_classes), BACKGROUND, inst)
        inst = np.where(unknown, UNLABELLED, inst).astype(np.int32)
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
