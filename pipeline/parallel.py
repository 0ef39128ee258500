"""Worker processes for independent jobs (batch trials, benchmark cells), and threads for
work that runs outside the GIL (pyarrow's CSV reader and writer).

Workers are started with ``spawn``: fresh interpreters that read the thread caps when they
import numpy (a forked child would inherit the parent's already-started BLAS threads, and
forking a process that runs threads is unsafe). The numeric libraries' own thread pools
are capped at one thread per worker: N processes × N threads each would oversubscribe the
cores.
"""

from __future__ import annotations

import ctypes
import functools
import os
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:
    from concurrent.futures import ProcessPoolExecutor

__all__ = [
    "THREAD_VARS",
    "capped_threads",
    "default_jobs",
    "in_thread_map",
    "one_malloc_arena",
    "process_pool",
    "release_memory",
    "thread_budget",
    "thread_map",
]

T = TypeVar("T")
U = TypeVar("U")

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "DFPIPE_THREADS")
"""Environment variables that cap threads: the numeric libraries' and ``thread_map``'s."""


def default_jobs() -> int:
    """The cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def thread_budget() -> int:
    """Threads ``thread_map`` may use: ``DFPIPE_THREADS`` when set (a batch worker's is 1,
    its process being one of one per core), else one per core."""
    try:
        return max(1, int(os.environ["DFPIPE_THREADS"]))
    except (KeyError, ValueError):
        return default_jobs()


@contextmanager
def capped_threads() -> Iterator[None]:
    """Within the block, this process's environment caps the numeric thread pools and
    ``thread_map`` at one thread (workers started inside inherit it); the previous values
    come back after."""
    old = {k: os.environ.get(k) for k in THREAD_VARS}
    for k in THREAD_VARS:
        os.environ[k] = "1"
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextmanager
def process_pool(jobs: int) -> Iterator[ProcessPoolExecutor]:
    """A pool of ``jobs`` spawned workers with capped thread pools (a
    ``concurrent.futures.ProcessPoolExecutor``; ``multiprocessing`` is imported here, as
    only batch and benchmark runs need it)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with (
        capped_threads(),
        ProcessPoolExecutor(
            max_workers=jobs, mp_context=multiprocessing.get_context("spawn")
        ) as pool,
    ):
        yield pool


_local = threading.local()


def in_thread_map() -> bool:
    """Whether this code runs inside ``thread_map``'s workers (which already use the
    cores: nested work should not split itself again)."""
    return getattr(_local, "busy", False)


def thread_map(fn: Callable[[U], T], items: Sequence[U]) -> list[T]:
    """``[fn(x) for x in items]``, in at most one thread per core.

    For work that runs outside the GIL (pyarrow's parser, numpy's copies). The first
    failing item, in the order of ``items``, raises its error, as the loop would.
    """
    workers = min(len(items), thread_budget())
    if workers <= 1 or in_thread_map():
        return [fn(x) for x in items]

    def run(x: U) -> T:
        _local.busy = True
        return fn(x)

    with ThreadPoolExecutor(workers) as pool:
        futures = [pool.submit(run, x) for x in items]
    return [f.result() for f in futures]


@functools.cache
def _glibc() -> Any:
    """glibc (its ``malloc_trim`` and ``mallopt``), or None elsewhere (macOS, Windows, musl)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.malloc_trim, libc.mallopt  # noqa: B018 (both must exist)
    except (OSError, AttributeError):
        return None
    return libc


_M_ARENA_MAX = -8  # mallopt's parameter number (malloc.h)


def one_malloc_arena() -> bool:
    """Keep glibc's malloc to one arena from now on → whether it could be set.

    glibc gives each thread that allocates its own arena, and what a thread frees stays in
    its arena: with the wing pairs (and other ``thread_map`` work) in two threads, a
    100,000-frame run peaked at 1.00 GB instead of 0.78 GB, at the same speed (NumPy
    allocates a few large blocks per operation, so one arena's lock costs nothing). Called
    before a command's imports start any thread (``startup.heavy_imports``).
    """
    libc = _glibc()
    return libc is not None and libc.mallopt(_M_ARENA_MAX, 1) == 1


def release_memory() -> None:
    """Give the memory freed by the last stage back to the operating system.

    Arrow's memory pool keeps the pages of freed buffers, and glibc keeps freed blocks
    below its (adaptive, up to 32 MB) mmap threshold in its arenas, one per thread that
    allocated: after a stage of 100,000 frames that is hundreds of MB the next stage's
    NumPy arrays cannot use. ``release_unused`` and ``malloc_trim(0)`` return them (Dask's
    workers trim the same way); without glibc only Arrow's pool is released.
    """
    arrow = sys.modules.get("pyarrow")
    if arrow is not None:  # Arrow's own pool (mimalloc) keeps freed pages too
        arrow.default_memory_pool().release_unused()
    libc = _glibc()
    if libc is not None:
        libc.malloc_trim(0)
