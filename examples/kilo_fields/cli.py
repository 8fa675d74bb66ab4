"""kilo-fields: distil a radiance field into a grid of thousands of tiny fields, render and evaluate it.

    kilo-fields distil --grid 8 --out outputs/kilo                  # the built-in analytic scene
    kilo-fields distil --teacher nerf.pt2 --grid 16 --out outputs/kilo16  # a torch.export teacher
    torchrun --nproc-per-node 2 -m kilo_fields distil --grid 16 --out outputs/kilo16
    kilo-fields render outputs/kilo --views 8                       # novel views: RGB + depth PNGs
    kilo-fields eval outputs/kilo                                   # PSNR / SSIM on held-out views

Exit codes: 0 done, 2 bad input (one line), 130 interrupted (the same command resumes), 1 a bug.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from .distil import DistilConfig, distil
from .views import evaluate, render

log = logging.getLogger("kilo_fields")


@dataclass
class DistilArgs:
    """Distil a teacher into one tiny field per occupied cell (torchrun shards the cells)."""

    out: Path = Path("outputs/kilo")
    """the run folder (the same command on it resumes; a finished folder is left as it is)."""
    config: Annotated[DistilConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=DistilConfig)
    progress: bool = True
    """show progress bars (on stderr)."""


@dataclass
class RenderArgs:
    """Novel views of a distilled folder: FOLDER/renders/view_<k>_rgb.png and _depth.png."""

    folder: tyro.conf.Positional[Path]
    views: int = 8
    """views, evenly spaced on an orbit around the scene."""
    size: int = 128
    """width and height in pixels."""
    elevation: float = 30.0
    """the orbit's elevation above the slab, in degrees."""
    progress: bool = True


@dataclass
class EvalArgs:
    """PSNR / SSIM against the teacher on held-out views, per-cell statistics, timings."""

    folder: tyro.conf.Positional[Path]
    views: int = 4
    """held-out views (a seed the training views never use)."""
    size: int = 128
    """width and height in pixels."""


Command = (
    Annotated[DistilArgs, tyro.conf.subcommand("distil")]
    | Annotated[RenderArgs, tyro.conf.subcommand("render")]
    | Annotated[EvalArgs, tyro.conf.subcommand("eval")]
)


def main(argv: list[str] | None = None):
    """Entry point of ``kilo-fields`` and ``python -m kilo_fields``.

    Raises:
        SystemExit: code 2 for bad input, after one line on the log; 130 after Ctrl-C.
    """
    args = tyro.cli(Command, args=argv, prog="kilo-fields", description=__doc__.splitlines()[0])
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    try:
        if isinstance(args, DistilArgs):
            return distil(args.config, args.out, progress=args.progress)
        if isinstance(args, RenderArgs):
            return render(args.folder, args.views, args.size, args.elevation, args.progress)
        return evaluate(args.folder, args.views, args.size)
    except (ValueError, OSError) as err:
        log.error("%s", " ".join(str(err).split()))
        raise SystemExit(2) from err
    except KeyboardInterrupt:
        where = f" on {args.out}" if isinstance(args, DistilArgs) else ""
        log.error("interrupted: the last checkpoint is kept; the same command resumes" + where)
        raise SystemExit(130) from None


def entry() -> None:
    main()
