"""Parse each input file once per run: a bounded memo of parsed tables.

``validate_trial`` reads every file of a trial in full, then the stages read them again
(the tracks up to three times: validation, the DLT-origin check, triangulation). Inside
``parse_once()`` (``run_trial`` enters it) a reader's result is kept, keyed by the file's
resolved path, size and modification time (ns) and the reader's parameters, so the later
reads share the first parse. Outside it nothing is kept: a file edited between two runs
is always read again, even within the file system's timestamp resolution.

Cached arrays are made read-only, so that a caller cannot change what the next one gets.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from ..parallel import thread_map

__all__ = ["MAX_ENTRIES", "memo", "memo_all", "parse_once", "release"]

MAX_ENTRIES = 32
"""Parsed files kept at most (a trial names about ten; a DeepLabCut trial one per camera)."""

T = TypeVar("T")

_state = threading.local()


def _store() -> OrderedDict | None:
    return getattr(_state, "store", None)


@contextmanager
def parse_once() -> Iterator[None]:
    """Memoise file readers within the block (re-entrant); cleared when the outermost exits."""
    outer = _store() is None
    if outer:
        _state.store = OrderedDict()
    try:
        yield
    finally:
        if outer:
            _state.store = None


def _freeze(value: Any) -> Any:
    """Make the arrays of a reader's result read-only (shared between callers)."""
    if isinstance(value, np.ndarray):
        value.setflags(write=False)
    elif isinstance(value, tuple):
        for v in value:
            _freeze(v)
    elif hasattr(value, "__dataclass_fields__"):
        for name in value.__dataclass_fields__:
            _freeze(getattr(value, name))
    return value


def _key(kind: str, path: Path, params: Hashable) -> tuple | None:
    """The memo key of a file (None when it cannot be stat'ed: read, never cached)."""
    try:
        full = Path(path).resolve()
        st = full.stat()
    except OSError:
        return None
    return (kind, str(full), st.st_size, st.st_mtime_ns, params)


def memo(kind: str, path: Path, params: Hashable, read: Callable[[], T]) -> T:
    """``read()``, or its result from earlier in this ``parse_once`` block.

    kind : the reader's name; path : the file it reads; params : whatever else changes its
    result (camera count, likelihood threshold). A file that cannot be stat'ed is read
    (the reader words the error), never cached.
    """
    store = _store()
    key = None if store is None else _key(kind, path, params)
    if key is None:
        return read()
    if key in store:
        store.move_to_end(key)
        return store[key]
    value = _freeze(read())
    store[key] = value
    while len(store) > MAX_ENTRIES:
        store.popitem(last=False)
    return value


def release(paths: Sequence[Path]) -> None:
    """Drop the parses of these files (by any reader) from the memo: for the last reader of
    a large file (the tracks, after triangulation), so that later stages do not hold it."""
    store = _store()
    if store is None:
        return
    names = set()
    for p in paths:
        try:
            names.add(str(Path(p).resolve()))
        except OSError:
            continue
    for key in [k for k in store if k[1] in names]:
        del store[key]


def memo_all(kind: str, paths: Sequence[Path], read: Callable[[Path], T]) -> list[T]:
    """``[memo(kind, p, None, lambda: read(p)) for p in paths]``, the reads in threads.

    For readers that spend their time outside the GIL (pyarrow's CSV parser): the files of
    a multi-camera trial are parsed in parallel, at most one thread per core. Results and
    the memo are handled in this thread, in the order of ``paths``; the first failing path
    (in that order) raises its error, as a loop would.
    """
    store = _store()
    keys = [None if store is None else _key(kind, p, None) for p in paths]
    todo = [i for i, k in enumerate(keys) if k is None or k not in store]
    fresh = dict(zip(todo, thread_map(read, [paths[i] for i in todo]), strict=True))
    got = {i: store[k] for i, k in enumerate(keys) if i not in fresh}  # before any eviction
    for i in got:
        store.move_to_end(keys[i])
    for i in todo:
        k = keys[i]
        if store is not None and k is not None:
            fresh[i] = store[k] = _freeze(fresh[i])
            while len(store) > MAX_ENTRIES:
                store.popitem(last=False)
    return [fresh[i] if i in fresh else got[i] for i in range(len(paths))]
