"""The vMAP mapping loop end to end on the tiny synthetic scene (a few frames, few steps)."""

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import batchfield as bf

pytest.importorskip("PIL")
pytest.importorskip("skimage")
pytest.importorskip("tyro")


import vmap_slam.sources as sources
from vmap_slam.association import AssociationReport
from vmap_slam.cli import main
from vmap_slam.config import VMapConfig
from vmap_slam.data import Realism, ReplicaReader, generate
from vmap_slam.fields import FieldGroup, Recompose, field_frames
from vmap_slam.mapper import Mapper
from vmap_slam.recompose import load_edit
from vmap_slam.resume import load_run


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return generate("tiny", seed=0, out=tmp_path_factory.mktemp("tiny"))


@pytest.fixture(scope="module")
def tiny_run(tiny, tmp_path_factory):
    """One CLI run on the tiny scene (20 frames, 8 steps each), shared by the output tests."""
    out = tmp_path_factory.mktemp("run")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sources, "generate", lambda preset, seed, realism=None: tiny)
        summary = main(
            [
                "run",
                "--data.preset",
                "tiny",
                "--iters-per-frame",
                "8",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
    return out, summary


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
        row = mapper.add_frame(f)
        assert mapper.objects_bank.num_live == len(mapper.objects)
        assert row["objects"] == len(mapper.objects) and np.isfinite(row["loss"])
    assert set(mapper.objects) == seen
    for obj in mapper.objects.values():
        assert (2 * obj.box.half >= 0.1 - 1e-9).all(), "each box extent is at least 10 cm"
        assert obj.box.contains(obj.bounds.points, 1e-9).all()
        kfs = mapper.keyframes(obj.instance)
        assert 1 <= len(kfs) <= 3 and kfs == sorted(kfs)
        # the final refinement draws from every keyframe (and the live frame), not a window
        (every,) = mapper._windows([obj.instance], every_keyframe=True)
        assert every == list(dict.fromkeys([*kfs, mapper.live_frame]))
    assert mapper.frames_seen == 10
    # one shared store, each frame once, holding only what a keyframe list or the live slot uses
    referenced = {mapper.live_frame, *mapper.keyframes(0)}.union(
        *(mapper.keyframes(o.instance) for o in mapper.objects.values())
    )
    assert set(mapper.frames) == referenced
    assert len(mapper.store) == len(referenced) <= mapper.store.capacity
    assert mapper.steps == 20
    done = mapper.refine(3)
    assert done["steps"] == 3 and mapper.steps == 23 and mapper.refined


def test_a_frame_showing_new_surface_becomes_the_objects_keyframe(tiny):
    """With ``object_keyframe_new_surface`` a frame is also an object's keyframe where at least
    that share of its voxels is surface the object's keyframes did not observe, and only there
    (checked against a coverage rebuilt from the keyframes themselves)."""
    from vmap_slam.keyframes import SurfaceCoverage

    reader = ReplicaReader(tiny)
    share = 0.2
    cfg = VMapConfig(iters_per_frame=0, object_keyframe_new_surface=share, keyframe_buffer=20)
    mapper, periodic = Mapper(cfg), Mapper(VMapConfig(iters_per_frame=0, keyframe_buffer=20))
    check = SurfaceCoverage()
    for k in range(len(reader)):
        frame = reader[k]
        before = {o: mapper.keyframes(o) for o in mapper.objects}
        mapper.add_frame(frame)
        periodic.add_frame(frame)
        world = bf.rays.transform_points(frame.pose, mapper_points(frame))
        for o in mapper.objects:
            mask = (frame.instance == o) & (frame.depth > 0)
            if mask.sum() < cfg.min_points:
                continue
            new = check.new_share(o, world[mask])
            added = mapper.keyframes(o)[-1:] == [k] and k not in before.get(o, [])
            old = before.get(o, [])
            due = not old or k - old[-1] >= cfg.object_keyframe_every
            assert added == (due or new >= share), (k, o, new)
            if added:
                check.add(o, world[mask])
    extra = sum(len(mapper.keyframes(o)) - len(periodic.keyframes(o)) for o in mapper.objects)
    assert extra > 0  # the tiny scene's camera shows new sides of its objects
    state = mapper.state_dict()
    again = Mapper(cfg)
    again.load_state_dict(state)
    assert again.coverage.covered.keys() == mapper.coverage.covered.keys()
    assert all(
        np.array_equal(again.coverage.covered[o], v) for o, v in mapper.coverage.covered.items()
    )


def mapper_points(frame) -> np.ndarray:
    """The frame's camera-frame points ``[H, W, 3]`` (z-depth along each pixel's ray)."""
    cam = frame.camera
    v, u = torch.meshgrid(torch.arange(cam.height), torch.arange(cam.width), indexing="ij")
    pinhole = torch.tensor([cam.fx, cam.fy, cam.cx, cam.cy], dtype=torch.float64)
    dirs = bf.rays.pinhole_directions(pinhole, u, v).numpy()
    return dirs * frame.depth.astype(np.float64)[..., None]


@pytest.mark.parametrize("normalisation", ["anchored", "sized", "grow", "box"])
def test_field_frames_follow_the_normalisation_policy(tiny, normalisation):
    """Anchored frames never move once set; "sized" frames keep their centre and follow the
    box's size, never shrinking; "grow" frames move only when the box leaves them; "box" frames
    are the current box's; the batched call is given each object's own frame."""
    reader = ReplicaReader(tiny)
    mapper = Mapper(
        VMapConfig(
            iters_per_frame=1, normalisation=normalisation, background_normalisation=normalisation
        )
    )
    first: dict[int, tuple[np.ndarray, float]] = {}
    for i in range(12):
        mapper.add_frame(reader[i])
        for o in mapper.objects.values():
            first.setdefault(o.instance, (o.centre.copy(), o.scale))
            c0, s0 = first[o.instance]
            box = o.box
            if normalisation == "anchored":
                assert np.array_equal(o.centre, c0) and o.scale == mapper.cfg.object_scale
            elif normalisation == "box":
                assert np.array_equal(o.centre, box.centre)
                assert o.scale == pytest.approx(box.half.max() * mapper.cfg.box_margin)
            elif normalisation == "sized":
                cfg = mapper.cfg
                reach = np.abs(box.corners() - c0).max() * cfg.box_margin
                assert np.array_equal(o.centre, c0) and s0 <= o.scale <= cfg.object_scale
                assert o.scale >= min(cfg.object_scale, cfg.frame_size_factor * reach) - 1e-12
            else:  # the box lies inside the frame, which is kept while it does
                assert (np.abs(box.corners() - o.centre) <= o.scale + 1e-12).all()
                if (np.abs(box.corners() - c0) <= s0).all():
                    assert np.array_equal(o.centre, c0) and o.scale == s0
    bg = mapper.background
    if normalisation == "anchored":
        assert bg.scale == mapper.cfg.background_scale
    elif normalisation == "box":
        assert bg.scale == pytest.approx(bg.box.half.max() * mapper.cfg.box_margin)
    # the default: objects' frames sized, the background's frame its box's
    default = Mapper(VMapConfig(iters_per_frame=0))
    assert default.cfg.normalisation == "sized" and default.cfg.free_space == "box"
    for i in range(3):
        default.add_frame(reader[i])
    cfg = default.cfg
    for o in default.objects.values():
        reach = np.abs(o.box.corners() - o.centre).max() * cfg.box_margin
        target = min(cfg.object_scale, cfg.frame_size_factor * reach)
        assert target - 1e-9 <= o.scale <= cfg.object_scale
    assert default.background.scale == pytest.approx(
        default.background.box.half.max() * default.cfg.box_margin
    )
    centre, scale = field_frames(list(mapper.objects.values()), mapper.device)
    assert centre.shape == (len(mapper.objects), 3) and scale.shape == (len(mapper.objects), 1)


def test_sized_frames_grow_without_moving_the_field(tiny):
    """A "sized" frame that grows re-expresses its field (``rescale_inputs_``): with no training,
    every field — objects and background — gives the same occupancy and colour at the same world
    points before and after its frame grew."""
    reader = ReplicaReader(tiny)
    cfg = VMapConfig(
        iters_per_frame=0, normalisation="sized", background_normalisation="sized", object_scale=3.0
    )
    mapper = Mapper(cfg)
    probes: dict[int, tuple] = {}
    grown = set()
    gen = torch.Generator().manual_seed(0)
    for i in range(12):
        mapper.add_frame(reader[i])
        for group in mapper.query_groups():
            out = mapper.field_fn(group)
            for row, o in enumerate(group.members):
                if o.instance not in probes:  # world points around the first box
                    box = o.box
                    pts = torch.rand(64, 3, generator=gen, dtype=torch.float64) * 2 - 1
                    pts = pts.numpy() * box.half * 1.5 + box.centre
                    probes[o.instance] = (torch.tensor(pts, dtype=torch.float32), o.scale, None)
                pts, s0, ref = probes[o.instance]
                logit, rgb = out(pts.expand(len(group.members), -1, -1).contiguous())
                now = (logit[row], rgb[row])
                if ref is None:
                    probes[o.instance] = (pts, s0, now)
                    continue
                torch.testing.assert_close(now[0], ref[0], rtol=1e-4, atol=2e-4)
                torch.testing.assert_close(now[1], ref[1], rtol=1e-4, atol=2e-4)
                if o.scale > s0:
                    grown.add(o.instance)
    assert len(grown) >= 2, "the tiny scene's boxes grow: some frames must have grown too"


def test_box_free_space_samples_stay_in_the_box(tiny):
    """With ``free_space="box"`` an object ray's samples lie where it crosses the object's box
    (from the entry, less the surface samples' reach, to the exit or just past the surface);
    rays that miss the box or see an occluder in front of it keep the camera → surface span."""
    reader = ReplicaReader(tiny)
    cfg = VMapConfig(iters_per_frame=0, free_space="box", object_stratified=3)
    mapper = Mapper(cfg)
    for i in range(6):
        mapper.add_frame(reader[i])
    group = next(g for g in mapper.training_groups() if g.bank is mapper.objects_bank)
    group, batch, t = mapper._sample(group)
    pose = torch.tensor(np.stack([o.box.matrix() for o in group.members]), dtype=torch.float32)
    half = torch.tensor(np.stack([o.box.half for o in group.members]), dtype=torch.float32)
    entry, exit_, hit = bf.rays.ray_obb_intersect(batch.origins, batch.dirs, pose, half * 1.05)
    valid = batch.depth > cfg.min_depth
    used = hit & ~(valid & (batch.depth + cfg.other_eps < entry))
    assert used.float().mean() > 0.5, "most rays of an object's 2-D box cross its 3-D box"
    tol = 1e-4
    assert (t[used] >= (entry[used] - cfg.surface_eps).clamp_min(0).unsqueeze(-1) - tol).all()
    free = t[..., : cfg.object_stratified]  # the free-space samples come first
    assert (free[used] <= exit_[used].unsqueeze(-1) + tol).all()
    end = torch.where(valid, batch.depth + cfg.surface_eps, exit_)
    assert (t[used] <= torch.maximum(end, exit_)[used].unsqueeze(-1) + tol).all()
    # the released sampling spreads the free-space samples from the camera on
    ray = Mapper(dataclasses.replace(cfg, free_space="ray"))
    for i in range(6):
        ray.add_frame(reader[i])
    rgroup = next(g for g in ray.training_groups() if g.bank is ray.objects_bank)
    _, rbatch, rt = ray._sample(rgroup)
    r_entry, _, r_hit = bf.rays.ray_obb_intersect(rbatch.origins, rbatch.dirs, pose, half * 1.05)
    outside = (rt[..., 0] < r_entry - cfg.surface_eps - tol) & r_hit
    assert outside.float().mean() > 0.2


@pytest.mark.slow
def test_cli_run_writes_every_output(tiny_run):
    out, summary = tiny_run
    assert summary["objects"] >= 2 and summary["steps"] == 20 * 8
    assert summary["params_per_object"] == 11_363 and summary["bytes_per_object"] == 4 * 11_363
    assert json.loads((out / "summary.json").read_text())["objects"] == summary["objects"]
    for name in (
        "config.json",
        "boxes.json",
        "timings.csv",
        "checkpoint.pt",
        "objects.pt",
        "background.pt",
        "meshes/combined.ply",
        "meshes/background.ply",
        "renders/view_00000.png",
        "renders/view_00019.npz",
    ):
        assert (out / name).exists(), name
    meshes = list((out / "meshes").glob("object_*.ply"))
    assert len(meshes) >= 0.75 * summary["objects"], "most objects have a non-empty mesh"
    # a short run, but the shapes are in place (loose bounds)
    assert summary["object_completion_ratio_5cm"] > 0.5
    assert summary["object_accuracy"] < 0.1
    rows = (out / "timings.csv").read_text().splitlines()
    assert rows[0].split(",") == [
        "frame",
        "objects",
        "data_s",
        "tracking_s",
        "association_s",
        "bounds_s",
        "sampling_s",
        "training_s",
        "forward_s",
        "backward_s",
        "optimiser_s",
        "total_s",
        "loss",
        "skipped",
    ]
    assert len(rows) == 21
    assert summary["skipped_objects"] == {}
    assert not (out / ".vmap-partial").exists()  # the staged outputs were all moved into place
    boxes = json.loads((out / "boxes.json").read_text())
    assert len(boxes) == summary["objects"]
    for box in boxes.values():
        r = np.asarray(box["rotation"])
        assert box["kind"] == "obb" and np.allclose(r @ r.T, np.eye(3), atol=1e-9)
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["iters_per_frame"] == 8 and "batchfield" in config
    # the fields ran in the fused CPU kernel exactly when it is available here
    assert config["fused_kernel"]["used"] is (bf.fused.fused_kernel() is not None)


def test_mesh_and_render_subcommands(tiny_run, tmp_path):
    out, summary = tiny_run
    (tmp_path / "edit.json").write_text(json.dumps({"1": "remove"}))
    counts = main(
        [
            "mesh",
            str(out),
            "--out",
            str(tmp_path / "m"),
            "--transforms",
            str(tmp_path / "edit.json"),
        ]
    )
    assert 1 not in counts and len(counts) == summary["objects"] - 1
    assert (tmp_path / "m" / "combined.ply").exists()
    # a larger mesh box and cavities closed with the background: the same objects, each mesh
    # within its scaled box
    args = ["--out", str(tmp_path / "m2"), "--box-scale", "1.3", "--cavities", "fill-scene"]
    counts2 = main(["mesh", str(out), *args])
    assert set(counts2) == set(counts) | {1}
    boxes = json.loads((out / "boxes.json").read_text())
    for i in counts2:
        if counts2[i]:
            v = bf.mesh.Mesh.read_ply(tmp_path / "m2" / f"object_{i}.ply").vertices
            b = boxes[str(i)]
            local = (v - np.asarray(b["centre"])) @ np.asarray(b["rotation"])
            assert (np.abs(local) <= 1.3 * np.asarray(b["half_extents"]) + 1e-4).all()
    written = main(["render", str(out), "--frames", "3", "--out", str(tmp_path / "r")])
    assert [p.name for p in written] == ["frame_00003.png"] and written[0].exists()
    pose = tmp_path / "pose.txt"
    np.savetxt(
        pose, ReplicaReader(json.loads((out / "config.json").read_text())["run"]["root"])[5].pose
    )
    (written,) = main(
        ["render", str(out), "--pose", str(pose), "--scale", "0.5", "--out", str(tmp_path / "p")]
    )
    from PIL import Image

    assert Image.open(written).size == (3 * 32, 24)  # three panels of the half-size camera
    # bad input: clear errors that name what is wrong, no traceback from deep inside
    (tmp_path / "bad.json").write_text(json.dumps({"999": "remove"}))
    with pytest.raises(SystemExit):
        main(["render", str(out), "--transforms", str(tmp_path / "bad.json")])
    with pytest.raises(SystemExit):
        main(["mesh", str(tmp_path / "not_a_run")])
    with pytest.raises(SystemExit):
        main(["render", str(out), "--frames", "500"])


def test_recomposition_removes_and_moves_objects(tiny_run):
    out, _ = tiny_run
    mapper, run = load_run(out, torch.device("cpu"))
    reader = ReplicaReader(run["root"])
    camera = reader.camera.scaled(2.0)
    frame = reader[6]
    base = mapper.render_view(frame.pose, camera)
    ids, counts = np.unique(base["instance"][base["instance"] > 0], return_counts=True)
    target = int(ids[counts.argmax()])  # the most visible object
    mask = base["instance"] == target
    removed = mapper.render_view(frame.pose, camera, edit=Recompose(remove={target}))
    assert not (removed["instance"] == target).any()
    # its pixels now show what was behind it: farther away
    assert np.median(removed["depth"][mask] - base["depth"][mask]) > 0.05
    # move it 0.25 m along the camera's x axis: its mask moves right by ≈ fx · 0.25 / z pixels
    shift = np.eye(4)
    shift[:3, 3] = frame.pose[:3, 0] * 0.25
    moved = mapper.render_view(frame.pose, camera, edit=Recompose(move={target: shift}))
    after = moved["instance"] == target
    assert after.sum() > 0.5 * mask.sum()
    z = np.median(base["depth"][mask])
    expected = camera.fx * 0.25 / z
    got = np.nonzero(after)[1].mean() - np.nonzero(mask)[1].mean()
    assert abs(got - expected) < 0.35 * expected + 1.0, (got, expected)
    # edits are checked
    with pytest.raises(KeyError, match="no such objects"):
        mapper.render_view(frame.pose, camera, edit=Recompose(remove={999}))
    with pytest.raises(ValueError, match="rigid"):
        mapper.render_view(frame.pose, camera, edit=Recompose(move={target: 2 * np.eye(4)}))
    # the JSON form: rotation about the box centre and a shift
    path = out / "edit_test.json"
    path.write_text(
        json.dumps({str(target): {"rotation_deg": [0, 0, 90], "translation": [0.1, 0, 0]}})
    )
    edit = load_edit(path, mapper)
    m = edit.move[target]
    c = mapper.objects[target].box.centre
    assert np.allclose(m[:3, :3] @ c + m[:3, 3], c + np.array([0.1, 0, 0]))
    assert np.allclose(m[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)


def test_meshes_lose_only_faces_the_kept_frames_see_through(tiny_run, tmp_path):
    out, _ = tiny_run
    mapper, _ = load_run(out, torch.device("cpu"))
    mapper.cfg = dataclasses.replace(mapper.cfg, mesh_keep_near=0.0, mesh_free_space=0.0)
    full = mapper.meshes()
    margin = 0.03
    mapper.cfg = dataclasses.replace(mapper.cfg, mesh_free_space=margin)
    carved = mapper.meshes()
    depths, poses, intrinsics = mapper._kept_views()
    assert len(depths) == len(mapper.store.rows) > 1
    fewer = 0
    for i, mesh in carved.items():
        # exactly what the library's cut keeps of the full mesh, with every kept frame's depth
        expected = bf.mesh.cut_faces_seen_through(full[i], depths, poses, intrinsics, margin)
        np.testing.assert_array_equal(mesh.faces, expected.faces)
        np.testing.assert_array_equal(mesh.vertices, expected.vertices)
        fewer += len(mesh.faces) < len(full[i].faces)
    assert fewer > 0  # the tiny run's fields do put surfaces where the frames saw through
    counts = main(["mesh", str(out), "--out", str(tmp_path / "m"), "--keep-near", "0",
                   "--free-space", str(margin)])  # fmt: skip
    for i, n in counts.items():
        assert n == len(carved[i].vertices)
    with pytest.raises(SystemExit) as err:
        main(["mesh", str(out), "--out", str(tmp_path / "m2"), "--free-space", "nan"])
    assert err.value.code == 2


def test_meshes_keep_only_faces_near_the_observed_points(tiny_run, tmp_path):
    from scipy.spatial import cKDTree

    out, _ = tiny_run
    mapper, _ = load_run(out, torch.device("cpu"))
    assert mapper.cfg.mesh_keep_near == VMapConfig().mesh_keep_near > 0  # on by default
    mapper.cfg = dataclasses.replace(mapper.cfg, mesh_keep_near=0.0)
    full = mapper.meshes()
    d = 0.03
    mapper.cfg = dataclasses.replace(mapper.cfg, mesh_keep_near=d)
    cut = mapper.meshes()
    assert set(cut) == set(full)
    fewer = 0
    for i, mesh in cut.items():
        if full[i].is_empty:
            assert mesh.is_empty
            continue
        # the kept faces are faces of the full mesh, each centred within d of an observed point
        tris = {tuple(map(tuple, t)) for t in full[i].vertices[full[i].faces].round(6)}
        kept = mesh.vertices[mesh.faces]
        assert all(tuple(map(tuple, t)) in tris for t in kept.round(6))
        dist, _ = cKDTree(mapper.objects[i].bounds.points).query(kept.mean(1))
        assert (dist <= d + 1e-6).all()
        dist_full, _ = cKDTree(mapper.objects[i].bounds.points).query(
            full[i].vertices[full[i].faces].mean(1)
        )
        assert len(mesh.faces) == int((dist_full <= d).sum())
        fewer += len(mesh.faces) < len(full[i].faces)
    assert fewer > 0  # the tiny run's fields do guess surfaces beyond the range
    # a moved object keeps the same faces, moved with it
    target = next(i for i, m in cut.items() if not m.is_empty)
    shift = np.eye(4)
    shift[:3, 3] = [0.3, -0.2, 0.1]
    moved = mapper.meshes(Recompose(move={target: shift}))[target]
    assert len(moved.faces) == len(cut[target].faces)
    assert np.allclose(moved.vertices, cut[target].vertices + shift[:3, 3], atol=1e-4)
    # the mesh command: --keep-near overrides the run's setting, and a bad value is one line
    counts = main(["mesh", str(out), "--out", str(tmp_path / "m"), "--keep-near", str(d)])
    for i, n in counts.items():
        assert n == len(cut[i].vertices)
    with pytest.raises(SystemExit) as err:
        main(["mesh", str(out), "--out", str(tmp_path / "m2"), "--keep-near", "-0.1"])
    assert err.value.code == 2
    # an object whose mesh lies wholly beyond the range of its points: an empty mesh, said
    mapper.objects[target].bounds.points = mapper.objects[target].bounds.points + 10.0
    with pytest.warns(UserWarning, match=rf"object {target}: no face .* empty mesh"):
        assert mapper.meshes()[target].is_empty


@pytest.mark.slow
def test_association_recovers_objects_from_shuffled_ids(tmp_path, monkeypatch):
    root = generate("tiny", seed=0, out=tmp_path / "shuffled", realism=Realism(shuffle_ids=True))
    monkeypatch.setattr(sources, "generate", lambda preset, seed, realism=None: root)
    summary = main(
        [
            "run",
            "--data.preset",
            "tiny",
            "--data.realism.shuffle-ids",
            "--association",
            "predicted",
            "--iters-per-frame",
            "3",
            "--views",
            "0",
            "--out",
            str(tmp_path / "run"),
            "--no-progress",
        ]
    )
    report = json.loads((tmp_path / "run" / "association.json").read_text())
    assert summary["association"]["pixel_accuracy"] == report["pixel_accuracy"] > 0.95
    assert report["splits"] <= 1 and report["merges"] == 0
    assert summary["objects"] <= report["gt_objects"] + 1
    # meshes are scored under the ground-truth id their map object stands for, not the map's id
    stands_for = AssociationReport.from_counts(report["counts"]).stands_for()
    assert summary["per_object"] and {int(i) for i in summary["per_object"]} <= set(
        stands_for.values()
    )


def test_association_report_counts_splits_and_merges():
    report = AssociationReport()
    gt = np.array([1, 1, 1, 1, 2, 2, 2, 2, 3, 3])
    pred = np.array([5, 5, 6, 6, 7, 7, 7, 7, 7, -1])  # 1 split in two; 2 and 3 merged into 7
    report.update(gt, pred)
    s = report.summary()
    assert s["splits"] == 1 and s["merges"] == 1 and s["map_objects"] == 3
    assert s["pixel_accuracy"] == pytest.approx(8 / 9) and s["unassigned"] == pytest.approx(0.1)
    with pytest.raises(ValueError, match="shapes differ"):
        report.update(gt, pred[:3])


def test_association_unit_cases():
    from vmap_slam.association import Detection, Track, associate, detections
    from vmap_slam.bounds import Box3D

    inst = np.array([[1, 1, 0], [2, 2, -1]])
    sem = np.array([[5, 5, 40], [6, 6, 0]])
    world = np.random.default_rng(0).random((2, 3, 3))
    valid = np.ones((2, 3), bool)
    dets = detections(inst, sem, world, valid, min_points=2)
    assert [(d.frame_id, d.class_id) for d in dets] == [(1, 5), (2, 6)]
    assert detections(inst, sem, world, np.zeros((2, 3), bool)) == []  # no valid depth: nothing
    assert detections(np.full((2, 3), -1), sem, world, valid) == []  # only unknown pixels
    track = Track(9, 5, Box3D(np.eye(3), np.full(3, 0.5), np.full(3, 0.5)))
    # two detections of the same class compete for one object: the better one wins
    a = Detection(1, 5, np.full((10, 3), 0.5))
    b = Detection(2, 5, np.vstack([np.full((6, 3), 0.5), np.full((4, 3), 3.0)]))
    assert associate([a, b], [track]) == {1: 9, 2: None}
    assert associate([b], [track], threshold=0.7) == {2: None}
    # an oriented box: points along its long diagonal axis are inside, the AABB corner is not
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    long = Track(4, 5, Box3D(rot, np.zeros(3), np.array([1.0, 0.05, 0.05])))
    diag = Detection(1, 5, np.array([[0.5, 0.5, 0.0], [-0.6, -0.6, 0.0]]))
    corner = Detection(2, 5, np.array([[0.6, -0.6, 0.0]]))
    assert associate([diag, corner], [long], margin=0.0) == {1: 4, 2: None}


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
    with pytest.raises(ValueError, match=r"--mode \(mode\) must be"):
        Mapper(VMapConfig(mode="nerf"))


def test_edge_cases_no_depth_no_objects_only_unknown(tiny):
    reader = ReplicaReader(tiny)
    frame = reader[3]
    obj = int(frame.instance.max())
    mapper = Mapper(VMapConfig(iters_per_frame=1, background_rays=64, object_rays=16))
    # a frame whose depth is all invalid: no object, no background points, nothing to train
    blind = dataclasses.replace(frame, depth=np.zeros_like(frame.depth))
    row = mapper.add_frame(blind)
    assert not mapper.objects and not len(mapper.background.bounds) and np.isnan(row["loss"])
    # a mask with only unknown pixels
    unknown = dataclasses.replace(frame, instance=np.full_like(frame.instance, -1))
    mapper.add_frame(unknown)
    assert not mapper.objects and not len(mapper.background.bounds)
    # an object with no valid depth: seen in the mask, but it gets no slot
    depth = frame.depth.copy()
    depth[frame.instance == obj] = 0
    mapper.add_frame(dataclasses.replace(frame, depth=depth))
    assert obj not in mapper.objects and mapper.objects_bank.num_live == len(mapper.objects)
    # a frame with no objects at all: the background alone trains
    before = mapper.background_bank.params.clone()
    row = mapper.add_frame(dataclasses.replace(frame, instance=np.zeros_like(frame.instance)))
    assert np.isfinite(row["loss"])
    after = mapper.background_bank.params
    assert any(not torch.equal(before[k], after[k]) for k in before.keys(True, True))
    # and then the object appears with depth
    mapper.add_frame(frame)
    assert obj in mapper.objects
    # frames of another size are refused with the frame named
    small = reader.camera.scaled(0.5)
    odd = dataclasses.replace(
        frame,
        rgb=frame.rgb[::2, ::2].copy(),
        depth=frame.depth[::2, ::2].copy(),
        instance=frame.instance[::2, ::2].copy(),
        semantic=frame.semantic[::2, ::2].copy(),
        camera=small,
    )
    with pytest.raises(ValueError, match="image size"):
        mapper.add_frame(odd)


@pytest.mark.slow
def test_resume_gives_the_same_result(tiny, tmp_path, monkeypatch):
    monkeypatch.setattr(sources, "generate", lambda preset, seed, realism=None: tiny)
    common = [
        "run",
        "--data.preset",
        "tiny",
        "--data.frames",
        "8",
        "--iters-per-frame",
        "3",
        "--checkpoint-every",
        "4",
        "--views",
        "1",
        "--refine-steps",
        "2",
        "--object-keyframe-new-surface",
        "0.2",
        "--keyframe-window",
        "spread",
        "--object-mask-share",
        "0.5",
        "--window",
        "3",
        "--no-progress",
    ]
    full = main([*common, "--out", str(tmp_path / "full")])
    assert full["refinement"]["steps"] == 2 and full["refinement"]["seconds"] > 0
    # an interrupted run: stop after 4 frames (its checkpoint is the 4-frame one), then resume
    part = tmp_path / "part"
    original = Mapper.add_frame

    def crash_after_four(self, frame):
        if self.frames_seen == 4:
            raise KeyboardInterrupt
        return original(self, frame)

    monkeypatch.setattr(Mapper, "add_frame", crash_after_four)
    with pytest.raises(SystemExit) as stop:
        main([*common, "--out", str(part)])
    assert stop.value.code == 130
    monkeypatch.setattr(Mapper, "add_frame", original)
    resumed = main(["run", "--resume", str(part), "--no-progress"])
    assert resumed["steps"] == full["steps"] == 24 + 2  # 8 frames × 3, then the refinement
    a = bf.load_state(tmp_path / "full" / "checkpoint.pt")["mapper"]
    b = bf.load_state(part / "checkpoint.pt")["mapper"]
    pa, pb = a["objects_bank"]["params"], b["objects_bank"]["params"]
    assert pa.keys() == pb.keys() and all(torch.equal(pa[k], pb[k]) for k in pa)
    qa, qb = a["background_bank"]["params"], b["background_bank"]["params"]
    assert all(torch.equal(qa[k], qb[k]) for k in qa)
    assert resumed["object_accuracy"] == full["object_accuracy"]
    assert [r["loss"] for r in a["frame_log"]] == [r["loss"] for r in b["frame_log"]]
    # a finished (refined) run resumed again refines nothing more
    again = main(["run", "--resume", str(tmp_path / "full"), "--no-progress"])
    assert again["steps"] == 26 and "refinement" not in again


def test_rendered_view_matches_the_scene(tiny_run):
    out, _ = tiny_run
    mapper, run = load_run(out, torch.device("cpu"))
    frame = ReplicaReader(run["root"])[6]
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
            "run",
            "--data",
            "replica",
            "--data.path",
            str(tiny),
            "--data.poses",
            str(tmp_path / "orb.txt"),
            "--data.frames",
            "4",
            "--iters-per-frame",
            "2",
            "--views",
            "1",
            "--out",
            str(tmp_path / "run"),
            "--no-progress",
        ]
    )
    assert summary["frames"] == 4 and summary["objects"] >= 1
    assert "object_accuracy" not in summary  # real data: no exact ground truth to score against
    with pytest.raises(SystemExit):  # not a format
        main(["run", "--data", "kitti", "--data.path", str(tiny), "--out", str(tmp_path / "x")])
    with pytest.raises(SystemExit):  # a recorded format needs a path
        main(["run", "--data", "scannet", "--out", str(tmp_path / "x")])
    with pytest.raises(SystemExit):
        main(
            [
                "run",
                "--device",
                "cuda:7" if torch.cuda.is_available() else "cuda",
                "--out",
                str(tmp_path / "x"),
            ]
        )


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_mapper_on_cuda_matches_shapes(tiny):
    reader = ReplicaReader(tiny)
    mapper = Mapper(VMapConfig(iters_per_frame=2), device="cuda")
    for i in range(3):
        row = mapper.add_frame(reader[i])
    assert np.isfinite(row["loss"])
    view = mapper.render_view(reader[1].pose, reader.camera)
    assert view["depth"].shape == reader[1].depth.shape


def test_eval_subcommand_scores_the_run(tiny_run, tmp_path):
    out, summary = tiny_run
    result = main(["eval", str(out), "--scene-samples", "20000", "--out", str(tmp_path)])
    assert json.loads((tmp_path / "eval.json").read_text())["object_mean"] == result["object_mean"]
    assert "| run" in (tmp_path / "eval.md").read_text()
    # the same object-level numbers the run reported (same meshes, same samples)
    assert result["object_mean"]["completion"] == pytest.approx(summary["object_completion"])
    assert result["scene"]["completion_ratio_5cm"] > 0.3
    views = result["novel_views"]  # the held-out second trajectory, rendered from the checkpoint
    assert len(views["views"]) == 8
    assert views["mean"]["depth_l1"] < 0.15 and views["mean"]["psnr"] > 12
    with pytest.raises(SystemExit):
        main(["eval", str(tmp_path)])  # not a run folder and no --gt


@pytest.mark.slow
def test_compare_runs_every_method_on_the_same_frames(tiny, tmp_path, monkeypatch):
    monkeypatch.setattr(sources, "generate", lambda preset, seed, realism=None: tiny)
    from vmap_slam.baselines import open3d_unavailable

    # TSDF-Fusion needs the optional Open3D (and its system library)
    methods = ["vmap", "imap"] + ([] if open3d_unavailable() else ["tsdf"])
    result = main(
        [
            "compare",
            "--data.preset",
            "tiny",
            "--data.frames",
            "6",
            "--iters-per-frame",
            "3",
            "--methods",
            *methods,
            "--scene-samples",
            "20000",
            "--object-samples",
            "2000",
            "--out",
            str(tmp_path),
            "--no-progress",
        ]
    )
    assert list(result["methods"]) == methods and result["frames"] == 6
    table = (tmp_path / "compare.md").read_text()
    assert all(f"| {m} |" in table for m in methods) and "vMAP (paper, Replica)" in table
    common = result["common_objects"]
    assert f"over the {len(common)} objects every method reconstructed" in table
    for m in methods:
        r = result["methods"][m]
        assert set(common) <= set(r["objects"]) and r["common_objects"] == common
        seen = len(set(r["objects"]) & set(result["visible_objects"]))
        made = f"{seen} of {len(result['visible_objects'])} seen"
        assert f"| {made} ({len(r['objects'])} of {r['present']}) |" in table
    assert set(result["visible_objects"]) <= set(range(1, 5))  # tiny: 4 objects
    for m in methods:
        assert result["methods"][m]["scene"]["completion_ratio_5cm"] > 0.02, m  # 6 frames: a corner
    assert result["novel_views"]["vmap"]["mean"]["psnr"] > 5
    assert json.loads((tmp_path / "compare.json").read_text())["frames"] == 6
    # the results report: tables and pictures from this folder
    from scripts import load_script

    results_report = load_script("benchmarks/results_report.py")

    doc = results_report.main(
        [str(tmp_path), "--out", str(tmp_path / "docs" / "results.md"), "--objects", "2"]
    )
    text = doc.read_text()
    assert "| vMAP |" in text and "vMAP (paper, Replica)" in text and "What the numbers say" in text
    for name in ("meshes.png", "errors.png", "novel_view.png"):
        assert (tmp_path / "docs" / "images" / "results" / name).stat().st_size > 1000, name


@pytest.mark.slow
def test_console_script_exit_codes_and_clean_errors(tmp_path):
    import shutil
    import subprocess

    script = shutil.which("vmap-slam", path=str(Path(sys.executable).parent))
    if script is None:
        pytest.skip("the vmap-slam console script is not installed (pip install -e examples)")
    ok = subprocess.run([script, "run", "--help"], capture_output=True, text=True)
    assert ok.returncode == 0 and "--iters-per-frame" in ok.stdout
    bad = subprocess.run(
        [script, "mesh", str(tmp_path / "nowhere")], capture_output=True, text=True
    )
    assert bad.returncode == 2
    assert "does not exist" in bad.stderr and "Traceback" not in bad.stderr
    module = subprocess.run(
        [sys.executable, "-m", "vmap_slam", "render", "--help"], capture_output=True, text=True
    )
    assert module.returncode == 0 and "--transforms" in module.stdout


@pytest.mark.parametrize(
    "bad",
    [
        {"normalisation": "fixed"},
        {"background_normalisation": "cube"},
        {"object_scale": 0.0},
        {"background_scale": -5.0},
        {"frame_growth": 0.5},
        {"refine_steps": -1},
        {"mesh_box_scale": 0.9},
        {"mesh_cavities": "fill-all"},
        {"mesh_keep_near": -0.01},
        {"object_keyframe_new_surface": 1.5},
        {"object_keyframe_new_surface": -0.1},
        {"keyframe_window": "random"},
        {"tracking_smooth_depth": -1},
        {"tracking_smooth_depth": 1.5},
        {"object_mask_share": 1.5},
        {"object_mask_share": -0.1},
    ],
)
def test_frame_and_refinement_settings_are_checked(bad):
    (name,) = bad
    with pytest.raises(ValueError, match=name):
        VMapConfig(**bad)


def test_bad_frame_setting_is_one_line_exit_2(tmp_path):
    with pytest.raises(SystemExit) as err:
        main(["run", "--data.preset", "tiny", "--frame-growth", "0.5", "--out", str(tmp_path)])
    assert err.value.code == 2 and not (tmp_path / "checkpoint.pt").exists()


def test_docs_list_every_config_field():
    text = (Path(__file__).resolve().parents[1] / "docs" / "vmap_system.md").read_text()
    for f in dataclasses.fields(VMapConfig):
        assert f"| `--{f.name.replace('_', '-')}` | `{f.default}` |" in text, f.name


def test_an_object_with_a_nan_field_is_skipped_and_reported(tiny):
    """A field that turns NaN is not updated (and does not poison the others); the frame log and
    skipped_objects() say which object and how often."""
    reader = ReplicaReader(tiny)
    mapper = Mapper(VMapConfig(iters_per_frame=2))
    mapper.add_frame(reader[0])
    pixels = lambda o: int((reader[1].instance == o.instance).sum())  # noqa: E731
    victim = max(mapper.objects.values(), key=pixels)  # (trained in frame 1)
    others = [o for o in mapper.objects.values() if o is not victim]
    bank = mapper.objects_bank
    forward = bank.forward

    def poisoned(*inputs, ids=None, **kwargs):  # the victim's outputs (and so its loss) are NaN
        out = forward(*inputs, ids=ids, **kwargs)
        rows = bank.live_ids if ids is None else list(ids)
        scale = torch.ones(len(rows))
        if victim.slot in rows:
            scale[rows.index(victim.slot)] = float("nan")
        return tuple(o * scale.view(-1, *[1] * (o.dim() - 1)) for o in out)

    bank.forward = poisoned
    frozen = {k: v[victim.slot].clone() for k, v in bank.leaves.items()}
    with pytest.warns(RuntimeWarning, match=f"slot {victim.slot}"):
        row = mapper.add_frame(reader[1])
    assert row["skipped"] == 2
    assert mapper.skipped_objects() == {victim.instance: 2}
    for k, v in bank.leaves.items():
        assert torch.equal(v[victim.slot], frozen[k])
        assert torch.isfinite(v[[o.slot for o in others]]).all()


def test_unknown_free_margin_acts_only_on_pixels_of_unknown_instance(tiny):
    """The free-space term on unknown pixels changes nothing where no pixel is unknown (bit for
    bit), changes the objects' training where the mask borders are unknown (and its guard
    changes it again), and lowers the opacity those fields reach in front of the unknown pixels'
    depth."""

    def train(root, margin, guard=0):
        reader = ReplicaReader(root)
        cfg = VMapConfig(
            iters_per_frame=5, unknown_free_margin=margin, unknown_free_guard=guard, seed=0
        )
        mapper = Mapper(cfg)
        for i in range(2):
            mapper.add_frame(reader[i])
        return mapper, reader

    def weights(mapper):
        return torch.cat([p.detach().flatten() for p in mapper.objects_bank.leaves.values()])

    plain, _ = train(tiny, None)
    same, _ = train(tiny, 0.05)
    assert torch.equal(weights(plain), weights(same))  # no unknown pixel: no change at all
    banded = generate("tiny", seed=0, realism=Realism(unknown_band=True))  # (cached: shared)
    off, reader = train(banded, None)
    on, _ = train(banded, 0.05)
    assert not torch.equal(weights(off), weights(on))
    # the guard ends the free space at the nearest depth beside the pixel, not its own: it
    # changes what is penalised (and is not computed at all when the term is off)
    guarded, _ = train(banded, 0.05, guard=1)
    assert not torch.equal(weights(on), weights(guarded))
    assert guarded.store.near is not None and on.store.near is None
    assert train(banded, None, guard=1)[0].store.near is None and off.store.near is None

    def opacity_in_front(mapper):
        """Mean occupancy of the objects' fields inside their boxes, in front of the unknown
        pixels' depth (less 5 cm)."""
        frame = reader[1]
        band = frame.instance < 0
        total, count = 0.0, 0
        for obj in mapper.objects.values():
            rows = np.flatnonzero(band.reshape(-1))
            if not len(rows):
                continue
            d = torch.as_tensor(frame.depth.reshape(-1)[rows], dtype=torch.float32)
            cam = frame.camera
            v, u = np.divmod(rows, cam.width)
            dirs_cam = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(len(u))], 1)
            dirs = torch.as_tensor(dirs_cam @ frame.pose[:3, :3].T, dtype=torch.float32)
            origin = torch.as_tensor(frame.pose[:3, 3], dtype=torch.float32)
            t = torch.linspace(0.05, 1.0, 24).view(1, -1) * (d - 0.05).clamp_min(0.05).view(-1, 1)
            pts = origin + dirs.unsqueeze(1) * t.unsqueeze(-1)  # [R, 24, 3]
            inside = torch.from_numpy(obj.box.contains(pts.reshape(-1, 3).double().numpy()))
            if not inside.any():
                continue
            with torch.no_grad():
                field = mapper.field_fn(FieldGroup(mapper.object_fields, [obj]))
                occ, _ = field(pts.reshape(1, -1, 3))
            total += float(occ.reshape(-1)[inside].sum())
            count += int(inside.sum())
        return total / max(count, 1)

    assert opacity_in_front(on) < opacity_in_front(off)
