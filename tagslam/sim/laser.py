"""A simulated planar laser scanner and its occupancy map (``tagslam simulate --with-laser``).

Ray casting: every beam is a ray from the laser's origin in the world x-y plane; walls are
vertical planes, i.e. 2D segments (tag walls, ``world.structure`` and the occluder polygons'
edges), so a beam hits a wall whatever the laser's height. A beam that hits nothing within
``range_max`` reads ``range_max``, and so does a dropout (``dropout``, a rate); a hit is read
with Gaussian noise (``noise_sigma``), clipped to ``[range_min, range_max]``. A scan is
instantaneous: the robot does not move during the sweep.

The files written (``laser/``, ``map/``) and their records are :mod:`tagslam.io.laser`'s.

The map's free cells are those reachable from the robot's start (a 4-connected flood fill
through non-wall cells, OpenCV's); cells outside the building (and inside solid blocks) are
unknown. Cell centres lie on multiples of the resolution, so a wall on a round coordinate runs
along the middle of a row or column of cells.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from tagslam.core.errors import ConfigError, SequenceError
from tagslam.core.geometry import make_T, rot_z
from tagslam.io.laser import FREE, OCCUPIED, UNKNOWN, LaserInfo, OccupancyMap

log = logging.getLogger(__name__)

_RAY_CHUNK = 4_000_000  # frames x beams x segments per ray-casting batch (~100 MB of float64)


# --- the scenario's laser section ---------------------------------------------------------------


@dataclass
class LaserMountSpec:
    """``T_robot_laser``: position (m, robot frame) and yaw (deg); a planar laser is level."""

    position: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.3])
    yaw_deg: float = 0.0


@dataclass
class LaserSpec:
    """The ``laser:`` section of a scenario (used by ``simulate --with-laser``)."""

    beams: int = 181
    fov_deg: float = 180.0  # centred on the laser's x axis
    range_min: float = 0.05  # m
    range_max: float = 8.0  # m
    noise_sigma: float = 0.01  # m, Gaussian range noise of a hit
    dropout: float = 0.0  # rate of beams that read range_max whatever they hit
    mount: LaserMountSpec = field(default_factory=LaserMountSpec)
    map_resolution: float = 0.05  # m per occupancy cell
    map_margin: float = 0.5  # m of unknown cells around the walls' bounding box

    def check(self, key: str = "laser") -> None:
        """ConfigError naming the key unless these settings can be used."""
        if self.beams < 2:
            raise ConfigError(f"{key}.beams: needs at least 2, got {self.beams}")
        if not 0 < self.fov_deg <= 360:
            raise ConfigError(f"{key}.fov_deg: must be in (0, 360], got {self.fov_deg}")
        if not 0 <= self.range_min < self.range_max:
            raise ConfigError(
                f"{key}: needs 0 <= range_min < range_max, got {self.range_min}, {self.range_max}"
            )
        if self.noise_sigma < 0:
            raise ConfigError(f"{key}.noise_sigma: must be non-negative, got {self.noise_sigma}")
        if not 0 <= self.dropout <= 1:
            raise ConfigError(f"{key}.dropout: must be in [0, 1], got {self.dropout}")
        if len(self.mount.position) != 3:
            raise ConfigError(f"{key}.mount.position: needs 3 numbers, got {self.mount.position}")
        if self.map_resolution <= 0:
            raise ConfigError(f"{key}.map_resolution: must be positive, got {self.map_resolution}")
        if self.map_margin < 0:
            raise ConfigError(f"{key}.map_margin: must be non-negative, got {self.map_margin}")

    def info(self) -> LaserInfo:
        """What ``laser.yaml`` records of these settings: ``beams`` beams spread evenly over
        ``fov_deg`` about the laser's x axis, and ``T_robot_laser`` of the mount."""
        fov = math.radians(self.fov_deg)
        inc = fov / (self.beams - 1)
        T = make_T(rot_z(math.radians(self.mount.yaw_deg)), np.asarray(self.mount.position, float))
        return LaserInfo(
            self.beams,
            -0.5 * fov,
            inc,
            self.range_min,
            self.range_max,
            self.noise_sigma,
            self.dropout,
            T,
        )


def cast_rays(origins_xy: np.ndarray, angles: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Distance (m) along each ray to the first segment it hits, ``inf`` if none.

    ``origins_xy`` (F, 2), ``angles`` (F, B) world directions (rad), ``segments`` (S, 2, 2)
    endpoints; returns (F, B). Solves ``o + t d = a + u (b - a)`` for all rays and segments at
    once: ``t = (a - o) x e / (d x e)``, ``u = (a - o) x d / (d x e)``, a hit when ``t > 0``
    and ``0 <= u <= 1`` (parallel rays never hit). Chunked over frames to bound memory.
    """
    origins_xy = np.asarray(origins_xy, float).reshape(-1, 2)
    angles = np.asarray(angles, float).reshape(len(origins_xy), -1)
    seg = np.asarray(segments, float).reshape(-1, 2, 2)
    F, B = angles.shape
    out = np.full((F, B), np.inf)
    if len(seg) == 0 or F == 0:
        return out
    a, e = seg[:, 0], seg[:, 1] - seg[:, 0]  # (S, 2)
    step = max(1, _RAY_CHUNK // max(B * len(seg), 1))
    for s in range(0, F, step):
        o = origins_xy[s : s + step]
        dx, dy = (
            np.cos(angles[s : s + step])[..., None],
            np.sin(angles[s : s + step])[..., None],
        )  # (f, B, 1)
        ao = a[None] - o[:, None]  # (f, S, 2)
        aox, aoy = ao[:, None, :, 0], ao[:, None, :, 1]  # (f, 1, S)
        denom = dx * e[:, 1] - dy * e[:, 0]  # (f, B, S)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (aox * e[:, 1] - aoy * e[:, 0]) / denom
            u = (aox * dy - aoy * dx) / denom
        hit = (np.abs(denom) > 1e-12) & (t > 1e-9) & (u >= -1e-12) & (u <= 1 + 1e-12)
        out[s : s + step] = np.where(hit, t, np.inf).min(axis=2)
    return out


def simulate_scans(
    T_world_robot: np.ndarray,
    laser: LaserInfo,
    segments: np.ndarray,
    rng_noise: np.random.Generator,
    rng_dropout: np.random.Generator,
) -> np.ndarray:
    """Ranges (F, B) m of the laser at each planar robot pose ``T_world_robot`` (F, 4, 4).

    Noise and dropouts are one (F, B) draw each from their own streams, so a shorter run reads
    the same first scans.
    """
    T_world_laser = np.asarray(T_world_robot, float).reshape(-1, 4, 4) @ laser.T_robot_laser
    origins = T_world_laser[:, :2, 3]
    yaw = np.arctan2(T_world_laser[:, 1, 0], T_world_laser[:, 0, 0])
    true = cast_rays(origins, yaw[:, None] + laser.angles[None], segments)
    F, B = true.shape
    noise = rng_noise.standard_normal((F, B)) * laser.noise_sigma
    dropped = rng_dropout.random((F, B)) < laser.dropout
    r = np.maximum(true + noise, laser.range_min)
    r = np.where((true > laser.range_max) | (r > laser.range_max) | dropped, laser.range_max, r)
    return r


# --- the occupancy map --------------------------------------------------------------------------


def rasterize_walls(
    segments: np.ndarray,
    resolution: float,
    start_xy: np.ndarray,
    margin: float = 0.5,
    where: str = "map",
) -> OccupancyMap:
    """The occupancy grid of wall ``segments`` (S, 2, 2): wall cells occupied, the cells reachable
    from ``start_xy`` free, the rest unknown. A SequenceError (naming ``where``) if the start is
    on a wall; a warning if the walls do not close the start in (then all reachable cells up to
    the margin are free)."""

    seg = np.asarray(segments, float).reshape(-1, 2, 2)
    if len(seg) == 0:
        raise ConfigError(f"{where}: no walls to make an occupancy map of")
    pts = seg.reshape(-1, 2)
    lo = np.floor((pts.min(axis=0) - margin) / resolution).astype(int) - 1
    hi = np.ceil((pts.max(axis=0) + margin) / resolution).astype(int) + 1
    origin = ((lo[0] - 0.5) * resolution, (lo[1] - 0.5) * resolution)
    W, H = int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1)
    grid = OccupancyMap(np.full((H, W), UNKNOWN, np.int8), float(resolution), origin)
    # Walls: points every quarter cell along each segment mark the cells they fall in, an
    # 8-connected line that a 4-connected fill cannot cross.
    wall = np.zeros((H, W), bool)
    for a, b in seg:
        n = max(2, math.ceil(np.linalg.norm(b - a) / (0.25 * resolution)) + 1)
        p = a[None] + np.linspace(0.0, 1.0, n)[:, None] * (b - a)[None]
        i, j = grid.cell_of(p)
        wall[j, i] = True
    si, sj = grid.cell_of(np.asarray(start_xy, float)[:2])
    if not (0 <= si < W and 0 <= sj < H) or wall[sj, si]:
        raise SequenceError(
            f"{where}: the robot's start {tuple(np.round(start_xy[:2], 3))} "
            "is on a wall or off the map"
        )
    img = np.where(wall, 255, 0).astype(np.uint8)
    mask = np.zeros((H + 2, W + 2), np.uint8)
    cv2.floodFill(
        img, mask, (int(si), int(sj)), 128, 0, 0, 4 | (255 << 8) | cv2.FLOODFILL_MASK_ONLY
    )
    free = mask[1:-1, 1:-1] > 0
    if free[0].any() or free[-1].any() or free[:, 0].any() or free[:, -1].any():
        log.warning(
            "%s: the walls do not close the robot's start in; free space reaches the map's edge",
            where,
        )
    cells = np.full((H, W), UNKNOWN, np.int8)
    cells[free] = FREE
    cells[wall] = OCCUPIED
    return OccupancyMap(cells, float(resolution), origin)
