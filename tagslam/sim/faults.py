"""Fault injection for the simulator: the failures real recordings have, seeded and recorded.

``tagslam simulate SCENARIO --out DIR --faults SPEC`` (or :func:`tagslam.sim.simulate.simulate`
with ``faults=``, or a ``faults:`` mapping in the scenario YAML) simulates the clean sequence
exactly as without faults, then injects faults into what the camera and the wheels report, and
writes ``faults.json`` beside the sequence: every injected fault with its kind, frame, stamp and
tag, and for the physical ones the poses. The ground-truth files keep meaning the *true*,
unfaulted world: ``groundtruth/tags.yaml`` holds a moved tag's pose *before* the move and a
duplicated id's *original* tag only (the moved tag's later pose and the duplicate's location are
in ``faults.json``); ``groundtruth/corners.csv`` and the ``observations`` counts are those of the
clean world; ``groundtruth/trajectory.tum`` has every frame, dropped ones included.

SPEC is comma-separated ``key=value`` (spaces ignored; ``""`` or ``none``: no faults)::

    --faults "wrong_id=0.05,flip=0.10,dup_in_frame=0.02,moved_tag=1,drop=0.05,odom_slip=3"

Amounts: rates are fractions of the (faulted world's) detections or of the frames, rounded to
the nearest count; the others are counts.

==============  =========  =====================================================================
key             amount     what it does
==============  =========  =====================================================================
wrong_id        rate/det   the detection carries the id of another tag of the world, one not in
                           view in that frame (a misdecoded marker); corners unchanged
flip            rate/det   the corners are replaced by the projection of the *other* planar
                           (IPPE) pose: the tag's normal mirrored about the line of sight
                           (``cv2.solvePnPGeneric(SOLVEPNP_IPPE_SQUARE)`` on the exact corners,
                           the second solution), plus the usual pixel noise; only detections
                           whose mirror is at least ``flip_min_deg`` away from the truth
dup_in_frame    rate/det   a second detection of the same id in the same frame: a copy of the
                           tag ``dup_shift`` edges to its right (or left) in its own plane
moved_tag       count      a tag is moved from frame k on (k inside the middle third of its
                           sightings): ``moved_shift_m`` in its plane (along the wall, else up or
                           down, wherever it overlaps no other tag) and ``moved_rot_deg`` about
                           its normal; detections from k on come from the new pose
duplicate_id    count      an extra physical tag printed with an existing tag's id, half-way
                           between two tags at least half the world's extent away from it
blur            rate/fr    images: Gaussian blur of ``blur_px``; detections only: Gaussian corner
                           noise of ``blur_px`` added to every detection of the frame
dark            rate/fr    images: the image scaled by ``dark_gain`` (plus read noise);
                           detections only: the frame keeps its row but has no detections
drop            rate/fr    the camera frame is missing: no image, no frames.csv row, no
                           detections; odometry keeps its row (frame 0 is never dropped)
odom_slip       count      at a moving step the odometry gains a jump the robot did not make,
                           ``slip_m`` forward or ``slip_deg`` of yaw (either sign), kind drawn
==============  =========  =====================================================================

Magnitudes (same syntax): ``flip_min_deg`` [5], ``moved_shift_m`` [0.3], ``moved_rot_deg``
[10], ``dup_shift`` [1.5 tag edges], ``blur_px`` [3], ``dark_gain`` [0.03], ``slip_m`` [0.2],
``slip_deg`` [10].

Faults of one detection are exclusive (one detection gets at most one of wrong_id, flip,
dup_in_frame) and so are blur, dark and drop of one frame; detection faults are never placed in
a dark or dropped frame, so every one recorded is in the data. Randomness: one
``numpy.random.default_rng`` per fault kind on ``SeedSequence(seed, spawn_key=(faults purpose,
kind))``, apart from the simulator's own streams, so the clean part of a faulted run is
bit-identical to the run without faults (a kept detection keeps its clean pixel noise).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from tagslam.core.camera import CameraModel
from tagslam.core.errors import ConfigError
from tagslam.core.geometry import inv_T, make_T, rot_z, rotation_angle
from tagslam.core.records import Detection, FrameInfo
from tagslam.io.sequence import pose_to_dict
from tagslam.sim.scenario import DetectionsSpec
from tagslam.sim.world import World, project_tags

log = logging.getLogger(__name__)

FAULTS_FILE = "faults.json"
FAULTS_FORMAT = "tagslam-faults-1"

DETECTION_FAULTS = ("wrong_id", "flip", "dup_in_frame")
FRAME_FAULTS = ("drop", "dark", "blur")
COUNT_FAULTS = ("moved_tag", "duplicate_id", "odom_slip")
FAULT_KINDS = DETECTION_FAULTS + FRAME_FAULTS + COUNT_FAULTS
# One random stream per kind (spawn_key (purpose, index)); "noise" draws the pixel noise of
# corners that the clean world has no noise for (moved and duplicate tags, copies, blur).
_STREAMS = {name: i for i, name in enumerate((*FAULT_KINDS, "noise"))}

_TAG_UNIT = np.array([[-0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [0.5, -0.5, 0.0], [-0.5, -0.5, 0.0]])


@dataclass(frozen=True)
class FaultSpec:
    """What to inject: rates (fractions) of detections or frames, counts, and magnitudes."""

    wrong_id: float = 0.0
    flip: float = 0.0
    dup_in_frame: float = 0.0
    drop: float = 0.0
    dark: float = 0.0
    blur: float = 0.0
    moved_tag: int = 0
    duplicate_id: int = 0
    odom_slip: int = 0
    flip_min_deg: float = 5.0
    moved_shift_m: float = 0.3
    moved_rot_deg: float = 10.0
    dup_shift: float = 1.5
    blur_px: float = 3.0
    dark_gain: float = 0.03
    slip_m: float = 0.2
    slip_deg: float = 10.0

    def __post_init__(self) -> None:
        for k in (*DETECTION_FAULTS, *FRAME_FAULTS):
            v = getattr(self, k)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"faults.{k}: a rate must be in [0, 1], got {v:g}")
        for group in (DETECTION_FAULTS, FRAME_FAULTS):
            if sum(getattr(self, k) for k in group) > 1.0 + 1e-12:
                raise ConfigError(
                    f"faults: {' + '.join(group)} exceed 1 (a detection or frame takes one at most)"
                )
        for k in COUNT_FAULTS:
            if getattr(self, k) < 0:
                raise ConfigError(
                    f"faults.{k}: a count must be non-negative, got {getattr(self, k)}"
                )
        for k in ("flip_min_deg", "moved_rot_deg", "slip_m", "slip_deg"):
            if getattr(self, k) < 0:
                raise ConfigError(f"faults.{k}: must be non-negative, got {getattr(self, k):g}")
        for k in ("moved_shift_m", "dup_shift", "blur_px"):
            if getattr(self, k) <= 0:
                raise ConfigError(f"faults.{k}: must be positive, got {getattr(self, k):g}")
        if not 0.0 <= self.dark_gain < 1.0:
            raise ConfigError(f"faults.dark_gain: must be in [0, 1), got {self.dark_gain:g}")

    @property
    def active(self) -> bool:
        return any(getattr(self, k) for k in FAULT_KINDS)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _field_types() -> dict[str, type]:
    return {
        f.name: (int if f.default.__class__ is int else float)
        for f in dataclasses.fields(FaultSpec)
    }


def _value(key: str, value: Any, kind: type) -> float | int:
    if isinstance(value, bool):
        raise ConfigError(f"faults.{key}: '{value}' is not a number")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"faults.{key}: '{value}' is not a number") from None
    if not math.isfinite(x):
        raise ConfigError(f"faults.{key}: '{value}' is not a finite number")
    if kind is int:
        if x != int(x):
            raise ConfigError(f"faults.{key}: '{value}' is not a whole number (a count)")
        return int(x)
    return x


def fault_spec_from_dict(data: dict[str, Any] | None) -> FaultSpec:
    """A checked :class:`FaultSpec` from ``{key: value}``; unknown keys or bad values:
    ConfigError."""
    if data is None:
        return FaultSpec()
    if not isinstance(data, dict):
        raise ConfigError(f"faults: expected a mapping of key: value, got {data!r}")
    types = _field_types()
    for k in data:
        if k not in types:
            raise ConfigError(f"faults.{k}: unknown key (known: {', '.join(types)})")
    # each value has its field's type (int or float), which _value checked
    values: dict[str, Any] = {k: _value(k, v, types[k]) for k, v in data.items()}
    return FaultSpec(**values)


def parse_fault_spec(text: str | None) -> FaultSpec:
    """``"wrong_id=0.05,flip=0.1,moved_tag=1"`` -> FaultSpec; ``""``/``none``: no faults."""
    return fault_spec_from_dict(spec_text_to_dict(text))


def spec_text_to_dict(text: str | None) -> dict[str, str]:
    if text is None or text.strip().lower() in ("", "none"):
        return {}
    out: dict[str, str] = {}
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        key, eq, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not eq or not key or not value:
            raise ConfigError(
                f"--faults: '{item}' is not key=value (e.g. wrong_id=0.05,moved_tag=1)"
            )
        if key in out:
            raise ConfigError(f"--faults: '{key}' given twice")
        out[key] = value
    return out


def resolve_fault_spec(
    scenario_faults: dict[str, Any] | None, faults: str | dict[str, Any] | FaultSpec | None
) -> FaultSpec:
    """The scenario's ``faults:`` mapping, then ``faults`` (SPEC text, mapping or FaultSpec)
    over it key by key; a FaultSpec replaces the scenario's faults whole."""
    if isinstance(faults, FaultSpec):
        return faults
    if scenario_faults is not None and not isinstance(scenario_faults, dict):
        raise ConfigError(f"faults: expected a mapping of key: value, got {scenario_faults!r}")
    if isinstance(faults, str):
        over: dict[str, Any] = spec_text_to_dict(faults)
    elif faults is None:
        over = {}
    elif isinstance(faults, dict):
        over = faults
    else:
        raise ConfigError(f"faults: expected a SPEC string or a mapping, got {faults!r}")
    return fault_spec_from_dict({**(scenario_faults or {}), **over})


# --- geometry helpers ------------------------------------------------------------------------


def tag_points(size: float) -> np.ndarray:
    """(4, 3) tag-frame corners (m) in detection order TL, TR, BR, BL (x right, y up)."""
    return _TAG_UNIT * float(size)


def project_tag(
    camera: CameraModel, T_cam_tag: np.ndarray, size: float, border_px: float = 0.0
) -> np.ndarray | None:
    """(4, 2) distorted corners (px) of a tag of edge ``size`` (m) at ``T_cam_tag``, or None when
    a corner is within 5 cm of the camera plane or outside the image by ``border_px``."""
    p = tag_points(size) @ T_cam_tag[:3, :3].T + T_cam_tag[:3, 3]
    if (p[:, 2] <= 0.05).any():
        return None
    uv, _ = camera.project(p)
    if not camera.in_image(uv, border_px).all():
        return None
    return uv


def _planned_corners(camera: CameraModel, T_cam_tag: np.ndarray, size: float) -> np.ndarray:
    """:func:`project_tag` of a tag the plan placed: it checked then that the corners project."""
    uv = project_tag(camera, T_cam_tag, size)
    assert uv is not None, "a planned flip or copy projects into the image"
    return uv


def mirrored_pose(camera: CameraModel, T_cam_tag: np.ndarray, size: float) -> np.ndarray | None:
    """The other planar-IPPE solution of the tag's exact corners: its normal mirrored about the
    line of sight (Collins & Bartoli 2014). ``T_cam_tag`` (4x4, camera optical frame); None when
    the corners cannot be projected or OpenCV finds a single solution."""

    uv = project_tag(camera, T_cam_tag, size)
    if uv is None:
        return None
    und = camera.undistort_pixels(uv)
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(
            tag_points(size), und, camera.K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
        )
    except cv2.error:
        return None
    best, best_angle = None, -1.0
    for r, t in zip(rvecs[:n], tvecs[:n]):
        R, _ = cv2.Rodrigues(r)
        angle = rotation_angle(R.T @ T_cam_tag[:3, :3])
        if angle > best_angle:
            best, best_angle = make_T(R, np.asarray(t, float).reshape(3)), angle
    return best if n >= 2 else None


def _pose_dict(T: np.ndarray) -> dict[str, list[float]]:

    return pose_to_dict(T)


# --- the plan --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Sighting:
    """A tag in view (visible, see :mod:`tagslam.sim.simulate`) in one frame of the faulted world.

    ``source``: ``world`` (a clean tag; ``clean_index`` is its row in the clean detections),
    ``moved`` (a moved tag from its move on) or ``duplicate`` (the extra tag of a duplicated id).
    ``T_cam_tag`` (4x4) is the true pose, ``corners_px`` (4x2) its exact distorted corners.
    """

    frame: int
    tag_id: int
    size: float
    T_cam_tag: np.ndarray
    corners_px: np.ndarray
    source: str
    clean_index: int | None = None


@dataclass(frozen=True)
class PhysicalTag:
    """A moved tag (at ``T_world_tag`` from ``frame`` on) or a duplicate (always there).

    ``unoccluded`` (F,) says in which frames the renderer may draw it.
    """

    tag_id: int
    size: float
    T_world_tag: np.ndarray
    frame: int
    unoccluded: np.ndarray


@dataclass
class FaultPlan:
    """Every fault of one run, decided before anything is written, and how to apply them."""

    spec: FaultSpec
    seed: np.random.SeedSequence
    camera: CameraModel
    T_world_cam: np.ndarray
    stamps: np.ndarray
    pixel_sigma: float
    sightings: list[Sighting] = field(default_factory=list)
    # sighting index -> (kind, payload): wrong_id -> the reported id, flip -> the mirrored
    # T_cam_tag, dup_in_frame -> the copy's T_cam_tag
    detection_faults: dict[int, tuple[str, Any]] = field(default_factory=dict)
    frame_faults: dict[int, str] = field(default_factory=dict)  # frame -> drop | dark | blur
    moved: list[PhysicalTag] = field(default_factory=list)
    duplicates: list[PhysicalTag] = field(default_factory=list)
    slips: list[tuple[int, np.ndarray]] = field(
        default_factory=list
    )  # (step i, jump J) of i -> i+1
    events: list[dict[str, Any]] = field(default_factory=list)  # what faults.json lists

    def rng(self, name: str, *more: int) -> np.random.Generator:
        """The stream of one fault kind (or ``noise``), apart from the simulator's."""
        key = (*self.seed.spawn_key, _STREAMS[name], *more)
        return np.random.default_rng(np.random.SeedSequence(self.seed.entropy, spawn_key=key))

    def stamp(self, frame: int) -> float:
        return float(self.stamps[frame])

    # --- applying it ---------------------------------------------------------------------

    def keeps_frame(self, frame: int) -> bool:
        return self.frame_faults.get(frame) != "drop"

    def frames(self, infos: list[FrameInfo]) -> list[FrameInfo]:
        """frames.csv rows without the dropped frames."""
        return [f for f in infos if self.keeps_frame(f.index)]

    def detections(self, noisy_clean: list[Detection]) -> list[Detection]:
        """detections.csv rows of the faulted world (detections-only mode).

        A clean sighting keeps its clean noisy corners (or, flipped, the mirror's corners plus
        the same noise); new corners get ``pixel_sigma`` noise from the fault stream.
        """
        rng = self.rng("noise")
        blur_px = self.spec.blur_px
        out: list[Detection] = []
        for i, s in enumerate(self.sightings):
            frame_fault = self.frame_faults.get(s.frame)
            if frame_fault in ("drop", "dark"):
                continue
            if s.clean_index is not None:
                noise = noisy_clean[s.clean_index].corners_px - s.corners_px
            else:
                noise = rng.standard_normal((4, 2)) * self.pixel_sigma
            kind, payload = self.detection_faults.get(i, ("", None))
            tag_id, corners = s.tag_id, s.corners_px + noise
            if kind == "wrong_id":
                tag_id = int(payload)
            elif kind == "flip":
                corners = _planned_corners(self.camera, payload, s.size) + noise
            if frame_fault == "blur":
                corners = corners + rng.standard_normal((4, 2)) * blur_px
            out.append(Detection(frame=s.frame, tag_id=tag_id, corners_px=corners))
            if kind == "dup_in_frame":
                copy = _planned_corners(self.camera, payload, s.size)
                copy = copy + rng.standard_normal((4, 2)) * self.pixel_sigma
                if frame_fault == "blur":
                    copy = copy + rng.standard_normal((4, 2)) * blur_px
                out.append(Detection(frame=s.frame, tag_id=s.tag_id, corners_px=copy))
        return out

    def render_tags(
        self, frame: int, tag_ids: np.ndarray, sizes: np.ndarray, T_cam_tag: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The tags to draw in ``frame`` (images mode): the renderer's clean inputs (unoccluded
        world tags: ids (M,), sizes (M,) m, T_cam_tag (M, 4, 4)) with the frame's faults."""
        T_cam_world = inv_T(self.T_world_cam[frame])
        # (id, size, T_cam_tag, source) per tag to draw
        tags = [(int(t), float(z), T, "world") for t, z, T in zip(tag_ids, sizes, T_cam_tag)]
        for m in self.moved:
            if frame >= m.frame:
                tags = [x for x in tags if not (x[0] == m.tag_id and x[3] == "world")]
                if m.unoccluded[frame]:
                    tags.append((m.tag_id, m.size, T_cam_world @ m.T_world_tag, "moved"))
        for d in self.duplicates:
            if d.unoccluded[frame]:
                tags.append((d.tag_id, d.size, T_cam_world @ d.T_world_tag, "duplicate"))
        for i in self._faulted_by_frame.get(frame, []):
            s = self.sightings[i]
            kind, payload = self.detection_faults[i]
            k = next((k for k, x in enumerate(tags) if x[0] == s.tag_id and x[3] == s.source), None)
            if k is None:
                continue
            tag_id, size, T, source = tags[k]
            if kind == "wrong_id":
                tags[k] = (int(payload), size, T, source)
            elif kind == "flip":
                tags[k] = (tag_id, size, payload, source)
            else:  # dup_in_frame
                tags.append((tag_id, size, payload, "copy"))
        return (
            np.array([x[0] for x in tags], int),
            np.array([x[1] for x in tags], float),
            np.array([x[2] for x in tags], float).reshape(-1, 4, 4),
        )

    def image(self, frame: int, img: np.ndarray, noise_sigma: float) -> np.ndarray:
        """A rendered 8-bit image with the frame's blur or darkness (images mode)."""

        kind = self.frame_faults.get(frame)
        if kind == "blur":
            return cv2.GaussianBlur(img, (0, 0), self.spec.blur_px)
        if kind == "dark":
            # Underexposed: the signal scaled down, the read noise not.
            rng = self.rng("dark", frame)
            dark = img.astype(np.float32) * self.spec.dark_gain
            dark += rng.standard_normal(img.shape).astype(np.float32) * noise_sigma
            return cv2.convertScaleAbs(np.maximum(dark, 0.0))
        return img

    def odometry(self, T_odom_robot: np.ndarray) -> np.ndarray:
        """``T_odom_robot`` (F, 4, 4) with the slips: for a slip J at step i -> i+1 every pose
        j > i becomes ``T_{i+1} J T_{i+1}^-1 T_j``, so that step alone gains J (robot frame)."""
        T = np.array(T_odom_robot, float, copy=True)
        for step, J in self.slips:
            j = step + 1
            C = T[j] @ J @ inv_T(T[j])
            T[j:] = C[None] @ T[j:]
        return T

    def to_json(self) -> dict[str, Any]:
        counts = dict.fromkeys(FAULT_KINDS, 0)
        for e in self.events:
            counts[e["kind"]] += 1
        return {
            "format": FAULTS_FORMAT,
            "note": (
                "groundtruth/ holds the true, unfaulted world: a moved tag's pose before the move, "
                "a duplicated id's original tag; poses: position m, orientation quaternion xyzw"
            ),
            "spec": self.spec.to_dict(),
            "counts": counts,
            "faults": sorted(
                self.events, key=lambda e: (e["frame"], e["kind"], e.get("tag_id", -1))
            ),
        }

    @functools.cached_property
    def _faulted_by_frame(self) -> dict[int, list[int]]:
        by: dict[int, list[int]] = {}
        for i in sorted(self.detection_faults):
            by.setdefault(self.sightings[i].frame, []).append(i)
        return by


# --- planning --------------------------------------------------------------------------------


def _project_one(
    world: World,
    camera: CameraModel,
    T_world_cam: np.ndarray,
    spec: DetectionsSpec,
    tag_id: int,
    size: float,
    T_world_tag: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(corners (F, 4, 2), visible (F,), unoccluded (F,)) of one physical tag, same occluders."""

    T = np.asarray(T_world_tag, float)[None]
    one = dataclasses.replace(
        world, tag_ids=np.array([tag_id]), sizes=np.array([size]), T_world_tag=T
    )
    uv, vis, unocc = project_tags(one, camera, T_world_cam, spec)
    return uv[:, 0], vis[:, 0], unocc[:, 0]


def _overlaps(p: np.ndarray, others: np.ndarray, size: float) -> bool:
    """Whether a tag centred at ``p`` would overlap any of ``others`` (centres, m); the quiet zone
    makes a printed tag about 1.5 edges wide."""
    return bool(len(others)) and float(np.min(np.linalg.norm(others - p, axis=1))) < 1.5 * size


@dataclass
class _Context:
    """What planning needs of the clean simulation."""

    world: World
    camera: CameraModel
    T_world_cam: np.ndarray
    T_cam_world: np.ndarray
    detections: DetectionsSpec
    frames_of: dict[int, list[int]]  # tag id -> frames it is visible in (clean world)
    taken: set[int] = field(default_factory=set)  # ids already moved or duplicated
    extra_centres: list[np.ndarray] = field(default_factory=list)  # (3,) m, added physical tags

    def project(self, tag_id: int, size: float, T_world_tag: np.ndarray) -> tuple[np.ndarray, ...]:
        return _project_one(
            self.world, self.camera, self.T_world_cam, self.detections, tag_id, size, T_world_tag
        )

    def all_centres(self, without: int | None = None) -> np.ndarray:
        c = self.world.T_world_tag[:, :3, 3]
        if without is not None:
            c = np.delete(c, without, axis=0)
        return np.vstack([c, *self.extra_centres]) if self.extra_centres else c


def _place_duplicate(
    plan: FaultPlan, ctx: _Context, rng: np.random.Generator, sightings: list[Sighting]
) -> bool:
    """One extra tag with an existing id, half-way between a far tag and its nearest neighbour."""
    w = ctx.world
    centres = w.T_world_tag[:, :3, 3]
    for j in rng.permutation(len(w.tag_ids)):
        tag_id = int(w.tag_ids[j])
        if tag_id in ctx.taken or not ctx.frames_of.get(tag_id):
            continue
        dist = np.linalg.norm(centres - centres[j], axis=1)
        hosts = np.nonzero(dist >= 0.5 * dist.max())[0]
        size = float(w.sizes[j])
        for h in rng.permutation(hosts):
            others = np.delete(centres, h, axis=0)
            gap = float(np.min(np.linalg.norm(others - centres[h], axis=1))) if len(others) else 1.0
            for sign in (1.0, -1.0):
                T_copy = w.T_world_tag[h] @ make_T(
                    np.eye(3), np.array([sign * 0.5 * gap, 0.0, 0.0])
                )
                if _overlaps(T_copy[:3, 3], ctx.all_centres(), size):
                    continue
                uv, vis, unocc = ctx.project(tag_id, size, T_copy)
                if vis.sum() < 3:
                    continue
                seen = np.nonzero(vis)[0]
                sightings += [
                    Sighting(int(f), tag_id, size, ctx.T_cam_world[f] @ T_copy, uv[f], "duplicate")
                    for f in seen
                ]
                plan.duplicates.append(PhysicalTag(tag_id, size, T_copy, 0, unocc))
                ctx.taken.add(tag_id)
                ctx.extra_centres.append(T_copy[:3, 3])
                both = set(map(int, seen)) & set(ctx.frames_of[tag_id])
                plan.events.append(
                    {
                        "kind": "duplicate_id",
                        "tag_id": tag_id,
                        "frame": int(seen[0]),  # the duplicate's first sighting
                        "stamp": plan.stamp(int(seen[0])),
                        "T_world_tag_original": _pose_dict(w.T_world_tag[j]),
                        "T_world_tag_duplicate": _pose_dict(T_copy),
                        "distance_m": float(np.linalg.norm(T_copy[:3, 3] - centres[j])),
                        "frames_seen_duplicate": int(vis.sum()),
                        "frames_seen_both": len(both),
                    }
                )
                return True
    return False


def _place_moved(
    plan: FaultPlan, ctx: _Context, rng: np.random.Generator, sightings: list[Sighting]
) -> list[Sighting] | None:
    """One tag moved from a frame k in the middle third of its sightings; the new sightings."""
    w, spec = ctx.world, plan.spec
    for j in rng.permutation(len(w.tag_ids)):
        tag_id = int(w.tag_ids[j])
        seen = sorted(set(ctx.frames_of.get(tag_id, [])))
        if tag_id in ctx.taken or len(seen) < 6:
            continue
        n = len(seen)
        k = int(seen[int(rng.integers(n // 3, max(2 * n // 3, n // 3 + 1)))])
        size = float(w.sizes[j])
        rot = rot_z(np.radians(spec.moved_rot_deg) * (1.0 if rng.random() < 0.5 else -1.0))
        sign = 1.0 if rng.random() < 0.5 else -1.0
        # Along the wall (the tag's x) either way, else up or down (its y).
        for dx, dy in ((sign, 0.0), (-sign, 0.0), (0.0, sign), (0.0, -sign)):
            shift = np.array([dx * spec.moved_shift_m, dy * spec.moved_shift_m, 0.0])
            T_after = w.T_world_tag[j] @ make_T(rot, shift)
            if T_after[2, 3] < 0.5 * size or _overlaps(
                T_after[:3, 3], ctx.all_centres(without=int(j)), size
            ):
                continue
            uv, vis, unocc = ctx.project(tag_id, size, T_after)
            vis[:k] = False
            unocc = unocc.copy()
            unocc[:k] = False
            kept = [
                s
                for s in sightings
                if not (s.tag_id == tag_id and s.source == "world" and s.frame >= k)
            ]
            kept += [
                Sighting(int(f), tag_id, size, ctx.T_cam_world[f] @ T_after, uv[f], "moved")
                for f in np.nonzero(vis)[0]
            ]
            plan.moved.append(PhysicalTag(tag_id, size, T_after, k, unocc))
            ctx.taken.add(tag_id)
            ctx.extra_centres.append(T_after[:3, 3])
            plan.events.append(
                {
                    "kind": "moved_tag",
                    "tag_id": tag_id,
                    "frame": k,
                    "stamp": plan.stamp(k),
                    "T_world_tag_before": _pose_dict(w.T_world_tag[j]),
                    "T_world_tag_after": _pose_dict(T_after),
                    "shift_m": float(np.linalg.norm(T_after[:3, 3] - w.T_world_tag[j][:3, 3])),
                    "rotation_deg": float(np.degrees(rotation_angle(rot))),
                    "frames_seen_before": sum(1 for f in seen if f < k),
                    "frames_seen_after": int(vis.sum()),
                }
            )
            return kept
    return None


def _choose_frames(plan: FaultPlan, n_frames: int, sightings: list[Sighting]) -> None:
    """drop, dark, blur: disjoint sets of frames (frame 0 is never dropped)."""
    free = np.arange(n_frames)
    for kind in FRAME_FAULTS:
        rate = getattr(plan.spec, kind)
        if not rate:
            continue
        pool = free[free > 0] if kind == "drop" else free
        n = min(round(rate * n_frames), len(pool))
        chosen = (
            np.sort(plan.rng(kind).choice(pool, size=n, replace=False)) if n else np.zeros(0, int)
        )
        for f in map(int, chosen):
            plan.frame_faults[f] = kind
            in_view = sorted({s.tag_id for s in sightings if s.frame == f})
            plan.events.append(
                {"kind": kind, "frame": f, "stamp": plan.stamp(f), "tags_in_view": in_view}
            )
        free = np.setdiff1d(free, chosen)


def _detection_fault(
    plan: FaultPlan,
    ctx: _Context,
    kind: str,
    s: Sighting,
    rng: np.random.Generator,
    ids_in_frame: set[int],
) -> tuple[Any, dict[str, Any]] | None:
    """The payload and the record of one detection fault, or None if this sighting cannot take
    it."""
    spec, camera, border = plan.spec, ctx.camera, ctx.detections.border_px
    if kind == "wrong_id":
        pool = np.setdiff1d(np.sort(ctx.world.tag_ids), sorted(ids_in_frame))
        if not len(pool):
            return None
        new = int(rng.choice(pool))
        ids_in_frame.add(new)  # a second wrong id of this frame picks another
        return new, {"reported_id": new}
    if kind == "flip":
        T_m = mirrored_pose(camera, s.T_cam_tag, s.size)
        if T_m is None or project_tag(camera, T_m, s.size, border) is None:
            return None
        tilt = float(np.degrees(rotation_angle(T_m[:3, :3].T @ s.T_cam_tag[:3, :3])))
        if tilt < spec.flip_min_deg:
            return None
        record = {"tilt_deg": tilt, "T_cam_tag_true": _pose_dict(s.T_cam_tag)}
        return T_m, {**record, "T_cam_tag_flipped": _pose_dict(T_m)}
    for sign in (1.0, -1.0):  # dup_in_frame: a copy beside the tag, in its plane
        T_c = s.T_cam_tag @ make_T(np.eye(3), np.array([sign * spec.dup_shift * s.size, 0.0, 0.0]))
        if project_tag(camera, T_c, s.size, border) is not None:
            return T_c, {"shift_m": sign * spec.dup_shift * s.size}
    return None


def _choose_detections(plan: FaultPlan, ctx: _Context) -> None:
    """wrong_id, flip, dup_in_frame on disjoint sightings of frames neither dark nor dropped."""
    sightings = plan.sightings
    live = [
        i for i, s in enumerate(sightings) if plan.frame_faults.get(s.frame) not in ("drop", "dark")
    ]
    ids_in_frame: dict[int, set[int]] = {}
    for s in sightings:
        ids_in_frame.setdefault(s.frame, set()).add(s.tag_id)
    free = set(live)
    for kind in DETECTION_FAULTS:
        rate = getattr(plan.spec, kind)
        if not rate:
            continue
        want = round(rate * len(live))
        rng = plan.rng(kind)
        got = 0
        for i in (live[k] for k in rng.permutation(len(live))):
            if got >= want:
                break
            if i not in free:
                continue
            s = sightings[i]
            made = _detection_fault(plan, ctx, kind, s, rng, ids_in_frame[s.frame])
            if made is None:
                continue
            plan.detection_faults[i] = (kind, made[0])
            event = {
                "kind": kind,
                "frame": s.frame,
                "stamp": plan.stamp(s.frame),
                "tag_id": s.tag_id,
            }
            plan.events.append({**event, "source": s.source, **made[1]})
            free.discard(i)
            got += 1
        if got < want:
            log.warning(
                "faults.%s: only %d of %d detections could take this fault", kind, got, want
            )


def _choose_slips(plan: FaultPlan, T_world_robot: np.ndarray) -> None:
    """Odometry slips at steps where the robot really moves (true step > 0.1 mm)."""
    spec = plan.spec
    step_m = np.linalg.norm(np.diff(T_world_robot[:, :3, 3], axis=0), axis=1)
    moving = np.nonzero(step_m > 1e-4)[0]
    rng = plan.rng("odom_slip")
    n = min(spec.odom_slip, len(moving))
    if n < spec.odom_slip:
        log.warning("faults.odom_slip: only %d moving steps for %d slips", n, spec.odom_slip)
    for step in map(int, np.sort(rng.choice(moving, size=n, replace=False)) if n else []):
        if rng.random() < 0.5:
            J = make_T(np.eye(3), np.array([spec.slip_m, 0.0, 0.0]))
            jump: dict[str, Any] = {"slip": "forward", "forward_m": spec.slip_m}
        else:
            yaw = spec.slip_deg * (1.0 if rng.random() < 0.5 else -1.0)
            J = make_T(rot_z(np.radians(yaw)), np.zeros(3))
            jump = {"slip": "yaw", "yaw_deg": yaw}
        plan.slips.append((step, J))
        plan.events.append(
            {"kind": "odom_slip", "frame": step + 1, "stamp": plan.stamp(step + 1), **jump}
        )


def plan_faults(
    spec: FaultSpec,
    seed: np.random.SeedSequence,
    world: World,
    camera: CameraModel,
    T_world_cam: np.ndarray,
    T_world_robot: np.ndarray,
    stamps: np.ndarray,
    detections_spec: DetectionsSpec,
    clean_rows: list[Detection],
) -> FaultPlan:
    """Decide every fault of the run from the clean world and its visible, exact ``clean_rows``.

    ``T_world_cam``, ``T_world_robot`` (F, 4, 4) and ``stamps`` (F,) are the true trajectory of
    every frame. Order: physical faults (duplicated ids, then moved tags) make the faulted
    world's sightings; then the frame faults; then the detection faults on the sightings of the
    remaining frames; then the odometry slips. Each kind draws from its own stream.
    """
    plan = FaultPlan(spec, seed, camera, T_world_cam, stamps, detections_spec.pixel_sigma)
    index_of = {int(t): k for k, t in enumerate(world.tag_ids)}
    T_cam_world = np.array([inv_T(T) for T in T_world_cam]).reshape(-1, 4, 4)
    frames_of: dict[int, list[int]] = {}
    sightings: list[Sighting] = []
    for i, d in enumerate(clean_rows):
        j = index_of[d.tag_id]
        T = T_cam_world[d.frame] @ world.T_world_tag[j]
        sightings.append(
            Sighting(d.frame, d.tag_id, float(world.sizes[j]), T, d.corners_px, "world", i)
        )
        frames_of.setdefault(d.tag_id, []).append(d.frame)
    ctx = _Context(world, camera, T_world_cam, T_cam_world, detections_spec, frames_of)

    rng = plan.rng("duplicate_id")
    for _ in range(spec.duplicate_id):
        if not _place_duplicate(plan, ctx, rng, sightings):
            n = len(plan.duplicates)
            log.warning("faults.duplicate_id: no far place where a duplicate is seen; %d placed", n)
            break
    rng = plan.rng("moved_tag")
    for _ in range(spec.moved_tag):
        moved = _place_moved(plan, ctx, rng, sightings)
        if moved is None:
            log.warning(
                "faults.moved_tag: no tag seen often enough to move; %d moved", len(plan.moved)
            )
            break
        sightings = moved
    rank = {"world": 0, "moved": 1, "duplicate": 2}
    plan.sightings = sorted(sightings, key=lambda s: (s.frame, s.tag_id, rank[s.source]))

    _choose_frames(plan, len(stamps), plan.sightings)
    _choose_detections(plan, ctx)
    if spec.odom_slip:
        _choose_slips(plan, T_world_robot)
    return plan
