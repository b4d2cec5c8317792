"""The whole chain, and the only module that knows it:

    sequence -> detections -> observations -> backend (chain | isam2 | batch) -> estimates
             -> report (+ metrics when the sequence has ground truth) -> files

Each stage is a plain function of its own module; :func:`optimize` calls them in order and
:func:`write_result` writes a result folder all at once (a staging folder renamed into place).
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from . import __version__
from .backends import FrameInput, make_backend
from .config import Config
from .errors import ResultError
from .formats import finite_or_none, read_tags_yaml, read_tum, write_json, write_tags_yaml, write_tum, write_yaml
from .metrics import align_tag_maps, apply_alignment, ate, checkpoints_every, paper_drift, tag_map_error
from .records import Estimates, Sequence
from .sequence import odometry_at, read_stops_csv

log = logging.getLogger(__name__)

RESULT_FILES = ("tags.yaml", "trajectory.tum", "trajectory_online.tum", "report.json", "config.resolved.yaml")


@dataclass
class Result:
    """What :func:`optimize` returns: estimates, the online trajectory, the report, the config."""

    sequence: Sequence
    config: Config
    estimates: Estimates
    T_world_robot_online: dict[int, np.ndarray]
    report: dict[str, Any]
    out: Path | None = None
    frame_status: dict[int, str] = field(default_factory=dict)

    def stamps(self, frames: list[int]) -> np.ndarray:
        by_index = {f.index: f.stamp for f in self.sequence.frames}
        return np.array([by_index[f] for f in frames])


def _percentile(xs: list[float], q: float) -> float | None:
    return float(np.percentile(xs, q)) if xs else None


def optimize(
    seq: Sequence,
    cfg: Config,
    *,
    out: Path | None = None,
    progress: bool = False,
    cache_dir: Path | None = None,
    overwrite_cache: bool = False,
) -> Result:
    """Detect, observe, run the configured backend, evaluate, and (with ``out``) write the result."""
    from .detect import detect_sequence
    from .observe import make_observations

    t_start = time.perf_counter()
    if out is not None:
        check_output_dir(Path(out))
    det = detect_sequence(seq, cfg.detector, cache_dir=cache_dir, overwrite=overwrite_cache, progress=progress)
    t_obs = time.perf_counter()
    obs = make_observations(det.detections, seq, cfg.observation)
    obs_ms = (time.perf_counter() - t_obs) * 1e3

    backend = make_backend(cfg, seq.tags)
    online: dict[int, np.ndarray] = {}
    status: dict[int, str] = {}
    update_ms: list[float] = []
    use_odo = cfg.odometry.use and seq.odometry is not None
    for f in tqdm(seq.frames, desc=f"{cfg.backend.name}", unit="frame", disable=not progress, leave=False):
        T_odom = odometry_at(seq.odometry, f.stamp) if use_odo else None  # type: ignore[arg-type]
        o = backend.add_frame(FrameInput(f.index, f.stamp, tuple(obs.observations.get(f.index, ())), T_odom))
        update_ms.append(o.update_ms)
        status[f.index] = o.status
        if o.T_world_robot is not None:
            online[f.index] = o.T_world_robot
    t_finish = time.perf_counter()
    est = backend.finish()
    finish_s = time.perf_counter() - t_finish

    if est.left_out_tags:
        log.warning(
            "tag(s) %s never co-visible with the anchored map (a disconnected component): left out",
            ", ".join(map(str, est.left_out_tags)),
        )
    n_det = sum(len(v) for v in det.detections.values())
    n_obs = sum(len(v) for v in obs.observations.values())
    rejected = dict(obs.rejected)
    for k, v in est.rejected.items():
        rejected[k] = rejected.get(k, 0) + v
    if det.duplicate_ids:
        rejected["duplicate_id_in_frame"] = rejected.get("duplicate_id_in_frame", 0) + det.duplicate_ids
    frames_no_tags = sum(1 for f in seq.frames if not det.detections.get(f.index))
    report: dict[str, Any] = {
        "tagslam_version": __version__,
        "sequence": seq.name,
        "sequence_path": str(seq.root),
        "backend": cfg.backend.name,
        "anchor_tag": est.anchor_tag,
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
        },
        "timings": {
            "detection_source": det.source,
            "detection_ms_per_frame": finite_or_none(det.ms_per_frame),
            "observation_ms_per_frame": obs_ms / max(len(seq.frames), 1),
            "update_ms_median": _percentile(update_ms, 50),
            "update_ms_p99": _percentile(update_ms, 99),
            "update_ms_max": max(update_ms) if update_ms else None,
            "finish_s": finish_s,
            "total_s": time.perf_counter() - t_start,
        },
        "graph_error": finite_or_none(est.graph_error),
    }
    result = Result(seq, cfg, est, online, report, frame_status=status)
    gt = evaluate_against_groundtruth(result)
    if gt is not None:
        report["groundtruth"] = gt
    report["timings"]["total_s"] = time.perf_counter() - t_start
    if out is not None:
        write_result(result, Path(out))
        result.out = Path(out)
    return result


def trajectory_arrays(result: Result, online: bool = False) -> tuple[np.ndarray, np.ndarray]:
    traj = result.T_world_robot_online if online else result.estimates.T_world_robot
    frames = sorted(traj)
    poses = np.array([traj[f] for f in frames]).reshape(-1, 4, 4)
    return result.stamps(frames), poses


def evaluate_against_groundtruth(result: Result) -> dict[str, Any] | None:
    """Tag map error, ATE and the paper's drift, when the sequence has ground truth."""
    gt_dir = result.sequence.groundtruth_dir
    if gt_dir is None:
        return None
    out: dict[str, Any] = {}
    T_align = None
    tags_file = gt_dir / "tags.yaml"
    if tags_file.is_file():
        true = {t: e.T_world_tag for t, e in read_tags_yaml(tags_file).items()}
        est = {t: e.T_world_tag for t, e in result.estimates.tags.items()}
        T_align = align_tag_maps(est, true)
        if T_align is not None:
            out["tag_map"] = tag_map_error(est, true, T_align)
    traj_file = gt_dir / "trajectory.tum"
    if traj_file.is_file():
        st_true, T_true = read_tum(traj_file)
        st_est, T_est = trajectory_arrays(result)
        out["ate"], T_align = ate(st_est, T_est, st_true, T_true, T_align)
        stops_file = gt_dir / "stops.csv"
        stops = read_stops_csv(stops_file) if stops_file.is_file() else checkpoints_every(st_true, T_true, 1.0)
        drift = paper_drift(st_est, apply_alignment(T_align, T_est), st_true, T_true, stops)
        drift["checkpoints"] = "stops" if stops_file.is_file() else "every 1 m"
        out["drift"] = drift
    return out or None


def check_output_dir(out: Path) -> None:
    """Refuse to write into a folder that holds something other than a tagslam result."""
    if out.exists() and not out.is_dir():
        raise ResultError(f"{out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not (out / "report.json").is_file():
        raise ResultError(f"{out}: not empty and not a tagslam result; choose another --out")
    # Try it, rather than trust os.access (root passes it everywhere, /proc included).
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".probe", dir=out.parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ResultError(f"{out}: cannot write the result here ({exc.strerror or exc})") from None


def write_result(result: Result, out: Path) -> None:
    """Write tags.yaml, trajectory.tum, trajectory_online.tum, report.json, config.resolved.yaml.

    All files are written into a staging folder next to ``out`` and moved in only when every
    one of them was written, so an interrupted run leaves the previous result as it was.
    """
    check_output_dir(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        write_tags_yaml(stage / "tags.yaml", result.estimates.tags.values())
        st, T = trajectory_arrays(result)
        write_tum(stage / "trajectory.tum", st, T)
        st, T = trajectory_arrays(result, online=True)
        write_tum(stage / "trajectory_online.tum", st, T)
        write_json(stage / "report.json", result.report)
        write_yaml(stage / "config.resolved.yaml", result.config.to_dict())
        out.mkdir(parents=True, exist_ok=True)
        for name in RESULT_FILES:
            os.replace(stage / name, out / name)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
