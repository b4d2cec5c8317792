"""The whole-graph Levenberg-Marquardt (backends/solve.py): with Python factors it runs around
GTSAM's linear algebra and reaches GTSAM's optimizer's solution."""

from __future__ import annotations

import gtsam
import numpy as np

from tagslam.backends.solve import has_python_factors, solve_graph
from tagslam.core.config import load_config


def _chain(n: int, custom: bool) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """``n`` poses along x, a prior on the first, noisy steps between neighbours (every third a
    Python factor when ``custom``), started 5 cm and 0.05 rad off."""
    rng = np.random.default_rng(7)
    noise = gtsam.noiseModel.Isotropic.Sigma(6, 0.01)
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    g.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(), noise))
    for i in range(n):
        v.insert(i, gtsam.Pose3.Expmap(np.r_[rng.normal(0, 0.05, 3), i + rng.normal(0, 0.05, 3)]))
    for i in range(n - 1):
        step = gtsam.Pose3.Expmap(np.r_[rng.normal(0, 0.01, 3), 1.0, 0.0, 0.0])
        if custom and i % 3 == 0:
            g.add(_between(i, i + 1, step, noise))
        else:
            g.add(gtsam.BetweenFactorPose3(i, i + 1, step, noise))
    return g, v


def _between(a: int, b: int, M: gtsam.Pose3, noise: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """``Log(M^-1 A^-1 B)`` as a Python factor, its Jacobians for right perturbations."""

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        A, B = values.atPose3(a), values.atPose3(b)
        P = A.between(B)
        e = gtsam.Pose3.Logmap(M.between(P))
        if H is not None:
            J = gtsam.Pose3.LogmapDerivative(e)
            H[0] = -J @ P.inverse().AdjointMap()
            H[1] = J
        return e

    return gtsam.CustomFactor(noise, [a, b], error)


def test_a_graph_with_python_factors_reaches_gtsams_solution() -> None:
    g, v = _chain(30, custom=True)
    assert has_python_factors(g) and not has_python_factors(_chain(5, custom=False)[0])
    b = load_config("default").backend
    ours = solve_graph(g, v, b)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(b.batch_max_iterations)
    theirs = gtsam.LevenbergMarquardtOptimizer(g, v, params).optimize()
    assert g.error(ours) < 1e-3 * g.error(v)
    assert abs(g.error(ours) - g.error(theirs)) < 1e-6 * max(g.error(theirs), 1.0)
    for i in range(30):
        d = gtsam.Pose3.Logmap(ours.atPose3(i).between(theirs.atPose3(i)))
        assert np.abs(d).max() < 1e-5


def test_a_damped_small_step_does_not_end_the_refinement() -> None:
    # x0 between two priors 2 m apart (a cost nothing lowers), x1 1 m from a prior of sigma
    # 1000 m (Hessian 1e-6, below the first lambda): its damped steps lower the cost by less
    # than the relative tolerance, and only a step taken with lambda down to 1e-6 ends it
    from tagslam.backends.reprojection import _SETTLED_LAMBDA, levenberg_marquardt
    from tagslam.backends.solve import _GraphProblem

    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    tight = gtsam.noiseModel.Isotropic.Sigma(6, 0.01)
    for x in (-1.0, 1.0):
        g.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(gtsam.Rot3(), np.array([x, 0, 0])), tight))
    g.add(gtsam.PriorFactorPose3(1, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1000.0)))
    v.insert(0, gtsam.Pose3())
    v.insert(1, gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 0, 0])))
    b = load_config("default").backend
    prob = _GraphProblem(g)
    ends = {}
    for settled in (1e10, _SETTLED_LAMBDA):
        out, *_ = levenberg_marquardt(prob, v, prob.cost(v), [0, 1], b, {}, settled_lambda=settled)  # type: ignore[arg-type]
        ends[settled] = float(np.linalg.norm(out.atPose3(1).translation()))
    assert ends[1e10] > 0.5  # stopped a few damped steps in
    assert ends[_SETTLED_LAMBDA] < 0.05
