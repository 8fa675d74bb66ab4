"""``kilo-fields distil``: a teacher radiance field into a grid of tiny fields, in two phases.

1. **Distillation** (cells are independent): every step, ``distil_points`` points drawn uniformly
   in each occupied cell with random view directions; each cell's field matches the teacher's
   alpha (``1 − exp(−sigma · δ)`` over one render step δ) and colour there (squared errors, a mean
   per cell, summed over cells, so no cell's gradient depends on another's). Under ``torchrun``
   each rank distils the cells ``slot ≡ rank (mod world)`` into its own bank, ``rank-<r>/``; the
   points of a step and a cell's first weights depend only on ``--seed``, the step and the cell,
   so a cell's distilled weights do not depend on the number of processes.
2. **Fine-tuning** (rank 0, every cell together): batches of ``rays`` random pixels of
   ``train_views`` teacher renders; each ray's samples in occupied voxels routed to their cells
   (packed evaluation), volume-rendered, and a photometric loss.

Every ``checkpoint_every`` steps the phase's state (bank, optimiser, step, random stream) is saved
atomically; the same command on the same folder resumes where the last checkpoint left off, and
on a finished folder does nothing. The result: ``fields.pt`` (a :func:`batchfield.save_bank`
checkpoint with the cell grid), ``fields.safetensors`` (every field's weights, the cells and the
occupancy grid) and ``summary.json``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

import batchfield as bf
from batchfield.io import FolderLock, load_state, save_state, write_atomic

from .fields import FieldShape, RenderStats, Views, density, make_cell, render_fields, view_rays
from .grid import CellGrid, build_grid
from .teacher import Teacher, load_teacher, render_teacher, teacher_digest

log = logging.getLogger("kilo_fields")

FORMAT = "batchfield-kilo-fields/1"

__all__ = ["DistilConfig", "distil", "load_fields", "psnr"]


@dataclass
class DistilConfig:
    """Settings of kilo-fields distil (KiloNeRF's field: position 10 bands, direction 4 bands,
    hidden 32)."""

    #: the teacher: "analytic" (the built-in scene of primitives) or a torch.export program
    #: (.pt2) whose forward(x [P, 3], d [P, 3]) returns (sigma [P], rgb [P, 3]) in [-1, 1]^3
    teacher: str = "analytic"
    scene_seed: int = 0  #: the analytic scene's layout (0: the documented one)
    grid: int = 8  #: cells per axis (G: up to G^3 fields; only occupied cells get one)
    pos_bands: int = 10  #: frequency bands of the cell-local position (base 1)
    dir_bands: int = 4  #: frequency bands of the view direction (base 1)
    hidden: int = 32  #: width of every hidden layer
    layers: int = 2  #: hidden layers of the density trunk (then the colour layer)
    sub: int = 4  #: occupancy voxels per cell and axis (empty-space skipping)
    threshold: float = 0.01  #: a voxel is occupied above this alpha over its size
    distil_steps: int = 300  #: distillation steps
    distil_points: int = 128  #: points per cell per distillation step
    distil_lr: float = 2e-3  #: Adam's learning rate in the distillation
    finetune_steps: int = 600  #: fine-tuning steps on rendered rays
    rays: int = 1024  #: rays per fine-tuning step
    samples: int = 128  #: samples per ray (before empty-space skipping)
    finetune_lr: float = 5e-4  #: Adam's learning rate in the fine-tuning
    train_views: int = 40  #: teacher renders the fine-tuning draws its rays from
    size: int = 64  #: width and height of those renders, in pixels
    teacher_samples: int = 256  #: samples per ray of the teacher's renders
    seed: int = 0  #: the seed of every random stream
    checkpoint_every: int = 50  #: steps between checkpoints

    def __post_init__(self) -> None:
        for name in (
            "grid", "sub", "distil_points", "rays", "samples", "train_views",
            "teacher_samples", "checkpoint_every",
        ):  # fmt: skip
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be an int >= 1, got {value!r}")
        for name in ("distil_steps", "finetune_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be an int >= 0, got {value!r}")
        for name in ("distil_lr", "finetune_lr"):
            value = getattr(self, name)
            if not (value > 0 and value < float("inf")):
                raise ValueError(
                    f"--{name.replace('_', '-')} must be a positive number, got {value!r}"
                )
        if not 0 < self.threshold < 1:
            raise ValueError(f"--threshold must be in (0, 1), got {self.threshold!r}")
        if self.size < 8:
            raise ValueError(f"--size must be >= 8 pixels, got {self.size}")
        FieldShape(self.pos_bands, self.dir_bands, self.hidden, self.layers)  # (checks them)

    @property
    def field(self) -> FieldShape:
        return FieldShape(self.pos_bands, self.dir_bands, self.hidden, self.layers)

    @property
    def delta(self) -> float:
        """One render step through the cube's diagonal: the δ of the distillation's alpha."""
        return 2.0 * 3**0.5 / self.samples


RUN_CONTROL = ("checkpoint_every",)  #: settings a resumed run may change


def settings_of(cfg: DistilConfig, teacher: Teacher) -> dict:
    fields = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in RUN_CONTROL}
    return {"format": FORMAT, "config": fields, "teacher": teacher_digest(teacher)}


def _rank() -> tuple[int, int]:
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


def _barrier(world: int) -> None:
    if world > 1:
        torch.distributed.barrier()


def _cell_seed(cfg: DistilConfig, cell: int, stream: int) -> int:
    return ((cfg.seed * 1_000_003 + cell) * 4 + stream) % (2**63)


def initial_fields(cfg: DistilConfig, cells: list[int]) -> list[torch.nn.Module]:
    """Each cell's first field, seeded by the cell and ``--seed`` only."""
    out = []
    with torch.random.fork_rng(devices=[]):
        for c in cells:
            torch.manual_seed(_cell_seed(cfg, c, 0))
            out.append(make_cell(cfg.field))
    return out


def _new_bank(cfg: DistilConfig, n: int, lr: float) -> bf.ModelBank:
    return bf.ModelBank(
        lambda: make_cell(cfg.field),
        capacity=max(n, 1),
        lr=lr,
        optimizer="adam",
        weight_decay=0.0,
        seed=cfg.seed,
    )


def psnr(mse: float) -> float:
    """PSNR in dB of a mean squared error of colours in [0, 1]."""
    return float("inf") if mse <= 0 else -10.0 * torch.log10(torch.tensor(mse)).item()


# ---------------------------------------------------------------------------------- entry point
def distil(cfg: DistilConfig, out: Path, progress: bool = False) -> dict:
    """Distil ``cfg.teacher``-described teacher into ``out`` (see the module docstring); returns
    the summary (rank 0) or this rank's distillation report (other ranks).

    Raises:
        ValueError: ``out`` holds a run with other settings (naming them), or files another
            command wrote, or a corrupt checkpoint.
    """
    teacher = load_teacher(cfg.teacher, cfg.scene_seed)
    return distil_teacher(teacher, cfg, out, progress)


def distil_teacher(teacher: Teacher, cfg: DistilConfig, out: Path, progress: bool = False) -> dict:
    """:func:`distil` with a teacher object (a callable ``(x, d) → (sigma, rgb)``)."""
    rank, world = _rank()
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("gloo")
    out = Path(out)
    settings = settings_of(cfg, teacher)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        _check_settings(out, settings)
    _barrier(world)
    if rank != 0:
        _check_settings(out, settings)
    if (out / "summary.json").exists() and (out / "fields.pt").exists():
        if rank == 0:
            log.info("%s is finished (fields.pt, summary.json): nothing to do", out)
        return json.loads((out / "summary.json").read_text())
    timing: dict[str, float] = {}
    t0 = time.perf_counter()
    bf.fused.fused_kernel()  # the engine's build (once per machine) is not distillation time
    timing["build_seconds"] = time.perf_counter() - t0
    if rank == 0 and not (out / "grid.pt").exists():
        t0 = time.perf_counter()
        cg = build_grid(teacher, cfg.grid, cfg.sub, threshold=cfg.threshold)
        save_state(cg.state(), out / "grid.pt")
        timing["grid_seconds"] = time.perf_counter() - t0
        log.info(
            "occupancy grid %d^3: %d of %d cells occupied (%.0f %%)",
            cg.resolution, cg.cells.numel(), cfg.grid**3, 100 * cg.cells.numel() / cfg.grid**3,
        )  # fmt: skip
    _barrier(world)
    cg = CellGrid.from_state(load_state(out / "grid.pt"), str(out / "grid.pt"))
    if cg.cells.numel() == 0:
        raise ValueError(
            f"the teacher has no density above --threshold {cfg.threshold} anywhere in [-1, 1]^3: "
            "no cell is occupied (check the teacher, or lower --threshold)"
        )
    report = _distil_rank(teacher, cfg, out, cg, rank, world, progress)
    _barrier(world)
    if rank != 0:
        if world > 1:
            torch.distributed.destroy_process_group()
        return report
    if world > 1:  # rank 0 fine-tunes alone: it takes the other ranks' threads too
        threads = min(os.cpu_count() or 1, world * torch.get_num_threads())
        log.info("rank 0 fine-tunes every cell on %d threads", threads)
        torch.set_num_threads(threads)
    try:
        summary = _finetune(teacher, cfg, out, cg, world, progress, timing, report)
    finally:
        if world > 1:
            torch.distributed.destroy_process_group()
    return summary


def _check_settings(out: Path, settings: dict) -> None:
    path = out / "settings.json"
    if not path.exists():
        if any(p.name != FolderLock.name for p in out.iterdir()):
            raise ValueError(
                f"{out} holds files but no settings.json: it is not a kilo-fields folder; give "
                "another --out (nothing there is replaced)"
            )
        write_atomic(path, json.dumps(settings, indent=1))
        return
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{path} is not readable JSON ({err}); give another --out") from None
    if not isinstance(old, dict) or old.get("format") != FORMAT:
        raise ValueError(f"{path} was not written by kilo-fields distil; give another --out")
    if old != settings:
        diff = [
            f"{k} {old['config'].get(k)!r} (this command: {v!r})"
            for k, v in settings["config"].items()
            if old.get("config", {}).get(k) != v
        ]
        if old.get("teacher") != settings["teacher"]:
            diff.append(f"teacher {old.get('teacher')} (this command: {settings['teacher']})")
        raise ValueError(
            f"{out} holds a run with other settings: {'; '.join(diff[:6])}. Distil into a new "
            "--out, or give the same settings to go on"
        )


# ---------------------------------------------------------------------------- phase 1: distil
def _distil_rank(
    teacher: Teacher, cfg: DistilConfig, out: Path, cg: CellGrid, rank: int, world: int,
    progress: bool,
) -> dict:  # fmt: skip
    rank_dir = out / f"rank-{rank}"
    rank_dir.mkdir(parents=True, exist_ok=True)
    mine = list(range(rank, cg.cells.numel(), world))  # slots of the full grid this rank distils
    cells = cg.cells[mine]
    path = rank_dir / "distil.pt"
    with FolderLock(rank_dir, what="kilo-fields rank folder"):
        step, bank, losses = 0, None, []
        if path.exists():
            state = load_state(path)
            extra = state.get("extra", {})
            if extra.get("cells") != cells.tolist():
                raise ValueError(
                    f"{path} holds other cells than rank {rank} of {world} distils: the run was "
                    "started with another number of processes; resume it with that number, or "
                    "distil into a new --out"
                )
            bank = bf.io.load_bank(
                path, lambda: make_cell(cfg.field), optimizer="adam", weight_decay=0.0
            )
            step, losses = int(extra["step"]), list(extra.get("losses", []))
            if extra.get("done") and (rank_dir / "report.json").exists():
                return json.loads((rank_dir / "report.json").read_text())
            log.info("rank %d resumes the distillation at step %d", rank, step)
        if bank is None:
            bank = _new_bank(cfg, len(mine), cfg.distil_lr)
            if mine:
                bank.add(len(mine), init=initial_fields(cfg, cells.tolist()))
        centres = cg.centres(cells)
        bar = _bar(progress and rank == 0, cfg.distil_steps, step, "distil")
        t0 = time.perf_counter()
        while step < cfg.distil_steps and mine:
            loss = _distil_step(teacher, cfg, bank, cg, mine, centres, step)
            losses.append(loss)
            step += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.4f}", refresh=False)
            if step % cfg.checkpoint_every == 0 and step < cfg.distil_steps:
                _save(bank, path, cells, step, losses, done=False)
        if bar is not None:
            bar.close()
        seconds = time.perf_counter() - t0
        _save(bank, path, cells, step, losses, done=True)
        report = {"rank": rank, "world": world, "cells": len(mine), "steps": step,
                  "seconds": seconds, "loss": losses[-1] if losses else None}  # fmt: skip
        write_atomic(rank_dir / "report.json", json.dumps(report))
    log.info("rank %d: %d cells distilled in %d steps (%.1f s)", rank, len(mine), step, seconds)
    return report


def _save(
    bank: bf.ModelBank, path: Path, cells: torch.Tensor, step: int, losses: list, done: bool
) -> None:
    bf.save_bank(
        bank,
        path,
        extra={"cells": cells.tolist(), "step": step, "losses": losses[-1000:], "done": done},
    )


def _distil_step(
    teacher: Teacher, cfg: DistilConfig, bank: bf.ModelBank, cg: CellGrid, mine: list[int],
    centres: torch.Tensor, step: int,
) -> float:  # fmt: skip
    """One distillation step of this rank's cells; the points of step ``step`` are drawn for every
    cell of the grid (so that a cell's points do not depend on the ranks) and ours taken."""
    g = torch.Generator().manual_seed(_cell_seed(cfg, step, 1))
    n, B = cg.cells.numel(), cfg.distil_points
    u = torch.rand(n, B, 3, generator=g)[mine]
    dirs = F.normalize(torch.randn(n, B, 3, generator=g)[mine], dim=-1)
    x = centres.unsqueeze(1) + (2 * u - 1) * cg.half
    sigma_t, rgb_t = teacher(x.reshape(-1, 3), dirs.reshape(-1, 3))
    alpha_t = (1 - torch.exp(-sigma_t * cfg.delta)).reshape(len(mine), B)
    raw, rgb = bank(x, dirs, centre=centres, scale=cg.half)
    alpha = 1 - torch.exp(-density(raw) * cfg.delta)
    per_cell = (alpha - alpha_t).square().mean(1) + (
        rgb - rgb_t.reshape(len(mine), B, 3)
    ).square().mean((1, 2))
    per_cell.sum().backward()
    bank.step()
    bank.zero_grad()
    return float(per_cell.detach().mean())


# --------------------------------------------------------------------------- phase 2: finetune
def _merge(cfg: DistilConfig, out: Path, cg: CellGrid, world: int) -> bf.ModelBank:
    """The ranks' distilled banks as one bank over every occupied cell (slot ``s`` = cell
    ``cells[s]``); refuses a cell that is missing or distilled twice."""
    owner: dict[int, tuple[bf.ModelBank, int]] = {}
    for rank_dir in sorted(out.glob("rank-*")):
        path = rank_dir / "distil.pt"
        if not path.exists():
            continue
        extra = load_state(path).get("extra", {})
        if not extra.get("done"):
            raise ValueError(f"{path}: rank {rank_dir.name} did not finish its distillation")
        bank = bf.io.load_bank(
            path, lambda: make_cell(cfg.field), optimizer="adam", weight_decay=0.0
        )
        for j, cell in enumerate(extra["cells"]):
            if cell in owner:
                raise ValueError(f"cell {cell} was distilled twice ({path} and another rank)")
            owner[cell] = (bank, bank.live_ids[j])
    missing = [c for c in cg.cells.tolist() if c not in owner]
    if missing:
        raise ValueError(
            f"{len(missing)} occupied cells were not distilled (first: {missing[:5]}); run the "
            f"same command again with the same number of processes ({world}) to finish them"
        )
    merged = _new_bank(cfg, cg.cells.numel(), cfg.finetune_lr)
    merged.add(cg.cells.numel(), init=[owner[c][0].export(owner[c][1]) for c in cg.cells.tolist()])
    return merged


def teacher_views(teacher: Teacher, cfg: DistilConfig, out: Path) -> tuple[Views, torch.Tensor]:
    """The fine-tuning's reference images ``[V, H·W, 3]`` (rendered once, kept in the folder)."""
    views = Views.random(cfg.train_views, cfg.size, seed=cfg.seed + 1)
    path = out / "teacher_views.pt"
    if path.exists():
        images = load_state(path)["rgb"]
        if tuple(images.shape) == (cfg.train_views, cfg.size * cfg.size, 3):
            return views, images
    images = torch.stack(
        [
            render_teacher(teacher, *view_rays(views, k), cfg.teacher_samples)[0]
            for k in range(cfg.train_views)
        ]
    )
    save_state({"rgb": images}, path)
    return views, images


def _finetune(
    teacher: Teacher, cfg: DistilConfig, out: Path, cg: CellGrid, world: int, progress: bool,
    timing: dict, report: dict,
) -> dict:  # fmt: skip
    path = out / "finetune.pt"
    with FolderLock(out, what="kilo-fields folder"):
        t0 = time.perf_counter()
        views, images = teacher_views(teacher, cfg, out)
        timing["teacher_views_seconds"] = time.perf_counter() - t0
        rays = [view_rays(views, k) for k in range(cfg.train_views)]
        origins = torch.stack([r[0] for r in rays]).reshape(-1, 3)
        directions = torch.stack([r[1] for r in rays]).reshape(-1, 3)
        targets = images.reshape(-1, 3)
        g = torch.Generator().manual_seed(_cell_seed(cfg, 0, 2))
        step, losses = 0, []
        if path.exists():
            state = load_state(path)
            extra = state["extra"]
            bank = bf.io.load_bank(
                path, lambda: make_cell(cfg.field), optimizer="adam", weight_decay=0.0
            )
            step, losses = int(extra["step"]), list(extra["losses"])
            g.set_state(extra["generator"])
            log.info("the fine-tuning resumes at step %d", step)
        else:
            bank = _merge(cfg, out, cg, world)
        centres = cg.centres()
        bar = _bar(progress, cfg.finetune_steps, step, "fine-tune")
        t0 = time.perf_counter()
        samples_kept = 0
        while step < cfg.finetune_steps:
            pick = torch.randint(0, targets.shape[0], (cfg.rays,), generator=g)
            stats = RenderStats()
            rgb, _ = render_fields(
                bank, cg, centres, origins[pick], directions[pick], cfg.samples, generator=g,
                stats=stats,
            )  # fmt: skip
            loss = (rgb - targets[pick]).square().mean()
            loss.backward()
            bank.step()
            bank.zero_grad()
            losses.append(float(loss.detach()))
            samples_kept += stats.kept
            step += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(psnr=f"{psnr(losses[-1]):.1f}", refresh=False)
            if step % cfg.checkpoint_every == 0 and step < cfg.finetune_steps:
                bf.save_bank(
                    bank, path, extra={"step": step, "losses": losses, "generator": g.get_state()}
                )
        if bar is not None:
            bar.close()
        timing["finetune_seconds"] = time.perf_counter() - t0
        summary = _write_result(bank, cg, cfg, out, losses, timing, report, samples_kept, world)
        for stale in [path, *out.glob("rank-*/distil.pt")]:
            stale.unlink(missing_ok=True)
    return summary


def _write_result(
    bank: bf.ModelBank, cg: CellGrid, cfg: DistilConfig, out: Path, losses: list, timing: dict,
    report: dict, samples_kept: int, world: int,
) -> dict:  # fmt: skip
    from safetensors.torch import save

    bf.save_bank(bank, out / "fields.pt", extra={"grid": cg.state(), "format": FORMAT})
    tensors = {f"fields.{k}": v.detach().contiguous() for k, v in bank.select().items()}
    tensors.update(
        cells=cg.cells.contiguous(),
        centres=cg.centres().contiguous(),
        occupancy=cg.occupancy.to(torch.uint8).contiguous(),
    )
    meta = {"format": FORMAT, "grid": str(cg.grid), "sub": str(cg.sub),
            "field": json.dumps(dataclasses.asdict(cfg.field))}  # fmt: skip
    write_atomic(out / "fields.safetensors", save(tensors, metadata=meta))
    tail = losses[-20:]
    n = cg.cells.numel()
    reports = [json.loads(p.read_text()) for p in sorted(out.glob("rank-*/report.json"))]
    reports = [r for r in reports if r.get("world") == world] or [report]
    summary = {
        "grid": cfg.grid,
        "cells": cfg.grid**3,
        "fields": n,
        "occupied_fraction": n / cfg.grid**3,
        "voxels_occupied_fraction": float(cg.occupancy.float().mean()),
        "parameters_per_field": bank.parameters_per_model(),
        "bytes_per_field": bank.bytes_per_model()["params"],
        "processes": world,
        "distil": reports,  #: each rank's cells, steps, seconds and last loss
        "finetune_steps": len(losses),
        "finetune_psnr_last20": psnr(sum(tail) / len(tail)) if tail else None,
        "finetune_samples_per_step": samples_kept / max(1, cfg.finetune_steps),
        **timing,
    }
    write_atomic(out / "summary.json", json.dumps(summary, indent=1))
    log.info(
        "%d fields (%.0f %% of %d^3 cells); fine-tuning PSNR %.2f dB on its last rays; %s",
        n, 100 * n / cfg.grid**3, cfg.grid, summary["finetune_psnr_last20"] or float("nan"), out / "fields.pt",
    )  # fmt: skip
    return summary


def _bar(show: bool, total: int, start: int, what: str):
    if not show or total == 0:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=start, desc=what, unit="step", dynamic_ncols=True)


def load_fields(folder: Path) -> tuple[bf.ModelBank, CellGrid, DistilConfig, dict]:
    """A finished folder's bank, cell grid, settings and summary.

    Raises:
        ValueError: the folder has no finished distillation (naming what is missing)."""
    folder = Path(folder)
    for name in ("settings.json", "fields.pt"):
        if not (folder / name).is_file():
            raise ValueError(
                f"{folder}: no {name} — not a finished kilo-fields folder (run kilo-fields distil "
                f"--out {folder} first)"
            )
    settings = json.loads((folder / "settings.json").read_text())
    if not isinstance(settings, dict) or settings.get("format") != FORMAT:
        raise ValueError(f"{folder / 'settings.json'} was not written by kilo-fields distil")
    cfg = DistilConfig(**settings["config"])
    state = load_state(folder / "fields.pt")
    cg = CellGrid.from_state(state.get("extra", {}).get("grid", {}), str(folder / "fields.pt"))
    bank = bf.io.load_bank(
        folder / "fields.pt", lambda: make_cell(cfg.field), optimizer="adam", weight_decay=0.0
    )
    if bank.num_live != cg.cells.numel():
        raise ValueError(
            f"{folder / 'fields.pt'}: {bank.num_live} fields for {cg.cells.numel()} occupied cells"
        )
    json.loads((folder / "summary.json").read_text()) if (folder / "summary.json").exists() else {}
    return bank, cg, cfg, settings
