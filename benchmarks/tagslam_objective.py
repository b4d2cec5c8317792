#!/usr/bin/env python
"""tagslam's objective at tagslam's solution and at TagSLAM's, a script, not a test.

    python benchmarks/tagslam_objective.py ../shared/data/tagslam_test/test_2
    python benchmarks/tagslam_objective.py ../shared/data/tagslam_test/test_2 \\
        --set input.tagslam_sync=true

Runs ``tagslam optimize`` on a TagSLAM setup in this process (isam2, the default config, the
setup's settings, ``--set`` values) and keeps the graph of its final solve, the corner
refinement (:mod:`tagslam.backends.reprojection`): the corners at the setup's pixel noise and
kernel, the priors, odometry, and each frame's camera poses tied to their extrinsics by the
cameras' wiggle (:mod:`tagslam.backends.wiggle`). It then prints that objective (GTSAM's error,
half the whitened sum of squares), term by term, at

* tagslam's solution;
* TagSLAM's (``reference.bag``: tags, cameras' ``T_body_cam``, the rig's ``/tagslam/odom``
  track), the per-frame camera poses fitted to it and the frames it has no pose for fitted to its
  map, everything else held;
* the refinement's minimum re-solved from TagSLAM's solution;

each with the sum of squares of the corners projected through the rigid extrinsics, as
``tagslam_suite.py`` projects both (px^2). ``docs/real-data.md`` (test_2) quotes it.
"""

from __future__ import annotations

import argparse
import copy
import logging
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gtsam
import numpy as np

import tagslam.backends.isam2 as isam2
import tagslam.backends.reprojection as rp
from tagslam.core.config import Config, load_config
from tagslam.eval.metrics import associate
from tagslam.io.sources import SourceOptions, open_source
from tagslam.io.tagslam_reference import (
    read_reference,
    reference_bag,
    reference_cameras,
    reference_tags,
)
from tagslam.pipeline.optimize import optimize

TIGHT = 1e-9  # m, rad: the sigma that holds a variable while the others are fitted


@dataclass
class Final:
    """The final solve of one run: its graph and start, and tagslam's solution."""

    cfg: Config
    graph: gtsam.NonlinearFactorGraph
    start: gtsam.Values
    observations: list[Any]
    cameras: Any
    camera_keys: dict[int, str]
    small_tags: Any
    solution: gtsam.Values
    frame_stamps: np.ndarray
    camera_names: list[str]


def final_solve(src: Path, sets: list[str]) -> Final:
    """Run tagslam on ``src`` and keep what its corner refinement was given and returned."""
    base = load_config("default", overrides=sets)
    seq, setup_cfg = open_source(src, base, SourceOptions())
    cfg = load_config("default", overrides=sets, extra=setup_cfg)
    got: dict[str, Any] = {}
    inner = isam2.refine_if_corners

    def keep(*args: Any, **kwargs: Any) -> Any:
        got["args"] = args
        got["out"] = inner(*args, **kwargs)
        return got["out"]

    isam2.refine_if_corners = keep
    try:
        optimize(seq, cfg, progress=False, plots=False)
    finally:
        isam2.refine_if_corners = inner
    if got.get("out") is None:
        raise SystemExit(f"{src}: the run had no corner refinement")
    _, graph, start, obs, cameras, camera_keys, small = got["args"]
    return Final(
        cfg,
        graph,
        start,
        list(obs),
        cameras,
        dict(camera_keys),
        small,
        got["out"].values,
        np.array([f.stamp for f in seq.frames]),
        [c.name for c in seq.cameras],
    )


def _problem(run: Final) -> tuple[gtsam.NonlinearFactorGraph, rp.CornerSet]:
    """The kept factors and the corner set, as the refinement builds them."""
    kept, cs, _ = rp.split_graph(run.graph, run.observations, run.cameras, run.camera_keys)
    cs = rp._with_small_tags(cs, run.small_tags, run.start, run.cameras, run.camera_keys)
    return kept, rp._in_front_at_start(cs, run.start, kept)


def reference_values(src: Path, run: Final) -> tuple[gtsam.Values, set[int]]:
    """TagSLAM's solution at tagslam's keys; and the keys it has no value for (tagslam's
    value put there, to be fitted)."""
    ref = read_reference(reference_bag(src) or src / "reference.bag")
    tags = {t: T for t, (_, T) in reference_tags(ref).items()}
    cams = {n: T for n, (_, T) in reference_cameras(ref, run.camera_names).items()}
    poses: dict[int, np.ndarray] = {}
    for stamps, T_track in ref.tracks.values():  # the rig's (the one track of these setups)
        i, j = associate(stamps, run.frame_stamps)
        poses = {int(f): T_track[k] for k, f in zip(i, j, strict=True)}
        break
    out, missing = gtsam.Values(), set[int]()
    for key in run.solution.keys():
        s = gtsam.Symbol(key)
        kind, index = chr(s.chr()), int(s.index())
        T: np.ndarray | None = {"l": tags.get(index), "x": poses.get(index)}.get(kind)
        if key in run.camera_keys:
            T = cams.get(run.camera_keys[key])
        if T is None:
            missing.add(int(key))
            T = run.solution.atPose3(key).matrix()
        out.insert(key, gtsam.Pose3(T))
    return out, missing


def _fit(
    run: Final, values: gtsam.Values, free: set[int]
) -> tuple[rp._Problem, gtsam.Values, list[int]]:
    """The refinement's problem with the wiggle variables, ``values`` with them and the keys
    ``free`` fitted, every other variable held (a tight prior); and the wiggle keys."""
    kept, cs = _problem(run)
    kept = gtsam.NonlinearFactorGraph(kept)
    cs = copy.copy(cs)
    values_e, e_keys = rp._with_wiggle(run.cfg, kept, values, cs)
    b = run.cfg.backend
    prob = rp._Problem(kept, cs, run.cfg.observation.pixel_sigma, b.robust_kernel, b.robust_param)
    held = gtsam.NonlinearFactorGraph(kept)
    tight = gtsam.noiseModel.Isotropic.Sigma(6, TIGHT)
    for key in values.keys():
        if int(key) not in free:
            held.add(gtsam.PriorFactorPose3(key, values.atPose3(key), tight))
    hold = rp._Problem(held, cs, prob.sigma, prob.kernel, prob.k)
    keys = [int(k) for k in values_e.keys()]
    fitted, _, _, _ = rp.levenberg_marquardt(hold, values_e, hold.cost(values_e), keys, b, {})
    return prob, fitted, e_keys


def terms(run: Final, values: gtsam.Values, free: set[int]) -> dict[str, float]:
    """The objective at ``values`` (wiggle and ``free`` fitted), by factor kind, and the
    corners' sum of squares (px^2) and RMS through the rigid extrinsics (``free`` fitted)."""
    prob, fitted, e_keys = _fit(run, values, free)
    out = {"total": prob.cost(fitted), "corners": prob.corner_cost(fitted)[0]}
    for i in range(prob.kept.size()):
        f = prob.kept.at(i)
        kinds = "".join(sorted({chr(gtsam.Symbol(k).chr()) for k in f.keys()}))
        name = f"{type(f).__name__}({kinds})"
        out[name] = out.get(name, 0.0) + float(f.error(fitted))
    _, cs = _problem(run)
    rigid = rp._Problem(gtsam.NonlinearFactorGraph(), cs, 1.0, "none", 1.0)
    r = rigid.corner_cost(rp.without(fitted, e_keys))[1]
    out["rigid_sum_sq_px2"] = float(np.nansum(r**2))
    out["rigid_rms_px"] = float(np.sqrt(np.nanmean(np.sum(r.reshape(-1, 2) ** 2, axis=1))))
    return out


def resolved(run: Final, values: gtsam.Values) -> gtsam.Values:
    """The corner refinement's minimum, from ``values``."""
    kept, cs = _problem(run)
    kept = gtsam.NonlinearFactorGraph(kept)
    values_e, e_keys = rp._with_wiggle(run.cfg, kept, values, cs)
    b = run.cfg.backend
    prob = rp._Problem(kept, cs, run.cfg.observation.pixel_sigma, b.robust_kernel, b.robust_param)
    out, _ = rp._solve(prob, values_e, b, {})
    return rp.without(out, e_keys)


def _line(name: str, t: dict[str, float]) -> str:
    parts = ", ".join(f"{k} {v:.6f}" for k, v in t.items() if k not in ("total",))
    return f"{name}: objective {t['total']:.7f} ({parts})"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("setup", type=Path, help="a TagSLAM setup folder with a reference.bag")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    run = final_solve(args.setup, list(args.set))
    theirs, missing = reference_values(args.setup, run)
    n = len(run.solution.keys())
    print(f"{args.setup}: {n} variables, {len(missing)} without a TagSLAM value (fitted)")
    print(_line("tagslam", terms(run, run.solution, set())))
    print(_line("TagSLAM", terms(run, theirs, missing)))
    print(_line("re-solved from TagSLAM's", terms(run, resolved(run, theirs), set())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
