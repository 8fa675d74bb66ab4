"""The map's fields as the mapper's parts share them: a bank with its group's settings
(:class:`FieldSet`), what the map knows of one object (:class:`MapObject`), the members of one
batched call (:class:`FieldGroup`), rigid edits (:class:`Recompose`) and the per-object coordinate
frames the fields take (:func:`field_frames`).

Every policy that differs between the objects and the background is read from the group's
:class:`~vmap_slam.config.FieldConfig`, never from which group it is.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

import batchfield as bf
from batchfield.fused import OccupancyColourField

from .bounds import Box3D, ObjectBounds
from .config import FieldConfig, VMapConfig
from .keyframes import KeyframeStore

__all__ = [
    "BACKGROUND_ID",
    "FieldGroup",
    "FieldSet",
    "MapObject",
    "MapState",
    "Recompose",
    "field_frames",
]

BACKGROUND_ID = 0  #: the background's owner id in the keyframe store


@dataclass
class FieldSet:
    """A bank and the settings of the fields it holds.

    Attributes:
        config: the group's settings (objects, or the background / iMAP's scene model).
        bank: the bank holding the group's fields.
        template: one module of the bank's architecture (its weights are never used), for
            :meth:`~batchfield.fused.OccupancyColourField.rescale_inputs_`.
    """

    config: FieldConfig
    bank: bf.ModelBank
    template: OccupancyColourField

    @classmethod
    def create(cls, config: FieldConfig, cfg: VMapConfig, device: torch.device) -> FieldSet:
        """A bank for ``config``'s fields (capacity ``config.capacity``, AdamW at ``cfg.lr``)."""

        def make() -> OccupancyColourField:
            return OccupancyColourField(config.hidden, cfg.num_layers)

        bank = bf.ModelBank(
            make,
            capacity=config.capacity,
            lr=cfg.lr,
            weight_decay=cfg.weight_decay,
            device=device,
            seed=config.seed,
        )
        with torch.random.fork_rng(devices=[]):  # (its random weights are never used)
            template = make()
        return cls(config, bank, template)

    def bounds(self, cfg: VMapConfig) -> ObjectBounds:
        """Fresh bounds for a member: this group's voxel and box kind."""
        return ObjectBounds(
            self.config.voxel_size, cfg.min_extent, self.config.box, cfg.box_hysteresis
        )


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


@dataclass
class FieldGroup:
    """One group's bank and the map entries whose fields take part in one batched call (a
    training step, or a query: meshing, rendering).

    Attributes:
        fields: the group's bank and settings.
        members: the map entries, in the order of the batched call.
        boxes: where each member's field is queried (after edits; default: the members' boxes).
        field_from_world: ``[4, 4]`` per member, mapping query points into the frame the field
            was trained in (``None``: the identity, no edit).
    """

    fields: FieldSet
    members: list[MapObject]
    boxes: list[Box3D] | None = None
    field_from_world: list[np.ndarray] | None = None

    def __post_init__(self) -> None:
        if self.boxes is None:
            self.boxes = [o.box for o in self.members]

    @property
    def bank(self) -> bf.ModelBank:
        return self.fields.bank

    @property
    def config(self) -> FieldConfig:
        return self.fields.config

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
            self.fields, pick(self.members), pick(self.boxes), pick(self.field_from_world)
        )


def field_frames(members: list[MapObject], device: torch.device) -> tuple[Tensor, Tensor]:
    """Per member ``centre [K, 3]`` and ``scale [K, 1]``: x_field = (x − centre) / scale."""
    if any(o.centre is None for o in members):
        raise RuntimeError("an object without points has no coordinate frame yet")
    return (
        torch.tensor(np.stack([o.centre for o in members]), dtype=torch.float32, device=device),
        torch.tensor([[o.scale] for o in members], dtype=torch.float32, device=device),
    )


class MapState:
    """The state the mapper's parts (:class:`~vmap_slam.mapper.Mapper`, its training and its
    queries) share; :class:`~vmap_slam.mapper.Mapper` sets every attribute."""

    cfg: VMapConfig
    device: torch.device
    object_fields: FieldSet
    background_fields: FieldSet
    objects: dict[int, MapObject]
    background: MapObject
    store: KeyframeStore
    generator: torch.Generator
    steps: int
    refined: bool

    @property
    def objects_bank(self) -> bf.ModelBank:
        """The objects' bank (one slot per object)."""
        return self.object_fields.bank

    @property
    def background_bank(self) -> bf.ModelBank:
        """The background's bank (iMAP mode: the scene model's), one slot."""
        return self.background_fields.bank
