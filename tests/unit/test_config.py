"""trial.toml validation: every bad key names the file and the key."""

from __future__ import annotations

import pytest

from dfpipe.pipeline.config import load_trial
from dfpipe.pipeline.errors import TrialError
from tests.conftest import write_dlt_trial


def _edit(folder, old: str, new: str) -> None:
    p = folder / "trial.toml"
    text = p.read_text()
    assert old in text, old
    p.write_text(text.replace(old, new))


def test_minimal_dlt_trial_loads(tmp_path):
    write_dlt_trial(tmp_path, extra_toml="[markers]\nyframe = [1, 2, 3]\n")
    cfg = load_trial(tmp_path)
    assert cfg.fps == 1000 and cfg.first_frame == 1 and cfg.units == "mm"
    assert cfg.cameras.names == ("cam1", "cam2", "cam3") and cfg.cameras.origin == "top-left"
    assert cfg.calibration.source == "dlt"
    assert cfg.tracks == tmp_path.resolve() / "tracks_xypts.csv"
    assert cfg.marker_names() == {1: "yframe1", 2: "yframe2", 3: "yframe3"}
    assert cfg.name == tmp_path.name and cfg.outlier_px == "auto"


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        ("fps = 1000\n", "", r"trial\.toml: \[trial\] fps: required key is missing"),
        ("fps = 1000", "fps = 1000\nfsp = 3", r"\[trial\] fsp: unknown key"),
        ("fps = 1000", "fps = -4", r"\[trial\] fps: must be positive"),
        ('origin = "top-left"', 'origin = "top"', r"\[cameras\] origin: must be one of"),
        (
            'dlt = "calibration/dlt_coefs.csv"',
            'dlt = "../elsewhere.csv"',
            r"\[calibration\] dlt: path '\.\./elsewhere\.csv' leaves the trial folder",
        ),
        (
            'dlt = "calibration/dlt_coefs.csv"',
            'wand = "w.csv"',
            r"\[calibration\] wand_length: required key is missing",
        ),
        ("[tracks]", '[tracks]\nfile3d = "x.csv"', r"\[tracks\] file: give exactly one"),
        ("[tracks]", "[wings.LX]\ninner = [1, 2, 3]\n[tracks]", r"\[wings\] LX: unknown key"),
        (
            "[tracks]",
            "[wings.LF]\ninner = [1, 2]\n[tracks]",
            r"\[wings\.LF\] inner: must be a list of 3 point numbers",
        ),
        (
            "[tracks]",
            "[markers]\nyframe = [1, 2, 3]\n[wings.LF]\ninner = [3, 4, 5]\n[tracks]",
            r"\[wings\.LF\] inner: point 3 is already used by \[markers\] yframe",
        ),
        (
            "image_size = [[1024, 1024], [1024, 1024], [1024, 1024]]",
            "image_size = [[1024, 1024]]",
            r"\[cameras\] image_size: must be one \[width, height\]",
        ),
    ],
)
def test_bad_keys_are_named(tmp_path, old, new, match):
    write_dlt_trial(tmp_path)
    _edit(tmp_path, old, new)
    with pytest.raises(TrialError, match=match):
        load_trial(tmp_path)


def test_missing_trial_toml_and_bad_toml(tmp_path):
    with pytest.raises(TrialError, match=r"trial\.toml: file not found"):
        load_trial(tmp_path)
    (tmp_path / "trial.toml").write_text("[trial\nfps=3")
    with pytest.raises(TrialError, match="not valid TOML"):
        load_trial(tmp_path)


def test_symlink_out_of_folder_is_refused(tmp_path):
    trial = tmp_path / "t"
    write_dlt_trial(trial)
    (tmp_path / "outside.csv").write_text("x")
    (trial / "link.csv").symlink_to(tmp_path / "outside.csv")
    _edit(trial, 'file = "tracks_xypts.csv"', 'file = "link.csv"')
    with pytest.raises(TrialError, match=r"\[tracks\] file: path 'link\.csv' leaves"):
        load_trial(trial)


# --------------------------------------------------------------------------------------
# one role per point number


ANATOMY = """[anatomy]
file = "anatomy_xypts.csv"
yframe = [1, 2, 3]
front_left = 4
front_right = 5
rear = 6
"""
COM = """[center_of_mass]
file = "com_xypts.csv"
yframe = [1, 2, 3]
hangs = [{ frames = [1, 5], hang_from = 1 }, { frames = [6, 10], hang_from = 2 }]
"""


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        # a point repeated inside one station
        (
            "[wings.LF]\ninner = [4, 4, 6]\n",
            r"trial\.toml: \[wings\.LF\] inner: point 4 is listed twice",
        ),
        # across the stations of one wing (the old check merged them in a dict)
        (
            "[wings.LF]\ninner = [4, 5, 7]\nmid = [7, 8, 9]\n",
            r"\[wings\.LF\] mid: point 7 is already used by \[wings\.LF\] inner TE",
        ),
        ("[wings.LF]\nspan = [4, 4]\n", r"\[wings\.LF\] span: point 4 is listed twice"),
        (
            "[wings.LF]\nspan = [4, 5]\n[wings.RF]\nspan = [6, 5]\n",
            r"\[wings\.RF\] span: point 5 is already used by \[wings\.LF\] span outer",
        ),
        (
            "[markers]\nyframe = [1, 2, 1]\n",
            r"\[markers\] yframe: point 1 is listed twice",
        ),
        (
            ANATOMY.replace("front_right = 5", "front_right = 4"),
            r"\[anatomy\] front_right: point 4 is already used by \[anatomy\] front_left",
        ),
        (
            ANATOMY.replace("yframe = [1, 2, 3]", "yframe = [1, 1, 3]"),
            r"\[anatomy\] yframe: point 1 is listed twice",
        ),
        (
            ANATOMY.replace("rear = 6", "rear = 2"),
            r"\[anatomy\] rear: point 2 is already used by \[anatomy\] yframe",
        ),
        (
            COM.replace("yframe = [1, 2, 3]", "yframe = [1, 1, 3]"),
            r"\[center_of_mass\] yframe: point 1 is listed twice",
        ),
    ],
)
def test_a_point_has_one_role(tmp_path, extra, match):
    write_dlt_trial(tmp_path, extra_toml=extra)
    with pytest.raises(TrialError, match=match):
        load_trial(tmp_path)


def test_distinct_roles_load(tmp_path):
    write_dlt_trial(
        tmp_path,
        extra_toml="[markers]\nyframe = [1, 2, 3]\n[wings.LF]\ninner = [4, 5, 6]\n" + ANATOMY + COM,
    )
    cfg = load_trial(tmp_path)
    assert cfg.anatomy.front_right == 5 and cfg.center_of_mass.yframe == (1, 2, 3)
    assert cfg.marker_names()[6] == "LF_inner_TE"


# --------------------------------------------------------------------------------------
# image_size, 3D tracks with 2D files, com_in_yframe


def test_image_size_accepts_integral_floats(tmp_path):
    write_dlt_trial(tmp_path)
    _edit(tmp_path, "[[1024, 1024], [1024, 1024]", "[[1024.0, 768.0], [1024, 1024]")
    assert load_trial(tmp_path).cameras.image_size == ((1024, 768), (1024, 1024), (1024, 1024))
    assert all(isinstance(x, int) for s in load_trial(tmp_path).cameras.image_size for x in s)


@pytest.mark.parametrize("bad", ["1024.5", "-1024.0", "0", "inf", "nan"])
def test_image_size_rejects_fractions_and_non_positive(tmp_path, bad):
    write_dlt_trial(tmp_path)
    _edit(tmp_path, "[[1024, 1024], [1024, 1024]", f"[[1024, {bad}], [1024, 1024]")
    with pytest.raises(
        TrialError,
        match=r"trial\.toml: \[cameras\] image_size: camera cam1: width and height must be "
        r"positive whole pixels",
    ):
        load_trial(tmp_path)


def _write_3d_trial(folder, extra: str) -> None:
    folder.mkdir(exist_ok=True)
    (folder / "trial.toml").write_text(
        '[trial]\nfps = 200\n\n[tracks]\nfile3d = "tracks_xyz.csv"\n\n'
        "[markers]\nyframe = [1, 2, 3]\n\n" + extra
    )


@pytest.mark.parametrize(
    ("extra", "key"),
    [
        (ANATOMY, "anatomy"),
        (COM, "center_of_mass"),
    ],
)
def test_3d_tracks_need_3d_anatomy_and_hang_files(tmp_path, extra, key):
    _write_3d_trial(tmp_path, extra.replace('file = "', 'file3d = "'))
    load_trial(tmp_path)  # file3d: fine
    _write_3d_trial(tmp_path, extra)
    with pytest.raises(
        TrialError,
        match=rf"trial\.toml: \[{key}\] file: with 3D tracks \(\[tracks\] file3d\) give this "
        r"file as file3d .*a 2D file needs \[cameras\] and \[calibration\]",
    ):
        load_trial(tmp_path)


def test_2d_anatomy_file_with_3d_tracks_and_a_calibration_loads(tmp_path):
    # With [cameras] and [calibration] the 2D file can be triangulated: allowed.
    write_dlt_trial(tmp_path, extra_toml=ANATOMY)
    _edit(tmp_path, 'file = "tracks_xypts.csv"', 'file3d = "tracks_xyz.csv"')
    cfg = load_trial(tmp_path)
    assert cfg.tracks_3d and not cfg.anatomy.is_3d


@pytest.mark.parametrize(
    "other", ['file = "com_xypts.csv"', 'file3d = "com.csv"', "yframe = [1, 2, 3]"]
)
def test_com_in_yframe_with_a_file_is_ambiguous(tmp_path, other):
    write_dlt_trial(tmp_path, extra_toml=f"[center_of_mass]\ncom_in_yframe = [1, 2, -3]\n{other}\n")
    key = other.split(" ")[0]
    with pytest.raises(
        TrialError,
        match=rf"\[center_of_mass\] com_in_yframe: given together with {key}: give either",
    ):
        load_trial(tmp_path)


def test_com_in_yframe_alone_loads(tmp_path):
    write_dlt_trial(tmp_path, extra_toml="[center_of_mass]\ncom_in_yframe = [1, 2, -3]\n")
    com = load_trial(tmp_path).center_of_mass
    assert com.com_in_yframe == (1.0, 2.0, -3.0) and com.file is None


# --------------------------------------------------------------------------------------
# the trial.toml file itself


def test_trial_toml_path_stands_for_its_folder(tmp_path):
    write_dlt_trial(tmp_path / "t")
    cfg = load_trial(tmp_path / "t" / "trial.toml")
    assert cfg.root == (tmp_path / "t").resolve() and cfg == load_trial(tmp_path / "t")
    (tmp_path / "t" / "other.toml").write_text("")
    with pytest.raises(TrialError, match=r"other\.toml: not a trial folder: give the folder"):
        load_trial(tmp_path / "t" / "other.toml")
    with pytest.raises(TrialError, match=r"nowhere: trial folder not found"):
        load_trial(tmp_path / "nowhere")


def test_trial_toml_not_utf8_names_the_line(tmp_path):
    write_dlt_trial(tmp_path)
    p = tmp_path / "trial.toml"
    p.write_bytes(b"# notes\n# caf\xe9 au lait\n" + p.read_bytes())  # Latin-1 é
    with pytest.raises(
        TrialError, match=r"trial\.toml: line 2: not UTF-8 text \(byte 0xe9 at byte 6 of"
    ):
        load_trial(tmp_path)


def test_trial_toml_byte_order_mark_is_accepted(tmp_path):
    write_dlt_trial(tmp_path)
    p = tmp_path / "trial.toml"
    p.write_bytes(b"\xef\xbb\xbf" + p.read_bytes())
    assert load_trial(tmp_path).fps == 1000


# --------------------------------------------------------------------------------------
# the default name, and hang rows


def test_default_name_is_the_folder_as_given_not_a_symlink_target(tmp_path, monkeypatch):
    # The audit's case: roll-07 -> s_real, no [trial] name: the user named roll-07.
    write_dlt_trial(tmp_path / "s_real")
    (tmp_path / "roll-07").symlink_to(tmp_path / "s_real", target_is_directory=True)
    cfg = load_trial(tmp_path / "roll-07")
    assert cfg.name == "roll-07" and cfg.root == (tmp_path / "s_real").resolve()
    assert load_trial(tmp_path / "roll-07" / "trial.toml").name == "roll-07"
    assert load_trial(tmp_path / "s_real").name == "s_real"
    monkeypatch.chdir(tmp_path / "s_real")
    assert load_trial(".").name == "s_real" and load_trial("trial.toml").name == "s_real"
    assert load_trial("../roll-07/").name == "roll-07"
    # [trial] name wins over either
    _edit(tmp_path / "s_real", "fps = 1000", 'name = "given"\nfps = 1000')
    assert load_trial(tmp_path / "roll-07").name == "given"


@pytest.mark.parametrize("frames", ["[0, 20]", "[1]", "[1.5, 3]"])
def test_hang_frames_are_called_rows(tmp_path, frames):
    write_dlt_trial(tmp_path, extra_toml=COM.replace("frames = [1, 5]", f"frames = {frames}"))
    with pytest.raises(TrialError) as exc:
        load_trial(tmp_path)
    assert exc.value.path.name == "trial.toml"
    assert exc.value.where == "[center_of_mass.hangs[0]] frames"
    assert exc.value.message.startswith(
        "must be [first, last], 2 rows of the centre-of-mass file (1-based integers), got"
    )
    assert "point" not in exc.value.message


def test_hangs_from_one_vertex_only_are_refused(tmp_path):
    # Their plumb lines meet at that vertex whatever the centre of mass (audit: a CoM silently
    # placed at vertex 1 when every hang_from was 1).
    import shutil
    from pathlib import Path

    from dfpipe.pipeline.config import load_trial
    from dfpipe.pipeline.errors import TrialError

    trial = tmp_path / "t"
    shutil.copytree(Path(__file__).parents[2] / "data" / "sample_trial", trial,
                    ignore=shutil.ignore_patterns("dfpipe"))  # fmt: skip
    toml = trial / "trial.toml"
    text = toml.read_text()
    assert "hang_from = 2" in text and "hang_from = 3" in text
    toml.write_text(
        text.replace("hang_from = 2", "hang_from = 1").replace("hang_from = 3", "hang_from = 1")
    )
    with pytest.raises(TrialError, match=r"hangs.*every hang is from vertex 1"):
        load_trial(trial)


@pytest.mark.parametrize(
    ("value", "expected"), [('"auto"', "auto"), ("false", None), ("7.5", 7.5), ("4", 4.0)]
)
def test_outlier_px_takes_auto_false_or_pixels(tmp_path, value, expected):
    write_dlt_trial(tmp_path, extra_toml=f"[triangulation]\noutlier_px = {value}\n")
    assert load_trial(tmp_path).outlier_px == expected


@pytest.mark.parametrize("value", ['"Auto"', "true", "0", "-3"])
def test_outlier_px_refuses_other_values(tmp_path, value):
    write_dlt_trial(tmp_path, extra_toml=f"[triangulation]\noutlier_px = {value}\n")
    with pytest.raises(TrialError, match=r"\[triangulation\] outlier_px: must be"):
        load_trial(tmp_path)


def test_body_method_default_and_choices(tmp_path):
    write_dlt_trial(tmp_path, extra_toml="[markers]\nyframe = [1, 2, 3]\n")
    assert load_trial(tmp_path).body_method == "wingbeat"  # issue 13: dfpipe's default
    _edit(tmp_path, "[markers]", '[smoothing]\nbody_method = "lowess"\n[markers]')
    assert load_trial(tmp_path).body_method == "lowess"  # the thesis's method
    _edit(tmp_path, '"lowess"', '"spline"')
    with pytest.raises(TrialError, match=r"\[smoothing\] body_method: must be one of 'wingbeat'"):
        load_trial(tmp_path)


def test_hinge_symmetry_default_and_values(tmp_path):
    write_dlt_trial(
        tmp_path, extra_toml="[markers]\nyframe = [1, 2, 3]\n[wings.LF]\nspan = [4, 5]\n"
    )
    assert load_trial(tmp_path).hinge_symmetry is False  # off unless asked for
    _edit(tmp_path, "[wings.LF]", "[wings]\nhinge_symmetry = true\n[wings.LF]")
    cfg = load_trial(tmp_path)
    assert cfg.hinge_symmetry is True and cfg.wings["LF"].span == (4, 5)
    _edit(tmp_path, "hinge_symmetry = true", 'hinge_symmetry = "yes"')
    with pytest.raises(TrialError, match=r"\[wings\] hinge_symmetry: must be true or false"):
        load_trial(tmp_path)
