"""startup.heavy_imports: the collector paused inside, the imports' objects frozen once."""

from __future__ import annotations

import subprocess
import sys
import textwrap


def test_imports_frozen_once_and_collector_back_on():
    code = textwrap.dedent(
        """
        import gc
        from dfpipe.pipeline import parallel
        from dfpipe.pipeline.startup import heavy_imports
        arenas = []
        parallel.one_malloc_arena = lambda: arenas.append(1)
        runs = []
        gc.callbacks.append(lambda phase, info: runs.append(phase))
        assert gc.get_freeze_count() == 0
        with heavy_imports():
            assert not gc.isenabled()
            junk = [[i] for i in range(100_000)]  # would trigger collections
            import dfpipe.pipeline.stages  # noqa: F401
        assert gc.isenabled() and not runs
        frozen = gc.get_freeze_count()
        assert frozen > 100_000, frozen
        with heavy_imports():  # a second block (a worker's next trial): nothing frozen
            more = [[i] for i in range(10_000)]
        assert gc.isenabled() and gc.get_freeze_count() == frozen
        assert arenas == [1]  # malloc kept to one arena, once, before the imports
        print("ok")
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
