"""Accuracy metrics against ground truth: pure functions on arrays.

An estimate lives in its own map frame (the first tag seen, or the anchor), so it is first
brought into the ground truth's frame by one SE(3) alignment, stated in every report:

* **Alignment** (``se3_tag_corners``): Umeyama's least-squares SE(3) (no scale) between the
  estimated and true corner points of the shared tags (4 per tag). Corners rather than tag
  centres, because the centres of a corridor's tags are collinear and leave the rotation about
  that line undetermined. Where no tag is shared the trajectory positions are aligned instead
  (``se3_trajectory``, evo), with a pose-axis fallback for straight-line paths.
* **Tag map error**: per tag ``|p_est - p_true|`` after the alignment: RMSE and max, m;
  rotation error in degrees.
* **ATE**: robot positions associated by stamp (within 1 ms), after the same alignment; RMSE,
  median and max from evo's APE on the translation part, m. No alignment at all when the map
  was anchored with a given pose (:mod:`tagslam.eval.evaluate` decides).
* **RPE** (evo): relative poses between pairs of associated poses ``delta_m`` = 1 m apart along
  the truth, their translation error (m, per metre travelled) and rotation error (deg); and
  pairs whose true heading differs by ``delta_deg`` = 10 deg, rotation error per degree turned.
  Relative poses need no alignment.
* **Final position error**: ``|p_est - p_true|`` at the last associated pose, after alignment,
  and as a percentage of the true path length.
* **Drift, the paper's way** (Goo et al., section 4): at each marked stop k (or, where the
  sequence has none, each time the true path has covered another ``step_m`` metres) the
  robot position; the residual of each step is ``e_k = |(p_k - p_{k-1}) - (g_k - g_{k-1})|``
  (estimated minus true displacement), the cumulative error ``E = sum_k e_k``, and the error
  per metre travelled ``100 E / sum_k |g_k - g_{k-1}|`` in cm/m. The paper reports 20.3 cm/m
  for its chaining and 26.5 cm/m for AMCL.

evo supplies the Umeyama fit and APE; nothing here re-implements them.
"""

from __future__ import annotations

import numpy as np

from tagslam.core.geometry import inv_T, rotation_angle, se3_log


def percentile(xs: list[float], q: float) -> float | None:
    """The ``q``-th percentile of ``xs``, or None for no values (a report's timing of no frames)."""
    return float(np.percentile(xs, q)) if xs else None


def align_points(est_xyz: np.ndarray, true_xyz: np.ndarray) -> np.ndarray:
    """``T_true_est`` (4x4) from Umeyama's least-squares fit of Nx3 point sets (N >= 3)."""
    from evo.core.geometry import umeyama_alignment

    r, t, _ = umeyama_alignment(np.asarray(est_xyz, float).T, np.asarray(true_xyz, float).T, False)
    T = np.eye(4)
    T[:3, :3] = r
    T[:3, 3] = t
    return T


def tag_corner_points(T_world_tag: np.ndarray, size: float) -> np.ndarray:
    """The 4 corners (4x3, m) of a tag in the world, OpenCV order (TL, TR, BR, BL)."""
    h = 0.5 * size
    c = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    return c @ T_world_tag[:3, :3].T + T_world_tag[:3, 3]


def align_tag_maps(
    T_world_tag_est: dict[int, np.ndarray],
    T_world_tag_true: dict[int, np.ndarray],
    size: float = 0.2,
) -> np.ndarray | None:
    """``T_true_est`` fitting the corner points of the shared tags; None when none is shared.

    ``size`` only sets the spread of the points: it weighs rotation against translation, so one
    common size is used for every tag.
    """
    ids = sorted(set(T_world_tag_est) & set(T_world_tag_true))
    if not ids:
        return None
    est = np.concatenate([tag_corner_points(T_world_tag_est[i], size) for i in ids])
    true = np.concatenate([tag_corner_points(T_world_tag_true[i], size) for i in ids])
    return align_points(est, true)


def tag_map_error(
    T_world_tag_est: dict[int, np.ndarray],
    T_world_tag_true: dict[int, np.ndarray],
    T_true_est: np.ndarray,
) -> dict[str, float | int | None]:
    """Tag position and rotation errors after the alignment ``T_true_est`` (module docstring)."""
    ids = sorted(set(T_world_tag_est) & set(T_world_tag_true))
    if not ids:
        return {
            "tags": 0,
            "position_rmse_m": None,
            "position_max_m": None,
            "rotation_rmse_deg": None,
        }
    aligned = {i: T_true_est @ T_world_tag_est[i] for i in ids}
    err = np.array([np.linalg.norm(aligned[i][:3, 3] - T_world_tag_true[i][:3, 3]) for i in ids])
    rot = np.array(
        [
            np.degrees(rotation_angle(T_world_tag_true[i][:3, :3].T @ aligned[i][:3, :3]))
            for i in ids
        ]
    )
    return {
        "tags": len(ids),
        "position_rmse_m": float(np.sqrt(np.mean(err**2))),
        "position_max_m": float(err.max()),
        "rotation_rmse_deg": float(np.sqrt(np.mean(rot**2))),
        "rotation_max_deg": float(rot.max()),
    }


def nees(
    T_est: dict[int, np.ndarray],
    cov_est: dict[int, np.ndarray],
    T_true: dict[int, np.ndarray],
    T_est_true: np.ndarray,
) -> dict[str, float | int | list[float] | None]:
    """Normalised estimation error squared of poses with a covariance (right tangent,
    [rot; trans]): ``e = Log(T_est^-1 T_est_true T_true)``, ``NEES = e^T C^-1 e``. Consistent
    covariances give a mean of 6 (the dof); ``band_95`` is the mean's 95 % band for that many
    independent poses (mean of chi-square(6) has a standard deviation of sqrt(12 / n)); errors
    of poses solved together are correlated, so it is a guide, not a test."""
    ids = sorted(k for k in set(T_est) & set(T_true) & set(cov_est) if cov_est[k] is not None)
    vals = []
    for k in ids:
        e = se3_log(inv_T(T_est[k]) @ T_est_true @ T_true[k])
        try:
            vals.append(float(e @ np.linalg.solve(np.asarray(cov_est[k]), e)))
        except np.linalg.LinAlgError:
            continue
    if not vals:
        return {
            "poses": 0,
            "mean": None,
            "median": None,
            "p95": None,
            "expected": 6.0,
            "band_95": None,
        }
    v = np.array(vals)
    half = 2.0 * np.sqrt(12.0 / len(v))
    return {
        "poses": len(v),
        "mean": float(v.mean()),
        "median": float(np.median(v)),  # of chi-square(6): 5.35
        "p95": float(np.percentile(v, 95)),  # of chi-square(6): 12.6
        "expected": 6.0,
        "band_95": [float(max(6.0 - half, 0.0)), float(6.0 + half)],
    }


def _evo_traj(stamps: np.ndarray, poses: np.ndarray):
    from evo.core.trajectory import PoseTrajectory3D

    return PoseTrajectory3D(
        poses_se3=[np.asarray(T) for T in poses], timestamps=np.asarray(stamps, float)
    )


def associate(
    stamps_est: np.ndarray, stamps_true: np.ndarray, max_diff_s: float = 1e-3
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``(i_est, i_true)`` of stamps that agree within ``max_diff_s`` (nearest)."""
    stamps_est = np.asarray(stamps_est, float)
    stamps_true = np.asarray(stamps_true, float)
    if len(stamps_est) == 0 or len(stamps_true) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    order = np.argsort(stamps_true)
    st = stamps_true[order]
    j = (
        np.clip(np.searchsorted(st, stamps_est), 1, len(st) - 1)
        if len(st) > 1
        else np.zeros(len(stamps_est), int)
    )
    if len(st) > 1:
        j = np.where(np.abs(st[j - 1] - stamps_est) <= np.abs(st[j] - stamps_est), j - 1, j)
    ok = np.abs(st[j] - stamps_est) <= max_diff_s
    return np.nonzero(ok)[0], order[j[ok]]


def align_trajectories(T_est: np.ndarray, T_true: np.ndarray, axis_m: float = 1.0) -> np.ndarray:
    """``T_true_est`` from associated poses: positions, plus points ``axis_m`` along each pose's
    axes when the positions alone are degenerate (a straight line)."""
    pe, pt = np.asarray(T_est)[:, :3, 3], np.asarray(T_true)[:, :3, 3]
    if np.linalg.matrix_rank(np.cov(pt.T), tol=1e-8) >= 2:
        return align_points(pe, pt)
    axes = np.eye(3) * axis_m
    pe = np.concatenate([pe] + [pe + np.asarray(T_est)[:, :3, :3] @ a for a in axes])
    pt = np.concatenate([pt] + [pt + np.asarray(T_true)[:, :3, :3] @ a for a in axes])
    return align_points(pe, pt)


def ate_from_associated(
    stamps: np.ndarray, T_est_aligned: np.ndarray, T_true: np.ndarray
) -> dict[str, object]:
    """ATE of associated, already aligned positions (evo APE, translation part): RMSE, median
    and max."""
    from evo.core import metrics

    n = len(stamps)
    if n < 2:
        return {"poses": int(n), "rmse_m": None, "median_m": None, "max_m": None}
    est = _evo_traj(stamps, T_est_aligned)
    ref = _evo_traj(stamps, T_true)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    s = ape.get_all_statistics()
    return {
        "poses": int(n),
        "rmse_m": float(s["rmse"]),
        "median_m": float(s["median"]),
        "max_m": float(s["max"]),
    }


def ate(
    stamps_est: np.ndarray,
    T_est: np.ndarray,
    stamps_true: np.ndarray,
    T_true: np.ndarray,
    T_true_est: np.ndarray | None = None,
) -> tuple[dict[str, object], np.ndarray]:
    """ATE of positions after ``T_true_est``, or a trajectory alignment when None.

    Returns (stats, the alignment used).
    """
    i_est, i_true = associate(stamps_est, stamps_true)
    alignment = "se3_tag_corners" if T_true_est is not None else "se3_trajectory"
    if len(i_est) < 2 or (T_true_est is None and len(i_est) < 3):
        stats: dict[str, object] = {
            "poses": len(i_est),
            "rmse_m": None,
            "median_m": None,
            "max_m": None,
            "alignment": alignment,
        }
        return stats, (np.eye(4) if T_true_est is None else T_true_est)
    Te, Tt = np.asarray(T_est)[i_est], np.asarray(T_true)[i_true]
    if T_true_est is None:
        T_true_est = align_trajectories(Te, Tt)
    stats = ate_from_associated(np.asarray(stamps_est)[i_est], apply_alignment(T_true_est, Te), Tt)
    stats["alignment"] = alignment
    return stats, T_true_est


def rpe(
    stamps: np.ndarray,
    T_est: np.ndarray,
    T_true: np.ndarray,
    delta_m: float = 1.0,
    delta_deg: float = 10.0,
) -> dict[str, dict[str, float | int | None]]:
    """Relative pose error (evo RPE) of associated poses; needs no alignment.

    ``per_m``: pairs ``delta_m`` metres apart along the truth; the translation error (m) and the
    rotation error (deg) of the relative pose, RMSE/median/max. ``per_deg``: pairs whose true
    heading differs by ``delta_deg``; rotation error (deg) RMSE and that RMSE per degree turned.
    A trajectory too short or too straight for any pair gives None.
    """
    from evo.core import metrics
    from evo.core.filters import FilterException

    def run(relation, delta: float, unit) -> dict[str, float] | None:
        if len(stamps) < 2:
            return None
        m = metrics.RPE(relation, delta=delta, delta_unit=unit, all_pairs=False)
        try:
            m.process_data((_evo_traj(stamps, T_true), _evo_traj(stamps, T_est)))
        except (FilterException, metrics.MetricsException):
            return None
        if len(m.error) == 0:
            return None
        s = m.get_all_statistics()
        return {
            "pairs": len(m.error),
            "rmse": float(s["rmse"]),
            "median": float(s["median"]),
            "max": float(s["max"]),
        }

    tr = run(metrics.PoseRelation.translation_part, delta_m, metrics.Unit.meters)
    rot = run(metrics.PoseRelation.rotation_angle_deg, delta_m, metrics.Unit.meters)
    rd = run(metrics.PoseRelation.rotation_angle_deg, delta_deg, metrics.Unit.degrees)
    g = lambda d, k: None if d is None else d[k]  # noqa: E731
    return {
        "per_m": {
            "delta_m": delta_m,
            "pairs": g(tr, "pairs") or 0,
            "trans_rmse_m": g(tr, "rmse"),
            "trans_median_m": g(tr, "median"),
            "trans_max_m": g(tr, "max"),
            "rot_rmse_deg": g(rot, "rmse"),
            "rot_median_deg": g(rot, "median"),
            "rot_max_deg": g(rot, "max"),
        },
        "per_deg": {
            "delta_deg": delta_deg,
            "pairs": g(rd, "pairs") or 0,
            "rot_rmse_deg": g(rd, "rmse"),
            "rot_max_deg": g(rd, "max"),
            "rot_rmse_deg_per_deg": None if rd is None else rd["rmse"] / delta_deg,
        },
    }


def distance_along(positions: np.ndarray) -> np.ndarray:
    """Cumulative path length (N,) of Nx3 positions, from 0 at the first."""
    p = np.asarray(positions, float).reshape(-1, 3)
    if len(p) == 0:
        return np.zeros(0)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def final_position_error(T_est_aligned: np.ndarray, T_true: np.ndarray) -> dict[str, float | None]:
    """``|p_est - p_true|`` at the last associated pose, and as a percentage of the true path
    length over the associated poses."""
    if len(T_true) < 2:
        return {"error_m": None, "distance_m": None, "percent_of_distance": None}
    err = float(
        np.linalg.norm(np.asarray(T_est_aligned)[-1, :3, 3] - np.asarray(T_true)[-1, :3, 3])
    )
    dist = float(distance_along(np.asarray(T_true)[:, :3, 3])[-1])
    return {
        "error_m": err,
        "distance_m": dist,
        "percent_of_distance": 100.0 * err / dist if dist > 0 else None,
    }


def checkpoints_every(
    stamps_true: np.ndarray, T_true: np.ndarray, step_m: float = 1.0
) -> list[tuple[float, float]]:
    """Stamps at which the true path has covered another ``step_m`` metres, as 0-length stops."""
    p = np.asarray(T_true)[:, :3, 3]
    d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    marks = []
    next_mark = 0.0
    for t, di in zip(stamps_true, d):
        if di >= next_mark - 1e-9:
            marks.append((float(t), float(t)))
            next_mark += step_m
    return marks


def _mean_position(
    stamps: np.ndarray, positions: np.ndarray, window: tuple[float, float], tol: float = 1e-3
) -> np.ndarray | None:
    m = (stamps >= window[0] - tol) & (stamps <= window[1] + tol)
    return positions[m].mean(axis=0) if m.any() else None


def paper_drift(
    stamps_est: np.ndarray,
    T_est_aligned: np.ndarray,
    stamps_true: np.ndarray,
    T_true: np.ndarray,
    stops: list[tuple[float, float]],
) -> dict[str, object]:
    """The paper's per-step residual, cumulative error and cm per metre (see module docstring).

    ``series`` holds the checkpoints used: their mid stamps and estimated and true positions.

    ``stops`` are (start, end) stamp windows; the position at a stop is the mean over the frames
    inside its window. Stops the estimate has no pose for are skipped (and counted).
    """
    pe = np.asarray(T_est_aligned)[:, :3, 3] if len(T_est_aligned) else np.zeros((0, 3))
    pt = np.asarray(T_true)[:, :3, 3]
    est_pts, true_pts, used, skipped = [], [], [], 0
    for w in stops:
        e = _mean_position(np.asarray(stamps_est), pe, w)
        g = _mean_position(np.asarray(stamps_true), pt, w)
        if e is None or g is None:
            skipped += 1
            continue
        est_pts.append(e)
        true_pts.append(g)
        used.append(0.5 * (w[0] + w[1]))
    series = {
        "stamps": used,
        "est": [p.tolist() for p in est_pts],
        "true": [p.tolist() for p in true_pts],
    }
    if len(est_pts) < 2:
        return {"stops": len(est_pts), "stops_skipped": skipped, "cm_per_m": None, "series": series}
    E, G = np.array(est_pts), np.array(true_pts)
    residual = np.linalg.norm(np.diff(E, axis=0) - np.diff(G, axis=0), axis=1)
    travelled = float(np.linalg.norm(np.diff(G, axis=0), axis=1).sum())
    cumulative = np.cumsum(residual)
    return {
        "stops": len(est_pts),
        "stops_skipped": skipped,
        "travelled_m": travelled,
        "step_residual_m": residual.tolist(),
        "cumulative_error_m": cumulative.tolist(),
        "cm_per_m": float(100.0 * cumulative[-1] / travelled) if travelled > 0 else None,
        "series": series,
    }


def apply_alignment(T_true_est: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Express Nx4x4 poses of the estimate's frame in the ground truth's frame."""
    return np.einsum("ij,njk->nik", T_true_est, np.asarray(poses).reshape(-1, 4, 4))


RESAMPLES = 2000  # draws of resampled_interval


def resampled_interval(
    ss_a: list[float] | np.ndarray, ss_b: list[float] | np.ndarray, corners: int = 4
) -> tuple[float, float] | None:
    """The 95 % interval of ``RMS(a) - RMS(b)`` (px, over corner distances) with the same
    sightings resampled with replacement (paired: both fits' residuals of each drawn sighting;
    seeded). ``ss_*``: per sighting, its ``corners`` corners' squared distances summed. None when
    the two do not list the same number of sightings (tests/test_results.py)."""
    a, b = np.asarray(ss_a, np.float64), np.asarray(ss_b, np.float64)
    if len(a) != len(b) or len(a) == 0:
        return None
    idx = np.random.default_rng(0).integers(0, len(a), size=(RESAMPLES, len(a)))
    d = np.sqrt(a[idx].mean(axis=1) / corners) - np.sqrt(b[idx].mean(axis=1) / corners)
    lo, hi = np.percentile(d, [2.5, 97.5])
    return float(lo), float(hi)
