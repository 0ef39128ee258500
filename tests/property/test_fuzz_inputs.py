"""Fuzzing trial.toml values and CSV cells (issue 10): whatever the value, `dfpipe run` ends
with exit 0 and a complete output set, or exit 2 and one line naming the file; never a
traceback or an internal error, and never a partial set. Bounded: a fixed number of
examples on the small DLT trial, derandomised (tests/conftest.py's profile)."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dfpipe.pipeline import io as dio
from dfpipe.pipeline.cli import main
from tests.conftest import set_toml_key, write_dlt_trial

pytestmark = pytest.mark.slow
# capsys is read (and so emptied) once per example
_CAPSYS = [HealthCheck.function_scoped_fixture, HealthCheck.too_slow]

KEYS = [
    ("trial", "fps"),
    ("trial", "first_frame"),
    ("trial", "wingbeat_hz"),
    ("trial", "units"),
    ("trial", "name"),
    ("cameras", "origin"),
    ("cameras", "image_size"),
    ("cameras", "names"),
    ("calibration", "dlt"),
    ("tracks", "file"),
    ("triangulation", "outlier_px"),
    ("smoothing", "body_window"),
    ("smoothing", "wing_window"),
]

_floats = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-300, 1e300, 2.0**63, 0.5, 1024.0, 1e15]),
)
_ints = st.one_of(
    st.integers(-(2**64), 2**64),
    st.sampled_from([0, 1, -1, 2**63 - 1, -(2**63), 10**15 + 1]),
)
_texts = st.one_of(
    st.text(max_size=12),
    st.sampled_from(["", ".", "..", "../x", "/etc/passwd", "calibration", "a\x00b", "\x1b[2J"]),
)
_scalars = st.one_of(_floats, _ints, _texts, st.booleans())
_values = st.one_of(
    _scalars,
    st.lists(_scalars, max_size=4),
    st.lists(st.lists(st.one_of(_floats, _ints), max_size=3), max_size=4),
)


def _toml(v) -> str:
    """A TOML literal for v (JSON's string escapes are TOML's)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    return "[" + ", ".join(_toml(x) for x in v) + "]"


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("fuzz") / "t"
    write_dlt_trial(folder, n_frames=8, n_points=3)
    return folder


def _fresh(template: Path, tmp: Path) -> Path:
    if tmp.exists():
        shutil.rmtree(tmp)
    shutil.copytree(template, tmp)
    return tmp


def _check(trial: Path, capsys) -> None:
    code = main(["run", str(trial), "--quiet"])
    err = capsys.readouterr().err
    assert "Traceback" not in err and "internal error" not in err, err
    assert code in (0, 2), (code, err)
    out = trial / "dfpipe"
    if code == 2:
        assert len(err.strip().splitlines()) == 1, err
        assert not out.exists()  # nothing written
        return
    man = json.loads((out / "manifest.json").read_text())
    listed = {"manifest.json"}
    for e in man["stages"]:
        for name in e["outputs"]:
            assert dio.file_sha256(out / name) == e["output_hashes"][name]
            listed.add(name)
    assert {p.name for p in out.iterdir()} == listed


@settings(max_examples=40, suppress_health_check=_CAPSYS)
@given(key=st.sampled_from(KEYS), value=_values)
def test_fuzzed_trial_toml_values_never_give_a_traceback(template, tmp_path_factory, capsys,
                                                         key, value):  # fmt: skip
    trial = _fresh(template, tmp_path_factory.getbasetemp() / "fuzz-toml")
    set_toml_key(trial / "trial.toml", *key, _toml(value))
    _check(trial, capsys)


_cells = st.one_of(
    _floats.map(repr),
    _ints.map(str),
    st.text(max_size=10),
    st.sampled_from(["", "NaN", "na", "-nan", "inf", "1e308", "1e9", "1e10", '"5"', "5,5",
                     "\x00", "1\n2", "\r", " 3 ", "１２", "1_000", "0x10", "TRUE"]),
)  # fmt: skip


@settings(max_examples=30, suppress_health_check=_CAPSYS)
@given(row=st.integers(1, 8), col=st.integers(0, 17), cell=_cells)
def test_fuzzed_csv_cells_never_give_a_traceback(template, tmp_path_factory, capsys, row,
                                                 col, cell):  # fmt: skip
    trial = _fresh(template, tmp_path_factory.getbasetemp() / "fuzz-csv")
    path = trial / "tracks_xypts.csv"
    lines = path.read_text().split("\n")
    cells = lines[row].split(",")
    cells[col] = cell
    lines[row] = ",".join(cells)
    path.write_text("\n".join(lines))
    _check(trial, capsys)
