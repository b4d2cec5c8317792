"""The TagSLAM regression suite's pure parts, on tiny made-up inputs (no setup is run here).

``benchmarks/tagslam_suite.py`` runs every shared setup against TagSLAM's ``reference.bag``; what
it is made of is checked here: reading a result bag (:mod:`tagslam.io.tagslam_reference`), the
comparisons (:mod:`tagslam.eval.agreement`), a run's status and timeout, ``markdown()`` and the
README block of ``benchmarks/figures.py``. The real runs are the benchmark's;
``tests/test_tagslam_data.py`` asserts the setups that run in seconds.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tagslam.core.camera import CameraModel
from tagslam.core.geometry import T_to_pos_quat, make_T, so3_exp
from tagslam.core.records import Detection
from tagslam.eval.agreement import (
    Solution,
    camera_agreement,
    corner_errors,
    shared_reprojection,
    tag_agreement,
    track_agreement,
)
from tagslam.eval.metrics import tag_corner_points
from tagslam.io.results import calibrated_extrinsics
from tagslam.io.tagslam_reference import (
    Reference,
    frame_in_map,
    read_reference,
    reference_cameras,
    reference_tag_poses,
    reference_tags,
    reference_trajectory,
)

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))  # the scripts import their siblings (provenance)
import figures  # noqa: E402 - benchmarks/ is not a package: its folder goes on the path first

suite = figures.load_script("benchmarks/tagslam_suite.py")


def T_at(x: float, y: float = 0.0, z: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    return make_T(so3_exp([0.0, 0.0, np.radians(yaw_deg)]), [x, y, z])


# --- reading TagSLAM's result ------------------------------------------------------------------


def test_frames_compose_up_to_the_map_and_tags_name_their_body():
    ref = Reference(
        transforms={
            "lab": ("map", T_at(1.0)),
            "tag_3": ("lab", T_at(0.0, 2.0)),
            "tag_x": ("lab", T_at(5.0)),  # not a tag frame
            "rig": ("map", T_at(0.0, 0.0, 1.0)),
            "cam0": ("rig", T_at(0.1)),
            "tag_9": ("nowhere", T_at(1.0)),  # not connected to the map
        }
    )
    T_map_tag = frame_in_map(ref, "tag_3")
    assert T_map_tag is not None and np.allclose(T_map_tag, T_at(1.0, 2.0))
    assert frame_in_map(ref, "tag_9") is None
    tags = reference_tags(ref)
    assert list(tags) == [3] and tags[3][0] == "lab"
    assert reference_cameras(ref, ["cam0", "cam1"]) == {"cam0": ref.transforms["cam0"]}


def _write_result_bag(path: Path) -> None:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    tf_msg = "geometry_msgs/TransformStamped[] transforms\n"
    ts.register(get_types_from_msg(tf_msg, "tf2_msgs/msg/TFMessage"))
    m = lambda name, **kw: ts.types[name](**kw)  # noqa: E731

    def header(ns: int, frame: str) -> Any:
        t = m("builtin_interfaces/msg/Time", sec=ns // 10**9, nanosec=ns % 10**9)
        return m("std_msgs/msg/Header", seq=0, stamp=t, frame_id=frame)

    def tf(ns: int, parent: str, child: str, x: float) -> Any:
        q = m("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0)
        v = m("geometry_msgs/msg/Vector3", x=x, y=0.0, z=0.0)
        return m(
            "geometry_msgs/msg/TransformStamped",
            header=header(ns, parent),
            child_frame_id=child,
            transform=m("geometry_msgs/msg/Transform", translation=v, rotation=q),
        )

    with Writer(path) as w:
        c_tf = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=ts)
        c_odom = w.add_connection("/tagslam/odom/body_rig", "nav_msgs/msg/Odometry", typestore=ts)
        for k in range(3):
            ns = (100 + k) * 10**9
            frames = [("map", "lab", 1.0), ("lab", "tag_4", 0.5), ("map", "rig", float(k))]
            msg = m("tf2_msgs/msg/TFMessage", transforms=[tf(ns, *f) for f in frames])
            w.write(c_tf, ns, ts.serialize_ros1(msg, "tf2_msgs/msg/TFMessage"))
            pose = m(
                "geometry_msgs/msg/Pose",
                position=m("geometry_msgs/msg/Point", x=float(k), y=0.0, z=0.0),
                orientation=m("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0),
            )
            cov = np.zeros(36)
            odom = m(
                "nav_msgs/msg/Odometry",
                header=header(ns, "map"),
                child_frame_id="rig",
                pose=m("geometry_msgs/msg/PoseWithCovariance", pose=pose, covariance=cov),
                twist=m(
                    "geometry_msgs/msg/TwistWithCovariance",
                    twist=m(
                        "geometry_msgs/msg/Twist",
                        linear=m("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0),
                        angular=m("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0),
                    ),
                    covariance=cov,
                ),
            )
            w.write(c_odom, ns, ts.serialize_ros1(odom, "nav_msgs/msg/Odometry"))


def test_a_result_bag_gives_its_tree_and_each_bodys_track(tmp_path):
    bag = tmp_path / "reference.bag"
    _write_result_bag(bag)
    ref = read_reference(bag)
    assert set(ref.tracks) == {"rig"}
    stamps, T = ref.tracks["rig"]
    assert np.allclose(stamps, [100, 101, 102]) and np.allclose(T[:, 0, 3], [0, 1, 2])
    assert np.allclose(ref.transforms["rig"][1][0, 3], 2.0)  # the last value of each transform
    assert np.allclose(reference_tag_poses(bag)[4][:3, 3], [1.5, 0, 0])
    traj = reference_trajectory(bag, "rig")
    assert traj is not None and len(traj[0]) == 3
    assert reference_trajectory(bag, "cube") is None


# --- the comparisons ---------------------------------------------------------------------------


def test_tags_agree_apart_from_those_with_a_prior_and_name_the_missing():
    ref = {1: T_at(0.0), 2: T_at(1.0), 3: T_at(2.0), 4: T_at(3.0)}
    est = {1: T_at(0.0), 2: T_at(1.01), 3: T_at(2.0, 0.03, yaw_deg=2.0), 7: T_at(9.0)}
    got = tag_agreement(est, ref, prior=[1])
    assert got["missing"] == [4] and got["free"] == 2 and got["prior"] == 1
    assert got["median_m"] == pytest.approx(0.02) and got["max_m"] == pytest.approx(0.03)
    assert got["rot_max_deg"] == pytest.approx(2.0) and got["prior_max_m"] == pytest.approx(0.0)
    none = tag_agreement({}, ref)
    assert none["median_m"] is None and none["missing"] == [1, 2, 3, 4]


def test_cameras_and_tracks_agree_per_camera_and_per_stamp():
    cams = camera_agreement({"cam0": T_at(0.1)}, {"cam0": T_at(0.12, yaw_deg=1.0), "cam1": T_at(0)})
    assert cams["missing"] == ["cam1"] and cams["max_m"] == pytest.approx(0.02)
    assert cams["max_deg"] == pytest.approx(1.0)
    t_ref = np.arange(4.0)
    T_ref = np.stack([T_at(x) for x in t_ref])
    t_est = np.array([1.0, 2.0, 3.0, 7.0])  # three of the reference's stamps, one other
    T_est = np.stack([T_at(1.0), T_at(2.03), T_at(3.04), T_at(0.0)])
    got = track_agreement(t_est, T_est, t_ref, T_ref)
    assert got["poses"] == 3 and got["coverage"] == pytest.approx(0.75)
    assert got["rms_m"] == pytest.approx(np.sqrt((0.03**2 + 0.04**2) / 3))
    assert got["max_m"] == pytest.approx(0.04)


def test_a_calibrated_camera_is_compared_at_the_runs_estimate_not_the_inputs():
    """The suite scores a camera the run calibrated at report.json's T_robot_cam (the input's
    extrinsic of such a camera is only where it started)."""
    T = T_at(0.25, yaw_deg=30.0)
    position, quat_xyzw = T_to_pos_quat(T)
    pose = {"position": list(position), "orientation": list(quat_xyzw)}
    report = {
        "cameras": {
            "cam0": {"calibrated": False},
            "cam1": {"calibrated": True, "T_robot_cam": pose},
        }
    }
    got = calibrated_extrinsics(report)
    assert list(got) == ["cam1"]
    np.testing.assert_allclose(got["cam1"], T, atol=1e-12)
    assert calibrated_extrinsics({}) == {}


def _camera() -> CameraModel:
    return CameraModel("cam0", 640, 480, 500.0, 500.0, 320.0, 240.0)


def _seen(sol: Solution, frame: int, tag: int) -> Detection:
    """A detection of ``tag`` in ``frame`` exactly where ``sol`` projects it."""
    cam = sol.cameras["cam0"]
    T_cam_world = np.linalg.inv(sol.T_world_robot[frame] @ cam.T_robot_cam)
    T_wt, size = sol.tags[tag]
    p = tag_corner_points(T_wt, size) @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    return Detection(frame, tag, cam.project(p)[0], "cam0")


def test_both_solutions_are_scored_on_the_same_corners_only():
    cam = _camera()
    ours = Solution(
        {0: np.eye(4), 1: T_at(0.1)},
        {5: (T_at(0.0, 0.0, 2.0), 0.2), 6: (T_at(0.3, 0.0, 2.0), 0.2)},
        {"cam0": cam},
    )
    # TagSLAM's: tag 5 2 cm off, no tag 6, no frame 1
    theirs = Solution({0: np.eye(4)}, {5: (T_at(0.02, 0.0, 2.0), 0.2)}, {"cam0": cam})
    dets = [_seen(ours, 0, 5), _seen(ours, 0, 6), _seen(ours, 1, 5)]
    e = corner_errors(dets, theirs)
    assert np.isfinite(e[0]).all() and np.isnan(e[1:]).all()
    got = shared_reprojection(dets, {"tagslam": ours, "reference": theirs})
    assert got["detections"] == 1 and got["corners"] == 4
    assert got["tagslam"]["rms_px"] == pytest.approx(0.0, abs=1e-9)
    # 2 cm at 2 m with f = 500 px: 5 px at every corner
    assert got["reference"]["rms_px"] == pytest.approx(5.0, rel=1e-6)
    # tagslam's RMS less TagSLAM's, its 95 % interval over the one detection resampled
    assert got["difference_interval_px"] == pytest.approx((-5.0, -5.0), rel=1e-6)
    empty = shared_reprojection([], {"tagslam": ours})
    assert empty["corners"] == 0 and empty["tagslam"]["rms_px"] is None


def test_a_moving_bodys_tags_are_projected_at_their_frames_pose():
    """``frame_tags`` (a moving body's tag per frame) win over the static ``tags``."""
    cam = _camera()
    static = Solution({0: np.eye(4), 1: np.eye(4)}, {5: (T_at(0.0, 0.0, 2.0), 0.2)}, {"cam0": cam})
    dets = [_seen(static, 0, 5), _seen(static, 1, 5)]
    moved = dataclasses.replace(static, frame_tags={(1, 5): (T_at(0.02, 0.0, 2.0), 0.2)})
    e = corner_errors(dets, moved)
    assert np.allclose(e[0], 0.0) and np.allclose(e[1], 5.0)


def test_with_amnesia_only_the_last_graphs_frame_is_compared():
    """TagSLAM's result under ``amnesia`` holds the tags of its last graph (the last frame's):
    earlier frames are left out of the comparison, without amnesia none is."""
    dets = [Detection(f, 5, np.zeros((4, 2)), "cam0") for f in (3, 7, 7, 9)]
    T_ref = {3: np.eye(4), 7: np.eye(4)}  # TagSLAM's poses: frame 9 has none
    got = suite.last_graph(dets, {"bodies": {"amnesia": True}}, T_ref)
    assert [d.frame for d in got] == [7, 7]
    assert suite.last_graph(dets, {"bodies": {"amnesia": False}}, T_ref) == dets
    assert suite.last_graph(dets, {}, T_ref) == dets


# --- the runs and their table ------------------------------------------------------------------


def test_a_run_is_ok_unsupported_or_failed():
    msg = (
        "tagslam: error: x (a moving body with tags) is not implemented; rerun with "
        "--allow-unsupported to run without them"
    )
    assert suite.status_of(0, "", False) == suite.OK
    assert suite.status_of(2, msg, False) == suite.UNSUPPORTED
    assert suite.status_of(2, msg, True) == suite.FAILED  # already allowed: a failure
    assert suite.status_of(2, "tagslam: error: singular", False) == suite.FAILED


def test_a_run_past_its_timeout_is_killed_and_recorded(tmp_path):
    got = suite.run_tagslam(tmp_path / "no_setup", tmp_path / "out", False, timeout_s=0.01)
    assert got["status"] == suite.TIMEOUT and "0.01 s" in got["message"]


def _comparison(median_m: float) -> dict[str, Any]:
    return {
        "tags": {
            "reference": 5,
            "missing": [9],
            "free": 3,
            "median_m": median_m,
            "max_m": 0.031,
            "rot_max_deg": 0.4,
            "prior": 1,
            "prior_max_m": 0.0001,
            "moving": 0,
        },
        "cameras": {"reference": 1, "missing": [], "cameras": {}, "max_m": 0.0, "max_deg": 0.0},
        "bodies": {
            "rig": {"estimated": True, "rms_m": 0.012, "max_m": 0.05, "coverage": 0.9},
            "cube": {"estimated": False, "reference_poses": 2},
        },
        "frames": {"frames": 100, "tagslam": 90, "reference": 95},
        "corners_used": 800,
        "reprojection": {
            "detections": 150,
            "corners": 600,
            "tagslam": {"rms_px": 0.41, "median_px": 0.3},
            "reference": {"rms_px": 0.39, "median_px": 0.31},
        },
        "reprojection_kept": {
            "detections": 140,
            "corners": 560,
            "tagslam": {"rms_px": 0.35, "median_px": 0.3},
            "reference": {"rms_px": 0.37, "median_px": 0.31},
        },
    }


def made_up_results() -> dict[str, Any]:
    stop = (
        "tagslam: error: test_4/tagslam.yaml: bodies.wand (a moving body with tags) is not "
        "implemented; rerun with --allow-unsupported to run without them"
    )
    return {
        "timeout_s": 300.0,
        "skipped": [],
        "rows": [
            {
                "setup": "test_1",
                "set": "tagslam_test",
                "runs": [
                    {
                        "mode": "default",
                        "status": "ok",
                        "message": "",
                        "wall_s": 1.7,
                        "comparison": _comparison(0.0042),
                    }
                ],
            },
            {
                "setup": "test_4",
                "set": "tagslam_more",
                "runs": [
                    {"mode": "default", "status": "unsupported", "message": stop, "wall_s": 0.6},
                    {
                        "mode": "allow_unsupported",
                        "status": "ok",
                        "message": "",
                        "wall_s": 2.5,
                        "comparison": {"error": "ResultError: no tags"},
                    },
                ],
            },
            {
                "setup": "test_20",
                "set": "tagslam_more",
                "runs": [
                    {
                        "mode": "default",
                        "status": "timeout",
                        "message": "killed after 300 s",
                        "wall_s": 300.2,
                    }
                ],
            },
        ],
    }


def test_markdown_has_a_row_per_run_with_the_stopped_runs_messages():
    md = suite.markdown(made_up_results())
    rows = [line for line in md.splitlines() if line.startswith("| test_")]
    assert len(rows) == 4
    assert "| 3 + 1 prior / 5 | 0.42 / 3.10 | 0.40 | 1 (9) |" in rows[0]
    assert "rig: 1.20 / 5.00 (90%); cube: not estimated" in rows[0]
    assert (
        "| 90 / 95 of 100 | 800 / 600 | 0.410 / 0.390 | 0.350 / 0.370 | 0.300 / 0.310 | 1.7 |"
        in rows[0]
    )
    assert "| test_4 | as is | unsupported |" in rows[1]
    assert "| test_4 | --allow-unsupported | ok (comparison failed) |" in rows[2]
    assert "| test_20 | as is | timeout |" in rows[3]
    assert "- test_4 (as is): tagslam: error: test_4/tagslam.yaml: bodies.wand" in md
    assert "- test_4 (--allow-unsupported): ResultError: no tags" in md
    assert "- test_20 (as is): killed after 300 s" in md


def test_the_header_names_the_runs_set_values():
    data = made_up_results()
    assert "default config, at most" in suite.markdown(data)
    data["sets"] = ["input.tagslam_sync=true"]
    assert "default config `--set input.tagslam_sync=true`, at most" in suite.markdown(data)


def test_the_readme_block_quotes_the_table_or_says_it_is_not_measured(tmp_path):
    import json

    absent = figures.tagslam_suite(figures.Results(tmp_path))
    assert "not yet" in absent and "|" not in absent
    (tmp_path / "tagslam_suite.json").write_text(json.dumps(made_up_results()))
    block = figures.tagslam_suite(figures.Results(tmp_path))
    tracks = "rig: 1.20 / 5.00 (90%); cube: not estimated"
    reproj = "0.410 / 0.390 | 0.350 / 0.370"
    row = f"| test_1 | ok | 0.42 / 3.10 | 1 (9) | 0.00 / 0.00 | {tracks} | {reproj} | 1.7 |"
    assert row in block
    assert "| test_4 | unsupported; with --allow-unsupported: ok (comparison failed) |" in block


SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "tagslam_test"


@pytest.mark.skipif(not (SHARED / "test_2").is_dir(), reason="the shared TagSLAM data is absent")
def test_a_setup_runs_again_on_tagslams_frames_only_where_its_synchroniser_drops_some(tmp_path):
    """test_2's 333 frames without both cameras' messages: a second run on TagSLAM's frames;
    test_1 (one camera): none, so no second run. The runs' frame counts from their reports."""
    import json

    for name, frames in (("test_2", 1111), ("test_1", 269)):
        (tmp_path / name).mkdir()
        report = {"counts": {"frames": frames}}
        (tmp_path / name / "report.json").write_text(json.dumps(report))
    assert suite.sync_drops_frames(SHARED / "test_2", tmp_path / "test_2")
    assert not suite.sync_drops_frames(SHARED / "test_1", tmp_path / "test_1")
    data = made_up_results()
    data["rows"][0]["runs"].append(dict(data["rows"][0]["runs"][0], mode="tagslam_sync"))
    assert "| test_1 | TagSLAM's frames | ok |" in suite.markdown(data)


def test_the_readme_gives_the_run_on_tagslams_frames_a_row_of_its_own(tmp_path):
    import json

    data = made_up_results()
    sync = dict(data["rows"][0]["runs"][0], mode="tagslam_sync", wall_s=0.9)
    data["rows"][0]["runs"].append(sync)
    (tmp_path / "tagslam_suite.json").write_text(json.dumps(data))
    block = figures.tagslam_suite(figures.Results(tmp_path))
    assert "| test_1 | ok | 0.42 / 3.10 |" in block  # the run as is, not the last
    assert "| test_1, TagSLAM's frames | ok | 0.42 / 3.10 |" in block
    assert (
        "--allow-unsupported"
        not in block.split("| test_1, TagSLAM's frames")[0].split("| test_1 |")[1]
    )


@pytest.mark.skipif(not (SHARED / "test_22").is_dir(), reason="the shared TagSLAM data is absent")
def test_a_setup_runs_again_with_tagslams_odometry_pairing_only_where_its_rig_has_a_topic():
    """test_22's rig has an odometry topic (/camera/odom/sample): a run with TagSLAM's pairing;
    test_1 and test_7 (no odometry topic): none."""
    assert suite.has_odometry_topic(SHARED / "test_22")
    assert not suite.has_odometry_topic(SHARED / "test_1")
    assert not suite.has_odometry_topic(SHARED / "test_7")
    data = made_up_results()
    data["rows"][0]["runs"].append(dict(data["rows"][0]["runs"][0], mode="tagslam_pairing"))
    assert "| test_1 | TagSLAM's odometry pairing | ok |" in suite.markdown(data)


def test_the_readme_block_gives_the_run_as_is_first_and_the_pairing_run_labelled(tmp_path):
    """A pairing run (test_22's) is a row of its own, named, under the run as is."""
    import json

    data = made_up_results()
    first = data["rows"][0]["runs"][0]
    data["rows"][0]["runs"].append(dict(first, mode="tagslam_pairing", wall_s=9.9))
    (tmp_path / "tagslam_suite.json").write_text(json.dumps(data))
    block = figures.tagslam_suite(figures.Results(tmp_path))
    assert "| test_1 | ok | 0.42 / 3.10 |" in block
    assert "| test_1, TagSLAM's odometry pairing | ok |" in block
    assert block.index("| test_1 | ok") < block.index("| test_1, TagSLAM's odometry pairing")
