"""Reading and writing tagslam's own sequence folder (format ``tagslam-sequence/1``).

A sequence folder holds::

    sequence.yaml             camera (intrinsics, distortion, T_robot_cam), tags, frame rate
    frames.csv                frame,stamp,image         (image relative to the folder, or empty)
    images/                   the images, when the sequence has them
    detections.csv            frame,tag_id,u0,v0,...,u3,v3[,camera]   (distorted px; detections-only
                              runs; camera: a camera name of a rig, empty or absent = the first)
    odometry.csv              stamp,x,y,z,qx,qy,qz,qw   (T_odom_robot)
    groundtruth/trajectory.tum   T_world_robot per frame stamp
    groundtruth/tags.yaml        T_world_tag, the same schema optimize writes
    groundtruth/stops.csv        stop,stamp_start,stamp_end  (the marked positions, if any)

``sequence.yaml``::

    format: tagslam-sequence/1
    name: corridor
    frame_rate: 10.0
    camera:
      name: cam0
      width: 640
      height: 480
      intrinsics: [fx, fy, cx, cy]          # px
      distortion_model: radtan             # or equidistant (Kannala-Brandt, [k1, k2, k3, k4])
      distortion: [k1, k2, p1, p2, k3]      # OpenCV order
      T_robot_cam: {position: [x, y, z], orientation: [qx, qy, qz, qw]}
    tags:
      family: tag36h11
      size: 0.16                            # m, default edge of the black square
      sizes: {7: 0.2}                       # optional per-tag sizes

A rig has ``cameras:``, a list of such camera mappings (each with its own ``T_robot_cam``),
instead of ``camera:``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from tagslam.core.camera import CameraModel
from tagslam.core.errors import DetectionError, SequenceError
from tagslam.core.geometry import T_from_pos_quat, T_to_pos_quat, interpolate_pose
from tagslam.core.records import Detection, FrameInfo, Odometry, Sequence, TagSpec
from tagslam.io.calibration import make_camera
from tagslam.io.formats import parse_float, read_csv, read_format_yaml, write_csv, write_yaml

log = logging.getLogger(__name__)

SEQUENCE_FORMAT = "tagslam-sequence/1"
DETECTION_COLUMNS = ["frame", "tag_id", "u0", "v0", "u1", "v1", "u2", "v2", "u3", "v3"]
ODOMETRY_COLUMNS = ["stamp", "x", "y", "z", "qx", "qy", "qz", "qw"]


def _get(d: Any, key: str, path: Path, ctx: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise SequenceError(f"{path}: missing key '{ctx}{key}'")
    return d[key]


def _numbers(value: Any, n: int | tuple[int, ...], path: Path, key: str) -> list[float]:
    counts = (n,) if isinstance(n, int) else n
    if not isinstance(value, (list, tuple)) or len(value) not in counts:
        raise SequenceError(
            f"{path}: '{key}' needs {' or '.join(map(str, counts))} numbers, got {value!r}"
        )
    try:
        out = [float(v) for v in value]
    except (TypeError, ValueError):
        raise SequenceError(f"{path}: '{key}' must be numbers, got {value!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise SequenceError(f"{path}: '{key}' has NaN or infinite values")
    return out


def pose_to_dict(T: np.ndarray) -> dict[str, list[float]]:
    p, q = T_to_pos_quat(T)
    return {
        "position": [round(float(x), 12) for x in p],
        "orientation": [round(float(x), 12) for x in q],
    }


def pose_from_dict(d: Any, path: Path, key: str) -> np.ndarray:
    if not isinstance(d, dict):
        raise SequenceError(f"{path}: '{key}' needs position and orientation")
    p = _numbers(d.get("position"), 3, path, f"{key}.position")
    q = _numbers(d.get("orientation"), 4, path, f"{key}.orientation")
    try:
        return T_from_pos_quat(np.array(p), np.array(q))
    except ValueError as exc:
        raise SequenceError(f"{path}: '{key}.orientation': {exc}") from None


def camera_to_dict(cam: CameraModel) -> dict[str, Any]:
    return {
        "name": cam.name,
        "width": cam.width,
        "height": cam.height,
        "intrinsics": [cam.fx, cam.fy, cam.cx, cam.cy],
        "distortion_model": cam.distortion_model,
        "distortion": list(cam.distortion),
        "T_robot_cam": pose_to_dict(cam.T_robot_cam),
    }


def camera_from_dict(d: Any, path: Path) -> CameraModel:
    if not isinstance(d, dict):
        raise SequenceError(f"{path}: 'camera' must be a mapping")
    fx, fy, cx, cy = _numbers(_get(d, "intrinsics", path, "camera."), 4, path, "camera.intrinsics")
    model = str(d.get("distortion_model", "radtan"))
    if model == "none":
        model = "radtan"
    dist = _numbers(d.get("distortion", []), (0, 4, 5), path, "camera.distortion")
    T = (
        pose_from_dict(d["T_robot_cam"], path, "camera.T_robot_cam")
        if "T_robot_cam" in d
        else np.eye(4)
    )
    try:
        width = int(_get(d, "width", path, "camera."))
        height = int(_get(d, "height", path, "camera."))
    except (TypeError, ValueError):
        raise SequenceError(f"{path}: camera.width and camera.height must be integers") from None

    return make_camera(
        path, str(d.get("name", "cam0")), width, height, (fx, fy, cx, cy), tuple(dist), model, T
    )


def tagspec_from_dict(d: Any, path: Path) -> TagSpec:
    if not isinstance(d, dict):
        raise SequenceError(f"{path}: 'tags' must be a mapping with family and size")
    family = str(d.get("family", "tag36h11"))
    try:
        size = float(_get(d, "size", path, "tags."))
    except (TypeError, ValueError):
        raise SequenceError(f"{path}: tags.size must be a number (m)") from None
    if not math.isfinite(size) or size <= 0:
        raise SequenceError(f"{path}: tags.size must be positive (m), got {size}")
    sizes: dict[int, float] = {}
    raw = d.get("sizes") or {}
    if not isinstance(raw, dict):
        raise SequenceError(f"{path}: tags.sizes must map tag id to size (m)")
    for k, v in raw.items():
        try:
            tag_id, s = int(k), float(v)
        except (TypeError, ValueError):
            raise SequenceError(f"{path}: tags.sizes entry {k!r}: {v!r} is not id: size") from None
        if not math.isfinite(s) or s <= 0:
            raise SequenceError(f"{path}: tag {tag_id}: size must be positive (m), got {s}")
        sizes[tag_id] = s
    return TagSpec(family=family, default_size=size, sizes=sizes)


def read_sequence(root: Path) -> Sequence:
    """Read a sequence folder; every malformed part is a SequenceError naming the file."""
    root = Path(root)
    if not root.is_dir():
        raise SequenceError(
            f"{root}: not a directory (expected a sequence folder with sequence.yaml)"
        )
    meta_path = root / "sequence.yaml"
    if not meta_path.is_file():
        raise SequenceError(f"{meta_path}: file not found (is {root} a tagslam sequence folder?)")
    meta = read_format_yaml(meta_path, SEQUENCE_FORMAT)
    if "cameras" in meta:
        if not isinstance(meta["cameras"], list) or not meta["cameras"]:
            raise SequenceError(
                f"{meta_path}: 'cameras' must be a non-empty list of camera mappings"
            )
        cameras = tuple(camera_from_dict(c, meta_path) for c in meta["cameras"])
    else:
        cameras = (camera_from_dict(_get(meta, "camera", meta_path, ""), meta_path),)
    tags = tagspec_from_dict(_get(meta, "tags", meta_path, ""), meta_path)
    try:
        frame_rate = float(meta.get("frame_rate", 10.0))
    except (TypeError, ValueError):
        raise SequenceError(f"{meta_path}: frame_rate must be a number (Hz)") from None

    frames = read_frames_csv(root / "frames.csv", root)
    det = root / "detections.csv"
    odo = root / "odometry.csv"
    gt = root / "groundtruth"
    return Sequence(
        root=root,
        name=str(meta.get("name", root.name)),
        camera=cameras[0],
        cameras=cameras,
        tags=tags,
        frames=tuple(frames),
        frame_rate=frame_rate,
        odometry=read_odometry_csv(odo) if odo.is_file() else None,
        detections_file=det if det.is_file() else None,
        groundtruth_dir=gt if gt.is_dir() else None,
    )


def read_frames_csv(path: Path, root: Path) -> list[FrameInfo]:
    rows = read_csv(path, ["frame", "stamp"])
    frames: list[FrameInfo] = []
    last = -math.inf
    for lineno, row in enumerate(rows, start=2):
        try:
            index = int(row["frame"])
        except (TypeError, ValueError):
            raise SequenceError(
                f"{path}:{lineno}: frame index {row['frame']!r} is not an integer"
            ) from None
        stamp = parse_float(row["stamp"], path, lineno, "stamp")
        if stamp < last:
            raise SequenceError(f"{path}:{lineno}: stamps must not decrease ({stamp} after {last})")
        last = stamp
        image = (row.get("image") or "").strip()
        frames.append(FrameInfo(index=index, stamp=stamp, image=root / image if image else None))
    if not frames:
        raise SequenceError(f"{path}: no frames")
    indices = [f.index for f in frames]
    if len(set(indices)) != len(indices):
        raise SequenceError(f"{path}: frame indices are not unique")
    return frames


def write_frames_csv(path: Path, frames: Iterable[FrameInfo], root: Path) -> None:
    write_csv(
        path,
        ["frame", "stamp", "image"],
        (
            [
                f.index,
                f"{f.stamp:.9f}",
                "" if f.image is None else Path(f.image).relative_to(root).as_posix(),
            ]
            for f in frames
        ),
    )


def read_odometry_csv(path: Path) -> Odometry:
    rows = read_csv(path, ODOMETRY_COLUMNS)
    stamps: list[float] = []
    poses: list[np.ndarray] = []
    for lineno, row in enumerate(rows, start=2):
        v = [parse_float(row[c], path, lineno, c) for c in ODOMETRY_COLUMNS]
        if stamps and v[0] <= stamps[-1]:
            raise SequenceError(f"{path}:{lineno}: odometry stamps must increase")
        try:
            poses.append(T_from_pos_quat(np.array(v[1:4]), np.array(v[4:8])))
        except ValueError as exc:
            raise SequenceError(f"{path}:{lineno}: {exc}") from None
        stamps.append(v[0])
    if len(stamps) < 2:
        raise SequenceError(f"{path}: odometry needs at least 2 rows")
    return Odometry(stamps=np.array(stamps), T_odom_robot=np.array(poses))


def write_odometry_csv(
    path: Path, stamps: Iterable[float], T_odom_robot: Iterable[np.ndarray]
) -> None:
    rows = []
    for t, T in zip(stamps, T_odom_robot):
        p, q = T_to_pos_quat(T)
        rows.append([f"{t:.9f}"] + [f"{x:.9f}" for x in (*p, *q)])
    write_csv(path, ODOMETRY_COLUMNS, rows)


def odometry_at(odometry: Odometry, stamp: float, max_gap_s: float = 0.5) -> np.ndarray | None:
    """``T_odom_robot`` interpolated at ``stamp`` between the messages around it; None outside
    the odometry's span or farther than ``max_gap_s / 2`` from the nearer message.

    The interpolation's error grows with the distance to the nearer message, not with the gap:
    inside a gap of ``max_gap_s`` no stamp is farther than half of it from a message, and inside
    a longer gap (a dropped stretch) the stamps that near one end keep their odometry too
    (``tests/test_formats.py::test_odometry_near_a_message_in_a_long_gap``; TagSLAM's test_22,
    whose frame 29 is 11 ms from a message in a gap of 0.69 s).
    """
    ts = odometry.stamps
    if stamp < ts[0] - 1e-9 or stamp > ts[-1] + 1e-9:
        return None
    i = int(np.searchsorted(ts, stamp))
    if i < len(ts) and abs(ts[i] - stamp) < 1e-9:
        return odometry.T_odom_robot[i].copy()
    i = min(max(i, 1), len(ts) - 1)
    t0, t1 = ts[i - 1], ts[i]
    if min(stamp - t0, t1 - stamp) > max_gap_s / 2:
        return None
    alpha = (stamp - t0) / (t1 - t0)
    return interpolate_pose(odometry.T_odom_robot[i - 1], odometry.T_odom_robot[i], float(alpha))


def read_detections_csv(
    path: Path, frame_indices: set[int] | None = None
) -> dict[int, list[Detection]]:
    """Detections per frame. A row with NaN corners or of a frame frames.csv lacks is skipped:
    one warning a kind, its count and first row (a frames.csv cut short was a line a row); when
    rows there are and none is usable, a DetectionError, not an empty run
    (``tests/test_bad_inputs.py``)."""
    rows = read_csv(path, DETECTION_COLUMNS, error=DetectionError)
    out: dict[int, list[Detection]] = {}
    skipped: dict[str, list[tuple[int, str]]] = {}  # kind -> (line, what)
    for lineno, row in enumerate(rows, start=2):
        try:
            frame = int(row["frame"])
            tag_id = int(row["tag_id"])
            corners = np.array([float(row[c]) for c in DETECTION_COLUMNS[2:]]).reshape(4, 2)
        except (TypeError, ValueError):
            raise DetectionError(f"{path}:{lineno}: malformed detection row") from None
        if frame_indices is not None and frame not in frame_indices:
            skipped.setdefault("in frames frames.csv does not list", []).append(
                (lineno, f"tag {tag_id} in frame {frame}")
            )
            continue
        try:
            det = Detection(
                frame=frame,
                tag_id=tag_id,
                corners_px=corners,
                camera=(row.get("camera") or "").strip(),
            )
        except DetectionError as exc:
            skipped.setdefault("unusable", []).append((lineno, str(exc)))
            continue
        out.setdefault(frame, []).append(det)
    for what, where in skipped.items():
        line, first = where[0]
        log.warning(
            "%s: %d detection(s) %s, skipped (first: line %d: %s)",
            path,
            len(where),
            what,
            line,
            first,
        )
    if skipped and not out:
        n = sum(map(len, skipped.values()))
        line, first = min(ws[0] for ws in skipped.values())
        raise DetectionError(
            f"{path}: none of its {n} detections is usable (first: line {line}: {first})"
        )
    return out


def write_detections_csv(
    path: Path, detections: Iterable[Detection], *, exact: bool = False
) -> None:
    """Detections as CSV; the ``camera`` column is written only when some detection names one.

    Corners are written to 1e-4 px, or with ``exact`` as the shortest text that reads back as
    the same float64 (the detection cache: a run from it gives the same bytes as the run that
    detected, ``tests/test_pipeline.py``)."""
    dets = list(detections)
    corner = repr if exact else "{:.4f}".format
    with_camera = any(d.camera for d in dets)
    write_csv(
        path,
        DETECTION_COLUMNS + (["camera"] if with_camera else []),
        (
            [d.frame, d.tag_id]
            + [corner(float(v)) for v in d.corners_px.reshape(-1)]
            + ([d.camera] if with_camera else [])
            for d in dets
        ),
    )


def write_sequence_yaml(
    path: Path,
    name: str,
    camera: CameraModel | tuple[CameraModel, ...],
    tags: TagSpec,
    frame_rate: float,
    extra: dict | None = None,
) -> None:
    """``sequence.yaml``; several cameras (a rig) are written as ``cameras:``."""
    cams = camera if isinstance(camera, tuple) else (camera,)
    data: dict[str, Any] = {
        "format": SEQUENCE_FORMAT,
        "name": name,
        "frame_rate": float(frame_rate),
        **(
            {"camera": camera_to_dict(cams[0])}
            if len(cams) == 1
            else {"cameras": [camera_to_dict(c) for c in cams]}
        ),
        "tags": {"family": tags.family, "size": tags.default_size, "sizes": dict(tags.sizes)},
    }
    if extra:
        data.update(extra)
    write_yaml(path, data)


def read_stops_csv(path: Path) -> list[tuple[float, float]]:
    """The marked stop positions: ``[(stamp_start, stamp_end), ...]`` in order."""
    rows = read_csv(path, ["stop", "stamp_start", "stamp_end"])
    return [
        (
            parse_float(r["stamp_start"], path, i, "stamp_start"),
            parse_float(r["stamp_end"], path, i, "stamp_end"),
        )
        for i, r in enumerate(rows, start=2)
    ]


def write_stops_csv(path: Path, stops: Iterable[tuple[float, float]]) -> None:
    write_csv(
        path,
        ["stop", "stamp_start", "stamp_end"],
        ([i, f"{a:.9f}", f"{b:.9f}"] for i, (a, b) in enumerate(stops)),
    )
