"""Samplers along rays: stratified, surface (depth-guided normal) and vMAP's combined sampler.

Every sampler returns sorted sample depths ``[..., n]`` (ray parameters in the z-depth units of
:mod:`batchfield.rays`) for rays given by leading dimensions ``[...]`` — e.g. ``[K, R]`` for ``R``
rays of each of ``K`` models — and never produces NaN or inf, also for zero-length intervals.
Randomness comes from an optional :class:`torch.Generator` (or explicit ``noise``), so results are
reproducible.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["depth_guided_samples", "stratified_samples", "surface_samples"]


def _as_like(value: Tensor | float, like: Tensor, name: str) -> Tensor:
    t = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    try:
        return torch.broadcast_to(t, like.shape)
    except RuntimeError:
        raise ValueError(
            f"{name} has shape {tuple(t.shape)}, which does not broadcast to the rays' {tuple(like.shape)}"
        ) from None


def _draw(
    shape: tuple[int, ...],
    like: Tensor,
    generator: torch.Generator | None,
    noise: Tensor | None,
    normal: bool = False,
) -> Tensor:
    """Explicit ``noise`` (checked against ``shape``) or fresh uniform / standard-normal draws."""
    if noise is not None:
        if tuple(noise.shape) != shape:
            raise ValueError(f"noise must have shape {shape}, got {tuple(noise.shape)}")
        return noise.to(dtype=like.dtype, device=like.device)
    draw = torch.randn if normal else torch.rand
    return draw(shape, generator=generator, dtype=like.dtype, device=like.device)


def stratified_samples(
    near: Tensor,
    far: Tensor | float,
    n: int,
    *,
    generator: torch.Generator | None = None,
    noise: Tensor | None = None,
    jitter: bool = True,
) -> Tensor:
    """One uniform sample in each of ``n`` equal bins between ``near`` and ``far`` (paper eq. 1).

    ``t_i = near + (i + u_i)/n · (far − near)``, ``u_i ~ U[0, 1)``, ``i = 0 … n−1``.

    Args:
        near: ``[...]`` start of each ray's interval.
        far: ``[...]`` (or a number) end of each interval, ``far ≥ near``.
        n: number of samples (≥ 1).
        generator: random stream for the ``u_i``.
        noise: explicit ``u_i`` of shape ``[..., n]`` (overrides the generator).
        jitter: ``False`` puts every sample at its bin centre (``u_i = ½``).

    Returns:
        ``[..., n]`` sorted depths within ``[near, far]``.

    Example:
        >>> t = stratified_samples(torch.zeros(2), torch.tensor([1.0, 0.0]), 4, jitter=False)
        >>> t
        tensor([[0.1250, 0.3750, 0.6250, 0.8750],
                [0.0000, 0.0000, 0.0000, 0.0000]])
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    if not near.is_floating_point():
        raise ValueError(f"near must be a floating tensor, got {near.dtype}")
    far = _as_like(far, near, "far")
    if near.device.type == "cpu" and bool((far < near).any()):
        raise ValueError("far must not be smaller than near")
    shape = (*near.shape, n)
    u = (
        _draw(shape, near, generator, noise)
        if jitter
        else torch.full(shape, 0.5, dtype=near.dtype, device=near.device)
    )
    bins = torch.arange(n, dtype=near.dtype, device=near.device)
    frac = (bins + u) / n
    t = near.unsqueeze(-1) + frac * (far - near).unsqueeze(-1)
    return torch.minimum(t, far.unsqueeze(-1))  # guard rounding at the far end


def surface_samples(
    depth: Tensor,
    n: int,
    std: Tensor | float,
    *,
    clip: float = 3.0,
    generator: torch.Generator | None = None,
    noise: Tensor | None = None,
) -> Tensor:
    """``n`` samples from ``N(depth, std²)`` clipped to ``depth ± clip·std``, sorted (paper eq. 2).

    Args:
        depth: ``[...]`` measured surface depth of each ray.
        n: number of samples.
        std: standard deviation (paper: d_σ = 3 cm), a number or ``[...]``.
        clip: clip at this many standard deviations.
        generator, noise: the random stream, or explicit standard-normal draws ``[..., n]``.

    Example:
        >>> t = surface_samples(torch.full((1000,), 2.0), 9, 0.01, generator=torch.Generator().manual_seed(0))
        >>> bool((t - 2.0).abs().max() <= 0.03), bool((t.diff(dim=-1) >= 0).all())
        (True, True)
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    std = _as_like(std, depth, "std")
    if depth.device.type == "cpu" and bool((std < 0).any()):
        raise ValueError("std must be non-negative")
    shape = (*depth.shape, n)
    z = _draw(shape, depth, generator, noise, normal=True)
    t = depth.unsqueeze(-1) + z.clamp(-clip, clip) * std.unsqueeze(-1)
    return torch.sort(t, dim=-1).values


def depth_guided_samples(
    depth: Tensor,
    n_stratified: int,
    n_surface: int,
    *,
    near: Tensor | float = 0.0,
    far: Tensor | float,
    stratified_far: Tensor | float | None = None,
    min_depth: float = 0.0,
    surface_std: float = 0.1 / 3,
    surface_clip: float = 0.1,
    other_eps: float = 0.05,
    other: Tensor | None = None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """vMAP's depth-guided samples, ``n_stratified + n_surface`` per ray, sorted.

    Three kinds of rays (all handled in one vectorised pass):

    * **valid depth** (``depth > min_depth``) of this model's pixel (or an unknown one):
      ``n_stratified`` stratified samples from ``near`` to just before the surface
      (``depth − surface_clip``, or ``stratified_far`` where that is earlier) and ``n_surface`` samples from ``N(depth, surface_std²)`` clipped to
      ``depth ± surface_clip``;
    * **invalid depth**: all samples stratified over ``[near, far]``;
    * **another model's pixel** (``other`` True) with valid depth: the stratified samples as above,
      and ``n_surface`` stratified samples in ``[depth − surface_clip, depth + other_eps]`` — the
      samples stop just behind the other surface, so what it occludes is not carved away.

    Args:
        depth: ``[...]`` measured depth per ray (``≤ min_depth`` means invalid).
        n_stratified, n_surface: samples per part (vMAP objects: 1 and 9; background: 5 and 9).
        near: start of every ray (a number or ``[...]``), e.g. the entry into a model's box.
        far: end used for rays with invalid depth (vMAP: the largest depth in the batch).
        stratified_far: optional end of the stratified (free-space) samples of rays with valid
            depth (a number or ``[...]``, clamped to ``[near, depth − surface_clip]``), e.g. the
            exit from a model's box: a model's free space is then sampled only where the model
            is used, not all the way to a surface far behind it. ``None``: just before the surface.
        min_depth: depths at or below it are invalid.
        surface_std, surface_clip: the surface normal's standard deviation and clip (vMAP's
            released configuration: 0.1/3 m and 0.1 m).
        other_eps: how far behind another model's surface samples may go (vMAP: 0.05 m).
        other: ``[...]`` bool, True where the pixel belongs to a different model.
        generator: random stream.

    Returns:
        ``[..., n_stratified + n_surface]`` sorted depths.

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> t = depth_guided_samples(torch.tensor([2.0, 0.0]), 1, 9, far=4.0, generator=g)
        >>> t.shape, bool((t[0, 1:] - 2.0).abs().max() <= 0.1), bool((t[1] <= 4.0).all())
        (torch.Size([2, 10]), True, True)
    """
    if not depth.is_floating_point():
        raise ValueError(f"depth must be a floating tensor, got {depth.dtype}")
    for name, value in (("n_stratified", n_stratified), ("n_surface", n_surface)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"{name} must be a non-negative int, got {value!r}")
    total = n_stratified + n_surface
    if total < 1:
        raise ValueError("at least one sample per ray is needed")
    near_t = _as_like(near, depth, "near")
    far_t = torch.maximum(_as_like(far, depth, "far"), near_t)
    valid = depth > min_depth
    if other is None:
        other = torch.zeros_like(valid)
    elif other.shape != depth.shape or other.dtype != torch.bool:
        raise ValueError(
            f"other must be a bool tensor of shape {tuple(depth.shape)}, got {other.dtype} {tuple(other.shape)}"
        )

    # invalid depth: everything stratified over [near, far]
    t_invalid = stratified_samples(near_t, far_t, total, generator=generator)
    surface = torch.maximum(depth, near_t)
    before = torch.clamp(surface - surface_clip, min=near_t)
    parts = []
    if n_stratified:
        end = before
        if stratified_far is not None:
            end = torch.clamp(
                torch.minimum(before, _as_like(stratified_far, depth, "stratified_far")), min=near_t
            )
        parts.append(stratified_samples(near_t, end, n_stratified, generator=generator))
    if n_surface:
        own = surface_samples(
            surface,
            n_surface,
            surface_std,
            clip=surface_clip / surface_std if surface_std > 0 else 0.0,
            generator=generator,
        )
        own = torch.maximum(own, near_t.unsqueeze(-1))
        behind = stratified_samples(
            before, torch.maximum(surface + other_eps, before), n_surface, generator=generator
        )
        parts.append(torch.where(other.unsqueeze(-1), behind, own))
    t_valid = torch.sort(torch.cat(parts, dim=-1), dim=-1).values
    return torch.where(valid.unsqueeze(-1), t_valid, t_invalid)
