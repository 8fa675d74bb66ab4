"""vMAP's object bounds and keyframe store: boxes, hysteresis, sharing, pruning, batched sampling."""

import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from batchfield.losses import OTHER, THIS, UNKNOWN
from batchfield.rays import PinholeCamera
from vmap_slam.bounds import Box3D, ObjectBounds, fit_box
from vmap_slam.data.frames import Frame
from vmap_slam.keyframes import KeyframeStore, SurfaceCoverage, frame_boxes, near_depth, prune


def rotation(yaw: float, pitch: float = 0.0) -> np.ndarray:
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    return rz @ ry


def box_surface(half, rot, centre, n=4000, seed=0):
    """Points on the faces of a box."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1, 1, (n, 3))
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = np.sign(p[np.arange(n), axis])
    return (p * half) @ rot.T + centre


@settings(max_examples=25, deadline=None)
@given(st.floats(0.1, 1.4), st.floats(-0.5, 0.5))
def test_obb_recovers_a_rotated_box(yaw, pitch):
    half, rot, centre = np.array([0.6, 0.25, 0.1]), rotation(yaw, pitch), np.array([1.0, 2.0, 0.5])
    pts = box_surface(half, rot, centre)
    box = fit_box(pts, "obb", min_extent=0.0)
    assert box.contains(pts, 1e-9).all()
    assert np.allclose(box.rotation @ box.rotation.T, np.eye(3)) and np.linalg.det(box.rotation) > 0
    match = np.abs(box.rotation.T @ rot)  # axes up to order and sign: a permutation matrix
    assert np.allclose(match.max(0), 1, atol=0.01) and np.allclose(match.max(1), 1, atol=0.01)
    order = match.argmax(0)
    assert np.allclose(box.half[order], half, atol=0.02)
    assert np.allclose(box.centre, centre, atol=0.02)
    aabb = fit_box(pts, "aabb", min_extent=0.0)
    assert aabb.contains(pts, 1e-9).all() and box.volume <= aabb.volume * 1.0001


def test_min_extent_and_bad_points():
    box = fit_box(np.array([[1.0, 2.0, 3.0]]), "obb", min_extent=0.1)
    assert np.allclose(box.half, 0.05) and np.allclose(box.centre, [1, 2, 3])
    with pytest.raises(ValueError, match=r"non-empty \[N, 3\]"):
        fit_box(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="box kind"):
        fit_box(np.zeros((1, 3)), "sphere")
    b = ObjectBounds(voxel_size=0.01)
    assert not b.add(np.full((5, 3), np.nan)) and b.box is None  # no valid depth: no box
    assert not b.add(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="voxel_size"):
        ObjectBounds(voxel_size=0)


def test_bounds_merge_downsample_and_hysteresis():
    half, rot = np.array([0.5, 0.2, 0.2]), rotation(0.6)
    b = ObjectBounds(voxel_size=0.02, min_extent=0.1, kind="obb", hysteresis=0.1)
    assert b.add(box_surface(half, rot, np.zeros(3), seed=1))
    first = b.box.rotation.copy()
    n = len(b)
    keys = np.floor(b.points / 0.02).astype(np.int64)
    assert len(np.unique(keys, axis=0)) == n, "one point per voxel"
    # more views of the same object: the box does not flip to a nearly equal fit
    for seed in range(2, 6):
        b.add(
            box_surface(half, rot, np.zeros(3), seed=seed)
            + np.random.default_rng(seed).normal(0, 0.003, 3)
        )
        assert np.array_equal(b.box.rotation, first)
    assert not b.add(b.points[:10]), "points in filled voxels add nothing"
    # a state round trip
    c = ObjectBounds(voxel_size=0.02, min_extent=0.1, kind="obb")
    c.load_state_dict(b.state_dict())
    assert np.array_equal(c.points, b.points) and np.array_equal(c.box.rotation, b.box.rotation)


def test_box_helpers():
    box = Box3D(rotation(np.pi / 2), np.array([1.0, 0, 0]), np.array([0.5, 0.1, 0.1]))
    lo, hi = box.aabb()
    assert np.allclose(lo, [0.9, -0.5, -0.1]) and np.allclose(hi, [1.1, 0.5, 0.1])
    move = np.eye(4)
    move[:3, 3] = [0, 0, 2]
    moved = box.transformed(move)
    assert np.allclose(moved.centre, [1, 0, 2]) and moved.contains(np.array([[1.0, 0.4, 2.0]]))[0]
    assert len(box.corners()) == 8 and box.contains(box.corners(), 1e-9).all()


# ----------------------------------------------------------------------------------- keyframes
CAM = PinholeCamera(fx=20.0, fy=20.0, cx=15.5, cy=11.5, width=32, height=24)


def make_frame(index: int, seed: int) -> Frame:
    rng = np.random.default_rng(seed)
    inst = np.zeros((24, 32), np.int32)
    for obj in (1, 2, 3):
        y, x = rng.integers(0, 16), rng.integers(0, 20)
        h, w = rng.integers(4, 9), rng.integers(4, 12)
        if rng.random() < 0.8:
            inst[y : y + h, x : x + w] = obj
    inst[rng.random((24, 32)) < 0.05] = -1
    pose = np.eye(4)
    pose[:3, 3] = rng.normal(0, 1, 3)
    pose[:3, :3] = rotation(rng.uniform(0, 6), rng.uniform(-1, 1))
    return Frame(
        rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
        rng.uniform(0.5, 3, (24, 32)).astype(np.float32),
        inst,
        np.zeros((24, 32), np.int32),
        pose,
        CAM,
        index,
        float(index),
    )


def test_frame_boxes_and_prune():
    inst = np.zeros((24, 32), np.int32)
    inst[2:12, 0:20] = 5
    assert frame_boxes(inst, scale=0.2) == {5: (1, 13, 0, 22)}
    assert frame_boxes(inst, min_pixels=20) == {}
    assert frame_boxes(np.full((4, 4), -1)) == {}  # only unknown pixels: no boxes
    kfs = list(range(30))
    prune(kfs, 20, torch.Generator().manual_seed(0))
    assert len(kfs) == 20 and kfs[-2:] == [28, 29] and kfs == sorted(kfs)
    with pytest.raises(ValueError, match="at least 2"):
        prune(kfs, 1, torch.Generator())


def test_store_shares_frames_and_memory_is_independent_of_objects():
    store = KeyframeStore(buffer=3)
    for i in range(40):
        k = store.insert(make_frame(i, i))
        for owner in range(1, 201):  # 200 objects all keyframing the same frames
            store.add_keyframe(owner, k, every=5)
        store.add_keyframe(0, k, every=10)
        store.release()
        assert all(len(v) <= 3 for v in store.keyframes.values())
    referenced = {store.live_frame}.union(*store.keyframes.values())
    assert set(store.frames) == set(store.rows) == referenced
    # memory: one row per distinct frame kept (every 5th frame + the live one), not one per
    # (object, keyframe) pair as in vMAP's released code (200 × 3 copies here)
    assert len(store) <= 40 // 5 + 1 and store.capacity <= 16
    assert store.window(1, 3) == [*store.keyframes[1][-2:], store.live_frame]
    released = next(k for k in range(40) if k not in store)
    with pytest.raises(KeyError, match="not in the store"):
        store.add_keyframe(1, released, every=1)
    with pytest.raises(ValueError, match="image size"):
        store.insert(
            Frame(
                np.zeros((12, 16, 3), np.uint8),
                np.ones((12, 16), np.float32),
                np.zeros((12, 16), np.int32),
                np.zeros((12, 16), np.int32),
                np.eye(4),
                CAM.scaled(0.5),
                99,
                0.0,
            )
        )


def near_reference(depth: np.ndarray, guard: int, min_depth: float = 0.0) -> np.ndarray:
    """:func:`near_depth` pixel by pixel: the smallest depth > min_depth in the window."""
    H, W = depth.shape
    out = np.full((H, W), np.inf)
    for y in range(H):
        for x in range(W):
            win = depth[max(0, y - guard) : y + guard + 1, max(0, x - guard) : x + guard + 1]
            valid = win[win > min_depth]
            if len(valid):
                out[y, x] = valid.min()
    return out


@settings(max_examples=40, deadline=None)
@given(
    st.integers(0, 10_000),
    st.integers(1, 9),
    st.integers(1, 9),
    st.integers(0, 3),
    st.floats(0.0, 0.5),
    st.integers(1, 3),
)
def test_near_depth_equals_a_per_pixel_reference(seed, H, W, guard, invalid, batch):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.2, 4, (batch, H, W)).astype(np.float32)
    depth[rng.random((batch, H, W)) < invalid] = 0  # invalid pixels never count
    got = near_depth(torch.from_numpy(depth), guard, min_depth=0.3).numpy()
    for b in range(batch):
        np.testing.assert_array_equal(got[b], near_reference(depth[b], guard, 0.3))
    one = near_depth(torch.from_numpy(depth[0]), guard, min_depth=0.3).numpy()
    np.testing.assert_array_equal(one, got[0])  # [H, W] as [1, H, W]


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 40), st.booleans(), st.integers(0, 2))
def test_batched_sampling_equals_a_per_ray_reference(seed, n, whole, guard):
    """Every sampled ray is a pixel of a window frame inside the owner's box, and its depth, colour,
    direction, state and near depth (the smallest within ``guard`` pixels) are that pixel's
    (checked ray by ray)."""
    store = KeyframeStore(buffer=4, guard=guard)
    frames = [store.insert(make_frame(i, seed + i)) for i in range(4)]
    near = {k: near_reference(store.frames[k].depth, guard) for k in frames}
    owners = [0, 1, 2, 3] if whole else [1, 2, 3]
    windows = [frames[: 1 + (o % 4)] for o in owners]
    out = store.sample(owners, windows, n, torch.Generator().manual_seed(seed), whole_image=whole)
    for i, (owner, window) in enumerate(zip(owners, windows)):
        usable = [k for k in window if whole or owner in store.boxes[k]]
        assert bool(out.kept[i]) == bool(usable)
        if not usable:
            continue
        per_frame = {k: 0 for k in usable}
        for j in range(n):
            o, d = out.origins[i, j].double(), out.dirs[i, j].double()
            # which frame: the one whose camera centre is the ray origin
            k = next(k for k in usable if np.allclose(store.frames[k].pose[:3, 3], o, atol=1e-5))
            per_frame[k] += 1
            f = store.frames[k]
            d_cam = torch.from_numpy(f.pose[:3, :3].T) @ d
            assert abs(float(d_cam[2]) - 1) < 1e-5  # unit z: ray parameters are depths
            u = round(float(d_cam[0]) * CAM.fx + CAM.cx)
            v = round(float(d_cam[1]) * CAM.fy + CAM.cy)
            y0, y1, x0, x1 = (0, 24, 0, 32) if whole else store.boxes[k][owner]
            assert y0 <= v < y1 and x0 <= u < x1
            assert float(out.depth[i, j]) == float(f.depth[v, u])
            if guard:
                assert float(out.near_depth[i, j]) == float(near[k][v, u])
            else:
                assert out.near_depth is None
            assert torch.equal(out.rgb[i, j], torch.from_numpy(f.rgb[v, u]).float() / 255)
            inst = int(f.instance[v, u])
            expected = THIS if inst == owner else (UNKNOWN if inst < 0 else OTHER)
            assert int(out.state[i, j]) == expected
        counts = list(per_frame.values())
        assert max(counts) - min(counts) <= 1, "rays spread evenly over the usable frames"
    if guard:
        rows = [len(owners) - 1, 0]  # reordered: select keeps the near depths with their rays
        picked = out.select(rows)
        assert torch.equal(picked.near_depth, out.near_depth[rows])
    with pytest.raises(ValueError, match="owners but"):
        store.sample([1], [], n, torch.Generator())
    with pytest.raises(ValueError, match="guard must be >= 0"):
        KeyframeStore(guard=-1)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 40), st.sampled_from([0.25, 0.5, 1.0]))
def test_rays_on_the_mask_equal_a_per_ray_reference(seed, n, share):
    """``sample(on_mask=share)``: ray by ray, every chosen ray (``floor((j+1)·share) >
    floor(j·share)``) takes the first of the candidate pixels of its box that is the owner's,
    drawn from the generator after the uniform ones, and keeps its uniform pixel when none is;
    the other rays are exactly those of ``on_mask=0``, which is ``sample`` without it."""
    store = KeyframeStore(buffer=4)
    frames = [store.insert(make_frame(i, seed + i)) for i in range(4)]
    owners = [1, 2, 3]
    windows = [frames[: 1 + (o % 4)] for o in owners]
    C = 3
    plain = store.sample(owners, windows, n, torch.Generator().manual_seed(seed))
    zero = store.sample(owners, windows, n, torch.Generator().manual_seed(seed), on_mask=0.0)
    for name in ("origins", "dirs", "depth", "rgb", "state"):
        assert torch.equal(getattr(plain, name), getattr(zero, name)), name
    out = store.sample(
        owners, windows, n, torch.Generator().manual_seed(seed), on_mask=share, candidates=C
    )
    gen = torch.Generator().manual_seed(seed)
    r1 = torch.rand(len(owners), n, 2, generator=gen)
    r2 = torch.rand(len(owners), n, C, 2, generator=gen)

    def pixel(r, box):
        y0, y1, x0, x1 = box
        v = min(y0 + int((r[0] * (y1 - y0)).long()), max(y1 - 1, 0))
        u = min(x0 + int((r[1] * (x1 - x0)).long()), max(x1 - 1, 0))
        return v, u

    on_mask_rays = 0
    for i, (owner, window) in enumerate(zip(owners, windows)):
        usable = [k for k in window if owner in store.boxes[k]]
        assert bool(out.kept[i]) == bool(usable)
        if not usable:
            continue
        for j in range(n):
            k = usable[j * len(usable) // n]
            f, box = store.frames[k], store.boxes[k][owner]
            v, u = pixel(r1[i, j], box)
            if np.floor((j + 1) * share) > np.floor(j * share):
                on_mask_rays += 1
                for c in range(C):
                    vc, uc = pixel(r2[i, j, c], box)
                    if f.instance[vc, uc] == owner:
                        v, u = vc, uc
                        break
            assert float(out.depth[i, j]) == float(f.depth[v, u]), (i, j)
            assert torch.equal(out.rgb[i, j], torch.from_numpy(f.rgb[v, u]).float() / 255)
            inst = int(f.instance[v, u])
            assert int(out.state[i, j]) == (
                THIS if inst == owner else UNKNOWN if inst < 0 else OTHER
            )
            assert torch.allclose(out.origins[i, j].double(), torch.from_numpy(f.pose[:3, 3]))
    if share == 1.0:
        assert on_mask_rays == n * int(out.kept.sum())
    for bad in ({"on_mask": 1.5}, {"on_mask": -0.1}, {"candidates": 0}):
        with pytest.raises(ValueError, match="on_mask must be a share"):
            store.sample(owners, windows, n, torch.Generator(), **bad)


def test_rays_on_the_mask_raise_the_share_of_the_objects_own_pixels():
    """An object filling a small part of its box: with ``on_mask=0.5`` about half the rays land
    on it (at most (1 - f)^8 of the chosen ones miss), against its share f of the box without."""
    store = KeyframeStore(buffer=2)
    inst = np.zeros((24, 32), np.int32)
    inst[2:22, 4:6] = 1  # a thin leg: 2 px wide
    inst[2:4, 4:28] = 1  # and a thin top: a box of 20 x 24 px, the object 13 % of it
    frame = make_frame(0, 0)
    k = store.insert(dataclasses.replace(frame, instance=inst))
    share = lambda out: float((out.state == THIS).float().mean())  # noqa: E731
    base = store.sample([1], [[k]], 4000, torch.Generator().manual_seed(0))
    more = store.sample([1], [[k]], 4000, torch.Generator().manual_seed(0), on_mask=0.5)
    assert 0.05 < share(base) < 0.2
    assert share(more) > 0.5 * (1 - 0.87**8) + 0.5 * share(base) - 0.03


def test_store_state_round_trip():
    store = KeyframeStore(buffer=3, guard=1)
    for i in range(6):
        k = store.insert(make_frame(i, i))
        store.add_keyframe(1, k, every=2)
        store.release()
    again = KeyframeStore(buffer=3, guard=1)
    again.load_state_dict(store.state_dict())
    assert again.keyframes == store.keyframes and again.live_frame == store.live_frame
    assert again.count == store.count and set(again.frames) == set(store.frames)
    a = store.sample([1], [store.window(1, 3)], 16, torch.Generator().manual_seed(1))
    b = again.sample([1], [again.window(1, 3)], 16, torch.Generator().manual_seed(1))
    for name in ("origins", "dirs", "depth", "rgb", "state", "kept", "near_depth"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    window = store.window(1, 3)
    assert a.far == b.far == max(float(store.frames[k].depth.max()) for k in window)


def _voxels(points: np.ndarray, voxel: float) -> set[tuple[int, int, int]]:
    return {tuple(v) for v in np.floor(points / voxel).astype(np.int64).tolist()}


@settings(max_examples=40, deadline=None)
@given(
    st.integers(0, 2**31 - 1),
    st.integers(0, 3),
    st.sampled_from([0.02, 0.05]),
    st.floats(-50.0, 50.0),
)
def test_surface_coverage_matches_a_per_voxel_reference(seed, keyframes, voxel, offset):
    """``new_share`` = the share of the frame's voxels with no keyframe point in their 3 x 3 x 3
    block, computed voxel by voxel in Python."""
    rng = np.random.default_rng(seed)
    cov = SurfaceCoverage(voxel)
    marked: set[tuple[int, int, int]] = set()
    for _ in range(keyframes):
        pts = rng.uniform(-0.3, 0.3, (int(rng.integers(0, 60)), 3)) + offset
        cov.add(7, pts)
        marked |= _voxels(pts, voxel)
    frame = rng.uniform(-0.4, 0.4, (int(rng.integers(0, 80)), 3)) + offset
    cells = _voxels(frame, voxel)
    new = [
        c
        for c in cells
        if not any(
            (c[0] + a, c[1] + b, c[2] + d) in marked
            for a in (-1, 0, 1)
            for b in (-1, 0, 1)
            for d in (-1, 0, 1)
        )
    ]
    expected = 0.0 if not cells else (1.0 if not marked else len(new) / len(cells))
    assert cov.new_share(7, frame) == pytest.approx(expected, abs=1e-12)
    assert cov.new_share(8, frame) == (1.0 if cells else 0.0)  # owners are apart
    again = SurfaceCoverage()
    again.load_state_dict(cov.state_dict())
    assert again.new_share(7, frame) == cov.new_share(7, frame)
    with pytest.raises(ValueError, match="voxel"):
        SurfaceCoverage(0.0)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 20), st.integers(1, 7), st.integers(0, 2**31 - 1))
def test_spread_window_holds_the_live_frame_the_latest_keyframe_and_random_others(n, size, seed):
    store = KeyframeStore(buffer=32)
    store.keyframes[1] = list(range(0, 3 * n, 3))
    store.live_frame = 3 * n + 1
    kfs = store.keyframes[1]
    latest = store.window(1, size)
    assert latest == [*(kfs[-(size - 1) :] if size > 1 else []), store.live_frame]
    g = torch.Generator().manual_seed(seed)
    seen = set()
    for _ in range(60):
        w = store.window(1, size, g)
        assert w[-1] == store.live_frame and len(w) == len(set(w)) == len(latest)
        assert set(w[:-1]) <= set(kfs) and w[:-1] == sorted(w[:-1])
        if size >= 2 and kfs:
            assert kfs[-1] in w  # the latest keyframe is always there
        seen |= set(w[:-1])
    if size >= 3 and kfs:  # every keyframe is drawn now and then
        assert seen == set(kfs)
    assert store.window(2, size, g) == [store.live_frame]  # an owner with no keyframes yet


def test_a_forced_keyframe_skips_the_interval_but_not_a_repeat():
    store = KeyframeStore(buffer=4)
    k0, k1 = store.insert(make_frame(0, 0)), store.insert(make_frame(1, 1))
    assert store.add_keyframe(1, k0, every=25)
    assert not store.add_keyframe(1, k1, every=25)
    assert store.add_keyframe(1, k1, every=25, force=True)
    assert not store.add_keyframe(1, k1, every=25, force=True)  # already its last keyframe
    assert store.keyframes[1] == [k0, k1]
