"""Occupancy rendering (UniSURF-style, as in vMAP): termination weights and rendered quantities.

For samples ``i = 1 … S`` along a ray with occupancies ``o_i ∈ [0, 1]``, the probability that the
ray terminates at sample ``i`` is ``T_i = o_i · Π_{j<i} (1 − o_j)``. The rendered opacity, depth and
colour are ``Ô = Σ T_i``, ``D̂ = Σ T_i d_i`` and ``Ĉ = Σ T_i c_i`` (the paper's eq. 3), and the
depth variance is ``Σ T_i (d_i − D̂)²``. Everything is batched over leading dimensions — ``[K, R, S]``
for ``R`` rays of each of ``K`` models.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "RenderedRays",
    "occupancy_from_logits",
    "render_rays",
    "termination_weights",
    "termination_weights_from_logits",
]


def occupancy_from_logits(logits: Tensor, scale: float = 10.0) -> Tensor:
    """``o = sigmoid(scale · logits)`` (vMAP: scale 10).

    Example:
        >>> occupancy_from_logits(torch.tensor([0.0, 1.0]))
        tensor([0.5000, 1.0000])
    """
    return torch.sigmoid(scale * logits)


def _exclusive_cumprod(x: Tensor) -> Tensor:
    ones = torch.ones_like(x[..., :1])
    return torch.cumprod(torch.cat([ones, x[..., :-1]], dim=-1), dim=-1)


def termination_weights(occupancy: Tensor) -> Tensor:
    """``T_i = o_i · Π_{j<i} (1 − o_j)`` along the last dimension.

    Args:
        occupancy: ``[..., S]`` values in ``[0, 1]`` (samples sorted near to far).

    Returns:
        ``[..., S]`` non-negative weights with ``Σ_i T_i = 1 − Π_i (1 − o_i) ≤ 1``.

    Example:
        >>> termination_weights(torch.tensor([0.5, 0.5, 1.0]))
        tensor([0.5000, 0.2500, 0.2500])
    """
    if occupancy.dim() < 1:
        raise ValueError("occupancy needs a sample dimension (the last one)")
    return occupancy * _exclusive_cumprod(1.0 - occupancy)


def termination_weights_from_logits(logits: Tensor, scale: float = 10.0) -> Tensor:
    """Termination weights of ``o = sigmoid(scale · logits)``, computed in log space.

    ``log T_i = log σ(z_i) − Σ_{j<i} softplus(z_j)`` with ``z = scale · logits``: no product of many
    factors and no ``1 − σ`` cancellation, so long rays and saturated occupancies give finite
    weights and finite gradients (the weights of fully occluded samples underflow to exactly 0).

    Example:
        >>> w = termination_weights_from_logits(torch.tensor([[-100.0, 100.0, 100.0]]))
        >>> w
        tensor([[0., 1., 0.]])
    """
    if logits.dim() < 1:
        raise ValueError("logits need a sample dimension (the last one)")
    z = scale * logits
    log_free = -F.softplus(z)  # log(1 − σ(z))
    log_transmittance = torch.cumsum(log_free, dim=-1) - log_free  # exclusive: Σ_{j<i}
    return torch.exp(F.logsigmoid(z) + log_transmittance)


@dataclass
class RenderedRays:
    """What :func:`render_rays` returns; every field is ``[...]`` (colour ``[..., C]``)."""

    #: termination weights ``[..., S]``
    weights: Tensor
    #: rendered opacity ``Σ T_i``
    opacity: Tensor
    #: rendered depth ``Σ T_i d_i``
    depth: Tensor
    #: depth variance ``Σ T_i (d_i − D̂)²``
    depth_variance: Tensor
    #: rendered colour ``Σ T_i c_i`` (``None`` when no colours were given)
    colour: Tensor | None = None


def render_rays(weights: Tensor, depths: Tensor, colours: Tensor | None = None) -> RenderedRays:
    """Opacity, depth, depth variance and colour of rays from their termination weights.

    Args:
        weights: ``[..., S]`` termination weights (:func:`termination_weights`).
        depths: ``[..., S]`` sample depths.
        colours: optional ``[..., S, C]`` sample colours.

    Returns:
        :class:`RenderedRays`.

    Example:
        >>> w = termination_weights(torch.tensor([0.0, 1.0, 1.0]))
        >>> out = render_rays(w, torch.tensor([1.0, 2.0, 3.0]), torch.eye(3))
        >>> out.opacity.item(), out.depth.item(), out.depth_variance.item(), out.colour.tolist()
        (1.0, 2.0, 0.0, [0.0, 1.0, 0.0])
    """
    if weights.shape != depths.shape:
        raise ValueError(
            f"weights {tuple(weights.shape)} and depths {tuple(depths.shape)} must have the same shape"
        )
    opacity = weights.sum(-1)
    depth = (weights * depths).sum(-1)
    variance = (weights * (depths - depth.unsqueeze(-1)).square()).sum(-1)
    colour = None
    if colours is not None:
        if colours.shape[:-1] != weights.shape:
            raise ValueError(
                f"colours {tuple(colours.shape)} must be [..., S, C] for weights {tuple(weights.shape)}"
            )
        colour = (weights.unsqueeze(-1) * colours).sum(-2)
    return RenderedRays(
        weights=weights, opacity=opacity, depth=depth, depth_variance=variance, colour=colour
    )
