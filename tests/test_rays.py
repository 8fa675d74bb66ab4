"""Rays and ray–box intersection against brute-force references."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from batchfield.rays import (
    PinholeCamera,
    camera_rays,
    pinhole_directions,
    pixel_directions,
    ray_aabb_intersect,
    ray_obb_intersect,
    transform_points,
    transform_rays,
)

seeds = st.integers(0, 2**31 - 1)


def random_rotation(g, dtype=torch.float64):
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=dtype))
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def max_abs(x):
    return x.abs().max().item() if x.numel() else 0.0


def brute_force(o, d, inside, t_max=20.0, steps=40001):
    """First and last t in [0, t_max] at which ``inside(o + t d)`` holds, by dense sampling."""
    t = torch.linspace(0, t_max, steps, dtype=o.dtype)
    p = o.unsqueeze(-2) + t.unsqueeze(-1) * d.unsqueeze(-2)  # [..., T, 3]
    ins = inside(p)
    hit = ins.any(-1)
    idx = torch.arange(steps).expand_as(ins)
    first = torch.where(ins, idx, steps).amin(-1).clamp_max(steps - 1)
    last = torch.where(ins, idx, -1).amax(-1).clamp_min(0)
    return t[first], t[last], hit, t_max / (steps - 1)


@st.composite
def rays_and_boxes(draw):
    g = torch.Generator().manual_seed(draw(seeds))
    K, R = draw(st.integers(1, 4)), draw(st.integers(1, 12))
    o = torch.randn(K, R, 3, generator=g, dtype=torch.float64) * 3
    d = torch.randn(K, R, 3, generator=g, dtype=torch.float64)
    # zero direction components and origins inside boxes must work too
    zero = torch.rand(K, R, 3, generator=g) < 0.2
    d = torch.where(zero, torch.zeros_like(d), d)
    d[..., 2] = torch.where(d.abs().sum(-1) == 0, torch.ones_like(d[..., 2]), d[..., 2])
    centre = torch.randn(K, 3, generator=g, dtype=torch.float64)
    half = torch.rand(K, 3, generator=g, dtype=torch.float64) * 2 + 0.1
    if draw(st.booleans()):
        o[:, 0] = centre  # one origin inside each box
    return o, d, centre, half, g


@given(case=rays_and_boxes())
def test_ray_aabb_matches_dense_sampling(case):
    o, d, centre, half, _ = case
    near, far, hit = ray_aabb_intersect(o, d, centre - half, centre + half)
    lo, hi = (centre - half).unsqueeze(1).unsqueeze(2), (centre + half).unsqueeze(1).unsqueeze(2)
    t_first, t_last, bf_hit, dt = brute_force(o, d, lambda p: ((p >= lo) & (p <= hi)).all(-1))
    tol = 2 * dt * 1.0 + 1e-9
    # skip grazing hits that dense sampling cannot resolve and hits beyond the sampled range
    clear = ((far - near > 4 * dt) & (far < 19.0)) | ~hit
    assert torch.equal(hit[clear], bf_hit[clear])
    both = hit & bf_hit & clear & (far < 19.0)
    assert max_abs(near[both] - t_first[both]) <= tol
    assert max_abs(far[both] - t_last[both]) <= tol
    assert (near >= 0).all() and (far >= near).all()
    assert torch.equal(near[~hit], torch.zeros_like(near[~hit]))


@given(case=rays_and_boxes())
def test_ray_obb_matches_dense_sampling_and_aabb_when_axis_aligned(case):
    o, d, centre, half, g = case
    K = centre.shape[0]
    pose = torch.eye(4, dtype=torch.float64).repeat(K, 1, 1)
    pose[:, :3, 3] = centre
    for k in range(K):
        pose[k, :3, :3] = random_rotation(g)
    near, far, hit = ray_obb_intersect(o, d, pose, half)
    rot = pose[:, :3, :3].view(K, 1, 1, 3, 3)

    def inside(p):
        local = ((p - centre.view(K, 1, 1, 3)).unsqueeze(-2) @ rot).squeeze(-2)
        return (local.abs() <= half.view(K, 1, 1, 3)).all(-1)

    t_first, t_last, bf_hit, dt = brute_force(o, d, inside)
    clear = ((far - near > 4 * dt) & (far < 19.0)) | ~hit
    assert torch.equal(hit[clear], bf_hit[clear])
    both = hit & bf_hit & clear & (far < 19.0)
    assert max_abs(near[both] - t_first[both]) <= 2 * dt + 1e-9
    assert max_abs(far[both] - t_last[both]) <= 2 * dt + 1e-9
    # with identity rotations the OBB test is the AABB test
    pose[:, :3, :3] = torch.eye(3, dtype=torch.float64)
    a = ray_obb_intersect(o, d, pose, half)
    b = ray_aabb_intersect(o, d, centre - half, centre + half)
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y)


def test_shared_rays_for_all_boxes_and_per_box_rays_agree():
    g = torch.Generator().manual_seed(0)
    o, d = torch.randn(6, 3, generator=g), torch.randn(6, 3, generator=g)
    lo, hi = -torch.rand(3, 3, generator=g), torch.rand(3, 3, generator=g)
    shared = ray_aabb_intersect(o, d, lo, hi)
    per_box = ray_aabb_intersect(o.expand(3, 6, 3), d.expand(3, 6, 3), lo, hi)
    for x, y in zip(shared, per_box):
        assert torch.equal(x, y)
    assert shared[0].shape == (3, 6)


def test_pixel_rays_z_depth_convention_round_trip():
    cam = PinholeCamera(fx=600.0, fy=600.0, cx=599.5, cy=339.5, width=1200, height=680).scaled(0.1)
    dirs = camera_rays(cam, dtype=torch.float64)
    assert dirs.shape == (68, 120, 3) and (dirs[..., 2] == 1).all()
    depth = torch.rand(68, 120, dtype=torch.float64) * 3 + 0.5
    points = dirs * depth.unsqueeze(-1)  # camera-frame points
    uv = points[..., :2] / points[..., 2:] * torch.tensor(
        [cam.fx, cam.fy], dtype=torch.float64
    ) + torch.tensor([cam.cx, cam.cy], dtype=torch.float64)
    v, u = torch.meshgrid(
        torch.arange(68.0, dtype=torch.float64),
        torch.arange(120.0, dtype=torch.float64),
        indexing="ij",
    )
    torch.testing.assert_close(uv[..., 0], u)
    torch.testing.assert_close(uv[..., 1], v)
    # world transform keeps depth · direction = point
    g = torch.Generator().manual_seed(1)
    pose = torch.eye(4, dtype=torch.float64)
    pose[:3, :3] = random_rotation(g)
    pose[:3, 3] = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    o, dw = transform_rays(pose, dirs.reshape(-1, 3))
    world = o + dw * depth.reshape(-1, 1)
    expected = points.reshape(-1, 3) @ pose[:3, :3].T + pose[:3, 3]
    torch.testing.assert_close(world, expected)


def test_transform_rays_batched_over_frames():
    poses = torch.eye(4).repeat(5, 1, 1)
    poses[:, :3, 3] = torch.arange(15.0).view(5, 3)
    dirs = torch.randn(7, 3)
    o, d = transform_rays(poses, dirs)
    assert o.shape == d.shape == (5, 7, 3)
    assert torch.equal(o[3, 0], torch.tensor([9.0, 10.0, 11.0]))
    torch.testing.assert_close(d[2], dirs)


@given(seeds, st.integers(1, 4), st.integers(1, 6))
def test_transform_points_equals_one_transform_at_a_time(seed, k, n):
    """Batched over transforms (torch) and for numpy arrays: each point moved by its own
    transform, as a per-transform, per-point loop computes it."""
    g = torch.Generator().manual_seed(seed)
    m = torch.eye(4, dtype=torch.float64).repeat(k, 1, 1)
    for i in range(k):
        m[i, :3, :3] = random_rotation(g)
    m[:, :3, 3] = torch.randn(k, 3, generator=g, dtype=torch.float64)
    p = torch.randn(k, n, 3, generator=g, dtype=torch.float64)
    out = transform_points(m, p)
    for i in range(k):
        for j in range(n):
            torch.testing.assert_close(out[i, j], m[i, :3, :3] @ p[i, j] + m[i, :3, 3])
    np.testing.assert_allclose(
        transform_points(m.numpy(), p.numpy()), out.numpy(), rtol=1e-12, atol=1e-12
    )
    grid = torch.randn(2, 5, 3, generator=g, dtype=torch.float64)  # one transform, any shape
    torch.testing.assert_close(
        transform_points(m[0], grid)[1, 4], m[0, :3, :3] @ grid[1, 4] + m[0, :3, 3]
    )


def test_transform_points_refuses_mixed_kinds_and_shapes():
    with pytest.raises(ValueError, match=r"\[\.\.\., 4, 4\]"):
        transform_points(torch.eye(3), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="N, 3"):
        transform_points(torch.eye(4), torch.zeros(2, 2))
    with pytest.raises(TypeError, match="numpy"):
        transform_points(torch.eye(4), np.zeros((2, 3)))
    with pytest.raises(TypeError, match="tensor"):
        transform_points(np.eye(4), torch.zeros(2, 3))


def test_scaled_camera_keeps_pixel_centres():
    cam = PinholeCamera(600.0, 600.0, 599.5, 339.5, 1200, 680)
    small = cam.scaled(0.25)
    # the centre of the full image's pixel block (4u .. 4u+3) maps to small pixel u
    u_full = torch.tensor([4 * 10 + 1.5])
    d_full = pixel_directions(cam, u_full, torch.tensor([339.5]))
    d_small = pixel_directions(small, torch.tensor([10.0]), torch.tensor([small.cy]))
    torch.testing.assert_close(d_full, d_small)


def test_bad_inputs():
    with pytest.raises(ValueError, match="focal lengths"):
        PinholeCamera(0.0, 1.0, 0.0, 0.0, 2, 2)
    with pytest.raises(ValueError, match="width and height"):
        PinholeCamera(1.0, 1.0, 0.0, 0.0, 0, 2)
    with pytest.raises(ValueError, match="same shape"):
        pixel_directions(PinholeCamera(1.0, 1.0, 0.0, 0.0, 2, 2), torch.zeros(2), torch.zeros(3))
    with pytest.raises(ValueError, match=r"\[\.\.\., 4, 4\]"):
        transform_rays(torch.eye(3), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="box_min must not exceed"):
        ray_aabb_intersect(torch.zeros(1, 3), torch.ones(1, 3), torch.ones(1, 3), torch.zeros(1, 3))
    with pytest.raises(ValueError, match="do not match 2 boxes"):
        ray_aabb_intersect(
            torch.zeros(3, 1, 3), torch.ones(3, 1, 3), torch.zeros(2, 3), torch.ones(2, 3)
        )
    with pytest.raises(ValueError, match=r"half_extents must be \[1, 3\]"):
        ray_obb_intersect(
            torch.zeros(1, 3), torch.ones(1, 3), torch.eye(4).unsqueeze(0), torch.ones(2, 3)
        )
    with pytest.raises(ValueError, match="non-negative"):
        ray_obb_intersect(
            torch.zeros(1, 3), torch.ones(1, 3), torch.eye(4).unsqueeze(0), -torch.ones(1, 3)
        )


def test_obb_example_value():
    pose = torch.eye(4).unsqueeze(0)
    c = s = math.sqrt(0.5)
    pose[0, :2, :2] = torch.tensor([[c, -s], [s, c]])
    near, far, hit = ray_obb_intersect(
        torch.tensor([[-5.0, 0, 0]]), torch.tensor([[1.0, 0, 0]]), pose, torch.ones(1, 3)
    )
    assert hit.item()
    assert (
        abs(near.item() - (5 - math.sqrt(2))) < 1e-5 and abs(far.item() - (5 + math.sqrt(2))) < 1e-5
    )


@given(
    n=st.integers(1, 40),
    seed=st.integers(0, 2**16),
    dtype=st.sampled_from([torch.float32, torch.float64]),
)
def test_pinhole_directions_per_ray_equal_one_camera_per_ray(n, seed, dtype):
    """Per-ray intrinsics give, ray by ray, exactly what ``pixel_directions`` gives for that
    ray's own camera (integer and fractional pixel coordinates)."""
    g = torch.Generator().manual_seed(seed)
    k = torch.rand(n, 4, generator=g, dtype=torch.float64) * torch.tensor([400.0, 400, 320, 240])
    k[:, :2] += 10  # focal lengths > 0
    k = k.to(dtype)
    u = torch.randint(0, 640, (n,), generator=g)
    v = torch.randint(0, 480, (n,), generator=g)
    out = pinhole_directions(k, u, v)
    for i in range(n):
        cam = PinholeCamera(*(float(c) for c in k[i]), 640, 480)
        one = pixel_directions(cam, u[i : i + 1].to(dtype), v[i : i + 1].to(dtype))[0]
        assert torch.equal(out[i], one), i
