"""A built-in synthetic RGB-D scene with exact ground truth (no download needed).

A room (floor, four walls, ceiling) as background and objects made of analytic primitives — boxes,
spheres, capped cylinders, capsules and tori — alone or composed (a table with legs, a chair, a
shelf, a mug with a handle, a lamp). Frames are rendered by exact ray casting: boxes through batchfield's ray–OBB slab
test, spheres and cylinders in closed form, tori and capsules by sphere tracing to 1e-6 m. Colours are procedural
textures (stripes, checkers, gradients) with Lambert shading. Ground truth: per-object meshes
(marching cubes of the exact signed distance, with batchfield's mesher), the room mesh, oriented
boxes and classes in ``scene.json``.

The scene is written in vMAP's Replica format (see :mod:`replica`) to a cache folder and reused when
the same preset and seed are asked again.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from batchfield.mesh import Mesh, mesh_fields
from batchfield.rays import PinholeCamera, camera_rays, ray_obb_intersect, transform_rays

from .realism import Realism, apply_realism, perturb_pose

#: vMAP's Replica camera (1200×680, fx = fy = 600); the synthetic presets use scaled versions.
REPLICA_CAMERA = PinholeCamera(fx=600.0, fy=600.0, cx=599.5, cy=339.5, width=1200, height=680)

#: semantic classes: background ones use Replica's ids (so the Replica reader merges them)
CLASSES = {
    "ceiling": 31,
    "floor": 40,
    "wall": 93,
    "table": 101,
    "chair": 102,
    "shelf": 103,
    "mug": 104,
    "box": 105,
    "ball": 106,
    "vase": 107,
    "ring": 108,
    "lamp": 109,
}
BACKGROUND_CLASSES = (31, 40, 93)


# ----------------------------------------------------------------------------- geometry
@dataclass
class Part:
    """One primitive in world coordinates: ``kind`` in box / sphere / cylinder / torus.

    ``size``: box half extents (3); sphere (r,); cylinder (r, half height); torus (R, r).
    ``pose``: world-from-part rigid transform (the primitive's axis is local z).
    """

    kind: str
    size: list[float]
    pose: list[list[float]]

    def matrix(self) -> Tensor:
        return torch.tensor(self.pose, dtype=torch.float64)

    def half_extents(self) -> Tensor:
        s = self.size
        if self.kind == "box":
            return torch.tensor(s, dtype=torch.float64)
        if self.kind == "sphere":
            return torch.full((3,), s[0], dtype=torch.float64)
        if self.kind == "cylinder":
            return torch.tensor([s[0], s[0], s[1]], dtype=torch.float64)
        if self.kind == "capsule":  # (r, half length of the axis segment)
            return torch.tensor([s[0], s[0], s[1] + s[0]], dtype=torch.float64)
        return torch.tensor([s[0] + s[1], s[0] + s[1], s[1]], dtype=torch.float64)

    def local(self, p: Tensor) -> Tensor:
        m = self.matrix()
        return (p - m[:3, 3]) @ m[:3, :3]

    def sdf(self, p: Tensor) -> Tensor:
        """Signed distance of world points ``[..., 3]`` (exact for all four kinds)."""
        q = self.local(p)
        s = self.size
        if self.kind == "box":
            d = q.abs() - torch.tensor(s, dtype=q.dtype)
            return d.clamp_min(0).norm(dim=-1) + d.amax(-1).clamp_max(0)
        if self.kind == "sphere":
            return q.norm(dim=-1) - s[0]
        if self.kind == "cylinder":
            d = torch.stack([q[..., :2].norm(dim=-1) - s[0], q[..., 2].abs() - s[1]], -1)
            return d.clamp_min(0).norm(dim=-1) + d.amax(-1).clamp_max(0)
        if self.kind == "capsule":
            axis = torch.zeros_like(q)
            axis[..., 2] = q[..., 2].clamp(-s[1], s[1])
            return (q - axis).norm(dim=-1) - s[0]
        ring = torch.stack([q[..., :2].norm(dim=-1) - s[0], q[..., 2]], -1)
        return ring.norm(dim=-1) - s[1]

    def intersect(self, o: Tensor, d: Tensor) -> Tensor:
        """First hit ``t ≥ 0`` of world rays ``[R, 3]`` (inf where missed)."""
        m = self.matrix()
        near, far, hit = ray_obb_intersect(o, d, m.unsqueeze(0), self.half_extents().unsqueeze(0))
        near, far, hit = near[0], far[0], hit[0]
        inf = torch.full_like(near, math.inf)
        if self.kind == "box":
            return torch.where(hit, near, inf)
        ol, dl = (o - m[:3, 3]) @ m[:3, :3], d @ m[:3, :3]
        if self.kind == "sphere":
            return _first_root(
                dl.square().sum(-1),
                2 * (ol * dl).sum(-1),
                ol.square().sum(-1) - self.size[0] ** 2,
                hit,
                near,
                far,
            )
        if self.kind == "cylinder":
            r, h = self.size
            a = dl[:, 0] ** 2 + dl[:, 1] ** 2
            side = _first_root(
                a,
                2 * (ol[:, 0] * dl[:, 0] + ol[:, 1] * dl[:, 1]),
                ol[:, 0] ** 2 + ol[:, 1] ** 2 - r * r,
                hit,
                near,
                far,
            )
            z = ol[:, 2] + side * dl[:, 2]
            side = torch.where(z.abs() <= h + 1e-9, side, inf)
            caps = inf
            for zc in (-h, h):
                safe = torch.where(dl[:, 2] == 0, torch.ones_like(dl[:, 2]), dl[:, 2])
                t = torch.where(dl[:, 2] == 0, inf, (zc - ol[:, 2]) / safe)
                p = ol + t.unsqueeze(-1) * dl
                ok = (t >= 0) & (p[:, 0] ** 2 + p[:, 1] ** 2 <= r * r)
                caps = torch.minimum(caps, torch.where(ok, t, inf))
            return torch.where(hit, torch.minimum(side, caps), inf)
        # torus and capsule: sphere tracing of the rays that enter its bounding box (the SDF is exact, so the
        # steps never overshoot the surface)
        out = inf.clone()
        idx = hit.nonzero().squeeze(-1)
        if idx.numel() == 0:
            return out
        oi, di = o[idx], d[idx]
        scale = di.norm(dim=-1)
        t = near[idx].clone()
        for _ in range(200):
            dist = self.sdf(oi + t.unsqueeze(-1) * di) / scale
            t = t + dist.clamp_min(0)
            if bool(((dist < 1e-7) | (t > far[idx])).all()):
                break
        ok = (self.sdf(oi + t.unsqueeze(-1) * di).abs() < 1e-6) & (t <= far[idx] + 1e-6)
        out[idx] = torch.where(ok, t, inf[idx])
        return out


def _first_root(a: Tensor, b: Tensor, c: Tensor, hit: Tensor, near: Tensor, far: Tensor) -> Tensor:
    disc = b * b - 4 * a * c
    sq = disc.clamp_min(0).sqrt()
    safe = torch.where(a == 0, torch.ones_like(a), a)
    t0, t1 = (-b - sq) / (2 * safe), (-b + sq) / (2 * safe)
    t = torch.where(t0 >= 0, t0, t1)
    ok = hit & (disc >= 0) & (a != 0) & (t >= 0)
    return torch.where(ok, t, torch.full_like(t, math.inf))


@dataclass
class SceneObject:
    """An object: instance id (> 0), class, parts, and a procedural texture."""

    instance: int
    class_name: str
    parts: list[Part]
    colour: list[float]
    pattern: str = "plain"
    frequency: float = 8.0
    #: world-from-object transform (the object stands upright: yaw about z only)
    pose: list[list[float]] = field(default_factory=lambda: np.eye(4).tolist())

    def sdf(self, p: Tensor) -> Tensor:
        return torch.stack([part.sdf(p) for part in self.parts]).amin(0)

    def bounds(self, frame: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Bounding box (min, max) of the parts' boxes, axis-aligned in world coordinates or, with
        ``frame`` (a world-from-frame transform), in that frame."""
        lo, hi = [], []
        inv = torch.linalg.inv(frame) if frame is not None else torch.eye(4, dtype=torch.float64)
        for part in self.parts:
            m = inv @ part.matrix()
            h = part.half_extents()
            corners = (
                torch.tensor(
                    [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                    dtype=torch.float64,
                )
                * h
            )
            w = corners @ m[:3, :3].T + m[:3, 3]
            lo.append(w.amin(0))
            hi.append(w.amax(0))
        return torch.stack(lo).amin(0), torch.stack(hi).amax(0)


def _pose(x: float, y: float, z: float, yaw: float = 0.0, pitch: float = 0.0) -> list[list[float]]:
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    m = np.eye(4)
    m[:3, :3] = rz @ rx
    m[:3, 3] = [x, y, z]
    return m.tolist()


def _local_to_world(base: list[list[float]], local: list[list[float]]) -> list[list[float]]:
    return (np.array(base) @ np.array(local)).tolist()


def make_object(
    kind: str,
    instance: int,
    x: float,
    y: float,
    yaw: float,
    rng: np.random.Generator,
    floor: float = 0.0,
) -> SceneObject:
    """One object of class ``kind`` standing at ``(x, y)`` on a surface at height ``floor``."""
    base = _pose(x, y, floor, yaw)
    parts: list[tuple[str, list[float], list[list[float]]]] = []
    if kind == "table":
        w, d, h = rng.uniform(0.5, 0.8), rng.uniform(0.35, 0.5), rng.uniform(0.45, 0.6)
        parts.append(("box", [w, d, 0.025], _pose(0, 0, h - 0.025)))
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(
                    (
                        "box",
                        [0.025, 0.025, (h - 0.05) / 2],
                        _pose(sx * (w - 0.05), sy * (d - 0.05), (h - 0.05) / 2),
                    )
                )
    elif kind == "chair":
        s, h = rng.uniform(0.2, 0.25), rng.uniform(0.4, 0.45)
        parts.append(("box", [s, s, 0.02], _pose(0, 0, h)))
        parts.append(("box", [0.02, s, 0.2], _pose(-s + 0.02, 0, h + 0.2)))
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(
                    ("cylinder", [0.018, h / 2], _pose(sx * (s - 0.03), sy * (s - 0.03), h / 2))
                )
    elif kind == "shelf":
        w, d, h = rng.uniform(0.3, 0.5), 0.15, rng.uniform(0.8, 1.4)
        for sx in (-1, 1):
            parts.append(("box", [0.015, d, h / 2], _pose(sx * w, 0, h / 2)))
        for k in range(4):
            parts.append(("box", [w, d, 0.012], _pose(0, 0, 0.012 + k * (h - 0.024) / 3)))
    elif kind == "mug":
        r, hh = rng.uniform(0.035, 0.05), rng.uniform(0.04, 0.06)
        parts.append(("cylinder", [r, hh], _pose(0, 0, hh)))
        parts.append(
            (
                "torus",
                [0.6 * hh, 0.008],
                _local_to_world(_pose(r + 0.3 * hh, 0, hh), _pose(0, 0, 0, 0, math.pi / 2)),
            )
        )
    elif kind == "box":
        e = rng.uniform(0.05, 0.3, size=3)
        parts.append(("box", e.tolist(), _pose(0, 0, e[2])))
    elif kind == "ball":
        r = rng.uniform(0.05, 0.2)
        parts.append(("sphere", [r], _pose(0, 0, r)))
    elif kind == "vase":
        r, hh = rng.uniform(0.05, 0.12), rng.uniform(0.1, 0.3)
        parts.append(("cylinder", [r, hh], _pose(0, 0, hh)))
        parts.append(("sphere", [r * 1.3], _pose(0, 0, hh * 0.6)))
    elif kind == "ring":
        R, r = rng.uniform(0.08, 0.15), rng.uniform(0.025, 0.05)
        parts.append(("torus", [R, r], _pose(0, 0, r)))
    elif kind == "lamp":  # a base disc, a thin pole and a capsule shade
        h = rng.uniform(0.3, 0.6)
        parts.append(("cylinder", [0.08, 0.01], _pose(0, 0, 0.01)))
        parts.append(("cylinder", [0.01, h / 2], _pose(0, 0, h / 2)))
        parts.append(("capsule", [0.06, 0.05], _pose(0, 0, h + 0.06)))
    else:
        raise ValueError(f"unknown object kind {kind!r}")
    world = [Part(k, s, _local_to_world(base, p)) for k, s, p in parts]
    pattern = ["plain", "stripes", "checkers", "gradient"][int(rng.integers(4))]
    return SceneObject(
        instance,
        kind,
        world,
        rng.uniform(0.15, 0.95, 3).tolist(),
        pattern,
        float(rng.uniform(4, 16)),
        base,
    )


# ----------------------------------------------------------------------------- scene
@dataclass
class Preset:
    width: int
    height: int
    frames: int
    objects: int
    room: tuple[float, float, float]
    kinds: tuple[str, ...]
    radius: float = 0.55  # trajectory radius as a fraction of the room half size
    novel_views: int = 8  # held-out views on a second trajectory (novel/), for view synthesis
    #: no object is placed nearer than this (m) to a camera position of the sequence (nor nearer
    #: than 0.1 m, or this if less, to a held-out view's): the person holding the camera walks
    #: around the furniture, not through it
    clearance: float = 0.3


PRESETS = {
    "tiny": Preset(64, 48, 20, 4, (4.0, 3.5, 2.6), ("table", "ball", "mug", "box", "vase")),
    "default": Preset(
        320,
        180,
        200,
        10,
        (6.0, 5.0, 2.8),
        ("table", "chair", "shelf", "mug", "box", "ball", "vase", "ring", "lamp"),
    ),
    "many": Preset(
        320,
        180,
        300,
        50,
        (10.0, 8.0, 3.0),
        ("table", "chair", "shelf", "mug", "box", "ball", "vase", "ring", "lamp"),
    ),
    "clutter": Preset(
        320,
        180,
        200,
        24,
        (4.5, 4.0, 2.6),
        ("table", "chair", "mug", "box", "ball", "vase", "ring"),
        0.5,
    ),
}


@dataclass
class Scene:
    """Objects in a room ``[0, X] × [0, Y] × [0, Z]`` (z up)."""

    room: tuple[float, float, float]
    objects: list[SceneObject] = field(default_factory=list)

    def room_part(self) -> Part:
        X, Y, Z = self.room
        return Part("box", [X / 2, Y / 2, Z / 2], _pose(X / 2, Y / 2, Z / 2))


def build_scene(preset: Preset, seed: int) -> Scene:
    """Place the preset's objects on the floor (no overlaps) and small ones on tables, none
    nearer than ``preset.clearance`` to a camera position."""
    rng = np.random.default_rng(seed)
    X, Y, _ = preset.room
    cameras = torch.as_tensor(trajectory(preset, seed)[:, :3, 3], dtype=torch.float32)
    held_out = torch.as_tensor(
        trajectory(preset, seed, held_out=True)[:, :3, 3]
        if preset.novel_views
        else np.zeros((0, 3)),
        dtype=torch.float32,
    )
    scene = Scene(preset.room)
    footprints: list[tuple[float, float, float]] = []
    tables: list[SceneObject] = []
    tries = 0
    while len(scene.objects) < preset.objects and tries < 5000:
        tries += 1
        kind = preset.kinds[int(rng.integers(len(preset.kinds)))]
        on_table = kind in ("mug", "ball", "ring", "box") and bool(tables) and rng.random() < 0.5
        if on_table:
            table = tables[int(rng.integers(len(tables)))]
            top = table.parts[0]
            m = top.matrix()
            ux, uy = rng.uniform(-0.6, 0.6, 2) * np.array(top.size[:2])
            pos = m[:3, 3] + m[:3, 0] * ux + m[:3, 1] * uy
            obj = make_object(
                kind,
                len(scene.objects) + 1,
                float(pos[0]),
                float(pos[1]),
                float(rng.uniform(0, 2 * math.pi)),
                rng,
                float(pos[2] + top.size[2]),
            )
            lo, hi = obj.bounds()
            others = [o for o in scene.objects if o is not table]
            if any(
                _boxes_overlap(lo, hi, *o.bounds())
                for o in others
                if o.parts[0].matrix()[2, 3] > 0.3
            ):
                continue
        else:
            x, y = rng.uniform(0.5, X - 0.5), rng.uniform(0.5, Y - 0.5)
            obj = make_object(
                kind,
                len(scene.objects) + 1,
                float(x),
                float(y),
                float(rng.uniform(0, 2 * math.pi)),
                rng,
            )
            lo, hi = obj.bounds()
            radius = float((hi[:2] - lo[:2]).norm() / 2)
            centre = ((lo[:2] + hi[:2]) / 2).tolist()
            if lo[0] < 0.1 or lo[1] < 0.1 or hi[0] > X - 0.1 or hi[1] > Y - 0.1:
                continue
            if any(math.dist(centre, f[:2]) < radius + f[2] + 0.05 for f in footprints):
                continue
        if float(obj.sdf(cameras).min()) < preset.clearance or (
            len(held_out) and float(obj.sdf(held_out).min()) < min(0.1, preset.clearance)
        ):
            continue
        if not on_table:
            footprints.append((*centre, radius))
            if kind == "table":
                tables.append(obj)
        obj.instance = len(scene.objects) + 1
        scene.objects.append(obj)
    return scene


def _boxes_overlap(lo1: Tensor, hi1: Tensor, lo2: Tensor, hi2: Tensor) -> bool:
    return bool(((lo1 < hi2) & (lo2 < hi1)).all())


def trajectory(preset: Preset, seed: int, held_out: bool = False) -> np.ndarray:
    """A smooth orbit around the room centre with height and look-at jitter: ``[F, 4, 4]``.

    ``held_out=True`` gives ``preset.novel_views`` poses of a second orbit through the same room —
    a smaller radius, another height and phase — so none coincides with a mapped frame.
    """
    rng = np.random.default_rng(seed + 1)
    X, Y, _ = preset.room
    centre = np.array([X / 2, Y / 2, 0.6])
    phases = rng.uniform(0, 2 * math.pi, 4)
    count, radius, height, shift = (
        (preset.novel_views, 0.7 * preset.radius, 1.1, math.pi / preset.novel_views)
        if held_out
        else (preset.frames, preset.radius, 1.3, 0.0)
    )
    poses = []
    for i in range(count):
        a = 2 * math.pi * i / count + shift
        eye = np.array(
            [
                X / 2 + radius * X / 2 * math.cos(a),
                Y / 2 + radius * Y / 2 * math.sin(a),
                height + 0.2 * math.sin(2 * a + phases[0]),
            ]
        )
        target = centre + 0.4 * np.array(
            [
                math.sin(3 * a + phases[1]),
                math.cos(2 * a + phases[2]),
                0.3 * math.sin(a + phases[3]),
            ]
        )
        f = target - eye
        f /= np.linalg.norm(f)
        r = np.cross(f, [0.0, 0.0, 1.0])
        r /= np.linalg.norm(r)
        d = np.cross(f, r)
        pose = np.eye(4)
        pose[:3, :3] = np.stack([r, d, f], axis=1)
        pose[:3, 3] = eye
        poses.append(pose)
    return np.stack(poses)


# ----------------------------------------------------------------------------- rendering
def _texture(obj_colour: Tensor, pattern: str, freq: float, p: Tensor) -> Tensor:
    if pattern == "stripes":
        k = 0.6 + 0.4 * (torch.sin(freq * math.pi * p[:, 0] + 2 * p[:, 1]) > 0).to(p.dtype)
    elif pattern == "checkers":
        k = 0.6 + 0.4 * (torch.floor(freq * p).sum(-1) % 2)
    elif pattern == "gradient":
        k = 0.55 + 0.45 * (0.5 + 0.5 * torch.sin(freq * 0.5 * p[:, 2] + p[:, 0]))
    else:
        k = torch.ones_like(p[:, 0])
    return obj_colour.unsqueeze(0) * k.unsqueeze(-1)


def render(scene: Scene, camera: PinholeCamera, pose: np.ndarray) -> dict[str, np.ndarray]:
    """Exact ray-cast RGB, z-depth, instance and semantic images of one view."""
    dirs = camera_rays(camera, dtype=torch.float64).reshape(-1, 3)
    o, d = transform_rays(torch.from_numpy(pose), dirs)
    R = d.shape[0]
    best = torch.full((R,), math.inf, dtype=torch.float64)
    owner = torch.zeros(R, dtype=torch.long)  # 0: room; k: object k
    for obj in scene.objects:
        for part in obj.parts:
            t = part.intersect(o, d)
            closer = t < best
            best = torch.where(closer, t, best)
            owner = torch.where(closer, torch.full_like(owner, obj.instance), owner)
    room = scene.room_part()
    _, t_room, _ = ray_obb_intersect(
        o, d, room.matrix().unsqueeze(0), room.half_extents().unsqueeze(0)
    )
    room_hit = ~torch.isfinite(best) | (t_room[0] < best)
    best = torch.where(room_hit, t_room[0], best)
    owner = torch.where(room_hit, torch.zeros_like(owner), owner)
    p = o + best.unsqueeze(-1) * d

    # normals from the exact SDF (central differences) for shading
    sdfs = [scene_room_sdf(scene)] + [obj.sdf for obj in scene.objects]
    normal = torch.zeros_like(p)
    eps = 1e-4
    for k, fn in enumerate(sdfs):
        sel = owner == k
        if not bool(sel.any()):
            continue
        q = p[sel]
        grad = torch.stack(
            [fn(q + eps * e) - fn(q - eps * e) for e in torch.eye(3, dtype=q.dtype)], -1
        )
        normal[sel] = torch.nn.functional.normalize(grad, dim=-1)
    albedo = torch.zeros_like(p)
    Z = scene.room[2]
    semantic = torch.zeros(R, dtype=torch.long)
    bg = owner == 0
    if bool(bg.any()):
        q = p[bg]
        floor = q[:, 2] < 1e-3
        ceiling = q[:, 2] > Z - 1e-3
        wall_colour = torch.tensor([0.78, 0.74, 0.66], dtype=q.dtype)
        floor_colour = torch.tensor([0.55, 0.4, 0.28], dtype=q.dtype)
        c = _texture(wall_colour, "stripes", 2.0, q)
        c = torch.where(floor.unsqueeze(-1), _texture(floor_colour, "checkers", 2.0, q), c)
        c = torch.where(ceiling.unsqueeze(-1), torch.full_like(c, 0.9), c)
        albedo[bg] = c
        semantic[bg] = torch.where(
            floor, CLASSES["floor"], torch.where(ceiling, CLASSES["ceiling"], CLASSES["wall"])
        )
    for obj in scene.objects:
        sel = owner == obj.instance
        if bool(sel.any()):
            albedo[sel] = _texture(
                torch.tensor(obj.colour, dtype=p.dtype), obj.pattern, obj.frequency, p[sel]
            )
            semantic[sel] = CLASSES[obj.class_name]
    light = torch.nn.functional.normalize(torch.tensor([0.3, 0.5, 1.0], dtype=p.dtype), dim=0)
    view = -torch.nn.functional.normalize(d, dim=-1)
    facing = torch.where((normal * view).sum(-1, keepdim=True) < 0, -normal, normal)
    shade = 0.45 + 0.55 * (facing @ light).clamp_min(0)
    rgb = (albedo * shade.unsqueeze(-1)).clamp(0, 1)
    H, W = camera.height, camera.width
    return {
        "rgb": (rgb * 255).round().to(torch.uint8).reshape(H, W, 3).numpy(),
        "depth": best.to(torch.float32).reshape(H, W).numpy(),
        "instance": owner.to(torch.int32).reshape(H, W).numpy(),
        "semantic": semantic.to(torch.int32).reshape(H, W).numpy(),
    }


def scene_room_sdf(scene: Scene):
    """Signed distance to the room's surfaces (positive inside the room, as seen by the camera)."""
    room = scene.room_part()
    return lambda p: -room.sdf(p)


# ----------------------------------------------------------------------------- ground truth
def object_meshes(scene: Scene, voxel_size: float = 0.01, max_resolution: int = 192) -> list[Mesh]:
    """Ground-truth meshes: marching cubes of each object's exact SDF inside its padded box."""
    if not scene.objects:
        return []
    los, his = zip(*(obj.bounds() for obj in scene.objects))
    lo, hi = torch.stack(los) - 2 * voxel_size, torch.stack(his) + 2 * voxel_size
    pose = torch.eye(4, dtype=torch.float64).repeat(len(scene.objects), 1, 1)
    pose[:, :3, 3] = (lo + hi) / 2
    objects = scene.objects

    def negative_sdf(x: Tensor) -> Tensor:
        return torch.stack([-objects[k].sdf(x[k]) for k in range(len(objects))])

    return mesh_fields(
        negative_sdf,
        pose,
        (hi - lo) / 2,
        voxel_size=voxel_size,
        max_resolution=max_resolution,
        level=0.0,
        colour=False,
        dtype=torch.float64,
    )


def room_mesh(scene: Scene) -> Mesh:
    """The room's floor, walls and ceiling as 12 triangles (exact)."""
    X, Y, Z = scene.room
    v = np.array([[x, y, z] for x in (0, X) for y in (0, Y) for z in (0, Z)], dtype=np.float32)
    quads = [(0, 2, 6, 4), (1, 5, 7, 3), (0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6)]
    faces = [[a, b, c] for a, b, c, _ in quads] + [[a, c, dd] for a, _, c, dd in quads]
    return Mesh(v, np.array(faces, dtype=np.int64))


def scene_json(scene: Scene) -> dict:
    """Objects with instance id, class, oriented box and parts (the evaluation's input)."""
    out = {
        "room": list(scene.room),
        "classes": CLASSES,
        "background_classes": list(BACKGROUND_CLASSES),
        "objects": [],
    }
    for obj in scene.objects:
        frame = torch.tensor(obj.pose, dtype=torch.float64)
        lo, hi = obj.bounds(frame)  # tight box in the object's own (yawed) frame
        centre = frame[:3, :3] @ ((lo + hi) / 2) + frame[:3, 3]
        out["objects"].append(
            {
                "instance": obj.instance,
                "class": obj.class_name,
                "class_id": CLASSES[obj.class_name],
                "box_centre": centre.tolist(),
                "box_half_extents": ((hi - lo) / 2).tolist(),
                "box_rotation": frame[:3, :3].tolist(),
                "pose": obj.pose,
                "mesh": f"meshes/object_{obj.instance}.ply",
                "parts": [asdict(p) for p in obj.parts],
            }
        )
    return out


def generate(
    preset: str | Preset = "tiny",
    seed: int = 0,
    out: str | Path | None = None,
    *,
    realism: Realism | None = None,
    cache: bool = True,
) -> Path:
    """Generate (or reuse) a synthetic sequence in vMAP's Replica format; returns its folder.

    The folder holds ``rgb/``, ``depth/``, ``semantic_instance/``, ``semantic_class/``,
    ``traj_w_c.txt``, ``camera.json``, ``scene.json``, ``meshes/`` (one PLY per object plus
    ``background.ply``) and ``novel/`` (exact held-out views on a second trajectory, itself a
    folder in the same format); with realism knobs on, also ``gt_instance/`` (exact ids) and
    ``traj_gt.txt`` (exact poses). With ``cache=True`` an existing complete folder made with the
    same preset, seed and knobs is returned as it is.
    """
    from .replica import write_replica_frame, write_replica_meta

    name = preset if isinstance(preset, str) else "custom"
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
        preset = PRESETS[preset]
    root = (
        Path(out)
        if out is not None
        else Path.home()
        / ".cache"
        / "batchfield"
        / "synthetic"
        / f"{name}-seed{seed}{(realism or Realism()).tag()}"
    )
    realism = realism or Realism()
    done = root / "COMPLETE"
    if cache and done.exists():
        try:
            meta = json.loads((root / "scene.json").read_text())
        except (OSError, ValueError):
            meta = {}
        wanted = {"preset": asdict(preset), "realism": asdict(realism), "seed": seed}
        if all(meta.get(k) == v for k, v in json.loads(json.dumps(wanted)).items()):
            return root
    t0 = time.perf_counter()
    scene = build_scene(preset, seed)
    camera = REPLICA_CAMERA.scaled(preset.width / REPLICA_CAMERA.width)
    camera = PinholeCamera(camera.fx, camera.fy, camera.cx, camera.cy, preset.width, preset.height)
    poses = trajectory(preset, seed)
    root.mkdir(parents=True, exist_ok=True)
    done.unlink(missing_ok=True)
    rng = np.random.default_rng(seed + 2)
    for i, pose in enumerate(poses):
        images = render(scene, camera, pose)
        if realism.active:
            images = apply_realism(
                images, realism, rng, len(scene.objects), list(CLASSES.values())[3:]
            )
        write_replica_frame(root, i, images)
    written = poses
    if realism.pose_noise:
        written = np.stack([perturb_pose(p, realism.pose_noise, rng) for p in poses])
    write_replica_meta(root, written, camera)
    if realism.active:
        np.savetxt(root / "traj_gt.txt", poses.reshape(len(poses), 16), fmt="%.10f")
    if preset.novel_views:  # exact held-out views (no realism): a Replica-format folder of its own
        novel = trajectory(preset, seed, held_out=True)
        for i, pose in enumerate(novel):
            write_replica_frame(root / "novel", i, render(scene, camera, pose))
        write_replica_meta(root / "novel", novel, camera)
    (root / "meshes").mkdir(exist_ok=True)
    for obj, mesh in zip(scene.objects, object_meshes(scene)):
        mesh.write_ply(root / "meshes" / f"object_{obj.instance}.ply")
    room_mesh(scene).write_ply(root / "meshes" / "background.ply")
    meta = scene_json(scene) | {
        "preset": asdict(preset),
        "realism": asdict(realism),
        "seed": seed,
        "seconds": time.perf_counter() - t0,
    }
    (root / "scene.json").write_text(json.dumps(meta, indent=1))
    done.write_text("ok\n")
    return root


def load_scene(root: str | Path) -> Scene:
    """Rebuild the :class:`Scene` (exact geometry) from a generated folder's ``scene.json``."""
    meta = json.loads((Path(root) / "scene.json").read_text())
    scene = Scene(tuple(meta["room"]))
    for o in meta["objects"]:
        parts = [Part(p["kind"], p["size"], p["pose"]) for p in o["parts"]]
        scene.objects.append(
            SceneObject(o["instance"], o["class"], parts, [0.5, 0.5, 0.5], pose=o["pose"])
        )
    return scene
