"""Stacked multi-layer perceptrons: :class:`StackedMLP` (skip layers, a head) and
:class:`OccupancyColourMLP` (a trunk, an occupancy head and a colour branch)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import torch
from torch import Tensor, nn

from ..engine import (
    Layer,
    activation_code,
)
from ..packed import PackedUnavailable
from .base import (
    InitSpec,
    StackedLinear,
    StackedModule,
    _activate,
    _flatten_stacked,
    _run_fused,
    _unflatten,
    get_activation,
    run_packed,
)

__all__ = ["OccupancyColourMLP", "StackedMLP"]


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

    def program_of_arguments(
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

    def program_of_arguments(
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
