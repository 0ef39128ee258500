"""`dfpipe report`: the QA page of a synthetic trial, read by a browser and against truth."""

from __future__ import annotations

import json
import os
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dfpipe.pipeline.cli import main
from dfpipe.pipeline.pointfiles import read_xypts
from dfpipe.pipeline.synth import make_trial, write_trial

pytest.importorskip("matplotlib")

NOISE_PX = 0.4


def page_data(page: Path) -> dict:
    """The plotted series embedded in a report page."""
    m = re.search(
        r'<script type="application/json" id="dfpipe-data">(.*?)</script>', page.read_text(), re.S
    )
    assert m, "no embedded data"
    return json.loads(m.group(1).replace("<\\/", "</"))


def save_screenshot_dir(tmp: Path) -> Path:
    """Screenshots go to $DFPIPE_SCREENSHOTS when set (to look at them), else tmp."""
    d = Path(os.environ.get("DFPIPE_SCREENSHOTS", tmp))
    d.mkdir(parents=True, exist_ok=True)
    return d


@pytest.fixture(scope="module")
def reported(tmp_path_factory):
    """A default small-arena trial (0.4 px noise, wand calibration), run with --report."""
    out = tmp_path_factory.mktemp("rep") / "trial"
    write_trial(make_trial(seed=2, n_frames=300, noise_px=NOISE_PX), out)
    assert main(["run", str(out), "--quiet", "--report"]) == 0
    return out, out.parent / "trial-truth"


@pytest.mark.slow
def test_page_renders_in_chromium(reported, tmp_path):
    from tests.chromium import open_page

    trial, _ = reported
    page = trial / "dfpipe" / "report.html"
    # Self-contained: no external fetches of any kind.
    text = page.read_text()
    assert not re.search(r'(src|href)="(?!data:|#)', text)
    shot = save_screenshot_dir(tmp_path) / "trial-report.png"
    seen = open_page(page, shot)
    assert seen.errors == []
    assert len(seen.images) >= 8
    assert all(w > 0 for _, w in seen.images), seen.images
    for heading in (
        "Reprojection error per camera",
        "Wand length",
        "Rigid distances",
        "Body Euler angles",
        "Wing angles",
        "Stroke planes",
    ):
        assert heading in seen.text
    # The grouped warnings: one line with a count instead of a line per marker.
    manifest = json.loads((trial / "dfpipe" / "manifest.json").read_text())
    n_gap = sum("seen by < 2 cameras" in w for w in manifest["warnings"])
    assert n_gap > 1
    assert f"{n_gap} ×" in seen.text
    import cv2

    img = cv2.imread(str(shot))
    assert img.shape[0] == seen.height and img.shape[1] == 1200
    assert img.std() > 20  # not a blank page


def test_browser_check_catches_errors(tmp_path):
    """The browser check itself fails on a broken image and a console error."""
    from tests.chromium import open_page

    bad = tmp_path / "bad.html"
    bad.write_text(
        '<!DOCTYPE html><html><head><script>console.error("boom")</script></head>'
        '<body><img alt="x" src="missing.png"></body></html>'
    )
    seen = open_page(bad)
    assert "boom" in seen.errors
    assert any("ERR_FILE_NOT_FOUND" in e for e in seen.errors)
    assert seen.images == [("x", 0)]
    # A page that is not there is an error too (not an empty page that "loaded").
    gone = open_page(tmp_path / "no-such-page.html")
    assert any(e.startswith("navigation: net::ERR_FILE_NOT_FOUND") for e in gone.errors), gone


@pytest.mark.slow
def test_plotted_series_equal_their_columns(reported):
    trial, _ = reported
    data = page_data(trial / "dfpipe" / "report.html")
    body = pd.read_parquet(trial / "dfpipe" / "body.parquet")
    wings = pd.read_parquet(trial / "dfpipe" / "wings.parquet")
    # 300 frames: under the 2000-point cap, so every sample is drawn (7 significant digits).
    for c in ("yaw_deg", "pitch_deg", "roll_deg"):
        np.testing.assert_allclose(
            np.array(data["body"][c], dtype=float), body[c], rtol=1e-6, atol=1e-9
        )
    for c in ("omega_x", "omega_y", "omega_z"):
        np.testing.assert_allclose(np.array(data["omega"][c], dtype=float), body[c], rtol=1e-6)
    np.testing.assert_allclose(
        np.array(data["flight"]["com_z"], dtype=float), body["com_z"], rtol=1e-6
    )
    s = wings[(wings["wing"] == "RH") & (wings["station"] == "outer")].sort_values("frame")
    np.testing.assert_allclose(
        np.array(data["wings"]["RH/outer"]["pitch_deg"], dtype=float), s["pitch_deg"], rtol=1e-6
    )
    # The recomputed Euler-rate ω follows the table's where the table used it.
    w_e = np.array(data["omega"]["euler"], dtype=float).T
    ok = np.isfinite(w_e).all(axis=1) & (body["omega_source"] == "euler").to_numpy()
    assert ok.sum() > 150
    w = body[["omega_x", "omega_y", "omega_z"]].to_numpy()[ok]
    assert np.median(np.linalg.norm(w_e[ok] - w, axis=1)) < 0.05 * np.median(
        np.linalg.norm(w, axis=1)
    )


def _mad_by_pandas(p3: pd.DataFrame, a: str, b: str) -> float:
    """Mean |d − mean d| of one pair, straight from the long table."""
    wide = p3.set_index(["frame", "name"])[["x", "y", "z"]].unstack("name")
    d = np.sqrt(sum((wide[(c, a)] - wide[(c, b)]) ** 2 for c in "xyz"))
    return float((d - d.mean()).abs().mean())


@pytest.mark.slow
def test_rigid_numbers_match_an_independent_computation(reported):
    trial, _ = reported
    mad = page_data(trial / "dfpipe" / "report.html")["rigid_mad"]
    p3 = pd.read_parquet(trial / "dfpipe" / "points3d.parquet")
    assert len(mad) == 3 + 4 * 36  # y-frame pairs and every pair of each 9-marker wing
    for key in (
        "yframe1-yframe2",
        "yframe2-yframe3",
        "LF_inner_LE-LF_outer_TE",
        "RH_mid_C-RH_outer_TE",
    ):
        a, b = key.split("-")
        assert mad[key] == pytest.approx(_mad_by_pandas(p3, a, b), rel=1e-9)


def _sigma_distance(L, X, seen, pairs, sigma_px):
    """Std of a pair's distance from σ_px pixel noise by linearised triangulation.

    Per point, the 2×3 Jacobian of each camera's DLT projection that sees it stacks to J;
    the 3D covariance is σ² (JᵀJ)⁻¹, and the distance's variance uᵀ(Σ_a + Σ_b)u with u the
    pair's direction. L (C, 11), X (F, M, 3), seen (F, M, C) bool. Returns (F, K).
    """
    w = np.einsum("ck,fmk->fmc", L[:, 8:11], X) + 1.0
    u = (np.einsum("ck,fmk->fmc", L[:, 0:3], X) + L[:, 3]) / w
    v = (np.einsum("ck,fmk->fmc", L[:, 4:7], X) + L[:, 7]) / w
    Ju = (L[None, None, :, 0:3] - u[..., None] * L[None, None, :, 8:11]) / w[..., None]
    Jv = (L[None, None, :, 4:7] - v[..., None] * L[None, None, :, 8:11]) / w[..., None]
    m = seen[..., None].astype(float)
    JtJ = np.einsum("fmci,fmcj->fmij", Ju * m, Ju) + np.einsum("fmci,fmcj->fmij", Jv * m, Jv)
    ok = seen.sum(axis=-1) >= 2
    cov = np.full(JtJ.shape, np.nan)
    cov[ok] = sigma_px**2 * np.linalg.inv(JtJ[ok])
    out = []
    for a, b in pairs:
        d = X[:, a] - X[:, b]
        dirn = d / np.linalg.norm(d, axis=-1, keepdims=True)
        var = np.einsum("fi,fij,fj->f", dirn, cov[:, a] + cov[:, b], dirn)
        out.append(np.sqrt(var))
    return np.stack(out, axis=1)


@pytest.mark.slow
def test_rigid_deviation_is_the_size_the_noise_implies(reported):
    """0.4 px of digitising noise → the MAD the cameras' geometry predicts.

    A pixel error δ moves a point by ≈ δ·Z/f across the ray; with three cameras at
    Z ≈ 300–500 mm and f ≈ 1000–2000 px that is ~0.1 mm per px, so 0.4 px gives distance
    errors of ~0.05–0.1 mm (the thesis's real markers: 0.23 mm). The exact prediction per
    frame comes from linearised triangulation through the true cameras (which views exist
    per frame from the tracks file), and E|N(0, σ)| = σ·sqrt(2/π).
    """
    trial, truth = reported
    mad = page_data(trial / "dfpipe" / "report.html")["rigid_mad"]
    cams = pd.read_parquet(truth / "cameras.parquet")
    L = cams[[f"L{i}" for i in range(1, 12)]].to_numpy()
    ref = pd.read_parquet(truth / "points3d.parquet").sort_values(["frame", "point"])
    names = list(ref.drop_duplicates("point")["name"])
    X = ref[["x", "y", "z"]].to_numpy().reshape(-1, len(names), 3)
    seen = np.isfinite(read_xypts(trial / "tracks_xypts.csv", 3).data).all(axis=-1)
    keys = list(mad)
    pairs = [tuple(names.index(n) for n in k.split("-")) for k in keys]
    sig = _sigma_distance(L, X, seen, pairs, NOISE_PX)
    with np.errstate(invalid="ignore"):
        predicted = np.sqrt(2 / np.pi) * np.nanmean(sig, axis=0)
    got = np.array([mad[k] for k in keys])
    ratio = got / predicted
    # Per pair, ~250 frames: the sample MAD scatters by ~±8 %; the calibration from a noisy
    # wand adds a little. Pooled over 147 pairs the mean is within a few per cent.
    assert 0.05 < predicted.min() and predicted.max() < 0.2  # mm: the size named above
    assert np.all((ratio > 0.75) & (ratio < 1.3)), (ratio.min(), ratio.max())
    assert abs(np.mean(ratio) - 1) < 0.06, np.mean(ratio)


def test_missing_matplotlib_says_how_to_install(tmp_path, monkeypatch, capsys):
    trial = tmp_path / "t"
    shutil.copytree(Path(__file__).parents[2] / "data" / "sample_trial", trial)
    (trial / "dfpipe").mkdir()
    (trial / "dfpipe" / "manifest.json").write_text('{"trial": "t", "stages": []}')
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib → ImportError
    assert main(["report", str(trial)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["dfpipe: error: the report needs matplotlib: pip install 'dfpipe[report]'"]
    assert not (trial / "dfpipe" / "report.html").exists()


def test_report_of_a_trial_never_run_is_bad_input(tmp_path, capsys):
    trial = tmp_path / "t"
    shutil.copytree(Path(__file__).parents[2] / "data" / "sample_trial", trial)
    assert main(["report", str(trial)]) == 2
    assert "run `dfpipe run` on the trial first" in capsys.readouterr().err


def _page_parts(page: Path) -> tuple[str, list[tuple[int, int]]]:
    """A page's text with its PNGs cut out, and the PNGs' (height, width)."""
    import base64

    import cv2

    text = page.read_text()
    pngs = re.findall(r'src="data:image/png;base64,([^"]+)"', text)
    shapes = [
        cv2.imdecode(np.frombuffer(base64.b64decode(b), np.uint8), cv2.IMREAD_COLOR).shape[:2]
        for b in pngs
    ]
    return re.sub(r'src="data:image/png;base64,[^"]+"', 'src=""', text), shapes


@pytest.mark.slow
def test_page_is_the_same_drawn_by_one_or_two_processes(reported, tmp_path, monkeypatch):
    from dfpipe.pipeline.report import helper as report_helper
    from dfpipe.pipeline.report import trial as report_trial
    from dfpipe.pipeline.report import write_trial_report

    trial, _ = reported
    drawn_here: list[str] = []
    draw = report_trial._draw
    monkeypatch.setattr(
        report_trial, "_draw", lambda T, names: drawn_here.extend(names) or draw(T, names)
    )
    pages = {}
    for jobs in (1, 2):
        out = tmp_path / f"jobs{jobs}"
        shutil.copytree(trial / "dfpipe", out)
        drawn_here.clear()
        pages[jobs] = write_trial_report(trial, out, jobs=jobs)
    # With two processes this one drew only the sections the helper does not draw.
    assert drawn_here and not set(drawn_here) & set(report_helper.HELPER_SECTIONS)
    # A helper that fails (here: asked for a section it does not have) leaves its sections
    # to the page's own process: the same page.
    monkeypatch.setattr(
        report_helper, "HELPER_SECTIONS", (*report_helper.HELPER_SECTIONS, "_sec_missing")
    )
    out = tmp_path / "failed-helper"
    shutil.copytree(trial / "dfpipe", out)
    pages["fallback"] = write_trial_report(trial, out, jobs=2)
    one_text, one_shapes = _page_parts(pages[1])
    assert len(one_shapes) >= 8
    for k in (2, "fallback"):
        text, shapes = _page_parts(pages[k])
        assert page_data(pages[k]) == page_data(pages[1])
        assert text.replace(str(pages[k].parent), "") == one_text.replace(str(pages[1].parent), "")
        assert shapes == one_shapes


@pytest.fixture(scope="module")
def flapping(tmp_path_factory):
    """A 600-frame trial (five wingbeats at 35 Hz, 4000 fps; DLT calibration), run with
    --report: enough wingbeats for ensembles with a spread."""
    out = tmp_path_factory.mktemp("wb") / "trial"
    write_trial(make_trial(seed=5, n_frames=600, calibration="dlt"), out)
    assert main(["run", str(out), "--quiet", "--report"]) == 0
    return out, out.parent / "trial-truth"


def _ensembles(pa: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """phase_average's table per "wing/station", on the page's axis: downstroke phase 0–1,
    upstroke 1–2."""
    pa = pa.assign(x=pa["phase"] + (pa["half"] == "up"))
    return {f"{w}/{s}": g.sort_values("x") for (w, s), g in pa.groupby(["wing", "station"])}


def _floats(values: list) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], dtype=float)


@pytest.mark.slow
def test_wingbeat_ensembles_equal_phase_average_of_the_tables(flapping):
    from dfpipe.analysis import phase_average

    trial, truth = flapping
    data = page_data(trial / "dfpipe" / "report.html")
    wings = pd.read_parquet(trial / "dfpipe" / "wings.parquet")
    beats = pd.read_parquet(trial / "dfpipe" / "wingbeats.parquet")
    want = _ensembles(phase_average(wings, beats))
    got = data["wingbeats"]
    assert set(got) == set(want) and len(want) == 12  # 4 wings × inner, mid, outer
    for key, g in want.items():
        np.testing.assert_allclose(_floats(got[key]["x"]), g["x"], rtol=1e-6, atol=1e-9)
        assert got[key]["n_halfstrokes"] == g["n_halfstrokes"].tolist()
        for c in ("stroke_deg", "deviation_deg", "pitch_deg"):
            for s in ("mean", "sd"):
                np.testing.assert_allclose(
                    _floats(got[key][f"{c}_{s}"]), g[f"{c}_{s}"], rtol=1e-6, atol=1e-9
                )
    assert min(min(v["n_halfstrokes"]) for v in got.values()) >= 3
    # Against the generator: the same phase average of its true (rigid-wing) angles, over
    # the run's wingbeats. Within a half-stroke the run's angles are within ~1° of the truth
    # (README: largest wingbeat errors 0.65° amplitude, 0.87° pitch), so are their means; at
    # the reversals the wing rotates at up to ~2400°/s (0.6° a frame), which the smoother
    # rounds off over a few frames, and a gap at a reversal leaves a half-stroke's end to
    # its spline: a few degrees at single grid points there, so the whole curve is held to
    # an RMS of 1°.
    true = _ensembles(phase_average(pd.read_parquet(truth / "wings.parquet"), beats))
    for key in ("LF/mid", "RH/mid"):
        x = true[key]["x"].to_numpy()
        inside = (x % 1 > 0.1) & (x % 1 < 0.9)
        for c in ("stroke_deg", "pitch_deg"):
            err = np.abs(_floats(got[key][f"{c}_mean"]) - true[key][f"{c}_mean"].to_numpy())
            assert np.isfinite(err).all()
            assert err[inside].max() < 1.0, (key, c, err[inside].max())
            assert np.sqrt(np.mean(err**2)) < 1.0, (key, c, err.max())


@pytest.mark.slow
def test_wingbeat_table_equals_the_wingbeats_parquet(flapping):
    trial, _ = flapping
    table = page_data(trial / "dfpipe" / "report.html")["wingbeat_table"]
    beats = pd.read_parquet(trial / "dfpipe" / "wingbeats.parquet")
    cols = ["frequency_hz", "stroke_amplitude_deg", "downstroke_fraction", "pitch_down_deg",
            "pitch_up_deg", "phase_deg"]  # fmt: skip
    assert table["columns"][:3] == ["wing", "station", "wingbeats"]
    g = beats.groupby(["wing", "station"])
    mean, n = g[cols].mean(), g.size()
    assert len(table["rows"]) == len(n) == 12
    assert [r[0] for r in table["rows"]][::3] == ["LF", "RF", "LH", "RH"]
    for w, s, count, *values in table["rows"]:
        assert count == n[(w, s)]
        np.testing.assert_allclose(values, mean.loc[(w, s)].to_numpy(), rtol=1e-12)
    # Ground truth: 35 Hz wingbeats.
    assert np.allclose([r[3] for r in table["rows"]], 35.0, rtol=0.01)
    # The page's table shows the same rows.
    html = (trial / "dfpipe" / "report.html").read_text()
    w, s, count, hz = table["rows"][0][:4]
    assert f"<td>{w}</td><td>{s}</td><td>{count}</td><td>{hz:.3f}</td>" in html


def _rgba(fig) -> np.ndarray:
    import base64

    import cv2

    from dfpipe.pipeline.report import figures

    png = base64.b64decode(figures.png_base64(fig))
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)


def test_an_emptied_figure_draws_as_a_new_one():
    """A figure reused for the next one of its layout (figures.emptied) draws the same
    pixels as a new figure with the same content: nothing of the first one is left."""
    from dfpipe.pipeline.report import figures as F

    t = np.linspace(0.0, 2.0, 400)

    def draw(fig, ax, scale, label_size=None):
        for i in range(3):
            a = ax[i, 0]
            x = scale * t
            F.shade(a, x, (t > 0.5) & (t < 0.7), color="#9467bd", label="span")
            a.plot(x, scale * np.sin((i + 1) * t), label="sin")  # the default colour
            F.bands(a, [(x, scale * np.cos(t) - 0.1, scale * np.cos(t) + 0.1, "#1f77b4")])
            a.set_ylabel(f"y{i} × {scale}", fontsize=8)
            a.set_title(f"panel {i}", fontsize=9, loc="left")
            F.vline(a, scale)
        ax[1, 0].legend(fontsize=7)
        F.legend_above(ax[0, 0], ncol=2)
        F.figure_legend(fig, ax[1, 0], ncol=2)
        ax[-1, 0].set_xlabel(f"time × {scale}", **({"fontsize": label_size} if label_size else {}))

    fig, ax = F.figure(3, 1, 6, 4.0, top=0.6, sharex=True)
    draw(fig, ax, 1.0, label_size=6)  # a font size the next figure does not ask for
    first = _rgba(fig)
    fig, ax = F.emptied(fig)
    draw(fig, ax, 30.0)  # other limits, ticks and labels
    reused = _rgba(fig)
    fig, ax = F.figure(3, 1, 6, 4.0, top=0.6, sharex=True)
    draw(fig, ax, 30.0)
    new = _rgba(fig)
    assert reused.shape == new.shape
    assert np.array_equal(reused, new)  # one process, one renderer: the same pixels
    assert not np.array_equal(first, new)


def test_row_labels_sit_on_their_rows():
    """The marker names of the heat maps (figures.row_labels, text rather than tick labels)
    are centred on their image rows, in order, left of the axes."""
    from dfpipe.pipeline.report import figures as F

    names = [f"marker{i}" for i in range(39)]
    fig, ax = F.figure(1, 1, 8, 6)
    a = ax[0, 0]
    a.imshow(np.arange(39.0)[:, None] * np.ones((1, 50)), aspect="auto", extent=(0, 1, 38.5, -0.5))
    F.row_labels(a, names, fontsize=6)
    F.png_base64(fig)  # drawn as in the page
    r = fig.canvas.get_renderer()
    texts = [t for t in a.texts]
    assert [t.get_text() for t in texts] == names
    left = a.get_window_extent(r).x0
    for i, t in enumerate(texts):
        box = t.get_window_extent(r)
        row_y = a.transData.transform((0.5, i))[1]
        assert abs((box.y0 + box.y1) / 2 - row_y) < 1.0  # px, at 90 dpi rows are 12 px apart
        assert box.x1 < left
    assert len(a.yaxis.get_majorticklocs()) == 0  # no tick objects for the rows


def test_lines_keep_two_samples_per_pixel_column():
    """figures.max_points: two samples (a bucket's min and max) per pixel column of the
    axes, so a panel a third of the page wide draws a third of the samples."""
    from dfpipe.pipeline.report import figures as F

    fig, ax = F.figure(4, 3, 12, 8.9, top=0.6, sharex=True, wspace=0.22)
    width_px = ax[0, 0].get_window_extent(fig.canvas.get_renderer()).width
    assert abs(F.max_points(ax[0, 0]) - 2 * width_px) <= 2
    wide, _ = F.figure(1, 1, 11, 3.0)
    assert 3 * F.max_points(ax[0, 0]) == pytest.approx(F.max_points(wide.axes[0]), rel=0.1)
