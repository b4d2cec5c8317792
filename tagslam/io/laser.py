"""A planar laser's files and the occupancy map they are localized in (``laser/``, ``map/``).

The records (:class:`LaserInfo`, :class:`Scans`, :class:`OccupancyMap`) and their readers and
writers; ``tagslam simulate --with-laser`` writes them (:mod:`tagslam.sim.laser`) and the laser
baseline (``tagslam baseline mcl``) reads them. The map image is read with OpenCV.

Files, in a sequence folder::

    laser/scans.csv   stamp,r0,...,r{N-1}   one row per robot pose stamp (the stamps of
                                            groundtruth/trajectory.tum and odometry.csv), m
    laser/laser.yaml  format tagslam-laser/1: beams, angle_min, angle_max, angle_increment
                      (rad, beam k at angle_min + k * angle_increment about the laser's z, from
                      its x axis, counter-clockwise as ROS LaserScan), range_min, range_max,
                      noise_sigma, dropout, T_robot_laser {position, orientation xyzw}
    map/map.pgm       ROS map_server image: occupied 0 (black), free 254, unknown 205; the
                      first row is the map's top (largest y)
    map/map.yaml      ROS map_server: image, resolution (m/cell), origin [x, y, yaw] (the
                      lower-left corner of the lower-left cell), negate 0, occupied_thresh
                      0.65, free_thresh 0.196

A beam that hits nothing within ``range_max`` reads ``range_max``; a scan is instantaneous.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from tagslam.core.errors import SequenceError
from tagslam.io.formats import atomic_write_text, read_format_yaml, read_yaml, write_yaml
from tagslam.io.sequence import pose_from_dict, pose_to_dict

LASER_FORMAT = "tagslam-laser/1"
LASER_DIR = "laser"
MAP_DIR = "map"
SCANS_FILE = "scans.csv"
LASER_FILE = "laser.yaml"
MAP_YAML = "map.yaml"
MAP_IMAGE = "map.pgm"

# ROS nav_msgs/OccupancyGrid cell values and the map_server image grey levels for them.
OCCUPIED, FREE, UNKNOWN = 100, 0, -1
PIXEL_OCCUPIED, PIXEL_FREE, PIXEL_UNKNOWN = 0, 254, 205
OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.196


# --- the laser and its scans --------------------------------------------------------------------


@dataclass(frozen=True)
class LaserInfo:
    """What ``laser.yaml`` holds: the beams' geometry and the laser's mount ``T_robot_laser``."""

    beams: int
    angle_min: float  # rad
    angle_increment: float  # rad
    range_min: float  # m
    range_max: float  # m
    noise_sigma: float = 0.0
    dropout: float = 0.0
    T_robot_laser: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def angles(self) -> np.ndarray:
        """(B,) beam angles in the laser frame, rad."""
        return self.angle_min + self.angle_increment * np.arange(self.beams)


@dataclass(frozen=True)
class Scans:
    """Ranges (N, B) m at ``stamps`` (N,) s; ``nonfinite`` NaN or inf ranges were read and
    replaced by range_max."""

    stamps: np.ndarray
    ranges: np.ndarray
    nonfinite: int = 0


def write_scans(path: Path, stamps: np.ndarray, ranges: np.ndarray) -> None:
    """``scans.csv``: ``stamp,r0,...,r{B-1}``, stamps to 1 ns, ranges to 0.1 mm."""
    ranges = np.asarray(ranges, float)
    B = ranges.shape[1]
    lines = ["stamp," + ",".join(f"r{k}" for k in range(B))]
    for t, row in zip(stamps, ranges):
        lines.append(f"{float(t):.9f}," + ",".join(f"{v:.4f}" for v in row))
    atomic_write_text(Path(path), "\n".join(lines) + "\n")


def read_scans(path: Path, range_max: float, beams: int | None = None) -> Scans:
    """Scans of ``scans.csv``. NaN and inf ranges are accepted, set to ``range_max`` and counted;
    a malformed header or row, a beam count other than ``beams`` (if given) or stamps that do
    not increase are a SequenceError naming the file (and line)."""
    path = Path(path)
    if not path.is_file():
        raise SequenceError(f"{path}: file not found")
    with open(path, encoding="utf-8") as f:
        header = f.readline().strip().split(",")
        n = len(header) - 1
        if header[0] != "stamp" or n < 1 or header[1:] != [f"r{k}" for k in range(n)]:
            raise SequenceError(
                f"{path}: header must be stamp,r0,...,r{{N-1}}, got {','.join(header[:4])}..."
            )
        if beams is not None and n != beams:
            raise SequenceError(f"{path}: {n} ranges per scan, but the laser has {beams} beams")
        rows: list[list[float]] = []
        for lineno, line in enumerate(f, start=2):
            s = line.strip()
            if not s:
                continue
            parts = s.split(",")
            if len(parts) != n + 1:
                raise SequenceError(
                    f"{path}:{lineno}: needs {n + 1} values (stamp and {n} ranges), "
                    f"got {len(parts)}"
                )
            try:
                rows.append([float(v) for v in parts])
            except ValueError:
                raise SequenceError(f"{path}:{lineno}: not a number in '{s[:60]}'") from None
    if not rows:
        raise SequenceError(f"{path}: no scans")
    a = np.array(rows, float)
    stamps, ranges = a[:, 0], a[:, 1:]
    if not np.isfinite(stamps).all():
        raise SequenceError(f"{path}: a stamp is NaN or infinite")
    bad = np.nonzero(np.diff(stamps) <= 0)[0]
    if len(bad):
        raise SequenceError(f"{path}:{int(bad[0]) + 3}: stamps must increase")
    nonfinite = ~np.isfinite(ranges)
    if nonfinite.any():
        ranges = np.where(nonfinite, range_max, ranges)
    if (ranges < 0).any():
        raise SequenceError(f"{path}: negative ranges")
    return Scans(stamps=stamps, ranges=ranges, nonfinite=int(nonfinite.sum()))


def write_laser_spec(path: Path, laser: LaserInfo) -> None:

    write_yaml(
        path,
        {
            "format": LASER_FORMAT,
            "frame": "laser",
            "beams": int(laser.beams),
            "angle_min": float(laser.angle_min),
            "angle_max": float(laser.angle_min + laser.angle_increment * (laser.beams - 1)),
            "angle_increment": float(laser.angle_increment),
            "range_min": float(laser.range_min),
            "range_max": float(laser.range_max),
            "noise_sigma": float(laser.noise_sigma),
            "dropout": float(laser.dropout),
            "T_robot_laser": pose_to_dict(laser.T_robot_laser),
            "conventions": (
                "rad and m; beam k at angle_min + k * angle_increment about the laser's z axis "
                "from its x axis (counter-clockwise, REP-103); scans.csv has one row per robot "
                "pose stamp (those of groundtruth/trajectory.tum and odometry.csv), the scan "
                "instantaneous; a beam that hits nothing within range_max reads range_max"
            ),
        },
    )


def read_laser_spec(path: Path) -> LaserInfo:
    """The laser of ``laser.yaml``; a missing key or a bad value is a SequenceError naming it."""

    path = Path(path)
    data = read_format_yaml(path, LASER_FORMAT)
    for key in ("beams", "angle_min", "angle_increment", "range_min", "range_max"):
        if key not in data:
            raise SequenceError(f"{path}: missing key '{key}'")
    try:
        beams = int(data["beams"])
    except (TypeError, ValueError):
        raise SequenceError(f"{path}: 'beams' must be an integer, got {data['beams']!r}") from None
    if beams < 1:
        raise SequenceError(f"{path}: 'beams' must be at least 1, got {beams}")
    vals = {
        k: _finite_number(data[k], path, k)
        for k in ("angle_min", "angle_increment", "range_min", "range_max")
    }
    if not 0 <= vals["range_min"] < vals["range_max"]:
        raise SequenceError(
            f"{path}: needs 0 <= range_min < range_max, "
            f"got {vals['range_min']}, {vals['range_max']}"
        )
    T = (
        pose_from_dict(data["T_robot_laser"], path, "T_robot_laser")
        if "T_robot_laser" in data
        else np.eye(4)
    )
    return LaserInfo(
        beams=beams,
        angle_min=vals["angle_min"],
        angle_increment=vals["angle_increment"],
        range_min=vals["range_min"],
        range_max=vals["range_max"],
        noise_sigma=_finite_number(data.get("noise_sigma", 0.0), path, "noise_sigma"),
        dropout=_finite_number(data.get("dropout", 0.0), path, "dropout"),
        T_robot_laser=T,
    )


# --- the occupancy map --------------------------------------------------------------------------


@dataclass(frozen=True)
class OccupancyMap:
    """An occupancy grid: ``cells[j, i]`` (H, W) int8 in ROS OccupancyGrid values (occupied 100,
    free 0, unknown -1), row ``j`` counting up in world y from ``origin_xy`` (the lower-left
    corner of cell (0, 0), m), column ``i`` in x; ``resolution`` m per cell."""

    cells: np.ndarray
    resolution: float
    origin_xy: tuple[float, float]

    @property
    def occupied(self) -> np.ndarray:
        return self.cells == OCCUPIED

    @property
    def free(self) -> np.ndarray:
        return self.cells == FREE

    def cell_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Column ``i`` and row ``j`` (int arrays) of the cells holding world points ``xy``
        (..., 2); they may be outside the grid."""
        xy = np.asarray(xy, float)
        i = np.floor((xy[..., 0] - self.origin_xy[0]) / self.resolution).astype(np.int64)
        j = np.floor((xy[..., 1] - self.origin_xy[1]) / self.resolution).astype(np.int64)
        return i, j

    def cell_centres(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """World xy (..., 2) of the centres of cells (i, j)."""
        return np.stack(
            [
                self.origin_xy[0] + (np.asarray(i) + 0.5) * self.resolution,
                self.origin_xy[1] + (np.asarray(j) + 0.5) * self.resolution,
            ],
            axis=-1,
        )

    def value_at(self, xy: np.ndarray) -> np.ndarray:
        """Cell values at world points ``xy`` (..., 2); UNKNOWN outside the grid."""
        i, j = self.cell_of(xy)
        H, W = self.cells.shape
        inside = (i >= 0) & (i < W) & (j >= 0) & (j < H)
        return np.where(inside, self.cells[np.clip(j, 0, H - 1), np.clip(i, 0, W - 1)], UNKNOWN)


def write_occupancy_map(folder: Path, grid: OccupancyMap) -> Path:
    """``map.pgm`` and ``map.yaml`` (ROS map_server) into ``folder``; returns the YAML's path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    img = np.full(grid.cells.shape, PIXEL_UNKNOWN, np.uint8)
    img[grid.cells == FREE] = PIXEL_FREE
    img[grid.cells == OCCUPIED] = PIXEL_OCCUPIED
    img = np.ascontiguousarray(img[::-1])  # image row 0 is the map's top (largest y)
    H, W = grid.cells.shape  # the image is the grid flipped upside down
    header = f"P5\n# CREATOR: tagslam.laser {grid.resolution:.3f} m/pix\n{W} {H}\n255\n".encode(
        "ascii"
    )
    tmp = folder / f".{MAP_IMAGE}.tmp"
    tmp.write_bytes(header + img.tobytes())
    tmp.replace(folder / MAP_IMAGE)
    write_yaml(
        folder / MAP_YAML,
        {
            "image": MAP_IMAGE,
            "resolution": float(grid.resolution),
            "origin": [round(float(grid.origin_xy[0]), 9), round(float(grid.origin_xy[1]), 9), 0.0],
            "negate": 0,
            "occupied_thresh": OCCUPIED_THRESH,
            "free_thresh": FREE_THRESH,
        },
    )
    return folder / MAP_YAML


def _finite_number(value: Any, path: Path, key: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise SequenceError(f"{path}: '{key}' must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise SequenceError(f"{path}: '{key}' is NaN or infinite")
    return v


def read_occupancy_map(path: Path) -> OccupancyMap:
    """A ROS map_server ``map.yaml`` and its image (trinary: occupied where the occupancy
    ``(255 - grey) / 255`` (``grey / 255`` with ``negate: 1``) exceeds ``occupied_thresh``,
    free below ``free_thresh``, unknown between). A missing key, a bad value or an unreadable
    image is a SequenceError naming the file and the key."""

    path = Path(path)
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise SequenceError(
            f"{path}: expected a ROS map_server mapping (image, resolution, origin)"
        )
    for key in ("image", "resolution", "origin"):
        if key not in data:
            raise SequenceError(
                f"{path}: missing key '{key}' "
                "(a map_server map.yaml needs image, resolution and origin)"
            )
    res = _finite_number(data["resolution"], path, "resolution")
    if res <= 0:
        raise SequenceError(f"{path}: 'resolution' must be positive (m per cell), got {res}")
    origin = data["origin"]
    if not isinstance(origin, (list, tuple)) or len(origin) != 3:
        raise SequenceError(f"{path}: 'origin' needs 3 numbers [x, y, yaw], got {origin!r}")
    ox, oy, oyaw = (_finite_number(v, path, "origin") for v in origin)
    if abs(oyaw) > 1e-9:
        raise SequenceError(f"{path}: 'origin' yaw {oyaw} is not 0; rotated maps are not supported")
    negate = data.get("negate", 0)
    if negate not in (0, 1):  # also a word such as "yes": an error naming the key, not a traceback
        raise SequenceError(f"{path}: 'negate' must be 0 or 1, got {negate}")
    occ_t = _finite_number(data.get("occupied_thresh", OCCUPIED_THRESH), path, "occupied_thresh")
    free_t = _finite_number(data.get("free_thresh", FREE_THRESH), path, "free_thresh")
    if not 0 <= free_t <= occ_t <= 1:
        raise SequenceError(
            f"{path}: needs 0 <= free_thresh <= occupied_thresh <= 1, got {free_t}, {occ_t}"
        )
    mode = str(data.get("mode", "trinary"))
    if mode != "trinary":
        raise SequenceError(
            f"{path}: 'mode' {mode!r} is not supported (only trinary: occupied, free, unknown)"
        )
    img_path = Path(str(data["image"]))
    if not img_path.is_absolute():
        img_path = path.parent / img_path
    img = cv2.imread(str(img_path), cv2.IMREAD_UNCHANGED) if img_path.is_file() else None
    if img is None or img.dtype != np.uint8 or img.size == 0:
        raise SequenceError(
            f"{path}: 'image' {data['image']!r} cannot be read as an 8-bit image ({img_path})"
        )
    if img.ndim == 3:  # map_server averages the colour channels (alpha ignored)
        img = img[..., :3].mean(axis=2)
    p = img.astype(np.float64) / 255.0
    occ = p if negate else 1.0 - p
    cells = np.full(img.shape, UNKNOWN, np.int8)
    cells[occ > occ_t] = OCCUPIED
    cells[occ < free_t] = FREE
    return OccupancyMap(np.ascontiguousarray(cells[::-1]), res, (ox, oy))
