"""TagSLAM's own regression data (../shared/data/tagslam_test), run as it is, against TagSLAM.

Each case is a TagSLAM setup folder: tagslam.yaml, cameras.yaml, camera_poses.yaml and a bag of
real AprilTag detections; ``reference.bag`` holds TagSLAM's result (its /tf tag poses and rig
track), a regression baseline rather than ground truth.

Both tools estimate the same maximum-likelihood problem from the same corners, so their maps
agree to millimetres where the problem is well posed. The bounds in AGREEMENT are fixed, in
centimetres, at about 2-3x the agreement measured (its comment), with a floor of 1 mm for the
cases that agree to rounding. Tags with a prior in the setup are held by it in both tools: they
are reported apart (``prior``) and never counted as agreement.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from conftest import shared_data
from tagslam.cli.main import main
from tagslam.core.geometry import rotation_angle
from tagslam.io.formats import read_tags_yaml, read_tum

# case -> the shared set it is in (tagslam_more's bags are bz2: read through the user's cache);
# of tagslam_more only the setups that run in seconds and need no moving bodies (test_24, with
# its boards: tests/test_boards.py)
CASES = {
    "test_1": "tagslam_test",
    "test_2": "tagslam_test",
    "test_7": "tagslam_test",
    "test_16": "tagslam_test",
    "test_22": "tagslam_test",
    "test_21": "tagslam_more",
}


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str], tuple[Path, Path]]:
    """``results(case)``: the setup folder and tagslam's result folder (run once per case)."""
    root = tmp_path_factory.mktemp("tagslam_test")
    done: dict[str, tuple[Path, Path]] = {}

    def get(case: str) -> tuple[Path, Path]:
        if case not in done:
            src, dst = shared_data(CASES[case], case), root / case
            assert main(["-q", "optimize", str(src), "--out", str(dst), "--no-progress"]) == 0
            done[case] = (src, dst)
        return done[case]

    return get


@pytest.mark.parametrize("case", list(CASES))
def test_every_case_runs_and_maps_every_reference_tag(results, case):
    from tagslam.io.tagslam_reference import reference_bag, reference_tag_poses

    src, dst = results(case)
    report = json.loads((dst / "report.json").read_text())
    assert report["map_frame"] == "known_tags"
    ref_bag = reference_bag(src)
    assert ref_bag is not None
    ref = reference_tag_poses(ref_bag)
    est = read_tags_yaml(dst / "tags.yaml")
    assert set(ref) <= set(est), sorted(set(ref) - set(est))
    c = report["counts"]  # every frame in which a camera with an extrinsic saw a tag has a pose
    assert c["frames_with_pose"] >= 0.95 * (c["frames"] - c["frames_without_tags"]), c


# case -> bounds on the tags without a prior: median and max position difference (m), max rotation
# (deg); the rig trajectory's RMS position difference (m) over the frames both have, and at least
# this share of TagSLAM's frames with a pose (coverage; measured test_2 and test_7 1.0 with their
# cameras missing from camera_poses.yaml calibrated, 0.74 and 0.39 when they were left out;
# the others over 0.95)
AGREEMENT: dict[str, dict[str, float]] = {
    # measured: 0.00 / 0.00 cm, 0.00 deg; trajectory 0.00 cm (0.00 / 0.01 cm, 0.02 cm with the
    # huber kernel TagSLAM does not have)
    "test_1": {
        "median": 0.001,
        "max": 0.001,
        "rot_deg": 0.2,
        "trajectory": 0.005,
        "coverage": 0.95,
    },
    # measured: 0.08 / 0.16 cm, 0.17 deg; trajectory 0.09 cm (cam1 calibrated, both cameras
    # flexing by the setup's wiggle; rigid: 0.15 / 0.23 cm, 0.20 deg, 0.20 cm)
    "test_2": {
        "median": 0.002,
        "max": 0.004,
        "rot_deg": 0.5,
        "trajectory": 0.003,
        "coverage": 0.95,
    },
    # measured: 0.00 / 0.00 cm, 0.01 deg; trajectory 0.22 cm (cam1-3 calibrated, flexing by the
    # setup's wiggle; rigid and with huber: 0.03 / 0.34 cm, 0.23 deg, 0.84 cm)
    "test_7": {
        "median": 0.001,
        "max": 0.001,
        "rot_deg": 0.2,
        "trajectory": 0.006,
        "coverage": 0.95,
    },
    # measured: 0.00 / 0.00 cm, 0.00 deg; trajectory 0.00 cm
    "test_16": {
        "median": 0.001,
        "max": 0.001,
        "rot_deg": 0.2,
        "trajectory": 0.005,
        "coverage": 0.95,
    },
    # measured with its three cameras calibrated and TagSLAM's adaptive odometry noise: 0.02 /
    # 0.15 cm, 0.11 deg; trajectory 0.17 cm, every frame of TagSLAM's track (associated within
    # the setup's sync tolerance); with tagslam's own odometry model and huber 0.13 / 1.98 cm,
    # 0.70 deg, 0.81 cm
    "test_21": {
        "median": 0.001,
        "max": 0.004,
        "rot_deg": 0.3,
        "trajectory": 0.005,
        "coverage": 0.95,
    },
    # measured: 0.06 cm (one free tag), 0.04 deg; trajectory 5.8 cm, the odometry interpolated
    # at the frames' stamps with the setup's noise (0.02 m / 0.02 rad per step, 6-DoF), frame 29
    # 11 ms from a message in a 0.69 s gap with its odometry (7.4 cm without, 22.8 cm with
    # tagslam's planar model); 0.44 cm paired as TagSLAM pairs it (docs/real-data.md)
    "test_22": {
        "median": 0.002,
        "max": 0.002,
        "rot_deg": 0.2,
        "trajectory": 0.065,
        "coverage": 0.9,
    },
}


# AGREEMENT's names -> tagslam.eval.agreement's
KEYS = {"median": "median_m", "max": "max_m", "rot_deg": "rot_max_deg", "trajectory": "trajectory"}


def agreement(src: Path, dst: Path) -> dict[str, Any]:
    """Differences between tagslam's result in ``dst`` and TagSLAM's for the setup ``src``
    (:mod:`tagslam.eval.agreement`; lengths in m): the tags', and the rig track's."""
    from tagslam.eval.agreement import tag_agreement, track_agreement
    from tagslam.io.tagslam_reference import (
        reference_bag,
        reference_tag_poses,
        reference_trajectory,
    )
    from tagslam.io.tagslam_setup import read_tagslam_setup

    ref_bag = reference_bag(src)
    assert ref_bag is not None
    setup = read_tagslam_setup(src)
    est = read_tags_yaml(dst / "tags.yaml")
    out = tag_agreement(
        {t: e.T_world_tag for t, e in est.items()},
        reference_tag_poses(ref_bag),
        {k["id"] for k in setup.config["tags"]["known"]},
    )
    traj = reference_trajectory(ref_bag, setup.rig_body)
    if traj is not None:
        sync = max(setup.sync_tolerance_s, 1e-3)  # s: stamps this close are one frame
        track = track_agreement(*read_tum(dst / "trajectory.tum"), *traj, sync)
        out.update(coverage=track["coverage"], trajectory=track["rms_m"])
    return out


@pytest.mark.parametrize("case", list(CASES))
def test_the_map_and_trajectory_agree_with_tagslam(results, case):
    got = agreement(*results(case))
    assert got["missing"] == [] and got["free"] >= 1, got
    bounds = AGREEMENT[case]
    worse = {
        k: (got[KEYS[k]], b) for k, b in bounds.items() if k != "coverage" and got[KEYS[k]] > b
    }
    assert not worse, f"{case}: measured (bound) {worse}; all: {got}"
    # the frames of TagSLAM's track that tagslam has a pose for (test_2, test_7: with the frames
    # only the cameras it calibrates saw)
    assert got["coverage"] >= bounds["coverage"], got


def test_rig_camera_without_extrinsic_is_calibrated(results):
    """test_2's cam1 is missing from camera_poses.yaml: TagSLAM calibrates it, so does tagslam,
    to its T_rig_cam in reference.bag (measured 0.17 cm, 0.04 deg)."""
    from tagslam.io.results import calibrated_extrinsics
    from tagslam.io.tagslam_reference import reference_bag, reference_camera_poses

    src, dst = results("test_2")
    report = json.loads((dst / "report.json").read_text())
    cam = report["cameras"]["cam1"]
    assert cam["calibrated"] and cam["observations"] > 1000, cam
    T = calibrated_extrinsics(report)["cam1"]
    ref_bag = reference_bag(src)
    assert ref_bag is not None
    R = reference_camera_poses(ref_bag, ["cam1"])["cam1"]
    assert np.linalg.norm(T[:3, 3] - R[:3, 3]) < 0.01
    assert np.degrees(rotation_angle(R[:3, :3].T @ T[:3, :3])) < 0.5
    assert max(cam["sigma_trans_m"]) < 0.005


def test_convert_config_and_inspect(capsys, tmp_path):
    src = shared_data("tagslam_test", "test_22")
    out = tmp_path / "converted.yaml"
    assert main(["convert-config", str(src), "--out", str(out)]) == 0
    from tagslam.core.config import load_config

    cfg = load_config(out)
    assert [k.id for k in cfg.tags.known] == [3] and cfg.tags.size == 0.42
    assert cfg.input.odometry_topic == "/camera/odom/sample"
    assert main(["inspect", str(src)]) == 0
    text = capsys.readouterr().out
    assert "/detector/tags/left" in text and "tagslam would use" in text
