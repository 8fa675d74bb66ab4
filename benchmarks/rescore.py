"""Score a finished ``vmap-slam compare`` folder again with the current metrics, from its stored
meshes (no method runs again).

    python benchmarks/rescore.py FOLDER --preset default --seed 31 --frames 20 [--out OUT.json]
        [--external "released vMAP=LOGDIR/scene_mesh" ...]

Each method's meshes (``FOLDER/vmap``, ``FOLDER/tsdf``, ``FOLDER/imap``, whichever exist) are
evaluated as ``vmap-slam compare`` evaluates them (:func:`vmap_slam.evaluate.evaluate`, with the
first ``--frames`` frames of the synthetic scene as the views for the observed-part metrics), and
the object means over the objects every method made are printed: accuracy, completion, CR<1,
completion over the observed part and over the part seen at most
:data:`~vmap_slam.evaluate.FRONTAL_INCIDENCE` degrees from head-on. Writes per-object metrics
too (``--out``, default ``FOLDER/rescore.json``). The synthetic scene must be the one the folder
was made from (same preset, seed and realism settings: clean only here).

``--external NAME=DIR`` adds another method's meshes as a row — any folder
:func:`vmap_slam.evaluate.load_reconstruction` reads: ``object_<id>.ply`` / ``.obj`` with the
ground truth's ids, or the released vMAP code's ``scene_mesh/frame_<n>_obj<id>.obj`` (its newest
frame per object). ``benchmarks/released_vmap.py`` prepares a synthetic scene for that code.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "examples"))
sys.path.insert(0, str(HERE))

from _results import write  # noqa: E402
from vmap_slam.args import DataArgs  # noqa: E402
from vmap_slam.comparison import stored_reconstruction  # noqa: E402
from vmap_slam.evaluate import (  # noqa: E402
    add_common_means,
    evaluate,
    frame_views,
    load_ground_truth,
    load_reconstruction,
)
from vmap_slam.sources import open_reader  # noqa: E402

COLUMNS = (
    ("accuracy", "Acc"),
    ("completion", "Comp"),
    ("completion_ratio_1cm", "CR<1"),
    ("completion_observed", "Comp, observed"),
    ("completion_observed_frontal", "Comp, seen ≤ 75° from head-on"),
)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", type=Path, help="a vmap-slam compare --out folder")
    parser.add_argument("--preset", default="default")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=None, help="frames mapped (default: all)")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument(
        "--external", action="append", default=[], metavar="NAME=DIR",
        help="another method's meshes, scored as a row NAME (repeatable)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    methods = [m for m in ("vmap", "tsdf", "imap") if (args.folder / m / "meshes").is_dir()]
    external = {}
    for item in args.external:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise SystemExit(f"--external {item!r}: expected NAME=DIR")
        if name in methods or name in external:
            raise SystemExit(f"--external {item!r}: a row named {name!r} is already there")
        if not Path(path).is_dir():
            raise SystemExit(f"--external {item!r}: {path} is not a folder")
        external[name] = Path(path)
    if not methods and not external:
        raise SystemExit(f"{args.folder}: no vmap/, tsdf/ or imap/ folder with meshes in it")
    reader, root = open_reader(DataArgs(preset=args.preset, seed=args.seed))
    gt = load_ground_truth(root)
    n = len(reader) if args.frames is None else min(args.frames, len(reader))
    views = frame_views(reader[k] for k in range(n))
    rows = {}
    for method in methods:
        objects, scene = stored_reconstruction(args.folder / method, method)
        rows[method] = evaluate(objects, scene, gt, views=views)
    for name, path in external.items():
        try:
            objects, scene = load_reconstruction(path)
        except (OSError, ValueError) as err:
            raise SystemExit(f"--external {name}={path}: {err}") from None
        rows[name] = evaluate(objects, scene, gt, views=views)
    common = add_common_means(rows)
    print(
        f"{args.folder}: {n} frames, means over the {len(common)} objects every method made (cm, %)"
    )
    print("| method | " + " | ".join(label for _, label in COLUMNS) + " |")
    print("|---|" + "---|" * len(COLUMNS))
    for method, r in rows.items():
        mean = r["object_mean_common"] or {}
        cells = ["-" if mean.get(key) is None else f"{100 * mean[key]:.2f}" for key, _ in COLUMNS]
        print(f"| {method} | " + " | ".join(cells) + " |")
    out = args.out or args.folder / "rescore.json"
    return write(
        out,
        "rescore.py",
        argv,
        frames=n,
        common_objects=common,
        methods={
            m: {"object_mean_common": r["object_mean_common"], "objects": r["objects"]}
            for m, r in rows.items()
        },
    )


if __name__ == "__main__":
    main()
