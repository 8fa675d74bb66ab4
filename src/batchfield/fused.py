"""vMAP's object model as one module, and the build of batchfield's fused CPU engine.

:class:`OccupancyColourField` is :class:`~batchfield.encoding.IcosahedralEncoding` followed by
:class:`~batchfield.nn.OccupancyColourMLP` — vMAP's per-object field — as a single
:class:`~batchfield.nn.StackedModule` with the same parameter names as the two modules composed by
hand. Evaluated with stacked parameters on the CPU (inside a :class:`~batchfield.ModelBank`), it
runs as one program of the fused engine (:mod:`batchfield.engine`) — the encoding as the engine's
Fourier stage (21 trainable directions, sines only, its bands split between the trunk and the
colour head), the decoder as its layers — the same engine that runs every other stacked field;
there is no kernel of its own.

:func:`fused_kernel` compiles the engine's C++ source (``csrc/engine.cpp``) on first use with
:func:`torch.utils.cpp_extension.load` (a C++ compiler and ``ninja``, a dependency of batchfield,
are needed; the build takes about a minute once and is cached). When it cannot be built, the module warns
once and uses the layer path; ``BATCHFIELD_FUSED=0`` in the environment turns the engine off.

Same arithmetic, summed in another order, so the results equal the layer path's to rounding
(float64: ~1e-15; the property tests compare both with a per-model reference, in float32 too).
On CUDA, inside :func:`torch.vmap`, for a single unstacked model, or when the points require a
gradient, the layer path runs. Benchmarks: ``docs/performance.md``.
"""

from __future__ import annotations

import logging
import os
import shutil
import sys
import threading
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from .encoding import IcosahedralEncoding, normalize
from .nn import InitSpec, OccupancyColourMLP, StackedModule

__all__ = ["OccupancyColourField", "fused_kernel", "fused_kernel_error"]

log = logging.getLogger(__name__)

_SOURCE = Path(__file__).with_name("csrc") / "engine.cpp"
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


_AVX2_FLAGS = ["-mavx2", "-mfma"]


def _build_variant() -> tuple[str, list[str]]:
    """The extension's name and instruction-set flags for this CPU: with AVX-512, or AVX2 and
    FMA, the float32 products run in the kernel's own micro-kernel for that instruction set; the
    name keeps the builds for different CPUs apart in torch's extension cache (a shared cache on
    a mixed cluster stays safe)."""
    capability = _cpu_capability()
    if capability == "AVX512":
        return "batchfield_engine_avx512", _AVX512_FLAGS
    if capability == "AVX2":  # torch's AVX2 level includes FMA
        return "batchfield_engine_avx2", _AVX2_FLAGS
    return "batchfield_engine", []


def _build_directory(name: str) -> Path:
    """Where the engine is built and cached: torch's extension folder for CPU builds
    (``$TORCH_EXTENSIONS_DIR`` if set, else ``~/.cache/torch_extensions/py3XX_cpu``), ``/name``."""
    root = os.environ.get("TORCH_EXTENSIONS_DIR")
    if root is None:
        from torch.utils.cpp_extension import get_default_build_root

        py = f"py{sys.version_info.major}{sys.version_info.minor}{getattr(sys, 'abiflags', '')}"
        root = os.path.join(get_default_build_root(), f"{py}_cpu")
    return Path(root) / name


#: a build lock older than this many seconds is left by a build that died (the build takes
#: about a minute); ``BATCHFIELD_BUILD_LOCK_TIMEOUT`` in the environment overrides it
STALE_LOCK_SECONDS = 600.0


def _wait_for_build_lock(directory: Path, stale_after: float | None = None) -> None:
    """Wait while another process builds the engine in ``directory`` (its ``lock`` file exists);
    a lock older than ``stale_after`` seconds was left by an interrupted build (a killed process
    never removes it, and torch would wait for it forever): it is removed, with a warning that
    names it. Says once, after 10 s, what it is waiting for."""
    if stale_after is None:
        raw = os.environ.get("BATCHFIELD_BUILD_LOCK_TIMEOUT", str(STALE_LOCK_SECONDS))
        try:
            stale_after = float(raw)
        except ValueError:
            raise ValueError(
                f"BATCHFIELD_BUILD_LOCK_TIMEOUT must be a number of seconds, got {raw!r}"
            ) from None
    lock = directory / "lock"
    start, said = time.monotonic(), False
    while True:
        try:
            age = time.time() - lock.stat().st_mtime
        except FileNotFoundError:
            return
        if age > stale_after:
            warnings.warn(
                f"removing the stale build lock {lock} ({age:.0f} s old: an interrupted build of "
                "batchfield's fused engine left it); building again",
                stacklevel=3,
            )
            lock.unlink(missing_ok=True)
            return
        if not said and time.monotonic() - start > 10:
            log.warning(
                "waiting for another process's build of batchfield's fused engine (lock file %s, "
                "%.0f s old; removed as stale after %.0f s)",
                lock,
                age,
                stale_after,
            )
            said = True
        time.sleep(0.2)


def _cpu_capability() -> str:
    try:
        return str(torch.backends.cpu.get_cpu_capability())
    except Exception:  # very old or unusual builds: take the portable variant
        return "DEFAULT"


def fused_kernel() -> Any | None:
    """The compiled C++ kernel, building it on first call; ``None`` when it is unavailable.

    Unavailable means: ``BATCHFIELD_FUSED=0`` is set, or the build failed (no C++ compiler, no
    ``ninja``, ...). :func:`fused_kernel_error` then says why. On a CPU with AVX-512, or AVX2 and
    FMA, the build includes the float32 micro-kernel for it (``kernel.own_gemm_used()``,
    ``kernel.own_gemm_isa()`` → ``"avx512"`` / ``"avx2"``); its product is exposed as
    ``kernel.gemm(C, A, B, accumulate=False, bias=None, relu=False)`` for tests and benchmarks,
    ``kernel.set_own_gemm(False)`` runs the float32 products through ``at::mm`` instead, and
    ``kernel.set_chunk_rows(n)`` sets the most rows of a model the kernel takes at a time (1024;
    wide layers take fewer, so that a chunk's matrices fit in the core's L2 —
    ``kernel.chunk_rows(in_widths, out_widths, element_size)`` says how many; it returns the
    previous value).

    Example:
        >>> kernel = fused_kernel()
        >>> kernel is None or hasattr(kernel, "chain_forward")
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
            log.info("building batchfield's fused engine %s (once; cached by torch)", name)
            directory = _build_directory(name)
            directory.mkdir(parents=True, exist_ok=True)
            _wait_for_build_lock(directory)
            _kernel = load(
                name=name,
                sources=[str(_SOURCE)],
                build_directory=str(directory),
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
        layers, outputs = self.decoder.engine_program(arguments, base=len(stage.groups))
        return stage, layers, outputs

    def forward(
        self, x: Tensor, centre: Tensor | None = None, scale: Tensor | float | None = None
    ) -> tuple[Tensor, Tensor]:
        """Occupancy logit and colour of points ``x`` (normalised by ``centre`` / ``scale`` first,
        as in :func:`~batchfield.encoding.normalize`)."""
        if centre is not None or scale is not None:
            x = normalize(x, centre, scale)  # a centre / scale with a gradient makes x need one
        weight = self.decoder.colour_out.weight
        if self.fused is not False and weight.dim() == 3 and x.dim() >= 2:
            from .engine import engine_unavailable, run_program, say_once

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
                OccupancyColourField._warned = True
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
