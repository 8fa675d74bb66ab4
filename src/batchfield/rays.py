"""Rays: pinhole pixel rays, camera-to-world transforms, and batched ray–box intersection.

Conventions: OpenCV camera axes (x right, y down, z forward) and *z-depth* rays — a camera-frame
direction has ``z = 1``, so ``origin + depth · direction`` is the 3-D point seen at that depth in a
depth image. World-frame directions are the rotated camera directions (not re-normalised), which
keeps that property; all ray parameters ``t`` below are in those units.

Ray–box tests use the slab method (the paper cites Majercik et al. 2018), batched as
``[K boxes] × [R rays]`` and robust to zero direction components and to origins inside a box.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "PinholeCamera",
    "camera_rays",
    "pinhole_directions",
    "pixel_directions",
    "ray_aabb_intersect",
    "ray_obb_intersect",
    "transform_points",
    "transform_rays",
]

Array = TypeVar("Array", Tensor, np.ndarray)


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole intrinsics of an image ``width × height`` (pixels).

    Example:
        >>> cam = PinholeCamera(fx=600.0, fy=600.0, cx=599.5, cy=339.5, width=1200, height=680)
        >>> cam.scaled(0.25)
        PinholeCamera(fx=150.0, fy=150.0, cx=149.5, cy=84.5, width=300, height=170)
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if not (
            isinstance(self.width, int)
            and isinstance(self.height, int)
            and self.width > 0
            and self.height > 0
        ):
            raise ValueError(
                f"width and height must be positive ints, got {self.width} x {self.height}"
            )

    def scaled(self, factor: float) -> PinholeCamera:
        """The camera of the image resized by ``factor`` (pixel centres kept: ``c' = (c + ½)·s − ½``)."""
        if not factor > 0:
            raise ValueError(f"factor must be positive, got {factor}")
        return PinholeCamera(
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
            width=round(self.width * factor),
            height=round(self.height * factor),
        )

    def matrix(self, dtype: torch.dtype = torch.float64) -> Tensor:
        """The 3×3 intrinsic matrix ``K``."""
        return torch.tensor(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=dtype
        )


def pixel_directions(camera: PinholeCamera, u: Tensor, v: Tensor) -> Tensor:
    """Camera-frame z-depth directions through pixel coordinates ``(u, v)``.

    Args:
        camera: the intrinsics.
        u, v: column and row coordinates (same shape ``[*]``; integer pixel indices address pixel
            centres, i.e. ``u = cx`` is the principal point).

    Returns:
        ``[*, 3]`` with ``z = 1``: ``((u − cx)/fx, (v − cy)/fy, 1)``.

    Example:
        >>> cam = PinholeCamera(100.0, 100.0, 50.0, 40.0, 101, 81)
        >>> pixel_directions(cam, torch.tensor([50.0, 150.0]), torch.tensor([40.0, 40.0]))
        tensor([[0., 0., 1.],
                [1., 0., 1.]])
    """
    if u.shape != v.shape:
        raise ValueError(
            f"u and v must have the same shape, got {tuple(u.shape)} and {tuple(v.shape)}"
        )
    dtype = u.dtype if u.is_floating_point() else torch.float32
    intrinsics = torch.tensor(
        [camera.fx, camera.fy, camera.cx, camera.cy], dtype=dtype, device=u.device
    )
    return pinhole_directions(intrinsics, u, v)


def pinhole_directions(intrinsics: Tensor, u: Tensor, v: Tensor) -> Tensor:
    """:func:`pixel_directions` with intrinsics per ray: ``intrinsics [*, 4]`` as ``(fx, fy, cx,
    cy)`` (or ``[4]`` for all), pixel coordinates ``u, v [*]`` (integers are converted to the
    intrinsics' dtype). Returns ``[*, 3]``: ``((u − cx)/fx, (v − cy)/fy, 1)``.

    Example:
        >>> k = torch.tensor([[100.0, 100.0, 50.0, 40.0], [50.0, 50.0, 0.0, 0.0]])
        >>> pinhole_directions(k, torch.tensor([150, 50]), torch.tensor([40, 25]))
        tensor([[1.0000, 0.0000, 1.0000],
                [1.0000, 0.5000, 1.0000]])
    """
    dtype = intrinsics.dtype
    x = (u.to(dtype) - intrinsics[..., 2]) / intrinsics[..., 0]
    y = (v.to(dtype) - intrinsics[..., 3]) / intrinsics[..., 1]
    return torch.stack([x, y, torch.ones_like(x)], dim=-1)


def camera_rays(
    camera: PinholeCamera,
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Directions of every pixel, ``[height, width, 3]`` (camera frame, ``z = 1``).

    Example:
        >>> d = camera_rays(PinholeCamera(2.0, 2.0, 1.5, 0.5, 4, 2))
        >>> d.shape, d[0, 0].tolist()
        (torch.Size([2, 4, 3]), [-0.75, -0.25, 1.0])
    """
    v, u = torch.meshgrid(
        torch.arange(camera.height, device=device, dtype=dtype),
        torch.arange(camera.width, device=device, dtype=dtype),
        indexing="ij",
    )
    return pixel_directions(camera, u, v)


def transform_rays(camera_to_world: Tensor, directions: Tensor) -> tuple[Tensor, Tensor]:
    """World-frame origins and directions of camera-frame rays, batched over frames.

    Args:
        camera_to_world: rigid transforms ``[*B, 4, 4]``.
        directions: camera-frame directions ``[*B, R, 3]`` (or ``[R, 3]``, shared by all frames).

    Returns:
        ``origins [*B, R, 3]`` (the camera centres) and ``directions [*B, R, 3]`` (rotated, not
        normalised, so depth · direction stays the z-depth point).

    Example:
        >>> pose = torch.eye(4)
        >>> pose[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
        >>> o, d = transform_rays(pose, torch.tensor([[0.0, 0.0, 1.0]]))
        >>> o.tolist(), d.tolist()
        ([[1.0, 2.0, 3.0]], [[0.0, 0.0, 1.0]])
    """
    if camera_to_world.shape[-2:] != (4, 4):
        raise ValueError(f"camera_to_world must be [..., 4, 4], got {tuple(camera_to_world.shape)}")
    if directions.shape[-1] != 3:
        raise ValueError(f"directions must be [..., R, 3], got {tuple(directions.shape)}")
    rot = camera_to_world[..., :3, :3].to(directions.dtype)
    trans = camera_to_world[..., :3, 3].to(directions.dtype)
    world = directions @ rot.transpose(-1, -2)
    origins = trans.unsqueeze(-2).expand(world.shape)
    return origins, world


def transform_points(transform: Array, points: Array) -> Array:
    """Points moved by rigid (or any affine) ``[4, 4]`` transforms, batched: ``p @ R^T + t``.

    One helper for torch tensors and numpy arrays (the result is of the points' kind; no dtype
    conversion, so the arithmetic is that of the inputs).

    Args:
        transform: ``[*B, 4, 4]`` transforms.
        points: ``[*B, N, 3]`` points, ``N`` per transform (one transform ``[4, 4]`` takes points
            of any shape ``[..., 3]``).

    Returns:
        The moved points, shaped like ``points`` (broadcast against ``*B``).

    Example:
        >>> move = torch.eye(4)
        >>> move[:3, 3] = torch.tensor([1.0, 0.0, 0.0])
        >>> transform_points(move, torch.zeros(2, 3)).tolist()
        [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]
    """
    if tuple(transform.shape[-2:]) != (4, 4):
        raise ValueError(f"transform must be [..., 4, 4], got {tuple(transform.shape)}")
    if points.shape[-1] != 3:
        raise ValueError(f"points must be [..., N, 3], got {tuple(points.shape)}")
    rot, shift = transform[..., :3, :3], transform[..., None, :3, 3]
    if isinstance(points, np.ndarray):
        if not isinstance(transform, np.ndarray):
            raise TypeError("points are a numpy array: give the transform as one too")
        return points @ np.swapaxes(rot, -1, -2) + shift
    if not isinstance(transform, Tensor):
        raise TypeError("points are a tensor: give the transform as one too")
    return points @ rot.transpose(-1, -2) + shift


def _slab(
    origins: Tensor, directions: Tensor, lo: Tensor, hi: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Slab test for broadcastable ``origins/directions [..., 3]`` and ``lo/hi [..., 3]``."""
    parallel = directions == 0
    safe = torch.where(parallel, torch.ones_like(directions), directions)
    t0 = (lo - origins) / safe
    t1 = (hi - origins) / safe
    t_lo, t_hi = torch.minimum(t0, t1), torch.maximum(t0, t1)
    # a ray parallel to a slab is inside it for all t (if its origin is) or for none
    inside = (origins >= lo) & (origins <= hi)
    inf = torch.full_like(t_lo, float("inf"))
    t_lo = torch.where(parallel, torch.where(inside, -inf, inf), t_lo)
    t_hi = torch.where(parallel, torch.where(inside, inf, -inf), t_hi)
    near = t_lo.amax(-1).clamp_min(0.0)
    far = t_hi.amin(-1)
    hit = far >= near
    near = torch.where(hit, near, torch.zeros_like(near))
    far = torch.where(hit, far, torch.zeros_like(far))
    return near, far, hit


def _rays_for_boxes(origins: Tensor, directions: Tensor, K: int) -> tuple[Tensor, Tensor]:
    if origins.shape != directions.shape or origins.shape[-1] != 3:
        raise ValueError(
            f"origins and directions must both be [R, 3] or [K, R, 3], got {tuple(origins.shape)} "
            f"and {tuple(directions.shape)}"
        )
    if origins.dim() == 2:
        return origins.unsqueeze(0), directions.unsqueeze(0)
    if origins.dim() == 3 and origins.shape[0] in (1, K):
        return origins, directions
    raise ValueError(
        f"rays of shape {tuple(origins.shape)} do not match {K} boxes (expected [R, 3] or [{K}, R, 3])"
    )


def ray_aabb_intersect(
    origins: Tensor, directions: Tensor, box_min: Tensor, box_max: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Entry and exit of rays through axis-aligned boxes (slab method).

    Args:
        origins, directions: ``[R, 3]`` (the same rays for every box) or ``[K, R, 3]``.
        box_min, box_max: ``[K, 3]`` (or ``[3]`` for one box).

    Returns:
        ``near [K, R]``, ``far [K, R]`` (ray parameters, ``near ≥ 0``: an origin inside a box has
        ``near = 0``) and ``hit [K, R]`` (bool; where False, near = far = 0). Only the part of a ray
        with ``t ≥ 0`` counts.

    Example:
        >>> o = torch.tensor([[0.0, 0.0, -2.0], [0.0, 0.0, 0.0]])
        >>> d = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
        >>> near, far, hit = ray_aabb_intersect(o, d, -torch.ones(1, 3), torch.ones(1, 3))
        >>> near.tolist(), far.tolist(), hit.tolist()
        ([[1.0, 0.0]], [[3.0, 1.0]], [[True, True]])
    """
    if box_min.shape != box_max.shape or box_min.shape[-1] != 3 or box_min.dim() > 2:
        raise ValueError(
            f"box_min and box_max must both be [K, 3], got {tuple(box_min.shape)} and {tuple(box_max.shape)}"
        )
    lo, hi = box_min.reshape(-1, 3), box_max.reshape(-1, 3)
    if (lo > hi).any():
        raise ValueError("box_min must not exceed box_max")
    o, d = _rays_for_boxes(origins, directions, lo.shape[0])
    return _slab(o, d, lo.unsqueeze(1).to(o.dtype), hi.unsqueeze(1).to(o.dtype))


def ray_obb_intersect(
    origins: Tensor, directions: Tensor, box_to_world: Tensor, half_extents: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Entry and exit of rays through oriented boxes.

    Each box is ``{p : |R^T (p − c)| ≤ h}`` for a rigid ``box_to_world = [R | c]``. Rays are moved
    into each box frame (a rigid motion keeps ray parameters), then tested with the slab method.

    Args:
        origins, directions: ``[R, 3]`` or ``[K, R, 3]``.
        box_to_world: ``[K, 4, 4]`` rigid transforms (rotation and centre).
        half_extents: ``[K, 3]``, non-negative.

    Returns:
        ``near [K, R]``, ``far [K, R]``, ``hit [K, R]`` as for :func:`ray_aabb_intersect`.

    Example:
        >>> import math
        >>> pose = torch.eye(4).unsqueeze(0)
        >>> c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
        >>> pose[0, :2, :2] = torch.tensor([[c, -s], [s, c]])  # rotated 45° about z
        >>> near, far, hit = ray_obb_intersect(torch.tensor([[-5.0, 0, 0]]), torch.tensor([[1.0, 0, 0]]),
        ...                                    pose, torch.ones(1, 3))
        >>> round(near.item(), 4), round(far.item(), 4)  # the diagonal of the unit square: ±√2
        (3.5858, 6.4142)
    """
    if box_to_world.dim() != 3 or box_to_world.shape[-2:] != (4, 4):
        raise ValueError(f"box_to_world must be [K, 4, 4], got {tuple(box_to_world.shape)}")
    K = box_to_world.shape[0]
    if half_extents.shape != (K, 3):
        raise ValueError(f"half_extents must be [{K}, 3], got {tuple(half_extents.shape)}")
    if (half_extents < 0).any():
        raise ValueError("half_extents must be non-negative")
    o, d = _rays_for_boxes(origins, directions, K)
    rot = box_to_world[:, :3, :3].to(o.dtype)  # [K, 3, 3]
    centre = box_to_world[:, :3, 3].to(o.dtype)
    o_box = (o - centre.unsqueeze(1)) @ rot  # R^T (o - c), row-vector form
    d_box = d @ rot
    h = half_extents.to(o.dtype).unsqueeze(1)
    return _slab(o_box, d_box, -h, h)
