"""Camera model: radtan and equidistant distortion against OpenCV, inverses, Jacobians, checks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tagslam.core import geometry as g
from tagslam.core.camera import CameraModel
from tagslam.core.errors import CalibrationError
from tagslam.detection.observe import _distortion_jacobian

# The calibrations of the TagSLAM test sets: test_16 (radtan, strong barrel), test_1 and
# test_22 (equidistant; test_22 is a RealSense T265 fisheye that sees past 90 deg off-axis).
RADTAN_16 = CameraModel(
    "cam16", 1280, 1024, 1506.9, 1506.28, 641.176, 524.495,
    (-0.233024, 0.217972, 0.000104351, -9.65731e-05, -0.0913426),
)  # fmt: skip
RADTAN_WIDE = CameraModel(
    "wide", 640, 480, 500.0, 505.0, 322.0, 238.0, (-0.25, 0.08, 0.001, -0.0005, -0.01)
)
FISHEYE_1 = CameraModel(
    "cam1", 1280, 1024, 465.609, 465.632, 622.637, 513.902,
    (-0.0229515, 0.01625, -0.00961832, 0.00176252), distortion_model="equidistant",
)  # fmt: skip
FISHEYE_22 = CameraModel(
    "cam22", 800, 848, 283.943, 284.986, 421.079, 400.527,
    (0.00132, 0.03049, -0.02875, 0.0034), distortion_model="fisheye",
)  # fmt: skip
RADTAN = [RADTAN_16, RADTAN_WIDE]
FISHEYE = [FISHEYE_1, FISHEYE_22]
ALL = RADTAN + FISHEYE
TOL_PX = 1e-6


def ids(cams: list[CameraModel]) -> list[str]:
    return [c.name for c in cams]


def points_in_view_radtan(cam: CameraModel, rng: np.random.Generator, n: int = 2000) -> np.ndarray:
    """Camera-frame points whose distorted pixels cover the whole image, 0.3 to 8 m deep."""
    uv = rng.uniform([0.0, 0.0], [cam.width - 1, cam.height - 1], size=(n, 2))
    xy_d = (uv - [cam.cx, cam.cy]) / [cam.fx, cam.fy]
    xy = cam.undistort_normalized(xy_d, iterations=200)
    return np.column_stack([xy, np.ones(n)]) * rng.uniform(0.3, 8.0, n)[:, None]


def points_in_view_fisheye(rng: np.random.Generator, max_deg: float, n: int = 2000) -> np.ndarray:
    """Points up to ``max_deg`` off the optical axis, in every direction, 0.3 to 8 m away."""
    theta = np.radians(rng.uniform(0.0, max_deg, n))
    phi = rng.uniform(0.0, 2.0 * np.pi, n)
    s = np.sin(theta)
    rays = np.column_stack([s * np.cos(phi), s * np.sin(phi), np.cos(theta)])
    return rays * rng.uniform(0.3, 8.0, n)[:, None]


def points_for(cam: CameraModel, rng: np.random.Generator) -> np.ndarray:
    return points_in_view_fisheye(rng, 85.0) if cam.is_fisheye else points_in_view_radtan(cam, rng)


# --- against OpenCV ---------------------------------------------------------------------------


@pytest.mark.parametrize("cam", RADTAN, ids=ids(RADTAN))
def test_radtan_project_matches_cv2_projectPoints(cam: CameraModel, rng) -> None:
    p = points_in_view_radtan(cam, rng)
    uv, in_front = cam.project(p)
    uv_cv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), cam.K, cam.dist_coeffs)
    assert in_front.all()
    assert np.abs(uv - uv_cv.reshape(-1, 2)).max() < TOL_PX


@pytest.mark.parametrize("cam", FISHEYE, ids=ids(FISHEYE))
def test_equidistant_project_matches_cv2_fisheye_projectPoints(cam: CameraModel, rng) -> None:
    p = points_in_view_fisheye(rng, 85.0)
    uv, in_front = cam.project(p)
    uv_cv, _ = cv2.fisheye.projectPoints(
        p.reshape(1, -1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist_coeffs
    )
    assert in_front.all()
    assert np.abs(uv - uv_cv.reshape(-1, 2)).max() < TOL_PX


@pytest.mark.parametrize("cam", ALL, ids=ids(ALL))
def test_undistort_pixels_inverts_project(cam: CameraModel, rng) -> None:
    p = points_for(cam, rng)
    uv, _ = cam.project(p)
    ideal = cam.project_pinhole(p)
    # At 85 deg off-axis the pinhole pixels are thousands of px out: compare relative to them.
    err = np.abs(cam.undistort_pixels(uv) - ideal).max(axis=1)
    assert (err < TOL_PX * np.maximum(1.0, np.abs(ideal).max(axis=1) / 1000.0)).all()


@pytest.mark.parametrize("cam", FISHEYE, ids=ids(FISHEYE))
def test_equidistant_undistort_matches_cv2_fisheye_undistortPoints(cam: CameraModel, rng) -> None:
    p = points_in_view_fisheye(rng, 70.0)
    uv, _ = cam.project(p)
    ours = cam.undistort_pixels(uv)
    theirs = cv2.fisheye.undistortPoints(uv.reshape(1, -1, 2), cam.K, cam.dist_coeffs, P=cam.K)
    assert np.abs(ours - theirs.reshape(-1, 2)).max() < TOL_PX
    assert np.abs(ours - cam.project_pinhole(p)).max() < TOL_PX


def test_equidistant_undistort_close_to_90_degrees() -> None:
    theta = np.radians([0.0, 1e-6, 30.0, 60.0, 80.0, 88.0, 89.5])
    xy = np.column_stack([np.tan(theta), np.zeros_like(theta)]) @ g.rot_z(0.7)[:2, :2].T
    for cam in FISHEYE:
        back = cam.undistort_normalized(cam.distort_normalized(xy))
        assert np.allclose(back, xy, rtol=1e-12, atol=1e-15)


def test_equidistant_beyond_90_degrees_has_no_pinhole_pixel() -> None:
    cam = FISHEYE_22
    # theta_d at 90 deg off-axis, and a little beyond: the image corner of the T265 is there.
    theta_d_90 = (np.pi / 2) * float(cam._theta_poly(np.array(np.pi / 2)))
    xy_d = np.array([[theta_d_90 * 1.05, 0.0], [0.0, theta_d_90 * 0.9]])
    xy = cam.undistort_normalized(xy_d)
    assert np.isnan(xy[0]).all() and np.isfinite(xy[1]).all()
    corner = cam.undistort_pixels(np.array([[0.0, 0.0]]))
    assert np.isnan(corner).all()


def test_points_behind_the_camera_do_not_project() -> None:
    for cam in ALL:
        uv, in_front = cam.project(np.array([[0.1, 0.0, -1.0], [0.1, 0.0, 1.0]]))
        assert in_front.tolist() == [False, True]
        assert np.isnan(uv[0]).all() and np.isfinite(uv[1]).all()


# --- Jacobian ---------------------------------------------------------------------------------


@pytest.mark.parametrize("cam", ALL, ids=ids(ALL))
def test_distortion_jacobian_matches_central_differences(cam: CameraModel, rng) -> None:
    p = points_for(cam, rng)[:500]
    xy = p[:, :2] / p[:, 2:3]
    # The axis and its neighbourhood, where the equidistant formula switches to its series.
    xy = np.vstack([xy, [[0.0, 0.0], [1e-7, -2e-7], [9e-5, 3e-5], [1.1e-4, 0.0], [0.3, -0.2]]])
    J = cam.distortion_jacobian(xy)
    h = 1e-6
    J_fd = np.empty_like(J)
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        J_fd[:, :, k] = (cam.distort_normalized(xy + e) - cam.distort_normalized(xy - e)) / (2 * h)
    err = np.abs(J - J_fd).max(axis=(1, 2))
    assert (err <= 1e-6 * np.abs(J).max(axis=(1, 2))).all()


@pytest.mark.parametrize("cam", ALL, ids=ids(ALL))
def test_observe_uses_the_camera_jacobian(cam: CameraModel, rng) -> None:
    xy = rng.uniform(-0.5, 0.5, (50, 2))
    assert np.array_equal(_distortion_jacobian(cam, xy), cam.distortion_jacobian(xy))


# --- construction -----------------------------------------------------------------------------


def test_models_and_aliases_are_canonical() -> None:
    for alias, canonical in [
        ("radtan", "radtan"),
        ("plumb_bob", "radtan"),
        ("Plumb_Bob", "radtan"),
        ("equidistant", "equidistant"),
        ("fisheye", "equidistant"),
        ("kannala_brandt", "equidistant"),
    ]:
        n = 4 if canonical == "equidistant" else 5
        cam = CameraModel("c", 640, 480, 500, 500, 320, 240, (0.01,) * n, distortion_model=alias)
        assert cam.distortion_model == canonical
        assert cam.is_fisheye == (canonical == "equidistant")


def test_coefficients_are_kept_and_padded() -> None:
    old_style = CameraModel("c", 640, 480, 500, 500, 320, 240, (0.1, -0.2, 0.001, 0.002))
    assert old_style.distortion_model == "radtan"
    assert old_style.distortion == (0.1, -0.2, 0.001, 0.002, 0.0)
    assert old_style.dist_coeffs.shape == (5,)
    assert CameraModel("c", 640, 480, 500, 500, 320, 240).distortion == (0.0,) * 5
    fish = CameraModel("c", 640, 480, 500, 500, 320, 240, distortion_model="equidistant")
    assert fish.distortion == (0.0,) * 4
    assert FISHEYE_1.dist_coeffs.tolist() == [-0.0229515, 0.01625, -0.00961832, 0.00176252]
    assert isinstance(FISHEYE_1.distortion, tuple)


@pytest.mark.parametrize(
    ("model", "coeffs"),
    [
        ("radtan", (0.1, 0.2, 0.3)),
        ("radtan", (0.1,) * 8),
        ("equidistant", (0.1, 0.2, 0.3, 0.4, 0.5)),
        ("equidistant", (0.1, 0.2, 0.3)),
        ("radtan", (0.1, float("nan"), 0.0, 0.0, 0.0)),
    ],
)
def test_bad_coefficient_count_names_the_camera(model: str, coeffs: tuple) -> None:
    with pytest.raises(CalibrationError, match=r"camera 'left_cam'.*distortion") as e:
        CameraModel("left_cam", 640, 480, 500, 500, 320, 240, coeffs, distortion_model=model)
    assert "\n" not in str(e.value)


def test_unknown_model_names_the_camera() -> None:
    with pytest.raises(CalibrationError, match=r"camera 'left_cam'.*'rational_polynomial'") as e:
        CameraModel(
            "left_cam", 640, 480, 500, 500, 320, 240, (0.0,) * 8,
            distortion_model="rational_polynomial",
        )  # fmt: skip
    assert "\n" not in str(e.value)
