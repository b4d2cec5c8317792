"""The end of a run: what the builder decides once the whole run is known, and the result.

Tags whose observations mostly fit their other IPPE solution are turned over; observations the
live gate rejected that agree with the final estimate are taken back; tags whose rejected
sightings agree on another place, incompatible with the map's and a tag edge or more from it,
are reported as moved or as one id on two tags (a tag with a prior stays in the map); then the
estimates, with their covariances and the counts of the report.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np

from tagslam.backends.camera_factors import observation_keys
from tagslam.backends.factors import L, X, pose3
from tagslam.backends.graph_state import BuilderState
from tagslam.core.geometry import inv_T, rotation_angle, se3_log
from tagslam.core.records import Estimates, Observation, TagEstimate

log = logging.getLogger(__name__)

TURN_MIN_OBS = 6  # observations a tag needs before its orientation is reconsidered at the end
ROBOT_COVARIANCES = 100  # frames whose robot-pose marginal the result carries
SUSPECT_MIN = 3  # gate-rejected sightings that must agree to call a tag moved or duplicated
SUSPECT_RADIUS_M = 0.1  # rejected sightings this close to one another agree on a place
SUSPECT_DUPLICATE_M = 2.0  # a tag this far from its map place is another tag with the same id
# Squared Mahalanobis distance (3 dof) past which the other place is incompatible with the map's:
# the chi-square tail of 1e-4, the gate's (its 27.86 is that of 6 dof).
SUSPECT_CHI2 = 21.11


def sample_frames(by_frame: dict[int, Any] | list[int], n: int = ROBOT_COVARIANCES) -> Any:
    """At most ``n`` of the frames, spread evenly over the run (a dict stays a dict)."""
    frames = sorted(by_frame)
    keep = frames[:: max(1, -(-len(frames) // n))]
    return {f: by_frame[f] for f in keep} if isinstance(by_frame, dict) else keep


def suspect_kind(seen_after: int, sightings: int, distance_m: float) -> str:
    """``duplicate_id`` or ``moved``, for a tag whose ``sightings`` gate-rejected sightings agree
    on a place ``distance_m`` from its map place, and which was seen ``seen_after`` times at its
    map place after the first of them: seen again there (more than a fifth as often), it is two
    tags; metres away (``SUSPECT_DUPLICATE_M``) nobody carries a tag that far, and a one-way pass
    never comes back to tell (``tests/test_gate.py``)."""
    if seen_after > 0.2 * sightings or distance_m > SUSPECT_DUPLICATE_M:
        return "duplicate_id"
    return "moved"


@dataclass
class Suspect:
    """A tag of the map whose rejected sightings agree on another place: moved, or one id on two
    physical tags (``kind``), with both places (world, m), the frame the other place was first
    seen, and the evidence: how far apart the places are (``distance_m``), their Mahalanobis
    distance under the tag's marginal plus the spread of the sightings (``mahalanobis``), and
    the floor the distance had to pass (``floor_m``: a tag edge, at least ``SUSPECT_RADIUS_M``).
    A tag with a prior (``has_prior``: tags.known, the anchor or a board's layout) is never
    left out."""

    tag_id: int
    kind: str  # moved | duplicate_id
    frame: int
    map_position: np.ndarray
    other_position: np.ndarray
    sightings: int
    distance_m: float
    mahalanobis: float
    floor_m: float
    has_prior: bool

    @property
    def left_out(self) -> bool:
        """One id on two tags, neither fixed by a prior: the id stays out of the map."""
        return self.kind == "duplicate_id" and not self.has_prior

    def record(self) -> dict[str, Any]:
        """As the report lists it (positions and distances in m, world, to 0.1 mm)."""
        return {
            "tag": self.tag_id,
            "kind": self.kind,
            "frame": self.frame,
            "sightings": self.sightings,
            "map_position": [round(float(x), 4) for x in self.map_position],
            "other_position": [round(float(x), 4) for x in self.other_position],
            "distance_m": round(self.distance_m, 4),
            "mahalanobis": round(self.mahalanobis, 2),
            "floor_m": round(self.floor_m, 4),
            "has_prior": self.has_prior,
            "left_out": self.left_out,
        }

    def log(self) -> None:
        log.warning(
            "tag %d: %d sightings from frame %d on place it at (%.2f, %.2f, %.2f), %.2f m from "
            "its map place (%.2f, %.2f, %.2f; Mahalanobis %.1f, floor %.2f m): %s",
            self.tag_id,
            self.sightings,
            self.frame,
            *self.other_position,
            self.distance_m,
            *self.map_position,
            self.mahalanobis,
            self.floor_m,
            "the tag moved; they were rejected"
            if self.kind == "moved"
            else "one id on two tags, left out of the map"
            if self.left_out
            else "one id on two tags; kept in the map at its prior's place",
        )


def agreeing_sightings(p_world: np.ndarray) -> np.ndarray:
    """Indices of the largest group of sighted positions ``p_world`` (N,3; world, m) within
    ``SUSPECT_RADIUS_M`` of one of them (that one's neighbours)."""
    near = np.linalg.norm(p_world[:, None] - p_world[None], axis=2) < SUSPECT_RADIUS_M
    return np.flatnonzero(near[int(np.argmax(near.sum(axis=1)))])


def place_mahalanobis(
    T_world_tag: np.ndarray,
    cov_rot_trans: np.ndarray | None,
    p_sightings: np.ndarray,
    floor_sigma_m: float,
) -> float:
    """Mahalanobis distance between a tag's map place and the median of ``p_sightings`` (N,3;
    world, m): under the tag's marginal position covariance (the translation block of the 6x6
    ``cov_rot_trans``, tag frame, turned into the world's; None: none) plus the spread of the
    sightings, each direction at least ``floor_sigma_m``."""
    R = T_world_tag[:3, :3]
    C = np.eye(3) * floor_sigma_m**2 + np.cov(p_sightings.T, bias=True)
    if cov_rot_trans is not None:
        C = C + R @ np.asarray(cov_rot_trans)[3:, 3:] @ R.T
    d = np.median(p_sightings, axis=0) - T_world_tag[:3, 3]
    try:
        return float(np.sqrt(max(float(d @ np.linalg.solve(C, d)), 0.0)))
    except np.linalg.LinAlgError:
        return float("inf")


class EndOfRun(BuilderState):
    """The decisions at the end of a run and the result (a mixin of
    :class:`~tagslam.backends.graph.GraphBuilder`)."""

    def corner_observations(self, values: gtsam.Values | None = None) -> list[Observation]:
        """The observations in the graph whose corners the corner refinement may use: all but
        those that took their other IPPE solution, fit it worse than 2 ``pixel_sigma`` RMS (or
        twice the median fit, if that is larger) and still agree with ``values``, the estimate
        the refinement starts from (:meth:`_estimate_agrees`)
        (corners that fit a pose the frame disagreed with better than the one it agreed with: a
        flipped or misread quad); their pose factor stays. The gate chose against the map of its
        moment: a view switched to agree with a tag that entered the map as its mirror, which
        the whole run's estimate then corrected, joins with its corners
        (``tests/test_reprojection.py::test_a_switched_view_the_estimate_turned_back_joins_with_its_corners``).
        With ``backend.corners_switched_views`` (TagSLAM's model: every detection a corner
        factor) all of them (``tests/test_reprojection.py``)."""
        if self.cfg.backend.corners_switched_views:
            return list(self.used_observations)
        errors = [o.reprojection_error_px for o in self.used_observations]
        sigma = max(self.cfg.observation.pixel_sigma, float(np.median(errors)) if errors else 0.0)
        return [
            o
            for o in self.used_observations
            if not (
                o.reprojection_error_px > o.reprojection_error_alt_px
                and o.reprojection_error_px > 2.0 * sigma
                and self._estimate_agrees(o, values)
            )
        ]

    def _estimate_agrees(self, o: Observation, values: gtsam.Values | None) -> bool:
        """Whether the pose of tag ``o.tag_id`` in ``o``'s camera at ``values`` (the frame's,
        the tag's and a calibrated camera's extrinsic) is nearer in rotation to ``o``'s
        solution than to its other IPPE solution; True where ``values`` lacks one of them."""
        if (
            values is None
            or o.T_cam_tag_alt is None
            or not (values.exists(X(o.frame)) and values.exists(L(o.tag_id)))
        ):
            return True
        cam = self.extrinsics.variable(o.camera)
        if cam is not None and values.exists(cam.key):
            T_robot_cam = values.atPose3(cam.key).matrix()
        else:
            T_robot_cam = o.T_robot_tag @ inv_T(o.T_cam_tag)
        T_world_cam = values.atPose3(X(o.frame)).matrix() @ T_robot_cam
        R = (inv_T(T_world_cam) @ values.atPose3(L(o.tag_id)).matrix())[:3, :3]
        here = rotation_angle(o.T_cam_tag[:3, :3].T @ R)
        return here <= rotation_angle(o.T_cam_tag_alt[:3, :3].T @ R)

    def turned_over(
        self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values
    ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, list[int]]:
        """``graph`` with the tags whose observations mostly took their *other* IPPE solution
        turned over: their observation factors rebuilt from the best-fitting solutions and their
        poses re-initialised from them. Such a tag entered the map from sightings that were all
        flipped the same way (nearby views flip alike), and the gate then kept choosing the
        solutions that agree with it (seen: a room tag 47 degrees off, 42 observations). Returns
        the new graph and values and the tags turned over (none: ``graph`` and ``values``)."""
        by_tag: dict[int, list[Observation]] = {}
        for o in self.used_observations:
            by_tag.setdefault(o.tag_id, []).append(o)
        turn = []
        for tid, obs in sorted(by_tag.items()):
            switched = sum(1 for o in obs if o.reprojection_error_px > o.reprojection_error_alt_px)
            if (
                len(obs) >= TURN_MIN_OBS
                and switched > 0.5 * len(obs)
                and tid != self.anchor_tag
                and tid not in self._known
                and tid not in self._boards.board_of  # its board's layout holds it
                and all(o.T_cam_tag_alt is not None and o.covariance_alt is not None for o in obs)
            ):
                turn.append(tid)
        if not turn:
            return graph, values, []
        keys = {L(t) for t in turn}
        out = gtsam.NonlinearFactorGraph()
        for i in range(graph.size()):
            f = graph.at(i)
            if f is None:
                continue
            xl = observation_keys(f)  # a calibrated camera's too
            if xl is not None and xl[1] in keys:
                continue
            out.add(f)
        new_values = gtsam.Values(values)
        for tid in turn:
            obs = [
                o.flipped() if o.reprojection_error_px > o.reprojection_error_alt_px else o
                for o in by_tag[tid]
            ]
            for o in obs:
                out.add(self._observation_factor(o))
            best = min(obs, key=lambda o: float(np.trace(o.covariance[3:, 3:])))
            T = values.atPose3(X(best.frame)).matrix() @ best.T_robot_tag
            new_values.update(L(tid), pose3(T))
            self.ambiguity["tags_turned_over"] = self.ambiguity.get("tags_turned_over", 0) + 1
        log.info(
            "tag(s) %s turned over: most of their observations fit the other IPPE solution",
            ", ".join(map(str, turn)),
        )
        return out, new_values, turn

    def readmitted(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> int:
        """Observations rejected as they came (``gate_chi2``, ``ambiguous_unresolved``,
        ``first_sighting_rejected``) that agree with the estimate ``values`` of the whole run,
        added to ``graph``; returns how many.

        The gate judges each observation against the map of that moment. A tag that entered the
        map wrong (its first views flipped alike) and was corrected later (:meth:`turned_over`,
        the sightings that followed) had its good observations rejected meanwhile: seen, 40 of a
        corridor tag's 65, weakening the chain of tags there. Each is taken back, as the solution
        that agrees, when its factor's squared Mahalanobis residual at ``values`` is below the
        gate's threshold under the observation's covariance alone (the estimate's own
        uncertainty left out: stricter than the live gate). A moved tag's or a second tag's
        sightings disagree with the map place and stay out.
        """
        if not self._gate_on or not self._rejected_obs:
            return 0
        keep: list[tuple[Observation, str]] = []
        back: list[tuple[Observation, str]] = []
        for o, reason in self._rejected_obs:
            if not (values.exists(X(o.frame)) and values.exists(L(o.tag_id))):
                keep.append((o, reason))
                continue
            cam = self.extrinsics.variable(o.camera)
            if cam is not None and values.exists(cam.key):  # through the extrinsic found
                o = self.extrinsics.in_robot(o, cam, values.atPose3(cam.key).matrix())
            T_robot_tag = (
                inv_T(values.atPose3(X(o.frame)).matrix()) @ values.atPose3(L(o.tag_id)).matrix()
            )
            sols = [(o, o.covariance)]
            if o.T_robot_tag_alt is not None and o.covariance_alt is not None:
                sols.append((o.flipped(), o.covariance_alt))
            d2 = [_residual2(T_robot_tag, s.T_robot_tag, C + self._floor) for s, C in sols]
            k = int(np.argmin(d2))
            if d2[k] < self._chi2:
                back.append((sols[k][0], reason))
                if k == 1:
                    self.ambiguity["switched"] += 1
            else:
                keep.append((o, reason))
        if not back:
            return 0
        self._rejected_obs = keep
        gone = {(o.frame, o.tag_id) for o, _ in back}
        for tid in {t for _, t in gone}:
            self._gate_rejects[tid] = [
                (f, T) for f, T in self._gate_rejects.get(tid, []) if (f, tid) not in gone
            ]
        for o, reason in back:
            self._count(reason, -1)
            if reason == "gate_chi2":
                self.gate["rejected"] -= 1
            elif reason == "first_sighting_rejected":
                self.gate["first_sightings_rejected"] -= 1
            else:
                self.ambiguity["unresolved"] -= 1
            self._add_observation(graph, o)
            self._accepted_frames.setdefault(o.tag_id, []).append(o.frame)
        self.rejected = {k: v for k, v in self.rejected.items() if v}
        self.gate["readmitted"] = self.gate.get("readmitted", 0) + len(back)
        log.info(
            "%d observation(s) rejected as they came agree with the final estimate: taken back",
            len(back),
        )
        return len(back)

    def suspects(
        self, values: gtsam.Values, covariance: Callable[[int], np.ndarray | None]
    ) -> list[Suspect]:
        """Tags whose gate-rejected sightings agree with each other on a place away from the
        map's (``moved`` when the map place is not seen again after it, else ``duplicate_id``):
        farther than a tag edge (at least ``SUSPECT_RADIUS_M``) and incompatible with it under
        ``covariance(tag_id)`` (its 6x6 marginal, or None) plus the sightings' spread."""
        out = []
        for tid, rej in sorted(self._rejected_places(values).items()):
            if len(rej) < SUSPECT_MIN or not values.exists(L(tid)):
                continue
            s = self._suspect(tid, rej, values.atPose3(L(tid)).matrix(), covariance)
            if s is not None:
                s.log()
                out.append(s)
        return out

    def _rejected_places(self, values: gtsam.Values) -> dict[int, list[tuple[int, np.ndarray]]]:
        """The gate-rejected sightings ``(frame, T_world_tag)`` of each tag, placed at the
        estimate ``values``: the frame's pose and the extrinsic found for a calibrated camera.
        Placed as they were rejected, a camera's sightings before its extrinsic settled put the
        tag wherever that first guess did, all alike: a false second place, metres off (test_5,
        5 of its 17 tags; ``tests/test_gate.py``). A frame not in ``values`` keeps the place
        of its rejection."""
        stored: dict[tuple[int, int], list[np.ndarray]] = {}
        for tid, rej in self._gate_rejects.items():
            for f, T in rej:
                stored.setdefault((f, tid), []).append(T)
        out: dict[int, list[tuple[int, np.ndarray]]] = {}
        for o, reason in self._rejected_obs:
            if reason != "gate_chi2" or not stored.get((o.frame, o.tag_id)):
                continue
            T_world_tag = stored[(o.frame, o.tag_id)].pop(0)
            if values.exists(X(o.frame)):
                T_robot_tag = o.T_robot_tag
                cam = self.extrinsics.variable(o.camera)
                if cam is not None and values.exists(cam.key):
                    T_robot_tag = values.atPose3(cam.key).matrix() @ o.T_cam_tag
                T_world_tag = values.atPose3(X(o.frame)).matrix() @ T_robot_tag
            out.setdefault(o.tag_id, []).append((o.frame, T_world_tag))
        return out

    def _suspect(
        self,
        tid: int,
        rejected: list[tuple[int, np.ndarray]],
        T_world_tag: np.ndarray,
        covariance: Callable[[int], np.ndarray | None],
    ) -> Suspect | None:
        """The suspect tag ``tid`` is, from its gate-rejected sightings ``(frame,
        T_world_tag)`` and its map pose ``T_world_tag``; None if they do not make one."""
        p = np.array([T[:3, 3] for _, T in rejected])
        members = agreeing_sightings(p)
        if len(members) < SUSPECT_MIN:
            return None
        other, here = np.median(p[members], axis=0), T_world_tag[:3, 3]
        distance = float(np.linalg.norm(other - here))
        floor = max(self.tagspec.size_of(tid), SUSPECT_RADIUS_M)
        if distance <= floor:
            return None
        m = place_mahalanobis(
            T_world_tag, covariance(tid), p[members], self.cfg.backend.gate_min_sigma_trans
        )
        if not m**2 > SUSPECT_CHI2:
            return None
        first = min(rejected[k][0] for k in members)
        later = sum(1 for f in self._accepted_frames.get(tid, []) if f > first)
        return Suspect(
            tag_id=tid,
            kind=suspect_kind(later, len(members), distance),
            frame=first,
            map_position=np.array(here),
            other_position=other,
            sightings=len(members),
            distance_m=distance,
            mahalanobis=m,
            floor_m=floor,
            has_prior=(
                tid in self._known or tid == self.anchor_tag or tid in self._boards.board_of
            ),
        )

    def estimates(
        self,
        values: gtsam.Values,
        graph_error: float | None,
        marginal: Callable[[int, str], np.ndarray | None],
    ) -> Estimates:
        """The result; ``marginal(key, what)`` gives a variable's marginal covariance (None if
        there is none): every tag's, and the robot's at up to ``ROBOT_COVARIANCES`` frames spread
        over the run (for the robot-pose NEES; all of them would cost a marginal per frame)."""
        covariances = {tid: marginal(L(tid), f"tag {tid}") for tid in sorted(self.tags_in_graph)}
        suspects = self.suspects(values, covariances.__getitem__)
        # one id on two physical tags: which is "the" tag nobody can tell, and a robot seeing the
        # id later cannot know which it sees; the id stays out of the map (both places reported),
        # unless a prior says where the tag is
        duplicated = {s.tag_id for s in suspects if s.left_out}
        tags = {
            tid: TagEstimate(
                tag_id=tid,
                family=self.tagspec.family,
                size=self.tagspec.size_of(tid),
                T_world_tag=values.atPose3(L(tid)).matrix(),
                covariance=covariances[tid],
                observations=self.n_obs.get(tid, 0),
            )
            for tid in sorted(self.tags_in_graph - duplicated)
        }
        traj = {f: values.atPose3(X(f)).matrix() for f in self.frames_in_graph}
        robot_cov = {
            f: c
            for f in sample_frames(traj)
            if (c := marginal(X(f), f"the robot at frame {f}")) is not None
        }
        unconfirmed = self._close_probation()
        single = sorted(t for t, n in self.n_obs.items() if n == 1)
        if single:
            log.warning(
                "tag(s) %s seen in one frame only: their poses rest on a single observation",
                ", ".join(map(str, single)),
            )
        return Estimates(
            tags=tags,
            T_world_robot=traj,
            graph_error=graph_error,
            rejected=dict(self.rejected),
            left_out_tags=sorted((self.seen - self.tags_in_graph) | duplicated),
            anchor_tag=self.anchor_tag,
            ambiguity=dict(self.ambiguity),
            gate=dict(self.gate),
            unconfirmed_tags=unconfirmed,
            robot_covariances=robot_cov,
            suspects=[s.record() for s in suspects],
            extrinsics=self.extrinsics.results(values, marginal, self.used_observations),
        )

    def _close_probation(self) -> list[int]:
        """The tags still on probation at the end (unconfirmed), their sightings counted as
        rejected (``ambiguous_unresolved`` or ``new_tag_unconfirmed``); probation is emptied."""
        left = sum(len(v) for v in self.probation.values())
        unconfirmed = sorted(self.probation)
        if left:
            amb = sum(1 for v in self.probation.values() for _, s in v if s.ambiguous)
            self.ambiguity["unresolved"] += amb
            if amb:
                self._count("ambiguous_unresolved", amb)
            if left - amb:
                self._count("new_tag_unconfirmed", left - amb)
            self.probation.clear()
        return unconfirmed


def _residual2(T_robot_tag_est: np.ndarray, T_robot_tag_meas: np.ndarray, C: np.ndarray) -> float:
    """Squared Mahalanobis norm of a between factor's residual ``Log(M^-1 T_est)`` under ``C``."""
    e = se3_log(inv_T(T_robot_tag_meas) @ T_robot_tag_est)
    try:
        return float(e @ np.linalg.solve(C, e))
    except np.linalg.LinAlgError:
        return float("inf")
