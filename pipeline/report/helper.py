"""The helper process of ``write_trial_report`` (``trial._Helper``): draws some sections.

    python -m dfpipe.pipeline.report.helper TRIAL OUT SECTION,SECTION,...

TRIAL and OUT as ``write_trial_report`` takes them (OUT empty: the default). Writes the
sections as JSON on stdout, [{"name", "toc", "sections", "data"}, ...] in the order asked;
exits 1 on any failure (the page's own process then draws them itself).
"""

from __future__ import annotations

import json
import sys


def main(argv: list[str]) -> int:
    trial, out, names = argv
    from .trial import _draw, _resolve, load_tables

    cfg, out_dir = _resolve(trial, out or None)
    parts = _draw(load_tables(out_dir, cfg), names.split(","))
    sys.stdout.write(json.dumps(parts, allow_nan=False, separators=(",", ":")))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main(sys.argv[1:]))
    except Exception:  # reported by the page's process, which draws these sections again
        sys.exit(1)
