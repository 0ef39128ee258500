"""The QA page of one trial: ``TRIAL/dfpipe/report.html``.

Reads the output tables and ``manifest.json`` of a run (and, for the reprojection and wand
figures, the trial's 2D files through ``calibration.parquet``), and writes one
self-contained HTML page: figures are base64 PNGs, the plotted series (decimated as drawn)
are embedded as JSON in ``<script id="dfpipe-data">``, nothing is fetched from a network.
"""

from __future__ import annotations

import html
import json
import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .. import __version__
from ..errors import TrialError
from ..io import atomic_write, read_metadata, read_table
from . import data as D
from . import figures as F
from . import helper as H

__all__ = ["TrialTables", "build_trial_report", "load_tables", "write_trial_report"]

TABLES = (
    "calibration",
    "points3d",
    "body",
    "hinges",
    "stroke_planes",
    "wings",
    "wingbeats",
)
STATIONS = ("inner", "mid", "outer", "span")


@dataclass
class TrialTables:
    """A run's outputs as read from its output folder (None: the table is absent)."""

    out_dir: Path
    manifest: dict[str, Any]
    tables: dict[str, pd.DataFrame | None]
    units: dict[str, dict[str, str]]
    config: Any = None  # TrialConfig when trial.toml was read (2D files reachable)

    def get(self, name: str) -> pd.DataFrame | None:
        return self.tables.get(name)

    @property
    def unit(self) -> str:
        u = self.units.get("points3d", {}).get("x")
        return u or (self.config.units if self.config is not None else "mm")

    def summary(self, stage: str) -> dict[str, Any]:
        for e in self.manifest.get("stages", []):
            if e.get("name") == stage:
                return e.get("summary") or {}
        return {}


def load_tables(out_dir: Path, config: Any = None) -> TrialTables:
    """Read every output table present in ``out_dir`` and its manifest.json."""
    out_dir = Path(out_dir)
    mpath = out_dir / "manifest.json"
    if not mpath.is_file():
        raise TrialError(out_dir, None, "no manifest.json: run `dfpipe run` on the trial first")
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise TrialError(mpath, None, f"not a readable manifest: {exc}") from exc
    tables: dict[str, pd.DataFrame | None] = {}
    units: dict[str, dict[str, str]] = {}
    for name in TABLES:
        path = out_dir / f"{name}.parquet"
        if path.is_file():
            tables[name] = read_table(path)
            units[name] = read_metadata(path).get("units", {})
        else:
            tables[name] = None
    return TrialTables(out_dir, manifest, tables, units, config)


# -- page building ---------------------------------------------------------------------------


@dataclass
class _Page:
    """Sections and embedded data of a page under construction."""

    sections: list[str] = field(default_factory=list)
    data: dict[str, Any] = field(default_factory=dict)
    toc: list[tuple[str, str]] = field(default_factory=list)

    def section(self, sid: str, title: str, body: str) -> None:
        self.toc.append((sid, title))
        self.sections.append(
            f'<section id="{sid}"><h2>{html.escape(title)}</h2>\n{body}\n</section>'
        )


def _esc(x: Any) -> str:
    return html.escape(str(x))


def _img(fig, alt: str) -> str:
    return f'<img alt="{_esc(alt)}" src="data:image/png;base64,{F.png_base64(fig)}">'


def _note(text: str) -> str:
    return f'<p class="note">{text}</p>'


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    if isinstance(x, (float, np.floating)):
        return f"{x:.{digits}f}"
    return _esc(x)


def _table(header: list[str], rows: list[list[Any]], cls: str = "") -> str:
    head = "".join(f"<th>{_esc(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _series(values: np.ndarray) -> list[float | None]:
    """A float series as JSON numbers, rounded to 7 significant digits (NaN → null).

    Vectorised: formatting each number as text took a second on a 2,000-frame trial.
    """
    v = np.asarray(values, dtype=float)
    ok = np.isfinite(v) & (v != 0)
    scale = np.ones_like(v)
    scale[ok] = 10.0 ** (6 - np.floor(np.log10(np.abs(v[ok]))))
    r = np.where(np.isfinite(v), np.round(v * scale) / scale, np.nan)
    return np.where(np.isfinite(r), r, None).tolist()


def _time(t: pd.DataFrame) -> np.ndarray:
    return t["time_s"].to_numpy(dtype=float)


# -- header ------------------------------------------------------------------------------------


def _header(T: TrialTables) -> str:
    m = T.manifest
    cal, tri, body = T.summary("calibration"), T.summary("triangulation"), T.summary("body")
    p3 = T.get("points3d")
    n_frames = tri.get("frames") or (p3["frame"].nunique() if p3 is not None else None)
    fps = T.config.fps if T.config is not None else None
    if fps is None and p3 is not None and p3["frame"].nunique() > 1:
        f = p3.drop_duplicates("frame").sort_values("frame")
        fps = float(np.round(1.0 / np.median(np.diff(f["time_s"]) / np.diff(f["frame"])), 6))
    wb = body.get("wingbeat_hz")
    wb_txt = f"{wb:.3f} Hz ({_esc(body.get('wingbeat_source', '?'))})" if wb else "—"
    if cal:
        src = _esc(cal.get("source", "?"))
        if cal.get("lab_frame"):
            src += f", lab frame: {_esc(cal['lab_frame'])}"
        rms = cal.get("reproj_rms_px") or {}
        if rms:
            src += "; reprojection RMS " + ", ".join(
                f"{_esc(k)} {v:.3f} px" for k, v in rms.items()
            )
        if cal.get("wand_score_pct") is not None:
            src += f"; wand score {cal['wand_score_pct']:.3f} %"
    else:
        src = "none (3D tracks)" if p3 is not None else "—"
    stages = ", ".join(f"{_esc(e['name'])} ({_esc(e['status'])})" for e in m.get("stages", []))
    items = [
        ("trial", _esc(m.get("trial", T.out_dir.parent.name))),
        ("frames", _fmt(n_frames)),
        ("fps", _fmt(fps, 1) if isinstance(fps, float) else _fmt(fps)),
        ("wingbeat", wb_txt),
        ("calibration", src),
        ("stages", stages),
        (
            "dfpipe",
            f"{_esc(m.get('versions', {}).get('dfpipe', '?'))} (run), {__version__} (report)",
        ),
        ("run finished", _esc(m.get("finished", "—"))),
        ("folder", _esc(T.out_dir)),
    ]
    dl = "".join(f"<dt>{k}</dt><dd>{v}</dd>" for k, v in items)
    names = list(p3.drop_duplicates("point")["name"]) if p3 is not None else []
    warns = m.get("warnings", [])
    groups = D.group_warnings(warns, names)
    parts = []
    for pattern, msgs in groups:
        if len(msgs) == 1:
            parts.append(f"<li>{_esc(msgs[0])}</li>")
        else:
            lst = "".join(f"<li>{_esc(x)}</li>" for x in msgs)
            parts.append(
                f'<li><details><summary><span class="count">{len(msgs)} ×</span> '
                f"{_esc(pattern)}</summary><ul>{lst}</ul></details></li>"
            )
    wtxt = (
        f'<h3>{len(warns)} warnings in {len(groups)} kinds</h3><ul class="warnings">'
        + "".join(parts)
        + "</ul>"
        if warns
        else "<h3>no warnings</h3>"
    )
    failed = [e for e in m.get("stages", []) if e.get("status") == "failed"]
    err = "".join(
        f'<p class="error">stage {_esc(e["name"])} failed: {_esc(e.get("error", ""))}</p>'
        for e in failed
    )
    return f'<dl class="header">{dl}</dl>{err}{wtxt}'


# -- sections ------------------------------------------------------------------------------------


def _tracks_2d(cfg) -> np.ndarray | None:
    """The trial's 2D tracks (F, M, C, 2) in its pixel origin, or None (3D tracks)."""
    if cfg is None or cfg.tracks is None or cfg.tracks_3d:
        return None
    from ..formats import read_tracks  # in the trial's [tracks] format (DeepLabCut, Argus…)

    return read_tracks(cfg).data


def _rig(T: TrialTables):
    from dfpipe.calibration.camera import Rig

    return Rig.from_frame(T.get("calibration"))


def _sec_reprojection(T: TrialTables, P: _Page) -> None:
    cal, p3 = T.get("calibration"), T.get("points3d")
    title = "Reprojection error per camera"
    if cal is None or p3 is None:
        P.section(
            "reprojection", title, _note("no calibration.parquet (3D tracks): nothing to reproject")
        )
        return
    try:
        uv = _tracks_2d(T.config)
    except (TrialError, OSError) as exc:
        P.section("reprojection", title, _note(f"the 2D tracks could not be read: {_esc(exc)}"))
        return
    if uv is None:
        P.section("reprojection", title, _note("no 2D tracks (trial.toml not read, or 3D tracks)"))
        return
    xyz = np.stack([D.marker_matrix(p3, c)[0] for c in "xyz"], axis=-1)  # (F, M, 3)
    if uv.shape[:2] != xyz.shape[:2]:
        P.section(
            "reprojection",
            title,
            _note("the tracks file no longer matches points3d.parquet: run `dfpipe run` again"),
        )
        return
    rig = _rig(T)
    dist = D.reprojection_distances(uv, rig.project(xyz))  # (F, M, C)
    # Index of the dropped camera per frame × marker (−1: none), by vectorised compares of
    # the string column (iterating it row by row took most of a second).
    code = np.full(len(p3), -1.0)
    for i, name in enumerate(rig.names):
        code[(p3["dropped_cam"] == name).to_numpy(dtype=bool, na_value=False)] = i
    dropped = D.marker_matrix(p3.assign(_d=code), "_d")[0]
    for c in range(len(rig.names)):
        dist[..., c][dropped == c] = np.nan  # views the 3D point does not use
    t = np.sort(p3["time_s"].unique())
    fig, ax = F.figure(1, 2, 11, 3.4, wspace=0.22)
    finite = dist[np.isfinite(dist)]
    top = float(np.quantile(finite, 0.995)) if finite.size else 1.0
    bins = np.linspace(0, max(top, 1e-6), 60)
    rows, series = [], {}
    med = np.nanmedian(np.where(np.isfinite(dist), dist, np.nan), axis=1) if finite.size else None
    for c, name in enumerate(rig.names):
        d = dist[..., c][np.isfinite(dist[..., c])]
        ax[0, 0].hist(
            np.clip(d, 0, top),
            bins=bins,
            histtype="step",
            lw=1.2,
            color=F.COLORS[c % 7],
            label=name,
        )
        rows.append(
            [
                name,
                d.size,
                float(np.sqrt(np.mean(d**2))) if d.size else np.nan,
                float(np.median(d)) if d.size else np.nan,
                float(np.max(d)) if d.size else np.nan,
                int(np.sum(dropped == c)),
                float(cal["reproj_rms_px"].iloc[c]),
            ]
        )
    if med is not None:
        keep = D.decimate_index(med, F.max_points(ax[0, 1]))
        for c, name in enumerate(rig.names):
            ax[0, 1].plot(t[keep], med[keep, c], lw=0.8, color=F.COLORS[c % 7], label=name)
            series[name] = _series(med[keep, c])
        P.data["reprojection"] = {"time_s": _series(t[keep]), "median_px": series}
    ax[0, 0].set(xlabel="distance digitised ↔ reprojected (px)", ylabel="marker views")
    ax[0, 1].set(xlabel="time (s)", ylabel="median over markers (px)")
    ax[0, 0].legend(fontsize=8)
    F.legend_above(ax[0, 1], ncol=len(rig.names))
    body = (
        _img(fig, "reprojection error histogram and over time")
        + _note(
            "Distance between each digitised 2D point (the tracks file) and its 3D point of "
            "points3d.parquet projected through calibration.parquet (distortion included), per "
            "camera; views dropped as outliers are excluded (counted). "
            "Histogram clipped at the 99.5th percentile. The calibration's own RMS is measured on "
            "its calibration data (wand ends, control points or the tracks)."
        )
        + _table(
            [
                "camera",
                "views",
                "RMS px",
                "median px",
                "max px",
                "dropped views",
                "calibration RMS px",
            ],
            rows,
        )
    )
    P.section("reprojection", title, body)


def _sec_wand(T: TrialTables, P: _Page) -> None:
    cfg, cal = T.config, T.get("calibration")
    if cfg is None or cal is None or cfg.calibration is None or cfg.calibration.source != "wand":
        return
    from ..pointfiles import read_xypts

    title = "Wand length"
    try:
        ends = read_xypts(cfg.calibration.wand, cfg.cameras.n).data
    except (TrialError, OSError) as exc:
        P.section("wand", title, _note(f"the wand file could not be read: {_esc(exc)}"))
        return
    L = D.wand_lengths(_rig(T).triangulate(ends).xyz)
    L = L[np.isfinite(L)]
    true_len = float(cfg.calibration.wand_length)
    score = 100 * float(np.std(L)) / float(np.mean(L)) if L.size else np.nan
    fig, ax = F.figure(1, 1, 6, 3.0)
    ax[0, 0].hist(L, bins=40, color=F.COLORS[0])
    ax[0, 0].axvline(true_len, color="k", lw=1, ls="--", label=f"wand_length {true_len:g}")
    ax[0, 0].set(xlabel=f"triangulated wand length ({T.unit})", ylabel="frames")
    ax[0, 0].legend(fontsize=8)
    summ = T.summary("calibration")
    P.data["wand"] = {"lengths": _series(L), "score_pct": score}
    body = _img(fig, "wand length distribution") + _note(
        f"All {L.size} wand frames with both ends in ≥ 2 cameras, triangulated with the final "
        f"calibration: mean {np.mean(L):.4f} {T.unit}, std {np.std(L):.4f} {T.unit}, "
        f"score 100·std/mean = {score:.3f} %. The calibration's own score "
        f"({_fmt(summ.get('wand_score_pct'))} %) is over the frames it kept "
        f"({summ.get('wand_frames_rejected', 0)} rejected as outliers)."
    )
    P.section("wand", title, body)


def _sec_markers(T: TrialTables, P: _Page) -> None:
    p3 = T.get("points3d")
    if p3 is None:
        return
    res, names, frames = D.marker_matrix(p3, "residual_px")
    ncam = D.marker_matrix(p3, "n_cams")[0]
    t = np.sort(p3["time_s"].unique())
    # Heat maps: one row per marker, NaN (no 3D point) drawn grey. Long trials are binned to
    # ≤ 2000 columns by the bucket maximum (a spike stays visible).
    step = max(1, math.ceil(len(t) / D.MAX_POINTS))

    def binned(a: np.ndarray, how: Callable) -> np.ndarray:
        if step == 1:
            return a
        n = math.ceil(len(a) / step) * step
        pad = np.concatenate([a, np.full((n - len(a), a.shape[1]), np.nan)])
        with np.errstate(all="ignore"):
            import warnings

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                return how(pad.reshape(-1, step, a.shape[1]), axis=1)

    h = 0.9 + 0.13 * len(names)
    fig, ax = F.figure(2, 1, 11, 2 * h + 0.6, left=1.05, right=1.25, hspace=0.14)
    extent = (t[0], t[-1] if len(t) > 1 else t[0] + 1, len(names) - 0.5, -0.5)
    cmap = _cmap("viridis")
    finite = res[np.isfinite(res)]
    vmax = float(np.quantile(finite, 0.99)) if finite.size else 1.0
    im = ax[0, 0].imshow(
        binned(res, np.nanmax).T,
        aspect="auto",
        interpolation="nearest",
        extent=extent,
        cmap=cmap,
        vmin=0,
        vmax=max(vmax, 1e-6),
    )
    F_cb = ax[0, 0].figure.colorbar(im, ax=ax[0, 0], pad=0.01)
    F_cb.set_label("residual_px", fontsize=8)
    ncmap = _cmap("cividis", n=int(np.nanmax(ncam)) + 1 if np.isfinite(ncam).any() else 4)
    im2 = ax[1, 0].imshow(
        binned(ncam.astype(float), np.nanmin).T,
        aspect="auto",
        interpolation="nearest",
        extent=extent,
        cmap=ncmap,
        vmin=-0.5,
        vmax=ncmap.N - 0.5,
    )
    cb2 = ax[1, 0].figure.colorbar(im2, ax=ax[1, 0], pad=0.01, ticks=range(ncmap.N))
    cb2.set_label("n_cams", fontsize=8)
    for a, what in (
        (ax[0, 0], "DLTdv residual (px); grey: no 3D point"),
        (ax[1, 0], "cameras used (fewest per bin)"),
    ):
        F.row_labels(a, names, fontsize=6 if len(names) > 20 else 8)
        a.set_title(what, fontsize=9)
        a.grid(False)
    ax[1, 0].set_xlabel("time (s)")
    seen = np.isfinite(res) | (ncam >= 2)
    rows = [
        [
            n,
            int(np.sum(~seen[:, i])),
            _fmt(float(np.nanmedian(res[:, i])) if seen[:, i].any() else np.nan),
            _fmt(float(np.nanmax(res[:, i])) if seen[:, i].any() else np.nan),
        ]
        for i, n in enumerate(names)
    ]
    P.data["markers"] = {"names": names, "frame": frames.tolist(), "step": step}
    body = (
        _img(fig, "per-marker residual and camera count")
        + _note(
            "Each row is a marker of points3d.parquet; grey cells have no 3D point (seen by fewer "
            "than two cameras). "
            + (
                f"Binned by {step} frames (largest residual, fewest cameras per bin)."
                if step > 1
                else ""
            )
        )
        + "<details><summary>per-marker numbers</summary>"
        + _table(
            ["marker", "frames without 3D point", "median residual px", "max residual px"], rows
        )
        + "</details>"
    )
    P.section("markers", "Residual and camera count per marker", body)


def _cmap(name: str, n: int | None = None):
    import matplotlib

    cmap = matplotlib.colormaps[name]
    if n is not None:
        cmap = cmap.resampled(n)
    cmap = cmap.with_extremes(bad="#d0d0d0")
    return cmap


def _sec_rigid(T: TrialTables, P: _Page) -> None:
    p3 = T.get("points3d")
    if p3 is None:
        return
    names = list(p3.drop_duplicates("point")["name"])
    pairs = D.rigid_pairs(names)
    if not pairs:
        return
    _frames, dev, mean, pairs = D.rigid_distances(p3, pairs)
    t = np.sort(p3["time_s"].unique())
    with np.errstate(invalid="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            mad = np.nanmean(np.abs(dev), axis=0)
    groups = list(dict.fromkeys(p.group for p in pairs))
    fig, ax = F.figure(len(groups), 1, 11, 1.9 * len(groups) + 0.6, sharex=True, hspace=0.45)
    rows, data = [], {"time_s": None, "pairs": {}}
    keep = D.decimate_index(dev)
    data["time_s"] = _series(t[keep])
    for g, a in zip(groups, ax[:, 0], strict=True):
        idx = [k for k, p in enumerate(pairs) if p.group == g]
        # y-frame: its three pairs; a wing: the pair farthest apart (the span pair of
        # Fig. 4.6) and the closest one.
        order = np.argsort(np.nan_to_num(mean[idx], nan=-1.0))
        show = idx if g == "y-frame" or len(idx) < 2 else [idx[order[-1]], idx[order[0]]]
        for j, k in enumerate(show):
            p = pairs[k]
            a.plot(
                t[keep],
                dev[keep, k],
                lw=0.8,
                color=F.COLORS[j % 7],
                label=f"{p.a}–{p.b} (MAD {mad[k]:.3f})",
            )
            data["pairs"][f"{p.a}-{p.b}"] = _series(dev[keep, k])
        a.axhline(0, color="k", lw=0.5)
        a.set_ylabel(f"Δd ({T.unit})", fontsize=8)
        a.set_title(f"{g}: distance − its mean", fontsize=9, loc="left")
        F.legend_above(a, ncol=3)
        gm = mad[idx]
        rows.append(
            [g, len(idx), float(np.nanmean(gm)), float(np.nanmin(gm)), float(np.nanmax(gm))]
        )
    ax[-1, 0].set_xlabel("time (s)")
    P.data["rigid"] = data
    P.data["rigid_mad"] = {f"{p.a}-{p.b}": float(mad[k]) for k, p in enumerate(pairs)}
    allrows = [[p.group, f"{p.a}–{p.b}", float(mad[k])] for k, p in enumerate(pairs)]
    body = (
        _img(fig, "rigid-distance consistency")
        + _note(
            "Distance between markers that should stay rigid, minus its mean over the trial "
            f"(thesis Fig. 4.6). MAD: mean absolute deviation in {T.unit} (the thesis found "
            "0.226 mm for the body markers and 0.239 mm for a wing pair). Wings are treated as "
            "rigid plates; a bending wing adds to its pairs' spread. Each wing shows its longest "
            "and shortest pair."
        )
        + _table(["markers", "pairs", f"mean MAD ({T.unit})", "min", "max"], rows, "rigid")
        + (
            "<details><summary>every pair</summary>"
            + _table(["group", "pair", f"MAD ({T.unit})"], allrows, "rigid-all")
            + "</details>"
        )
    )
    P.section("rigid", "Rigid distances (digitising error)", body)


def _sec_flight(T: TrialTables, P: _Page) -> None:
    b = T.get("body")
    if b is None:
        return
    from scipy.spatial.transform import Rotation

    com = b[["com_x", "com_y", "com_z"]].to_numpy(dtype=float)
    q = b[["qw", "qx", "qy", "qz"]].to_numpy(dtype=float)
    ok = np.isfinite(com).all(axis=1) & np.isfinite(q).all(axis=1)
    title = "Flight path and body axes"
    if not ok.any():
        P.section("flight", title, _note("no frame has both a centre of mass and a pose"))
        return
    fig = F.Figure(7.5, 6.0)
    ax = fig.add_subplot(projection="3d")
    keep = D.decimate_index(com)
    ax.plot(*com[keep].T, color="k", lw=0.8)
    span = float(np.nanmax(np.ptp(com[ok], axis=0))) or 1.0
    n_glyph = 12
    at = np.flatnonzero(ok)[np.linspace(0, ok.sum() - 1, min(n_glyph, int(ok.sum()))).astype(int)]
    R = Rotation.from_quat(q[at], scalar_first=True).as_matrix()  # body → lab
    arm = 0.15 * span
    for axis, color, label in (
        (0, "#d62728", "x (forward)"),
        (1, "#2ca02c", "y (left)"),
        (2, "#1f77b4", "z (up)"),
    ):
        d = R[:, :, axis] * arm
        ax.quiver(*com[at].T, *d.T, color=color, lw=1.2, label=label)
    ax.scatter(*com[at[0]], color="k", s=12, label=f"start t = {b['time_s'].iloc[at[0]]:.3f} s")
    lo, hi = com[ok].min(axis=0), com[ok].max(axis=0)
    mid, half = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 1e-9) * 1.1
    ax.set(
        xlim=(mid[0] - half, mid[0] + half),
        ylim=(mid[1] - half, mid[1] + half),
        zlim=(mid[2] - half, mid[2] + half),
    )
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel(f"x ({T.unit})", fontsize=8)
    ax.set_ylabel(f"y ({T.unit})", fontsize=8)
    ax.set_zlabel(f"z ({T.unit})", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=7, loc="upper left")
    P.data["flight"] = {
        "frame": b["frame"].to_numpy()[keep].tolist(),
        **{c: _series(b[c].to_numpy()[keep]) for c in ("com_x", "com_y", "com_z")},
    }
    P.section(
        "flight",
        title,
        _img(fig, "3D flight path")
        + _note(
            f"Centre of mass in the lab frame; body axes (from qw…qz) at {len(at)} evenly spaced "
            "frames with a pose, arrows 15 % of the path's extent."
        ),
    )


def _sec_body(T: TrialTables, P: _Page) -> None:
    b = T.get("body")
    if b is None:
        return
    from ..angular import omega_euler, omega_quaternion

    t = _time(b)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    ang = b[["yaw_deg", "pitch_deg", "roll_deg"]].to_numpy(dtype=float)
    mirrored = (b["euler_branch"] == "mirrored").to_numpy()
    keep = D.decimate_index(ang)
    fig, ax = F.figure(3, 1, 11, 6.0, sharex=True)
    for i, c in enumerate(("yaw_deg", "pitch_deg", "roll_deg")):
        a = ax[i, 0]
        F.shade(a, t, mirrored, color="#ff7f0e", label="mirrored branch")
        a.plot(t[keep], ang[keep, i], color=F.COLORS[i], lw=0.9)
        a.set_ylabel(c, fontsize=8)
        if mirrored.any():
            a.legend(fontsize=7, loc="upper right")
    ax[-1, 0].set_xlabel("time (s)")
    nb = b["euler_branch"].value_counts().to_dict()
    P.data["body"] = {
        "time_s": _series(t[keep]),
        **{c: _series(ang[keep, i]) for i, c in enumerate(("yaw_deg", "pitch_deg", "roll_deg"))},
    }
    P.section(
        "euler",
        "Body Euler angles",
        _img(fig, "body Euler angles")
        + _note(
            "Z-Y-X yaw, pitch, roll of body.parquet (smoothed). Branch in use: "
            + ", ".join(f"{_esc(k)} in {v} frames" for k, v in nb.items())
            + (" (shaded where mirrored, cos pitch < 0)." if mirrored.any() else ".")
        ),
    )

    # ω both ways, recomputed from the table's smoothed angles and quaternion by central
    # differences (the stage uses its smoother's own derivatives, so they differ slightly).
    e = np.deg2rad(np.unwrap(ang, period=360.0, axis=0))
    e_dot = np.gradient(e, dt, axis=0) if len(t) > 2 else np.full_like(e, np.nan)
    q = b[["qw", "qx", "qy", "qz"]].to_numpy(dtype=float)
    q_dot = np.gradient(q, dt, axis=0) if len(t) > 2 else np.full_like(q, np.nan)
    w_e = omega_euler(e, e_dot)
    w_q = omega_quaternion(q, q_dot)
    w = b[["omega_x", "omega_y", "omega_z"]].to_numpy(dtype=float)
    use_q = (b["omega_source"] == "quaternion").to_numpy()
    keep = D.decimate_index(np.concatenate([w, w_e, w_q], axis=1))
    fig, ax = F.figure(3, 1, 11, 6.0, sharex=True)  # the Euler angles' one, reused
    for i, c in enumerate(("omega_x", "omega_y", "omega_z")):
        a = ax[i, 0]
        F.shade(a, t, use_q, color="#9467bd", label="table uses quaternion ω")
        a.plot(t[keep], w[keep, i], color="0.6", lw=3.0, alpha=0.7, label="body.parquet")
        a.plot(
            t[keep],
            w_e[keep, i],
            color=F.COLORS[0],
            lw=0.8,
            ls="--",
            label="Euler rates (eq. 4.13)",
        )
        a.plot(
            t[keep], w_q[keep, i], color=F.COLORS[1], lw=0.8, ls=":", label="quaternion (eq. 4.15)"
        )
        a.set_ylabel(f"{c} (rad/s)", fontsize=8)
    F.legend_above(ax[0, 0], ncol=4)
    ax[-1, 0].set_xlabel("time (s)")
    src = b["omega_source"].value_counts().to_dict()
    P.data["omega"] = {
        "time_s": _series(t[keep]),
        **{c: _series(w[keep, i]) for i, c in enumerate(("omega_x", "omega_y", "omega_z"))},
        "euler": [_series(w_e[keep, i]) for i in range(3)],
        "quaternion": [_series(w_q[keep, i]) for i in range(3)],
    }
    P.section(
        "omega",
        "Body angular velocity, two ways",
        _img(fig, "body angular velocity")
        + _note(
            "Grey: ω of body.parquet (body frame). Dashed and dotted: ω recomputed here from the "
            "table's smoothed Euler angles and quaternion by central differences (the stage uses "
            "its smoother's own derivatives). Source in use: "
            + ", ".join(f"{_esc(k)} in {v} frames" for k, v in src.items())
            + "."
        ),
    )


def _sec_wings(T: TrialTables, P: _Page) -> None:
    w = T.get("wings")
    if w is None or w.empty:
        return
    groups = {
        (str(k[0]), str(k[1])): g.sort_values("frame")
        for k, g in w.groupby(["wing", "station"], sort=False, observed=True)
    }
    wings = [x for x in D.WINGS if any(k[0] == x for k in groups)]
    stations = [s for s in STATIONS if any(k[1] == s for k in groups)]
    cols = ("stroke_deg", "deviation_deg", "pitch_deg")
    fig, ax = F.figure(len(wings), 3, 12, 2.0 * len(wings) + 0.9, top=0.6, sharex=True, wspace=0.22)
    data: dict[str, Any] = {}
    for i, wing in enumerate(wings):
        for j, c in enumerate(cols):
            a = ax[i, j]
            for k, st in enumerate(stations):
                s = groups.get((wing, st))
                if s is None:
                    continue
                y = s[c].to_numpy(dtype=float)
                keep = D.decimate_index(y, F.max_points(a))
                # Inner drawn widest and palest, outer thinnest: where the stations agree
                # (a stiff wing) every one still shows.
                wide = len(stations) > 1
                a.plot(
                    s["time_s"].to_numpy()[keep],
                    y[keep],
                    lw=max(2.8 - 1.0 * k, 0.7) if wide else 0.9,
                    alpha=min(0.35 + 0.3 * k, 1.0) if wide else 1.0,
                    color=F.COLORS[k],
                    label=st,
                )
                data.setdefault(f"{wing}/{st}", {"time_s": _series(s["time_s"].to_numpy()[keep])})[
                    c
                ] = _series(y[keep])
            if i == 0:
                a.set_title(c, fontsize=9)
            if j == 0:
                a.set_ylabel(wing, fontsize=9)
    F.figure_legend(fig, ax[0, 0], ncol=len(stations))
    for j in range(3):
        ax[-1, j].set_xlabel("time (s)", fontsize=8)
    P.data["wings"] = data
    P.section(
        "wings",
        "Wing angles",
        _img(fig, "wing angles")
        + _note(
            "Stroke φw, deviation θw and pitch ψw of wings.parquet per wing (rows) and station "
            "(colours), against the stroke plane of the pair."
        ),
    )


def _sec_planes(T: TrialTables, P: _Page) -> None:
    sp, h = T.get("stroke_planes"), T.get("hinges")
    if sp is None:
        return
    rows = [
        [r.pair, r.gamma_deg, r.beta_deg, r.eta_deg, r.rms_deviation_deg] for r in sp.itertuples()
    ]
    body = _table(["pair", "γ (deg)", "β (deg)", "η (deg)", "RMS deviation (deg)"], rows)
    if h is not None:
        hr = [
            [r["wing"], r["x"], r["y"], r["z"], r["rms"]]
            + ([bool(r["planar"])] if "planar" in h else [])
            for _, r in h.iterrows()
        ]
        body += _table(
            [
                "wing",
                f"hinge x ({T.unit})",
                "y",
                "z",
                "fit RMS",
                *(["planar"] if "planar" in h else []),
            ],
            hr,
        )
    # Side view of the body frame: each pair's stroke plane as a line through the mean hinge.
    if h is not None and len(sp):
        fig, ax = F.figure(1, 1, 7.0, 3.6, right=1.6)
        a = ax[0, 0]
        for k, r in enumerate(sp.itertuples()):
            ws = ("LF", "RF") if r.pair == "fore" else ("LH", "RH")
            hh = h[h["wing"].isin(ws)][["x", "z"]].to_numpy(dtype=float).mean(axis=0)
            beta = np.deg2rad(r.beta_deg)
            # With γ = 0 the plane holds y_S = (−cos β, 0, sin β) (conventions.md: back and
            # up for β > 0), its trace in the body x–z plane.
            d = np.array([-np.cos(beta), np.sin(beta)])
            ell = 4.0 * (np.ptp(h["x"]) or 1.0)
            seg = hh + np.outer([-ell, ell], d) * 0.5
            a.plot(
                seg[:, 0],
                seg[:, 1],
                color=F.COLORS[k],
                lw=1.5,
                label=f"{r.pair}: β {r.beta_deg:.1f}°",
            )
            a.plot(*hh, "o", color=F.COLORS[k])
        a.axhline(0, color="k", lw=0.5)
        a.axvline(0, color="k", lw=0.5)
        a.set_aspect("equal")
        a.set(xlabel=f"body x ({T.unit}, forward)", ylabel=f"body z ({T.unit}, up)")
        a.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0)
        body = _img(fig, "stroke planes, side view") + body
    P.section(
        "planes",
        "Stroke planes and hinges",
        body
        + _note(
            "stroke_planes.parquet and hinges.parquet (body frame). The side view draws each "
            "pair's plane as a line at β through its hinges' mean (x, z), ignoring γ and η."
        ),
    )


def _sec_wingbeats(T: TrialTables, P: _Page) -> None:
    wb = T.get("wingbeats")
    title = "Per-wingbeat ensembles"
    if wb is None:
        P.section(
            "wingbeats",
            title,
            _note("no wingbeats.parquet in this run (it needs the wingbeats stage): skipped"),
        )
        return
    try:
        from ..analysis import phase_average
    except ImportError:
        P.section(
            "wingbeats",
            title,
            _note("this dfpipe has no phase_average (dfpipe.pipeline.analysis): skipped"),
        )
        return
    w = T.get("wings")
    try:
        pa_ = phase_average(w, wb)
    except (ValueError, KeyError) as exc:  # tables the analysis cannot pair up
        P.section("wingbeats", title, _note(f"phase_average failed: {_esc(exc)}"))
        return
    if pa_.empty:
        P.section("wingbeats", title, _note("no complete wingbeat to average"))
        return
    cols = [c[: -len("_mean")] for c in pa_.columns if c.endswith("_mean")]
    wings = [x for x in D.WINGS if x in set(pa_["wing"])]
    stations = [s for s in STATIONS if s in set(pa_["station"])]
    curves = {(str(k[0]), str(k[1])): g for k, g in pa_.groupby(["wing", "station"], sort=False)}
    fig, ax = F.figure(
        len(wings), len(cols), 12, 2.0 * len(wings) + 0.9, top=0.6, sharex=True, wspace=0.22
    )
    data: dict[str, Any] = {}
    bands: dict[tuple[int, int], list] = {}
    for i, wing in enumerate(wings):
        for k, st in enumerate(stations):
            s = curves.get((wing, st))
            if s is None:
                continue
            # Downstroke on phase 0–1, upstroke on 1–2: one wingbeat left to right.
            x = np.where(s["half"] == "up", 1.0, 0.0) + s["phase"].to_numpy(dtype=float)
            o = np.argsort(x, kind="stable")
            d = data[f"{wing}/{st}"] = {"x": _series(x[o])}
            for j, c in enumerate(cols):
                m, sd = s[f"{c}_mean"].to_numpy()[o], s[f"{c}_sd"].to_numpy()[o]
                a = ax[i, j]
                a.plot(x[o], m, color=F.COLORS[k], lw=0.9, label=st)
                bands.setdefault((i, j), []).append((x[o], m - sd, m + sd, F.COLORS[k]))
                d[f"{c}_mean"], d[f"{c}_sd"] = _series(m), _series(sd)
            d["n_halfstrokes"] = s["n_halfstrokes"].to_numpy()[o].tolist()
        for j, c in enumerate(cols):
            a = ax[i, j]
            if i == 0:
                a.set_title(f"{c} (mean ± sd)", fontsize=9)
            if j == 0:
                a.set_ylabel(wing, fontsize=9)
            F.bands(a, bands.get((i, j), []))
            F.vline(a, 1.0)  # the reversal
    F.figure_legend(fig, ax[0, 0], ncol=len(stations))
    for j in range(len(cols)):
        ax[-1, j].set_xlabel("phase (0–1 down, 1–2 up)", fontsize=8)
    P.data["wingbeats"] = data
    head, rows = _wingbeat_table(wb)
    P.data["wingbeat_table"] = {"columns": head, "rows": rows}
    P.section(
        "wingbeats",
        title,
        _img(fig, "per-wingbeat ensembles")
        + _note(
            "Phase-averaged wing angles over complete wingbeats (wingbeats.parquet, "
            "dfpipe.pipeline.analysis.phase_average): mean (line) ± SD (band) of the "
            "half-strokes, each resampled on its own phase."
        )
        + "<h3>wingbeats.parquet per wing and station (mean over its wingbeats)</h3>"
        + _table(head, rows, "wingbeats"),
    )


WINGBEAT_COLUMNS = (
    ("frequency_hz", "Hz"),
    ("stroke_amplitude_deg", "stroke amplitude °"),
    ("downstroke_fraction", "downstroke fraction"),
    ("pitch_down_deg", "pitch down °"),
    ("pitch_up_deg", "pitch up °"),
    ("phase_deg", "phase °"),
)


def _wingbeat_table(wb: pd.DataFrame) -> tuple[list[str], list[list[Any]]]:
    """Header and rows (wing, station, wingbeats, the means of WINGBEAT_COLUMNS)."""
    cols = [(c, h) for c, h in WINGBEAT_COLUMNS if c in wb.columns]
    g = wb.groupby(["wing", "station"], sort=False, observed=True)
    mean, n = g[[c for c, _ in cols]].mean(), g.size()
    order = sorted(
        n.index,
        key=lambda k: (D.WINGS.index(k[0]) if k[0] in D.WINGS else 9, _station_rank(k[1])),
    )
    rows = [
        [str(w), str(s), int(n[(w, s)])]
        + [None if not math.isfinite(v) else float(v) for v in mean.loc[(w, s)]]
        for w, s in order
    ]
    return ["wing", "station", "wingbeats", *(h for _, h in cols)], rows


def _station_rank(station: Any) -> int:
    return STATIONS.index(station) if station in STATIONS else len(STATIONS)


SECTIONS = (
    _sec_reprojection,
    _sec_wand,
    _sec_markers,
    _sec_rigid,
    _sec_flight,
    _sec_body,
    _sec_wings,
    _sec_planes,
    _sec_wingbeats,
)

CSS = """
body{font:14px/1.45 system-ui,-apple-system,'Segoe UI',sans-serif;margin:0 auto;max-width:1150px;
padding:0 18px 40px;color:#222}
h1{font-size:22px;margin:18px 0 6px}h2{font-size:17px;border-bottom:1px solid #ccc;padding-top:10px}
h3{font-size:14px;margin:10px 0 4px}
dl.header{display:grid;grid-template-columns:max-content auto;gap:2px 14px;margin:6px 0}
dl.header dt{font-weight:600;color:#555}dl.header dd{margin:0}
img{max-width:100%;height:auto;display:block;margin:6px 0}
table{border-collapse:collapse;font-size:12.5px;margin:6px 0}
td,th{border:1px solid #ddd;padding:2px 8px;text-align:right}th{background:#f3f3f3}
td:first-child,th:first-child{text-align:left}
.note{color:#555;font-size:12.5px;margin:2px 0 6px}
.error{color:#a00;font-weight:600}td.error{text-align:left}.failed td{background:#fde8e8}
ul.warnings{font-size:12.5px;margin:2px 0;padding-left:20px}
.count{font-weight:600;color:#a45a00}
nav{font-size:12.5px;margin:6px 0}nav a{margin-right:10px}
summary{cursor:pointer}
"""


def render_page(title: str, header: str, P: _Page) -> str:
    """One HTML page: header, table of contents, sections, embedded data (no scripts run)."""
    nav = "".join(f'<a href="#{sid}">{_esc(t)}</a>' for sid, t in P.toc)
    payload = json.dumps(P.data, allow_nan=False, separators=(",", ":")).replace("</", "<\\/")
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{_esc(title)}</title><style>{CSS}</style></head><body>"
        f"<h1>{_esc(title)}</h1>{header}<nav>{nav}</nav>{''.join(P.sections)}"
        f'<script type="application/json" id="dfpipe-data">{payload}</script>'
        "</body></html>\n"
    )


def _draw(T: TrialTables, names: Sequence[str]) -> list[dict[str, Any]]:
    """The named sections of SECTIONS, each as {"name", "toc", "sections", "data"}."""
    by_name = {sec.__name__: sec for sec in SECTIONS}
    parts = []
    with F.gc_paused(), F.reusing_figures():
        for name in names:
            P = _Page()
            by_name[name](T, P)
            parts.append({"name": name, "toc": P.toc, "sections": P.sections, "data": P.data})
    return parts


def build_trial_report(T: TrialTables, helper: H.Helper | None = None) -> str:
    """The page of one trial as an HTML string.

    helper : a process drawing ``helper.HELPER_SECTIONS`` of the same tables (``go`` given);
    this process draws the rest, and the helper's sections too if it failed.
    """
    F.require_matplotlib()
    names = [sec.__name__ for sec in SECTIONS]
    mine = [n for n in names if helper is None or n not in H.HELPER_SECTIONS]
    parts = {p["name"]: p for p in _draw(T, mine)}
    if helper is not None:
        theirs = [n for n in names if n not in parts]
        got = helper.result()
        if got is None or [p["name"] for p in got] != theirs:
            got = _draw(T, theirs)  # the same code here: a real error shows itself
        parts |= {p["name"]: p for p in got}
    P = _Page()
    for n in names:
        P.toc += [tuple(x) for x in parts[n]["toc"]]
        P.sections += parts[n]["sections"]
        P.data |= parts[n]["data"]
    return render_page(f"dfpipe report: {T.manifest.get('trial', T.out_dir.name)}", _header(T), P)


def _resolve(trial: str | Path, out: str | Path | None) -> tuple[Any, Path]:
    """(TrialConfig or None, output folder) of ``write_trial_report``'s arguments."""
    trial = Path(trial)
    if (trial / "trial.toml").is_file() or trial.name == "trial.toml":
        from ..config import load_trial

        cfg = load_trial(trial)
        return cfg, Path(out) if out else cfg.root / "dfpipe"
    if (trial / "manifest.json").is_file():
        return None, Path(out) if out else trial
    raise TrialError(trial, None, "neither a trial folder (trial.toml) nor a dfpipe output folder")


def write_trial_report(
    trial: str | Path,
    out: str | Path | None = None,
    *,
    jobs: int | None = None,
    helper: H.Helper | bool | None = True,
) -> Path:
    """``dfpipe.pipeline.report.write_trial_report`` (trial, out, jobs as there), which
    starts the helper before importing this module and passes it in.

    helper : a helper process already started for these arguments (``helper.start``),
    False for none, True to start one here as ``jobs`` says.
    """
    if helper is True:
        helper = H.start(trial, out, jobs)
    helper = helper or None
    try:
        cfg, out_dir = _resolve(trial, out)
        F.require_matplotlib()
        with locked_outputs(out_dir):
            if helper is not None:
                helper.go()  # it reads the tables only now, under our lock
            page = build_trial_report(load_tables(out_dir, cfg), helper)
            path = out_dir / "report.html"
            with atomic_write(path) as tmp:
                tmp.write_text(page, encoding="utf-8")
    finally:
        if helper is not None:
            helper.stop()
    return path


@contextmanager
def locked_outputs(out_dir: Path) -> Iterator[None]:
    """Hold a run's output folder as a run does (``outdir.FolderLock``; ``FolderBusy`` while
    a run has it), after finishing the commit of a run killed within it (``outdir.recover``),
    so what is read is one complete set and nothing is written beside a run's commit.

    A folder that does not exist is not made: TrialError, the trial has not been run.
    """
    from ..outdir import FolderLock, recover

    if not out_dir.is_dir():
        raise TrialError(out_dir, None, "no output folder: run `dfpipe run` on the trial first")
    with FolderLock(out_dir):
        recover(out_dir)
        yield
