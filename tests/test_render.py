"""The marker renderer: OpenCV's detector finds the rendered tags where the projection puts them.

Images are rendered in memory from the shipped scenarios' worlds and trajectories (no files).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tagslam.core.camera import CameraModel
from tagslam.core.geometry import inv_T, make_T, rot_x, rot_y
from tagslam.detection.aruco import aruco_dictionary
from tagslam.sim.render import MarkerRenderer, RenderOptions
from tagslam.sim.scenario import load_scenario
from tagslam.sim.trajectory import handheld_trajectory, path_trajectory
from tagslam.sim.world import build_world, camera_model, project_tags

PINHOLE = CameraModel("pinhole", 640, 480, 525.0, 525.0, 319.5, 239.5)
CLEAN = RenderOptions(
    wall_texture=0.0, blur_sigma=0.0, vignetting=0.0, gradient=0.0, gain_drift=0.0, offset_drift=0.0
)
FACING = rot_x(np.pi)  # tag z towards the camera, tag y up (camera -y)


def detector() -> cv2.aruco.ArucoDetector:
    """OpenCV's ArucoDetector with sub-pixel corners, as configs/default.yaml sets it up."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 5
    params.cornerRefinementMaxIterations = 30
    params.cornerRefinementMinAccuracy = 0.01
    return cv2.aruco.ArucoDetector(aruco_dictionary("tag36h11"), params)


def scenario_frames(name: str, frames: list[int], seed: int = 1):
    """(camera, world, [(image, exact corners {id: 4x2})]) for some frames of a scenario."""
    s = load_scenario(name)
    cam = camera_model(s)
    world = build_world(s, np.random.default_rng(seed))
    if s.trajectory.type == "path":
        traj, _ = path_trajectory(s)
    else:
        traj, _ = handheld_trajectory(s, np.random.default_rng(seed))
    T_world_cam = traj.T_world_robot[frames] @ cam.T_robot_cam
    uv, visible, unoccluded = project_tags(world, cam, T_world_cam, s.detections)
    renderer = MarkerRenderer(cam, world.family, s.render, seed=seed)
    out = []
    for k, f in enumerate(frames):
        keep = unoccluded[k]
        T_cam_tag = inv_T(T_world_cam[k]) @ world.T_world_tag[keep]
        img = renderer.render(
            world.tag_ids[keep],
            world.sizes[keep],
            T_cam_tag,
            float(traj.stamps[f]),
            np.random.default_rng(f),
        )
        exact = {int(world.tag_ids[j]): uv[k, j] for j in np.nonzero(visible[k])[0]}
        out.append((img, exact))
    return cam, world, out


@pytest.mark.parametrize(
    "name, frames",
    [
        ("corridor", [0, 37, 290, 560]),
        ("loop", [0, 60, 68, 140]),  # 60-68: going round the first corner
        ("room", [0, 120, 250]),
    ],
)
def test_detected_corners_match_the_projection_in_opencv_order(name, frames):
    det = detector()
    _, _, rendered = scenario_frames(name, frames)
    errors: list[float] | np.ndarray
    errors = []
    for img, exact in rendered:
        assert img.dtype == np.uint8 and img.shape == (480, 640)
        corners, ids, _ = det.detectMarkers(img)
        assert ids is not None and len(ids) >= 2
        found = 0
        for c, tag_id in zip(corners, ids.ravel()):
            # Every detection is a tag that the simulator says is visible (no phantom ids).
            assert int(tag_id) in exact, f"detected tag {tag_id} is not one the projection sees"
            c = c.reshape(4, 2).astype(np.float64)
            truth = exact[int(tag_id)]
            dist = np.linalg.norm(c[:, None, :] - truth[None, :, :], axis=2)
            # Same order: each detected corner is nearest to the projected corner of its index.
            assert np.array_equal(dist.argmin(axis=1), np.arange(4)), (
                f"tag {tag_id}: corner order differs"
            )
            errors.extend(np.diag(dist))
            found += 1
        assert found >= 0.8 * len(exact)
    errors = np.array(errors)
    # What remains is the detector's: cornerSubPix pulls the corners of a blurred square
    # 0.2-0.5 px inwards, more on small oblique tags (the rendering itself is exact to ~0.02 px,
    # see test_edges_land_at_subpixel_positions). Median 0.35-0.4 px, 90 % under 0.75 px (corridor)
    # or 1.05 px (room: small tags at up to 75 deg), the worst about 2-2.8 px.
    assert np.median(errors) < 0.6
    assert np.percentile(errors, 90) < 1.3
    assert errors.max() < 3.0


def test_edges_land_at_subpixel_positions():
    """The coverage across an edge integrates to the exact edge position (no 1/ss quantisation)."""
    r = MarkerRenderer(PINHOLE, "tag36h11", CLEAN, seed=0)
    z, size = 1.0, 0.16
    for dx in np.linspace(0.0, 0.004, 9):  # 0 .. 2.1 px in steps of 0.26 px
        T = make_T(FACING, [dx, 0.0, z])
        refl = r.render_reflectance(np.array([0]), np.array([size]), T[None])
        row = refl[236:243].mean(axis=0)
        u_edge = PINHOLE.fx * (dx - size / 2) / z + PINHOLE.cx  # left edge of the black square
        a, b = (
            int(np.floor(u_edge)) - 4,
            int(np.floor(u_edge)) + 3,
        )  # pixels a..b-1 (quiet zone | black)
        covered = ((CLEAN.white - row[a:b]) / (CLEAN.white - CLEAN.black)).sum()
        assert abs((b - 0.5) - covered - u_edge) < 0.05


def test_same_generator_same_image_and_noise_statistics():
    T = make_T(rot_y(0.3) @ FACING, [0.05, 0.02, 1.2])
    opts = RenderOptions()
    r = MarkerRenderer(PINHOLE, "tag36h11", opts, seed=4)
    args = (np.array([7]), np.array([0.16]), T[None], 3.0)
    a = r.render(*args, rng=np.random.default_rng(1))
    b = MarkerRenderer(PINHOLE, "tag36h11", opts, seed=4).render(
        *args, rng=np.random.default_rng(1)
    )
    c = r.render(*args, rng=np.random.default_rng(2))
    clean = r.render(*args, rng=None)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    diff = a.astype(float) - clean.astype(float)
    expected = np.sqrt(opts.noise_sigma**2 + opts.shot_noise * clean.astype(float).mean())
    assert 0.7 * expected < diff.std() < 1.3 * expected
    assert abs(diff.mean()) < 0.2


def test_tags_behind_grazing_or_partly_outside():
    r = MarkerRenderer(PINHOLE, "tag36h11", CLEAN, seed=0)
    empty = r.render(np.array([], int), np.array([]), np.zeros((0, 4, 4)))
    behind = make_T(FACING, [0.0, 0.0, -1.0])
    grazing = make_T(rot_y(np.radians(85.0)) @ FACING, [0.0, 0.0, 1.0])
    straddling = make_T(FACING, [0.0, 0.0, 0.01])  # quiet-zone corners behind the near plane
    for T in (behind, grazing, straddling):
        img = r.render(np.array([3]), np.array([0.16]), T[None])
        assert np.array_equal(img, empty)
    # Half out of the image: drawn, clipped, no error.
    half = make_T(FACING, [0.62, 0.0, 1.0])  # centre at u ~ 645 px
    img = r.render(np.array([3]), np.array([0.16]), half[None])
    changed = np.nonzero(np.abs(img.astype(int) - empty.astype(int)).max(axis=0) > 10)[0]
    assert changed.size and changed.min() > 560 and changed.max() == 639


def test_quiet_zone_and_marker_bitmap():
    opts = RenderOptions(quiet_zone_cells=2)
    r = MarkerRenderer(PINHOLE, "tag36h11", opts, seed=0)
    bm = r.bitmap(5)
    assert bm.shape == (8 + 4, 8 + 4)
    assert np.all(bm[:2] == opts.white) and np.all(bm[:, -2:] == opts.white)
    assert np.all(bm[2, 2:-2] == opts.black)  # the black border of the marker
    marker = cv2.aruco.generateImageMarker(aruco_dictionary("tag36h11"), 5, 8, borderBits=1)
    assert np.array_equal(bm[2:-2, 2:-2] == opts.white, marker > 127)
    big = r.bitmap(5, 4)
    assert big.shape == (48, 48) and np.array_equal(big[::4, ::4], bm)


def test_jpeg_and_png_encoding():
    T = make_T(FACING, [0.0, 0.0, 1.0])
    img = MarkerRenderer(PINHOLE, "tag36h11", RenderOptions(), seed=0).render(
        np.array([1]), np.array([0.16]), T[None]
    )
    png, ext = MarkerRenderer(PINHOLE, "tag36h11", RenderOptions(), seed=0).encode(img)
    decoded = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert decoded is not None
    assert ext == ".png" and np.array_equal(decoded, img)
    jr = MarkerRenderer(PINHOLE, "tag36h11", RenderOptions(jpeg_quality=90), seed=0)
    jpg, ext = jr.encode(img)
    assert ext == ".jpg" == jr.extension
    back = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert back is not None
    assert np.abs(back.astype(int) - img.astype(int)).mean() < 4


def test_lighting_drifts_smoothly():
    r = MarkerRenderer(PINHOLE, "tag36h11", RenderOptions(), seed=2)
    gains = np.array([r.lighting(t)[0] for t in np.arange(0.0, 60.0, 0.1)])
    assert gains.max() - gains.min() > 0.05  # it does change
    assert np.abs(np.diff(gains)).max() < 0.01  # but slowly, frame to frame


def test_bad_options_are_rejected():
    with pytest.raises(ValueError, match=r"render\.supersample"):
        MarkerRenderer(PINHOLE, "tag36h11", RenderOptions(supersample=0))


def test_a_two_bit_border_keeps_the_black_square_and_shrinks_the_bits():
    """border_bits=2 (a Kalibr AprilGrid's tags): the bitmap's black border is two cells wide,
    the square as large as with one (OpenCV reads it back with markerBorderBits 2)."""
    r1 = MarkerRenderer(PINHOLE, "tag36h11", CLEAN, seed=0)
    r2 = MarkerRenderer(PINHOLE, "tag36h11", CLEAN, seed=0, border_bits=2)
    b1, b2 = r1.bitmap(5), r2.bitmap(5)
    assert b1.shape == (10, 10) and b2.shape == (12, 12)  # 1 quiet-zone cell either side
    assert (b2[1:3, 1:11] < 0.5).all() and (b2[1:11, 1:3] < 0.5).all()
    with pytest.raises(ValueError, match="border_bits"):
        MarkerRenderer(PINHOLE, "tag36h11", CLEAN, border_bits=0)
