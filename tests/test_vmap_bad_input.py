"""Bad input to ``vmap-slam``, as a new user makes it: every case exits 2 with one line that names
the flag, file or folder at fault — no traceback — and a finished run folder is never changed.

The readers' own cases (camera files, poses, masks, image files) are in test_vmap_bad_readers.py.
"""

import hashlib
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("PIL")
pytest.importorskip("skimage")
pytest.importorskip("tyro")


import vmap_slam.sources as sources
from vmap_slam.cli import main
from vmap_slam.mapper import Mapper
from vmap_slam.run_folder import LOCK, PARTIAL

FAST = ["--iters-per-frame", "1", "--no-progress", "--views", "1", "--log-level", "warning"]


@pytest.fixture(scope="module")
def done(tiny, tmp_path_factory):
    """A finished run folder (3 frames) that every case tries to damage."""
    out = tmp_path_factory.mktemp("done") / "run"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sources, "generate", lambda preset, seed, realism=None: tiny)
        main(["run", "--data.preset", "tiny", "--data.frames", "3", *FAST, "--out", str(out)])
    return out


def folder_hash(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` (relative path → SHA-256), the staging folder and the lock
    file (which names its last holder) excepted."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and PARTIAL not in p.parts and p.name != LOCK
    }


# --------------------------------------------------------------------------- the cases
# each case: (id, argv with placeholders, setup(tmp) -> extra placeholders, words the message names)
#   {done}: the finished run folder, {tmp}: a fresh temporary folder, {tiny}: the tiny scene


def _file(tmp: Path, name: str, text: str) -> Path:
    path = tmp / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def _edit(text: str):
    return lambda tmp: {"edit": _file(tmp, "edit.json", text)}


def _pose(text: str):
    return lambda tmp: {"pose": _file(tmp, "pose.txt", text)}


def _corrupt_copy(tmp: Path, done: Path) -> dict:
    copy = tmp / "copy"
    shutil.copytree(done, copy)
    data = bytearray((copy / "checkpoint.pt").read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(b ^ 0xFF for b in data[mid : mid + 64])
    (copy / "checkpoint.pt").write_bytes(bytes(data))
    return {"copy": copy}


def _bank_as_checkpoint(tmp: Path, done: Path) -> dict:
    copy = tmp / "copy"
    copy.mkdir()
    shutil.copy(done / "objects.pt", copy / "checkpoint.pt")
    return {"copy": copy}


def _no_matching_poses(tmp: Path) -> dict:
    return {"poses": _file(tmp, "poses.txt", "1000.0 0 0 0 0 0 0 1\n2000.0 0 0 0 0 0 0 1\n")}


def _zero_depth(tmp: Path, tiny: Path) -> dict:
    from PIL import Image

    copy = tmp / "zero"
    shutil.copytree(tiny, copy)
    for png in (copy / "depth").glob("*.png"):
        arr = np.asarray(Image.open(png))
        Image.fromarray(np.zeros_like(arr)).save(png)
    return {"zero": copy}


def _existing_compare(tmp: Path) -> dict:
    _file(tmp, "cmp/vmap/summary.json", "{}")
    return {}


RUN = ["run", "--data.preset", "tiny", "--data.frames", "2", *FAST]
RIGID = "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]"

CASES = [
    # options, checked when parsed
    (
        "iters-negative",
        [*RUN, "--iters-per-frame", "-1", "--out", "{tmp}/o"],
        None,
        ["--iters-per-frame"],
    ),
    ("frames-zero", [*RUN, "--data.frames", "0", "--out", "{tmp}/o"], None, ["--data.frames"]),
    ("frames-negative", [*RUN, "--data.frames", "-1", "--out", "{tmp}/o"], None, ["--data.frames"]),
    (
        "checkpoint-every-zero",
        [*RUN, "--checkpoint-every", "0", "--out", "{tmp}/o"],
        None,
        ["--checkpoint-every"],
    ),
    ("views-negative", [*RUN, "--views", "-2", "--out", "{tmp}/o"], None, ["--views"]),
    (
        "object-hidden-zero",
        [*RUN, "--object-hidden", "0", "--out", "{tmp}/o"],
        None,
        ["--object-hidden"],
    ),
    ("num-layers-zero", [*RUN, "--num-layers", "0", "--out", "{tmp}/o"], None, ["--num-layers"]),
    ("lr-nan", [*RUN, "--lr", "nan", "--out", "{tmp}/o"], None, ["--lr"]),
    ("lr-negative", [*RUN, "--lr", "-1", "--out", "{tmp}/o"], None, ["--lr"]),
    ("lr-text", [*RUN, "--lr", "fast", "--out", "{tmp}/o"], None, ["--lr"]),
    (
        "weight-decay-negative",
        [*RUN, "--weight-decay", "-0.1", "--out", "{tmp}/o"],
        None,
        ["--weight-decay"],
    ),
    ("object-rays-zero", [*RUN, "--object-rays", "0", "--out", "{tmp}/o"], None, ["--object-rays"]),
    ("window-zero", [*RUN, "--window", "0", "--out", "{tmp}/o"], None, ["--window"]),
    (
        "keyframe-buffer-one",
        [*RUN, "--keyframe-buffer", "1", "--out", "{tmp}/o"],
        None,
        ["--keyframe-buffer"],
    ),
    (
        "association-threshold",
        [*RUN, "--association-threshold", "0", "--out", "{tmp}/o"],
        None,
        ["--association-threshold"],
    ),
    ("max-depth-zero", [*RUN, "--max-depth", "0", "--out", "{tmp}/o"], None, ["--max-depth"]),
    ("min-depth-above-max", [*RUN, "--min-depth", "9", "--out", "{tmp}/o"], None, ["--min-depth"]),
    ("mesh-voxel-inf", [*RUN, "--mesh-voxel", "inf", "--out", "{tmp}/o"], None, ["--mesh-voxel"]),
    (
        "freeze-after-negative",
        [*RUN, "--freeze-after", "-3", "--out", "{tmp}/o"],
        None,
        ["--freeze-after"],
    ),
    ("mode-unknown", [*RUN, "--mode", "nerf", "--out", "{tmp}/o"], None, ["--mode"]),
    (
        "mask-noise-above-one",
        [*RUN, "--data.realism.mask-noise", "1.5", "--out", "{tmp}/o"],
        None,
        ["--data.realism.mask-noise"],
    ),
    (
        "depth-noise-negative",
        [*RUN, "--data.realism.depth-noise", "-0.1", "--out", "{tmp}/o"],
        None,
        ["--data.realism.depth-noise"],
    ),
    (
        "preset-unknown",
        [*RUN, "--data.preset", "castle", "--out", "{tmp}/o"],
        None,
        ["--data.preset", "castle"],
    ),
    ("seed-negative", [*RUN, "--data.seed", "-1", "--out", "{tmp}/o"], None, ["--data.seed"]),
    ("device-unknown", [*RUN, "--device", "tpu", "--out", "{tmp}/o"], None, ["--device"]),
    ("device-no-cuda", [*RUN, "--device", "cuda:7", "--out", "{tmp}/o"], None, ["--device"]),
    # data sources
    (
        "replica-without-path",
        ["run", "--data", "replica", *FAST, "--out", "{tmp}/o"],
        None,
        ["--data.path"],
    ),
    (
        "path-missing",
        ["run", "--data", "replica", "--data.path", "{tmp}/nowhere", *FAST, "--out", "{tmp}/o"],
        None,
        ["nowhere"],
    ),
    (
        "path-with-synthetic",
        [*RUN, "--data.path", "{tmp}", "--out", "{tmp}/o"],
        None,
        ["--data.path"],
    ),
    (
        "poses-missing",
        [*RUN, "--data.poses", "{tmp}/traj.txt", "--out", "{tmp}/o"],
        None,
        ["traj.txt"],
    ),
    ("masks-missing", [*RUN, "--data.masks", "{tmp}/masks", "--out", "{tmp}/o"], None, ["masks"]),
    (
        "poses-match-no-frame",
        [*RUN, "--data.poses", "{poses}", "--overwrite", "--out", "{done}"],
        _no_matching_poses,
        ["poses.txt"],
    ),
    (
        "no-valid-depth",
        [
            "run",
            "--data",
            "replica",
            "--data.path",
            "{zero}",
            *FAST,
            "--data.frames",
            "2",
            "--out",
            "{tmp}/o",
        ],
        "zero",
        ["valid depth"],
    ),
    # run folders
    ("out-holds-a-run", [*RUN, "--out", "{done}"], None, ["--overwrite", "--resume"]),
    ("out-is-a-file", [*RUN, "--out", "{done}/summary.json"], None, ["summary.json", "is a file"]),
    ("out-under-a-file", [*RUN, "--out", "{done}/summary.json/sub"], None, ["lies under the file"]),
    (
        "out-not-writable",
        [*RUN, "--out", "/proc/vmap-run"],
        None,
        ["/proc/vmap-run", "cannot be written"],
    ),
    ("resume-missing", ["run", "--resume", "{tmp}/nothing", "--no-progress"], None, ["nothing"]),
    (
        "resume-a-file",
        ["run", "--resume", "{done}/summary.json", "--no-progress"],
        None,
        ["is a file"],
    ),
    (
        "resume-corrupt",
        ["run", "--resume", "{copy}", "--no-progress"],
        "corrupt",
        ["checkpoint.pt", "corrupt"],
    ),
    ("resume-not-a-run", ["run", "--resume", "{copy}", "--no-progress"], "bank", ["checkpoint.pt"]),
    # mesh
    ("mesh-missing-run", ["mesh", "{tmp}/nothing"], None, ["nothing"]),
    ("mesh-voxel-zero", ["mesh", "{done}", "--voxel", "0"], None, ["--voxel"]),
    ("mesh-box-scale-small", ["mesh", "{done}", "--box-scale", "0.5"], None, ["--box-scale"]),
    (
        "run-unknown-margin",
        [*RUN, "--unknown-free-margin=-1", "--out", "{tmp}/o"],
        None,
        ["--unknown-free-margin"],
    ),
    (
        "run-unknown-guard",
        [*RUN, "--unknown-free-guard=-1", "--out", "{tmp}/o"],
        None,
        ["--unknown-free-guard"],
    ),
    (
        "mesh-transforms-missing",
        ["mesh", "{done}", "--transforms", "{tmp}/edit.json"],
        None,
        ["edit.json"],
    ),
    # transforms files
    (
        "edit-bad-json",
        ["mesh", "{done}", "--transforms", "{edit}"],
        _edit("{1: remove"),
        ["edit.json"],
    ),
    ("edit-a-list", ["mesh", "{done}", "--transforms", "{edit}"], _edit("[1, 2]"), ["edit.json"]),
    (
        "edit-not-an-id",
        ["mesh", "{done}", "--transforms", "{edit}"],
        _edit('{"chair": "remove"}'),
        ["edit.json", "chair"],
    ),
    (
        "edit-unknown-object",
        ["mesh", "{done}", "--transforms", "{edit}"],
        _edit('{"999": "remove"}'),
        ["edit.json", "999"],
    ),
    (
        "edit-matrix-3x3",
        ["mesh", "{done}", "--transforms", "{edit}"],
        _edit('{"1": [[1,0,0],[0,1,0],[0,0,1]]}'),
        ["edit.json", "object 1"],
    ),
    (
        "edit-matrix-text",
        ["mesh", "{done}", "--transforms", "{edit}"],
        _edit('{"1": [["a",0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}'),
        ["edit.json", "object 1"],
    ),
    (
        "edit-matrix-ragged",
        ["mesh", "{done}", "--transforms", "{edit}"],
        _edit('{"1": [[1,0,0,0],[0,1,0],[0,0,1,0],[0,0,0,1]]}'),
        ["edit.json", "object 1"],
    ),
    (
        "edit-not-rigid",
        ["mesh", "{done}", "--transforms", "{edit}"],
        _edit('{"1": [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}'),
        ["edit.json", "rigid"],
    ),
    (
        "edit-unknown-key",
        ["mesh", "{done}", "--transforms", "{edit}"],
        _edit('{"1": {"scale": 2}}'),
        ["edit.json", "scale"],
    ),
    (
        "edit-short-translation",
        ["mesh", "{done}", "--transforms", "{edit}"],
        _edit('{"1": {"translation": [1, 2]}}'),
        ["edit.json", "translation"],
    ),
    (
        "edit-nan-rotation",
        ["render", "{done}", "--transforms", "{edit}"],
        _edit('{"1": {"rotation_deg": [NaN, 0, 0]}}'),
        ["edit.json", "rotation_deg"],
    ),
    (
        "edit-wrong-type",
        ["render", "{done}", "--transforms", "{edit}"],
        _edit('{"1": 3}'),
        ["edit.json", "object 1"],
    ),
    # render
    ("render-scale-zero", ["render", "{done}", "--scale", "0"], None, ["--scale"]),
    ("render-scale-nan", ["render", "{done}", "--scale", "nan"], None, ["--scale"]),
    ("render-frame-outside", ["render", "{done}", "--frames", "999"], None, ["--frames", "999"]),
    ("render-frame-negative", ["render", "{done}", "--frames", "-1"], None, ["--frames"]),
    (
        "render-pose-and-frames",
        ["render", "{done}", "--frames", "0", "--pose", "{pose}"],
        _pose(" ".join(["1"] * 16)),
        ["--pose", "--frames"],
    ),
    ("render-pose-missing", ["render", "{done}", "--pose", "{tmp}/pose.txt"], None, ["pose.txt"]),
    (
        "render-pose-15-numbers",
        ["render", "{done}", "--pose", "{pose}"],
        _pose(" ".join(["0"] * 15)),
        ["pose.txt", "16 numbers"],
    ),
    ("render-pose-text", ["render", "{done}", "--pose", "{pose}"], _pose("a b c"), ["pose.txt"]),
    (
        "render-pose-not-rigid",
        ["render", "{done}", "--pose", "{pose}"],
        _pose(" ".join(["1"] * 16)),
        ["pose.txt", "rigid"],
    ),
    # eval and compare
    ("eval-missing", ["eval", "{tmp}/nothing"], None, ["nothing"]),
    ("eval-not-a-run", ["eval", "{tmp}"], None, ["--gt"]),
    (
        "eval-object-samples-zero",
        ["eval", "{done}", "--object-samples", "0"],
        None,
        ["--object-samples"],
    ),
    (
        "compare-twice-the-same",
        ["compare", "--methods", "vmap", "vmap", "--out", "{tmp}/c"],
        None,
        ["--methods"],
    ),
    (
        "compare-tsdf-voxel-zero",
        ["compare", "--tsdf-voxel", "0", "--out", "{tmp}/c"],
        None,
        ["--tsdf-voxel"],
    ),
    (
        "compare-recorded-without-gt",
        ["compare", "--data", "replica", "--data.path", "{tiny}", "--out", "{tmp}/c"],
        None,
        ["--gt"],
    ),
    (
        "compare-folder-in-use",
        ["compare", "--methods", "vmap", "--data.frames", "2", "--out", "{tmp}/cmp"],
        _existing_compare,
        ["cmp/vmap", "--overwrite"],
    ),
]


@pytest.mark.parametrize(
    ("argv", "setup", "names"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_bad_input_is_one_line_exit_2_and_the_run_folder_is_unchanged(
    argv, setup, names, done, tiny, tmp_path, monkeypatch, capsys, caplog
):
    monkeypatch.setattr(sources, "generate", lambda preset, seed, realism=None: tiny)
    before = folder_hash(done)
    extra = {"done": done, "tmp": tmp_path, "tiny": tiny}
    if setup == "corrupt":
        extra |= _corrupt_copy(tmp_path, done)
    elif setup == "bank":
        extra |= _bank_as_checkpoint(tmp_path, done)
    elif setup == "zero":
        extra |= _zero_depth(tmp_path, tiny)
    elif setup is not None:
        extra |= setup(tmp_path)
    args = [a.format(**extra) for a in argv]
    caplog.set_level(logging.WARNING)
    with pytest.raises(SystemExit) as exit_:
        main(args)
    captured = capsys.readouterr()
    text = captured.err + captured.out + caplog.text
    assert exit_.value.code == 2, text
    assert "Traceback" not in text
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    if errors:  # (tyro reports what it rejects while parsing itself)
        assert all("\n" not in e for e in errors), errors
    for name in names:
        assert name.format(**extra) in text, (name, text)
    assert folder_hash(done) == before, "a failed command changed the finished run folder"
    assert not (done / PARTIAL).exists()


def test_overwrite_replaces_a_finished_run(done, tiny, tmp_path, monkeypatch):
    monkeypatch.setattr(sources, "generate", lambda preset, seed, realism=None: tiny)
    copy = tmp_path / "copy"
    shutil.copytree(done, copy)
    (copy / "notes.txt").write_text("mine")  # not a run output: left alone
    (copy / "renders" / "view_00009.png").write_bytes(b"old")  # a run output: replaced
    summary = main([*RUN, "--data.frames", "3", "--overwrite", "--out", str(copy)])
    assert summary["frames"] == 3
    assert (copy / "notes.txt").read_text() == "mine"
    assert not (copy / "renders" / "view_00009.png").exists()
    assert not (copy / PARTIAL).exists()


def test_resume_warns_which_options_it_ignores(done, tiny, tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(sources, "generate", lambda preset, seed, realism=None: tiny)
    copy = tmp_path / "copy"
    shutil.copytree(done, copy)
    caplog.set_level(logging.WARNING)
    main(["run", "--resume", str(copy), "--lr", "0.5", "--data.frames", "9", "--no-progress"])
    (warning,) = [r.getMessage() for r in caplog.records if "ignoring" in r.getMessage()]
    assert "--lr" in warning and "--data.frames" in warning


def test_a_crash_at_any_frame_leaves_the_folder_byte_identical(done, tiny, tmp_path, monkeypatch):
    """A failure mid-run (here: a frame that cannot be read) never touches the old outputs; the
    interrupted run's checkpoint is kept in the staging folder and --resume continues from it."""
    monkeypatch.setattr(sources, "generate", lambda preset, seed, realism=None: tiny)
    copy = tmp_path / "copy"
    shutil.copytree(done, copy)
    before = folder_hash(copy)
    original = Mapper.add_frame

    def fail_at_frame_3(self, frame):
        if self.frames_seen == 3:
            raise OSError(f"cannot read frame {frame.index}")
        return original(self, frame)

    monkeypatch.setattr(Mapper, "add_frame", fail_at_frame_3)
    args = [
        *RUN,
        "--data.frames",
        "5",
        "--checkpoint-every",
        "2",
        "--overwrite",
        "--out",
        str(copy),
    ]
    with pytest.raises(SystemExit) as exit_:
        main(args)
    assert exit_.value.code == 2
    assert folder_hash(copy) == before
    assert (copy / PARTIAL / "checkpoint.pt").exists()
    monkeypatch.setattr(Mapper, "add_frame", original)
    resumed = main(["run", "--resume", str(copy), "--no-progress"])
    assert resumed["frames"] == 5 and resumed["steps"] == 5
    assert not (copy / PARTIAL).exists()


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_kill_9_mid_run_leaves_the_folder_byte_identical(done, tmp_path):
    """The same for a process killed with SIGKILL between two frames (a real subprocess)."""
    copy = tmp_path / "copy"
    shutil.copytree(done, copy)
    before = folder_hash(copy)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "examples")}
    argv = [sys.executable, "-m", "vmap_slam", *RUN[:3], "--data.frames", "20", *FAST]
    argv += ["--checkpoint-every", "1", "--overwrite", "--out", str(copy)]
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    staged = copy / PARTIAL / "checkpoint.pt"
    deadline = time.monotonic() + 240
    while not staged.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert staged.exists(), "the run should have written a staged checkpoint before the kill"
    assert folder_hash(copy) == before


def test_checkpoint_of_another_architecture_names_both_sides(tmp_path):
    import batchfield as bf

    bank = bf.ModelBank(lambda: bf.StackedMLP(3, 8, 2, 1), seed=0)
    bank.add(1)
    path = bf.save_bank(bank, tmp_path / "bank.pt")
    with pytest.raises(ValueError, match=r"bank\.pt: .*weight: saved \(8, 3\), this bank \(7, 3\)"):
        bf.load_bank(path, lambda: bf.StackedMLP(3, 7, 2, 1))
    with pytest.raises(ValueError, match=r"layers.2.weight: saved absent, this bank \(8, 8\)"):
        bf.load_bank(path, lambda: bf.StackedMLP(3, 8, 3, 1))


def test_there_are_at_least_60_bad_input_cases():
    from test_vmap_bad_readers import CASES as READER_CASES

    assert len(CASES) + len(READER_CASES) >= 60
    assert json.dumps([c[0] for c in CASES])  # ids are plain strings
