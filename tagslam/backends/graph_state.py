"""What the graph builder holds over a run, and the small steps every part of it takes.

:class:`BuilderState` is the base of :class:`~tagslam.backends.graph.GraphBuilder`: the map so
far (tags and frames in the graph, where each tag was first placed), the counters the report
carries (``rejected``, ``gate``, ``ambiguity``), and the memories the end of the run decides
from (rejected observations, gate rejections, tags on probation). The parts of the builder
(``graph_robot``, ``graph_tags``, ``graph_end``) are mixins over it; ``graph_views`` only reads it.
"""

from __future__ import annotations

from collections.abc import Callable

import gtsam
import numpy as np

from tagslam.backends.base import FrameInput
from tagslam.backends.boards import BoardLayouts
from tagslam.backends.camera_factors import Extrinsics, camera_factor
from tagslam.backends.factors import L, X, building_kernel, noise_from_covariance, pose3, robust
from tagslam.backends.gate import Sighting
from tagslam.core.config import Config
from tagslam.core.geometry import inv_T
from tagslam.core.records import Observation, TagSpec

NEAR_M = 1.0  # a tag first placed this close may be where a new sighting is (drift since included)


class TagPlaces:
    """Where each tag of the map was first placed (world, m), and which of them a quad is at:
    the 'where a mapped tag is' check that tells a misread id."""

    def __init__(self, tagspec: TagSpec) -> None:
        self._tagspec = tagspec
        self._p_init: dict[int, np.ndarray] = {}
        # ids, positions (K,3) and sizes (K,) of _p_init, rebuilt only after it changes
        self._arrays: tuple[list[int], np.ndarray, np.ndarray] | None = None

    def placed(self, tag_id: int, p_world: np.ndarray | None) -> None:
        """Remember where a tag was first placed (None: forget it, its frame was not placed)."""
        if p_world is None:
            self._p_init.pop(tag_id, None)
        else:
            self._p_init[tag_id] = np.array(p_world, dtype=float)
        self._arrays = None

    def tag_at(
        self,
        p_world: np.ndarray,
        size: float,
        T_world_tag_now: Callable[[int], np.ndarray],
        camera: np.ndarray | None = None,
    ) -> int | None:
        """A tag of the map whose centre is within half a tag of ``p_world``, if any (the
        candidates are those first placed within a metre, then checked at their current poses,
        ``T_world_tag_now(tag_id)``).

        ``p_world`` is where a quad read as a tag of edge ``size`` puts it; with ``camera`` (the
        camera's position, world) it is scaled along the line of sight to each candidate's own
        size first: a misread quad of a bigger tag is solved that much closer (seen: a 0.24 m tag
        read as a 0.20 m one, 41 cm short, which then placed a tag 4.5 m from where it is)."""
        if not self._p_init:
            return None
        if self._arrays is None:
            ids_ = list(self._p_init)
            self._arrays = (
                ids_,
                np.array([self._p_init[t] for t in ids_]),
                np.array([self._tagspec.size_of(t) for t in ids_]),
            )
        ids, P, sizes = self._arrays
        if camera is None or not size > 0:
            Q = np.broadcast_to(p_world, P.shape)
        else:
            Q = camera + (p_world - camera) * (sizes / size)[:, None]
        for k in np.flatnonzero(np.linalg.norm(P - Q, axis=1) < NEAR_M):
            tid = ids[k]
            if np.linalg.norm(T_world_tag_now(tid)[:3, 3] - Q[k]) < 0.5 * max(size, sizes[k]):
                return tid
        return None


def camera_in_world(T_world_robot: np.ndarray, o: Observation) -> np.ndarray:
    """Where the camera that made ``o`` was (world), from the robot pose."""
    return (T_world_robot @ o.T_robot_tag @ inv_T(o.T_cam_tag))[:3, 3]


class BuilderState:
    """The builder's state. ``marginal(key)``, if given, is a variable's current marginal
    covariance (the gate's map uncertainty)."""

    def __init__(
        self, cfg: Config, tags: TagSpec, marginal: Callable[[int], np.ndarray] | None = None
    ) -> None:
        self.cfg = cfg
        self.tagspec = tags
        self.marginal = marginal
        # the map so far
        self.tags_in_graph: set[int] = set()
        self.frames_in_graph: list[int] = []
        self.n_obs: dict[int, int] = {}
        self.seen: set[int] = set()
        self.anchor_tag: int | None = None
        self.used_observations: list[Observation] = []  # as they entered the graph (flipped if so)
        self.pending: dict[int, tuple[FrameInput, str]] = {}  # frames not placed yet, and why
        # counters of the report
        self.rejected: dict[str, int] = {}
        self.ambiguity = {
            "ambiguous": 0,
            "kept_best": 0,
            "switched": 0,
            "unresolved": 0,
            "resolved_later": 0,
        }
        self.gate = {
            "checked": 0,
            "rejected": 0,
            "odometry_rejected": 0,
            "frames_all_rejected": 0,
            "frames_inconsistent": 0,
            "new_tags_confirmed": 0,
            "first_sightings_rejected": 0,
        }
        # the last frames placed, which the next one links to
        self._last_frame: int | None = None  # the last frame odometry can link to
        self._last_odom: np.ndarray | None = None  # its T_odom_robot
        self._last_placed: tuple[int, float] | None = None  # (frame, stamp) of the last live one
        self._C_last: np.ndarray | None = None  # the robot covariance that one was placed with
        # tags whose poses are given (tags.known) and the anchor's wait
        self._known = cfg.known_tag_poses()
        self._known_sigmas = {
            int(k.id): (k.sigma_rot, k.sigma_trans)  # type: ignore[arg-type]
            for k in cfg.tags.known
        }
        self._boards = BoardLayouts(cfg)  # tags.boards (backends/graph_boards.py)
        self._recent_ids: list[set[int]] = []  # tag ids of the last frames before the anchor
        # the tags of the map: initial poses of those added in this frame, where each was first
        # placed, and the covariances the gate uses
        self._T_new: dict[int, np.ndarray] = {}
        self._places = TagPlaces(tags)
        self._tag_cov: dict[int, tuple[int, np.ndarray]] = {}  # tag -> (frames placed then, cov)
        self._C_tag_init: dict[int, np.ndarray] = {}  # carried from where a tag was placed
        # sightings of tags not in the map yet: (observation, its candidate tag poses)
        self.probation: dict[int, list[tuple[Observation, Sighting]]] = {}
        # what the end of the run decides from
        self._gate_rejects: dict[int, list[tuple[int, np.ndarray]]] = {}  # (frame, T_world_tag)
        self._rejected_obs: list[tuple[Observation, str]] = []  # of map tags, and why
        self._accepted_frames: dict[int, list[int]] = {}
        # the cameras whose extrinsic is a variable (calibration.cameras; graph_cameras.py)
        self.extrinsics = Extrinsics(cfg)
        # the gate's settings
        b = cfg.backend
        self._gate_on = b.gate_chi2 > 0
        self._chi2 = b.gate_chi2 if self._gate_on else float("inf")
        self._floor = np.diag([b.gate_min_sigma_rot**2] * 3 + [b.gate_min_sigma_trans**2] * 3)
        # two solutions of a sighting fit alike when the excess of the other is within the
        # corner noise (px^2 over the 4 corners; that sum's spread is 4 sigma^2)
        self._misfit_tol = cfg.observation.pixel_sigma**2

    def _count(self, reason: str, n: int = 1) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + n

    def _obs_noise(self, o: Observation) -> gtsam.noiseModel.Base:
        b = self.cfg.backend
        return robust(
            noise_from_covariance(self.extrinsics.measurement_covariance(o)),
            *building_kernel(b.robust_kernel, b.robust_param),
        )

    def _observation_factor(self, o: Observation) -> gtsam.NonlinearFactor:
        """``BetweenFactorPose3(x, l, T_robot_tag)``, or for a camera being calibrated the
        factor on its variable too (:func:`~tagslam.backends.camera_factors.camera_factor`)."""
        cam = self.extrinsics.variable(o.camera)
        if cam is not None:
            return camera_factor(X(o.frame), cam.key, L(o.tag_id), o.T_cam_tag, self._obs_noise(o))
        return gtsam.BetweenFactorPose3(
            X(o.frame), L(o.tag_id), pose3(o.T_robot_tag), self._obs_noise(o)
        )

    def add_observation(self, graph: gtsam.NonlinearFactorGraph, o: Observation) -> None:
        """``o``'s factor into ``graph``, counted as used (keyframes.py adds skipped frames')."""
        self._add_observation(graph, o)

    def _add_observation(self, graph: gtsam.NonlinearFactorGraph, o: Observation) -> None:
        self.used_observations.append(o)
        graph.add(self._observation_factor(o))
        self.n_obs[o.tag_id] = self.n_obs.get(o.tag_id, 0) + 1

    def _tag_estimate(self, tag_id: int, estimate: Callable[[int], np.ndarray]) -> np.ndarray:
        """``T_world_tag`` of a tag of the map now (its initial pose if added in this frame)."""
        return self._T_new[tag_id] if tag_id in self._T_new else estimate(L(tag_id))

    def _placed_at(self, tag_id: int, p_world: np.ndarray | None) -> None:
        self._places.placed(tag_id, p_world)

    def _tag_at(
        self,
        p_world: np.ndarray,
        size: float,
        estimate: Callable[[int], np.ndarray],
        camera: np.ndarray | None = None,
    ) -> int | None:
        """:meth:`TagPlaces.tag_at` against the tags' current estimates."""
        return self._places.tag_at(
            p_world, size, lambda tid: self._tag_estimate(tid, estimate), camera
        )
