"""The grid of cells, the occupancy grid that skips empty space, and the routing of samples.

The scene's cube ``[-1, 1]^3`` is cut into ``G^3`` cells (cell ``c = (i·G + j)·G + k`` for the
cell ``[i, j, k]`` along x, y, z). A finer occupancy grid — ``G · sub`` voxels per axis — marks
where the teacher has density: a voxel is occupied when the largest density seen on ``probes^3``
points inside it (and one voxel around it, a margin against thin surfaces between probes) makes
an alpha above ``threshold`` over the voxel's size. A cell is *occupied* when any of its voxels is;
only occupied cells get a field. A sample is kept when its voxel is occupied, and goes to its
cell's field — :func:`route` gives the packed positions, directions and slot ids.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .teacher import Teacher

__all__ = ["CellGrid", "build_grid", "route"]


@dataclass
class CellGrid:
    """``G^3`` cells, the occupancy grid and the slot of each occupied cell."""

    grid: int  #: cells per axis, ``G``
    sub: int  #: occupancy voxels per cell and axis
    occupancy: Tensor  #: ``[G·sub]^3`` bool, the voxels with density
    cells: (
        Tensor  #: ``[n]`` long, the occupied cells in ascending order; slot ``s`` is ``cells[s]``
    )
    slot_of_cell: Tensor  #: ``[G^3]`` long, the slot of each cell (−1: empty, no field)

    @property
    def resolution(self) -> int:
        return self.grid * self.sub

    @property
    def half(self) -> float:
        """Half a cell's edge: the cell-local coordinates ``(x − centre) / half`` are in [-1, 1]."""
        return 1.0 / self.grid

    def centres(self, cells: Tensor | None = None) -> Tensor:
        """``[n, 3]`` centres of ``cells`` (default: the occupied ones)."""
        c = self.cells if cells is None else cells
        g = self.grid
        ijk = torch.stack([c // (g * g), c // g % g, c % g], -1).to(torch.float32)
        return (ijk + 0.5) * (2.0 / g) - 1.0

    def state(self) -> dict[str, Tensor]:
        return {
            "grid": torch.tensor(self.grid),
            "sub": torch.tensor(self.sub),
            "occupancy": self.occupancy,
            "cells": self.cells,
        }

    @classmethod
    def from_state(cls, state: dict, where: str) -> CellGrid:
        try:
            grid, sub = int(state["grid"]), int(state["sub"])
            occupancy, cells = state["occupancy"].bool(), state["cells"].long()
        except (KeyError, TypeError, AttributeError, ValueError) as err:
            raise ValueError(f"{where}: no valid cell grid ({err})") from None
        r = grid * sub
        if (
            occupancy.shape != (r, r, r)
            or cells.dim() != 1
            or (cells.numel() and (int(cells.min()) < 0 or int(cells.max()) >= grid**3))
        ):
            raise ValueError(
                f"{where}: the cell grid is corrupt (occupancy {tuple(occupancy.shape)}, grid {grid})"
            )
        return cls(grid, sub, occupancy, cells, _slots(cells, grid))


def _slots(cells: Tensor, grid: int) -> Tensor:
    slot = torch.full((grid**3,), -1, dtype=torch.long)
    slot[cells] = torch.arange(cells.numel())
    return slot


@torch.no_grad()
def build_grid(
    teacher: Teacher, grid: int, sub: int = 4, probes: int = 3, threshold: float = 0.01
) -> CellGrid:
    """Probe the teacher on ``probes^3`` points per voxel of the ``[grid·sub]^3`` occupancy grid
    and keep the cells whose voxels have density (see the module docstring)."""
    if grid < 1 or sub < 1 or probes < 1:
        raise ValueError(
            f"--grid, the occupancy sub-division and probes must be >= 1, got {grid}, {sub}, {probes}"
        )
    r = grid * sub
    size = 2.0 / r
    offsets = (torch.arange(probes, dtype=torch.float64) + 0.5) / probes
    corner = torch.arange(r, dtype=torch.float64) * size - 1.0
    peak = torch.zeros(r, r, r, dtype=torch.float64)
    up = torch.tensor([0.0, 0.0, 1.0])
    for a in range(probes):  # one slab of probes at a time: r^3 points per call
        for b in range(probes):
            for c in range(probes):
                x = torch.stack(
                    torch.meshgrid(
                        corner + offsets[a] * size,
                        corner + offsets[b] * size,
                        corner + offsets[c] * size,
                        indexing="ij",
                    ),
                    -1,
                ).reshape(-1, 3)
                sigma, _ = teacher(x.float(), up.expand(x.shape[0], 3))
                peak = torch.maximum(peak, sigma.double().reshape(r, r, r))
    alpha = 1.0 - torch.exp(-peak * size)
    occupied = alpha > threshold
    dilated = torch.nn.functional.max_pool3d(
        occupied[None, None].float(), kernel_size=3, stride=1, padding=1
    )[0, 0].bool()
    per_cell = dilated.reshape(grid, sub, grid, sub, grid, sub).any(5).any(3).any(1)
    cells = torch.nonzero(per_cell.reshape(-1)).reshape(-1)
    return CellGrid(grid, sub, dilated, cells, _slots(cells, grid))


def route(
    cg: CellGrid, x: Tensor, d: Tensor, valid: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The samples ``x [..., 3]`` (view directions ``d``, same shape) that lie in occupied space,
    packed: ``(keep [...] bool, x [P, 3], d [P, 3], slot [P])``, ``P = keep.sum()``, in the
    samples' order. ``valid [...]`` (optional) masks out samples before (rays that miss the cube)."""
    r, g = cg.resolution, cg.grid
    u = ((x + 1.0) * 0.5).clamp(0.0, 1.0 - 1e-7)
    voxel = (u * r).long()
    keep = cg.occupancy[voxel[..., 0], voxel[..., 1], voxel[..., 2]]
    if valid is not None:
        keep = keep & valid
    xs = x[keep]
    cell = (((xs + 1.0) * 0.5).clamp(0.0, 1.0 - 1e-7) * g).long()
    index = (cell[:, 0] * g + cell[:, 1]) * g + cell[:, 2]
    slot = cg.slot_of_cell[index]
    inside = slot >= 0  # (always: an occupied voxel lies in an occupied cell)
    if not bool(inside.all()):
        raise RuntimeError("route: a sample in an occupied voxel has no cell field")
    return keep, xs, d[keep], slot
