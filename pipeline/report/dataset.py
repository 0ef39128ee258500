"""The QA page of a dataset: ``DATASET/report.html`` (spec "Many trials: one dataset").

One row per trial of ``trials.parquet`` (status, frames, residuals, wingbeat, warnings, a link
to the trial's own page when its folder is reachable), the distributions of per-trial numbers
across trials, and the left–right pitch asymmetry against the roll rate with its regression
(thesis Fig. 5.6), when the dataset has wingbeats and ``dfpipe.pipeline.analysis`` exists.
"""

from __future__ import annotations

import json
import math
import os
import urllib.parse
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import TrialError
from ..io import atomic_write, read_table
from . import TRIALS, is_dataset
from . import figures as F
from .trial import _esc, _fmt, _img, _note, _Page, _series, render_page

__all__ = ["is_dataset", "read_partitions", "write_dataset_report"]

PART = "part-0.parquet"


def read_partitions(dataset: Path, table: str, columns: list[str] | None = None) -> pd.DataFrame:
    """Every ``DATASET/<table>/trial=<name>/part-0.parquet`` with a ``trial`` column (from the
    folder name, URI-decoded as pyarrow's hive partitioning does). Empty when absent."""
    root = Path(dataset) / table
    parts = []
    if root.is_dir():
        for d in sorted(root.glob("trial=*")):
            f = d / PART
            if not f.is_file():
                continue
            df = pd.read_parquet(f, columns=columns)
            name = urllib.parse.unquote(d.name[len("trial=") :])
            parts.append(df.drop(columns=["trial"], errors="ignore").assign(trial=name))
    return pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()


def _trial_folder(row: pd.Series, dataset: Path) -> Path | None:
    p = row.get("path")
    if not isinstance(p, str) or not p:
        return None
    path = Path(p) if Path(p).is_absolute() else dataset / p
    return path if path.is_dir() else None


def _per_trial(dataset: Path, trials: pd.DataFrame) -> pd.DataFrame:
    """trials.parquet plus per-trial residuals, calibration RMS, warnings and page link."""
    out = trials.copy()
    p3 = read_partitions(dataset, "points3d", ["residual_px", "n_cams"])
    if not p3.empty:
        g = p3.groupby("trial")["residual_px"]
        out["residual_px_median"] = out["trial"].map(g.median())
        out["residual_px_p95"] = out["trial"].map(g.quantile(0.95))
        seen = p3.assign(ok=p3["n_cams"] >= 2).groupby("trial")["ok"].mean()
        out["triangulated_pct"] = out["trial"].map(100 * seen)
    cal = read_partitions(dataset, "calibration", ["reproj_rms_px"])
    if not cal.empty:
        out["reproj_rms_px_max"] = out["trial"].map(cal.groupby("trial")["reproj_rms_px"].max())
    warns, links = [], []
    for _, row in out.iterrows():
        folder = _trial_folder(row, dataset)
        n, link = None, None
        if folder is not None:
            m = folder / "dfpipe" / "manifest.json"
            try:
                n = len(json.loads(m.read_text(encoding="utf-8")).get("warnings", []))
            except (OSError, ValueError):
                n = None
            page = folder / "dfpipe" / "report.html"
            if page.is_file():
                link = os.path.relpath(page, dataset)
        warns.append(n)
        links.append(link)
    out["warnings"] = warns
    out["report"] = links
    return out


def _trial_table(t: pd.DataFrame) -> str:
    cols = [
        ("trial", "trial"),
        ("status", "status"),
        ("n_frames", "frames"),
        ("fps", "fps"),
        ("wingbeat_hz", "wingbeat Hz"),
        ("residual_px_median", "median residual px"),
        ("residual_px_p95", "95 % residual px"),
        ("triangulated_pct", "triangulated %"),
        ("reproj_rms_px_max", "worst camera RMS px"),
        ("warnings", "warnings"),
        ("seconds", "run s"),
    ]
    cols = [(c, h) for c, h in cols if c in t.columns]
    head = "".join(f"<th>{_esc(h)}</th>" for _, h in cols) + "<th>page</th>"
    rows = []
    for _, r in t.iterrows():
        status = str(r.get("status", ""))
        cls = ' class="failed"' if status == "failed" else ""
        cells = []
        for c, _ in cols:
            v = r[c]
            if isinstance(v, float) and not math.isfinite(v):
                v = None
            if c in ("n_frames", "warnings") and v is not None:
                v = int(v)  # counts (a float column when a failed trial has none)
            cells.append(f"<td>{_fmt(v, 3 if c not in ('fps', 'seconds') else 1)}</td>")
        link = r.get("report")
        page = (
            f'<a href="{_esc(urllib.parse.quote(str(link)))}">report</a>'
            if isinstance(link, str)
            else "—"
        )
        cells.append(f"<td>{page}</td>")
        rows.append(f"<tr{cls}>{''.join(cells)}</tr>")
        err = r.get("error")
        if status == "failed" and isinstance(err, str) and err:
            rows.append(
                f'<tr class="failed"><td></td><td colspan="{len(cols)}" class="error">'
                f"{_esc(err)}</td></tr>"
            )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(rows)}</tbody></table>"


def _distributions(t: pd.DataFrame, P: _Page) -> None:
    ok = t[t["status"] != "failed"] if "status" in t else t
    cols = [
        c
        for c in ("n_frames", "wingbeat_hz", "residual_px_median", "reproj_rms_px_max", "seconds")
        if c in ok.columns and pd.to_numeric(ok[c], errors="coerce").notna().any()
    ]
    if not cols or ok.empty:
        P.section("distributions", "Across trials", _note("no finished trial"))
        return
    fig, ax = F.figure(1, len(cols), 2.3 * len(cols) + 0.6, 2.6, left=0.5, wspace=0.45)
    rng = np.random.default_rng(0)  # jitter only: where the dots sit across the strip
    data = {}
    for a, c in zip(ax[0], cols, strict=True):
        v = pd.to_numeric(ok[c], errors="coerce").to_numpy(dtype=float)
        a.scatter(rng.uniform(-0.2, 0.2, len(v)), v, s=18, color=F.COLORS[0])
        a.boxplot(v[np.isfinite(v)], positions=[0], widths=0.6, showfliers=False)
        a.set_xticks([])
        a.set_title(c, fontsize=9)
        data[c] = _series(v)
    P.data["distributions"] = {"trial": [str(x) for x in ok["trial"]], **data}
    P.section(
        "distributions",
        "Across trials",
        _img(fig, "per-trial numbers across trials")
        + _note(f"Each dot is one of the {len(ok)} trials that ran; failed trials are left out."),
    )


def _asymmetry(dataset: Path, P: _Page) -> None:
    title = "Left–right pitch asymmetry against roll rate (Fig. 5.6)"
    wb = read_partitions(dataset, "wingbeats")
    if wb.empty:
        P.section("asymmetry", title, _note("no wingbeats tables in the dataset: skipped"))
        return
    try:
        from ..analysis import asymmetry, regress
        from ..analysis.summary import regression_rows
    except ImportError:
        P.section(
            "asymmetry",
            title,
            _note("this dfpipe has no dfpipe.pipeline.analysis (asymmetry, regress): skipped"),
        )
        return
    asym = asymmetry(wb)
    pairs = [p for p in ("fore", "hind") if (asym["pair"] == p).any()]
    if not pairs:
        P.section("asymmetry", title, _note("no left–right wingbeat pairs: skipped"))
        return
    x, y = "pitch_mean_diff_deg", "roll_rate_mean"
    fig, ax = F.figure(1, len(pairs), 5.2 * len(pairs), 3.8, left=0.8, wspace=0.3)
    rows, data = [], {}
    for a, pair in zip(ax[0], pairs, strict=True):
        d = regression_rows(asym, pair)  # one station per trial, as `dfpipe summarize`
        for k, (name, g) in enumerate(d.groupby("trial", sort=True)):
            a.scatter(g[x], g[y], s=10, color=F.COLORS[k % 7], label=str(name), alpha=0.8)
        fit = regress(d, x, y, groups="trial")
        line = None
        if math.isfinite(fit.slope):
            xs = np.array([np.nanmin(d[x]), np.nanmax(d[x])])
            line = {"x": xs.tolist(), "y": (fit.intercept + fit.slope * xs).tolist()}
            a.plot(line["x"], line["y"], color="k", lw=1.2,
                   label=f"OLS slope {fit.slope:.3g}")  # fmt: skip
        a.set(xlabel="pitch left − right (deg, mean of half-strokes)", ylabel="roll rate (rad/s)")
        a.set_title(pair, fontsize=9)
        a.legend(fontsize=7)
        rows.append(
            [pair, fit.n, fit.slope, fit.slope_ci[0], fit.slope_ci[1], fit.r, _p_value(fit.p)]
        )
        data[pair] = {
            "trial": [str(v) for v in d["trial"]],
            "station": [str(v) for v in d["station"]],
            "x": _series(d[x]),
            "y": _series(d[y]),
            "line": line,
            **{k: _finite(getattr(fit, k)) for k in ("slope", "intercept", "r", "p")},
            "n": fit.n,
            "slope_ci": [_finite(v) for v in fit.slope_ci],
        }
    P.data["asymmetry"] = data
    head = ["pair", "wingbeats", "slope (rad/s per deg)", "95 % CI low", "high", "r", "p"]
    body = "".join("<tr>" + "".join(f"<td>{_fmt(c, 4)}</td>" for c in r) + "</tr>" for r in rows)
    P.section(
        "asymmetry",
        title,
        _img(fig, "pitch asymmetry against roll rate")
        + _note(
            "Per wingbeat of the left wing: its mean pitch minus the right wing's "
            "(dfpipe.pipeline.analysis.asymmetry) against the body's mean roll rate over the "
            "wingbeat, at one station per trial (mid when there); OLS with a cluster-robust "
            "slope error by trial (regress), the regressions of `dfpipe summarize`."
        )
        + f"<table><thead><tr>{''.join(f'<th>{h}</th>' for h in head)}</tr></thead>"
        f"<tbody>{body}</tbody></table>",
    )


def _p_value(p: float) -> str:
    """A p-value as text: 4 decimals, or 2 significant digits below 0.001 (not 0.0000)."""
    if not math.isfinite(p):
        return "—"
    return f"{p:.4f}" if p >= 1e-3 else f"{p:.1e}"


def _finite(v: float) -> float | None:
    """A number for the embedded JSON (NaN → null)."""
    return float(v) if math.isfinite(v) else None


def write_dataset_report(dataset: str | Path) -> Path:
    """Write ``DATASET/report.html`` and return its path."""
    dataset = Path(dataset)
    if not is_dataset(dataset):
        raise TrialError(dataset, None, f"no {TRIALS}: not a dfpipe dataset")
    F.require_matplotlib()
    trials = read_table(dataset / TRIALS)
    if "trial" not in trials.columns:
        raise TrialError(dataset / TRIALS, "trial", "column missing")
    t = _per_trial(dataset, trials)
    P = _Page()
    n_failed = int((t.get("status") == "failed").sum()) if "status" in t else 0
    counts = t["status"].value_counts().to_dict() if "status" in t else {}
    P.section("trials", "Trials", _trial_table(t))
    _distributions(t, P)
    _asymmetry(dataset, P)
    P.data["trials"] = {
        "trial": [str(x) for x in t["trial"]],
        "status": [str(x) for x in t.get("status", pd.Series([""] * len(t)))],
    }
    header = (
        f'<dl class="header"><dt>dataset</dt><dd>{_esc(dataset)}</dd><dt>trials</dt>'
        f"<dd>{len(t)} ("
        + ", ".join(f"{_esc(k)} {v}" for k, v in counts.items())
        + ")</dd></dl>"
        + (f'<p class="error">{n_failed} trial(s) failed: see the table</p>' if n_failed else "")
    )
    page = render_page(f"dfpipe dataset report: {dataset.name}", header, P)
    path = dataset / "report.html"
    with atomic_write(path) as tmp:
        tmp.write_text(page, encoding="utf-8")
    return path
