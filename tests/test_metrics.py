"""Metrics: alignment invariance, the paper's drift on a worked example, degenerate geometry."""

from __future__ import annotations

import numpy as np

from tagslam.geometry import make_T, rot_z, se3_exp
from tagslam.metrics import align_tag_maps, ate, checkpoints_every, paper_drift, tag_map_error

R_WALL = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])


def corridor_tags(n=10):
    return {i: make_T(R_WALL, [0.6 * i, 1.5, 0.4]) for i in range(n)}  # collinear centres


def test_rigidly_moved_map_has_zero_error(rng):
    true = corridor_tags()
    G = se3_exp(rng.normal(size=6))
    est = {i: G @ T for i, T in true.items()}
    A = align_tag_maps(est, true)
    e = tag_map_error(est, true, A)
    assert e["position_rmse_m"] < 1e-9 and e["rotation_rmse_deg"] < 1e-6


def test_straight_line_trajectory_aligns(rng):
    """A corridor's trajectory is a line: evo's position-only Umeyama is degenerate on it."""
    stamps = np.arange(50) * 0.1
    T_true = np.array([make_T(np.eye(3), [0.1 * k, 0, 0]) for k in range(50)])
    G = se3_exp(rng.normal(size=6))
    T_est = np.einsum("ij,njk->nik", G, T_true)
    stats, A = ate(stamps, T_est, stamps, T_true)
    assert stats["rmse_m"] < 1e-9 and stats["alignment"] == "se3_trajectory"
    stats, _ = ate(stamps, T_est, stamps, T_true, np.linalg.inv(G))
    assert stats["rmse_m"] < 1e-9 and stats["alignment"] == "se3_tag_corners"


def test_tag_error_is_measured_after_alignment(rng):
    true = corridor_tags()
    est = dict(true)
    est[4] = make_T(R_WALL, [0.6 * 4 + 0.05, 1.5, 0.4])
    e = tag_map_error(est, true, align_tag_maps(est, true))
    assert 0.01 < e["position_max_m"] < 0.06


def test_paper_drift_worked_example():
    # truth: stops at x = 0, 1, 2, 3; estimate: each step 1.1 m long -> residual 0.1 m per step
    stamps = np.arange(4.0)
    T_true = np.array([make_T(np.eye(3), [x, 0, 0]) for x in (0, 1, 2, 3)])
    T_est = np.array([make_T(np.eye(3), [x, 0, 0]) for x in (0, 1.1, 2.2, 3.3)])
    stops = [(t, t) for t in stamps]
    d = paper_drift(stamps, T_est, stamps, T_true, stops)
    assert np.allclose(d["step_residual_m"], [0.1, 0.1, 0.1])
    assert np.allclose(d["cumulative_error_m"], [0.1, 0.2, 0.3])
    assert abs(d["cm_per_m"] - 10.0) < 1e-9  # 30 cm over 3 m


def test_checkpoints_every_metre():
    stamps = np.arange(31) * 0.1
    T = np.array([make_T(rot_z(0), [0.1 * k, 0, 0]) for k in range(31)])
    marks = checkpoints_every(stamps, T, 1.0)
    assert [round(a, 6) for a, _ in marks] == [0.0, 1.0, 2.0, 3.0]


def test_no_shared_stamps_gives_no_number():
    stats, _ = ate(np.array([100.0, 101.0, 102.0]), np.array([np.eye(4)] * 3), np.arange(3.0), np.array([np.eye(4)] * 3))
    assert stats["rmse_m"] is None and stats["poses"] == 0
