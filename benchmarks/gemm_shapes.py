"""Benchmark the engine's own float32 product against ``at::mm`` at the shapes a training step uses.

Every product of the engine — forward ``x Wᵀ``, weight gradient ``gᵀ x`` (a transposed left
operand) and input gradient ``g W`` — at the per-model shapes of 512-point steps of hidden 32, 64
and 128, on one thread, through ``kernel.gemm`` with the micro-kernel (AVX-512 or AVX2 + FMA,
whichever this build has) and with ``kernel.set_own_gemm(False)`` (``at::mm``, MKL on x86),
interleaved in rounds in one run. Run: ``python benchmarks/gemm_shapes.py`` (``--quick`` for a
smoke run); prints a table and writes ``benchmarks/results/gemm_shapes.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from batchfield.fused import fused_kernel

HERE = Path(__file__).resolve().parent

#: (what, M, W, K, A transposed): C [M, W] = A [M, K] B [K, W]
SHAPES = [
    ("forward, 39 → 64", 512, 64, 39, False),
    ("forward, 64 → 64", 512, 64, 64, False),
    ("forward, 103 → 64 (skip)", 512, 64, 103, False),
    ("weight grad, 64 x 64", 64, 64, 512, True),
    ("weight grad, 64 x 39", 64, 39, 512, True),
    ("input grad, 64 → 64", 512, 64, 64, False),
    ("forward, 32 → 32", 512, 32, 32, False),
    ("weight grad, 32 x 32", 32, 32, 512, True),
    ("forward, 128 → 128", 512, 128, 128, False),
    ("weight grad, 128 x 128", 128, 128, 512, True),
]


def rate(kernel, C, A, B, seconds: float) -> float:
    flops = 2.0 * C.shape[0] * C.shape[1] * A.shape[1]
    for _ in range(3):
        kernel.gemm(C, A, B, False, None, False)
    reps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        kernel.gemm(C, A, B, False, None, False)
        reps += 1
    return flops * reps / (time.perf_counter() - t0) / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=0.2, help="per shape, round and path")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "gemm_shapes.json")
    args = parser.parse_args()
    if args.quick:
        args.rounds, args.seconds = 1, 0.02
    kernel = fused_kernel()
    if kernel is None:
        raise SystemExit("the engine is not built here: nothing to compare")
    isa = kernel.own_gemm_isa() if hasattr(kernel, "own_gemm_isa") else ""
    if not isa:
        raise SystemExit("this build has no micro-kernel (no AVX-512, no AVX2 + FMA): at::mm only")
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, 1 thread, micro-kernel {isa}")
    print("| product | M x W x K | micro-kernel GFLOP/s | at::mm GFLOP/s | ratio |")
    print("|---|---|---|---|---|")
    rows = []
    try:
        for what, M, W, K, transposed in SHAPES:
            A = torch.randn(K, M).T if transposed else torch.randn(M, K)
            B, C = torch.randn(K, W), torch.empty(M, W)
            got: dict[bool, list[float]] = {True: [], False: []}
            for _ in range(args.rounds):
                for own in (True, False):
                    kernel.set_own_gemm(own)
                    got[own].append(rate(kernel, C, A, B, args.seconds))
            own, mm = statistics.median(got[True]), statistics.median(got[False])
            rows.append(
                {
                    "product": what,
                    "M": M,
                    "W": W,
                    "K": K,
                    "transposed A": transposed,
                    "micro-kernel GFLOP/s": own,
                    "at::mm GFLOP/s": mm,
                    "ratio": own / mm,
                }
            )
            print(
                f"| {what} | {M} x {W} x {K} | {own:.1f} | {mm:.1f} | {own / mm:.2f}x |", flush=True
            )
    finally:
        kernel.set_own_gemm(True)
    result = {
        "machine": {"machine": platform.machine(), "processor": platform.processor()},
        "torch": torch.__version__,
        "micro_kernel": isa,
        "command": "python benchmarks/gemm_shapes.py" + (" --quick" if args.quick else ""),
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
