"""The cameras a run calibrated (``calibration.cameras``): into the result's sequence and report.

After the run the result's cameras carry the estimated ``T_robot_cam`` (so the report's
reprojection, the viewer and every later reader see the camera where the graph put it), and
``report.json`` gets ``cameras``: per calibrated camera its ``T_robot_cam`` (position m,
orientation qx qy qz qw), the marginal covariance (6x6, [rot; trans], right tangent of
``T_robot_cam``) and its sigmas, and the observations it entered the graph with.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from tagslam.core.geometry import T_to_pos_quat
from tagslam.core.records import Estimates, Sequence


def calibrated_sequence(seq: Sequence, est: Estimates) -> Sequence:
    """``seq`` with the estimated extrinsic of every camera the run calibrated."""
    found: dict[str, np.ndarray] = {}
    for name, r in est.extrinsics.items():
        T = r.get("T_robot_cam")
        if isinstance(T, np.ndarray):
            found[name] = T
    if not found:
        return seq
    cameras = tuple(
        dataclasses.replace(c, T_robot_cam=found[c.name]) if c.name in found else c
        for c in seq.cameras
    )
    return dataclasses.replace(seq, camera=cameras[0], cameras=cameras)


def extrinsics_report(est: Estimates) -> dict[str, Any] | None:
    """``report.json``'s ``cameras`` (None when the run calibrated none)."""
    if not est.extrinsics:
        return None
    out: dict[str, Any] = {}
    for name, r in est.extrinsics.items():
        T = r.get("T_robot_cam")
        entry: dict[str, Any] = {
            "calibrated": isinstance(T, np.ndarray),
            "prior": bool(r.get("prior")),
            "observations": r.get("observations", 0),
        }
        if isinstance(T, np.ndarray):
            p, q = T_to_pos_quat(T)
            entry["T_robot_cam"] = {
                "position": [round(float(x), 6) for x in p],
                "orientation": [round(float(x), 8) for x in q],
            }
            entry["initialised_at_frame"] = r.get("initialised_at_frame")
        else:
            entry["observations_held"] = r.get("observations_held", 0)
        cov = r.get("covariance")
        if isinstance(cov, np.ndarray):
            sig = np.sqrt(np.clip(np.diag(cov), 0.0, None))
            entry["sigma_rot_deg"] = [float(np.degrees(s)) for s in sig[:3]]
            entry["sigma_trans_m"] = [float(s) for s in sig[3:]]
            entry["covariance"] = [[float(x) for x in row] for row in cov]
        out[name] = entry
    return out
