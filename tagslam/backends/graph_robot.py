"""Where a frame's robot is, and which of its observations of map tags enter the graph.

Each observation of a tag of the map gives a robot-pose hypothesis (both IPPE solutions where
the gate is on or the pose is ambiguous), odometry one more; the frame is placed by their
consensus (:func:`~tagslam.backends.gate.consensus`), and the observations outside it are
rejected by the chi-square gate, as are those that are another map tag misread. The gate's map
uncertainty is each tag's marginal covariance, refreshed every ``marginal_refresh_frames``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

from tagslam.backends.base import FrameInput
from tagslam.backends.factors import L, X
from tagslam.backends.gate import Consensus, Hypothesis, consensus, robot_from_tag
from tagslam.backends.graph_state import BuilderState, camera_in_world
from tagslam.core.geometry import rotation_angle
from tagslam.core.records import Observation

log = logging.getLogger(__name__)


class RobotPlacement(BuilderState):
    """The robot pose of a frame and the gate of its observations of map tags (a mixin of
    :class:`~tagslam.backends.graph.GraphBuilder`)."""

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

    def _robot_hypotheses(
        self, o: Observation, estimate: Callable[[int], np.ndarray], index: int, both: bool
    ) -> list[Hypothesis]:
        """The robot pose ``o``'s measured solution implies (and with ``both`` its other one's,
        where it has one); ``index`` is ``o``'s in the frame's observations of map tags."""
        T_tag, C_tag = self._tag_estimate(o.tag_id, estimate), self._tag_covariance(o.tag_id)
        # each solution's excess chi-square over the other's: 4 corners, pixel_sigma each
        excess = 4.0 * (o.reprojection_error_alt_px**2 - o.reprojection_error_px**2)
        excess /= self.cfg.observation.pixel_sigma**2
        m0, m1 = (max(-excess, 0.0), max(excess, 0.0)) if np.isfinite(excess) else (0.0, None)
        out = [
            Hypothesis(
                *robot_from_tag(T_tag, C_tag, o.T_robot_tag, o.covariance), o.tag_id, index, 0, m0
            )
        ]
        T_alt, C_alt = (o.T_robot_tag_alt, o.covariance_alt) if both else (None, None)
        if T_alt is not None and C_alt is not None:
            out.append(
                Hypothesis(*robot_from_tag(T_tag, C_tag, T_alt, C_alt), o.tag_id, index, 1, m1)
            )
        return out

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
                hyps,
                self._chi2,
                b.gate_max_slip_m,
                b.gate_max_slip_deg,
                prefer_best=not flagged,
                mutual=b.gate_mutual,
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

    def _confirmed_by_tags(self, inp: FrameInput, estimate: Callable[[int], np.ndarray]) -> bool:
        """Whether two or more of the frame's observations of map tags agree on its robot pose
        (their consensus holds two sources or more); changes nothing. One view's best-fitting
        solution alone can be the mirror: such a frame is revisited after those the map
        confirms (:meth:`~tagslam.backends.graph.GraphBuilder.revisit`)."""
        in_map = [o for o in inp.observations if o.tag_id in self.tags_in_graph]
        if len(in_map) < 2:
            return False
        hyps = []
        for i, o in enumerate(in_map):
            hyps += self._robot_hypotheses(
                o, estimate, i, o.covariance_alt is not None and (o.ambiguous or self._gate_on)
            )
        b = self.cfg.backend
        c = consensus(
            hyps,
            self._chi2,
            b.gate_max_slip_m,
            b.gate_max_slip_deg,
            prefer_best=not any(o.ambiguous for o in in_map),
            mutual=b.gate_mutual,
        )
        return c is not None and len(c.solutions) >= 2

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
                other = self._tag_at(p, o.tag_size, estimate, camera_in_world(T_world_robot, o))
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
