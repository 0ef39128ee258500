"""The wand calibration's robust statistics without statsmodels/scipy.stats at import time.

``calibration.wand`` computes its MAD and its normal/χ² tail levels with numpy and
scipy.special (statsmodels and scipy.stats cost about a second of start-up); they must
equal the library functions they stand in for.
"""

import subprocess
import sys

import numpy as np
import pytest
import scipy.stats
from statsmodels.robust.scale import mad

from dfpipe.calibration import wand


@pytest.mark.parametrize("center", [0.0, 1.5])
def test_mad_equals_statsmodels(center):
    rng = np.random.default_rng(3)
    x = rng.standard_t(3, size=1001) + 1.0
    assert wand._mad(x, center) == pytest.approx(float(mad(x, center=center)), rel=1e-15)
    # σ of a large normal sample
    assert wand._mad(rng.normal(0.0, 2.0, 200_000), 0.0) == pytest.approx(2.0, rel=0.01)


def test_tail_levels_equal_scipy_stats():
    dof = np.arange(1, 40)
    p = 2 * scipy.special.ndtr(-5.0)
    assert p == pytest.approx(2 * scipy.stats.norm.sf(5.0), rel=1e-14)
    np.testing.assert_allclose(
        scipy.special.chdtri(dof, p), scipy.stats.chi2.isf(p, dof), rtol=1e-13
    )


def test_run_imports_neither_statsmodels_nor_scipy_stats():
    code = (
        "import sys\n"
        "import dfpipe.pipeline.cli, dfpipe.pipeline.runner, dfpipe.pipeline.stages\n"
        "import dfpipe.calibration.wand\n"
        "print(sorted(m for m in ('statsmodels', 'scipy.stats') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
