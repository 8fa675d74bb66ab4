"""3-D reconstruction metrics as in vMAP / iMAP / NICE-SLAM: accuracy, completion, completion ratio.

- **Accuracy**: mean distance from points sampled on the reconstruction to the ground truth.
- **Completion**: mean distance from points sampled on the ground truth to the reconstruction.
- **Completion ratio**: the fraction of ground-truth samples within 1 cm and within 5 cm.

Distances are point-to-point nearest neighbours between dense surface samples (area-weighted,
uniform on triangles), found exactly with a KD-tree (``scipy.spatial.cKDTree``); samples are drawn
from a seeded generator (the same seed on both sides, so a mesh against itself scores exactly 0 /
0 / 100%), so a metric is deterministic. Point-to-point distances have a floor of about half the
sample spacing (~3 mm for 10k samples on a 0.5 m object). Scene level: all meshes together, 200k
samples each side. Object level: per ground-truth object, 10k samples on its mesh, the
reconstruction cropped to the object's oriented box enlarged by 1/0.9; objects without any
reconstructed surface in their box are listed as ``unobserved`` and left out of the averages
(reported, not dropped silently).

Ground truth: a folder with ``scene.json`` and ``meshes/`` (the synthetic generator's), or a
Replica scene with ``info_semantic.json`` and per-instance ``mesh_semantic.ply_<id>.ply`` files.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from batchfield.mesh import Mesh

from .bounds import Box3D

#: Replica classes that are background (not objects) in vMAP's object-level evaluation
REPLICA_BACKGROUND = {
    "wall",
    "floor",
    "ceiling",
    "undefined",
    "window",
    "door",
    "beam",
    "base-cabinet",
}


def sample_surface(mesh: Mesh, n: int, seed: int = 0) -> np.ndarray:
    """``[n, 3]`` points uniform on the mesh surface (triangles chosen by area); see
    :func:`sample_surface_normals` for their triangles' normals too.

    Example:
        >>> square = Mesh(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32),
        ...               np.array([[0, 1, 2], [0, 2, 3]]))
        >>> pts = sample_surface(square, 1000)
        >>> pts.shape, bool((pts[:, 2] == 0).all()), bool((pts >= 0).all() and (pts <= 1).all())
        ((1000, 3), True, True)
    """
    return sample_surface_normals(mesh, n, seed)[0]


def sample_surface_normals(mesh: Mesh, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`sample_surface`'s points (the same ones for the same ``seed``) and the unit normal
    of the triangle each lies on: ``([n, 3], [n, 3])`` (the normals' sign follows the triangles'
    winding)."""
    if mesh.is_empty:
        raise ValueError("cannot sample an empty mesh")
    v = mesh.vertices.astype(np.float64)
    tri = v[mesh.faces]  # [F, 3, 3]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not area.sum() > 0:
        raise ValueError("the mesh has no area")
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    a, b, c = 1 - s, s * (1 - r2), s * r2
    t = tri[pick]
    normals = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return a[:, None] * t[:, 0] + b[:, None] * t[:, 1] + c[:, None] * t[:, 2], normals


def point_metrics(rec: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Accuracy and completion (metres) and completion ratios (fractions) between point sets.

    Example:
        >>> gt = np.random.default_rng(0).random((2000, 3))
        >>> m = point_metrics(gt + [0.02, 0, 0], gt)
        >>> round(m["completion"], 3) <= 0.02, m["completion_ratio_5cm"]
        (True, 1.0)
    """
    from scipy.spatial import cKDTree

    if len(rec) == 0 or len(gt) == 0:
        raise ValueError(f"need points on both sides, got {len(rec)} reconstructed, {len(gt)} gt")
    acc = cKDTree(gt).query(rec, k=1)[0]
    comp = cKDTree(rec).query(gt, k=1)[0]
    return {
        "accuracy": float(acc.mean()),
        "completion": float(comp.mean()),
        "completion_ratio_1cm": float((comp < 0.01).mean()),
        "completion_ratio_5cm": float((comp < 0.05).mean()),
    }


def merge(meshes: list[Mesh]) -> Mesh:
    """One mesh of several (empty ones skipped)."""
    meshes = [m for m in meshes if not m.is_empty]
    if not meshes:
        return Mesh()
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes])[:-1]
    return Mesh(
        np.concatenate([m.vertices for m in meshes]).astype(np.float32),
        np.concatenate([m.faces + o for m, o in zip(meshes, offsets)]),
    )


@dataclass
class GroundTruth:
    """A scene's ground-truth meshes: ``objects`` (id → mesh), their oriented ``boxes`` and
    ``classes``, and ``background`` (walls, floor, …)."""

    objects: dict[int, Mesh]
    boxes: dict[int, Box3D]
    classes: dict[int, str] = field(default_factory=dict)
    background: Mesh = field(default_factory=Mesh)

    def scene(self) -> Mesh:
        return merge([self.background, *self.objects.values()])


def load_ground_truth(root: str | Path) -> GroundTruth:
    """Read the synthetic generator's folder or a Replica scene (see the module docs).

    Raises:
        FileNotFoundError / ValueError: naming the folder or file at fault.
    """
    root = Path(root)
    if (root / "scene.json").exists():
        meta = json.loads((root / "scene.json").read_text())
        objects, boxes, classes = {}, {}, {}
        for o in meta["objects"]:
            i = int(o["instance"])
            objects[i] = Mesh.read_ply(root / o["mesh"])
            boxes[i] = Box3D(
                np.asarray(o["box_rotation"], float),
                np.asarray(o["box_centre"], float),
                np.asarray(o["box_half_extents"], float),
            )
            classes[i] = o["class"]
        bg = root / "meshes" / "background.ply"
        return GroundTruth(objects, boxes, classes, Mesh.read_ply(bg) if bg.exists() else Mesh())
    if (root / "info_semantic.json").exists():
        return _replica_ground_truth(root)
    raise FileNotFoundError(
        f"{root}: no scene.json (synthetic) or info_semantic.json (Replica) ground truth"
    )


def _replica_ground_truth(root: Path) -> GroundTruth:
    info = json.loads((root / "info_semantic.json").read_text())
    objects, boxes, classes, background = {}, {}, {}, []
    for o in info.get("objects", []):
        i = int(o["id"])
        path = root / f"mesh_semantic.ply_{i}.ply"
        if not path.exists():
            continue
        mesh = read_any_ply(path)
        name = o.get("class_name", "")
        if name in REPLICA_BACKGROUND:
            background.append(mesh)
            continue
        objects[i], classes[i] = mesh, name
        obb = o.get("oriented_bbox")
        if obb is not None:
            quat = np.asarray(obb["orientation"]["rotation"], float)  # (x, y, z, w)
            rot = _quat_to_matrix(quat)
            centre = rot @ np.asarray(obb["abb"]["center"], float) + np.asarray(
                obb["orientation"]["translation"], float
            )
            boxes[i] = Box3D(rot, centre, np.asarray(obb["abb"]["sizes"], float) / 2)
        else:  # fall back to the mesh's own axis-aligned box
            lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
            boxes[i] = Box3D(np.eye(3), (lo + hi) / 2, (hi - lo) / 2)
    if not objects:
        raise ValueError(
            f"{root}: info_semantic.json lists no object with a mesh_semantic.ply_<id>.ply"
        )
    return GroundTruth(objects, boxes, classes, merge(background))


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def read_any_ply(path: str | Path) -> Mesh:
    """A PLY in any of the standard encodings (ascii, binary little or big endian), vertices
    ``x y z`` plus any other properties, faces as index lists (polygons are fanned into
    triangles) — e.g. Replica's per-instance meshes."""
    path = Path(path)
    data = path.read_bytes()
    head, sep, body = data.partition(b"end_header")
    body = body[1:] if body[:1] == b"\n" else body[2:] if body[:2] == b"\r\n" else body
    lines = head.decode("ascii", errors="replace").splitlines()
    if not sep or not lines or lines[0].strip() != "ply":
        raise ValueError(f"{path} is not a PLY file")
    fmt = next((x.split()[1] for x in lines if x.startswith("format")), None)
    elements: list[tuple[str, int, list[tuple[str, ...]]]] = []
    for line in lines:
        parts = line.split()
        if parts[:1] == ["element"]:
            elements.append((parts[1], int(parts[2]), []))
        elif parts[:1] == ["property"] and elements:
            elements[-1][2].append(tuple(parts[1:]))
    types = {
        "char": "i1",
        "int8": "i1",
        "uchar": "u1",
        "uint8": "u1",
        "short": "i2",
        "int16": "i2",
        "ushort": "u2",
        "uint16": "u2",
        "int": "i4",
        "int32": "i4",
        "uint": "u4",
        "uint32": "u4",
        "float": "f4",
        "float32": "f4",
        "double": "f8",
        "float64": "f8",
    }
    try:
        if fmt == "ascii":
            return _ply_ascii(body.decode("ascii").split(), elements)
        if fmt not in ("binary_little_endian", "binary_big_endian"):
            raise ValueError(f"unknown PLY format {fmt!r}")
        end = "<" if fmt == "binary_little_endian" else ">"
        return _ply_binary(body, elements, types, end)
    except (ValueError, KeyError, IndexError, StopIteration) as err:
        raise ValueError(f"{path}: cannot read PLY ({err})") from None


def _ply_binary(body: bytes, elements, types, end) -> Mesh:
    offset, verts, faces = 0, None, []
    for name, count, props in elements:
        if all(p[0] != "list" for p in props):
            dtype = np.dtype([(p[1], end + types[p[0]]) for p in props])
            arr = np.frombuffer(body, dtype, count, offset)
            offset += dtype.itemsize * count
            if name == "vertex":
                verts = np.stack([arr["x"], arr["y"], arr["z"]], 1).astype(np.float32)
            continue
        # elements with a list property (faces): read row by row
        for _ in range(count):
            for p in props:
                if p[0] == "list":
                    ct, it = np.dtype(end + types[p[1]]), np.dtype(end + types[p[2]])
                    n = int(np.frombuffer(body, ct, 1, offset)[0])
                    offset += ct.itemsize
                    idx = np.frombuffer(body, it, n, offset)
                    offset += it.itemsize * n
                    if name == "face" and p[-1] in ("vertex_indices", "vertex_index"):
                        faces.append(idx)
                else:
                    offset += np.dtype(types[p[0]]).itemsize
    return _mesh(verts, faces)


def _ply_ascii(tokens: list[str], elements) -> Mesh:
    pos, verts, faces = 0, None, []
    for name, count, props in elements:
        rows = []
        for _ in range(count):
            row = []
            for p in props:
                if p[0] == "list":
                    n = int(tokens[pos])
                    idx = np.array(tokens[pos + 1 : pos + 1 + n], dtype=np.int64)
                    pos += 1 + n
                    if name == "face":
                        faces.append(idx)
                else:
                    row.append(float(tokens[pos]))
                    pos += 1
            rows.append(row)
        if name == "vertex":
            names = [p[1] for p in props if p[0] != "list"]
            arr = np.asarray(rows, dtype=np.float64).reshape(count, len(names))
            verts = arr[:, [names.index(c) for c in "xyz"]].astype(np.float32)
    return _mesh(verts, faces)


def _mesh(verts, faces) -> Mesh:
    if verts is None:
        raise ValueError("no vertex element")
    tris = [np.stack([f[0:1].repeat(len(f) - 2), f[1:-1], f[2:]], 1) for f in faces if len(f) >= 3]
    return Mesh(
        verts, np.concatenate(tris).astype(np.int64) if tris else np.zeros((0, 3), np.int64)
    )


def read_obj(path: str | Path) -> Mesh:
    """A Wavefront OBJ's vertices (``v x y z``, any colour after them ignored) and faces (``f``,
    indices 1-based or negative, ``i/t/n`` forms; polygons fanned into triangles) — e.g. the
    per-object meshes vMAP's released code writes (trimesh exports). Other statements (``vn``,
    ``vt``, ``o``, ``usemtl`` …) are skipped.

    Example:
        >>> import tempfile
        >>> f = Path(tempfile.mkdtemp()) / "q.obj"
        >>> _ = f.write_text("v 0 0 0\\nv 1 0 0\\nv 1 1 0\\nv 0 1 0\\nf 1/1/1 2/2/1 3/3/1 -1\\n")
        >>> m = read_obj(f)
        >>> m.vertices.shape, m.faces.tolist()
        ((4, 3), [[0, 1, 2], [0, 2, 3]])
    """
    path = Path(path)
    verts: list[list[float]] = []
    faces: list[np.ndarray] = []
    for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        parts = line.split()
        if not parts or parts[0] not in ("v", "f"):
            continue
        try:
            if parts[0] == "v":
                verts.append([float(x) for x in parts[1:4]])
                if len(verts[-1]) != 3:
                    raise ValueError("a vertex needs x y z")
            else:
                idx = np.array([int(x.split("/")[0]) for x in parts[1:]], dtype=np.int64)
                idx = np.where(idx < 0, len(verts) + idx, idx - 1)
                if len(idx) < 3 or idx.min() < 0 or idx.max() >= len(verts):
                    raise ValueError("a face needs 3 or more indices of vertices defined before it")
                faces.append(idx)
        except ValueError as err:
            raise ValueError(f"{path} line {number}: cannot read OBJ ({err})") from None
    if not verts:
        raise ValueError(f"{path}: cannot read OBJ (no vertices)")
    return _mesh(np.asarray(verts, dtype=np.float32), faces)


def _released_vmap_meshes(folder: Path) -> dict[int, Path]:
    """The newest ``frame_<n>_obj<id>.obj`` per id in ``folder`` (the released vMAP code's
    ``scene_mesh/`` naming; id 0 is its background)."""
    newest: dict[int, tuple[int, Path]] = {}
    for p in folder.glob("frame_*_obj*.obj"):
        frame, _, obj = p.stem[len("frame_") :].partition("_obj")
        if frame.isdigit() and obj.isdigit():
            k, i = int(frame), int(obj)
            if i not in newest or k > newest[i][0]:
                newest[i] = (k, p)
    return {i: p for i, (_, p) in sorted(newest.items())}


def load_reconstruction(folder: str | Path) -> tuple[dict[int, Mesh], Mesh]:
    """Per-object meshes and the full reconstruction of a folder of meshes (or of its
    ``meshes/`` subfolder).

    Objects: ``object_<id>.ply`` (or ``.obj``) — this project's naming — or, in a folder without
    those, the released vMAP code's ``frame_<n>_obj<id>.obj`` (the newest frame of each id; id 0,
    its background, counts for the scene only). The scene: ``combined.ply`` alone when present,
    else every mesh the folder holds (each PLY; the OBJs chosen above)."""
    folder = Path(folder)
    if (folder / "meshes").is_dir():
        folder = folder / "meshes"
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder} is not a folder of meshes")
    paths = {
        int(p.stem.split("_")[1]): p
        for p in sorted([*folder.glob("object_*.ply"), *folder.glob("object_*.obj")])
        if p.stem.split("_")[1].isdigit()
    }
    extra: list[Path] = []
    if not paths:
        released = _released_vmap_meshes(folder)
        extra = [released.pop(0)] if 0 in released else []
        paths = released
    objects = {i: read_obj(p) if p.suffix == ".obj" else read_any_ply(p) for i, p in paths.items()}
    if (folder / "combined.ply").exists():
        scene = read_any_ply(folder / "combined.ply")
    else:
        plys = [read_any_ply(p) for p in sorted(folder.glob("*.ply"))]
        objs = [objects[i] for i, p in paths.items() if p.suffix == ".obj"]
        scene = merge(plys + objs + [read_obj(p) for p in extra])
    if scene.is_empty and not objects:
        raise FileNotFoundError(
            f"{folder} holds no meshes (*.ply, object_<id>.obj or the released vMAP code's "
            "frame_<n>_obj<id>.obj)"
        )
    return objects, scene


#: one view of the sequence for :func:`observed_points`: ``(depth [H, W], camera_to_world
#: [4, 4], (fx, fy, cx, cy))``
View = tuple[np.ndarray, np.ndarray, tuple[float, float, float, float]]


def observed_points(
    points: np.ndarray,
    views: Sequence[View],
    tolerance: float = 0.03,
    normals: np.ndarray | None = None,
    max_incidence: float | None = None,
) -> np.ndarray:
    """Which of ``points [N, 3]`` some camera saw: in at least one view the point lies in front
    of the camera, projects onto a pixel of the image, and that pixel's depth is within
    ``tolerance`` of the point's own z-depth (it is the surface the camera observed there, not
    something behind or in front of it). With ``normals`` ``[N, 3]`` (unit, either sign) and
    ``max_incidence`` (degrees), only views that see the point's surface at most that far from
    head-on count (a face seen edge-on covers a few pixels and is barely observed). Returns
    ``bool [N]``.

    Example:
        >>> depth = np.full((4, 4), 2.0)
        >>> pts = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 3.0], [9.0, 0.0, 2.0]])
        >>> observed_points(pts, [(depth, np.eye(4), (2.0, 2.0, 1.5, 1.5))]).tolist()
        [True, False, False]
        >>> view = [(depth, np.eye(4), (2.0, 2.0, 1.5, 1.5))]
        >>> facing, edge_on = np.array([[0.0, 0.0, -1.0]]), np.array([[1.0, 0.0, 0.0]])
        >>> [observed_points(pts[:1], view, normals=n, max_incidence=60.0).tolist()
        ...  for n in (facing, edge_on)]
        [[True], [False]]
    """
    if (normals is None) != (max_incidence is None):
        raise ValueError("observed_points: give normals and max_incidence together")
    return _observed(points, views, tolerance, normals, [max_incidence])[0]


def _observed(
    points: np.ndarray,
    views: Sequence[View],
    tolerance: float,
    normals: np.ndarray | None,
    limits: Sequence[float | None],
) -> list[np.ndarray]:
    """:func:`observed_points` for each incidence limit in ``limits`` (None: none), in one pass
    over the views."""
    min_cos = [None if m is None else np.cos(np.radians(m)) for m in limits]
    seens = [np.zeros(len(points), bool) for _ in limits]
    pts = np.asarray(points, np.float64)
    for depth, pose, (fx, fy, cx, cy) in views:
        inv = np.linalg.inv(np.asarray(pose, np.float64))
        cam = pts @ inv[:3, :3].T + inv[:3, 3]
        z = cam[:, 2]
        ahead = z > 1e-6
        zs = np.where(ahead, z, 1.0)
        u = np.rint(fx * cam[:, 0] / zs + cx)
        v = np.rint(fy * cam[:, 1] / zs + cy)
        H, W = depth.shape
        inside = ahead & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        ui, vi = u[inside].astype(np.int64), v[inside].astype(np.int64)
        d = depth[vi, ui]
        hit = (d > 0) & (np.abs(d - z[inside]) <= tolerance)
        where = np.flatnonzero(inside)
        facing = None
        if normals is not None and any(c is not None for c in min_cos):
            ray = cam[inside] / np.linalg.norm(cam[inside], axis=1, keepdims=True)
            facing = np.abs((ray * (normals[inside] @ inv[:3, :3].T)).sum(axis=1))
        for seen, cos in zip(seens, min_cos, strict=True):
            if cos is None:
                seen[where[hit]] = True
            else:
                assert facing is not None
                seen[where[hit & (facing >= cos)]] = True
    return seens


def frame_views(frames: Iterable) -> list[View]:
    """The :data:`View` of each frame (its depth, pose and intrinsics) for :func:`evaluate`."""
    out = []
    for f in frames:
        cam = f.camera
        out.append((np.asarray(f.depth), np.asarray(f.pose), (cam.fx, cam.fy, cam.cx, cam.cy)))
    return out


def _cm(metres: float | None) -> str:
    return "-" if metres is None else f"{100 * metres:.2f}"


def format_observed(rows: dict[str, dict], mean: str = "object_mean") -> str | None:
    """A Markdown table of each method's object completion over the observed part of the
    objects' surfaces (``None`` when no row has it)."""
    lines = [
        "| method | observed part of the surfaces [%] | object Comp, observed part [cm] "
        "| object C.R. <5cm, observed part [%] "
        f"| object Comp, part seen ≤ {FRONTAL_INCIDENCE:.0f}° from head-on [cm] |",
        "|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        o = r.get(mean) or {}
        if "completion_observed" not in o:
            continue
        lines.append(
            f"| {name} | {100 * o['observed_fraction']:.1f} | {100 * o['completion_observed']:.2f} "
            f"| {100 * o['completion_ratio_5cm_observed']:.1f} "
            f"| {_cm(o.get('completion_observed_frontal'))} |"
        )
    return "\n".join(lines) if len(lines) > 2 else None


def evaluate(
    objects: dict[int, Mesh],
    scene: Mesh,
    gt: GroundTruth,
    *,
    scene_samples: int = 200_000,
    object_samples: int = 10_000,
    box_scale: float = 1 / 0.9,
    seed: int = 0,
    per_object_meshes: bool = True,
    views: Sequence[View] | None = None,
) -> dict:
    """Scene- and object-level metrics of a reconstruction against ``gt``.

    Args:
        objects: per-object meshes by ground-truth id (vMAP's or TSDF-Fusion's own object
            meshes). With ``per_object_meshes`` and any object meshes given, the object level
            uses them alone: an object without a mesh of its own is unobserved (cropping the whole
            scene would score the floor under it as the object). Without object meshes (iMAP*,
            NICE-SLAM, any scene mesh), every object is cropped from ``scene``.
        scene: the whole reconstruction.
        gt: the ground truth.
        box_scale: ground-truth boxes are enlarged by this for cropping (vMAP: 1 / 0.9).
        views: the frames the method was given (depth, true pose, intrinsics); with them, each
            object also gets its completion over the part of its true surface those frames
            observed (:func:`observed_points`): ``completion_observed``,
            ``completion_ratio_5cm_observed`` and ``observed_fraction`` (where it saw any), and
            ``completion_observed_frontal`` over the part some frame saw at most
            :data:`FRONTAL_INCIDENCE` degrees from head-on (faces seen edge-on left out).

    Returns:
        ``{"scene": metrics, "objects": {id: metrics + class}, "object_mean": metrics,
        "unobserved": [ids], "present": n}`` (distances in metres, ratios as fractions;
        ``present`` is the number of ground-truth objects, so ``len(objects)`` of ``present``
        were reconstructed).
    """
    out: dict = {"scene": None, "objects": {}, "unobserved": [], "present": len(gt.objects)}
    gt_scene = gt.scene()
    if not scene.is_empty and not gt_scene.is_empty:
        out["scene"] = point_metrics(
            sample_surface(scene, scene_samples, seed),
            sample_surface(gt_scene, scene_samples, seed + 1),
        )
    for i, gt_mesh in sorted(gt.objects.items()):
        box = gt.boxes[i]
        source = objects.get(i) if per_object_meshes and objects else scene
        crop = None
        if source is not None:
            crop = _crop(source, Box3D(box.rotation, box.centre, box.half * box_scale))
        if crop is None:
            out["unobserved"].append(i)
            continue
        rec = sample_surface(crop, object_samples, seed + i)
        truth, truth_normals = sample_surface_normals(gt_mesh, object_samples, seed + i)
        metrics = point_metrics(rec, truth)
        if views:
            from scipy.spatial import cKDTree

            seen, frontal = _observed(truth, views, 0.03, truth_normals, [None, FRONTAL_INCIDENCE])
            metrics["observed_fraction"] = float(seen.mean())
            if seen.any():
                comp = cKDTree(rec).query(truth[seen], k=1)[0]
                metrics["completion_observed"] = float(comp.mean())
                metrics["completion_ratio_5cm_observed"] = float((comp < 0.05).mean())
            if frontal.any():
                comp = cKDTree(rec).query(truth[frontal], k=1)[0]
                metrics["completion_observed_frontal"] = float(comp.mean())
        out["objects"][i] = {"class": gt.classes.get(i, ""), **metrics}
    out["object_mean"] = object_mean(out["objects"])
    return out


def visible_objects(instance_maps, min_pixels: int = 100) -> list[int]:
    """The object ids (> 0) that cover at least ``min_pixels`` pixels in at least one of the given
    instance maps (the frames a method saw): the objects a method could be expected to
    reconstruct. (vMAP skips objects whose 2-D box is 10 pixels or less; an object never bigger
    than a few dozen pixels — a ring across the room — is not counted as seen.)

    Example:
        >>> a = np.zeros((20, 20), np.int32); a[:12, :12] = 1; a[0, :50] = 2
        >>> visible_objects([a, a], min_pixels=100)
        [1]
    """
    best: dict[int, int] = {}
    for inst in instance_maps:
        ids, n = np.unique(np.asarray(inst), return_counts=True)
        for i, c in zip(ids.tolist(), n.tolist()):
            if i > 0:
                best[i] = max(best.get(i, 0), c)
    return sorted(i for i, c in best.items() if c >= min_pixels)


def meshes_by_ground_truth_id(meshes: dict[int, Mesh], stands_for: dict[int, int]) -> dict:
    """A map's object meshes keyed by the ground-truth object each map object stands for (see
    :meth:`~vmap_slam.association.AssociationReport.stands_for`): with predicted association the
    map's ids are its own. Map objects that stand for the same object (a split) are merged into
    one mesh; map objects that stand for none are dropped.

    Example:
        >>> m = Mesh(np.zeros((3, 3), np.float32), np.array([[0, 1, 2]]))
        >>> out = meshes_by_ground_truth_id({1: m, 2: m, 3: m}, {1: 7, 2: 7, 3: 9})
        >>> sorted(out), len(out[7].faces)
        ([7, 9], 2)
    """
    grouped: dict[int, list[Mesh]] = {}
    for i, mesh in meshes.items():
        if i in stands_for and not mesh.is_empty:
            grouped.setdefault(stands_for[i], []).append(mesh)
    return {g: parts[0] if len(parts) == 1 else merge(parts) for g, parts in grouped.items()}


def relabel_to_exact_ids(instance: np.ndarray, exact: np.ndarray) -> np.ndarray:
    """Per-frame instance ids (shuffled, as a 2-D segmenter gives them) renamed to the exact id
    each one overlaps most, keeping the masks as they are (their noise included): perfect
    association for a baseline that has none of its own. Unknown (< 0) and background (0) pixels
    stay as they are; an instance over no exact object becomes unknown.

    Example:
        >>> noisy = np.array([[7, 7, 0], [7, 9, -1]]); exact = np.array([[2, 2, 0], [0, 0, 0]])
        >>> relabel_to_exact_ids(noisy, exact).tolist()
        [[2, 2, 0], [2, -1, -1]]
    """
    out = np.where(instance > 0, -1, instance).astype(np.int32)
    for i in np.unique(instance[instance > 0]):
        mask = instance == i
        ids, counts = np.unique(exact[mask], return_counts=True)
        keep = ids > 0
        if keep.any():
            out[mask] = int(ids[keep][counts[keep].argmax()])
    return out


OBJECT_METRICS = ("accuracy", "completion", "completion_ratio_1cm", "completion_ratio_5cm")
#: with the frames (:func:`evaluate`'s ``views``): completion over the observed part
OBSERVED_METRICS = (
    "completion_observed",
    "completion_ratio_5cm_observed",
    "observed_fraction",
    "completion_observed_frontal",
)
#: degrees: ``completion_observed_frontal`` is over the surface some frame saw at most this far
#: from head-on (:func:`observed_points`' ``max_incidence``)
FRONTAL_INCIDENCE = 75.0


def object_mean(objects: dict, ids=None) -> dict[str, float] | None:
    """The mean of each object metric over ``objects`` (``{id: metrics}``), or over the ``ids``
    among them; ``None`` when that leaves no object."""
    chosen = [m for i, m in objects.items() if ids is None or i in ids]
    if not chosen:
        return None
    keys = [*OBJECT_METRICS, *(k for k in OBSERVED_METRICS if all(k in m for m in chosen))]
    return {k: float(np.mean([m[k] for m in chosen])) for k in keys}


def add_common_means(results: dict[str, dict]) -> list[int]:
    """Give every result (one per method, from :func:`evaluate` on the same ground truth) an
    ``object_mean_common``: its object means over the objects that *every* method reconstructed.

    Means over each method's own objects can hide or invent a difference (a method that
    reconstructs one more, hard object scores worse on average); over the common set they compare
    like with like. Returns the common ids (also stored as ``common_objects``).

    Example:
        >>> a = {"objects": {1: dict.fromkeys(OBJECT_METRICS, 0.01), 2: dict.fromkeys(OBJECT_METRICS, 0.05)}}
        >>> b = {"objects": {1: dict.fromkeys(OBJECT_METRICS, 0.02)}}
        >>> add_common_means({"a": a, "b": b}), a["object_mean_common"]["accuracy"]
        ([1], 0.01)
    """
    sets = [set(r.get("objects") or {}) for r in results.values()]
    common = sorted(set.intersection(*sets)) if sets else []
    for r in results.values():
        r["common_objects"] = common
        r["object_mean_common"] = object_mean(r.get("objects") or {}, set(common))
    return common


def _crop(mesh: Mesh, box: Box3D) -> Mesh | None:
    """The faces of ``mesh`` with all three vertices inside ``box`` (``None`` when no area)."""
    if mesh.is_empty:
        return None
    inside = box.contains(mesh.vertices.astype(np.float64))
    keep = inside[mesh.faces].all(1)
    if not keep.any():
        return None
    faces = mesh.faces[keep]
    v = mesh.vertices[faces].astype(np.float64)
    if not (np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1) > 0).any():
        return None
    return Mesh(mesh.vertices, faces)


def format_table(rows: dict[str, dict], mean: str = "object_mean") -> str:
    """A Markdown table in the shape of the paper's Table 2 (cm and %), one row per method.

    ``mean`` picks the object averages: ``"object_mean"`` (over each method's own objects) or
    ``"object_mean_common"`` (over the objects every method made, see :func:`add_common_means`).
    The last column is the number of objects made out of those present.
    """
    lines = [
        "| method | scene Acc [cm] | scene Comp [cm] | scene C.R. <5cm [%] | object Acc [cm] "
        "| object Comp [cm] | object C.R. <1cm [%] | object C.R. <5cm [%] | objects made |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        s, o = r.get("scene") or {}, r.get(mean) or {}
        made = "—"
        if "present" in r and r.get("objects") is not None:
            made = f"{len(r['objects'])} of {r['present']}"
            if "visible" in r:  # made of the visible ones, then of all present
                seen = len(set(r["objects"]) & set(r["visible"]))
                made = f"{seen} of {len(r['visible'])} seen ({made})"

        def cm(d, k):
            return f"{100 * d[k]:.2f}" if k in d else "—"

        def pc(d, k):
            return f"{100 * d[k]:.1f}" if k in d else "—"

        lines.append(
            f"| {name} | {cm(s, 'accuracy')} | {cm(s, 'completion')} | {pc(s, 'completion_ratio_5cm')} "
            f"| {cm(o, 'accuracy')} | {cm(o, 'completion')} | {pc(o, 'completion_ratio_1cm')} "
            f"| {pc(o, 'completion_ratio_5cm')} | {made} |"
        )
    return "\n".join(lines)


def view_metrics(rendered: dict[str, np.ndarray], rgb: np.ndarray, depth: np.ndarray) -> dict:
    """Image metrics of one rendered view against ground truth.

    Returns ``depth_l1`` (metres, mean over pixels with valid ground-truth depth), ``psnr`` (dB,
    colours in [0, 1]) and ``ssim`` (scikit-image's, over the RGB image).

    Example:
        >>> rgb = np.random.default_rng(0).integers(0, 256, (32, 32, 3), dtype=np.uint8)
        >>> d = np.ones((32, 32), np.float32)
        >>> m = view_metrics({"rgb": rgb, "depth": d + 0.01}, rgb, d)
        >>> round(m["depth_l1"], 4), m["psnr"], round(m["ssim"], 4)
        (0.01, inf, 1.0)
    """
    from skimage.metrics import structural_similarity

    if rendered["rgb"].shape != rgb.shape or rendered["depth"].shape != depth.shape:
        raise ValueError(
            f"rendered {rendered['rgb'].shape} / {rendered['depth'].shape} and ground truth "
            f"{rgb.shape} / {depth.shape} differ in shape"
        )
    a = rendered["rgb"].astype(np.float64) / 255
    b = rgb.astype(np.float64) / 255
    mse = float(np.mean((a - b) ** 2))
    valid = depth > 0
    return {
        "depth_l1": float(np.abs(rendered["depth"][valid] - depth[valid]).mean())
        if valid.any()
        else float("nan"),
        "psnr": float("inf") if mse == 0 else float(-10 * np.log10(mse)),
        "ssim": float(structural_similarity(a, b, channel_axis=2, data_range=1.0)),
    }


def novel_view_metrics(render, frames) -> dict:
    """Render each ground-truth frame's pose with ``render(pose, camera) → {"rgb", "depth"}`` and
    score it (:func:`view_metrics`); returns per-view metrics and their means. LPIPS is not
    reported: its network weights do not ship in a package and are not downloaded at run time."""
    views = []
    for frame in frames:
        view = render(frame.pose, frame.camera)
        views.append({"frame": frame.index, **view_metrics(view, frame.rgb, frame.depth)})
    if not views:
        raise ValueError("no held-out views to evaluate")
    keys = ("depth_l1", "psnr", "ssim")
    return {"views": views, "mean": {k: float(np.mean([v[k] for v in views])) for k in keys}}


def format_view_table(rows: dict[str, dict | None]) -> str:
    """A Markdown table of novel-view metrics (means), one row per method."""
    lines = ["| method | depth L1 [cm] | PSNR [dB] | SSIM |", "|---|---|---|---|"]
    for name, r in rows.items():
        if not r:
            lines.append(f"| {name} | — | — | — |")
            continue
        m = r["mean"]
        lines.append(f"| {name} | {100 * m['depth_l1']:.2f} | {m['psnr']:.2f} | {m['ssim']:.3f} |")
    return "\n".join(lines)
