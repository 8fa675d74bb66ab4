"""Write ``docs/results_pictures.md`` from a ``vmap-slam compare`` folder: its tables and pictures.

    vmap-slam compare --data.preset default --out outputs/compare_default
    python benchmarks/results_report.py outputs/compare_default

Pictures (matplotlib, headless): per-object meshes of vMAP, TSDF-Fusion and iMAP* side by side;
vMAP's object meshes coloured by their distance to the ground truth; a held-out view strip
(ground truth | vMAP | iMAP*) rendered from the runs' checkpoints with batchfield's compositing.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples"))

from vmap_slam.bounds import Box3D  # noqa: E402
from vmap_slam.comparison import PAPER_REPLICA  # noqa: E402
from vmap_slam.data import ReplicaReader  # noqa: E402
from vmap_slam.evaluate import (  # noqa: E402
    _crop,
    add_common_means,
    format_table,
    format_view_table,
    load_ground_truth,
    read_any_ply,
    sample_surface,
)
from vmap_slam.resume import load_run  # noqa: E402

LABELS = {"vmap": "vMAP", "imap": "iMAP*", "tsdf": "TSDF-Fusion"}


def _draw(ax, mesh, box: Box3D, colours=None, title=""):
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    ax.set_title(title, fontsize=8)
    lo, hi = box.aabb()
    centre, r = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(centre[0] - r, centre[0] + r)
    ax.set_ylim(centre[1] - r, centre[1] + r)
    ax.set_zlim(centre[2] - r, centre[2] + r)
    ax.view_init(elev=25, azim=-60)
    ax.set_axis_off()
    if mesh is None or mesh.is_empty:
        ax.text2D(0.3, 0.5, "no surface", transform=ax.transAxes, fontsize=8)
        return
    faces = mesh.faces
    if len(faces) > 40_000:  # keep the figure light
        faces = faces[np.random.default_rng(0).choice(len(faces), 40_000, replace=False)]
    tri = mesh.vertices[faces]
    if colours is None:
        colours = (
            mesh.colours if mesh.colours is not None else np.full((len(mesh.vertices), 3), 0.7)
        )
    face_colour = np.clip(np.asarray(colours)[faces].mean(1), 0, 1)
    # simple headlight shading so shapes read without a renderer
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    shade = 0.45 + 0.55 * np.abs(n @ np.array([0.4, -0.6, 0.7]) / np.linalg.norm([0.4, -0.6, 0.7]))
    ax.add_collection3d(
        Poly3DCollection(tri, facecolors=face_colour * shade[:, None], linewidths=0)
    )


def mesh_figure(folder: Path, gt, ids: list[int], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = [m for m in ("vmap", "tsdf", "imap") if (folder / m).is_dir()]
    fig = plt.figure(figsize=(2.2 * (len(methods) + 1), 2.2 * len(ids)))
    for row, i in enumerate(ids):
        box = gt.boxes[i]
        big = Box3D(box.rotation, box.centre, box.half / 0.9)
        for col, method in enumerate(["gt", *methods]):
            ax = fig.add_subplot(
                len(ids), len(methods) + 1, row * (len(methods) + 1) + col + 1, projection="3d"
            )
            if method == "gt":
                _draw(
                    ax,
                    gt.objects[i],
                    big,
                    np.full((len(gt.objects[i].vertices), 3), 0.75),
                    f"ground truth ({gt.classes.get(i, i)})",
                )
                continue
            own = folder / method / "meshes" / f"object_{i}.ply"
            if own.exists():
                mesh = read_any_ply(own)
            else:  # a scene mesh (iMAP*): the object's crop
                scene_path = next(
                    iter(sorted((folder / method / "meshes").glob("scene.ply"))), None
                )
                mesh = _crop(read_any_ply(scene_path), big) if scene_path else None
            _draw(ax, mesh, big, title=LABELS[method])
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def error_figure(folder: Path, gt, ids: list[int], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.spatial import cKDTree

    fig = plt.figure(figsize=(2.4 * len(ids), 2.6))
    cmap = plt.get_cmap("turbo")
    for col, i in enumerate(ids):
        ax = fig.add_subplot(1, len(ids), col + 1, projection="3d")
        p = folder / "vmap" / "meshes" / f"object_{i}.ply"
        mesh = read_any_ply(p) if p.exists() else None
        box = gt.boxes[i]
        if mesh is None or mesh.is_empty:
            _draw(ax, None, box)
            continue
        dist = cKDTree(sample_surface(gt.objects[i], 50_000)).query(mesh.vertices)[0]
        _draw(
            ax,
            mesh,
            Box3D(box.rotation, box.centre, box.half / 0.9),
            cmap(np.clip(dist / 0.05, 0, 1))[:, :3],
            f"{gt.classes.get(i, i)}: error 0 to 5 cm",
        )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def view_strip(folder: Path, root: Path, path: Path) -> None:
    from PIL import Image

    frame = ReplicaReader(root / "novel")[0]
    panels = [frame.rgb]
    for method in ("vmap", "imap"):
        if (folder / method / "checkpoint.pt").exists():
            mapper, _ = load_run(folder / method, torch.device("cpu"))
            panels.append(mapper.render_view(frame.pose, frame.camera)["rgb"])
    gap = np.full((frame.rgb.shape[0], 4, 3), 255, np.uint8)
    strip = np.concatenate([x for p in panels for x in (p, gap)][:-1], axis=1)
    Image.fromarray(strip).save(path)


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("compare", type=Path, help="a `vmap-slam compare` output folder")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results_pictures.md")
    parser.add_argument("--objects", type=int, default=4, help="objects shown in the figures")
    args = parser.parse_args(argv)
    result = json.loads((args.compare / "compare.json").read_text())
    root = Path(result["data"])
    gt = load_ground_truth(root)
    images = args.out.parent / "images" / "results"
    images.mkdir(parents=True, exist_ok=True)
    methods = result["methods"]
    # the smallest objects first: where the paper says vMAP beats iMAP* most
    sizes = {i: float(np.prod(2 * b.half)) for i, b in gt.boxes.items()}
    observed = [
        i
        for i in sorted(sizes, key=sizes.get)
        if all(str(i) in m["objects"] for m in methods.values())
    ]
    # one object per class (its smallest), so the figure shows the variety of shapes
    ids, seen_classes = [], set()
    for i in observed:
        if gt.classes.get(i) not in seen_classes:
            ids.append(i)
            seen_classes.add(gt.classes.get(i))
    ids = (ids + [i for i in observed if i not in ids])[: args.objects]
    mesh_figure(args.compare, gt, ids, images / "meshes.png")
    error_figure(args.compare, gt, ids, images / "errors.png")
    if (root / "novel").is_dir():
        view_strip(args.compare, root, images / "novel_view.png")
    common = add_common_means(methods)
    rows = {LABELS.get(k, k): v for k, v in methods.items()}
    table = (
        format_table({**rows, **PAPER_REPLICA})
        + f"\n\nOver the {len(common)} objects every method reconstructed:\n\n"
        + format_table(rows, mean="object_mean_common")
    )
    views = {LABELS.get(k, k): v for k, v in result.get("novel_views", {}).items() if v}
    # what the numbers say, computed, not written by hand
    lines = []
    if "vmap" in methods and methods["vmap"]["object_mean_common"]:
        v = methods["vmap"]["object_mean_common"]
        for other in ("tsdf", "imap"):
            if other in methods and methods[other]["object_mean_common"]:
                o = methods[other]["object_mean_common"]
                better = (
                    v["completion"] < o["completion"]
                    and v["completion_ratio_5cm"] > o["completion_ratio_5cm"]
                )
                lines.append(
                    f"- Object level over the common objects, vMAP vs {LABELS[other]}: completion {100 * v['completion']:.2f} vs "
                    f"{100 * o['completion']:.2f} cm, completion ratio < 5 cm {100 * v['completion_ratio_5cm']:.1f}% vs "
                    f"{100 * o['completion_ratio_5cm']:.1f}% — vMAP {'better on both' if better else 'not better on both'}."
                )
        small = observed[:2]
        if "imap" in methods and small:
            for i in small:
                a = methods["vmap"]["objects"][str(i)]
                b = methods["imap"]["objects"][str(i)]
                if a and b:
                    lines.append(
                        f"- Small object {i} ({gt.classes.get(i, '')}): completion ratio < 5 cm vMAP "
                        f"{100 * a['completion_ratio_5cm']:.1f}%, iMAP* {100 * b['completion_ratio_5cm']:.1f}%."
                    )
    seconds = ", ".join(f"{LABELS.get(k, k)} {v:.0f} s" for k, v in result["seconds"].items())
    text = f"""# Meshes and held-out views

Generated by `python benchmarks/results_report.py {args.compare}` from the output of
`vmap-slam compare` ({result["frames"]} frames of `{root.name}`; torch {torch.__version__},
{platform.machine()} CPU, {torch.get_num_threads()} threads; wall time per method including its
evaluation: {seconds}). Metrics and conventions: `docs/evaluation.md`. The last row of the first
table is the paper's published result on **Replica** — different data, listed for scale only.

{table}

{("Held-out views (a second trajectory through the same scene; TSDF-Fusion has no renderer here):" + chr(10) + chr(10) + format_view_table(views)) if views else ""}

What the numbers say:

{chr(10).join(lines) if lines else "- (no vMAP row)"}

Per-object meshes (ground truth, then each method; the smallest object of each class). vMAP's
meshes are marching cubes at the run's `mesh_voxel` (2 cm) — coarse on 10 cm objects — and keep
some floaters in box corners that no training ray crosses (vMAP supervises an object only
through its 2-D box); TSDF-Fusion's are exact where seen and open where not:

![meshes](images/results/meshes.png)

vMAP's object meshes coloured by their distance to the ground truth (blue 0, red ≥ 5 cm):

![errors](images/results/errors.png)

{"A held-out view: ground truth | vMAP | iMAP*." + chr(10) + chr(10) + "![novel view](images/results/novel_view.png)" if (root / "novel").is_dir() else ""}
"""
    args.out.write_text(text)
    print(f"wrote {args.out} and {images}/")
    return args.out


if __name__ == "__main__":
    main()
