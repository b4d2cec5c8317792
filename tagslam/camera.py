"""Camera model: pinhole with radial-tangential (OpenCV ``plumb_bob``) distortion.

Pixels are (u, v) with the origin at the centre of the top-left pixel (OpenCV). Distortion
coefficients are OpenCV's order ``[k1, k2, p1, p2, k3]``. Points are in the camera's optical
frame (x right, y down, z forward), metres. numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import CalibrationError
from .geometry import is_pose


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics, distortion, image size and mounting of one camera.

    ``T_robot_cam`` maps points from the camera's optical frame into the robot (base) frame.
    """

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    T_robot_cam: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        where = f"camera '{self.name}'"
        if self.width <= 0 or self.height <= 0:
            raise CalibrationError(f"{where}: image size {self.width}x{self.height} must be positive")
        for key in ("fx", "fy"):
            v = getattr(self, key)
            if not np.isfinite(v) or v <= 0:
                raise CalibrationError(f"{where}: focal length {key}={v} must be positive")
        for key in ("cx", "cy"):
            if not np.isfinite(getattr(self, key)):
                raise CalibrationError(f"{where}: principal point {key} is not finite")
        d = tuple(float(x) for x in self.distortion)
        if len(d) not in (4, 5) or not all(np.isfinite(d)):
            raise CalibrationError(
                f"{where}: distortion must be 4 or 5 finite numbers [k1, k2, p1, p2(, k3)], got {list(d)}"
            )
        if len(d) == 4:
            d = d + (0.0,)
        object.__setattr__(self, "distortion", d)
        T = np.asarray(self.T_robot_cam, dtype=np.float64)
        if not is_pose(T, tol=1e-5):
            raise CalibrationError(f"{where}: T_robot_cam is not a rigid transform")
        T.setflags(write=False)
        object.__setattr__(self, "T_robot_cam", T)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        return np.asarray(self.distortion, dtype=np.float64)

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Apply radial-tangential distortion to Nx2 normalised image coordinates."""
        k1, k2, p1, p2, k3 = self.distortion
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def undistort_normalized(self, xy_d: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Invert the distortion on Nx2 distorted normalised coordinates (fixed point, as OpenCV)."""
        k1, k2, p1, p2, k3 = self.distortion
        xy = xy_d.copy()
        for _ in range(iterations):
            x, y = xy[:, 0], xy[:, 1]
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            xy = np.stack([(xy_d[:, 0] - dx) / radial, (xy_d[:, 1] - dy) / radial], axis=1)
        return xy

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project Nx3 camera-frame points to distorted pixels.

        Returns ``(uv_px Nx2, in_front N bool)``; points behind the camera get NaN pixels.
        """
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        in_front = z > 1e-6
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = p[:, :2] / z[:, None]
        xy[~in_front] = np.nan
        xy_d = self.distort_normalized(xy)
        uv = np.stack([self.fx * xy_d[:, 0] + self.cx, self.fy * xy_d[:, 1] + self.cy], axis=1)
        return uv, in_front

    def project_pinhole(self, points_cam: np.ndarray) -> np.ndarray:
        """Project Nx3 camera-frame points with the ideal pinhole (no distortion), Nx2 px."""
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        xy = p[:, :2] / p[:, 2:3]
        return np.stack([self.fx * xy[:, 0] + self.cx, self.fy * xy[:, 1] + self.cy], axis=1)

    def undistort_pixels(self, uv_px: np.ndarray) -> np.ndarray:
        """Map Nx2 distorted pixels to the pixels an ideal pinhole with the same K would see."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        xy_d = np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy], axis=1)
        xy = self.undistort_normalized(xy_d)
        return np.stack([self.fx * xy[:, 0] + self.cx, self.fy * xy[:, 1] + self.cy], axis=1)

    def in_image(self, uv_px: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        uv = np.asarray(uv_px).reshape(-1, 2)
        return (
            np.isfinite(uv).all(axis=1)
            & (uv[:, 0] >= margin_px)
            & (uv[:, 1] >= margin_px)
            & (uv[:, 0] <= self.width - 1 - margin_px)
            & (uv[:, 1] <= self.height - 1 - margin_px)
        )
