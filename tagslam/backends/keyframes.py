"""Keyframes: which frames join the iSAM2 graph as they come, and what becomes of the others.

A frame joins the graph (is a keyframe) unless all of these hold (:meth:`Keyframes.skip`):

* a keyframe came before it, less than ``backend.keyframe_interval_s`` ago, or every tag it
  sees has ``backend.keyframe_interval_observations`` observations in the graph (the map holds
  them well: a place driven again adds nothing then, however long the run);
* every tag it sees is in the map, with at least ``backend.keyframe_tag_observations``
  observations in the graph, and no camera of it is one being calibrated that is not in the
  graph yet;
* its unambiguous observations of map tags place it (:func:`place`: each within the gate's
  chi-square, ``backend.gate_chi2``, of their weighted mean, under the observation's covariance
  plus the tag's as the gate last read it, each by the IPPE solution the gate's consensus
  takes; odometry from the last keyframe when it sees none), and odometry from the last frame,
  where the run has it, agrees within the gate's slip;
* the pose is within ``backend.keyframe_distance_m`` and ``backend.keyframe_angle_deg`` of a
  keyframe of the run (any, not only the last: driving a place again adds no keyframes there).

So the graph grows with what the robot has not seen yet (new tags, new viewpoints, anything the
cheap pose cannot settle, which the graph's gate then decides) and, while the map's tags are
seen little, with time at most one keyframe per ``keyframe_interval_s``; not with frames. A
skipped frame's online pose is that cheap pose, from the map as it is then (no look-ahead).
At the end the skipped frames join the final solve
(:meth:`Keyframes.join_at_end`), so the final graph is the one of every frame; beyond
``backend.keyframe_polish_max_factors`` only an even sample of them does, and the others are
placed against the final map (:meth:`Keyframes.complete`). ``tests/test_keyframes.py``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gtsam
import numpy as np

from tagslam.backends.base import FrameInput
from tagslam.backends.factors import (
    L,
    X,
    building_kernel,
    odometry_noise,
    pose3,
    robust,
)
from tagslam.backends.gate import Hypothesis, consensus, within_slip
from tagslam.backends.graph import GraphBuilder
from tagslam.core.config import Config
from tagslam.core.geometry import (
    adjoint,
    adjoint_batch,
    inv_T,
    inv_T_batch,
    local,
    se3_log_batch,
)
from tagslam.core.records import Estimates, Observation


@dataclass(frozen=True)
class Skipped:
    """A frame that did not join the graph: its input, the last keyframe before it, its pose
    relative to that keyframe as the run knew them then, the observations that placed it (as
    taken: the other IPPE solution where that one agreed), and its pose relative to the tag of
    the tightest of them, ``(tag_id, T_tag_robot)``, as the run knew them then."""

    inp: FrameInput
    keyframe: int
    T_keyframe_robot: np.ndarray
    used: tuple[Observation, ...] = ()
    T_tag_robot: tuple[int, np.ndarray] | None = None


def fuse_poses(
    T: np.ndarray, C: np.ndarray, iterations: int = 1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The information-weighted mean of robot poses ``T`` (n,4,4) with covariances ``C`` (n,6,6)
    (right tangent) by ``iterations`` Gauss-Newton steps from the best-constrained pose, its
    covariance, and each pose's squared Mahalanobis distance from it under its own covariance
    (to first order: poses that agree are a few sigma apart, their curvature negligible)."""
    if len(T) == 1:
        return T[0], C[0], np.zeros(1)
    W = np.linalg.inv(C)
    C_mean = np.linalg.inv(W.sum(axis=0))
    T_mean = T[int(np.argmin(np.trace(C, axis1=1, axis2=2)))]
    for _ in range(iterations):
        xi = se3_log_batch(inv_T(T_mean)[None] @ T)
        step = C_mean @ np.einsum("nij,nj->i", W, xi)
        T_mean = T_mean @ gtsam.Pose3.Expmap(step).matrix()  # se3_exp, in C++
    r = xi - step
    return T_mean, C_mean, np.einsum("ni,nij,nj->n", r, W, r)


def place(
    obs: tuple[Observation, ...],
    T_world_tag: Callable[[int], np.ndarray | None],
    T_robot_tag: Callable[[Observation], np.ndarray | None],
    tag_cov: Callable[[int], np.ndarray],
    chi2: float,
    strict: bool = True,
    iterations: int = 1,
) -> tuple[np.ndarray, list[Observation], np.ndarray, np.ndarray] | None:
    """The robot pose the unambiguous observations give (:func:`fuse_poses`, each observation's
    covariance plus its tag's ``tag_cov(tag_id)``), the observations as taken, their squared
    Mahalanobis distances from it and the pose's covariance. When the best-fitting solutions do
    not all agree within ``chi2``, each observation is taken by the IPPE solution the graph's
    gate would take (:func:`~tagslam.backends.gate.consensus` of both solutions of each: far
    views often fit the wrong one best, and that one can pull the mean off the others, so a
    test against the mean does not find it); one outside the consensus keeps its best-fitting
    one, whose distance then tells that the tags disagree (``tests/test_keyframes.py``).
    None when none is unambiguous or, ``strict``, one cannot be used (its tag or camera not
    known; else it is left out)."""
    used: list[Observation] = []
    rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # T_world_tag, T_robot_tag, C_tag
    for o in obs:
        T_tag, T_rt = T_world_tag(o.tag_id), T_robot_tag(o)
        if T_tag is None or T_rt is None:
            if strict and not o.ambiguous:
                return None
            continue
        if o.ambiguous:
            continue
        used.append(o)
        rows.append((T_tag, T_rt, tag_cov(o.tag_id)))
    if not used:
        return None
    T_tag, T_rt, C_tag = (np.array(a) for a in zip(*rows))
    C_obs = np.array([o.covariance for o in used])
    T, C_r = _robots_from_tags(T_tag, T_rt, C_tag + C_obs)  # gate.robot_from_tag, in a batch
    T_mean, C_mean, d2 = fuse_poses(T, C_r, iterations)
    alt = [i for i, o in enumerate(used) if o.T_cam_tag_alt is not None]
    alt = [i for i in alt if used[i].covariance_alt is not None]
    if bool(np.all(d2 <= chi2)) or not alt:  # the best-fitting solutions agree: the gate's too
        return T_mean, used, d2, C_mean
    # through the extrinsic used: T_robot_tag T_cam_tag^-1 T_cam_tag_alt
    T_rt_alt = np.array([T_rt[i] @ inv_T(used[i].T_cam_tag) @ used[i].T_cam_tag_alt for i in alt])
    C_alt = np.array([C_tag[i] + used[i].covariance_alt for i in alt])
    T_a, C_a = _robots_from_tags(T_tag[alt], T_rt_alt, C_alt)
    hyps = [Hypothesis(T[i], C_r[i], o.tag_id, i, 0) for i, o in enumerate(used)]
    alts = [Hypothesis(T_a[j], C_a[j], used[i].tag_id, i, 1) for j, i in enumerate(alt)]
    agree = consensus([*hyps, *alts], chi2, np.inf, 180.0)
    flip = {i for i, s in agree.solutions.items() if s == 1} if agree is not None else set()
    if not flip:
        return T_mean, used, d2, C_mean
    alt_of = {a.index: a for a in alts}
    T, C, d2 = _fuse([alt_of[h.index] if h.index in flip else h for h in hyps], iterations)
    return T, [o.flipped() if i in flip else o for i, o in enumerate(used)], d2, C


def _robots_from_tags(
    T_world_tag: np.ndarray, T_robot_tag: np.ndarray, C: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~tagslam.backends.gate.robot_from_tag` of (n,4,4) tags and observations, ``C``
    (n,6,6) each tag's covariance plus its observation's: the robot poses and covariances."""
    Ad = adjoint_batch(T_robot_tag)
    return T_world_tag @ inv_T_batch(T_robot_tag), Ad @ C @ np.swapaxes(Ad, 1, 2)


def _fuse(hyps: list[Hypothesis], iterations: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`fuse_poses` of robot-pose hypotheses."""
    T = np.array([h.T_world_robot for h in hyps])
    return fuse_poses(T, np.array([h.covariance for h in hyps]), iterations)


class Keyframes:
    """The keyframe decision over a run (see the module docstring); off with
    ``backend.keyframes: false`` (every frame joins the graph)."""

    def __init__(self, cfg: Config) -> None:
        b = cfg.backend
        self.on = b.keyframes
        self._b, self._odometry = b, cfg.odometry
        # odometry sigmas per step, not growing with the motion (TagSLAM's setups: alphas 0):
        # the keyframes' odometry factor, one step's sigmas over the steps of the frames skipped
        # between them, would be too sure; such frames all join (tests/test_tagslam_data.py,
        # test_22: its free tag 0.06 -> 0.28 cm from TagSLAM's with them skipped); so do those of
        # TagSLAM's adaptive noise (odometry.adaptive), each step's own from its acceleration
        # (test_21: 0.02 / 0.15 cm median / max from TagSLAM's every frame, 0.11 / 2.0 skipped)
        o = cfg.odometry
        fixed = not any((o.alpha1, o.alpha2, o.alpha3, o.alpha4))
        self._per_step_odometry = o.use and (fixed or o.adaptive)
        self._cos_max = float(np.cos(np.radians(b.keyframe_angle_deg)))
        self._chi2 = b.gate_chi2 if b.gate_chi2 > 0 else float("inf")
        self._floor = np.diag([b.gate_min_sigma_rot**2] * 3 + [b.gate_min_sigma_trans**2] * 3)
        # the keyframes' positions (K,3) and rotations (K,3,3) as they joined
        self._P, self._R = np.zeros((0, 3)), np.zeros((0, 3, 3))
        self._last: tuple[int, float] | None = None  # (frame, stamp) of the last keyframe
        # the last frame with odometry and an online pose: (frame, T_world_robot if skipped,
        # None for a keyframe (read from the graph now), T_odom_robot)
        self._last_odom: tuple[int, np.ndarray | None, np.ndarray] | None = None
        self._last_odom_keyframe: tuple[int, np.ndarray | None, np.ndarray] | None = None
        self._keyframe_odom: dict[int, np.ndarray | None] = {}  # keyframe -> its T_odom_robot
        self._odom_of: dict[int, np.ndarray | None] = {}  # the same of every frame in the graph
        # the odometry composed since the last keyframe with odometry over the frames skipped
        # since (:meth:`composed_odometry`): (that keyframe, the last T_odom_robot composed, the
        # composed step's covariance, how many steps)
        self._composed: tuple[int, np.ndarray, np.ndarray, int] | None = None
        self._now: dict[int, np.ndarray] = {}  # estimates read since the graph last changed
        self.skipped: dict[int, Skipped] = {}
        self.relocalised = 0
        self.joined_at_end = 0
        self.why: dict[str, int] = {}  # why the keyframes after the first joined, by reason

    def graph_changed(self) -> None:
        """The graph was updated: the estimates read before are stale."""
        self._now.clear()

    def _cached(self, estimate: Callable[[int], np.ndarray]) -> Callable[[int], np.ndarray]:
        def read(key: int) -> np.ndarray:
            T = self._now.get(key)
            if T is None:
                T = self._now[key] = estimate(key)
            return T

        return read

    def skip(
        self, inp: FrameInput, builder: GraphBuilder, estimate: Callable[[int], np.ndarray]
    ) -> np.ndarray | None:
        """The frame's online pose when it need not join the graph, else None."""
        if not self.on or self._last is None:
            return None
        if self._per_step_odometry and inp.T_odom_robot is not None:
            self.why["odometry_per_step"] = self.why.get("odometry_per_step", 0) + 1
            return None
        read = self._cached(estimate)
        got: tuple[np.ndarray, tuple[Observation, ...]] | str = "interval"
        if inp.stamp - self._last[1] < self._b.keyframe_interval_s or self._settled(inp, builder):
            got = self._cheap_pose(inp, builder, read)
        if not isinstance(got, str) and not self._near_keyframe(got[0]):
            got = "new_viewpoint"
        if isinstance(got, str):  # why it is a keyframe
            self.why[got] = self.why.get(got, 0) + 1
            return None
        T, used = got
        kf = self._last[0]
        if inp.T_odom_robot is not None:
            self._last_odom = (inp.frame, T, inp.T_odom_robot)
            self._composed = self._compose(inp.T_odom_robot)
        near = None
        if used:
            tag = min(used, key=lambda o: float(np.trace(o.covariance[3:, 3:]))).tag_id
            near = (tag, inv_T(read(L(tag))) @ T)
        self.skipped[inp.frame] = Skipped(inp, kf, inv_T(read(X(kf))) @ T, used, near)
        return T

    def _settled(self, inp: FrameInput, builder: GraphBuilder) -> bool:
        """Whether the map holds every tag of the frame (it sees some) from at least
        ``backend.keyframe_interval_observations`` observations: then the interval forces no
        keyframe (a place driven again, placed well by the map, brings it no information)."""
        n_min = self._b.keyframe_interval_observations
        return (
            n_min > 0
            and bool(inp.observations)
            and all(builder.n_obs.get(o.tag_id, 0) >= n_min for o in inp.observations)
        )

    def joined(self, inp: FrameInput, T_world_robot: np.ndarray) -> None:
        """A live frame joined the graph at ``T_world_robot``: it is the last keyframe."""
        self._last = (inp.frame, inp.stamp)
        self._keyframe_odom[inp.frame] = inp.T_odom_robot
        self._odom_of[inp.frame] = inp.T_odom_robot
        if inp.T_odom_robot is not None:
            self._last_odom = self._last_odom_keyframe = (inp.frame, None, inp.T_odom_robot)
            self._composed = (inp.frame, inp.T_odom_robot, np.zeros((6, 6)), 0)
        self._P = np.concatenate([self._P, T_world_robot[None, :3, 3]])
        self._R = np.concatenate([self._R, T_world_robot[None, :3, :3]])

    def _compose(self, T_odom_robot: np.ndarray) -> tuple[int, np.ndarray, np.ndarray, int] | None:
        """The odometry composed since the last keyframe with odometry, one step more (to the
        frame at ``T_odom_robot``): each step's noise (the motion model's) carried through the
        steps after it, as a chain of every frame's odometry factors gives it."""
        if self._composed is None:
            return None
        frame, T_odom_last, C, n = self._composed
        step = inv_T(T_odom_last) @ T_odom_robot
        Ad = adjoint(inv_T(step))
        C_step = np.asarray(odometry_noise(step, self._odometry).covariance())
        return frame, T_odom_robot, Ad @ C @ Ad.T + C_step, n + 1

    def composed_odometry(self, inp: FrameInput) -> tuple[int, np.ndarray] | None:
        """For a frame that goes to the graph: the last keyframe with odometry and the covariance
        of the odometry step from it, where frames with odometry were skipped between them (their
        steps' noise composed, :meth:`_compose`); None where none was (the step's own noise).
        The noise of the composed step itself (the motion model's of the net motion) is that of a
        straight drive: over a lap or more skipped, a few metres net of hundreds driven, it was
        too sure by far (the 10,000-frame loop, seed 3: frame 8606's step from keyframe 4378,
        338 m driven, 4.3 m net, 9 m and 1 rad off its tags at 2 m and 0.5 rad sigma, rejected
        as a slip; ``tests/test_keyframes.py``)."""
        if inp.T_odom_robot is None:
            return None
        c = self._compose(inp.T_odom_robot)
        if c is None or c[3] < 2:
            return None
        return c[0], c[2]

    def _cheap_pose(
        self, inp: FrameInput, builder: GraphBuilder, estimate: Callable[[int], np.ndarray]
    ) -> tuple[np.ndarray, tuple[Observation, ...]] | str:
        """The frame's pose from the map now and the observations that give it, if all its tags
        are in the map, well observed, and agree; else why the graph has to decide it."""
        obs = inp.observations
        if any(o.tag_id not in builder.tags_in_graph for o in obs):
            return "new_tag"
        n_min = self._b.keyframe_tag_observations
        if any(builder.n_obs.get(o.tag_id, 0) < n_min for o in obs):
            return "tag_little_seen"
        if not obs:  # carried from the last keyframe, as the graph smooths it
            T_odo = self._by_odometry(inp, estimate, from_keyframe=True)
            return "not_placed" if T_odo is None else (T_odo, ())
        placed = place(
            obs, *_live_views(builder, estimate), self._map_covariance(builder), self._chi2
        )
        if placed is None:  # only ambiguous views, or a camera not calibrated yet
            return "not_placed"
        T, used, d2, _ = placed
        if not bool(np.all(d2 <= self._chi2)):
            return "tags_disagree"
        T_odo = self._by_odometry(inp, estimate)  # a misread tag alone in view disagrees with it
        b = self._b
        if T_odo is not None and not within_slip(T, T_odo, b.gate_max_slip_m, b.gate_max_slip_deg):
            return "odometry_disagrees"
        return T, tuple(used)

    def _map_covariance(self, builder: GraphBuilder) -> Callable[[int], np.ndarray]:
        """A map tag's covariance as the graph's gate last read it (its marginal, floored at the
        gate's floor; the floor alone where it has none): never computed here."""
        cached = builder._tag_cov  # read only, as graph_views.cached_tag_covariances does

        def cov(tag_id: int) -> np.ndarray:
            c = cached.get(tag_id)
            return c[1] if c is not None else self._floor

        return cov

    def _by_odometry(
        self, inp: FrameInput, estimate: Callable[[int], np.ndarray], from_keyframe: bool = False
    ) -> np.ndarray | None:
        """The pose odometry gives the frame from the last keyframe with odometry (its estimate
        now) or, not ``from_keyframe``, from the last frame with odometry and an online pose (a
        skipped frame's as it was placed), None without odometry. The check of a frame's tags
        against odometry takes the last frame: steps composed since a keyframe long ago drift
        past the slip, and every frame of a place driven again would be a keyframe (the 10,000
        frame loop: 14 of them with keyframe_interval_observations, 2 this way)."""
        if inp.T_odom_robot is None:
            return None
        last = self._last_odom_keyframe if from_keyframe else self._last_odom
        if last is None:
            return None
        frame, T_world_last, T_odom_last = last
        if T_world_last is None:  # a keyframe
            T_world_last = estimate(X(frame))
        return T_world_last @ inv_T(T_odom_last) @ inp.T_odom_robot

    def _near_keyframe(self, T: np.ndarray) -> bool:
        """Whether a keyframe of the run is within the distance and angle of pose ``T``."""
        near = np.linalg.norm(self._P - T[:3, 3], axis=1) < self._b.keyframe_distance_m
        if not near.any():
            return False
        # cos of the angle between two rotations: (trace(R_k^T R) - 1) / 2
        cos = (np.einsum("kij,ij->k", self._R[near], T[:3, :3]) - 1.0) / 2.0
        return bool(np.any(cos > self._cos_max))

    def join_at_end(
        self,
        builder: GraphBuilder,
        estimate: Callable[[int], np.ndarray],
        all_factors: gtsam.NonlinearFactorGraph,
    ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values] | None:
        """The skipped frames for the final solve (``backend.keyframe_polish_max_factors``: so
        many factors in all at most, taking skipped frames evenly spread over the run when not
        all fit), as factors (the observations that placed them online, and the ambiguous ones
        that agree with their pose, by the IPPE solution that does; odometry, see
        :meth:`_odometry_chain`) and initial values (their pose relative to their keyframe as
        online, from the keyframe's estimate now). They are then no longer skipped. Returns the
        final graph (``all_factors``, the graph so far, with them) and their initial values;
        None: nothing to add. The final solve has, with all of them, every observation of the run
        a graph of every frame would have (``tests/test_keyframes.py``)."""
        budget = self._b.keyframe_polish_max_factors - int(all_factors.size())
        frames = [f for f, s in self.skipped.items() if s.inp.observations]
        n_obs = sum(len(self.skipped[f].inp.observations) for f in frames)
        if budget <= 0 or not frames:
            return None
        if n_obs > budget:  # every k-th skipped frame
            frames = frames[:: int(np.ceil(n_obs / budget))]
        read = self._cached(estimate)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        joined: dict[int, np.ndarray] = {}
        for frame in frames:
            kept = self._placed_at_end(self.skipped[frame], builder, read)
            if kept is None:
                continue
            joined[frame] = kept[0]
            for o in kept[1]:
                builder.add_observation(graph, o)
        drop = self._odometry_chain(all_factors, graph, joined, read)
        self.joined_at_end = len(joined)
        for frame, T in joined.items():
            self._odom_of[frame] = self.skipped.pop(frame).inp.T_odom_robot
            values.insert(X(frame), pose3(T))
            builder.frames_in_graph.append(frame)
        if not values.size():
            return None
        out = gtsam.NonlinearFactorGraph()
        for i in range(all_factors.size()):
            if i not in drop:
                out.add(all_factors.at(i))
        out.push_back(graph)
        return out, values

    def _placed_at_end(
        self, sk: Skipped, builder: GraphBuilder, estimate: Callable[[int], np.ndarray]
    ) -> tuple[np.ndarray, list[Observation]] | None:
        """A skipped frame's pose now (carried from the tag of its tightest observation as it
        was online: its keyframe may be a lap back, and the map's turn since then, carried over
        that lever, put the 10,000-frame loop's frames 22 px off their corners, 2.6 px from their
        tags) and its observations for the final solve: those that placed it online, and the
        ambiguous ones that agree with it (None: no observation placed it)."""
        if not sk.used or sk.T_tag_robot is None:
            return None
        T = estimate(L(sk.T_tag_robot[0])) @ sk.T_tag_robot[1]
        flagged = tuple(o for o in sk.inp.observations if o.ambiguous)
        views = _live_views(builder, estimate)
        return T, [*sk.used, *_agreeing(flagged, T, *views, self._floor, self._chi2)]

    def _odometry_chain(
        self,
        all_factors: gtsam.NonlinearFactorGraph,
        graph: gtsam.NonlinearFactorGraph,
        joined: dict[int, np.ndarray],
        estimate: Callable[[int], np.ndarray],
    ) -> set[int]:
        """Odometry into ``graph`` from each skipped frame's predecessor in the final graph to
        it, where both have odometry and the step agrees with their poses within the gate's slip
        (a skipped frame without observations joins ``joined``, frame -> initial pose, placed by
        it). Where every frame between two keyframes is so linked, the last to the keyframe too,
        and the keyframes' own odometry factor (the same steps composed) is returned (its index
        in ``all_factors``) to be dropped; else the chain hangs from the keyframe before it, so
        no step counts twice. A keyframe without that factor (the gate rejected it) is linked by
        its last step too (``tests/test_keyframes.py``)."""
        if not self._odometry.use:
            return set()
        T_odom = dict(self._keyframe_odom)
        T_odom.update({f: s.inp.T_odom_robot for f, s in self.skipped.items()})
        composite = _odometry_factors(all_factors)
        b, drop = self._b, set[int]()
        kernel = building_kernel(b.odometry_kernel, b.odometry_kernel_param)
        prev: tuple[int, np.ndarray, np.ndarray] | None = None  # frame, T_world_robot, T_odom
        start, whole = None, False  # the keyframe the chain starts at; every step since linked
        for f in sorted(T_odom):
            T_o, is_kf = T_odom[f], f not in self.skipped
            T_now = estimate(X(f)) if is_kf else joined.get(f)
            if T_o is None or (T_now is None and (is_kf or self.skipped[f].inp.observations)):
                prev, whole = (None, False) if T_o is None else (prev, False)
                continue  # no odometry, or a frame left out (its step is composed over)
            linked = False
            if prev is not None:
                step = inv_T(prev[2]) @ T_o
                T_pred = prev[1] @ step
                if T_now is None:  # odometry only: placed by it
                    T_now = joined[f] = T_pred
                key = (X(start), X(f)) if start is not None else None
                closes = is_kf and whole and prev[0] != start and key in composite
                # a keyframe whose composed step the gate rejected (a slip of the steps composed
                # over frames skipped): each of those steps is judged on its own, as here
                unlinked = is_kf and prev[0] != start and key not in composite
                linked = (closes or unlinked or not is_kf) and within_slip(
                    T_pred, T_now, b.gate_max_slip_m, b.gate_max_slip_deg
                )
                if linked:
                    noise = robust(odometry_noise(step, self._odometry), *kernel)
                    graph.add(gtsam.BetweenFactorPose3(X(prev[0]), X(f), pose3(step), noise))
                if linked and is_kf and key is not None and key in composite:
                    drop.add(composite[key])
            if T_now is None:
                continue
            start, whole = (f, True) if is_kf else (start, whole and linked)
            prev = (f, T_now, T_o)
        return drop

    def complete(self, est: Estimates) -> None:
        """The final pose of every frame still skipped into ``est.T_world_robot``: placed
        against the final map by its unambiguous observations that agree, else carried from its
        keyframe as it was online; the trajectory in frame order."""
        if not self.skipped:
            return
        traj = dict(est.T_world_robot)
        cams = est.T_robot_cam

        def T_world_tag(tag_id: int) -> np.ndarray | None:
            t = est.tags.get(tag_id)
            return t.T_world_tag if t is not None else None

        def T_robot_tag(o: Observation) -> np.ndarray | None:
            if o.camera in cams:
                return cams[o.camera] @ o.T_cam_tag
            return None if o.camera in est.extrinsics else o.T_robot_tag

        odometry = self._graph_odometry(traj)
        for frame, sk in self.skipped.items():
            odo = odometry(sk.inp.T_odom_robot, frame)
            placed = place(
                sk.inp.observations,
                T_world_tag,
                T_robot_tag,
                lambda _: self._floor,
                self._chi2,
                False,
                2,
            )
            T = None
            if placed is not None and bool(np.all(placed[2] <= self._chi2)):
                T = placed[0]
                if odo is not None:  # with the odometry from its neighbours in the graph
                    Ts, Cs = zip(*odo)
                    T = fuse_poses(np.array([T, *Ts]), np.array([placed[3], *Cs]), 2)[0]
                self.relocalised += 1
            elif odo is not None:
                T = fuse_poses(np.array([h[0] for h in odo]), np.array([h[1] for h in odo]), 2)[0]
            elif sk.keyframe in traj:
                T = traj[sk.keyframe] @ sk.T_keyframe_robot
            if T is not None:
                traj[frame] = T
        est.T_world_robot = dict(sorted(traj.items()))

    def _graph_odometry(
        self, traj: dict[int, np.ndarray]
    ) -> Callable[[np.ndarray | None, int], list[tuple[np.ndarray, np.ndarray]] | None]:
        """``odometry(T_odom_robot, frame)``: the poses (and covariances) odometry gives a frame
        from the frames of the final graph (``traj``) just before and after it, of those with
        odometry; None without."""
        with_odom = sorted(f for f in traj if self._odom_of.get(f) is not None)
        F = np.array(with_odom, dtype=int)

        def odometry(
            T_odom: np.ndarray | None, frame: int
        ) -> list[tuple[np.ndarray, np.ndarray]] | None:
            if T_odom is None or not self._odometry.use or not len(F):
                return None
            i = int(np.searchsorted(F, frame))
            out = []
            for j in (i - 1, i):
                if 0 <= j < len(F):
                    T_o = self._odom_of[int(F[j])]
                    assert T_o is not None
                    step = inv_T(T_o) @ T_odom
                    C = np.asarray(odometry_noise(step, self._odometry).covariance())
                    out.append((traj[int(F[j])] @ step, C))
            return out or None

        return odometry

    def summary(self) -> dict[str, object]:
        """What the report says of the keyframes: how many frames joined the graph live; the
        frames handed to the graph after the first keyframe, by why (the graph may not have
        placed them all); how many were skipped, of those how many joined the final solve, and
        how many were placed at the end against the final map (the others: from odometry or
        their keyframe)."""
        return {
            "on": self.on,
            "keyframes": len(self._keyframe_odom),
            "why": dict(self.why),
            "skipped_frames": len(self.skipped) + self.joined_at_end,
            "joined_final_solve": self.joined_at_end,
            "placed_against_final_map": self.relocalised,
        }


def _live_views(
    builder: GraphBuilder, estimate: Callable[[int], np.ndarray]
) -> tuple[Callable[[int], np.ndarray | None], Callable[[Observation], np.ndarray | None]]:
    """``T_world_tag(tag_id)`` and ``T_robot_tag(observation)`` from the graph now (None: the
    tag is not in the map, or the camera is being calibrated and not in the graph yet)."""

    def T_world_tag(tag_id: int) -> np.ndarray | None:
        if tag_id not in builder.tags_in_graph:
            return None
        try:
            return estimate(L(tag_id))
        except RuntimeError:
            return None

    def T_robot_tag(o: Observation) -> np.ndarray | None:
        cam = builder.extrinsics.get(o.camera)
        if cam is None:  # a camera of fixed extrinsic
            return o.T_robot_tag
        if not cam.in_graph or cam.T is None:
            return None
        return builder.extrinsics.current(cam, estimate) @ o.T_cam_tag

    return T_world_tag, T_robot_tag


def _agreeing(
    obs: tuple[Observation, ...],
    T_world_robot: np.ndarray,
    T_world_tag: Callable[[int], np.ndarray | None],
    T_robot_tag: Callable[[Observation], np.ndarray | None],
    floor: np.ndarray,
    chi2: float,
) -> list[Observation]:
    """Of ``obs`` (ambiguous ones), those that agree with the robot pose within ``chi2``, each
    as the IPPE solution that does (the better one when both do)."""
    out = []
    for o in obs:
        T_tag = T_world_tag(o.tag_id)
        if T_tag is None:
            continue
        choices = [o]
        if o.T_cam_tag_alt is not None and o.covariance_alt is not None:
            choices.append(o.flipped())
        best: tuple[float, Observation] | None = None
        for c in choices:
            T_rt = T_robot_tag(c)
            if T_rt is None:
                continue
            Ad = adjoint(T_rt)
            xi = local(T_world_robot, T_tag @ inv_T(T_rt))
            d2 = float(xi @ np.linalg.solve(Ad @ (c.covariance + floor) @ Ad.T, xi))
            if d2 <= chi2 and (best is None or d2 < best[0]):
                best = (d2, c)
        if best is not None:
            out.append(best[1])
    return out


def _odometry_factors(graph: gtsam.NonlinearFactorGraph) -> dict[tuple[int, int], int]:
    """(x key, x key) -> index in ``graph`` of its robot-to-robot factors (odometry)."""
    out = {}
    for i in range(graph.size()):
        f = graph.at(i)
        if isinstance(f, gtsam.BetweenFactorPose3):
            k1, k2 = f.keys()
            if chr(gtsam.Symbol(k1).chr()) == "x" and chr(gtsam.Symbol(k2).chr()) == "x":
                out[(int(k1), int(k2))] = i
    return out
