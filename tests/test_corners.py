"""Edge-line corner refinement against the exact projection of rendered tags."""

from __future__ import annotations

import numpy as np

from tagslam.core.camera import CameraModel
from tagslam.core.config import DetectorConfig
from tagslam.core.geometry import make_T, rot_x, rot_y, transform_points
from tagslam.detection.corners import (
    edge_width_px,
    refine_corners_batch,
    refine_corners_from_edges,
    wander_limit_px,
)
from tagslam.detection.detect import detect_image, edge_cells, make_detector
from tagslam.sim.render import MarkerRenderer, RenderOptions

CAM = CameraModel("c", 640, 480, 525.0, 525.0, 319.5, 239.5)


def scenes(rng, n=40):
    for _ in range(n):
        z = rng.uniform(0.6, 2.2)
        T = make_T(
            rot_x(np.pi) @ rot_y(rng.uniform(-0.8, 0.8)) @ rot_x(rng.uniform(-0.5, 0.5)),
            [rng.uniform(-0.15, 0.15) * z, rng.uniform(-0.1, 0.1) * z, z],
        )
        yield T


def corner_errors(refinement: str, blur: float) -> np.ndarray:
    rng = np.random.default_rng(4)
    renderer = MarkerRenderer(CAM, "tag36h11", RenderOptions(blur_sigma=blur), seed=1)
    cfg = DetectorConfig(corner_refinement=refinement)
    det = make_detector(cfg, "tag36h11")
    h = 0.08
    P = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]])
    errs = []
    for T in scenes(rng):
        img = renderer.render(np.array([7]), np.array([0.16]), T[None], rng=rng)
        found = detect_image(det, img, 0, edge_cells(cfg, det))
        if found:
            truth, _ = CAM.project(transform_points(T, P))
            errs.append(found[0].corners_px - truth)
    return np.array(errs)


def test_edges_beat_subpix_and_are_unbiased():
    for blur in (0.5, 1.0):
        sub, edges = corner_errors("subpix", blur), corner_errors("edges", blur)
        assert len(edges) >= 30
        rms_sub, rms_edges = np.sqrt((sub**2).mean()), np.sqrt((edges**2).mean())
        assert rms_edges < 0.6 * rms_sub, (blur, rms_sub, rms_edges)
        # the mean error of each corner index: an inward pull shows as opposite signs per corner
        assert np.abs(edges.mean(axis=0)).max() < 0.08, (blur, edges.mean(axis=0))
        assert rms_edges < 0.2, (blur, rms_edges)


def test_apriltag_refinement_is_put_on_the_pixel_centre_grid():
    err = corner_errors("apriltag", 0.7)
    assert np.abs(err.reshape(-1, 2).mean(axis=0)).max() < 0.1


def test_refinement_gives_up_on_tiny_or_flat_input():
    img = np.full((100, 100), 128, np.uint8)
    square = np.array([[40.0, 40], [60, 40], [60, 60], [40, 60]])
    assert refine_corners_from_edges(img, square, 8) is None  # no edges at all
    assert refine_corners_from_edges(img, square / 10, 8) is None  # 2 px tag


def test_one_image_s_markers_are_refined_at_once_as_each_alone():
    rng = np.random.default_rng(7)
    renderer = MarkerRenderer(CAM, "tag36h11", RenderOptions(blur_sigma=0.7), seed=1)
    poses = [
        make_T(rot_x(np.pi) @ rot_y(0.3 * k - 0.3), [0.35 * k - 0.35, 0.0, 1.0 + 0.3 * k])
        for k in range(3)
    ]
    img = renderer.render(np.array([1, 2, 3]), np.full(3, 0.16), np.array(poses), rng=rng)
    h = 0.08
    P = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]])
    start = np.array([CAM.project(transform_points(T, P))[0] for T in poses]) + rng.normal(
        0, 0.3, (3, 4, 2)
    )
    flat = np.array([[10.0, 10], [12, 10], [12, 12], [10, 12]])  # 2 px: refused, and alone in that
    batch, ok = refine_corners_batch(img, np.concatenate([start, flat[None]]), 8)
    assert ok.tolist() == [True, True, True, False] and np.isnan(batch[3]).all()
    for k in range(3):
        alone = refine_corners_from_edges(img, start[k], 8)
        assert alone is not None and np.abs(alone - batch[k]).max() < 1e-9


def test_passes_to_convergence_recover_a_start_a_pixel_off():
    """A start 1-2 px off on a blurred tag: two passes of the edge fit stop short of the edges,
    passes until no corner moves 0.02 px reach them (``converged_px``; not the default, which
    fits real photos better with two: tagslam.detection.detect.OPENCV_EDGE_PASSES)."""
    rng = np.random.default_rng(5)
    renderer = MarkerRenderer(CAM, "tag36h11", RenderOptions(blur_sigma=1.4), seed=1)
    h = 0.08
    P = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]])
    passes, converged_px = 8, 0.02
    two, many = [], []
    for T in scenes(rng, 20):
        img = renderer.render(np.array([7]), np.array([0.16]), T[None], rng=rng)
        truth, _ = CAM.project(transform_points(T, P))
        start = truth + rng.uniform(-1.0, 1.0, truth.shape)
        a, ok_a = refine_corners_batch(img, start[None], 8, iterations=2)
        b, ok_b = refine_corners_batch(
            img, start[None], 8, iterations=passes, converged_px=converged_px
        )
        if ok_a[0] and ok_b[0]:
            two.append(a[0] - truth)
            many.append(b[0] - truth)
    assert len(many) >= 15
    rms_two, rms_many = np.sqrt(np.mean(np.square(two))), np.sqrt(np.mean(np.square(many)))
    assert rms_many < 0.5 * rms_two and rms_many < 0.08, (rms_two, rms_many)


def _tag_in_view(
    renderer: MarkerRenderer, rng: np.random.Generator, offset: float, depth: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Tag 7 (16 cm) rendered facing the camera, turned up to 0.4 / 0.3 rad, ``offset`` m off
    the axis at ``depth`` m: the image and its true corners (px)."""
    h = 0.08
    P = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]])
    T = make_T(
        rot_x(np.pi) @ rot_y(rng.uniform(-0.4, 0.4)) @ rot_x(rng.uniform(-0.3, 0.3)),
        [rng.uniform(-offset, offset), rng.uniform(-offset, offset), rng.uniform(*depth)],
    )
    img = renderer.render(np.array([7]), np.array([0.16]), T[None], rng=rng)
    truth, _ = CAM.project(transform_points(T, P))
    return img, truth


def test_the_window_widens_to_a_blurred_edge():
    """Edges blurred wider than the 2.5 px window (large tags in soft photos: pytagmapper's
    table photos measure 2-4 px) truncate the gradient and leave the fit between the start and
    the edge; the window then takes 1.5 times the measured width (``blur_widths``) and the corners
    reach the edges. On sharp edges the window, and so every corner, stays as it was."""
    rng = np.random.default_rng(11)
    for blur, widths in ((3.0, (2.7, 3.6)), (0.7, (0.6, 1.2))):
        renderer = MarkerRenderer(CAM, "tag36h11", RenderOptions(blur_sigma=blur), seed=1)
        fixed, wide = [], []
        for _ in range(6):
            img, truth = _tag_in_view(renderer, rng, 0.03, (0.4, 0.5))
            start = truth + rng.uniform(-1.5, 1.5, truth.shape)
            width = edge_width_px(img, start[None], 8)[0]
            assert widths[0] < width < widths[1], (blur, width)
            a, ok_a = refine_corners_batch(img, start[None], 8, blur_widths=0.0)
            b, ok_b = refine_corners_batch(img, start[None], 8)
            assert ok_a[0] and ok_b[0]
            fixed.append(a[0] - truth)
            wide.append(b[0] - truth)
        rms_fixed, rms_wide = np.sqrt(np.mean(np.square(fixed))), np.sqrt(np.mean(np.square(wide)))
        if blur > 2:
            assert rms_wide < 0.5 * rms_fixed, (rms_fixed, rms_wide)
        else:
            assert np.array_equal(np.array(fixed), np.array(wide))


def test_a_large_tag_s_corner_far_off_is_refined_not_refused():
    """A large blurred tag (180-210 px a side, as pytagmapper's photos' 150-390 px) whose
    detector corner is 7 px off: the fit moves it more than the old fixed limit
    (max(2, cells / 2) = 4 px) and keeps it, within half a cell (``wander_limit_px``); on
    small tags the limit stays that fixed one."""
    rng = np.random.default_rng(3)
    renderer = MarkerRenderer(CAM, "tag36h11", RenderOptions(blur_sigma=2.5), seed=1)
    moved = []
    for trial in range(6):
        img, truth = _tag_in_view(renderer, rng, 0.02, (0.38, 0.45))
        start = truth + rng.uniform(-0.5, 0.5, truth.shape)
        k = trial % 4
        out = truth[k] - truth.mean(axis=0)
        start[k] += 7.0 * out / np.linalg.norm(out)
        refined, ok = refine_corners_batch(img, start[None], 8)
        assert ok[0], trial
        err_start, err = np.abs(start - truth).max(), np.abs(refined[0] - truth).max()
        assert err < 0.3 * err_start, (trial, err_start, err)
        moved.append(np.abs(refined[0] - start).max())
    assert max(moved) > 4.0, moved
    small = np.array([[[0.0, 0], [40, 0], [40, 40], [0, 40]]])
    assert np.allclose(wander_limit_px(small, 8), 4.0)
    assert np.allclose(wander_limit_px(5 * small, 8), 0.5 * 200 / 8)
