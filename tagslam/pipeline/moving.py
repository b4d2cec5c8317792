"""Moving bodies and a static rig in a run (``bodies`` of the config, :mod:`tagslam.core.bodies`).

Before the backend, the observations of moving bodies' tags are taken out of what it sees
(:func:`split_observations`): the map graph holds the static tags and the rig only, so a tag
moving with its body is never gated as a moved tag or a second tag of its id. After it, they
are solved in the body graph (:func:`tagslam.backends.graph_bodies.solve_bodies`) with the rig's
poses and the extrinsics as the backend left them (:func:`add_bodies`), and each body's own
odometry where it has one (:func:`tagslam.io.body_odometry.body_odometry`). With a static rig the
backend sees no observation at all (a static camera seeing a map tag would only calibrate the
camera, which the body graph does not do: those are left out with one warning) and every frame
has the rig's one pose. With ``bodies.amnesia`` and a moving rig without odometry the map tags'
observations join the body graph's frame-by-frame solve too (:func:`amnesia_map`): every frame
restarts from the priors, as TagSLAM's does, and its rig pose and the map's tags are that
frame's solve. With ``bodies.online`` the moving bodies are also tracked during the run, frame
by frame after the backend's (:func:`online_bodies`, :mod:`tagslam.backends.bodies_online`).
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

import numpy as np

from tagslam.backends.bodies_online import OnlineBodies
from tagslam.backends.graph_bodies import solve_bodies
from tagslam.backends.graph_joint import JointResult, joint_map
from tagslam.backends.reprojection import CornerRefinement
from tagslam.core.config import CalibrationConfig, Config
from tagslam.core.geometry import T_to_pos_quat
from tagslam.core.records import Estimates, Observation, Sequence
from tagslam.io.body_odometry import body_odometry

log = logging.getLogger(__name__)


def has_bodies(cfg: Config) -> bool:
    return bool(cfg.bodies.moving) or cfg.bodies.static_rig


def map_tag_ids(cfg: Config) -> set[int]:
    """The tags that are the map's for certain: known and board tags."""
    ids = {k.id for k in cfg.tags.known} | {k.id for b in cfg.tags.boards for k in b.tags}
    return {int(t) for t in ids if t is not None}


def split_observations(
    cfg: Config, observations: dict[int, list[Observation]]
) -> tuple[dict[int, list[Observation]], dict[int, list[Observation]]]:
    """``(map, moving)``: per frame, the observations the backend gets and those of moving
    bodies' tags; with a static rig the backend gets none (see the module docstring)."""
    map_tags = map_tag_ids(cfg)
    main: dict[int, list[Observation]] = {}
    moving: dict[int, list[Observation]] = {}
    left_out: set[int] = set()
    for frame, obs in observations.items():
        main[frame] = []
        for o in obs:
            if cfg.bodies.body_of(o.tag_id, map_tags) is not None:
                moving.setdefault(frame, []).append(o)
            elif cfg.bodies.static_rig:
                left_out.add(o.tag_id)
            else:
                main[frame].append(o)
    if left_out:
        log.warning(
            "tag(s) %s of the map seen by cameras on a static rig: left out (a static camera's "
            "view of a static tag only calibrates the camera, which tagslam does not do yet)",
            ", ".join(map(str, sorted(left_out))),
        )
    return main, moving


def online_bodies(
    cfg: Config, seq: Sequence, odometry: dict[str, dict[int, np.ndarray]]
) -> OnlineBodies | None:
    """``bodies.online``: the moving bodies' online graph of the run (the cameras' extrinsics
    as the sequence gives them, each body's ``odometry``, :func:`body_odometry`), None without
    moving bodies or with it off."""
    if not (cfg.bodies.online and cfg.bodies.moving):
        return None
    T_rig_cam = {c.name: c.T_robot_cam for c in seq.cameras}
    map_tags = map_tag_ids(cfg)
    return OnlineBodies(
        cfg,
        T_rig_cam,
        lambda t: cfg.bodies.body_of(t, map_tags),
        odometry,
        {f.index: f.stamp for f in seq.frames},
    )


def backend_config(cfg: Config) -> Config:
    """The map backend's config: with a static rig, its cameras are the body graph's."""
    if cfg.bodies.static_rig:
        return dataclasses.replace(cfg, calibration=CalibrationConfig())
    return cfg


def add_bodies(
    cfg: Config,
    seq: Sequence,
    est: Estimates,
    moving: dict[int, list[Observation]],
    late: dict[int, list[Observation]] | None = None,
    map_observations: dict[int, list[Observation]] | None = None,
    refined: CornerRefinement | None = None,
    odometry: dict[str, dict[int, np.ndarray]] | None = None,
) -> None:
    """Solve the body graph after the backend and put it into ``est``: the bodies' poses and
    tags, and with a static rig its pose at every frame and the cameras it calibrated;
    ``late``: moving bodies' observations that place nothing (``backend.corners_steep_views``);
    ``map_observations``: the backend's, for :func:`amnesia_map`; ``refined``: the backend's
    corner refinement, for ``bodies.joint`` (the rig's poses, the map's tags and the calibrated
    extrinsics then the joint solve's, :mod:`tagslam.backends.graph_joint`)."""
    if not has_bodies(cfg):
        return
    cameras = {c.name: c for c in seq.cameras}
    T_rig_cam = {c.name: c.T_robot_cam for c in seq.cameras}
    T_rig_cam.update(est.T_robot_cam)  # the extrinsics the backend calibrated
    map_tags = map_tag_ids(cfg)
    sol = solve_bodies(
        cfg,
        moving,
        cameras,
        T_rig_cam,
        est.T_world_robot,
        lambda t: cfg.bodies.body_of(t, map_tags),
        late,
        marginals=cfg.bodies.static_rig,  # camera_poses.yaml's R of the cameras it calibrates
        amnesia_map=amnesia_map(cfg, seq, est, map_observations),
        odometry=body_odometry(cfg, seq) if odometry is None else odometry,
        stamps={f.index: f.stamp for f in seq.frames},
        joint=joint_map(refined) if cfg.bodies.joint else None,
    )
    est.T_world_robot.update(sol.T_world_rig_frames)
    for tid, T in sol.map_tags.items():
        if tid in est.tags:
            est.tags[tid] = dataclasses.replace(est.tags[tid], T_world_tag=T)
    est.body_poses = {n: t.T_world_body for n, t in sol.bodies.items()}
    est.body_tags = {n: t.T_body_tag for n, t in sol.bodies.items()}
    if sol.joint is not None:
        _joint_into(est, sol.joint, sol.info["joint"])
    if sol.T_world_rig is not None:
        est.T_world_robot = {f.index: sol.T_world_rig for f in seq.frames}
        for name, T in sol.T_rig_cam.items():
            n = sum(1 for v in moving.values() for o in v if o.camera == name)
            est.extrinsics[name] = {
                "T_robot_cam": T,
                "prior": True,
                "observations": n,
                "covariance": sol.T_rig_cam_covariance.get(name),
            }
    if cfg.bodies.joint and "joint" not in sol.info:
        sol.info["joint"] = {"ran": False, "why": _joint_skipped(cfg, refined)}
    est.polish = {**est.polish, "bodies": sol.info}
    if est.corners_used is not None or not est.tags:  # else the map's part is not known
        est.corners_used = (est.corners_used or set()) | sol.used


def _joint_into(est: Estimates, joint: JointResult, info: dict[str, Any]) -> None:
    """The calibrated extrinsics the joint solve moved and its marginals, into ``est`` (its
    rig poses and tags are ``T_world_rig_frames`` and ``map_tags``), and ``graph_error`` the
    map's cost at the joint solution: report.json's final figures are the final solution's
    (``polish.corner_refinement`` stays the record of the map refinement's own solve, as
    ``polish`` is of isam2's; ``polish.bodies.joint`` has the map's corner RMS before and after
    the joint solve; tests/test_graph_joint.py::test_the_report_describes_the_joint_solution)."""
    est.graph_error = info["map_cost_after"]
    for tid, C in joint.tag_covariance.items():
        if tid in est.tags:
            est.tags[tid] = dataclasses.replace(est.tags[tid], covariance=C)
    if joint.rig_covariance:
        est.robot_covariances = dict(joint.rig_covariance)
    for name, T in joint.T_robot_cam.items():
        if name in est.extrinsics:
            cov = joint.camera_covariance.get(name, est.extrinsics[name].get("covariance"))
            est.extrinsics[name] = {**est.extrinsics[name], "T_robot_cam": T, "covariance": cov}


def _joint_skipped(cfg: Config, refined: CornerRefinement | None) -> str:
    """Why ``bodies.joint`` did not run where the body graph did not say."""
    if cfg.bodies.static_rig:
        return "static rig"
    if cfg.bodies.amnesia:
        return "amnesia"
    if refined is None or refined.problem is None:
        return "no corner refinement of the map (backend.factor_model: corners)"
    return "no body observation placed"


def amnesia_map(
    cfg: Config,
    seq: Sequence,
    est: Estimates,
    observations: dict[int, list[Observation]] | None,
) -> tuple[dict[int, list[Observation]], dict[int, tuple[np.ndarray, float, float]]] | None:
    """With ``bodies.amnesia`` and a moving rig without odometry: the map tags' observations
    the backend's final solve used (all it had where it ran none) and the priors of the map's
    known tags, for the body graph's frame-by-frame solve (TagSLAM restarts every frame from
    the priors: the rig's pose of a frame and the map's tags then rest on that frame's views
    and the priors alone; tags.yaml holds each tag's copy of the last frame that saw it, as
    TagSLAM's result is its last graph). None otherwise: the backend's rig and map stay."""
    if not cfg.bodies.amnesia or cfg.bodies.static_rig or not observations:
        return None
    if seq.odometry is not None and cfg.odometry.use:
        log.info("amnesia with odometry: the rig's track and the map stay the backend's")
        return None
    used = est.corners_used
    obs = {
        f: [o for o in v if used is None or (o.frame, o.camera, o.tag_id) in used]
        for f, v in observations.items()
    }
    poses = cfg.known_tag_poses()
    priors = {
        int(k.id): (poses[int(k.id)], k.sigma_rot, k.sigma_trans)
        for k in cfg.tags.known
        if k.id is not None
    }
    return obs, priors


def moving_report(est: Estimates) -> dict[str, Any] | None:
    """``report.json``'s ``moving_bodies``: per body its frames with a pose and each tag's
    ``T_body_tag`` (position m, orientation qx qy qz qw; with amnesia, of the last frame that
    saw it). None without moving bodies."""
    if not est.body_poses:
        return None
    out: dict[str, Any] = {}
    for name, poses in est.body_poses.items():
        tags = {}
        for tid, T in sorted(est.body_tags.get(name, {}).items()):
            p, q = T_to_pos_quat(T)
            tags[str(tid)] = {
                "position": [float(x) for x in p],
                "orientation": [float(x) for x in q],
            }
        out[name] = {"frames": len(poses), "tags": tags}
    return out
