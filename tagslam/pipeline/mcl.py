"""The laser baseline end to end: a sequence's laser, odometry and map through the particle filter of :mod:`tagslam.localization.mcl`, evaluated and written as a result folder (``tagslam baseline mcl SEQUENCE``)."""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from tagslam import __version__
from tagslam.core.errors import ConfigError, SequenceError
from tagslam.core.geometry import make_T, rot_z, wrap_angle, yaw_of
from tagslam.core.records import Evaluation, GroundTruth
from tagslam.eval.evaluate import (
    EVALUATION_FILE,
    Estimate,
    evaluate,
    load_groundtruth,
    sequence_digest,
    write_evaluation,
)
from tagslam.eval.metrics import percentile
from tagslam.eval.plots import PLOT_FILES
from tagslam.io.formats import (
    check_output_dir,
    read_tum,
    staging_folder,
    write_csv,
    write_json,
    write_tags_yaml,
    write_tum,
    write_yaml,
)
from tagslam.io.laser import (
    LASER_DIR,
    LASER_FILE,
    MAP_DIR,
    MAP_YAML,
    SCANS_FILE,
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

log = logging.getLogger(__name__)


@dataclass
class MclResult:
    """What :func:`run_mcl` returns: the trajectory at the frame stamps, the report, the
    per-update table, the evaluation (with ground truth)."""

    stamps: np.ndarray
    T_world_robot: np.ndarray
    report: dict[str, Any]
    updates: list[list[Any]] = field(default_factory=list)
    evaluation: Evaluation | None = None
    groundtruth: GroundTruth | None = None
    out: Path | None = None


UPDATE_COLUMNS = [
    "frame", "stamp", "particles", "ess", "w_avg", "w_slow", "w_fast", "resampled", "injected",
    "x", "y", "yaw", "sigma_x", "sigma_y", "sigma_yaw_deg", "update_ms",
]  # fmt: skip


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

    return make_T(rot_z(yaw), [x, y, 0.0])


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
    seq = read_sequence(root)
    laser = read_laser_spec(_require(root / LASER_DIR / LASER_FILE, "a laser (laser/laser.yaml)"))
    if abs(laser.T_robot_laser[2, 2] - 1.0) > 1e-6:
        raise SequenceError(
            f"{root / LASER_DIR / LASER_FILE}: T_robot_laser is not level; a planar laser is needed"
        )
    scans = read_scans(
        _require(root / LASER_DIR / SCANS_FILE, "laser scans (laser/scans.csv)"),
        laser.range_max,
        laser.beams,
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
    odo = read_odometry_csv(root / "odometry.csv")
    if scans.nonfinite:
        log.warning(
            "%s: %d NaN or infinite ranges read as range_max",
            root / LASER_DIR / SCANS_FILE,
            scans.nonfinite,
        )

    t0 = time.perf_counter()
    lf = likelihood_field(
        grid, cfg, cfg.laser_max_range if cfg.laser_max_range > 0 else laser.range_max
    )
    field_ms = (time.perf_counter() - t0) * 1e3
    rng = np.random.default_rng(np.random.SeedSequence(int(seed)))
    pf = ParticleFilter(cfg, lf, laser, rng)

    gt_traj = root / "groundtruth" / "trajectory.tum"
    if cfg.initial_pose is not None:
        start, source = np.array(cfg.initial_pose, float), "given"
    elif gt_traj.is_file():
        gs, gT = read_tum(gt_traj)
        start, source = _planar(gT[int(np.argmin(np.abs(gs - scans.stamps[0])))]), "groundtruth"
    else:
        raise ConfigError(
            f"{root}: no groundtruth/trajectory.tum for a known start; give --initial-pose x,y,yaw"
        )

    frame_stamps = np.array([f.stamp for f in seq.frames])
    frame_ids = np.array([f.index for f in seq.frames])

    def frame_at(t: float) -> int | None:
        k = int(np.argmin(np.abs(frame_stamps - t)))
        return int(frame_ids[k]) if abs(frame_stamps[k] - t) < 1e-3 else None

    updates: list[list[Any]] = []
    update_ms: list[float] = []
    particles: list[int] = []
    recoveries: list[dict[str, Any]] = []
    collapses: list[dict[str, Any]] = []
    published: list[tuple[float, np.ndarray]] = []  # (stamp, T_map_odom)
    spreads: list[tuple[float, float]] = []  # the heaviest cluster's sigma x, y (m) when published
    resamples = injected_total = no_odometry = 0
    pf_odom: np.ndarray | None = None
    resample_count = 0
    for t, ranges in tqdm(
        zip(scans.stamps, scans.ranges),
        total=len(scans.stamps),
        desc="mcl",
        unit="scan",
        disable=not progress,
        leave=False,
    ):
        T_odom = odometry_at(odo, float(t))
        if T_odom is None:
            no_odometry += 1
            continue
        pose = _planar(T_odom)
        tick = time.perf_counter()
        if pf_odom is None:
            pf.init_gaussian(
                start, np.array([cfg.initial_cov_xx, cfg.initial_cov_yy, cfg.initial_cov_aa])
            )
            publish = True
        else:
            d = pose - pf_odom
            d[2] = float(wrap_angle(d[2]))
            if not (
                abs(d[0]) > cfg.update_min_d
                or abs(d[1]) > cfg.update_min_d
                or abs(d[2]) > cfg.update_min_a
            ):
                continue
            pf.motion(pf_odom, pose)
            publish = False
        pf_odom = pose
        n_used = pf.count
        w_avg, ess, collapsed = pf.sensor(ranges)
        w_slow, w_fast = pf.w_slow, pf.w_fast
        resample_count += 1
        frame = frame_at(float(t))
        resampled, n_inj = False, 0
        if collapsed or resample_count % cfg.resample_interval == 0:
            n_inj, w_diff = pf.resample(cfg.collapse_inject_fraction if collapsed else 0.0)
            resampled, publish = True, True
            resamples += 1
            injected_total += n_inj
            if collapsed:
                collapses.append({"frame": frame, "stamp": float(t), "ess": ess})
            if n_inj:
                recoveries.append(
                    {
                        "frame": frame,
                        "stamp": float(t),
                        "cause": "collapse" if collapsed else "likelihood_drop",
                        "injection_probability": w_diff,
                        "injected": n_inj,
                        "particles": pf.count,
                    }
                )
        hyp = pf.hypothesis() if publish else None
        if hyp is not None:
            published.append((float(t), _T_planar(*hyp.pose) @ np.linalg.inv(T_odom)))
            spreads.append((float(hyp.sigma_xy[0]), float(hyp.sigma_xy[1])))
        ms = (time.perf_counter() - tick) * 1e3
        update_ms.append(ms)
        particles.append(n_used)
        head = [
            "" if frame is None else frame,
            f"{t:.9f}",
            n_used,
            f"{ess:.2f}",
            f"{w_avg:.6g}",
            f"{w_slow:.6g}",
        ]
        updates.append(
            [*head, f"{w_fast:.6g}", int(resampled), n_inj, *_hypothesis_cells(hyp), f"{ms:.3f}"]
        )

    if not published:
        raise SequenceError(f"{root}: no scan has odometry at its stamp; nothing to localize")
    pub_stamps = np.array([p[0] for p in published])
    out_stamps, out_T = [], []
    for f in seq.frames:
        k = int(np.searchsorted(pub_stamps, f.stamp + 1e-9, side="right")) - 1
        T_odom = odometry_at(odo, f.stamp)
        if k < 0 or T_odom is None:
            continue
        out_stamps.append(f.stamp)
        out_T.append(published[k][1] @ T_odom)
    stamps_arr = np.array(out_stamps)
    T_arr = np.array(out_T).reshape(-1, 4, 4)

    report: dict[str, Any] = {
        "tagslam_version": __version__,
        "method": METHOD,
        "backend": METHOD,
        "sequence": seq.name,
        "sequence_path": str(seq.root),
        "sequence_digest": sequence_digest(frame_stamps),
        "map": str(map_path.resolve()),
        # The map is the world's (the ground truth's frame): evaluate without alignment.
        "map_frame": MAP_FRAME,
        "seed": int(seed),
        "initial_pose": {
            "source": source,
            "known_start": source == "groundtruth",
            "x": float(start[0]),
            "y": float(start[1]),
            "yaw": float(start[2]),
        },
        "recovery_enabled": cfg.recovery_alpha_slow > 0 and cfg.recovery_alpha_fast > 0,
        "counts": {
            "frames": len(seq.frames),
            "frames_with_pose": len(out_stamps),
            "scans": len(scans.stamps),
            "scans_without_odometry": no_odometry,
            "filter_updates": len(updates),
            "resamples": resamples,
            "recoveries": len(recoveries),
            "injected_particles": injected_total,
            "collapses": len(collapses),
            "nan_ranges": scans.nonfinite,
            "beams_used": len(pf.beam_index),
            "particles": {
                "min": min(particles) if particles else None,
                "median": percentile(particles, 50),
                "max": max(particles) if particles else None,
            },
        },
        "recoveries": recoveries,
        "collapses": collapses,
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
    result = MclResult(stamps_arr, T_arr, report, updates)
    if (
        seq.groundtruth_dir is not None
        and (seq.groundtruth_dir / "trajectory.tum").is_file()
        and len(stamps_arr)
    ):
        gt = load_groundtruth(seq.groundtruth_dir)
        est = Estimate(
            method=METHOD,
            tags={},
            stamps=stamps_arr,
            T_world_robot=T_arr,
            anchored=True,
            sequence=seq.name,
            sequence_digest=report["sequence_digest"],
            path=Path(out) if out is not None else None,
            sequence_path=seq.root,
        )
        result.evaluation, result.groundtruth = evaluate(est, gt, "none"), gt
        report["groundtruth"] = {
            k: v for k, v in result.evaluation.metrics.items() if k != "method"
        }
    report["timings"]["total_s"] = time.perf_counter() - t_start
    if out is not None:
        result.out = Path(out)
        write_mcl_result(result, Path(out), cfg, seed, map_path, plots=plots)
    return result


def write_mcl_result(
    result: MclResult, out: Path, cfg: MclConfig, seed: int, map_path: Path, plots: bool = True
) -> None:
    """The result folder, written into a staging folder and moved in at once; evaluation files
    of a previous result that this one does not have are removed."""

    check_output_dir(out)
    written = {"tags.yaml", "trajectory.tum", "report.json", "config.resolved.yaml", UPDATES_FILE}
    with staging_folder(out) as stage:
        write_tags_yaml(stage / "tags.yaml", [])
        write_tum(stage / "trajectory.tum", result.stamps, result.T_world_robot)
        write_json(stage / "report.json", result.report)
        write_yaml(
            stage / "config.resolved.yaml",
            {
                "backend": {"name": METHOD},
                "mcl": dataclasses.asdict(cfg),
                "seed": int(seed),
                "map": str(map_path),
            },
        )
        write_csv(stage / UPDATES_FILE, UPDATE_COLUMNS, result.updates)
        if result.evaluation is not None and result.groundtruth is not None:
            written |= {
                p.name
                for p in write_evaluation(stage, result.evaluation, result.groundtruth, plots=plots)
            }
    for name in (EVALUATION_FILE, *PLOT_FILES):
        if name not in written and (out / name).is_file():
            (out / name).unlink()
