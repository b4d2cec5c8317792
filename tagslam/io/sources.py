"""Input stage: any recording tagslam optimizes, opened as one
:class:`~tagslam.core.records.Sequence`.

    tagslam sequence folder (sequence.yaml)       -> tagslam.io.sequence.read_sequence
    TagSLAM setup folder (tagslam.yaml + a bag)   -> tagslam.io.tagslam_setup + the bag's detections
    ROS1 .bag, ROS2 bag folder, .mcap             -> tag detection topics, else image topics
    folder of images                              -> images (stamps: stamps.csv, names, frame rate)
    video file                                    -> its frames, decoded by OpenCV

An image folder or a video needs ``--camera`` (a calibration file). Image stamps come from a
``stamps.csv`` (``image,stamp``) in the folder, else from the file names when each holds a
number that looks like a time (>= 1e9: seconds; >= 1e15: nanoseconds), else from
``input.frame_rate`` (10 Hz when unset) in natural name order. A video's stamps are its frame
index over its frame rate (``input.frame_rate`` overrides the file's).

No ROS is needed: bags are read with ``rosbags`` (:mod:`tagslam.io.bags`). What is read is set
by ``input:`` in the config (:class:`~tagslam.core.config.InputConfig`); ``tagslam inspect`` says
what the automatic choices would be.

Frames: the messages of several cameras whose stamps agree (exactly, or within
``input.sync_tolerance_s``) are one frame, so a rig's cameras share one robot pose.
Cameras: a calibration file (``--camera``: Kalibr, TagSLAM, ROS camera_info, OpenCV; its
``rostopic``/``tagtopic`` match it to topics), else the bag's CameraInfo on the topic's
namespace. ``T_robot_cam``: the TagSLAM setup's camera_poses.yaml, else /tf_static from
``input.robot_frame`` to the messages' frame_id, else the calibration file's chain (the first
camera is the robot frame).
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import re
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from tagslam.core.camera import CameraModel
from tagslam.core.config import Config, InputConfig, load_config
from tagslam.core.corner_orders import order_for, to_opencv
from tagslam.core.errors import CalibrationError, DetectionError, SequenceError
from tagslam.core.families import check_family, family_size
from tagslam.core.geometry import inv_T
from tagslam.core.records import Detection, FrameInfo, Odometry, Sequence, TagSpec
from tagslam.io.bags import (
    format_bag_info,
    image_stamps,
    inspect_bag,
    is_bag,
    iter_images,
    read_camera_infos,
    read_odometry,
    read_pose_track,
    read_static_transforms,
    read_tag_detections,
    read_tag_detections_hamming,
)
from tagslam.io.calibration import (
    camera_from_matrix_txt,
    read_calibration,
    read_calibration_details,
)
from tagslam.io.formats import parse_float, read_csv
from tagslam.io.images import read_gray
from tagslam.io.sequence import read_sequence
from tagslam.io.tagslam_odometry import paired_odometry
from tagslam.io.tagslam_settings import describe, format_findings
from tagslam.io.tagslam_setup import (
    TagslamSetup,
    is_tagslam_setup,
    read_tagslam_setup,
    select_detections,
)

log = logging.getLogger(__name__)

DEFAULT_FAMILY = "tag36h11"
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp"}
VIDEO_SUFFIXES = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg"}
DEFAULT_FRAME_RATE = 10.0


@dataclasses.dataclass(frozen=True)
class SourceOptions:
    """What the command line adds for recordings without their own description."""

    camera: Path | None = None  # a calibration file
    family: str | None = None
    tag_size: float | None = None
    uncalibrated: bool = False  # images and videos without --camera: a stand-in (detection only)


def open_source(
    path: Path, cfg: Config, options: SourceOptions | None = None
) -> tuple[Sequence, dict[str, Any]]:
    """The sequence at ``path`` (any kind above) and the config a TagSLAM setup brings
    (``{}`` for the others), to be merged under the user's own."""

    options = options or SourceOptions()
    path = Path(path)
    if not path.exists():
        raise SequenceError(f"{path}: not found")
    own = "sequence.yaml" if (path / "sequence.yaml").is_file() else "cameras.yaml"
    if options.camera is not None and (own == "sequence.yaml" or is_tagslam_setup(path)):
        # a folder that describes its cameras would ignore --camera: refused, not ignored
        # (tests/test_tagslam_setup_errors.py; --family is honoured by detect there)
        raise SequenceError(
            f"{path}: its cameras are in its {own}; --camera {options.camera} is for recordings "
            "only (a bag, a video, images)"
        )
    if path.is_dir() and (path / "sequence.yaml").is_file():
        return read_sequence(path), {}
    if is_tagslam_setup(path):
        setup = read_tagslam_setup(path, allow_unsupported=cfg.input.allow_unsupported)
        return sequence_from_bag(setup.bag, cfg, options, setup=setup), setup.config
    if is_bag(path):
        return sequence_from_bag(path, cfg, options), {}
    if path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES:
        return sequence_from_video(path, cfg, options), {}
    if path.is_dir() and image_files(path):
        return sequence_from_images(path, cfg, options), {}
    if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES:
        return sequence_from_images(path, cfg, options), {}
    if path.is_dir():
        raise SequenceError(
            f"{path}: no sequence.yaml, tagslam.yaml or bag here (expected a tagslam sequence "
            "folder, a TagSLAM setup folder or a ROS2 bag folder)"
        )
    raise SequenceError(
        f"{path}: not a sequence tagslam reads (a ROS1 .bag, an .mcap file, a video "
        f"({', '.join(sorted(VIDEO_SUFFIXES))}), or a folder)"
    )


# --- bags ---------------------------------------------------------------------------------------


def _source_id(path: Path, topics: list[str]) -> str:
    parts = []
    for p in sorted(Path(path).rglob("*")) if Path(path).is_dir() else [Path(path)]:
        if p.is_file():
            st = p.stat()
            parts.append(f"{p.name}:{st.st_size}:{st.st_mtime_ns}")
    return hashlib.sha1(("|".join(parts) + "|" + ",".join(topics)).encode()).hexdigest()[:16]


def _namespace(topic: str) -> str:
    return topic.rsplit("/", 1)[0] if topic.count("/") > 1 else ""


def _cameras_for_topics(
    bag: Path, topics: list[str], info: Any, cfg: Config, options: SourceOptions, setup: Any
) -> dict[str, CameraModel]:
    """topic -> camera, each with its T_robot_cam (see the module docstring)."""

    if setup is not None:
        by_topic = {t: c for c in setup.cameras for n, t in setup.tag_topics.items() if n == c.name}
        return {t: by_topic[t] for t in topics if t in by_topic}
    out: dict[str, CameraModel] = {}
    if options.camera is not None:
        calib = read_calibration_details(options.camera)
        for t in topics:
            match = [c for c in calib.values() if t in (c.tag_topic, c.image_topic)]
            if not match and len(calib) == 1 and len(topics) == 1:
                match = list(calib.values())
            if not match:
                raise CalibrationError(
                    f"{options.camera}: no camera for topic {t} (match one by 'rostopic' or "
                    f"'tagtopic'; cameras: {', '.join(calib)})"
                )
            out[t] = match[0].camera
    else:
        infos = {ti.topic for ti in info.by_role("camera_info")}
        for t in topics:
            ns = _namespace(t)
            candidates = [i for i in infos if _namespace(i) == ns] or (
                [next(iter(infos))] if len(infos) == 1 and len(topics) == 1 else []
            )
            if not candidates:
                raise CalibrationError(
                    f"{bag}: no calibration for topic {t}: give --camera FILE, or record its "
                    f"CameraInfo ({ns or '/'}/camera_info)"
                )
            ci = read_camera_infos(bag, candidates[0])
            if not ci:
                raise CalibrationError(f"{bag}: topic {candidates[0]} has no CameraInfo message")
            out[t] = camera_from_camera_info(
                ci[0],
                name=(ns.strip("/").replace("/", "_") or "cam0"),
                where=f"{bag} {candidates[0]}",
            )
    static = read_static_transforms(bag) if info.by_role("tf_static") else {}
    if static:
        for t, cam in list(out.items()):
            frame = _first_frame_id(bag, t)
            key = (cfg.input.robot_frame, frame)
            if key in static:
                out[t] = dataclasses.replace(cam, T_robot_cam=static[key])
            elif frame:
                log.warning(
                    "%s: no /tf_static %s -> %s for topic %s: using the calibration's T_robot_cam",
                    bag,
                    *key,
                    t,
                )
    names = [c.name for c in out.values()]
    if len(set(names)) != len(names):  # one calibration entry used for two topics: name by topic
        out = {
            t: dataclasses.replace(c, name=(_namespace(t).strip("/").replace("/", "_") or c.name))
            for t, c in out.items()
        }
    return out


def _first_frame_id(bag: Path, topic: str) -> str:

    for _, frame_id, _ in read_tag_detections(bag, topic):
        return frame_id
    return ""


def camera_from_camera_info(ci: dict[str, Any], name: str, where: str) -> CameraModel:
    """A CameraModel from :func:`tagslam.io.bags.read_camera_infos`' dict."""
    model = str(ci.get("distortion_model") or "plumb_bob")
    if model in ("plumb_bob", "radtan", ""):
        model, d = "radtan", list(ci["D"])[:5] or [0.0] * 5
        d += [0.0] * (5 - len(d)) if len(d) < 4 else []
    elif model in ("equidistant", "fisheye", "kannala_brandt"):
        model, d = "equidistant", list(ci["D"])[:4]
    else:
        raise CalibrationError(
            f"{where}: CameraInfo distortion_model '{model}' is not supported "
            "(plumb_bob, equidistant)"
        )
    K = np.asarray(ci["K"], float).reshape(3, 3)
    try:
        return CameraModel(
            name=name,
            width=int(ci["width"]),
            height=int(ci["height"]),
            fx=K[0, 0],
            fy=K[1, 1],
            cx=K[0, 2],
            cy=K[1, 2],
            distortion=tuple(d),
            distortion_model=model,
        )
    except CalibrationError as exc:
        raise CalibrationError(f"{where}: {exc}") from None


def group_stamps(stamps: list[float], tolerance_s: float) -> list[list[int]]:
    """Indices of ``stamps`` grouped into frames: equal stamps, or a run of stamps each within
    ``tolerance_s`` of the group's first (0: exact equality, to the nanosecond)."""
    order = np.argsort(np.asarray(stamps), kind="stable")
    groups: list[list[int]] = []
    t0 = None
    for i in order:
        t = stamps[i]
        if t0 is not None and t - t0 <= max(tolerance_s, 5e-10):
            groups[-1].append(int(i))
        else:
            groups.append([int(i)])
            t0 = t
    return groups


def sequence_from_bag(
    bag: Path, cfg: Config, options: SourceOptions, setup: Any = None
) -> Sequence:
    """A sequence from a bag: its tag detection topics (or its images), odometry, baselines."""

    info = inspect_bag(bag)
    tag_topics = _tag_topics(bag, info, cfg.input, setup)
    if not tag_topics:
        image_topics = _image_topics(bag, info, cfg.input)
        return _sequence_from_bag_images(bag, info, image_topics, cfg, options, setup)

    cameras = _cameras_for_topics(bag, tag_topics, info, cfg, options, setup)
    tag_topics = [t for t in tag_topics if t in cameras]
    spec = _tagspec(options)
    if setup is not None:
        msgs = _setup_detection_messages(bag, info, tag_topics, cfg.input.corner_order, setup)
    else:
        msgs = _detection_messages(bag, info, tag_topics, cfg.input.corner_order)
    tolerance = cfg.input.sync_tolerance_s or (setup.sync_tolerance_s if setup else 0.0)
    if setup is not None and cfg.input.tagslam_sync:
        msgs = tagslam_synced(bag, msgs, tag_topics, tolerance, setup.sync_tolerance_s > 0)
    # a TagSLAM setup's ids are TagSLAM's (any family, even several: test_24's circle boards
    # are ids 2080-2113), so they are not checked against the family
    frames, detections = _detection_frames(bag, msgs, cameras, spec, tolerance, setup is None)
    cams = tuple({cameras[t].name: cameras[t] for t in tag_topics}.values())
    odometry = _odometry(bag, info, cfg, setup)
    if odometry is not None and setup is not None and cfg.input.tagslam_odometry_pairing:
        odometry = paired_odometry(np.array([f.stamp for f in frames]), odometry)
    if odometry is None and setup is not None and setup.fake_odometry and len(frames) > 1:
        # TagSLAM's fake odometry: the rig at rest between every two frames (its sigmas are
        # the setup's odometry config)
        stamps = np.array([f.stamp for f in frames])
        odometry = Odometry(stamps, np.tile(np.eye(4), (len(frames), 1, 1)))
    return Sequence(
        root=Path(bag),
        name=setup.root.name
        if setup is not None
        else (Path(bag).stem if Path(bag).is_file() else Path(bag).name),
        camera=cams[0],
        cameras=cams,
        tags=spec,
        frames=tuple(frames),
        frame_rate=_rate(frames),
        odometry=odometry,
        detections=detections,
        baselines=_baselines(bag, info, cfg),
        source_id=_source_id(bag, tag_topics),
        setup_root=setup.root if setup is not None else None,
    )


def _topic_listing(info: Any) -> str:
    return ", ".join(f"{t.topic} ({t.msgtype})" for t in info.topics) or "no topics"


def _tag_topics(bag: Path, info: Any, inp: InputConfig, setup: Any) -> list[str]:
    """The detection topics to read: ``input.tag_topics``, else the setup's, else every
    tag-detection topic of the bag (maybe none); a named topic the bag lacks is an error."""
    tag_topics = (
        list(inp.tag_topics)
        or (list(setup.tag_topics.values()) if setup else [])
        or [t.topic for t in info.by_role("tag_detections")]
    )
    have = {t.topic for t in info.topics}
    for t in tag_topics:
        if t not in have:
            raise SequenceError(
                f"{bag}: no tag detection topic '{t}'; it has: {_topic_listing(info)}"
            )
    return tag_topics


def _image_topics(bag: Path, info: Any, inp: InputConfig) -> list[str]:
    """The image topics to detect in: ``input.image_topics``, else every image topic."""
    image_topics = list(inp.image_topics) or [
        t.topic for t in info.by_role("image") + info.by_role("compressed_image")
    ]
    if not image_topics:
        raise SequenceError(
            f"{bag}: no tag detection or image topic to use; it has: {_topic_listing(info)}"
        )
    return image_topics


# One detection message: (stamp s, topic, [(tag id, 4x2 corners in OpenCV's order)]).
_TagMessage = tuple[float, str, list[tuple[int, np.ndarray]]]


def _detection_messages(
    bag: Path, info: Any, tag_topics: list[str], corner_order: str
) -> list[_TagMessage]:
    """Every message of the detection topics, corners put in OpenCV's order, topic by topic."""
    msgtype = {t.topic: t.msgtype for t in info.topics}
    msgs: list[_TagMessage] = []
    for t in tag_topics:
        order = order_for(corner_order, msgtype[t])
        for stamp, _, found in read_tag_detections(bag, t):
            msgs.append((stamp, t, [(i, to_opencv(c, order)) for i, c in found]))
    if not msgs:
        raise SequenceError(
            f"{bag}: the tag detection topics {', '.join(tag_topics)} have no messages"
        )
    return msgs


def _setup_detection_messages(
    bag: Path, info: Any, tag_topics: list[str], corner_order: str, setup: TagslamSetup
) -> list[_TagMessage]:
    """:func:`_detection_messages` of a TagSLAM setup, each message through
    :func:`~tagslam.io.tagslam_setup.select_detections` at its own stamp (the hamming filter,
    squash, the id remaps, without a default_body the ids no body lists dropped), counted in one
    info line."""
    msgtype = {t.topic: t.msgtype for t in info.topics}
    camera_of = {t: n for n, t in setup.tag_topics.items()}
    counts: dict[str, int] = {}
    msgs: list[_TagMessage] = []
    for t in tag_topics:
        order = order_for(corner_order, msgtype[t])
        for stamp, _, found in read_tag_detections_hamming(bag, t):
            kept = select_detections(setup, camera_of.get(t, ""), stamp, found, counts)
            msgs.append((stamp, t, [(i, to_opencv(c, order)) for i, c in kept]))
    if not msgs:
        raise SequenceError(
            f"{bag}: the tag detection topics {', '.join(tag_topics)} have no messages"
        )
    if counts:
        what = {
            "hamming": f"above max_hamming_distance {setup.max_hamming} dropped",
            "remapped": "remapped (tag_id_remap)",
            "squashed": "dropped by squash",
            "unlisted": "of ids no body lists dropped (no default_body)",
        }
        log.info(
            "%s: detections %s",
            setup.root,
            ", ".join(f"{what[k]}: {n}" for k, n in sorted(counts.items())),
        )
    return msgs


def tagslam_synced(
    bag: Path,
    msgs: list[_TagMessage],
    tag_topics: list[str],
    tolerance_s: float,
    approximate: bool = False,
) -> list[_TagMessage]:
    """``input.tagslam_sync``: the messages of the frames (:func:`group_stamps`) that hold a
    message of every one of ``tag_topics``, as TagSLAM's exact-time synchroniser hands it only
    such sets (``tagslam.cpp`` ``subscribe``); the others are dropped with one info line
    (``tests/test_tagslam_sync.py``). With ``approximate`` (the setup's
    ``use_approximate_sync``) every message is kept, with a warning: ROS's approximate-time
    policy makes a set of one message of each topic by their span, however wide, which these
    frames do not model (test_21: 367 of its 495 frames would be kept, 111 of the 174
    TagSLAM placed)."""
    if approximate:
        log.warning(
            "%s: input.tagslam_sync: the setup uses use_approximate_sync, whose sets tagslam "
            "does not model; every frame is kept",
            bag,
        )
        return msgs
    need = set(tag_topics)
    groups = group_stamps([m[0] for m in msgs], tolerance_s)
    full = [g for g in groups if {msgs[i][1] for i in g} >= need]
    if not full:
        # nothing to solve: an error, not an empty result (tests/test_tagslam_sync.py)
        counts = {t: sum(m[1] == t for m in msgs) for t in tag_topics}
        raise SequenceError(
            f"{bag}: input.tagslam_sync: none of its {len(groups)} frames has a message of "
            f"every tag topic ({', '.join(f'{t}: {n}' for t, n in counts.items())} messages); "
            "TagSLAM's synchroniser would process no frame (leave input.tagslam_sync off)"
        )
    kept = sorted(i for g in full for i in g)
    dropped = sum(len(m[2]) for m in msgs) - sum(len(msgs[i][2]) for i in kept)
    log.info(
        "%s: input.tagslam_sync: %d of %d frames have a message of every tag topic; the other "
        "%d (%d detections) are left out, as TagSLAM's synchroniser leaves them",
        bag,
        len(full),
        len(groups),
        len(groups) - len(full),
        dropped,
    )
    return [msgs[i] for i in kept]


def _detection_frames(
    bag: Path,
    msgs: list[_TagMessage],
    cameras: dict[str, CameraModel],
    spec: TagSpec,
    sync_tolerance_s: float,
    check_ids: bool = True,
) -> tuple[list[FrameInfo], dict[int, list[Detection]]]:
    """Frames (messages whose stamps agree, see :func:`group_stamps`) and their detections.

    Ids outside the family are skipped with one warning (with ``check_ids``; without, only
    negative ids); a malformed detection is skipped with a warning naming its topic.
    """
    n_ids = family_size(spec.family) if check_ids else 2**31
    groups = group_stamps([m[0] for m in msgs], sync_tolerance_s)
    frames: list[FrameInfo] = []
    detections: dict[int, list[Detection]] = {}
    bad_ids: dict[int, int] = {}
    for k, g in enumerate(groups):
        frames.append(FrameInfo(k, msgs[g[0]][0]))
        dets: list[Detection] = []
        for i in g:
            _, topic, found = msgs[i]
            for tag_id, corners in found:
                if not 0 <= tag_id < n_ids:
                    bad_ids[tag_id] = bad_ids.get(tag_id, 0) + 1
                    continue
                try:
                    dets.append(Detection(k, tag_id, corners, cameras[topic].name))
                except DetectionError as exc:
                    log.warning("%s %s: %s, skipped", bag, topic, exc)
        detections[k] = dets
    if bad_ids:
        log.warning(
            "%s: detections of ids not in %s (%d ids) skipped: %s",
            bag,
            spec.family,
            n_ids,
            ", ".join(f"{i} ({n}x)" for i, n in sorted(bad_ids.items())),
        )
    return frames, detections


def _tagspec(options: SourceOptions) -> TagSpec:
    """A recording's tags: ``--family`` (default tag36h11) and ``--tag-size`` (0: unknown, which
    observation refuses by name unless the config's ``tags.size`` sets it)."""

    return TagSpec(check_family(options.family or DEFAULT_FAMILY), options.tag_size or 0.0)


def _rate(frames: list[FrameInfo]) -> float:
    if len(frames) < 2:
        return 10.0
    span = frames[-1].stamp - frames[0].stamp
    return (len(frames) - 1) / span if span > 0 else 10.0


def _odometry(bag: Path, info: Any, cfg: Config, setup: Any) -> Odometry | None:

    inp = cfg.input
    bodies = {b.odometry_topic for b in cfg.bodies.moving if b.odometry_topic}
    topics = [t.topic for t in info.by_role("odometry")]
    topic = inp.odometry_topic
    if topic is None:  # a moving body's odometry is never the rig's by default
        topics = [t for t in topics if t not in bodies]
    if topic == "":
        return None
    if topic is None and setup is not None:  # a TagSLAM setup: its rig's odom_topic or none
        if not setup.odometry_topic:
            return None
        topic = setup.odometry_topic
    if topic is None:
        topic = topics[0] if len(topics) == 1 else None
        if topic is None:
            if len(topics) > 1:
                log.warning(
                    "%s: several odometry topics (%s): set input.odometry_topic to use one",
                    bag,
                    ", ".join(topics),
                )
            return None
    if topic not in topics:
        raise SequenceError(
            f"{bag}: no odometry topic '{topic}'; odometry topics: {', '.join(topics) or 'none'}"
        )
    stamps, T_odom_child, _, child = read_odometry(bag, topic)
    if setup is not None:
        T_robot_child = setup.T_robot_odombody
    else:
        static = read_static_transforms(bag) if info.by_role("tf_static") else {}
        T_robot_child = static.get((inp.robot_frame, child), np.eye(4))
    T_odom_robot = T_odom_child @ inv_T(T_robot_child)
    return Odometry(stamps, T_odom_robot)


def _baselines(bag: Path, info: Any, cfg: Config) -> dict[str, tuple[np.ndarray, np.ndarray]]:

    topics = cfg.input.baseline_topics
    if topics is None:
        topics = [t.topic for t in info.by_role("pose")]
    out = {}
    for t in topics:
        stamps, T, _ = read_pose_track(bag, t)
        if len(stamps):
            out[t.strip("/").replace("/", "_")] = (stamps, T)
    return out


def _sequence_from_bag_images(
    bag: Path, info: Any, topics: list[str], cfg: Config, options: SourceOptions, setup: Any
) -> Sequence:
    """A bag's image topics, detected by tagslam (streamed: no image is written to disk)."""

    have = {t.topic for t in info.topics}
    for t in topics:
        if t not in have:
            listing = ", ".join(f"{x.topic} ({x.msgtype})" for x in info.topics)
            raise SequenceError(f"{bag}: no image topic '{t}'; it has: {listing}")
    cameras = _cameras_for_topics(bag, topics, info, cfg, options, setup)
    stamps = [(st, t) for t in topics for st, _ in image_stamps(bag, t)]
    if not stamps:
        raise SequenceError(f"{bag}: the image topics {', '.join(topics)} have no messages")
    groups = group_stamps([st for st, _ in stamps], cfg.input.sync_tolerance_s)
    frame_of: dict[tuple[str, int], int] = {}  # (topic, message index on it) -> frame
    index_on_topic: list[int] = []
    counters: dict[str, int] = {}
    for _, t in stamps:
        index_on_topic.append(counters.get(t, 0))
        counters[t] = counters.get(t, 0) + 1
    frames = []
    for k, g in enumerate(groups):
        frames.append(FrameInfo(k, stamps[g[0]][0]))
        for i in g:
            frame_of[(stamps[i][1], index_on_topic[i])] = k

    def stream():
        for t in topics:
            cam = cameras[t]
            for n, (_, _, img, why) in enumerate(iter_images(bag, t)):
                if img is not None and img.shape[:2] != (cam.height, cam.width):
                    raise CalibrationError(
                        f"{bag} {t}: images are {img.shape[1]}x{img.shape[0]} but camera "
                        f"{cam.name} is calibrated for {cam.width}x{cam.height}"
                    )
                yield frame_of[(t, n)], cam.name, img, why or ""

    cams = tuple({cameras[t].name: cameras[t] for t in topics}.values())
    yielded = [frame_of[(t, n)] for t in topics for n in range(counters.get(t, 0))]
    return Sequence(
        root=Path(bag),
        name=Path(bag).stem if Path(bag).is_file() else Path(bag).name,
        camera=cams[0],
        cameras=cams,
        tags=_tagspec(options),
        frames=tuple(frames),
        frame_rate=_rate(frames),
        odometry=_odometry(bag, info, cfg, setup),
        baselines=_baselines(bag, info, cfg),
        image_stream=stream,
        image_count=len(stamps),
        image_stream_in_order=yielded == sorted(yielded),
        source_id=_source_id(bag, topics),
        setup_root=setup.root if setup is not None else None,
    )


# --- image folders and videos -------------------------------------------------------------------


def _natural_key(p: Path) -> list[Any]:

    return [int(x) if x.isdigit() else x for x in re.split(r"(\d+)", p.name)]


def image_files(folder: Path) -> list[Path]:
    """The images of a folder (by suffix), in natural name order (img2 before img10)."""
    return sorted(
        (p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=_natural_key
    )


def _image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file or of a video's frames."""
    if path.suffix.lower() in VIDEO_SUFFIXES:
        cap = cv2.VideoCapture(str(path))
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        cap.release()
        if w <= 0 or h <= 0:
            raise SequenceError(f"{path}: OpenCV cannot open this video")
        return w, h
    img, why = read_gray(path)
    if img is None:
        raise SequenceError(f"{path}: cannot read it ({why})")
    return img.shape[1], img.shape[0]


def uncalibrated_camera(path: Path) -> CameraModel:
    """A stand-in camera for detection alone (``tagslam detect``): the image size of ``path``
    (an image or a video), a focal length of the width, no distortion. Poses need a real one."""
    w, h = _image_size(path)
    return CameraModel("uncalibrated", w, h, float(w), float(w), (w - 1) / 2, (h - 1) / 2)


def _camera_for_images(
    options: SourceOptions, where: Path, first_image: Path | None = None
) -> CameraModel:
    """The one camera of ``--camera``; a plain-text 3x3 K is accepted too, sized by the first
    image. Without ``--camera``, with ``options.uncalibrated``, a stand-in
    (:func:`uncalibrated_camera`)."""
    if options.camera is None:
        if options.uncalibrated:
            return uncalibrated_camera(first_image or where)
        raise CalibrationError(f"{where}: images need a calibration: give --camera FILE")

    if first_image is not None and _is_matrix_txt(Path(options.camera)):
        img, why = read_gray(first_image)
        if img is None:
            raise SequenceError(f"{first_image}: cannot read it to size the camera ({why})")
        log.info(
            "%s: a bare K, no distortion; image size %dx%d from %s",
            options.camera,
            img.shape[1],
            img.shape[0],
            first_image.name,
        )
        return camera_from_matrix_txt(Path(options.camera), img.shape[1], img.shape[0])
    cams = read_calibration(options.camera)
    if len(cams) != 1:
        raise CalibrationError(
            f"{options.camera}: holds {len(cams)} cameras ({', '.join(cams)}); give a file with one"
        )
    return next(iter(cams.values()))


def _is_matrix_txt(path: Path) -> bool:
    try:
        vals = path.read_text(encoding="utf-8").split()
        [float(v) for v in vals]
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    return len(vals) == 9


def _stamps_from_names(files: list[Path]) -> np.ndarray | None:

    nums = []
    for f in files:
        found = re.findall(r"\d+(?:\.\d+)?", f.stem)
        if not found:
            return None
        nums.append(float(max(found, key=len)))
    a = np.array(nums)
    if len(a) < 2 or np.any(np.diff(a) <= 0) or a.min() < 1e9:
        return None
    return a * 1e-9 if a.min() >= 1e15 else a


def sequence_from_images(folder: Path, cfg: Config, options: SourceOptions) -> Sequence:
    """An image folder (see the module docstring for its stamps), or one image file."""

    files = [folder] if Path(folder).is_file() else image_files(folder)
    camera = _camera_for_images(options, folder, files[0])
    stamps_csv = folder / "stamps.csv"
    if len(files) == 1:
        stamps, how = np.zeros(1), "one image"
    elif stamps_csv.is_file():
        rows = read_csv(stamps_csv, ["image", "stamp"])
        by_name = {
            r["image"]: parse_float(r["stamp"], stamps_csv, i, "stamp")
            for i, r in enumerate(rows, start=2)
        }
        missing = [f.name for f in files if f.name not in by_name]
        if missing:
            raise SequenceError(
                f"{stamps_csv}: no stamp for {missing[0]} ({len(missing)} image(s) without one)"
            )
        pairs = sorted(((by_name[f.name], f) for f in files), key=lambda x: x[0])
        stamps, files = np.array([p[0] for p in pairs]), [p[1] for p in pairs]
        how = "stamps.csv"
    else:
        from_names = _stamps_from_names(files)
        if from_names is not None:
            stamps, how = from_names, "file names"
        else:
            rate = cfg.input.frame_rate or DEFAULT_FRAME_RATE
            stamps, how = np.arange(len(files)) / rate, f"{rate:g} Hz"
    log.info("%s: %d images, stamps from %s", folder, len(files), how)
    frames = tuple(FrameInfo(i, float(t), f) for i, (t, f) in enumerate(zip(stamps, files)))
    return Sequence(
        root=Path(folder),
        name=Path(folder).stem if Path(folder).is_file() else Path(folder).name,
        camera=camera,
        tags=_tagspec(options),
        frames=frames,
        frame_rate=_rate(list(frames)),
    )


def sequence_from_video(video: Path, cfg: Config, options: SourceOptions) -> Sequence:
    """A video file, decoded by OpenCV; frames that do not decode are skipped and counted."""

    camera = _camera_for_images(options, video)
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise SequenceError(f"{video}: OpenCV cannot open this video")
    fps = cfg.input.frame_rate or float(cap.get(cv2.CAP_PROP_FPS) or 0.0) or DEFAULT_FRAME_RATE
    n = 0
    while cap.grab():  # count without decoding: the container's frame count can be wrong
        n += 1
    cap.release()
    if n == 0:
        raise SequenceError(f"{video}: no frame could be read")
    frames = tuple(FrameInfo(i, i / fps) for i in range(n))

    def stream():
        cap = cv2.VideoCapture(str(video))
        try:
            for i in range(n):
                ok, img = cap.read()
                if not ok or img is None:
                    yield i, "", None, "frame did not decode"
                    continue
                grey = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
                if grey.shape[:2] != (camera.height, camera.width):
                    raise CalibrationError(
                        f"{video}: frames are {grey.shape[1]}x{grey.shape[0]} but camera "
                        f"{camera.name} is calibrated for {camera.width}x{camera.height}"
                    )
                yield i, "", grey, ""
        finally:
            cap.release()

    return Sequence(
        root=Path(video),
        name=Path(video).stem,
        camera=camera,
        tags=_tagspec(options),
        frames=frames,
        frame_rate=fps,
        image_stream=stream,
        image_count=n,
        source_id=_source_id(video, [f"fps={fps}"]),
    )


# --- inspect ------------------------------------------------------------------------------------


def _board_lines(setup: TagslamSetup) -> list[str]:
    """``inspect``: the boards whose pose tagslam estimates (tags.boards), one line."""
    boards = setup.config["tags"].get("boards") or []
    if not boards:
        return []
    parts = []
    for b in boards:
        ids = [int(t["id"]) for t in b["tags"]]
        contiguous = len(ids) > 1 and ids == list(range(ids[0], ids[-1] + 1))
        span = f", {ids[0]}-{ids[-1]}" if contiguous else ""
        parts.append(f"{b['name']} ({len(ids)} tag{'s' if len(ids) > 1 else ''}{span})")
    return [f"  boards, pose estimated: {', '.join(parts)}"]


def _setup_lines(setup: TagslamSetup, allow_unsupported: bool) -> list[str]:
    """``inspect`` of a TagSLAM setup: what tagslam takes, every setting present with its
    status, and what is not implemented."""
    known = setup.config["tags"]["known"]
    cams = ", ".join(
        f"{c.name} ({c.width}x{c.height}, {c.distortion_model}) <- {setup.tag_topics[c.name]}"
        for c in setup.cameras
    )
    lines = [
        f"TagSLAM setup {setup.root}: bag {setup.bag.name}",
        f"  cameras: {cams}",
        f"  known tags: {', '.join(str(k['id']) for k in known) or 'none'}; default tag size "
        f"{setup.config['tags'].get('size', '-')} m; "
        f"odometry: {setup.odometry_topic or 'none'}",
        *_board_lines(setup),
        "  settings (key = value  [status] what tagslam does with it):",
        *describe(setup.docs, setup.assessment),
    ]
    if setup.findings:
        found = format_findings(setup.root, list(setup.findings))
        lines.append(f"  not implemented: {found}")
        lines.append(
            "  with --allow-unsupported tagslam runs without them"
            if allow_unsupported
            else "  optimize and localize stop here; rerun with --allow-unsupported to run "
            "without them (what follows is what tagslam would then use)"
        )
    return [*lines, ""]


def _is_images_or_video(path: Path) -> bool:
    suffix = path.suffix.lower()
    if path.is_file():
        return suffix in IMAGE_SUFFIXES or suffix in VIDEO_SUFFIXES
    return path.is_dir() and bool(image_files(path))


def _images_lines(path: Path, cfg: Config) -> str:
    """``inspect`` of an image folder, an image or a video: what it holds, what it needs."""
    if path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES:
        seq = sequence_from_video(path, cfg, SourceOptions(uncalibrated=True))
        head = f"video {path}: {len(seq.frames)} frames at {seq.frame_rate:g} Hz"
    else:
        seq = sequence_from_images(path, cfg, SourceOptions(uncalibrated=True))
        files = [f.image for f in seq.frames if f.image is not None]
        kinds = ", ".join(sorted({f.suffix.lower() for f in files}))
        what = f"image {path}" if path.is_file() else f"image folder {path}: {len(files)} images"
        head = f"{what} ({kinds})"
        if len(files) > 1:
            head += f", {seq.frame_rate:.3g} Hz"
    return "\n".join(
        [
            f"{head}; the first is {seq.camera.width}x{seq.camera.height}",
            "  no calibration, tag family or size in it: optimize and localize need --camera FILE "
            "(and --family, --tag-size unless tag36h11 and tags.size);",
            "  tagslam detect finds its tags without them",
        ]
    )


def inspect_source(
    path: Path, options: SourceOptions, config: str = "default", overrides: list[str] | None = None
) -> str:
    """``tagslam inspect``: what the recording holds and what ``optimize`` would use of it."""

    path = Path(path)
    cfg = load_config(config, overrides=overrides)
    lines: list[str] = []
    if is_tagslam_setup(path):
        setup = read_tagslam_setup(path)
        lines += _setup_lines(setup, cfg.input.allow_unsupported)
        path_bag = setup.bag
    elif is_bag(path):
        setup, path_bag = None, path
    elif path.is_dir() and (path / "sequence.yaml").is_file():
        seq = read_sequence(path)
        src = (
            "images"
            if seq.has_images
            else ("detections.csv" if seq.detections_file else "nothing to detect")
        )
        cams = ", ".join(
            f"{c.name} ({c.width}x{c.height}, {c.distortion_model})" for c in seq.cameras
        )
        return "\n".join(
            [
                f"tagslam sequence {path}: '{seq.name}', {len(seq.frames)} frames at "
                f"{seq.frame_rate:g} Hz, from {src}",
                f"  cameras: {cams}",
                f"  tags: {seq.tags.family}, {seq.tags.default_size} m; odometry: "
                f"{'yes' if seq.odometry else 'no'}; "
                f"ground truth: {'yes' if seq.groundtruth_dir else 'no'}",
            ]
        )
    elif _is_images_or_video(path):
        return _images_lines(path, cfg)
    else:
        raise SequenceError(
            f"{path}: not a bag, a TagSLAM setup, a tagslam sequence folder, an image folder, an "
            "image or a video"
        )
    info = inspect_bag(path_bag)
    lines.append(format_bag_info(info))
    try:
        seq = sequence_from_bag(path_bag, cfg, options, setup=setup)
    except (SequenceError, CalibrationError) as exc:
        lines += ["", f"tagslam cannot use it as it is: {exc}"]
        return "\n".join(lines)
    n_det = sum(len(v) for v in (seq.detections or {}).values())
    lines += [
        "",
        f"tagslam would use: {len(seq.frames)} frames ({seq.frame_rate:.1f} Hz), {n_det} "
        f"recorded detections, cameras {', '.join(c.name for c in seq.cameras)}; "
        f"odometry {'yes' if seq.odometry else 'no'}; "
        f"baselines {', '.join(seq.baselines) or 'none'}",
    ]
    return "\n".join(lines)
