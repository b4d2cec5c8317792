"""Distance and coordinate measurements as factors on the tag poses (isam2 and batch).

The measurements, their corner numbering and units are :mod:`tagslam.core.measurements`'
(TagSLAM's). Each is one ``gtsam.CustomFactor`` with a 1-D isotropic noise of its sigma (m), as
TagSLAM's expression factors (``GTSAMOptimizer::addDistanceMeasurement`` /
``addCoordinateMeasurement``):

* distance, on ``l<tag1>, l<tag2>``: ``r = |X2 - X1| - distance``;
* coordinate, on ``l<tag>``: ``r = direction . X - length``;

``X = T_world_tag c`` the corner ``c`` (tag frame) in the world. With GTSAM's right perturbation
``T Exp(xi)``, xi = [omega; v], ``dX/dxi = R [-[c]x, I]``, so the Jacobians are
``d^T R [-[c]x, I]`` (coordinate) and ``+-u^T R_k [-[c_k]x, I]`` with ``u = (X2 - X1)/|X2 - X1|``
(distance) (``tests/test_measurements.py::test_factor_jacobians_match_numerical``).

A measurement enters the graph once every tag it names is in the map (TagSLAM adds it once its
tags have poses: ``Measurements::tryAddToOptimizer``); it then stays in every later solve: the
final Levenberg-Marquardt passes and the corner refinement, which keeps every factor that is no
observation factor (``backends/reprojection.py``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable

import gtsam
import numpy as np

from tagslam.backends.factors import L
from tagslam.core.geometry import skew
from tagslam.core.measurements import (
    CoordinateMeasurement,
    DistanceMeasurement,
    MeasurementsConfig,
    corner_in_tag,
)

log = logging.getLogger(__name__)


def _point_and_jacobian(T: gtsam.Pose3, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``X = T c`` (world) and ``dX/dxi`` (3x6) for the right perturbation ``T Exp(xi)``."""
    R = T.rotation().matrix()
    J = np.empty((3, 6))
    J[:, :3] = -R @ skew(c)
    J[:, 3:] = R
    return R @ c + T.translation(), J


def distance_factor(
    key1: int, c1: np.ndarray, key2: int, c2: np.ndarray, distance: float, sigma: float
) -> gtsam.CustomFactor:
    """``|T2 c2 - T1 c1| = distance`` (m), sigma m, on the poses ``key1``, ``key2``."""
    c1, c2 = np.asarray(c1, dtype=float), np.asarray(c2, dtype=float)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        k1, k2 = this.keys()
        X1, J1 = _point_and_jacobian(values.atPose3(k1), c1)
        X2, J2 = _point_and_jacobian(values.atPose3(k2), c2)
        d = X2 - X1
        n = float(np.linalg.norm(d))
        if H is not None:
            u = d / n if n > 1e-12 else np.zeros(3)
            H[0] = -(u @ J1).reshape(1, 6)
            H[1] = (u @ J2).reshape(1, 6)
        return np.array([n - distance])

    noise = gtsam.noiseModel.Isotropic.Sigma(1, sigma)
    return gtsam.CustomFactor(noise, [key1, key2], error)


def coordinate_factor(
    key: int, c: np.ndarray, direction: np.ndarray, length: float, sigma: float
) -> gtsam.CustomFactor:
    """``direction . (T c) = length`` (m), sigma m, on the pose ``key``."""
    c, n = np.asarray(c, dtype=float), np.asarray(direction, dtype=float)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        X, J = _point_and_jacobian(values.atPose3(this.keys()[0]), c)
        if H is not None:
            H[0] = (n @ J).reshape(1, 6)
        return np.array([float(n @ X) - length])

    noise = gtsam.noiseModel.Isotropic.Sigma(1, sigma)
    return gtsam.CustomFactor(noise, [key], error)


def measurement_factor(
    m: DistanceMeasurement | CoordinateMeasurement, size_of: Callable[[int], float]
) -> gtsam.CustomFactor:
    """The factor of one measurement (checked by the configuration: its fields are set)."""
    if isinstance(m, DistanceMeasurement):
        assert m.tag1 is not None and m.tag2 is not None
        assert m.distance is not None and m.sigma is not None
        return distance_factor(
            L(m.tag1),
            corner_in_tag(m.corner1, size_of(m.tag1)),
            L(m.tag2),
            corner_in_tag(m.corner2, size_of(m.tag2)),
            m.distance,
            m.sigma,
        )
    assert m.tag is not None and m.length is not None and m.sigma is not None
    return coordinate_factor(
        L(m.tag), corner_in_tag(m.corner, size_of(m.tag)), np.array(m.direction), m.length, m.sigma
    )


def _tags_of(m: DistanceMeasurement | CoordinateMeasurement) -> set[int]:
    if isinstance(m, DistanceMeasurement):
        return {int(t) for t in (m.tag1, m.tag2) if t is not None}
    return {int(m.tag)} if m.tag is not None else set()


class PendingMeasurements:
    """The measurements not in the graph yet; :meth:`add_ready` adds those whose tags all are."""

    def __init__(self, cfg: MeasurementsConfig, size_of: Callable[[int], float]) -> None:
        self._size_of = size_of
        self.pending: list[DistanceMeasurement | CoordinateMeasurement] = [
            *cfg.distances,
            *cfg.coordinates,
        ]
        self.added = 0

    def add_ready(self, graph: gtsam.NonlinearFactorGraph, tags_in_graph: Iterable[int]) -> int:
        """Add to ``graph`` the factors of the pending measurements whose tags are all in
        ``tags_in_graph`` (their values in the graph or added with it); returns how many."""
        if not self.pending:
            return 0
        in_graph = set(tags_in_graph)
        ready = [m for m in self.pending if _tags_of(m) <= in_graph]
        for m in ready:
            graph.add(measurement_factor(m, self._size_of))
        if ready:
            self.pending = [m for m in self.pending if not _tags_of(m) <= in_graph]
            self.added += len(ready)
            log.debug("%d measurement(s) entered the graph", len(ready))
        return len(ready)

    def log_unused(self) -> None:
        """TagSLAM's ``printUnused``: the measurements a tag of which never entered the map."""
        if self.pending:
            log.warning(
                "measurement(s) %s not used: a tag they name is not in the map",
                ", ".join(m.name or "(unnamed)" for m in self.pending),
            )
