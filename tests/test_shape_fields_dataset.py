"""An honest weight dataset: the ``hyperdiffusion`` recipe against an
independent plain-torch rebuild of MLP3D and its overfitting loop, rows decoded from the manifest
alone, weights that depend on a shape and the seed only (1 and 2 processes give the same
dataset), ``--first-weights`` on any number of ranks, restarts that refuse other settings and
never refit or duplicate a shape."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from torch import nn

pytest.importorskip("safetensors")
pytest.importorskip("tyro")

import batchfield as bf
from shape_fields import fit as fit_module
from shape_fields.cli import main
from shape_fields.dataset import load_dataset
from shape_fields.fit import FitConfig
from shape_fields.recipes import Plateau, field_view
from shape_fields.shapes import ProceduralShapes

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--points", "3000", "--batch", "512", "--max-steps", "120", "--slots", "3",
         "--checkpoint-every", "20", "--no-progress"]  # fmt: skip
HD_SMALL = ["--field", "hyperdiffusion", "--points", "4096", "--max-epochs", "30", "--slots", "2",
            "--no-progress"]  # fmt: skip


class PlainMLP3D(nn.Module):
    """MLP3D as HyperDiffusion describes it, written from the manifest's ``decoder`` entry only:
    ``[x, sin(2^l x), cos(2^l x)]`` then ReLU layers and one logit."""

    def __init__(self, decoder: dict) -> None:
        super().__init__()
        enc = decoder["encoding"]
        self.freqs = torch.tensor(enc["frequencies"])
        assert enc["include_input"] and enc["base"] == 1.0
        self.layers = nn.ModuleList(nn.Linear(i, o) for i, o in decoder["layers"])

    def forward(self, x):
        parts = [x]
        for f in self.freqs:
            parts += [torch.sin(x * f), torch.cos(x * f)]
        h = torch.cat(parts, -1)
        for layer in self.layers[:-1]:
            h = torch.relu(layer(h))
        return self.layers[-1](h)

    def load_row(self, row: torch.Tensor, manifest: dict) -> "PlainMLP3D":
        keys = manifest["decoder"]["mlp3d"]["state_dict_keys"]
        state, offset = {}, 0
        for key, (_, shape) in zip(keys, manifest["architecture"]):
            n = math.prod(shape)
            state[key] = row[offset : offset + n].reshape(shape)
            offset += n
        assert offset == row.numel()
        self.load_state_dict(state)
        return self


def _torchrun(out, *argv, port):
    env = {**os.environ, "PYTHONPATH": str(ROOT / "examples")}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2",
           "--master-port", str(port), "-m", "shape_fields", "fit", "--out", str(out), *argv]  # fmt: skip
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)


def test_plateau_is_reduce_lr_on_plateau_and_hyperdiffusions_early_stop():
    """The schedule against torch's own ReduceLROnPlateau driven as HyperDiffusion's loop drives
    it, on loss curves that improve, stall, and stall long enough to stop."""
    g = torch.Generator().manual_seed(3)
    for trial in range(20):
        n = 400
        losses = torch.cumsum(torch.rand(n, generator=g) - (0.3 + 0.4 * trial / 20), 0)
        losses = (10 + losses.clamp(min=-5)).tolist()  # falls, then flat at the floor: stops
        param = nn.Parameter(torch.zeros(1))
        opt = torch.optim.Adam([param], lr=1e-2)
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
            opt, patience=10, factor=0.8, threshold=0, min_lr=1e-5
        )
        ours = Plateau(1e-2)
        best, bad = math.inf, 0
        for epoch, loss in enumerate(losses):
            sched.step(loss)
            opt.param_groups[0]["lr"] = max(opt.param_groups[0]["lr"], 1e-5)
            if best > loss:
                best, bad = loss, 0
            else:
                bad += 1
            stop = ours.epoch_end(loss)
            assert ours.lr == opt.param_groups[0]["lr"], (trial, epoch)
            assert stop == (bad == 50), (trial, epoch)
            if stop:
                break


def test_hyperdiffusion_rows_decode_with_an_independent_mlp3d(tmp_path):
    main(["fit", "--shapes", "3", "--out", str(tmp_path), *HD_SMALL])
    rows, manifest = load_dataset(tmp_path)
    dec = manifest["decoder"]
    assert dec["box"] == [-0.5, 0.5] and dec["encoding"]["frequencies"] == [1.0, 2.0, 4.0, 8.0]
    assert manifest["parameters_per_shape"] == 36_737  # HyperDiffusion's 3 x 128 MLP3D
    shapes = ProceduralShapes(3)
    g = torch.Generator().manual_seed(0)
    for row, record in zip(rows, manifest["shapes"]):
        plain = PlainMLP3D(dec).load_row(row, manifest)
        norm = record["normalisation"]
        source = torch.rand(40_000, 3, generator=g) * 2 - 1  # the procedural shape's own box
        x = (source - torch.tensor(norm["centre"])) / norm["scale"]  # the field's box
        assert x.abs().max() > 0.5  # (the shape's box reaches beyond the field's)
        x = x[(x.abs() <= 0.5).all(-1)].float()
        with torch.no_grad():
            logits = plain(x).squeeze(-1)
        inside = shapes[record["index"]].occupancy(
            x.double() * norm["scale"] + torch.tensor(norm["centre"])
        )
        iou = fit_module.occupancy_iou(logits > 0, inside)
        assert iou > 0.75, (record["id"], iou)  # a row means the shape it claims to
        # the bank's own field agrees with the independent decoder
        cfg = FitConfig(**manifest["config"])
        from shape_fields.dataset import field_from_row

        ours = field_from_row(row, manifest["architecture"], lambda c=cfg: fit_module.make_field(c))
        with torch.no_grad():
            torch.testing.assert_close(ours(x).squeeze(-1), logits, atol=2e-5, rtol=1e-5)


def test_hyperdiffusion_training_is_a_plain_torch_adam_loop(tmp_path):
    """One shape fitted by the bank equals HyperDiffusion's loop rebuilt in plain torch: the same
    initial weights, pool and batches; Adam 1e-2; summed BCE; the plateau schedule per epoch."""
    main(["fit", "--shapes", "1", "--out", str(tmp_path), *HD_SMALL[:-3], "--max-epochs", "6",
          "--slots", "1", "--no-progress"])  # fmt: skip
    rows, manifest = load_dataset(tmp_path)
    cfg = FitConfig(**manifest["config"])
    view = field_view(ProceduralShapes(1)[0], "hyperdiffusion")
    pool_x, pool_y = fit_module.shape_pool(view, cfg)
    assert pool_x.shape == (8192, 3) and pool_x.abs().max() <= 0.5 + 0.05  # 4096 + 4096 points
    plain = PlainMLP3D(manifest["decoder"])
    init = dict(fit_module.initial_field(cfg, 0).named_parameters())
    keys = manifest["decoder"]["mlp3d"]["state_dict_keys"]
    plain.load_state_dict(
        {k: init[name].detach() for k, (name, _) in zip(keys, manifest["architecture"])}
    )
    opt = torch.optim.Adam(plain.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
        opt, patience=10, factor=0.8, threshold=0, min_lr=1e-5
    )
    batches = torch.Generator().manual_seed(fit_module._shape_seed(cfg, 0, 1))
    steps = 0
    for _epoch in range(6):
        total = 0.0
        for _ in range(8192 // 2048):
            pick = torch.randint(8192, (2048,), generator=batches)
            loss = F.binary_cross_entropy_with_logits(
                plain(pool_x[pick]).squeeze(-1), pool_y[pick], reduction="none"
            ).sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item()
            steps += 1
        sched.step(total / 4)
    assert manifest["shapes"][0]["metrics"]["steps"] == steps == 24
    expected = torch.cat([p.detach().reshape(-1) for p in plain.parameters()])
    # float32 in two implementations (the engine's products vs torch's): equal to rounding
    torch.testing.assert_close(rows[0], expected, atol=2e-4, rtol=1e-3)
    with torch.no_grad():
        x = torch.rand(20_000, 3) - 0.5
        ours = PlainMLP3D(manifest["decoder"]).load_row(rows[0], manifest)(x) > 0
        assert (ours == (plain(x) > 0)).float().mean() > 0.999


@pytest.mark.slow
def test_one_and_two_processes_give_the_same_dataset(tmp_path):
    main(["fit", "--shapes", "6", "--out", str(tmp_path / "one"), *SMALL])
    done = _torchrun(tmp_path / "two", "--shapes", "6", *SMALL, port=29541)
    assert done.returncode == 0, done.stderr[-3000:]
    a, ma = load_dataset(tmp_path / "one")
    b, mb = load_dataset(tmp_path / "two")
    assert (
        [r["index"] for r in ma["shapes"]] == [r["index"] for r in mb["shapes"]] == list(range(6))
    )
    assert torch.equal(a, b)  # bit for bit: a shape's weights are a function of it and the seed
    assert [r["metrics"] for r in ma["shapes"]] == [r["metrics"] for r in mb["shapes"]]
    # slots do not change the weights either
    main(["fit", "--shapes", "6", "--out", str(tmp_path / "wide"), *SMALL, "--slots", "6"])
    assert torch.equal(load_dataset(tmp_path / "wide")[0], a)


@pytest.mark.slow
def test_first_weights_anchors_every_shape_on_shape_0_on_two_ranks(tmp_path):
    """With a vanishing learning rate every shape's weights stay where they started: on shape 0's
    fitted weights, on both ranks, from the first slot on."""
    plain = ["--shapes", "5", *SMALL, "--max-steps", "2", "--lr", "1e-12"]
    argv = [*plain, "--first-weights"]
    done = _torchrun(tmp_path / "two", *argv, port=29543)
    assert done.returncode == 0, done.stderr[-3000:]
    rows, manifest = load_dataset(tmp_path / "two")
    assert {r["shard"].split("/")[0] for r in manifest["shapes"]} == {"rank-0", "rank-1"}
    for k in range(1, 5):
        torch.testing.assert_close(rows[k], rows[0], atol=1e-9, rtol=0)
    main(["fit", "--out", str(tmp_path / "free"), *plain])
    free = load_dataset(tmp_path / "free")[0]
    assert (free[1] - free[0]).abs().max() > 1e-2  # without the option: each its own start
    main(["fit", "--out", str(tmp_path / "one"), *argv])
    assert torch.equal(load_dataset(tmp_path / "one")[0], rows)  # and any number of ranks


@pytest.mark.parametrize(
    "change, named",
    [
        (["--shape-seed", "1"], "seed 0 (this command: 1)"),
        (["--hidden", "64"], "hidden 128 (this command: 64)"),
        (["--field", "hyperdiffusion", "--max-epochs", "2"], "field 'batchfield'"),
        (["--shapes", "5"], "count 4 (this command: 5)"),
    ],
)
def test_a_restart_refuses_other_settings_naming_them(tmp_path, change, named, caplog):
    main(["fit", "--shapes", "4", "--out", str(tmp_path), *SMALL])
    before = (tmp_path / "manifest.json").read_bytes()
    argv = ["fit", "--shapes", "4", "--out", str(tmp_path), *SMALL, *change]
    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == 2
    assert named in caplog.text and "rank-0/manifest.json" in caplog.text
    assert (tmp_path / "manifest.json").read_bytes() == before


def test_a_restart_refuses_a_mesh_folder_over_procedural_shapes(tmp_path, caplog):
    trimesh = pytest.importorskip("trimesh")
    main(["fit", "--shapes", "2", "--out", str(tmp_path / "out"), *SMALL])
    folder = tmp_path / "meshes"
    folder.mkdir()
    trimesh.creation.icosphere(subdivisions=1).export(folder / "ball.ply")
    with pytest.raises(SystemExit):
        main(["fit", str(folder), "--out", str(tmp_path / "out"), *SMALL])
    assert "shape_set.kind 'procedural' (this command: 'meshes')" in caplog.text


def test_fit_never_replaces_a_manifest_it_did_not_write(tmp_path, caplog):
    (tmp_path / "manifest.json").write_text('{"mine": true}')
    with pytest.raises(SystemExit):
        main(["fit", "--shapes", "2", "--out", str(tmp_path), *SMALL])
    assert "was not written by shape-fields fit" in caplog.text
    assert (tmp_path / "manifest.json").read_text() == '{"mine": true}'


@pytest.mark.slow
def test_two_ranks_over_a_finished_one_process_folder_refit_nothing(tmp_path):
    main(["fit", "--shapes", "4", "--out", str(tmp_path), *SMALL])
    rows, before = load_dataset(tmp_path)
    done = _torchrun(tmp_path, "--shapes", "4", *SMALL, port=29545)
    assert done.returncode == 0, done.stderr[-3000:]
    again, after = load_dataset(tmp_path)
    assert [r["index"] for r in after["shapes"]] == [0, 1, 2, 3]  # each once
    assert after["shapes"] == before["shapes"] and torch.equal(again, rows)
    assert json.loads((tmp_path / "rank-1" / "timing.json").read_text())["fitted"] == 0
    assert not list((tmp_path / "rank-1").glob("shard-*"))


def test_a_crash_just_before_the_checkpoint_duplicates_nothing(tmp_path, monkeypatch):
    """Shapes are flushed to the dataset, then the process dies before ``state.pt`` (which still
    lists them in flight) is written: the restart drops them from its slots."""
    real = bf.save_state
    rank_manifest = tmp_path / "rank-0" / "manifest.json"
    died = []

    def die_once_shapes_are_written(state, path):
        if not died and rank_manifest.exists() and json.loads(rank_manifest.read_text())["shapes"]:
            died.append(path)
            raise KeyboardInterrupt
        return real(state, path)

    monkeypatch.setattr(fit_module.bf, "save_state", die_once_shapes_are_written)
    rest = [*SMALL[:-3], "--max-steps", "30", "--checkpoint-every", "20", "--no-progress"]
    argv = ["fit", "--shapes", "7", "--out", str(tmp_path), *rest]
    with pytest.raises(SystemExit):
        main(argv)
    state = bf.load_state(tmp_path / "rank-0" / "state.pt")
    listed = {r["index"] for r in json.loads(rank_manifest.read_text())["shapes"]}
    assert listed & {v["index"] for v in state["live"].values()}  # the crash window was hit
    monkeypatch.setattr(fit_module.bf, "save_state", real)
    main(argv)
    rows, manifest = load_dataset(tmp_path)
    assert [r["index"] for r in manifest["shapes"]] == list(range(7))
    main(["fit", "--shapes", "7", "--out", str(tmp_path / "clean"), *rest])
    assert torch.equal(load_dataset(tmp_path / "clean")[0], rows)  # as a run without the crash


def test_timing_counts_fitting_apart_from_the_build_and_the_points(tmp_path):
    main(["fit", "--shapes", "2", "--out", str(tmp_path), *SMALL])
    timing = json.loads((tmp_path / "rank-0" / "timing.json").read_text())
    assert {
        "seconds",
        "build_seconds",
        "points_seconds",
        "held_out_seconds",
        "wall_seconds",
    } <= set(timing)
    assert (
        timing["seconds"] + timing["build_seconds"] + timing["points_seconds"]
        <= timing["wall_seconds"]
    )
    assert timing["points_seconds"] > 0 and timing["held_out_seconds"] > 0
