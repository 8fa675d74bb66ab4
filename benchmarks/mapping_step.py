"""Benchmark: the vMAP example's full mapping step against the number of objects.

Maps the synthetic ``many`` preset (50 objects appear as the camera moves) and records, for every
frame, the number of live objects and the time of one vectorised step split into ray sampling,
forward (encoding, both banks' MLPs, rendering, losses), backward and optimiser — per-frame
association and bounds are reported separately as "data". Rows are grouped by object count.

Run: ``python benchmarks/mapping_step.py`` (``--frames``, ``--iters``; ``--preset tiny`` for a quick
run). Prints a table and writes ``benchmarks/results/mapping_step.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

from vmap_slam.config import VMapConfig
from vmap_slam.data import PrefetchLoader, ReplicaReader, generate
from vmap_slam.mapper import Mapper

PHASES = ("sampling_s", "forward_s", "backward_s", "optimiser_s")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="many")
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--iters", type=int, default=5, help="steps per frame")
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "mapping_step.json"
    )
    args = parser.parse_args(argv)
    reader = ReplicaReader(generate(args.preset, 0))
    frames = min(args.frames, len(reader))
    mapper = Mapper(VMapConfig(iters_per_frame=args.iters), device=args.device)
    for frame in PrefetchLoader(reader, range(frames)):
        mapper.add_frame(frame)
    groups: dict[int, list[dict]] = {}
    for row in mapper.frame_log[1:]:  # the first frame includes warm-up
        groups.setdefault(int(row["objects"]), []).append(row)
    table = []
    for objects, rows in sorted(groups.items()):
        entry = {"objects": objects, "frames": len(rows)}
        for p in PHASES:
            entry[p.removesuffix("_s") + "_ms"] = (
                1000 * statistics.median(r[p] for r in rows) / args.iters
            )
        entry["step_ms"] = sum(entry[p.removesuffix("_s") + "_ms"] for p in PHASES)
        entry["data_ms_per_frame"] = 1000 * statistics.median(
            r["association_s"] + r["bounds_s"] for r in rows
        )
        table.append(entry)
    print(
        f"{args.preset} preset, {frames} frames, {args.iters} steps per frame, torch {torch.__version__}, device {args.device}"
    )
    print(
        "\n| objects | frames | step [ms] | sampling | forward | backward | optimiser | data per frame [ms] |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for e in table:
        print(
            f"| {e['objects']} | {e['frames']} | {e['step_ms']:.1f} | {e['sampling_ms']:.1f} | {e['forward_ms']:.1f} "
            f"| {e['backward_ms']:.1f} | {e['optimiser_ms']:.1f} | {e['data_ms_per_frame']:.1f} |"
        )
    result = {
        "machine": {
            "processor": platform.processor(),
            "machine": platform.machine(),
            "threads": torch.get_num_threads(),
        },
        "command": "python benchmarks/mapping_step.py "
        + " ".join(sys.argv[1:] if argv is None else argv),
        "preset": args.preset,
        "iters": args.iters,
        "rows": table,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(f"\nwrote {args.out}")
    return result


if __name__ == "__main__":
    main()
