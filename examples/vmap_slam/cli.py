"""vmap-slam: run vMAP on a sequence, then mesh or render the map from its checkpoint.

    vmap-slam run --data.preset tiny --out outputs/vmap_tiny     # built-in synthetic scene
    vmap-slam run --data replica --data.path ~/data/room_0 --out outputs/room_0
    vmap-slam run --resume outputs/room_0                         # continue an interrupted run
    vmap-slam mesh outputs/room_0 --transforms edit.json          # meshes, optionally recomposed
    vmap-slam render outputs/room_0 --frames 0 50 --transforms edit.json

Every field of :class:`~vmap_slam.config.VMapConfig` is an option of ``run`` (``--lr``,
``--iters-per-frame``, ``--box aabb`` …); ``vmap-slam run --help`` lists them with their defaults.

This module holds only the parsing and the dispatch; the commands' arguments are
:mod:`vmap_slam.args` (checked when they are parsed), the run itself is :mod:`vmap_slam.runner`, ``mesh`` / ``render`` / ``eval`` are
:mod:`vmap_slam.commands`, ``compare`` is :mod:`vmap_slam.comparison`. Exit codes: 0 done, 2 bad
input (one line naming the flag, file or folder at fault), 1 only for a bug.
"""

from __future__ import annotations

import logging
import sys
from typing import Annotated

import tyro

from .args import CompareArgs, EvalArgs, MeshArgs, RenderArgs, RunArgs, ViewArgs

log = logging.getLogger("vmap_slam")

Command = (
    Annotated[RunArgs, tyro.conf.subcommand("run")]
    | Annotated[ViewArgs, tyro.conf.subcommand("view")]
    | Annotated[MeshArgs, tyro.conf.subcommand("mesh")]
    | Annotated[RenderArgs, tyro.conf.subcommand("render")]
    | Annotated[EvalArgs, tyro.conf.subcommand("eval")]
    | Annotated[CompareArgs, tyro.conf.subcommand("compare")]
)


#: what counts as bad input (exit 2, one line): bad values, missing or unreadable files and
#: folders, a missing optional dependency; anything else is a bug (exit 1, with the traceback)
BAD_INPUT = (ValueError, OSError, ImportError)


def _setup_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper()), format="%(asctime)s %(levelname)s %(message)s"
    )
    logging.getLogger("vmap_slam").setLevel(getattr(logging, level.upper()))
    logging.captureWarnings(True)  # the readers' and the bank's warnings become log lines


def dispatch(args: RunArgs | ViewArgs | MeshArgs | RenderArgs | EvalArgs | CompareArgs):
    """Run the command that ``args`` describe; returns its result."""
    if isinstance(args, RunArgs):
        from .runner import run

        return run(args)
    if isinstance(args, CompareArgs):
        from .comparison import compare

        return compare(args)
    if isinstance(args, ViewArgs):
        from .viewer import view_run

        return view_run(args.run, args.viewer, overwrite=args.overwrite)
    from . import commands

    if isinstance(args, MeshArgs):
        return commands.mesh(args)
    if isinstance(args, RenderArgs):
        return commands.render(args)
    return commands.evaluate_command(args)


def expand_aliases(argv: list[str]) -> list[str]:
    """``--viewer`` alone is short for ``--viewer.live`` (the group's flags are
    ``--viewer.<name>``)."""
    return ["--viewer.live" if a == "--viewer" else a for a in argv]


def main(argv: list[str] | None = None):
    """Entry point of ``vmap-slam`` and ``python -m vmap_slam``; returns the command's result.

    Raises:
        SystemExit: code 2 for bad input (:data:`BAD_INPUT`), after one line on the log; code
            130 after Ctrl-C (SIGINT), after one line saying what was kept and how to go on.
    """
    argv = expand_aliases(list(sys.argv[1:] if argv is None else argv))
    args = tyro.cli(Command, args=argv, prog="vmap-slam", description=__doc__.splitlines()[0])
    _setup_logging(args.log_level)
    try:
        return dispatch(args)
    except BAD_INPUT as err:
        log.error("%s", " ".join(str(err).split()) or type(err).__name__)
        raise SystemExit(2) from err
    except KeyboardInterrupt as err:  # Ctrl-C: one line (what was kept, how to go on), exit 130
        log.error("%s", str(err) or "interrupted")
        raise SystemExit(130) from None


def entry() -> None:
    """The console script: runs :func:`main` and exits 0 (errors exit 2 with a message)."""
    main()


__all__ = [
    "BAD_INPUT",
    "dispatch",
    "entry",
    "expand_aliases",
    "main",
]
