"""The synthetic scenes' realism knobs: sensor and segmenter imperfections applied to a rendered
frame (depth noise and holes, mask erosion and drops, pose noise), all off by default and
deterministic by seed."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from ..trajectory import rotation_matrix

__all__ = ["Realism", "apply_realism", "perturb_pose"]


@dataclass(frozen=True)
class Realism:
    """Sensor and segmenter imperfections, all off by default and deterministic by seed.

    Attributes:
        depth_noise: Kinect-like depth noise, σ(z) = depth_noise · (1 + z²) metres (e.g. 0.0015).
        depth_dropout: fraction of depth pixels dropped at random; pixels at depth discontinuities
            (> 10 cm between neighbours) are dropped with 5× that probability.
        mask_noise: probability per object and frame that its mask is eroded or dilated by a pixel.
        unknown_band: mark mask borders (pixels whose 4-neighbours belong to another instance) as
            unknown (−1), as vMAP's data loader does.
        shuffle_ids: give instances new random ids in every frame (as a 2-D segmenter would),
            keeping semantic classes; the true ids are written to ``gt_instance/``.
        miss_rate: probability that a visible object is not detected in a frame (its pixels become
            background).
        spurious_rate: probability per frame of a spurious detection (a blob on the background with
            a random object class).
        pose_noise: standard deviation of the written poses' translation noise in metres (rotation
            noise: the same number in radians / 4); the exact poses go to ``traj_gt.txt``.
    """

    depth_noise: float = 0.0
    depth_dropout: float = 0.0
    mask_noise: float = 0.0
    unknown_band: bool = False
    shuffle_ids: bool = False
    miss_rate: float = 0.0
    spurious_rate: float = 0.0
    pose_noise: float = 0.0

    def __post_init__(self) -> None:
        for name in ("depth_dropout", "mask_noise", "miss_rate", "spurious_rate"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0 <= value <= 1):
                raise ValueError(
                    f"--data.realism.{name.replace('_', '-')} is a probability in [0, 1], "
                    f"got {value!r}"
                )
        for name in ("depth_noise", "pose_noise"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(
                    f"--data.realism.{name.replace('_', '-')} must be a finite number >= 0, "
                    f"got {value!r}"
                )

    @property
    def active(self) -> bool:
        return self != Realism()

    def tag(self) -> str:
        """A short stable name for cache folders."""
        if not self.active:
            return ""
        vals = [f"{k[:3]}{v}" for k, v in asdict(self).items() if v]
        return "-" + "_".join(vals)


def _shift(mask: np.ndarray, dy: int, dx: int) -> np.ndarray:
    out = np.zeros_like(mask)
    H, W = mask.shape
    out[max(dy, 0) : H + min(dy, 0), max(dx, 0) : W + min(dx, 0)] = mask[
        max(-dy, 0) : H + min(-dy, 0), max(-dx, 0) : W + min(-dx, 0)
    ]
    return out


def _neighbours_differ(labels: np.ndarray) -> np.ndarray:
    differ = np.zeros(labels.shape, bool)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        differ |= _shift(labels, dy, dx) != labels
    differ[0, :] = differ[-1, :] = differ[:, 0] = differ[:, -1] = False
    return differ


def apply_realism(
    images: dict[str, np.ndarray],
    realism: Realism,
    rng: np.random.Generator,
    n_objects: int,
    object_classes: Sequence[int],
) -> dict[str, np.ndarray]:
    """Degrade one rendered frame; adds ``gt_instance`` (the exact ids) to the returned images.
    A spurious detection takes one of ``object_classes`` (semantic ids)."""
    out = dict(images)
    depth = images["depth"].astype(np.float64)
    inst = images["instance"].copy()
    out["gt_instance"] = images["instance"].copy()
    if realism.depth_noise:
        depth = depth + rng.normal(size=depth.shape) * realism.depth_noise * (1 + depth**2)
    if realism.depth_dropout:
        edges = np.zeros(depth.shape, bool)
        for dy, dx in ((0, 1), (1, 0)):
            edges |= np.abs(_shift(depth, dy, dx) - depth) > 0.1
        p = np.where(edges, min(1.0, 5 * realism.depth_dropout), realism.depth_dropout)
        depth = np.where(rng.random(depth.shape) < p, 0.0, depth)
    out["depth"] = np.clip(depth, 0, None).astype(np.float32)
    objects = [i for i in np.unique(inst) if i > 0]
    if realism.mask_noise:
        for i in objects:
            if rng.random() < realism.mask_noise:
                m = inst == i
                grown = m | _shift(m, 0, 1) | _shift(m, 0, -1) | _shift(m, 1, 0) | _shift(m, -1, 0)
                if rng.random() < 0.5:  # dilate into the background only
                    inst = np.where(grown & (inst == 0), i, inst)
                else:  # erode: the border becomes background
                    shrunk = (
                        m & _shift(m, 0, 1) & _shift(m, 0, -1) & _shift(m, 1, 0) & _shift(m, -1, 0)
                    )
                    inst = np.where(m & ~shrunk, 0, inst)
    if realism.miss_rate:
        for i in objects:
            if rng.random() < realism.miss_rate:
                inst = np.where(inst == i, 0, inst)
    semantic = images["semantic"].copy()
    next_id = n_objects + 1
    if realism.spurious_rate and rng.random() < realism.spurious_rate:
        H, W = inst.shape
        h, w = max(2, H // 8), max(2, W // 8)
        y, x = int(rng.integers(0, H - h)), int(rng.integers(0, W - w))
        region = np.zeros_like(inst, bool)
        region[y : y + h, x : x + w] = True
        region &= inst == 0
        inst = np.where(region, next_id, inst)
        semantic = np.where(
            region, object_classes[int(rng.integers(len(object_classes)))], semantic
        )
        next_id += 1
    if realism.shuffle_ids:
        ids = [i for i in np.unique(inst) if i > 0]
        new = rng.permutation(np.arange(1, max(next_id, len(ids) + 1) + 1))[: len(ids)]
        lut = {old: int(n) for old, n in zip(ids, new)}
        shuffled = inst.copy()
        for old, n in lut.items():
            shuffled[inst == old] = n
        inst = shuffled
    if realism.unknown_band:
        inst = np.where(_neighbours_differ(inst) & (inst >= 0), -1, inst)
    out["instance"] = inst.astype(np.int32)
    out["semantic"] = semantic.astype(np.int32)
    return out


def perturb_pose(pose: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    rot = rotation_matrix(rng.normal(size=3) * sigma / 4)
    out = pose.copy()
    out[:3, :3] = rot @ pose[:3, :3]
    out[:3, 3] += rng.normal(size=3) * sigma
    return out
