"""Geometry and conventions: the properties every other module relies on."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from tagslam.core import geometry as g


def random_poses(rng: np.random.Generator, n: int = 100) -> list[np.ndarray]:
    return [g.se3_exp(rng.normal(size=6) * [1, 1, 1, 5, 5, 5]) for _ in range(n)]


def test_inverse_and_compose(rng):
    for T in random_poses(rng):
        assert np.allclose(T @ g.inv_T(T), np.eye(4), atol=1e-12)
        assert g.is_pose(g.inv_T(T))
    A, B, C = random_poses(rng, 3)
    assert np.allclose((A @ B) @ C, A @ (B @ C))
    assert np.allclose(g.inv_T(A @ B), g.inv_T(B) @ g.inv_T(A))


def test_exp_log_match_gtsam_pose3(rng):
    """GTSAM's Pose3 tangent is [rot; trans] with a right perturbation; ours must be identical."""
    for _ in range(100):
        xi = rng.normal(size=6) * [1, 1, 1, 3, 3, 3]
        T = g.se3_exp(xi)
        P = gtsam.Pose3.Expmap(xi)
        assert np.allclose(T, P.matrix(), atol=1e-10)
        assert np.allclose(g.se3_log(T), gtsam.Pose3.Logmap(P), atol=1e-8)
        assert np.allclose(g.adjoint(T), P.AdjointMap(), atol=1e-10)
        A = g.se3_exp(rng.normal(size=6))
        assert np.allclose(g.local(A, T), gtsam.Pose3(A).localCoordinates(P), atol=1e-8)
        assert np.allclose(g.retract(A, xi), gtsam.Pose3(A).retract(xi).matrix(), atol=1e-10)


def test_batched_adjoints_are_each_poses_own(rng):
    """adjoint_batch (keyframes.place's hypotheses in one batch) is adjoint pose by pose."""
    T = np.array(random_poses(rng, 5))
    assert np.array_equal(g.adjoint_batch(T), np.array([g.adjoint(t) for t in T]))


@pytest.mark.parametrize(
    "angle", [0.0, 1e-9, 1e-5, 0.5, np.pi / 2, np.pi - 1e-3, np.pi - 1e-7, np.pi]
)
def test_so3_log_near_zero_and_pi(angle, rng):
    for _ in range(10):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = g.so3_exp(axis * angle)
        w = g.so3_log(R)
        assert np.allclose(g.so3_exp(w), R, atol=1e-6)
        assert abs(np.linalg.norm(w) - angle) < 1e-6


def test_quaternion_roundtrip_sign_and_order(rng):
    for T in random_poses(rng):
        q = g.R_to_quat_xyzw(T[:3, :3])
        assert q[3] >= 0
        assert np.allclose(g.quat_xyzw_to_R(q), T[:3, :3], atol=1e-10)
        assert np.allclose(g.quat_xyzw_to_R(-q), T[:3, :3], atol=1e-10)  # q and -q: same rotation
        wxyz = g.quat_xyzw_to_wxyz(q)
        assert np.allclose(g.quat_wxyz_to_xyzw(wxyz), q)
        # gtsam's Quaternion is (w, x, y, z)
        gq = gtsam.Rot3(T[:3, :3]).toQuaternion()
        # gtsam's stubs name the result Quaternion, which inside Rot3 is its static method
        xyzw = [gq.x(), gq.y(), gq.z(), gq.w()]  # type: ignore[attr-defined]
        assert np.allclose(g.canonical_quat_xyzw(xyzw), q, atol=1e-9)
    # a rotation of 90 degrees about z
    q = g.R_to_quat_xyzw(g.rot_z(np.pi / 2))
    assert np.allclose(q, [0, 0, np.sqrt(0.5), np.sqrt(0.5)])


def test_zero_quaternion_is_refused():
    with pytest.raises(ValueError):
        g.quat_xyzw_to_R([0, 0, 0, 0])


def test_covariance_left_right_adjoint(rng):
    """A left (parent-frame) perturbation carried by the adjoint equals the right one."""
    T = random_poses(rng, 1)[0]
    A = rng.normal(size=(6, 6))
    cov_left = A @ A.T + np.eye(6) * 1e-3
    cov_right = g.covariance_left_to_right(T, cov_left)
    samples = rng.multivariate_normal(np.zeros(6), cov_left, size=20000) * 1e-3
    xi_r = np.array([g.local(T, g.se3_exp(s) @ T) for s in samples[:2000]])
    # first order: xi_r = Ad_{T^-1} xi_l
    emp = np.cov(xi_r.T) / 1e-6
    assert np.allclose(emp, cov_right, rtol=0.15, atol=0.05 * np.abs(cov_right).max())
    assert np.allclose(g.covariance_right_to_left(T, cov_right), cov_left)


def test_interpolate_and_mean(rng):
    A, B = random_poses(rng, 2)
    assert np.allclose(g.interpolate_pose(A, B, 0.0), A)
    assert np.allclose(g.interpolate_pose(A, B, 1.0), B, atol=1e-9)
    assert np.allclose(g.mean_pose([A, A, A]), A)


def test_sigmas_order():
    s = g.sigmas_rot_trans(0.1, 2.0)
    assert s.tolist() == [0.1, 0.1, 0.1, 2.0, 2.0, 2.0]
