"""The whole chain, and the only module that knows it:

    sequence -> detections -> observations -> backend (isam2 | batch | chain | odometry)
             -> estimates -> report (+ evaluation and plots with ground truth) -> files

Each stage is a plain function of its own module; :func:`optimize` calls them in order and
:func:`tagslam.pipeline.results.write_result` writes a result folder all at once (a staging folder renamed into place).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from tagslam import __version__
from tagslam.backends import FrameInput, make_backend
from tagslam.backends.base import covisibility_groups
from tagslam.core.config import Config
from tagslam.core.errors import ConfigError
from tagslam.core.records import Detection, Estimates, Result, Sequence, TagSpec
from tagslam.detection.detect import detect_sequence
from tagslam.detection.observe import make_observations, map_reprojection_error, observe_detection
from tagslam.eval.evaluate import (
    Estimate,
    Evaluation,
    GroundTruth,
    evaluate,
    load_groundtruth,
    map_gauge,
    sequence_digest,
)
from tagslam.eval.metrics import associate, nees, percentile
from tagslam.io.formats import (
    check_output_dir,
    finite_or_none,
)
from tagslam.io.sequence import odometry_at
from tagslam.pipeline.results import trajectory_arrays, write_result

log = logging.getLogger(__name__)


def optimize(
    seq: Sequence,
    cfg: Config,
    *,
    out: Path | None = None,
    progress: bool = False,
    cache_dir: Path | None = None,
    overwrite_cache: bool = False,
    plots: bool = True,
    rerun: Any | None = None,
    rerun_root: str = "",
    rerun_into_result: str | None = None,
    rerun_options: Any | None = None,
) -> Result:
    """Detect, observe, run the configured backend, evaluate, and (with ``out``) write the result.

    With ground truth and ``out``, the evaluation (``evaluation.json`` and, with ``plots``, the
    PNGs of :mod:`tagslam.eval.plots`) is written into the result folder too.

    With ``rerun`` (a ``rerun.RecordingStream``), the run is streamed to it as it is built
    (:class:`tagslam.viz.viewer.RerunSink`, entity paths under ``rerun_root``, ``rerun_options`` a
    :class:`tagslam.viz.viewer.StreamOptions`); without, nothing of the viewer is imported. With
    ``rerun_into_result`` (a file name), the stream is saved into the result folder under that
    name with the other files, and closed when the run ends.
    """

    t_start = time.perf_counter()
    if out is not None:
        check_output_dir(Path(out))
    if cfg.backend.name == "odometry" and (seq.odometry is None or not cfg.odometry.use):
        why = (
            "has no odometry.csv" if seq.odometry is None else "odometry, but odometry.use is false"
        )
        raise ConfigError(f"{seq.root}: backend 'odometry' needs odometry; the sequence {why}")
    seq = apply_tags_config(seq, cfg)
    det = detect_sequence(
        seq, cfg.detector, cache_dir=cache_dir, overwrite=overwrite_cache, progress=progress
    )
    detections, n_ignored = drop_ignored(det.detections, set(cfg.tags.ignore))
    t_obs = time.perf_counter()
    obs = make_observations(detections, seq, cfg.observation)
    obs_ms = (time.perf_counter() - t_obs) * 1e3
    groups = covisibility_groups(obs.observations)

    backend = make_backend(cfg, seq.tags)
    sink, rec_part = None, None
    if rerun is not None:
        from tagslam.viz.sink import RerunSink

        if rerun_into_result is not None:
            if out is None:
                raise ConfigError(
                    "a rerun recording saved into the result needs a result folder (out)"
                )
            rec_part = Path(out).parent / f".{Path(out).name}.{rerun_into_result}.part"
            rec_part.parent.mkdir(
                parents=True, exist_ok=True
            )  # where the result's staging folder goes too
        sink = RerunSink(rerun, seq, root=rerun_root, options=rerun_options, save_to=rec_part)
        if hasattr(backend, "report_decisions"):
            backend.report_decisions = True  # the observations used and rejected, per frame
    try:
        if hasattr(backend, "cameras"):  # backend.factor_model 'corners' reprojects through them
            backend.cameras = {c.name: c for c in seq.cameras}
        online: dict[int, np.ndarray] = {}
        status: dict[int, str] = {}
        update_ms: list[float] = []
        use_odo = cfg.odometry.use and seq.odometry is not None
        for f in tqdm(
            seq.frames, desc=f"{cfg.backend.name}", unit="frame", disable=not progress, leave=False
        ):
            T_odom = odometry_at(seq.odometry, f.stamp) if use_odo else None  # type: ignore[arg-type]
            o = backend.add_frame(
                FrameInput(f.index, f.stamp, tuple(obs.observations.get(f.index, ())), T_odom)
            )
            update_ms.append(o.update_ms)
            status[f.index] = o.status
            if o.T_world_robot is not None:
                online[f.index] = o.T_world_robot
            if sink is not None:
                dets = detections.get(f.index, [])
                why = (
                    rejected_detections(dets, obs.observations.get(f.index, []), seq, cfg)
                    if dets
                    else None
                )
                sink.log_frame(f, o, dets, why, backend)
        t_finish = time.perf_counter()
        est = backend.finish()
        finish_s = time.perf_counter() - t_finish
        if sink is not None:
            sink.log_final(est)

        if est.unconfirmed_tags:
            log.warning(
                "tag(s) %s left out: fewer than backend.new_tag_sightings=%d sightings agreed on their pose",
                ", ".join(map(str, est.unconfirmed_tags)),
                cfg.backend.new_tag_sightings,
            )
        duplicated = {int(s["tag"]) for s in est.suspects if s["kind"] == "duplicate_id"}  # type: ignore[call-overload]
        disconnected = sorted(set(est.left_out_tags) - set(est.unconfirmed_tags) - duplicated)
        if disconnected:
            log.warning(
                "tag(s) %s never co-visible with the anchored map (a disconnected component): left out",
                ", ".join(map(str, disconnected)),
            )
        n_det = sum(len(v) for v in det.detections.values())
        n_obs = sum(len(v) for v in obs.observations.values())
        rejected = dict(obs.rejected)
        for k, v in est.rejected.items():
            if v:  # a frame placed later (revisited) takes its count back
                rejected[k] = rejected.get(k, 0) + v
        if det.duplicate_ids:
            rejected["duplicate_id_in_frame"] = (
                rejected.get("duplicate_id_in_frame", 0) + det.duplicate_ids
            )
        if n_ignored:
            rejected["ignored_tag"] = n_ignored
        known = set(cfg.known_tag_poses())
        if len(groups) > 1:
            log.warning(
                "the tags fall into %d groups never seen in one frame: %s",
                len(groups),
                "; ".join(_group_text(g, known, est.tags) for g in groups),
            )
        frames_no_tags = sum(1 for f in seq.frames if not det.detections.get(f.index))
        report: dict[str, Any] = {
            "tagslam_version": __version__,
            "sequence": seq.name,
            "sequence_path": str(seq.root),
            "sequence_digest": sequence_digest(np.array([f.stamp for f in seq.frames])),
            "backend": cfg.backend.name,
            "anchor_tag": est.anchor_tag,
            # anchor_pose / known_tags: the user gave the anchor tag's pose or known tag poses, so the
            # map is in their world frame and evaluation needs no alignment; first_tag: the map frame
            # is the first tag seen.
            "map_frame": cfg.map_frame,
            "covisibility_groups": [
                {
                    "tags": g,
                    "known_tags": sorted(known & set(g)),
                    "in_map": sorted(set(g) & set(est.tags)),
                }
                for g in groups
            ],
            "counts": {
                "frames": len(seq.frames),
                "frames_with_pose": len(est.T_world_robot),
                "frames_without_tags": frames_no_tags,
                "frames_odometry_only": sum(1 for s in status.values() if s == "odometry_only"),
                "unreadable_frames": len(det.unreadable_frames),
                "detections": n_det,
                "observations": n_obs,
                "observations_used": n_obs - sum(est.rejected.values()),
                "rejected": rejected,
                "tags": len(est.tags),
                "left_out_tags": est.left_out_tags,
                "unconfirmed_tags": est.unconfirmed_tags,
            },
            # the chi-square gate (backend.gate_chi2): observations checked and rejected, odometry
            # steps rejected (slips), new tags confirmed by agreeing sightings
            "gate": est.gate or None,
            # tags whose rejected sightings agree on another place: moved, or one id on two tags
            "suspect_tags": est.suspects,
            "timings": {
                "detection_source": det.source,
                "detection_ms_per_frame": finite_or_none(det.ms_per_frame),
                "observation_ms_per_frame": obs_ms / max(len(seq.frames), 1),
                "update_ms_median": percentile(update_ms, 50),
                "update_ms_p99": percentile(update_ms, 99),
                "update_ms_max": max(update_ms) if update_ms else None,
                "finish_s": finish_s,
                "total_s": time.perf_counter() - t_start,
            },
            "graph_error": finite_or_none(est.graph_error),
            "least_constrained_tags": least_constrained(est, 5),
            # planar ambiguity: observations flagged (observation.ambiguity_ratio), and what the
            # backend did with those of the frames it placed (the chain, as the paper, ignores it)
            "polish": est.polish or None,
            "ambiguity": {
                "flagged": sum(o.ambiguous for v in obs.observations.values() for o in v),
                **est.ambiguity,
            },
            # how well the final map and trajectory explain the detected corners (px)
            "reprojection": map_reprojection_error(
                detections,
                seq,
                est.T_world_robot,
                {t: (e.T_world_tag, e.size) for t, e in est.tags.items()},
            ),
        }
        if sink is not None:
            report["timings"]["viewer"] = sink.stats.as_dict()
        result = Result(seq, cfg, est, online, report, frame_status=status)
        result.evaluation, result.groundtruth = evaluate_against_groundtruth(result)
        if result.evaluation is not None:
            report["groundtruth"] = {
                k: v for k, v in result.evaluation.metrics.items() if k != "method"
            }
        report["timings"]["total_s"] = time.perf_counter() - t_start
        try:
            if rec_part is not None:
                from tagslam.viz.recording import close_recording

                close_recording(rerun)  # the file is complete only now
                result.files[rerun_into_result] = rec_part  # type: ignore[index]
            if out is not None:
                result.out = Path(out)
                write_result(result, Path(out), plots=plots)
        finally:
            if rec_part is not None:
                rec_part.unlink(missing_ok=True)  # moved into the result, or the run failed
        return result
    except BaseException:
        if rec_part is not None:  # a failed run leaves no half-written recording behind
            from tagslam.viz.recording import close_recording

            try:
                close_recording(rerun)
            finally:
                rec_part.unlink(missing_ok=True)
        raise


def rejected_detections(
    dets: list[Detection], observations: list[Any], seq: Sequence, cfg: Config
) -> dict[tuple[int, str], str]:
    """Why the detections of a frame that made no observation were dropped, by (tag id, camera
    name): the observation stage's reason (for the viewer; re-solves only those)."""

    have = {(o.tag_id, o.camera) for o in observations}
    why: dict[tuple[int, str], str] = {}
    for d in dets:
        cam = seq.camera_for(d.camera)
        if (d.tag_id, cam.name) in have:
            continue
        r = observe_detection(d, cam, seq.tags.size_of(d.tag_id), cfg.observation)
        why[(d.tag_id, cam.name)] = r if isinstance(r, str) else "not_observed"
    return why


def least_constrained(est: Estimates, n: int) -> list[dict[str, Any]]:
    """The ``n`` tags with the largest marginal position sigma (largest axis, m), worst first."""
    rows = []
    for t, e in est.tags.items():
        if e.covariance is None:
            continue
        sigma = float(np.sqrt(max(np.linalg.eigvalsh(np.asarray(e.covariance)[3:, 3:]).max(), 0.0)))
        rot = float(
            np.degrees(
                np.sqrt(max(np.linalg.eigvalsh(np.asarray(e.covariance)[:3, :3]).max(), 0.0))
            )
        )
        rows.append(
            {
                "tag": t,
                "sigma_position_m": sigma,
                "sigma_rotation_deg": rot,
                "observations": e.observations,
            }
        )
    return sorted(rows, key=lambda r: -r["sigma_position_m"])[:n]


def apply_tags_config(seq: Sequence, cfg: Config) -> Sequence:
    """The sequence with the configuration's tag sizes (``tags.size``, ``tags.sizes``) applied."""
    t = cfg.tags
    if t.size is None and not t.sizes:
        return seq
    spec = TagSpec(
        seq.tags.family,
        t.size if t.size is not None else seq.tags.default_size,
        {**seq.tags.sizes, **t.sizes},
    )
    return dataclasses.replace(seq, tags=spec)


def drop_ignored(
    detections: dict[int, list[Detection]], ignore: set[int]
) -> tuple[dict[int, list[Detection]], int]:
    """Detections without the ids of ``tags.ignore``, and how many were dropped."""
    if not ignore:
        return detections, 0
    kept = {f: [d for d in ds if d.tag_id not in ignore] for f, ds in detections.items()}
    return kept, sum(len(ds) for ds in detections.values()) - sum(len(ds) for ds in kept.values())


def _group_text(group: list[int], known: set[int], in_map: dict[int, Any]) -> str:
    ids = ", ".join(map(str, group[:8])) + (", ..." if len(group) > 8 else "")
    how = (
        "known tags " + ", ".join(map(str, sorted(known & set(group))))
        if known & set(group)
        else "no known tag"
    )
    placed = "in the map" if set(group) & set(in_map) else "left out"
    return f"[{ids}] ({how}, {placed})"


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
    """The evaluation of :mod:`tagslam.eval.evaluate` and the ground truth it used, when the sequence
    has a ground-truth trajectory; ``(None, None)`` otherwise."""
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
