"""Teachers: the radiance fields that ``kilo-fields distil`` distils into a grid of tiny fields.

A teacher is a callable ``teacher(x, d) -> (sigma, rgb)``: positions ``x [P, 3]`` and unit view
directions ``d [P, 3]`` in the scene's cube ``[-1, 1]^3`` give a density ``sigma [P]`` (≥ 0, per
unit length) and a colour ``rgb [P, 3]`` in ``[0, 1]``. Two kinds:

* :class:`AnalyticScene` (the default): coloured primitives — spheres, rounded boxes, a torus and
  cylinders — with a soft density (``sigma_max · sigmoid(−sdf / eps)``) and Blinn–Phong shading
  whose highlight moves with the view direction. Exact ground truth, no download; ``--scene-seed``
  draws another layout.
* a saved module with that call signature (:func:`load_teacher`): a ``torch.export`` program
  (``torch.export.save``, a ``.pt2`` file), e.g. a NeRF exported from another codebase.
  (TorchScript is deprecated in torch 2.13 and not read.)

:func:`render_teacher` renders a teacher along rays with dense stratified samples: the reference
images of the fine-tuning phase and of ``kilo-fields eval``.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from batchfield.rays import ray_aabb_intersect
from batchfield.render import render_rays, termination_weights
from batchfield.sampling import stratified_samples

Teacher = Callable[[Tensor, Tensor], tuple[Tensor, Tensor]]

__all__ = [
    "AnalyticScene",
    "Teacher",
    "composite",
    "load_teacher",
    "render_teacher",
    "teacher_digest",
]

LIGHT = (0.45, -0.8, 0.4)  #: direction towards the light (normalised below); y is up-negative


@dataclass(frozen=True)
class Primitive:
    kind: str  #: "sphere", "box", "torus", "cylinder"
    centre: tuple[float, float, float]
    size: tuple[
        float, float, float
    ]  #: sphere (r, -, -); box half-extents; torus (R, r, -); cyl (r, h, -)
    colour: tuple[float, float, float]
    shine: float  #: specular strength


class AnalyticScene:
    """Coloured primitives with view-dependent (Blinn–Phong) shading inside ``[-1, 1]^3``.

    Args:
        seed: ``0`` is the documented layout (a sphere, two boxes, a torus, two cylinders on a
            slab); any other seed draws 6 primitives at random positions, sizes and colours.
        sigma_max: density inside an object (per unit length: a ray crossing 0.1 of solid is
            ``1 − exp(−sigma_max · 0.1)`` opaque).
        eps: width of the soft surface (``sigmoid(−sdf / eps)``).

    Example:
        >>> scene = AnalyticScene()
        >>> sigma, rgb = scene(torch.zeros(2, 3), torch.tensor([[0.0, 0, 1], [0.0, 0, -1]]))
        >>> sigma.shape, rgb.shape
        (torch.Size([2]), torch.Size([2, 3]))
    """

    def __init__(self, seed: int = 0, sigma_max: float = 60.0, eps: float = 0.012) -> None:
        self.seed, self.sigma_max, self.eps = seed, sigma_max, eps
        self.primitives = _layout(seed)

    def describe(self) -> dict:
        return {
            "teacher": "analytic",
            "seed": self.seed,
            "sigma_max": self.sigma_max,
            "eps": self.eps,
        }

    def sdf(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Signed distance to the union ``[P]`` and the index of the nearest primitive ``[P]``."""
        each = torch.stack([_sdf(p, x) for p in self.primitives], -1)
        return each.min(-1)

    @torch.no_grad()
    def __call__(self, x: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
        if x.shape != d.shape or x.dim() != 2 or x.shape[-1] != 3:
            raise ValueError(
                f"teacher: x and d must both be [P, 3], got {tuple(x.shape)}, {tuple(d.shape)}"
            )
        x64, d64 = x.double(), d.double()
        dist, which = self.sdf(x64)
        sigma = self.sigma_max * torch.sigmoid(-dist / self.eps)
        albedo = torch.tensor([p.colour for p in self.primitives], dtype=x64.dtype)[which]
        # far from every surface (density below sigma_max · 3e-4) the colour is the nearest
        # primitive's albedo in half light; near one, it is shaded
        rgb = albedo * 0.65
        near = torch.nonzero(dist < 8 * self.eps).squeeze(-1)
        if near.numel():
            xn, dn = x64[near], d64[near]
            h = 1e-3  # the normal: central differences of the union's distance
            grads = []
            for axis in range(3):
                step = torch.zeros(3, dtype=x64.dtype)
                step[axis] = h
                grads.append(self.sdf(xn + step)[0] - self.sdf(xn - step)[0])
            normal = torch.nn.functional.normalize(torch.stack(grads, -1), dim=-1)
            light = torch.nn.functional.normalize(torch.tensor(LIGHT, dtype=x64.dtype), dim=0)
            shine = torch.tensor([p.shine for p in self.primitives], dtype=x64.dtype)[which[near]]
            diffuse = (normal @ light).clamp(min=0)
            half = torch.nn.functional.normalize(light - dn, dim=-1)  # (the view vector is −d)
            specular = shine * ((normal * half).sum(-1).clamp(min=0) ** 24)
            rgb[near] = albedo[near] * (0.3 + 0.7 * diffuse).unsqueeze(-1) + specular.unsqueeze(-1)
        return sigma.to(x.dtype), rgb.clamp(0, 1).to(x.dtype)


def _layout(seed: int) -> list[Primitive]:
    if seed == 0:
        return [
            Primitive("box", (0.0, 0.55, 0.0), (0.75, 0.08, 0.75), (0.62, 0.55, 0.45), 0.05),
            Primitive("sphere", (-0.35, 0.17, -0.3), (0.3, 0, 0), (0.85, 0.2, 0.15), 0.6),
            Primitive("box", (0.38, 0.22, -0.28), (0.18, 0.25, 0.14), (0.2, 0.45, 0.85), 0.3),
            Primitive("torus", (0.3, 0.4, 0.38), (0.24, 0.07, 0), (0.95, 0.75, 0.1), 0.8),
            Primitive("cylinder", (-0.42, 0.1, 0.4), (0.1, 0.37, 0), (0.25, 0.75, 0.3), 0.4),
            Primitive("cylinder", (0.02, 0.3, 0.05), (0.05, 0.18, 0), (0.9, 0.9, 0.92), 0.9),
        ]
    g = torch.Generator().manual_seed(seed)
    kinds = ["sphere", "box", "torus", "cylinder"]

    def u(lo: float, hi: float) -> float:
        return lo + (hi - lo) * float(torch.rand((), generator=g))

    out = [Primitive("box", (0.0, 0.55, 0.0), (0.75, 0.08, 0.75), (u(0.3, 0.8),) * 3, 0.05)]
    for _ in range(5):
        kind = kinds[int(torch.randint(0, 4, (), generator=g))]
        size = {
            "sphere": (u(0.12, 0.3), 0.0, 0.0),
            "box": (u(0.08, 0.25), u(0.08, 0.25), u(0.08, 0.25)),
            "torus": (u(0.15, 0.25), u(0.04, 0.08), 0.0),
            "cylinder": (u(0.05, 0.15), u(0.1, 0.35), 0.0),
        }[kind]
        height = {"sphere": size[0], "box": size[1], "torus": size[1], "cylinder": size[1]}[kind]
        centre = (u(-0.6, 0.6), 0.47 - height, u(-0.6, 0.6))
        colour = (u(0.1, 0.95), u(0.1, 0.95), u(0.1, 0.95))
        out.append(Primitive(kind, centre, size, colour, u(0.0, 0.9)))
    return out


def _sdf(p: Primitive, x: Tensor) -> Tensor:
    q = x - torch.tensor(p.centre, dtype=x.dtype)
    if p.kind == "sphere":
        return q.norm(dim=-1) - p.size[0]
    if p.kind == "box":
        rounding = 0.02
        b = torch.tensor(p.size, dtype=x.dtype) - rounding
        e = q.abs() - b
        return e.clamp(min=0).norm(dim=-1) + e.max(-1).values.clamp(max=0) - rounding
    if p.kind == "torus":  # ring in the x-z plane
        ring = torch.stack([q[:, [0, 2]].norm(dim=-1) - p.size[0], q[:, 1]], -1)
        return ring.norm(dim=-1) - p.size[1]
    if p.kind == "cylinder":  # axis along y
        e = torch.stack([q[:, [0, 2]].norm(dim=-1) - p.size[0], q[:, 1].abs() - p.size[1]], -1)
        return e.clamp(min=0).norm(dim=-1) + e.max(-1).values.clamp(max=0)
    raise ValueError(f"unknown primitive {p.kind!r}")


class _SavedTeacher:
    """A saved teacher module, its outputs checked and brought to ``([P], [P, 3])``."""

    def __init__(self, module: Callable, path: Path, kind: str) -> None:
        self.module, self.path, self.kind = module, path, kind

    def describe(self) -> dict:
        return {"teacher": self.kind, "path": str(self.path), "sha256": _sha256(self.path)}

    @torch.no_grad()
    def __call__(self, x: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
        out = self.module(x, d)
        if not (isinstance(out, tuple | list) and len(out) == 2):
            raise ValueError(
                f"teacher {self.path}: forward(x, d) must return (sigma, rgb), got {type(out).__name__}"
            )
        sigma, rgb = out
        if not (isinstance(sigma, Tensor) and isinstance(rgb, Tensor)):
            raise ValueError(f"teacher {self.path}: forward(x, d) must return two tensors")
        sigma = sigma.reshape(sigma.shape[0], -1) if sigma.dim() else sigma
        if sigma.shape != (x.shape[0], 1) and sigma.shape != (x.shape[0],):
            raise ValueError(
                f"teacher {self.path}: sigma has shape {tuple(sigma.shape)} for {x.shape[0]} "
                "points, expected [P] or [P, 1]"
            )
        if rgb.shape != (x.shape[0], 3):
            raise ValueError(
                f"teacher {self.path}: rgb has shape {tuple(rgb.shape)} for {x.shape[0]} points, "
                "expected [P, 3]"
            )
        sigma = sigma.reshape(-1).to(x.dtype)
        if not (torch.isfinite(sigma).all() and torch.isfinite(rgb).all()):
            raise ValueError(f"teacher {self.path}: sigma or rgb is not finite")
        return sigma.clamp(min=0), rgb.to(x.dtype).clamp(0, 1)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_teacher(spec: str | Path | None, scene_seed: int = 0) -> Teacher:
    """The teacher ``--teacher`` names: ``None`` or ``"analytic"`` for :class:`AnalyticScene`
    (layout ``scene_seed``), else the path of a saved module whose ``forward(x [P, 3],
    d [P, 3])`` returns ``(sigma [P] or [P, 1], rgb [P, 3])``: a ``.pt2`` file of
    ``torch.export.save``, exported with a dynamic first dimension.

    Raises:
        ValueError: the file is missing, cannot be loaded, or its outputs have the wrong shapes
            on a probe of 8 points — naming the file.
    """
    if spec is None or str(spec) == "analytic":
        return AnalyticScene(scene_seed)
    path = Path(spec)
    if not path.is_file():
        raise ValueError(
            f"--teacher {path}: no such file (a torch.export .pt2 file, or 'analytic')"
        )
    if path.suffix != ".pt2":
        raise ValueError(
            f"--teacher {path}: a saved teacher is a torch.export program (torch.export.save, a "
            ".pt2 file); TorchScript and pickled modules are not read"
        )
    try:
        module: Callable = torch.export.load(str(path)).module()
    except Exception as err:  # (torch raises RuntimeError or others for a file it cannot read)
        raise ValueError(
            f"--teacher {path}: not a torch.export program saved with torch.export.save "
            f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})"
        ) from None
    teacher = _SavedTeacher(module, path, "torch.export")
    probe = torch.rand(8, 3) * 2 - 1
    dirs = torch.nn.functional.normalize(torch.randn(8, 3), dim=-1)
    try:
        teacher(probe, dirs)
    except ValueError:
        raise
    except Exception as err:
        raise ValueError(
            f"--teacher {path}: forward(x [8, 3], d [8, 3]) failed: {type(err).__name__}: "
            f"{str(err).splitlines()[0] if str(err) else ''}"
        ) from None
    return teacher


def teacher_digest(teacher: Teacher) -> dict:
    """What identifies a teacher in a run folder's settings."""
    describe = getattr(teacher, "describe", None)
    return describe() if callable(describe) else {"teacher": type(teacher).__name__}


def composite(
    sigma: Tensor, rgb: Tensor, t: Tensor, far: Tensor, background: float = 1.0
) -> tuple[Tensor, Tensor, Tensor]:
    """Volume rendering of ``[R, S]`` samples at depths ``t`` (sorted; the last interval ends at
    ``far [R]``): ``alpha_i = 1 − exp(−sigma_i δ_i)``, weights ``alpha_i Π_{j<i}(1 − alpha_j)``
    (:func:`batchfield.render.termination_weights`), colour over a ``background`` grey level.

    Returns ``(rgb [R, 3], depth [R], opacity [R])``; the depth of a ray that hits nothing is its
    ``far``."""
    delta = torch.diff(t, dim=-1, append=far.unsqueeze(-1)).clamp(min=0)
    alpha = 1.0 - torch.exp(-sigma * delta)
    weights = termination_weights(alpha)
    out = render_rays(weights, t, rgb)
    assert out.colour is not None
    colour = out.colour + (1.0 - out.opacity).unsqueeze(-1) * background
    depth = out.depth + (1.0 - out.opacity) * far
    return colour, depth, out.opacity


@torch.no_grad()
def render_teacher(
    teacher: Teacher,
    origins: Tensor,
    directions: Tensor,
    samples: int = 256,
    chunk: int = 4096,
) -> tuple[Tensor, Tensor]:
    """The teacher's image along rays ``[R, 3]`` (unit directions) through the cube
    ``[-1, 1]^3``: ``samples`` evenly spaced (bin-centre) samples per ray, no skipping.
    Returns ``(rgb [R, 3], depth [R])``."""
    rgb_out, depth_out = [], []
    lo, hi = -torch.ones(1, 3), torch.ones(1, 3)
    for a in range(0, origins.shape[0], chunk):
        o, d = origins[a : a + chunk], directions[a : a + chunk]
        near, far, hit = ray_aabb_intersect(o, d, lo, hi)
        near, far = near[0], far[0]
        t = stratified_samples(near, far, samples, jitter=False)
        x = o.unsqueeze(1) + t.unsqueeze(-1) * d.unsqueeze(1)
        dirs = d.unsqueeze(1).expand_as(x)
        sigma, rgb = teacher(x.reshape(-1, 3), dirs.reshape(-1, 3))
        sigma = sigma.reshape(t.shape) * hit[0].unsqueeze(-1)
        colour, depth, _ = composite(sigma, rgb.reshape(*t.shape, 3), t, far)
        rgb_out.append(colour)
        depth_out.append(depth)
    return torch.cat(rgb_out), torch.cat(depth_out)


def orbit_pose(azimuth: float, elevation: float, radius: float = 3.0) -> Tensor:
    """Camera-to-world ``[4, 4]`` (OpenCV: x right, y down, z forward) of a camera on a sphere
    around the origin looking at it; ``elevation`` above the slab (the scene's up is −y)."""
    az, el = math.radians(azimuth), math.radians(elevation)
    centre = torch.tensor(
        [
            radius * math.cos(el) * math.sin(az),
            -radius * math.sin(el),
            radius * math.cos(el) * math.cos(az),
        ],
        dtype=torch.float64,
    )
    forward = torch.nn.functional.normalize(-centre, dim=0)
    up = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64)
    right = torch.nn.functional.normalize(torch.linalg.cross(forward, up), dim=0)
    down = torch.linalg.cross(forward, right)
    pose = torch.eye(4, dtype=torch.float64)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, centre
    return pose
