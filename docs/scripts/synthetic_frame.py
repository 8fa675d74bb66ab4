"""Write docs/images/synthetic_frame.png: RGB | depth | instances of frames of the synthetic scene.

Run: python docs/scripts/synthetic_frame.py [--preset default] [--frames 0 60 120]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "examples"))

from vmap_slam.data import ReplicaReader, generate  # noqa: E402


def colourise_instances(inst: np.ndarray) -> np.ndarray:
    rng = np.random.default_rng(7)
    palette = rng.integers(40, 255, size=(int(inst.max()) + 2, 3)).astype(np.uint8)
    palette[0] = 50  # background
    out = palette[np.clip(inst, 0, None)]
    out[inst < 0] = 255  # unknown
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, nargs="+", default=[0, 60, 120])
    parser.add_argument(
        "--out", type=Path, default=ROOT / "docs" / "images" / "synthetic_frame.png"
    )
    args = parser.parse_args()
    reader = ReplicaReader(generate(args.preset, args.seed))
    rows = []
    for i in args.frames:
        f = reader[i]
        valid = f.depth > 0
        d = np.zeros_like(f.depth)
        d[valid] = 1 - (f.depth[valid] - f.depth[valid].min()) / max(np.ptp(f.depth[valid]), 1e-6)
        depth = (np.stack([d] * 3, -1) * 255).astype(np.uint8)
        rows.append(np.concatenate([f.rgb, depth, colourise_instances(f.instance)], axis=1))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(rows, axis=0)).save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
