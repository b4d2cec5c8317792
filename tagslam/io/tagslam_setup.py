"""TagSLAM setups as they are: ``tagslam.yaml``, ``cameras.yaml``, ``camera_poses.yaml``, a bag.

A TagSLAM setup folder (Pfrommer's ROS TagSLAM) holds:

* ``tagslam.yaml``: ``tagslam_parameters``, ``body_defaults``, ``default_body``, ``bodies`` and
  the top-level filters and measurements;
* ``cameras.yaml``: Kalibr-style cameras with ``tagtopic`` and ``rig_body``
  (:mod:`tagslam.io.calibration`);
* ``camera_poses.yaml``: ``T_rig_cam`` per camera;
* a bag of detections (``*.bag`` or ``*.bag.bz2`` other than ``reference.bag``), read with
  :mod:`tagslam.io.bags`.

What becomes of every key is the table of :mod:`tagslam.io.tagslam_settings`. In short: a static
body with a ``pose`` (``T_map_body``) carries known tags, ``T_map_tag = T_map_body T_body_tag``
with isotropic sigmas combining both priors (the largest axis of each): its posed ``tags`` and,
for a ``board`` or ``staggered_board``, the tags its layout generates (:func:`board_layout`).
A static body without a pose whose tags have poses (a board's, or a simple body's posed tags)
is one of ``tags.boards``: its pose is estimated, its tags tied to it by their layout
(:mod:`tagslam.backends.graph_boards`). Other tags are estimated, of their listed size or their
body's ``default_tag_size``. The one moving body the cameras are on (``rig_body``) is the robot;
its ``odom_topic`` gives odometry of the frame ``T_body_odom`` away from it
(``T_odom_robot = T_odom_child T_body_odom^-1``).
``max_hamming_distance``, ``squash``, ``tag_id_remap`` and, without ``default_body``, the dropping
of ids no body lists act on the detections as they are read (:func:`select_detections`).

What would change the result and is not implemented stops :func:`read_tagslam_setup` with one
:class:`~tagslam.core.errors.SequenceError` naming the keys, unless ``allow_unsupported``, which
runs without them after one warning. TagSLAM writes a pose's ``rotation: {x, y, z}`` as an
angle-axis vector (rad). :func:`setup_config_yaml` is what ``tagslam convert-config`` writes:
the equivalent tagslam configuration to keep.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from tagslam.core.boards import board_entry, grid_layout
from tagslam.core.camera import CameraModel
from tagslam.core.errors import CalibrationError, SequenceError
from tagslam.core.geometry import T_to_pos_quat, inv_T, make_T, so3_exp
from tagslam.io.calibration import (
    CameraCalibration,
    read_calibration_details,
    read_camera_poses,
)
from tagslam.io.compressed import decompressed
from tagslam.io.formats import read_yaml
from tagslam.io.tagslam_measurements import read_measurements
from tagslam.io.tagslam_settings import (
    BOARD_TYPES,
    BODY_TYPES,
    CAMERA_POSES_YAML,
    CAMERAS_YAML,
    NO_EFFECT,
    RIGID_SIGMA,
    TAGSLAM_YAML,
    UNKNOWN,
    Assessment,
    Finding,
    assess,
    entries,
    format_findings,
    sigmas_of_prior,
)

log = logging.getLogger(__name__)

SETUP_FILES = (TAGSLAM_YAML, CAMERAS_YAML, CAMERA_POSES_YAML)
# TagSLAM's defaults of the parameters tagslam honours (graph_updater.cpp)
DEFAULT_PIXEL_NOISE = 1.0  # px
DEFAULT_MINIMUM_VIEWING_ANGLE = 20.0  # deg
APPROXIMATE_SYNC_TOLERANCE_S = 0.02
PARAMS = "tagslam_parameters"


@dataclass(frozen=True)
class Remap:
    """One ``tag_id_remap`` entry: ``id`` -> ``remap_id`` for stamps in ``[start, end]`` (s,
    inclusive), for one camera's detections or (``camera`` None) every camera's."""

    id: int
    remap_id: int
    start: float
    end: float
    camera: str | None = None


@dataclass(frozen=True)
class Squash:
    """One ``squash`` entry: the ids ``tags`` dropped from one camera's detections (``camera``;
    None: every camera's) at the frame of stamp ``time`` (s), or, without a time, always."""

    tags: frozenset[int]
    camera: str | None = None
    time: float | None = None


# s: a squash time matches a message within this (a float64 stamp resolves 2.4e-7 s in 2018)
SQUASH_TIME_TOLERANCE_S = 1e-6


@dataclass(frozen=True)
class TagslamSetup:
    """A TagSLAM setup, in tagslam's terms."""

    root: Path
    bag: Path
    cameras: tuple[CameraModel, ...]
    tag_topics: dict[str, str]  # camera name -> detection topic
    config: dict[str, Any]  # tagslam config (tags, observation, odometry)
    odometry_topic: str | None = None
    fake_odometry: bool = False  # TagSLAM's fake odometry: an identity step between all frames
    T_robot_odombody: np.ndarray = field(default_factory=lambda: np.eye(4))  # TagSLAM's T_body_odom
    approximate_sync: bool = False
    sync_tolerance_s: float = 0.0  # s, input.sync_tolerance_s for its cameras
    max_hamming: int | None = None  # detections with a larger hamming distance are dropped
    remaps: tuple[Remap, ...] = ()
    squash: tuple[Squash, ...] = ()
    listed_ids: frozenset[int] | None = None  # without a default_body, only these ids are kept
    rig_body: str | None = None  # the body the cameras are on (cameras.yaml rig_body)
    static_bodies: frozenset[str] = frozenset()  # the bodies with is_static
    findings: tuple[Finding, ...] = ()  # what tagslam does not implement
    assessment: Assessment = field(default_factory=lambda: Assessment([], {}))
    docs: dict[str, Any] = field(default_factory=dict)  # the three files' documents, by name


def is_tagslam_setup(path: Path) -> bool:
    return Path(path).is_dir() and (Path(path) / TAGSLAM_YAML).is_file()


def _xyz(d: Any, key: str, where: str, path: Path) -> np.ndarray:
    v = d.get(key) or {}
    try:
        return np.array([float(v.get(a, 0.0)) for a in ("x", "y", "z")])
    except (TypeError, ValueError, AttributeError):
        raise SequenceError(f"{path}: {where}.{key}: expected numbers x, y, z") from None


def _pose(d: Any, where: str, path: Path) -> tuple[np.ndarray, float, float]:
    """``T`` and the largest position (m) / rotation (rad) sigma of a TagSLAM pose mapping (0
    for a pose without a prior)."""
    if not isinstance(d, dict) or "position" not in d or "rotation" not in d:
        raise SequenceError(f"{path}: {where}: a pose needs 'position' and 'rotation' (x, y, z)")
    T = make_T(so3_exp(_xyz(d, "rotation", where, path)), _xyz(d, "position", where, path))
    sig = sigmas_of_prior(d)
    s_rot, s_pos = sig if sig is not None else (0.0, 0.0)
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
        body = body or {}
        kind = body.get("type", "simple")
        if kind not in BODY_TYPES:
            raise SequenceError(
                f"{path}: bodies.{name}.type: '{kind}' is not a TagSLAM body type "
                f"({', '.join(BODY_TYPES)})"
            )
        out[str(name)] = body
    default = doc.get("default_body")
    if default and default not in out:
        raise SequenceError(f"{path}: default_body: no body '{default}' in bodies")
    return out


@dataclass(frozen=True)
class SetupBody:
    """A body as a ``bodies`` list (``tagslam.yaml``, or the ``poses.yaml`` TagSLAM and tagslam
    write) declares it: ``pose`` is ``(T_map_body, sigma_pos m, sigma_rot rad)`` or None;
    ``tags`` ``(id, size m or None, (T_body_tag, sigma_pos, sigma_rot) or None)``, listed or
    generated by a board's layout (the largest axis of each sigma)."""

    name: str
    is_static: bool
    kind: str
    default_tag_size: float | None
    pose: tuple[np.ndarray, float, float] | None
    tags: tuple[tuple[int, float | None, tuple[np.ndarray, float, float] | None], ...]


def read_bodies_yaml(path: Path) -> dict[str, SetupBody]:
    """The bodies of a ``tagslam.yaml`` or ``poses.yaml``, by name, in file order, read as
    :func:`read_tagslam_setup` reads them; errors name the file and the body."""
    path = Path(path)
    doc = read_yaml(path)
    if not isinstance(doc, dict):
        raise SequenceError(f"{path}: expected a mapping with a 'bodies' list")
    out: dict[str, SetupBody] = {}
    for name, body in _bodies(doc, path).items():
        size = _tag_size(body, "default_tag_size", None, f"bodies.{name}", path)
        pose = _pose(body["pose"], f"bodies.{name}.pose", path) if "pose" in body else None
        out[name] = SetupBody(
            name=name,
            is_static=bool(body.get("is_static", False)),
            kind=str(body.get("type", "simple")),
            default_tag_size=size,
            pose=pose,
            tags=tuple(_body_tags(name, body, path)),
        )
    return out


def body_names(root: Path) -> tuple[dict[str, SetupBody], str | None, str | None]:
    """A setup's bodies (:func:`read_bodies_yaml` of its ``tagslam.yaml``), its
    ``default_body`` and its rig (the ``rig_body`` of its cameras), without opening its bag."""
    root = Path(root)
    bodies = read_bodies_yaml(root / TAGSLAM_YAML)
    doc = read_yaml(root / TAGSLAM_YAML)
    default = doc.get("default_body") or None
    with _calibration_keys_accounted():
        calib = read_calibration_details(root / CAMERAS_YAML)
    rigs = sorted({c.rig_body for c in calib.values() if c.rig_body})
    return bodies, default, (rigs[0] if rigs else None)


def read_tagslam_setup(root: Path, allow_unsupported: bool | None = None) -> TagslamSetup:
    """Read a TagSLAM setup folder (see the module docstring); errors name the file.

    ``allow_unsupported``: False stops with one SequenceError naming what the setup uses that
    tagslam does not implement; True runs without it after one warning; None neither (the
    setup's ``findings`` say what; ``inspect`` and ``convert-config`` report them).
    """
    root = Path(root)
    bag = _detection_bag(root)
    ts_path = root / TAGSLAM_YAML
    doc = read_yaml(ts_path)
    if not isinstance(doc, dict):
        raise SequenceError(f"{ts_path}: expected a mapping")
    docs = {
        TAGSLAM_YAML: doc,
        CAMERAS_YAML: read_yaml(root / CAMERAS_YAML),
        CAMERA_POSES_YAML: read_yaml(root / CAMERA_POSES_YAML),
    }
    with _calibration_keys_accounted():
        calib = read_calibration_details(root / CAMERAS_YAML)
    poses = read_camera_poses(root / CAMERA_POSES_YAML)
    bodies = _bodies(doc, ts_path)
    rig_names = {c.rig_body for c in calib.values() if c.rig_body}
    if len(rig_names) > 1:
        raise SequenceError(
            f"{root / CAMERAS_YAML}: cameras on several bodies "
            f"({', '.join(sorted(rig_names))}); one rig is supported"
        )
    rig = next(iter(rig_names), None)
    assessment = assess(doc, _mapping(docs[CAMERAS_YAML]), _mapping(docs[CAMERA_POSES_YAML]), rig)
    _log_settings(root, docs, assessment)
    found = _read_bodies(bodies, doc, ts_path, rig)
    static_rig = rig is not None and bool(bodies.get(rig, {}).get("is_static", False))
    cameras, topics, to_calibrate = _setup_cameras(root, calib, poses, static_rig)
    config = _setup_config(doc, found, _measurements(doc, bodies, ts_path), ts_path)
    if to_calibrate:
        config["calibration"] = {"cameras": to_calibrate}
    wiggle = _wiggle(_mapping(docs[CAMERAS_YAML]), [c.name for c in cameras], root / CAMERAS_YAML)
    if wiggle:
        config.setdefault("calibration", {})["wiggle"] = wiggle
    setup = TagslamSetup(
        root=root,
        bag=bag,
        cameras=tuple(cameras),
        tag_topics=topics,
        config=config,
        odometry_topic=found.odometry_topic,
        fake_odometry=found.fake_odometry,
        T_robot_odombody=found.T_robot_odombody,
        approximate_sync=bool(_parameters(doc).get("use_approximate_sync", False)),
        sync_tolerance_s=_sync_tolerance(doc, len(cameras)),
        max_hamming=_max_hamming(doc, ts_path),
        remaps=tuple(_remaps(doc, ts_path, set(calib))),
        squash=tuple(_squash(doc, ts_path, set(calib))),
        listed_ids=found.listed_ids,
        rig_body=rig,
        static_bodies=frozenset(b for b, body in bodies.items() if body.get("is_static", False)),
        findings=tuple(assessment.findings),
        assessment=assessment,
        docs=docs,
    )
    if allow_unsupported is not None:
        require_supported(setup, allow_unsupported)
    return setup


class _DropUnusedKeys(logging.Filter):
    """Drops :mod:`tagslam.io.calibration`'s warning of keys it does not use."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "keys tagslam does not use" not in str(record.msg)


@contextmanager
def _calibration_keys_accounted() -> Iterator[None]:
    """While a setup's cameras.yaml is read: the settings table accounts for every camera key
    (:func:`_log_settings` names those it does not know), so the calibration reader's own
    warning of keys it does not use would only repeat it."""
    logger, drop = logging.getLogger("tagslam.io.calibration"), _DropUnusedKeys()
    logger.addFilter(drop)
    try:
        yield
    finally:
        logger.removeFilter(drop)


def _mapping(doc: Any) -> dict:
    return doc if isinstance(doc, dict) else {}


def _parameters(doc: dict) -> dict:
    return _mapping(doc.get("tagslam_parameters"))


def require_supported(setup: TagslamSetup, allow_unsupported: bool) -> None:
    """One SequenceError naming what ``setup`` uses that tagslam does not implement, or with
    ``allow_unsupported`` one warning naming it (nothing when it uses nothing of the kind)."""
    if not setup.findings:
        return
    text = format_findings(setup.root, list(setup.findings))
    if not allow_unsupported:
        verb = "is" if len(setup.findings) == 1 else "are"
        raise SequenceError(
            f"{text} {verb} not implemented; rerun with --allow-unsupported to run without them"
        )
    log.warning("running without what tagslam does not implement: %s", text)


def _log_settings(root: Path, docs: dict[str, Any], assessment: Assessment) -> None:
    """Keys that are no TagSLAM settings: one warning; keys without effect: one debug line."""
    unknown, idle = [], []
    for file, doc in docs.items():
        for e in entries(file, doc):
            status = assessment.status(e)[0]
            if status == UNKNOWN:
                unknown.append(f"{file}: {e.key}")
            elif status == NO_EFFECT:
                idle.append(f"{file}: {e.key}")
    if unknown:
        log.warning(
            "%s: not TagSLAM settings (TagSLAM ignores them, so does tagslam): %s",
            root,
            ", ".join(unknown),
        )
    if idle:
        log.debug("%s: TagSLAM settings that cannot change the result: %s", root, ", ".join(idle))


def _measurements(doc: dict, bodies: dict[str, dict], ts_path: Path) -> dict[str, Any]:
    """The setup's distance, coordinate and plane measurements (:mod:`.tagslam_measurements`)."""
    static: set[int] = set()
    moving: set[int] = set()
    for bname, body in bodies.items():
        ids = {tid for tid, _, _ in _body_tags(bname, body, ts_path)}
        (static if body.get("is_static", False) else moving).update(ids)
    default = bodies.get(str(doc.get("default_body")))
    has_default = default is not None and bool(default.get("is_static", False))
    return read_measurements(doc, ts_path, static, moving, has_default)


def _setup_config(
    doc: dict, found: _Bodies, measurements: dict[str, Any], path: Path
) -> dict[str, Any]:
    """The tagslam config the setup amounts to: tags, observation, odometry, measurements."""
    params = _parameters(doc)
    config: dict[str, Any] = {
        "tags": {"known": found.known, "sizes": found.sizes, "ignore": sorted(set(found.ignore))},
        # TagSLAM's corner factors are plain Gaussian, no robust kernel (gtsam_optimizer.cpp
        # addTagProjectionFactor: Isotropic::Sigma(2, pixel_noise)): its objective is tagslam's
        # with robust_kernel none (test_14: tags 4.68 / 6.09 cm from TagSLAM's with huber,
        # 0.03 / 0.06 without)
        # TagSLAM refuses a steep view to initialise a pose, not as a factor of poses placed
        # (graph_updater.cpp init_from_proj_factor): backend.corners_steep_views
        # Every detection of TagSLAM's graph is a corner factor (tagslam.cpp processTags), a
        # flipped or misread quad too: backend.corners_switched_views (test_5: frames 979 and
        # 1759, 0.5 deg off TagSLAM's rig pose by such a quad's pose factor)
        "backend": {
            "robust_kernel": "none",
            "corners_steep_views": True,
            "corners_switched_views": True,
        },
        "observation": {
            "pixel_sigma": _number(params, "pixel_noise", DEFAULT_PIXEL_NOISE, PARAMS, path),
            "min_view_angle_deg": _number(
                params, "minimum_viewing_angle", DEFAULT_MINIMUM_VIEWING_ANGLE, PARAMS, path
            ),
        },
    }
    if "minimum_tag_area" in params:
        # TagSLAM's tag "area" is the shoelace sum without its 1/2 (tagslam.cpp find_size_of_tag);
        # the small detections still join its graph once their poses are placed
        config["observation"]["min_tag_area_px"] = 0.5 * _number(
            params, "minimum_tag_area", 0.0, PARAMS, path
        )
        config["backend"]["corners_small_tags"] = True
    if found.default_size is not None:
        config["tags"]["size"] = found.default_size
    if found.boards:
        config["tags"]["boards"] = found.boards
    if found.odometry_topic or found.fake_odometry:
        config["odometry"] = found.odometry
    if found.bodies:
        config["bodies"] = {**found.bodies, "amnesia": doc.get("amnesia") is True}
    if any(measurements.values()):
        config["measurements"] = measurements
    return config


def _sync_tolerance(doc: dict, n_cameras: int) -> float:
    """``use_approximate_sync`` with several cameras: their messages this close are one frame."""
    approximate = bool(_parameters(doc).get("use_approximate_sync", False))
    return APPROXIMATE_SYNC_TOLERANCE_S if approximate and n_cameras > 1 else 0.0


def _max_hamming(doc: dict, path: Path) -> int | None:
    if "max_hamming_distance" not in doc:
        return None
    try:
        return int(doc["max_hamming_distance"])
    except (TypeError, ValueError):
        raise SequenceError(f"{path}: max_hamming_distance: expected an integer") from None


def _stamp(value: Any, where: str, path: Path) -> float:
    """A remap or squash time (s): a number, or TagSLAM ROS2's ``"SEC.NSEC"`` string."""
    try:
        return float(value)
    except (TypeError, ValueError):
        raise SequenceError(f"{path}: {where}: expected a time in s, got {value!r}") from None


def _number(d: dict, key: str, default: float, where: str, path: Path) -> float:
    """``d[key]`` (``default`` when absent) as a float, else an error naming ``where.key``."""
    value = d.get(key, default)
    try:
        return float(value)
    except (TypeError, ValueError):
        raise SequenceError(f"{path}: {where}.{key}: expected a number, got {value!r}") from None


def _tag_size(d: dict, key: str, default: float | None, where: str, path: Path) -> float | None:
    """``d[key]`` as a tag size (m), :func:`_number`; ``default`` when absent or null."""
    return default if d.get(key) is None else _number(d, key, 0.0, where, path)


def _tag_id(value: Any, where: str, path: Path) -> int:
    """A tag id: an integer (a YAML int, or text of one), else an error naming ``where``."""
    try:
        if isinstance(value, bool) or float(value) != int(value):
            raise ValueError
        return int(value)
    except (TypeError, ValueError):
        raise SequenceError(
            f"{path}: {where}: expected a tag id (an integer), got {value!r}"
        ) from None


def _remaps(doc: dict, path: Path, cameras: set[str]) -> Iterable[Remap]:
    """``tag_id_remap``, in list order (a later match wins). A window that ends before it
    starts, or a camera cameras.yaml does not name, would never match: an error, as are ids
    that are not integers (``tests/test_tagslam_setup_errors.py``)."""
    for i, entry in enumerate(doc.get("tag_id_remap") or []):
        where = f"tag_id_remap[{i}]"
        if not isinstance(entry, dict) or "id" not in entry:
            raise SequenceError(f"{path}: {where}: expected {{id: N, remaps: [...]}}")
        for j, r in enumerate(entry.get("remaps") or []):
            at = f"{where}.remaps[{j}]"
            if not isinstance(r, dict):
                raise SequenceError(f"{path}: {at}: expected {{remap_id, start_time, end_time}}")
            missing = [k for k in ("remap_id", "start_time", "end_time") if k not in r]
            if missing:
                raise SequenceError(f"{path}: {at}: needs {', '.join(missing)}")
            remap = Remap(
                id=_tag_id(entry["id"], f"{where}.id", path),
                remap_id=_tag_id(r["remap_id"], f"{at}.remap_id", path),
                start=_stamp(r["start_time"], f"{at}.start_time", path),
                end=_stamp(r["end_time"], f"{at}.end_time", path),
                camera=str(r["camera"]) if r.get("camera") else None,
            )
            if remap.end < remap.start:
                raise SequenceError(
                    f"{path}: {at}: end_time {r['end_time']} is before start_time "
                    f"{r['start_time']}: the window is empty"
                )
            if remap.camera is not None and remap.camera not in cameras:
                raise SequenceError(
                    f"{path}: {at}.camera: no camera '{remap.camera}' in cameras.yaml"
                )
            yield remap


def _squash(doc: dict, path: Path, cameras: set[str]) -> Iterable[Squash]:
    """``squash`` as TagSLAM reads it (tagslam.cpp readSquash): an entry with a nonzero ``time``
    drops its ``tags`` at that frame (from its ``camera``'s detections, else every camera's);
    one without drops them from its ``camera``'s always, a later such entry of the same camera
    replacing an earlier one."""
    by_camera: dict[str, Squash] = {}
    for i, entry in enumerate(doc.get("squash") or []):
        where = f"squash[{i}]"
        if not isinstance(entry, dict):
            raise SequenceError(f"{path}: {where}: expected {{time, camera, tags}}")
        try:
            tags = frozenset(int(t) for t in entry.get("tags") or [])
        except (TypeError, ValueError):
            raise SequenceError(f"{path}: {where}.tags: expected a list of tag ids") from None
        camera = str(entry["camera"]) if entry.get("camera") else None
        if camera is not None and camera not in cameras:
            raise SequenceError(f"{path}: {where}.camera: no camera '{camera}' in cameras.yaml")
        t = _stamp(entry.get("time", 0), f"{where}.time", path)
        if t != 0:
            yield Squash(tags, camera, t)
        elif camera is None:
            raise SequenceError(f"{path}: {where}: needs a time or a camera")
        else:
            by_camera[camera] = Squash(tags, camera)
    yield from by_camera.values()


def _squashed(setup: TagslamSetup, camera: str, stamp: float) -> set[int]:
    """The ids ``squash`` drops from ``camera``'s message at ``stamp`` (s)."""
    out: set[int] = set()
    for sq in setup.squash:
        if sq.camera not in (None, camera):
            continue
        if sq.time is None or abs(stamp - sq.time) <= SQUASH_TIME_TOLERANCE_S:
            out |= sq.tags
    return out


def select_detections(
    setup: TagslamSetup,
    camera: str,
    stamp: float,
    found: list[tuple[int, np.ndarray, int]],
    counts: dict[str, int],
) -> list[tuple[int, np.ndarray]]:
    """The detections ``(id, corners, hamming)`` of one message of ``camera`` at ``stamp`` (s)
    that TagSLAM keeps, in TagSLAM's order: drop those above ``max_hamming_distance``, drop
    the ids ``squash`` names (of their original id), remap the ids (``tag_id_remap``), then,
    without a ``default_body``, drop ids no body lists. ``counts`` adds up what was dropped or
    remapped (``hamming``, ``squashed``, ``remapped``, ``unlisted``).
    """
    out: list[tuple[int, np.ndarray]] = []
    squashed = _squashed(setup, camera, stamp) if setup.squash else set()
    for tag_id, corners, hamming in found:
        if setup.max_hamming is not None and hamming > setup.max_hamming:
            counts["hamming"] = counts.get("hamming", 0) + 1
            continue
        if tag_id in squashed:
            counts["squashed"] = counts.get("squashed", 0) + 1
            continue
        new_id = tag_id
        for r in setup.remaps:
            if r.id == tag_id and r.start <= stamp <= r.end and r.camera in (None, camera):
                new_id = r.remap_id
        if new_id != tag_id:
            counts["remapped"] = counts.get("remapped", 0) + 1
        if setup.listed_ids is not None and new_id not in setup.listed_ids:
            counts["unlisted"] = counts.get("unlisted", 0) + 1
            continue
        out.append((new_id, corners))
    return out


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
    boards: list[dict[str, Any]] = field(default_factory=list)  # tags.boards entries
    sizes: dict[int, float] = field(default_factory=dict)  # m, per tag id
    ignore: list[int] = field(default_factory=list)
    default_size: float | None = None  # m
    odometry_topic: str | None = None
    fake_odometry: bool = False  # TagSLAM's fake odometry: an identity step between all frames
    T_robot_odombody: np.ndarray = field(default_factory=lambda: np.eye(4))
    odometry: dict[str, Any] = field(default_factory=dict)  # the odometry config section
    listed: set[int] = field(default_factory=set)  # every id a body lists or generates
    listed_ids: frozenset[int] | None = None
    bodies: dict[str, Any] = field(default_factory=dict)  # the bodies section (core/bodies.py)


def _read_bodies(bodies: dict[str, dict], doc: dict, ts_path: Path, rig: str | None) -> _Bodies:
    """Static bodies give tag sizes and known tags; the moving ``rig`` body gives odometry;
    the tags of other moving bodies are ignored (tagslam's tags do not move)."""
    out = _Bodies()
    default = doc.get("default_body") or None
    for bname, body in bodies.items():
        out.ignore += [
            _tag_id(t, f"bodies.{bname}.ignore_tags", ts_path)
            for t in body.get("ignore_tags") or []
        ]
        tags = _body_tags(bname, body, ts_path)
        out.listed |= {tid for tid, _, _ in tags}
        if bname == rig and body.get("is_static", False):
            out.bodies.update(_static_rig(bname, body, ts_path))
        if not body.get("is_static", False):
            if bname == rig:
                _read_odometry(out, bname, body, ts_path)
                out.ignore += [tid for tid, _, _ in tags]
            elif tags or bname == default:
                _moving_body(out, bname, body, tags, bname == default, ts_path)
            continue
        if "default_tag_size" in body and (out.default_size is None or bname == default):
            out.default_size = _number(body, "default_tag_size", 0.0, f"bodies.{bname}", ts_path)
        _static_tags(out, bname, body, tags, ts_path)
    ignored = set(out.ignore)  # an ignored tag is on no board: its detections are dropped
    for board in out.boards:
        board["tags"] = [t for t in board["tags"] if t["id"] not in ignored]
    out.boards = [b for b in out.boards if b["tags"]]
    out.listed_ids = frozenset(out.listed) if default is None else None
    return out


def _moving_body(
    out: _Bodies,
    bname: str,
    body: dict,
    tags: list[tuple[int, float | None, tuple[np.ndarray, float, float] | None]],
    is_default: bool,
    ts_path: Path,
) -> None:
    """A moving body with tags: a ``bodies.moving`` entry (:mod:`tagslam.core.bodies`), its tag
    sizes, and as TagSLAM's default_body the tags no body lists (of its default_tag_size)."""
    entry: dict[str, Any] = {"name": bname, "tags": []}
    for tid, size, pose in tags:
        if size is not None:
            out.sizes[tid] = size
        tag: dict[str, Any] = {"id": tid}
        if pose is not None:
            p, q = T_to_pos_quat(pose[0])
            tag.update(
                position=[float(x) for x in p],
                orientation=[float(x) for x in q],
                sigma_trans=float(max(pose[1], 1e-6)),
                sigma_rot=float(max(pose[2], 1e-6)),
            )
        entry["tags"].append(tag)
    s_trans = _number(body, "fake_odom_translation_noise", -1.0, f"bodies.{bname}", ts_path)
    s_rot = _number(body, "fake_odom_rotation_noise", -1.0, f"bodies.{bname}", ts_path)
    if s_trans > 0 and s_rot > 0:
        entry.update(motion_sigma_trans=s_trans, motion_sigma_rot=s_rot)
    if body.get("odom_topic"):
        entry.update(_body_odometry(bname, body, ts_path))
    out.bodies.setdefault("moving", []).append(entry)
    if is_default:
        out.bodies["default"] = bname
        if "default_tag_size" in body:
            out.default_size = _number(body, "default_tag_size", 0.0, f"bodies.{bname}", ts_path)


def _body_odometry(bname: str, body: dict, ts_path: Path) -> dict[str, Any]:
    """A moving body's own odometry (TagSLAM's odometry_processor.cpp): its topic, its
    ``T_body_odom`` and its fixed per-step noises where both are > 0, else TagSLAM's adaptive
    noise (``odom_adaptive`` and the bounds of :func:`adaptive_odometry`, as the rig's)."""
    T = (
        _pose(body["T_body_odom"], f"bodies.{bname}.T_body_odom", ts_path)[0]
        if "T_body_odom" in body
        else np.eye(4)
    )
    p, q = T_to_pos_quat(T)
    out: dict[str, Any] = {
        "odometry_topic": str(body["odom_topic"]),
        "odom_position": [float(x) for x in p],
        "odom_orientation": [float(x) for x in q],
    }
    s_trans = _number(body, "odom_translation_noise", -1.0, f"bodies.{bname}", ts_path)
    s_rot = _number(body, "odom_rotation_noise", -1.0, f"bodies.{bname}", ts_path)
    if s_trans > 0 and s_rot > 0:
        return out | {"odom_sigma_trans": s_trans, "odom_sigma_rot": s_rot}
    noise = adaptive_odometry(body, f"bodies.{bname}", ts_path)
    out["odom_adaptive"] = noise.pop("adaptive")
    return out | {f"odom_{k}": v for k, v in noise.items()}


def _static_rig(bname: str, body: dict, ts_path: Path) -> dict[str, Any]:
    """The cameras' body is static: ``bodies.static_rig`` with its pose prior (none: the map
    frame, held)."""
    T, s_pos, s_rot = (
        _pose(body["pose"], f"bodies.{bname}.pose", ts_path)
        if "pose" in body
        else (np.eye(4), 0.0, 0.0)
    )
    p, q = T_to_pos_quat(T)
    return {
        "static_rig": True,
        "rig_position": [float(x) for x in p],
        "rig_orientation": [float(x) for x in q],
        "rig_sigma_trans": float(max(s_pos, 1e-6)),
        "rig_sigma_rot": float(max(s_rot, 1e-6)),
    }


def _body_tags(
    bname: str, body: dict, path: Path
) -> list[tuple[int, float | None, tuple[np.ndarray, float, float] | None]]:
    """``(id, size m or None, (T_body_tag, sigma_pos, sigma_rot) or None)`` of every tag a body
    lists (``tags``) or generates (a board's layout, with the board's tag noises)."""
    kind = body.get("type", "simple")
    if kind in BOARD_TYPES:
        spec = body.get(kind)
        if not isinstance(spec, dict):
            raise SequenceError(f"{path}: bodies.{bname}: type {kind} needs a '{kind}:' mapping")
        where = f"bodies.{bname}.{kind}"
        T_board_body = _pose(spec["pose"], f"{where}.pose", path)[0] if "pose" in spec else None
        T_body_board = np.eye(4) if T_board_body is None else inv_T(T_board_body)
        s_pos = _number(spec, "tag_position_noise", 0.0, where, path)
        s_rot = _number(spec, "tag_rotation_noise", 0.0, where, path)
        size = float(_required(spec, "tag_size", where, path))
        return [
            (tid, size, (T_body_board @ T_board_tag, s_pos, s_rot))
            for tid, T_board_tag in board_layout(kind, spec, where, path)
        ]
    default_size = _tag_size(body, "default_tag_size", None, f"bodies.{bname}", path)
    out: list[tuple[int, float | None, tuple[np.ndarray, float, float] | None]] = []
    for tag in body.get("tags") or []:
        if not isinstance(tag, dict) or "id" not in tag:
            raise SequenceError(f"{path}: bodies.{bname}.tags: every tag needs an 'id'")
        tid = _tag_id(tag["id"], f"bodies.{bname}.tags", path)
        tag_size = _tag_size(tag, "size", default_size, f"bodies.{bname}.tags[id {tid}]", path)
        where = f"bodies.{bname}.tags[id {tid}].pose"
        pose = _pose(tag["pose"], where, path) if "pose" in tag else None
        out.append((tid, tag_size, pose))
    return out


def _required(spec: dict, key: str, where: str, path: Path) -> Any:
    if key not in spec:
        raise SequenceError(f"{path}: {where}: needs {key}")
    return spec[key]


def board_layout(kind: str, spec: dict, where: str, path: Path) -> list[tuple[int, np.ndarray]]:
    """``(id, T_board_tag)`` of the tags a ``board`` or ``staggered_board`` generates, in id
    order (TagSLAM's board.cpp, staggered_board.cpp): :func:`tagslam.core.boards.grid_layout`
    of its ``tag_start_id``, ``tag_rows``, ``tag_columns``, ``tag_size`` and ``tag_spacing``."""
    try:
        start = int(_required(spec, "tag_start_id", where, path))
        size = float(_required(spec, "tag_size", where, path))
        spacing = float(_required(spec, "tag_spacing", where, path))
        rows = int(_required(spec, "tag_rows", where, path))
        cols = int(_required(spec, "tag_columns", where, path))
    except (TypeError, ValueError):
        raise SequenceError(f"{path}: {where}: expected numbers in the layout") from None
    # a board of no tag, or of tags of no size, would leave its tags to the default body
    # silently (tests/test_tagslam_setup_errors.py)
    if rows < 1 or cols < 1 or not size > 0 or not spacing >= 0:
        raise SequenceError(
            f"{path}: {where}: tag_rows {rows} and tag_columns {cols} must be at least 1, "
            f"tag_size {size:g} positive and tag_spacing {spacing:g} not negative"
        )
    return grid_layout(start, rows, cols, size, spacing, staggered=kind == "staggered_board")


def _static_tags(
    out: _Bodies,
    bname: str,
    body: dict,
    tags: list[tuple[int, float | None, tuple[np.ndarray, float, float] | None]],
    ts_path: Path,
) -> None:
    """A static body's tags: sizes, and its posed tags (TagSLAM's ``override_tag_*`` noises,
    both > 0, replace the tags' own): known tags when the body has a pose, else one board of
    them (:func:`_board_entry`; its pose is estimated)."""
    pose = _pose(body["pose"], f"bodies.{bname}.pose", ts_path) if "pose" in body else None
    o_pos = _number(body, "override_tag_position_noise", -1.0, f"bodies.{bname}", ts_path)
    o_rot = _number(body, "override_tag_rotation_noise", -1.0, f"bodies.{bname}", ts_path)
    if o_pos > 0 and o_rot > 0:
        tags = [(t, sz, None if tp is None else (tp[0], o_pos, o_rot)) for t, sz, tp in tags]
    for tid, size, _ in tags:
        if size is not None:
            out.sizes[tid] = size
    if pose is None:
        board = _board_entry(bname, tags)
        if board is not None:
            out.boards.append(board)
        return
    for tid, _, tag_pose in tags:
        if tag_pose is None:
            continue
        T_world_body, bp, br = pose
        T_body_tag, tp, tr = tag_pose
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


def _board_entry(
    bname: str,
    tags: list[tuple[int, float | None, tuple[np.ndarray, float, float] | None]],
) -> dict[str, Any] | None:
    """The ``tags.boards`` entry of a static body without a pose: its posed tags (a board's
    layout, or a simple body's posed ``tags``) at ``T_body_tag``, the layout sigmas floored at
    1e-6 (TagSLAM's board noise defaults to 0); None if it has none."""
    posed = [(tid, tp[0], tp[1], tp[2]) for tid, _, tp in tags if tp is not None]
    return board_entry(bname, posed)


def _read_odometry(out: _Bodies, bname: str, body: dict, ts_path: Path) -> None:
    """The rig's odometry: topic, ``T_body_odom``, and its noise as tagslam's odometry config
    (6-DoF; TagSLAM's fixed per-step sigmas when both are > 0, else TagSLAM's adaptive noise,
    :func:`adaptive_odometry`)."""
    out.odometry_topic = body.get("odom_topic") or None
    if "T_body_odom" in body:
        out.T_robot_odombody = _pose(body["T_body_odom"], f"bodies.{bname}.T_body_odom", ts_path)[0]
    out.odometry = {"planar": False}
    s_trans = _number(body, "odom_translation_noise", -1.0, f"bodies.{bname}", ts_path)
    s_rot = _number(body, "odom_rotation_noise", -1.0, f"bodies.{bname}", ts_path)
    if s_trans > 0 and s_rot > 0:
        out.odometry.update(_fixed_odometry_noise(s_rot, s_trans))
    elif out.odometry_topic:
        out.odometry.update(adaptive_odometry(body, f"bodies.{bname}", ts_path))
    f_trans = _number(body, "fake_odom_translation_noise", -1.0, f"bodies.{bname}", ts_path)
    f_rot = _number(body, "fake_odom_rotation_noise", -1.0, f"bodies.{bname}", ts_path)
    if not out.odometry_topic and f_trans > 0 and f_rot > 0:
        # TagSLAM's fake odometry (tagslam.cpp fakeOdom): every frame a rig pose, tied to the
        # previous frame's by an identity step of these sigmas (sources.py makes the stream)
        out.fake_odometry = True
        out.odometry.update(at_rest=True, **_fixed_odometry_noise(f_rot, f_trans))


def _fixed_odometry_noise(sigma_rot: float, sigma_trans: float) -> dict[str, Any]:
    """TagSLAM's odometry noise fixed per step (rad, m): tagslam's motion model with its
    motion-proportional alphas 0 and these sigmas as the floor."""
    alphas = {f"alpha{i}": 0.0 for i in range(1, 5)}
    return {**alphas, "min_sigma_rot": sigma_rot, "min_sigma_trans": sigma_trans}


def adaptive_odometry(body: dict, where: str, path: Path) -> dict[str, Any]:
    """The ``odometry`` keys of TagSLAM's adaptive noise (body.cpp): ``odom_acceleration`` (m/s^2,
    default 5), overridden by ``odom_acceleration_noise_min``, ``odom_acceleration_noise_max``
    (default 10 x the min); the angular ones (rad/s^2) likewise."""
    out: dict[str, Any] = {"adaptive": True}
    for kind, key in (("", "acceleration"), ("angular_", "angular_acceleration")):
        try:
            low = float(body.get(f"odom_{key}", 5.0))
            low = float(body.get(f"odom_{key}_noise_min", low))
            high = float(body.get(f"odom_{key}_noise_max", 10.0 * low))
        except (TypeError, ValueError):
            raise SequenceError(f"{path}: {where}.odom_{key}*: expected numbers") from None
        if not 0 < low <= high:
            raise SequenceError(
                f"{path}: {where}: odom_{key} noise min {low:g} and max {high:g} must be "
                "0 < min <= max"
            )
        out[f"{kind}acceleration_min"], out[f"{kind}acceleration_max"] = low, high
    return out


def _setup_cameras(
    root: Path,
    calib: dict[str, CameraCalibration],
    poses: dict[str, tuple[np.ndarray, np.ndarray | None]],
    static_rig: bool = False,
) -> tuple[list[CameraModel], dict[str, str], list[dict[str, Any]]]:
    """The cameras with a tag topic (``T_robot_cam = T_rig_cam``), their tag topics by camera
    name, and the ``calibration.cameras`` entries of those TagSLAM calibrates: one missing from
    camera_poses.yaml (no prior: ``T_robot_cam`` identity until the graph's estimate), one whose
    prior is looser than rigid (its pose and covariance a prior). One without a tag topic is
    left out with a warning."""
    cameras: list[CameraModel] = []
    topics: dict[str, str] = {}
    to_calibrate: list[dict[str, Any]] = []
    for name, c in calib.items():
        if not c.tag_topic:
            log.warning("%s: camera %s has no 'tagtopic' in cameras.yaml: left out", root, name)
            continue
        T_rig_cam, cov = poses.get(name, (np.eye(4), None))
        entry = _calibration_entry(name, T_rig_cam, cov, name in poses)
        if entry is not None:
            to_calibrate.append(entry)
        try:
            cameras.append(dataclasses.replace(c.camera, T_robot_cam=T_rig_cam))
        except CalibrationError as exc:
            raise SequenceError(f"{root / CAMERA_POSES_YAML}: {exc}") from None
        topics[name] = c.tag_topic
    if len(to_calibrate) == len(cameras) and not static_rig:  # a static rig's prior fixes it
        raise SequenceError(
            f"{root}: no camera has a fixed extrinsic (camera_poses.yaml, a tight prior) and a "
            "tagtopic (cameras.yaml): nothing fixes the rig frame"
        )
    return cameras, topics, to_calibrate


def _wiggle(doc: dict, names: list[str], path: Path) -> list[dict[str, Any]]:
    """``calibration.wiggle`` of the cameras whose ``wiggle_rotation`` or ``wiggle_translation``
    (TagSLAM's default 1e-5 each) is above ``RIGID_SIGMA``: the others are rigid on the rig."""
    out = []
    for name in names:
        cam = _mapping(doc.get(name))
        try:
            s_rot = float(cam.get("wiggle_rotation", RIGID_SIGMA))
            s_trans = float(cam.get("wiggle_translation", RIGID_SIGMA))
        except (TypeError, ValueError):
            raise SequenceError(f"{path}: {name}.wiggle_*: expected numbers") from None
        if not (s_rot > 0 and s_trans > 0):
            raise SequenceError(
                f"{path}: {name}: wiggle_rotation and wiggle_translation must be > 0"
            )
        if max(s_rot, s_trans) > RIGID_SIGMA:
            out.append({"name": name, "sigma_rot": s_rot, "sigma_trans": s_trans})
    return out


def _calibration_entry(
    name: str, T_rig_cam: np.ndarray, cov: np.ndarray | None, listed: bool
) -> dict[str, Any] | None:
    """The ``calibration.cameras`` entry of a camera TagSLAM calibrates (None: its extrinsic is
    held fixed, a prior up to ``RIGID_SIGMA``)."""
    if not listed:
        return {"name": name}
    if cov is None or float(np.sqrt(np.max(np.diag(cov)))) <= RIGID_SIGMA:
        return None
    p, q = T_to_pos_quat(T_rig_cam)
    return {
        "name": name,
        "position": [float(x) for x in p],
        "orientation": [float(x) for x in q],
        "covariance": [float(x) for x in np.asarray(cov).reshape(-1)],
    }


def setup_config_yaml(setup: TagslamSetup) -> str:
    """``tagslam convert-config``: the tagslam config a setup amounts to, as commented YAML."""

    cfg = dict(setup.config)
    cfg["input"] = {
        "tag_topics": [setup.tag_topics[c.name] for c in setup.cameras],
        "odometry_topic": setup.odometry_topic or "",
    }
    if setup.sync_tolerance_s:
        cfg["input"]["sync_tolerance_s"] = setup.sync_tolerance_s
    head = [
        f"# tagslam config converted from the TagSLAM setup {setup.root}",
        "# Use it with: tagslam optimize <bag> --config this.yaml --camera cameras.yaml",
    ]
    if setup.findings:
        head.append(
            "# not implemented by tagslam (not converted): "
            + format_findings(setup.root, list(setup.findings))
        )
    filters = [
        name
        for name, used in (
            ("max_hamming_distance", setup.max_hamming is not None),
            ("tag_id_remap", bool(setup.remaps)),
            ("squash", bool(setup.squash)),
            ("fake odometry (an odometry stream at rest through every frame)", setup.fake_odometry),
            ("no default_body (ids no body lists are dropped)", setup.listed_ids is not None),
        )
        if used
    ]
    if filters:
        head.append("# applied only when the setup itself is read: " + ", ".join(filters))
    if any(not np.allclose(c.T_robot_cam, np.eye(4)) for c in setup.cameras):
        head.append(
            "# camera extrinsics (camera_poses.yaml) stay in the calibration: give it with --camera"
        )
    return "\n".join(head) + "\n" + yaml.safe_dump(cfg, sort_keys=False, default_flow_style=None)
