"""The paper's greedy tag chaining, kept faithful so every result can be compared with it.

Goo et al., "Visual Localization through Fiduciary Markers and Particle Filter Drift
Calculation", section 3.1: the first tag seen is the origin; each new tag is placed once from a
co-visible tag already placed,

    T_n = T_{n-1} M_{n-1}^-1 M_n            (T: world-from-tag, M: robot-from-tag measured now)

and never revised; the robot pose is read off the last known tag, ``T_world_robot =
T_{n-1} M_{n-1}^-1``. "Last known" is the most recently placed of the tags in view, which is
the paper's previous tag in the chain. No covariances, no odometry: the chain has neither.
Known tags (``tags.known``) are placed at their known pose when first seen, and the first of
them seen is the origin's replacement: the chain then runs in the known tags' frame.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Iterable

import numpy as np

from tagslam.backends.base import FrameInput, FrameOutput, anchor_pose, pick_anchor
from tagslam.core.config import Config
from tagslam.core.geometry import inv_T
from tagslam.core.records import Estimates, TagEstimate, TagSpec

log = logging.getLogger(__name__)


class ChainBackend:
    name = "chain"

    def __init__(self, cfg: Config, tags: TagSpec) -> None:
        self._cfg = cfg
        self._tagspec = tags
        self._T_world_tag: dict[int, np.ndarray] = {}
        self._placed_order: dict[int, int] = {}  # tag id -> rank in placement order
        self._n_obs: dict[int, int] = {}
        self._T_world_robot: dict[int, np.ndarray] = {}
        self._rejected: dict[str, int] = {}
        self._seen: set[int] = set()
        self._known = cfg.known_tag_poses()

    def _count(self, reason: str, n: int = 1) -> None:
        self._rejected[reason] = self._rejected.get(reason, 0) + n

    def _place(self, tag_id: int, T_world_tag: np.ndarray) -> None:
        self._T_world_tag[tag_id] = T_world_tag
        self._placed_order[tag_id] = len(self._placed_order)

    def add_frame(self, inp: FrameInput) -> FrameOutput:
        t0 = time.perf_counter()
        obs = inp.observations
        # the paper's method has no camera variables: a camera to calibrate is left out
        uncalibrated = {c.name for c in self._cfg.calibration.cameras}
        if uncalibrated and any(o.camera in uncalibrated for o in obs):
            n = len(obs)
            obs = tuple(o for o in obs if o.camera not in uncalibrated)
            self._count("camera_not_calibrated", n - len(obs))
            inp = dataclasses.replace(inp, observations=obs)
        for o in obs:
            self._seen.add(o.tag_id)
        new_tags: list[int] = []
        if not self._T_world_tag:
            anchor = pick_anchor(obs, self._cfg.anchor.tag_id, self._known)
            if anchor is None:
                self._count("before_anchor", len(obs))
                return FrameOutput(
                    inp.frame,
                    None,
                    _ms(t0),
                    status="before_anchor",
                    rejected=tuple((o, "before_anchor") for o in obs),
                )
            self._place(anchor.tag_id, anchor_pose(self._cfg, anchor.tag_id))
            new_tags.append(anchor.tag_id)
        for o in obs:  # a known tag is placed at its known pose, not chained
            if o.tag_id in self._known and o.tag_id not in self._T_world_tag:
                self._place(o.tag_id, self._known[o.tag_id])
                new_tags.append(o.tag_id)
        known = [o for o in obs if o.tag_id in self._T_world_tag]
        if not known:
            self._count("no_known_tag", len(obs))
            return FrameOutput(
                inp.frame,
                None,
                _ms(t0),
                status="not_connected",
                rejected=tuple((o, "no_known_tag") for o in obs),
            )
        ref = max(known, key=lambda o: self._placed_order[o.tag_id])
        # T_{n-1} M_{n-1}^-1: the robot pose read off the last known tag.
        T_world_robot = self._T_world_tag[ref.tag_id] @ inv_T(ref.T_robot_tag)
        self._T_world_robot[inp.frame] = T_world_robot
        for o in obs:
            if o.tag_id not in self._T_world_tag:
                # T_n = T_{n-1} M_{n-1}^-1 M_n, placed once and never revised.
                self._place(o.tag_id, T_world_robot @ o.T_robot_tag)
                new_tags.append(o.tag_id)
            self._n_obs[o.tag_id] = self._n_obs.get(o.tag_id, 0) + 1
        return FrameOutput(inp.frame, T_world_robot, _ms(t0), new_tags=new_tags, used=obs)

    # --- what a viewer may ask between frames (base.LiveEstimates): the chain never revises --

    def current_tags(self, ids: Iterable[int] | None = None) -> dict[int, np.ndarray]:
        tags = self._T_world_tag if ids is None else [t for t in ids if t in self._T_world_tag]
        return {t: self._T_world_tag[t] for t in tags}

    def current_robot_poses(self, frames: Iterable[int] | None = None) -> dict[int, np.ndarray]:
        return (
            dict(self._T_world_robot)
            if frames is None
            else {f: self._T_world_robot[f] for f in frames}
        )

    def current_tag_covariances(self) -> dict[int, np.ndarray]:
        return {}  # the chain has none

    def current_graph_error(self) -> float | None:
        return None

    def finish(self) -> Estimates:
        tags = {
            tid: TagEstimate(
                tag_id=tid,
                family=self._tagspec.family,
                size=self._tagspec.size_of(tid),
                T_world_tag=T,
                covariance=None,
                observations=self._n_obs.get(tid, 0),
            )
            for tid, T in self._T_world_tag.items()
        }
        left_out = sorted(self._seen - set(tags))
        return Estimates(
            tags=tags,
            T_world_robot=dict(self._T_world_robot),
            graph_error=None,
            rejected=dict(self._rejected),
            left_out_tags=left_out,
            anchor_tag=next(iter(self._placed_order), None),
        )


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3
