"""Detection engines (OpenCV, AprilTag 3) and corner refinements on rendered tags of known pose.

Images come from the simulator's renderer (:class:`tagslam.sim.render.MarkerRenderer`) at 320x240,
so that the exact corners are the projection of each tag's black square. AprilTag 3 tests skip
when pupil-apriltags (the ``apriltag3`` / ``test`` extra) is not installed.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import shared_data
from tagslam.core.camera import CameraModel
from tagslam.core.config import APRILTAG3_FAMILIES, CORNER_REFINEMENTS, DetectorConfig, load_config
from tagslam.core.errors import ConfigError, TagslamError
from tagslam.core.geometry import make_T, rot_x, rot_y
from tagslam.core.records import FrameInfo, Sequence, TagSpec
from tagslam.detection.detect import (
    cache_key,
    detect_image,
    detect_sequence,
    detection_settings,
    edge_cells,
    make_detector,
)
from tagslam.sim.render import MarkerRenderer, RenderOptions

HAVE_APRILTAG3 = importlib.util.find_spec("pupil_apriltags") is not None
needs_apriltag3 = pytest.mark.skipif(
    not HAVE_APRILTAG3, reason="pupil-apriltags (the apriltag3 extra) is not installed"
)

CAMERA = CameraModel(
    "cam", 320, 240, 300.0, 300.0, 159.5, 119.5, distortion=(0.04, -0.08, 0.001, -0.001, 0.0)
)
SIZE = 0.1  # m, black square
# (id, x, y, z, turn about y, tilt about x): three tags 20-60 px across, seen obliquely
POSES = [
    (3, -0.17, -0.06, 0.75, 0.35, 0.0),
    (11, 0.12, -0.05, 0.8, -0.5, 0.2),
    (26, 0.0, 0.12, 0.9, 0.1, -0.45),
]


def rendered(family: str = "tag36h11", seed: int = 0) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """A 320x240 image of three tags (blur 0.7 px, noise) and their exact corners, OpenCV order."""
    Ts, ids = [], []
    for tag_id, x, y, z, turn, tilt in POSES:
        R = rot_x(np.pi) @ rot_y(turn) @ rot_x(tilt)  # tag z towards the camera, tag y up
        Ts.append(make_T(R, np.array([x, y, z])))
        ids.append(tag_id)
    T_cam_tag = np.array(Ts)
    image = MarkerRenderer(CAMERA, family, RenderOptions(), seed=seed).render(
        np.array(ids), np.full(len(ids), SIZE), T_cam_tag, 0.0, np.random.default_rng(seed)
    )
    s = SIZE / 2
    square = np.array([[-s, s, 0, 1], [s, s, 0, 1], [s, -s, 0, 1], [-s, -s, 0, 1]]).T
    truth = {}
    for tag_id, T in zip(ids, T_cam_tag):
        uv, _ = CAMERA.project((T @ square)[:3].T)
        truth[tag_id] = uv
    return image, truth


def errors_px(
    cfg: DetectorConfig, family: str, image: np.ndarray, truth: dict[int, np.ndarray]
) -> np.ndarray:
    """Per-corner errors (px) of the detections; every true tag must be found, no other."""
    detector = make_detector(cfg, family)
    dets = detect_image(detector, image, 0, edge_cells(cfg, detector))
    assert sorted(d.tag_id for d in dets) == sorted(truth), [d.tag_id for d in dets]
    return np.concatenate([np.linalg.norm(d.corners_px - truth[d.tag_id], axis=1) for d in dets])


@needs_apriltag3
@pytest.mark.parametrize("family", APRILTAG3_FAMILIES)
def test_apriltag3_corners_come_in_tagslams_order_and_pixels(family):
    """AprilTag 3's corners, converted, land on the exact ones: same order (TL, TR, BR, BL) and
    the pixel-centre convention (its own is 0.5 px off), for each family it offers."""
    image, truth = rendered(family)
    e = errors_px(
        DetectorConfig(engine="apriltag3", corner_refinement="none", quad_decimate=1.0),
        family,
        image,
        truth,
    )
    assert e.max() < 0.5 and np.median(e) < 0.25, np.round(e, 2)


# Measured worst corners on these 32-41 px tags (seeds 0, 1): none 1.13, contour 1.43, subpix
# 1.89 (cornerSubPix wanders on small oblique tags), apriltag 0.58, edges 0.34 px.
LIMITS_PX = {"none": 1.5, "contour": 1.8, "subpix": 2.3, "apriltag": 0.8, "edges": 0.5}


@pytest.mark.parametrize("refinement", CORNER_REFINEMENTS)
def test_every_opencv_refinement_runs(refinement):
    image, truth = rendered()
    e = errors_px(DetectorConfig(corner_refinement=refinement), "tag36h11", image, truth)
    assert e.max() < LIMITS_PX[refinement], (refinement, np.round(e, 2))


@needs_apriltag3
@pytest.mark.parametrize("refinement", ["none", "edges"])
@pytest.mark.parametrize("decimate", [1.0, 2.0])
def test_every_apriltag3_refinement_runs(refinement, decimate):
    image, truth = rendered(seed=1)
    cfg = DetectorConfig(engine="apriltag3", corner_refinement=refinement, quad_decimate=decimate)
    e = errors_px(cfg, "tag36h11", image, truth)
    assert e.max() < 0.5, (refinement, decimate, np.round(e, 2))


def _one_line(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert isinstance(exc.value, TagslamError) and "\n" not in msg and msg
    return msg


@pytest.mark.parametrize(
    ("settings", "family", "words"),
    [
        ({"engine": "apriltag3"}, "aruco_original", ("aruco_original", "engine: opencv")),
        ({"engine": "apriltag3"}, "4x4_50", ("4x4_50", "tag36h11")),
        ({"engine": "apriltag3", "family": "tag36h10"}, "tag36h11", ("tag36h10",)),
        (
            {"engine": "apriltag3", "corner_refinement": "subpix"},
            "tag36h11",
            ("subpix", "edges or none"),
        ),
        (
            {"engine": "apriltag3", "marker_border_bits": 2},
            "tag36h11",
            ("marker_border_bits", "1-bit"),
        ),
        ({"engine": "apriltag3", "quad_decimate": 0.5}, "tag36h11", ("quad_decimate",)),
        ({"engine": "magic"}, "tag36h11", ("detector.engine", "opencv, apriltag3")),
    ],
)
def test_bad_engine_settings_are_one_line_errors(settings, family, words):
    with pytest.raises(ConfigError) as exc:
        make_detector(DetectorConfig(**settings), family)
    msg = _one_line(exc)
    assert all(w in msg for w in words), msg


def test_bad_engine_settings_in_a_config_file_fail_when_loaded():
    with pytest.raises(ConfigError) as exc:
        load_config("default", ["detector.engine=apriltag3", "detector.family=aruco_original"])
    assert "aruco_original" in _one_line(exc)
    with pytest.raises(ConfigError) as exc:
        load_config("aprilgrid", ["detector.engine=apriltag3"])  # 2-bit borders
    assert "marker_border_bits" in _one_line(exc)
    cfg = load_config("default", ["detector.engine=apriltag3", "detector.quad_decimate=2"]).detector
    assert (cfg.engine, cfg.quad_decimate, cfg.refine_edges) == ("apriltag3", 2.0, True)


def test_apriltag3_without_the_package_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pupil_apriltags", None)  # import now raises ImportError
    with pytest.raises(ConfigError) as exc:
        make_detector(DetectorConfig(engine="apriltag3"), "tag36h11")
    msg = _one_line(exc)
    assert "pupil-apriltags" in msg and "tagslam[apriltag3]" in msg and "engine: opencv" in msg


def test_defaults_match_the_default_preset():
    assert load_config("default").detector == DetectorConfig()


# --- the cache key and the sequence stage ----------------------------------------------------


def image_sequence(root: Path, images: list[np.ndarray]) -> Sequence:
    (root / "images").mkdir(parents=True, exist_ok=True)
    frames = []
    for i, im in enumerate(images):
        p = root / "images" / f"{i:04d}.png"
        cv2.imwrite(str(p), im)
        frames.append(FrameInfo(index=i, stamp=0.1 * i, image=p))
    return Sequence(
        root=root,
        name="engines",
        camera=CAMERA,
        tags=TagSpec(family="tag36h11", default_size=SIZE),
        frames=tuple(frames),
        frame_rate=10.0,
    )


def test_cache_key_follows_the_engine_and_only_its_own_settings(tmp_path):
    seq = image_sequence(tmp_path / "s", [rendered()[0]])
    opencv, at3 = DetectorConfig(), DetectorConfig(engine="apriltag3")
    assert cache_key(seq, opencv) != cache_key(seq, at3)
    # each engine's key moves with its own parameters, not with the other's
    assert cache_key(seq, dataclasses.replace(at3, quad_decimate=2.0)) != cache_key(seq, at3)
    assert cache_key(seq, dataclasses.replace(at3, refine_edges=False)) != cache_key(seq, at3)
    assert cache_key(seq, dataclasses.replace(at3, refinement_window=9)) == cache_key(seq, at3)
    assert cache_key(seq, dataclasses.replace(opencv, quad_decimate=2.0)) == cache_key(seq, opencv)
    assert cache_key(seq, dataclasses.replace(opencv, refinement_window=9)) != cache_key(
        seq, opencv
    )
    assert cache_key(seq, dataclasses.replace(at3, workers=1)) == cache_key(seq, at3)
    # OpenCV's settings are what they were before engines: its existing caches stay valid
    assert "engine" not in detection_settings(opencv, "tag36h11")
    assert "quad_decimate" not in detection_settings(opencv, "tag36h11")
    assert json.loads(json.dumps(detection_settings(at3, "tag36h11")["apriltag3_order"])) == [
        [1, 0, 3, 2],
        -0.5,
    ]


@needs_apriltag3
def test_detect_sequence_with_apriltag3_in_threads_and_from_the_cache(tmp_path):
    images = [rendered(seed=s)[0] for s in range(3)]
    truth = rendered()[1]
    seq = image_sequence(tmp_path / "s", images)
    cfg = DetectorConfig(engine="apriltag3", workers=2)
    first = detect_sequence(seq, cfg, cache_dir=tmp_path / "cache")
    assert first.source == "images" and first.count == 3 * len(truth)
    one = detect_sequence(seq, dataclasses.replace(cfg, workers=1, cache=False))
    again = detect_sequence(seq, cfg, cache_dir=tmp_path / "cache")
    assert again.source == "cache"
    for other in (one, again):
        for f in first.detections:
            for a, b in zip(first.detections[f], other.detections[f]):
                assert a.tag_id == b.tag_id
                np.testing.assert_allclose(a.corners_px, b.corners_px, atol=1e-4)
    opencv = detect_sequence(seq, DetectorConfig(), cache_dir=tmp_path / "cache")
    assert opencv.source == "images"  # another engine: not the apriltag3 cache


# --- real photographs ------------------------------------------------------------------------


@needs_apriltag3
def test_real_dt_apriltags_photos_both_engines_agree():
    """On real photos both engines find the same tags where both find them, with corners in the
    same order and within a pixel of each other (the photos have no ground truth)."""
    root = shared_data("dt_apriltags")
    at3 = make_detector(
        DetectorConfig(engine="apriltag3", corner_refinement="none", quad_decimate=1.0), "tag36h11"
    )
    cfg = DetectorConfig()
    ocv = make_detector(cfg, "tag36h11")
    diffs: list[float] = []
    for name in ("test_image_multiple_01.png", "test_image_multiple_03.png"):
        image = cv2.imread(str(root / name), cv2.IMREAD_GRAYSCALE)
        assert image is not None
        a = {d.tag_id: d.corners_px for d in detect_image(at3, image, 0)}
        b = {d.tag_id: d.corners_px for d in detect_image(ocv, image, 0, edge_cells(cfg, ocv))}
        common = set(a) & set(b)
        assert len(common) >= 4, (name, sorted(a), sorted(b))
        diffs.extend(np.linalg.norm(a[i] - b[i], axis=1).max() for i in common)
    assert np.median(diffs) < 0.5 and max(diffs) < 1.5, np.round(diffs, 2)


# --- the ETH engine (Kalibr's AprilGrid detector) and engine: auto ---------------------------

HAVE_ETH = importlib.util.find_spec("apriltags_eth") is not None
needs_eth = pytest.mark.skipif(not HAVE_ETH, reason="apriltags2-ethz (the eth engine) is absent")


def aprilgrid_view(width: int = 640, height: int = 480, seed: int = 3):
    """A rendered Kalibr AprilGrid, turned and tilted, and its exact corners."""
    from tagslam.sim.grid import AprilGrid, T_cam_board_view, render_aprilgrid

    f = 500.0 * width / 640
    cam = CameraModel("c", width, height, f, f, (width - 1) / 2, (height - 1) / 2)
    grid = AprilGrid()
    return render_aprilgrid(cam, grid, T_cam_board_view(grid, 1.0, 40.0, 10.0, 15.0), seed=seed)


def test_auto_picks_eth_for_kalibr_tags_and_opencv_for_the_rest(monkeypatch, caplog):
    from tagslam.detection import detect

    grid = load_config("aprilgrid").detector
    assert grid.engine == "auto"
    assert detect.resolve_engine(DetectorConfig(), "tag36h11") == "opencv"  # 1-bit AprilTags
    assert detect.resolve_engine(DetectorConfig(), "4x4_50") == "opencv"
    assert detect.resolve_engine(dataclasses.replace(grid, engine="opencv"), "x") == "opencv"
    subpix = dataclasses.replace(grid, corner_refinement="subpix")  # OpenCV's refinement asked
    assert detect.resolve_engine(subpix, "tag36h11") == "opencv"
    if HAVE_ETH:
        assert detect.resolve_engine(grid, "tag36h11") == "eth"
    monkeypatch.setattr(detect, "eth_available", lambda: False)
    monkeypatch.setattr(detect, "_warned_no_eth", False)
    assert detect.resolve_engine(grid, "tag36h11") == "opencv"
    assert "apriltags2-ethz is not installed" in caplog.text


@pytest.mark.parametrize(
    ("settings", "words"),
    [
        ({"marker_border_bits": 1}, ("2-bit border", "got family 'tag36h11'")),
        ({"family": "tag25h9"}, ("tag25h9",)),
        ({"corner_refinement": "subpix"}, ("subpix", "edges or none")),
        ({"corner_refinement": "none", "quad_decimate": 2.0}, ("quad_decimate", "edges")),
        ({"quad_decimate": 0.5}, ("quad_decimate", "at least 1", "or 0")),
    ],
)
def test_bad_eth_settings_are_one_line_errors(settings, words):
    base = {"engine": "eth", "family": "tag36h11", "marker_border_bits": 2}
    with pytest.raises(ConfigError) as e:
        make_detector(DetectorConfig(**{**base, **settings}), "tag36h11")
    msg = str(e.value)
    assert "\n" not in msg and all(w in msg for w in words), msg


@needs_eth
@pytest.mark.parametrize(
    ("refinement", "decimate"), [("none", 1.0), ("edges", 1.0), ("edges", 2.0)]
)
def test_eth_corners_come_in_tagslams_order_and_pixels(refinement, decimate):
    """On a rendered AprilGrid every ETH detection is a grid tag with its exact corners, in
    tagslam's order (measured median 0.06 px; decimated by 2 on a 960x720 view)."""
    image, truth = aprilgrid_view(*((960, 720) if decimate > 1 else (640, 480)))
    cfg = DetectorConfig(
        engine="eth", marker_border_bits=2, corner_refinement=refinement, quad_decimate=decimate
    )
    det = make_detector(cfg, "tag36h11")
    found = detect_image(det, image, 0, edge_cells(cfg, det))
    assert {d.tag_id for d in found} <= set(range(36))
    errs = [np.abs(d.corners_px - truth[d.tag_id]).max() for d in found if d.tag_id in truth]
    assert len(errs) >= 0.9 * len(truth)
    assert np.median(errs) < 0.2 and max(errs) < 1.0, np.round(errs, 2)


def test_quad_decimate_0_decimates_by_image_size(tmp_path):
    """``quad_decimate: 0`` (the aprilgrid preset's) searches images up to 1920x1080 whole and
    larger ones at the largest whole factor that keeps 2 MP; its cache key is its own."""
    from tagslam.detection.eth import search_decimation

    sizes = [(640, 480), (1024, 1024), (1920, 1080), (3840, 2160), (3072, 4080), (6000, 4000)]
    assert [search_decimation(w, h) for w, h in sizes] == [1, 1, 1, 2, 2, 3]
    grid = load_config("aprilgrid").detector
    assert grid.quad_decimate == 0.0
    seq = image_sequence(tmp_path, [np.zeros((8, 8), np.uint8)])
    one = dataclasses.replace(grid, engine="eth", quad_decimate=1.0)
    assert cache_key(seq, dataclasses.replace(one, quad_decimate=0.0)) != cache_key(seq, one)


@needs_eth
def test_eth_by_image_size_finds_a_large_image_s_tags_as_decimate_2():
    """A 960x720 grid view in a 3000x3000 image: searched at half size (9 MP), the corners
    edge-fitted on the full image, the same as ``quad_decimate: 2``; on the 960x720 view alone,
    the same as 1 (not decimated)."""
    image, truth = aprilgrid_view(960, 720)
    big = np.full((3000, 3000), 255, np.uint8)
    big[1000:1720, 1000:1960] = image
    found = {}
    for decimate, img in ((0.0, big), (2.0, big), (0.0, image), (1.0, image)):
        cfg = DetectorConfig(engine="eth", marker_border_bits=2, quad_decimate=decimate)
        det = make_detector(cfg, "tag36h11")
        dets = detect_image(det, img, 0, edge_cells(cfg, det))
        found[(decimate, img.shape)] = {d.tag_id: d.corners_px for d in dets}
    a, b = found[(0.0, big.shape)], found[(2.0, big.shape)]
    assert len(a) >= 0.9 * len(truth) and a.keys() == b.keys()
    assert all(np.array_equal(a[t], b[t]) for t in a)
    c, d = found[(0.0, image.shape)], found[(1.0, image.shape)]
    assert c.keys() == d.keys() and all(np.array_equal(c[t], d[t]) for t in c)
    errs = [np.abs(a[t] - truth[t] - 1000).max() for t in a if t in truth]
    assert np.median(errs) < 0.2, np.round(errs, 2)


@needs_eth
def test_detect_sequence_records_the_engine_and_keys_the_cache_by_it(tmp_path):
    image = aprilgrid_view()[0]
    seq = image_sequence(tmp_path / "s", [image])
    grid = load_config("aprilgrid").detector
    opencv = dataclasses.replace(grid, engine="opencv")
    assert cache_key(seq, grid) != cache_key(seq, opencv)
    assert cache_key(seq, grid) == cache_key(seq, dataclasses.replace(grid, engine="eth"))
    assert detection_settings(grid, "tag36h11")["engine"] == "eth"
    first = detect_sequence(seq, grid, cache_dir=tmp_path / "cache")
    assert (first.source, first.engine) == ("images", "eth")
    again = detect_sequence(seq, grid, cache_dir=tmp_path / "cache")
    assert (again.source, again.engine) == ("cache", "eth")
    other = detect_sequence(seq, opencv, cache_dir=tmp_path / "cache")
    assert (other.source, other.engine) == ("images", "opencv")
    assert first.count > other.count  # measured: 34 vs 27 of the 36 in view


# The shared AprilGrid photos up to 1920x1080 and the tags apriltags2-ethz finds in each (the
# issue's count; the 3072x4080 phone photos, 36 tags each and 22 in phone_004.jpg, are
# benchmarks/corners.py's: 3-4 s an image).
GRID_PHOTOS = {
    "1520525725372653511.png": 36,
    "EuRoC.png": 36,
    "TUM_VI.png": 36,
    "r45.png": 36,
    "right.png": 36,
    "top.png": 36,
    "top_right.png": 36,
    "iphone.png": 66,
    "two_boards.png": 72,
}


@needs_eth
def test_real_aprilgrid_photos_oblique_views_are_found_whole():
    """Every tag of the shared AprilGrid photos, the oblique views where OpenCV finds 19, 17
    and 14 of the 36 tags included: the aprilgrid preset (engine auto: eth, quad_decimate 0:
    these, up to 1920x1080, searched whole) finds them all, and no id off the grid (ids 0..n-1)."""
    root = shared_data("aprilgrid_photos")
    cfg = load_config("aprilgrid").detector
    det = make_detector(cfg, "tag36h11")
    for name, n in GRID_PHOTOS.items():
        image = cv2.imread(str(root / name), cv2.IMREAD_GRAYSCALE)
        assert image is not None
        ids = [d.tag_id for d in detect_image(det, image, 0, edge_cells(cfg, det))]
        assert sorted(ids) == list(range(n)), (name, ids)
