"""The observation of a tag on a body through a camera on another body: TagSLAM's factor.

TagSLAM's tag projection factor (graph_updater.cpp, ``set_value_from_tag_projection``) ties four
poses: the camera's body in the world ``T_world_rig``, the camera on it ``T_rig_cam``, the tag's
body in the world ``T_world_body`` and the tag on it ``T_body_tag``::

    T_cam_tag = T_rig_cam^-1 T_world_rig^-1 T_world_body T_body_tag  =  P2^-1 P1^-1 P3 P4

Each of the four is a variable of the body graph or a constant (a moving rig's pose from the
main graph, a fixed extrinsic). With right perturbations ``P_i Exp(xi_i)`` (GTSAM's tangent,
[rot; trans]) the prediction ``Z`` moves by ``Z Exp(J_i xi_i)``::

    J1 = -Ad(P4^-1 P3^-1 P1)    J2 = -Ad(Z^-1)    J3 = Ad(P4^-1)    J4 = I

(``A Exp(xi) = Exp(Ad_A xi) A``). Two residuals on ``Z``, vectorised over N observations:

* the pose model: ``Log(M^-1 Z)`` against the measured ``M = T_cam_tag`` (the Jacobian of Log
  taken as I, exact at the solution's small residuals), whitened by the observation's 6x6
  covariance (:class:`~tagslam.core.records.Observation`);
* the corner model (TagSLAM's): the 4 corners ``pi(Z p_j) - c_j`` (px), ``d p_c / d xi_Z =
  R_Z [-[p]x, I]``, chained with the camera's pinhole and distortion Jacobians.

tests/test_graph_bodies.py checks both Jacobians against finite differences.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tagslam.core.camera import CameraModel
from tagslam.core.geometry import inv_T_batch, se3_log_batch, skew_batch

# Tag-frame corners of a tag of edge 1 m in detection order (TL, TR, BR, BL), as observe.py.
UNIT_CORNERS = np.array([[-0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [0.5, -0.5, 0.0], [-0.5, -0.5, 0.0]])
_MIN_DEPTH_M = 1e-6


def adjoint_batch(T: np.ndarray) -> np.ndarray:
    """(N,6,6) adjoints of (N,4,4) poses, GTSAM's [rot; trans] order."""
    R, t = T[:, :3, :3], T[:, :3, 3]
    Ad = np.zeros((len(T), 6, 6))
    Ad[:, :3, :3] = R
    Ad[:, 3:, 3:] = R
    Ad[:, 3:, :3] = skew_batch(t) @ R
    return Ad


def chain_batch(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``Z = P2^-1 P1^-1 P3 P4`` of (N,4,4,4) chains ``P[:, i]`` and its Jacobians (N,4,6,6)."""
    P1, P2, P3, P4 = P[:, 0], P[:, 1], P[:, 2], P[:, 3]
    iP4 = inv_T_batch(P4)
    iP1 = inv_T_batch(P1)
    Z = inv_T_batch(P2) @ iP1 @ P3 @ P4
    J = np.empty((len(P), 4, 6, 6))
    J[:, 0] = -adjoint_batch(iP4 @ inv_T_batch(P3) @ P1)
    J[:, 1] = -adjoint_batch(inv_T_batch(Z))
    J[:, 2] = adjoint_batch(iP4)
    J[:, 3] = np.eye(6)
    return Z, J


def pose_residuals(Z: np.ndarray, M: np.ndarray) -> np.ndarray:
    """(N,6) ``Log(M^-1 Z)``, [rot; trans]."""
    return se3_log_batch(inv_T_batch(M) @ Z)


def corner_residuals(
    Z: np.ndarray,
    cameras: Sequence[CameraModel],
    camera_index: np.ndarray,
    sizes: np.ndarray,
    corners_px: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Corner residuals (N,8: u0, v0, ..., predicted - detected px) of tags of edge ``sizes``
    (N,) at ``Z = T_cam_tag`` (N,4,4) seen by ``cameras[camera_index]``, their Jacobians
    (N,8,6) in Z's right tangent, and ``valid`` (N,): all four corners in front."""
    N = len(Z)
    p = UNIT_CORNERS[None] * sizes[:, None, None]  # (N,4,3)
    p_c = p @ np.swapaxes(Z[:, :3, :3], 1, 2) + Z[:, None, :3, 3]
    z = p_c[..., 2]
    valid = (z > _MIN_DEPTH_M).all(axis=1)
    inv_z = np.where(z > _MIN_DEPTH_M, 1.0 / np.where(z > _MIN_DEPTH_M, z, 1.0), 0.0)
    xy = p_c[..., :2] * inv_z[..., None]
    uv = np.zeros((N, 4, 2))
    Jd = np.zeros((N, 4, 2, 2))
    for c, cam in enumerate(cameras):  # the distortion model is per camera
        idx = np.flatnonzero(camera_index == c)
        if len(idx) == 0:
            continue
        flat = xy[idx].reshape(-1, 2)
        f = np.array([cam.fx, cam.fy])
        uv[idx] = (cam.distort_normalized(flat) * f + np.array([cam.cx, cam.cy])).reshape(-1, 4, 2)
        Jd[idx] = f[:, None] * cam.distortion_jacobian(flat).reshape(-1, 4, 2, 2)
    r = (uv - corners_px).reshape(N, 8)
    dn = np.zeros((N, 4, 2, 3))
    dn[..., 0, 0] = inv_z
    dn[..., 1, 1] = inv_z
    dn[..., 0, 2] = -xy[..., 0] * inv_z
    dn[..., 1, 2] = -xy[..., 1] * inv_z
    R = Z[:, None, :3, :3]
    dpc = np.empty((N, 4, 3, 6))
    dpc[..., :3] = -R @ skew_batch(p.reshape(-1, 3)).reshape(N, 4, 3, 3)
    dpc[..., 3:] = R
    A = (Jd @ dn @ dpc).reshape(N, 8, 6)
    return r, A, valid
