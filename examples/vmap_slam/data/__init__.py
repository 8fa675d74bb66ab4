"""Frames, the synthetic scene generator and dataset readers."""

from .frames import BACKGROUND, UNKNOWN, Frame, PrefetchLoader
from .readers import ExternalMasks, ExternalPoses, ImapReplicaReader, ScanNetReader, TumReader
from .replica import ReplicaReader
from .synthetic import PRESETS, Realism, generate

__all__ = [
    "BACKGROUND",
    "PRESETS",
    "UNKNOWN",
    "ExternalMasks",
    "ExternalPoses",
    "Frame",
    "ImapReplicaReader",
    "PrefetchLoader",
    "Realism",
    "ReplicaReader",
    "ScanNetReader",
    "TumReader",
    "generate",
]
