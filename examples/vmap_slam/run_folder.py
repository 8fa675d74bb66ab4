"""Run folders: one run at a time, and a commit that a crash at any point never leaves half done.

A run folder ``OUT`` holds the outputs of one finished run (:data:`RUN_OUTPUTS`). Its guarantees:

* **One writer.** A run holds the folder's :class:`batchfield.io.FolderLock` (the file
  :data:`LOCK`) from its first check to its commit; a second ``vmap-slam run`` into the folder —
  fresh, ``--overwrite`` or ``--resume`` — fails at once, naming the folder and the holder. The
  operating system drops the lock when its holder dies, so a killed run never blocks the next.
* **Staged work.** Until its commit, everything a run writes (its checkpoints included) lives in
  ``OUT/.vmap-partial/``: an error, a crash or a ``kill -9`` at any frame leaves the folder's
  finished outputs byte-identical, and ``vmap-slam run --resume OUT`` continues from the staged
  checkpoint.
* **A journaled commit.** The commit first writes the journal ``OUT/.vmap-partial/COMMIT``
  (atomically: the list of outputs to move into place and of old outputs to remove), then moves
  and removes, then deletes the journal and the staging folder. A crash before the journal leaves
  the old run whole (and the new one resumable); after it, the folder is *being committed*:
  ``vmap-slam run --resume OUT`` (or ``--overwrite``) completes the commit first (every step of
  it may be repeated), and every other command refuses the folder, naming it and the fix
  (:func:`check_committed`). After the journal is deleted, the new run is whole.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path

import batchfield as bf
from batchfield.io import FolderLock

log = logging.getLogger("vmap_slam")

#: the staging folder inside a run folder
PARTIAL = ".vmap-partial"
#: the commit journal inside the staging folder
JOURNAL = "COMMIT"
#: the lock file of a run folder (:class:`batchfield.io.FolderLock`)
LOCK = ".vmap-lock"
#: what a run writes into its folder (a commit replaces exactly these)
RUN_OUTPUTS = (
    "checkpoint.pt",
    "objects.pt",
    "background.pt",
    "meshes",
    "renders",
    "boxes.json",
    "config.json",
    "timings.csv",
    "association.json",
    "trajectory.json",
    "summary.json",
)


class InterruptedCommitError(ValueError):
    """A run folder whose commit was interrupted: ``vmap-slam run --resume`` completes it."""


def check_committed(folder: Path) -> None:
    """Refuse a run folder whose commit was interrupted (naming it and how to complete it).

    Raises:
        InterruptedCommitError: ``folder`` holds a commit journal.
    """
    folder = Path(folder)
    if (folder / PARTIAL / JOURNAL).exists():
        raise InterruptedCommitError(
            f"{folder} holds a run whose commit was interrupted (its outputs are half replaced): "
            f"complete it with vmap-slam run --resume {folder}"
        )


class RunFolder:
    """A run folder whose outputs are staged in ``OUT/.vmap-partial`` and moved into place only by
    :meth:`commit` (see the module docstring).

    Args:
        out: the run folder.
        resume: whether this run continues the one in ``out`` (its staging folder is kept).
        overwrite: a fresh run may replace the outputs of a non-empty ``out``.

    Raises:
        ValueError: a fresh run without ``overwrite`` into a folder that holds files.
        NotADirectoryError: ``out`` is a file or lies under one.
    """

    def __init__(self, out: Path, *, resume: bool = False, overwrite: bool = False) -> None:
        self.out = Path(out).expanduser()
        self.stage = self.out / PARTIAL
        self.resume = resume
        self.overwrite = overwrite
        self._lock = FolderLock(self.out, what="run folder", name=LOCK)
        self._created: list[Path] = []
        self.committed = False  #: whether :meth:`commit` finished
        for parent in [self.out, *self.out.parents]:
            if parent.exists():
                if not parent.is_dir():
                    where = "is a file" if parent == self.out else f"lies under the file {parent}"
                    raise NotADirectoryError(f"--out {self.out} {where}")
                break
        self._check_empty()

    def _check_empty(self) -> None:
        if self.resume or self.overwrite or not self.out.is_dir():
            return
        if any(p.name != LOCK for p in self.out.iterdir()):
            interrupted = (self.stage / JOURNAL).exists()
            raise ValueError(
                f"--out {self.out} already holds files "
                + ("(a run whose commit was interrupted)" if interrupted else "(an earlier run?)")
                + f": give --overwrite to replace its outputs, or --resume {self.out} to "
                + ("complete it" if interrupted else "continue it")
            )

    def lock(self) -> None:
        """Take the folder's lock (creating the folder), check again that it may be written
        (another run may have filled it since), and complete an interrupted commit (``--resume``
        and ``--overwrite``). Idempotent.

        Raises:
            batchfield.io.FolderInUseError: another run holds the folder.
        """
        if self._lock.held:
            return
        self._created = [p for p in [self.out, *self.out.parents] if not p.exists()]
        self._lock.acquire()
        try:
            self._check_empty()
            if (self.stage / JOURNAL).exists():
                self._complete()
                log.warning("completed the interrupted commit of %s", self.out)
        except BaseException:
            self.abandon(say=False)
            raise

    def prepare(self) -> None:
        """Lock the folder (:meth:`lock`), create its staging folder and prove it can be
        written."""
        self.lock()
        try:
            if not self.resume and self.stage.exists():  # a fresh run: an old partial run goes
                shutil.rmtree(self.stage)
            self.stage.mkdir(exist_ok=True)
            probe = self.stage / ".write-test"
            probe.write_bytes(b"ok")
            probe.unlink()
        except OSError as err:
            self.abandon(say=False)
            raise OSError(f"--out {self.out} cannot be written: {err.strerror or err}") from None

    def commit(self) -> None:
        """Move every staged output into place by the journaled protocol of the module
        docstring; outputs of an earlier run that this run did not write are removed, anything
        else in the folder is left alone. Releases the lock."""
        staged = sorted(p.name for p in self.stage.iterdir() if p.name in RUN_OUTPUTS)
        journal = {"replace": staged, "remove": [n for n in RUN_OUTPUTS if n not in staged]}
        bf.io.write_atomic(self.stage / JOURNAL, json.dumps(journal))
        self._complete()
        self.committed = True
        self._lock.release()

    def _complete(self) -> None:
        """Carry out the journal's moves and removals (each may be repeated), then delete the
        journal and the staging folder."""
        path = self.stage / JOURNAL
        try:
            journal = json.loads(path.read_text())
            replace, remove = list(journal["replace"]), list(journal["remove"])
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise ValueError(f"{path}: the commit journal is damaged ({err})") from None
        for name in [*replace, *remove]:
            if name not in RUN_OUTPUTS:
                raise ValueError(f"{path}: the commit journal names {name!r}, not a run output")
        for name in replace:
            new, target = self.stage / name, self.out / name
            if new.exists() or new.is_symlink():
                _move_into_place(new, target)
            _remove(target.with_name(f".{name}.old"))  # (left by a crash inside the move)
        for name in remove:
            _remove(self.out / name)
        bf.io.fsync_folder(self.out)
        path.unlink()
        shutil.rmtree(self.stage, ignore_errors=True)

    def abandon(self, *, say: bool = True) -> str:
        """After a failure: keep a staging folder that holds a checkpoint or a commit journal (the
        run can be resumed or its commit completed); otherwise remove what this run created,
        leaving the folder as it was. Releases the lock. Returns one line saying what was kept
        and how to go on (logged as an error unless ``say`` is false; nothing is said after a
        finished commit, whose run is whole whatever failed after it)."""
        if self.committed:
            return f"the run was committed to {self.out}"
        try:
            if (self.stage / JOURNAL).exists():
                line = (
                    "the run stopped during its commit: complete it with "
                    f"vmap-slam run --resume {self.out}"
                )
            elif (self.stage / "checkpoint.pt").exists():
                line = (
                    "the run stopped; its checkpoint is kept: continue with "
                    f"vmap-slam run --resume {self.out}"
                )
            else:
                line = f"the run stopped before its first checkpoint: {self.out} is as it was"
                if self._lock.held:
                    shutil.rmtree(self.stage, ignore_errors=True)
                    if self._created:
                        (self.out / LOCK).unlink(missing_ok=True)
                    for p in self._created:  # (deepest first)
                        try:
                            p.rmdir()
                        except OSError:
                            break
        finally:
            self._lock.release()
        if say:
            log.error("%s", line)
        return line


def _move_into_place(new: Path, target: Path) -> None:
    """Rename ``new`` over ``target``: a file atomically; a folder by renaming the old one away
    first (``os.replace`` cannot replace a non-empty folder), then removing it."""
    if not new.is_dir():
        os.replace(new, target)
        return
    old = target.with_name(f".{target.name}.old")
    _remove(old)
    if target.exists():
        os.replace(target, old)
    os.replace(new, target)
    _remove(old)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


__all__ = [
    "JOURNAL",
    "LOCK",
    "PARTIAL",
    "RUN_OUTPUTS",
    "InterruptedCommitError",
    "RunFolder",
    "check_committed",
]
