"""The vMAP mapping loop: per-object bounds and keyframes, depth-guided sampling in each object's
2-D box, and one vectorised training step for all objects (plus the background's own bank).

Everything numerical comes from batchfield's public API: the banks, the icosahedral encoding, the
samplers, occupancy rendering, vMAP's losses and the mesher. This module only adds what is
vMAP-specific: which pixels an object trains on, and when.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

import batchfield as bf
from batchfield.fused import OccupancyColourField
from batchfield.losses import OTHER, UNKNOWN, masked_mean, vmap_loss
from batchfield.render import render_rays, termination_weights_from_logits
from batchfield.sampling import depth_guided_samples

from .association import Track, associate, detections
from .bounds import Box3D, ObjectBounds, box_tensors
from .config import VMapConfig
from .data.frames import Frame
from .keyframes import KeyframeStore, RayBatch

log = logging.getLogger(__name__)

BACKGROUND_ID = 0  #: the background's owner id in the keyframe store


@dataclass
class MapObject:
    """What the map knows of one object: its id, bank slot, class, bounds and when it was seen."""

    instance: int
    slot: int
    bounds: ObjectBounds
    class_id: int = 0
    last_seen: int = -1
    #: the field's coordinate frame, x_field = (x − centre) / scale (see ``VMapConfig.normalisation``)
    centre: np.ndarray | None = None
    scale: float | None = None

    @property
    def box(self) -> Box3D:
        if self.bounds.box is None:
            raise RuntimeError(f"object {self.instance} has no points yet")
        return self.bounds.box


@dataclass
class Recompose:
    """Rigid edits of a map for rendering / meshing: ``{object id: [4, 4] world transform}``
    moves an object, ``remove`` hides objects. Transforms apply to the object's geometry."""

    move: dict[int, np.ndarray] = field(default_factory=dict)
    remove: set[int] = field(default_factory=set)


@dataclass(frozen=True)
class RaySampling:
    """How a group's rays are drawn each step (see :class:`~vmap_slam.config.VMapConfig`)."""

    rays: int  #: rays per member
    stratified: int  #: camera→surface samples per ray (the other samples lie near the surface)
    whole_image: bool  #: draw from the whole image (background) instead of the member's 2-D box


@dataclass
class FieldGroup:
    """One bank and the map entries whose fields it holds (the objects, or the background), as a
    training step or a query (meshing, rendering) sees them.

    Attributes:
        bank: the bank holding the members' fields.
        members: the map entries, in the order of the batched call.
        sampling: how training rays are drawn (``None`` for a query group).
        boxes: where each member's field is queried (after edits; default: the members' boxes).
        field_from_world: ``[4, 4]`` per member, mapping query points into the frame the field
            was trained in (``None``: the identity, no edit).
    """

    bank: bf.ModelBank
    members: list[MapObject]
    sampling: RaySampling | None = None
    boxes: list[Box3D] | None = None
    field_from_world: list[np.ndarray] | None = None

    def __post_init__(self) -> None:
        if self.boxes is None:
            self.boxes = [o.box for o in self.members]

    @property
    def ids(self) -> list[int]:
        """The members' bank slots."""
        return [o.slot for o in self.members]

    @property
    def owners(self) -> list[int]:
        """The members' instance ids (the keyframe store's owners)."""
        return [o.instance for o in self.members]

    def subset(self, rows: list[int]) -> FieldGroup:
        """The group of the members at ``rows``."""
        pick = lambda xs: None if xs is None else [xs[r] for r in rows]  # noqa: E731
        return FieldGroup(
            self.bank,
            pick(self.members),
            self.sampling,
            pick(self.boxes),
            pick(self.field_from_world),
        )


class PhaseTimer:
    """Seconds per phase of one frame, accumulated; on CUDA each boundary synchronises the device
    (so the time of asynchronous kernels lands in the phase that launched them)."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.start = time.perf_counter()
        self.seconds: dict[str, float] = {}

    def tick(self, phase: str, t0: float) -> float:
        """Add the time since ``t0`` to ``phase``; returns now (the next phase's ``t0``)."""
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        now = time.perf_counter()
        self.seconds[phase] = self.seconds.get(phase, 0.0) + now - t0
        return now

    def get(self, phase: str) -> float:
        return self.seconds.get(phase, 0.0)


#: the columns of :attr:`Mapper.frame_log` and of a run's ``timings.csv``
FRAME_LOG_COLUMNS = (
    "frame",
    "objects",
    "data_s",
    "association_s",
    "bounds_s",
    "sampling_s",
    "training_s",
    "forward_s",
    "backward_s",
    "optimiser_s",
    "total_s",
    "loss",
    "skipped",
)


class Mapper:
    """Incremental object-level mapping of a stream of frames with ground-truth or tracked ids.

    Args:
        config: the settings (paper defaults).
        device: where the banks, the keyframe images and all sampling live.

    Each :meth:`add_frame` appends one row to :attr:`frame_log` (:data:`FRAME_LOG_COLUMNS`):
    objects, seconds per phase (association, bounds + keyframes, sampling, training — split into
    forward, backward and optimiser), the last step's loss, and how many object (or background)
    steps were skipped because that field's gradient was not finite (its weights are kept as they
    were; :meth:`skipped_objects` says which). On CUDA each phase boundary synchronises the device.
    """

    def __init__(
        self, config: VMapConfig | None = None, device: str | torch.device = "cpu"
    ) -> None:
        self.cfg = cfg = config or VMapConfig()
        self.device = torch.device(device)
        self.objects_bank = bf.ModelBank(
            lambda: OccupancyColourField(cfg.object_hidden, cfg.num_layers),
            capacity=8,
            lr=cfg.lr,
            weight_decay=cfg.weight_decay,
            device=self.device,
            seed=cfg.seed,
        )
        scene_hidden = cfg.imap_hidden if cfg.mode == "imap" else cfg.background_hidden
        with torch.random.fork_rng(devices=[]):  # (their random weights are never used)
            #: one module of each bank's architecture (background: True), for rescale_inputs_
            self._fields = {
                False: OccupancyColourField(cfg.object_hidden, cfg.num_layers),
                True: OccupancyColourField(scene_hidden, cfg.num_layers),
            }
        self.background_bank = bf.ModelBank(
            lambda: OccupancyColourField(scene_hidden, cfg.num_layers),
            capacity=1,
            lr=cfg.lr,
            weight_decay=cfg.weight_decay,
            device=self.device,
            seed=cfg.seed + 1,
        )
        self.background_bank.add()
        self.background = MapObject(BACKGROUND_ID, 0, self._bounds(background=True))
        self.objects: dict[int, MapObject] = {}
        self.object_sampling = RaySampling(cfg.object_rays, cfg.object_stratified, False)
        self.background_sampling = RaySampling(cfg.background_rays, cfg.background_stratified, True)
        #: CPU stream for keyframe pruning; device stream for pixels and samples
        self.rng = torch.Generator().manual_seed(cfg.seed)
        self.gen = torch.Generator(device=self.device).manual_seed(cfg.seed + 2)
        self.store = KeyframeStore(
            cfg.keyframe_buffer,
            self.device,
            cfg.bbox_scale,
            cfg.min_box_pixels,
            rng=self.rng,
            guard=cfg.unknown_free_guard if cfg.unknown_free_margin is not None else 0,
        )
        self._next_id = 1
        #: one row per frame: objects, seconds per phase, last step's loss
        self.frame_log: list[dict[str, float]] = []
        self.steps = 0
        self.refined = False  #: whether :meth:`refine` ran (so a resumed run does not repeat it)

    def _bounds(self, background: bool = False) -> ObjectBounds:
        cfg = self.cfg
        return ObjectBounds(
            cfg.voxel_size * (5 if background else 1),
            cfg.min_extent,
            cfg.background_box if background else cfg.box,
            cfg.box_hysteresis,
        )

    # ------------------------------------------------------------------ properties
    @property
    def frames_seen(self) -> int:
        return self.store.count

    @property
    def live(self) -> int:
        return self.store.live

    @property
    def frames(self) -> dict[int, Frame]:
        """The stored frames (number → frame): each once, while a keyframe list refers to it."""
        return self.store.frames

    def keyframes(self, instance: int) -> list[int]:
        """An object's (or the background's, id 0) keyframe numbers, oldest first."""
        return list(self.store.keyframes.get(instance, []))

    # ------------------------------------------------------------------ per frame
    def add_frame(self, frame: Frame) -> dict[str, float]:
        """Integrate a frame — observe (associate, store), update the objects' bounds and
        keyframes, apply the freeze policy, then train ``iters_per_frame`` steps. Returns the
        frame's :attr:`frame_log` row."""
        timer = PhaseTimer(self.device)
        frame, k, world, valid = self._observe(frame, timer)
        t0 = time.perf_counter()
        self._update_objects(frame, k, world, valid)
        self._apply_freeze_policy(k)
        t0 = timer.tick("bounds_s", t0)
        loss, skips_before = None, self._skips
        for _ in range(self.cfg.iters_per_frame):
            loss = self.train_step(timer)
        timer.tick("train_s", t0)
        row = {
            "frame": frame.index,
            "objects": len(self.objects),
            "data_s": 0.0,  # (waiting for the frame: filled in by whoever reads the frames)
            "association_s": timer.get("association_s"),
            "bounds_s": timer.get("bounds_s"),
            "sampling_s": timer.get("sampling_s"),
            "training_s": timer.get("train_s") - timer.get("sampling_s"),
            "forward_s": timer.get("forward_s"),
            "backward_s": timer.get("backward_s"),
            "optimiser_s": timer.get("optimiser_s"),
            "total_s": time.perf_counter() - timer.start,
            "loss": float(loss) if loss is not None else float("nan"),
            "skipped": self._skips - skips_before,
        }
        self.frame_log.append(row)
        return row

    @property
    def _skips(self) -> int:
        return sum(self.objects_bank.skipped.values()) + sum(self.background_bank.skipped.values())

    def skipped_objects(self) -> dict[int, int]:
        """``{object id: steps skipped}`` for every field (the background is id 0) that had at
        least one training step skipped for a NaN or infinite gradient."""
        by_slot = {o.slot: o.instance for o in self.objects.values()}
        out = {by_slot[i]: n for i, n in self.objects_bank.skipped.items() if i in by_slot}
        if self.background_bank.skipped:
            out[BACKGROUND_ID] = sum(self.background_bank.skipped.values())
        return dict(sorted(out.items()))

    def _observe(
        self, frame: Frame, timer: PhaseTimer
    ) -> tuple[Frame, int, np.ndarray, np.ndarray]:
        """Back-project the frame, give its instances map ids, and store it as the live frame.
        Returns ``(frame with map ids, its number, world points [H, W, 3], valid [H, W])``."""
        t0 = time.perf_counter()
        pts_cam, valid = _back_project(frame)
        world = pts_cam @ frame.pose[:3, :3].T + frame.pose[:3, 3]
        if self.cfg.mode == "imap":  # one model for everything: every pixel is the scene's
            frame = dataclasses.replace(frame, instance=np.zeros_like(frame.instance))
        elif self.cfg.association == "predicted":
            frame = self._associate(frame, world, valid)
        timer.tick("association_s", t0)
        return frame, self.store.insert(frame), world, valid

    def _update_objects(self, frame: Frame, k: int, world: np.ndarray, valid: np.ndarray) -> None:
        """New objects get a slot (once their 2-D box is large enough to train on, see
        ``min_box_pixels``); every object seen grows its bounds and keyframes; so does the
        background; frames no list refers to any more leave the store."""
        cfg = self.cfg
        for i in (int(i) for i in np.unique(frame.instance) if i > 0):
            mask = (frame.instance == i) & valid
            if mask.sum() < cfg.min_points:
                continue
            obj = self.objects.get(i)
            if obj is None and i not in self.store.boxes[k]:
                continue  # too small to draw rays from (min_box_pixels): no field it can't train
            if obj is None:  # a new object: a fresh slot, no effect on the others
                (slot,) = self.objects_bank.add()
                classes, counts = np.unique(frame.semantic[mask], return_counts=True)
                obj = self.objects[i] = MapObject(
                    i, slot, self._bounds(), class_id=int(classes[counts.argmax()])
                )
                log.debug("frame %d: new object %d (class %d)", frame.index, i, obj.class_id)
            obj.bounds.add(world[mask])
            self._update_frame(obj)
            obj.last_seen = k
            self.store.add_keyframe(i, k, cfg.object_keyframe_every)
        bg_mask = (frame.instance == 0) & valid
        if bg_mask.any():
            self.background.bounds.add(world[bg_mask][:: max(1, int(bg_mask.sum()) // 20000)])
            self._update_frame(self.background)
            self.background.last_seen = k
        self.store.add_keyframe(BACKGROUND_ID, k, cfg.background_keyframe_every)
        self.store.release()

    def _update_frame(self, obj: MapObject) -> None:
        """Set the field's coordinate frame (``VMapConfig.normalisation``, and
        ``background_normalisation`` for the background): once, at the first box ("anchored");
        at the first box's centre with a scale that follows the box's size, the field re-expressed
        whenever the scale grows ("sized"); from the box whenever the box leaves the frame
        ("grow"); or from the current box after every refit ("box")."""
        if obj.bounds.box is None:
            return
        box, cfg = obj.bounds.box, self.cfg
        background = obj.instance == BACKGROUND_ID
        policy = cfg.background_normalisation if background else cfg.normalisation
        largest = cfg.background_scale if background else cfg.object_scale
        if policy == "box":
            obj.centre = box.centre.copy()
            obj.scale = float(box.half.max()) * cfg.box_margin
        elif policy == "grow":
            inside = obj.centre is not None and bool(
                (np.abs(box.corners() - obj.centre) <= obj.scale).all()
            )
            if not inside:  # (re)fit: room for the box to grow before the field has to move
                obj.centre = box.centre.copy()
                obj.scale = float(box.half.max()) * cfg.box_margin * cfg.frame_growth
        elif policy == "sized":
            if obj.centre is None:
                obj.centre = box.centre.copy()
            reach = float(np.abs(box.corners() - obj.centre).max()) * cfg.box_margin
            scale = min(largest, cfg.frame_size_factor * reach)
            if obj.scale is None:
                obj.scale = scale
            elif scale > obj.scale:  # a larger frame, the same surface
                bank = self.background_bank if background else self.objects_bank
                self._fields[background].rescale_inputs_(
                    bank.params[obj.slot].flatten_keys("."), scale / obj.scale
                )
                obj.scale = scale
        elif obj.centre is None:
            obj.centre, obj.scale = box.centre.copy(), float(largest)

    def _apply_freeze_policy(self, k: int) -> None:
        """Freeze objects unseen for ``freeze_after`` frames; unfreeze them when seen again."""
        if self.cfg.freeze_after is None:
            return
        for obj in self.objects.values():
            stale = k - obj.last_seen > self.cfg.freeze_after
            if stale != self.objects_bank.is_frozen(obj.slot):
                (self.objects_bank.freeze if stale else self.objects_bank.unfreeze)([obj.slot])

    def _associate(self, frame: Frame, world: np.ndarray, valid: np.ndarray) -> Frame:
        """Rewrite the frame's per-frame instance ids as map object ids (new ids for new objects);
        instances too small to associate become unknown."""
        dets = detections(frame.instance, frame.semantic, world, valid, self.cfg.min_points)
        tracks = [Track(o.instance, o.class_id, o.box) for o in self.objects.values()]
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
        """Per object ``centre [K, 3]`` and ``scale [K, 1]``: x_model = (x − centre) / scale."""
        if any(o.centre is None for o in objs):
            raise RuntimeError("an object without points has no coordinate frame yet")
        return (
            torch.tensor(
                np.stack([o.centre for o in objs]), dtype=torch.float32, device=self.device
            ),
            torch.tensor([[o.scale] for o in objs], dtype=torch.float32, device=self.device),
        )

    def training_groups(self) -> list[FieldGroup]:
        """The groups one step trains: the objects with keyframes that are not frozen, and the
        background once it has points (either may be missing)."""
        objs = [
            o
            for o in self.objects.values()
            if o.instance in self.store.keyframes and not self.objects_bank.is_frozen(o.slot)
        ]
        groups = []
        if objs:
            groups.append(FieldGroup(self.objects_bank, objs, self.object_sampling))
        if len(self.background.bounds):
            groups.append(
                FieldGroup(self.background_bank, [self.background], self.background_sampling)
            )
        return groups

    def _windows(self, owners: list[int], every_keyframe: bool) -> list[list[int]]:
        """Each owner's frames to draw rays from: its latest keyframes and the live frame, or
        (``every_keyframe``, for the final refinement) all its keyframes and the live frame."""
        size = self.cfg.keyframe_buffer + 1 if every_keyframe else self.cfg.window
        return [self.store.window(owner, size) for owner in owners]

    def _sample(
        self, group: FieldGroup, every_keyframe: bool = False
    ) -> tuple[FieldGroup, RayBatch, Tensor] | None:
        """Rays for each member from its keyframes and the live frame, and their depth-guided
        samples ``t [K, n, S]``. Members without a 2-D box in any of those frames sit this step
        out (the returned group holds the others); ``None`` when no member has pixels."""
        cfg, sampling = self.cfg, group.sampling
        windows = self._windows(group.owners, every_keyframe)
        batch = self.store.sample(
            group.owners, windows, sampling.rays, self.gen, whole_image=sampling.whole_image
        )
        kept = batch.kept.numpy()  # host-side: no device sync per step
        if not kept.any():
            return None
        if not kept.all():
            rows = np.flatnonzero(kept).tolist()
            group, batch = group.subset(rows), batch.select(rows)
        near, far = 0.0, min(max(batch.far, 1.0) * 1.1, cfg.max_depth)
        stratified_far = None
        if group.bank is self.objects_bank and cfg.free_space == "box":
            near, stratified_far, far = self._box_span(group, batch, far)
        t = depth_guided_samples(
            batch.depth,
            sampling.stratified,
            cfg.surface_samples,
            near=near,
            far=far,
            stratified_far=stratified_far,
            min_depth=cfg.min_depth,
            surface_std=cfg.surface_eps / 3,
            surface_clip=cfg.surface_eps,
            other_eps=cfg.other_eps,
            other=batch.state == OTHER,
            generator=self.gen,
        )
        return group, batch, t

    def _box_span(
        self, group: FieldGroup, batch: RayBatch, far: float
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Where each ray crosses its object's box (enlarged by 5%, as for meshing):
        ``(near, stratified_far, far)``, each ``[K, n]`` — entry less ``surface_eps`` (the surface
        samples' reach), exit, and the exit for rays with invalid depth. Rays that miss the box,
        or whose surface lies in front of it (an occluder: samples behind it would carve what it
        hides), keep the whole ray: ``0``, ``inf`` and ``far``."""
        dtype = batch.origins.dtype
        pose, half = box_tensors([o.box for o in group.members], dtype, self.device)
        entry, exit_, hit = bf.rays.ray_obb_intersect(batch.origins, batch.dirs, pose, half * 1.05)
        cfg = self.cfg
        in_front = (batch.depth > cfg.min_depth) & (batch.depth + cfg.other_eps < entry)
        use = hit & ~in_front
        near = torch.where(use, (entry - cfg.surface_eps).clamp_min(0.0), 0.0)
        stratified_far = torch.where(use, exit_, float("inf"))
        return near, stratified_far, torch.where(use, exit_, far)

    def _loss(self, group: FieldGroup, batch: RayBatch, t: Tensor) -> Tensor:
        centre, scale = self._norm(group.members)
        logit, rgb = group.bank(batch.points(t), ids=group.ids, centre=centre, scale=scale)
        weights = termination_weights_from_logits(logit.squeeze(-1), self.cfg.occupancy_scale)
        out = render_rays(weights, t, rgb)
        loss = vmap_loss(
            out.depth,
            out.colour,
            out.opacity,
            batch.depth,
            batch.rgb,
            batch.state,
            depth_variance=out.depth_variance,
            min_depth=self.cfg.min_depth,
            colour_weight=self.cfg.colour_weight,
            occupancy_weight=self.cfg.occupancy_weight,
            depth_on_unknown=self.cfg.depth_on_unknown,
        ).total
        margin = self.cfg.unknown_free_margin
        if margin is not None and group.bank is self.objects_bank:
            # a pixel of unknown instance still shows the first surface along its ray: whatever
            # it belongs to, the space in front of it is free, for this object too — up to the
            # nearest surface beside it (a border pixel's ray passes within a pixel of it)
            unknown = (batch.state == UNKNOWN) & (batch.depth > self.cfg.min_depth)
            near = batch.depth if batch.near_depth is None else batch.near_depth
            front = t < (near - margin).unsqueeze(-1)
            in_front = (weights * front).sum(-1)  # the opacity reached before the surface
            loss = loss + self.cfg.occupancy_weight * masked_mean(in_front, unknown).sum()
        return loss

    def refine(self, steps: int) -> dict[str, float]:
        """Train every object (and the background) ``steps`` more steps on rays drawn from *all*
        its keyframes, not only the latest window: a short pass at the end of a sequence that
        revisits what was seen early (``VMapConfig.refine_steps``). Frozen objects stay frozen.

        Returns ``{"steps": steps, "seconds": …, "loss": last step's loss}``.
        """
        timer = PhaseTimer(self.device)
        loss = None
        for _ in range(steps):
            loss = self.train_step(timer, every_keyframe=True)
        self.refined = True
        return {
            "steps": steps,
            "seconds": time.perf_counter() - timer.start,
            "loss": float(loss) if loss is not None else float("nan"),
        }

    def train_step(
        self, timer: PhaseTimer | None = None, every_keyframe: bool = False
    ) -> Tensor | None:
        """One vectorised step: all objects in one batched call, the background in its own bank.

        Args:
            timer: where the step's sampling / forward / backward / optimiser seconds go
                (default: nowhere).
            every_keyframe: draw each member's rays from all its keyframes (see :meth:`refine`)
                instead of its latest window.

        Returns the step's summed loss (a detached tensor on the device: reading it syncs), or
        ``None`` when nothing had pixels to train on.
        """
        timer = timer or PhaseTimer(self.device)
        total = None
        for group in self.training_groups():
            t0 = time.perf_counter()
            sampled = self._sample(group, every_keyframe)
            timer.tick("sampling_s", t0)
            if sampled is None:
                continue
            trained, batch, t = sampled
            t0 = time.perf_counter()
            loss = self._loss(trained, batch, t)
            t0 = timer.tick("forward_s", t0)
            loss.backward()
            t0 = timer.tick("backward_s", t0)
            trained.bank.step()
            trained.bank.zero_grad()
            timer.tick("optimiser_s", t0)
            total = loss.detach() if total is None else total + loss.detach()
        self.steps += 1
        return total

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        """Everything needed to continue the run bit for bit (tensors and plain values only)."""

        def obj_state(o: MapObject) -> dict:
            return {
                "instance": o.instance,
                "slot": o.slot,
                "class_id": o.class_id,
                "last_seen": o.last_seen,
                "bounds": o.bounds.state_dict(),
                "centre": None if o.centre is None else torch.from_numpy(o.centre.copy()),
                "scale": o.scale,
            }

        return {
            "config": dataclasses.asdict(self.cfg),
            "objects_bank": self.objects_bank.state_dict(),
            "background_bank": self.background_bank.state_dict(),
            "objects": [obj_state(o) for o in self.objects.values()],
            "background": obj_state(self.background),
            "store": self.store.state_dict(),
            "rng": self.rng.get_state(),
            "gen": self.gen.get_state(),
            "next_id": self._next_id,
            "steps": self.steps,
            "refined": self.refined,
            "frame_log": [dict(r) for r in self.frame_log],
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore a :meth:`state_dict` into a mapper built with the same config."""
        saved = state["config"]
        mine = dataclasses.asdict(self.cfg)
        if saved != mine:
            diff = sorted(k for k in {*saved, *mine} if saved.get(k) != mine.get(k))
            raise ValueError(f"the checkpoint was written with a different configuration: {diff}")

        def obj(d: dict) -> MapObject:
            bounds = self._bounds(background=d["instance"] == BACKGROUND_ID)
            bounds.load_state_dict(d["bounds"])
            centre = d.get("centre")  # (absent in checkpoints from before anchored frames)
            o = MapObject(
                d["instance"],
                d["slot"],
                bounds,
                d["class_id"],
                d["last_seen"],
                None if centre is None else centre.numpy().copy(),
                d.get("scale"),
            )
            if o.centre is None:  # an old checkpoint: its frames were the boxes'
                self._update_frame(o)
            return o

        self.objects_bank.load_state_dict(state["objects_bank"])
        self.background_bank.load_state_dict(state["background_bank"])
        self.objects = {d["instance"]: obj(d) for d in state["objects"]}
        self.background = obj(state["background"])
        self.store.load_state_dict(state["store"])  # (the far bounds come back with the frames)
        self.rng.set_state(state["rng"])
        self.gen.set_state(state["gen"])
        self._next_id, self.steps = state["next_id"], state["steps"]
        self.refined = bool(state.get("refined", False))
        self.frame_log = [dict(r) for r in state["frame_log"]]

    # ------------------------------------------------------------------ outputs
    def query_groups(self, edit: Recompose | None = None) -> list[FieldGroup]:
        """The groups to mesh or render after ``edit``: the objects not removed (with their
        moved boxes and field-from-world transforms) and the background, when it has points."""
        edit = edit or Recompose()
        unknown = (set(edit.move) | edit.remove) - set(self.objects)
        if unknown:
            raise KeyError(f"no such objects in the map: {sorted(unknown)}")
        groups = []
        objs = [o for o in self.objects.values() if o.instance not in edit.remove]
        if objs:
            moves = [np.asarray(edit.move.get(o.instance, np.eye(4)), np.float64) for o in objs]
            for o, m in zip(objs, moves):
                if m.shape != (4, 4) or not np.allclose(
                    m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-4
                ):
                    raise ValueError(
                        f"transform of object {o.instance} must be a rigid [4, 4] matrix"
                    )
            groups.append(
                FieldGroup(
                    self.objects_bank,
                    objs,
                    boxes=[o.box.transformed(m) for o, m in zip(objs, moves)],
                    field_from_world=[np.linalg.inv(m) for m in moves] if edit.move else None,
                )
            )
        if len(self.background.bounds):
            groups.append(FieldGroup(self.background_bank, [self.background]))
        return groups

    def _field_from_world(self, group: FieldGroup) -> Tensor | None:
        if group.field_from_world is None:
            return None
        return torch.tensor(
            np.stack(group.field_from_world), dtype=torch.float32, device=self.device
        )

    def field_fn(self, group: FieldGroup):
        """``points [K, N, 3] → (occupancy [K, N], rgb [K, N, 3])`` on the CPU for the group's
        fields, for the mesher; query points are mapped into each field's frame first."""
        centre, scale = self._norm(group.members)
        inv = self._field_from_world(group)

        def fn(points: Tensor) -> tuple[Tensor, Tensor]:
            p = points.to(self.device)
            if inv is not None:
                p = p @ inv[:, :3, :3].transpose(1, 2) + inv[:, None, :3, 3]
            logit, rgb = group.bank(p, ids=group.ids, centre=centre, scale=scale)
            return torch.sigmoid(self.cfg.occupancy_scale * logit.squeeze(-1)).cpu(), rgb.cpu()

        return fn

    @torch.no_grad()
    def render_view(
        self,
        pose: np.ndarray,
        camera,
        spacing: float = 0.02,
        chunk: int = 1024,
        edit: Recompose | None = None,
    ) -> dict[str, np.ndarray]:
        """Render the map from a camera pose: every object only inside its own box, composited
        nearest-first with the background (the paper's scene rendering).

        Args:
            pose: ``[4, 4]`` world-from-camera (OpenCV axes).
            camera: a :class:`batchfield.rays.PinholeCamera`.
            spacing: sample spacing along each ray inside each box (at most 512 per box; a novel
                view has no depth to guide the samples).
            chunk: rays per batched call.
            edit: move or remove objects first (the paper's scene recomposition).

        Returns:
            ``rgb uint8 [H, W, 3]``, ``depth float32 [H, W]`` (0 where nothing is hit) and
            ``instance int32 [H, W]`` (the front object's id, 0 for the background or nothing).
        """
        groups = self.query_groups(edit)
        prepared = []
        for group in groups:
            centre, scale = self._norm(group.members)
            box_pose, half = box_tensors(group.boxes)
            # boxes hug the observed surfaces; pad them so the occupied side of every surface is
            # sampled too (the background's walls and floor lie on its box's faces)
            box_pose, half = box_pose.to(self.device), (half + self.cfg.surface_eps).to(self.device)
            prepared.append((group, centre, scale, box_pose, half, self._field_from_world(group)))
        dirs = bf.rays.camera_rays(camera).reshape(-1, 3).to(self.device)
        origins, dirs = bf.rays.transform_rays(torch.from_numpy(pose).float().to(self.device), dirs)
        labels = torch.tensor(
            [*(o.instance for g in groups for o in g.members), 0], device=self.device
        )
        out_d, out_c, out_i = [], [], []
        for start in range(0, len(dirs), chunk):
            o, d = origins[start : start + chunk], dirs[start : start + chunk]
            if not prepared:  # an empty map renders nothing
                zeros = torch.zeros(len(o), device=self.device)
                out_d.append(zeros)
                out_c.append(torch.zeros(len(o), 3, device=self.device))
                out_i.append(zeros.long())
                continue
            depth, opacity, colour, hits = [], [], [], []
            for group, centre, scale, box_pose, half, inv in prepared:
                near, far, hit = bf.rays.ray_obb_intersect(o, d, box_pose, half)
                n = int(min(512, max(16, math.ceil(float((far - near).amax()) / spacing))))
                # only the (box, ray) pairs that hit are sampled and evaluated, packed by object:
                # cost and memory follow the samples inside boxes, not objects x rays
                box, ray = torch.nonzero(hit, as_tuple=True)
                t = bf.sampling.stratified_samples(near[box, ray], far[box, ray], n, jitter=False)
                pts = o[ray].unsqueeze(1) + t.unsqueeze(-1) * d[ray].unsqueeze(1)  # [pairs, n, 3]
                if inv is not None:
                    pts = (
                        torch.einsum("hij,hnj->hni", inv[box, :3, :3], pts) + inv[box, None, :3, 3]
                    )
                slots = torch.tensor(group.ids, device=self.device)[box]
                logit, rgb = group.bank(
                    pts.reshape(-1, 3),
                    model_ids=slots.repeat_interleave(n),
                    ids=group.ids,
                    centre=centre,
                    scale=scale,
                )
                w = termination_weights_from_logits(logit.reshape(-1, n), self.cfg.occupancy_scale)
                r = render_rays(w, t, rgb.reshape(-1, n, 3))
                K = hit.shape[0]
                d_full = torch.zeros(K, len(o), device=self.device)
                a_full = torch.zeros(K, len(o), device=self.device)
                c_full = torch.zeros(K, len(o), 3, device=self.device)
                d_full[box, ray], a_full[box, ray], c_full[box, ray] = r.depth, r.opacity, r.colour
                depth.append(d_full)
                opacity.append(a_full)
                colour.append(c_full)
                hits.append(hit)
            scene = bf.render.composite_fields(
                torch.cat(depth),
                torch.cat(opacity),
                torch.cat(colour),
                hit=torch.cat(hits),
                mode="hard",
            )
            out_d.append(scene.depth)
            out_c.append(scene.colour)
            out_i.append(labels[scene.front])  # front −1 (nothing) → index −1 → the appended 0
        H, W = camera.height, camera.width
        return {
            "rgb": (torch.cat(out_c).clamp(0, 1) * 255)
            .round()
            .to(torch.uint8)
            .reshape(H, W, 3)
            .cpu()
            .numpy(),
            "depth": torch.cat(out_d).reshape(H, W).cpu().numpy().astype(np.float32),
            "instance": torch.cat(out_i).reshape(H, W).cpu().numpy().astype(np.int32),
        }

    def scene_mesh(self) -> bf.mesh.Mesh:
        """The background (in iMAP mode: the whole scene) model's mesh inside its box."""
        bg = self.background
        if not len(bg.bounds):
            return bf.mesh.Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64))
        group = FieldGroup(self.background_bank, [bg])
        pose = torch.tensor(bg.box.matrix(), dtype=torch.float32).unsqueeze(0)
        half = torch.tensor(bg.box.half, dtype=torch.float32).unsqueeze(0)
        (mesh,) = bf.mesh.mesh_fields(
            self.field_fn(group), pose, half, voxel_size=self.cfg.mesh_voxel * 2, max_resolution=160
        )
        return mesh

    def _background_occupancy(self):
        """``points [K, N, 3] → occupancy [K, N]`` of the background model at every point (None
        before the background has a box)."""
        bg = self.background
        if not len(bg.bounds):
            return None
        fn = self.field_fn(FieldGroup(self.background_bank, [bg]))

        def occupancy(points: Tensor) -> Tensor:
            occ, _ = fn(points.reshape(1, -1, 3))
            return occ.reshape(points.shape[:2])

        return occupancy

    def meshes(self, edit: Recompose | None = None) -> dict[int, bf.mesh.Mesh]:
        """One mesh per object (instance id → mesh), extracted inside its box scaled by
        ``mesh_box_scale`` (5% larger by default) and, with ``mesh_keep_near`` > 0, cut to its
        faces within that range of the object's observed points;
        with ``edit``, moved objects' meshes are where the edit puts them, removed ones absent."""
        groups = [g for g in self.query_groups(edit) if g.bank is self.objects_bank]
        if not groups:
            return {}
        (group,) = groups
        pose, half = box_tensors(group.boxes)
        half = half * self.cfg.mesh_box_scale
        meshes = bf.mesh.mesh_fields(
            self.field_fn(group),
            pose,
            half,
            voxel_size=self.cfg.mesh_voxel,
            max_resolution=128,
            names=[f"object {o.instance}" for o in group.members],
            fill_cavities=self.cfg.mesh_cavities != "keep",
            closed_by=self._background_occupancy()
            if self.cfg.mesh_cavities == "fill-scene"
            else None,
        )
        if self.cfg.mesh_keep_near > 0:
            moves = edit.move if edit is not None else {}
            for j, o in enumerate(group.members):
                if meshes[j].is_empty:
                    continue
                points = o.bounds.points  # observed in world coordinates; an edit moves them too
                if o.instance in moves:
                    m = np.asarray(moves[o.instance], np.float64)
                    points = points @ m[:3, :3].T + m[:3, 3]
                meshes[j] = bf.mesh.keep_faces_near(meshes[j], points, self.cfg.mesh_keep_near)
                if meshes[j].is_empty:
                    warnings.warn(
                        f"object {o.instance}: no face of its mesh lies within "
                        f"{self.cfg.mesh_keep_near} m of its observed points (--mesh-keep-near): "
                        "empty mesh",
                        stacklevel=2,
                    )
        return {o.instance: m for o, m in zip(group.members, meshes)}


def _back_project(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    cam = frame.camera
    v, u = torch.meshgrid(torch.arange(cam.height), torch.arange(cam.width), indexing="ij")
    z = torch.from_numpy(frame.depth.astype(np.float64))
    intrinsics = torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy], dtype=torch.float64)
    pts = bf.rays.pinhole_directions(intrinsics, u, v) * z.unsqueeze(-1)
    return pts.numpy(), frame.depth > 0


__all__ = [
    "FRAME_LOG_COLUMNS",
    "FieldGroup",
    "MapObject",
    "Mapper",
    "PhaseTimer",
    "RaySampling",
    "Recompose",
]
