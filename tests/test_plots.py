"""Plots: every PNG is written and decodes, on a corridor, a loop and degenerate input."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from tagslam.core.geometry import make_T
from tagslam.eval.evaluate import Evaluation, GroundTruth, Track
from tagslam.eval.plots import PLOT_FILES, _nice_factor, _travel_axes, write_plots

R_FACING_MINUS_Y = np.array([[-1.0, 0, 0], [0, 0, -1], [0, -1, 0]])  # columns: tag x, y, z


def poses(xy: np.ndarray) -> np.ndarray:
    return np.array([make_T(np.eye(3), [x, y, 0.0]) for x, y in xy])


def make_evaluation(
    method: str, gt: GroundTruth, rng, noise: float, cov: bool, every: int
) -> Evaluation:
    p_true = gt.T_world_robot[:, :3, 3]
    p_est = p_true + rng.normal(scale=noise, size=p_true.shape)
    d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p_true, axis=0), axis=1))])
    k = np.arange(0, len(p_true), every)
    G, E = p_true[k], p_est[k]
    residual = np.linalg.norm(np.diff(E, axis=0) - np.diff(G, axis=0), axis=1)
    tags = {t: T.copy() for t, T in gt.T_world_tag.items()}
    for T in tags.values():
        T[:3, 3] += rng.normal(scale=noise, size=3)
    covs = {t: np.diag([1e-6, 4e-6, 1e-6]) * (1 + t) for t in tags} if cov else {}
    track = Track(
        T_true_est=np.eye(4),
        alignment="se3_tag_corners",
        stamps=gt.stamps,
        p_est=p_est,
        p_true=p_true,
        distance_m=d,
        position_error_m=np.linalg.norm(p_est - p_true, axis=1),
        checkpoint_stamps=gt.stamps[k],
        checkpoint_est=E,
        checkpoint_true=G,
        checkpoint_distance_m=d[k],
        step_residual_m=residual,
        cumulative_error_m=np.cumsum(residual),
        T_world_tag=tags,
        tag_cov_xyz=covs,
    )
    cm_per_m = float(100 * residual.sum() / d[k][-1]) if len(k) > 1 else None
    metrics = {
        "method": method,
        "drift": {"cm_per_m": cm_per_m},
        "tag_map": {"position_rmse_m": noise},
    }
    return Evaluation(method, metrics, track)


def corridor(rng) -> tuple[GroundTruth, list[Evaluation]]:
    """A straight 10 m path along x (checkpoints every metre) beside 5 tags on the wall y = 1.5."""
    xy = np.stack([np.linspace(0, 10, 101), np.zeros(101)], axis=1)
    tags = {i: make_T(R_FACING_MINUS_Y, [2.0 * i + 1, 1.5, 0.4]) for i in range(5)}
    gt = GroundTruth(Path("."), np.arange(101) * 0.1, poses(xy), tags)
    return gt, [
        make_evaluation("gtsam", gt, rng, 0.01, True, 10),
        make_evaluation("chain", gt, rng, 0.03, False, 10),
    ]


def check_written(out: Path, paths: list[Path], prefix: str = "") -> None:
    assert [p.name for p in paths] == [prefix + n for n in PLOT_FILES]
    for p in paths:
        assert p.parent == out and p.stat().st_size > 0
        img = cv2.imread(str(p))
        assert img is not None and img.ndim == 3 and img.shape[2] == 3
        assert 300 <= img.shape[0] <= 1200 and 500 <= img.shape[1] <= 1200
    assert sorted(out.iterdir()) == sorted(paths)  # no temporary file left behind


def test_corridor_writes_five_images(tmp_path, rng):
    gt, evs = corridor(rng)
    check_written(tmp_path, write_plots(tmp_path, gt, evs, prefix="run_"), "run_")


def test_loop_gets_two_panels_and_writes(tmp_path, rng):
    side = np.linspace(0, 4, 41)[:-1]
    xy = np.concatenate(
        [
            np.stack([side, 0 * side], 1),
            np.stack([4 + 0 * side, side], 1),
            np.stack([4 - side, 4 + 0 * side], 1),
            np.stack([0 * side, 4 - side], 1),
        ]
    )
    gt = GroundTruth(
        Path("."), np.arange(len(xy)) * 0.1, poses(xy), {0: make_T(np.eye(3), [2, 2, 1])}
    )
    assert len(_travel_axes(xy[::10])) == 2 and len(_travel_axes(xy[:40])) == 1
    evs = [make_evaluation(m, gt, rng, 0.02, m == "gtsam", 10) for m in ("gtsam", "chain", "amcl")]
    check_written(tmp_path, write_plots(tmp_path, gt, evs))


def test_degenerate_input_still_writes_every_file(tmp_path, rng):
    """One checkpoint, no tags, no covariances, and a method with an empty track."""
    xy = np.stack([np.linspace(0, 1, 5), np.zeros(5)], axis=1)
    gt = GroundTruth(Path("."), np.arange(5) * 0.1, poses(xy), {})
    one = make_evaluation("chain", gt, rng, 0.01, False, 10)
    assert len(one.track.checkpoint_stamps) == 1 and len(one.track.step_residual_m) == 0
    z3, z = np.zeros((0, 3)), np.zeros(0)
    empty = Evaluation(
        "empty",
        {"drift": {"cm_per_m": None}},
        Track(np.eye(4), "none", z, z3, z3, z, z, z, z3, z3, z, z, z, {}, {}),
    )
    check_written(tmp_path, write_plots(tmp_path, gt, [empty, one]))  # the truth from the second


def test_ellipse_factor_is_a_round_number():
    assert _nice_factor(0.5) == 1 and _nice_factor(1.0) == 1 and _nice_factor(37.0) == 20
    assert _nice_factor(180.0) == 100 and _nice_factor(600.0) == 500
