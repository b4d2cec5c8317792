"""Cameras that flex on their rig (calibration.wiggle, TagSLAM's wiggle_rotation/_translation):
in the corner refinement each (frame, camera) has its own T_robot_cam, tied to the extrinsic by
the wiggle sigmas (tagslam/backends/wiggle.py)."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np

from tagslam.backends import FrameInput, make_backend
from tagslam.backends.factors import covariance_of
from tagslam.backends.isam2 import ISAM2Backend
from tagslam.backends.wiggle import add_wiggle, wiggle_key, without
from tagslam.core.config import load_config
from tagslam.core.geometry import inv_T, se3_exp
from tagslam.core.records import Detection
from tagslam.detection.observe import observe_detection, tag_corners
from test_reprojection import SIZE, SPEC, camera, wall_world


def _two_cameras():
    left = camera("radtan")
    T = left.T_robot_cam.copy()
    T[0, 3] += 0.3  # a second camera 30 cm to the right, also facing the wall
    return left, dataclasses.replace(left, name="cam1", T_robot_cam=T)


def _flexing_rig(jitter_rad: float, jitter_m: float, seed: int = 3) -> list[FrameInput]:
    """Two cameras, each frame's extrinsics off by a random flex of these sigmas, 0.2 px."""
    cfg = load_config("default")
    rng = np.random.default_rng(seed)
    tags, traj = wall_world(8, 20)
    frames = []
    for f, T_wr in traj.items():
        obs = []
        for cam in _two_cameras():
            flex = se3_exp(np.r_[rng.normal(size=3) * jitter_rad, rng.normal(size=3) * jitter_m])
            T_rc = cam.T_robot_cam @ flex
            for tid, T_wt in tags.items():
                T_ct = inv_T(T_rc) @ inv_T(T_wr) @ T_wt
                uv, front = cam.project(tag_corners(SIZE) @ T_ct[:3, :3].T + T_ct[:3, 3])
                if not front.all() or not cam.in_image(uv, 5.0).all():
                    continue
                d = Detection(f, tid, uv + rng.normal(size=uv.shape) * 0.2, cam.name)
                o = observe_detection(d, cam, SIZE, cfg.observation)
                if not isinstance(o, str):
                    obs.append(o)
        frames.append(FrameInput(f, 0.1 * f, tuple(obs), None))
    return frames


def _run(frames: list[FrameInput], wiggle: list[dict]):
    cfg = load_config(
        "default",
        overrides=["observation.pixel_sigma=0.2"],
        extra={"calibration": {"wiggle": wiggle}},
    )
    b = make_backend(cfg, SPEC)
    assert isinstance(b, ISAM2Backend)
    b.cameras = {c.name: c for c in _two_cameras()}
    for fi in frames:
        b.add_frame(fi)
    return b.finish()


def _map_error(est, tags) -> float:
    """Median tag position error (m) in the anchor's frame (the map frame is the anchor's)."""
    a = est.anchor_tag
    T_a = inv_T(est.tags[a].T_world_tag)
    T_a_true = inv_T(tags[a])
    return float(
        np.median(
            [
                np.linalg.norm((T_a @ e.T_world_tag)[:3, 3] - (T_a_true @ tags[t])[:3, 3])
                for t, e in est.tags.items()
            ]
        )
    )


def test_a_flexing_rig_fits_its_corners_only_with_wiggle():
    # each camera flexes 0.01 rad / 1 cm per frame (test_2's wiggle): a rigid rig cannot fit
    # both cameras' corners; with the wiggle they fit at the pixel noise
    frames = _flexing_rig(0.01, 0.01)
    rigid = _run(frames, [])
    flex = [{"name": n, "sigma_rot": 0.01, "sigma_trans": 0.01} for n in ("cam0", "cam1")]
    est = _run(frames, flex)
    info, info_rigid = est.polish["corner_refinement"], rigid.polish["corner_refinement"]
    assert info_rigid["corner_rms_px_after"] > 3.0
    assert info["corner_rms_px_after"] < 0.5
    # one variable per frame and camera whose corners are refined, none of them in the estimates
    # (an observation kept as a pose factor, its corners not trusted, has none)
    seen = {(o.frame, o.camera) for fi in frames for o in fi.observations}
    assert len(seen) - info["pose_factors_kept"] <= info["wiggle_variables"] <= len(seen)
    assert set(est.T_world_robot) == set(rigid.T_world_robot)
    tags, _ = wall_world(8, 20)
    err = {name: _map_error(e, tags) for name, e in (("rigid", rigid), ("flex", est))}
    assert err["flex"] < err["rigid"], err


def test_wiggle_variables_are_tied_to_the_extrinsic_and_dropped_after():
    cam0, cam1 = _two_cameras()
    cfg = load_config(
        "default", extra={"calibration": {"wiggle": [{"name": "cam1", "sigma_rot": 0.02}]}}
    )
    kept = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    c = gtsam.symbol("c", 1)
    values.insert(c, gtsam.Pose3(cam1.T_robot_cam))
    x = [int(gtsam.symbol("x", f)) for f in (4, 4, 5, 5)]
    out, keys, new = add_wiggle(
        cfg,
        kept,
        values,
        np.array(x),
        np.array([0, 1, 0, 1]),
        ["cam0", "cam1"],
        [cam0.T_robot_cam, cam1.T_robot_cam],
        np.array([-1, -1, -1, c]),
    )
    # cam0 stays rigid; cam1's fixed extrinsic gets a prior, its calibrated one a between factor
    assert keys.tolist() == [-1, wiggle_key(4, 1), -1, wiggle_key(5, 1)] and len(new) == 2
    assert kept.size() == 2 and values.size() == 1 and out.size() == 3
    prior, between = kept.at(0), kept.at(1)
    assert isinstance(prior, gtsam.PriorFactorPose3)
    assert isinstance(between, gtsam.BetweenFactorPose3)
    assert list(between.keys()) == [c, wiggle_key(5, 1)]
    sig = np.sqrt(np.diag(covariance_of(prior.noiseModel())))  # type: ignore[arg-type]
    assert np.allclose(sig, [0.02] * 3 + [0.01] * 3)  # [rot; trans], the default trans 0.01
    assert np.allclose(out.atPose3(wiggle_key(4, 1)).matrix(), cam1.T_robot_cam)
    assert without(out, new).size() == 1


def test_a_rig_of_one_camera_is_unchanged_by_its_wiggle():
    # one camera: its flex is the robot's pose, so the map is the rigid one's (TagSLAM's too)
    cam = camera("radtan")
    frames = [
        FrameInput(f.frame, f.stamp, tuple(o for o in f.observations if o.camera == "cam0"))
        for f in _flexing_rig(0.0, 0.0, seed=5)
    ]
    rigid = _run(frames, [])
    est = _run(frames, [{"name": cam.name, "sigma_rot": 0.01, "sigma_trans": 0.01}])
    for t, e in est.tags.items():
        assert np.linalg.norm(e.T_world_tag[:3, 3] - rigid.tags[t].T_world_tag[:3, 3]) < 1e-3
