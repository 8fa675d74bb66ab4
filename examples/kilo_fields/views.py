"""``kilo-fields render`` (novel views, RGB and depth PNGs) and ``kilo-fields eval`` (PSNR and
SSIM against the teacher on held-out views, per-cell statistics, timings)."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

import batchfield as bf
from batchfield.io import write_atomic

from .distil import load_fields, psnr
from .fields import RenderStats, Views, render_fields, view_rays
from .grid import CellGrid
from .teacher import load_teacher, render_teacher

log = logging.getLogger("kilo_fields")

__all__ = ["evaluate", "render", "render_view", "ssim"]

EVAL_SEED = 7919  #: the held-out views' seed (never the training views')


@torch.no_grad()
def render_view(
    bank: bf.ModelBank, cg: CellGrid, views: Views, index: int, samples: int,
    chunk: int = 4096, stats: RenderStats | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """View ``index`` through the grid of fields: ``(rgb [H, W, 3], depth [H, W])``, samples at
    their bins' centres (no jitter: the same image every time)."""
    o, d = view_rays(views, index)
    centres = cg.centres()
    rgb, depth = [], []
    for a in range(0, o.shape[0], chunk):
        c, z = render_fields(bank, cg, centres, o[a : a + chunk], d[a : a + chunk], samples,
                             jitter=False, stats=stats)  # fmt: skip
        rgb.append(c)
        depth.append(z)
    h, w = views.camera.height, views.camera.width
    return torch.cat(rgb).reshape(h, w, 3), torch.cat(depth).reshape(h, w)


def _png_rgb(rgb: torch.Tensor) -> np.ndarray:
    return (rgb.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)


def _png_depth(depth: torch.Tensor) -> np.ndarray:
    """Depth as 16-bit millimetres (the scene's units × 1000), the TUM convention."""
    return np.clip(depth.numpy() * 1000 + 0.5, 0, 65535).astype(np.uint16)


def render(folder: Path, views: int = 8, size: int = 128, elevation: float = 30.0,
           progress: bool = True) -> list[Path]:  # fmt: skip
    """Render ``views`` novel views on an orbit around the scene into ``folder/renders``:
    ``view_<k>_rgb.png`` (8-bit) and ``view_<k>_depth.png`` (16-bit, millimetres)."""
    from PIL import Image

    if views < 1:
        raise ValueError(f"--views must be >= 1, got {views}")
    bank, cg, cfg, _ = load_fields(folder)
    orbit = Views.orbit(views, size, elevation)
    out = Path(folder) / "renders"
    out.mkdir(exist_ok=True)
    written = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=views, desc="render", unit="view", dynamic_ncols=True)
    for k in range(views):
        rgb, depth = render_view(bank, cg, orbit, k, cfg.samples)
        for name, array in (
            (f"view_{k:03d}_rgb.png", _png_rgb(rgb)),
            (f"view_{k:03d}_depth.png", _png_depth(depth)),
        ):
            path = out / name
            tmp = path.with_suffix(".tmp.png")
            Image.fromarray(array).save(tmp)
            tmp.replace(path)
            written.append(path)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    log.info("%d views (%d x %d) in %s", views, size, size, out)
    return written


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """Structural similarity of two ``[H, W, 3]`` images in [0, 1] (scikit-image, 7×7 windows)."""
    from skimage.metrics import structural_similarity

    return float(structural_similarity(a, b, channel_axis=-1, data_range=1.0))


def evaluate(folder: Path, views: int = 4, size: int = 128) -> dict:
    """PSNR and SSIM of the fields against the teacher's renders of ``views`` held-out views
    (``size``² pixels, drawn by a seed the training never uses), per-cell statistics of those
    renders' samples, and timings; writes ``eval.json`` and ``eval.md``."""
    if views < 1:
        raise ValueError(f"--views must be >= 1, got {views}")
    folder = Path(folder)
    bank, cg, cfg, settings = load_fields(folder)
    teacher = load_teacher(cfg.teacher, cfg.scene_seed)
    held_out = Views.random(views, size, seed=EVAL_SEED)
    rows, stats = [], RenderStats()
    student_s = teacher_s = 0.0
    for k in range(views):
        t0 = time.perf_counter()
        rgb, _ = render_view(bank, cg, held_out, k, cfg.samples, stats=stats)
        student_s += time.perf_counter() - t0
        t0 = time.perf_counter()
        ref, _ = render_teacher(teacher, *view_rays(held_out, k), cfg.teacher_samples)
        teacher_s += time.perf_counter() - t0
        ref = ref.reshape(size, size, 3)
        mse = float((rgb - ref).square().mean())
        rows.append({"view": k, "psnr": psnr(mse), "ssim": ssim(rgb.numpy(), ref.numpy())})
    per_slot = stats.per_slot if stats.per_slot is not None else torch.zeros(cg.cells.numel())
    counts = per_slot.double()
    result = {
        "views": rows,
        "psnr": float(np.mean([r["psnr"] for r in rows])),
        "ssim": float(np.mean([r["ssim"] for r in rows])),
        "size": size,
        "cells": {
            "grid": cg.grid,
            "fields": cg.cells.numel(),
            "occupied_fraction": cg.cells.numel() / cg.grid**3,
            "samples_drawn": stats.drawn,
            "samples_kept": stats.kept,
            "kept_fraction": stats.kept / max(1, stats.drawn),
            "samples_per_field_min": int(counts.min()) if counts.numel() else 0,
            "samples_per_field_median": float(counts.median()) if counts.numel() else 0.0,
            "samples_per_field_max": int(counts.max()) if counts.numel() else 0,
            "fields_without_samples": int((counts == 0).sum()),
        },
        "timing": {
            "ms_per_view": 1000 * student_s / views,
            "teacher_ms_per_view": 1000 * teacher_s / views,
            "samples_per_second": stats.kept / max(student_s, 1e-9),
        },
    }
    c, t = result["cells"], result["timing"]
    lines = [
        f"# kilo-fields eval: {folder}",
        "",
        f"{views} held-out views of {size}x{size} against the teacher ({settings['teacher']['teacher']}).",
        "",
        "| view | PSNR [dB] | SSIM |",
        "|---|---|---|",
        *[f"| {r['view']} | {r['psnr']:.2f} | {r['ssim']:.4f} |" for r in rows],
        f"| **mean** | **{result['psnr']:.2f}** | **{result['ssim']:.4f}** |",
        "",
        f"Fields: {c['fields']} of {c['grid']}^3 cells ({100 * c['occupied_fraction']:.0f} %). "
        f"Samples kept after empty-space skipping: {c['samples_kept']} of {c['samples_drawn']} "
        f"({100 * c['kept_fraction']:.1f} %); per field min / median / max "
        f"{c['samples_per_field_min']} / {c['samples_per_field_median']:.0f} / "
        f"{c['samples_per_field_max']}, {c['fields_without_samples']} fields without samples.",
        "",
        f"Rendering: {t['ms_per_view']:.0f} ms per view ({t['samples_per_second'] / 1e6:.2f} M "
        f"samples/s); the teacher: {t['teacher_ms_per_view']:.0f} ms per view.",
    ]
    write_atomic(folder / "eval.json", json.dumps(result, indent=1))
    write_atomic(folder / "eval.md", "\n".join(lines) + "\n")
    log.info(
        "PSNR %.2f dB, SSIM %.4f over %d held-out views", result["psnr"], result["ssim"], views
    )
    return result
