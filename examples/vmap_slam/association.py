"""Data association: per-frame instance masks (ids not consistent over time) → map objects.

The paper's two criteria: a detection continues a map object when (i) their semantic classes agree
and (ii) they are spatially consistent — here, when most of the detection's 3-D points fall inside the
object's (slightly enlarged, possibly oriented) 3-D box. Otherwise the detection starts a new object. Each map object
takes at most one detection per frame (greedy by score).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .bounds import Box3D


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
    box: Box3D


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
        >>> track = Track(7, class_id=3, box=Box3D(np.eye(3), np.full(3, 0.5), np.full(3, 0.5)))
        >>> associate([Detection(1, 3, pts), Detection(2, 5, pts)], [track])
        {1: 7, 2: None}
    """
    pairs = []
    for d_idx, det in enumerate(dets):
        for t_idx, track in enumerate(tracks):
            if det.class_id != track.class_id:
                continue
            score = float(track.box.contains(det.points, margin).mean())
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


class AssociationReport:
    """How well predicted map ids follow ground-truth instances, accumulated pixel by pixel.

    Every map object stands for the ground-truth object it covers most. Summary:

    - ``pixel_accuracy``: of the ground-truth object pixels given a map id, the fraction whose map
      object stands for their own ground-truth object;
    - ``unassigned``: fraction of ground-truth object pixels given no map object;
    - ``splits``: map objects beyond one per ground-truth object (an object mapped twice);
    - ``merges``: map objects of which at least ``merge_share`` of the pixels belong to a second
      ground-truth object (two objects mapped as one).

    Example:
        >>> report = AssociationReport()
        >>> report.update(np.array([1, 1, 2, 2, 0]), np.array([5, 5, 6, 7, 0]))
        >>> s = report.summary()
        >>> s["pixel_accuracy"], s["splits"], s["merges"], s["map_objects"]
        (1.0, 1, 0, 3)
    """

    def __init__(self, merge_share: float = 0.1) -> None:
        self.merge_share = merge_share
        self.pairs: dict[tuple[int, int], int] = {}
        self.gt_pixels = 0
        self.unassigned_pixels = 0

    def update(self, gt: np.ndarray, predicted: np.ndarray) -> None:
        """Add one frame: ``gt`` and ``predicted`` instance images of one shape (ids > 0 objects)."""
        if gt.shape != predicted.shape:
            raise ValueError(f"gt {gt.shape} and predicted {predicted.shape} shapes differ")
        obj = gt > 0
        self.gt_pixels += int(obj.sum())
        self.unassigned_pixels += int((obj & (predicted <= 0)).sum())
        sel = obj & (predicted > 0)
        pairs, counts = np.unique(
            np.stack([gt[sel], predicted[sel]]).astype(np.int64), axis=1, return_counts=True
        )
        for (g, m), n in zip(pairs.T.tolist(), counts.tolist()):
            self.pairs[(g, m)] = self.pairs.get((g, m), 0) + n

    def stands_for(self) -> dict[int, int]:
        """Map object id → the ground-truth object it covers most (how its mesh is scored)."""
        per_map: dict[int, dict[int, int]] = {}
        for (g, m), n in self.pairs.items():
            per_map.setdefault(m, {})[g] = n
        return {m: max(c, key=c.get) for m, c in per_map.items()}

    @classmethod
    def from_counts(cls, counts: dict) -> AssociationReport:
        """The report whose ``counts`` (as written in ``association.json``) are given."""
        report = cls()
        for key, n in counts.get("pairs", {}).items():
            g, m = map(int, key.split(","))
            report.pairs[(g, m)] = n
        report.gt_pixels = counts.get("gt_pixels", 0)
        report.unassigned_pixels = counts.get("unassigned_pixels", 0)
        return report

    def counts(self) -> dict:
        """The raw counts, as :meth:`from_counts` reads them (plain values, for JSON and
        checkpoints)."""
        return {
            "pairs": {f"{g},{m}": n for (g, m), n in self.pairs.items()},
            "gt_pixels": self.gt_pixels,
            "unassigned_pixels": self.unassigned_pixels,
        }

    def summary(self) -> dict:
        per_map: dict[int, dict[int, int]] = {}
        for (g, m), n in self.pairs.items():
            per_map.setdefault(m, {})[g] = n
        stands_for = self.stands_for()
        assigned = sum(self.pairs.values())
        correct = sum(c[stands_for[m]] for m, c in per_map.items())
        merges = sum(
            1
            for c in per_map.values()
            if len(c) > 1 and sorted(c.values())[-2] >= self.merge_share * sum(c.values())
        )
        return {
            "pixel_accuracy": correct / assigned if assigned else 0.0,
            "unassigned": self.unassigned_pixels / self.gt_pixels if self.gt_pixels else 0.0,
            "splits": len(stands_for) - len(set(stands_for.values())),
            "merges": merges,
            "map_objects": len(per_map),
            "gt_objects": len({g for g, _ in self.pairs}),
        }
