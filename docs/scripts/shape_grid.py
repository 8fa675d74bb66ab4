"""Regenerate docs/images/shape_fields_grid.png: the reconstructed shapes of a fit folder in a grid.

Run: ``python docs/scripts/shape_grid.py FOLDER`` (e.g. after ``shape-fields fit --shapes 16
--max-steps 300 --slots 8 --out FOLDER``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "examples"))

from shape_fields.cli import _stored_fields, _surfaces, field_view_half  # noqa: E402


def main(folder: str, out: str = str(ROOT / "docs" / "images" / "shape_fields_grid.png")) -> None:
    manifest, cfg, _, bank = _stored_fields(Path(folder))
    meshes = _surfaces(bank, 64, field_view_half(cfg))
    n = len(meshes)
    cols = 4
    rows = (n + cols - 1) // cols
    fig = plt.figure(figsize=(2.4 * cols, 2.4 * rows))
    for k, (record, m) in enumerate(zip(manifest["shapes"], meshes)):
        ax = fig.add_subplot(rows, cols, k + 1, projection="3d")
        if len(m.faces):
            v = m.vertices
            ax.plot_trisurf(
                v[:, 0], v[:, 1], v[:, 2], triangles=m.faces, color="#8fb3d9", linewidth=0
            )
        ax.set_xlim(-1, 1), ax.set_ylim(-1, 1), ax.set_zlim(-1, 1)
        ax.set_axis_off()
        ax.set_title(f"{record['id']}\nIoU {record['metrics']['iou']:.2f}", fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(*sys.argv[1:])
