"""Benchmark: one vMAP training step for K object models, seven ways, plus the cost of adding a model.

The step (identical for every implementation, checked to give the same loss at the first step):
points of 120 rays x 10 samples per model → vMAP's icosahedral encoding with trainable directions
(21 axes, sin(π 2^l ·) for l = 0…5, input concatenated: 129 features, 87 to the trunk and 42 to
the colour head) → vMAP's decoder (4 layers of 32, input re-injected in the third,
occupancy head, colour head) → occupancy rendering (T_i = o_i Π_{j<i}(1 − o_j)) → the paper's L1
depth / colour / occupancy losses → backward → AdamW (lr 1e-3, weight decay 0.013).

Implementations compared in one run:

* ``loop``: K independent ``nn.Module``s evaluated one after another, one ``torch.optim.AdamW`` over
  all their parameters;
* ``torch.func``: ``stack_module_state`` + ``vmap(functional_call)``, ``torch.optim.AdamW(foreach=True)``
  on the stacked tensors (the approach of vMAP's released code);
* ``tensordict + vmap``: ``TensorDict.from_modules`` + ``to_module`` inside ``torch.vmap``;
* ``bank (stacked)``: :class:`batchfield.ModelBank` fast path (batched matmuls, no vmap);
* ``bank (vmap)``: :class:`batchfield.ModelBank` generic path;
* ``bank (fused)``: :class:`batchfield.ModelBank` with :class:`batchfield.fused.OccupancyColourField`'s
  fused C++ kernel (one model per thread, cache-resident, no autograd graph).

Run: ``python benchmarks/bank_step.py`` (``--quick`` for a short smoke run). Prints tables and
writes ``benchmarks/results/bank_step.json``.
"""

from __future__ import annotations

import argparse
import copy
import ctypes
import json
import math
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
from torch import Tensor, nn

import batchfield as bf
from batchfield.encoding import icosahedron_directions
from batchfield.fused import OccupancyColourField

RAYS, SAMPLES = 120, 10
N_DIRS, N_FREQ = 21, 6
TRUNK_FREQS = 4  # frequencies 2^0..2^3 feed the trunk, 2^4..2^5 the colour head
TRUNK_IN = 3 + N_DIRS * TRUNK_FREQS  # 87
COLOUR_IN = N_DIRS * (N_FREQ - TRUNK_FREQS)  # 42
LR, WD = 1e-3, 0.013


class ObjectField(OccupancyColourField):
    """vMAP's object model in batchfield layers (:class:`batchfield.fused.OccupancyColourField`
    with the fused kernel off): icosahedral encoding + occupancy/colour decoder.

    The encoding hands trunk and colour features to the decoder in pieces, so neither the encoded
    input nor the skip / colour-head inputs are ever concatenated.
    """

    def __init__(self, hidden: int = 32, fused: bool = False) -> None:
        super().__init__(hidden, num_frequencies=N_FREQ, trunk_frequencies=TRUNK_FREQS, fused=fused)


class _PlainEncoding(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.directions = nn.Parameter(icosahedron_directions())


class _PlainMLP(nn.Module):
    def __init__(self, hidden: int) -> None:
        super().__init__()
        widths = [TRUNK_IN, hidden, hidden + TRUNK_IN, hidden]
        self.layers = nn.ModuleList(nn.Linear(w, hidden) for w in widths)
        self.head = nn.Linear(hidden, 1)


class _PlainDecoder(nn.Module):
    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.trunk = _PlainMLP(hidden)
        self.colour_hidden = nn.Linear(hidden + COLOUR_IN, hidden)
        self.colour_out = nn.Linear(hidden, 3)


class PlainObjectField(nn.Module):
    """The same model written the usual way (nn.Linear + torch.cat, as in vMAP's released code).

    Same parameter names and shapes as :class:`ObjectField`, so the weights are interchangeable.
    """

    def __init__(self, hidden: int = 32) -> None:
        super().__init__()
        self.encoding = _PlainEncoding()
        self.decoder = _PlainDecoder(hidden)
        self.register_buffer("freqs", math.pi * 2.0 ** torch.arange(N_FREQ, dtype=torch.float32))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        proj = x @ self.encoding.directions.T  # [..., 21]
        feats = torch.sin(self.freqs.unsqueeze(-1) * proj.unsqueeze(-2)).flatten(-2)  # [..., 6·21]
        emb = torch.cat([x, feats], -1)  # [..., 129]
        trunk_in, colour_in = emb[..., :TRUNK_IN], emb[..., TRUNK_IN:]
        d = self.decoder
        h = trunk_in
        for i, layer in enumerate(d.trunk.layers):
            h = torch.relu(layer(torch.cat([h, trunk_in], -1) if i == 2 else h))
        logit = d.trunk.head(h)
        c = torch.relu(d.colour_hidden(torch.cat([h, colour_in], -1)))
        return logit, torch.sigmoid(d.colour_out(c))


def plain_copy(model: ObjectField) -> PlainObjectField:
    plain = PlainObjectField(model.decoder.trunk.hidden_features)
    state = {k: v for k, v in model.state_dict().items() if k != "encoding.freqs"}
    result = plain.load_state_dict(state, strict=False)
    if result.missing_keys != ["freqs"] or result.unexpected_keys:  # only the constant bands differ
        raise RuntimeError(f"weights do not transfer to the plain model: {result}")
    return plain.to(model.encoding.directions.device)


def render_loss(
    logit: Tensor, rgb: Tensor, z: Tensor, depth: Tensor, colour: Tensor, mask: Tensor
) -> Tensor:
    """Occupancy rendering and vMAP's losses; works with or without a leading model dimension."""
    occ = torch.sigmoid(10.0 * logit.squeeze(-1))  # [..., R, S]
    free = torch.cumprod(1.0 - occ, dim=-1)
    transmit = torch.cat([torch.ones_like(free[..., :1]), free[..., :-1]], -1)
    weights = occ * transmit
    d_hat = (weights * z).sum(-1)
    c_hat = (weights.unsqueeze(-1) * rgb).sum(-2)
    o_hat = weights.sum(-1)
    l_depth = (mask * (d_hat - depth).abs()).mean(-1)
    l_colour = (mask.unsqueeze(-1) * (c_hat - colour).abs()).mean((-1, -2))
    l_occ = (o_hat - mask).abs().mean(-1)
    return (l_depth + 5.0 * l_colour + 10.0 * l_occ).sum()


def make_batch(K: int, seed: int, device: str | torch.device = "cpu") -> dict[str, Tensor]:
    """The step's inputs for K models (drawn on the CPU, so every device sees the same batch)."""
    g = torch.Generator().manual_seed(seed)
    z = torch.sort(torch.rand(K, RAYS, SAMPLES, generator=g) * 2.0 + 0.1, dim=-1).values
    dirs = torch.nn.functional.normalize(torch.randn(K, RAYS, 3, generator=g), dim=-1)
    pts = dirs.unsqueeze(2) * z.unsqueeze(-1) - 1.0
    batch = {
        "points": pts,
        "z": z,
        "depth": torch.rand(K, RAYS, generator=g) * 2.0 + 0.1,
        "colour": torch.rand(K, RAYS, 3, generator=g),
        "mask": (torch.rand(K, RAYS, generator=g) > 0.5).float(),
    }
    return {k: v.to(device) for k, v in batch.items()}


class Loop:
    name = "loop"

    def __init__(self, models: list[nn.Module]) -> None:
        self.models = [plain_copy(m) for m in models]
        self.opt = torch.optim.AdamW(
            [p for m in self.models for p in m.parameters()], lr=LR, weight_decay=WD
        )

    def step(self, b: dict[str, Tensor]) -> float:
        self.opt.zero_grad(set_to_none=True)
        total = 0.0
        for k, m in enumerate(self.models):
            logit, rgb = m(b["points"][k])
            loss = render_loss(logit, rgb, b["z"][k], b["depth"][k], b["colour"][k], b["mask"][k])
            loss.backward()
            total += loss.item()
        self.opt.step()
        return total


class TorchFunc:
    def __init__(self, models: list[ObjectField], plain: bool = True) -> None:
        self.name = "torch.func" if plain else "torch.func (batchfield layers)"
        copies = [plain_copy(m) if plain else copy.deepcopy(m) for m in models]
        params, buffers = torch.func.stack_module_state(copies)
        self.params = {k: v.detach().requires_grad_(True) for k, v in params.items()}
        self.buffers = buffers
        self.base = copy.deepcopy(copies[0]).to("meta")
        self.opt = torch.optim.AdamW(
            list(self.params.values()), lr=LR, weight_decay=WD, foreach=True
        )

        def one(p, bufs, x):
            return torch.func.functional_call(self.base, (p, bufs), (x,))

        self.fn = torch.vmap(one)

    def step(self, b: dict[str, Tensor]) -> float:
        self.opt.zero_grad(set_to_none=True)
        logit, rgb = self.fn(self.params, self.buffers, b["points"])
        loss = render_loss(logit, rgb, b["z"], b["depth"], b["colour"], b["mask"])
        loss.backward()
        self.opt.step()
        return loss.item()


class TensorDictVmap:
    """``TensorDict.from_modules`` + ``to_module`` inside ``torch.vmap`` (tensordict's ensembling)."""

    name = "tensordict + vmap"

    def __init__(self, models: list[ObjectField]) -> None:
        from tensordict import TensorDict

        copies = [plain_copy(m) for m in models]
        self.params = TensorDict.from_modules(*copies)
        self.base = copy.deepcopy(copies[0]).to("meta")
        leaves = [p for p in self.params.values(True, True) if p.requires_grad]
        self.opt = torch.optim.AdamW(leaves, lr=LR, weight_decay=WD, foreach=True)

        def one(p, x):
            with p.to_module(self.base):
                return self.base(x)

        self.fn = torch.vmap(one, (0, 0))

    def step(self, b: dict[str, Tensor]) -> float:
        self.opt.zero_grad(set_to_none=True)
        logit, rgb = self.fn(self.params, b["points"])
        loss = render_loss(logit, rgb, b["z"], b["depth"], b["colour"], b["mask"])
        loss.backward()
        self.opt.step()
        return loss.item()


class Bank:
    def __init__(self, models: list[nn.Module], backend: str, fused: bool = False) -> None:
        self.name = "bank (fused)" if fused else f"bank ({backend})"
        hidden = models[0].decoder.trunk.hidden_features
        self.bank = bf.ModelBank(
            lambda: ObjectField(hidden, fused=fused),
            capacity=len(models),
            lr=LR,
            weight_decay=WD,
            backend=backend,
            device=models[0].encoding.directions.device,
            seed=0,
        )
        self.bank.add(len(models), init=models)

    def step(self, b: dict[str, Tensor]) -> float:
        logit, rgb = self.bank(b["points"])
        loss = render_loss(logit, rgb, b["z"], b["depth"], b["colour"], b["mask"])
        loss.backward()
        self.bank.step()
        self.bank.zero_grad()
        return loss.item()


IMPLEMENTATIONS = (
    "loop",
    "torch.func",
    "torch.func (batchfield layers)",
    "tensordict + vmap",
    "bank (stacked)",
    "bank (vmap)",
    "bank (fused)",
)
#: batchfield's own paths; the fastest of them is compared with the loop and torch.func
BANK_IMPLEMENTATIONS = ("bank (stacked)", "bank (vmap)", "bank (fused)")


def make_impls(models: list[ObjectField], names=IMPLEMENTATIONS) -> list:
    build = {
        "loop": lambda: Loop(models),
        "torch.func": lambda: TorchFunc(models),
        "torch.func (batchfield layers)": lambda: TorchFunc(models, plain=False),
        "tensordict + vmap": lambda: TensorDictVmap(models),
        "bank (stacked)": lambda: Bank(models, "stacked"),
        "bank (vmap)": lambda: Bank(models, "vmap"),
        "bank (fused)": lambda: Bank(models, "stacked", fused=True),
    }
    return [build[n]() for n in names]


def bench_steps(
    Ks: list[int],
    budget_s: float,
    rounds: int,
    hidden: int = 32,
    names=IMPLEMENTATIONS,
    device: str | torch.device = "cpu",
) -> list[dict]:
    """Time every implementation in round-robin rounds (so machine noise hits all alike).

    Every step ends with ``loss.item()``, which waits for the device, so wall-clock times are
    complete on CUDA too.
    """
    rows = []
    for K in Ks:
        torch.manual_seed(K)
        models = [ObjectField(hidden).to(device) for _ in range(K)]
        batch = make_batch(K, seed=K, device=device)
        impls = make_impls(models, names)
        first = {impl.name: impl.step(batch) for impl in impls}  # same weights, same batch
        t0 = time.perf_counter()
        for impl in impls:
            impl.step(batch)  # warm-up
        per_round = time.perf_counter() - t0
        n = max(rounds, min(30, int(budget_s / max(per_round, 1e-4))))
        times: dict[str, list[float]] = {impl.name: [] for impl in impls}
        for _ in range(n):
            for impl in impls:
                t = time.perf_counter()
                impl.step(batch)
                times[impl.name].append((time.perf_counter() - t) * 1e3)
        ref = first[impls[0].name]
        row: dict = {"K": K, "hidden": hidden, "rounds": n}
        for name, ts in times.items():
            row[name] = statistics.median(ts)
            row[name + " min"] = min(ts)
        row["max_rel_loss_diff"] = max(abs(v - ref) / abs(ref) for v in first.values())
        ours = [n for n in BANK_IMPLEMENTATIONS if n in row]
        fast = min(row[n] for n in ours) if ours else None
        if ours:
            row["fastest_bank"] = min(ours, key=lambda n: row[n])
        if fast and "loop" in row:
            row["speedup_vs_loop"] = row["loop"] / fast
        if fast and "torch.func" in row:
            row["speedup_vs_torch.func"] = row["torch.func"] / fast
        rows.append(row)
        timings = "  ".join(f"{name} {row[name]:.1f}" for name in times)
        print(
            f"K={K:4d} hidden {hidden} ({n} rounds, median ms)  {timings}  "
            f"(first-step losses agree to {row['max_rel_loss_diff']:.1e})",
            flush=True,
        )
    return rows


def bench_add(Ks: list[int], adds: int) -> list[dict]:
    rows = []
    for K in Ks:
        bank = bf.ModelBank(ObjectField, capacity=K, lr=LR, weight_decay=WD, seed=0)
        bank.add(K)
        times = []
        for _ in range(adds):
            t0 = time.perf_counter()
            bank.add(1)
            times.append(time.perf_counter() - t0)
        # the torch.func way: re-stack all K + 1 models and build a new optimiser
        models = [ObjectField() for _ in range(K)]
        restack = []
        for _ in range(3):
            new = ObjectField()
            t0 = time.perf_counter()
            params, _ = torch.func.stack_module_state([*models, new])
            torch.optim.AdamW(list(params.values()), lr=LR, weight_decay=WD, foreach=True)
            restack.append(time.perf_counter() - t0)
        rows.append(
            {
                "K": K,
                "bank_add_median_ms": statistics.median(times) * 1e3,
                "bank_add_mean_ms": statistics.fmean(times) * 1e3,
                "bank_add_max_ms": max(times) * 1e3,
                "torch.func_restack_ms": statistics.median(restack) * 1e3,
            }
        )
        r = rows[-1]
        print(
            f"K={K:5d}  bank.add(): median {r['bank_add_median_ms']:.3f} ms, mean {r['bank_add_mean_ms']:.3f} ms "
            f"(incl. growth), max {r['bank_add_max_ms']:.2f} ms   torch.func re-stack {r['torch.func_restack_ms']:.2f} ms",
            flush=True,
        )
    return rows


def keep_freed_memory() -> None:
    """glibc: serve large blocks from the heap and never hand freed memory back to the kernel, so
    re-allocating a step's big intermediates does not page-fault every iteration."""
    libc = ctypes.CDLL("libc.so.6")
    m_trim_threshold, m_top_pad, m_mmap_threshold = -1, -2, -3
    ok = libc.mallopt(m_mmap_threshold, 2**30) and libc.mallopt(m_trim_threshold, 2**31 - 1)
    ok = ok and libc.mallopt(m_top_pad, 2**28)
    if not ok:
        print("warning: mallopt failed; running with the default allocator settings")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ks", type=int, nargs="+", default=[1, 10, 50, 100, 200])
    parser.add_argument("--add-ks", type=int, nargs="+", default=[10, 100, 1000])
    parser.add_argument("--budget", type=float, default=20.0, help="seconds of timed rounds per K")
    parser.add_argument(
        "--rounds", type=int, default=5, help="minimum number of timed rounds per K"
    )
    parser.add_argument(
        "--malloc",
        choices=["keep", "default"],
        default="keep",
        help="'keep': tell glibc to keep freed memory (no page faults on re-allocation), for every implementation",
    )
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument(
        "--device", default="cpu", help="cpu or cuda (the fused kernel is CPU-only)"
    )
    parser.add_argument("--quick", action="store_true", help="tiny smoke run")
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "bank_step.json"
    )
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.quick:
        args.ks, args.add_ks, args.budget, args.rounds = [1, 4], [10, 50], 0.5, 2
    if args.malloc == "keep":
        keep_freed_memory()

    memory = bf.ModelBank(ObjectField, seed=0).bytes_per_model()
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, {platform.processor() or platform.machine()}"
    )
    print(
        f"per model: {bf.ModelBank(ObjectField, seed=0).parameters_per_model()} parameters, {memory}"
    )
    names = [n for n in IMPLEMENTATIONS if not (args.device != "cpu" and n == "bank (fused)")]
    steps = bench_steps(args.ks, args.budget, args.rounds, names=names, device=args.device)
    adds = bench_add(args.add_ks, adds=50 if not args.quick else 5)

    names = [n for n in IMPLEMENTATIONS if n in steps[0]]
    print("\n| K | " + " | ".join(names) + " | fastest bank path | vs loop | vs torch.func |")
    print("|---" * (len(names) + 4) + "|")
    for r in steps:
        cells = " | ".join(f"{r[n]:.1f}" for n in names)
        print(
            f"| {r['K']} | {cells} | {r['fastest_bank']} | {r['speedup_vs_loop']:.2f}x "
            f"| {r['speedup_vs_torch.func']:.2f}x |"
        )
    print(
        "\n| K in bank | bank.add() median [ms] | mean incl. growth [ms] | torch.func re-stack + new AdamW [ms] |"
    )
    print("|---|---|---|---|")
    for r in adds:
        print(
            f"| {r['K']} | {r['bank_add_median_ms']:.3f} | {r['bank_add_mean_ms']:.3f} | {r['torch.func_restack_ms']:.2f} |"
        )

    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "machine": {
            "processor": platform.processor(),
            "machine": platform.machine(),
            "threads": torch.get_num_threads(),
            "malloc": args.malloc,
            "device": str(args.device),
            "gpu": torch.cuda.get_device_name() if str(args.device).startswith("cuda") else None,
        },
        "command": "python benchmarks/bank_step.py " + " ".join(sys.argv[1:]),
        "torch": torch.__version__,
        "rays": RAYS,
        "samples": SAMPLES,
        "bytes_per_model": memory,
        "step_ms": steps,
        "add": adds,
    }
    args.out.write_text(json.dumps(result, indent=2))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
