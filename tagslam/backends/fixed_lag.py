"""The localization backend: robot poses against fixed map tags in GTSAM's fixed-lag smoother.

See :mod:`tagslam.pipeline.localize` for what it does with each frame; this module holds the graph part.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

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
                "backend.robust_kernel %s: localize has no final solve to apply it in; it uses Huber",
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
        b = self.cfg.backend
        known = [o for o in obs if o.tag_id in self.map]
        for o in obs:
            if o.tag_id not in self.map:
                self._first_frame.setdefault(o.tag_id, frame)
        hyps: list[Hypothesis] = []
        for i, o in enumerate(known):
            T_tag, C_tag = self.map[o.tag_id].T_world_tag, self._C_tag[o.tag_id] + self._floor
            hyps.append(
                Hypothesis(
                    *robot_from_tag(T_tag, C_tag, o.T_robot_tag, o.covariance), o.tag_id, i, 0
                )
            )
            if o.T_cam_tag_alt is not None and o.covariance_alt is not None and b.gate_chi2 > 0:
                hyps.append(
                    Hypothesis(
                        *robot_from_tag(T_tag, C_tag, o.T_robot_tag_alt, o.covariance_alt),
                        o.tag_id,
                        i,
                        1,
                    )
                )  # type: ignore[arg-type]
        odo_link = None
        if self._last is not None and T_odom is not None and self._last[1] is not None:
            odo_link = inv_T(self._last[1]) @ T_odom
            odo_noise = odometry_noise(odo_link, self.cfg.odometry)
            Ad = adjoint(inv_T(odo_link))
            T_pred = self._T_current() @ odo_link
            hyps.append(
                Hypothesis(T_pred, Ad @ self._C_last @ Ad.T + covariance_of(odo_noise), None)
            )

        if known:
            self.out.gate["checked"] += len(known)
        # the gate off (gate_chi2 0): every observation's best solution, and odometry
        agree = (
            consensus(hyps, b.gate_chi2, b.gate_max_slip_m, b.gate_max_slip_deg)
            if (hyps and b.gate_chi2 > 0)
            else None
        )
        kept: list[tuple[Observation, int]] = []
        if known:
            if b.gate_chi2 <= 0:
                kept = [(o, 0) for o in known]
            elif agree is not None:
                kept = [
                    (o, agree.solutions[i]) for i, o in enumerate(known) if i in agree.solutions
                ]
                if odo_link is not None and not agree.odometry and kept:
                    odo_link = None
                    self.out.gate["odometry_rejected"] += 1
                    self._count("odometry_step_rejected")
            else:
                self.out.gate["frames_inconsistent"] += 1
            n_rej = len(known) - len(kept)
            self.out.gate["rejected"] += n_rej
            self._count("inconsistent" if agree is None and b.gate_chi2 > 0 else "gate_chi2", n_rej)

        if not kept and odo_link is None:
            self._last = None  # lost: the next map tag starts again
            return "lost" if self._localized_once else "not_localized"

        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        C_best = None
        T_init = None
        for o, sol in kept:
            T_tag, C_tag = self.map[o.tag_id].T_world_tag, self._C_tag[o.tag_id]
            M, C_obs = (
                (o.T_robot_tag, o.covariance) if sol == 0 else (o.T_robot_tag_alt, o.covariance_alt)
            )
            T_hyp, C_hyp = robot_from_tag(T_tag, C_tag, M, C_obs)  # type: ignore[arg-type]
            noise = robust(
                noise_from_covariance(C_hyp), *building_kernel(b.robust_kernel, b.robust_param)
            )
            graph.add(gtsam.PriorFactorPose3(X(frame), pose3(T_hyp), noise))
            if sol == 1:
                self.out.gate["switched"] = self.out.gate.get("switched", 0) + 1
            if C_best is None or np.trace(C_hyp[3:, 3:]) < np.trace(C_best[3:, 3:]):
                C_best, T_init = C_hyp, T_hyp
        if odo_link is not None:
            graph.add(
                gtsam.BetweenFactorPose3(X(self._last[0]), X(frame), pose3(odo_link), odo_noise)
            )  # type: ignore[index]
            if T_init is None:
                T_init = self._T_current() @ odo_link
        values.insert(X(frame), pose3(T_init))
        stamps.insert((X(frame), float(stamp)))
        try:
            self._smoother.update(graph, values, stamps)
            est = self._smoother.calculateEstimate()
        except RuntimeError as exc:
            raise explain_gtsam_error(exc) from None
        # the window after this update: keep each pose's latest (smoothed) value
        self._window.append(frame)
        self._stamp[frame] = stamp
        horizon = stamp - self.cfg.localize.lag_s
        for f in self._window:
            if est.exists(X(f)):
                self.out.T_world_robot[f] = est.atPose3(X(f)).matrix()
        self._window = [f for f in self._window if self._stamp[f] >= horizon and est.exists(X(f))]
        self.out.gate["window_max"] = max(self.out.gate.get("window_max", 0), int(est.size()))
        T_now = self.out.T_world_robot[frame]
        self.out.T_world_robot_online[frame] = T_now
        try:
            self._C_last = np.asarray(self._smoother.marginalCovariance(X(frame)))
        except RuntimeError:
            self._C_last = C_best if C_best is not None else self._C_last
        if self.cfg.localize.covariances:
            self.out.robot_covariances[frame] = self._C_last
        self._last = (frame, T_odom)
        self._localized_once = True
        for o in obs:
            if o.tag_id not in self.map:
                self._sight(o, frame, T_now)
        return "ok" if kept else ("inconsistent" if known else "odometry_only")

    def _T_current(self) -> np.ndarray:
        return self.out.T_world_robot[self._last[0]]  # type: ignore[index]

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
