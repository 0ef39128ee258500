"""Check a trial's data files against its trial.toml, without computing anything.

Every point file the trial names is read in full, by the readers the stages use
(``pointfiles``), so that a run fails before any stage writes output:

- a missing file, a header that does not fit the cameras, a cell that is not a number;
- point numbers beyond a file's points, hang rows beyond the centre-of-mass file's rows;
- a file with a header and no data rows; tracks with fewer frames than the stages that will
  run need (``MIN_FRAMES``; ``MIN_BODY_FRAMES`` when the body stage runs);
- axis points, an anatomy file or a hang whose rows never show the points they are read
  for. A point is shown in a row when it is finite (3D files) or seen by two or more cameras
  (2D files, as triangulation needs);
- calibration data that cannot give a camera, by the rules the calibration stage applies
  (``_check_control``, ``_check_wand``): too few control points for a camera, points that
  are (nearly) coplanar, a camera that sees none; too few wand frames, a camera that never
  sees the wand where another camera does.

A smoothing window longer than the trial is a note, not an error: the smoother clamps the
window to the trial (each fit then spans it all).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .camfiles import read_anipose, read_profile
from .config import TrialConfig
from .errors import TrialError
from .formats import read_tracks
from .formats.dltdv import read_control, read_dlt, read_xypts, read_xyz
from .fsguard import check_input
from .pointfiles import PointTable
from .smoothing import window_samples

__all__ = ["MIN_BODY_FRAMES", "MIN_FRAMES", "validate_trial"]

MIN_FRAMES = 2
"""Fewest tracks frames of any trial with tracks."""

MIN_BODY_FRAMES = window_samples(0.0, 1.0, 1.0)
"""Fewest tracks frames when the body stage runs: the smallest LOWESS window (7 samples)."""

NEAR_COPLANAR_RTOL = 1e-3
"""Smallest/largest RMS extent of one camera's control points along their principal axes
below which they are refused as (nearly) coplanar. ``calibrate_control`` refuses only exact
degeneracy (1e-6). At 1e-3 a 200 mm target is 0.2 mm deep: at, say, 5 px/mm that depth moves
its pixels by about 1 px, the digitising noise, so the DLT's depth coefficients would be set
by the noise. Real calibration volumes are far from it (flydra's five cameras: 0.25–0.67)."""


def _read(cfg: TrialConfig, path: Path, is_3d: bool, tracks: bool = False) -> PointTable:
    """The whole point file; a file with a header and no data rows is an error.

    tracks : the trial's 2D tracks, read in their ``[tracks] format`` (``formats``).
    """
    if tracks and not is_3d:
        tab = read_tracks(cfg)
    elif is_3d:
        tab = read_xyz(path)
    else:
        if cfg.cameras is None:  # config.py refuses this; kept for hand-built configs
            raise TrialError(cfg.toml_path, "[cameras] names", f"required to read {cfg.rel(path)}")
        tab = read_xypts(path, cfg.cameras.n)
    if tab.n_frames == 0:
        raise TrialError(path, None, "no frames: a header and no data rows")
    if not is_3d:
        _check_in_image(cfg, path, tab.data, "row")
    return tab


def _shown(tab: PointTable, is_3d: bool) -> np.ndarray:
    """(F, P) bool: the point is finite (3D), or seen by 2+ cameras with both coordinates."""
    if is_3d:
        return np.isfinite(tab.data).all(axis=-1)
    return np.isfinite(tab.data).all(axis=-1).sum(axis=-1) >= 2


def _rows(a: int, b: int) -> str:
    """1-based inclusive file rows a…b as text."""
    return f"row {a}" if a == b else f"rows {a}–{b}"


def _check_numbers(cfg: TrialConfig, key: str, points: tuple[int, ...], n: int, path: Path):
    for p in points:
        if p > n:
            raise TrialError(
                cfg.toml_path, key, f"point {p} does not exist: {cfg.rel(path)} has {n} points"
            )


def _check_shown(
    path: Path, shown: np.ndarray, roles: list[tuple[str, int]], first_row: int, what: str
) -> None:
    """Some row of ``shown`` (F, P) must show every role's point at once.

    roles : (key, point) pairs; first_row : the file row of shown[0]; what : for the message.
    """
    rows = _rows(first_row, first_row + len(shown) - 1)
    cols = shown[:, [p - 1 for _, p in roles]]
    for j, (key, p) in enumerate(roles):
        if not cols[:, j].any():
            raise TrialError(
                path,
                rows,
                f"{key} point {p} is missing (NaN, or seen by fewer than 2 cameras) in every "
                f"row; {what}",
            )
    if not cols.all(axis=1).any():
        listed = ", ".join(str(p) for _, p in roles)
        raise TrialError(path, rows, f"no row shows points {listed} together; {what}")


def _check_control(cfg: TrialConfig, path: Path, X: np.ndarray, uv: np.ndarray) -> None:
    """Each camera must see enough control points, not (nearly) coplanar, to fit its DLT.

    X : (N, 3) lab points; uv : (N, C, 2) px, NaN where a camera misses a point. A point is
    usable by a camera that sees it with both coordinates (``calibrate_control``'s rule).
    """
    from dfpipe.calibration.control import _N_PARAMS  # the fit's parameters per model

    distortion = cfg.calibration.distortion
    n_min = _N_PARAMS[distortion] // 2 + 1  # as calibrate_control: one redundant equation
    seen = np.isfinite(uv).all(axis=-1)  # (N, C)
    for c, name in enumerate(cfg.cameras.names):
        where = f"camera {name} (cam{c + 1}_X/Y)"
        n = int(seen[:, c].sum())
        if n == 0:
            raise TrialError(path, where, "sees no control point (its cells are all empty or NaN)")
        if n < n_min:
            raise TrialError(
                path,
                where,
                f"sees {n} control points; distortion={distortion!r} needs at least {n_min}",
            )
        Xc = X[seen[:, c]]
        # RMS extent along each principal axis (singular values of the centred points / √n)
        s = np.linalg.svd(Xc - Xc.mean(axis=0), compute_uv=False) / np.sqrt(n)
        if s[0] == 0 or s[2] < NEAR_COPLANAR_RTOL * s[0]:
            kind = "collinear" if s[1] < NEAR_COPLANAR_RTOL * s[0] else "coplanar"
            raise TrialError(
                path,
                where,
                f"the {n} control points it sees are (nearly) {kind}: RMS extents "
                f"{s[0]:.3g}, {s[1]:.3g}, {s[2]:.3g} {cfg.units} along their principal axes; "
                f"an 11-parameter DLT needs points spanning a volume (smallest/largest "
                f"≥ {NEAR_COPLANAR_RTOL:g})",
            )
        if np.ptp(uv[seen[:, c], c], axis=0).max() == 0:
            raise TrialError(path, where, f"all {n} pixels are the same point")


def _check_wand(cfg: TrialConfig, tab: PointTable) -> None:
    """The wand frames must be able to place every camera (``calibrate_wand``'s rules).

    A frame is usable when each end is seen by two or more cameras; there must be
    ``min_pair_frames`` of them, every camera must see a wand end in one, and some camera
    pair must see both ends together in ``min_pair_frames`` of them (the initial pair).
    """
    from dfpipe.calibration.wand import WandOptions  # its minimums, not copies of them

    need = WandOptions().min_pair_frames
    names = cfg.cameras.names
    F = tab.n_frames
    rows = _rows(1, F)
    seen = np.isfinite(tab.data).all(axis=-1)  # (F, 2 ends, C)
    usable = (seen.sum(axis=2) >= 2).all(axis=1)
    n = int(usable.sum())
    if n < need:
        raise TrialError(
            tab.path,
            rows,
            f"{n} of {F} wand frames (rows) have each end seen by 2 or more cameras; a wand "
            f"calibration needs at least {need}",
        )
    lonely = [names[c] for c in np.flatnonzero(~seen[usable].any(axis=(0, 1)))]
    if lonely:
        raise TrialError(
            tab.path,
            rows,
            f"{'camera' if len(lonely) == 1 else 'cameras'} {', '.join(lonely)}: no wand end "
            "seen in a frame where another camera also sees it (each end seen by 2 or more "
            "cameras), so no calibration for it",
        )
    _check_wand_moves(cfg, tab, usable)
    both = seen[usable].all(axis=1).astype(int)  # (n, C): the camera sees both ends
    shared = both.T @ both
    np.fill_diagonal(shared, -1)  # pairs of two cameras only
    a, b = np.unravel_index(np.argmax(shared), shared.shape)
    if shared[a, b] < need:
        raise TrialError(
            tab.path,
            rows,
            f"no camera pair sees both wand ends together in {need} or more frames (best: "
            f"{names[a]} and {names[b]} in {shared[a, b]}); the first pair of the wand "
            "calibration needs them",
        )


DLT_RANK_RTOL = 1e-9
"""Smallest/largest singular value of a DLT's 3×3 left block below which the coefficients
describe no camera (all zero, or rank-deficient: no camera centre)."""

WAND_STILL_FRACTION = 0.02
"""RMS spread of a wand end's pixel positions over the wand frames, as a fraction of the
image width, below which the wand counts as never moved (a wand held still with 0.3 px of
digitising jitter gave a 0.49 % wand score and a rig that dropped every tracks view)."""

PIXEL_MARGIN = 1.0
"""Pixel coordinates may lie this many image sides outside the image (undistortion and
digitising at the edge move points a little outside); farther is an error when
``image_size`` is known (a sentinel such as 1e7 px, or another camera's resolution)."""


def _check_dlt(cfg: TrialConfig, path: Path, L: np.ndarray) -> None:
    """Each camera's coefficients describe a camera, and no two cameras are the same.

    L : (C, 11). A DLT whose 3×3 block is singular (all zero, a zero row) has no camera
    centre; two cameras with the same coefficients, or all cameras at one centre, give no
    baseline, so every point triangulates to one place.
    """
    from dfpipe.calibration.dlt import camera_center, projection_from_dlt

    names = cfg.cameras.names
    M = projection_from_dlt(L)[:, :, :3]
    s = np.linalg.svd(M, compute_uv=False)  # (C, 3)
    for c, name in enumerate(names):
        if not s[c, 2] > DLT_RANK_RTOL * s[c, 0]:
            raise TrialError(
                path,
                f"column {c + 1} (camera {name})",
                "these coefficients describe no camera (all zero, or rank-deficient: no "
                "camera centre)",
            )
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            if np.allclose(L[a], L[b], rtol=1e-9, atol=0):
                raise TrialError(
                    path,
                    f"columns {a + 1} and {b + 1} (cameras {names[a]}, {names[b]})",
                    "identical coefficients: two cameras cannot see from one place "
                    "(a column copied twice?)",
                )
    centres = camera_center(L)
    spread = np.linalg.norm(centres - centres.mean(axis=0), axis=1).max()
    if len(names) > 1 and not spread > 1e-9 * max(np.linalg.norm(centres, axis=1).max(), 1e-300):
        raise TrialError(
            path, None, "every camera has the same centre: no baseline to triangulate from"
        )


def _check_in_image(cfg: TrialConfig, path: Path, uv: np.ndarray, where: str) -> None:
    """Pixels (..., C, 2) within ``PIXEL_MARGIN`` image sides of each camera's image.

    where : how a flat index of uv's leading axes is named (``row`` or ``point``).
    """
    if cfg.cameras is None or cfg.cameras.image_size is None or not uv.size:
        return
    size = np.asarray(cfg.cameras.image_size, dtype=float)  # (C, 2) width, height
    lo, hi = -PIXEL_MARGIN * size, (1 + PIXEL_MARGIN) * size
    flat = uv.reshape(-1, *uv.shape[-2:])
    with np.errstate(invalid="ignore"):
        bad = (flat < lo) | (flat > hi)  # NaN compares False: missing is fine
    if not bad.any():
        return
    i, c, a = (int(v) for v in np.argwhere(bad)[0])
    n_per_row = int(np.prod(uv.shape[1:-2])) if uv.ndim > 3 else 1
    r, p = divmod(i, n_per_row)
    at = f"row {r + 1} (line {r + 2})" if where == "row" else f"point {r + 1}"
    pt = f", point {p + 1}" if uv.ndim > 3 else ""
    w, h = cfg.cameras.image_size[c]
    raise TrialError(
        path,
        f"{at}{pt}, camera {cfg.cameras.names[c]} {'XY'[a]}",
        f"pixel {flat[i, c, a]:.6g} is far outside the {w}×{h} image ([cameras] image_size; "
        f"allowed {lo[c, a]:g}…{hi[c, a]:g})",
    )


def _check_wand_moves(cfg: TrialConfig, tab: PointTable, usable: np.ndarray) -> None:
    """Each camera sees some wand end move by ``WAND_STILL_FRACTION`` of its image width."""
    if cfg.cameras.image_size is None:
        return
    uv = tab.data[usable]  # (n, 2 ends, C, 2)
    for c, name in enumerate(cfg.cameras.names):
        width = cfg.cameras.image_size[c][0]
        spreads = []
        for end in range(2):
            pts = uv[:, end, c]
            pts = pts[np.isfinite(pts).all(axis=1)]
            if len(pts) >= 2:
                spreads.append(float(np.sqrt(((pts - pts.mean(axis=0)) ** 2).sum(axis=1).mean())))
        if spreads and max(spreads) < WAND_STILL_FRACTION * width:
            raise TrialError(
                tab.path,
                f"camera {name}",
                f"the wand hardly moves: its ends spread over {max(spreads):.3g} px RMS, under "
                f"{100 * WAND_STILL_FRACTION:g} % of the {width} px image width; a wand "
                "calibration needs the wand waved through the whole volume",
            )


def _tracks_frames(cfg: TrialConfig, n: int) -> None:
    """Tracks with fewer frames than the stages that will run need."""
    # The body stage runs when the trial has a y-frame and an [anatomy] (stages/body.py);
    # the wings stage needs the body.
    body = bool(cfg.yframe) and cfg.anatomy is not None
    need, who = (MIN_BODY_FRAMES, "the body stage") if body else (MIN_FRAMES, "dfpipe")
    if n < need:
        raise TrialError(
            cfg.tracks,
            None,
            f"{n} frame{'s' if n != 1 else ''}, {who} needs at least {need}",
        )


def _window_notes(cfg: TrialConfig, n: int) -> list[str]:
    """A note per smoothing window longer than the trial (known only with wingbeat_hz)."""
    if cfg.wingbeat_hz is None or not cfg.yframe or cfg.anatomy is None:
        return []
    notes = []
    windows = [("body_window", cfg.body_window)]
    if cfg.wings:
        windows.append(("wing_window", cfg.wing_window))
    for key, wingbeats in windows:
        w = window_samples(wingbeats, cfg.fps, cfg.wingbeat_hz)
        if w > n:
            notes.append(
                f"note: [smoothing] {key} = {wingbeats:g} wingbeats is {w} samples "
                f"({cfg.fps:g} fps, {cfg.wingbeat_hz:g} Hz), longer than the trial's {n} "
                f"frames: each fit spans the whole trial ({n if n % 2 else n - 1} samples)"
            )
    return notes


def validate_trial(cfg: TrialConfig) -> list[str]:
    """Raise ``TrialError`` for the first problem found; return notes for the user.

    Reads every data file of the trial in full (the sample trial's in ≈ 0.15 s).
    """
    notes: list[str] = []
    for path in cfg.input_files():  # regular files within the size limit, before any read
        check_input(path)
    cal = cfg.calibration
    if cal is not None:
        C = cfg.cameras.n
        if cal.dlt is not None:
            _check_dlt(cfg, cal.dlt, read_dlt(cal.dlt, C))
        if cal.profile is not None:
            read_profile(cal.profile, C)
        if cal.anipose is not None:
            read_anipose(cal.anipose, cfg.cameras.names, cfg.cameras.origin)
        if cal.control is not None:
            X, uv = read_control(cal.control, C)
            if len(X) == 0:
                raise TrialError(cal.control, None, "no control points: a header and no rows")
            _check_in_image(cfg, cal.control, uv, "row")
            _check_control(cfg, cal.control, X, uv)
            notes.append(f"control: {len(X)} points")
        for key, path, want in (
            ("wand", cal.wand, 2),
            ("axes", cal.axes, 3),
            ("background", cal.background, 1),
            ("gravity", cal.gravity, None),
        ):
            if path is None:
                continue
            tab = _read(cfg, path, is_3d=False)
            if want is not None and tab.n_points != want:
                raise TrialError(
                    path,
                    "header",
                    f"[calibration] {key}: expected {want} points, got {tab.n_points}",
                )
            if want is None and tab.n_points < 2:
                raise TrialError(path, "header", "a plumb line needs 2 or more points")
            if key == "wand":
                _check_wand(cfg, tab)
            if key == "axes":
                roles = [
                    (f"[calibration] axes {r}", p + 1) for p, r in enumerate(("origin", "+x", "+y"))
                ]
                _check_shown(path, _shown(tab, False), roles, 1, "the lab frame needs all three")
        notes.append(f"calibration: from {cal.source}, {C} cameras")

    n_tracks = 0
    if cfg.tracks is not None:
        tab = _read(cfg, cfg.tracks, cfg.tracks_3d, tracks=True)
        n_tracks = tab.n_points
        _check_numbers(cfg, "[markers] yframe", cfg.yframe, n_tracks, cfg.tracks)
        for w, wing in cfg.wings.items():
            _check_numbers(cfg, f"[wings.{w}]", tuple(wing.marker_names()), n_tracks, cfg.tracks)
        _tracks_frames(cfg, tab.n_frames)
        notes.append(f"tracks: {n_tracks} points, {tab.n_frames} frames")
        notes.extend(_window_notes(cfg, tab.n_frames))
    elif cfg.yframe or cfg.wings:
        raise TrialError(cfg.toml_path, "[tracks] file", "required with [markers] or [wings]")

    an = cfg.anatomy
    if an is not None:
        tab = _read(cfg, an.file, an.is_3d)
        _check_numbers(
            cfg,
            "[anatomy]",
            (*an.yframe, an.front_left, an.front_right, an.rear),
            tab.n_points,
            an.file,
        )
        roles = [("[anatomy] yframe", p) for p in an.yframe] + [
            (f"[anatomy] {k}", getattr(an, k)) for k in ("front_left", "front_right", "rear")
        ]
        _check_shown(
            an.file, _shown(tab, an.is_3d), roles, 1, "the template needs a row with them all"
        )
        notes.append(f"anatomy: {tab.n_frames} frames")
    com = cfg.center_of_mass
    if com is not None and com.file is not None:
        tab = _read(cfg, com.file, com.is_3d)
        _check_numbers(cfg, "[center_of_mass] yframe", com.yframe, tab.n_points, com.file)
        rows = tab.n_frames
        shown = _shown(tab, com.is_3d)
        for i, h in enumerate(com.hangs):
            a, b = h.frames
            if b > rows:
                raise TrialError(
                    cfg.toml_path,
                    f"[center_of_mass] hangs[{i}] frames",
                    f"rows {a}–{b} requested, {cfg.rel(com.file)} has {rows}",
                )
            roles = [("[center_of_mass] yframe", p) for p in com.yframe]
            _check_shown(
                com.file, shown[a - 1 : b], roles, a, f"[center_of_mass] hangs[{i}] needs them"
            )
        notes.append(f"centre of mass: {len(com.hangs)} hangs in {rows} rows")
    return notes
