"""The one interface every backend implements: frames of observations in, estimates out.

A backend is fed the frames of a sequence in time order (as they would arrive live) through
:meth:`Backend.add_frame`, each with its observations and, when the sequence has odometry,
``T_odom_robot`` at the frame's stamp. :meth:`Backend.finish` returns the
:class:`~tagslam.core.records.Estimates`: the tag map and the trajectory in the map frame.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from tagslam.core.config import Config
from tagslam.core.geometry import T_from_pos_quat
from tagslam.core.records import Estimates, Observation


@dataclass(frozen=True)
class FrameInput:
    """What a backend is told about one frame."""

    frame: int
    stamp: float
    observations: tuple[Observation, ...]
    T_odom_robot: np.ndarray | None = None


@dataclass
class FrameOutput:
    """What a backend knows right after a frame: the robot pose it has for it now (online)."""

    frame: int
    T_world_robot: np.ndarray | None
    update_ms: float
    new_tags: list[int] = field(default_factory=list)
    status: str = "ok"  # ok | odometry_only | not_connected | before_anchor
    # The frame's observations that entered the estimate (as they entered: the other IPPE
    # solution if it was taken), and those that did not, with why (for the viewer; the
    # reasons are those of Estimates.rejected, plus 'new_tag_pending': kept on probation).
    used: tuple[Observation, ...] = ()
    rejected: tuple[tuple[Observation, str], ...] = ()


class Backend(Protocol):
    name: str

    def add_frame(self, inp: FrameInput) -> FrameOutput: ...

    def finish(self) -> Estimates: ...


@runtime_checkable
class LiveEstimates(Protocol):
    """What a viewer may ask a backend between two frames (isam2, batch and chain answer it).

    None of it changes the estimate. ``T_world_tag`` / ``T_world_robot`` are 4x4; with
    ``ids`` / ``frames`` only those (of the map or the graph), else all: O(map + frames).
    ``current_tag_covariances`` are the 6x6 [rot; trans] covariances the backend already has
    at hand (the gate's cached marginals), never computed for the asking.
    ``current_graph_error`` evaluates the whole graph: O(factors).
    """

    def current_tags(self, ids: Iterable[int] | None = None) -> dict[int, np.ndarray]: ...

    def current_robot_poses(self, frames: Iterable[int] | None = None) -> dict[int, np.ndarray]: ...

    def current_tag_covariances(self) -> dict[int, np.ndarray]: ...

    def current_graph_error(self) -> float | None: ...


def pick_anchor(
    observations: tuple[Observation, ...],
    anchor_tag: int | None,
    known: dict[int, np.ndarray] | None = None,
    best_constrained: bool = False,
) -> Observation | None:
    """The observation that fixes the map frame: the configured tag; with known tags, the first
    known tag seen; else the first tag seen.

    "First tag seen" within one frame is the lowest id (the paper's choice, the chain's), or with
    ``best_constrained`` the tag of that frame measured with the smallest rotation covariance
    (the graph's: every later pose descends from this one sighting, and a far, frontal tag's can
    be 15 degrees off, seen on the corridor); ties go to the lowest id, so either is deterministic.
    """
    if not observations:
        return None
    if anchor_tag is not None:
        return next((o for o in observations if o.tag_id == anchor_tag), None)
    if known:
        return min(
            (o for o in observations if o.tag_id in known), key=lambda o: o.tag_id, default=None
        )
    if best_constrained:
        return min(observations, key=lambda o: (float(np.trace(o.covariance[:3, :3])), o.tag_id))
    return min(observations, key=lambda o: o.tag_id)


def anchor_pose(cfg: Config, tag_id: int) -> np.ndarray:
    """``T_world_tag`` the anchor tag is given: its known pose, or the configured anchor pose."""
    known = cfg.known_tag_poses()
    if tag_id in known:
        return known[tag_id]
    a = cfg.anchor
    return T_from_pos_quat(np.array(a.position), np.array(a.orientation))


def covisibility_groups(observations: dict[int, list[Observation]]) -> list[list[int]]:
    """Tags joined by being seen in one frame, as sorted id lists, largest group first.

    Groups never seen together can only be tied by priors (known tags) or odometry; nothing
    else links them, and no backend invents a link.
    """
    parent: dict[int, int] = {}

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for obs in observations.values():
        ids = sorted({o.tag_id for o in obs})
        for t in ids:
            parent.setdefault(t, t)
        for t in ids[1:]:
            ra, rb = find(ids[0]), find(t)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    groups: dict[int, list[int]] = {}
    for t in parent:
        groups.setdefault(find(t), []).append(t)
    return sorted((sorted(g) for g in groups.values()), key=lambda g: (-len(g), g[0]))
