"""Every setting of a TagSLAM setup, and what tagslam does with it: one table, :data:`SETTINGS`.

A TagSLAM setup (Pfrommer's ROS1 TagSLAM, v2 format) is three files: ``tagslam.yaml``,
``cameras.yaml`` and ``camera_poses.yaml``. Each row of the table is one key path of one file,
written generically: ``<b>`` a body's name, ``<cam>`` a camera's, ``<m>`` a measurement's, ``[]``
an item of a list of mappings (``bodies.<b>.tags[].pose.position``). A row marked ``xyz`` is a
mapping ``{x, y, z}`` (its three components are the row's). Its status:

* ``honoured``: tagslam does with it what TagSLAM does (the line names tagslam's setting, and any
  difference that remains);
* ``no_effect``: it cannot change the map or the trajectory: TagSLAM does not use it, uses it for
  logging or output only, or only in its own incremental solver's schedule and trial solves
  (its final full Levenberg-Marquardt solves the same objective that tagslam's backend does);
* ``not_implemented``: it would change the result and tagslam cannot do it.

``unless`` names the case in which an honoured or no-effect key is not implemented after all
(a moving body with tags, a static rig, ...); :func:`assess` checks
those cases and every not-implemented key present. The facts about TagSLAM are from its
source (``berndpfrommer/tagslam``: ``tagslam.cpp``, ``body.cpp``, ``board.cpp``,
``graph_updater.cpp``, ``odometry_processor.cpp``, ``measurements/*.cpp``).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

HONOURED = "honoured"
NO_EFFECT = "no_effect"
NOT_IMPLEMENTED = "not_implemented"
UNKNOWN = "unknown"  # a key that is no TagSLAM setting (TagSLAM ignores it)

TAGSLAM_YAML, CAMERAS_YAML, CAMERA_POSES_YAML = "tagslam.yaml", "cameras.yaml", "camera_poses.yaml"
MEASUREMENTS = ("distance_measurements", "coordinate_measurements", "plane_measurements")
# TagSLAM's default wiggle (rad, m): a camera this tight on its rig is rigid, as tagslam's are
RIGID_SIGMA = 1e-5
BOARD_TYPES = ("board", "staggered_board")
BODY_TYPES = ("simple", *BOARD_TYPES)
FAKE_ODOMETRY_KEYS = ("fake_odom_translation_noise", "fake_odom_rotation_noise")
ADAPTIVE_ODOMETRY_KEYS = (
    "odom_acceleration",
    "odom_acceleration_noise_min",
    "odom_acceleration_noise_max",
    "odom_angular_acceleration",
    "odom_angular_acceleration_noise_min",
    "odom_angular_acceleration_noise_max",
)


@dataclass(frozen=True)
class Setting:
    """One row: ``key`` of ``file`` (generic, see the module docstring), its status and line."""

    file: str
    key: str
    status: str
    what: str
    xyz: bool = False
    unless: str = ""


def _pose_rows(file: str, key: str, what: str, unless: str = "") -> list[Setting]:
    """A TagSLAM pose with its prior: position (m), angle-axis rotation (rad), sigmas or R."""
    return [
        Setting(file, f"{key}.position", HONOURED, f"{what}: translation (m)", True, unless),
        Setting(file, f"{key}.rotation", HONOURED, f"{what}: angle-axis rotation (rad)", True),
        Setting(file, f"{key}.position_noise", HONOURED, f"{what}: prior sigma (m) per axis", True),
        Setting(
            file, f"{key}.rotation_noise", HONOURED, f"{what}: prior sigma (rad) per axis", True
        ),
        Setting(
            file,
            f"{key}.R",
            HONOURED,
            f"{what}: the prior's square-root information (36 numbers, GTSAM order [rot; trans], "
            "column-major as TagSLAM reads it) instead of the sigmas",
        ),
    ]


def _board_rows(kind: str, layout: str) -> list[Setting]:
    """The layout keys of a ``board`` or ``staggered_board`` body (TagSLAM's board.cpp)."""
    k = f"bodies.<b>.{kind}"
    t = TAGSLAM_YAML
    return [
        Setting(t, f"{k}.tag_start_id", HONOURED, f"the first generated tag's id; {layout}"),
        Setting(t, f"{k}.tag_size", HONOURED, "m, every generated tag (tags.sizes)"),
        Setting(
            t,
            f"{k}.tag_spacing",
            HONOURED,
            "gap between tags as a fraction of tag_size: pitch = tag_size (1 + tag_spacing)",
        ),
        Setting(t, f"{k}.tag_rows", HONOURED, "rows of the layout"),
        Setting(t, f"{k}.tag_columns", HONOURED, "columns of the layout"),
        Setting(t, f"{k}.tag_bits", NO_EFFECT, "stored by TagSLAM and never used"),
        Setting(
            t,
            f"{k}.tag_rotation_noise",
            HONOURED,
            "rad, isotropic sigma of each generated tag on the board: of its prior combined with "
            "the body pose's (a posed body), or of its layout factor (tags.boards; at least "
            "1e-5 in the graph, TagSLAM's default being 0)",
        ),
        Setting(t, f"{k}.tag_position_noise", HONOURED, "m, likewise"),
        Setting(
            t,
            f"{k}.pose.position",
            HONOURED,
            "T_board_body (m): the body origin in the board frame, so T_body_tag = "
            "pose^-1 T(centre) (TagSLAM's code; its docs state the inverse)",
            True,
        ),
        Setting(t, f"{k}.pose.rotation", HONOURED, "angle-axis (rad) of T_board_body", True),
    ]


def _solver_rows() -> list[Setting]:
    """``tagslam_parameters`` of TagSLAM's incremental solver: its schedule and trial gates."""
    p, t = "tagslam_parameters", TAGSLAM_YAML
    schedule = "its final full LM solves the same objective as tagslam's backend"
    return [
        Setting(
            t,
            f"{p}.optimizer_mode",
            NO_EFFECT,
            f"TagSLAM's incremental solver schedule (full, slow or fast iSAM2); {schedule}",
        ),
        Setting(
            t,
            f"{p}.max_num_incremental_opt",
            NO_EFFECT,
            f"incremental steps between TagSLAM's full LM runs; {schedule}",
        ),
        Setting(
            t,
            f"{p}.ambiguity_angle_threshold",
            NO_EFFECT,
            "deg: TagSLAM's gate on placing a new pose from a flip-ambiguous view (with "
            "max_ambiguity_ratio); the view still enters its objective; tagslam's own gate is "
            "observation.ambiguity_ratio",
        ),
        Setting(
            t,
            f"{p}.max_ambiguity_ratio",
            NO_EFFECT,
            "the same gate's ratio of the two pose minima's errors; tagslam's own gate is "
            "observation.ambiguity_ratio",
        ),
        Setting(
            t,
            f"{p}.max_subgraph_error",
            NO_EFFECT,
            "TagSLAM's outlier gate on a frame's trial solve (one corner's 0.5 (r/sigma)^2; 50: "
            "about 10 sigma); tagslam's own gates take its place "
            "(observation.max_reprojection_error_px, backend.gate_chi2)",
        ),
        Setting(
            t,
            f"{p}.subgraph_abs_prior_position_noise",
            NO_EFFECT,
            "m: pins estimated poses in TagSLAM's trial subgraphs (initial values, its gate), "
            "not in its objective",
        ),
        Setting(t, f"{p}.subgraph_abs_prior_rotation_noise", NO_EFFECT, "rad: likewise"),
    ]


def _parameter_rows() -> list[Setting]:
    """``tagslam_parameters`` of the measurements: noise, which views and frames count."""
    p, t = "tagslam_parameters", TAGSLAM_YAML
    return [
        Setting(
            t,
            f"{p}.pixel_noise",
            HONOURED,
            "observation.pixel_sigma: corner sigma (px) per image coordinate; absent: TagSLAM's "
            "1; TagSLAM's corner factors have no robust kernel, so a setup runs with "
            "backend.robust_kernel none, and every detection is one, a flipped or misread quad "
            "too (backend.corners_switched_views)",
        ),
        Setting(
            t,
            f"{p}.minimum_viewing_angle",
            HONOURED,
            "observation.min_view_angle_deg (deg, line of sight to the tag centre against the tag "
            "plane; absent: TagSLAM's 20): tagslam drops such a view, TagSLAM only refuses it to "
            "place a new pose and uses it once the poses are placed otherwise",
        ),
        Setting(
            t,
            f"{p}.use_approximate_sync",
            HONOURED,
            "true: with several cameras, input.sync_tolerance_s 0.02 (messages this close are one "
            "frame; TagSLAM's ApproximateTime pairs one message per camera however far apart); "
            "false: exact stamps, as tagslam's default",
        ),
        Setting(
            t,
            f"{p}.sync_queue_size",
            NO_EFFECT,
            "ApproximateTime's queue length; tagslam pairs by stamp, with no queue",
        ),
        Setting(
            t,
            f"{p}.minimum_tag_area",
            HONOURED,
            "observation.min_tag_area_px = half of it (px^2): TagSLAM's shoelace sum is not "
            "halved, so its 'area' is twice the quad's; absent, tagslam keeps its 100 px^2 "
            "where TagSLAM has 0. Such a detection places nothing, and joins the corner "
            "refinement where its frame and tag are estimated (backend.corners_small_tags), as "
            "TagSLAM adds its factor before the area check and uses it once the poses are placed",
        ),
        Setting(t, f"{p}.amnesia", NO_EFFECT, "TagSLAM reads amnesia at the top level only"),
        Setting(t, f"{p}.warn_unknown_tags", NO_EFFECT, "never read by TagSLAM (logging)"),
    ]


def _top_rows() -> list[Setting]:
    t = TAGSLAM_YAML
    unused = "required by TagSLAM and never used (its only use is commented out)"
    rows = [
        Setting(t, "body_defaults.position_noise", NO_EFFECT, f"m: {unused}"),
        Setting(t, "body_defaults.rotation_noise", NO_EFFECT, f"rad: {unused}"),
        Setting(
            t,
            "default_body",
            HONOURED,
            "tags of ids no body lists are this body's: estimated, of its default_tag_size "
            "(tags.size); without default_body they are dropped at read time, as TagSLAM does; "
            "a moving default_body carries them (bodies.default: their pose on it estimated)",
        ),
        Setting(t, "warn_ignore_tags", NO_EFFECT, "logging only"),
        Setting(
            t,
            "amnesia",
            HONOURED,
            "true (bodies.amnesia): as TagSLAM's reset to the priors every frame, the body "
            "graph solves each frame from its observations and the priors (tags on moving bodies, "
            "a static rig and its cameras), and the fake odometry from the body's last pose; with "
            "a moving rig without odometry, the rig's pose of each frame and a copy of each map "
            "tag with a prior it sees are solved in that frame too (tags.yaml: each tag's copy "
            "of the last frame that saw it, TagSLAM's last graph); false, TagSLAM's default: one "
            "graph over the whole run",
        ),
        Setting(
            t,
            "max_hamming_distance",
            HONOURED,
            "detections whose hamming (the bag's apriltag_msgs) exceeds it are dropped at read "
            "time, before tag_id_remap; TagSLAM's default 100 keeps all",
        ),
        Setting(
            t,
            "squash[].time",
            HONOURED,
            "s (a number or 'SEC.NSEC'): the ids are dropped from the detections of this stamp "
            "(within 1e-6 s of each message's own), after the hamming filter and before "
            "tag_id_remap; absent or 0: from every message of its camera",
        ),
        Setting(
            t,
            "squash[].camera",
            HONOURED,
            "only this camera's detections (absent, with a time: every camera's); an entry "
            "without a time replaces an earlier one of its camera, as TagSLAM's map does",
        ),
        Setting(t, "squash[].tags", HONOURED, "the ids squash drops (as detected, before remaps)"),
        Setting(
            t,
            "tag_id_remap[].id",
            HONOURED,
            "detections of this id get another at read time (after the hamming filter); the new "
            "id is an ordinary id",
        ),
        Setting(t, "tag_id_remap[].remaps[].remap_id", HONOURED, "the new id; a later entry wins"),
        Setting(
            t,
            "tag_id_remap[].remaps[].camera",
            HONOURED,
            "only this camera's detections (its cameras.yaml name); absent: every camera's",
        ),
        Setting(
            t,
            "tag_id_remap[].remaps[].start_time",
            HONOURED,
            "s, inclusive, against each message's own stamp (ROS1 TagSLAM; ROS2 uses the frame's)",
        ),
        Setting(t, "tag_id_remap[].remaps[].end_time", HONOURED, "s, inclusive"),
    ]
    rows += _measurement_rows()
    return rows


def _measurement_rows() -> list[Setting]:
    t, h = TAGSLAM_YAML, HONOURED
    d, c, p = (f"{m}[].<m>" for m in MEASUREMENTS)
    corner = "TagSLAM's corner 0..3 of the tag (0 bottom left, counter-clockwise)"
    return [
        Setting(t, f"{d}.tag1", h, "measurements.distances: the first tag (on a static body)"),
        Setting(t, f"{d}.tag2", h, "the second tag (on a static body)"),
        Setting(t, f"{d}.corner1", h, f"the first tag's {corner}"),
        Setting(t, f"{d}.corner2", h, f"the second tag's {corner}"),
        Setting(t, f"{d}.distance", h, "m, between the two corners in the world"),
        Setting(t, f"{d}.noise", h, "m, sigma of the distance"),
        Setting(t, f"{c}.tag", h, "measurements.coordinates: the tag (on a static body)"),
        Setting(t, f"{c}.corner", h, corner),
        Setting(t, f"{c}.length", h, "m: direction . corner (world) = length"),
        Setting(t, f"{c}.noise", h, "m, sigma of the length"),
        Setting(t, f"{c}.direction", h, "unit 3-vector in the world frame"),
        Setting(
            t,
            f"{p}.tags",
            h,
            "measurements.coordinates of each tag's centre (corner -1), named <m>_tag_<id>",
        ),
        Setting(t, f"{p}.distance", h, "m: direction . centre (world) = distance"),
        Setting(
            t,
            f"{p}.noise",
            h,
            "m, sigma per tag; every plane is used, where TagSLAM keeps the last one listed only",
        ),
        Setting(t, f"{p}.direction", h, "unit 3-vector in the world frame"),
    ]


def _body_rows() -> list[Setting]:
    t, b = TAGSLAM_YAML, "bodies.<b>"
    rows = [
        Setting(
            t,
            f"{b}.type",
            HONOURED,
            "simple; board or staggered_board: its tags are generated from the layout; on a "
            "static body with a pose they are known tags, on one without a pose tags.boards (isam2 "
            "and batch estimate the board's pose, each tag tied to it by its layout; chain maps "
            "them as independent tags); on a moving body its tags' layout on the body",
        ),
        Setting(
            t,
            f"{b}.is_static",
            HONOURED,
            "static bodies hold the map's tags; the moving body the cameras are on is the rig "
            "(a pose per frame); another moving body with tags is one of bodies.moving (a pose per "
            "frame it is seen in, its tags' poses on it: backends/graph_bodies.py); a moving body "
            "without tags or cameras changes nothing",
            unless="a moving rig that carries tags",
        ),
        *_pose_rows(t, f"{b}.pose", "a static body's T_map_body", unless="on a moving body"),
        Setting(
            t,
            f"{b}.default_tag_size",
            HONOURED,
            "m: size of its tags listed without one, and of unlisted tags if it is the "
            "default_body (tags.size)",
        ),
        Setting(t, f"{b}.tags[].id", HONOURED, "a tag of the body (ids are global)"),
        Setting(t, f"{b}.tags[].size", HONOURED, "m (tags.sizes); absent: its default_tag_size"),
        Setting(t, f"{b}.tags[].bits", NO_EFFECT, "stored by TagSLAM and never used"),
        *_pose_rows(
            t,
            f"{b}.tags[].pose",
            "T_body_tag of a known tag (tags.known: T_map_body T_body_tag, sigmas combined with "
            "the body's); on a static body without a pose, its layout on the body (tags.boards: "
            "the body's pose is estimated, as a board's); on a moving body, the prior on the "
            "tag's pose on the body (bodies.moving[].tags)",
            unless="on the moving rig",
        ),
        Setting(
            t,
            f"{b}.ignore_tags",
            HONOURED,
            "tags.ignore: their detections are dropped everywhere; TagSLAM only refuses to "
            "attach them to the default_body as new tags",
        ),
        Setting(
            t,
            f"{b}.max_hamming_distance",
            NO_EFFECT,
            "parsed by TagSLAM and never used; the top-level max_hamming_distance filters",
        ),
        Setting(
            t,
            f"{b}.override_tag_position_noise",
            HONOURED,
            "m: with override_tag_rotation_noise, both > 0, the isotropic prior sigma of every "
            "posed tag of the body (listed or generated)",
        ),
        Setting(t, f"{b}.override_tag_rotation_noise", HONOURED, "rad: likewise"),
        Setting(t, f"{b}.publish_covariance", NO_EFFECT, "covariances in TagSLAM's output only"),
        *_odometry_rows(),
        *_board_rows(
            "board",
            "ids run along +x (columns), then rows along +y; the board origin is the first tag's "
            "centre",
        ),
        *_board_rows(
            "staggered_board",
            "row r holds the columns c = r mod 2, r mod 2 + 2, ...; rows run along -y",
        ),
    ]
    return rows


def _odometry_rows() -> list[Setting]:
    t, b = TAGSLAM_YAML, "bodies.<b>"
    fake = (
        "with the other > 0 too: on the rig (no odom_topic), TagSLAM's fake odometry, the rig "
        "gets a pose every frame, tied to the previous frame's by an identity step of this "
        "sigma (an odometry stream at rest, odometry.min_sigma_*, alphas 0); on a moving body "
        "with tags, TagSLAM's zero-motion factor between the body's consecutive poses "
        "(bodies.moving[].motion_sigma_*)"
    )
    adaptive = (
        "odometry.adaptive (TagSLAM's noise: the step's deviation from constant velocity, "
        "clamped to [min, max] dt^2; on a moving body with tags bodies.moving[].odom_adaptive "
        "and odom_<name> of the same model); unused when odom_translation_noise and "
        "odom_rotation_noise are both > 0"
    )
    return [
        Setting(t, f"{b}.fake_odom_translation_noise", HONOURED, f"m: {fake}"),
        Setting(t, f"{b}.fake_odom_rotation_noise", HONOURED, f"rad: {fake}"),
        Setting(
            t,
            f"{b}.odom_topic",
            HONOURED,
            "the rig's odometry (nav_msgs/Odometry): a 6-DoF step between consecutive frames "
            "(odometry.planar false), of the fixed noises or else TagSLAM's adaptive one "
            "(odometry.adaptive); a setup without it uses no odometry. On a moving body with "
            "tags, its own odometry (bodies.moving[].odometry_topic): the step between its "
            "poses at consecutive frames in place of the fake odometry's, of the fixed noises "
            "per frame or else TagSLAM's adaptive one (bodies.moving[].odom_adaptive, the "
            "rig's model); the body then has a pose at every frame its odometry covers, "
            "those where no camera sees it carried by the odometry",
        ),
        Setting(
            t,
            f"{b}.odom_frame_id",
            NO_EFFECT,
            "TagSLAM binds the stream to the body by this child_frame_id and names its output "
            "so; tagslam takes odom_topic's stream as the rig's",
        ),
        Setting(
            t,
            f"{b}.T_body_odom.position",
            HONOURED,
            "T_body_odomframe (m): a step is T_body_odom dT T_body_odom^-1",
            True,
        ),
        Setting(t, f"{b}.T_body_odom.rotation", HONOURED, "angle-axis (rad) of T_body_odom", True),
        Setting(
            t,
            f"{b}.odom_translation_noise",
            HONOURED,
            "m per step, with odom_rotation_noise (both > 0): odometry.min_sigma_trans, alphas 0; "
            "tagslam's lateral sigma adds step length x rotation sigma; on a moving body with "
            "tags, bodies.moving[].odom_sigma_trans",
        ),
        Setting(t, f"{b}.odom_rotation_noise", HONOURED, "rad per step: odometry.min_sigma_rot"),
        *(
            Setting(t, f"{b}.{k}", HONOURED, f"{unit} -> {name}: {adaptive}")
            for k, unit, name in zip(
                ADAPTIVE_ODOMETRY_KEYS,
                ("m/s^2",) * 3 + ("rad/s^2",) * 3,
                (
                    "acceleration_min (default 5)",
                    "acceleration_min",
                    "acceleration_max (default 10 x min)",
                    "angular_acceleration_min (default 5)",
                    "angular_acceleration_min",
                    "angular_acceleration_max (default 10 x min)",
                ),
            )
        ),
    ]


def _camera_rows() -> list[Setting]:
    c = CAMERAS_YAML
    return [
        Setting(c, "<cam>.camera_model", NO_EFFECT, "TagSLAM requires pinhole, used no further"),
        Setting(c, "<cam>.intrinsics", HONOURED, "fx, fy, cx, cy (px)"),
        Setting(c, "<cam>.distortion_model", HONOURED, "radtan (plumb_bob) or equidistant"),
        Setting(c, "<cam>.distortion_coeffs", HONOURED, "the model's coefficients"),
        Setting(
            c,
            "<cam>.resolution",
            NO_EFFECT,
            "TagSLAM's estimation does not use it (tagslam: the size of images it detects in)",
        ),
        Setting(c, "<cam>.rostopic", NO_EFFECT, "images; the detections come from tagtopic"),
        Setting(c, "<cam>.tagtopic", HONOURED, "the camera's detections (apriltag_msgs)"),
        Setting(
            c,
            "<cam>.rig_body",
            HONOURED,
            "the body the cameras are on: a moving one is the rig, a pose per frame; a static "
            "one holds them at one pose (bodies.static_rig: its pose prior, the cameras' priors "
            "of camera_poses.yaml, in the body graph)",
        ),
        Setting(
            c,
            "<cam>.wiggle_rotation",
            HONOURED,
            "rad (default 1e-5), sigma of the camera's flex on its rig: with either wiggle above "
            "1e-5, calibration.wiggle, each frame's T_rig_cam a variable of the corner refinement "
            "tied to the extrinsic by these sigmas, as TagSLAM's per-frame camera pose (the "
            "pose-factor stages before it, and backend.factor_model pose, keep the rig rigid); "
            "up to 1e-5 the rig is rigid",
        ),
        Setting(c, "<cam>.wiggle_translation", HONOURED, "m (default 1e-5), likewise"),
        Setting(c, "<cam>.frameId", NO_EFFECT, "the camera's tf frame in TagSLAM's output"),
        Setting(c, "<cam>.frame_id", NO_EFFECT, "not read by ROS1 TagSLAM (its key is frameId)"),
        Setting(c, "<cam>.is_static", NO_EFFECT, "not a TagSLAM camera key"),
        Setting(c, "<cam>.image_transport", NO_EFFECT, "ROS2 TagSLAM's image decoding"),
        Setting(c, "<cam>.T_cam_body", NO_EFFECT, "read by TagSLAM v1 only (camera_poses.yaml)"),
        Setting(c, "<cam>.T_cn_cnm1", NO_EFFECT, "read by TagSLAM v1 only (camera_poses.yaml)"),
    ]


def _camera_pose_rows() -> list[Setting]:
    p = CAMERA_POSES_YAML
    fixed = (
        f"sigmas up to {RIGID_SIGMA:g}: the extrinsic is held fixed, as this prior does; looser: "
        "a prior on the extrinsic, estimated with the map (calibration.cameras; isam2, batch)"
    )
    return [
        Setting(
            p,
            "<cam>.pose.position",
            HONOURED,
            "T_rig_cam (m): the camera's extrinsic on its rig",
            True,
        ),
        Setting(p, "<cam>.pose.rotation", HONOURED, "angle-axis (rad) of T_rig_cam", True),
        Setting(
            p,
            "<cam>.pose.R",
            HONOURED,
            f"square-root information of the extrinsic's prior; {fixed}",
        ),
        Setting(p, "<cam>.pose.position_noise", HONOURED, f"m; {fixed}", True),
        Setting(p, "<cam>.pose.rotation_noise", HONOURED, f"rad; {fixed}", True),
    ]


SETTINGS: tuple[Setting, ...] = (
    *_parameter_rows(),
    *_solver_rows(),
    *_top_rows(),
    *_body_rows(),
    *_camera_rows(),
    *_camera_pose_rows(),
)
_BY_KEY: dict[tuple[str, str], Setting] = {(s.file, s.key): s for s in SETTINGS}
# every generic prefix of a row's key: a mapping that holds settings
_PREFIXES = {
    (s.file, ".".join(s.key.split(".")[:i]))
    for s in SETTINGS
    for i in range(1, s.key.count(".") + 1)
}
_CONTAINERS = _PREFIXES | {(f, k[:-2]) for f, k in _PREFIXES if k.endswith("[]")}


def find_setting(file: str, key: str) -> Setting | None:
    """The row of a generic ``key`` of ``file``; ``x``, ``y``, ``z`` of an xyz row find it too."""
    row = _BY_KEY.get((file, key))
    if row is None and key[-2:] in (".x", ".y", ".z"):
        parent = _BY_KEY.get((file, key[:-2]))
        row = parent if parent is not None and parent.xyz else None
    return row


def status_counts() -> dict[str, int]:
    """How many rows have each status."""
    out = {HONOURED: 0, NO_EFFECT: 0, NOT_IMPLEMENTED: 0}
    for s in SETTINGS:
        out[s.status] += 1
    return out


# --- the keys of a setup ------------------------------------------------------------------------


@dataclass(frozen=True)
class Entry:
    """One setting present in a setup: its ``key`` as written (``bodies.rig.odom_topic``,
    ``bodies.perch.tags[0].pose.position``), its generic key, its value and its row (None: not a
    TagSLAM setting)."""

    file: str
    key: str
    generic: str
    value: Any
    row: Setting | None


def entries(file: str, doc: Any) -> list[Entry]:
    """Every setting present in one setup file's document, in file order."""
    if not isinstance(doc, dict):
        return []
    out: list[Entry] = []
    for k, v in doc.items():
        k = str(k)
        if file == TAGSLAM_YAML and k == "bodies" and isinstance(v, list):
            for name, body in _named_items(v):
                out += _walk(file, body, f"bodies.{name}", "bodies.<b>")
        elif file == TAGSLAM_YAML and k in MEASUREMENTS and isinstance(v, list):
            for i, item in enumerate(v):
                for name, m in _named_items([item]):
                    out += _walk(file, m, f"{k}[{i}].{name}", f"{k}[].<m>")
        elif file in (CAMERAS_YAML, CAMERA_POSES_YAML):
            out += _walk(file, v, k, "<cam>")
        else:
            out += _walk(file, v, k, k)
    return out


def _named_items(items: list[Any]) -> Iterator[tuple[str, Any]]:
    """``- name: {...}`` list items (TagSLAM's bodies and measurements) as (name, mapping)."""
    for item in items:
        if isinstance(item, dict) and len(item) == 1:
            ((name, value),) = item.items()
            yield str(name), value


def _walk(file: str, value: Any, key: str, generic: str) -> list[Entry]:
    row = find_setting(file, generic)
    if row is not None or (file, generic) not in _CONTAINERS:
        if row is not None or value is not None:
            return [Entry(file, key, generic, value, row)]
        return []
    if isinstance(value, dict):
        out: list[Entry] = []
        for k, v in value.items():
            out += _walk(file, v, f"{key}.{k}", f"{generic}.{k}")
        return out
    if isinstance(value, list):
        out = []
        for i, item in enumerate(value):
            out += _walk(file, item, f"{key}[{i}]", f"{generic}[]")
        return out
    return [] if value is None else [Entry(file, key, generic, value, None)]


# --- what a setup uses that tagslam does not implement ------------------------------------------


@dataclass(frozen=True)
class Finding:
    """Settings of this setup that would change the result and that tagslam does not implement.

    ``keys``: the settings as written (the keys under each share their status); ``why``: the
    case; ``label``: how the error names them (``bodies.wand``, ``cam1``).
    """

    file: str
    keys: tuple[str, ...]
    why: str
    label: str


@dataclass
class Assessment:
    """:func:`assess`' answer: the findings, and the keys whose status here differs from their
    row's (key -> (status, why))."""

    findings: list[Finding]
    overrides: dict[tuple[str, str], tuple[str, str]]

    def add(self, file: str, keys: str | list[str], why: str, label: str = "") -> None:
        keys = [keys] if isinstance(keys, str) else keys
        self.findings.append(Finding(file, tuple(keys), why, label or keys[0]))
        for k in keys:
            self.overrides[(file, k)] = (NOT_IMPLEMENTED, why)

    def no_effect(self, file: str, key: str, why: str) -> None:
        self.overrides[(file, key)] = (NO_EFFECT, why)

    def status(self, e: Entry) -> tuple[str, str]:
        """The status of one entry in this setup, and what the line adds (the case)."""
        key = e.key
        while True:
            if (e.file, key) in self.overrides:
                return self.overrides[(e.file, key)]
            cut = max(key.rfind("."), key.rfind("["))
            if cut <= 0:
                break
            key = key[:cut]
        return (e.row.status, "") if e.row is not None else (UNKNOWN, "")


def _as_float(v: Any, default: float = -1.0) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return default


def sigmas_of_prior(pose: Any) -> tuple[float, float] | None:
    """The largest rotation (rad) and position (m) sigma of a TagSLAM pose prior: its
    ``rotation_noise``/``position_noise``, else its ``R`` (36 numbers, read column-major as
    TagSLAM reads them, as :func:`tagslam.io.calibration.read_camera_poses`: covariance
    ``(R^T R)^-1``); None when it has neither (or they do not
    parse)."""
    if not isinstance(pose, dict):
        return None
    if isinstance(pose.get("rotation_noise"), dict) and isinstance(
        pose.get("position_noise"), dict
    ):
        rot = [_as_float(pose["rotation_noise"].get(a), np.nan) for a in "xyz"]
        pos = [_as_float(pose["position_noise"].get(a), np.nan) for a in "xyz"]
        if np.all(np.isfinite(rot + pos)):
            return float(np.max(np.abs(rot))), float(np.max(np.abs(pos)))
        return None
    try:
        R = np.asarray(pose["R"], dtype=float).reshape(6, 6, order="F")
        sig = np.sqrt(np.diag(np.linalg.inv(R.T @ R)))
    except (KeyError, TypeError, ValueError, np.linalg.LinAlgError):
        return None
    return float(sig[:3].max()), float(sig[3:].max())


def assess(ts: dict, cameras: dict, poses: dict, rig: str | None) -> Assessment:
    """What in this setup tagslam does not implement (see :data:`SETTINGS`' ``unless``), and the
    keys that have no effect here. ``rig``: the body the cameras are on."""
    a = Assessment([], {})
    bodies = dict(_named_items(ts.get("bodies") or []))
    _assess_top(a, ts, bodies)
    for name, body in bodies.items():
        if isinstance(body, dict):
            _assess_body(a, name, body, name == rig)
    # cameras: every key is honoured (a camera missing from camera_poses.yaml, or with a prior
    # looser than rigid, is calibrated: calibration.cameras, backends/graph_cameras.py)
    return a


def _assess_top(a: Assessment, ts: dict, bodies: dict[str, Any]) -> None:
    t = TAGSLAM_YAML
    for key in ("squash", *MEASUREMENTS):
        if key in ts and not ts.get(key):
            a.no_effect(t, key, "empty")


def _assess_body(a: Assessment, name: str, body: dict, is_rig: bool) -> None:
    t, b = TAGSLAM_YAML, f"bodies.{name}"
    kind = body.get("type", "simple")
    if body.get("is_static", False):
        _assess_static_body(a, name, body)
        return
    if is_rig and (body.get("tags") or kind in BOARD_TYPES):
        keys = [f"{b}.{'tags' if kind == 'simple' else kind}", f"{b}.is_static"]
        a.add(t, keys, "a moving rig with tags", b)
    if "pose" in body:
        a.add(t, f"{b}.pose", "a pose on a moving body, which TagSLAM refuses", b)
    if is_rig:
        fake = all(_as_float(body.get(k)) > 0 for k in FAKE_ODOMETRY_KEYS)
        for k in FAKE_ODOMETRY_KEYS:
            if k in body and not fake:
                a.no_effect(t, f"{b}.{k}", "both must be > 0: TagSLAM's fake odometry is off")
            elif k in body and body.get("odom_topic"):
                a.no_effect(t, f"{b}.{k}", "the odom_topic's steps take the fake ones' place")
        _assess_odometry(a, b, body)
    elif not body.get("tags") and kind == "simple":
        a.no_effect(t, b, "a moving body without tags or cameras")
    else:
        _assess_moving_body(a, b, body)


def _assess_moving_body(a: Assessment, b: str, body: dict) -> None:
    """A moving body with tags (bodies.moving): its fake odometry is its motion model, its
    own odometry (fixed noises, else TagSLAM's adaptive noise) ties its consecutive poses."""
    t = TAGSLAM_YAML
    if not all(_as_float(body.get(k)) > 0 for k in FAKE_ODOMETRY_KEYS):
        for k in FAKE_ODOMETRY_KEYS:
            if k in body:
                a.no_effect(t, f"{b}.{k}", "both must be > 0: TagSLAM's fake odometry is off")
    if not body.get("odom_topic"):
        return
    fixed = ("odom_translation_noise", "odom_rotation_noise")
    if all(_as_float(body.get(k)) > 0 for k in fixed):
        for k in ADAPTIVE_ODOMETRY_KEYS:
            if k in body:
                a.no_effect(t, f"{b}.{k}", "the fixed odometry noises win")


def _assess_static_body(a: Assessment, name: str, body: dict) -> None:
    t, b = TAGSLAM_YAML, f"bodies.{name}"
    for k in body:
        if str(k).startswith(("odom_", "T_body_odom", "fake_odom_")):
            a.no_effect(t, f"{b}.{k}", "TagSLAM reads it for moving bodies only")


def _assess_odometry(a: Assessment, b: str, body: dict) -> None:
    """The rig's odometry noise: fixed per step (honoured) or TagSLAM's adaptive noise."""
    t = TAGSLAM_YAML
    if not body.get("odom_topic"):
        return
    fixed = all(
        _as_float(body.get(k)) > 0 for k in ("odom_translation_noise", "odom_rotation_noise")
    )
    if fixed:
        for k in ADAPTIVE_ODOMETRY_KEYS:
            if k in body:
                a.no_effect(t, f"{b}.{k}", "the fixed odometry noises win")


def format_findings(root: Any, findings: list[Finding]) -> str:
    """``ROOT/tagslam.yaml: a (why), b, c (why); ROOT/cameras.yaml: ...``: findings per file,
    those of one case named together."""
    parts = []
    for file in (TAGSLAM_YAML, CAMERAS_YAML, CAMERA_POSES_YAML):
        mine = [f for f in findings if f.file == file]
        if not mine:
            continue
        groups: dict[str, list[str]] = {}
        for f in mine:
            groups.setdefault(f.why, []).append(f.label)
        items = ", ".join(f"{', '.join(names)} ({why})" for why, names in groups.items())
        parts.append(f"{root}/{file}: {items}")
    return "; ".join(parts)


def describe(docs: dict[str, Any], assessment: Assessment) -> list[str]:
    """``tagslam inspect``: every setting present, per file: key = value, status, the line."""
    lines: list[str] = []
    for file in (TAGSLAM_YAML, CAMERAS_YAML, CAMERA_POSES_YAML):
        found = entries(file, docs.get(file))
        if not found:
            continue
        lines.append(f"  {file}:")
        for e in found:
            status, case = assessment.status(e)
            what = e.row.what if e.row is not None else "not a TagSLAM setting (TagSLAM ignores it)"
            if case and case != what:
                what = f"{what} [here: {case}]"
            lines.append(f"    {e.key} = {_short(e.value)}  [{status}] {what}")
    return lines


def _short(value: Any, limit: int = 60) -> str:
    """A value on one line, cut to ``limit`` characters."""
    if isinstance(value, dict) and set(value) <= {"x", "y", "z"}:
        text = ", ".join(f"{k}: {value[k]}" for k in value)
        text = "{" + text + "}"
    else:
        text = re.sub(r"\s+", " ", str(value))
    return text if len(text) <= limit else text[: limit - 3] + "..."
