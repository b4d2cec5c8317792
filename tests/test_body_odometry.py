"""A moving body's own odometry (core/bodies.py, io/body_odometry.py, backends/graph_bodies.py).

The simulated block (tagslam/sim/bodies.py) with odometry of seeded noise: its track no worse
than without, and the frames where only a far camera sees it placed far better, with and
without amnesia; the odometry read from a CSV through ``T_body_odom``; and a TagSLAM setup
written here (tagslam.yaml, cameras.yaml, camera_poses.yaml and a ROS1 bag) whose moving body
has an ``odom_topic`` runs, honoured.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from tagslam.backends.factors import covariance_of
from tagslam.backends.graph_bodies import BodyGraph, body_odometry_config
from tagslam.backends.odometry_noise import OdometryNoise
from tagslam.cli.main import main
from tagslam.core.config import OdometryConfig, load_config
from tagslam.core.errors import ConfigError
from tagslam.core.geometry import T_to_pos_quat, inv_T, se3_log
from tagslam.core.records import FrameInfo, Sequence, TagSpec
from tagslam.io.body_odometry import body_odometry
from tagslam.io.formats import read_tum
from tagslam.io.sequence import write_odometry_csv
from tagslam.io.tagslam_setup import adaptive_odometry, read_tagslam_setup
from tagslam.sim.bodies import (
    OBJECT_TAG_SIZE,
    T_BODY_ODOM,
    T_BODY_TAG,
    ObjectScene,
    object_config,
    object_errors_mm,
    object_scene,
)

ODO = (0.002, 0.001)  # rad, m per frame: the block's odometry noise
ODO_KEYS = {"odom_sigma_rot": ODO[0], "odom_sigma_trans": ODO[1]}


def _errors_mm(scene: ObjectScene, amnesia: bool, odometry: bool) -> dict[int, float]:
    return object_errors_mm(scene, amnesia, ODO if odometry else None)


def _rms(e: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(e))))


@pytest.mark.parametrize("amnesia", [False, True])
def test_odometry_places_the_frames_only_a_far_camera_sees(amnesia: bool) -> None:
    """Every 4th of 40 frames only a camera 4.5 m away sees the block (8 cm tags, 16 px): alone
    its depth and its tags' mirrored IPPE poses throw the block off; the odometry (2 mrad, 1 mm
    a frame) carries it across. Measured over seeds 0-2, RMS mm without -> with odometry:
    far frames 66 / 116 / 95 -> 1.5 / 1.2 / 1.4, all frames 33 / 58 / 48 -> 1.0 / 1.0 / 1.2;
    amnesia (tag 0 alone, TagSLAM's reset): far 176 / 172 / 131 -> 2.5 / 1.9 / 2.4, all
    92 / 86 / 67 -> 1.9 / 1.6 / 1.9."""
    far = frozenset(range(2, 40, 4))
    scene = object_scene(40, 0.5, seed=0, odometry=ODO, far_frames=far)
    without = _errors_mm(scene, amnesia, odometry=False)
    with_odo = _errors_mm(scene, amnesia, odometry=True)
    assert set(with_odo) == set(without) == set(range(40))
    assert _rms(list(with_odo.values())) <= _rms(list(without.values()))
    far_with = _rms([with_odo[f] for f in far])
    assert far_with < 5.0 and far_with < 0.2 * _rms([without[f] for f in far])


def test_a_track_initialised_from_poor_views_settles_before_the_odometry_ties_it() -> None:
    """120 frames, seed 2: initialised frame by frame from single views (some mirrored, some
    far: up to 30 cm off), the whole track tied at once by the odometry's tight steps stayed in
    a wrong minimum (38.6 mm ATE); each frame first solved on its own views, then tied: 1.18 mm
    (seeds 0-4: 0.99 / 1.10 / 1.18 / 0.99 / 1.15, benchmarks/bodies.py odometry)."""
    far = frozenset(range(2, 120, 4))
    scene = object_scene(120, 0.5, seed=2, odometry=ODO, far_frames=far)
    assert _rms(list(_errors_mm(scene, False, odometry=True).values())) < 2.5


def test_odometry_is_no_worse_where_the_near_cameras_see_every_frame() -> None:
    """The plain scene (two cameras 1.5 m away, every frame): ATE 1.44 -> 0.94 mm measured
    (seeds 0 and 2: 1.41 -> 0.90, 1.76 -> 0.68)."""
    scene = object_scene(40, 0.5, seed=1, odometry=ODO)
    without, with_odo = (_errors_mm(scene, False, o) for o in (False, True))
    assert _rms(list(with_odo.values())) <= _rms(list(without.values()))


def test_odometry_file_is_read_through_T_body_odom(tmp_path: Path) -> None:
    """``odometry_file`` (``T_odom_child``) through ``T_body_odom``: with noise-free odometry,
    the step between any two frames is the block's true one; frames past its end have none."""
    scene = object_scene(12, 0.5, odometry=(0.0, 0.0))
    frames = sorted(scene.T_odom_child)[:10]  # the stream ends at frame 9
    write_odometry_csv(
        tmp_path / "odometry.csv",
        [scene.stamps[f] for f in frames],
        [scene.T_odom_child[f] for f in frames],
    )
    p, q = T_to_pos_quat(T_BODY_ODOM)
    block = {"odometry_file": "odometry.csv", **ODO_KEYS}
    cfg = object_config(block=block | {"odom_position": p.tolist(), "odom_orientation": q.tolist()})
    seq = Sequence(
        root=tmp_path,
        name="object",
        camera=scene.cameras["cam0"],
        tags=TagSpec("tag36h11", OBJECT_TAG_SIZE),
        frames=tuple(FrameInfo(f, scene.stamps[f]) for f in sorted(scene.stamps)),
        frame_rate=10.0,
    )
    T = body_odometry(cfg, seq)["block"]
    assert sorted(T) == frames
    truth = scene.T_world_body
    for a, b in ((0, 1), (2, 9)):
        d = se3_log(inv_T(inv_T(truth[a]) @ truth[b]) @ inv_T(T[a]) @ T[b])
        assert np.abs(d).max() < 1e-7  # the CSV's 9 decimals
    # without T_body_odom the steps are the odometry frame's, not the block's
    T = body_odometry(object_config(block=block), seq)["block"]
    d = se3_log(inv_T(inv_T(truth[2]) @ truth[9]) @ inv_T(T[2]) @ T[9])
    assert np.abs(d).max() > 1e-3
    with pytest.raises(ConfigError, match=r"bodies.moving\[0\] \(block\): odometry needs"):
        object_config(block={"odometry_file": "odometry.csv"})


# --- a TagSLAM setup whose moving body has odometry ------------------------------------------

T0 = 1_700_000_000  # the bag's epoch (s)


def _pose_yaml(T: np.ndarray, sigma: float | None = None) -> dict[str, Any]:
    """A TagSLAM pose: position and angle-axis rotation (x, y, z), optionally its sigmas."""
    xyz = lambda v: {k: float(x) for k, x in zip("xyz", v, strict=True)}  # noqa: E731
    out = {"position": xyz(T[:3, 3]), "rotation": xyz(se3_log(T)[:3])}
    if sigma is not None:
        out |= {"position_noise": xyz([sigma] * 3), "rotation_noise": xyz([sigma] * 3)}
    return out


def _write_setup(root: Path, scene: ObjectScene, odometry: bool) -> Path:
    """The block's run as a TagSLAM setup: a static rig, its three cameras held, the block a
    moving body (tag 0 posed, tags 1 and 2 to be found) with ``odom_topic`` if ``odometry``."""
    root.mkdir(parents=True)
    block: dict[str, Any] = {"is_static": False, "type": "simple", "default_tag_size": 0.08}
    block["tags"] = [{"id": 0, "size": 0.08, "pose": _pose_yaml(T_BODY_TAG[0], 1e-5)}]
    block["tags"] += [{"id": t, "size": 0.08} for t in (1, 2)]
    if odometry:
        block |= {"odom_topic": "/block/odom", "odom_frame_id": "block_odom"}
        block |= {"T_body_odom": _pose_yaml(T_BODY_ODOM)}
        block |= {"odom_rotation_noise": ODO[0], "odom_translation_noise": ODO[1]}
    rig = {"is_static": True, "type": "simple", "pose": _pose_yaml(np.eye(4), 1e-6)}
    doc = {"tagslam_parameters": {"pixel_noise": 0.5}, "bodies": [{"rig": rig}, {"block": block}]}
    (root / "tagslam.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    cams, poses = {}, {}
    for name, c in scene.cameras.items():
        cams[name] = {
            "camera_model": "pinhole",
            "distortion_model": "plumb_bob",
            "distortion_coeffs": [float(x) for x in c.distortion],
            "intrinsics": [c.fx, c.fy, c.cx, c.cy],
            "resolution": [c.width, c.height],
            "tagtopic": f"/{name}/tags",
            "rig_body": "rig",
        }
        poses[name] = {"pose": _pose_yaml(c.T_robot_cam, 1e-6)}
    (root / "cameras.yaml").write_text(yaml.safe_dump(cams, sort_keys=False))
    (root / "camera_poses.yaml").write_text(yaml.safe_dump(poses, sort_keys=False))
    _write_bag(root / "tag_detections.bag", scene)
    return root


def _write_bag(path: Path, scene: ObjectScene) -> None:
    """ROS1: per frame each camera's ApriltagArrayStamped (TagSLAM's corner order) and the
    block's nav_msgs/Odometry (odom -> block_odom)."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    from tagslam.core.corner_orders import from_opencv
    from test_bags import (
        APRILTAG_ARRAY_STAMPED_MD5,
        APRILTAG_ARRAY_STAMPED_ROS1,
        TAGS_ROS1,
        apriltag_msg,
    )

    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg(APRILTAG_ARRAY_STAMPED_ROS1, TAGS_ROS1))
    m = lambda name, **kw: ts.types[name](**kw)  # noqa: E731
    vec = lambda name, v: m(name, **dict(zip("xyzw", map(float, v), strict=False)))  # noqa: E731

    def header(ns: int, frame: str) -> Any:
        t = m("builtin_interfaces/msg/Time", sec=ns // 10**9, nanosec=ns % 10**9)
        return m("std_msgs/msg/Header", seq=0, stamp=t, frame_id=frame)

    def pose(T: np.ndarray) -> Any:
        p, q = T_to_pos_quat(T)
        point, quat = vec("geometry_msgs/msg/Point", p), vec("geometry_msgs/msg/Quaternion", q)
        return m("geometry_msgs/msg/Pose", position=point, orientation=quat)

    zero = vec("geometry_msgs/msg/Vector3", [0, 0, 0])
    twist = m(
        "geometry_msgs/msg/TwistWithCovariance",
        twist=m("geometry_msgs/msg/Twist", linear=zero, angular=zero),
        covariance=np.zeros(36),
    )
    with Writer(path) as w:
        tags = {
            c: w.add_connection(
                f"/{c}/tags",
                TAGS_ROS1,
                msgdef=APRILTAG_ARRAY_STAMPED_ROS1,
                md5sum=APRILTAG_ARRAY_STAMPED_MD5,
            )
            for c in scene.cameras
        }
        odom = w.add_connection("/block/odom", "nav_msgs/msg/Odometry", typestore=ts)
        for f, stamp in sorted(scene.stamps.items()):
            ns = T0 * 10**9 + round(stamp * 1e9)
            for c, conn in tags.items():
                found = [
                    apriltag_msg(m, o.tag_id, from_opencv(o.corners_px, "apriltag"))
                    for o in scene.observations.get(f, [])
                    if o.camera == c and o.corners_px is not None
                ]
                msg = m(TAGS_ROS1, header=header(ns, c), apriltags=found)
                w.write(conn, ns, ts.serialize_ros1(msg, TAGS_ROS1))
            pc = m(
                "geometry_msgs/msg/PoseWithCovariance",
                pose=pose(scene.T_odom_child[f]),
                covariance=np.zeros(36),
            )
            msg = m(
                "nav_msgs/msg/Odometry",
                header=header(ns, "odom"),
                child_frame_id="block_odom",
                pose=pc,
                twist=twist,
            )
            w.write(odom, ns, ts.serialize_ros1(msg, "nav_msgs/msg/Odometry"))


def test_a_tagslam_setup_with_a_bodys_odom_topic_runs_honoured(tmp_path: Path) -> None:
    """The block's run (40 frames, every 4th seen only by the far camera) as a TagSLAM setup:
    its odom_topic is honoured (no finding), bodies.moving carries it, and the run's track
    places the far frames within a few mm, as the body graph alone does (test above): measured
    far frames 64.6 -> 1.46 mm RMS, all 32.3 -> 0.99, the same setup without its odom_topic
    against with it."""
    far = frozenset(range(2, 40, 4))
    scene = object_scene(40, 0.5, seed=0, odometry=ODO, far_frames=far)
    src = _write_setup(tmp_path / "setup", scene, odometry=True)
    setup = read_tagslam_setup(src, allow_unsupported=False)
    assert setup.findings == ()
    (entry,) = setup.config["bodies"]["moving"]
    assert entry["odometry_topic"] == "/block/odom"
    assert (entry["odom_sigma_rot"], entry["odom_sigma_trans"]) == ODO
    assert load_config("default", extra=setup.config).bodies.moving[0].has_odometry()
    out = tmp_path / "out"
    assert main(["-q", "optimize", str(src), "--out", str(out), "--no-progress", "--no-plots"]) == 0
    stamps, T = read_tum(out / "bodies" / "block.tum")
    frame_of = {round(T0 + s, 3): f for f, s in scene.stamps.items()}
    err = {
        frame_of[round(float(t), 3)]: 1000 * float(np.linalg.norm(P[:3, 3] - truth[:3, 3]))
        for t, P in zip(stamps, T, strict=True)
        for truth in [scene.T_world_body[frame_of[round(float(t), 3)]]]
    }
    assert set(err) == set(range(40))
    assert _rms([err[f] for f in far]) < 5.0 and _rms(list(err.values())) < 5.0


# TagSLAM's adaptive noise: bounds (m/s^2, rad/s^2) of 1 mm to 1 cm and 2 to 20 mrad a step at
# 10 Hz, about the block's departures from constant velocity over 40 frames (2-18 mm, 5-84 mrad)
ADAPTIVE = {
    "odom_acceleration_noise_min": 0.1,
    "odom_acceleration_noise_max": 1.0,
    "odom_angular_acceleration_noise_min": 0.2,
    "odom_angular_acceleration_noise_max": 2.0,
}


def _adaptive_setup(root: Path, scene: ObjectScene) -> Path:
    """The block's TagSLAM setup with its odom_topic but no fixed noises, ADAPTIVE's bounds."""
    src = _write_setup(root, scene, odometry=True)
    doc = yaml.safe_load((src / "tagslam.yaml").read_text())
    block = doc["bodies"][1]["block"]
    for k in ("odom_rotation_noise", "odom_translation_noise"):
        del block[k]
    block |= ADAPTIVE
    (src / "tagslam.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return src


def test_a_bodys_adaptive_step_sigmas_are_the_rigs(tmp_path: Path) -> None:
    """A TagSLAM body's odom_topic without fixed noises: TagSLAM's adaptive noise, read with
    the rig's bounds (adaptive_odometry) and each step's sigmas the rig's OdometryNoise gives
    for the same odometry in the same order (the body graph's odometry_step)."""
    scene = object_scene(40, 0.5, seed=0, odometry=ODO)
    src = _adaptive_setup(tmp_path / "setup", scene)
    setup = read_tagslam_setup(src, allow_unsupported=False)
    assert setup.findings == ()
    (entry,) = setup.config["bodies"]["moving"]
    assert entry["odom_adaptive"] is True and "odom_sigma_rot" not in entry
    cfg = load_config("default", extra=setup.config)
    rig = OdometryConfig(**{"planar": False, **adaptive_odometry(ADAPTIVE, "rig", src)})
    assert rig == body_odometry_config(cfg.bodies.moving[0])
    T = scene.T_odom_body()
    bg = BodyGraph(cfg, {}, {}, odometry={"block": T}, stamps=scene.stamps)
    noise = OdometryNoise(rig)  # the rig's, as graph.py calls it frame after frame
    ratios = []
    for a, b in zip(range(39), range(1, 40), strict=True):
        step = bg.odometry_step(0, a, b)
        assert step is not None
        C = covariance_of(noise(inv_T(T[a]) @ T[b], scene.stamps[a], scene.stamps[b]))
        assert np.allclose([step[1] ** 2, step[2] ** 2], [C[0, 0], C[3, 3]], rtol=1e-12)
        ratios.append(step[2] / 1e-3)  # against the floor, 0.1 m/s^2 x (0.1 s)^2
    assert 1.0 < min(ratios) < 9.0 and max(ratios) == pytest.approx(10.0)  # some at the ceiling
    # a chain of steps: their variances summed, as the frames between tie them
    three = bg.odometry_step(0, 4, 7)
    assert three is not None
    singles = [bg.odometry_step(0, a, a + 1) for a in (4, 5, 6)]
    assert np.isclose(three[2] ** 2, sum(s[2] ** 2 for s in singles if s is not None))


def test_a_tagslam_setup_with_a_bodys_adaptive_odometry_runs(tmp_path: Path) -> None:
    """The adaptive setup runs (every 4th of 40 frames seen only by the far camera, frames
    20-25 and 36-39 by none): its track has every frame, the far and unseen ones within a few
    mm (measured: far 2.15, unseen 1.74, all 1.62 mm RMS), and its export's body topic has a
    message per frame."""
    from rosbags.highlevel import AnyReader

    far = frozenset(range(2, 40, 4)) - UNSEEN
    scene = object_scene(40, 0.5, seed=0, odometry=ODO, far_frames=far, unseen_frames=UNSEEN)
    src = _adaptive_setup(tmp_path / "setup", scene)
    out = tmp_path / "out"
    assert main(["-q", "optimize", str(src), "--out", str(out), "--no-progress", "--no-plots"]) == 0
    err = _tum_errors_mm(out / "bodies" / "block.tum", scene)
    assert set(err) == set(range(40))
    assert _rms([err[f] for f in far]) < 5.0 and _rms([err[f] for f in UNSEEN]) < 8.0
    assert _rms(list(err.values())) < 5.0
    bag = tmp_path / "export.bag"
    assert main(["-q", "export", str(out), "--format", "ros1", "--out", str(bag)]) == 0
    with AnyReader([bag]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts["/tagslam/odom/body_block"] == 40


UNSEEN = frozenset(range(20, 26)) | frozenset(range(36, 40))


def _tum_errors_mm(path: Path, scene: ObjectScene) -> dict[int, float]:
    stamps, T = read_tum(path)
    frame_of = {round(T0 + s, 3): f for f, s in scene.stamps.items()}
    out = {}
    for t, P in zip(stamps, T, strict=True):
        f = frame_of[round(float(t), 3)]
        out[f] = 1000 * float(np.linalg.norm(P[:3, 3] - scene.T_world_body[f][:3, 3]))
    return out


@pytest.mark.parametrize("amnesia", [False, True])
def test_a_body_with_odometry_has_a_pose_where_no_camera_sees_it(amnesia: bool) -> None:
    """Frames 20-25 and 36-39 of 40 seen by no camera: with odometry the body graph gives them
    poses (without amnesia variables tied by the odometry's steps, with amnesia the odometry
    from the last solved frame, no look-ahead), within a few mm (measured 1.92 mm RMS, amnesia
    3.53 from the last, 2.41 from the nearest; the
    frames seen 0.89 mm, amnesia 1.81, against 1.45 and 29.4 without odometry); without
    odometry no pose there."""
    scene = object_scene(40, 0.5, seed=0, odometry=ODO, unseen_frames=UNSEEN)
    without = _errors_mm(scene, amnesia, odometry=False)
    with_odo = _errors_mm(scene, amnesia, odometry=True)
    assert set(without) == set(range(40)) - UNSEEN and set(with_odo) == set(range(40))
    assert _rms([with_odo[f] for f in UNSEEN]) < 5.0
