"""Render several fields with batchfield's primitives: rays, ray–box intersection, samplers,
occupancy rendering and compositing — the walkthrough of docs/tutorial_rendering.md.

Three analytic occupancy fields (a sphere, a box, a torus), each in its own oriented box, are
rendered from one camera: each field only inside its box, then composited nearest-first (hard)
and by opacity (soft). The figures show the rendered depth / colour / ids, and the samples and
termination weights along one ray.

Run:  python examples/render_fields.py --out outputs/render_fields
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch

import batchfield as bf


def sdf_sphere(p: torch.Tensor, r: float = 0.35) -> torch.Tensor:
    return p.norm(dim=-1) - r


def sdf_box(p: torch.Tensor, half: float = 0.3) -> torch.Tensor:
    q = p.abs() - half
    return q.clamp_min(0).norm(dim=-1) + q.amax(-1).clamp_max(0)


def sdf_torus(p: torch.Tensor, big: float = 0.3, small: float = 0.1) -> torch.Tensor:
    ring = torch.sqrt(p[..., 0] ** 2 + p[..., 1] ** 2) - big
    return torch.sqrt(ring**2 + p[..., 2] ** 2) - small


FIELDS = [  # (sdf in the box frame, colour, box centre, yaw)
    (sdf_sphere, (0.9, 0.3, 0.2), (-0.8, 0.0, 3.0), 0.0),
    (sdf_box, (0.2, 0.7, 0.3), (0.0, 0.1, 3.6), math.pi / 5),
    (sdf_torus, (0.2, 0.4, 0.9), (0.8, -0.1, 2.8), 0.0),
]


def box_poses() -> torch.Tensor:
    poses = torch.eye(4).repeat(len(FIELDS), 1, 1)
    for k, (_, _, centre, yaw) in enumerate(FIELDS):
        c, s = math.cos(yaw), math.sin(yaw)
        poses[k, :3, :3] = torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # about the camera y
        poses[k, :3, 3] = torch.tensor(centre)
    return poses


def logits(points: torch.Tensor, poses: torch.Tensor, sharpness: float = 40.0) -> torch.Tensor:
    """``points [K, R, S, 3]`` → occupancy logits ``[K, R, S]`` (sigmoid(10·logit) ≈ inside)."""
    out = []
    for k, (sdf, _, _, _) in enumerate(FIELDS):
        local = (points[k] - poses[k, :3, 3]) @ poses[k, :3, :3]
        out.append(-sharpness * sdf(local) / 10.0)
    return torch.stack(out)


def render(width: int = 160, height: int = 120, samples: int = 64) -> dict:
    camera = bf.rays.PinholeCamera(
        fx=0.875 * width,
        fy=0.875 * width,
        cx=width / 2 - 0.5,
        cy=height / 2 - 0.5,
        width=width,
        height=height,
    )
    dirs = bf.rays.camera_rays(camera).reshape(-1, 3)  # z-depth directions, camera at the origin
    origins = torch.zeros_like(dirs)
    poses = box_poses()
    half = torch.full((len(FIELDS), 3), 0.45)
    near, far, hit = bf.rays.ray_obb_intersect(origins, dirs, poses, half)  # [K, R]
    t = bf.sampling.stratified_samples(near, far, samples, jitter=False)  # [K, R, S]
    points = origins.unsqueeze(-2) + t.unsqueeze(-1) * dirs.unsqueeze(-2)  # [K, R, S, 3]
    weights = bf.render.termination_weights_from_logits(logits(points, poses), 10.0)
    colour = torch.tensor([c for _, c, _, _ in FIELDS]).view(-1, 1, 1, 3).expand(*t.shape, 3)
    per_field = bf.render.render_rays(weights * hit.unsqueeze(-1), t, colour)
    hard = bf.render.composite_fields(
        per_field.depth, per_field.opacity, per_field.colour, hit=hit, mode="hard"
    )
    soft = bf.render.composite_fields(
        per_field.depth, per_field.opacity, per_field.colour, hit=hit, mode="soft"
    )
    return {
        "camera": camera,
        "t": t,
        "weights": weights,
        "hit": hit,
        "per_field": per_field,
        "hard": hard,
        "soft": soft,
    }


def figures(result: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cam = result["camera"]
    H, W = cam.height, cam.width
    hard, soft = result["hard"], result["soft"]
    out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 4, figsize=(12, 2.8))
    panels = [
        (hard.colour.reshape(H, W, 3).clamp(0, 1), "hard compositing: colour"),
        (hard.depth.reshape(H, W), "depth (m)"),
        (hard.front.reshape(H, W), "front field (-1: none)"),
        (soft.colour.reshape(H, W, 3).clamp(0, 1), "soft compositing: colour"),
    ]
    for ax, (img, title) in zip(axes, panels):
        im = ax.imshow(img.numpy(), cmap=None if img.dim() == 3 else "viridis")
        ax.set_title(title, fontsize=9)
        ax.set_axis_off()
        if img.dim() == 2:
            fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    images = out / "composited.png"
    fig.savefig(images, dpi=110)
    plt.close(fig)

    # one ray through the sphere: samples inside its box and termination weights
    ray = (H // 2) * W + int(W * 0.22)
    fig, ax = plt.subplots(figsize=(5.5, 2.8))
    for k, name in enumerate(["sphere", "box", "torus"]):
        if result["hit"][k, ray]:
            ax.stem(
                result["t"][k, ray].numpy(),
                result["weights"][k, ray].numpy(),
                linefmt=f"C{k}-",
                markerfmt=f"C{k}o",
                basefmt=" ",
                label=name,
            )
    ax.set_xlabel("depth along the ray (m)")
    ax.set_ylabel("termination weight")
    ax.legend(fontsize=8)
    fig.tight_layout()
    weights = out / "ray_weights.png"
    fig.savefig(weights, dpi=110)
    plt.close(fig)
    return [images, weights]


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("outputs/render_fields"))
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--height", type=int, default=120)
    args = parser.parse_args(argv)
    result = render(args.width, args.height)
    paths = figures(result, args.out)
    hard = result["hard"]
    summary = {
        "pixels": hard.depth.numel(),
        "covered": float((hard.front >= 0).float().mean()),
        "pixels_per_field": [int((hard.front == k).sum()) for k in range(len(FIELDS))],
        "figures": [str(p) for p in paths],
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(
        f"rendered {summary['pixels']} rays through {len(FIELDS)} fields; {100 * summary['covered']:.1f}% of pixels hit a field"
    )
    print(f"wrote {', '.join(summary['figures'])}")
    return summary


if __name__ == "__main__":
    main()
