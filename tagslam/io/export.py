"""``tagslam export``: a result's bodies (:func:`tagslam.io.bodies.read_result_layout`) as a ROS
bag, or a body's tags as an apriltag_ros tag bundle.

Bags (``ros1``: a ``.bag``; ``ros2``: a rosbag2 folder, sqlite3; ``mcap``: a rosbag2 folder,
MCAP), written with ``rosbags``:

* ``/tf_static`` (``tf2_msgs/TFMessage``, one message at the first stamp; latched in ROS1,
  transient-local in ROS2): ``map -> <static body>``, ``<static body> -> tag_<id>`` for each of
  its tags, ``<body> -> <camera>`` for each camera (TagSLAM's frame names);
* ``/tf`` (``tf2_msgs/TFMessage``): ``map -> <dynamic body>`` at each of its stamps, the
  bodies of one stamp in one message;
* ``/tagslam/odom/body_<name>`` (``nav_msgs/Odometry``, TagSLAM's topic): per dynamic body, its
  pose in ``map`` with ``child_frame_id`` the body; covariance and twist zero (not estimated).

The apriltag_ros bundle (``tag_bundles`` of apriltag_ros' ``tags.yaml``): the tags of one static
body, each ``id, size, x, y, z, qw, qx, qy, qz`` relative to the bundle's master tag (the
body's lowest id unless named), so the master is at the origin.

Everything is written under a temporary name beside the output and renamed into place: an
interrupted export leaves nothing, and an existing output is replaced only with ``force``.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from tagslam.core.errors import ResultError
from tagslam.core.geometry import T_to_pos_quat, inv_T
from tagslam.io.bodies import BodyLayout, StaticBody
from tagslam.io.formats import probe_writable

BAG_FORMATS = ("ros1", "ros2", "mcap")
FORMATS = (*BAG_FORMATS, "apriltag-bundle")
DEFAULT_NAMES = {
    "ros1": "tagslam.bag",
    "ros2": "tagslam_ros2",
    "mcap": "tagslam_mcap",
    "apriltag-bundle": "tag_bundle.yaml",
}
MAP_FRAME = "map"
TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"
ODOM_TOPIC = "/tagslam/odom/body_{}"
_TF = "tf2_msgs/msg/TFMessage"
_ODOM = "nav_msgs/msg/Odometry"


@contextmanager
def replacing(out: Path, force: bool) -> Iterator[Path]:
    """A temporary path beside ``out`` to write to, renamed to ``out`` when the block ends
    without an error (an existing ``out`` replaced only with ``force``); removed otherwise."""
    out = Path(out)
    if out.exists() and not force:
        raise ResultError(f"{out}: exists; choose another --out or add --force to replace it")
    probe_writable(out, lambda why: ResultError(f"{out}: cannot write here ({why})"))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_dir = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        tmp = tmp_dir / out.name
        yield tmp
        if out.is_dir() and not out.is_symlink():
            old = out.rename(tmp_dir / ".old")
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)


# --- bags ---------------------------------------------------------------------------------------


class _Messages:
    """The message constructors of one typestore (ROS1 Noetic or ROS2 Humble)."""

    def __init__(self, ros1: bool) -> None:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        self.ros1 = ros1
        self.ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        if _TF not in self.ts.fielddefs:  # Noetic's store has no tf2_msgs
            self.ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", _TF))

    def make(self, name: str, **kw: Any) -> Any:
        return self.ts.types[name](**kw)

    def header(self, ns: int, frame: str) -> Any:
        t = self.make("builtin_interfaces/msg/Time", sec=ns // 10**9, nanosec=ns % 10**9)
        if self.ros1:
            return self.make("std_msgs/msg/Header", seq=0, stamp=t, frame_id=frame)
        return self.make("std_msgs/msg/Header", stamp=t, frame_id=frame)

    def transform(self, ns: int, parent: str, child: str, T: np.ndarray) -> Any:
        p, q = T_to_pos_quat(T)
        return self.make(
            "geometry_msgs/msg/TransformStamped",
            header=self.header(ns, parent),
            child_frame_id=child,
            transform=self.make(
                "geometry_msgs/msg/Transform",
                translation=self.make("geometry_msgs/msg/Vector3", x=p[0], y=p[1], z=p[2]),
                rotation=self._quat(q),
            ),
        )

    def _quat(self, q: np.ndarray) -> Any:
        return self.make("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3])

    def tf(self, transforms: list[Any]) -> Any:
        return self.make(_TF, transforms=transforms)

    def odometry(self, ns: int, child: str, T: np.ndarray) -> Any:
        p, q = T_to_pos_quat(T)
        pose = self.make(
            "geometry_msgs/msg/Pose",
            position=self.make("geometry_msgs/msg/Point", x=p[0], y=p[1], z=p[2]),
            orientation=self._quat(q),
        )
        zero = self.make("geometry_msgs/msg/Vector3", x=0.0, y=0.0, z=0.0)
        return self.make(
            _ODOM,
            header=self.header(ns, MAP_FRAME),
            child_frame_id=child,
            pose=self.make(
                "geometry_msgs/msg/PoseWithCovariance", pose=pose, covariance=np.zeros(36)
            ),
            twist=self.make(
                "geometry_msgs/msg/TwistWithCovariance",
                twist=self.make("geometry_msgs/msg/Twist", linear=zero, angular=zero),
                covariance=np.zeros(36),
            ),
        )


def _ns(stamp: float) -> int:
    return max(round(float(stamp) * 1e9), 0)


def bag_messages(layout: BodyLayout, m: _Messages) -> list[tuple[str, str, int, Any]]:
    """``(topic, msgtype, stamp ns, message)`` of a layout, in time order (static first)."""
    stamps = [s for d in layout.dynamic for s in d.stamps]
    t0 = _ns(min(stamps)) if stamps else 0
    static = []
    for b in layout.static:
        static.append(m.transform(t0, MAP_FRAME, b.name, b.T_world_body))
        static += [m.transform(t0, b.name, f"tag_{t.tag_id}", t.T_body_tag) for t in b.tags]
    static += [m.transform(t0, c.body, c.name, c.T_body_cam) for c in layout.cameras]
    out: list[tuple[str, str, int, Any]] = [(TF_STATIC_TOPIC, _TF, t0, m.tf(static))]
    by_stamp: dict[int, list[Any]] = {}
    for d in layout.dynamic:
        for st, T in zip(d.stamps, d.T_world_body):
            ns = _ns(st)
            by_stamp.setdefault(ns, []).append(m.transform(ns, MAP_FRAME, d.name, T))
            out.append((ODOM_TOPIC.format(d.name), _ODOM, ns, m.odometry(ns, d.name, T)))
    out += [(TF_TOPIC, _TF, ns, m.tf(tfs)) for ns, tfs in by_stamp.items()]
    out.sort(key=lambda x: (x[2], x[0] != TF_STATIC_TOPIC))
    return out


def write_bag(layout: BodyLayout, fmt: str, path: Path) -> dict[str, int]:
    """Write ``layout`` as a ``fmt`` bag (see the module docstring) at ``path``, which must not
    exist; the message count per topic."""
    if fmt not in BAG_FORMATS:
        raise ResultError(f"format '{fmt}' is not a bag format ({', '.join(BAG_FORMATS)})")
    m = _Messages(ros1=fmt == "ros1")
    msgs = bag_messages(layout, m)
    counts: dict[str, int] = {}
    for topic, *_ in msgs:
        counts[topic] = counts.get(topic, 0) + 1
    if fmt == "ros1":
        from rosbags.rosbag1 import Writer as Writer1

        with Writer1(path) as w1:
            conns: dict[str, Any] = {}
            for topic, msgtype, ns, msg in msgs:
                if topic not in conns:
                    latch = 1 if topic == TF_STATIC_TOPIC else None
                    conns[topic] = w1.add_connection(topic, msgtype, typestore=m.ts, latching=latch)
                w1.write(conns[topic], ns, m.ts.serialize_ros1(msg, msgtype))
        return counts
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
    with Writer2(path, version=9, storage_plugin=plugin) as w2:
        conns = {}
        for topic, msgtype, ns, msg in msgs:
            if topic not in conns:
                qos = [_latched_qos()] if topic == TF_STATIC_TOPIC else []
                conns[topic] = w2.add_connection(
                    topic, msgtype, typestore=m.ts, offered_qos_profiles=qos
                )
            w2.write(conns[topic], ns, m.ts.serialize_cdr(msg, msgtype))
    return counts


def _latched_qos() -> Any:
    """/tf_static's QoS in ROS2: reliable, transient local, keep last 1."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    never = QosTime(sec=0, nsec=0)
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=1,
        reliability=QosReliability.RELIABLE,
        durability=QosDurability.TRANSIENT_LOCAL,
        deadline=never,
        lifespan=never,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=never,
        avoid_ros_namespace_conventions=False,
    )


# --- apriltag_ros tag bundle --------------------------------------------------------------------


def bundle_body(layout: BodyLayout, name: str | None) -> StaticBody:
    """The static body ``name``, or (None) the one with the most tags; a ResultError naming the
    bodies there are when there is none such."""
    bodies = [b for b in layout.static if b.tags]
    if name is not None:
        for b in layout.static:
            if b.name == name:
                if not b.tags:
                    raise ResultError(f"body '{name}' has no tags in the map")
                return b
        have = ", ".join(b.name for b in layout.static) or "none"
        raise ResultError(f"no static body '{name}' in the result (static bodies: {have})")
    if not bodies:
        raise ResultError("the result's map has no tags: no tag bundle to write")
    return max(bodies, key=lambda b: len(b.tags))


def format_tag_bundle(body: StaticBody, master: int | None = None) -> str:
    """apriltag_ros' ``tag_bundles`` YAML of ``body``'s tags, relative to tag ``master`` (the
    lowest id unless given)."""
    tags = {t.tag_id: t for t in body.tags}
    if master is None:
        master = min(tags)
    if master not in tags:
        have = ", ".join(map(str, sorted(tags)))
        raise ResultError(f"tag {master} is not on body '{body.name}' (its tags: {have})")
    T_master_body = inv_T(tags[master].T_body_tag)
    rows = []
    for tid in [master, *sorted(t for t in tags if t != master)]:
        p, q = T_to_pos_quat(T_master_body @ tags[tid].T_body_tag)
        nums = ", ".join(
            f"{k}: {_fixed(v)}"
            for k, v in zip(("x", "y", "z", "qw", "qx", "qy", "qz"), (*p, q[3], *q[:3]))
        )
        rows.append(f"        {{id: {tid}, size: {tags[tid].size:.6g}, {nums}}}")
    return (
        f"# apriltag_ros tag bundle of body '{body.name}' (master tag {master}), by tagslam\n"
        "tag_bundles:\n  [\n    {\n"
        f"      name: '{body.name}',\n      layout:\n        [\n"
        + ",\n".join(rows)
        + "\n        ]\n    }\n  ]\n"
    )


def _fixed(v: float) -> str:
    return format(0.0 if abs(float(v)) < 5e-13 else float(v), ".9f")
