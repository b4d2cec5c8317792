"""``--target aprilgrid.yaml``: Kalibr's AprilGrid target file as one rigid board of known layout
(tagslam.io.kalibr_target), for ``tagslam optimize`` and ``tagslam detect``."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import one_line_error, run_cli
from tagslam.core.boards import aprilgrid_layout
from tagslam.core.camera import CameraModel
from tagslam.core.config import load_config
from tagslam.core.errors import ConfigError
from tagslam.eval.metrics import align_tag_maps, tag_map_error
from tagslam.io.formats import read_tags_yaml
from tagslam.io.kalibr_target import read_kalibr_target, target_config

needs_eth = pytest.mark.skipif(
    importlib.util.find_spec("apriltags_eth") is None,
    reason="apriltags2-ethz (the eth engine, Kalibr's detector) is absent",
)
APRIL_6X6 = "target_type: 'aprilgrid'\ntagCols: 6\ntagRows: 6\ntagSize: 0.088\ntagSpacing: 0.3\n"


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def test_an_aprilgrid_file_is_one_board_of_its_layout(tmp_path):
    t = read_kalibr_target(write(tmp_path / "april_6x6.yaml", APRIL_6X6 + "codeOffset: 100\n"))
    assert (t.rows, t.cols, t.tag_size, t.tag_spacing) == (6, 6, 0.088, 0.3)
    assert list(t.ids) == list(range(100, 136))
    frag = target_config(t)
    assert frag["detector"] == {"family": "tag36h11", "marker_border_bits": 2}
    assert frag["tags"]["sizes"] == dict.fromkeys(range(100, 136), 0.088)
    (board,) = frag["tags"]["boards"]
    assert board["name"] == "april_6x6" and [k["id"] for k in board["tags"]] == list(t.ids)
    # tag 107 is row 1, column 1: one pitch (tagSize (1 + tagSpacing)) along -x and along -y
    assert board["tags"][7]["position"] == pytest.approx([-0.1144, -0.1144, 0.0])
    cfg = load_config("default", extra=frag)
    assert len(cfg.tags.boards) == 1 and len(cfg.tags.boards[0].tags) == 36


@pytest.mark.parametrize(
    "text, says",
    [
        ("target_type: 'checkerboard'\ntargetCols: 6\n", "only Kalibr's 'aprilgrid'"),
        (APRIL_6X6.replace("tagRows: 6\n", ""), "needs 'tagRows'"),
        (APRIL_6X6.replace("tagCols: 6", "tagCols: 2.5"), "tagCols must be a whole number"),
        (APRIL_6X6.replace("tagSize: 0.088", "tagSize: -1"), "tagSize must be a number above 0"),
        (APRIL_6X6.replace("tagSpacing: 0.3", "tagSpacing: x"), "tagSpacing must be a number"),
        ("- just a list\n", "not a Kalibr target"),
        ("target_type: [\n", "malformed YAML"),
    ],
)
def test_a_bad_target_file_is_one_line_naming_it(tmp_path, text, says):
    path = write(tmp_path / "target.yaml", text)
    with pytest.raises(ConfigError, match=says) as e:
        read_kalibr_target(path)
    assert str(path) in str(e.value) and "\n" not in str(e.value)


def test_the_cli_stops_on_a_bad_target_before_any_work(tmp_path, capsys):
    bad = write(tmp_path / "cb.yaml", "target_type: checkerboard\n")
    assert run_cli("detect", tmp_path, "--target", bad) == 2
    assert "cb.yaml: target_type 'checkerboard'" in one_line_error(capsys)
    missing = tmp_path / "none.yaml"
    assert run_cli("optimize", tmp_path, "--target", missing, "--out", tmp_path / "o") == 2
    assert "none.yaml: file not found" in one_line_error(capsys)
    assert not (tmp_path / "o").exists()


# --- rendered views of a grid: what --target does to a map -----------------------------------


def views(folder: Path) -> tuple[Path, dict[int, np.ndarray]]:
    """Five rendered 640x480 views of a 6x6 grid (tagSize 0.088, tagSpacing 0.3) and the
    camera's calibration file; the grid's printed layout by id."""
    from tagslam.sim.grid import AprilGrid, T_cam_board_view, render_aprilgrid

    cam = CameraModel("cam0", 640, 480, 500.0, 500.0, 319.5, 239.5)
    grid = AprilGrid()
    folder.mkdir()
    poses = [
        (0.9, 0, 0, 0),
        (1.0, 30, 5, 10),
        (1.1, -25, 10, -5),
        (0.95, 5, 30, 20),
        (1.2, 0, -25, 0),
    ]
    for i, (d, yaw, pitch, roll) in enumerate(poses):
        image, _ = render_aprilgrid(cam, grid, T_cam_board_view(grid, d, yaw, pitch, roll), seed=i)
        cv2.imwrite(str(folder / f"view_{i}.png"), image)
    K = [cam.fx, 0, cam.cx, 0, cam.fy, cam.cy, 0, 0, 1]
    calib = write(
        folder.parent / "camera.yaml",
        f"image_width: 640\nimage_height: 480\ncamera_name: cam0\n"
        f"camera_matrix: {{rows: 3, cols: 3, data: {K}}}\ndistortion_model: plumb_bob\n"
        "distortion_coefficients: {rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}\n",
    )
    printed = dict(aprilgrid_layout(0, 6, 6, 0.088, 0.3))
    return calib, printed


def layout_rmse(result: Path, printed: dict[int, np.ndarray]) -> tuple[int, float]:
    est = {t: e.T_world_tag for t, e in read_tags_yaml(result / "tags.yaml").items()}
    A = align_tag_maps(est, printed)
    assert A is not None
    rmse = tag_map_error(est, printed, A)["position_rmse_m"]
    assert rmse is not None
    return len(est), float(rmse)


@needs_eth
def test_views_of_a_grid_map_every_tag_on_its_printed_layout(tmp_path):
    calib, printed = views(tmp_path / "views")
    target = write(tmp_path / "april_6x6.yaml", APRIL_6X6)
    common = ["--camera", calib, "--config", "aprilgrid", "--no-progress", "--no-plots"]
    assert (
        run_cli(
            "optimize", tmp_path / "views", "--target", target, "--out", tmp_path / "t", *common
        )
        == 0
    )
    n, rmse = layout_rmse(tmp_path / "t", printed)
    assert n == 36 and rmse < 1e-4  # the layout is held at 1e-5 m
    # without the target, the tags are mapped one by one from the same views
    common += ["--tag-size", "0.088"]
    assert run_cli("optimize", tmp_path / "views", "--out", tmp_path / "free", *common) == 0
    n, rmse = layout_rmse(tmp_path / "free", printed)
    assert n == 36 and rmse < 1e-3  # the 1.0 mm RMS of the printed layout


@needs_eth
def test_detect_with_a_target_drops_ids_not_on_it(tmp_path, capsys, caplog):
    views(tmp_path / "views")
    small = write(tmp_path / "small.yaml", APRIL_6X6.replace("tagRows: 6", "tagRows: 1"))
    out = tmp_path / "detections.csv"
    assert (
        run_cli("detect", tmp_path / "views" / "view_0.png", "--target", small, "--out", out) == 0
    )
    table = capsys.readouterr().out
    assert "6 tags in 1 images (tag36h11, engine eth" in table
    assert "30 detection(s) of ids not on the target dropped (ids 6-35)" in caplog.text
    ids = {int(line.split(",")[1]) for line in out.read_text().splitlines()[1:]}
    assert ids == set(range(6))


EUROC = Path(__file__).resolve().parents[2] / "shared" / "data" / "aprilgrid_photos" / "EuRoC.png"
# EuRoC's cam0 calibration (its sensor.yaml: pinhole, radial-tangential)
EUROC_CAMERA = (
    "image_width: 752\nimage_height: 480\ncamera_name: cam0\n"
    "camera_matrix: {rows: 3, cols: 3, data: [458.654, 0, 367.215, 0, 457.296, 248.375, 0, 0, 1]}\n"
    "distortion_model: plumb_bob\n"
    "distortion_coefficients: {rows: 1, cols: 5, data: [-0.28340811, 0.07395907, 0.00019359, "
    "1.76187114e-05, 0]}\n"
)


@needs_eth
@pytest.mark.skipif(not EUROC.is_file(), reason=f"{EUROC} (shared AprilGrid photos) is absent")
def test_a_real_grid_fits_the_target_layout(tmp_path):
    """EuRoC's 6x6 grid (tagSize 0.088, tagSpacing 0.3) through --target, from one photo: all
    36 tags held to the printed layout, reprojected within 0.6 px RMS (measured 0.40 px; 0.066 px
    with 36 free tags, which absorb the calibration's error too)."""
    import shutil

    folder = tmp_path / "euroc"
    folder.mkdir()
    shutil.copy(EUROC, folder / "a.png")  # one photo: anchored at the end of the run
    calib = write(tmp_path / "cam0.yaml", EUROC_CAMERA)
    target = write(tmp_path / "april_6x6.yaml", APRIL_6X6)
    args = ["--camera", calib, "--config", "aprilgrid", "--no-progress", "--no-plots"]
    assert run_cli("optimize", folder, "--target", target, "--out", tmp_path / "t", *args) == 0
    report = json.loads((tmp_path / "t" / "report.json").read_text())
    assert report["counts"]["tags"] == 36
    assert report["reprojection"]["rms_px"] < 0.6
