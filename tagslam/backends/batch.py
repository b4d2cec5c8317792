"""The same factor graph solved offline with Levenberg-Marquardt: the reference.

Initial values come from the same frame-by-frame initialisation as isam2 (each new robot pose
from the best-constrained tag in view, each new tag from the robot pose it was first seen
from). Chained over a whole run that is the paper's method, and LM started there can settle in
a wrong minimum (seen: a loop driven twice, 82 cm tag map error against isam2's 7 cm). So the
graph is re-solved whenever it has grown by ``RESOLVE_GROWTH`` since the last solve, and new
variables are initialised from the latest solution; the total cost stays a small multiple of
the final solve (a geometric series).
"""

from __future__ import annotations

import time
from collections.abc import Iterable

import gtsam
import numpy as np

from tagslam.backends.base import FrameInput, FrameOutput
from tagslam.backends.factors import explain_gtsam_error, safe_marginal, with_final_kernels
from tagslam.backends.graph import GraphBuilder
from tagslam.backends.graph_views import (
    cached_tag_covariances,
    frame_decisions,
    live_robot_poses,
    live_tags,
)
from tagslam.backends.reprojection import CornerRefinement, refine_if_corners
from tagslam.backends.singular import check_map_frame
from tagslam.backends.solve import solve_graph
from tagslam.core.config import Config
from tagslam.core.records import Estimates, Observation, TagSpec

RESOLVE_MIN_FRAMES = 20
RESOLVE_GROWTH = 1.25


class BatchBackend:
    name = "batch"

    def __init__(self, cfg: Config, tags: TagSpec) -> None:
        check_map_frame(cfg)
        self._cfg = cfg
        self._builder = GraphBuilder(cfg, tags)
        self._graph = gtsam.NonlinearFactorGraph()
        self._initial = gtsam.Values()
        self._next_solve = RESOLVE_MIN_FRAMES
        self._frames = 0
        # backend.factor_model 'corners': the camera models by name (the caller sets them), for
        # the corner refinement at the end (backends/reprojection.py)
        self.cameras: dict = {}
        self.small_tags: list = []  # (Detection, size m): backend.corners_small_tags
        self.refined: CornerRefinement | None = None  # the corner refinement (bodies.joint)
        # FrameOutput.used/rejected filled in (the pipeline sets it when a viewer streams)
        self.report_decisions = False
        self.corner_refinement: dict = {}

    def _estimate(self, key: int) -> np.ndarray:
        return self._initial.atPose3(key).matrix()

    def add_frame(self, inp: FrameInput) -> FrameOutput:
        t0 = time.perf_counter()
        n_used = len(self._builder.used_observations)
        ff = self._builder.add_frame(inp, self._estimate)
        used: tuple[Observation, ...] = ()
        rejected: tuple[tuple[Observation, str], ...] = ()
        # for a viewer: read before revisit() changes them, and left out of the update's time
        if self.report_decisions:
            t_d = time.perf_counter()
            used, rejected = frame_decisions(self._builder, inp, ff, n_used)
            t0 += time.perf_counter() - t_d
        self._graph.push_back(ff.graph)
        self._initial.insert(ff.values)
        if ff.new_tags or self._builder.extrinsics.take_revisit():  # frames these now place
            for _, old in self._builder.revisit(self._estimate):
                self._graph.push_back(old.graph)
                self._initial.insert(old.values)
        if ff.T_world_robot_init is not None:
            self._frames += 1
            if self._frames >= self._next_solve:
                self._initial = self._solve()
                self._next_solve = int(self._frames * RESOLVE_GROWTH) + 1
        return FrameOutput(
            inp.frame, ff.T_world_robot_init, _ms(t0), ff.new_tags, ff.status, used, rejected
        )

    # --- what a viewer may ask between frames (base.LiveEstimates): the latest solution, with
    # the poses added since initialised from it; changes nothing -------------------------------

    def current_tags(self, ids: Iterable[int] | None = None) -> dict[int, np.ndarray]:
        return live_tags(self._builder, self._estimate, ids)

    def current_robot_poses(self, frames: Iterable[int] | None = None) -> dict[int, np.ndarray]:
        return live_robot_poses(self._builder, self._estimate, frames)

    def current_tag_covariances(self) -> dict[int, np.ndarray]:
        return cached_tag_covariances(self._builder)

    def current_graph_error(self) -> float | None:
        return float(self._graph.error(self._initial)) if self._initial.size() else None

    def _solve(self) -> gtsam.Values:
        try:
            return solve_graph(self._graph, self._initial, self._cfg.backend)
        except RuntimeError as exc:
            raise explain_gtsam_error(exc) from None

    def _flush(self) -> None:
        """What joins at the end of the run (:meth:`GraphBuilder.end_of_run`)."""
        for _, ff in self._builder.end_of_run(self._estimate):
            self._graph.push_back(ff.graph)
            self._initial.insert(ff.values)

    def finish(self) -> Estimates:
        self._flush()
        self._builder.uncalibrated_at_end()
        if self._initial.size() == 0:
            return self._builder.estimates(self._initial, None, lambda key, what: None)
        try:
            result = self._solve()
            self._graph, turned_values, turned = self._builder.turned_over(self._graph, result)
            if turned:  # tags that entered flipped: solved again with them turned over
                self._initial = turned_values
                result = self._solve()
            # a redescending kernel, from the converged estimate (after turned_over, which
            # rebuilds factors with the building kernel)
            if self._builder.readmitted(self._graph, result):
                # observations the gate rejected as they came, taken back: solved with them
                self._initial = result
                result = self._solve()
            final = with_final_kernels(self._graph, self._cfg.backend)
            if final is not self._graph:
                self._graph, self._initial = final, result
                result = self._solve()
            pose_cov = self._cfg.backend.covariances and not (
                self._cfg.backend.factor_model == "corners" and self.cameras
            )
            marginals = gtsam.Marginals(self._graph, result) if pose_cov else None
        except RuntimeError as exc:
            raise explain_gtsam_error(exc) from None

        def cov(key: int, what: str) -> np.ndarray | None:
            if marginals is None:
                return None
            return safe_marginal(marginals.marginalCovariance, key, what)

        refined = refine_if_corners(
            self._cfg,
            self._graph,
            result,
            self._builder.corner_observations(result),
            self.cameras,
            self._builder.extrinsics.keys(),
            self.small_tags,
            reselect=self._builder.corner_observations,
        )
        self.refined = refined
        if refined is None:
            return self._builder.estimates(result, float(self._graph.error(result)), cov)
        self.corner_refinement = refined.info
        fn = refined.marginal_covariance

        def corner_cov(key: int, what: str) -> np.ndarray | None:
            return (
                safe_marginal(fn, key, what)
                if fn is not None and self._cfg.backend.covariances
                else None
            )

        est = self._builder.estimates(refined.values, refined.error, corner_cov)
        est.polish = {"corner_refinement": refined.info}
        est.corners_used = set(refined.used)
        return est


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3
