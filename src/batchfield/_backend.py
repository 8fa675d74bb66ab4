"""The build of batchfield's fused CPU engine: one module below everything that uses it.

:func:`fused_kernel` compiles the engine's C++ source (``csrc/engine.cpp`` and the headers it
includes, one part of the engine each) on first use with
:func:`torch.utils.cpp_extension.load` (a C++ compiler and ``ninja``, a dependency of batchfield,
are needed; the build takes about a minute once and is cached). When it cannot be built, the
callers say why and use the layer path; ``BATCHFIELD_FUSED=0`` in the environment turns the engine
off. :mod:`batchfield.engine` and :mod:`batchfield.optim` import it; it imports nothing of
batchfield.

The cache is keyed by everything the binary depends on — the source's hash, the torch version,
the Python version, the compiler flags and instruction set — so two environments (a user's
virtual environment and CI's, two checkouts at different commits) never rebuild each other's
engine: each key has its own folder, ``<torch extension root>/batchfield_engine_<isa>_<key>``.
Builds of one key are serialised by an exclusive ``fcntl.flock`` on ``build.lock`` in that
folder, which the operating system releases when its holder dies: a build killed midway never
blocks another process, and the next process simply builds again.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import shutil
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

__all__ = ["build_directory", "build_key", "fused_kernel", "fused_kernel_error"]

log = logging.getLogger(__name__)

_SOURCE = Path(__file__).with_name("csrc") / "engine.cpp"
_lock = threading.Lock()
_kernel: Any = None
_error: str | None = None
_tried = False

_AVX512_FLAGS = ["-mavx512f", "-mavx512vl", "-mavx512bw", "-mavx512dq", "-mfma", "-mavx2"]
_AVX2_FLAGS = ["-mavx2", "-mfma"]
_COMMON_FLAGS = ["-O3", "-fopenmp"]


def _disabled_by_env() -> bool:
    return os.environ.get("BATCHFIELD_FUSED", "1").strip().lower() in ("0", "false", "no", "off")


def _cpu_capability() -> str:
    try:
        return str(torch.backends.cpu.get_cpu_capability())
    except Exception:  # very old or unusual builds: take the portable variant
        return "DEFAULT"


def _build_variant() -> tuple[str, list[str]]:
    """The instruction set's name and flags for this CPU: with AVX-512, or AVX2 and FMA, the
    float32 products run in the kernel's own micro-kernel for that instruction set.

    ``BATCHFIELD_ENGINE_ISA=avx2`` (or ``portable``) builds a lesser instruction set than the CPU
    has — on an AVX-512 machine that builds and tests the AVX2 micro-kernel; asking for more than
    the CPU runs is refused."""
    capability = _cpu_capability()
    best = "avx512" if capability == "AVX512" else "avx2" if capability == "AVX2" else "portable"
    wanted = os.environ.get("BATCHFIELD_ENGINE_ISA", "").strip().lower() or best
    order = ["portable", "avx2", "avx512"]
    if wanted not in order:
        raise ValueError(f"BATCHFIELD_ENGINE_ISA must be one of {', '.join(order)}, got {wanted!r}")
    if order.index(wanted) > order.index(best):
        raise ValueError(
            f"BATCHFIELD_ENGINE_ISA={wanted} asks for more than this CPU runs (torch reports "
            f"{capability}: at most {best})"
        )
    flags = {"avx512": _AVX512_FLAGS, "avx2": _AVX2_FLAGS, "portable": []}[wanted]
    return wanted, list(flags)


def _source_files() -> list[Path]:
    """The engine's C++ source: ``engine.cpp`` and the headers beside it (sorted)."""
    return [_SOURCE, *sorted(_SOURCE.parent.glob("*.h"))]


def build_key(isa: str, flags: list[str]) -> str:
    """A 12-hex-digit key of everything the built engine depends on: the C++ source (every file
    of it), the torch and Python versions, the compiler flags (``isa`` and ``flags``) and the
    compiler named by ``$CXX``. Equal keys may share a build; any change gives a new folder."""
    digest = hashlib.sha256()
    for path in _source_files():
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    for part in (
        torch.__version__,
        sys.version.split()[0],
        getattr(sys, "abiflags", ""),
        isa,
        " ".join(_COMMON_FLAGS + flags),
        os.environ.get("CXX", "c++"),
    ):
        digest.update(b"\0" + part.encode())
    return digest.hexdigest()[:12]


def _extension_root() -> Path:
    """Torch's extension folder for CPU builds (``$TORCH_EXTENSIONS_DIR`` if set, else
    ``~/.cache/torch_extensions/py3XX_cpu``)."""
    root = os.environ.get("TORCH_EXTENSIONS_DIR")
    if root is None:
        from torch.utils.cpp_extension import get_default_build_root

        py = f"py{sys.version_info.major}{sys.version_info.minor}{getattr(sys, 'abiflags', '')}"
        root = os.path.join(get_default_build_root(), f"{py}_cpu")
    return Path(root)


def build_directory(name: str) -> Path:
    """Where the engine named ``name`` (``batchfield_engine_<isa>_<key>``) is built and cached."""
    return _extension_root() / name


@contextlib.contextmanager
def _exclusive(directory: Path) -> Iterator[None]:
    """Hold an exclusive lock on ``directory/build.lock`` while building or loading there.

    ``fcntl.flock`` is released by the operating system when the holder exits in any way (a
    ``kill -9`` included), so a build that died never blocks the next one. Holding it, this
    process is the only one of batchfield's in the folder: torch's own ``lock`` file, if one is
    there, was left by a killed build, and is removed so that torch does not wait for it. Says
    once, after 10 s, what it is waiting for. Where ``fcntl`` does not exist (Windows), torch's
    own lock is used as it is."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not on the platforms CI runs
        yield
        return
    with open(directory / "build.lock", "a+") as handle:
        start, said = time.monotonic(), False
        while True:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if not said and time.monotonic() - start > 10:
                    log.warning(
                        "waiting for another process's build of batchfield's fused engine in %s",
                        directory,
                    )
                    said = True
                time.sleep(0.1)
        try:
            stale = directory / "lock"
            if stale.exists():
                log.warning("removing %s, left by an interrupted build of the engine", stale)
                stale.unlink(missing_ok=True)
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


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

            isa, isa_flags = _build_variant()
            name = f"batchfield_engine_{isa}_{build_key(isa, isa_flags)}"
            directory = build_directory(name)
            directory.mkdir(parents=True, exist_ok=True)
            built = (directory / f"{name}.so").exists()
            log.info(
                "%s batchfield's fused engine %s (in %s)",
                "loading" if built else "building (about a minute, once)",
                name,
                directory,
            )
            with _exclusive(directory):
                _kernel = load(
                    name=name,
                    sources=[str(_SOURCE)],
                    build_directory=str(directory),
                    extra_cflags=[*_COMMON_FLAGS, *isa_flags],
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
