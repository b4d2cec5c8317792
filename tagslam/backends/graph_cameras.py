"""Cameras joining the graph: a camera of ``calibration.cameras`` and its observations.

A camera with a prior (``position`` given; a TagSLAM ``camera_poses.yaml`` entry whose ``R`` is
looser than rigid) starts at its prior, which enters the graph with the first frame placed. A
camera without one is held back: its observations wait (they place no robot pose) while each
frame the other cameras place gives, for every tag of the map it sees, a candidate extrinsic
``T_world_robot^-1 T_world_tag T_cam_tag^-1``; from ``MIN_FRAMES`` frames of them that agree
(:meth:`~tagslam.backends.camera_factors.Extrinsics.initial`) the camera's variable joins, with
every observation held so far: of a placed frame and a map tag, through the gate; of a placed
frame and a new tag, on probation as any sighting; of a frame not placed yet, kept for
:meth:`~tagslam.backends.graph.GraphBuilder.revisit`. From then on its observations are those of
any camera, seen through the extrinsic's current estimate and its spread (the graph's marginal,
refreshed every ``backend.marginal_refresh_frames``), and entering as factors on its variable
(:func:`~tagslam.backends.camera_factors.camera_factor`). A camera that never sees a tag of the
map is not calibrated: its observations stay out, with a warning
(``tests/test_camera_calibration.py``).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable

import gtsam
import numpy as np

from tagslam.backends.base import FrameInput
from tagslam.backends.camera_factors import (
    INIT_SIGMA_ROT,
    INIT_SIGMA_TRANS,
    WEAK_SIGMA_ROT,
    WEAK_SIGMA_TRANS,
    CameraState,
)
from tagslam.backends.factors import FrameFactors, X, noise_from_covariance, noise_from_sigmas
from tagslam.backends.factors import pose3 as to_pose3
from tagslam.backends.graph_end import _residual2
from tagslam.backends.graph_tags import NewTags
from tagslam.core.records import Observation

log = logging.getLogger(__name__)


class CameraVariables(NewTags):
    """Cameras being calibrated (a mixin of :class:`~tagslam.backends.graph.GraphBuilder`)."""

    def _hold_uncalibrated(
        self, inp: FrameInput, estimate: Callable[[int], np.ndarray]
    ) -> tuple[FrameInput, list[Observation]]:
        """The frame with the observations of calibrated cameras seen through their extrinsic
        now, and those of cameras not initialised yet taken out (returned, to be held)."""
        ex = self.extrinsics
        if not ex or not inp.observations:
            return inp, []
        keep, held = [], []
        for cam in ex.cameras.values():
            if cam.inserted and not cam.in_graph:
                cam.in_graph = True  # handed to the backend with an earlier frame
            self._refresh_camera_covariance(cam)
        for o in inp.observations:
            state = ex.get(o.camera)
            if state is None:
                keep.append(o)
            elif state.T is None:
                held.append(o)
            else:
                keep.append(ex.in_robot(o, state, ex.current(state, estimate)))
        return dataclasses.replace(inp, observations=tuple(keep)), held

    def _refresh_camera_covariance(self, cam: CameraState) -> None:
        n = len(self.frames_in_graph)
        if (
            not cam.in_graph
            or self.marginal is None
            or n - cam.cov_frames < self.cfg.backend.marginal_refresh_frames
        ):
            return
        try:
            cam.cov = np.asarray(self.marginal(cam.key))
            cam.cov_frames = n
        except RuntimeError:
            pass

    def _calibrate_cameras(
        self,
        inp: FrameInput,
        held: list[Observation],
        ff: FrameFactors,
        estimate: Callable[[int], np.ndarray],
    ) -> None:
        """After the frame's factors: hold its observations of cameras not initialised yet,
        collect their candidate extrinsics when the frame is placed, and let in the cameras
        that are ready (adding to ``ff``)."""
        ex = self.extrinsics
        if not ex:
            return
        for o in held:
            ex.cameras[o.camera].held.append((inp.stamp, o))
        T_x = ff.T_world_robot_init
        if T_x is None:
            return
        for o in held:
            if not o.ambiguous and o.tag_id in self.tags_in_graph:
                cam = ex.cameras[o.camera]
                ex.candidate(cam, inp.frame, T_x, o, self._tag_estimate(o.tag_id, estimate))
        for cam in ex.cameras.values():
            if cam.inserted:
                continue
            if cam.prior is not None:
                cam.T, cam.cov = cam.prior
                self._insert_camera(cam, inp.frame, ff, cam.prior)
            else:
                T = ex.initial(cam)
                if T is None:
                    continue
                cam.T = T
                cam.cov = np.diag([INIT_SIGMA_ROT**2] * 3 + [INIT_SIGMA_TRANS**2] * 3)
                self._insert_camera(cam, inp.frame, ff, None)
            self._replay_held(cam, inp.frame, T_x, ff, estimate)
            # the frames held for the camera alone can be placed now: the backend revisits them
            ex.revisit = True

    def _insert_camera(
        self,
        cam: CameraState,
        frame: int,
        ff: FrameFactors,
        prior: tuple[np.ndarray, np.ndarray] | None,
    ) -> None:
        """The camera's variable at ``cam.T``, with its prior (or a weak one, see
        :data:`~tagslam.backends.camera_factors.WEAK_SIGMA_ROT`)."""
        assert cam.T is not None
        noise = (
            noise_from_covariance(prior[1])
            if prior is not None
            else noise_from_sigmas(WEAK_SIGMA_ROT, WEAK_SIGMA_TRANS)
        )
        ff.values.insert(cam.key, to_pose3(cam.T))
        ff.graph.add(gtsam.PriorFactorPose3(cam.key, to_pose3(cam.T), noise))
        cam.inserted, cam.init_frame = True, frame
        p = cam.T[:3, 3]
        log.info(
            "camera %s: extrinsic %s at frame %d, T_robot_cam position (%.3f, %.3f, %.3f) m",
            cam.name,
            "from its prior" if prior is not None else "initialised from the map",
            frame,
            *p,
        )

    def _replay_held(
        self,
        cam: CameraState,
        frame: int,
        T_x: np.ndarray,
        ff: FrameFactors,
        estimate: Callable[[int], np.ndarray],
    ) -> None:
        """The camera's held observations, now that it has a variable (see the module
        docstring); those of frames not placed yet are kept for revisit."""
        assert cam.T is not None
        placed = set(self.frames_in_graph)
        ex = self.extrinsics
        seen = ex.in_robot_many([raw for _, raw in cam.held], cam, cam.T)
        for (stamp, _), o in zip(cam.held, seen, strict=True):
            if o.frame not in placed:
                if self.cfg.backend.revisit_unplaced:
                    old = self.pending.get(o.frame)
                    inp = old[0] if old is not None else FrameInput(o.frame, stamp, ())
                    inp = dataclasses.replace(inp, observations=(*inp.observations, o))
                    reason = old[1] if old is not None else "not_connected"
                    self.pending[o.frame] = (inp, reason)
                    self._count(reason)
                else:
                    self._count("camera_not_calibrated")
                continue
            T_world_robot = T_x if o.frame == frame else estimate(X(o.frame))
            if o.tag_id not in self.tags_in_graph:
                ff.new_tags += self._sight_new_tags(
                    [o], T_world_robot, np.zeros((6, 6)), o.frame, ff.graph, ff.values, estimate
                )
                continue
            T_world_tag = self._tag_estimate(o.tag_id, estimate)
            T_robot_tag = np.linalg.inv(T_world_robot) @ T_world_tag
            if _residual2(T_robot_tag, o.T_robot_tag, o.covariance + self._floor) < self._chi2:
                self._add_observation(ff.graph, o)
                self._accepted_frames.setdefault(o.tag_id, []).append(o.frame)
            else:
                self._count("gate_chi2")
                self.gate["rejected"] += 1
                self._rejected_obs.append((o, "gate_chi2"))
        cam.held = []

    def uncalibrated_at_end(self) -> None:
        """Cameras never initialised: their held observations are counted out, with a warning."""
        for cam in self.extrinsics.cameras.values():
            if cam.inserted:
                continue
            if cam.held:
                self._count("camera_not_calibrated", len(cam.held))
            log.warning(
                "camera %s: %d observation(s), %d frame(s) with a candidate extrinsic: too few "
                "sightings of tags of the map to calibrate it; its observations are left out",
                cam.name,
                len(cam.held),
                len({f for f, _ in cam.candidates}),
            )
