"""Plain data records passed between pipeline stages, checked when made. numpy only.

Every pose is a 4x4 ``T_a_b`` (see :mod:`tagslam.core.geometry`); every covariance is 6x6 in GTSAM's
[rot; trans] order, in the right (body) tangent of the pose it belongs to.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, Protocol, TypeVar

import numpy as np

from tagslam.core.camera import CameraModel
from tagslam.core.errors import DetectionError, ObservationError, SequenceError
from tagslam.core.geometry import is_pose


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def check_covariance(cov: np.ndarray, where: str) -> np.ndarray:
    """A symmetric positive-definite 6x6 matrix, or an ObservationError naming ``where``."""
    cov = np.asarray(cov, dtype=np.float64)
    if cov.shape != (6, 6) or not np.isfinite(cov).all():
        raise ObservationError(f"{where}: covariance must be a finite 6x6 matrix")
    scale = float(np.abs(cov).max())
    if float(np.abs(cov - cov.T).max()) > 1e-6 * scale + 1e-15:
        raise ObservationError(f"{where}: covariance is not symmetric")
    sym = 0.5 * (cov + cov.T)
    try:
        np.linalg.cholesky(sym)
    except np.linalg.LinAlgError:
        raise ObservationError(f"{where}: covariance is not positive definite") from None
    return _frozen(sym)


def _checked_covariances(cov: np.ndarray, where: list[str]) -> np.ndarray:
    """:func:`check_covariance` of (N,6,6) matrices at once: the same checks, errors and
    numbers (the symmetrised matrices, read-only)."""
    finite = np.isfinite(cov).all(axis=(1, 2))
    scale = np.abs(cov).max(axis=(1, 2), initial=0.0)
    cov_t = np.swapaxes(cov, 1, 2)
    with np.errstate(invalid="ignore"):
        symmetric = np.abs(cov - cov_t).max(axis=(1, 2), initial=0.0) <= 1e-6 * scale + 1e-15
    for k in np.flatnonzero(~(finite & symmetric))[:1]:
        check_covariance(cov[k], where[k])  # raises, with the one-at-a-time message
    sym = 0.5 * (cov + cov_t)
    try:
        np.linalg.cholesky(sym)
    except np.linalg.LinAlgError:
        for k in range(len(sym)):
            check_covariance(sym[k], where[k])
    sym.setflags(write=False)
    return sym


def _are_poses(T: np.ndarray, tol: float) -> np.ndarray:
    """:func:`tagslam.core.geometry.is_pose` of (N,4,4) poses at once."""
    R = T[:, :3, :3]
    finite = np.isfinite(T).all(axis=(1, 2))
    with np.errstate(invalid="ignore"):
        ortho = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2)) <= tol
        det = (
            R[:, 0, 0] * (R[:, 1, 1] * R[:, 2, 2] - R[:, 1, 2] * R[:, 2, 1])
            - R[:, 0, 1] * (R[:, 1, 0] * R[:, 2, 2] - R[:, 1, 2] * R[:, 2, 0])
            + R[:, 0, 2] * (R[:, 1, 0] * R[:, 2, 1] - R[:, 1, 1] * R[:, 2, 0])
        )
        last = np.abs(T[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1) <= 1e-12
    return finite & ortho & (np.abs(det - 1.0) < tol) & last


@dataclass(frozen=True)
class Detection:
    """One tag seen in one image: its id and its 4 corners in *distorted* pixels.

    Corner order is OpenCV's: top-left, top-right, bottom-right, bottom-left of the upright
    marker, i.e. tag-frame points (-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2).
    ``camera`` names the camera of a multi-camera sequence; "" is the sequence's first camera.
    """

    frame: int
    tag_id: int
    corners_px: np.ndarray
    camera: str = ""

    def __post_init__(self) -> None:
        c = np.asarray(self.corners_px, dtype=np.float64)
        where = f"frame {self.frame}, tag {self.tag_id}"
        if c.shape != (4, 2):
            raise DetectionError(f"{where}: a detection needs 4 corners (4x2), got shape {c.shape}")
        if not np.all(np.isfinite(c)):
            raise DetectionError(f"{where}: detection has NaN or infinite corners")
        object.__setattr__(self, "corners_px", _frozen(c))

    @property
    def area_px(self) -> float:
        x, y = self.corners_px[:, 0], self.corners_px[:, 1]
        return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


@dataclass(frozen=True)
class Observation:
    """A tag pose measured from one robot frame.

    ``T_robot_tag`` is the measurement (``T_robot_cam @ T_cam_tag``); ``covariance`` is its 6x6
    uncertainty in the right tangent of ``T_robot_tag`` ([rot; trans], tag frame), which is the
    space GTSAM's ``BetweenFactorPose3(robot, tag)`` expresses its error in.
    ``T_cam_tag_alt`` is the second IPPE solution (planar ambiguity), with its reprojection error;
    ``ambiguous`` observations (the two errors close, ``observation.ambiguity_ratio``) also carry
    the alternative's covariance, so that a backend can take either (:meth:`flipped`).
    """

    frame: int
    tag_id: int
    camera: str
    T_cam_tag: np.ndarray
    T_robot_tag: np.ndarray
    covariance: np.ndarray
    reprojection_error_px: float
    T_cam_tag_alt: np.ndarray | None = None
    reprojection_error_alt_px: float = float("inf")
    tag_size: float = 0.0
    covariance_alt: np.ndarray | None = None
    ambiguous: bool = False
    corners_px: np.ndarray | None = None  # the detection's 4x2 distorted corners (OpenCV order)

    def __post_init__(self) -> None:
        where = f"frame {self.frame}, tag {self.tag_id}"
        for name in ("T_cam_tag", "T_robot_tag"):
            T = np.asarray(getattr(self, name), dtype=np.float64)
            if not is_pose(T, tol=1e-5):
                raise ObservationError(f"{where}: {name} is not a rigid transform")
            object.__setattr__(self, name, _frozen(T))
        if self.T_cam_tag_alt is not None:
            object.__setattr__(self, "T_cam_tag_alt", _frozen(self.T_cam_tag_alt))
        if self.corners_px is not None:
            object.__setattr__(self, "corners_px", _frozen(self.corners_px))
        object.__setattr__(self, "covariance", check_covariance(self.covariance, where))
        if self.covariance_alt is not None:
            object.__setattr__(
                self,
                "covariance_alt",
                check_covariance(self.covariance_alt, where + " (alternative)"),
            )
        if self.ambiguous and (self.T_cam_tag_alt is None or self.covariance_alt is None):
            raise ObservationError(
                f"{where}: an ambiguous observation needs its alternative pose and covariance"
            )

    @classmethod
    def many(cls, rows: list[dict[str, Any]]) -> list[Observation]:
        """Observations of ``rows`` (each the fields of one), checked as one batch: the checks,
        errors and numbers of one at a time (:meth:`__post_init__`), numpy's per-call cost
        shared (tests/test_observe.py::test_observations_made_in_a_batch_are_made_one_by_one)."""
        if not rows:
            return []
        where = [f"frame {r['frame']}, tag {r['tag_id']}" for r in rows]
        checked: list[dict[str, Any]] = [{} for _ in rows]
        for name in ("T_cam_tag", "T_robot_tag"):
            T = np.array([r[name] for r in rows], dtype=np.float64)
            for k in np.flatnonzero(~_are_poses(T, 1e-5))[:1]:
                raise ObservationError(f"{where[k]}: {name} is not a rigid transform")
            T.setflags(write=False)
            for c, t in zip(checked, T, strict=True):
                c[name] = t
        cov = _checked_covariances(np.array([r["covariance"] for r in rows], np.float64), where)
        for c, m in zip(checked, cov, strict=True):
            c["covariance"] = m
        alt = [k for k, r in enumerate(rows) if r.get("covariance_alt") is not None]
        if alt:
            cov_alt = _checked_covariances(
                np.array([rows[k]["covariance_alt"] for k in alt], np.float64),
                [where[k] + " (alternative)" for k in alt],
            )
            for k, m in zip(alt, cov_alt, strict=True):
                checked[k]["covariance_alt"] = m
        for name in ("T_cam_tag_alt", "corners_px"):
            for r, c in zip(rows, checked, strict=True):
                if r.get(name) is not None:
                    c[name] = _frozen(r[name])
        out = []
        for r, c in zip(rows, checked, strict=True):
            if r.get("ambiguous") and (c.get("T_cam_tag_alt") is None or "covariance_alt" not in c):
                raise ObservationError(
                    f"frame {r['frame']}, tag {r['tag_id']}: an ambiguous observation needs its "
                    "alternative pose and covariance"
                )
            o = object.__new__(cls)
            for f in _OBSERVATION_FIELDS:
                object.__setattr__(o, f.name, c.get(f.name, r.get(f.name, f.default)))
            out.append(o)
        return out

    @property
    def T_robot_tag_alt(self) -> np.ndarray | None:
        """The other IPPE solution in the robot frame (``T_robot_cam`` is the same for both)."""
        if self.T_cam_tag_alt is None:
            return None
        return self.T_robot_tag @ np.linalg.inv(self.T_cam_tag) @ self.T_cam_tag_alt

    def flipped(self) -> Observation:
        """The same detection with the other IPPE solution taken as the measurement."""

        T_robot_tag_alt = self.T_robot_tag_alt
        if self.T_cam_tag_alt is None or self.covariance_alt is None or T_robot_tag_alt is None:
            raise ObservationError(
                f"frame {self.frame}, tag {self.tag_id}: no alternative pose to flip to"
            )
        return dataclasses.replace(
            self,
            T_cam_tag=self.T_cam_tag_alt,
            T_robot_tag=T_robot_tag_alt,
            covariance=self.covariance_alt,
            reprojection_error_px=self.reprojection_error_alt_px,
            T_cam_tag_alt=self.T_cam_tag,
            reprojection_error_alt_px=self.reprojection_error_px,
            covariance_alt=self.covariance,
        )

    @property
    def ambiguity_ratio(self) -> float:
        """Reprojection error of the best IPPE solution over the other's (1 = fully ambiguous)."""
        if not np.isfinite(self.reprojection_error_alt_px) or self.reprojection_error_alt_px <= 0:
            return 0.0
        return float(self.reprojection_error_px / self.reprojection_error_alt_px)


_OBSERVATION_FIELDS = dataclasses.fields(Observation)


@dataclass(frozen=True)
class FrameInfo:
    """One frame of a sequence: its index (row in ``frames.csv``), stamp (s) and image file."""

    index: int
    stamp: float
    image: Path | None = None


@dataclass(frozen=True)
class Odometry:
    """Wheel odometry: ``T_odom_robot`` (Nx4x4) at increasing ``stamps`` (N, s)."""

    stamps: np.ndarray
    T_odom_robot: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamps", _frozen(self.stamps))
        object.__setattr__(self, "T_odom_robot", _frozen(self.T_odom_robot))


@dataclass(frozen=True)
class TagSpec:
    """What the sequence declares about its tags: family, default and per-id sizes (m)."""

    family: str
    default_size: float
    sizes: dict[int, float] = field(default_factory=dict)

    def size_of(self, tag_id: int) -> float:
        return float(self.sizes.get(tag_id, self.default_size))


@dataclass(frozen=True)
class Sequence:
    """A recorded or simulated sequence as tagslam reads it (see ``tagslam.io.sequence``).

    ``camera`` is the first (or only) camera; ``cameras`` all of them, each with its own
    ``T_robot_cam`` (a rig). A frame is one robot instant: the images of several cameras with
    the same stamp are one frame, so they share one robot pose. ``detections`` holds detections
    already made (a bag's detection topics); otherwise they come from ``detections_file`` or
    the images. ``baselines`` are other estimates of the robot's track recorded with the data
    (e.g. ``/amcl_pose``), by name: (stamps, T_world_robot). ``image_stream`` yields the
    decoded images of a bag or video in frame order, ``(frame, camera, grey or None, why)``,
    ``image_count`` of them (``image_stream_in_order``: in frame order); ``source_id`` names
    that source for the detection cache.
    """

    root: Path
    name: str
    camera: CameraModel
    tags: TagSpec
    frames: tuple[FrameInfo, ...]
    frame_rate: float
    odometry: Odometry | None = None
    detections_file: Path | None = None
    groundtruth_dir: Path | None = None
    cameras: tuple[CameraModel, ...] = ()
    detections: dict[int, list[Detection]] | None = field(default=None, compare=False, repr=False)
    baselines: dict[str, tuple[np.ndarray, np.ndarray]] = field(
        default_factory=dict, compare=False, repr=False
    )
    image_stream: Callable[[], Iterator[tuple[int, str, np.ndarray | None, str]]] | None = field(
        default=None, compare=False, repr=False
    )
    image_count: int = 0
    # the stream yields its images in frame order (one camera): detections can be used frame by
    # frame while later images are detected (tagslam.detection.detect.DetectionStream)
    image_stream_in_order: bool = False
    source_id: str = ""
    setup_root: Path | None = None  # the TagSLAM setup folder it was read from (its bodies' names)

    def __post_init__(self) -> None:
        if not self.cameras:
            object.__setattr__(self, "cameras", (self.camera,))
        elif self.cameras[0] is not self.camera:
            raise SequenceError(
                f"{self.root}: cameras[0] must be the sequence's camera '{self.camera.name}'"
            )
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise SequenceError(f"{self.root}: camera names must be unique, got {names}")

    @property
    def has_images(self) -> bool:
        return self.image_stream is not None or any(f.image is not None for f in self.frames)

    def camera_for(self, name: str) -> CameraModel:
        """The camera called ``name`` ("" is the first); a SequenceError for an unknown name."""
        if not name:
            return self.camera
        for c in self.cameras:
            if c.name == name:
                return c
        raise SequenceError(
            f"{self.root}: no camera '{name}' in the sequence "
            f"(it has {', '.join(c.name for c in self.cameras)})"
        )


@dataclass
class TagEstimate:
    """A tag of the map: ``T_world_tag`` and, where the backend has one, its marginal covariance."""

    tag_id: int
    family: str
    size: float
    T_world_tag: np.ndarray
    covariance: np.ndarray | None = None
    observations: int = 0


@dataclass
class Estimates:
    """What a backend returns: the tag map and the robot trajectory, in the map ('world') frame.

    ``T_robot_cam`` / ``camera_covariances``: the extrinsics a backend estimated (calibrated
    cameras) and their marginals, by camera name; a camera not in them kept the sequence's.
    """

    tags: dict[int, TagEstimate]
    T_world_robot: dict[int, np.ndarray]
    graph_error: float | None = None
    rejected: dict[str, int] = field(default_factory=dict)
    left_out_tags: list[int] = field(default_factory=list)
    anchor_tag: int | None = None
    ambiguity: dict[str, int] = field(
        default_factory=dict
    )  # what the backend did with ambiguous poses
    polish: dict[str, object] = field(default_factory=dict)  # isam2's final LM re-solve, if any
    gate: dict[str, int] = field(default_factory=dict)  # the chi-square gate's counts
    suspects: list[dict[str, object]] = field(
        default_factory=list
    )  # tags that moved or share an id
    unconfirmed_tags: list[int] = field(
        default_factory=list
    )  # left out: too few agreeing sightings
    robot_covariances: dict[int, np.ndarray] = field(default_factory=dict)  # frame -> 6x6, a sample
    # cameras of calibration.cameras: name -> T_robot_cam (None: not calibrated), its 6x6
    # marginal covariance [rot; trans], observations (backends/camera_factors.py)
    extrinsics: dict[str, dict[str, object]] = field(default_factory=dict)
    # moving bodies other than the rig (core/bodies.py): name -> frame -> T_world_body, and
    # name -> tag id -> T_body_tag (backends/graph_bodies.py)
    body_poses: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)
    body_tags: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)
    # (frame, camera, tag id) of every detection whose corners the final solves used (the
    # corner refinement's and the body graph's); None where no corner solve ran
    corners_used: set[tuple[int, str, int]] | None = None

    @property
    def T_robot_cam(self) -> dict[str, np.ndarray]:
        """name -> the estimated ``T_robot_cam`` of every camera the run calibrated."""
        return _arrays(self.extrinsics, "T_robot_cam")

    @property
    def camera_covariances(self) -> dict[str, np.ndarray]:
        """name -> the 6x6 marginal covariance [rot; trans] of a calibrated camera."""
        return _arrays(self.extrinsics, "covariance")


def _arrays(by_name: dict[str, dict[str, object]], key: str) -> dict[str, np.ndarray]:
    """name -> ``entry[key]`` of the entries where it is an array."""
    out: dict[str, np.ndarray] = {}
    for name, entry in by_name.items():
        value = entry.get(key)
        if isinstance(value, np.ndarray):
            out[name] = value
    return out


@dataclass(frozen=True)
class FactorError:
    """One factor of the final graph and its error ``0.5 r^T Sigma^-1 r`` (GTSAM's)."""

    error: float
    stamp: float  # s; 0 for a factor of no time (a prior)
    label: str  # TagSLAM's name of the factor: proj:cam0-tag:3, prior:tag:3
    kind: str  # projection | prior
    frame: int | None = None
    camera: str = ""
    tag_id: int | None = None
    rms_px: float | None = None  # a projection factor's corner RMS (px)
    used: bool | None = None  # in the final corner solve (None: not known, no corner solve ran)


# --- evaluation and results ----------------------------------------------------------------------


@dataclass(frozen=True)
class GroundTruth:
    """The truth of a sequence: robot trajectory, tag poses (optional), marked stops (optional)."""

    root: Path
    stamps: np.ndarray  # (N,) s
    T_world_robot: np.ndarray  # (N, 4, 4)
    T_world_tag: dict[int, np.ndarray] = field(default_factory=dict)
    stops: list[tuple[float, float]] | None = None  # (start, end) stamp windows; None: every step_m
    tag_size: float = 0.2


@dataclass(frozen=True)
class Estimate:
    """One result as evaluation sees it: read from a result folder, or taken from ``optimize``."""

    method: str
    tags: dict[int, TagEstimate]
    stamps: np.ndarray  # (M,) s
    T_world_robot: np.ndarray  # (M, 4, 4), map frame
    anchored: bool = False  # the map frame was given by the user (anchor tag pose)
    sequence: str | None = None
    sequence_digest: str | None = None
    path: Path | None = None
    sequence_path: Path | None = None


@dataclass
class Track:
    """An estimate carried into the ground truth's frame, with the series the plots draw.

    Per associated pose (estimate and truth within 1 ms): ``stamps``, ``p_est`` and ``p_true``
    (M, 3), ``distance_m`` travelled along the truth since its start, ``position_error_m``.
    Per checkpoint k (the paper's stops): ``checkpoint_stamps``, ``checkpoint_est`` and
    ``checkpoint_true`` (K, 3), ``checkpoint_distance_m`` (K,); per step between checkpoints
    ``step_residual_m`` and ``cumulative_error_m`` (K-1,). Tags: aligned ``T_world_tag`` and
    ``tag_cov_xyz`` (3x3 position covariance in the truth's frame, where the result has one).
    """

    T_true_est: np.ndarray
    alignment: str
    stamps: np.ndarray
    p_est: np.ndarray
    p_true: np.ndarray
    distance_m: np.ndarray
    position_error_m: np.ndarray
    checkpoint_stamps: np.ndarray
    checkpoint_est: np.ndarray
    checkpoint_true: np.ndarray
    checkpoint_distance_m: np.ndarray
    step_residual_m: np.ndarray
    cumulative_error_m: np.ndarray
    T_world_tag: dict[int, np.ndarray]
    tag_cov_xyz: dict[int, np.ndarray]


@dataclass
class Evaluation:
    """The metrics of one estimate (JSON-ready) and its :class:`Track` for the plots."""

    method: str
    metrics: dict[str, Any]
    track: Track


class ResultConfig(Protocol):
    """The settings a result was made with: what its ``config.resolved.yaml`` holds."""

    def to_dict(self) -> dict[str, Any]: ...


ConfigT = TypeVar("ConfigT", bound=ResultConfig)


@dataclass
class Result(Generic[ConfigT]):
    """What :func:`optimize` returns: estimates, the online trajectory, the report, the config.

    ``config`` is optimize's and localize's :class:`~tagslam.core.config.Config`, or the laser
    baseline's settings; ``has_online`` False: no online trajectory (the laser baseline's
    poses are the filter's as it ran), so no ``trajectory_online.tum``.
    """

    sequence: Sequence
    config: ConfigT
    estimates: Estimates
    T_world_robot_online: dict[int, np.ndarray]
    report: dict[str, Any]
    out: Path | None = None
    frame_status: dict[int, str] = field(default_factory=dict)
    method: str | None = None  # the result's name in evaluations (default: backend.name)
    # extra CSV tables written with the result: file name -> (header, rows)
    tables: dict[str, tuple[list[str], list[list[Any]]]] = field(default_factory=dict)
    evaluation: Evaluation | None = None
    groundtruth: GroundTruth | None = None
    # finished files moved into the result folder under these names when it is written (the
    # rerun recording of --rerun save <out>/...)
    files: dict[str, Path] = field(default_factory=dict)
    has_online: bool = True
    # the final graph's factors and their errors (error_map.txt, factor_errors.csv); optimize's
    factor_errors: list[FactorError] = field(default_factory=list)
    # bodies.online: each moving body's poses as the run knew them, body -> frame -> T_world_body
    body_poses_online: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)

    def stamps(self, frames: list[int]) -> np.ndarray:
        by_index = {f.index: f.stamp for f in self.sequence.frames}
        return np.array([by_index[f] for f in frames])
