"""Boards in the factor graph: a pose per board, every tag of it tied to that pose by its layout.

A board (``tags.boards``, :class:`~tagslam.core.config.BoardConfig`) has the variable
``b<index>``, ``T_world_board``, and one ``BetweenFactorPose3(b, l_tag, T_board_tag)`` per tag,
of the layout's sigmas. It is placed when the first of its tags joins the map (as the anchor,
or from its agreeing sightings, :mod:`~tagslam.backends.graph_tags`): ``T_world_board =
T_world_tag T_board_tag^-1``, and every other tag of it joins at once at ``T_world_board
T_board_tag``, so the next frames that see any of them are placed by them (a few views of a few
tags place the whole board), and a tag of it never seen is in the map at its layout place. The
sightings of its tags that were waiting on probation enter the graph where they agree with the
board, and are held back (to be readmitted at the end) where they do not.
``tests/test_boards.py`` checks a synthetic board and TagSLAM's test_24.
"""

from __future__ import annotations

import logging

import gtsam
import numpy as np

from tagslam.backends.boards import B
from tagslam.backends.factors import L, noise_from_sigmas, pose3
from tagslam.backends.graph_state import BuilderState
from tagslam.core.geometry import adjoint, inv_T, se3_log

log = logging.getLogger(__name__)


class BoardTags(BuilderState):
    """Boards joining the map (a mixin of :class:`~tagslam.backends.graph.GraphBuilder`)."""

    def _join_board(
        self, tag_id: int, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values
    ) -> list[int]:
        """``tag_id`` has just joined the map (its initial pose in ``_T_new``): if it is on a
        board not placed yet, the board is placed from it and its other tags join. Returns
        those tags."""
        boards = self._boards
        b = boards.board_of.get(tag_id)
        if b is None or b in boards.placed:
            return []
        layout = boards.layouts[b]
        T_board_first = layout[tag_id]
        T_world_board = self._T_new[tag_id] @ inv_T(T_board_first)
        values.insert(B(b), pose3(T_world_board))
        boards.placed.add(b)
        C_first = self._C_tag_init.get(tag_id, np.zeros((6, 6)))
        joined = []
        for tid, T_board_tag in layout.items():
            s_rot, s_trans = boards.sigmas[b][tid]
            graph.add(
                gtsam.BetweenFactorPose3(
                    B(b), L(tid), pose3(T_board_tag), noise_from_sigmas(s_rot, s_trans)
                )
            )
            if tid == tag_id or tid in self.tags_in_graph:
                continue
            T_world_tag = T_world_board @ T_board_tag
            values.insert(L(tid), pose3(T_world_tag))
            self.tags_in_graph.add(tid)
            self._placed_at(tid, T_world_tag[:3, 3])
            self._T_new[tid] = T_world_tag
            # the first tag's uncertainty carried over the layout, plus both tags' layout noise
            Ad = adjoint(inv_T(inv_T(T_board_first) @ T_board_tag))
            s2 = np.diag([s_rot**2] * 3 + [s_trans**2] * 3)
            self._C_tag_init[tid] = Ad @ C_first @ Ad.T + 2.0 * s2
            joined.append(tid)
        log.info(
            "%s placed from tag %d: %d more of its tags join the map",
            boards.names[b],
            tag_id,
            len(joined),
        )
        self._board_sightings(joined, graph)
        return joined

    def _board_sightings(self, joined: list[int], graph: gtsam.NonlinearFactorGraph) -> None:
        """The sightings on probation of the tags that joined with a board: each enters the
        graph by the solution that agrees with the board (the chi-square gate under the
        sighting's covariance, the board tag's and the gate's floor), or is held back."""
        for tid in joined:
            for o, s in self.probation.pop(tid, []):
                T_world_tag = self._T_new[tid]
                d2 = []
                for T_cand, C_cand in s.candidates:
                    e = se3_log(inv_T(T_cand) @ T_world_tag)
                    C = C_cand + self._C_tag_init[tid] + self._floor
                    try:
                        d2.append(float(e @ np.linalg.solve(C, e)))
                    except np.linalg.LinAlgError:
                        d2.append(float("inf"))
                k = int(np.argmin(d2))
                if d2[k] < self._chi2:
                    self._add_observation(graph, o.flipped() if k else o)
                    self._accepted_frames.setdefault(tid, []).append(s.frame)
                else:
                    self._count("first_sighting_rejected")
                    self.gate["first_sightings_rejected"] += 1
                    self._rejected_obs.append((o, "first_sighting_rejected"))

    def _unplace_boards(self) -> None:
        """Boards none of whose tags is in the map (the frame that placed them was not)."""
        b = self._boards
        b.placed = {i for i in b.placed if any(t in self.tags_in_graph for t in b.layouts[i])}
