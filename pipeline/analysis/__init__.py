"""Analyses across wingbeats and trials (thesis §4.3 Fig. 4.20, ch. 5 Fig. 5.6).

    from dfpipe.analysis import phase_average, asymmetry, regress
    wings, beats = dfpipe.load(DS, "wings"), dfpipe.load(DS, "wingbeats")
    twist = phase_average(wings, beats)            # mean ± SD over a 50-point half-stroke
    asym = asymmetry(beats)                        # left − right per wingbeat
    fit = regress(asym[asym.pair == "fore"], "pitch_mean_diff_deg", "roll_rate_mean")

Each works on one trial's tables or a dataset's (a ``trial`` column tells trials apart).
"""

from __future__ import annotations

from .stats import Regression, asymmetry, phase_average, regress

__all__ = ["Regression", "asymmetry", "phase_average", "regress"]
