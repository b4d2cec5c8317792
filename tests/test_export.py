"""TagSLAM's files in every result folder, read back by tagslam's TagSLAM readers, and
``tagslam export`` read back by rosbags (a short detections-only corridor, isam2)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from conftest import one_line_error, run_cli
from tagslam.core.geometry import T_from_pos_quat, inv_T, make_T, so3_exp
from tagslam.io.bodies import (
    FIXED_SIGMA,
    CameraPose,
    format_camera_poses,
    read_result_layout,
)
from tagslam.io.calibration import read_camera_poses
from tagslam.io.formats import read_tum, write_yaml
from tagslam.io.tagslam_reference import reference_tag_poses, reference_trajectory
from tagslam.io.tagslam_setup import read_bodies_yaml, read_tagslam_setup


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    from tagslam.core.config import load_config
    from tagslam.io.sequence import read_sequence
    from tagslam.pipeline.optimize import optimize
    from tagslam.sim.simulate import simulate

    root = tmp_path_factory.mktemp("export")
    seq_dir = simulate("corridor", root / "corridor", seed=4, frames=50, detections_only=True)
    return optimize(read_sequence(seq_dir), load_config("default"), out=root / "r", plots=False)


def test_every_tagslam_file_is_written_and_the_report_names_the_bodies(result):
    out = result.out
    for name in ("camera_poses.yaml", "poses.yaml", "bodies/rig.tum", "error_map.txt"):
        assert (out / name).is_file(), name
    assert result.report["bodies"] == {
        "rig": "rig",
        "static": ["world"],
        "dynamic": ["rig"],
        "cameras": {c.name: "rig" for c in result.sequence.cameras},
    }
    assert (out / "bodies/rig.tum").read_text() == (out / "trajectory.tum").read_text()


def test_camera_poses_read_back_by_the_tagslam_reader(result):
    poses = read_camera_poses(result.out / "camera_poses.yaml")
    assert set(poses) == {c.name for c in result.sequence.cameras}
    for cam in result.sequence.cameras:
        T, cov = poses[cam.name]
        assert np.allclose(T, cam.T_robot_cam, atol=1e-8)
        assert cov is not None and np.allclose(cov, FIXED_SIGMA**2 * np.eye(6), rtol=1e-6)


def test_a_marginal_goes_into_R_and_comes_back(tmp_path):
    rng = np.random.default_rng(1)
    A = rng.normal(size=(6, 6)) * 1e-2
    cov = A @ A.T + 1e-6 * np.eye(6)
    T = make_T(so3_exp([0.3, -2.0, 1.1]), [0.1, -0.2, 0.3])
    path = tmp_path / "camera_poses.yaml"
    path.write_text(format_camera_poses([CameraPose("cam1", "rig", T, cov)]))
    T_back, cov_back = read_camera_poses(path)["cam1"]
    assert np.allclose(T_back, T, atol=1e-8)
    assert cov_back is not None and np.allclose(cov_back, cov, rtol=1e-6, atol=1e-12)
    # TagSLAM's R: upper triangular, written column by column as TagSLAM reads it back
    R = np.array(yaml.safe_load(path.read_text())["cam1"]["pose"]["R"]).reshape(6, 6, order="F")
    assert np.allclose(np.tril(R, -1), 0.0)


def test_poses_yaml_read_back_by_the_tagslam_reader(result):
    bodies = read_bodies_yaml(result.out / "poses.yaml")
    assert list(bodies) == ["world", "rig"]
    world = bodies["world"]
    assert world.is_static and world.pose is not None and not bodies["rig"].is_static
    T_world_body = world.pose[0]
    tags = {tid: pose for tid, _, pose in world.tags}
    assert set(tags) == set(result.estimates.tags)
    for tid, est in result.estimates.tags.items():
        pose = tags[tid]
        assert pose is not None
        assert np.allclose(T_world_body @ pose[0], est.T_world_tag, atol=1e-8)
        assert est.covariance is not None
        assert pose[1] == pytest.approx(np.sqrt(np.diag(est.covariance)[3:]).max(), rel=1e-5)


def test_a_result_dropped_into_a_tagslam_setup_gives_the_same_map_and_cameras(result, tmp_path):
    """The TagSLAM user's round trip: poses.yaml's bodies as tagslam.yaml's, camera_poses.yaml as
    is; tagslam's TagSLAM setup reader gives the result's map as known tags."""
    cam = result.sequence.camera
    doc = yaml.safe_load((result.out / "poses.yaml").read_text())
    write_yaml(tmp_path / "tagslam.yaml", {"default_body": "world", **doc})
    poses = (result.out / "camera_poses.yaml").read_text()  # TagSLAM names cameras camN
    (tmp_path / "camera_poses.yaml").write_text(poses.replace(f"{cam.name}:", "cam0:"))
    kalibr = {
        "camera_model": "pinhole",
        "intrinsics": [cam.fx, cam.fy, cam.cx, cam.cy],
        "distortion_model": cam.distortion_model,
        "distortion_coeffs": list(cam.distortion[:4]),
        "resolution": [cam.width, cam.height],
        "tagtopic": "/cam0/tags",
        "rig_body": "rig",
    }
    write_yaml(tmp_path / "cameras.yaml", {"cam0": kalibr})
    (tmp_path / "detections.bag").write_bytes(b"")  # found, never opened by the reader
    setup = read_tagslam_setup(tmp_path, allow_unsupported=True)
    assert np.allclose(setup.cameras[0].T_robot_cam, cam.T_robot_cam, atol=1e-8)
    known = {k["id"]: k for k in setup.config["tags"]["known"]}
    assert set(known) == set(result.estimates.tags)
    for tid, est in result.estimates.tags.items():
        k = known[tid]
        T = T_from_pos_quat(np.array(k["position"]), np.array(k["orientation"]))
        assert np.allclose(T, est.T_world_tag, atol=1e-8)


def test_error_map_has_tagslams_layout_smallest_first(result):
    lines = (result.out / "error_map.txt").read_text().splitlines()
    row = re.compile(r"^ *\d+\.\d{3} \d+\.\d{9}  proj:\S+-tag:\d+$")
    assert lines and all(row.match(line) for line in lines), lines[:3]
    errors = [float(line.split()[0]) for line in lines]
    assert errors == sorted(errors)
    assert len(lines) == len(result.factor_errors) >= len(result.estimates.T_world_robot)
    # the same corners as the report's reprojection error: every detection of a placed frame
    rms = [r.rms_px for r in result.factor_errors]
    assert np.sqrt(np.mean(np.square(rms))) == pytest.approx(
        result.report["reprojection"]["rms_px"], rel=1e-9
    )


def test_writing_a_result_again_replaces_its_bodies_folder(result, tmp_path):
    from tagslam.pipeline.results import write_result

    out = tmp_path / "again"
    write_result(result, out, plots=False)
    (out / "bodies" / "stale.tum").write_text("# left from an older run\n")
    write_result(result, out, plots=False)
    assert sorted(p.name for p in (out / "bodies").iterdir()) == ["rig.tum"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize("fmt", ["ros1", "ros2", "mcap"])
def test_export_bag_read_back_by_rosbags(result, fmt, tmp_path, capsys):
    from rosbags.highlevel import AnyReader

    out = tmp_path / ("out.bag" if fmt == "ros1" else "out")
    assert run_cli("export", result.out, "--format", fmt, "--out", out) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    stamps, T_rig = read_tum(result.out / "trajectory.tum")
    with AnyReader([out]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        assert counts == {
            "/tf_static": 1,
            "/tf": len(stamps),
            "/tagslam/odom/body_rig": len(stamps),
        }
        odom = [c for c in reader.connections if c.topic == "/tagslam/odom/body_rig"]
        _, ns, raw = next(iter(reader.messages(connections=odom)))
        msg: Any = reader.deserialize(raw, odom[0].msgtype)
        p = msg.pose.pose.position
        assert ns == round(stamps[0] * 1e9)
        assert (msg.header.frame_id, msg.child_frame_id) == ("map", "rig")
        assert np.allclose([p.x, p.y, p.z], T_rig[0][:3, 3], atol=1e-9)
        static = [c for c in reader.connections if c.topic == "/tf_static"]
        _, _, raw = next(iter(reader.messages(connections=static)))
        tf: Any = reader.deserialize(raw, static[0].msgtype)
        frames = {(t.header.frame_id, t.child_frame_id) for t in tf.transforms}
    tag_frames = {("world", f"tag_{t}") for t in result.estimates.tags}
    cams = {("rig", c.name) for c in result.sequence.cameras}
    assert frames == {("map", "world")} | tag_frames | cams
    # tagslam's readers of TagSLAM's reference.bag read the export the same way
    tags = reference_tag_poses(out)
    for tid, est in result.estimates.tags.items():
        assert np.allclose(tags[tid], est.T_world_tag, atol=1e-8)
    got = reference_trajectory(out)
    assert got is not None and np.allclose(got[1], T_rig, atol=1e-8)


def test_export_apriltag_bundle_is_relative_to_its_master_tag(result, tmp_path):
    out = tmp_path / "bundle.yaml"
    master = max(result.estimates.tags)
    assert (
        run_cli(
            "export", result.out, "--format", "apriltag-bundle", "--out", out, "--master", master
        )
        == 0
    )
    (bundle,) = yaml.safe_load(out.read_text())["tag_bundles"]
    assert bundle["name"] == "world"
    layout = {e["id"]: e for e in bundle["layout"]}
    assert set(layout) == set(result.estimates.tags) and bundle["layout"][0]["id"] == master
    T_w_master = result.estimates.tags[master].T_world_tag
    for tid, e in layout.items():
        T = T_from_pos_quat(
            np.array([e["x"], e["y"], e["z"]]), np.array([e["qx"], e["qy"], e["qz"], e["qw"]])
        )
        assert np.allclose(T, inv_T(T_w_master) @ result.estimates.tags[tid].T_world_tag, atol=1e-8)
        assert e["size"] == pytest.approx(result.estimates.tags[tid].size)


def test_export_bad_inputs_are_one_line_errors_and_write_nothing(
    result, tmp_path, capsys, monkeypatch
):
    assert run_cli("export", tmp_path / "missing", "--format", "ros1") == 2
    assert "missing: no such result folder" in one_line_error(capsys)
    assert run_cli("export", result.out, "--format", "ros3", "--out", tmp_path / "x") == 2
    assert "'ros3' is not one of ros1, ros2, mcap, apriltag-bundle" in one_line_error(capsys)
    taken = tmp_path / "taken.bag"
    taken.write_text("keep me")
    assert run_cli("export", result.out, "--format", "ros1", "--out", taken) == 2
    assert "exists; choose another --out or add --force" in one_line_error(capsys)
    assert taken.read_text() == "keep me"
    assert (
        run_cli(
            "export",
            result.out,
            "--format",
            "apriltag-bundle",
            "--out",
            tmp_path / "b.yaml",
            "--master",
            999,
        )
        == 2
    )
    assert f"{result.out}: tag 999 is not on body 'world'" in one_line_error(capsys)
    # a bag holds every body: --body (or --master) with a bag format is refused, not ignored
    assert run_cli("export", result.out, "--format", "ros1", "--body", "x", "--out", taken) == 2
    assert "--body and --master apply to --format apriltag-bundle, not ros1" in one_line_error(
        capsys
    )
    # an export that fails half-way leaves neither the output nor its temporary
    import tagslam.io.export as export

    def fail(layout, fmt, path):
        Path(path).write_bytes(b"half")
        raise KeyboardInterrupt

    monkeypatch.setattr(export, "write_bag", fail)
    assert run_cli("export", result.out, "--format", "ros1", "--out", taken, "--force") == 130
    assert taken.read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken.bag"]


def test_export_of_a_result_without_bodies_says_to_run_optimize_again(result, tmp_path, capsys):
    import json
    import shutil

    old = tmp_path / "old"
    shutil.copytree(result.out, old)
    report = json.loads((old / "report.json").read_text())
    del report["bodies"]
    (old / "report.json").write_text(json.dumps(report))
    assert run_cli("export", old, "--format", "ros2") == 2
    assert "no bodies" in one_line_error(capsys) and not (old / "tagslam_ros2").exists()
    layout = read_result_layout(result.out)
    assert [b.name for b in layout.static] == ["world"] and layout.rig == "rig"


def test_a_calibrated_camera_is_written_with_its_estimate_and_marginal(result, tmp_path):
    import dataclasses

    from tagslam.pipeline.results import trajectory_arrays, write_result

    T = make_T(so3_exp([0.0, 0.1, 0.0]), [0.2, 0.0, 0.0])
    cov = np.diag([1e-4, 2e-4, 3e-4, 1e-6, 2e-6, 3e-6])
    est = dataclasses.replace(
        result.estimates, extrinsics={"cam1": {"T_robot_cam": T, "covariance": cov}}
    )
    write_result(dataclasses.replace(result, estimates=est), tmp_path / "r", plots=False)
    poses = read_camera_poses(tmp_path / "r" / "camera_poses.yaml")
    assert set(poses) == {result.sequence.camera.name, "cam1"}
    assert np.allclose(poses["cam1"][0], T, atol=1e-8)
    got = poses["cam1"][1]
    assert got is not None and np.allclose(got, cov, rtol=1e-6)
    assert trajectory_arrays(result)[1].shape[0] == len(result.estimates.T_world_robot)
