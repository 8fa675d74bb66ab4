"""Benchmark: camera tracking (``vmap-slam run --tracking odometry``) on the synthetic scenes.

Two tables, on scenes and seeds chosen for this benchmark (not the ones the mapping defaults were
tuned on), clean and noisy (the project's noisy settings: depth noise 0.0015 (1 + z²) m, mask
noise 0.2, an unknown band at mask borders, shuffled ids):

1. **the tracker alone** over every frame of each sequence: ATE (RMSE and max, no alignment —
   the first frame starts at the true pose — and after a rigid alignment), one-frame RPE, frames
   lost, the median milliseconds per frame, for each odometry objective and motion model; and
   the ATE of the pose graph's trajectory (``Tracker.optimise``), its loop closures and seconds;
2. **mapping with tracked poses against ground-truth poses**: ``vmap-slam run`` on the first
   ``--map-frames`` frames twice, once with each; object accuracy, completion and completion ratio
   < 1 cm of both and their ratio (the target: completion and CR<1 within 10 %), and the tracking
   time per frame next to mapping's.

Run: ``python benchmarks/tracking.py`` (``--quick``: one scene, 40 frames). Prints the tables and
writes ``benchmarks/results/tracking.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "examples"))
sys.path.insert(0, str(HERE))

from _results import write  # noqa: E402
from vmap_slam.data import Realism, ReplicaReader, generate  # noqa: E402
from vmap_slam.sources import exact_poses, true_pose  # noqa: E402
from vmap_slam.tracking import FAR_DEPTH, SMOOTH_RADIUS, Tracker  # noqa: E402
from vmap_slam.trajectory import ate, rpe  # noqa: E402

NOISY = Realism(depth_noise=0.0015, mask_noise=0.2, unknown_band=True, shuffle_ids=True)
NOISY_FLAGS = [
    "--data.realism.depth-noise", "0.0015", "--data.realism.mask-noise", "0.2",
    "--data.realism.unknown-band", "--data.realism.shuffle-ids", "--association", "predicted",
]  # fmt: skip


def track_sequence(
    preset: str, seed: int, noisy: bool, frames: int | None, method: str, motion: str,
    model: int = 20, noise_weights: str = "far", smooth: int = SMOOTH_RADIUS,
) -> dict:  # fmt: skip
    root = generate(preset, seed, realism=NOISY if noisy else None)
    reader = ReplicaReader(root)
    n = len(reader) if frames is None else min(frames, len(reader))
    exact = exact_poses(root)
    truth = np.stack([true_pose(reader[k], exact) for k in range(n)])
    tracker = Tracker(reader.camera, 0.0, 8.0, method=method, motion=motion, model=model,
                      noise_weights=noise_weights == "on",
                      weights_beyond=FAR_DEPTH if noise_weights == "far" else None,
                      smooth=smooth)  # fmt: skip
    poses, seconds = [], []
    for k in range(n):
        frame = reader[k]
        t0 = time.perf_counter()
        poses.append(tracker.track(frame, k, first_pose=truth[0] if k == 0 else None))
        seconds.append(time.perf_counter() - t0)
    est = np.stack(poses)
    raw, aligned, rel = ate(est, truth, align=False), ate(est, truth), rpe(est, truth)
    optimised, graph = tracker.optimise(reader)
    after = ate(optimised, truth, align=False)
    return {
        "scene": preset,
        "seed": seed,
        "noisy": noisy,
        "method": method,
        "motion": motion,
        "model": model,
        "noise_weights": noise_weights,
        "smooth": smooth,
        "refined": tracker.refined,
        "weighted": tracker.weighted,
        "frames": n,
        "ate_rmse_cm": 100 * raw["rmse"],
        "ate_max_cm": 100 * raw["max"],
        "ate_aligned_rmse_cm": 100 * aligned["rmse"],
        "rpe_trans_cm": 100 * rel["trans_rmse"],
        "rpe_rot_deg": rel["rot_rmse_deg"],
        "lost": tracker.lost,
        "ms_per_frame": 1000 * float(np.median(seconds[1:])),
        "pose_graph_ate_rmse_cm": 100 * after["rmse"],
        "pose_graph_ate_max_cm": 100 * after["max"],
        "pose_graph_loop_closures": graph["loop_closures"],
        "pose_graph_seconds": graph["seconds"],
    }


def weights_label(row: dict) -> str:
    """How a row's frame-to-model ICP weighted its points (rows of older runs: a bool)."""
    kind = row["noise_weights"]
    if kind is True or kind == "on":
        return ", weighted"
    if kind == "far":
        return f", {row.get('weighted', 0)} weighted"
    return ""


def smooth_label(row: dict) -> str:
    """The depth smoothing of a row's frame-to-model ICP (rows of older runs: none)."""
    radius = row.get("smooth", 0)
    return f", smoothed {radius} px" if radius and row["model"] else ""


def map_run(
    preset: str, seed: int, noisy: bool, frames: int, tracking: str, out: Path, run_seed: int = 0
) -> dict:
    """One ``vmap-slam run`` on the first ``frames`` frames; ``run_seed`` is its ``--seed``."""
    argv = [sys.executable, "-m", "vmap_slam", "run", "--data.preset", preset, "--data.seed",
            str(seed), "--data.frames", str(frames), "--views", "0", "--no-progress",
            "--seed", str(run_seed),
            "--log-level", "warning", "--tracking", tracking, "--out", str(out), "--overwrite"]  # fmt: skip
    subprocess.run(argv + (NOISY_FLAGS if noisy else []), check=True)
    summary = json.loads((out / "summary.json").read_text())
    row = {k: summary.get(f"object_{k}") for k in ("accuracy", "completion")}
    row["cr1"] = summary.get("object_completion_ratio_1cm")
    row["objects"] = summary["objects"]
    row["run_seed"] = run_seed
    row["ms_per_frame"] = summary["ms_per_frame"]
    if "tracking" in summary:
        row["tracking_ms_per_frame"] = summary["tracking"]["ms_per_frame"]
        row["ate_rmse_cm"] = 100 * summary["tracking"].get("ate_rmse", float("nan"))
    return row


def summarise_seeds(mapped: list[dict]) -> list[dict]:
    """Per scene, seed and condition: the means over the mapping runs' seeds, and their spread.

    ``completion_ratio`` / ``cr1_ratio`` are tracked over ground-truth poses of the *means*;
    ``gt_*_spread`` is the largest over the smallest of the ground-truth runs alone (1: every seed
    gave the same), the change that the mapping's own seed makes with the poses held fixed.
    """
    groups: dict[tuple, list[dict]] = {}
    for m in mapped:
        groups.setdefault((m["scene"], m["seed"], m["noisy"]), []).append(m)
    out = []
    for (scene, seed, noisy), runs in groups.items():
        row: dict = {"scene": scene, "seed": seed, "noisy": noisy, "runs": len(runs)}
        for key in ("completion", "cr1"):
            gt = np.array([r["gt_poses"][key] for r in runs], dtype=float)
            tr = np.array([r["tracked"][key] for r in runs], dtype=float)
            row[f"gt_{key}"], row[f"tracked_{key}"] = float(gt.mean()), float(tr.mean())
            row[f"{key}_ratio"] = float(tr.mean() / gt.mean())
            row[f"gt_{key}_spread"] = float(gt.max() / gt.min())
        out.append(row)
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--scenes", nargs="*", default=["default", "many"],
        help="the tracker-alone table's scenes (none: only the mapping table)",
    )  # fmt: skip
    parser.add_argument("--seeds", nargs="+", type=int, default=[21, 22, 25])
    parser.add_argument("--frames", type=int, default=None, help="frames tracked (default: all)")
    parser.add_argument("--methods", nargs="+", default=["hybrid", "point-to-plane"])
    parser.add_argument("--motions", nargs="+", default=["constant-velocity", "none"])
    parser.add_argument(
        "--models", nargs="+", type=int, default=[20, 0],
        help="keyframes in the frame-to-model local model (0: frame-to-keyframe alone)",
    )  # fmt: skip
    parser.add_argument(
        "--noise-weights", nargs="+", choices=["far", "off", "on"], default=["far"],
        help="frame-to-model ICP: points weighted by the depth noise in frames whose median depth "
        f"is beyond {FAR_DEPTH} m (far, the default), in no frame (off) or in every frame (on)",
    )  # fmt: skip
    parser.add_argument(
        "--smooth", nargs="+", type=int, default=[SMOOTH_RADIUS],
        help="frame-to-model ICP: the radius (pixels) of the edge-preserving depth smoothing of "
        f"its points (default {SMOOTH_RADIUS}; 0: the raw depth)",
    )  # fmt: skip
    parser.add_argument(
        "--conditions", nargs="+", choices=["clean", "noisy"], default=["clean", "noisy"]
    )
    parser.add_argument("--map-scenes", nargs="*", default=["default"])
    parser.add_argument("--map-seeds", nargs="+", type=int, default=[21, 25])
    parser.add_argument("--map-frames", type=int, default=20)
    parser.add_argument(
        "--map-run-seeds", nargs="+", type=int, default=[0],
        help="mapping: the runs' --seed (model initialisation and sampling); with several, each "
        "pose source is mapped once per seed and the ratios are of the means over them, next to "
        "the spread of the ground-truth runs alone",
    )  # fmt: skip
    parser.add_argument("--quick", action="store_true", help="one scene, 40 frames, no mapping")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "tracking.json")
    args = parser.parse_args(argv)
    if args.quick:
        args.scenes, args.seeds, args.frames, args.map_scenes = ["default"], [21], 40, []
    rows = [
        track_sequence(scene, seed, noisy, args.frames, method, motion, model, weights, smooth)
        for scene in args.scenes
        for seed in args.seeds
        for noisy in [c == "noisy" for c in args.conditions]
        for method in args.methods
        for motion in args.motions
        for model in args.models
        for weights in args.noise_weights
        for smooth in args.smooth
        if model > 0 or (weights == args.noise_weights[0] and smooth == args.smooth[0])
    ]
    print(
        "| scene | seed | | method | motion | model | frames | ATE RMSE cm | ATE max cm | aligned "
        "| RPE cm / deg | lost | ms/frame | pose graph: ATE RMSE / max cm | loops | s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['scene']} | {r['seed']} | {'noisy' if r['noisy'] else 'clean'} | "
            f"{r['method']} | {r['motion']} | {r['model']} ({r['refined']}"
            f"{weights_label(r)}{smooth_label(r)}) | {r['frames']} | "
            f"{r['ate_rmse_cm']:.2f} | {r['ate_max_cm']:.2f} | {r['ate_aligned_rmse_cm']:.2f} | "
            f"{r['rpe_trans_cm']:.2f} / {r['rpe_rot_deg']:.2f} | {r['lost']} | {r['ms_per_frame']:.0f} | "
            f"{r['pose_graph_ate_rmse_cm']:.2f} / {r['pose_graph_ate_max_cm']:.2f} | "
            f"{r['pose_graph_loop_closures']} | {r['pose_graph_seconds']:.1f} |"
        )
    mapped = []
    with tempfile.TemporaryDirectory() as tmp:
        for scene in args.map_scenes:
            for seed in args.map_seeds:
                for noisy in [c == "noisy" for c in args.conditions]:
                    for run_seed in args.map_run_seeds:
                        gt, tr = (
                            map_run(
                                scene, seed, noisy, args.map_frames, how, Path(tmp) / how, run_seed
                            )
                            for how in ("none", "odometry")
                        )
                        mapped.append({"scene": scene, "seed": seed, "noisy": noisy,
                                       "frames": args.map_frames, "run_seed": run_seed,
                                       "gt_poses": gt, "tracked": tr})  # fmt: skip
    if mapped:
        print("\n| scene | seed | | frames | run seed | GT poses acc / comp / CR<1 | tracked | "
              "comp ratio | CR<1 ratio | tracking / mapping ms per frame |")  # fmt: skip
        print("|---|---|---|---|---|---|---|---|---|---|")
        for m in mapped:
            g, t = m["gt_poses"], m["tracked"]
            print(
                f"| {m['scene']} | {m['seed']} | {'noisy' if m['noisy'] else 'clean'} | "
                f"{m['frames']} | {m['run_seed']} | {100 * g['accuracy']:.2f} / "
                f"{100 * g['completion']:.2f} / {100 * g['cr1']:.1f} | "
                f"{100 * t['accuracy']:.2f} / {100 * t['completion']:.2f} / "
                f"{100 * t['cr1']:.1f} | {t['completion'] / g['completion']:.3f} | "
                f"{t['cr1'] / g['cr1']:.3f} | {t['tracking_ms_per_frame']:.0f} / "
                f"{t['ms_per_frame'] - t['tracking_ms_per_frame']:.0f} |"
            )
    summaries = summarise_seeds(mapped)
    if len(args.map_run_seeds) > 1 and summaries:
        print("\n| scene | seed | | run seeds | GT poses comp / CR<1 (mean) | tracked (mean) | "
              "comp ratio | CR<1 ratio | GT runs alone: comp / CR<1 max:min |")  # fmt: skip
        print("|---|---|---|---|---|---|---|---|---|")
        for m in summaries:
            print(
                f"| {m['scene']} | {m['seed']} | {'noisy' if m['noisy'] else 'clean'} | "
                f"{m['runs']} | {100 * m['gt_completion']:.2f} / {100 * m['gt_cr1']:.1f} | "
                f"{100 * m['tracked_completion']:.2f} / {100 * m['tracked_cr1']:.1f} | "
                f"{m['completion_ratio']:.3f} | {m['cr1_ratio']:.3f} | "
                f"{m['gt_completion_spread']:.3f} / {m['gt_cr1_spread']:.3f} |"
            )
    return write(
        args.out, "tracking.py", argv, tracker=rows, mapping=mapped, mapping_means=summaries
    )


if __name__ == "__main__":
    main()
