"""trial.toml → one frozen, validated ``TrialConfig`` (trial-format.md is the contract).

Every key is checked once, here: unknown keys, missing required ones, wrong types, paths
that leave the trial folder, a point number given two roles (in the tracks, the anatomy file
or the centre-of-mass file) and keys that contradict each other raise ``TrialError`` naming
trial.toml and the key (or, for text that is not UTF-8 or not TOML, the line). Nothing here
reads the data files; ``validate.py`` checks those against the config.
"""

from __future__ import annotations

import codecs
import difflib
import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import TrialError
from .fsguard import read_input

__all__ = [
    "BODY_METHODS",
    "ORIGINS",
    "STATIONS",
    "TRACK_FORMATS",
    "WINGS",
    "AnatomyConfig",
    "CalibrationConfig",
    "CamerasConfig",
    "ComConfig",
    "Hang",
    "TrackSource",
    "TrialConfig",
    "WingConfig",
    "load_trial",
]

ORIGINS = ("bottom-left", "top-left")
WINGS = ("LF", "RF", "LH", "RH")
STATIONS = ("inner", "mid", "outer")
UNITS = ("mm", "m")
DISTORTIONS = ("none", "radial2")
TRACK_FORMATS = ("dltdv", "dltdv-tsv", "argus", "dlc")
#: [smoothing] body_method: dfpipe's wingbeat-aware smoother, or the thesis's LOWESS.
BODY_METHODS = ("wingbeat", "lowess")

# Physical ranges of trial.toml's numbers (inclusive). Far wider than any real recording, so
# they only catch typos, overflows and sentinels (inf, 1e300), which would otherwise fail
# deep inside a stage or give useless output; each is named in the README.
FPS_RANGE = (1.0, 1e7)  # frames per second: a webcam to the fastest high-speed cameras
WINGBEAT_RANGE = (0.1, 5000.0)  # Hz, and below the Nyquist frequency fps / 2
WINDOW_RANGE = (1e-3, 100.0)  # smoothing windows, in wingbeats
FRAME_LIMIT = 10**15  # |first_frame|: frame numbers stay exact as float64, far from int64's end
IMAGE_SIDE_RANGE = (1, 100_000)  # px per side
FOCAL_RANGE = (1.0, 1e6)  # px
OUTLIER_RANGE = (1e-3, 1e6)  # px
WAND_RANGE_MM = (1.0, 10_000.0)  # a wand of 1 mm to 10 m
COM_LIMIT_MM = 1000.0  # com_in_yframe: within 1 m of the y-frame's origin
_MM_PER_UNIT = {"mm": 1.0, "m": 1000.0}


@dataclass(frozen=True)
class CamerasConfig:
    names: tuple[str, ...]
    origin: str = "bottom-left"
    image_size: tuple[tuple[int, int], ...] | None = None  # (width, height) per camera, px

    @property
    def n(self) -> int:
        return len(self.names)


@dataclass(frozen=True)
class CalibrationConfig:
    """Exactly one source: ``dlt``, ``wand`` (+ ``wand_length``), ``control`` or ``anipose``."""

    source: str  # "dlt" | "wand" | "control" | "anipose"
    dlt: Path | None = None
    wand: Path | None = None
    wand_length: float | None = None
    control: Path | None = None
    axes: Path | None = None
    gravity: Path | None = None
    background: Path | None = None
    distortion: str = "none"
    focal_px: tuple[float, ...] | None = None  # dfpipe extension: initial focal guess(es)
    profile: Path | None = None  # easyWand / DLTdv 8 / Argus camera profile (a fixed lens)
    anipose: Path | None = None  # an aniposelib calibration.toml (a source)


@dataclass(frozen=True)
class TrackSource:
    """How the 2D tracks are read (trial-format.md, "Files of other tools").

    format : one of ``TRACK_FORMATS``; files : the file (dltdv, dltdv-tsv, argus) or one
    file per camera in ``[cameras]`` order (dlc); likelihood_min, bodyparts : dlc only;
    frame_offsets : per camera, row k of camera c's file is frame first_frame + k −
    offset_c; pixel_offsets : a CSV (``cam1_x,cam1_y,…`` per row of each camera's file) or
    one constant (x0, y0) per camera, px, added to that camera's points first.
    """

    format: str = "dltdv"
    files: tuple[Path, ...] = ()
    likelihood_min: float = 0.9
    bodyparts: tuple[str, ...] | None = None
    frame_offsets: tuple[int, ...] | None = None
    pixel_offsets: Path | tuple[tuple[float, float], ...] | None = None

    @property
    def offsets_file(self) -> Path | None:
        return self.pixel_offsets if isinstance(self.pixel_offsets, Path) else None


@dataclass(frozen=True)
class WingConfig:
    """Point numbers (1-based) of one wing: stations → (LE, C, TE), or span → (inner, outer)."""

    name: str
    stations: Mapping[str, tuple[int, int, int]] = field(default_factory=dict)
    span: tuple[int, int] | None = None

    @property
    def two_marker(self) -> bool:
        return self.span is not None

    def marker_names(self) -> dict[int, str]:
        """Point number → output name (``LF_mid_TE``, ``LF_span1``)."""
        if self.span is not None:
            return {p: f"{self.name}_span{i + 1}" for i, p in enumerate(self.span)}
        return {
            p: f"{self.name}_{st}_{role}"
            for st, pts in self.stations.items()
            for p, role in zip(pts, ("LE", "C", "TE"), strict=True)
        }


@dataclass(frozen=True)
class AnatomyConfig:
    file: Path
    is_3d: bool
    yframe: tuple[int, int, int]
    front_left: int
    front_right: int
    rear: int


@dataclass(frozen=True)
class Hang:
    frames: tuple[int, int]  # rows of the centre-of-mass file, 1-based, inclusive
    hang_from: int  # 1, 2 or 3: the y-frame vertex


@dataclass(frozen=True)
class ComConfig:
    file: Path | None = None
    is_3d: bool = False
    yframe: tuple[int, int, int] = (1, 2, 3)
    hangs: tuple[Hang, ...] = ()
    com_in_yframe: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class TrialConfig:
    """A validated trial. Paths are absolute and inside ``root``."""

    root: Path
    name: str
    fps: float
    first_frame: int = 1
    wingbeat_hz: float | None = None
    units: str = "mm"
    cameras: CamerasConfig | None = None
    calibration: CalibrationConfig | None = None
    tracks: Path | None = None  # the tracks file (dlc: camera 1's); all of them: track_source
    tracks_3d: bool = False
    track_source: TrackSource | None = None  # 2D tracks only
    yframe: tuple[int, ...] = ()
    wings: Mapping[str, WingConfig] = field(default_factory=dict)
    anatomy: AnatomyConfig | None = None
    center_of_mass: ComConfig | None = None
    body_window: float = 0.8
    body_method: str = "wingbeat"
    wing_window: float = 0.4
    smooth_wing_markers: bool = False
    hinge_symmetry: bool = False
    outlier_px: float | str | None = "auto"  # px, "auto" (scale-aware) or None (never drop)
    raw: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def toml_path(self) -> Path:
        return self.root / "trial.toml"

    def rel(self, path: Path) -> str:
        """A path as written relative to the trial folder (for messages and manifests)."""
        try:
            return path.relative_to(self.root).as_posix()
        except ValueError:
            return str(path)

    def marker_names(self) -> dict[int, str]:
        """Point number → output name for every named marker of the tracks file."""
        names = {p: f"yframe{i + 1}" for i, p in enumerate(self.yframe)}
        for wing in self.wings.values():
            names.update(wing.marker_names())
        return names

    def input_files(self) -> list[Path]:
        """Every data file the trial names (for hashing and validation)."""
        files: list[Path] = []
        cal = self.calibration
        if cal is not None:
            for p in (
                cal.dlt,
                cal.wand,
                cal.control,
                cal.axes,
                cal.gravity,
                cal.background,
                cal.profile,
                cal.anipose,
            ):
                if p is not None:
                    files.append(p)
        src = self.track_source
        if src is not None:
            files.extend(src.files[1:])  # files[0] is self.tracks, below
            if src.offsets_file is not None:
                files.append(src.offsets_file)
        for p in (
            self.tracks,
            self.anatomy.file if self.anatomy else None,
            self.center_of_mass.file if self.center_of_mass else None,
        ):
            if p is not None:
                files.append(p)
        return files


# --------------------------------------------------------------------------------------
# parsing helpers: each names the key it checks


class _Section:
    """One TOML table with the keys it allows; reads values and reports bad ones."""

    def __init__(self, src: Path, name: str, table: Any, allowed: tuple[str, ...]) -> None:
        self.src, self.name = src, name
        if not isinstance(table, dict):
            raise TrialError(src, f"[{name}]", f"must be a table, got {type(table).__name__}")
        self.table = table
        for key in table:
            if key not in allowed:
                hint = difflib.get_close_matches(key, allowed, n=1)
                extra = f" (did you mean {hint[0]!r}?)" if hint else ""
                raise TrialError(
                    src, f"[{name}] {key}", f"unknown key{extra}; allowed: {', '.join(allowed)}"
                )

    def err(self, key: str, msg: str) -> TrialError:
        return TrialError(self.src, f"[{self.name}] {key}", msg)

    def has(self, key: str) -> bool:
        return key in self.table

    def get(self, key: str, default: Any = None, *, required: bool = False) -> Any:
        if key not in self.table:
            if required:
                raise self.err(key, "required key is missing")
            return default
        return self.table[key]

    def number(
        self,
        key: str,
        default: Any = None,
        *,
        required: bool = False,
        positive: bool = False,
        within: tuple[float, float] | None = None,
        unit: str = "",
    ) -> float | None:
        """A finite number (TOML's inf and nan are refused), > 0 if ``positive``, inside the
        inclusive range ``within`` if given (``unit`` for the message)."""
        v = self.get(key, default, required=required)
        if v is None:
            return None
        return _finite(self.err, key, v, positive=positive, within=within, unit=unit)

    def integer(
        self,
        key: str,
        default: Any = None,
        *,
        required: bool = False,
        minimum: int | None = None,
        maximum: int | None = None,
    ) -> int | None:
        v = self.get(key, default, required=required)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(key, f"must be an integer, got {v!r}")
        if minimum is not None and v < minimum:
            raise self.err(key, f"must be ≥ {minimum}, got {v}")
        if maximum is not None and v > maximum:
            raise self.err(key, f"must be ≤ {maximum}, got {v}")
        return v

    def string(
        self,
        key: str,
        default: Any = None,
        *,
        required: bool = False,
        choices: tuple[str, ...] | None = None,
    ) -> str | None:
        v = self.get(key, default, required=required)
        if v is None:
            return None
        if not isinstance(v, str):
            raise self.err(key, f"must be a string, got {v!r}")
        if choices is not None and v not in choices:
            raise self.err(key, f"must be one of {', '.join(map(repr, choices))}, got {v!r}")
        return v

    def points(
        self, key: str, n: int | None, *, required: bool = False, want: str | None = None
    ) -> tuple[int, ...] | None:
        """A list of n (any number if None) 1-based point numbers.

        want : what the error says the list must be, for lists of other 1-based numbers.
        """
        v = self.get(key, None, required=required)
        if v is None:
            return None
        if (
            not isinstance(v, list)
            or any(isinstance(p, bool) or not isinstance(p, int) or p < 1 for p in v)
            or (n is not None and len(v) != n)
        ):
            if want is None:
                want = f"a list of {n} point numbers" if n else "a list of point numbers"
            raise self.err(key, f"must be {want} (1-based integers), got {v!r}")
        return tuple(v)

    def path(self, key: str, root: Path, *, required: bool = False) -> Path | None:
        v = self.string(key, required=required)
        if v is None:
            return None
        if not v.strip():
            raise self.err(key, "must name a file of the trial folder, got an empty string")
        if "\0" in v:
            raise self.err(key, f"path {v!r} contains a NUL byte")
        p = Path(v)
        if p.is_absolute():
            raise self.err(key, f"must be relative to the trial folder, got {v!r}")
        full = (root / p).resolve()
        if not full.is_relative_to(root):
            raise self.err(key, f"path {v!r} leaves the trial folder")
        if full.is_dir():
            raise self.err(key, f"path {v!r} is a folder, expected a file")
        return full


def _finite(
    err: Any,
    key: str,
    v: Any,
    *,
    positive: bool = False,
    within: tuple[float, float] | None = None,
    unit: str = "",
) -> float:
    """``v`` as a finite float, or ``err(key, message)`` raised: not a number, inf/nan, not
    positive, outside ``within``."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise err(key, f"must be a number, got {v!r}")
    if not math.isfinite(v):
        raise err(key, f"must be a finite number, got {v!r}")
    if positive and not v > 0:
        raise err(key, f"must be positive, got {v!r}")
    if within is not None and not within[0] <= v <= within[1]:
        u = f" {unit}" if unit else ""
        raise err(key, f"must be within {within[0]:g}–{within[1]:g}{u}, got {v!r}")
    return float(v)


_TOP = (
    "trial",
    "cameras",
    "calibration",
    "tracks",
    "markers",
    "wings",
    "anatomy",
    "center_of_mass",
    "smoothing",
    "triangulation",
)


def load_trial(folder: str | Path) -> TrialConfig:
    """Read and validate ``folder/trial.toml``.

    folder : the trial folder, or its ``trial.toml`` (which then stands for its folder).
    The file must be UTF-8 (a byte-order mark is accepted) and valid TOML. Without
    ``[trial] name`` the trial is named after the folder as given, not after the target of
    a symlink to it (``roll-07 -> s_real`` is "roll-07").
    """
    if "\0" in os.fspath(folder):
        raise TrialError(None, "trial folder", f"path {os.fspath(folder)!r} contains a NUL byte")
    given = Path(folder)
    if given.name == "trial.toml" and not given.is_dir():
        given = given.parent
    root = given.resolve()
    # The folder's own name, symlinks kept: "." and ".." resolve lexically, as in a shell.
    name = Path(os.path.abspath(given)).name or root.name
    src = root / "trial.toml"
    if not root.is_dir():
        if root.is_file():
            raise TrialError(root, None, "not a trial folder: give the folder or its trial.toml")
        raise TrialError(root, None, "trial folder not found")
    if not src.exists():
        raise TrialError(src, None, "file not found: a trial folder needs a trial.toml")
    data = read_input(src)  # a regular file of sane size: a FIFO is refused unopened
    try:
        raw = tomllib.loads(_utf8(src, data))
    except tomllib.TOMLDecodeError as exc:
        raise TrialError(src, None, f"not valid TOML: {exc}") from exc
    return parse_trial(raw, root, src, default_name=name)


def _utf8(src: Path, data: bytes) -> str:
    """The text of trial.toml: UTF-8, a leading byte-order mark dropped (tomllib refuses it)."""
    if data.startswith(codecs.BOM_UTF8):
        data = data[len(codecs.BOM_UTF8) :]
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data.count(b"\n", 0, exc.start) + 1
        col = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
        raise TrialError(
            src,
            f"line {line}",
            f"not UTF-8 text (byte 0x{data[exc.start]:02x} at byte {col} of the line); "
            "save trial.toml as UTF-8",
        ) from exc


def parse_trial(raw: dict, root: Path, src: Path, default_name: str | None = None) -> TrialConfig:
    """The validated config of a parsed trial.toml.

    root : the trial folder (resolved); src : its trial.toml, for messages; default_name :
    the trial's name without ``[trial] name`` (default: the folder's name).
    """
    top = _Section(src, "top level", raw, _TOP)
    trial = _Section(
        src,
        "trial",
        top.get("trial", required=True),
        ("name", "fps", "first_frame", "wingbeat_hz", "units"),
    )
    fps = trial.number("fps", required=True, positive=True, within=FPS_RANGE, unit="fps")
    hz = trial.number("wingbeat_hz", positive=True, within=WINGBEAT_RANGE, unit="Hz")
    if hz is not None and hz > fps / 2:
        raise trial.err(
            "wingbeat_hz",
            f"{hz:g} Hz is above half the frame rate ({fps:g} fps / 2): a wingbeat needs at "
            "least two frames",
        )
    name = trial.string("name", default_name or root.name)
    if trial.has("name") and (not name.strip() or not name.isprintable()):
        raise trial.err("name", f"must be printable text, not empty, got {name!r}")
    units = trial.string("units", "mm", choices=UNITS)
    kw: dict[str, Any] = dict(
        root=root,
        name=name,
        fps=fps,
        first_frame=trial.integer("first_frame", 1, minimum=-FRAME_LIMIT, maximum=FRAME_LIMIT),
        wingbeat_hz=hz,
        units=units,
        raw=raw,
    )

    if top.has("cameras"):
        kw["cameras"] = _cameras(
            _Section(src, "cameras", raw["cameras"], ("names", "origin", "image_size"))
        )
    if top.has("calibration"):
        kw["calibration"] = _calibration(
            _Section(
                src,
                "calibration",
                raw["calibration"],
                (
                    "dlt",
                    "wand",
                    "wand_length",
                    "axes",
                    "gravity",
                    "background",
                    "control",
                    "distortion",
                    "focal_px",
                    "profile",
                    "anipose",
                ),
            ),
            root,
            kw.get("cameras"),
            units,
        )
        if "cameras" not in kw:
            raise TrialError(src, "[cameras] names", "required with [calibration]")

    if top.has("tracks"):
        tr = _Section(src, "tracks", raw["tracks"], _TRACKS_KEYS)
        kw["tracks_3d"] = tr.has("file3d")
        if kw["tracks_3d"] == (tr.has("file") or tr.has("files")):
            raise tr.err(
                "file",
                "give exactly one of file (2D xypts; files = [...] for DeepLabCut) or file3d "
                "(3D tracks)",
            )
        if kw["tracks_3d"]:
            extra = [k for k in _TRACKS_KEYS[3:] if tr.has(k)]
            if extra:
                raise tr.err(extra[0], "only used with 2D tracks (file or files), not file3d")
            kw["tracks"] = tr.path("file3d", root)
        else:
            kw["track_source"] = _track_source(tr, root, kw.get("cameras"))
            kw["tracks"] = kw["track_source"].files[0]
            if "cameras" not in kw:
                raise TrialError(src, "[cameras] names", "required for 2D tracks")
            if "calibration" not in kw:
                raise TrialError(
                    src, "[calibration]", "required for 2D tracks (dlt, wand or control)"
                )

    if top.has("markers"):
        mk = _Section(src, "markers", raw["markers"], ("yframe",))
        yf = mk.points("yframe", None) or ()
        if len(yf) not in (0, 3):
            raise mk.err("yframe", f"must list the 3 y-frame points (or be empty), got {list(yf)}")
        kw["yframe"] = yf

    if top.has("wings"):
        wings_tab = _Section(src, "wings", raw["wings"], (*WINGS, "hinge_symmetry"))
        sym = wings_tab.get("hinge_symmetry", False)
        if not isinstance(sym, bool):
            raise wings_tab.err("hinge_symmetry", f"must be true or false, got {sym!r}")
        kw["hinge_symmetry"] = sym
        kw["wings"] = {
            w: _wing(_Section(src, f"wings.{w}", wings_tab.table[w], (*STATIONS, "span")), w)
            for w in WINGS
            if w in wings_tab.table
        }

    is3d = kw.get("tracks_3d", False)
    # A 2D anatomy or hang file is triangulated through the trial's calibration.
    has_rig = "calibration" in kw
    if top.has("anatomy"):
        kw["anatomy"] = _anatomy(
            _Section(
                src,
                "anatomy",
                raw["anatomy"],
                ("file", "file3d", "yframe", "front_left", "front_right", "rear"),
            ),
            root,
            is3d,
            has_rig,
        )
    if top.has("center_of_mass"):
        kw["center_of_mass"] = _com(
            _Section(
                src,
                "center_of_mass",
                raw["center_of_mass"],
                ("file", "file3d", "yframe", "hangs", "com_in_yframe"),
            ),
            root,
            is3d,
            has_rig,
            units,
        )

    if top.has("smoothing"):
        sm = _Section(
            src,
            "smoothing",
            raw["smoothing"],
            ("body_window", "body_method", "wing_window", "wing_markers"),
        )
        kw["body_window"] = sm.number("body_window", 0.8, within=WINDOW_RANGE, unit="wingbeats")
        method = sm.get("body_method", "wingbeat")
        if method not in BODY_METHODS:
            choices = ", ".join(map(repr, BODY_METHODS))
            raise sm.err("body_method", f"must be one of {choices}, got {method!r}")
        kw["body_method"] = method
        kw["wing_window"] = sm.number("wing_window", 0.4, within=WINDOW_RANGE, unit="wingbeats")
        flag = sm.get("wing_markers", False)
        if not isinstance(flag, bool):
            raise sm.err("wing_markers", f"must be true or false, got {flag!r}")
        kw["smooth_wing_markers"] = flag
    if top.has("triangulation"):
        tri = _Section(src, "triangulation", raw["triangulation"], ("outlier_px",))
        v = tri.get("outlier_px", "auto")
        if v is False:
            kw["outlier_px"] = None
        elif v == "auto":
            kw["outlier_px"] = "auto"
        elif isinstance(v, str) or v is True:
            raise tri.err("outlier_px", f'must be "auto", false or a number of px, got {v!r}')
        else:
            kw["outlier_px"] = tri.number("outlier_px", within=OUTLIER_RANGE, unit="px")

    cfg = TrialConfig(**kw)
    _check_point_numbers(cfg, src)
    return cfg


_TRACKS_KEYS = (
    "file",
    "file3d",
    "files",
    "format",
    "likelihood_min",
    "bodyparts",
    "frame_offsets",
    "pixel_offsets",
)


def _track_source(tr: _Section, root: Path, cams: CamerasConfig | None) -> TrackSource:
    """``[tracks]`` of 2D tracks: the format and its files, offsets (checked against C)."""
    fmt = tr.string("format", "dltdv", choices=TRACK_FORMATS)
    n = cams.n if cams is not None else None
    if fmt == "dlc":
        if tr.has("file"):
            raise tr.err(
                "file", 'with format = "dlc" give files = [...], one DeepLabCut file per camera'
            )
        v = tr.get("files", required=True)
        if not isinstance(v, list) or not v or not all(isinstance(f, str) for f in v):
            raise tr.err("files", f"must be a list of file paths, one per camera, got {v!r}")
        if n is not None and len(v) != n:
            raise tr.err("files", f"{len(v)} files for {n} cameras: one per camera, in order")
        files = []
        for i, f in enumerate(v):
            sub = _Section(tr.src, "tracks", {"files": f}, ("files",))
            p = sub.path("files", root)
            if p.suffix.lower() not in (".csv", ".h5", ".hdf5"):
                raise tr.err("files", f"{f!r}: expected a DeepLabCut .csv or .h5 file")
            if p in files:
                raise tr.err("files", f"{f!r} is given twice (cameras {files.index(p) + 1} "
                              f"and {i + 1})")  # fmt: skip
            files.append(p)
        like = tr.number("likelihood_min", 0.9)
        if not 0 <= like <= 1:
            raise tr.err("likelihood_min", f"must be in [0, 1], got {like:g}")
        parts = tr.get("bodyparts")
        if parts is not None and (
            not isinstance(parts, list)
            or not parts
            or not all(isinstance(b, str) and b for b in parts)
            or len(set(parts)) != len(parts)
        ):
            raise tr.err("bodyparts", f"must be a list of distinct bodypart names, got {parts!r}")
        kw: dict[str, Any] = dict(
            files=tuple(files),
            likelihood_min=like,
            bodyparts=None if parts is None else tuple(parts),
        )
    else:
        for key in ("files", "likelihood_min", "bodyparts"):
            if tr.has(key):
                raise tr.err(key, f'only used with format = "dlc" (this is {fmt!r})')
        kw = dict(files=(tr.path("file", root, required=True),))
    offs = tr.get("frame_offsets")
    if offs is not None:
        if not isinstance(offs, list) or not all(
            isinstance(o, int) and not isinstance(o, bool) for o in offs
        ):
            raise tr.err("frame_offsets", f"must be a list of integers, one per camera, got "
                         f"{offs!r}")  # fmt: skip
        if n is not None and len(offs) != n:
            raise tr.err("frame_offsets", f"{len(offs)} offsets for {n} cameras")
        kw["frame_offsets"] = tuple(offs)
    px = tr.get("pixel_offsets")
    if isinstance(px, str):
        kw["pixel_offsets"] = tr.path("pixel_offsets", root)
    elif px is not None:
        ok = isinstance(px, list) and all(
            isinstance(p, list)
            and len(p) == 2
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in p)
            for p in px
        )
        if not ok or (n is not None and len(px) != n):
            raise tr.err(
                "pixel_offsets",
                f"must be a CSV file (cam1_x,cam1_y,… per row) or one [x0, y0] pair per camera"
                f"{f' ({n} cameras)' if n else ''}, got {px!r}",
            )
        if not all(math.isfinite(x) for p in px for x in p):
            raise tr.err("pixel_offsets", f"must be finite numbers, got {px!r}")
        kw["pixel_offsets"] = tuple((float(x), float(y)) for x, y in px)
    if fmt == "dlc" and cams is not None and cams.origin == "bottom-left" and not cams.image_size:
        raise TrialError(
            tr.src,
            "[cameras] image_size",
            'required with [tracks] format = "dlc" and origin = "bottom-left": DeepLabCut\'s '
            "pixels are top-left, and v_bottom = height − v_top needs each image's height",
        )
    return TrackSource(format=fmt, **kw)


def _file_key(sec: _Section, tracks_3d: bool, has_rig: bool) -> str:
    """``file`` (2D, triangulated through the calibration) or ``file3d`` (lab points)."""
    if sec.has("file") and sec.has("file3d"):
        raise sec.err("file", "give one of file or file3d, not both")
    if sec.has("file3d"):
        return "file3d"
    if not sec.has("file"):
        raise sec.err("file3d" if tracks_3d else "file", "required key is missing")
    if not has_rig:
        if tracks_3d:
            raise sec.err(
                "file",
                "with 3D tracks ([tracks] file3d) give this file as file3d "
                "(columns pt1_X,pt1_Y,pt1_Z,…); a 2D file needs [cameras] and [calibration]",
            )
        raise sec.err("file", "a 2D point file needs [cameras] and [calibration] (or give file3d)")
    return "file"


def _distinct(src: Path, roles: list[tuple[str, str, int]]) -> None:
    """Each point number has one role. roles: (key, role, point), in the order written."""
    seen: dict[int, tuple[str, str]] = {}
    for key, role, p in roles:
        if p in seen:
            first_key, first_role = seen[p]
            if first_key == key:
                raise TrialError(src, key, f"point {p} is listed twice")
            raise TrialError(src, key, f"point {p} is already used by {first_role}")
        seen[p] = (key, role)


def _cameras(sec: _Section) -> CamerasConfig:
    names = sec.get("names", required=True)
    if not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names):
        raise sec.err("names", f"must be a non-empty list of camera names, got {names!r}")
    if len(set(names)) != len(names):
        raise sec.err("names", f"camera names must be unique, got {names!r}")
    sizes = sec.get("image_size")
    if sizes is not None:
        ok = (
            isinstance(sizes, list)
            and len(sizes) == len(names)
            and all(
                isinstance(s, list)
                and len(s) == 2
                and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in s)
                for s in sizes
            )
        )
        if not ok:
            raise sec.err(
                "image_size",
                f"must be one [width, height] pair of positive integers per camera "
                f"({len(names)} cameras), got {sizes!r}",
            )
        # Whole pixels; 1024.0 (as some tools write it) is 1024.
        lo, hi = IMAGE_SIDE_RANGE
        for name, s in zip(names, sizes, strict=True):
            if not all(math.isfinite(x) and x > 0 and float(x).is_integer() for x in s):
                raise sec.err(
                    "image_size",
                    f"camera {name}: width and height must be positive whole pixels, got {s!r}",
                )
            if not all(lo <= x <= hi for x in s):
                raise sec.err(
                    "image_size", f"camera {name}: sides must be within {lo}–{hi} px, got {s!r}"
                )
        sizes = tuple((int(w), int(h)) for w, h in sizes)
    return CamerasConfig(tuple(names), sec.string("origin", "bottom-left", choices=ORIGINS), sizes)


def _calibration(
    sec: _Section, root: Path, cams: CamerasConfig | None, units: str = "mm"
) -> CalibrationConfig:
    sources = [k for k in ("dlt", "wand", "control", "anipose") if sec.has(k)]
    if len(sources) != 1:
        raise sec.err(
            "dlt", f"give exactly one of dlt, wand, control or anipose, got {sources or 'none'}"
        )
    source = sources[0]
    kw: dict[str, Any] = {"source": source}
    for key in ("dlt", "wand", "control", "axes", "gravity", "background", "profile", "anipose"):
        kw[key] = sec.path(key, root)
    kw["distortion"] = sec.string("distortion", "none", choices=DISTORTIONS)
    if source == "anipose":
        for key in ("profile", "distortion"):
            if sec.has(key):
                raise sec.err(key, "an anipose calibration carries its own lenses: leave it out")
    if kw["profile"] is not None and kw["distortion"] != "none":
        raise sec.err("distortion", "the camera profile gives the lens: leave distortion out")
    if source == "wand":
        scale = _MM_PER_UNIT[units]
        kw["wand_length"] = sec.number(
            "wand_length",
            required=True,
            positive=True,
            within=(WAND_RANGE_MM[0] / scale, WAND_RANGE_MM[1] / scale),
            unit=units,
        )
    elif sec.has("wand_length"):
        raise sec.err("wand_length", "only used with wand")
    if source != "wand":
        for key in ("axes", "gravity", "background", "focal_px"):
            if sec.has(key):
                raise sec.err(key, f"only used with wand (this calibration is from {source})")
    if source == "dlt" and kw["distortion"] != "none":
        raise sec.err("distortion", "a DLT coefficient file carries no distortion model")
    if source == "wand" and cams is not None and cams.image_size is None:
        raise TrialError(
            sec.src,
            "[cameras] image_size",
            "required for a wand calibration (initial focal length, principal point)",
        )
    f = sec.get("focal_px")
    if f is not None:
        vals = f if isinstance(f, list) else [f]
        if (
            not vals
            or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0 for x in vals
            )
            or (cams is not None and len(vals) not in (1, cams.n))
        ):
            raise sec.err("focal_px", f"must be a positive number or one per camera, got {f!r}")
        for x in vals:
            _finite(sec.err, "focal_px", x, within=FOCAL_RANGE, unit="px")
        kw["focal_px"] = tuple(float(x) for x in vals)
    return CalibrationConfig(**kw)


def _anatomy(sec: _Section, root: Path, tracks_3d: bool, has_rig: bool) -> AnatomyConfig:
    f_key = _file_key(sec, tracks_3d, has_rig)
    an = AnatomyConfig(
        file=sec.path(f_key, root, required=True),
        is_3d=f_key == "file3d",
        yframe=sec.points("yframe", 3, required=True),
        front_left=sec.integer("front_left", required=True, minimum=1),
        front_right=sec.integer("front_right", required=True, minimum=1),
        rear=sec.integer("rear", required=True, minimum=1),
    )
    roles = [("[anatomy] yframe", "[anatomy] yframe", p) for p in an.yframe]
    for key in ("front_left", "front_right", "rear"):
        roles.append((f"[anatomy] {key}", f"[anatomy] {key}", getattr(an, key)))
    _distinct(sec.src, roles)
    return an


def _wing(sec: _Section, name: str) -> WingConfig:
    span = sec.points("span", 2)
    stations = {st: sec.points(st, 3) for st in STATIONS if sec.has(st)}
    if span is not None and stations:
        raise sec.err("span", "give either span (two-marker layout) or stations, not both")
    if span is None and not stations:
        raise sec.err("inner", "a wing needs at least one station (inner, mid, outer) or span")
    return WingConfig(name, stations, span)


def _com(sec: _Section, root: Path, tracks_3d: bool, has_rig: bool, units: str = "mm") -> ComConfig:
    """Hangs in a point file, or ``com_in_yframe``: either, not both (nor parts of both)."""
    civ = sec.get("com_in_yframe")
    if civ is not None:
        for key in ("hangs", "file", "file3d", "yframe"):
            if sec.has(key):
                raise sec.err(
                    "com_in_yframe",
                    f"given together with {key}: give either com_in_yframe, or a file with "
                    "its yframe and hangs, not both",
                )
        if not (
            isinstance(civ, list)
            and len(civ) == 3
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in civ)
        ):
            raise sec.err("com_in_yframe", f"must be [x, y, z], got {civ!r}")
        lim = COM_LIMIT_MM / _MM_PER_UNIT[units]
        for x in civ:
            _finite(sec.err, "com_in_yframe", x, within=(-lim, lim), unit=f"{units} (1 m)")
        return ComConfig(com_in_yframe=tuple(float(x) for x in civ))
    hangs_raw = sec.get("hangs", required=True)
    if not isinstance(hangs_raw, list) or len(hangs_raw) < 2:
        raise sec.err("hangs", "must list at least two hangs (three recommended)")
    hangs = []
    for i, h in enumerate(hangs_raw):
        hs = _Section(sec.src, f"center_of_mass.hangs[{i}]", h, ("frames", "hang_from"))
        fr = hs.points(
            "frames", 2, required=True, want="[first, last], 2 rows of the centre-of-mass file"
        )
        if fr[1] < fr[0]:
            raise hs.err("frames", f"must be [first, last] with first ≤ last, got {list(fr)}")
        vertex = hs.integer("hang_from", required=True, minimum=1)
        if vertex > 3:
            raise hs.err("hang_from", f"must be a y-frame vertex 1, 2 or 3, got {vertex}")
        hangs.append(Hang(fr, vertex))
    if len({h.hang_from for h in hangs}) < 2:
        # Every hang line passes through its vertex: from one vertex only, they meet there,
        # which says nothing about where the centre of mass is.
        raise sec.err(
            "hangs",
            f"every hang is from vertex {hangs[0].hang_from}: their plumb lines all meet at "
            "that vertex; hang from at least two different vertices",
        )
    f_key = _file_key(sec, tracks_3d, has_rig)
    yframe = sec.points("yframe", 3) or (1, 2, 3)
    _distinct(sec.src, [("[center_of_mass] yframe", "[center_of_mass] yframe", p) for p in yframe])
    return ComConfig(
        file=sec.path(f_key, root, required=True),
        is_3d=f_key == "file3d",
        yframe=yframe,
        hangs=tuple(hangs),
    )


def _check_point_numbers(cfg: TrialConfig, src: Path) -> None:
    """A tracks point may belong to one role only (a y-frame vertex or one wing marker).

    Walks the lists as written (not ``marker_names``, whose dict merges repeats), so a point
    repeated inside a station or across the stations of one wing is caught too.
    """
    roles = [("[markers] yframe", "[markers] yframe", p) for p in cfg.yframe]
    for w, wing in cfg.wings.items():
        if wing.span is not None:
            for p, end in zip(wing.span, ("inner", "outer"), strict=True):
                roles.append((f"[wings.{w}] span", f"[wings.{w}] span {end}", p))
        for st, pts in wing.stations.items():
            for p, role in zip(pts, ("LE", "C", "TE"), strict=True):
                roles.append((f"[wings.{w}] {st}", f"[wings.{w}] {st} {role}", p))
    _distinct(src, roles)
