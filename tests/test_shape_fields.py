"""The shape_fields example: procedural shapes, fitting many shapes per step through a bank, the
safetensors dataset, restart without refitting, and two processes under torchrun (gloo)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("safetensors")
pytest.importorskip("tyro")

ROOT = Path(__file__).resolve().parents[1]

from shape_fields import fit as fit_module  # noqa: E402
from shape_fields.cli import main  # noqa: E402
from shape_fields.dataset import field_from_row, load_dataset  # noqa: E402
from shape_fields.fit import FitConfig, make_field  # noqa: E402
from shape_fields.shapes import FAMILIES, ProceduralShapes, training_points  # noqa: E402

SMALL = ["--points", "3000", "--batch", "512", "--max-steps", "120", "--slots", "3",
         "--checkpoint-every", "20", "--no-progress"]  # fmt: skip


def test_procedural_shapes_are_distinct_bounded_and_deterministic():
    shapes = ProceduralShapes(300, seed=0)
    assert len({s.digest for s in shapes}) == 300
    assert [s.family for s in list(shapes)[:4]] == list(FAMILIES)
    g = torch.Generator().manual_seed(0)
    outside = torch.rand(20_000, 3, generator=g) * 2 - 1
    outside = outside[(outside.abs() > 0.9).any(-1)]
    for s in list(shapes)[:40]:
        assert not s.occupancy(outside).any(), s.name  # inside the normalised box
        inside = s.occupancy(torch.rand(20_000, 3, generator=g) * 2 - 1).float().mean()
        assert 0.002 < inside < 0.6, s.name
    assert ProceduralShapes(300, seed=0)[17].digest == shapes[17].digest
    assert ProceduralShapes(300, seed=1)[17].digest != shapes[17].digest
    pts, labels = training_points(shapes[3], 4000, torch.Generator().manual_seed(1))
    assert pts.shape == (4000, 3) and 0.1 < labels.mean() < 0.9  # near-surface points on both sides
    with pytest.raises(IndexError, match=r"outside 0\.\.299"):
        shapes[300]


def test_fit_writes_a_dataset_a_generative_model_can_read(tmp_path):
    summary = main(["fit", "--shapes", "5", "--out", str(tmp_path), *SMALL])
    assert summary["fitted"] == 5
    rows, manifest = load_dataset(tmp_path)
    assert rows.shape == (5, manifest["parameters_per_shape"])
    assert [r["index"] for r in manifest["shapes"]] == list(range(5))
    assert all(len(r["hash"]) == 64 and r["metrics"]["steps"] <= 120 for r in manifest["shapes"])
    cfg = FitConfig(**manifest["config"])
    field = field_from_row(rows[2], manifest["architecture"], lambda: make_field(cfg))
    shape = ProceduralShapes(5)[2]
    pts = torch.rand(20_000, 3) * 2 - 1
    with torch.no_grad():
        inside = field(pts).squeeze(-1) > 0
    iou = fit_module.occupancy_iou(inside, shape.occupancy(pts))
    assert iou > 0.6, iou  # learnt (120 steps of 512 points)
    result = main(["eval", str(tmp_path), "--points", "20000", "--resolution", "32"])
    assert result["mean"]["iou"] > 0.6 and len(result["shapes"]) == 5


def test_a_restart_never_refits_a_finished_shape(tmp_path, monkeypatch):
    calls = []
    original = fit_module.DatasetWriter.add

    def crash_after_three(self, shape, bank, slot, metrics):
        calls.append(shape.index)
        if len(calls) == 4:
            raise KeyboardInterrupt  # the process dies with three shapes finished
        return original(self, shape, bank, slot, metrics)

    monkeypatch.setattr(fit_module.DatasetWriter, "add", crash_after_three)
    with pytest.raises(SystemExit) as stop:
        main(["fit", "--shapes", "7", "--out", str(tmp_path), *SMALL])
    assert stop.value.code == 130
    before = json.loads((tmp_path / "rank-0" / "manifest.json").read_text())["shapes"]
    monkeypatch.setattr(fit_module.DatasetWriter, "add", original)
    main(["fit", "--shapes", "7", "--out", str(tmp_path), *SMALL])
    _, manifest = load_dataset(tmp_path)
    indices = [r["index"] for r in manifest["shapes"]]
    assert indices == list(range(7))  # every shape once
    kept = {r["index"]: r for r in manifest["shapes"]}
    for r in before:  # written before the crash: kept as they were, not fitted again
        assert (
            kept[r["index"]]["metrics"] == r["metrics"] and kept[r["index"]]["shard"] == r["shard"]
        )
    with pytest.raises(SystemExit):  # other settings on the same folder: refused, one line
        main(["fit", "--shapes", "7", "--out", str(tmp_path), *SMALL[:-1], "--lr", "0.01"])


@pytest.mark.slow
def test_torchrun_shards_the_shapes_over_two_processes(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT / "examples")}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2",
           "--master-port", "29517", "-m", "shape_fields", "fit", "--shapes", "6",
           "--out", str(tmp_path), *SMALL]  # fmt: skip
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    rows, manifest = load_dataset(tmp_path)
    assert [r["index"] for r in manifest["shapes"]] == list(range(6)) and rows.shape[0] == 6
    shards = {r["shard"].split("/")[0] for r in manifest["shapes"]}
    assert shards == {"rank-0", "rank-1"}  # each rank fitted its own shapes
    assert all(r["index"] % 2 == int(r["shard"][5]) for r in manifest["shapes"])


def test_bad_settings_are_one_line_exit_2(tmp_path):
    for argv in (["--max-steps", "0"], ["--lr", "nan"], ["--shapes", "0"], ["--plateau-tol", "2"]):
        with pytest.raises(SystemExit) as err:
            main(["fit", "--out", str(tmp_path / "x"), *argv])
        assert err.value.code == 2


def test_first_weights_starts_every_later_shape_from_shape_0(tmp_path, monkeypatch):
    """HyperDiffusion's first_weights: shape 0 starts from its own initialisation, every other shape
    — those in the first slots too — from shape 0's fitted weights."""
    starts = []
    original = fit_module.bf.ModelBank.add

    def record(self, n=1, **kwargs):
        starts.append(kwargs.get("init"))
        return original(self, n, **kwargs)

    monkeypatch.setattr(fit_module.bf.ModelBank, "add", record)
    args = [*SMALL, "--slots", "3", "--first-weights"]
    main(["fit", "--shapes", "4", "--out", str(tmp_path), *args])
    rows, manifest = load_dataset(tmp_path)
    assert len(starts) == 4 and len(rows) == 4
    cfg = FitConfig(**manifest["config"])
    first = field_from_row(rows[0], manifest["architecture"], lambda: make_field(cfg))
    own = fit_module.initial_field(cfg, 0)
    for (name, p), q in zip(own.named_parameters(), starts[0][0].parameters()):
        torch.testing.assert_close(p, q, msg=name)
    for (given,) in starts[1:]:
        for (name, p), q in zip(first.named_parameters(), given.parameters()):
            torch.testing.assert_close(p, q, msg=name)


def _mesh_folder(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    folder = tmp_path / "meshes"
    folder.mkdir()
    trimesh.creation.icosphere(subdivisions=2, radius=2.0).export(folder / "ball.ply")
    trimesh.creation.box(extents=(1.0, 2.0, 0.5)).export(folder / "brick.obj")
    holed = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    holed.update_faces(np.arange(len(holed.faces)) >= 6)  # 6 faces missing: not watertight
    holed.export(folder / "holed.off")
    (folder / "broken.ply").write_bytes(b"ply\nthis is not a mesh\n")
    (folder / "empty.obj").write_text("")
    bad = trimesh.creation.box()
    bad.vertices[0] = [float("nan"), 0, 0]
    bad.export(folder / "nan.obj")
    return folder


@pytest.mark.slow
def test_a_folder_of_meshes_reads_skips_bad_files_and_fits(tmp_path):
    from shape_fields.meshes import MeshShapes, winding_number

    folder = _mesh_folder(tmp_path)
    with pytest.warns(UserWarning) as caught:
        shapes = MeshShapes(folder)
    messages = " ".join(str(w.message) for w in caught)
    for name in ("broken.ply", "empty.obj", "nan.obj"):
        assert name in messages and "skipped" in messages
    assert [s.name for s in shapes] == ["ball", "brick", "holed"]
    ball = shapes[0]
    assert ball.scale == pytest.approx(2.0 / 0.9, rel=1e-3)  # normalised to its own box
    pts = torch.tensor([[0.0, 0, 0], [0.5, 0, 0], [0.95, 0.95, 0.95]], dtype=torch.float64)
    assert ball.occupancy(pts).tolist() == [True, True, False]
    w = winding_number(pts, shapes[2].vertices, shapes[2].faces)  # a hole: still about 1 inside
    assert 0.7 < abs(float(w[0])) < 1.01 and abs(float(w[2])) < 0.2
    brick = shapes[1]
    assert brick.occupancy(torch.tensor([[0.0, 0.85, 0.0], [0.5, 0.0, 0.0]])).tolist() == [
        True,
        False,
    ]
    summary = main(["fit", str(folder), "--out", str(tmp_path / "out"), *SMALL])
    assert summary["fitted"] == 3
    _, manifest = load_dataset(tmp_path / "out")
    assert {r["source"] for r in manifest["shapes"]} == {
        str(folder / n) for n in ("ball.ply", "brick.obj", "holed.off")
    }
    assert manifest["shapes"][0]["normalisation"]["scale"] == pytest.approx(ball.scale)
    result = main(
        [
            "eval",
            str(tmp_path / "out"),
            "--points",
            "5000",
            "--resolution",
            "32",
            "--surface-points",
            "2000",
        ]
    )
    assert result["mean"]["iou"] > 0.5 and result["mean"]["chamfer"] < 0.2
    written = main(["mesh", str(tmp_path / "out"), "--resolution", "32"])
    assert len(written) == 3 and all(p.exists() for p in written)
    with pytest.raises(SystemExit) as err:
        main(["fit", str(tmp_path / "nothing"), "--out", str(tmp_path / "o2")])
    assert err.value.code == 2


def test_progress_bar_counts_shapes_and_their_rate(tmp_path, capsys):
    main(["fit", "--shapes", "2", "--out", str(tmp_path), *SMALL[:-1]])  # (with the bar)
    err = capsys.readouterr().err
    assert "2/2" in err and "shape" in err and "shapes_per_s=" in err


def test_fresh_uniform_points_are_a_checked_fraction():
    from shape_fields.fit import FitConfig

    assert FitConfig().fresh_uniform == 0.25
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="--fresh-uniform"):
            FitConfig(fresh_uniform=bad)
