"""Reading ROS recordings without ROS: ROS1 ``.bag``, ROS2 bag folders and MCAP files.

Everything goes through ``rosbags`` (pure Python). Supported containers:

* ``ros1``: a ROS1 ``.bag`` file (v2.0); it carries its message definitions.
* ``ros2-sqlite3`` / ``ros2-mcap``: a ROS2 bag folder (``metadata.yaml`` plus ``*.db3`` or
  ``*.mcap`` files), or a folder holding only such files.
* ``mcap``: a standalone ``.mcap`` file with ROS2 (CDR) messages.

ROS2 bags recorded before Iron carry no message definitions; their types come from the
ROS 2 Humble typestore of ``rosbags`` (standard messages only, so a custom type without an
embedded definition is reported as an unknown message type).

Conventions:

* Time is the message's header stamp in seconds (``sec + nanosec * 1e-9``), not the time the
  bag recorded the message; only messages without a header fall back to the record time.
  :class:`BagInfo` start and end are record times (reading them needs no message).
* Poses are 4x4 float64 ``T_parent_child`` (``T_frame_child`` for odometry), built from ROS
  quaternions (xyzw) by :func:`tagslam.core.geometry.T_from_pos_quat`.
* Frame ids lose a leading ``/`` (``/map`` -> ``map``), as tf2 does, so ROS1 and ROS2 names
  compare equal.
* Corners are pixel coordinates (x right, y down) in the message's own order.

:func:`read_tag_detections`, :func:`iter_images` and :func:`read_transforms` iterate lazily
(bags can be many GB) and open the bag when iteration starts, so their errors are raised on
the first ``next()``, not by the call; the other readers return whole arrays. Every error is
a one-line :class:`~tagslam.core.errors.SequenceError` naming the file (and the topic): a path
that is no bag, an unreadable or corrupt bag, a missing topic (listing what the bag has), a topic of
the wrong type for the reader, a message type without a definition. Malformed single messages
(a detection with other than 4 corners, a pose with a zero quaternion) are skipped, counted
and reported in one warning per topic; images that cannot be decoded are yielded as ``None``
with the reason.
"""

from __future__ import annotations

import functools
import logging
import re
import sqlite3
import struct
from collections.abc import Iterable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import Nodetype
from rosbags.rosbag1 import ReaderError as Ros1ReaderError
from rosbags.rosbag2 import ReaderError as Ros2ReaderError
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, TypesysError, get_typestore

from tagslam.core.errors import SequenceError
from tagslam.core.geometry import T_from_pos_quat

log = logging.getLogger(__name__)

ROLES = (
    "image",
    "compressed_image",
    "camera_info",
    "tag_detections",
    "odometry",
    "tf",
    "tf_static",
    "pose",
)

IMAGE_TYPES = ("sensor_msgs/msg/Image",)
COMPRESSED_IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage",)
CAMERA_INFO_TYPES = ("sensor_msgs/msg/CameraInfo",)
TAG_DETECTION_TYPES = (
    "apriltag_msgs/msg/ApriltagArrayStamped",  # TagSLAM's ROS1 detector (apriltags[])
    "apriltag_detector_msgs/msg/ApriltagArrayStamped",  # TagSLAM's ROS2 detector (apriltags[])
    "apriltag_msgs/msg/AprilTagDetectionArray",  # ROS2 apriltag_ros (detections[])
    "isaac_ros_apriltag_interfaces/msg/AprilTagDetectionArray",  # Isaac ROS (detections[])
)
ODOMETRY_TYPES = ("nav_msgs/msg/Odometry",)
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
POSE_TYPES = (
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "geometry_msgs/msg/PoseStamped",
    "nav_msgs/msg/Odometry",
)

_NOT_A_BAG = "not a ROS1 bag, ROS2 bag folder or MCAP file"

# What rosbags (and the libraries under it) raise on a truncated or corrupt file. Only the
# calls into rosbags are guarded with it, so a bug in this module keeps its traceback.
_READ_ERRORS: tuple[type[BaseException], ...] = (
    AnyReaderError,
    Ros1ReaderError,
    Ros2ReaderError,
    SerdeError,
    TypesysError,
    sqlite3.Error,
    struct.error,
    EOFError,
    OSError,
    ValueError,
    IndexError,
    KeyError,
    AssertionError,  # rosbags asserts on some malformed records
    RuntimeError,  # lz4 / zstd decompression failures
)


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag: ``role`` is what tagslam would use it for (``None``: ignored)."""

    topic: str
    msgtype: str
    count: int
    role: str | None


@dataclass(frozen=True)
class BagInfo:
    """What a bag holds. ``start`` / ``end``: record times (s) of its first and last message."""

    path: Path
    storage: str  # "ros1" | "ros2-sqlite3" | "ros2-mcap" | "mcap"
    start: float
    end: float
    topics: tuple[TopicInfo, ...]

    def by_role(self, role: str) -> list[TopicInfo]:
        """The topics with this role, in topic order."""
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}; roles are {', '.join(ROLES)}")
        return [t for t in self.topics if t.role == role]


# --------------------------------------------------------------------------------------------
# Opening


def _is_rosbag2_metadata(path: Path) -> bool:
    try:
        with path.open("rb") as f:
            head = f.read(4096)
    except OSError:
        return False
    return b"rosbag2_bagfile_information" in head


def is_bag(path: Path) -> bool:
    """A ``.bag`` or ``.mcap`` file, or a folder with ``metadata.yaml``, ``*.db3`` or ``*.mcap``.

    A ``.db3`` file (one ROS2 sqlite3 storage file) is accepted too. Only names are looked at
    (and the first bytes of ``metadata.yaml``); whether the content is readable is found out
    by :func:`inspect_bag`.
    """
    path = Path(path)
    if path.is_file():
        return path.suffix in (".bag", ".mcap", ".db3")
    if path.is_dir():
        meta = path / "metadata.yaml"
        if meta.is_file() and _is_rosbag2_metadata(meta):
            return True
        return any(path.glob("*.db3")) or any(path.glob("*.mcap"))
    return False


def _storage_of(path: Path) -> tuple[str, list[Path]]:
    """The storage name and the paths to hand to ``AnyReader``."""
    if not path.exists():
        raise SequenceError(
            f"{path}: no such file or folder; expected a ROS1 bag, ROS2 bag folder or MCAP file"
        )
    if not is_bag(path):
        raise SequenceError(f"{path}: {_NOT_A_BAG}")
    if path.is_file():
        return {".bag": "ros1", ".mcap": "mcap", ".db3": "ros2-sqlite3"}[path.suffix], [path]
    meta = path / "metadata.yaml"
    if meta.is_file() and _is_rosbag2_metadata(meta):
        text = meta.read_text(errors="replace")
        mcap = re.search(r"storage_identifier:\s*['\"]?mcap\b", text)
        return ("ros2-mcap" if mcap else "ros2-sqlite3"), [path]
    # A folder without metadata.yaml (copied storage files): read the files themselves.
    db3 = sorted(path.glob("*.db3"))
    if db3:
        return "ros2-sqlite3", db3
    return "ros2-mcap", sorted(path.glob("*.mcap"))


@functools.lru_cache(maxsize=1)
def _humble() -> Any:
    return get_typestore(Stores.ROS2_HUMBLE)


def _dependencies(fields: Iterable[tuple[str, tuple[Any, Any]]]) -> Iterator[str]:
    for _, (nodetype, desc) in fields:
        if nodetype == Nodetype.NAME:
            yield desc
        elif nodetype in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            sub_type, sub_desc = desc[0]
            if sub_type == Nodetype.NAME:
                yield sub_desc


def _complete_typestore(reader: AnyReader) -> None:
    """Add Humble definitions for the types the bag uses but does not define.

    (``AnyReader`` would consult a default typestore only when *no* connection carries a
    definition; a bag with some definitions embedded and others missing needs this anyway.)
    """
    have = reader.typestore.fielddefs
    stack = [c.msgtype for c in reader.connections if c.msgtype not in have]
    humble = _humble().fielddefs
    typs: dict[str, Any] = {}
    while stack:
        name = stack.pop()
        if name in typs or name in have or name not in humble:
            continue
        typs[name] = humble[name]
        stack.extend(_dependencies(humble[name][1]))
    if typs:
        reader.typestore.register(typs)


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) < 300 else text[:297] + "..."


def _unreadable(path: Path, err: BaseException, topic: str | None = None) -> SequenceError:
    where = f"{path}: topic '{topic}'" if topic else f"{path}"
    return SequenceError(
        f"{where}: unreadable or corrupt bag ({type(err).__name__}: {_one_line(err)})"
    )


@contextmanager
def _open(path: Path) -> Iterator[tuple[AnyReader, str]]:
    path = Path(path)
    storage, paths = _storage_of(path)
    try:
        # For a ROS2 bag without definitions AnyReader would register every Humble type on each
        # open (~0.3 s); an empty default and _complete_typestore add only the types it uses.
        default = None if storage == "ros1" else get_typestore(Stores.EMPTY)
        reader = AnyReader(paths, default_typestore=default)
        reader.open()
        _complete_typestore(reader)
    except _READ_ERRORS as err:
        raise _unreadable(path, err) from err
    try:
        yield reader, storage
    finally:
        # Closing a half-read corrupt bag must not hide the real error.
        with suppress(*_READ_ERRORS):
            reader.close()


def _norm_type(msgtype: str) -> str:
    """``pkg/Type`` -> ``pkg/msg/Type`` (rosbags already writes ROS1 types this way)."""
    parts = msgtype.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else msgtype


def _describe_topics(reader: AnyReader) -> str:
    topics = reader.topics
    if not topics:
        return "no topics"
    return ", ".join(f"{name} ({info.msgtype})" for name, info in sorted(topics.items()))


def _connections(reader: AnyReader, path: Path, topic: str, accepted: tuple[str, ...]) -> list[Any]:
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        raise SequenceError(f"{path}: no topic '{topic}'; it has: {_describe_topics(reader)}")
    for c in conns:
        if _norm_type(c.msgtype) not in accepted:
            raise SequenceError(
                f"{path}: topic '{topic}' is {c.msgtype}, expected one of {', '.join(accepted)}"
            )
        if c.msgtype not in reader.typestore.fielddefs:
            raise SequenceError(
                f"{path}: topic '{topic}': unknown message type {c.msgtype} (the bag carries no "
                "definition for it and ROS 2 Humble has none)"
            )
    return conns


def _messages(reader: AnyReader, path: Path, conns: list[Any]) -> Iterator[tuple[Any, int, Any]]:
    """``(connection, record time ns, message)`` in record-time order."""
    it = reader.messages(connections=conns)
    while True:
        try:
            conn, t_ns, raw = next(it)
        except StopIteration:
            return
        except _READ_ERRORS as err:
            raise _unreadable(path, err, conns[0].topic) from err
        try:
            msg = reader.deserialize(raw, conn.msgtype)
        except _READ_ERRORS as err:
            raise SequenceError(
                f"{path}: topic '{conn.topic}': cannot decode a {conn.msgtype} message recorded "
                f"at {t_ns * 1e-9:.9f} s ({_one_line(err)})"
            ) from err
        yield conn, t_ns, msg


def _read(path: Path, topic: str, accepted: tuple[str, ...]) -> Iterator[tuple[Any, int, Any]]:
    with _open(path) as (reader, _):
        conns = _connections(reader, Path(path), topic, accepted)
        yield from _messages(reader, Path(path), conns)


# --------------------------------------------------------------------------------------------
# Small conversions


def _time(stamp: Any) -> float:
    nsec = getattr(stamp, "nanosec", None)  # ROS2's field; ROS1's is nsec
    return int(stamp.sec) + int(nsec if nsec is not None else getattr(stamp, "nsec", 0)) * 1e-9


def _stamp_frame(msg: Any, t_ns: int) -> tuple[float, str]:
    """Header stamp (s) and frame id; the record time and ``""`` for a message without header."""
    header = getattr(msg, "header", None)
    if header is None:
        return t_ns * 1e-9, ""
    return _time(header.stamp), _frame(header.frame_id)


def _frame(frame_id: str) -> str:
    return frame_id.lstrip("/")


def _pose_T(pose: Any) -> np.ndarray:
    """``T`` of a geometry_msgs/Pose; ValueError for a zero quaternion."""
    p, q = pose.position, pose.orientation
    return T_from_pos_quat(np.array([p.x, p.y, p.z]), np.array([q.x, q.y, q.z, q.w]))


def _transform_T(tf: Any) -> np.ndarray:
    """``T`` of a geometry_msgs/Transform; ValueError for a zero quaternion."""
    t, q = tf.translation, tf.rotation
    return T_from_pos_quat(np.array([t.x, t.y, t.z]), np.array([q.x, q.y, q.z, q.w]))


class _Skips:
    """Counts skipped messages of one topic and logs one warning at the end."""

    def __init__(self, path: Path, topic: str, what: str) -> None:
        self.path, self.topic, self.what = path, topic, what
        self.count = 0
        self.first: float | None = None

    def add(self, stamp: float) -> None:
        self.count += 1
        if self.first is None:
            self.first = stamp

    def report(self) -> None:
        if self.count:
            log.warning(
                "%s: topic '%s': skipped %d %s (first at stamp %.9f)",
                self.path,
                self.topic,
                self.count,
                self.what,
                self.first,
            )


def _track(
    path: Path, topic: str, stamps: list[float], Ts: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Sort by stamp and drop repeated stamps (keeping the first), warning about either."""
    t = np.asarray(stamps, dtype=np.float64)
    T = np.asarray(Ts, dtype=np.float64).reshape(-1, 4, 4)
    if t.size and np.any(np.diff(t) < 0):
        log.warning("%s: topic '%s': header stamps go back in time; sorted them", path, topic)
        order = np.argsort(t, kind="stable")
        t, T = t[order], T[order]
    keep = np.ones(t.size, dtype=bool)
    keep[1:] = np.diff(t) > 0
    if not keep.all():
        dup = int((~keep).sum())
        log.warning(
            "%s: topic '%s': dropped %d messages repeating a stamp (first at %.9f)",
            path,
            topic,
            dup,
            float(t[1:][~keep[1:]][0]),
        )
        t, T = t[keep], T[keep]
    return t, T


# --------------------------------------------------------------------------------------------
# Inspection


def _role(topic: str, msgtype: str) -> str | None:
    msgtype = _norm_type(msgtype)
    if msgtype in IMAGE_TYPES:
        return "image"
    if msgtype in COMPRESSED_IMAGE_TYPES:
        return "compressed_image"
    if msgtype in CAMERA_INFO_TYPES:
        return "camera_info"
    if msgtype in TAG_DETECTION_TYPES:
        return "tag_detections"
    if msgtype in ODOMETRY_TYPES:
        return "odometry"
    if msgtype in TF_TYPES:
        return "tf_static" if topic.rstrip("/").endswith("tf_static") else "tf"
    if msgtype in POSE_TYPES:
        return "pose"
    return None


def inspect_bag(path: Path) -> BagInfo:
    """Topics, types, message counts and roles of a bag, without reading its messages."""
    path = Path(path)
    with _open(path) as (reader, storage):
        try:
            count = reader.message_count
            start = reader.start_time * 1e-9 if count else 0.0
            # rosbags' end_time is one nanosecond after the last message.
            end = (reader.end_time - 1) * 1e-9 if count else 0.0
            infos = reader.topics
        except _READ_ERRORS as err:
            raise _unreadable(path, err) from err
        topics = tuple(
            TopicInfo(
                topic=name,
                msgtype=info.msgtype or "(mixed types)",
                count=int(info.msgcount),
                role=_role(name, info.msgtype) if info.msgtype else None,
            )
            for name, info in sorted(infos.items())
        )
    return BagInfo(path=path, storage=storage, start=start, end=max(start, end), topics=topics)


_ROLE_LABELS = {
    "image": "images",
    "compressed_image": "compressed images",
    "camera_info": "camera intrinsics",
    "tag_detections": "tag detections",
    "odometry": "odometry",
    "tf": "transforms",
    "tf_static": "static transforms",
    "pose": "pose track (reference)",
}


def format_bag_info(info: BagInfo) -> str:
    """A table (topic, type, count, rate, role), then one ``usable as`` line per role.

    The rate is the topic's count over the bag's span (record time), so it is an average.
    """
    span = info.end - info.start
    rows = [("topic", "type", "count", "rate Hz", "role")]
    for t in info.topics:
        rate = f"{(t.count - 1) / span:.3g}" if t.count > 1 and span > 0 else "-"
        rows.append((t.topic, t.msgtype, str(t.count), rate, t.role or "-"))
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    lines = [
        f"{info.path} ({info.storage}, {span:.1f} s, {sum(t.count for t in info.topics)} messages)"
    ]
    for r in rows:
        lines.append(
            "  ".join(
                cell.rjust(w) if i in (2, 3) else cell.ljust(w)
                for i, (cell, w) in enumerate(zip(r, widths))
            ).rstrip()
        )
    used = False
    for role in ROLES:
        topics = info.by_role(role)
        if topics:
            used = True
            names = ", ".join(f"{t.topic} ({t.count})" for t in topics)
            lines.append(f"usable as {_ROLE_LABELS[role]}: {names}")
    if not used:
        lines.append("usable as: nothing (no images, tag detections, odometry or tf)")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Tag detections


def _corners_px(corners: Any) -> np.ndarray | None:
    """4x2 corners from ``Point[]`` (x, y used) or a flat ``float64[8]``; None otherwise."""
    if isinstance(corners, np.ndarray):  # an older apriltag_msgs layout: float64[8]
        arr = np.asarray(corners, dtype=np.float64).reshape(-1)
        return arr.reshape(4, 2).copy() if arr.size == 8 else None
    if len(corners) != 4:
        return None
    return np.array([[c.x, c.y] for c in corners], dtype=np.float64)


def read_tag_detections(
    path: Path, topic: str
) -> Iterator[tuple[float, str, list[tuple[int, np.ndarray]]]]:
    """``(stamp s, frame_id, [(tag_id, corners_px 4x2)])`` per message, lazily.

    Types: :data:`TAG_DETECTION_TYPES` (``apriltags[]`` or ``detections[]``, each with ``id``
    and ``corners``). Corners are float64 pixels in the message's order; in TagSLAM's ROS1
    bags that is counter-clockwise seen facing the tag, from its bottom left: in the tag frame
    (x right, y up) ``(-s, -s), (s, -s), (s, s), (-s, s)`` for half-size ``s`` (checked by
    reprojecting the reference poses of test_1), i.e. OpenCV's order reversed. A detection
    with other than 4 corners is skipped; one warning per topic gives the count and first
    stamp. The stamp is the header's (the record time for a type without header).
    """
    for stamp, frame_id, found in read_tag_detections_hamming(path, topic):
        yield stamp, frame_id, [(tag_id, corners) for tag_id, corners, _ in found]


def read_tag_detections_hamming(
    path: Path, topic: str
) -> Iterator[tuple[float, str, list[tuple[int, np.ndarray, int]]]]:
    """:func:`read_tag_detections` with each detection's hamming distance (the bits its
    detector corrected: ``apriltag_msgs`` ``hamming``; 0 for a type without one):
    ``(stamp s, frame_id, [(tag_id, corners_px 4x2, hamming)])`` per message, lazily."""
    path = Path(path)
    skips = _Skips(path, topic, "detections with other than 4 corners")
    try:
        for _, t_ns, msg in _read(path, topic, TAG_DETECTION_TYPES):
            stamp, frame_id = _stamp_frame(msg, t_ns)
            tags = getattr(msg, "apriltags", None)
            if tags is None:
                tags = msg.detections
            out: list[tuple[int, np.ndarray, int]] = []
            for tag in tags:
                corners = _corners_px(tag.corners)
                if corners is None:
                    skips.add(stamp)
                    continue
                out.append((int(tag.id), corners, int(getattr(tag, "hamming", 0) or 0)))
            yield stamp, frame_id, out
    finally:
        skips.report()


# --------------------------------------------------------------------------------------------
# Images

# encoding -> (channels, bytes per channel)
_LAYOUTS: dict[str, tuple[int, int]] = {
    "mono8": (1, 1),
    "8uc1": (1, 1),
    "mono16": (1, 2),
    "16uc1": (1, 2),
    "bgr8": (3, 1),
    "rgb8": (3, 1),
    "8uc3": (3, 1),
    "bgra8": (4, 1),
    "rgba8": (4, 1),
    "8uc4": (4, 1),
    "bgr16": (3, 2),
    "rgb16": (3, 2),
    "bgra16": (4, 2),
    "rgba16": (4, 2),
    "bayer_rggb8": (1, 1),
    "bayer_bggr8": (1, 1),
    "bayer_gbrg8": (1, 1),
    "bayer_grbg8": (1, 1),
    "bayer_rggb16": (1, 2),
    "bayer_bggr16": (1, 2),
    "bayer_gbrg16": (1, 2),
    "bayer_grbg16": (1, 2),
    "yuv422": (2, 1),
    "uyvy": (2, 1),
    "yuyv": (2, 1),
    "yuv422_yuy2": (2, 1),
}


def _to_8bit(px: np.ndarray) -> np.ndarray:
    """16-bit to 8-bit by the right shift that fits the image's maximum into 8 bits.

    Shifting by 8 (cv_bridge) leaves 10- and 12-bit data stored in 16 bits nearly black;
    the shift keeps the ratio between grey levels, which is all the detector needs.
    """
    top = int(px.max()) if px.size else 0
    shift = max(0, top.bit_length() - 8)
    return (px >> shift).astype(np.uint8)


def _grey_from_image(msg: Any) -> tuple[np.ndarray | None, str | None]:

    enc = str(msg.encoding).strip().lower()
    layout = _LAYOUTS.get(enc)
    if layout is None:
        return None, f"unsupported encoding '{msg.encoding}'"
    ch, nbytes = layout
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h == 0 or w == 0:
        return None, f"empty {w}x{h} image"
    data = np.frombuffer(memoryview(msg.data), dtype=np.uint8)
    row = w * ch * nbytes
    if step < row or data.size < step * (h - 1) + row:
        return None, (
            f"{data.size} bytes of data are too few for a {w}x{h} {enc} image with step {step}"
        )
    if data.size < step * h:  # a last row without its padding
        data = np.concatenate([data, np.zeros(step * h - data.size, np.uint8)])
    rows = data[: step * h].reshape(h, step)[:, :row]
    if nbytes == 2:
        dt = np.dtype(">u2" if msg.is_bigendian else "<u2")
        px = _to_8bit(np.ascontiguousarray(rows).view(dt).astype(np.uint16)).reshape(h, w, ch)
    else:
        px = rows.reshape(h, w, ch)
    base = enc.rstrip("0123456789")  # rgb8 -> rgb, bayer_rggb16 -> bayer_rggb
    if ch == 1 and not base.startswith("bayer_"):
        return np.ascontiguousarray(px[:, :, 0]), None
    if base.startswith("bayer_"):
        # OpenCV names a Bayer pattern by the second row's 2nd-3rd pixels (as cv_bridge maps).
        code = {
            "bayer_rggb": cv2.COLOR_BayerBG2GRAY,
            "bayer_bggr": cv2.COLOR_BayerRG2GRAY,
            "bayer_gbrg": cv2.COLOR_BayerGR2GRAY,
            "bayer_grbg": cv2.COLOR_BayerGB2GRAY,
        }[base]
        return cv2.cvtColor(np.ascontiguousarray(px[:, :, 0]), code), None
    if ch == 2:  # 4:2:2, luma is every other byte
        luma = 1 if enc in ("yuv422", "uyvy") else 0
        return np.ascontiguousarray(px[:, :, luma]), None
    code = {
        "rgb": cv2.COLOR_RGB2GRAY,
        "bgr": cv2.COLOR_BGR2GRAY,
        "8uc": cv2.COLOR_BGR2GRAY if ch == 3 else cv2.COLOR_BGRA2GRAY,
        "rgba": cv2.COLOR_RGBA2GRAY,
        "bgra": cv2.COLOR_BGRA2GRAY,
    }[base]
    return cv2.cvtColor(np.ascontiguousarray(px), code), None


def _grey_from_compressed(msg: Any) -> tuple[np.ndarray | None, str | None]:

    data = np.frombuffer(memoryview(msg.data), dtype=np.uint8)
    fmt = str(msg.format) or "unknown format"
    if data.size == 0:
        return None, f"empty {fmt} payload"
    try:
        img = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
    except cv2.error as err:
        return None, f"cannot decode {data.size} bytes of {fmt}: {_one_line(err)}"
    if img is None:
        return None, f"cannot decode {data.size} bytes of {fmt}"
    if img.dtype != np.uint8:
        img = _to_8bit(img)
    return img, None


def iter_images(
    path: Path, topic: str
) -> Iterator[tuple[float, str, np.ndarray | None, str | None]]:
    """``(stamp s, frame_id, grey uint8 HxW or None, reason when None)`` per message, lazily.

    ``sensor_msgs/Image``: mono8/16, bgr8/rgb8(a), 16-bit colour, bayer_* (demosaiced),
    yuv422 (UYVY) and yuyv; 16-bit data is scaled to 8 bits by :func:`_to_8bit`.
    ``sensor_msgs/CompressedImage``: anything ``cv2.imdecode`` reads. An undecodable payload
    or unknown encoding yields ``None`` and a reason; the caller skips and counts it.
    """
    for conn, t_ns, msg in _read(Path(path), topic, IMAGE_TYPES + COMPRESSED_IMAGE_TYPES):
        stamp, frame_id = _stamp_frame(msg, t_ns)
        if _norm_type(conn.msgtype) in COMPRESSED_IMAGE_TYPES:
            img, reason = _grey_from_compressed(msg)
        else:
            img, reason = _grey_from_image(msg)
        yield stamp, frame_id, img, reason


def image_stamps(path: Path, topic: str) -> list[tuple[float, str]]:
    """``(stamp s, frame_id)`` of every image message on ``topic``, without decoding any image."""
    out = []
    for _, t_ns, msg in _read(Path(path), topic, IMAGE_TYPES + COMPRESSED_IMAGE_TYPES):
        out.append(_stamp_frame(msg, t_ns))
    return out


# --------------------------------------------------------------------------------------------
# Camera info, odometry, poses, transforms


def _field(msg: Any, *names: str) -> Any:
    for n in names:  # ROS1 CameraInfo has K, D; ROS2 has k, d
        if hasattr(msg, n):
            return getattr(msg, n)
    raise AttributeError(names[0])


def read_camera_infos(path: Path, topic: str) -> list[dict]:
    """The distinct contents of a CameraInfo topic, in order of first appearance.

    Each dict: ``width``, ``height`` (px), ``K`` (3x3), ``D`` (list, the message's order),
    ``distortion_model``, ``P`` (3x4), ``frame_id``, ``stamp`` (s, first message with these
    contents) and ``count`` (messages with them).
    """
    seen: dict[tuple, dict] = {}
    for _, t_ns, msg in _read(Path(path), topic, CAMERA_INFO_TYPES):
        stamp, frame_id = _stamp_frame(msg, t_ns)
        K = np.asarray(_field(msg, "k", "K"), dtype=np.float64).reshape(3, 3)
        D = [float(x) for x in np.asarray(_field(msg, "d", "D"), dtype=np.float64).reshape(-1)]
        P = np.asarray(_field(msg, "p", "P"), dtype=np.float64).reshape(3, 4)
        key = (
            int(msg.width),
            int(msg.height),
            tuple(K.flat),
            tuple(D),
            str(msg.distortion_model),
            tuple(P.flat),
            frame_id,
        )
        if key in seen:
            seen[key]["count"] += 1
            continue
        seen[key] = {
            "width": int(msg.width),
            "height": int(msg.height),
            "K": K,
            "D": D,
            "distortion_model": str(msg.distortion_model),
            "P": P,
            "frame_id": frame_id,
            "stamp": stamp,
            "count": 1,
        }
    return list(seen.values())


def _pose_messages(
    path: Path, topic: str, accepted: tuple[str, ...]
) -> tuple[list[float], list[np.ndarray], str, str]:
    skips = _Skips(path, topic, "poses with a zero quaternion")
    stamps: list[float] = []
    Ts: list[np.ndarray] = []
    frame_id = child = ""
    for _, t_ns, msg in _read(path, topic, accepted):
        stamp, frame = _stamp_frame(msg, t_ns)
        pose = msg.pose
        pose = getattr(pose, "pose", pose)  # PoseWithCovariance(Stamped), Odometry
        try:
            T = _pose_T(pose)
        except ValueError:
            skips.add(stamp)
            continue
        if not stamps:
            frame_id = frame
            child = _frame(getattr(msg, "child_frame_id", ""))
        stamps.append(stamp)
        Ts.append(T)
    skips.report()
    return stamps, Ts, frame_id, child


def read_odometry(path: Path, topic: str) -> tuple[np.ndarray, np.ndarray, str, str]:
    """``(stamps (N,), T_frame_child (N,4,4), frame_id, child_frame_id)`` of nav_msgs/Odometry.

    Stamps are strictly increasing: out-of-order messages are sorted and repeated stamps
    dropped (keeping the first), with a warning. The frame ids are the first message's
    (``child_frame_id`` may be empty: TagSLAM's own odometry leaves it so).
    """
    path = Path(path)
    stamps, Ts, frame_id, child = _pose_messages(path, topic, ODOMETRY_TYPES)
    t, T = _track(path, topic, stamps, Ts)
    return t, T, frame_id, child


def read_pose_track(path: Path, topic: str) -> tuple[np.ndarray, np.ndarray, str]:
    """``(stamps (N,), T_frame_body (N,4,4), frame_id)`` of a pose topic.

    Types: geometry_msgs PoseWithCovarianceStamped (e.g. ``/amcl_pose``), PoseStamped, or
    nav_msgs/Odometry. Stamps are made strictly increasing as in :func:`read_odometry`.
    """
    path = Path(path)
    stamps, Ts, frame_id, _ = _pose_messages(path, topic, POSE_TYPES)
    t, T = _track(path, topic, stamps, Ts)
    return t, T, frame_id


def read_transforms(path: Path, topic: str = "/tf") -> Iterator[tuple[float, str, str, np.ndarray]]:
    """``(stamp s, parent, child, T_parent_child)`` per transform, lazily.

    Types: tf2_msgs/msg/TFMessage, tf/msg/tfMessage (ROS1). The stamp is each transform's own
    header stamp. Transforms with a zero quaternion are skipped with one warning.
    """
    path = Path(path)
    skips = _Skips(path, topic, "transforms with a zero quaternion")
    try:
        for _, _, msg in _read(path, topic, TF_TYPES):
            for tf in msg.transforms:
                stamp = _time(tf.header.stamp)
                try:
                    T = _transform_T(tf.transform)
                except ValueError:
                    skips.add(stamp)
                    continue
                yield stamp, _frame(tf.header.frame_id), _frame(tf.child_frame_id), T
    finally:
        skips.report()


def read_static_transforms(path: Path) -> dict[tuple[str, str], np.ndarray]:
    """``{(parent, child): T_parent_child}`` from the bag's tf_static topics, last value wins.

    A bag without a tf_static topic has no static transforms: the result is empty.
    """
    path = Path(path)
    topics = [t.topic for t in inspect_bag(path).by_role("tf_static")]
    out: dict[tuple[str, str], np.ndarray] = {}
    for topic in topics:
        for _, parent, child, T in read_transforms(path, topic):
            out[(parent, child)] = T
    return out


__all__: list[str] = [
    "ROLES",
    "BagInfo",
    "TopicInfo",
    "format_bag_info",
    "inspect_bag",
    "is_bag",
    "iter_images",
    "read_camera_infos",
    "read_odometry",
    "read_pose_track",
    "read_static_transforms",
    "read_tag_detections",
    "read_tag_detections_hamming",
    "read_transforms",
]
