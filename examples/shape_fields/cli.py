"""shape-fields: fit a dataset of per-shape occupancy fields, then evaluate it.

    shape-fields fit --shapes 300 --out outputs/shapes          # the built-in procedural set
    torchrun --nproc-per-node 2 -m shape_fields fit --shapes 300 --out outputs/shapes
    shape-fields fit ~/data/meshes --out outputs/my_shapes       # a folder of PLY / OBJ / OFF / GLB
    shape-fields mesh outputs/shapes                            # marching cubes of every stored field
    shape-fields eval outputs/shapes                            # IoU and Chamfer distance per shape

Exit codes: 0 done, 2 bad input (one line), 1 a bug.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
import tyro

import batchfield as bf

from .fit import FitConfig, fit, make_field, occupancy_iou
from .shapes import ProceduralShapes

log = logging.getLogger("shape_fields")


@dataclass
class ShapeFitArgs:
    """Fit one field per shape (many at once; torchrun shards the shapes over processes)."""

    meshes: tyro.conf.Positional[Path | None] = None
    """a folder of meshes (PLY / OBJ / OFF / GLB); without it, the built-in procedural set."""
    out: Path = Path("outputs/shapes")
    """the dataset folder (a restart with the same settings resumes it)."""
    shapes: int = 300
    """how many shapes of the built-in procedural set."""
    shape_seed: int = 0
    """the procedural set's seed."""
    config: Annotated[FitConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=FitConfig)
    progress: bool = True
    """show a progress bar of finished shapes and their rate (on stderr)."""

    def __post_init__(self) -> None:
        if self.shapes < 1:
            raise ValueError(f"--shapes must be >= 1, got {self.shapes}")


@dataclass
class ShapeEvalArgs:
    """Volumetric IoU and Chamfer distance of every stored field against its shape."""

    folder: tyro.conf.Positional[Path]
    points: int = 100_000
    """uniform test points per shape (IoU)."""
    resolution: int = 96
    """marching-cubes grid for the surfaces of the Chamfer distance."""
    surface_points: int = 10_000
    """points sampled on each surface (Chamfer)."""

    def __post_init__(self) -> None:
        for name in ("points", "resolution", "surface_points"):
            if getattr(self, name) < (8 if name == "resolution" else 1):
                raise ValueError(f"--{name.replace('_', '-')} is too small: {getattr(self, name)}")


@dataclass
class ShapeMeshArgs:
    """Marching cubes of every stored field (PLY, in the source's own coordinates)."""

    folder: tyro.conf.Positional[Path]
    resolution: int = 128
    out: Path | None = None
    """default: FOLDER/meshes."""

    def __post_init__(self) -> None:
        if self.resolution < 8:
            raise ValueError(f"--resolution must be >= 8, got {self.resolution}")


Command = (
    Annotated[ShapeFitArgs, tyro.conf.subcommand("fit")]
    | Annotated[ShapeMeshArgs, tyro.conf.subcommand("mesh")]
    | Annotated[ShapeEvalArgs, tyro.conf.subcommand("eval")]
)


def _stored_fields(folder: Path):
    """``(manifest, config, shape set, a bank holding every stored field)``."""
    from .dataset import field_from_row, load_dataset
    from .fit import open_shape_set

    rows, manifest = load_dataset(folder)
    if not manifest["shapes"]:
        raise ValueError(f"{folder}/manifest.json lists no shapes")
    try:
        cfg = FitConfig(**manifest["config"])
    except (TypeError, ValueError) as err:
        raise ValueError(f"{folder}/manifest.json: unreadable fit settings ({err})") from None
    factory = lambda: make_field(cfg)  # noqa: E731
    modules = [field_from_row(row, manifest["architecture"], factory) for row in rows]
    bank = bf.ModelBank(factory, capacity=len(modules), seed=0)
    bank.add(len(modules), init=modules)
    return manifest, cfg, open_shape_set(manifest["shape_set"]), bank


def _surfaces(bank: bf.ModelBank, resolution: int, half: float) -> list:
    """Marching cubes (occupancy ½) of every field in the bank, in its box ``[-half, half]³``."""
    K = len(bank)

    @torch.no_grad()
    def fn(points: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(bank(points)).squeeze(-1)

    return bf.mesh.mesh_fields(
        fn, torch.eye(4).repeat(K, 1, 1), torch.full((K, 3), half), resolution=resolution,
        colour=False,
    )  # fmt: skip


def mesh(args: ShapeMeshArgs) -> list[Path]:
    """Write ``<id>.ply`` for every stored field; returns the paths."""
    manifest, cfg, _, bank = _stored_fields(args.folder)
    out = args.out or Path(args.folder) / "meshes"
    out.mkdir(parents=True, exist_ok=True)
    written = []
    half = field_view_half(cfg)
    for record, surface in zip(manifest["shapes"], _surfaces(bank, args.resolution, half)):
        norm = record["normalisation"]
        v = surface.vertices * norm["scale"] + np.asarray(norm["centre"])
        bf.mesh.Mesh(v.astype(np.float32), surface.faces).write_ply(out / f"{record['id']}.ply")
        written.append(out / f"{record['id']}.ply")
    log.info("wrote %d meshes to %s", len(written), out)
    return written


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer distance: the mean of both directions' mean nearest-neighbour distances."""
    from scipy.spatial import cKDTree

    if len(a) == 0 or len(b) == 0:
        return float("inf")
    return 0.5 * float(cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def field_view_half(cfg: FitConfig) -> float:
    """Half the side of the fields' box (1 for the batchfield recipe, 0.5 for hyperdiffusion)."""
    from .recipes import HYPERDIFFUSION

    return 1.0 if cfg.field == "batchfield" else HYPERDIFFUSION["box"]


def evaluate(args: ShapeEvalArgs) -> dict:
    """IoU (uniform points in the field's box, exact occupancy) and Chamfer distance (in the
    field's box, between the field's surface and the shape's: the mesh itself, or for procedural
    shapes marching cubes of the exact occupancy at the same resolution) per shape; writes
    ``eval.json``, ``eval.md``."""
    from .meshes import surface_samples
    from .recipes import field_view

    manifest, cfg, shapes, bank = _stored_fields(args.folder)
    half = field_view_half(cfg)
    predicted = _surfaces(bank, args.resolution, half)
    g = torch.Generator().manual_seed(0)
    rows = {}
    for k, record in enumerate(manifest["shapes"]):
        view = field_view(shapes[record["index"]], cfg.field)
        if view.digest != record.get("hash", view.digest):
            raise ValueError(
                f"{args.folder}/manifest.json: shape {record['index']} was fitted on another "
                f"shape than {view.source} is now"
            )
        pts = (torch.rand(args.points, 3, generator=g) * 2 - 1) * half
        with torch.no_grad():
            inside = bank(pts[None], ids=[k])[0].squeeze(-1) > 0
        if view.vertices is not None:  # (hyperdiffusion: its surface in field coordinates)
            gt = bf.mesh.Mesh(view.vertices, view.faces)
        elif getattr(view.shape, "vertices", None) is None:  # procedural: the exact surface
            (gt,) = bf.mesh.mesh_fields(
                lambda p, s=view: s.occupancy(p[0]).float()[None],
                torch.eye(4)[None],
                torch.full((1, 3), half),
                resolution=args.resolution,
                colour=False,
            )
        else:
            gt = bf.mesh.Mesh(view.shape.vertices.numpy(), view.shape.faces.numpy())
        ours = surface_samples(predicted[k].vertices, predicted[k].faces, args.surface_points, g)
        theirs = surface_samples(gt.vertices, gt.faces, args.surface_points, g)
        rows[record["id"]] = {
            "iou": occupancy_iou(inside, view.occupancy(pts)),
            "chamfer": chamfer(ours.numpy(), theirs.numpy()),
        }
    mean = {m: float(np.mean([r[m] for r in rows.values()])) for m in ("iou", "chamfer")}
    lines = ["| shape | IoU | Chamfer (field's box) |", "|---|---|---|"]
    lines += [f"| {n} | {r['iou']:.3f} | {r['chamfer']:.4f} |" for n, r in rows.items()]
    lines.append(f"| **mean of {len(rows)}** | **{mean['iou']:.3f}** | **{mean['chamfer']:.4f}** |")
    folder = Path(args.folder)
    bf.io.write_atomic(folder / "eval.json", json.dumps({"shapes": rows, "mean": mean}, indent=1))
    bf.io.write_atomic(folder / "eval.md", "\n".join(lines) + "\n")
    log.info("%d shapes: mean IoU %.3f, mean Chamfer %.4f", len(rows), mean["iou"], mean["chamfer"])
    return {"shapes": rows, "mean": mean}


def main(argv: list[str] | None = None):
    """Entry point of ``shape-fields`` and ``python -m shape_fields``.

    Raises:
        SystemExit: code 2 for bad input, after one line on the log; code 130 after Ctrl-C.
    """
    args = tyro.cli(Command, args=argv, prog="shape-fields", description=__doc__.splitlines()[0])
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    try:
        if isinstance(args, ShapeFitArgs):
            if args.meshes is not None:
                from .meshes import MeshShapes

                shapes = MeshShapes(args.meshes)
            else:
                shapes = ProceduralShapes(args.shapes, seed=args.shape_seed)
            return fit(shapes, args.out, args.config, progress=args.progress)
        if isinstance(args, ShapeMeshArgs):
            return mesh(args)
        return evaluate(args)
    except (ValueError, OSError) as err:
        log.error("%s", " ".join(str(err).split()))
        raise SystemExit(2) from err
    except KeyboardInterrupt:  # Ctrl-C: one line, exit 130 (finished shapes are kept)
        log.error(
            "interrupted: the shapes finished so far are kept; the same command continues"
            + (f" into {args.out}" if isinstance(args, ShapeFitArgs) else "")
        )
        raise SystemExit(130) from None


def entry() -> None:
    main()
