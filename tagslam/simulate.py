"""Simulated sequences: a seeded world of tags, a trajectory, wheel odometry, images or detections.

:func:`simulate` writes a tagslam sequence folder (see :mod:`tagslam.sequence`) with ground
truth beside it::

    sequence.yaml  frames.csv  images/ | detections.csv  odometry.csv (when the scenario has it)
    groundtruth/trajectory.tum         T_world_robot at every frame stamp
    groundtruth/tags.yaml              T_world_tag (covariance null, observations = frames seen)
    groundtruth/corners.csv            exact (noise-free) corners of every visible tag, px
    groundtruth/stops.csv              the marked stop positions (scenarios with stops)
    groundtruth/scenario.resolved.yaml the scenario as run, with seed and mode; it can be
                                       passed back as ``scenario`` to repeat the run
    faults.json                        with ``faults``: every injected fault (tagslam.faults);
                                       groundtruth/ then still holds the true, unfaulted world
    laser/scans.csv, laser/laser.yaml  with ``with_laser``: a planar laser's ranges at every
    map/map.pgm, map/map.yaml          pose stamp and the occupancy map of the walls (ROS
                                       map_server), see :mod:`tagslam.laser`

Frames: world in metres, z up; robot REP-103 (x forward, y left, z up); camera OpenCV optical;
tag frame at the centre of the black square, x right, y up, z out of the face (size = edge of
the black square). A tag is *visible* in a frame when its four corners are in front of the
camera (depth > ``detections.min_depth_m``), inside the image by ``detections.border_px``, its
normal within ``detections.max_view_angle_deg`` of the line of sight, its shortest projected
side at least ``detections.min_side_px``, and no occluder lies between camera and tag centre.
Visible tags are what ``detections.csv`` holds and what ``observations`` counts.

Randomness: ``numpy.random.default_rng`` on ``SeedSequence(seed, spawn_key=(purpose, ...))``,
one stream per purpose (tag placement, trajectory, odometry, pixel noise, rendering set-up, and
one per rendered frame, two for the laser). Per-frame draws are sequential within their stream, so truncating a
run with ``frames`` leaves every earlier frame byte-identical; the same seed gives the same
files.

Scenario YAML schema (every key optional; defaults in brackets; unknown keys are a
:class:`~tagslam.errors.ConfigError` naming the key's path, e.g. ``world.walls[0].facing``)::

    name: corridor                     # [scenario] sequence name
    description: text                  # ['']
    frame_rate: 10.0                   # Hz
    max_frames: 600                    # frame budget; the trajectory is cut there
    start_stamp: 0.0                   # s, stamp of frame 0
    camera:
      name: cam0
      width: 640                       # px
      height: 480
      intrinsics: [525.0, 525.0, 319.5, 239.5]   # fx, fy, cx, cy (px)
      distortion: [0.05, -0.1, 0.001, -0.001, 0.0]  # radtan k1, k2, p1, p2, k3
      mount:                           # T_robot_cam
        position: [0.0, 0.0, 0.0]      # m, in the robot frame
        rpy_deg: [0.0, 0.0, 0.0]       # roll, pitch, yaw of the camera's viewing direction in
                                       # the robot frame: [0, 0, 0] looks along robot +x,
                                       # yaw 90 looks left; the optical frame is then
                                       # z = viewing direction, x right, y down
    tags:
      family: tag36h11                 # a tagslam.families name
      size: 0.16                       # m, default edge of the black square
      first_id: 0                      # ids are first_id, first_id + 1, ... along the walls
      spacing: default                 # m between tag centres, or a name from spacings
      spacings: {dense: 0.4, default: 0.6, sparse: 1.0}
      sizes: {}                        # per-id size overrides, {id: m}
      end_margin: 0.25                 # m, no tag centre closer than this to a wall's end
      placement_sigma_m: 0.0           # in-plane position error of hand-placed tags (m)
      placement_sigma_deg: 0.0         # in-plane rotation error of hand-placed tags (deg)
    world:
      walls:                           # vertical planes that carry tags, in route order
        - name: left                   # ['']
          start: [0.0, 1.5]            # m, world xy (required)
          end: [20.0, 1.5]             # (required)
          facing: right                # tag normals point to the right (or left) of start->end
          heights: [0.4]               # m, one row of tags per height
          spacing: null                # overrides tags.spacing for this wall (m or name)
          size: null                   # overrides tags.size for this wall (m)
          end_margin: null             # overrides tags.end_margin
      occluders: []                    # polygons [[x, y], ...] (m), infinitely tall, that hide
                                       # tags behind them
      structure: []                    # plain walls without tags, [{name, start, end}, ...]
                                       # (m, world xy): with the tag walls and the occluders'
                                       # edges they make the laser's occupancy map (simulate
                                       # --with-laser); they hide no tags from the camera
    trajectory:
      type: path                       # path (planar robot) | handheld (6-DoF)
      path:                            # used when type is path
        waypoints: [[2.0, 0.0], [18.0, 0.0]]   # m, world xy; the robot faces along the path
        closed: false                  # closed: the route starts and ends at the midpoint of
                                       # the first segment, every waypoint is a corner
        laps: 1                        # times around a closed path
        corner_radius: 1.0             # m, corners are circular arcs (shrunk to fit)
        speed: 0.5                     # m/s cruise
        acceleration: 1.0              # m/s^2 (trapezoidal speed profile between stops)
        stop_every: 1.0                # m between marked stop positions; null: no stops
        stop_duration: 1.0             # s stationary at each stop
        start_pause: 1.0               # s stationary before the first move (stop 0)
        end_pause: 1.0                 # s stationary at the end
      handheld:                        # used when type is handheld: a smooth random path of
        duration: 40.0                 # s          sums of sinusoids with seeded phases
        center: [2.5, 2.0, 1.4]        # m, mean position
        extent: [1.0, 0.8, 0.2]        # m, largest excursion from center per axis
        yaw_start_deg: 0.0
        yaw_rate_deg: 18.0             # deg/s, mean turning (looking round the room)
        yaw_wander_deg: 30.0           # deg, amplitude of yaw wander
        pitch_deg: 8.0                 # deg, amplitude of pitch
        roll_deg: 4.0                  # deg, amplitude of roll
        period_range_s: [6.0, 25.0]    # periods of the sinusoids
        components: 3                  # sinusoids per quantity
    odometry:                          # wheel odometry (path trajectories only)
      enabled: true
      alphas: [0.002, 0.002, 0.003, 0.002]   # Probabilistic Robotics table 5.6 / AMCL "diff":
                                       # sd_rot = sqrt(a1 rot^2 + a2 trans^2),
                                       # sd_trans = sqrt(a3 trans^2 + a4 (rot1^2 + rot2^2))
      trans_scale: 1.0                 # systematic scale error of the odometry distance
      yaw_bias_deg_per_m: 0.0          # systematic heading drift (unequal wheel diameters)
    detections:                        # visibility, and detections-only output
      pixel_sigma: 0.5                 # px, Gaussian corner noise of detections.csv
      min_side_px: 12.0
      max_view_angle_deg: 75.0
      border_px: 2.0
      min_depth_m: 0.1
    render:                            # tagslam.render.RenderOptions (images mode)
      supersample: 4
      quiet_zone_cells: 1              # white margin around the black square, in cells
      black: 0.05                      # reflectances
      white: 0.85
      wall: 0.55
      wall_texture: 0.06
      exposure: 260.0                  # grey level of reflectance 1 at gain 1
      gain_drift: 0.12                 # relative amplitude of the slow gain drift
      offset_drift: 4.0                # grey levels
      lighting_period_s: 20.0
      gradient: 0.15                   # relative brightness change across the image
      vignetting: 0.25                 # relative fall-off at the corners
      blur_sigma: 0.7                  # px, Gaussian optics blur
      noise_sigma: 2.0                 # grey levels, read noise
      shot_noise: 0.015                # grey levels^2 per grey level
      max_view_angle_deg: 80.0         # tags more oblique than this are not drawn
      jpeg_quality: null               # 1..100: save JPEG instead of PNG
    laser:                             # the planar laser of simulate --with-laser
      beams: 181                       # (path trajectories only; see tagslam.laser)
      fov_deg: 180.0                   # centred on the laser's x axis
      range_min: 0.05                  # m
      range_max: 8.0                   # m; a beam that hits nothing reads range_max
      noise_sigma: 0.01                # m, Gaussian range noise
      dropout: 0.0                     # rate of beams that read range_max
      mount: {position: [0.0, 0.0, 0.3], yaw_deg: 0.0}   # T_robot_laser, level
      map_resolution: 0.05             # m per cell of map/map.pgm
      map_margin: 0.5                  # m of unknown cells around the walls
    simulation: {}                     # informational (seed, mode, ...): written in
                                       # scenario.resolved.yaml, ignored when read
    faults: null                       # {key: value} of tagslam.faults (wrong_id: 0.05, ...);
                                       # the ``faults`` argument / --faults overrides it per key

``overrides`` (a nested dict) are merged into the scenario before it is checked; lists are
replaced whole.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import shutil
import uuid
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import yaml

from .camera import CameraModel
from .config import dataclass_from_dict, merge_dicts
from .errors import CalibrationError, ConfigError, SequenceError
from .faults import FAULTS_FILE, FaultPlan, FaultSpec, plan_faults, resolve_fault_spec
from .formats import write_json, write_tags_yaml, write_tum, write_yaml
from .geometry import inv_T, make_T, rot_z, rpy_to_R, so3_exp
from .laser import LaserSpec
from .records import Detection, FrameInfo, TagEstimate, TagSpec
from .render import RenderOptions
from .sequence import (
    write_detections_csv,
    write_frames_csv,
    write_odometry_csv,
    write_sequence_yaml,
    write_stops_csv,
)

log = logging.getLogger(__name__)

DATASETS_DIR = Path(__file__).resolve().parent.parent / "datasets"

# Camera-optical axes in a forward-looking body frame (x forward, y left, z up): optical
# x = -y (right), y = -z (down), z = +x (forward).
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

# Purposes of the random streams: SeedSequence(seed, spawn_key=(purpose, ...)).
_RNG_WORLD, _RNG_TRAJECTORY, _RNG_ODOMETRY, _RNG_PIXELS, _RNG_RENDER, _RNG_FRAME = range(6)
_RNG_FAULTS = 6  # tagslam.faults: its own streams, so a faulted run's clean part is unchanged
_RNG_LASER = 7  # (7, 0) range noise, (7, 1) dropouts: the laser changes no other output
_CHUNK_FRAMES = 1024


# --- scenario schema ----------------------------------------------------------------------------


@dataclass
class MountSpec:
    position: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    rpy_deg: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


@dataclass
class CameraSpec:
    name: str = "cam0"
    width: int = 640
    height: int = 480
    intrinsics: list[float] = field(default_factory=lambda: [525.0, 525.0, 319.5, 239.5])
    distortion: list[float] = field(default_factory=lambda: [0.05, -0.1, 0.001, -0.001, 0.0])
    mount: MountSpec = field(default_factory=MountSpec)


@dataclass
class WallSpec:
    start: list[float] | None = None
    end: list[float] | None = None
    name: str = ""
    facing: str = "right"
    heights: list[float] = field(default_factory=lambda: [0.4])
    spacing: float | str | None = None
    size: float | None = None
    end_margin: float | None = None


@dataclass
class SegmentSpec:
    start: list[float] | None = None
    end: list[float] | None = None
    name: str = ""


@dataclass
class WorldSpec:
    walls: list[WallSpec] = field(default_factory=list)
    occluders: list[list[list[float]]] = field(default_factory=list)
    structure: list[SegmentSpec] = field(default_factory=list)


@dataclass
class TagsSpec:
    family: str = "tag36h11"
    size: float = 0.16
    first_id: int = 0
    spacing: float | str = "default"
    spacings: dict[str, float] = field(
        default_factory=lambda: {"dense": 0.4, "default": 0.6, "sparse": 1.0}
    )
    sizes: dict[int, float] = field(default_factory=dict)
    end_margin: float = 0.25
    placement_sigma_m: float = 0.0
    placement_sigma_deg: float = 0.0


@dataclass
class PathSpec:
    waypoints: list[list[float]] = field(default_factory=lambda: [[2.0, 0.0], [18.0, 0.0]])
    closed: bool = False
    laps: int = 1
    corner_radius: float = 1.0
    speed: float = 0.5
    acceleration: float = 1.0
    stop_every: float | None = 1.0
    stop_duration: float = 1.0
    start_pause: float = 1.0
    end_pause: float = 1.0


@dataclass
class HandheldSpec:
    duration: float = 40.0
    center: list[float] = field(default_factory=lambda: [2.5, 2.0, 1.4])
    extent: list[float] = field(default_factory=lambda: [1.0, 0.8, 0.2])
    yaw_start_deg: float = 0.0
    yaw_rate_deg: float = 18.0
    yaw_wander_deg: float = 30.0
    pitch_deg: float = 8.0
    roll_deg: float = 4.0
    period_range_s: list[float] = field(default_factory=lambda: [6.0, 25.0])
    components: int = 3


@dataclass
class TrajectorySpec:
    type: str = "path"
    path: PathSpec | None = None
    handheld: HandheldSpec | None = None


@dataclass
class OdometrySpec:
    enabled: bool = True
    alphas: list[float] = field(default_factory=lambda: [0.002, 0.002, 0.003, 0.002])
    trans_scale: float = 1.0
    yaw_bias_deg_per_m: float = 0.0


@dataclass
class DetectionsSpec:
    pixel_sigma: float = 0.5
    min_side_px: float = 12.0
    max_view_angle_deg: float = 75.0
    border_px: float = 2.0
    min_depth_m: float = 0.1


@dataclass
class Scenario:
    name: str = "scenario"
    description: str = ""
    frame_rate: float = 10.0
    max_frames: int = 600
    start_stamp: float = 0.0
    camera: CameraSpec = field(default_factory=CameraSpec)
    tags: TagsSpec = field(default_factory=TagsSpec)
    world: WorldSpec = field(default_factory=WorldSpec)
    trajectory: TrajectorySpec = field(default_factory=TrajectorySpec)
    odometry: OdometrySpec = field(default_factory=OdometrySpec)
    detections: DetectionsSpec = field(default_factory=DetectionsSpec)
    render: RenderOptions = field(default_factory=RenderOptions)
    laser: LaserSpec = field(default_factory=LaserSpec)
    simulation: dict[str, Any] | None = None
    faults: dict[str, Any] | None = None


def _numbers(values: list[float], n: int, key: str) -> list[float]:
    if len(values) != n:
        raise ConfigError(f"{key}: needs {n} numbers, got {values}")
    return values


def _positive(value: float, key: str, allow_zero: bool = False) -> None:
    if not (value >= 0 if allow_zero else value > 0):
        raise ConfigError(f"{key}: must be {'non-negative' if allow_zero else 'positive'}, got {value}")


def _check_segment(seg: WallSpec | SegmentSpec, key: str) -> None:
    """A wall's ``start`` and ``end``: two [x, y] points, apart."""
    for part in ("start", "end"):
        if getattr(seg, part) is None:
            raise ConfigError(f"{key}.{part}: missing (m, world [x, y])")
        _numbers(getattr(seg, part), 2, f"{key}.{part}")
    if np.hypot(seg.end[0] - seg.start[0], seg.end[1] - seg.start[1]) < 1e-6:
        raise ConfigError(f"{key}: start and end are the same point")


def _validate(s: Scenario) -> None:
    from .families import check_family

    _positive(s.frame_rate, "frame_rate")
    if s.max_frames < 1:
        raise ConfigError(f"max_frames: must be at least 1, got {s.max_frames}")
    c = s.camera
    _numbers(c.intrinsics, 4, "camera.intrinsics")
    if len(c.distortion) not in (4, 5):
        raise ConfigError(f"camera.distortion: needs 4 or 5 numbers (k1, k2, p1, p2, k3), got {c.distortion}")
    _numbers(c.mount.position, 3, "camera.mount.position")
    _numbers(c.mount.rpy_deg, 3, "camera.mount.rpy_deg")
    t = s.tags
    try:
        check_family(t.family)
    except ConfigError as exc:
        raise ConfigError(f"tags.family: {exc}") from None
    _positive(t.size, "tags.size")
    if t.first_id < 0:
        raise ConfigError(f"tags.first_id: must be non-negative, got {t.first_id}")
    for name, v in t.spacings.items():
        _positive(v, f"tags.spacings.{name}")
    for tag_id, v in t.sizes.items():
        _positive(v, f"tags.sizes.{tag_id}")
    _positive(t.end_margin, "tags.end_margin", allow_zero=True)
    _positive(t.placement_sigma_m, "tags.placement_sigma_m", allow_zero=True)
    _positive(t.placement_sigma_deg, "tags.placement_sigma_deg", allow_zero=True)
    _resolve_spacing(t.spacing, t.spacings, "tags.spacing")
    if not s.world.walls:
        raise ConfigError("world.walls: a scenario needs at least one wall with tags")
    for i, w in enumerate(s.world.walls):
        key = f"world.walls[{i}]"
        _check_segment(w, key)
        if w.facing not in ("left", "right"):
            raise ConfigError(f"{key}.facing: '{w.facing}' is not left or right")
        if not w.heights:
            raise ConfigError(f"{key}.heights: needs at least one height (m)")
        if w.spacing is not None:
            _resolve_spacing(w.spacing, t.spacings, f"{key}.spacing")
        if w.size is not None:
            _positive(w.size, f"{key}.size")
        if w.end_margin is not None:
            _positive(w.end_margin, f"{key}.end_margin", allow_zero=True)
    for i, poly in enumerate(s.world.occluders):
        if len(poly) < 3 or any(len(p) != 2 for p in poly):
            raise ConfigError(f"world.occluders[{i}]: needs a polygon of at least 3 [x, y] points")
    for i, seg in enumerate(s.world.structure):
        _check_segment(seg, f"world.structure[{i}]")
    s.laser.check("laser")
    tr = s.trajectory
    if tr.type not in ("path", "handheld"):
        raise ConfigError(f"trajectory.type: '{tr.type}' is not path or handheld")
    other = "handheld" if tr.type == "path" else "path"
    if getattr(tr, other) is not None:
        raise ConfigError(f"trajectory.{other}: given, but trajectory.type is {tr.type}")
    if tr.type == "path":
        p = tr.path = tr.path or PathSpec()
        if len(p.waypoints) < 2 or any(len(w) != 2 for w in p.waypoints):
            raise ConfigError("trajectory.path.waypoints: needs at least 2 [x, y] points")
        if p.closed and len(p.waypoints) < 3:
            raise ConfigError("trajectory.path.waypoints: a closed path needs at least 3 points")
        if p.laps < 1 or (p.laps > 1 and not p.closed):
            raise ConfigError("trajectory.path.laps: must be 1, or more on a closed path")
        _positive(p.speed, "trajectory.path.speed")
        _positive(p.acceleration, "trajectory.path.acceleration")
        _positive(p.corner_radius, "trajectory.path.corner_radius", allow_zero=True)
        if p.stop_every is not None:
            _positive(p.stop_every, "trajectory.path.stop_every")
        for k in ("stop_duration", "start_pause", "end_pause"):
            _positive(getattr(p, k), f"trajectory.path.{k}", allow_zero=True)
    else:
        h = tr.handheld = tr.handheld or HandheldSpec()
        _positive(h.duration, "trajectory.handheld.duration")
        _numbers(h.center, 3, "trajectory.handheld.center")
        _numbers(h.extent, 3, "trajectory.handheld.extent")
        lo, hi = _numbers(h.period_range_s, 2, "trajectory.handheld.period_range_s")
        if not 0 < lo <= hi:
            raise ConfigError(f"trajectory.handheld.period_range_s: needs 0 < min <= max, got {[lo, hi]}")
        if h.components < 1:
            raise ConfigError("trajectory.handheld.components: must be at least 1")
        if s.odometry.enabled:
            raise ConfigError(
                "odometry.enabled: wheel odometry needs a planar robot (trajectory.type: path); "
                "set odometry.enabled: false"
            )
    o = s.odometry
    if len(o.alphas) != 4 or any(a < 0 for a in o.alphas):
        raise ConfigError(f"odometry.alphas: needs 4 non-negative numbers, got {o.alphas}")
    _positive(o.trans_scale, "odometry.trans_scale")
    d = s.detections
    _positive(d.pixel_sigma, "detections.pixel_sigma", allow_zero=True)
    _positive(d.min_side_px, "detections.min_side_px", allow_zero=True)
    _positive(d.border_px, "detections.border_px", allow_zero=True)
    _positive(d.min_depth_m, "detections.min_depth_m")
    if not 0 < d.max_view_angle_deg < 90:
        raise ConfigError(f"detections.max_view_angle_deg: must be in (0, 90), got {d.max_view_angle_deg}")
    try:
        s.render.check("render")
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _resolve_spacing(spacing: float | str, spacings: dict[str, float], key: str) -> float:
    if isinstance(spacing, str):
        if spacing not in spacings:
            raise ConfigError(f"{key}: '{spacing}' is not a number (m) nor one of {', '.join(spacings)}")
        return float(spacings[spacing])
    _positive(spacing, key)
    return float(spacing)


def list_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``datasets/``."""
    return sorted(p.stem for p in DATASETS_DIR.glob("*.yaml"))


def scenario_path(scenario: str | Path) -> Path:
    """A scenario name (``datasets/<name>.yaml``) or a path to a YAML file."""
    p = Path(scenario)
    if p.is_file():
        return p
    if p.suffix in (".yaml", ".yml") or len(p.parts) > 1:
        raise ConfigError(f"{p}: scenario file not found")
    # A bare name is a shipped scenario, even if a folder of that name (an output) exists here.
    candidate = DATASETS_DIR / f"{scenario}.yaml"
    if candidate.is_file():
        return candidate
    raise ConfigError(
        f"scenario '{scenario}': neither a file nor a known scenario "
        f"(known: {', '.join(list_scenarios()) or 'none'})"
    )


def load_scenario(scenario: str | Path, overrides: dict[str, Any] | None = None) -> Scenario:
    """The checked scenario: the YAML, then ``overrides`` merged in; errors name the key path."""
    path = scenario_path(scenario)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: malformed YAML ({str(exc).splitlines()[0]})") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    if overrides:
        if not isinstance(overrides, dict):
            raise ConfigError(f"overrides: expected a nested mapping, got {overrides!r}")
        data = merge_dicts(data, overrides)
    try:
        s = dataclass_from_dict(Scenario, data, root="scenario")
        _validate(s)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return s


def long_corridor_overrides(n_tags: int, spacing: float = 0.6) -> dict[str, Any]:
    """Overrides of ``corridor`` for a corridor holding exactly ``n_tags`` tags (benchmarks).

    The tagged wall starts at x = 2 m like the default; the robot drives from x = 2 m to 2 m
    short of the wall's end (the camera sees about 1.9 m ahead), stopping every metre.
    """
    if n_tags < 5:
        raise ConfigError(f"long_corridor_overrides: needs at least 5 tags, got {n_tags}")
    margin, start = 0.3, 2.0
    length = spacing * (n_tags - 1) + 2.0 * margin
    return {
        "max_frames": 10_000_000,
        "tags": {"spacing": float(spacing), "end_margin": margin},
        "world": {
            "walls": [
                {
                    "name": "left",
                    "start": [start, 1.5],
                    "end": [start + length, 1.5],
                    "facing": "right",
                    "heights": [0.4],
                }
            ]
        },
        "trajectory": {"path": {"waypoints": [[start, 0.0], [start + length - 2.0, 0.0]]}},
    }


def scenario_to_dict(s: Scenario) -> dict[str, Any]:
    d = dataclasses.asdict(s)
    d["trajectory"] = {k: v for k, v in d["trajectory"].items() if v is not None}
    if d.get("simulation") is None:
        d.pop("simulation", None)
    if d.get("faults") is None:
        d.pop("faults", None)
    return d


# --- world ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class World:
    """The tags (ids (N,), sizes (N,) m, T_world_tag (N, 4, 4)) and occluder edges (E, 2, 2)."""

    family: str
    default_size: float
    tag_ids: np.ndarray
    sizes: np.ndarray
    T_world_tag: np.ndarray
    occluder_edges: np.ndarray

    def corners_world(self) -> np.ndarray:
        """(N, 4, 3) world corners in OpenCV order.

        Tag points (-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2): top-left, top-right,
        bottom-right, bottom-left of the upright marker.
        """
        signs = np.array([[-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]])
        local = signs[None] * (0.5 * self.sizes)[:, None, None]
        R_xy, t = self.T_world_tag[:, :3, :2], self.T_world_tag[:, None, :3, 3]
        return np.einsum("nij,nkj->nki", R_xy, local) + t


def build_world(s: Scenario, rng: np.random.Generator) -> World:
    """Tags along the walls in route order; hand-placement errors from ``rng``."""
    from .families import family_size

    t = s.tags
    poses: list[np.ndarray] = []
    sizes: list[float] = []
    for i, w in enumerate(s.world.walls):
        a, b = np.array(w.start, float), np.array(w.end, float)
        length = float(np.linalg.norm(b - a))
        d = (b - a) / length
        n = np.array([d[1], -d[0]]) if w.facing == "right" else np.array([-d[1], d[0]])
        z_axis = np.array([n[0], n[1], 0.0])
        y_axis = np.array([0.0, 0.0, 1.0])
        R = np.column_stack([np.cross(y_axis, z_axis), y_axis, z_axis])
        spacing = _resolve_spacing(
            w.spacing if w.spacing is not None else t.spacing, t.spacings, f"world.walls[{i}].spacing"
        )
        margin = t.end_margin if w.end_margin is None else w.end_margin
        usable = length - 2.0 * margin
        if usable < 0:
            raise ConfigError(f"world.walls[{i}]: {length:.2f} m is shorter than twice its end margin")
        count = int(math.floor(usable / spacing + 1e-9)) + 1
        first = margin + 0.5 * (usable - (count - 1) * spacing)
        size = t.size if w.size is None else w.size
        for k in range(count):
            xy = a + d * (first + k * spacing)
            for h in w.heights:
                poses.append(make_T(R, [xy[0], xy[1], h]))
                sizes.append(size)
    n_tags = len(poses)
    ids = np.arange(t.first_id, t.first_id + n_tags)
    available = family_size(t.family)
    if ids[-1] >= available:
        raise ConfigError(
            f"tags: {n_tags} tags from id {t.first_id} need ids up to {ids[-1]}, but {t.family} has "
            f"{available} (0..{available - 1}); use fewer walls, a larger spacing or a lower first_id"
        )
    for tag_id, sz in t.sizes.items():
        hits = np.nonzero(ids == tag_id)[0]
        if hits.size == 0:
            raise ConfigError(f"tags.sizes.{tag_id}: no such tag in this world (ids {ids[0]}..{ids[-1]})")
        sizes[int(hits[0])] = sz
    # Hand placement: in-plane offset and in-plane rotation of each tag (drawn for every tag,
    # in id order, so the world does not depend on anything but the scenario and the seed).
    offs = rng.standard_normal((n_tags, 2)) * t.placement_sigma_m
    angs = rng.standard_normal(n_tags) * np.radians(t.placement_sigma_deg)
    T_world_tag = np.array(poses)
    for k in range(n_tags):
        T_in_plane = make_T(so3_exp([0.0, 0.0, angs[k]]), [offs[k, 0], offs[k, 1], 0.0])
        T_world_tag[k] = T_world_tag[k] @ T_in_plane
    edges = []
    for poly in s.world.occluders:
        pts = np.array(poly, float)
        edges.extend(np.stack([pts, np.roll(pts, -1, axis=0)], axis=1))
    return World(
        family=t.family,
        default_size=t.size,
        tag_ids=ids,
        sizes=np.array(sizes, float),
        T_world_tag=T_world_tag,
        occluder_edges=np.array(edges, float).reshape(-1, 2, 2),
    )


def laser_segments(s: Scenario, world: World) -> np.ndarray:
    """(S, 2, 2) the walls a laser sees: tag walls, ``world.structure``, occluder edges (m)."""
    segs = [[w.start, w.end] for w in s.world.walls] + [[g.start, g.end] for g in s.world.structure]
    out = np.array(segs, float).reshape(-1, 2, 2)
    return np.concatenate([out, world.occluder_edges.reshape(-1, 2, 2)], axis=0)


def camera_model(s: Scenario) -> CameraModel:
    c = s.camera
    R = rpy_to_R(*np.radians(c.mount.rpy_deg)) @ R_BODY_OPTICAL
    fx, fy, cx, cy = c.intrinsics
    try:
        return CameraModel(
            name=c.name,
            width=c.width,
            height=c.height,
            fx=fx,
            fy=fy,
            cx=cx,
            cy=cy,
            distortion=tuple(c.distortion),
            T_robot_cam=make_T(R, c.mount.position),
        )
    except CalibrationError as exc:
        raise ConfigError(f"camera: {exc}") from None


# --- trajectories -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Trajectory:
    """``T_world_robot`` (F, 4, 4) at ``stamps`` (F,) s; planar ones also carry (x, y, yaw)."""

    stamps: np.ndarray
    T_world_robot: np.ndarray
    stops: list[tuple[float, float]]
    planar_xy_yaw: np.ndarray | None = None


def _left(d: np.ndarray) -> np.ndarray:
    return np.array([-d[1], d[0]])


def _path_primitives(waypoints: np.ndarray, closed: bool, radius: float) -> list[tuple]:
    """Lines and circular arcs of the rounded polyline, in driving order.

    ``("line", p0, d, length)`` and ``("arc", centre, r, phi0, sweep, length)`` (sweep signed,
    positive = left turn). A closed path runs from the midpoint of the first segment round to it.
    """
    P = [np.asarray(p, float) for p in waypoints]
    if closed:
        mid = 0.5 * (P[0] + P[1])
        seq = [mid] + P[1:] + [P[0], mid]
    else:
        seq = P
    n = len(seq)
    seg_len = [float(np.linalg.norm(seq[i + 1] - seq[i])) for i in range(n - 1)]
    # Drop zero-length segments (repeated waypoints).
    keep = [0] + [i + 1 for i in range(n - 1) if seg_len[i] > 1e-9]
    seq = [seq[i] for i in keep]
    n = len(seq)
    seg_len = [float(np.linalg.norm(seq[i + 1] - seq[i])) for i in range(n - 1)]
    dirs = [(seq[i + 1] - seq[i]) / seg_len[i] for i in range(n - 1)]
    avail = [seg_len[i] * (1.0 if (i == 0 or i == n - 2) else 0.5) for i in range(n - 1)]
    if n - 1 == 1:
        avail = seg_len[:]
    corners = []  # (t_in, t_out, arc) per interior point
    for i in range(1, n - 1):
        d_in, d_out = dirs[i - 1], dirs[i]
        turn = math.atan2(d_in[0] * d_out[1] - d_in[1] * d_out[0], float(d_in @ d_out))
        if abs(turn) < 1e-9 or radius <= 0:
            corners.append((seq[i], seq[i], None))
            continue
        half = math.tan(0.5 * abs(turn))
        tl = min(radius * half, avail[i - 1], avail[i])
        r = tl / half
        t_in, t_out = seq[i] - d_in * tl, seq[i] + d_out * tl
        centre = t_in + _left(d_in) * r * math.copysign(1.0, turn)
        phi0 = math.atan2(t_in[1] - centre[1], t_in[0] - centre[0])
        corners.append((t_in, t_out, ("arc", centre, r, phi0, turn, r * abs(turn))))
    prims: list[tuple] = []
    cursor = seq[0]
    for i in range(n - 1):
        end = corners[i][0] if i < n - 2 else seq[-1]
        length = float(np.linalg.norm(end - cursor))
        if length > 1e-12:
            prims.append(("line", cursor, dirs[i], length))
        if i < n - 2:
            if corners[i][2] is not None:
                prims.append(corners[i][2])
            cursor = corners[i][1]
    return prims


def _eval_path(prims: list[tuple], s: np.ndarray) -> np.ndarray:
    """(F, 3) x, y, heading at arc lengths ``s`` (m) along the primitives."""
    lengths = np.array([p[-1] for p in prims])
    starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    idx = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(prims) - 1)
    out = np.zeros((len(s), 3))
    for k, p in enumerate(prims):
        m = idx == k
        if not m.any():
            continue
        u = np.clip(s[m] - starts[k], 0.0, p[-1])
        if p[0] == "line":
            _, p0, d, _ = p
            out[m, 0] = p0[0] + d[0] * u
            out[m, 1] = p0[1] + d[1] * u
            out[m, 2] = math.atan2(d[1], d[0])
        else:
            _, c, r, phi0, sweep, _ = p
            sign = math.copysign(1.0, sweep)
            phi = phi0 + sign * u / r
            out[m, 0] = c[0] + r * np.cos(phi)
            out[m, 1] = c[1] + r * np.sin(phi)
            out[m, 2] = phi + sign * 0.5 * np.pi
    out[:, 2] = np.arctan2(np.sin(out[:, 2]), np.cos(out[:, 2]))
    return out


def _trapezoid(distance: float, v: float, a: float) -> tuple[float, float, float]:
    """``(duration, accel time, peak speed)`` of a rest-to-rest move with a trapezoidal speed."""
    if distance <= v * v / a:
        t_acc = math.sqrt(distance / a)
        return 2.0 * t_acc, t_acc, a * t_acc
    t_acc = v / a
    return 2.0 * t_acc + (distance - v * t_acc) / v, t_acc, v


def _trapezoid_s(tau: np.ndarray, distance: float, v: float, a: float) -> np.ndarray:
    T, t_acc, vp = _trapezoid(distance, v, a)
    tau = np.clip(tau, 0.0, T)
    s = np.where(
        tau < t_acc,
        0.5 * a * tau**2,
        np.where(
            tau <= T - t_acc,
            0.5 * a * t_acc**2 + vp * (tau - t_acc),
            distance - 0.5 * a * (T - tau) ** 2,
        ),
    )
    return np.clip(s, 0.0, distance)


def path_trajectory(s: Scenario) -> tuple[Trajectory, float]:
    """The planar robot's trajectory along the path and its natural duration (s)."""
    p = s.trajectory.path
    assert p is not None
    prims = _path_primitives(np.array(p.waypoints, float), p.closed, p.corner_radius)
    lap = float(sum(q[-1] for q in prims))
    total = lap * p.laps
    if p.stop_every is None:
        marks = [0.0, total]
    else:
        m = int(math.floor(total / p.stop_every + 1e-9))
        marks = [k * p.stop_every for k in range(m + 1)]
        if total - marks[-1] > 1e-6:
            marks.append(total)
    # Timeline: pause at marks[0], move, pause at marks[1], ..., move, pause at the end.
    # (t0, t1, s_from, s_to) per phase; a pause has s_from == s_to.
    phases: list[tuple[float, float, float, float]] = []
    t = 0.0
    stops: list[tuple[float, float]] = []
    for k, mark in enumerate(marks):
        pause = p.start_pause if k == 0 else (p.end_pause if k == len(marks) - 1 else p.stop_duration)
        if pause > 0:
            phases.append((t, t + pause, mark, mark))
            stops.append((t, t + pause))
            t += pause
        if k < len(marks) - 1:
            T, _, _ = _trapezoid(marks[k + 1] - mark, p.speed, p.acceleration)
            phases.append((t, t + T, mark, marks[k + 1]))
            t += T
    duration = t
    n = min(int(math.floor(duration * s.frame_rate + 1e-9)) + 1, s.max_frames)
    rel = np.arange(n) / s.frame_rate
    arc = np.full(n, total)
    for t0, t1, a, b in phases:
        m = (rel >= t0) & (rel < t1)
        if b == a:
            arc[m] = a
        else:
            arc[m] = a + _trapezoid_s(rel[m] - t0, b - a, p.speed, p.acceleration)
    # A closed path ends where it starts, so the arc length can wrap lap after lap.
    xyh = _eval_path(prims, arc if p.laps == 1 else np.mod(arc, lap))
    T = np.array([make_T(rot_z(h), [x, y, 0.0]) for x, y, h in xyh]).reshape(-1, 4, 4)
    stamps = s.start_stamp + rel
    if not stops or s.trajectory.path.stop_every is None:
        stops_out: list[tuple[float, float]] = []
    else:
        stops_out = [(s.start_stamp + a, s.start_stamp + b) for a, b in stops]
    return Trajectory(stamps=stamps, T_world_robot=T, stops=stops_out, planar_xy_yaw=xyh), duration


def handheld_trajectory(s: Scenario, rng: np.random.Generator) -> tuple[Trajectory, float]:
    """A smooth 6-DoF path: per quantity a seeded sum of sinusoids, yaw also turning steadily."""
    h = s.trajectory.handheld
    assert h is not None
    k = h.components
    lo, hi = h.period_range_s
    # Six quantities (x, y, z, yaw wander, pitch, roll), each with k components.
    periods = rng.uniform(lo, hi, size=(6, k))
    phases = rng.uniform(0.0, 2.0 * np.pi, size=(6, k))
    weights = rng.uniform(0.5, 1.0, size=(6, k))
    weights /= weights.sum(axis=1, keepdims=True)
    n = min(int(math.floor(h.duration * s.frame_rate + 1e-9)) + 1, s.max_frames)
    rel = np.arange(n) / s.frame_rate
    angle = 2 * np.pi * rel[None, None, :] / periods[..., None] + phases[..., None]
    waves = np.einsum("qk,qkf->qf", weights, np.sin(angle))  # (6, F), each in [-1, 1]
    pos = np.array(h.center)[:, None] + np.array(h.extent)[:, None] * waves[:3]
    yaw = np.radians(h.yaw_start_deg + h.yaw_rate_deg * rel + h.yaw_wander_deg * waves[3])
    pitch = np.radians(h.pitch_deg) * waves[4]
    roll = np.radians(h.roll_deg) * waves[5]
    T = np.array([make_T(rpy_to_R(roll[i], pitch[i], yaw[i]), pos[:, i]) for i in range(n)])
    T = T.reshape(-1, 4, 4)
    return Trajectory(stamps=s.start_stamp + rel, T_world_robot=T, stops=[]), h.duration


# --- odometry -----------------------------------------------------------------------------------


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(a), np.cos(a))


def simulate_odometry(xy_yaw: np.ndarray, spec: OdometrySpec, rng: np.random.Generator) -> np.ndarray:
    """Wheel odometry ``T_odom_robot`` (F, 4, 4), identity at frame 0.

    Each ground-truth step is decomposed into (rot1, trans, rot2) and perturbed as
    ``sample_motion_model_odometry`` (Probabilistic Robotics, table 5.6) with AMCL's "diff"
    parametrisation: sd_rot1 = sqrt(a1 rot1^2 + a2 trans^2), sd_trans = sqrt(a3 trans^2 +
    a4 (rot1^2 + rot2^2)), sd_rot2 = sqrt(a1 rot2^2 + a2 trans^2); then the systematic
    ``trans_scale`` and ``yaw_bias_deg_per_m``. The noise is one (F-1, 3) standard-normal draw,
    so a shorter run has the same first steps.
    """
    a1, a2, a3, a4 = spec.alphas
    x, y, th = xy_yaw[:, 0], xy_yaw[:, 1], xy_yaw[:, 2]
    n = len(x)
    out = np.tile(np.eye(4), (n, 1, 1))
    if n < 2:
        return out
    dx, dy = np.diff(x), np.diff(y)
    trans = np.hypot(dx, dy)
    moving = trans > 1e-9
    rot1 = np.where(moving, _wrap(np.arctan2(dy, dx) - th[:-1]), 0.0)
    rot2 = _wrap(np.diff(th) - rot1)
    # AMCL: a step backwards is a small rotation plus a negative translation, not a half turn.
    r1n = np.minimum(np.abs(rot1), np.abs(_wrap(rot1 - np.pi)))
    r2n = np.minimum(np.abs(rot2), np.abs(_wrap(rot2 - np.pi)))
    e = rng.standard_normal((n - 1, 3))
    rot1_hat = rot1 + e[:, 0] * np.sqrt(a1 * r1n**2 + a2 * trans**2)
    trans_hat = trans + e[:, 1] * np.sqrt(a3 * trans**2 + a4 * (r1n**2 + r2n**2))
    rot2_hat = rot2 + e[:, 2] * np.sqrt(a1 * r2n**2 + a2 * trans**2)
    trans_hat *= spec.trans_scale
    rot2_hat += np.radians(spec.yaw_bias_deg_per_m) * trans
    th_o = np.concatenate([[0.0], np.cumsum(rot1_hat + rot2_hat)])
    heading = th_o[:-1] + rot1_hat
    x_o = np.concatenate([[0.0], np.cumsum(trans_hat * np.cos(heading))])
    y_o = np.concatenate([[0.0], np.cumsum(trans_hat * np.sin(heading))])
    c, s_ = np.cos(th_o), np.sin(th_o)
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s_, s_, c
    out[:, 0, 3], out[:, 1, 3] = x_o, y_o
    return out


# --- visibility and projection ------------------------------------------------------------------


def _segments_cross(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Whether segments a-b and c-d properly intersect (broadcast over leading axes, last axis xy)."""

    def orient(p, q, r):
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (
            r[..., 0] - p[..., 0]
        )

    o1, o2 = orient(a, b, c), orient(a, b, d)
    o3, o4 = orient(c, d, a), orient(c, d, b)
    return (o1 * o2 < 0) & (o3 * o4 < 0)


def project_tags(
    world: World, camera: CameraModel, T_world_cam: np.ndarray, spec: DetectionsSpec
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact corners and visibility of every tag in every frame.

    Returns ``(corners_px (F, N, 4, 2) distorted px, visible (F, N) bool, unoccluded (F, N))``.
    """
    T_cam_world = np.array([inv_T(T) for T in T_world_cam]).reshape(-1, 4, 4)
    corners_w = world.corners_world()  # (N, 4, 3)
    R, t = T_cam_world[:, :3, :3], T_cam_world[:, None, None, :3, 3]
    p = np.einsum("fij,nkj->fnki", R, corners_w) + t  # (F, N, 4, 3) camera frame
    F, N = p.shape[:2]
    uv, _ = camera.project(p.reshape(-1, 3))
    uv = uv.reshape(F, N, 4, 2)
    with np.errstate(invalid="ignore"):
        in_image = camera.in_image(uv.reshape(-1, 2), spec.border_px).reshape(F, N, 4)
    visible = (p[..., 2] > spec.min_depth_m).all(axis=2) & in_image.all(axis=2)
    cam_pos = T_world_cam[:, :3, 3]  # (F, 3)
    centres = world.T_world_tag[:, :3, 3]
    normals = world.T_world_tag[:, :3, 2]
    to_cam = cam_pos[:, None, :] - centres[None]  # (F, N, 3)
    dist = np.maximum(np.linalg.norm(to_cam, axis=2), 1e-12)
    cos_view = np.einsum("fni,ni->fn", to_cam, normals) / dist
    visible &= cos_view > np.cos(np.radians(spec.max_view_angle_deg))
    with np.errstate(invalid="ignore"):
        sides = np.linalg.norm(uv - np.roll(uv, -1, axis=2), axis=3).min(axis=2)
        visible &= sides >= spec.min_side_px
    unoccluded = np.ones((F, N), bool)
    if len(world.occluder_edges):
        e = world.occluder_edges
        hit = _segments_cross(
            cam_pos[:, None, None, :2], centres[None, :, None, :2], e[None, None, :, 0], e[None, None, :, 1]
        )
        unoccluded = ~hit.any(axis=2)
        visible &= unoccluded
    return uv, visible, unoccluded


def _chunks(n: int, size: int = _CHUNK_FRAMES) -> Iterator[slice]:
    for a in range(0, n, size):
        yield slice(a, min(a + size, n))


# --- the entry point ----------------------------------------------------------------------------


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=key))


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists():
        if not out.is_dir():
            raise SequenceError(f"{out}: exists and is not a folder")
        if any(out.iterdir()) and not overwrite:
            raise SequenceError(f"{out}: folder exists and is not empty (pass --overwrite to replace it)")


def simulate(
    scenario: str | Path,
    out: Path,
    seed: int = 1,
    frames: int | None = None,
    detections_only: bool = False,
    overwrite: bool = False,
    overrides: dict | None = None,
    progress: bool = False,
    faults: str | dict | FaultSpec | None = None,
    with_laser: bool = False,
    world_seed: int | None = None,
) -> Path:
    """Simulate ``scenario`` into the sequence folder ``out`` and return its path.

    ``world_seed`` (default: ``seed``) draws the tags' hand-placement errors alone, so two runs
    with one ``world_seed`` and different seeds are two drives through one building (a mapping
    run and a run to localize against its map).

    ``frames`` caps the number of frames (the trajectory is cut there, earlier frames are
    unchanged). ``detections_only`` writes ``detections.csv`` (exact projection plus
    ``detections.pixel_sigma`` Gaussian noise) instead of rendering images. The folder is
    written beside ``out`` and renamed into place at the end; an existing non-empty ``out`` is
    an error unless ``overwrite``. ``faults`` (a :mod:`tagslam.faults` SPEC string, a mapping or
    a FaultSpec, over the scenario's ``faults:``) injects faults and writes ``faults.json``;
    without any, the output is that of the clean run. ``with_laser`` also writes ``laser/`` and
    ``map/`` (:mod:`tagslam.laser`; planar robots only), from random streams of its own, so
    every other file is byte-identical to the run without it.
    """
    out = Path(out)
    if frames is not None and frames < 1:
        raise ConfigError(f"frames: must be at least 1, got {frames}")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed: must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    if world_seed is None:
        world_seed = seed
    if not isinstance(world_seed, (int, np.integer)) or world_seed < 0:
        raise ConfigError(f"world_seed: must be a non-negative integer, got {world_seed!r}")
    world_seed = int(world_seed)
    src = scenario_path(scenario)
    scn = load_scenario(src, overrides)
    fault_spec = resolve_fault_spec(scn.faults, faults)
    if fault_spec.odom_slip and not (scn.odometry.enabled and scn.trajectory.type == "path"):
        raise ConfigError(f"faults.odom_slip: scenario {scn.name} has no wheel odometry to slip")
    scn.faults = fault_spec.to_dict() if fault_spec.active else None
    if with_laser and scn.trajectory.type != "path":
        raise ConfigError(
            f"scenario {scn.name}: --with-laser needs a planar robot (trajectory.type: path), "
            f"this one is {scn.trajectory.type}"
        )
    _check_out(out, overwrite)
    if frames is not None:
        scn.max_frames = min(scn.max_frames, frames)

    camera = camera_model(scn)
    world = build_world(scn, _rng(world_seed, _RNG_WORLD))
    if scn.trajectory.type == "path":
        traj, duration = path_trajectory(scn)
    else:
        traj, duration = handheld_trajectory(scn, _rng(seed, _RNG_TRAJECTORY))
    n = len(traj.stamps)
    if int(math.floor(duration * scn.frame_rate + 1e-9)) + 1 > n:
        log.info("%s: trajectory of %.1f s cut at %d frames", scn.name, duration, n)
    T_world_cam = traj.T_world_robot @ camera.T_robot_cam

    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp.mkdir()
    except OSError as exc:
        raise SequenceError(f"{out}: cannot write the sequence here ({exc.strerror or exc})") from None
    try:
        mode = "detections" if detections_only else "images"
        counts, plan = _write_observations(
            tmp, scn, world, camera, traj, T_world_cam, seed, detections_only, progress, fault_spec
        )
        _write_common(tmp, scn, world, camera, traj, seed, counts, mode, src, frames, plan, with_laser, world_seed)
        if with_laser:
            _write_laser(tmp, scn, world, traj, seed)
        if out.exists():
            trash = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
            out.rename(trash)
            tmp.rename(out)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info(
        "simulated %s (%s, seed %d): %d frames, %d tags -> %s",
        scn.name,
        mode,
        seed,
        n,
        len(world.tag_ids),
        out,
    )
    return out


def _write_observations(
    root: Path,
    scn: Scenario,
    world: World,
    camera: CameraModel,
    traj: Trajectory,
    T_world_cam: np.ndarray,
    seed: int,
    detections_only: bool,
    progress: bool,
    fault_spec: FaultSpec | None = None,
) -> tuple[np.ndarray, FaultPlan | None]:
    """frames.csv, images/ or detections.csv, groundtruth/corners.csv; returns visible counts
    (N,) and the fault plan (None without faults). corners.csv is the clean world's."""
    n = len(traj.stamps)
    counts = np.zeros(len(world.tag_ids), int)
    exact_rows: list[Detection] = []
    noisy_rows: list[Detection] = []
    rng_pix = _rng(seed, _RNG_PIXELS)
    sigma = scn.detections.pixel_sigma
    for sl in _chunks(n):
        uv, visible, _ = project_tags(world, camera, T_world_cam[sl], scn.detections)
        counts += visible.sum(axis=0)
        # Noise for every tag and frame (visible or not), in frame order: independent of
        # visibility and of where the run is cut.
        noise = rng_pix.standard_normal(uv.shape) * sigma if detections_only else None
        for f_local, j in zip(*np.nonzero(visible)):
            f, tag_id = sl.start + int(f_local), int(world.tag_ids[j])
            exact_rows.append(Detection(frame=f, tag_id=tag_id, corners_px=uv[f_local, j]))
            if noise is not None:
                noisy = uv[f_local, j] + noise[f_local, j]
                noisy_rows.append(Detection(frame=f, tag_id=tag_id, corners_px=noisy))
    write_detections_csv(root / "groundtruth" / "corners.csv", exact_rows)
    plan = None
    if fault_spec is not None and fault_spec.active:
        plan = plan_faults(
            fault_spec,
            np.random.SeedSequence(seed, spawn_key=(_RNG_FAULTS,)),
            world,
            camera,
            T_world_cam,
            traj.T_world_robot,
            traj.stamps,
            scn.detections,
            exact_rows,
        )
    if detections_only:
        write_detections_csv(root / "detections.csv", plan.detections(noisy_rows) if plan else noisy_rows)
        infos = [FrameInfo(index=i, stamp=float(t), image=None) for i, t in enumerate(traj.stamps)]
    else:
        infos = _render_images(root, scn, world, camera, traj, T_world_cam, seed, progress, plan)
    write_frames_csv(root / "frames.csv", plan.frames(infos) if plan else infos, root)
    return counts, plan


def _render_images(
    root: Path,
    scn: Scenario,
    world: World,
    camera: CameraModel,
    traj: Trajectory,
    T_world_cam: np.ndarray,
    seed: int,
    progress: bool,
    plan: FaultPlan | None = None,
) -> list[FrameInfo]:
    from tqdm import tqdm

    from .render import MarkerRenderer

    setup = np.random.SeedSequence(seed, spawn_key=(_RNG_RENDER,))
    renderer = MarkerRenderer(camera, world.family, scn.render, seed=setup)
    images = root / "images"
    images.mkdir()
    ext = renderer.extension
    infos: list[FrameInfo] = []
    pending: list[Future] = []

    def save(path: Path, img: np.ndarray) -> None:
        data, _ = renderer.encode(img)
        path.write_bytes(data)

    with ThreadPoolExecutor(max_workers=2) as pool:
        for sl in _chunks(len(traj.stamps)):
            _, _, unoccluded = project_tags(world, camera, T_world_cam[sl], scn.detections)
            for f_local in tqdm(
                range(sl.stop - sl.start), desc="render", unit="frame", disable=not progress, leave=False
            ):
                f = sl.start + f_local
                if plan is not None and not plan.keeps_frame(f):
                    continue  # a dropped frame: no image
                keep = unoccluded[f_local]
                T_cam_tag = inv_T(T_world_cam[f]) @ world.T_world_tag[keep]
                stamp = float(traj.stamps[f])
                rng = _rng(seed, _RNG_FRAME, f)
                ids, sizes = world.tag_ids[keep], world.sizes[keep]
                if plan is not None:
                    ids, sizes, T_cam_tag = plan.render_tags(f, ids, sizes, T_cam_tag)
                img = renderer.render(ids, sizes, T_cam_tag, stamp, rng)
                if plan is not None:
                    img = plan.image(f, img, scn.render.noise_sigma)
                path = images / f"{f:06d}{ext}"
                pending.append(pool.submit(save, path, img))
                if len(pending) > 8:  # bound the images waiting to be encoded
                    pending.pop(0).result()
                infos.append(FrameInfo(index=f, stamp=float(traj.stamps[f]), image=path))
        for fut in pending:
            fut.result()
    return infos


def _write_common(
    root: Path,
    scn: Scenario,
    world: World,
    camera: CameraModel,
    traj: Trajectory,
    seed: int,
    counts: np.ndarray,
    mode: str,
    src: Path,
    frames: int | None,
    plan: FaultPlan | None = None,
    with_laser: bool = False,
    world_seed: int | None = None,
) -> None:
    sizes = {
        int(i): float(s)
        for i, s in zip(world.tag_ids, world.sizes)
        if abs(s - world.default_size) > 1e-12
    }
    spec = TagSpec(family=world.family, default_size=world.default_size, sizes=sizes)
    write_sequence_yaml(
        root / "sequence.yaml",
        scn.name,
        camera,
        spec,
        scn.frame_rate,
        extra={"simulation": {"scenario": scn.name, "seed": seed, "mode": mode}},
    )
    if scn.odometry.enabled and traj.planar_xy_yaw is not None:
        T_odom_robot = simulate_odometry(traj.planar_xy_yaw, scn.odometry, _rng(seed, _RNG_ODOMETRY))
        if plan is not None:
            T_odom_robot = plan.odometry(T_odom_robot)
        write_odometry_csv(root / "odometry.csv", traj.stamps, T_odom_robot)
    gt = root / "groundtruth"
    write_tum(gt / "trajectory.tum", traj.stamps, traj.T_world_robot)
    write_tags_yaml(
        gt / "tags.yaml",
        [
            TagEstimate(
                tag_id=int(i),
                family=world.family,
                size=float(s),
                T_world_tag=T,
                covariance=None,
                observations=int(c),
            )
            for i, s, T, c in zip(world.tag_ids, world.sizes, world.T_world_tag, counts)
        ],
    )
    if traj.stops:
        last = float(traj.stamps[-1])
        # A cut run keeps the stops it reached, the last one ending with the last frame.
        stops = [(a, min(b, last)) for a, b in traj.stops if a <= last + 1e-9]
        write_stops_csv(gt / "stops.csv", stops)
    resolved = scenario_to_dict(scn)
    resolved["simulation"] = {
        "seed": seed,
        **({"world_seed": world_seed} if world_seed is not None and world_seed != seed else {}),
        "mode": mode,
        "frames": len(traj.stamps),
        "frames_requested": frames,
        "source": str(src),
        **({"with_laser": True} if with_laser else {}),
    }
    write_yaml(gt / "scenario.resolved.yaml", resolved)
    if plan is not None:
        write_json(root / FAULTS_FILE, {"seed": seed, **plan.to_json()})


def _write_laser(root: Path, scn: Scenario, world: World, traj: Trajectory, seed: int) -> None:
    """laser/scans.csv, laser/laser.yaml, map/map.pgm, map/map.yaml (see :mod:`tagslam.laser`)."""
    from .laser import (
        LASER_DIR,
        LASER_FILE,
        MAP_DIR,
        SCANS_FILE,
        rasterize_walls,
        simulate_scans,
        write_laser_spec,
        write_occupancy_map,
        write_scans,
    )

    segments = laser_segments(scn, world)
    info = scn.laser.info()
    ranges = simulate_scans(
        traj.T_world_robot, info, segments, _rng(seed, _RNG_LASER, 0), _rng(seed, _RNG_LASER, 1)
    )
    (root / LASER_DIR).mkdir()
    write_scans(root / LASER_DIR / SCANS_FILE, traj.stamps, ranges)
    write_laser_spec(root / LASER_DIR / LASER_FILE, info)
    grid = rasterize_walls(
        segments,
        scn.laser.map_resolution,
        traj.T_world_robot[0, :2, 3],
        scn.laser.map_margin,
        where=f"scenario {scn.name}",
    )
    write_occupancy_map(root / MAP_DIR, grid)
    log.info(
        "%s: laser of %d beams at %d stamps, map %dx%d cells of %.3f m",
        scn.name,
        info.beams,
        len(traj.stamps),
        grid.cells.shape[1],
        grid.cells.shape[0],
        grid.resolution,
    )


from . import callable_module as _callable_module  # noqa: E402 - after the function it names

_callable_module(__name__, "simulate")  # tagslam.simulate(...) after the module loaded (see there)
