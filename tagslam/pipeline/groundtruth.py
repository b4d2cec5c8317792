"""A finished result against its sequence's ground truth, when the sequence has one."""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from tagslam.core.records import Estimate, Evaluation, GroundTruth, Result
from tagslam.eval.evaluate import evaluate, load_groundtruth, map_gauge
from tagslam.eval.metrics import associate, nees
from tagslam.pipeline.results import trajectory_arrays

log = logging.getLogger(__name__)


def as_estimate(result: Result) -> Estimate:
    """The result as :mod:`tagslam.eval.evaluate` takes it."""
    stamps, T = trajectory_arrays(result)
    return Estimate(
        method=result.method or result.config.backend.name,
        tags=result.estimates.tags,
        stamps=stamps,
        T_world_robot=T,
        anchored=result.report.get("map_frame", result.config.map_frame) != "first_tag",
        sequence=result.sequence.name,
        sequence_digest=result.report.get("sequence_digest"),
        path=result.out,
    )


def evaluate_against_groundtruth(result: Result) -> tuple[Evaluation | None, GroundTruth | None]:
    """The evaluation of :mod:`tagslam.eval.evaluate` and the ground truth it used, when the
    sequence has a ground-truth trajectory; ``(None, None)`` otherwise."""
    gt_dir = result.sequence.groundtruth_dir
    if gt_dir is None or not (gt_dir / "trajectory.tum").is_file():
        return None, None
    gt = load_groundtruth(gt_dir)
    est = as_estimate(result)
    if len(est.stamps) == 0:
        log.warning("%s: no robot pose was estimated; nothing to evaluate", result.sequence.root)
        return None, gt
    ev = evaluate(est, gt)
    if result.estimates.robot_covariances and gt.T_world_tag:
        ev.metrics["robot_nees"] = robot_nees(result, est, gt)
    return ev, gt


def robot_nees(result: Result, est: Estimate, gt: GroundTruth) -> dict[str, Any]:
    """NEES of the robot poses that carry a marginal covariance (a sample of the frames), in the
    map's gauge, as the tags' (:func:`tagslam.eval.evaluate.tag_nees`)."""
    T_est_true, _ = map_gauge(est, gt)
    stamp = {f.index: f.stamp for f in result.sequence.frames}
    frames = sorted(result.estimates.robot_covariances)
    i_est, i_true = associate(np.array([stamp[f] for f in frames]), gt.stamps)
    pairs = {frames[i]: gt.T_world_robot[j] for i, j in zip(i_est, i_true)}
    T = {f: result.estimates.T_world_robot[f] for f in pairs}
    return nees(T, {f: result.estimates.robot_covariances[f] for f in pairs}, pairs, T_est_true)


def attach_evaluation(result: Result) -> None:
    """Evaluate ``result`` (when there is ground truth), put its metrics in the report and the
    time it took in ``timings.evaluation_s`` (a real run has no ground truth: benchmarks leave
    this time out of the pipeline's)."""
    t0, c0 = time.perf_counter(), time.process_time()
    result.evaluation, result.groundtruth = evaluate_against_groundtruth(result)
    timings = result.report.setdefault("timings", {})
    timings["evaluation_s"] = time.perf_counter() - t0
    timings["evaluation_cpu_s"] = time.process_time() - c0
    if result.evaluation is not None:
        result.report["groundtruth"] = {
            k: v for k, v in result.evaluation.metrics.items() if k != "method"
        }
