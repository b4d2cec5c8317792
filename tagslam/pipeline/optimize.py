"""The whole chain, and the only module that knows it:

    sequence -> detections -> observations -> backend (isam2 | batch | chain | odometry)
             -> estimates -> report (+ evaluation and plots with ground truth) -> files

Each stage is a plain function of its own module; :func:`optimize` calls them in order and
:func:`tagslam.pipeline.results.write_result` writes a result folder all at once (a staging
folder renamed into place).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Generator
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from tagslam import __version__
from tagslam.backends import FrameInput, make_backend
from tagslam.backends.base import covisibility_groups
from tagslam.backends.bodies_online import OnlineBodies
from tagslam.core.config import Config
from tagslam.core.errors import ConfigError
from tagslam.core.measurements import diagnostics
from tagslam.core.records import Detection, Estimates, Observation, Result, Sequence
from tagslam.detection.observe import (
    map_reprojection_error,
    observe_detection,
    small_tag_detections,
    steep_view_observations,
)
from tagslam.eval.evaluate import (
    sequence_digest,
)
from tagslam.eval.metrics import percentile
from tagslam.io.body_odometry import body_odometry
from tagslam.io.formats import (
    check_output_dir,
    finite_or_none,
)
from tagslam.io.sequence import odometry_at
from tagslam.pipeline.bodies import factor_errors
from tagslam.pipeline.extrinsics import calibrated_sequence, extrinsics_report
from tagslam.pipeline.front import FrontEnd, FrontStream, apply_tags_config
from tagslam.pipeline.groundtruth import attach_evaluation
from tagslam.pipeline.moving import (
    add_bodies,
    backend_config,
    has_bodies,
    moving_report,
    online_bodies,
    split_observations,
)
from tagslam.pipeline.results import write_result

log = logging.getLogger(__name__)


@dataclass
class _Run:
    """What the backend made of the frames: online poses, status, update times, the estimates."""

    online: dict[int, np.ndarray] = field(default_factory=dict)
    status: dict[int, str] = field(default_factory=dict)
    update_ms: list[float] = field(default_factory=list)
    est: Estimates | None = None
    finish_s: float = 0.0
    bodies: OnlineBodies | None = None  # bodies.online: the moving bodies tracked as it ran
    # the moving bodies' odometry (body -> frame -> T_odom_body), read once for both graphs
    body_odometry: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)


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
    (:class:`tagslam.viz.sink.RerunSink`, entity paths under ``rerun_root``, ``rerun_options`` a
    :class:`tagslam.viz.sink.StreamOptions`); without, nothing of the viewer is imported. With
    ``rerun_into_result`` (a file name), the stream is saved into the result folder under that
    name with the other files, and closed when the run ends.
    """
    t_start = time.perf_counter()
    if out is not None:
        check_output_dir(Path(out))
    _check_odometry_backend(seq, cfg)
    seq = apply_tags_config(seq, cfg)
    # first: a map frame the priors cannot fix stops here
    backend = make_backend(backend_config(cfg), seq.tags)
    small_tags = cfg.backend.corners_small_tags and hasattr(backend, "small_tags")
    # the small and steep views join the final solve: they need every detection first
    all_first = small_tags or cfg.backend.corners_steep_views
    fs, front, moving = _front_end(seq, cfg, all_first, cache_dir, overwrite_cache, progress)
    stream = _Stream.open(rerun, seq, backend, out, rerun_root, rerun_into_result, rerun_options)
    try:
        if hasattr(backend, "cameras"):  # backend.factor_model 'corners' reprojects through them
            backend.cameras = {c.name: c for c in seq.cameras}
        if front is not None and small_tags and hasattr(backend, "small_tags"):
            backend.small_tags = small_tag_detections(front.detections, seq.tags, cfg.observation)
        steep_moving = _steep_views(backend, seq, cfg, front, moving) if front is not None else {}
        frames = fs.frames() if front is None else _frames_of(front, seq)
        run = _run_backend(backend, seq, cfg, frames, stream, progress, moving)
        front = front if front is not None else fs.front
        assert front is not None
        assert run.est is not None
        refined = getattr(backend, "refined", None)  # bodies.joint solves with it
        obs, odo = front.obs.observations, run.body_odometry
        add_bodies(cfg, seq, run.est, moving, steep_moving, obs, refined, odometry=odo)
        _warn_left_out(run.est, cfg)
        seq = calibrated_sequence(seq, run.est)  # cameras the run calibrated, where it put them
        report = build_report(seq, cfg, front, run, t_start)
        if stream.sink is not None:
            report["timings"]["viewer"] = stream.sink.stats.as_dict()
        result = Result(seq, cfg, run.est, run.online, report, frame_status=run.status)
        result.body_poses_online = run.bodies.tracks if run.bodies is not None else {}
        result.factor_errors = factor_errors(
            seq, run.est, front.detections, cfg.observation.pixel_sigma, _priors(cfg)
        )
        attach_evaluation(result)
        report["timings"]["total_s"] = time.perf_counter() - t_start
        stream.finish(result)
        try:
            if out is not None:
                result.out = Path(out)
                write_result(result, Path(out), plots=plots)
        finally:
            stream.discard()  # moved into the result, or the run failed
        return result
    except BaseException:
        stream.abort()
        raise


def _steep_views(
    backend: Any, seq: Sequence, cfg: Config, front: FrontEnd, moving: dict[int, list[Any]]
) -> dict[int, list[Any]]:
    """``backend.corners_steep_views``: the steep views of map tags join the backend's corner
    refinement (with the small tags, placing nothing); those of moving bodies' tags are
    returned, for the body graph."""
    if not cfg.backend.corners_steep_views:
        return {}
    observed = {  # the map's observations and the moving bodies' (split off the front end's)
        (o.frame, o.camera, o.tag_id)
        for obs in (front.obs.observations, moving)
        for v in obs.values()
        for o in v
    }
    rejected = {  # only these can be steep views: the others are not observed again
        f: [d for d in v if (d.frame, d.camera, d.tag_id) not in observed]
        for f, v in front.detections.items()
    }
    steep = steep_view_observations(rejected, seq, cfg.observation)
    main, steep_moving = split_observations(cfg, steep) if has_bodies(cfg) else (steep, {})
    if hasattr(backend, "small_tags"):
        by_key = {(d.frame, d.camera, d.tag_id): d for v in front.detections.values() for d in v}
        keys = [(o.frame, o.camera, o.tag_id) for v in main.values() for o in v]
        sizes = [o.tag_size for v in main.values() for o in v]
        backend.small_tags = list(backend.small_tags) + [
            (by_key[k], size) for k, size in zip(keys, sizes, strict=True) if k in by_key
        ]
    return steep_moving


def _front_end(
    seq: Sequence,
    cfg: Config,
    all_first: bool,
    cache_dir: Path | None,
    overwrite_cache: bool,
    progress: bool,
) -> tuple[FrontStream, FrontEnd | None, dict[int, list[Any]]]:
    """The front end, and with moving bodies or ``all_first`` (the small tags' or steep
    views' corner factors, which need every detection first) the :class:`FrontEnd` made already
    and the bodies' observations; otherwise (None, {}): the backend takes each frame while later
    images are being detected."""
    all_first = all_first or has_bodies(cfg)
    fs = FrontStream(
        seq,
        cfg,
        cache_dir=cache_dir,
        overwrite_cache=overwrite_cache,
        progress=progress and all_first,
    )
    moving: dict[int, list[Any]] = {}
    if not all_first:
        return fs, None, moving
    front = fs.complete()
    if has_bodies(cfg):  # moving bodies' tags are not the map's (pipeline/moving.py)
        main, moving = split_observations(cfg, front.obs.observations)
        front = dataclasses.replace(front, obs=dataclasses.replace(front.obs, observations=main))
    return fs, front, moving


def _priors(cfg: Config) -> list[tuple[int, np.ndarray, float, float]]:
    """``(id, T_world_tag, sigma_rot, sigma_trans)`` of every known tag's prior."""
    poses = cfg.known_tag_poses()
    return [(int(k.id), poses[int(k.id)], k.sigma_rot, k.sigma_trans) for k in cfg.tags.known]  # type: ignore[arg-type]


def _check_odometry_backend(seq: Sequence, cfg: Config) -> None:
    if cfg.backend.name == "odometry" and (seq.odometry is None or not cfg.odometry.use):
        why = (
            "has no odometry.csv" if seq.odometry is None else "odometry, but odometry.use is false"
        )
        raise ConfigError(f"{seq.root}: backend 'odometry' needs odometry; the sequence {why}")


@dataclass
class _Stream:
    """The rerun sink of a run, and the recording file it is saved to inside the result."""

    rerun: Any = None  # rerun.RecordingStream, imported only when streaming
    sink: Any = None  # tagslam.viz.sink.RerunSink
    part: Path | None = None  # the recording being written, moved into the result at the end
    name: str | None = None  # its file name in the result

    @classmethod
    def open(
        cls,
        rerun: Any | None,
        seq: Sequence,
        backend: Any,
        out: Path | None,
        root: str,
        into_result: str | None,
        options: Any | None,
    ) -> _Stream:
        if rerun is None:
            return cls()
        from tagslam.viz.sink import RerunSink

        part = None
        if into_result is not None:
            if out is None:
                raise ConfigError(
                    "a rerun recording saved into the result needs a result folder (out)"
                )
            part = Path(out).parent / f".{Path(out).name}.{into_result}.part"
            part.parent.mkdir(parents=True, exist_ok=True)  # where the staging folder goes too
        sink = RerunSink(rerun, seq, root=root, options=options, save_to=part)
        if hasattr(backend, "report_decisions"):
            backend.report_decisions = True  # the observations used and rejected, per frame
        return cls(rerun, sink, part, into_result)

    def finish(self, result: Result) -> None:
        """Close the recording saved into the result (the file is complete only then)."""
        if self.part is not None and self.name is not None:
            from tagslam.viz.recording import close_recording

            close_recording(self.rerun)
            result.files[self.name] = self.part

    def discard(self) -> None:
        if self.part is not None:
            self.part.unlink(missing_ok=True)

    def abort(self) -> None:
        """A failed run leaves no half-written recording behind."""
        if self.part is not None:
            from tagslam.viz.recording import close_recording

            try:
                close_recording(self.rerun)
            finally:
                self.part.unlink(missing_ok=True)


_Frames = Generator[tuple[int, list[Detection], list[Observation]], None, None]


def _frames_of(front: FrontEnd, seq: Sequence) -> _Frames:
    """The front end's frames, as :meth:`FrontStream.frames` yields them."""
    for f in seq.frames:
        yield f.index, front.detections.get(f.index, []), front.obs.observations.get(f.index, [])


def _run_backend(
    backend: Any,
    seq: Sequence,
    cfg: Config,
    frames: _Frames,
    stream: _Stream,
    progress: bool,
    moving: dict[int, list[Observation]],
) -> _Run:
    """Every frame through the backend in order (online), and with ``bodies.online`` its
    ``moving`` bodies' observations through their online graph after it; then its final
    solve."""
    odo = body_odometry(cfg, seq) if cfg.bodies.moving else {}
    run = _Run(bodies=online_bodies(cfg, seq, odo), body_odometry=odo)
    use_odo = cfg.odometry.use and seq.odometry is not None
    info = {f.index: f for f in seq.frames}
    bar = tqdm(
        total=len(seq.frames),
        desc=f"{cfg.backend.name}",
        unit="frame",
        disable=not progress,
        leave=False,
    )
    with closing(frames), bar:
        for index, dets, observations in frames:
            f = info[index]
            T_odom = odometry_at(seq.odometry, f.stamp) if use_odo else None  # type: ignore[arg-type]
            o = backend.add_frame(FrameInput(f.index, f.stamp, tuple(observations), T_odom))
            run.update_ms.append(o.update_ms)
            run.status[f.index] = o.status
            if o.T_world_robot is not None:
                run.online[f.index] = o.T_world_robot
            if run.bodies is not None:  # a static rig's pose is the body graph's own
                T_rig = None if cfg.bodies.static_rig else o.T_world_robot
                bodies = run.bodies.add_frame(f.index, T_rig, moving.get(f.index, []))
            if stream.sink is not None:
                why = rejected_detections(dets, observations, seq, cfg) if dets else None
                stream.sink.log_frame(f, o, dets, why, backend)
                if run.bodies is not None:
                    stream.sink.log_bodies(bodies.poses)
            bar.update(1)
    t_finish = time.perf_counter()
    run.est = backend.finish()
    run.finish_s = time.perf_counter() - t_finish
    if stream.sink is not None:
        stream.sink.log_final(run.est)
    return run


def _warn_left_out(est: Estimates, cfg: Config) -> None:
    """Say which tags are not in the map, and why."""
    if est.unconfirmed_tags:
        log.warning(
            "tag(s) %s left out: fewer than backend.new_tag_sightings=%d sightings agreed on "
            "their pose",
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


def build_report(
    seq: Sequence, cfg: Config, front: FrontEnd, run: _Run, t_start: float
) -> dict[str, Any]:
    """``report.json`` of an optimize run: what went in, what came out, how long it took."""
    est = run.est
    assert est is not None
    groups = covisibility_groups(front.obs.observations)
    known = set(cfg.known_tag_poses())
    if len(groups) > 1:
        log.warning(
            "the tags fall into %d groups never seen in one frame: %s",
            len(groups),
            "; ".join(_group_text(g, known, est.tags) for g in groups),
        )
    return {
        "tagslam_version": __version__,
        "sequence": seq.name,
        "sequence_path": str(seq.root),
        "sequence_digest": sequence_digest(np.array([f.stamp for f in seq.frames])),
        "backend": cfg.backend.name,
        "anchor_tag": est.anchor_tag,
        # anchor_pose / known_tags: the user gave the anchor tag's pose or known tag poses, so
        # the map is in their world frame and evaluation needs no alignment; first_tag: the map
        # frame is the first tag seen.
        "map_frame": cfg.map_frame,
        "covisibility_groups": [
            {
                "tags": g,
                "known_tags": sorted(known & set(g)),
                "in_map": sorted(set(g) & set(est.tags)),
            }
            for g in groups
        ],
        "counts": _counts(seq, front, run),
        # the chi-square gate (backend.gate_chi2): observations checked and rejected, odometry
        # steps rejected (slips), new tags confirmed by agreeing sightings
        "gate": est.gate or None,
        # tags whose rejected sightings agree on another place: moved, or one id on two tags
        "suspect_tags": est.suspects,
        # cameras of calibration.cameras: T_robot_cam estimated, with its marginal covariance
        "cameras": extrinsics_report(est),
        # moving bodies of the body graph: frames with a pose, their tags' T_body_tag
        "moving_bodies": moving_report(est),
        # bodies.online: the moving bodies' online graph, per body its frames with a pose
        **({"bodies_online": run.bodies.report()} if run.bodies is not None else {}),
        "timings": _timings(seq, front, run, t_start),
        "graph_error": finite_or_none(est.graph_error),
        "least_constrained_tags": least_constrained(est, 5),
        # planar ambiguity: observations flagged (observation.ambiguity_ratio), and what the
        # backend did with those of the frames it placed (the chain, as the paper, ignores it)
        "polish": est.polish or None,
        "ambiguity": {
            "flagged": sum(o.ambiguous for v in front.obs.observations.values() for o in v),
            **est.ambiguity,
        },
        # TagSLAM's measurement diagnostics: per distance/coordinate, measured vs optimised (m)
        "measurements": _measurement_table(cfg, est),
        # how well the final map and trajectory explain the detected corners (px)
        "reprojection": map_reprojection_error(
            front.detections,
            seq,
            est.T_world_robot,
            {t: (e.T_world_tag, e.size) for t, e in est.tags.items()},
        ),
    }


def _measurement_table(cfg: Config, est: Estimates) -> list[dict[str, Any]] | None:
    """TagSLAM's diagnostics of ``cfg.measurements`` at the final map (None: none); the chain
    and odometry backends do not use them, their table says how far their map is from them."""
    m = cfg.measurements
    if not (m.distances or m.coordinates):
        return None
    poses = {t: e.T_world_tag for t, e in est.tags.items()}
    return diagnostics(m, poses, lambda t: est.tags[t].size)


def _counts(seq: Sequence, front: FrontEnd, run: _Run) -> dict[str, Any]:
    est = run.est
    assert est is not None
    n_obs = sum(len(v) for v in front.obs.observations.values())
    return {
        "frames": len(seq.frames),
        "frames_with_pose": len(est.T_world_robot),
        "frames_without_tags": sum(1 for f in seq.frames if not front.det.detections.get(f.index)),
        "frames_odometry_only": sum(1 for s in run.status.values() if s == "odometry_only"),
        "unreadable_frames": len(front.det.unreadable_frames),
        "detections": sum(len(v) for v in front.det.detections.values()),
        "observations": n_obs,
        "observations_used": n_obs - sum(est.rejected.values()),
        "rejected": front.rejected(est.rejected, skip_zero=True),
        "tags": len(est.tags),
        "left_out_tags": est.left_out_tags,
        "unconfirmed_tags": est.unconfirmed_tags,
    }


def _timings(seq: Sequence, front: FrontEnd, run: _Run, t_start: float) -> dict[str, Any]:
    return {
        "detection_source": front.det.source,
        "detection_engine": front.det.engine,
        "detection_ms_per_frame": finite_or_none(front.det.ms_per_frame),
        "observation_ms_per_frame": front.obs_ms / max(len(seq.frames), 1),
        "update_ms_median": percentile(run.update_ms, 50),
        "update_ms_p99": percentile(run.update_ms, 99),
        "update_ms_max": max(run.update_ms) if run.update_ms else None,
        # bodies.online: the bodies' graph's updates (frames it updated), after the backend's
        **(_bodies_timings(run.bodies) if run.bodies is not None else {}),
        "finish_s": run.finish_s,
        "total_s": time.perf_counter() - t_start,
    }


def _bodies_timings(bodies: OnlineBodies) -> dict[str, Any]:
    ms = bodies.update_ms
    return {
        "bodies_online_update_ms_median": percentile(ms, 50),
        "bodies_online_update_ms_p99": percentile(ms, 99),
        "bodies_online_update_ms_max": max(ms) if ms else None,
    }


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


def _group_text(group: list[int], known: set[int], in_map: dict[int, Any]) -> str:
    ids = ", ".join(map(str, group[:8])) + (", ..." if len(group) > 8 else "")
    how = (
        "known tags " + ", ".join(map(str, sorted(known & set(group))))
        if known & set(group)
        else "no known tag"
    )
    placed = "in the map" if set(group) & set(in_map) else "left out"
    return f"[{ids}] ({how}, {placed})"
