"""The factor graph shared by the isam2 and batch backends: :class:`GraphBuilder` turns frames
into new factors and initial values; the backends decide how to solve them (one iSAM2 update
per frame, or one Levenberg-Marquardt solve at the end). The variables and factors are those of
:mod:`tagslam.backends.factors`.

The builder is in parts, one module each, over its state (:mod:`~tagslam.backends.graph_state`):

* here, the frame as it comes: :meth:`GraphBuilder.add_frame`, the kept frames placed later
  (:meth:`GraphBuilder.revisit`), the odometry step and the frame's factors;
* :mod:`~tagslam.backends.graph_robot`: the robot pose of a frame from the consensus of its
  sources, and the chi-square gate of its observations of map tags (misread ids included);
* :mod:`~tagslam.backends.graph_tags`: tags joining the map (anchor, known tags, sightings on
  probation, the tags flushed at the end);
* :mod:`~tagslam.backends.graph_end`: the end of the run (tags turned over, observations
  readmitted, suspects, the estimates);
* :mod:`~tagslam.backends.graph_views`: what a viewer may read between frames.
"""

from __future__ import annotations

import bisect
import dataclasses
from collections.abc import Callable, Iterator
from typing import Any, NamedTuple

import gtsam
import numpy as np

from tagslam.backends.base import FrameInput
from tagslam.backends.factors import (
    REDESCENDING,
    SYMBOL_RE,
    FrameFactors,
    L,
    X,
    building_kernel,
    covariance_of,
    explain_gtsam_error,
    noise_from_covariance,
    noise_from_sigmas,
    observation_factor_keys,
    odometry_noise,
    pose3,
    robust,
    safe_marginal,
    with_final_kernels,
)
from tagslam.backends.gate import Hypothesis
from tagslam.backends.graph_cameras import CameraVariables
from tagslam.backends.graph_end import EndOfRun, Suspect, sample_frames
from tagslam.backends.graph_robot import RobotPlacement
from tagslam.backends.graph_tags import NewTags
from tagslam.backends.measurements import PendingMeasurements
from tagslam.backends.odometry_noise import OdometryNoise
from tagslam.core.config import Config
from tagslam.core.geometry import adjoint, inv_T
from tagslam.core.records import Estimates, TagSpec

# the names other modules import from here (the builder and the graph's vocabulary)
__all__ = [
    "REDESCENDING",
    "SYMBOL_RE",
    "FrameFactors",
    "GraphBuilder",
    "L",
    "Suspect",
    "X",
    "building_kernel",
    "covariance_of",
    "explain_gtsam_error",
    "noise_from_covariance",
    "noise_from_sigmas",
    "observation_factor_keys",
    "odometry_noise",
    "pose3",
    "robust",
    "safe_marginal",
    "sample_frames",
    "with_final_kernels",
]


class OdometryStep(NamedTuple):
    """The odometry step from the last frame odometry links to (``prev_frame``) to this one:
    ``T_prev_cur`` (``T_odom_prev^-1 T_odom_cur``), its noise, and the robot pose it implies."""

    prev_frame: int
    T_prev_cur: np.ndarray
    noise: gtsam.noiseModel.Gaussian
    hypothesis: Hypothesis


class GraphBuilder(RobotPlacement, CameraVariables, NewTags, EndOfRun):
    """Turns frames into factors. ``estimate(key)`` gives the current estimate of a variable;
    ``marginal(key)``, if given, its marginal covariance (the gate's map uncertainty).
    Measurements (``cfg.measurements``) join the factors of the frame, or of the flush, in which
    their last tag joins the map (:mod:`~tagslam.backends.measurements`)."""

    def __init__(
        self, cfg: Config, tags: TagSpec, marginal: Callable[[int], np.ndarray] | None = None
    ) -> None:
        super().__init__(cfg, tags, marginal)
        self.measurements = PendingMeasurements(cfg.measurements, tags.size_of)
        self._odometry_noise = OdometryNoise(cfg.odometry)
        self._last_odom_stamp: float | None = None  # s, the stamp of the last odometry frame
        self._pending_tags: dict[int, tuple[FrameInput, frozenset[int]]] = {}  # _tags_seen's
        # set by the backend before a live frame: (the frame odometry links it to, the covariance
        # of the step composed over the frames the keyframes skipped between them)
        self.composed_odometry: tuple[int, np.ndarray] | None = None

    def flush(self, estimate: Callable[[int], np.ndarray]) -> FrameFactors | None:
        ff = super().flush(estimate)
        if ff is not None:
            self.measurements.add_ready(ff.graph, self.tags_in_graph)
        return ff

    def estimates(self, *args: Any, **kwargs: Any) -> Estimates:
        self.measurements.log_unused()
        return super().estimates(*args, **kwargs)

    def add_frame(self, inp: FrameInput, estimate: Callable[[int], np.ndarray]) -> FrameFactors:
        """Factors of a frame as it comes. A frame none of whose tags is in the map yet (and that
        odometry does not place) is kept, to be placed by :meth:`revisit` once one of them is.
        Observations of cameras not calibrated yet are held
        (:mod:`~tagslam.backends.graph_cameras`)."""
        inp, held = self._hold_uncalibrated(inp, estimate)
        ff = self._frame_factors(inp, estimate, odometry=True)
        if ff.T_world_robot_init is None and inp.observations and self.cfg.backend.revisit_unplaced:
            self.pending[inp.frame] = (dataclasses.replace(inp, T_odom_robot=None), ff.status)
        self._calibrate_cameras(inp, held, ff, estimate)
        return ff

    def end_of_run(
        self, estimate: Callable[[int], np.ndarray]
    ) -> Iterator[tuple[int, FrameFactors]]:
        """What joins at the end, in order, each to be added before the next is asked for
        (frame -1: tags that :meth:`flush` lets join): the tags seen from one frame only, with
        the kept frames they place; then the kept frames that waited for more of their tags
        (:meth:`revisit` ``final``), and what those bring, again."""
        placed = True
        while placed:
            while (ff := self.flush(estimate)) is not None:
                yield -1, ff
                yield from self.revisit(estimate)
            placed = False
            for frame, ff in self.revisit(estimate, final=True):
                placed = True
                yield frame, ff

    def revisit(
        self, estimate: Callable[[int], np.ndarray], final: bool = False
    ) -> Iterator[tuple[int, FrameFactors]]:
        """Factors of kept frames that a tag of the map now places, one frame at a time (the
        caller solves between two, so that each starts from the current estimate); the tags they
        add may place more. Their odometry is not used: the frames around them may be missing.

        The next frame is the one nearest in time to a frame of the graph among those that two
        or more agreeing tags of the map place; only when none is left, the nearest that one
        observation places. The map so grows from where it is known, by views like those that
        placed its tags, and a frame placed from one view alone, whose best-fitting solution
        can be the mirror, comes last (``tests/test_revisit.py``; TagSLAM's test_5 in
        ``benchmarks/tagslam_suite.py``). A frame that one view would place but that sees tags
        not in the map yet waits for them, at the latest until the run's end (``final``, after
        the last flush; ``tests/test_revisit.py``, the room's frame 0)."""
        unconfirmed: dict[int, frozenset[int]] = {}  # frame -> its map tags when last checked
        failed: set[int] = set()  # not placed since the last frame placed
        placed = sorted(self.frames_in_graph)
        while self.pending:
            frame = self._next_to_revisit(estimate, placed, unconfirmed, failed, final)
            if frame is None:
                return
            inp, reason = self.pending.pop(frame)
            self._count(reason, -len(inp.observations))
            ff = self._frame_factors(inp, estimate, odometry=False)
            if ff.T_world_robot_init is None:  # its known tags do not place it yet (ambiguous)
                self.pending[frame] = (inp, ff.status)
                failed.add(frame)
                continue
            failed.clear()
            self._pending_tags.pop(frame, None)
            bisect.insort(placed, frame)
            yield frame, ff

    def _next_to_revisit(
        self,
        estimate: Callable[[int], np.ndarray],
        placed: list[int],
        unconfirmed: dict[int, frozenset[int]],
        failed: set[int],
        final: bool,
    ) -> int | None:
        """The kept frame :meth:`revisit` places next (None: none to place now); a frame found
        unconfirmed is checked again only once it sees more tags of the map, and, unless
        ``final``, placed from one view only if it sees no tag outside the map."""
        candidates = []
        in_map = self.tags_in_graph
        for frame, (inp, _) in self.pending.items():
            if frame in failed:
                continue
            tags = self._tags_seen(frame, inp)
            if tags.isdisjoint(in_map):
                continue
            seen = tags & in_map
            candidates.append((_gap(placed, frame), frame, seen, seen == tags))
        candidates.sort(key=lambda c: c[:2])
        for _, frame, seen, _ in candidates:
            if unconfirmed.get(frame) == seen:
                continue
            if self._confirmed_by_tags(self.pending[frame][0], estimate):
                return frame
            unconfirmed[frame] = seen
        return next((c[1] for c in candidates if final or c[3]), None)

    def _tags_seen(self, frame: int, inp: FrameInput) -> frozenset[int]:
        """The tags a kept frame's observations name, remembered while ``inp`` is the same."""
        cached = self._pending_tags.get(frame)
        if cached is None or cached[0] is not inp:
            cached = (inp, frozenset(o.tag_id for o in inp.observations))
            self._pending_tags[frame] = cached
        return cached[1]

    def _frame_factors(
        self, inp: FrameInput, estimate: Callable[[int], np.ndarray], odometry: bool
    ) -> FrameFactors:
        """The factors and initial values of one frame; ``odometry``: a live frame (a revisited
        one is not linked to the last)."""
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        obs = inp.observations
        for o in obs:
            self.seen.add(o.tag_id)
        self._T_new = {}
        new_tags = self._place_priors(inp, graph, values)
        if new_tags is None:
            self._count("before_anchor", len(obs))
            return FrameFactors(graph, values, None, status="before_anchor")

        in_map = [o for o in obs if o.tag_id in self.tags_in_graph]
        hyps = []
        for i, o in enumerate(in_map):
            hyps += self._robot_hypotheses(
                o, estimate, i, o.covariance_alt is not None and (o.ambiguous or self._gate_on)
            )
        step = self._odometry_step(inp, estimate) if odometry else None
        if step is not None:
            hyps.append(step.hypothesis)

        T_init, C_init, agree, inconsistent = self._place_robot(
            hyps, in_map, inp, estimate, odometry
        )
        if T_init is None:
            return self._frame_not_placed(graph, values, new_tags, inconsistent, len(obs))
        if step is not None and agree is not None and not agree.odometry:
            step = None  # the odometry step disagrees with the tags: a slip
            self.gate["odometry_rejected"] += 1
            self._count("odometry_step_rejected")
        gated = self._gate_observations(in_map, agree, T_init, inp.frame)
        kept, T_init = self._drop_misread_ids(gated, hyps, agree, T_init, estimate)
        if in_map and not kept:
            self.gate["frames_all_rejected"] += 1

        values.insert(X(inp.frame), pose3(T_init))
        if step is not None:
            b = self.cfg.backend
            noise = robust(step.noise, *building_kernel(b.odometry_kernel, b.odometry_kernel_param))
            graph.add(
                gtsam.BetweenFactorPose3(
                    X(step.prev_frame), X(inp.frame), pose3(step.T_prev_cur), noise
                )
            )
        for o in kept:
            self._add_observation(graph, o)
        new = [o for o in obs if o.tag_id not in self.tags_in_graph]
        new_tags += self._sight_new_tags(new, T_init, C_init, inp.frame, graph, values, estimate)

        self.frames_in_graph.append(inp.frame)
        if odometry:  # a live frame, not a revisited one
            self._last_placed = (inp.frame, inp.stamp)
            self._C_last = C_init
        if odometry and inp.T_odom_robot is not None:  # the last frame odometry can link to
            self._last_frame = inp.frame
            self._last_odom = inp.T_odom_robot
            self._last_odom_stamp = inp.stamp
        status = "ok" if obs else "odometry_only"
        self.measurements.add_ready(graph, self.tags_in_graph)
        return FrameFactors(graph, values, T_init, new_tags=new_tags, status=status)

    def _odometry_step(
        self, inp: FrameInput, estimate: Callable[[int], np.ndarray]
    ) -> OdometryStep | None:
        """The step from the last frame odometry links to, where odometry is used and both
        frames have it; its hypothesis carries the last frame's covariance through the step."""
        T_odom_prev, T_odom_cur, prev = self._last_odom, inp.T_odom_robot, self._last_frame
        if not self.cfg.odometry.use or T_odom_cur is None or T_odom_prev is None or prev is None:
            return None
        T_prev_cur = inv_T(T_odom_prev) @ T_odom_cur
        noise: gtsam.noiseModel.Gaussian = self._odometry_noise(
            T_prev_cur, self._last_odom_stamp, inp.stamp
        )
        composed = self.composed_odometry  # over skipped frames (Keyframes.composed_odometry)
        if composed is not None and composed[0] == prev:
            noise = noise_from_covariance(composed[1])
        C_last = self._C_last if self._C_last is not None else np.zeros((6, 6))
        Ad = adjoint(inv_T(T_prev_cur))
        hyp = Hypothesis(
            estimate(X(prev)) @ T_prev_cur, Ad @ C_last @ Ad.T + covariance_of(noise), None
        )
        return OdometryStep(prev, T_prev_cur, noise, hyp)

    def _frame_not_placed(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        new_tags: list[int],
        inconsistent: bool,
        n_obs: int,
    ) -> FrameFactors:
        """Nothing of the frame enters the graph: neither may the tags it would have added (a
        known tag seen only ambiguously, say); they join with the first frame placed."""
        for t in new_tags:
            self.tags_in_graph.discard(t)
            self._placed_at(t, None)
            self._T_new.pop(t, None)
        if self.anchor_tag in new_tags:
            self.anchor_tag = None
        self._unplace_boards()
        status = "inconsistent" if inconsistent else "not_connected"
        if inconsistent:
            self.gate["frames_inconsistent"] += 1
        self._count(status, n_obs)
        return FrameFactors(graph, values, None, status=status)


def _gap(placed: list[int], frame: int) -> int:
    """How many frames ``frame`` is from the nearest of ``placed`` (sorted; 0 if empty)."""
    if not placed:
        return 0
    i = bisect.bisect_left(placed, frame)
    if i == 0:
        return abs(placed[0] - frame)
    if i == len(placed):
        return abs(frame - placed[-1])
    return min(abs(frame - placed[i - 1]), abs(placed[i] - frame))
