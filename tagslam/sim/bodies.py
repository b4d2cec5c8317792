"""A tagged object moving in front of static cameras: TagSLAM's moving body and static rig.

A block (three 8 cm tags on three faces, 5 cm from its centre, each tag's z its face's outward
normal) turns and sways 1.5 m in front of two cameras on a static rig: ``cam0`` at the rig's
origin looking along its z, ``cam1`` 0.4 m to its side turned 14 deg towards the block. Every
tag facing a camera becomes a corner detection with Gaussian pixel noise and then an
observation as the detection stage makes it (:func:`~tagslam.detection.observe.make_observations`).
:func:`object_config` writes the ``bodies``/``calibration`` config of a run: tag 0 known on the
block (its prior pins the block's frame), tags 1 and 2 to be found, and the cameras whose
extrinsics are to be calibrated, each from a prior. tests/test_graph_bodies.py and
benchmarks/bodies.py run it through the body graph (:mod:`tagslam.backends.graph_bodies`).
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tagslam.backends.bodies_online import OnlineBodies
from tagslam.backends.graph_bodies import BodiesSolution, solve_bodies
from tagslam.core.camera import CameraModel
from tagslam.core.config import Config, load_config
from tagslam.core.geometry import T_to_pos_quat, inv_T, make_T, se3_exp, se3_log
from tagslam.core.records import Detection, FrameInfo, Observation, Sequence, TagSpec
from tagslam.detection.observe import make_observations, tag_corners
from tagslam.sim.rig import extrinsic_error, marginal_sigmas

OBJECT_TAG_SIZE = 0.08


def _rot(omega: list[float]) -> np.ndarray:
    return se3_exp(np.array([*omega, 0.0, 0.0, 0.0]))[:3, :3]


# the block's three faces towards the cameras (-z, +x, -y), each tag's z its face's normal
T_BODY_TAG = {
    0: make_T(_rot([np.pi, 0, 0]), [0.0, 0.0, -0.05]),
    1: make_T(_rot([0, np.pi / 2, 0]), [0.05, 0.0, 0.0]),
    2: make_T(_rot([np.pi / 2, 0, 0]), [0.0, -0.05, 0.0]),
}


def object_camera(name: str = "cam0", T_robot_cam: np.ndarray | None = None) -> CameraModel:
    """A 1280x1024 camera with radial-tangential distortion."""
    return CameraModel(
        name,
        1280,
        1024,
        900.0,
        905.0,
        640.0,
        512.0,
        (-0.2, 0.1, 1e-3, -5e-4, 0.01),
        np.eye(4) if T_robot_cam is None else T_robot_cam,
    )


# the block's odometry frame on it (T_body_odom) and the odometry's world (T_odom_world)
T_BODY_ODOM = make_T(_rot([0.3, -0.2, 0.5]), [0.02, -0.01, 0.03])
T_ODOM_WORLD = make_T(_rot([0.0, 0.0, 1.1]), [2.0, -1.0, 0.5])
# TagSLAM's adaptive odometry noise in the odometry scenario: 1 to 10 mm and 2 to 20 mrad a step
# at 10 Hz (m/s^2, rad/s^2 x dt^2)
ADAPTIVE_BOUNDS = {
    "odom_acceleration_min": 0.1,
    "odom_acceleration_max": 1.0,
    "odom_angular_acceleration_min": 0.2,
    "odom_angular_acceleration_max": 2.0,
}
# the odometry scenario's frames (of 120) no camera sees: 1 s in the middle and the last 0.6 s
UNSEEN_FRAMES = frozenset(range(50, 60)) | frozenset(range(114, 120))
FAR_CAMERA = "cam2"  # 3 m behind cam0: the block 4.5 m away, its tags 16 px wide


@dataclass(frozen=True)
class ObjectScene:
    """The truth of a simulated object run and its observations (frame -> observations);
    with odometry, the block's odometry stream ``T_odom_child`` at each frame's stamp
    (``stamps``), its child frame at :data:`T_BODY_ODOM` on the block."""

    cameras: dict[str, CameraModel]  # the true extrinsics T_rig_cam
    observations: dict[int, list[Observation]]
    T_world_body: dict[int, np.ndarray]  # the rig frame is the world's
    stamps: dict[int, float] = field(default_factory=dict)
    T_odom_child: dict[int, np.ndarray] = field(default_factory=dict)

    def T_odom_body(self) -> dict[int, np.ndarray]:
        """The odometry per frame through ``T_body_odom``, as the body graph takes it."""
        return {f: T @ inv_T(T_BODY_ODOM) for f, T in self.T_odom_child.items()}


def _block_pose(f: int, n_frames: int) -> np.ndarray:
    a = 2 * np.pi * f / n_frames
    rot = _rot([0.5 + 0.3 * np.cos(a), 0.5 + 0.4 * np.sin(a), 0.2 * np.sin(2 * a)])
    return make_T(rot, [0.15 * np.cos(a), 0.1 * np.sin(a), 1.5])


def block_odometry(
    truth: dict[int, np.ndarray], sigma_rot: float, sigma_trans: float, seed: int
) -> dict[int, np.ndarray]:
    """The block's odometry ``T_odom_child`` per frame: each true step of its child frame
    (:data:`T_BODY_ODOM`) perturbed by Gaussian ``sigma_rot`` (rad) / ``sigma_trans`` (m) per
    axis on the right, accumulated from the truth at the first frame."""
    rng = np.random.default_rng(1000 + seed)
    frames = sorted(truth)
    T = T_ODOM_WORLD @ truth[frames[0]] @ T_BODY_ODOM
    out = {frames[0]: T}
    for a, b in itertools.pairwise(frames):
        step = inv_T(T_BODY_ODOM) @ inv_T(truth[a]) @ truth[b] @ T_BODY_ODOM
        xi = np.r_[rng.normal(size=3) * sigma_rot, rng.normal(size=3) * sigma_trans]
        T = T @ step @ se3_exp(xi)
        out[b] = T
    return out


def object_scene(
    n_frames: int,
    pixel_noise: float,
    seed: int = 0,
    odometry: tuple[float, float] | None = None,
    far_frames: frozenset[int] = frozenset(),
    unseen_frames: frozenset[int] = frozenset(),
) -> ObjectScene:
    """The block's run of ``n_frames`` (one turn of its sway), ``pixel_noise`` px on corners;
    ``odometry``: its odometry's (sigma_rot rad, sigma_trans m) per step (:func:`block_odometry`);
    ``far_frames``: frames in which the two near cameras do not see the block and only the
    far camera :data:`FAR_CAMERA` does (it sees nothing in the others); ``unseen_frames``:
    frames in which no camera sees it (its odometry still runs)."""
    rng = np.random.default_rng(seed)
    T_rig_cam1 = make_T(_rot([0, -0.25, 0]), [0.4, 0.0, 0.0])
    cams = {"cam0": object_camera("cam0"), "cam1": object_camera("cam1", T_rig_cam1)}
    if far_frames:
        cams[FAR_CAMERA] = object_camera(FAR_CAMERA, make_T(np.eye(3), [0.0, 0.0, -3.0]))
    truth: dict[int, np.ndarray] = {}
    detections: dict[int, list[Detection]] = {}
    for f in range(n_frames):
        T_wb = truth[f] = _block_pose(f, n_frames)
        if f in unseen_frames:
            continue
        for cam in cams.values():
            if (cam.name == FAR_CAMERA) != (f in far_frames):
                continue
            for t, T_bt in T_BODY_TAG.items():
                T_ct = inv_T(cam.T_robot_cam) @ T_wb @ T_bt
                if T_ct[2, 2] > -0.2:  # facing away or grazing: not seen
                    continue
                p = tag_corners(OBJECT_TAG_SIZE) @ T_ct[:3, :3].T + T_ct[:3, 3]
                uv, front = cam.project(p)
                if not front.all():
                    continue
                noisy = uv + rng.normal(scale=pixel_noise, size=(4, 2))
                detections.setdefault(f, []).append(Detection(f, t, noisy, cam.name))
    seq = Sequence(
        root=Path("object"),
        name="object",
        camera=cams["cam0"],
        tags=TagSpec("tag36h11", OBJECT_TAG_SIZE),
        frames=tuple(FrameInfo(f, 0.1 * f) for f in truth),
        frame_rate=10.0,
        cameras=tuple(cams.values()),
    )
    obs = make_observations(detections, seq, load_config("default").observation).observations
    observations = {f: v for f, v in obs.items() if v}
    if odometry is None:
        return ObjectScene(cams, observations, truth)
    stamps = {f.index: f.stamp for f in seq.frames}
    return ObjectScene(cams, observations, truth, stamps, block_odometry(truth, *odometry, seed))


def object_config(
    amnesia: bool = False,
    calibrated: dict[str, tuple[np.ndarray, float, float]] | None = None,
    overrides: list[str] | None = None,
    block: dict[str, Any] | None = None,
) -> Config:
    """The run's config: the block (tag 0 known to 10 um / 10 urad; ``block``: more keys of
    its ``bodies.moving`` entry), a static rig, and ``calibrated``: camera -> (prior
    ``T_rig_cam``, sigma_rot rad, sigma_trans m)."""
    p0, q0 = T_to_pos_quat(T_BODY_TAG[0])
    tag0 = {"id": 0, "position": p0.tolist(), "orientation": q0.tolist()}
    tag0 |= {"sigma_rot": 1e-5, "sigma_trans": 1e-5}
    cams = []
    for name, (T_prior, sigma_rot, sigma_trans) in (calibrated or {}).items():
        p, q = T_to_pos_quat(T_prior)
        cams.append(
            {
                "name": name,
                "position": p.tolist(),
                "orientation": q.tolist(),
                "sigma_rot": sigma_rot,
                "sigma_trans": sigma_trans,
            }
        )
    extra = {
        "bodies": {
            "static_rig": True,
            "amnesia": amnesia,
            "moving": [
                {
                    "name": "block",
                    "tags": [
                        {**tag0, "sigma_rot": 1e-5, "sigma_trans": 1e-5},
                        {"id": 1},
                        {"id": 2},
                    ],
                    **(block or {}),
                }
            ],
        },
        "calibration": {"cameras": cams},
    }
    return load_config("default", overrides=overrides or [], extra=extra)


def track_error(sol: BodiesSolution, scene: ObjectScene) -> dict[str, float]:
    """The block's track against the truth: ATE (RMS of the position errors, mm; no alignment:
    the world is the static rig's, which its prior holds), the frames placed, and the mean
    NEES of its poses under their marginals (6 if consistent; NaN without marginals)."""
    track = sol.bodies["block"]
    e = [
        np.linalg.norm(track.T_world_body[f][:3, 3] - scene.T_world_body[f][:3, 3])
        for f in track.T_world_body
    ]
    nees = [
        float(d @ np.linalg.solve(track.covariance[f], d))
        for f in track.covariance
        for d in [se3_log(inv_T(scene.T_world_body[f]) @ track.T_world_body[f])]
    ]
    return {
        "ate_mm": 1000 * float(np.sqrt(np.mean(np.square(e)))),
        "frames": len(e),
        "pose_nees": float(np.mean(nees)) if nees else float("nan"),
    }


def run_object(
    seed: int,
    n_frames: int = 120,
    pixel_noise: float = 0.5,
    guess_rot_deg: float = 2.0,
    guess_trans_m: float = 0.03,
) -> dict[str, float]:
    """The block's run (:func:`object_scene`) through the body graph twice: every extrinsic
    known, then cam1's calibrated from a rough guess (the truth perturbed by Gaussian
    ``guess_rot_deg`` / ``guess_trans_m`` per axis, its prior 1 rad / 1 m: unknown but for the
    start). Both runs' :func:`track_error`, their ATE ratio, and cam1's error, marginal and
    NEES. benchmarks/bodies.py, tests/test_bodies_sim.py."""
    scene = object_scene(n_frames, pixel_noise, seed)
    T_true = scene.cameras["cam1"].T_robot_cam
    rng = np.random.default_rng(100 + seed)
    xi = np.r_[rng.normal(size=3) * np.radians(guess_rot_deg), rng.normal(size=3) * guess_trans_m]
    T_guess = T_true @ se3_exp(xi)
    out: dict[str, float] = {}
    for mode, T_cam1 in (("known", T_true), ("calibrated", T_guess)):
        cal = {"cam1": (T_guess, 1.0, 1.0)} if mode == "calibrated" else None
        t0 = time.perf_counter()
        sol = solve_bodies(
            object_config(False, cal),
            scene.observations,
            scene.cameras,
            {"cam0": np.eye(4), "cam1": T_cam1},
            {},
            lambda t: "block",
            marginals=True,
        )
        out[f"{mode}_seconds"] = time.perf_counter() - t0
        out |= {f"{mode}_{k}": v for k, v in track_error(sol, scene).items()}
        online = online_errors_mm(scene, object_config(False, cal), {"cam1": T_cam1})
        out[f"{mode}_online_ate_mm"] = _rms_mm(list(online.values()))
    cov = sol.T_rig_cam_covariance.get("cam1")
    err = extrinsic_error(T_true, sol.T_rig_cam["cam1"], cov)
    out |= {f"cam1_{k}": v for k, v in {**err, **marginal_sigmas(cov)}.items()}
    out["ate_ratio"] = out["calibrated_ate_mm"] / out["known_ate_mm"]
    return out


def object_errors_mm(
    scene: ObjectScene,
    amnesia: bool,
    odometry: tuple[float, float] | None,
    adaptive: dict[str, float] | None = None,
    online: bool = False,
) -> dict[int, float]:
    """The block's position error per frame placed (mm), the extrinsics known, solved with its
    odometry of ``odometry`` (sigma_rot rad, sigma_trans m per frame) or without; ``adaptive``:
    TagSLAM's adaptive noise instead, of these ``odom_*acceleration_min/max``; ``online``: of
    its online track instead (:func:`online_errors_mm`)."""
    block: dict[str, Any] | None = None
    if odometry is not None:
        block = {"odometry_file": "odometry.csv", "odom_sigma_rot": odometry[0]}  # not read
        block["odom_sigma_trans"] = odometry[1]
        block |= {"odom_adaptive": True, **adaptive} if adaptive else {}
    cfg = object_config(amnesia, None, block=block)
    T_rig_cam = {c: m.T_robot_cam for c, m in scene.cameras.items()}
    odo = {"block": scene.T_odom_body()} if odometry is not None else None
    if online:
        return online_errors_mm(scene, cfg, None, odo)
    sol = solve_bodies(
        cfg,
        scene.observations,
        scene.cameras,
        T_rig_cam,
        {},
        lambda t: "block",
        odometry=odo,
        stamps=scene.stamps,
    )
    return {
        f: 1000 * float(np.linalg.norm(T[:3, 3] - scene.T_world_body[f][:3, 3]))
        for f, T in sol.bodies["block"].T_world_body.items()
    }


def online_errors_mm(
    scene: ObjectScene,
    cfg: Config,
    T_rig_cam: dict[str, np.ndarray] | None = None,
    odometry: dict[str, dict[int, np.ndarray]] | None = None,
) -> dict[int, float]:
    """The block's online track (:class:`~tagslam.backends.bodies_online.OnlineBodies`, the
    frames added in order, each pose as known right after its frame): its position error per
    frame with a pose (mm); ``T_rig_cam``: extrinsics other than the true ones."""
    T_rc = {c: m.T_robot_cam for c, m in scene.cameras.items()} | (T_rig_cam or {})
    ob = OnlineBodies(cfg, T_rc, lambda t: "block", odometry, scene.stamps or None)
    for f in sorted(scene.T_world_body):
        ob.add_frame(f, None, scene.observations.get(f, []))
    return {
        f: 1000 * float(np.linalg.norm(T[:3, 3] - scene.T_world_body[f][:3, 3]))
        for f, T in ob.tracks["block"].items()
    }


def _rms_mm(e: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(e)))) if e else float("nan")


def run_object_odometry(
    seed: int,
    n_frames: int = 120,
    pixel_noise: float = 0.5,
    odometry: tuple[float, float] = (0.002, 0.001),
    far_every: int = 4,
    unseen: frozenset[int] = UNSEEN_FRAMES,
) -> dict[str, float]:
    """The block with odometry (:func:`object_scene`, every ``far_every``-th frame seen only
    by the far camera, ``unseen`` by none), solved without and with it (of its fixed noise,
    and without amnesia of TagSLAM's adaptive noise too, :data:`ADAPTIVE_BOUNDS`), with and
    without amnesia: the RMS position error (mm) of the frames placed, of the far ones and of the
    unseen ones (NaN where none has a pose), and the frames placed. benchmarks/bodies.py,
    tests/test_body_odometry.py."""
    far = frozenset(range(far_every // 2, n_frames, far_every)) - unseen
    scene = object_scene(n_frames, pixel_noise, seed, odometry, far, unseen)
    out: dict[str, float] = {}
    runs = [(False, None, None), (False, odometry, None), (False, odometry, ADAPTIVE_BOUNDS)]
    runs += [(True, None, None), (True, odometry, None)]
    for amnesia, odo, adaptive in runs:
        e = object_errors_mm(scene, amnesia, odo, adaptive)
        key = f"{'amnesia_' if amnesia else ''}{'odometry' if odo else 'none'}"
        key += "_adaptive" if adaptive else ""
        out[f"{key}_ate_mm"] = _rms_mm(list(e.values()))
        out[f"{key}_far_mm"] = _rms_mm([e[f] for f in far if f in e])
        out[f"{key}_unseen_mm"] = _rms_mm([e[f] for f in unseen if f in e])
        out[f"{key}_frames"] = len(e)
        e = object_errors_mm(scene, amnesia, odo, adaptive, online=True)
        out[f"{key}_online_ate_mm"] = _rms_mm(list(e.values()))
        out[f"{key}_online_far_mm"] = _rms_mm([e[f] for f in far if f in e])
        out[f"{key}_online_unseen_mm"] = _rms_mm([e[f] for f in unseen if f in e])
        out[f"{key}_online_frames"] = len(e)
    return out
