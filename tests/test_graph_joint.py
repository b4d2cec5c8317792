"""The joint final solve (``bodies.joint``, backends/graph_joint.py) against simulated truth.

A moving rig carrying a block with its own odometry past a wall of tags, the wall out of sight
for 40 of 100 frames (tagslam/sim/joint.py): the joint solve carries the rig on the block's
odometry there; without a motion model it is skipped, and a motion model that says next to
nothing moves nothing (the sequential solve is then the joint optimum); a static rig is
untouched.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import shutil
from pathlib import Path
from types import SimpleNamespace
from typing import Any, cast

import gtsam
import numpy as np
import pytest

from conftest import shared_data
from tagslam.backends.factors import X
from tagslam.backends.graph_bodies import Chain, _jacobian_factor, solve_bodies
from tagslam.backends.graph_joint import JointMap, joint_chains, joint_map
from tagslam.backends.reprojection import MIRROR_MIN_DEG, _turn_mirrored_tags, map_problem
from tagslam.cli.main import main
from tagslam.core.config import CalibrationConfig, CameraWiggle
from tagslam.core.geometry import inv_T, rotation_angle
from tagslam.eval.summary import format_summary
from tagslam.io.sequence import write_odometry_csv
from tagslam.pipeline.extrinsics import extrinsics_report
from tagslam.pipeline.moving import add_bodies
from tagslam.sim.bodies import object_config, object_scene
from tagslam.sim.joint import (
    BLOCK_TAG,
    JointScene,
    block_odometry_keys,
    joint_config,
    joint_scene,
    map_run,
    scene_sequence,
    solve_scene,
)
from tagslam.sim.rig import extrinsic_error, marginal_sigmas

FAKE = {"motion_sigma_rot": 0.2, "motion_sigma_trans": 0.2}  # TagSLAM's fake odometry


@pytest.fixture(scope="module")
def mapped() -> tuple[JointScene, Any, Any]:
    scene = joint_scene(0)
    est, refined = map_run(scene, joint_config(False))
    return scene, est, refined


def test_the_joint_solve_carries_the_rig_on_the_blocks_odometry(mapped: Any) -> None:
    scene, est, refined = mapped
    cfg = {j: joint_config(j, block_odometry_keys()) for j in (False, True)}
    seq = solve_scene(scene, est, refined, cfg[False], odometry=True)
    joint = solve_scene(scene, est, refined, cfg[True], odometry=True)
    assert joint["joint"]["ran"] and joint["joint"]["converged"]
    # seed 0: blind frames 31.8 -> 15.0 mm, every frame 20.8 -> 10.1, the block 13.4 -> 3.3
    assert joint["rig_blind_mm"] < 0.6 * seq["rig_blind_mm"]
    assert joint["rig_mm"] < 0.7 * seq["rig_mm"]
    assert joint["block_mm"] < 0.5 * seq["block_mm"]
    assert joint["tags_max_mm"] < seq["tags_max_mm"] + 0.5  # the map no worse
    # its marginals read again at the joint solution: the blind frames' rig sigma 26.8 -> 9.4
    # mm, the rig's pose NEES 5.0 -> 5.3 (6 if consistent)
    assert joint["rig_blind_sigma_mm"] < 0.5 * seq["rig_blind_sigma_mm"]
    assert 2.0 < joint["rig_nees"] < 12.0


def test_the_report_describes_the_joint_solution(mapped: Any) -> None:
    """Through the pipeline's stage (``add_bodies``), fake odometry on the block: ``graph_error``
    is the map's cost at the joint solution; ``polish.bodies.joint`` has the map's corner RMS at
    the refinement's solution (``polish.corner_refinement``'s after) and at the joint one, the
    joint cost split into the map's and the body graph's; the summary prints it."""
    scene, est0, refined = mapped
    est = copy.deepcopy(est0)
    seq = scene_sequence((scene.camera,), scene.tags)
    add_bodies(joint_config(True, FAKE), seq, est, scene.block, refined=refined)
    j = est.polish["bodies"]["joint"]
    assert j["ran"] and j["cost_after"] < j["cost_before"]
    assert est.graph_error == j["map_cost_after"] != est0.graph_error
    assert est0.graph_error == pytest.approx(refined.error)
    assert j["map_cost_after"] + j["body_cost_after"] == pytest.approx(j["cost_after"])
    before = est.polish["corner_refinement"]["corner_rms_px_after"]
    assert j["map_corner_rms_px_before"] == pytest.approx(before, rel=1e-9)
    # seed 0: the map's corners 0.65739 -> 0.65740 px, graph_error 1279.0643 -> 1279.0647
    assert abs(j["map_corner_rms_px_after"] - before) < 0.01
    text = format_summary(
        {"polish": est.polish, "moving_bodies": {"block": {"frames": 1, "tags": {}}}}
    )
    assert "joint final solve (bodies.joint)" in text
    assert f"{j['map_corner_rms_px_after']:.3f} px" in text


def test_a_flexing_cameras_per_frame_extrinsics_are_solved_and_not_output(mapped: Any) -> None:
    """cam0 flexing (``calibration.wiggle``): the refinement gives each frame its own extrinsic
    ``e`` and drops them from what it returns (wiggle.without: nothing is output per frame);
    the joint solve's chains take them as variables and its result has the rig, the tags and
    the calibrated cameras only (none here): nothing per frame, so nothing stale, is written."""
    scene = mapped[0]
    flex = CalibrationConfig(wiggle=[CameraWiggle("cam0", 0.002, 0.002)])
    cfg = dataclasses.replace(joint_config(True, FAKE), calibration=flex)
    est0, refined = map_run(scene, cfg)
    assert refined.info["wiggle_variables"] > 0
    assert not any(chr(gtsam.Symbol(int(k)).chr()) == "e" for k in refined.values.keys())
    jm = joint_map(refined)
    assert jm is not None and not jm.camera_key
    assert {chr(gtsam.Symbol(k).chr()) for k in jm.frame_camera_key.values()} == {"e"}
    T_rig_cam = {"cam0": scene.camera.T_robot_cam}
    cams = {"cam0": scene.camera}
    body = lambda t: "block" if t >= BLOCK_TAG else None  # noqa: E731
    sol = solve_bodies(cfg, scene.block, cams, T_rig_cam, est0.T_world_robot, body, joint=jm)
    assert sol.info["joint"]["ran"] and sol.joint is not None
    assert sol.joint.T_robot_cam == {} and sol.joint.camera_covariance == {}
    est = copy.deepcopy(est0)
    add_bodies(cfg, scene_sequence((scene.camera,), scene.tags), est, scene.block, refined=refined)
    info = cast(dict[str, Any], est.polish["bodies"])["joint"]
    assert info["ran"] and est.extrinsics == est0.extrinsics == {}


@pytest.fixture(scope="module")
def calibrated() -> tuple[JointScene, Any, Any]:
    scene = joint_scene(0, cam1=True)
    est, refined = map_run(scene, joint_config(False, calibrate=True))
    return scene, est, refined


def test_a_calibrated_camera_seeing_the_body_is_recovered_by_the_joint_solve(
    calibrated: Any, tmp_path: Path
) -> None:
    """cam1 calibrated (given as identity) on the moving rig, seeing the wall and the block,
    through the pipeline's stage with the block's odometry from its file: the joint solve's
    chains of four variables (rig, cam1's extrinsic, block, tag) recover cam1 better than the
    map alone (bodies.joint=false keeps the map's), and its marginal in the report (and
    camera_poses.yaml's R, both est.extrinsics') is the joint problem's."""
    scene, est0, refined = calibrated
    frames = sorted(scene.T_odom_block)
    odometry = [scene.T_odom_block[f] for f in frames]
    write_odometry_csv(tmp_path / "odometry.csv", [scene.stamps[f] for f in frames], odometry)
    seq = dataclasses.replace(scene_sequence(scene.given, scene.tags), root=tmp_path)
    err, cov = {}, {}
    for joint in (False, True):
        est = copy.deepcopy(est0)
        cfg = joint_config(joint, block_odometry_keys(), calibrate=True)
        add_bodies(cfg, seq, est, scene.block, refined=refined)
        r = est.extrinsics["cam1"]
        err[joint] = extrinsic_error(scene.T_robot_cam["cam1"], r["T_robot_cam"], r["covariance"])
        cov[joint] = r["covariance"]
        report = extrinsics_report(est)
        assert report is not None
        sigma = np.sqrt(np.diag(r["covariance"])[3:])
        assert np.allclose(report["cam1"]["sigma_trans_m"], sigma)
    assert np.array_equal(cov[False], est0.extrinsics["cam1"]["covariance"])  # the map's
    # seed 0: 1.99 -> 0.13 mm, 0.055 -> 0.003 deg, NEES 4.7 -> 1.0
    assert err[True]["trans_mm"] < 0.3 * err[False]["trans_mm"]
    assert err[True]["rot_deg"] < 0.3 * err[False]["rot_deg"]
    assert err[True]["nees"] < 16.8  # chi-square, 6 dof, 99 %
    # the marginal: the joint problem's (the direct solve's), 1.21 -> 0.28 mm largest sigma
    cfg = joint_config(True, block_odometry_keys(), calibrate=True)
    direct = solve_scene(scene, est0, refined, cfg, odometry=True)
    sigmas = marginal_sigmas(cov[True])
    assert direct["joint"]["ran"]
    assert sigmas["sigma_trans_mm"] == pytest.approx(direct["cam1_sigma_trans_mm"], rel=1e-6)
    assert sigmas["sigma_trans_mm"] < 0.5 * marginal_sigmas(cov[False])["sigma_trans_mm"]


@pytest.mark.parametrize("cam1", [False, True])
def test_the_mirror_check_need_not_run_again_after_the_joint_solve(
    mapped: Any, calibrated: Any, cam1: bool
) -> None:
    """The mirror check (reprojection._turn_mirrored_tags) weighs each tag's two planar poses,
    at least MIRROR_MIN_DEG apart, against the views that see it; the joint solve, the block's
    odometry moving the rig 55 mm where the wall is unseen, moves every view of a map tag
    (T_rig_tag of each detection) by under a degree, and the check at its solution turns none,
    as at the refinement's (graph_joint.solve_joint's comment)."""
    scene, est, refined = calibrated if cam1 else mapped
    jm = joint_map(refined)
    assert jm is not None
    cams = {c.name: c for c in scene.given}
    T_rig_cam = {n: c.T_robot_cam for n, c in cams.items()} | est.T_robot_cam
    cfg = joint_config(True, block_odometry_keys(), cam1)
    body = lambda t: "block" if t >= BLOCK_TAG else None  # noqa: E731
    odometry = {"block": scene.T_odom_block}
    sol = solve_bodies(
        cfg, scene.block, cams, T_rig_cam, est.T_world_robot, body, odometry=odometry,
        stamps=scene.stamps, joint=jm,
    )  # fmt: skip
    j = sol.joint
    assert j is not None and sol.info["joint"]["max_rig_shift_m"] > 0.04
    after = gtsam.Values(jm.values)
    for f, T in j.T_world_rig.items():
        after.update(X(f), gtsam.Pose3(T))
    for t, T in j.T_world_tag.items():
        after.update(int(gtsam.symbol("l", t)), gtsam.Pose3(T))
    for name, T in j.T_robot_cam.items():
        after.update(jm.camera_key[name], gtsam.Pose3(T))
    cs = jm.problem.cs
    moved = []
    for x, lk in zip(cs.x_keys.tolist(), cs.l_keys.tolist(), strict=True):
        before = inv_T(jm.values.atPose3(x).matrix()) @ jm.values.atPose3(lk).matrix()
        now = inv_T(after.atPose3(x).matrix()) @ after.atPose3(lk).matrix()
        moved.append(np.degrees(rotation_angle(before[:3, :3].T @ now[:3, :3])))
    assert max(moved) < 0.2 * MIRROR_MIN_DEG  # seed 0: 0.40 deg, with cam1 0.24
    for values in (jm.values, after):
        problem = map_problem(refined)
        assert problem is not None
        assert _turn_mirrored_tags(problem[0], values) is None


def test_without_a_motion_model_the_joint_solve_is_skipped(mapped: Any) -> None:
    scene, est, refined = mapped
    r = solve_scene(scene, est, refined, joint_config(True), odometry=False)
    assert r["joint"] == {"ran": False, "why": r["joint"]["why"]}
    assert "no motion model" in r["joint"]["why"]


def test_a_motion_model_that_says_next_to_nothing_moves_nothing(mapped: Any) -> None:
    """The body's residuals depend on T_world_rig^-1 T_world_body alone: with its pose per
    frame free the joint optimum is the sequential one, which the skip above relies on."""
    scene, est, refined = mapped
    loose = {"motion_sigma_rot": 1e3, "motion_sigma_trans": 1e3}
    r = solve_scene(scene, est, refined, joint_config(True, loose), odometry=False)
    assert r["joint"]["ran"]
    # 0.066 mm: the map refinement's own tolerance (its solve run again from its solution, the
    # block left out, moves the rig as much); the block's odometry moves it 55 mm
    assert r["joint"]["max_rig_shift_m"] < 1e-4


def test_a_static_rig_is_untouched_by_the_joint_solve(mapped: Any) -> None:
    scene = object_scene(20, 0.5, seed=0)
    T_rig_cam = {c: m.T_robot_cam for c, m in scene.cameras.items()}
    cfg = object_config(block={"motion_sigma_rot": 0.1, "motion_sigma_trans": 0.1})
    obs, cams = scene.observations, scene.cameras
    before = solve_bodies(cfg, obs, cams, T_rig_cam, {}, lambda t: "block")
    sol = solve_bodies(cfg, obs, cams, T_rig_cam, {}, lambda t: "block", joint=joint_map(mapped[2]))
    assert sol.info["joint"] == {"ran": False, "why": "static rig"}
    assert sol.T_world_rig_frames == {} and sol.map_tags == {}
    for f, T in before.bodies["block"].T_world_body.items():
        assert np.array_equal(T, sol.bodies["block"].T_world_body[f])


def test_a_four_variable_chain_linearises_to_one_factor() -> None:
    rng = np.random.default_rng(0)
    terms = [(int(gtsam.symbol(c, 1)), rng.normal(size=(8, 6))) for c in "xcot"]
    b = rng.normal(size=8)
    f = gtsam.JacobianFactor(_jacobian_factor(terms, b, gtsam.noiseModel.Unit.Create(8)))
    assert list(f.keys()) == [k for k, _ in terms]
    assert np.allclose(f.getA(), np.hstack([A for _, A in terms])) and np.allclose(f.getb(), b)


def test_a_body_chain_takes_the_maps_rig_pose_and_calibrated_camera() -> None:
    """Where the map has the frame's rig pose it becomes the chain's variable; a calibrated
    camera's key (or a flexing camera's of that frame) too; elsewhere both stay held."""
    values = gtsam.Values()
    for k in (X(3), int(gtsam.symbol("c", 0)), int(gtsam.symbol("e", 7))):
        values.insert(k, gtsam.Pose3())
    jm = JointMap(None, values, {"cam1": int(gtsam.symbol("c", 0))})
    jm.frame_camera_key[(X(3), "cam2")] = int(gtsam.symbol("e", 7))
    T = np.eye(4)
    chains = [
        Chain(_obs(3, "cam0"), (-1, -1, 11, 12), (T, T)),
        Chain(_obs(3, "cam1"), (-1, -1, 11, 12), (T, T)),
        Chain(_obs(3, "cam2"), (-1, -1, 11, 12), (T, T)),
        Chain(_obs(4, "cam1"), (-1, -1, 13, 12), (T, T)),
    ]
    out = joint_chains(chains, jm)
    assert out[0].keys == (X(3), -1, 11, 12) and out[0].const[0] is None
    assert out[0].const[1] is T
    assert out[1].keys == (X(3), int(gtsam.symbol("c", 0)), 11, 12) and out[1].const == (None, None)
    assert out[2].keys == (X(3), int(gtsam.symbol("e", 7)), 11, 12)
    assert out[3].keys == (-1, -1, 13, 12) and out[3].const == (T, T)  # frame 4: not the map's


def _obs(frame: int, camera: str) -> Any:
    return SimpleNamespace(frame=frame, camera=camera)


def test_a_tagslam_setup_with_a_moving_rig_and_a_body_with_fake_odometry(tmp_path: Path) -> None:
    """test_18 (a tumbling block seen from a moving rig) without amnesia and with TagSLAM's
    fake odometry (0.2 / 0.2) on the block, through ``tagslam optimize``: the joint solve runs,
    lowers the cost a little (7074.88 -> 7074.77) and moves the rig by at most 2.9 mm; the
    reprojection RMS stays 1.807 px to 1e-4."""
    src = shared_data("tagslam_more", "test_18")
    setup = tmp_path / "test_18"
    shutil.copytree(src, setup)
    text = (setup / "tagslam.yaml").read_text().replace("amnesia: true", "amnesia: false", 1)
    block = " - block:\n     is_static: false\n     type: simple\n"
    assert text.count(block) == 1
    fake = "     fake_odom_translation_noise: 0.2\n     fake_odom_rotation_noise: 0.2\n"
    (setup / "tagslam.yaml").write_text(text.replace(block, block + fake))
    reports = {}
    for joint in ("false", "true"):
        out = tmp_path / f"joint_{joint}"
        args = ["-q", "optimize", str(setup), "--out", str(out), "--no-progress", "--no-plots"]
        assert main([*args, "--set", f"bodies.joint={joint}"]) == 0
        reports[joint] = json.loads((out / "report.json").read_text())
    info = reports["true"]["polish"]["bodies"]["joint"]
    assert info["ran"] and info["cost_after"] < info["cost_before"]
    assert 0 < info["max_rig_shift_m"] < 0.01
    assert reports["true"]["graph_error"] == pytest.approx(info["map_cost_after"])
    assert "joint" not in reports["false"]["polish"]["bodies"]
    rms = [reports[j]["reprojection"]["rms_px"] for j in ("false", "true")]
    assert abs(rms[1] - rms[0]) < 1e-3
