"""The kilo_fields example: the analytic teacher, the occupancy grid and the routing of samples,
packed rendering against per-cell evaluation, distil → render → eval end to end, resuming an
interrupted run to the same fields, torchrun sharding, and bad input."""

from __future__ import annotations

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
pytest.importorskip("PIL")

import batchfield as bf
import kilo_fields.distil as distil_module
from kilo_fields.cli import main
from kilo_fields.distil import DistilConfig, load_fields
from kilo_fields.fields import FieldShape, RenderStats, make_cell, render_fields
from kilo_fields.grid import build_grid, route
from kilo_fields.teacher import AnalyticScene

ROOT = Path(__file__).resolve().parents[1]
#: a run of a few seconds: 4^3 grid, 120 distillation and 60 fine-tuning steps on 24^2 views
TINY = ["--grid", "4", "--distil-steps", "120", "--distil-points", "64", "--finetune-steps", "60",
        "--rays", "256", "--samples", "48", "--train-views", "6", "--size", "24",
        "--teacher-samples", "96", "--checkpoint-every", "10", "--no-progress"]  # fmt: skip


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("kilo") / "run"
    summary = main(["distil", "--out", str(out), *TINY])
    return out, summary


def test_the_analytic_teacher_is_solid_inside_empty_outside_and_view_dependent():
    scene = AnalyticScene()
    centre = torch.tensor([scene.primitives[1].centre])  # the sphere
    up = torch.tensor([[0.0, 0.0, 1.0]])
    sigma, _ = scene(centre, up)
    assert sigma.item() == pytest.approx(scene.sigma_max, rel=1e-6)
    sigma, _ = scene(torch.tensor([[0.0, -0.95, 0.0]]), up)  # above everything
    assert sigma.item() < 1e-6
    # on the sphere's surface the highlight moves with the view direction
    r = scene.primitives[1].size[0]
    top = centre + torch.tensor([[0.0, -r, 0.0]])
    dirs = torch.nn.functional.normalize(torch.tensor([[0.3, 1.0, 0.2], [-0.9, 1.0, -0.5]]), dim=-1)
    _, rgb = scene(top.expand(2, 3), dirs)
    assert (rgb[0] - rgb[1]).abs().max() > 0.05
    other = AnalyticScene(seed=5)
    assert [p.centre for p in other.primitives] != [p.centre for p in scene.primitives]


def test_samples_are_routed_to_the_field_of_their_own_cell():
    cg = build_grid(AnalyticScene(), grid=4, sub=2)
    g = torch.Generator().manual_seed(1)
    x = torch.rand(5000, 3, generator=g) * 2 - 1
    d = torch.nn.functional.normalize(torch.randn(5000, 3, generator=g), dim=-1)
    keep, xs, ds, slot = route(cg, x, d)
    assert torch.equal(xs, x[keep]) and torch.equal(ds, d[keep])
    half = cg.half
    centres = cg.centres()
    r = cg.resolution
    for p in range(x.shape[0]):  # the plain per-point reference
        v = [min(int((x[p, a] + 1) / 2 * r), r - 1) for a in range(3)]
        assert bool(cg.occupancy[v[0], v[1], v[2]]) == bool(keep[p])
    assert ((xs - centres[slot]).abs() <= half + 1e-6).all()
    assert cg.cells.numel() < 64 and len(set(slot.tolist())) <= cg.cells.numel()
    assert (cg.slot_of_cell[cg.cells] == torch.arange(cg.cells.numel())).all()
    assert (cg.slot_of_cell >= 0).sum() == cg.cells.numel()  # empty cells have no field


def test_packed_rendering_equals_each_cell_evaluated_alone():
    cg = build_grid(AnalyticScene(), grid=4, sub=2)
    shape = FieldShape()
    n = cg.cells.numel()
    bank = bf.ModelBank(lambda: make_cell(shape), capacity=n, seed=3)
    bank.add(n)
    g = torch.Generator().manual_seed(0)
    x = torch.rand(4000, 3, generator=g) * 2 - 1
    d = torch.nn.functional.normalize(torch.randn(4000, 3, generator=g), dim=-1)
    _, xs, ds, slot = route(cg, x, d)
    centres = cg.centres()
    raw, rgb = bank(xs, ds, model_ids=slot, centre=centres, scale=cg.half)
    for s in torch.unique(slot).tolist():
        mine = slot == s
        cell = bank.export(s)
        ref_raw, ref_rgb = cell(xs[mine], ds[mine], centre=centres[s], scale=cg.half)
        torch.testing.assert_close(raw[mine], ref_raw.reshape(-1, 1), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(rgb[mine], ref_rgb.reshape(-1, 3), rtol=1e-5, atol=1e-5)
    # and a rendered ray's gradient reaches exactly the fields its samples went to
    o = torch.tensor([[0.0, -2.5, 0.05]])
    ray = torch.nn.functional.normalize(torch.tensor([[0.02, 1.0, 0.01]]), dim=-1)
    stats = RenderStats()
    colour, depth = render_fields(bank, cg, centres, o, ray, 64, jitter=False, stats=stats)
    colour.sum().backward()
    assert stats.per_slot is not None
    reached = set(torch.nonzero(stats.per_slot).reshape(-1).tolist())
    assert reached and bank.step() == sorted(reached)
    assert torch.isfinite(depth).all()


def test_distil_render_and_eval_end_to_end(tiny_run):
    out, summary = tiny_run
    assert summary["grid"] == 4 and 0 < summary["fields"] < 64
    assert sum(r["cells"] for r in summary["distil"]) == summary["fields"]
    # (measured: 19.95 dB on the held-out views, 21.7 on the last fine-tuning rays)
    assert summary["finetune_psnr_last20"] > 18
    result = main(["eval", str(out), "--views", "2", "--size", "24"])
    assert result["psnr"] > 18 and result["ssim"] > 0.75
    assert result["cells"]["fields"] == summary["fields"] and result["cells"]["samples_kept"] > 0
    assert json.loads((out / "eval.json").read_text())["psnr"] == result["psnr"]
    assert "PSNR" in (out / "eval.md").read_text()
    written = main(["render", str(out), "--views", "2", "--size", "32", "--no-progress"])
    from PIL import Image

    names = sorted(p.name for p in written)
    assert names == [
        "view_000_depth.png",
        "view_000_rgb.png",
        "view_001_depth.png",
        "view_001_rgb.png",
    ]
    rgb = np.asarray(Image.open(out / "renders" / "view_000_rgb.png"))
    depth = np.asarray(Image.open(out / "renders" / "view_000_depth.png"))
    assert rgb.shape == (32, 32, 3) and depth.shape == (32, 32) and depth.dtype == np.uint16
    assert rgb.std() > 10  # (not a blank image)
    # the safetensors export holds every field's weights, the cells and the occupancy grid
    from safetensors.torch import load_file

    bank, cg, _, _ = load_fields(out)
    tensors = load_file(out / "fields.safetensors")
    assert torch.equal(tensors["cells"], cg.cells)
    assert torch.equal(tensors["occupancy"].bool(), cg.occupancy)
    for name, value in bank.select().items():
        assert torch.equal(tensors[f"fields.{name}"], value.detach()), name
    assert not list(out.glob("rank-*/distil.pt")) and not (out / "finetune.pt").exists()


def test_a_finished_folder_is_left_as_it_is(tiny_run):
    out, _summary = tiny_run
    before = (out / "fields.pt").stat().st_mtime_ns
    again = main(["distil", "--out", str(out), *TINY])
    assert again == json.loads((out / "summary.json").read_text())
    assert (out / "fields.pt").stat().st_mtime_ns == before


def test_an_interrupted_run_resumes_to_the_same_fields(tiny_run, tmp_path, monkeypatch):
    from safetensors.torch import load_file

    reference, _ = tiny_run
    out = tmp_path / "run"
    real_step = distil_module._distil_step

    def stop_in_distillation(teacher, cfg, bank, cg, mine, centres, step):
        if step == 25:
            raise KeyboardInterrupt
        return real_step(teacher, cfg, bank, cg, mine, centres, step)

    monkeypatch.setattr(distil_module, "_distil_step", stop_in_distillation)
    with pytest.raises(SystemExit) as stopped:
        main(["distil", "--out", str(out), *TINY])
    assert stopped.value.code == 130
    assert (out / "rank-0" / "distil.pt").exists() and not (out / "fields.pt").exists()
    monkeypatch.setattr(distil_module, "_distil_step", real_step)
    real_render, calls = distil_module.render_fields, []

    def stop_in_finetuning(*args, **kwargs):
        calls.append(1)
        if len(calls) == 36:
            raise KeyboardInterrupt
        return real_render(*args, **kwargs)

    monkeypatch.setattr(distil_module, "render_fields", stop_in_finetuning)
    with pytest.raises(SystemExit):
        main(["distil", "--out", str(out), *TINY])
    assert (out / "finetune.pt").exists() and not (out / "fields.pt").exists()
    monkeypatch.setattr(distil_module, "render_fields", real_render)
    main(["distil", "--out", str(out), *TINY])
    ours, theirs = (
        load_file(out / "fields.safetensors"),
        load_file(reference / "fields.safetensors"),
    )
    assert ours.keys() == theirs.keys()
    for name in ours:
        assert torch.equal(ours[name], theirs[name]), name


class Ball(torch.nn.Module):
    def forward(self, x: torch.Tensor, d: torch.Tensor):
        sigma = 40.0 * torch.sigmoid((0.5 - torch.linalg.vector_norm(x, dim=-1)) / 0.02)
        rgb = torch.sigmoid(3 * x) * (0.8 + 0.2 * d[:, :1])
        return sigma, rgb


def export(module: torch.nn.Module, path: Path) -> Path:
    """``module`` saved with ``torch.export`` (a dynamic number of points)."""
    points = torch.export.Dim("P")
    program = torch.export.export(
        module,
        (torch.rand(8, 3), torch.rand(8, 3)),
        dynamic_shapes={"x": {0: points}, "d": {0: points}},
    )
    torch.export.save(program, str(path))
    return path


def test_a_saved_teacher_is_distilled(tmp_path):
    path = export(Ball(), tmp_path / "ball.pt2")
    out = tmp_path / "run"
    short = [a if a not in ("120", "60") else "20" for a in TINY]
    summary = main(["distil", "--teacher", str(path), "--out", str(out), *short])
    assert 0 < summary["fields"] < 64  # (the ball's cells, not the corners)
    settings = json.loads((out / "settings.json").read_text())
    assert (
        settings["teacher"]["teacher"] == "torch.export"
        and len(settings["teacher"]["sha256"]) == 64
    )


def test_bad_input_is_one_line_and_exit_2(tmp_path, caplog):
    def refused(argv, words):
        caplog.clear()
        with pytest.raises(SystemExit) as err:
            main(argv)
        assert err.value.code == 2, argv
        for w in words:
            assert w in caplog.text, (argv, w, caplog.text)

    refused(
        ["distil", "--teacher", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "a")],
        ["nope.pt", "no such file"],
    )
    (tmp_path / "junk.pt").write_bytes(b"not torchscript")
    refused(
        ["distil", "--teacher", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "a")],
        ["junk.pt", "not read"],
    )
    (tmp_path / "junk.pt2").write_bytes(b"not a program")
    refused(
        ["distil", "--teacher", str(tmp_path / "junk.pt2"), "--out", str(tmp_path / "a")],
        ["junk.pt2", "torch.export"],
    )

    class WrongRgb(torch.nn.Module):
        def forward(self, x: torch.Tensor, d: torch.Tensor):
            return x[:, 0], x[:, :2]

    export(WrongRgb(), tmp_path / "wrong.pt2")
    refused(
        ["distil", "--teacher", str(tmp_path / "wrong.pt2"), "--out", str(tmp_path / "a")],
        ["wrong.pt2", "rgb has shape (8, 2)"],
    )
    for flag, value in (
        ("--grid", "0"),
        ("--distil-lr", "nan"),
        ("--threshold", "1.5"),
        ("--size", "4"),
    ):
        with pytest.raises(SystemExit) as err:
            main(["distil", "--out", str(tmp_path / "b"), flag, value])
        assert err.value.code == 2, flag
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    refused(["distil", "--out", str(foreign), *TINY], ["not a kilo-fields folder"])
    assert (foreign / "notes.txt").read_text() == "mine"
    refused(["render", str(tmp_path / "missing")], ["no settings.json"])
    refused(["eval", str(foreign)], ["no settings.json"])


def test_other_settings_in_the_same_folder_are_refused(tiny_run, caplog):
    out, _ = tiny_run
    argv = ["distil", "--out", str(out), *TINY]
    argv[argv.index("--grid") + 1] = "5"
    with pytest.raises(SystemExit) as err:
        main(argv)
    assert err.value.code == 2 and "grid 4 (this command: 5)" in caplog.text


@pytest.mark.slow
def test_torchrun_shards_the_cells_and_gives_the_same_fields(tiny_run, tmp_path):
    from safetensors.torch import load_file

    reference, summary = tiny_run
    env = {**os.environ, "PYTHONPATH": str(ROOT / "examples"), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2",
           "--master-port", "29531", "-m", "kilo_fields", "distil", "--out", str(tmp_path / "run"),
           *TINY]  # fmt: skip
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    sharded = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert sharded["processes"] == 2 and sharded["fields"] == summary["fields"]
    ranks = sorted(r["rank"] for r in sharded["distil"])
    assert ranks == [0, 1] and sum(r["cells"] for r in sharded["distil"]) == summary["fields"]
    ours, theirs = (
        load_file(tmp_path / "run" / "fields.safetensors"),
        load_file(reference / "fields.safetensors"),
    )
    for name in ours:  # a cell's fields do not depend on the number of processes
        torch.testing.assert_close(ours[name], theirs[name], rtol=1e-4, atol=1e-5, msg=name)


@pytest.mark.slow
def test_the_benchmark_runs_and_its_implementations_agree(tmp_path):
    out = tmp_path / "bench.json"
    subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "kilo_fields.py"), "--quick", "--out", str(out)],
        check=True,
        capture_output=True,
        text=True,
        timeout=600,
    )
    rows = json.loads(out.read_text())["rows"]
    assert [(r["G"], r["phase"]) for r in rows] == [(4, "training"), (4, "rendering")]
    for row in rows:  # the same function, and the same weights after a step
        assert row["max render difference (first step, same weights)"] < 1e-5
        assert row["max weight difference after one step"] < 1e-5
        assert row["samples kept"] < row["samples drawn"]  # (empty space was skipped)
        for name in ("bank, packed", "torch.func, padded", "loop"):
            assert row[f"{name} [ms]"] > 0 and 0 < row[f"{name}: share of roofline"] < 1


def test_the_merge_refuses_a_cell_missing_unfinished_or_distilled_twice(tmp_path):
    cfg = DistilConfig(grid=4, distil_steps=2, distil_points=8)
    cg = build_grid(AnalyticScene(), grid=4)
    cells = cg.cells
    half = cells.numel() // 2

    def rank_folder(rank: int, mine: torch.Tensor, done: bool) -> None:
        bank = distil_module._new_bank(cfg, mine.numel(), cfg.distil_lr)
        bank.add(mine.numel())
        (tmp_path / f"rank-{rank}").mkdir(exist_ok=True)
        distil_module._save(bank, tmp_path / f"rank-{rank}" / "distil.pt", mine, 2, [], done=done)

    rank_folder(0, cells[:half], done=True)
    with pytest.raises(ValueError, match="occupied cells were not distilled"):
        distil_module._merge(cfg, tmp_path, cg, 2)
    rank_folder(1, cells[half:], done=False)
    with pytest.raises(ValueError, match="did not finish"):
        distil_module._merge(cfg, tmp_path, cg, 2)
    rank_folder(1, cells[half - 1 :], done=True)
    with pytest.raises(ValueError, match=f"cell {int(cells[half - 1])} was distilled twice"):
        distil_module._merge(cfg, tmp_path, cg, 2)
    rank_folder(1, cells[half:], done=True)
    merged = distil_module._merge(cfg, tmp_path, cg, 2)
    assert merged.num_live == cells.numel()
