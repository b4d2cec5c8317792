"""A simulated two-camera rig whose second camera's extrinsic is to be calibrated.

The image simulator (:mod:`tagslam.sim.simulate`) films with one camera; calibrating a rig
needs two, so this one works at the corners: the true corners of every tag in view of each
camera (in front, inside the image with a margin, facing it), projected through the camera
model and perturbed by Gaussian pixel noise, become observations as the detection stage makes
them (:func:`~tagslam.detection.observe.make_observations`). The room is a square of
``room_m`` with ``tags_per_wall`` tags on each wall at 1.2-1.8 m; the rig turns round slowly
near the middle on a wobbling circle. ``cam0`` looks forward and is the rig frame's known
camera; ``cam1`` looks ``cam1_yaw_deg`` to the left, ``cam1_offset_m`` away, and its extrinsic
is what a run estimates (``calibration.cameras: [{name: cam1}]``); :func:`extrinsic_error`
measures the result against the truth, with the NEES under the estimate's covariance.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tagslam.backends import make_backend
from tagslam.backends.base import FrameInput
from tagslam.core.camera import CameraModel
from tagslam.core.config import Config, load_config
from tagslam.core.geometry import inv_T, make_T, rot_x, rot_y, rot_z, rotation_angle, se3_log
from tagslam.core.records import Detection, FrameInfo, Sequence, TagSpec
from tagslam.detection.observe import make_observations, tag_corners

TAG_SIZE = 0.2
# the optical frame in a robot frame looking along +x: x right (-y), y down (-z), z forward (+x)
R_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class RigWorld:
    """The truth of a simulated rig run and its observations, frame by frame."""

    cameras: tuple[CameraModel, ...]  # the true extrinsics
    T_world_tag: dict[int, np.ndarray]
    T_world_robot: dict[int, np.ndarray]
    frames: list[FrameInput]
    tags: TagSpec

    def given_cameras(self, unknown: str = "cam1") -> dict[str, CameraModel]:
        """The cameras as a run is given them: ``unknown``'s extrinsic is identity."""
        return {
            c.name: dataclasses.replace(c, T_robot_cam=np.eye(4)) if c.name == unknown else c
            for c in self.cameras
        }


def rig_camera(name: str, T_robot_cam: np.ndarray) -> CameraModel:
    """A 752x480 pinhole camera (f 450 px) with extrinsic ``T_robot_cam``."""
    return CameraModel(name, 752, 480, 450.0, 450.0, 376.0, 240.0, (), T_robot_cam)


def rig_world(
    cfg: Config,
    n_frames: int = 200,
    pixel_sigma: float = 0.5,
    seed: int = 0,
    room_m: float = 6.0,
    tags_per_wall: int = 6,
    cam1_yaw_deg: float = 60.0,
    cam1_offset_m: float = 0.15,
) -> RigWorld:
    """The simulated run (see the module docstring); observations with ``cfg.observation``."""
    rng = np.random.default_rng(seed)
    tags: dict[int, np.ndarray] = {}
    h = room_m / 2
    for wall in range(4):
        # tag z (out of the face) toward the room's centre; tag y up
        R_wall = rot_z(wall * np.pi / 2) @ np.array([[0.0, 0, -1], [-1, 0, 0], [0, 1, 0]])
        for k in range(tags_per_wall):
            along = -h + (k + 0.5) * room_m / tags_per_wall
            p = rot_z(wall * np.pi / 2) @ np.array([h, along, 1.2 + 0.6 * (k % 2)])
            tags[wall * tags_per_wall + k] = make_T(R_wall, p)
    T_cam1 = make_T(
        rot_z(np.radians(cam1_yaw_deg)) @ rot_x(0.03) @ R_FORWARD,
        [0.03, cam1_offset_m, 0.02],
    )
    cameras = (rig_camera("cam0", make_T(R_FORWARD, [0.0, 0.0, 0.0])), rig_camera("cam1", T_cam1))
    traj = {}
    for f in range(n_frames):
        a = 2 * np.pi * f / n_frames * 1.5
        p = [0.8 * np.cos(a), 0.8 * np.sin(a), 1.4 + 0.1 * np.sin(3 * a)]
        R = rot_z(a + np.pi / 2 + 0.3 * np.sin(2 * a)) @ rot_y(0.1 * np.sin(5 * a))
        traj[f] = make_T(R, p)
    spec = TagSpec("tag36h11", TAG_SIZE)
    given = tuple(_given(c) for c in cameras)
    frames = corner_frames(cfg, cameras, given, tags, traj, spec, pixel_sigma, rng)
    return RigWorld(cameras, tags, traj, frames, spec)


def corner_frames(
    cfg: Config,
    cameras: tuple[CameraModel, ...],
    given: tuple[CameraModel, ...],
    T_world_tag: dict[int, np.ndarray],
    T_world_robot: dict[int, np.ndarray],
    spec: TagSpec,
    pixel_sigma: float,
    rng: np.random.Generator,
    size_scale: float = 1.0,
) -> list[FrameInput]:
    """Every frame's observations (10 Hz): each tag facing a camera (``cameras``, the truth),
    in front and inside its image with a 5 px margin, its corners with ``pixel_sigma`` px of
    noise, observed through ``given`` (the cameras as the run knows them); the tags are
    ``size_scale`` times the size ``spec`` declares (a printer's scaling)."""
    detections: dict[int, list[Detection]] = {}
    for f, T_wr in T_world_robot.items():
        for cam in cameras:
            for tid, T_wt in T_world_tag.items():
                T_ct = inv_T(cam.T_robot_cam) @ inv_T(T_wr) @ T_wt
                if T_ct[2, 2] > -0.2:  # seen edge-on or from behind
                    continue
                pc = tag_corners(spec.size_of(tid) * size_scale) @ T_ct[:3, :3].T + T_ct[:3, 3]
                uv, front = cam.project(pc)
                if not front.all() or not cam.in_image(uv, 5.0).all():
                    continue
                noisy = uv + rng.normal(size=uv.shape) * pixel_sigma
                detections.setdefault(f, []).append(Detection(f, tid, noisy, cam.name))
    seq = Sequence(
        root=Path("sim"),
        name="sim",
        camera=given[0],
        tags=spec,
        frames=tuple(FrameInfo(f, 0.1 * f) for f in T_world_robot),
        frame_rate=10.0,
        cameras=given,
    )
    obs = make_observations(detections, seq, cfg.observation).observations
    return [FrameInput(f, 0.1 * f, tuple(obs.get(f, ())), None) for f in T_world_robot]


def _given(cam: CameraModel) -> CameraModel:
    """The camera as the run knows it: cam1's extrinsic unknown (identity)."""
    return dataclasses.replace(cam, T_robot_cam=np.eye(4)) if cam.name == "cam1" else cam


def extrinsic_error(T_true: np.ndarray, T_est: Any, covariance: Any) -> dict[str, float]:
    """Translation (mm) and rotation (deg) error of an estimated ``T_robot_cam`` (an
    ``Estimates.extrinsics`` entry's), and its NEES (``e^T C^-1 e``, e = Log(T_true^-1 T_est) in
    the right tangent, 6 dof: 6 on average; NaN without a covariance)."""
    T_est = np.asarray(T_est, dtype=float)
    e = se3_log(inv_T(T_true) @ T_est)
    nees = float("nan")
    if isinstance(covariance, np.ndarray):
        try:
            nees = float(e @ np.linalg.solve(covariance, e))
        except np.linalg.LinAlgError:
            nees = float("nan")
    return {
        "trans_mm": 1000 * float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])),
        "rot_deg": float(np.degrees(rotation_angle(T_true[:3, :3].T @ T_est[:3, :3]))),
        "nees": nees,
    }


def marginal_sigmas(covariance: Any) -> dict[str, float]:
    """The largest marginal sigma of a 6x6 pose covariance ([omega; v]): mm and deg (NaN
    without one)."""
    if not isinstance(covariance, np.ndarray):
        return {"sigma_trans_mm": float("nan"), "sigma_rot_deg": float("nan")}
    s = np.sqrt(np.diag(covariance))
    return {
        "sigma_trans_mm": 1000 * float(s[3:].max()),
        "sigma_rot_deg": float(np.degrees(s[:3].max())),
    }


def run_rig(
    seed: int, backend: str = "isam2", n_frames: int = 120, pixel_sigma: float = 0.5
) -> dict[str, float]:
    """A run of :func:`rig_world` with cam1's extrinsic unknown (``calibration.cameras:
    [{name: cam1}]``, given as identity): its :func:`extrinsic_error`, marginal sigmas and the
    backend's seconds. benchmarks/bodies.py, tests/test_bodies_sim.py."""
    cfg = load_config(
        "default",
        overrides=[f"backend.name={backend}"],
        extra={"calibration": {"cameras": [{"name": "cam1"}]}},
    )
    w = rig_world(cfg, n_frames=n_frames, pixel_sigma=pixel_sigma, seed=seed)
    t0 = time.perf_counter()
    b = make_backend(cfg, w.tags)
    b.cameras = w.given_cameras()  # type: ignore[attr-defined]
    for f in w.frames:
        b.add_frame(f)
    r = b.finish().extrinsics["cam1"]
    err = extrinsic_error(w.cameras[1].T_robot_cam, r["T_robot_cam"], r["covariance"])
    return {**err, **marginal_sigmas(r["covariance"]), "seconds": time.perf_counter() - t0}
