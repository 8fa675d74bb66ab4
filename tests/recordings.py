"""Reading back Rerun recordings (``.rrd``) in the viewer's tests."""

from __future__ import annotations

from collections import Counter
from pathlib import Path


def entity_rows(path: Path) -> Counter:
    """Rows logged per (entity path, static) in an .rrd file."""
    from rerun.chunk import RrdReader

    rows: Counter = Counter()
    for chunk in RrdReader(path).stream():
        rows[(chunk.entity_path, chunk.is_static)] += chunk.num_rows
    return rows
