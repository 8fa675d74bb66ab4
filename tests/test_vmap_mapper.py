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
    assert mapper.frames_seen == 10
    # one shared store, each frame once, holding only what a keyframe list or the live slot uses
    referenced = {mapper.live, *mapper.background.keyframes}.union(
        *(o.keyframes for o in mapper.objects.values())
    )
    assert set(mapper.frames) == referenced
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
    for name in (
        "config.json",
        "boxes.json",
        "timings.csv",
        "meshes/combined.ply",
        "checkpoint.pt",
    ):
        assert (tmp_path / name).exists(), name
    rows = (tmp_path / "timings.csv").read_text().splitlines()
    assert rows[0] == "frame,objects,data_s,train_s,total_s" and len(rows) == 13
    boxes = json.loads((tmp_path / "boxes.json").read_text())
    assert len(boxes) == summary["objects"]


def test_association_recovers_objects_from_shuffled_ids(tmp_path):
    from PIL import Image

    from vmap_slam.data import Realism

    root = generate("tiny", seed=0, out=tmp_path / "shuffled", realism=Realism(shuffle_ids=True))
    reader = ReplicaReader(root)
    mapper = Mapper(VMapConfig(iters_per_frame=0, association="predicted"))
    correct = total = 0
    pairs = {}
    for i in range(len(reader)):
        mapper.add_frame(reader[i])
        gt = np.asarray(Image.open(root / "gt_instance" / f"gt_instance_{i}.png")).astype(np.int64)
        got = mapper.frames[mapper.live].instance
        sel = (gt > 0) & (got > 0)
        for g, m in zip(gt[sel], got[sel]):
            pairs[(int(g), int(m))] = pairs.get((int(g), int(m)), 0) + 1
    # each map object stands for the ground-truth object it overlaps most
    best = {}
    for (g, m), n in pairs.items():
        if n > best.get(m, (0, 0))[1]:
            best[m] = (g, n)
    for (g, m), n in pairs.items():
        total += n
        correct += n if best[m][0] == g else 0
    splits = len(best) - len({g for g, _ in best.values()})
    assert correct / total > 0.95, (correct, total)
    assert splits <= 1
    assert len(mapper.objects) <= len({g for g, _ in pairs}) + 1


def test_association_unit_cases():
    from vmap_slam.association import Detection, Track, associate, detections

    inst = np.array([[1, 1, 0], [2, 2, -1]])
    sem = np.array([[5, 5, 40], [6, 6, 0]])
    world = np.random.default_rng(0).random((2, 3, 3))
    valid = np.ones((2, 3), bool)
    dets = detections(inst, sem, world, valid, min_points=2)
    assert [(d.frame_id, d.class_id) for d in dets] == [(1, 5), (2, 6)]
    assert detections(inst, sem, world, np.zeros((2, 3), bool)) == []  # no valid depth: nothing
    assert detections(np.full((2, 3), -1), sem, world, valid) == []  # only unknown pixels
    track = Track(9, 5, np.zeros(3), np.ones(3))
    # two detections of the same class compete for one object: the better one wins
    a = Detection(1, 5, np.full((10, 3), 0.5))
    b = Detection(2, 5, np.vstack([np.full((6, 3), 0.5), np.full((4, 3), 3.0)]))
    assert associate([a, b], [track]) == {1: 9, 2: None}
    assert associate([b], [track], threshold=0.7) == {2: None}


def test_imap_mode_and_freezing(tiny):
    reader = ReplicaReader(tiny)
    imap = Mapper(VMapConfig(mode="imap", iters_per_frame=1, background_rays=200))
    for i in range(3):
        imap.add_frame(reader[i])
    assert not imap.objects and imap.background_bank.parameters_per_model() > 100_000  # hidden 256
    mapper = Mapper(VMapConfig(iters_per_frame=1, freeze_after=0))
    mapper.add_frame(reader[0])
    first = set(mapper.objects)
    mapper.add_frame(reader[10])  # objects of frame 0 not in frame 10 are now frozen
    visible = {int(v) for v in np.unique(reader[10].instance) if v > 0}
    for i, obj in mapper.objects.items():
        assert mapper.objects_bank.is_frozen(obj.slot) == (
            i in first and i not in visible and obj.last_seen < 1
        )
    with pytest.raises(ValueError, match="mode must be"):
        Mapper(VMapConfig(mode="nerf"))


def test_resume_gives_the_same_result(tiny, tmp_path, monkeypatch):
    import torch

    import vmap_slam.__main__ as cli

    monkeypatch.setattr(cli, "generate", lambda preset, seed: tiny)
    common = ["--frames", "8", "--iters", "3", "--checkpoint-every", "4"]
    full = main([*common, "--out", str(tmp_path / "full")])
    # an interrupted run: stop after 4 frames (its checkpoint is the 4-frame one), then resume
    part = tmp_path / "part"
    original = cli.Mapper.add_frame

    def crash_after_four(self, frame):
        if self.frames_seen == 4:
            raise KeyboardInterrupt
        return original(self, frame)

    monkeypatch.setattr(cli.Mapper, "add_frame", crash_after_four)
    with pytest.raises(KeyboardInterrupt):
        main([*common, "--out", str(part)])
    monkeypatch.setattr(cli.Mapper, "add_frame", original)
    resumed = main(["--resume", str(part)])
    assert resumed["steps"] == full["steps"] == 24
    a = cli.bf.load_state(tmp_path / "full" / "checkpoint.pt")["mapper"]["objects_bank"]["params"]
    b = cli.bf.load_state(part / "checkpoint.pt")["mapper"]["objects_bank"]["params"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert resumed["object_accuracy"] == full["object_accuracy"]


def test_rendered_view_matches_the_scene(tiny):
    reader = ReplicaReader(tiny)
    mapper = Mapper(VMapConfig(iters_per_frame=10))
    for i in range(12):
        mapper.add_frame(reader[i])
    frame = reader[6]
    view = mapper.render_view(frame.pose, frame.camera)
    assert view["rgb"].shape == frame.rgb.shape and view["instance"].shape == frame.instance.shape
    valid = frame.depth > 0
    assert np.median(np.abs(view["depth"][valid] - frame.depth[valid])) < 0.05
    seen = frame.instance > 0
    if seen.any():
        assert (view["instance"][seen] == frame.instance[seen]).mean() > 0.5


def test_cli_reads_other_formats_with_external_poses(tiny, tmp_path):
    from vmap_slam.data.readers import write_tum_trajectory

    reader = ReplicaReader(tiny)
    write_tum_trajectory(tmp_path / "orb.txt", np.arange(len(reader), dtype=float), reader.poses)
    summary = main(
        [
            "--data",
            str(tiny),
            "--format",
            "replica",
            "--poses",
            str(tmp_path / "orb.txt"),
            "--frames",
            "4",
            "--iters",
            "2",
            "--views",
            "1",
            "--out",
            str(tmp_path / "run"),
        ]
    )
    assert summary["frames"] == 4 and summary["objects"] >= 1
    assert "object_accuracy" not in summary  # real data: no exact ground truth to score against
    with pytest.raises(SystemExit):
        main(["--data", str(tiny), "--format", "kitti", "--out", str(tmp_path / "x")])
