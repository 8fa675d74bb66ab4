"""Recomposition edits of a map from a transforms JSON: move objects rigidly or remove them.

The file maps object ids to edits::

    {"3": "remove", "5": {"rotation_deg": [0, 0, 90], "translation": [0.5, 0, 0]},
     "7": [[1, 0, 0, 0.2], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}

``"remove"`` (or ``null``) hides an object; a 4×4 world transform moves it; a dict turns it about
its box centre (x, then y, then z) and then shifts it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .data.frames import check_pose
from .fields import Recompose
from .mapper import Mapper

__all__ = ["euler_xyz", "load_edit"]


def load_edit(path: Path | None, mapper: Mapper) -> Recompose | None:
    """Parse a recomposition JSON (see the module docstring) against the map's objects.

    Raises:
        ValueError: naming the file and the object (and key) at fault: unreadable JSON, an id not
            in the map, a matrix that is not a rigid 4×4 of finite numbers, unknown keys.
    """
    if path is None:
        return None
    try:
        spec = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: cannot read the transforms JSON ({err})") from None
    if not isinstance(spec, dict):
        raise ValueError(f"{path}: expected an object mapping object ids to edits")
    edit = Recompose()
    for key, value in spec.items():
        try:
            instance = int(key)
        except ValueError:
            raise ValueError(f"{path}: {key!r} is not an object id") from None
        if instance not in mapper.objects:
            raise ValueError(
                f"{path}: object {instance} is not in the map ({sorted(mapper.objects)})"
            )
        where = f"{path}: object {instance}"
        if value is None or value == "remove":
            edit.remove.add(instance)
        elif isinstance(value, list):
            m = _numbers(value, (4, 4), f"{where}: the matrix")
            check_pose(m, where, what="the matrix")
            edit.move[instance] = m
        elif isinstance(value, dict):
            unknown = set(value) - {"rotation_deg", "translation"}
            if unknown:
                raise ValueError(
                    f"{where}: unknown keys {sorted(unknown)} (allowed: rotation_deg, translation)"
                )
            angles = _numbers(value.get("rotation_deg", [0, 0, 0]), (3,), f"{where}: rotation_deg")
            shift = _numbers(value.get("translation", [0, 0, 0]), (3,), f"{where}: translation")
            rot = euler_xyz(np.radians(angles))
            c = mapper.objects[instance].box.centre
            m = np.eye(4)
            m[:3, :3], m[:3, 3] = rot, c - rot @ c + shift
            edit.move[instance] = m
        else:
            raise ValueError(f"{where}: expected 'remove', a 4x4 list or a dict")
    return edit


def _numbers(value: object, shape: tuple[int, ...], what: str) -> np.ndarray:
    """``value`` as a finite float array of ``shape``, or a ValueError naming ``what``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != shape or not np.isfinite(arr).all():
        raise ValueError(
            f"{what} must be {' x '.join(map(str, shape))} finite numbers, got {value!r}"
        )
    return arr


def euler_xyz(angles: np.ndarray) -> np.ndarray:
    """The rotation turning about x, then y, then z by ``angles`` (radians, ``[3]``)."""
    if angles.shape != (3,):
        raise ValueError(f"rotation_deg must have 3 numbers, got {angles.shape}")
    out = np.eye(3)
    for axis, a in enumerate(angles):
        c, s = math.cos(a), math.sin(a)
        r = np.eye(3)
        i, j = [(1, 2), (0, 2), (0, 1)][axis]
        r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
        if axis == 1:
            r[i, j], r[j, i] = s, -s
        out = r @ out
    return out
