"""The factor graph shared by the isam2 and batch backends (the only place gtsam is used).

Variables: ``x<frame>`` is ``T_world_robot`` of a frame, ``l<id>`` is ``T_world_tag`` of a tag.
Factors:

* one ``BetweenFactorPose3(x_f, l_id, T_robot_tag)`` per observation, with the observation's
  6x6 covariance (right tangent of the measurement, [rot; trans]: the space GTSAM's
  between-factor error ``Log(measured^-1 * x^-1 * l)`` lives in) and a robust kernel;
* one ``PriorFactorPose3`` on the anchor tag (the gauge), or one on each known tag
  (``tags.known``: their poses fix the map frame, and each group of tags seen together that
  holds a known tag is placed by it);
* one ``BetweenFactorPose3(x_prev, x_f, T_odom_prev^-1 T_odom_f)`` per odometry step, with the
  odometry motion model's sigmas.

:class:`GraphBuilder` turns frames into new factors and initial values; the backends decide
how to solve them (one iSAM2 update per frame, or one Levenberg-Marquardt solve at the end).
"""

from __future__ import annotations

import dataclasses
import logging
import re
from dataclasses import dataclass, field
from typing import Callable, Iterator

import gtsam
import numpy as np

from ..config import Config, OdometryConfig
from ..errors import GraphError
from ..geometry import inv_T, rotation_angle, sigmas_rot_trans
from ..records import Estimates, Observation, TagEstimate, TagSpec
from .base import FrameInput, anchor_pose, pick_anchor

log = logging.getLogger(__name__)


def X(frame: int) -> int:
    return gtsam.symbol("x", frame)


def L(tag_id: int) -> int:
    return gtsam.symbol("l", tag_id)


def pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(np.asarray(T, dtype=np.float64))


def noise_from_sigmas(sigma_rot_rad: np.ndarray | float, sigma_trans_m: np.ndarray | float) -> gtsam.noiseModel.Base:
    """Diagonal Pose3 noise from named rotation and translation sigmas ([rot; trans] inside)."""
    return gtsam.noiseModel.Diagonal.Sigmas(sigmas_rot_trans(sigma_rot_rad, sigma_trans_m))


def noise_from_covariance(cov_rot_trans: np.ndarray) -> gtsam.noiseModel.Base:
    """Gaussian Pose3 noise from a 6x6 covariance already in GTSAM's [rot; trans] order."""
    return gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov_rot_trans, dtype=np.float64))


def robust(noise: gtsam.noiseModel.Base, kernel: str, param: float) -> gtsam.noiseModel.Base:
    """Wrap a noise model in an M-estimator ('none' returns it unchanged)."""
    m = gtsam.noiseModel.mEstimator
    makers: dict[str, Callable[[float], object]] = {
        "huber": m.Huber.Create,
        "cauchy": m.Cauchy.Create,
        "tukey": m.Tukey.Create,
        "geman_mcclure": m.GemanMcClure.Create,
    }
    if kernel == "none":
        return noise
    return gtsam.noiseModel.Robust.Create(makers[kernel](param), noise)


def odometry_noise(T_prev_cur: np.ndarray, cfg: OdometryConfig) -> gtsam.noiseModel.Base:
    """Sigmas of one odometry step from the odometry motion model (AMCL's alpha1..alpha4).

    The lateral sigma adds the heading error carried over the step (``dt * sigma_rot``).
    """
    dt = float(np.linalg.norm(T_prev_cur[:3, 3]))
    dr = rotation_angle(T_prev_cur[:3, :3])
    s_rot = max(np.sqrt(cfg.alpha1 * dr**2 + cfg.alpha2 * dt**2), cfg.min_sigma_rot)
    s_trans = max(np.sqrt(cfg.alpha3 * dt**2 + cfg.alpha4 * dr**2), cfg.min_sigma_trans)
    s_lat = float(np.hypot(s_trans, dt * s_rot))
    if cfg.planar:
        rp = cfg.planar_sigma_roll_pitch
        return noise_from_sigmas(np.array([rp, rp, s_rot]), np.array([s_trans, s_lat, cfg.planar_sigma_z]))
    return noise_from_sigmas(s_rot, np.array([s_trans, s_lat, s_lat]))


SYMBOL_RE = re.compile(r"Symbol:\s*([a-z])(\d+)")


def explain_gtsam_error(exc: Exception) -> GraphError:
    """Turn GTSAM's 'Indeterminant linear system ... (Symbol: l7)' into a sentence."""
    msg = str(exc).strip()
    m = SYMBOL_RE.search(msg)
    # GTSAM 4.2 spells it "Indeterminant", 4.3 "Indeterminate".
    if "ndeterminant" in msg or "ndeterminate" in msg:
        if m and m.group(1) == "l":
            what = f"tag {m.group(2)}"
            why = "it has too few observations to fix all 6 degrees of freedom, or its covariance is degenerate"
        elif m and m.group(1) == "x":
            what = f"the robot pose of frame {m.group(2)}"
            why = (
                "nothing ties it to the map (no usable tag observation and no odometry), "
                "or the system is too poorly conditioned (try --set backend.factorization=qr)"
            )
        else:
            what, why = "a variable", "it is not constrained"
        return GraphError(f"the factor graph is underdetermined near {what}: {why}")
    return GraphError(f"GTSAM failed: {msg.splitlines()[0] if msg else type(exc).__name__}")


@dataclass
class FrameFactors:
    """New factors and initial values for one frame, plus what was decided about it."""

    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    T_world_robot_init: np.ndarray | None
    new_tags: list[int] = field(default_factory=list)
    status: str = "ok"


class GraphBuilder:
    """Turns frames into factors. ``estimate(key)`` gives the current estimate of a variable."""

    def __init__(self, cfg: Config, tags: TagSpec) -> None:
        self.cfg = cfg
        self.tagspec = tags
        self.tags_in_graph: set[int] = set()
        self.frames_in_graph: list[int] = []
        self.n_obs: dict[int, int] = {}
        self.seen: set[int] = set()
        self.rejected: dict[str, int] = {}
        self.anchor_tag: int | None = None
        self._last_frame: int | None = None
        self._last_odom: np.ndarray | None = None
        self._known = cfg.known_tag_poses()
        self._known_sigmas = {int(k.id): (k.sigma_rot, k.sigma_trans) for k in cfg.tags.known}  # type: ignore[arg-type]
        self._T_new: dict[int, np.ndarray] = {}  # initial poses of the tags added in this frame
        self.pending: dict[int, tuple[FrameInput, str]] = {}  # frames not placed yet, and why
        self._last_placed: tuple[int, float] | None = None  # (frame, stamp)
        self.ambiguity = {"ambiguous": 0, "kept_best": 0, "switched": 0, "unresolved": 0}
        # ambiguous sightings of tags not in the map yet, with their frame's robot pose
        self.deferred: dict[int, list[tuple[Observation, np.ndarray]]] = {}

    def _count(self, reason: str, n: int = 1) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + n

    def _obs_noise(self, o: Observation) -> gtsam.noiseModel.Base:
        b = self.cfg.backend
        return robust(noise_from_covariance(o.covariance), b.robust_kernel, b.robust_param)

    def add_frame(self, inp: FrameInput, estimate: Callable[[int], np.ndarray]) -> FrameFactors:
        """Factors of a frame as it comes. A frame none of whose tags is in the map yet (and that
        odometry does not place) is kept, to be placed by :meth:`revisit` once one of them is."""
        ff = self._frame_factors(inp, estimate, odometry=True)
        if ff.T_world_robot_init is None and inp.observations and self.cfg.backend.revisit_unplaced:
            self.pending[inp.frame] = (dataclasses.replace(inp, T_odom_robot=None), ff.status)
        return ff

    def revisit(self, estimate: Callable[[int], np.ndarray]) -> Iterator[tuple[int, FrameFactors]]:
        """Factors of kept frames that a tag of the map now places, one frame at a time (the
        caller solves between two, so that each starts from the current estimate); the tags they
        add may place more. Their odometry is not used: the frames around them may be missing."""
        placed = True
        while placed and self.pending:
            placed = False
            for frame in sorted(self.pending):
                inp, reason = self.pending[frame]
                if not any(o.tag_id in self.tags_in_graph for o in inp.observations):
                    continue
                del self.pending[frame]
                self._count(reason, -len(inp.observations))
                ff = self._frame_factors(inp, estimate, odometry=False)
                if ff.T_world_robot_init is None:  # its known tags do not place it yet (ambiguous)
                    self.pending[frame] = (inp, ff.status)
                    continue
                placed = True
                yield frame, ff

    def _frame_factors(self, inp: FrameInput, estimate: Callable[[int], np.ndarray], odometry: bool) -> FrameFactors:
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        obs = inp.observations
        for o in obs:
            self.seen.add(o.tag_id)
        new_tags: list[int] = []

        self._T_new = {}
        clear = tuple(o for o in obs if not o.ambiguous)
        ambiguous = [o for o in obs if o.ambiguous]
        if self.anchor_tag is None and not self._known:
            anchor = pick_anchor(clear, self.cfg.anchor.tag_id)  # an ambiguous pose cannot fix the frame
            if anchor is None:
                self._count("before_anchor", len(obs))
                return FrameFactors(graph, values, None, status="before_anchor")
            self.anchor_tag = anchor.tag_id
            a = self.cfg.anchor
            self._add_tag_prior(graph, values, anchor.tag_id, anchor_pose(self.cfg, anchor.tag_id), a.sigma_rot, a.sigma_trans)
            new_tags.append(anchor.tag_id)
            log.info("map anchored at tag %d (frame %d)", anchor.tag_id, inp.frame)
        for o in obs:  # known tags seen for the first time: their prior places them
            if o.tag_id in self._known and o.tag_id not in self.tags_in_graph:
                self._add_tag_prior(graph, values, o.tag_id, self._known[o.tag_id], *self._known_sigmas[o.tag_id])
                new_tags.append(o.tag_id)
                if self.anchor_tag is None:
                    self.anchor_tag = o.tag_id
                    log.info("first known tag %d seen (frame %d)", o.tag_id, inp.frame)
        if not self.tags_in_graph:
            self._count("before_anchor", len(obs))
            return FrameFactors(graph, values, None, status="before_anchor")

        # Initial robot pose: from the best-constrained known tag, else from odometry, else from
        # an ambiguous known tag's solution nearest the last pose (a camera does not flip).
        known = [o for o in clear if o.tag_id in self.tags_in_graph]
        T_init: np.ndarray | None = None
        if known:
            best = min(known, key=lambda o: float(np.trace(o.covariance[3:, 3:])))
            T_tag = self._T_new[best.tag_id] if best.tag_id in self._T_new else estimate(L(best.tag_id))
            T_init = T_tag @ inv_T(best.T_robot_tag)
        odo_link = None
        if odometry and self._use_odometry(inp) and self._last_frame is not None:
            odo_link = inv_T(self._last_odom) @ inp.T_odom_robot  # type: ignore[operator]
            if T_init is None:
                T_init = estimate(X(self._last_frame)) @ odo_link
        if T_init is None and ambiguous and odometry:  # live frames only: a revisited one is not next to the last
            T_init = self._pose_by_continuity(ambiguous, inp.stamp, estimate)
        if T_init is None:
            # Nothing of this frame enters the graph: neither may the tags it would have added
            # (a known tag seen only ambiguously, say); they join with the first frame placed.
            for t in new_tags:
                self.tags_in_graph.discard(t)
                self._T_new.pop(t, None)
            if self.anchor_tag in new_tags:
                self.anchor_tag = None
            self._count("not_connected", len(obs))
            return FrameFactors(graph, values, None, status="not_connected")
        used = list(clear) + self._resolve(ambiguous, T_init, estimate)

        values.insert(X(inp.frame), pose3(T_init))
        if odo_link is not None:
            graph.add(
                gtsam.BetweenFactorPose3(
                    X(self._last_frame), X(inp.frame), pose3(odo_link), odometry_noise(odo_link, self.cfg.odometry)
                )
            )
        for o in used:
            if o.tag_id not in self.tags_in_graph:
                self._T_new[o.tag_id] = T_init @ o.T_robot_tag
                values.insert(L(o.tag_id), pose3(self._T_new[o.tag_id]))
                self.tags_in_graph.add(o.tag_id)
                new_tags.append(o.tag_id)
            graph.add(gtsam.BetweenFactorPose3(X(inp.frame), L(o.tag_id), pose3(o.T_robot_tag), self._obs_noise(o)))
            self.n_obs[o.tag_id] = self.n_obs.get(o.tag_id, 0) + 1
        for tid in sorted({o.tag_id for o in obs} & set(self.deferred)):
            new = self._settle_deferred(tid, graph, values, estimate)
            new_tags += [tid] if new else []
        self.frames_in_graph.append(inp.frame)
        if odometry:  # a live frame, not a revisited one
            self._last_placed = (inp.frame, inp.stamp)
        if odometry and inp.T_odom_robot is not None:  # the last frame odometry can link to
            self._last_frame = inp.frame
            self._last_odom = inp.T_odom_robot
        status = "ok" if obs else "odometry_only"
        return FrameFactors(graph, values, T_init, new_tags=new_tags, status=status)

    def _tag_estimate(self, tag_id: int, estimate: Callable[[int], np.ndarray]) -> np.ndarray:
        return self._T_new[tag_id] if tag_id in self._T_new else estimate(L(tag_id))

    def _pose_by_continuity(
        self, ambiguous: list[Observation], stamp: float, estimate: Callable[[int], np.ndarray]
    ) -> np.ndarray | None:
        """The robot pose one of the two solutions of an ambiguous known tag gives, whichever
        turns the robot less from the last placed frame (within ``ambiguity_continuity_s``)."""
        if self._last_placed is None or not 0.0 <= stamp - self._last_placed[1] <= self.cfg.backend.ambiguity_continuity_s:
            return None
        candidates = [o for o in ambiguous if o.tag_id in self.tags_in_graph]
        if not candidates:
            return None
        o = min(candidates, key=lambda o: float(np.trace(o.covariance[3:, 3:])))
        T_last = estimate(X(self._last_placed[0]))
        T_tag = self._tag_estimate(o.tag_id, estimate)
        poses = [T_tag @ inv_T(o.T_robot_tag), T_tag @ inv_T(o.T_robot_tag_alt)]  # type: ignore[arg-type]
        return min(poses, key=lambda T: rotation_angle(T_last[:3, :3].T @ T[:3, :3]))

    def _resolve(
        self, ambiguous: list[Observation], T_world_robot: np.ndarray, estimate: Callable[[int], np.ndarray]
    ) -> list[Observation]:
        """Each ambiguous observation of a tag in the map as the solution nearer the pose its
        tag and this robot pose predict, unless the two are within ``ambiguity_min_deg`` of each
        other (then the best-fitting one); one of a tag not in the map yet is left out (it must
        not initialise the tag) and counted."""
        out = []
        min_angle = np.radians(self.cfg.backend.ambiguity_min_deg)
        for o in ambiguous:
            self.ambiguity["ambiguous"] += 1
            if o.tag_id not in self.tags_in_graph:
                self.deferred.setdefault(o.tag_id, []).append((o, T_world_robot))
                continue
            R_alt = o.T_robot_tag_alt[:3, :3]  # type: ignore[index]
            if rotation_angle(o.T_robot_tag[:3, :3].T @ R_alt) < min_angle:
                # two solutions this close: the prediction's own error could pick either, and
                # picking the one nearer the current estimate would feed that estimate's bias
                self.ambiguity["kept_best"] += 1
                out.append(o)
                continue
            T_pred = inv_T(T_world_robot) @ self._tag_estimate(o.tag_id, estimate)
            d_best = rotation_angle(T_pred[:3, :3].T @ o.T_robot_tag[:3, :3])
            d_alt = rotation_angle(T_pred[:3, :3].T @ R_alt)
            if d_alt < d_best:
                self.ambiguity["switched"] += 1
                out.append(o.flipped())
            else:
                self.ambiguity["kept_best"] += 1
                out.append(o)
        return out

    def _settle_deferred(
        self, tag_id: int, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, estimate: Callable[[int], np.ndarray]
    ) -> bool:
        """Ambiguous sightings of a tag that was not in the map when they came: once the tag is
        in it, each takes the solution nearer the tag's estimate; before that, once two of them
        agree on one solution each (the wrong ones of different views disagree: each mirrors the
        tag about its own line of sight), the tag is initialised from them. Their factors join
        the graph then. Returns whether the tag was added here."""
        views = self.deferred[tag_id]
        min_angle = np.radians(self.cfg.backend.ambiguity_min_deg)
        if tag_id in self.tags_in_graph:
            T_tag = self._tag_estimate(tag_id, estimate)
            flips = []
            for o, T_wr in views:
                T_pred = inv_T(T_wr) @ T_tag
                d_best = rotation_angle(T_pred[:3, :3].T @ o.T_robot_tag[:3, :3])
                d_alt = rotation_angle(T_pred[:3, :3].T @ o.T_robot_tag_alt[:3, :3])  # type: ignore[index]
                flips.append(d_alt < d_best)
            added = False
        else:
            if len(views) < 2:
                return False
            cands = [[T_wr @ o.T_robot_tag, T_wr @ o.T_robot_tag_alt] for o, T_wr in views]  # type: ignore[operator]
            scores = []
            for s0 in (0, 1):
                ref = cands[0][s0]
                picks = [min((0, 1), key=lambda j: rotation_angle(ref[:3, :3].T @ c[j][:3, :3])) for c in cands[1:]]
                spread = [rotation_angle(ref[:3, :3].T @ c[j][:3, :3]) for c, j in zip(cands[1:], picks)]
                scores.append((float(np.mean(spread)), [s0, *picks]))
            (good, picks), (bad, _) = sorted(scores, key=lambda x: x[0])
            if not (good < max(min_angle, 0.5 * bad)):
                return False  # the views do not tell the solutions apart yet
            flips = [bool(j) for j in picks]
            chosen = [o.flipped() if f else o for (o, _), f in zip(views, flips)]
            first = min(range(len(views)), key=lambda k: float(np.trace(chosen[k].covariance[3:, 3:])))
            T_tag = views[first][1] @ chosen[first].T_robot_tag
            values.insert(L(tag_id), pose3(T_tag))
            self.tags_in_graph.add(tag_id)
            self._T_new[tag_id] = T_tag
            added = True
        for (o, _), flip in zip(views, flips):
            o = o.flipped() if flip else o
            graph.add(gtsam.BetweenFactorPose3(X(o.frame), L(tag_id), pose3(o.T_robot_tag), self._obs_noise(o)))
            self.n_obs[tag_id] = self.n_obs.get(tag_id, 0) + 1
            self.ambiguity["switched" if flip else "kept_best"] += 1
            self.ambiguity["resolved_later"] = self.ambiguity.get("resolved_later", 0) + 1
        del self.deferred[tag_id]
        return added

    def _add_tag_prior(
        self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, tag_id: int, T: np.ndarray, s_rot: float, s_trans: float
    ) -> None:
        graph.add(gtsam.PriorFactorPose3(L(tag_id), pose3(T), noise_from_sigmas(s_rot, s_trans)))
        values.insert(L(tag_id), pose3(T))
        self.tags_in_graph.add(tag_id)
        self._T_new[tag_id] = T

    def _use_odometry(self, inp: FrameInput) -> bool:
        return (
            self.cfg.odometry.use
            and inp.T_odom_robot is not None
            and self._last_odom is not None
        )

    def estimates(
        self,
        values: gtsam.Values,
        graph_error: float | None,
        tag_covariance: Callable[[int], np.ndarray | None],
    ) -> Estimates:
        tags: dict[int, TagEstimate] = {}
        for tid in sorted(self.tags_in_graph):
            tags[tid] = TagEstimate(
                tag_id=tid,
                family=self.tagspec.family,
                size=self.tagspec.size_of(tid),
                T_world_tag=values.atPose3(L(tid)).matrix(),
                covariance=tag_covariance(tid),
                observations=self.n_obs.get(tid, 0),
            )
        traj = {f: values.atPose3(X(f)).matrix() for f in self.frames_in_graph}
        left = sum(len(v) for v in self.deferred.values())
        if left:
            self.ambiguity["unresolved"] += left
            self._count("ambiguous_unresolved", left)
            self.deferred.clear()
        single = sorted(t for t, n in self.n_obs.items() if n == 1)
        if single:
            log.warning(
                "tag(s) %s seen in one frame only: their poses rest on a single observation",
                ", ".join(map(str, single)),
            )
        return Estimates(
            tags=tags,
            T_world_robot=traj,
            graph_error=graph_error,
            rejected=dict(self.rejected),
            left_out_tags=sorted(self.seen - self.tags_in_graph),
            anchor_tag=self.anchor_tag,
            ambiguity=dict(self.ambiguity),
        )


def safe_marginal(fn: Callable[[int], np.ndarray], key: int, what: str) -> np.ndarray | None:
    """A marginal covariance, or None with a warning when GTSAM cannot compute it."""
    try:
        return np.asarray(fn(key))
    except RuntimeError as exc:
        log.warning("no marginal covariance for %s: %s", what, explain_gtsam_error(exc))
        return None
