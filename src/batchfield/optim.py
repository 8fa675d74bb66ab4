"""Batched Adam / AdamW over stacked parameters, with per-slot step counts and hyper-parameters.

:class:`BatchedAdamW` updates tensors whose first dimension is the slot dimension. Each slot behaves
exactly like one model with its own :class:`torch.optim.AdamW` (or :class:`torch.optim.Adam`): its
own step count (so its own bias correction), learning rate and weight decay. A step names the slots
that take part; every other slot keeps its parameters *and* moments bit-for-bit (no weight-decay
drift, no moment decay). The update mirrors the arithmetic of PyTorch's single-tensor Adam step
operation for operation, so a slot's trajectory matches ``torch.optim.AdamW`` to the last bit on the
same device and dtype (the property tests check this in float64 and float32).

The work per step is a handful of fused tensor operations per *parameter tensor* (on the CPU, two
fused passes in the engine with torch's own ``sqrt`` between them), never a loop over
models: the participating slots are a slice (no copies) when they are contiguous and a gather /
scatter otherwise.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Mapping, Sequence
from typing import Any, cast

import numpy as np
import torch
from torch import Tensor

from ._backend import fused_kernel
from .slots import SlotIds, as_slot_list, contiguous_window, per_slot_values

__all__ = ["BatchedAdam", "BatchedAdamW", "fused_adam"]

_STATE_VERSION = 1

log = logging.getLogger(__name__)


def _torch_update(
    params: list[Tensor],
    grads: list[Tensor],
    m: list[Tensor],
    v: list[Tensor],
    scalars: list[tuple[Tensor, ...]],
    beta1: float,
    beta2: float,
    eps: float,
    decoupled: bool,
) -> None:
    """The Adam(W) arithmetic of torch.optim's single-tensor step, in place, with per-slot factors
    ``(1 - lr·wd, -lr / (1 - beta1^t), sqrt(1 - beta2^t), wd)`` broadcast over each tensor."""
    if decoupled:
        torch._foreach_mul_(params, [f[0] for f in scalars])
    else:
        grads = [torch.addcmul(g, p, f[3]) for g, p, f in zip(grads, params, scalars)]
    torch._foreach_lerp_(m, grads, 1 - beta1)
    torch._foreach_mul_(v, beta2)
    torch._foreach_addcmul_(v, grads, grads, 1 - beta2)
    denom = torch._foreach_sqrt(v)
    torch._foreach_div_(denom, [f[2] for f in scalars])
    torch._foreach_add_(denom, eps)
    update = torch._foreach_mul(m, [f[1] for f in scalars])
    torch._foreach_div_(update, denom)
    torch._foreach_add_(params, update)


_fused_checked: dict[tuple, bool] = {}


def fused_adam(
    dtype: torch.dtype, betas: tuple[float, float], eps: float, decoupled: bool
) -> Any | None:
    """The engine kernel, if its fused Adam(W) passes are bit-identical to the operation-by-operation
    torch sequence for these settings on this machine; ``None`` otherwise (no kernel, ``BATCHFIELD_FUSED=0``, or a
    difference — then the torch sequence runs, and the reason is logged once).

    The check runs once per process and setting: random parameters, gradients (with zeros, tiny
    and huge values), moments and per-slot factors in tensors whose sizes leave every possible
    vector tail, updated both ways and compared bit for bit.
    """
    kernel = fused_kernel()
    if kernel is None or not hasattr(kernel, "adam_step"):
        return None
    key = (dtype, betas, eps, decoupled)
    if key not in _fused_checked:
        g = torch.Generator().manual_seed(0)
        # sizes that leave every vector tail, rows shorter and longer than the kernel's blocks,
        # and slot selections that are one span or not
        shapes = [(5, 37), (3, 16, 33), (4, 1), (2, 64, 64), (6, 129), (3, 7001)]
        ok = True
        for shape in shapes:
            cap = shape[0]
            for ids in (list(range(cap)), [i for i in range(cap) if i != 1] or [0]):
                n = len(ids)
                p = torch.randn(shape, generator=g, dtype=dtype)
                grad = torch.randn(shape, generator=g, dtype=dtype) * torch.logspace(
                    -8, 8, shape[-1], dtype=dtype
                )
                grad[0, ..., :3] = 0
                m = torch.randn(shape, generator=g, dtype=dtype) * 1e-2
                v = torch.rand(shape, generator=g, dtype=dtype) * 1e-3
                lr = torch.rand(n, generator=g, dtype=torch.float64) * 1e-2
                wd = torch.rand(n, generator=g, dtype=torch.float64) * 0.1
                t = torch.randint(1, 50, (n,), generator=g).double()
                factors = torch.stack(
                    [1 - lr * wd, -(lr / (1 - betas[0] ** t)), (1 - betas[1] ** t) ** 0.5, wd]
                ).to(dtype)
                index = torch.tensor(ids)
                ref = [x.clone() for x in (p, m, v)]
                rows = [x[index] for x in ref]
                scalars = [tuple(f.view((n,) + (1,) * (len(shape) - 1)) for f in factors)]
                _torch_update(
                    [rows[0]], [grad[index]], [rows[1]], [rows[2]], scalars, *betas, eps, decoupled
                )
                for x, r in zip(ref, rows):
                    x[index] = r
                kernel.adam_step(
                    [p], [grad], [m], [v], ids, factors.contiguous(), *betas, eps, decoupled
                )
                ok = ok and all(torch.equal(a, b) for a, b in zip(ref, (p, m, v)))
        _fused_checked[key] = ok
        if not ok:
            warnings.warn(
                "BatchedAdamW: the engine's one-pass Adam(W) is not bit-identical to torch's on "
                f"this machine ({dtype}, betas {betas}): the (slower) torch sequence runs",
                RuntimeWarning,
                stacklevel=3,
            )
    return kernel if _fused_checked[key] else None


class BatchedAdamW:
    """AdamW for stacked parameters: one independent optimiser per slot, updated together.

    Args:
        params: mapping from name to a leaf tensor ``[capacity, *shape]`` (all with the same leading
            ``capacity``); gradients are read from ``.grad``.
        lr: default learning rate of every slot.
        betas: ``(beta1, beta2)``, shared by all slots.
        eps: shared term added to the denominator.
        weight_decay: default weight decay of every slot (decoupled, as in AdamW).
        decoupled_weight_decay: ``True`` for AdamW; ``False`` adds ``weight_decay · param`` to the
            gradient instead (classic Adam with L2, see :class:`BatchedAdam`).

    Per-slot learning rates and weight decays live in :attr:`lr` and :attr:`weight_decay` (float64
    tensors ``[capacity]`` on the CPU) and are changed with :meth:`set_hparams`; step counts are kept
    per parameter tensor and slot in :attr:`steps` (``[num_params, capacity]``), as PyTorch keeps one
    step count per parameter.

    Example:
        >>> w = torch.zeros(3, 2, requires_grad=True)  # three models with two weights each
        >>> opt = BatchedAdamW({"w": w}, lr=0.1)
        >>> opt.set_hparams([2], lr=0.5)
        >>> w.sum().backward()
        >>> opt.step([0, 2])  # slot 1 does not take part: unchanged, moments stay zero
        [0, 2]
        >>> w.detach()
        tensor([[-0.1000, -0.1000],
                [ 0.0000,  0.0000],
                [-0.5000, -0.5000]])
        >>> opt.steps.tolist()
        [[1, 0, 1]]
    """

    def __init__(
        self,
        params: Mapping[str, Tensor],
        *,
        lr: float = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        weight_decay: float = 1e-2,
        decoupled_weight_decay: bool = True,
    ) -> None:
        if not params:
            raise ValueError("BatchedAdamW needs at least one parameter tensor")
        for name, p in params.items():
            if isinstance(p, Tensor) and p.dtype in (torch.float16, torch.bfloat16):
                raise ValueError(
                    f"BatchedAdamW: parameter {name!r} is {p.dtype}; the optimiser keeps its "
                    "moments in the parameters' dtype, and half-precision moments underflow and "
                    "overflow (finite gradients give NaN weights). Keep float32 parameters "
                    "(master weights) and cast a copy to half precision where you need one"
                )
        beta1, beta2 = (float(b) for b in betas)
        if not (0.0 <= beta1 < 1.0 and 0.0 <= beta2 < 1.0):
            raise ValueError(f"betas must lie in [0, 1), got {betas}")
        if not eps >= 0.0:
            raise ValueError(f"eps must be non-negative, got {eps}")
        self.betas = (beta1, beta2)
        self.eps = float(eps)
        self.decoupled_weight_decay = bool(decoupled_weight_decay)
        self.default_lr = float(per_slot_values(lr, 1, "lr")[0])
        self.default_weight_decay = float(per_slot_values(weight_decay, 1, "weight_decay")[0])
        self._bind(params)
        cap = self.capacity
        self.exp_avg = {
            k: torch.zeros_like(p, memory_format=torch.contiguous_format)
            for k, p in self.params.items()
        }
        self.exp_avg_sq = {
            k: torch.zeros_like(p, memory_format=torch.contiguous_format)
            for k, p in self.params.items()
        }
        self.steps = torch.zeros(len(self.params), cap, dtype=torch.int64)
        self.lr = torch.full((cap,), self.default_lr, dtype=torch.float64)
        self.weight_decay = torch.full((cap,), self.default_weight_decay, dtype=torch.float64)
        # bias-correction table, entry n = (1 - beta1**n, (1 - beta2**n) ** 0.5) computed with Python
        # floats exactly as torch.optim does, so per-slot corrections are bit-identical.
        self._bc = torch.zeros(1, 2, dtype=torch.float64)

    # ------------------------------------------------------------------ binding
    def _bind(self, params: Mapping[str, Tensor]) -> None:
        params = dict(params)
        caps = {k: p.shape[0] if p.dim() else None for k, p in params.items()}
        cap = next(iter(caps.values()))
        if cap is None or any(c != cap for c in caps.values()):
            raise ValueError(f"all parameters need the same leading slot dimension, got {caps}")
        ref = next(iter(params.values()))
        for k, p in params.items():
            if p.device != ref.device or p.dtype != ref.dtype:
                raise ValueError(
                    f"parameter {k!r} is {p.dtype} on {p.device}, but {next(iter(params))!r} is "
                    f"{ref.dtype} on {ref.device}: all parameters must share device and dtype"
                )
            if not p.dtype.is_floating_point:
                raise ValueError(f"parameter {k!r} has non-floating dtype {p.dtype}")
        self.params: dict[str, Tensor] = params
        self.names = list(params)
        self.capacity = int(cap)

    def rebind(self, params: Mapping[str, Tensor]) -> None:
        """Point the optimiser at new parameter tensors (after growth or a device move).

        The names must be the same. If the capacity grew, the new slots get zero moments, zero step
        counts and the default hyper-parameters; moments are moved to the parameters' device and dtype.
        """
        params = dict(params)
        if list(params) != self.names:
            raise ValueError(f"rebind: parameter names {list(params)} differ from {self.names}")
        old_cap = self.capacity
        self._bind(params)
        new_cap = self.capacity
        if new_cap < old_cap:
            raise ValueError(f"rebind: capacity cannot shrink ({old_cap} → {new_cap})")
        for state in (self.exp_avg, self.exp_avg_sq):
            for k, p in self.params.items():
                old = state[k].to(device=p.device, dtype=p.dtype)
                if new_cap != old_cap:
                    new = torch.zeros_like(p, memory_format=torch.contiguous_format)
                    new[:old_cap] = old
                    old = new
                state[k] = old
        extra = new_cap - old_cap
        if extra:
            self.steps = torch.cat(
                [self.steps, torch.zeros(len(self.names), extra, dtype=torch.int64)], 1
            )
            self.lr = torch.cat(
                [self.lr, torch.full((extra,), self.default_lr, dtype=torch.float64)]
            )
            self.weight_decay = torch.cat(
                [
                    self.weight_decay,
                    torch.full((extra,), self.default_weight_decay, dtype=torch.float64),
                ]
            )

    # ------------------------------------------------------------------ per-slot control
    def _ids(self, ids: SlotIds) -> list[int]:
        out = as_slot_list(ids)
        if out and not (0 <= min(out) and max(out) < self.capacity):
            bad = next(i for i in out if not 0 <= i < self.capacity)
            raise ValueError(f"slot id {bad} is out of range for capacity {self.capacity}")
        if len(set(out)) != len(out):
            raise ValueError(f"slot ids must be unique, got {out}")
        return out

    def set_hparams(
        self,
        ids: SlotIds,
        *,
        lr: float | Sequence[float] | Tensor | None = None,
        weight_decay: float | Sequence[float] | Tensor | None = None,
    ) -> None:
        """Set the learning rate and/or weight decay of some slots (one value or one per slot)."""
        ids = self._ids(ids)
        index = torch.tensor(ids, dtype=torch.long)
        if lr is not None:
            self.lr[index] = per_slot_values(lr, len(ids), "lr")
        if weight_decay is not None:
            self.weight_decay[index] = per_slot_values(weight_decay, len(ids), "weight_decay")

    def reset(self, ids: SlotIds) -> None:
        """Forget the moments and step counts of some slots (as a freshly created optimiser would)."""
        ids = self._ids(ids)
        if not ids:
            return
        with torch.no_grad():
            index = torch.tensor(ids, dtype=torch.long)
            for k, p in self.params.items():
                dev_index = index.to(p.device)
                self.exp_avg[k].index_fill_(0, dev_index, 0.0)
                self.exp_avg_sq[k].index_fill_(0, dev_index, 0.0)
            self.steps[:, index] = 0

    # ------------------------------------------------------------------ the update
    def _bias_corrections(self, steps: np.ndarray) -> np.ndarray:
        """``[n] int64`` step counts → ``[n, 2]`` (1 - b1**t, sqrt(1 - b2**t)) in float64."""
        top = int(steps.max()) if steps.size else 0
        if top >= self._bc.shape[0]:
            beta1, beta2 = self.betas
            start = self._bc.shape[0]
            stop = max(top + 1, 2 * start)
            rows = [(1 - beta1**n, (1 - beta2**n) ** 0.5) for n in range(start, stop)]
            self._bc = torch.cat([self._bc, torch.tensor(rows, dtype=torch.float64)])
        return self._bc.numpy()[steps]

    @torch.no_grad()
    def nonfinite(self, ids: SlotIds) -> list[int]:
        """The slots among ``ids`` whose gradient holds a NaN or an infinity (in any parameter).

        On the CPU with the engine built: one read-only pass over each slot's gradients in C++.
        Otherwise one sum per slot and parameter tensor on the device and a single read of the
        ``[len(ids)]`` flags on the host; only slots whose sum is not finite (a NaN or inf, or
        rarely an overflow of large finite values) are then checked element by element.
        """
        ids = self._ids(ids)
        grads = [p.grad for p in self.params.values() if p.grad is not None]
        if not ids or not grads:
            return []
        kernel = self._fused_kernel_for(grads)
        if kernel is not None:  # one read-only pass per slot in the engine: exact, no reduction
            flags = kernel.finite_slots(grads, ids)
            return [i for i, good in zip(ids, flags) if not good]
        window = contiguous_window(ids)
        if window is not None:
            rows = [g[window] for g in grads]
        else:
            index = torch.tensor(ids, device=grads[0].device)
            rows = [g.index_select(0, index) for g in grads]
        # a NaN or inf anywhere makes the slot's sum non-finite: one pass over each gradient ...
        total = torch.stack([r.reshape(len(ids), -1).sum(dim=1) for r in rows]).sum(dim=0)
        suspects = [j for j, good in enumerate(torch.isfinite(total).tolist()) if not good]
        if not suspects:
            return []
        # ... and (rarely) a sum of large finite values overflows: check those slots exactly
        pick = torch.tensor(suspects, device=grads[0].device)
        exact = torch.stack(
            [torch.isfinite(r.index_select(0, pick)).reshape(len(pick), -1).all(1) for r in rows]
        ).all(dim=0)
        return [ids[j] for j, good in zip(suspects, exact.tolist()) if not good]

    @torch.no_grad()
    def step(self, ids: SlotIds) -> list[int]:
        """Update the slots ``ids`` from the gradients in ``param.grad``; returns the slots
        updated (``ids``, or ``[]`` when no parameter has a gradient).

        Parameter tensors whose ``.grad`` is ``None`` are skipped (their step counts do not
        advance), exactly as ``torch.optim`` skips parameters without gradients. Every slot not in
        ``ids`` keeps its parameters, moments and step counts unchanged. Which slots *should* be
        updated (those with a gradient, finite) is the caller's choice: :meth:`ModelBank.step
        <batchfield.ModelBank.step>` makes it.
        """
        ids = self._ids(ids)
        if not ids:
            return []
        rows = [r for r, p in enumerate(self.params.values()) if p.grad is not None]
        if not rows:
            return []
        names = [self.names[r] for r in rows]
        for name in names:
            p = self.params[name]
            grad = cast(Tensor, p.grad)
            if grad.shape != p.shape:
                raise ValueError(
                    f"gradient of {name!r} has shape {tuple(grad.shape)}, expected {tuple(p.shape)}"
                )
        window = contiguous_window(ids)
        host_index = torch.tensor(ids, dtype=torch.long) if window is None else None
        device = self.params[names[0]].device
        dev_index = host_index.to(device) if host_index is not None else None

        # step counts: one indexed update for all parameters that take part
        cols: slice | Tensor = window if window is not None else host_index  # type: ignore[assignment]
        if len(rows) == len(self.names):
            self.steps[:, cols] += 1
            steps = self.steps[:, cols]
        else:
            row_index = torch.tensor(rows, dtype=torch.long)
            block = self.steps[row_index][:, cols] + 1
            self.steps[row_index.unsqueeze(1), torch.tensor(ids, dtype=torch.long)] = block
            steps = block
        # parameters with the same step-count pattern (usually all: one comparison says so)
        # share their per-slot factors
        counts = steps.numpy()
        groups: dict[bytes, list[int]] = {}
        if (counts == counts[0]).all():
            groups[b""] = list(range(len(rows)))
        else:
            for j in range(len(rows)):
                groups.setdefault(counts[j].tobytes(), []).append(j)
        lr = self.lr[cols]
        wd = self.weight_decay[cols]
        for members in groups.values():
            self._update(
                [names[j] for j in members],
                counts[members[0]],
                lr,
                wd,
                window,
                dev_index,
                device,
                ids,
            )
        return ids

    @staticmethod
    def _fused_kernel_for(grads: list[Tensor]) -> Any:
        """The engine, for a finite check of these gradients (contiguous CPU float32 / float64)."""
        g0 = grads[0]
        if g0.device.type != "cpu" or g0.dtype not in (torch.float32, torch.float64):
            return None
        if any(not g.is_contiguous() or g.dtype != g0.dtype for g in grads):
            return None
        kernel = fused_kernel()
        return kernel if kernel is not None and hasattr(kernel, "finite_slots") else None

    def _fused(self, names: list[str], dtype: torch.dtype, device: torch.device) -> Any:
        """The engine's one-pass Adam(W) when it applies here and is bit-identical to the torch
        sequence on this machine for these settings (checked once per process), else ``None``."""
        if device.type != "cpu" or dtype not in (torch.float32, torch.float64):
            return None
        tensors = [self.params[k] for k in names]
        if any(
            not (p.is_contiguous() and p.grad is not None and p.grad.is_contiguous())
            or p.grad.dtype != dtype
            for p in tensors
        ):
            return None
        return fused_adam(dtype, self.betas, self.eps, self.decoupled_weight_decay)

    def _update(
        self,
        names: list[str],
        steps: np.ndarray,
        lr: Tensor,
        wd: Tensor,
        window: slice | None,
        dev_index: Tensor | None,
        device: torch.device,
        ids: list[int],
    ) -> None:
        """The Adam(W) arithmetic of torch.optim's single-tensor step, on a group of parameters
        whose selected slots share step counts, with ``torch._foreach_*`` over the group."""
        beta1, beta2 = self.betas
        dtype = self.params[names[0]].dtype
        bc = self._bias_corrections(steps)
        # one host→device copy of all per-slot factors (float64 on the host: numpy's elementwise
        # arithmetic is the same IEEE arithmetic as torch's, at a fraction of the call cost)
        lr_h, wd_h = lr.numpy(), wd.numpy()
        host = np.stack([1 - lr_h * wd_h, -(lr_h / bc[:, 0]), bc[:, 1], wd_h])
        factors = torch.from_numpy(host).to(device=device, dtype=dtype)
        kernel = self._fused(names, dtype, device)
        if kernel is not None:  # one pass per slot and parameter, in place (bit-identical)
            kernel.adam_step(
                [self.params[k].data for k in names],
                [self.params[k].grad for k in names],
                [self.exp_avg[k] for k in names],
                [self.exp_avg_sq[k] for k in names],
                ids,
                factors.contiguous(),
                beta1,
                beta2,
                self.eps,
                self.decoupled_weight_decay,
            )
            return
        views: dict[int, tuple[Tensor, ...]] = {}

        def per_slot(p: Tensor) -> tuple[Tensor, ...]:
            if p.dim() not in views:
                shape = (factors.shape[1],) + (1,) * (p.dim() - 1)
                views[p.dim()] = tuple(f.view(shape) for f in factors)
            return views[p.dim()]

        full_grads = [cast(Tensor, self.params[k].grad) for k in names]
        if window is not None:
            params = [self.params[k].data[window] for k in names]
            grads = [g[window] for g in full_grads]
            m = [self.exp_avg[k][window] for k in names]
            v = [self.exp_avg_sq[k][window] for k in names]
        else:
            at = cast(Tensor, dev_index)  # (given whenever the slots are not one window)
            params = [self.params[k].data.index_select(0, at) for k in names]
            grads = [g.index_select(0, at) for g in full_grads]
            m = [self.exp_avg[k].index_select(0, at) for k in names]
            v = [self.exp_avg_sq[k].index_select(0, at) for k in names]
        scalars = [per_slot(p) for p in params]
        _torch_update(
            params, grads, m, v, scalars, beta1, beta2, self.eps, self.decoupled_weight_decay
        )

        if window is None:
            at = cast(Tensor, dev_index)
            for k, p, mk, vk in zip(names, params, m, v):
                self.params[k].data.index_copy_(0, at, p)
                self.exp_avg[k].index_copy_(0, at, mk)
                self.exp_avg_sq[k].index_copy_(0, at, vk)

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict:
        """Tensors and plain numbers only (safe for ``torch.load(weights_only=True)``)."""
        return {
            "version": _STATE_VERSION,
            "names": list(self.names),
            "exp_avg": {k: v.detach().clone() for k, v in self.exp_avg.items()},
            "exp_avg_sq": {k: v.detach().clone() for k, v in self.exp_avg_sq.items()},
            "steps": self.steps.clone(),
            "lr": self.lr.clone(),
            "weight_decay": self.weight_decay.clone(),
            "betas": list(self.betas),
            "eps": self.eps,
            "decoupled_weight_decay": self.decoupled_weight_decay,
            "default_lr": self.default_lr,
            "default_weight_decay": self.default_weight_decay,
        }

    def load_state_dict(self, state: Mapping) -> None:
        """Restore from :meth:`state_dict`; shapes must match the bound parameters.

        Raises:
            ValueError: naming the missing or mismatched entry.
        """
        try:
            version = state["version"]
            names = list(state["names"])
            exp_avg, exp_avg_sq = state["exp_avg"], state["exp_avg_sq"]
            steps, lr, wd = state["steps"], state["lr"], state["weight_decay"]
        except (KeyError, TypeError) as err:
            raise ValueError(f"optimiser state is missing entry {err}") from None
        if version != _STATE_VERSION:
            raise ValueError(
                f"optimiser state has version {version}, this batchfield reads {_STATE_VERSION}"
            )
        if names != self.names:
            raise ValueError(
                f"optimiser state is for parameters {names}, this optimiser has {self.names}"
            )
        for label, src in (("exp_avg", exp_avg), ("exp_avg_sq", exp_avg_sq)):
            for k, p in self.params.items():
                t = src.get(k)
                if not isinstance(t, Tensor) or t.shape != p.shape:
                    got = tuple(t.shape) if isinstance(t, Tensor) else t
                    raise ValueError(
                        f"optimiser state {label}[{k!r}] has shape {got}, expected {tuple(p.shape)}"
                    )
        cap = self.capacity
        for label, t, shape in (
            ("steps", steps, (len(names), cap)),
            ("lr", lr, (cap,)),
            ("weight_decay", wd, (cap,)),
        ):
            if not isinstance(t, Tensor) or tuple(t.shape) != shape:
                got = tuple(t.shape) if isinstance(t, Tensor) else t
                raise ValueError(f"optimiser state {label!r} has shape {got}, expected {shape}")
        for k, p in self.params.items():
            self.exp_avg[k] = exp_avg[k].to(device=p.device, dtype=p.dtype).clone()
            self.exp_avg_sq[k] = exp_avg_sq[k].to(device=p.device, dtype=p.dtype).clone()
        self.steps = steps.to(device="cpu", dtype=torch.int64).clone()
        self.lr = lr.to(device="cpu", dtype=torch.float64).clone()
        self.weight_decay = wd.to(device="cpu", dtype=torch.float64).clone()
        self.betas = (float(state["betas"][0]), float(state["betas"][1]))
        self.eps = float(state["eps"])
        self.decoupled_weight_decay = bool(state["decoupled_weight_decay"])
        self.default_lr = float(state["default_lr"])
        self.default_weight_decay = float(state["default_weight_decay"])
        self._bc = torch.zeros(1, 2, dtype=torch.float64)

    def state_bytes_per_slot(self) -> int:
        """Bytes of optimiser state per slot (two moments per parameter plus step counts)."""
        moments = sum(t[0].numel() * t.element_size() for t in self.exp_avg.values()) * 2
        return moments + len(self.names) * 8 + 16

    def __repr__(self) -> str:
        kind = "AdamW" if self.decoupled_weight_decay else "Adam"
        return (
            f"Batched{kind}(capacity={self.capacity}, params={len(self.names)}, betas={self.betas}, "
            f"eps={self.eps}, default_lr={self.default_lr}, default_weight_decay={self.default_weight_decay})"
        )


class BatchedAdam(BatchedAdamW):
    """:class:`BatchedAdamW` with classic (L2, coupled) weight decay, matching ``torch.optim.Adam``.

    Example:
        >>> w = torch.ones(2, 3, requires_grad=True)
        >>> opt = BatchedAdam({"w": w}, lr=0.1)
        >>> opt.weight_decay.tolist()  # torch.optim.Adam's default: no weight decay
        [0.0, 0.0]
    """

    def __init__(
        self,
        params: Mapping[str, Tensor],
        *,
        lr: float = 1e-3,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        weight_decay: float = 0.0,
    ) -> None:
        super().__init__(
            params,
            lr=lr,
            betas=betas,
            eps=eps,
            weight_decay=weight_decay,
            decoupled_weight_decay=False,
        )
