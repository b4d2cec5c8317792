"""Tags entering the map: the anchor and the known tags by their priors, the others from
sightings that agree.

A tag not in the map yet is kept on probation until ``backend.new_tag_sightings`` sightings of
it from different frames agree on its pose; a sighting where a tag of the map already is (within
half a tag) is another tag's quad misread and rejected. At the end of a run without odometry,
the tags seen from one frame only join from it (:meth:`NewTags.flush`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import gtsam
import numpy as np

from tagslam.backends.base import FrameInput, anchor_pose, pick_anchor
from tagslam.backends.factors import FrameFactors, L, X, noise_from_sigmas, pose3, robust
from tagslam.backends.gate import decides, placing_sightings, sighting_of
from tagslam.backends.graph_boards import BoardTags
from tagslam.backends.graph_state import camera_in_world
from tagslam.core.records import Observation

log = logging.getLogger(__name__)

PROBATION_MAX = 20  # sightings of a tag not in the map kept while they disagree
ANCHOR_WINDOW = 5  # frames with tags an anchor waits for a tag seen twice


class NewTags(BoardTags):
    """Tags joining the map (a mixin of :class:`~tagslam.backends.graph.GraphBuilder`)."""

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
            new_tags += [anchor.tag_id, *self._join_board(anchor.tag_id, graph, values)]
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
        for o in new:
            self._put_on_probation(o, frame, T_init, C_init, estimate)
        added = []
        for tid in sorted({o.tag_id for o in new} & set(self.probation)):
            if tid not in self.probation:  # joined with its board meanwhile
                continue
            members = self._placing_members(tid)
            if members is not None:
                self._place_from_sightings(tid, members, graph, values)
                added += [tid, *self._join_board(tid, graph, values)]
        return added

    def _put_on_probation(
        self,
        o: Observation,
        frame: int,
        T_init: np.ndarray,
        C_init: np.ndarray,
        estimate: Callable[[int], np.ndarray],
    ) -> None:
        """Keep the sighting ``o`` makes from the frame placed at ``T_init`` (covariance
        ``C_init``), unless it puts the tag where a tag of the map is (a wrong id)."""
        # both IPPE solutions, as the gate of map tags does: a far view's best one can be the
        # mirror (seen: a clean first sighting 97 degrees off, 0.70 px against 0.90)
        sighting = sighting_of(o, frame, T_init, C_init, both=o.ambiguous or self._gate_on)
        other = (
            self._tag_at(
                sighting.candidates[0][0][:3, 3], o.tag_size, estimate, camera_in_world(T_init, o)
            )
            if self._gate_on
            else None
        )
        if other is not None:
            self._count("same_place_as_other_tag")
            self.gate["first_sightings_rejected"] += 1
            log.debug("frame %d: tag %d seen where tag %d is: rejected", frame, o.tag_id, other)
            return
        self.ambiguity["ambiguous"] += int(o.ambiguous)
        self.probation.setdefault(o.tag_id, []).append((o, sighting))

    def _placing_members(self, tag_id: int) -> list[tuple[int, int]] | None:
        """The sightings on probation that place the tag now, as ``[(sighting, solution), ...]``
        (:func:`~tagslam.backends.gate.placing_sightings`; the last one alone where one clear
        sighting is enough), or None; then only the ``PROBATION_MAX`` latest are kept."""
        need = self.cfg.backend.new_tag_sightings
        entries = self.probation[tag_id]
        sightings = [s for _, s in entries]
        if need == 1 and not any(s.ambiguous for s in sightings):
            return [(len(entries) - 1, 0)]
        members = placing_sightings(sightings, self._chi2, need, self._misfit_tol)
        if members is None and len(entries) > PROBATION_MAX:
            self._count("first_sighting_rejected", len(entries) - PROBATION_MAX)
            self.gate["first_sightings_rejected"] += len(entries) - PROBATION_MAX
            del entries[: len(entries) - PROBATION_MAX]
        return members

    def _place_from_sightings(
        self,
        tag_id: int,
        members: list[tuple[int, int]],
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
    ) -> None:
        """The tag joins the map from its agreeing sightings ``members`` (``(index on
        probation, solution)``): their observations enter the graph, the others are rejected."""
        entries = self.probation[tag_id]
        sightings = [s for _, s in entries]
        # placed from a sighting by its best-fitting solution (or a flagged one): those decide
        ref, sol = next(
            ((k, b) for k, b in members if decides(sightings[k], b, self._misfit_tol)),
            members[0],
        )
        self._admit_tag(tag_id, *sightings[ref].candidates[sol], values)
        if len(entries) > 1 or self.cfg.backend.new_tag_sightings > 1:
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
            self._accepted_frames.setdefault(tag_id, []).append(s.frame)
        del self.probation[tag_id]

    def _admit_tag(
        self, tag_id: int, T_world_tag: np.ndarray, C_tag: np.ndarray, values: gtsam.Values
    ) -> None:
        """A tag joins the map at ``T_world_tag``, its covariance ``C_tag`` carried from the
        sighting that placed it (6x6, [rot; trans])."""
        values.insert(L(tag_id), pose3(T_world_tag))
        self.tags_in_graph.add(tag_id)
        self._placed_at(tag_id, T_world_tag[:3, 3])
        self._T_new[tag_id] = T_world_tag
        self._C_tag_init[tag_id] = C_tag

    def _anchor_at_end(self) -> FrameFactors | None:
        """The anchor, by the rule of :meth:`_place_priors`, from the first kept frame with a
        clear observation of it; None when there is none."""
        for frame in sorted(self.pending):
            obs = tuple(o for o in self.pending[frame][0].observations if not o.ambiguous)
            anchor = pick_anchor(obs, self.cfg.anchor.tag_id, best_constrained=True)
            if anchor is None:
                continue
            graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            self._T_new = {}
            self.anchor_tag = anchor.tag_id
            a = self.cfg.anchor
            pose = anchor_pose(self.cfg, anchor.tag_id)
            self._add_tag_prior(
                graph, values, anchor.tag_id, pose, a.sigma_rot, a.sigma_trans, "none"
            )
            added = [anchor.tag_id, *self._join_board(anchor.tag_id, graph, values)]
            log.info(
                "map anchored at tag %d (frame %d) at the end of the run", anchor.tag_id, frame
            )
            return FrameFactors(graph, values, np.eye(4), new_tags=added, status="flushed")
        return None

    def flush(self, estimate: Callable[[int], np.ndarray]) -> FrameFactors | None:
        """At the end of the run: the tags still on probation whose sightings never disagreed
        (seen from one placed frame only: photos of a table, say) join the map from their
        best-constrained sighting, unless a tag of the map is where it puts them; ambiguous or
        disagreeing ones stay out, and so does every one of a run with odometry. The caller then
        revisits the kept frames they place, and flushes again. A run that ended before any
        anchor (fewer than ANCHOR_WINDOW frames with tags, none repeated: one photo of a board)
        is anchored first, at its first kept frame
        (tests/test_backends.py::test_a_single_photo_is_anchored_at_the_end)."""
        if self.anchor_tag is None and not self._known and self.pending:
            return self._anchor_at_end()
        if self._last_odom is not None and not self.cfg.odometry.at_rest:
            # a robot with odometry films each tag from many frames: one seen from a single frame
            # is far likelier a misread id than a tag (measured: the simulator's wrong ids);
            # TagSLAM's fake odometry (at_rest) is no such robot
            return None
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        self._T_new = {}
        added = []
        for tid in sorted(self.probation):
            if tid not in self.probation:  # joined with its board meanwhile
                continue
            entries = self.probation[tid]
            if any(s.ambiguous for _, s in entries) or len({s.frame for _, s in entries}) > 1:
                continue
            o, s = min(entries, key=lambda e: float(np.trace(e[1].candidates[0][1][3:, 3:])))
            T_tag, C_tag = s.candidates[0]
            T_world_robot = estimate(X(s.frame))  # the frame as it is now, as the map is
            p = (T_world_robot @ o.T_robot_tag)[:3, 3]
            other = (
                self._tag_at(p, o.tag_size, estimate, camera_in_world(T_world_robot, o))
                if self._gate_on
                else None
            )
            if other is not None:  # where a tag of the map is now: a wrong id
                self._count("same_place_as_other_tag", len(entries))
                self.gate["first_sightings_rejected"] += len(entries)
                del self.probation[tid]
                continue
            self._admit_tag(tid, T_tag, C_tag, values)
            for o, s in entries:
                self._add_observation(graph, o)
                self._accepted_frames.setdefault(tid, []).append(s.frame)
            del self.probation[tid]
            added += [tid, *self._join_board(tid, graph, values)]
        if not added:
            return None
        log.info(
            "tag(s) %s seen from one frame only: placed from it at the end",
            ", ".join(map(str, added)),
        )
        return FrameFactors(graph, values, np.eye(4), new_tags=added, status="flushed")
