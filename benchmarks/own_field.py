"""Benchmark "your own field": a field built from batchfield's parts, trained as K models.

The fields (``FIELDS``) are what a user of the library writes — an encoding into a ``StackedMLP``,
composed with :class:`batchfield.nn.Chain` — trained with MSE on ``POINTS`` points per model and
AdamW, three ways, interleaved in one run:

* **bank** — a :class:`batchfield.ModelBank` of the chain (the fused engine on the CPU);
* **torch.func** — the same field in plain ``torch.nn`` (``nn.Sequential`` of ``nn.Linear``),
  ``torch.func.stack_module_state`` + ``vmap(functional_call)``, one ``torch.optim.AdamW`` over
  the stacked parameters;
* **loop** — K plain modules, each with its own ``torch.optim.AdamW``, one after the other;
* **plain** (K = 1 only) — one plain module and its optimiser.

Every timed step is forward + MSE + backward + AdamW step. The table also gives each
implementation's rate on the step's matrix products (GFLOP/s) and the *ceiling*: the roofline
rate in the same run over torch.func's (and over the loop's) — no implementation can beat
torch.func (or the loop) by more than that without doing fewer operations, or running its
products faster than the roofline. The roofline is the faster of a 2048² ``mm`` and the engine's
own product on all threads (:func:`engine_peak`; on AMD CPUs the micro-kernel outruns MKL). Run: ``python benchmarks/own_field.py``
(``--quick`` for a smoke run); prints a table and writes ``benchmarks/results/own_field.json``.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

import batchfield as bf
from batchfield.encoding import FrequencyEncoding, IntegratedEncoding

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import interleaved_ms, write

HERE = Path(__file__).resolve().parent
POINTS = 512
LR, WD = 1e-3, 0.01


class PlainMLP(nn.Module):
    """The same MLP in plain torch.nn (skip layers re-read the input by concatenation)."""

    def __init__(self, encoding: nn.Module, enc_out: int, hidden: int, layers: int, skips) -> None:
        super().__init__()
        self.encoding, self.skips = encoding, set(skips)
        widths = [enc_out] + [
            hidden + (enc_out if i in self.skips else 0) for i in range(1, layers)
        ]
        self.layers = nn.ModuleList(nn.Linear(w, hidden) for w in widths)
        self.head = nn.Linear(hidden, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        e = self.encoding(x)
        h = e
        for i, layer in enumerate(self.layers):
            h = torch.relu(layer(torch.cat([h, e], -1) if i in self.skips else h))
        return self.head(h)


class PlainIntegrated(nn.Module):
    """IntegratedEncoding with a fixed small isotropic variance, as one-argument module."""

    def __init__(self, bands: int) -> None:
        super().__init__()
        self.enc = IntegratedEncoding(bands)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.enc(x, torch.full_like(x, 1e-4), kind="diagonal")


class StackedIntegrated(bf.nn.StackedModule):
    """The same, stackable; it hands ``Chain`` the encoding's engine stage and inputs, so the
    integrated encoding runs in the engine (the damped stage) with the MLP after it."""

    def __init__(self, bands: int) -> None:
        super().__init__()
        self.enc = IntegratedEncoding(bands)
        self.out_features = self.enc.out_features

    def engine_stage(self, dtype: torch.dtype) -> tuple | None:
        return self.enc.engine_stage(dtype)

    def engine_inputs(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.enc.engine_inputs(x, torch.full_like(x, 1e-4), kind="diagonal")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.enc(x, torch.full_like(x, 1e-4), kind="diagonal")


#: name → (stacked factory, plain factory)
FIELDS: dict[str, tuple[Callable[[], nn.Module], Callable[[], nn.Module]]] = {
    "frequency 6 → 4x64, skip 2": (
        lambda: bf.Chain(FrequencyEncoding(6), bf.StackedMLP(39, 64, 4, 1, skip_layers=(2,))),
        lambda: PlainMLP(FrequencyEncoding(6), 39, 64, 4, (2,)),
    ),
    "integrated 4 → 4x128": (
        lambda: bf.Chain(StackedIntegrated(4), bf.StackedMLP(27, 128, 4, 1)),
        lambda: PlainMLP(PlainIntegrated(4), 27, 128, 4, ()),
    ),
    "none → 8x32, skip 4": (
        lambda: bf.StackedMLP(3, 32, 8, 1, skip_layers=(4,)),
        lambda: PlainMLP(nn.Identity(), 3, 32, 8, (4,)),
    ),
}


def _bank_step(factory, K: int):
    bank = bf.ModelBank(factory, capacity=K, seed=0, lr=LR, weight_decay=WD)
    bank.add(K)

    def step(x: torch.Tensor, y: torch.Tensor) -> None:
        ((bank(x) - y) ** 2).mean(dim=(1, 2)).sum().backward()
        bank.step()
        bank.zero_grad()

    return step


def _func_step(plain_factory, K: int):
    models = [plain_factory() for _ in range(K)]
    params, buffers = torch.func.stack_module_state(models)
    base = plain_factory().to("meta")
    opt = torch.optim.AdamW(list(params.values()), lr=LR, weight_decay=WD)

    def one(p, b, x):
        return torch.func.functional_call(base, (p, b), (x,))

    batched = torch.vmap(one)

    def step(x: torch.Tensor, y: torch.Tensor) -> None:
        ((batched(params, buffers, x) - y) ** 2).mean(dim=(1, 2)).sum().backward()
        opt.step()
        opt.zero_grad()

    return step


def _loop_step(plain_factory, K: int):
    models = [plain_factory() for _ in range(K)]
    opts = [torch.optim.AdamW(m.parameters(), lr=LR, weight_decay=WD) for m in models]

    def step(x: torch.Tensor, y: torch.Tensor) -> None:
        for m, opt, xk, yk in zip(models, opts, x, y):
            ((m(xk) - yk) ** 2).mean().backward()
            opt.step()
            opt.zero_grad()

    return step


def step_flops(plain_factory, K: int) -> float:
    """Floating-point operations of one training step of K models, products only: forward
    ``2·N·in·out`` per linear layer, backward twice that (weight and input gradients; the first
    layer has no input gradient)."""
    linears = [m for m in plain_factory().modules() if isinstance(m, nn.Linear)]
    total = 0.0
    for i, m in enumerate(linears):
        fwd = 2.0 * POINTS * m.in_features * m.out_features
        total += fwd * (2 if i == 0 else 3)
    return K * total


def mm_peak(seconds: float = 1.0) -> float:
    """GFLOP/s of a 2048² float32 ``torch.mm`` on this machine now (the roofline of the run)."""
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    for _ in range(2):
        a @ b
    reps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a @ b
        reps += 1
    return 2 * 2048**3 * reps / (time.perf_counter() - t0) / 1e9


def engine_peak(seconds: float = 1.0) -> float:
    """GFLOP/s of the engine's own products on all threads: three 128 → 128 ReLU layers and a
    one-wide head, 8 models per thread × 1024 points, inference (only the head's output leaves
    the cache) — the products alone, at the engine's best shape; 0 where the engine is not built.
    Where its micro-kernel beats BLAS (AMD CPUs with MKL, say) this, not the 2048² ``mm``, is the
    machine's roofline."""
    from batchfield.engine import Layer, engine_unavailable, run_program

    K, N, H = 8 * torch.get_num_threads(), 1024, 128
    x = torch.randn(K, N, H)
    program = [Layer(torch.randn(K, H, H) * 0.1, torch.zeros(K, H), (i,), 1) for i in range(3)]
    program.append(Layer(torch.randn(K, 1, H) * 0.1, torch.zeros(K, 1), (3,), 0))
    if engine_unavailable([x], program) is not None:
        return 0.0
    flops = 2.0 * K * N * (3 * H * H + H)
    with torch.no_grad():
        for _ in range(2):
            run_program([x], program, [3])
        reps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            run_program([x], program, [3])
            reps += 1
    return flops * reps / (time.perf_counter() - t0) / 1e9


def bench(fields: list[str], ks: list[int], rounds: int, budget: float) -> list[dict]:
    rows = []
    mm, own = mm_peak(), engine_peak()
    peak = max(mm, own)
    print(
        f"2048² mm: {mm:.0f} GFLOP/s; the engine's product: {own:.0f} GFLOP/s; roofline {peak:.0f}",
        flush=True,
    )
    for name in fields:
        stacked, plain = FIELDS[name]
        for K in ks:
            x, y = torch.rand(K, POINTS, 3), torch.rand(K, POINTS, 1)
            impls = {"bank": _bank_step(stacked, K), "torch.func": _func_step(plain, K)}
            impls["plain" if K == 1 else "loop"] = _loop_step(plain, K)
            for fn in impls.values():  # warm-up (the kernel build, allocator)
                fn(x, y)
            med = interleaved_ms(impls, rounds, budget, x, y)
            row = {"field": name, "K": K, **{f"{n} [ms]": v for n, v in med.items()}}
            row["vs torch.func"] = med["torch.func"] / med["bank"]
            other = "plain" if K == 1 else "loop"
            row[f"vs {other}"] = med[other] / med["bank"]
            flops = step_flops(plain, K)
            row["bank GFLOP/s"] = flops / med["bank"] / 1e6
            row["torch.func GFLOP/s"] = flops / med["torch.func"] / 1e6
            row["mm peak GFLOP/s"] = mm
            row["engine product GFLOP/s"] = own
            row["roofline GFLOP/s"] = peak
            row["bank: share of roofline"] = row["bank GFLOP/s"] / peak
            row["torch.func: share of roofline"] = row["torch.func GFLOP/s"] / peak
            # the most any implementation could gain on torch.func: run the products at the
            # roofline (the faster of mm and the engine's own product)
            row["ceiling vs torch.func"] = peak / row["torch.func GFLOP/s"]
            row[f"ceiling vs {other}"] = peak * med[other] / flops * 1e6
            rows.append(row)
            print(
                f"| {name} | {K} | {med['bank']:.2f} | {med['torch.func']:.2f} | "
                f"{med[other]:.2f} ({other}) | {row['vs torch.func']:.2f}x | "
                f"{row[f'vs {other}']:.2f}x | {row['bank GFLOP/s']:.0f} | "
                f"{row['torch.func GFLOP/s']:.0f} | {row['bank: share of roofline']:.0%} | "
                f"{row['torch.func: share of roofline']:.0%} | {row['ceiling vs torch.func']:.2f}x | "
                f"{row[f'ceiling vs {other}']:.2f}x |",
                flush=True,
            )
    return rows


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ks", type=int, nargs="+", default=[1, 16, 64, 256])
    parser.add_argument("--fields", nargs="+", default=list(FIELDS), choices=list(FIELDS))
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--budget", type=float, default=6.0, help="seconds per point, all impls")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "own_field.json")
    args = parser.parse_args(argv)
    if args.quick:
        args.ks, args.fields, args.rounds, args.budget = [1, 4], args.fields[:1], 1, 0.3
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {platform.machine()}")
    print(
        "| field | K | bank ms | torch.func ms | loop / plain ms | bank vs torch.func "
        "| vs loop / plain | bank GFLOP/s | torch.func GFLOP/s | bank: share of roofline "
        "| torch.func: share of roofline | ceiling vs torch.func | ceiling vs loop / plain |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    rows = bench(args.fields, args.ks, args.rounds, args.budget)
    return write(args.out, "own_field.py", argv, points_per_model=POINTS, rows=rows)


if __name__ == "__main__":
    main()
