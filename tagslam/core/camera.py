"""Camera model: pinhole with radial-tangential (``radtan``) or equidistant distortion.

Pixels are (u, v) with the origin at the centre of the top-left pixel (OpenCV). Points are in
the camera's optical frame (x right, y down, z forward), metres. Normalised coordinates are
``(x/z, y/z)``; ``distort_normalized`` maps them to distorted normalised coordinates, which
``K`` takes to pixels. numpy only.

Distortion models (``CameraModel.distortion_model``):

* ``radtan`` (alias ``plumb_bob``): OpenCV's default model, coefficients ``[k1, k2, p1, p2, k3]``
  (4 accepted, ``k3 = 0``; stored padded to 5). With ``r^2 = x^2 + y^2``
  (OpenCV, "Camera calibration and 3D reconstruction")::

      x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)
      y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y

* ``equidistant`` (aliases ``fisheye``, ``kannala_brandt``): Kannala & Brandt 2006 as Kalibr's
  ``equidistant`` and OpenCV's ``cv2.fisheye`` define it, coefficients ``[k1, k2, k3, k4]``::

      r = |(x, y)|,  theta = atan(r)
      theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)
      (x_d, y_d) = (theta_d / r) (x, y)

  As in OpenCV and Kalibr, only rays in front of the camera (z > 0, theta < 90 deg) project;
  a fisheye that sees beyond 90 deg off-axis has distorted pixels with no pinhole image, and
  :meth:`CameraModel.undistort_normalized` gives NaN for them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tagslam.core.errors import CalibrationError
from tagslam.core.geometry import is_pose

RADTAN = "radtan"
EQUIDISTANT = "equidistant"

# Every accepted spelling, lower case, to its canonical name.
_MODEL_ALIASES = {
    "radtan": RADTAN,
    "plumb_bob": RADTAN,
    "equidistant": EQUIDISTANT,
    "fisheye": EQUIDISTANT,
    "kannala_brandt": EQUIDISTANT,
}
_COEFFICIENT_COUNTS = {RADTAN: (4, 5), EQUIDISTANT: (4,)}
_COEFFICIENT_NAMES = {RADTAN: "[k1, k2, p1, p2(, k3)]", EQUIDISTANT: "[k1, k2, k3, k4]"}


def canonical_distortion_model(name: str, where: str = "camera") -> str:
    """The canonical name (``radtan`` or ``equidistant``) of a distortion model or its alias.

    ``where`` names the camera or file for the :class:`CalibrationError` an unknown name gives.
    """
    key = str(name).strip().lower()
    if key not in _MODEL_ALIASES:
        raise CalibrationError(
            f"{where}: distortion_model '{name}' is not supported "
            f"(radtan/plumb_bob or equidistant/fisheye/kannala_brandt)"
        )
    return _MODEL_ALIASES[key]


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics, distortion, image size and mounting of one camera.

    ``T_robot_cam`` maps points from the camera's optical frame into the robot (base) frame.
    ``distortion`` holds the coefficients of ``distortion_model`` (see the module notes); empty
    means no distortion (zeros). After construction ``distortion_model`` is canonical and
    ``distortion`` has 5 values for ``radtan``, 4 for ``equidistant``.
    """

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = ()
    T_robot_cam: np.ndarray = field(default_factory=lambda: np.eye(4))
    distortion_model: str = RADTAN

    def __post_init__(self) -> None:
        where = f"camera '{self.name}'"
        if self.width <= 0 or self.height <= 0:
            raise CalibrationError(
                f"{where}: image size {self.width}x{self.height} must be positive"
            )
        for key in ("fx", "fy"):
            v = getattr(self, key)
            if not np.isfinite(v) or v <= 0:
                raise CalibrationError(f"{where}: focal length {key}={v} must be positive")
        for key in ("cx", "cy"):
            if not np.isfinite(getattr(self, key)):
                raise CalibrationError(f"{where}: principal point {key} is not finite")
        model = canonical_distortion_model(self.distortion_model, where)
        object.__setattr__(self, "distortion_model", model)
        counts = _COEFFICIENT_COUNTS[model]
        d = tuple(float(x) for x in self.distortion) or (0.0,) * max(counts)
        if len(d) not in counts or not all(np.isfinite(d)):
            n = " or ".join(str(c) for c in counts)
            raise CalibrationError(
                f"{where}: {model} distortion must be {n} finite numbers "
                f"{_COEFFICIENT_NAMES[model]}, got {list(d)}"
            )
        if model == RADTAN and len(d) == 4:
            d = (*d, 0.0)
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
        """The coefficients as OpenCV takes them: 5 for ``cv2`` (radtan), 4 for ``cv2.fisheye``."""
        return np.asarray(self.distortion, dtype=np.float64)

    @property
    def is_fisheye(self) -> bool:
        """True for the equidistant model (use ``cv2.fisheye`` functions with ``dist_coeffs``)."""
        return self.distortion_model == EQUIDISTANT

    # --- distortion --------------------------------------------------------------------------

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Apply the distortion to Nx2 normalised image coordinates -> Nx2 distorted normalised."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if self.distortion_model == EQUIDISTANT:
            r = np.hypot(xy[:, 0], xy[:, 1])
            theta = np.arctan(r)
            with np.errstate(divide="ignore", invalid="ignore"):
                a = np.where(r > 0.0, theta / r, 1.0)  # atan(r)/r -> 1 at the axis
            return xy * (a * self._theta_poly(theta))[:, None]
        k1, k2, p1, p2, k3 = self.distortion
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def undistort_normalized(self, xy_d: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Invert the distortion on Nx2 distorted normalised coordinates -> Nx2 normalised.

        radtan: ``iterations`` fixed-point steps, as OpenCV's ``undistortPoints``. equidistant:
        safeguarded Newton on theta (bisection where a Newton step leaves the bracket
        [0, 90 deg]), to machine precision; NaN where no theta below 90 deg gives ``|xy_d|``
        (``iterations`` is not used: it runs until converged, at most 100 steps).
        """
        xy_d = np.asarray(xy_d, dtype=np.float64).reshape(-1, 2)
        if self.distortion_model == EQUIDISTANT:
            return self._undistort_equidistant(xy_d)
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

    def distortion_jacobian(self, xy: np.ndarray) -> np.ndarray:
        """d(distorted normalised)/d(normalised) at Nx2 normalised points -> Nx2x2."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        x, y = xy[:, 0], xy[:, 1]
        J = np.empty((len(xy), 2, 2))
        if self.distortion_model == EQUIDISTANT:
            # (x_d, y_d) = s(r) (x, y) with s = theta_d / r, so J = s I + (s'(r) / r) [x y]^T [x y].
            k1 = self.distortion[0]
            r = np.hypot(x, y)
            theta = np.arctan(r)
            theta_d = theta * self._theta_poly(theta)
            dtheta_d = self._theta_poly_derivative(theta)  # d theta_d / d theta
            small = r < 1e-4
            rs = np.where(small, 1.0, r)
            s = np.where(small, 1.0 + (k1 - 1.0 / 3.0) * r * r, theta_d / rs)
            # s'(r)/r = (theta_d'(theta) r / (1 + r^2) - theta_d) / r^3; its limit at the axis is
            # 2 (k1 - 1/3) (theta_d = r + (k1 - 1/3) r^3 + O(r^5)), used where r is tiny to avoid
            # the cancellation.
            ds_r = np.where(
                small, 2.0 * (k1 - 1.0 / 3.0), (dtheta_d * rs / (1.0 + rs * rs) - theta_d) / rs**3
            )
            J[:, 0, 0] = s + ds_r * x * x
            J[:, 0, 1] = ds_r * x * y
            J[:, 1, 0] = J[:, 0, 1]
            J[:, 1, 1] = s + ds_r * y * y
            return J
        k1, k2, p1, p2, k3 = self.distortion
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial_dr2 = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        J[:, 0, 0] = radial + 2.0 * x * x * dradial_dr2 + 2.0 * p1 * y + 6.0 * p2 * x
        J[:, 0, 1] = 2.0 * x * y * dradial_dr2 + 2.0 * p1 * x + 2.0 * p2 * y
        J[:, 1, 0] = 2.0 * x * y * dradial_dr2 + 2.0 * p1 * x + 2.0 * p2 * y
        J[:, 1, 1] = radial + 2.0 * y * y * dradial_dr2 + 6.0 * p1 * y + 2.0 * p2 * x
        return J

    def _theta_poly(self, theta: np.ndarray) -> np.ndarray:
        """``theta_d / theta = 1 + k1 t^2 + k2 t^4 + k3 t^6 + k4 t^8`` (equidistant)."""
        k1, k2, k3, k4 = self.distortion
        t2 = theta * theta
        return 1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))

    def _theta_poly_derivative(self, theta: np.ndarray) -> np.ndarray:
        """``d theta_d / d theta = 1 + 3 k1 t^2 + 5 k2 t^4 + 7 k3 t^6 + 9 k4 t^8`` (equidistant)."""
        k1, k2, k3, k4 = self.distortion
        t2 = theta * theta
        return 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))

    def _undistort_equidistant(self, xy_d: np.ndarray) -> np.ndarray:
        theta_d = np.hypot(xy_d[:, 0], xy_d[:, 1])
        half_pi = 0.5 * np.pi
        lo = np.zeros_like(theta_d)
        hi = np.full_like(theta_d, half_pi)
        # theta_d(theta) rises from 0; a target above theta_d(90 deg) has no ray in front.
        reachable = half_pi * self._theta_poly(np.array(half_pi)) >= theta_d
        theta = np.clip(theta_d, 0.0, half_pi)  # OpenCV's start: no distortion
        for _ in range(100):
            f = theta * self._theta_poly(theta) - theta_d
            lo = np.where(f <= 0.0, theta, lo)
            hi = np.where(f >= 0.0, theta, hi)
            df = self._theta_poly_derivative(theta)
            with np.errstate(divide="ignore", invalid="ignore"):
                step = theta - f / df
            bad = ~np.isfinite(step) | (df <= 0.0) | (step < lo) | (step > hi)
            new = np.where(bad, 0.5 * (lo + hi), step)
            done = np.abs(new - theta) <= 1e-15 * np.maximum(1.0, theta)
            theta = new
            if np.all(done | ~reachable | ~np.isfinite(theta_d)):
                break
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(theta_d > 0.0, np.tan(theta) / theta_d, 1.0)
        scale = np.where(reachable & (theta < half_pi), scale, np.nan)
        return xy_d * scale[:, None]

    # --- projection --------------------------------------------------------------------------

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
        """Map Nx2 distorted pixels to the pixels an ideal pinhole with the same K would see.

        NaN for a fisheye pixel whose ray is 90 deg or more off the axis (no pinhole image).
        """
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
