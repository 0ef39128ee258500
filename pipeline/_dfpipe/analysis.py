"""``dfpipe.analysis``: the per-wingbeat analyses of ``dfpipe.pipeline.analysis``."""

from dfpipe.pipeline.analysis import Regression, asymmetry, phase_average, regress

__all__ = ["Regression", "asymmetry", "phase_average", "regress"]
