"""Measurements of the map: distances between tag corners and coordinates of one corner.

They are TagSLAM's ``distance_measurements`` and ``coordinate_measurements`` (and its
``plane_measurements``, which are coordinate measurements of tag centres), with TagSLAM's corner
numbering and units:

* a tag's corners are numbered as TagSLAM numbers them (its ``Tag::getObjectCorner`` and the
  "Measurements" page of its docs): in the tag frame (origin at the centre of the black square,
  x right, y up, z out of the face: tagslam's tag frame and TagSLAM's alike), corner 0 is
  ``(-s/2, -s/2)`` (bottom left), 1 ``(s/2, -s/2)``, 2 ``(s/2, s/2)``, 3 ``(-s/2, s/2)``,
  counter-clockwise seen from the front; -1 is the centre. ``s`` is the tag's size (m);
* a corner in the world is ``T_world_tag @ corner_in_tag``;
* a distance measurement says ``|X2 - X1| = distance`` (m) for two corners of two tags; a
  coordinate measurement says ``direction . X = length`` (m) for one corner, ``direction`` a unit
  vector of the world frame;
* ``sigma`` (m, TagSLAM's ``noise``) is the standard deviation of that one number.

The graph backends turn them into factors on the tag poses (:mod:`tagslam.backends.measurements`);
:func:`diagnostics` is TagSLAM's ``distance_diagnostics.txt`` / ``coordinate_diagnostics.txt``:
per measurement, measured against optimised, and the factor's error.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tagslam.core.errors import ConfigError

CORNERS = (-1, 0, 1, 2, 3)  # TagSLAM's corner numbers; -1: the centre
# TagSLAM's corners of a tag of edge 1 m, by number 0..3 (x right, y up); the centre is -1
_UNIT_CORNERS = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]])
UNIT_TOLERANCE = 1e-5  # TagSLAM refuses a direction whose norm is farther than this from 1


@dataclass
class DistanceMeasurement:
    """``|corner corner2 of tag2 - corner corner1 of tag1| = distance`` (world, m), sigma m."""

    name: str = ""
    tag1: int | None = None
    corner1: int = 0
    tag2: int | None = None
    corner2: int = 0
    distance: float | None = None
    sigma: float | None = None


@dataclass
class CoordinateMeasurement:
    """``direction . (corner corner of tag, world) = length`` (m), sigma m."""

    name: str = ""
    tag: int | None = None
    corner: int = 0
    direction: list[float] = field(default_factory=lambda: [0.0, 0.0, 1.0])
    length: float | None = None
    sigma: float | None = None


@dataclass
class MeasurementsConfig:
    """The ``measurements`` section: distances and coordinates (see the module docstring)."""

    distances: list[DistanceMeasurement] = field(default_factory=list)
    coordinates: list[CoordinateMeasurement] = field(default_factory=list)

    def tag_ids(self) -> set[int]:
        """Every tag a measurement names."""
        ids = {int(t) for d in self.distances for t in (d.tag1, d.tag2) if t is not None}
        return ids | {int(c.tag) for c in self.coordinates if c.tag is not None}


def corner_in_tag(corner: int, size: float) -> np.ndarray:
    """The tag-frame point (m) of TagSLAM's corner ``corner`` (0..3, -1 the centre)."""
    if corner == -1:
        return np.zeros(3)
    return _UNIT_CORNERS[corner] * size


def corner_in_world(T_world_tag: np.ndarray, corner: int, size: float) -> np.ndarray:
    p = corner_in_tag(corner, size)
    return np.asarray(T_world_tag)[:3, :3] @ p + np.asarray(T_world_tag)[:3, 3]


def check_measurements(m: MeasurementsConfig, ignored: Collection[int] = ()) -> None:
    """ConfigError naming the first measurement that cannot be used."""
    for i, d in enumerate(m.distances):
        where = f"measurements.distances[{i}]" + (f" ({d.name})" if d.name else "")
        if d.tag1 is None or d.tag2 is None or d.distance is None or d.sigma is None:
            raise ConfigError(f"{where}: needs tag1, tag2, distance and sigma")
        _check_corner(d.corner1, f"{where}.corner1")
        _check_corner(d.corner2, f"{where}.corner2")
        if d.tag1 == d.tag2:
            raise ConfigError(f"{where}: tag1 and tag2 are both tag {d.tag1}: its size fixes that")
        if not d.distance >= 0:
            raise ConfigError(f"{where}.distance: must be 0 or more, got {d.distance}")
        _check_sigma_and_tags(d.sigma, (d.tag1, d.tag2), ignored, where)
    for i, c in enumerate(m.coordinates):
        where = f"measurements.coordinates[{i}]" + (f" ({c.name})" if c.name else "")
        if c.tag is None or c.length is None or c.sigma is None:
            raise ConfigError(f"{where}: needs tag, length and sigma")
        _check_corner(c.corner, f"{where}.corner")
        if len(c.direction) != 3 or abs(float(np.linalg.norm(c.direction)) - 1) > UNIT_TOLERANCE:
            raise ConfigError(f"{where}.direction: must be a unit vector [x, y, z]")
        _check_sigma_and_tags(c.sigma, (c.tag,), ignored, where)


def _check_corner(corner: int, where: str) -> None:
    if corner not in CORNERS:
        raise ConfigError(f"{where}: TagSLAM's corners are 0..3 (-1: the centre), got {corner}")


def _check_sigma_and_tags(
    sigma: float, tags: tuple[int, ...], ignored: Collection[int], where: str
) -> None:
    if not sigma > 0:
        raise ConfigError(f"{where}.sigma: must be positive, got {sigma}")
    for t in tags:
        if t in ignored:
            raise ConfigError(f"{where}: tag {t} is in tags.ignore")


def measured_and_optimised(
    m: DistanceMeasurement | CoordinateMeasurement,
    T_world_tag: Mapping[int, np.ndarray],
    size_of: Callable[[int], float],
) -> tuple[float, float | None]:
    """The measured value and the one the map gives (None: a tag of it is not in the map)."""
    if isinstance(m, DistanceMeasurement):
        assert m.tag1 is not None and m.tag2 is not None and m.distance is not None
        if m.tag1 not in T_world_tag or m.tag2 not in T_world_tag:
            return m.distance, None
        X1 = corner_in_world(T_world_tag[m.tag1], m.corner1, size_of(m.tag1))
        X2 = corner_in_world(T_world_tag[m.tag2], m.corner2, size_of(m.tag2))
        return m.distance, float(np.linalg.norm(X2 - X1))
    assert m.tag is not None and m.length is not None
    if m.tag not in T_world_tag:
        return m.length, None
    X = corner_in_world(T_world_tag[m.tag], m.corner, size_of(m.tag))
    return m.length, float(np.dot(m.direction, X))


def diagnostics(
    m: MeasurementsConfig,
    T_world_tag: Mapping[int, np.ndarray],
    size_of: Callable[[int], float],
) -> list[dict[str, Any]]:
    """TagSLAM's measurement diagnostics, one row per measurement: ``name``, ``kind``
    (distance | coordinate), ``tags``, ``corners``, ``measured`` and ``optimised`` (m),
    ``diff`` (optimised - measured, m), ``error`` (the factor's error ``0.5 (diff/sigma)^2``,
    TagSLAM's first column) and ``sigma`` (m); ``optimised`` None where a tag is not in the map
    (TagSLAM's "unused" measurement)."""
    rows: list[dict[str, Any]] = []
    items: list[tuple[str, DistanceMeasurement | CoordinateMeasurement, list, list]] = [
        ("distance", d, [d.tag1, d.tag2], [d.corner1, d.corner2]) for d in m.distances
    ]
    items += [("coordinate", c, [c.tag], [c.corner]) for c in m.coordinates]
    for kind, meas, tags, corners in items:
        measured, opt = measured_and_optimised(meas, T_world_tag, size_of)
        sigma = float(meas.sigma or 0.0)
        diff = None if opt is None else opt - measured
        rows.append(
            {
                "name": meas.name,
                "kind": kind,
                "tags": tags,
                "corners": corners,
                "measured": measured,
                "optimised": opt,
                "diff": diff,
                "error": None if diff is None else 0.5 * (diff / sigma) ** 2,
                "sigma": sigma,
            }
        )
    return rows
