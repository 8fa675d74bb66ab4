"""The vMAP example's viewer (Rerun): recordings read back, the web viewer headless, replay of a
run folder, and the one-line hint when Rerun is missing."""

from __future__ import annotations

import json
import logging
import socket
import sys
import urllib.request
from pathlib import Path

import pytest

from recordings import entity_rows
from vmap_slam import cli
from vmap_slam.viewer import INSTALL_HINT, ViewerArgs


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    pytest.importorskip("rerun")
    tmp = tmp_path_factory.mktemp("viewer")
    rrd = tmp / "run.rrd"
    cli.main(
        [
            "run",
            "--data.preset", "tiny",
            "--out", str(tmp / "run"),
            "--viewer.save", str(rrd),
            "--viewer.mesh-every", "10",
            "--no-progress",
            "--views", "2",
        ]
    )  # fmt: skip
    return tmp / "run", rrd


@pytest.mark.slow
def test_the_recording_of_a_tiny_run_holds_frames_boxes_meshes_and_trajectory(recorded_run):
    run, rrd = recorded_run
    rows = entity_rows(rrd)
    frames = len(json.loads((run / "trajectory.json").read_text())["poses"])
    assert frames == 20
    for entity in ("camera", "camera/image", "camera/image/rgb", "camera/image/depth",
                   "camera/image/instance", "trajectory"):  # fmt: skip
        assert rows[(f"/world/{entity}", False)] == frames, entity
    assert rows[("/plots/loss", False)] == frames
    assert rows[("/plots/ms/total", False)] == frames
    boxes = json.loads((run / "boxes.json").read_text())
    assert boxes, "the tiny run made objects"
    for instance in boxes:  # every object's box, every frame from its first
        assert rows[(f"/world/objects/{instance}/box", False)] >= 1, instance
    for ply in (run / "meshes").glob("object_*.ply"):  # every object with a mesh has it logged
        instance = ply.stem.removeprefix("object_")
        # the updates every 10 frames (those that had the object) and the final one
        assert rows[(f"/world/objects/{instance}/mesh", False)] >= 1, instance
    assert rows[("/world/background/mesh", False)] == 1


@pytest.mark.slow
def test_view_replays_a_run_folder(recorded_run, tmp_path):
    run, _ = recorded_run
    out = tmp_path / "view.rrd"
    counts = cli.main(["view", str(run), "--viewer.save", str(out)])
    boxes = json.loads((run / "boxes.json").read_text())
    meshes = [p for p in (run / "meshes").glob("*.ply") if p.stem != "combined"]
    assert counts == {
        "boxes": len(boxes),
        "meshes": len(meshes),
        "renders": len(list((run / "renders").glob("*.png"))),
        "poses": 20,
    }
    rows = entity_rows(out)
    for instance in boxes:
        assert rows[(f"/world/objects/{instance}/box", True)] == 1
    assert rows[("/world/trajectory", True)] == 1 and rows[("/world/camera", False)] == 20


@pytest.mark.slow
def test_the_live_web_viewer_runs_without_a_display_and_records_too(tmp_path, caplog):
    pytest.importorskip("rerun")
    web, grpc = free_port(), free_port()
    with caplog.at_level(logging.INFO, logger="vmap_slam"):
        cli.main(
            [
                "run",
                "--data.preset", "tiny",
                "--data.frames", "3",
                "--out", str(tmp_path / "run"),
                "--viewer.web",
                "--viewer.web-port", str(web),
                "--viewer.grpc-port", str(grpc),
                "--viewer.save", str(tmp_path / "also.rrd"),
                "--no-progress",
                "--views", "0",
            ]
        )  # fmt: skip
    assert f"http://localhost:{web}/?url=" in caplog.text  # the address to open, printed
    with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=20) as page:
        assert page.status == 200 and b"<html" in page.read().lower()
    # served and recorded at once: the file got the whole stream too
    assert entity_rows(tmp_path / "also.rrd")[("/world/camera", False)] == 3


def test_without_rerun_the_viewer_says_what_to_install(tmp_path, monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` fails
    with caplog.at_level(logging.ERROR), pytest.raises(SystemExit) as exit_:
        cli.main(["run", "--data.preset", "tiny", "--out", str(tmp_path / "run"), "--viewer"])
    assert exit_.value.code == 2
    assert INSTALL_HINT in caplog.text
    assert not (tmp_path / "run").exists()  # refused before any folder was made


def test_viewer_flags_are_checked_and_viewer_alone_means_live():
    args = cli.expand_aliases(["run", "--viewer", "--viewer.save", "a.rrd"])
    assert args == ["run", "--viewer.live", "--viewer.save", "a.rrd"]
    assert ViewerArgs(live=True).enabled and not ViewerArgs().enabled
    for bad, flag in (
        ({"mesh_every": -1}, "--viewer.mesh-every"),
        ({"web_port": 0}, "--viewer.web-port"),
        ({"save": Path("run.txt")}, "--viewer.save"),
    ):
        with pytest.raises(ValueError, match=flag):
            ViewerArgs(**bad)


def test_boxes_are_labelled_with_class_and_state_and_removed_objects_cleared(tmp_path):
    """A frozen object and one with skipped (faulty) steps are marked on their box; an object
    that leaves the map is cleared from the view."""
    pytest.importorskip("rerun")
    from types import SimpleNamespace

    import numpy as np

    from vmap_slam.bounds import Box3D
    from vmap_slam.outputs import palette
    from vmap_slam.viewer import MapViewer

    def obj(instance, slot, class_id):
        box = Box3D(np.eye(3), np.full(3, float(instance)), np.full(3, 0.1))
        return SimpleNamespace(
            instance=instance,
            slot=slot,
            class_id=class_id,
            bounds=SimpleNamespace(box=box),
            box=box,
        )

    mapper = SimpleNamespace(
        objects={1: obj(1, 0, 7), 2: obj(2, 1, 8), 3: obj(3, 2, 9)},
        objects_bank=SimpleNamespace(is_frozen=lambda slot: slot == 1),
        skipped_objects=lambda: {3: 2},
    )
    viewer = MapViewer(
        ViewerArgs(save=tmp_path / "boxes.rrd", mesh_every=0), palette(16), class_names={7: "mug"}
    )
    viewer.rec.set_time("frame", sequence=0)
    viewer._log_boxes(mapper)
    del mapper.objects[2]  # object 2 leaves the map
    viewer.rec.set_time("frame", sequence=1)
    viewer._log_boxes(mapper)
    viewer.close()

    from rerun.chunk import RrdReader

    labels, cleared = set(), set()
    for chunk in RrdReader(tmp_path / "boxes.rrd").stream():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if "labels" in name.lower():
                labels.update(x for row in batch.column(name).to_pylist() if row for x in row)
            if "clear" in name.lower():
                cleared.add(chunk.entity_path)
    assert {"1 mug", "2 class 8 (frozen)", "3 class 9 (skipped 2)"} <= labels
    assert any(path.startswith("/world/objects/2") for path in cleared)


@pytest.mark.slow
def test_a_recording_never_replaces_a_file_unless_asked(recorded_run, tmp_path, caplog):
    run, rrd = recorded_run
    before = rrd.read_bytes()
    with caplog.at_level(logging.ERROR), pytest.raises(SystemExit) as exit_:
        cli.main(["view", str(run), "--viewer.save", str(rrd)])
    assert exit_.value.code == 2 and "--viewer.save" in caplog.text and "--overwrite" in caplog.text
    with pytest.raises(SystemExit):  # nor does a new run: refused before any folder is made
        cli.main(["run", "--data.preset", "tiny", "--out", str(tmp_path / "new"),
                  "--viewer.save", str(rrd)])  # fmt: skip
    assert rrd.read_bytes() == before and not (tmp_path / "new").exists()
    cli.main(["view", str(run), "--viewer.save", str(rrd), "--overwrite"])
    assert rrd.read_bytes() != before
