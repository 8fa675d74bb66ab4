"""A built-in procedural shape set with exact occupancy: superquadrics, tori, CSG of a box and a
sphere, and extruded stars — a few hundred distinct shapes, no download.

Shape ``i`` of ``ProceduralShapes(seed=s)`` is a pure function of ``(s, i)``: its family is
``i % 4`` and its parameters come from a generator seeded with ``(s, i)``, so any process (any
rank) builds the same shape ``i`` without communication. Every shape lies inside ``[-0.9, 0.9]³``
(its own normalised box), and ``occupancy(points)`` is exact (analytic inside/outside tests).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

__all__ = ["FAMILIES", "ProceduralShapes", "Shape", "training_points"]

FAMILIES = ("superquadric", "torus", "csg", "star")


def _rotation(g: torch.Generator) -> Tensor:
    """A random rotation (QR of a Gaussian matrix, sign-fixed to det +1)."""
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


@dataclass
class Shape:
    """One shape: its family, parameters and exact occupancy in its normalised box.

    Attributes:
        index: the shape's number in its set.
        family: one of :data:`FAMILIES`.
        params: the parameters (plain numbers and lists; also what :attr:`digest` hashes).
    """

    index: int
    family: str
    params: dict = field(default_factory=dict)

    #: exact occupancy costs ~0.1 ms per 1,000 points: fresh points every step are affordable
    cheap_occupancy = True

    @property
    def name(self) -> str:
        return f"{self.family}-{self.index:05d}"

    @property
    def source(self) -> str:
        return f"procedural:{self.family}"

    @property
    def normalisation(self) -> dict:
        """Procedural shapes are built in their normalised box: the identity."""
        return {"centre": [0.0, 0.0, 0.0], "scale": 1.0}

    @property
    def digest(self) -> str:
        """SHA-256 of the family and parameters: the shape's identity in a dataset manifest."""
        text = json.dumps({"family": self.family, "params": self.params}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()

    def occupancy(self, points: Tensor) -> Tensor:
        """``points [N, 3]`` → ``[N]`` bool, inside the shape (exact)."""
        p = points.to(torch.float64)
        rot = torch.tensor(self.params["rotation"], dtype=torch.float64)
        q = (p - torch.tensor(self.params["centre"], dtype=torch.float64)) @ rot  # shape frame
        if self.family == "superquadric":
            a = torch.tensor(self.params["axes"], dtype=torch.float64)
            e1, e2 = self.params["e1"], self.params["e2"]
            x, y, z = (q / a).abs().unbind(-1)
            f = (x ** (2 / e2) + y ** (2 / e2)) ** (e2 / e1) + z ** (2 / e1)
            return f <= 1
        if self.family == "torus":
            big, small = self.params["R"], self.params["r"]
            ring = torch.sqrt(q[:, 0] ** 2 + q[:, 1] ** 2) - big
            return ring**2 + q[:, 2] ** 2 <= small**2
        if self.family == "csg":
            half = torch.tensor(self.params["half"], dtype=torch.float64)
            in_box = (q.abs() <= half).all(-1)
            c = torch.tensor(self.params["sphere_centre"], dtype=torch.float64)
            in_sphere = (q - c).norm(dim=-1) <= self.params["radius"]
            op = self.params["op"]
            if op == "union":
                return in_box | in_sphere
            if op == "difference":
                return in_box & ~in_sphere
            return in_box & in_sphere
        if self.family == "star":
            k, r_in, r_out, h = (self.params[n] for n in ("points", "inner", "outer", "height"))
            angle = torch.atan2(q[:, 1], q[:, 0]) % (2 * math.pi / k)
            t = (angle / (2 * math.pi / k) * 2 - 1).abs()  # 1 at a tip, 0 between two tips
            boundary = r_in + (r_out - r_in) * t
            radius = torch.sqrt(q[:, 0] ** 2 + q[:, 1] ** 2)
            return (radius <= boundary) & (q[:, 2].abs() <= h)
        raise ValueError(f"unknown shape family {self.family!r}")


class ProceduralShapes:
    """``count`` procedural shapes (see the module docstring), indexable and iterable.

    Example:
        >>> shapes = ProceduralShapes(8, seed=0)
        >>> [s.family for s in shapes][:4]
        ['superquadric', 'torus', 'csg', 'star']
        >>> bool(shapes[0].occupancy(torch.zeros(1, 3))[0])  # the centre region is inside
        True
    """

    def __init__(self, count: int, seed: int = 0) -> None:
        if count < 1:
            raise ValueError(f"count must be >= 1, got {count}")
        self.count, self.seed = count, seed

    def __len__(self) -> int:
        return self.count

    def __iter__(self):
        return (self[i] for i in range(self.count))

    def __getitem__(self, i: int) -> Shape:
        if not 0 <= i < self.count:
            raise IndexError(f"shape {i} is outside 0..{self.count - 1}")
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + i)
        u = lambda lo, hi: float(lo + (hi - lo) * torch.rand((), generator=g, dtype=torch.float64))  # noqa: E731
        family = FAMILIES[i % len(FAMILIES)]
        params: dict = {
            "rotation": _rotation(g).tolist(),
            "centre": [u(-0.05, 0.05) for _ in range(3)],
        }
        if family == "superquadric":
            params |= {
                "axes": [u(0.25, 0.55) for _ in range(3)],
                "e1": u(0.3, 1.8),
                "e2": u(0.3, 1.8),
            }
        elif family == "torus":
            big = u(0.3, 0.5)
            params |= {"R": big, "r": u(0.08, min(0.25, big - 0.05))}
        elif family == "csg":
            params |= {
                "half": [u(0.2, 0.45) for _ in range(3)],
                "sphere_centre": [u(-0.25, 0.25) for _ in range(3)],
                "radius": u(0.2, 0.4),
                "op": ("union", "difference", "intersection")[
                    int(torch.randint(3, (1,), generator=g))
                ],
            }
        else:
            params |= {
                "points": int(torch.randint(3, 8, (1,), generator=g)),
                "inner": u(0.12, 0.25),
                "outer": u(0.35, 0.5),
                "height": u(0.1, 0.35),
            }
        return Shape(i, family, params)


def training_points(
    shape: Shape, count: int, generator: torch.Generator, near_fraction: float = 0.5
) -> tuple[Tensor, Tensor]:
    """``count`` points in ``[-1, 1]³`` with exact occupancy labels: uniform ones and, for
    ``near_fraction`` of them, points near the surface (kept where the occupancy changes within a
    random offset of up to 5 cm). Returns ``(points [count, 3] float32, labels [count] float32)``."""
    near = int(count * near_fraction)
    uniform = torch.rand(count - near, 3, generator=generator, dtype=torch.float64) * 2 - 1
    picked: list[Tensor] = []
    have = 0
    for _ in range(64):
        if have >= near:
            break
        cand = torch.rand(4 * near + 64, 3, generator=generator, dtype=torch.float64) * 1.9 - 0.95
        offset = (torch.rand(cand.shape, generator=generator, dtype=torch.float64) * 2 - 1) * 0.05
        edge = shape.occupancy(cand) != shape.occupancy(cand + offset)
        keep = cand[edge] + offset[edge] * torch.rand(
            int(edge.sum()), 1, generator=generator, dtype=torch.float64
        )
        picked.append(keep)
        have += len(keep)
    near_pts = torch.cat(picked)[:near] if picked else torch.empty(0, 3, dtype=torch.float64)
    points = torch.cat([uniform, near_pts])
    return points.float(), shape.occupancy(points).float()
