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
product in the same register-tiled micro-kernel (float32, AVX-512 or AVX2 + FMA; ``at::mm``
otherwise and in float64). The backward reads the layer outputs saved by the forward, as autograd would.

The layer path runs instead — and the module says why once (:func:`engine_unavailable`) — on
CUDA, without a compiler (the kernel cannot be built), with ``BATCHFIELD_FUSED=0``, for
activations other than ReLU / identity (hidden) and identity / sigmoid (output), for dtypes other
than float32 / float64, and when the inputs require a gradient (points for an eikonal term, a trainable encoding: the layer path
supports double backward, the engine does not).
"""

from __future__ import annotations

import dataclasses
import enum
import itertools
import logging
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from ._backend import fused_kernel, fused_kernel_error

__all__ = [
    "ACTIVATION_CODES",
    "Activation",
    "BufferPool",
    "EngineFallbackWarning",
    "FourierStage",
    "Layer",
    "activation_code",
    "buffer_pool",
    "engine_unavailable",
    "release_buffers",
    "run_program",
]

log = logging.getLogger(__name__)


class Activation(enum.IntEnum):
    """The activations the engine runs; their values are the codes the C++ side reads."""

    IDENTITY = 0
    RELU = 1
    SIGMOID = 2


#: the activations the engine runs, by module type
ACTIVATION_CODES: dict[type, Activation] = {
    nn.Identity: Activation.IDENTITY,
    nn.ReLU: Activation.RELU,
    nn.Sigmoid: Activation.SIGMOID,
}
_said: set[str] = set()


@dataclass(frozen=True)
class Layer:
    """One dense layer of a program.

    Attributes:
        weight: ``[K, out, in]`` stacked weights, ``in`` the total width of ``sources``.
        bias: ``[K, out]`` or ``None``.
        sources: what the layer reads, concatenated in this order: ``0 … P-1`` the program's input
            pieces, ``P + j`` the output of layer ``j < l``.
        activation: an :class:`Activation` (or its code: ``0`` identity, ``1`` ReLU, ``2``
            sigmoid; :data:`ACTIVATION_CODES` maps module types to them).
    """

    weight: Tensor
    bias: Tensor | None
    sources: tuple[int, ...]
    activation: int


@dataclass(frozen=True)
class FourierStage:
    """The first step of a program that computes its input pieces from points ``x [K, N, D]``.

    ``P0 = base_frequency · x Dᵀ`` with ``D = directions`` (``[nd, D]`` shared, or ``[K, nd, D]``
    one per model), and band ``l`` is ``sin(2^l P0)`` — followed by ``cos(2^l P0)`` when
    ``cosines`` — for ``l = 0 … groups[-1] - 1``. The program's input pieces are then: piece ``0``
    the points themselves, piece ``1 + g`` the bands ``groups[g] … groups[g + 1] - 1``, band after
    band, each band its ``nd`` sines then its ``nd`` cosines. :func:`frequency_encoding
    <batchfield.encoding.frequency_encoding>` is the stage with ``directions = I``, cosines and one
    group; :class:`~batchfield.encoding.IcosahedralEncoding` the stage with its 21 (trainable)
    axes, sines only, and two groups (the trunk's bands and the colour head's). The engine
    computes the stage in cache per chunk of rows (every band from its own exact phase
    ``2^l P0``: in float32 as accurate as ``torch.sin`` at every band), never stores it, and
    gives ``directions`` its gradient when it requires one.

    With ``variances`` — per-point variances ``[K, N, D]`` of the points, which are then the means
    of Gaussians with diagonal covariances — every band is damped as in mip-NeRF's integrated
    encoding (:func:`integrated_encoding <batchfield.encoding.integrated_encoding>`): band ``l``'s
    sines and cosines of direction ``d`` are multiplied by ``exp(-½ 4^l f_0² Σ_i d_i² v_i)``, the
    expected value of the sine and cosine of a Gaussian phase. The directions of such a stage get
    no gradient (the integrated encoding's are fixed).

    Attributes:
        directions: ``[nd, D]`` or ``[K, nd, D]``.
        base_frequency: ``f_0``; band ``l`` has frequency ``f_0 · 2^l``.
        groups: band boundaries, ``0 = groups[0] < … < groups[-1]`` (the number of bands).
        cosines: also the cosine of each band.
        variances: ``None``, or ``[K, N, D]`` variances of the points (the damped stage).
    """

    directions: Tensor
    base_frequency: float
    groups: tuple[int, ...]
    cosines: bool
    variances: Tensor | None = None

    def piece_widths(self, in_features: int) -> list[int]:
        """The widths of the pieces the stage hands the program, piece 0 (the points) first."""
        per_band = self.directions.shape[-2] * (2 if self.cosines else 1)
        return [in_features] + [per_band * (b - a) for a, b in zip(self.groups, self.groups[1:])]


def activation_code(module: nn.Module) -> Activation | None:
    """The engine's code of an activation module, or ``None`` if it does not run it."""
    return ACTIVATION_CODES.get(type(module))


Stages = FourierStage | Sequence[FourierStage] | None


def as_stages(stage: Stages) -> tuple[FourierStage, ...]:
    """``None``, one :class:`FourierStage` or several, as a tuple (one per program input)."""
    if stage is None:
        return ()
    if isinstance(stage, FourierStage):
        return (stage,)
    return tuple(stage)


def engine_unavailable(
    inputs: Sequence[Tensor],
    layers: Sequence[Layer],
    stage: Stages = None,
    counts: Tensor | None = None,
) -> str | None:
    """Why a program cannot run in the engine (one line), or ``None`` when it can.

    With stages (one :class:`FourierStage` per input), ``inputs`` are the points each stage
    encodes (the stages make the program's pieces). With ``counts`` (packed evaluation, see
    :func:`run_program`) the inputs are ``[rows, width]``."""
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
    if any(layer.activation not in tuple(Activation) for layer in layers):
        return "an activation other than ReLU, identity or sigmoid"
    if counts is not None and (
        counts.dtype != torch.int64 or counts.dim() != 1 or counts.device.type != "cpu"
    ):
        return "packed counts must be a CPU int64 tensor [K]"
    stages = as_stages(stage)
    if stages and len(stages) != len(inputs):
        return f"{len(stages)} stages for {len(inputs)} inputs (one stage per input)"
    for i, st in enumerate(stages):
        reason = _stage_unavailable([inputs[i]], layers, st, counts)
        if reason is not None:
            return reason if len(stages) == 1 else f"input {i}: {reason}"
    if not _fits(inputs, layers, stages, counts):
        return "the inputs do not fit the layers (the layer path names the mismatch)"
    kernel = fused_kernel()
    if kernel is None or not hasattr(kernel, "chain_forward"):
        return f"the fused kernel is unavailable ({fused_kernel_error() or 'not built'})"
    return None


def _stage_unavailable(
    inputs: Sequence[Tensor],
    layers: Sequence[Layer],
    stage: FourierStage,
    counts: Tensor | None = None,
) -> str | None:
    d = stage.directions
    if len(inputs) != 1 or inputs[0].dim() != (2 if counts is not None else 3):
        return "a stage reads one [K, N, D] (packed: [rows, D]) tensor of points"
    if d.dtype != inputs[0].dtype:
        return f"the stage's directions are {d.dtype}, the points {inputs[0].dtype}"
    if d.device != inputs[0].device or torch._C._functorch.is_batchedtensor(d):
        return "the stage's directions are not plain CPU tensors"
    if d.dim() not in (2, 3) or d.shape[-1] != inputs[0].shape[-1]:
        return f"the stage's directions {tuple(d.shape)} do not fit points {tuple(inputs[0].shape)}"
    if d.dim() == 3 and d.shape[0] != layers[0].weight.shape[0]:
        return "the stage holds directions for another number of models"
    g = stage.groups
    if len(g) < 2 or g[0] != 0 or any(b <= a for a, b in itertools.pairwise(g)):
        return f"the stage's band groups {g} do not increase from 0"
    v = stage.variances
    if v is not None:
        if v.shape != inputs[0].shape or v.dtype != inputs[0].dtype:
            return (
                f"the stage's variances {tuple(v.shape)} ({v.dtype}) do not match the points "
                f"{tuple(inputs[0].shape)} ({inputs[0].dtype})"
            )
        if v.device != inputs[0].device or torch._C._functorch.is_batchedtensor(v):
            return "the stage's variances are not a plain CPU tensor"
        if v.requires_grad:
            return "the variances require a gradient (the layer path supports it, the engine not)"
        if d.requires_grad:
            return "the directions of a damped stage require a gradient (the engine gives none)"
    return None


def _fits(
    inputs: Sequence[Tensor],
    layers: Sequence[Layer],
    stages: tuple[FourierStage, ...] = (),
    counts: Tensor | None = None,
) -> bool:
    """Whether every input is ``[K, N, *]`` (packed: ``[sum(counts), *]``) for the layers' ``K``
    and every layer's sources add up to its weight's input width."""
    K = layers[0].weight.shape[0]
    if counts is not None:
        rows = int(counts.sum()) if counts.numel() else 0
        if counts.shape != (K,) or any(x.dim() != 2 or x.shape[0] != rows for x in inputs):
            return False
    else:
        lead = inputs[0].shape[:2]
        if any(x.dim() != 3 or x.shape[:2] != lead for x in inputs) or lead[0] != K:
            return False
    widths = [x.shape[-1] for x in inputs]
    if stages:
        widths = [w for st, x in zip(stages, inputs) for w in st.piece_widths(x.shape[-1])]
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


@dataclass(frozen=True)
class BufferPool:
    """What the engine's pool of reused output buffers holds (:func:`buffer_pool`).

    The forward's layer outputs and the backward's gradients are allocated from this pool: a buffer
    is handed out again once nothing refers to it any more (no tensor, view or autograd graph), so
    a training loop does not allocate — and page-fault on — fresh memory on every step. The pool
    keeps at most ``capacity`` buffers, per process; when it is full, a new shape takes the place
    of the free buffer that has gone unused longest.
    """

    entries: int  #: buffers in the pool
    free: int  #: of those, buffers that nothing refers to (the next call may take them)
    bytes: int  #: memory the pool's buffers hold, free or not
    capacity: int  #: at most this many buffers are pooled


def buffer_pool() -> BufferPool | None:
    """The state of the engine's output-buffer pool, or ``None`` when the engine is not built.

    Example::

        >>> pool = buffer_pool()
        >>> pool is None or 0 <= pool.free <= pool.entries <= pool.capacity
        True
    """
    kernel = fused_kernel()
    if kernel is None or not hasattr(kernel, "pool_info"):
        return None
    entries, free, nbytes = kernel.pool_info()
    return BufferPool(int(entries), int(free), int(nbytes), int(kernel.pool_capacity()))


def release_buffers() -> int:
    """Frees the pooled output buffers that nothing refers to; returns how many bytes were freed.

    Buffers still in use (a live output, a graph not yet backpropagated) stay. Useful after a
    large evaluation in a long-lived process; the next call of the engine allocates again.
    Returns 0 when the engine is not built.
    """
    kernel = fused_kernel()
    if kernel is None or not hasattr(kernel, "release_pool"):
        return 0
    return int(kernel.release_pool())


class EngineFallbackWarning(RuntimeWarning):
    """A slower path runs instead of the engine (the layer path, or padding of packed points),
    and why. Given once per module kind and reason; filter it with
    ``warnings.filterwarnings("ignore", category=EngineFallbackWarning)`` where the fallback is
    expected (a GPU run, an eikonal term)."""


def say_once(owner: str, reason: str, what: str = "runs on the layer path") -> None:
    """Warn (:class:`EngineFallbackWarning`), once per module kind, fallback and reason, that a
    slower path runs and why."""
    key = f"{owner} {what}: {reason}"
    if key not in _said:
        _said.add(key)
        warnings.warn(key, EngineFallbackWarning, stacklevel=4)


@dataclass(frozen=True)
class _Call:
    """What one call of the engine is, besides its tensors (kept on the autograd context)."""

    kernel: Any
    pieces: int  #: P, the program's input tensors (with a stage: 1, the points)
    sources: list[list[int]]
    activations: list[int]
    has_bias: list[bool]
    returned: list[int]
    stages: tuple[FourierStage, ...]  #: the stages' settings (their tensors travel as tensors)
    counts: Tensor | None  #: packed evaluation: the rows of each model

    @property
    def layer_base(self) -> int:
        """The source number of layer 0's output: the pieces, then the layers."""
        return sum(len(st.groups) for st in self.stages) if self.stages else self.pieces

    def band_pieces(self, i: int) -> range:
        """The program pieces of stage ``i``'s bands (its points are the piece before)."""
        first = sum(len(st.groups) for st in self.stages[:i])
        return range(first + 1, first + len(self.stages[i].groups))

    def damped(self) -> list[bool]:
        return [st.variances is not None for st in self.stages]

    def stage_settings(self) -> dict[str, Any]:
        return {
            "base_frequency": [float(st.base_frequency) for st in self.stages],
            "groups": [list(st.groups) for st in self.stages],
            "cosines": [bool(st.cosines) for st in self.stages],
        }

    def forward(
        self,
        inputs: list[Tensor],
        weights: list[Tensor],
        biases: list[Tensor | None],
        dirs: list[Tensor],
        variances: list[Tensor | None],
        save: bool,
    ) -> list[Tensor]:
        """The kernel's forward of this call: every layer's output (those not kept: empty)."""
        return self.kernel.chain_forward(
            inputs=inputs,
            weights=weights,
            biases=biases,
            sources=self.sources,
            activations=self.activations,
            returned=self.returned,
            save=save,
            directions=dirs,
            variances=variances,
            counts=self.counts,
            **self.stage_settings(),
        )


def _expanded_directions(stage: FourierStage, K: int) -> Tensor:
    d = stage.directions
    return (d.expand(K, *d.shape) if d.dim() == 2 else d).contiguous()


class _Program(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, call: _Call, *tensors: Tensor) -> tuple[Tensor, ...]:
        P, L = call.pieces, len(call.sources)
        inputs = [t.contiguous() for t in tensors[:P]]
        weights = [t.contiguous() for t in tensors[P : P + L]]
        it = iter(tensors[P + L :])
        biases = [next(it).contiguous() if b else None for b in call.has_bias]
        dirs = [next(it) for _ in call.stages]  # [K, nd, D] each (expanded)
        variances = [next(it).contiguous() if d else None for d in call.damped()]
        outs = call.forward(inputs, weights, biases, dirs, variances, save=True)
        # the backward reads a layer's output only through its activation or as another layer's
        # source: the rest (an identity head) is not saved, so it may be modified in place
        base = call.layer_base
        read = {s - base for srcs in call.sources for s in srcs if s >= base}
        kept = [
            o if (j in read or call.activations[j] != 0) else o.new_empty(0)
            for j, o in enumerate(outs)
        ]
        stage_saved = [*dirs, *(v for v in variances if v is not None)]
        ctx.save_for_backward(
            *inputs, *weights, *[b for b in biases if b is not None], *stage_saved, *kept
        )
        ctx.call = call
        ctx.set_materialize_grads(False)  # an unused output's gradient stays None (see backward)
        return tuple(outs[j] for j in call.returned)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, *grads: Tensor | None) -> tuple:
        call: _Call = ctx.call
        P, L = call.pieces, len(call.sources)
        saved = ctx.saved_tensors
        inputs, weights = list(saved[:P]), list(saved[P : P + L])
        nb = sum(call.has_bias)
        it = iter(saved[P + L : P + L + nb])
        biases = [next(it) if b else None for b in call.has_bias]
        rest = list(saved[P + L + nb :])
        S = len(call.stages)
        dirs, rest = rest[:S], rest[S:]
        variances = [rest.pop(0) if d else None for d in call.damped()]
        outs = rest
        grad_outs: list[Tensor | None] = [None] * L
        for j, g in zip(call.returned, grads):
            if g is not None:
                have = grad_outs[j]
                grad_outs[j] = g.contiguous() if have is None else have + g
        needs = ctx.needs_input_grad[1:]
        need_dirs = [bool(needs[P + L + nb + i]) for i in range(S)]
        result = call.kernel.chain_backward(
            grad_outputs=grad_outs,
            inputs=inputs,
            weights=weights,
            biases=biases,
            sources=call.sources,
            activations=call.activations,
            outputs=outs,
            input_grad=list(needs[:P]),
            directions=dirs,
            need_directions=need_dirs,
            variances=variances,
            counts=call.counts,
            **call.stage_settings(),
        )
        g_in, g_w, g_b, g_dirs = (
            result[:P],
            result[P : P + L],
            result[P + L : P + 2 * L],
            result[P + 2 * L :],
        )
        # layers that feed no output with a gradient get none (as autograd leaves .grad unset,
        # so torch.optim and ModelBank.step skip those parameters)
        base = call.layer_base
        sources = call.sources
        live = {j for j, g in enumerate(grad_outs) if g is not None}
        for j in range(L - 1, -1, -1):
            if j in live:
                live.update(s - base for s in sources[j] if s >= base)
        reached = {s for j in live for s in sources[j] if s < base}
        out: list[Tensor | None] = [
            g if need and i in reached and not call.stages else None
            for i, (g, need) in enumerate(zip(g_in, needs[:P]))
        ]
        out += [
            g if need and j in live else None
            for j, (g, need) in enumerate(zip(g_w, needs[P : P + L]))
        ]
        flags = iter(needs[P + L :])
        out += [
            g if next(flags) and j in live else None
            for j, (g, b) in enumerate(zip(g_b, call.has_bias))
            if b
        ]
        for i in range(S):
            bands = call.band_pieces(i)
            out.append(g_dirs[i] if need_dirs[i] and any(s in bands for s in reached) else None)
        # the variances: no gradient (the engine refuses ones that need it)
        out += [None for d in call.damped() if d]
        return (None, *out)


def run_program(
    inputs: Sequence[Tensor],
    layers: Sequence[Layer],
    outputs: Sequence[int],
    stage: Stages = None,
    counts: Tensor | None = None,
) -> tuple[Tensor, ...]:
    """Run a program in the engine (check :func:`engine_unavailable` first).

    Args:
        inputs: ``P`` input pieces ``[K, N, width_p]`` — or, with stages, the points ``[K, N, D_i]``
            of each stage, from which the stages make the pieces. Packed (with ``counts``):
            ``[rows, width_p]``, model ``k``'s rows after those of models ``0 … k-1``.
        layers: the program.
        outputs: indices of the layers whose outputs to return.
        stage: an optional :class:`FourierStage` in front of the layers, or one per input (a
            NeRF-style field: the position's and the view direction's); the program's pieces are
            then the stages' pieces, stage after stage (packed: the variances are
            ``[rows, D]`` too).
        counts: packed evaluation — ``[K]`` int64, how many rows each model has (zeros allowed):
            every model runs on its own rows only, with no padding, forward and backward.

    Returns:
        The outputs ``[K, N, out]`` (packed: ``[rows, out]``) of the layers in ``outputs``,
        differentiable with respect to the inputs, weights, biases and the stage's directions
        (once: no double backward). When nothing requires a gradient (or grad mode is off), only
        the returned layers are stored: the others live in per-thread scratch one chunk of rows at
        a time.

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
        ...     counts = torch.tensor([3, 0, 5, 2])  # packed: 10 rows; model 1 gets none
        ...     rows = torch.randn(10, 3)
        ...     (yp,) = run_program([rows], program, [1], counts=counts)
        ...     model_2 = torch.relu(rows[3:8] @ w0[2].T + b0[2]) @ w1[2].T + b1[2]
        ...     assert torch.allclose(yp[3:8], model_2, atol=1e-4)
    """
    kernel = fused_kernel()
    K = layers[0].weight.shape[0]
    if counts is not None:
        counts = counts.to(torch.int64).contiguous()
    stages = as_stages(stage)
    dirs = [_expanded_directions(st, K) for st in stages]
    variances = [None if st.variances is None else st.variances.contiguous() for st in stages]
    call = _Call(
        kernel=kernel,
        pieces=len(inputs),
        sources=[list(layer.sources) for layer in layers],
        activations=[int(layer.activation) for layer in layers],
        has_bias=[layer.bias is not None for layer in layers],
        returned=list(outputs),
        stages=tuple(dataclasses.replace(st, directions=d) for st, d in zip(stages, dirs)),
        counts=counts,
    )
    tensors = [*inputs, *(layer.weight for layer in layers)]
    tensors += [layer.bias for layer in layers if layer.bias is not None]
    tensors += [st.directions for st in stages]
    if not (torch.is_grad_enabled() and any(t.requires_grad for t in tensors)):
        outs = call.forward(
            [t.contiguous() for t in inputs],
            [layer.weight.contiguous() for layer in layers],
            [None if layer.bias is None else layer.bias.contiguous() for layer in layers],
            dirs,
            variances,
            save=False,
        )
        return tuple(outs[j] for j in outputs)
    if stages:  # the expanded [K, nd, D] views: their gradients flow back to the sources
        tensors[len(tensors) - len(stages) :] = dirs
        tensors += [v for v in variances if v is not None]
    return _Program.apply(call, *tensors)
