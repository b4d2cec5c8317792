"""Image folders and videos as input: the same rendered run as a plain folder of PNGs (with and
without stamps), as a lossless video, and as a bag of images, against its tagslam folder; and the
real photo sets of ../shared/data."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import one_line_error, run_cli, shared_data
from tagslam.core.geometry import local
from tagslam.io.calibration import camera_info_text
from tagslam.io.formats import read_tags_yaml, read_tum


def camera_info_yaml(cam, path: Path) -> Path:
    """A ROS camera_info YAML of a CameraModel (radtan)."""
    path.write_text(camera_info_text(cam))
    return path


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    from tagslam.io.sequence import read_sequence
    from tagslam.sim.simulate import simulate

    root = tmp_path_factory.mktemp("imgs")
    seq_dir = simulate("corridor", root / "corridor", seed=6, frames=60)
    seq = read_sequence(seq_dir)
    ref = root / "ref"
    assert (
        run_cli(
            "-q",
            "optimize",
            seq_dir,
            "--out",
            ref,
            "--no-progress",
            "--no-plots",
            "--set",
            "odometry.use=false",
        )
        == 0
    )
    return seq, ref, camera_info_yaml(seq.camera, root / "camera.yaml"), root


def same_tag_map(a_dir: Path, b_dir: Path, tol: float = 1e-6) -> None:
    a, b = read_tags_yaml(a_dir / "tags.yaml"), read_tags_yaml(b_dir / "tags.yaml")
    assert sorted(a) == sorted(b)
    for tid in a:  # the map frame is the first tag: the same whatever T_robot_cam is
        assert np.abs(local(a[tid].T_world_tag, b[tid].T_world_tag)).max() < tol, tid


def test_image_folder_with_stamps_csv(rendered, tmp_path):
    seq, ref, cam, _ = rendered
    folder = tmp_path / "photos"
    folder.mkdir()
    rows = ["image,stamp"]
    for f in seq.frames:
        shutil.copy(f.image, folder / f"shot_{f.index}.png")
        rows.append(f"shot_{f.index}.png,{f.stamp:.9f}")
    (folder / "stamps.csv").write_text("\n".join(rows) + "\n")
    out = tmp_path / "out"
    size = seq.tags.default_size
    assert (
        run_cli(
            "-q",
            "optimize",
            folder,
            "--camera",
            cam,
            "--tag-size",
            size,
            "--out",
            out,
            "--no-progress",
            "--no-plots",
        )
        == 0
    )
    same_tag_map(ref, out)
    stamps, _ = read_tum(out / "trajectory.tum")
    assert np.allclose(stamps, [f.stamp for f in seq.frames])
    assert not (folder / ".tagslam_cache").exists()  # never writes into a user's folder


def test_image_folder_stamps_from_names_and_rate(rendered, tmp_path):
    seq, _, cam, _ = rendered
    by_name, by_rate = tmp_path / "a", tmp_path / "b"
    by_name.mkdir()
    by_rate.mkdir()
    for f in seq.frames[:5]:
        shutil.copy(
            f.image, by_name / f"{1_700_000_000_000_000_000 + int(f.stamp * 1e9)}.png"
        )  # ns
        shutil.copy(f.image, by_rate / f"img{f.index}.png")  # img2 before img10
    from tagslam.core.config import load_config
    from tagslam.io.sources import SourceOptions, open_source

    opts = SourceOptions(camera=cam, tag_size=0.16)
    s, _ = open_source(by_name, load_config("default"), opts)
    assert np.allclose(
        np.diff([f.stamp for f in s.frames]), np.diff([f.stamp for f in seq.frames[:5]]), atol=1e-6
    )
    s, _ = open_source(by_rate, load_config("default", overrides=["input.frame_rate=4"]), opts)
    assert [f.image.name if f.image else None for f in s.frames] == [
        f"img{i}.png" for i in range(5)
    ]
    assert np.allclose([f.stamp for f in s.frames], np.arange(5) / 4.0)


def test_lossless_video_gives_the_same_map(rendered, tmp_path):
    seq, ref, cam, _ = rendered
    video = tmp_path / "walk.avi"
    w = cv2.VideoWriter(
        str(video),
        cv2.VideoWriter.fourcc(*"FFV1"),
        seq.frame_rate,
        (seq.camera.width, seq.camera.height),
        False,
    )
    assert w.isOpened()
    for f in seq.frames:
        img = cv2.imread(str(f.image), cv2.IMREAD_GRAYSCALE)
        assert img is not None
        w.write(img)
    w.release()
    out = tmp_path / "out"
    assert (
        run_cli(
            "-q",
            "optimize",
            video,
            "--camera",
            cam,
            "--tag-size",
            seq.tags.default_size,
            "--out",
            out,
            "--no-progress",
            "--no-plots",
        )
        == 0
    )
    same_tag_map(ref, out)
    report = json.loads((out / "report.json").read_text())
    assert (
        report["counts"]["frames"] == len(seq.frames)
        and report["timings"]["detection_source"] == "images"
    )


def test_images_need_a_camera_and_the_right_size(rendered, tmp_path, capsys):
    seq, _, cam, _ = rendered
    folder = tmp_path / "p"
    folder.mkdir()
    shutil.copy(seq.frames[0].image, folder / "a.png")
    assert run_cli("optimize", folder, "--out", tmp_path / "o") == 2
    assert "give --camera FILE" in one_line_error(capsys)
    video = tmp_path / "small.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter.fourcc(*"FFV1"), 10, (320, 240), False)
    for _ in range(3):
        w.write(np.zeros((240, 320), np.uint8))
    w.release()
    assert (
        run_cli(
            "optimize",
            video,
            "--camera",
            cam,
            "--tag-size",
            0.16,
            "--out",
            tmp_path / "o",
            "--no-progress",
        )
        == 2
    )
    assert "frames are 320x240 but camera cam0 is calibrated for 640x480" in one_line_error(capsys)


def test_bag_of_images_is_detected_like_the_folder(rendered, tmp_path):
    """sensor_msgs/Image and CompressedImage topics are detected by tagslam, streamed."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    seq, ref, cam, _ = rendered
    ts = get_typestore(Stores.ROS1_NOETIC)
    bag = tmp_path / "images.bag"
    with Writer(bag) as w:
        conn = w.add_connection(
            "/cam0/image_raw/compressed", "sensor_msgs/msg/CompressedImage", typestore=ts
        )
        for f in seq.frames:
            ns = round((1_700_000_000 + f.stamp) * 1e9)
            hdr = ts.types["std_msgs/msg/Header"](
                seq=f.index,
                stamp=ts.types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                frame_id="cam0",
            )
            png = np.fromfile(f.image, dtype=np.uint8)
            msg = ts.types["sensor_msgs/msg/CompressedImage"](header=hdr, format="png", data=png)
            w.write(conn, ns, ts.serialize_ros1(msg, "sensor_msgs/msg/CompressedImage"))
    out = tmp_path / "out"
    assert (
        run_cli(
            "-q",
            "optimize",
            bag,
            "--camera",
            cam,
            "--tag-size",
            seq.tags.default_size,
            "--out",
            out,
            "--no-progress",
            "--no-plots",
        )
        == 0
    )
    same_tag_map(ref, out)


# --- real photos ----------------------------------------------------------------------------------


def test_pytagmapper_table_is_mapped_with_a_small_reprojection_error(tmp_path):
    """15 phone photos of 11 ArUco markers on a table, K only (no distortion model)."""
    src = shared_data("pytagmapper_table")
    size = float((src / "tag_side_length.txt").read_text().split()[0])
    out = tmp_path / "table"
    assert (
        run_cli(
            "-q",
            "optimize",
            src,
            "--camera",
            src / "camera_matrix.txt",
            "--family",
            "aruco_original",
            "--tag-size",
            size,
            "--out",
            out,
            "--no-progress",
            "--no-plots",
        )
        == 0
    )
    report = json.loads((out / "report.json").read_text())
    assert report["counts"]["tags"] == 11 and report["counts"]["frames_with_pose"] == 15
    # the upstream author's own detections: 41 in the 15 photos
    assert report["counts"]["observations_used"] == 41
    # measured 0.73 px median, 1.49 px RMS: no distortion model for a phone lens at 1920x1080
    assert report["reprojection"]["median_px"] < 1.5 and report["reprojection"]["rms_px"] < 2.5


def test_dt_apriltags_frames_are_detected_and_each_pose_fits(tmp_path):
    """10 rectified frames; the tags move between frames (the same pair's distance varies
    0.1-1.5 m), so they are no map: each frame's tag poses are checked on their own."""
    src = shared_data("dt_apriltags")
    import yaml

    from tagslam.core.config import load_config
    from tagslam.detection.detect import detect_sequence
    from tagslam.detection.observe import make_observations
    from tagslam.io.sources import SourceOptions, open_source
    from tagslam.pipeline.front import apply_tags_config

    info = yaml.safe_load((src / "test_info.yaml").read_text())["multiple_tags_test"]
    cam = tmp_path / "cam.yaml"
    cam.write_text(
        f"image_width: {info['width']}\nimage_height: {info['height']}\ncamera_name: dt\n"
        f"camera_matrix: {{rows: 3, cols: 3, data: {info['K']}}}\ndistortion_model: plumb_bob\n"
        "distortion_coefficients: {rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}\n"
    )
    cfg = load_config("default", extra={"tags": {"size": info["tag_size"]}})
    seq, _ = open_source(src, cfg, SourceOptions(camera=cam, tag_size=info["tag_size"]))
    seq = apply_tags_config(seq, cfg)
    det = detect_sequence(seq, cfg.detector)
    obs = make_observations(det.detections, seq, cfg.observation)
    n = [len(v) for v in obs.observations.values()]
    assert len(n) == 10 and min(n) >= 3 and sum(n) == 49 and not obs.rejected
    errs = [o.reprojection_error_px for v in obs.observations.values() for o in v]
    assert np.median(errs) < 0.5 and max(errs) < 4.0  # measured: median ~0.3, max 3.6 px
