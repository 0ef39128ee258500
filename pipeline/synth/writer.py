"""Put a ``SynthTrial`` on disk: the trial folder and, beside it, its truth.

    OUT/            trial.toml, tracks_xypts.csv (or tracks_xyz.csv), anatomy_*, com_*,
                    calibration/{wand,axes,plumb}_xypts.csv (or calibration/dlt_coefs.csv)
    OUT-truth/      points3d, body, hinges, stroke_planes, wings, cameras, wand (.parquet),
                    dlt_coefs.csv (the true DLT, trial's origin), truth.json

The truth is never inside the trial. Both folders are built under temporary names beside
their targets and renamed into place, so a failed write leaves nothing half-made.
Point files go through ``pointfiles``; Parquet and JSON through ``io``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..io import write_json, write_table
from ..pointfiles import write_dlt, write_xypts, write_xyz
from .generate import SynthTrial
from .wings import WINGS, spec_stroke_planes

__all__ = ["dumps_toml", "trial_toml", "write_trial"]

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


# -- a small TOML emitter (the standard library reads TOML but does not write it) ----------
def _toml_key(k: str) -> str:
    return k if _BARE_KEY.match(k) else json.dumps(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        if not math.isfinite(v):
            raise ValueError(f"TOML value must be finite, got {v!r}")
        return repr(float(v))
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # JSON string escapes are valid TOML
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"no TOML form for {type(v).__name__}: {v!r}")


def dumps_toml(doc: dict[str, dict], header: str = "") -> str:
    """TOML text of a document whose top-level values are tables (dicts).

    Inside a table, dict values become sub-tables ([a.b]) and everything else key = value
    (lists of dicts as inline tables). Key order is kept.
    """
    lines = [f"# {line}" for line in header.splitlines()]

    def table(path: list[str], tab: dict) -> None:
        scalars = {k: v for k, v in tab.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in tab.items() if isinstance(v, dict)}
        if scalars or not subs:
            lines.append("")
            lines.append("[" + ".".join(_toml_key(k) for k in path) + "]")
            lines.extend(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in scalars.items())
        for k, v in subs.items():
            table([*path, k], v)

    for key, tab in doc.items():
        if not isinstance(tab, dict):
            raise TypeError(f"top-level TOML value {key!r} must be a table")
        table([key], tab)
    return "\n".join(lines).lstrip("\n") + "\n"


# -- the trial ------------------------------------------------------------------------------
def _files(s: SynthTrial) -> dict[str, str]:
    if s.preset.is_2d:
        f = {"tracks": "tracks_xypts.csv", "anatomy": "anatomy_xypts.csv", "com": "com_xypts.csv"}
        if s.preset.calibration == "wand":
            f.update(
                wand="calibration/wand_xypts.csv",
                axes="calibration/axes_xypts.csv",
                gravity="calibration/plumb_xypts.csv",
            )
        else:
            f["dlt"] = "calibration/dlt_coefs.csv"
        return f
    return {"tracks": "tracks_xyz.csv", "anatomy": "anatomy_xyz.csv", "com": "com_xyz.csv"}


def trial_toml(s: SynthTrial) -> dict[str, dict]:
    """The trial.toml document (trial-format.md) of a synthetic trial."""
    p, f = s.preset, _files(s)
    file_key = "file" if p.is_2d else "file3d"
    doc: dict[str, dict] = {
        "trial": {
            "name": s.name,
            "fps": p.fps,
            "first_frame": p.first_frame,
            "wingbeat_hz": p.wingbeat_hz,
            "units": "mm",
        }
    }
    if p.is_2d:
        doc["cameras"] = {
            "names": [c.name for c in s.cameras],
            "origin": p.origin,
            "image_size": [[c.width, c.height] for c in s.cameras],
        }
        if p.calibration == "wand":
            doc["calibration"] = {
                "wand": f["wand"],
                "wand_length": p.wand_length,
                "axes": f["axes"],
                "gravity": f["gravity"],
                "distortion": "radial2" if p.distortion_k1 != 0 else "none",
            }
        else:
            doc["calibration"] = {"dlt": f["dlt"]}
    doc["tracks"] = {file_key: f["tracks"]}
    doc["markers"] = {"yframe": [1, 2, 3]}
    doc["wings"] = {w: dict(s.wing_points[w]) for w in WINGS}
    doc["anatomy"] = {
        file_key: f["anatomy"],
        "yframe": [1, 2, 3],
        "front_left": 4,
        "front_right": 5,
        "rear": 6,
    }
    doc["center_of_mass"] = {
        file_key: f["com"],
        "yframe": [1, 2, 3],
        "hangs": [{"frames": h["frames"], "hang_from": h["hang_from"]} for h in s.hangs],
    }
    doc["smoothing"] = {"body_window": 0.8, "wing_window": 0.4}
    return doc


def _write_trial_files(s: SynthTrial, root: Path, decimals: int | None) -> None:
    f = _files(s)
    header = (
        f"Synthetic trial made by dfpipe synth: preset {s.preset.name}, seed {s.seed}.\n"
        "Its ground truth is in the sibling folder ending in -truth."
    )
    (root / "trial.toml").write_text(dumps_toml(trial_toml(s), header))
    if s.preset.is_2d:
        write_xypts(root / f["tracks"], s.tracks.data, decimals=decimals)
        write_xypts(root / f["anatomy"], s.anatomy.data, decimals=decimals)
        write_xypts(root / f["com"], s.com.data, decimals=decimals)
        if s.preset.calibration == "wand":
            write_xypts(root / f["wand"], s.wand.data, decimals=decimals)
            write_xypts(root / f["axes"], s.axes.data, decimals=decimals)
            write_xypts(root / f["gravity"], s.plumb.data, decimals=decimals)
        else:
            write_dlt(root / f["dlt"], s.dlt)
    else:
        write_xyz(root / f["tracks"], s.tracks.data, decimals=decimals)
        write_xyz(root / f["anatomy"], s.anatomy.data, decimals=decimals)
        write_xyz(root / f["com"], s.com.data, decimals=decimals)


# -- the truth ------------------------------------------------------------------------------
_XYZ = ("x", "y", "z")
_YPR = ("yaw", "pitch", "roll")
_WING_ANGLES = ("stroke", "deviation", "pitch")


def _frame_cols(s: SynthTrial) -> dict[str, np.ndarray]:
    return {"trial": np.full(s.n_frames, s.name), "frame": s.frames, "time_s": s.time_s}


def _points3d_table(s: SynthTrial) -> pd.DataFrame:
    """frame × marker: true lab positions, and how many cameras the trial gives them."""
    F, M = s.n_frames, len(s.marker_names)
    df = pd.DataFrame(
        {
            "trial": s.name,
            "frame": np.repeat(s.frames, M),
            "time_s": np.repeat(s.time_s, M),
            "point": np.tile(np.arange(1, M + 1), F),
            "name": np.tile(np.array(s.marker_names, dtype=object), F),
            **{ax: s.tracks.xyz[..., i].ravel() for i, ax in enumerate(_XYZ)},
        }
    )
    seen = s.tracks.seen
    if s.preset.is_2d:
        df["n_cams"] = seen.sum(axis=-1).ravel()
        df["seen"] = df["n_cams"] >= 2
    else:
        df["seen"] = seen.ravel()
    return df


def _body_table(s: SynthTrial) -> pd.DataFrame:
    b = s.body
    deg = np.degrees(b.euler)
    # The continuous angles are on the mirrored branch where cos θ < 0.
    branch = np.where(np.cos(b.euler[:, 1]) >= 0, "natural", "mirrored")
    return pd.DataFrame(
        {
            **_frame_cols(s),
            **{f"com_{ax}": b.com[:, i] for i, ax in enumerate(_XYZ)},
            **{f"com_v{ax}": b.com_vel[:, i] for i, ax in enumerate(_XYZ)},
            **{f"com_a{ax}": b.com_acc[:, i] for i, ax in enumerate(_XYZ)},
            "yaw_deg": deg[:, 0],
            "pitch_deg": deg[:, 1],
            "roll_deg": deg[:, 2],
            "euler_branch": branch,
            **{f"q{c}": b.quat[:, i] for i, c in enumerate("wxyz")},
            **{f"omega_{ax}": b.omega[:, i] for i, ax in enumerate(_XYZ)},
            **{f"alpha_{ax}": b.alpha[:, i] for i, ax in enumerate(_XYZ)},
            **{f"r{i + 1}{j + 1}": b.R_LB[:, i, j] for i in range(3) for j in range(3)},
            **{f"{a}_rate": np.degrees(b.euler_rate[:, i]) for i, a in enumerate(_YPR)},
        }
    )


def _wings_table(s: SynthTrial, angles: dict[str, tuple[np.ndarray, np.ndarray]]) -> pd.DataFrame:
    """frame × wing × station; a rigid wing has the same angles at every station.

    angles: per wing (angles, rates), rad and rad/s, against the spec's stroke plane."""
    stations = ("inner", "mid", "outer") if s.preset.is_2d else ("span",)
    parts = []
    for w in WINGS:
        a, r = np.degrees(angles[w][0]), np.degrees(angles[w][1])
        cols = {f"{n}_deg": a[:, i] for i, n in enumerate(_WING_ANGLES)}
        cols |= {f"{n}_rate": r[:, i] for i, n in enumerate(_WING_ANGLES)}
        parts += [
            pd.DataFrame({**_frame_cols(s), "wing": w, "station": st, **cols}) for st in stations
        ]
    return pd.concat(parts, ignore_index=True).sort_values(
        ["frame", "wing", "station"], kind="stable", ignore_index=True
    )


def _cameras_table(s: SynthTrial) -> pd.DataFrame:
    """camera: the DLT as written (trial's origin) and the pinhole (top-left pixels)."""
    origin = s.preset.origin
    rows = []
    for c, L in zip(s.cameras, s.dlt, strict=True):
        row: dict[str, Any] = {"trial": s.name, "camera": c.name}
        row |= {f"L{i + 1}": float(v) for i, v in enumerate(L)}
        row |= {"fx": c.K[0, 0], "fy": c.K[1, 1], "cx": c.K[0, 2], "cy": c.K[1, 2]}
        row |= {"k1": c.k1, "k2": 0.0}
        row |= {f"r{i + 1}{j + 1}": c.R[i, j] for i in range(3) for j in range(3)}
        row |= dict(zip(("tx", "ty", "tz"), c.t.tolist(), strict=True))
        row |= dict(zip(("centre_x", "centre_y", "centre_z"), c.centre.tolist(), strict=True))
        row |= {"width": c.width, "height": c.height, "origin": origin}
        row["cy_trial"] = c.principal(origin)[1]  # cy in the trial's origin (distortion)
        rows.append(row)
    return pd.DataFrame(rows)


def _wand_table(s: SynthTrial) -> pd.DataFrame:
    """wand frame × end: true positions, which cameras see the end, planted outliers."""
    N = len(s.wand.xyz)
    seen = s.wand.seen  # (N, 2, C)
    df = pd.DataFrame(
        {
            "trial": s.name,
            "frame": np.repeat(np.arange(1, N + 1), 2),
            "end": np.tile([1, 2], N),
            **{ax: s.wand.xyz[..., i].ravel() for i, ax in enumerate(_XYZ)},
            **{f"seen_{c.name}": seen[..., j].ravel() for j, c in enumerate(s.cameras)},
            "n_cams": seen.sum(axis=-1).ravel(),
            "outlier_cam": 0,
        }
    )
    for o in s.wand_outliers:
        df.loc[2 * (o["frame"] - 1) + (o["end"] - 1), "outlier_cam"] = o["camera"]
    return df


_UNITS = (
    {"time_s": "s", "x": "mm", "y": "mm", "z": "mm"}
    | {f"{a}_deg": "deg" for a in (*_YPR, *_WING_ANGLES, "gamma", "beta", "eta")}
    | {f"{a}_rate": "deg/s" for a in (*_YPR, *_WING_ANGLES)}
    | {f"com_{a}": "mm" for a in _XYZ}
    | {f"com_v{a}": "mm/s" for a in _XYZ}
    | {f"com_a{a}": "mm/s^2" for a in _XYZ}
    | {f"omega_{a}": "rad/s" for a in _XYZ}
    | {f"alpha_{a}": "rad/s^2" for a in _XYZ}
    | {k: "px" for k in ("fx", "fy", "cx", "cy", "cy_trial", "width", "height")}
    | {k: "mm" for k in ("tx", "ty", "tz", "centre_x", "centre_y", "centre_z")}
)


def truth_tables(s: SynthTrial) -> dict[str, pd.DataFrame]:
    """The truth tables by file name, with dfpipe's output column names where they exist."""
    p = s.preset
    hinges = [
        {"trial": s.name, "wing": w, **dict(zip(_XYZ, s.wings[w].hinge.tolist(), strict=True))}
        for w in WINGS
    ]
    # The planes as conventions.md defines them (the least-squares minimum over the true
    # wing frames), not the preset's: see ``spec_stroke_planes``; truth.json keeps both.
    spec_planes, spec_angles = spec_stroke_planes(s.wings, p)
    planes = [
        {
            "trial": s.name,
            "pair": pair,
            **dict(
                zip(("gamma_deg", "beta_deg", "eta_deg"), np.degrees(gbe).tolist(), strict=True)
            ),
        }
        for pair, gbe in spec_planes.items()
    ]
    out = {
        "points3d": _points3d_table(s),
        "body": _body_table(s),
        "hinges": pd.DataFrame(hinges),
        "stroke_planes": pd.DataFrame(planes),
        "wings": _wings_table(s, spec_angles),
    }
    if p.is_2d:
        out["cameras"] = _cameras_table(s)
    if s.wand is not None:
        out["wand"] = _wand_table(s)
    return out


def _vec(a: np.ndarray) -> list:
    return np.asarray(a, dtype=float).tolist()


def truth_json(s: SynthTrial) -> dict[str, Any]:
    """Everything a test needs that is not a table (lengths mm, angles deg, body coords)."""
    p = s.preset
    Y = np.asarray(p.body.yframe)
    # The y-frame's own frame (conventions.md): origin point 1, x to point 2, z normal.
    x = (Y[1] - Y[0]) / np.linalg.norm(Y[1] - Y[0])
    z = np.cross(Y[1] - Y[0], Y[2] - Y[0])
    z /= np.linalg.norm(z)
    R_BY = np.column_stack([x, np.cross(z, x), z])
    doc: dict[str, Any] = {
        "preset": p.name,
        "seed": s.seed,
        "name": s.name,
        "fps": p.fps,
        "first_frame": p.first_frame,
        "n_frames": s.n_frames,
        "time": "time_s = (frame - first_frame) / fps",
        "units": "mm",
        "noise_px": p.noise_px if p.is_2d else None,
        "noise_mm": p.noise_mm if not p.is_2d else None,
        "occlusion": p.occlusion,
        "wingbeat_hz": p.wingbeat_hz,
        "motion": p.motion,
        "deviation_deg": p.deviation_deg,
        "pitch_asymmetry_deg": p.pitch_asymmetry_deg,
        "origin": p.origin if p.is_2d else None,
        "distortion_k1": p.distortion_k1 if p.is_2d else None,
        "calibration": p.calibration if p.is_2d else None,
        "wand_length": p.wand_length if s.wand is not None else None,
        "marker_names": list(s.marker_names),
        "wing_points": s.wing_points,
        "body_frame": {
            "yframe": _vec(Y),
            "FL": _vec(p.body.front_left),
            "FR": _vec(p.body.front_right),
            "R": _vec(p.body.rear),
            "com": [0.0, 0.0, 0.0],
            "hinges": {w: _vec(s.wings[w].hinge) for w in WINGS},
            "thorax_lwh": list(p.body.thorax),
            "abdomen_length": p.body.abdomen,
            "head_diameter": p.body.head,
        },
        "com_in_yframe": _vec(R_BY.T @ (0.0 - Y[0])),
        "yframe_frame_in_body": {"origin": _vec(Y[0]), "R_BY": _vec(R_BY)},
        "wing_pairs": {
            "fore": _dataclass_dict(p.fore),
            "hind": _dataclass_dict(p.hind),
        },
        "stroke_planes": (
            "wing_pairs holds the planes the generator flaps about; stroke_planes.parquet "
            "and wings.parquet hold the least-squares planes of conventions.md (the minimum "
            "of the squared deviation over the true wing frames) and the angles against them"
        ),
        "gravity": [0.0, 0.0, -1.0],
        "lab_frame": "defined exactly by the axis points (origin, +x, +y); +z against gravity",
        "anatomy": {
            "R_LB": _vec(s.anatomy_pose["R_LB"]),
            "com": _vec(s.anatomy_pose["com"]),
            "points": _vec(s.anatomy.xyz[0]),
            "point_names": ["yframe1", "yframe2", "yframe3", "FL", "FR", "R"],
        },
        "hangs": [
            {
                "hang_from": h["hang_from"],
                "frames": h["frames"],
                "R_LB": _vec(h["R_LB"]),
                "com": _vec(h["com"]),
                "vertex": _vec(h["vertex"]),
                "points": _vec(s.com.xyz[h["frames"][0] - 1]),
            }
            for h in s.hangs
        ],
        "params": s.params,
    }
    if p.pitch_asymmetry_spread_deg or p.roll_rate_per_asymmetry:
        # Only when used, so that the files of existing trials stay as they were.
        doc["pitch_asymmetry_spread_deg"] = p.pitch_asymmetry_spread_deg
        doc["roll_rate_per_asymmetry"] = p.roll_rate_per_asymmetry
        doc["roll_rate_from_asymmetry_rad_s"] = p.roll_rate_per_asymmetry * p.pitch_asymmetry_deg
    if p.is_2d:
        doc["axis_points"] = _vec(s.axes.xyz[0])
        doc["plumb"] = _vec(s.plumb.xyz[0])
        doc["wand_outliers"] = s.wand_outliers
        doc["cameras"] = [c.name for c in s.cameras]
    return doc


def _dataclass_dict(obj: Any) -> dict[str, Any]:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(obj).items()}


def _write_truth(s: SynthTrial, root: Path) -> None:
    params = {"preset": s.preset.name, "seed": s.seed}
    for name, df in truth_tables(s).items():
        units = {k: v for k, v in _UNITS.items() if k in df.columns}
        write_table(root / f"{name}.parquet", df, units=units, stage="synth-truth", params=params)
    if s.preset.is_2d:
        write_dlt(root / "dlt_coefs.csv", s.dlt)
    write_json(root / "truth.json", truth_json(s))


# -- the boundary ---------------------------------------------------------------------------
def _replaceable(path: Path, marker: str) -> None:
    """An existing folder may be replaced only when empty or made by write_trial before."""
    foreign = path.is_dir() and any(path.iterdir()) and not (path / marker).exists()
    if path.exists() and (not path.is_dir() or foreign):
        raise FileExistsError(
            f"{path}: exists and is not a synthetic trial folder (no {marker}); not replacing it"
        )


def write_trial(
    synth: SynthTrial, out_dir: str | Path, *, decimals: int | None = None
) -> tuple[Path, Path]:
    """Write the trial to ``out_dir`` and its truth to the sibling ``f"{out_dir}-truth"``.

    Existing folders of those names are replaced when they are empty or hold an earlier
    synthetic trial (trial.toml / truth.json); anything else raises FileExistsError.
    decimals: digits after the point in the point files (None = full round-trip precision,
    which keeps noise-free data exact; 4 is plenty for pixels and keeps files small).
    Returns (trial_dir, truth_dir).
    """
    trial_dir = Path(out_dir)
    truth_dir = trial_dir.with_name(trial_dir.name + "-truth")
    _replaceable(trial_dir, "trial.toml")
    _replaceable(truth_dir, "truth.json")
    trial_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp_trial = Path(tempfile.mkdtemp(prefix=f".{trial_dir.name}.", dir=trial_dir.parent))
    tmp_truth = Path(tempfile.mkdtemp(prefix=f".{truth_dir.name}.", dir=trial_dir.parent))
    try:
        for tmp in (tmp_trial, tmp_truth):
            tmp.chmod(0o755)  # mkdtemp makes private folders; these are ordinary ones
        _write_trial_files(synth, tmp_trial, decimals)
        _write_truth(synth, tmp_truth)
        for f in (*tmp_trial.rglob("*"), *tmp_truth.rglob("*")):
            if f.is_file():
                f.chmod(0o644)  # the atomic writers' temporary files are private (0600)
        for tmp, final in ((tmp_trial, trial_dir), (tmp_truth, truth_dir)):
            if final.exists():
                shutil.rmtree(final)
            tmp.rename(final)
    finally:
        for tmp in (tmp_trial, tmp_truth):
            if tmp.exists():
                shutil.rmtree(tmp)
    return trial_dir, truth_dir
