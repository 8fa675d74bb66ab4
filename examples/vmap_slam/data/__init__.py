"""Frames, the synthetic scene generator and dataset readers."""

from .frames import BACKGROUND, UNKNOWN, Frame, PrefetchLoader
from .replica import ReplicaReader
from .synthetic import PRESETS, generate

__all__ = [
    "BACKGROUND",
    "PRESETS",
    "UNKNOWN",
    "Frame",
    "PrefetchLoader",
    "ReplicaReader",
    "generate",
]
