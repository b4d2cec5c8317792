"""TagSLAM's measurements in ``tagslam.yaml``, as tagslam's ``measurements`` section.

TagSLAM's format (its ``factor/distance.cpp``, ``factor/coordinate.cpp``,
``measurements/plane.cpp``; corner numbers and units as :mod:`tagslam.core.measurements`)::

    distance_measurements:
      - name: {tag1: 0, tag2: 17, corner1: 0, corner2: 0, distance: 0.72111, noise: 0.01}
    coordinate_measurements:
      - name: {tag: 6, corner: 0, length: 2.07, noise: 0.01, direction: [0, 0, 1]}
    plane_measurements:
      - name: {tags: [32, 81], distance: 0.7, noise: 0.01, direction: [0, 0, 1]}

A plane measurement is one coordinate measurement of each listed tag's centre (corner -1),
named ``<plane>_tag_<id>``, as TagSLAM generates them. Every field is required; ``direction``
must be a unit vector (to 1e-5) and ``noise`` positive (the sigma, m). As in TagSLAM: a measured
tag on a moving body is an error; a tag no body lists is the ``default_body``'s, and without a
``default_body`` a distance or coordinate measurement of it is ignored with a warning and a plane
measurement of it is an error. Unlike TagSLAM, which keeps only the last plane of
``plane_measurements``, every plane is used.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from tagslam.core.errors import SequenceError
from tagslam.core.measurements import UNIT_TOLERANCE

log = logging.getLogger(__name__)

DISTANCE_KEYS = ("tag1", "tag2", "corner1", "corner2", "distance", "noise")
COORDINATE_KEYS = ("tag", "corner", "length", "noise", "direction")
PLANE_KEYS = ("tags", "distance", "noise", "direction")


def _items(doc: dict, key: str, path: Path) -> Iterator[tuple[str, dict]]:
    """``(name, mapping)`` of every ``- name: {...}`` of the list ``doc[key]``."""
    value = doc.get(key) or []
    if not isinstance(value, list):
        raise SequenceError(f"{path}: {key}: expected a list of 'name: {{...}}' items")
    for item in value:
        if not isinstance(item, dict):
            continue
        for name, m in item.items():
            if isinstance(m, dict):
                yield str(name), m


def _fields(m: dict, keys: tuple[str, ...], where: str, path: Path) -> dict[str, Any]:
    missing = [k for k in keys if k not in m]
    if missing:
        raise SequenceError(f"{path}: {where}: needs {', '.join(missing)}")
    return {k: m[k] for k in keys}


def _number(v: Any, where: str, path: Path, integer: bool = False) -> Any:
    try:
        if integer:
            if isinstance(v, bool) or int(v) != float(v):
                raise ValueError
            return int(v)
        return float(v)
    except (TypeError, ValueError):
        kind = "an integer" if integer else "a number"
        raise SequenceError(f"{path}: {where}: expected {kind}, got {v!r}") from None


def _direction(v: Any, where: str, path: Path) -> list[float]:
    try:
        d = [float(x) for x in v]
    except (TypeError, ValueError):
        d = []
    if len(d) != 3 or abs(float(np.linalg.norm(d)) - 1.0) > UNIT_TOLERANCE:
        raise SequenceError(
            f"{path}: {where}: direction must be a unit vector [x, y, z], got {v!r}"
        )
    return d


def _corner(v: Any, where: str, path: Path) -> int:
    c = _number(v, where, path, integer=True)
    if c not in (0, 1, 2, 3):
        raise SequenceError(f"{path}: {where}: TagSLAM's corners are 0..3, got {v!r}")
    return int(c)


def _distance(name: str, m: dict, path: Path) -> dict[str, Any]:
    where = f"distance_measurements.{name}"
    f = _fields(m, DISTANCE_KEYS, where, path)
    return {
        "name": name,
        "tag1": _number(f["tag1"], f"{where}.tag1", path, integer=True),
        "corner1": _corner(f["corner1"], f"{where}.corner1", path),
        "tag2": _number(f["tag2"], f"{where}.tag2", path, integer=True),
        "corner2": _corner(f["corner2"], f"{where}.corner2", path),
        "distance": _number(f["distance"], f"{where}.distance", path),
        "sigma": _number(f["noise"], f"{where}.noise", path),
    }


def _coordinate(name: str, m: dict, path: Path) -> dict[str, Any]:
    where = f"coordinate_measurements.{name}"
    f = _fields(m, COORDINATE_KEYS, where, path)
    return {
        "name": name,
        "tag": _number(f["tag"], f"{where}.tag", path, integer=True),
        "corner": _corner(f["corner"], f"{where}.corner", path),
        "direction": _direction(f["direction"], where, path),
        "length": _number(f["length"], f"{where}.length", path),
        "sigma": _number(f["noise"], f"{where}.noise", path),
    }


def _plane(name: str, m: dict, path: Path) -> list[dict[str, Any]]:
    """One coordinate measurement of each listed tag's centre (corner -1), as TagSLAM's."""
    where = f"plane_measurements.{name}"
    f = _fields(m, PLANE_KEYS, where, path)
    if not isinstance(f["tags"], list):
        raise SequenceError(f"{path}: {where}.tags: expected a list of tag ids")
    direction = _direction(f["direction"], where, path)
    length = _number(f["distance"], f"{where}.distance", path)
    sigma = _number(f["noise"], f"{where}.noise", path)
    return [
        {
            "name": f"{name}_tag_{t}",
            "tag": _number(t, f"{where}.tags", path, integer=True),
            "corner": -1,
            "direction": direction,
            "length": length,
            "sigma": sigma,
        }
        for t in f["tags"]
    ]


def read_measurements(
    doc: dict, path: Path, static_ids: set[int], moving_ids: set[int], has_default_body: bool
) -> dict[str, list[dict[str, Any]]]:
    """The ``measurements`` config section of a ``tagslam.yaml`` document (see the module
    docstring); ``static_ids``/``moving_ids`` the ids static and moving bodies list, and whether
    a static ``default_body`` takes the ids no body lists. Empty lists when there are none."""

    def usable(tags: list[int], where: str, plane: bool) -> bool:
        for t in tags:
            if t in moving_ids:
                raise SequenceError(
                    f"{path}: {where}: tag {t} is on a moving body; TagSLAM measures static "
                    "bodies only"
                )
            if t not in static_ids and not has_default_body:
                if plane:
                    raise SequenceError(
                        f"{path}: {where}: tag {t} is on no body and there is no default_body"
                    )
                log.warning(
                    "%s: %s: tag %d is on no body: the measurement is ignored", path, where, t
                )
                return False
        return True

    out: dict[str, list[dict[str, Any]]] = {"distances": [], "coordinates": []}
    for name, m in _items(doc, "distance_measurements", path):
        d = _distance(name, m, path)
        if usable([d["tag1"], d["tag2"]], f"distance_measurements.{name}", plane=False):
            out["distances"].append(d)
    for name, m in _items(doc, "coordinate_measurements", path):
        c = _coordinate(name, m, path)
        if usable([c["tag"]], f"coordinate_measurements.{name}", plane=False):
            out["coordinates"].append(c)
    for name, m in _items(doc, "plane_measurements", path):
        cs = _plane(name, m, path)
        usable([c["tag"] for c in cs], f"plane_measurements.{name}", plane=True)
        out["coordinates"] += cs
    for kind in ("distances", "coordinates"):
        for m in out[kind]:
            if not m["sigma"] > 0:
                raise SequenceError(
                    f"{path}: {m['name']}: noise must be positive, got {m['sigma']}"
                )
    return out
