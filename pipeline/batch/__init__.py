"""Many trials: ``dfpipe batch`` (``run.py``) and the dataset it writes (``dataset.py``)."""

from __future__ import annotations

from .dataset import TABLES, load
from .run import BatchResult, find_trials, run_batch

__all__ = ["TABLES", "BatchResult", "find_trials", "load", "run_batch"]
