"""Start-up of a command that runs trials: its heavy imports with the cyclic GC paused.

Importing pandas, SciPy and the stages creates ~10⁶ objects; the cyclic garbage collector
runs ~250 times meanwhile (≈ 0.1 s of a 2,000-frame run's 1 s of imports on the reference
machine) and every later full collection walks them all again (≈ 0.07 s per trial). None of
them is garbage: they live as long as the process. So the imports run with the collector
paused, and what they made is frozen (``gc.freeze``): moved out of the collector's sight, as
long-lived servers do after start-up.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["heavy_imports"]

_done = False


@contextmanager
def heavy_imports() -> Iterator[None]:
    """Within the block the collector is paused; after it, everything alive is frozen and
    the collector runs again. Once per process: later blocks (a worker's next trial) only
    import what is already imported, and freezing their garbage would keep it forever.
    First, glibc's malloc is kept to one arena (``parallel.one_malloc_arena``)."""
    global _done
    if _done:
        yield
        return
    from .parallel import one_malloc_arena

    one_malloc_arena()
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        _done = True
        gc.freeze()
        if enabled:
            gc.enable()
