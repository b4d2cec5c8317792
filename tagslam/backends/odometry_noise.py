"""The noise of each odometry step: tagslam's motion model, or TagSLAM's adaptive noise.

:func:`~tagslam.backends.factors.odometry_noise` is the motion model (``odometry.alpha*``, see
:class:`~tagslam.core.config.OdometryConfig`). With ``odometry.adaptive`` a step gets TagSLAM's
noise instead (``odometry_processor.cpp``, ``makeAdaptiveNoise``): isotropic sigmas of how far
the step departs from constant velocity, the velocity being the last step's,

    sigma_trans = clamp(|dx - v_last dt|, acceleration_min dt^2, acceleration_max dt^2)
    sigma_rot   = clamp(|da - w_last dt|, angular_acceleration_min dt^2, ...max dt^2)

``dx`` and ``da`` (the rotation vector) of the step in the robot frame, ``dt`` its duration (at
least 1 ms, as TagSLAM's). Before the first step the velocity is zero. A step that jumps is
thus weighed less, and a smooth one at the floor
(``tests/test_odometry_noise.py::test_adaptive_noise_is_tagslams``).
"""

from __future__ import annotations

import gtsam
import numpy as np

from tagslam.backends.factors import noise_from_sigmas, odometry_noise
from tagslam.core.config import OdometryConfig
from tagslam.core.geometry import so3_log

MIN_DT_S = 1e-3  # TagSLAM's floor of a step's duration


def adaptive_sigmas(
    T_prev_cur: np.ndarray, dt: float, v_last: np.ndarray, w_last: np.ndarray, cfg: OdometryConfig
) -> tuple[float, float, np.ndarray, np.ndarray]:
    """TagSLAM's adaptive (rotation rad, translation m) sigmas of one step of ``dt`` s, and the
    step's velocity and angular velocity (robot frame), the next step's ``v_last``/``w_last``."""
    dt = max(float(dt), MIN_DT_S)
    dx = np.asarray(T_prev_cur[:3, 3], dtype=float)
    da = so3_log(np.asarray(T_prev_cur[:3, :3], dtype=float))
    dpos = float(np.linalg.norm(dx - v_last * dt))
    dang = float(np.linalg.norm(da - w_last * dt))
    dt2 = dt * dt
    s_trans = min(max(dpos, cfg.acceleration_min * dt2), cfg.acceleration_max * dt2)
    s_rot = min(max(dang, cfg.angular_acceleration_min * dt2), cfg.angular_acceleration_max * dt2)
    return s_rot, s_trans, dx / dt, da / dt


class OdometryNoise:
    """The noise of each odometry step of one run, in time order (the adaptive model remembers
    the last step's velocity). Asking again for the same frame (``t_cur``) answers as before."""

    def __init__(self, cfg: OdometryConfig) -> None:
        self.cfg = cfg
        self._v = np.zeros(3)
        self._w = np.zeros(3)
        self._at: float | None = None  # t_cur of the last step asked
        self._before = (np.zeros(3), np.zeros(3))  # the velocities before that step

    def __call__(
        self, T_prev_cur: np.ndarray, t_prev: float | None, t_cur: float
    ) -> gtsam.noiseModel.Diagonal:
        if not self.cfg.adaptive or t_prev is None:
            return odometry_noise(T_prev_cur, self.cfg)
        if self._at == t_cur:
            v_last, w_last = self._before
        else:
            v_last, w_last = self._v, self._w
        s_rot, s_trans, v, w = adaptive_sigmas(T_prev_cur, t_cur - t_prev, v_last, w_last, self.cfg)
        self._before, self._at, self._v, self._w = (v_last, w_last), t_cur, v, w
        return noise_from_sigmas(s_rot, s_trans)
