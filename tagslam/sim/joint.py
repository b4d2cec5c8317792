"""A moving rig carrying a tracked object with odometry past a wall of tags: the joint solve.

The rig (one camera looking ahead, :func:`~tagslam.sim.rig.rig_camera`) drives 2 m sideways
along a wall of 10 tags 2 m away (25 cm; tags 0 and 9 at its ends known, so the map frame is
the truth's) with planar wheel odometry of 1 cm and 5 mrad a step. In the middle of the run
(:data:`BLIND_FRAMES`) the wall is out of sight, and the rig's poses there rest on its odometry
alone. The block of :mod:`tagslam.sim.bodies` (three 8 cm tags, tag 100 known on it) sways 1 m
in front of the camera the whole run, with its own odometry of 2 mrad and 1 mm a step. Solved
as tagslam runs a recording: the map backend (isam2, the corner refinement) on the wall's
observations, then the body graph on the block's, sequentially (the rig held) and jointly
(``bodies.joint``): where the wall is out of sight the block's odometry and its views carry the
rig, so the joint solve places the rig there better. tests/test_graph_joint.py,
benchmarks/bodies.py (``joint``).
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tagslam.backends import make_backend
from tagslam.backends.base import FrameInput
from tagslam.backends.bodies_online import OnlineBodies
from tagslam.backends.graph_bodies import solve_bodies
from tagslam.backends.graph_joint import JointResult, joint_map
from tagslam.core.camera import CameraModel
from tagslam.core.config import Config, load_config
from tagslam.core.geometry import T_to_pos_quat, inv_T, make_T, rot_y, rot_z, se3_exp, se3_log
from tagslam.core.records import Detection, Estimates, FrameInfo, Observation, Sequence, TagSpec
from tagslam.detection.observe import make_observations, tag_corners
from tagslam.sim.bodies import T_BODY_ODOM, T_BODY_TAG, block_odometry
from tagslam.sim.rig import R_FORWARD, extrinsic_error, marginal_sigmas, rig_camera

N_FRAMES = 100
BLIND_FRAMES = frozenset(range(30, 70))  # the wall out of sight
WALL_TAG_SIZE = 0.25
BLOCK_TAG_SIZE = 0.08
BLOCK_TAG = 100  # the block's tag ids: 100 + those of sim.bodies' T_BODY_TAG
RIG_ODOMETRY = (0.005, 0.01)  # rad, m per step (planar: yaw and x, y)
BLOCK_ODOMETRY = (0.002, 0.001)
FAKE_ODOMETRY = (0.2, 0.2)  # rad, m: TagSLAM's fake_odom_*_noise of test_15's cube
# cam1 (joint_scene(cam1=True)): 5 cm ahead of cam0, 30 cm left, 2 cm up, turned 11 deg right
# and 3 deg down
T_ROBOT_CAM1 = make_T(rot_z(-0.2) @ rot_y(0.05) @ R_FORWARD, [0.05, 0.3, 0.02])
KNOWN_TAGS = (0, 9)  # the wall's ends: one tag seen obliquely from a few frames is a weak gauge


@dataclass(frozen=True)
class JointScene:
    """The truth and the observations of a run (see the module docstring)."""

    camera: CameraModel
    T_world_tag: dict[int, np.ndarray]
    T_world_rig: dict[int, np.ndarray]
    T_world_block: dict[int, np.ndarray]
    frames: list[FrameInput]  # the wall's observations and the rig's odometry
    block: dict[int, list[Observation]]  # the block's observations
    T_odom_block: dict[int, np.ndarray]  # the block's odometry, T_odom_body
    stamps: dict[int, float]
    tags: TagSpec
    # the cameras as the run is given them (cam1's extrinsic unknown: identity) and the truth
    given: tuple[CameraModel, ...] = ()
    T_robot_cam: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)


def _wall() -> dict[int, np.ndarray]:
    """10 tags on the wall x = 2 m, facing the rig (their z along -x), y up."""
    R = np.array([[0.0, 0, -1], [-1, 0, 0], [0, 1, 0]])  # tag x -> -y, y -> z, z -> -x
    return {k: make_T(R, [2.0, -2.25 + 0.5 * k, 0.8 + 0.4 * (k % 2)]) for k in range(10)}


def _rig_odometry(truth: dict[int, np.ndarray], seed: int) -> dict[int, np.ndarray]:
    """Planar odometry ``T_odom_robot``: each true step perturbed in x, y and yaw."""
    rng = np.random.default_rng(2000 + seed)
    s_rot, s_trans = RIG_ODOMETRY
    out = {0: truth[0]}
    for a, b in itertools.pairwise(sorted(truth)):
        xi = np.r_[0, 0, rng.normal() * s_rot, rng.normal(size=2) * s_trans, 0]
        out[b] = out[a] @ inv_T(truth[a]) @ truth[b] @ se3_exp(xi)
    return out


def _detect(
    cam: CameraModel,
    T_world_cam: np.ndarray,
    tags: dict[int, tuple[np.ndarray, float]],
    f: int,
    rng: np.random.Generator,
) -> list[Detection]:
    out = []
    for tid, (T_wt, size) in tags.items():
        T_ct = inv_T(T_world_cam) @ T_wt
        if T_ct[2, 2] > -0.2:  # edge-on or from behind
            continue
        uv, front = cam.project(tag_corners(size) @ T_ct[:3, :3].T + T_ct[:3, 3])
        if front.all() and cam.in_image(uv, 5.0).all():
            out.append(Detection(f, tid, uv + rng.normal(size=uv.shape) * 0.5, cam.name))
    return out


def joint_scene(seed: int = 0, cam1: bool = False) -> JointScene:
    """The run of ``seed`` (every generator seeded), 0.5 px corner noise, 10 Hz; ``cam1``: a
    second camera on the rig (:data:`T_ROBOT_CAM1`) that sees the wall and the block too, its
    extrinsic given as identity (``joint_config(..., calibrate=True)`` calibrates it)."""
    rng = np.random.default_rng(seed)
    cam = rig_camera("cam0", make_T(R_FORWARD, [0.0, 0.0, 0.0]))
    second = rig_camera("cam1", T_ROBOT_CAM1) if cam1 else None
    wall = _wall()
    rig, block, dets = {}, {}, {}
    for f in range(N_FRAMES):
        a = 2 * np.pi * f / N_FRAMES
        rig[f] = make_T(rot_z(0.15 * np.sin(a)), [0.0, -1.0 + 2.0 * f / N_FRAMES, 1.0])
        omega = [0.5 + 0.3 * np.cos(a), 0.5 + 0.4 * np.sin(a), 0.2 * np.sin(2 * a)]
        sway = se3_exp(np.r_[omega, 0.0, 0.0, 0.0])[:3, :3]
        T_cam_block = make_T(sway, [0.15 * np.cos(a), 0.2 + 0.05 * np.sin(a), 1.0])
        block[f] = rig[f] @ cam.T_robot_cam @ T_cam_block
        seen = {} if f in BLIND_FRAMES else {t: (T, WALL_TAG_SIZE) for t, T in wall.items()}
        seen |= {BLOCK_TAG + t: (block[f] @ T, BLOCK_TAG_SIZE) for t, T in T_BODY_TAG.items()}
        dets[f] = _detect(cam, rig[f] @ cam.T_robot_cam, seen, f, rng)
        if second is not None:
            dets[f] += _detect(second, rig[f] @ second.T_robot_cam, seen, f, rng)
    sizes = {BLOCK_TAG + t: BLOCK_TAG_SIZE for t in T_BODY_TAG}
    spec = TagSpec("tag36h11", WALL_TAG_SIZE, sizes)
    truth = (cam,) if second is None else (cam, second)
    given = tuple(
        dataclasses.replace(c, T_robot_cam=np.eye(4)) if c.name == "cam1" else c for c in truth
    )
    seq = scene_sequence(given, spec)
    obs = make_observations(dets, seq, load_config("default").observation).observations
    odo = _rig_odometry(rig, seed)
    frames = [
        FrameInput(f, 0.1 * f, tuple(o for o in obs.get(f, ()) if o.tag_id < BLOCK_TAG), odo[f])
        for f in range(N_FRAMES)
    ]
    on_block = {f: [o for o in v if o.tag_id >= BLOCK_TAG] for f, v in obs.items()}
    T_odom_child = block_odometry(block, *BLOCK_ODOMETRY, seed)
    T_odom_block = {f: T @ inv_T(T_BODY_ODOM) for f, T in T_odom_child.items()}
    stamps = {f: 0.1 * f for f in range(N_FRAMES)}
    T_true = {c.name: c.T_robot_cam for c in truth}
    return JointScene(
        cam, wall, rig, block, frames, on_block, T_odom_block, stamps, spec, given, T_true
    )


def scene_sequence(cameras: tuple[CameraModel, ...], tags: TagSpec) -> Sequence:
    """The run as the pipeline's stages after the backend see it (``tagslam.pipeline``)."""
    return Sequence(
        root=Path("joint"),
        name="joint",
        camera=cameras[0],
        tags=tags,
        frames=tuple(FrameInfo(f, 0.1 * f) for f in range(N_FRAMES)),
        frame_rate=10.0,
        cameras=cameras,
    )


def joint_config(
    joint: bool, block: dict[str, Any] | None = None, calibrate: bool = False
) -> Config:
    """The run's config: :data:`KNOWN_TAGS` known at their true poses (0.1 mm, 0.1 mrad), the
    rig's odometry of :data:`RIG_ODOMETRY` (planar), the block (tag 100 known on it, 10 um / 10
    urad; ``block``: more keys of its ``bodies.moving`` entry, its motion model),
    ``bodies.joint``; ``calibrate``: cam1's extrinsic unknown (``calibration.cameras``)."""
    p_b, q_b = T_to_pos_quat(T_BODY_TAG[0])
    s_rot, s_trans = RIG_ODOMETRY
    sigmas = {"sigma_rot": 1e-4, "sigma_trans": 1e-4}
    odometry = {"alpha1": 0.0, "alpha2": 0.0, "alpha3": 0.0, "alpha4": 0.0}
    odometry |= {"min_sigma_rot": s_rot, "min_sigma_trans": s_trans}
    known = [
        {"id": t, "position": p.tolist(), "orientation": q.tolist(), **sigmas}
        for t in KNOWN_TAGS
        for p, q in [T_to_pos_quat(_wall()[t])]
    ]
    posed = {"id": BLOCK_TAG, "position": p_b.tolist(), "orientation": q_b.tolist()}
    posed |= {"sigma_rot": 1e-5, "sigma_trans": 1e-5}
    tags = [posed, *({"id": BLOCK_TAG + t} for t in sorted(T_BODY_TAG) if t)]
    extra = {
        "tags": {"known": known},
        "odometry": odometry,
        "bodies": {"joint": joint, "moving": [{"name": "block", "tags": tags, **(block or {})}]},
    }
    if calibrate:
        extra["calibration"] = {"cameras": [{"name": "cam1"}]}
    return load_config("default", extra=extra)


def block_odometry_keys() -> dict[str, Any]:
    """The block's ``bodies.moving`` keys of its odometry (given to the solve, not read)."""
    s_rot, s_trans = BLOCK_ODOMETRY
    return {"odometry_file": "odometry.csv", "odom_sigma_rot": s_rot, "odom_sigma_trans": s_trans}


def map_run(
    scene: JointScene, cfg: Config, online: dict[int, np.ndarray] | None = None
) -> tuple[Estimates, Any]:
    """The map backend's run on the wall's observations: its estimate and corner refinement;
    ``online``: filled with the rig's online pose of each frame."""
    b = make_backend(cfg, scene.tags)
    b.cameras = {c.name: c for c in scene.given or (scene.camera,)}  # type: ignore[attr-defined]
    for f in scene.frames:
        o = b.add_frame(f)
        if online is not None and o.T_world_robot is not None:
            online[f.frame] = o.T_world_robot
    return b.finish(), getattr(b, "refined", None)


def online_block(
    scene: JointScene, cfg: Config, online: dict[int, np.ndarray], odometry: bool
) -> dict[str, float]:
    """The block tracked during the run (``bodies.online``,
    :class:`~tagslam.backends.bodies_online.OnlineBodies`) on the rig's online poses: its ATE
    (mm) and frames, and the rig's online errors (:func:`rig_errors_mm`)."""
    T_rig_cam = {c.name: c.T_robot_cam for c in scene.given or (scene.camera,)}
    odo = {"block": scene.T_odom_block} if odometry else None
    ob = OnlineBodies(
        cfg, T_rig_cam, lambda t: "block" if t >= BLOCK_TAG else None, odo, scene.stamps
    )
    for f in scene.frames:
        ob.add_frame(f.frame, online.get(f.frame), scene.block.get(f.frame, []))
    track = ob.tracks["block"]
    e = [np.linalg.norm(T[:3, 3] - scene.T_world_block[f][:3, 3]) for f, T in track.items()]
    return {
        **rig_errors_mm(online, scene),
        "block_mm": 1000 * float(np.sqrt(np.mean(np.square(e)))) if e else float("nan"),
        "block_frames": len(e),
    }


def rig_errors_mm(T_world_rig: dict[int, np.ndarray], scene: JointScene) -> dict[str, float]:
    """The rig's RMS position error (mm) over every frame and over the blind ones."""
    e = {f: np.linalg.norm(T[:3, 3] - scene.T_world_rig[f][:3, 3]) for f, T in T_world_rig.items()}
    blind = [e[f] for f in BLIND_FRAMES if f in e]
    return {
        "rig_mm": 1000 * float(np.sqrt(np.mean(np.square(list(e.values()))))),
        "rig_blind_mm": 1000 * float(np.sqrt(np.mean(np.square(blind)))),
    }


def rig_consistency(
    T_world_rig: dict[int, np.ndarray], covariance: dict[int, np.ndarray], scene: JointScene
) -> dict[str, float]:
    """The rig's mean pose NEES over the frames with a marginal (6 if consistent) and its mean
    position sigma (mm, the root of the trace's third) over the blind ones."""
    nees = [
        float(d @ np.linalg.solve(C, d))
        for f, C in covariance.items()
        for d in [se3_log(inv_T(scene.T_world_rig[f]) @ T_world_rig[f])]
    ]
    sigma = [np.sqrt(np.trace(C[3:, 3:]) / 3) for f, C in covariance.items() if f in BLIND_FRAMES]
    return {
        "rig_nees": float(np.mean(nees)) if nees else float("nan"),
        "rig_blind_sigma_mm": 1000 * float(np.mean(sigma)) if sigma else float("nan"),
    }


def solve_scene(
    scene: JointScene, est: Estimates, refined: Any, cfg: Config, odometry: bool
) -> dict[str, Any]:
    """The body graph on the block's observations after the map (``cfg.bodies.joint``: with
    it), the extrinsics the map calibrated held in it as the pipeline holds them: the rig's and
    the block's errors (mm), the wall tags' RMS and largest (mm), the joint's info and, where
    the map calibrated cam1, its error and marginal (:func:`cam1_errors`)."""
    cams = {c.name: c for c in scene.given or (scene.camera,)}
    T_rig_cam = {n: c.T_robot_cam for n, c in cams.items()} | est.T_robot_cam
    sol = solve_bodies(
        cfg,
        scene.block,
        cams,
        T_rig_cam,
        est.T_world_robot,
        lambda t: "block" if t >= BLOCK_TAG else None,
        odometry={"block": scene.T_odom_block} if odometry else None,
        stamps=scene.stamps,
        joint=joint_map(refined) if cfg.bodies.joint else None,
    )
    rig = {**est.T_world_robot, **sol.T_world_rig_frames}
    cov = sol.joint.rig_covariance if sol.joint is not None else est.robot_covariances
    tags = {t: e.T_world_tag for t, e in est.tags.items()} | sol.map_tags
    track = sol.bodies["block"].T_world_body
    e_b = [np.linalg.norm(T[:3, 3] - scene.T_world_block[f][:3, 3]) for f, T in track.items()]
    e_t = [np.linalg.norm(T[:3, 3] - scene.T_world_tag[t][:3, 3]) for t, T in tags.items()]
    return {
        **rig_errors_mm(rig, scene),
        **rig_consistency(rig, cov, scene),
        "block_mm": 1000 * float(np.sqrt(np.mean(np.square(e_b)))),
        "tags_mm": 1000 * float(np.sqrt(np.mean(np.square(e_t)))),
        "tags_max_mm": 1000 * float(max(e_t)),
        "joint": sol.info.get("joint", {}),
        **cam1_errors(scene, est, sol.joint),
    }


def cam1_errors(scene: JointScene, est: Estimates, joint: JointResult | None) -> dict[str, float]:
    """cam1's extrinsic (the joint solve's where it ran, else the map's) against the truth:
    :func:`~tagslam.sim.rig.extrinsic_error` and :func:`~tagslam.sim.rig.marginal_sigmas`, keys
    prefixed ``cam1_``; empty where the map did not calibrate it."""
    r = est.extrinsics.get("cam1")
    if r is None or "cam1" not in scene.T_robot_cam:
        return {}
    T, cov = r["T_robot_cam"], r["covariance"]
    if joint is not None and "cam1" in joint.T_robot_cam:
        T, cov = joint.T_robot_cam["cam1"], joint.camera_covariance.get("cam1", cov)
    got = extrinsic_error(scene.T_robot_cam["cam1"], T, cov) | marginal_sigmas(cov)
    return {f"cam1_{k}": v for k, v in got.items()}


def run_joint(seed: int) -> dict[str, float]:
    """The scene of ``seed`` solved sequentially and jointly, with the block's odometry and
    with TagSLAM's fake odometry instead (a zero-motion factor of :data:`FAKE_ODOMETRY`), and
    the scene with cam1 (its extrinsic calibrated, the block's odometry): per solve the rig's
    RMS error (mm) over all frames and the blind ones, the block's ATE, the wall tags' RMS and
    largest error, the body graph's seconds and cam1's error (:func:`cam1_errors`).
    benchmarks/bodies.py."""
    mapped = {}
    online: dict[int, np.ndarray] = {}  # the rig's online poses, without cam1
    for cam1 in (False, True):
        scene = joint_scene(seed, cam1=cam1)
        rig = None if cam1 else online
        mapped[cam1] = (scene, *map_run(scene, joint_config(False, calibrate=cam1), rig))
    out: dict[str, float] = {}
    fake = {"motion_sigma_rot": FAKE_ODOMETRY[0], "motion_sigma_trans": FAKE_ODOMETRY[1]}
    for model, block, odo, cam1 in (
        ("odometry", block_odometry_keys(), True, False),
        ("fake", fake, False, False),
        ("calibrated", block_odometry_keys(), True, True),
    ):
        scene, est, refined = mapped[cam1]
        for joint in (False, True):
            t0 = time.perf_counter()
            r = solve_scene(scene, est, refined, joint_config(joint, block, cam1), odo)
            key = f"{model}_{'joint' if joint else 'sequential'}"
            out |= {f"{key}_{k}": v for k, v in r.items() if k != "joint"}
            out[f"{key}_seconds"] = time.perf_counter() - t0
        if not cam1:  # bodies.online: the block as the run knew it, on the rig's online poses
            r = online_block(scene, joint_config(False, block, cam1), online, odo)
            out |= {f"{model}_online_{k}": v for k, v in r.items()}
    return out
