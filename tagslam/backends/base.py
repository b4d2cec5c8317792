"""The one interface every backend implements: frames of observations in, estimates out.

A backend is fed the frames of a sequence in time order (as they would arrive live) through
:meth:`Backend.add_frame`, each with its observations and, when the sequence has odometry,
``T_odom_robot`` at the frame's stamp. :meth:`Backend.finish` returns the
:class:`~tagslam.records.Estimates`: the tag map and the trajectory in the map frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ..records import Estimates, Observation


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


class Backend(Protocol):
    name: str

    def add_frame(self, inp: FrameInput) -> FrameOutput: ...

    def finish(self) -> Estimates: ...


def pick_anchor(observations: tuple[Observation, ...], anchor_tag: int | None) -> Observation | None:
    """The observation that fixes the map frame: the configured tag, or the first tag seen.

    "First tag seen" within one frame is the lowest id, so that the choice is deterministic.
    """
    if not observations:
        return None
    if anchor_tag is None:
        return min(observations, key=lambda o: o.tag_id)
    for o in observations:
        if o.tag_id == anchor_tag:
            return o
    return None
