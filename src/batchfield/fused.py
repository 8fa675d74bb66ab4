"""vMAP's object model as one module, with a fused CPU kernel for many stacked models.

:class:`OccupancyColourField` is :class:`~batchfield.encoding.IcosahedralEncoding` followed by
:class:`~batchfield.nn.OccupancyColourMLP` — vMAP's per-object field — as a single
:class:`~batchfield.nn.StackedModule` with the same parameter names as the two modules composed by
hand. Evaluated with stacked parameters on the CPU (inside a :class:`~batchfield.ModelBank`), its
forward and backward run in a small C++ kernel instead of through autograd layer by layer:

* the ``K`` models are shared out over the threads, and each model's whole forward (or backward)
  runs on one thread on its own ``[N, width]`` matrices, which stay in that core's cache — where
  the layer path streams ``[K, N, width]`` tensors through memory once per operation and runs the
  per-model products through batched GEMM, which is slow at these skinny shapes;
* every product runs in one register-tiled micro-kernel (AVX-512, float32) with no packing of
  its operands, bias and ReLU applied in its store; the heads and the ReLU backward are single
  passes over rows in cache, and the encoding's higher bands come from the double-angle recursion
  (``sin 2a = 2 sin a cos a``), which also hands the backward its cosines. Without AVX-512, and in
  float64, the products run through ``at::mm``.

Same arithmetic, summed in another order, so the results equal the layer path's to rounding
(float64: ~1e-15; the property tests compare both with a per-model reference, in float32 too).
The kernel is compiled on first use with :func:`torch.utils.cpp_extension.load` (a C++ compiler
and ``ninja``, a dependency of batchfield, are needed; the build takes ~40 s once and is cached).
When it cannot be built, the module warns once and uses the layer path; ``BATCHFIELD_FUSED=0`` in
the environment turns the kernel off.

On CUDA, inside :func:`torch.vmap`, for a single unstacked model, or when the points require a
gradient, the layer path runs. Benchmarks: ``docs/performance.md``.
"""

from __future__ import annotations

import itertools
import logging
import os
import shutil
import threading
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from .encoding import IcosahedralEncoding, normalize
from .nn import InitSpec, OccupancyColourMLP, StackedModule

__all__ = ["OccupancyColourField", "fused_kernel", "fused_kernel_error"]

log = logging.getLogger(__name__)

_SOURCE = Path(__file__).with_name("csrc") / "object_field.cpp"
_lock = threading.Lock()
_kernel: Any = None
_error: str | None = None
_tried = False


def _disabled_by_env() -> bool:
    return os.environ.get("BATCHFIELD_FUSED", "1").strip().lower() in ("0", "false", "no", "off")


_AVX512_FLAGS = [
    "-mavx512f",
    "-mavx512vl",
    "-mavx512bw",
    "-mavx512dq",
    "-mfma",
    "-mavx2",
]


def _build_variant() -> tuple[str, list[str]]:
    """The extension's name and instruction-set flags for this CPU: with AVX-512 the float32
    products run in the kernel's own micro-kernel; the name keeps the builds for different CPUs
    apart in torch's extension cache (a shared cache on a mixed cluster stays safe)."""
    if _cpu_capability() == "AVX512":
        return "batchfield_object_field_avx512", _AVX512_FLAGS
    return "batchfield_object_field", []


def _cpu_capability() -> str:
    try:
        return str(torch.backends.cpu.get_cpu_capability())
    except Exception:  # very old or unusual builds: take the portable variant
        return "DEFAULT"


def fused_kernel() -> Any | None:
    """The compiled C++ kernel, building it on first call; ``None`` when it is unavailable.

    Unavailable means: ``BATCHFIELD_FUSED=0`` is set, or the build failed (no C++ compiler, no
    ``ninja``, ...). :func:`fused_kernel_error` then says why. On a CPU with AVX-512 the build
    includes the float32 micro-kernel (``kernel.own_gemm_used()``); its product is exposed as
    ``kernel.gemm(C, A, B, accumulate=False, bias=None, relu=False)`` for tests and benchmarks,
    ``kernel.set_own_gemm(False)`` runs the float32 products through ``at::mm`` instead, and
    ``kernel.set_chunk_rows(n)`` sets how many rows of a model the kernel takes at a time (1024;
    it returns the previous value).

    Example:
        >>> kernel = fused_kernel()
        >>> kernel is None or hasattr(kernel, "forward")
        True
    """
    global _kernel, _error, _tried
    if _disabled_by_env():
        return None
    with _lock:
        if _tried:
            return _kernel
        _tried = True
        try:
            if shutil.which("ninja") is None:  # the ninja wheel's binary, when not on PATH
                import ninja  # type: ignore[import-not-found]

                os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")
            from torch.utils.cpp_extension import load

            name, isa_flags = _build_variant()
            log.info("building batchfield's fused kernel %s (once; cached by torch)", name)
            _kernel = load(
                name=name,
                sources=[str(_SOURCE)],
                extra_cflags=["-O3", "-fopenmp", *isa_flags],
                extra_ldflags=["-fopenmp"],
                verbose=False,
            )
        except Exception as exc:  # any build failure means: fall back to the layer path
            _error = f"{type(exc).__name__}: {exc}".strip()
            _kernel = None
        return _kernel


def fused_kernel_error() -> str | None:
    """Why :func:`fused_kernel` is unavailable (``None`` if it is available or was not tried)."""
    if _disabled_by_env():
        return "disabled by BATCHFIELD_FUSED=0"
    return _error


class _FusedField(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx: Any,
        x: Tensor,
        directions: Tensor,
        kernel: Any,
        freqs: list[float],
        trunk_bands: int,
        skips: list[int],
        *params: Tensor,
    ) -> tuple[Tensor, Tensor]:
        logit, rgb, hidden, colour_hidden = kernel.forward(
            x, directions, freqs, trunk_bands, list(params), skips, True
        )
        ctx.save_for_backward(x, directions, hidden, colour_hidden, rgb, *params)
        ctx.meta = (kernel, freqs, trunk_bands, skips)
        return logit, rgb

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad_logit: Tensor | None, grad_rgb: Tensor | None) -> tuple:
        x, directions, hidden, colour_hidden, rgb, *params = ctx.saved_tensors
        kernel, freqs, trunk_bands, skips = ctx.meta
        grad_logit = (
            torch.zeros_like(rgb[..., :1]) if grad_logit is None else grad_logit.contiguous()
        )
        grad_rgb = torch.zeros_like(rgb) if grad_rgb is None else grad_rgb.contiguous()
        need_dirs = bool(ctx.needs_input_grad[1])
        grads = kernel.backward(
            grad_logit,
            grad_rgb,
            x,
            directions,
            freqs,
            trunk_bands,
            list(params),
            skips,
            hidden,
            colour_hidden,
            rgb,
            need_dirs,
        )
        param_grads = [g if need else None for g, need in zip(grads[1:], ctx.needs_input_grad[6:])]
        return (None, grads[0] if need_dirs else None, None, None, None, None, *param_grads)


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
        trunk = self.decoder.trunk
        self._param_names = [
            f"decoder.trunk.layers.{i}.{n}"
            for i in range(len(trunk.layers))
            for n in ("weight", "bias")
        ] + [
            f"decoder.{m}.{n}"
            for m in ("trunk.head", "colour_hidden", "colour_out")
            for n in ("weight", "bias")
        ]
        # (module path, ".", attribute): read at call time, so a bank's swapped stacks are seen
        self._param_paths = [name.rpartition(".") for name in self._param_names]

    def _fused_reason(self, x: Tensor) -> str | None:
        """Why the fused kernel does not apply to this call (``None``: it applies)."""
        weight = self.decoder.colour_out.weight
        if weight.dim() != 3:
            return "the parameters are not stacked (a single model, or inside torch.vmap)"
        if x.device.type != "cpu":
            return f"the points are on {x.device}"
        if x.dtype not in (torch.float32, torch.float64):
            return f"dtype {x.dtype}"
        if x.requires_grad:
            return "the points require a gradient"
        if x.dim() < 2 or x.shape[0] != weight.shape[0]:
            return "the points' first dimension is not the models'"
        d = self.decoder
        if not (
            type(d.activation) is nn.ReLU
            and type(d.trunk.activation) is nn.ReLU
            and type(d.trunk.output_activation) is nn.Identity
        ):
            return "the decoder's activations are not ReLU"
        if any(layer.bias is None for layer in (*d.trunk.layers, d.trunk.head)):
            return "a layer has no bias"
        return None

    def forward(
        self, x: Tensor, centre: Tensor | None = None, scale: Tensor | float | None = None
    ) -> tuple[Tensor, Tensor]:
        """Occupancy logit and colour of points ``x`` (normalised by ``centre`` / ``scale`` first,
        as in :func:`~batchfield.encoding.normalize`)."""
        if centre is not None or scale is not None:
            x = normalize(x, centre, scale)  # a centre / scale with a gradient makes x need one
        if self.fused is not False:
            reason = self._fused_reason(x)
            kernel = fused_kernel() if reason is None else None
            if kernel is not None:
                return self._forward_fused(kernel, x)
            if self.fused is True and reason is None:
                raise RuntimeError(
                    f"OccupancyColourField(fused=True): the fused kernel is unavailable "
                    f"({fused_kernel_error()})"
                )
            if reason is None and not getattr(OccupancyColourField, "_warned", False):
                OccupancyColourField._warned = True
                warnings.warn(
                    f"batchfield's fused kernel is unavailable ({fused_kernel_error()}); "
                    "OccupancyColourField uses the (slower) layer path",
                    RuntimeWarning,
                    stacklevel=2,
                )
        trunk, colour = self.encoding(x)
        return self.decoder(trunk, colour)

    def _forward_fused(self, kernel: Any, x: Tensor) -> tuple[Tensor, Tensor]:
        enc = self.encoding
        lead = x.shape[:-1]
        flat = x.reshape(x.shape[0], -1, 3).contiguous()
        dtype = flat.dtype
        params = [getattr(self.get_submodule(m), n) for m, _, n in self._param_paths]
        for name, p in zip(["encoding.directions", *self._param_names], [enc.directions, *params]):
            if p.dtype != dtype:
                raise ValueError(f"parameter {name} has dtype {p.dtype} but the points {dtype}")
        freqs = enc.freqs.tolist()
        if any(b != 2.0 * a for a, b in itertools.pairwise(freqs)):
            raise ValueError(f"the encoding's bands must double from one to the next, got {freqs}")
        skips = list(self.decoder.trunk.skip_layers)
        directions = enc.directions
        if directions.dim() == 2:  # frozen directions: one shared buffer
            directions = directions.expand(flat.shape[0], -1, -1)
        if not (
            torch.is_grad_enabled()
            and (enc.directions.requires_grad or any(p.requires_grad for p in params))
        ):  # inference: nothing is saved, memory does not grow with the number of models
            logit, rgb, *_ = kernel.forward(
                flat,
                directions.contiguous(),
                freqs,
                enc.trunk_frequencies,
                [p.contiguous() for p in params],
                skips,
                False,
            )
            return logit.reshape(*lead, 1), rgb.reshape(*lead, 3)
        logit, rgb = _FusedField.apply(
            flat,
            directions.contiguous(),
            kernel,
            freqs,
            enc.trunk_frequencies,
            skips,
            *(p.contiguous() for p in params),
        )
        return logit.reshape(*lead, 1), rgb.reshape(*lead, 3)
