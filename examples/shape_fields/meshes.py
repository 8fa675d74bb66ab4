"""A folder of meshes as a shape set: PLY / OBJ / OFF / GLB read with ``trimesh``, each normalised
to its own box, with inside/outside from the generalised winding number.

The winding number of a closed surface is 1 inside and 0 outside; for a mesh with holes or
flipped pieces it degrades gracefully (about ½ near a hole), so thresholding it at ½ gives a
sensible occupancy for the non-watertight meshes real datasets are full of (Jacobson et al.,
SIGGRAPH 2013). It is computed exactly, as the sum of the triangles' signed solid angles
(Van Oosterom–Strackee), in chunks of points × faces; ray parity would be cheaper but flips
whole regions at a single hole, so it is not used.

Bad files — unreadable, empty, without faces, with non-finite vertices, degenerate (a flat box) —
are skipped with a warning naming the file, never a crash mid-dataset.
"""

from __future__ import annotations

import hashlib
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

__all__ = ["MESH_SUFFIXES", "MeshShape", "MeshShapes", "surface_samples", "winding_number"]

MESH_SUFFIXES = (".ply", ".obj", ".off", ".glb")


def winding_number(points: Tensor, vertices: Tensor, faces: Tensor, chunk: int = 2**22) -> Tensor:
    """Generalised winding number of a triangle mesh at ``points [N, 3]`` → ``[N]``.

    Sum over triangles of the signed solid angle ``Ω`` they subtend at the point, divided by 4π,
    with ``tan(Ω/2) = a·(b×c) / (|a||b||c| + (a·b)|c| + (b·c)|a| + (c·a)|b|)`` for the corner
    vectors ``a, b, c`` (Van Oosterom & Strackee 1983). Work is split so that ``points × faces``
    per chunk stays under ``chunk``.

    Example:
        >>> v = torch.tensor([[0., 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=torch.float64)
        >>> f = torch.tensor([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])  # a tetrahedron
        >>> w = winding_number(torch.tensor([[0.1, 0.1, 0.1], [2.0, 2, 2]], dtype=torch.float64), v, f)
        >>> w.round(decimals=6).abs()
        tensor([1., 0.], dtype=torch.float64)
    """
    tri = vertices[faces]  # [F, 3, 3]
    out = torch.zeros(len(points), dtype=vertices.dtype)
    step = max(1, chunk // max(len(faces), 1))
    for s in range(0, len(points), step):
        d = tri[None] - points[s : s + step, None, None]  # [n, F, 3, 3]
        a, b, c = d.unbind(-2)
        la, lb, lc = a.norm(dim=-1), b.norm(dim=-1), c.norm(dim=-1)
        det = (a * torch.cross(b, c, dim=-1)).sum(-1)
        den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
        out[s : s + step] = torch.atan2(det, den).sum(-1) / (2 * math.pi)
    return out


def surface_samples(
    vertices: np.ndarray | Tensor,
    faces: np.ndarray | Tensor,
    count: int,
    generator: torch.Generator,
) -> Tensor:
    """``count`` points drawn uniformly on a triangle mesh (area-weighted) → ``[count, 3]``
    float64; none for a mesh without faces.

    Example:
        >>> v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
        >>> p = surface_samples(v, np.array([[0, 1, 2]]), 5, torch.Generator().manual_seed(0))
        >>> p.shape, bool((p[:, 2] == 0).all() and (p[:, :2].sum(1) <= 1).all())
        (torch.Size([5, 3]), True)
    """
    v = torch.as_tensor(np.asarray(vertices, dtype=np.float64))
    f = torch.as_tensor(np.asarray(faces, dtype=np.int64))
    if len(f) == 0:
        return torch.zeros(0, 3, dtype=torch.float64)
    tri = v[f]  # [F, 3, 3]
    area = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).norm(dim=1)
    pick = torch.multinomial(area, count, replacement=True, generator=generator)
    r1 = torch.rand(count, generator=generator, dtype=torch.float64).sqrt()
    r2 = torch.rand(count, generator=generator, dtype=torch.float64)
    t = tri[pick]
    return (
        (1 - r1)[:, None] * t[:, 0]
        + (r1 * (1 - r2))[:, None] * t[:, 1]
        + (r1 * r2)[:, None] * t[:, 2]
    )


@dataclass
class MeshShape:
    """One mesh of a folder, normalised: ``x_box = (x_file - centre) / scale`` puts it in
    ``[-0.9, 0.9]³``."""

    index: int
    path: Path
    vertices: Tensor  #: normalised vertices [V, 3] (float64)
    faces: Tensor  #: [F, 3] int64
    centre: list[float]
    scale: float
    digest: str  #: SHA-256 of the file's bytes

    family = "mesh"
    #: a winding number over every face per point: too slow for fresh points every step
    cheap_occupancy = False

    @property
    def name(self) -> str:
        return self.path.stem

    @property
    def source(self) -> str:
        return str(self.path)

    @property
    def normalisation(self) -> dict:
        return {"centre": self.centre, "scale": self.scale}

    def occupancy(self, points: Tensor) -> Tensor:
        """Inside where the winding number's magnitude exceeds ½ (``points`` in the normalised
        box; either face orientation)."""
        return winding_number(points.to(torch.float64), self.vertices, self.faces).abs() > 0.5


class MeshShapes:
    """The meshes of a folder (sorted by name; bad files skipped with a warning).

    Args:
        folder: a folder of ``.ply`` / ``.obj`` / ``.off`` / ``.glb`` files.

    Raises:
        FileNotFoundError: the folder does not exist. ValueError: it holds no usable mesh.
    """

    def __init__(self, folder: str | Path) -> None:
        import trimesh

        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FileNotFoundError(f"{self.folder}: no such folder of meshes")
        self.seed = 0
        self.shapes: list[MeshShape] = []
        files = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
        for path in files:
            try:
                mesh = trimesh.load(path, force="mesh", process=False)
                v = np.asarray(mesh.vertices, dtype=np.float64)
                f = np.asarray(mesh.faces, dtype=np.int64)
            except Exception as err:  # (trimesh raises many kinds)
                warnings.warn(
                    f"{path}: skipped, cannot read the mesh ({type(err).__name__}: {err})",
                    stacklevel=2,
                )
                continue
            why = None
            if len(v) == 0 or len(f) == 0:
                why = "no vertices or no faces"
            elif not np.isfinite(v).all():
                why = "non-finite vertex coordinates"
            elif f.min() < 0 or f.max() >= len(v):
                why = "faces index missing vertices"
            else:
                lo, hi = v.min(0), v.max(0)
                if (hi - lo).max() <= 0:
                    why = "all vertices coincide"
            if why is not None:
                warnings.warn(f"{path}: skipped, {why}", stacklevel=2)
                continue
            centre = (lo + hi) / 2
            scale = float((hi - lo).max() / 2 / 0.9)
            self.shapes.append(
                MeshShape(
                    len(self.shapes),
                    path,
                    torch.from_numpy((v - centre) / scale),
                    torch.from_numpy(f),
                    centre.tolist(),
                    scale,
                    hashlib.sha256(path.read_bytes()).hexdigest(),
                )
            )
        if not self.shapes:
            raise ValueError(
                f"{self.folder}: no usable mesh ({len(files)} files with a mesh suffix)"
            )

    def __len__(self) -> int:
        return len(self.shapes)

    def __getitem__(self, i: int) -> MeshShape:
        return self.shapes[i]

    def __iter__(self):
        return iter(self.shapes)
