"""Observations: IPPE pose, corner order, first-order covariance (Monte Carlo), rejections."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conftest import shared_data
from tagslam.core import geometry as g
from tagslam.core.camera import CameraModel
from tagslam.core.config import ObservationConfig
from tagslam.core.errors import DetectionError, ObservationError
from tagslam.core.records import Detection, FrameInfo, Observation, Sequence, TagSpec
from tagslam.detection.observe import (
    REJECT_FACING_AWAY,
    REJECT_REPROJECTION,
    REJECT_SMALL_AREA,
    corner_jacobian,
    make_observations,
    observe_detection,
    pnp_covariance,
    steep_view_observations,
    tag_corners,
)

TAG_SIZE = 0.16
# Floors far below the Jacobian's figures, so the Monte Carlo tests the Jacobian alone.
CFG_NO_FLOOR = ObservationConfig(min_sigma_rot=1e-8, min_sigma_trans=1e-8)


@pytest.fixture
def camera() -> CameraModel:
    """640x480, noticeable barrel distortion, mounted off-centre and rotated on the robot."""
    T_robot_cam = g.make_T(g.rpy_to_R(-np.pi / 2, 0.0, -np.pi / 2), [0.2, -0.05, 0.4])
    return CameraModel(
        name="cam0",
        width=640,
        height=480,
        fx=500.0,
        fy=505.0,
        cx=322.0,
        cy=238.0,
        distortion=(-0.25, 0.08, 0.001, -0.0005, -0.01),
        T_robot_cam=T_robot_cam,
    )


def T_view(
    distance: float, tilt_deg: float, yaw_deg: float = 10.0, offset=(0.05, -0.03)
) -> np.ndarray:
    """T_cam_tag of a tag facing the camera (tag z towards it), tilted about its own y axis."""
    R = g.rot_x(np.pi) @ g.rot_y(np.radians(tilt_deg)) @ g.rot_z(np.radians(yaw_deg))
    return g.make_T(R, [offset[0], offset[1], distance])


def corners_of(camera: CameraModel, T_cam_tag: np.ndarray, size: float = TAG_SIZE) -> np.ndarray:
    uv, in_front = camera.project(g.transform_points(T_cam_tag, tag_corners(size)))
    assert in_front.all() and camera.in_image(uv).all()
    return uv


def observe(camera, corners, cfg=CFG_NO_FLOOR, size=TAG_SIZE, tag_id=3) -> Observation:
    o = observe_detection(Detection(frame=0, tag_id=tag_id, corners_px=corners), camera, size, cfg)
    assert isinstance(o, Observation), f"rejected: {o}"
    return o


def pose_errors(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(rotation angle rad, translation distance m) between two poses."""
    rot = g.rotation_angle(T_a[:3, :3].T @ T_b[:3, :3])
    return rot, float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))


# --- noise-free geometry --------------------------------------------------------------------


@pytest.mark.parametrize(
    "T_true",
    [
        T_view(0.8, 15.0),
        T_view(1.5, 50.0, yaw_deg=-70.0),
        T_view(0.4, 5.0, yaw_deg=170.0, offset=(-0.2, 0.1)),
    ],
    ids=["frontal", "steep", "close-offcentre"],
)
def test_noise_free_recovers_pose(camera, T_true):
    o = observe(camera, corners_of(camera, T_true))
    rot, trans = pose_errors(o.T_cam_tag, T_true)
    assert rot < 1e-6 and trans < 1e-6
    assert o.reprojection_error_px < 1e-6
    assert o.T_cam_tag_alt is not None and o.reprojection_error_alt_px > 0.1
    np.testing.assert_allclose(o.T_robot_tag, camera.T_robot_cam @ T_true, atol=1e-6)
    assert o.camera == "cam0" and o.tag_size == TAG_SIZE and o.tag_id == 3


def test_corner_order_matters(camera):
    """A cyclic shift of the corners is the same square turned by 90 deg about the tag's z."""
    T_true = T_view(0.8, 20.0)
    c = corners_of(camera, T_true)
    o = observe(camera, np.roll(c, 1, axis=0))
    rot, _ = pose_errors(o.T_cam_tag, T_true)
    assert rot == pytest.approx(np.pi / 2, abs=1e-6), "the corner order must change the pose"
    # Object point i now sees the true corner i-1, and P_(i-1) = Rz(+90 deg) P_i.
    T_turned = T_true @ g.make_T(g.rot_z(np.pi / 2), np.zeros(3))
    np.testing.assert_allclose(o.T_cam_tag, T_turned, atol=1e-6)
    # Reversing the order mirrors the square, which fits exactly with the tag turned over (seen
    # from behind): refused, whichever corner the reversal starts at.
    for shift in range(4):
        mirrored = np.roll(c[::-1], shift, axis=0)
        why = observe_detection(Detection(0, 3, mirrored), camera, TAG_SIZE, ObservationConfig())
        assert why == REJECT_FACING_AWAY


def test_corner_jacobian_matches_finite_differences(camera):
    T = T_view(0.7, 35.0, yaw_deg=25.0, offset=(0.15, 0.1))
    eps = 1e-6
    base = corners_of(camera, T).reshape(-1)
    for perturbation, apply in (
        ("right", lambda d: T @ g.se3_exp(d)),
        ("left", lambda d: g.se3_exp(d) @ T),
    ):
        J = corner_jacobian(camera, T, TAG_SIZE, perturbation)
        J_num = np.empty((8, 6))
        for k in range(6):
            d = np.zeros(6)
            d[k] = eps
            plus = corners_of(camera, apply(d)).reshape(-1)
            minus = corners_of(camera, apply(-d)).reshape(-1)
            J_num[:, k] = (plus - minus) / (2 * eps)
        np.testing.assert_allclose(J, J_num, rtol=1e-5, atol=1e-4 * np.abs(J_num).max())
        assert np.allclose(base, corners_of(camera, T).reshape(-1))


def test_left_covariance_carried_by_adjoint_equals_right(camera):
    """The camera-frame (left) covariance, carried by the adjoint, is the tag-frame (right) one."""
    for T in (T_view(0.8, 15.0), T_view(2.0, 55.0, yaw_deg=-30.0, offset=(0.4, -0.2))):
        right = pnp_covariance(camera, T, TAG_SIZE, 0.7, "right")
        left = pnp_covariance(camera, T, TAG_SIZE, 0.7, "left")
        assert not np.allclose(left, right, rtol=1e-3)  # the two tangents really differ here
        carried = g.covariance_left_to_right(T, left)
        np.testing.assert_allclose(carried, right, rtol=1e-8, atol=1e-14)
        back = g.covariance_right_to_left(T, right)
        np.testing.assert_allclose(back, left, rtol=1e-8, atol=1e-14)


def test_covariance_is_jacobian_plus_floor(camera):
    cfg = ObservationConfig(pixel_sigma=0.8, min_sigma_rot=2e-3, min_sigma_trans=1e-3)
    T = T_view(0.9, 30.0)
    o = observe(camera, corners_of(camera, T), cfg)
    floor = np.diag([2e-3**2] * 3 + [1e-3**2] * 3)
    expected = pnp_covariance(camera, T, TAG_SIZE, 0.8) + floor
    np.testing.assert_allclose(o.covariance, expected, rtol=1e-6)
    # The robot-frame measurement keeps the camera's right-tangent covariance.
    np.testing.assert_allclose(o.T_robot_tag, camera.T_robot_cam @ o.T_cam_tag, atol=1e-12)


# --- covariance consistency by Monte Carlo -----------------------------------------------------


@pytest.mark.parametrize(
    ("T_true", "seed"),
    [(T_view(0.8, 15.0), 1), (T_view(1.0, 50.0, yaw_deg=-20.0), 2)],
    ids=["fronto-parallel-ish", "steep-50deg"],
)
def test_monte_carlo_covariance_is_consistent(camera, T_true, seed):
    rng = np.random.default_rng(seed)
    sigma = 1.0
    cfg = ObservationConfig(pixel_sigma=sigma, min_sigma_rot=1e-8, min_sigma_trans=1e-8)
    c = corners_of(camera, T_true)
    n = 500
    xis = np.empty((n, 6))
    nees = np.empty(n)
    for k in range(n):
        o = observe(camera, c + rng.normal(0.0, sigma, c.shape), cfg)
        xis[k] = g.local(T_true, o.T_cam_tag)
        nees[k] = xis[k] @ np.linalg.solve(o.covariance, xis[k])
    # NEES of a consistent 6-dof estimator has mean 6 (chi-square); 500 samples: s.e. 0.15.
    assert 5.0 <= nees.mean() <= 7.5, f"NEES mean {nees.mean():.2f}"
    # The sample covariance, whitened by the predicted one, is close to the identity.
    P = pnp_covariance(camera, T_true, TAG_SIZE, sigma)
    L = np.linalg.cholesky(P)
    W = np.linalg.solve(L, np.cov(xis.T)) @ np.linalg.inv(L).T
    eig = np.linalg.eigvalsh(0.5 * (W + W.T))
    assert eig.min() > 0.7 and eig.max() < 1.4, f"whitened covariance eigenvalues {eig}"
    # No sample fell into the other IPPE solution's basin (the set-up is not ambiguous).
    assert np.abs(xis[:, :3]).max() < 0.3


def test_far_and_steep_tags_weigh_less(camera):
    cfg = ObservationConfig()
    near = observe(camera, corners_of(camera, T_view(0.5, 10.0)), cfg).covariance
    far = observe(camera, corners_of(camera, T_view(3.0, 10.0)), cfg).covariance
    steep = observe(camera, corners_of(camera, T_view(0.5, 65.0, yaw_deg=0.0)), cfg).covariance
    far_steep = observe(camera, corners_of(camera, T_view(3.0, 65.0)), cfg).covariance
    assert np.all(np.diag(far) > np.diag(near))
    assert np.all(np.diag(far_steep) > np.diag(near))
    # Steep at the same distance: the foreshortened direction (tag x, tilted about tag y) is
    # less certain. Its rotation is *better* determined than a frontal view's, which sits near
    # the IPPE ambiguity: that is first-order physics, and the Monte Carlo test confirms it.
    assert steep[3, 3] > 2.0 * near[3, 3]
    assert np.trace(steep[:3, :3]) < np.trace(near[:3, :3])


# --- rejections and the sequence stage -------------------------------------------------------


def make_seq(camera: CameraModel, n_frames: int, sizes: dict[int, float] | None = None) -> Sequence:
    return Sequence(
        root=Path("."),
        name="synthetic",
        camera=camera,
        tags=TagSpec(family="tag36h11", default_size=TAG_SIZE, sizes=sizes or {}),
        frames=tuple(FrameInfo(index=i, stamp=0.1 * i) for i in range(n_frames)),
        frame_rate=10.0,
    )


def test_zero_size_tag_is_an_error_naming_it(camera):
    seq = make_seq(camera, 2, sizes={7: 0.0})
    c = corners_of(camera, T_view(1.0, 20.0))
    dets = {0: [Detection(0, 1, c)], 1: [Detection(1, 7, c)]}
    with pytest.raises(ObservationError, match="tag 7"):
        make_observations(dets, seq, ObservationConfig())
    with pytest.raises(ObservationError, match="tag 5"):
        observe_detection(Detection(0, 5, c), camera, 0.0, ObservationConfig())
    with pytest.raises(ObservationError, match="tag 5"):
        observe_detection(Detection(0, 5, c), camera, float("nan"), ObservationConfig())


def test_nan_corners_are_refused_by_the_record():
    c = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, np.nan], [0.0, 10.0]])
    with pytest.raises(DetectionError, match="frame 4, tag 2"):
        Detection(frame=4, tag_id=2, corners_px=c)


def test_rejections_are_counted_and_every_frame_is_a_key(camera):
    seq = make_seq(camera, 4)
    good = corners_of(camera, T_view(1.0, 20.0))
    tiny = corners_of(camera, T_view(12.0, 20.0))  # ~ 6x6 px
    skewed = good.copy()
    skewed[2] += [25.0, -18.0]  # no square projects to this quadrilateral
    dets = {
        0: [Detection(0, 1, good), Detection(0, 2, tiny)],
        2: [Detection(2, 1, skewed)],
    }
    cfg = ObservationConfig()
    res = make_observations(dets, seq, cfg)
    assert set(res.observations) == {0, 1, 2, 3}
    assert [o.tag_id for o in res.observations[0]] == [1]
    assert res.observations[2] == []
    assert res.rejected == {REJECT_SMALL_AREA: 1, REJECT_REPROJECTION: 1}
    assert observe_detection(Detection(0, 2, tiny), camera, TAG_SIZE, cfg) == REJECT_SMALL_AREA
    assert observe_detection(Detection(2, 1, skewed), camera, TAG_SIZE, cfg) == REJECT_REPROJECTION


def test_batch_equals_one_by_one(camera):
    """make_observations (vectorised) gives what observe_detection gives, detection by detection."""
    rng = np.random.default_rng(7)
    seq = make_seq(camera, 60, sizes={4: 0.1, 9: 0.25})
    dets: dict[int, list[Detection]] = {}
    for f in range(60):
        for tag_id in (1, 4, 9):
            offset = (rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2))
            T = T_view(rng.uniform(0.6, 4.0), rng.uniform(0, 70), rng.uniform(-180, 180), offset)
            uv, ok = camera.project(g.transform_points(T, tag_corners(seq.tags.size_of(tag_id))))
            if ok.all() and camera.in_image(uv).all():
                noisy = uv + rng.normal(0, 0.5, uv.shape)
                dets.setdefault(f, []).append(Detection(f, tag_id, noisy))
    cfg = ObservationConfig()
    res = make_observations(dets, seq, cfg)
    n_rejected = 0
    for f, ds in dets.items():
        batch = {o.tag_id: o for o in res.observations[f]}
        for d in ds:
            single = observe_detection(d, camera, seq.tags.size_of(d.tag_id), cfg)
            if isinstance(single, str):
                n_rejected += 1
                assert d.tag_id not in batch
                continue
            o = batch[d.tag_id]
            np.testing.assert_allclose(o.T_cam_tag, single.T_cam_tag, atol=1e-9)
            np.testing.assert_allclose(o.covariance, single.covariance, rtol=1e-7, atol=1e-15)
            assert o.reprojection_error_px == pytest.approx(single.reprojection_error_px, abs=1e-9)
            assert o.tag_size == seq.tags.size_of(d.tag_id)
    assert n_rejected == sum(res.rejected.values())
    assert res.count > 100


# --- real photographs ------------------------------------------------------------------------


def test_real_dt_apriltags_poses_are_plausible():
    import cv2
    import yaml

    from tagslam.core.config import DetectorConfig
    from tagslam.detection.detect import detect_image, make_detector

    root = shared_data("dt_apriltags")
    info = yaml.safe_load((root / "test_info.yaml").read_text())["multiple_tags_test"]
    K = np.array(info["K"]).reshape(3, 3)
    cam = CameraModel("dt", 640, 480, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    detector = make_detector(DetectorConfig(), "tag36h11")
    n = 0
    for name in info["files"][:3]:
        image = cv2.imread(str(root / name), cv2.IMREAD_GRAYSCALE)
        assert image is not None
        for d in detect_image(detector, image, 0):
            o = observe_detection(d, cam, info["tag_size"], ObservationConfig())
            assert isinstance(o, Observation), f"{name} tag {d.tag_id}: {o}"
            t = o.T_cam_tag[:3, 3]
            assert 0.2 < t[2] < 3.0, f"{name} tag {d.tag_id} at {t}"
            assert o.T_cam_tag[:3, 2] @ t < 0, "the tag's face must point towards the camera"
            assert o.reprojection_error_px < 1.5
            n += 1
    assert n >= 12


def test_rig_each_detection_is_observed_with_its_own_camera(camera):
    """A rig: one tag seen by two cameras of different intrinsics, distortion model and mount
    gives the same T_robot_tag through each; the detection's camera name picks the camera."""
    import dataclasses

    fisheye = CameraModel(
        name="cam1",
        width=800,
        height=600,
        fx=300.0,
        fy=300.0,
        cx=400.0,
        cy=300.0,
        distortion=(0.01, -0.005, 0.001, 0.0),
        distortion_model="equidistant",
        T_robot_cam=g.make_T(
            g.rpy_to_R(-np.pi / 2, 0.0, np.pi / 2), [-0.2, 0.05, 0.4]
        ),  # looking back
    )
    T_robot_tag = g.make_T(
        g.rpy_to_R(np.pi / 2, 0.0, -np.pi / 2), [1.5, 0.1, 0.5]
    )  # ahead, facing back
    T_robot_tag_b = g.make_T(g.rpy_to_R(np.pi / 2, 0.0, np.pi / 2), [-1.5, -0.1, 0.5])  # behind
    dets = []
    for cam, T_rt in ((camera, T_robot_tag), (fisheye, T_robot_tag_b)):
        T_ct = np.linalg.inv(cam.T_robot_cam) @ T_rt
        uv, ok = cam.project(tag_corners(TAG_SIZE) @ T_ct[:3, :3].T + T_ct[:3, 3])
        assert ok.all() and cam.in_image(uv).all()
        dets.append(Detection(0, 5 if cam is camera else 6, uv, cam.name))
    seq = Sequence(
        Path("."),
        "rig",
        camera,
        TagSpec("tag36h11", TAG_SIZE),
        (FrameInfo(0, 0.0),),
        10.0,
        cameras=(camera, fisheye),
    )
    obs = {o.tag_id: o for o in make_observations({0: dets}, seq, CFG_NO_FLOOR).observations[0]}
    assert obs[5].camera == "cam0" and obs[6].camera == "cam1"
    assert np.abs(g.local(T_robot_tag, obs[5].T_robot_tag)).max() < 1e-6
    assert np.abs(g.local(T_robot_tag_b, obs[6].T_robot_tag)).max() < 1e-6
    with pytest.raises(Exception, match="no camera 'cam9'"):
        make_observations({0: [dataclasses.replace(dets[0], camera="cam9")]}, seq, CFG_NO_FLOOR)


def test_rig_sequence_folder_round_trip(tmp_path, camera):
    from tagslam.io.sequence import read_sequence, write_frames_csv, write_sequence_yaml

    cam1 = CameraModel(
        "cam1",
        800,
        600,
        300.0,
        300.0,
        400.0,
        300.0,
        (0.01, 0.0, 0.0, 0.0),
        T_robot_cam=np.eye(4),
        distortion_model="equidistant",
    )
    write_sequence_yaml(
        tmp_path / "sequence.yaml", "rig", (camera, cam1), TagSpec("tag36h11", 0.1), 10.0
    )
    write_frames_csv(tmp_path / "frames.csv", [FrameInfo(0, 0.0)], tmp_path)
    seq = read_sequence(tmp_path)
    assert [c.name for c in seq.cameras] == ["cam0", "cam1"]
    assert seq.camera_for("cam1").distortion_model == "equidistant"
    assert np.allclose(seq.camera_for("cam0").T_robot_cam, camera.T_robot_cam)


def test_min_view_angle_rejects_lines_of_sight_close_to_the_tags_plane(camera):
    """The angle is between the line of sight (tag centre to camera) and the tag's plane: 90
    degrees face-on. A tag turned 65 degrees about its y axis, seen straight on, is seen at 25."""
    from tagslam.detection.observe import REJECT_STEEP_VIEW

    cfg = ObservationConfig(min_view_angle_deg=30.0)
    at_25 = corners_of(camera, T_view(1.0, 65.0, yaw_deg=0.0, offset=(0.0, 0.0)))
    at_35 = corners_of(camera, T_view(1.0, 55.0, yaw_deg=0.0, offset=(0.0, 0.0)))
    assert observe_detection(Detection(0, 3, at_25), camera, TAG_SIZE, cfg) == REJECT_STEEP_VIEW
    assert isinstance(observe_detection(Detection(0, 3, at_35), camera, TAG_SIZE, cfg), Observation)
    off = ObservationConfig(min_view_angle_deg=0.0)
    assert isinstance(observe_detection(Detection(0, 3, at_25), camera, TAG_SIZE, off), Observation)


def test_steep_views_are_kept_apart_for_the_final_solve(camera):
    # backend.corners_steep_views: what min_view_angle_deg rejects, observed without that check
    seq = make_seq(camera, 1)
    dets = {
        0: [
            Detection(0, 1, corners_of(camera, T_view(1.0, 20.0))),
            Detection(0, 2, corners_of(camera, T_view(1.0, 80.0))),
        ]
    }
    cfg = ObservationConfig(min_view_angle_deg=15.0)
    assert [o.tag_id for o in make_observations(dets, seq, cfg).observations[0]] == [1]
    steep = steep_view_observations(dets, seq, cfg)
    assert [o.tag_id for o in steep[0]] == [2]
    assert steep_view_observations(dets, seq, ObservationConfig(min_view_angle_deg=0.0)) == {}


def _observation_row(k: int) -> dict:
    rng = np.random.default_rng(k)
    T = g.make_T(g.so3_exp(rng.normal(size=3)), rng.normal(size=3) + np.array([0, 0, 3]))
    A = rng.normal(size=(6, 6))
    cov = A @ A.T + 0.1 * np.eye(6)
    return {
        "frame": k,
        "tag_id": 3 + k,
        "camera": "cam0",
        "T_cam_tag": T,
        "T_robot_tag": T,
        "covariance": 0.5 * (cov + cov.T),
        "reprojection_error_px": 0.1 * k,
        "T_cam_tag_alt": T if k % 2 else None,
        "reprojection_error_alt_px": 0.2 if k % 2 else float("inf"),
        "tag_size": 0.1,
        "corners_px": rng.normal(size=(4, 2)),
        "covariance_alt": cov if k % 2 else None,
        "ambiguous": k % 4 == 1,
    }


def test_observations_made_in_a_batch_are_made_one_by_one():
    """Observation.many: the fields, bytes and errors of Observation(...) one at a time."""
    rows = [_observation_row(k) for k in range(7)]
    for a, b in zip(Observation.many(rows), [Observation(**r) for r in rows], strict=True):
        for f in ("frame", "tag_id", "camera", "reprojection_error_px", "ambiguous", "tag_size"):
            assert getattr(a, f) == getattr(b, f)
        for f in ("T_cam_tag", "T_robot_tag", "covariance", "T_cam_tag_alt", "covariance_alt"):
            u, v = getattr(a, f), getattr(b, f)
            assert (u is None) == (v is None)
            assert u is None or (u.tobytes() == v.tobytes() and not u.flags.writeable)
    assert Observation.many([]) == []
    bad_T = dict(rows[2], T_robot_tag=rows[2]["T_robot_tag"] * 1.01)
    asym = rows[3]["covariance"].copy()
    asym[0, 1] += 1.0
    not_pd = -np.eye(6)
    for bad in (
        bad_T,
        dict(rows[3], covariance=asym),
        dict(rows[4], covariance=not_pd),
        dict(rows[5], covariance_alt=not_pd),
        dict(rows[0], ambiguous=True),
    ):
        with pytest.raises(ObservationError) as one:
            Observation(**bad)
        with pytest.raises(ObservationError) as many:
            Observation.many([rows[1], bad, rows[6]])
        assert str(many.value) == str(one.value)
