"""Points in a model's own frame: the per-model normalisation every encoding and field applies
before it sees a point (``(x - centre) / scale``, with one centre and scale per model of a bank).

It depends on torch alone, so that the encodings (:mod:`batchfield.encoding`) and the stacked
modules (:mod:`batchfield.nn`) can both use it without importing each other;
:func:`batchfield.encoding.normalize` is the same function.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["normalize"]  # (public as batchfield.encoding.normalize)


def _per_model(value: Tensor | float, x: Tensor, name: str) -> Tensor:
    """View of a centre / scale that broadcasts against points ``x``.

    Accepted: a scalar, ``[1]`` or ``[3]`` (shared by all models), or ``[K, 1]`` / ``[K, 3]`` (one
    per model) when ``x`` is ``[K, *, 3]``.
    """
    value = torch.as_tensor(value, dtype=x.dtype, device=x.device)
    if value.dim() == 0 or (value.dim() == 1 and value.shape[0] in (1, 3)):
        return value
    if (
        value.dim() == 2
        and value.shape[1] in (1, 3)
        and x.dim() >= 3
        and value.shape[0] == x.shape[0]
    ):
        return value.view(value.shape[0], *([1] * (x.dim() - 2)), value.shape[1])
    raise ValueError(
        f"{name} has shape {tuple(value.shape)}; for points of shape {tuple(x.shape)} it must be a "
        "scalar, [1] or [3] (shared), or [K, 1] / [K, 3] with K = x.shape[0] (one per model)"
    )


def normalize(
    x: Tensor, centre: Tensor | None = None, scale: Tensor | float | None = None
) -> Tensor:
    """Map points into each model's normalised frame: ``(x - centre) / scale``.

    Args:
        x: points ``[*, 3]`` (one model) or ``[K, *, 3]`` (K models).
        centre: ``[3]`` or ``[K, 3]`` (``None``: 0).
        scale: scalar, ``[1]``, ``[3]``, ``[K, 1]`` or ``[K, 3]`` (``None``: 1). With the
            half-extent of a model's box as its scale, the box maps to ``[-1, 1]^3``.

    Raises:
        ValueError: for shapes that do not broadcast per model, or a non-positive scale (checked
            for CPU values; on an accelerator the check would cost a synchronisation).

    Example:
        >>> x = torch.tensor([[[2.0, 0.0, 1.0]], [[0.0, 0.0, 3.0]]])  # two models, one point each
        >>> normalize(x, centre=torch.tensor([[1.0, 0, 0], [0, 0, 1]]), scale=torch.tensor([[2.0], [4.0]]))
        tensor([[[0.5000, 0.0000, 0.5000]],
        <BLANKLINE>
                [[0.0000, 0.0000, 0.5000]]])
    """
    if x.shape[-1] != 3:
        raise ValueError(
            f"points must have 3 coordinates in the last dimension, got shape {tuple(x.shape)}"
        )
    if centre is not None:
        c = _per_model(centre, x, "centre")
        if c.dim() and c.shape[-1] != 3:
            raise ValueError(f"centre must have 3 coordinates, got shape {tuple(c.shape)}")
        x = x - c
    if scale is not None:
        s = _per_model(scale, x, "scale")
        if s.device.type == "cpu" and bool((s <= 0).any()):
            raise ValueError("scale must be positive")
        x = x / s
    return x
