"""ROS bag reading: bags written here with rosbags' writers in every storage, then TagSLAM's bags.

Each synthetic bag holds the same content (images of several encodings, a PNG and a corrupt
compressed image, camera info, odometry, tf and tf_static, a PoseWithCovarianceStamped, an
Imu nobody reads, and tag detections); every reader must return exactly what was written.
Header stamps differ from the record times by a quarter second, so a reader that used the
record time would fail.
"""

from __future__ import annotations

import logging
import shutil
import sqlite3
from collections import Counter
from collections.abc import Generator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from conftest import shared_data
from tagslam.core.errors import SequenceError
from tagslam.core.geometry import T_from_pos_quat
from tagslam.io.bags import (
    ROLES,
    format_bag_info,
    inspect_bag,
    is_bag,
    iter_images,
    read_camera_infos,
    read_odometry,
    read_pose_track,
    read_static_transforms,
    read_tag_detections,
    read_transforms,
)

# The definition TagSLAM's ROS1 bags carry for their detections (from
# ../shared/data/tagslam_test/test_1/tag_detections.bag, comments trimmed).
APRILTAG_ARRAY_STAMPED_ROS1 = """\
# ApriltagArrayStamped
std_msgs/Header header
Apriltag[] apriltags

================================================================================
MSG: std_msgs/Header
uint32 seq
time stamp
string frame_id

================================================================================
MSG: apriltag_msgs/Apriltag
# Apriltag
# This message contains an Apriltag Detection
int32 id                       # Id of the apriltag in its tag family, eg. 0
string family                  # Tag family, eg. tf36h11
int32 hamming                  # Hamming distance
int32 border                   # Black border
int32 bits                     # Bits, tf36h11 has 6 bits
geometry_msgs/Point center     # Center of this apriltag
geometry_msgs/Point[4] corners # Corners of this apriltag

================================================================================
MSG: geometry_msgs/Point
# This contains the position of a point in free space
float64 x
float64 y
float64 z
"""
APRILTAG_ARRAY_STAMPED_MD5 = "179c9ccf1becf89d2541dd94fbd5accd"

# ROS2 apriltag_ros (christianrauch/apriltag_msgs 2.x).
APRILTAG_ROS2 = {
    "apriltag_msgs/msg/Point": "float64 x\nfloat64 y\n",
    "apriltag_msgs/msg/AprilTagDetection": (
        "string family\nint32 id\nint32 hamming\nfloat32 goodness\nfloat32 decision_margin\n"
        "Point centre\nPoint[4] corners\nfloat64[9] homography\n"
    ),
    "apriltag_msgs/msg/AprilTagDetectionArray": (
        "std_msgs/Header header\nAprilTagDetection[] detections\n"
    ),
}

TF_MESSAGE = "geometry_msgs/TransformStamped[] transforms\n"
TAGS_ROS1 = "apriltag_msgs/msg/ApriltagArrayStamped"
TAGS_ROS2 = "apriltag_msgs/msg/AprilTagDetectionArray"
RECORD_DELAY_NS = 250_000_000  # record time = header stamp + 0.25 s


def apriltag_msg(m: Any, tag_id: int, corners: np.ndarray, family: str = "") -> Any:
    """An ROS1 ``apriltag_msgs/msg/Apriltag`` of ``corners`` (4x2, in the message's order;
    ``m``: the typestore's message constructor, ``m(name, **fields)``)."""
    pt = lambda x, y: m("geometry_msgs/msg/Point", x=float(x), y=float(y), z=0.0)  # noqa: E731
    return m(
        "apriltag_msgs/msg/Apriltag",
        id=tag_id,
        family=family,
        hamming=0,
        border=1,
        bits=6,
        center=pt(*np.asarray(corners).mean(axis=0)),
        corners=[pt(x, y) for x, y in corners],
    )


def stamp_of(i: int) -> tuple[int, int]:
    return 1_600_000_000 + i, 123_456_789 + 1000 * i


def stamp_s(i: int) -> float:
    sec, nsec = stamp_of(i)
    return sec + nsec * 1e-9


def record_ns(i: int) -> int:
    sec, nsec = stamp_of(i)
    return sec * 1_000_000_000 + nsec + RECORD_DELAY_NS


# --- what the bags hold ---------------------------------------------------------------------------


@dataclass
class Truth:
    images: list[tuple[float, str, np.ndarray | None]] = field(default_factory=list)
    compressed: list[tuple[float, np.ndarray | None]] = field(default_factory=list)
    K: np.ndarray = field(default_factory=lambda: np.eye(3))
    D: list[float] = field(default_factory=list)
    odom: list[tuple[float, np.ndarray]] = field(default_factory=list)
    amcl: list[tuple[float, np.ndarray]] = field(default_factory=list)
    tf: list[tuple[float, str, str, np.ndarray]] = field(default_factory=list)
    tf_static: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)
    tags: list[tuple[float, list[tuple[int, np.ndarray]]]] = field(default_factory=list)


class Content:
    """Builds the messages for one ROS version's typestore and records what they mean."""

    def __init__(self, ros1: bool) -> None:
        self.ros1 = ros1
        if ros1:
            self.ts = get_typestore(Stores.ROS1_NOETIC)
            self.ts.register(get_types_from_msg(APRILTAG_ARRAY_STAMPED_ROS1, TAGS_ROS1))
            # Noetic's store lacks the tf messages; both carry one field.
            for name in ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage"):
                self.ts.register(get_types_from_msg(TF_MESSAGE, name))
        else:
            self.ts = get_typestore(Stores.ROS2_HUMBLE)
            typs: dict[str, Any] = {}
            for name, text in APRILTAG_ROS2.items():
                typs.update(get_types_from_msg(text, name))
            self.ts.register(typs)
        self.rng = np.random.default_rng(7)
        self.truth = Truth()
        self.messages: list[tuple[str, str, int, Any]] = []  # topic, type, record ns, msg

    def m(self, name: str, **fields: Any) -> Any:
        return self.ts.types[name](**fields)

    def header(self, i: int, frame: str) -> Any:
        sec, nsec = stamp_of(i)
        t = self.m("builtin_interfaces/msg/Time", sec=sec, nanosec=nsec)
        if self.ros1:
            return self.m("std_msgs/msg/Header", seq=i, stamp=t, frame_id=frame)
        return self.m("std_msgs/msg/Header", stamp=t, frame_id=frame)

    def add(self, topic: str, msgtype: str, i: int, msg: Any) -> None:
        self.messages.append((topic, msgtype, record_ns(i), msg))

    def random_pose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = self.rng.normal(size=3)
        q = self.rng.normal(size=4)
        q /= np.linalg.norm(q)
        return p, q, T_from_pos_quat(p, q)

    def pose_msg(self, p: np.ndarray, q: np.ndarray) -> Any:
        return self.m(
            "geometry_msgs/msg/Pose",
            position=self.m("geometry_msgs/msg/Point", x=p[0], y=p[1], z=p[2]),
            orientation=self.m("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]),
        )

    def pose_cov(self, p: np.ndarray, q: np.ndarray) -> Any:
        return self.m(
            "geometry_msgs/msg/PoseWithCovariance",
            pose=self.pose_msg(p, q),
            covariance=np.arange(36, dtype=np.float64),
        )

    def transform(self, i: int, parent: str, child: str, p: np.ndarray, q: np.ndarray) -> Any:
        return self.m(
            "geometry_msgs/msg/TransformStamped",
            header=self.header(i, parent),
            child_frame_id=child,
            transform=self.m(
                "geometry_msgs/msg/Transform",
                translation=self.m("geometry_msgs/msg/Vector3", x=p[0], y=p[1], z=p[2]),
                rotation=self.m("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]),
            ),
        )

    def image(self, i: int, enc: str, h: int, w: int, step: int, data: np.ndarray) -> Any:
        return self.m(
            "sensor_msgs/msg/Image",
            header=self.header(i, "cam0_optical"),
            height=h,
            width=w,
            encoding=enc,
            is_bigendian=0,
            step=step,
            data=np.ascontiguousarray(data, dtype=np.uint8).reshape(-1),
        )

    def build(self) -> Content:
        rng, tr = self.rng, self.truth
        # Images: mono8 with row padding, rgb8, mono16 holding 12 bits, a Bayer mosaic, and an
        # encoding we do not read.
        mono = rng.integers(0, 256, size=(4, 6), dtype=np.uint8)
        padded = np.full((4, 8), 255, np.uint8)
        padded[:, :6] = mono
        self.add(
            "/cam/image_raw", "sensor_msgs/msg/Image", 0, self.image(0, "mono8", 4, 6, 8, padded)
        )
        tr.images.append((stamp_s(0), "cam0_optical", mono))
        rgb = rng.integers(0, 256, size=(4, 6, 3), dtype=np.uint8)
        self.add("/cam/image_raw", "sensor_msgs/msg/Image", 1, self.image(1, "rgb8", 4, 6, 18, rgb))
        tr.images.append((stamp_s(1), "cam0_optical", cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)))
        m16 = rng.integers(0, 4096, size=(4, 6)).astype("<u2")
        m16[0, 0] = 4095
        self.add(
            "/cam/image_raw",
            "sensor_msgs/msg/Image",
            2,
            self.image(2, "mono16", 4, 6, 12, m16.view(np.uint8)),
        )
        tr.images.append((stamp_s(2), "cam0_optical", (m16 >> 4).astype(np.uint8)))
        bayer = np.zeros((8, 8), np.uint8)  # RGGB mosaic of a uniform (R, G, B) = (200, 100, 50)
        bayer[0::2, 0::2], bayer[1::2, 1::2] = 200, 50
        bayer[0::2, 1::2] = bayer[1::2, 0::2] = 100
        self.add(
            "/cam/image_raw",
            "sensor_msgs/msg/Image",
            3,
            self.image(3, "bayer_rggb8", 8, 8, 8, bayer),
        )
        tr.images.append((stamp_s(3), "cam0_optical", None))  # checked by value below
        self.add(
            "/cam/image_raw",
            "sensor_msgs/msg/Image",
            4,
            self.image(4, "32FC1", 2, 2, 8, np.zeros(16, np.uint8)),
        )
        tr.images.append((stamp_s(4), "cam0_optical", None))

        # Compressed: a real PNG (lossless, so exact) and a payload that is not an image.
        grey = rng.integers(0, 256, size=(16, 16), dtype=np.uint8)
        ok, png = cv2.imencode(".png", grey)
        assert ok
        for i, (fmt, payload) in enumerate(
            [("png", png.reshape(-1)), ("jpeg", np.frombuffer(b"\xff\xd8garbage", np.uint8))]
        ):
            msg = self.m(
                "sensor_msgs/msg/CompressedImage",
                header=self.header(10 + i, "cam0"),
                format=fmt,
                data=np.array(payload, dtype=np.uint8),
            )
            self.add("/cam/image_raw/compressed", "sensor_msgs/msg/CompressedImage", 10 + i, msg)
        tr.compressed = [(stamp_s(10), grey), (stamp_s(11), None)]

        # Camera info: the same contents twice.
        tr.K = np.array([[400.0, 0, 320.5], [0, 401.0, 240.25], [0, 0, 1]])
        tr.D = [-0.1, 0.01, 0.001, -0.002, 0.0]
        P = np.hstack([tr.K, np.zeros((3, 1))])
        for i in (20, 21):
            names = ("D", "K", "R", "P") if self.ros1 else ("d", "k", "r", "p")
            roi = self.m(
                "sensor_msgs/msg/RegionOfInterest",
                x_offset=0,
                y_offset=0,
                height=0,
                width=0,
                do_rectify=False,
            )
            kw = dict(
                zip(names, [np.array(tr.D), tr.K.reshape(-1), np.eye(3).reshape(-1), P.reshape(-1)])
            )
            msg = self.m(
                "sensor_msgs/msg/CameraInfo",
                header=self.header(i, "cam0"),
                height=480,
                width=640,
                distortion_model="plumb_bob",
                binning_x=0,
                binning_y=0,
                roi=roi,
                **kw,
            )
            self.add("/cam/camera_info", "sensor_msgs/msg/CameraInfo", i, msg)

        # Odometry: three poses, then one repeating the last stamp (dropped).
        twist = self.m(
            "geometry_msgs/msg/TwistWithCovariance",
            twist=self.m(
                "geometry_msgs/msg/Twist",
                linear=self.m("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0),
                angular=self.m("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0),
            ),
            covariance=np.zeros(36),
        )
        for k, i in enumerate((30, 31, 32, 32)):
            p, q, T = self.random_pose()
            msg = self.m(
                "nav_msgs/msg/Odometry",
                header=self.header(i, "odom"),
                child_frame_id="base_link",
                pose=self.pose_cov(p, q),
                twist=twist,
            )
            self.add("/odom", "nav_msgs/msg/Odometry", i, msg)
            if k < 3:
                tr.odom.append((stamp_s(i), T))

        # AMCL-style pose track.
        for i in (40, 41):
            p, q, T = self.random_pose()
            msg = self.m(
                "geometry_msgs/msg/PoseWithCovarianceStamped",
                header=self.header(i, "map"),
                pose=self.pose_cov(p, q),
            )
            self.add("/amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped", i, msg)
            tr.amcl.append((stamp_s(i), T))

        # tf (a ROS1-style leading slash on one frame) and tf_static (the second message
        # replaces one of the first's transforms).
        tfs = []
        for i, parent, child in ((50, "/map", "odom"), (50, "odom", "base_link")):
            p, q, T = self.random_pose()
            tfs.append(self.transform(i, parent, child, p, q))
            tr.tf.append((stamp_s(i), parent.lstrip("/"), child, T))
        # ROS1 bags: /tf as TagSLAM records it (tf/tfMessage), /tf_static as tf2 does.
        tf_type = "tf/msg/tfMessage" if self.ros1 else "tf2_msgs/msg/TFMessage"
        self.add("/tf", tf_type, 50, self.m(tf_type, transforms=tfs))
        for i, pairs in (
            (60, (("base_link", "cam0"), ("base_link", "imu"))),
            (61, (("base_link", "cam0"),)),
        ):
            tfs = []
            for parent, child in pairs:
                p, q, T = self.random_pose()
                tfs.append(self.transform(i, parent, child, p, q))
                tr.tf_static[(parent, child)] = T
            self.add(
                "/tf_static",
                "tf2_msgs/msg/TFMessage",
                i,
                self.m("tf2_msgs/msg/TFMessage", transforms=tfs),
            )

        # An Imu: a topic tagslam ignores (and the wrong type for every reader).
        v3 = self.m("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=9.81)
        imu = self.m(
            "sensor_msgs/msg/Imu",
            header=self.header(70, "imu"),
            orientation=self.m("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.zeros(9),
            angular_velocity=v3,
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=v3,
            linear_acceleration_covariance=np.zeros(9),
        )
        self.add("/imu", "sensor_msgs/msg/Imu", 70, imu)

        # Tag detections: TagSLAM's ROS1 type, or apriltag_ros' ROS2 type.
        for i, ids in ((80, [3, 7]), (81, []), (82, [7])):
            dets = [(tid, rng.uniform(0, 640, size=(4, 2))) for tid in ids]
            tr.tags.append((stamp_s(i), dets))
            self.add("/tags", TAGS_ROS1 if self.ros1 else TAGS_ROS2, i, self.tag_msg(i, dets))
        return self

    def tag_msg(self, i: int, dets: list[tuple[int, np.ndarray]]) -> Any:
        if self.ros1:
            tags = [apriltag_msg(self.m, tid, c, "tag36h11") for tid, c in dets]
            return self.m(TAGS_ROS1, header=self.header(i, "cam0"), apriltags=tags)
        pt = lambda x, y: self.m("apriltag_msgs/msg/Point", x=x, y=y)  # noqa: E731
        tags = [
            self.m(
                "apriltag_msgs/msg/AprilTagDetection",
                family="36h11",
                id=tid,
                hamming=0,
                goodness=0.0,
                decision_margin=50.0,
                centre=pt(*c.mean(axis=0)),
                corners=[pt(x, y) for x, y in c],
                homography=np.zeros(9),
            )
            for tid, c in dets
        ]
        return self.m(TAGS_ROS2, header=self.header(i, "cam0"), detections=tags)


def write_ros1(
    path: Path, content: Content, custom_msgdefs: dict[str, tuple[str, str]] | None = None
) -> Path:
    """A ROS1 bag; ``custom_msgdefs``: {type: (definition text, md5)} written verbatim."""
    custom_msgdefs = custom_msgdefs or {}
    with Writer1(path) as w:
        conns: dict[str, Any] = {}
        for topic, msgtype, t_ns, msg in sorted(content.messages, key=lambda x: x[2]):
            if topic not in conns:
                if msgtype in custom_msgdefs:
                    msgdef, md5 = custom_msgdefs[msgtype]
                    conns[topic] = w.add_connection(topic, msgtype, msgdef=msgdef, md5sum=md5)
                else:
                    conns[topic] = w.add_connection(topic, msgtype, typestore=content.ts)
            w.write(conns[topic], t_ns, content.ts.serialize_ros1(msg, msgtype))
    return path


def write_ros2(path: Path, content: Content, plugin: StoragePlugin) -> Path:
    with Writer2(path, version=9, storage_plugin=plugin) as w:
        conns: dict[str, Any] = {}
        for topic, msgtype, t_ns, msg in sorted(content.messages, key=lambda x: x[2]):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=content.ts)
            w.write(conns[topic], t_ns, content.ts.serialize_cdr(msg, msgtype))
    return path


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, Truth]]:
    root = tmp_path_factory.mktemp("bags")
    ros1 = Content(ros1=True).build()
    ros2 = Content(ros1=False).build()
    out: dict[str, tuple[Path, Truth]] = {}
    out["ros1"] = (
        write_ros1(
            root / "synthetic.bag",
            ros1,
            {TAGS_ROS1: (APRILTAG_ARRAY_STAMPED_ROS1, APRILTAG_ARRAY_STAMPED_MD5)},
        ),
        ros1.truth,
    )
    out["ros2-sqlite3"] = (write_ros2(root / "sqlite_bag", ros2, StoragePlugin.SQLITE3), ros2.truth)
    out["ros2-mcap"] = (write_ros2(root / "mcap_bag", ros2, StoragePlugin.MCAP), ros2.truth)
    # rosbags 0.11 writes MCAP only inside a ROS2 bag folder; its file stands alone as well.
    standalone = root / "standalone.mcap"
    shutil.copy(next((root / "mcap_bag").glob("*.mcap")), standalone)
    out["mcap"] = (standalone, ros2.truth)
    # A folder holding only the storage file (metadata.yaml lost).
    bare = root / "bare_folder"
    bare.mkdir()
    shutil.copy(next((root / "sqlite_bag").glob("*.db3")), bare / "recording_0.db3")
    out["bare-db3"] = (bare, ros2.truth)
    return out


STORAGES = ["ros1", "ros2-sqlite3", "ros2-mcap", "mcap"]
ALL_STORAGES = [*STORAGES, "bare-db3"]  # the storage file without metadata.yaml
EXPECTED_STORAGE = {"bare-db3": "ros2-sqlite3"}


# --- readers return what was written --------------------------------------------------------------


@pytest.mark.parametrize("kind", ALL_STORAGES)
def test_inspect_lists_roles_and_counts(bags: dict, kind: str) -> None:
    path, _ = bags[kind]
    assert is_bag(path)
    info = inspect_bag(path)
    assert info.storage == EXPECTED_STORAGE.get(kind, kind)
    counts = {t.topic: (t.count, t.role) for t in info.topics}
    assert counts == {
        "/cam/image_raw": (5, "image"),
        "/cam/image_raw/compressed": (2, "compressed_image"),
        "/cam/camera_info": (2, "camera_info"),
        "/odom": (4, "odometry"),
        "/amcl_pose": (2, "pose"),
        "/tf": (1, "tf"),
        "/tf_static": (2, "tf_static"),
        "/imu": (1, None),
        "/tags": (3, "tag_detections"),
    }
    # Record times: the first message is the mono8 image, the last the third detection.
    assert info.start == pytest.approx(record_ns(0) * 1e-9, abs=1e-6)
    assert info.end == pytest.approx(record_ns(82) * 1e-9, abs=1e-6)
    assert [t.topic for t in info.by_role("tag_detections")] == ["/tags"]
    text = format_bag_info(info)
    assert "sensor_msgs/msg/Imu" in text and "rate Hz" in text
    assert "usable as tag detections: /tags (3)" in text
    used = [ln for ln in text.splitlines() if ln.startswith("usable as")]
    assert len(used) == 8 and not any("/imu" in ln for ln in used)
    with pytest.raises(ValueError):
        info.by_role("lidar")
    assert set(ROLES) >= {t.role for t in info.topics if t.role}


@pytest.mark.parametrize("kind", STORAGES)
def test_images(bags: dict, kind: str) -> None:
    path, truth = bags[kind]
    got = list(iter_images(path, "/cam/image_raw"))
    assert [g[0] for g in got] == [t[0] for t in truth.images]
    assert all(g[1] == "cam0_optical" for g in got)
    for (_, _, img, reason), (_, _, want) in zip(got[:3], truth.images[:3]):
        assert img is not None
        assert reason is None and img.dtype == np.uint8
        np.testing.assert_array_equal(img, want)
    _, _, bayer, reason = got[3]
    assert bayer is not None
    assert reason is None and bayer.shape == (8, 8)
    # Luma of (200, 100, 50) is 124.2; the R/B-swapped pattern would give 96.5.
    assert np.all(np.abs(bayer[2:6, 2:6].astype(float) - 124.2) <= 2)
    _, _, img, reason = got[4]
    assert reason is not None
    assert img is None and "32FC1" in reason

    comp = list(iter_images(path, "/cam/image_raw/compressed"))
    assert [c[0] for c in comp] == [t[0] for t in truth.compressed]
    np.testing.assert_array_equal(comp[0][2], truth.compressed[0][1])
    assert comp[0][3] is None
    assert comp[1][3] is not None
    assert comp[1][2] is None and "jpeg" in comp[1][3] and "decode" in comp[1][3]


@pytest.mark.parametrize("kind", STORAGES)
def test_camera_info(bags: dict, kind: str) -> None:
    path, truth = bags[kind]
    (info,) = read_camera_infos(path, "/cam/camera_info")
    assert (info["width"], info["height"], info["distortion_model"]) == (640, 480, "plumb_bob")
    np.testing.assert_array_equal(info["K"], truth.K)
    assert info["D"] == truth.D
    assert info["frame_id"] == "cam0" and info["count"] == 2
    assert info["stamp"] == stamp_s(20)


@pytest.mark.parametrize("kind", STORAGES)
def test_odometry_pose_and_tf(bags: dict, kind: str, caplog: pytest.LogCaptureFixture) -> None:
    path, truth = bags[kind]
    with caplog.at_level(logging.WARNING, logger="tagslam.io.bags"):
        stamps, T, frame, child = read_odometry(path, "/odom")
    assert (frame, child) == ("odom", "base_link")
    np.testing.assert_array_equal(stamps, [s for s, _ in truth.odom])
    np.testing.assert_allclose(T, np.stack([t for _, t in truth.odom]), atol=1e-12)
    assert any("repeating a stamp" in r.getMessage() for r in caplog.records)

    stamps, T, frame = read_pose_track(path, "/amcl_pose")
    assert frame == "map"
    np.testing.assert_array_equal(stamps, [s for s, _ in truth.amcl])
    np.testing.assert_allclose(T, np.stack([t for _, t in truth.amcl]), atol=1e-12)
    # Odometry is a pose track too.
    assert len(read_pose_track(path, "/odom")[0]) == 3

    tfs = list(read_transforms(path))
    assert [(s, p, c) for s, p, c, _ in tfs] == [(s, p, c) for s, p, c, _ in truth.tf]
    for (_, _, _, got), (_, _, _, want) in zip(tfs, truth.tf):
        np.testing.assert_allclose(got, want, atol=1e-12)

    static = read_static_transforms(path)
    assert static.keys() == truth.tf_static.keys()
    for key, want in truth.tf_static.items():
        np.testing.assert_allclose(static[key], want, atol=1e-12)


@pytest.mark.parametrize("kind", ALL_STORAGES)
def test_tag_detections(bags: dict, kind: str) -> None:
    path, truth = bags[kind]
    got = list(read_tag_detections(path, "/tags"))
    assert [(s, f) for s, f, _ in got] == [(s, "cam0") for s, _ in truth.tags]
    for (_, _, dets), (_, want) in zip(got, truth.tags):
        assert [d[0] for d in dets] == [w[0] for w in want]
        for (_, c), (_, wc) in zip(dets, want):
            assert c.shape == (4, 2) and c.dtype == np.float64
            np.testing.assert_array_equal(c, wc)


def test_reading_is_lazy(bags: dict) -> None:
    path, truth = bags["ros1"]
    it = read_tag_detections(path, "/tags")
    assert next(it)[0] == truth.tags[0][0]
    assert isinstance(it, Generator)
    it.close()  # closes the bag without reading on


def test_detection_with_three_corners_is_skipped_and_reported_once(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    # TagSLAM's definition fixes 4 corners; a variant with an unbounded array can carry 3.
    variant = APRILTAG_ARRAY_STAMPED_ROS1.replace("Point[4] corners", "Point[] corners")
    content = Content(ros1=True)
    content.ts = get_typestore(Stores.ROS1_NOETIC)  # without the standard definition
    content.ts.register(get_types_from_msg(variant, TAGS_ROS1))
    corners4 = np.arange(8, dtype=float).reshape(4, 2)
    corners3 = np.arange(6, dtype=float).reshape(3, 2)
    messages = ((1, [(1, corners4), (2, corners3)]), (2, [(2, corners3)]), (3, [(1, corners4)]))
    for i, dets in messages:
        content.add("/tags", TAGS_ROS1, i, content.tag_msg(i, dets))
    path = write_ros1(tmp_path / "variant.bag", content)
    with caplog.at_level(logging.WARNING, logger="tagslam.io.bags"):
        got = list(read_tag_detections(path, "/tags"))
    assert [[d[0] for d in dets] for _, _, dets in got] == [[1], [], [1]]
    np.testing.assert_array_equal(got[0][2][0][1], corners4)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1
    assert "skipped 2 detections" in warnings[0] and f"{stamp_s(1):.9f}" in warnings[0]
    assert "'/tags'" in warnings[0] and str(path) in warnings[0]


def test_image_encodings() -> None:
    from types import SimpleNamespace

    from tagslam.io.bags import _grey_from_image

    rng = np.random.default_rng(11)
    h, w = 3, 4

    def msg(enc: str, data: np.ndarray, step: int, big: int = 0) -> SimpleNamespace:
        return SimpleNamespace(
            encoding=enc,
            height=h,
            width=w,
            step=step,
            is_bigendian=big,
            data=np.ascontiguousarray(data).view(np.uint8).reshape(-1),
        )

    c3 = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    c4 = rng.integers(0, 256, size=(h, w, 4), dtype=np.uint8)
    for enc, data, want in [
        ("bgr8", c3, cv2.cvtColor(c3, cv2.COLOR_BGR2GRAY)),
        ("8UC3", c3, cv2.cvtColor(c3, cv2.COLOR_BGR2GRAY)),
        ("bgra8", c4, cv2.cvtColor(c4, cv2.COLOR_BGRA2GRAY)),
        ("rgba8", c4, cv2.cvtColor(c4, cv2.COLOR_RGBA2GRAY)),
    ]:
        img, reason = _grey_from_image(msg(enc, data, w * data.shape[2]))
        assert reason is None, enc
        np.testing.assert_array_equal(img, want, err_msg=enc)
    # 4:2:2: UYVY (ROS "yuv422") carries luma in the odd bytes, YUYV in the even ones.
    luma = rng.integers(0, 256, size=(h, w), dtype=np.uint8)
    chroma = np.full((h, w), 128, np.uint8)
    uyvy = np.stack([chroma, luma], axis=2)
    yuyv = np.stack([luma, chroma], axis=2)
    for enc, data in (("yuv422", uyvy), ("uyvy", uyvy), ("yuyv", yuyv)):
        img, reason = _grey_from_image(msg(enc, data, 2 * w))
        np.testing.assert_array_equal(img, luma, err_msg=enc)
    # Big-endian 16 bit spanning the full range: shifted by 8.
    v = rng.integers(0, 65536, size=(h, w)).astype(">u2")
    v[0, 0] = 65535
    img, _ = _grey_from_image(msg("mono16", v, 2 * w, big=1))
    np.testing.assert_array_equal(img, (v.astype(np.uint16) >> 8).astype(np.uint8))
    img, reason = _grey_from_image(msg("mono8", np.zeros(5, np.uint8), w))
    assert reason is not None
    assert img is None and "too few" in reason


def test_odometry_out_of_order_and_zero_quaternion(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    content = Content(ros1=True)
    content.ts.register(get_types_from_msg(TF_MESSAGE, "tf2_msgs/msg/TFMessage"))
    p = np.array([1.0, 2.0, 3.0])
    twist = content.m(
        "geometry_msgs/msg/TwistWithCovariance",
        twist=content.m(
            "geometry_msgs/msg/Twist",
            linear=content.m("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0),
            angular=content.m("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0),
        ),
        covariance=np.zeros(36),
    )
    # Recorded in the order 3, 1, 2, then one with an all-zero quaternion.
    unit, zero = [0, 0, 0, 1.0], [0, 0, 0, 0.0]
    for k, (i, q) in enumerate(((3, unit), (1, unit), (2, unit), (4, zero))):
        msg = content.m(
            "nav_msgs/msg/Odometry",
            header=content.header(i, "/odom"),
            child_frame_id="/base_link",
            pose=content.pose_cov(p, np.array(q)),
            twist=twist,
        )
        content.messages.append(("/odom", "nav_msgs/msg/Odometry", 10**9 * (10 + k), msg))
    path = write_ros1(tmp_path / "odom.bag", content)
    with caplog.at_level(logging.WARNING, logger="tagslam.io.bags"):
        stamps, T, frame, child = read_odometry(path, "/odom")
    np.testing.assert_array_equal(stamps, [stamp_s(1), stamp_s(2), stamp_s(3)])
    assert (frame, child) == ("odom", "base_link")  # tf2 drops the leading slash
    np.testing.assert_allclose(T[:, :3, 3], np.tile(p, (3, 1)))
    text = " | ".join(r.getMessage() for r in caplog.records)
    assert "sorted" in text and "skipped 1 poses with a zero quaternion" in text


def strip_definitions(bag: Path, keep_prefix: str | None) -> None:
    """Make a ROS2 sqlite3 bag look recorded before Iron: no embedded message definitions."""
    (db,) = bag.glob("*.db3")
    with sqlite3.connect(db) as con:
        if keep_prefix is None:
            con.execute("DELETE FROM message_definitions")
        else:
            con.execute(
                "DELETE FROM message_definitions WHERE topic_type NOT LIKE ?", (keep_prefix + "%",)
            )


def test_ros2_bag_without_definitions_uses_humble(tmp_path: Path, bags: dict) -> None:
    content = Content(ros1=False).build()
    path = write_ros2(tmp_path / "humble", content, StoragePlugin.SQLITE3)
    strip_definitions(path, keep_prefix=None)
    stamps, _T, _, _ = read_odometry(path, "/odom")
    np.testing.assert_array_equal(stamps, [s for s, _ in content.truth.odom])
    assert inspect_bag(path).by_role("tag_detections")[0].topic == "/tags"
    # The custom detection type has no definition anywhere.
    with pytest.raises(SequenceError) as exc:
        list(read_tag_detections(path, "/tags"))
    assert_one_line(exc.value, path, "/tags")
    assert f"unknown message type {TAGS_ROS2}" in str(exc.value)


def test_ros2_bag_with_some_definitions(tmp_path: Path) -> None:
    # The custom type's definition embedded, the standard ones not: AnyReader alone would not
    # consult its default typestore then.
    content = Content(ros1=False).build()
    path = write_ros2(tmp_path / "mixed", content, StoragePlugin.SQLITE3)
    strip_definitions(path, keep_prefix="apriltag_msgs/")
    assert len(list(read_tag_detections(path, "/tags"))) == 3
    assert len(read_camera_infos(path, "/cam/camera_info")) == 1
    assert read_static_transforms(path).keys() == content.truth.tf_static.keys()


def test_bag_without_tf_static_has_no_static_transforms(tmp_path: Path) -> None:
    content = Content(ros1=True).build()
    content.messages = [m for m in content.messages if m[0] != "/tf_static"]
    path = write_ros1(
        tmp_path / "no_static.bag",
        content,
        {TAGS_ROS1: (APRILTAG_ARRAY_STAMPED_ROS1, APRILTAG_ARRAY_STAMPED_MD5)},
    )
    assert read_static_transforms(path) == {}


# --- errors ---------------------------------------------------------------------------------------


def assert_one_line(err: BaseException, path: Path, topic: str | None = None) -> None:
    text = str(err)
    assert isinstance(err, SequenceError)
    assert "\n" not in text and str(path) in text, text
    if topic is not None:
        assert f"'{topic}'" in text, text


def test_not_a_bag(tmp_path: Path) -> None:
    txt = tmp_path / "notes.txt"
    txt.write_text("hello")
    empty = tmp_path / "empty_dir"
    empty.mkdir()
    other_yaml = tmp_path / "seq"
    other_yaml.mkdir()
    (other_yaml / "metadata.yaml").write_text("name: a sequence, not a bag\n")
    for p in (txt, empty, other_yaml, tmp_path / "missing.bag"):
        assert not is_bag(p)
        with pytest.raises(SequenceError) as exc:
            inspect_bag(p)
        assert_one_line(exc.value, p)
        assert "not a ROS1 bag, ROS2 bag folder or MCAP file" in str(exc.value) or (
            "no such file" in str(exc.value)
        )
        with pytest.raises(SequenceError):
            list(read_transforms(p))


def test_corrupt_bags(tmp_path: Path, bags: dict) -> None:
    rng = np.random.default_rng(3)
    junk = rng.integers(0, 256, size=4096, dtype=np.uint8).tobytes()
    cases = []
    for name in ("junk.bag", "junk.mcap"):
        (tmp_path / name).write_bytes(junk)
        cases.append(tmp_path / name)
    good = bags["ros1"][0].read_bytes()
    (tmp_path / "truncated.bag").write_bytes(good[: len(good) // 2])
    cases.append(tmp_path / "truncated.bag")
    good_mcap = bags["mcap"][0].read_bytes()
    (tmp_path / "truncated.mcap").write_bytes(good_mcap[: len(good_mcap) // 2])
    cases.append(tmp_path / "truncated.mcap")
    folder = tmp_path / "bad_meta"
    folder.mkdir()
    (folder / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
    cases.append(folder)
    db_folder = tmp_path / "bad_db"
    db_folder.mkdir()
    (db_folder / "x.db3").write_bytes(junk)
    cases.append(db_folder)
    for p in cases:
        with pytest.raises(SequenceError) as exc:
            info = inspect_bag(p)
            # A file whose index survived may still fail when its messages are read.
            for t in info.topics:
                if t.role == "tag_detections":
                    list(read_tag_detections(p, t.topic))
                elif t.role in ("image", "compressed_image"):
                    list(iter_images(p, t.topic))
                elif t.role == "odometry":
                    read_odometry(p, t.topic)
            raise AssertionError(f"{p} read without error")
        assert_one_line(exc.value, p)


def test_corrupt_message_in_an_intact_bag(tmp_path: Path) -> None:
    content = Content(ros1=False).build()
    path = write_ros2(tmp_path / "cut", content, StoragePlugin.SQLITE3)
    (db,) = path.glob("*.db3")
    with sqlite3.connect(db) as con:
        con.execute(
            "UPDATE messages SET data = substr(data, 1, 10) WHERE topic_id = "
            "(SELECT id FROM topics WHERE name = '/odom')"
        )
    with pytest.raises(SequenceError) as exc:
        read_odometry(path, "/odom")
    assert_one_line(exc.value, path, "/odom")
    assert "cannot decode a nav_msgs/msg/Odometry message" in str(exc.value)
    assert len(list(iter_images(path, "/cam/image_raw"))) == 5  # the other topics still read


@pytest.mark.parametrize("kind", ["ros1", "ros2-mcap"])
def test_missing_topic_and_wrong_type(bags: dict, kind: str) -> None:
    path, _ = bags[kind]
    with pytest.raises(SequenceError) as exc:
        list(read_tag_detections(path, "/x"))
    assert_one_line(exc.value, path, "/x")
    assert "no topic '/x'; it has: " in str(exc.value)
    assert "/imu (sensor_msgs/msg/Imu)" in str(exc.value)
    assert "/odom (nav_msgs/msg/Odometry)" in str(exc.value)

    calls = [
        lambda: read_odometry(path, "/imu"),
        lambda: read_pose_track(path, "/imu"),
        lambda: list(read_transforms(path, "/imu")),
        lambda: list(iter_images(path, "/imu")),
        lambda: read_camera_infos(path, "/imu"),
        lambda: list(read_tag_detections(path, "/imu")),
    ]
    for call in calls:
        with pytest.raises(SequenceError) as exc:
            call()
        assert_one_line(exc.value, path, "/imu")
        assert "topic '/imu' is sensor_msgs/msg/Imu, expected one of " in str(exc.value)
    with pytest.raises(SequenceError, match=r"expected one of nav_msgs/msg/Odometry$"):
        read_odometry(path, "/tf")


# --- the real TagSLAM bags ------------------------------------------------------------------------


def test_real_tagslam_detections() -> None:
    path = shared_data("tagslam_test", "test_1", "tag_detections.bag")
    info = inspect_bag(path)
    (topic,) = info.by_role("tag_detections")
    assert (topic.topic, topic.count) == ("/pg_16061245/tags", 269)
    msgs = list(read_tag_detections(path, topic.topic))
    assert len(msgs) == 269
    stamps = np.array([s for s, _, _ in msgs])
    assert np.all(np.diff(stamps) > 0)
    # The header stamps, a day before the record times of this re-recorded bag.
    assert stamps[0] == pytest.approx(1530733607.618506167, abs=1e-6)
    assert info.start - stamps[0] > 80_000
    assert {f for _, f, _ in msgs} == {"pg_16061245"}
    dets = [d for _, _, ds in msgs for d in ds]
    assert len(dets) == 772
    assert all(c.shape == (4, 2) for _, c in dets)
    assert {tid for tid, _ in dets} <= {0, 1, 2, 3}


def test_real_tagslam_odometry_role() -> None:
    path = shared_data("tagslam_test", "test_22", "tag_detections.bag")
    info = inspect_bag(path)
    assert [t.topic for t in info.by_role("odometry")] == ["/camera/odom/sample"]
    assert [t.topic for t in info.by_role("tag_detections")] == ["/detector/tags/left"]
    stamps, T, _frame, _ = read_odometry(path, "/camera/odom/sample")
    assert len(stamps) == 115 and T.shape == (115, 4, 4)


def test_real_tagslam_reference_tf() -> None:
    path = shared_data("tagslam_test", "test_1", "reference.bag")
    pairs = Counter((p, c) for _, p, c, _ in read_transforms(path))
    print("test_1 reference /tf:", sorted(pairs.items()))
    assert {("map", "perch"), ("map", "rig"), ("rig", "cam0")} <= pairs.keys()
    assert {f"tag_{i}" for i in range(4)} <= {c for p, c in pairs if p == "perch"}
    stamps, _T, frame, _ = read_odometry(path, "/tagslam/odom/body_rig")
    assert frame == "map" and len(stamps) == 228
    assert read_static_transforms(path) == {}
