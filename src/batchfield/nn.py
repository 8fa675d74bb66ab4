"""Stacked layers: modules written once for one model, evaluated for many with batched matmul.

A *stacked module* is an ordinary :class:`torch.nn.Module` whose forward also accepts parameters
carrying a leading slot dimension. On its own (parameters without the slot dimension) it is a plain
model: :class:`StackedLinear` is an :class:`torch.nn.Linear`. Inside a :class:`~batchfield.ModelBank`
its parameters are swapped for the selected slots' stacked tensors (``weight: [S, out, in]``,
``bias: [S, out]``) and inputs carry the same leading dimension (``x: [S, N, in]``), so one
``baddbmm`` evaluates ``S`` models at once. One class serves both roles, which is what makes
``bank.export(i)`` a plain module with identical outputs and keeps parameter names and shapes
compatible with :meth:`tensordict.TensorDict.from_modules` / ``to_module``.

Weights are stored in :class:`torch.nn.Linear`'s ``[out, in]`` layout (stacked: ``[S, out, in]``);
the batched product reads the transposed view, which costs no copy.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable, Sequence
from typing import cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ._frames import normalize
from .engine import (
    Layer,
    activation_code,
    as_stages,
    engine_unavailable,
    run_program,
    say_once,
)
from .packed import PackedUnavailable

__all__ = [
    "ACTIVATIONS",
    "INITS",
    "Chain",
    "OccupancyColourMLP",
    "Parallel",
    "StackedLinear",
    "StackedMLP",
    "StackedModule",
    "get_activation",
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


class StackedMLP(StackedModule):
    """A multi-layer perceptron with skip (re-injected input) layers, stackable over slots.

    Layer ``0`` maps ``in_features → hidden_features``; layers ``1 … num_layers-1`` map
    ``hidden → hidden``, except those listed in ``skip_layers``, which take ``[h; x]`` (the hidden
    state and the MLP's input, concatenated without materialising the concatenation). An activation
    follows every hidden layer. If ``out_features`` is given, a linear head maps the last hidden
    state to the output, followed by ``output_activation``.

    Args:
        in_features: input width.
        hidden_features: width of every hidden layer.
        num_layers: number of hidden layers (at least 1).
        out_features: width of the linear output head, or ``None`` for no head (the forward then
            returns the last hidden state).
        skip_layers: indices in ``1 … num_layers-1`` of layers that re-read the input.
        activation: name from :data:`ACTIVATIONS` or a module, used after every hidden layer.
        output_activation: applied to the head's output (``None``: identity).
        init: initialisation scheme of every linear layer (see :class:`StackedLinear`).

    Shapes:
        one model: ``x: [*, in]`` → ``[*, out]``; in a bank (``S`` slots): ``x: [S, N, in]`` →
        ``[S, N, out]``. With ``return_hidden=True`` the forward returns ``(out, hidden)`` where
        ``hidden`` is the last hidden state ``[..., hidden_features]``.

    Example (vMAP's occupancy trunk: 4 layers of 32, the input re-injected in the third):
        >>> mlp = StackedMLP(87, 32, num_layers=4, out_features=1, skip_layers=(2,), init="xavier_normal")
        >>> mlp(torch.randn(120, 87)).shape
        torch.Size([120, 1])
        >>> [tuple(layer.weight.shape) for layer in mlp.layers]
        [(32, 87), (32, 32), (32, 119), (32, 32)]
    """

    def __init__(
        self,
        in_features: int,
        hidden_features: int,
        num_layers: int,
        out_features: int | None = None,
        *,
        skip_layers: Sequence[int] = (),
        activation: str | nn.Module = "relu",
        output_activation: str | nn.Module | None = None,
        init: InitSpec = "default",
        bias: bool = True,
    ) -> None:
        super().__init__()
        for name, value in (
            ("in_features", in_features),
            ("hidden_features", hidden_features),
            ("num_layers", num_layers),
        ):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"StackedMLP: {name} must be a positive int, got {value!r}")
        skips = tuple(int(i) for i in skip_layers)
        bad = [i for i in skips if not 1 <= i < num_layers]
        if bad:
            raise ValueError(f"StackedMLP: skip_layers {bad} must lie in 1 … {num_layers - 1}")
        self.in_features = in_features
        self.hidden_features = hidden_features
        self.out_features = out_features
        self.skip_layers = skips
        widths = [in_features] + [
            hidden_features + (in_features if i in skips else 0) for i in range(1, num_layers)
        ]
        self.layers = nn.ModuleList(
            StackedLinear(w, hidden_features, bias=bias, init=init) for w in widths
        )
        self.activation = get_activation(activation)
        self.head = (
            StackedLinear(hidden_features, out_features, bias=bias, init=init)
            if out_features
            else None
        )
        self.output_activation = get_activation(output_activation)

    def forward(
        self, *inputs: Tensor, return_hidden: bool = False
    ) -> Tensor | tuple[Tensor, Tensor]:
        """Evaluate the MLP; ``inputs`` are pieces of the input, treated as their concatenation.

        Passing the input in pieces (e.g. ``mlp(xyz, features)``) gives the same result as
        ``mlp(torch.cat([xyz, features], -1))`` without building the concatenation.
        """
        if not inputs:
            raise ValueError("StackedMLP needs an input")
        inputs, lead = _flatten_stacked(inputs, cast(StackedLinear, self.layers[0]).weight)
        fast = _run_fused(
            self, inputs, *self.program(range(len(inputs)), return_hidden=return_hidden)
        )
        if fast is not None:
            out, *rest = (_unflatten(t, lead) for t in fast)
            return (out, rest[0] if rest else out) if return_hidden else out
        h: Tensor | None = None
        for i, layer in enumerate(self.layers):
            if h is None:
                z = layer(*inputs)
            elif i in self.skip_layers:
                z = layer(h, *inputs)
            else:
                z = layer(h)
            h = _activate(self.activation, z)
        assert h is not None
        out = h if self.head is None else self.output_activation(self.head(h))
        out, h = _unflatten(out, lead), _unflatten(h, lead)
        return (out, h) if return_hidden else out

    def packed_forward(self, counts: Tensor, *inputs: Tensor) -> Tensor:
        """The MLP on packed input pieces ``[rows, width_i]`` grouped by model (``counts[k]``
        rows of model ``k``), in the engine; what ``ModelBank(..., model_ids=...)`` calls
        (:mod:`batchfield.packed`)."""
        if not inputs or any(x.dim() != 2 for x in inputs):
            raise PackedUnavailable("the engine takes packed pieces [rows, width]")
        (out,) = run_packed(inputs, *self.program(range(len(inputs))), counts)
        return out

    def program(
        self, inputs: Sequence[int] = (0,), base: int | None = None, return_hidden: bool = False
    ) -> tuple[list, list[int]]:
        """This MLP as a program of the fused engine (:mod:`batchfield.engine`), read from its
        modules: ``(layers, outputs)``.

        Args:
            inputs: the program sources that are this MLP's input pieces (default: piece 0).
            base: the source number of this MLP's first layer output (default: one past the last
                input); layer ``i`` is then source ``base + i``.
            return_hidden: also output the last hidden layer.

        Layer ``i`` reads the previous one and, on skip layers, the input pieces; ``outputs`` (layer
        indices within this program) are the head (or, without a head, the last hidden layer)
        and, with ``return_hidden``, the last hidden layer. An activation the engine does not run
        gets the code ``-1`` (the layer path runs).
        """
        inputs = tuple(inputs)
        base = max(inputs) + 1 if base is None else base
        act = activation_code(self.activation)
        layers = []
        for i, layer in enumerate(cast("list[StackedLinear]", list(self.layers))):
            if i == 0:
                sources = inputs
            elif i in self.skip_layers:
                sources = (base + i - 1, *inputs)
            else:
                sources = (base + i - 1,)
            layers.append(Layer(layer.weight, layer.bias, sources, -1 if act is None else act))
        last = len(self.layers) - 1
        if self.head is None:
            return layers, [last] + ([last] if return_hidden else [])
        out_act = activation_code(self.output_activation)
        layers.append(
            Layer(
                self.head.weight, self.head.bias, (base + last,), -1 if out_act is None else out_act
            )
        )
        return layers, [last + 1] + ([last] if return_hidden else [])

    def engine_program(
        self, arguments: Sequence[Sequence[int]], base: int
    ) -> tuple[list, list[int]]:
        """The program of this MLP called with ``len(arguments)`` positional arguments whose pieces
        are the sources ``arguments[i]`` (all of them, in order, are the input pieces)."""
        return self.program(tuple(s for arg in arguments for s in arg), base=base)


class OccupancyColourMLP(StackedModule):
    """vMAP's per-object decoder: an occupancy trunk and a colour head, stackable over slots.

    The trunk is a :class:`StackedMLP` (``num_layers`` hidden layers, the trunk input re-injected in
    ``skip_layers``) with a one-channel head giving the occupancy *logit*. The colour head reads the
    trunk's last hidden state together with extra colour features, ``[h; c] → hidden → 3``, followed
    by a sigmoid. (vMAP turns the logit into occupancy as ``sigmoid(10 · logit)``; that belongs to
    the renderer, so the raw logit is returned.)

    Args:
        trunk_features: width of the trunk input (vMAP: 3 + 21·4 = 87 encoded features).
        colour_features: width of the extra colour-head input (vMAP: 21·2 = 42), may be 0.
        hidden_features: width of every hidden layer (vMAP: 32 per object, 128 for the background).
        num_layers: hidden layers of the trunk (vMAP: 4).
        skip_layers: trunk layers that re-read the trunk input (vMAP: ``(2,)``).
        init: initialisation of every linear layer (vMAP: Xavier normal weights).

    Returns:
        ``(occupancy_logit [..., 1], rgb [..., 3])``.

    Example:
        >>> net = OccupancyColourMLP(87, 42, hidden_features=32)
        >>> logit, rgb = net(torch.randn(1200, 87), torch.randn(1200, 42))
        >>> logit.shape, rgb.shape
        (torch.Size([1200, 1]), torch.Size([1200, 3]))
        >>> sum(p.numel() for p in net.parameters())  # vMAP's 11,300 decoder weights per object
        11300
    """

    def __init__(
        self,
        trunk_features: int,
        colour_features: int,
        hidden_features: int = 32,
        num_layers: int = 4,
        *,
        skip_layers: Sequence[int] = (2,),
        activation: str | nn.Module = "relu",
        init: InitSpec = "xavier_normal",
    ) -> None:
        super().__init__()
        if (
            isinstance(colour_features, bool)
            or not isinstance(colour_features, int)
            or colour_features < 0
        ):
            raise ValueError(
                f"OccupancyColourMLP: colour_features must be an int ≥ 0, got {colour_features!r}"
            )
        self.trunk_features = trunk_features
        self.colour_features = colour_features
        self.trunk = StackedMLP(
            trunk_features,
            hidden_features,
            num_layers,
            out_features=1,
            skip_layers=skip_layers,
            activation=activation,
            init=init,
        )
        self.colour_hidden = StackedLinear(
            hidden_features + colour_features, hidden_features, init=init
        )
        self.colour_out = StackedLinear(hidden_features, 3, init=init)
        self.activation = get_activation(activation)

    def forward(
        self,
        trunk_input: Tensor | Sequence[Tensor],
        colour_input: Tensor | Sequence[Tensor] | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Occupancy logit and colour; either input may be a tensor or a sequence of pieces
        (treated as their concatenation, without building it)."""
        trunk = (trunk_input,) if isinstance(trunk_input, Tensor) else tuple(trunk_input)
        if colour_input is None:
            colour: tuple[Tensor, ...] = ()
        elif isinstance(colour_input, Tensor):
            colour = (colour_input,)
        else:
            colour = tuple(colour_input)
        if self.colour_features and not colour:
            raise ValueError(
                f"OccupancyColourMLP expects colour_input with {self.colour_features} features"
            )
        weight = self.colour_hidden.weight
        trunk, lead = _flatten_stacked(trunk, weight)
        colour, _ = _flatten_stacked(colour, weight)
        fast = _run_fused(self, (*trunk, *colour), *self.program(len(trunk), len(colour)))
        if fast is not None:
            return _unflatten(fast[0], lead), _unflatten(fast[1], lead)
        logit, h = self.trunk(*trunk, return_hidden=True)
        c = _activate(self.activation, self.colour_hidden(h, *colour))
        rgb = torch.sigmoid(self.colour_out(c))
        return _unflatten(logit, lead), _unflatten(rgb, lead)

    def program(
        self,
        trunk_pieces: int | Sequence[int] = 1,
        colour_pieces: int | Sequence[int] = 1,
        base: int | None = None,
    ) -> tuple[list, list[int]]:
        """This decoder as a program of the fused engine: the trunk (reading the sources
        ``trunk_pieces``; an int ``t`` means ``0 … t-1``) with its occupancy head, then
        ``colour_hidden`` reading the trunk's last hidden layer and the sources ``colour_pieces``
        (an int ``c`` means the ``c`` sources after the trunk's), then ``colour_out`` with a
        sigmoid. ``base`` is the source number of the first layer's output (default: one past the
        last piece). Returns ``(layers, [occupancy head, colour output])``."""
        if isinstance(trunk_pieces, int):
            trunk = tuple(range(trunk_pieces))
        else:
            trunk = tuple(trunk_pieces)
        if isinstance(colour_pieces, int):
            colour = tuple(range(len(trunk), len(trunk) + colour_pieces))
        else:
            colour = tuple(colour_pieces)
        if base is None:
            base = max((*trunk, *colour)) + 1
        layers, (head, _) = self.trunk.program(trunk, base=base, return_hidden=True)
        last_hidden = base + len(self.trunk.layers) - 1
        act = activation_code(self.activation)
        layers.append(
            Layer(
                self.colour_hidden.weight,
                self.colour_hidden.bias,
                (last_hidden, *colour),
                -1 if act is None else act,
            )
        )
        layers.append(
            Layer(self.colour_out.weight, self.colour_out.bias, (base + len(layers) - 1,), 2)
        )
        return layers, [head, len(layers) - 1]

    def engine_program(
        self, arguments: Sequence[Sequence[int]], base: int
    ) -> tuple[list, list[int]]:
        """The program of this decoder called with ``len(arguments)`` positional arguments whose
        pieces are the sources ``arguments[i]`` (the trunk's, then the colour head's)."""
        if len(arguments) > 2:
            raise ValueError(
                f"OccupancyColourMLP takes a trunk input and a colour input, got {len(arguments)}"
            )
        trunk = tuple(arguments[0])
        colour = tuple(arguments[1]) if len(arguments) > 1 else ()
        return self.program(trunk, colour, base=base)


def _add_members(owner: nn.Module, modules: Sequence[nn.Module]) -> None:
    """Register ``modules`` as ``owner``'s members ``"0"``, ``"1"``, …: each a
    :class:`StackedModule` or free of parameters (it must then broadcast over a slot dimension)."""
    kind = type(owner).__name__
    if not modules:
        raise ValueError(f"{kind} needs at least one module")
    for i, m in enumerate(modules):
        if not isinstance(m, nn.Module):
            raise ValueError(f"{kind} member {i} is a {type(m).__name__}, not an nn.Module")
        if not isinstance(m, StackedModule) and any(True for _ in m.parameters()):
            raise ValueError(
                f"{kind} member {i} ({type(m).__name__}) has parameters but is not a "
                "batchfield StackedModule: build it from batchfield.nn layers"
            )
        owner.add_module(str(i), m)


class Parallel(StackedModule):
    """Several inputs, each through its own module: ``Parallel(a, b)(x, d)`` is
    ``(*a(x, **kwargs), *b(d))``.

    The members' outputs are handed on side by side (a member that returns a tuple contributes its
    elements), so ``Chain(Parallel(position_encoding, direction_encoding), decoder)`` feeds a
    decoder that takes several arguments: with :class:`OccupancyColourMLP` the position's
    encoding feeds the trunk (occupancy or density) and the direction's the colour head — NeRF's
    and KiloNeRF's view-dependent field. Keyword arguments (an encoding's per-model ``centre=`` /
    ``scale=``) go to the first member only: they normalise the position, not the direction.

    When every member is an encoding the engine computes (:class:`~batchfield.encoding.FrequencyEncoding`,
    :class:`~batchfield.encoding.IcosahedralEncoding`), such a chain runs in the engine as one
    program with one Fourier stage per input, packed evaluation included.

    Every member must be a :class:`StackedModule` or have no parameters; parameter names are
    ``"0.…"``, ``"1.…"`` as in :class:`Chain`.

    Example (KiloNeRF's cell: position 10 bands, direction 4 bands, base 1, hidden 32):
        >>> from batchfield.encoding import FrequencyEncoding
        >>> from batchfield import ModelBank
        >>> cell = lambda: Chain(
        ...     Parallel(FrequencyEncoding(10, base=1.0), FrequencyEncoding(4, base=1.0)),
        ...     OccupancyColourMLP(63, 27, 32, 4),
        ... )
        >>> bank = ModelBank(cell, seed=0)
        >>> ids = bank.add(8)
        >>> sigma, rgb = bank(torch.rand(8, 100, 3), torch.rand(8, 100, 3))  # positions, directions
        >>> sigma.shape, rgb.shape
        (torch.Size([8, 100, 1]), torch.Size([8, 100, 3]))
    """

    def __init__(self, *modules: nn.Module) -> None:
        super().__init__()
        _add_members(self, modules)

    def __len__(self) -> int:
        return len(self._modules)

    def forward(self, *inputs: Tensor, **kwargs: object) -> tuple[Tensor, ...]:
        """Apply member ``i`` to input ``i`` (keywords to the first); the outputs side by side."""
        members = _members(self)
        if len(inputs) != len(members):
            raise ValueError(
                f"Parallel of {len(members)} members takes {len(members)} inputs, one per "
                f"member, got {len(inputs)}"
            )
        outs: list[Tensor] = []
        for i, (m, x) in enumerate(zip(members, inputs)):
            out = m(x, **kwargs) if i == 0 else m(x)
            outs.extend(out if isinstance(out, tuple) else (out,))
        return tuple(outs)

    def engine_stage(self, dtype: torch.dtype) -> tuple | None:
        """One stage per member, and the members' arguments, each a tuple of program pieces
        (stage after stage: a member's pieces follow the previous members'); ``None`` when a
        member is not an engine encoding."""
        stages: list = []
        arguments: list[tuple[int, ...]] = []
        for m in self._modules.values():
            make = getattr(m, "engine_stage", None)
            if make is None or getattr(m, "engine_inputs", None) is not None:
                return None
            made = make(dtype)
            if made is None:
                return None
            stage, args = made
            (stage,) = as_stages(stage)
            base = sum(len(st.groups) for st in stages)
            arguments += [tuple(base + s for s in arg) for arg in args]
            stages.append(stage)
        return tuple(stages), tuple(arguments)


class Chain(StackedModule):
    """Stacked modules applied one after the other — ``Chain(encoding, mlp)`` — itself stackable.

    ``Chain(a, b, c)(x, **kwargs)`` is ``c(b(a(x, **kwargs)))``: keyword arguments (e.g. an
    encoding's per-model ``centre=`` / ``scale=``) go to the first module only, and a module that
    returns a tuple hands its elements to the next one as positional arguments (an
    :class:`~batchfield.encoding.IcosahedralEncoding`'s ``((x, trunk), colour)`` feeds an
    :class:`OccupancyColourMLP`). It is what makes ``ModelBank(lambda: Chain(encoding, mlp))`` take
    the stacked path (and the fused engine) without subclassing; an ``nn.Sequential`` of the same
    modules is not a :class:`StackedModule` and would fall back to ``torch.vmap``.

    Every member must be a :class:`StackedModule` or have no parameters (then it must broadcast
    over a leading slot dimension, as batchfield's encodings do). Parameter names are
    ``"0.…"``, ``"1.…"``, as in ``nn.Sequential``, so weights move between the two.

    Example:
        >>> from batchfield.encoding import FrequencyEncoding
        >>> field = lambda: Chain(FrequencyEncoding(6), StackedMLP(39, 64, 4, 1, skip_layers=(2,)))
        >>> from batchfield import ModelBank
        >>> bank = ModelBank(field, seed=0)
        >>> ids = bank.add(16)
        >>> bank(torch.rand(16, 512, 3)).shape, bank.backend
        (torch.Size([16, 512, 1]), 'stacked')
    """

    def __init__(self, *modules: nn.Module) -> None:
        super().__init__()
        _add_members(self, modules)

    def __len__(self) -> int:
        return len(self._modules)

    def __getitem__(self, i: int) -> nn.Module:
        return _members(self)[i]

    def packed_forward(self, counts: Tensor, *inputs: Tensor, **kwargs: object) -> object:
        """The chain on packed inputs ``[rows, *]`` grouped by model (``counts[k]`` rows of model
        ``k``; keyword tensors per point), in the engine: a single member that has
        ``packed_forward``, or an engine encoding (frequency, icosahedral) and an MLP with
        ``centre`` / ``scale`` keywords. What ``ModelBank(..., model_ids=...)`` calls; anything
        else raises :class:`~batchfield.packed.PackedUnavailable` (the bank pads)."""
        members = _members(self)
        packed = getattr(members[0], "packed_forward", None) if len(members) == 1 else None
        if callable(packed):
            return packed(counts, *inputs, **kwargs)
        if len(members) != 2:
            raise PackedUnavailable(f"a Chain of {len(members)} members")
        encoding, decoder = members
        if getattr(encoding, "engine_inputs", None) is not None:
            raise PackedUnavailable(f"{type(encoding).__name__} takes covariances")
        if (
            not inputs
            or any(t.dim() != 2 for t in inputs)
            or not set(kwargs) <= {"centre", "scale"}
        ):
            raise PackedUnavailable("the engine takes packed points [rows, D] and centre / scale")
        program = _chain_program(encoding, decoder, inputs[0].dtype)
        if program is None:
            raise PackedUnavailable(
                f"{type(encoding).__name__} → {type(decoder).__name__} is not an engine program "
                f"in {inputs[0].dtype}"
            )
        stages, layers, outputs = program
        if len(stages) != len(inputs):
            raise PackedUnavailable(f"{len(inputs)} inputs for {len(stages)} encodings")
        points = [normalize_points(inputs[0], kwargs), *inputs[1:]]
        outs = run_packed(points, layers, outputs, counts, stages)
        return outs[0] if len(outs) == 1 else outs

    def forward(self, *inputs: Tensor, **kwargs: object) -> object:
        """Apply the members in order (see the class docstring).

        When the first member is an encoding the engine computes itself (it has
        ``engine_stage``: :class:`~batchfield.encoding.FrequencyEncoding`,
        :class:`~batchfield.encoding.IntegratedEncoding`,
        :class:`~batchfield.encoding.IcosahedralEncoding`) and the second a module with
        ``engine_program`` (:class:`StackedMLP`, :class:`OccupancyColourMLP`), the two run as one
        program of the fused engine — encoding included — wherever the engine applies (stacked
        CPU parameters, see :mod:`batchfield.engine`); the result is the same as member by member.
        """
        members = _members(self)
        start, out = 0, None
        if len(members) >= 2:
            out = _run_stage_fused(self, members[0], members[1], inputs, kwargs)
            start = 2 if out is not None else 0
        if out is None:
            out, start = members[0](*inputs, **kwargs), 1
        for m in members[start:]:
            out = m(*out) if isinstance(out, tuple) else m(out)
        return out


def _chain_program(
    encoding: nn.Module, decoder: nn.Module, dtype: torch.dtype
) -> tuple[tuple, list, list[int]] | None:
    """``(stages, layers, outputs)``: an engine encoding (or a :class:`Parallel` of them) and a
    decoder with ``engine_program`` as one program of the engine; ``None`` when they are not one
    (or the encoding's directions are not ``dtype``)."""
    make_stage = getattr(encoding, "engine_stage", None)
    make_program = getattr(decoder, "engine_program", None)
    if make_stage is None or make_program is None:
        return None
    stage_args = make_stage(dtype)
    if stage_args is None:
        return None
    stage, arguments = stage_args
    stages = as_stages(stage)
    layers, outputs = make_program(arguments, base=sum(len(st.groups) for st in stages))
    return stages, layers, outputs


def _run_stage_fused(
    owner: nn.Module,
    encoding: nn.Module,
    decoder: nn.Module,
    inputs: tuple[Tensor, ...],
    kwargs: dict,
) -> object | None:
    """``decoder(encoding(*inputs, **kwargs))`` as one engine program, or ``None`` (the reason
    said once) when the engine does not apply.

    An encoding with ``engine_inputs`` (:class:`~batchfield.encoding.IntegratedEncoding`) turns
    its arguments into the stage's points and variances; any other takes one tensor of points per
    stage (:class:`Parallel`: one per member) and the keywords ``centre`` and ``scale``, which
    normalise the first input."""
    prepare = getattr(encoding, "engine_inputs", None)
    if not inputs or (prepare is None and not set(kwargs) <= {"centre", "scale"}):
        return None
    x = inputs[0]
    if not isinstance(x, Tensor) or x.dim() < 3:
        return None
    program = _chain_program(encoding, decoder, x.dtype)
    if program is None:
        return None
    stages, layers, outputs = program
    if prepare is None and len(inputs) != len(stages):
        return None
    if any(not isinstance(t, Tensor) or t.shape[:-1] != x.shape[:-1] for t in inputs[1:]):
        return None  # (the layer path names the mismatch)
    if layers[0].weight.dim() != 3:
        return None
    points = list(inputs)
    if prepare is not None:
        if x.device.type != "cpu":  # the engine does not run there: the layer path says so
            say_once(type(owner).__name__, f"inputs on {x.device} (the engine is CPU-only)")
            return None
        try:
            inspect.signature(prepare).bind(*inputs, **kwargs)
        except TypeError:  # wrong arguments: the encoding's forward says so in its own words
            return None
        x, variances = prepare(*inputs, **kwargs)  # (an error inside it is raised, not hidden)
        lead = x.shape[:-1]
        points = [x]
        stages = (
            dataclasses.replace(
                stages[0], variances=variances.reshape(lead[0], -1, x.shape[-1]).contiguous()
            ),
        )
    elif kwargs.get("centre") is not None or kwargs.get("scale") is not None:
        points[0] = normalize(x, kwargs.get("centre"), kwargs.get("scale"))
    lead = points[0].shape[:-1]
    flat = [t.reshape(lead[0], -1, t.shape[-1]) for t in points]
    reason = engine_unavailable(flat, layers, stages)
    if reason is not None:
        say_once(type(owner).__name__, reason)
        return None
    outs = tuple(
        t if len(lead) == 2 else t.reshape(*lead, t.shape[-1])
        for t in run_program(flat, layers, outputs, stages)
    )
    return outs[0] if len(outs) == 1 else outs
