"""Benchmark: shapes fitted per hour at equal quality, shape_fields' bank vs HyperDiffusion's loop.

The same procedural shapes, the same field (frequency 4 → 3 × 128 → occupancy logit), the same
number of steps per shape and points per step, four ways in one run:

* **bank** — ``shape_fields.fit`` in one process: all shapes in one ``ModelBank`` (the fused engine);
* **bank, 2 processes** — the same under ``torchrun --nproc-per-node 2`` (each rank gets half the
  shapes and one intra-op thread, so both runs use the machine's 2 cores);
* **loop** — one shape at a time, a plain ``nn.Module`` and its own ``torch.optim.AdamW``, as
  HyperDiffusion's overfitting code does;
* **torch.func** — all shapes at once with ``stack_module_state`` + ``vmap``.

The engine computes with denormals flushed to zero (training drives many gradients toward zero,
and products on denormal operands are slow); torch can do the same (``torch.set_flush_denormal``),
so torch.func and the loop also run once that way.

Quality is the volumetric IoU on held-out points (half uniform, half near the surface), so the
rates compare like with like. Each row also gets its rate on the step's matrix products and its
*ceiling*: the roofline (the faster of a 2048² ``mm`` and the engine's own product on all
threads, as in ``own_field.py``) over that rate — no implementation can beat the row by more. Run: ``python benchmarks/shape_fields.py`` (``--quick`` for a smoke
run); prints a table and writes ``benchmarks/results/shape_fields.json``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "examples"))

from own_field import engine_peak, mm_peak  # noqa: E402
from shape_fields.dataset import field_from_row, load_dataset  # noqa: E402
from shape_fields.fit import FitConfig, make_field, occupancy_iou  # noqa: E402
from shape_fields.shapes import ProceduralShapes, training_points  # noqa: E402


class Plain(nn.Module):
    """The field in plain torch.nn."""

    def __init__(self, cfg: FitConfig) -> None:
        super().__init__()
        from batchfield.encoding import FrequencyEncoding

        self.enc = FrequencyEncoding(cfg.bands)
        widths = [self.enc.out_features] + [cfg.hidden] * cfg.layers
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in itertools.pairwise(widths))
        self.head = nn.Linear(cfg.hidden, 1)

    def forward(self, x):
        h = self.enc(x)
        for layer in self.layers:
            h = torch.relu(layer(h))
        return self.head(h)


def _data(shapes, cfg):
    out = []
    for s in shapes:
        g = torch.Generator().manual_seed(cfg.seed * 7919 + s.index)
        out.append(training_points(s, cfg.points, g))
    return out


def _held_out_iou(models, shapes, cfg) -> float:
    ious = []
    for m, s in zip(models, shapes):
        g = torch.Generator().manual_seed(10_000_019 + s.index)
        pts, truth = training_points(s, cfg.points, g)
        with torch.no_grad():
            ious.append(occupancy_iou(m(pts).squeeze(-1) > 0, truth > 0.5))
    return sum(ious) / len(ious)


def run_loop(shapes, cfg):
    data, models = _data(shapes, cfg), []
    gen = torch.Generator().manual_seed(1)
    t0 = time.perf_counter()
    for p, lab in data:
        m = Plain(cfg)
        opt = torch.optim.AdamW(m.parameters(), lr=cfg.learning_rate, weight_decay=0.01)
        for _ in range(cfg.max_steps):
            pick = torch.randint(len(p), (cfg.batch,), generator=gen)
            loss = F.binary_cross_entropy_with_logits(m(p[pick]), lab[pick, None])
            loss.backward()
            opt.step()
            opt.zero_grad()
        models.append(m)
    return time.perf_counter() - t0, _held_out_iou(models, shapes, cfg)


def run_func(shapes, cfg):
    data = _data(shapes, cfg)
    models = [Plain(cfg) for _ in shapes]
    params, buffers = torch.func.stack_module_state(models)
    base = Plain(cfg).to("meta")
    opt = torch.optim.AdamW(list(params.values()), lr=cfg.learning_rate, weight_decay=0.01)
    f = torch.vmap(lambda p, b, x: torch.func.functional_call(base, (p, b), (x,)))
    gen = torch.Generator().manual_seed(1)
    t0 = time.perf_counter()
    for _ in range(cfg.max_steps):
        xs, ys = [], []
        for p, lab in data:
            pick = torch.randint(len(p), (cfg.batch,), generator=gen)
            xs.append(p[pick])
            ys.append(lab[pick])
        logits = f(params, buffers, torch.stack(xs))
        loss = F.binary_cross_entropy_with_logits(
            logits, torch.stack(ys)[..., None], reduction="none"
        )
        loss.mean(dim=(1, 2)).sum().backward()
        opt.step()
        opt.zero_grad()
    seconds = time.perf_counter() - t0
    for k, m in enumerate(models):
        with torch.no_grad():
            for name, q in m.named_parameters():
                q.copy_(params[name][k])
    return seconds, _held_out_iou(models, shapes, cfg)


def run_bank(shapes, cfg, processes: int):
    with tempfile.TemporaryDirectory() as tmp:
        argv = ["fit", "--shapes", str(len(shapes)), "--out", tmp, "--no-progress"]
        for k, v in vars_of(cfg).items():
            argv += [f"--{k.replace('_', '-')}", str(v)]
        env = {**os.environ, "PYTHONPATH": str(HERE.parent / "examples")}
        if processes == 1:
            cmd = [sys.executable, "-m", "shape_fields", *argv]
        else:
            env["OMP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 2) // processes))
            cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", str(processes),
                   "--master-port", "29533", "-m", "shape_fields", *argv]  # fmt: skip
        done = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(done.stderr[-2000:])
        # the fitting itself (each rank times its loop), not process start-up and kernel loading
        timings = [json.loads(p.read_text()) for p in Path(tmp).glob("rank-*/timing.json")]
        seconds = max(t["seconds"] for t in timings)
        rows, manifest = load_dataset(Path(tmp))
        models = [
            field_from_row(r, manifest["architecture"], lambda: make_field(cfg)) for r in rows
        ]
        return seconds, _held_out_iou(models, [shapes[r["index"]] for r in manifest["shapes"]], cfg)


def vars_of(cfg: FitConfig) -> dict:
    keep = (
        "hidden", "layers", "bands", "points", "batch", "lr", "max_steps", "slots", "fresh_uniform",
    )  # fmt: skip
    out = {k: getattr(cfg, k) for k in keep}
    out["plateau_steps"] = cfg.max_steps + 1  # every shape runs exactly max_steps
    return out


def step_flops(cfg: FitConfig) -> float:
    """Floating-point operations of one training step of one shape, products only: forward
    ``2·N·in·out`` per linear layer, backward twice that (no input gradient for the first)."""
    widths = [3 + 6 * cfg.bands] + [cfg.hidden] * cfg.layers + [1]
    total = 0.0
    for i, (a, b) in enumerate(itertools.pairwise(widths)):
        total += 2.0 * cfg.batch * a * b * (2 if i == 0 else 3)
    return total


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shapes", type=int, default=16)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "shape_fields.json")
    args = parser.parse_args(argv)
    if args.quick:
        args.shapes, args.steps = 4, 10
    # every implementation draws its batches from the same fixed pool (no fresh points: the loop
    # and torch.func here do not draw them)
    cfg = FitConfig(max_steps=args.steps, slots=args.shapes, points=8000, fresh_uniform=0.0)
    shapes = [ProceduralShapes(args.shapes)[i] for i in range(args.shapes)]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {platform.machine()}; "
          f"{args.shapes} shapes x {args.steps} steps x {cfg.batch} points")  # fmt: skip
    rows = []

    def flushed(fn):  # torch's own flush-to-zero, which the engine uses inside itself
        def run():
            torch.set_flush_denormal(True)
            try:
                return fn()
            finally:
                torch.set_flush_denormal(False)

        return run

    for name, fn in (
        ("bank (1 process)", lambda: run_bank(shapes, cfg, 1)),
        ("bank (2 processes, torchrun)", lambda: run_bank(shapes, cfg, 2)),
        ("torch.func + vmap", lambda: run_func(shapes, cfg)),
        ("torch.func + vmap, denormals flushed", flushed(lambda: run_func(shapes, cfg))),
        (
            "loop, one shape at a time, denormals flushed",
            flushed(lambda: run_loop(shapes, cfg)),
        ),
        ("loop, one shape at a time (HyperDiffusion)", lambda: run_loop(shapes, cfg)),
    ):
        seconds, iou = fn()
        rows.append(
            {
                "method": name,
                "seconds": seconds,
                "shapes_per_hour": 3600 * args.shapes / seconds,
                "iou": iou,
            }
        )
        print(
            f"| {name} | {seconds:.1f} s | {rows[-1]['shapes_per_hour']:.0f} shapes/h | IoU {iou:.3f} |",
            flush=True,
        )
    loop = rows[-1]["shapes_per_hour"]
    flops = step_flops(cfg) * args.shapes * args.steps
    mm, own = mm_peak(), engine_peak()
    roofline = max(mm, own)
    for r in rows:
        r["vs loop"] = r["shapes_per_hour"] / loop
        r["GFLOP/s"] = flops / r["seconds"] / 1e9
    # the most any implementation could gain on a row: run every product at the roofline
    ceiling = {r["method"]: roofline / r["GFLOP/s"] for r in rows}
    print(
        f"products: {flops / 1e12:.2f} TFLOP; 2048² mm {mm:.0f} GFLOP/s, the engine's product "
        f"{own:.0f} GFLOP/s; roofline {roofline:.0f} GFLOP/s"
    )
    for r in rows:
        print(
            f"| {r['method']} | {r['GFLOP/s']:.0f} GFLOP/s | ceiling vs it {ceiling[r['method']]:.2f}x |"
        )
    result = {"machine": {"machine": platform.machine(), "cpus": os.cpu_count()}, "shapes": args.shapes,
              "mm GFLOP/s": mm, "engine product GFLOP/s": own, "roofline GFLOP/s": roofline,
              "ceiling vs each row": ceiling,
              "steps_per_shape": args.steps, "points_per_step": cfg.batch, "rows": rows,
              "note": "every row times the fitting loop only (not process start-up or data generation)"}  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
