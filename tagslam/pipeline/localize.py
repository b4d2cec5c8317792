"""Localization against a saved tag map: ``tagslam localize RUN --map MAP/tags.yaml``.

The map is not re-estimated. Each observation of a map tag becomes a unary pose factor on
the robot pose of its frame: ``T_world_robot = T_world_tag M^-1`` (``M = T_robot_tag``), with
the covariance :func:`~tagslam.backends.gate.robot_from_tag` carries to it from the
observation's and (``localize.map_uncertainty: prior``) the map tag's stored marginal
covariance; ``fixed`` holds the tags exact (only the observation's covariance). Robot poses
and odometry steps go into GTSAM's ``IncrementalFixedLagSmoother``: poses older than
``localize.lag_s`` are marginalised out, so the cost of a frame is bounded however long the
run. Treating each tag's map uncertainty as independent per observation ignores that two
sightings of one tag share its error; that is what makes the factors unary (and the cost flat),
and it is the approximation every map-based localizer makes.

Frames are processed in order, as they would arrive. For each frame:

* the observations of map tags (both IPPE solutions) and the odometry step are checked by the
  chi-square gate of :mod:`tagslam.backends.gate` (the same consensus the mapping backends use);
  what disagrees is rejected and counted;
* no map tag in view (or none agreeing) with odometry: the pose coasts on odometry (status
  ``odometry_only``, or ``inconsistent`` when tags were seen but disagreed);
* no map tag and no odometry: no pose (``lost``) until a map tag is seen again;
* before the first map tag is seen: ``not_localized``.

Tags not in the map are listed with their sightings; with ``localize.add_new_tags`` those whose
sightings agree (``backend.new_tag_sightings``, gate as in mapping) are placed from the
localized poses and written to the result's ``tags.yaml`` (marked in ``report.json``); they
are not used to localize.

Outputs (a result folder like ``optimize``'s, so ``evaluate`` and ``compare`` take it):
``trajectory.tum`` (each pose as the smoother last had it, i.e. smoothed over the lag),
``trajectory_online.tum`` (each pose as it was when its frame came), ``tags.yaml`` (the map
used, plus added tags), ``latency.csv`` (frame, stamp, update_ms, status), ``report.json``.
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
from tagslam.backends.fixed_lag import STATUSES, Localized, Localizer
from tagslam.backends.graph import sample_frames
from tagslam.core.config import Config
from tagslam.core.errors import ResultError
from tagslam.core.records import Estimates, Observation, Result, Sequence, TagEstimate
from tagslam.eval.evaluate import sequence_digest
from tagslam.eval.metrics import percentile
from tagslam.io.formats import check_output_dir
from tagslam.io.sequence import odometry_at
from tagslam.localization.maps import format_ids, load_map, map_frame_of
from tagslam.pipeline.front import FrontEnd, apply_tags_config, run_front_end
from tagslam.pipeline.groundtruth import attach_evaluation
from tagslam.pipeline.results import write_result

log = logging.getLogger(__name__)


def check_shared_ids(
    obs: dict[int, list[Observation]],
    map_tags: dict[int, TagEstimate],
    seq: Sequence,
    map_path: Path,
) -> None:
    """A sequence whose tags share no id with the map cannot be localized: say so and stop."""
    seen = {o.tag_id for v in obs.values() for o in v}
    if not seen:
        raise ResultError(f"{seq.root}: no tag observation to localize with")
    if not seen & set(map_tags):
        raise ResultError(
            f"{seq.root}: its tags ({format_ids(seen)}) share no id with the map {map_path} "
            f"({format_ids(map_tags)}); nothing to localize against"
        )


def localize(
    seq: Sequence,
    cfg: Config,
    map_path: Path,
    *,
    out: Path | None = None,
    progress: bool = False,
    cache_dir: Path | None = None,
    overwrite_cache: bool = False,
    plots: bool = True,
) -> Result:
    """Detect, observe and localize every frame of ``seq`` against the map at ``map_path``;
    with ``out``, write the result folder."""
    t_start = time.perf_counter()
    if out is not None:
        check_output_dir(Path(out))
    map_tags = load_map(map_path)
    seq = with_map_sizes(apply_tags_config(seq, cfg), map_tags)
    front = run_front_end(
        seq, cfg, cache_dir=cache_dir, overwrite_cache=overwrite_cache, progress=progress
    )
    check_shared_ids(front.obs.observations, map_tags, seq, map_path)

    loc = Localizer(cfg, map_tags)
    use_odo = cfg.odometry.use and seq.odometry is not None
    for f in tqdm(seq.frames, desc="localize", unit="frame", disable=not progress, leave=False):
        T_odom = odometry_at(seq.odometry, f.stamp) if use_odo else None  # type: ignore[arg-type]
        loc.add_frame(f.index, f.stamp, list(front.obs.observations.get(f.index, ())), T_odom)
    res = loc.finish(dict(seq.tags.sizes), seq.tags.family)
    if res.tags_not_in_map:
        log.info("tag(s) not in the map: %s", ", ".join(str(t["id"]) for t in res.tags_not_in_map))
    est = Estimates(
        tags={**map_tags, **res.added_tags},
        T_world_robot=res.T_world_robot,
        rejected=res.rejected,
        gate=res.gate,
        robot_covariances=sample_frames(res.robot_covariances),
    )
    report = localize_report(seq, cfg, front, res, map_path, len(map_tags))
    result = Result(
        seq, cfg, est, res.T_world_robot_online, report, frame_status=res.status, method="localize"
    )
    result.tables["latency.csv"] = (
        ["frame", "stamp", "update_ms", "status"],
        [
            [f.index, f"{f.stamp:.9f}", f"{res.update_ms[f.index]:.4f}", res.status[f.index]]
            for f in seq.frames
        ],
    )
    attach_evaluation(result)
    report["timings"]["total_s"] = time.perf_counter() - t_start
    if out is not None:
        result.out = Path(out)
        write_result(result, Path(out), plots=plots)
    return result


def with_map_sizes(seq: Sequence, map_tags: dict[int, TagEstimate]) -> Sequence:
    """The sequence with the sizes the map knows for its tags (where the sequence has none)."""
    for tid, t in map_tags.items():
        if t.size > 0 and tid not in seq.tags.sizes and abs(t.size - seq.tags.default_size) > 1e-12:
            seq = dataclasses.replace(
                seq, tags=dataclasses.replace(seq.tags, sizes={**seq.tags.sizes, tid: t.size})
            )
    return seq


def localize_report(
    seq: Sequence,
    cfg: Config,
    front: FrontEnd,
    res: Localized,
    map_path: Path,
    n_map_tags: int,
) -> dict[str, Any]:
    """``report.json`` of a localize run."""
    counts_by_status = {s: sum(1 for v in res.status.values() if v == s) for s in STATUSES}
    ms = [res.update_ms[f.index] for f in seq.frames]
    return {
        "tagslam_version": __version__,
        "method": "localize",
        "backend": "localize",
        "sequence": seq.name,
        "sequence_path": str(seq.root),
        "sequence_digest": sequence_digest(np.array([f.stamp for f in seq.frames])),
        "map": str(Path(map_path).resolve()),
        "map_frame": map_frame_of(map_path),
        "map_tags": n_map_tags,
        "counts": {
            "frames": len(seq.frames),
            "frames_with_pose": len(res.T_world_robot),
            **{f"frames_{s}": n for s, n in counts_by_status.items()},
            "observations": sum(len(v) for v in front.obs.observations.values()),
            "rejected": front.rejected(res.rejected),
        },
        "gate": res.gate,
        "tags_not_in_map": res.tags_not_in_map,
        "added_tags": sorted(res.added_tags),
        "timings": {
            "detection_source": front.det.source,
            "detection_engine": front.det.engine,
            "update_ms_median": percentile(ms, 50),
            "update_ms_p99": percentile(ms, 99),
            "update_ms_max": max(ms) if ms else None,
            "total_s": 0.0,
        },
        "settings": dataclasses.asdict(cfg.localize),
    }
