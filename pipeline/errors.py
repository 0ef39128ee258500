"""The one exception type for bad input: it names the file, the key or column, and why."""

from __future__ import annotations

from pathlib import Path

__all__ = ["MissingExtra", "TrialError"]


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
