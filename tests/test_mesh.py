"""Meshing many fields: analytic shapes come out within one voxel of the truth."""

import math

import numpy as np
import pytest
import torch

pytest.importorskip("skimage")

from hypothesis import given, settings
from hypothesis import strategies as st

from batchfield.mesh import (
    Mesh,
    cut_faces_seen_through,
    grid_resolution,
    keep_faces_near,
    mesh_fields,
    query_points,
)


def rotation_z(angle):
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def boxes(centres, angles):
    pose = torch.eye(4).repeat(len(centres), 1, 1)
    for k, (c, a) in enumerate(zip(centres, angles)):
        pose[k, :3, :3] = rotation_z(a)
        pose[k, :3, 3] = torch.tensor(c)
    return pose


def test_spheres_in_oriented_boxes_within_one_voxel():
    centres = [[1.0, 2.0, 0.5], [-1.0, 0.0, 0.0]]
    radii = torch.tensor([0.4, 0.7])
    pose = boxes(centres, [0.3, -1.1])
    half = torch.tensor([[0.6, 0.6, 0.6], [1.0, 0.9, 0.8]])
    c = torch.tensor(centres)

    def field(x):
        d = (x - c.unsqueeze(1)).norm(dim=-1)
        return torch.sigmoid((radii.view(2, 1) - d) * 200)

    meshes = mesh_fields(field, pose, half, resolution=48, colour=False)
    for k, m in enumerate(meshes):
        voxel = float((2 * half[k] / 47).max())
        dist = np.linalg.norm(m.vertices - np.asarray(centres[k]), axis=1)
        assert np.abs(dist - radii[k].item()).max() <= voxel
        assert len(m.faces) > 100 and m.faces.max() < len(m.vertices)


def test_box_shape_and_vertex_colours():
    pose = boxes([[0.0, 0.0, 0.0]], [0.7])
    half = torch.ones(1, 3)
    rot = pose[0, :3, :3]

    def field(x):
        local = x @ rot  # into the box frame
        inside = (0.5 - local.abs().amax(-1)) * 100
        colour = (x + 2) / 4  # a colour that varies with position
        return torch.sigmoid(inside), colour

    (mesh,) = mesh_fields(field, pose, half, voxel_size=0.04, max_resolution=64)
    local = mesh.vertices @ rot.numpy()
    assert np.abs(np.abs(local).max(axis=1) - 0.5).max() <= 0.04
    np.testing.assert_allclose(mesh.colours, (mesh.vertices + 2) / 4, atol=1e-6)


def test_fill_cavities_removes_closed_bubbles_and_keeps_open_ones():
    """Model 0: a solid ball (r 0.8) with a closed bubble (r 0.3) inside; model 1: the same
    ball with a tunnel from the bubble to the outside (an open cavity). Filling drops the bubble's
    surface in model 0 only; every model comes out as when meshed alone."""
    pose = boxes([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], [0.0, 0.4])
    half = torch.ones(2, 3)

    def field(x):
        r = x.norm(dim=-1)
        solid = torch.minimum(0.8 - r, r - 0.3)  # > 0 in the shell between the two spheres
        tunnel = 0.15 - x[..., :2].norm(dim=-1)  # a cylinder along z, through model 1's shell
        tunnel = torch.where(x[..., 2] > 0, tunnel, torch.full_like(tunnel, -1.0))
        open_ = torch.minimum(solid, -tunnel)
        return torch.sigmoid(torch.stack([solid[0], open_[1]]) * 200)

    plain = mesh_fields(field, pose, half, resolution=56, colour=False)
    filled = mesh_fields(field, pose, half, resolution=56, colour=False, fill_cavities=True)
    voxel = 2 / 55
    r_plain = np.linalg.norm(plain[0].vertices, axis=1)
    assert (r_plain < 0.5).any()  # the bubble's surface is there without filling
    r_filled = np.linalg.norm(filled[0].vertices, axis=1)
    assert np.abs(r_filled - 0.8).max() <= voxel  # only the outer sphere is left
    # the open cavity is seen from outside: its surface stays
    np.testing.assert_array_equal(filled[1].vertices, plain[1].vertices)
    assert (np.linalg.norm(filled[1].vertices, axis=1) < 0.5).any()
    # batched = per model
    for k in range(2):
        one = lambda x, k=k: field(x.expand(2, -1, -1))[k : k + 1]  # noqa: E731
        (alone,) = mesh_fields(
            one, pose[k : k + 1], half[k : k + 1], resolution=56, colour=False, fill_cavities=True
        )
        np.testing.assert_array_equal(alone.vertices, filled[k].vertices)
        np.testing.assert_array_equal(alone.faces, filled[k].faces)


def test_closed_by_a_second_field_fills_a_hollow_open_into_it():
    """A ball whose hollow opens downwards into a floor (z < -0.55): filling alone keeps the
    hollow (it reaches the box's boundary through the floor), filling closed by the floor drops
    it; the floor itself is never meshed; closed_by needs fill_cavities."""
    pose = torch.eye(4).unsqueeze(0)
    half = torch.ones(1, 3)

    def ball(x):
        r = x.norm(dim=-1)
        shell = torch.minimum(0.8 - r, r - 0.4)
        hole = 0.2 - x[..., :2].norm(dim=-1)  # a vertical tunnel below the hollow, to the floor
        hole = torch.where(x[..., 2] < 0, hole, torch.full_like(hole, -1.0))
        return torch.sigmoid(torch.minimum(shell, -hole) * 200)

    def floor(x):
        return torch.sigmoid((-0.55 - x[..., 2]) * 200)

    kw = dict(resolution=56, colour=False, fill_cavities=True)
    (alone,) = mesh_fields(ball, pose, half, **kw)
    (closed,) = mesh_fields(ball, pose, half, closed_by=floor, **kw)
    assert (np.linalg.norm(alone.vertices, axis=1) < 0.5).any()  # open: kept
    r = np.linalg.norm(closed.vertices, axis=1)
    assert not (r < 0.5).any() and closed.vertices[:, 2].min() > -0.81  # no hollow, no floor
    # the mouth of the tunnel, where the ball meets the floor, is not the hollow: still meshed
    assert (closed.vertices[:, 2] < -0.5).any()
    with pytest.raises(ValueError, match="closed_by"):
        mesh_fields(ball, pose, half, resolution=8, colour=False, closed_by=floor)


def test_empty_field_gives_empty_mesh_and_warning():
    with pytest.warns(UserWarning, match="never crosses"):
        (mesh,) = mesh_fields(
            lambda x: torch.zeros(x.shape[:2]),
            torch.eye(4).unsqueeze(0),
            torch.ones(1, 3),
            resolution=8,
            colour=False,
        )
    assert mesh.is_empty and mesh.vertices.shape == (0, 3)
    # named fields, and whether the field is empty or full there
    with pytest.warns(
        UserWarning, match=r"object 7 never crosses occupancy 0\.5 .*everywhere above"
    ):
        mesh_fields(
            lambda x: torch.ones(x.shape[:2]),
            torch.eye(4).unsqueeze(0),
            torch.ones(1, 3),
            resolution=8,
            colour=False,
            names=["object 7"],
        )
    with pytest.raises(ValueError, match="2 names for 1 fields"):
        mesh_fields(
            lambda x: x[..., 0],
            torch.eye(4).unsqueeze(0),
            torch.ones(1, 3),
            resolution=4,
            colour=False,
            names=["a", "b"],
        )


def test_queries_are_chunked_and_bounded():
    calls = []

    def field(x):
        calls.append(tuple(x.shape))
        return torch.sigmoid((0.5 - x.norm(dim=-1)) * 50)

    res = torch.tensor([[20, 20, 20], [10, 12, 14]])
    mesh_fields(
        field,
        torch.eye(4).repeat(2, 1, 1),
        torch.ones(2, 3),
        resolution=res,
        points_per_call=2000,
        colour=False,
    )
    assert all(shape[0] == 2 and shape[1] <= 1000 for shape in calls)
    assert len(calls) == math.ceil(8000 / 1000)


def test_query_points_with_ragged_sets():
    pts = [torch.rand(5, 3), torch.rand(0, 3), torch.rand(3, 3)]
    occ = query_points(lambda x: x.sum(-1), pts, chunk_points=2)
    for p, o in zip(pts, occ):
        torch.testing.assert_close(o, p.sum(-1))


def test_grid_resolution_and_errors():
    res = grid_resolution(torch.tensor([[0.05, 1.0, 10.0]]), 0.1, max_resolution=50)
    assert res.tolist() == [[8, 21, 50]]
    with pytest.raises(ValueError, match="exactly one"):
        mesh_fields(lambda x: x[..., 0], torch.eye(4).unsqueeze(0), torch.ones(1, 3))
    with pytest.raises(ValueError, match="half_extents"):
        mesh_fields(lambda x: x[..., 0], torch.eye(4).unsqueeze(0), torch.zeros(1, 3), resolution=8)
    with pytest.raises(ValueError, match="returned occupancy"):
        mesh_fields(lambda x: x[0], torch.eye(4).unsqueeze(0), torch.ones(1, 3), resolution=8)


def test_ply_round_trip(tmp_path):
    v = np.random.default_rng(0).random((4, 3)).astype(np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    c = np.random.default_rng(1).random((4, 3)).astype(np.float32)
    path = Mesh(v, f, c).write_ply(tmp_path / "m.ply")
    data = path.read_bytes()
    header, body = data.split(b"end_header\n")
    assert b"element vertex 4" in header and b"element face 2" in header
    verts = np.frombuffer(body[: 4 * 15], dtype=np.dtype([("p", "<f4", 3), ("c", "u1", 3)]))
    np.testing.assert_array_equal(verts["p"], v)
    np.testing.assert_array_equal(verts["c"], np.round(c * 255).astype(np.uint8))
    faces = np.frombuffer(body[4 * 15 :], dtype=np.dtype([("n", "u1"), ("i", "<i4", 3)]))
    np.testing.assert_array_equal(faces["i"], f)
    back = Mesh.read_ply(path)
    np.testing.assert_array_equal(back.vertices, v)
    np.testing.assert_array_equal(back.faces, f)
    np.testing.assert_allclose(back.colours, np.round(c * 255) / 255, atol=1e-6)
    plain = Mesh.read_ply(Mesh(v, f).write_ply(tmp_path / "plain.ply"))
    assert plain.colours is None and len(plain.faces) == 2
    (tmp_path / "bad.ply").write_bytes(data[:-5])
    with pytest.raises(ValueError, match="truncated"):
        Mesh.read_ply(tmp_path / "bad.ply")


@settings(max_examples=60, deadline=None)
@given(
    n_verts=st.integers(0, 12),
    n_faces=st.integers(0, 16),
    n_points=st.integers(0, 6),
    radius=st.floats(0.05, 2.0),
    coloured=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_keep_faces_near_matches_a_per_face_loop(
    n_verts, n_faces, n_points, radius, coloured, seed
):
    rng = np.random.default_rng(seed)
    verts = rng.uniform(-1, 1, (max(n_verts, 3), 3)).astype(np.float32)
    faces = rng.integers(0, len(verts), (n_faces, 3)).astype(np.int64)
    colours = rng.uniform(0, 1, verts.shape).astype(np.float32) if coloured else None
    pts = rng.uniform(-1, 1, (n_points, 3))
    mesh = Mesh(verts, faces, colours)
    out = keep_faces_near(mesh, torch.from_numpy(pts), radius)
    # reference: one face at a time, brute-force distances
    kept = []
    for f in faces:
        c = verts[f].astype(np.float64).mean(0)
        if n_points and min(float(np.linalg.norm(c - p)) for p in pts) <= radius:
            kept.append(f)
    # the kept faces, as vertex positions (and colours), in order
    assert len(out.faces) == len(kept)
    for f_out, f_ref in zip(out.faces, kept):
        np.testing.assert_array_equal(out.vertices[f_out], verts[f_ref])
        if coloured:
            np.testing.assert_array_equal(out.colours[f_out], colours[f_ref])
    # only the vertices the kept faces use, in their original order
    used = sorted({int(i) for f in kept for i in f})
    np.testing.assert_array_equal(out.vertices, verts[used])
    assert (out.colours is None) == (not coloured)
    assert mesh.faces.shape == (n_faces, 3)  # the input is left as it was


def test_keep_faces_near_on_a_meshed_sphere_and_its_errors():
    def sphere(x):
        return torch.sigmoid((0.5 - x.norm(dim=-1)) * 50)

    (mesh,) = mesh_fields(sphere, torch.eye(4)[None], torch.ones(1, 3), resolution=32, colour=False)
    cap = np.array([[0.0, 0.0, 0.5]])  # an observation at the top of the sphere
    near = keep_faces_near(mesh, cap, 0.2)
    assert 0 < len(near.faces) < len(mesh.faces)
    assert np.linalg.norm(near.vertices - cap, axis=1).max() < 0.2 + 0.1  # centroid range + a face
    assert keep_faces_near(mesh, cap, 5.0).faces.shape == mesh.faces.shape
    assert keep_faces_near(mesh, np.zeros((0, 3)), 1.0).is_empty
    with pytest.raises(ValueError, match=r"points must be \[P, 3\], got \(4,\)"):
        keep_faces_near(mesh, np.zeros(4), 1.0)
    with pytest.raises(ValueError, match="non-finite"):
        keep_faces_near(mesh, np.full((1, 3), np.nan), 1.0)
    assert keep_faces_near(mesh, cap, np.float32(5.0)).faces.shape == mesh.faces.shape
    for bad in (0.0, -1.0, float("inf"), float("nan"), "1", True, None):
        with pytest.raises(ValueError, match="max_distance"):
            keep_faces_near(mesh, cap, bad)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """A camera-to-world pose at ``eye`` looking at ``target`` (x right, y down, z forward)."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    up = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, eye
    return pose


@settings(max_examples=60, deadline=None)
@given(
    n_faces=st.integers(0, 14),
    n_views=st.integers(1, 3),
    window=st.integers(0, 2),
    margin=st.floats(0.01, 0.5),
    holes=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_cut_faces_seen_through_matches_a_per_face_loop(
    n_faces, n_views, window, margin, holes, seed
):
    rng = np.random.default_rng(seed)
    verts = rng.uniform(-1, 1, (3 * max(n_faces, 1), 3)).astype(np.float32)
    faces = rng.integers(0, len(verts), (n_faces, 3)).astype(np.int64)
    H, W = 9, 12
    poses = np.stack([look_at(rng.uniform(-3, 3, 3) + np.array([0.0, 0.0, 3.0]), rng.uniform(-0.3, 0.3, 3))
                      for _ in range(n_views)])  # fmt: skip
    K = np.tile([10.0, 10.0, (W - 1) / 2, (H - 1) / 2], (n_views, 1))
    depths = rng.uniform(0.5, 6.0, (n_views, H, W)).astype(np.float32)
    if holes:
        depths[rng.uniform(size=depths.shape) < 0.2] = 0.0
    out = cut_faces_seen_through(Mesh(verts, faces), depths, poses, K, margin, window=window)
    kept = []
    for f in faces:  # reference: one face and one view at a time
        c = verts[f].astype(np.float64).mean(0)
        free = False
        for v in range(n_views):
            p = np.linalg.inv(poses[v]) @ np.append(c, 1.0)
            if p[2] <= 0:
                continue
            u = round(K[v, 0] * p[0] / p[2] + K[v, 2])
            r = round(K[v, 1] * p[1] / p[2] + K[v, 3])
            if not (0 <= u <= W - 1 and 0 <= r <= H - 1):
                continue
            patch = depths[
                v, max(r - window, 0) : r + window + 1, max(u - window, 0) : u + window + 1
            ]
            if (patch > 0).all() and patch.min() > p[2] + margin:
                free = True
        if not free:
            kept.append(f)
    assert len(out.faces) == len(kept)
    for f_out, f_ref in zip(out.faces, kept):
        np.testing.assert_array_equal(out.vertices[f_out], verts[f_ref])


def test_cut_faces_seen_through_keeps_the_unseen_back_of_a_sphere():
    """A sphere meshed and seen from one side: the front is within the margin of the depth, the
    back is behind it, and a spurious sheet in front of it is cut."""
    from batchfield.rays import PinholeCamera, camera_rays

    cam = PinholeCamera(40.0, 40.0, 31.5, 23.5, 64, 48)
    pose = look_at(np.array([0.0, -2.0, 0.0]), np.zeros(3))
    rays = camera_rays(cam, dtype=torch.float64).reshape(-1, 3).numpy()
    o = pose[:3, 3]
    world = rays @ pose[:3, :3].T  # z-unit directions: a ray's parameter is its z-depth
    b = world @ o
    c = o @ o - 0.25
    disc = b * b - (world * world).sum(1) * c
    t = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (world * world).sum(1), 5.0)
    depth = t.reshape(1, 48, 64)
    sphere = mesh_fields(
        lambda p: torch.sigmoid((0.5 - p.norm(dim=-1)) * 50),
        torch.eye(4)[None], torch.full((1, 3), 0.6), voxel_size=0.03, colour=False,
    )[0]  # fmt: skip
    sheet_v = np.array([[-0.3, -1.2, -0.3], [0.3, -1.2, -0.3], [0.0, -1.2, 0.3]], np.float32)
    both = Mesh(
        np.concatenate([sphere.vertices, sheet_v]),
        np.concatenate([sphere.faces, [[len(sphere.vertices) + i for i in range(3)]]]),
    )
    K = np.array([[cam.fx, cam.fy, cam.cx, cam.cy]])
    kept = cut_faces_seen_through(both, depth, pose[None], K, margin=0.05)
    assert len(kept.faces) == len(sphere.faces)  # every face of the sphere, not the sheet
    assert not np.isclose(kept.vertices[:, 1], -1.2).any()
    with pytest.raises(ValueError, match="margin"):
        cut_faces_seen_through(both, depth, pose[None], K, margin=0)
    with pytest.raises(ValueError, match="camera_to_world"):
        cut_faces_seen_through(both, depth, pose, K, margin=0.05)
