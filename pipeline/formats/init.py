"""``dfpipe init FOLDER``: a commented trial.toml from the files a folder holds.

Finds, by name and header (never by guessing inside ``run``):

- tracks: a DLTdv ``xypts.csv`` (``pt1_cam1_X`` / ``NAME_cam1_U``), a DLTdv 8 sparse
  ``xypts.tsv``, an Argus ``-xypts.csv`` (``<track>_cam_<c>_x``), or DeepLabCut files (a CSV
  whose first cell is ``scorer``, or an ``.h5`` with ``DLC`` in its name), one per camera,
  ordered by name (``cam2`` before ``cam10``); the ``.csv`` of a video is taken over its
  ``.h5`` (no extra dependency) and over ``_filtered`` outputs;
- DLT coefficients: a headerless 11-row CSV (DLTdv / easyWand ``_dltCoefs.csv``, Argus
  ``-dlt-coefficients.csv``); a crop-offsets CSV (``cam1_x,cam1_y,…``);
- other DLTdv point files by name: ``wand``, ``axes``/``axis``, ``plumb``/``gravity``,
  ``background``, ``anatomy``, ``com``/``hang`` (written as comments: they need values init
  cannot know, such as the wand's length or the hang frames).

Cameras: their number from the DLT file, the xypts header or the DeepLabCut files; their
names from the DeepLabCut file names (what tells them apart), else ``cam1…``. Points named
as dfpipe writes them (``yframe1``…, ``LF_inner_LE``…, ``LF_span1``…) get their roles;
otherwise init lists the point names and says how to add the roles.

The text is validated (``parse_trial`` + ``validate_trial``) before it is written, so the
trial.toml init writes is one that ``dfpipe run`` accepts as it is; it is written
atomically and an existing trial.toml is kept unless ``force``.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from .. import pointfiles as pf
from ..config import STATIONS, WINGS, parse_trial
from ..errors import TrialError
from ..io import atomic_write
from . import argus, dlc, dltdv_tsv

__all__ = ["Found", "init_trial", "scan"]

_ROLES = {  # other DLTdv point files, by a word in their name
    "wand": ("wand",),
    "axes": ("axes", "axis"),
    "gravity": ("plumb", "gravity"),
    "background": ("background",),
    "anatomy": ("anatomy",),
    "com": ("com", "hang", "centre", "center"),
}
_MAX_DEPTH = 3


@dataclass
class Found:
    """What ``scan`` found (paths relative to the folder, as trial.toml writes them)."""

    tracks: str | None = None
    format: str | None = None
    dlc_files: list[str] = field(default_factory=list)
    n_cameras: int | None = None
    camera_names: list[str] = field(default_factory=list)
    point_names: tuple[str, ...] = ()
    dlt: str | None = None
    pixel_offsets: str | None = None
    others: dict[str, str] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)  # candidates not used, for comments


def _natural(s: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", s)]


def _files(folder: Path) -> list[Path]:
    out = []
    for p in folder.rglob("*"):
        rel = p.relative_to(folder)
        if len(rel.parts) > _MAX_DEPTH or rel.parts[0] == "dfpipe":
            continue
        if any(part.startswith(".") for part in rel.parts) or not p.is_file():
            continue
        out.append(p)
    return sorted(out, key=lambda p: _natural(p.relative_to(folder).as_posix()))


def _first_line(path: Path) -> list[str]:
    try:
        with open(path, encoding="utf-8-sig", errors="replace") as fh:
            line = fh.readline()
    except OSError:
        return []
    return [c.strip().strip('"') for c in line.rstrip("\r\n").split(",")]


def _kind(path: Path) -> str | None:
    """'dltdv' | 'argus' | 'dlc' | 'dltdv-tsv' | 'dlt' | 'offsets' | None."""
    name = path.name.lower()
    if name.endswith("xypts.tsv"):
        return "dltdv-tsv"
    if name.endswith((".h5", ".hdf5")):
        return "dlc" if "dlc" in name and not name.startswith("collecteddata") else None
    if not name.endswith(".csv"):
        return None
    cols = _first_line(path)
    if not cols or not cols[0]:
        return None
    if cols[0].lower() == "scorer":
        return None if name.startswith("collecteddata") else "dlc"
    if all(argus.HEADER_RE.match(c) for c in cols):
        return "argus"
    if all(pf._XY_RE.match(c) for c in cols):
        return "dltdv"
    if all(re.match(r"^cam\d+_[xy]$", c, re.IGNORECASE) for c in cols):
        return "offsets"
    try:
        pf.read_dlt(path)
        return "dlt"
    except TrialError:
        return None


def _role(rel: str) -> str | None:
    words = re.split(r"[^a-z]+", Path(rel).name.lower())
    for role, keys in _ROLES.items():
        if any(k in words for k in keys):
            return role
    return None


def _n_cams_in_header(path: Path, kind: str) -> int:
    pat = argus.HEADER_RE if kind == "argus" else pf._XY_RE
    return max(int(pat.match(c)["cam"]) for c in _first_line(path))


def _dlc_pick(files: list[Path]) -> tuple[list[Path], list[Path]]:
    """One file per video: the .csv over the .h5, the unfiltered over ``_filtered``."""
    by_video: dict[str, list[Path]] = {}
    for p in files:
        key = re.sub(r"_filtered$", "", p.stem)
        by_video.setdefault(key, []).append(p)
    chosen = []
    for group in by_video.values():
        group.sort(key=lambda p: ("_filtered" in p.stem, p.suffix.lower() != ".csv"))
        chosen.append(group[0])
    skipped = [p for p in files if p not in chosen]
    return sorted(chosen, key=lambda p: _natural(p.name)), skipped


def _camera_names(stems: list[str]) -> list[str]:
    """What tells DeepLabCut files apart (``cam1DLC_resnet…``, ``cam2DLC_…`` → cam1, cam2)."""
    if len(stems) < 2:
        return [f"cam{c + 1}" for c in range(len(stems))]
    pre = len(_common_prefix(stems))
    suf = len(_common_prefix([s[::-1] for s in stems]))
    mids = [s[pre : len(s) - suf] if len(s) - suf > pre else "" for s in stems]
    if pre and all(mids) and stems[0][pre - 1].isalpha() and all(m.isdigit() for m in mids):
        # "cam" + "1" …: keep the word the numbers belong to
        word = re.search(r"[A-Za-z]+$", stems[0][:pre])
        mids = [(word[0] if word else "cam") + m for m in mids]
    ok = all(re.fullmatch(r"[A-Za-z0-9_\-]+", m) for m in mids) and len(set(mids)) == len(mids)
    return mids if ok else [f"cam{c + 1}" for c in range(len(stems))]


def _common_prefix(strs: list[str]) -> str:
    first, last = min(strs), max(strs)
    n = 0
    while n < min(len(first), len(last)) and first[n] == last[n]:
        n += 1
    return first[:n]


def scan(folder: Path) -> Found:
    """Classify the files of ``folder`` (module docstring); TrialError if no tracks."""
    f = Found()
    kinds: dict[str, list[Path]] = {}
    for p in _files(folder):
        k = _kind(p)
        if k is not None:
            kinds.setdefault(k, []).append(p)
    rel = lambda p: p.relative_to(folder).as_posix()  # noqa: E731
    points = [p for k in ("dltdv", "argus", "dltdv-tsv") for p in kinds.get(k, [])]
    tracks = []
    for p in points:
        role = _role(rel(p))
        if role is None:
            tracks.append(p)
        elif role not in f.others and p.suffix.lower() == ".csv" and _kind(p) == "dltdv":
            f.others[role] = rel(p)
    dlts = kinds.get("dlt", [])
    if dlts:
        f.dlt = rel(dlts[0])
        f.skipped += [rel(p) for p in dlts[1:]]
        f.n_cameras = len(pf.read_dlt(dlts[0]))
    if kinds.get("offsets"):
        f.pixel_offsets = rel(kinds["offsets"][0])
    if kinds.get("dlc"):
        chosen, skipped = _dlc_pick(kinds["dlc"])
        f.format, f.dlc_files = "dlc", [rel(p) for p in chosen]
        f.skipped += [rel(p) for p in skipped + tracks]
        f.camera_names = _camera_names([p.stem for p in chosen])
        f.point_names = dlc.read_header(chosen[0])
        f.n_cameras = f.n_cameras or len(chosen)
        return f
    if not tracks:
        raise TrialError(
            folder,
            None,
            "no tracks found: expected a DLTdv xypts .csv/.tsv, an Argus -xypts.csv or "
            "DeepLabCut .csv/.h5 files (wand, axes, plumb, anatomy and com files are not tracks)",
        )
    # several candidates: the largest file (a flight has more rows than a calibration)
    tracks.sort(key=lambda p: -p.stat().st_size)
    best = tracks[0]
    f.skipped += [rel(p) for p in tracks[1:]]
    f.tracks, f.format = rel(best), _kind(best)
    if f.format != "dltdv-tsv":
        f.n_cameras = f.n_cameras or _n_cams_in_header(best, f.format)
    if f.n_cameras is None:
        raise TrialError(
            best, None, "the number of cameras is not in a sparse .tsv: add the DLT coefficients"
        )
    if f.format == "argus":
        f.point_names = argus.read(best, f.n_cameras).names
    elif f.format == "dltdv":
        f.point_names = pf.read_xypts_header(best, f.n_cameras)
    else:
        f.point_names = dltdv_tsv.read(best, f.n_cameras).names
    f.camera_names = [f"cam{c + 1}" for c in range(f.n_cameras)]
    return f


def _s(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _roles(names: tuple[str, ...]) -> tuple[list[int], dict[str, dict[str, list[int]]]]:
    """Roles from dfpipe's own point names: y-frame and wing markers (1-based numbers)."""
    pos = {n: i + 1 for i, n in enumerate(names)}
    yframe = [pos[f"yframe{i}"] for i in (1, 2, 3)] if all(
        f"yframe{i}" in pos for i in (1, 2, 3)
    ) else []  # fmt: skip
    wings: dict[str, dict[str, list[int]]] = {}
    for w in WINGS:
        if f"{w}_span1" in pos and f"{w}_span2" in pos:
            wings[w] = {"span": [pos[f"{w}_span1"], pos[f"{w}_span2"]]}
            continue
        st = {
            s: [pos[f"{w}_{s}_{r}"] for r in ("LE", "C", "TE")]
            for s in STATIONS
            if all(f"{w}_{s}_{r}" in pos for r in ("LE", "C", "TE"))
        }
        if st:
            wings[w] = st
    return yframe, wings


def render(f: Found, *, name: str, fps: float | None) -> tuple[str, list[str]]:
    """The trial.toml text for ``f`` and the advice to print."""
    advice: list[str] = []
    L = ["# trial.toml written by `dfpipe init` from the files of this folder; edit freely.", ""]
    L += ["[trial]", f"name = {_s(name)}"]
    if fps is None:
        L.append("fps = 1  # UNKNOWN: set the cameras' frame rate (frames per second)")
        advice.append("set [trial] fps to the cameras' frame rate (written as 1: times are frames)")
    else:
        L.append(f"fps = {fps:g}")
    L += ['units = "mm"  # the unit of the calibration (and of every length); or "m"', ""]
    origin = "top-left" if f.format in ("dlc", "dltdv-tsv") else "bottom-left"
    why = {
        "dlc": "DeepLabCut's pixels are top-left; the DLT must be in the same origin",
        "dltdv-tsv": "DLTdv 8 digitises top-left",
        "argus": "Argus's pixels are bottom-left",
        "dltdv": 'DLTdv 5–7 are bottom-left, DLTdv 8 top-left: check, "top-left" if DLTdv 8',
    }[f.format]
    L += [
        "[cameras]",
        f"names = [{', '.join(_s(n) for n in f.camera_names)}]  # in the files' camera order",
        f"origin = {_s(origin)}  # {why}",
        "# image_size = [[width, height], …]  # px per camera; needed for a wand calibration",
        "",
        "[calibration]",
    ]
    if f.dlt is not None:
        L.append(f"dlt = {_s(f.dlt)}")
    else:
        L.append('# dlt = "…_dltCoefs.csv"   # or wand + wand_length, or control')
        advice.append("no DLT coefficient file found: add [calibration] (dlt, wand or control)")
    for role in ("wand", "axes", "gravity", "background"):
        if role in f.others:
            L.append(f"# {role} = {_s(f.others[role])}  # found; a wand also needs wand_length")
    L += ["", "[tracks]", f"format = {_s(f.format)}"]
    if f.format == "dlc":
        L.append(f"files = [{', '.join(_s(x) for x in f.dlc_files)}]  # one per camera, in order")
        L.append("likelihood_min = 0.9  # predictions below it are missing")
    else:
        L.append(f"file = {_s(f.tracks)}")
    if f.pixel_offsets:
        L.append(f"pixel_offsets = {_s(f.pixel_offsets)}  # crop corners per row, cam1_x,cam1_y,…")
    L.append("# frame_offsets = [0, 0, …]  # per camera, if they did not start together")
    for s in f.skipped:
        L.append(f"# not used: {s}")
    L += ["", "# Points in the tracks (number = name):"]
    L += [f"#   {i + 1} = {n}" for i, n in enumerate(f.point_names)]
    yframe, wings = _roles(f.point_names)
    if yframe:
        L += ["", "[markers]", f"yframe = {yframe}"]
    else:
        L += ["", "# [markers]", "# yframe = [1, 2, 3]  # the three y-frame points"]
        advice.append(
            "no y-frame or wing roles known: add [markers] yframe = [a, b, c] and [wings.LF] "
            "inner/mid/outer = [LE, C, TE] (or span = [inner, outer]) with the point numbers "
            "listed in trial.toml, plus [anatomy] and [center_of_mass] for the body stage; "
            "until then dfpipe run stops after triangulation"
        )
    for w, st in wings.items():
        L += ["", f"[wings.{w}]"] + [f"{k} = {v}" for k, v in st.items()]
    for role, key in (("anatomy", "anatomy"), ("com", "center_of_mass")):
        if role in f.others:
            L += ["", f"# [{key}]  # found {f.others[role]}: needs its point numbers"
                  + (" and hangs" if role == "com" else "")]  # fmt: skip
            L.append(f"# file = {_s(f.others[role])}")
    return "\n".join(L) + "\n", advice


def init_trial(
    folder: str | Path, *, force: bool = False, fps: float | None = None
) -> tuple[Path, list[str], list[str]]:
    """Write ``folder/trial.toml`` from its files → (path, validation notes, advice).

    Validated before it is written (nothing is written when it would not validate).
    """
    from ..validate import validate_trial
    from .cache import parse_once

    root = Path(folder).resolve()
    if not root.is_dir():
        raise TrialError(root, None, "not a folder")
    target = root / "trial.toml"
    if target.exists() and not force:
        raise TrialError(target, None, "exists; dfpipe init keeps it (--force to overwrite)")
    found = scan(root)
    text, advice = render(found, name=root.name, fps=fps)
    with parse_once():
        cfg = parse_trial(tomllib.loads(text), root, target, default_name=root.name)
        notes = validate_trial(cfg)
    with atomic_write(target) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return target, notes, advice
