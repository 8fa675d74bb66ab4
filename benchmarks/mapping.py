"""Benchmark: per-frame mapping time of the vMAP example in vMAP and iMAP modes.

For each mode, maps the first ``--frames`` frames of a synthetic preset with the paper's settings
(20 training steps per frame) and reports the median time per frame and per step, the number of
objects and the parameters (in total and per object). The paper, on an RTX 3090 (Replica room-0):
0.66 M parameters, 226 ms mapping time per frame (120 ms without the background model), iMAP 360 ms.

Run: ``python benchmarks/mapping.py --preset default --frames 60`` (``--preset tiny`` for a quick
run). Prints a table and writes ``benchmarks/results/mapping.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

from vmap_slam.config import VMapConfig
from vmap_slam.data import ReplicaReader, generate
from vmap_slam.mapper import Mapper


def run(mode: str, reader: ReplicaReader, frames: int, iters: int) -> dict:
    mapper = Mapper(VMapConfig(mode=mode, iters_per_frame=iters))
    per_frame = []
    for i in range(frames):
        t0 = time.perf_counter()
        mapper.add_frame(reader[i])
        per_frame.append(time.perf_counter() - t0)
    bank_params = mapper.background_bank.parameters_per_model()
    objects = len(mapper.objects)
    per_object = mapper.objects_bank.parameters_per_model()
    return {
        "mode": mode,
        "frames": frames,
        "objects": objects,
        "median_ms_per_frame": 1000 * statistics.median(per_frame),
        "ms_per_step": 1000 * mapper.timings["train"] / max(mapper.steps, 1),
        "data_ms_per_frame": 1000 * mapper.timings["data"] / frames,
        "params_total": bank_params + (objects * per_object if mode == "vmap" else 0),
        "params_per_object": per_object if mode == "vmap" else None,
        "bytes_per_object": mapper.objects_bank.bytes_per_model()["params"]
        if mode == "vmap"
        else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "mapping.json"
    )
    args = parser.parse_args()
    reader = ReplicaReader(generate(args.preset, 0))
    frames = min(args.frames, len(reader))
    rows = [run(mode, reader, frames, args.iters) for mode in ("vmap", "imap")]
    print(
        f"{args.preset} preset, {frames} frames, {args.iters} steps per frame, torch {torch.__version__}, {torch.get_num_threads()} threads"
    )
    print("\n| mode | objects | median ms / frame | ms / step | parameters | per object |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        per = (
            f"{r['params_per_object']} ({r['bytes_per_object'] / 1000:.1f} KB)"
            if r["params_per_object"]
            else "—"
        )
        print(
            f"| {r['mode']} | {r['objects']} | {r['median_ms_per_frame']:.0f} | {r['ms_per_step']:.1f} | {r['params_total'] / 1e6:.3f} M | {per} |"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "machine": {
                    "processor": platform.processor(),
                    "machine": platform.machine(),
                    "threads": torch.get_num_threads(),
                },
                "command": "python benchmarks/mapping.py " + " ".join(sys.argv[1:]),
                "preset": args.preset,
                "rows": rows,
            },
            indent=2,
        )
    )
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
