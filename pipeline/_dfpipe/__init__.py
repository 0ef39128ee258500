"""dfpipe: dragonfly flight kinematics from multi-camera marker tracks.

    import dfpipe
    body = dfpipe.load("season-2026", "body", trials=["roll-07"])
    from dfpipe.analysis import regress

The subpackages are ``dfpipe.calibration`` and ``dfpipe.pipeline``; ``load`` and
``analysis`` are imported on first use (``import dfpipe`` stays cheap).
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["analysis", "load"]


def __getattr__(name: str) -> Any:
    if name == "load":
        from dfpipe.pipeline.batch.dataset import load

        return load
    if name == "analysis":
        return importlib.import_module("dfpipe.analysis")
    raise AttributeError(f"module 'dfpipe' has no attribute {name!r}")
