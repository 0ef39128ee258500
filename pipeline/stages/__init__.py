"""The registered stages, in the order they run.

Each module exports ``STAGE`` (a ``runner.Stage``): a thin adapter from trial files and
upstream tables to the pure functions of ``dfpipe.calibration`` and ``dfpipe.pipeline``.
A new stage is one module with its ``STAGE``, added to ``REGISTRY`` below in run order.
"""

from __future__ import annotations

from ..runner import Stage
from . import body, calibration, triangulation, wingbeats, wings

REGISTRY: dict[str, Stage] = {
    s.name: s
    for s in (calibration.STAGE, triangulation.STAGE, body.STAGE, wings.STAGE, wingbeats.STAGE)
}

__all__ = ["REGISTRY"]
