"""The stacked module, the stacked linear layer, initialisations and activations, and the
helpers every stacked module runs its engine program through (dense and packed)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .._frames import normalize
from ..engine import (
    engine_unavailable,
    run_program,
    say_once,
)
from ..packed import PackedUnavailable

__all__ = [
    "ACTIVATIONS",
    "INITS",
    "InitSpec",
    "StackedLinear",
    "StackedModule",
    "get_activation",
    "normalize_points",
    "run_packed",
]


class StackedModule(nn.Module):
    """Marker base class: the forward handles parameters with a leading slot dimension natively.

    A :class:`~batchfield.ModelBank` built from a factory that returns a ``StackedModule`` takes the
    fast path (one batched call over the selected slots, no :func:`torch.vmap`). Subclasses must
    compute with their parameters only through batchfield's stacked layers (or through operations
    that broadcast over a leading slot dimension), and must accept inputs whose first dimension is
    the slot dimension whenever the parameters have one.
    """


def _xavier_normal(weight: Tensor, bias: Tensor | None) -> None:
    nn.init.xavier_normal_(weight)


def _xavier_uniform(weight: Tensor, bias: Tensor | None) -> None:
    nn.init.xavier_uniform_(weight)


def _kaiming_normal(weight: Tensor, bias: Tensor | None) -> None:
    nn.init.kaiming_normal_(weight, nonlinearity="relu")


def _zeros_bias(
    fn: Callable[[Tensor, Tensor | None], None],
) -> Callable[[Tensor, Tensor | None], None]:
    def init(weight: Tensor, bias: Tensor | None) -> None:
        fn(weight, bias)
        if bias is not None:
            nn.init.zeros_(bias)

    return init


#: Named initialisation schemes. Each is applied *after* :class:`torch.nn.Linear`'s own default
#: initialisation (so the random stream equals ``nn.Linear(...)`` followed by the named
#: ``torch.nn.init`` call on its weight); ``*_zero_bias`` variants also zero the bias.
INITS: dict[str, Callable[[Tensor, Tensor | None], None]] = {
    "default": lambda w, b: None,
    "xavier_normal": _xavier_normal,
    "xavier_uniform": _xavier_uniform,
    "kaiming_normal": _kaiming_normal,
    "xavier_normal_zero_bias": _zeros_bias(_xavier_normal),
    "xavier_uniform_zero_bias": _zeros_bias(_xavier_uniform),
    "kaiming_normal_zero_bias": _zeros_bias(_kaiming_normal),
}

InitSpec = str | Callable[[Tensor, Tensor | None], None]


class StackedLinear(nn.Linear, StackedModule):
    """A linear layer for one model or, with stacked parameters, for many.

    Identical to :class:`torch.nn.Linear` (same parameters, same default initialisation, same random
    stream), with two additions:

    * several inputs may be given; they are treated as one concatenated input without building the
      concatenation (``W·[h; x] = W_h·h + W_x·x``): this is how skip inputs are fed cheaply;
    * with a stacked ``weight: [S, out, in]`` and ``bias: [S, out]`` (as inside a
      :class:`~batchfield.ModelBank`), inputs are ``[S, N, in]`` (or ``[S, *, in]``) and the
      output is ``[S, N, out]`` computed with one batched matmul per input piece.

    Args:
        in_features: total input width (the sum over all input pieces).
        out_features: output width.
        bias: whether to learn an additive bias.
        init: name from :data:`INITS` or a callable ``init(weight, bias)`` applied in place after the
            default ``nn.Linear`` initialisation.
        device, dtype: as for :class:`torch.nn.Linear`.

    Example:
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> layer = StackedLinear(5, 2)
        >>> h, x = torch.randn(7, 3), torch.randn(7, 2)
        >>> torch.allclose(layer(h, x), layer(torch.cat([h, x], -1)), atol=1e-6)
        True
        >>> w = torch.randn(4, 2, 5)  # four models' weights, stacked
        >>> b = torch.randn(4, 2)
        >>> out = torch.func.functional_call(layer, {"weight": w, "bias": b}, (torch.randn(4, 7, 5),))
        >>> out.shape
        torch.Size([4, 7, 2])
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        bias: bool = True,
        *,
        init: InitSpec = "default",
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        if isinstance(init, str) and init not in INITS:
            raise ValueError(
                f"unknown init {init!r}; choose one of {sorted(INITS)} or pass a callable"
            )
        self._init = init  # set before nn.Linear.__init__ calls reset_parameters
        super().__init__(in_features, out_features, bias=bias, device=device, dtype=dtype)

    def reset_parameters(self) -> None:
        """Re-draw the parameters: ``nn.Linear``'s default, then the chosen ``init`` scheme."""
        super().reset_parameters()
        init = INITS[self._init] if isinstance(self._init, str) else self._init
        with torch.no_grad():
            init(self.weight, self.bias)

    def forward(self, *inputs: Tensor) -> Tensor:
        if not inputs:
            raise ValueError("StackedLinear needs at least one input")
        widths = [x.shape[-1] for x in inputs]
        if sum(widths) != self.in_features:
            shapes = ", ".join(str(tuple(x.shape)) for x in inputs)
            raise ValueError(
                f"StackedLinear({self.in_features}, {self.out_features}): input widths {widths} "
                f"(shapes {shapes}) sum to {sum(widths)}, expected {self.in_features}"
            )
        weight, bias = self.weight, self.bias
        if weight.dim() == 2:  # one model (also inside torch.vmap)
            out = None
            start = 0
            for x, width in zip(inputs, widths):
                w = weight if len(inputs) == 1 else weight[:, start : start + width]
                b = bias if start == 0 else None
                y = F.linear(x, w, b)
                out = y if out is None else out + y
                start += width
            assert out is not None
            return out
        if weight.dim() != 3:
            raise ValueError(
                f"StackedLinear weight must be [out, in] or [S, out, in], got {tuple(weight.shape)}"
            )
        slots = weight.shape[0]
        lead = inputs[0].shape[:-1]
        for i, x in enumerate(inputs):
            if x.dim() < 2 or x.shape[0] != slots or x.shape[:-1] != lead:
                raise ValueError(
                    f"StackedLinear input {i} has shape {tuple(x.shape)}; with stacked weights of "
                    f"{slots} slots every input must be [{slots}, *, width] with the same middle dims"
                )
        out = None
        start = 0
        for x, width in zip(inputs, widths):
            x3 = x if x.dim() == 3 else x.reshape(slots, -1, width)
            w_t = weight[:, :, start : start + width].transpose(1, 2)
            if out is None:
                out = (
                    torch.baddbmm(bias.unsqueeze(1), x3, w_t)
                    if bias is not None
                    else torch.bmm(x3, w_t)
                )
            else:
                out = out.baddbmm_(x3, w_t)
            start += width
        assert out is not None
        # reshape only when needed: a same-shape reshape is a view, and in-place activations on a
        # view make autograd clone the whole output in the backward pass
        return out if len(lead) == 2 else out.reshape(*lead, self.out_features)


#: Activations by name (all elementwise, so they broadcast over the slot dimension).
ACTIVATIONS: dict[str, Callable[[], nn.Module]] = {
    "relu": nn.ReLU,
    "softplus": nn.Softplus,
    "sigmoid": nn.Sigmoid,
    "tanh": nn.Tanh,
    "silu": nn.SiLU,
    "gelu": nn.GELU,
    "identity": nn.Identity,
}


def get_activation(spec: str | nn.Module | None) -> nn.Module:
    """Turn an activation name, module or ``None`` (identity) into a module.

    Example:
        >>> get_activation("relu")
        ReLU()
    """
    if spec is None:
        return nn.Identity()
    if isinstance(spec, nn.Module):
        return spec
    if isinstance(spec, str) and spec in ACTIVATIONS:
        return ACTIVATIONS[spec]()
    raise ValueError(
        f"unknown activation {spec!r}; choose one of {sorted(ACTIVATIONS)} or pass a module"
    )


def _flatten_stacked(
    inputs: Sequence[Tensor], weight: Tensor
) -> tuple[tuple[Tensor, ...], torch.Size | None]:
    """With stacked weights, view inputs ``[S, *, w]`` as ``[S, M, w]`` once at the module boundary
    (so every layer output inside is a fresh tensor that activations may overwrite)."""
    if weight.dim() != 3 or not inputs or inputs[0].dim() <= 3:
        return tuple(inputs), None
    lead = inputs[0].shape[:-1]
    flat = []
    for i, x in enumerate(inputs):
        if x.shape[:-1] != lead:
            raise ValueError(
                f"input piece {i} has shape {tuple(x.shape)}; all pieces need the leading shape {tuple(lead)}"
            )
        flat.append(x.reshape(lead[0], -1, x.shape[-1]))
    return tuple(flat), lead


def _unflatten(x: Tensor, lead: torch.Size | None) -> Tensor:
    return x if lead is None else x.reshape(*lead, x.shape[-1])


def _run_fused(
    module: nn.Module, inputs: Sequence[Tensor], layers: list, outputs: list[int]
) -> tuple[Tensor, ...] | None:
    """The program's outputs from the fused engine, or ``None`` (the layer path runs) when the
    parameters are not stacked or the engine does not apply (the reason is logged once)."""
    if layers[0].weight.dim() != 3:
        return None
    reason = engine_unavailable(inputs, layers)
    if reason is not None:
        say_once(type(module).__name__, reason)
        return None
    return run_program(inputs, layers, outputs)


def run_packed(
    inputs: Sequence[Tensor],
    layers: list,
    outputs: list[int],
    counts: Tensor,
    stage: object | None = None,
) -> tuple[Tensor, ...]:
    """A program on packed inputs ``[rows, *]`` (``counts[k]`` rows of model ``k``, grouped by
    model) in the engine; raises :class:`~batchfield.packed.PackedUnavailable` with the reason
    when the engine does not apply (the bank then pads)."""
    if layers[0].weight.dim() != 3:
        raise PackedUnavailable("parameters without a slot dimension")
    reason = engine_unavailable(inputs, layers, stage, counts)  # type: ignore[arg-type]
    if reason is not None:
        raise PackedUnavailable(reason)
    return run_program(inputs, layers, outputs, stage, counts)  # type: ignore[arg-type]


def normalize_points(x: Tensor, kwargs: dict) -> Tensor:
    """``(x - centre) / scale`` of packed points ``x [rows, D]`` with per-point ``centre`` and
    ``scale`` (``[rows, *]``, or plain numbers): the same arithmetic as a per-model call."""
    centre, scale = kwargs.get("centre"), kwargs.get("scale")
    if centre is None and scale is None:
        return x
    return normalize(x[:, None], centre, scale)[:, 0]


def _members(module: nn.Module) -> list[nn.Module]:
    """A container's members in order (``_modules`` holds no ``None`` here)."""
    return [m for m in module._modules.values() if m is not None]


def _activate(activation: nn.Module, z: Tensor) -> Tensor:
    """Apply ``activation``; ReLU runs in place on a fresh (non-view) layer output, which saves one
    ``[S, N, hidden]`` tensor per layer (autograd keeps only the result)."""
    if type(activation) is nn.ReLU and z._base is None:
        return torch.relu_(z)
    return activation(z)
