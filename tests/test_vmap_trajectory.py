"""Trajectory errors (ATE, RPE) against per-frame loops and their invariances."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vmap_slam.trajectory import align_rigid, ate, rpe, trajectory_errors


def random_pose(rng: np.random.Generator, shift: float = 1.0) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = q, rng.normal(size=3) * shift
    return m


def random_trajectory(rng: np.random.Generator, n: int) -> np.ndarray:
    poses = [random_pose(rng)]
    for _ in range(n - 1):
        step = random_pose(rng, 0.05)
        poses.append(poses[-1] @ step)
    return np.stack(poses)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(3, 12))
def test_ate_is_invariant_to_a_rigid_motion_of_the_estimate(seed, n):
    rng = np.random.default_rng(seed)
    true = random_trajectory(rng, n)
    noisy = true.copy()
    noisy[:, :3, 3] += rng.normal(size=(n, 3)) * 0.01
    moved = random_pose(rng, 5.0) @ noisy
    a, b = ate(noisy, true), ate(moved, true)
    for key in a:
        assert math.isclose(a[key], b[key], rel_tol=1e-6, abs_tol=1e-9), key
    assert ate(true, true)["rmse"] < 1e-9
    assert ate(moved, true, align=False)["rmse"] > 0.0


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(2, 12), st.integers(1, 3))
def test_rpe_equals_a_loop_over_frame_pairs_and_ignores_a_global_motion(seed, n, delta):
    rng = np.random.default_rng(seed)
    true = random_trajectory(rng, n)
    est = np.stack([p @ random_pose(rng, 0.01) for p in true])
    got = rpe(est, true, delta)
    trans, rot = [], []
    for i in range(n - delta):
        e = np.linalg.inv(np.linalg.inv(true[i]) @ true[i + delta]) @ (
            np.linalg.inv(est[i]) @ est[i + delta]
        )
        trans.append(np.linalg.norm(e[:3, 3]))
        rot.append(math.degrees(math.acos(min(1.0, max(-1.0, (np.trace(e[:3, :3]) - 1) / 2)))))
    if trans:
        assert math.isclose(got["trans_rmse"], math.sqrt(np.mean(np.square(trans))), rel_tol=1e-9)
        assert math.isclose(got["rot_rmse_deg"], math.sqrt(np.mean(np.square(rot))), rel_tol=1e-6)
    moved = rpe(random_pose(rng, 3.0) @ est, true, delta)
    assert math.isclose(moved["trans_rmse"], got["trans_rmse"], rel_tol=1e-6, abs_tol=1e-12)


def test_ate_of_one_known_offset_and_the_alignment():
    true = np.stack([np.eye(4)] * 4)
    true[:, :3, 3] = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    est = true.copy()
    est[1, 0, 3] += 0.02  # one frame 2 cm off, no alignment
    result = ate(est, true, align=False)
    assert math.isclose(result["max"], 0.02) and math.isclose(result["rmse"], 0.01)
    T = align_rigid(true[:, :3, 3], true[:, :3, 3] @ np.diag([1.0, -1.0, -1.0]))
    np.testing.assert_allclose(T[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    flat = trajectory_errors(est, true)
    assert set(flat) == {"ate_rmse", "ate_mean", "ate_max", "rpe_trans_rmse", "rpe_rot_rmse_deg"}


def test_bad_trajectories_are_named():
    with pytest.raises(ValueError, match="estimated must be camera-to-world poses"):
        ate(np.eye(4), np.eye(4)[None])
    with pytest.raises(ValueError, match="2 estimated and 3 true"):
        ate(np.stack([np.eye(4)] * 2), np.stack([np.eye(4)] * 3))
    bad = np.stack([np.eye(4)] * 2)
    bad[1, 0, 3] = np.nan
    with pytest.raises(ValueError, match="true holds a non-finite pose"):
        rpe(np.stack([np.eye(4)] * 2), bad, 1)
    with pytest.raises(ValueError, match="delta must be >= 1"):
        rpe(bad[:1], bad[:1] * 0 + np.eye(4), 0)
