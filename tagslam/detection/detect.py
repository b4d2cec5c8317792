"""Tag detection over a sequence's images, cached per settings.

Three engines (``detector.engine``): OpenCV's ArUco detector (every family), the AprilTag 3
library (:mod:`tagslam.detection.apriltag3`, optional, AprilTag families only) and Kalibr's ETH
AprilTags detector (:mod:`tagslam.detection.eth`, tag36h11 with a 2-bit border: AprilGrids);
``auto`` picks one (:func:`resolve_engine`). Whichever found them, corners are returned in
OpenCV's order: top-left, top-right, bottom-right, bottom-left of the upright marker, in
*distorted* pixels (origin at the centre of the top-left pixel), which is the order
:mod:`tagslam.detection.observe` hands to ``SOLVEPNP_IPPE_SQUARE``.

Detections are cached per sequence and detector settings (hloc's "skip what exists"):
``<cache_dir>/detections-<key>.csv`` in the ``detections.csv`` format plus a JSON sidecar
``detections-<key>.json`` (unreadable frames, dropped duplicates). The key is the SHA-1 of the
settings that change what is detected (engine, family, border bits, corner refinement, the
engine's own parameters and version: for OpenCV the tuned thresholding below) and of every
image's relative path, size and ``mtime_ns``: touching an image or changing a setting
re-detects; changing ``workers`` does not.
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import json
import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Generator, Iterable, Iterator
from contextlib import closing, suppress
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from tagslam.core.config import CORNER_REFINEMENTS, DetectorConfig
from tagslam.core.corner_orders import CORNER_ORDERS
from tagslam.core.errors import ConfigError, DetectionError, SequenceError
from tagslam.core.families import check_family
from tagslam.core.records import Detection, Sequence
from tagslam.detection.apriltag3 import ORDER as APRILTAG3_ORDER
from tagslam.detection.apriltag3 import AprilTag3Detector
from tagslam.detection.apriltag3 import library_version as apriltag3_version
from tagslam.detection.aruco import aruco_dictionary
from tagslam.detection.corners import refine_corners_batch
from tagslam.detection.eth import ORDER as ETH_ORDER
from tagslam.detection.eth import SEARCH_MIN_PIXELS as ETH_SEARCH_MIN_PIXELS
from tagslam.detection.eth import EthDetector
from tagslam.detection.eth import available as eth_available
from tagslam.detection.eth import library_version as eth_version
from tagslam.io.formats import atomic_write_text
from tagslam.io.images import read_gray
from tagslam.io.sequence import read_detections_csv, write_detections_csv

log = logging.getLogger(__name__)

# /2: corners stored exactly (repr), so a run from the cache repeats the detecting run bit for bit
CACHE_FORMAT = "tagslam-detections-cache/2"

_REFINEMENT = {
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
    # "edges": OpenCV's sub-pixel corners, then tagslam.detection.corners' edge-line fit on top.
    "edges": cv2.aruco.CORNER_REFINE_SUBPIX,
}

# Tuned for speed without changing accuracy: adaptive thresholding with windows 3 and 23 px
# instead of OpenCV's 3, 13, 23. On the dt_apriltags photos (640x480, tag36h11) the same tags
# are found at ~60% of the time (3.6 -> 2.2 ms/frame, one thread); on 150 synthetic 640x480
# scenes with 900 tags of 16-140 px, recall 789 vs 790 with OpenCV's defaults. Corners come
# from the sub-pixel refinement on the grey image, not from the threshold: on 960 rendered
# corners the error to the truth is the same (mean 0.154 px, max 0.31 px); on the photos the
# corners moved by < 0.4 px. These values are part of the cache key.
TUNED_PARAMETERS: dict[str, Any] = {
    "adaptiveThreshWinSizeMin": 3,
    "adaptiveThreshWinSizeMax": 23,
    "adaptiveThreshWinSizeStep": 20,
}


# OpenCV's CORNER_REFINE_APRILTAG returns corners shifted by +0.5 px in x and y against its
# other refinements and the pixel-centre convention (the AprilTag library's origin is a pixel's
# corner). Measured: +0.49/+0.46 px on 1,884 rendered corners against their exact projection,
# +0.50/+0.45 px (median) against subpix on the dt_apriltags photos, +0.51/+0.64 on the
# pytagmapper photos. Left in, it acts as a principal-point error; it is taken out here.
APRILTAG_REFINEMENT_OFFSET_PX = 0.5


# What make_detector returns: one per worker thread, none is thread-safe.
Detector = cv2.aruco.ArucoDetector | AprilTag3Detector | EthDetector

_warned_no_eth = False


def resolve_engine(cfg: DetectorConfig, family: str) -> str:
    """The engine that runs: ``cfg.engine``, or for ``auto`` by family and border width.

    ``auto``: ``eth`` for tag36h11 with a 2-bit border (Kalibr's AprilGrids) when the corner
    refinement is one it takes (edges, none) and apriltags2-ethz is installed; else ``opencv``.
    Measured on the 14 shared AprilGrid photos (docs/configuration.md): OpenCV found 13-19 of 36
    tags on the oblique views where ETH found all, and on a rendered grid ETH's corners were
    0.06 px from the truth (median) against OpenCV's 0.3 px. 1-bit AprilTags and ArUco families
    stay with OpenCV plus the edge fit: AprilTag 3 trails it on none of the real sets by more
    than 0.01 px, and takes 2-5x its time (docs/configuration.md).
    """
    global _warned_no_eth
    if cfg.engine != "auto":
        return cfg.engine
    fam = _resolve_family(cfg, family)
    kalibr = fam == "tag36h11" and int(cfg.marker_border_bits) == 2
    if not kalibr or cfg.corner_refinement not in ("edges", "none"):
        return "opencv"
    if not eth_available():
        if not _warned_no_eth:
            log.warning(
                "detector.engine auto: apriltags2-ethz is not installed, detecting the 2-bit "
                "tag36h11 tags with OpenCV (which misses many on oblique views)"
            )
            _warned_no_eth = True
        return "opencv"
    return "eth"


def corner_offset_px(detector: Detector) -> float:
    """What to subtract from this detector's corners to put them on the pixel-centre grid
    (AprilTag 3's are converted by :mod:`tagslam.detection.apriltag3` already)."""
    if isinstance(detector, AprilTag3Detector | EthDetector):
        return 0.0
    method = detector.getDetectorParameters().cornerRefinementMethod
    return APRILTAG_REFINEMENT_OFFSET_PX if method == cv2.aruco.CORNER_REFINE_APRILTAG else 0.0


def edge_cells(cfg: DetectorConfig, detector: Detector) -> int:
    """Cells across the black square when edge refinement is on, else 0."""
    if cfg.corner_refinement != "edges":
        return 0
    if isinstance(detector, AprilTag3Detector):  # AprilTag 3 reads 1-bit borders only
        return int(aruco_dictionary(detector.family).markerSize) + 2
    if isinstance(detector, EthDetector):  # tag36h11, 2-bit border
        return int(aruco_dictionary(detector.family).markerSize) + 4
    return int(detector.getDictionary().markerSize) + 2 * int(cfg.marker_border_bits)


# Edge-fit passes (at most, and the corner move in px below which a marker takes no more), per
# engine: two for every engine. Iterating to convergence on OpenCV's corners (8, 0.02) took the
# rendered sets' RMSE 0.112/0.232/0.462 -> 0.062/0.076/0.131 px (corridor, room, blurred
# corridor) but made both real sets worse: dt_apriltags' square fit 0.843 -> 0.845 px and
# pytagmapper's ArUco map fit (lens fitted) 0.647 -> 0.672 px (0.835 -> 0.916 before the fit's
# half-cell limit, 2a55edb). A gain on rendered images that
# loses on real photos is not taken (docs/configuration.md; tests/test_corners.py keeps the
# converged fit's own test). On AprilTag 3's and ETH's corners more passes added 0.002-0.006 px.
OPENCV_EDGE_PASSES = (2, 0.0)
EDGE_PASSES = (2, 0.0)


def edge_passes(detector: Detector) -> tuple[int, float]:
    """(passes at most, converged px) of the edge fit on this detector's corners."""
    if isinstance(detector, AprilTag3Detector | EthDetector):
        return EDGE_PASSES
    return OPENCV_EDGE_PASSES


def _raw_markers(
    detector: Detector, image: np.ndarray, offset: float
) -> list[tuple[int, np.ndarray]]:
    """(id, 4x2 corners) as the engine found them, in OpenCV's order on the pixel-centre grid."""
    if isinstance(detector, AprilTag3Detector | EthDetector):
        return detector.detect(image)
    corners, ids, _ = detector.detectMarkers(image)
    if ids is None:
        return []
    return [
        (int(i), np.asarray(c, dtype=np.float64).reshape(4, 2) - offset)
        for c, i in zip(corners, np.asarray(ids).reshape(-1))
    ]


def _markers(
    detector: Detector, image: np.ndarray, offset: float, cells: int
) -> list[tuple[int, np.ndarray]]:
    """(id, 4x2 corners) of every marker, on the pixel-centre grid, edge-refined if ``cells``."""
    raw = _raw_markers(detector, image, offset)
    if not cells or not raw:
        return raw
    passes, converged_px = edge_passes(detector)
    refined, ok = refine_corners_batch(
        image, np.array([c for _, c in raw]), cells, iterations=passes, converged_px=converged_px
    )
    return [(int(i), refined[k] if ok[k] else c) for k, (i, c) in enumerate(raw)]


def _resolve_family(cfg: DetectorConfig, family: str) -> str:
    return family if cfg.family == "auto" else cfg.family


def make_detector(cfg: DetectorConfig, family: str) -> Detector:
    """A detector for ``family`` (the sequence's; ``cfg.family`` wins unless "auto"): an
    ``ArucoDetector``, for ``engine: apriltag3`` an :class:`AprilTag3Detector`, for ``eth`` an
    :class:`EthDetector` (``auto``: see :func:`resolve_engine`).

    A setting the engine cannot take (a non-AprilTag family for apriltag3, the package not
    installed) is a one-line :class:`ConfigError`.
    """
    fam = _resolve_family(cfg, family)
    if cfg.corner_refinement not in _REFINEMENT:
        raise ConfigError(
            f"detector.corner_refinement: '{cfg.corner_refinement}' is not one of "
            f"{', '.join(CORNER_REFINEMENTS)}"
        )
    engine = resolve_engine(cfg, fam)
    if engine == "apriltag3":
        check_family(fam)
        return AprilTag3Detector(cfg, fam)
    if engine == "eth":
        check_family(fam)
        return EthDetector(cfg, fam)
    cfg.check(fam, engine)
    params = cv2.aruco.DetectorParameters()
    for name, value in TUNED_PARAMETERS.items():
        setattr(params, name, value)
    params.markerBorderBits = int(cfg.marker_border_bits)
    params.cornerRefinementMethod = _REFINEMENT[cfg.corner_refinement]
    params.cornerRefinementWinSize = int(cfg.refinement_window)
    params.cornerRefinementMaxIterations = int(cfg.refinement_max_iterations)
    params.cornerRefinementMinAccuracy = float(cfg.refinement_min_accuracy)
    return cv2.aruco.ArucoDetector(aruco_dictionary(fam), params)


def detect_image(
    detector: Detector, image_gray: np.ndarray, frame: int, refine_edges_cells: int | None = None
) -> list[Detection]:
    """All markers in one greyscale image, sorted by id, edge-refined if ``refine_edges_cells``
    (see :func:`edge_cells`).

    Corners are distorted pixels in OpenCV's order (TL, TR, BR, BL), whichever the engine. An
    id seen twice is returned twice: :func:`detect_sequence` drops such pairs.
    """
    cells = 0 if refine_edges_cells is None else refine_edges_cells
    out = [
        Detection(frame=frame, tag_id=i, corners_px=c)
        for i, c in _markers(detector, image_gray, corner_offset_px(detector), cells)
    ]
    out.sort(key=lambda d: d.tag_id)
    return out


@dataclass
class DetectionResult:
    """Detections per frame (every frame index of the sequence is a key, maybe with ``[]``).

    ``ms_per_frame`` is the wall time of detection (reading the images, detecting, process
    start-up) divided by the number of frames with an image; from the cache, the time measured
    when the cache was written; None for detections made elsewhere. ``source`` is "images",
    "detections.csv", "cache" or "recorded" (``Sequence.detections``, e.g. a bag's tag topics).
    ``duplicate_ids`` counts detections dropped because their id appeared twice in a frame.
    ``engine`` is :func:`resolve_engine`'s (``opencv``, ``apriltag3``, ``eth``).
    """

    detections: dict[int, list[Detection]]
    ms_per_frame: float | None = None
    unreadable_frames: list[int] = field(default_factory=list)
    source: str = "images"
    duplicate_ids: int = 0
    engine: str | None = None  # the engine that ran (images, cache); None for detections read

    @property
    def count(self) -> int:
        return sum(len(v) for v in self.detections.values())


def drop_duplicate_ids(dets: list[Detection]) -> tuple[list[Detection], int]:
    """Remove every detection whose id appears more than once (which one is right is unknowable).

    Returns the kept detections and how many were dropped; logs a warning per frame and tag.
    """
    counts: dict[tuple[str, int], int] = {}
    for d in dets:
        counts[(d.camera, d.tag_id)] = counts.get((d.camera, d.tag_id), 0) + 1
    dup = {k for k, n in counts.items() if n > 1}
    if not dup:
        return dets, 0
    for cam, i in sorted(dup):
        log.warning(
            "frame %d%s: tag %d detected %d times in one image, all dropped (a duplicate tag, or a "
            "false detection)",
            dets[0].frame,
            f", camera {cam}" if cam else "",
            i,
            counts[(cam, i)],
        )
    kept = [d for d in dets if (d.camera, d.tag_id) not in dup]
    return kept, len(dets) - len(kept)


# --- detection workers ------------------------------------------------------------------------

# What a worker returns per frame: (frame, [(tag id, 4x2 corners)] or None if unreadable, why).
_Raw = tuple[int, str, "list[tuple[int, np.ndarray]] | None", str]  # frame, camera, markers, why


# A detection job: (frame, camera, image file path or decoded greyscale image or None, why None).
_Job = tuple[int, str, "str | np.ndarray | None", str]
_CHUNK = 64  # images decoded ahead of the detectors: bounds memory on a long bag or video


def _detect_job(detector: Detector, job: _Job, offset: float = 0.0, cells: int = 0) -> _Raw:
    """(frame, camera, [(tag id, 4x2 corners), ...], "") or (frame, camera, None, why)."""
    frame, camera, source, why = job
    if source is None:
        return frame, camera, None, why or "no image"
    image: np.ndarray | None
    if isinstance(source, np.ndarray):
        image = source
    else:
        image, why = read_gray(source)
    if image is None:
        return frame, camera, None, why
    try:
        return frame, camera, _markers(detector, image, offset, cells), ""
    except cv2.error as exc:
        return frame, camera, None, f"OpenCV failed on it: {str(exc).strip().splitlines()[-1]}"


def _chunks(jobs: Iterable[_Job], n: int) -> Iterator[list[_Job]]:
    chunk: list[_Job] = []
    for j in jobs:
        chunk.append(j)
        if len(chunk) == n:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


def _run_detection(
    jobs: Iterable[_Job], total: int, cfg: DetectorConfig, family: str, progress: bool
) -> list[_Raw]:
    """Every job's result, in job order (see :func:`_iter_detection`)."""
    return list(_iter_detection(jobs, total, cfg, family, progress))


def _iter_detection(
    jobs: Iterable[_Job], total: int, cfg: DetectorConfig, family: str, progress: bool
) -> Iterator[_Raw]:
    """Detect in ``cfg.workers`` threads, one detector each; results yielded in job order.

    Threads, not processes: OpenCV releases the GIL in imdecode and detectMarkers, so threads
    fill the cores without spawning interpreters (which would re-import a caller's unguarded
    main script) or forking OpenCV's thread pool (which hangs). With more than one worker a
    feeder thread draws the jobs (a bag's reading and decoding) and keeps ``_CHUNK`` of them in
    flight, so reading, decoding, detecting and the caller's use of each result overlap; the
    order is the jobs' whatever the threads' timing (tests/test_front_stream.py).
    """
    bar: dict[str, Any] = {
        "total": total,
        "desc": "detect",
        "unit": "frame",
        "disable": not progress,
        "leave": False,
    }
    workers = max(1, int(cfg.workers))
    first = make_detector(cfg, family)  # a configuration error is raised here, not in the threads
    if isinstance(first, EthDetector):
        workers = 1  # its binding holds the GIL: a second thread only contends (measured: 1.5x)
    offset, cells = corner_offset_px(first), edge_cells(cfg, first)
    if workers == 1:
        yield from (_detect_job(first, j, offset, cells) for j in tqdm(jobs, **bar))
        return
    local = threading.local()

    def work(job: _Job) -> _Raw:
        if not hasattr(local, "detector"):
            local.detector = make_detector(cfg, family)
        return _detect_job(local.detector, job, offset, cells)

    # One OpenCV thread per worker thread: the workers fill the cores, and OpenCV's own pool
    # nested inside them only adds contention (measured: 2 workers, 5.3 -> 2.7 ms/frame).
    previous = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with (
            cf.ThreadPoolExecutor(max_workers=workers) as pool,
            tqdm(**bar) as pbar,
            closing(_in_order(pool, work, jobs)) as raws,
        ):
            for raw in raws:
                pbar.update(1)
                yield raw
    finally:
        cv2.setNumThreads(previous)


_END = object()  # the feeder's last item


def _in_order(
    pool: cf.ThreadPoolExecutor, work: Callable[[_Job], _Raw], jobs: Iterable[_Job]
) -> Generator[_Raw, None, None]:
    """``work(job)`` of every job in ``pool``, yielded in job order; a feeder thread submits the
    jobs, at most ``_CHUNK`` ahead of the consumer. An error drawing the jobs is raised here,
    after the results before it; a consumer that stops early stops the feeder."""
    window: queue.Queue[Any] = queue.Queue(maxsize=_CHUNK)
    stop = threading.Event()

    def feed() -> None:
        try:
            for job in jobs:
                if stop.is_set():
                    return
                window.put(pool.submit(work, job))
        except BaseException as exc:  # handed to the consumer, raised there
            window.put(exc)
            return
        window.put(_END)

    feeder = threading.Thread(target=feed, name="tagslam-detect-feeder", daemon=True)
    feeder.start()
    try:
        while True:
            item = window.get()
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item.result()
    finally:
        stop.set()
        while feeder.is_alive():  # unblock a feeder waiting for room, then let it end
            with suppress(queue.Empty):
                window.get(timeout=0.05)
        feeder.join()


# --- cache ----------------------------------------------------------------------------------


def detection_settings(cfg: DetectorConfig, family: str) -> dict[str, Any]:
    """The settings that change what is detected: the engine's, not ``workers`` and ``cache``.

    OpenCV's are what they were before there was a choice of engine (so its caches stay valid);
    AprilTag 3's leave out OpenCV's refinement settings and add its own, the library's version
    and the corner conversion.
    """
    d = asdict(cfg)
    for name in ("workers", "cache", "engine", *_APRILTAG3_FIELDS):
        d.pop(name, None)
    d["family"] = _resolve_family(cfg, family)
    d["opencv"] = cv2.__version__  # edge refinement samples the image with cv2.remap
    engine = resolve_engine(cfg, family)
    if engine == "eth":
        for name in _OPENCV_FIELDS:
            d.pop(name, None)
        d["engine"] = engine
        d["quad_decimate"] = cfg.quad_decimate
        if cfg.quad_decimate == 0.0:  # by image size: the rule's constant
            d["search_min_pixels"] = ETH_SEARCH_MIN_PIXELS
        d["eth_version"] = eth_version()
        d["eth_order"] = list(CORNER_ORDERS[ETH_ORDER] or ())
        return d
    if engine == "apriltag3":
        for name in _OPENCV_FIELDS:
            d.pop(name, None)
        d["engine"] = engine
        d.update({name: getattr(cfg, name) for name in _APRILTAG3_FIELDS})
        d["apriltag3_version"] = apriltag3_version()
        d["apriltag3_order"] = list(CORNER_ORDERS[APRILTAG3_ORDER] or ())
        return d
    d["tuned"] = dict(TUNED_PARAMETERS)
    d["apriltag_offset_px"] = APRILTAG_REFINEMENT_OFFSET_PX
    if cfg.corner_refinement == "edges":  # the passes of the edge fit on OpenCV's corners
        d["edge_passes"] = list(OPENCV_EDGE_PASSES)
    return d


_APRILTAG3_FIELDS = ("quad_decimate", "quad_sigma", "refine_edges", "decode_sharpening")
_OPENCV_FIELDS = ("refinement_window", "refinement_max_iterations", "refinement_min_accuracy")


def _image_id(root: Path, image: Path | None) -> list[Any]:
    if image is None:
        return [None, -1, -1]
    p = Path(image)
    try:
        rel = p.relative_to(root).as_posix()
    except ValueError:
        rel = p.as_posix()
    try:
        st = p.stat()
        return [rel, st.st_size, st.st_mtime_ns]
    except OSError:
        return [rel, -1, -1]


def cache_key(seq: Sequence, cfg: DetectorConfig) -> str:
    """SHA-1 of the detection settings and of every frame's (index, image path, size, mtime_ns);
    for an image stream, of its ``source_id`` (file, size, mtime, topics) and frame stamps."""
    payload: dict[str, Any] = {"settings": detection_settings(cfg, seq.tags.family)}
    if seq.image_stream is not None:  # a bag or a video: named by its file and what is read of it
        payload["source"] = seq.source_id
        payload["frames"] = [[f.index, round(f.stamp, 9)] for f in seq.frames]
    else:
        payload["images"] = [[f.index, *_image_id(seq.root, f.image)] for f in seq.frames]
    blob = json.dumps(payload, sort_keys=True, separators=(",", ":")).encode("utf-8")
    return hashlib.sha1(blob).hexdigest()


def default_cache_dir(seq: Sequence) -> Path:
    """``<sequence>/.tagslam_cache`` for a tagslam sequence folder; for anything else (a bag, a
    video, someone's photo folder) a folder under ``$XDG_CACHE_HOME/tagslam`` (``~/.cache``),
    so that tagslam never writes into a user's recordings."""
    root = Path(seq.root)
    if root.is_dir() and (root / "sequence.yaml").is_file():
        return root / ".tagslam_cache"
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "tagslam"
    digest = hashlib.sha1(os.fspath(root.resolve()).encode()).hexdigest()[:16]
    return base / f"{root.name}-{digest}"


def cache_paths(cache_dir: Path, key: str) -> tuple[Path, Path]:
    return cache_dir / f"detections-{key}.csv", cache_dir / f"detections-{key}.json"


def _read_cache(seq: Sequence, csv_path: Path, meta_path: Path, key: str) -> DetectionResult | None:
    if not (csv_path.is_file() and meta_path.is_file()):
        return None
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        if meta.get("format") != CACHE_FORMAT or meta.get("key") != key:
            return None
        frames = {f.index for f in seq.frames}
        found = read_detections_csv(csv_path, frames)
        unreadable = [int(i) for i in meta.get("unreadable_frames", [])]
        duplicates = int(meta.get("duplicate_ids", 0))
        ms = meta.get("ms_per_frame")
        ms = float(ms) if isinstance(ms, (int, float)) else None
    except (OSError, ValueError, TypeError, AttributeError, DetectionError) as exc:
        log.warning("detection cache %s is unusable (%s): detecting again", csv_path, exc)
        return None
    detections = {
        f.index: sorted(found.get(f.index, []), key=lambda d: d.tag_id) for f in seq.frames
    }
    log.info("detections read from the cache %s", csv_path)
    return DetectionResult(detections, ms, unreadable, "cache", duplicates)


def _write_cache(
    csv_path: Path, meta_path: Path, key: str, result: DetectionResult, seq: Sequence
) -> None:
    try:
        rows = [d for f in sorted(result.detections) for d in result.detections[f]]
        write_detections_csv(csv_path, rows, exact=True)
        # The sidecar is written last: a cache without it is incomplete and not read.
        meta = {
            "format": CACHE_FORMAT,
            "key": key,
            "sequence": seq.name,
            "frames": len(seq.frames),
            "unreadable_frames": result.unreadable_frames,
            "duplicate_ids": result.duplicate_ids,
            "ms_per_frame": result.ms_per_frame,
        }
        atomic_write_text(meta_path, json.dumps(meta, indent=2) + "\n")
    except OSError as exc:
        log.warning(
            "cannot write the detection cache in %s (%s): going on without it", csv_path.parent, exc
        )


# --- the stage ------------------------------------------------------------------------------


def detect_sequence(
    seq: Sequence,
    cfg: DetectorConfig,
    *,
    cache_dir: Path | None = None,
    overwrite: bool = False,
    progress: bool = False,
) -> DetectionResult:
    """Detections of every frame of ``seq``: from its images (cached), else its ``detections.csv``.

    With images: each is read as greyscale and detected in ``cfg.workers`` threads; an
    unreadable or missing image leaves its frame without detections, listed in
    ``unreadable_frames`` and counted in one warning. A sequence none of whose images can be
    read is a :class:`SequenceError`. The cache lives in ``cache_dir`` (default
    :func:`default_cache_dir`); ``overwrite`` skips reading it and rewrites it; ``cfg.cache``
    false neither reads nor writes it. A cache directory that cannot be written is a warning.
    Ids seen twice in one frame are dropped, all of them, whatever the source. The same as
    :class:`DetectionStream`'s, all at once.
    """
    stream = DetectionStream(seq, cfg, cache_dir=cache_dir, overwrite=overwrite, progress=progress)
    for _ in stream:
        pass
    assert stream.result is not None
    return stream.result


class DetectionStream:
    """:func:`detect_sequence` frame by frame: iterating yields ``(frame, detections)`` in
    ``seq.frames`` order, and once it is exhausted ``result`` is the :class:`DetectionResult`
    (the cache written, the unreadable images reported).

    With image files, or an image stream in frame order (``Sequence.image_stream_in_order``),
    a frame is yielded as soon as its image is detected, while the threads go on with the next
    (``streamed``); otherwise (detections read, the cache, several cameras' streams) all are
    made first. ``ms_per_frame`` of a detection counts the time spent here, not the caller's
    between two frames.
    """

    def __init__(
        self,
        seq: Sequence,
        cfg: DetectorConfig,
        *,
        cache_dir: Path | None = None,
        overwrite: bool = False,
        progress: bool = False,
    ) -> None:
        self.seq, self.cfg, self.progress = seq, cfg, progress
        self.result: DetectionResult | None = None
        self._ready = _made_before(seq, cfg)
        self._cache: tuple[Path, Path, str] | None = None
        if self._ready is None:
            cache = Path(cache_dir) if cache_dir is not None else default_cache_dir(seq)
            key = cache_key(seq, cfg)
            csv_path, meta_path = cache_paths(cache, key)
            self._cache = csv_path, meta_path, key
            if cfg.cache and not overwrite:
                cached = _read_cache(seq, csv_path, meta_path, key)
                # A cache of a sequence with no readable image is not used: detecting again says
                # why.
                if cached is not None and not _nothing_read(cached, len(seq.frames)):
                    cached.engine = resolve_engine(cfg, seq.tags.family)
                    self._ready = cached
        self.streamed = self._ready is None and (
            seq.image_stream is None or seq.image_stream_in_order
        )

    def __iter__(self) -> Iterator[tuple[int, list[Detection]]]:
        if self._ready is not None:
            self.result = self._ready
            for f in self.seq.frames:
                yield f.index, self._ready.detections.get(f.index, [])
            return
        made = _Made(self.seq)
        yield from _detect_images(self.seq, self.cfg, self.progress, self.streamed, made)
        self.result = self._finish(made)

    def _finish(self, made: _Made) -> DetectionResult:
        seq, cfg = self.seq, self.cfg
        _report_unreadable(seq, made.failed, made.n_raw)
        result = DetectionResult(
            detections=made.detections,
            ms_per_frame=1e3 * made.seconds / max(made.n_images, 1),
            unreadable_frames=sorted({frame for frame, _ in made.failed}),
            source="images",
            duplicate_ids=made.dropped,
            engine=resolve_engine(cfg, seq.tags.family),
        )
        log.info(
            "%d detections in %d frames (%s, %.2f ms/frame, %d worker(s))",
            result.count,
            len(seq.frames),
            result.engine,
            result.ms_per_frame,
            cfg.workers,
        )
        assert self._cache is not None
        if cfg.cache:
            _write_cache(*self._cache, result, seq)
        return result


def _made_before(seq: Sequence, cfg: DetectorConfig) -> DetectionResult | None:
    """The detections a sequence comes with (a bag's detection topics, its detections.csv), or
    None when it has images to detect in; a DetectionError when it has neither."""
    frame_indices = [f.index for f in seq.frames]
    if seq.detections is not None:  # made before (a bag's detection topics)
        found = ((i, seq.detections.get(i, [])) for i in frame_indices)
        detections, dropped = _without_duplicates(found, _by_id_and_camera)
        return DetectionResult(detections, None, [], "recorded", dropped)
    if seq.has_images:
        return None
    if seq.detections_file is None:
        raise DetectionError(
            f"{seq.root}: sequence '{seq.name}' has neither images (frames.csv 'image' column) "
            "nor a detections.csv"
        )
    in_file = read_detections_csv(seq.detections_file, set(frame_indices))
    found = ((i, in_file.get(i, [])) for i in frame_indices)
    detections, dropped = _without_duplicates(found, _by_id)
    return DetectionResult(detections, None, [], "detections.csv", dropped)


def _nothing_read(result: DetectionResult, n_frames: int) -> bool:
    return result.count == 0 and len(result.unreadable_frames) == n_frames


def _by_id(d: Detection) -> int:
    return d.tag_id


def _by_id_and_camera(d: Detection) -> tuple[int, str]:
    return d.tag_id, d.camera


def _without_duplicates(
    found: Iterable[tuple[int, list[Detection]]], order: Callable[[Detection], Any]
) -> tuple[dict[int, list[Detection]], int]:
    """(frame, detections) pairs without the ids seen twice in a frame, each frame's detections
    sorted by ``order``; and how many were dropped (see :func:`drop_duplicate_ids`)."""
    detections: dict[int, list[Detection]] = {}
    dropped = 0
    for frame, dets in found:
        kept, n = drop_duplicate_ids(dets)
        detections[frame] = sorted(kept, key=order)
        dropped += n
    return detections, dropped


@dataclass
class _Made:
    """What :func:`_detect_images` made so far: every frame's detections, the failed images."""

    seq: Sequence
    detections: dict[int, list[Detection]] = field(default_factory=dict)
    failed: list[tuple[int, str]] = field(default_factory=list)  # (frame, what failed and why)
    n_raw: int = 0  # images (jobs) done
    n_images: int = 0
    dropped: int = 0  # duplicate ids
    seconds: float = 0.0  # spent detecting (not the caller's time between frames)


def _detect_images(
    seq: Sequence, cfg: DetectorConfig, progress: bool, streamed: bool, made: _Made
) -> Iterator[tuple[int, list[Detection]]]:
    """Detect in every image of ``seq`` (files or its image stream), frame by frame in
    ``seq.frames`` order: as each frame's image is done when ``streamed`` (its jobs come in
    frame order), else once all are. Fills ``made``."""
    jobs: Iterable[_Job]
    if seq.image_stream is not None:
        jobs, made.n_images = seq.image_stream(), seq.image_count
    else:
        jobs = [
            (f.index, "", None if f.image is None else os.fspath(f.image), "") for f in seq.frames
        ]
        made.n_images = sum(1 for f in seq.frames if f.image is not None)
    image_of = {f.index: f.image for f in seq.frames}
    position = {f.index: k for k, f in enumerate(seq.frames)}
    found: dict[int, list[Detection]] = {}  # frames not yet yielded
    done = 0  # frames yielded: seq.frames[:done]
    t0 = time.perf_counter()
    for frame, camera, markers, why in _iter_detection(
        jobs, made.n_images, cfg, seq.tags.family, progress
    ):
        made.n_raw += 1
        if streamed and position[frame] < done:
            raise DetectionError(f"{seq.root}: frame {frame}'s image came after a later frame's")
        while streamed and done < position[frame]:  # the frames before this one are complete
            made.seconds += time.perf_counter() - t0
            yield _complete(seq.frames[done].index, found, made)
            t0 = time.perf_counter()
            done += 1
        if markers is None:
            made.failed.append(
                (frame, _unreadable_image(seq, image_of.get(frame), frame, camera, why))
            )
            continue
        found.setdefault(frame, []).extend(Detection(frame, i, c, camera) for i, c in markers)
    made.seconds += time.perf_counter() - t0
    for f in seq.frames[done:]:
        yield _complete(f.index, found, made)


def _complete(
    frame: int, found: dict[int, list[Detection]], made: _Made
) -> tuple[int, list[Detection]]:
    """A frame whose images are all detected: its detections without the ids seen twice, sorted
    by (id, camera), recorded in ``made``."""
    kept, n = drop_duplicate_ids(found.pop(frame, []))
    made.dropped += n
    made.detections[frame] = sorted(kept, key=_by_id_and_camera)
    return frame, made.detections[frame]


def _unreadable_image(seq: Sequence, image: Path | None, frame: int, camera: str, why: str) -> str:
    """Which image of ``frame`` (its file ``image``, or ``camera``'s in an image stream) could
    not be read, and why, for a log line or an error."""
    if seq.image_stream is not None:
        return f"frame {frame}, camera {camera or seq.camera.name}: {why}"
    if image is None:
        return f"frame {frame}: no image"
    try:
        name = Path(image).relative_to(seq.root).as_posix()
    except ValueError:
        name = os.fspath(image)
    return f"frame {frame}: {name}: {why}"


_FIRST_FEW = 3  # unreadable images named in the warning


def _report_unreadable(seq: Sequence, failed: list[tuple[int, str]], n_images: int) -> None:
    """One warning for the images that could not be read (their count and the first few); a
    SequenceError when none of the ``n_images`` could be, since nothing would be mapped."""
    for _, what in failed:
        log.debug("image skipped: %s", what)
    if not failed:
        return
    if len(failed) == n_images:
        raise SequenceError(
            f"{seq.root}: none of its {n_images} images could be read (first: {failed[0][1]})"
        )
    named = "; ".join(what for _, what in failed[:_FIRST_FEW])
    more = f"; and {len(failed) - _FIRST_FEW} more" if len(failed) > _FIRST_FEW else ""
    log.warning(
        "%s: %d of %d images could not be read and were skipped (%s%s)",
        seq.root,
        len(failed),
        n_images,
        named,
        more,
    )
