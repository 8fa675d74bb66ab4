"""Your own field in a bank: compose it, train K of them, add and remove, checkpoint, inspect.

The field is a frequency encoding (6 bands) into a 4-layer hidden-64 ``StackedMLP`` with one skip
layer — written once with batchfield's parts and composed with ``batchfield.nn.Chain``, no
subclassing. Each of K fields learns the signed distance of its own sphere; halfway through, the
fields that have converged leave and new ones arrive in their slots. On the CPU the bank runs the
MLP in the fused engine (``batchfield.engine``).

Run: ``python examples/your_own_field.py --fields 32 --steps 300 --out outputs/your_own_field``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

import batchfield as bf
from batchfield.encoding import FrequencyEncoding


def field() -> bf.nn.Chain:
    """One model: 6-band frequency encoding → 4 × 64 ReLU MLP (input re-read in layer 2) → 1."""
    return bf.nn.Chain(
        FrequencyEncoding(6), bf.StackedMLP(39, 64, num_layers=4, out_features=1, skip_layers=(2,))
    )


def sdf_targets(centres: torch.Tensor, radii: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Signed distance of each model's sphere at its points: ``[K, N, 1]``."""
    return (points - centres[:, None]).norm(dim=-1, keepdim=True) - radii[:, None, None]


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fields", type=int, default=32)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--points", type=int, default=512)
    parser.add_argument("--out", type=Path, default=Path("outputs/your_own_field"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    gen = torch.Generator().manual_seed(args.seed)

    bank = bf.ModelBank(field, capacity=args.fields, lr=3e-3, seed=args.seed)
    ids = bank.add(args.fields)
    shapes = {
        i: (torch.rand(3, generator=gen) - 0.5, 0.2 + 0.3 * torch.rand((), generator=gen))
        for i in ids
    }

    def train(steps: int) -> dict[int, float]:
        live = bank.live_ids
        centres = torch.stack([shapes[i][0] for i in live])
        radii = torch.stack([shapes[i][1] for i in live])
        loss = torch.zeros(len(live))
        for _ in range(steps):
            x = torch.rand(len(live), args.points, 3, generator=gen) * 2 - 1
            per_model = ((bank(x, ids=live) - sdf_targets(centres, radii, x)) ** 2).mean(dim=(1, 2))
            per_model.sum().backward()
            bank.step()
            bank.zero_grad()
            loss = per_model.detach()
        return dict(zip(live, loss.tolist()))

    t0 = time.perf_counter()
    first = train(args.steps // 2)
    # the best half has converged: they leave, new shapes arrive in their slots
    done = sorted(first, key=first.get)[: args.fields // 2]
    args.out.mkdir(parents=True, exist_ok=True)
    for i in done:
        torch.save(bank.export(i).state_dict(), args.out / f"field_{i}.pt")
    bank.remove(done)
    new = bank.add(len(done))
    for i in new:
        shapes[i] = (torch.rand(3, generator=gen) - 0.5, 0.2 + 0.3 * torch.rand((), generator=gen))
    second = train(args.steps - args.steps // 2)
    seconds = time.perf_counter() - t0

    # a slot's AdamW state, as torch.optim keeps it per parameter
    state = bank.optimizer_state(new[0])
    bf.save_bank(bank, args.out / "bank.pt", extra={"ids": bank.live_ids})
    metrics = {
        "fields": len(bank),
        "steps": args.steps,
        "seconds": seconds,
        "ms_per_step": 1000 * seconds / args.steps,
        "first_half_loss": first,
        "final_loss": second,
        "new_slots": new,
        "adam_steps_of_a_new_slot": state["1.head.weight"]["step"],
        "backend": bank.backend,
    }
    (args.out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    print(
        f"{len(bank)} fields, {args.steps} steps in {seconds:.1f} s "
        f"({metrics['ms_per_step']:.1f} ms per step); mean final loss "
        f"{sum(second.values()) / len(second):.2e}; wrote {args.out}"
    )
    return metrics


if __name__ == "__main__":
    main()
