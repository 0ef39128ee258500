"""Test-side writers of other tools' files, from their documented layouts (not dfpipe's).

DLTdv 8's sparseSave: a title line, "rows cols nnz", then "row col value" per non-zero cell
in MATLAB's column-major find() order (6 decimals), and <prefix>pointNames.tsv beside it;
Argus Clicker: columns <track>_cam_<c>_x/_y sorted by name, NaN for missing; DeepLabCut:
scorer/bodyparts/coords header rows, top-left pixels, a likelihood per prediction (the
unseen ones placed far away with a low likelihood, as a tracker reports them).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from dfpipe.calibration.dlt import flip_v, project
from dfpipe.pipeline.cli import main
from dfpipe.pipeline.synth import make_trial

W = H = 1024
FAR = (-400.0, 1900.0)  # unsure DeepLabCut predictions: within ±1 image, far from any marker


def make_flight(seed: int = 3, n_frames: int = 40):
    """(names, L (C, 11) bottom-left, uv (F, P, C, 2) bottom-left px with NaN, xyz truth)."""
    s = make_trial("small-arena", seed=seed, n_frames=n_frames)
    assert s.preset.origin == "bottom-left"
    uv = project(s.dlt, s.tracks.xyz)  # (F, P, C, 2), noise-free, through the true DLT
    uv = np.where(s.tracks.seen[..., None], uv, np.nan)
    return list(s.marker_names), s.dlt, uv, s.tracks.xyz


def to_top(uv):
    """Bottom-left → top-left pixels (v = H − v)."""
    out = uv.copy()
    out[..., 1] = H - out[..., 1]
    return out


def flip_dlt(L):
    """A bottom-left DLT → the same cameras in top-left pixels."""
    return flip_v(L, H)


def _num(x: float) -> str:
    return "NaN" if x != x else repr(float(x))


def write_dltdv_csv(path, uv, names=None):
    F, P, C, _ = uv.shape
    names = names or [f"pt{p + 1}" for p in range(P)]
    head = [f"{names[p]}_cam{c + 1}_{a}" for p in range(P) for c in range(C) for a in "XY"]
    rows = [",".join(_num(v) for v in row) for row in uv.reshape(F, -1)]
    path.write_text("\n".join([",".join(head), *rows]) + "\n")


def write_dltdv_tsv(path, uv, names):
    F, _P, _C, _ = uv.shape
    full = np.nan_to_num(uv.reshape(F, -1), nan=0.0)
    cols, rows = np.nonzero(full.T)  # column-major order, as MATLAB's find()
    lines = ["Sparse format camera coordinates file", f"{F}\t{full.shape[1]}\t{len(rows)}"]
    lines += [f"{r + 1}\t{c + 1}\t{full[r, c]:.6f}" for r, c in zip(rows, cols, strict=True)]
    path.write_text("\n".join(lines) + "\n")
    prefix = path.name[: -len("xypts.tsv")]
    (path.parent / f"{prefix}pointNames.tsv").write_text(
        "PointNames_to_go_with_DLTdv8a_sparsesave_arrays\n" + "\n".join(names) + "\n"
    )


def write_argus(path, uv, tracks):
    _F, P, C, _ = uv.shape
    cols = {
        f"{tracks[p]}_cam_{c + 1}_{a}": uv[:, p, c, i]
        for p in range(P)
        for c in range(C)
        for i, a in enumerate("xy")
    }
    pd.DataFrame({k: cols[k] for k in sorted(cols)}).to_csv(path, index=False, na_rep="NaN")


def dlc_frame(uv_top, bodyparts, rng, scorer="DLC_resnet50_flightJan1shuffle1_100000"):
    """One camera's DeepLabCut table: uv_top (F, P, 2) top-left px, NaN = not seen (such
    predictions are placed far away with a low likelihood, as a tracker would)."""
    F, P, _ = uv_top.shape
    seen = np.isfinite(uv_top).all(axis=-1)
    xy = np.where(seen[..., None], uv_top, np.array(FAR))
    lik = np.where(seen, rng.uniform(0.95, 1.0, (F, P)), rng.uniform(0.0, 0.5, (F, P)))
    cols = pd.MultiIndex.from_product(
        [[scorer], bodyparts, ["x", "y", "likelihood"]], names=["scorer", "bodyparts", "coords"]
    )
    return pd.DataFrame(np.concatenate([xy, lik[..., None]], axis=-1).reshape(F, -1), columns=cols)


def write_dlc(folder, uv_top, bodyparts, rng, ext="csv"):
    """One DeepLabCut file per camera from uv_top (F, P, C, 2) → the file names."""
    files = []
    for c in range(uv_top.shape[2]):
        df = dlc_frame(uv_top[:, :, c], bodyparts, rng)
        name = f"cam{c + 1}DLC_resnet50_flight.{ext}"
        if ext == "csv":
            df.to_csv(folder / name)
        else:
            df.to_hdf(folder / name, key="df_with_missing", mode="w")
        files.append(name)
    return files


def write_dlt(path, L):
    path.write_text("\n".join(",".join(repr(float(x)) for x in row) for row in L.T) + "\n")


def trial(folder, tracks_toml, *, origin="bottom-left", L=None):
    (folder / "trial.toml").write_text(
        f"""[trial]
fps = 1000

[cameras]
names = ["cam1", "cam2", "cam3"]
origin = "{origin}"
image_size = [[{W}, {H}], [{W}, {H}], [{W}, {H}]]

[calibration]
dlt = "dlt_coefs.csv"

[tracks]
{tracks_toml}
"""
    )
    write_dlt(folder / "dlt_coefs.csv", L)


def run(folder) -> np.ndarray:
    assert main(["run", str(folder), "--quiet"]) == 0
    pts = pd.read_parquet(folder / "dfpipe" / "points3d.parquet")
    F, P = pts["frame"].nunique(), pts["point"].nunique()
    return pts[["x", "y", "z"]].to_numpy().reshape(F, P, 3)
