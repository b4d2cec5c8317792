"""The corner-reprojection refinement (backend.factor_model: corners): Jacobians, solve, marginals.

The scene is a wall of tags seen by one side-looking camera on a robot driving along it; the
detections are the true corners projected through the camera model (plus seeded noise), and
the observations come from them through :func:`tagslam.detection.observe.observe_detection`.
"""

from __future__ import annotations

import logging
from typing import Any

import gtsam
import numpy as np
import pytest

from tagslam.backends import FrameInput, make_backend
from tagslam.backends.batch import BatchBackend
from tagslam.backends.graph import GraphBuilder
from tagslam.backends.isam2 import ISAM2Backend
from tagslam.backends.reprojection import (
    CornerSet,
    _read_jointly,
    corner_residuals,
    refine_with_corners,
    split_graph,
)
from tagslam.core.camera import CameraModel
from tagslam.core.config import load_config
from tagslam.core.errors import ConfigError
from tagslam.core.geometry import inv_T, make_T, rot_z, se3_exp
from tagslam.core.records import Detection, Observation, TagSpec
from tagslam.detection.observe import observe_detection, tag_corners

SIZE = 0.16
SPEC = TagSpec("tag36h11", SIZE)
# tag frame in the world (columns): x along +x, y up (+z), z out of the wall towards the robot (-y)
R_WALL = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
# camera optical frame in the robot frame: x = +x, y down (-z), z forward = +y (the wall)
R_ROBOT_CAM = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])


def camera(model: str = "radtan") -> CameraModel:
    dist = (0.05, -0.1, 0.001, -0.001, 0.0) if model == "radtan" else (0.02, -0.01, 0.003, -0.001)
    return CameraModel(
        "cam0",
        640,
        480,
        500.0,
        505.0,
        321.0,
        238.0,
        dist,
        make_T(R_ROBOT_CAM, [0.05, 0.1, 0.4]),
        model,
    )


def wall_world(n_tags: int = 6, n_frames: int = 30):
    tags = {i + 3: make_T(R_WALL, [0.5 * i, 1.5, 0.4 + 0.1 * (i % 2)]) for i in range(n_tags)}
    traj = {
        f: make_T(rot_z(0.05 * np.sin(f)), [0.1 * f, 0.02 * np.cos(f), 0.0])
        for f in range(n_frames)
    }
    return tags, traj


def observe(tags, traj, cam: CameraModel, sigma_px: float, seed: int = 0) -> list[FrameInput]:
    cfg = load_config("default")
    rng = np.random.default_rng(seed)
    frames = []
    for f, T_wr in traj.items():
        obs = []
        for tid, T_wt in tags.items():
            T_ct = inv_T(cam.T_robot_cam) @ inv_T(T_wr) @ T_wt
            p = tag_corners(SIZE) @ T_ct[:3, :3].T + T_ct[:3, 3]
            uv, front = cam.project(p)
            if not front.all() or not cam.in_image(uv, 5.0).all():
                continue
            o = observe_detection(
                Detection(f, tid, uv + rng.normal(size=uv.shape) * sigma_px, "cam0"),
                cam,
                SIZE,
                cfg.observation,
            )
            if not isinstance(o, str):
                obs.append(o)
        frames.append(FrameInput(f, 0.1 * f, tuple(obs), None))
    return frames


def run(name: str, frames: list[FrameInput], cam: CameraModel | None, *sets: str):
    cfg = load_config("default", overrides=[f"backend.name={name}", *sets])
    b = make_backend(cfg, SPEC)
    if cam is not None:
        assert isinstance(b, (BatchBackend, ISAM2Backend))  # the backends that reproject
        b.cameras = {cam.name: cam}
    for fi in frames:
        b.add_frame(fi)
    return b.finish()


@pytest.mark.parametrize("model", ["radtan", "equidistant"])
def test_jacobians_match_numeric_differences_of_gtsam_retract(model):
    """A_x, A_l are dr/dxi of T Exp(xi) as Pose3.retract perturbs it ([rot; trans], body frame)."""
    cam = camera(model)
    rng = np.random.default_rng(7)
    tags, traj = wall_world(3, 4)
    T_wr = np.array([traj[f] @ se3_exp(rng.normal(size=6) * 0.02) for f in (0, 1, 2)])
    T_wt = np.array([tags[t] for t in (3, 4, 5)])
    cs = CornerSet(
        x_keys=np.arange(3),
        l_keys=np.arange(3),
        camera_index=np.zeros(3, dtype=np.int64),
        points_tag=np.repeat(tag_corners(SIZE)[None], 3, axis=0),
        corners_px=np.zeros((3, 4, 2)),
        cameras=[cam],
        T_cam_robot=inv_T(cam.T_robot_cam)[None],
    )
    r, valid, A_x, A_l = corner_residuals(cs, T_wr, T_wt)
    assert valid.all() and np.isfinite(r).all()
    eps = 1e-6
    for which, T, A in (("x", T_wr, A_x), ("l", T_wt, A_l)):
        num = np.zeros_like(A)
        for j in range(6):
            d = np.zeros(6)
            d[j] = eps
            Tp = np.array([gtsam.Pose3(t).retract(d).matrix() for t in T])
            Tm = np.array([gtsam.Pose3(t).retract(-d).matrix() for t in T])
            args_p = (Tp, T_wt) if which == "x" else (T_wr, Tp)
            args_m = (Tm, T_wt) if which == "x" else (T_wr, Tm)
            num[:, :, j] = (
                corner_residuals(cs, *args_p, False)[0] - corner_residuals(cs, *args_m, False)[0]
            ) / (2 * eps)
        assert np.abs(A - num).max() < 1e-4 * max(1.0, np.abs(num).max()), which


def test_refinement_lowers_corner_error_and_keeps_the_anchor():
    cam = camera("radtan")
    tags, traj = wall_world()
    frames = observe(tags, traj, cam, sigma_px=1.0, seed=1)
    est = run("isam2", frames, cam, "backend.factor_model=corners", "observation.pixel_sigma=1.0")
    info = est.polish["corner_refinement"]
    # every observation in the graph: as corners, or kept as a pose factor (one that took its
    # other IPPE solution and fits it poorly: its corners are not trusted)
    assert info["ran"] and info["pose_factors_kept"] <= 2
    n = info["detections"] + info["pose_factors_kept"]
    assert n == sum(t.observations for t in est.tags.values())
    assert info["corner_rms_px_after"] < info["corner_rms_px_before"]
    assert info["cost_after"] < info["cost_before"]
    assert 1 <= info["iterations"] <= 50 and np.isfinite(info["seconds"])
    # the anchor (the best-measured tag of the first frame) keeps the configured pose: the identity
    assert est.anchor_tag in (3, 4)
    assert np.abs(est.tags[est.anchor_tag].T_world_tag - np.eye(4)).max() < 1e-5
    for t in est.tags.values():
        assert t.covariance is not None and t.covariance.shape == (6, 6)
        assert np.all(np.linalg.eigvalsh(t.covariance) > 0)


@pytest.mark.parametrize("name", ["isam2", "batch"])
@pytest.mark.parametrize("model", ["radtan", "equidistant"])
def test_clean_corners_recover_the_truth(name, model):
    """0.01 px corners: tags within 1 mm of the truth, robot poses within 5 mm (the pose model is
    as far off: a 16 cm tag 1.5 m away at 0.01 px has ~0.3 mm of depth error, which the 0.4 m
    camera mount, the chain along the wall and a last frame with one tag in view amplify)."""
    cam = camera(model)
    tags, traj = wall_world()
    frames = observe(tags, traj, cam, sigma_px=0.01, seed=2)
    est = run(name, frames, cam, "backend.factor_model=corners", "observation.pixel_sigma=0.01")
    assert est.polish["corner_refinement"]["converged"]
    T0 = inv_T(tags[est.anchor_tag])  # the map frame: the anchor tag
    for tid, t in est.tags.items():
        assert np.linalg.norm(t.T_world_tag[:3, 3] - (T0 @ tags[tid])[:3, 3]) < 1e-3, tid
    for f, T in est.T_world_robot.items():
        assert np.linalg.norm(T[:3, 3] - (T0 @ traj[f])[:3, 3]) < 5e-3, f


@pytest.mark.parametrize("model", ["radtan", "equidistant"])
def test_noise_free_corners_converge_to_the_truth_from_a_perturbed_start(model):
    cam = camera(model)
    tags, traj = wall_world()
    frames = observe(tags, traj, cam, sigma_px=0.0)
    cfg = load_config("default", overrides=["backend.name=batch"])
    b = make_backend(cfg, SPEC)
    assert isinstance(b, BatchBackend)
    for fi in frames:
        b.add_frame(fi)
    b.finish()
    rng = np.random.default_rng(4)
    start = gtsam.Values()
    truth = {}
    anchor = b._builder.anchor_tag
    assert anchor is not None
    T0 = inv_T(tags[anchor])
    for key in b._initial.keys():
        sym = gtsam.Symbol(key)
        T = T0 @ (traj if chr(sym.chr()) == "x" else tags)[sym.index()]
        truth[key] = T
        kick = np.concatenate(
            [rng.normal(size=3) * 0.01, rng.normal(size=3) * 0.01]
        )  # ~0.6 deg, 1 cm
        start.insert(
            key, gtsam.Pose3(T @ (se3_exp(kick) if key != gtsam.symbol("l", anchor) else np.eye(4)))
        )
    obs = [o for fi in frames for o in fi.observations]
    res = refine_with_corners(b._graph, start, obs, {"cam0": cam}, cfg)
    assert res.info["converged"] and res.info["corner_rms_px_after"] < 1e-6
    for key, T in truth.items():
        assert np.abs(res.values.atPose3(key).matrix() - T).max() < 1e-6


def test_pose_mode_is_unchanged_and_missing_cameras_fall_back(caplog):
    cam = camera()
    tags, traj = wall_world(4, 12)
    frames = observe(tags, traj, cam, sigma_px=0.5)
    pose = run("batch", frames, cam, "backend.factor_model=pose")
    assert "corner_refinement" not in (pose.polish or {})
    with caplog.at_level(logging.DEBUG, logger="tagslam.backends.reprojection"):
        fallback = run("batch", frames, None, "backend.factor_model=corners")
    assert "no camera models" in caplog.text
    for tid in pose.tags:
        assert np.allclose(pose.tags[tid].T_world_tag, fallback.tags[tid].T_world_tag)
    with pytest.raises(ConfigError, match="factor_model"):
        run("batch", frames, cam, "backend.factor_model=pixels")


def test_observations_without_corners_keep_their_pose_factor():
    cam = camera()
    tags, traj = wall_world(4, 12)
    frames = observe(tags, traj, cam, sigma_px=0.5)
    cfg = load_config("default", overrides=["backend.name=batch"])
    b = make_backend(cfg, SPEC)
    assert isinstance(b, BatchBackend)
    for fi in frames:
        b.add_frame(fi)
    b.finish()
    import dataclasses

    obs = [o for fi in frames for o in fi.observations]
    stripped = [dataclasses.replace(o, corners_px=None) if o.frame == 4 else o for o in obs]
    kept, cs, n_pose = split_graph(b._graph, stripped, {"cam0": cam})
    n_frame4 = sum(o.frame == 4 for o in obs)
    assert n_pose == n_frame4 > 0 and len(cs) == len(obs) - n_frame4
    # the kept graph is the priors, odometry (none here) and those pose factors
    assert kept.size() == b._graph.size() - len(cs)
    res = refine_with_corners(b._graph, b._initial, stripped, {"cam0": cam}, cfg)
    assert (
        res.info["pose_factors_kept"] == n_frame4
        and res.info["cost_after"] <= res.info["cost_before"]
    )


def test_marginals_of_a_gaussian_graph_are_the_inverse_hessian_blocks():
    """gtsam.Marginals(GaussianFactorGraph, Values), as the refinement uses it, on a tiny system."""
    rng = np.random.default_rng(3)
    k1, k2 = gtsam.symbol("x", 1), gtsam.symbol("l", 2)
    g = gtsam.GaussianFactorGraph()
    unit = gtsam.noiseModel.Unit.Create(8)
    for _ in range(3):
        g.push_back(
            gtsam.JacobianFactor(
                k1, rng.normal(size=(8, 6)), k2, rng.normal(size=(8, 6)), rng.normal(size=8), unit
            )
        )
    g.push_back(
        gtsam.JacobianFactor(k2, 10.0 * np.eye(6), np.zeros(6), gtsam.noiseModel.Unit.Create(6))
    )
    values = gtsam.Values()
    values.insert(k1, gtsam.Pose3())
    values.insert(k2, gtsam.Pose3())
    H, _ = g.hessian()
    C = np.linalg.inv(H)
    m = gtsam.Marginals(g, values)
    # hessian() orders the variables by key: l2 < x1
    assert np.allclose(m.marginalCovariance(k2), C[:6, :6], atol=1e-9)
    assert np.allclose(m.marginalCovariance(k1), C[6:, 6:], atol=1e-9)


def test_marginals_read_jointly_are_each_variables_own():
    """The marginals of the tags and sampled frames from one joint marginal (the final solve's,
    ``_read_jointly``) are those one at a time gives; a frame not sampled is asked alone."""
    rng = np.random.default_rng(5)
    tags = [gtsam.symbol("l", t) for t in (1, 2, 3)]
    frames = [gtsam.symbol("x", f) for f in range(6)]
    g = gtsam.GaussianFactorGraph()
    unit = gtsam.noiseModel.Unit.Create(8)
    for f, x in enumerate(frames):
        for lk in (tags[f % 3], tags[(f + 1) % 3]):
            A_x, A_l = rng.normal(size=(8, 6)), rng.normal(size=(8, 6))
            g.push_back(gtsam.JacobianFactor(x, A_x, lk, A_l, rng.normal(size=8), unit))
    g.push_back(
        gtsam.JacobianFactor(
            tags[0], 10.0 * np.eye(6), np.zeros(6), gtsam.noiseModel.Unit.Create(6)
        )
    )
    values = gtsam.Values()
    for k in [*tags, *frames]:
        values.insert(k, gtsam.Pose3())
    m = gtsam.Marginals(g, values)
    marginal = _read_jointly(m, [*tags, frames[0], frames[4]])
    for k in [*tags, *frames]:
        assert np.allclose(marginal(k), m.marginalCovariance(k), rtol=1e-8, atol=1e-12)


def test_a_tag_settled_in_its_mirror_pose_is_turned_over():
    # a far, small tag fits its corners about as well in both planar poses, so the map can
    # settle in the wrong one and nothing pulls it out (seen: a room tag 24 degrees off with 68
    # detections, its marginal claiming half a degree); the mirror check turns it back
    from tagslam.backends.reprojection import _Problem, _turn_mirrored_tags

    cam = camera()
    tags = {3: make_T(R_WALL, [0.0, 1.5, 0.4]), 4: make_T(R_WALL, [0.6, 2.5, 0.45])}  # 4: farther
    traj = {f: make_T(rot_z(0.02 * np.sin(f)), [0.05 * f, 0.0, 0.0]) for f in range(12)}
    frames = observe(tags, traj, cam, sigma_px=0.05)
    cfg = load_config("default", overrides=["backend.name=batch", "backend.factor_model=pose"])
    b = make_backend(cfg, SPEC)
    assert isinstance(b, BatchBackend)
    for fi in frames:
        b.add_frame(fi)
    b.finish()
    obs = [o for fi in frames for o in fi.observations]
    far = [o for o in obs if o.tag_id == 4 and o.T_robot_tag_alt is not None]
    assert len(far) >= 6
    values = gtsam.Values(b._initial)
    assert b._builder.anchor_tag is not None
    T_anchor = inv_T(tags[b._builder.anchor_tag])
    for f, T in traj.items():
        values.update(gtsam.symbol("x", f), gtsam.Pose3(T_anchor @ T))
    values.update(gtsam.symbol("l", 3), gtsam.Pose3(T_anchor @ tags[3]))
    o = far[0]  # tag 4 where one view's other solution puts it
    mirrored = T_anchor @ traj[o.frame] @ o.T_robot_tag_alt
    values.update(gtsam.symbol("l", 4), gtsam.Pose3(mirrored))
    kept, cs, _ = split_graph(b._graph, obs, {"cam0": cam})
    prob = _Problem(kept, cs, 0.05, "huber", 1.345)  # whitened by the noise the corners have
    out = _turn_mirrored_tags(prob, values)
    assert out is not None and out[1] == [4]
    T = out[0].atPose3(gtsam.symbol("l", 4)).matrix()
    from tagslam.core.geometry import rotation_angle

    truth = T_anchor @ tags[4]
    assert np.degrees(rotation_angle(T[:3, :3].T @ truth[:3, :3])) < 1.0
    assert np.degrees(rotation_angle(mirrored[:3, :3].T @ truth[:3, :3])) > 5.0
    # where it already is right, nothing is turned
    values.update(gtsam.symbol("l", 4), gtsam.Pose3(truth))
    assert _turn_mirrored_tags(prob, values) is None


def test_the_room_that_settled_a_tag_in_its_mirror_now_maps_right(tmp_path):
    # room, seed 7: tag 117 (small and frontal in its views) once settled 24 degrees off (NEES
    # 2400); first sightings now weigh both solutions (backends/gate.py), and it enters right
    # (measured: map rotation max 0.69 deg, tag NEES mean 3.6)
    from tagslam.core.config import load_config
    from tagslam.io.sequence import read_sequence
    from tagslam.pipeline.optimize import optimize
    from tagslam.sim.simulate import simulate

    seq = read_sequence(
        simulate("room", tmp_path / "room", seed=7, frames=600, detections_only=True)
    )
    r = optimize(seq, load_config("default"))
    tm = r.report["groundtruth"]["tag_map"]
    assert tm["rotation_max_deg"] < 3.0 and r.report["groundtruth"]["tag_nees"]["mean"] < 12.0


def test_switched_views_keep_their_pose_factor_unless_corners_switched_views():
    """A view that took its other IPPE solution and fits it worse than 2 px (a flipped or
    misread quad) is left out of the corner refinement, its pose factor kept; with
    ``backend.corners_switched_views`` (TagSLAM setups: every detection a corner factor) it
    joins with the others."""

    def obs(frame: int, err: float, alt: float) -> Observation:
        T = make_T(np.eye(3), [0.0, 0.0, 1.0])
        return Observation(
            frame,
            3,
            "cam0",
            T,
            T,
            np.eye(6) * 1e-4,
            err,
            T_cam_tag_alt=T,
            reprojection_error_alt_px=alt,
            tag_size=0.16,
        )

    good, close, misread = obs(0, 0.3, 0.5), obs(1, 1.5, 1.2), obs(2, 6.0, 1.0)
    for on, expected in ((False, [good, close]), (True, [good, close, misread])):
        cfg = load_config("default", overrides=[f"backend.corners_switched_views={on}"])
        builder = GraphBuilder(cfg, TagSpec("tag36h11", 0.16))
        builder.used_observations.extend([good, close, misread])
        assert builder.corner_observations() == expected


def test_a_switched_view_the_estimate_turned_back_joins_with_its_corners():
    """A view the gate switched to its worse-fitting IPPE solution (6 px against 0.3) keeps its
    pose factor only while the estimate the refinement starts from agrees with that solution; one
    whose frame and tag the estimate puts at its best-fitting solution joins with its corners.
    The room (medium noise, sparse tags, seed 3, batch): its tag 102 entered the map as the
    mirror of frame 2's view, frames 7-9, 190 and 195 switched to agree with it, and with their
    corners left out the refinement ended at 5740.4 over all corners against 5720.7 with them
    (tag map 0.225 against 0.214 cm)."""
    from tagslam.backends.factors import L, X, pose3
    from tagslam.core.geometry import rot_x

    T_chosen = make_T(rot_x(np.radians(200.0)), [0.0, 0.0, 1.0])  # tilted 20 deg one way
    T_best = make_T(rot_x(np.radians(160.0)), [0.0, 0.0, 1.0])  # and the other

    def obs(frame: int, err: float, alt: float) -> Observation:
        return Observation(
            frame,
            3,
            "cam0",
            T_chosen,
            T_chosen,
            np.eye(6) * 1e-4,
            err,
            T_cam_tag_alt=T_best,
            reprojection_error_alt_px=alt,
            tag_size=0.16,
        )

    agreed, turned_back = obs(0, 6.0, 0.3), obs(1, 6.0, 0.3)
    good = [obs(f, 0.3, 0.5) for f in (2, 3, 4)]  # the median fit: 0.3 px
    values = gtsam.Values()
    values.insert(L(3), pose3(T_chosen))
    values.insert(X(0), pose3(np.eye(4)))  # sees tag 3 at the solution it took
    values.insert(X(1), pose3(T_chosen @ inv_T(T_best)))  # sees it at the other
    builder = GraphBuilder(load_config("default"), TagSpec("tag36h11", 0.16))
    builder.used_observations.extend([agreed, turned_back, *good])
    assert builder.corner_observations(values) == [turned_back, *good]
    assert builder.corner_observations() == good  # without an estimate: as the gate chose


def test_views_switched_to_a_mirrored_tag_join_once_it_is_turned(monkeypatch) -> None:
    """Where the refinement turned a tag over, the backend's choice of the views with corners is
    asked again at the refined estimate; the views it now gives (switched views of the turned
    tag, which no longer agree with it) join, and the refinement runs again from the refined
    estimate. Where nothing was turned, or fewer than MIRROR_MIN_DETECTIONS join, the first
    refinement stands."""
    from tagslam.backends import reprojection

    cfg = load_config("default")
    start, turned = gtsam.Values(), gtsam.Values()
    start.insert(gtsam.symbol("x", 0), gtsam.Pose3())
    turned.insert(gtsam.symbol("x", 0), gtsam.Pose3(gtsam.Rot3(), np.array([0.1, 0.0, 0.0])))
    first_obs: list[Any] = [object(), object()]
    switched: list[Any] = [object() for _ in range(reprojection.MIRROR_MIN_DETECTIONS)]
    calls: list[tuple[gtsam.Values, list]] = []

    def fake(graph, values, observations, cameras, cfg, **kw):
        calls.append((values, list(observations)))
        mirrored = [7] if len(calls) == 1 else []
        info = {"tags_mirrored": mirrored, "pose_factors_kept": 3 - len(calls), "seconds": 1.0}
        return reprojection.CornerRefinement(turned if len(calls) == 1 else values, 1.0, info)

    monkeypatch.setattr(reprojection, "refine_with_corners", fake)
    graph = gtsam.NonlinearFactorGraph()
    cams: Any = {"cam0": 0}
    asked: list[gtsam.Values] = []

    def reselect(values: gtsam.Values) -> list[Any]:
        asked.append(values)
        return [*first_obs, *switched]

    res = reprojection.refine_if_corners(cfg, graph, start, first_obs, cams, reselect=reselect)
    assert res is not None and len(calls) == 2 and asked[0] is turned
    assert calls[1][0] is turned and all(o in calls[1][1] for o in switched)
    assert res.info["joined_after_mirror"] == len(switched) and res.info["tags_mirrored"] == [7]
    assert res.info["pose_factors_kept_before_mirror"] == 2

    calls.clear()
    res = reprojection.refine_if_corners(
        cfg, graph, start, first_obs, cams, reselect=lambda v: list(first_obs)
    )
    assert res is not None and len(calls) == 1 and "joined_after_mirror" not in res.info

    calls.clear()  # fewer than the mirror check's count: they stay pose factors
    res = reprojection.refine_if_corners(
        cfg, graph, start, first_obs, cams, reselect=lambda v: [*first_obs, *switched[:2]]
    )
    assert res is not None and len(calls) == 1 and res.info["left_after_mirror"] == 2
