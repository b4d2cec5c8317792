"""The laser baseline end to end (``tagslam baseline mcl SEQUENCE``).

A sequence's laser, odometry and map go through the particle filter of
:mod:`tagslam.localization.mcl`; the trajectory is evaluated and written as a result folder
(:func:`tagslam.pipeline.results.write_result`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from tagslam import __version__
from tagslam.core.errors import ConfigError, SequenceError
from tagslam.core.geometry import make_T, rot_z, wrap_angle, yaw_of
from tagslam.core.records import (
    Estimate,
    Estimates,
    Evaluation,
    GroundTruth,
    Odometry,
    Result,
    Sequence,
)
from tagslam.eval.evaluate import evaluate, load_groundtruth, sequence_digest
from tagslam.eval.metrics import percentile
from tagslam.io.formats import check_output_dir, read_tum
from tagslam.io.laser import (
    LASER_DIR,
    LASER_FILE,
    MAP_DIR,
    MAP_YAML,
    SCANS_FILE,
    LaserInfo,
    OccupancyMap,
    Scans,
    read_laser_spec,
    read_occupancy_map,
    read_scans,
)
from tagslam.io.sequence import odometry_at, read_odometry_csv, read_sequence
from tagslam.localization.mcl import (
    _HOW_TO,
    MAP_FRAME,
    METHOD,
    UPDATES_FILE,
    Hypothesis,
    MclConfig,
    ParticleFilter,
    likelihood_field,
)
from tagslam.pipeline.results import write_result

log = logging.getLogger(__name__)


@dataclass
class MclResult:
    """What :func:`run_mcl` returns: the trajectory at the frame stamps (``frames``, their
    indices), the report, the per-update table, the evaluation (with ground truth)."""

    stamps: np.ndarray
    T_world_robot: np.ndarray
    report: dict[str, Any]
    updates: list[list[Any]] = field(default_factory=list)
    evaluation: Evaluation | None = None
    groundtruth: GroundTruth | None = None
    out: Path | None = None
    frames: list[int] = field(default_factory=list)


UPDATE_COLUMNS = [
    "frame", "stamp", "particles", "ess", "w_avg", "w_slow", "w_fast", "resampled", "injected",
    "x", "y", "yaw", "sigma_x", "sigma_y", "sigma_yaw_deg", "update_ms",
]  # fmt: skip


@dataclass(frozen=True)
class MclInputs:
    """What the filter runs on, read from a sequence folder (``map_path``: the map's YAML)."""

    sequence: Sequence
    laser: LaserInfo
    scans: Scans
    grid: OccupancyMap
    map_path: Path
    odometry: Odometry


@dataclass(frozen=True)
class MclSettings:
    """What a baseline result's ``config.resolved.yaml`` holds: the filter's settings, the
    seed and the map (as given)."""

    mcl: MclConfig
    seed: int
    map_path: Path

    def to_dict(self) -> dict[str, Any]:
        return {
            "backend": {"name": METHOD},
            "mcl": dataclasses.asdict(self.mcl),
            "seed": int(self.seed),
            "map": str(self.map_path),
        }


@dataclass
class FilterTrace:
    """What the filter did over the scans: one ``updates`` row per update, the recoveries and
    collapses, and ``published`` ``T_map_odom`` (map frame = world) at its stamps."""

    updates: list[list[Any]] = field(default_factory=list)
    update_ms: list[float] = field(default_factory=list)
    particles: list[int] = field(default_factory=list)  # particles weighed at each update
    recoveries: list[dict[str, Any]] = field(default_factory=list)
    collapses: list[dict[str, Any]] = field(default_factory=list)
    published: list[tuple[float, np.ndarray]] = field(default_factory=list)  # (stamp, T_map_odom)
    # the heaviest cluster's sigma x, y (m) when published
    spreads: list[tuple[float, float]] = field(default_factory=list)
    resamples: int = 0
    injected: int = 0
    no_odometry: int = 0  # scans without odometry at their stamp (skipped)
    beams_used: int = 0  # of each scan's beams


def _hypothesis_cells(h: Hypothesis | None) -> list[str]:
    if h is None:
        return [""] * 6
    x, y, yaw = h.pose
    sx, sy = h.sigma_xy
    return [
        f"{x:.4f}",
        f"{y:.4f}",
        f"{yaw:.5f}",
        f"{sx:.4f}",
        f"{sy:.4f}",
        f"{math.degrees(h.sigma_yaw):.3f}",
    ]


def _planar(T: np.ndarray) -> np.ndarray:
    return np.array([T[0, 3], T[1, 3], yaw_of(T[:3, :3])])


def _T_planar(x: float, y: float, yaw: float) -> np.ndarray:
    """T_map_robot (4x4) of a planar pose."""

    return make_T(rot_z(yaw), np.array([x, y, 0.0]))


def _require(path: Path, what: str) -> Path:
    if not path.is_file():
        raise SequenceError(f"{path}: not found; MCL needs {what}: {_HOW_TO}")
    return path


def run_mcl(
    sequence: Path,
    out: Path | None = None,
    cfg: MclConfig | None = None,
    *,
    map_yaml: Path | None = None,
    seed: int = 1,
    progress: bool = False,
    plots: bool = True,
) -> MclResult:
    """Localize the sequence folder ``sequence`` with its laser, odometry and map (or
    ``map_yaml``); with ``out``, write the result folder (all at once)."""

    t_start = time.perf_counter()
    cfg = cfg or MclConfig()
    cfg.check()
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed: must be a non-negative integer, got {seed!r}")
    root = Path(sequence)
    if out is not None:
        check_output_dir(Path(out))
    inputs = read_mcl_inputs(root, map_yaml)

    t0 = time.perf_counter()
    max_range = cfg.laser_max_range if cfg.laser_max_range > 0 else inputs.laser.range_max
    lf = likelihood_field(inputs.grid, cfg, max_range)
    field_ms = (time.perf_counter() - t0) * 1e3
    rng = np.random.default_rng(np.random.SeedSequence(int(seed)))
    pf = ParticleFilter(cfg, lf, inputs.laser, rng)
    start, source = _initial_pose(cfg, root, float(inputs.scans.stamps[0]))

    trace = run_filter(pf, cfg, inputs, start, progress)
    if not trace.published:
        raise SequenceError(f"{root}: no scan has odometry at its stamp; nothing to localize")
    frames, stamps, T_world_robot = _trajectory_at_frames(inputs, trace.published)
    report = mcl_report(inputs, cfg, int(seed), (start, source), trace, len(stamps), field_ms)
    result = MclResult(stamps, T_world_robot, report, trace.updates, frames=frames)
    _evaluate(result, inputs.sequence, out)
    report["timings"]["total_s"] = time.perf_counter() - t_start
    if out is not None:
        result.out = Path(out)
        settings = MclSettings(cfg, int(seed), inputs.map_path)
        write_result(_as_result(result, inputs, settings), result.out, plots=plots)
    return result


# --- the inputs ----------------------------------------------------------------------------------


def read_mcl_inputs(root: Path, map_yaml: Path | None = None) -> MclInputs:
    """The sequence folder ``root``'s frames, laser (a level one), scans, wheel odometry and
    occupancy map (``map_yaml``, default ``root/map/map.yaml``); a SequenceError naming the
    file that is missing or unusable."""
    seq = read_sequence(root)
    laser_yaml = root / LASER_DIR / LASER_FILE
    laser = read_laser_spec(_require(laser_yaml, "a laser (laser/laser.yaml)"))
    if abs(laser.T_robot_laser[2, 2] - 1.0) > 1e-6:
        raise SequenceError(f"{laser_yaml}: T_robot_laser is not level; a planar laser is needed")
    scans_csv = root / LASER_DIR / SCANS_FILE
    scans = read_scans(
        _require(scans_csv, "laser scans (laser/scans.csv)"), laser.range_max, laser.beams
    )
    map_path = Path(map_yaml) if map_yaml is not None else root / MAP_DIR / MAP_YAML
    if map_yaml is not None and not map_path.is_file():
        raise SequenceError(
            f"{map_path}: map file not found (--map takes a ROS map_server map.yaml)"
        )
    grid = read_occupancy_map(_require(map_path, "an occupancy map (map/map.yaml)"))
    if not grid.free.any():
        raise SequenceError(f"{map_path}: the map has no free cell to localize in")
    if not (root / "odometry.csv").is_file():
        raise SequenceError(f"{root / 'odometry.csv'}: not found; MCL needs wheel odometry")
    odometry = read_odometry_csv(root / "odometry.csv")
    if scans.nonfinite:
        log.warning("%s: %d NaN or infinite ranges read as range_max", scans_csv, scans.nonfinite)
    return MclInputs(seq, laser, scans, grid, map_path, odometry)


def _initial_pose(cfg: MclConfig, root: Path, first_stamp: float) -> tuple[np.ndarray, str]:
    """The filter's start [x, y, yaw] (m, m, rad, map frame) and where it came from: the
    setting ("given") or the ground truth's pose nearest ``first_stamp`` ("groundtruth")."""
    gt_traj = root / "groundtruth" / "trajectory.tum"
    if cfg.initial_pose is not None:
        return np.array(cfg.initial_pose, float), "given"
    if gt_traj.is_file():
        gs, gT = read_tum(gt_traj)
        return _planar(gT[int(np.argmin(np.abs(gs - first_stamp)))]), "groundtruth"
    raise ConfigError(
        f"{root}: no groundtruth/trajectory.tum for a known start; give --initial-pose x,y,yaw"
    )


# --- the filter ----------------------------------------------------------------------------------


def run_filter(
    pf: ParticleFilter, cfg: MclConfig, inputs: MclInputs, start: np.ndarray, progress: bool
) -> FilterTrace:
    """Run ``pf`` over the scans: the first scan with odometry starts it at ``start`` (AMCL's
    initial covariance), later ones update it once the odometry has moved enough."""
    trace = FilterTrace(beams_used=len(pf.beam_index))
    frame_at = _frame_lookup(inputs.sequence)
    scans = inputs.scans
    pf_odom: np.ndarray | None = None  # the odometry pose (x, y, yaw) of the last update
    for t, ranges in tqdm(
        zip(scans.stamps, scans.ranges),
        total=len(scans.stamps),
        desc="mcl",
        unit="scan",
        disable=not progress,
        leave=False,
    ):
        T_odom = odometry_at(inputs.odometry, float(t))
        if T_odom is None:
            trace.no_odometry += 1
            continue
        pose = _planar(T_odom)
        tick = time.perf_counter()
        if pf_odom is None:
            cov = np.array([cfg.initial_cov_xx, cfg.initial_cov_yy, cfg.initial_cov_aa])
            pf.init_gaussian(start, cov)
            publish = True
        elif _moved(pose, pf_odom, cfg):
            pf.motion(pf_odom, pose)
            publish = False
        else:
            continue
        pf_odom = pose
        update = _Update(float(t), frame_at(float(t)), T_odom, tick, publish)
        # every resample_interval-th update resamples (counting this one)
        resample = (len(trace.updates) + 1) % cfg.resample_interval == 0
        _sensor_update(pf, cfg, trace, update, ranges, resample)
    return trace


@dataclass(frozen=True)
class _Update:
    """One filter update: the scan's stamp (s), its frame (None: no frame at that stamp), the
    odometry ``T_odom_robot`` there, when the update began (``time.perf_counter``) and whether
    the pose is published whatever the resampling does (the first update)."""

    stamp: float
    frame: int | None
    T_odom: np.ndarray
    tick: float
    publish: bool


def _moved(pose: np.ndarray, last: np.ndarray, cfg: MclConfig) -> bool:
    """Whether the odometry pose (x, y, yaw) has moved ``update_min_d`` in x or y (odom frame,
    as AMCL) or turned ``update_min_a`` since ``last``."""
    d = pose - last
    d[2] = float(wrap_angle(d[2]))
    return bool(
        abs(d[0]) > cfg.update_min_d or abs(d[1]) > cfg.update_min_d or abs(d[2]) > cfg.update_min_a
    )


def _frame_lookup(seq: Sequence) -> Callable[[float], int | None]:
    """The index of the frame within 1 ms of a stamp (s), None if none is."""
    frame_stamps = np.array([f.stamp for f in seq.frames])
    frame_ids = np.array([f.index for f in seq.frames])

    def frame_at(t: float) -> int | None:
        k = int(np.argmin(np.abs(frame_stamps - t)))
        return int(frame_ids[k]) if abs(frame_stamps[k] - t) < 1e-3 else None

    return frame_at


def _sensor_update(
    pf: ParticleFilter,
    cfg: MclConfig,
    trace: FilterTrace,
    u: _Update,
    ranges: np.ndarray,
    resample: bool,
) -> None:
    """Weigh the particles by the scan ``ranges``, resample if ``resample`` or collapsed
    (injecting random particles, a recovery), publish the pose after a resample, and add the
    update to ``trace``."""
    n_used = pf.count
    w_avg, ess, collapsed = pf.sensor(ranges)
    w_slow, w_fast = pf.w_slow, pf.w_fast
    resampled, n_inj, publish = False, 0, u.publish
    if collapsed or resample:
        n_inj, w_diff = pf.resample(cfg.collapse_inject_fraction if collapsed else 0.0)
        resampled, publish = True, True
        trace.resamples += 1
        trace.injected += n_inj
        if collapsed:
            trace.collapses.append({"frame": u.frame, "stamp": u.stamp, "ess": ess})
        if n_inj:
            trace.recoveries.append(
                {
                    "frame": u.frame,
                    "stamp": u.stamp,
                    "cause": "collapse" if collapsed else "likelihood_drop",
                    "injection_probability": w_diff,
                    "injected": n_inj,
                    "particles": pf.count,
                }
            )
    hyp = pf.hypothesis() if publish else None
    if hyp is not None:
        trace.published.append((u.stamp, _T_planar(*hyp.pose) @ np.linalg.inv(u.T_odom)))
        trace.spreads.append((float(hyp.sigma_xy[0]), float(hyp.sigma_xy[1])))
    ms = (time.perf_counter() - u.tick) * 1e3
    trace.update_ms.append(ms)
    trace.particles.append(n_used)
    trace.updates.append(
        [
            "" if u.frame is None else u.frame,
            f"{u.stamp:.9f}",
            n_used,
            f"{ess:.2f}",
            f"{w_avg:.6g}",
            f"{w_slow:.6g}",
            f"{w_fast:.6g}",
            int(resampled),
            n_inj,
            *_hypothesis_cells(hyp),
            f"{ms:.3f}",
        ]
    )


def _trajectory_at_frames(
    inputs: MclInputs, published: list[tuple[float, np.ndarray]]
) -> tuple[list[int], np.ndarray, np.ndarray]:
    """The frames with a pose, their stamps (M,) and ``T_world_robot`` (M, 4, 4): the last
    ``T_map_odom`` published by then times the odometry at the frame (what AMCL's tf gives)."""
    pub_stamps = np.array([p[0] for p in published])
    frames, stamps, poses = [], [], []
    for f in inputs.sequence.frames:
        k = int(np.searchsorted(pub_stamps, f.stamp + 1e-9, side="right")) - 1
        T_odom = odometry_at(inputs.odometry, f.stamp)
        if k < 0 or T_odom is None:
            continue
        frames.append(f.index)
        stamps.append(f.stamp)
        poses.append(published[k][1] @ T_odom)
    return frames, np.array(stamps), np.array(poses).reshape(-1, 4, 4)


# --- the report, the evaluation, the result folder -----------------------------------------------


def mcl_report(
    inputs: MclInputs,
    cfg: MclConfig,
    seed: int,
    initial: tuple[np.ndarray, str],
    trace: FilterTrace,
    frames_with_pose: int,
    field_ms: float,
) -> dict[str, Any]:
    """``report.json`` of a run from ``initial`` (start [x, y, yaw], its source) whose likelihood
    field took ``field_ms``; the caller adds the ground-truth metrics and ``timings.total_s``."""
    seq = inputs.sequence
    start, source = initial
    spreads, update_ms = trace.spreads, trace.update_ms
    return {
        "tagslam_version": __version__,
        "method": METHOD,
        "backend": METHOD,
        "sequence": seq.name,
        "sequence_path": str(seq.root),
        "sequence_digest": sequence_digest(np.array([f.stamp for f in seq.frames])),
        "map": str(inputs.map_path.resolve()),
        # The map is the world's (the ground truth's frame): evaluate without alignment.
        "map_frame": MAP_FRAME,
        "seed": seed,
        "initial_pose": {
            "source": source,
            "known_start": source == "groundtruth",
            "x": float(start[0]),
            "y": float(start[1]),
            "yaw": float(start[2]),
        },
        "recovery_enabled": cfg.recovery_alpha_slow > 0 and cfg.recovery_alpha_fast > 0,
        "counts": _counts(inputs, trace, frames_with_pose),
        "recoveries": trace.recoveries,
        "collapses": trace.collapses,
        # the heaviest cluster's spread after each resample (m): along a featureless corridor
        # sigma along it grows while sigma across stays small
        "spread": {
            "sigma_x_m_median": percentile([s[0] for s in spreads], 50),
            "sigma_y_m_median": percentile([s[1] for s in spreads], 50),
            "sigma_x_m_max": max((s[0] for s in spreads), default=None),
            "sigma_y_m_max": max((s[1] for s in spreads), default=None),
        },
        "timings": {
            "likelihood_field_ms": field_ms,
            "update_ms_median": percentile(update_ms, 50),
            "update_ms_p99": percentile(update_ms, 99),
            "update_ms_max": max(update_ms) if update_ms else None,
            "total_s": 0.0,
        },
        "settings": dataclasses.asdict(cfg),
    }


def _counts(inputs: MclInputs, trace: FilterTrace, frames_with_pose: int) -> dict[str, Any]:
    particles = trace.particles
    return {
        "frames": len(inputs.sequence.frames),
        "frames_with_pose": frames_with_pose,
        "scans": len(inputs.scans.stamps),
        "scans_without_odometry": trace.no_odometry,
        "filter_updates": len(trace.updates),
        "resamples": trace.resamples,
        "recoveries": len(trace.recoveries),
        "injected_particles": trace.injected,
        "collapses": len(trace.collapses),
        "nan_ranges": inputs.scans.nonfinite,
        "beams_used": trace.beams_used,
        "particles": {
            "min": min(particles) if particles else None,
            "median": percentile([float(n) for n in particles], 50),
            "max": max(particles) if particles else None,
        },
    }


def _evaluate(result: MclResult, seq: Sequence, out: Path | None) -> None:
    """With ground truth: ``result.evaluation`` (no alignment: the map is the world's) and
    ``groundtruth``, the metrics also in the report under ``groundtruth``."""
    if (
        seq.groundtruth_dir is None
        or not (seq.groundtruth_dir / "trajectory.tum").is_file()
        or not len(result.stamps)
    ):
        return
    gt = load_groundtruth(seq.groundtruth_dir)
    est = Estimate(
        method=METHOD,
        tags={},
        stamps=result.stamps,
        T_world_robot=result.T_world_robot,
        anchored=True,
        sequence=seq.name,
        sequence_digest=result.report["sequence_digest"],
        path=Path(out) if out is not None else None,
        sequence_path=seq.root,
    )
    result.evaluation, result.groundtruth = evaluate(est, gt, "none"), gt
    result.report["groundtruth"] = {
        k: v for k, v in result.evaluation.metrics.items() if k != "method"
    }


def _as_result(mcl: MclResult, inputs: MclInputs, settings: MclSettings) -> Result[MclSettings]:
    """The result folder's contents: no tags, no online trajectory, the per-update table."""
    estimates = Estimates(tags={}, T_world_robot=dict(zip(mcl.frames, mcl.T_world_robot)))
    return Result(
        inputs.sequence,
        settings,
        estimates,
        {},
        mcl.report,
        out=mcl.out,
        method=METHOD,
        tables={UPDATES_FILE: (UPDATE_COLUMNS, mcl.updates)},
        evaluation=mcl.evaluation,
        groundtruth=mcl.groundtruth,
        has_online=False,
    )
