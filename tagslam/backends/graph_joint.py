"""The joint final solve (``bodies.joint``): the map, the moving rig and the moving bodies at once.

The body graph (:mod:`~tagslam.backends.graph_bodies`) solves the moving bodies with the moving
rig's poses and the cameras' extrinsics held at the backend's estimate. A body with a motion
model (its own odometry, or TagSLAM's fake odometry) carries its pose from frame to frame, so
its observations say where the rig was; a body seen through a calibrated camera says where
that camera is on the rig; held, the rig and the extrinsics hear none of it. The joint solve
takes both solutions as its start and solves, by the corner refinement's Levenberg-Marquardt
(:func:`~tagslam.backends.reprojection.levenberg_marquardt`), the sum of two problems:

* the map's final corner refinement as the backend solved it
  (:func:`~tagslam.backends.reprojection.map_problem`): its kept factors (the gauge's and the
  known tags' priors, the rig's odometry steps, boards, cameras' priors) and the corners of
  every observation it used;
* the body graph's: its priors and motion factors and every body observation placed, each
  chain's rig pose now the map's variable ``x`` of its frame and its camera's extrinsic the
  map's ``c`` (a flexing camera's ``e`` of that frame) where the map has it.

So the rig has one pose per frame and each map tag one pose, shared by both problems. Without
a motion model a body's pose of a frame is free and absorbs any change of the rig's: its
residuals depend on ``T_world_rig^-1 T_world_body`` alone, and through fixed extrinsics the
joint optimum is the sequential one (tests/test_graph_joint.py checks it); the solve is then
skipped (``info["joint"]["why"]``). The marginals (the tags', the rig's sampled frames', the
calibrated cameras') are read again from the joint problem at its solution.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import gtsam
import numpy as np

from tagslam.backends.factors import X, safe_marginal
from tagslam.backends.graph_end import sample_frames
from tagslam.backends.reprojection import (
    CornerRefinement,
    corner_rms_px,
    final_marginals,
    levenberg_marquardt,
    map_problem,
)

# the body graph's types (graph_bodies.BodyGraph, Chain, BodyProblem), which import this module
BodyGraph = Any
Chain = Any

log = logging.getLogger(__name__)

JOINT_SETTLED_LAMBDA = 1e-6  # the map refinement's: small steps end it only when this little damped


@dataclass
class JointMap:
    """The map's side of the joint solve: its problem (``cost``, ``linearize``) and solution
    with every variable; per camera name its extrinsic's key where the map calibrated it, and
    per (frame key, camera) the key of that frame's (a flexing camera's per-frame one)."""

    problem: Any
    values: gtsam.Values
    camera_key: dict[str, int] = field(default_factory=dict)
    frame_camera_key: dict[tuple[int, str], int] = field(default_factory=dict)


@dataclass
class JointResult:
    """What the joint solve moved: the rig's pose per frame, the map's tags and the calibrated
    extrinsics ``T_robot_cam`` (the bodies' poses and tags are written into the body graph's
    values); with ``backend.covariances`` their marginals at the joint solution (6x6, right
    tangent [rot; trans]): every tag's, the rig's at the frames the map refinement samples
    (:func:`~tagslam.backends.graph_end.sample_frames`) and each calibrated camera's. A flexing
    camera's per-frame extrinsics (``e``) are variables of the joint solve but, as the map
    refinement drops them from its result (:func:`~tagslam.backends.wiggle.without`), nothing
    per frame is output: none is here (tests/test_graph_joint.py, the flexing camera)."""

    T_world_rig: dict[int, np.ndarray]
    T_world_tag: dict[int, np.ndarray]
    T_robot_cam: dict[str, np.ndarray]
    tag_covariance: dict[int, np.ndarray] = field(default_factory=dict)
    rig_covariance: dict[int, np.ndarray] = field(default_factory=dict)
    camera_covariance: dict[str, np.ndarray] = field(default_factory=dict)


def joint_map(refined: CornerRefinement | None) -> JointMap | None:
    """The map's side from the backend's corner refinement; None where it did not run (the
    pose factor model, no camera models): the joint solve needs the map's corner problem."""
    got = map_problem(refined) if refined is not None else None
    if got is None:
        return None
    prob, values = got
    cs = prob.cs
    jm = JointMap(prob, values)
    c_keys = cs.c_keys if cs.c_keys is not None else np.full(len(cs), -1, dtype=np.int64)
    for x, c, k in zip(cs.x_keys.tolist(), cs.camera_index.tolist(), c_keys.tolist(), strict=True):
        if k < 0:
            continue
        name = cs.cameras[int(c)].name
        jm.frame_camera_key[(int(x), name)] = int(k)
        if chr(gtsam.Symbol(int(k)).chr()) == "c":  # a calibrated camera's (not a flex's)
            jm.camera_key[name] = int(k)
    return jm


class JointProblem:
    """The sum of problems over one set of values, for Levenberg-Marquardt."""

    def __init__(self, parts: list[Any]) -> None:
        self.parts = parts

    def cost(self, values: gtsam.Values) -> float:
        return float(sum(p.cost(values) for p in self.parts))

    def linearize(self, values: gtsam.Values) -> gtsam.GaussianFactorGraph:
        lin = self.parts[0].linearize(values)
        for p in self.parts[1:]:
            lin.push_back(p.linearize(values))
        return lin


def joint_chains(chains: list[Chain], jm: JointMap) -> list[Chain]:
    """The body observations' chains with the rig's pose of their frame and their camera's
    extrinsic the map's variables, where the map has them (else held, as before)."""
    out = []
    for c in chains:
        keys, const = list(c.keys), list(c.const)
        x = int(X(c.o.frame))
        if keys[0] < 0 and jm.values.exists(x):
            keys[0], const[0] = x, None
            k = jm.frame_camera_key.get((x, c.o.camera), jm.camera_key.get(c.o.camera, -1))
            if keys[1] < 0 and k >= 0 and jm.values.exists(k):
                keys[1], const[1] = k, None
        k4, c2 = (keys[0], keys[1], keys[2], keys[3]), (const[0], const[1])
        out.append(dataclasses.replace(c, keys=k4, const=c2))
    return out


def why_not(bg: BodyGraph, kept: gtsam.NonlinearFactorGraph, chains: list[Chain]) -> str:
    """Why the joint solve would change nothing ('' if it may): a static rig (no rig pose to
    move), amnesia (TagSLAM's frame-by-frame solve, the map's tags with it), no body chain
    with a variable rig pose, or no motion factor and no calibrated camera among them."""
    if bg.static or bg.amnesia:
        return "static rig" if bg.static else "amnesia"
    if not any(c.keys[0] >= 0 for c in chains):
        return "no body observation from a rig pose of the map"
    motion = any(isinstance(kept.at(i), gtsam.BetweenFactorPose3) for i in range(kept.size()))
    if not motion and not any(c.keys[1] >= 0 for c in chains):
        return "no motion model and no calibrated camera: the sequential solve is the optimum"
    return ""


def solve_joint(
    bg: BodyGraph,
    placed: list[Chain],
    body_problem: Callable[[gtsam.NonlinearFactorGraph, list[Chain]], Any],
    jm: JointMap,
    info: dict[str, Any],
) -> JointResult | None:
    """The joint solve (see the module docstring) from the body graph's solution ``bg.values``
    (its ``placed`` chains; ``body_problem(kept, chains)`` their problem) and the map's ``jm``;
    the bodies' variables written back into ``bg.values``. None (``info["joint"]`` says why)
    where it would change nothing."""
    t0 = time.perf_counter()
    kept = bg.kept()
    chains = joint_chains([c for c in placed if not c.on_map], jm)
    why = why_not(bg, kept, chains)
    if why:
        info["joint"] = {"ran": False, "why": why}
        return None
    values = gtsam.Values(jm.values)
    body_keys = {int(k) for c in chains for k in c.keys[2:] if k >= 0}
    body_keys |= {int(k) for i in range(kept.size()) for k in kept.at(i).keys()}
    for k in sorted(body_keys - set(values.keys())):
        values.insert(k, bg.values.atPose3(k))
    prob = JointProblem([jm.problem, body_problem(kept, chains)])
    cost = prob.cost(values)
    out: dict[str, Any] = {"ran": True, "cost_before": cost, "iterations": 0}
    keys = [int(k) for k in values.keys()]
    lm = cast(Any, levenberg_marquardt)  # it needs only cost() and linearize()
    # No mirror check after it (reprojection._turn_mirrored_tags, run by the map refinement at
    # this start): it weighs each tag's two planar poses, >= MIRROR_MIN_DEG apart, against the
    # views that see it, with those views held; this descent from the refinement's minimum
    # moves a view of a map tag only as far as the map's corners give way (the simulated joint
    # scene, the rig 55 mm off in the frames without the wall: T_rig_tag of every detection
    # within 0.4 deg and 4 mm), and the check at its solution turns nothing
    # (tests/test_graph_joint.py::test_the_mirror_check_need_not_run_again_after_the_joint_solve).
    solved, out["cost_after"], out["converged"], _ = lm(
        prob, values, cost, keys, bg.cfg.backend, out, settled_lambda=JOINT_SETTLED_LAMBDA
    )
    for k in body_keys:
        bg.values.update(k, solved.atPose3(k))
    out |= _map_figures(jm, solved, out["cost_after"])
    result = _result(solved, jm)
    if bg.cfg.backend.covariances:
        _covariances(result, prob, solved, jm)
    before = {f: jm.values.atPose3(X(f)).matrix() for f in result.T_world_rig}
    shift = [np.linalg.norm(T[:3, 3] - before[f][:3, 3]) for f, T in result.T_world_rig.items()]
    out["max_rig_shift_m"] = float(max(shift, default=0.0))
    out["seconds"] = time.perf_counter() - t0
    info["joint"] = out
    log.info(
        "joint solve: %d body observations with the map, cost %.6g -> %.6g, %d iterations, "
        "rig moved up to %.2f mm (%.1f s)",
        len(chains),
        out["cost_before"],
        out["cost_after"],
        out["iterations"],
        1000 * out["max_rig_shift_m"],
        out["seconds"],
    )
    return result


def _map_figures(jm: JointMap, solved: gtsam.Values, cost_after: float) -> dict[str, Any]:
    """The map's figures of the final solution for the report: its problem's cost (the
    pipeline's ``graph_error``) and its corners' RMS (px) at the map refinement's solution and at
    the joint one, and the body graph's share of the joint cost (the rest)."""
    start = gtsam.Values(solved)  # the problem reads the joint's keys (it caches their rows)
    start.update(jm.values)
    rms = [corner_rms_px(jm.problem.corner_cost(v)[1]) for v in (start, solved)]
    map_cost = jm.problem.cost(solved)
    return {
        "map_cost_after": map_cost,
        "body_cost_after": cost_after - map_cost,
        "map_corner_rms_px_before": rms[0],
        "map_corner_rms_px_after": rms[1],
    }


def _covariances(
    result: JointResult, prob: JointProblem, values: gtsam.Values, jm: JointMap
) -> None:
    """The marginals of the joint problem linearised at ``values`` (see :class:`JointResult`);
    none where GTSAM cannot factor it (a warning)."""
    fn = cast(Any, final_marginals)(prob, values)  # it needs only linearize()
    if fn is None:
        return
    for tid in result.T_world_tag:
        if (C := safe_marginal(fn, int(gtsam.symbol("l", tid)), f"tag {tid}")) is not None:
            result.tag_covariance[tid] = C
    frames = sample_frames(sorted(result.T_world_rig))
    for f in frames:
        if (C := safe_marginal(fn, X(f), f"the robot at frame {f}")) is not None:
            result.rig_covariance[f] = C
    for name, k in jm.camera_key.items():
        if (C := safe_marginal(fn, k, f"camera {name}'s extrinsic")) is not None:
            result.camera_covariance[name] = C


def _result(values: gtsam.Values, jm: JointMap) -> JointResult:
    """The map's variables at ``values``: the rig's poses, the tags, the calibrated cameras."""
    rig: dict[int, np.ndarray] = {}
    tags: dict[int, np.ndarray] = {}
    for k in jm.values.keys():
        s = gtsam.Symbol(int(k))
        if chr(s.chr()) == "x":
            rig[int(s.index())] = values.atPose3(int(k)).matrix()
        elif chr(s.chr()) == "l":
            tags[int(s.index())] = values.atPose3(int(k)).matrix()
    cams = {n: values.atPose3(k).matrix() for n, k in jm.camera_key.items() if values.exists(k)}
    return JointResult(rig, tags, cams)
