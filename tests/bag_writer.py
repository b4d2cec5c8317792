"""Writes a simulated tagslam sequence (detections-only) into a ROS bag, for round-trip tests.

Topics: ``/cam0/tags`` (TagSLAM's ROS1 ``apriltag_msgs/ApriltagArrayStamped``, or apriltag_ros'
ROS2 ``AprilTagDetectionArray``; corners in each detector's order, as it writes them),
``/cam0/camera_info``, ``/odom`` (``nav_msgs/Odometry``, odom -> base_link) and ``/tf_static``
(base_link -> cam0_optical, the camera's ``T_robot_cam``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from tagslam.core.corner_orders import from_opencv
from tagslam.core.geometry import T_to_pos_quat
from tagslam.io.sequence import read_detections_csv, read_sequence
from test_bags import (
    APRILTAG_ARRAY_STAMPED_MD5,
    APRILTAG_ARRAY_STAMPED_ROS1,
    APRILTAG_ROS2,
    TAGS_ROS1,
    TAGS_ROS2,
    apriltag_msg,
)

T0 = 1_700_000_000  # a plausible epoch for the header stamps


def _ns(stamp: float) -> int:
    return T0 * 1_000_000_000 + round(stamp * 1e9)


def write_sequence_bag(
    seq_dir: Path, out: Path, kind: str, amcl_sigma_m: float | None = None
) -> Path:
    """``kind``: ``ros1``, ``ros2-sqlite3`` or ``ros2-mcap``. With ``amcl_sigma_m``, also an
    ``/amcl_pose`` track: the ground truth with that much (seeded) position noise."""
    seq = read_sequence(seq_dir)
    ros1 = kind == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:
        ts.register(get_types_from_msg(APRILTAG_ARRAY_STAMPED_ROS1, TAGS_ROS1))
    else:
        typs: dict[str, Any] = {}
        for name, text in APRILTAG_ROS2.items():
            typs.update(get_types_from_msg(text, name))
        ts.register(typs)
    m = lambda name, **kw: ts.types[name](**kw)  # noqa: E731

    def header(ns: int, frame: str) -> Any:
        t = m("builtin_interfaces/msg/Time", sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        return (
            m("std_msgs/msg/Header", seq=0, stamp=t, frame_id=frame)
            if ros1
            else m("std_msgs/msg/Header", stamp=t, frame_id=frame)
        )

    def pose(T: np.ndarray) -> Any:
        p, q = T_to_pos_quat(T)
        return m(
            "geometry_msgs/msg/Pose",
            position=m("geometry_msgs/msg/Point", x=p[0], y=p[1], z=p[2]),
            orientation=m("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]),
        )

    msgs: list[tuple[str, str, int, Any]] = []
    assert seq.detections_file is not None
    dets = read_detections_csv(seq.detections_file)
    for f in seq.frames:
        ns = _ns(f.stamp)
        found = dets.get(f.index, [])
        if ros1:
            tags = [apriltag_msg(m, d.tag_id, from_opencv(d.corners_px, "apriltag")) for d in found]
            msgs.append(
                (
                    "/cam0/tags",
                    TAGS_ROS1,
                    ns,
                    m(TAGS_ROS1, header=header(ns, "cam0_optical"), apriltags=tags),
                )
            )
        else:
            pt = lambda x, y: m("apriltag_msgs/msg/Point", x=float(x), y=float(y))  # noqa: E731
            tags = [
                m(
                    "apriltag_msgs/msg/AprilTagDetection",
                    family="36h11",
                    id=d.tag_id,
                    hamming=0,
                    goodness=0.0,
                    decision_margin=50.0,
                    centre=pt(*d.corners_px.mean(axis=0)),
                    corners=[pt(x, y) for x, y in from_opencv(d.corners_px, "apriltag3")],
                    homography=np.zeros(9),
                )
                for d in found
            ]
            msgs.append(
                (
                    "/cam0/tags",
                    TAGS_ROS2,
                    ns,
                    m(TAGS_ROS2, header=header(ns, "cam0_optical"), detections=tags),
                )
            )
    cam = seq.camera
    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
    names = ("D", "K", "R", "P") if ros1 else ("d", "k", "r", "p")
    roi = m(
        "sensor_msgs/msg/RegionOfInterest",
        x_offset=0,
        y_offset=0,
        height=0,
        width=0,
        do_rectify=False,
    )
    info = m(
        "sensor_msgs/msg/CameraInfo",
        header=header(_ns(0.0), "cam0_optical"),
        height=cam.height,
        width=cam.width,
        distortion_model="plumb_bob",
        binning_x=0,
        binning_y=0,
        roi=roi,
        **dict(
            zip(
                names,
                [
                    np.array(cam.distortion, float),
                    K.reshape(-1),
                    np.eye(3).reshape(-1),
                    np.hstack([K, np.zeros((3, 1))]).reshape(-1),
                ],
            )
        ),
    )
    msgs.append(("/cam0/camera_info", "sensor_msgs/msg/CameraInfo", _ns(0.0), info))
    p, q = T_to_pos_quat(cam.T_robot_cam)
    tf = m(
        "geometry_msgs/msg/TransformStamped",
        header=header(_ns(0.0), "base_link"),
        child_frame_id="cam0_optical",
        transform=m(
            "geometry_msgs/msg/Transform",
            translation=m("geometry_msgs/msg/Vector3", x=p[0], y=p[1], z=p[2]),
            rotation=m("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]),
        ),
    )
    if ros1:
        ts.register(
            get_types_from_msg(
                "geometry_msgs/TransformStamped[] transforms\n", "tf2_msgs/msg/TFMessage"
            )
        )
    msgs.append(
        (
            "/tf_static",
            "tf2_msgs/msg/TFMessage",
            _ns(0.0),
            m("tf2_msgs/msg/TFMessage", transforms=[tf]),
        )
    )
    if seq.odometry is not None:
        zero = m("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0)
        twist = m(
            "geometry_msgs/msg/TwistWithCovariance",
            twist=m("geometry_msgs/msg/Twist", linear=zero, angular=zero),
            covariance=np.zeros(36),
        )
        for t, T in zip(seq.odometry.stamps, seq.odometry.T_odom_robot):
            ns = _ns(float(t))
            pc = m("geometry_msgs/msg/PoseWithCovariance", pose=pose(T), covariance=np.zeros(36))
            msgs.append(
                (
                    "/odom",
                    "nav_msgs/msg/Odometry",
                    ns,
                    m(
                        "nav_msgs/msg/Odometry",
                        header=header(ns, "odom"),
                        child_frame_id="base_link",
                        pose=pc,
                        twist=twist,
                    ),
                )
            )
    if amcl_sigma_m is not None:
        from tagslam.io.formats import read_tum

        rng = np.random.default_rng(3)
        for t, T in zip(*read_tum(seq_dir / "groundtruth" / "trajectory.tum")):
            T = T.copy()
            T[:2, 3] += rng.normal(0.0, amcl_sigma_m, 2)
            ns = _ns(float(t))
            pc = m("geometry_msgs/msg/PoseWithCovariance", pose=pose(T), covariance=np.zeros(36))
            msgs.append(
                (
                    "/amcl_pose",
                    "geometry_msgs/msg/PoseWithCovarianceStamped",
                    ns,
                    m(
                        "geometry_msgs/msg/PoseWithCovarianceStamped",
                        header=header(ns, "map"),
                        pose=pc,
                    ),
                )
            )
    msgs.sort(key=lambda x: x[2])
    if ros1:
        with Writer1(out) as w:
            conns: dict[str, Any] = {}
            for topic, msgtype, ns, msg in msgs:
                if topic not in conns:
                    if msgtype == TAGS_ROS1:
                        conns[topic] = w.add_connection(
                            topic,
                            msgtype,
                            msgdef=APRILTAG_ARRAY_STAMPED_ROS1,
                            md5sum=APRILTAG_ARRAY_STAMPED_MD5,
                        )
                    else:
                        conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
                w.write(conns[topic], ns, ts.serialize_ros1(msg, msgtype))
    else:
        plugin = StoragePlugin.SQLITE3 if kind == "ros2-sqlite3" else StoragePlugin.MCAP
        with Writer2(out, version=9, storage_plugin=plugin) as w2:
            conns = {}
            for topic, msgtype, ns, msg in msgs:
                if topic not in conns:
                    conns[topic] = w2.add_connection(topic, msgtype, typestore=ts)
                w2.write(conns[topic], ns, ts.serialize_cdr(msg, msgtype))
    return out
