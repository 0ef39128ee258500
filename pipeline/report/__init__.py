"""QA report pages (``dfpipe report``) and reprojection overlays (``dfpipe overlay``).

Needs the optional extra ``dfpipe[report]`` (matplotlib), imported only when a page is built.
"""

from __future__ import annotations

from .figures import INSTALL_HINT, MissingMatplotlib
from .trial import write_trial_report

__all__ = ["INSTALL_HINT", "MissingMatplotlib", "write_trial_report"]
