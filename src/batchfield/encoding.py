"""Positional encodings, batched over a leading model dimension, with per-model normalisation.

Three encodings, all usable for one model (``x: [*, 3]``) or stacked over ``K`` models inside a
:class:`~batchfield.ModelBank` (``x: [K, *, 3]``):

* :func:`frequency_encoding` / :class:`FrequencyEncoding` — NeRF's sin/cos bands;
* :func:`integrated_encoding` / :class:`IntegratedEncoding` — mip-NeRF's integrated positional
  encoding of Gaussians (means and diagonal or full covariances): the expected sines and cosines,
  attenuated by ``exp(-½ σ² f²)``; with zero covariance it equals the frequency encoding exactly;
* :class:`IcosahedralEncoding` — vMAP's released encoding: projections on the 21 axes of a
  subdivided icosahedron (trainable), ``sin(π 2^l ·)`` bands, split into trunk and colour features.

Every encoding takes an optional per-model ``centre`` and ``scale`` mapping each model's region to
``[-1, 1]`` first (:func:`normalize`; the paper's scale factor *s*).
"""

from __future__ import annotations

import math
from typing import Literal, cast

import torch
from torch import Tensor, nn

from ._frames import _per_model, normalize
from .engine import FourierStage
from .nn import StackedModule

__all__ = [
    "FrequencyEncoding",
    "IcosahedralEncoding",
    "IntegratedEncoding",
    "frequency_encoding",
    "frequency_feature_index",
    "icosahedron_directions",
    "integrated_encoding",
    "normalize",
]


def frequency_feature_index(
    num_frequencies: int,
    in_features: int = 3,
    *,
    layout: str = "sines_then_cosines",
    include_input: bool = True,
) -> Tensor:
    """Where each feature of :func:`frequency_encoding` sits in another codebase's layout, for
    porting the first layer's weights: ``W_ours = W_theirs[:, index]``.

    batchfield's layout (the same as nerf-pytorch's embedder) is ``[x, sin(f_0 x), cos(f_0 x),
    sin(f_1 x), cos(f_1 x), …]``: band after band, each band its ``D`` sines then its ``D``
    cosines. ``layout`` names the other one:

    * ``"sines_then_cosines"`` — mip-NeRF's ``pos_enc``: ``[x, sin(f_0 x), …, sin(f_{L-1} x),
      cos(f_0 x), …, cos(f_{L-1} x)]`` (every band's sines, then every band's cosines);
    * ``"per_coordinate"`` — coordinate after coordinate, each its bands' ``sin, cos`` pairs:
      ``[x, sin(f_0 x_0), cos(f_0 x_0), sin(f_1 x_0), …, sin(f_0 x_1), …]``;
    * ``"batchfield"`` — the identity.

    The frequencies themselves are set by :func:`frequency_encoding`'s ``base`` (π by default;
    ``base=1.0`` for the codebases above, which use ``2^l`` without π).

    Example:
        >>> x = torch.rand(5, 3)
        >>> theirs = torch.cat(  # mip-NeRF's order, 2 bands
        ...     [x] + [torch.sin(x * 2**l) for l in range(2)] + [torch.cos(x * 2**l) for l in range(2)], -1
        ... )
        >>> index = frequency_feature_index(2, layout="sines_then_cosines")
        >>> torch.equal(theirs[:, index], frequency_encoding(x, 2, base=1.0))
        True
    """
    L, D = int(num_frequencies), int(in_features)
    if L < 1 or D < 1:
        raise ValueError(f"num_frequencies and in_features must be positive, got {L} and {D}")
    offset = D if include_input else 0
    ours = []  # (band, function 0 sin / 1 cos, coordinate) of each of our encoded features
    for band in range(L):
        for fn in (0, 1):
            ours += [(band, fn, d) for d in range(D)]
    if layout == "batchfield":
        where = {key: i for i, key in enumerate(ours)}
    elif layout == "sines_then_cosines":
        where = {(b, f, d): f * L * D + b * D + d for b, f, d in ours}
    elif layout == "per_coordinate":
        where = {(b, f, d): d * 2 * L + 2 * b + f for b, f, d in ours}
    else:
        raise ValueError(
            f"layout must be 'batchfield', 'sines_then_cosines' or 'per_coordinate', got {layout!r}"
        )
    index = list(range(offset)) + [offset + where[key] for key in ours]
    return torch.tensor(index, dtype=torch.long)


def _bands(num_frequencies: int, min_exponent: int, base: float, like: Tensor) -> Tensor:
    if (
        isinstance(num_frequencies, bool)
        or not isinstance(num_frequencies, int)
        or num_frequencies < 1
    ):
        raise ValueError(f"num_frequencies must be a positive int, got {num_frequencies!r}")
    exps = torch.arange(
        min_exponent, min_exponent + num_frequencies, dtype=like.dtype, device=like.device
    )
    return base * 2.0**exps


def frequency_encoding(
    x: Tensor,
    num_frequencies: int,
    *,
    min_exponent: int = 0,
    base: float = math.pi,
    include_input: bool = True,
) -> Tensor:
    """NeRF's positional encoding: ``[x, sin(f_0 x), cos(f_0 x), sin(f_1 x), cos(f_1 x), …]``.

    Frequencies are ``f_l = base · 2^(min_exponent + l)`` for ``l = 0 … num_frequencies-1``.

    Args:
        x: ``[*, D]`` (any leading dimensions, e.g. ``[K, N, 3]``).
        num_frequencies: number of bands ``L``.
        min_exponent: exponent of the lowest band.
        base: factor of every band (NeRF: π; mip-NeRF: 1).
        include_input: prepend ``x`` itself.

    Returns:
        ``[*, D·(2L + include_input)]``; for each band the ``D`` sines, then the ``D`` cosines.

    Example:
        >>> frequency_encoding(torch.zeros(4, 3), num_frequencies=2).shape
        torch.Size([4, 15])
    """
    freqs = _bands(num_frequencies, min_exponent, base, x)
    scaled = x.unsqueeze(-2) * freqs.unsqueeze(-1)  # [*, L, D]
    feats = torch.cat([torch.sin(scaled), torch.cos(scaled)], dim=-1).flatten(-2)  # [*, L·2D]
    return torch.cat([x, feats], dim=-1) if include_input else feats


def integrated_encoding(
    mean: Tensor,
    covariance: Tensor,
    num_frequencies: int,
    *,
    min_exponent: int = 0,
    base: float = math.pi,
    include_input: bool = True,
    kind: Literal["auto", "diagonal", "full"] = "auto",
) -> Tensor:
    """mip-NeRF's integrated positional encoding of Gaussians ``N(mean, covariance)``.

    ``E[sin(f x)] = sin(f μ) exp(-½ f² σ²)`` (and the same for cos), per coordinate, with ``σ²`` the
    diagonal of the covariance. Same band layout as :func:`frequency_encoding`, so a zero covariance
    gives exactly the frequency encoding of the mean.

    Args:
        mean: ``[*, D]``.
        covariance: diagonal variances ``[*, D]`` or full covariances ``[*, D, D]``; either may
            broadcast against the points (e.g. one shared ``[D, D]`` covariance with
            ``kind="full"``).
        num_frequencies, min_exponent, base, include_input: as for :func:`frequency_encoding`
            (``include_input`` prepends the mean).
        kind: what ``covariance`` holds. ``"auto"`` reads ``[*, D]`` (the mean's shape) as
            variances and ``[*, D, D]`` (one more dimension) as full covariances, and refuses the
            one ambiguous case — a ``[.., D, D]`` covariance for ``[.., D, D]``-shaped means (e.g.
            3 points in 3-D: per-point variances, or one shared covariance?) — asking for
            ``"diagonal"`` or ``"full"``.

    Example:
        >>> mu = torch.rand(5, 3)
        >>> torch.equal(integrated_encoding(mu, torch.zeros(5, 3), 4), frequency_encoding(mu, 4))
        True
    """
    variance = _variances(mean, covariance, covariance_kind(mean, covariance, kind))
    return _damped_bands(mean, variance, num_frequencies, min_exponent, base, include_input)


def _damped_bands(
    mean: Tensor,
    variance: Tensor,
    num_frequencies: int,
    min_exponent: int,
    base: float,
    include_input: bool,
) -> Tensor:
    """The integrated encoding of means with per-coordinate variances (both ``[*, D]``)."""
    freqs = _bands(num_frequencies, min_exponent, base, mean)
    scaled = mean.unsqueeze(-2) * freqs.unsqueeze(-1)  # [*, L, D]
    damping = torch.exp(-0.5 * variance.unsqueeze(-2) * freqs.square().unsqueeze(-1))
    feats = torch.cat([torch.sin(scaled) * damping, torch.cos(scaled) * damping], dim=-1).flatten(
        -2
    )
    return torch.cat([mean, feats], dim=-1) if include_input else feats


def _variances(mean: Tensor, covariance: Tensor, kind: Literal["diagonal", "full"]) -> Tensor:
    """The per-coordinate variances ``[*, D]`` (the mean's shape) of ``covariance``."""
    variance = torch.diagonal(covariance, dim1=-2, dim2=-1) if kind == "full" else covariance
    try:
        variance = variance.expand_as(mean)
    except RuntimeError:
        raise ValueError(
            f"{kind} covariance of shape {tuple(covariance.shape)} does not broadcast against "
            f"a mean of shape {tuple(mean.shape)}"
        ) from None
    if not torch._C._functorch.is_batchedtensor(variance) and (variance < 0).any():
        # (under torch.vmap the check would be data-dependent control flow: skipped there)
        raise ValueError("covariance has negative variances")
    return variance


def covariance_kind(
    mean: Tensor, covariance: Tensor, kind: str = "auto"
) -> Literal["diagonal", "full"]:
    """Resolve :func:`integrated_encoding`'s ``kind`` (see there); ``ValueError`` when ``"auto"``
    cannot tell, or when the shape does not fit the kind asked for."""
    D = mean.shape[-1]
    if kind not in ("auto", "diagonal", "full"):
        raise ValueError(f"kind must be 'auto', 'diagonal' or 'full', got {kind!r}")
    if kind == "full":
        if covariance.dim() < 2 or covariance.shape[-2:] != (D, D):
            raise ValueError(
                f"full covariances must be [..., {D}, {D}], got {tuple(covariance.shape)}"
            )
        return "full"
    if kind == "diagonal":
        if covariance.dim() < 1 or covariance.shape[-1] != D:
            raise ValueError(f"variances must be [..., {D}], got {tuple(covariance.shape)}")
        return "diagonal"
    if covariance.shape == (*mean.shape, D):
        return "full"
    if covariance.shape == mean.shape:
        if mean.dim() >= 2 and mean.shape[-2] == D:
            raise ValueError(
                f"a covariance of shape {tuple(covariance.shape)} for means of shape "
                f"{tuple(mean.shape)} is ambiguous (per-point variances, or one shared {D}x{D} "
                "covariance?): pass kind='diagonal' or kind='full'"
            )
        return "diagonal"
    raise ValueError(
        f"covariance has shape {tuple(covariance.shape)}; expected {tuple(mean.shape)} (diagonal) "
        f"or {tuple((*mean.shape, D))} (full) for a mean of shape {tuple(mean.shape)}, or give "
        "kind= for one that broadcasts"
    )


class FrequencyEncoding(nn.Module):
    """Module form of :func:`frequency_encoding` with per-model normalisation.

    Example:
        >>> enc = FrequencyEncoding(num_frequencies=6)
        >>> enc.out_features
        39
        >>> x = torch.rand(2, 100, 3) * 4  # two models
        >>> enc(x, centre=torch.tensor([[2.0, 2, 2], [1, 1, 1]]), scale=torch.tensor([[2.0], [3.0]])).shape
        torch.Size([2, 100, 39])
    """

    def __init__(
        self,
        num_frequencies: int,
        *,
        in_features: int = 3,
        min_exponent: int = 0,
        base: float = math.pi,
        include_input: bool = True,
    ) -> None:
        super().__init__()
        _bands(num_frequencies, min_exponent, base, torch.zeros(()))
        self.num_frequencies, self.min_exponent, self.base = num_frequencies, min_exponent, base
        self.include_input, self.in_features = include_input, in_features
        self.out_features = in_features * (2 * num_frequencies + int(include_input))
        self._eye: dict[torch.dtype, Tensor] = {}

    def engine_stage(self, dtype: torch.dtype) -> tuple | None:
        """This encoding as the fused engine's stage: ``(FourierStage, arguments)`` with
        ``arguments`` the pieces of the one tensor it returns (see
        :class:`~batchfield.engine.FourierStage`); what :class:`~batchfield.nn.Chain` runs."""
        return _frequency_stage(self, dtype)

    def forward(
        self, x: Tensor, centre: Tensor | None = None, scale: Tensor | float | None = None
    ) -> Tensor:
        """Encode points ``x: [*, in_features]`` (in a bank ``[S, N, in_features]``).

        Args:
            x: the points.
            centre, scale: optional per-model normalisation ``(x - centre) / scale`` before the
                encoding (``[S, D]`` / ``[S, 1]`` in a bank, or broadcastable tensors / floats).

        Returns:
            ``[*, out_features]``: ``[x, sin(f_0 x), cos(f_0 x), …]`` as :func:`frequency_encoding`.
        """
        if centre is not None or scale is not None:
            x = normalize(x, centre, scale)
        return frequency_encoding(
            x,
            self.num_frequencies,
            min_exponent=self.min_exponent,
            base=self.base,
            include_input=self.include_input,
        )


def _frequency_stage(enc: FrequencyEncoding, dtype: torch.dtype) -> tuple:
    eye = enc._eye.get(dtype)
    if eye is None:
        eye = enc._eye[dtype] = torch.eye(enc.in_features, dtype=dtype)
    stage = FourierStage(
        eye, enc.base * 2.0**enc.min_exponent, (0, enc.num_frequencies), cosines=True
    )
    return stage, ((0, 1),) if enc.include_input else ((1,),)


class IntegratedEncoding(FrequencyEncoding):
    """Module form of :func:`integrated_encoding`; the covariance is scaled with the points.

    With a per-model ``scale`` s, points are divided by s, so variances are divided by s².

    Example:
        >>> enc = IntegratedEncoding(num_frequencies=4)
        >>> enc(torch.rand(10, 3), torch.full((10, 3), 1e-4)).shape
        torch.Size([10, 27])
    """

    def engine_stage(self, dtype: torch.dtype) -> tuple | None:
        """The frequency encoding's stage (:meth:`FrequencyEncoding.engine_stage`); with the
        variances from :meth:`engine_inputs` the engine damps its bands, so that
        :class:`~batchfield.nn.Chain` runs the integrated encoding in the engine too."""
        return _frequency_stage(self, dtype)

    def engine_inputs(
        self,
        mean: Tensor,
        covariance: Tensor,
        centre: Tensor | None = None,
        scale: Tensor | float | None = None,
        kind: Literal["auto", "diagonal", "full"] = "auto",
    ) -> tuple[Tensor, Tensor]:
        """The engine stage's inputs for :meth:`forward`'s arguments: ``(points, variances)``,
        the normalised means and their per-coordinate variances, both of the mean's shape."""
        kind = covariance_kind(mean, covariance, kind)
        if centre is not None or scale is not None:
            mean_n = normalize(mean, centre, scale)
            if scale is not None:
                s = _per_model(scale, mean, "scale")
                if kind == "diagonal":
                    covariance = covariance / s**2
                else:
                    s = s.expand_as(mean) if s.dim() else s
                    covariance = covariance / (
                        s.unsqueeze(-1) * s.unsqueeze(-2) if s.dim() else s**2
                    )
            mean = mean_n
        return mean, _variances(mean, covariance, kind)

    def forward(  # type: ignore[override]
        self,
        mean: Tensor,
        covariance: Tensor,
        centre: Tensor | None = None,
        scale: Tensor | float | None = None,
        kind: Literal["auto", "diagonal", "full"] = "auto",
    ) -> Tensor:
        """Encode Gaussians ``N(mean, covariance)`` (see :func:`integrated_encoding`).

        Args:
            mean: ``[*, D]`` (in a bank ``[S, N, D]``).
            covariance: variances ``[*, D]`` or covariances ``[*, D, D]`` (``kind``).
            centre, scale: optional per-model normalisation ``(x - centre) / scale``
                (``[S, D]`` / ``[S, 1]`` or scalars); covariances are divided by ``scale²``.
            kind: ``"auto"``, ``"diagonal"`` or ``"full"`` (see :func:`integrated_encoding`).

        Returns:
            ``[*, out_features]``.
        """
        mean, variance = self.engine_inputs(mean, covariance, centre, scale, kind)
        return _damped_bands(
            mean, variance, self.num_frequencies, self.min_exponent, self.base, self.include_input
        )


def icosahedron_directions(dtype: torch.dtype = torch.float32) -> Tensor:
    """The 21 axes of a once-subdivided icosahedron: ``[21, 3]`` unit vectors.

    The 12 vertices of an icosahedron and the 30 midpoints of its edges, projected onto the sphere,
    are 42 points in 21 antipodal pairs; one direction per pair is kept (the one whose first non-zero
    coordinate is positive), ordered lexicographically.

    Example:
        >>> d = icosahedron_directions()
        >>> d.shape, torch.allclose(d.norm(dim=1), torch.ones(21))
        (torch.Size([21, 3]), True)
    """
    phi = (1 + 5**0.5) / 2
    verts = []
    for a in (-1.0, 1.0):
        for b in (-phi, phi):
            verts += [(0.0, a, b), (a, b, 0.0), (b, 0.0, a)]
    v = torch.tensor(verts, dtype=torch.float64)
    v = v / v.norm(dim=1, keepdim=True)
    dist = torch.cdist(v, v)
    edge = dist[dist > 1e-9].min()
    i, j = torch.nonzero(torch.triu((dist - edge).abs() < 1e-9, diagonal=1), as_tuple=True)
    mids = v[i] + v[j]
    points = torch.cat([v, mids / mids.norm(dim=1, keepdim=True)])  # 12 + 30 = 42
    first = torch.where(points.abs() > 1e-9, points, torch.zeros_like(points))
    sign = torch.sign(first[torch.arange(42), (first != 0).int().argmax(dim=1)])
    axes = torch.unique(torch.round(points * sign.unsqueeze(1), decimals=12), dim=0)
    if axes.shape != (21, 3):  # pragma: no cover - a geometric invariant
        raise RuntimeError(f"expected 21 icosahedral axes, found {axes.shape[0]}")
    return axes.to(dtype)


class IcosahedralEncoding(StackedModule):
    """vMAP's encoding: sines of projections on the 21 icosahedral axes, split for two heads.

    Features, frequency-major as in vMAP's released code, for bands ``l = 0 … L``:
    ``[x (3), sin(π 2^0 d·x) (21), sin(π 2^1 d·x) (21), …, sin(π 2^L d·x) (21)]``. The first
    ``3 + 21·(min(L, 3) + 1)`` features feed the occupancy trunk, the rest the colour head
    (:attr:`trunk_features`, :attr:`colour_features`; vMAP: L = 5 → 87 and 42).

    The directions are a parameter ``[21, 3]`` (trained, as in vMAP; ``trainable=False`` makes it a
    buffer). In a bank each model has its own copy (``[K, 21, 3]``). All (band, direction)
    projections are computed by one batched product with the band frequencies folded into the
    directions, and the trunk and colour sines are produced as separate tensors — so the forward
    returns pieces that :class:`~batchfield.nn.OccupancyColourMLP` consumes without any
    concatenation.

    Args:
        num_frequencies: number of bands ``L + 1`` (vMAP: 6).
        trunk_frequencies: bands that feed the trunk (vMAP: 4).
        trainable: train the directions.

    Returns:
        ``forward(x, centre=None, scale=None)`` → ``((x_normalised, trunk_sines), colour_sines)``;
        :meth:`features` gives the concatenated ``[*, 3 + 21·(L+1)]`` tensor.

    Example:
        >>> enc = IcosahedralEncoding()
        >>> (xyz, trunk), colour = enc(torch.rand(64, 3))
        >>> xyz.shape, trunk.shape, colour.shape
        (torch.Size([64, 3]), torch.Size([64, 84]), torch.Size([64, 42]))
        >>> enc.trunk_features, enc.colour_features, enc.out_features
        (87, 42, 129)
    """

    def __init__(
        self, num_frequencies: int = 6, trunk_frequencies: int = 4, *, trainable: bool = True
    ) -> None:
        super().__init__()
        _bands(num_frequencies, 0, math.pi, torch.zeros(()))
        if not 1 <= trunk_frequencies <= num_frequencies:
            raise ValueError(
                f"trunk_frequencies must lie in 1 … {num_frequencies}, got {trunk_frequencies}"
            )
        self.num_frequencies, self.trunk_frequencies = num_frequencies, trunk_frequencies
        directions = icosahedron_directions()
        if trainable:
            self.directions = nn.Parameter(directions)
        else:
            self.register_buffer("directions", directions)
        self.register_buffer(
            "freqs", math.pi * 2.0 ** torch.arange(num_frequencies, dtype=torch.float64)
        )
        n = directions.shape[0]
        self.trunk_features = 3 + n * trunk_frequencies
        self.colour_features = n * (num_frequencies - trunk_frequencies)
        self.out_features = 3 + n * num_frequencies

    def reset_parameters(self) -> None:
        """Reset the directions to the icosahedral axes."""
        with torch.no_grad():
            self.directions.copy_(icosahedron_directions(self.directions.dtype))

    def engine_stage(self, dtype: torch.dtype) -> tuple | None:
        """This encoding as the fused engine's stage: ``(FourierStage, arguments)``, the arguments
        ``((x, trunk bands), (colour bands,))`` as pieces (see
        :class:`~batchfield.engine.FourierStage`)."""
        if self.directions.dtype != dtype:
            return None
        T, F = self.trunk_frequencies, self.num_frequencies
        groups = (0, T, F) if F > T else (0, T)
        stage = FourierStage(self.directions, math.pi, groups, cosines=False)
        return stage, ((0, 1), (2,) if F > T else ())

    def _sines(self, x: Tensor, bands: slice) -> Tensor:
        d: Tensor = self.directions  # [21, 3] or [K, 21, 3]
        f = cast(Tensor, self.freqs)[bands].to(x.dtype)
        wf = (f.view(-1, 1, 1) * d.unsqueeze(-3)).flatten(-3, -2)  # [B·21, 3] or [K, B·21, 3]
        if d.dim() == 2:
            return torch.sin(x @ wf.transpose(-1, -2))
        flat = x.reshape(x.shape[0], -1, 3)
        out = torch.sin(torch.bmm(flat, wf.transpose(1, 2)))
        return out.reshape(*x.shape[:-1], out.shape[-1])

    def forward(
        self, x: Tensor, centre: Tensor | None = None, scale: Tensor | float | None = None
    ) -> tuple[tuple[Tensor, Tensor], Tensor]:
        """Encode points ``x: [*, 3]`` (in a bank ``[S, N, 3]``), optionally normalised first.

        Args:
            x: the points.
            centre, scale: per-model normalisation ``(x - centre) / scale`` (see
                :func:`normalize`).

        Returns:
            ``((x, trunk), colour)``: the normalised points ``[*, 3]``, the trunk bands
            ``[*, 21·trunk_frequencies]`` and the colour bands
            ``[*, 21·(num_frequencies - trunk_frequencies)]`` — the pieces
            :class:`~batchfield.nn.OccupancyColourMLP` takes without concatenating them.
        """
        x = normalize(x, centre, scale)
        if self.directions.dim() == 3 and (x.dim() < 2 or x.shape[0] != self.directions.shape[0]):
            raise ValueError(
                f"points have shape {tuple(x.shape)} but the encoding holds {self.directions.shape[0]} models"
            )
        trunk = self._sines(x, slice(0, self.trunk_frequencies))
        colour = self._sines(x, slice(self.trunk_frequencies, self.num_frequencies))
        return (x, trunk), colour

    def features(
        self, x: Tensor, centre: Tensor | None = None, scale: Tensor | float | None = None
    ) -> Tensor:
        """All features concatenated, ``[*, 3 + 21·num_frequencies]`` (trunk first, then colour)."""
        (xyz, trunk), colour = self(x, centre, scale)
        return torch.cat([xyz, trunk, colour], dim=-1)
