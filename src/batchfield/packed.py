"""Packed (ragged) evaluation: points routed to models by id, no padding.

Real multi-field work routes points to models — ray samples fall into grid cells, pixels into
objects — so each model gets a different number of points, many none. ``bank(x, model_ids=ids)``
takes such a batch as it comes: ``x`` is ``[P, *]`` in any order and ``model_ids`` ``[P]`` names
each point's slot; the result is ``[P, *]`` in the input's order. This module holds the
bookkeeping of that call: grouping the points by model once (:func:`pack`), and the layouts the
evaluation uses.

Where it runs:

* **in the engine** (stacked CPU banks whose model has ``packed_forward``:
  :class:`~batchfield.nn.StackedMLP`, :class:`~batchfield.nn.Chain` of an engine encoding and an
  MLP, :class:`~batchfield.fused.OccupancyColourField`): one segmented forward and backward over
  the grouped points, each model on its own rows, no padding, each model's weight gradient
  accumulated in place;
* **elsewhere** (CUDA, the ``vmap`` backend, a model without ``packed_forward``, inputs that
  need a gradient, …): the points are padded to ``[K, max count, *]`` (a model's pad rows repeat
  its first point, so they stay finite), evaluated as usual, and the padding dropped — correct,
  with the same gradients, at the cost of the padding; a warning says once why.

Either way only the slots that received points are evaluated, and so only they take part in the
next :meth:`~batchfield.ModelBank.step`.

Example:
    >>> import torch, batchfield as bf
    >>> bank = bf.ModelBank(lambda: bf.nn.StackedMLP(3, 16, 2, 1), capacity=4, seed=0)
    >>> bank.add(4)
    [0, 1, 2, 3]
    >>> x = torch.randn(7, 3)
    >>> model_ids = torch.tensor([2, 0, 2, 3, 0, 2, 3])  # slot 1 gets no point
    >>> y = bank(x, model_ids=model_ids)
    >>> y.shape
    torch.Size([7, 1])
    >>> ref = bank(x[None, [0, 2, 5]], ids=[2])[0]  # slot 2's points, evaluated alone
    >>> torch.allclose(y[[0, 2, 5]], ref, atol=1e-6)
    True
    >>> y.sum().backward(); bank.step()  # slot 1 had no point: it is not stepped
    [0, 2, 3]
"""

from __future__ import annotations

import functools
from typing import Any

import torch
from torch import Tensor

from ._backend import fused_kernel

__all__ = ["PackedUnavailable", "Packing", "map_outputs", "pack", "pad_index"]


class PackedUnavailable(Exception):
    """Raised by a model's ``packed_forward`` when it cannot run packed points itself; the
    message says why, and the bank evaluates the padded batch instead."""


class Packing:
    """Points grouped by model: the result of :func:`pack`.

    Attributes:
        slots: the slots that received points, in the order of the call's ``ids``.
        positions: ``[len(slots)]`` each slot's position in the call's ``ids`` (to gather
            per-slot keyword tensors).
        counts: ``[len(slots)]`` int64 on the CPU, how many points each slot received (> 0).
        point_positions: ``[P]`` each input row's position in the call's ``ids``.
        slot_order: ``[P]`` the input rows grouped by slot id (the whole stack's order, slot 0
            first; each slot's points in their input order): grouped row ``r`` is input row
            ``slot_order[r]``.
        slot_inverse: ``[P]`` where each input row went: ``grouped[slot_inverse] == input``.
        slot_counts: ``[capacity]`` int64 on the CPU, the points of every slot (0 for the
            others): the segments of the whole stack.
        order, inverse: as ``slot_order`` / ``slot_inverse``, grouped in the order of the
            call's ``ids`` instead (computed when first asked for: the padded layout's order).
    """

    def __init__(
        self,
        slots: list[int],
        positions: Tensor,
        counts: Tensor,
        point_positions: Tensor,
        slot_order: Tensor,
        slot_inverse: Tensor,
        slot_counts: Tensor,
    ) -> None:
        self.slots, self.positions, self.counts = slots, positions, counts
        self.point_positions = point_positions
        self.slot_order, self.slot_inverse, self.slot_counts = slot_order, slot_inverse, slot_counts

    @property
    def points(self) -> int:
        return int(self.slot_order.numel())

    @functools.cached_property
    def _by_position(self) -> tuple[Tensor, Tensor]:
        return _grouping(self.point_positions)

    @property
    def order(self) -> Tensor:
        return self._by_position[0]

    @property
    def inverse(self) -> Tensor:
        return self._by_position[1]


def pack(model_ids: Tensor, ids: list[int], capacity: int) -> Packing:
    """Group the points of ``model_ids`` (``[P]`` slot ids) by model.

    Args:
        model_ids: ``[P]`` integer tensor, each entry one of ``ids``.
        ids: the slots the call names (live, no repeats), e.g. a bank's live slots.
        capacity: the bank's capacity (slot ids run below it).

    Raises:
        ValueError: naming the first entry of ``model_ids`` that is not one of ``ids``, or a
            ``model_ids`` that is not a 1-D integer tensor.

    Example:
        >>> p = pack(torch.tensor([3, 1, 3, 1, 1]), ids=[1, 2, 3], capacity=4)
        >>> p.slot_order.tolist(), p.slots, p.counts.tolist(), p.slot_counts.tolist()
        ([1, 3, 4, 0, 2], [1, 3], [3, 2], [0, 3, 0, 2])
    """
    if not isinstance(model_ids, Tensor):
        raise ValueError(f"model_ids must be a tensor of slot ids, got {type(model_ids).__name__}")
    if model_ids.dim() != 1 or model_ids.dtype not in (
        torch.int64,
        torch.int32,
        torch.int16,
        torch.int8,
        torch.uint8,
    ):
        raise ValueError(
            f"model_ids must be a 1-D integer tensor [P], got shape {tuple(model_ids.shape)} "
            f"and dtype {model_ids.dtype}"
        )
    device = model_ids.device
    ids_t = torch.tensor(ids, dtype=torch.int64, device=device)
    lookup = torch.full((capacity + 1,), -1, dtype=torch.int64, device=device)
    lookup[ids_t] = torch.arange(len(ids), device=device)
    mids = model_ids.to(torch.int64)
    position = lookup[mids.clamp(-1, capacity)]  # -1 and capacity: the table's last entry, -1
    if bool((position < 0).any()):
        p = int(torch.nonzero(position < 0)[0, 0])
        raise ValueError(
            f"model_ids[{p}] = {int(mids[p])} is not one of the slots evaluated ({_short(ids)}): "
            "every point must name a live slot of ids (default: the bank's live slots)"
        )
    slot_order, slot_inverse = _grouping(mids, capacity)
    counts_all = torch.bincount(position, minlength=len(ids))
    reached = torch.nonzero(counts_all).flatten()
    return Packing(
        slots=ids_t[reached].tolist(),
        positions=reached,
        counts=counts_all[reached].cpu(),
        point_positions=position,
        slot_order=slot_order,
        slot_inverse=slot_inverse,
        slot_counts=torch.bincount(mids, minlength=capacity).cpu(),
    )


def _grouping(keys: Tensor, n_keys: int | None = None) -> tuple[Tensor, Tensor]:
    """``(order, inverse)``: the rows sorted by ``keys`` (int64 in ``[0, n_keys)``, by default
    up to the largest key; stable), and where each row went. On the CPU the engine's counting
    sort (O(rows + keys)), elsewhere, or without the engine, a stable ``argsort``: the same two
    tensors."""
    if keys.device.type == "cpu":
        kernel = fused_kernel()
        if kernel is not None and hasattr(kernel, "group_rows"):
            if n_keys is None:
                n_keys = int(keys.max()) + 1 if keys.numel() else 0
            order, inverse = kernel.group_rows(keys, n_keys)
            return order, inverse
    order = torch.argsort(keys, stable=True)
    inverse = torch.empty_like(order)
    inverse[order] = torch.arange(order.numel(), device=keys.device)
    return order, inverse


def pad_index(counts: Tensor, device: torch.device) -> tuple[Tensor, Tensor]:
    """``(index [K, max count], valid [P])`` for the padded layout of grouped rows: row ``t`` of
    model ``k`` is grouped row ``index[k, t]`` (its first row again past its count), and
    ``valid`` lists, in grouped order, where each real row lies in the flattened padding."""
    K, width = counts.numel(), int(counts.max())
    first = torch.cumsum(counts, 0) - counts
    t = torch.arange(width)
    index = first[:, None] + torch.where(t[None, :] < counts[:, None], t[None, :], 0)
    valid = torch.nonzero(t[None, :] < counts[:, None]).to(torch.int64)
    flat_valid = valid[:, 0] * width + valid[:, 1]
    assert flat_valid.numel() == int(counts.sum()) and index.shape == (K, width)
    return index.to(device), flat_valid.to(device)


def map_outputs(out: Any, fn: Any, what: str = "the model") -> Any:
    """Apply ``fn`` to a model's output: a tensor, or a tuple / list of tensors."""
    if isinstance(out, Tensor):
        return fn(out)
    if isinstance(out, (tuple, list)) and all(isinstance(o, Tensor) for o in out):
        return type(out)(fn(o) for o in out)
    raise ValueError(
        f"packed evaluation needs {what} to return a tensor or a tuple of tensors, got "
        f"{type(out).__name__}"
    )


def _short(ids: list[int]) -> str:
    return str(ids) if len(ids) <= 8 else f"{str(ids[:8])[:-1]}, …] ({len(ids)} slots)"
