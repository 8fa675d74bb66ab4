"""Per-object 3-D bounds: a voxel-downsampled point cloud merged over frames, and its box.

vMAP bounds every object by the box of its back-projected, masked depth, grown as observations
accumulate, with a minimum extent (10 cm) so that thin or barely seen objects still get a volume to
learn in. The box centres and scales the object's coordinates, limits meshing and rendering, and
(with predicted masks) decides which detections continue which object.

Two kinds of box, chosen by ``VMapConfig.box``:

- ``"aabb"``: axis-aligned in world coordinates.
- ``"obb"``: oriented, the tightest of a small set of candidate rotations of the (voxel-uniform)
  cloud: its principal axes, the world axes, and the best turn about each of them. A rotation, once
  chosen, is kept while refits under it stay within ``hysteresis`` of the freshly fitted volume, so
  the box does not flip between nearly equal fits from frame to frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

BOX_KINDS = ("aabb", "obb")


@dataclass
class Box3D:
    """An oriented box ``{p : |Rᵀ (p − centre)| ≤ half}``.

    Attributes:
        rotation: ``[3, 3]`` world-from-box rotation (columns: the box axes), right-handed.
        centre: ``[3]`` world position of the centre.
        half: ``[3]`` half extents along the box axes.

    Example:
        >>> box = Box3D(np.eye(3), np.zeros(3), np.array([1.0, 2.0, 0.5]))
        >>> box.contains(np.array([[0.9, -1.9, 0.0], [1.1, 0.0, 0.0]])).tolist()
        [True, False]
        >>> float(box.volume)
        8.0
    """

    rotation: np.ndarray
    centre: np.ndarray
    half: np.ndarray

    def matrix(self) -> np.ndarray:
        """The ``[4, 4]`` world-from-box rigid transform."""
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = self.rotation, self.centre
        return m

    @property
    def volume(self) -> float:
        return float(np.prod(2 * self.half))

    def local(self, points: np.ndarray) -> np.ndarray:
        """``[N, 3]`` world points in box coordinates."""
        return (points - self.centre) @ self.rotation

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """``bool [N]``: which points lie inside the box enlarged by ``margin`` on every side."""
        return (np.abs(self.local(points)) <= self.half + margin).all(-1)

    def corners(self) -> np.ndarray:
        """``[8, 3]`` world corners."""
        signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T
        return self.centre + (signs * self.half) @ self.rotation.T

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """The world axis-aligned ``(min, max)`` around the box."""
        c = self.corners()
        return c.min(0), c.max(0)

    def transformed(self, transform: np.ndarray) -> Box3D:
        """The box moved by a rigid ``[4, 4]`` world transform."""
        return Box3D(
            transform[:3, :3] @ self.rotation,
            transform[:3, :3] @ self.centre + transform[:3, 3],
            self.half.copy(),
        )

    def to_json(self) -> dict:
        lo, hi = self.aabb()
        return {
            "centre": self.centre.tolist(),
            "half_extents": self.half.tolist(),
            "rotation": self.rotation.tolist(),
            "min": lo.tolist(),
            "max": hi.tolist(),
        }


def box_tensors(
    boxes: list[Box3D], dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The boxes as the library's batched calls take them: world-from-box transforms ``[K, 4, 4]``
    and half extents ``[K, 3]``, in ``dtype`` on ``device``.

    Example:
        >>> b = Box3D(np.eye(3), np.zeros(3), np.ones(3))
        >>> pose, half = box_tensors([b, b])
        >>> pose.shape, half.shape
        (torch.Size([2, 4, 4]), torch.Size([2, 3]))
    """
    pose = torch.tensor(np.stack([b.matrix() for b in boxes]), dtype=dtype, device=device)
    half = torch.tensor(np.stack([b.half for b in boxes]), dtype=dtype, device=device)
    return pose, half


def fit_box(
    points: np.ndarray,
    kind: str = "obb",
    min_extent: float = 0.1,
    previous: np.ndarray | None = None,
    hysteresis: float = 0.1,
) -> Box3D:
    """The box of ``[N, 3]`` points (N ≥ 1), each extent at least ``min_extent``.

    For ``kind="obb"`` the axes are the tightest (smallest volume) of the cloud's principal axes,
    the world axes, and the best rotations about each of those axes (signs fixed so each axis's
    largest component is positive, right-handed); when ``previous`` (a rotation) is given it is
    kept unless the new axes shrink the box volume by more than ``hysteresis``.

    Example:
        >>> pts = np.array([[0.0, 0, 0], [1, 1, 0], [2, 2, 0], [1.1, 0.9, 0], [0.9, 1.1, 0]])
        >>> box = fit_box(pts, "obb")
        >>> np.round(np.abs(box.rotation[:, 0]), 3).tolist()  # the long axis runs along x = y
        [0.707, 0.707, 0.0]
        >>> fit_box(pts, "aabb").half.tolist()
        [1.0, 1.0, 0.05]
    """
    if kind not in BOX_KINDS:
        raise ValueError(f"box kind must be one of {BOX_KINDS}, got {kind!r}")
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"points must be a non-empty [N, 3] array, got {points.shape}")

    def box_for(rotation: np.ndarray) -> Box3D:
        local = points @ rotation
        lo, hi = local.min(0), local.max(0)
        half = np.maximum((hi - lo) / 2, min_extent / 2)
        return Box3D(rotation, rotation @ ((lo + hi) / 2), half)

    if kind == "aabb":
        return box_for(np.eye(3))
    fresh = box_for(_tightest(points))
    if previous is None:
        return fresh
    kept = box_for(previous)
    return kept if kept.volume <= fresh.volume * (1 + hysteresis) else fresh


def _principal_axes(points: np.ndarray) -> np.ndarray:
    if len(points) < 3:
        return np.eye(3)
    centred = points - points.mean(0)
    _, vecs = np.linalg.eigh(centred.T @ centred)
    return _canonical(vecs[:, ::-1])  # largest variance first


def _canonical(axes: np.ndarray) -> np.ndarray:
    """Signs fixed (each axis's largest component positive), right-handed."""
    axes = axes.copy()
    signs = np.sign(axes[np.abs(axes).argmax(0), np.arange(3)])
    axes *= np.where(signs == 0, 1.0, signs)
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    return axes


def _tightest(points: np.ndarray, steps: int = 90) -> np.ndarray:
    """The smallest-volume box axes among: the principal axes, the world axes, and for each of
    those six axes kept fixed, the best rotation (in 1° steps) about it — so degenerate principal
    axes (two equal variances) and gravity-aligned objects both get tight boxes."""
    candidates = [_principal_axes(points), np.eye(3)]
    angles = np.linspace(0, np.pi / 2, steps, endpoint=False)
    for base in (candidates[0], np.eye(3)):
        for fixed in range(3):
            a, b = base[:, (fixed + 1) % 3], base[:, (fixed + 2) % 3]
            u, v = points @ a, points @ b
            c, s = np.cos(angles), np.sin(angles)
            pu = np.outer(u, c) + np.outer(v, s)  # [N, steps]
            pv = -np.outer(u, s) + np.outer(v, c)
            area = np.ptp(pu, 0) * np.ptp(pv, 0)
            best = int(area.argmin())
            a2 = c[best] * a + s[best] * b
            b2 = -s[best] * a + c[best] * b
            axes = np.empty((3, 3))
            axes[:, fixed], axes[:, (fixed + 1) % 3], axes[:, (fixed + 2) % 3] = (
                base[:, fixed],
                a2,
                b2,
            )
            candidates.append(_canonical(axes))
    volumes = [np.prod(np.ptp(points @ r, 0)) for r in candidates]
    return candidates[int(np.argmin(volumes))]


class ObjectBounds:
    """One object's merged point cloud (one point per ``voxel_size`` voxel) and its box.

    Args:
        voxel_size: downsampling voxel (metres); the first point seen in a voxel is kept.
        min_extent: minimum box extent (paper: 10 cm).
        kind: ``"obb"`` or ``"aabb"``.
        hysteresis: see :func:`fit_box`.

    Example:
        >>> b = ObjectBounds(voxel_size=0.5, min_extent=0.1, kind="aabb")
        >>> b.add(np.array([[0.0, 0, 0], [0.1, 0, 0], [1.0, 1, 1]]))  # two in one voxel
        True
        >>> len(b), b.box.half.tolist()
        (2, [0.5, 0.5, 0.5])
        >>> b.add(np.zeros((0, 3)))  # nothing new: the box is left as it is
        False
    """

    def __init__(
        self,
        voxel_size: float = 0.01,
        min_extent: float = 0.1,
        kind: str = "obb",
        hysteresis: float = 0.1,
    ) -> None:
        if kind not in BOX_KINDS:
            raise ValueError(f"box kind must be one of {BOX_KINDS}, got {kind!r}")
        if voxel_size <= 0 or min_extent < 0:
            raise ValueError(
                f"voxel_size must be > 0 and min_extent >= 0, got {voxel_size}, {min_extent}"
            )
        self.voxel_size, self.min_extent, self.kind, self.hysteresis = (
            voxel_size,
            min_extent,
            kind,
            hysteresis,
        )
        self.keys = np.zeros((0, 3), np.int64)
        self.points = np.zeros((0, 3))
        self.box: Box3D | None = None

    def __len__(self) -> int:
        return len(self.points)

    def add(self, points: np.ndarray) -> bool:
        """Merge ``[N, 3]`` world points; refit the box. Returns whether new voxels were filled.

        Non-finite points are ignored; an empty array changes nothing.
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        points = points[np.isfinite(points).all(1)]
        if len(points) == 0:
            return False
        keys = np.concatenate([self.keys, np.floor(points / self.voxel_size).astype(np.int64)])
        cloud = np.concatenate([self.points, points])
        unique, first = np.unique(keys, axis=0, return_index=True)
        if len(unique) == len(self.keys):
            return False
        order = np.sort(first)  # the first point of each voxel, in arrival order
        self.keys, self.points = keys[order], cloud[order]
        previous = self.box.rotation if self.box is not None else None
        self.box = fit_box(self.points, self.kind, self.min_extent, previous, self.hysteresis)
        return True

    def state_dict(self) -> dict:
        box = self.box
        return {
            "points": torch.from_numpy(self.points.copy()),
            "box": None
            if box is None
            else {k: torch.from_numpy(v.copy()) for k, v in vars(box).items()},
        }

    def load_state_dict(self, state: dict) -> None:
        self.points = state["points"].numpy().copy()
        self.keys = np.floor(self.points / self.voxel_size).astype(np.int64)
        box = state["box"]
        self.box = None if box is None else Box3D(**{k: v.numpy().copy() for k, v in box.items()})
