"""Camera tracking (``--tracking odometry``): the tracker against the synthetic scene's exact
poses, its checkpoint, and runs on a sequence that has no poses at all."""

from __future__ import annotations

import importlib.util
import json
import shutil

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip("PIL")
pytest.importorskip("tyro")

from PIL import Image

import vmap_slam.sources as sources
from recordings import entity_rows
from vmap_slam.baselines import open3d_unavailable
from vmap_slam.cli import main
from vmap_slam.data import ReplicaReader, TumReader, generate
from vmap_slam.mapper import Mapper
from vmap_slam.tracking import LOST_PATIENCE, Tracker, rotation_angle, voxel_mean
from vmap_slam.trajectory import ate


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    """A small scene the camera walks through slowly enough to track (the ``tiny`` preset turns
    30-40 degrees per frame at 64 x 48): 160 x 90 pixels, about 7 cm and 3 degrees per frame."""
    from vmap_slam.data.synthetic import PRESETS, Preset

    tiny = PRESETS["tiny"]
    preset = Preset(160, 90, 120, 4, tiny.room, tiny.kinds, novel_views=1)
    return generate(preset, seed=3, out=tmp_path_factory.mktemp("walk"))


if open3d_unavailable("--tracking odometry"):  # (missing, or without its system library)
    pytest.skip(open3d_unavailable("--tracking odometry"), allow_module_level=True)

FAST = ["--iters-per-frame", "1", "--no-progress", "--views", "0", "--log-level", "warning"]


def track_all(reader, n, tracker=None, start=0, poses=None):
    tracker = tracker or Tracker(reader.camera, 0.0, 8.0)
    poses = [] if poses is None else poses
    for k in range(start, n):
        f = reader[k]
        poses.append(tracker.track(f, k, first_pose=f.pose))
    return tracker, np.stack(poses)


def test_odometry_follows_the_scene(walk):
    reader = ReplicaReader(walk)
    n = 40
    tracker, poses = track_all(reader, n)
    true = np.stack([reader[k].pose for k in range(n)])
    err = ate(poses, true, align=False)
    # measured: 0.43 cm RMSE (max 0.88) over 40 frames; a camera held still is off by metres
    assert err["rmse"] < 0.01, err
    assert ate(np.stack([true[0]] * n), true, align=False)["rmse"] > 0.1
    assert tracker.lost == 0
    assert np.array_equal(poses[0], true[0])  # the first frame is at the sequence's own pose
    assert all(abs(np.linalg.det(p[:3, :3]) - 1) < 1e-6 for p in poses)


def test_a_restored_tracker_continues_where_it_stopped(walk):
    """Open3D's odometry is not bit-reproducible (two runs differ by ~1e-5 m, its parallel
    reductions), so a restored tracker continues within that, not bit for bit."""
    reader = ReplicaReader(walk)
    _, whole = track_all(reader, 16)
    first, part = track_all(reader, 9)
    again = Tracker(reader.camera, 0.0, 8.0)
    again.load_state_dict(json.loads(json.dumps(first.state_dict())), reader)
    assert again.state_dict() == first.state_dict()
    _, rest = track_all(reader, 16, tracker=again, start=9, poses=list(part))
    # (within a millimetre: the run-to-run noise can flip a keyframe choice, which moves the rest
    # by a fraction of a millimetre; a restore that lost the motion, keyframe or trail is off by cm)
    np.testing.assert_allclose(rest, whole, atol=1e-3)
    assert len(again.trail) == 16 and [t[:2] for t in again.trail[:9]] == [
        t[:2] for t in first.trail
    ]


def test_a_frame_without_depth_is_lost_and_tracking_goes_on(walk):
    reader = ReplicaReader(walk)
    tracker = Tracker(reader.camera, 0.0, 8.0)
    tracker.track(reader[0], 0, first_pose=reader[0].pose)
    blank = reader[1]
    blank.depth = np.zeros_like(blank.depth)
    pose = tracker.track(blank, 1)
    assert tracker.lost == 1 and np.isfinite(pose).all()
    assert tracker.keyframe == 0  # a lost frame's image is no reference: the next one registers
    pose = tracker.track(reader[2], 2)  # to the last keyframe, from the predicted pose
    assert tracker.lost == 1 and np.linalg.norm(pose[:3, 3] - reader[2].pose[:3, 3]) < 0.01
    keyframe = tracker.keyframe
    for k in range(3, 4 + LOST_PATIENCE):  # lost again and again: the camera has moved away
        blank = reader[k]
        blank.depth = np.zeros_like(blank.depth)
        tracker.track(blank, k)
        # (after more than LOST_PATIENCE in a row, the keyframe moves on to the current frame)
        assert tracker.keyframe == (k if k - 2 > LOST_PATIENCE else keyframe)
    assert tracker.lost == 1 + 1 + LOST_PATIENCE
    assert rotation_angle(np.eye(4)) == 0.0


def test_the_pose_graph_closes_the_loop(walk):
    """The walk is one orbit: its last frames see what its first did. The pose graph finds
    those loop closures and spreads the drift over the loop."""
    reader = ReplicaReader(walk)
    n = len(reader)
    # frame-to-keyframe alone (the frame-to-model refinement leaves the graph little to do)
    tracker, online = track_all(reader, n, Tracker(reader.camera, 0.0, 8.0, model=0))
    true = np.stack([reader[k].pose for k in range(n)])
    poses, stats = tracker.optimise(reader)
    assert poses.shape == (n, 4, 4) and stats["keyframes"] == len(tracker.keyframes) > 10
    assert stats["loop_closures"] >= 1 and stats["seconds"] > 0
    before, after = ate(online, true, align=False)["rmse"], ate(poses, true, align=False)["rmse"]
    assert after < 0.7 * before, (before, after)  # measured: 1.22 -> 0.69 cm
    np.testing.assert_allclose(poses[0], true[0], atol=1e-9)  # the first keyframe is held
    for k in range(n):  # every other frame keeps its pose relative to its keyframe
        _, kf, relative = tracker.trail[k]
        np.testing.assert_allclose(poses[k], poses[kf] @ relative, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(0, 60),
    voxel=st.sampled_from([0.01, 0.02, 0.5]),
    channels=st.integers(1, 4),
    seed=st.integers(0, 2**31 - 1),
)
def test_voxel_mean_equals_a_loop_over_points(n, voxel, channels, seed):
    """The local model's fusion: every voxel's mean point and summed values equal a per-point
    loop that files each point under its integer voxel key (points spread over many voxels,
    several per voxel, negative coordinates)."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.05, 0.05, (n, 3)) + rng.integers(-3, 3, (n, 1)) * voxel
    values = rng.normal(size=(n, channels))
    means, sums = voxel_mean(points, voxel, values)
    cells: dict[tuple, list] = {}
    for p, v in zip(points, values, strict=True):
        cells.setdefault(tuple(np.floor(p / voxel).astype(int)), []).append((p, v))
    assert (
        means.shape == (len(cells), 3) and sums is not None and sums.shape == (len(cells), channels)
    )
    got = {
        tuple(np.floor(m / voxel + 1e-9).astype(int)): (m, s)
        for m, s in zip(means, sums, strict=True)
    }
    expected = {
        key: (np.mean([p for p, _ in c], axis=0), np.sum([v for _, v in c], axis=0))
        for key, c in cells.items()
    }
    assert got.keys() == expected.keys()
    for key, (m, s) in expected.items():
        np.testing.assert_allclose(got[key][0], m, atol=1e-12)
        np.testing.assert_allclose(got[key][1], s, atol=1e-12)
    assert voxel_mean(points, voxel)[1] is None


def test_frame_to_model_refinement_takes_out_the_drift_at_keyframe_changes(walk):
    """The whole orbit: refined against the last keyframes' fused points, the online
    trajectory is several times closer to the truth than frame-to-keyframe odometry's."""
    reader = ReplicaReader(walk)
    n = len(reader)
    true = np.stack([reader[k].pose for k in range(n)])
    errors, refined, weighted = {}, {}, {}
    depths = [float(np.median(reader[k].depth[reader[k].depth > 0])) for k in range(n)]
    beyond = float(np.median(depths))  # half the frames are "far" with this threshold
    for key in ((5, False, None), (20, False, beyond), (0, False, None)):
        model, always, far = key
        tracker = Tracker(reader.camera, 0.0, 8.0, model=model, noise_weights=always,
                          weights_beyond=far)  # fmt: skip
        tracker, poses = track_all(reader, n, tracker)
        errors[key] = ate(poses, true, align=False)["rmse"]
        refined[key], weighted[key] = tracker.refined, tracker.weighted
    # measured: 0.03 cm with the model (every frame refined), 1.29 cm without
    for key in ((5, False, None), (20, False, beyond)):
        assert errors[key] < 0.1 * errors[0, False, None] and errors[key] < 0.002, errors
        assert refined[key] > 0.9 * (n - 1), refined
    assert refined[0, False, None] == weighted[0, False, None] == 0
    assert weighted[5, False, None] == 0
    always, _ = track_all(reader, 6, Tracker(reader.camera, 0.0, 8.0, noise_weights=True))
    assert always.weighted == always.refined > 0  # --tracking-noise-weights: every frame
    # weighted exactly where the frame's median depth is beyond the threshold (and refined)
    far_frames = sum(d > beyond for d in depths[1:])
    assert 0 < weighted[20, False, beyond] <= far_frames
    assert weighted[20, False, beyond] >= far_frames - (n - 1 - refined[20, False, beyond])
    with pytest.raises(ValueError, match="tracking model"):
        Tracker(reader.camera, 0.0, 8.0, model=-1)
    with pytest.raises(ValueError, match="weights_beyond"):
        Tracker(reader.camera, 0.0, 8.0, weights_beyond=0.0)
    with pytest.raises(ValueError, match="smooth"):
        Tracker(reader.camera, 0.0, 8.0, smooth=-1)


def test_the_motion_model_tracks_a_camera_that_moves_fast(walk):
    """Every third frame (about 20 cm and 9 degrees between frames): from the previous pose the
    odometry's coarse-to-fine search does not converge; from the constant-velocity prediction
    it does."""
    reader = ReplicaReader(walk)
    frames = [reader[k] for k in range(0, 60, 3)]
    true = np.stack([f.pose for f in frames])
    errors = {}
    for motion in ("constant-velocity", "none"):
        tracker = Tracker(reader.camera, 0.0, 8.0, motion=motion)
        poses = np.stack([tracker.track(f, i, first_pose=f.pose) for i, f in enumerate(frames)])
        errors[motion] = ate(poses, true, align=False)["rmse"]
    # measured: 0.31 cm with the motion model, 82 cm without
    assert errors["constant-velocity"] < 0.01 and errors["none"] > 0.1, errors
    with pytest.raises(ValueError, match="tracking motion"):
        Tracker(reader.camera, 0.0, 8.0, motion="fast")


def own_capture(root, out, n=12):
    """A TUM-format folder of the synthetic scene's first ``n`` frames with no poses (no
    ``groundtruth.txt``) and its instance masks as an offline segmenter would write them."""
    reader = ReplicaReader(root)
    (out / "rgb").mkdir(parents=True)
    (out / "depth").mkdir()
    masks = out / "masks"
    masks.mkdir()
    rgb, depth, times = ["# timestamp filename"], ["# timestamp filename"], []
    for k in range(n):
        f = reader[k]
        t = 100.0 + k / 30
        times.append(t)
        Image.fromarray(f.rgb).save(out / "rgb" / f"{t:.6f}.png")
        Image.fromarray(np.round(f.depth * 5000).astype(np.uint16)).save(
            out / "depth" / f"{t:.6f}.png"
        )
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth.append(f"{t:.6f} depth/{t:.6f}.png")
        ids = np.where(f.instance < 0, 65535, f.instance).astype(np.uint16)
        Image.fromarray(ids).save(masks / f"{k:06d}.png")
        entries = [
            {"id": int(i), "class_id": int(f.semantic[f.instance == i][0])}
            for i in np.unique(f.instance)
            if i > 0
        ]
        (masks / f"{k:06d}.json").write_text(json.dumps({"instances": entries}))
    (out / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (out / "depth.txt").write_text("\n".join(depth) + "\n")
    cam = reader.camera
    keys = {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy}
    (out / "camera.json").write_text(json.dumps({**keys, "width": cam.width, "height": cam.height}))
    return np.array(times), np.stack([reader[k].pose for k in range(n)])


@pytest.mark.slow
def test_a_capture_with_no_poses_is_mapped_with_tracking(walk, tmp_path, caplog):
    capture = tmp_path / "capture"
    times, true = own_capture(walk, capture)
    reader = TumReader(capture)
    assert not reader.has_poses and np.array_equal(reader[3].pose, np.eye(4))
    assert reader.camera == ReplicaReader(walk).camera  # (from the folder's camera.json)
    data = ["--data", "tum", "--data.path", str(capture), "--data.masks", str(capture / "masks")]
    with pytest.raises(SystemExit) as refused:  # no poses and no tracking: refused before work
        main(["run", *data, *FAST, "--out", str(tmp_path / "refused")])
    assert refused.value.code == 2
    assert "has no camera poses" in caplog.text and "--tracking odometry" in caplog.text
    assert not (tmp_path / "refused").exists()
    out = tmp_path / "run"
    summary = main(["run", *data, *FAST, "--tracking", "odometry", "--out", str(out)])
    assert summary["objects"] >= 2 and summary["tracking"]["lost_frames"] == 0
    assert "ate_rmse" not in summary["tracking"]  # (no truth to compare with)
    saved = json.loads((out / "trajectory.json").read_text())
    assert "true_poses" not in saved and len(saved["poses"]) == len(times)
    # the map's frame is the first camera's: the tracked motion is the true motion relative to it
    relative = np.linalg.inv(true[0]) @ true
    assert ate(np.asarray(saved["poses"]), relative, align=False)["rmse"] < 0.01
    assert list((out / "meshes").glob("object_*.ply"))


@pytest.mark.slow
def test_a_tracked_run_reports_its_error_and_resumes(walk, tmp_path, monkeypatch):
    monkeypatch.setattr(sources, "generate", lambda preset, seed, realism=None: walk)
    common = ["run", "--data.preset", "tiny", "--data.frames", "8", *FAST]
    common += ["--tracking", "odometry", "--checkpoint-every", "4"]
    viewer = importlib.util.find_spec("rerun") is not None
    recording = ["--viewer.save", str(tmp_path / "full.rrd")] if viewer else []
    full = main([*common, "--out", str(tmp_path / "full"), *recording])
    t = full["tracking"]
    assert t["mode"] == "odometry" and t["lost_frames"] == 0
    assert 0 <= t["weighted_frames"] <= t["refined_frames"] < full["frames"] and t["refined_frames"]
    assert t["ate_rmse"] < 0.01 and t["ms_per_frame"] > 0
    assert t["pose_graph"]["keyframes"] >= 1 and t["pose_graph"]["ate_rmse"] < 0.01
    saved = json.loads((tmp_path / "full" / "trajectory.json").read_text())
    assert len(saved["optimised_poses"]) == 8
    assert saved["tracking"] == "odometry" and len(saved["true_poses"]) == len(saved["poses"]) == 8
    assert not np.array_equal(saved["poses"][5], saved["true_poses"][5])  # tracked, not copied
    if viewer:  # the viewer shows the estimated, the true and the pose graph's trajectory
        rows = entity_rows(tmp_path / "full.rrd")
        assert rows[("/world/trajectory", False)] == rows[("/world/trajectory_true", False)] == 8
        assert rows[("/world/trajectory_optimised", False)] == 1
        main(["view", str(tmp_path / "full"), "--viewer.save", str(tmp_path / "view.rrd")])
        replay = entity_rows(tmp_path / "view.rrd")
        for entity in ("trajectory", "trajectory_true", "trajectory_optimised"):
            assert replay[(f"/world/{entity}", True)] == 1, entity
    header = (tmp_path / "full" / "timings.csv").read_text().splitlines()[0].split(",")
    assert "tracking_s" in header
    evaluated = main(["eval", str(tmp_path / "full"), "--no-novel", "--log-level", "warning"])
    assert evaluated["tracking"]["ate_rmse"] == pytest.approx(t["ate_rmse"], rel=1e-9)
    assert "Tracking (8 frames): ATE" in (tmp_path / "full" / "eval.md").read_text()
    part = tmp_path / "part"
    original = Mapper.add_frame

    def stop_after_five(self, frame):
        if self.frames_seen == 5:
            raise KeyboardInterrupt
        return original(self, frame)

    monkeypatch.setattr(Mapper, "add_frame", stop_after_five)
    with pytest.raises(SystemExit):
        main([*common, "--out", str(part)])
    monkeypatch.setattr(Mapper, "add_frame", original)
    resumed = main(["run", "--resume", str(part), "--no-progress", "--log-level", "warning"])
    again = json.loads((part / "trajectory.json").read_text())
    assert again["true_poses"] == saved["true_poses"] and len(again["poses"]) == 8
    # the pose graph covers the frames tracked before the interruption too (from the checkpoint)
    np.testing.assert_allclose(again["optimised_poses"], saved["optimised_poses"], atol=5e-4)
    # (Open3D's odometry differs by ~1e-5 m from run to run: close, not bit-identical)
    np.testing.assert_allclose(again["poses"], saved["poses"], atol=5e-4)
    assert resumed["tracking"]["ate_rmse"] == pytest.approx(t["ate_rmse"], abs=5e-4)
    assert resumed["object_accuracy"] == pytest.approx(full["object_accuracy"], rel=0.2)
    shutil.rmtree(part)


@pytest.mark.slow
def test_compare_tracks_every_method_and_reports_its_errors(walk, tmp_path, monkeypatch):
    monkeypatch.setattr(sources, "generate", lambda preset, seed, realism=None: walk)
    args = ["compare", "--data.preset", "tiny", "--data.frames", "6", "--iters-per-frame", "2"]
    args += ["--methods", "vmap", "tsdf", "--scene-samples", "20000", "--object-samples", "2000"]
    args += ["--tracking", "odometry", "--no-novel", "--no-progress", "--out", str(tmp_path)]
    result = main(args)
    tracking = result["tracking"]
    assert set(tracking) == {"vmap", "tsdf"}
    for method in ("vmap", "tsdf"):  # each tracked the frames itself, from the first true pose
        assert 0 < tracking[method]["ate_rmse"] < 0.01, method
    assert tracking["tsdf"]["ate_rmse"] == pytest.approx(tracking["vmap"]["ate_rmse"], abs=1e-3)
    table = (tmp_path / "compare.md").read_text()
    assert "Tracking (--tracking odometry" in table and "| tsdf | " in table
    assert json.loads((tmp_path / "compare.json").read_text())["tracking"] == tracking


def test_an_edge_without_correspondences_is_weak_not_empty(walk):
    reader = ReplicaReader(walk)
    tracker = Tracker(reader.camera, 0.0, 8.0)
    blank = reader[1]
    blank.depth = np.zeros_like(blank.depth)
    info = tracker._information(tracker._image(reader[0]), tracker._image(blank), np.eye(4))
    assert np.array_equal(info, np.eye(6))  # (Open3D gives zeros: a node with no constraint)
    info = tracker._information(tracker._image(reader[0]), tracker._image(reader[1]), np.eye(4))
    assert np.isfinite(info).all() and info[3, 3] > 1


def _corner(n=400, seed=0):
    """Points and normals on three walls of a room corner and a ball in it (every direction of
    motion is constrained)."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(0.0, 1.0, (3, n, 2))
    walls = [
        np.c_[u[0][:, 0], u[0][:, 1], np.zeros(n)],
        np.c_[u[1][:, 0], np.zeros(n), u[1][:, 1]],
        np.c_[np.zeros(n), u[2][:, 0], u[2][:, 1]],
    ]
    normals = [np.tile(e, (n, 1)) for e in np.eye(3)[::-1]]
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ball = np.array([0.5, 0.5, 0.5]) + 0.2 * d
    points = np.concatenate([*walls, ball]) + np.array([0.0, 0.0, 2.0])
    return points, np.concatenate([*normals, d])


def test_point_to_plane_icp_recovers_a_rigid_motion():
    """The frame-to-model ICP: a known 2 cm, 2 degree motion of the model's points is undone to
    1e-6; points of zero weight (far away, off every plane) change
    nothing; a start with no model point within the gate is returned unchanged, fitness 0."""
    from scipy.spatial import cKDTree

    from vmap_slam.tracking import point_to_plane_icp
    from vmap_slam.trajectory import rotation_matrix

    model, normals = _corner(seed=1)
    points = model  # (the ball's planes are exact only at its samples)
    truth = np.eye(4)
    truth[:3, :3] = rotation_matrix(np.radians(2.0) * np.array([0.6, -0.8, 0.0]))
    truth[:3, 3] = [0.012, -0.008, 0.014]
    source = (points - truth[:3, 3]) @ truth[:3, :3]  # so that truth @ source = points
    tree = cKDTree(model)
    weights = np.ones(len(source))
    found, fitness = point_to_plane_icp(
        source, weights, model, normals, tree, np.eye(4), 0.05, 0.0, iterations=30
    )
    np.testing.assert_allclose(found, truth, atol=1e-6)
    assert fitness > 0.99
    # far, off-plane points with zero weight: the same answer
    junk = source[:50] + np.array([0.0, 0.0, 0.02])
    found2, _ = point_to_plane_icp(
        np.concatenate([source, junk]), np.r_[weights, np.zeros(50)], model, normals, tree,
        np.eye(4), 0.05, 0.0, iterations=30,
    )  # fmt: skip
    np.testing.assert_allclose(found2, truth, atol=1e-6)
    # with the Tukey kernel: the same answer from noise-free points
    found3, _ = point_to_plane_icp(
        source, weights, model, normals, tree, np.eye(4), 0.05, 0.01, iterations=30
    )
    np.testing.assert_allclose(found3, truth, atol=1e-6)
    away = np.eye(4)
    away[:3, 3] = [5.0, 0.0, 0.0]
    same, fitness = point_to_plane_icp(source, weights, model, normals, tree, away, 0.05, 0.01)
    assert fitness == 0.0 and np.array_equal(same, away)
    assert np.allclose(rotation_matrix(np.zeros(3)), np.eye(3))


@settings(max_examples=60, deadline=None)
@given(
    height=st.integers(1, 9),
    width=st.integers(1, 9),
    radius=st.integers(0, 3),
    tolerance=st.sampled_from([None, 0.0, 0.001, 0.005, 0.05]),
    seed=st.integers(0, 2**31 - 1),
)
def test_smooth_depth_equals_a_loop_over_pixels(height, width, radius, tolerance, seed):
    """The frame-to-model ICP's depth smoothing: every pixel equals a per-pixel loop over its
    window (invalid pixels, depth steps, depths below and above 1 m, windows cut by the image
    border), at a given tolerance and at the one estimated from the image itself."""
    from vmap_slam.tracking import SMOOTH_SIGMAS, depth_noise_scale, smooth_depth

    rng = np.random.default_rng(seed)
    depth = rng.choice([0.5, 1.0, 3.0], (height, width)) + rng.normal(0, 0.003, (height, width))
    depth[rng.random((height, width)) < 0.2] = 0.0
    got = smooth_depth(depth, radius, tolerance)
    if tolerance is None:
        tolerance = SMOOTH_SIGMAS * depth_noise_scale(depth)
    expected = np.zeros_like(depth)
    for v in range(height):
        for u in range(width):
            z = depth[v, u]
            if z <= 0:
                continue
            near = [
                depth[j, i]
                for j in range(max(v - radius, 0), min(v + radius + 1, height))
                for i in range(max(u - radius, 0), min(u + radius + 1, width))
                if (j, i) == (v, u)  # (itself, also where the tolerance is 0)
                or (depth[j, i] > 0 and abs(depth[j, i] - z) < tolerance * max(z, 1.0) ** 2)
            ]
            expected[v, u] = np.mean(near)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)


def test_smooth_depth_averages_a_surface_and_keeps_its_edges():
    """On a tilted plane with a 1 m step: without noise the image's own noise estimate is 0 and
    the depth stays as it was; with the noisy scenes' noise the estimate finds it (within 10 %),
    the noise drops to about a third (a 5 x 5 window; a pixel's own noise decides which
    neighbours it averages, so less than fivefold) and no pixel mixes the two sides of the
    step; bad input names what is wrong."""
    from vmap_slam.tracking import depth_noise_scale, smooth_depth

    v, u = np.mgrid[0:60, 0:80].astype(np.float64)
    plane = 2.0 + 0.004 * u + 0.002 * v
    plane[:, 40:] += 1.0  # a depth edge
    assert depth_noise_scale(plane) < 1e-9
    np.testing.assert_array_equal(smooth_depth(plane, 2), plane)
    np.testing.assert_allclose(smooth_depth(plane, 2, 0.005)[2:-2, 2:38], plane[2:-2, 2:38])
    rng = np.random.default_rng(0)
    sigma = 0.0015 * (1 + plane**2)  # the noisy scenes' depth noise
    noise = sigma * rng.normal(size=plane.shape)
    scale = depth_noise_scale(plane + noise)
    assert 0.9 < scale / np.median(sigma / plane**2) < 1.1, scale
    smoothed = smooth_depth(plane + noise, 2)
    before = np.std(noise[5:-5, 5:35])
    after = np.std((smoothed - plane)[5:-5, 5:35])
    assert after < 0.45 * before, (before, after)  # measured 0.37
    assert np.all(np.abs(smoothed - plane - noise) < 0.2)  # no pixel took the other side's depth
    assert np.array_equal(smooth_depth(np.zeros((3, 4)), 2), np.zeros((3, 4)))
    assert depth_noise_scale(np.zeros((3, 4))) == 0.0
    with pytest.raises(ValueError, match="radius"):
        smooth_depth(plane, -1)
    with pytest.raises(ValueError, match="tolerance"):
        smooth_depth(plane, 2, -0.1)
    with pytest.raises(ValueError, match=r"\[H, W\]"):
        smooth_depth(plane[None], 2)
    with pytest.raises(ValueError, match=r"\[H, W\]"):
        depth_noise_scale(plane[None])
