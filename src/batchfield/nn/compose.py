"""Composition of stacked modules: :class:`Chain` (one after another) and :class:`Parallel`
(several inputs, each through its own module), run in the engine as one program when they can."""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .._frames import normalize
from ..engine import (
    as_stages,
    engine_unavailable,
    run_program,
    say_once,
)
from ..packed import PackedUnavailable
from .base import StackedModule, _members, normalize_points, run_packed

__all__ = ["Chain", "Parallel"]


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
        >>> from batchfield.nn import OccupancyColourMLP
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
        >>> from batchfield.nn import StackedMLP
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
        ``program_of_arguments`` (:class:`StackedMLP`, :class:`OccupancyColourMLP`), the two run as one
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
    decoder with ``program_of_arguments`` as one program of the engine; ``None`` when they are not one
    (or the encoding's directions are not ``dtype``)."""
    make_stage = getattr(encoding, "engine_stage", None)
    make_program = getattr(decoder, "program_of_arguments", None)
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
