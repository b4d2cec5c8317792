"""The localization backend: robot poses against fixed map tags in GTSAM's fixed-lag smoother.

See :mod:`tagslam.pipeline.localize` for what it does with each frame; this module holds the
graph part.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import gtsam
import numpy as np

from tagslam.backends.factors import (
    REDESCENDING,
    X,
    building_kernel,
    covariance_of,
    explain_gtsam_error,
    noise_from_covariance,
    odometry_noise,
    pose3,
    robust,
)
from tagslam.backends.gate import (
    Hypothesis,
    Sighting,
    agreeing_sightings,
    consensus,
    robot_from_tag,
    sighting_of,
)
from tagslam.core.config import Config
from tagslam.core.geometry import adjoint, inv_T, mean_pose, sigmas_rot_trans
from tagslam.core.records import Observation, TagEstimate

log = logging.getLogger(__name__)

STATUSES = ("ok", "odometry_only", "inconsistent", "lost", "not_localized")


@dataclass
class Localized:
    """What :class:`Localizer` gathers over a run (its ``out``)."""

    T_world_robot: dict[int, np.ndarray]  # smoothed over the lag
    T_world_robot_online: dict[int, np.ndarray]
    status: dict[int, str]
    update_ms: dict[int, float]
    rejected: dict[str, int]
    gate: dict[str, int]
    tags_not_in_map: list[dict[str, Any]]
    added_tags: dict[int, TagEstimate] = field(default_factory=dict)
    robot_covariances: dict[int, np.ndarray] = field(default_factory=dict)


class Localizer:
    """Frame-by-frame localization against fixed map tags with a fixed-lag smoother."""

    def __init__(self, cfg: Config, map_tags: dict[int, TagEstimate]) -> None:
        lc = cfg.localize  # checked by Config.validate
        if cfg.backend.robust_kernel in REDESCENDING:
            log.warning(
                "backend.robust_kernel %s: localize has no final solve to apply it in; "
                "it uses Huber",
                cfg.backend.robust_kernel,
            )
        self.cfg = cfg
        self.map = map_tags
        b = cfg.backend
        self._floor = np.diag(sigmas_rot_trans(b.gate_min_sigma_rot, b.gate_min_sigma_trans) ** 2)
        self._C_tag = {
            t: (
                e.covariance
                if (e.covariance is not None and lc.map_uncertainty == "prior")
                else np.zeros((6, 6))
            )
            for t, e in map_tags.items()
        }
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(b.relinearize_threshold)
        params.relinearizeSkip = b.relinearize_skip
        self._smoother = gtsam.IncrementalFixedLagSmoother(float(lc.lag_s), params)
        self._window: list[int] = []  # frames in the smoother, oldest first
        self._stamp: dict[int, float] = {}
        self._last: tuple[int, np.ndarray | None] | None = None  # (frame, T_odom) of the last pose
        self._C_last = np.zeros((6, 6))
        self._localized_once = False
        self.out = Localized(
            {},
            {},
            {},
            {},
            {},
            dict.fromkeys(("checked", "rejected", "odometry_rejected", "frames_inconsistent"), 0),
            [],
        )
        self._sightings: dict[int, list[Sighting]] = {}
        self._first_frame: dict[int, int] = {}

    def _count(self, reason: str, n: int = 1) -> None:
        if n:
            self.out.rejected[reason] = self.out.rejected.get(reason, 0) + n

    def add_frame(
        self, frame: int, stamp: float, obs: list[Observation], T_odom: np.ndarray | None
    ) -> str:
        """Localize one frame; returns its status (one of :data:`STATUSES`)."""
        t0 = time.perf_counter()
        status = self._add(frame, stamp, obs, T_odom)
        self.out.status[frame] = status
        self.out.update_ms[frame] = (time.perf_counter() - t0) * 1e3
        return status

    def _add(
        self, frame: int, stamp: float, obs: list[Observation], T_odom: np.ndarray | None
    ) -> str:
        known = [o for o in obs if o.tag_id in self.map]
        for o in obs:
            if o.tag_id not in self.map:
                self._first_frame.setdefault(o.tag_id, frame)
        hyps = self._map_hypotheses(known)
        step = self._odometry_step(T_odom)
        if step is not None:
            hyps.append(step.hypothesis)
        kept, odometry_agrees = self._gate(known, hyps, step is not None)
        if not odometry_agrees:
            step = None
        if not kept and step is None:
            self._last = None  # lost: the next map tag starts again
            return "lost" if self._localized_once else "not_localized"
        T_now = self._smooth(frame, stamp, kept, step)
        self._last = (frame, T_odom)
        self._localized_once = True
        for o in obs:
            if o.tag_id not in self.map:
                self._sight(o, frame, T_now)
        return "ok" if kept else ("inconsistent" if known else "odometry_only")

    def _map_hypotheses(self, known: list[Observation]) -> list[Hypothesis]:
        """The robot poses the observations of map tags imply (both IPPE solutions where the
        gate is on), with the map's uncertainty (``localize.map_uncertainty``) and the floor."""
        hyps: list[Hypothesis] = []
        for i, o in enumerate(known):
            T_tag, C_tag = self.map[o.tag_id].T_world_tag, self._C_tag[o.tag_id] + self._floor
            hyps.append(
                Hypothesis(
                    *robot_from_tag(T_tag, C_tag, o.T_robot_tag, o.covariance), o.tag_id, i, 0
                )
            )
            T_alt = o.T_robot_tag_alt if self.cfg.backend.gate_chi2 > 0 else None
            if T_alt is not None and o.covariance_alt is not None:
                hyps.append(
                    Hypothesis(
                        *robot_from_tag(T_tag, C_tag, T_alt, o.covariance_alt), o.tag_id, i, 1
                    )
                )
        return hyps

    def _odometry_step(self, T_odom: np.ndarray | None) -> _OdometryStep | None:
        """The odometry step from the last pose localized, where both frames have odometry."""
        if self._last is None or T_odom is None or self._last[1] is None:
            return None
        T_prev_cur = inv_T(self._last[1]) @ T_odom
        noise = odometry_noise(T_prev_cur, self.cfg.odometry)
        Ad = adjoint(inv_T(T_prev_cur))
        T_pred = self._T_current() @ T_prev_cur
        hyp = Hypothesis(T_pred, Ad @ self._C_last @ Ad.T + covariance_of(noise), None)
        return _OdometryStep(self._last[0], T_prev_cur, noise, hyp)

    def _gate(
        self, known: list[Observation], hyps: list[Hypothesis], odometry: bool
    ) -> tuple[list[tuple[Observation, int]], bool]:
        """The observations of map tags that agree with the frame's consensus, each with the
        solution that agrees (all by their best-fitting one with the gate off), and whether the
        odometry step (if any) stays: it goes when it disagrees with the tags kept."""
        b = self.cfg.backend
        if not known:
            return [], True
        self.out.gate["checked"] += len(known)
        kept: list[tuple[Observation, int]] = []
        odometry_agrees = True
        agree = (
            consensus(hyps, b.gate_chi2, b.gate_max_slip_m, b.gate_max_slip_deg)
            if b.gate_chi2 > 0
            else None
        )
        if b.gate_chi2 <= 0:
            kept = [(o, 0) for o in known]
        elif agree is not None:
            kept = [(o, agree.solutions[i]) for i, o in enumerate(known) if i in agree.solutions]
            if odometry and not agree.odometry and kept:
                odometry_agrees = False
                self.out.gate["odometry_rejected"] += 1
                self._count("odometry_step_rejected")
        else:
            self.out.gate["frames_inconsistent"] += 1
        n_rej = len(known) - len(kept)
        self.out.gate["rejected"] += n_rej
        self._count("inconsistent" if agree is None and b.gate_chi2 > 0 else "gate_chi2", n_rej)
        return kept, odometry_agrees

    def _smooth(
        self,
        frame: int,
        stamp: float,
        kept: list[tuple[Observation, int]],
        step: _OdometryStep | None,
    ) -> np.ndarray:
        """The frame's robot pose enters the smoother: a prior per kept observation (the robot
        pose it implies, with the map tag's uncertainty) and the odometry step. Returns the
        frame's ``T_world_robot`` after the update; the smoothed poses of the window are kept."""
        b = self.cfg.backend
        graph = gtsam.NonlinearFactorGraph()
        C_best: np.ndarray | None = None
        T_init: np.ndarray | None = None
        for o, sol in kept:
            T_tag, C_tag = self.map[o.tag_id].T_world_tag, self._C_tag[o.tag_id]
            T_hyp, C_hyp = robot_from_tag(T_tag, C_tag, *_solution(o, sol))
            noise = robust(
                noise_from_covariance(C_hyp), *building_kernel(b.robust_kernel, b.robust_param)
            )
            graph.add(gtsam.PriorFactorPose3(X(frame), pose3(T_hyp), noise))
            if sol == 1:
                self.out.gate["switched"] = self.out.gate.get("switched", 0) + 1
            if C_best is None or np.trace(C_hyp[3:, 3:]) < np.trace(C_best[3:, 3:]):
                C_best, T_init = C_hyp, T_hyp
        if step is not None:
            graph.add(
                gtsam.BetweenFactorPose3(
                    X(step.prev_frame), X(frame), pose3(step.T_prev_cur), step.noise
                )
            )
            if T_init is None:
                T_init = self._T_current() @ step.T_prev_cur
        if T_init is None:
            raise ValueError(f"frame {frame}: neither a tag of the map nor odometry places it")
        self._update_smoother(frame, stamp, graph, T_init)
        T_now = self.out.T_world_robot[frame]
        self.out.T_world_robot_online[frame] = T_now
        try:
            self._C_last = np.asarray(self._smoother.marginalCovariance(X(frame)))
        except RuntimeError:
            self._C_last = C_best if C_best is not None else self._C_last
        if self.cfg.localize.covariances:
            self.out.robot_covariances[frame] = self._C_last
        return T_now

    def _update_smoother(
        self, frame: int, stamp: float, graph: gtsam.NonlinearFactorGraph, T_init: np.ndarray
    ) -> None:
        """One smoother update with the frame's factors; then each pose of the window keeps its
        latest (smoothed) value, and the window drops the poses past the lag."""
        values = gtsam.Values()
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        values.insert(X(frame), pose3(T_init))
        stamps.insert((X(frame), float(stamp)))
        try:
            self._smoother.update(graph, values, stamps)
            est = self._smoother.calculateEstimate()
        except RuntimeError as exc:
            raise explain_gtsam_error(exc) from None
        self._window.append(frame)
        self._stamp[frame] = stamp
        horizon = stamp - self.cfg.localize.lag_s
        for f in self._window:
            if est.exists(X(f)):
                self.out.T_world_robot[f] = est.atPose3(X(f)).matrix()
        self._window = [f for f in self._window if self._stamp[f] >= horizon and est.exists(X(f))]
        self.out.gate["window_max"] = max(self.out.gate.get("window_max", 0), int(est.size()))

    def _T_current(self) -> np.ndarray:
        """``T_world_robot`` of the last pose localized (there must be one)."""
        if self._last is None:
            raise ValueError("no pose localized yet")
        return self.out.T_world_robot[self._last[0]]

    def _sight(self, o: Observation, frame: int, T_world_robot: np.ndarray) -> None:
        self._sightings.setdefault(o.tag_id, []).append(
            sighting_of(o, frame, T_world_robot, self._C_last)
        )

    def finish(self, sizes: dict[int, float], family: str) -> Localized:
        """The tags not in the map, and with ``localize.add_new_tags`` those placed."""
        b = self.cfg.backend
        for tid in sorted(self._first_frame):
            s = self._sightings.get(tid, [])
            entry: dict[str, Any] = {
                "id": tid,
                "first_frame": self._first_frame[tid],
                "sightings": len(s),
            }
            if len(s) >= 2:
                members = agreeing_sightings(s, b.gate_chi2 or float("inf"))
            else:  # one sighting: enough only where backend.new_tag_sightings is 1
                members = [(0, 0)] if s else None
            frames = {s[k].frame for k, _ in members} if members else set()
            if self.cfg.localize.add_new_tags and members and len(frames) >= b.new_tag_sightings:
                Ts = [s[k].candidates[sol][0] for k, sol in members]
                C = np.mean([s[k].candidates[sol][1] for k, sol in members], axis=0) / len(members)
                self.out.added_tags[tid] = TagEstimate(
                    tid, family, float(sizes.get(tid, 0.0)), mean_pose(Ts), C, len(members)
                )
                entry["added"] = True
                entry["position"] = [
                    round(float(x), 6) for x in self.out.added_tags[tid].T_world_tag[:3, 3]
                ]
            else:
                entry["added"] = False
            self.out.tags_not_in_map.append(entry)
        return self.out


class _OdometryStep(NamedTuple):
    """The step from the last pose localized (``prev_frame``): ``T_prev_cur`` (``T_odom_prev^-1
    T_odom_cur``), its noise, and the robot pose it predicts."""

    prev_frame: int
    T_prev_cur: np.ndarray
    noise: gtsam.noiseModel.Diagonal
    hypothesis: Hypothesis


def _solution(o: Observation, solution: int) -> tuple[np.ndarray, np.ndarray]:
    """``T_robot_tag`` and covariance of one IPPE solution of ``o`` (0: measured, 1: the other)."""
    if solution == 0:
        return o.T_robot_tag, o.covariance
    if o.T_robot_tag_alt is None or o.covariance_alt is None:
        raise ValueError(f"frame {o.frame}, tag {o.tag_id}: no other IPPE solution")
    return o.T_robot_tag_alt, o.covariance_alt
