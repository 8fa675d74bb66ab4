"""Fit many small occupancy fields at once with one :class:`batchfield.ModelBank`.

Each model learns the occupancy of its own analytic shape (a sphere, a box or a torus of random
size and pose inside [-1, 1]^3). While training, new shapes arrive (their models are added to the
bank without disturbing the others), some models are removed, converged ones are frozen, and the
models use different learning rates. At the end every model is scored against its shape (IoU on
held-out points), one model is exported as a plain ``nn.Module`` and the bank is checkpointed.
Finally the same step is timed both ways: the bank (one batched call) against a Python loop over
independent ``nn.Module``s with one ``torch.optim.AdamW`` each.

Run:  python examples/fit_many_fields.py --out outputs/fit_many_fields
The walkthrough of this script is docs/tutorial_many_fields.md.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

import batchfield as bf


@dataclass
class Shape:
    kind: str
    centre: list[float]
    size: float
    angle: float

    def occupancy(self, x: torch.Tensor) -> torch.Tensor:
        """``x: [N, 3]`` → bool ``[N]``, True inside the shape."""
        c, s = math.cos(self.angle), math.sin(self.angle)
        rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        p = (x - torch.tensor(self.centre)) @ rot
        if self.kind == "sphere":
            return p.norm(dim=-1) < self.size
        if self.kind == "box":
            return (p.abs() < torch.tensor([self.size, 0.6 * self.size, 0.4 * self.size])).all(-1)
        ring = torch.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2) - self.size
        return ring**2 + p[:, 2] ** 2 < (0.5 * self.size) ** 2


def random_shape(g: torch.Generator) -> Shape:
    kind = ["sphere", "box", "torus"][int(torch.randint(3, (1,), generator=g))]
    size = float(0.25 + 0.35 * torch.rand(1, generator=g))
    centre = ((torch.rand(3, generator=g) - 0.5) * (1.6 - 2 * size)).tolist()
    return Shape(kind, centre, size, float(torch.rand(1, generator=g) * math.pi))


def field() -> bf.StackedMLP:
    return bf.StackedMLP(
        3, 32, num_layers=3, out_features=1, skip_layers=(2,), init="xavier_normal"
    )


def iou(bank: bf.ModelBank, shapes: dict[int, Shape], g: torch.Generator) -> dict[int, float]:
    ids = sorted(shapes)
    x = torch.rand(len(ids), 20_000, 3, generator=g) * 2 - 1
    with torch.no_grad():
        pred = bank(x, ids=ids).squeeze(-1) > 0
    out = {}
    for j, i in enumerate(ids):
        truth = shapes[i].occupancy(x[j])
        inter = (pred[j] & truth).sum().item()
        union = (pred[j] | truth).sum().item()
        out[i] = inter / max(union, 1)
    return out


def time_against_loop(bank: bf.ModelBank, points: int, steps: int = 10) -> dict[str, float]:
    """Median ms of one training step of all live models: the bank vs a loop over exported copies
    (each with its own ``torch.optim.AdamW``), on the same inputs."""
    import statistics

    ids = bank.live_ids
    x = torch.rand(len(ids), points, 3) * 2 - 1
    target = (x.norm(dim=-1) < 0.5).float()
    models = [bank.export(i) for i in ids]
    opts = [torch.optim.AdamW(m.parameters(), lr=1e-3, weight_decay=1e-4) for m in models]
    probe = bf.ModelBank(field, capacity=len(ids), lr=1e-3, weight_decay=1e-4)
    probe.add(len(ids), init=models)

    def bank_step() -> None:
        logits = probe(x).squeeze(-1)
        F.binary_cross_entropy_with_logits(logits, target, reduction="none").mean(
            -1
        ).sum().backward()
        probe.step()
        probe.zero_grad()

    def loop_step() -> None:
        for j, (m, opt) in enumerate(zip(models, opts)):
            loss = F.binary_cross_entropy_with_logits(m(x[j]).squeeze(-1), target[j])
            loss.backward()
            opt.step()
            opt.zero_grad()

    times: dict[str, list[float]] = {"bank": [], "loop": []}
    for _ in range(steps):  # alternate, so machine noise hits both alike
        for name, fn in (("bank", bank_step), ("loop", loop_step)):
            t0 = time.perf_counter()
            fn()
            times[name].append(1e3 * (time.perf_counter() - t0))
    return {f"{k}_ms_per_step": statistics.median(v[1:]) for k, v in times.items()}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-fields", type=int, default=64)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument(
        "--points", type=int, default=1024, help="training points per model per step"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("outputs/fit_many_fields"))
    args = parser.parse_args(argv)

    g = torch.Generator().manual_seed(args.seed)
    bank = bf.ModelBank(field, capacity=8, lr=5e-3, weight_decay=1e-4, seed=args.seed)
    shapes: dict[int, Shape] = {}
    first = args.num_fields * 3 // 4
    for i in bank.add(first, lr=[5e-3 if k % 2 else 1e-2 for k in range(first)]):
        shapes[i] = random_shape(g)
    print(
        f"training {first} fields; {args.num_fields - first} more arrive at step {args.steps // 3}"
    )

    t0 = time.perf_counter()
    for step in range(args.steps):
        if step == args.steps // 3:  # new shapes arrive; two old ones are dropped
            for i in bank.add(args.num_fields - first):
                shapes[i] = random_shape(g)
            dropped = sorted(shapes)[:2]
            bank.remove(dropped)
            for i in dropped:
                del shapes[i]
        if step == 2 * args.steps // 3:  # freeze the models that already fit well
            scores = iou(bank, shapes, g)
            good = [i for i, s in scores.items() if s > 0.9]
            if good:
                bank.freeze(good)
            print(f"step {step}: froze {len(good)} models with IoU > 0.9")
        ids = bank.live_ids
        # half the points uniform in the cube, half around each model's own shape (small shapes
        # would otherwise see almost no inside points)
        uniform = torch.rand(len(ids), args.points // 2, 3, generator=g) * 2 - 1
        centres = torch.tensor([shapes[i].centre for i in ids]).unsqueeze(1)
        sizes = torch.tensor([shapes[i].size for i in ids]).view(-1, 1, 1)
        near = centres + sizes * torch.randn(
            len(ids), args.points - args.points // 2, 3, generator=g
        )
        x = torch.cat([uniform, near.clamp(-1, 1)], dim=1)
        target = torch.stack([shapes[i].occupancy(x[j]) for j, i in enumerate(ids)]).float()
        logits = bank(x).squeeze(-1)
        loss = F.binary_cross_entropy_with_logits(logits, target, reduction="none").mean(-1).sum()
        loss.backward()
        bank.step()
        bank.zero_grad()
        if step % max(1, args.steps // 6) == 0:
            print(f"step {step:4d}  mean loss {loss.item() / len(ids):.4f}  live models {len(ids)}")
    train_s = time.perf_counter() - t0

    scores = iou(bank, shapes, g)
    mean_iou = sum(scores.values()) / len(scores)
    print(
        f"trained {len(scores)} fields in {train_s:.1f} s; mean IoU {mean_iou:.3f}, min {min(scores.values()):.3f}"
    )

    args.out.mkdir(parents=True, exist_ok=True)
    best = max(scores, key=scores.get)
    plain = bank.export(best)  # an ordinary nn.Module, independent of the bank
    torch.save(plain.state_dict(), args.out / f"field_{best}.pt")
    bf.save_bank(
        bank, args.out / "bank.pt", extra={"shapes": {str(i): asdict(s) for i, s in shapes.items()}}
    )
    metrics = {
        "fields": len(scores),
        "steps": args.steps,
        "train_seconds": train_s,
        "mean_iou": mean_iou,
        "iou": {str(i): v for i, v in scores.items()},
        "shapes": {str(i): asdict(s) for i, s in shapes.items()},
        "frozen": [i for i in bank.live_ids if bank.is_frozen(i)],
    }
    metrics.update(time_against_loop(bank, args.points))
    print(
        f"one step of {len(bank.live_ids)} fields: bank {metrics['bank_ms_per_step']:.1f} ms, "
        f"Python loop {metrics['loop_ms_per_step']:.1f} ms "
        f"({metrics['loop_ms_per_step'] / metrics['bank_ms_per_step']:.1f}x)"
    )
    (args.out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    print(f"wrote {args.out}/bank.pt, {args.out}/field_{best}.pt and {args.out}/metrics.json")
    return metrics


if __name__ == "__main__":
    main()
