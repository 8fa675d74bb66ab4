"""Fit one small occupancy field per shape, many shapes per step, streamed through a ModelBank.

Each rank (one process; ``torchrun`` starts several) takes the shapes ``i ≡ rank (mod world)``,
keeps up to ``slots`` of them training at once in one :class:`batchfield.ModelBank`, and when a
shape finishes — after ``max_steps`` steps or when its loss stops improving — writes its weights to
the dataset (:mod:`shape_fields.dataset`), removes it, and starts the next shape in the freed slot.
Every ``checkpoint_every`` steps the rank flushes its finished shapes and saves its bank and its
in-flight shapes (``rank-<r>/state.pt``, atomic): a rank that dies loses only the steps since, and a
restart never refits a finished shape.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

import batchfield as bf
from batchfield.encoding import FrequencyEncoding
from batchfield.io import FolderLock

from .dataset import DatasetWriter, finished_indices, merge_manifests
from .shapes import ProceduralShapes, Shape, training_points

log = logging.getLogger("shape_fields")

__all__ = ["FitConfig", "fit", "make_field", "occupancy_iou", "open_shape_set", "shape_set"]


@dataclass
class FitConfig:
    """Settings of ``shape-fields fit`` (HyperDiffusion's released overfitting settings where they
    apply: hidden 3 × 128, 4 frequencies, batches of 2,048 points)."""

    hidden: int = 128  #: width of every hidden layer (HyperDiffusion: 3 × 128)
    layers: int = 3  #: hidden layers
    bands: int = 4  #: frequency-encoding bands (HyperDiffusion: multires 4)
    points: int = (
        100_000  #: training points per shape (half near the surface; HyperDiffusion: 100k)
    )
    batch: int = 2048  #: points per shape per step (HyperDiffusion: 2,048)
    lr: float = 5e-3  #: AdamW learning rate (HyperDiffusion: 1e-2 with a plateau schedule)
    max_steps: int = 600  #: a shape is finished after this many steps ...
    plateau_steps: int = (
        150  #: ... or when its loss EMA has not improved by plateau_tol in this many
    )
    plateau_tol: float = 0.02  #: relative improvement that counts
    slots: int = 16  #: shapes trained at once per rank
    checkpoint_every: int = 100  #: steps between checkpoints (finished shapes are flushed then)
    shard_size: int = 64  #: shapes per safetensors shard
    first_weights: bool = False  #: start every shape from the first shape's fitted weights
    #: fraction of each batch drawn uniformly in the box afresh every step and labelled exactly
    #: (shapes with cheap exact occupancy: the procedural set; mesh shapes always use the pool)
    fresh_uniform: float = 0.25
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("hidden", "layers", "bands", "points", "batch", "max_steps", "slots"):
            if getattr(self, name) < 1:
                raise ValueError(
                    f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}"
                )
        for name in ("plateau_steps", "checkpoint_every", "shard_size"):
            if getattr(self, name) < 1:
                raise ValueError(
                    f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}"
                )
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"--lr must be a finite number > 0, got {self.lr}")
        if not 0.0 <= self.fresh_uniform <= 1.0:
            raise ValueError(f"--fresh-uniform must lie in [0, 1], got {self.fresh_uniform}")
        if not 0 <= self.plateau_tol < 1:
            raise ValueError(f"--plateau-tol must be in [0, 1), got {self.plateau_tol}")


def make_field(cfg: FitConfig) -> bf.nn.Chain:
    """One shape's field: frequency encoding → ``layers`` × ``hidden`` ReLU MLP → occupancy logit."""
    enc = FrequencyEncoding(cfg.bands)
    return bf.nn.Chain(enc, bf.StackedMLP(enc.out_features, cfg.hidden, cfg.layers, 1))


def occupancy_iou(predicted: torch.Tensor, truth: torch.Tensor) -> float:
    """Volumetric IoU of two boolean occupancy samples."""
    union = (predicted | truth).sum().item()
    return 1.0 if union == 0 else (predicted & truth).sum().item() / union


def shape_set(shapes) -> dict:
    """How to rebuild a shape set (stored in the manifest for ``mesh`` and ``eval``)."""
    from .meshes import MeshShapes

    if isinstance(shapes, MeshShapes):
        return {"kind": "meshes", "folder": str(shapes.folder.resolve()), "count": len(shapes)}
    return {"kind": "procedural", "count": len(shapes), "seed": shapes.seed}


def open_shape_set(spec: dict):
    """The shape set a manifest's ``shape_set`` describes."""
    from .meshes import MeshShapes

    if spec["kind"] == "meshes":
        return MeshShapes(spec["folder"])
    return ProceduralShapes(spec["count"], seed=spec["seed"])


def _rank() -> tuple[int, int]:
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


@dataclass
class _Live:
    index: int
    steps: int = 0
    ema: float = math.inf
    best: float = math.inf
    best_step: int = 0


def fit(shapes, out: Path, cfg: FitConfig, progress: bool = False) -> dict:
    """Fit this rank's shapes into ``out`` (see the module docstring); returns a summary.

    With ``WORLD_SIZE > 1`` (``torchrun``), ``torch.distributed`` is initialised (gloo on CPU), and
    after every rank is done rank 0 merges their manifests into ``out/manifest.json``.
    """
    rank, world = _rank()
    distributed = world > 1
    if distributed and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("gloo")
    out = Path(out)
    rank_dir = out / f"rank-{rank}"
    rank_dir.mkdir(parents=True, exist_ok=True)
    # one process per rank folder: a second `shape-fields fit` into it fails at once, naming it
    lock = FolderLock(rank_dir, what="shape-fields rank folder").acquire()
    try:
        return _fit_rank(shapes, out, cfg, progress, rank, world, rank_dir)
    finally:
        lock.release()


def _fit_rank(
    shapes, out: Path, cfg: FitConfig, progress: bool, rank: int, world: int, rank_dir: Path
) -> dict:
    distributed = world > 1
    factory = lambda: make_field(cfg)  # noqa: E731
    bank = bf.ModelBank(factory, capacity=cfg.slots, lr=cfg.lr, seed=cfg.seed + rank)
    writer = DatasetWriter(rank_dir, rank, cfg.shard_size, bank)
    done = finished_indices(rank_dir)
    mine = [i for i in range(rank, len(shapes), world)]
    live: dict[int, _Live] = {}
    state_path = rank_dir / "state.pt"
    if state_path.exists():  # a restart: the in-flight shapes continue where they were
        state = bf.load_state(state_path)
        if state["config"] != dataclasses.asdict(cfg) or state["count"] != len(shapes):
            raise ValueError(
                f"{state_path} was written with other settings; fit into a new --out or give the same ones"
            )
        bank.load_state_dict(state["bank"])
        live = {int(s): _Live(**v) for s, v in state["live"].items()}
        log.info("rank %d resumes: %d finished, %d in flight", rank, len(done), len(live))
    queue = [i for i in mine if i not in done and i not in {v.index for v in live.values()}]
    # every slot's training points, in one stack indexed by slot: a step draws all batches at once
    pool_x = torch.zeros(bank.capacity, cfg.points, 3)
    pool_y = torch.zeros(bank.capacity, cfg.points)

    def load_points(slot: int, i: int) -> None:
        g = torch.Generator().manual_seed(cfg.seed * 7919 + i)  # a restart draws the same points
        p, lab = training_points(shapes[i], cfg.points, g)
        fill = torch.arange(cfg.points) % len(p)  # (rejection sampling may return a few less)
        pool_x[slot], pool_y[slot] = p[fill], lab[fill]

    for slot, v in live.items():
        load_points(slot, v.index)

    first_module: torch.nn.Module | None = None  # the first fitted shape (first_weights)
    gen = torch.Generator().manual_seed(cfg.seed + 1000 * rank)
    steps, t0, fitted = 0, time.perf_counter(), 0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(mine), initial=len(done), unit="shape", dynamic_ncols=True)
    while queue or live:
        while queue and len(live) < cfg.slots:
            i = queue.pop(0)
            init = [first_module] if (cfg.first_weights and first_module is not None) else None
            (slot,) = bank.add(1, init=init)
            live[slot] = _Live(i)
            load_points(slot, i)
        slots = sorted(live)
        rows = torch.tensor(slots).unsqueeze(1)
        pick = torch.randint(cfg.points, (len(slots), cfg.batch), generator=gen)
        x, y = pool_x[rows, pick], pool_y[rows, pick].unsqueeze(-1)
        fresh = int(cfg.batch * cfg.fresh_uniform)
        if fresh:  # empty space the pool's points miss is seen too: no floaters left there
            u = torch.rand(len(slots), fresh, 3, generator=gen, dtype=torch.float64) * 2 - 1
            for j, s in enumerate(slots):  # (each shape answers for its own points)
                shape = shapes[live[s].index]
                if getattr(shape, "cheap_occupancy", False):
                    x[j, :fresh] = u[j].float()
                    y[j, :fresh, 0] = shape.occupancy(u[j]).float()
        logits = bank(x, ids=slots)
        per_shape = F.binary_cross_entropy_with_logits(logits, y, reduction="none").mean(dim=(1, 2))
        per_shape.sum().backward()
        bank.step()
        bank.zero_grad()
        steps += 1
        finished = []
        for s, loss in zip(slots, per_shape.detach().tolist()):
            v = live[s]
            v.steps += 1
            v.ema = loss if not math.isfinite(v.ema) else 0.95 * v.ema + 0.05 * loss
            if v.ema < v.best * (1 - cfg.plateau_tol):
                v.best, v.best_step = v.ema, v.steps
            if v.steps >= cfg.max_steps or v.steps - v.best_step >= cfg.plateau_steps:
                finished.append(s)
        for s in finished:
            v = live.pop(s)
            module = bank.export(s)
            metrics = {
                "steps": v.steps,
                "loss": v.ema,
                "iou": _held_out_iou(module, shapes[v.index], cfg),
            }
            writer.add(shapes[v.index], bank, s, metrics)
            if cfg.first_weights and first_module is None:
                first_module = module
            bank.remove([s])
            fitted += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(
                    shapes_per_s=f"{fitted / (time.perf_counter() - t0):.2f}", refresh=False
                )
        if steps % cfg.checkpoint_every == 0 or not (queue or live):
            writer.flush()  # finished shapes first, then the state that no longer lists them
            bf.save_state(
                {
                    "config": dataclasses.asdict(cfg),
                    "count": len(shapes),
                    "bank": bank.state_dict(),
                    "live": {str(s): dataclasses.asdict(v) for s, v in live.items()},
                },
                state_path,
            )
    if bar is not None:
        bar.close()
    writer.flush()
    seconds = time.perf_counter() - t0
    if distributed:
        torch.distributed.barrier()
    summary = {"rank": rank, "world": world, "fitted": fitted, "steps": steps, "seconds": seconds}
    (rank_dir / "timing.json").write_text(json.dumps(summary))
    if rank == 0:
        summary["manifest"] = str(merge_manifests(out, world, cfg, len(shapes), shape_set(shapes)))
    if distributed:
        torch.distributed.barrier()
    log.info("rank %d: %d shapes in %.1f s (%d steps)", rank, fitted, seconds, steps)
    return summary


@torch.no_grad()
def _held_out_iou(module: torch.nn.Module, shape: Shape, cfg: FitConfig) -> float:
    """IoU on fresh points, half uniform and half near the surface, as many as it trains on."""
    g = torch.Generator().manual_seed(10_000_019 + shape.index)
    pts, truth = training_points(shape, cfg.points, g)
    return occupancy_iou(module(pts).squeeze(-1) > 0, truth > 0.5)
