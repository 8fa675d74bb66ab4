"""The vMAP mapping loop: per-object bounds and keyframes, depth-guided sampling in each object's
2-D box, and one vectorised training step for all objects (plus the background's own bank).

Everything numerical comes from batchfield's public API: the banks, the icosahedral encoding, the
samplers, occupancy rendering, vMAP's losses and the mesher. This module only adds what is
vMAP-specific: which pixels an object trains on, and when.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np
import torch

import batchfield as bf

from .association import Track, associate, detections
from .config import VMapConfig
from .data.frames import Frame
from .fields import BACKGROUND_ID, FieldSet, MapObject
from .keyframes import KeyframeStore, SurfaceCoverage
from .queries import MapQueries
from .training import MapTraining, PhaseTimer

log = logging.getLogger(__name__)

__all__ = ["FRAME_LOG_COLUMNS", "Mapper"]

#: the columns of :attr:`Mapper.frame_log` and of a run's ``timings.csv``
FRAME_LOG_COLUMNS = (
    "frame",
    "objects",
    "data_s",
    "tracking_s",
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


class Mapper(MapTraining, MapQueries):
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
        #: the objects' fields (a slot per object) and the background's (iMAP mode: the scene's)
        self.object_fields = FieldSet.create(cfg.field_config("objects"), cfg, self.device)
        self.background_fields = FieldSet.create(cfg.field_config("background"), cfg, self.device)
        self.background_bank.add()
        self.background = MapObject(BACKGROUND_ID, 0, self.background_fields.bounds(cfg))
        self.objects: dict[int, MapObject] = {}
        #: the random streams: keyframe pruning (CPU), and pixels and samples (the device)
        self.prune_generator = torch.Generator().manual_seed(cfg.seed)
        self.generator = torch.Generator(device=self.device).manual_seed(cfg.seed + 2)
        self.store = KeyframeStore(
            cfg.keyframe_buffer,
            self.device,
            cfg.bbox_scale,
            cfg.min_box_pixels,
            generator=self.prune_generator,
            guard=cfg.unknown_free_guard if cfg.unknown_free_margin is not None else 0,
        )
        #: what each object's keyframes observed (``object_keyframe_new_surface``)
        self.coverage = SurfaceCoverage()
        self._next_id = 1
        #: one row per frame: objects, seconds per phase, last step's loss
        self.frame_log: list[dict[str, float]] = []
        self.steps = 0
        self.refined = False  #: whether :meth:`refine` ran (so a resumed run does not repeat it)

    @property
    def frames_seen(self) -> int:
        return self.store.count

    @property
    def live_frame(self) -> int:
        return self.store.live_frame

    @property
    def frames(self) -> dict[int, Frame]:
        """The stored frames (number → frame): each once, while a keyframe list refers to it."""
        return self.store.frames

    def keyframes(self, instance: int) -> list[int]:
        """An object's (or the background's, id 0) keyframe numbers, oldest first."""
        return list(self.store.keyframes.get(instance, []))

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
        timer.tick("steps_s", t0)
        row = {
            "frame": frame.index,
            "objects": len(self.objects),
            "data_s": 0.0,  # (waiting for the frame: filled in by whoever reads the frames)
            "tracking_s": 0.0,  # (the frame's pose: filled in by whoever tracks the camera)
            "association_s": timer.get("association_s"),
            "bounds_s": timer.get("bounds_s"),
            "sampling_s": timer.get("sampling_s"),
            "training_s": timer.get("steps_s") - timer.get("sampling_s"),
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
        world = bf.rays.transform_points(frame.pose, pts_cam)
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
                    i, slot, self.object_fields.bounds(cfg), class_id=int(classes[counts.argmax()])
                )
                log.debug("frame %d: new object %d (class %d)", frame.index, i, obj.class_id)
            points = world[mask]
            obj.bounds.add(points)
            self._update_frame(obj, self.object_fields)
            obj.last_seen = k
            added = self.store.add_keyframe(i, k, self.object_fields.config.keyframe_every)
            if cfg.object_keyframe_new_surface > 0:
                if not added and (
                    self.coverage.new_share(i, points) >= cfg.object_keyframe_new_surface
                ):
                    added = self.store.add_keyframe(i, k, 1, force=True)
                if added:
                    self.coverage.add(i, points)
        bg_mask = (frame.instance == 0) & valid
        if bg_mask.any():
            self.background.bounds.add(world[bg_mask][:: max(1, int(bg_mask.sum()) // 20000)])
            self._update_frame(self.background, self.background_fields)
            self.background.last_seen = k
        self.store.add_keyframe(BACKGROUND_ID, k, self.background_fields.config.keyframe_every)
        self.store.release()

    def _update_frame(self, obj: MapObject, fields: FieldSet) -> None:
        """Set the field's coordinate frame (its group's ``normalisation``:
        ``VMapConfig.normalisation``, or ``background_normalisation`` for the background): once, at the first box ("anchored");
        at the first box's centre with a scale that follows the box's size, the field re-expressed
        whenever the scale grows ("sized"); from the box whenever the box leaves the frame
        ("grow"); or from the current box after every refit ("box")."""
        if obj.bounds.box is None:
            return
        box, cfg = obj.bounds.box, self.cfg
        policy, largest = fields.config.normalisation, fields.config.scale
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
                fields.template.rescale_inputs_(
                    fields.bank.params[obj.slot].flatten_keys("."), scale / obj.scale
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
            "coverage": self.coverage.state_dict(),
            "rng": self.prune_generator.get_state(),
            "gen": self.generator.get_state(),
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

        def obj(d: dict, fields: FieldSet) -> MapObject:
            bounds = fields.bounds(self.cfg)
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
                self._update_frame(o, fields)
            return o

        self.objects_bank.load_state_dict(state["objects_bank"])
        self.background_bank.load_state_dict(state["background_bank"])
        self.objects = {d["instance"]: obj(d, self.object_fields) for d in state["objects"]}
        self.background = obj(state["background"], self.background_fields)
        self.store.load_state_dict(state["store"])  # (the far bounds come back with the frames)
        self.coverage = SurfaceCoverage()
        if "coverage" in state:  # (absent in checkpoints from before coverage keyframes)
            self.coverage.load_state_dict(state["coverage"])
        self.prune_generator.set_state(state["rng"])
        self.generator.set_state(state["gen"])
        self._next_id, self.steps = state["next_id"], state["steps"]
        self.refined = bool(state.get("refined", False))
        self.frame_log = [dict(r) for r in state["frame_log"]]


def _back_project(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    cam = frame.camera
    v, u = torch.meshgrid(torch.arange(cam.height), torch.arange(cam.width), indexing="ij")
    z = torch.from_numpy(frame.depth.astype(np.float64))
    intrinsics = torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy], dtype=torch.float64)
    pts = bf.rays.pinhole_directions(intrinsics, u, v) * z.unsqueeze(-1)
    return pts.numpy(), frame.depth > 0
