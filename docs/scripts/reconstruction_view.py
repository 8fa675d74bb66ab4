"""Write docs/images/default_reconstruction.png: camera image | rendered RGB | depth | object ids.

Run: python docs/scripts/reconstruction_view.py RUN_FOLDER [--frame N]

RUN_FOLDER is a `vmap-slam run` (or one method folder of `vmap-slam compare`) on a synthetic
scene; the map is rendered from its checkpoint at the pose of frame N of the sequence.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "examples"))

from vmap_slam.outputs import palette  # noqa: E402
from vmap_slam.resume import data_from, load_run  # noqa: E402
from vmap_slam.sources import open_reader  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--frame", type=int, default=60)
    parser.add_argument("--out", type=Path, default=ROOT / "docs/images/default_reconstruction.png")
    args = parser.parse_args()
    mapper, saved = load_run(args.run, torch.device("cpu"))
    reader, _ = open_reader(data_from(saved))
    frame = reader[args.frame]
    view = mapper.render_view(frame.pose, frame.camera)
    depth = view["depth"]
    grey = (255 * (1 - np.clip(depth / max(float(depth.max()), 1e-6), 0, 1))).astype(np.uint8)
    colours = palette(max(mapper.objects, default=0))
    ids = colours[np.clip(view["instance"], 0, len(colours) - 1)]
    gap = np.full((frame.rgb.shape[0], 4, 3), 255, np.uint8)
    panel = np.concatenate(
        [frame.rgb, gap, view["rgb"], gap, np.stack([grey] * 3, -1), gap, ids], axis=1
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(panel).save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
