"""Slot bookkeeping: which of ``capacity`` slots are live, which are frozen, and the free list.

Everything per-model in batchfield carries a leading *slot* dimension of size ``capacity``.
:class:`SlotTable` is the one owner of the question "which rows of those tensors are models right
now": it hands out free slots (lowest id first, so live slots stay packed and the common "all live
slots" selection is a cheap slice), takes them back, grows the capacity geometrically and validates
slot ids given by users.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Sequence

import torch

__all__ = ["SlotIds", "SlotTable", "as_slot_list", "contiguous_window", "per_slot_values"]

#: Anything accepted where slot ids are expected: one int, a sequence of ints or a 1-D integer tensor.
SlotIds = int | Sequence[int] | torch.Tensor


def as_slot_list(ids: SlotIds, *, name: str = "ids") -> list[int]:
    """Convert user-given slot ids to a list of Python ints.

    Args:
        ids: one int, a sequence of ints, or a 0-/1-D integer tensor.
        name: argument name used in error messages.

    Returns:
        The ids as a list (order kept, duplicates kept: callers decide whether they are allowed).

    Raises:
        ValueError: for floats, booleans, tensors with more than one dimension or non-integer dtype.

    Example:
        >>> as_slot_list(torch.tensor([3, 1]))
        [3, 1]
        >>> as_slot_list(2)
        [2]
    """
    if isinstance(ids, torch.Tensor):
        if ids.dtype.is_floating_point or ids.dtype.is_complex or ids.dtype == torch.bool:
            raise ValueError(f"{name} must be an integer tensor, got dtype {ids.dtype}")
        if ids.dim() > 1:
            raise ValueError(f"{name} must be 0- or 1-dimensional, got shape {tuple(ids.shape)}")
        return [int(i) for i in ids.reshape(-1).tolist()]
    if isinstance(ids, bool):
        raise ValueError(f"{name} must be an int or a sequence of ints, got a bool")
    if isinstance(ids, int):
        return [ids]
    if type(ids) is list and all(type(i) is int for i in ids):
        return list(ids)  # (the common case, e.g. the library's own calls: nothing to convert)
    try:
        out = list(ids)
    except TypeError:
        raise ValueError(
            f"{name} must be an int or a sequence of ints, got {type(ids).__name__}"
        ) from None
    for i in out:
        if isinstance(i, bool) or not isinstance(i, int):
            if isinstance(i, torch.Tensor) and i.dim() == 0 and not i.dtype.is_floating_point:
                continue
            raise ValueError(f"{name} must contain ints, got {i!r}")
    return [int(i) for i in out]


def contiguous_window(ids: list[int]) -> slice | None:
    """``slice(a, b)`` when ``ids == [a, a+1, …, b-1]``, else ``None``.

    Contiguous selections index stacked tensors with views instead of gathers.

    Example:
        >>> contiguous_window([2, 3, 4]), contiguous_window([0, 2])
        (slice(2, 5, None), None)
    """
    if ids and ids == list(range(ids[0], ids[0] + len(ids))):
        return slice(ids[0], ids[0] + len(ids))
    return None


def per_slot_values(
    value: float | Sequence[float] | torch.Tensor, n: int, name: str
) -> torch.Tensor:
    """One non-negative float per slot: a number (broadcast), ``n`` numbers, or a tensor.

    Returns a float64 CPU tensor ``[n]``.

    Raises:
        ValueError: naming ``name`` for a wrong count or a negative / non-finite value.

    Example:
        >>> per_slot_values(0.1, 3, "lr").tolist()
        [0.1, 0.1, 0.1]
    """
    if isinstance(value, torch.Tensor):
        t = value.detach().to(device="cpu", dtype=torch.float64).reshape(-1)
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        t = torch.full((n,), float(value), dtype=torch.float64)
    else:
        try:
            t = torch.tensor([float(v) for v in value], dtype=torch.float64)  # type: ignore[union-attr]
        except (TypeError, ValueError):
            raise ValueError(
                f"{name} must be a number or a sequence of numbers, got {value!r}"
            ) from None
    if t.numel() == 1 and n != 1:
        t = t.expand(n).clone()
    if t.numel() != n:
        raise ValueError(f"{name}: got {t.numel()} values for {n} slots")
    if not torch.isfinite(t).all() or (t < 0).any():
        raise ValueError(f"{name} must be finite and non-negative, got {t.tolist()}")
    return t


class SlotTable:
    """Live/frozen flags and the free list of ``capacity`` model slots.

    Args:
        capacity: initial number of slots (at least 1).

    Example:
        >>> table = SlotTable(capacity=4)
        >>> table.allocate(3)
        [0, 1, 2]
        >>> table.release([1])
        >>> table.allocate(2)  # the freed slot is reused first
        [1, 3]
        >>> table.live_ids
        [0, 1, 2, 3]
        >>> table.capacity
        4
    """

    def __init__(self, capacity: int = 1) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"capacity must be a positive int, got {capacity!r}")
        self._capacity = capacity
        self._live = [False] * capacity
        self._frozen = [False] * capacity
        self._free = list(range(capacity))
        heapq.heapify(self._free)

    # ------------------------------------------------------------------ queries
    @property
    def capacity(self) -> int:
        """Number of slots, live or free."""
        return self._capacity

    @property
    def num_live(self) -> int:
        """Number of live slots."""
        return self._capacity - len(self._free)

    @property
    def live_ids(self) -> list[int]:
        """Live slot ids in ascending order."""
        return [i for i, alive in enumerate(self._live) if alive]

    @property
    def trainable_ids(self) -> list[int]:
        """Live, unfrozen slot ids in ascending order."""
        return [i for i in range(self._capacity) if self._live[i] and not self._frozen[i]]

    def is_live(self, i: int) -> bool:
        """Whether slot ``i`` holds a model."""
        return 0 <= i < self._capacity and self._live[i]

    def is_frozen(self, i: int) -> bool:
        """Whether live slot ``i`` is frozen (evaluated, never updated)."""
        return self.is_live(i) and self._frozen[i]

    def live_mask(self, device: torch.device | str | None = None) -> torch.Tensor:
        """Bool tensor ``[capacity]``, True where a slot is live."""
        return torch.tensor(self._live, dtype=torch.bool, device=device)

    def frozen_mask(self, device: torch.device | str | None = None) -> torch.Tensor:
        """Bool tensor ``[capacity]``, True where a live slot is frozen."""
        return torch.tensor(
            [a and f for a, f in zip(self._live, self._frozen)], dtype=torch.bool, device=device
        )

    def check_live(
        self, ids: SlotIds, *, name: str = "ids", allow_duplicates: bool = False
    ) -> list[int]:
        """Validate that ``ids`` name live slots and return them as a list.

        Raises:
            ValueError: naming the first id that is out of range, dead or repeated.
        """
        out = as_slot_list(ids, name=name)
        for i in out:
            if not 0 <= i < self._capacity:
                raise ValueError(
                    f"{name}: slot id {i} is out of range for capacity {self._capacity}"
                )
            if not self._live[i]:
                raise ValueError(f"{name}: slot {i} is not live (never added or already removed)")
        if not allow_duplicates and len(set(out)) != len(out):
            dup = next(i for i in out if out.count(i) > 1)
            raise ValueError(f"{name}: slot id {dup} appears more than once")
        return out

    # ------------------------------------------------------------------ changes
    def allocate(self, n: int = 1) -> list[int]:
        """Take ``n`` free slots (lowest ids first) and mark them live and unfrozen.

        Raises:
            ValueError: if fewer than ``n`` slots are free (call :meth:`grow` first).
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"n must be a non-negative int, got {n!r}")
        if n > len(self._free):
            raise ValueError(
                f"cannot allocate {n} slots: only {len(self._free)} of {self._capacity} are free"
            )
        ids = [heapq.heappop(self._free) for _ in range(n)]
        for i in ids:
            self._live[i] = True
            self._frozen[i] = False
        return ids

    def release(self, ids: Iterable[int]) -> None:
        """Mark live slots free again (they are reused by later :meth:`allocate` calls)."""
        ids = self.check_live(list(ids))
        for i in ids:
            self._live[i] = False
            self._frozen[i] = False
            heapq.heappush(self._free, i)

    def set_frozen(self, ids: Iterable[int], frozen: bool) -> None:
        """Freeze or unfreeze live slots."""
        for i in self.check_live(list(ids)):
            self._frozen[i] = frozen

    def grow(self, capacity: int) -> None:
        """Raise the capacity to ``capacity`` slots; the new slots are free.

        Raises:
            ValueError: if ``capacity`` is smaller than the current capacity.
        """
        if isinstance(capacity, bool) or not isinstance(capacity, int):
            raise ValueError(f"capacity must be an int, got {capacity!r}")
        if capacity < self._capacity:
            raise ValueError(
                f"cannot shrink capacity from {self._capacity} to {capacity}: remove models instead"
            )
        for i in range(self._capacity, capacity):
            heapq.heappush(self._free, i)
        self._live.extend([False] * (capacity - self._capacity))
        self._frozen.extend([False] * (capacity - self._capacity))
        self._capacity = capacity

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, list[bool] | int]:
        """Plain-Python state (ints and bools only) for checkpoints."""
        return {"capacity": self._capacity, "live": list(self._live), "frozen": list(self._frozen)}

    def load_state_dict(self, state: dict) -> None:
        """Restore from :meth:`state_dict`.

        Raises:
            ValueError: if the state is malformed.
        """
        try:
            capacity = int(state["capacity"])
            live = [bool(x) for x in state["live"]]
            frozen = [bool(x) for x in state["frozen"]]
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"malformed slot table state: {err}") from None
        if capacity < 1 or len(live) != capacity or len(frozen) != capacity:
            raise ValueError(
                f"malformed slot table state: capacity {capacity} but {len(live)} live flags "
                f"and {len(frozen)} frozen flags"
            )
        self._capacity = capacity
        self._live = live
        self._frozen = [f and a for f, a in zip(frozen, live)]
        self._free = [i for i in range(capacity) if not live[i]]
        heapq.heapify(self._free)

    def __repr__(self) -> str:
        return (
            f"SlotTable(capacity={self._capacity}, live={self.num_live}, "
            f"frozen={sum(self.is_frozen(i) for i in range(self._capacity))})"
        )
