"""Calibration files -> :class:`~tagslam.core.camera.CameraModel`.

:func:`read_calibration` (and :func:`read_calibration_details`, which also gives the topics and
whatever else the file holds) reads every camera of a file, whatever its layout; the layout is
detected from the content, never from the file's extension. Layouts:

**Kalibr camchain YAML** (``kalibr_calibrate_cameras`` / ``kalibr_calibrate_imu_camera``)::

    cam0:
      camera_model: pinhole
      intrinsics: [fu, fv, pu, pv]                # px
      distortion_model: radtan                    # radtan | equidistant | none
      distortion_coeffs: [k1, k2, p1, p2]         # equidistant: [k1, k2, k3, k4]
      resolution: [1280, 1024]                    # [width, height] px
      rostopic: /cam0/image_raw                   # optional
      T_cam_imu: [[...4...], [...], [...], [...]] # optional, points IMU -> cam0
    cam1:
      ...
      T_cn_cnm1: [[...4...], ...]                 # points cam0 -> cam1 (camera n from n-1)

  Extrinsics: the robot frame is cam0's optical frame (``T_robot_cam0 = I``) unless cam0 has
  ``T_cam_imu``, in which case the robot frame is the IMU's (``T_robot_cam0 = inv(T_cam_imu)``).
  Camera n chains through its ``T_cn_cnm1``:
  ``T_robot_camN = T_robot_cam(N-1) @ inv(T_cn_cnm1)``. A camera n > 0 without ``T_cn_cnm1``
  uses ``inv(T_cam_imu)`` when it and cam0 both have one, else identity (logged).

**TagSLAM cameras.yaml**: the Kalibr keys plus ``tagtopic`` (the detections' topic) and
``rig_body`` (the body the camera is mounted on); its extrinsics live in ``camera_poses.yaml``
(:func:`read_camera_poses`), so ``T_robot_cam`` is identity unless the file has Kalibr ones::

    cam0:
      camera_model: pinhole
      intrinsics: [465.609, 465.632, 622.637, 513.902]
      distortion_model: equidistant
      distortion_coeffs: [-0.0229515, 0.01625, -0.00961832, 0.00176252]
      resolution: [1280, 1024]
      rostopic: /pg_16061245/image_raw
      tagtopic: /pg_16061245/tags
      rig_body: rig

**ROS camera_info YAML** (``camera_calibration_parsers``, what ``cameracalibrator`` saves)::

    image_width: 640
    image_height: 480
    camera_name: narrow_stereo                    # the camera's name (default cam0)
    camera_matrix: {rows: 3, cols: 3, data: [fx, 0, cx, 0, fy, cy, 0, 0, 1]}
    distortion_model: plumb_bob                   # plumb_bob | equidistant
    distortion_coefficients: {rows: 1, cols: 5, data: [k1, k2, p1, p2, k3]}
    rectification_matrix: {rows: 3, cols: 3, data: [...]}
    projection_matrix: {rows: 3, cols: 4, data: [...]}

  ``rational_polynomial`` (8 coefficients) is not supported.

**OpenCV FileStorage**, YAML (``%YAML:1.0`` first) or XML (``<opencv_storage>``), read with
``cv2.FileStorage``::

    %YAML:1.0
    image_width: 640                              # or image_size: [640, 480]
    image_height: 480
    camera_matrix: !!opencv-matrix                # or K
       rows: 3
       cols: 3
       dt: d
       data: [fx, 0, cx, 0, fy, cy, 0, 0, 1]
    distortion_coefficients: !!opencv-matrix      # or dist_coeffs, D
       rows: 1
       cols: 5
       dt: d
       data: [k1, k2, p1, p2, k3]
    distortion_model: radtan                      # optional; or fisheye: 1 (cv2.fisheye)

  The image size is required (it is checked against the images). More than 5 coefficients
  (OpenCV's rational / thin-prism / tilted models) are accepted only when the extra ones are 0.

A plain-text 3x3 ``K`` is not a calibration file (it has no size and no distortion model);
:func:`camera_from_matrix_txt` builds a camera from one with the size given.

**TagSLAM camera_poses.yaml** (:func:`read_camera_poses`), the camera-on-body extrinsics::

    cam0:
      pose:
        position: {x: 0.10, y: 0, z: 0}           # m
        rotation: {x: -1.571, y: 0, z: 0}         # angle-axis (Rodrigues) vector, rad
        R: [1000000, 0, 0, ..., 1000000]          # 36 numbers, row by row

  ``R`` is *not* a covariance: TagSLAM (``pose_noise.cpp``, ``makeFromR`` / ``convertToR``)
  writes the upper-triangular square-root information matrix of GTSAM's Gaussian noise model,
  ``information = R^T R``, in GTSAM's Pose3 tangent order [rot; trans], row by row, and reads
  the 36 numbers back column by column (an Eigen map): tagslam reads them as TagSLAM does, so
  ``covariance = (R^T R)^-1`` with ``R`` the numbers taken column-major (for TagSLAM's own
  upper-triangular ``U`` written row by row that is ``(U U^T)^-1``: TagSLAM's solutions of
  test_4 and test_15 sit within that prior of their cameras, 0.5-35 in whitened cost, 13-633
  in ``(U^T U)^-1``'s). The usual ``R = 1e6 I`` means sigmas of 1e-6 rad and 1e-6 m
  (the camera is held fixed on its body). ``position_noise`` / ``rotation_noise`` (sigmas,
  m / rad) may stand instead of ``R``.

Every error is a one-line :class:`~tagslam.core.errors.CalibrationError` naming the file (and the
key path or camera). Keys a layout does not use are kept in ``CameraCalibration.extra``; those
it does not know are also named in one warning per file.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from tagslam.core.camera import EQUIDISTANT, RADTAN, CameraModel, canonical_distortion_model
from tagslam.core.errors import CalibrationError
from tagslam.core.geometry import inv_T, is_pose, make_T, orthonormalize, so3_exp

log = logging.getLogger(__name__)

_UNKNOWN_LAYOUT = (
    "not a calibration file tagslam knows "
    "(Kalibr camchain, TagSLAM cameras.yaml, ROS camera_info YAML, OpenCV FileStorage)"
)
_CAM_KEY = re.compile(r"^cam(\d+)$")
# Keys of one camera in a Kalibr / TagSLAM file: used ones, and known ones kept in ``extra``.
_CAMCHAIN_USED = {
    "camera_model",
    "intrinsics",
    "distortion_model",
    "distortion_coeffs",
    "resolution",
    "rostopic",
    "tagtopic",
    "rig_body",
    "T_cn_cnm1",
    "T_cam_imu",
}
_CAMCHAIN_KNOWN_UNUSED = {"cam_overlaps", "timeshift_cam_imu"}
_CAMERA_INFO_USED = {
    "image_width",
    "image_height",
    "camera_name",
    "camera_matrix",
    "distortion_model",
    "distortion_coefficients",
}
_CAMERA_INFO_KNOWN_UNUSED = {"rectification_matrix", "projection_matrix"}
_OPENCV_K = ("camera_matrix", "K")
_OPENCV_D = ("distortion_coefficients", "dist_coeffs", "distortion_coeffs", "D")
_OPENCV_USED = {
    *_OPENCV_K,
    *_OPENCV_D,
    "image_width",
    "image_height",
    "image_size",
    "distortion_model",
    "fisheye",
    "camera_name",
}
# What OpenCV's calibration sample writes besides the intrinsics.
_OPENCV_KNOWN_UNUSED = {
    "calibration_time",
    "calibration_date",
    "nr_of_frames",
    "nframes",
    "board_width",
    "board_height",
    "square_size",
    "fix_aspect_ratio",
    "flags",
    "flagValue",
    "avg_reprojection_error",
    "per_view_reprojection_errors",
    "extrinsic_parameters",
    "image_points",
    "grid_points",
    "aspectRatio",
}


@dataclass(frozen=True)
class CameraCalibration:
    """One camera of a calibration file, with what the file says about it besides the model.

    ``image_topic`` is Kalibr's / TagSLAM's ``rostopic``, ``tag_topic`` TagSLAM's ``tagtopic``,
    ``rig_body`` TagSLAM's body the camera is mounted on; None where the file has none.
    ``extra`` holds the keys the layout does not use, by name, as read.
    """

    camera: CameraModel
    image_topic: str | None = None
    tag_topic: str | None = None
    rig_body: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


# --- public functions ---------------------------------------------------------------------------


def read_calibration(path: Path) -> dict[str, CameraModel]:
    """Every camera in a calibration file, by name, whatever its layout (detected from content)."""
    return {name: c.camera for name, c in read_calibration_details(path).items()}


def read_calibration_details(path: Path) -> dict[str, CameraCalibration]:
    """Every camera in a calibration file with its topics, rig body and unused keys, by name.

    Cameras come in the file's order (Kalibr / TagSLAM: by index, cam0 first). See the module
    notes for the layouts and the extrinsics' conventions.
    """
    path = Path(path)
    text = _read_text(path)
    head = text.lstrip("\ufeff \t\r\n")
    if head.startswith("%YAML:") or "<opencv_storage>" in text or "!!opencv-matrix" in text:
        return _read_opencv(path)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise CalibrationError(f"{path}: not valid YAML ({_one_line(e)})") from None
    if isinstance(data, dict):
        if _is_camchain(data):
            return _read_camchain(path, data)
        if isinstance(data.get("camera_matrix"), dict) and (
            "image_width" in data or "distortion_coefficients" in data
        ):
            return _read_camera_info(path, data)
    raise CalibrationError(f"{path}: {_UNKNOWN_LAYOUT}")


def camera_info_text(cam: CameraModel, name: str = "cam0") -> str:
    """A ROS ``camera_info`` YAML of a radtan (plumb_bob) ``cam``, as :func:`read_calibration`
    reads it back (tests/test_images_video.py)."""
    K = [cam.fx, 0, cam.cx, 0, cam.fy, cam.cy, 0, 0, 1]
    return (
        f"image_width: {cam.width}\nimage_height: {cam.height}\ncamera_name: {name}\n"
        f"camera_matrix: {{rows: 3, cols: 3, data: {K}}}\ndistortion_model: plumb_bob\n"
        f"distortion_coefficients: {{rows: 1, cols: 5, data: {list(cam.distortion)}}}\n"
    )


def camera_from_matrix_txt(path: Path, width: int, height: int, name: str = "cam0") -> CameraModel:
    """A distortion-free camera from a plain-text 3x3 ``K`` (3 rows of 3 numbers) and a size.

    ``T_robot_cam`` is identity. The file carries no size and no distortion, hence the arguments.
    """
    path = Path(path)
    _read_text(path)
    try:
        K = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise CalibrationError(f"{path}: not a 3x3 matrix of numbers ({_one_line(e)})") from None
    if K.shape != (3, 3):
        raise CalibrationError(f"{path}: K must be 3x3, got shape {K.shape[0]}x{K.shape[1]}")
    intrinsics = _K_intrinsics(path, K, "K")
    return make_camera(path, name, int(width), int(height), intrinsics, (), RADTAN, np.eye(4))


def read_camera_poses(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    """TagSLAM's camera_poses.yaml: per camera ``(T_body_cam 4x4, covariance 6x6 or None)``.

    ``T_body_cam`` maps points from the camera's optical frame into the body's (TagSLAM's
    ``rig_body``) frame: ``position`` (m) is the translation and ``rotation`` the angle-axis
    (Rodrigues) vector (rad; ``rotvec`` accepted too). The covariance is in GTSAM's right
    tangent of ``T_body_cam``, order [rot; trans] as TagSLAM builds it (its default noise puts
    1/sigma_rot in the first three diagonal entries). From ``R``, TagSLAM's square-root
    information matrix (36 numbers, read column by column as TagSLAM reads them, see the module
    notes), it is ``(R^T R)^-1``; from ``rotation_noise`` / ``position_noise`` sigmas,
    ``diag(rot^2, pos^2)``; None when the pose has neither.
    """
    path = Path(path)
    text = _read_text(path)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise CalibrationError(f"{path}: not valid YAML ({_one_line(e)})") from None
    if not isinstance(data, dict) or not data:
        raise CalibrationError(
            f"{path}: not a TagSLAM camera_poses.yaml "
            "(expected cam0: {pose: {position, rotation, R}})"
        )
    out: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
    for name, entry in data.items():
        key = str(name)
        if not isinstance(entry, dict):
            raise CalibrationError(f"{path}: {key} must be a mapping with a 'pose'")
        pose = entry.get("pose", entry)
        where = f"{key}.pose" if "pose" in entry else key
        if not isinstance(pose, dict):
            raise CalibrationError(f"{path}: {where} must be a mapping (position, rotation, R)")
        position = _xyz(path, pose, "position", where)
        rot_key = "rotation" if "rotation" in pose or "rotvec" not in pose else "rotvec"
        rotation = _xyz(path, pose, rot_key, where)
        T = make_T(so3_exp(rotation), position)
        out[key] = (T, _pose_covariance(path, pose, where))
    return out


# --- layouts ------------------------------------------------------------------------------------


def _is_camchain(data: dict) -> bool:
    return any(
        _CAM_KEY.match(str(k)) and isinstance(v, dict) and "intrinsics" in v
        for k, v in data.items()
    )


def _read_camchain(path: Path, data: dict) -> dict[str, CameraCalibration]:
    cams = sorted(
        ((int(m.group(1)), str(k)) for k in data if (m := _CAM_KEY.match(str(k)))),
        key=lambda t: t[0],
    )
    tagslam = any(
        isinstance(data[k], dict) and ("tagtopic" in data[k] or "rig_body" in data[k])
        for _, k in cams
    )
    unknown: dict[str, list[str]] = {}
    for k in data:
        if not _CAM_KEY.match(str(k)):
            unknown.setdefault(str(k), []).append("top level")

    out: dict[str, CameraCalibration] = {}
    chain = _Chain(first=cams[0][0])
    for index, name in cams:
        d = data[name]
        if not isinstance(d, dict):
            raise CalibrationError(f"{path}: {name} must be a mapping of camera keys")
        intrinsics, w, h, dist_model, coeffs = _camchain_intrinsics(path, name, d)
        T_robot_cam = chain.T_robot_cam(path, name, index, d)
        camera = make_camera(path, name, w, h, intrinsics, coeffs, dist_model, T_robot_cam)
        extra = {k: v for k, v in d.items() if k not in _CAMCHAIN_USED}
        for k in extra:
            if k not in _CAMCHAIN_KNOWN_UNUSED:
                unknown.setdefault(str(k), []).append(name)
        out[name] = CameraCalibration(
            camera=camera,
            image_topic=_optional_str(d.get("rostopic")),
            tag_topic=_optional_str(d.get("tagtopic")),
            rig_body=_optional_str(d.get("rig_body")),
            extra=extra,
        )

    if chain.no_extrinsics:
        if tagslam:
            log.info(
                "%s: no extrinsics for %s in the file: T_robot_cam = identity "
                "(TagSLAM keeps them in camera_poses.yaml)",
                path,
                ", ".join(chain.no_extrinsics),
            )
        else:
            log.warning(
                "%s: %s have no T_cn_cnm1 (nor T_cam_imu): T_robot_cam = identity",
                path,
                ", ".join(chain.no_extrinsics),
            )
    _warn_unknown(path, "TagSLAM cameras.yaml" if tagslam else "Kalibr camchain", unknown)
    return out


def _camchain_intrinsics(
    path: Path, name: str, d: dict
) -> tuple[list[float], int, int, str, list[float]]:
    """One Kalibr camera's (intrinsics [fu, fv, pu, pv] px, width, height, distortion model,
    coefficients); ``distortion_model: none`` is radtan without coefficients."""
    model = str(d.get("camera_model", "pinhole"))
    if model != "pinhole":
        raise CalibrationError(
            f"{path}: {name}.camera_model '{model}' is not supported (pinhole only)"
        )
    intrinsics = _numbers(path, _require(path, d, "intrinsics", name), f"{name}.intrinsics", 4)
    w, h = _numbers(path, _require(path, d, "resolution", name), f"{name}.resolution", 2)
    dist_model = str(_require(path, d, "distortion_model", name))
    coeffs = _numbers(path, d.get("distortion_coeffs", []), f"{name}.distortion_coeffs", None)
    if dist_model.strip().lower() == "none":
        if any(c != 0.0 for c in coeffs):
            raise CalibrationError(
                f"{path}: {name}.distortion_model is 'none' but distortion_coeffs are {coeffs}"
            )
        dist_model, coeffs = RADTAN, []
    elif "distortion_coeffs" not in d:
        raise CalibrationError(f"{path}: {name}.distortion_coeffs is missing")
    return intrinsics, int(w), int(h), dist_model, coeffs


@dataclass
class _Chain:
    """A Kalibr file's extrinsics, camera by camera in index order (see the module notes).

    ``first`` is the lowest camera index (the robot frame, or the IMU's when it has
    ``T_cam_imu``); ``no_extrinsics`` collects the other cameras that had none.
    """

    first: int
    T_robot_prev: np.ndarray | None = None
    index_prev: int | None = None
    imu_robot: bool = False
    no_extrinsics: list[str] = field(default_factory=list)

    def T_robot_cam(self, path: Path, name: str, index: int, d: dict) -> np.ndarray:
        """``T_robot_cam`` (4x4, rotation orthonormalised) of camera ``index`` called ``name``."""
        if "T_cn_cnm1" in d and index > 0:
            if self.T_robot_prev is None or self.index_prev != index - 1:
                raise CalibrationError(
                    f"{path}: {name}.T_cn_cnm1 chains from cam{index - 1}, "
                    "which the file does not have"
                )
            T_cn_cnm1 = _transform(path, d["T_cn_cnm1"], f"{name}.T_cn_cnm1")
            T_robot_cam = self.T_robot_prev @ inv_T(T_cn_cnm1)
        elif "T_cam_imu" in d and (index == self.first or self.imu_robot):
            T_robot_cam = inv_T(_transform(path, d["T_cam_imu"], f"{name}.T_cam_imu"))
            self.imu_robot = self.imu_robot or index == self.first
        else:
            T_robot_cam = np.eye(4)
            if index != self.first:
                self.no_extrinsics.append(name)
        T_robot_cam[:3, :3] = orthonormalize(T_robot_cam[:3, :3])
        self.T_robot_prev, self.index_prev = T_robot_cam, index
        return T_robot_cam


def _read_camera_info(path: Path, data: dict) -> dict[str, CameraCalibration]:
    name = str(data.get("camera_name") or "cam0")
    w = _number(path, _require(path, data, "image_width"), "image_width")
    h = _number(path, _require(path, data, "image_height"), "image_height")
    K = _ros_matrix(path, data["camera_matrix"], "camera_matrix", (3, 3))
    model = str(_require(path, data, "distortion_model"))
    if model.strip().lower() == "rational_polynomial":
        raise CalibrationError(
            f"{path}: distortion_model 'rational_polynomial' is not supported "
            "(radtan/plumb_bob or equidistant); recalibrate with plumb_bob"
        )
    model = canonical_distortion_model(model, str(path))
    dist = _require(path, data, "distortion_coefficients")
    if not isinstance(dist, dict):
        raise CalibrationError(f"{path}: distortion_coefficients must be a mapping with 'data'")
    where = "distortion_coefficients.data"
    coeffs = _numbers(path, _require(path, dist, "data", "distortion_coefficients"), where, None)
    coeffs = _trim_coefficients(path, coeffs, model, where)
    intrinsics = _K_intrinsics(path, K, "camera_matrix")
    camera = make_camera(path, name, int(w), int(h), intrinsics, coeffs, model, np.eye(4))
    extra = {k: v for k, v in data.items() if k not in _CAMERA_INFO_USED}
    _warn_unknown(
        path,
        "ROS camera_info",
        {k: [name] for k in extra if k not in _CAMERA_INFO_KNOWN_UNUSED},
    )
    return {name: CameraCalibration(camera=camera, extra=extra)}


def _read_opencv(path: Path) -> dict[str, CameraCalibration]:
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as e:
        why = _one_line(e)
        raise CalibrationError(f"{path}: OpenCV cannot read this FileStorage ({why})") from None
    if not fs.isOpened():
        raise CalibrationError(f"{path}: OpenCV cannot open this FileStorage")
    try:
        keys = list(fs.root().keys())
        k_name, k_node = _fs_node(fs, *_OPENCV_K)
        if k_node is None:
            raise CalibrationError(f"{path}: camera_matrix (or K) is missing")
        K = _fs_matrix(path, k_node, k_name or "camera_matrix")
        if K.size != 9:
            raise CalibrationError(f"{path}: {k_name} must be 3x3, got {K.size} values")
        K = K.reshape(3, 3)
        d_name, d_node = _fs_node(fs, *_OPENCV_D)
        coeffs: list[float] = []
        if d_node is not None:
            coeffs = [float(c) for c in _fs_matrix(path, d_node, d_name or "D").ravel()]
        w, h = _opencv_image_size(path, fs)
        model = _opencv_distortion_model(path, fs, len(coeffs))
        coeffs = _trim_coefficients(path, coeffs, model, d_name or "distortion_coefficients")
        _, n_node = _fs_node(fs, "camera_name")
        name = (n_node.string() if n_node is not None and n_node.isString() else "") or "cam0"
        intrinsics = _K_intrinsics(path, K, k_name or "K")
        camera = make_camera(path, name, int(w), int(h), intrinsics, coeffs, model, np.eye(4))
        extra = {k: _fs_value(fs.getNode(k)) for k in keys if k not in _OPENCV_USED}
    finally:
        fs.release()
    unknown = {k: [name] for k in extra if k not in _OPENCV_KNOWN_UNUSED}
    _warn_unknown(path, "OpenCV FileStorage", unknown)
    return {name: CameraCalibration(camera=camera, extra=extra)}


def _fs_node(fs: cv2.FileStorage, *names: str) -> tuple[str | None, Any]:
    """The first of ``names`` that the FileStorage has with a value, and its node."""
    for n in names:
        nd = fs.getNode(n)
        if not nd.empty() and not nd.isNone():
            return n, nd
    return None, None


def _opencv_image_size(path: Path, fs: cv2.FileStorage) -> tuple[float, float]:
    """(width, height) px from image_width and image_height, or image_size."""
    _, iw = _fs_node(fs, "image_width")
    _, ih = _fs_node(fs, "image_height")
    _, isize = _fs_node(fs, "image_size")
    if iw is not None and ih is not None:
        return iw.real(), ih.real()
    if isize is not None:
        size = _fs_matrix(path, isize, "image_size").ravel()
        if size.size != 2:
            raise CalibrationError(
                f"{path}: image_size must be [width, height], got {size.tolist()}"
            )
        return float(size[0]), float(size[1])
    raise CalibrationError(
        f"{path}: the image size is missing (image_width and image_height, or image_size): "
        "it is needed to check the calibration against the images"
    )


def _opencv_distortion_model(path: Path, fs: cv2.FileStorage, n_coeffs: int) -> str:
    """radtan or equidistant: ``distortion_model``, else ``fisheye`` (cv2.fisheye), else
    radtan (with a warning when its 4 coefficients could be cv2.fisheye's)."""
    _, m_node = _fs_node(fs, "distortion_model")
    _, f_node = _fs_node(fs, "fisheye")
    if m_node is not None:
        model_name = m_node.string() if m_node.isString() else str(m_node.real())
        if model_name.strip().lower() == "rational_polynomial":
            raise CalibrationError(
                f"{path}: distortion_model 'rational_polynomial' is not supported "
                "(radtan or equidistant)"
            )
        return canonical_distortion_model(model_name, str(path))
    if f_node is not None:
        return EQUIDISTANT if f_node.real() != 0 else RADTAN
    if n_coeffs == 4:
        log.warning(
            "%s: 4 distortion coefficients and no distortion_model: read as radtan "
            "[k1, k2, p1, p2]; add 'fisheye: 1' if they are cv2.fisheye's [k1, k2, k3, k4]",
            path,
        )
    return RADTAN


# --- helpers ------------------------------------------------------------------------------------


def _one_line(e: BaseException | str) -> str:
    return " ".join(str(e).split())


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise CalibrationError(f"{path}: no such calibration file") from None
    except OSError as e:
        raise CalibrationError(f"{path}: cannot read ({_one_line(e.strerror or e)})") from None


def _require(path: Path, d: dict, key: str, parent: str = "") -> Any:
    if key not in d or d[key] is None:
        where = f"{parent}.{key}" if parent else key
        raise CalibrationError(f"{path}: {where} is missing")
    return d[key]


def _number(path: Path, value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise CalibrationError(f"{path}: {where} must be a finite number, got {value!r}")
    return float(value)


def _numbers(path: Path, value: Any, where: str, n: int | None) -> list[float]:
    if not isinstance(value, (list, tuple)):
        raise CalibrationError(f"{path}: {where} must be a list of numbers, got {value!r}")
    nums = [_number(path, v, where) for v in value]
    if n is not None and len(nums) != n:
        raise CalibrationError(f"{path}: {where} must have {n} numbers, got {len(nums)}")
    return nums


def _transform(path: Path, value: Any, where: str) -> np.ndarray:
    rows = value if isinstance(value, (list, tuple)) else None
    if (
        rows is None
        or len(rows) != 4
        or not all(isinstance(r, (list, tuple)) and len(r) == 4 for r in rows)
    ):
        raise CalibrationError(f"{path}: {where} must be a 4x4 matrix (4 rows of 4 numbers)")
    T = np.array([_numbers(path, r, where, 4) for r in rows])
    if not is_pose(T, tol=1e-4):
        raise CalibrationError(
            f"{path}: {where} is not a rigid transform "
            "(rotation part not orthonormal, or last row not 0 0 0 1)"
        )
    T[:3, :3] = orthonormalize(T[:3, :3])
    return T


def _ros_matrix(path: Path, value: Any, where: str, shape: tuple[int, int]) -> np.ndarray:
    if not isinstance(value, dict):
        raise CalibrationError(f"{path}: {where} must be a mapping with rows, cols, data")
    n = shape[0] * shape[1]
    data = _numbers(path, _require(path, value, "data", where), f"{where}.data", n)
    return np.array(data).reshape(shape)


def _K_intrinsics(path: Path, K: np.ndarray, where: str) -> tuple[float, float, float, float]:
    if not np.isfinite(K).all():
        raise CalibrationError(f"{path}: {where} has non-finite entries")
    if abs(K[0, 1]) > 1e-9 * max(abs(K[0, 0]), 1.0):
        raise CalibrationError(
            f"{path}: {where} has a skew K[0][1] = {K[0, 1]:g}; tagslam's camera model has none"
        )
    if np.abs(K[1, 0]) > 0 or np.abs(K[2] - [0.0, 0.0, 1.0]).max() > 1e-12:
        raise CalibrationError(
            f"{path}: {where} is not a camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]"
        )
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])


def _trim_coefficients(path: Path, coeffs: list[float], model: str, where: str) -> list[float]:
    """OpenCV pads to 8, 12 or 14 coefficients; only zeros beyond the model's own are dropped."""
    if model == RADTAN and len(coeffs) > 5:
        if any(c != 0.0 for c in coeffs[5:]):
            raise CalibrationError(
                f"{path}: {where} has {len(coeffs)} coefficients with non-zero k4..: OpenCV's "
                "rational / thin-prism / tilted models are not supported "
                "(radtan [k1, k2, p1, p2, k3])"
            )
        return coeffs[:5]
    return coeffs


def make_camera(
    path: Path,
    name: str,
    width: int,
    height: int,
    intrinsics: tuple[float, float, float, float] | list[float],
    coeffs: Iterable[float],
    model: str,
    T_robot_cam: np.ndarray,
) -> CameraModel:
    """A CameraModel (``coeffs`` in OpenCV's order), or a one-line CalibrationError that names
    ``path``."""
    fx, fy, cx, cy = intrinsics
    try:
        return CameraModel(
            name=name,
            width=width,
            height=height,
            fx=fx,
            fy=fy,
            cx=cx,
            cy=cy,
            distortion=tuple(coeffs),
            T_robot_cam=T_robot_cam,
            distortion_model=model,
        )
    except CalibrationError as e:
        raise CalibrationError(f"{path}: {e}") from None


def _optional_str(value: Any) -> str | None:
    return None if value is None else str(value)


def _warn_unknown(path: Path, layout: str, unknown: dict[str, list[str]]) -> None:
    if unknown:
        named = ", ".join(f"{k} ({', '.join(v)})" for k, v in sorted(unknown.items()))
        log.warning(
            "%s (%s): keys tagslam does not use, kept in CameraCalibration.extra: %s",
            path,
            layout,
            named,
        )


def _fs_matrix(path: Path, nd: Any, where: str) -> np.ndarray:
    m = nd.mat()
    if m is None:
        if nd.isSeq():
            vals = [nd.at(i).real() for i in range(nd.size())]
            return np.asarray(vals, dtype=np.float64)
        if nd.isInt() or nd.isReal():
            return np.asarray([nd.real()], dtype=np.float64)
        raise CalibrationError(f"{path}: {where} is not a matrix or a list of numbers")
    return np.asarray(m, dtype=np.float64)


def _fs_value(nd: Any) -> Any:
    """A FileNode as plain Python, for ``extra``."""
    if nd.isString():
        return nd.string()
    if nd.isInt():
        return int(nd.real())
    if nd.isReal():
        return nd.real()
    m = nd.mat() if nd.isMap() else None
    if m is not None:
        return np.asarray(m)
    if nd.isSeq():
        return [_fs_value(nd.at(i)) for i in range(nd.size())]
    if nd.isMap():
        return {k: _fs_value(nd.getNode(k)) for k in nd.keys()}
    return None


def _xyz(path: Path, pose: dict, key: str, where: str) -> np.ndarray:
    v = _require(path, pose, key, where)
    if not isinstance(v, dict):
        raise CalibrationError(f"{path}: {where}.{key} must be a mapping {{x, y, z}}")
    return np.array(
        [_number(path, _require(path, v, a, f"{where}.{key}"), f"{where}.{key}.{a}") for a in "xyz"]
    )


def _pose_covariance(path: Path, pose: dict, where: str) -> np.ndarray | None:
    if "R" in pose:
        # column-major, as TagSLAM's Eigen map reads it (tests/test_calibration.py)
        R = np.array(_numbers(path, pose["R"], f"{where}.R", 36)).reshape(6, 6, order="F")
        info = R.T @ R
        if np.linalg.cond(info) > 1e30 or not np.isfinite(info).all():
            raise CalibrationError(
                f"{path}: {where}.R is singular (it is a square-root information matrix)"
            )
        cov = np.linalg.inv(info)
        return 0.5 * (cov + cov.T)
    if "rotation_noise" in pose and "position_noise" in pose:
        rot = _xyz(path, pose, "rotation_noise", where)
        pos = _xyz(path, pose, "position_noise", where)
        return np.diag(np.concatenate([rot, pos]) ** 2)
    return None
