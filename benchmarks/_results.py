"""What every benchmark writes at its end: its rows, the command and the machine, as JSON."""

from __future__ import annotations

import json
import platform
import sys
from pathlib import Path

import torch


def write(out: Path, script: str, argv: list[str] | None, **content: object) -> dict:
    """Write ``content`` with the machine and the command line to ``out``; returns what it wrote."""
    result = {
        "machine": {"machine": platform.machine(), "threads": torch.get_num_threads()},
        "command": f"python benchmarks/{script} " + " ".join(argv or sys.argv[1:]),
        **content,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")
    return result
