"""One rigid AprilGrid fitted to several photos of it (tagslam.detection.grid_fit): the truth-free
corner measure of benchmarks/corners.py, and the shared phone photos' grid mapped by tagslam."""

from __future__ import annotations

import importlib.util

import cv2
import numpy as np
import pytest

from conftest import run_cli, shared_data
from tagslam.core.boards import aprilgrid_layout
from tagslam.core.camera import CameraModel
from tagslam.core.config import load_config
from tagslam.core.errors import DetectionError
from tagslam.core.records import Detection, FrameInfo, TagSpec
from tagslam.detection.detect import detect_image, edge_cells, make_detector
from tagslam.detection.grid_fit import fit_grid
from tagslam.eval.metrics import align_tag_maps, tag_map_error
from tagslam.io.formats import read_tags_yaml
from tagslam.io.sequence import write_detections_csv, write_frames_csv, write_sequence_yaml
from tagslam.sim.grid import AprilGrid, T_cam_board_view, true_corners

needs_eth = pytest.mark.skipif(
    importlib.util.find_spec("apriltags_eth") is None,
    reason="apriltags2-ethz (the eth engine, Kalibr's detector) is absent",
)
PHONES = [f"phone_00{i}.jpg" for i in range(5)]
PHONE_SIZE = (3072, 4080)


def test_the_fit_recovers_a_grids_camera_and_spacing():
    """Exact corners of five views of a 6x6 grid (tagSpacing 0.3) through a lens with k1, k2,
    0.05 px noise: the fit finds the intrinsics and the spacing, and a residual of the noise's
    size (2D norm of 0.05 px per axis: ~0.063 px RMS)."""
    cam = CameraModel("c", 1280, 960, 1000.0, 1000.0, 650.0, 470.0, (-0.2, 0.05, 0, 0, 0))
    grid = AprilGrid()
    rng = np.random.default_rng(0)
    views = []
    poses = [(0.8, 0, 0, 0), (0.9, 35, 5, 10), (1.0, -30, 10, -5), (0.85, 5, 35, 20)]
    for d, yaw, pitch, roll in [*poses, (1.1, 0, -30, 90)]:
        c = true_corners(cam, grid, T_cam_board_view(grid, d, yaw, pitch, roll))
        views.append({t: uv + rng.normal(0, 0.05, uv.shape) for t, uv in c.items()})
    fit = fit_grid(views, 6, 6, (cam.width, cam.height), spacing=0.25)
    assert fit.spacing == pytest.approx(0.3, abs=1e-4)
    assert fit.K[0, 0] == pytest.approx(1000.0, abs=1.0)
    assert fit.K[:2, 2] == pytest.approx([650.0, 470.0], abs=1.0)
    assert fit.dist[:2] == pytest.approx([-0.2, 0.05], abs=5e-3)
    assert 0.05 < fit.rms_px < 0.08
    assert len(fit.keys) * 4 == len(fit.residuals_px) == sum(4 * len(v) for v in views)
    # the board's scale is its tag edge: the camera sees it from d / 0.088 tag edges
    assert fit.T_cam_board[0][2, 3] == pytest.approx(0.8 / 0.088, rel=0.05)


def test_a_view_with_too_few_tags_is_one_line():
    with pytest.raises(DetectionError, match="view 1 holds 1 tags of the grid, at least 4"):
        fit_grid(
            [{i: np.zeros((4, 2)) for i in range(6)}, {0: np.zeros((4, 2)), 99: np.zeros((4, 2))}],
            6,
            6,
            (9, 9),
        )


def phone_detections() -> list[dict[int, np.ndarray]]:
    """The aprilgrid preset's detections (engine auto: eth, edges) on the five phone photos,
    tags searched at half size by the preset's quad_decimate 0 (the corners, fitted on the full
    image, move < 0.02 px)."""
    root = shared_data("aprilgrid_photos")
    cfg = load_config("aprilgrid").detector
    det = make_detector(cfg, "tag36h11")
    out = []
    for name in PHONES:
        image = cv2.imread(str(root / name), cv2.IMREAD_GRAYSCALE)
        assert image is not None and image.shape[::-1] == PHONE_SIZE
        out.append(
            {d.tag_id: d.corners_px for d in detect_image(det, image, 0, edge_cells(cfg, det))}
        )
    return out


@needs_eth
def test_the_phone_photos_fit_one_grid_within_the_measured_residual(tmp_path):
    """The five phone photos are one rigid 6x6 grid: every tag apriltags2-ethz finds is found (36
    in each, 22 in phone_004), none off the grid, and one board fitted to all of them leaves
    1.07 px RMS, 0.70 px median (measured, benchmarks/corners.py; the phone's lens and the
    sheet's flatness beyond k1, k2 are most of it: OpenCV's quads leave 9.6 px, their corners
    caught on the grid's squares). Then tagslam maps the 36 tags from the photos (free tags,
    the fitted camera): 0.50 mm RMS from the printed layout at the fitted spacing, for a tag
    edge of 88 mm (the grid's size is not given: 0.57 % of the edge)."""
    views = phone_detections()
    assert [len(v) for v in views] == [36, 36, 36, 36, 22]
    assert all(set(v) <= set(range(36)) for v in views)
    fit = fit_grid(views, 6, 6, PHONE_SIZE)
    assert fit.rms_px < 1.2 and float(np.median(fit.residuals_px)) < 0.8
    assert fit.spacing == pytest.approx(0.305, abs=0.005)
    # the same detections as a detections-only sequence, the camera the fit's
    f, cx, cy = (float(fit.K[i, j]) for i, j in ((0, 0), (0, 2), (1, 2)))
    cam = CameraModel("cam0", *PHONE_SIZE, f, f, cx, cy, tuple(float(x) for x in fit.dist))
    seq = tmp_path / "phones"
    seq.mkdir()
    write_sequence_yaml(seq / "sequence.yaml", "phones", cam, TagSpec("tag36h11", 0.088), 1.0)
    write_frames_csv(seq / "frames.csv", [FrameInfo(k, float(k)) for k in range(5)], seq)
    dets = [
        Detection(frame=k, tag_id=t, corners_px=c)
        for k, v in enumerate(views)
        for t, c in v.items()
    ]
    write_detections_csv(seq / "detections.csv", dets, exact=True)
    args = ["--config", "aprilgrid", "--no-progress", "--no-plots"]
    assert run_cli("optimize", seq, "--out", tmp_path / "map", *args) == 0
    est = {t: e.T_world_tag for t, e in read_tags_yaml(tmp_path / "map" / "tags.yaml").items()}
    printed = dict(aprilgrid_layout(0, 6, 6, 0.088, fit.spacing))
    A = align_tag_maps(est, printed)
    assert A is not None
    err = tag_map_error(est, printed, A)
    rmse = err["position_rmse_m"]
    assert err["tags"] == 36 and rmse is not None and rmse < 1e-3  # the 1.0 mm RMS


AT_36 = [
    "1520525725372653511.png",
    "EuRoC.png",
    "TUM_VI.png",
    "r45.png",
]  # right.png, top.png, top_right.png: test_detect_engines' oblique views


@needs_eth
@pytest.mark.parametrize(
    "name, n", [*((name, 36) for name in AT_36), ("iphone.png", 66), ("two_boards.png", 72)]
)
def test_every_shared_aprilgrid_photo_is_found_whole(name, n):
    """The aprilgrid preset finds, on each shared AprilGrid photo not tested elsewhere (the phone
    photos: above), every tag apriltags2-ethz finds (its counts: 36 a grid; iphone.png's grid
    holds 66, two_boards.png 2 x 36), ids 0 .. n-1 only."""
    root = shared_data("aprilgrid_photos")
    cfg = load_config("aprilgrid").detector
    det = make_detector(cfg, "tag36h11")
    image = cv2.imread(str(root / name), cv2.IMREAD_GRAYSCALE)
    assert image is not None
    ids = [d.tag_id for d in detect_image(det, image, 0, edge_cells(cfg, det))]
    assert sorted(ids) == list(range(n))
