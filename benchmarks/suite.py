"""The performance suite: every way to train many small fields, measured in one run, with plots.

1. Step time vs number of models K for vMAP's object model (the paper's Fig. 7, left), seven
   implementations (``bank_step.py``), each checked to compute the same loss.
2. Step time vs hidden width at K = 50 (Fig. 7, right).
3. Roofline: the FLOPs of one training step (2·N·in·out per linear layer forward, 3× for forward +
   backward) over this machine's measured fp32 matmul rate — a large ``torch.mm``, and
   ``torch.bmm`` at the step's own shapes — so each implementation's share of the ceiling shows.
4. Memory: parameters + optimiser state per model; peak resident memory of the step at the
   largest K (each implementation in a fresh process); the cost of adding a model (``bank_step``).
5. Plots (PNG) of 1 and 2 in the style of the paper's figure.
6. The cost of the per-slot NaN / inf check in ``ModelBank.step`` (``--fault-check-only`` runs just
   this): the bank's step against the bare optimiser update on the same gradients, interleaved.
7. "Your own field" (``own_field.py``; ``--own-field-only`` runs just this): fields built from
   batchfield's parts, as a bank (the fused engine) against ``torch.func`` + ``vmap`` and a loop.

Run: ``python benchmarks/suite.py`` (``--quick`` for a smoke run). Prints tables, writes
``benchmarks/results/suite.json`` and ``docs/images/perf/*.png``.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import bank_step  # noqa: E402
from bank_step import COLOUR_IN, IMPLEMENTATIONS, RAYS, SAMPLES, TRUNK_IN  # noqa: E402


def layer_shapes(hidden: int) -> list[tuple[int, int]]:
    """``(in, out)`` of every matmul of vMAP's object model per point (encoding projection first)."""
    return [
        (3, 21),  # the icosahedral projection onto the 21 trainable directions
        (TRUNK_IN, hidden),
        (hidden, hidden),
        (hidden + TRUNK_IN, hidden),  # input re-injected
        (hidden, hidden),
        (hidden, 1),  # occupancy head
        (hidden + COLOUR_IN, hidden),  # colour head
        (hidden, 3),
    ]


def step_flops(K: int, hidden: int) -> float:
    """FLOPs of one training step: 3 × Σ 2·N·in·out (forward, and two matmuls per layer backward)."""
    N = K * RAYS * SAMPLES
    return 3 * sum(2 * N * i * o for i, o in layer_shapes(hidden))


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _rate(fn, flops: float, seconds: float = 1.0, device: torch.device | None = None) -> float:
    device = device or torch.device("cpu")
    fn()
    _sync(device)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or n < 3:
        fn()
        n += 1
        _sync(device)
    return flops * n / (time.perf_counter() - t0) / 1e9


def roofline(K: int, hidden: int, seconds: float, device: str | torch.device = "cpu") -> dict:
    """Measured fp32 GFLOP/s: a large square ``mm``, and ``bmm`` at the step's shapes (forward
    ``[K, N, in] @ [K, in, out]`` and the weight gradient ``[K, in, N] @ [K, N, out]``)."""
    device = torch.device(device)
    size = 8192 if device.type == "cuda" else 2048
    a, b = torch.randn(size, size, device=device), torch.randn(size, size, device=device)
    out = {"mm_2048": _rate(lambda: a @ b, 2 * size**3, seconds, device), "mm_size": size}
    N = RAYS * SAMPLES
    total_flops = total_time = 0.0
    shapes = {}
    for i, o in layer_shapes(hidden):
        x, w, g = (torch.randn(s, device=device) for s in ((K, N, i), (K, i, o), (K, N, o)))
        flops = 2 * K * N * i * o
        t = seconds / 4
        fwd = _rate(lambda x=x, w=w: torch.bmm(x, w), flops, t, device)
        grad_w = _rate(lambda x=x, g=g: torch.bmm(x.transpose(1, 2), g), flops, t, device)
        grad_x = _rate(lambda g=g, w=w: torch.bmm(g, w.transpose(1, 2)), flops, t, device)
        shapes[f"{i}x{o}"] = {"forward": fwd, "grad_weight": grad_w, "grad_input": grad_x}
        for r in (fwd, grad_w, grad_x):
            total_flops += flops
            total_time += flops / (r * 1e9)
    out["bmm_step_shapes"] = total_flops / total_time / 1e9  # the rate of all of them in sequence
    out["bmm_by_shape"] = shapes
    if device.type == "cpu":
        out.update(per_thread_rates(hidden, seconds))
    return out


def per_thread_rates(hidden: int, seconds: float) -> dict:
    """One thread's fp32 rate: the large ``mm``, and the fused kernel's own product (the
    AVX-512 or AVX2 micro-kernel where built) at the step's per-model shapes — forward, weight gradient
    and input gradient of every layer, as the kernel runs them (one model per thread). Times the
    number of threads, the second is the ceiling the fused step can reach on this machine."""
    from batchfield.fused import fused_kernel

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        a = torch.randn(2048, 2048)
        out = {"mm_2048_one_thread": _rate(lambda: a @ a, 2 * 2048**3, seconds / 2)}
        kernel = fused_kernel()
        if kernel is None:
            return out
        N = RAYS * SAMPLES
        total_flops = total_time = 0.0
        for i, o in layer_shapes(hidden):
            x, w, g = torch.randn(N, i), torch.randn(i, o), torch.randn(N, o)
            wt, gw, gx = torch.empty(N, o), torch.empty(o, i), torch.empty(N, i)
            wo = w.T.contiguous()
            flops = 2 * N * i * o
            for fn in (
                lambda x=x, w=w, wt=wt: kernel.gemm(wt, x, w),  # x W^T
                lambda g=g, x=x, gw=gw: kernel.gemm(gw, g.T, x),  # g^T x
                lambda g=g, wo=wo, gx=gx: kernel.gemm(gx, g, wo),  # g W
            ):
                total_flops += flops
                total_time += flops / (_rate(fn, flops, seconds / 12) * 1e9)
        out["kernel_product_one_thread"] = total_flops / total_time / 1e9
        out["kernel_product_micro_kernel"] = bool(kernel.own_gemm_used())
        out["kernel_product_ceiling"] = out["kernel_product_one_thread"] * threads
        return out
    finally:
        torch.set_num_threads(threads)


def peak_memory(impl: str, K: int) -> float:
    """Peak resident memory (MB) of 3 steps of ``impl`` at K models in a fresh process, above its
    resident memory before building the models. Linux: the peak (``VmHWM``) is reset through
    ``/proc/self/clear_refs`` first, since a child inherits its parent's high-water mark."""
    code = "\n".join(
        [
            "import sys, torch",
            f"sys.path.insert(0, {str(HERE)!r})",
            "import bank_step as b",
            "def status(key):",
            "    line = next(x for x in open('/proc/self/status') if x.startswith(key + ':'))",
            "    return int(line.split()[1])  # kB",
            "open('/proc/self/clear_refs', 'w').write('5')",
            "base = status('VmRSS')",
            f"torch.manual_seed(0); models = [b.ObjectField() for _ in range({K})]",
            f"batch = b.make_batch({K}, 0); (impl,) = b.make_impls(models, [{impl!r}])",
            "for _ in range(3): impl.step(batch)",
            "print((status('VmHWM') - base) / 1024)",
        ]
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(res.stdout.strip().splitlines()[-1])


def peak_memory_cuda(impl: str, K: int, device: str | torch.device) -> float:
    """Peak CUDA memory (MB) allocated over 3 steps of ``impl`` at K models, in this process."""
    torch.cuda.empty_cache()
    base = torch.cuda.memory_allocated(device)
    torch.cuda.reset_peak_memory_stats(device)
    torch.manual_seed(0)
    models = [bank_step.ObjectField().to(device) for _ in range(K)]
    batch = bank_step.make_batch(K, 0, device=device)
    (built,) = bank_step.make_impls(models, [impl])
    for _ in range(3):
        built.step(batch)
    peak = torch.cuda.max_memory_allocated(device) - base
    del built, models, batch
    return peak / 2**20


MEMORY_IMPLEMENTATIONS = (
    "loop",
    "torch.func",
    "tensordict + vmap",
    "bank (stacked)",
    "bank (fused)",
)


def plot(rows_k: list[dict], rows_h: list[dict], names, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for rows, key, xlabel, name, logx in (
        (rows_k, "K", "number of models K", "step_vs_models.png", False),
        (rows_h, "hidden", "hidden width (K = 50)", "step_vs_hidden.png", True),
    ):
        if not rows:
            continue
        fig, ax = plt.subplots(figsize=(4.6, 3.4))
        for impl in [n for n in names if n in rows[0]]:
            ax.plot([r[key] for r in rows], [r[impl] for r in rows], marker="o", ms=3, label=impl)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("training step [ms]")
        if logx:
            ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out_dir / name, dpi=130)
        plt.close(fig)
        paths.append(out_dir / name)
    return paths


def fault_check_cost(ks: list[int], rounds: int = 30) -> list[dict]:
    """Seconds of ``bank.step()`` (finite check + AdamW) vs ``bank.optimizer.step(ids)`` (AdamW
    alone) on the same gradients of a 4-layer hidden-32 MLP (vMAP's object size), interleaved,
    median over ``rounds``."""
    import statistics

    import batchfield as bf

    rows = []
    for K in ks:
        bank = bf.ModelBank(lambda: bf.StackedMLP(3, 32, 4, 4), capacity=K, seed=0)
        ids = bank.add(K)
        x = torch.randn(K, RAYS * SAMPLES, 3)
        times: dict[str, list[float]] = {
            "forward + backward": [],
            "bank.step (checked)": [],
            "optimizer.step": [],
        }
        for r in range(rounds):
            bank.zero_grad()
            t0 = time.perf_counter()
            bank(x).square().mean().backward()
            times["forward + backward"].append(time.perf_counter() - t0)
            pair = [
                ("bank.step (checked)", bank.step),
                ("optimizer.step", lambda b=bank, i=ids: b.optimizer.step(i)),
            ]
            for name, fn in pair if r % 2 else pair[::-1]:  # alternate who runs first
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
        med = {n: statistics.median(v) for n, v in times.items()}
        rows.append(
            {
                "K": K,
                **{f"{n} [ms]": 1000 * v for n, v in med.items()},
                "ratio": med["bank.step (checked)"] / med["optimizer.step"],
                "check_share_of_training_step": (med["bank.step (checked)"] - med["optimizer.step"])
                / (med["forward + backward"] + med["optimizer.step"]),
            }
        )
        print(
            f"K={K:4d}  forward+backward {1000 * med['forward + backward']:.2f} ms   "
            f"bank.step (checked) {1000 * med['bank.step (checked)']:.3f} ms   "
            f"optimizer.step {1000 * med['optimizer.step']:.3f} ms   "
            f"check / whole step {100 * rows[-1]['check_share_of_training_step']:.1f}%"
        )
    return rows


def own_field_section(quick: bool = False) -> list[dict]:
    """The "your own field" table (benchmarks/own_field.py) with the suite's settings."""
    import own_field

    if quick:
        return own_field.bench(list(own_field.FIELDS)[:1], [1, 4], rounds=1, budget=0.3)
    return own_field.bench(list(own_field.FIELDS), [1, 16, 64, 256], rounds=3, budget=6.0)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ks", type=int, nargs="+", default=[1, 10, 25, 50, 100, 150, 200, 400])
    parser.add_argument("--hidden", type=int, nargs="+", default=[16, 32, 64, 128, 256, 512, 1024])
    parser.add_argument("--hidden-k", type=int, default=50)
    parser.add_argument("--budget", type=float, default=12.0, help="seconds of rounds per point")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--memory-k", type=int, default=200, help="K of the peak-memory runs")
    parser.add_argument(
        "--device", default="cpu", help="cpu or cuda (the fused kernel is CPU-only)"
    )
    parser.add_argument(
        "--memory-only",
        action="store_true",
        help="re-measure only the peak memory and update it in an existing --out JSON",
    )
    parser.add_argument(
        "--fault-check-only",
        action="store_true",
        help="measure only the cost of the NaN / inf check in bank.step and store it in --out",
    )
    parser.add_argument(
        "--own-field-only",
        action="store_true",
        help='run only the "your own field" section (own_field.py) and store it in --out',
    )
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "suite.json")
    parser.add_argument("--plots", type=Path, default=HERE.parent / "docs" / "images" / "perf")
    args = parser.parse_args(argv)
    if args.quick:
        args.ks, args.hidden, args.hidden_k, args.budget, args.rounds = [1, 3], [16, 32], 2, 0.2, 1
    if args.memory_only:
        result = json.loads(args.out.read_text())
        memory = {n: peak_memory(n, args.memory_k) for n in MEMORY_IMPLEMENTATIONS}
        result["peak_memory_mb"] = {"K": args.memory_k, **memory}
        args.out.write_text(json.dumps(result, indent=1))
        print(f"peak memory of the step at K = {args.memory_k} [MB, fresh process]: {memory}")
        return result
    if args.fault_check_only:
        result = json.loads(args.out.read_text()) if args.out.exists() else {}
        result["fault_check"] = fault_check_cost([10, 200] if not args.quick else [2])
        args.out.write_text(json.dumps(result, indent=1))
        return result
    if args.own_field_only:
        result = json.loads(args.out.read_text()) if args.out.exists() else {}
        result["own_field"] = own_field_section(args.quick)
        args.out.write_text(json.dumps(result, indent=1))
        return result
    cuda = str(args.device).startswith("cuda")
    if not cuda:
        bank_step.keep_freed_memory()
    names = [n for n in IMPLEMENTATIONS if not (cuda and n == "bank (fused)")]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {platform.machine()}")
    rows_k = bank_step.bench_steps(
        args.ks, args.budget, args.rounds, hidden=32, names=names, device=args.device
    )
    # the loop at large hidden widths costs minutes: the width sweep leaves it out
    wide = [n for n in names if n != "loop"]
    rows_h = [
        bank_step.bench_steps(
            [args.hidden_k], args.budget, args.rounds, hidden=h, names=wide, device=args.device
        )[0]
        for h in args.hidden
    ]
    K = max(args.ks)
    ceiling = roofline(K, 32, 0.3 if args.quick else 2.0, args.device)
    flops = step_flops(K, 32)
    row_big = next(r for r in rows_k if r["K"] == K)
    achieved = {n: flops / (row_big[n] / 1e3) / 1e9 for n in names}
    # the same for every K of the sweep: GFLOP/s and share of the large-mm ceiling
    by_k = [
        {
            "K": r["K"],
            **{
                n: {
                    "gflops": step_flops(r["K"], 32) / (r[n] / 1e3) / 1e9,
                    "pct_of_mm": 100
                    * step_flops(r["K"], 32)
                    / (r[n] / 1e3)
                    / 1e9
                    / ceiling["mm_2048"],
                    **(
                        {
                            "pct_of_kernel_product": 100
                            * step_flops(r["K"], 32)
                            / (r[n] / 1e3)
                            / 1e9
                            / ceiling["kernel_product_ceiling"]
                        }
                        if "kernel_product_ceiling" in ceiling
                        else {}
                    ),
                }
                for n in names
            },
        }
        for r in rows_k
    ]
    memory_k = args.memory_k if args.memory_k in args.ks else K
    memory = {
        n: peak_memory_cuda(n, memory_k, args.device) if cuda else peak_memory(n, memory_k)
        for n in MEMORY_IMPLEMENTATIONS
        if n in names
    }
    per_model = bank_step.bf.ModelBank(bank_step.ObjectField, seed=0).bytes_per_model()
    adds = bank_step.bench_add(
        [10, 50] if args.quick else [10, 100, 1000], adds=5 if args.quick else 30
    )
    plots = plot(rows_k, rows_h, names, args.plots)

    print(f"\nstep vs K (hidden 32; median ms; {RAYS} rays x {SAMPLES} samples per model):")
    print("| K | " + " | ".join(names) + " | fastest bank path | vs loop | vs torch.func |")
    print("|---" * (len(names) + 4) + "|")
    for r in rows_k:
        cells = " | ".join(f"{r[n]:.1f}" for n in names)
        print(
            f"| {r['K']} | {cells} | {r['fastest_bank']} | {r['speedup_vs_loop']:.2f}x "
            f"| {r['speedup_vs_torch.func']:.2f}x |"
        )
    print(f"\nstep vs hidden width (K = {args.hidden_k}; median ms):")
    print("| hidden | " + " | ".join(wide) + " |")
    print("|---" * (len(wide) + 1) + "|")
    for r in rows_h:
        print(f"| {r['hidden']} | " + " | ".join(f"{r[n]:.1f}" for n in wide) + " |")
    print(
        f"\nroofline at K = {K}: one step = {flops / 1e9:.2f} GFLOP; machine fp32: mm {ceiling['mm_size']}² "
        f"{ceiling['mm_2048']:.0f} GFLOP/s, bmm at the step's shapes {ceiling['bmm_step_shapes']:.0f} GFLOP/s"
    )
    own = ceiling.get("kernel_product_ceiling")
    if own:
        print(
            f"one thread: mm 2048² {ceiling['mm_2048_one_thread']:.0f} GFLOP/s, the fused kernel's "
            f"product at the step's shapes {ceiling['kernel_product_one_thread']:.0f} GFLOP/s "
            f"(x {torch.get_num_threads()} threads = {own:.0f})"
        )
    print(
        "| implementation | ms | GFLOP/s | % of mm ceiling | % of bmm-at-step-shapes "
        "| % of the kernel's product x threads |"
    )
    print("|---|---|---|---|---|---|")
    for n in names:
        print(
            f"| {n} | {row_big[n]:.1f} | {achieved[n]:.1f} | {100 * achieved[n] / ceiling['mm_2048']:.1f} "
            f"| {100 * achieved[n] / ceiling['bmm_step_shapes']:.1f} "
            f"| {100 * achieved[n] / own:.1f} |"
            if own
            else f"| {n} | {row_big[n]:.1f} | {achieved[n]:.1f} "
            f"| {100 * achieved[n] / ceiling['mm_2048']:.1f} "
            f"| {100 * achieved[n] / ceiling['bmm_step_shapes']:.1f} | — |"
        )
    print(f"\npeak memory of the step at K = {memory_k} [MB, fresh process]: {memory}")
    print(f"per model: {per_model}")
    result = {
        "machine": {
            "processor": platform.processor(),
            "machine": platform.machine(),
            "threads": torch.get_num_threads(),
            "device": str(args.device),
            "gpu": torch.cuda.get_device_name() if cuda else None,
            "float32_matmul_precision": torch.get_float32_matmul_precision(),
        },
        "torch": torch.__version__,
        "command": "python benchmarks/suite.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "step_vs_models": rows_k,
        "step_vs_hidden": rows_h,
        "roofline": {
            "K": K,
            "step_gflop": flops / 1e9,
            "ceiling": ceiling,
            "achieved_gflops": achieved,
            "achieved_by_K": by_k,
        },
        "peak_memory_mb": {"K": memory_k, **memory},
        "bytes_per_model": per_model,
        "add_model": adds,
        "own_field": own_field_section(args.quick),
        "fault_check": fault_check_cost(
            [1, 3] if args.quick else [10, 200], 3 if args.quick else 30
        ),
        "plots": [str(p) for p in plots],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(f"\nwrote {args.out} and {len(plots)} plots")
    return result


if __name__ == "__main__":
    main()
