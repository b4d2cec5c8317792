"""Cameras that flex on their rig: TagSLAM's ``wiggle_rotation`` / ``wiggle_translation``.

TagSLAM (``tagslam.cpp`` processTags) gives each camera that sees tags in a frame a pose of its
own for that frame, ``T_rig_cam(t)``, tied to the camera's one extrinsic ``T_rig_cam`` by a
relative prior of identity with the wiggle sigmas; the frame's corner factors use
``T_rig_cam(t)``. :func:`add_wiggle` does the same in the corner refinement
(:mod:`~tagslam.backends.reprojection`): for every (frame, camera) of a camera of
``calibration.wiggle`` a variable ``e`` = ``T_robot_cam`` of that frame, initialised at the
extrinsic, with ``BetweenFactorPose3(c, e, I)`` to a calibrated camera's extrinsic ``c`` or
``PriorFactorPose3(e, T_robot_cam)`` to a fixed one, noise (sigma_rot, sigma_trans) in the camera
frame (right tangent, ``Log(T_robot_cam^-1 T_robot_cam(t))``). The detections of that frame and
camera then project through ``e`` (the corner set's ``c_keys``). The pose-factor stages before
the refinement keep the rig rigid; the variables are dropped from the values returned
(``tests/test_wiggle.py``).
"""

from __future__ import annotations

import gtsam
import numpy as np

from tagslam.backends.factors import noise_from_sigmas
from tagslam.core.config import Config

MAX_CAMERAS = 64  # e keys: frame * MAX_CAMERAS + the camera's index in the corner set


def wiggle_key(frame: int, camera_index: int) -> int:
    """The key of the per-frame extrinsic of one camera (its index in the corner set)."""
    return int(gtsam.symbol("e", frame * MAX_CAMERAS + camera_index))


def add_wiggle(
    cfg: Config,
    kept: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    x_keys: np.ndarray,
    camera_index: np.ndarray,
    camera_names: list[str],
    T_robot_cam: list[np.ndarray],
    c_keys: np.ndarray,
) -> tuple[gtsam.Values, np.ndarray, list[int]]:
    """The per-frame extrinsics of the cameras of ``calibration.wiggle`` (see the module notes):
    their ties added to ``kept``; returns the values with them (a copy), each detection's
    extrinsic key (``c_keys`` with the wiggling detections' replaced) and the new keys."""
    sigmas = {w.name: (w.sigma_rot, w.sigma_trans) for w in cfg.calibration.wiggle}
    if not sigmas or len(camera_names) > MAX_CAMERAS:
        return values, c_keys, []
    out = gtsam.Values(values)
    keys = np.array(c_keys, dtype=np.int64, copy=True)
    new: dict[int, None] = {}
    for n in range(len(x_keys)):
        ci = int(camera_index[n])
        s = sigmas.get(camera_names[ci])
        if s is None:
            continue
        key = wiggle_key(int(gtsam.Symbol(int(x_keys[n])).index()), ci)
        if key not in new:
            new[key] = None
            noise = noise_from_sigmas(*s)
            if c_keys[n] >= 0:  # a calibrated camera: tied to its estimated extrinsic
                out.insert(key, values.atPose3(int(c_keys[n])))
                kept.add(gtsam.BetweenFactorPose3(int(c_keys[n]), key, gtsam.Pose3(), noise))
            else:
                T = gtsam.Pose3(np.asarray(T_robot_cam[ci], dtype=float))
                out.insert(key, T)
                kept.add(gtsam.PriorFactorPose3(key, T, noise))
        keys[n] = key
    return out, keys, list(new)


def without(values: gtsam.Values, keys: list[int]) -> gtsam.Values:
    """``values`` without ``keys`` (the per-frame extrinsics, once solved)."""
    if not keys:
        return values
    out = gtsam.Values(values)
    for k in keys:
        out.erase(k)
    return out
