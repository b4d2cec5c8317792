"""Moving bodies tracked during the run, frame by frame: an iSAM2 graph of their own.

The body graph (:mod:`~tagslam.backends.graph_bodies`) solves the moving bodies after the run,
over every frame at once: its poses know the frames that came after them. This graph gives each
moving body the pose of a frame as it is known when that frame has been added (no look-ahead),
as TagSLAM publishes its bodies' poses frame by frame (``/tagslam/odom/body_<name>``). Its
variables: each body's pose of a frame ``T_world_body`` (``o`` keys, :func:`~.graph_bodies.B`),
each body tag's ``T_body_tag`` (``t``: one per tag, shared by the frames; a tag with a
``position`` has its prior, and a prior up to :data:`~.graph_bodies.TIGHT_TAG_PRIOR` is also its
initial pose: the posed tags fix the body's gauge), with ``bodies.static_rig`` the rig's one
pose (``r``, its prior) and the calibrated cameras' ``T_world_cam`` (``c``, each tied to ``r`` by
its prior on ``T_rig_cam``), each a constant at its prior where that is tight
(:meth:`OnlineBodies._fixed_rig`). A moving rig's pose of a frame is the map backend's online
pose of that frame, a constant: what the run knew then. Factors: one per observation of a body tag,
``T_world_rig T_rig_cam T_cam_tag = T_world_body T_body_tag`` under the observation's covariance
(:func:`chain_factor`, a ``gtsam.CustomFactor`` of up to three variables), in the robust kernel
the map's graph is built with; between a body's consecutive poses its odometry's step
(:meth:`~.graph_bodies.BodyGraph.odometry_step`) or TagSLAM's fake odometry, as the body graph's
:meth:`~.graph_bodies.BodyGraph.motion_factors`. A body with odometry has a pose at every frame
its odometry covers once it was placed (the frames no camera sees it in carried by the step).

Initialised as the body graph is: a frame's body pose from its observations of tags already
placed, of the poses they give (each view's two IPPE solutions) the one the frame's other views
of placed tags agree with best (a Cauchy cost of their Mahalanobis distances), a tie to the one
nearer the body's predicted pose (its motion model's, else its last), then to a view through a
camera whose pose is a constant, unambiguous and better-fitting; with no placed tag in view from
a tag's loose prior, else the body's odometry carries it. New tags are then placed from it,
and of each view the IPPE solution whose rotation is nearer the prediction is taken. Each frame
is one iSAM2 update (QR, the shared variables at the root) and one more Gauss-Newton step (the
new poses start one view off: on the simulated block's seed 0, 1.63 -> 1.42 mm, with odometry
4.86 -> 2.07 mm). With
``bodies.amnesia`` it forgets as TagSLAM does and as the final body graph's frame-by-frame solve
does: every frame starts again from the priors alone (a fresh graph), each body's pose tied to
its last frame's online pose, pinned (:data:`~.graph_bodies.PINNED`), by its odometry's step or
the fake odometry, a prior (``tests/test_bodies_online.py``: with a static rig, whose final
solve is as causal, the online track is the final one).

The map's graph is not touched: a body without a motion model tells the rig nothing (its pose of
each frame is free), and one with a motion model is joined with the map in the final joint
solve (``bodies.joint``); the body graph after the run stays the final answer.
tests/test_bodies_online.py.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gtsam
import numpy as np

from tagslam.backends.factors import (
    building_kernel,
    covariance_of,
    noise_from_covariance,
    noise_from_sigmas,
    pose3,
    robust,
)
from tagslam.backends.graph_bodies import PINNED, TIGHT_TAG_PRIOR, B, BodyGraph, tag_on_body
from tagslam.core.config import Config
from tagslam.core.geometry import inv_T, inv_T_batch, rotation_angle, se3_log_batch
from tagslam.core.records import Observation

log = logging.getLogger(__name__)

# chi-square 6 dof at 0.1 %: the scale of the Cauchy cost of a placed tag's disagreement (a
# view that disagrees counts little more than one that disagrees a little, but still more)
DISAGREE_SCALE = 22.5


def chain_factor(
    keys: tuple[int, int, int],
    const: tuple[np.ndarray | None, np.ndarray],
    T_cam_tag: np.ndarray,
    noise: gtsam.noiseModel.Base,
) -> gtsam.CustomFactor:
    """``Log(M^-1 Z)``, ``Z = P2^-1 P1^-1 P3 P4`` the predicted ``T_cam_tag`` of the chain
    ``P1 = T_world_rig`` (or a calibrated camera's ``T_world_cam``), ``P2 = T_rig_cam``, ``P3 =
    T_world_body``, ``P4 = T_body_tag`` (:mod:`~.body_factors`); ``keys`` those of P1, P3, P4
    (P1's -1: the constant ``const[0]``), ``const[1]`` P2. Right-perturbation Jacobians
    ``Jr^-1(e)`` times :func:`~.body_factors.chain_batch`'s: ``-Ad(P4^-1 P3^-1 P1)``,
    ``Ad(P4^-1)``, ``I`` (tests/test_bodies_online.py checks them by finite differences)."""
    M_inv = pose3(inv_T(np.asarray(T_cam_tag, dtype=np.float64)))
    P2_inv = pose3(inv_T(const[1]))
    P1_const = pose3(const[0]) if const[0] is not None else None
    k1, k3, k4 = keys
    var = [k for k in keys if k >= 0]

    def error(_: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        P1 = values.atPose3(k1) if k1 >= 0 else P1_const
        assert P1 is not None
        P3, P4 = values.atPose3(k3), values.atPose3(k4)
        body_tag = P3.compose(P4)
        Z = P2_inv.compose(P1.inverse()).compose(body_tag)
        e = gtsam.Pose3.Logmap(M_inv.compose(Z))
        if H is not None:
            Jr = gtsam.Pose3.LogmapDerivative(e)
            out = []
            if k1 >= 0:
                out.append(-Jr @ body_tag.inverse().compose(P1).AdjointMap())
            out += [Jr @ P4.inverse().AdjointMap(), Jr]
            for i, h in enumerate(out):
                H[i] = h
        return e

    return gtsam.CustomFactor(noise, gtsam.KeyVector(var), error)


@dataclass
class OnlineFrame:
    """What the online graph knows right after a frame: each body's pose of it, the time."""

    poses: dict[str, np.ndarray]
    update_ms: float


@dataclass
class _Link:
    """An observation's camera in the world: ``P1`` (a key, or -1 and the constant), ``P2``."""

    key: int
    T_world_p1: np.ndarray | None
    T_p1_cam: np.ndarray


@dataclass
class _Frame:
    """One frame's additions before its update."""

    graph: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    values: gtsam.Values = field(default_factory=gtsam.Values)
    initial: dict[int, np.ndarray] = field(default_factory=dict)  # the new variables' values

    def insert(self, key: int, T: np.ndarray) -> None:
        self.values.insert(key, pose3(T))
        self.initial[key] = T


class OnlineBodies:
    """The moving bodies' online graph of one run (see the module docstring): call
    :meth:`add_frame` for every frame in order; ``tracks`` holds each body's online poses."""

    def __init__(
        self,
        cfg: Config,
        T_rig_cam: dict[str, np.ndarray],
        body_of: Callable[[int], str | None],
        odometry: dict[str, dict[int, np.ndarray]] | None = None,
        stamps: dict[int, float] | None = None,
    ) -> None:
        # the body graph's priors, keys, odometry steps and motion model, nothing of its solve
        self.bg = BodyGraph(cfg, T_rig_cam, {}, None, odometry, stamps)
        self.cfg, self.body_of = cfg, body_of
        self.isam = self._make_isam()
        self.kernel = building_kernel(cfg.backend.robust_kernel, cfg.backend.robust_param)
        self.placed: set[int] = set()
        self.priors_in: set[int] = set()  # the tags whose prior is in the graph
        self._estimates: dict[int, np.ndarray] = {}  # since the last update, asked for once
        self.last: dict[int, int] = {}  # body index -> its last frame with a pose
        self.tracks: dict[str, dict[int, np.ndarray]] = {m.name: {} for m in cfg.bodies.moving}
        self.update_ms: list[float] = []
        self.counts = {"observations": 0, "not_placed": 0, "left_out": 0, "carried": 0}
        self.stopped: int | None = None  # the frame GTSAM could not solve, if one

    def _make_isam(self) -> gtsam.ISAM2:
        """iSAM2 with the map's relinearisation settings and QR: a body placed from its tags'
        loose priors (TagSLAM's setups write 1 m and 1 rad for a rough guess) has its gauge
        fixed by them alone until a tightly posed tag joins, 1e6 times weaker than a view, and
        Cholesky finds that system indeterminate (TagSLAM's test_15 at frame 5, test_18); QR
        solves it, at the same cost here (test_18's median update 8.7 ms against Cholesky's
        13.4 ms, one run each) as the shared variables sit at the root (:meth:`_shared_last`)."""
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.cfg.backend.relinearize_threshold)
        params.relinearizeSkip = self.cfg.backend.relinearize_skip
        params.setFactorization("QR")
        return gtsam.ISAM2(params)

    def _update(self, fr: _Frame) -> None:
        """One iSAM2 update and a second Gauss-Newton step (the new poses start one view off)."""
        self.isam.update(fr.graph, fr.values, constrainedKeys=self._shared_last(fr))
        self.isam.update()

    def _shared_last(self, fr: _Frame) -> gtsam.KeyGroupMap:
        """The variables every frame shares (tags, a static rig and its cameras) eliminated
        last, at the root of the Bayes tree: iSAM2's default puts the newest last, and a tag
        eliminated before the body poses that see it joins them all into one clique (TagSLAM's
        test_18, 1,085 frames of a block with 10 tags: 60 ms an update, growing)."""
        groups = gtsam.KeyGroupMap()
        for key in self.placed | set(fr.initial):
            if chr(gtsam.Symbol(key).chr()) in "trc":
                groups.insert2(key, 1)
        return groups

    def estimate(self, key: int) -> np.ndarray:
        T = self._estimates.get(key)
        if T is None:
            T = self._estimates[key] = self.isam.calculateEstimatePose3(key).matrix()
        return T

    def _value(self, key: int, fr: _Frame) -> np.ndarray | None:
        """A variable's current value: this frame's initial one, else the graph's; None if
        it is not placed."""
        if key in fr.initial:
            return fr.initial[key]
        return self.estimate(key) if key in self.placed else None

    def add_frame(
        self, frame: int, T_world_rig: np.ndarray | None, observations: list[Observation]
    ) -> OnlineFrame:
        """One frame: its observations of body tags (``T_world_rig``: the moving rig's online
        pose of it, None if the map backend has none), the bodies' motion, one iSAM2 update.
        A graph GTSAM cannot solve stops the online graph with a warning and no pose from then
        on: the run and its final answer go on without it."""
        t0 = time.perf_counter()
        if self.stopped is not None:
            return OnlineFrame({}, 0.0)
        if self.cfg.bodies.amnesia and observations:  # every frame from the priors alone
            self.isam, self.placed, self.priors_in, self._estimates = (
                self._make_isam(),
                set(),
                set(),
                {},
            )
        fr = _Frame()
        by_body: dict[int, list[tuple[Observation, _Link]]] = {}
        for o in observations:
            name = self.body_of(o.tag_id)
            link = self._link(o, T_world_rig, fr) if name is not None else None
            if name is None or link is None:
                self.counts["left_out"] += 1
                continue
            by_body.setdefault(self.bg.body_index[name], []).append((o, link))
        posed = []
        for i, m in enumerate(self.cfg.bodies.moving):
            if self._add_body(i, frame, by_body.get(i, []), fr):
                posed.append((m.name, B(i, frame)))
        updated = bool(fr.graph.size() or fr.values.size())
        if updated:
            try:
                self._update(fr)
            except RuntimeError as exc:
                log.warning("frame %d: the bodies' online graph stops here: %s", frame, exc)
                self.stopped = frame
                return OnlineFrame({}, (time.perf_counter() - t0) * 1e3)
            self.placed |= set(fr.initial)
            self._estimates = {}
        poses = {name: self.estimate(k) for name, k in posed}
        for name, T in poses.items():
            self.tracks[name][frame] = T
        ms = (time.perf_counter() - t0) * 1e3
        if updated:
            self.update_ms.append(ms)
        return OnlineFrame(poses, ms)

    def _link(self, o: Observation, T_world_rig: np.ndarray | None, fr: _Frame) -> _Link | None:
        """The observation's camera: a calibrated one of a static rig (its ``c`` key), a fixed
        one on the static rig (``r``) or on the moving rig (its online pose); None without."""
        bg = self.bg
        if o.camera in bg.calibrated:
            i, T_rc, noise = bg.calibrated[o.camera]
            if self._fixed_rig() and _tight(noise):  # type: ignore[arg-type]
                return _Link(-1, bg.T_world_rig_prior @ T_rc, np.eye(4))
            key = int(gtsam.symbol("c", i))
            if key not in self.placed and key not in fr.initial:
                r = self._static_rig(fr)
                T_wr = self._value(r, fr)
                assert T_wr is not None
                fr.insert(key, T_wr @ T_rc)
                fr.graph.add(gtsam.BetweenFactorPose3(r, key, pose3(T_rc), noise))
            return _Link(key, None, np.eye(4))
        if o.camera not in bg.T_rig_cam:
            return None
        if bg.static and self._fixed_rig():
            return _Link(-1, bg.T_world_rig_prior, bg.T_rig_cam[o.camera])
        if bg.static:
            return _Link(self._static_rig(fr), None, bg.T_rig_cam[o.camera])
        if T_world_rig is None:
            return None
        return _Link(-1, T_world_rig, bg.T_rig_cam[o.camera])

    def _fixed_rig(self) -> bool:
        """A static rig whose prior is tight (both sigmas up to ``TIGHT_TAG_PRIOR``) is a
        constant at it, and so is a calibrated camera on it with a tight prior: such a prior
        outweighs what the bodies' views say of it, and as a variable it would be in every
        factor, so that each update re-eliminates the whole graph (TagSLAM's test_15)."""
        b = self.cfg.bodies
        return max(b.rig_sigma_rot, b.rig_sigma_trans) <= TIGHT_TAG_PRIOR

    def _static_rig(self, fr: _Frame) -> int:
        key = int(gtsam.symbol("r", 0))
        if key not in self.placed and key not in fr.initial:
            b, T = self.cfg.bodies, self.bg.T_world_rig_prior
            fr.insert(key, T)
            noise = noise_from_sigmas(b.rig_sigma_rot, b.rig_sigma_trans)
            fr.graph.add(gtsam.PriorFactorPose3(key, pose3(T), noise))
        return key

    def _T_world_cam(self, link: _Link, fr: _Frame) -> np.ndarray:
        P1 = link.T_world_p1 if link.key < 0 else self._value(link.key, fr)
        assert P1 is not None
        return P1 @ link.T_p1_cam

    def _tag(self, tag: int, fr: _Frame, loose: bool = False) -> np.ndarray | None:
        """A body tag's ``T_body_tag`` now, None while it is not placed; a tight prior places
        it (``loose``: a loose one too), and its prior joins the graph with its first value."""
        key = int(gtsam.symbol("t", tag))
        T = self._value(key, fr)
        prior = self.bg.tag_priors.get(tag)
        if T is None and prior is not None and (prior[2] or loose):
            T = prior[0]
            fr.insert(key, T)
        if T is not None and prior is not None and tag not in self.priors_in:
            fr.graph.add(gtsam.PriorFactorPose3(key, pose3(prior[0]), prior[1]))
            self.priors_in.add(tag)
        return T

    def _prediction(self, i: int, frame: int) -> tuple[np.ndarray | None, Any]:
        """The body's pose of ``frame`` predicted from its last one, and the motion factor's
        ``(step, noise)``: without a motion model the last pose itself and no factor (it only
        breaks a tie between a single view's two IPPE solutions, :meth:`_place`: TagSLAM's
        test_18, a tumbling block seen by one camera); None, None without a last pose."""
        m = self.cfg.bodies.moving[i]
        if i not in self.last:
            return None, None
        a = self.last[i]
        pin = PINNED if self.cfg.bodies.amnesia else 0.0  # amnesia: a prior on the last pose
        T_a = self.tracks[m.name][a] if pin else self.estimate(B(i, a))
        step = self.bg.odometry_step(i, a, frame, pin)
        if step is not None:
            return T_a @ step[0], (step[0], noise_from_sigmas(step[1], step[2]))
        if m.motion_sigma_rot > 0 and m.motion_sigma_trans > 0:
            sigmas = np.hypot(m.motion_sigma_rot, pin), np.hypot(m.motion_sigma_trans, pin)
            return T_a, (np.eye(4), noise_from_sigmas(float(sigmas[0]), float(sigmas[1])))
        return T_a, None

    def _add_body(
        self, i: int, frame: int, obs: list[tuple[Observation, _Link]], fr: _Frame
    ) -> bool:
        """Body ``i``'s pose of ``frame``, its observations and its motion factor into ``fr``;
        whether it has a pose of this frame."""
        predicted, motion = self._prediction(i, frame)
        T_wb = self._place(obs, predicted, fr)
        carried = (
            T_wb is None
            and motion is not None
            and self.bg.odometry_step(i, self.last[i], frame) is not None
        )
        if T_wb is None and not carried:
            self.counts["not_placed"] += len(obs)
            return False
        key = B(i, frame)
        fr.insert(key, T_wb if T_wb is not None else predicted)  # type: ignore[arg-type]
        if motion is not None and self.cfg.bodies.amnesia:  # the last pose is not in the graph
            fr.graph.add(gtsam.PriorFactorPose3(key, pose3(predicted), motion[1]))  # type: ignore[arg-type]
        elif motion is not None:
            step, noise = motion
            fr.graph.add(gtsam.BetweenFactorPose3(B(i, self.last[i]), key, pose3(step), noise))
        self.last[i] = frame
        if T_wb is None:
            self.counts["carried"] += 1
            self.counts["not_placed"] += len(obs)
            return True
        for o, link in obs:
            self._observe(o, link, key, T_wb, fr)
        return True

    def _place(
        self,
        obs: list[tuple[Observation, _Link]],
        predicted: np.ndarray | None,
        fr: _Frame,
    ) -> np.ndarray | None:
        """The body's initial pose of the frame: of the poses its observations of placed tags
        give (each of its two IPPE solutions), the one the frame's other observations of placed
        tags agree with best (:func:`_disagreement`), the prediction breaking a tie; else from
        the best observation of a tag with a loose prior, placed at it (TagSLAM's test_15, whose
        first frames miss its posed tag 0: 139 -> 233 of its frames placed)."""
        placed = [(o, link, T) for o, link in obs if (T := self._tag(o.tag_id, fr)) is not None]
        if not placed:
            order = sorted(obs, key=lambda ol: (bool(ol[0].ambiguous), ol[0].reprojection_error_px))
            for o, link in order:
                if (T_bt := self._tag(o.tag_id, fr, loose=True)) is not None:
                    placed = [(o, link, T_bt)]
                    break
        # ties go to a camera whose pose is a constant, then to the unambiguous, better view
        placed.sort(key=lambda p: (p[1].key >= 0, bool(p[0].ambiguous), p[0].reprojection_error_px))
        seen = [(o, self._T_world_cam(link, fr), T_bt) for o, link, T_bt in placed]
        cands = np.array([T_wc @ M @ inv_T(T_bt) for o, T_wc, T_bt in seen for M in _solutions(o)])
        if not len(cands):
            return None
        d = _disagreement([o for o, _, _ in seen], [(T_wc, T_bt) for _, T_wc, T_bt in seen], cands)
        turn = [  # a tie broken by the nearer turn from the prediction, then the better view
            0.0 if predicted is None else rotation_angle(predicted[:3, :3].T @ T[:3, :3])
            for T in cands
        ]
        tied = np.floor(d)  # within one unit of chi-square: as good (a single view's two poses)
        return cands[min(range(len(cands)), key=lambda n: (tied[n], turn[n], n))]

    def _observe(self, o: Observation, link: _Link, key: int, T_wb: np.ndarray, fr: _Frame) -> None:
        """One observation's factor: of its IPPE solutions the one whose rotation is nearer the
        tag's prediction (the body's initial pose of the frame and the tag's placed pose); a
        new tag placed from the body's pose (the better-fitting
        solution, or the one nearer its loose prior)."""
        T_wc = self._T_world_cam(link, fr)
        T_bt = self._tag(o.tag_id, fr)
        sols = _solutions(o)
        if T_bt is None:
            prior = self.bg.tag_priors.get(o.tag_id)
            T_bt = tag_on_body(inv_T(T_wb) @ T_wc, o, None if prior is None else prior[0])
            fr.insert(int(gtsam.symbol("t", o.tag_id)), T_bt)
            self._tag(o.tag_id, fr)  # its loose prior joins, if it has one
        R_pred = (inv_T(T_wc) @ T_wb @ T_bt)[:3, :3]
        n = min(range(len(sols)), key=lambda k: rotation_angle(R_pred.T @ sols[k][:3, :3]))
        cov = o.covariance if n == 0 else o.covariance_alt
        cov = o.covariance if cov is None else cov
        noise = robust(noise_from_covariance(cov), *self.kernel)
        keys = (link.key, key, int(gtsam.symbol("t", o.tag_id)))
        fr.graph.add(chain_factor(keys, (link.T_world_p1, link.T_p1_cam), sols[n], noise))
        self.counts["observations"] += 1

    def report(self) -> dict[str, Any]:
        """``report.json``'s ``bodies_online``: per body its frames with an online pose; the
        observations that entered the graph, those left out (no camera pose: the rig's frame
        not placed, or no extrinsic) and not placed (no placed tag of their body in the frame),
        the frames carried by a body's odometry alone; the seconds of its updates."""
        return {
            "frames": {n: len(t) for n, t in self.tracks.items()},
            **self.counts,
            "update_s": float(np.sum(self.update_ms)) / 1e3,
            **({"stopped_at_frame": self.stopped} if self.stopped is not None else {}),
        }


def _disagreement(
    obs: list[Observation], chains: list[tuple[np.ndarray, np.ndarray]], T_world_body: np.ndarray
) -> np.ndarray:
    """(N,) how far N candidate body poses are from the observations: per observation the
    squared Mahalanobis distance of its predicted ``T_cam_tag = T_world_cam^-1 T_world_body
    T_body_tag`` (``chains``: its ``(T_world_cam, T_body_tag)``) from its nearer IPPE solution,
    under that solution's covariance, in a Cauchy cost of scale :data:`DISAGREE_SCALE` (one
    wrong tag or camera outvoted by the others, yet a view a camera's rough extrinsic puts 2
    degrees off outweighed by one 100 degrees off, the other IPPE solution: the simulated block's
    seed 3 with cam1 calibrated from a rough guess), summed over the observations."""
    T_cw = inv_T_batch(np.array([T_wc for T_wc, _ in chains]))  # (S,4,4)
    T_bt = np.array([T for _, T in chains])
    Z = T_cw[None] @ T_world_body[:, None] @ T_bt[None]  # (N,S,4,4)
    best = np.full((len(T_world_body), len(obs)), np.inf)
    for s, o in enumerate(obs):
        for M, C in ((o.T_cam_tag, o.covariance), (o.T_cam_tag_alt, o.covariance_alt)):
            if M is None:
                continue
            r = se3_log_batch(inv_T(M)[None] @ Z[:, s])  # (N,6)
            W = np.linalg.inv(C if C is not None else o.covariance)
            best[:, s] = np.minimum(best[:, s], np.einsum("ni,ij,nj->n", r, W, r))
    return (DISAGREE_SCALE * np.log1p(best / DISAGREE_SCALE)).sum(axis=1)


def _tight(noise: gtsam.noiseModel.Gaussian) -> bool:
    """Whether a prior's sigmas are all up to ``TIGHT_TAG_PRIOR`` (rad and m)."""
    return bool(np.sqrt(np.diag(covariance_of(noise)).max()) <= TIGHT_TAG_PRIOR)


def _solutions(o: Observation) -> list[np.ndarray]:
    """The observation's IPPE solutions, the better-fitting first."""
    return [o.T_cam_tag] if o.T_cam_tag_alt is None else [o.T_cam_tag, o.T_cam_tag_alt]
