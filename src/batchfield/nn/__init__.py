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

The package's parts: :mod:`batchfield.nn.base` (the stacked module, the linear layer,
initialisations, activations), :mod:`batchfield.nn.mlp` (the MLPs) and
:mod:`batchfield.nn.compose` (:class:`Chain`, :class:`Parallel`); everything public is importable
from ``batchfield.nn``.
"""

from __future__ import annotations

from .base import ACTIVATIONS, INITS, StackedLinear, StackedModule, get_activation
from .compose import Chain, Parallel
from .mlp import OccupancyColourMLP, StackedMLP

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
