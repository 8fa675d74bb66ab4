"""vMAP's training objective, batched over models (paper eqs. 4–7).

For model ``k`` and the rays sampled in its 2-D box, each pixel has a *state*: ``OTHER`` (0, the
pixel belongs to another model), ``THIS`` (1, inside model k's mask) or ``UNKNOWN`` (2, e.g. mask
borders). Then

* depth L1 on pixels with valid depth that are ``THIS`` (and, as in vMAP's released code,
  ``UNKNOWN``), optionally weighted by ``1 / (sqrt(var) + 1e-4)`` with ``var`` the rendered depth
  variance (detached);
* colour L1 on ``THIS`` pixels;
* occupancy L1 between the rendered opacity and the mask (1 for ``THIS``, 0 for ``OTHER``), not on
  ``UNKNOWN`` pixels;

each reduced *per model* (mean over that model's valid rays; a model without valid rays gives 0,
not NaN), then ``L = Σ_k L_depth + λ1·L_colour + λ2·L_occupancy`` with λ1 = 5, λ2 = 10. Reducing
per model first makes each model's gradient exactly what it would get if trained alone.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

__all__ = ["OTHER", "THIS", "UNKNOWN", "VMapLoss", "masked_mean", "vmap_loss"]

OTHER, THIS, UNKNOWN = 0, 1, 2


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values [K, R]`` over ``mask`` per row: ``[K]``; rows without a True give 0.

    Example:
        >>> masked_mean(torch.tensor([[1.0, 3.0], [5.0, 7.0]]), torch.tensor([[True, True], [False, False]]))
        tensor([2., 0.])
    """
    m = mask.to(values.dtype)
    return (values * m).sum(-1) / m.sum(-1).clamp_min(1.0)


@dataclass
class VMapLoss:
    """The total loss (a scalar) and the per-model terms ``[K]`` (before the λ weights)."""

    total: Tensor
    depth: Tensor
    colour: Tensor
    occupancy: Tensor


def vmap_loss(
    depth: Tensor,
    colour: Tensor,
    opacity: Tensor,
    target_depth: Tensor,
    target_colour: Tensor,
    state: Tensor,
    *,
    depth_variance: Tensor | None = None,
    min_depth: float = 0.0,
    colour_weight: float = 5.0,
    occupancy_weight: float = 10.0,
    depth_on_unknown: bool = True,
) -> VMapLoss:
    """vMAP's per-model losses and their weighted total.

    Args:
        depth, opacity: rendered ``[K, R]``; colour: rendered ``[K, R, 3]``.
        target_depth: measured ``[K, R]`` (``≤ min_depth``: invalid); target_colour: ``[K, R, 3]``.
        state: ``[K, R]`` integer pixel states (:data:`OTHER`, :data:`THIS`, :data:`UNKNOWN`).
        depth_variance: rendered ``[K, R]``; if given, the depth term is weighted by
            ``1 / (sqrt(var) + 1e-4)`` (detached), as in vMAP's released code.
        colour_weight, occupancy_weight: λ1 and λ2 (paper: 5 and 10).
        depth_on_unknown: also apply the depth term on ``UNKNOWN`` pixels (released code: yes).

    Returns:
        :class:`VMapLoss` with ``total = Σ_k (depth_k + λ1·colour_k + λ2·occupancy_k)``.

    Example:
        >>> K, R = 2, 4
        >>> state = torch.tensor([[1, 1, 0, 2], [0, 0, 0, 0]])
        >>> out = vmap_loss(torch.ones(K, R), torch.zeros(K, R, 3), torch.ones(K, R),
        ...                 torch.ones(K, R), torch.zeros(K, R, 3), state)
        >>> out.occupancy  # model 0: rays 2 (other) is wrong; model 1: all four are wrong
        tensor([0.3333, 1.0000])
        >>> out.depth  # model 1 has no pixel of its own: 0, not NaN
        tensor([0., 0.])
    """
    K_R = target_depth.shape
    if target_depth.dim() != 2:
        raise ValueError(f"target_depth must be [K, R], got {tuple(K_R)}")
    for name, t, shape in (
        ("depth", depth, K_R),
        ("opacity", opacity, K_R),
        ("state", state, K_R),
        ("colour", colour, (*K_R, 3)),
        ("target_colour", target_colour, (*K_R, 3)),
    ):
        if tuple(t.shape) != tuple(shape):
            raise ValueError(f"{name} has shape {tuple(t.shape)}, expected {tuple(shape)}")
    if state.dtype.is_floating_point:
        raise ValueError(f"state must be an integer tensor, got {state.dtype}")
    this = state == THIS
    known = state != UNKNOWN
    valid_depth = target_depth > min_depth
    depth_rays = valid_depth & (this | (state == UNKNOWN) if depth_on_unknown else this)

    depth_err = (depth - target_depth).abs()
    if depth_variance is not None:
        if depth_variance.shape != K_R:
            raise ValueError(
                f"depth_variance has shape {tuple(depth_variance.shape)}, expected {tuple(K_R)}"
            )
        depth_err = depth_err / (depth_variance.detach().clamp_min(0).sqrt() + 1e-4)
    l_depth = masked_mean(depth_err, depth_rays)
    l_colour = masked_mean((colour - target_colour).abs().mean(-1), this)
    l_occ = masked_mean((opacity - this.to(opacity.dtype)).abs(), known)
    total = (l_depth + colour_weight * l_colour + occupancy_weight * l_occ).sum()
    return VMapLoss(total=total, depth=l_depth, colour=l_colour, occupancy=l_occ)
