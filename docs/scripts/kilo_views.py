"""Regenerate docs/images/kilo_fields_views.png: held-out views of a distilled kilo-fields folder
beside the teacher's — colour, depth, and the error.

Run: ``python docs/scripts/kilo_views.py FOLDER`` (e.g. after ``kilo-fields distil --grid 16
--out FOLDER``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "examples"))

from kilo_fields.distil import load_fields, psnr  # noqa: E402
from kilo_fields.fields import Views, view_rays  # noqa: E402
from kilo_fields.teacher import load_teacher, render_teacher  # noqa: E402
from kilo_fields.views import EVAL_SEED, render_view  # noqa: E402


def main(folder: str, out: str = str(ROOT / "docs" / "images" / "kilo_fields_views.png")) -> None:
    bank, cg, cfg, _ = load_fields(Path(folder))
    teacher = load_teacher(cfg.teacher, cfg.scene_seed)
    size, views = 160, Views.random(2, 160, seed=EVAL_SEED)
    fig, axes = plt.subplots(2, 5, figsize=(15, 6.4))
    for k in range(2):
        rgb, depth = render_view(bank, cg, views, k, cfg.samples)
        ref, ref_depth = render_teacher(teacher, *view_rays(views, k), cfg.teacher_samples)
        ref, ref_depth = ref.reshape(size, size, 3), ref_depth.reshape(size, size)
        err = (rgb - ref).abs().mean(-1)
        value = psnr(float((rgb - ref).square().mean()))
        panels = [
            (ref, "teacher", None),
            (rgb, f"{cg.cells.numel()} fields ({value:.1f} dB)", None),
            (ref_depth, "teacher depth", "viridis"),
            (depth, "fields' depth", "viridis"),
            (err, "|error| (0 to 0.25)", "magma"),
        ]
        for ax, (image, title, cmap) in zip(axes[k], panels):
            kwargs = {"vmin": 0, "vmax": 0.25} if title.startswith("|error|") else {}
            if cmap == "viridis":
                kwargs = {"vmin": float(ref_depth.min()), "vmax": float(ref_depth.max())}
            ax.imshow(
                image.clamp(0, 1).numpy() if cmap is None else image.numpy(), cmap=cmap, **kwargs
            )
            ax.set_title(title, fontsize=10)
            ax.axis("off")
    fig.suptitle(f"kilo-fields, {cg.grid}^3 grid: two held-out views", fontsize=12)
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(*sys.argv[1:])
