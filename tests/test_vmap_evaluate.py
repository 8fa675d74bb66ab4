"""Reconstruction metrics: exact nearest neighbours, known answers, cropping, PLY reading."""

import json
import struct
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip("scipy")


from batchfield.mesh import Mesh
from vmap_slam.bounds import Box3D
from vmap_slam.evaluate import (
    GroundTruth,
    add_common_means,
    evaluate,
    format_table,
    load_ground_truth,
    load_reconstruction,
    point_metrics,
    read_any_ply,
    read_obj,
    sample_surface,
)


def quad(z=0.0, size=1.0, x0=0.0):
    v = np.array([[x0, 0, z], [x0 + size, 0, z], [x0 + size, size, z], [x0, size, z]], np.float32)
    return Mesh(v, np.array([[0, 1, 2], [0, 2, 3]]))


def cube(centre, half):
    c = np.array(centre, np.float32)
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T
    v = c + signs * np.float32(half)
    faces = []
    for axis in range(3):
        for side in (0, 1):
            idx = [i for i in range(8) if (signs[i, axis] > 0) == side]
            a, b, cc, d = idx[0], idx[1], idx[3], idx[2]
            faces += [[a, b, cc], [a, cc, d]]
    return Mesh(v.astype(np.float32), np.array(faces))


def test_a_mesh_against_itself_and_shifted_by_2cm():
    plane = quad(size=1.0)
    same = point_metrics(sample_surface(plane, 50_000, 0), sample_surface(plane, 50_000, 0))
    assert same == {
        "accuracy": 0.0,
        "completion": 0.0,
        "completion_ratio_1cm": 1.0,
        "completion_ratio_5cm": 1.0,
    }
    shifted = quad(z=0.02)
    m = point_metrics(sample_surface(shifted, 100_000, 1), sample_surface(plane, 100_000, 2))
    assert m["accuracy"] == pytest.approx(0.02, abs=5e-4)
    assert m["completion"] == pytest.approx(0.02, abs=5e-4)
    assert m["completion_ratio_1cm"] == 0.0 and m["completion_ratio_5cm"] == 1.0


def test_sampling_is_area_weighted_and_seeded():
    big, small = quad(size=2.0), quad(size=1.0, x0=5.0)
    both = Mesh(
        np.concatenate([big.vertices, small.vertices]),
        np.concatenate([big.faces, small.faces + 4]),
    )
    pts = sample_surface(both, 50_000, 3)
    assert (pts[:, 0] >= 5).mean() == pytest.approx(1 / 5, abs=0.01)  # area 1 of 5
    assert np.array_equal(pts, sample_surface(both, 50_000, 3))
    with pytest.raises(ValueError, match="empty"):
        sample_surface(Mesh(), 10)


def test_object_level_crops_to_the_enlarged_box_and_reports_unobserved():
    obj_a, obj_b = cube([0, 0, 0.5], 0.2), cube([3, 0, 0.5], 0.2)
    floor = Mesh(
        np.array([[-5, -5, 0.29], [5, -5, 0.29], [5, 5, 0.29], [-5, 5, 0.29]], np.float32),
        np.array([[0, 1, 2], [0, 2, 3]]),
    )
    gt = GroundTruth(
        {1: obj_a, 2: obj_b},
        {
            1: Box3D(np.eye(3), np.array([0, 0, 0.5]), np.full(3, 0.2)),
            2: Box3D(np.eye(3), np.array([3, 0, 0.5]), np.full(3, 0.2)),
        },
        {1: "box", 2: "box"},
        floor,
    )
    # a scene reconstruction holding object 1 exactly and the floor, but not object 2
    from vmap_slam.evaluate import merge

    scene = merge([obj_a, floor])
    r = evaluate({}, scene, gt, scene_samples=20_000, object_samples=5_000)
    assert r["unobserved"] == [2] and set(r["objects"]) == {1}
    # the floor's faces reach outside the enlarged box, so they are cropped away: object 1 is
    # scored against itself (different samples: the point-to-point floor of ~half the spacing)
    assert r["objects"][1]["accuracy"] < 0.01 and r["objects"][1]["completion_ratio_1cm"] > 0.9
    alone = evaluate({1: obj_a}, Mesh(), gt, object_samples=5_000)
    assert (
        alone["objects"][1]["accuracy"] == 0.0
        and alone["objects"][1]["completion_ratio_1cm"] == 1.0
    )
    assert r["scene"]["completion_ratio_5cm"] < 1.0  # object 2 is missing from the scene
    # per-object meshes are used alone: object 1 has none of its own, so it is unobserved even
    # though the scene holds it (a map's background under an object is not the object)
    r2 = evaluate({2: obj_b}, scene, gt, scene_samples=1000, object_samples=2000)
    assert r2["unobserved"] == [1] and r2["objects"][2]["completion"] < 5e-3
    scene_only = evaluate(
        {2: obj_b}, scene, gt, scene_samples=1000, object_samples=2000, per_object_meshes=False
    )
    assert scene_only["unobserved"] == [2] and set(scene_only["objects"]) == {1}
    table = format_table({"vmap": r2, "nothing": {"scene": None, "object_mean": None}})
    assert table.count("\n") == 3 and "| nothing | — |" in table
    assert r["present"] == 2 and "| 1 of 2 |" in format_table({"r": r})
    # means over the objects both reconstructed: r made only object 1, r2 only object 2
    assert add_common_means({"r": r, "r2": r2}) == []
    assert r["object_mean_common"] is None and r2["object_mean_common"] is None
    shifted_b = Mesh(obj_b.vertices + np.float32([0.02, 0, 0]), obj_b.faces)  # 2 cm off
    both = evaluate({1: obj_a, 2: shifted_b}, scene, gt, scene_samples=1000, object_samples=2000)
    assert add_common_means({"r": r, "both": both}) == [1]
    assert (
        both["object_mean_common"] == {k: both["objects"][1][k] for k in both["object_mean_common"]}
        and both["object_mean_common"] != both["object_mean"]
    )
    assert "| 1 of 2 |" in format_table({"r": r}, mean="object_mean_common")


def write_ply_ascii(path, verts, faces, extra=True):
    lines = [
        "ply",
        "format ascii 1.0",
        f"element vertex {len(verts)}",
        "property float x",
        "property float y",
        "property float z",
    ]
    if extra:
        lines += ["property uchar red", "property uchar green", "property uchar blue"]
    lines += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    for v in verts:
        lines.append(" ".join(map(str, v)) + (" 10 20 30" if extra else ""))
    for f in faces:
        lines.append(f"{len(f)} " + " ".join(map(str, f)))
    Path(path).write_text("\n".join(lines) + "\n")


def test_read_any_ply_ascii_and_big_endian_with_quads(tmp_path):
    verts = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    write_ply_ascii(tmp_path / "a.ply", verts, [[0, 1, 2, 3]])
    m = read_any_ply(tmp_path / "a.ply")
    assert m.faces.tolist() == [[0, 1, 2], [0, 2, 3]] and np.allclose(m.vertices, verts)
    # binary big endian: x y z as doubles, an extra int, faces with an extra per-face property
    head = (
        "ply\nformat binary_big_endian 1.0\nelement vertex 4\nproperty double x\nproperty double y\n"
        "property double z\nproperty int label\nelement face 1\nproperty list uchar int vertex_indices\n"
        "property int object_id\nend_header\n"
    )
    body = b"".join(struct.pack(">dddi", *v, 7) for v in verts)
    body += struct.pack(">B4ii", 4, 0, 1, 2, 3, 42)
    (tmp_path / "b.ply").write_bytes(head.encode() + body)
    b = read_any_ply(tmp_path / "b.ply")
    assert b.faces.tolist() == m.faces.tolist() and np.allclose(b.vertices, verts)
    # our own writer's files read the same
    m.write_ply(tmp_path / "c.ply")
    c = read_any_ply(tmp_path / "c.ply")
    assert np.array_equal(c.faces, m.faces)
    (tmp_path / "bad.ply").write_text("not a ply")
    with pytest.raises(ValueError, match=r"bad\.ply"):
        read_any_ply(tmp_path / "bad.ply")


def write_obj(path, verts, faces, style="plain"):
    """A Wavefront OBJ as trimesh (plain ``f a b c``) or a DCC tool (``f a/t/n``, negative)
    writes it, with normals, texture coordinates and groups to skip."""
    lines = ["# test", "o thing", "mtllib none.mtl"]
    lines += [f"v {x} {y} {z} 0.5 0.5 0.5" for x, y, z in verts]
    lines += ["vn 0 0 1", "vt 0 0", "usemtl m"]
    n = len(verts)
    for f in faces:
        if style == "plain":
            lines.append("f " + " ".join(str(i + 1) for i in f))
        else:
            lines.append("f " + " ".join(f"{i - n}/1/1" for i in f))
    Path(path).write_text("\n".join(lines) + "\n")


def test_read_obj_plain_slashed_negative_and_bad_lines(tmp_path):
    c = cube([0.2, -0.1, 0.4], 0.1)
    for style in ("plain", "slashed"):
        write_obj(tmp_path / f"{style}.obj", c.vertices.tolist(), c.faces.tolist(), style)
        m = read_obj(tmp_path / f"{style}.obj")
        assert m.faces.tolist() == c.faces.tolist()
        assert np.allclose(m.vertices, c.vertices)
    write_obj(tmp_path / "quad.obj", quad().vertices.tolist(), [[0, 1, 2, 3]])
    assert read_obj(tmp_path / "quad.obj").faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    (tmp_path / "bad.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 9\n")
    with pytest.raises(ValueError, match=r"bad\.obj line 3"):
        read_obj(tmp_path / "bad.obj")
    (tmp_path / "empty.obj").write_text("# nothing\n")
    with pytest.raises(ValueError, match=r"empty\.obj.*no vertices"):
        read_obj(tmp_path / "empty.obj")


def test_load_reconstruction_reads_the_released_vmap_codes_meshes(tmp_path):
    """``frame_<n>_obj<id>.obj`` (the released code's ``scene_mesh/``): the newest frame of each
    id is that object's mesh, id 0 (its background) is in the scene only, and scoring such a
    folder gives what the same meshes give as this project's PLYs."""
    released, ours = tmp_path / "scene_mesh", tmp_path / "ours"
    released.mkdir()
    ours.mkdir()
    a, b, floor = cube([0, 0, 0.25], 0.25), cube([2, 0, 0.25], 0.2), quad(0.0, 4.0, -1.0)
    old = cube([0, 0, 0.25], 0.1)  # an older mesh of object 3: must not be used
    write_obj(released / "frame_9_obj3.obj", old.vertices.tolist(), old.faces.tolist())
    write_obj(released / "frame_199_obj3.obj", a.vertices.tolist(), a.faces.tolist())
    write_obj(released / "frame_199_obj5.obj", b.vertices.tolist(), b.faces.tolist(), "slashed")
    write_obj(released / "frame_199_obj0.obj", floor.vertices.tolist(), floor.faces.tolist())
    (released / "frame_x_obj4.obj").write_text("not a mesh of this naming")
    objects, scene = load_reconstruction(released)
    assert sorted(objects) == [3, 5]
    assert np.allclose(objects[3].vertices, a.vertices)
    assert len(scene.faces) == len(a.faces) + len(b.faces) + len(floor.faces)
    for i, m in ((3, a), (5, b)):
        m.write_ply(ours / f"object_{i}.ply")
    floor.write_ply(ours / "background.ply")
    gt = GroundTruth(
        {3: a, 5: b},
        {
            3: Box3D(np.eye(3), np.array([0, 0, 0.25]), np.full(3, 0.25)),
            5: Box3D(np.eye(3), np.array([2, 0, 0.25]), np.full(3, 0.2)),
        },
        background=floor,
    )
    r1 = evaluate(*load_reconstruction(released), gt, scene_samples=2000, object_samples=500)
    r2 = evaluate(*load_reconstruction(ours), gt, scene_samples=2000, object_samples=500)
    assert r1["object_mean"] == r2["object_mean"]
    assert r1["object_mean"]["accuracy"] < 1e-6
    (tmp_path / "nothing").mkdir()
    with pytest.raises(FileNotFoundError, match="frame_<n>_obj<id>"):
        load_reconstruction(tmp_path / "nothing")


def test_ground_truth_readers(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no scene\.json"):
        load_ground_truth(tmp_path)
    # Replica layout: info_semantic.json + per-instance meshes; walls are background
    c = cube([1, 2, 0.5], 0.25)
    write_ply_ascii(tmp_path / "mesh_semantic.ply_3.ply", c.vertices.tolist(), c.faces.tolist())
    write_ply_ascii(
        tmp_path / "mesh_semantic.ply_4.ply", quad().vertices.tolist(), quad().faces.tolist()
    )
    s = np.sin(np.pi / 8)
    info = {
        "objects": [
            {
                "id": 3,
                "class_name": "chair",
                "oriented_bbox": {
                    "abb": {"center": [0, 0, 0], "sizes": [0.5, 0.5, 0.5]},
                    "orientation": {
                        "rotation": [0, 0, s, np.cos(np.pi / 8)],
                        "translation": [1, 2, 0.5],
                    },
                },
            },
            {"id": 4, "class_name": "wall"},
            {"id": 5, "class_name": "lamp"},  # no mesh file: skipped
        ]
    }
    (tmp_path / "info_semantic.json").write_text(json.dumps(info))
    gt = load_ground_truth(tmp_path)
    assert set(gt.objects) == {3} and gt.classes[3] == "chair" and len(gt.background.faces) == 2
    box = gt.boxes[3]
    assert np.allclose(box.centre, [1, 2, 0.5]) and np.allclose(box.half, 0.25)
    assert np.allclose(box.rotation[:, 0], [np.cos(np.pi / 4), np.sin(np.pi / 4), 0])  # 45° yaw


def test_tsdf_fusion_reconstructs_the_observed_surfaces(tmp_path):
    skip_without_open3d()
    from vmap_slam.baselines import tsdf_fusion
    from vmap_slam.data import ReplicaReader, generate

    root = generate("tiny", seed=0, out=tmp_path / "tiny")
    gt = load_ground_truth(root)
    scene, objects = tsdf_fusion(ReplicaReader(root), voxel_size=0.02, truncation=0.06)
    assert not scene.is_empty and set(objects) <= set(gt.objects) and objects
    r = evaluate(objects, scene, gt, scene_samples=20_000, object_samples=5_000)
    # fused surfaces lie on the true ones (accuracy); what was never seen stays a hole
    assert r["scene"]["accuracy"] < 0.05  # coarse 64x48 frames: ~10 cm pixel footprints
    assert r["object_mean"]["accuracy"] < 0.03
    with pytest.raises(ValueError, match="must be > 0"):
        from vmap_slam.baselines import TSDFFusion

        TSDFFusion(voxel_size=0)


def skip_without_open3d() -> None:
    """Skip (with the reason) when Open3D cannot load for *any* reason: missing, or installed
    without its system library (pytest.importorskip only skips a missing module)."""
    from vmap_slam.baselines import open3d_unavailable

    reason = open3d_unavailable()
    if reason is not None:
        pytest.skip(reason)


def test_the_tsdf_test_skips_when_open3d_cannot_load(monkeypatch):
    """The README's test command passes on a machine without libusb: an Open3D that raises
    ImportError (or OSError) on import makes the TSDF tests skip with the reason."""
    import builtins

    from vmap_slam.baselines import TSDFFusion, open3d_unavailable

    real_import = builtins.__import__

    def broken(name, *args, **kwargs):
        if name == "open3d" or name.startswith("open3d."):
            raise ImportError("libusb-1.0.so.0: cannot open shared object file")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", broken)
    monkeypatch.delitem(sys.modules, "open3d", raising=False)
    assert "libusb-1.0.so.0" in open3d_unavailable()
    with pytest.raises(pytest.skip.Exception, match="libusb"):
        skip_without_open3d()
    with pytest.raises(ImportError, match="pip install open3d-cpu"):
        TSDFFusion()


def test_completion_over_the_observed_part_counts_only_what_a_frame_saw():
    """A cube seen by one camera from below its bottom face: a reconstruction of that face alone
    is complete over the observed part and incomplete over the whole."""
    from vmap_slam.evaluate import format_observed, observed_points

    box = cube([0, 0, 2.0], 0.2)
    gt = GroundTruth({1: box}, {1: Box3D(np.eye(3), np.array([0, 0, 2.0]), np.full(3, 0.2))})
    H = W = 64
    f = 40.0
    # z-depth of the bottom face (z = 1.8) seen from the origin looking along +z
    depth = np.full((H, W), 0.0)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    x, y = (u - 31.5) / f * 1.8, (v - 31.5) / f * 1.8
    depth[(np.abs(x) <= 0.2) & (np.abs(y) <= 0.2)] = 1.8
    views = [(depth, np.eye(4), (f, f, 31.5, 31.5))]
    bottom = quad(z=1.8, size=0.4, x0=-0.2)
    bottom.vertices[:, 1] -= 0.2
    r = evaluate({1: bottom}, Mesh(), gt, scene_samples=0, object_samples=6_000, views=views)
    o = r["objects"][1]
    assert 0.1 < o["observed_fraction"] < 0.25  # one face of six
    assert o["completion_observed"] < 0.01 and o["completion_ratio_5cm_observed"] == 1.0
    assert o["completion"] > 0.05
    # the bottom face is seen head-on: all of its observed part is frontal too
    assert o["completion_observed_frontal"] == pytest.approx(o["completion_observed"])
    table = format_observed({"half": r})
    assert table is not None and "| half |" in table
    assert format_observed({"none": evaluate({1: bottom}, Mesh(), gt, scene_samples=0)}) is None
    # points behind the observed surface, or outside the image, are not observed
    pts = np.array([[0.0, 0.0, 1.8], [0.0, 0.0, 2.2], [5.0, 0.0, 1.8]])
    assert observed_points(pts, views).tolist() == [True, False, False]


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from([30.0, 60.0, 75.0, 89.0]))
def test_observed_points_with_an_incidence_limit_match_a_per_point_loop(seed, limit):
    """``observed_points`` with normals and ``max_incidence`` = a per point, per view loop: in
    front, on the image, the pixel's depth within the tolerance, and the surface seen at most
    ``limit`` degrees from head-on."""
    from vmap_slam.evaluate import observed_points

    rng = np.random.default_rng(seed)
    H, W, f = 12, 16, 10.0
    pts = rng.uniform([-1, -1, 1], [1, 1, 3], (40, 3))
    normals = rng.normal(size=(40, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    views = []
    for _ in range(2):
        pose = np.eye(4)
        pose[:3, 3] = rng.normal(0, 0.2, 3)
        depth = rng.uniform(0.5, 3.5, (H, W))
        # put some of the points on the depth map exactly
        cam = pts - pose[:3, 3]
        u = np.rint(f * cam[:, 0] / cam[:, 2] + 7.5).astype(int)
        v = np.rint(f * cam[:, 1] / cam[:, 2] + 5.5).astype(int)
        ok = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (rng.random(40) < 0.6)
        depth[v[ok], u[ok]] = cam[ok, 2]
        views.append((depth, pose, (f, f, 7.5, 5.5)))
    expected = []
    for p, n in zip(pts, normals, strict=True):
        seen = False
        for depth, pose, (fx, fy, cx, cy) in views:
            c = p - pose[:3, 3]
            if c[2] <= 1e-6:
                continue
            u, v = round(fx * c[0] / c[2] + cx), round(fy * c[1] / c[2] + cy)
            if not (0 <= u <= W - 1 and 0 <= v <= H - 1):
                continue
            d = depth[v, u]
            cos = abs(float(np.dot(c / np.linalg.norm(c), n)))
            if d > 0 and abs(d - c[2]) <= 0.03 and cos >= np.cos(np.radians(limit)):
                seen = True
        expected.append(seen)
    got = observed_points(pts, views, normals=normals, max_incidence=limit)
    assert got.tolist() == expected
    assert (got <= observed_points(pts, views)).all()  # a limit only takes points away
    with pytest.raises(ValueError, match="together"):
        observed_points(pts, views, normals=normals)
