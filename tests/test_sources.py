"""Recordings as input: the same simulated run from its folder and from ROS1, ROS2 and MCAP bags."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from bag_writer import write_sequence_bag
from conftest import one_line_error, run_cli
from tagslam.core.geometry import local
from tagslam.io.formats import read_tags_yaml, read_tum


@pytest.fixture(scope="module")
def folder_run(tmp_path_factory):
    from tagslam.sim.simulate import simulate

    root = tmp_path_factory.mktemp("src")
    seq = simulate("corridor", root / "corridor", seed=4, frames=160, detections_only=True)
    out = root / "from-folder"
    assert run_cli("-q", "optimize", seq, "--out", out, "--no-progress", "--no-plots") == 0
    return seq, out


@pytest.mark.parametrize("kind", ["ros1", "ros2-sqlite3", "ros2-mcap", "mcap"])
def test_bag_gives_the_same_estimates_as_the_folder(folder_run, tmp_path, kind):
    seq, ref = folder_run
    if kind == "mcap":  # rosbags writes MCAP inside a ROS2 folder; the file stands alone too
        bag = tmp_path / "run.mcap"
        shutil.copy(
            next(write_sequence_bag(seq, tmp_path / "mcap_bag", "ros2-mcap").glob("*.mcap")), bag
        )
    else:
        bag = write_sequence_bag(seq, tmp_path / ("run.bag" if kind == "ros1" else "run_bag"), kind)
    out = tmp_path / "from-bag"
    size = json.loads(
        json.dumps(__import__("yaml").safe_load((seq / "sequence.yaml").read_text()))
    )["tags"]["size"]
    assert (
        run_cli(
            "-q", "optimize", bag, "--tag-size", size, "--out", out, "--no-progress", "--no-plots"
        )
        == 0
    )
    a, b = read_tags_yaml(ref / "tags.yaml"), read_tags_yaml(out / "tags.yaml")
    assert sorted(a) == sorted(b)
    for tid in a:  # same corners, camera, extrinsic and odometry: the same answer
        assert np.abs(local(a[tid].T_world_tag, b[tid].T_world_tag)).max() < 1e-6, tid
    sa, Ta = read_tum(ref / "trajectory.tum")
    sb, Tb = read_tum(out / "trajectory.tum")
    assert len(sa) == len(sb) and np.allclose(sb - sb[0], sa - sa[0], atol=1e-6)
    assert np.abs(Ta[:, :3, 3] - Tb[:, :3, 3]).max() < 1e-6
    report = json.loads((out / "report.json").read_text())
    assert report["timings"]["detection_source"] == "recorded"


def test_bag_without_usable_topics_lists_what_it_has(tmp_path, capsys, folder_run):
    seq, _ = folder_run
    bag = write_sequence_bag(seq, tmp_path / "run.bag", "ros1")
    assert (
        run_cli(
            "optimize",
            bag,
            "--set",
            "input.tag_topics=[/nope]",
            "--tag-size",
            0.16,
            "--out",
            tmp_path / "o",
        )
        == 2
    )
    err = one_line_error(capsys)
    assert (
        "no tag detection topic '/nope'" in err
        and "/cam0/tags (apriltag_msgs/msg/ApriltagArrayStamped)" in err
    )
    assert not (tmp_path / "o").exists()


def test_bag_without_tag_size_names_the_tag(tmp_path, capsys, folder_run):
    seq, _ = folder_run
    bag = write_sequence_bag(seq, tmp_path / "run.bag", "ros1")
    assert run_cli("optimize", bag, "--out", tmp_path / "o", "--no-progress") == 2
    assert "tag" in one_line_error(capsys)


def test_inspect_a_bag(tmp_path, capsys, folder_run):
    seq, _ = folder_run
    bag = write_sequence_bag(seq, tmp_path / "run.bag", "ros1")
    assert run_cli("inspect", bag) == 0
    out = capsys.readouterr().out
    assert "/cam0/tags" in out and "tagslam would use" in out and "odometry yes" in out


def test_group_stamps_exact_and_approximate():
    from tagslam.io.sources import group_stamps

    stamps = [1.0, 1.0, 1.01, 2.0, 2.004, 3.0]
    assert group_stamps(stamps, 0.0) == [[0, 1], [2], [3], [4], [5]]
    assert group_stamps(stamps, 0.02) == [[0, 1, 2], [3, 4], [5]]


def test_a_bags_pose_track_is_kept_and_compared(folder_run, tmp_path, capsys):
    """The paper's comparison: AMCL's /amcl_pose beside tagslam, against the truth."""
    seq, _ = folder_run
    bag = write_sequence_bag(seq, tmp_path / "run.bag", "ros1", amcl_sigma_m=0.05)
    out = tmp_path / "res"
    assert (
        run_cli(
            "-q", "optimize", bag, "--tag-size", 0.16, "--out", out, "--no-progress", "--no-plots"
        )
        == 0
    )
    baseline = out / "baseline_amcl_pose.tum"
    assert baseline.is_file()
    # the bag's stamps are offset by its epoch; the truth of the folder is not: shift it
    gt = tmp_path / "gt"
    gt.mkdir()
    st, T = read_tum(seq / "groundtruth" / "trajectory.tum")
    from tagslam.io.formats import write_tum

    write_tum(gt / "trajectory.tum", st + 1_700_000_000, T)
    cmp_dir = tmp_path / "cmp"
    assert run_cli("compare", out, baseline, "--groundtruth", gt, "--out", cmp_dir) == 0
    rows = {m["method"]: m for m in json.loads((cmp_dir / "compare.json").read_text())["methods"]}
    assert set(rows) == {"isam2", "amcl_pose"}
    assert rows["amcl_pose"]["alignment"] == "se3_trajectory"
    assert 0.04 < rows["amcl_pose"]["ate"]["rmse_m"] < 0.10  # 5 cm per axis in x, y: ~7 cm
    assert rows["isam2"]["ate"]["rmse_m"] < rows["amcl_pose"]["ate"]["rmse_m"]
    capsys.readouterr()


def test_two_tag_topics_with_one_stamp_are_one_rig_frame(folder_run, tmp_path):
    """Two cameras' detection topics with the same header stamps: one frame each stamp, one
    robot pose, each camera with its own extrinsic from /tf_static. Here cam1 is a copy of cam0
    (same mount), so the map must be the single camera's."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag1 import Writer

    seq, _ = folder_run
    single = write_sequence_bag(seq, tmp_path / "one.bag", "ros1")
    rig = tmp_path / "rig.bag"
    with AnyReader([single]) as r, Writer(rig) as w:
        conns = {}
        for c in r.connections:
            conns[c.topic] = w.add_connection(
                c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest
            )
            if c.topic in ("/cam0/tags", "/cam0/camera_info"):
                twin = c.topic.replace("cam0", "cam1")
                conns[twin] = w.add_connection(
                    twin, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest
                )
        for c, t, raw in r.messages():
            w.write(conns[c.topic], t, raw)
            if c.topic in ("/cam0/tags", "/cam0/camera_info"):
                w.write(conns[c.topic.replace("cam0", "cam1")], t, raw)
    out1, out2 = tmp_path / "o1", tmp_path / "o2"
    for bag, out in ((single, out1), (rig, out2)):
        assert (
            run_cli(
                "-q",
                "optimize",
                bag,
                "--tag-size",
                0.16,
                "--out",
                out,
                "--no-progress",
                "--no-plots",
                "--set",
                "odometry.use=false",
            )
            == 0
        )
    r1, r2 = (json.loads((o / "report.json").read_text()) for o in (out1, out2))
    assert r2["counts"]["frames"] == r1["counts"]["frames"]  # the twin messages joined their frames
    assert r2["counts"]["observations_used"] == 2 * r1["counts"]["observations_used"]
    a, b = read_tags_yaml(out1 / "tags.yaml"), read_tags_yaml(out2 / "tags.yaml")
    for tid in a:  # the same corners twice: the same maximum-likelihood map (to LM's tolerance)
        assert np.abs(local(a[tid].T_world_tag, b[tid].T_world_tag)).max() < 2e-4, tid


def test_ids_outside_the_family_are_skipped_with_a_warning(folder_run, tmp_path, caplog):
    import logging

    from tagslam.core.config import load_config
    from tagslam.io.sources import SourceOptions, open_source

    seq, _ = folder_run
    copy = tmp_path / "seq"
    shutil.copytree(seq, copy)
    lines = (copy / "detections.csv").read_text().splitlines()
    first = lines[1].split(",")
    lines.append(",".join([first[0], "9999", *first[2:]]))  # tag36h11 has 587 ids
    (copy / "detections.csv").write_text("\n".join(lines) + "\n")
    bag = write_sequence_bag(copy, tmp_path / "run.bag", "ros1")
    with caplog.at_level(logging.WARNING):
        s, _ = open_source(bag, load_config("default"), SourceOptions(tag_size=0.16))
    assert s.detections is not None
    assert all(d.tag_id != 9999 for ds in s.detections.values() for d in ds)
    assert any(
        "not in tag36h11" in r.getMessage() and "9999 (1x)" in r.getMessage()
        for r in caplog.records
    )


def test_a_moving_bodys_odometry_topic_is_not_taken_for_the_rigs(tmp_path, folder_run):
    """A bag's only odometry topic is the rig's by default, unless a moving body names it as
    its own (``bodies.moving[].odometry_topic``): then the rig has none."""
    import dataclasses

    from tagslam.core.bodies import MovingBodyConfig
    from tagslam.core.config import Config
    from tagslam.io.bags import inspect_bag
    from tagslam.io.sources import _odometry

    seq, _ = folder_run
    bag = write_sequence_bag(seq, tmp_path / "run.bag", "ros1")
    info, cfg = inspect_bag(bag), Config()
    assert _odometry(bag, info, cfg, None) is not None
    body = MovingBodyConfig(name="cube", odometry_topic="/odom")
    cfg = dataclasses.replace(cfg, bodies=dataclasses.replace(cfg.bodies, moving=[body]))
    assert _odometry(bag, info, cfg, None) is None
