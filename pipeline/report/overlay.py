"""Reprojection overlays: digitised and reprojected markers drawn on a camera's frames.

``dfpipe overlay TRIAL --camera NAME --video FILE [--frames a:b] --out FILE`` draws, on each
frame of one camera's video (or folder of images), every marker's digitised 2D point (the
tracks file) and its 3D point of points3d.parquet projected through calibration.parquet
(DLT to undistorted pixels, then OpenCV's radial distortion when fx…k2 are present). Where
the two disagree, calibration or digitising went wrong (thesis §4.1.7).

Pixels: the trial's points are in ``[cameras] origin``; images are top-left, so a bottom-left
point is drawn at v_top = H − v_bottom (H the image height).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import TrialError
from ..io import atomic_write, read_table

__all__ = ["OverlayPoints", "draw_markers", "overlay_points", "parse_frames", "write_overlay"]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
VIDEO_CODECS = {".avi": "MJPG", ".mp4": "mp4v", ".mkv": "FFV1"}
DIGITISED = (0, 220, 0)  # BGR: green ring
REPROJECTED = (255, 0, 255)  # magenta cross
_SHIFT = 4  # OpenCV drawing with 1/16 px resolution: sub-pixel positions stay sub-pixel


@dataclass(frozen=True)
class OverlayPoints:
    """Per frame and marker, in top-left image pixels of one camera.

    frames : (F,) trial frame numbers; names : (M,) marker names;
    digitised, reprojected : (F, M, 2), NaN where absent (not seen / no 3D point).
    """

    camera: str
    frames: np.ndarray
    names: list[str]
    digitised: np.ndarray
    reprojected: np.ndarray


def parse_frames(text: str | None, first: int, last: int) -> tuple[int, int]:
    """``a:b`` (trial frame numbers, both inclusive; either may be left out) → (a, b)."""
    if not text:
        return first, last
    m = re.fullmatch(r"\s*(-?\d*)\s*:\s*(-?\d*)\s*", text)
    if not m:
        raise TrialError(None, "--frames", f"expected a:b (frame numbers), got {text!r}")
    a = int(m.group(1)) if m.group(1) else first
    b = int(m.group(2)) if m.group(2) else last
    if not first <= a <= b <= last:
        raise TrialError(
            None, "--frames", f"{text!r} is not within the trial's frames {first}–{last}"
        )
    return a, b


def _to_top_left(uv: np.ndarray, origin: str, height: float) -> np.ndarray:
    out = np.array(uv, dtype=float, copy=True)
    if origin == "bottom-left":
        out[..., 1] = height - out[..., 1]
    return out


def overlay_points(cfg, out_dir: Path, camera: str, height: float) -> OverlayPoints:
    """Digitised and reprojected points of ``camera`` for every frame of the trial.

    cfg : the TrialConfig; out_dir : its output folder (points3d and calibration tables);
    height : the image height in px (for the pixel-origin flip).
    """
    from dfpipe.calibration.camera import Rig

    from ..formats import read_tracks
    from .data import marker_matrix

    if camera not in cfg.cameras.names:
        raise TrialError(
            cfg.toml_path,
            "--camera",
            f"no camera {camera!r}; the trial's cameras are {', '.join(cfg.cameras.names)}",
        )
    if cfg.tracks is None or cfg.tracks_3d:
        raise TrialError(cfg.toml_path, "[tracks] file", "an overlay needs 2D tracks")
    c = cfg.cameras.names.index(camera)
    p3 = read_table(Path(out_dir) / "points3d.parquet")
    rig = Rig.from_frame(read_table(Path(out_dir) / "calibration.parquet"))
    xyz = np.stack([marker_matrix(p3, k)[0] for k in "xyz"], axis=-1)  # (F, M, 3)
    _, names, frames = marker_matrix(p3, "x")
    uv = read_tracks(cfg).data[:, :, c]  # (F, M, 2), in the trial's [tracks] format
    if uv.shape[:2] != xyz.shape[:2]:
        raise TrialError(
            cfg.tracks, None, "does not match points3d.parquet: run `dfpipe run` again"
        )
    proj = rig.cameras[c].project(xyz)  # DLT, then the camera's distortion
    return OverlayPoints(
        camera,
        frames,
        names,
        _to_top_left(uv, cfg.cameras.origin, height),
        _to_top_left(proj, cfg.cameras.origin, height),
    )


def draw_markers(img: np.ndarray, digitised: np.ndarray, reprojected: np.ndarray) -> np.ndarray:
    """Draw one frame's markers on a copy of ``img`` (H, W, 3) uint8 BGR.

    digitised, reprojected : (M, 2) top-left px, NaN skipped. A green ring (radius 6 px)
    marks the digitised point, a magenta cross (±5 px) the reprojected one, and a thin line
    joins them when they are more than 2 px apart.
    """
    import cv2

    out = img.copy()
    k = 1 << _SHIFT
    for d, r in zip(digitised, reprojected, strict=True):
        has_d, has_r = bool(np.isfinite(d).all()), bool(np.isfinite(r).all())
        if has_d and has_r and np.hypot(*(d - r)) > 2:
            cv2.line(out, _pt(d, k), _pt(r, k), REPROJECTED, 1, cv2.LINE_AA, _SHIFT)
        if has_d:
            cv2.circle(out, _pt(d, k), 6 * k, DIGITISED, 1, cv2.LINE_AA, _SHIFT)
        if has_r:
            for a, b in (((-5, 0), (5, 0)), ((0, -5), (0, 5))):
                cv2.line(out, _pt(r + a, k), _pt(r + b, k), REPROJECTED, 1, cv2.LINE_AA, _SHIFT)
    return out


def _pt(p: np.ndarray, k: int) -> tuple[int, int]:
    return round(float(p[0]) * k), round(float(p[1]) * k)


def _images(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS]

    def natural(p: Path) -> list:
        return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]

    return sorted(files, key=natural)


def write_overlay(
    trial: str | Path,
    camera: str,
    video: str | Path,
    out: str | Path,
    *,
    frames: str | None = None,
    video_start: int | None = None,
    out_dir: str | Path | None = None,
) -> tuple[Path, int]:
    """Draw the overlay of ``camera`` and write it; returns (path written, frames drawn).

    video : a video file OpenCV reads, or a folder of images (sorted by name, numbers in
    natural order). Image i shows trial frame ``video_start + i`` (default: the trial's
    first frame). out : a video file (.avi → MJPG, .mp4 → mp4v, .mkv → lossless FFV1) for a
    video, a folder for PNG frames (``<camera>_<frame>.png``) for an image folder.
    """
    from ..config import load_trial
    from .trial import locked_outputs

    cfg = load_trial(trial)
    out_dir = Path(out_dir) if out_dir else cfg.root / "dfpipe"
    # The run's lock for the whole overlay: its tables are one complete set, and a run does
    # not commit beside an overlay written into its folder.
    with locked_outputs(out_dir):
        return _overlay(cfg, out_dir, camera, Path(video), Path(out), frames, video_start)


def _overlay(
    cfg,
    out_dir: Path,
    camera: str,
    video: Path,
    out: Path,
    frames: str | None,
    video_start: int | None,
) -> tuple[Path, int]:
    import cv2

    first = cfg.first_frame if video_start is None else int(video_start)
    folder = video.is_dir()
    if folder:
        files = _images(video)
        if not files:
            raise TrialError(video, None, "no images (png, jpg, tif, bmp) in the folder")
        probe = cv2.imread(str(files[0]), cv2.IMREAD_COLOR)
        if probe is None:
            raise TrialError(files[0], None, "not an image OpenCV can read")
        n_video = len(files)
        fps = cfg.fps
    else:
        if not video.is_file():
            raise TrialError(video, "--video", "no such file or folder")
        cap = cv2.VideoCapture(str(video))
        ok, probe = cap.read() if cap.isOpened() else (False, None)
        if not ok:
            raise TrialError(video, "--video", "not a video OpenCV can read")
        n_video = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or 0
        fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
        if out.suffix.lower() not in VIDEO_CODECS:
            raise TrialError(
                out, "--out", f"a video needs one of {', '.join(VIDEO_CODECS)} as extension"
            )
    H, W = probe.shape[:2]
    size = cfg.cameras.image_size
    c = cfg.cameras.names.index(camera) if camera in cfg.cameras.names else None
    if size is not None and c is not None and tuple(size[c]) != (W, H):
        raise TrialError(
            video,
            "--video",
            f"its images are {W}×{H} px, [cameras] image_size of {camera} is "
            f"{size[c][0]}×{size[c][1]}",
        )
    pts = overlay_points(cfg, out_dir, camera, H)
    a, b = parse_frames(frames, int(pts.frames[0]), int(pts.frames[-1]))
    # Frames both in the trial's range and in the video.
    a, b = max(a, first), min(b, first + n_video - 1) if n_video else b
    if a > b:
        raise TrialError(video, "--frames", "no frame of the video falls in the frames asked")
    rows = np.searchsorted(pts.frames, np.arange(a, b + 1))
    drawn = 0
    if folder:
        out.mkdir(parents=True, exist_ok=True)
        for f, r in zip(range(a, b + 1), rows, strict=True):
            img = cv2.imread(str(files[f - first]), cv2.IMREAD_COLOR)
            frame = draw_markers(img, pts.digitised[r], pts.reprojected[r])
            with atomic_write(out / f"{camera}_{f:06d}.png") as tmp:
                if not cv2.imwrite(str(tmp.with_suffix(".png")), frame):
                    raise TrialError(out, None, "could not write a PNG frame")
                tmp.with_suffix(".png").replace(tmp)
            drawn += 1
        return out, drawn
    cap.set(cv2.CAP_PROP_POS_FRAMES, a - first)
    with atomic_write(out) as tmp:
        target = tmp.with_suffix(out.suffix)  # OpenCV picks the container by extension
        writer = cv2.VideoWriter(
            str(target), cv2.VideoWriter_fourcc(*VIDEO_CODECS[out.suffix.lower()]), fps, (W, H)
        )
        if not writer.isOpened():
            raise TrialError(out, None, "OpenCV cannot write this video format here")
        try:
            for r in rows:
                ok, img = cap.read()
                if not ok:
                    break
                writer.write(draw_markers(img, pts.digitised[r], pts.reprojected[r]))
                drawn += 1
        finally:
            writer.release()
            cap.release()
        target.replace(tmp)
    return out, drawn
