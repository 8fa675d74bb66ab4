"""Run vMAP on the built-in synthetic scene (default) or a sequence in vMAP's Replica format.

    python -m vmap_slam --preset tiny --out outputs/vmap_tiny
    python -m vmap_slam --data /path/to/replica/room_0 --out outputs/room_0

Writes per-object meshes (PLY), a checkpoint of both banks and ``summary.json`` (timings; for the
synthetic scene also object-level accuracy / completion against the exact ground truth).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

import batchfield as bf

from .config import VMapConfig
from .data import (
    ExternalMasks,
    ExternalPoses,
    ImapReplicaReader,
    PrefetchLoader,
    ReplicaReader,
    ScanNetReader,
    TumReader,
    generate,
)
from .data.synthetic import load_scene
from .mapper import Mapper

READERS = {
    "replica": ReplicaReader,
    "replica-imap": ImapReplicaReader,
    "scannet": ScanNetReader,
    "tum": TumReader,
}


def open_reader(root: Path, fmt: str, poses: str | None, masks: str | None):
    """The dataset reader for ``fmt``, optionally with external poses and masks."""
    reader = READERS[fmt](root)
    if poses:
        reader = ExternalPoses(reader, poses)
    if masks:
        reader = ExternalMasks(reader, masks)
    return reader


def object_metrics(meshes, root: Path) -> dict:
    """Object-level accuracy / completion [m] and completion ratio (< 1 cm, < 5 cm) against the
    synthetic scene's exact geometry (distances from mesh vertices to the exact surfaces, and from
    exact-mesh vertices to the reconstruction)."""
    scene = load_scene(root)
    out = {}
    for obj in scene.objects:
        mesh = meshes.get(obj.instance)
        if mesh is None or mesh.is_empty:
            continue
        rec = torch.from_numpy(mesh.vertices.astype(np.float64))
        acc = obj.sdf(rec).abs()
        gt = bf.mesh.Mesh.read_ply(root / "meshes" / f"object_{obj.instance}.ply").vertices.astype(
            np.float64
        )
        comp = torch.cat(
            [torch.cdist(chunk, rec).amin(1) for chunk in torch.from_numpy(gt).split(4096)]
        )
        out[obj.instance] = {
            "class": obj.class_name,
            "accuracy": float(acc.mean()),
            "completion": float(comp.mean()),
            "completion_ratio_1cm": float((comp < 0.01).double().mean()),
            "completion_ratio_5cm": float((comp < 0.05).double().mean()),
        }
    return out


def render_views(mapper: Mapper, reader, n: int, views: int, out: Path) -> None:
    """PNG panels (rendered RGB | depth | object ids) of the final map at evenly spaced poses."""
    from PIL import Image

    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(7)
    palette = rng.integers(
        40, 255, size=(max(mapper._next_id, max(mapper.objects, default=0)) + 2, 3)
    ).astype(np.uint8)
    palette[0] = 50
    for i in np.linspace(0, n - 1, views).round().astype(int) if views > 0 else []:
        frame = reader[int(i)]
        view = mapper.render_view(frame.pose, frame.camera)
        depth = view["depth"]
        grey = (255 * (1 - np.clip(depth / max(float(depth.max()), 1e-6), 0, 1))).astype(np.uint8)
        ids = palette[np.clip(view["instance"], 0, len(palette) - 1)]
        panel = np.concatenate([view["rgb"], np.stack([grey] * 3, -1), ids], axis=1)
        Image.fromarray(panel).save(out / f"view_{int(i):05d}.png")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        prog="python -m vmap_slam", description=__doc__.splitlines()[0]
    )
    parser.add_argument(
        "--preset", default="tiny", help="synthetic preset (tiny, default, many, clutter)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--data", type=Path, default=None, help="a sequence in vMAP's Replica format instead"
    )
    parser.add_argument("--frames", type=int, default=None, help="use only the first N frames")
    parser.add_argument(
        "--format", choices=sorted(READERS), default="replica", help="layout of --data"
    )
    parser.add_argument(
        "--poses", type=Path, default=None, help="external poses (TUM format, e.g. ORB-SLAM3)"
    )
    parser.add_argument(
        "--masks", type=Path, default=None, help="external instance masks (PNG + JSON per frame)"
    )
    parser.add_argument(
        "--iters", type=int, default=None, help="training steps per frame (default 20)"
    )
    parser.add_argument("--out", type=Path, default=Path("outputs/vmap"))
    parser.add_argument(
        "--mode", choices=["vmap", "imap"], default="vmap", help="imap: one model for the scene"
    )
    parser.add_argument(
        "--association", choices=["gt", "predicted"], default="gt", help="predicted: per-frame ids"
    )
    parser.add_argument(
        "--checkpoint-every", type=int, default=50, help="frames between checkpoints"
    )
    parser.add_argument("--resume", type=Path, default=None, help="continue the run in this folder")
    parser.add_argument(
        "--views", type=int, default=3, help="render the final map at this many poses"
    )
    args = parser.parse_args(argv)

    if args.resume is not None:  # continue an interrupted run from its last checkpoint
        saved = bf.load_state(args.resume / "checkpoint.pt")
        run = saved["run"]
        root, n, synthetic, args.out = (
            Path(run["data"]),
            run["frames"],
            run["synthetic"],
            args.resume,
        )
        cfg = VMapConfig(**saved["mapper"]["config"])
        mapper = Mapper(cfg)
        mapper.load_state_dict(saved["mapper"])
        fmt, poses, masks = run["format"], run["poses"], run["masks"]
        reader = open_reader(root, fmt, poses, masks)
    else:
        synthetic = args.data is None
        root = args.data if args.data is not None else generate(args.preset, args.seed)
        fmt = args.format if args.data is not None else "replica"
        poses = str(args.poses) if args.poses else None
        masks = str(args.masks) if args.masks else None
        reader = open_reader(root, fmt, poses, masks)
        cfg = VMapConfig(seed=args.seed, mode=args.mode, association=args.association)
        if args.iters is not None:
            cfg.iters_per_frame = args.iters
        n = len(reader) if args.frames is None else min(args.frames, len(reader))
        mapper = Mapper(cfg)
    run = {
        "data": str(root),
        "frames": n,
        "synthetic": synthetic,
        "format": fmt,
        "poses": poses,
        "masks": masks,
    }
    print(f"vMAP on {root} ({n} frames, {reader.camera.width}x{reader.camera.height})")
    t0 = time.perf_counter()
    args.out.mkdir(parents=True, exist_ok=True)
    for frame in PrefetchLoader(reader, range(mapper.frames_seen, n)):
        mapper.add_frame(frame)
        if mapper.frames_seen % args.checkpoint_every == 0 or mapper.frames_seen == n:
            bf.save_state({"mapper": mapper.state_dict(), "run": run}, args.out / "checkpoint.pt")
        if frame.index % max(1, n // 10) == 0:
            print(
                f"frame {frame.index:4d}: {len(mapper.objects)} objects, {mapper.steps} steps, {time.perf_counter() - t0:.1f} s"
            )
    seconds = time.perf_counter() - t0

    meshes = mapper.meshes()
    scene = mapper.scene_mesh()
    if not scene.is_empty:
        scene.write_ply(
            args.out / "meshes" / ("scene.ply" if cfg.mode == "imap" else "background.ply")
        )
    for instance, mesh in meshes.items():
        if not mesh.is_empty:
            mesh.write_ply(args.out / "meshes" / f"object_{instance}.ply")
    bf.save_bank(
        mapper.objects_bank,
        args.out / "objects.pt",
        extra={
            "instances": {str(o.instance): o.slot for o in mapper.objects.values()},
            "boxes": {
                str(o.instance): [o.lo.tolist(), o.hi.tolist()] for o in mapper.objects.values()
            },
        },
    )
    bf.save_bank(mapper.background_bank, args.out / "background.pt")
    combined = [m for m in meshes.values() if not m.is_empty] + (
        [scene] if not scene.is_empty else []
    )
    if combined:
        offsets = np.cumsum([0] + [len(m.vertices) for m in combined])[:-1]
        bf.mesh.Mesh(
            np.concatenate([m.vertices for m in combined]),
            np.concatenate([m.faces + o for m, o in zip(combined, offsets)]),
            np.concatenate(
                [
                    m.colours
                    if m.colours is not None
                    else np.full((len(m.vertices), 3), 0.5, np.float32)
                    for m in combined
                ]
            ),
        ).write_ply(args.out / "meshes" / "combined.ply")
    render_views(mapper, reader, n, args.views, args.out / "renders")
    (args.out / "boxes.json").write_text(
        json.dumps(
            {
                str(o.instance): {
                    "class_id": o.class_id,
                    "min": o.lo.tolist(),
                    "max": o.hi.tolist(),
                }
                for o in mapper.objects.values()
            },
            indent=1,
        )
    )
    (args.out / "config.json").write_text(
        json.dumps(
            {"batchfield": bf.__version__, "data": str(root), **dataclasses.asdict(cfg)}, indent=1
        )
    )
    if mapper.frame_log:
        keys = list(mapper.frame_log[0])
        rows = [",".join(keys)] + [",".join(f"{r[k]:.6g}" for k in keys) for r in mapper.frame_log]
        (args.out / "timings.csv").write_text("\n".join(rows) + "\n")
    summary = {
        "data": str(root),
        "mode": cfg.mode,
        "frames": n,
        "objects": len(mapper.objects),
        "steps": mapper.steps,
        "seconds": seconds,
        "ms_per_frame": 1000 * seconds / max(n, 1),
        "ms_per_step": 1000 * mapper.timings["train"] / max(mapper.steps, 1),
        "params_per_object": mapper.objects_bank.parameters_per_model(),
    }
    if synthetic:
        per_object = object_metrics(meshes, root)
        summary["per_object"] = per_object
        if per_object:
            for key in ("accuracy", "completion", "completion_ratio_1cm", "completion_ratio_5cm"):
                summary[f"object_{key}"] = float(np.mean([m[key] for m in per_object.values()]))
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(
        f"{summary['objects']} objects, {summary['ms_per_frame']:.0f} ms per frame, {summary['ms_per_step']:.1f} ms per step"
        + (
            f"; object accuracy {100 * summary['object_accuracy']:.2f} cm, completion {100 * summary['object_completion']:.2f} cm, "
            f"completion ratio <5 cm {100 * summary['object_completion_ratio_5cm']:.1f}%"
            if "object_accuracy" in summary
            else ""
        )
    )
    print(f"wrote {args.out}/meshes/, objects.pt, background.pt, summary.json")
    return summary


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
