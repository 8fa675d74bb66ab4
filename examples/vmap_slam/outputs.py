"""What a run shows: the colours of object ids, a rendered view as a PNG panel plus its raw depth
and ids, and the progress bar. Used by ``vmap-slam run``, ``render`` and ``compare`` and by the
viewer; it depends on numpy, Pillow, tqdm and :mod:`batchfield.io` only."""

from __future__ import annotations

import io
import sys
from pathlib import Path

import numpy as np

import batchfield as bf

__all__ = ["palette", "progress_bar", "save_view"]


def palette(n: int) -> np.ndarray:
    """The colours of object ids ``0..n+1`` in rendered id images (0: the background)."""
    colours = np.random.default_rng(7).integers(40, 255, size=(n + 2, 3)).astype(np.uint8)
    colours[0] = 50
    return colours


def save_view(view: dict[str, np.ndarray], path: Path, colours: np.ndarray) -> None:
    """A PNG panel ``RGB | depth (near = bright) | object ids`` and the raw depth/ids as ``.npz``."""
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    depth = view["depth"]
    grey = (255 * (1 - np.clip(depth / max(float(depth.max()), 1e-6), 0, 1))).astype(np.uint8)
    ids = colours[np.clip(view["instance"], 0, len(colours) - 1)]
    panel = np.concatenate([view["rgb"], np.stack([grey] * 3, -1), ids], axis=1)
    png, npz = io.BytesIO(), io.BytesIO()  # (written whole or not at all, a failure named)
    Image.fromarray(panel).save(png, format="PNG")
    np.savez_compressed(npz, depth=depth, instance=view["instance"])
    bf.io.write_atomic(path.with_suffix(".png"), png.getvalue())
    bf.io.write_atomic(path.with_suffix(".npz"), npz.getvalue())


def progress_bar(total: int, done: int, enabled: bool):
    """A tqdm bar on stderr (``None`` when disabled)."""
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=done, unit="frame", dynamic_ncols=True, file=sys.stderr)
