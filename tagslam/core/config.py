"""Typed configuration: dataclass defaults, YAML presets in ``configs/``, ``--set`` overrides.

An unknown key or a value of the wrong type is a :class:`ConfigError` naming the key's dotted
path (``backend.robust_kernel``). The resolved configuration is written next to every result
(``config.resolved.yaml``) and can be passed back with ``--config`` to repeat a run.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from tagslam.core.bodies import BodiesConfig, KnownTag, check_bodies
from tagslam.core.corner_orders import CORNER_ORDERS
from tagslam.core.errors import ConfigError
from tagslam.core.geometry import T_from_pos_quat
from tagslam.core.measurements import MeasurementsConfig, check_measurements
from tagslam.core.resources import CONFIG_DIR, names_in

ROBUST_KERNELS = ("none", "huber", "cauchy", "tukey", "geman_mcclure")
BACKENDS = ("isam2", "chain", "batch", "odometry")
CORNER_REFINEMENTS = ("none", "subpix", "contour", "apriltag", "edges")
DETECTOR_ENGINES = ("auto", "opencv", "apriltag3", "eth")
# The AprilTag families both AprilTag 3 and OpenCV know (OpenCV draws and names them elsewhere).
APRILTAG3_FAMILIES = ("tag36h11", "tag25h9", "tag16h5")
APRILTAG3_REFINEMENTS = ("edges", "none")  # tagslam's line fit on top of AprilTag 3's, or not
ETH_REFINEMENTS = APRILTAG3_REFINEMENTS  # the same for the ETH detector's corners
FACTORIZATIONS = ("qr", "cholesky")


@dataclass
class DetectorConfig:
    """Tag detector settings. ``family: auto`` takes the sequence's tag family.

    ``engine``: ``opencv`` (OpenCV's ArucoDetector, every family), ``apriltag3`` (the AprilTag 3
    library from the optional ``pupil-apriltags`` package; tag36h11, tag25h9, tag16h5 with a
    1-bit border), ``eth`` (Kalibr's ETH AprilTags detector, package ``apriltags2-ethz``:
    tag36h11 with a 2-bit border, a Kalibr AprilGrid's tags) or ``auto`` (default): ``eth`` for
    tag36h11 with a 2-bit border (``tagslam.detection.detect.resolve_engine``), else ``opencv``.
    See ``benchmarks/results/corners.md`` and ``docs/configuration.md`` for their corner errors
    and speed.

    ``corner_refinement``: ``edges`` (default) refines the detector's corners by fitting a line
    to each side of the square (:mod:`tagslam.detection.corners`; with opencv, on top of its
    sub-pixel corners); ``subpix``, ``contour``, ``apriltag`` and ``none`` are OpenCV's own
    (``apriltag`` shifted onto the pixel-centre grid). With ``apriltag3`` only ``edges`` and
    ``none`` (its own corners) apply. ``refinement_*`` are OpenCV's.

    AprilTag 3's own settings (apriltag.h): ``quad_decimate`` finds quads on an image this many
    times smaller (faster; corners are then fitted on the full image if ``refine_edges``),
    ``quad_sigma`` Gaussian blur (px) before the quad search (negative: sharpen),
    ``decode_sharpening`` sharpening of the decoded bits.
    """

    family: str = "auto"
    engine: str = "auto"
    marker_border_bits: int = 1
    corner_refinement: str = "edges"
    refinement_window: int = 5
    refinement_max_iterations: int = 30
    refinement_min_accuracy: float = 0.01
    # 1, not the library's 2: on dt_apriltags' real 640x480 photos (tags of 20-40 px) decimating
    # by 2 finds 32 of the 51 tags that 1 finds, for ~3x less time (benchmarks/results/corners.md);
    # on the rendered sequences both find the same tags with the same corners.
    quad_decimate: float = 1.0
    quad_sigma: float = 0.0
    refine_edges: bool = True
    decode_sharpening: float = 0.25
    workers: int = 2
    cache: bool = True

    def check(self, family: str | None = None, engine: str | None = None) -> None:
        """ConfigError unless these settings can be used (for ``family`` if given, else for
        ``self.family`` unless that is ``auto``; by ``engine`` if given, else ``self.engine``:
        ``auto`` is checked as ``opencv``, the engine it falls back to)."""
        _check_choice("detector.engine", self.engine, DETECTOR_ENGINES)
        _check_choice("detector.corner_refinement", self.corner_refinement, CORNER_REFINEMENTS)
        engine = engine or self.engine
        fam = family if family is not None else self.family
        if engine == "eth":
            self._check_eth(fam)
        if engine != "apriltag3":
            return
        if fam != "auto" and fam not in APRILTAG3_FAMILIES:
            raise ConfigError(
                f"detector.engine: apriltag3 does not detect tag family '{fam}' (it detects "
                f"{', '.join(APRILTAG3_FAMILIES)}): set detector.engine: opencv"
            )
        if self.corner_refinement not in APRILTAG3_REFINEMENTS:
            raise ConfigError(
                f"detector.corner_refinement: '{self.corner_refinement}' is OpenCV's; with "
                f"detector.engine apriltag3 use {' or '.join(APRILTAG3_REFINEMENTS)} (AprilTag 3's "
                "own is detector.refine_edges)"
            )
        if self.marker_border_bits != 1:
            raise ConfigError(
                f"detector.marker_border_bits: apriltag3 reads tags with a 1-bit border only, got "
                f"{self.marker_border_bits} (a Kalibr AprilGrid's 2-bit tags): set "
                "detector.engine: opencv"
            )
        if not self.quad_decimate >= 1.0:
            raise ConfigError(
                f"detector.quad_decimate: must be at least 1, got {self.quad_decimate}"
            )
        if not self.decode_sharpening >= 0.0:
            raise ConfigError(
                f"detector.decode_sharpening: must be 0 or more, got {self.decode_sharpening}"
            )

    def _check_eth(self, fam: str) -> None:
        """The ETH detector reads Kalibr's tags only: tag36h11, 2-bit border."""
        if fam not in ("auto", "tag36h11") or self.marker_border_bits != 2:
            raise ConfigError(
                f"detector.engine: eth detects tag36h11 with a 2-bit border only (a Kalibr "
                f"AprilGrid's), got family '{fam}' with detector.marker_border_bits "
                f"{self.marker_border_bits}: set detector.engine: opencv or auto"
            )
        if self.corner_refinement not in ETH_REFINEMENTS:
            raise ConfigError(
                f"detector.corner_refinement: '{self.corner_refinement}' is OpenCV's; with "
                f"detector.engine eth use {' or '.join(ETH_REFINEMENTS)}"
            )
        if not (self.quad_decimate >= 1.0 or self.quad_decimate == 0.0):
            raise ConfigError(
                "detector.quad_decimate: must be at least 1, or 0 (by image size), got "
                f"{self.quad_decimate}"
            )
        if self.quad_decimate > 1.0 and self.corner_refinement != "edges":
            raise ConfigError(
                "detector.quad_decimate: with engine eth a decimated image's corners need "
                "detector.corner_refinement: edges (to be fitted on the full image)"
            )


@dataclass
class ObservationConfig:
    """From corners to a camera-from-tag pose with a 6x6 covariance.

    ``pixel_sigma`` (px) is the corner noise that the reprojection Jacobian carries into pose
    space; the sigma floors keep a very close tag from claiming impossible precision.
    Every observation keeps the other IPPE solution too, and the graph backends' chi-square gate
    takes whichever agrees with the frame (``backends/gate.py``). ``ambiguity_ratio``: an
    observation whose best solution's reprojection error is at least this share of the other's
    is flagged as ambiguous besides: it never places a frame alone, and a new tag seen only so
    needs two agreeing views; 1 flags none. ``min_view_angle_deg``: a line of sight closer than
    this to the tag's plane is rejected (``steep_view``); 0 rejects none.
    """

    pixel_sigma: float = 0.5
    min_sigma_rot: float = 1e-4
    min_sigma_trans: float = 1e-4
    max_reprojection_error_px: float = 4.0
    min_tag_area_px: float = 100.0
    min_view_angle_deg: float = 0.0
    ambiguity_ratio: float = 1.0


@dataclass
class OdometryConfig:
    """Odometry between-factors, noise as the odometry motion model (Probabilistic Robotics 5.4).

    Per step with rotation ``dr`` (rad) and translation ``dt`` (m), as AMCL parametrises it:
    ``sigma_rot = sqrt(alpha1 dr^2 + alpha2 dt^2)``,
    ``sigma_trans = sqrt(alpha3 dt^2 + alpha4 dr^2)``, each floored. A planar robot also gets
    tight sigmas on z, roll and pitch. The defaults are 4x the simulator's alphas (2x its random
    sigmas): wheel odometry also drifts systematically (the simulator's 0.3 deg/m heading bias,
    real wheels' unequal diameters), which a factor with only the random part's sigma would
    overweight (corridor seed 3: tag map 1.85 cm with the simulator's alphas, 0.70 cm with
    these).

    ``adaptive`` is TagSLAM's odometry noise instead (odometry_processor.cpp): a step of
    ``dt`` s gets isotropic sigmas of its deviation from constant velocity (the last step's),
    ``|dx - v_last dt|`` m and ``|da - w_last dt|`` rad, clamped to
    ``[acceleration_min, acceleration_max] dt^2`` and ``[angular_acceleration_min,
    angular_acceleration_max] dt^2`` (m/s^2, rad/s^2); the alphas and floors are then unused.

    ``at_rest``: the odometry is TagSLAM's fake one, zero steps between all frames (a TagSLAM
    setup's ``fake_odom_*``); it says nothing of how a robot moves, so a tag seen from one frame
    only joins the map at the end, as in a run without odometry.
    """

    use: bool = True
    at_rest: bool = False
    adaptive: bool = False
    acceleration_min: float = 5.0
    acceleration_max: float = 50.0
    angular_acceleration_min: float = 5.0
    angular_acceleration_max: float = 50.0
    alpha1: float = 0.008
    alpha2: float = 0.012
    alpha3: float = 0.012
    alpha4: float = 0.008
    min_sigma_rot: float = 1e-3
    min_sigma_trans: float = 2e-3
    planar: bool = True
    planar_sigma_z: float = 0.01
    planar_sigma_roll_pitch: float = 0.01


@dataclass
class AnchorConfig:
    """How the map frame is fixed (the gauge).

    ``tag_id: null`` puts the first tag seen at the origin, as the paper does; otherwise the
    named tag gets a prior at ``position``/``orientation`` (qx, qy, qz, qw) with these sigmas.
    """

    tag_id: int | None = None
    position: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    orientation: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 1.0])
    sigma_rot: float = 1e-6
    sigma_trans: float = 1e-6


@dataclass
class InputConfig:
    """How a recording is read: a bag, a TagSLAM setup, an image folder or a video.

    Empty lists and nulls choose automatically (``tagslam inspect`` says what it would use).
    ``tag_topics``: recorded detections (every tag-detection topic when empty; images are then
    not detected); ``image_topics``: images tagslam detects itself, used when there is no tag
    topic; ``odometry_topic``: null takes the bag's only odometry topic
    that no moving body names as its own, "" none;
    ``baseline_topics``: pose tracks recorded with the data (e.g. ``/amcl_pose``), evaluated
    beside tagslam's (null: every pose topic, [] none); ``robot_frame``: the frame /tf_static
    camera extrinsics and odometry are expressed in; ``sync_tolerance_s``: messages of several
    cameras this close in stamp are one frame (0: exact stamps); ``corner_order``: the corner
    order of recorded detections (see ``tagslam.core.corner_orders``); ``frame_rate``: Hz for image
    folders and videos without stamps; ``allow_unsupported``: run a TagSLAM setup that uses
    settings tagslam does not implement without them, after one warning naming them (false:
    stop with an error naming them; see ``tagslam.io.tagslam_settings``);
    ``tagslam_odometry_pairing``: a TagSLAM setup's odometry paired with its frames as TagSLAM's
    sync pairs it (``tagslam.io.tagslam_odometry``: test_22's track to 0.44 cm of TagSLAM's, where
    interpolating gives 5.8 cm and the better corner fit); false: interpolated at the frames'
    stamps, as any other recording's; ``tagslam_sync``: a TagSLAM setup's frames only where
    every tag topic has a message (TagSLAM's synchroniser, ``tagslam.cpp`` ``subscribe``); false:
    every frame, those of some cameras' messages too.
    """

    tag_topics: list[str] = field(default_factory=list)
    image_topics: list[str] = field(default_factory=list)
    odometry_topic: str | None = None
    baseline_topics: list[str] | None = None
    robot_frame: str = "base_link"
    sync_tolerance_s: float = 0.0
    corner_order: str = "auto"
    frame_rate: float | None = None
    allow_unsupported: bool = False
    tagslam_odometry_pairing: bool = False
    tagslam_sync: bool = False


@dataclass
class BoardConfig:
    """Tags on one rigid board whose pose is not known (:mod:`tagslam.core.boards`).

    Each of ``tags`` is a :class:`KnownTag` whose pose is ``T_board_tag`` and whose sigmas (rad,
    m) say how well the layout holds it. The isam2 and batch backends give the board a pose of
    its own, placed from the first of its tags to join the map, and tie every tag of it to that
    pose by its layout; the chain backend maps its tags as independent tags.
    """

    name: str = ""
    tags: list[KnownTag] = field(default_factory=list)


@dataclass
class TagsConfig:
    """What the configuration says about the tags, over what the sequence says.

    ``size`` replaces the sequence's default tag size, ``sizes`` sets it per id (m, edge of the
    black square); detections of ids in ``ignore`` are dropped (counted as ``ignored_tag``);
    ``known`` tags get pose priors (see :class:`KnownTag`); ``boards`` are rigid boards of tags
    (see :class:`BoardConfig`).
    """

    size: float | None = None
    sizes: dict[int, float] = field(default_factory=dict)
    ignore: list[int] = field(default_factory=list)
    known: list[KnownTag] = field(default_factory=list)
    boards: list[BoardConfig] = field(default_factory=list)


@dataclass
class CameraToCalibrate:
    """A camera whose ``T_robot_cam`` the isam2 and batch backends estimate (a variable of the
    graph, ``backends/graph_cameras.py``) instead of taking the calibration's as fixed.

    Without a ``position`` nothing is known of it: it is initialised from the frames in which
    the camera sees tags of the map. With one, ``position`` (m) and ``orientation`` (qx, qy,
    qz, qw) are a prior on ``T_robot_cam`` with ``covariance`` (36 numbers, 6x6 row by row,
    [rot; trans], right tangent), else ``sigma_rot`` (rad) / ``sigma_trans`` (m).
    """

    name: str = ""
    position: list[float] | None = None
    orientation: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 1.0])
    sigma_rot: float = 0.1
    sigma_trans: float = 0.1
    covariance: list[float] | None = None


@dataclass
class CameraWiggle:
    """A camera that flexes on its rig (TagSLAM's ``wiggle_rotation``/``wiggle_translation``):
    in the corner refinement each frame's ``T_robot_cam`` is a variable of its own, tied to the
    camera's extrinsic by these sigmas (rad, m) in the camera frame."""

    name: str = ""
    sigma_rot: float = 0.01
    sigma_trans: float = 0.01


@dataclass
class CalibrationConfig:
    """``calibration.cameras``: the cameras whose extrinsics are estimated (see
    :class:`CameraToCalibrate`); the chain and odometry backends leave their observations out.
    ``calibration.wiggle``: the cameras that flex per frame (see :class:`CameraWiggle`)."""

    cameras: list[CameraToCalibrate] = field(default_factory=list)
    wiggle: list[CameraWiggle] = field(default_factory=list)


@dataclass
class BackendConfig:
    """Which backend, and the factor-graph settings shared by isam2 and batch.

    ``factorization`` is iSAM2's: Cholesky (fast), re-factorised with QR if it ever reports an
    indeterminate system on a graph that is well posed (see ``backends/isam2.py``).
    ``revisit_unplaced``: a frame whose tags are not in the map yet when it comes (before the
    first known tag is seen, say) is kept and placed as soon as one of its tags joins the map,
    so the final trajectory has it (the online one does not).
    """

    name: str = "isam2"
    robust_kernel: str = "huber"
    robust_param: float = 1.345
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 1
    factorization: str = "cholesky"
    batch_max_iterations: int = 100
    covariances: bool = True
    revisit_unplaced: bool = True
    ambiguity_continuity_s: float = 1.0
    odometry_kernel: str = "none"
    odometry_kernel_param: float = 1.345
    prior_kernel: str = "none"
    prior_kernel_param: float = 1.345
    gate_chi2: float = 27.86
    gate_min_sigma_rot: float = 2.0e-3
    gate_min_sigma_trans: float = 5.0e-3
    gate_max_slip_m: float = 0.5
    gate_max_slip_deg: float = 30.0
    # each agreeing set's observations pairwise consistent (backends/gate_mutual.py)
    gate_mutual: bool = False
    new_tag_sightings: int = 2
    marginal_refresh_frames: int = 50
    polish: bool = True
    polish_max_factors: int = 30000
    # factor_model: "corners" (isam2/batch re-solve at the end with each detection's 4 corner
    # reprojection residuals instead of its pose factor, as TagSLAM; backends/reprojection.py) or
    # "pose" (the pose factors only: one per detection, covariance from the reprojection
    # Jacobian). Corners by default: tag map 2-4x smaller on the corridor and tag NEES near 6
    # where the pose factors' is 10-21 (docs/design.md, "Corner refinement").
    factor_model: str = "corners"
    corners_max_iterations: int = 50
    corners_relative_tolerance: float = 1e-5
    # corners_small_tags: detections below observation.min_tag_area_px, kept out of the graph
    # (they place nothing), still join the corner refinement where their frame and tag are
    # estimated, as TagSLAM's minimum_tag_area does (a TagSLAM setup with one turns it on)
    corners_small_tags: bool = False
    # corners_steep_views: detections below observation.min_view_angle_deg, which place nothing,
    # still join the final corner solve (refinement, body graph) where their frame and tag are
    # estimated, as TagSLAM's minimum_viewing_angle does (graph_updater.cpp init_from_proj_factor
    # refuses the view to initialise a pose only); a TagSLAM setup turns it on
    corners_steep_views: bool = False
    # corners_switched_views: an observation that took its other IPPE solution and fits it worse
    # than 2 pixel_sigma RMS (a flipped or misread quad) joins the final corner solve with its
    # corners, as every detection is a corner factor in TagSLAM; off, its pose factor stays
    # (backends/graph_end.py corner_observations); a TagSLAM setup turns it on
    corners_switched_views: bool = False
    # isam2: a frame joins the graph only when it brings something new (backends/keyframes.py)
    keyframes: bool = True
    keyframe_distance_m: float = 0.3
    keyframe_angle_deg: float = 15.0
    keyframe_interval_s: float = 3.0
    keyframe_tag_observations: int = 5
    keyframe_interval_observations: int = 10  # tags seen so often force no keyframe by interval
    keyframe_polish_max_factors: int = 300000  # the final solve with skipped frames, at most


MAP_UNCERTAINTY = ("prior", "fixed")
FACTOR_MODELS = ("pose", "corners")


@dataclass
class LocalizeConfig:
    """``tagslam localize``: robot poses against a saved map (:mod:`tagslam.pipeline.localize`).

    ``lag_s``: the fixed-lag smoother's window (s); older poses are marginalised, so the cost
    of a frame is bounded. ``map_uncertainty``: ``prior`` adds each map tag's stored marginal
    covariance to its observations' (tags without one are exact), ``fixed`` holds every tag
    exact. ``add_new_tags``: place tags not in the map from the localized poses and write them
    to the result's tags.yaml (they are not used to localize). ``covariances``: keep each pose's
    marginal (for the NEES with ground truth). The gate, robust kernel and odometry noise are
    the ``backend`` and ``odometry`` sections'.
    """

    lag_s: float = 2.0
    map_uncertainty: str = "prior"
    add_new_tags: bool = False
    covariances: bool = True


@dataclass
class Config:
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    anchor: AnchorConfig = field(default_factory=AnchorConfig)
    tags: TagsConfig = field(default_factory=TagsConfig)
    input: InputConfig = field(default_factory=InputConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    localize: LocalizeConfig = field(default_factory=LocalizeConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    # distances between tag corners and coordinates of corners (core/measurements.py)
    measurements: MeasurementsConfig = field(default_factory=MeasurementsConfig)
    # moving bodies with tags and a static rig (core/bodies.py, backends/graph_bodies.py)
    bodies: BodiesConfig = field(default_factory=BodiesConfig)

    def validate(self) -> None:
        """ConfigError naming the first key whose value cannot be used, section by section."""
        self._check_backend_choices()
        self._check_localize()
        self._check_gate()
        _check_choice("backend.factorization", self.backend.factorization, FACTORIZATIONS)
        self.detector.check()
        self._check_positive()
        if len(self.anchor.position) != 3 or len(self.anchor.orientation) != 4:
            raise ConfigError("anchor: position needs 3 numbers and orientation 4 (qx, qy, qz, qw)")
        if self.detector.workers < 1:
            raise ConfigError(f"detector.workers: must be at least 1, got {self.detector.workers}")
        self._check_tags()
        check_measurements(self.measurements, self.tags.ignore)
        self._check_input()
        self._check_calibration()
        map_tags = {k.id for k in self.tags.known} | {
            k.id for b in self.tags.boards for k in b.tags
        }
        check_bodies(self.bodies, self.tags.ignore, {int(t) for t in map_tags if t is not None})
        if self.anchor.tag_id is not None and self.tags.known:
            raise ConfigError(
                "anchor.tag_id and tags.known both fix the map frame: use one of them"
            )

    def _check_backend_choices(self) -> None:
        b = self.backend
        _check_choice("backend.name", b.name, BACKENDS)
        _check_choice("backend.robust_kernel", b.robust_kernel, ROBUST_KERNELS)
        _check_choice("backend.odometry_kernel", b.odometry_kernel, ROBUST_KERNELS)
        _check_choice("backend.prior_kernel", b.prior_kernel, ROBUST_KERNELS)
        _check_choice("backend.factor_model", b.factor_model, FACTOR_MODELS)

    def _check_localize(self) -> None:
        loc = self.localize
        _check_choice("localize.map_uncertainty", loc.map_uncertainty, MAP_UNCERTAINTY)
        if not loc.lag_s > 0:
            raise ConfigError(f"localize.lag_s: must be positive, got {loc.lag_s}")

    def _check_gate(self) -> None:
        """What the graph admits: the chi-square gate, new tags' sightings, steep views."""
        b, o = self.backend, self.observation
        if not b.gate_chi2 >= 0:
            raise ConfigError(f"backend.gate_chi2: must be 0 (off) or more, got {b.gate_chi2}")
        if b.new_tag_sightings < 1:
            raise ConfigError(
                f"backend.new_tag_sightings: must be at least 1, got {b.new_tag_sightings}"
            )
        if not 0 <= o.min_view_angle_deg < 90:
            raise ConfigError(
                f"observation.min_view_angle_deg: must be in [0, 90), got {o.min_view_angle_deg}"
            )

    def _check_positive(self) -> None:
        """Sigmas, kernel widths and refresh intervals: 0 or less would divide by zero."""
        b, o = self.backend, self.observation
        positive = {
            "observation.pixel_sigma": o.pixel_sigma,
            "observation.min_sigma_rot": o.min_sigma_rot,
            "observation.min_sigma_trans": o.min_sigma_trans,
            "backend.robust_param": b.robust_param,
            "backend.odometry_kernel_param": b.odometry_kernel_param,
            "backend.prior_kernel_param": b.prior_kernel_param,
            "backend.gate_min_sigma_rot": b.gate_min_sigma_rot,
            "backend.gate_min_sigma_trans": b.gate_min_sigma_trans,
            "backend.marginal_refresh_frames": b.marginal_refresh_frames,
            "backend.keyframe_distance_m": b.keyframe_distance_m,
            "backend.keyframe_angle_deg": b.keyframe_angle_deg,
            "backend.keyframe_interval_s": b.keyframe_interval_s,
            "anchor.sigma_rot": self.anchor.sigma_rot,
            "anchor.sigma_trans": self.anchor.sigma_trans,
            "odometry.min_sigma_rot": self.odometry.min_sigma_rot,
            "odometry.min_sigma_trans": self.odometry.min_sigma_trans,
        }
        for key, v in positive.items():
            if not v > 0:
                raise ConfigError(f"{key}: must be positive, got {v}")
        odo = self.odometry
        for kind in ("", "angular_") if odo.adaptive else ():
            # the bounds of TagSLAM's adaptive noise, as bodies.moving[]'s (a negative one was
            # GTSAM's traceback; tests/test_config.py)
            low, high = (
                getattr(odo, f"{kind}acceleration_min"),
                getattr(odo, f"{kind}acceleration_max"),
            )
            if not 0 < low <= high:
                raise ConfigError(
                    f"odometry.{kind}acceleration_min {low:g} and _max {high:g} must be "
                    "0 < min <= max"
                )

    def _check_tags(self) -> None:
        t = self.tags
        if t.size is not None and not t.size > 0:
            raise ConfigError(f"tags.size: must be positive, got {t.size}")
        for tid, size in t.sizes.items():
            if not size > 0:
                raise ConfigError(f"tags.sizes.{tid}: must be positive, got {size}")
        seen: set[int] = set()
        for i, k in enumerate(t.known):
            where = f"tags.known[{i}]"
            if k.id is None or k.position is None:
                raise ConfigError(f"{where}: needs an 'id' and a 'position' [x, y, z]")
            if k.id in seen:
                raise ConfigError(f"{where}: tag {k.id} is known twice")
            seen.add(k.id)
            _check_known_tag(k, f"{where} (tag {k.id})")
            if k.id in t.ignore:
                raise ConfigError(f"{where}: tag {k.id} is both known and in tags.ignore")
        self._check_boards(seen)

    def _check_boards(self, known: set[int]) -> None:
        """Each board tag once, on one board, neither known nor ignored; its layout valid."""
        on_board: set[int] = set()
        for i, b in enumerate(self.tags.boards):
            for j, k in enumerate(b.tags):
                where = f"tags.boards[{i}].tags[{j}]"
                if k.id is None or k.position is None:
                    raise ConfigError(f"{where}: needs an 'id' and a 'position' [x, y, z]")
                _check_known_tag(k, f"{where} (tag {k.id})")
                if k.id in on_board:
                    raise ConfigError(f"{where}: tag {k.id} is on a board twice")
                if k.id in known or k.id in self.tags.ignore:
                    what = "known" if k.id in known else "in tags.ignore"
                    raise ConfigError(f"{where}: tag {k.id} is on a board and {what}")
                on_board.add(k.id)

    def _check_input(self) -> None:
        i = self.input
        if not i.sync_tolerance_s >= 0:
            raise ConfigError(
                f"input.sync_tolerance_s: must be 0 or more, got {i.sync_tolerance_s}"
            )
        if i.frame_rate is not None and not i.frame_rate > 0:
            raise ConfigError(f"input.frame_rate: must be positive, got {i.frame_rate}")
        _check_choice("input.corner_order", i.corner_order, CORNER_ORDERS)

    def _check_calibration(self) -> None:
        seen: set[str] = set()
        for i, c in enumerate(self.calibration.cameras):
            where = f"calibration.cameras[{i}]"
            if not c.name or c.name in seen:
                raise ConfigError(f"{where}: needs a camera 'name', once per camera")
            seen.add(c.name)
            if c.position is not None and (len(c.position) != 3 or len(c.orientation) != 4):
                raise ConfigError(f"{where}: position needs 3 numbers and orientation 4")
            if c.covariance is not None and len(c.covariance) != 36:
                raise ConfigError(f"{where}: covariance needs 36 numbers (6x6, [rot; trans])")
            if not (c.sigma_rot > 0 and c.sigma_trans > 0):
                raise ConfigError(f"{where}: sigma_rot and sigma_trans must be positive")
        for i, w in enumerate(self.calibration.wiggle):
            if not w.name or not (w.sigma_rot > 0 and w.sigma_trans > 0):
                raise ConfigError(
                    f"calibration.wiggle[{i}]: needs a camera 'name' and positive sigma_rot and "
                    "sigma_trans"
                )

    def known_tag_poses(self) -> dict[int, np.ndarray]:
        """``T_world_tag`` of every known tag, by id."""

        poses: dict[int, np.ndarray] = {}
        for i, k in enumerate(self.tags.known):
            if k.id is None or k.position is None:  # validate() refuses these
                raise ConfigError(f"tags.known[{i}]: needs an 'id' and a 'position' [x, y, z]")
            poses[int(k.id)] = T_from_pos_quat(np.array(k.position), np.array(k.orientation))
        return poses

    @property
    def map_frame(self) -> str:
        """``anchor_pose``, ``known_tags`` (both: the user's world frame) or ``first_tag``."""
        if self.anchor.tag_id is not None:
            return "anchor_pose"
        return "known_tags" if self.tags.known else "first_tag"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _check_choice(key: str, value: str, choices: Collection[str]) -> None:
    """ConfigError unless ``value`` is one of ``choices`` (the message lists them)."""
    if value not in choices:
        raise ConfigError(f"{key}: '{value}' is not one of {', '.join(choices)}")


def _check_known_tag(k: KnownTag, where: str) -> None:
    """The pose prior of one known tag: its shapes, a unit quaternion, positive sigmas."""
    if k.position is None or len(k.position) != 3 or len(k.orientation) != 4:
        raise ConfigError(f"{where}: position needs 3 numbers and orientation 4 (qx, qy, qz, qw)")
    if abs(float(np.linalg.norm(k.orientation)) - 1.0) > 1e-3:
        raise ConfigError(f"{where}: orientation is not a unit quaternion")
    if not (k.sigma_rot > 0 and k.sigma_trans > 0):
        raise ConfigError(f"{where}: sigma_rot and sigma_trans must be positive")


# a number in exponent notation without a dot (1e-7, 5E3), which YAML 1.1 reads as a string
# (tests/test_config.py::test_a_float_in_exponent_notation_is_a_number)
_YAML11_EXPONENT = re.compile(r"[-+]?\d+(\.\d*)?[eE][-+]?\d+")


def _coerce(value: Any, tp: Any, path: str) -> Any:
    """Check ``value`` against the annotation ``tp``; errors name the key's path."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None:
            if type(None) in args:
                return None
            raise ConfigError(f"{path}: must not be empty (null)")
        errors = []
        # Try str last so that a number stays a number.
        for a in sorted((a for a in args if a is not type(None)), key=lambda a: a is str):
            try:
                return _coerce(value, a, path)
            except ConfigError as exc:
                errors.append(str(exc))
        names = " or ".join(getattr(a, "__name__", str(a)) for a in args if a is not type(None))
        raise ConfigError(f"{path}: expected {names}, got {value!r}")
    if origin is list:
        (item,) = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        return [_coerce(v, item, f"{path}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        kt, vt = typing.get_args(tp)
        if value is None:
            return {}
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a mapping, got {value!r}")
        out = {}
        for k, v in value.items():
            if kt is int and isinstance(k, str) and k.strip().lstrip("-").isdigit():
                k = int(k)
            out[_coerce(k, kt, f"{path} key")] = _coerce(v, vt, f"{path}.{k}")
        return out
    if dataclasses.is_dataclass(tp):
        return dataclass_from_dict(tp, value, path)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{path}: expected true or false, got {value!r}")
    if tp is float:
        if isinstance(value, str) and _YAML11_EXPONENT.fullmatch(value.strip()):
            value = float(value)  # YAML 1.1 (PyYAML) reads 1e-7 as a string: it is the number
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            return float(value)
        raise ConfigError(f"{path}: expected a finite number, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{path}: expected an integer, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{path}: expected a string, got {value!r}")
    raise ConfigError(f"{path}: unsupported type {tp}")


def dataclass_from_dict(cls: Any, data: Any, path: str = "", root: str = "config") -> Any:
    """A dataclass from a mapping, checking every key and type; errors name the key's path."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path or root}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    prefix = f"{path}." if path else ""
    for k in data:
        if k not in names:
            raise ConfigError(f"{prefix}{k}: unknown key (known: {', '.join(names)})")
    return cls(**{k: _coerce(v, hints[k], f"{prefix}{k}") for k, v in data.items()})


def merge_dicts(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge_dicts(out[k], v)
        else:
            out[k] = v
    return out


def preset_names() -> list[str]:
    return names_in(CONFIG_DIR)


def resolve_config_path(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        if not p.is_file():
            raise ConfigError(f"{p}: config file not found")
        return p
    candidate = CONFIG_DIR / f"{name_or_path}.yaml"
    if candidate.is_file():
        return candidate
    raise ConfigError(
        f"config '{name_or_path}': neither a file nor a preset "
        f"(presets: {', '.join(preset_names()) or 'none'})"
    )


def parse_override(item: str) -> tuple[list[str], Any]:
    """``backend.robust_kernel=cauchy`` -> (['backend', 'robust_kernel'], 'cauchy').

    The value is read as YAML (a number stays a number); text that is not YAML stays text.
    """
    if "=" not in item:
        raise ConfigError(
            f"--set {item}: expected key=value (for example backend.robust_kernel=cauchy)"
        )
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"--set {item}: empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    return key.split("."), value


def overrides_to_dict(items: list[str]) -> dict[str, Any]:
    """``["a.b=1", "a.c=x"]`` -> ``{"a": {"b": 1, "c": "x"}}`` (configs and scenarios alike)."""
    out: dict[str, Any] = {}
    for item in items:
        keys, value = parse_override(item)
        node = out
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {item}: '{k}' is set to a value above, not a section")
        node[keys[-1]] = value
    return out


def load_config(
    name_or_path: str | Path | None = "default",
    overrides: list[str] | None = None,
    extra: dict[str, Any] | None = None,
) -> Config:
    """Defaults, then the preset or file, then ``extra`` (CLI flags), then ``--set`` overrides."""
    data: dict[str, Any] = {}
    if name_or_path is not None:
        path = resolve_config_path(name_or_path)
        try:
            loaded = yaml.safe_load(path.read_text(encoding="utf-8"))
        except UnicodeDecodeError:
            raise ConfigError(f"{path}: not UTF-8 text") from None
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: malformed YAML ({str(exc).splitlines()[0]})") from None
        if loaded is not None and not isinstance(loaded, dict):
            raise ConfigError(f"{path}: expected a mapping at the top level")
        data = merge_dicts(data, loaded or {})
        # Every error from this file names the file too.
        try:
            dataclass_from_dict(Config, data)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None
    if extra:
        data = merge_dicts(data, extra)
    if overrides:
        data = merge_dicts(data, overrides_to_dict(overrides))
    cfg = dataclass_from_dict(Config, data)
    cfg.validate()
    return cfg
