"""Checkpoints: atomic, tensors-only, self-verifying files that restore training bit-for-bit.

Files are written with :func:`torch.save` to a temporary file in the target folder, flushed to
disk and renamed over the target (:func:`os.replace`), so a crash mid-write never leaves a
half-written checkpoint under the real name. They are read with ``torch.load(weights_only=True)``:
only tensors and plain Python containers/numbers/strings are accepted, no code is ever executed.

Every file carries a SHA-256 of each tensor (its dtype, shape and bytes, hashed in place for
contiguous CPU tensors) and one of everything else (keys, numbers, strings, nesting). Loading
recomputes them and names the file and the first entry that differs, so a flipped byte on disk
is an error, never a silently different state. (Files of format version 1, written before the
checksums, are still read, unverified.)
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .bank import ModelBank

__all__ = ["load_bank", "load_state", "save_bank", "save_state"]

_FORMAT = "batchfield-checkpoint"
_FORMAT_VERSION = 2
_READS = (1, 2)
_PLAIN = (str, int, float, bool, type(None))


def _check_plain(obj: Any, where: str) -> None:
    if isinstance(obj, torch.Tensor) or isinstance(obj, _PLAIN):
        return
    if isinstance(obj, Mapping):
        for k, v in obj.items():
            if not isinstance(k, (str, int)):
                raise ValueError(f"{where}: keys must be str or int, got {k!r}")
            _check_plain(v, f"{where}[{k!r}]")
        return
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _check_plain(v, f"{where}[{i}]")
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
    h.update(memoryview(flat.view(torch.uint8).numpy()))
    return h.hexdigest()


def _checksums(state: Any) -> dict[str, Any]:
    """``{"tensors": {entry: sha256}, "structure": sha256}`` of a tensors-only nested state; an
    entry is the path of keys and indices, e.g. ``state/'bank'/'params'/'head.weight'``."""
    tensors: dict[str, str] = {}
    structure = hashlib.sha256()

    def walk(obj: Any, where: str) -> None:
        if isinstance(obj, torch.Tensor):
            tensors[where] = _tensor_digest(obj)
            structure.update(f"{where}=tensor;".encode())
        elif isinstance(obj, Mapping):
            structure.update(f"{where}=dict{len(obj)};".encode())
            for k, v in obj.items():
                walk(v, f"{where}/{k!r}")
        elif isinstance(obj, (list, tuple)):
            structure.update(f"{where}=seq{len(obj)};".encode())
            for i, v in enumerate(obj):
                walk(v, f"{where}/{i}")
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
    now = _checksums(state)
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


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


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
    payload = {
        "format": _FORMAT,
        "format_version": _FORMAT_VERSION,
        "state": state,
        "checksums": _checksums(state),
    }
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp makes the file 0600; give it the mode open() would (0666 less the umask)
        os.chmod(tmp, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            torch.save(payload, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    try:  # make the rename itself durable
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return path
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)
    return path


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
        raise ValueError(f"checkpoint {path} is truncated or corrupt: {err}") from None
    except Exception as err:  # unpickling errors of weights_only mode, damaged pickles
        raise ValueError(
            f"checkpoint {path} is corrupt or holds objects other than tensors and plain "
            f"values: {type(err).__name__}: {err}"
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
        capacity = int(saved["slots"].get("capacity", 1))
    bank = ModelBank(
        factory, capacity=max(capacity, 1), device=device, dtype=dtype, seed=0, **bank_kwargs
    )
    try:
        bank.load_state_dict(saved)
    except ValueError as err:
        raise ValueError(f"checkpoint {path}: {err}") from None
    return bank
