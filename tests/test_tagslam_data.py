"""TagSLAM's own regression data (../shared/data/tagslam_test), run as it is, against TagSLAM.

Each case is a TagSLAM setup folder: tagslam.yaml, cameras.yaml, camera_poses.yaml and a bag of
real AprilTag detections; ``reference.bag`` holds TagSLAM's result (its /tf tag poses and rig
track), a regression baseline rather than ground truth.

Tolerance: both tools estimate the same maximum-likelihood problem from the same corners with the
same 1 px corner noise, but with different noise models (TagSLAM's corner factors; tagslam's
pose factors from the corner Jacobian) and kernels. Their answers should then differ by a fraction
of the estimate's own uncertainty: we require every tag within 3 of tagslam's marginal standard
deviations (largest axis) plus 1 mm of rounding, and within 1 degree. Measured (2026-12): test_1
0.53 cm (1.1 sigma), test_16 0.03 cm (0.1 sigma).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import shared_data
from tagslam.cli.main import main
from tagslam.core.geometry import rotation_angle
from tagslam.eval.metrics import associate
from tagslam.io.formats import read_tags_yaml, read_tum

CASES = ["test_1", "test_2", "test_7", "test_16", "test_22"]


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = {}
    root = tmp_path_factory.mktemp("tagslam_test")
    for case in CASES:
        src = shared_data("tagslam_test", case)
        dst = root / case
        assert main(["-q", "optimize", str(src), "--out", str(dst), "--no-progress"]) == 0, case
        out[case] = (src, dst)
    return out


@pytest.mark.parametrize("case", CASES)
def test_every_case_runs_and_maps_every_reference_tag(results, case):
    from tagslam.io.tagslam_setup import reference_tag_poses

    src, dst = results[case]
    report = json.loads((dst / "report.json").read_text())
    assert report["map_frame"] == "known_tags"
    ref = reference_tag_poses(src / "reference.bag")
    est = read_tags_yaml(dst / "tags.yaml")
    assert set(ref) <= set(est), sorted(set(ref) - set(est))
    c = report["counts"]  # every frame in which a camera with an extrinsic saw a tag has a pose
    assert c["frames_with_pose"] >= 0.95 * (c["frames"] - c["frames_without_tags"]), c


@pytest.mark.parametrize("case", ["test_1", "test_16"])
def test_tag_poses_agree_with_tagslam(results, case):
    from tagslam.io.tagslam_setup import reference_tag_poses, reference_trajectory

    src, dst = results[case]
    ref = reference_tag_poses(src / "reference.bag")
    est = read_tags_yaml(dst / "tags.yaml")
    for tid, T_ref in ref.items():
        t = est[tid]
        assert t.covariance is not None
        sigma = float(np.sqrt(np.linalg.eigvalsh(t.covariance[3:, 3:]).max()))
        d = float(np.linalg.norm(t.T_world_tag[:3, 3] - T_ref[:3, 3]))
        assert d <= 3 * sigma + 1e-3, (case, tid, d, sigma)
        assert np.degrees(rotation_angle(T_ref[:3, :3].T @ t.T_world_tag[:3, :3])) < 1.0, (
            case,
            tid,
        )
    stamps, T = read_tum(dst / "trajectory.tum")
    reference = reference_trajectory(src / "reference.bag")
    assert reference is not None
    rs, RT = reference
    i, j = associate(stamps, rs)
    assert len(i) >= 0.95 * len(rs)
    rmse = float(np.sqrt(np.mean(np.sum((T[i, :3, 3] - RT[j, :3, 3]) ** 2, axis=1))))
    assert rmse < 0.03, (case, rmse)  # measured 1.7 cm (test_1), 0.4 cm (test_16)


def test_rig_without_extrinsic_is_named_and_left_out(results, caplog):
    import logging

    from tagslam.io.tagslam_setup import read_tagslam_setup

    with caplog.at_level(logging.WARNING):
        setup = read_tagslam_setup(shared_data("tagslam_test", "test_2"))
    assert [c.name for c in setup.cameras] == ["cam0"]
    assert any("camera cam1 has no extrinsic" in r.getMessage() for r in caplog.records)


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
