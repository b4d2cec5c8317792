"""Keyframes (backends/keyframes.py): which frames join the iSAM2 graph, and the others' poses."""

from __future__ import annotations

from typing import Any

import numpy as np

from tagslam.backends import FrameInput, make_backend
from tagslam.backends.factors import X, odometry_noise
from tagslam.backends.keyframes import _odometry_factors, fuse_poses, place
from tagslam.core.config import load_config
from tagslam.core.geometry import inv_T, local, make_T, rot_x, rot_z, se3_exp
from tagslam.core.records import Observation, TagSpec

COV = np.diag([1e-4] * 3 + [1e-5] * 3)
SPEC = TagSpec("tag36h11", 0.16)
R_WALL = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # tag x along world x, z out of the wall


def wall(n_tags: int = 8) -> dict[int, np.ndarray]:
    return {i + 3: make_T(R_WALL, [0.6 * i, 1.5, 0.4]) for i in range(n_tags)}


def there_and_back(n: int = 60, laps: int = 3) -> dict[int, np.ndarray]:
    """The robot drives along the wall and back, ``laps`` times, 8 cm a frame."""
    xs = np.concatenate([np.linspace(0, 4.2, n), np.linspace(4.2, 0, n)] * laps)
    return {f: make_T(rot_z(0.05 * np.sin(f)), [x, 0.0, 0.0]) for f, x in enumerate(xs)}


def frames_of(tags, traj, rng, sigma=0.0, reach=1.0):
    out = []
    for f, T_wr in traj.items():
        obs = []
        for tid, T_wt in tags.items():
            if abs(T_wt[0, 3] - T_wr[0, 3]) >= reach:
                continue
            M = inv_T(T_wr) @ T_wt
            if sigma > 0:
                M = M @ se3_exp(rng.normal(size=6) * sigma)
            obs.append(Observation(f, tid, "cam0", M, M, COV, 0.1))
        out.append(FrameInput(f, 0.1 * f, tuple(obs), None))
    return out


def run(frames, **overrides):
    sets = [f"backend.{k}={v}" for k, v in overrides.items()]
    cfg = load_config("default", overrides=[*sets, "backend.factor_model=pose"])
    b = make_backend(cfg, SPEC)
    outs = [b.add_frame(fi) for fi in frames]
    return b.finish(), outs


def test_fuse_poses_is_the_weighted_mean_and_tells_a_pose_that_disagrees():
    T0 = make_T(rot_z(0.3), [1.0, 2.0, 0.5])
    C = np.diag([1e-4] * 3 + [1e-4] * 3)
    xi = np.array([0.0, 0.0, 0.01, 0.02, 0.0, 0.0])
    T = np.array([T0 @ se3_exp(xi), T0 @ se3_exp(-xi)])
    T_mean, C_mean, d2 = fuse_poses(T, np.array([C, C]))
    assert np.abs(local(T0, T_mean)).max() < 1e-6
    np.testing.assert_allclose(C_mean, C / 2)
    np.testing.assert_allclose(d2, [xi @ xi / 1e-4] * 2, rtol=1e-6)
    _, _, d2 = fuse_poses(np.array([T0, T0 @ se3_exp(10 * xi)]), np.array([C, C]))
    assert d2.max() > 27.86  # 0.2 m apart at 1 cm sigma


def test_a_place_driven_again_adds_no_keyframes_yet_every_frame_has_a_pose():
    tags, traj = wall(), there_and_back()
    frames = frames_of(tags, traj, None)
    est, outs = run(frames, keyframe_interval_s=1000.0)
    kf = est.polish["keyframes"]
    assert kf["keyframes"] < 0.3 * len(frames)  # the first lap there and back, no more
    assert sorted(est.T_world_robot) == [f.frame for f in frames]
    first = next(o.frame for o in outs if o.T_world_robot is not None)
    assert first < 3 and all(o.T_world_robot is not None for o in outs[first:])
    # exact data: exact poses, online and final (in the map frame the anchor tag fixes)
    anchor = est.anchor_tag
    T_truth_map = tags[anchor] @ inv_T(est.tags[anchor].T_world_tag)
    for f, T in est.T_world_robot.items():
        assert np.abs(local(traj[f], T_truth_map @ T)).max() < 1e-6
        T_online = outs[f].T_world_robot
        assert T_online is None or np.abs(local(traj[f], T_truth_map @ T_online)).max() < 1e-6


def test_a_robot_standing_still_adds_a_keyframe_per_interval():
    tags = wall()
    traj = {f: make_T(np.eye(3), [1.0, 0.0, 0.0]) for f in range(100)}  # 10 s at 10 Hz
    est, _ = run(frames_of(tags, traj, None), keyframe_interval_s=2.0)
    # the first 5 frames (the tags' keyframe_tag_observations), then one every 2 s
    assert 5 <= est.polish["keyframes"]["keyframes"] <= 5 + 5


def test_a_robot_standing_long_stops_adding_keyframes_once_the_map_holds_its_tags():
    # keyframe_interval_observations: the interval forces keyframes only while a tag of the
    # frame has fewer observations in the graph (3 tags in view, one observation each a keyframe)
    tags = wall()
    traj = {f: make_T(np.eye(3), [1.0, 0.0, 0.0]) for f in range(600)}  # 60 s at 10 Hz
    frames = frames_of(tags, traj, None)
    est, outs = run(frames, keyframe_interval_s=2.0, keyframe_interval_observations=10)
    assert 8 <= est.polish["keyframes"]["keyframes"] <= 10
    assert all(o.T_world_robot is not None for o in outs[2:])  # from the anchor on
    est, _ = run(frames, keyframe_interval_s=2.0, keyframe_interval_observations=0)
    assert 5 + 28 <= est.polish["keyframes"]["keyframes"] <= 5 + 30  # 0: one every 2 s


def test_a_far_tag_read_by_its_wrong_ipee_solution_is_taken_by_the_other_one():
    # the wrong solution is the tightest view, so the mean starts at it and a test of each view
    # against the mean would find all three off: the gate's consensus of both solutions tells
    tags = wall(3)
    T_world_robot = make_T(rot_z(0.1), [0.6, 0.0, 0.0])
    obs = []
    for tid, T_wt in tags.items():
        M = inv_T(T_world_robot) @ T_wt
        if tid == 3:
            wrong = M @ make_T(rot_x(0.4), [0, 0, 0])  # turned 23 deg about the tag's x axis
            obs.append(Observation(0, tid, "cam0", wrong, wrong, COV / 4, 0.1, M, 0.12, 0.16, COV))
        else:
            obs.append(Observation(0, tid, "cam0", M, M, COV, 0.1))
    placed = place(tuple(obs), tags.get, lambda o: o.T_robot_tag, lambda _: np.zeros((6, 6)), 27.86)
    assert placed is not None
    T, used, d2, _ = placed
    assert np.abs(local(T_world_robot, T)).max() < 1e-9
    assert np.allclose(used[0].T_cam_tag, inv_T(T_world_robot) @ tags[3])  # taken by the other
    assert d2.max() < 1e-9


def test_online_poses_know_no_future_and_keyframes_off_every_frame_joins():
    rng = np.random.default_rng(4)
    tags, traj = wall(), there_and_back(laps=2)
    frames = frames_of(tags, traj, rng, sigma=0.003)
    _, outs = run(frames)
    _, first = run(frames[:150])
    for a, b in zip(first, outs[:150]):
        np.testing.assert_array_equal(a.T_world_robot, b.T_world_robot)
    est, outs = run(frames, keyframes="false")
    assert est.polish["keyframes"]["skipped_frames"] == 0
    assert est.polish["keyframes"]["keyframes"] == sum(o.T_world_robot is not None for o in outs)


def test_keyframes_keep_the_maps_accuracy_on_noisy_observations():
    rng = np.random.default_rng(7)
    tags, traj = wall(), there_and_back(laps=3)
    frames = frames_of(tags, traj, rng, sigma=0.004)
    err = {}
    for on in ("true", "false"):
        est, _ = run(frames, keyframes=on)
        M = tags[est.anchor_tag] @ inv_T(est.tags[est.anchor_tag].T_world_tag)
        d = [
            np.linalg.norm((M @ est.tags[t].T_world_tag)[:3, 3] - T[:3, 3]) for t, T in tags.items()
        ]
        ate = [np.linalg.norm((M @ est.T_world_robot[f])[:3, 3] - traj[f][:3, 3]) for f in traj]
        err[on] = (float(np.sqrt(np.mean(np.square(d)))), float(np.sqrt(np.mean(np.square(ate)))))
    assert err["true"][0] <= 1.1 * err["false"][0], err
    assert err["true"][1] <= 1.1 * err["false"][1], err


def test_with_odometry_the_final_solve_is_the_graph_of_every_frame():
    # the skipped frames' odometry steps replace the keyframes' composed one: no step counts
    # twice, and the result is the every-frame graph's within a third of one observation's noise
    # (3 mm; the two gates differ on a few observations)
    rng = np.random.default_rng(3)
    tags, traj = wall(), there_and_back(laps=2)
    frames = [
        FrameInput(f.frame, f.stamp, f.observations, traj[f.frame])
        for f in frames_of(tags, traj, rng, sigma=0.003)
    ]
    on, _ = run(frames)
    off, _ = run(frames, keyframes="false")
    assert on.polish["keyframes"]["joined_final_solve"] > 100
    assert sorted(on.T_world_robot) == sorted(off.T_world_robot)
    for f, T in off.T_world_robot.items():
        assert np.abs(local(T, on.T_world_robot[f])).max() < 1e-3
    for t, e in off.tags.items():
        assert np.abs(local(e.T_world_tag, on.tags[t].T_world_tag)).max() < 1e-3


def test_odometry_over_frames_skipped_is_the_chain_of_their_steps():
    # planar odometry drawn from the motion model; laps driven again are skipped. A tag first
    # seen at frame 400 is seen again after the robot drove on and came back: keyframe 436's
    # odometry step from keyframe 403, composed over the 33 steps skipped, is 2.3 m driven for
    # ~0 net, whose motion-model noise (its floor, 1 mrad / 2 mm) called the steps' drift (0.05
    # rad, 13 cm) a slip, and the final graph then had no step into frame 436 (727b85a). The
    # steps' noise composed agrees with it, and the final graph links every frame from the one
    # before, as the graph of every frame does
    rng = np.random.default_rng(2)
    tags, traj = wall(), there_and_back(laps=4)
    tags[20] = make_T(R_WALL, [2.1, 1.6, 0.9])
    cfg = load_config("default", overrides=["backend.factor_model=pose"])
    T_odom = [np.eye(4)]
    for f in range(1, len(traj)):
        step = inv_T(traj[f - 1]) @ traj[f]
        sigmas = np.sqrt(np.diag(odometry_noise(step, cfg.odometry).covariance()))
        noise = np.zeros(6)
        noise[[2, 3, 4]] = rng.normal(size=3) * sigmas[[2, 3, 4]]  # planar: yaw, x, y
        T_odom.append(T_odom[-1] @ step @ se3_exp(noise))
    frames = []
    for fi in frames_of(tags, traj, rng, sigma=0.002):
        obs = tuple(o for o in fi.observations if o.tag_id != 20 or fi.frame >= 400)
        frames.append(FrameInput(fi.frame, fi.stamp, obs, T_odom[fi.frame]))
    b: Any = make_backend(  # its final graph read below
        load_config(
            "default", overrides=["backend.factor_model=pose", "backend.keyframe_interval_s=1000"]
        ),
        SPEC,
    )
    outs = [b.add_frame(fi) for fi in frames]
    est = b.finish()
    kf = est.polish["keyframes"]
    assert kf["skipped_frames"] > 200 and kf["why"]["new_tag"] >= 1
    assert est.gate["odometry_rejected"] == 0
    first = next(o.frame for o in outs if o.T_world_robot is not None)  # frame 0 waits
    linked = {(X(f - 1), X(f)) for f in range(first + 1, len(frames))}
    assert set(_odometry_factors(b._all_factors)) == linked
