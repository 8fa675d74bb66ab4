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
from typing import Literal

import torch
import torch.nn.functional as F

import batchfield as bf
from batchfield.encoding import FrequencyEncoding
from batchfield.io import FolderLock

from .dataset import DatasetWriter, finished_records, merge_manifests, read_json, read_row
from .recipes import HYPERDIFFUSION, RECIPES, FieldView, Plateau, field_view, hyperdiffusion_pool
from .shapes import ProceduralShapes, training_points

log = logging.getLogger("shape_fields")

__all__ = ["FitConfig", "fit", "make_field", "occupancy_iou", "open_shape_set", "shape_set"]


@dataclass
class FitConfig:
    """Settings of shape-fields fit. --field picks the recipe: batchfield, or hyperdiffusion
    (HyperDiffusion's MLP3D and its overfitting loop as released). The widths, --points and
    --batch default to HyperDiffusion's (3 x 128, 4 bands, 100 000, 2 048)."""

    #: the field and its fitting recipe: batchfield (pi-based encoding on [-1, 1]^3, AdamW, a stop
    #: when the loss stalls) or hyperdiffusion (MLP3D: 2^l encoding on [-0.5, 0.5]^3, Adam with a
    #: plateau schedule, early stop after 50 stale epochs)
    field: Literal["batchfield", "hyperdiffusion"] = "batchfield"
    hidden: int = 128  #: width of every hidden layer, in units
    layers: int = 3  #: number of hidden layers
    bands: int = 4  #: frequency bands of the position encoding (HyperDiffusion: multires 4)
    #: batchfield: training points per shape (half uniform in the box, half within 5 cm of the
    #: surface); hyperdiffusion: its n_points, that many jittered surface points plus as many
    #: uniform points (a pool of twice this)
    points: int = 100_000
    batch: int = 2048  #: points per shape per step
    #: learning rate; default 5e-3 (AdamW) for batchfield, 1e-2 (Adam) for hyperdiffusion
    lr: float | None = None
    #: batchfield: a shape is finished after this many of its steps, or earlier when it stalls
    max_steps: int = 600
    #: batchfield: a shape stalls when its loss EMA has not improved by --plateau-tol in this many
    #: of its steps
    plateau_steps: int = 150
    #: batchfield: the relative improvement of the loss EMA that counts (0.02 = 2 %)
    plateau_tol: float = 0.02
    #: hyperdiffusion: a shape is finished after this many of its epochs at most
    max_epochs: int = 5000
    slots: int = 16  #: shapes trained at once per process (changes no shape's weights)
    checkpoint_every: int = (
        100  #: bank steps between checkpoints (finished shapes are written then)
    )
    shard_size: int = 64  #: shapes per safetensors shard
    #: start every shape but shape 0 from shape 0's fitted weights (HyperDiffusion's first_weights:
    #: one aligned weight space), on any number of processes
    first_weights: bool = False
    #: batchfield: the fraction of each batch drawn uniformly in the box afresh every step and
    #: labelled exactly (procedural shapes; mesh shapes always draw from their pool)
    fresh_uniform: float = 0.25
    #: seed of every shape's initial weights, pool and batches (with the shape's index)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.field not in RECIPES:
            raise ValueError(f"--field must be one of {', '.join(RECIPES)}, got {self.field!r}")
        for name in ("hidden", "layers", "bands", "points", "batch", "max_steps", "slots"):
            if getattr(self, name) < 1:
                raise ValueError(
                    f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}"
                )
        for name in ("plateau_steps", "checkpoint_every", "shard_size", "max_epochs"):
            if getattr(self, name) < 1:
                raise ValueError(
                    f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}"
                )
        if self.lr is not None and not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"--lr must be a finite number > 0, got {self.lr}")
        if not 0.0 <= self.fresh_uniform <= 1.0:
            raise ValueError(f"--fresh-uniform must lie in [0, 1], got {self.fresh_uniform}")
        if not 0 <= self.plateau_tol < 1:
            raise ValueError(f"--plateau-tol must be in [0, 1), got {self.plateau_tol}")
        if self.field == "hyperdiffusion" and 2 * self.points < self.batch:
            raise ValueError(
                f"--points {self.points} makes a pool of {2 * self.points}, less than one "
                f"--batch of {self.batch}"
            )

    @property
    def learning_rate(self) -> float:
        """``lr``, or the recipe's default (HyperDiffusion's 1e-2, batchfield's 5e-3)."""
        if self.lr is not None:
            return self.lr
        return HYPERDIFFUSION["lr"] if self.field == "hyperdiffusion" else 5e-3

    @property
    def pool(self) -> int:
        """Training points per shape."""
        return 2 * self.points if self.field == "hyperdiffusion" else self.points


#: settings that change how a run is organised, never a shape's weights
RUN_CONTROL = ("slots", "checkpoint_every", "shard_size")


def settings_of(cfg: FitConfig, shapes) -> dict:
    """What the weights of a dataset depend on: the fit settings (less :data:`RUN_CONTROL`) and
    the shape set; stored in every rank manifest and checkpoint, compared on every restart."""
    config = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in RUN_CONTROL}
    return {"config": config, "shape_set": shape_set(shapes)}


def make_field(cfg: FitConfig) -> bf.nn.Chain:
    """One shape's field: frequency encoding → ``layers`` × ``hidden`` ReLU MLP → occupancy logit
    (frequencies ``π·2^l`` for the batchfield recipe, ``2^l`` for hyperdiffusion)."""
    enc = FrequencyEncoding(cfg.bands, base=math.pi if cfg.field == "batchfield" else 1.0)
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


def _shape_seed(cfg: FitConfig, index: int, stream: int) -> int:
    """The seed of one of a shape's random streams (0: its initial weights, 1: its batches, 2: its
    pool of points): a function of the shape's index and ``--seed`` only, so a shape's weights do
    not depend on the number of processes, the slots or the shapes trained beside it."""
    return ((cfg.seed * 1_000_003 + index) * 8 + stream) % (2**63)


def initial_field(cfg: FitConfig, index: int) -> torch.nn.Module:
    """Shape ``index``'s freshly initialised field (``nn.Linear``'s initialisation, seeded by the
    shape and ``--seed``; the global random stream is left alone)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(_shape_seed(cfg, index, 0))
        return make_field(cfg)


def shape_pool(view: FieldView, cfg: FitConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Shape ``view``'s training points and labels (``[cfg.pool, 3]``, ``[cfg.pool]``); the same in
    every process and on every restart."""
    g = torch.Generator().manual_seed(_shape_seed(cfg, view.index, 2))
    if cfg.field == "hyperdiffusion":
        return hyperdiffusion_pool(view, cfg.points, g)
    p, lab = training_points(view, cfg.points, g)
    fill = torch.arange(cfg.points) % len(p)  # (rejection sampling may return a few less)
    return p[fill], lab[fill]


@dataclass
class _Live:
    """One shape in a slot: its progress, its batch stream and (hyperdiffusion) its schedule."""

    index: int
    rng: torch.Tensor  #: the state of the shape's batch generator
    steps: int = 0
    ema: float = math.inf
    best: float = math.inf
    best_step: int = 0
    epoch_loss: float = 0.0  #: hyperdiffusion: the sum of this epoch's batch losses so far
    plateau: dict | None = None  #: hyperdiffusion: the Plateau state


def fit(shapes, out: Path, cfg: FitConfig, progress: bool = False) -> dict:
    """Fit this rank's shapes into ``out`` (see the module docstring); returns a summary.

    With ``WORLD_SIZE > 1`` (``torchrun``), ``torch.distributed`` is initialised (gloo on CPU), and
    after every rank is done rank 0 merges their manifests into ``out/manifest.json``.

    Raises:
        ValueError: ``out`` holds shapes fitted with other settings or another shape set (naming
            the difference), or a ``manifest.json`` that ``shape-fields fit`` did not write.
    """
    rank, world = _rank()
    distributed = world > 1
    if distributed and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("gloo")
    out = Path(out)
    _check_foreign(out)
    rank_dir = out / f"rank-{rank}"
    rank_dir.mkdir(parents=True, exist_ok=True)
    # one process per rank folder: a second `shape-fields fit` into it fails at once, naming it
    lock = FolderLock(rank_dir, what="shape-fields rank folder").acquire()
    try:
        _check_settings(out, settings_of(cfg, shapes), shapes)
        return _fit_rank(shapes, out, cfg, progress, rank, world, rank_dir)
    finally:
        lock.release()


def _differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key} {a!r} (this command: {b!r})")
    return out


def _check_foreign(out: Path) -> None:
    """Refuse a folder whose ``manifest.json`` this command did not write (it is never replaced)."""
    top = out / "manifest.json"
    if top.exists():
        try:
            manifest = json.loads(top.read_text())
        except (OSError, ValueError):
            manifest = None
        if not (
            isinstance(manifest, dict)
            and str(manifest.get("format", "")).startswith("batchfield-shape-fields")
        ):
            raise ValueError(
                f"{top} was not written by shape-fields fit; give another --out (it is not replaced)"
            )


def _check_settings(out: Path, settings: dict, shapes) -> None:
    """Refuse a folder whose stored shapes were fitted otherwise, naming the difference."""
    for path in sorted(out.glob("rank-*/manifest.json")):
        stored = read_json(path)
        old = stored.get("settings") if isinstance(stored, dict) else None
        if old is not None and old != settings:
            diff = "; ".join(_differences(old, settings)[:6])
            raise ValueError(
                f"{path} holds shapes fitted with other settings: {diff}. Fit into a new --out, "
                "or give the same settings to go on"
            )
        for r in stored.get("shapes", []) if isinstance(stored, dict) else []:
            i = r.get("index")
            if not isinstance(i, int) or not 0 <= i < len(shapes):
                raise ValueError(f"{path}: shape {i!r} is not in this shape set of {len(shapes)}")
            if r.get("hash") != shapes[i].digest:
                raise ValueError(
                    f"{path}: shape {i} ({r.get('id')}) was fitted on another shape than "
                    f"{shapes[i].source} is now; fit into a new --out"
                )


def _fit_rank(
    shapes, out: Path, cfg: FitConfig, progress: bool, rank: int, world: int, rank_dir: Path
) -> dict:
    distributed = world > 1
    settings = settings_of(cfg, shapes)
    timing = {"build_seconds": 0.0, "points_seconds": 0.0, "held_out_seconds": 0.0}
    wall0 = time.perf_counter()
    t = time.perf_counter()
    bf.fused.fused_kernel()  # the engine's build (once per machine) is not fitting time
    timing["build_seconds"] = time.perf_counter() - t

    factory = lambda: make_field(cfg)  # noqa: E731
    optimizer = "adam" if cfg.field == "hyperdiffusion" else "adamw"
    bank = bf.ModelBank(
        factory, capacity=cfg.slots, lr=cfg.learning_rate, seed=cfg.seed, optimizer=optimizer
    )
    writer = DatasetWriter(rank_dir, rank, cfg.shard_size, bank, settings)
    done = set(finished_records(out))  # finished by any rank of any earlier run
    mine = [i for i in range(rank, len(shapes), world)]
    live: dict[int, _Live] = {}
    state_path = rank_dir / "state.pt"
    if state_path.exists():  # a restart: the in-flight shapes continue where they were
        state = bf.load_state(state_path)
        if state.get("settings") != settings:
            diff = "; ".join(_differences(state.get("settings") or {}, settings)[:6])
            raise ValueError(
                f"{state_path} was written with other settings ({diff or 'an older version'}); "
                "fit into a new --out or give the same ones"
            )
        if state["world"] == world and state["slots"] == cfg.slots:
            bank.load_state_dict(state["bank"])
            live = {int(s): _Live(**v) for s, v in state["live"].items()}
            gone = [s for s, v in live.items() if v.index in done]  # written before the crash
            bank.remove(gone)
            for s in gone:
                del live[s]
        else:  # other processes or slots: the in-flight shapes start again (same weights)
            log.info(
                "rank %d: %s holds another layout; its in-flight shapes start over",
                rank,
                state_path,
            )
        log.info("rank %d resumes: %d finished, %d in flight", rank, len(done), len(live))
    views: dict[int, FieldView] = {}
    pool_x = torch.zeros(bank.capacity, cfg.pool, 3)
    pool_y = torch.zeros(bank.capacity, cfg.pool)

    def load_points(slot: int, i: int) -> None:
        nonlocal pool_x, pool_y
        t = time.perf_counter()
        if bank.capacity > len(pool_x):
            grow = bank.capacity - len(pool_x)
            pool_x = torch.cat([pool_x, torch.zeros(grow, cfg.pool, 3)])
            pool_y = torch.cat([pool_y, torch.zeros(grow, cfg.pool)])
        views[slot] = field_view(shapes[i], cfg.field)
        pool_x[slot], pool_y[slot] = shape_pool(views[slot], cfg)
        timing["points_seconds"] += time.perf_counter() - t

    for slot, v in live.items():
        load_points(slot, v.index)

    fitted, steps, fit_seconds = 0, 0, 0.0
    bar = None
    if progress and rank == 0:  # (one bar: the ranks' bars would overwrite each other)
        from tqdm import tqdm

        bar = tqdm(
            total=len(mine),
            initial=len(done & set(mine)),
            unit="shape",
            dynamic_ncols=True,
            desc=f"rank 0 of {world}" if world > 1 else None,
        )
    per_epoch = cfg.pool // cfg.batch

    def checkpoint() -> None:
        writer.flush()  # finished shapes first, then the state that no longer lists them
        bf.save_state(
            {
                "settings": settings,
                "world": world,
                "slots": cfg.slots,
                "bank": bank.state_dict(),
                "live": {str(s): dataclasses.asdict(v) for s, v in live.items()},
            },
            state_path,
        )

    def train(queue: list[int], anchor: torch.nn.Module | None) -> None:
        nonlocal fitted, steps, fit_seconds
        while queue or live:
            t0 = time.perf_counter()
            while queue and len(live) < cfg.slots:
                i = queue.pop(0)
                init = anchor if (anchor is not None and i != 0) else initial_field(cfg, i)
                (slot,) = bank.add(1, init=[init])
                rng = torch.Generator().manual_seed(_shape_seed(cfg, i, 1)).get_state()
                live[slot] = _Live(i, rng)
                if cfg.field == "hyperdiffusion":
                    live[slot].plateau = dataclasses.asdict(Plateau(cfg.learning_rate))
                fit_seconds += time.perf_counter() - t0
                load_points(slot, i)
                t0 = time.perf_counter()
            slots = sorted(live)
            x = torch.empty(len(slots), cfg.batch, 3)
            y = torch.empty(len(slots), cfg.batch, 1)
            fresh = int(cfg.batch * cfg.fresh_uniform) if cfg.field == "batchfield" else 0
            for j, s in enumerate(slots):  # each shape draws from its own stream
                v = live[s]
                g = torch.Generator()
                g.set_state(v.rng)
                pick = torch.randint(cfg.pool, (cfg.batch,), generator=g)
                x[j], y[j, :, 0] = pool_x[s, pick], pool_y[s, pick]
                if fresh and views[s].cheap_occupancy:  # empty space the pool misses is seen too
                    u = torch.rand(fresh, 3, generator=g, dtype=torch.float64) * 2 - 1
                    x[j, :fresh] = u.float()
                    y[j, :fresh, 0] = views[s].occupancy(u).float()
                v.rng = g.get_state()
            logits = bank(x, ids=slots)
            bce = F.binary_cross_entropy_with_logits(logits, y, reduction="none")
            # hyperdiffusion: the sum over a batch's points, as its loop; batchfield: the mean
            per_shape = (
                bce.sum(dim=(1, 2)) if cfg.field == "hyperdiffusion" else bce.mean(dim=(1, 2))
            )
            per_shape.sum().backward()
            bank.step()
            bank.zero_grad()
            steps += 1
            finished = []
            for s, loss in zip(slots, per_shape.detach().tolist()):
                v = live[s]
                v.steps += 1
                v.ema = loss if not math.isfinite(v.ema) else 0.95 * v.ema + 0.05 * loss
                if cfg.field == "hyperdiffusion":
                    v.epoch_loss += loss
                    if v.steps % per_epoch == 0:  # the end of this shape's epoch
                        plateau = Plateau(**v.plateau)
                        stop = plateau.epoch_end(v.epoch_loss / per_epoch)
                        v.plateau, v.epoch_loss = dataclasses.asdict(plateau), 0.0
                        bank.set_hparams([s], lr=plateau.lr)
                        if stop or plateau.epochs >= cfg.max_epochs:
                            finished.append(s)
                    continue
                if v.ema < v.best * (1 - cfg.plateau_tol):
                    v.best, v.best_step = v.ema, v.steps
                if v.steps >= cfg.max_steps or v.steps - v.best_step >= cfg.plateau_steps:
                    finished.append(s)
            fit_seconds += time.perf_counter() - t0
            for s in finished:
                v = live.pop(s)
                module, view = bank.export(s), views.pop(s)
                t = time.perf_counter()
                iou = _held_out_iou(module, view, cfg)
                timing["held_out_seconds"] += time.perf_counter() - t
                metrics = {"steps": v.steps, "loss": v.ema, "iou": iou}
                if v.plateau is not None:
                    metrics |= {"epochs": v.plateau["epochs"], "lr": v.plateau["lr"]}
                writer.add(view, bank, s, metrics)
                bank.remove([s])
                fitted += 1
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(
                        shapes_per_s=f"{fitted / max(fit_seconds, 1e-9):.2f}", refresh=False
                    )
            if steps % cfg.checkpoint_every == 0 or not (queue or live):
                checkpoint()

    anchor = None
    if cfg.first_weights:  # every shape but 0 starts from shape 0's fitted weights
        if 0 in mine and 0 not in done:
            train([] if any(v.index == 0 for v in live.values()) else [0], None)
            done = set(finished_records(out))
        if distributed:
            torch.distributed.barrier()  # shape 0 is written before any rank reads it
        anchor = read_row(out, 0, factory)
    queue = [i for i in mine if i not in done and i not in {v.index for v in live.values()}]
    train(queue, anchor)
    checkpoint()
    if bar is not None:
        bar.close()
    if distributed:
        torch.distributed.barrier()
    summary = {
        "rank": rank,
        "world": world,
        "fitted": fitted,
        "steps": steps,
        "seconds": fit_seconds,
        **timing,
        "wall_seconds": time.perf_counter() - wall0,
    }
    bf.io.write_atomic(rank_dir / "timing.json", json.dumps(summary, indent=1))
    if rank == 0:
        summary["manifest"] = str(merge_manifests(out, cfg, shapes, settings))
    if distributed:
        torch.distributed.barrier()
    log.info(
        "rank %d: %d shapes in %.1f s of fitting (%d bank steps of up to %d shapes)",
        rank, fitted, fit_seconds, steps, cfg.slots,
    )  # fmt: skip
    return summary


@torch.no_grad()
def _held_out_iou(module: torch.nn.Module, view: FieldView, cfg: FitConfig) -> float:
    """IoU on fresh points drawn as the training pool is, from another stream."""
    g = torch.Generator().manual_seed(10_000_019 + view.index)
    if cfg.field == "hyperdiffusion":
        pts, truth = hyperdiffusion_pool(view, cfg.points, g)
    else:
        pts, truth = training_points(view, cfg.points, g)
    return occupancy_iou(module(pts).squeeze(-1) > 0, truth > 0.5)
