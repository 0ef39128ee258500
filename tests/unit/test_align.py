"""Lab-frame alignment and similarity transforms on closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dfpipe.calibration import align
from dfpipe.calibration.dlt import from_krt, project

ROTATIONS = [
    Rotation.identity(),
    Rotation.from_euler("z", 90, degrees=True),
    Rotation.from_euler("xyz", [30, -50, 120], degrees=True),
    Rotation.from_rotvec([0.0, np.pi - 1e-3, 0.0]),  # near a half turn
    *Rotation.random(3, random_state=11),
]
ANGLE_TOL_DEG = 1e-10  # exact inputs: rounding only


def _frame(R_new_old: Rotation, origin: np.ndarray, a: float = 40.0, b: float = 25.0):
    """Axis points (old coordinates) of the frame whose axes are the rows of R_new_old."""
    axes = R_new_old.as_matrix()  # rows: new x, y, z in old coordinates
    # The +y point need not lie on the y axis: any point in the x–y half-plane y > 0 works.
    return origin, origin + a * axes[0], origin + b * axes[1] + 7.0 * axes[0]


@pytest.mark.parametrize("rot", ROTATIONS, ids=lambda r: np.array2string(r.as_rotvec(), 3))
def test_frame_from_axes_recovers_a_known_frame(rot):
    origin = np.array([10.0, -4.0, 2.5])
    R, t = align.frame_from_axes(*_frame(rot, origin))
    assert align.rotation_angle_deg(R, rot.as_matrix()) < ANGLE_TOL_DEG
    np.testing.assert_allclose(R @ origin + t, 0.0, atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


@pytest.mark.parametrize("rot", ROTATIONS, ids=lambda r: np.array2string(r.as_rotvec(), 3))
def test_frame_from_axes_with_gravity_is_exactly_vertical(rot):
    origin = np.array([1.0, 2.0, 3.0])
    o, X, Y = _frame(rot, origin)
    z_true = rot.as_matrix()[2]
    # Raise the +x point along the true z and tilt the +y point: gravity overrides both.
    X = X + 6.0 * z_true
    Y = Y - 3.0 * z_true
    down = -z_true * 9.81  # any length
    R, t = align.frame_from_axes(o, X, Y, down=down)
    np.testing.assert_allclose(R[2], z_true, atol=1e-15)
    assert align.rotation_angle_deg(R, rot.as_matrix()) < ANGLE_TOL_DEG
    # +x is the +x point's horizontal direction: in the new frame it has y = 0.
    assert (R @ X + t)[1] == pytest.approx(0.0, abs=1e-12)


def test_frame_from_axes_rejects_degenerate_points():
    o = np.zeros(3)
    with pytest.raises(ValueError, match="collinear"):
        align.frame_from_axes(o, [1.0, 0, 0], [2.0, 0, 0])
    with pytest.raises(ValueError, match="straight above or below"):
        align.frame_from_axes(o, [0, 0, 5.0], [0, 1.0, 0], down=[0, 0, -1.0])
    with pytest.raises(ValueError, match=r"one finite 3D point"):
        align.frame_from_axes([0, 0], [1.0, 0, 0], [0, 1.0, 0])
    with pytest.raises(ValueError, match="zero or non-finite"):
        align.frame_from_axes(o, o, [0, 1.0, 0])


def test_frame_from_axes_with_gravity_rejects_swapped_axis_points():
    o = np.zeros(3)
    down = [0, 0, -1.0]
    R, _ = align.frame_from_axes(o, [1.0, 0, 0.1], [0, 1.0, 0.1], down=down)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    swapped = r"\+y point lies on the −y side.*or is \[cameras\] origin wrong"
    with pytest.raises(ValueError, match=swapped):
        align.frame_from_axes(o, [0, 1.0, 0], [1.0, 0, 0], down=down)  # x and y swapped


def test_frame_from_camera_without_gravity_is_the_camera_frame():
    R_cam = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    t_cam = np.array([1.0, -2.0, 300.0])
    R, t = align.frame_from_camera(R_cam, t_cam)
    np.testing.assert_array_equal(R, R_cam)
    np.testing.assert_array_equal(t, t_cam)


def test_frame_from_camera_turns_a_level_camera_upright():
    # A level OpenCV camera at C looking along old +x (old z up): image right = old −y,
    # image down = old −z.
    C = np.array([-500.0, 0.0, 0.0])
    R_cam = np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])
    R, t = align.frame_from_camera(R_cam, -R_cam @ C, down=[0, 0, -2.0])
    # New x = image right, new z = up, new y = z × x = the optical axis.
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_allclose(R @ C + t, 0.0, atol=1e-12)  # origin at the camera
    # −90° about the camera's own x axis takes the camera frame to the new one.
    R_new_cam = R @ R_cam.T
    expected = Rotation.from_rotvec([-np.pi / 2, 0, 0]).as_matrix()
    assert align.rotation_angle_deg(R_new_cam, expected) < ANGLE_TOL_DEG


def test_frame_from_camera_with_tilted_camera_keeps_x_horizontal():
    R_cam = Rotation.from_euler("xyz", [-70, 15, 8], degrees=True).as_matrix()
    down = np.array([0.1, -0.2, -1.0])
    R, _ = align.frame_from_camera(R_cam, np.zeros(3), down=down)
    np.testing.assert_allclose(R[2], -down / np.linalg.norm(down), atol=1e-15)
    assert R[0] @ down == pytest.approx(0.0, abs=1e-15)
    assert R[0] @ R_cam[0] > 0  # the same side as image right
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_gravity_down_from_plumb_rows():
    d_true = np.array([0.2, -0.1, -1.0])
    d_true /= np.linalg.norm(d_true)
    s = np.linspace(0, 80, 5)
    # Two plumb lines at different places, the second seen with a point missing.
    rows = np.stack([[5.0, 0, 40] + s[:, None] * d_true, [-30.0, 12, 35] + s[:, None] * d_true])
    rows[1, 2] = np.nan
    np.testing.assert_allclose(align.gravity_down(rows), d_true, atol=1e-14)
    np.testing.assert_allclose(align.gravity_down(rows[:, ::-1]), -d_true, atol=1e-14)
    np.testing.assert_allclose(align.gravity_down(rows[0]), d_true, atol=1e-14)  # (K, 3)
    with pytest.raises(ValueError, match="no row has two or more"):
        align.gravity_down(np.full((2, 3, 3), np.nan))
    with pytest.raises(ValueError, match=r"shape \(R, K ≥ 2, 3\)"):
        align.gravity_down(np.zeros((2, 1, 3)))


@pytest.mark.parametrize("rot", ROTATIONS, ids=lambda r: np.array2string(r.as_rotvec(), 3))
@pytest.mark.parametrize("scale", [1.0, 0.001, 25.0])
def test_similarity_round_trip(rot, scale):
    rng = np.random.default_rng(2)
    A = rng.uniform(-50, 50, (20, 3))
    t = np.array([3.0, -400.0, 12.0])
    B = align.apply_similarity(A, scale, rot.as_matrix(), t)
    s, R, t_est = align.similarity_transform(A, B)
    assert s == pytest.approx(scale, rel=1e-12)
    assert align.rotation_angle_deg(R, rot.as_matrix()) < 1e-9
    np.testing.assert_allclose(t_est, t, atol=1e-9 * max(1.0, scale))
    # And back.
    si, Ri, ti = align.invert_similarity(s, R, t_est)
    np.testing.assert_allclose(align.apply_similarity(B, si, Ri, ti), A, atol=1e-9)


def test_similarity_rigid_and_reflection():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(30, 3))
    R0 = Rotation.from_euler("zyx", [40, 10, -20], degrees=True).as_matrix()
    B = 2.0 * A @ R0.T
    s, R, _ = align.similarity_transform(A, B, scale=False)
    assert s == 1.0
    assert align.rotation_angle_deg(R, R0) < 1e-9
    # A mirror image has no proper rotation onto the original: the best one is still proper.
    _, R, _ = align.similarity_transform(A, A * [1, 1, -1])
    assert np.linalg.det(R) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="at least 3 points"):
        align.similarity_transform(A[:2], B[:2])
    with pytest.raises(ValueError, match="same shape"):
        align.similarity_transform(A, B[:5])


def test_similarity_ignores_nan_rows():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(10, 3))
    B = A + [1.0, 2.0, 3.0]
    B[3] = np.nan
    s, R, t = align.similarity_transform(A, B)
    assert s == pytest.approx(1.0)
    assert align.rotation_angle_deg(R, np.eye(3)) < 1e-9
    np.testing.assert_allclose(t, [1, 2, 3], atol=1e-12)


def test_compose_similarity():
    f = (2.0, Rotation.from_euler("x", 30, degrees=True).as_matrix(), np.array([1.0, 0, 0]))
    g = (0.5, Rotation.from_euler("z", -70, degrees=True).as_matrix(), np.array([0, 5.0, 1]))
    X = np.random.default_rng(5).normal(size=(7, 3))
    gf = align.compose_similarity(f, g)
    np.testing.assert_allclose(
        align.apply_similarity(X, *gf), align.apply_similarity(align.apply_similarity(X, *f), *g)
    )


def _cameras():
    """Three DLT cameras around the origin, each looking at it (OpenCV axes, lab z up)."""
    K = np.array([[3000.0, 0, 510], [0, 3000, 500], [0, 0, 1]])
    C = np.array([[-500.0, 0, 0], [0, -480, 20], [-350, -350, 340]])
    z = -C / np.linalg.norm(C, axis=1, keepdims=True)
    x = np.cross(z, [0.0, 0, 1])
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    R = np.stack([x, np.cross(z, x), z], axis=1)  # rows: camera axes in lab coordinates
    return from_krt(np.broadcast_to(K, (3, 3, 3)), R, -np.einsum("cij,cj->ci", R, C))


@pytest.mark.parametrize("scale", [1.0, 1e-3])
def test_dlt_moved_to_a_new_frame_projects_moved_points_identically(scale):
    L = _cameras()
    X = np.random.default_rng(6).uniform(-60, 60, (50, 3))
    R = Rotation.from_euler("zyx", [25, -40, 70], degrees=True).as_matrix()
    t = np.array([12.0, -30.0, 5.0])
    L_new = align.transform_dlt(L, R, t, scale)
    X_new = align.apply_similarity(X, scale, R, t)
    np.testing.assert_allclose(project(L_new, X_new), project(L, X), atol=1e-9)
    # One camera at a time works too, and the inverse change restores the coefficients.
    np.testing.assert_allclose(align.transform_dlt(L[1], R, t, scale), L_new[1])
    back = align.transform_dlt(L_new, *align.invert_similarity(scale, R, t)[1:], 1 / scale)
    np.testing.assert_allclose(back, L, rtol=1e-9, atol=1e-12)


def test_rotation_angle_deg():
    a = Rotation.from_euler("z", 10, degrees=True).as_matrix()
    b = Rotation.from_euler("z", -25, degrees=True).as_matrix()
    assert align.rotation_angle_deg(a, b) == pytest.approx(35.0)
