"""Guards for every file dfpipe opens: regular files only, never a FIFO or device (opening
one blocks or never ends), within a size limit. Light on imports: the CLI's start-up path
(``config``) uses it."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from .errors import TrialError

__all__ = ["MAX_INPUT_BYTES", "check_input", "max_input_bytes", "read_input", "regular_size"]


def regular_size(path: str | Path) -> int | None:
    """The size of ``path`` when it is a regular file itself (not a symlink, FIFO, device or
    folder), else None. Never opens the file (opening a FIFO blocks)."""
    try:
        st = os.lstat(path)
    except (OSError, ValueError):
        return None
    return st.st_size if stat.S_ISREG(st.st_mode) else None


MAX_INPUT_BYTES = 512 << 20
"""Largest input file dfpipe reads (512 MiB; ``DFPIPE_MAX_INPUT_MB`` changes it): about
220,000 frames of 39 markers in 3 cameras. Parsing takes several times a file's size in
memory, so a larger file is refused up front with a message rather than by the OS."""


def max_input_bytes() -> int:
    """MAX_INPUT_BYTES, or ``DFPIPE_MAX_INPUT_MB`` MiB when that is set to a number."""
    env = os.environ.get("DFPIPE_MAX_INPUT_MB", "")
    try:
        return int(float(env) * (1 << 20)) if env else MAX_INPUT_BYTES
    except ValueError:
        return MAX_INPUT_BYTES


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def check_input(path: str | Path) -> int:
    """The size of an input file, after checking it is a regular file (symlinks followed: the
    config keeps them inside the trial) within the size limit; TrialError otherwise. Never
    opens the file, so a FIFO cannot block."""
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError as exc:
        raise TrialError(path, None, "file not found") from exc
    except (OSError, ValueError) as exc:
        raise TrialError(path, None, f"cannot read: {exc}") from exc
    if not stat.S_ISREG(st.st_mode):
        raise TrialError(path, None, f"is {_kind(st.st_mode)}, expected a regular file")
    limit = max_input_bytes()
    if st.st_size > limit:
        raise TrialError(
            path,
            None,
            f"{st.st_size / (1 << 20):.0f} MiB, larger than dfpipe reads "
            f"({limit / (1 << 20):.0f} MiB; set DFPIPE_MAX_INPUT_MB to raise the limit)",
        )
    return st.st_size


def read_input(path: str | Path) -> bytes:
    """The bytes of an input file (``check_input`` first; opened non-blocking and checked
    again, in case it was swapped for a FIFO in between)."""
    path = Path(path)
    check_input(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        with os.fdopen(fd, "rb") as fh:
            if not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):
                raise TrialError(path, None, "expected a regular file")
            return fh.read(max_input_bytes() + 1)
    except OSError as exc:
        raise TrialError(path, None, f"cannot read: {exc}") from exc
