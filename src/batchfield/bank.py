"""A bank of same-architecture models in stacked slots, trained together with per-slot optimisers.

:class:`ModelBank` keeps every parameter of every model as one stacked tensor ``[capacity, *shape]``
(exposed as a :class:`tensordict.TensorDict` with batch size ``[capacity]``), a
:class:`~batchfield.slots.SlotTable` of live / frozen slots and a
:class:`~batchfield.optim.BatchedAdamW` with per-slot state. Adding a model writes one fresh row
(capacity grows geometrically, so adds are amortised O(1) in the number of models); removing one
frees its row for reuse; neither touches the other models' weights or optimiser state.

Two evaluation paths share all of that bookkeeping:

* **stacked** (fast): the factory returns a :class:`~batchfield.nn.StackedModule`; its forward
  runs once on the selected slots' stacked parameters via :func:`torch.func.functional_call`
  (batched matmuls, no ``vmap``);
* **vmap** (generic): any :class:`torch.nn.Module`, evaluated with
  :func:`torch.func.functional_call` under :func:`torch.vmap` over the slot dimension.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import threading
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any, Literal

import torch
from tensordict import TensorDict
from torch import Tensor, nn

from .engine import say_once
from .nn import StackedModule
from .optim import BatchedAdamW
from .packed import PackedUnavailable, map_outputs, pack, pad_index
from .slots import SlotIds, SlotTable, contiguous_window, per_slot_values

__all__ = ["ModelBank"]

_STATE_VERSION = 1


def _could_be_stacked(template: nn.Module) -> str | None:
    """Why a model that is not a StackedModule, but is made of them, falls back to vmap."""
    if isinstance(template, StackedModule):
        return None
    children = list(template.children())
    if not children or not all(
        isinstance(c, StackedModule) or not any(True for _ in c.parameters()) for c in children
    ):
        return None
    return (
        f"the factory returns a {type(template).__name__} of batchfield stacked modules, which "
        "is not itself a StackedModule: the bank falls back to torch.vmap (slower). Build it as "
        "batchfield.nn.Chain(...) (or a StackedModule subclass) to take the stacked path"
    )


def _check_bank_dtype(dtype: torch.dtype, where: str) -> None:
    """A bank holds float32 or float64: its weights *and* its AdamW moments live in that dtype,
    and half-precision moments underflow and overflow (finite gradients give NaN weights)."""
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"{where}: dtype must be a floating dtype, got {dtype}")
    if dtype in (torch.float16, torch.bfloat16):
        raise ValueError(
            f"{where}: {dtype} banks are not supported — the bank's weights are also AdamW's "
            "master weights and its moments, which need float32 (in half precision finite "
            "gradients give NaN weights). Keep the bank in torch.float32 and give it float32 "
            "inputs; cast its outputs to half precision afterwards if you need them so"
        )


def _refuse_autocast(device: torch.device) -> None:
    """torch.autocast would run the layer path's products in half precision but not the
    engine's, and never the optimiser's: refused, rather than honoured on some paths only."""
    for kind in {device.type, "cpu"}:
        try:
            on = torch.is_autocast_enabled(kind)
        except (TypeError, RuntimeError):  # a device type autocast does not know
            on = False
        if on:
            raise RuntimeError(
                f"ModelBank called inside torch.autocast({kind!r}): a bank computes in its own "
                "dtype (float32 or float64) on every path. Call it outside the autocast region, "
                f"or inside `with torch.autocast({kind!r}, enabled=False):`"
            )


def _per_model_keyword(value: Any, models: int) -> bool:
    """Whether a keyword argument is one value per model for the vmap backend: a tensor of at
    least two dimensions, ``[models, *]`` (a shared ``[3]`` centre stays shared)."""
    return isinstance(value, Tensor) and value.dim() >= 2 and value.shape[0] == models


def _forward_gradient_to(new: Tensor) -> Callable[[Tensor], None]:
    """A hook for a parameter stack that growth replaced by ``new``: the gradient a later
    backward accumulates into the old stack is added to ``new``'s first rows, and the old one
    dropped."""

    def hook(old: Tensor) -> None:
        if old.grad is None:
            return
        with torch.no_grad():
            if new.grad is None:
                new.grad = torch.zeros_like(new)
            new.grad[: old.shape[0]] += old.grad
        old.grad = None

    return hook


def _tensor_keywords(kwargs: Mapping[str, Any]) -> set[str]:
    """The keyword tensors of a packed call: all of them are per slot."""
    return {k for k, v in kwargs.items() if isinstance(v, Tensor)}


def _views(*tensors: Tensor) -> tuple[Tensor, ...]:
    return tuple(t.view_as(t) for t in tensors)


class _Reached(torch.autograd.Function):
    """Identity on the selected parameters; its backward, run once when a backward pass reaches
    any of them, calls ``mark`` and passes the gradients through unchanged."""

    @staticmethod
    def forward(ctx: Any, mark: Callable[[], None], *params: Tensor) -> tuple[Tensor, ...]:
        ctx.mark = mark
        ctx.set_materialize_grads(False)
        return _views(*params)

    @staticmethod
    def backward(ctx: Any, *grads: Tensor | None) -> tuple[Tensor | None, ...]:
        if any(g is not None for g in grads):
            ctx.mark()
        return (None, *grads)


def _serialised(method: Callable) -> Callable:
    """Run a :class:`ModelBank` method holding the bank's lock (see "Threads" in its docstring)."""

    @functools.wraps(method)
    def locked(self: ModelBank, *args: Any, **kwargs: Any) -> Any:
        with self._mutex:
            return method(self, *args, **kwargs)

    return locked


class ModelBank:
    """Many models of one architecture in stacked slots, with per-slot AdamW state.

    Args:
        factory: zero-argument callable returning one freshly initialised model (an
            :class:`torch.nn.Module`). It is called once to build the bank's template and then
            once per added model, inside the bank's own random stream (the global one is left
            alone): with ``seed=s``, the ``n``-th model added starts exactly as the ``(n+1)``-th
            ``factory()`` call after ``torch.manual_seed(s)`` (the first call built the template)
            — e.g. slot 0 of a fresh bank equals ``torch.manual_seed(s); factory(); factory()``.
        capacity: initial number of slots. When an :meth:`add` needs more, the capacity grows to
            ``max(2 × capacity, live + n)``: doubling, or exactly enough for a large add.
        lr: default learning rate of new slots.
        weight_decay: default weight decay of new slots; ``None`` (default) takes the torch
            optimiser's default: 0.01 for ``"adamw"`` (as :class:`torch.optim.AdamW` and
            :class:`~batchfield.optim.BatchedAdamW`), 0 for ``"adam"`` (as
            :class:`torch.optim.Adam`).
        betas, eps: shared Adam coefficients.
        optimizer: ``"adamw"`` (decoupled weight decay, like :class:`torch.optim.AdamW`) or
            ``"adam"`` (L2 weight decay, like :class:`torch.optim.Adam`).
        backend: ``"stacked"`` (the factory must return a :class:`~batchfield.nn.StackedModule`),
            ``"vmap"`` (any module), or ``"auto"`` (stacked when possible).
        device, dtype: where and in which floating dtype the stacked parameters live.
        seed: seed of the bank's random stream used for initialisation (``None``: drawn from
            the global generator).
        on_nonfinite: what :meth:`step` does with a slot whose gradient holds a NaN or an
            infinity: ``"skip"`` (default) leaves that slot's weights and optimiser state exactly
            as they were, updates the others, counts the skip in :attr:`skipped` and warns once per
            model; ``"raise"`` raises :class:`FloatingPointError` naming the slots, before any
            slot is updated.

    Threads:
        Every call that reads or changes the slots, the parameters or the optimiser state
        (``add``, ``remove``, ``grow``, ``freeze``, ``unfreeze``, ``set_hparams``, the forward,
        ``step``, ``zero_grad``, ``select``, ``export``, ``load``, ``to``, ``state_dict``,
        ``load_state_dict``) holds the bank's re-entrant lock, so calls from several threads are
        serialised: each sees the bank whole, as one call left it. A training step is several
        calls (forward, backward, ``step``): a thread that trains while others use the bank holds
        :attr:`lock` across them (``with bank.lock: ...``), or another thread's ``step`` or
        ``remove`` may change the weights under its open graph (torch then refuses the
        backward). An ``add`` that grows the bank between a forward and its backward keeps that
        graph's gradients flowing to the right slots. A copy (:func:`copy.deepcopy`, pickling)
        gets a lock of its own.

    Shapes:
        ``bank(*inputs, ids=ids)``: every input is ``[len(ids), *]`` (slot dimension first, in the
        order of ``ids``); the outputs have the same leading dimension. ``ids=None`` selects all
        live slots in ascending order (:attr:`live_ids`).

    Example:
        >>> from batchfield.nn import StackedMLP
        >>> bank = ModelBank(lambda: StackedMLP(3, 16, num_layers=2, out_features=1), capacity=2, seed=0)
        >>> ids = bank.add(3, lr=[1e-3, 1e-3, 1e-2])  # capacity grows to 4
        >>> ids, bank.capacity
        ([0, 1, 2], 4)
        >>> x = torch.randn(3, 100, 3)  # 100 points for each of the three models
        >>> loss = bank(x).square().mean()
        >>> loss.backward()
        >>> bank.step()  # AdamW on the slots that were evaluated; returns them
        [0, 1, 2]
        >>> bank.last_skipped  # none had a NaN / inf gradient
        []
        >>> bank.zero_grad()
        >>> bank.remove([1])
        >>> bank(x[[0, 2]], ids=[0, 2]).shape
        torch.Size([2, 100, 1])
        >>> plain = bank.export(2)  # a plain nn.Module with identical outputs
        >>> torch.allclose(plain(x[2]), bank(x[2:3], ids=[2])[0], atol=1e-6)
        True
    """

    def __init__(
        self,
        factory: Callable[[], nn.Module],
        capacity: int = 8,
        *,
        lr: float = 1e-3,
        weight_decay: float | None = None,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        optimizer: Literal["adamw", "adam"] = "adamw",
        backend: Literal["auto", "stacked", "vmap"] = "auto",
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        seed: int | None = None,
        on_nonfinite: Literal["skip", "raise"] = "skip",
    ) -> None:
        if isinstance(factory, nn.Module) or not callable(factory):
            raise ValueError(
                "ModelBank needs a factory that returns a fresh model, e.g. "
                "ModelBank(lambda: StackedMLP(3, 32, 4, 1)); got "
                f"{type(factory).__name__}"
            )
        _check_bank_dtype(dtype, "ModelBank(dtype=...)")
        if optimizer not in ("adamw", "adam"):
            raise ValueError(f"optimizer must be 'adamw' or 'adam', got {optimizer!r}")
        if on_nonfinite not in ("skip", "raise"):
            raise ValueError(f"on_nonfinite must be 'skip' or 'raise', got {on_nonfinite!r}")
        self.on_nonfinite = on_nonfinite
        if weight_decay is None:
            weight_decay = 0.01 if optimizer == "adamw" else 0.0
        self.factory = factory
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype = dtype
        self._generator = torch.Generator(device="cpu")
        if seed is None:
            seed = int(torch.randint(0, 2**62, (1,)).item())
        self._generator.manual_seed(seed)

        template = self._make_model()
        if not isinstance(template, nn.Module):
            raise ValueError(f"factory must return an nn.Module, got {type(template).__name__}")
        names = [name for name, _ in template.named_parameters()]
        if not names:
            raise ValueError(f"the factory's {type(template).__name__} has no parameters")
        if backend == "auto":
            backend = "stacked" if isinstance(template, StackedModule) else "vmap"
            reason = _could_be_stacked(template)
            if reason is not None:
                warnings.warn(reason, stacklevel=2)
        if backend == "stacked" and not isinstance(template, StackedModule):
            raise ValueError(
                f"backend='stacked' needs a batchfield.nn.StackedModule, got {type(template).__name__}; "
                "use backend='vmap' for arbitrary modules"
            )
        if backend not in ("stacked", "vmap"):
            raise ValueError(f"backend must be 'auto', 'stacked' or 'vmap', got {backend!r}")
        #: ``"stacked"`` (one batched call) or ``"vmap"`` (functional_call under torch.vmap).
        self.backend: str = backend
        # The template only provides structure and buffers; its parameters are swapped per call.
        self._template = template.to(device=self.device, dtype=dtype)
        self._template.requires_grad_(False)
        self._shapes = {name: tuple(p.shape) for name, p in template.named_parameters()}
        self._index_parameters()

        self.slots = SlotTable(capacity)
        self._params: dict[str, Tensor] = {
            name: torch.zeros(
                (capacity, *shape), device=self.device, dtype=dtype, requires_grad=True
            )
            for name, shape in self._shapes.items()
        }
        self.optimizer = BatchedAdamW(
            self._params,
            lr=lr,
            betas=betas,
            eps=eps,
            weight_decay=weight_decay,
            decoupled_weight_decay=optimizer == "adamw",
        )
        self._touched: set[int] = set()
        self._mutex = threading.RLock()
        #: live slot -> how many of its steps were skipped for a non-finite gradient.
        self.skipped: dict[int, int] = {}
        #: the slots the last :meth:`step` skipped for a non-finite gradient.
        self.last_skipped: list[int] = []

    # ------------------------------------------------------------------ structure
    def _index_parameters(self) -> None:
        """(module, attribute, dotted name) of every template parameter, for :meth:`_swapped`."""
        self._param_slots: list[tuple[nn.Module, str, str]] = []
        for prefix, module in self._template.named_modules():
            for name in module._parameters:
                if module._parameters[name] is not None:
                    key = f"{prefix}.{name}" if prefix else name
                    self._param_slots.append((module, name, key))
        if sorted(k for _, _, k in self._param_slots) != sorted(self._shapes):
            raise ValueError(
                "the model shares (ties) parameters between modules, which banks do not support"
            )

    def _make_model(self) -> nn.Module:
        """Call the factory inside the bank's own random stream (CPU generator)."""
        with torch.random.fork_rng(devices=[]):
            torch.random.set_rng_state(self._generator.get_state())
            model = self.factory()
            self._generator.set_state(torch.random.get_rng_state())
        return model

    @property
    def lock(self) -> contextlib.AbstractContextManager[Any]:
        """The bank's re-entrant lock, which every call holds (see "Threads" above): hold it to
        make several calls one unit, e.g. a forward, its backward and the step."""
        return self._mutex

    @property
    def capacity(self) -> int:
        """Number of slots (live or free)."""
        return self.slots.capacity

    @property
    def live_ids(self) -> list[int]:
        """Live slot ids, ascending: the order used when ``ids=None``."""
        return self.slots.live_ids

    @property
    def num_live(self) -> int:
        """Number of live models."""
        return self.slots.num_live

    def __len__(self) -> int:
        return self.slots.num_live

    @property
    def parameter_shapes(self) -> dict[str, tuple[int, ...]]:
        """Per-model parameter shapes by (dotted) name."""
        return dict(self._shapes)

    @property
    def params(self) -> TensorDict:
        """All stacked parameters as a :class:`~tensordict.TensorDict` with batch size ``[capacity]``.

        ``bank.params[i]`` is model ``i`` with the same keys as
        ``TensorDict.from_module(bank.export(i))``. The tensors share storage with the bank (they are
        detached aliases): reading is free, writing under ``torch.no_grad()`` changes the weights
        (but not the optimiser state; use :meth:`load` to import a model properly).
        """
        flat = {name: p.detach() for name, p in self._params.items()}
        return TensorDict(flat, batch_size=[self.capacity], device=self.device).unflatten_keys(".")

    @property
    def leaves(self) -> dict[str, Tensor]:
        """The stacked leaf tensors (``requires_grad=True``) by dotted name, e.g. for gradient clipping."""
        return dict(self._params)

    def parameters_per_model(self) -> int:
        """Number of trainable scalars in one model."""
        n = 0
        for shape in self._shapes.values():
            size = 1
            for s in shape:
                size *= s
            n += size
        return n

    def bytes_per_model(self) -> dict[str, int]:
        """Bytes one model takes: ``{"params": …, "optimizer": …, "total": …}``."""
        params = self.parameters_per_model() * torch.empty((), dtype=self.dtype).element_size()
        opt = self.optimizer.state_bytes_per_slot()
        return {"params": params, "optimizer": opt, "total": params + opt}

    # ------------------------------------------------------------------ slots
    @_serialised
    def grow(self, capacity: int) -> None:
        """Raise the capacity to ``capacity`` slots (existing models and their state are kept).

        Raises:
            ValueError: if ``capacity`` is below the current capacity.
        """
        old = self.capacity
        self.slots.grow(capacity)  # validates
        if capacity == old:
            return
        new_params: dict[str, Tensor] = {}
        with torch.no_grad():
            for name, p in self._params.items():
                q = torch.zeros((capacity, *p.shape[1:]), device=p.device, dtype=p.dtype)
                q[:old] = p
                q.requires_grad_(True)
                if p.grad is not None:
                    g = torch.zeros_like(q)
                    g[:old] = p.grad
                    q.grad = g
                    p.grad = None  # (what it held moved: a later backward adds only its own)
                new_params[name] = q
                # a graph built before the growth still ends in the old tensor: a backward
                # through it hands its gradient on to the same rows of the new one
                p.register_post_accumulate_grad_hook(_forward_gradient_to(q))
        self._params = new_params
        self.optimizer.rebind(new_params)

    @_serialised
    def add(
        self,
        n: int = 1,
        *,
        lr: float | Sequence[float] | Tensor | None = None,
        weight_decay: float | Sequence[float] | Tensor | None = None,
        init: Sequence[nn.Module] | TensorDict | None = None,
    ) -> list[int]:
        """Add ``n`` models and return their slot ids.

        Each new slot is freshly initialised (``factory()`` in the bank's random stream) or copied
        from ``init``, and gets fresh optimiser state; other slots are not touched. Freed slots are
        reused first (lowest id first); when too few are free the capacity grows to
        ``max(2 × capacity, live + n)``.

        Args:
            n: number of models to add.
            lr, weight_decay: per-slot hyper-parameters (one value or ``n`` values); default: the
                bank's defaults.
            init: optional ``n`` modules (same architecture) or a TensorDict with batch size ``[n]``
                (e.g. ``TensorDict.from_modules(*modules)``) giving the initial weights.

        Returns:
            The new slot ids.
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"n must be a non-negative int, got {n!r}")
        if init is not None:
            count = (
                len(init)
                if not isinstance(init, TensorDict)
                else (init.batch_size[0] if init.batch_dims else -1)
            )
            if count != n:
                raise ValueError(f"init holds {count} models but n={n}")
        lrs = per_slot_values(self.optimizer.default_lr if lr is None else lr, n, "lr")
        wds = per_slot_values(
            self.optimizer.default_weight_decay if weight_decay is None else weight_decay,
            n,
            "weight_decay",
        )
        if n == 0:
            return []
        free = self.capacity - self.num_live
        if n > free:
            self.grow(max(2 * self.capacity, self.num_live + n))
        weights = self._weights_for_new(n, init)
        ids = self.slots.allocate(n)
        self._write_slots(ids, weights)
        self._forget(ids)
        self.optimizer.reset(ids)
        self.optimizer.set_hparams(ids, lr=lrs, weight_decay=wds)
        return ids

    def _weights_for_new(
        self, n: int, init: Sequence[nn.Module] | TensorDict | None
    ) -> dict[str, Tensor]:
        if init is None:
            models = [self._make_model() for _ in range(n)]
            return self._stack_modules(models, "factory()")
        if isinstance(init, TensorDict):
            flat = init.flatten_keys(".")
            return self._check_flat(
                {k: flat.get(k) if k in flat.keys() else None for k in self._shapes}, n, "init"
            )
        return self._stack_modules(list(init), "init")

    def _stack_modules(self, models: list[nn.Module], label: str) -> dict[str, Tensor]:
        out: dict[str, list[Tensor]] = {k: [] for k in self._shapes}
        for j, m in enumerate(models):
            if not isinstance(m, nn.Module):
                raise ValueError(f"{label}[{j}] is a {type(m).__name__}, expected an nn.Module")
            got = dict(m.named_parameters())
            missing = [k for k in self._shapes if k not in got]
            extra = [k for k in got if k not in self._shapes]
            if missing or extra:
                raise ValueError(
                    f"{label}[{j}] does not match the bank's architecture: missing {missing}, unexpected {extra}"
                )
            for k, shape in self._shapes.items():
                if tuple(got[k].shape) != shape:
                    raise ValueError(
                        f"{label}[{j}] parameter {k!r} has shape {tuple(got[k].shape)}, expected {shape}"
                    )
                out[k].append(got[k].detach())
        return {k: torch.stack(v) for k, v in out.items()}

    def _check_flat(
        self, flat: Mapping[str, Tensor | None], n: int, label: str
    ) -> dict[str, Tensor]:
        out = {}
        for k, shape in self._shapes.items():
            t = flat.get(k)
            if t is None:
                raise ValueError(f"{label} has no entry {k!r}")
            if tuple(t.shape) != (n, *shape):
                raise ValueError(
                    f"{label}[{k!r}] has shape {tuple(t.shape)}, expected {(n, *shape)}"
                )
            out[k] = t
        return out

    @torch.no_grad()
    def _write_slots(self, ids: list[int], weights: Mapping[str, Tensor]) -> None:
        index = torch.tensor(ids, dtype=torch.long, device=self.device)
        for k, p in self._params.items():
            p.index_copy_(0, index, weights[k].to(device=self.device, dtype=self.dtype))
            if p.grad is not None:
                p.grad.index_fill_(0, index, 0.0)

    @_serialised
    def remove(self, ids: SlotIds) -> None:
        """Remove models; their slots are freed (and reused by later adds). Others are untouched."""
        ids = self.slots.check_live(ids)
        self.slots.release(ids)
        self._forget(ids)

    def _forget(self, ids: list[int]) -> None:
        """A slot whose model was replaced or removed has no gradient and no fault history."""
        self._touched.difference_update(ids)
        for i in ids:
            self.skipped.pop(i, None)

    @_serialised
    def freeze(self, ids: SlotIds) -> None:
        """Freeze models: they are still evaluated but :meth:`step` never updates them."""
        self.slots.set_frozen(self.slots.check_live(ids), True)

    @_serialised
    def unfreeze(self, ids: SlotIds) -> None:
        """Let frozen models train again (their optimiser state was kept while frozen)."""
        self.slots.set_frozen(self.slots.check_live(ids), False)

    def is_frozen(self, i: int) -> bool:
        """Whether live slot ``i`` is frozen."""
        return self.slots.is_frozen(i)

    @_serialised
    def set_hparams(
        self,
        ids: SlotIds,
        *,
        lr: float | Sequence[float] | Tensor | None = None,
        weight_decay: float | Sequence[float] | Tensor | None = None,
    ) -> None:
        """Change the learning rate and/or weight decay of live models (one value or one per id)."""
        ids = self.slots.check_live(ids)
        self.optimizer.set_hparams(ids, lr=lr, weight_decay=weight_decay)

    @_serialised
    def hparams(self, ids: SlotIds | None = None) -> dict[str, list[float]]:
        """Per-slot learning rate and weight decay of live models (all live ones by default)."""
        ids = self.live_ids if ids is None else self.slots.check_live(ids)
        index = torch.tensor(ids, dtype=torch.long)
        return {
            "lr": self.optimizer.lr[index].tolist(),
            "weight_decay": self.optimizer.weight_decay[index].tolist(),
        }

    # ------------------------------------------------------------------ evaluation
    def _resolve(self, ids: SlotIds | None) -> list[int]:
        if ids is None:
            return self.live_ids
        return self.slots.check_live(ids)

    @_serialised
    def optimizer_state(self, i: int) -> dict[str, dict[str, Tensor | int]]:
        """Slot ``i``'s AdamW state per parameter, as ``torch.optim`` keeps it per tensor:
        ``{name: {"step": int, "exp_avg": Tensor, "exp_avg_sq": Tensor}}`` (copies; the moments
        have the parameter's shape without the slot dimension). A parameter that never took part
        in a step has ``step == 0`` and zero moments (``torch.optim`` would have no entry yet).

        Example:
            >>> from batchfield.nn import StackedMLP
            >>> bank = ModelBank(lambda: StackedMLP(3, 4, 1, 1), seed=0)
            >>> i, = bank.add()
            >>> bank(torch.rand(1, 5, 3)).sum().backward(); bank.step()
            [0]
            >>> state = bank.optimizer_state(i)
            >>> state["head.weight"]["step"], tuple(state["head.weight"]["exp_avg"].shape)
            (1, (1, 4))
        """
        (i,) = self.slots.check_live([i], name="i")
        opt = self.optimizer
        return {
            name: {
                "step": int(opt.steps[row, i]),
                "exp_avg": opt.exp_avg[name][i].detach().clone(),
                "exp_avg_sq": opt.exp_avg_sq[name][i].detach().clone(),
            }
            for row, name in enumerate(opt.names)
        }

    @_serialised
    def select(self, ids: SlotIds | None = None) -> dict[str, Tensor]:
        """Stacked parameters of the given live slots, ``{name: [len(ids), *shape]}``, differentiable.

        Contiguous ids give views (no copy); others a gather whose gradient flows back into the
        bank's leaves.
        """
        return self._select(self._resolve(ids))

    def _whole(self, ids: list[int]) -> bool:
        """Whether ``ids`` are all the slots, in order."""
        return len(ids) == self.capacity and ids == list(range(self.capacity))

    def _select(self, ids: list[int]) -> dict[str, Tensor]:
        if self._whole(ids):
            # every slot: views of the whole stack, whose backward passes the gradient through (a
            # slice's backward would allocate a zero stack and copy the gradient into it)
            return dict(zip(self._params, _views(*self._params.values())))
        window = contiguous_window(ids)
        if window is not None:
            return {k: p[window] for k, p in self._params.items()}
        index = torch.tensor(ids, dtype=torch.long, device=self.device)
        return {k: p.index_select(0, index) for k, p in self._params.items()}

    def __call__(
        self,
        *inputs: Tensor,
        ids: SlotIds | None = None,
        model_ids: Tensor | None = None,
        **kwargs: Any,
    ) -> Any:
        return self.forward(*inputs, ids=ids, model_ids=model_ids, **kwargs)

    @_serialised
    def forward(
        self,
        *inputs: Tensor,
        ids: SlotIds | None = None,
        model_ids: Tensor | None = None,
        **kwargs: Any,
    ) -> Any:
        """Evaluate the selected live models; every input is ``[len(ids), *]``.

        Keyword arguments other than ``ids`` are passed to the model's forward. With the stacked
        backend they are passed unchanged (a stacked module reads ``[len(ids), *]`` keyword
        tensors as one per model, e.g. an encoding's ``centre=``); with the ``vmap`` backend
        keyword tensors of at least two dimensions whose first is ``len(ids)`` are mapped over
        with the inputs, one row per model, so that the same call means the same on both
        backends, and the others are passed unchanged. When gradients are enabled and a backward pass later reaches this call's
        parameters, the selected slots have a gradient and take part in the next :meth:`step`
        (a forward alone, or a backward that does not go through this call, does not count).

        With ``model_ids`` the call is **packed** (:mod:`batchfield.packed`):
        every input is ``[P, *]``, point ``p`` belongs to slot ``model_ids[p]``, in any order, any
        number of points per slot (zero included); keyword tensors are given per slot of ``ids``
        (default: the live slots, ascending), ``[len(ids), *]``, and gathered by id. The result is
        ``[P, *]`` in the input's order, and only the slots that received points take part in the
        next :meth:`step`.
        """
        _refuse_autocast(self.device)
        if model_ids is not None:
            return self._forward_packed(inputs, model_ids, ids, kwargs)
        ids = self._resolve(ids)
        if not ids:
            raise ValueError(
                "no slots selected: the bank has no live models" if ids == [] else "empty ids"
            )
        self._check_inputs(
            inputs, len(ids), "first (slot) dimension", "the number of selected models"
        )
        mapped = {k for k, v in kwargs.items() if _per_model_keyword(v, len(ids))}
        return self._evaluate(inputs, ids, kwargs, mapped)

    def _check_inputs(self, inputs: Sequence[Any], lead: int, what: str, meaning: str) -> None:
        for j, x in enumerate(inputs):
            if not isinstance(x, Tensor):
                raise ValueError(
                    f"input {j} is a {type(x).__name__}, expected a tensor (points routed to "
                    "models go in one [P, *] tensor with model_ids=[P] slot ids)"
                )
            if x.is_nested:
                raise ValueError(
                    f"input {j} is a nested tensor: give packed points as one [P, *] tensor "
                    "with model_ids=[P] slot ids instead"
                )
            if x.dim() < 1 or x.shape[0] != lead:
                raise ValueError(
                    f"input {j} has shape {tuple(x.shape)}: its {what} must be {lead}, {meaning}"
                )
            if x.device != self.device:
                raise ValueError(f"input {j} is on {x.device} but the bank lives on {self.device}")
            if x.is_floating_point() and x.dtype != self.dtype:
                raise ValueError(f"input {j} has dtype {x.dtype} but the bank holds {self.dtype}")

    def _parameters_for(self, ids: list[int]) -> dict[str, Tensor]:
        """The stacked parameters of ``ids``, through the node that marks them reached."""
        if torch.is_grad_enabled() and self._whole(ids):
            # every slot: the bank's leaves go straight into the marking node, whose outputs are
            # views of the whole stack (its backward passes the gradients through, where a
            # slice's would allocate a zero stack and copy the gradient into it)
            return self._record_gradients(self._params, ids)
        params = self._select(ids)
        if torch.is_grad_enabled() and any(p.requires_grad for p in params.values()):
            params = self._record_gradients(params, ids)
        return params

    def _evaluate(
        self, inputs: Sequence[Tensor], ids: list[int], kwargs: dict, mapped: set[str]
    ) -> Any:
        """The models ``ids`` on inputs ``[len(ids), *]``; the vmap backend maps over the
        keyword tensors named in ``mapped`` (one row per model) too."""
        params = self._parameters_for(ids)
        if self.backend == "stacked":
            with self._swapped(params):
                return self._template(*inputs, **kwargs)
        per_model = {k: v for k, v in kwargs.items() if k in mapped}
        fixed = {k: v for k, v in kwargs.items() if k not in mapped}

        def each(p: dict[str, Tensor], kw: dict[str, Tensor], *xs: Tensor) -> Any:
            return torch.func.functional_call(self._template, p, xs, {**fixed, **kw})

        return torch.vmap(each)(params, per_model, *inputs)

    def _forward_packed(
        self, inputs: Sequence[Tensor], model_ids: Tensor, ids: SlotIds | None, kwargs: dict
    ) -> Any:
        """``bank(*inputs, model_ids=…, ids=…, **kwargs)``: see :mod:`batchfield.packed`."""
        ids = self._resolve(ids)
        if not ids:
            raise ValueError(
                "no slots selected: the bank has no live models" if ids == [] else "empty ids"
            )
        if not inputs:
            raise ValueError("packed evaluation needs at least one input [P, *]")
        if not isinstance(model_ids, Tensor):
            raise ValueError(
                f"model_ids must be a tensor of slot ids, got {type(model_ids).__name__}"
            )
        P = int(model_ids.shape[0]) if model_ids.dim() == 1 else -1
        self._check_inputs(inputs, P, "first (point) dimension", "the length of model_ids")
        packing = pack(model_ids.to(self.device), ids, self.capacity)
        for name, value in kwargs.items():
            if isinstance(value, Tensor) and (value.dim() < 1 or value.shape[0] != len(ids)):
                raise ValueError(
                    f"keyword {name!r} has shape {tuple(value.shape)}: in a packed call keyword "
                    f"tensors are given per slot of ids, [{len(ids)}, *], and gathered by id"
                )
        if packing.points == 0:
            with torch.no_grad():  # empty outputs of the right shapes, from one padded row
                probe = [x.new_zeros((1, 1, *x.shape[1:])) for x in inputs]
                kw = {k: v[:1] if isinstance(v, Tensor) else v for k, v in kwargs.items()}
                out = self._evaluate(probe, ids[:1], kw, _tensor_keywords(kw))
            return map_outputs(out, lambda t: t.reshape(-1, *t.shape[2:])[:0])
        reason = self._packed_unavailable()
        if reason is None:
            # the engine takes the whole stack with a count per slot (zero for those without
            # points): no gather of the parameters, and only the reached slots are marked
            order = packing.slot_order
            grouped = [x.index_select(0, order) for x in inputs]
            where = packing.point_positions.index_select(0, order)
            point_kwargs = {
                k: v.index_select(0, where) if isinstance(v, Tensor) else v
                for k, v in kwargs.items()
            }
            params = self._params
            if torch.is_grad_enabled():
                params = self._record_gradients(self._params, packing.slots)
            try:
                with self._swapped(params):
                    out = self._template.packed_forward(  # type: ignore[operator]
                        packing.slot_counts, *grouped, **point_kwargs
                    )
                return map_outputs(out, lambda t: t.index_select(0, packing.slot_inverse))
            except PackedUnavailable as exc:
                reason = str(exc)
        say_once(type(self._template).__name__, reason, "pads packed points")
        slot_kwargs = {
            k: v.index_select(0, packing.positions) if isinstance(v, Tensor) else v
            for k, v in kwargs.items()
        }
        grouped = [x.index_select(0, packing.order) for x in inputs]
        index, valid = pad_index(packing.counts, self.device)
        padded = [x[index] for x in grouped]
        out = self._evaluate(padded, packing.slots, slot_kwargs, _tensor_keywords(slot_kwargs))
        out = map_outputs(out, lambda t: t.reshape(-1, *t.shape[2:]).index_select(0, valid))
        return map_outputs(out, lambda t: t.index_select(0, packing.inverse))

    def _packed_unavailable(self) -> str | None:
        """Why this bank's model cannot run packed points itself (``None`` if it can)."""
        if self.backend != "stacked":
            return "the vmap backend evaluates [K, N, *] batches"
        if not callable(getattr(self._template, "packed_forward", None)):
            return f"{type(self._template).__name__} has no packed_forward"
        return None

    def _record_gradients(self, params: Mapping[str, Tensor], ids: list[int]) -> dict[str, Tensor]:
        """``params`` through one autograd node that marks ``ids`` as having a gradient when a
        backward pass reaches it (as a plain module has ``.grad`` only after a backward through
        it, not after a forward): one node per call, not a hook per parameter."""
        touched = self._touched
        return dict(zip(params, _Reached.apply(lambda: touched.update(ids), *params.values())))

    @contextlib.contextmanager
    def _swapped(self, params: Mapping[str, Tensor]) -> Iterator[None]:
        """Put ``params`` in place of the template's parameters for one call.

        The same mechanism as :func:`torch.func.functional_call` without its per-call module
        traversal and checks (the bank knows its parameter slots): a few dict writes per call.
        """
        slots = self._param_slots
        saved = [module._parameters[name] for module, name, _ in slots]
        try:
            for module, name, key in slots:
                module._parameters[name] = params[key]  # type: ignore[assignment]
            yield
        finally:
            for (module, name, _), original in zip(slots, saved):
                module._parameters[name] = original

    # ------------------------------------------------------------------ training
    @_serialised
    def step(self, ids: SlotIds | None = None) -> list[int]:
        """One optimiser step; returns exactly the slots it updated, in ascending order.

        A slot is updated only if it has a gradient: it was evaluated with gradients enabled since
        the last :meth:`zero_grad` (and a backward pass produced ``.grad``), as ``torch.optim``
        updates only parameters whose ``.grad`` is set. Frozen slots are never updated. ``ids``
        (live slots) restricts the step to those of them that have a gradient; naming a slot that
        was not evaluated leaves it untouched.

        A slot whose gradient holds a NaN or an infinity is not updated either: its weights,
        moments and step counts stay bit for bit as they were (``on_nonfinite="skip"``; it is
        listed in :attr:`last_skipped`, counted in :attr:`skipped`, and the first skip of each model
        warns), or the whole step raises :class:`FloatingPointError` before anything changes
        (``on_nonfinite="raise"``). The check is one reduction per parameter on the device and one
        read of the per-slot flags.

        Raises:
            ValueError: if ``ids`` names a slot that is not live.
            FloatingPointError: ``on_nonfinite="raise"`` and some slot's gradient is not finite.
        """
        chosen = set(self._touched)
        if ids is not None:
            chosen &= set(self.slots.check_live(ids))
        candidates = sorted(chosen.intersection(self.slots.trainable_ids))
        self.last_skipped = []
        if not candidates:
            return []
        bad = self.optimizer.nonfinite(candidates)
        if bad:
            if self.on_nonfinite == "raise":
                raise FloatingPointError(
                    f"non-finite (NaN or inf) gradient in slots {bad}; no slot was updated"
                )
            for i in bad:
                if i not in self.skipped:
                    warnings.warn(
                        f"slot {i}: non-finite (NaN or inf) gradient, its update was skipped "
                        "(weights and optimiser state kept); later skips of this model are only "
                        "counted in ModelBank.skipped",
                        RuntimeWarning,
                        stacklevel=2,
                    )
                self.skipped[i] = self.skipped.get(i, 0) + 1
            self.last_skipped = bad
            candidates = [i for i in candidates if i not in set(bad)]
        return self.optimizer.step(candidates)

    @_serialised
    def zero_grad(self) -> None:
        """Drop all gradients (``set_to_none`` semantics) and forget which slots were evaluated."""
        for p in self._params.values():
            p.grad = None
        self._touched.clear()

    # ------------------------------------------------------------------ export / import
    @_serialised
    def export(self, i: int) -> nn.Module:
        """Model ``i`` as an independent plain :class:`torch.nn.Module` with the same outputs.

        The module is a fresh copy of the architecture (same class as ``factory()`` returns) whose
        parameters are copies of slot ``i``: training it does not affect the bank. Its outputs
        equal the bank's for slot ``i`` to floating-point rounding, not bit for bit: the bank
        computes all slots in one batched product (``baddbmm``, or the fused kernel), the plain
        module with ``addmm``, which may sum in another order (float32: ~1e-6 relative).
        """
        (i,) = self.slots.check_live([i], name="i")
        module = copy.deepcopy(self._template)
        with torch.no_grad():
            for name, p in module.named_parameters():
                p.copy_(self._params[name][i])
        module.requires_grad_(True)
        return module

    @_serialised
    def load(self, i: int, module: nn.Module | TensorDict, *, reset_optimizer: bool = True) -> None:
        """Overwrite model ``i`` with the weights of ``module`` (or a TensorDict of one model).

        Args:
            i: a live slot.
            module: a model of the bank's architecture, or ``TensorDict.from_module(model)``.
            reset_optimizer: forget slot ``i``'s moments and step counts (default), as a fresh
                optimiser for the imported model would start.

        Slot ``i``'s gradient is dropped: it takes no part in a :meth:`step` until it is evaluated
        again.
        """
        (i,) = self.slots.check_live([i], name="i")
        if isinstance(module, TensorDict):
            flat = module.flatten_keys(".")
            weights = self._check_flat(
                {k: (flat.get(k).unsqueeze(0) if k in flat.keys() else None) for k in self._shapes},
                1,
                "module",
            )
        else:
            weights = self._stack_modules([module], "module")
        self._write_slots([i], weights)
        self._forget([i])
        if reset_optimizer:
            self.optimizer.reset([i])

    # ------------------------------------------------------------------ devices
    @_serialised
    def to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> ModelBank:
        """Move (or cast) parameters, gradients and optimiser state; returns ``self``."""
        device = torch.device(device) if device is not None else self.device
        dtype = dtype or self.dtype
        _check_bank_dtype(dtype, "ModelBank.to(dtype=...)")
        new_params = {}
        with torch.no_grad():
            for k, p in self._params.items():
                q = p.detach().to(device=device, dtype=dtype).clone().requires_grad_(True)
                if p.grad is not None:
                    q.grad = p.grad.to(device=device, dtype=dtype)
                new_params[k] = q
        self._params = new_params
        self.device, self.dtype = device, dtype
        self._template = self._template.to(device=device, dtype=dtype)
        self._index_parameters()
        self.optimizer.rebind(new_params)
        return self

    # ------------------------------------------------------------------ state
    @_serialised
    def state_dict(self) -> dict:
        """Everything needed to continue training bit-for-bit: parameters, optimiser state, slot
        table and the bank's random stream. Tensors and plain Python values only."""
        return {
            "version": _STATE_VERSION,
            "backend": self.backend,
            "dtype": str(self.dtype).removeprefix("torch."),
            "shapes": {k: list(v) for k, v in self._shapes.items()},
            "params": {k: p.detach().clone() for k, p in self._params.items()},
            "optimizer": self.optimizer.state_dict(),
            "slots": self.slots.state_dict(),
            "rng": self._generator.get_state(),
            "skipped": dict(self.skipped),
        }

    @_serialised
    def load_state_dict(self, state: Mapping) -> None:
        """Restore from :meth:`state_dict` (the bank's factory must build the same architecture).

        Raises:
            ValueError: naming the missing or mismatched entry; the bank is unchanged on error.
        """
        if not isinstance(state, Mapping):
            raise ValueError(f"bank state must be a mapping, got {type(state).__name__}")
        missing = [
            k
            for k in ("version", "shapes", "params", "optimizer", "slots", "rng")
            if k not in state
        ]
        if missing:
            raise ValueError(f"bank state is missing entries {missing}")
        if state["version"] != _STATE_VERSION:
            raise ValueError(
                f"bank state has version {state['version']}, this batchfield reads {_STATE_VERSION}"
            )
        shapes = {k: tuple(v) for k, v in state["shapes"].items()}
        if shapes != self._shapes:
            names = sorted(
                k for k in set(shapes) | set(self._shapes) if shapes.get(k) != self._shapes.get(k)
            )
            both = "; ".join(
                f"{k}: saved {shapes.get(k, 'absent')}, this bank {self._shapes.get(k, 'absent')}"
                for k in names[:4]
            )
            more = f" (and {len(names) - 4} more)" if len(names) > 4 else ""
            raise ValueError(f"the saved architecture differs from this bank's: {both}{more}")
        slots = SlotTable(1)
        slots.load_state_dict(state["slots"])
        cap = slots.capacity
        params = state["params"]
        for k, shape in self._shapes.items():
            t = params.get(k) if isinstance(params, Mapping) else None
            if not isinstance(t, Tensor) or tuple(t.shape) != (cap, *shape):
                got = tuple(t.shape) if isinstance(t, Tensor) else t
                raise ValueError(f"saved parameter {k!r} has shape {got}, expected {(cap, *shape)}")
        rng = state["rng"]
        if not isinstance(rng, Tensor) or rng.dtype != torch.uint8:
            raise ValueError("saved random-stream state must be a uint8 tensor")
        new_params = {
            k: params[k].to(device=self.device, dtype=self.dtype).clone().requires_grad_(True)
            for k in self._shapes
        }
        optimizer = BatchedAdamW(new_params, lr=self.optimizer.default_lr)
        optimizer.load_state_dict(state["optimizer"])  # validates before anything is replaced
        self._generator.set_state(rng.clone())
        self.slots = slots
        self._params = new_params
        self.optimizer = optimizer
        self._touched.clear()
        skipped = state.get("skipped", {})  # (absent in files written before it was kept)
        self.skipped = {int(i): int(n) for i, n in skipped.items() if slots.is_live(int(i))}
        self.last_skipped = []

    def __getstate__(self) -> dict[str, Any]:
        with self._mutex:
            state = dict(self.__dict__)
        del state["_mutex"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._mutex = threading.RLock()

    def __repr__(self) -> str:
        return (
            f"ModelBank({type(self._template).__name__}, backend={self.backend!r}, live={self.num_live}, "
            f"capacity={self.capacity}, params_per_model={self.parameters_per_model()}, "
            f"device={self.device}, dtype={self.dtype})"
        )
