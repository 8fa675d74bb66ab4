"""Data association: per-frame instance masks (ids not consistent over time) → map objects.

The paper's two criteria: a detection continues a map object when (i) their semantic classes agree
and (ii) they are spatially consistent — here, when most of the detection's 3-D points fall inside the
object's (slightly enlarged) 3-D box. Otherwise the detection starts a new object. Each map object
takes at most one detection per frame (greedy by score).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Detection:
    """One instance of a frame: its id in the frame, class, and world points (valid depth)."""

    frame_id: int
    class_id: int
    points: np.ndarray  # [N, 3]


@dataclass
class Track:
    """What association needs of a map object."""

    object_id: int
    class_id: int
    lo: np.ndarray
    hi: np.ndarray


def detections(
    instance: np.ndarray,
    semantic: np.ndarray,
    world: np.ndarray,
    valid: np.ndarray,
    min_points: int = 4,
) -> list[Detection]:
    """The frame's instances (> 0) with at least ``min_points`` valid depth pixels; class = majority."""
    out = []
    for i in np.unique(instance):
        if i <= 0:
            continue
        mask = (instance == i) & valid
        if mask.sum() < min_points:
            continue
        classes, counts = np.unique(semantic[mask], return_counts=True)
        out.append(Detection(int(i), int(classes[counts.argmax()]), world[mask]))
    return out


def associate(
    dets: list[Detection], tracks: list[Track], *, threshold: float = 0.5, margin: float = 0.05
) -> dict[int, int | None]:
    """Match detections to tracks: ``{frame id: object id, or None for a new object}``.

    Score of a (detection, track) pair of the same class: the fraction of the detection's points
    inside the track's box enlarged by ``margin`` metres. Pairs scoring above ``threshold`` are
    matched greedily, best first, one detection per track.

    Example:
        >>> pts = np.random.default_rng(0).uniform(0, 1, (100, 3))
        >>> track = Track(7, class_id=3, lo=np.zeros(3), hi=np.ones(3))
        >>> associate([Detection(1, 3, pts), Detection(2, 5, pts)], [track])
        {1: 7, 2: None}
    """
    pairs = []
    for d_idx, det in enumerate(dets):
        for t_idx, track in enumerate(tracks):
            if det.class_id != track.class_id:
                continue
            inside = ((det.points >= track.lo - margin) & (det.points <= track.hi + margin)).all(1)
            score = float(inside.mean())
            if score > threshold:
                pairs.append((score, d_idx, t_idx))
    matches: dict[int, int | None] = {det.frame_id: None for det in dets}
    used_d, used_t = set(), set()
    for _, d_idx, t_idx in sorted(pairs, reverse=True):
        if d_idx in used_d or t_idx in used_t:
            continue
        used_d.add(d_idx)
        used_t.add(t_idx)
        matches[dets[d_idx].frame_id] = tracks[t_idx].object_id
    return matches
