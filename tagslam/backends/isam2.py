"""The factor graph solved incrementally: one iSAM2 update per frame with only its new factors.

New robot poses and tags are initialised from the current estimate (see
:class:`~tagslam.backends.graph.GraphBuilder`), so what the backend reports after each frame is
what a robot running it live would have known at that moment; :meth:`finish` returns the
smoothed estimate of the whole run.
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Callable, Iterable

import gtsam
import numpy as np

from tagslam.backends.base import FrameInput, FrameOutput
from tagslam.backends.factors import (
    REDESCENDING,
    SYMBOL_RE,
    FrameFactors,
    L,
    X,
    explain_gtsam_error,
    safe_marginal,
    with_final_kernels,
)
from tagslam.backends.graph import GraphBuilder
from tagslam.backends.graph_views import (
    cached_tag_covariances,
    frame_decisions,
    live_robot_poses,
    live_tags,
)
from tagslam.backends.keyframes import Keyframes
from tagslam.backends.reprojection import CornerRefinement, refine_if_corners
from tagslam.backends.singular import (
    check_map_frame,
    evidence,
    map_frame_text,
    singular_error,
    tag_keys,
    undetermined,
)
from tagslam.backends.solve import solve_graph
from tagslam.core.config import Config
from tagslam.core.errors import GraphError
from tagslam.core.records import Estimates, Observation, TagSpec

log = logging.getLogger(__name__)


class ISAM2Backend:
    """iSAM2 with the configured factorisation, and a QR re-factorisation when Cholesky fails.

    Incremental Cholesky can report a well-posed but poorly conditioned system as
    "indeterminate" (seen on a 200-tag, 4,100-frame corridor). QR does not, but costs up to
    15x more per update on densely connected graphs (a room: p99 6 -> 94 ms). So the default
    is Cholesky, and on such a failure the whole graph so far is handed to a fresh QR iSAM2
    from the last linearisation point, once, with a warning. If QR's marginals then show
    variables the graph holds no information on (:mod:`~tagslam.backends.singular`), the run
    ends there with a :class:`~tagslam.core.errors.GraphError` naming them and what constrains
    them, rather than solving an arbitrary map slowly; so does a system QR cannot solve either.
    All of them at once is the map frame, turning while the known tags that fix it are unseen:
    said, and QR goes on. Priors that can never fix the map frame are refused before any frame
    (:func:`~tagslam.backends.singular.check_map_frame`).
    """

    name = "isam2"

    def __init__(self, cfg: Config, tags: TagSpec) -> None:
        check_map_frame(cfg)
        self._cfg = cfg
        self._builder = GraphBuilder(cfg, tags, marginal=self._marginal)
        self._keyframes = Keyframes(cfg)  # which frames join the graph (backends/keyframes.py)
        self._factorization = cfg.backend.factorization
        self._isam = self._make_isam(self._factorization)
        self._estimates: dict[int, np.ndarray] = {}  # _estimate's, since the last update
        # Everything added so far, to re-seed a QR iSAM2 if Cholesky fails.
        self._all_factors = gtsam.NonlinearFactorGraph()
        self._all_initial = gtsam.Values()
        self.polish: dict = {}
        # backend.factor_model 'corners': the camera models by name (the caller sets them), for
        # the corner refinement at the end (backends/reprojection.py)
        self.cameras: dict = {}
        self.small_tags: list = []  # (Detection, size m): backend.corners_small_tags
        self.refined: CornerRefinement | None = None  # the corner refinement (bodies.joint)
        # FrameOutput.used/rejected filled in (the pipeline sets it when a viewer streams)
        self.report_decisions = False

    def _make_isam(self, factorization: str) -> gtsam.ISAM2:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self._cfg.backend.relinearize_threshold)
        params.relinearizeSkip = self._cfg.backend.relinearize_skip
        params.setFactorization(factorization.upper())
        return gtsam.ISAM2(params)

    def _estimate(self, key: int) -> np.ndarray:
        """A variable's estimate now, each computed once between two updates: a copy in the
        memory order GTSAM gives (column-major; numpy's products round by it)."""
        T = self._estimates.get(key)
        if T is None:
            T = self._estimates[key] = self._isam.calculateEstimatePose3(key).matrix()
        return T.copy(order="K")

    def _marginal(self, key: int) -> np.ndarray:
        return np.asarray(self._isam.marginalCovariance(key))

    def _refactorize_with_qr(self, frame: int, exc: RuntimeError, new_keys: list[int]) -> None:
        """The graph so far re-solved by a QR iSAM2 that replaces the Cholesky one, which failed
        with ``exc`` adding ``frame`` (-1: the end of the run) and the variables ``new_keys``.
        Raises GraphError when QR's marginals show variables the graph does not determine."""
        m = SYMBOL_RE.search(str(exc))
        near = f" near {m.group(1)}{m.group(2)}" if m else ""
        log.warning(
            "frame %d: iSAM2's Cholesky factorisation reported an indeterminate system%s; "
            "re-solving the graph so far with QR and continuing with QR",
            frame,
            near,
        )
        theta = self._isam.getLinearizationPoint()
        values = gtsam.Values()
        for key in self._all_initial.keys():
            values.insert(
                key, theta.atPose3(key) if theta.exists(key) else self._all_initial.atPose3(key)
            )
        self._factorization = "qr"
        self._isam = self._make_isam("qr")
        self._isam.update(self._all_factors, values)
        frames = [k for k in new_keys if chr(gtsam.Symbol(k).chr()) == "x"]
        keys = [*tag_keys(self._builder), *frames]
        found = undetermined(self._isam.marginalCovariance, keys)
        if found and len(found) < len(keys):
            raise singular_error(self._builder, self._all_factors, found, frame)
        if found:  # all of them: the known tags seen so far do not fix the map frame yet
            log.warning(
                "frame %d: the map's rotation is not fixed yet (it rests on %s); the known "
                "tags not seen yet fix it",
                frame,
                map_frame_text(self._builder),
            )

    def _update(self, frame: int, ff: FrameFactors) -> None:
        self._keyframes.graph_changed()
        self._estimates.clear()
        self._all_factors.push_back(ff.graph)
        self._all_initial.insert(ff.values)
        try:
            try:
                self._isam.update(ff.graph, ff.values)
            except RuntimeError as exc:
                if self._factorization == "qr":
                    raise
                self._refactorize_with_qr(frame, exc, list(ff.values.keys()))
        except RuntimeError as exc:
            raise self._graph_error(exc) from None

    def _graph_error(self, exc: RuntimeError) -> GraphError:
        """GTSAM's failure as a sentence, with what constrains the variable it names."""
        err = explain_gtsam_error(exc)
        m = SYMBOL_RE.search(str(exc))
        if m is None:
            return err
        return GraphError(f"{err}; it has {evidence(self._builder, self._all_factors, _key(m))}")

    def add_frame(self, inp: FrameInput) -> FrameOutput:
        t0 = time.perf_counter()
        T_skip = self._keyframes.skip(inp, self._builder, self._estimate)
        if T_skip is not None:  # not a keyframe: placed against the map, outside the graph
            status = "ok" if inp.observations else "odometry_only"
            seen = inp.observations if self.report_decisions else ()
            return FrameOutput(inp.frame, T_skip, _ms(t0), [], status, seen)
        n_used = len(self._builder.used_observations)
        self._builder.composed_odometry = self._keyframes.composed_odometry(inp)
        ff = self._builder.add_frame(inp, self._estimate)
        used: tuple[Observation, ...] = ()
        rejected: tuple[tuple[Observation, str], ...] = ()
        # for a viewer: read before revisit() changes them, and left out of the update's time
        if self.report_decisions:
            t_d = time.perf_counter()
            used, rejected = frame_decisions(self._builder, inp, ff, n_used)
            t0 += time.perf_counter() - t_d
        if ff.T_world_robot_init is None:  # nothing was added to the graph
            return FrameOutput(inp.frame, None, _ms(t0), ff.new_tags, ff.status, used, rejected)
        self._update(inp.frame, ff)
        if ff.new_tags or self._builder.extrinsics.take_revisit():  # frames these now place
            for frame, old in self._builder.revisit(self._estimate):
                self._update(frame, old)
        try:
            T = self._estimate(X(inp.frame))
        except RuntimeError as exc:
            raise explain_gtsam_error(exc) from None
        self._keyframes.joined(inp, T)
        return FrameOutput(inp.frame, T, _ms(t0), ff.new_tags, ff.status, used, rejected)

    # --- what a viewer may ask between frames (base.LiveEstimates); changes nothing ------------

    def current_tags(self, ids: Iterable[int] | None = None) -> dict[int, np.ndarray]:
        return live_tags(
            self._builder, self._estimate if ids is not None else self._all_estimates(), ids
        )

    def current_robot_poses(self, frames: Iterable[int] | None = None) -> dict[int, np.ndarray]:
        return live_robot_poses(
            self._builder, self._estimate if frames is not None else self._all_estimates(), frames
        )

    def _all_estimates(self) -> Callable[[int], np.ndarray]:
        """One ``calculateEstimate`` for all (a key at a time costs ~20x more each)."""
        values = self._isam.calculateEstimate()
        return lambda key: values.atPose3(key).matrix()

    def current_tag_covariances(self) -> dict[int, np.ndarray]:
        return cached_tag_covariances(self._builder)

    def current_graph_error(self) -> float | None:
        if not self._builder.frames_in_graph:
            return None
        return float(self._isam.getFactorsUnsafe().error(self._isam.calculateEstimate()))

    def _flush(self) -> None:
        """What joins at the end of the run (:meth:`GraphBuilder.end_of_run`)."""
        for frame, ff in self._builder.end_of_run(self._estimate):
            self._update(frame, ff)

    def finish(self) -> Estimates:
        """The smoothed estimate; with ``backend.polish``, re-solved once more with
        Levenberg-Marquardt from it over the whole graph (iSAM2 takes one Gauss-Newton step per
        update and relinearises only past its threshold, so late or tiny tags may not settle).
        ``self.polish`` says what that changed."""
        self._flush()
        self._builder.uncalibrated_at_end()
        extra = self._keyframes.join_at_end(self._builder, self._estimate, self._all_factors)
        try:
            values = self._isam.calculateEstimate()
        except RuntimeError as exc:
            raise explain_gtsam_error(exc) from None
        if extra is not None:  # the frames that were not keyframes, for the final solve
            self._all_factors = extra[0]
            self._all_initial.insert(extra[1])
            values.insert(extra[1])
        graph = self._isam.getFactorsUnsafe()
        error = float(graph.error(values)) if values.size() else None
        marginals = None
        b = self._cfg.backend
        n_factors = int(self._all_factors.size())
        if b.polish and values.size() and n_factors <= b.polish_max_factors:
            values, error, marginals = self._polish(values, error)
        elif b.polish:
            self.polish = {"ran": False, "why": f"{n_factors} factors > backend.polish_max_factors"}
        if not self.polish.get("ran") and (
            b.robust_kernel in REDESCENDING or b.odometry_kernel in REDESCENDING
        ):
            log.warning(
                "backend.robust_kernel/odometry_kernel %s is applied in the final polish, which "
                "did not run (backend.polish off or the graph too large): the estimate is Huber's",
                b.robust_kernel,
            )
            self.polish["redescending_kernel_applied"] = False

        refined = refine_if_corners(
            self._cfg,
            self._all_factors,
            values,
            self._builder.corner_observations(values),
            self.cameras,
            self._builder.extrinsics.keys(),
            self.small_tags,
            reselect=self._builder.corner_observations,
        )
        self.refined = refined
        if refined is not None:
            values, error = refined.values, refined.error
            self.polish["corner_refinement"] = refined.info

        def cov(key: int, what: str) -> np.ndarray | None:
            if not b.covariances:
                return None
            if refined is not None:
                fn = refined.marginal_covariance
                return safe_marginal(fn, key, what) if fn is not None else None
            if marginals is not None:
                return safe_marginal(marginals.marginalCovariance, key, what)
            if not self._isam.valueExists(key):  # a frame that joined the final solve only
                return None
            return safe_marginal(self._isam.marginalCovariance, key, what)

        est = self._builder.estimates(values, error, cov)
        est.polish = dict(self.polish)
        est.corners_used = set(refined.used) if refined is not None else None
        self._keyframes.complete(est)
        est.polish["keyframes"] = self._keyframes.summary()
        return est

    def _polish(
        self, values: gtsam.Values, error: float | None
    ) -> tuple[gtsam.Values, float | None, gtsam.Marginals | None]:
        """The whole graph re-solved by Levenberg-Marquardt from iSAM2's estimate ``values``
        (graph error ``error``): first with the tags mostly seen by their other IPPE solution
        turned over and the final kernels, again with the observations the live gate rejected
        that agree with the result. Returns the estimate kept, its error, and its marginals
        (when the polish improved the error and ``backend.covariances``); sets ``self.polish``."""
        b = self._cfg.backend
        self._all_factors, values, turned = self._builder.turned_over(self._all_factors, values)
        final = with_final_kernels(self._all_factors, b)
        if turned or final is not self._all_factors:
            self._all_factors = final
            error = float(self._all_factors.error(values))
        polished, after = self._solve_whole_graph(values)
        if polished is not None and self._builder.readmitted(self._all_factors, polished):
            # observations the live gate rejected, taken back: solved once more with them
            self._all_factors = with_final_kernels(self._all_factors, b)
            error = float(self._all_factors.error(values))
            polished, after = self._solve_whole_graph(polished)
        if polished is None or after is None or not after < float(self._all_factors.error(values)):
            self.polish = {
                "ran": True,
                "error_before": error,
                "error_after": error,
                "max_tag_shift_m": 0.0,
            }
            return values, error, None
        self.polish = {
            "ran": True,
            "error_before": error,
            "error_after": after,
            "max_tag_shift_m": self._max_tag_shift(values, polished),
            "tags_turned_over": turned,
        }
        marginals = None
        if b.covariances:
            try:
                marginals = gtsam.Marginals(self._all_factors, polished)
            except RuntimeError as exc:
                log.warning("no marginals after the polish (%s)", explain_gtsam_error(exc))
        return polished, after, marginals

    def _solve_whole_graph(self, start: gtsam.Values) -> tuple[gtsam.Values | None, float | None]:
        """Levenberg-Marquardt over all factors from ``start``: the result and its graph error,
        or (None, None) with a warning when GTSAM fails."""
        try:
            out = solve_graph(self._all_factors, start, self._cfg.backend)
            return out, float(self._all_factors.error(out))
        except (RuntimeError, GraphError) as exc:
            log.warning(
                "final polish failed (%s): keeping the iSAM2 estimate", explain_gtsam_error(exc)
            )
            return None, None

    def _max_tag_shift(self, before: gtsam.Values, after: gtsam.Values) -> float:
        """The largest distance (m) a tag of the map moved from ``before`` to ``after``."""
        return max(
            (
                float(
                    np.linalg.norm(
                        after.atPose3(L(t)).translation() - before.atPose3(L(t)).translation()
                    )
                )
                for t in self._builder.tags_in_graph
            ),
            default=0.0,
        )


def _key(m: re.Match[str]) -> int:
    """The gtsam key of a ``Symbol: l7`` match."""
    return int(gtsam.symbol(m.group(1), int(m.group(2))))


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3
