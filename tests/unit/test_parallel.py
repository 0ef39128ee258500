"""Threads and processes: thread_map's order and errors, the caps a batch worker gets, and
glibc's arena limit."""

from __future__ import annotations

import os
import threading

import pytest

from dfpipe.pipeline import parallel
from dfpipe.pipeline.parallel import (
    capped_threads,
    default_jobs,
    release_memory,
    thread_budget,
    thread_map,
)


def test_thread_map_keeps_order_and_raises_the_first_error_in_item_order():
    assert thread_map(lambda x: x * x, list(range(20))) == [x * x for x in range(20)]

    def fail(x):
        if x in (3, 7):
            raise ValueError(f"item {x}")
        return x

    with pytest.raises(ValueError, match="item 3"):
        thread_map(fail, list(range(10)))


def test_capped_threads_make_thread_map_run_in_the_calling_thread(monkeypatch):
    # A batch worker is one process per core: its thread_map must not split again.
    monkeypatch.delenv("DFPIPE_THREADS", raising=False)
    assert thread_budget() == default_jobs()
    with capped_threads():
        assert os.environ["DFPIPE_THREADS"] == "1" and thread_budget() == 1
        where = thread_map(lambda _: threading.get_ident(), list(range(4)))
        assert set(where) == {threading.get_ident()}
    assert "DFPIPE_THREADS" not in os.environ
    monkeypatch.setenv("DFPIPE_THREADS", "not a number")
    assert thread_budget() == default_jobs()


def test_release_memory_is_harmless():
    release_memory()
    release_memory()


def test_one_malloc_arena_sets_glibcs_arena_limit(monkeypatch):
    calls = []

    class FakeLibc:
        def mallopt(self, param, value):
            calls.append((param, value))
            return 1

    monkeypatch.setattr(parallel, "_glibc", lambda: FakeLibc())
    assert parallel.one_malloc_arena() is True
    assert calls == [(-8, 1)]  # M_ARENA_MAX (malloc.h), one arena
    monkeypatch.setattr(parallel, "_glibc", lambda: None)  # not glibc: nothing to set
    assert parallel.one_malloc_arena() is False
