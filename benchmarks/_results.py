"""What every benchmark writes at its end: its rows, the command and the machine, as JSON."""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch


def write(out: Path, script: str, argv: list[str] | None, **content: object) -> dict:
    """Write ``content`` with the machine and the command line to ``out`` (atomically: a file
    beside it, then renamed, so a killed run or two runs at once leave one whole file); returns
    what it wrote."""
    result = {
        "machine": {"machine": platform.machine(), "threads": torch.get_num_threads()},
        "command": f"python benchmarks/{script} " + " ".join(argv or sys.argv[1:]),
        **content,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    staged = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    staged.write_text(json.dumps(result, indent=1))
    os.replace(staged, out)
    print(f"wrote {out}")
    return result


def interleaved_ms(
    impls: dict[str, Callable[..., object]], rounds: int, budget: float, *args: object
) -> dict[str, float]:
    """The median milliseconds per call of each implementation, timed interleaved: every one of
    ``rounds`` rounds calls each implementation for ``budget / rounds / len(impls)`` seconds (at
    least once), so a busy machine slows them alike. Warm up before calling this."""
    times: dict[str, list[float]] = {n: [] for n in impls}
    for _ in range(rounds):
        for n, fn in impls.items():
            reps, t0 = 0, time.perf_counter()
            while True:
                fn(*args)
                reps += 1
                if time.perf_counter() - t0 >= budget / rounds / len(impls):
                    break
            times[n].append((time.perf_counter() - t0) / reps)
    return {n: 1000 * statistics.median(v) for n, v in times.items()}


def roofline_columns(
    med: dict[str, float], flops: float, peak: float, mm: float, own: float
) -> dict[str, float]:
    """The in-run roofline (``peak``, the faster of the 2048² ``mm`` and the engine's product, all
    GFLOP/s) and each implementation's share of it: ``flops`` useful operations in ``med`` ms."""
    return {
        "roofline GFLOP/s": peak,
        "mm peak GFLOP/s": mm,
        "engine product GFLOP/s": own,
        **{f"{n}: share of roofline": flops / (v / 1000) / 1e9 / peak for n, v in med.items()},
    }
