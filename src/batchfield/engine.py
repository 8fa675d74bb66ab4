"""The fused CPU engine for stacked fields: any program of dense layers, many models at once.

A *program* is a list of :class:`Layer` s. Layer ``l`` reads the concatenation of its sources —
input pieces ``0 … P-1`` or the outputs ``P + j`` of earlier layers ``j`` — multiplies it by its
stacked weight ``[K, out, in]`` (:class:`torch.nn.Linear`'s layout), adds its bias ``[K, out]``
and applies its activation (identity, ReLU or sigmoid). Every :class:`~batchfield.nn.StackedMLP`
(any depth and widths, skip layers, a head) and :class:`~batchfield.nn.OccupancyColourMLP` (a trunk,
an occupancy head and a colour branch reading the trunk and extra features) is such a program, and
so is anything built from them with :class:`~batchfield.nn.Chain`: inside a
:class:`~batchfield.ModelBank` on the CPU their forward and backward run here, read from the
modules themselves (no positional parameter-order contract: :meth:`StackedMLP.program
<batchfield.nn.StackedMLP.program>` names the layers).

The engine is the C++ kernel of :mod:`batchfield.fused`: each model — and in the forward each block
of its rows — runs on one thread with its ``[N, width]`` matrices in that core's cache, every
product in the same register-tiled micro-kernel (AVX-512, float32; ``at::mm`` otherwise and in
float64). The backward reads the layer outputs saved by the forward, as autograd would.

The layer path runs instead — and the module says why once (:func:`engine_unavailable`) — on
CUDA, without a compiler (the kernel cannot be built), with ``BATCHFIELD_FUSED=0``, for
activations other than ReLU / identity (hidden) and identity / sigmoid (output), for dtypes other
than float32 / float64, and when the inputs require a gradient (points for an eikonal term, a trainable encoding: the layer path
supports double backward, the engine does not).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

__all__ = ["ACTIVATION_CODES", "Layer", "activation_code", "engine_unavailable", "run_program"]

log = logging.getLogger(__name__)

#: the activations the engine runs, by module type
ACTIVATION_CODES: dict[type, int] = {nn.Identity: 0, nn.ReLU: 1, nn.Sigmoid: 2}
_said: set[str] = set()


@dataclass(frozen=True)
class Layer:
    """One dense layer of a program.

    Attributes:
        weight: ``[K, out, in]`` stacked weights, ``in`` the total width of ``sources``.
        bias: ``[K, out]`` or ``None``.
        sources: what the layer reads, concatenated in this order: ``0 … P-1`` the program's input
            pieces, ``P + j`` the output of layer ``j < l``.
        activation: ``0`` identity, ``1`` ReLU, ``2`` sigmoid (:data:`ACTIVATION_CODES`).
    """

    weight: Tensor
    bias: Tensor | None
    sources: tuple[int, ...]
    activation: int


def activation_code(module: nn.Module) -> int | None:
    """The engine's code of an activation module, or ``None`` if it does not run it."""
    return ACTIVATION_CODES.get(type(module))


def engine_unavailable(inputs: Sequence[Tensor], layers: Sequence[Layer]) -> str | None:
    """Why a program cannot run in the engine (one line), or ``None`` when it can."""
    from .fused import fused_kernel, fused_kernel_error

    x = inputs[0]
    if x.device.type != "cpu":
        return f"inputs on {x.device} (the engine is CPU-only)"
    if x.dtype not in (torch.float32, torch.float64):
        return f"dtype {x.dtype} (the engine runs float32 and float64)"
    if any(t.requires_grad for t in inputs):
        return "the inputs require a gradient (the layer path supports double backward)"
    if torch._C._functorch.is_batchedtensor(x) or any(
        torch._C._functorch.is_batchedtensor(layer.weight) for layer in layers
    ):
        return "inside torch.vmap"
    if layers[0].weight.dim() != 3:
        return "parameters without a slot dimension (a single plain module)"
    if any(layer.activation not in (0, 1, 2) for layer in layers):
        return "an activation other than ReLU, identity or sigmoid"
    if not _fits(inputs, layers):
        return "the inputs do not fit the layers (the layer path names the mismatch)"
    kernel = fused_kernel()
    if kernel is None or not hasattr(kernel, "chain_forward"):
        return f"the fused kernel is unavailable ({fused_kernel_error() or 'not built'})"
    return None


def _fits(inputs: Sequence[Tensor], layers: Sequence[Layer]) -> bool:
    """Whether every input is ``[K, N, *]`` for the layers' ``K`` and every layer's sources add up
    to its weight's input width."""
    K = layers[0].weight.shape[0]
    lead = inputs[0].shape[:2]
    if any(x.dim() != 3 or x.shape[:2] != lead for x in inputs) or lead[0] != K:
        return False
    widths = [x.shape[-1] for x in inputs]
    for layer in layers:
        w = layer.weight
        if w.dim() != 3 or w.shape[0] != K or any(s >= len(widths) for s in layer.sources):
            return False
        if sum(widths[s] for s in layer.sources) != w.shape[2]:
            return False
        if layer.bias is not None and tuple(layer.bias.shape) != (K, w.shape[1]):
            return False
        widths.append(w.shape[1])
    return True


def say_once(owner: str, reason: str) -> None:
    """Log at INFO, once per module kind and reason, why the layer path runs."""
    key = f"{owner}: {reason}"
    if key not in _said:
        _said.add(key)
        log.info("%s runs on the layer path: %s", owner, reason)


class _Program(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, meta: tuple, *tensors: Tensor) -> tuple[Tensor, ...]:
        kernel, P, sources, acts, has_bias, outputs = meta
        L = len(sources)
        inputs = [t.contiguous() for t in tensors[:P]]
        weights = [t.contiguous() for t in tensors[P : P + L]]
        it = iter(tensors[P + L :])
        biases = [next(it).contiguous() if b else None for b in has_bias]
        outs = kernel.chain_forward(inputs, weights, biases, sources, acts)
        # the backward reads a layer's output only through its activation or as another layer's
        # source: the rest (an identity head) is not saved, so it may be modified in place
        read = {s - P for srcs in sources for s in srcs if s >= P}
        kept = [o if (j in read or acts[j] != 0) else o.new_empty(0) for j, o in enumerate(outs)]
        ctx.save_for_backward(*inputs, *weights, *[b for b in biases if b is not None], *kept)
        ctx.meta = meta
        ctx.set_materialize_grads(False)  # an unused output's gradient stays None (see backward)
        return tuple(outs[j] for j in outputs)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, *grads: Tensor | None) -> tuple:
        kernel, P, sources, acts, has_bias, outputs = ctx.meta
        L = len(sources)
        saved = ctx.saved_tensors
        inputs, weights = list(saved[:P]), list(saved[P : P + L])
        nb = sum(has_bias)
        it = iter(saved[P + L : P + L + nb])
        biases = [next(it) if b else None for b in has_bias]
        outs = list(saved[P + L + nb :])
        grad_outs: list[Tensor | None] = [None] * L
        for j, g in zip(outputs, grads):
            if g is not None:
                grad_outs[j] = g.contiguous() if grad_outs[j] is None else grad_outs[j] + g
        needs = ctx.needs_input_grad[1:]
        result = kernel.chain_backward(
            grad_outs, inputs, weights, biases, sources, acts, outs, list(needs[:P])
        )
        g_in, g_w, g_b = result[:P], result[P : P + L], result[P + L :]
        # layers that feed no output with a gradient get none (as autograd leaves .grad unset,
        # so torch.optim and ModelBank.step skip those parameters)
        live = {j for j, g in enumerate(grad_outs) if g is not None}
        for j in range(L - 1, -1, -1):
            if j in live:
                live.update(s - P for s in sources[j] if s >= P)
        reached = {s for j in live for s in sources[j] if s < P}
        out: list[Tensor | None] = [
            g if need and i in reached else None for i, (g, need) in enumerate(zip(g_in, needs[:P]))
        ]
        out += [
            g if need and j in live else None
            for j, (g, need) in enumerate(zip(g_w, needs[P : P + L]))
        ]
        flags = iter(needs[P + L :])
        out += [
            g if next(flags) and j in live else None
            for j, (g, b) in enumerate(zip(g_b, has_bias))
            if b
        ]
        return (None, *out)


def run_program(
    inputs: Sequence[Tensor], layers: Sequence[Layer], outputs: Sequence[int]
) -> tuple[Tensor, ...]:
    """Run a program in the engine (check :func:`engine_unavailable` first).

    Args:
        inputs: ``P`` input pieces ``[K, N, width_p]``.
        layers: the program.
        outputs: indices of the layers whose outputs to return.

    Returns:
        The outputs ``[K, N, out]`` of the layers in ``outputs``, differentiable with respect to
        the inputs, weights and biases (once: no double backward).

    Example (a two-layer MLP for 4 models, against the same arithmetic in torch):
        >>> K, N = 4, 100
        >>> x = torch.randn(K, N, 3)
        >>> w0, b0 = torch.randn(K, 16, 3), torch.randn(K, 16)
        >>> w1, b1 = torch.randn(K, 1, 16), torch.randn(K, 1)
        >>> program = [Layer(w0, b0, (0,), 1), Layer(w1, b1, (1,), 0)]
        >>> if engine_unavailable([x], program) is None:
        ...     (y,) = run_program([x], program, [1])
        ...     ref = torch.relu(x @ w0.transpose(1, 2) + b0[:, None]) @ w1.transpose(1, 2) + b1[:, None]
        ...     assert torch.allclose(y, ref, atol=1e-4)
    """
    from .fused import fused_kernel

    kernel = fused_kernel()
    P = len(inputs)
    meta = (
        kernel,
        P,
        [list(layer.sources) for layer in layers],
        [int(layer.activation) for layer in layers],
        [layer.bias is not None for layer in layers],
        list(outputs),
    )
    tensors = [*inputs, *(layer.weight for layer in layers)]
    tensors += [layer.bias for layer in layers if layer.bias is not None]
    return _Program.apply(meta, *tensors)
