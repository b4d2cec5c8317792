"""Simulated sequences: a seeded world of tags, a trajectory, wheel odometry, images or detections.

:func:`simulate` writes a tagslam sequence folder (see :mod:`tagslam.io.sequence`) with ground
truth beside it::

    sequence.yaml  frames.csv  images/ | detections.csv  odometry.csv (when the scenario has it)
    groundtruth/trajectory.tum         T_world_robot at every frame stamp
    groundtruth/tags.yaml              T_world_tag (covariance null, observations = frames seen)
    groundtruth/corners.csv            exact (noise-free) corners of every visible tag, px
    groundtruth/stops.csv              the marked stop positions (scenarios with stops)
    groundtruth/scenario.resolved.yaml the scenario as run, with seed and mode; it can be
                                       passed back as ``scenario`` to repeat the run
    faults.json                        with ``faults``: every injected fault (tagslam.sim.faults);
                                       groundtruth/ then still holds the true, unfaulted world
    laser/scans.csv, laser/laser.yaml  with ``with_laser``: a planar laser's ranges at every
    map/map.pgm, map/map.yaml          pose stamp and the occupancy map of the walls (ROS
                                       map_server), see :mod:`tagslam.io.laser`

Frames: world in metres, z up; robot REP-103 (x forward, y left, z up); camera OpenCV optical;
tag frame at the centre of the black square, x right, y up, z out of the face (size = edge of
the black square). A tag is *visible* in a frame when its four corners are in front of the
camera (depth > ``detections.min_depth_m``), inside the image by ``detections.border_px``, its
normal within ``detections.max_view_angle_deg`` of the line of sight, its shortest projected
side at least ``detections.min_side_px``, and no occluder lies between camera and tag centre.
Visible tags are what ``detections.csv`` holds and what ``observations`` counts.

Randomness: ``numpy.random.default_rng`` on ``SeedSequence(seed, spawn_key=(purpose, ...))``,
one stream per purpose (tag placement, trajectory, odometry, pixel noise, rendering set-up, and
one per rendered frame, two for the laser). Per-frame draws are sequential within their stream,
so truncating a run with ``frames`` leaves every earlier frame byte-identical; the same seed
gives the same files.

Scenario YAML schema (every key optional; defaults in brackets; unknown keys are a
:class:`~tagslam.core.errors.ConfigError` naming the key's path, e.g. ``world.walls[0].facing``)::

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
      family: tag36h11                 # a tagslam.core.families name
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
    render:                            # tagslam.sim.render.RenderOptions (images mode)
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
      beams: 181                       # (path trajectories only; see tagslam.sim.laser)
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
    faults: null                       # {key: value} of tagslam.sim.faults (wrong_id: 0.05, ...);
                                       # the ``faults`` argument / --faults overrides it per key

``overrides`` (a nested dict) are merged into the scenario before it is checked; lists are
replaced whole.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import uuid
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

from tagslam.core.camera import CameraModel
from tagslam.core.errors import ConfigError, SequenceError
from tagslam.core.geometry import inv_T
from tagslam.core.records import Detection, FrameInfo, TagEstimate, TagSpec
from tagslam.io.formats import write_json, write_tags_yaml, write_tum, write_yaml
from tagslam.io.laser import (
    LASER_DIR,
    LASER_FILE,
    MAP_DIR,
    SCANS_FILE,
    write_laser_spec,
    write_occupancy_map,
    write_scans,
)
from tagslam.io.sequence import (
    write_detections_csv,
    write_frames_csv,
    write_odometry_csv,
    write_sequence_yaml,
    write_stops_csv,
)
from tagslam.sim.faults import FAULTS_FILE, FaultPlan, FaultSpec, plan_faults, resolve_fault_spec
from tagslam.sim.laser import rasterize_walls, simulate_scans
from tagslam.sim.render import MarkerRenderer
from tagslam.sim.scenario import Scenario, load_scenario, scenario_path, scenario_to_dict
from tagslam.sim.trajectory import (
    Trajectory,
    handheld_trajectory,
    path_trajectory,
    simulate_odometry,
)
from tagslam.sim.world import World, build_world, camera_model, laser_segments, project_tags

log = logging.getLogger(__name__)


# Purposes of the random streams: SeedSequence(seed, spawn_key=(purpose, ...)).
_RNG_WORLD, _RNG_TRAJECTORY, _RNG_ODOMETRY, _RNG_PIXELS, _RNG_RENDER, _RNG_FRAME = range(6)
_RNG_FAULTS = 6  # tagslam.sim.faults: its own streams, so a faulted run's clean part is unchanged
_RNG_LASER = 7  # (7, 0) range noise, (7, 1) dropouts: the laser changes no other output
_CHUNK_FRAMES = 1024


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
            raise SequenceError(
                f"{out}: folder exists and is not empty (pass --overwrite to replace it)"
            )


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
    an error unless ``overwrite``. ``faults`` (a :mod:`tagslam.sim.faults` SPEC string, a mapping or
    a FaultSpec, over the scenario's ``faults:``) injects faults and writes ``faults.json``;
    without any, the output is that of the clean run. ``with_laser`` also writes ``laser/`` and
    ``map/`` (:mod:`tagslam.sim.laser`; planar robots only), from random streams of its own, so
    every other file is byte-identical to the run without it.
    """
    out = Path(out)
    seed, world_seed = _checked_seeds(frames, seed, world_seed)
    src = scenario_path(scenario)
    scn, fault_spec = _run_scenario(src, overrides, faults, frames, with_laser)
    _check_out(out, overwrite)

    camera = camera_model(scn)
    world = build_world(scn, _rng(world_seed, _RNG_WORLD))
    traj = _trajectory(scn, seed)
    T_world_cam = traj.T_world_robot @ camera.T_robot_cam

    tmp = _temp_folder_beside(out)
    try:
        mode = "detections" if detections_only else "images"
        counts, plan = _write_observations(
            tmp, scn, world, camera, traj, T_world_cam, seed, detections_only, progress, fault_spec
        )
        _write_common(
            tmp,
            scn,
            world,
            camera,
            traj,
            seed,
            counts,
            mode,
            src,
            frames,
            plan,
            with_laser,
            world_seed,
        )
        if with_laser:
            _write_laser(tmp, scn, world, traj, seed)
        _move_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info(
        "simulated %s (%s, seed %d): %d frames, %d tags -> %s",
        scn.name,
        mode,
        seed,
        len(traj.stamps),
        len(world.tag_ids),
        out,
    )
    return out


def _checked_seeds(frames: int | None, seed: int, world_seed: int | None) -> tuple[int, int]:
    """``seed`` and ``world_seed`` (default: ``seed``) as ints; a ConfigError unless they are
    non-negative integers and ``frames`` (if given) is at least 1."""
    if frames is not None and frames < 1:
        raise ConfigError(f"frames: must be at least 1, got {frames}")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed: must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    if world_seed is None:
        world_seed = seed
    if not isinstance(world_seed, (int, np.integer)) or world_seed < 0:
        raise ConfigError(f"world_seed: must be a non-negative integer, got {world_seed!r}")
    return seed, int(world_seed)


def _run_scenario(
    src: Path,
    overrides: dict | None,
    faults: str | dict | FaultSpec | None,
    frames: int | None,
    with_laser: bool,
) -> tuple[Scenario, FaultSpec]:
    """The scenario of this run: ``overrides`` merged in, ``faults`` resolved over its own
    (recorded in ``scenario.faults`` when any is active), ``max_frames`` capped at ``frames``.
    A ConfigError if the faults or the laser need what the scenario does not have."""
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
    if frames is not None:
        scn.max_frames = min(scn.max_frames, frames)
    return scn, fault_spec


def _trajectory(scn: Scenario, seed: int) -> Trajectory:
    """The robot's path (planar) or the hand-held camera's motion (random, from ``seed``),
    at most ``scn.max_frames`` frames."""
    if scn.trajectory.type == "path":
        traj, duration = path_trajectory(scn)
    else:
        traj, duration = handheld_trajectory(scn, _rng(seed, _RNG_TRAJECTORY))
    n = len(traj.stamps)
    if math.floor(duration * scn.frame_rate + 1e-9) + 1 > n:
        log.info("%s: trajectory of %.1f s cut at %d frames", scn.name, duration, n)
    return traj


def _temp_folder_beside(out: Path) -> Path:
    """A new empty folder beside ``out`` to write the sequence into (a SequenceError if the
    folder cannot be made)."""
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp.mkdir()
    except OSError as exc:
        raise SequenceError(
            f"{out}: cannot write the sequence here ({exc.strerror or exc})"
        ) from None
    return tmp


def _move_into_place(tmp: Path, out: Path) -> None:
    """Rename the finished ``tmp`` to ``out``, replacing (then deleting) a previous ``out``."""
    if out.exists():
        trash = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
        out.rename(trash)
        tmp.rename(out)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        tmp.rename(out)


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
        write_detections_csv(
            root / "detections.csv", plan.detections(noisy_rows) if plan else noisy_rows
        )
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
                range(sl.stop - sl.start),
                desc="render",
                unit="frame",
                disable=not progress,
                leave=False,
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
        T_odom_robot = simulate_odometry(
            traj.planar_xy_yaw, scn.odometry, _rng(seed, _RNG_ODOMETRY)
        )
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
    """laser/scans.csv, laser/laser.yaml, map/map.pgm, map/map.yaml (:mod:`tagslam.io.laser`),
    of the simulated laser and walls (:mod:`tagslam.sim.laser`)."""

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
