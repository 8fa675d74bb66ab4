"""A/B of vMAP's final renders: this tree against a former version, on the same run folder.

Runs ``vmap-slam render RUN --frames ...`` alternately with this tree's code and with a former
worktree's (``git worktree add /tmp/base <commit>``; its ``src`` and ``examples`` go first on
``PYTHONPATH``), each in its own process, and records wall time and that process's peak resident
memory (``getrusage``), then compares the renders. Used for
the packed renderer (a ray's samples go only to the objects whose box it hits)::

    vmap-slam run --data.preset many --data.frames 30 --views 0 --out /tmp/many30
    git worktree add /tmp/base a290f03
    python benchmarks/render_ab.py /tmp/many30 --former /tmp/base

Prints a table and writes ``benchmarks/results/render_ab.json``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import write

HERE = Path(__file__).resolve().parent


PEAK = (
    "import resource, sys\n"
    "from vmap_slam.cli import main\n"
    "try:\n"
    "    main()\n"
    "finally:\n"
    "    print('PEAK_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\n"
)


def render(run: Path, frames: list[int], out: Path, pythonpath: str | None) -> dict:
    """One ``vmap-slam render`` in its own process: wall seconds and that process's peak RSS."""
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    cmd = [sys.executable, "-c", PEAK, "render", str(run), "--out", str(out)]
    cmd += ["--frames", *map(str, frames), "--log-level", "warning"]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:2])} … failed:\n{done.stderr[-2000:]}")
    peak = [line for line in done.stderr.splitlines() if line.startswith("PEAK_KB")]
    return {"seconds": wall, "peak_rss_mb": int(peak[-1].split()[1]) / 1024}


def compare(a: Path, b: Path) -> dict:
    worst: dict[str, float] = {}
    for f in sorted(a.glob("*.npz")):
        x, y = np.load(f), np.load(b / f.name)
        for key in x.files:
            d = float(np.abs(x[key].astype(np.float64) - y[key].astype(np.float64)).max())
            worst[key] = max(worst.get(key, 0.0), d)
    return worst


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a finished vmap-slam run folder")
    parser.add_argument("--former", type=Path, required=True, help="worktree of the former code")
    parser.add_argument("--frames", type=int, nargs="+", default=[0, 10, 20, 29])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--out", type=Path, default=HERE / "results" / "render_ab.json")
    args = parser.parse_args(argv)
    former_path = f"{args.former / 'src'}{os.pathsep}{args.former / 'examples'}"
    work = Path(tempfile.mkdtemp())
    rows = []
    try:
        for r in range(args.rounds):
            for label, path in (("former", former_path), ("this tree", None)):
                res = render(args.run, args.frames, work / label.replace(" ", "_"), path)
                rows.append({"round": r + 1, "version": label, **res})
                print(
                    f"| {r + 1} | {label} | {res['seconds']:.1f} s | {res['peak_rss_mb']:.0f} MB |",
                    flush=True,
                )
        diff = compare(work / "this_tree", work / "former")
        print("largest difference of the renders:", diff)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return write(
        args.out, "render_ab.py", argv, frames=args.frames, rows=rows, largest_difference=diff
    )


if __name__ == "__main__":
    main()
