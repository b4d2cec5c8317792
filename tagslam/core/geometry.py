"""Rigid-body geometry and the project's conventions, in one place.

Conventions (the only module that converts between orderings):

* A pose is a 4x4 float64 homogeneous matrix named ``T_a_b``: it maps points from frame ``b``
  into frame ``a`` (``p_a = T_a_b @ p_b``). Composition reads left to right:
  ``T_a_c = T_a_b @ T_b_c``.
* Quaternions in files and APIs are ``quat_xyzw`` (ROS, TUM, rerun order). evo and COLMAP use
  wxyz: convert only through :func:`quat_xyzw_to_wxyz` / :func:`quat_wxyz_to_xyzw`.
  The sign is canonicalised with ``qw >= 0`` when written.
* Tangent vectors of SE(3) follow GTSAM's Pose3: ``xi = [omega; v]`` (rotation first, then
  translation), as a *right* perturbation ``T * Exp(xi)``, i.e. expressed in the body frame.
  Covariances of poses use the same order. Build noise models through
  :func:`sigmas_rot_trans` (or the graph module's helper), never from a bare 6-vector.
* Frames: camera = OpenCV optical (x right, y down, z forward); robot = REP-103 (x forward,
  y left, z up); tag = centre of the black square, x right, y up, z out of the tag face towards
  the viewer (OpenCV ArUco / IPPE_SQUARE convention).

This module imports only numpy.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

_EPS = 1e-12


def skew(v: np.ndarray) -> np.ndarray:
    """The 3x3 cross-product matrix ``[v]_x`` with ``[v]_x @ w == cross(v, w)``."""
    x, y, z = np.asarray(v, dtype=np.float64)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def skew_batch(v: np.ndarray) -> np.ndarray:
    """:func:`skew` for ``v`` of shape (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=np.float64)
    S = np.zeros((*v.shape, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def inv_T_batch(T: np.ndarray) -> np.ndarray:
    """:func:`inv_T` of poses of shape (..., 4, 4)."""
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = R_t
    out[..., :3, 3] = -(R_t @ T[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def se3_log_batch(T: np.ndarray) -> np.ndarray:
    """:func:`se3_log` of (M,4,4) poses, (M,6) [omega; v]. Near a half turn the axis is only
    roughly right (fine for a gate: such a difference is far outside any covariance)."""
    R, t = T[:, :3, :3], T[:, :3, 3]
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    vee = np.stack(
        [R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1
    )
    sin = np.sin(theta)
    small = theta < 1e-6
    omega = vee * np.where(small, 0.5, theta / (2.0 * np.where(sin > 1e-9, sin, 1e-9)))[:, None]
    K = skew_batch(omega)
    th2 = np.where(small, 1.0, theta**2)
    c = np.where(small, 1.0 / 12.0, (1.0 - theta * sin / (2.0 * np.maximum(1.0 - cos, _EPS))) / th2)
    V_inv = np.eye(3)[None] - 0.5 * K + c[:, None, None] * (K @ K)
    return np.concatenate([omega, np.einsum("mij,mj->mi", V_inv, t)], axis=1)


def make_T(R: npt.ArrayLike, t: npt.ArrayLike) -> np.ndarray:
    """A 4x4 pose from a 3x3 rotation and a translation (m)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform, exact (transpose of the rotation), not a general inverse."""
    R = T[:3, :3]
    t = T[:3, 3]
    Ti = np.eye(4)
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ t
    return Ti


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map Nx3 points from frame b into frame a."""
    pts = np.asarray(points_b, dtype=np.float64).reshape(-1, 3)
    return pts @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def so3_exp(omega: npt.ArrayLike) -> np.ndarray:
    """Rodrigues' formula: rotation matrix of the rotation vector ``omega`` (rad)."""
    omega = np.asarray(omega, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(omega))
    K = skew(omega)
    if theta < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + (np.sin(theta) / theta) * K + ((1.0 - np.cos(theta)) / theta**2) * K @ K


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (rad) of a rotation matrix; robust near 0 and near pi."""
    R = np.asarray(R, dtype=np.float64)
    cos_theta = np.clip((np.trace(R) - 1.0) * 0.5, -1.0, 1.0)
    theta = float(np.arccos(cos_theta))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-6:
        return 0.5 * w
    if np.pi - theta < 1e-4:
        # Near pi the antisymmetric part vanishes: take the axis from the symmetric part.
        B = 0.5 * (R + np.eye(3))
        axis = np.sqrt(np.clip(np.diag(B), 0.0, None))
        k = int(np.argmax(axis))
        axis[k] = np.sqrt(max(B[k, k], 0.0))
        for j in range(3):
            if j != k:
                axis[j] = B[k, j] / axis[k]
        # Choose the sign consistent with the (small) antisymmetric part when it exists.
        if np.dot(axis, w) < 0:
            axis = -axis
        return axis / np.linalg.norm(axis) * theta
    return theta / (2.0 * np.sin(theta)) * w


def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad, in [0, pi]) of a rotation matrix, from the sine and the cosine (arccos of the
    trace alone is off by ~1e-8 rad near 0: ``tests/test_metrics.py``)."""
    R = np.asarray(R, dtype=np.float64)
    s = 0.5 * np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return float(np.arctan2(s, 0.5 * (np.trace(R) - 1.0)))


def _so3_left_jacobian(omega: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(omega))
    K = skew(omega)
    if theta < 1e-8:
        return np.eye(3) + 0.5 * K
    return (
        np.eye(3)
        + ((1.0 - np.cos(theta)) / theta**2) * K
        + ((theta - np.sin(theta)) / theta**3) * K @ K
    )


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Pose of the tangent vector ``xi = [omega; v]`` (GTSAM order, exact exponential)."""
    xi = np.asarray(xi, dtype=np.float64).reshape(6)
    omega, v = xi[:3], xi[3:]
    return make_T(so3_exp(omega), _so3_left_jacobian(omega) @ v)


def se3_log(T: np.ndarray) -> np.ndarray:
    """Tangent vector ``[omega; v]`` (GTSAM order) of a pose, the inverse of :func:`se3_exp`."""
    omega = so3_log(T[:3, :3])
    V = _so3_left_jacobian(omega)
    v = np.linalg.solve(V, T[:3, 3])
    return np.concatenate([omega, v])


def retract(T: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """Right perturbation ``T * Exp(xi)``, as GTSAM's Pose3 retract."""
    return T @ se3_exp(xi)


def local(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """``Log(T_a^-1 T_b)``: the tangent at ``T_a`` that reaches ``T_b`` (GTSAM localCoordinates)."""
    return se3_log(inv_T(T_a) @ T_b)


def adjoint(T: np.ndarray) -> np.ndarray:
    """6x6 adjoint of ``T`` in GTSAM's [rot; trans] order: ``T Exp(xi) T^-1 = Exp(Ad_T xi)``."""
    R = T[:3, :3]
    t = T[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[3:, 3:] = R
    Ad[3:, :3] = skew(t) @ R
    return Ad


def adjoint_batch(T: np.ndarray) -> np.ndarray:
    """:func:`adjoint` of poses (n,4,4) -> (n,6,6), the same numbers (tests/test_geometry.py)."""
    R = T[:, :3, :3]
    Ad = np.zeros((len(T), 6, 6))
    Ad[:, :3, :3] = R
    Ad[:, 3:, 3:] = R
    Ad[:, 3:, :3] = skew_batch(T[:, :3, 3]) @ R
    return Ad


def covariance_left_to_right(T: np.ndarray, cov_left: np.ndarray) -> np.ndarray:
    """Carry a pose covariance from the left (world/parent) tangent to the right (body) tangent.

    ``Exp(xi_l) T = T Exp(xi_r)`` with ``xi_r = Ad_{T^-1} xi_l``; both in [rot; trans] order.
    """
    Ad = adjoint(inv_T(T))
    return Ad @ cov_left @ Ad.T


def covariance_right_to_left(T: np.ndarray, cov_right: np.ndarray) -> np.ndarray:
    """Inverse of :func:`covariance_left_to_right`."""
    Ad = adjoint(T)
    return Ad @ cov_right @ Ad.T


def quat_xyzw_to_R(quat_xyzw: npt.ArrayLike) -> np.ndarray:
    """Rotation matrix of a quaternion ``[qx, qy, qz, qw]`` (normalised first)."""
    q = np.asarray(quat_xyzw, dtype=np.float64).reshape(4)
    n = float(np.linalg.norm(q))
    if not np.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {q.tolist()} has no direction (norm {n:g})")
    x, y, z, w = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def R_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Quaternion ``[qx, qy, qz, qw]`` of a rotation matrix, ``qw >= 0`` (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        w = 0.25 * s
        x = (R[2, 1] - R[1, 2]) / s
        y = (R[0, 2] - R[2, 0]) / s
        z = (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        w = (R[2, 1] - R[1, 2]) / s
        x = 0.25 * s
        y = (R[0, 1] + R[1, 0]) / s
        z = (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        w = (R[0, 2] - R[2, 0]) / s
        x = (R[0, 1] + R[1, 0]) / s
        y = 0.25 * s
        z = (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        w = (R[1, 0] - R[0, 1]) / s
        x = (R[0, 2] + R[2, 0]) / s
        y = (R[1, 2] + R[2, 1]) / s
        z = 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    return canonical_quat_xyzw(q)


def canonical_quat_xyzw(quat_xyzw: npt.ArrayLike) -> np.ndarray:
    """The same rotation with ``qw >= 0`` (q and -q are the same rotation)."""
    q = np.asarray(quat_xyzw, dtype=np.float64).reshape(4)
    return -q if q[3] < 0 else q


def quat_xyzw_to_wxyz(quat_xyzw: np.ndarray) -> np.ndarray:
    q = np.asarray(quat_xyzw, dtype=np.float64)
    return q[..., [3, 0, 1, 2]]


def quat_wxyz_to_xyzw(quat_wxyz: np.ndarray) -> np.ndarray:
    q = np.asarray(quat_wxyz, dtype=np.float64)
    return q[..., [1, 2, 3, 0]]


def T_from_pos_quat(position_xyz: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    return make_T(quat_xyzw_to_R(quat_xyzw), position_xyz)


def T_to_pos_quat(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(position_xyz, quat_xyzw)`` of a pose, quaternion with ``qw >= 0``."""
    return T[:3, 3].copy(), R_to_quat_xyzw(T[:3, :3])


def rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def rpy_to_R(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation from roll, pitch, yaw (rad), ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (ROS convention)."""
    return rot_z(yaw) @ rot_y(pitch) @ rot_x(roll)


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles (rad) wrapped into (-pi, pi]."""
    return np.arctan2(np.sin(a), np.cos(a))


def yaw_of(R: np.ndarray) -> float:
    """Yaw (rad) of a rotation in the ``Rz Ry Rx`` convention."""
    return float(np.arctan2(R[1, 0], R[0, 0]))


_I3 = np.eye(3)
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def is_rotation(R: np.ndarray, tol: float = 1e-6) -> bool:
    """Orthonormal with determinant +1, within ``tol`` (cheap: called for every record)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.isfinite(R).all():
        return False
    if float(np.abs(R.T @ R - _I3).max()) > tol:
        return False
    det = (
        R[0, 0] * (R[1, 1] * R[2, 2] - R[1, 2] * R[2, 1])
        - R[0, 1] * (R[1, 0] * R[2, 2] - R[1, 2] * R[2, 0])
        + R[0, 2] * (R[1, 0] * R[2, 1] - R[1, 1] * R[2, 0])
    )
    return abs(det - 1.0) < tol


def is_pose(T: np.ndarray, tol: float = 1e-6) -> bool:
    T = np.asarray(T)
    return (
        T.shape == (4, 4)
        and bool(np.isfinite(T).all())
        and is_rotation(T[:3, :3], tol)
        and float(np.abs(T[3] - _LAST_ROW).max()) <= 1e-12
    )


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (SVD), to clean accumulated round-off."""
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.linalg.det(U @ Vt)])
    return U @ D @ Vt


def interpolate_pose(T_a: np.ndarray, T_b: np.ndarray, alpha: float) -> np.ndarray:
    """Pose a fraction ``alpha`` of the way from T_a to T_b: linear position, geodesic rotation."""
    R = T_a[:3, :3] @ so3_exp(alpha * so3_log(T_a[:3, :3].T @ T_b[:3, :3]))
    t = (1.0 - alpha) * T_a[:3, 3] + alpha * T_b[:3, 3]
    return make_T(R, t)


def mean_pose(Ts: list[np.ndarray]) -> np.ndarray:
    """Chordal mean of poses: mean position, rotation projected from the mean matrix."""
    if not Ts:
        raise ValueError("mean of no poses")
    R = orthonormalize(np.mean([T[:3, :3] for T in Ts], axis=0))
    t = np.mean([T[:3, 3] for T in Ts], axis=0)
    return make_T(R, t)


def sigmas_rot_trans(
    sigma_rot_rad: float | np.ndarray, sigma_trans_m: float | np.ndarray
) -> np.ndarray:
    """The 6 standard deviations in GTSAM's [rot; trans] order, from named parts."""
    r = np.broadcast_to(np.asarray(sigma_rot_rad, dtype=np.float64), (3,))
    t = np.broadcast_to(np.asarray(sigma_trans_m, dtype=np.float64), (3,))
    return np.concatenate([r, t])
