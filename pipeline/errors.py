"""The one exception type for bad input: it names the file, the key or column, and why."""

from __future__ import annotations

import unicodedata
from pathlib import Path

__all__ = ["FolderBusy", "MissingExtra", "TrialError", "printable"]


class TrialError(Exception):
    """Bad trial input. ``str()`` reads "FILE: WHERE: what was expected".

    path : the file at fault (or the trial folder).
    where : the key (``[calibration] wand_length``), column (``pt3_cam2_Y``) or row.
    """

    def __init__(self, path: str | Path | None, where: str | None, message: str) -> None:
        self.path = None if path is None else Path(path)
        self.where = where
        self.message = message
        parts = [str(self.path)] if self.path is not None else []
        if where:
            parts.append(where)
        parts.append(message)
        super().__init__(": ".join(parts))


class MissingExtra(RuntimeError):
    """An optional dependency (a ``dfpipe[extra]``) is needed and not installed; the message
    says what to install. The CLI prints it and exits with 1."""


class FolderBusy(Exception):
    """The output folder is locked by another dfpipe run (``str()`` names the holder)."""


def printable(text: object) -> str:
    """``text`` safe for a terminal: control and format characters (escape sequences, bidi
    overrides, NUL) are shown as ``\\x1b``-style escapes; newlines and tabs stay."""
    return "".join(
        ch
        if ch in "\n\t" or unicodedata.category(ch) not in ("Cc", "Cf", "Co", "Cs")
        else ascii(ch)[1:-1]
        for ch in str(text)
    )
