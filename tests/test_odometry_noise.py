"""The noise of odometry steps: TagSLAM's adaptive noise (odometry.adaptive,
tagslam/backends/odometry_noise.py) against its formula in odometry_processor.cpp."""

from __future__ import annotations

import numpy as np

from tagslam.backends.factors import covariance_of
from tagslam.backends.odometry_noise import OdometryNoise, adaptive_sigmas
from tagslam.core.config import OdometryConfig
from tagslam.core.geometry import make_T, rot_z


def _sigmas(noise) -> np.ndarray:
    return np.sqrt(np.diag(covariance_of(noise)))


def test_adaptive_noise_is_tagslams():
    cfg = OdometryConfig(
        adaptive=True,
        acceleration_min=1.0,
        acceleration_max=10.0,
        angular_acceleration_min=2.0,
        angular_acceleration_max=20.0,
    )
    dt = 0.2  # s: the floors are 0.04 m and 0.08 rad, the ceilings 0.4 m and 0.8 rad
    step = make_T(rot_z(0.1), [0.3, 0.0, 0.0])
    # the first step departs from rest by all of itself: 0.3 m, 0.1 rad
    s_rot, s_trans, v, w = adaptive_sigmas(step, dt, np.zeros(3), np.zeros(3), cfg)
    assert np.isclose(s_trans, 0.3) and np.isclose(s_rot, 0.1)
    assert np.allclose(v, [1.5, 0, 0]) and np.allclose(w, [0, 0, 0.5])
    # the same step again is at constant velocity: the floors
    s_rot, s_trans, _, _ = adaptive_sigmas(step, dt, v, w, cfg)
    assert np.isclose(s_trans, 0.04) and np.isclose(s_rot, 0.08)
    # a jump of 2 m: the ceiling
    jump = make_T(rot_z(0.1), [2.3, 0.0, 0.0])
    assert np.isclose(adaptive_sigmas(jump, dt, v, w, cfg)[1], 0.4)
    # a step of no duration counts as 1 ms, as TagSLAM's: its ceiling, 10 m/s^2 x 1e-6 s^2
    assert np.isclose(adaptive_sigmas(step, 0.0, v, w, cfg)[1], 1e-5)

    # in a run: isotropic sigmas [rot; trans]; asking again for one frame answers the same
    noise = OdometryNoise(cfg)
    first = _sigmas(noise(step, 0.0, 0.2))
    assert np.allclose(first, [0.1] * 3 + [0.3] * 3)
    assert np.allclose(_sigmas(noise(step, 0.2, 0.4)), [0.08] * 3 + [0.04] * 3)
    assert np.allclose(_sigmas(noise(step, 0.2, 0.4)), [0.08] * 3 + [0.04] * 3)
    # without adaptive: the motion model, whatever the stamps
    fixed = OdometryConfig(alpha1=0, alpha2=0, alpha3=0, alpha4=0, planar=False)
    assert np.allclose(_sigmas(OdometryNoise(fixed)(step, 0.0, 0.2))[:3], fixed.min_sigma_rot)
