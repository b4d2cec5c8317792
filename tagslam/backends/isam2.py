"""The factor graph solved incrementally: one iSAM2 update per frame with only its new factors.

New robot poses and tags are initialised from the current estimate (see
:class:`~tagslam.backends.graph.GraphBuilder`), so what the backend reports after each frame is
what a robot running it live would have known at that moment; :meth:`finish` returns the
smoothed estimate of the whole run.
"""

from __future__ import annotations

import time

import gtsam
import numpy as np

from ..config import Config
from ..records import Estimates, TagSpec
from .base import FrameInput, FrameOutput
from .graph import GraphBuilder, L, X, explain_gtsam_error, safe_marginal


class ISAM2Backend:
    name = "isam2"

    def __init__(self, cfg: Config, tags: TagSpec) -> None:
        self._cfg = cfg
        self._builder = GraphBuilder(cfg, tags)
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(cfg.backend.relinearize_threshold)
        params.relinearizeSkip = cfg.backend.relinearize_skip
        params.setFactorization(cfg.backend.factorization.upper())
        self._isam = gtsam.ISAM2(params)

    def _estimate(self, key: int) -> np.ndarray:
        return self._isam.calculateEstimatePose3(key).matrix()

    def add_frame(self, inp: FrameInput) -> FrameOutput:
        t0 = time.perf_counter()
        ff = self._builder.add_frame(inp, self._estimate)
        if ff.T_world_robot_init is None:  # nothing was added to the graph
            return FrameOutput(inp.frame, None, _ms(t0), ff.new_tags, ff.status)
        try:
            self._isam.update(ff.graph, ff.values)
            T = self._estimate(X(inp.frame))
        except RuntimeError as exc:
            raise explain_gtsam_error(exc) from None
        return FrameOutput(inp.frame, T, _ms(t0), ff.new_tags, ff.status)

    def finish(self) -> Estimates:
        try:
            values = self._isam.calculateEstimate()
        except RuntimeError as exc:
            raise explain_gtsam_error(exc) from None
        error = float(self._isam.getFactorsUnsafe().error(values)) if values.size() else None

        def cov(tid: int) -> np.ndarray | None:
            if not self._cfg.backend.covariances:
                return None
            return safe_marginal(self._isam.marginalCovariance, L(tid), f"tag {tid}")

        return self._builder.estimates(values, error, cov)


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3
