"""The tiny fields, their bank, the cameras, and rendering the grid of fields along rays.

Every occupied cell has one field of KiloNeRF's shape: its position (in cell-local coordinates
``(x − centre) / half`` ∈ [-1, 1]^3) through a frequency encoding (``pos_bands`` bands, base 1)
into a trunk of ``layers`` hidden layers of ``hidden`` units whose head gives the density; the
trunk's last hidden state and the view direction's encoding (``dir_bands`` bands) into a colour
layer of ``hidden`` units and a sigmoid RGB — :class:`batchfield.nn.Chain` of a
:class:`batchfield.nn.Parallel` of the two encodings and a
:class:`batchfield.nn.OccupancyColourMLP`, so that the whole field is one engine program and the
samples of a batch of rays are evaluated **packed** (``bank(x, d, model_ids=slot, centre=…)``):
each sample only by its own cell's field, no padding. The density is ``softplus`` of the head.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

import batchfield as bf
from batchfield.encoding import FrequencyEncoding
from batchfield.rays import PinholeCamera, camera_rays, ray_aabb_intersect, transform_rays
from batchfield.sampling import stratified_samples

from .grid import CellGrid, route
from .teacher import composite, orbit_pose

__all__ = ["FieldShape", "Views", "make_cell", "render_fields", "view_rays"]


@dataclass(frozen=True)
class FieldShape:
    """The architecture of every cell's field (KiloNeRF's defaults)."""

    pos_bands: int = 10
    dir_bands: int = 4
    hidden: int = 32
    layers: int = 2  #: hidden layers of the density trunk (the colour layer comes after)

    def __post_init__(self) -> None:
        for name in ("pos_bands", "dir_bands", "hidden", "layers"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be an int >= 1, got {value!r}")


def make_cell(shape: FieldShape) -> nn.Module:
    """One cell's field (a factory for :class:`batchfield.ModelBank`): ``(x, d) → (raw density
    [.., 1], rgb [.., 3])``, keyword ``centre=``/``scale=`` normalising ``x`` to the cell."""
    return bf.Chain(
        bf.Parallel(
            FrequencyEncoding(shape.pos_bands, base=1.0),
            FrequencyEncoding(shape.dir_bands, base=1.0),
        ),
        bf.OccupancyColourMLP(
            3 * (2 * shape.pos_bands + 1),
            3 * (2 * shape.dir_bands + 1),
            shape.hidden,
            shape.layers,
            skip_layers=(),
        ),
    )


def density(raw: Tensor) -> Tensor:
    """The density of a field's raw head output ``[P, 1]`` → ``[P]``."""
    return F.softplus(raw.squeeze(-1))


@dataclass
class Views:
    """Cameras around the scene: ``poses [V, 4, 4]`` (camera to world) and one intrinsics."""

    camera: PinholeCamera
    poses: Tensor

    @classmethod
    def random(cls, n: int, size: int, seed: int) -> Views:
        """``n`` views from above the slab, at azimuths and elevations (15–60°) drawn by ``seed``."""
        g = torch.Generator().manual_seed(seed)
        az = torch.rand(n, generator=g) * 360
        el = 15 + torch.rand(n, generator=g) * 45
        return cls(
            _camera(size), torch.stack([orbit_pose(float(a), float(e)) for a, e in zip(az, el)])
        )

    @classmethod
    def orbit(cls, n: int, size: int, elevation: float = 30.0) -> Views:
        """``n`` views evenly around the scene at one elevation (the novel-view path)."""
        return cls(
            _camera(size), torch.stack([orbit_pose(360.0 * k / n, elevation) for k in range(n)])
        )


def _camera(size: int) -> PinholeCamera:
    if size < 8:
        raise ValueError(f"--size must be >= 8 pixels, got {size}")
    focal = 0.5 * size / math.tan(math.radians(20.0))  # 40° field of view
    return PinholeCamera(focal, focal, (size - 1) / 2, (size - 1) / 2, size, size)


def view_rays(views: Views, index: int) -> tuple[Tensor, Tensor]:
    """Origins and unit directions ``[H·W, 3]`` of view ``index``'s pixels."""
    d = camera_rays(views.camera).reshape(-1, 3)
    o, w = transform_rays(views.poses[index].float(), d)
    return o, F.normalize(w, dim=-1)


@dataclass
class RenderStats:
    """What a render cost: samples drawn, kept (in occupied space), and per slot."""

    drawn: int = 0
    kept: int = 0
    per_slot: Tensor | None = None


def render_fields(
    bank: bf.ModelBank,
    cg: CellGrid,
    centres: Tensor,
    origins: Tensor,
    directions: Tensor,
    samples: int,
    *,
    generator: torch.Generator | None = None,
    jitter: bool = True,
    stats: RenderStats | None = None,
) -> tuple[Tensor, Tensor]:
    """Render rays ``[R, 3]`` (unit directions) through the grid of fields: ``samples`` stratified
    samples per ray inside the cube, those in empty voxels skipped, the rest evaluated packed by
    their cells' fields, composited over white. Returns ``(rgb [R, 3], depth [R])``;
    differentiable in the bank's weights when gradients are enabled."""
    R = origins.shape[0]
    near, far, hit = ray_aabb_intersect(origins, directions, -torch.ones(1, 3), torch.ones(1, 3))
    near, far, hit = near[0], far[0], hit[0]
    t = stratified_samples(near, far, samples, generator=generator, jitter=jitter)
    x = origins.unsqueeze(1) + t.unsqueeze(-1) * directions.unsqueeze(1)
    d = directions.unsqueeze(1).expand_as(x)
    keep, xs, ds, slot = route(cg, x, d, valid=hit.unsqueeze(-1).expand(t.shape))
    sigma = torch.zeros(R, samples)
    rgb = torch.zeros(R, samples, 3)
    if xs.shape[0] > 0:
        raw, colour = bank(xs, ds, model_ids=slot, centre=centres, scale=cg.half)
        sigma = sigma.masked_scatter(keep, density(raw))
        rgb = rgb.masked_scatter(keep.unsqueeze(-1), colour)
    if stats is not None:
        stats.drawn += R * samples
        stats.kept += int(xs.shape[0])
        counts = torch.bincount(slot, minlength=centres.shape[0])
        stats.per_slot = counts if stats.per_slot is None else stats.per_slot + counts
    colour_out, depth, _ = composite(sigma, rgb, t, far)
    return colour_out, depth
