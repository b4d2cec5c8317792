"""TagSLAM setups as they are: ``tagslam.yaml``, ``cameras.yaml``, ``camera_poses.yaml``, a bag.

A TagSLAM setup folder (Pfrommer's ROS TagSLAM) holds:

* ``tagslam.yaml``: ``tagslam_parameters`` (``pixel_noise`` is used as
  ``observation.pixel_sigma``), ``body_defaults`` and ``bodies``. A static body (``is_static:
  true``) with a ``pose`` prior carries tags; its tags with a ``pose`` are known tags here, at
  ``T_world_tag = T_world_body T_body_tag`` with sigmas combining both noises (the largest axis
  of each); tags without a pose only give their ``size``. The one non-static body that the
  cameras are mounted on (``rig_body``) is the robot; its ``odom_topic`` gives odometry, of the
  body ``T_body_odom`` away from it (``T_odom_robot = T_odom_child T_body_odom^-1``).
* ``cameras.yaml``: Kalibr-style cameras with ``tagtopic`` (:mod:`tagslam.io.calibration`).
* ``camera_poses.yaml``: ``T_rig_cam`` per camera. A camera without one is left out, with a
  warning naming it (TagSLAM can calibrate it; tagslam does not estimate extrinsics).
* a bag of detections (``*.bag`` other than ``reference.bag``), read with :mod:`tagslam.io.bags`.

TagSLAM writes a pose's ``rotation: {x, y, z}`` as an angle-axis vector (rad). Keys tagslam does
not use are named in one warning, never dropped silently. :func:`setup_config` is what
``tagslam convert-config`` writes: the equivalent tagslam configuration to keep.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from tagslam.core.camera import CameraModel
from tagslam.core.errors import CalibrationError, SequenceError
from tagslam.core.geometry import T_to_pos_quat, make_T
from tagslam.io.bags import inspect_bag, read_odometry, read_transforms
from tagslam.io.calibration import (
    CameraCalibration,
    read_calibration_details,
    read_camera_poses,
)
from tagslam.io.compressed import decompressed
from tagslam.io.formats import read_yaml

log = logging.getLogger(__name__)

SETUP_FILES = ("tagslam.yaml", "cameras.yaml", "camera_poses.yaml")
# tagslam_parameters keys and what becomes of them
USED_PARAMETERS = {"pixel_noise", "use_approximate_sync"}
BODY_KEYS = {
    "is_static",
    "type",
    "default_tag_size",
    "pose",
    "tags",
    "odom_topic",
    "odom_frame_id",
    "ignore_tags",
    "T_body_odom",
}


@dataclass(frozen=True)
class TagslamSetup:
    """A TagSLAM setup, in tagslam's terms."""

    root: Path
    bag: Path
    cameras: tuple[CameraModel, ...]
    tag_topics: dict[str, str]  # camera name -> detection topic
    config: dict[str, Any]  # tagslam config (tags.known, tags.size, tags.sizes, observation, ...)
    odometry_topic: str | None = None
    T_robot_odombody: np.ndarray = field(default_factory=lambda: np.eye(4))  # TagSLAM's T_body_odom
    approximate_sync: bool = False
    unused: list[str] = field(default_factory=list)


def is_tagslam_setup(path: Path) -> bool:
    return Path(path).is_dir() and (Path(path) / "tagslam.yaml").is_file()


def _pose(d: Any, where: str, path: Path) -> tuple[np.ndarray, float, float]:
    """``T`` and the largest position / rotation noise of a TagSLAM pose mapping."""
    if not isinstance(d, dict) or "position" not in d or "rotation" not in d:
        raise SequenceError(f"{path}: {where}: a pose needs 'position' and 'rotation' (x, y, z)")

    def xyz(key: str) -> np.ndarray:
        v = d.get(key) or {}
        try:
            return np.array([float(v.get(a, 0.0)) for a in ("x", "y", "z")])
        except (TypeError, ValueError, AttributeError):
            raise SequenceError(f"{path}: {where}.{key}: expected numbers x, y, z") from None

    R, _ = cv2.Rodrigues(xyz("rotation"))
    T = make_T(R, xyz("position"))
    s_pos = float(xyz("position_noise").max()) if "position_noise" in d else 0.0
    s_rot = float(xyz("rotation_noise").max()) if "rotation_noise" in d else 0.0
    return T, s_pos, s_rot


def _bodies(doc: dict, path: Path) -> dict[str, dict]:
    bodies = doc.get("bodies")
    if not isinstance(bodies, list):
        raise SequenceError(f"{path}: 'bodies' must be a list of bodies")
    out: dict[str, dict] = {}
    for entry in bodies:
        if not isinstance(entry, dict) or len(entry) != 1:
            raise SequenceError(
                f"{path}: each entry of 'bodies' must be one 'name: {{...}}' mapping"
            )
        ((name, body),) = entry.items()
        out[str(name)] = body or {}
    return out


def read_tagslam_setup(root: Path) -> TagslamSetup:
    """Read a TagSLAM setup folder (see the module docstring); errors name the file."""

    root = Path(root)
    bag = _detection_bag(root)
    ts_path = root / "tagslam.yaml"
    doc = read_yaml(ts_path)
    if not isinstance(doc, dict):
        raise SequenceError(f"{ts_path}: expected a mapping")
    unused: list[str] = []
    params = doc.get("tagslam_parameters") or {}
    unused += [f"tagslam_parameters.{k}" for k in params if k not in USED_PARAMETERS]
    unused += [
        k for k in doc if k not in ("tagslam_parameters", "body_defaults", "default_body", "bodies")
    ]

    calib = read_calibration_details(root / "cameras.yaml")
    poses = read_camera_poses(root / "camera_poses.yaml")
    bodies = _bodies(doc, ts_path)
    rig_names = {c.rig_body for c in calib.values() if c.rig_body}
    if len(rig_names) > 1:
        raise SequenceError(
            f"{root / 'cameras.yaml'}: cameras on several bodies "
            f"({', '.join(sorted(rig_names))}); one rig is supported"
        )
    found = _read_bodies(bodies, doc, ts_path, next(iter(rig_names), None))
    unused += found.unused
    cameras, topics = _setup_cameras(root, calib, poses)
    if unused:
        log.warning("%s: TagSLAM settings tagslam does not use: %s", ts_path, ", ".join(unused))

    config: dict[str, Any] = {
        "tags": {"known": found.known, "sizes": found.sizes, "ignore": sorted(set(found.ignore))}
    }
    if found.default_size is not None:
        config["tags"]["size"] = found.default_size
    if "pixel_noise" in params:
        config["observation"] = {"pixel_sigma": float(params["pixel_noise"])}
    return TagslamSetup(
        root=root,
        bag=bag,
        cameras=tuple(cameras),
        tag_topics=topics,
        config=config,
        odometry_topic=found.odometry_topic,
        T_robot_odombody=found.T_robot_odombody,
        approximate_sync=bool(params.get("use_approximate_sync", False)),
        unused=unused,
    )


def _detection_bag(root: Path) -> Path:
    """The setup's one bag of detections, once the setup files are known to be there."""
    for name in SETUP_FILES:
        if not (root / name).is_file():
            raise SequenceError(f"{root}: a TagSLAM setup needs {name}, which is missing")
    bags = sorted(
        p
        for p in [*root.glob("*.bag"), *root.glob("*.bag.bz2")]
        if not p.name.startswith("reference.bag")
    )
    if len(bags) != 1:
        found = ", ".join(p.name for p in bags) or "none"
        raise SequenceError(
            f"{root}: expected one detection bag (*.bag or *.bag.bz2 besides reference.bag), "
            f"found {found}"
        )
    return decompressed(bags[0])


@dataclass
class _Bodies:
    """What tagslam takes from tagslam.yaml's bodies (see the module docstring)."""

    known: list[dict[str, Any]] = field(default_factory=list)  # tags.known entries
    sizes: dict[int, float] = field(default_factory=dict)  # m, per tag id
    ignore: list[int] = field(default_factory=list)
    default_size: float | None = None  # m
    odometry_topic: str | None = None
    T_robot_odombody: np.ndarray = field(default_factory=lambda: np.eye(4))
    unused: list[str] = field(default_factory=list)  # keys tagslam does not use


def _read_bodies(bodies: dict[str, dict], doc: dict, ts_path: Path, rig: str | None) -> _Bodies:
    """Static bodies give tag sizes and known tags; the moving ``rig`` body gives odometry."""
    out = _Bodies()
    defaults = doc.get("body_defaults") or {}
    for bname, body in bodies.items():
        out.unused += [f"bodies.{bname}.{k}" for k in body if k not in BODY_KEYS]
        out.ignore += [int(t) for t in body.get("ignore_tags") or []]
        if not body.get("is_static", False):
            if bname == rig:
                out.odometry_topic = body.get("odom_topic")
                if "T_body_odom" in body:
                    out.T_robot_odombody = _pose(
                        body["T_body_odom"], f"bodies.{bname}.T_body_odom", ts_path
                    )[0]
            elif body.get("tags"):
                out.unused.append(f"bodies.{bname} (a moving body with tags)")
            continue
        if "default_tag_size" in body and (
            out.default_size is None or bname == doc.get("default_body")
        ):
            out.default_size = float(body["default_tag_size"])
        if "pose" in body:
            T_world_body, bp, br = _pose(body["pose"], f"bodies.{bname}.pose", ts_path)
        else:
            T_world_body, bp, br = (
                np.eye(4),
                float(defaults.get("position_noise", 0.05)),
                float(defaults.get("rotation_noise", 0.01)),
            )
        for tag in body.get("tags") or []:
            tid = int(tag["id"])
            if "size" in tag:
                out.sizes[tid] = float(tag["size"])
            if "pose" not in tag:
                continue
            T_body_tag, tp, tr = _pose(tag["pose"], f"bodies.{bname}.tags[id {tid}].pose", ts_path)
            p, q = T_to_pos_quat(T_world_body @ T_body_tag)
            out.known.append(
                {
                    "id": tid,
                    "position": [float(x) for x in p],
                    "orientation": [float(x) for x in q],
                    "sigma_rot": float(max(np.hypot(br, tr), 1e-6)),
                    "sigma_trans": float(max(np.hypot(bp, tp), 1e-6)),
                }
            )
    return out


def _setup_cameras(
    root: Path,
    calib: dict[str, CameraCalibration],
    poses: dict[str, tuple[np.ndarray, np.ndarray | None]],
) -> tuple[list[CameraModel], dict[str, str]]:
    """The cameras with both an extrinsic and a tag topic (``T_robot_cam = T_rig_cam``), and
    their tag topics by camera name; the others are left out with a warning."""
    cameras: list[CameraModel] = []
    topics: dict[str, str] = {}
    for name, c in calib.items():
        if name not in poses:
            log.warning("%s: camera %s has no extrinsic in camera_poses.yaml: left out", root, name)
            continue
        if not c.tag_topic:
            log.warning("%s: camera %s has no 'tagtopic' in cameras.yaml: left out", root, name)
            continue
        T_rig_cam, _ = poses[name]
        try:
            cameras.append(dataclasses.replace(c.camera, T_robot_cam=T_rig_cam))
        except CalibrationError as exc:
            raise SequenceError(f"{root / 'camera_poses.yaml'}: {exc}") from None
        topics[name] = c.tag_topic
    if not cameras:
        raise SequenceError(
            f"{root}: no camera has both an extrinsic (camera_poses.yaml) and a tagtopic "
            "(cameras.yaml)"
        )
    return cameras, topics


def setup_config_yaml(setup: TagslamSetup) -> str:
    """``tagslam convert-config``: the tagslam config a setup amounts to, as commented YAML."""

    cfg = dict(setup.config)
    cfg["input"] = {"tag_topics": [setup.tag_topics[c.name] for c in setup.cameras]}
    if setup.odometry_topic:
        cfg["input"]["odometry_topic"] = setup.odometry_topic
    if setup.approximate_sync:
        cfg["input"]["sync_tolerance_s"] = 0.02
    head = [
        f"# tagslam config converted from the TagSLAM setup {setup.root}",
        "# Use it with: tagslam optimize <bag> --config this.yaml --camera cameras.yaml",
    ]
    if setup.unused:
        head.append(
            "# TagSLAM settings with no tagslam equivalent (not converted): "
            + ", ".join(setup.unused)
        )
    if any(not np.allclose(c.T_robot_cam, np.eye(4)) for c in setup.cameras):
        head.append(
            "# camera extrinsics (camera_poses.yaml) stay in the calibration: give it with --camera"
        )
    return "\n".join(head) + "\n" + yaml.safe_dump(cfg, sort_keys=False, default_flow_style=None)


def reference_bag(root: Path) -> Path | None:
    """TagSLAM's result beside a setup (``reference.bag``, or compressed ``reference.bag.bz2``)."""
    for name in ("reference.bag", "reference.bag.bz2"):
        if (Path(root) / name).is_file():
            return Path(root) / name
    return None


def reference_tag_poses(bag: Path) -> dict[int, np.ndarray]:
    """``T_map_tag`` of every ``tag_N`` frame in a TagSLAM result bag's /tf (the last value of
    each transform; tags hang off their body, ``map -> body -> tag_N``)."""

    last: dict[tuple[str, str], np.ndarray] = {}
    for _, parent, child, T in read_transforms(decompressed(bag)):
        last[(parent, child)] = T
    parent_of = {c: (p, T) for (p, c), T in last.items()}

    def in_map(frame: str, depth: int = 0) -> np.ndarray | None:
        if frame == "map":
            return np.eye(4)
        if frame not in parent_of or depth > 10:
            return None
        p, T = parent_of[frame]
        up = in_map(p, depth + 1)
        return None if up is None else up @ T

    out = {}
    for child in parent_of:
        if child.startswith("tag_") and child[4:].isdigit():
            T_map_tag = in_map(child)
            if T_map_tag is not None:
                out[int(child[4:])] = T_map_tag
    return out


def reference_trajectory(bag: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """``(stamps, T_map_rig)`` from a TagSLAM result bag's ``/tagslam/odom/body_*`` topic."""
    bag = decompressed(bag)
    topics = [
        t.topic
        for t in inspect_bag(bag).by_role("odometry")
        if t.topic.startswith("/tagslam/odom/body_")
    ]
    if not topics:
        return None
    stamps, T, _, _ = read_odometry(bag, topics[0])
    return stamps, T
