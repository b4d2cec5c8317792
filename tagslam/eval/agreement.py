"""How far one result is from another of the same recording: tags, cameras, tracks, corners.

Pure functions on arrays, for comparing tagslam's result with TagSLAM's own
(``benchmarks/tagslam_suite.py``, ``tests/test_tagslam_data.py``). Neither is ground truth, and
both are in the same map frame (the setup's posed tags fix it), so nothing is aligned:

* **Tags**: per tag shared by both, ``|p_a - p_b|`` (m) and the angle of ``R_b^T R_a`` (deg);
  median and max over the tags without a prior; the tags with a prior apart (both tools hold
  them to it, so they are no test of agreement); the reference's tags the estimate lacks.
* **Cameras**: the same per ``T_body_cam``.
* **Tracks**: poses associated by stamp (within 1 ms): coverage (the share of the reference's
  poses the estimate has), RMS and max position difference, max rotation difference.
* **Corners**: the reprojection error of each of two solutions (poses per frame, tags, cameras)
  over the same detected corners: those of every detection whose frame, tag and camera both
  solutions hold, in front of both cameras.

``tests/test_tagslam_suite.py`` checks each on tiny made-up inputs.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tagslam.core.camera import CameraModel
from tagslam.core.geometry import inv_T, rotation_angle
from tagslam.core.records import Detection
from tagslam.eval.metrics import associate, resampled_interval, tag_corner_points


def pose_difference(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """``(|p_a - p_b| m, angle of R_b^T R_a deg)``."""
    dp = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))
    return dp, float(np.degrees(rotation_angle(T_b[:3, :3].T @ T_a[:3, :3])))


def _stats(values: list[float]) -> tuple[float | None, float | None]:
    return (float(np.median(values)), max(values)) if values else (None, None)


def tag_agreement(
    est: dict[int, np.ndarray], ref: dict[int, np.ndarray], prior: Iterable[int] = ()
) -> dict[str, Any]:
    """``T_map_tag`` of ``est`` against ``ref`` (see the module docstring); ``prior``: the ids
    with a prior in the setup. Lengths in m, angles in deg; None where no tag counts."""
    prior = set(prior)
    d = {t: pose_difference(est[t], T) for t, T in ref.items() if t in est}
    free = [t for t in d if t not in prior]
    median, largest = _stats([d[t][0] for t in free])
    return {
        "reference": len(ref),
        "missing": sorted(set(ref) - set(est)),
        "free": len(free),
        "median_m": median,
        "max_m": largest,
        "rot_max_deg": max((d[t][1] for t in free), default=None),
        "prior": len(d) - len(free),
        "prior_max_m": max((d[t][0] for t in d if t in prior), default=None),
    }


def camera_agreement(est: dict[str, np.ndarray], ref: dict[str, np.ndarray]) -> dict[str, Any]:
    """``T_body_cam`` of ``est`` against ``ref``, per camera ``[m, deg]`` and the largest."""
    d = {c: pose_difference(est[c], T) for c, T in ref.items() if c in est}
    return {
        "reference": len(ref),
        "missing": sorted(set(ref) - set(est)),
        "cameras": {c: list(v) for c, v in sorted(d.items())},
        "max_m": max((v[0] for v in d.values()), default=None),
        "max_deg": max((v[1] for v in d.values()), default=None),
    }


def track_agreement(
    stamps_est: np.ndarray,
    T_est: np.ndarray,
    stamps_ref: np.ndarray,
    T_ref: np.ndarray,
    max_diff_s: float = 1e-3,
) -> dict[str, Any]:
    """A track (stamps, Nx4x4) against the reference's, associated by stamp within
    ``max_diff_s`` (with approximate sync, a setup's sync tolerance: a frame of several cameras
    takes the first message's stamp, TagSLAM's may take another camera's)."""
    i, j = associate(stamps_est, stamps_ref, max_diff_s)
    d = [pose_difference(T_est[a], T_ref[b]) for a, b in zip(i, j, strict=True)]
    pos = np.array([x[0] for x in d])
    return {
        "reference_poses": len(stamps_ref),
        "poses": len(d),
        "coverage": len(d) / len(stamps_ref) if len(stamps_ref) else None,
        "rms_m": float(np.sqrt(np.mean(pos**2))) if d else None,
        "max_m": float(pos.max()) if d else None,
        "max_deg": max((x[1] for x in d), default=None),
    }


@dataclass(frozen=True)
class Solution:
    """One result to project: ``T_world_robot`` per frame index, ``tags`` id -> (T_world_tag,
    size m), ``cameras`` by name (intrinsics and ``T_robot_cam``), ``frame_tags`` the tags of
    moving bodies per frame."""

    T_world_robot: dict[int, np.ndarray]
    tags: dict[int, tuple[np.ndarray, float]]
    cameras: dict[str, CameraModel]
    # tags on moving bodies: (frame, id) -> (T_world_body T_body_tag, size m), over ``tags``
    frame_tags: dict[tuple[int, int], tuple[np.ndarray, float]] = field(default_factory=dict)


def corner_errors(detections: list[Detection], sol: Solution) -> np.ndarray:
    """Pixel distance (Nx4) of each detection's corners from ``sol``'s projection of its tag;
    a NaN row where ``sol`` lacks the frame, the tag or the camera, or a corner is behind it."""
    out = np.full((len(detections), 4), np.nan)
    for k, d in enumerate(detections):
        T_wr = sol.T_world_robot.get(d.frame)
        tag = sol.frame_tags.get((d.frame, d.tag_id)) or sol.tags.get(d.tag_id)
        cam = sol.cameras.get(d.camera)
        if T_wr is None or tag is None or cam is None:
            continue
        T_cam_world = inv_T(T_wr @ cam.T_robot_cam)
        p = tag_corner_points(tag[0], tag[1]) @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        uv, in_front = cam.project(p)
        if in_front.all():
            out[k] = np.linalg.norm(uv - d.corners_px, axis=1)
    return out


def shared_reprojection(
    detections: Iterable[Detection], solutions: dict[str, Solution]
) -> dict[str, Any]:
    """Each solution's reprojection error (px: RMS, median, max) over the same corners, those
    every solution can project; ``detections`` and ``corners``: how many; with two solutions,
    ``difference_interval_px``: the 95 % interval of the first's RMS less the second's over the
    detections resampled (:func:`~tagslam.eval.metrics.resampled_interval`)."""
    dets = list(detections)
    errs = {name: corner_errors(dets, sol) for name, sol in solutions.items()}
    both = np.ones(len(dets), bool)
    for e in errs.values():
        both &= np.isfinite(e).all(axis=1)
    out: dict[str, Any] = {"detections": int(both.sum()), "corners": 4 * int(both.sum())}
    for name, e in errs.items():
        x = e[both].ravel()
        out[name] = {
            "rms_px": float(np.sqrt(np.mean(x**2))) if x.size else None,
            "median_px": float(np.median(x)) if x.size else None,
            "max_px": float(x.max()) if x.size else None,
        }
    if len(errs) == 2 and both.any():
        a, b = ((e[both] ** 2).sum(axis=1) for e in errs.values())
        out["difference_interval_px"] = resampled_interval(a, b)
    return out
