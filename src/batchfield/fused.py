"""vMAP's object model as one module, and the build of batchfield's fused CPU engine.

:class:`OccupancyColourField` is :class:`~batchfield.encoding.IcosahedralEncoding` followed by
:class:`~batchfield.nn.OccupancyColourMLP` — vMAP's per-object field — as a single
:class:`~batchfield.nn.StackedModule` with the same parameter names as the two modules composed by
hand. Evaluated with stacked parameters on the CPU (inside a :class:`~batchfield.ModelBank`), it
runs as one program of the fused engine (:mod:`batchfield.engine`) — the encoding as the engine's
Fourier stage (21 trainable directions, sines only, its bands split between the trunk and the
colour head), the decoder as its layers — the same engine that runs every other stacked field;
there is no kernel of its own.

:func:`fused_kernel` (re-exported from :mod:`batchfield._backend`, the engine's build) compiles
the engine's C++ source on first use and caches it; when it cannot be built, the layer path runs
and says why; ``BATCHFIELD_FUSED=0`` in the environment turns the engine off.

Same arithmetic, summed in another order, so the results equal the layer path's to rounding
(float64: ~1e-15; the property tests compare both with a per-model reference, in float32 too).
On CUDA, inside :func:`torch.vmap`, for a single unstacked model, or when the points require a
gradient, the layer path runs. Benchmarks: ``docs/performance.md``.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

from ._backend import fused_kernel, fused_kernel_error
from .encoding import IcosahedralEncoding, normalize
from .engine import engine_unavailable, run_program, say_once
from .nn import OccupancyColourMLP, StackedModule
from .nn.base import InitSpec, normalize_points, run_packed
from .packed import PackedUnavailable

__all__ = ["OccupancyColourField", "fused_kernel", "fused_kernel_error"]

log = logging.getLogger(__name__)


class OccupancyColourField(StackedModule):
    """vMAP's object field: icosahedral encoding → occupancy/colour MLP, fused on the CPU.

    Parameters are named as in ``encoding = IcosahedralEncoding(...)`` plus
    ``decoder = OccupancyColourMLP(...)`` (``encoding.directions``,
    ``decoder.trunk.layers.0.weight``, …), so weights and bank checkpoints move freely between
    this module and the two composed by hand.

    Args:
        hidden_features: width of every hidden layer (vMAP: 32 per object, 128 for the background).
        num_layers: hidden layers of the occupancy trunk (vMAP: 4).
        num_frequencies: encoding bands ``sin(π 2^l ·)``, ``l = 0 … num_frequencies-1`` (vMAP: 6).
        trunk_frequencies: bands that feed the trunk; the rest feed the colour head (vMAP: 4).
        skip_layers: trunk layers that re-read the trunk input (vMAP: ``(2,)``).
        init: initialisation of every linear layer (vMAP: Xavier normal).
        trainable_directions: train the encoding's 21 directions (vMAP: yes).
        fused: ``None`` — use the fused kernel where it applies and builds; ``True`` — require it
            (a stacked CPU evaluation raises if the kernel is unavailable); ``False`` — never.

    Shapes:
        ``x: [*, 3]`` (one model) or ``[K, *, 3]`` (stacked) → ``(logit [..., 1], rgb [..., 3])``.

    Example:
        >>> import batchfield as bf
        >>> bank = bf.ModelBank(OccupancyColourField, capacity=4, seed=0)
        >>> ids = bank.add(4)
        >>> logit, rgb = bank(torch.rand(4, 120, 10, 3) * 2 - 1)  # 120 rays x 10 samples each
        >>> logit.shape, rgb.shape
        (torch.Size([4, 120, 10, 1]), torch.Size([4, 120, 10, 3]))
        >>> bank.parameters_per_model()  # vMAP's 11,300 decoder weights + 63 directions
        11363
    """

    def __init__(
        self,
        hidden_features: int = 32,
        num_layers: int = 4,
        *,
        num_frequencies: int = 6,
        trunk_frequencies: int = 4,
        skip_layers: Sequence[int] = (2,),
        init: InitSpec = "xavier_normal",
        trainable_directions: bool = True,
        fused: bool | None = None,
    ) -> None:
        super().__init__()
        if fused not in (None, True, False):
            raise ValueError(f"fused must be None, True or False, got {fused!r}")
        self.encoding = IcosahedralEncoding(
            num_frequencies, trunk_frequencies, trainable=trainable_directions
        )
        self.decoder = OccupancyColourMLP(
            self.encoding.trunk_features,
            self.encoding.colour_features,
            hidden_features,
            num_layers,
            skip_layers=skip_layers,
            init=init,
        )
        self.fused = fused

    def rescale_inputs_(self, weights: Mapping[str, Tensor], factor: float | Tensor) -> None:
        """Re-express fields of this architecture in a frame ``factor`` times larger, in place:
        afterwards the field at ``x / factor`` is what it was at ``x`` (to float rounding), so a
        caller can enlarge a field's normalisation ``scale`` by ``factor`` without moving its
        surface.

        The coordinates reach the field only through the encoding's directions (``sin(π 2^l
        d·x)``) and the raw ``x`` columns of the trunk's first layer and skip layers; those are
        multiplied by ``factor``, nothing else changes. Optimiser moments are left alone (Adam's
        step depends on their ratio, which a uniformly rescaled gradient keeps).

        Args:
            weights: one model's parameters, or a stack's with a leading model dimension, by
                dotted name — e.g. ``bank.params[i].flatten_keys(".")`` (aliases of a bank's
                weights) or ``dict(field.named_parameters())``; changed in place, without gradient.
            factor: ``> 0``: a number, or a tensor ``[K]`` for a stack of ``K`` models.

        Raises:
            ValueError: if ``factor`` is not finite and positive, or the weights hold no
                trainable directions (frozen directions are a buffer shared by every model and
                cannot absorb a per-model factor).

        Example:
            >>> field = OccupancyColourField()
            >>> x = torch.rand(5, 3) * 0.2 - 0.1
            >>> before = field(x)[0]
            >>> field.rescale_inputs_(dict(field.named_parameters()), 2.0)
            >>> torch.allclose(field(x / 2.0)[0], before, atol=1e-5)
            True
        """
        f = torch.as_tensor(factor, dtype=torch.float64).detach()
        if f.dim() > 1 or not bool(torch.isfinite(f).all()) or not bool((f > 0).all()):
            raise ValueError(
                f"rescale_inputs_: factor must be a finite number > 0 (or [K] of them), got {factor!r}"
            )
        if "encoding.directions" not in weights:
            raise ValueError(
                "rescale_inputs_: the weights hold no 'encoding.directions' (frozen directions "
                "cannot absorb the factor); got " + ", ".join(sorted(weights))
            )
        trunk = self.decoder.trunk
        targets = [
            ("encoding.directions", None),
            ("decoder.trunk.layers.0.weight", 0),
            *(
                (f"decoder.trunk.layers.{i}.weight", trunk.hidden_features)
                for i in trunk.skip_layers
            ),
        ]
        for name, _ in targets:  # every check before any weight changes
            w = weights[name]
            if f.dim() and (w.dim() != 3 or w.shape[0] != f.shape[0]):
                raise ValueError(
                    f"rescale_inputs_: factor has shape {tuple(f.shape)} but {name} has shape "
                    f"{tuple(w.shape)} (expected [K, …] with K = {f.shape[0]})"
                )
        with torch.no_grad():
            for name, start in targets:
                w = weights[name]
                ff = f.to(dtype=w.dtype, device=w.device)
                ff = ff.view(-1, 1, 1) if ff.dim() else ff
                if start is None:
                    w.mul_(ff)  # every projection d·x
                else:
                    w[..., start : start + 3].mul_(ff)  # the raw x columns

    def _program(self, x: Tensor) -> tuple:
        """``(stage, layers, outputs)``: this field as one program of the engine."""
        stage_args = self.encoding.engine_stage(x.dtype)
        if stage_args is None:
            return None, None, None
        stage, arguments = stage_args
        layers, outputs = self.decoder.program_of_arguments(arguments, base=len(stage.groups))
        return stage, layers, outputs

    def packed_forward(
        self,
        counts: Tensor,
        x: Tensor,
        centre: Tensor | None = None,
        scale: Tensor | float | None = None,
    ) -> tuple[Tensor, Tensor]:
        """The field on packed points ``x [rows, 3]`` grouped by model (``counts[k]`` rows of
        model ``k``; ``centre`` / ``scale`` per point), in the engine: what
        ``ModelBank(..., model_ids=...)`` calls (:mod:`batchfield.packed`)."""
        if self.fused is False:
            raise PackedUnavailable("OccupancyColourField(fused=False)")
        if x.dim() != 2:
            raise PackedUnavailable("the engine takes packed points [rows, 3]")
        x = normalize_points(x, {"centre": centre, "scale": scale})
        stage, layers, outputs = self._program(x)
        if stage is None:
            raise PackedUnavailable(f"the encoding's directions are not {x.dtype}")
        logit, rgb = run_packed([x], layers, outputs, counts, stage)
        return logit, rgb

    def forward(
        self, x: Tensor, centre: Tensor | None = None, scale: Tensor | float | None = None
    ) -> tuple[Tensor, Tensor]:
        """Occupancy logit and colour of points ``x`` (normalised by ``centre`` / ``scale`` first,
        as in :func:`~batchfield.encoding.normalize`)."""
        if centre is not None or scale is not None:
            x = normalize(x, centre, scale)  # a centre / scale with a gradient makes x need one
        weight = self.decoder.colour_out.weight
        if self.fused is not False and weight.dim() == 3 and x.dim() >= 2:
            lead = x.shape[:-1]
            flat = x.reshape(x.shape[0], -1, x.shape[-1])
            stage, layers, outputs = self._program(x)
            if stage is None:
                reason: str | None = f"the encoding's directions are not {x.dtype}"
            else:
                reason = engine_unavailable([flat], layers, stage)
            if reason is None:
                logit, rgb = run_program([flat], layers, outputs, stage)
                if x.dim() == 3:
                    return logit, rgb
                return logit.reshape(*lead, 1), rgb.reshape(*lead, 3)
            if self.fused is True:
                raise RuntimeError(
                    f"OccupancyColourField(fused=True): the engine does not apply: {reason}"
                )
            unavailable = fused_kernel() is None
            if unavailable and not getattr(OccupancyColourField, "_warned", False):
                OccupancyColourField._warned = True  # type: ignore[attr-defined]
                warnings.warn(
                    f"batchfield's fused kernel is unavailable ({fused_kernel_error()}); "
                    "OccupancyColourField uses the (slower) layer path",
                    RuntimeWarning,
                    stacklevel=2,
                )
            elif not unavailable:
                say_once("OccupancyColourField", reason)
        trunk, colour = self.encoding(x)
        return self.decoder(trunk, colour)
