"""Odometry only: the dead-reckoning baseline, for sequences that have wheel odometry.

The map frame is fixed like the other backends' (the anchor tag, the first known tag, or the
first tag seen, gets its pose): at that frame
``T_world_odom = T_world_anchor (T_odom_robot T_robot_anchor)^-1``.
From then on the robot pose is the odometry, ``T_world_robot = T_world_odom T_odom_robot``, and
each tag is placed once from its first sighting, ``T_world_tag = T_world_robot T_robot_tag``.
Nothing is ever corrected: this is what the wheels alone would have given the paper's robot
(its particle filter without a laser; the AMCL-style baseline is ``tagslam baseline mcl``).
"""

from __future__ import annotations

import time

import numpy as np

from tagslam.backends.base import FrameInput, FrameOutput, anchor_pose, pick_anchor
from tagslam.core.config import Config
from tagslam.core.errors import ConfigError
from tagslam.core.geometry import inv_T
from tagslam.core.records import Estimates, TagEstimate, TagSpec


class OdometryBackend:
    name = "odometry"

    def __init__(self, cfg: Config, tags: TagSpec) -> None:
        self._cfg = cfg
        self._tagspec = tags
        self._known = cfg.known_tag_poses()
        self._T_world_odom: np.ndarray | None = None
        self._anchor_tag: int | None = None
        self._T_world_tag: dict[int, np.ndarray] = {}
        self._n_obs: dict[int, int] = {}
        self._T_world_robot: dict[int, np.ndarray] = {}
        self._rejected: dict[str, int] = {}
        self._frames = 0
        self._frames_with_odometry = 0

    def add_frame(self, inp: FrameInput) -> FrameOutput:
        t0 = time.perf_counter()
        self._frames += 1
        if inp.T_odom_robot is None:
            self._rejected["no_odometry"] = self._rejected.get("no_odometry", 0) + len(
                inp.observations
            )
            return FrameOutput(inp.frame, None, _ms(t0), status="no_odometry")
        self._frames_with_odometry += 1
        new_tags: list[int] = []
        if self._T_world_odom is None:
            anchor = pick_anchor(inp.observations, self._cfg.anchor.tag_id, self._known)
            if anchor is None:
                self._rejected["before_anchor"] = self._rejected.get("before_anchor", 0) + len(
                    inp.observations
                )
                return FrameOutput(inp.frame, None, _ms(t0), status="before_anchor")
            T_world_anchor = anchor_pose(self._cfg, anchor.tag_id)
            self._T_world_odom = T_world_anchor @ inv_T(inp.T_odom_robot @ anchor.T_robot_tag)
            self._anchor_tag = anchor.tag_id
        T_world_robot = self._T_world_odom @ inp.T_odom_robot
        self._T_world_robot[inp.frame] = T_world_robot
        for o in inp.observations:
            if o.tag_id not in self._T_world_tag:
                self._T_world_tag[o.tag_id] = self._known.get(
                    o.tag_id, T_world_robot @ o.T_robot_tag
                )
                new_tags.append(o.tag_id)
            self._n_obs[o.tag_id] = self._n_obs.get(o.tag_id, 0) + 1
        status = "odometry_only" if not inp.observations else "ok"
        return FrameOutput(inp.frame, T_world_robot, _ms(t0), new_tags=new_tags, status=status)

    def finish(self) -> Estimates:
        if self._frames and not self._frames_with_odometry:
            raise ConfigError(
                "backend 'odometry': the sequence has no odometry (odometry.csv), "
                "or odometry.use is false"
            )
        tags = {
            tid: TagEstimate(
                tid,
                self._tagspec.family,
                self._tagspec.size_of(tid),
                T,
                None,
                self._n_obs.get(tid, 0),
            )
            for tid, T in self._T_world_tag.items()
        }
        return Estimates(
            tags=tags,
            T_world_robot=dict(self._T_world_robot),
            graph_error=None,
            rejected=dict(self._rejected),
            left_out_tags=[],
            anchor_tag=self._anchor_tag,
        )


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3
