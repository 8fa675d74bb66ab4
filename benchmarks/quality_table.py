"""Object-level quality of several ``vmap-slam compare`` runs on the same frames, in one table.

    python benchmarks/quality_table.py NAME=FOLDER [NAME=FOLDER ...] [--json OUT]
    python benchmarks/quality_table.py NAME=TABLE.json#ROW ...   (a row of an earlier --json)

Each FOLDER is a ``vmap-slam compare --out`` folder (its ``compare.json``); each method in it
becomes a row ``NAME:method`` (or ``NAME`` when the folder holds one method); ``FOLDER@METHOD``
takes only that method's row, named ``NAME``. All rows must come
from the same frames of the same scene. Prints, per row, how many objects it made (and how many of
those seen in the frames — 100 pixels in some frame), and the object means (Acc / Comp in cm, completion ratios < 1 / < 5 cm in %) over
its own objects and over the objects *every* row made — compare rows on the latter. ``--json``
writes the table's numbers (and the common ids) for the docs. ``NAME=TABLE.json#ROW`` takes row
``ROW`` of an earlier ``--json`` output instead of a folder (e.g. a baseline that did not change),
checked to be of the same frames.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

from vmap_slam.evaluate import OBJECT_METRICS, object_mean


def load_rows(specs: list[str]) -> tuple[dict[str, dict], dict]:
    rows, info = {}, {}
    for spec in specs:
        name, sep, folder = spec.partition("=")
        if not sep:
            raise SystemExit(f"{spec!r}: expected NAME=FOLDER or NAME=TABLE.json#ROW")
        if "#" in folder:
            path, row = Path(folder.partition("#")[0]), folder.partition("#")[2]
            try:
                saved = json.loads(path.read_text())
                rows[name] = {"objects": saved["rows"][row]["objects"]}
            except (OSError, ValueError) as err:
                raise SystemExit(f"{path}: cannot read a quality table ({err})") from None
            except KeyError:
                raise SystemExit(
                    f"{path}: no row {row!r} (rows: {', '.join(saved.get('rows', {}))})"
                ) from None
            frames = (saved["data"], saved["frames"])
            if info.setdefault("frames", frames) != frames:
                raise SystemExit(f"{path}: {frames} differs from the first run's {info['frames']}")
            info.setdefault("visible", saved.get("visible_objects"))
            continue
        folder, _, pick = folder.partition("@")
        path = Path(folder) / "compare.json"
        try:
            result = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise SystemExit(f"{path}: cannot read a compare result ({err})") from None
        methods = result["methods"]
        if pick:
            if pick not in methods:
                raise SystemExit(f"{path}: no method {pick!r} (methods: {', '.join(methods)})")
            methods = {pick: methods[pick]}
        for method, r in methods.items():
            rows[name if len(methods) == 1 else f"{name}:{method}"] = r
        frames = (result["data"], result["frames"])
        if info.setdefault("frames", frames) != frames:
            raise SystemExit(f"{path}: {frames} differs from the first folder's {info['frames']}")
        info.setdefault("visible", result.get("visible_objects"))
    return rows, info


def table(rows: dict[str, dict], visible: list | None) -> tuple[str, list[str]]:
    common = sorted(set.intersection(*(set(r["objects"]) for r in rows.values())), key=int)
    seen = {str(i) for i in visible} if visible is not None else None
    lines = [
        "| run | made | Acc | Comp | CR<1 | CR<5 | common Acc | common Comp "
        "| common CR<1 | common CR<5 |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def cells(m: dict | None) -> str:
        if m is None:
            return "— | — | — | —"
        return " | ".join(
            f"{100 * m[k]:.2f}" if k in ("accuracy", "completion") else f"{100 * m[k]:.1f}"
            for k in OBJECT_METRICS
        )

    for name, r in rows.items():
        made = str(len(r["objects"]))
        if seen is not None:
            made += f" ({len(set(r['objects']) & seen)} of {len(seen)} seen)"
        own = object_mean(r["objects"])
        shared = object_mean(r["objects"], set(common))
        lines.append(f"| {name} | {made} | {cells(own)} | {cells(shared)} |")
    return "\n".join(lines), common


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="NAME=FOLDER of a vmap-slam compare run")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    rows, info = load_rows(args.runs)
    text, common = table(rows, info.get("visible"))
    data, frames = info["frames"]
    print(f"{frames} frames of {data}; common objects: {', '.join(common) or 'none'}\n")
    print(text)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps(
                {
                    "data": data,
                    "frames": frames,
                    "common_objects": common,
                    "visible_objects": info.get("visible"),
                    "rows": {
                        name: {
                            "objects": r["objects"],
                            "object_mean": object_mean(r["objects"]),
                            "object_mean_common": object_mean(r["objects"], set(common)),
                        }
                        for name, r in rows.items()
                    },
                },
                indent=1,
            )
        )
    return text


if __name__ == "__main__":
    main()
