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
    "CompositedRays",
    "RenderedRays",
    "composite_fields",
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


@dataclass
class CompositedRays:
    """What :func:`composite_fields` returns: per ray ``[R]`` (colour ``[R, C]``)."""

    #: scene depth
    depth: Tensor
    #: scene opacity
    opacity: Tensor
    #: scene colour (``None`` when no colours were given)
    colour: Tensor | None
    #: index of the front field per ray (``-1``: no field)
    front: Tensor


def composite_fields(
    depth: Tensor,
    opacity: Tensor,
    colour: Tensor | None = None,
    *,
    hit: Tensor | None = None,
    mode: str = "hard",
    threshold: float = 0.5,
) -> CompositedRays:
    """Occlusion-aware compositing of ``K`` fields rendered along the same ``R`` rays.

    Each field ``k`` has been rendered only inside its own box interval (from
    :func:`~batchfield.rays.ray_obb_intersect`), giving its depth, opacity and colour per ray. The
    paper ranks the rendered depths along each ray; two ways are offered:

    * ``"hard"``: the nearest field whose opacity reaches ``threshold`` wins the ray (depth, colour
      and opacity are that field's; ``front`` is its index, ``-1`` if none qualifies);
    * ``"soft"``: fields sorted by rendered depth are alpha-composited front to back with their
      opacities as alphas, ``X = Σ_k α_k x_k Π_{j<k} (1 − α_j)``, opacity ``1 − Π_k (1 − α_k)``;
      ``front`` is the field contributing most.

    Args:
        depth, opacity: ``[K, R]`` per-field renders.
        colour: optional ``[K, R, C]``.
        hit: optional ``[K, R]`` bool, False where a ray misses a field's box (the field is ignored
            there).
        mode: ``"hard"`` or ``"soft"``.
        threshold: opacity a field needs to win a ray in ``"hard"`` mode.

    Returns:
        :class:`CompositedRays`.

    Example:
        >>> depth = torch.tensor([[2.0, 1.0], [1.0, 3.0]])  # 2 fields, 2 rays
        >>> opacity = torch.tensor([[1.0, 1.0], [0.2, 1.0]])
        >>> composite_fields(depth, opacity).front.tolist()  # field 1 is nearer on ray 0, too faint
        [0, 0]
        >>> soft = composite_fields(depth, opacity, mode="soft")
        >>> soft.depth.tolist()  # ray 0: 0.2·1 + 0.8·1.0·2
        [1.8000000715255737, 1.0]
    """
    if depth.dim() != 2 or opacity.shape != depth.shape:
        raise ValueError(
            f"depth and opacity must both be [K, R], got {tuple(depth.shape)} and {tuple(opacity.shape)}"
        )
    if colour is not None and (colour.dim() != 3 or colour.shape[:2] != depth.shape):
        raise ValueError(
            f"colour must be [K, R, C] for depth {tuple(depth.shape)}, got {tuple(colour.shape)}"
        )
    if hit is None:
        hit = torch.ones_like(depth, dtype=torch.bool)
    elif hit.shape != depth.shape or hit.dtype != torch.bool:
        raise ValueError(f"hit must be a bool tensor of shape {tuple(depth.shape)}")
    if mode not in ("hard", "soft"):
        raise ValueError(f"mode must be 'hard' or 'soft', got {mode!r}")
    alpha = torch.where(hit, opacity, torch.zeros_like(opacity))
    inf = torch.full_like(depth, float("inf"))
    if mode == "hard":
        eligible = hit & (opacity >= threshold)
        key = torch.where(eligible, depth, inf)
        best = key.argmin(0)  # [R]
        found = eligible.any(0)
        rows = best.unsqueeze(0)
        pick = lambda x: x.gather(0, rows).squeeze(0)  # noqa: E731
        zero = torch.zeros_like(depth[0])
        out_colour = None
        if colour is not None:
            c = colour.gather(0, rows.unsqueeze(-1).expand(1, *colour.shape[1:])).squeeze(0)
            out_colour = torch.where(found.unsqueeze(-1), c, torch.zeros_like(c))
        return CompositedRays(
            depth=torch.where(found, pick(depth), zero),
            opacity=torch.where(found, pick(opacity), zero),
            colour=out_colour,
            front=torch.where(found, best, torch.full_like(best, -1)),
        )
    order = torch.where(hit, depth, inf).argsort(dim=0)  # [K, R], nearest first
    a = alpha.gather(0, order)
    transmit = _exclusive_cumprod((1.0 - a).transpose(0, 1)).transpose(0, 1)
    w = a * transmit  # contribution of each (sorted) field
    d_sorted = torch.where(a > 0, depth.gather(0, order), torch.zeros_like(depth))
    out_colour = None
    if colour is not None:
        c_sorted = colour.gather(0, order.unsqueeze(-1).expand_as(colour))
        out_colour = (w.unsqueeze(-1) * c_sorted).sum(0)
    front_sorted = w.argmax(0)
    front = order.gather(0, front_sorted.unsqueeze(0)).squeeze(0)
    any_hit = w.sum(0) > 0
    return CompositedRays(
        depth=(w * d_sorted).sum(0),
        opacity=w.sum(0),
        colour=out_colour,
        front=torch.where(any_hit, front, torch.full_like(front, -1)),
    )
