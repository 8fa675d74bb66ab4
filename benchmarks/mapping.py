"""Benchmark: per-frame mapping time of the vMAP example in vMAP and iMAP modes.

For each mode, maps a synthetic sequence with the paper's settings (20 training steps per frame)
and reports the total runtime, the median time per frame and per step, the mean time per frame of
each phase (association, bounds + keyframes, ray sampling, training), the number of objects and
the parameters (in total and per object). The paper, on an RTX 3090 (Replica room-0):
0.66 M parameters, 226 ms mapping time per frame (120 ms without the background model), iMAP 360 ms.

Run: ``python benchmarks/mapping.py --preset default`` (the whole 200-frame sequence; ``--frames N``
for the first N, ``--preset tiny`` for a quick run). ``--variants NAME:key=value,...`` adds vMAP
runs with other settings to the same process, so that a change's cost is measured against the
settings before it on the same machine in one run, e.g.
``--modes vmap --variants before:normalisation=box``. ``--viewer`` adds a vMAP run with the
example's Rerun viewer recording to a file (its cost per frame, same process). Prints a table and
writes
``benchmarks/results/mapping.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

from vmap_slam.config import VMapConfig
from vmap_slam.data import PrefetchLoader, Realism, ReplicaReader, generate
from vmap_slam.mapper import Mapper

PHASES = ("association_s", "bounds_s", "sampling_s", "training_s")


def parse_variant(text: str) -> tuple[str, dict]:
    """``"name:key=value,key=value"`` → ``(name, {key: value})`` (values parsed as JSON where
    they parse, e.g. numbers; otherwise kept as strings)."""
    name, _, body = text.partition(":")
    settings = {}
    for item in filter(None, body.split(",")):
        key, sep, value = item.partition("=")
        if not sep or not hasattr(VMapConfig, key.strip().replace("-", "_")):
            raise SystemExit(
                f"--variants {text!r}: {item!r} is not KEY=VALUE of a VMapConfig field"
            )
        try:
            settings[key.strip().replace("-", "_")] = json.loads(value)
        except ValueError:
            settings[key.strip().replace("-", "_")] = value
    return name, settings


def parse_realism(text: str) -> Realism:
    """``"key=value,..."`` → :class:`Realism` (values parsed as JSON where they parse)."""
    fields = {f.name for f in dataclasses.fields(Realism)}
    kw = {}
    for item in filter(None, text.split(",")):
        key, sep, value = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or key not in fields:
            raise SystemExit(f"--realism {text!r}: {item!r} is not KEY=VALUE of a Realism field")
        try:
            kw[key] = json.loads(value)
        except ValueError:
            kw[key] = value
    try:
        return Realism(**kw)
    except (TypeError, ValueError) as err:
        raise SystemExit(f"--realism {text!r}: {err}") from None


def run(
    mode: str,
    reader: ReplicaReader,
    frames: int,
    iters: int,
    settings: dict | None = None,
    viewer_file: Path | None = None,
) -> dict:
    mapper = Mapper(VMapConfig(mode=mode, iters_per_frame=iters, **(settings or {})))
    viewer = None
    if viewer_file is not None:  # the example's viewer, recording to a file (no display)
        from vmap_slam.outputs import palette
        from vmap_slam.viewer import MapViewer, ViewerArgs

        viewer = MapViewer(ViewerArgs(save=viewer_file), palette(1022))
    t0 = time.perf_counter()
    for frame in PrefetchLoader(reader, range(frames)):
        row = mapper.add_frame(frame)
        if viewer is not None:
            viewer.frame(frame, mapper, row)
    loop_s = time.perf_counter() - t0
    refine = mapper.refine(mapper.cfg.refine_steps) if mapper.cfg.refine_steps else None
    total = time.perf_counter() - t0
    extra = {"wall_ms_per_frame": 1000 * loop_s / frames}
    if viewer is not None:
        t1 = time.perf_counter()
        viewer.finish(mapper)
        extra.update(
            viewer_log_ms_per_frame=1000 * viewer.log_s / frames,
            viewer_snapshot_ms_per_frame=1000 * viewer.snapshot_s / frames,
            viewer_mesh_updates=viewer.meshes_logged,
            viewer_finish_s=time.perf_counter() - t1,
        )
    rows = mapper.frame_log
    bank_params = mapper.background_bank.parameters_per_model()
    objects = len(mapper.objects)
    per_object = mapper.objects_bank.parameters_per_model()
    steps = [(r["sampling_s"] + r["training_s"]) / max(iters, 1) for r in rows]
    return {
        "mode": mode,
        "settings": settings or {},
        "refine_s": refine["seconds"] if refine else 0.0,
        "frames": frames,
        "objects": objects,
        "total_s": total,
        "median_ms_per_frame": 1000 * statistics.median(r["total_s"] for r in rows),
        "median_ms_per_step": 1000 * statistics.median(steps),
        "ms_per_frame_by_phase": {
            p.removesuffix("_s"): 1000 * statistics.fmean(r[p] for r in rows) for p in PHASES
        },
        "params_total": bank_params + (objects * per_object if mode == "vmap" else 0),
        "params_per_object": per_object if mode == "vmap" else None,
        "bytes_per_object": mapper.objects_bank.bytes_per_model()["params"]
        if mode == "vmap"
        else None,
        **extra,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--frames", type=int, default=None, help="default: the whole sequence")
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument(
        "--modes",
        nargs="*",
        choices=["vmap", "imap"],
        default=["vmap", "imap"],
        help="default: vmap imap; none with --variants: only the variants",
    )
    parser.add_argument(
        "--variants",
        nargs="+",
        default=[],
        help="vMAP runs with other settings, timed in the same process as the modes: "
        "NAME:key=value,key=value (e.g. before:normalisation=box)",
    )
    parser.add_argument(
        "--viewer",
        action="store_true",
        help="also map in vMAP mode with the example's Rerun viewer recording to a file (meshes "
        "every 10 frames in its background thread): the viewer's cost per frame, in one run",
    )
    parser.add_argument(
        "--realism",
        default="",
        help="the scene's sensor and segmenter imperfections, key=value,... of "
        "vmap_slam.data.Realism (e.g. depth_noise=0.0015,unknown_band=true)",
    )
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "mapping.json"
    )
    args = parser.parse_args()
    reader = ReplicaReader(generate(args.preset, 0, realism=parse_realism(args.realism)))
    frames = len(reader) if args.frames is None else min(args.frames, len(reader))
    rows = [run(mode, reader, frames, args.iters) for mode in args.modes]
    for text in args.variants:
        name, settings = parse_variant(text)
        rows.append({**run("vmap", reader, frames, args.iters, settings), "mode": name})
    if args.viewer:
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            row = run("vmap", reader, frames, args.iters, viewer_file=Path(tmp) / "run.rrd")
            rows.append({**row, "mode": "vmap + viewer"})
    print(
        f"{args.preset} preset, {frames} frames, {args.iters} steps per frame, torch {torch.__version__}, {torch.get_num_threads()} threads"
    )
    print(
        "\n| mode | objects | total s | median ms / frame | wall ms / frame | ms / step"
        " | sampling ms / frame | refinement s | parameters | per object |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        per = (
            f"{r['params_per_object']} ({r['bytes_per_object'] / 1000:.1f} KB)"
            if r["params_per_object"]
            else "—"
        )
        print(
            f"| {r['mode']} | {r['objects']} | {r['total_s']:.0f} | {r['median_ms_per_frame']:.0f}"
            f" | {r['wall_ms_per_frame']:.0f}"
            f" | {r['median_ms_per_step']:.1f} | {r['ms_per_frame_by_phase']['sampling']:.1f}"
            f" | {r['refine_s']:.1f} | {r['params_total'] / 1e6:.3f} M | {per} |"
        )
    for r in rows:
        if "viewer_log_ms_per_frame" in r:
            print(
                f"\nviewer: {r['viewer_log_ms_per_frame']:.1f} ms logging and "
                f"{r['viewer_snapshot_ms_per_frame']:.1f} ms snapshots per frame on the loop, "
                f"{r['viewer_mesh_updates']} mesh updates, {r['viewer_finish_s']:.1f} s at the end"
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
                "realism": dataclasses.asdict(parse_realism(args.realism)),
                "rows": rows,
            },
            indent=2,
        )
    )
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
