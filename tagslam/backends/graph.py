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
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from tagslam.backends.base import FrameInput, anchor_pose, pick_anchor
from tagslam.backends.gate import (
    Consensus,
    Hypothesis,
    Sighting,
    consensus,
    decides,
    placing_sightings,
    robot_from_tag,
    sighting_of,
)
from tagslam.core.config import BackendConfig, Config, OdometryConfig
from tagslam.core.errors import GraphError
from tagslam.core.geometry import adjoint, inv_T, rotation_angle, se3_log, sigmas_rot_trans
from tagslam.core.records import Estimates, Observation, TagEstimate, TagSpec

log = logging.getLogger(__name__)

PROBATION_MAX = 20  # sightings of a tag not in the map kept while they disagree
NEAR_M = 1.0  # a tag first placed this close may be where a new sighting is (drift since included)
ANCHOR_WINDOW = 5  # frames with tags an anchor waits for a tag seen twice
TURN_MIN_OBS = 6  # observations a tag needs before its orientation is reconsidered at the end
ROBOT_COVARIANCES = 100  # frames whose robot-pose marginal the result carries
SUSPECT_MIN = 3  # gate-rejected sightings that must agree to call a tag moved or duplicated
SUSPECT_RADIUS_M = 0.1
SUSPECT_DUPLICATE_M = 2.0  # a tag this far from its map place is another tag with the same id


def sample_frames(by_frame: dict[int, Any] | list[int], n: int = ROBOT_COVARIANCES) -> Any:
    """At most ``n`` of the frames, spread evenly over the run (a dict stays a dict)."""
    frames = sorted(by_frame)
    keep = frames[:: max(1, -(-len(frames) // n))]
    return {f: by_frame[f] for f in keep} if isinstance(by_frame, dict) else keep


def X(frame: int) -> int:
    return gtsam.symbol("x", frame)


def L(tag_id: int) -> int:
    return gtsam.symbol("l", tag_id)


def pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(np.asarray(T, dtype=np.float64))


def noise_from_sigmas(
    sigma_rot_rad: np.ndarray | float, sigma_trans_m: np.ndarray | float
) -> gtsam.noiseModel.Base:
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


# Kernels whose weight falls to zero past their threshold. Such a kernel cannot be used while the
# graph is built: a factor is linearised where its frame or tag was first placed, and a
# whitened residual that is large there (tiny pose covariances make it so) gets no weight, so a
# tag whose factors all start out large is left unconstrained (seen: the clean corridor fails
# with Tukey at c = 4.685 and at c = 20). The incremental pass uses Huber instead, and the final
# Levenberg-Marquardt solve, which starts from that converged estimate, the kernel asked for.
REDESCENDING = ("tukey",)


def building_kernel(kernel: str, param: float) -> tuple[str, float]:
    """The kernel and parameter to build the graph with (see :data:`REDESCENDING`)."""
    return ("huber", 1.345) if kernel in REDESCENDING else (kernel, param)


def with_final_kernels(
    graph: gtsam.NonlinearFactorGraph, b: BackendConfig
) -> gtsam.NonlinearFactorGraph:
    """``graph`` with the observation and odometry factors re-wrapped in the kernels asked for,
    where those are redescending (built with Huber, see :data:`REDESCENDING`); else ``graph``."""
    obs_k, odo_k = b.robust_kernel in REDESCENDING, b.odometry_kernel in REDESCENDING
    if not (obs_k or odo_k):
        return graph
    out = gtsam.NonlinearFactorGraph()
    for i in range(graph.size()):
        f = graph.at(i)
        if f is None:
            continue
        if isinstance(f, gtsam.BetweenFactorPose3):
            is_obs = observation_factor_keys(f) is not None
            kernel, param = (
                (b.robust_kernel, b.robust_param)
                if is_obs
                else (b.odometry_kernel, b.odometry_kernel_param)
            )
            if kernel in REDESCENDING:
                noise = f.noiseModel()
                base = noise.noise() if isinstance(noise, gtsam.noiseModel.Robust) else noise
                k1, k2 = f.keys()
                out.add(gtsam.BetweenFactorPose3(k1, k2, f.measured(), robust(base, kernel, param)))
                continue
        out.add(f)
    return out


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
        return noise_from_sigmas(
            np.array([rp, rp, s_rot]), np.array([s_trans, s_lat, cfg.planar_sigma_z])
        )
    return noise_from_sigmas(s_rot, np.array([s_trans, s_lat, s_lat]))


def covariance_of(noise: gtsam.noiseModel.Base) -> np.ndarray:
    """The covariance of a Gaussian or diagonal noise model."""
    return np.asarray(noise.covariance())


def observation_factor_keys(f: object) -> tuple[int, int] | None:
    """(x key, l key) of a ``BetweenFactorPose3`` between a robot pose and a tag, else None."""
    if not isinstance(f, gtsam.BetweenFactorPose3):
        return None
    k1, k2 = f.keys()
    c1, c2 = chr(gtsam.Symbol(k1).chr()), chr(gtsam.Symbol(k2).chr())
    if (c1, c2) == ("x", "l"):
        return k1, k2
    if (c1, c2) == ("l", "x"):
        return k2, k1
    return None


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


@dataclass
class Suspect:
    """A tag of the map whose rejected sightings agree on another place: moved, or one id on two
    physical tags (``kind``), with both places and the frame the other place was first seen."""

    tag_id: int
    kind: str  # moved | duplicate_id
    frame: int
    map_position: np.ndarray
    other_position: np.ndarray
    sightings: int


class GraphBuilder:
    """Turns frames into factors. ``estimate(key)`` gives the current estimate of a variable;
    ``marginal(key)``, if given, its marginal covariance (the gate's map uncertainty)."""

    def __init__(
        self, cfg: Config, tags: TagSpec, marginal: Callable[[int], np.ndarray] | None = None
    ) -> None:
        self.cfg = cfg
        self.tagspec = tags
        self.marginal = marginal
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
        self._C_last: np.ndarray | None = (
            None  # robot covariance the last live frame was placed with
        )
        self.ambiguity = {
            "ambiguous": 0,
            "kept_best": 0,
            "switched": 0,
            "unresolved": 0,
            "resolved_later": 0,
        }
        self.gate = {
            "checked": 0,
            "rejected": 0,
            "odometry_rejected": 0,
            "frames_all_rejected": 0,
            "frames_inconsistent": 0,
            "new_tags_confirmed": 0,
            "first_sightings_rejected": 0,
        }
        # sightings of tags not in the map yet: (observation, its candidate tag poses)
        self.probation: dict[int, list[tuple[Observation, Sighting]]] = {}
        self._tag_cov: dict[
            int, tuple[int, np.ndarray]
        ] = {}  # tag -> (frames placed when computed, cov)
        self._C_tag_init: dict[
            int, np.ndarray
        ] = {}  # a tag's covariance carried from where it was placed
        self._gate_rejects: dict[
            int, list[tuple[int, np.ndarray]]
        ] = {}  # tag -> (frame, implied T_world_tag)
        self._rejected_obs: list[
            tuple[Observation, str]
        ] = []  # observations of map tags rejected, and why
        self._accepted_frames: dict[int, list[int]] = {}
        self._recent_ids: list[set[int]] = []  # tag ids of the last frames before the anchor
        self._p_init: dict[int, np.ndarray] = {}  # where each tag of the map was first placed
        self._p_init_arrays: tuple[list[int], np.ndarray, np.ndarray] | None = (
            None  # its ids, positions, sizes
        )
        self.used_observations: list[Observation] = []  # as they entered the graph (flipped if so)
        b = cfg.backend
        self._gate_on = b.gate_chi2 > 0
        self._chi2 = b.gate_chi2 if self._gate_on else float("inf")
        self._floor = np.diag([b.gate_min_sigma_rot**2] * 3 + [b.gate_min_sigma_trans**2] * 3)
        # two solutions of a sighting fit alike when the excess of the other is within the
        # corner noise (px^2 over the 4 corners; that sum's spread is 4 sigma^2)
        self._misfit_tol = cfg.observation.pixel_sigma**2

    def _count(self, reason: str, n: int = 1) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + n

    def _obs_noise(self, o: Observation) -> gtsam.noiseModel.Base:
        b = self.cfg.backend
        return robust(
            noise_from_covariance(o.covariance), *building_kernel(b.robust_kernel, b.robust_param)
        )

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

    # --- the map's uncertainty, as the gate sees it ---------------------------------------------

    def _tag_covariance(self, tag_id: int) -> np.ndarray:
        """A tag's marginal covariance (refreshed every ``marginal_refresh_frames``), its prior's
        for a known tag, or what was carried to it when it was placed; never below the floor."""
        if tag_id == self.anchor_tag and tag_id not in self._known:
            return self._floor
        if tag_id in self._known:
            s_rot, s_trans = self._known_sigmas[tag_id]
            return np.diag([s_rot**2] * 3 + [s_trans**2] * 3) + self._floor
        n = len(self.frames_in_graph)
        cached = self._tag_cov.get(tag_id)
        if cached is not None and n - cached[0] < self.cfg.backend.marginal_refresh_frames:
            return cached[1]
        C = None
        if self.marginal is not None and tag_id not in self._T_new:
            try:
                C = np.asarray(self.marginal(L(tag_id)))
            except RuntimeError:
                C = None
        if C is None:
            C = self._C_tag_init.get(tag_id, np.zeros((6, 6)))
        C = C + self._floor
        self._tag_cov[tag_id] = (n, C)
        return C

    def _tag_estimate(self, tag_id: int, estimate: Callable[[int], np.ndarray]) -> np.ndarray:
        return self._T_new[tag_id] if tag_id in self._T_new else estimate(L(tag_id))

    def _robot_hypotheses(
        self, o: Observation, estimate: Callable[[int], np.ndarray], index: int, both: bool
    ) -> list[Hypothesis]:
        """The robot pose ``o``'s measured solution implies (and with ``both`` its other one's)."""
        T_tag, C_tag = self._tag_estimate(o.tag_id, estimate), self._tag_covariance(o.tag_id)
        out = [
            Hypothesis(
                *robot_from_tag(T_tag, C_tag, o.T_robot_tag, o.covariance), o.tag_id, index, 0
            )
        ]
        if both:
            out.append(
                Hypothesis(
                    *robot_from_tag(T_tag, C_tag, o.T_robot_tag_alt, o.covariance_alt),
                    o.tag_id,
                    index,
                    1,
                )
            )  # type: ignore[arg-type]
        return out

    # --- one frame ------------------------------------------------------------------------------

    def _frame_factors(
        self, inp: FrameInput, estimate: Callable[[int], np.ndarray], odometry: bool
    ) -> FrameFactors:
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        obs = inp.observations
        for o in obs:
            self.seen.add(o.tag_id)
        self._T_new = {}
        new_tags = self._place_priors(inp, graph, values)
        if new_tags is None:
            self._count("before_anchor", len(obs))
            return FrameFactors(graph, values, None, status="before_anchor")

        in_map = [o for o in obs if o.tag_id in self.tags_in_graph]
        hyps = []
        for i, o in enumerate(in_map):
            hyps += self._robot_hypotheses(
                o, estimate, i, o.covariance_alt is not None and (o.ambiguous or self._gate_on)
            )
        odo_link, odo_noise = None, None
        if odometry and self._use_odometry(inp) and self._last_frame is not None:
            odo_link = inv_T(self._last_odom) @ inp.T_odom_robot  # type: ignore[operator]
            odo_noise = odometry_noise(odo_link, self.cfg.odometry)
            C_odo = covariance_of(odo_noise)
            C_last = self._C_last if self._C_last is not None else np.zeros((6, 6))
            Ad = adjoint(inv_T(odo_link))
            hyps.append(
                Hypothesis(
                    estimate(X(self._last_frame)) @ odo_link, Ad @ C_last @ Ad.T + C_odo, None
                )
            )

        T_init, C_init, agree, inconsistent = self._place_robot(
            hyps, in_map, inp, estimate, odometry
        )
        if T_init is None:
            # Nothing of this frame enters the graph: neither may the tags it would have added
            # (a known tag seen only ambiguously, say); they join with the first frame placed.
            for t in new_tags:
                self.tags_in_graph.discard(t)
                self._placed_at(t, None)
                self._T_new.pop(t, None)
            if self.anchor_tag in new_tags:
                self.anchor_tag = None
            status = "inconsistent" if inconsistent else "not_connected"
            if inconsistent:
                self.gate["frames_inconsistent"] += 1
            self._count(status, len(obs))
            return FrameFactors(graph, values, None, status=status)
        if odo_link is not None and agree is not None and not agree.odometry:
            odo_link = None  # the odometry step disagrees with the tags: a slip
            self.gate["odometry_rejected"] += 1
            self._count("odometry_step_rejected")
        kept = self._gate_observations(in_map, agree, T_init, inp.frame)
        kept, T_init = self._drop_misread_ids(kept, hyps, agree, T_init, estimate)
        if in_map and not kept:
            self.gate["frames_all_rejected"] += 1

        values.insert(X(inp.frame), pose3(T_init))
        if odo_link is not None:
            b = self.cfg.backend
            noise = robust(odo_noise, *building_kernel(b.odometry_kernel, b.odometry_kernel_param))
            graph.add(
                gtsam.BetweenFactorPose3(X(self._last_frame), X(inp.frame), pose3(odo_link), noise)
            )
        for o in kept:
            self._add_observation(graph, o)
        new = [o for o in obs if o.tag_id not in self.tags_in_graph]
        new_tags += self._sight_new_tags(new, T_init, C_init, inp.frame, graph, values, estimate)

        self.frames_in_graph.append(inp.frame)
        if odometry:  # a live frame, not a revisited one
            self._last_placed = (inp.frame, inp.stamp)
            self._C_last = C_init
        if odometry and inp.T_odom_robot is not None:  # the last frame odometry can link to
            self._last_frame = inp.frame
            self._last_odom = inp.T_odom_robot
        status = "ok" if obs else "odometry_only"
        return FrameFactors(graph, values, T_init, new_tags=new_tags, status=status)

    def _place_priors(
        self, inp: FrameInput, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values
    ) -> list[int] | None:
        """The anchor (first frame with a clear tag) or known tags seen for the first time, with
        their priors; None while nothing fixes the map frame."""
        obs = inp.observations
        new_tags: list[int] = []
        if self.anchor_tag is None and not self._known:
            # the anchor fixes the map frame for good: it must be a tag seen in an earlier frame
            # too (a misread id is one frame's), unless nothing repeats in ANCHOR_WINDOW frames
            clear = [o for o in obs if not o.ambiguous]  # an ambiguous pose cannot fix the frame
            before = set().union(*self._recent_ids)
            confirmed = [o for o in clear if o.tag_id in before]
            if (
                self._gate_on
                and self.cfg.backend.new_tag_sightings > 1
                and len(self._recent_ids) < ANCHOR_WINDOW
            ):
                clear = confirmed
            anchor = pick_anchor(tuple(clear), self.cfg.anchor.tag_id, best_constrained=True)
            if anchor is None:
                if obs:
                    self._recent_ids = ([*self._recent_ids, {o.tag_id for o in obs}])[
                        -ANCHOR_WINDOW:
                    ]
                return None
            self.anchor_tag = anchor.tag_id
            a = self.cfg.anchor
            self._add_tag_prior(
                graph,
                values,
                anchor.tag_id,
                anchor_pose(self.cfg, anchor.tag_id),
                a.sigma_rot,
                a.sigma_trans,
                "none",
            )
            new_tags.append(anchor.tag_id)
            log.info("map anchored at tag %d (frame %d)", anchor.tag_id, inp.frame)
        for o in obs:  # known tags seen for the first time: their prior places them
            if o.tag_id in self._known and o.tag_id not in self.tags_in_graph:
                b = self.cfg.backend
                self._add_tag_prior(
                    graph,
                    values,
                    o.tag_id,
                    self._known[o.tag_id],
                    *self._known_sigmas[o.tag_id],
                    b.prior_kernel,
                )
                new_tags.append(o.tag_id)
                if self.anchor_tag is None:
                    self.anchor_tag = o.tag_id
                    log.info("first known tag %d seen (frame %d)", o.tag_id, inp.frame)
        if not self.tags_in_graph:
            return None
        return new_tags

    def _place_robot(
        self,
        hyps: list[Hypothesis],
        in_map: list[Observation],
        inp: FrameInput,
        estimate: Callable[[int], np.ndarray],
        odometry: bool,
    ) -> tuple[np.ndarray | None, np.ndarray, Consensus | None, bool]:
        """The frame's initial robot pose and covariance from the consensus of its hypotheses,
        the consensus (None: everything of the frame agrees, as placed by continuity), and
        whether the sources disagreed beyond telling."""
        b = self.cfg.backend
        flagged = [o for o in in_map if o.ambiguous]
        if hyps:
            c = consensus(
                hyps, self._chi2, b.gate_max_slip_m, b.gate_max_slip_deg, prefer_best=not flagged
            )
            if c is not None:
                return hyps[c.best].T_world_robot, hyps[c.best].covariance, c, False
            if not flagged:
                return None, np.zeros((6, 6)), None, True
        if (
            flagged and odometry and len(flagged) == len(in_map)
        ):  # live frames only: a revisited one is not next to the last
            h = self._pose_by_continuity(flagged, inp.stamp, estimate)
            if h is not None:
                return (
                    h.T_world_robot,
                    h.covariance,
                    Consensus(-1, {h.index: h.solution}, False, False),
                    False,
                )
        return None, np.zeros((6, 6)), None, False

    def _pose_by_continuity(
        self, ambiguous: list[Observation], stamp: float, estimate: Callable[[int], np.ndarray]
    ) -> Hypothesis | None:
        """The robot pose one of the two solutions of an ambiguous known tag gives, whichever
        turns the robot less from the last placed frame (within ``ambiguity_continuity_s``)."""
        if (
            self._last_placed is None
            or not 0.0 <= stamp - self._last_placed[1] <= self.cfg.backend.ambiguity_continuity_s
        ):
            return None
        o = min(ambiguous, key=lambda o: float(np.trace(o.covariance[3:, 3:])))
        i = ambiguous.index(o)
        T_last = estimate(X(self._last_placed[0]))
        hs = self._robot_hypotheses(o, estimate, i, both=True)
        return min(hs, key=lambda h: rotation_angle(T_last[:3, :3].T @ h.T_world_robot[:3, :3]))

    def _gate_observations(
        self, in_map: list[Observation], agree: Consensus | None, T_init: np.ndarray, frame: int
    ) -> list[tuple[int, Observation]]:
        """The observations of map tags that agree with the frame's robot pose, each as the
        solution that agrees (the other IPPE solution if that one does: counted as switched),
        with its index in ``in_map``. The others are rejected (``gate_chi2``) and remembered, to
        tell a moved tag."""
        kept = []
        for i, o in enumerate(in_map):
            self.gate["checked"] += 1
            self.ambiguity["ambiguous"] += int(o.ambiguous)
            sol = agree.solutions.get(i) if agree is not None else None
            if sol is not None:
                if sol == 1:
                    self.ambiguity["switched"] += 1
                    o = o.flipped()
                elif o.ambiguous:
                    self.ambiguity["kept_best"] += 1
                kept.append((i, o))
                self._accepted_frames.setdefault(o.tag_id, []).append(frame)
                continue
            if o.ambiguous:
                self.ambiguity["unresolved"] += 1
                self._count("ambiguous_unresolved")
                self._rejected_obs.append((o, "ambiguous_unresolved"))
                continue
            self.gate["rejected"] += 1
            self._count("gate_chi2")
            self._gate_rejects.setdefault(o.tag_id, []).append((frame, T_init @ o.T_robot_tag))
            self._rejected_obs.append((o, "gate_chi2"))
            log.debug(
                "frame %d, tag %d: observation rejected by the chi-square gate", frame, o.tag_id
            )
        return kept

    def _drop_misread_ids(
        self,
        kept: list[tuple[int, Observation]],
        hyps: list[Hypothesis],
        agree: Consensus | None,
        T_init: np.ndarray,
        estimate: Callable[[int], np.ndarray],
    ) -> tuple[list[Observation], np.ndarray]:
        """``kept`` (``(index in the frame, observation)``) without the observations that are
        another map tag misread: placed from the frame's best-constrained *other* agreeing
        source, the quad is where a different tag of the map is (within half a tag) and a tag or
        more from its own id's place. The gate alone misses these where the map has drifted: the
        tags' marginals then span decimetres, though neighbours are known to centimetres
        relative to each other (seen: a neighbour's quad read as tag 4 passing the gate 65 cm
        before a loop closed, 670 px off after). Returns the observations kept and the robot
        pose (re-placed if it came from one dropped)."""
        if agree is None or not kept or not self._gate_on:
            return [o for _, o in kept], T_init
        members = [
            j
            for j, h in enumerate(hyps)
            if (h.tag_id is None and agree.odometry)
            or (h.tag_id is not None and agree.solutions.get(h.index) == h.solution)
        ]

        def best_of(js: list[int]) -> int:
            return min(js, key=lambda j: float(np.trace(hyps[j].covariance[3:, 3:])))

        out, dropped = [], set()
        for i, o in kept:
            others = [j for j in members if hyps[j].tag_id is None or hyps[j].index != i]
            if others:
                T_world_robot = hyps[best_of(others)].T_world_robot
                p = (T_world_robot @ o.T_robot_tag)[:3, 3]
                other = self._tag_at(p, o.tag_size, estimate, _camera_in_world(T_world_robot, o))
                own = float(np.linalg.norm(self._tag_estimate(o.tag_id, estimate)[:3, 3] - p))
                if (
                    other is not None
                    and other != o.tag_id
                    and own > max(o.tag_size, self.tagspec.size_of(o.tag_id))
                ):
                    self._count("same_place_as_other_tag")
                    self.gate["rejected"] += 1
                    dropped.add(i)
                    log.debug(
                        "frame %d: tag %d seen where tag %d is: a misread id, rejected",
                        o.frame,
                        o.tag_id,
                        other,
                    )
                    continue
            out.append(o)
        if (
            dropped
            and 0 <= agree.best < len(hyps)
            and hyps[agree.best].tag_id is not None
            and hyps[agree.best].index in dropped
        ):
            rest = [j for j in members if hyps[j].tag_id is None or hyps[j].index not in dropped]
            if rest:
                T_init = hyps[best_of(rest)].T_world_robot
        return out, T_init

    def _add_observation(self, graph: gtsam.NonlinearFactorGraph, o: Observation) -> None:
        self.used_observations.append(o)
        graph.add(
            gtsam.BetweenFactorPose3(
                X(o.frame), L(o.tag_id), pose3(o.T_robot_tag), self._obs_noise(o)
            )
        )
        self.n_obs[o.tag_id] = self.n_obs.get(o.tag_id, 0) + 1

    # --- tags not in the map yet ----------------------------------------------------------------

    def _sight_new_tags(
        self,
        new: list[Observation],
        T_init: np.ndarray,
        C_init: np.ndarray,
        frame: int,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        estimate: Callable[[int], np.ndarray],
    ) -> list[int]:
        """Sightings of tags not in the map: each is kept on probation until
        ``new_tag_sightings`` of them from different frames agree on the tag's pose (two for an
        ambiguous one, whose wrong solutions of different views disagree); then the tag joins
        the map from the agreeing ones, and the others are rejected. Returns the tags added."""
        added = []
        need = self.cfg.backend.new_tag_sightings
        for o in new:
            # both IPPE solutions, as the gate of map tags does: a far view's best one can be the
            # mirror (seen: a clean first sighting 97 degrees off, 0.70 px against 0.90)
            sighting = sighting_of(o, frame, T_init, C_init, both=o.ambiguous or self._gate_on)
            other = (
                self._tag_at(
                    sighting.candidates[0][0][:3, 3],
                    o.tag_size,
                    estimate,
                    _camera_in_world(T_init, o),
                )
                if self._gate_on
                else None
            )
            if other is not None:  # where a tag of the map is: a wrong id
                self._count("same_place_as_other_tag")
                self.gate["first_sightings_rejected"] += 1
                log.debug("frame %d: tag %d seen where tag %d is: rejected", frame, o.tag_id, other)
                continue
            self.ambiguity["ambiguous"] += int(o.ambiguous)
            self.probation.setdefault(o.tag_id, []).append((o, sighting))
        for tid in sorted({o.tag_id for o in new} & set(self.probation)):
            entries = self.probation[tid]
            sightings = [s for _, s in entries]
            if need == 1 and not any(s.ambiguous for s in sightings):
                members = [(len(entries) - 1, 0)]
            else:
                members = placing_sightings(sightings, self._chi2, need, self._misfit_tol)
                if members is None:
                    if len(entries) > PROBATION_MAX:
                        self._count("first_sighting_rejected", len(entries) - PROBATION_MAX)
                        self.gate["first_sightings_rejected"] += len(entries) - PROBATION_MAX
                        del entries[: len(entries) - PROBATION_MAX]
                    continue
            # placed from a sighting by its best-fitting solution (or a flagged one): those decide
            ref, sol = next(
                ((k, b) for k, b in members if decides(sightings[k], b, self._misfit_tol)),
                members[0],
            )
            T_tag, C_tag = sightings[ref].candidates[sol]
            values.insert(L(tid), pose3(T_tag))
            self.tags_in_graph.add(tid)
            self._placed_at(tid, T_tag[:3, 3])
            self._T_new[tid] = T_tag
            self._C_tag_init[tid] = C_tag
            added.append(tid)
            if len(entries) > 1 or need > 1:
                self.gate["new_tags_confirmed"] += 1
            chosen = dict(members)
            for k, (o, s) in enumerate(entries):
                if k not in chosen or not decides(s, chosen[k], self._misfit_tol):
                    # disagreeing, or agreeing only by the solution that fits its corners worse (a
                    # misread id can, seen: a loop tag then pulled 27 m off): held back, to be
                    # taken back at the end if the final map agrees with it (readmitted)
                    self._count("first_sighting_rejected")
                    self.gate["first_sightings_rejected"] += 1
                    self._rejected_obs.append((o, "first_sighting_rejected"))
                    continue
                if chosen[k]:
                    self.ambiguity["switched"] += 1
                elif s.ambiguous:
                    self.ambiguity["kept_best"] += 1
                self.ambiguity["resolved_later"] += int(s.ambiguous)
                self._add_observation(graph, o.flipped() if chosen[k] else o)
                self._accepted_frames.setdefault(tid, []).append(s.frame)
            del self.probation[tid]
        return added

    def _placed_at(self, tag_id: int, p_world: np.ndarray | None) -> None:
        """Remember where a tag was first placed (None: forget it, its frame was not placed)."""
        if p_world is None:
            self._p_init.pop(tag_id, None)
        else:
            self._p_init[tag_id] = np.array(p_world, dtype=float)
        self._p_init_arrays = None

    def _tag_at(
        self,
        p_world: np.ndarray,
        size: float,
        estimate: Callable[[int], np.ndarray],
        camera: np.ndarray | None = None,
    ) -> int | None:
        """A tag of the map whose centre is within half a tag of ``p_world``, if any (the
        candidates are those first placed within a metre, then checked at their estimates).

        ``p_world`` is where a quad read as a tag of edge ``size`` puts it; with ``camera`` (the
        camera's position, world) it is scaled along the line of sight to each candidate's own
        size first: a misread quad of a bigger tag is solved that much closer (seen: a 0.24 m tag
        read as a 0.20 m one, 41 cm short, which then placed a tag 4.5 m from where it is)."""
        if not self._p_init:
            return None
        if self._p_init_arrays is None:  # rebuilt only when a tag is placed or taken back
            ids_ = list(self._p_init)
            self._p_init_arrays = (
                ids_,
                np.array([self._p_init[t] for t in ids_]),
                np.array([self.tagspec.size_of(t) for t in ids_]),
            )
        ids, P, sizes = self._p_init_arrays
        if camera is None or not size > 0:
            Q = np.broadcast_to(p_world, P.shape)
        else:
            Q = camera + (p_world - camera) * (sizes / size)[:, None]
        for k in np.flatnonzero(np.linalg.norm(P - Q, axis=1) < NEAR_M):
            tid = ids[k]
            if np.linalg.norm(self._tag_estimate(tid, estimate)[:3, 3] - Q[k]) < 0.5 * max(
                size, sizes[k]
            ):
                return tid
        return None

    def flush(self, estimate: Callable[[int], np.ndarray]) -> FrameFactors | None:
        """At the end of the run: the tags still on probation whose sightings never disagreed
        (seen from one placed frame only: photos of a table, say) join the map from their
        best-constrained sighting, unless a tag of the map is where it puts them; ambiguous or
        disagreeing ones stay out, and so does every one of a run with odometry. The caller then
        revisits the kept frames they place, and flushes again."""
        if self._last_odom is not None:
            # a robot with odometry films each tag from many frames: one seen from a single frame
            # is far likelier a misread id than a tag (measured: the simulator's wrong ids)
            return None
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        self._T_new = {}
        added = []
        for tid in sorted(self.probation):
            entries = self.probation[tid]
            if any(s.ambiguous for _, s in entries) or len({s.frame for _, s in entries}) > 1:
                continue
            o, s = min(entries, key=lambda e: float(np.trace(e[1].candidates[0][1][3:, 3:])))
            T_tag, C_tag = s.candidates[0]
            T_world_robot = estimate(X(s.frame))  # the frame as it is now, as the map is
            p = (T_world_robot @ o.T_robot_tag)[:3, 3]
            other = (
                self._tag_at(p, o.tag_size, estimate, _camera_in_world(T_world_robot, o))
                if self._gate_on
                else None
            )
            if other is not None:  # where a tag of the map is now: a wrong id
                self._count("same_place_as_other_tag", len(entries))
                self.gate["first_sightings_rejected"] += len(entries)
                del self.probation[tid]
                continue
            values.insert(L(tid), pose3(T_tag))
            self.tags_in_graph.add(tid)
            self._placed_at(tid, T_tag[:3, 3])
            self._T_new[tid] = T_tag
            self._C_tag_init[tid] = C_tag
            for o, s in entries:
                self._add_observation(graph, o)
                self._accepted_frames.setdefault(tid, []).append(s.frame)
            del self.probation[tid]
            added.append(tid)
        if not added:
            return None
        log.info(
            "tag(s) %s seen from one frame only: placed from it at the end",
            ", ".join(map(str, added)),
        )
        return FrameFactors(graph, values, np.eye(4), new_tags=added, status="flushed")

    def _add_tag_prior(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        tag_id: int,
        T: np.ndarray,
        s_rot: float,
        s_trans: float,
        kernel: str,
    ) -> None:
        noise = robust(
            noise_from_sigmas(s_rot, s_trans), kernel, self.cfg.backend.prior_kernel_param
        )
        graph.add(gtsam.PriorFactorPose3(L(tag_id), pose3(T), noise))
        values.insert(L(tag_id), pose3(T))
        self.tags_in_graph.add(tag_id)
        self._placed_at(tag_id, np.asarray(T)[:3, 3])
        self._T_new[tag_id] = T

    def _use_odometry(self, inp: FrameInput) -> bool:
        return (
            self.cfg.odometry.use and inp.T_odom_robot is not None and self._last_odom is not None
        )

    # --- the end --------------------------------------------------------------------------------

    def corner_observations(self) -> list[Observation]:
        """The observations in the graph whose corners the corner refinement may use: all but
        those that took their other IPPE solution and fit it worse than 2 ``pixel_sigma`` RMS (or
        twice the median fit, if that is larger)
        (corners that fit a pose the frame disagreed with better than the one it agreed with: a
        flipped or misread quad); their pose factor stays."""
        errors = [o.reprojection_error_px for o in self.used_observations]
        sigma = max(self.cfg.observation.pixel_sigma, float(np.median(errors)) if errors else 0.0)
        return [
            o
            for o in self.used_observations
            if not (
                o.reprojection_error_px > o.reprojection_error_alt_px
                and o.reprojection_error_px > 2.0 * sigma
            )
        ]

    def turned_over(
        self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values
    ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, list[int]]:
        """``graph`` with the tags whose observations mostly took their *other* IPPE solution
        turned over: their observation factors rebuilt from the best-fitting solutions and their
        poses re-initialised from them. Such a tag entered the map from sightings that were all
        flipped the same way (nearby views flip alike), and the gate then kept choosing the
        solutions that agree with it (seen: a room tag 47 degrees off, 42 observations). Returns
        the new graph and values and the tags turned over (none: ``graph`` and ``values``)."""
        by_tag: dict[int, list[Observation]] = {}
        for o in self.used_observations:
            by_tag.setdefault(o.tag_id, []).append(o)
        turn = []
        for tid, obs in sorted(by_tag.items()):
            switched = sum(1 for o in obs if o.reprojection_error_px > o.reprojection_error_alt_px)
            if (
                len(obs) >= TURN_MIN_OBS
                and switched > 0.5 * len(obs)
                and tid != self.anchor_tag
                and tid not in self._known
                and all(o.T_cam_tag_alt is not None and o.covariance_alt is not None for o in obs)
            ):
                turn.append(tid)
        if not turn:
            return graph, values, []
        keys = {L(t) for t in turn}
        out = gtsam.NonlinearFactorGraph()
        for i in range(graph.size()):
            f = graph.at(i)
            if f is None:
                continue
            xl = observation_factor_keys(f)
            if xl is not None and xl[1] in keys:
                continue
            out.add(f)
        new_values = gtsam.Values(values)
        for tid in turn:
            obs = [
                o.flipped() if o.reprojection_error_px > o.reprojection_error_alt_px else o
                for o in by_tag[tid]
            ]
            for o in obs:
                out.add(
                    gtsam.BetweenFactorPose3(
                        X(o.frame), L(tid), pose3(o.T_robot_tag), self._obs_noise(o)
                    )
                )
            best = min(obs, key=lambda o: float(np.trace(o.covariance[3:, 3:])))
            T = values.atPose3(X(best.frame)).matrix() @ best.T_robot_tag
            new_values.update(L(tid), pose3(T))
            self.ambiguity["tags_turned_over"] = self.ambiguity.get("tags_turned_over", 0) + 1
        log.info(
            "tag(s) %s turned over: most of their observations fit the other IPPE solution",
            ", ".join(map(str, turn)),
        )
        return out, new_values, turn

    def readmitted(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> int:
        """Observations rejected as they came (``gate_chi2``, ``ambiguous_unresolved``,
        ``first_sighting_rejected``) that agree with the estimate ``values`` of the whole run,
        added to ``graph``; returns how many.

        The gate judges each observation against the map of that moment. A tag that entered the
        map wrong (its first views flipped alike) and was corrected later (:meth:`turned_over`,
        the sightings that followed) had its good observations rejected meanwhile: seen, 40 of a
        corridor tag's 65, weakening the chain of tags there. Each is taken back, as the solution
        that agrees, when its factor's squared Mahalanobis residual at ``values`` is below the
        gate's threshold under the observation's covariance alone (the estimate's own
        uncertainty left out: stricter than the live gate). A moved tag's or a second tag's
        sightings disagree with the map place and stay out.
        """
        if not self._gate_on or not self._rejected_obs:
            return 0
        keep: list[tuple[Observation, str]] = []
        back: list[tuple[Observation, str]] = []
        for o, reason in self._rejected_obs:
            if not (values.exists(X(o.frame)) and values.exists(L(o.tag_id))):
                keep.append((o, reason))
                continue
            T_robot_tag = (
                inv_T(values.atPose3(X(o.frame)).matrix()) @ values.atPose3(L(o.tag_id)).matrix()
            )
            sols = [(o, o.covariance)]
            if o.T_robot_tag_alt is not None and o.covariance_alt is not None:
                sols.append((o.flipped(), o.covariance_alt))
            d2 = [_residual2(T_robot_tag, s.T_robot_tag, C + self._floor) for s, C in sols]
            k = int(np.argmin(d2))
            if d2[k] < self._chi2:
                back.append((sols[k][0], reason))
                if k == 1:
                    self.ambiguity["switched"] += 1
            else:
                keep.append((o, reason))
        if not back:
            return 0
        self._rejected_obs = keep
        gone = {(o.frame, o.tag_id) for o, _ in back}
        for tid in {t for _, t in gone}:
            self._gate_rejects[tid] = [
                (f, T) for f, T in self._gate_rejects.get(tid, []) if (f, tid) not in gone
            ]
        for o, reason in back:
            self._count(reason, -1)
            if reason == "gate_chi2":
                self.gate["rejected"] -= 1
            elif reason == "first_sighting_rejected":
                self.gate["first_sightings_rejected"] -= 1
            else:
                self.ambiguity["unresolved"] -= 1
            self._add_observation(graph, o)
            self._accepted_frames.setdefault(o.tag_id, []).append(o.frame)
        self.rejected = {k: v for k, v in self.rejected.items() if v}
        self.gate["readmitted"] = self.gate.get("readmitted", 0) + len(back)
        log.info(
            "%d observation(s) rejected as they came agree with the final estimate: taken back",
            len(back),
        )
        return len(back)

    def suspects(self, values: gtsam.Values) -> list[Suspect]:
        """Tags whose gate-rejected sightings agree with each other on a place away from the
        map's: ``moved`` when the map place is not seen again after it, else ``duplicate_id``."""
        out = []
        for tid, rej in sorted(self._gate_rejects.items()):
            if len(rej) < SUSPECT_MIN or not values.exists(L(tid)):
                continue
            p = np.array([T[:3, 3] for _, T in rej])
            near = np.linalg.norm(p[:, None] - p[None], axis=2) < SUSPECT_RADIUS_M
            k = int(np.argmax(near.sum(axis=1)))
            members = np.flatnonzero(near[k])
            if len(members) < SUSPECT_MIN:
                continue
            other = np.median(p[members], axis=0)
            here = values.atPose3(L(tid)).translation()
            if np.linalg.norm(other - here) < SUSPECT_RADIUS_M:
                continue
            first = min(rej[m][0] for m in members)
            later = sum(1 for f in self._accepted_frames.get(tid, []) if f > first)
            # seen again at its map place after: two tags; metres away: nobody carries a tag that
            # far (a one-way pass never comes back to tell)
            far = float(np.linalg.norm(other - here)) > SUSPECT_DUPLICATE_M
            kind = "duplicate_id" if later > 0.2 * len(members) or far else "moved"
            out.append(Suspect(tid, kind, first, np.asarray(here), other, len(members)))
            log.warning(
                "tag %d: %d sightings from frame %d on place it at (%.2f, %.2f, %.2f), %.2f m from its "
                "map place (%.2f, %.2f, %.2f): %s",
                tid,
                len(members),
                first,
                *other,
                float(np.linalg.norm(other - here)),
                *here,
                "one id on two tags, left out of the map"
                if kind == "duplicate_id"
                else "the tag moved; they were rejected",
            )
        return out

    def estimates(
        self,
        values: gtsam.Values,
        graph_error: float | None,
        marginal: Callable[[int, str], np.ndarray | None],
    ) -> Estimates:
        """The result; ``marginal(key, what)`` gives a variable's marginal covariance (None if
        there is none): every tag's, and the robot's at up to ``ROBOT_COVARIANCES`` frames spread
        over the run (for the robot-pose NEES; all of them would cost a marginal per frame)."""
        suspects = self.suspects(values)
        # one id on two physical tags: which is "the" tag nobody can tell, and a robot seeing the
        # id later cannot know which it sees; the id stays out of the map (both places reported)
        duplicated = {s.tag_id for s in suspects if s.kind == "duplicate_id"}
        tags: dict[int, TagEstimate] = {}
        for tid in sorted(self.tags_in_graph - duplicated):
            tags[tid] = TagEstimate(
                tag_id=tid,
                family=self.tagspec.family,
                size=self.tagspec.size_of(tid),
                T_world_tag=values.atPose3(L(tid)).matrix(),
                covariance=marginal(L(tid), f"tag {tid}"),
                observations=self.n_obs.get(tid, 0),
            )
        traj = {f: values.atPose3(X(f)).matrix() for f in self.frames_in_graph}
        robot_cov = {
            f: c
            for f in sample_frames(traj)
            if (c := marginal(X(f), f"the robot at frame {f}")) is not None
        }
        left = sum(len(v) for v in self.probation.values())
        unconfirmed = sorted(self.probation)
        if left:
            amb = sum(1 for v in self.probation.values() for _, s in v if s.ambiguous)
            self.ambiguity["unresolved"] += amb
            if amb:
                self._count("ambiguous_unresolved", amb)
            if left - amb:
                self._count("new_tag_unconfirmed", left - amb)
            self.probation.clear()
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
            left_out_tags=sorted((self.seen - self.tags_in_graph) | duplicated),
            anchor_tag=self.anchor_tag,
            ambiguity=dict(self.ambiguity),
            gate=dict(self.gate),
            unconfirmed_tags=unconfirmed,
            robot_covariances=robot_cov,
            suspects=[
                {
                    "tag": s.tag_id,
                    "kind": s.kind,
                    "frame": s.frame,
                    "sightings": s.sightings,
                    "map_position": [round(float(x), 4) for x in s.map_position],
                    "other_position": [round(float(x), 4) for x in s.other_position],
                }
                for s in suspects
            ],
        )


def _camera_in_world(T_world_robot: np.ndarray, o: Observation) -> np.ndarray:
    """Where the camera that made ``o`` was (world), from the robot pose."""
    return (T_world_robot @ o.T_robot_tag @ inv_T(o.T_cam_tag))[:3, 3]


def _residual2(T_robot_tag_est: np.ndarray, T_robot_tag_meas: np.ndarray, C: np.ndarray) -> float:
    """Squared Mahalanobis norm of a between factor's residual ``Log(M^-1 T_est)`` under ``C``."""
    e = se3_log(inv_T(T_robot_tag_meas) @ T_robot_tag_est)
    try:
        return float(e @ np.linalg.solve(C, e))
    except np.linalg.LinAlgError:
        return float("inf")


def safe_marginal(fn: Callable[[int], np.ndarray], key: int, what: str) -> np.ndarray | None:
    """A marginal covariance, or None with a warning when GTSAM cannot compute it."""
    try:
        return np.asarray(fn(key))
    except RuntimeError as exc:
        log.warning("no marginal covariance for %s: %s", what, explain_gtsam_error(exc))
        return None


# --- what a viewer may ask (tagslam.viz.viewer); read from the builder's state, changing nothing ----


def frame_decisions(
    builder: GraphBuilder, inp: FrameInput, ff: FrameFactors, n_used: int
) -> tuple[tuple[Observation, ...], tuple[tuple[Observation, str], ...]]:
    """The observations of ``inp`` that entered the graph (as they entered: flipped if so) and
    those that did not, with why: the frame's status when it was not placed; ``gate_chi2`` or
    ``ambiguous_unresolved`` for a tag of the map (as :meth:`GraphBuilder._gate_observations`
    decides); for a new tag, ``new_tag_pending`` (kept on probation: it may join later),
    ``first_sighting_rejected`` (the tag joined from other sightings) or
    ``same_place_as_other_tag``. ``n_used`` is ``len(builder.used_observations)`` before the
    frame."""
    if ff.T_world_robot_init is None:
        return (), tuple((o, ff.status) for o in inp.observations)
    used = tuple(o for o in builder.used_observations[n_used:] if o.frame == inp.frame)
    got = {(o.tag_id, o.camera) for o in used}
    sighted = (
        set(ff.new_tags) - {builder.anchor_tag} - set(builder._known)
    )  # joined from sightings now
    rejected = []
    for o in inp.observations:
        if (o.tag_id, o.camera) in got:
            continue
        if o.tag_id in builder.tags_in_graph and o.tag_id not in sighted:
            why = "ambiguous_unresolved" if o.ambiguous else "gate_chi2"
        elif any(p is o for p, _ in builder.probation.get(o.tag_id, ())):
            why = "new_tag_pending"
        elif o.tag_id in builder.tags_in_graph:
            why = "first_sighting_rejected"
        else:
            why = "same_place_as_other_tag"
        rejected.append((o, why))
    return used, tuple(rejected)


def live_tags(
    builder: GraphBuilder, estimate: Callable[[int], np.ndarray], ids: Iterable[int] | None
) -> dict[int, np.ndarray]:
    """``T_world_tag`` now of the tags of the map (or of those of ``ids`` in it)."""
    tags = builder.tags_in_graph if ids is None else [t for t in ids if t in builder.tags_in_graph]
    return {t: estimate(L(t)) for t in sorted(tags)}


def live_robot_poses(
    builder: GraphBuilder, estimate: Callable[[int], np.ndarray], frames: Iterable[int] | None
) -> dict[int, np.ndarray]:
    """``T_world_robot`` now of the frames in the graph (or of those of ``frames``, which must be)."""
    return {f: estimate(X(f)) for f in (builder.frames_in_graph if frames is None else frames)}


def cached_tag_covariances(builder: GraphBuilder) -> dict[int, np.ndarray]:
    """The tags' covariances the gate already holds (marginals refreshed every
    ``backend.marginal_refresh_frames``, or carried from where a tag was placed), without the
    gate's floor; the anchor's is zero."""
    out = dict(builder._C_tag_init.items())
    out.update({t: C - builder._floor for t, (_, C) in builder._tag_cov.items()})
    if builder.anchor_tag is not None and builder.anchor_tag not in builder._known:
        out[builder.anchor_tag] = np.zeros((6, 6))
    return out
