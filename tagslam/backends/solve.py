"""Levenberg-Marquardt over a whole factor graph: the polish of isam2 and batch's solve.

GTSAM's optimizers hand each Python factor (``gtsam.CustomFactor``: a calibrated camera's
observation, a distance or coordinate measurement) a copy of the whole ``Values`` at every call,
so their cost grows with the number of variables times the number of such factors: TagSLAM's
test_5 (2,735 variables, 20,095 camera factors) spent 68 s in three iterations of GTSAM's
Levenberg-Marquardt. A graph that holds them is solved here instead by the corner refinement's
Levenberg-Marquardt (:func:`tagslam.backends.reprojection.levenberg_marquardt`, GTSAM's damping
and schedule) around GTSAM's linearisation and elimination, whose ``Values`` are Python's own
and are not copied: test_5's in 3.2 s, to the same cost within 1e-13. A graph without them is
solved by GTSAM's optimizer as before. ``tests/test_solve.py``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, cast

import gtsam

from tagslam.backends.reprojection import levenberg_marquardt
from tagslam.core.config import BackendConfig


def has_python_factors(graph: gtsam.NonlinearFactorGraph) -> bool:
    """Whether ``graph`` holds a ``gtsam.CustomFactor``."""
    return any(isinstance(graph.at(i), gtsam.CustomFactor) for i in range(graph.size()))


class _GraphProblem:
    """A factor graph as :func:`~tagslam.backends.reprojection.levenberg_marquardt` takes it."""

    def __init__(self, graph: gtsam.NonlinearFactorGraph) -> None:
        self.graph = graph

    def cost(self, values: gtsam.Values) -> float:
        return float(self.graph.error(values))

    def linearize(self, values: gtsam.Values) -> gtsam.GaussianFactorGraph:
        return self.graph.linearize(values)


def solve_graph(
    graph: gtsam.NonlinearFactorGraph, start: gtsam.Values, b: BackendConfig
) -> gtsam.Values:
    """Levenberg-Marquardt over ``graph`` from ``start``, at most ``b.batch_max_iterations``
    iterations, stopping at GTSAM's relative decrease of 1e-5 (see the module docstring for
    which one runs). GTSAM's errors are raised as they come (RuntimeError) or explained
    (:class:`~tagslam.core.errors.GraphError`)."""
    if not has_python_factors(graph):
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(b.batch_max_iterations)
        return gtsam.LevenbergMarquardtOptimizer(graph, start, params).optimize()
    values = gtsam.Values(start)
    schedule = dataclasses.replace(
        b, corners_max_iterations=b.batch_max_iterations, corners_relative_tolerance=1e-5
    )
    problem = _GraphProblem(graph)
    keys = [int(k) for k in values.keys()]
    lm = cast(Any, levenberg_marquardt)  # it needs only cost() and linearize()
    out, _, _, _ = lm(problem, values, problem.cost(values), keys, schedule, {})
    return cast(gtsam.Values, out)
