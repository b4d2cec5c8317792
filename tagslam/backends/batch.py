"""The same factor graph solved once, offline, with Levenberg-Marquardt: the reference.

Initial values come from the same frame-by-frame initialisation as isam2 (each new tag from
the robot pose it was first seen from), without any intermediate optimisation.
"""

from __future__ import annotations

import time

import gtsam
import numpy as np

from ..config import Config
from ..records import Estimates, TagSpec
from .base import FrameInput, FrameOutput
from .graph import GraphBuilder, L, explain_gtsam_error, safe_marginal


class BatchBackend:
    name = "batch"

    def __init__(self, cfg: Config, tags: TagSpec) -> None:
        self._cfg = cfg
        self._builder = GraphBuilder(cfg, tags)
        self._graph = gtsam.NonlinearFactorGraph()
        self._initial = gtsam.Values()
        self.solve_ms = 0.0

    def _estimate(self, key: int) -> np.ndarray:
        return self._initial.atPose3(key).matrix()

    def add_frame(self, inp: FrameInput) -> FrameOutput:
        t0 = time.perf_counter()
        ff = self._builder.add_frame(inp, self._estimate)
        self._graph.push_back(ff.graph)
        self._initial.insert(ff.values)
        return FrameOutput(inp.frame, ff.T_world_robot_init, _ms(t0), ff.new_tags, ff.status)

    def finish(self) -> Estimates:
        t0 = time.perf_counter()
        if self._initial.size() == 0:
            return self._builder.estimates(self._initial, None, lambda tid: None)
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self._cfg.backend.batch_max_iterations)
        try:
            result = gtsam.LevenbergMarquardtOptimizer(self._graph, self._initial, params).optimize()
            marginals = gtsam.Marginals(self._graph, result) if self._cfg.backend.covariances else None
        except RuntimeError as exc:
            raise explain_gtsam_error(exc) from None
        self.solve_ms = _ms(t0)

        def cov(tid: int) -> np.ndarray | None:
            if marginals is None:
                return None
            return safe_marginal(marginals.marginalCovariance, L(tid), f"tag {tid}")

        return self._builder.estimates(result, float(self._graph.error(result)), cov)


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3
