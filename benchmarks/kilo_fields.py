"""Benchmark kilo_fields' training step and rendering: packed samples in the bank vs torch.func +
vmap over the padded batch vs a loop over cells, with the occupancy the scene really has.

For each grid size G (default 8 and 16), the built-in analytic scene's occupancy grid gives the
fields (only occupied cells); a batch of ``--rays`` rays of random views with ``--samples``
samples each is routed as the fine-tuning routes it: samples in empty voxels skipped, the rest to
their cells' fields. Interleaved in one run, per step:

* **bank, packed** — ``bank(x, d, model_ids=slot, centre=…)``: the engine's segmented program;
* **torch.func, padded** — the same fields as plain ``torch.nn`` cells, ``stack_module_state`` +
  ``vmap(functional_call)`` over the samples padded to ``[cells with samples, max count]`` (cells
  without samples left out: the stronger baseline), one ``torch.optim.Adam``;
* **loop** — one plain cell and its own ``torch.optim.Adam`` per cell with samples.

Training is the whole fine-tuning step: the fields on the samples, volume rendering, the
photometric loss, backward and Adam; rendering is the fields and the compositing without
gradients. The three start from the same weights and compute the same function — the run checks
their first renders and their weights after one step against each other, so equal steps give
equal PSNR. Rates
are given on the useful products (the real samples only) and as a share of the in-run roofline
(the faster of a 2048² ``mm`` and the engine's own product). Run ``python benchmarks/kilo_fields.py``
(``--quick`` for a smoke run); prints a table and writes ``benchmarks/results/kilo_fields.json``.
"""

from __future__ import annotations

import argparse
import platform
import sys
from pathlib import Path

import torch
from torch import nn

# (the examples' folder first: this script's own name is the package's)
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

import batchfield as bf
from _results import interleaved_ms, roofline_columns, write
from batchfield.rays import ray_aabb_intersect
from batchfield.sampling import stratified_samples
from kilo_fields.fields import FieldShape, Views, density, make_cell, view_rays
from kilo_fields.grid import build_grid, route
from kilo_fields.teacher import AnalyticScene, composite
from own_field import engine_peak, mm_peak

HERE = Path(__file__).resolve().parent
SHAPE = FieldShape()
LR = 5e-4


def encode(x: torch.Tensor, bands: int) -> torch.Tensor:
    """batchfield's frequency encoding, base 1, in plain torch: ``[x, sin 2^l x, cos 2^l x, …]``."""
    out = [x]
    for band in range(bands):
        out += [torch.sin(2.0**band * x), torch.cos(2.0**band * x)]
    return torch.cat(out, -1)


class PlainCell(nn.Module):
    """One kilo_fields cell in plain ``torch.nn`` (the same function as ``make_cell``)."""

    def __init__(self, shape: FieldShape = SHAPE) -> None:
        super().__init__()
        pos, dirs, h = 3 * (2 * shape.pos_bands + 1), 3 * (2 * shape.dir_bands + 1), shape.hidden
        self.shape = shape
        self.trunk = nn.ModuleList(nn.Linear(pos if i == 0 else h, h) for i in range(shape.layers))
        self.head = nn.Linear(h, 1)
        self.colour_hidden = nn.Linear(h + dirs, h)
        self.colour_out = nn.Linear(h, 3)

    def forward(self, x, d, centre, scale: float):
        h = encode((x - centre) / scale, self.shape.pos_bands)
        for layer in self.trunk:
            h = torch.relu(layer(h))
        c = torch.relu(self.colour_hidden(torch.cat([h, encode(d, self.shape.dir_bands)], -1)))
        return self.head(h), torch.sigmoid(self.colour_out(c))


def plain_from_bank(bank: bf.ModelBank, slot: int) -> PlainCell:
    cell = PlainCell()
    weights = {k: v[slot] for k, v in bank.select().items()}
    names = {f"trunk.{i}": f"1.trunk.layers.{i}" for i in range(SHAPE.layers)}
    names.update(head="1.trunk.head", colour_hidden="1.colour_hidden", colour_out="1.colour_out")
    with torch.no_grad():
        for ours, theirs in names.items():
            module = cell.get_submodule(ours)
            module.weight.copy_(weights[f"{theirs}.weight"])
            module.bias.copy_(weights[f"{theirs}.bias"])
    return cell


def useful_flops(P: int, training: bool) -> float:
    h, pos, dirs = SHAPE.hidden, 3 * (2 * SHAPE.pos_bands + 1), 3 * (2 * SHAPE.dir_bands + 1)
    widths = [(pos, h)] + [(h, h)] * (SHAPE.layers - 1) + [(h, 1), (h + dirs, h), (h, 3)]
    total = 0.0
    for i, (a, b) in enumerate(widths):
        fwd = 2.0 * P * a * b
        total += fwd * ((2 if i == 0 else 3) if training else 1)
    return total


def ray_batch(cg, rays: int, samples: int, seed: int = 0):
    """One fine-tuning batch: rays of random views, their samples routed."""
    views = Views.random(8, 64, seed=seed)
    o, d = zip(*(view_rays(views, k) for k in range(8)))
    o, d = torch.cat(o), torch.cat(d)
    g = torch.Generator().manual_seed(seed)
    pick = torch.randint(0, o.shape[0], (rays,), generator=g)
    o, d = o[pick], d[pick]
    near, far, hit = ray_aabb_intersect(o, d, -torch.ones(1, 3), torch.ones(1, 3))
    t = stratified_samples(near[0], far[0], samples, generator=g)
    x = o.unsqueeze(1) + t.unsqueeze(-1) * d.unsqueeze(1)
    keep, xs, ds, slot = route(
        cg, x, d.unsqueeze(1).expand_as(x), hit[0].unsqueeze(-1).expand(t.shape)
    )
    return {"t": t, "far": far[0], "keep": keep, "x": xs, "d": ds, "slot": slot,
            "target": torch.rand(rays, 3, generator=g)}  # fmt: skip


def implementations(bank, cg, batch, training: bool) -> tuple[dict, dict]:
    centres = cg.centres()
    keep, xs, ds, slot = batch["keep"], batch["x"], batch["d"], batch["slot"]
    R, S = batch["t"].shape
    used = torch.unique(slot)  # cells with samples, ascending
    counts = torch.bincount(slot, minlength=centres.shape[0])[used]
    order = torch.argsort(slot, stable=True)
    width = int(counts.max())
    mask = torch.arange(width)[None, :] < counts[:, None]
    x_pad = torch.zeros(len(used), width, 3)
    d_pad = torch.zeros(len(used), width, 3)
    x_pad[mask], d_pad[mask] = xs[order], ds[order]
    x_pad[~mask] = centres[used].unsqueeze(1).expand_as(x_pad)[~mask]  # (finite pad rows)
    d_pad[~mask] = 1.0 / 3**0.5
    plain = {int(s): plain_from_bank(bank, int(s)) for s in used}
    params, buffers = torch.func.stack_module_state([plain[int(s)] for s in used])
    params = {k: v.detach().requires_grad_(True) for k, v in params.items()}
    base = PlainCell().to("meta")
    batched = torch.vmap(
        lambda p, b, xx, dd, cc: torch.func.functional_call(base, (p, b), (xx, dd, cc, cg.half)),
        in_dims=(0, 0, 0, 0, 0),
    )
    func_opt = torch.optim.Adam(list(params.values()), lr=LR)
    loop_opts = {s: torch.optim.Adam(m.parameters(), lr=LR) for s, m in plain.items()}
    per_cell = [(int(s), slot == s) for s in used]
    inverse = torch.empty_like(order)
    inverse[order] = torch.arange(order.numel())

    def finish(sigma_p, rgb_p):
        sigma = torch.zeros(R, S).masked_scatter(keep, density(sigma_p))
        rgb = torch.zeros(R, S, 3).masked_scatter(keep.unsqueeze(-1), rgb_p)
        colour, _, _ = composite(sigma, rgb, batch["t"], batch["far"])
        return colour

    def packed():
        with torch.set_grad_enabled(training):
            colour = finish(*bank(xs, ds, model_ids=slot, centre=centres, scale=cg.half))
        if training:
            (colour - batch["target"]).square().mean().backward()
            bank.step()
            bank.zero_grad()
        return colour

    def func():
        with torch.set_grad_enabled(training):
            raw, rgb = batched(params, buffers, x_pad, d_pad, centres[used].unsqueeze(1))
            colour = finish(raw[mask][inverse], rgb[mask][inverse])
        if training:
            (colour - batch["target"]).square().mean().backward()
            func_opt.step()
            func_opt.zero_grad()
        return colour

    def loop():
        with torch.set_grad_enabled(training):
            raw = torch.zeros(xs.shape[0], 1)
            rgb = torch.zeros(xs.shape[0], 3)
            for s, m in per_cell:
                r, c = plain[s](xs[m], ds[m], centres[s], cg.half)
                raw = raw.index_put((torch.nonzero(m).squeeze(-1),), r)
                rgb = rgb.index_put((torch.nonzero(m).squeeze(-1),), c)
            colour = finish(raw, rgb)
        if training:
            (colour - batch["target"]).square().mean().backward()
            for opt in loop_opts.values():
                opt.step()
                opt.zero_grad()
        return colour

    @torch.no_grad()
    def weight_difference() -> float:
        """The largest difference of any weight of a cell with samples between the bank and
        torch.func, and the bank and the loop."""
        worst = 0.0
        for j, s in enumerate(used.tolist()):
            ours = plain_from_bank(bank, s)
            for name, p in ours.named_parameters():
                worst = max(worst, float((p - params[name][j]).abs().max()))
                worst = max(worst, float((p - plain[s].get_parameter(name)).abs().max()))
        return worst

    info = {"cells with samples": len(used), "padded width": width,
            "occupancy of the padded batch": xs.shape[0] / (len(used) * width)}  # fmt: skip
    impls = {"bank, packed": packed, "torch.func, padded": func, "loop": loop}
    return impls, info, weight_difference


def setup(grid: int, rays: int, samples: int):
    cg = build_grid(AnalyticScene(), grid)
    n = cg.cells.numel()
    bank = bf.ModelBank(lambda: make_cell(SHAPE), capacity=n, lr=LR, optimizer="adam",
                        weight_decay=0.0, seed=0)  # fmt: skip
    bank.add(n)
    return bank, cg, ray_batch(cg, rays, samples)


def bench(grids: list[int], rays: int, samples: int, rounds: int, budget: float) -> list[dict]:
    mm, own = mm_peak(), engine_peak()
    peak = max(mm, own)
    print(
        f"2048² mm: {mm:.0f} GFLOP/s; the engine's product: {own:.0f} GFLOP/s; roofline {peak:.0f}",
        flush=True,
    )
    rows = []
    for G in grids:
        for training in (True, False):
            bank, cg, batch = setup(G, rays, samples)
            impls, info, weight_difference = implementations(bank, cg, batch, training)
            results = {n: fn().detach() for n, fn in impls.items()}  # warm-up, and the agreement:
            ref = results["bank, packed"]  # (the first renders, from the same weights)
            diff = max(float((c - ref).abs().max()) for c in results.values())
            stepped = weight_difference() if training else 0.0  # (the weights after one step)
            med = interleaved_ms(impls, rounds, budget)
            P = int(batch["x"].shape[0])
            flops = useful_flops(P, training)
            row = {
                "G": G,
                "fields": int(cg.cells.numel()),
                "occupied fraction": cg.cells.numel() / G**3,
                "phase": "training" if training else "rendering",
                "rays": rays,
                "samples drawn": rays * samples,
                "samples kept": P,
                **info,
                **{f"{n} [ms]": v for n, v in med.items()},
                "packed vs torch.func padded": med["torch.func, padded"] / med["bank, packed"],
                "packed vs loop": med["loop"] / med["bank, packed"],
                "max render difference (first step, same weights)": diff,
                "max weight difference after one step": stepped,
                **roofline_columns(med, flops, peak, mm, own),
            }
            rows.append(row)
            print(
                f"| {G} | {row['fields']} | {row['phase']} | {P} | {info['cells with samples']} | "
                f"{info['occupancy of the padded batch']:.0%} | {med['bank, packed']:.1f} | "
                f"{med['torch.func, padded']:.1f} | {med['loop']:.0f} | "
                f"{row['packed vs torch.func padded']:.2f}x | {row['packed vs loop']:.1f}x | "
                f"{row['bank, packed: share of roofline']:.1%} | "
                f"{row['torch.func, padded: share of roofline']:.1%} | {diff:.1e} / {stepped:.1e} |",
                flush=True,
            )
    return rows


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grids", type=int, nargs="+", default=[8, 16])
    parser.add_argument("--rays", type=int, default=1024)
    parser.add_argument("--samples", type=int, default=128)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--budget", type=float, default=9.0, help="seconds per row, all impls")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "kilo_fields.json")
    args = parser.parse_args(argv)
    if args.quick:
        args.grids, args.rays, args.samples, args.rounds, args.budget = [4], 64, 32, 1, 0.5
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {platform.machine()}")
    print(
        "| G | fields | phase | samples | cells with samples | padded occupancy | packed ms "
        "| torch.func padded ms | loop ms | packed vs torch.func | packed vs loop "
        "| packed: share of roofline | torch.func: share of roofline "
        "| max difference: render / weights after a step |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    rows = bench(args.grids, args.rays, args.samples, args.rounds, args.budget)
    return write(args.out, "kilo_fields.py", argv, rows=rows)


if __name__ == "__main__":
    main()
