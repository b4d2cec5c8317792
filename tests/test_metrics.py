"""Metrics: alignment invariance, the paper's drift on a worked example, degenerate geometry."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tagslam.core.geometry import make_T, rot_z, se3_exp
from tagslam.eval.metrics import align_tag_maps, ate, checkpoints_every, paper_drift, tag_map_error

R_WALL = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])


def corridor_tags(n=10):
    return {i: make_T(R_WALL, [0.6 * i, 1.5, 0.4]) for i in range(n)}  # collinear centres


def test_rigidly_moved_map_has_zero_error(rng):
    true = corridor_tags()
    G = se3_exp(rng.normal(size=6))
    est = {i: G @ T for i, T in true.items()}
    A = align_tag_maps(est, true)
    assert A is not None
    e: dict[str, Any] = tag_map_error(est, true, A)
    assert e["position_rmse_m"] < 1e-9 and e["rotation_rmse_deg"] < 1e-6


def test_straight_line_trajectory_aligns(rng):
    """A corridor's trajectory is a line: evo's position-only Umeyama is degenerate on it."""
    stamps = np.arange(50) * 0.1
    T_true = np.array([make_T(np.eye(3), [0.1 * k, 0, 0]) for k in range(50)])
    G = se3_exp(rng.normal(size=6))
    T_est = np.einsum("ij,njk->nik", G, T_true)
    stats: Any  # ate's stats hold floats, None and the alignment's name
    stats, _A = ate(stamps, T_est, stamps, T_true)
    assert stats["rmse_m"] < 1e-9 and stats["alignment"] == "se3_trajectory"
    stats, _ = ate(stamps, T_est, stamps, T_true, np.linalg.inv(G))
    assert stats["rmse_m"] < 1e-9 and stats["alignment"] == "se3_tag_corners"


def test_tag_error_is_measured_after_alignment(rng):
    true = corridor_tags()
    est = dict(true)
    est[4] = make_T(R_WALL, [0.6 * 4 + 0.05, 1.5, 0.4])
    A = align_tag_maps(est, true)
    assert A is not None
    e: dict[str, Any] = tag_map_error(est, true, A)
    assert 0.01 < e["position_max_m"] < 0.06


def test_paper_drift_worked_example():
    # truth: stops at x = 0, 1, 2, 3; estimate: each step 1.1 m long -> residual 0.1 m per step
    stamps = np.arange(4.0)
    T_true = np.array([make_T(np.eye(3), [x, 0, 0]) for x in (0, 1, 2, 3)])
    T_est = np.array([make_T(np.eye(3), [x, 0, 0]) for x in (0, 1.1, 2.2, 3.3)])
    stops = [(t, t) for t in stamps]
    d: dict[str, Any] = paper_drift(stamps, T_est, stamps, T_true, stops)
    assert np.allclose(d["step_residual_m"], [0.1, 0.1, 0.1])
    assert np.allclose(d["cumulative_error_m"], [0.1, 0.2, 0.3])
    assert abs(d["cm_per_m"] - 10.0) < 1e-9  # 30 cm over 3 m


def test_checkpoints_every_metre():
    stamps = np.arange(31) * 0.1
    T = np.array([make_T(rot_z(0), [0.1 * k, 0, 0]) for k in range(31)])
    marks = checkpoints_every(stamps, T, 1.0)
    assert [round(a, 6) for a, _ in marks] == [0.0, 1.0, 2.0, 3.0]


def test_no_shared_stamps_gives_no_number():
    stats, _ = ate(
        np.array([100.0, 101.0, 102.0]),
        np.array([np.eye(4)] * 3),
        np.arange(3.0),
        np.array([np.eye(4)] * 3),
    )
    assert stats["rmse_m"] is None and stats["poses"] == 0


# --- issue 3: ATE alignment, RPE, known drift, final error ------------------------------------

from tagslam.eval.metrics import ate_from_associated, distance_along, final_position_error, rpe  # noqa: E402


def straight(n=41, step=0.25):
    """A 10 m straight path along x, one pose per 0.25 m, one stamp per pose."""
    return np.arange(n) * 1.0, np.array([make_T(np.eye(3), [step * k, 0, 0]) for k in range(n)])


def test_rigidly_transformed_trajectory_has_zero_ate_after_se3_and_not_without(rng):
    stamps = np.arange(60) * 0.1
    T_true = np.array(
        [make_T(rot_z(0.05 * k), [np.cos(0.1 * k), np.sin(0.1 * k), 0]) for k in range(60)]
    )
    G = se3_exp(np.array([0.1, -0.2, 0.3, 1.0, 2.0, -0.5]))
    T_est = np.einsum("ij,njk->nik", G, T_true)
    aligned: Any  # ate's stats hold floats, None and the alignment's name
    aligned, _ = ate(stamps, T_est, stamps, T_true)
    assert aligned["rmse_m"] < 1e-9
    unaligned: dict[str, Any] = ate_from_associated(stamps, T_est, T_true)
    assert unaligned["rmse_m"] > 0.5


def test_ate_statistics_by_hand():
    stamps, T_true = straight(5)
    offsets = [0.0, 0.1, 0.0, 0.3, 0.0]  # y offsets, m
    T_est = np.array([make_T(np.eye(3), T[:3, 3] + [0, d, 0]) for T, d in zip(T_true, offsets)])
    s: dict[str, Any] = ate_from_associated(stamps, T_est, T_true)
    assert abs(s["rmse_m"] - np.sqrt((0.01 + 0.09) / 5)) < 1e-12
    assert abs(s["max_m"] - 0.3) < 1e-12 and s["median_m"] == 0.0


def test_known_scale_drift_gives_known_rpe_and_cm_per_m():
    # Every metre estimated as 1.02 m: 2 cm of error per metre, the paper's metric says 2 cm/m.
    stamps, T_true = straight()
    T_est = T_true.copy()
    T_est[:, 0, 3] *= 1.02
    r: dict[str, dict[str, Any]] = rpe(stamps, T_est, T_true)
    assert r["per_m"]["pairs"] >= 9
    assert abs(r["per_m"]["trans_rmse_m"] - 0.02) < 1e-9 and r["per_m"]["rot_rmse_deg"] < 1e-9
    assert r["per_deg"]["pairs"] == 0 and r["per_deg"]["rot_rmse_deg"] is None  # never turns
    stops = [(t, t) for t in stamps[::4]]  # every metre
    d: dict[str, Any] = paper_drift(stamps, T_est, stamps, T_true, stops)
    assert abs(d["cm_per_m"] - 2.0) < 1e-9 and d["travelled_m"] == 10.0
    f: dict[str, Any] = final_position_error(T_est, T_true)
    assert abs(f["error_m"] - 0.2) < 1e-9 and abs(f["percent_of_distance"] - 2.0) < 1e-9


def test_known_heading_drift_gives_known_rpe_per_degree():
    # Turning on the spot, 1 deg per pose; the estimate turns 1.1 deg: 10% rotation error.
    stamps = np.arange(61) * 1.0
    T_true = np.array([make_T(rot_z(np.radians(k)), [0, 0, 0]) for k in range(61)])
    T_est = np.array([make_T(rot_z(np.radians(1.1 * k)), [0, 0, 0]) for k in range(61)])
    r: dict[str, Any] = rpe(stamps, T_est, T_true, delta_deg=10.0)["per_deg"]
    assert r["pairs"] >= 5
    assert abs(r["rot_rmse_deg"] - 1.0) < 1e-6 and abs(r["rot_rmse_deg_per_deg"] - 0.1) < 1e-7


def test_distance_along():
    p = np.array([[0, 0, 0], [3, 4, 0], [3, 4, 1.0]])
    assert np.allclose(distance_along(p), [0, 5, 6])


def test_nees_of_poses_drawn_from_their_covariance_is_six_in_any_gauge():
    """Errors drawn from the covariance in the right tangent ([rot; trans]) give a NEES of 6 on
    average, whatever gauge ``T_est_true`` carries the truth into; errors twice as large, 24."""
    from tagslam.eval.metrics import nees

    rng = np.random.default_rng(7)
    n = 2000
    C = np.diag([1e-4, 4e-4, 9e-5, 1e-6, 4e-6, 2.5e-5])
    L_chol = np.linalg.cholesky(C)
    T_true = {k: make_T(rot_z(0.01 * k), [0.1 * k, 0.0, 1.0]) for k in range(n)}
    T_gauge = make_T(rot_z(0.4), [2.0, -1.0, 0.3])
    for scale, expected in ((1.0, 6.0), (2.0, 24.0)):
        T_est = {
            k: T_gauge @ T @ se3_exp(scale * L_chol @ rng.normal(size=6)) for k, T in T_true.items()
        }
        r = nees(T_est, dict.fromkeys(T_true, C), T_true, T_gauge)
        assert r["poses"] == n
        mean = r["mean"]
        assert isinstance(mean, float) and abs(mean - expected) < 0.06 * expected, (scale, mean)
    assert nees({}, {}, {}, np.eye(4))["mean"] is None


def test_map_gauge_is_the_best_measured_tag_unless_the_map_frame_was_given():
    from tagslam.core.records import Estimate, GroundTruth, TagEstimate
    from tagslam.eval.evaluate import map_gauge

    T_true = {1: make_T(np.eye(3), [0.0, 0.0, 0.0]), 2: make_T(rot_z(0.3), [1.0, 0.0, 0.0])}
    T_map = make_T(rot_z(1.0), [5.0, 2.0, 0.0])  # where the estimate's frame is in the truth's
    tight, loose = np.eye(6) * 1e-8, np.eye(6) * 1e-4
    tags = {
        t: TagEstimate(t, "tag36h11", 0.2, np.linalg.inv(T_map) @ T, c, 10)
        for (t, T), c in zip(T_true.items(), (loose, tight))
    }
    gt = GroundTruth(Path("gt"), np.zeros(1), np.eye(4)[None], T_true)
    est = Estimate("isam2", tags, np.zeros(1), np.eye(4)[None])
    T_est_true, tag = map_gauge(est, gt)
    assert tag == 2  # the smallest covariance: the anchor the others are relative to
    assert np.allclose(T_est_true @ T_true[2], tags[2].T_world_tag)
    assert np.allclose(T_est_true, np.linalg.inv(T_map))
    anchored = Estimate("isam2", tags, np.zeros(1), np.eye(4)[None], anchored=True)
    T_given, tag = map_gauge(anchored, gt)
    assert tag is None and np.allclose(T_given, np.eye(4))
