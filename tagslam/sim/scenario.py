"""Scenario files: the schema of a scenario YAML, checked when loaded.

Every key is described in :mod:`tagslam.sim.simulate`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from tagslam.core.config import dataclass_from_dict, merge_dicts
from tagslam.core.errors import ConfigError
from tagslam.core.families import check_family
from tagslam.core.resources import DATASETS_DIR, names_in
from tagslam.sim.laser import LaserSpec
from tagslam.sim.render import RenderOptions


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
        raise ConfigError(
            f"{key}: must be {'non-negative' if allow_zero else 'positive'}, got {value}"
        )


def _check_segment(seg: WallSpec | SegmentSpec, key: str) -> None:
    """A wall's ``start`` and ``end``: two [x, y] points, apart."""
    ends = []
    for part in ("start", "end"):
        point = getattr(seg, part)
        if point is None:
            raise ConfigError(f"{key}.{part}: missing (m, world [x, y])")
        ends.append(_numbers(point, 2, f"{key}.{part}"))
    (x0, y0), (x1, y1) = ends
    if np.hypot(x1 - x0, y1 - y0) < 1e-6:
        raise ConfigError(f"{key}: start and end are the same point")


def _validate(s: Scenario) -> None:
    """ConfigError naming the key path of the first setting of ``s`` that cannot be used,
    section by section; fills in a missing ``trajectory.path`` or ``handheld``."""
    _positive(s.frame_rate, "frame_rate")
    if s.max_frames < 1:
        raise ConfigError(f"max_frames: must be at least 1, got {s.max_frames}")
    _check_camera(s.camera)
    _check_tags(s.tags)
    _check_world(s.world, s.tags.spacings)
    s.laser.check("laser")
    _check_trajectory(s.trajectory, s.odometry)
    _check_odometry(s.odometry)
    _check_detections(s.detections)
    try:
        s.render.check("render")
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _check_camera(c: CameraSpec) -> None:
    _numbers(c.intrinsics, 4, "camera.intrinsics")
    if len(c.distortion) not in (4, 5):
        raise ConfigError(
            f"camera.distortion: needs 4 or 5 numbers (k1, k2, p1, p2, k3), got {c.distortion}"
        )
    _numbers(c.mount.position, 3, "camera.mount.position")
    _numbers(c.mount.rpy_deg, 3, "camera.mount.rpy_deg")


def _check_tags(t: TagsSpec) -> None:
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


def _check_world(world: WorldSpec, spacings: dict[str, float]) -> None:
    """The walls (``spacings``: the tags' named spacings a wall may use), occluders, structure."""
    if not world.walls:
        raise ConfigError("world.walls: a scenario needs at least one wall with tags")
    for i, w in enumerate(world.walls):
        key = f"world.walls[{i}]"
        _check_segment(w, key)
        if w.facing not in ("left", "right"):
            raise ConfigError(f"{key}.facing: '{w.facing}' is not left or right")
        if not w.heights:
            raise ConfigError(f"{key}.heights: needs at least one height (m)")
        if w.spacing is not None:
            _resolve_spacing(w.spacing, spacings, f"{key}.spacing")
        if w.size is not None:
            _positive(w.size, f"{key}.size")
        if w.end_margin is not None:
            _positive(w.end_margin, f"{key}.end_margin", allow_zero=True)
    for i, poly in enumerate(world.occluders):
        if len(poly) < 3 or any(len(p) != 2 for p in poly):
            raise ConfigError(f"world.occluders[{i}]: needs a polygon of at least 3 [x, y] points")
    for i, seg in enumerate(world.structure):
        _check_segment(seg, f"world.structure[{i}]")


def _check_trajectory(tr: TrajectorySpec, odometry: OdometrySpec) -> None:
    """The trajectory's type and its section (the defaults if missing, set on ``tr``)."""
    if tr.type not in ("path", "handheld"):
        raise ConfigError(f"trajectory.type: '{tr.type}' is not path or handheld")
    other = "handheld" if tr.type == "path" else "path"
    if getattr(tr, other) is not None:
        raise ConfigError(f"trajectory.{other}: given, but trajectory.type is {tr.type}")
    if tr.type == "path":
        tr.path = tr.path or PathSpec()
        _check_path(tr.path)
    else:
        tr.handheld = tr.handheld or HandheldSpec()
        _check_handheld(tr.handheld)
        if odometry.enabled:
            raise ConfigError(
                "odometry.enabled: wheel odometry needs a planar robot (trajectory.type: path); "
                "set odometry.enabled: false"
            )


def _check_path(p: PathSpec) -> None:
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


def _check_handheld(h: HandheldSpec) -> None:
    _positive(h.duration, "trajectory.handheld.duration")
    _numbers(h.center, 3, "trajectory.handheld.center")
    _numbers(h.extent, 3, "trajectory.handheld.extent")
    lo, hi = _numbers(h.period_range_s, 2, "trajectory.handheld.period_range_s")
    if not 0 < lo <= hi:
        raise ConfigError(
            f"trajectory.handheld.period_range_s: needs 0 < min <= max, got {[lo, hi]}"
        )
    if h.components < 1:
        raise ConfigError("trajectory.handheld.components: must be at least 1")


def _check_odometry(o: OdometrySpec) -> None:
    if len(o.alphas) != 4 or any(a < 0 for a in o.alphas):
        raise ConfigError(f"odometry.alphas: needs 4 non-negative numbers, got {o.alphas}")
    _positive(o.trans_scale, "odometry.trans_scale")


def _check_detections(d: DetectionsSpec) -> None:
    _positive(d.pixel_sigma, "detections.pixel_sigma", allow_zero=True)
    _positive(d.min_side_px, "detections.min_side_px", allow_zero=True)
    _positive(d.border_px, "detections.border_px", allow_zero=True)
    _positive(d.min_depth_m, "detections.min_depth_m")
    if not 0 < d.max_view_angle_deg < 90:
        raise ConfigError(
            f"detections.max_view_angle_deg: must be in (0, 90), got {d.max_view_angle_deg}"
        )


def _resolve_spacing(spacing: float | str, spacings: dict[str, float], key: str) -> float:
    if isinstance(spacing, str):
        if spacing not in spacings:
            raise ConfigError(
                f"{key}: '{spacing}' is not a number (m) nor one of {', '.join(spacings)}"
            )
        return float(spacings[spacing])
    _positive(spacing, key)
    return float(spacing)


def list_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``datasets/``."""
    return names_in(DATASETS_DIR)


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
