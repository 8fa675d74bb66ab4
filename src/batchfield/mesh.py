"""Meshing many fields at once: batched grid queries inside oriented boxes, marching cubes, PLY.

:func:`mesh_fields` evaluates ``K`` fields on dense grids inside their oriented boxes — one batched
call per chunk of grid points for all models together, so memory is bounded by
``K × chunk_points`` whatever the resolution — runs marching cubes per model (scikit-image, the
optional extra ``batchfield[mesh]``) and maps the vertices back to world coordinates. Vertex colours
come from a second batched query at the vertices.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "Mesh",
    "cut_faces_seen_through",
    "grid_resolution",
    "keep_faces_near",
    "mesh_fields",
    "query_points",
]

#: A field evaluated for K models at once: world points ``[K, M, 3]`` → occupancy ``[K, M]`` or
#: ``(occupancy [K, M], colour [K, M, 3])``.
FieldFn = Callable[[Tensor], Tensor | tuple[Tensor, Tensor]]


@dataclass
class Mesh:
    """A triangle mesh as plain arrays.

    Attributes:
        vertices: ``[V, 3]`` float32 world coordinates.
        faces: ``[F, 3]`` int64 vertex indices.
        colours: ``[V, 3]`` float32 in ``[0, 1]``, or ``None``.
    """

    vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    colours: np.ndarray | None = None

    @property
    def is_empty(self) -> bool:
        """True when the mesh has no faces."""
        return len(self.faces) == 0

    @classmethod
    def read_ply(cls, path: str | os.PathLike) -> Mesh:
        """Read a binary little-endian PLY as written by :meth:`write_ply`.

        Raises:
            ValueError: naming the file when it is not such a PLY.
        """
        path = Path(path)
        data = path.read_bytes()
        head, sep, body = data.partition(b"end_header\n")
        lines = head.decode("ascii", errors="replace").splitlines()
        if (
            not sep
            or not lines
            or lines[0] != "ply"
            or "format binary_little_endian 1.0" not in lines
        ):
            raise ValueError(f"{path} is not a binary little-endian PLY")
        try:
            n_vert = int(next(x for x in lines if x.startswith("element vertex")).split()[-1])
            n_face = int(next(x for x in lines if x.startswith("element face")).split()[-1])
        except (StopIteration, ValueError):
            raise ValueError(f"{path}: PLY header without vertex and face counts") from None
        coloured = "property uchar red" in lines
        vert_dtype = (
            np.dtype([("p", "<f4", 3), ("c", "u1", 3)]) if coloured else np.dtype([("p", "<f4", 3)])
        )
        face_dtype = np.dtype([("n", "u1"), ("i", "<i4", 3)])
        if len(body) != n_vert * vert_dtype.itemsize + n_face * face_dtype.itemsize:
            raise ValueError(f"{path}: truncated PLY body")
        verts = np.frombuffer(body, vert_dtype, count=n_vert)
        faces = np.frombuffer(body, face_dtype, count=n_face, offset=n_vert * vert_dtype.itemsize)
        colours = verts["c"].astype(np.float32) / 255 if coloured else None
        return cls(verts["p"].astype(np.float32), faces["i"].astype(np.int64), colours)

    def write_ply(self, path: str | os.PathLike) -> Path:
        """Write a binary little-endian PLY (vertex colours as uchar when present).

        Example:
            >>> import tempfile, pathlib
            >>> mesh = Mesh(np.eye(3, dtype=np.float32), np.array([[0, 1, 2]]))
            >>> p = mesh.write_ply(pathlib.Path(tempfile.mkdtemp()) / "tri.ply")
            >>> p.read_bytes().split(b"end_header")[0].decode().splitlines()[2:4]
            ['element vertex 3', 'property float x']
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        v = np.asarray(self.vertices, dtype="<f4")
        f = np.asarray(self.faces, dtype="<i4")
        header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(v)}"]
        header += ["property float x", "property float y", "property float z"]
        if self.colours is not None:
            header += ["property uchar red", "property uchar green", "property uchar blue"]
        header += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
        if self.colours is not None:
            rgb = np.clip(np.round(np.asarray(self.colours) * 255), 0, 255).astype(np.uint8)
            vert_dtype = np.dtype([("p", "<f4", 3), ("c", "u1", 3)])
            verts = np.empty(len(v), vert_dtype)
            verts["p"], verts["c"] = v, rgb
        else:
            verts = v
        faces = np.empty(len(f), np.dtype([("n", "u1"), ("i", "<i4", 3)]))
        faces["n"], faces["i"] = 3, f
        from .io import write_atomic  # (a failed write names the file; no half file is left)

        blob = ("\n".join(header) + "\n").encode("ascii") + verts.tobytes() + faces.tobytes()
        return write_atomic(path, blob)


def keep_faces_near(mesh: Mesh, points: np.ndarray | Tensor, max_distance: float) -> Mesh:
    """The part of ``mesh`` that lies near ``points``: its faces whose centroid is within
    ``max_distance`` (Euclidean) of at least one point, with the vertices (and colours) they use.

    Meant for fields fitted to partial observations: a surface that a field puts far from
    everything that was observed is a guess, and this keeps only what lies within a given range of
    the evidence (e.g. an object's back-projected depth points), as a fusion method would.

    Args:
        mesh: any :class:`Mesh` (``faces`` index ``vertices``).
        points: ``[P, 3]`` finite points in the mesh's coordinates; with ``P = 0`` nothing is near,
            and the result is empty.
        max_distance: the range, > 0 (same unit as the coordinates); a centroid exactly at the
            range is kept.

    Returns:
        A new :class:`Mesh`: the kept faces in their original order, re-indexed into the vertices
        they use (kept in their original order); ``mesh`` is not changed.

    Raises:
        ValueError: naming ``points`` or ``max_distance`` when the shape or a value is wrong.

    Example:
        >>> verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [9, 0, 0]], np.float32)
        >>> mesh = Mesh(verts, np.array([[0, 1, 2], [1, 3, 2]]))
        >>> kept = keep_faces_near(mesh, np.zeros((1, 3)), max_distance=1.0)
        >>> kept.faces.tolist(), len(kept.vertices)
        ([[0, 1, 2]], 3)
    """
    pts = points.detach().cpu().numpy() if isinstance(points, Tensor) else np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"keep_faces_near: points must be [P, 3], got {tuple(pts.shape)}")
    pts = pts.astype(np.float64)
    if not np.isfinite(pts).all():
        raise ValueError("keep_faces_near: points hold non-finite values")
    if isinstance(max_distance, bool) or not isinstance(max_distance, (int, float, np.number)):
        raise ValueError(f"keep_faces_near: max_distance must be a number, got {max_distance!r}")
    if not (math.isfinite(max_distance) and max_distance > 0):
        raise ValueError(
            f"keep_faces_near: max_distance must be a finite number > 0, got {max_distance!r}"
        )
    max_distance = float(max_distance)
    faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    verts = np.asarray(mesh.vertices)
    if len(faces) == 0 or len(pts) == 0:
        keep = np.zeros(len(faces), bool)
    else:
        from scipy.spatial import cKDTree

        centroids = verts[faces].astype(np.float64).mean(axis=1)
        dist, _ = cKDTree(pts).query(
            centroids, k=1, distance_upper_bound=np.nextafter(max_distance, np.inf)
        )
        keep = dist <= max_distance
    return _face_subset(mesh, keep)


def _face_subset(mesh: Mesh, keep: np.ndarray) -> Mesh:
    """The faces ``keep`` (bool ``[F]``) of ``mesh`` in their order, with the vertices they use."""
    faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)[keep]
    verts = np.asarray(mesh.vertices)
    used = np.zeros(len(verts), bool)
    used[faces.reshape(-1)] = True
    index = np.cumsum(used) - 1
    colours = None if mesh.colours is None else np.asarray(mesh.colours)[used]
    return Mesh(verts[used], index[faces].astype(np.int64), colours)


def cut_faces_seen_through(
    mesh: Mesh,
    depths: np.ndarray | Tensor,
    camera_to_world: np.ndarray | Tensor,
    intrinsics: np.ndarray | Tensor,
    margin: float,
    *,
    window: int = 1,
    chunk: int = 65536,
) -> Mesh:
    """``mesh`` without the faces that depth images show to be in free space.

    A face is cut when, in at least one view, its centroid is in front of the camera, projects
    onto a pixel of the image, and every depth within ``window`` pixels of that pixel (a
    ``(2·window + 1)²`` square; the pixel alone for ``window=0``) is valid and farther than the
    centroid's own depth by more than ``margin``: the camera saw past that point, so nothing
    is there. Everything else is kept — faces that no view saw (outside every image, or behind an
    observed surface) and faces within ``margin`` of one. The window keeps a face on a depth edge
    (whose pixel may show the far side of the edge) from being cut. This is the evidence a
    fusion method carves with, as a test on a mesh: an occupancy field fitted to partial
    observations keeps its guesses about space no camera has seen, and loses only surfaces that
    an observation contradicts.

    Args:
        mesh: any :class:`Mesh`, in world coordinates.
        depths: ``[V, H, W]`` z-depths (≤ 0 or non-finite: no depth).
        camera_to_world: ``[V, 4, 4]`` poses (pinhole cameras: x right, y down, z forward).
        intrinsics: ``[V, 4]`` ``(fx, fy, cx, cy)``, pixel centres at integer coordinates.
        margin: how much farther (same unit as the depths, > 0) the observed surface must be.
        window: half-size of the square of pixels that must all see past the point (≥ 0).
        chunk: faces per batch (memory: ``V × chunk``).

    Returns:
        A new :class:`Mesh` with the kept faces in their original order, re-indexed into the
        vertices they use; ``mesh`` is not changed.

    Raises:
        ValueError: naming the argument whose shape or value is wrong.

    Example:
        >>> verts = np.array([[0, 0, 1], [.1, 0, 1], [0, .1, 1], [0, 0, 3], [.1, 0, 3], [0, .1, 3]],
        ...                  np.float32)
        >>> mesh = Mesh(verts, np.array([[0, 1, 2], [3, 4, 5]]))  # at 1 m and at 3 m
        >>> depth = np.full((1, 8, 8), 2.0, np.float32)  # a wall at 2 m
        >>> kept = cut_faces_seen_through(mesh, depth, np.eye(4)[None], np.array([[8., 8, 3.5, 3.5]]),
        ...                               margin=0.05)
        >>> kept.vertices[:, 2].tolist()  # the face at 1 m was seen through; the one behind stays
        [3.0, 3.0, 3.0]
    """

    def as_tensor(x: np.ndarray | Tensor, name: str) -> Tensor:
        t = x.detach().cpu() if isinstance(x, Tensor) else torch.from_numpy(np.asarray(x))
        if not t.is_floating_point():
            t = t.double()
        return t.double()

    d = as_tensor(depths, "depths")
    poses = as_tensor(camera_to_world, "camera_to_world")
    k = as_tensor(intrinsics, "intrinsics")
    if d.dim() != 3:
        raise ValueError(f"cut_faces_seen_through: depths must be [V, H, W], got {tuple(d.shape)}")
    V, H, W = d.shape
    if poses.shape != (V, 4, 4):
        raise ValueError(
            f"cut_faces_seen_through: camera_to_world must be [{V}, 4, 4], got {tuple(poses.shape)}"
        )
    if k.shape != (V, 4):
        raise ValueError(
            f"cut_faces_seen_through: intrinsics must be [{V}, 4], got {tuple(k.shape)}"
        )
    if isinstance(margin, bool) or not (isinstance(margin, (int, float)) and margin > 0):
        raise ValueError(f"cut_faces_seen_through: margin must be a number > 0, got {margin!r}")
    if isinstance(window, bool) or not isinstance(window, int) or window < 0:
        raise ValueError(f"cut_faces_seen_through: window must be an int >= 0, got {window!r}")
    faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0 or V == 0:
        return _face_subset(mesh, np.ones(len(faces), bool))
    # the nearest valid depth around each pixel; a window with an invalid pixel sees nothing
    valid = torch.isfinite(d) & (d > 0)
    nearest = torch.where(valid, d, torch.zeros_like(d))
    if window > 0:
        size = 2 * window + 1
        inf = torch.where(valid, d, torch.full_like(d, math.inf))  # min over the window ...
        nearest = -torch.nn.functional.max_pool2d(-inf[:, None], size, 1, window)[:, 0]
        bad = torch.nn.functional.max_pool2d((~valid).double()[:, None], size, 1, window)[:, 0]
        nearest = torch.where(bad > 0, torch.zeros_like(nearest), nearest)  # ... all valid
    world_to_camera = torch.linalg.inv(poses)
    centroids = torch.from_numpy(np.asarray(mesh.vertices, np.float64)[faces].mean(axis=1))
    cut = torch.zeros(len(faces), dtype=torch.bool)
    for a in range(0, len(faces), chunk):
        c = centroids[a : a + chunk]
        cam = (
            torch.einsum("vij,fj->vfi", world_to_camera[:, :3, :3], c)
            + world_to_camera[:, None, :3, 3]
        )
        z = cam[..., 2]
        ahead = z > 0
        zs = torch.where(ahead, z, torch.ones_like(z))
        u = torch.round(k[:, 0, None] * cam[..., 0] / zs + k[:, 2, None])
        v = torch.round(k[:, 1, None] * cam[..., 1] / zs + k[:, 3, None])
        inside = ahead & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        ui = torch.where(inside, u, torch.zeros_like(u)).long()
        vi = torch.where(inside, v, torch.zeros_like(v)).long()
        seen = nearest[torch.arange(V)[:, None], vi, ui]
        free = inside & (seen > 0) & (seen > z + margin)
        cut[a : a + chunk] = free.any(0)
    return _face_subset(mesh, ~cut.numpy())


def grid_resolution(
    half_extents: Tensor, voxel_size: float, max_resolution: int = 256, min_resolution: int = 8
) -> Tensor:
    """Grid points per axis so that voxels are about ``voxel_size`` wide: ``[K, 3]`` int64.

    Example:
        >>> grid_resolution(torch.tensor([[0.5, 0.25, 2.0]]), voxel_size=0.05, max_resolution=64)
        tensor([[21, 11, 64]])
    """
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    n = torch.ceil(2 * half_extents / voxel_size).long() + 1
    return n.clamp(min_resolution, max_resolution)


def _grid_slice(res: Tensor, half: Tensor, start: int, stop: int) -> Tensor:
    """Local coordinates ``[stop − start, 3]`` of the flat grid points ``start … stop−1``
    (C order over the ``res`` axes), generated on demand so whole grids are never held."""
    flat = torch.arange(start, stop, dtype=torch.long)
    ny_nz = int(res[1] * res[2])
    idx = torch.stack(
        [flat // ny_nz, (flat // int(res[2])) % int(res[1]), flat % int(res[2])], dim=-1
    )
    step = 2 * half / (res - 1).to(torch.float64)
    return idx.to(torch.float64) * step - half


def query_points(
    fn: FieldFn,
    points: Sequence[Tensor] | Sequence[Callable[[int, int], Tensor]],
    sizes: list[int] | None = None,
    *,
    chunk_points: int = 65536,
    with_colour: bool = False,
    dtype: torch.dtype = torch.float32,
):
    """Evaluate a K-model field on per-model point sets of different sizes, in batched chunks.

    Args:
        fn: the batched field (``[K, M, 3]`` world points → occupancy ``[K, M]``, or a pair with
            colours ``[K, M, 3]``).
        points: ``K`` tensors ``[n_k, 3]``, or ``K`` callables ``(start, stop) → [stop − start, 3]``
            generating the points of a chunk on demand (then give ``sizes``).
        sizes: the ``n_k`` when ``points`` are callables.
        dtype: dtype of the points handed to ``fn``.
        chunk_points: points per model per call (memory is bounded by ``K × chunk_points``).
        with_colour: also return colours (``fn`` must return the pair).

    Returns:
        a list of ``K`` occupancy tensors ``[n_k]`` (and a list of colours ``[n_k, 3]``).
    """
    K = len(points)
    if sizes is None:
        sizes = [len(p) for p in points]  # type: ignore[arg-type]
        getters: list[Callable[..., Tensor]] = [lambda a, b, p=p: p[a:b] for p in points]
    else:
        getters = list(points)  # type: ignore[arg-type]
    longest = max(sizes, default=0)
    occ = [torch.empty(n) for n in sizes]
    col = [torch.empty(n, 3) for n in sizes] if with_colour else None
    for start in range(0, longest, chunk_points):
        stop = start + chunk_points
        batch = torch.zeros(K, min(chunk_points, longest - start), 3, dtype=dtype)
        for k, get in enumerate(getters):
            if start < sizes[k]:
                part = get(start, min(stop, sizes[k]))
                batch[k, : len(part)] = part.to(dtype)
        with torch.no_grad():
            out = fn(batch)
        o, c = out if isinstance(out, tuple) else (out, None)
        if tuple(o.shape[:2]) != tuple(batch.shape[:2]):
            raise ValueError(
                f"the field returned occupancy of shape {tuple(o.shape)} for points {tuple(batch.shape)}"
            )
        o = o.reshape(K, -1).detach().float().cpu()
        if with_colour and c is None:
            raise ValueError("with_colour=True needs a field that returns (occupancy, colour)")
        for k in range(K):
            n = max(0, min(sizes[k], stop) - start)
            occ[k][start : start + n] = o[k, :n]
            if col is not None and c is not None:
                col[k][start : start + n] = c[k, :n].detach().float().cpu()
    return (occ, col) if with_colour else occ


def _fill_cavities(volume: np.ndarray, level: float, walls: np.ndarray | None = None) -> np.ndarray:
    """``volume`` with its enclosed free cells (below ``level`` and outside ``walls``, not
    6-connected to the grid's boundary through such cells) raised to the volume's maximum."""
    from scipy.ndimage import binary_fill_holes

    solid = volume >= level
    closed = solid if walls is None else solid | walls
    enclosed = binary_fill_holes(closed) & ~closed
    if not enclosed.any():
        return volume
    filled = volume.copy()
    filled[enclosed] = max(float(volume.max()), level)
    return filled


def mesh_fields(
    fn: FieldFn,
    box_to_world: Tensor,
    half_extents: Tensor,
    *,
    resolution: int | Tensor | None = None,
    voxel_size: float | None = None,
    max_resolution: int = 256,
    level: float = 0.5,
    points_per_call: int = 2**18,
    colour: bool = True,
    dtype: torch.dtype = torch.float32,
    names: Sequence[str] | None = None,
    fill_cavities: bool = False,
    closed_by: FieldFn | None = None,
) -> list[Mesh]:
    """Meshes of ``K`` fields, each extracted inside its oriented box.

    Args:
        fn: batched field, world points ``[K, M, 3]`` → occupancy ``[K, M]`` or ``(occupancy,
            colour [K, M, 3])`` — e.g. a closure around a :class:`~batchfield.ModelBank`.
        box_to_world: ``[K, 4, 4]`` rigid transforms of the boxes (rotation and centre).
        half_extents: ``[K, 3]`` box half sizes.
        resolution: grid points per axis (an int for all, or ``[K, 3]``); or give ``voxel_size``
            (adaptive: ``grid_resolution(half_extents, voxel_size, max_resolution)``).
        level: iso-level of marching cubes (occupancy 0.5).
        points_per_call: grid points per field call, over all models together (each call gets
            ``points_per_call // K`` points per model), which bounds the memory of a call.
        colour: query vertex colours (``fn`` must return the pair).
        dtype: dtype of the points handed to ``fn``.
        names: what to call each field in warnings (default ``"field k"``), e.g. ``"object 7"``.
        fill_cavities: mesh each field from the outside: grid cells below ``level`` that no path
            of such cells (6-connected) joins to the box's boundary — closed bubbles inside a
            solid, which no camera can see — count as occupied, so their inner surfaces are not
            meshed. Surfaces open to the boundary are kept.
        closed_by: with ``fill_cavities``, a second batched field (same points → occupancy
            ``[K, M]``, or a pair) whose occupied space (≥ ``level``) also closes cavities — e.g.
            the floor or table an object stands on, from a background model: a hollow that
            opens only into the support counts as enclosed. It is never meshed itself.

    Returns:
        ``K`` :class:`Mesh` objects; a field that never crosses ``level`` inside its box gives an
        empty mesh and a warning that says whether it is empty or full there.

    Example:
        >>> def sphere(x):  # two models, spheres of radius 0.5 and 0.8 around the origin
        ...     r = torch.tensor([0.5, 0.8]).view(2, 1)
        ...     return torch.sigmoid((r - x.norm(dim=-1)) * 50)
        >>> boxes = torch.eye(4).repeat(2, 1, 1)
        >>> meshes = mesh_fields(sphere, boxes, torch.ones(2, 3), resolution=32, colour=False)
        >>> [round(float(np.linalg.norm(m.vertices, axis=1).mean()), 2) for m in meshes]
        [0.5, 0.8]
    """
    try:
        from skimage.measure import marching_cubes
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("mesh_fields needs scikit-image: pip install 'batchfield[mesh]'") from err
    if box_to_world.dim() != 3 or box_to_world.shape[1:] != (4, 4):
        raise ValueError(f"box_to_world must be [K, 4, 4], got {tuple(box_to_world.shape)}")
    K = box_to_world.shape[0]
    if half_extents.shape != (K, 3) or bool((half_extents <= 0).any()):
        raise ValueError(f"half_extents must be positive [{K}, 3], got {tuple(half_extents.shape)}")
    if (resolution is None) == (voxel_size is None):
        raise ValueError("give exactly one of resolution and voxel_size")
    if voxel_size is not None:
        res = grid_resolution(half_extents, voxel_size, max_resolution)
    elif isinstance(resolution, int):
        if resolution < 2:
            raise ValueError(f"resolution must be at least 2, got {resolution}")
        res = torch.full((K, 3), resolution, dtype=torch.long)
    else:
        res = torch.as_tensor(resolution, dtype=torch.long)
        if res.shape != (K, 3) or bool((res < 2).any()):
            raise ValueError(
                f"resolution must be an int ≥ 2 or [{K}, 3] ints ≥ 2, got {tuple(res.shape)}"
            )
    chunk_points = max(1, points_per_call // K)
    rot = box_to_world[:, :3, :3].double().cpu()
    centre = box_to_world[:, :3, 3].double().cpu()
    half = half_extents.double().cpu()
    to_world = lambda k, local: local @ rot[k].T + centre[k]  # noqa: E731

    if closed_by is not None and not fill_cavities:
        raise ValueError("closed_by is used only with fill_cavities=True")
    if names is not None and len(names) != K:
        raise ValueError(f"names: {len(names)} names for {K} fields")
    sizes = [int(res[k].prod()) for k in range(K)]

    def getter(k: int) -> Callable[[int, int], Tensor]:
        return lambda a, b: to_world(k, _grid_slice(res[k], half[k], a, b))

    getters = [getter(k) for k in range(K)]
    occupancy = query_points(fn, getters, sizes, chunk_points=chunk_points, dtype=dtype)
    closing = (
        query_points(closed_by, getters, sizes, chunk_points=chunk_points, dtype=dtype)
        if closed_by is not None
        else None
    )
    meshes: list[Mesh] = []
    for k in range(K):
        volume = occupancy[k].reshape(*res[k].tolist()).numpy()
        if not volume.min() < level < volume.max():
            name = names[k] if names is not None else f"field {k}"
            side = "above" if volume.min() >= level else "below"
            warnings.warn(
                f"{name} never crosses occupancy {level} inside its box (everywhere {side} it): "
                "empty mesh",
                stacklevel=2,
            )
            meshes.append(Mesh())
            continue
        if fill_cavities:
            walls = None if closing is None else closing[k].reshape(volume.shape).numpy() >= level
            volume = _fill_cavities(volume, level, walls)
        spacing = tuple(float(2 * half[k, a] / (res[k, a] - 1)) for a in range(3))
        verts, faces, _, _ = marching_cubes(volume, level=level, spacing=spacing)
        local = torch.from_numpy(verts.astype(np.float64)) - half[k]
        meshes.append(Mesh(to_world(k, local).float().numpy(), faces.astype(np.int64)))
    if colour:
        live = [k for k in range(K) if not meshes[k].is_empty]
        if live:
            pts = [
                torch.from_numpy(meshes[k].vertices) if k in live else torch.zeros(0, 3)
                for k in range(K)
            ]
            _, cols = query_points(
                fn, pts, chunk_points=chunk_points, with_colour=True, dtype=dtype
            )
            for k in live:
                meshes[k].colours = cols[k].clamp(0, 1).numpy()
    return meshes
