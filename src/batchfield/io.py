"""Checkpoints: atomic, tensors-only, self-verifying files that restore training bit-for-bit.

Files are written with :func:`torch.save` to a temporary file in the target folder, flushed to
disk and renamed over the target (:func:`os.replace`), so a crash mid-write never leaves a
half-written checkpoint under the real name. They are read with ``torch.load(weights_only=True)``:
only tensors and plain Python containers/numbers/strings are accepted, no code is ever executed.

Every file carries a SHA-256 of each tensor (its dtype, shape and bytes, hashed in place for
contiguous CPU tensors) and one of everything else (keys, numbers, strings, nesting). Loading
recomputes them and names the file and the first entry that differs, so a flipped byte on disk
is an error, never a silently different state. (Files of format version 1, written before the
checksums, are still read, unverified.) A hostile file is bounded before it is walked: at most
:data:`MAX_DEPTH` levels of nesting and :data:`MAX_NODES` entries, a container counted each time
it is reached (a small file of shared references that would unfold into billions of entries is
refused after its first :data:`MAX_NODES`, not walked for hours).

:class:`FolderLock` is the exclusive lock of an output folder (a run folder, a dataset folder):
a second process that asks for it fails at once, naming the folder and the holder, and the
operating system releases it when its holder dies in any way.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import socket
import sys
import tempfile
import time
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .bank import ModelBank

__all__ = [
    "MAX_DEPTH",
    "MAX_NODES",
    "FolderInUseError",
    "FolderLock",
    "fsync_folder",
    "load_bank",
    "load_state",
    "save_bank",
    "save_state",
    "write_atomic",
]

#: the deepest nesting of dicts and lists a checkpoint may hold
MAX_DEPTH = 64
#: the most entries (tensors, values, containers) a checkpoint may hold
MAX_NODES = 2_000_000

_FORMAT = "batchfield-checkpoint"
_FORMAT_VERSION = 2
_READS = (1, 2)
_PLAIN = (str, int, float, bool, type(None))


class _Unbounded(ValueError):
    """A state beyond the bounds a checkpoint may have (:data:`MAX_DEPTH`, :data:`MAX_NODES`)."""


def _check_plain(obj: Any, where: str, depth: int = 0) -> None:
    if isinstance(obj, torch.Tensor) or isinstance(obj, _PLAIN):
        return
    if isinstance(obj, (Mapping, list, tuple)) and depth >= MAX_DEPTH:
        raise ValueError(f"{where[:200]}: nested more than {MAX_DEPTH} deep")
    if isinstance(obj, Mapping):
        for k, v in obj.items():
            if not isinstance(k, (str, int)):
                raise ValueError(f"{where}: keys must be str or int, got {k!r}")
            _check_plain(v, f"{where}[{k!r}]", depth + 1)
        return
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _check_plain(v, f"{where}[{i}]", depth + 1)
        return
    raise ValueError(
        f"{where} is a {type(obj).__name__}: checkpoints hold only tensors, numbers, strings, "
        "lists and dicts (so that loading never runs code)"
    )


def _tensor_digest(t: torch.Tensor) -> str:
    t = t.detach()
    if t.layout != torch.strided:
        raise ValueError(f"checkpoints hold dense tensors only, got layout {t.layout}")
    flat = t.to("cpu").contiguous().reshape(-1)  # (no copy for contiguous CPU tensors)
    h = hashlib.sha256(f"{t.dtype}{tuple(t.shape)}".encode())
    h.update(memoryview(flat.view(torch.uint8).numpy()))  # type: ignore[arg-type]
    return h.hexdigest()


def _checksums(state: Any) -> dict[str, Any]:
    """``{"tensors": {entry: sha256}, "structure": sha256}`` of a tensors-only nested state; an
    entry is the path of keys and indices, e.g. ``state/'bank'/'params'/'head.weight'``."""
    tensors: dict[str, str] = {}
    structure = hashlib.sha256()
    nodes = 0  # visits: a container reached twice (a shared reference) counts twice

    def walk(obj: Any, where: str, depth: int = 0) -> None:
        nonlocal nodes
        nodes += 1
        if nodes > MAX_NODES:
            raise _Unbounded(f"it holds more than {MAX_NODES} entries")
        if isinstance(obj, (Mapping, list, tuple)):
            if depth >= MAX_DEPTH:
                raise _Unbounded(f"entry {where[:200]} is nested more than {MAX_DEPTH} deep")
        if isinstance(obj, torch.Tensor):
            tensors[where] = _tensor_digest(obj)
            structure.update(f"{where}=tensor;".encode())
        elif isinstance(obj, Mapping):
            structure.update(f"{where}=dict{len(obj)};".encode())
            for k, v in obj.items():
                walk(v, f"{where}/{k!r}", depth + 1)
        elif isinstance(obj, (list, tuple)):
            structure.update(f"{where}=seq{len(obj)};".encode())
            for i, v in enumerate(obj):
                walk(v, f"{where}/{i}", depth + 1)
        else:
            structure.update(f"{where}={type(obj).__name__}:{obj!r};".encode())

    walk(state, "state")
    return {"tensors": tensors, "structure": structure.hexdigest()}


def _verify(path: Path, payload: Mapping[str, Any]) -> None:
    saved = payload.get("checksums")
    if (
        not isinstance(saved, Mapping)
        or not isinstance(saved.get("tensors"), Mapping)
        or not isinstance(saved.get("structure"), str)
    ):
        raise ValueError(f"checkpoint {path} is corrupt: its checksums are missing or damaged")
    state = payload.get("state")
    try:
        now = _checksums(state)
    except _Unbounded as err:
        raise ValueError(f"checkpoint {path} is corrupt or hostile: {err}") from None
    for where, digest in now["tensors"].items():
        if saved["tensors"].get(where) != digest:
            raise ValueError(
                f"checkpoint {path} is corrupt: entry {where} does not match its checksum"
            )
    missing = sorted(set(saved["tensors"]) - set(now["tensors"]))
    if missing:
        raise ValueError(f"checkpoint {path} is corrupt: entry {missing[0]} is missing")
    if now["structure"] != saved["structure"]:
        raise ValueError(
            f"checkpoint {path} is corrupt: its keys, numbers or strings do not match their "
            "checksum"
        )


def _write_error(path: Path, err: BaseException) -> OSError:
    """An ``OSError`` naming ``path`` for a failed write: torch's writer reports a full disk as
    ``RuntimeError: [enforce fail at inline_container.cc] unexpected pos``, which names neither
    the file nor the cause; the free space of the folder tells which it was."""
    code = getattr(err, "errno", None)
    if code is None:
        try:
            st = os.statvfs(path.parent)
            if st.f_bavail * st.f_frsize < (1 << 20):
                code = errno.ENOSPC
        except (OSError, AttributeError):
            pass
    if code is None:
        return OSError(f"cannot write {path}: {' '.join(str(err).split())[:300]}")
    return OSError(code, f"cannot write {path}: {os.strerror(code)}")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def fsync_folder(folder: str | os.PathLike) -> None:
    """Make the renames in ``folder`` durable, where the platform allows it (a no-op where a
    folder cannot be opened or synced)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_atomic(path: str | os.PathLike, data: str | bytes) -> Path:
    """Write ``data`` to ``path`` so that a crash leaves either the old file or the new one whole:
    a temporary file in the same folder, flushed to disk, renamed over ``path``, the rename made
    durable.

    Args:
        path: the file; its folder must exist.
        data: text (written as UTF-8) or bytes.

    Returns:
        The path written.

    Raises:
        OSError: naming ``path`` and the cause (a full disk says ``No space left on device``, a
            read-only folder ``Permission denied`` or ``Read-only file system``); the old file,
            if any, is left as it was.

    Example:
        >>> import tempfile, pathlib
        >>> target = pathlib.Path(tempfile.mkdtemp()) / "summary.json"
        >>> write_atomic(target, '{"frames": 20}').read_text()
        '{"frames": 20}'
    """
    blob = data.encode() if isinstance(data, str) else bytes(data)
    return _replace_atomically(Path(path), lambda fh: fh.write(blob), (OSError,))


def _replace_atomically(
    path: Path, write: Callable[[Any], Any], failures: tuple[type[BaseException], ...]
) -> Path:
    """``write(file)`` into a temporary file beside ``path``, flushed to disk, renamed over
    ``path``, the rename made durable; a failure of one of ``failures`` becomes an ``OSError``
    naming ``path`` (no temporary file is left)."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as err:
        raise _write_error(path, err) from None
    try:
        # mkstemp makes the file 0600; give it the mode open() would (0666 less the umask)
        os.chmod(tmp, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(err, failures):
            raise _write_error(path, err) from None
        raise
    fsync_folder(path.parent)  # make the rename itself durable
    return path


def save_state(state: Mapping[str, Any], path: str | os.PathLike) -> Path:
    """Atomically write a tensors-only nested dict to ``path``.

    Args:
        state: nested dicts / lists of tensors, numbers, strings, bools and ``None``.
        path: target file; its folder is created if needed.

    Returns:
        The path written.

    Raises:
        ValueError: if ``state`` holds anything else (an object, a module, a function).

    Example:
        >>> import tempfile, pathlib
        >>> target = pathlib.Path(tempfile.mkdtemp()) / "state.pt"
        >>> _ = save_state({"step": 3, "w": torch.ones(2)}, target)
        >>> load_state(target)["step"]
        3
    """
    _check_plain(state, "state")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = dict(state)
    try:
        checksums = _checksums(state)
    except _Unbounded as err:
        raise ValueError(f"state for {path} cannot be saved: {err}") from None
    payload = {
        "format": _FORMAT,
        "format_version": _FORMAT_VERSION,
        "state": state,
        "checksums": checksums,
    }
    # (torch's writer reports a full disk as a RuntimeError)
    return _replace_atomically(path, lambda fh: torch.save(payload, fh), (OSError, RuntimeError))


def _gist(err: BaseException) -> str:
    """The line of a torch.load error that says what was wrong (its messages run to a page of
    advice), at most 200 characters."""
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    for line in lines:
        if "WeightsUnpickler error" in line or "Unsupported" in line:
            return line[:200]
    return (lines[0] if lines else type(err).__name__)[:200]


def load_state(
    path: str | os.PathLike, map_location: torch.device | str | None = "cpu"
) -> dict[str, Any]:
    """Read a file written by :func:`save_state` without executing any code.

    Every tensor and the rest of the state are checked against the checksums stored in the file.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: if the file is truncated, corrupt (a checksum differs: the entry is named),
            not a batchfield checkpoint, or holds anything but tensors and plain values; the
            message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError) as err:
        raise ValueError(f"checkpoint {path} is truncated or corrupt: {_gist(err)}") from None
    except Exception as err:  # unpickling errors of weights_only mode, damaged pickles
        raise ValueError(
            f"checkpoint {path} is corrupt or holds objects other than tensors and plain "
            f"values: {type(err).__name__}: {_gist(err)}"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != _FORMAT:
        raise ValueError(f"{path} is not a batchfield checkpoint")
    version = payload.get("format_version")
    if type(version) is not int or version not in _READS:
        raise ValueError(
            f"checkpoint {path} has format version {version!r}, this batchfield reads {_READS}"
        )
    if not isinstance(payload.get("state"), dict):
        raise ValueError(f"checkpoint {path} is corrupt: it holds no state")
    if version != 1 or "checksums" in payload:  # (version 1 files carry none)
        _verify(path, payload)
    return payload["state"]


def save_bank(
    bank: ModelBank, path: str | os.PathLike, *, extra: Mapping[str, Any] | None = None
) -> Path:
    """Atomically save a bank (parameters, optimiser state, slot table, random stream).

    Args:
        bank: the bank to save.
        path: target file.
        extra: optional tensors-only metadata stored beside the bank (read back by
            :func:`load_state` as ``state["extra"]``).

    Example:
        >>> import tempfile, pathlib
        >>> from batchfield.nn import StackedMLP
        >>> bank = ModelBank(lambda: StackedMLP(3, 8, 2, 1), capacity=4, seed=0)
        >>> _ = bank.add(2)
        >>> target = pathlib.Path(tempfile.mkdtemp()) / "bank.pt"
        >>> _ = save_bank(bank, target, extra={"frame": 120})
        >>> restored = load_bank(target, lambda: StackedMLP(3, 8, 2, 1))
        >>> restored.live_ids, torch.equal(restored.params["head", "weight"], bank.params["head", "weight"])
        ([0, 1], True)
    """
    state: dict[str, Any] = {"bank": bank.state_dict()}
    if extra is not None:
        state["extra"] = dict(extra)
    return save_state(state, path)


def load_bank(
    path: str | os.PathLike,
    factory: Callable[[], nn.Module],
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
    **bank_kwargs: Any,
) -> ModelBank:
    """Rebuild a bank from a checkpoint written by :func:`save_bank`.

    Args:
        path: checkpoint file.
        factory: the same model factory the bank was built with (code is never read from the file).
        device: where to put the bank (default: CPU).
        dtype: the dtype to load into (default: the saved dtype).
        bank_kwargs: further :class:`ModelBank` arguments (e.g. ``backend="vmap"``).

    Raises:
        ValueError: for a truncated/corrupt file or an architecture mismatch, naming the file.
    """
    state = load_state(path)
    if "bank" not in state:
        raise ValueError(f"checkpoint {path} holds no bank (keys: {sorted(state)})")
    saved = state["bank"]
    if dtype is None:
        name = saved.get("dtype", "float32") if isinstance(saved, Mapping) else "float32"
        dtype = getattr(torch, name, None)
        if not isinstance(dtype, torch.dtype):
            raise ValueError(f"checkpoint {path} names unknown dtype {name!r}")
    bank_kwargs.setdefault(
        "backend", saved.get("backend", "auto") if isinstance(saved, Mapping) else "auto"
    )
    capacity = 1
    if isinstance(saved, Mapping) and isinstance(saved.get("slots"), Mapping):
        declared = saved["slots"].get("capacity", 1)
        params = saved.get("params")
        rows = {
            int(t.shape[0]) if t.dim() > 0 else -1
            for t in (params.values() if isinstance(params, Mapping) else ())
            if isinstance(t, torch.Tensor)
        }
        if type(declared) is not int or declared < 1 or (rows and rows != {declared}):
            # (a declared size is checked against the stored tensors before anything is
            # allocated for it: a slot table claiming 10^13 slots is an error, not a MemoryError)
            raise ValueError(
                f"checkpoint {path} is corrupt: its slot table declares capacity {declared!r} but "
                f"its parameters hold {sorted(rows) if rows else 'no'} rows"
            )
        capacity = declared
    bank = ModelBank(
        factory, capacity=max(capacity, 1), device=device, dtype=dtype, seed=0, **bank_kwargs
    )
    try:
        bank.load_state_dict(saved)
    except ValueError as err:
        raise ValueError(f"checkpoint {path}: {err}") from None
    return bank


class FolderInUseError(OSError):
    """Another process holds the :class:`FolderLock` of a folder (``errno`` is ``EBUSY``)."""

    def __str__(self) -> str:
        return str(self.strerror)


class FolderLock:
    """The exclusive lock of an output folder, held from :meth:`acquire` to :meth:`release`.

    The lock is an ``fcntl.flock`` on a small file in the folder, which the operating system
    releases when its holder exits in any way (a ``kill -9`` included): a crashed process never
    blocks the next one. A second process (or a second ``FolderLock`` in this one) that asks for
    a held lock fails at once with :class:`FolderInUseError`, whose message names the folder and
    the holder (its process id, host, start time and command line, written into the lock file).
    The lock file stays in the folder after :meth:`release` (removing it would let two processes
    lock two different files); tools that check whether a folder is empty should ignore it
    (:attr:`name`). Where ``fcntl`` does not exist (Windows), the lock is advisory only: it
    records its holder but cannot exclude another process.

    Args:
        folder: the folder to lock; it is created if needed.
        what: what the folder is, for the error message (e.g. ``"vmap-slam run folder"``).
        name: the lock file's name.

    Example:
        >>> import tempfile
        >>> folder = tempfile.mkdtemp()
        >>> with FolderLock(folder, what="run folder"):
        ...     FolderLock(folder, what="run folder").acquire()
        Traceback (most recent call last):
        ...
        batchfield.io.FolderInUseError: ... is in use by another process ...
    """

    name = ".batchfield-lock"

    def __init__(
        self, folder: str | os.PathLike, *, what: str = "folder", name: str | None = None
    ) -> None:
        self.folder = Path(folder)
        self.what = what
        if name is not None:
            self.name = name
        self._handle: Any = None

    @property
    def path(self) -> Path:
        return self.folder / self.name

    @property
    def held(self) -> bool:
        return self._handle is not None

    def holder(self) -> str:
        """Who holds (or last held) the lock, as written in its file (``"unknown"`` if unsaid)."""
        try:
            info = json.loads(self.path.read_text())
            return (
                f"pid {info['pid']} on {info['host']} since "
                f"{time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(info['since']))}: "
                f"{info['command'][:200]}"
            )
        except (OSError, ValueError, KeyError, TypeError):
            return "holder unknown"

    def acquire(self) -> FolderLock:
        """Take the lock (creating the folder if needed); returns ``self``.

        Raises:
            FolderInUseError: another holder has it (the message names the folder and holder).
            OSError: the folder cannot be created or written (naming it).
        """
        if self._handle is not None:
            raise FolderInUseError(errno.EBUSY, f"{self.what} {self.folder} is already locked")
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            handle = open(self.path, "a+")
        except OSError as err:
            raise OSError(
                err.errno, f"{self.what} {self.folder} cannot be written: {err.strerror or err}"
            ) from None
        try:
            import fcntl
        except ImportError:  # pragma: no cover - Windows: advisory only
            fcntl = None  # type: ignore[assignment]
        if fcntl is not None:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                handle.close()
                raise FolderInUseError(
                    errno.EBUSY,
                    f"{self.what} {self.folder} is in use by another process ({self.holder()}): "
                    "wait for it to finish, or stop it",
                ) from None
        try:
            handle.seek(0)
            handle.truncate()
            handle.write(
                json.dumps(
                    {
                        "pid": os.getpid(),
                        "host": socket.gethostname(),
                        "since": time.time(),
                        "command": " ".join(sys.argv),
                    }
                )
            )
            handle.flush()
        except OSError:
            pass  # (a full disk: the lock holds, only its note of the holder is missing)
        self._handle = handle
        return self

    def release(self) -> None:
        """Give the lock back (no-op if not held)."""
        if self._handle is not None:
            handle, self._handle = self._handle, None
            handle.close()  # (closing the file releases the flock)

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:
        self.release()
