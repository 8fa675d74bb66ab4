"""Frames, the synthetic scene generator and dataset readers."""

from .frames import BACKGROUND, UNLABELLED, Frame, PrefetchLoader
from .readers import (
    DroppedFramesWarning,
    ExternalMasks,
    ExternalPoses,
    ImapReplicaReader,
    ScanNetReader,
    TumReader,
)
from .replica import ReplicaReader, read_camera_json
from .synthetic import PRESETS, Realism, generate

__all__ = [
    "BACKGROUND",
    "PRESETS",
    "UNLABELLED",
    "DroppedFramesWarning",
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
    "read_camera_json",
]
