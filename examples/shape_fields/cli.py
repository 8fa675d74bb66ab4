"""shape-fields: fit a dataset of per-shape occupancy fields, then evaluate it.

    shape-fields fit --shapes 300 --out outputs/shapes          # the built-in procedural set
    torchrun --nproc-per-node 2 -m shape_fields fit --shapes 300 --out outputs/shapes
    shape-fields eval outputs/shapes                            # IoU per shape against the exact shape

Exit codes: 0 done, 2 bad input (one line), 1 a bug.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import torch
import tyro

from .fit import FitConfig, fit, make_field, occupancy_iou
from .shapes import ProceduralShapes

log = logging.getLogger("shape_fields")


@dataclass
class FitArgs:
    """Fit one field per shape (many at once; torchrun shards the shapes over processes)."""

    out: Path
    """the dataset folder (a restart with the same settings resumes it)."""
    shapes: int = 300
    """how many shapes of the built-in procedural set."""
    shape_seed: int = 0
    """the procedural set's seed."""
    config: Annotated[FitConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=FitConfig)
    progress: bool = True

    def __post_init__(self) -> None:
        if self.shapes < 1:
            raise ValueError(f"--shapes must be >= 1, got {self.shapes}")


@dataclass
class EvalArgs:
    """Volumetric IoU of every stored field against its exact shape."""

    folder: tyro.conf.Positional[Path]
    points: int = 100_000
    """uniform test points per shape."""

    def __post_init__(self) -> None:
        if self.points < 1:
            raise ValueError(f"--points must be >= 1, got {self.points}")


Command = (
    Annotated[FitArgs, tyro.conf.subcommand("fit")]
    | Annotated[EvalArgs, tyro.conf.subcommand("eval")]
)


def evaluate(args: EvalArgs) -> dict:
    """IoU of each stored field on uniform points in its box; writes ``eval.json``."""
    from .dataset import field_from_row, load_dataset

    rows, manifest = load_dataset(args.folder)
    cfg = FitConfig(**manifest["config"])
    shapes = ProceduralShapes(manifest["shapes_in_set"], seed=manifest["shape_set"]["seed"])
    result = {}
    g = torch.Generator().manual_seed(0)
    for row, record in zip(rows, manifest["shapes"]):
        module = field_from_row(row, manifest["architecture"], lambda: make_field(cfg))
        pts = torch.rand(args.points, 3, generator=g) * 2 - 1
        with torch.no_grad():
            pred = module(pts).squeeze(-1) > 0
        result[record["id"]] = occupancy_iou(pred, shapes[record["index"]].occupancy(pts))
    mean = sum(result.values()) / max(len(result), 1)
    (Path(args.folder) / "eval.json").write_text(
        json.dumps({"iou": result, "mean_iou": mean}, indent=1)
    )
    log.info("%d shapes, mean IoU %.3f", len(result), mean)
    return {"iou": result, "mean_iou": mean}


def main(argv: list[str] | None = None):
    """Entry point of ``shape-fields`` and ``python -m shape_fields``."""
    args = tyro.cli(Command, args=argv, prog="shape-fields", description=__doc__.splitlines()[0])
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    try:
        if isinstance(args, FitArgs):
            shapes = ProceduralShapes(args.shapes, seed=args.shape_seed)
            return fit(shapes, args.out, args.config, progress=args.progress)
        return evaluate(args)
    except (ValueError, OSError) as err:
        log.error("%s", " ".join(str(err).split()))
        raise SystemExit(2) from err


def entry() -> None:
    main()
