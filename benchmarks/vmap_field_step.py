"""Benchmark vMAP's field alone: a training step and an inference call of OccupancyColourField banks.

Three cases: 10 and 200 object models (hidden 32, 1200 points each) and the background (hidden
128, one model, 16,800 points). A training step is forward, an L1 loss on occupancy and colour,
backward and the bank's AdamW; inference is a forward without gradients. Median of 7 timed
rounds of 0.4 s each, ms per call.

The script times whichever ``batchfield`` Python imports, so two versions compare in one session
by running it alternately, e.g. against the field's former kernel (commit ``ec5ffa9``)::

    git worktree add /tmp/former ec5ffa9
    python benchmarks/vmap_field_step.py --label engine
    PYTHONPATH=/tmp/former/src python benchmarks/vmap_field_step.py --label former

Each run appends its row to ``benchmarks/results/vmap_field_step.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch

import batchfield as bf
from batchfield.fused import OccupancyColourField

CASES = [
    ("10 objects", 10, 32, 1200),
    ("200 objects", 200, 32, 1200),
    ("background", 1, 128, 16800),
]


def make(K: int, hidden: int, N: int):
    bank = bf.ModelBank(
        lambda: OccupancyColourField(hidden), capacity=K, seed=0, lr=1e-3, weight_decay=0.013
    )
    bank.add(K)
    g = torch.Generator().manual_seed(0)
    x = torch.rand(K, N, 3, generator=g) * 2 - 1
    occupancy, colour = torch.rand(K, N, 1, generator=g), torch.rand(K, N, 3, generator=g)

    def step() -> None:
        logit, rgb = bank(x)
        ((torch.sigmoid(logit) - occupancy).abs().mean() + (rgb - colour).abs().mean()).backward()
        bank.step()
        bank.zero_grad()

    def infer() -> None:
        with torch.no_grad():
            bank(x)

    return step, infer


def timed(fn, rounds: int = 7, seconds: float = 0.4) -> float:
    for _ in range(5):
        fn()
    times = []
    for _ in range(rounds):
        reps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            fn()
            reps += 1
        times.append((time.perf_counter() - t0) / reps * 1000)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--label", default="current", help="name of this version in the JSON")
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "vmap_field_step.json"
    )
    args = parser.parse_args(argv)
    row: dict = {"label": args.label, "batchfield": str(Path(bf.__file__).parent)}
    for name, K, hidden, N in CASES:
        step, infer = make(K, hidden, N)
        row[f"{name}: training step [ms]"] = timed(step)
        row[f"{name}: inference [ms]"] = timed(infer)
        print(
            f"{args.label} | {name} | step {row[f'{name}: training step [ms]']:.2f} ms | "
            f"inference {row[f'{name}: inference [ms]']:.2f} ms",
            flush=True,
        )
    runs = json.loads(args.out.read_text())["runs"] if args.out.exists() else []
    result = {
        "machine": {"machine": platform.machine(), "threads": torch.get_num_threads()},
        "runs": [*runs, row],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    return row


if __name__ == "__main__":
    main()
