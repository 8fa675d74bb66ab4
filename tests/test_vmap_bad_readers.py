"""Every vMAP data reader rejects bad input with one clear, one-line error naming the file (and the
JSON key or line), or warns once with a count when it drops frames.

Table-driven: each case copies a valid sequence (written once per module from the synthetic scene
in the reader's format), breaks it, opens it with its reader, takes ``len()`` and reads a frame.
"""

import json
import shutil
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("PIL")
pytest.importorskip("skimage")
from PIL import Image

from batchfield.rays import PinholeCamera
from vmap_slam.data import (
    DroppedFramesWarning,
    ExternalMasks,
    ExternalPoses,
    ImapReplicaReader,
    ReplicaReader,
    ScanNetReader,
    TumReader,
    generate,
)
from vmap_slam.data.readers import write_tum_trajectory

T0 = 1305031102.0  # TUM timestamps: T0 + i / 30


# ------------------------------------------------------------------ valid fixtures, one per format


def _camera(root: Path) -> PinholeCamera:
    return PinholeCamera(**json.loads((root / "camera.json").read_text()))


@pytest.fixture(scope="module")
def valid(tmp_path_factory) -> dict[str, Path]:
    """A valid sequence folder per format (the camera of the tiny preset in ``camera.json``)."""
    base = tmp_path_factory.mktemp("valid")
    generated = generate("tiny", seed=0, out=base / "generated")
    replica = base / "replica"
    for sub in ("rgb", "depth", "semantic_instance", "semantic_class"):
        shutil.copytree(generated / sub, replica / sub)
    for name in ("traj_w_c.txt", "camera.json"):
        shutil.copy(generated / name, replica / name)
    frames = list(ReplicaReader(replica))

    imap = base / "imap"
    (imap / "results").mkdir(parents=True)
    for f in frames:
        Image.fromarray(f.rgb).save(imap / "results" / f"frame{f.index:06d}.jpg", quality=95)
        depth = np.round(f.depth * 6553.5).astype(np.uint16)
        Image.fromarray(depth).save(imap / "results" / f"depth{f.index:06d}.png")
    np.savetxt(imap / "traj.txt", np.stack([f.pose.reshape(16) for f in frames]), fmt="%.12f")

    scannet = base / "scannet"
    for sub in ("color", "depth", "pose", "intrinsic", "instance-filt", "label-filt"):
        (scannet / sub).mkdir(parents=True)
    cam = frames[0].camera
    K = np.eye(4)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = cam.fx, cam.fy, cam.cx, cam.cy
    np.savetxt(scannet / "intrinsic" / "intrinsic_depth.txt", K)
    for f in frames:
        Image.fromarray(f.rgb).save(scannet / "color" / f"{f.index}.jpg", quality=95)
        depth = np.round(f.depth * 1000).astype(np.uint16)
        Image.fromarray(depth).save(scannet / "depth" / f"{f.index}.png")
        np.savetxt(scannet / "pose" / f"{f.index}.txt", f.pose)
        Image.fromarray((f.semantic % 256).astype(np.uint8)).save(
            scannet / "label-filt" / f"{f.index}.png"
        )
        Image.fromarray(np.maximum(f.instance, 0).astype(np.uint8)).save(
            scannet / "instance-filt" / f"{f.index}.png"
        )

    tum = base / "tum"
    (tum / "rgb").mkdir(parents=True)
    (tum / "depth").mkdir()
    rgb_lines, depth_lines, times = ["# timestamp filename"], ["# timestamp filename"], []
    for f in frames:
        t = T0 + f.index / 30
        times.append(t)
        Image.fromarray(f.rgb).save(tum / "rgb" / f"{t:.6f}.png")
        depth = np.round(f.depth * 5000).astype(np.uint16)
        Image.fromarray(depth).save(tum / "depth" / f"{t + 0.01:.6f}.png")
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.01:.6f} depth/{t + 0.01:.6f}.png")
    (tum / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (tum / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    poses = np.stack([f.pose for f in frames])
    write_tum_trajectory(tum / "groundtruth.txt", np.array(times) + 0.005, poses)

    with_poses = base / "poses"  # Replica with an external trajectory (timestamps = frame index)
    shutil.copytree(replica, with_poses)
    write_tum_trajectory(with_poses / "orb.txt", np.arange(len(frames), dtype=float), poses)

    with_masks = base / "masks"  # Replica with an offline segmenter's masks in masks/
    shutil.copytree(replica, with_masks)
    (with_masks / "masks").mkdir()
    for f in frames:
        ids = np.where(f.instance < 0, 65535, f.instance).astype(np.uint16)
        Image.fromarray(ids).save(with_masks / "masks" / f"{f.index:06d}.png")
        labels = [
            {"id": int(i), "class_id": 7, "class_name": "thing", "score": 0.9}
            for i in np.unique(f.instance[f.instance > 0])
        ]
        (with_masks / "masks" / f"{f.index:06d}.json").write_text(json.dumps({"instances": labels}))

    for folder in (imap, scannet, tum):
        shutil.copy(replica / "camera.json", folder / "camera.json")  # for the test to open them
    return {
        "replica": replica,
        "imap": imap,
        "scannet": scannet,
        "tum": tum,
        "poses": with_poses,
        "masks": with_masks,
    }


OPEN: dict[str, Callable[[Path], object]] = {
    "replica": ReplicaReader,
    "imap": lambda root: ImapReplicaReader(root, camera=_camera(root)),
    "scannet": ScanNetReader,
    "tum": lambda root: TumReader(root, camera=_camera(root)),
    "poses": lambda root: ExternalPoses(ReplicaReader(root), root / "orb.txt"),
    "masks": lambda root: ExternalMasks(ReplicaReader(root), root / "masks"),
}


# ------------------------------------------------------------------------------- breaking helpers


def set_line(path: Path, n: int, text: str) -> None:
    """Replace line ``n`` (1-based) of a text file."""
    lines = path.read_text().splitlines()
    lines[n - 1] = text
    path.write_text("\n".join(lines) + "\n")


def drop_lines(path: Path, numbers: set[int]) -> None:
    lines = path.read_text().splitlines()
    path.write_text("\n".join(x for n, x in enumerate(lines, 1) if n not in numbers) + "\n")


def edit_json(path: Path, edit: Callable[[dict], None]) -> None:
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def camera_json(**changes) -> Callable[[Path], None]:
    """Change keys of ``camera.json`` (a value of ``None`` deletes the key)."""

    def apply(data: dict) -> None:
        for key, value in changes.items():
            if value is None:
                del data[key]
            else:
                data[key] = value

    return lambda root: edit_json(root / "camera.json", apply)


def first_entry(**changes) -> Callable[[Path], None]:
    """Change keys of the first entry of ``masks/000000.json`` (``None`` deletes the key)."""

    def apply(data: dict) -> None:
        entry = data["instances"][0]
        for key, value in changes.items():
            if value is None:
                del entry[key]
            else:
                entry[key] = value

    return lambda root: edit_json(root / "masks" / "000000.json", apply)


def save(path: Path, array: np.ndarray) -> None:
    Image.fromarray(array).save(path)


def garbage(path: Path) -> None:
    path.write_bytes(b"this is not an image")


def truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def not_rigid(path: Path, n: int) -> None:
    """Scale the rotation on line ``n`` of a one-pose-per-line trajectory by 1.1."""
    values = np.array(path.read_text().splitlines()[n - 1].split(), float).reshape(4, 4)
    values[:3, :3] *= 1.1
    set_line(path, n, " ".join(f"{v:.12f}" for v in values.reshape(16)))


def scannet_invalid_poses(ids) -> Callable[[Path], None]:
    def apply(root: Path) -> None:
        for i in ids:
            np.savetxt(root / "pose" / f"{i}.txt", np.full((4, 4), -np.inf))

    return apply


def imap_commented_break(root: Path) -> None:
    """Two header lines, then pose 3 broken: the error names physical line 5, not pose 3."""
    traj = root / "traj.txt"
    lines = traj.read_text().splitlines()
    lines[2] = "1 2 3"
    traj.write_text("# iMAP trajectory\n\n" + "\n".join(lines) + "\n")


def tum_drop_depth(root: Path) -> None:
    drop_lines(root / "depth.txt", {3, 6, 9, 12})  # line 1 is the header: frames 1, 4, 7, 10


def tum_short_groundtruth(root: Path) -> None:
    drop_lines(root / "groundtruth.txt", set(range(17, 22)))  # frames 15..19 have no pose


def tum_shift_groundtruth(root: Path) -> None:
    gt = root / "groundtruth.txt"
    lines = []
    for line in gt.read_text().splitlines():
        if line.startswith("#"):
            lines.append(line)
        else:
            t, *rest = line.split()
            lines.append(" ".join([f"{float(t) + 100:.6f}", *rest]))
    gt.write_text("\n".join(lines) + "\n")


def tum_remove_listed_rgb(root: Path) -> None:
    (root / "rgb" / f"{T0:.6f}.png").unlink()


def tum_small_depth(root: Path) -> None:
    save(root / "depth" / f"{T0 + 0.01:.6f}.png", np.zeros((24, 32), np.uint16))


def orb_times(keep) -> Callable[[Path], None]:
    def apply(root: Path) -> None:
        poses = ReplicaReader(root).poses
        write_tum_trajectory(root / "orb.txt", np.asarray(keep, float), poses[list(keep)])

    return apply


def orb_shifted(root: Path) -> None:
    poses = ReplicaReader(root).poses
    write_tum_trajectory(root / "orb.txt", np.arange(len(poses)) + 1000.0, poses)


def masks_unlisted_id(root: Path) -> None:
    ids = np.zeros((48, 64), np.uint16)
    ids[10:20, 10:20] = 42
    save(root / "masks" / "000000.png", ids)
    (root / "masks" / "000000.json").write_text(
        json.dumps({"instances": [{"id": 41, "class_id": 7}]})
    )


def masks_duplicate_id(root: Path) -> None:
    edit_json(
        root / "masks" / "000000.json",
        lambda d: d["instances"].append(dict(d["instances"][0], class_id=8)),
    )


def masks_folder_is_a_file(root: Path) -> None:
    shutil.rmtree(root / "masks")
    (root / "masks").write_text("not a folder")


# --------------------------------------------------------------------------------------- the table


@dataclass
class Case:
    id: str
    fmt: str  # which valid sequence the case starts from (a key of OPEN)
    breaks: Callable[[Path], None]
    expect: type  # ValueError, FileNotFoundError or DroppedFramesWarning
    names: tuple[str, ...]  # what the message must name; "{root}" is the sequence folder
    frame: int = 0  # which frame to read
    length: int | None = None  # with a warning: the frames left


CAMERA = "{root}/camera.json"
TRAJ, IMAP_TRAJ = "{root}/traj_w_c.txt", "{root}/traj.txt"
K_FILE = "{root}/intrinsic/intrinsic_depth.txt"
MASK_JSON, MASK_PNG = "{root}/masks/000000.json", "{root}/masks/000000.png"
W = DroppedFramesWarning

# fmt: off
CASES = [
    # Replica: camera.json
    Case(
        "camera-json-syntax",
        "replica",
        lambda r: (r / "camera.json").write_text('{"fx": 32.0,\n "fy": 32.0\n "cx": 31.5}'),
        ValueError,
        (CAMERA, "line 3"),
    ),
    Case("camera-json-unknown-key", "replica", camera_json(k1=0.1), ValueError, (CAMERA, "'k1'", "allowed keys")),
    Case("camera-json-missing-key", "replica", camera_json(cy=None), ValueError, (CAMERA, "'cy'", "allowed keys")),
    Case("camera-json-string-value", "replica", camera_json(fx="32"), ValueError, (CAMERA, "'fx'")),
    Case("camera-json-nan-focal", "replica", camera_json(fx=float("nan")), ValueError, (CAMERA, "'fx'")),
    Case("camera-json-zero-focal", "replica", camera_json(fy=0), ValueError, (CAMERA, "'fy'")),
    Case("camera-json-negative-focal", "replica", camera_json(fx=-32.0), ValueError, (CAMERA, "'fx'")),
    Case("camera-json-infinite-cx", "replica", camera_json(cx=float("inf")), ValueError, (CAMERA, "'cx'")),
    Case("camera-json-fractional-width", "replica", camera_json(width=64.5), ValueError, (CAMERA, "'width'")),
    Case("camera-json-zero-height", "replica", camera_json(height=0), ValueError, (CAMERA, "'height'")),
    Case("camera-json-bool-width", "replica", camera_json(width=True), ValueError, (CAMERA, "'width'")),
    Case(
        "camera-json-not-an-object",
        "replica",
        lambda r: (r / "camera.json").write_text("[32, 32, 31.5, 17.6, 64, 48]"),
        ValueError,
        (CAMERA, "fx, fy, cx, cy, width, height"),
    ),
    Case(
        "camera-json-duplicate-key",
        "replica",
        lambda r: (r / "camera.json").write_text(
            '{"fx": 32, "fx": 30, "fy": 32, "cx": 31.5, "cy": 17.6, "width": 64, "height": 48}'
        ),
        ValueError,
        (CAMERA, "'fx'", "twice"),
    ),
    Case("camera-json-other-size", "replica", camera_json(width=32), ValueError, ("{root}/rgb/rgb_0.png", "32x48")),
    # Replica: trajectory and images
    Case("replica-traj-text", "replica", lambda r: set_line(r / "traj_w_c.txt", 3, "a b c"), ValueError, (TRAJ, "line 3")),
    Case(
        "replica-traj-15-numbers",
        "replica",
        lambda r: set_line(r / "traj_w_c.txt", 5, " ".join(["0"] * 15)),
        ValueError,
        (TRAJ, "line 5", "16 numbers"),
    ),
    Case(
        "replica-traj-nan",
        "replica",
        lambda r: set_line(r / "traj_w_c.txt", 2, " ".join(["nan"] * 16)),
        ValueError,
        (TRAJ, "line 2", "non-finite"),
    ),
    Case("replica-traj-not-rigid", "replica", lambda r: not_rigid(r / "traj_w_c.txt", 7), ValueError, (TRAJ, "line 7", "rigid")),
    Case("replica-no-traj-no-images", "replica", lambda r: [p.unlink() for p in [r / "traj_w_c.txt", *(r / "rgb").glob("*.png")]], FileNotFoundError, ("{root}", "rgb/rgb_*.png", "traj_w_c.txt")),
    Case("replica-depth-garbage", "replica", lambda r: garbage(r / "depth" / "depth_4.png"), ValueError, ("{root}/depth/depth_4.png",), frame=4),
    Case("replica-depth-truncated", "replica", lambda r: truncate(r / "depth" / "depth_4.png"), ValueError, ("{root}/depth/depth_4.png",), frame=4),
    Case(
        "replica-depth-wrong-size",
        "replica",
        lambda r: save(r / "depth" / "depth_4.png", np.zeros((24, 32), np.uint16)),
        ValueError,
        ("{root}/depth/depth_4.png", "32x24"),
        frame=4,
    ),
    Case(
        "replica-rgb-wrong-size",
        "replica",
        lambda r: save(r / "rgb" / "rgb_2.png", np.zeros((10, 10, 3), np.uint8)),
        ValueError,
        ("{root}/rgb/rgb_2.png", "10x10"),
        frame=2,
    ),
    Case(
        "replica-rgb-grayscale",
        "replica",
        lambda r: save(r / "rgb" / "rgb_1.png", np.zeros((48, 64), np.uint8)),
        ValueError,
        ("{root}/rgb/rgb_1.png", "RGB"),
        frame=1,
    ),
    Case(
        "replica-depth-missing",
        "replica",
        lambda r: (r / "depth" / "depth_6.png").unlink(),
        FileNotFoundError,
        ("{root}/depth/depth_6.png",),
        frame=6,
    ),
    # iMAP Replica: traj.txt and images
    Case("imap-traj-text", "imap", lambda r: set_line(r / "traj.txt", 4, "x " * 16), ValueError, (IMAP_TRAJ, "line 4")),
    Case(
        "imap-traj-12-numbers",
        "imap",
        lambda r: set_line(r / "traj.txt", 2, " ".join(["0"] * 12)),
        ValueError,
        (IMAP_TRAJ, "line 2", "16 numbers"),
    ),
    Case(
        "imap-traj-inf",
        "imap",
        lambda r: set_line(r / "traj.txt", 9, " ".join(["inf"] * 16)),
        ValueError,
        (IMAP_TRAJ, "line 9"),
    ),
    Case("imap-traj-not-rigid", "imap", lambda r: not_rigid(r / "traj.txt", 3), ValueError, (IMAP_TRAJ, "line 3", "rigid")),
    Case("imap-traj-line-after-comments", "imap", imap_commented_break, ValueError, (IMAP_TRAJ, "line 5")),
    Case("imap-traj-missing", "imap", lambda r: (r / "traj.txt").unlink(), FileNotFoundError, (IMAP_TRAJ,)),
    Case(
        "imap-depth-garbage",
        "imap",
        lambda r: garbage(r / "results" / "depth000002.png"),
        ValueError,
        ("{root}/results/depth000002.png",),
        frame=2,
    ),
    Case(
        "imap-rgb-not-an-image",
        "imap",
        lambda r: garbage(r / "results" / "frame000001.jpg"),
        ValueError,
        ("{root}/results/frame000001.jpg",),
        frame=1,
    ),
    Case(
        "imap-rgb-wrong-size",
        "imap",
        lambda r: save(r / "results" / "frame000001.jpg", np.zeros((24, 32, 3), np.uint8)),
        ValueError,
        ("{root}/results/frame000001.jpg", "32x24"),
        frame=1,
    ),
    # ScanNet: intrinsics, poses, images
    Case("scannet-intrinsics-text", "scannet", lambda r: set_line(r / "intrinsic" / "intrinsic_depth.txt", 2, "fx 0 0 0"), ValueError, (K_FILE, "line 2")),
    Case("scannet-intrinsics-ragged", "scannet", lambda r: set_line(r / "intrinsic" / "intrinsic_depth.txt", 3, "0 0 1"), ValueError, (K_FILE, "line 3")),
    Case("scannet-intrinsics-nan", "scannet", lambda r: set_line(r / "intrinsic" / "intrinsic_depth.txt", 1, "nan 0 0 0"), ValueError, (K_FILE, "line 1")),
    Case("scannet-intrinsics-zero-focal", "scannet", lambda r: set_line(r / "intrinsic" / "intrinsic_depth.txt", 2, "0 0 17.6 0"), ValueError, (K_FILE, "focal")),
    Case("scannet-intrinsics-missing", "scannet", lambda r: (r / "intrinsic" / "intrinsic_depth.txt").unlink(), FileNotFoundError, (K_FILE,)),
    Case("scannet-some-poses-invalid", "scannet", scannet_invalid_poses([2, 5, 11]), W, ("{root}", "3 of 20 frames dropped", "invalid pose"), length=17),
    Case("scannet-all-poses-invalid", "scannet", scannet_invalid_poses(range(20)), ValueError, ("{root}", "no frame left after dropping invalid poses")),
    Case("scannet-pose-text", "scannet", lambda r: set_line(r / "pose" / "4.txt", 2, "lost tracking"), ValueError, ("{root}/pose/4.txt", "line 2")),
    Case("scannet-pose-3-lines", "scannet", lambda r: drop_lines(r / "pose" / "4.txt", {4}), ValueError, ("{root}/pose/4.txt", "4x4")),
    Case("scannet-pose-not-rigid", "scannet", lambda r: np.savetxt(r / "pose" / "4.txt", np.diag([2.0, 2, 2, 1])), ValueError, ("{root}/pose/4.txt", "rigid")),
    Case("scannet-pose-missing", "scannet", lambda r: (r / "pose" / "7.txt").unlink(), FileNotFoundError, ("{root}/pose/7.txt",)),
    Case("scannet-depth-garbage", "scannet", lambda r: garbage(r / "depth" / "3.png"), ValueError, ("{root}/depth/3.png",), frame=3),
    Case("scannet-first-depth-garbage", "scannet", lambda r: garbage(r / "depth" / "0.png"), ValueError, ("{root}/depth/0.png",)),
    Case(
        "scannet-depth-wrong-size",
        "scannet",
        lambda r: save(r / "depth" / "3.png", np.zeros((24, 32), np.uint16)),
        ValueError,
        ("{root}/depth/3.png", "32x24"),
        frame=3,
    ),
    Case(
        "scannet-depth-not-a-frame-number",
        "scannet",
        lambda r: shutil.copy(r / "depth" / "0.png", r / "depth" / "preview.png"),
        ValueError,
        ("{root}/depth/preview.png",),
    ),
    Case("scannet-label-missing", "scannet", lambda r: (r / "label-filt" / "2.png").unlink(), FileNotFoundError, ("{root}/label-filt/2.png",), frame=2),
    Case("scannet-label-garbage", "scannet", lambda r: garbage(r / "instance-filt" / "2.png"), ValueError, ("{root}/instance-filt/2.png",), frame=2),
    # TUM: association, lists, ground truth, images
    Case("tum-frames-without-depth", "tum", tum_drop_depth, W, ("{root}", "4 of 20 frames dropped", "without a depth image"), length=16),
    Case("tum-frames-without-pose", "tum", tum_short_groundtruth, W, ("{root}", "5 of 20 frames dropped", "without a ground-truth pose"), length=15),
    Case("tum-no-frame-left", "tum", tum_shift_groundtruth, ValueError, ("{root}", "no frame left")),
    Case("tum-rgb-list-one-column", "tum", lambda r: set_line(r / "rgb.txt", 3, "1305031102.1"), ValueError, ("{root}/rgb.txt", "line 3")),
    Case("tum-rgb-list-nan-time", "tum", lambda r: set_line(r / "rgb.txt", 4, "nan rgb/x.png"), ValueError, ("{root}/rgb.txt", "line 4")),
    Case("tum-depth-list-empty", "tum", lambda r: (r / "depth.txt").write_text("# timestamp filename\n"), ValueError, ("{root}/depth.txt", "no entries")),
    Case("tum-rgb-list-missing", "tum", lambda r: (r / "rgb.txt").unlink(), FileNotFoundError, ("{root}/rgb.txt",)),
    Case("tum-groundtruth-short-line", "tum", lambda r: set_line(r / "groundtruth.txt", 6, "1305031102.2 0 0 0"), ValueError, ("{root}/groundtruth.txt", "line 6")),
    Case("tum-groundtruth-nan", "tum", lambda r: set_line(r / "groundtruth.txt", 2, f"{T0:.6f} nan 0 0 0 0 0 1"), ValueError, ("{root}/groundtruth.txt", "line 2")),
    Case("tum-listed-image-missing", "tum", tum_remove_listed_rgb, FileNotFoundError, (f"{{root}}/rgb/{T0:.6f}.png",)),
    Case("tum-depth-wrong-size", "tum", tum_small_depth, ValueError, (f"{{root}}/depth/{T0 + 0.01:.6f}.png", "32x24")),
    # external poses (TUM-format trajectory)
    Case("poses-none-match", "poses", orb_shifted, ValueError, ("{root}/orb.txt", "20 frames", "20 poses")),
    Case("poses-some-frames-without-pose", "poses", orb_times([0, 1, 2, 4, 5, 6, 8, *range(9, 20)]), W, ("{root}/orb.txt", "2 of 20 frames dropped", "no pose"), length=18),
    Case("poses-line-not-numbers", "poses", lambda r: set_line(r / "orb.txt", 3, "1.0 x y z 0 0 0 1"), ValueError, ("{root}/orb.txt", "line 3")),
    Case("poses-zero-quaternion", "poses", lambda r: set_line(r / "orb.txt", 4, "2.0 0 0 0 0 0 0 0"), ValueError, ("{root}/orb.txt", "line 4", "quaternion")),
    Case("poses-file-missing", "poses", lambda r: (r / "orb.txt").unlink(), FileNotFoundError, ("{root}/orb.txt",)),
    # external masks (PNG + JSON per frame)
    Case("masks-entry-without-class-id", "masks", first_entry(class_id=None), ValueError, (MASK_JSON, "instances[0]", "'class_id'")),
    Case("masks-entry-without-id", "masks", first_entry(id=None), ValueError, (MASK_JSON, "instances[0]", "'id'")),
    Case("masks-string-class-id", "masks", first_entry(class_id="7"), ValueError, (MASK_JSON, "instances[0]", "'class_id'")),
    Case("masks-fractional-class-id", "masks", first_entry(class_id=7.5), ValueError, (MASK_JSON, "instances[0]", "'class_id'")),
    Case("masks-string-score", "masks", first_entry(score="high"), ValueError, (MASK_JSON, "instances[0]", "'score'")),
    Case("masks-entry-not-an-object", "masks", lambda r: (r / "masks" / "000000.json").write_text('{"instances": [3]}'), ValueError, (MASK_JSON, "instances[0]")),
    Case("masks-no-instances-key", "masks", lambda r: (r / "masks" / "000000.json").write_text('{"objects": []}'), ValueError, (MASK_JSON, "'instances'")),
    Case("masks-instances-not-a-list", "masks", lambda r: (r / "masks" / "000000.json").write_text('{"instances": {"id": 1}}'), ValueError, (MASK_JSON, "'instances'")),
    Case("masks-json-syntax", "masks", lambda r: (r / "masks" / "000000.json").write_text('{"instances":\n\n  [{"id": 1,}]}'), ValueError, (MASK_JSON, "line 3")),
    Case("masks-duplicate-id", "masks", masks_duplicate_id, ValueError, (MASK_JSON, "appears twice")),
    Case("masks-id-without-entry", "masks", masks_unlisted_id, ValueError, (MASK_PNG, MASK_JSON, "instance 42")),
    Case("masks-png-wrong-size", "masks", lambda r: save(r / "masks" / "000000.png", np.zeros((24, 32), np.uint16)), ValueError, (MASK_PNG, "32x24")),
    Case("masks-png-8-bit", "masks", lambda r: save(r / "masks" / "000000.png", np.zeros((48, 64), np.uint8)), ValueError, (MASK_PNG, "16-bit")),
    Case("masks-json-missing", "masks", lambda r: (r / "masks" / "000000.json").unlink(), FileNotFoundError, (MASK_JSON,)),
    Case("masks-folder-is-a-file", "masks", masks_folder_is_a_file, ValueError, ("{root}/masks",)),
]
# fmt: on


def _expected(part: str, root: Path) -> str:
    return str(Path(part.format(root=root))) if "{root}" in part else part


def _open_and_read(case: Case, root: Path):
    reader = OPEN[case.fmt](root)
    n = len(reader)
    frame = reader[case.frame]
    assert frame.rgb.shape[:2] == (frame.camera.height, frame.camera.width)
    return reader, n


def test_the_table_is_big_and_its_ids_unique():
    assert len(CASES) >= 35
    assert len({c.id for c in CASES}) == len(CASES)


@pytest.mark.parametrize("fmt", sorted(OPEN))
def test_the_valid_sequences_read_without_errors_or_warnings(valid, fmt):
    """The starting points are valid, every frame of them: each case below fails unless its damage
    makes the reader raise or warn."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        reader = OPEN[fmt](valid[fmt])
        frames = [reader[k] for k in range(len(reader))]
    assert len(frames) == 20


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_gives_one_clear_message(valid, tmp_path, case):
    root = tmp_path / case.fmt
    shutil.copytree(valid[case.fmt], root)
    case.breaks(root)
    if issubclass(case.expect, Warning):
        with pytest.warns(case.expect) as record:
            _, n = _open_and_read(case, root)
        messages = [str(w.message) for w in record if issubclass(w.category, case.expect)]
        assert len(messages) == 1, f"one warning, got {messages}"
        message = messages[0]
        assert n == case.length
    else:
        with pytest.raises(case.expect) as info:
            _open_and_read(case, root)
        assert type(info.value) is case.expect, f"{type(info.value).__name__}: {info.value}"
        message = str(info.value)
    assert "\n" not in message, f"not one line: {message!r}"
    for part in case.names:
        assert _expected(part, root) in message, f"{part!r} not in {message!r}"


@pytest.mark.parametrize("fmt, poses", [("replica", "traj_w_c.txt"), ("scannet", "pose")])
def test_a_folder_without_poses_is_a_sequence_with_no_poses(valid, tmp_path, caplog, fmt, poses):
    """Your own capture in the Replica or ScanNet layout, without its trajectory: every frame reads,
    at the identity (a placeholder), and ``vmap-slam run`` asks for tracking before any work."""
    from vmap_slam.cli import main

    assert OPEN[fmt](valid[fmt]).has_poses
    root = tmp_path / fmt
    shutil.copytree(valid[fmt], root)
    gone = root / poses
    shutil.rmtree(gone) if gone.is_dir() else gone.unlink()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        reader = OPEN[fmt](root)
        frames = [reader[k] for k in range(len(reader))]
    assert not reader.has_poses and len(frames) == 20
    assert all(np.array_equal(f.pose, np.eye(4)) for f in frames)
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as refused:
        main(["run", "--data", fmt, "--data.path", str(root), "--no-progress", "--out", str(out)])
    assert refused.value.code == 2 and "has no camera poses" in caplog.text
    assert str(root) in caplog.text and not out.exists()
