"""Camera extrinsic calibration (calibration.cameras): the factor, and recovery in a simulated
two-camera rig (tagslam/sim/rig.py) with the second camera's extrinsic unknown."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from tagslam.backends import make_backend
from tagslam.backends.camera_factors import C, camera_factor
from tagslam.backends.factors import L, X, pose3
from tagslam.core.config import load_config
from tagslam.core.geometry import make_T, rot_x, rot_z, se3_exp
from tagslam.sim.rig import extrinsic_error, rig_world


def _poses(seed: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    X_ = se3_exp(rng.normal(size=6))
    C_ = se3_exp(0.3 * rng.normal(size=6))
    L_ = se3_exp(rng.normal(size=6))
    M = np.linalg.inv(C_) @ np.linalg.inv(X_) @ L_ @ se3_exp(0.05 * rng.normal(size=6))
    return X_, C_, L_, M


def test_camera_factor_jacobians():
    """The analytic Jacobians of Log(M^-1 C^-1 X^-1 L) against central differences of
    Values.retract (right perturbations, [rot; trans])."""
    X_, C_, L_, M = _poses()
    f = camera_factor(X(0), C(0), L(0), M, gtsam.noiseModel.Unit.Create(6))
    values = gtsam.Values()
    for k, T in ((X(0), X_), (C(0), C_), (L(0), L_)):
        values.insert(k, pose3(T))
    lin = f.linearize(values)
    A, _ = lin.jacobian()
    eps = 1e-6
    for j, key in enumerate((X(0), C(0), L(0))):
        for i in range(6):
            d = np.zeros(6)
            d[i] = eps
            plus, minus = gtsam.Values(values), gtsam.Values(values)
            plus.update(key, values.atPose3(key).retract(d))
            minus.update(key, values.atPose3(key).retract(-d))
            num = (f.unwhitenedError(plus) - f.unwhitenedError(minus)) / (2 * eps)
            np.testing.assert_allclose(A[:, 6 * j + i], num, atol=1e-6)


def test_camera_factor_is_the_between_factor_with_the_camera_free():
    """At a given T_robot_cam its error is BetweenFactorPose3(x, l, T_robot_cam M)'s."""
    X_, C_, L_, M = _poses(2)
    noise = gtsam.noiseModel.Unit.Create(6)
    f = camera_factor(X(0), C(0), L(0), M, noise)
    b = gtsam.BetweenFactorPose3(X(0), L(0), pose3(C_ @ M), noise)
    values = gtsam.Values()
    for k, T in ((X(0), X_), (C(0), C_), (L(0), L_)):
        values.insert(k, pose3(T))
    assert f.error(values) == pytest.approx(b.error(values), rel=1e-9)


def _run(name: str, world, calibration: dict, *sets: str):
    cfg = load_config(
        "default", overrides=[f"backend.name={name}", *sets], extra={"calibration": calibration}
    )
    b = make_backend(cfg, world.tags)
    if hasattr(b, "cameras"):
        b.cameras = world.given_cameras()
    for f in world.frames:
        b.add_frame(f)
    return b.finish()


@pytest.fixture(scope="module")
def world():
    return rig_world(load_config("default"), n_frames=80, pixel_sigma=0.5, seed=3)


@pytest.mark.parametrize("name", ["isam2", "batch"])
def test_an_unknown_extrinsic_is_recovered(world, name):
    """cam1 without an extrinsic, 0.5 px corner noise, 80 frames: found to millimetres (120
    frames, benchmarks/calibration.py --sim: 1.0 mm, 0.02 deg, NEES 3.9), with a marginal
    that covers its error, and every frame and tag placed."""
    est = _run(name, world, {"cameras": [{"name": "cam1"}]})
    r = est.extrinsics["cam1"]
    assert r["T_robot_cam"] is not None and r["observations"] > 0.9 * sum(
        o.camera == "cam1" for f in world.frames for o in f.observations
    )
    err = extrinsic_error(world.cameras[1].T_robot_cam, r["T_robot_cam"], r["covariance"])
    assert err["trans_mm"] < 4.0 and err["rot_deg"] < 0.1, err
    assert err["nees"] < 25.0, err  # chi2(6) 99.97 %
    assert len(est.T_world_robot) == len(world.frames) and len(est.tags) == len(world.T_world_tag)


def test_a_loose_prior_is_a_prior_not_a_fixed_value(world):
    """A prior 3 cm and 2 degrees off with 10 cm / 0.1 rad sigmas: the data move it to the truth."""
    T_true = world.cameras[1].T_robot_cam
    T_prior = T_true @ make_T(rot_z(0.035) @ rot_x(0.0), [0.03, 0.0, 0.0])
    from tagslam.core.geometry import T_to_pos_quat

    p, q = T_to_pos_quat(T_prior)
    prior = {"name": "cam1", "position": list(p), "orientation": list(q)}
    est = _run("batch", world, {"cameras": [prior]})
    r = est.extrinsics["cam1"]
    assert r["prior"] and r["initialised_at_frame"] is not None
    err = extrinsic_error(T_true, r["T_robot_cam"], r["covariance"])
    assert err["trans_mm"] < 4.0 and err["rot_deg"] < 0.1, err


def test_the_chain_leaves_a_camera_to_calibrate_out(world):
    est = _run("chain", world, {"cameras": [{"name": "cam1"}]})
    n1 = sum(o.camera == "cam1" for f in world.frames for o in f.observations)
    assert est.rejected.get("camera_not_calibrated") == n1
    assert not est.extrinsics
