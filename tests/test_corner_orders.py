"""Corner orders, established against independent poses (see tagslam/corner_orders.py)."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import pytest

from tagslam.core.corner_orders import CORNER_ORDERS, from_opencv, order_for, to_opencv

# the 8 orders of a square's corners: 4 cyclic shifts, each possibly reversed
SQUARE_ORDERS = [
    p
    for p in itertools.permutations(range(4))
    if all((p[(i + 1) % 4] - p[i]) % 4 in (1, 3) for i in range(4))
]


def test_round_trip_and_auto():
    c = np.array([[1.0, 2.0], [3.0, 2.0], [3.0, 4.0], [1.0, 4.0]])
    for name in ("opencv", "apriltag", "apriltag3", "eth", "aprilgrid"):
        assert np.allclose(to_opencv(from_opencv(c, name), name), c)
    assert order_for("auto", "apriltag_msgs/msg/ApriltagArrayStamped") == "apriltag"
    assert order_for("auto", "apriltag_msgs/msg/AprilTagDetectionArray") == "apriltag3"
    assert order_for("auto", None) == "opencv" and order_for("apriltag", "x") == "apriltag"


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    from tagslam.io.sequence import read_detections_csv, read_sequence
    from tagslam.sim.simulate import simulate

    seq = read_sequence(
        simulate("corridor", tmp_path_factory.mktemp("co") / "c", seed=2, frames=40)
    )
    assert seq.groundtruth_dir is not None
    return seq, read_detections_csv(seq.groundtruth_dir / "corners.csv")


def test_apriltag3_order_against_the_simulators_true_corners(rendered):
    """Run the AprilTag 3 library on rendered tags whose true corners are known: every
    detection matches them with the 'apriltag3' order and offset, and with no other order."""
    pupil = pytest.importorskip(
        "pupil_apriltags", reason="pupil-apriltags (the test extra) is not installed"
    )
    seq, truth = rendered
    det = pupil.Detector(families="tag36h11")
    assert CORNER_ORDERS["apriltag3"] is not None
    perm, offset = CORNER_ORDERS["apriltag3"]
    n, errs = 0, []
    for f in seq.frames[::4]:
        img = cv2.imread(str(f.image), cv2.IMREAD_GRAYSCALE)
        true = {d.tag_id: d.corners_px for d in truth.get(f.index, [])}
        for d in det.detect(img):
            if d.tag_id not in true:
                continue
            c = np.asarray(d.corners, float) + offset
            fits = {p: np.abs(c[list(p)] - true[d.tag_id]).max() for p in SQUARE_ORDERS}
            assert min(fits, key=fits.__getitem__) == perm, (f.index, d.tag_id, fits)
            errs.append(fits[perm])
            n += 1
    assert n >= 20
    assert np.median(errs) < 0.3  # measured 0.17 px; without the 0.5 px offset 0.54 px


def test_opencv_order_against_the_simulators_true_corners(rendered):
    from tagslam.core.config import DetectorConfig
    from tagslam.detection.detect import detect_image, edge_cells, make_detector

    seq, truth = rendered
    cfg = DetectorConfig()
    detector = make_detector(cfg, "tag36h11")
    n = 0
    for f in seq.frames[::4]:
        img = cv2.imread(str(f.image), cv2.IMREAD_GRAYSCALE)
        assert img is not None
        true = {d.tag_id: d.corners_px for d in truth.get(f.index, [])}
        for d in detect_image(detector, img, f.index, edge_cells(cfg, detector)):
            if d.tag_id in true:
                assert np.abs(d.corners_px - true[d.tag_id]).max() < 0.5, (f.index, d.tag_id)
                n += 1
    assert n >= 20


@pytest.fixture(scope="module")
def rendered_grid():
    """A rendered Kalibr AprilGrid (tag36h11, 2-bit borders), turned and tilted, with its exact
    corners."""
    from tagslam.core.camera import CameraModel
    from tagslam.sim.grid import AprilGrid, T_cam_board_view, render_aprilgrid

    cam = CameraModel("c", 640, 480, 500.0, 500.0, 319.5, 239.5, (-0.1, 0.02, 0.0, 0.0, 0.0))
    grid = AprilGrid()
    return render_aprilgrid(cam, grid, T_cam_board_view(grid, 1.0, 30.0, 15.0, 20.0), seed=3)


def _fit_orders(found, truth, order: str) -> list[float]:
    """Per detection on the grid, the error of ``order``; asserts no other order fits better."""
    spec = CORNER_ORDERS[order]
    assert spec is not None
    perm, offset = spec
    errs = []
    assert {i for i, _ in found} <= set(range(36))  # no id off the grid
    for tag_id, corners in found:
        if tag_id not in truth:  # at the image's edge
            continue
        c = np.asarray(corners, float).reshape(4, 2) + offset
        fits = {p: np.abs(c[list(p)] - truth[tag_id]).max() for p in SQUARE_ORDERS}
        assert min(fits, key=fits.__getitem__) == perm, (tag_id, fits)
        errs.append(fits[perm])
    return errs


def test_eth_order_against_a_rendered_aprilgrids_true_corners(rendered_grid):
    """The ETH detector (apriltags2-ethz) on a rendered AprilGrid: the 'eth' order fits every
    detection, on the pixel-centre grid (measured median 0.06 px)."""
    eth = pytest.importorskip("apriltags_eth", reason="apriltags2-ethz is not installed")
    image, truth = rendered_grid
    found = [(d.id, d.corners) for d in eth.make_default_detector().extract_tags(image)]
    errs = _fit_orders(found, truth, "eth")
    assert len(errs) >= 30
    assert np.median(errs) < 0.2


def test_aprilgrid_packages_order_against_a_rendered_aprilgrids_true_corners(rendered_grid):
    """The aprilgrid package (measured against the engines, not one itself): its order too."""
    aprilgrid = pytest.importorskip("aprilgrid", reason="the aprilgrid package is not installed")
    if not hasattr(aprilgrid, "Detector"):  # apriltags2-ethz ships a module of that name too
        pytest.skip("the aprilgrid package is not installed (apriltags2-ethz's module is)")
    image, truth = rendered_grid
    found = [(d.tag_id, d.corners) for d in aprilgrid.Detector("t36h11").detect(image)]
    errs = _fit_orders(found, truth, "aprilgrid")
    assert len(errs) >= 20
    assert np.median(errs) < 0.5
