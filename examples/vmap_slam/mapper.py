"""The vMAP mapping loop: per-object bounds and keyframes, depth-guided sampling in each object's
2-D box, and one vectorised training step for all objects (plus the background's own bank).

Everything numerical comes from batchfield's public API: the banks, the icosahedral encoding, the
samplers, occupancy rendering, vMAP's losses and the mesher. This module only adds what is
vMAP-specific: which pixels an object trains on, and when.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

import batchfield as bf
from batchfield.encoding import IcosahedralEncoding
from batchfield.losses import OTHER, THIS, UNKNOWN, vmap_loss
from batchfield.nn import OccupancyColourMLP, StackedModule
from batchfield.render import render_rays, termination_weights_from_logits
from batchfield.sampling import depth_guided_samples

from .association import Track, associate, detections
from .config import VMapConfig
from .data.frames import Frame


class ObjectField(StackedModule):
    """vMAP's per-object model: icosahedral encoding → occupancy/colour MLP (stackable)."""

    def __init__(self, hidden: int = 32, num_layers: int = 4) -> None:
        super().__init__()
        self.encoding = IcosahedralEncoding()
        self.decoder = OccupancyColourMLP(
            self.encoding.trunk_features, self.encoding.colour_features, hidden, num_layers
        )

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        trunk, colour = self.encoding(x)
        return self.decoder(trunk, colour)


@dataclass
class MapObject:
    """What the map knows of one object: its bank slot, points, box and keyframes."""

    instance: int
    slot: int
    keys: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    lo: np.ndarray = field(default_factory=lambda: np.zeros(3))
    hi: np.ndarray = field(default_factory=lambda: np.zeros(3))
    keyframes: list[int] = field(default_factory=list)
    last_seen: int = -1
    class_id: int = 0

    def add_points(self, pts: np.ndarray, voxel: float, min_extent: float) -> None:
        """Merge points into the voxel-downsampled cloud (one point per voxel) and refit the box."""
        keys = np.concatenate([self.keys, np.floor(pts / voxel).astype(np.int64)])
        cloud = np.concatenate([self.points, pts])
        keys, first = np.unique(keys, axis=0, return_index=True)
        self.keys, self.points = keys, cloud[first]
        lo, hi = self.points.min(0), self.points.max(0)
        centre, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, min_extent / 2)
        self.lo, self.hi = centre - half, centre + half


class Mapper:
    """Incremental object-level mapping of a stream of frames with ground-truth or tracked ids.

    Args:
        config: the settings (paper defaults).
        device: where the banks live.
    """

    def __init__(
        self, config: VMapConfig | None = None, device: str | torch.device = "cpu"
    ) -> None:
        self.cfg = config or VMapConfig()
        self.device = torch.device(device)
        cfg = self.cfg
        self.objects_bank = bf.ModelBank(
            lambda: ObjectField(cfg.object_hidden, cfg.num_layers),
            capacity=8,
            lr=cfg.lr,
            weight_decay=cfg.weight_decay,
            device=self.device,
            seed=cfg.seed,
        )
        if cfg.mode not in ("vmap", "imap"):
            raise ValueError(f"mode must be 'vmap' or 'imap', got {cfg.mode!r}")
        scene_hidden = cfg.imap_hidden if cfg.mode == "imap" else cfg.background_hidden
        self.background_bank = bf.ModelBank(
            lambda: ObjectField(scene_hidden, cfg.num_layers),
            capacity=1,
            lr=cfg.lr,
            weight_decay=cfg.weight_decay,
            device=self.device,
            seed=cfg.seed + 1,
        )
        self.background_bank.add()
        self.background = MapObject(0, 0)
        self.objects: dict[int, MapObject] = {}
        #: the shared keyframe store: each frame stored once, kept while a keyframe list or the
        #: live slot refers to it (memory O(frames), independent of the number of objects)
        self.frames: dict[int, Frame] = {}
        self.frames_seen = 0
        self._boxes: dict[
            int, dict[int, tuple[int, int, int, int]]
        ] = {}  # derived: 2-D boxes per stored frame
        self.live: int = -1
        self.rng = torch.Generator().manual_seed(cfg.seed)
        self.timings: dict[str, float] = {"data": 0.0, "train": 0.0}
        self._next_id = 1
        #: one row per frame: objects, data (association, bounds, keyframes), training and total seconds
        self.frame_log: list[dict[str, float]] = []
        self.steps = 0

    # ------------------------------------------------------------------ per frame
    def add_frame(self, frame: Frame) -> None:
        """Integrate a frame: update objects, bounds and keyframes, then train ``iters_per_frame`` steps."""
        t0 = start = time.perf_counter()
        data_before = self.timings["data"]
        cfg = self.cfg
        pts_cam, valid = _back_project(frame)
        world = pts_cam @ frame.pose[:3, :3].T + frame.pose[:3, 3]
        if cfg.mode == "imap":  # one model for everything: every pixel is the scene's
            frame = dataclasses.replace(frame, instance=np.zeros_like(frame.instance))
        elif cfg.association == "predicted":
            frame = self._associate(frame, world, valid)
        elif cfg.association != "gt":
            raise ValueError(f"association must be 'gt' or 'predicted', got {cfg.association!r}")
        k = self.frames_seen
        self.frames_seen += 1
        self.frames[k] = frame
        self.live = k
        ids = [int(i) for i in np.unique(frame.instance) if i > 0]
        for i in ids:
            mask = (frame.instance == i) & valid
            if mask.sum() < 4:
                continue
            obj = self.objects.get(i)
            if obj is None:  # a new object: a fresh slot, no effect on the others
                (slot,) = self.objects_bank.add()
                classes, counts = np.unique(frame.semantic[mask], return_counts=True)
                obj = self.objects[i] = MapObject(i, slot, class_id=int(classes[counts.argmax()]))
            obj.add_points(world[mask], cfg.voxel_size, cfg.min_extent)
            obj.last_seen = k
            if not obj.keyframes or k - obj.keyframes[-1] >= cfg.object_keyframe_every:
                obj.keyframes.append(k)
                _prune(obj.keyframes, cfg.keyframe_buffer, self.rng)
        if (
            cfg.freeze_after is not None
        ):  # stop training objects not seen for long; resume when seen
            for obj in self.objects.values():
                stale = k - obj.last_seen > cfg.freeze_after
                if stale != self.objects_bank.is_frozen(obj.slot):
                    (self.objects_bank.freeze if stale else self.objects_bank.unfreeze)([obj.slot])
        bg = self.background
        bg_mask = (frame.instance == 0) & valid
        if bg_mask.any():
            bg.add_points(
                world[bg_mask][:: max(1, int(bg_mask.sum()) // 20000)],
                cfg.voxel_size * 5,
                cfg.min_extent,
            )
        if not bg.keyframes or k - bg.keyframes[-1] >= cfg.background_keyframe_every:
            bg.keyframes.append(k)
            _prune(bg.keyframes, cfg.keyframe_buffer, self.rng)
        referenced = {k, *bg.keyframes}.union(*(o.keyframes for o in self.objects.values()))
        for old in [j for j in self.frames if j not in referenced]:
            del self.frames[old]
            self._boxes.pop(old, None)
        self.timings["data"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(cfg.iters_per_frame):
            self.train_step()
        train = time.perf_counter() - t0
        self.timings["train"] += train
        self.frame_log.append(
            {
                "frame": frame.index,
                "objects": len(self.objects),
                "data_s": self.timings["data"] - data_before,
                "train_s": train,
                "total_s": time.perf_counter() - start,
            }
        )

    def _associate(self, frame: Frame, world: np.ndarray, valid: np.ndarray) -> Frame:
        """Rewrite the frame's per-frame instance ids as map object ids (new ids for new objects);
        instances too small to associate become unknown."""
        dets = detections(frame.instance, frame.semantic, world, valid)
        tracks = [Track(o.instance, o.class_id, o.lo, o.hi) for o in self.objects.values()]
        matches = associate(dets, tracks, threshold=self.cfg.association_threshold)
        remapped = np.where(frame.instance > 0, -1, frame.instance).astype(np.int32)
        for frame_id, object_id in matches.items():
            if object_id is None:
                object_id = self._next_id
                self._next_id += 1
            remapped[frame.instance == frame_id] = object_id
        return dataclasses.replace(frame, instance=remapped)

    # ------------------------------------------------------------------ training
    def _norm(self, objs: list[MapObject]) -> tuple[Tensor, Tensor]:
        centre = torch.tensor(np.stack([(o.lo + o.hi) / 2 for o in objs]), dtype=torch.float32)
        half = torch.tensor(np.stack([(o.hi - o.lo) / 2 for o in objs]), dtype=torch.float32)
        return centre, half.amax(-1, keepdim=True) * self.cfg.box_margin

    def _batch(
        self, objs: list[MapObject], n_rays: int, n_strat: int, whole_image: bool
    ) -> tuple[list[MapObject], dict[str, Tensor]] | None:
        """Rays for each object from its keyframes and the live frame. Objects without a usable
        2-D box in those frames sit this step out; ``None`` when no object has pixels."""
        cfg = self.cfg
        kept, per_obj = [], []
        for obj in objs:
            frames = [*obj.keyframes[-(cfg.window - 1) :], self.live]
            rays = _sample_pixels(
                self.frames, frames, obj.instance, n_rays, cfg, self.rng, whole_image, self._boxes
            )
            if rays is not None:
                kept.append(obj)
                per_obj.append(rays)
        if not per_obj:
            return None
        batch = {k: torch.stack([r[k] for r in per_obj]) for k in per_obj[0]}
        depth = batch["depth"]
        far = (
            torch.where(depth > cfg.min_depth, depth, torch.zeros_like(depth)).amax().clamp_min(1.0)
        )
        t = depth_guided_samples(
            depth,
            n_strat,
            cfg.surface_samples,
            far=min(float(far) * 1.1, cfg.max_depth),
            min_depth=cfg.min_depth,
            surface_std=cfg.surface_eps / 3,
            surface_clip=cfg.surface_eps,
            other_eps=cfg.other_eps,
            other=batch["state"] == OTHER,
            generator=self.rng,
        )
        batch["t"] = t
        batch["points"] = batch["origins"].unsqueeze(2) + t.unsqueeze(-1) * batch["dirs"].unsqueeze(
            2
        )
        return kept, batch

    def _loss(
        self,
        bank: bf.ModelBank,
        ids: list[int],
        batch: dict[str, Tensor],
        centre: Tensor,
        scale: Tensor,
    ) -> Tensor:
        x = (batch["points"] - centre.view(-1, 1, 1, 3)) / scale.view(-1, 1, 1, 1)
        logit, rgb = bank(x.to(self.device), ids=ids)
        weights = termination_weights_from_logits(logit.squeeze(-1), self.cfg.occupancy_scale)
        out = render_rays(weights, batch["t"].to(self.device), rgb)
        return vmap_loss(
            out.depth,
            out.colour,
            out.opacity,
            batch["depth"].to(self.device),
            batch["rgb"].to(self.device),
            batch["state"].to(self.device),
            depth_variance=out.depth_variance,
            min_depth=self.cfg.min_depth,
            colour_weight=self.cfg.colour_weight,
            occupancy_weight=self.cfg.occupancy_weight,
        ).total

    def train_step(self) -> None:
        """One vectorised step: all objects in one batched call, the background in its own bank."""
        cfg = self.cfg
        objs = [
            o
            for o in self.objects.values()
            if o.keyframes and not self.objects_bank.is_frozen(o.slot)
        ]
        for bank, group, rays, strat, whole in (
            (self.objects_bank, objs, cfg.object_rays, cfg.object_stratified, False),
            (
                self.background_bank,
                [self.background] if len(self.background.points) else [],
                cfg.background_rays,
                cfg.background_stratified,
                True,
            ),
        ):
            sampled = self._batch(group, rays, strat, whole) if group else None
            if sampled is None:
                continue
            kept, batch = sampled
            centre, scale = self._norm(kept)
            self._loss(bank, [o.slot for o in kept], batch, centre, scale).backward()
            bank.step()
            bank.zero_grad()
        self.steps += 1

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        """Everything needed to continue the run bit for bit (tensors and plain values only)."""

        def obj_state(o: MapObject) -> dict:
            return {
                "instance": o.instance,
                "slot": o.slot,
                "class_id": o.class_id,
                "last_seen": o.last_seen,
                "keys": torch.from_numpy(o.keys.copy()),
                "points": torch.from_numpy(o.points.copy()),
                "lo": torch.from_numpy(o.lo.copy()),
                "hi": torch.from_numpy(o.hi.copy()),
                "keyframes": list(o.keyframes),
            }

        def frame_state(f: Frame) -> dict:
            return {
                "rgb": torch.from_numpy(f.rgb.copy()),
                "depth": torch.from_numpy(f.depth.copy()),
                "instance": torch.from_numpy(f.instance.copy()),
                "semantic": torch.from_numpy(f.semantic.copy()),
                "pose": torch.from_numpy(f.pose.copy()),
                "index": f.index,
                "timestamp": f.timestamp,
                "camera": dataclasses.asdict(f.camera),
            }

        return {
            "config": dataclasses.asdict(self.cfg),
            "objects_bank": self.objects_bank.state_dict(),
            "background_bank": self.background_bank.state_dict(),
            "objects": [obj_state(o) for o in self.objects.values()],
            "background": obj_state(self.background),
            "frames": {str(k): frame_state(f) for k, f in self.frames.items()},
            "frames_seen": self.frames_seen,
            "live": self.live,
            "rng": self.rng.get_state(),
            "next_id": self._next_id,
            "steps": self.steps,
            "frame_log": [dict(r) for r in self.frame_log],
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict` into a mapper built with the same config."""
        if state["config"] != dataclasses.asdict(self.cfg):
            raise ValueError("the checkpoint was written with a different configuration")

        def obj(d: dict) -> MapObject:
            return MapObject(
                d["instance"],
                d["slot"],
                d["keys"].numpy(),
                d["points"].numpy(),
                d["lo"].numpy(),
                d["hi"].numpy(),
                list(d["keyframes"]),
                d["last_seen"],
                d["class_id"],
            )

        from batchfield.rays import PinholeCamera

        self.objects_bank.load_state_dict(state["objects_bank"])
        self.background_bank.load_state_dict(state["background_bank"])
        self.objects = {d["instance"]: obj(d) for d in state["objects"]}
        self.background = obj(state["background"])
        self.frames = {
            int(k): Frame(
                f["rgb"].numpy(),
                f["depth"].numpy(),
                f["instance"].numpy(),
                f["semantic"].numpy(),
                f["pose"].numpy(),
                PinholeCamera(**f["camera"]),
                f["index"],
                f["timestamp"],
            )
            for k, f in state["frames"].items()
        }
        self.frames_seen, self.live, self._next_id, self.steps = (
            state["frames_seen"],
            state["live"],
            state["next_id"],
            state["steps"],
        )
        self.rng.set_state(state["rng"])
        self._boxes = {}
        self.frame_log = [dict(r) for r in state.get("frame_log", [])]

    # ------------------------------------------------------------------ outputs
    def field_fn(self, objs: list[MapObject], bank: bf.ModelBank, ids: list[int]):
        centre, scale = self._norm(objs)

        def fn(points: Tensor) -> tuple[Tensor, Tensor]:
            x = (points - centre.view(-1, 1, 3)) / scale.view(-1, 1, 1)
            logit, rgb = bank(x.to(self.device), ids=ids)
            return torch.sigmoid(self.cfg.occupancy_scale * logit.squeeze(-1)).cpu(), rgb.cpu()

        return fn

    @torch.no_grad()
    def render_view(
        self, pose: np.ndarray, camera, spacing: float = 0.02, chunk: int = 1024
    ) -> dict[str, np.ndarray]:
        """Render the map from a camera pose: every object only inside its own box, composited
        nearest-first with the background (the paper's scene rendering).

        Returns ``rgb uint8 [H, W, 3]``, ``depth float32 [H, W]`` and ``instance int32 [H, W]``
        (the front object's id, 0 for the background). Samples are ``spacing`` apart along each
        ray inside each box (at most 512 per box), since a novel view has no depth to guide them.
        """
        objs = list(self.objects.values())
        groups = []
        if objs:
            groups.append((objs, self.objects_bank, [o.slot for o in objs]))
        if len(self.background.points):
            groups.append(([self.background], self.background_bank, [0]))
        dirs = bf.rays.camera_rays(camera).reshape(-1, 3)
        origins, dirs = bf.rays.transform_rays(torch.from_numpy(pose).float(), dirs)
        out_d, out_c, out_i = [], [], []
        for start in range(0, len(dirs), chunk):
            o, d = origins[start : start + chunk], dirs[start : start + chunk]
            depth, opacity, colour, hits, labels = [], [], [], [], []
            for group, bank, ids in groups:
                centre, scale = self._norm(group)
                pose_k = torch.eye(4).repeat(len(group), 1, 1)
                pose_k[:, :3, 3] = centre
                # boxes hug the observed surfaces; pad them so the occupied side of every surface
                # is sampled too (the background's walls and floor lie on its box's faces)
                half = torch.tensor(
                    np.stack([(g.hi - g.lo) / 2 for g in group]), dtype=torch.float32
                )
                half = half + self.cfg.surface_eps
                near, far, hit = bf.rays.ray_obb_intersect(o, d, pose_k, half)
                n = int(min(512, max(16, math.ceil(float((far - near).amax()) / spacing))))
                t = bf.sampling.stratified_samples(near, far, n, jitter=False)
                pts = o.unsqueeze(0).unsqueeze(2) + t.unsqueeze(-1) * d.unsqueeze(0).unsqueeze(2)
                x = (pts - centre.view(-1, 1, 1, 3)) / scale.view(-1, 1, 1, 1)
                logit, rgb = bank(x.to(self.device), ids=ids)
                w = termination_weights_from_logits(
                    logit.squeeze(-1).cpu(), self.cfg.occupancy_scale
                )
                r = render_rays(w * hit.unsqueeze(-1), t, rgb.cpu())
                depth.append(r.depth)
                opacity.append(r.opacity)
                colour.append(r.colour)
                hits.append(hit)
                labels += [g.instance for g in group]
            scene = bf.render.composite_fields(
                torch.cat(depth),
                torch.cat(opacity),
                torch.cat(colour),
                hit=torch.cat(hits),
                mode="hard",
            )
            lut = torch.tensor([*labels, 0])
            out_d.append(scene.depth)
            out_c.append(scene.colour)
            out_i.append(lut[scene.front])  # front −1 (nothing) → index −1 → the appended 0
        H, W = camera.height, camera.width
        return {
            "rgb": (torch.cat(out_c).clamp(0, 1) * 255)
            .round()
            .to(torch.uint8)
            .reshape(H, W, 3)
            .numpy(),
            "depth": torch.cat(out_d).reshape(H, W).numpy().astype(np.float32),
            "instance": torch.cat(out_i).reshape(H, W).numpy().astype(np.int32),
        }

    def scene_mesh(self) -> bf.mesh.Mesh:
        """The background (in iMAP mode: the whole scene) model's mesh inside its box."""
        bg = self.background
        pose = torch.eye(4).unsqueeze(0)
        pose[0, :3, 3] = torch.tensor((bg.lo + bg.hi) / 2, dtype=torch.float32)
        half = torch.tensor((bg.hi - bg.lo) / 2, dtype=torch.float32).unsqueeze(0)
        fn = self.field_fn([bg], self.background_bank, [0])
        (mesh,) = bf.mesh.mesh_fields(
            fn, pose, half, voxel_size=self.cfg.mesh_voxel * 2, max_resolution=160
        )
        return mesh

    def meshes(self) -> dict[int, bf.mesh.Mesh]:
        """One mesh per object (instance id → mesh), extracted inside each object's box."""
        objs = list(self.objects.values())
        if not objs:
            return {}
        pose = torch.eye(4).repeat(len(objs), 1, 1)
        pose[:, :3, 3] = torch.tensor(
            np.stack([(o.lo + o.hi) / 2 for o in objs]), dtype=torch.float32
        )
        half = torch.tensor(np.stack([(o.hi - o.lo) / 2 for o in objs]), dtype=torch.float32) * 1.05
        fn = self.field_fn(objs, self.objects_bank, [o.slot for o in objs])
        meshes = bf.mesh.mesh_fields(
            fn, pose, half, voxel_size=self.cfg.mesh_voxel, max_resolution=128
        )
        return {o.instance: m for o, m in zip(objs, meshes)}


def _back_project(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    cam = frame.camera
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    z = frame.depth.astype(np.float64)
    pts = np.stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z], -1)
    return pts, frame.depth > 0


def _prune(keyframes: list[int], size: int, rng: torch.Generator) -> None:
    """Keep at most ``size`` keyframes: drop random ones, never the latest two."""
    while len(keyframes) > size:
        k = int(torch.randint(0, len(keyframes) - 2, (1,), generator=rng))
        del keyframes[k]


def frame_boxes(instance: np.ndarray, cfg: VMapConfig) -> dict[int, tuple[int, int, int, int]]:
    """Every instance's 2-D box ``(y0, y1, x0, x1)`` enlarged by ``bbox_scale``, in one pass over
    the image; boxes at most ``min_box_pixels`` wide are left out."""
    H, W = instance.shape
    ys, xs = np.nonzero(instance > 0)
    ids = instance[ys, xs]
    out = {}
    for i in np.unique(ids):
        sel = ids == i
        y0, y1, x0, x1 = ys[sel].min(), ys[sel].max() + 1, xs[sel].min(), xs[sel].max() + 1
        if max(y1 - y0, x1 - x0) <= cfg.min_box_pixels:
            continue
        dy, dx = int((y1 - y0) * cfg.bbox_scale / 2), int((x1 - x0) * cfg.bbox_scale / 2)
        out[int(i)] = (max(0, y0 - dy), min(H, y1 + dy), max(0, x0 - dx), min(W, x1 + dx))
    return out


def _sample_pixels(
    frames: dict[int, Frame],
    which: list[int],
    instance: int,
    n: int,
    cfg: VMapConfig,
    rng: torch.Generator,
    whole_image: bool,
    boxes: dict[int, dict[int, tuple[int, int, int, int]]],
):
    """``n`` pixels spread over the given frames, inside the object's enlarged 2-D box (or the whole
    image), with their rays, measurements and pixel states. ``boxes`` caches each frame's boxes."""
    per_frame = []
    for k in dict.fromkeys(which):
        f = frames[k]
        H, W = f.instance.shape
        if whole_image:
            box = (0, H, 0, W)
        else:
            if k not in boxes:
                boxes[k] = frame_boxes(f.instance, cfg)
            box = boxes[k].get(instance)
            if box is None:
                continue
        per_frame.append((f, box))
    if not per_frame:
        return None
    counts = [
        n // len(per_frame) + (1 if j < n % len(per_frame) else 0) for j in range(len(per_frame))
    ]
    out: dict[str, list[Tensor]] = {k: [] for k in ("origins", "dirs", "depth", "rgb", "state")}
    for (f, (y0, y1, x0, x1)), m in zip(per_frame, counts):
        if m == 0:
            continue
        v = torch.randint(y0, y1, (m,), generator=rng)
        u = torch.randint(x0, x1, (m,), generator=rng)
        cam, pose = f.camera, torch.from_numpy(f.pose.copy()).float()
        d_cam = torch.stack(
            [(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, torch.ones(m)], -1
        ).float()
        out["dirs"].append(d_cam @ pose[:3, :3].T)
        out["origins"].append(pose[:3, 3].expand(m, 3))
        out["depth"].append(torch.from_numpy(f.depth[v.numpy(), u.numpy()]))
        out["rgb"].append(torch.from_numpy(f.rgb[v.numpy(), u.numpy()]).float() / 255)
        inst = torch.from_numpy(f.instance[v.numpy(), u.numpy()]).long()
        if whole_image:  # background: its pixels are "this", objects' pixels are "other"
            state = torch.where(inst == 0, THIS, torch.where(inst < 0, UNKNOWN, OTHER))
        else:
            state = torch.where(inst == instance, THIS, torch.where(inst < 0, UNKNOWN, OTHER))
        out["state"].append(state)
    return {k: torch.cat(v) for k, v in out.items()}


__all__ = ["MapObject", "Mapper", "ObjectField"]
