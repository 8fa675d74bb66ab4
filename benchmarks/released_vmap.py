"""Prepare a built-in synthetic scene for vMAP's released code, and score what it makes.

The released code (github.com/kxhit/vMAP, ``train.py``) needs CUDA, a display for its Open3D
window and its own environment, none of which this project's machines have; it reads the Replica
layout the synthetic generator writes. This script writes, for one scene, seed and frame count:

- ``OUT/data/`` — the first ``--frames`` frames of the scene (``rgb/``, ``depth/``,
  ``semantic_class/``, ``semantic_instance/`` and the matching lines of ``traj_w_c.txt``), which
  its Replica reader takes as a sequence of that length;
- ``OUT/config_vMAP.json`` — its configuration for that folder: the scene's camera
  (``camera.json``), depth in millimetres, and the values of its released Replica room-0 vMAP
  configuration for everything else (``../shared/REFERENCE.md``), so that it runs as released;
- ``OUT/commands.md`` — the commands: the released code's run there, this project's
  ``vmap-slam compare`` on the same frames here, and ``benchmarks/rescore.py`` with
  ``--external "released vMAP=OUT/logs/scene_mesh"`` to put its meshes (``frame_<n>_obj<id>.obj``)
  in the same table as vMAP, TSDF-Fusion and iMAP\\*, on the objects every method made, with the
  completion over the observed part.

Run: ``python benchmarks/released_vmap.py --preset default --seed 41 --frames 20 --out DIR``.
Clean scenes only: the noisy scenes mark unknown pixels 65535, which the released code reads as
an object id.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "examples"))

from batchfield.io import write_atomic  # noqa: E402
from vmap_slam.data import generate  # noqa: E402
from vmap_slam.data.replica import DEPTH_SCALE  # noqa: E402

#: the folders of a frame, as ``(folder, file prefix)``, that the released Replica reader opens
FRAME_FILES = (
    ("rgb", "rgb_"),
    ("depth", "depth_"),
    ("semantic_class", "semantic_class_"),
    ("semantic_instance", "semantic_instance_"),
)


def released_config(data: Path, camera: dict) -> dict:
    """The released code's configuration for the sequence in ``data``: its Replica room-0 vMAP
    values (``../shared/REFERENCE.md``) with this scene's path and camera."""
    return {
        "dataset": {"live": 0, "path": str(data), "format": "Replica", "keep_alive": 20},
        "optimizer": {"args": {"lr": 0.001, "weight_decay": 0.013, "pose_lr": 0.001}},
        "trainer": {
            "imap_mode": 0,
            "do_bg": 1,
            "n_models": 100,
            "train_device": "cuda:0",
            "data_device": "cuda:0",
            "training_strategy": "vmap",
            "epochs": 1000000,
            "scale": DEPTH_SCALE,
        },
        "render": {
            "depth_range": [0.0, 8.0],
            "n_bins": 9,
            "n_bins_cam2surface": 1,
            "n_bins_cam2surface_bg": 5,
            "iters_per_frame": 20,
            "n_per_optim": 120,
            "n_per_optim_bg": 1200,
        },
        "model": {
            "n_unidir_funcs": 5,
            "obj_scale": 2.0,
            "bg_scale": 5.0,
            "color_scaling": 5.0,
            "opacity_scaling": 10.0,
            "gt_scene": 1,
            "surface_eps": 0.1,
            "other_eps": 0.05,
            "keyframe_buffer_size": 20,
            "keyframe_step": 25,
            "keyframe_step_bg": 50,
            "window_size": 5,
            "window_size_bg": 10,
            "hidden_layers_block": 1,
            "hidden_feature_size": 32,
            "hidden_feature_size_bg": 128,
        },
        "camera": {
            "w": int(camera["width"]),
            "h": int(camera["height"]),
            "fx": float(camera["fx"]),
            "fy": float(camera["fy"]),
            "cx": float(camera["cx"]),
            "cy": float(camera["cy"]),
            "mw": 0,
            "mh": 0,
        },
        "vis": {
            "vis_device": "cuda:0",
            "n_vis_iter": 10000000,
            "n_bins_fine_vis": 10,
            "im_vis_reduce": 10,
            "grid_dim": 256,
            "live_vis": 1,
            "live_voxel_size": 0.005,
        },
    }


def prepare(root: Path, frames: int | None, out: Path) -> dict:
    """Copy the first ``frames`` frames of the synthetic scene ``root`` into ``out/data`` and
    write the released code's config for it; returns ``{"frames", "data", "config"}``."""
    poses = [line for line in (root / "traj_w_c.txt").read_text().splitlines() if line.strip()]
    n = len(poses) if frames is None else frames
    if not 0 < n <= len(poses):
        raise SystemExit(f"--frames {frames}: {root} has {len(poses)} frames")
    # the frames go to a staging folder that replaces data/ only once whole, so an interrupted
    # run leaves the earlier data/ (or none), never a mix of two
    data, stage = out / "data", out / "data.partial"
    if stage.exists():
        shutil.rmtree(stage)
    for folder, prefix in FRAME_FILES:
        (stage / folder).mkdir(parents=True)
        for k in range(n):
            source = root / folder / f"{prefix}{k}.png"
            if not source.is_file():
                raise SystemExit(f"{source}: missing (frame {k} of {root})")
            shutil.copyfile(source, stage / folder / source.name)
    (stage / "traj_w_c.txt").write_text("\n".join(poses[:n]) + "\n")
    if data.exists():
        old = out / "data.old"
        if old.exists():
            shutil.rmtree(old)
        data.rename(old)
        stage.rename(data)
        shutil.rmtree(old)
    else:
        stage.rename(data)
    camera = json.loads((root / "camera.json").read_text())
    config = out / "config_vMAP.json"
    write_atomic(config, json.dumps(released_config(data.resolve(), camera), indent=4) + "\n")
    return {"frames": n, "data": data, "config": config}


def commands(preset: str, seed: int, frames: int, full: bool, out: Path) -> str:
    """The three commands of a comparison, as a Markdown page."""
    q = shlex.quote
    data_frames = "" if full else f" --data.frames {frames}"
    rescore_frames = "" if full else f" --frames {frames}"
    compare = out / "compare"
    return f"""# vMAP's released code on `{preset}` seed {seed}, {frames} frames

1. On a machine with CUDA and a display (or `xvfb-run`), in a checkout of the released code
   with its environment (`conda env create -f environment.yml`), copy `{out.name}/` there and
   set `dataset.path` in `config_vMAP.json` to where `data/` now lies, then:

       python train.py --config {q(str(out / "config_vMAP.json"))} --logdir {q(str(out / "logs"))}

   Its meshes of the last frame are `logs/scene_mesh/frame_{frames - 1}_obj<id>.obj`; copy
   `logs/` back to `{out}`.

2. Here, this project's methods on the same frames:

       vmap-slam compare --data.preset {preset} --data.seed {seed}{data_frames} --no-novel --out {q(str(compare))}

3. Here, every method in one table (objects every method made; completion over the observed part):

       python benchmarks/rescore.py {q(str(compare))} --preset {preset} --seed {seed}{rescore_frames} --external {q("released vMAP=" + str(out / "logs" / "scene_mesh"))}
"""


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--seed", type=int, default=41)
    parser.add_argument(
        "--frames", type=int, default=None, help="the first N frames (default: all)"
    )
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    root = generate(args.preset, args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    made = prepare(root, args.frames, args.out)
    page = commands(args.preset, args.seed, made["frames"], args.frames is None, args.out)
    write_atomic(args.out / "commands.md", page)
    print(page)
    return made


if __name__ == "__main__":
    main()
