#!/usr/bin/env python
"""Corner accuracy and speed of the detection engines and corner refinements, a script, not a test.

    python benchmarks/corners.py
    python benchmarks/corners.py --frames 40  # quicker

Every configuration (engine x refinement, and AprilTag 3's own settings) runs on the same images:

* **Rendered** sequences (``tagslam.sim.simulate``: the corridor, the hand-held room with JPEG, and
  the corridor with heavier blur, noise and JPEG), against the simulator's exact corners
  (``groundtruth/corners.csv``: the distorted projection of each tag's black square; a tag
  listed there may be hidden behind another, the same for every configuration). Errors are
  per corner (px, Euclidean), over the detections whose id is in that frame's truth.
* A **Kalibr AprilGrid** (6x6 tag36h11 with 2-bit borders and the small squares between the
  tags, drawn exactly, seen through 8 homographies, blurred and noisy), with the ``aprilgrid``
  preset: do corners snap onto the neighbouring squares? Also with an aggressive polygon
  approximation, the setting that is known to do that. (There are no real AprilGrid photos in
  ``../shared/data``.)
* **Real photos** (``../shared/data``, skipped when absent). pytagmapper's 15 table photos
  (ArUco, OpenCV only; the markers stay put, so a bundle adjustment of camera and tag poses
  over the observations that every configuration found gives a reprojection RMS: how
  consistent the corners are with one rigid map). dt_apriltags' 10 photos (tag36h11, both
  engines; the signs are moved between photos, so there is no rigid map): the reprojection
  residual of each tag's own square pose (IPPE, K from ``test_info.yaml``), which sees only
  corner errors that no square pose explains (not a uniform inward bias), and how many tags
  each configuration finds.

Times are per image in one thread (``cv2.setNumThreads(1)``, AprilTag 3 ``nthreads=1``), the
image already decoded, edge refinement included: the fastest of ``--repeats`` passes of the
mean over images, after one warm-up image (the fastest, not the median: the 2 cores are shared
with other work, which only ever adds time). Writes ``benchmarks/results/corners.json`` and
``corners.md`` through ``provenance`` (only from a clean tree, unless ``--scratch DIR`` sends
them to DIR).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import logging
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

import provenance

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data"

from tagslam.core.config import DetectorConfig, load_config  # noqa: E402
from tagslam.detection.detect import (  # noqa: E402
    detect_image,
    edge_cells,
    make_detector,
    resolve_engine,
)

log = logging.getLogger("corners")

# (label, DetectorConfig overrides). OpenCV's refinements, then AprilTag 3's: its own corners
# ("none") or with tagslam's edge fit on top, at quad_decimate 1 (tagslam's default) and 2 (the
# library's).
CONFIGS: list[tuple[str, dict[str, Any]]] = [
    ("opencv / none", {"engine": "opencv", "corner_refinement": "none"}),
    ("opencv / subpix", {"engine": "opencv", "corner_refinement": "subpix"}),
    ("opencv / contour", {"engine": "opencv", "corner_refinement": "contour"}),
    ("opencv / apriltag", {"engine": "opencv", "corner_refinement": "apriltag"}),
    ("opencv / edges", {"engine": "opencv", "corner_refinement": "edges"}),
    (
        "apriltag3 / none, refine_edges off",
        {
            "engine": "apriltag3",
            "corner_refinement": "none",
            "quad_decimate": 1.0,
            "refine_edges": False,
        },
    ),
    (
        "apriltag3 / none, decimate 2",
        {"engine": "apriltag3", "corner_refinement": "none", "quad_decimate": 2.0},
    ),
    (
        "apriltag3 / edges, decimate 2",
        {"engine": "apriltag3", "corner_refinement": "edges", "quad_decimate": 2.0},
    ),
    (
        "apriltag3 / none",
        {"engine": "apriltag3", "corner_refinement": "none", "quad_decimate": 1.0},
    ),
    (
        "apriltag3 / edges",
        {"engine": "apriltag3", "corner_refinement": "edges", "quad_decimate": 1.0},
    ),
    (
        "apriltag3 / edges, quad_sigma 0.8",
        {
            "engine": "apriltag3",
            "corner_refinement": "edges",
            "quad_decimate": 1.0,
            "quad_sigma": 0.8,
        },
    ),
]

# (name, scenario, seed, render overrides)
RENDERED: list[tuple[str, str, int, dict[str, Any]]] = [
    ("corridor", "corridor", 1, {}),
    ("room (hand-held, JPEG 92)", "room", 1, {}),
    (
        "corridor, blur 1.4, noise 4, JPEG 80",
        "corridor",
        2,
        {"render": {"blur_sigma": 1.4, "noise_sigma": 4.0, "jpeg_quality": 80}},
    ),
]

GROSS_PX = 2.0  # a corner this far from the truth is a wrong corner, not a noisy one
GRID_MARGIN_PX = 2.0  # the synthetic grid's tags in view: corners this far inside the image
# The label of the default's row in each block (benchmarks/figures.py quotes it against the best).
DEFAULT_RENDERED = "opencv / edges"  # engine auto on 1-bit tag36h11
DEFAULT_GRID = "aprilgrid preset (auto / edges)"  # engine auto on 2-bit tag36h11: eth


def corner_stats(errors: list[float] | np.ndarray) -> dict[str, Any]:
    e = np.asarray(errors, dtype=float)
    if e.size == 0:
        return {
            "corners": 0,
            "rmse_px": None,
            "median_px": None,
            "p95_px": None,
            "max_px": None,
            "gross": 0,
        }
    return {
        "corners": int(e.size),
        "rmse_px": float(np.sqrt(np.mean(e**2))),
        "median_px": float(np.median(e)),
        "p95_px": float(np.percentile(e, 95)),
        "max_px": float(e.max()),
        "gross": int((e > GROSS_PX).sum()),
    }


def run_config(
    cfg: DetectorConfig,
    family: str,
    images: list[np.ndarray],
    repeats: int,
    polygon_rate: float | None = None,
) -> tuple[list[dict[int, np.ndarray]], float]:
    """Per image {id: 4x2 corners} (an id seen twice: dropped), and ms per image (see the doc).

    ``polygon_rate`` overrides OpenCV's ``polygonalApproxAccuracyRate`` (default 0.03; not a
    tagslam setting: the AprilGrid block shows what loosening it does)."""
    detector = make_detector(cfg, family)
    if polygon_rate is not None:
        assert isinstance(detector, cv2.aruco.ArucoDetector)  # an OpenCV-only parameter
        params = detector.getDetectorParameters()
        params.polygonalApproxAccuracyRate = polygon_rate
        detector.setDetectorParameters(params)
    cells = edge_cells(cfg, detector)
    detect_image(detector, images[0], 0, cells)  # warm-up
    found: list[dict[int, np.ndarray]] = []
    means = []
    for r in range(repeats):
        t0 = time.perf_counter()
        per_image = [detect_image(detector, im, k, cells) for k, im in enumerate(images)]
        means.append(1e3 * (time.perf_counter() - t0) / len(images))
        if r == 0:
            for dets in per_image:
                ids = [d.tag_id for d in dets]
                found.append({d.tag_id: d.corners_px for d in dets if ids.count(d.tag_id) == 1})
    return found, float(np.min(means))


def compare(
    found: list[dict[int, np.ndarray]], truth: list[dict[int, np.ndarray]]
) -> dict[str, Any]:
    errors: list[float] = []
    n_true = sum(len(t) for t in truth)
    matched = outside = 0
    for f, t in zip(found, truth):
        for i, c in f.items():
            if i not in t:
                outside += 1
                continue
            matched += 1
            errors.extend(np.linalg.norm(c - t[i], axis=1))
    return {
        **corner_stats(errors),
        "tags_true": n_true,
        "tags_found": matched,
        "detection_rate": matched / n_true if n_true else None,
        "outside_truth": outside,
    }


# --- rendered sequences ---------------------------------------------------------------------


def _read_gray(path: Path) -> np.ndarray:
    """The greyscale image (HxW uint8) at ``path``; every input of this benchmark must read."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert img is not None, path
    return img


def rendered_sets(
    frames: int, work: Path
) -> list[tuple[str, str, list[np.ndarray], list[dict[int, np.ndarray]]]]:
    from tagslam.io.sequence import read_detections_csv, read_sequence
    from tagslam.sim.simulate import simulate

    out = []
    for name, scenario, seed, overrides in RENDERED:
        path = simulate(
            scenario,
            work / f"{scenario}-{seed}",
            seed=seed,
            frames=frames,
            overrides=overrides or None,
            overwrite=True,
        )
        seq = read_sequence(path)
        assert seq.groundtruth_dir is not None  # simulated: ground truth is always written
        truth_rows = read_detections_csv(seq.groundtruth_dir / "corners.csv")
        images, truth = [], []
        for f in seq.frames:
            if f.image is None:
                continue
            images.append(_read_gray(f.image))
            truth.append({d.tag_id: d.corners_px for d in truth_rows.get(f.index, [])})
        out.append((name, seq.tags.family, images, truth))
    return out


# --- a synthetic Kalibr AprilGrid ---------------------------------------------------------------


def aprilgrid_images(
    n_views: int = 8, seed: int = 0, squares: bool = True, size: tuple[int, int] = (960, 720)
) -> tuple[list[np.ndarray], list[dict[int, np.ndarray]]]:
    """A 6x6 tag36h11 AprilGrid as Kalibr draws it (2-bit borders, tagSpacing 0.3, a black square
    of the spacing's size at every crossing of the gaps, touching the tags' corners), seen through
    ``n_views`` random homographies into ``size`` (960x720) images: 4x supersampled,
    area-averaged, blurred (sigma 0.7-1.2 px) and noisy (sigma 2). Returns the images and the
    exact corners (TL, TR, BR, BL of each tag's black square, pixel-centre coordinates) of the
    tags 2 px inside the image. The ids
    run row by row along the image's +x, where a printed Kalibr grid runs them along the tags'
    -x (:func:`tagslam.core.boards.aprilgrid_layout`): the corner errors do not see it, each tag
    is decoded on its own and compared with its own corners."""
    from tagslam.detection.aruco import aruco_dictionary

    rng = np.random.default_rng(seed)
    dictionary = aruco_dictionary("tag36h11")
    cell, rows, cols = 8, 6, 6
    tag_px, gap = 10 * cell, 24  # a 10-cell black square (6 bits + 2x2 border); 0.3 x 80 px
    margin = 2 * gap
    W = H = 2 * margin + cols * tag_px + (cols - 1) * gap
    flat = np.full((H, W), 255, np.uint8)
    corners_flat: dict[int, np.ndarray] = {}
    for r in range(rows):
        for c in range(cols):
            tid = r * cols + c
            x0, y0 = margin + c * (tag_px + gap), margin + r * (tag_px + gap)
            flat[y0 : y0 + tag_px, x0 : x0 + tag_px] = cv2.aruco.generateImageMarker(
                dictionary, tid, tag_px, borderBits=2
            )
            # pixels x0 .. x0+n-1: edges at x0-0.5 and x0+n-0.5
            lo, hi = np.array([x0, y0]) - 0.5, np.array([x0, y0]) + tag_px - 0.5
            corners_flat[tid] = np.array(
                [[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]]
            )
    for r in range(rows + 1 if squares else 0):
        for c in range(cols + 1):
            x0, y0 = margin - gap + c * (tag_px + gap), margin - gap + r * (tag_px + gap)
            flat[y0 : y0 + gap, x0 : x0 + gap] = 0
    (w, h), ss = size, 4
    images, truth = [], []
    src = np.array([[0, 0], [W, 0], [W, H], [0, H]], np.float64) - 0.5  # the grid's outer edges
    for _ in range(n_views):
        # The grid fills 55-75% of the image width, under a random perspective.
        scale = rng.uniform(0.55, 0.75) * w / W
        centre = np.array([w / 2, h / 2]) + rng.uniform(-60, 60, 2)
        dst = (
            (src - np.array([W, H]) / 2) * scale
            + centre
            + rng.uniform(-0.12, 0.12, (4, 2)) * W * scale
        )
        Hm = cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32)).astype(
            np.float64
        )
        # to the supersampled canvas: u_ss = ss (u + 0.5) - 0.5
        S = np.array([[ss, 0, 0.5 * ss - 0.5], [0, ss, 0.5 * ss - 0.5], [0, 0, 1.0]])
        big = cv2.warpPerspective(
            flat, S @ Hm, (w * ss, h * ss), flags=cv2.INTER_LINEAR, borderValue=255
        )
        img = cv2.resize(big.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
        img = 0.05 * 255 + img * 0.8  # black 0.05, white 0.85 reflectance
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.7, 1.2))
        img = np.clip(img + rng.normal(0.0, 2.0, img.shape), 0, 255).astype(np.uint8)
        images.append(img)
        uv = {i: cv2.perspectiveTransform(c[None], Hm)[0] for i, c in corners_flat.items()}
        # the simulator's rule: a tag counts if its corners are 2 px inside the image (a tag cut
        # by the border that is found anyway is "outside truth", out of the errors)
        far = np.array([w, h]) - 1 - GRID_MARGIN_PX
        truth.append({i: c for i, c in uv.items() if ((c >= GRID_MARGIN_PX) & (c <= far)).all()})
    return images, truth


def aprilgrid_640(preset: DetectorConfig, repeats: int) -> dict[str, Any]:
    """The same grid at 640x480: the time the preset's engine takes against OpenCV's, and what
    it gains."""
    images, truth = aprilgrid_images(size=(640, 480))
    rows = []
    variants: list[tuple[str, dict[str, Any]]] = [
        (DEFAULT_GRID, {}),
        ("aprilgrid preset, auto / none", {"corner_refinement": "none"}),
        ("aprilgrid preset, opencv / edges", {"engine": "opencv"}),
        ("aprilgrid preset, opencv / none", {"engine": "opencv", "corner_refinement": "none"}),
    ]
    for label, over in variants:
        cfg = dataclasses.replace(preset, **over)
        found, ms = run_config(cfg, "tag36h11", images, repeats)
        engine = resolve_engine(cfg, "tag36h11")
        rows.append(
            {"config": label, "engine": engine, **compare(found, truth), "ms_per_image": ms}
        )
        log.info("aprilgrid 640x480 %s: %s", label, rows[-1])
    return {"images": len(images), "rows": rows}


# --- real photos ----------------------------------------------------------------------------


def _ippe(
    corners_px: np.ndarray, size: float, K: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """Camera-from-tag (rvec, tvec) of the best IPPE_SQUARE solution and its reprojection RMS
    as OpenCV's ``reprojectionError`` gives it: over the 8 coordinates (the corner distances'
    RMS / sqrt 2; the dt_apriltags rows' unit, named so in their table)."""
    s = size / 2
    obj = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]], np.float64)
    _n, rvecs, tvecs, errs = cv2.solvePnPGeneric(
        obj, corners_px.astype(np.float64), K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
    )
    k = int(np.argmin(np.asarray(errs).reshape(-1)))
    return rvecs[k].reshape(3), tvecs[k].reshape(3), float(np.asarray(errs).reshape(-1)[k])


def _ippe_both(corners_px: np.ndarray, size: float, K: np.ndarray) -> list[np.ndarray]:
    """Both IPPE_SQUARE camera-from-tag poses (4x4) of one square (the planar ambiguity)."""
    # scipy ships no type information and scipy-stubs is not a dependency
    from scipy.spatial.transform import Rotation  # type: ignore[import-untyped]

    s = size / 2
    obj = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]], np.float64)
    _, rvecs, tvecs, _ = cv2.solvePnPGeneric(
        obj, corners_px.astype(np.float64), K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
    )
    out = []
    for r, t in zip(rvecs, tvecs):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(np.asarray(r).reshape(3)).as_matrix()
        T[:3, 3] = np.asarray(t).reshape(3)
        out.append(T)
    return out


def bundle_adjust(
    obs: dict[tuple[int, int], np.ndarray], size: float, K: np.ndarray, lens: bool = False
) -> np.ndarray:
    """Per-corner reprojection residual norms (px) after fitting one rigid map of tags (size
    ``size``) and one pose per image to ``obs`` {(image, tag): 4x2 corners}; Huber loss (1 px)
    so that one bad corner does not spread over the map. ``lens``: radial distortion (k1, k2,
    k3 on the normalised radius, ``K`` kept) fitted with them, for a camera whose calibration
    has none.

    The start is spread from the first tag; each square's two IPPE poses are told apart by
    taking, per image, the one that puts the image's tags closest to facing the first tag's way
    (the markers lie on one table): only the start assumes that, not the fit."""
    # scipy ships no type information and scipy-stubs is not a dependency
    from scipy.optimize import least_squares  # type: ignore[import-untyped]
    from scipy.spatial.transform import Rotation

    def T(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
        out = np.eye(4)
        out[:3, :3] = Rotation.from_rotvec(rvec).as_matrix()
        out[:3, 3] = tvec
        return out

    images = sorted({i for i, _ in obs})
    tags = sorted({t for _, t in obs})
    cands = {k: _ippe_both(c, size, K) for k, c in obs.items()}  # T_cam_tag, both solutions
    T_w_tag: dict[int, np.ndarray] = {tags[0]: np.eye(4)}
    T_w_cam: dict[int, np.ndarray] = {}

    def tilt(T_wc: np.ndarray, T_ct: np.ndarray) -> float:
        return float(np.arccos(np.clip((T_wc @ T_ct)[2, 2], -1.0, 1.0)))  # world z vs tag z

    s = size / 2
    obj = np.array([[-s, s, 0, 1], [s, s, 0, 1], [s, -s, 0, 1], [-s, -s, 0, 1]], np.float64).T

    def reprojection(T_wc: np.ndarray, t: int, corners: np.ndarray) -> float:
        pc = (np.linalg.inv(T_wc) @ T_w_tag[t] @ obj)[:3]
        if np.any(pc[2] <= 0):
            return 1e9
        return float(np.abs((K @ pc)[:2] / pc[2] - corners.T).max())

    def score(i: int, T_wc: np.ndarray, seen: list[int]) -> tuple[float, float]:
        # the image's known tags must reproject; its new ones should face the first tag's way
        known = max((reprojection(T_wc, t, obs[(i, t)]) for t in seen if t in T_w_tag), default=0.0)
        new = sum(min(tilt(T_wc, c) for c in cands[(i, t)]) for t in seen if t not in T_w_tag)
        return known, new

    while True:  # place the image that sees the most placed tags next
        todo = [i for i in images if i not in T_w_cam]
        seen_by = {i: [t for (j, t) in obs if j == i] for i in todo}
        ready = [i for i in todo if any(t in T_w_tag for t in seen_by[i])]
        if not ready:
            break
        i = max(ready, key=lambda i: sum(t in T_w_tag for t in seen_by[i]))
        seen = seen_by[i]
        starts = [
            T_w_tag[t] @ np.linalg.inv(c) for t in seen if t in T_w_tag for c in cands[(i, t)]
        ]
        scored = [(score(i, T_wc, seen), k) for k, T_wc in enumerate(starts)]
        best_known = min(sc[0] for sc, _ in scored)
        # among the starts that reproject the known tags within 2 px of the best, the flattest
        k = min((sc[1], k) for sc, k in scored if sc[0] <= best_known + 2.0)[1]
        T_w_cam[i] = starts[k]
        for t in seen:
            if t not in T_w_tag:
                T_w_tag[t] = T_w_cam[i] @ min(cands[(i, t)], key=lambda c: tilt(T_w_cam[i], c))
    images = [i for i in images if i in T_w_cam]
    keys = [k for k in obs if k[0] in T_w_cam and k[1] in T_w_tag]
    free_tags = [t for t in tags[1:] if t in T_w_tag]

    def pack(Tm: np.ndarray) -> np.ndarray:
        return np.concatenate([Rotation.from_matrix(Tm[:3, :3]).as_rotvec(), Tm[:3, 3]])

    x0 = np.concatenate(
        [pack(np.linalg.inv(T_w_cam[i])) for i in images]
        + [pack(T_w_tag[t]) for t in free_tags]
        + ([np.zeros(3)] if lens else [])
    )
    n_pose = 6 * (len(images) + len(free_tags))
    im_index = {i: k for k, i in enumerate(images)}
    tag_index = {t: k for k, t in enumerate(free_tags)}
    meas = np.stack([obs[k] for k in keys])

    def residuals(x: np.ndarray) -> np.ndarray:
        out = np.empty((len(keys), 4, 2))
        for n, (i, t) in enumerate(keys):
            p = x[6 * im_index[i] : 6 * im_index[i] + 6]
            T_cw = T(p[:3], p[3:])
            if t in tag_index:
                q = x[6 * (len(images) + tag_index[t]) :][:6]
                T_wt = T(q[:3], q[3:])
            else:
                T_wt = np.eye(4)
            pc = (T_cw @ T_wt @ obj)[:3]
            xn = pc[:2] / pc[2]
            if lens:
                r2 = (xn**2).sum(axis=0)
                k1, k2, k3 = x[n_pose : n_pose + 3]
                xn = xn * (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3)))
            uv = K[:2, :2] @ xn + K[:2, 2:3]
            out[n] = uv.T - meas[n]
        return out.reshape(-1)

    # Least squares from the chained start (its small-tag orientations are off by degrees, tens
    # of px over the map), then Huber from there.
    fit = least_squares(residuals, x0, x_scale="jac", max_nfev=500)
    fit = least_squares(residuals, fit.x, loss="huber", f_scale=1.0, x_scale="jac", max_nfev=500)
    log.debug(
        "BA: start %.2f px, end %.2f px, %s",
        np.sqrt(np.mean(residuals(x0) ** 2)),
        np.sqrt(np.mean(fit.fun**2)),
        fit.message,
    )
    return np.linalg.norm(fit.fun.reshape(-1, 2), axis=1)


def pytagmapper(configs: list[tuple[str, DetectorConfig]], repeats: int) -> dict[str, Any]:
    root = DATA / "pytagmapper_table"
    if not root.is_dir():
        return {"skipped": f"{root} is absent"}
    K = np.loadtxt(root / "camera_matrix.txt").reshape(3, 3)
    size = float((root / "tag_side_length.txt").read_text().split()[0])
    names = sorted(root.glob("image_*.png"), key=lambda p: int(p.stem.split("_")[1]))
    images = [_read_gray(p) for p in names]
    found = {}
    rows = []
    for label, cfg in configs:
        if cfg.engine != "opencv":
            continue  # DICT_ARUCO_ORIGINAL: not an AprilTag family
        f, ms = run_config(cfg, "aruco_original", images, repeats)
        found[label] = (f, ms)
    common = set.intersection(
        *({(k, i) for k, d in enumerate(f) for i in d} for f, _ in found.values())
    )
    for label, (f, ms) in found.items():
        obs = {key: f[key[0]][key[1]] for key in sorted(common)}
        res = bundle_adjust(obs, size, K)
        res_lens = bundle_adjust(obs, size, K, lens=True)
        rows.append(
            {
                "config": label,
                "tags_found": sum(len(d) for d in f),
                "ms_per_image": ms,
                "ba_rms_px": float(np.sqrt(np.mean(res**2))),
                "ba_median_px": float(np.median(res)),
                "ba_p95_px": float(np.percentile(res, 95)),
                "ba_lens_rms_px": float(np.sqrt(np.mean(res_lens**2))),
                "ba_lens_median_px": float(np.median(res_lens)),
                # per sighting (sorted (image, tag)), its 4 corners' squared residuals summed:
                # figures.py resamples them for the default - best interval
                "ba_lens_sighting_ss": (res_lens**2).reshape(-1, 4).sum(axis=1).tolist(),
            }
        )
        log.info("pytagmapper %s: %s", label, rows[-1])
    return {"images": len(images), "common_observations": len(common), "rows": rows}


def dt_apriltags(configs: list[tuple[str, DetectorConfig]], repeats: int) -> dict[str, Any]:
    import yaml

    root = DATA / "dt_apriltags"
    if not root.is_dir():
        return {"skipped": f"{root} is absent"}
    info = yaml.safe_load((root / "test_info.yaml").read_text())["multiple_tags_test"]
    K = np.array(info["K"], np.float64).reshape(3, 3)
    size = float(info["tag_size"])
    images = [_read_gray(root / name) for name in info["files"]]
    found = {label: run_config(cfg, "tag36h11", images, repeats) for label, cfg in configs}
    common = set.intersection(
        *({(k, i) for k, d in enumerate(f) for i in d} for f, _ in found.values())
    )
    rows = []
    for label, (f, ms) in found.items():
        res = np.array([_ippe(f[k][i], size, K)[2] for k, i in sorted(common)])
        rows.append(
            {
                "config": label,
                "tags_found": sum(len(d) for d in f),
                "ms_per_image": ms,
                "square_rms_px": float(np.sqrt(np.mean(res**2))),
                "square_median_px": float(np.median(res)),
                # per sighting (sorted (image, tag)), its mean squared coordinate residual
                "square_sighting_ss": (res**2).tolist(),
            }
        )
        log.info("dt_apriltags %s: %s", label, rows[-1])
    return {"images": len(images), "common_observations": len(common), "rows": rows}


# --- one real grid seen five times: the phone photos -----------------------------------------

PHONE_NAMES = [f"phone_00{i}.jpg" for i in range(5)]
# (label, detector settings over the aprilgrid preset): ETH's corners with and without tagslam's
# edge fit and searched whole, OpenCV's refinements, AprilTag 3 (which reads 1-bit borders only:
# on these 2-bit tags it finds none, shown so).
PHONE_VARIANTS: list[tuple[str, dict[str, Any]]] = [
    (DEFAULT_GRID, {}),
    ("aprilgrid preset, auto / none (ETH's own corners)", {"corner_refinement": "none"}),
    # the preset's quad_decimate 0 searches these 12.5 MP photos at half size: the whole image
    ("aprilgrid preset, auto / edges, quad_decimate 1", {"quad_decimate": 1.0}),
    ("aprilgrid preset, opencv / edges", {"engine": "opencv"}),
    ("aprilgrid preset, opencv / subpix", {"engine": "opencv", "corner_refinement": "subpix"}),
    ("aprilgrid preset, opencv / none", {"engine": "opencv", "corner_refinement": "none"}),
    (
        "apriltag3 / edges (1-bit border)",
        {"engine": "apriltag3", "marker_border_bits": 1, "quad_decimate": 1.0},
    ),
]
PHONE_TAG_EDGE_M = 0.088  # assumed for the map's mm (the grid's printed size is not given)


def _lens14_rms(views: list[dict[int, np.ndarray]], spacing: float, size: tuple[int, int]) -> float:
    """calibrateCamera's RMS (px) over ``views`` at the fitted spacing with OpenCV's richest lens
    (k1-k6, p1, p2, thin prism): how much of the residual a lens model beyond k1, k2 takes."""
    from tagslam.detection.grid_fit import board_points

    pts, _ = board_points(6, 6, spacing)
    obj = [np.concatenate([pts[t] for t in sorted(v)]).astype(np.float32) for v in views]
    img = [np.concatenate([v[t] for t in sorted(v)]).astype(np.float32) for v in views]
    flags = cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_THIN_PRISM_MODEL
    rms, *_ = cv2.calibrateCamera(obj, img, size, np.eye(3), None, flags=flags)
    return float(rms)


def _phone_map(views: list[dict[int, np.ndarray]], fit: Any, work: Path) -> dict[str, Any]:
    """tagslam optimize (free tags, aprilgrid preset) on ``views`` as a detections-only sequence
    with the fitted camera: the map against the printed layout at the fitted spacing."""
    from tagslam.cli.main import main as tagslam_main
    from tagslam.core.boards import aprilgrid_layout
    from tagslam.core.camera import CameraModel
    from tagslam.core.records import Detection, FrameInfo, TagSpec
    from tagslam.eval.metrics import align_tag_maps, tag_map_error
    from tagslam.io.formats import read_tags_yaml
    from tagslam.io.sequence import write_detections_csv, write_frames_csv, write_sequence_yaml

    f, cx, cy = (float(fit.K[i, j]) for i, j in ((0, 0), (0, 2), (1, 2)))
    h, w = 4080, 3072
    cam = CameraModel("cam0", w, h, f, f, cx, cy, tuple(float(x) for x in fit.dist))
    seq = work / "phones"
    seq.mkdir()
    write_sequence_yaml(
        seq / "sequence.yaml", "phones", cam, TagSpec("tag36h11", PHONE_TAG_EDGE_M), 1.0
    )
    write_frames_csv(seq / "frames.csv", [FrameInfo(k, float(k)) for k in range(len(views))], seq)
    dets = [
        Detection(frame=k, tag_id=t, corners_px=c)
        for k, v in enumerate(views)
        for t, c in v.items()
    ]
    write_detections_csv(seq / "detections.csv", dets, exact=True)
    out = work / "phones-map"
    args = ["optimize", str(seq), "--out", str(out), "--config", "aprilgrid", "--no-progress"]
    with contextlib.redirect_stdout(io.StringIO()):  # its summary table: not this script's output
        assert tagslam_main([*args, "--no-plots", "--quiet"]) == 0
    est = {t: e.T_world_tag for t, e in read_tags_yaml(out / "tags.yaml").items()}
    printed = dict(aprilgrid_layout(0, 6, 6, PHONE_TAG_EDGE_M, fit.spacing))
    A = align_tag_maps(est, printed)
    assert A is not None
    err = tag_map_error(est, printed, A)
    report = json.loads((out / "report.json").read_text())
    return {
        "tags": err["tags"],
        "position_rmse_m": err["position_rmse_m"],
        "position_max_m": err["position_max_m"],
        "reprojection_rms_px": report["reprojection"]["rms_px"],
        "tag_edge_m": PHONE_TAG_EDGE_M,
    }


def phone_grid(repeats: int, work: Path) -> dict[str, Any]:
    """The five phone photos of one 6x6 grid: one board fitted to each configuration's corners
    over the sightings every configuration that finds tags found (tagslam.detection.grid_fit),
    and tagslam's map from the default's corners."""
    from tagslam.detection.grid_fit import fit_grid

    root = DATA / "aprilgrid_photos"
    if not all((root / n).is_file() for n in PHONE_NAMES):
        return {"skipped": f"{root}/phone_00[0-4].jpg are absent"}
    images = [_read_gray(root / n) for n in PHONE_NAMES]
    size = (images[0].shape[1], images[0].shape[0])
    preset = load_config("aprilgrid").detector
    found = {}
    for label, over in PHONE_VARIANTS:
        cfg = dataclasses.replace(preset, **over)
        f, ms = run_config(cfg, "tag36h11", images, repeats)
        found[label] = (f, ms, resolve_engine(cfg, "tag36h11"))
        log.info("phone %s: %s tags, %.0f ms/image", label, [len(d) for d in f], ms)
    finding = [f for f, _, _ in found.values() if sum(len(d) for d in f)]
    common = set.intersection(*({(k, i) for k, d in enumerate(f) for i in d} for f in finding))
    rows = []
    for label, (f, ms, engine) in found.items():
        row: dict[str, Any] = {"config": label, "engine": engine, "ms_per_image": ms}
        row["tags_found"] = [len(d) for d in f]
        if sum(row["tags_found"]):
            views = [{t: c for t, c in d.items() if (k, t) in common} for k, d in enumerate(f)]
            fit = fit_grid(views, 6, 6, size)
            own = fit_grid(f, 6, 6, size)
            row.update(corner_stats(fit.residuals_px))
            row.update(
                spacing=fit.spacing,
                focal_px=float(fit.K[0, 0]),
                lens14_rms_px=_lens14_rms(views, fit.spacing, size),
                own_rms_px=own.rms_px,
                own_corners=int(own.residuals_px.size),
            )
            if label == DEFAULT_GRID:
                row["map"] = _phone_map(f, own, work)
        rows.append(row)
        log.info("phone %s: %s", label, {k: v for k, v in row.items() if k != "config"})
    return {
        "images": len(images),
        "size": list(size),
        "common_observations": len(common),
        "rows": rows,
    }


# --- report ---------------------------------------------------------------------------------


def _f(v: Any, digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def markdown(report: dict[str, Any]) -> str:
    """corners.md from corners.json."""
    m = (report.get("provenance") or {}).get("machine") or {}
    machine = provenance.machine_line(report, report.get("machine"))
    out = [
        "# Corner accuracy and speed of the detection engines",
        "",
        f"`python benchmarks/corners.py` ({machine}; "
        f"OpenCV {m.get('opencv', report.get('opencv'))}, "
        f"pupil-apriltags {report['pupil_apriltags']}). Per corner: Euclidean error (px) to the "
        f"simulator's exact corner; gross: corners more than {report.get('gross_px', GROSS_PX):g} "
        "px off; rate: share of "
        "the simulator's visible tags found; outside truth: tags found that the simulator does not "
        "count as visible (all of them, on inspection, real tags cut by the image border, inside "
        "its 2 px margin), left out of the errors; ms: one thread, per decoded image, refinement "
        "included, the fastest of "
        f"{report['repeats']} passes.",
        "",
    ]
    for block in report["rendered"]:
        out += [
            f"## Rendered: {block['name']} ({block['images']} frames 640x480, "
            f"{block['tags_true']} tag sightings)",
            "",
            "| engine / refinement | corner RMSE px | median | p95 | max | gross | ms/image "
            "| detection rate | outside truth |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in block["rows"]:
            out.append(
                f"| {r['config']} | {_f(r['rmse_px'])} | {_f(r['median_px'])} "
                f"| {_f(r['p95_px'])} | {_f(r['max_px'], 2)} | {r['gross']} "
                f"| {_f(r['ms_per_image'], 1)} | {_f(r['detection_rate'])} | {r['outside_truth']} |"
            )
        out.append("")
    g = report["aprilgrid"]
    out += [
        f"## Synthetic Kalibr AprilGrid ({g['images']} views 960x720, 36 tags each, 2-bit borders)",
        "",
        "A rendered grid, for its exact corners (the shared real AprilGrid photos have no "
        "truth: tests/test_detect_engines.py and tests/test_kalibr_target.py use them), drawn "
        "as Kalibr draws it, with a small black square touching each tag corner. There OpenCV's"
        " quad corners (none, subpix) are cut about 3 px into the tag; the preset's edge fit "
        "(sides sampled away from the corners) puts them back. Loosening "
        "polygonalApproxAccuracyRate (not a tagslam setting) lets a quad's corner jump onto a "
        "neighbouring square (max ~30 px). Tags missed: views under strong perspective, where "
        "the squares merge the tags' contours.",
        "",
        "| configuration | corner RMSE px | median | p95 | max | gross | ms/image "
        "| detection rate |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in g["rows"]:
        out.append(
            f"| {r['config']} | {_f(r['rmse_px'])} | {_f(r['median_px'])} | {_f(r['p95_px'])} | "
            f"{_f(r['max_px'], 2)} | {r['gross']} | {_f(r['ms_per_image'], 1)} "
            f"| {_f(r['detection_rate'])} |"
        )
    out.append("")
    out += _markdown_640(report.get("aprilgrid_640"))
    p = report["pytagmapper"]
    out += ["## Real: pytagmapper's table photos (1920x1080, ArUco original, OpenCV only)", ""]
    if "skipped" in p:
        out += [f"Skipped: {p['skipped']}.", ""]
    else:
        out += [
            "One rigid map of the 11 markers and a pose per photo fitted to the "
            f"{p['common_observations']} tag sightings every configuration found; residual per "
            "corner (px). camera_matrix.txt has no distortion model: most of the 1.3-1.6 px is the "
            "unmodelled lens, which hides differences between refinements below a few tenths of a "
            "pixel"
            + (
                "; lens fitted: the same with radial distortion (k1, k2, k3) fitted too, the "
                "measure the README quotes."
                if all("ba_lens_rms_px" in r for r in p["rows"])
                else "."
            ),
            "",
        ]
        out += _pytagmapper_rows(p["rows"])
        out.append("")
    d = report["dt_apriltags"]
    out += ["## Real: dt_apriltags' photos (640x480 rectified, tag36h11)", ""]
    if "skipped" in d:
        out += [f"Skipped: {d['skipped']}.", ""]
    else:
        out += [
            f"The signs move between photos, so there is no rigid map: the residual of each tag's "
            f"own square pose (IPPE) over the {d['common_observations']} sightings every "
            "configuration found (blind to errors a square pose absorbs, such as a uniform inward "
            "bias), and how many tags each found.",
            "",
            "| engine / refinement | square-fit RMS px | median | tags found | ms/image |",
            "|---|---:|---:|---:|---:|",
        ]
        for r in d["rows"]:
            out.append(
                f"| {r['config']} | {_f(r['square_rms_px'])} | {_f(r['square_median_px'])} | "
                f"{r['tags_found']} | {_f(r['ms_per_image'], 1)} |"
            )
        out.append("")
    out += _markdown_phone(report.get("phone"))
    return "\n".join(out) + "\n" + provenance.markdown_footer(report)


def _pytagmapper_rows(rows: list[dict[str, Any]]) -> list[str]:
    """The table of pytagmapper's block; with the lens-fitted columns when the results have
    them (results written before them keep their table)."""
    lens = all("ba_lens_rms_px" in r for r in rows)
    extra = " BA RMS, lens fitted | median |" if lens else ""
    out = [
        f"| refinement | BA RMS px | median | p95 |{extra} tags found | ms/image |",
        "|---|---:|---:|---:|" + ("---:|---:|" if lens else "") + "---:|---:|",
    ]
    for r in rows:
        cells = f" {_f(r['ba_lens_rms_px'])} | {_f(r['ba_lens_median_px'])} |" if lens else ""
        out.append(
            f"| {r['config']} | {_f(r['ba_rms_px'])} | {_f(r['ba_median_px'])} "
            f"| {_f(r['ba_p95_px'])} |{cells} {r['tags_found']} | {_f(r['ms_per_image'], 1)} |"
        )
    return out


def _markdown_640(g: dict[str, Any] | None) -> list[str]:
    if g is None:
        return []  # results written before this block existed
    out = [
        f"## Synthetic Kalibr AprilGrid at 640x480 ({g['images']} views)",
        "",
        "The same grid, smaller: what the preset's engine costs against OpenCV's, and gains. "
        "Outside truth: tags found though cut by the image border (left out of the errors).",
        "",
        "| configuration | engine | corner RMSE px | median | max | gross | ms/image "
        "| detection rate | outside truth |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in g["rows"]:
        out.append(
            f"| {r['config']} | {r['engine']} | {_f(r['rmse_px'])} | {_f(r['median_px'])} "
            f"| {_f(r['max_px'], 2)} | {r['gross']} | {_f(r['ms_per_image'], 1)} "
            f"| {_f(r['detection_rate'])} | {r['outside_truth']} |"
        )
    return [*out, ""]


def _markdown_phone(p: dict[str, Any] | None) -> list[str]:
    if p is None:
        return []  # results written before this block existed
    out = ["## Real: one AprilGrid in five phone photos (3072x4080, 6x6 tag36h11, 2-bit)", ""]
    if "skipped" in p:
        return [*out, f"Skipped: {p['skipped']}.", ""]
    out += [
        "No truth: one rigid board (the printed layout up to scale and tagSpacing, one focal "
        "length, principal point, k1, k2, a pose per photo; tagslam.detection.grid_fit) fitted "
        f"to each configuration's corners of the {p['common_observations']} sightings every "
        "configuration that finds tags found; residual per corner (px). 14-coef lens: the "
        "residual with OpenCV's richest lens model at that spacing, how much of it the lens "
        "beyond k1, k2 is (what remains: corner error and the sheet's flatness). The fitted "
        "tagSpacing rises as corners move into the tags. Own: the fit over all the "
        "configuration's own sightings.",
        "",
        "| configuration | engine | fit RMS px | median | p95 | max | 14-coef lens RMS "
        "| tagSpacing | focal px | own RMS (corners) | tags found | ms/image |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in p["rows"]:
        found = ", ".join(map(str, r["tags_found"]))
        if r.get("rmse_px") is None:
            out.append(
                f"| {r['config']} | {r['engine']} | - | - | - | - | - | - | - | - | {found} "
                f"| {_f(r['ms_per_image'], 0)} |"
            )
            continue
        out.append(
            f"| {r['config']} | {r['engine']} | {_f(r['rmse_px'])} | {_f(r['median_px'])} "
            f"| {_f(r['p95_px'])} | {_f(r['max_px'], 2)} | {_f(r['lens14_rms_px'])} "
            f"| {_f(r['spacing'], 4)} | {_f(r['focal_px'], 0)} "
            f"| {_f(r['own_rms_px'])} ({r['own_corners']}) | {found} | {_f(r['ms_per_image'], 0)} |"
        )
    m = next((r["map"] for r in p["rows"] if "map" in r), None)
    if m is not None:
        edge = m["tag_edge_m"]
        out += [
            "",
            f"tagslam's map from the default's corners (`tagslam optimize`, free tags, the "
            f"camera fitted to them): {m['tags']} tags, {1e3 * m['position_rmse_m']:.2f} mm RMS "
            f"({1e3 * m['position_max_m']:.2f} mm max) from the printed layout at the fitted "
            f"spacing, for an assumed tag edge of {1e3 * edge:g} mm (the grid's printed size is "
            f"not given: {100 * m['position_rmse_m'] / edge:.2f} % of the edge); reprojection "
            f"{m['reprojection_rms_px']:.3f} px RMS.",
        ]
    return [*out, ""]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--frames", type=int, default=100, help="frames per rendered sequence")
    p.add_argument("--repeats", type=int, default=3, help="timing passes (the fastest is reported)")
    provenance.add_arguments(p)
    args = p.parse_args(argv)
    if args.tables_only:
        return provenance.tables_only(args.scratch, "corners", markdown)
    run = provenance.start(__file__, argv, args.scratch)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    logging.getLogger("tagslam").setLevel(logging.WARNING)
    cv2.setNumThreads(1)
    try:
        from importlib.metadata import version

        import pupil_apriltags  # noqa: F401

        pupil = version("pupil-apriltags")
        configs = CONFIGS
    except ImportError:
        pupil = "absent"
        configs = [c for c in CONFIGS if c[1]["engine"] == "opencv"]
        log.warning("pupil-apriltags is not installed: the apriltag3 rows are left out")
    cfgs = [(label, dataclasses.replace(DetectorConfig(), **over)) for label, over in configs]
    report: dict[str, Any] = {
        "pupil_apriltags": pupil,
        "gross_px": GROSS_PX,
        "frames": args.frames,
        "repeats": args.repeats,
        "rendered": [],
    }
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="tagslam-corners-") as tmp:
        for name, family, images, truth in rendered_sets(args.frames, Path(tmp)):
            rows = []
            for label, cfg in cfgs:
                found, ms = run_config(cfg, family, images, args.repeats)
                rows.append({"config": label, **compare(found, truth), "ms_per_image": ms})
                log.info(
                    "%s, %s: %s",
                    name,
                    label,
                    json.dumps(
                        {
                            k: rows[-1][k]
                            for k in ("rmse_px", "median_px", "detection_rate", "ms_per_image")
                        }
                    ),
                )
            report["rendered"].append(
                {
                    "name": name,
                    "images": len(images),
                    "tags_true": rows[0]["tags_true"],
                    "rows": rows,
                }
            )

    images, truth = aprilgrid_images()
    preset = load_config("aprilgrid").detector
    grid_rows = []
    # (label, detector settings over the preset, polygonalApproxAccuracyRate or None)
    # the preset's engine is auto (eth when apriltags2-ethz is installed); OpenCV's rows pin it
    ocv: dict[str, Any] = {"engine": "opencv"}
    grid_variants: list[tuple[str, dict[str, Any], float | None]] = [
        (DEFAULT_GRID, {}, None),
        ("aprilgrid preset, auto / none", {"corner_refinement": "none"}, None),
        ("aprilgrid preset, opencv / edges", ocv, None),
        ("aprilgrid preset, opencv / subpix", {**ocv, "corner_refinement": "subpix"}, None),
        ("aprilgrid preset, opencv / none", {**ocv, "corner_refinement": "none"}, None),
        (
            "aprilgrid preset, opencv / subpix, polygonalApproxAccuracyRate 0.1",
            {**ocv, "corner_refinement": "subpix"},
            0.1,
        ),
        ("aprilgrid preset, opencv / edges, polygonalApproxAccuracyRate 0.1", ocv, 0.1),
    ]
    for label, over, rate in grid_variants:
        cfg = dataclasses.replace(preset, **over)
        found, ms = run_config(cfg, "tag36h11", images, args.repeats, rate)
        engine = resolve_engine(cfg, "tag36h11")
        grid_rows.append(
            {"config": label, "engine": engine, **compare(found, truth), "ms_per_image": ms}
        )
        log.info("aprilgrid %s: %s", label, grid_rows[-1])
    report["aprilgrid"] = {"images": len(images), "rows": grid_rows}
    report["aprilgrid_640"] = aprilgrid_640(preset, args.repeats)
    report["pytagmapper"] = pytagmapper(cfgs, args.repeats)
    report["dt_apriltags"] = dt_apriltags(cfgs, args.repeats)
    with tempfile.TemporaryDirectory(prefix="tagslam-corners-") as tmp:
        report["phone"] = phone_grid(args.repeats, Path(tmp))
    report["wall_s"] = time.perf_counter() - t_start

    json_path, _ = provenance.write(run, "corners", report, markdown)
    log.info("wrote %s and corners.md (%.0f s)", json_path, report["wall_s"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
