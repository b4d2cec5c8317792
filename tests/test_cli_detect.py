"""``tagslam detect`` and ``tagslam inspect`` on rendered AprilGrid images (no calibration)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import one_line_error, run_cli
from tagslam.core.camera import CameraModel
from tagslam.io.sequence import read_detections_csv
from tagslam.sim.grid import AprilGrid, T_cam_board_view, render_aprilgrid

CAMERA = CameraModel("c", 640, 480, 500.0, 500.0, 319.5, 239.5)
VIEWS = [(0.9, 0.0, 0.0, 0.0), (1.0, 35.0, 10.0, 20.0), (1.1, -20.0, 30.0, -10.0)]


@pytest.fixture(scope="module")
def grid_folder(tmp_path_factory) -> tuple[Path, list[dict[int, np.ndarray]]]:
    """Three rendered 640x480 views of a 6x6 Kalibr AprilGrid, and their exact corners."""
    folder = tmp_path_factory.mktemp("grid") / "photos"
    folder.mkdir()
    grid, truths = AprilGrid(), []
    for k, (d, yaw, pitch, roll) in enumerate(VIEWS):
        image, truth = render_aprilgrid(
            CAMERA, grid, T_cam_board_view(grid, d, yaw, pitch, roll), seed=k
        )
        cv2.imwrite(str(folder / f"view_{k}.png"), image)
        truths.append(truth)
    return folder, truths


def test_detect_on_an_image_folder_prints_writes_and_draws(grid_folder, tmp_path, capsys):
    folder, truths = grid_folder
    out, draw = tmp_path / "detections.csv", tmp_path / "drawn"
    assert run_cli("detect", folder, "--config", "aprilgrid", "--out", out, "--draw", draw) == 0
    printed = capsys.readouterr().out
    assert "view_0.png" in printed and "engine " in printed, printed
    found = read_detections_csv(out)
    assert sorted(found) == [0, 1, 2]
    for k, truth in enumerate(truths):
        assert {d.tag_id for d in found[k]} <= set(range(36))  # no id off the grid
        assert len(found[k]) >= 0.7 * len(truth)  # OpenCV when apriltags2-ethz is absent
        errs = [np.abs(d.corners_px - truth[d.tag_id]).max() for d in found[k] if d.tag_id in truth]
        assert np.median(errs) < 0.5  # tagslam's corner order, pixel-centre grid
    drawn = sorted(p.name for p in draw.iterdir())
    assert drawn == ["view_0.png", "view_1.png", "view_2.png"]
    image = cv2.imread(str(draw / "view_1.png"))
    assert image is not None and image.shape == (480, 640, 3)


def test_detect_on_one_image_with_a_family_and_inspect_of_the_folder(grid_folder, capsys):
    folder, _ = grid_folder
    # 1-bit tag36h11 read with the default config: OpenCV finds nothing here, and says so
    assert run_cli("detect", folder / "view_0.png", "--family", "tag36h11") == 0
    printed = capsys.readouterr().out
    assert "0 tags in 1 images (tag36h11, engine opencv" in printed, printed
    assert run_cli("inspect", folder) == 0
    printed = capsys.readouterr().out
    assert "image folder" in printed and "3 images (.png)" in printed and "640x480" in printed
    assert "tagslam detect" in printed


def test_detect_on_a_video(grid_folder, tmp_path, capsys):
    folder, _ = grid_folder
    video = tmp_path / "grid.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter.fourcc(*"MJPG"), 5.0, (640, 480))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write an MJPG .avi")
    for k in range(len(VIEWS)):
        frame = cv2.imread(str(folder / f"view_{k}.png"))
        assert frame is not None
        writer.write(frame)
    writer.release()
    assert run_cli("detect", video, "--config", "aprilgrid", "--draw", tmp_path / "d") == 0
    printed = capsys.readouterr().out
    assert "frame 2" in printed and "in 3 images" in printed, printed
    assert len(list((tmp_path / "d").glob("frame_*.png"))) == 3
    assert run_cli("inspect", video) == 0
    assert "video" in capsys.readouterr().out


def test_detect_on_nothing_readable_is_one_error(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("no images\n")
    assert run_cli("detect", tmp_path / "notes.txt") == 2
    assert "not a sequence tagslam reads" in one_line_error(capsys)
