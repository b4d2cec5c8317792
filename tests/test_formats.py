"""File formats round-trip, and malformed input raises the project's error naming the file."""

from __future__ import annotations

import numpy as np
import pytest

from tagslam.core.camera import CameraModel
from tagslam.core.errors import CalibrationError, DetectionError, ResultError, SequenceError
from tagslam.core.geometry import make_T, rot_z, se3_exp
from tagslam.core.records import Detection, FrameInfo, Odometry, TagEstimate, TagSpec
from tagslam.io.formats import read_tags_yaml, read_tum, write_tags_yaml, write_tum
from tagslam.io.sequence import (
    odometry_at,
    read_detections_csv,
    read_sequence,
    write_detections_csv,
    write_frames_csv,
    write_odometry_csv,
    write_sequence_yaml,
)

CAM = CameraModel(
    "cam0",
    640,
    480,
    525.0,
    525.0,
    319.5,
    239.5,
    (0.05, -0.1, 0.001, -0.001, 0.0),
    make_T(rot_z(0.3), [0.1, 0, 0.4]),
)


def test_tum_roundtrip(tmp_path, rng):
    poses = np.array([se3_exp(rng.normal(size=6)) for _ in range(20)])
    stamps = np.arange(20) * 0.1
    write_tum(tmp_path / "t.tum", stamps, poses)
    st, T = read_tum(tmp_path / "t.tum")
    assert np.allclose(st, stamps) and np.allclose(T, poses, atol=1e-8)


def test_tum_malformed_row_names_the_line(tmp_path):
    p = tmp_path / "t.tum"
    p.write_text("# header\n0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 1\n")
    with pytest.raises(SequenceError, match=r"t\.tum:3: TUM row needs 8 values"):
        read_tum(p)
    p.write_text("0 0 0 x 0 0 0 1\n")
    with pytest.raises(SequenceError, match=r"t\.tum:1: not a number"):
        read_tum(p)


def test_tags_yaml_roundtrip_and_bad_entry(tmp_path, rng):
    tags = [
        TagEstimate(i, "tag36h11", 0.16, se3_exp(rng.normal(size=6)), np.eye(6) * (i + 1) * 1e-4, i)
        for i in range(5)
    ]
    write_tags_yaml(tmp_path / "tags.yaml", tags)
    back = read_tags_yaml(tmp_path / "tags.yaml")
    for t in tags:
        b = back[t.tag_id]
        assert np.allclose(b.T_world_tag, t.T_world_tag, atol=1e-8)
        assert b.covariance is not None and t.covariance is not None
        assert np.allclose(b.covariance, t.covariance)
        assert (b.size, b.family, b.observations) == (t.size, t.family, t.observations)
    (tmp_path / "bad.yaml").write_text(
        "tags:\n  - id: 4\n    position: [1, 2]\n    orientation: [0, 0, 0, 1]\n"
    )
    with pytest.raises(ResultError, match=r"bad\.yaml: tag 4: malformed entry"):
        read_tags_yaml(tmp_path / "bad.yaml")


def make_sequence(root, with_odometry=True):
    root.mkdir(parents=True, exist_ok=True)
    write_sequence_yaml(
        root / "sequence.yaml", "unit", CAM, TagSpec("tag36h11", 0.16, {7: 0.2}), 10.0
    )
    frames = [FrameInfo(i, 0.1 * i, None) for i in range(5)]
    write_frames_csv(root / "frames.csv", frames, root)
    if with_odometry:
        write_odometry_csv(
            root / "odometry.csv",
            [0.0, 0.2, 0.4],
            [make_T(np.eye(3), [x, 0, 0]) for x in (0, 1, 2)],
        )
    return root


def test_sequence_roundtrip(tmp_path):
    seq = read_sequence(make_sequence(tmp_path / "s"))
    assert seq.name == "unit" and len(seq.frames) == 5
    assert seq.tags.size_of(7) == 0.2 and seq.tags.size_of(1) == 0.16
    assert (
        np.allclose(seq.camera.T_robot_cam, CAM.T_robot_cam)
        and seq.camera.distortion == CAM.distortion
    )
    assert seq.odometry is not None
    T = odometry_at(seq.odometry, 0.1)
    assert T is not None
    assert np.allclose(T[:3, 3], [0.5, 0, 0])
    assert odometry_at(seq.odometry, 9.0) is None


def test_odometry_near_a_message_in_a_long_gap():
    """Inside a gap longer than max_gap_s, a stamp within max_gap_s / 2 of a message keeps its
    odometry (interpolated), one farther from both ends has none; a short gap interpolates."""
    stamps = np.array([0.0, 0.2, 1.2])
    odo = Odometry(stamps, np.array([make_T(np.eye(3), [x, 0, 0]) for x in (0.0, 1.0, 6.0)]))
    assert np.allclose(odometry_at(odo, 0.1)[:3, 3], [0.5, 0, 0])  # type: ignore[index]
    near = odometry_at(odo, 0.21)  # 10 ms into a 1 s gap
    assert near is not None and np.allclose(near[:3, 3], [1.05, 0, 0])
    assert odometry_at(odo, 1.0) is not None  # 0.2 s before its end
    assert odometry_at(odo, 0.5) is None and odometry_at(odo, 0.9) is None
    assert odometry_at(odo, 1.3) is None  # outside the span


def test_missing_and_malformed_sequence_yaml(tmp_path):
    with pytest.raises(SequenceError, match=r"sequence.yaml: file not found"):
        read_sequence(tmp_path)
    (tmp_path / "sequence.yaml").write_text("camera: [\n")
    with pytest.raises(SequenceError, match=r"sequence.yaml: line .*malformed YAML"):
        read_sequence(tmp_path)
    root = make_sequence(tmp_path / "s")
    text = (root / "sequence.yaml").read_text()
    (root / "sequence.yaml").write_text(text.replace("size: 0.16", "size: 0.0"))
    with pytest.raises(SequenceError, match=r"tags.size must be positive"):
        read_sequence(root)
    (root / "sequence.yaml").write_text(text.replace("7: 0.2", "7: 0"))
    with pytest.raises(SequenceError, match="tag 7: size must be positive"):
        read_sequence(root)


def test_bad_frames_csv(tmp_path):
    root = make_sequence(tmp_path / "s")
    (root / "frames.csv").write_text("frame,stamp,image\n0,0.0,\n1,abc,\n")
    with pytest.raises(SequenceError, match=r"frames\.csv:3: column 'stamp' is not a number"):
        read_sequence(root)


def test_detections_csv_nan_rows_are_skipped(tmp_path, caplog):
    dets = [
        Detection(0, 3, np.arange(8.0).reshape(4, 2)),
        Detection(1, 4, np.arange(8.0).reshape(4, 2) + 1),
    ]
    p = tmp_path / "detections.csv"
    write_detections_csv(p, dets)
    p.write_text(p.read_text() + "1,5,nan,1,2,3,4,5,6,7\n")
    got = read_detections_csv(p, {0, 1})
    assert [d.tag_id for d in got[1]] == [4]
    assert "frame 1, tag 5: detection has NaN" in caplog.text


def test_records_refuse_bad_values():
    with pytest.raises(DetectionError, match="frame 2, tag 9: a detection needs 4 corners"):
        Detection(2, 9, np.zeros((3, 2)))
    with pytest.raises(CalibrationError, match="focal length"):
        CameraModel("c", 640, 480, -1.0, 525.0, 320, 240)


def test_camera_undistort_inverts_distort(rng):
    uv = rng.uniform([0, 0], [640, 480], size=(200, 2))
    ideal = CAM.undistort_pixels(uv)
    xy = np.stack([(ideal[:, 0] - CAM.cx) / CAM.fx, (ideal[:, 1] - CAM.cy) / CAM.fy], 1)
    back = CAM.distort_normalized(xy)
    assert np.allclose(back[:, 0] * CAM.fx + CAM.cx, uv[:, 0], atol=1e-6)
    assert np.allclose(back[:, 1] * CAM.fy + CAM.cy, uv[:, 1], atol=1e-6)


def test_a_bz2_recording_is_read_through_one_cached_copy(tmp_path, monkeypatch):
    import bz2

    from tagslam.core.errors import SequenceError
    from tagslam.io.compressed import decompressed

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    src = tmp_path / "rec" / "data.bag.bz2"
    src.parent.mkdir()
    src.write_bytes(bz2.compress(b"x" * 5000))
    out = decompressed(src)
    assert out.name == "data.bag" and out.read_bytes() == b"x" * 5000
    assert out.is_relative_to(tmp_path / "cache") and sorted(
        p.name for p in src.parent.iterdir()
    ) == ["data.bag.bz2"]
    assert decompressed(src) == out  # made once
    plain = tmp_path / "rec" / "plain.bag"
    assert decompressed(plain) == plain
    bad = tmp_path / "rec" / "bad.bag.bz2"
    bad.write_bytes(b"not bz2")
    with pytest.raises(SequenceError, match=r"bad\.bag\.bz2: not a readable bz2 file"):
        decompressed(bad)
    assert not list((tmp_path / "cache").rglob("*.part"))  # nothing half-written left
