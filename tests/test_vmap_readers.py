"""Each dataset format: fixtures written from the synthetic scene, read back by its reader."""

import json
import shutil

import numpy as np
import pytest

pytest.importorskip("PIL")
pytest.importorskip("skimage")
from PIL import Image

from vmap_slam.data import (
    ExternalMasks,
    ExternalPoses,
    ImapReplicaReader,
    ReplicaReader,
    ScanNetReader,
    TumReader,
    generate,
)
from vmap_slam.data.readers import associate, read_tum_trajectory, write_tum_trajectory


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    return list(ReplicaReader(generate("tiny", seed=1, out=tmp_path_factory.mktemp("tiny"))))


def close_rgb(a, b, tol=6.0):
    return np.abs(a.astype(float) - b.astype(float)).mean() < tol


def test_imap_replica_layout(frames, tmp_path):
    (tmp_path / "results").mkdir()
    for f in frames:
        Image.fromarray(f.rgb).save(tmp_path / "results" / f"frame{f.index:06d}.jpg", quality=95)
        d = np.round(f.depth * 6553.5).astype(np.uint16)
        Image.fromarray(d).save(tmp_path / "results" / f"depth{f.index:06d}.png")
    np.savetxt(tmp_path / "traj.txt", np.stack([f.pose.reshape(16) for f in frames]), fmt="%.12f")
    reader = ImapReplicaReader(tmp_path, camera=frames[0].camera)
    assert len(reader) == len(frames)
    g = reader[4]
    assert np.abs(g.depth - frames[4].depth).max() <= 0.5 / 6553.5 + 1e-7
    np.testing.assert_allclose(g.pose, frames[4].pose, atol=1e-9)
    assert close_rgb(g.rgb, frames[4].rgb) and not g.instance.any()
    (tmp_path / "results" / "frame000003.jpg").unlink()
    with pytest.raises(ValueError, match="19 colour images but 20 poses"):
        ImapReplicaReader(tmp_path, camera=frames[0].camera)


def test_scannet_layout(frames, tmp_path):
    for sub in ("color", "depth", "pose", "intrinsic", "instance-filt", "label-filt"):
        (tmp_path / sub).mkdir()
    cam = frames[0].camera
    K = np.eye(4)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = cam.fx, cam.fy, cam.cx, cam.cy
    np.savetxt(tmp_path / "intrinsic" / "intrinsic_depth.txt", K)
    nyu = {40: 2, 93: 1, 31: 22}  # floor, wall, ceiling → NYU40 background classes
    for f in frames:
        big = Image.fromarray(f.rgb).resize((cam.width * 2, cam.height * 2), Image.BILINEAR)
        big.save(tmp_path / "color" / f"{f.index}.jpg", quality=95)  # colour at a higher resolution
        Image.fromarray(np.round(f.depth * 1000).astype(np.uint16)).save(
            tmp_path / "depth" / f"{f.index}.png"
        )
        pose = f.pose if f.index != 5 else np.full((4, 4), -np.inf)  # lost tracking
        np.savetxt(tmp_path / "pose" / f"{f.index}.txt", pose)
        label = np.vectorize(lambda c: nyu.get(int(c), int(c) % 256))(f.semantic).astype(np.uint8)
        Image.fromarray(label).save(tmp_path / "label-filt" / f"{f.index}.png")
        Image.fromarray(f.instance.astype(np.uint8)).save(
            tmp_path / "instance-filt" / f"{f.index}.png"
        )
    with pytest.warns(UserWarning, match="1 of 20 frames dropped: invalid pose"):
        reader = ScanNetReader(tmp_path)
    assert len(reader) == len(frames) - 1 and reader.skipped == 1
    g = reader[5]  # frame 6: the invalid pose of frame 5 is skipped
    assert g.index == 6
    assert np.abs(g.depth - frames[6].depth).max() <= 0.0005 + 1e-7
    assert close_rgb(g.rgb, frames[6].rgb, tol=12.0)
    np.testing.assert_array_equal(g.instance, frames[6].instance)


def test_tum_layout_with_timestamp_association(frames, tmp_path):
    (tmp_path / "rgb").mkdir()
    (tmp_path / "depth").mkdir()
    t0 = 1305031102.0
    rgb_lines, depth_lines = ["# timestamp filename"], ["# timestamp filename"]
    times = []
    for f in frames:
        t = t0 + f.index / 30
        times.append(t)
        Image.fromarray(f.rgb).save(tmp_path / "rgb" / f"{t:.6f}.png")
        Image.fromarray(np.round(f.depth * 5000).astype(np.uint16)).save(
            tmp_path / "depth" / f"{t + 0.01:.6f}.png"
        )
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + 0.01:.6f} depth/{t + 0.01:.6f}.png")  # 10 ms later
    (tmp_path / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (tmp_path / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    write_tum_trajectory(
        tmp_path / "groundtruth.txt", np.array(times) + 0.005, np.stack([f.pose for f in frames])
    )
    reader = TumReader(tmp_path, camera=frames[0].camera)
    assert len(reader) == len(frames)
    g = reader[7]
    np.testing.assert_allclose(g.pose, frames[7].pose, atol=1e-6)
    assert np.abs(g.depth - frames[7].depth).max() <= 0.5 / 5000 + 1e-7
    assert np.array_equal(g.rgb, frames[7].rgb)
    assert abs(g.timestamp - times[7]) < 1e-6
    (tmp_path / "groundtruth.txt").write_text("1.0 0 0 0 0 0 0 1\nbroken line\n")
    with pytest.raises(ValueError, match=r"groundtruth\.txt line 2"):
        TumReader(tmp_path, camera=frames[0].camera)


def test_associate():
    a = np.array([0.0, 1.0, 2.0, 3.05])
    b = np.array([2.01, 0.015, 9.0, 1.0])
    assert associate(a, b, 0.02).tolist() == [1, 3, 0, -1]


def test_external_poses_and_masks(frames, tmp_path):
    root = generate("tiny", seed=1, out=tmp_path / "seq")
    reader = ReplicaReader(root)
    rng = np.random.default_rng(0)
    moved = np.stack([f.pose for f in frames])
    moved[:, :3, 3] += 0.5  # an external trajectory, e.g. from ORB-SLAM3
    keep = [i for i in range(len(frames)) if i != 3]  # frame 3 has no pose
    write_tum_trajectory(tmp_path / "orb.txt", np.array(keep, float), moved[keep])
    with pytest.warns(UserWarning, match=r"orb\.txt: 1 of 20 frames dropped"):
        ext = ExternalPoses(reader, tmp_path / "orb.txt")
    assert len(ext) == len(frames) - 1 and ext.dropped == 1
    np.testing.assert_allclose(ext[3].pose, moved[4], atol=1e-6)
    times, poses = read_tum_trajectory(tmp_path / "orb.txt")
    np.testing.assert_allclose(poses, moved[keep], atol=1e-6)
    assert times.tolist() == [float(i) for i in keep]

    masks = tmp_path / "masks"
    masks.mkdir()
    for f in frames:
        ids = np.unique(f.instance[f.instance > 0])
        new = rng.permutation(np.arange(1, 50))[: len(ids)]
        out = np.zeros_like(f.instance, dtype=np.uint16)
        labels = []
        for old, n in zip(ids, new):
            out[f.instance == old] = n
            labels.append(
                {
                    "id": int(n),
                    "class_id": 7,
                    "class_name": "thing",
                    "score": 0.3 if old == ids[0] else 0.9,
                }
            )
        Image.fromarray(out).save(masks / f"{f.index:06d}.png")
        (masks / f"{f.index:06d}.json").write_text(json.dumps({"instances": labels}))
    seg = ExternalMasks(reader, masks, min_score=0.5)
    f0 = seg[0]
    ids = np.unique(frames[0].instance[frames[0].instance > 0])
    assert not np.isin(frames[0].instance[f0.instance > 0], [0]).any()
    assert (f0.instance[frames[0].instance == ids[0]] == 0).all()  # low score: background
    assert set(np.unique(f0.semantic[f0.instance > 0]).tolist()) <= {7}
    (masks / "000001.json").write_text(json.dumps({"instances": []}))
    if (frames[1].instance > 0).any():
        with pytest.raises(ValueError, match="has no entry in"):
            seg[1]
    shutil.rmtree(masks)
    with pytest.raises(FileNotFoundError, match="mask folder"):
        ExternalMasks(reader, masks)
