"""The vMAP example's data: the synthetic scene's ground truth and the Replica-format reader."""

import json
import shutil

import numpy as np
import pytest
import torch

from batchfield.mesh import Mesh

pytest.importorskip("PIL")
pytest.importorskip("skimage")


from vmap_slam.data import PRESETS, PrefetchLoader, ReplicaReader, generate
from vmap_slam.data.frames import Frame
from vmap_slam.data.replica import write_replica_frame
from vmap_slam.data.synthetic import load_scene, scene_room_sdf


@pytest.fixture(scope="module")
def tiny3(tmp_path_factory):
    """The tiny preset at seed 3 (the session's ``tiny`` is seed 0)."""
    return generate("tiny", seed=3, out=tmp_path_factory.mktemp("tiny3"))


def world_points(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    cam = frame.camera
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    valid = frame.depth > 0
    z = frame.depth[valid].astype(np.float64)
    x = (u[valid] - cam.cx) / cam.fx * z
    y = (v[valid] - cam.cy) / cam.fy * z
    p_cam = np.stack([x, y, z], -1)
    return p_cam @ frame.pose[:3, :3].T + frame.pose[:3, 3], frame.instance[valid]


def test_depth_back_projects_onto_the_true_surfaces(tiny3):
    scene = load_scene(tiny3)
    reader = ReplicaReader(tiny3)
    assert len(reader) == 20
    room = scene_room_sdf(scene)
    errors, seen = [], set()
    for frame in reader:
        pts, inst = world_points(frame)
        p = torch.from_numpy(pts)
        sdf = torch.full((len(p),), np.inf, dtype=torch.float64)
        bg = torch.from_numpy(inst == 0)
        sdf[bg] = room(p[bg]).abs()
        for obj in scene.objects:
            sel = torch.from_numpy(inst == obj.instance)
            if bool(sel.any()):
                sdf[sel] = obj.sdf(p[sel]).abs()  # each pixel lies on its own object's surface
                seen.add(obj.instance)
        errors.append(sdf)
    err = torch.cat(errors)
    assert torch.isfinite(err).all(), "every pixel's instance exists in the scene"
    assert err.median() < 0.002  # 16-bit depth in millimetres bounds the error
    assert seen, "objects are visible"


def test_every_instance_has_a_mesh_on_its_surface(tiny3):
    meta = json.loads((tiny3 / "scene.json").read_text())
    scene = load_scene(tiny3)
    ids_in_images = set()
    for frame in ReplicaReader(tiny3):
        ids_in_images |= set(np.unique(frame.instance).tolist())
    ids_in_images.discard(0)
    by_id = {o["instance"]: o for o in meta["objects"]}
    assert ids_in_images <= set(by_id)
    for obj in scene.objects:
        path = tiny3 / by_id[obj.instance]["mesh"]
        verts = Mesh.read_ply(path).vertices.astype(np.float64)
        n = len(verts)
        assert n > 50
        assert obj.sdf(torch.from_numpy(verts)).abs().max() < 0.005  # within half a 1 cm voxel
    assert (tiny3 / "meshes" / "background.ply").exists()


def test_generation_is_cached_and_deterministic(tiny3, tmp_path):
    stamp = (tiny3 / "rgb" / "rgb_0.png").stat().st_mtime_ns
    assert generate("tiny", seed=3, out=tiny3) == tiny3
    assert (tiny3 / "rgb" / "rgb_0.png").stat().st_mtime_ns == stamp
    again = generate("tiny", seed=3, out=tmp_path / "again")
    a, b = ReplicaReader(tiny3)[5], ReplicaReader(again)[5]
    assert (
        np.array_equal(a.rgb, b.rgb)
        and np.array_equal(a.depth, b.depth)
        and np.array_equal(a.instance, b.instance)
    )


def test_reader_maps_unknown_and_background_classes(tmp_path, tiny3):
    seq = tmp_path / "seq"
    shutil.copytree(tiny3, seq)
    frame = ReplicaReader(seq)[0]
    inst = frame.instance.copy()
    inst[:2, :2] = -1  # an unknown band
    cls = frame.semantic.copy()
    obj = int(inst.max())
    cls[inst == obj] = 40  # pretend the object is floor: merged into the background
    write_replica_frame(
        seq, 0, {"rgb": frame.rgb, "depth": frame.depth, "instance": inst, "semantic": cls}
    )
    back = ReplicaReader(seq)[0]
    assert (back.instance[:2, :2] == -1).all()
    assert not (back.instance == obj).any()


def test_prefetch_loader_keeps_order_and_reports_errors(tiny3, tmp_path):
    reader = ReplicaReader(tiny3)
    frames = list(PrefetchLoader(reader, indices=[4, 2, 9], depth=2))
    assert [f.index for f in frames] == [4, 2, 9]
    seq = tmp_path / "broken"
    shutil.copytree(tiny3, seq)
    (seq / "depth" / "depth_1.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match=r"depth_1\.png"):
        list(PrefetchLoader(ReplicaReader(seq)))


def test_reader_errors_name_the_file(tmp_path, tiny3):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ReplicaReader(tmp_path / "nowhere")
    seq = tmp_path / "seq"
    shutil.copytree(tiny3, seq)
    (seq / "rgb" / "rgb_19.png").unlink()
    with pytest.raises(ValueError, match="19 images in rgb/ but 20 poses"):
        ReplicaReader(seq)
    shutil.rmtree(seq)
    shutil.copytree(tiny3, seq)
    lines = (seq / "traj_w_c.txt").read_text().splitlines()
    lines[3] = " ".join(["2"] * 16)
    (seq / "traj_w_c.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match="line 4: pose is not a rigid"):
        ReplicaReader(seq)
    shutil.rmtree(seq)
    shutil.copytree(tiny3, seq)
    from PIL import Image

    Image.fromarray(np.zeros((48, 64), np.uint8)).save(seq / "depth" / "depth_2.png")
    with pytest.raises(ValueError, match=r"depth_2\.png must be a 16-bit image"):
        ReplicaReader(seq)[2]
    Image.fromarray(np.zeros((10, 10, 3), np.uint8)).save(seq / "rgb" / "rgb_3.png")
    with pytest.raises(ValueError, match="frame 3 is 10x10, the camera is 64x48"):
        ReplicaReader(seq)[3]
    shutil.rmtree(seq / "semantic_class")
    with pytest.raises(FileNotFoundError, match="missing folder semantic_class"):
        ReplicaReader(seq)


def test_frame_validates_its_arrays(tiny3):
    f = ReplicaReader(tiny3)[0]
    with pytest.raises(ValueError, match="depth must be float32"):
        Frame(f.rgb, f.depth.astype(np.float64), f.instance, f.semantic, f.pose, f.camera, 0, 0.0)
    bad = f.pose.copy()
    bad[0, 0] = 3
    with pytest.raises(ValueError, match="not a rigid"):
        Frame(f.rgb, f.depth, f.instance, f.semantic, bad, f.camera, 0, 0.0)


def test_realism_knobs(tmp_path):
    from vmap_slam.data.synthetic import Realism

    knobs = Realism(
        depth_noise=0.002,
        depth_dropout=0.02,
        mask_noise=0.5,
        unknown_band=True,
        shuffle_ids=True,
        miss_rate=0.1,
        spurious_rate=0.5,
        pose_noise=0.005,
    )
    root = generate("tiny", seed=3, out=tmp_path / "noisy", realism=knobs)
    clean = generate("tiny", seed=3, out=tmp_path / "clean")
    noisy_r, clean_r = ReplicaReader(root), ReplicaReader(clean)
    gt_poses = np.loadtxt(root / "traj_gt.txt").reshape(-1, 4, 4)
    np.testing.assert_allclose(gt_poses, clean_r.poses, atol=1e-9)
    assert 1e-4 < np.abs(noisy_r.poses[:, :3, 3] - gt_poses[:, :3, 3]).mean() < 0.02
    from PIL import Image

    changed_ids = unknown = dropped = 0
    for i in range(len(clean_r)):
        a, b = clean_r[i], noisy_r[i]
        both = (a.depth > 0) & (b.depth > 0)
        err = np.abs(a.depth[both] - b.depth[both])
        assert 0.0005 < np.median(err) < 0.02
        dropped += int(((a.depth > 0) & (b.depth == 0)).sum())
        unknown += int((b.instance == -1).sum())
        gt = np.asarray(Image.open(root / "gt_instance" / f"gt_instance_{i}.png")).astype(np.int32)
        assert np.array_equal(gt, a.instance), "the exact ids are kept beside the shuffled ones"
        obj = (gt > 0) & (b.instance > 0)
        changed_ids += int((gt[obj] != b.instance[obj]).sum())
        np.testing.assert_array_equal(
            a.semantic[(b.instance == a.instance) & (a.instance > 0)],
            b.semantic[(b.instance == a.instance) & (a.instance > 0)],
        )
    assert dropped > 0 and unknown > 0 and changed_ids > 0
    # same knobs and seed: the cache is reused; the clean folder is untouched
    assert generate("tiny", seed=3, out=root, realism=knobs) == root
    assert not (clean / "gt_instance").exists()


def test_oriented_boxes_hold_their_objects(tiny3):
    meta = json.loads((tiny3 / "scene.json").read_text())
    scene = load_scene(tiny3)
    assert len(scene.objects) == len(meta["objects"])
    for entry in meta["objects"]:
        rot = np.asarray(entry["box_rotation"])
        np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-9)
        # sample points on the object's surface via its mesh and check they lie inside the box
        verts = Mesh.read_ply(tiny3 / entry["mesh"]).vertices.astype(np.float64)
        local = (verts - np.asarray(entry["box_centre"])) @ rot
        assert (np.abs(local) <= np.asarray(entry["box_half_extents"]) + 0.02).all()


def test_capsule_parts_render_exactly():
    from vmap_slam.data.synthetic import Part, _pose

    part = Part("capsule", [0.1, 0.2], _pose(0.0, 0.0, 0.0, 0.3, 0.7))
    o = torch.tensor([[2.0, 0.0, 0.02], [2.0, 5.0, 0.0]], dtype=torch.float64)
    d = torch.tensor([[-1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]], dtype=torch.float64)
    t = part.intersect(o, d)
    assert torch.isfinite(t[0]) and not torch.isfinite(t[1])
    assert part.sdf(o[:1] + t[:1, None] * d[:1]).abs().item() < 1e-6


def test_generator_writes_held_out_views(tiny3):
    novel = ReplicaReader(tiny3 / "novel")
    mapped = ReplicaReader(tiny3)
    assert len(novel) == PRESETS["tiny"].novel_views and novel.camera == mapped.camera
    # a second trajectory: no held-out camera sits where a mapped one did
    gaps = np.linalg.norm(novel.poses[:, None, :3, 3] - mapped.poses[None, :, :3, 3], axis=-1)
    assert gaps.min() > 0.1
    frame = novel[0]
    assert (frame.depth > 0).mean() > 0.9 and frame.rgb.std() > 5
