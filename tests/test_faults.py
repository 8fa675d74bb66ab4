"""The fault suite: hostile files, crashes at every write of the commit protocol, full disks,
concurrent runs and threads. Each case asserts the error (its kind and the words that name the
file, folder or cause) and that nothing finished was changed.

The cases are tables (``*_CASES``); ``test_there_are_at_least_150_fault_cases`` counts them. The
command-line cases (``vmap-slam`` on the built-in ``tiny`` scene) come last.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

import batchfield as bf
from batchfield import io as bio
from batchfield.io import FolderInUseError, FolderLock

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def factory():
    return bf.StackedMLP(3, 8, 2, 1)


def saved_bank(folder: Path) -> Path:
    bank = bf.ModelBank(factory, capacity=4, seed=0)
    bank.add(3)
    return bf.save_bank(bank, folder / "bank.pt", extra={"note": "x", "frames": [1, 2, 3]})


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ------------------------------------------------------------------------------ hostile files
def flip(offset_share: float) -> Callable[[Path], None]:
    def damage(path: Path) -> None:
        data = bytearray(path.read_bytes())
        i = min(int(len(data) * offset_share), len(data) - 1)
        data[i] ^= 0xFF
        path.write_bytes(bytes(data))

    return damage


def truncate(share: float) -> Callable[[Path], None]:
    def damage(path: Path) -> None:
        data = path.read_bytes()
        path.write_bytes(data[: int(len(data) * share)])

    return damage


def replace_with(content: bytes) -> Callable[[Path], None]:
    return lambda path: path.write_bytes(content)


def raw_payload(state, *, checksums=True, version=2, fmt="batchfield-checkpoint"):
    """A file as save_state would write it, but of any state (bounds not checked on write)."""

    def damage(path: Path) -> None:
        payload = {"format": fmt, "format_version": version, "state": state}
        if checksums:
            payload["checksums"] = {"tensors": {}, "structure": "0" * 64}
        limit = sys.getrecursionlimit()
        sys.setrecursionlimit(20_000)
        try:
            torch.save(payload, path)
        finally:
            sys.setrecursionlimit(limit)

    return damage


def nested(depth: int):
    x: list = []
    for _ in range(depth):
        x = [x]
    return {"deep": x}


def laughs(levels: int):
    x: list = ["ha"]
    for _ in range(levels):
        x = [x, x]  # every level doubles the paths: 2^levels leaves from a few hundred bytes
    return {"laughs": x}


class Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned > /tmp/batchfield-pwned",))


def evil_pickle(path: Path) -> None:
    torch.save({"format": "batchfield-checkpoint", "state": Evil()}, path)


def swapped_tensors(path: Path) -> None:
    state = torch.load(path, weights_only=True)
    params = state["state"]["bank"]["params"]
    a, b = sorted(params)[:2]
    params[a], params[b] = params[b], params[a]
    torch.save(state, path)


def edit_state(edit: Callable[[dict], None]) -> Callable[[Path], None]:
    """Change the state and re-checksum it: a well-formed file that lies about its contents."""

    def damage(path: Path) -> None:
        state = bf.load_state(path)
        edit(state)
        bf.save_state(state, path)

    return damage


def huge_capacity(state: dict) -> None:
    state["bank"]["slots"] = {"capacity": 10**13, "live": [True], "frozen": [False]}


def negative_capacity(state: dict) -> None:
    state["bank"]["slots"]["capacity"] = -5


def text_capacity(state: dict) -> None:
    state["bank"]["slots"]["capacity"] = "many"


def no_bank(state: dict) -> None:
    del state["bank"]


def bad_dtype(state: dict) -> None:
    state["bank"]["dtype"] = "complex1024"


def other_shapes(state: dict) -> None:
    state["bank"]["shapes"]["head.weight"] = [9, 9]


def zip_of_other(path: Path) -> None:
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("hello.txt", "not a checkpoint")


@dataclass
class FileCase:
    name: str
    damage: Callable[[Path], None]
    error: type[BaseException]
    words: tuple[str, ...]
    loader: str = "load_bank"  # or "load_state"
    #: a flipped byte may land where a zip file carries no data (alignment padding, a timestamp):
    #: then loading must give back exactly the saved bank
    harmless_ok: bool = False


CORRUPT = ("bank.pt",)
FILE_CASES: list[FileCase] = [
    *[
        FileCase(f"flip-byte-at-{share:.3f}", flip(share), ValueError, CORRUPT, harmless_ok=True)
        for share in [i / 40 for i in range(40)] + [0.999]
    ],
    *[
        FileCase(f"truncate-to-{share:.2f}", truncate(share), ValueError, CORRUPT)
        for share in (0.0, 0.01, 0.05, 0.1, 0.25, 0.5, 0.75, 0.9, 0.99)
    ],
    FileCase("random-bytes", replace_with(os.urandom(4096)), ValueError, CORRUPT),
    FileCase("text-file", replace_with(b'{"json": true}'), ValueError, CORRUPT),
    FileCase("zip-of-other", zip_of_other, ValueError, CORRUPT),
    FileCase("evil-pickle", evil_pickle, ValueError, (*CORRUPT, "other than tensors")),
    FileCase("swapped-tensors", swapped_tensors, ValueError, (*CORRUPT, "checksum")),
    FileCase("not-our-format", raw_payload({}, fmt="other"), ValueError, ("not a batchfield",)),
    FileCase("future-version", raw_payload({}, version=99), ValueError, ("format version 99",)),
    FileCase("text-version", raw_payload({}, version="2"), ValueError, ("format version",)),
    FileCase("no-checksums", raw_payload({"a": 1}, checksums=False), ValueError, ("checksums",)),
    FileCase(
        "nested-5000-deep", raw_payload(nested(5000)), ValueError, (*CORRUPT, "nested more than")
    ),
    FileCase("nested-65-deep", raw_payload(nested(65)), ValueError, (*CORRUPT, "nested more than")),
    FileCase(
        "billion-laughs", raw_payload(laughs(40)), ValueError, (*CORRUPT, "more than", "entries")
    ),
    FileCase(
        "capacity-10^13",
        edit_state(huge_capacity),
        ValueError,
        (*CORRUPT, "capacity 10000000000000"),
    ),
    FileCase("capacity-negative", edit_state(negative_capacity), ValueError, (*CORRUPT, "-5")),
    FileCase("capacity-text", edit_state(text_capacity), ValueError, (*CORRUPT, "'many'")),
    FileCase("no-bank", edit_state(no_bank), ValueError, (*CORRUPT, "holds no bank")),
    FileCase("unknown-dtype", edit_state(bad_dtype), ValueError, (*CORRUPT, "complex1024")),
    FileCase("other-shapes", edit_state(other_shapes), ValueError, (*CORRUPT, "head.weight")),
    FileCase("state-not-a-dict", raw_payload([1, 2]), ValueError, (*CORRUPT, "holds no state")),
    FileCase(
        "checksums-not-a-dict",
        lambda p: torch.save(
            {"format": "batchfield-checkpoint", "format_version": 2, "state": {}, "checksums": "x"},
            p,
        ),
        ValueError,
        (*CORRUPT, "checksums are missing or damaged"),
    ),
    FileCase(
        "checksum-of-a-missing-entry",
        lambda p: torch.save(
            {
                "format": "batchfield-checkpoint",
                "format_version": 2,
                "state": {},
                "checksums": {"tensors": {"state/'w'": "0"}, "structure": "0"},
            },
            p,
        ),
        ValueError,
        (*CORRUPT, "is missing"),
    ),
    FileCase(
        "nested-dicts-5000-deep",
        raw_payload(__import__("functools").reduce(lambda x, _: {"k": x}, range(5000), {})),
        ValueError,
        (*CORRUPT, "nested more than"),
    ),
    FileCase("a-folder", lambda p: (p.unlink(), p.mkdir()), FileNotFoundError, CORRUPT),
    FileCase("missing", lambda p: p.unlink(), FileNotFoundError, CORRUPT),
    FileCase("missing-state", lambda p: p.unlink(), FileNotFoundError, CORRUPT, "load_state"),
    FileCase("laughs-state", raw_payload(laughs(40)), ValueError, ("entries",), "load_state"),
]


@pytest.mark.parametrize("case", FILE_CASES, ids=lambda c: c.name)
def test_a_hostile_file_is_one_error_naming_it(case, tmp_path, monkeypatch):
    monkeypatch.setattr(bio, "MAX_NODES", 20_000)  # (the bound itself, reached quickly)
    path = saved_bank(tmp_path)
    original = bf.load_state(path)
    case.damage(path)
    before = digest(path) if path.is_file() else None
    t0 = time.monotonic()
    if case.harmless_ok:
        try:
            state = bf.load_state(path)
        except ValueError:
            pass
        else:  # the byte carried no data: the state is exactly the saved one
            assert same(state, original)
            return
    with pytest.raises(case.error) as err:
        if case.loader == "load_bank":
            bf.load_bank(path, factory)
        else:
            bf.load_state(path)
    assert time.monotonic() - t0 < 60  # bounded: no hang on a hostile file
    message = str(err.value)
    for word in case.words:
        assert word in message, (word, message)
    assert "Traceback" not in message and len(message) < 600
    assert (digest(path) if path.is_file() else None) == before  # reading never writes
    assert not Path("/tmp/batchfield-pwned").exists()


def same(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(map(same, a, b))
    return type(a) is type(b) and a == b


def test_the_node_bound_is_what_a_real_checkpoint_never_reaches(tmp_path):
    """A checkpoint of a large state stays far below the bounds (they only stop hostile files)."""
    state = {"poses": [[i, [[0.0] * 4] * 4] for i in range(2000)], "t": torch.zeros(3)}
    bf.save_state(state, tmp_path / "big.pt")
    assert bf.load_state(tmp_path / "big.pt")["poses"][1999][0] == 1999


# ------------------------------------------------------------------------------ disks
def enospc_on_save(monkeypatch):
    def full(*args, **kwargs):
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 64 vs 0")

    class Vfs:
        f_bavail, f_frsize = 0, 4096

    monkeypatch.setattr(torch, "save", full)
    monkeypatch.setattr(os, "statvfs", lambda p: Vfs())


def enospc_on_replace(monkeypatch):
    def full(src, dst):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", full)


def eacces_on_mkstemp(monkeypatch):
    import tempfile

    def denied(*args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", denied)


def eio_on_save(monkeypatch):
    def broken(*args, **kwargs):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(torch, "save", broken)


DISK_CASES = [
    ("save_state-torch-writer-full", enospc_on_save, "save_state", ("No space left", "ckpt.pt")),
    ("save_bank-torch-writer-full", enospc_on_save, "save_bank", ("No space left", "ckpt.pt")),
    ("save_state-rename-full", enospc_on_replace, "save_state", ("No space left", "ckpt.pt")),
    ("save_bank-rename-full", enospc_on_replace, "save_bank", ("No space left", "ckpt.pt")),
    ("save_state-read-only", eacces_on_mkstemp, "save_state", ("Permission denied", "ckpt.pt")),
    ("save_bank-read-only", eacces_on_mkstemp, "save_bank", ("Permission denied", "ckpt.pt")),
    ("save_state-io-error", eio_on_save, "save_state", ("Input/output error", "ckpt.pt")),
    ("save_bank-io-error", eio_on_save, "save_bank", ("Input/output error", "ckpt.pt")),
]


def test_an_unwritable_run_folder_is_named_before_any_work(tmp_path, monkeypatch):
    out = tmp_path / "run"
    real = Path.write_bytes

    def full(self, data):
        if self.name == ".write-test":
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, data)

    monkeypatch.setattr(Path, "write_bytes", full)
    with pytest.raises(OSError, match=rf"--out {out} cannot be written: No space left"):
        RunFolder(out).prepare()
    assert not out.exists()


def test_a_lock_in_a_folder_that_cannot_be_made_names_it(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OSError, match=rf"run folder {blocker}/sub cannot be written"):
        FolderLock(blocker / "sub", what="run folder").acquire()


@pytest.mark.parametrize("name,fault,call,words", DISK_CASES, ids=[c[0] for c in DISK_CASES])
def test_a_failed_write_names_the_file_and_keeps_the_old_one(
    name, fault, call, words, tmp_path, monkeypatch
):
    target = tmp_path / "ckpt.pt"
    bf.save_state({"v": torch.tensor(1)}, target)
    before = digest(target)
    bank = bf.ModelBank(factory, seed=0)
    bank.add(1)
    with monkeypatch.context() as mp:
        fault(mp)
        with pytest.raises(OSError) as err:
            if call == "save_state":
                bf.save_state({"v": torch.tensor(2)}, target)
            else:
                bf.save_bank(bank, target)
    for word in words:
        assert word in str(err.value), (word, str(err.value))
    assert "inline_container" not in str(err.value)
    assert digest(target) == before and sorted(p.name for p in tmp_path.iterdir()) == ["ckpt.pt"]


# ------------------------------------------------------------------------------ the commit
from vmap_slam.run_folder import (  # noqa: E402
    JOURNAL,
    LOCK,
    PARTIAL,
    RUN_OUTPUTS,
    InterruptedCommitError,
    RunFolder,
    check_committed,
)

OLD_ONLY = "association.json"  # an output of the old run that the new one does not write


class Crash(BaseException):
    """A process dying at this exact call (nothing after it runs)."""


def old_run(out: Path) -> dict[str, bytes]:
    out.mkdir(parents=True)
    for name in RUN_OUTPUTS:
        if name in ("meshes", "renders"):
            (out / name).mkdir()
            (out / name / "a.ply").write_bytes(b"old " + name.encode())
        else:
            (out / name).write_bytes(b"old " + name.encode())
    return contents(out)


def stage_new_run(folder: RunFolder) -> None:
    for name in RUN_OUTPUTS:
        if name == OLD_ONLY:
            continue
        if name in ("meshes", "renders"):
            (folder.stage / name).mkdir()
            (folder.stage / name / "b.ply").write_bytes(b"new " + name.encode())
        else:
            (folder.stage / name).write_bytes(b"new " + name.encode())


def contents(out: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(out)): p.read_bytes()
        for p in sorted(out.rglob("*"))
        if p.is_file() and PARTIAL not in p.parts and p.name not in (LOCK, FolderLock.name)
    }


def new_contents() -> dict[str, bytes]:
    result = {}
    for name in RUN_OUTPUTS:
        if name == OLD_ONLY:
            continue
        key = f"{name}/b.ply" if name in ("meshes", "renders") else name
        result[key] = b"new " + name.encode()
    return result


def crash_at(monkeypatch, k: int) -> list[str]:
    """Make the k-th file-system change (rename, removal, folder removal) of the commit kill the
    process; returns the log of changes made."""
    import shutil

    done: list[str] = []

    def wrap(name, real):
        def call(*args, **kwargs):
            if len(done) == k:
                raise Crash(name)
            done.append(f"{name} {args[0]}")
            return real(*args, **kwargs)

        return call

    monkeypatch.setattr(os, "replace", wrap("replace", os.replace))
    monkeypatch.setattr(shutil, "rmtree", wrap("rmtree", shutil.rmtree))
    monkeypatch.setattr(Path, "unlink", wrap("unlink", Path.unlink))
    return done


COMMIT_CASES = [(mode, k) for mode in ("overwrite", "resume") for k in range(0, 24)]


@pytest.mark.parametrize("mode,k", COMMIT_CASES, ids=[f"{m}-crash-{k}" for m, k in COMMIT_CASES])
def test_a_crash_at_any_write_of_the_commit_leaves_old_or_new_whole(mode, k, tmp_path, monkeypatch):
    out = tmp_path / "run"
    old = old_run(out)
    folder = RunFolder(out, overwrite=mode == "overwrite", resume=mode == "resume")
    folder.prepare()
    stage_new_run(folder)
    with monkeypatch.context() as mp:
        done = crash_at(mp, k)
        try:
            folder.commit()
            crashed = False
        except Crash:
            crashed = True
    folder._lock.release()  # (the OS releases a dead process's lock)
    now = contents(out)
    if not crashed:
        assert now == new_contents() and not (out / PARTIAL).exists(), done
        return
    if not (out / PARTIAL / JOURNAL).exists():
        # before the journal: the old run whole; or after it was deleted: the new run whole
        assert now in (old, new_contents()), (done, sorted(now))
        if now == old:
            assert (out / PARTIAL / "checkpoint.pt").read_bytes() == b"new checkpoint.pt"
        return
    # during the commit: every reader refuses, naming the folder and the fix
    with pytest.raises(InterruptedCommitError, match=rf"{out}.*--resume {out}"):
        check_committed(out)
    with pytest.raises(ValueError, match="commit was interrupted"):
        RunFolder(out)  # a fresh run without --overwrite is refused, saying why
    again = RunFolder(out, resume=True)
    again.lock()  # completes the commit
    assert contents(out) == new_contents()
    assert not (out / PARTIAL).exists() and not list(out.glob(".*.old"))
    again.abandon(say=False)
    check_committed(out)


JOURNAL_CASES = [
    ("garbage", b"\x00\xff not json", "the commit journal is damaged"),
    ("no-lists", b'{"replace": 3}', "the commit journal is damaged"),
    ("names-a-path-outside", b'{"replace": ["../../etc"], "remove": []}', "not a run output"),
    ("removes-a-user-file", b'{"replace": [], "remove": ["notes.txt"]}', "not a run output"),
]


@pytest.mark.parametrize("name,text,words", JOURNAL_CASES, ids=[c[0] for c in JOURNAL_CASES])
def test_a_damaged_journal_is_refused_and_nothing_is_moved(name, text, words, tmp_path):
    out = tmp_path / "run"
    old = old_run(out)
    (out / "notes.txt").write_text("the user's")
    (out / PARTIAL).mkdir()
    (out / PARTIAL / JOURNAL).write_bytes(text)
    with pytest.raises(ValueError, match=words) as err:
        RunFolder(out, resume=True).lock()
    assert str(out / PARTIAL / JOURNAL) in str(err.value)
    assert contents(out) == {**old, "notes.txt": b"the user's"}


def test_the_commit_suite_reaches_every_write(tmp_path, monkeypatch):
    """The crash points above cover every change the commit makes (and one beyond)."""
    out = tmp_path / "run"
    old_run(out)
    folder = RunFolder(out, overwrite=True)
    folder.prepare()
    stage_new_run(folder)
    with monkeypatch.context() as mp:
        done = crash_at(mp, 10**6)
        folder.commit()
    assert len(done) < max(k for _, k in COMMIT_CASES), done


# ------------------------------------------------------------------------------ locks
HOLD = (
    "import sys, time; from batchfield.io import FolderLock; "
    "lock = FolderLock(sys.argv[1], name=sys.argv[2]).acquire(); print('held', flush=True); "
    "time.sleep(60)"
)


def hold_in_subprocess(folder: Path, name: str) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(folder), name], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
    return proc


LOCK_CASES = [
    (mode, holder) for mode in ("fresh", "overwrite", "resume") for holder in ("thread", "process")
]


@pytest.mark.parametrize("mode,holder", LOCK_CASES, ids=[f"{m}-{h}" for m, h in LOCK_CASES])
def test_a_second_run_into_a_held_folder_fails_at_once_naming_it(mode, holder, tmp_path):
    out = tmp_path / "run"
    old = old_run(out) if mode != "fresh" else {}
    proc = None
    if holder == "process":
        proc = hold_in_subprocess(out, LOCK)
    else:
        first = RunFolder(out, overwrite=True, resume=mode == "resume")
        first.lock()
    try:
        t0 = time.monotonic()
        with pytest.raises(FolderInUseError, match=rf"run folder {out} is in use .*pid"):
            RunFolder(out, overwrite=mode == "overwrite", resume=mode == "resume").prepare()
        assert time.monotonic() - t0 < 5
        assert contents(out) == old
    finally:
        if proc is not None:
            proc.kill()
            proc.wait()
        else:
            first.abandon(say=False)
    # the holder gone (killed or released), the folder can be taken
    again = RunFolder(out, overwrite=True)
    again.prepare()
    again.abandon(say=False)


def test_a_killed_holder_never_blocks_the_next(tmp_path):
    proc = hold_in_subprocess(tmp_path, ".lock")
    with pytest.raises(FolderInUseError, match=f"pid {proc.pid}"):
        FolderLock(tmp_path, name=".lock").acquire()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    with FolderLock(tmp_path, name=".lock") as lock:
        assert lock.held


def test_a_fresh_run_that_fails_leaves_no_folder_behind(tmp_path):
    out = tmp_path / "a" / "b" / "run"
    folder = RunFolder(out)
    folder.prepare()
    assert (out / LOCK).exists()
    folder.abandon(say=False)
    assert not (tmp_path / "a").exists()


# ------------------------------------------------------------------------------ threads
def adds(bank, n, out):
    for _ in range(n):
        out.extend(bank.add())


def add_remove(bank, n, out):
    for _ in range(n):
        (i,) = bank.add()
        bank.remove([i])


def train(bank, n, out):
    for _ in range(n):
        with bank.lock:  # forward, backward and step as one unit
            ids = bank.live_ids
            if ids:
                x = torch.randn(len(ids), 16, 3)
                bank(x, ids=ids).square().mean().backward()
                bank.step(ids)
                bank.zero_grad()


THREAD_CASES = [
    ("4-threads-add", [adds] * 4, 800),
    ("add-and-remove", [adds, add_remove, adds, add_remove], 400),
    ("add-while-training", [adds, train, adds], 400),
    ("remove-while-training", [add_remove, train, add_remove, train], 0),
]


@pytest.mark.parametrize("name,workers,live", THREAD_CASES, ids=[c[0] for c in THREAD_CASES])
def test_threads_see_the_bank_whole(name, workers, live):
    bank = bf.ModelBank(factory, capacity=2, seed=0)
    ids: list[int] = []
    errors: list[BaseException] = []

    def run(work):
        try:
            work(bank, 200 if work is not train else 20, ids)
        except BaseException as err:  # pragma: no cover - the failure the test looks for
            errors.append(err)

    threads = [threading.Thread(target=run, args=(w,)) for w in workers]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert len(ids) == len(set(ids)) == live and bank.num_live == live
    assert sorted(bank.live_ids) == sorted(ids)
    assert bank.capacity >= live


# ------------------------------------------------------------------------------ the command line
pytest.importorskip("PIL")
pytest.importorskip("tyro")

import vmap_slam.sources as sources  # noqa: E402
from vmap_slam.cli import main  # noqa: E402
from vmap_slam.mapper import Mapper  # noqa: E402

FAST = ["--iters-per-frame", "1", "--no-progress", "--views", "0", "--log-level", "warning"]


def run_cli(argv, monkeypatch, tiny) -> int:
    monkeypatch.setattr(sources, "generate", lambda preset, seed, realism=None: tiny)
    try:
        main(argv)
    except SystemExit as stop:
        return int(stop.code or 0)
    return 0


@pytest.mark.parametrize("change", ["shorter", "other-first-pose"])
def test_cli_resume_on_a_changed_sequence_is_refused(change, tmp_path, monkeypatch, tiny, caplog):
    import shutil

    scene = tmp_path / "scene"
    shutil.copytree(tiny, scene)
    out = tmp_path / "run"
    argv = ["run", "--data", "replica", "--data.path", str(scene), *FAST, "--out", str(out)]
    original = Mapper.add_frame

    def stop_after_four(self, frame):
        if self.frames_seen == 4:
            raise KeyboardInterrupt
        return original(self, frame)

    monkeypatch.setattr(Mapper, "add_frame", stop_after_four)
    assert (
        run_cli([*argv, "--data.frames", "6", "--checkpoint-every", "2"], monkeypatch, tiny) == 130
    )
    assert "--resume" in caplog.text
    monkeypatch.setattr(Mapper, "add_frame", original)
    traj = scene / "traj_w_c.txt"
    lines = traj.read_text().splitlines()
    if change == "shorter":  # the sequence now has 3 frames: fewer than the 4 mapped
        for p in (scene / "rgb").glob("rgb_*.png"):
            if int(p.stem.split("_")[1]) >= 3:
                p.unlink()
        lines = lines[:3]
    else:  # the first frame moved by 1 cm
        values = lines[0].split()
        values[3] = repr(float(values[3]) + 0.01)
        lines[0] = " ".join(values)
    traj.write_text("\n".join(lines) + "\n")
    caplog.clear()
    staged = out / PARTIAL / "checkpoint.pt"
    before = digest(staged)
    assert run_cli(["run", "--resume", str(out), *FAST[:2]], monkeypatch, tiny) == 2
    assert "changed since the run's checkpoint" in caplog.text and str(scene) in caplog.text
    assert digest(staged) == before  # the interrupted run can still be resumed


def test_cli_a_run_without_objects_fails(tmp_path, monkeypatch, tiny, caplog):
    import shutil

    import numpy as np
    from PIL import Image

    scene = tmp_path / "scene"
    shutil.copytree(tiny, scene)
    for p in (scene / "semantic_instance").glob("*.png"):
        Image.fromarray(np.zeros_like(np.asarray(Image.open(p)))).save(p)
    out = tmp_path / "run"
    argv = ["run", "--data", "replica", "--data.path", str(scene), "--data.frames", "2"]
    assert run_cli([*argv, *FAST, "--out", str(out)], monkeypatch, tiny) == 2
    assert "no object was mapped in 2 frames" in caplog.text
    assert not out.exists() or not any(p.name in RUN_OUTPUTS for p in out.iterdir())


def test_cli_commands_refuse_a_half_committed_folder(tmp_path, monkeypatch, tiny, caplog):
    out = tmp_path / "run"
    argv = ["run", "--data.preset", "tiny", "--data.frames", "2", *FAST, "--out", str(out)]
    assert run_cli(argv, monkeypatch, tiny) == 0
    # a second run (--overwrite) dies during its commit
    real = RunFolder._complete

    def die(self):
        raise Crash("killed during the commit")

    monkeypatch.setattr(RunFolder, "_complete", die)
    with pytest.raises(Crash):
        run_cli([*argv, "--overwrite"], monkeypatch, tiny)
    monkeypatch.setattr(RunFolder, "_complete", real)
    for command in (["mesh", str(out)], ["render", str(out)], ["eval", str(out)]):
        caplog.clear()
        assert run_cli(command, monkeypatch, tiny) == 2
        assert "commit was interrupted" in caplog.text and f"--resume {out}" in caplog.text
    caplog.clear()
    assert run_cli(["run", "--resume", str(out), *FAST[:2]], monkeypatch, tiny) == 0
    assert "completed the interrupted commit" in caplog.text
    check_committed(out)
    assert json.loads((out / "summary.json").read_text())["frames"] == 2


def test_cli_a_second_run_into_a_busy_folder_fails_at_once(tmp_path, monkeypatch, tiny, caplog):
    out = tmp_path / "run"
    proc = hold_in_subprocess(out, LOCK)
    try:
        argv = ["run", "--data.preset", "tiny", "--data.frames", "2", *FAST, "--out", str(out)]
        assert run_cli([*argv, "--overwrite"], monkeypatch, tiny) == 2
        assert f"run folder {out} is in use by another process (pid {proc.pid}" in caplog.text
    finally:
        proc.kill()
        proc.wait()


def test_cli_mesh_into_a_run_folder_held_by_a_run_fails(tmp_path, monkeypatch, tiny, caplog):
    out = tmp_path / "run"
    argv = ["run", "--data.preset", "tiny", "--data.frames", "2", *FAST, "--out", str(out)]
    assert run_cli(argv, monkeypatch, tiny) == 0
    meshes = {p.name: digest(p) for p in (out / "meshes").iterdir()}
    proc = hold_in_subprocess(out, LOCK)  # (as a resumed run would)
    try:
        for command in (["mesh", str(out)], ["render", str(out)]):
            caplog.clear()
            assert run_cli(command, monkeypatch, tiny) == 2
            assert f"run folder {out} is in use" in caplog.text
    finally:
        proc.kill()
        proc.wait()
    assert {p.name: digest(p) for p in (out / "meshes").iterdir()} == meshes
    assert not (out / "renders_custom").exists()
    assert run_cli(["mesh", str(out)], monkeypatch, tiny) == 0  # the holder gone: it runs


VIEW_CASES = [
    ("missing-folder", lambda out: None, "does not exist"),
    ("a-file", lambda out: out.write_text("x"), "is a file, not a run folder"),
    ("no-boxes", lambda out: out.mkdir(), "no boxes.json"),
    (
        "boxes-not-json",
        lambda out: (out.mkdir(), (out / "boxes.json").write_text("{not json")),
        "boxes.json: not a vmap-slam boxes file",
    ),
    (
        "boxes-a-list",
        lambda out: (out.mkdir(), (out / "boxes.json").write_text("[1, 2]")),
        "boxes.json: not a vmap-slam boxes file",
    ),
    (
        "half-committed",
        lambda out: (
            out.mkdir(),
            (out / PARTIAL).mkdir(),
            (out / PARTIAL / JOURNAL).write_text("{}"),
        ),
        "commit was interrupted",
    ),
]


@pytest.mark.parametrize("name,make,words", VIEW_CASES, ids=[c[0] for c in VIEW_CASES])
def test_cli_view_names_the_folder_whether_or_not_rerun_is_installed(
    name, make, words, tmp_path, monkeypatch, tiny, caplog
):
    out = tmp_path / "run"
    make(out)
    assert run_cli(["view", str(out)], monkeypatch, tiny) == 2
    errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1 and words in errors[0] and str(out) in errors[0], errors


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_cli_sigint_exits_130_with_one_line_and_the_resume_command(tmp_path, tiny):
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(EXAMPLES)}
    argv = [sys.executable, "-m", "vmap_slam", "run", "--data", "replica"]
    argv += ["--data.path", str(tiny), "--data.frames", "30", "--checkpoint-every", "1"]
    # (20 steps a frame: the run lasts well past its first checkpoint, so the signal lands
    # mid-run even when this process is starved of the CPU for a few seconds on a busy machine)
    argv += [*FAST, "--iters-per-frame", "20", "--out", str(out)]
    # the default SIGINT action in the child: a test run started in the background by a
    # non-interactive shell (`pytest &`) ignores SIGINT, and a child inherits that and never stops
    proc = subprocess.Popen(
        argv,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    staged = out / PARTIAL / "checkpoint.pt"
    deadline = time.monotonic() + 240
    while not staged.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if "ERROR" in line]
    assert len(lines) == 1 and f"vmap-slam run --resume {out}" in lines[0], err


# ------------------------------------------------------------------------------ weight datasets
@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    pytest.importorskip("safetensors")
    from shape_fields.cli import main as shape_main

    folder = tmp_path_factory.mktemp("shapes") / "ds"
    small = ["--points", "2000", "--batch", "256", "--max-steps", "20", "--slots", "2"]
    shape_main(["fit", "--shapes", "3", "--out", str(folder), *small, "--no-progress"])
    return folder


def manifest_edit(edit):
    def damage(folder: Path) -> None:
        path = folder / "manifest.json"
        manifest = json.loads(path.read_text())
        edit(manifest)
        path.write_text(json.dumps(manifest))

    return damage


def flip_shard(folder: Path) -> None:
    shard = sorted(folder.glob("rank-0/shard-*.safetensors"))[0]
    data = bytearray(shard.read_bytes())
    for i in range(len(data) - 256, len(data)):
        data[i] ^= 0x5A
    shard.write_bytes(bytes(data))


def garbage_shard(folder: Path) -> None:
    shard = sorted(folder.glob("rank-0/shard-*.safetensors"))[0]
    shard.write_bytes(b"garbage")
    for p in (folder / "manifest.json", folder / "rank-0" / "manifest.json"):
        m = json.loads(p.read_text())
        for r in m["shapes"]:
            r.pop("shard_sha256", None)  # (an older dataset: no checksum to catch it first)
        p.write_text(json.dumps(m))


DATASET_CASES = [
    ("shard-256-flipped-bytes", flip_shard, ("shard-00000.safetensors", "checksum")),
    ("shard-garbage-unchecked", garbage_shard, ("shard-00000.safetensors", "not a readable")),
    ("no-shapes", manifest_edit(lambda m: m.pop("shapes")), ("manifest.json", "no list")),
    (
        "shape-twice",
        manifest_edit(lambda m: m["shapes"].append(dict(m["shapes"][0]))),
        ("manifest.json", "listed twice"),
    ),
    (
        "row-99",
        manifest_edit(lambda m: m["shapes"][0].update(row=99)),
        ("manifest.json", "row 99"),
    ),
    (
        "missing-shard",
        manifest_edit(lambda m: m["shapes"][0].update(shard="rank-0/shard-00099.safetensors")),
        ("shard-00099.safetensors", "does not exist"),
    ),
    (
        "other-width",
        manifest_edit(lambda m: m.update(parameters_per_shape=7)),
        ("manifest.json", "7 per shape"),
    ),
]


@pytest.mark.parametrize("name,damage,words", DATASET_CASES, ids=[c[0] for c in DATASET_CASES])
def test_a_damaged_weight_dataset_is_one_line_naming_the_file(
    name, damage, words, dataset, tmp_path, caplog
):
    import shutil

    from shape_fields.cli import main as shape_main

    folder = tmp_path / "ds"
    shutil.copytree(dataset, folder)
    damage(folder)
    with pytest.raises(SystemExit) as stop:
        shape_main(["eval", str(folder), "--points", "2000", "--resolution", "16"])
    assert stop.value.code == 2
    errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(errors) == 1, errors
    for word in words:
        assert word in errors[0], (word, errors[0])
    assert not (folder / "eval.json").exists()


def test_a_second_fit_into_a_busy_rank_folder_fails_at_once(dataset, tmp_path, caplog):
    import shutil

    from shape_fields.cli import main as shape_main

    folder = tmp_path / "ds"
    shutil.copytree(dataset, folder)
    before = contents(folder)
    proc = hold_in_subprocess(folder / "rank-0", ".batchfield-lock")
    try:
        with pytest.raises(SystemExit) as stop:
            shape_main(["fit", "--shapes", "4", "--out", str(folder), "--no-progress"])
        assert stop.value.code == 2
        assert f"shape-fields rank folder {folder / 'rank-0'} is in use" in caplog.text
    finally:
        proc.kill()
        proc.wait()
    assert contents(folder) == before


# a full disk while the outputs are written: each write names its file, and the run can resume
def full_disk_for(name: str, monkeypatch) -> None:
    """Every atomic write of a file called ``name`` hits a full disk (its bytes go to /dev/full)."""
    import tempfile

    real = tempfile.mkstemp

    def mkstemp(suffix=None, prefix=None, dir=None, text=False):
        fd, path = real(suffix=suffix, prefix=prefix, dir=dir, text=text)
        if prefix == f".{name}.":
            os.close(fd)
            fd = os.open("/dev/full", os.O_WRONLY)
        return fd, path

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)


OUTPUT_WRITE_CASES = ["summary.json", "timings.csv", "object_1.ply", "view_00000.npz"]


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
@pytest.mark.parametrize("name", OUTPUT_WRITE_CASES)
def test_a_full_disk_while_writing_an_output_names_it(name, tmp_path, monkeypatch, tiny, caplog):
    out = tmp_path / "run"
    full_disk_for(name, monkeypatch)
    base = ["run", "--data.preset", "tiny", "--data.frames", "3", *FAST]
    base[base.index("--views") + 1] = "1"
    assert run_cli([*base, "--out", str(out)], monkeypatch, tiny) == 2
    errors = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert any(f"{name}: No space left on device" in e and "cannot write" in e for e in errors), (
        errors
    )
    assert "--resume" in caplog.text  # the checkpoint is kept, the next command named
    assert not any(p.name in RUN_OUTPUTS for p in out.iterdir())  # nothing committed
    if name == "summary.json":  # (the last write: the same for every earlier one)
        monkeypatch.undo()
        assert run_cli([*base, "--resume", str(out)], monkeypatch, tiny) == 0
        assert (out / "summary.json").is_file()


# the viewer: what it needs is probed before mapping; Rerun's failures are one line, and a failure
# once mapping has started stops the viewer, never the run
def _held_port():
    import socket

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    return sock, sock.getsockname()[1]


def _free_port():
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def viewer_web_port_taken(tmp_path, monkeypatch, held):
    sock, port = _held_port()
    held.append(sock)
    argv = ["--viewer.web", "--viewer.web-port", str(port), "--viewer.grpc-port", str(_free_port())]
    return argv, f"--viewer.web-port {port} cannot be used"


def viewer_grpc_port_taken(tmp_path, monkeypatch, held):
    sock, port = _held_port()
    held.append(sock)
    argv = ["--viewer.web", "--viewer.web-port", str(_free_port()), "--viewer.grpc-port", str(port)]
    return argv, f"--viewer.grpc-port {port} cannot be used"


def viewer_save_under_a_file(tmp_path, monkeypatch, held):
    (tmp_path / "notes.txt").write_text("x")
    target = tmp_path / "notes.txt" / "run.rrd"
    return ["--viewer.save", str(target)], f"--viewer.save {target} cannot be written"


def viewer_save_is_a_folder(tmp_path, monkeypatch, held):
    (tmp_path / "rec.rrd").mkdir()
    return ["--viewer.save", str(tmp_path / "rec.rrd")], "it is a folder"


def viewer_save_disk_full(tmp_path, monkeypatch, held):
    class Vfs:
        f_bavail, f_frsize = 10, 4096

    monkeypatch.setattr(os, "statvfs", lambda p: Vfs())
    target = tmp_path / "run.rrd"
    return [
        "--viewer.save",
        str(target),
    ], f"--viewer.save {target} cannot be written: No space left"


def viewer_rerun_fails_to_serve(tmp_path, monkeypatch, held):
    import vmap_slam.viewer as viewer

    port = _free_port()

    def fails(rr, args, application):  # (the port taken between the probe and Rerun)
        raise RuntimeError(
            f"Failed to create server: Address already in use (os error 98): (127.0.0.1:{port})"
        )

    monkeypatch.setattr(viewer, "_open_stream", fails)
    argv = ["--viewer.web", "--viewer.web-port", str(port), "--viewer.grpc-port", str(_free_port())]
    return argv, f"--viewer.web-port {port}: Rerun failed: Failed to create server"


def viewer_fails_mid_run(tmp_path, monkeypatch, held):
    import vmap_slam.viewer as viewer

    real = viewer.MapViewer._frame

    def second_frame_fails(self, frame, mapper, row):
        if mapper.frames_seen >= 2:
            raise RuntimeError("Failed to write: No space left on device (os error 28)")
        return real(self, frame, mapper, row)

    monkeypatch.setattr(viewer.MapViewer, "_frame", second_frame_fails)
    return ["--viewer.save", str(tmp_path / "run.rrd")], "viewer stopped after frame"


def viewer_fails_after_the_commit(tmp_path, monkeypatch, held):
    import vmap_slam.viewer as viewer

    def fails(self, mapper, meshes):
        raise RuntimeError("Failed to flush: Broken pipe (os error 32)")

    monkeypatch.setattr(viewer.MapViewer, "_finish", fails)
    return ["--viewer.save", str(tmp_path / "run.rrd")], "viewer stopped after frame"


VIEWER_CASES = [
    # (case, setup, exit code: 2 refused before any folder, 0 the run goes on and commits)
    ("web-port-taken", viewer_web_port_taken, 2),
    ("grpc-port-taken", viewer_grpc_port_taken, 2),
    ("save-under-a-file", viewer_save_under_a_file, 2),
    ("save-is-a-folder", viewer_save_is_a_folder, 2),
    ("save-disk-full", viewer_save_disk_full, 2),
    ("rerun-fails-to-serve", viewer_rerun_fails_to_serve, 2),
    ("rerun-fails-mid-run", viewer_fails_mid_run, 0),
    ("rerun-fails-after-the-commit", viewer_fails_after_the_commit, 0),
]


@pytest.mark.parametrize("case, setup, code", VIEWER_CASES, ids=[c[0] for c in VIEWER_CASES])
def test_viewer_faults_are_one_line_and_never_lose_the_run(
    case, setup, code, tmp_path, monkeypatch, tiny, caplog
):
    pytest.importorskip("rerun")
    held: list = []
    out = tmp_path / "run"
    try:
        extra, message = setup(tmp_path, monkeypatch, held)
        argv = ["run", "--data.preset", "tiny", "--data.frames", "3", *FAST, "--out", str(out)]
        assert run_cli([*argv, *extra], monkeypatch, tiny) == code
    finally:
        for sock in held:
            sock.close()
    assert message in caplog.text, caplog.text
    assert "Traceback" not in caplog.text
    if code == 2:
        assert not out.exists()  # refused before any folder was made, or the folder undone
    else:
        lines = [r for r in caplog.records if "viewer stopped" in r.getMessage()]
        assert len(lines) == 1 and lines[0].levelname == "WARNING"  # said once
        assert (out / "summary.json").is_file() and not (out / PARTIAL).exists()


def test_there_are_at_least_150_fault_cases():
    cli = [name for name in globals() if name.startswith("test_cli_")] + ["(two changes)"]
    others = [
        test_an_unwritable_run_folder_is_named_before_any_work,
        test_a_lock_in_a_folder_that_cannot_be_made_names_it,
        test_a_killed_holder_never_blocks_the_next,
        test_a_fresh_run_that_fails_leaves_no_folder_behind,
    ]
    total = (
        len(others)
        + len(DATASET_CASES)
        + len(VIEW_CASES)
        + 1
        + len(JOURNAL_CASES)
        + len(FILE_CASES)
        + len(DISK_CASES)
        + len(COMMIT_CASES)
        + len(LOCK_CASES)
        + len(THREAD_CASES)
        + len(OUTPUT_WRITE_CASES)
        + len(VIEWER_CASES)
        + len(cli)
    )
    assert total >= 150, total
