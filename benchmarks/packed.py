"""Benchmark packed evaluation: points routed to K tiny fields, as ray samples fall into cells.

The field is KiloNeRF's cell — a frequency encoding of the position (10 bands, base 1) into a
4-layer MLP of hidden width 32 with a 4-wide output (density and colour). Each of the K cells gets
``floor(max · u²)`` points, ``u`` uniform (``--max-points``, default 64): about a third of a padded
``[K, max]`` batch is occupied, and about one cell in eight gets none — the occupancy of ray
samples in a grid after empty-space skipping. Interleaved in one run, per step:

* **bank, packed** — ``bank(x, model_ids=ids)``: the engine's segmented program, no padding;
* **bank, padded** — the same bank on the padded batch ``[K, max, 3]`` with a mask in the loss;
* **torch.func, padded** — the same field in plain ``torch.nn``, ``stack_module_state`` +
  ``vmap(functional_call)`` over the padded batch with a mask, one ``torch.optim.AdamW``;
* **loop** — one plain module and its own ``torch.optim.AdamW`` per cell that has points.

Training: forward, masked MSE, backward, AdamW; inference: the forward without gradients. Each
implementation's rate is given on the *useful* products (the real points only) and as a share
of the in-run roofline (the faster of a 2048² ``mm`` and the engine's own product). Run
``python benchmarks/packed.py`` (``--quick`` for a smoke run); prints a table and writes
``benchmarks/results/packed.json``.
"""

from __future__ import annotations

import argparse
import platform
import sys
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import batchfield as bf
from _results import interleaved_ms, roofline_columns, write
from batchfield.encoding import FrequencyEncoding
from own_field import engine_peak, mm_peak

HERE = Path(__file__).resolve().parent
BANDS, HIDDEN, LAYERS, OUT = 10, 32, 4, 4
IN = 3 * (2 * BANDS + 1)
LR, WD = 1e-3, 0.01


def stacked_cell() -> nn.Module:
    return bf.Chain(FrequencyEncoding(BANDS, base=1.0), bf.StackedMLP(IN, HIDDEN, LAYERS, OUT))


class PlainCell(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.encoding = FrequencyEncoding(BANDS, base=1.0)
        widths = [IN] + [HIDDEN] * (LAYERS - 1)
        self.layers = nn.ModuleList(nn.Linear(w, HIDDEN) for w in widths)
        self.head = nn.Linear(HIDDEN, OUT)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.encoding(x)
        for layer in self.layers:
            h = torch.relu(layer(h))
        return self.head(h)


def routing(K: int, max_points: int, seed: int = 0):
    """``(x [P, 3], ids [P], x_pad [K, max, 3], mask [K, max], counts [K])``, shuffled."""
    g = torch.Generator().manual_seed(seed)
    counts = (max_points * torch.rand(K, generator=g) ** 2).long()
    ids = torch.repeat_interleave(torch.arange(K), counts)
    perm = torch.randperm(ids.numel(), generator=g)
    ids = ids[perm]
    x = torch.rand(ids.numel(), 3, generator=g) * 2 - 1
    width = int(counts.max())
    mask = torch.arange(width)[None, :] < counts[:, None]
    x_pad = torch.zeros(K, width, 3)
    order = torch.argsort(ids, stable=True)
    x_pad[mask] = x[order]
    return x, ids, x_pad, mask, counts


def useful_flops(P: int, training: bool) -> float:
    widths = [(IN, HIDDEN)] + [(HIDDEN, HIDDEN)] * (LAYERS - 1) + [(HIDDEN, OUT)]
    total = 0.0
    for i, (a, b) in enumerate(widths):
        fwd = 2.0 * P * a * b
        total += fwd * ((2 if i == 0 else 3) if training else 1)
    return total


def implementations(K: int, data, training: bool) -> dict:
    x, ids, x_pad, mask, counts = data
    y = torch.rand(x.shape[0], OUT)
    y_pad = torch.zeros(K, x_pad.shape[1], OUT)
    y_pad[mask] = y[torch.argsort(ids, stable=True)]
    maskf = mask.unsqueeze(-1).float()
    bank = bf.ModelBank(stacked_cell, capacity=K, seed=0, lr=LR, weight_decay=WD)
    bank.add(K)
    padded_bank = bf.ModelBank(stacked_cell, capacity=K, seed=0, lr=LR, weight_decay=WD)
    padded_bank.add(K)
    models = [PlainCell() for _ in range(K)]
    params, buffers = torch.func.stack_module_state(models)
    base = PlainCell().to("meta")
    func_opt = torch.optim.AdamW(list(params.values()), lr=LR, weight_decay=WD)
    batched = torch.vmap(lambda p, b, xx: torch.func.functional_call(base, (p, b), (xx,)))
    owned = [k for k in range(K) if counts[k] > 0]
    loop_opts = {
        k: torch.optim.AdamW(models[k].parameters(), lr=LR, weight_decay=WD) for k in owned
    }
    per_cell = [(k, x[ids == k], y[ids == k]) for k in owned]

    def packed():
        if not training:
            with torch.no_grad():
                bank(x, model_ids=ids)
            return
        ((bank(x, model_ids=ids) - y) ** 2).sum().backward()
        bank.step()
        bank.zero_grad()

    def padded():
        if not training:
            with torch.no_grad():
                padded_bank(x_pad)
            return
        (((padded_bank(x_pad) - y_pad) ** 2) * maskf).sum().backward()
        padded_bank.step()
        padded_bank.zero_grad()

    def func():
        if not training:
            with torch.no_grad():
                batched(params, buffers, x_pad)
            return
        (((batched(params, buffers, x_pad) - y_pad) ** 2) * maskf).sum().backward()
        func_opt.step()
        func_opt.zero_grad()

    def loop():
        for k, xk, yk in per_cell:
            if not training:
                with torch.no_grad():
                    models[k](xk)
                continue
            ((models[k](xk) - yk) ** 2).sum().backward()
            loop_opts[k].step()
            loop_opts[k].zero_grad()

    return {
        "bank, packed": packed,
        "bank, padded": padded,
        "torch.func, padded": func,
        "loop": loop,
    }


def bench(ks: list[int], max_points: int, rounds: int, budget: float) -> list[dict]:
    mm, own = mm_peak(), engine_peak()
    peak = max(mm, own)
    print(
        f"2048² mm: {mm:.0f} GFLOP/s; the engine's product: {own:.0f} GFLOP/s; roofline {peak:.0f}",
        flush=True,
    )
    rows = []
    for K in ks:
        data = routing(K, max_points)
        P, width = data[0].shape[0], data[2].shape[1]
        occupancy = P / (K * width)
        for training in (True, False):
            impls = implementations(K, data, training)
            for fn in impls.values():  # warm-up
                fn()
            med = interleaved_ms(impls, rounds, budget)
            flops = useful_flops(P, training)
            row = {
                "K": K,
                "phase": "training" if training else "inference",
                "points": P,
                "padded width": width,
                "occupancy of the padded batch": occupancy,
                **{f"{n} [ms]": v for n, v in med.items()},
                "packed vs torch.func padded": med["torch.func, padded"] / med["bank, packed"],
                "packed vs bank padded": med["bank, padded"] / med["bank, packed"],
                "packed vs loop": med["loop"] / med["bank, packed"],
                **roofline_columns(med, flops, peak, mm, own),
            }
            rows.append(row)
            print(
                f"| {K} | {row['phase']} | {P} | {occupancy:.0%} | {med['bank, packed']:.2f} | "
                f"{med['bank, padded']:.2f} | {med['torch.func, padded']:.2f} | {med['loop']:.1f} | "
                f"{row['packed vs torch.func padded']:.2f}x | {row['packed vs bank padded']:.2f}x | "
                f"{row['packed vs loop']:.1f}x | {row['bank, packed: share of roofline']:.0%} | "
                f"{row['torch.func, padded: share of roofline']:.0%} |",
                flush=True,
            )
    return rows


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ks", type=int, nargs="+", default=[64, 512, 4096])
    parser.add_argument("--max-points", type=int, default=64, help="most points of a cell")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--budget", type=float, default=8.0, help="seconds per row, all impls")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "packed.json")
    args = parser.parse_args(argv)
    if args.quick:
        args.ks, args.rounds, args.budget = [16], 1, 0.4
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {platform.machine()}")
    print(
        "| K | phase | points | occupancy | packed ms | bank padded ms | torch.func padded ms "
        "| loop ms | packed vs torch.func | packed vs bank padded | packed vs loop "
        "| packed: share of roofline | torch.func: share of roofline |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    rows = bench(args.ks, args.max_points, args.rounds, args.budget)
    return write(args.out, "packed.py", argv, rows=rows)


if __name__ == "__main__":
    main()
