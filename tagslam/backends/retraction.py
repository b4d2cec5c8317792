"""The step of the corner refinement's Levenberg-Marquardt: rotation and translation apart.

``Values.retract`` moves a pose by ``T Exp(xi)``: the screw of ``xi = [omega; v]`` in the body
frame. :func:`retract_split` moves it by ``(R Exp(omega), t + R v)`` instead: the same to first
order (the corner Jacobians and GTSAM's linearised factors hold for both), but a translation
step that stays a straight line in the world whatever the rotation step.

That matters on a long open chain of poses (a corridor of tags): its weakest direction bends
the whole chain, and in it the far poses rotate about a pivot metres away, i.e. their steps are
mostly translation ``v`` with a small ``omega``. Under ``T Exp(xi)`` two neighbours moved by
nearly equal large steps still change their relative pose at second order (``~|v| |omega|``,
millimetres where the detections fix it to a fraction of one), so the Gauss-Newton step is
refused, Levenberg-Marquardt damps it, the bend is taken out a few percent per iteration and
the relative-decrease test stops it half-way. Split, neighbours' relative translation changes
by ``R_i^T (v_j - v_i)`` plus terms of the relative offset only: the step is taken whole (the
300-tag corridor without odometry: the tag map 78 -> 28 cm at the same tolerance, the Gauss-
Newton step accepted from the third iteration on). Only the corner refinement steps so: the body
graph's solve (``backends/graph_bodies.py``) keeps ``T Exp(xi)``, which its cube of test_15
needs (split: 0.504 -> 0.524 px and 6 -> 38 s). ``tests/test_retraction.py`` checks the step.
"""

from __future__ import annotations

import gtsam
import numpy as np

from tagslam.core.geometry import skew_batch


def so3_exp_batch(omega: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for (N,3) rotation vectors -> (N,3,3)."""
    theta = np.linalg.norm(omega, axis=-1)[..., None, None]
    K = skew_batch(omega)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(safe) / safe)
    b = np.where(small, 0.5, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def retract_split(values: gtsam.Values, delta: gtsam.VectorValues) -> gtsam.Values:
    """``values`` moved by ``delta``: each Pose3 by ``(R Exp(omega), t + R v)`` (the module
    notes), every other value by its own ``retract``; a new Values."""
    out = values.retract(delta)
    poses = gtsam.utilities.allPose3s(values)
    keys = [int(k) for k in poses.keys()]
    moved = [i for i, k in enumerate(keys) if delta.exists(k)]
    if not moved:
        return out
    P = gtsam.utilities.extractPose3(poses)[moved]  # rows in poses.keys() order (sorted)
    d = np.array([delta.at(keys[i]) for i in moved]).reshape(-1, 6)
    R = P[:, :9].reshape(-1, 3, 3)
    R_new = R @ so3_exp_batch(d[:, :3])
    t_new = P[:, 9:] + np.einsum("nij,nj->ni", R, d[:, 3:])
    for n, i in enumerate(moved):
        out.update(keys[i], gtsam.Pose3(gtsam.Rot3(R_new[n]), t_new[n]))
    return out
