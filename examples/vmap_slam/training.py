"""The mapper's training: each step draws rays for every group's members from their keyframes
and the live frame, samples them depth-guided, renders them through the group's bank in one
batched call and steps the bank (:meth:`MapTraining.train_step`); :meth:`MapTraining.refine` is
the same over every keyframe. The policies that differ between the objects and the background
(rays, free space, the loss on unknown pixels) come from each group's
:class:`~vmap_slam.config.FieldConfig`."""

from __future__ import annotations

import time

import numpy as np
import torch
from torch import Tensor

import batchfield as bf
from batchfield.losses import OTHER, UNKNOWN, masked_mean, vmap_loss
from batchfield.render import render_rays, termination_weights_from_logits
from batchfield.sampling import depth_guided_samples

from .bounds import box_tensors
from .fields import FieldGroup, MapState, field_frames
from .keyframes import RayBatch

__all__ = ["MapTraining", "PhaseTimer"]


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


class MapTraining(MapState):
    """The training half of :class:`~vmap_slam.mapper.Mapper`."""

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
            groups.append(FieldGroup(self.object_fields, objs))
        if len(self.background.bounds):
            groups.append(FieldGroup(self.background_fields, [self.background]))
        return groups

    def _windows(self, owners: list[int], every_keyframe: bool) -> list[list[int]]:
        """Each owner's frames to draw rays from: its latest keyframes and the live frame, or
        (``every_keyframe``, for the final refinement) all its keyframes and the live frame."""
        if every_keyframe:
            return [self.store.window(owner, self.cfg.keyframe_buffer + 1) for owner in owners]
        spread = self.prune_generator if self.cfg.keyframe_window == "spread" else None
        return [self.store.window(owner, self.cfg.window, spread) for owner in owners]

    def _sample(
        self, group: FieldGroup, every_keyframe: bool = False
    ) -> tuple[FieldGroup, RayBatch, Tensor] | None:
        """Rays for each member from its keyframes and the live frame, and their depth-guided
        samples ``t [K, n, S]``. Members without a 2-D box in any of those frames sit this step
        out (the returned group holds the others); ``None`` when no member has pixels."""
        cfg, sampling = self.cfg, group.config
        windows = self._windows(group.owners, every_keyframe)
        batch = self.store.sample(
            group.owners,
            windows,
            sampling.rays,
            self.generator,
            whole_image=sampling.whole_image,
            on_mask=sampling.on_mask,
        )
        kept = batch.kept.numpy()  # host-side: no device sync per step
        if not kept.any():
            return None
        if not kept.all():
            rows = np.flatnonzero(kept).tolist()
            group, batch = group.subset(rows), batch.select(rows)
        near, far = 0.0, min(max(batch.far, 1.0) * 1.1, cfg.max_depth)
        stratified_far = None
        if sampling.free_space == "box":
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
            generator=self.generator,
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
        centre, scale = field_frames(group.members, self.device)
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
        margin = group.config.unknown_free_margin
        if margin is not None:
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
