"""The demo and the benchmark scripts run end to end (small settings) and say what they promise."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import batchfield as bf

ROOT = Path(__file__).resolve().parents[1]

from scripts import load_script  # noqa: E402

fit_many_fields = load_script("examples/fit_many_fields.py")
render_fields = load_script("examples/render_fields.py")
your_own_field = load_script("examples/your_own_field.py")


def test_fit_many_fields_learns_and_writes_outputs(tmp_path):
    metrics = fit_many_fields.main(
        ["--num-fields", "8", "--steps", "400", "--points", "512", "--out", str(tmp_path)]
    )
    assert metrics["fields"] == 8 - 2 + 0  # 6 at first, 2 more arrive, 2 removed
    assert metrics["mean_iou"] > 0.5, metrics["iou"]
    assert metrics["bank_ms_per_step"] > 0 and metrics["loop_ms_per_step"] > 0
    assert (tmp_path / "metrics.json").exists()
    bank = bf.load_bank(tmp_path / "bank.pt", fit_many_fields.field)
    assert len(bank) == 6
    saved = bf.load_state(tmp_path / "bank.pt")["extra"]["shapes"]
    assert sorted(saved) == sorted(metrics["shapes"])
    best = next(tmp_path.glob("field_*.pt"))
    plain = fit_many_fields.field()
    plain.load_state_dict(torch.load(best, weights_only=True))
    i = int(best.stem.split("_")[1])
    x = torch.rand(1, 50, 3) * 2 - 1
    torch.testing.assert_close(plain(x[0]), bank(x, ids=[i])[0], rtol=1e-5, atol=1e-5)


def test_bank_step_benchmark_quick(tmp_path):
    out = tmp_path / "bench.json"
    subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bank_step.py"), "--quick", "--out", str(out)],
        check=True,
        capture_output=True,
        text=True,
    )
    result = json.loads(out.read_text())
    assert [r["K"] for r in result["step_ms"]] == [1, 4]
    for row in result["step_ms"]:
        assert row["max_rel_loss_diff"] < 1e-5  # every implementation computes the same step
        for name in (
            "loop",
            "torch.func",
            "torch.func (batchfield layers)",
            "bank (stacked)",
            "bank (vmap)",
        ):
            assert row[name] > 0
    assert result["bytes_per_model"]["params"] == 11_363 * 4
    assert [r["K"] for r in result["add"]] == [10, 50]


def test_mapping_benchmark_quick(tmp_path):
    out = tmp_path / "mapping.json"
    subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "mapping.py"),
            "--preset",
            "tiny",
            "--frames",
            "2",
            "--iters",
            "1",
            "--realism",
            "unknown_band=true",
            "--variants",
            "margin:unknown_free_margin=0.05",
            "--out",
            str(out),
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    saved = json.loads(out.read_text())
    assert saved["realism"]["unknown_band"] is True and saved["realism"]["depth_noise"] == 0
    rows = {r["mode"]: r for r in saved["rows"]}
    assert rows["margin"]["objects"] == rows["vmap"]["objects"]
    assert rows["vmap"]["params_per_object"] == 11_363 and rows["imap"]["objects"] == 0
    assert rows["imap"]["params_total"] > rows["vmap"]["params_per_object"]
    assert set(rows["vmap"]["ms_per_frame_by_phase"]) == {
        "association",
        "bounds",
        "sampling",
        "training",
    }
    assert rows["vmap"]["total_s"] > 0 and rows["vmap"]["median_ms_per_step"] > 0


@pytest.mark.slow
def test_performance_suite_quick(tmp_path):
    out = tmp_path / "suite.json"
    subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "suite.py"),
            "--quick",
            "--out",
            str(out),
            "--plots",
            str(tmp_path / "plots"),
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    result = json.loads(out.read_text())
    assert [r["K"] for r in result["step_vs_models"]] == [1, 3]
    assert [r["hidden"] for r in result["step_vs_hidden"]] == [16, 32]
    for row in result["step_vs_models"] + result["step_vs_hidden"]:
        assert row["max_rel_loss_diff"] < 1e-5  # every implementation computes the same step
    assert "tensordict + vmap" in result["step_vs_models"][0]
    roof = result["roofline"]
    assert roof["ceiling"]["mm_2048"] > 0 and roof["step_gflop"] > 0
    assert set(result["peak_memory_mb"]) >= {"loop", "bank (stacked)"}
    assert (tmp_path / "plots" / "step_vs_models.png").stat().st_size > 1000


def test_rendering_tutorial_script(tmp_path):

    summary = render_fields.main(["--out", str(tmp_path), "--width", "64", "--height", "48"])
    assert 0.1 < summary["covered"] < 0.6
    assert all(n > 20 for n in summary["pixels_per_field"]), summary  # every field is seen
    for path in summary["figures"]:
        assert Path(path).stat().st_size > 1000


def test_mapping_step_benchmark_quick(tmp_path):
    mapping_step = load_script("benchmarks/mapping_step.py")

    result = mapping_step.main(
        ["--preset", "tiny", "--frames", "4", "--iters", "1", "--out", str(tmp_path / "m.json")]
    )
    assert result["rows"] and all(r["step_ms"] > 0 and r["forward_ms"] > 0 for r in result["rows"])
    assert json.loads((tmp_path / "m.json").read_text())["preset"] == "tiny"


def test_quality_table_compares_runs_on_their_common_objects(tmp_path):
    quality_table = load_script("benchmarks/quality_table.py")

    def metrics(v):
        return dict.fromkeys(
            ("accuracy", "completion", "completion_ratio_1cm", "completion_ratio_5cm"), v
        )

    def write(name, frames, methods):
        folder = tmp_path / name
        folder.mkdir()
        (folder / "compare.json").write_text(
            json.dumps(
                {
                    "data": "scene",
                    "frames": frames,
                    "visible_objects": [1, 2, 3],
                    "methods": methods,
                }
            )
        )
        return folder

    a = write("a", 20, {"vmap": {"objects": {"1": metrics(0.01), "2": metrics(0.05)}}})
    b = write(
        "b", 20, {"vmap": {"objects": {"1": metrics(0.02)}}, "tsdf": {"objects": {"3": metrics(0)}}}
    )
    text = quality_table.main([f"new={a}", f"old={b}", "--json", str(tmp_path / "t.json")])
    assert "| new | 2 (2 of 3 seen) | 3.00 | 3.00 | 3.0 | 3.0 | — | — | — | — |" in text
    assert "| old:vmap | 1 (1 of 3 seen) |" in text and "| old:tsdf | 1 (1 of 3 seen) |" in text
    saved = json.loads((tmp_path / "t.json").read_text())
    assert saved["common_objects"] == []
    assert saved["rows"]["new"]["object_mean"]["accuracy"] == pytest.approx(0.03)
    two = quality_table.main([f"new={a}", f"again={a}"])
    assert "| new | 2 (2 of 3 seen) | 3.00 | 3.00 | 3.0 | 3.0 | 3.00 | 3.00 | 3.0 | 3.0 |" in two
    c = write("c", 200, {"vmap": {"objects": {}}})
    with pytest.raises(SystemExit, match="differs"):
        quality_table.main([f"new={a}", f"other={c}"])
    # a row of an earlier table stands in for its folder (same frames only)
    mixed = quality_table.main([f"new={a}", f"kept={tmp_path / 't.json'}#old:vmap"])
    assert "| kept | 1 (1 of 3 seen) | 2.00 | 2.00 | 2.0 | 2.0 | 2.00 |" in mixed
    with pytest.raises(SystemExit, match="no row 'nope'"):
        quality_table.main([f"kept={tmp_path / 't.json'}#nope"])
    with pytest.raises(SystemExit, match="differs"):
        quality_table.main([f"other={c}", f"kept={tmp_path / 't.json'}#new"])
    # FOLDER@METHOD: one method of a folder, under the row's own name
    picked = quality_table.main([f"TSDF={b}@tsdf", f"new={a}"])
    assert "| TSDF | 1 (1 of 3 seen) | 0.00 |" in picked and "old:vmap" not in picked
    with pytest.raises(SystemExit, match="no method 'imap'"):
        quality_table.main([f"x={b}@imap"])


def test_own_field_tutorial_trains_replaces_and_checkpoints(tmp_path):

    metrics = your_own_field.main(
        ["--fields", "6", "--steps", "120", "--points", "256", "--out", str(tmp_path)]
    )
    assert metrics["fields"] == 6 and metrics["backend"] == "stacked"
    first = sum(metrics["first_half_loss"].values()) / 6
    assert first < 0.05, metrics["first_half_loss"]  # the SDFs are learnt (start: ~0.1-0.3)
    assert metrics["adam_steps_of_a_new_slot"] == 60  # a new slot's optimiser started fresh
    bank = bf.load_bank(tmp_path / "bank.pt", your_own_field.field)
    assert bank.live_ids == sorted(int(i) for i in metrics["final_loss"])
    saved = next(tmp_path.glob("field_*.pt"))
    plain = your_own_field.field()
    plain.load_state_dict(torch.load(saved, weights_only=True))
    assert isinstance(plain, bf.nn.Chain)


def test_rescore_scores_stored_meshes_again(tiny, tmp_path, monkeypatch):
    """``benchmarks/rescore.py`` on a folder whose "tsdf" meshes are the ground truth's own
    objects: completion at the sampling floor, the frontal part no worse than the observed part,
    and a folder with no method in it refused by name."""
    import shutil

    from vmap_slam.data import ReplicaReader
    from vmap_slam.evaluate import load_ground_truth

    rescore = load_script("benchmarks/rescore.py")
    monkeypatch.setattr(rescore, "open_reader", lambda data: (ReplicaReader(tiny), tiny))
    meshes = tmp_path / "run" / "tsdf" / "meshes"
    meshes.mkdir(parents=True)
    gt = load_ground_truth(tiny)
    for i, mesh in gt.objects.items():
        mesh.write_ply(meshes / f"object_{i}.ply")
    shutil.copy(tiny / "meshes" / "background.ply", meshes / "scene.ply")
    out = rescore.main([str(tmp_path / "run"), "--preset", "tiny", "--frames", "5"])
    mean = out["methods"]["tsdf"]["object_mean_common"]
    assert out["frames"] == 5 and out["common_objects"] == sorted(gt.objects)
    assert mean["completion"] < 0.01 and mean["completion_observed"] < 0.01
    assert mean["completion_observed_frontal"] <= mean["completion_observed"] + 1e-3
    assert json.loads((tmp_path / "run" / "rescore.json").read_text())["frames"] == 5
    with pytest.raises(SystemExit, match="no vmap/, tsdf/ or imap/"):
        rescore.main([str(tmp_path)])
    # the same meshes as another method's OBJs in the released vMAP code's naming: the same row
    released = tmp_path / "logs" / "scene_mesh"
    released.mkdir(parents=True)
    for i, mesh in gt.objects.items():
        lines = [f"v {x} {y} {z}" for x, y, z in mesh.vertices.tolist()]
        lines += ["f " + " ".join(str(k + 1) for k in f) for f in mesh.faces.tolist()]
        (released / f"frame_4_obj{i}.obj").write_text("\n".join(lines) + "\n")
    both = rescore.main(
        [str(tmp_path / "run"), "--preset", "tiny", "--frames", "5",
         "--external", f"released vMAP={released}"]
    )  # fmt: skip
    row = both["methods"]["released vMAP"]["object_mean_common"]
    for key in ("accuracy", "completion", "completion_observed", "completion_observed_frontal"):
        assert row[key] == pytest.approx(mean[key], abs=1e-6), key
    for bad, why in (("nameless", "NAME=DIR"), (f"tsdf={released}", "already"),
                     (f"x={tmp_path / 'none'}", "not a folder")):  # fmt: skip
        with pytest.raises(SystemExit, match=why):
            rescore.main([str(tmp_path / "run"), "--external", bad])


def test_tracking_benchmark_means_over_mapping_seeds():
    """``benchmarks/tracking.py --map-run-seeds``: ratios of the means, spread of the GT runs."""
    tracking = load_script("benchmarks/tracking.py")

    def run(seed, noisy, run_seed, gt_comp, tr_comp, gt_cr1, tr_cr1):
        return {
            "scene": "default", "seed": seed, "noisy": noisy, "frames": 20, "run_seed": run_seed,
            "gt_poses": {"completion": gt_comp, "cr1": gt_cr1},
            "tracked": {"completion": tr_comp, "cr1": tr_cr1},
        }  # fmt: skip

    rows = tracking.summarise_seeds(
        [
            run(21, True, 0, 0.02, 0.03, 0.5, 0.4),
            run(21, True, 1, 0.04, 0.03, 0.3, 0.4),
            run(21, False, 0, 0.02, 0.022, 0.5, 0.45),
        ]
    )
    assert [(r["seed"], r["noisy"], r["runs"]) for r in rows] == [(21, True, 2), (21, False, 1)]
    noisy, clean = rows
    assert noisy["gt_completion"] == pytest.approx(0.03)
    assert noisy["completion_ratio"] == pytest.approx(1.0)  # 0.03 / 0.03, not the mean of 1.5, 0.75
    assert noisy["cr1_ratio"] == pytest.approx(1.0)
    assert noisy["gt_completion_spread"] == pytest.approx(2.0)
    assert noisy["gt_cr1_spread"] == pytest.approx(0.5 / 0.3)
    assert clean["completion_ratio"] == pytest.approx(1.1)
    assert clean["gt_completion_spread"] == 1.0


def test_released_vmap_preparation(tiny, tmp_path):
    """``benchmarks/released_vmap.py``: the first N frames in the Replica layout the released
    code reads, its config with this scene's camera, and the scoring command naming its meshes."""
    from vmap_slam.data import ReplicaReader

    released = load_script("benchmarks/released_vmap.py")
    made = released.prepare(tiny, 3, tmp_path / "rel")
    data = made["data"]
    for folder, prefix in released.FRAME_FILES:
        assert sorted(p.name for p in (data / folder).iterdir()) == [
            f"{prefix}{k}.png" for k in range(3)
        ]
        assert (data / folder / f"{prefix}2.png").read_bytes() == (
            tiny / folder / f"{prefix}2.png"
        ).read_bytes()
    lines = (data / "traj_w_c.txt").read_text().split("\n")[:3]
    assert lines == (tiny / "traj_w_c.txt").read_text().split("\n")[:3]
    config = json.loads(made["config"].read_text())
    camera = json.loads((tiny / "camera.json").read_text())
    assert config["camera"]["w"] == camera["width"] and config["camera"]["fx"] == camera["fx"]
    assert config["dataset"]["path"] == str(data.resolve()) and config["trainer"]["scale"] == 1000
    assert config["model"]["hidden_feature_size"] == 32 and config["render"]["n_per_optim"] == 120
    # the folder is a 3-frame Replica sequence for this project's reader too
    (data / "camera.json").write_text(json.dumps(camera))
    assert len(ReplicaReader(data)) == 3
    page = released.commands("tiny", 0, 3, False, tmp_path / "rel")
    assert "--frames 3 --external" in page and "scene_mesh" in page and "frame_2_obj" in page
    with pytest.raises(SystemExit, match="--frames 999"):
        released.prepare(tiny, 999, tmp_path / "rel")
    again = released.prepare(tiny, 2, tmp_path / "rel")  # replaces data/ whole, leaves no stage
    assert len(list((again["data"] / "rgb").iterdir())) == 2
    assert sorted(p.name for p in (tmp_path / "rel").iterdir()) == ["config_vMAP.json", "data"]
