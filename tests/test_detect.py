"""Detection: synthetic renders, the cache, unreadable images, duplicates, and real photographs."""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np
import pytest

import tagslam.detection.detect as detect_mod
from conftest import shared_data
from tagslam.core.camera import CameraModel
from tagslam.core.config import DetectorConfig
from tagslam.core.errors import ConfigError, DetectionError
from tagslam.core.records import FrameInfo, Sequence, TagSpec
from tagslam.detection.aruco import aruco_dictionary
from tagslam.detection.detect import (
    DetectionResult,
    cache_key,
    cache_paths,
    default_cache_dir,
    detect_image,
    detect_sequence,
    make_detector,
)

# --- synthetic renders -----------------------------------------------------------------------


def render(
    markers: Iterable[tuple[int, tuple[float, float], float]],
    seed: int = 0,
    family: str = "tag36h11",
    warp_px: float = 12.0,
    size: tuple[int, int] = (640, 480),
) -> tuple[np.ndarray, list[tuple[int, np.ndarray]]]:
    """A grey image with markers ``(id, top-left (x, y), side px)`` pasted in, each with a white
    quiet zone and a random perspective warp; returns the image and the true corners (TL, TR,
    BR, BL of the black square, pixel-centre coordinates)."""
    rng = np.random.default_rng(seed)
    w, h = size
    image = np.full((h, w), 110, np.uint8)
    dictionary = aruco_dictionary(family)
    truth = []
    for tag_id, (x, y), side in markers:
        n = 96
        q = n // 4  # quiet zone: 2 of the 8 modules
        tile = np.full((n + 2 * q, n + 2 * q), 255, np.uint8)
        marker = cv2.aruco.generateImageMarker(dictionary, tag_id, n, borderBits=1)
        tile[q : q + n, q : q + n] = marker
        m = tile.shape[0]
        # Pixel-centre coordinates: the marker's outer edge is half a pixel outside its pixels.
        src_tile = np.array([[0, 0], [m, 0], [m, m], [0, m]], np.float32) - 0.5
        src_marker = np.array([[q, q], [q + n, q], [q + n, q + n], [q, q + n]], np.float32) - 0.5
        scale = side / n
        dst = (src_tile + 0.5) * scale + np.array([x - q * scale, y - q * scale], np.float32) - 0.5
        dst += rng.uniform(-warp_px, warp_px, (4, 2)).astype(np.float32)
        H = cv2.getPerspectiveTransform(src_tile, dst)
        warped = cv2.warpPerspective(tile, H, (w, h), flags=cv2.INTER_AREA, borderValue=0)
        mask = cv2.warpPerspective(
            np.full_like(tile, 255), H, (w, h), flags=cv2.INTER_NEAREST, borderValue=0
        )
        image[mask > 0] = warped[mask > 0]
        truth.append((tag_id, cv2.perspectiveTransform(src_marker[None], H)[0].astype(np.float64)))
    noise = rng.normal(0.0, 2.0, image.shape)
    return np.clip(image + noise, 0, 255).astype(np.uint8), truth


SCENE = [(0, (60, 60), 110), (5, (400, 70), 100), (17, (90, 300), 95), (42, (410, 290), 115)]


def test_make_detector_follows_the_config():
    cfg = DetectorConfig(
        corner_refinement="contour",
        refinement_window=7,
        refinement_max_iterations=12,
        refinement_min_accuracy=0.05,
    )
    detector = make_detector(cfg, "tag36h11")
    assert isinstance(detector, cv2.aruco.ArucoDetector)
    p = detector.getDetectorParameters()
    assert p.cornerRefinementMethod == cv2.aruco.CORNER_REFINE_CONTOUR
    assert (p.cornerRefinementWinSize, p.cornerRefinementMaxIterations) == (7, 12)
    assert p.cornerRefinementMinAccuracy == pytest.approx(0.05)
    assert p.markerBorderBits == 1
    for name, value in detect_mod.TUNED_PARAMETERS.items():
        assert getattr(p, name) == value
    # family "auto" takes the sequence's; an explicit one wins.
    auto = make_detector(DetectorConfig(), "tag36h11")
    assert isinstance(auto, cv2.aruco.ArucoDetector)
    assert auto.getDictionary().markerSize == 6
    explicit = make_detector(DetectorConfig(family="4x4_50"), "tag36h11")
    assert isinstance(explicit, cv2.aruco.ArucoDetector)
    assert explicit.getDictionary().markerSize == 4
    with pytest.raises(ConfigError, match="tag99"):
        make_detector(DetectorConfig(), "tag99")
    with pytest.raises(ConfigError, match="corner_refinement"):
        make_detector(DetectorConfig(corner_refinement="magic"), "tag36h11")


# Contour refinement fits lines to the thresholded contour and lands ~1 px off on these renders.
@pytest.mark.parametrize(("refinement", "tolerance_px"), [("subpix", 0.5), ("contour", 1.25)])
def test_detect_image_finds_ids_and_corners(refinement, tolerance_px):
    image, truth = render(SCENE, seed=3)
    detector = make_detector(DetectorConfig(corner_refinement=refinement), "tag36h11")
    dets = detect_image(detector, image, frame=9)
    assert [d.tag_id for d in dets] == sorted(i for i, _ in truth)
    assert all(d.frame == 9 for d in dets)
    by_id = {d.tag_id: d for d in dets}
    worst = max(np.abs(by_id[i].corners_px - c).max() for i, c in truth)
    assert worst < tolerance_px, f"corner error {worst:.3f} px"


def test_corner_order_is_tl_tr_br_bl():
    image, _ = render([(7, (200, 150), 160)], warp_px=0.0)
    (d,) = detect_image(make_detector(DetectorConfig(), "tag36h11"), image, 0)
    c = d.corners_px
    assert c[0, 0] < c[1, 0] and c[0, 1] < c[3, 1]  # TL left of TR, above BL
    assert c[2, 0] > c[3, 0] and c[2, 1] > c[1, 1]  # BR right of BL, below TR
    # The winding is clockwise on screen (y down): positive shoelace sum.
    x, y = c[:, 0], c[:, 1]
    assert np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)) > 0


# --- the sequence stage ----------------------------------------------------------------------


def make_image_seq(
    root: Path, images: Iterable[np.ndarray | bytes | None], family: str = "tag36h11"
) -> Sequence:
    """A sequence in ``root`` whose frame i has image i (an array is written as PNG, bytes as
    they are, None: a path that does not exist)."""
    (root / "images").mkdir(parents=True, exist_ok=True)
    frames = []
    for i, im in enumerate(images):
        p = root / "images" / f"{i:04d}.png"
        if isinstance(im, np.ndarray):
            cv2.imwrite(str(p), im)
        elif isinstance(im, bytes):
            p.write_bytes(im)
        frames.append(FrameInfo(index=i, stamp=0.1 * i, image=p))
    cam = CameraModel("cam0", 640, 480, 500.0, 500.0, 320.0, 240.0)
    return Sequence(
        root=root,
        name="tiny",
        camera=cam,
        tags=TagSpec(family=family, default_size=0.1),
        frames=tuple(frames),
        frame_rate=10.0,
    )


def assert_same_detections(a: DetectionResult, b: DetectionResult, atol: float = 1e-4) -> None:
    assert a.detections.keys() == b.detections.keys()
    for f in a.detections:
        assert [d.tag_id for d in a.detections[f]] == [d.tag_id for d in b.detections[f]]
        for da, db in zip(a.detections[f], b.detections[f]):
            np.testing.assert_allclose(da.corners_px, db.corners_px, atol=atol)


def test_detect_sequence_cache_and_unreadable_images(tmp_path, caplog):
    img0, _truth0 = render(SCENE, seed=1)
    img3, _ = render(SCENE[:2], seed=2)
    seq = make_image_seq(tmp_path / "seq", [img0, None, b"this is not a png", img3])
    cfg = DetectorConfig(workers=1)
    with caplog.at_level(logging.WARNING, logger="tagslam.detection.detect"):
        first = detect_sequence(seq, cfg)
    assert first.ms_per_frame is not None
    assert first.source == "images" and first.ms_per_frame > 0
    assert first.unreadable_frames == [1, 2]
    assert set(first.detections) == {0, 1, 2, 3}
    assert [d.tag_id for d in first.detections[0]] == [0, 5, 17, 42]
    assert [d.tag_id for d in first.detections[3]] == [0, 5]
    assert first.detections[1] == [] and first.detections[2] == []
    msgs = [r.getMessage() for r in caplog.records]
    assert sum("frame 1" in m and "0001.png" in m for m in msgs) == 1
    assert sum("frame 2" in m and "0002.png" in m for m in msgs) == 1

    key = cache_key(seq, cfg)
    csv_path, meta_path = cache_paths(default_cache_dir(seq), key)  # not a tagslam folder: ~/.cache
    assert csv_path.is_file() and meta_path.is_file()
    assert json.loads(meta_path.read_text())["unreadable_frames"] == [1, 2]

    again = detect_sequence(seq, DetectorConfig(workers=3))  # workers do not change the key
    assert again.source == "cache" and again.ms_per_frame == pytest.approx(
        first.ms_per_frame
    )  # measured then
    assert again.unreadable_frames == [1, 2]
    assert_same_detections(first, again)

    assert detect_sequence(seq, cfg, overwrite=True).source == "images"
    assert detect_sequence(seq, DetectorConfig(workers=1, cache=False)).source == "images"
    # A changed detector setting or a touched image is another key.
    other = DetectorConfig(workers=1, corner_refinement="none")
    assert detect_sequence(seq, other).source == "images"
    assert seq.frames[0].image is not None
    st = os.stat(seq.frames[0].image)
    os.utime(seq.frames[0].image, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    assert cache_key(seq, cfg) != key
    assert detect_sequence(seq, cfg).source == "images"


def test_explicit_cache_dir_and_an_unwritable_one(tmp_path, caplog):
    img, _ = render(SCENE[:1], seed=4)
    seq = make_image_seq(tmp_path / "seq", [img])
    cache = tmp_path / "elsewhere"
    assert detect_sequence(seq, DetectorConfig(workers=1), cache_dir=cache).source == "images"
    assert any(p.name.startswith("detections-") for p in cache.iterdir())
    assert detect_sequence(seq, DetectorConfig(workers=1), cache_dir=cache).source == "cache"

    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    with caplog.at_level(logging.WARNING, logger="tagslam.detection.detect"):
        res = detect_sequence(seq, DetectorConfig(workers=1), cache_dir=blocker / "cache")
    assert res.source == "images" and [d.tag_id for d in res.detections[0]] == [0]
    assert any("cannot write the detection cache" in r.getMessage() for r in caplog.records)


def test_duplicate_ids_in_a_frame_are_dropped(tmp_path, caplog):
    img, _ = render([(3, (60, 60), 100), (3, (400, 60), 100), (8, (230, 300), 100)], seed=5)
    seq = make_image_seq(tmp_path / "seq", [img])
    with caplog.at_level(logging.WARNING, logger="tagslam.detection.detect"):
        res = detect_sequence(seq, DetectorConfig(workers=1, cache=False))
    assert [d.tag_id for d in res.detections[0]] == [8]
    assert res.duplicate_ids == 2
    assert any("frame 0" in r.getMessage() and "tag 3" in r.getMessage() for r in caplog.records)


def test_worker_threads_give_the_same_detections(tmp_path):
    images = [render(SCENE, seed=10 + i)[0] for i in range(4)]
    seq = make_image_seq(tmp_path / "seq", images)
    serial = detect_sequence(seq, DetectorConfig(workers=1, cache=False))
    parallel = detect_sequence(seq, DetectorConfig(workers=2, cache=False))
    assert parallel.source == "images"
    assert_same_detections(serial, parallel, atol=1e-6)
    assert sum(len(v) for v in parallel.detections.values()) == 16


def test_detections_csv_when_there_are_no_images(tmp_path, caplog):
    root = tmp_path / "seq"
    root.mkdir()
    csv = root / "detections.csv"
    row = "10,10,60,10,60,60,10,60"
    csv.write_text(
        "frame,tag_id,u0,v0,u1,v1,u2,v2,u3,v3\n"
        f"0,4,{row}\n"
        f"0,6,{row}\n"
        f"0,6,{row}\n"  # a duplicate: both dropped
        "2,4,nan,10,60,10,60,60,10,60\n"  # NaN corners: skipped with a warning
        f"2,5,{row}\n"
    )
    cam = CameraModel("cam0", 640, 480, 500.0, 500.0, 320.0, 240.0)
    seq = Sequence(
        root=root,
        name="csv",
        camera=cam,
        tags=TagSpec("tag36h11", 0.1),
        frames=tuple(FrameInfo(i, 0.1 * i) for i in range(3)),
        frame_rate=10.0,
        detections_file=csv,
    )
    with caplog.at_level(logging.WARNING):
        res = detect_sequence(seq, DetectorConfig())
    assert res.source == "detections.csv" and res.ms_per_frame is None
    assert {f: [d.tag_id for d in v] for f, v in res.detections.items()} == {0: [4], 1: [], 2: [5]}
    assert res.duplicate_ids == 2
    assert any("NaN" in r.getMessage() for r in caplog.records)

    bare = Sequence(root, "bare", cam, TagSpec("tag36h11", 0.1), seq.frames, 10.0)
    with pytest.raises(DetectionError, match="neither images"):
        detect_sequence(bare, DetectorConfig())


# --- real photographs ------------------------------------------------------------------------


def test_real_dt_apriltags_photos():
    root = shared_data("dt_apriltags")
    detector = make_detector(DetectorConfig(), "tag36h11")
    present = {22, 24, 58, 85, 144, 198}  # the tags on the board these photos show
    cases = (
        ("test_image_multiple_01.png", {22, 24, 58, 85, 144}),
        ("test_image_multiple_03.png", present),
    )
    for name, expected in cases:
        image = cv2.imread(str(root / name), cv2.IMREAD_GRAYSCALE)
        assert image is not None
        assert image.shape == (480, 640)
        found = {d.tag_id for d in detect_image(detector, image, 0)}
        assert expected <= found <= present, f"{name}: found {sorted(found)}"


def _read_pytagmapper_tags(path: Path) -> dict[int, np.ndarray]:
    """``tags_N.txt``: per tag, a line with its id then 4 lines 'u v' (the author's detections)."""
    lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    out = {}
    for k in range(0, len(lines), 5):
        out[int(lines[k][0])] = np.array([[float(v) for v in ln] for ln in lines[k + 1 : k + 5]])
    return out


def test_real_pytagmapper_photos_agree_with_the_authors_detections():
    """The author's tags_N.txt came from OpenCV's ArUco detector without corner refinement, in
    OpenCV's order (TL, TR, BR, BL): the same order as ours, no shift and no reversal."""
    root = shared_data("pytagmapper_table")
    plain = make_detector(DetectorConfig(corner_refinement="none"), "aruco_original")
    refined = make_detector(DetectorConfig(), "aruco_original")
    errors_plain: list[float] | np.ndarray
    errors_refined: list[float] | np.ndarray
    errors_plain, errors_refined = [], []
    for n in (0, 5, 13, 14):
        image = cv2.imread(str(root / f"image_{n}.png"), cv2.IMREAD_GRAYSCALE)
        assert image is not None
        assert image.shape == (1080, 1920)
        theirs = _read_pytagmapper_tags(root / f"tags_{n}.txt")
        for detector, errors in ((plain, errors_plain), (refined, errors_refined)):
            ours = {d.tag_id: d.corners_px for d in detect_image(detector, image, n)}
            assert set(ours) == set(theirs), f"image_{n}: {sorted(ours)} vs {sorted(theirs)}"
            for tag_id, c in theirs.items():
                # Of the 8 orderings of a square (4 shifts x 2 windings), the identity fits best.
                c_ours = ours[tag_id]
                windings = (c_ours, c_ours[::-1])
                orderings = [np.roll(o, s, axis=0) for o in windings for s in range(4)]
                fits = [np.abs(o - c).max() for o in orderings]
                assert int(np.argmin(fits)) == 0, f"image_{n} tag {tag_id}: {np.round(fits, 1)}"
                errors.extend(np.linalg.norm(ours[tag_id] - c, axis=1))
    errors_plain, errors_refined = np.array(errors_plain), np.array(errors_refined)
    assert np.median(errors_plain) < 0.1 and errors_plain.max() < 3.0
    # Sub-pixel refinement moves the corners (their integer corners are 1-2 px off the edges).
    assert np.median(errors_refined) < 2.0 and errors_refined.max() < 8.0


def test_aprilgrid_preset_detects_two_bit_border_tags():
    """Kalibr's AprilGrid tags have a 2-bit border: the preset finds them with corners on the
    black square's corners; the 1-bit default does not find them."""
    from tagslam.core.config import load_config
    from tagslam.detection.aruco import aruco_dictionary

    d = aruco_dictionary("tag36h11")
    cell = 20
    tag = cv2.aruco.generateImageMarker(d, 7, (6 + 4) * cell, borderBits=2)  # 6x6 bits + 2+2 border
    img: np.ndarray = np.full((480, 640), 255, np.uint8)
    x0, y0 = 200, 120
    img[y0 : y0 + tag.shape[0], x0 : x0 + tag.shape[1]] = tag
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    cfg = load_config("aprilgrid").detector
    found = detect_image(make_detector(cfg, "tag36h11"), img, 0)
    assert [f.tag_id for f in found] == [7]
    n = tag.shape[
        0
    ]  # pixels x0 .. x0+n-1: edges at x0-0.5 and x0+n-0.5 (pixel centres are integers)
    lo, hi = np.array([x0, y0]) - 0.5, np.array([x0, y0]) + n - 0.5
    expect = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    assert np.abs(found[0].corners_px - expect).max() < 0.5
    default = load_config("default").detector
    assert [f.tag_id for f in detect_image(make_detector(default, "tag36h11"), img, 0)] != [7]


def test_the_family_table_holds_opencvs_id_counts():
    from tagslam.core.families import FAMILIES, family_size

    for family in FAMILIES:
        assert family_size(family) == aruco_dictionary(family).bytesList.shape[0], family
