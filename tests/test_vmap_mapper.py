"""The vMAP mapping loop end to end on the tiny synthetic scene (a few frames, few steps)."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("PIL")
pytest.importorskip("skimage")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))

from vmap_slam.__main__ import main
from vmap_slam.config import VMapConfig
from vmap_slam.data import ReplicaReader, generate
from vmap_slam.mapper import Mapper


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return generate("tiny", seed=0, out=tmp_path_factory.mktemp("tiny"))


def test_objects_get_slots_bounds_and_keyframes(tiny):
    reader = ReplicaReader(tiny)
    mapper = Mapper(VMapConfig(iters_per_frame=2, object_keyframe_every=3, keyframe_buffer=3))
    seen = set()
    for i in range(10):
        f = reader[i]
        seen |= {
            int(v)
            for v in np.unique(f.instance)
            if v > 0 and ((f.instance == v) & (f.depth > 0)).sum() >= 4
        }
        mapper.add_frame(f)
        assert mapper.objects_bank.num_live == len(mapper.objects)
    assert set(mapper.objects) == seen
    for obj in mapper.objects.values():
        assert (obj.hi - obj.lo >= 0.1 - 1e-9).all(), "each box extent is at least 10 cm"
        assert len(obj.keyframes) <= 3 and obj.keyframes == sorted(obj.keyframes)
    assert len(mapper.frames) == 10  # one shared store, each frame once
    assert mapper.steps == 20


def test_cli_runs_and_reconstructs(tiny, tmp_path, monkeypatch):
    import vmap_slam.__main__ as cli

    monkeypatch.setattr(cli, "generate", lambda preset, seed: tiny)
    summary = main(["--preset", "tiny", "--frames", "12", "--iters", "8", "--out", str(tmp_path)])
    assert summary["objects"] >= 2 and summary["steps"] == 12 * 8
    assert summary["params_per_object"] == 11_363
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["objects"] == summary["objects"]
    assert list((tmp_path / "meshes").glob("object_*.ply"))
    assert summary["object_accuracy"] < 0.15  # metres; a short run, but shapes are in place
    assert (tmp_path / "objects.pt").exists() and (tmp_path / "background.pt").exists()
