"""The output folder of a run: where it may be, who holds it, and how a run's new files
enter it together (file layer; the runner decides what to write).

A run never writes into the output folder's own files while it computes. It

1. takes the folder's lock (``FolderLock``: ``.dfpipe.lock``, an ``flock`` that the kernel
   releases when its process dies, even by kill -9, holding the pid, host and start time
   for the message a second run gets);
2. finishes or removes what interrupted runs left (``recover``);
3. writes every new table, and the new manifest, into a private staging folder inside the
   output folder (``Staging``: ``.dfpipe-staging-<pid>-<random>/``, same filesystem, so a
   rename moves a file into place);
4. commits: a journal (``commit.json``: the files to move in, the files to remove) is
   written atomically into the staging folder — the commit point — then the tables are
   renamed into place, stale ones removed, and the manifest renamed last.

Until the journal exists the previous complete set is untouched, whatever happens (an
exception, a full disk, kill -9): the next start removes the staging folder. After it, a
kill within the renames (microseconds) leaves the journal, and the next start completes
the commit (``recover``) before it reads anything, so every dfpipe command sees either the
previous complete set or the new one, never a mix.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import socket
import stat
import tempfile
from collections.abc import Callable, Iterable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from .errors import FolderBusy, TrialError
from .fsguard import regular_size
from .io import atomic_write, fault_point, write_json

__all__ = [
    "JOURNAL",
    "LOCK_NAME",
    "STAGING_PREFIX",
    "FolderLock",
    "Staging",
    "check_path_text",
    "output_folder",
    "recover",
]

LOCK_NAME = ".dfpipe.lock"
STAGING_PREFIX = ".dfpipe-staging-"
JOURNAL = "commit.json"
MANIFEST = "manifest.json"


def check_path_text(path: str | Path, where: str) -> None:
    """TrialError for a path the OS cannot take (a NUL byte), before any use of it."""
    if "\0" in os.fspath(path):
        raise TrialError(None, where, f"path {os.fspath(path)!r} contains a NUL byte")


def output_folder(root: Path, out_dir: str | Path | None) -> Path:
    """The folder a run writes: ``out_dir`` as given, or ``root/dfpipe``.

    TrialError when it exists and is not a folder, or when the default ``root/dfpipe`` is a
    symlink leaving the trial folder (a run writes only inside the trial unless ``--out``
    names another folder).
    """
    if out_dir is not None:
        check_path_text(out_dir, "--out")
        out = Path(out_dir)
        if out.exists() and not out.is_dir():
            raise TrialError(out, "--out", "exists and is not a folder")
        return out
    out = root / "dfpipe"
    if out.is_symlink():
        target = out.resolve()
        if not target.is_relative_to(root.resolve()):
            raise TrialError(
                out,
                None,
                f"is a symlink to {target}, outside the trial folder: dfpipe writes only "
                "inside the trial (remove the link, or name the folder with --out)",
            )
    if out.exists() and not out.is_dir():
        raise TrialError(out, None, "exists and is not a folder (dfpipe writes its outputs there)")
    return out


def _is_name(name: Any) -> bool:
    """A plain file name of the folder itself (no separator, not . or ..)."""
    return isinstance(name, str) and name not in ("", ".", "..") and "/" not in name


class FolderLock:
    """The exclusive lock of an output folder, as a context manager.

    ``FolderBusy`` names the holder (pid, host, start) when another run has it. A lock left
    by a killed run is free (the kernel drops an flock with its process) and is taken over.
    In a folder where the lock file cannot be created (read-only), the run goes on unlocked:
    it can only reuse what is there, since it cannot write either.
    """

    def __init__(self, folder: Path, log: Callable[[str], None] = lambda msg: None) -> None:
        self.path = Path(folder) / LOCK_NAME
        self.log = log
        self.fd: int | None = None
        self.owner = False

    def __enter__(self) -> FolderLock:
        flags = os.O_NOFOLLOW | os.O_NONBLOCK
        while True:
            try:
                fd, self.owner = os.open(self.path, os.O_RDWR | os.O_CREAT | flags, 0o644), True
            except OSError as exc:
                if exc.errno == errno.ELOOP:  # a symlink in our lock's place: never follow it
                    os.unlink(self.path)
                    continue
                if exc.errno == errno.ENOENT:  # an empty folder just removed by its maker
                    self.path.parent.mkdir(parents=True, exist_ok=True)
                    continue
                if exc.errno not in (errno.EACCES, errno.EPERM, errno.EROFS):
                    raise
                try:  # read-only folder: lock the file that is there, if any
                    fd, self.owner = os.open(self.path, os.O_RDONLY | flags), False
                except FileNotFoundError:
                    return self
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                os.close(fd)
                raise TrialError(self.path, None, "not a regular file: remove it")
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 512, 0).decode("utf-8", "replace").strip()
                os.close(fd)
                raise FolderBusy(
                    f"{self.path.parent}: in use by another dfpipe run "
                    f"({holder or 'holder unknown'}); wait for it to end, or use another --out"
                ) from None
            # A run that ends unlinks the lock file: the one we hold must still be at the path.
            try:
                st = os.lstat(self.path)
            except FileNotFoundError:
                os.close(fd)
                continue
            fst = os.fstat(fd)
            if (st.st_dev, st.st_ino) != (fst.st_dev, fst.st_ino):
                os.close(fd)
                continue
            self.fd = fd
            break
        if self.owner:
            stale = os.pread(self.fd, 512, 0).decode("utf-8", "replace").strip()
            if stale:
                self.log(f"note: took over the lock of an ended run ({stale})")
            info = (
                f"pid {os.getpid()} on {socket.gethostname()}, started "
                f"{datetime.now(UTC).isoformat(timespec='seconds')}"
            )
            os.ftruncate(self.fd, 0)
            os.pwrite(self.fd, info.encode() + b"\n", 0)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.fd is None:
            return
        if self.owner:
            try:
                self.path.unlink()  # while still holding it; see the inode check above
            except OSError:
                pass
        os.close(self.fd)
        self.fd = None


class Staging:
    """The private folder of one run's new files, inside the output folder, and its commit."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self._dir: Path | None = None
        self.files: list[str] = []
        self.committed = False

    def path(self, name: str) -> Path:
        """Where a new output ``name`` is written (the staging folder is made on first use)."""
        if not _is_name(name):
            raise ValueError(f"not a file name of the output folder: {name!r}")
        if self._dir is None:
            self._dir = Path(
                tempfile.mkdtemp(prefix=f"{STAGING_PREFIX}{os.getpid()}-", dir=self.folder)
            )
        if name not in self.files:
            self.files.append(name)
        return self._dir / name

    def commit(self, manifest: dict[str, Any], remove: Iterable[str]) -> None:
        """Move the staged files and ``manifest`` into the output folder and remove the files
        named in ``remove`` (stale outputs): all of it or, until the journal, none."""
        man = self.path(MANIFEST)
        write_json(man, manifest)
        moves = [n for n in self.files if n != MANIFEST] + [MANIFEST]
        for name in moves:
            _fsync(self._dir / name)
        journal = {"moves": moves, "remove": sorted(set(remove) - set(moves))}
        with atomic_write(self._dir / JOURNAL) as tmp:
            tmp.write_text(json.dumps(journal))
        self.committed = True
        _fsync(self._dir)  # the commit point is on disk
        _apply(self._dir, journal)

    def discard(self) -> None:
        """Remove the staging folder and everything in it (the run did not complete). After
        the commit point it stays: the next start completes the commit from it."""
        if self._dir is not None and not self.committed:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _apply(staging: Path, journal: dict[str, Any]) -> None:
    """Carry out a committed journal; safe to repeat after an interruption (a file already
    moved is no longer in the staging folder)."""
    folder = staging.parent
    moves = journal["moves"]
    for name in moves[:-1]:
        if (staging / name).exists():
            fault_point(f"commit {name}")
            os.replace(staging / name, folder / name)
    for name in journal["remove"]:
        target = folder / name
        if target.is_symlink() or target.is_file():
            fault_point(f"remove {name}")
            target.unlink(missing_ok=True)
    last = moves[-1]
    if (staging / last).exists():
        fault_point(f"commit {last}")
        os.replace(staging / last, folder / last)
    _fsync(folder)
    shutil.rmtree(staging, ignore_errors=True)


def _journal(staging: Path) -> dict[str, Any] | None:
    """The staging folder's committed journal, or None (no commit point reached)."""
    path = staging / JOURNAL
    if regular_size(path) is None:
        return None
    try:
        j = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    ok = (
        isinstance(j, dict)
        and isinstance(j.get("moves"), list)
        and isinstance(j.get("remove"), list)
        and j["moves"]
        and all(_is_name(n) for n in j["moves"] + j["remove"])
    )
    return j if ok else None


def recover(folder: Path, log: Callable[[str], None] = lambda msg: None) -> None:
    """Finish the commit of a run killed within it, and remove what interrupted runs left
    (staging folders without a journal, atomic writes' ``.*.tmp`` files).

    Call with the folder's lock held: then no staging folder belongs to a live run.
    """
    try:
        entries = sorted(os.scandir(folder), key=lambda e: e.name)
    except FileNotFoundError:
        return
    for e in entries:
        path = Path(e.path)
        try:
            if e.name.startswith(STAGING_PREFIX) and e.is_dir(follow_symlinks=False):
                journal = _journal(path)
                if journal is not None:
                    _apply(path, journal)
                    log("note: completed the commit of an interrupted run")
                else:
                    shutil.rmtree(path)
                    log(f"note: removed {e.name}/, left by an interrupted run")
            elif e.name.startswith(STAGING_PREFIX) or (
                e.name.startswith(".")
                and e.name.endswith(".tmp")
                and e.is_file(follow_symlinks=False)
            ):
                path.unlink()
                log(f"note: removed {e.name}, left by an interrupted write")
        except PermissionError:
            if e.name.startswith(STAGING_PREFIX) and _journal(path) is not None:
                raise  # a half-committed set must not be read as if it were whole
            # A read-only folder keeps its leftovers; the run can still reuse outputs.
