"""Calibration files of every layout -> CameraModel; TagSLAM camera_poses.yaml."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from conftest import shared_data
from tagslam.core import geometry as g
from tagslam.core.errors import CalibrationError
from tagslam.io.calibration import (
    CameraCalibration,
    camera_from_matrix_txt,
    read_calibration,
    read_calibration_details,
    read_camera_poses,
)

TAGSLAM_TESTS = ("test_1", "test_2", "test_7", "test_16", "test_22")


ZERO = {"x": 0, "y": 0, "z": 0}


def T_list(T: np.ndarray) -> list[list[float]]:
    return [[float(v) for v in row] for row in T]


def write_yaml(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def one_line_error(fn, *args, match: str) -> CalibrationError:
    with pytest.raises(CalibrationError, match=match) as e:
        fn(*args)
    assert "\n" not in str(e.value)
    return e.value


# Kalibr-style extrinsics: points of camera n-1 into camera n, and of the IMU into cam0.
T_C1_C0 = g.make_T(g.rpy_to_R(0.01, -0.02, 0.03), [-0.12, 0.001, 0.002])
T_C2_C1 = g.make_T(g.rpy_to_R(-0.2, 0.1, 1.2), [0.05, -0.3, 0.01])
T_CAM_IMU = g.make_T(g.rpy_to_R(-np.pi / 2, 0.0, -np.pi / 2), [0.01, 0.02, -0.03])


def kalibr_cam(index: int, model: str = "radtan") -> dict:
    coeffs = [-0.28, 0.07, 0.0002, 1.5e-05] if model == "radtan" else [0.01, -0.002, 0.0003, -4e-05]
    return {
        "camera_model": "pinhole",
        "intrinsics": [461.6 + index, 460.2, 363.0, 248.1 - index],
        "distortion_model": model,
        "distortion_coeffs": coeffs,
        "resolution": [752, 480],
        "rostopic": f"/cam{index}/image_raw",
    }


# --- Kalibr camchain ------------------------------------------------------------------------


def test_kalibr_camchain_chains_T_cn_cnm1(tmp_path: Path) -> None:
    cam0, cam1, cam2 = kalibr_cam(0), kalibr_cam(1, "equidistant"), kalibr_cam(2)
    cam1["T_cn_cnm1"] = T_list(T_C1_C0)
    cam2["T_cn_cnm1"] = T_list(T_C2_C1)
    cam0["cam_overlaps"], cam1["cam_overlaps"] = [1], [0, 2]
    path = write_yaml(tmp_path / "camchain.yaml", {"cam0": cam0, "cam1": cam1, "cam2": cam2})

    cams = read_calibration(path)
    assert list(cams) == ["cam0", "cam1", "cam2"]
    c0, c1 = cams["cam0"], cams["cam1"]
    assert (c0.fx, c0.fy, c0.cx, c0.cy) == (461.6, 460.2, 363.0, 248.1)
    assert (c1.width, c1.height) == (752, 480)
    assert c0.distortion_model == "radtan" and c0.distortion == (-0.28, 0.07, 0.0002, 1.5e-05, 0.0)
    assert c1.distortion_model == "equidistant" and c1.distortion == (0.01, -0.002, 0.0003, -4e-05)
    assert np.array_equal(c0.T_robot_cam, np.eye(4))
    np.testing.assert_allclose(c1.T_robot_cam, g.inv_T(T_C1_C0), atol=1e-12)
    T_robot_cam2 = g.inv_T(T_C1_C0) @ g.inv_T(T_C2_C1)
    np.testing.assert_allclose(cams["cam2"].T_robot_cam, T_robot_cam2, atol=1e-12)
    # A point in cam0 maps to cam2 through the chain.
    p0 = np.array([[0.3, -0.1, 2.0]])
    p2 = g.transform_points(T_C2_C1 @ T_C1_C0, p0)
    via_robot = g.transform_points(g.inv_T(cams["cam2"].T_robot_cam), p0)
    np.testing.assert_allclose(via_robot, p2, atol=1e-12)

    details = read_calibration_details(path)
    assert details["cam1"].image_topic == "/cam1/image_raw"
    assert details["cam1"].tag_topic is None and details["cam1"].rig_body is None
    assert details["cam1"].extra == {"cam_overlaps": [0, 2]}


def test_kalibr_imu_camchain_puts_the_robot_at_the_imu(tmp_path: Path) -> None:
    cam0, cam1 = kalibr_cam(0), kalibr_cam(1)
    cam0["T_cam_imu"] = T_list(T_CAM_IMU)
    cam0["timeshift_cam_imu"] = 0.002
    cam1["T_cn_cnm1"] = T_list(T_C1_C0)
    cam1["T_cam_imu"] = T_list(T_C1_C0 @ T_CAM_IMU)
    cams = read_calibration(write_yaml(tmp_path / "imucam.yaml", {"cam0": cam0, "cam1": cam1}))
    np.testing.assert_allclose(cams["cam0"].T_robot_cam, g.inv_T(T_CAM_IMU), atol=1e-12)
    expected = g.inv_T(T_CAM_IMU) @ g.inv_T(T_C1_C0)
    np.testing.assert_allclose(cams["cam1"].T_robot_cam, expected, atol=1e-12)


def test_kalibr_camera_without_extrinsics_is_identity_and_logged(tmp_path: Path, caplog) -> None:
    path = write_yaml(tmp_path / "c.yaml", {"cam0": kalibr_cam(0), "cam1": kalibr_cam(1)})
    with caplog.at_level(logging.WARNING, logger="tagslam.io.calibration"):
        cams = read_calibration(path)
    assert np.array_equal(cams["cam1"].T_robot_cam, np.eye(4))
    assert any("cam1" in r.message and "T_cn_cnm1" in r.message for r in caplog.records)


def test_kalibr_errors_name_file_and_key(tmp_path: Path) -> None:
    cam = kalibr_cam(0)
    del cam["resolution"]
    path = write_yaml(tmp_path / "nores.yaml", {"cam0": cam})
    one_line_error(read_calibration, path, match=r"nores\.yaml: cam0\.resolution is missing")

    cam = kalibr_cam(0)
    cam["distortion_coeffs"] = [0.1, 0.2, 0.3]
    path = write_yaml(tmp_path / "badd.yaml", {"cam0": cam})
    one_line_error(read_calibration, path, match=r"badd\.yaml: camera 'cam0': radtan distortion")

    cam = kalibr_cam(0, "equidistant")
    cam["distortion_coeffs"] = [0.1, 0.2, 0.3, 0.4, 0.5]
    path = write_yaml(tmp_path / "bade.yaml", {"cam0": cam})
    one_line_error(read_calibration, path, match=r"bade\.yaml: camera 'cam0': equidistant")

    cam = kalibr_cam(0)
    cam["camera_model"] = "omni"
    path = write_yaml(tmp_path / "omni.yaml", {"cam0": cam})
    one_line_error(read_calibration, path, match=r"omni\.yaml: cam0\.camera_model 'omni'")

    cam0, cam1 = kalibr_cam(0), kalibr_cam(1)
    cam1["T_cn_cnm1"] = [[1, 0, 0], [0, 1, 0]]
    path = write_yaml(tmp_path / "badT.yaml", {"cam0": cam0, "cam1": cam1})
    one_line_error(read_calibration, path, match=r"badT\.yaml: cam1\.T_cn_cnm1 must be a 4x4")


# --- TagSLAM cameras.yaml ---------------------------------------------------------------------


def test_tagslam_cameras_yaml_topics_and_extra_keys(tmp_path: Path, caplog) -> None:
    cam0 = kalibr_cam(0, "equidistant") | {"tagtopic": "/cam0/tags", "rig_body": "rig"}
    cam1 = kalibr_cam(1) | {"tagtopic": "/cam1/tags", "rig_body": "rig", "wiggle_rotation": 0.01}
    cam1["serial"] = "16061369"
    path = write_yaml(tmp_path / "cameras.yaml", {"cam0": cam0, "cam1": cam1})
    with caplog.at_level(logging.WARNING, logger="tagslam.io.calibration"):
        details = read_calibration_details(path)
    d1 = details["cam1"]
    assert isinstance(d1, CameraCalibration)
    assert (d1.image_topic, d1.tag_topic, d1.rig_body) == ("/cam1/image_raw", "/cam1/tags", "rig")
    assert d1.extra == {"wiggle_rotation": 0.01, "serial": "16061369"}
    assert details["cam0"].camera.distortion_model == "equidistant"
    warnings = [r.message for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1
    assert "wiggle_rotation (cam1)" in warnings[0] and "serial (cam1)" in warnings[0]


@pytest.mark.parametrize("test", TAGSLAM_TESTS)
def test_real_tagslam_cameras_read(test: str) -> None:
    path = shared_data("tagslam_test", test, "cameras.yaml")
    details = read_calibration_details(path)
    assert details and all(name.startswith("cam") for name in details)
    for name, d in details.items():
        assert d.camera.name == name
        assert d.image_topic and d.tag_topic and d.rig_body
        assert d.camera.distortion_model in ("radtan", "equidistant")


def test_real_tagslam_test_1_is_equidistant() -> None:
    cam = read_calibration(shared_data("tagslam_test", "test_1", "cameras.yaml"))["cam0"]
    assert cam.distortion_model == "equidistant"
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (465.609, 465.632, 622.637, 513.902)
    assert cam.distortion == (-0.0229515, 0.01625, -0.00961832, 0.00176252)
    assert (cam.width, cam.height) == (1280, 1024)


def test_real_tagslam_test_16_is_radtan() -> None:
    details = read_calibration_details(shared_data("tagslam_test", "test_16", "cameras.yaml"))
    cam = details["cam0"].camera
    assert cam.distortion_model == "radtan"
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (1506.9, 1506.28, 641.176, 524.495)
    assert cam.distortion == (-0.233024, 0.217972, 0.000104351, -9.65731e-05, -0.0913426)
    assert details["cam0"].rig_body == "cam_rig"
    assert details["cam0"].tag_topic == "/detector/tags"


def test_real_tagslam_test_7_has_four_cameras_and_warns_once(caplog) -> None:
    path = shared_data("tagslam_test", "test_7", "cameras.yaml")
    with caplog.at_level(logging.WARNING, logger="tagslam.io.calibration"):
        details = read_calibration_details(path)
    assert list(details) == ["cam0", "cam1", "cam2", "cam3"]
    assert details["cam2"].extra == {"wiggle_rotation": 0.01, "wiggle_translation": 0.01}
    warnings = [r.message for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "wiggle_translation" in warnings[0]


# --- TagSLAM camera_poses.yaml ----------------------------------------------------------------


def test_real_camera_poses_test_2() -> None:
    poses = read_camera_poses(shared_data("tagslam_test", "test_2", "camera_poses.yaml"))
    assert list(poses) == ["cam0"]
    T, cov = poses["cam0"]
    assert np.array_equal(T, np.eye(4))
    # R = 1e6 I is a square-root information: sigmas of 1e-6 rad and 1e-6 m.
    assert cov is not None
    np.testing.assert_allclose(cov, 1e-12 * np.eye(6), rtol=1e-12)


def test_real_camera_poses_test_16_is_rotated_and_offset() -> None:
    T, _ = read_camera_poses(shared_data("tagslam_test", "test_16", "camera_poses.yaml"))["cam0"]
    np.testing.assert_allclose(T, g.make_T(g.rot_x(-1.571), [0.10, 0.0, 0.0]), atol=1e-15)
    # The camera looks along the body's +y, its image "down" is the body's -z.
    np.testing.assert_allclose(T[:3, 2], [0.0, 1.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(T[:3, 1], [0.0, 0.0, -1.0], atol=1e-3)


ZERO_POSE = {"position": {"x": 0, "y": 0, "z": 0}, "rotation": {"x": 0, "y": 0, "z": 0}}


def test_camera_poses_sqrt_information_round_trip(tmp_path: Path) -> None:
    # A full covariance in [rot; trans]: TagSLAM writes R = upper Cholesky factor of its inverse.
    A = np.random.default_rng(3).normal(size=(6, 6))
    sig = np.array([0.01, 0.02, 0.03, 0.1, 0.2, 0.3])
    corr = A @ A.T + 6 * np.eye(6)
    d = np.sqrt(np.diag(corr))
    cov = (corr / np.outer(d, d)) * np.outer(sig, sig)
    U = np.linalg.cholesky(np.linalg.inv(cov)).T  # info = U^T U, U upper triangular
    rvec = [0.1, -0.2, 0.3]
    text = {
        "cam1": {
            "pose": {
                "position": {"x": 1.0, "y": -2.0, "z": 0.5},
                "rotation": dict(zip("xyz", rvec, strict=True)),
                # column by column, as TagSLAM reads it back
                "R": [float(v) for v in U.ravel(order="F")],
            }
        },
        "cam2": {
            "pose": {
                "position": {"x": 0, "y": 0, "z": 0},
                "rotation": {"x": 0, "y": 0, "z": 0},
                "position_noise": {"x": 0.1, "y": 0.2, "z": 0.3},
                "rotation_noise": {"x": 0.01, "y": 0.02, "z": 0.03},
            }
        },
        "cam3": {"pose": {"position": {"x": 0, "y": 0, "z": 1}, "rotation": ZERO}},
    }
    poses = read_camera_poses(write_yaml(tmp_path / "camera_poses.yaml", text))
    T1, cov1 = poses["cam1"]
    assert cov1 is not None and poses["cam2"][1] is not None
    np.testing.assert_allclose(T1, g.make_T(g.so3_exp(rvec), [1.0, -2.0, 0.5]), atol=1e-15)
    np.testing.assert_allclose(cov1, cov, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(poses["cam2"][1], np.diag(sig**2), rtol=1e-12)
    # TagSLAM's own file (U row by row) reads as TagSLAM reads it: (U U^T)^-1
    row_major = {"cam1": {"pose": {**ZERO_POSE, "R": [float(v) for v in U.ravel()]}}}
    again = read_camera_poses(write_yaml(tmp_path / "row_major.yaml", row_major))["cam1"][1]
    assert again is not None
    assert np.allclose(again, np.linalg.inv(U @ U.T), rtol=1e-9, atol=1e-15)
    assert poses["cam3"][1] is None


def test_camera_poses_errors(tmp_path: Path) -> None:
    bad = {"cam0": {"pose": {"position": {"x": 0, "y": 0, "z": 0}}}}
    path = write_yaml(tmp_path / "p.yaml", bad)
    one_line_error(read_camera_poses, path, match=r"p\.yaml: cam0\.pose\.rotation is missing")
    bad = {"cam0": {"pose": {"position": {"x": 0, "y": 0}, "rotation": {"x": 0, "y": 0, "z": 0}}}}
    path = write_yaml(tmp_path / "q.yaml", bad)
    one_line_error(read_camera_poses, path, match=r"q\.yaml: cam0\.pose\.position\.z is missing")
    pose = {"position": ZERO, "rotation": ZERO, "R": [1.0] * 5}
    path = write_yaml(tmp_path / "r.yaml", {"cam0": {"pose": pose}})
    one_line_error(read_camera_poses, path, match=r"r\.yaml: cam0\.pose\.R must have 36 numbers")


# --- ROS camera_info --------------------------------------------------------------------------


K_ROS = [501.5, 0, 319.25, 0, 502.75, 241.5, 0, 0, 1]
P_ROS = [501.5, 0, 319.25, 0, 0, 502.75, 241.5, 0, 0, 0, 1, 0]


def camera_info(model: str, coeffs: list[float], name: str | None = "narrow_stereo") -> dict:
    d = {
        "image_width": 640,
        "image_height": 480,
        "camera_name": name,
        "camera_matrix": {"rows": 3, "cols": 3, "data": K_ROS},
        "distortion_model": model,
        "distortion_coefficients": {"rows": 1, "cols": len(coeffs), "data": coeffs},
        "rectification_matrix": {"rows": 3, "cols": 3, "data": [1, 0, 0, 0, 1, 0, 0, 0, 1]},
        "projection_matrix": {"rows": 3, "cols": 4, "data": P_ROS},
    }
    if name is None:
        del d["camera_name"]
    return d


def test_ros_camera_info_plumb_bob(tmp_path: Path, caplog) -> None:
    coeffs = [-0.2, 0.05, 0.001, -0.002, 0.0]
    path = write_yaml(tmp_path / "ost.yaml", camera_info("plumb_bob", coeffs))
    with caplog.at_level(logging.WARNING, logger="tagslam.io.calibration"):
        details = read_calibration_details(path)
    assert not caplog.records  # rectification / projection are known: kept, not warned about
    cam = details["narrow_stereo"].camera
    assert (cam.width, cam.height) == (640, 480)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (501.5, 502.75, 319.25, 241.5)
    assert cam.distortion_model == "radtan" and cam.distortion == tuple(coeffs)
    assert set(details["narrow_stereo"].extra) == {"rectification_matrix", "projection_matrix"}


def test_ros_camera_info_equidistant_default_name(tmp_path: Path) -> None:
    coeffs = [0.01, -0.02, 0.003, -0.0004]
    path = write_yaml(tmp_path / "fish.yaml", camera_info("equidistant", coeffs, name=None))
    cam = read_calibration(path)["cam0"]
    assert cam.distortion_model == "equidistant" and cam.distortion == tuple(coeffs)


def test_ros_camera_info_rational_polynomial_is_refused(tmp_path: Path) -> None:
    path = write_yaml(tmp_path / "rat.yaml", camera_info("rational_polynomial", [0.0] * 8))
    match = r"rat\.yaml: distortion_model 'rational_polynomial'"
    one_line_error(read_calibration, path, match=match)


# --- OpenCV FileStorage -----------------------------------------------------------------------


K_CV = np.array([[610.5, 0.0, 330.25], [0.0, 611.75, 242.5], [0.0, 0.0, 1.0]])


def write_fs(path: Path, entries: dict) -> Path:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for k, v in entries.items():
        fs.write(k, v)
    fs.release()
    return path


@pytest.mark.parametrize("suffix", [".yaml", ".xml", ".txt"])
def test_opencv_filestorage(tmp_path: Path, suffix: str) -> None:
    D = np.array([[0.1, -0.25, 0.001, 0.002, 0.05]])
    entries = {"image_width": 640, "image_height": 480, "camera_matrix": K_CV}
    entries |= {"distortion_coefficients": D, "avg_reprojection_error": 0.21}
    # FileStorage picks the format from the extension; .txt is written as XML by naming it.
    target = tmp_path / f"calib{suffix if suffix != '.txt' else '.xml'}"
    path = write_fs(target, entries)
    if suffix == ".txt":
        path = path.rename(tmp_path / "calib.txt")
    details = read_calibration_details(path)
    cam = details["cam0"].camera
    assert (cam.width, cam.height) == (640, 480)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (610.5, 611.75, 330.25, 242.5)
    assert cam.distortion_model == "radtan" and cam.distortion == tuple(D.ravel())
    assert details["cam0"].extra == {"avg_reprojection_error": 0.21}


def test_opencv_filestorage_fisheye_K_D_image_size(tmp_path: Path) -> None:
    D = np.array([[0.01], [-0.002], [0.0003], [-4e-05]])
    size = np.array([[800, 848]], dtype=np.float64)
    entries = {"image_size": size, "K": K_CV, "D": D, "fisheye": 1}
    cam = read_calibration(write_fs(tmp_path / "fish.yaml", entries))["cam0"]
    assert cam.distortion_model == "equidistant" and cam.distortion == tuple(D.ravel())
    assert (cam.width, cam.height) == (800, 848)
    entries = {"image_width": 8, "image_height": 6, "K": K_CV, "D": D}
    entries["distortion_model"] = "equidistant"
    assert read_calibration(write_fs(tmp_path / "fish2.yaml", entries))["cam0"].is_fisheye


def test_opencv_filestorage_padded_and_rational_coefficients(tmp_path: Path) -> None:
    padded = np.array([[0.1, -0.2, 0.001, 0.002, 0.03, 0.0, 0.0, 0.0]])
    entries = {"image_width": 640, "image_height": 480, "camera_matrix": K_CV}
    path = write_fs(tmp_path / "pad.yaml", entries | {"dist_coeffs": padded})
    cam = read_calibration(path)["cam0"]
    assert cam.distortion == (0.1, -0.2, 0.001, 0.002, 0.03)
    rational = padded.copy()
    rational[0, 5] = 0.4
    path = write_fs(tmp_path / "rat8.yaml", entries | {"dist_coeffs": rational})
    one_line_error(read_calibration, path, match=r"rat8\.yaml: dist_coeffs has 8 coefficients")


def test_opencv_filestorage_without_size_is_refused(tmp_path: Path) -> None:
    entries = {"camera_matrix": K_CV, "distortion_coefficients": np.zeros((1, 5))}
    path = write_fs(tmp_path / "nosize.yaml", entries)
    one_line_error(read_calibration, path, match=r"nosize\.yaml: the image size is missing")


# --- unknown layouts, plain K -----------------------------------------------------------------


def test_unknown_layout(tmp_path: Path) -> None:
    expected = (
        r"not a calibration file tagslam knows \(Kalibr camchain, TagSLAM cameras.yaml, "
        r"ROS camera_info YAML, OpenCV FileStorage\)"
    )
    for name, text in [
        ("a.yaml", "foo: 1\nbar: [1, 2]\n"),
        ("b.yaml", "- 1\n- 2\n"),
        ("K.txt", "500 0 320\n0 500 240\n0 0 1\n"),
        ("poses.yaml", "cam0:\n  pose:\n    position: {x: 0, y: 0, z: 0}\n"),
    ]:
        path = tmp_path / name
        path.write_text(text)
        e = one_line_error(read_calibration, path, match=expected)
        assert str(e).startswith(str(path))
    one_line_error(read_calibration, tmp_path / "absent.yaml", match=r"absent\.yaml: no such")
    (tmp_path / "bad.yaml").write_text("cam0: [1, 2\n  intrinsics: {\n")
    one_line_error(read_calibration, tmp_path / "bad.yaml", match=r"bad\.yaml: not valid YAML")


def test_camera_from_matrix_txt(tmp_path: Path) -> None:
    path = tmp_path / "camera_matrix.txt"
    path.write_text("1366.43 0 961.648\n0 1365.85 533.627\n0 0 1\n")
    cam = camera_from_matrix_txt(path, 1920, 1080)
    assert (cam.name, cam.width, cam.height) == ("cam0", 1920, 1080)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (1366.43, 1365.85, 961.648, 533.627)
    assert cam.distortion == (0.0,) * 5
    path.write_text("1 2 3\n4 5 6\n")
    match = r"camera_matrix\.txt: K must be 3x3"
    one_line_error(camera_from_matrix_txt, path, 640, 480, match=match)


def test_real_pytagmapper_camera_matrix_txt() -> None:
    path = shared_data("pytagmapper_table", "camera_matrix.txt")
    cam = camera_from_matrix_txt(path, 1920, 1080, name="table")
    assert (cam.fx, cam.cx) == (1366.43, 961.648)
    one_line_error(read_calibration, path, match="not a calibration file tagslam knows")
