#!/usr/bin/env python
"""Bodies and calibration against simulated truth: an unknown extrinsic, a tracked object, a
wall with taped distances.

    python benchmarks/bodies.py --scratch DIR                  # seeds 0-4, every scenario
    python benchmarks/bodies.py --scenarios object --seeds 0 1 --scratch DIR

Per seed (every generator seeded):

* ``rig``: the two-camera rig of tagslam/sim/rig.py (120 frames, 0.5 px corner noise), cam1's
  extrinsic unknown (given as identity), isam2: cam1's error (mm, deg), its largest marginal
  sigmas and its NEES (6 if consistent). Target: within 2 mm and 0.1 deg.
* ``object``: the tagged block of tagslam/sim/bodies.py turning in front of two static cameras
  (120 frames, 0.5 px), solved by the body graph twice: every extrinsic known, then cam1's
  calibrated from a rough guess (2 deg / 3 cm per axis off, prior 1 rad / 1 m). The block's ATE
  (RMS position error, no alignment: the world is the static rig's) of each and of its online
  track (``bodies.online``: each frame's pose as known right after that frame), their ratio
  (target at most 1.5), cam1's error, marginal and NEES, the block's mean pose NEES.
* ``odometry``: the block with odometry of seeded noise (2 mrad / 1 mm a frame, 120 frames,
  0.5 px), every 4th frame seen only by a third camera 4.5 m away (16 px tags), frames 50-59
  and 114-119 seen by none, the extrinsics known, solved without and with the odometry, with
  and without amnesia (and of TagSLAM's adaptive noise, 1-10 mm and 2-20 mrad a step, without
  it): the block's ATE over the frames with a pose, that of the far frames and of the unseen
  ones, and the frames with a pose; also those of its online track (``bodies.online``,
  tagslam/backends/bodies_online.py: each frame's pose as known right after that frame; under
  amnesia each frame from the priors alone, as the final frame-by-frame solve).
* ``joint``: a moving rig (planar odometry of 1 cm / 5 mrad a step) past a wall of tags, the
  wall out of sight in 40 of 100 frames, carrying a block with its own odometry (2 mrad / 1 mm
  a step) 1 m in front of its camera (tagslam/sim/joint.py), the map by isam2 and its corner
  refinement, the block by the body graph after it (sequential, the rig held) and with
  ``bodies.joint``; with the block's odometry and with TagSLAM's fake odometry instead: the
  rig's RMS position error over every frame and the blind ones, the block's ATE and the wall
  tags' RMS and largest error (mm), the rig's pose NEES under its marginals (the map
  refinement's, or the joint solve's); and with a second camera on the rig (cam1, seeing the
  wall and the block, its extrinsic calibrated from identity, the block's odometry): those and
  cam1's error, marginal sigmas and NEES; and the block's online track (``bodies.online``, on
  the map backend's online rig poses) with the rig's online error.
* ``wall``: 16 tags on a 7.5 m wall (tagslam/sim/wall.py, 150 frames, 0.5 px) walked along
  by one camera, isam2, without measurements, with four taped corner distances (TagSLAM's
  ``distance_measurements``, 2 mm) and with the tapes plus TagSLAM's ``plane_measurements`` of
  the wall (1 mm): the tag corners' RMS / max error after a rigid fit and the wall's length
  error (mm), the tags' mean NEES in the map's gauge (the anchor tag's frame), with the tags
  printed at their declared size and 1 % small.

Writes ``bodies.json`` and ``bodies.md`` through ``provenance`` (``benchmarks/results/`` only
from a clean tree; ``--scratch DIR`` for a scratch run).
"""

from __future__ import annotations

import argparse
import logging
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import provenance

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tagslam.sim.bodies import run_object, run_object_odometry  # noqa: E402
from tagslam.sim.joint import run_joint  # noqa: E402
from tagslam.sim.rig import run_rig  # noqa: E402
from tagslam.sim.wall import run_wall  # noqa: E402

SCENARIOS = ("rig", "object", "odometry", "joint", "wall")
SIZE_SCALES = (1.0, 0.99)


def job(scenario: str, seed: int) -> list[dict[str, Any]]:
    """One seed of one scenario: its rows."""
    if scenario == "rig":
        return [{"scenario": "rig", "seed": seed, **run_rig(seed)}]
    if scenario == "object":
        return [{"scenario": "object", "seed": seed, **run_object(seed)}]
    if scenario == "odometry":
        return [{"scenario": "odometry", "seed": seed, **run_object_odometry(seed)}]
    if scenario == "joint":
        return [{"scenario": "joint", "seed": seed, **run_joint(seed)}]
    return [
        {"scenario": "wall", "seed": seed, "size_scale": s, **run_wall(seed, size_scale=s)}
        for s in SIZE_SCALES
    ]


def _mean(rows: list[dict[str, Any]], key: str, fmt: str = ".2f") -> str:
    """``mean (v0 / v1 / ...)`` of ``key`` (a dotted path into nested dicts)."""

    def get(r: dict[str, Any]) -> float:
        for k in key.split("."):
            r = r[k]
        return float(r)  # type: ignore[arg-type]

    v = [get(r) for r in rows]
    if v and all(math.isnan(x) for x in v):  # e.g. the unseen frames of a solve without odometry
        return "no pose"
    per = " / ".join(f"{x:{fmt}}" for x in v)
    return f"{statistics.mean(v):{fmt}} ({per})" if v else "-"


def markdown(data: dict[str, Any]) -> str:
    """bodies.md from bodies.json: per quantity the mean over seeds, then each seed's."""
    rows = data["rows"]
    lines = [
        "# Bodies and calibration against simulated truth (`benchmarks/bodies.py`)",
        "",
        f"Seeds {', '.join(map(str, data['seeds']))}; 0.5 px corner noise; "
        f"{data['elapsed_s'] / 60:.1f} min. Each cell: the mean over seeds (each seed's). "
        "NEES: 6 if the marginals are honest.",
    ]
    rig = [r for r in rows if r["scenario"] == "rig"]
    if rig:
        lines += ["", "## An unknown extrinsic (rig, cam1 given as identity, isam2)", ""]
        lines += ["| quantity | value |", "|---|---|"]
        for label, key, fmt in (
            ("error, mm (target < 2)", "trans_mm", ".2f"),
            ("error, deg (target < 0.1)", "rot_deg", ".3f"),
            ("marginal sigma, mm (largest axis)", "sigma_trans_mm", ".2f"),
            ("marginal sigma, deg (largest axis)", "sigma_rot_deg", ".3f"),
            ("NEES", "nees", ".1f"),
            ("backend, s", "seconds", ".1f"),
        ):
            lines.append(f"| {label} | {_mean(rig, key, fmt)} |")
    obj = [r for r in rows if r["scenario"] == "object"]
    if obj:
        lines += ["", "## A tracked object, static cameras (body graph)", ""]
        lines += ["| quantity | value |", "|---|---|"]
        for label, key, fmt in (
            ("ATE, every extrinsic known, mm", "known_ate_mm", ".2f"),
            ("online ATE (bodies.online), every extrinsic known, mm", "known_online_ate_mm", ".2f"),
            ("ATE, cam1 calibrated, mm", "calibrated_ate_mm", ".2f"),
            ("online ATE, cam1 calibrated, mm", "calibrated_online_ate_mm", ".2f"),
            ("ATE ratio (target <= 1.5)", "ate_ratio", ".2f"),
            ("block pose NEES, known", "known_pose_nees", ".1f"),
            ("block pose NEES, cam1 calibrated", "calibrated_pose_nees", ".1f"),
            ("cam1 error, mm", "cam1_trans_mm", ".2f"),
            ("cam1 error, deg", "cam1_rot_deg", ".3f"),
            ("cam1 marginal sigma, mm", "cam1_sigma_trans_mm", ".2f"),
            ("cam1 marginal sigma, deg", "cam1_sigma_rot_deg", ".3f"),
            ("cam1 NEES", "cam1_nees", ".1f"),
            ("body graph, calibrated, s", "calibrated_seconds", ".1f"),
        ):
            if key in obj[0]:  # the online rows: results written before bodies.online lack them
                lines.append(f"| {label} | {_mean(obj, key, fmt)} |")
    lines += _odometry_lines([r for r in rows if r["scenario"] == "odometry"])
    lines += _joint_lines([r for r in rows if r["scenario"] == "joint"])
    wall = [r for r in rows if r["scenario"] == "wall"]
    if wall:
        lines += ["", "## A wall with taped distances (isam2; map error after a rigid fit)", ""]
        lines += ["| tags printed | measurements | RMS, mm | max, mm | length, mm | tag NEES |"]
        lines += ["|---|---|---|---|---|---|"]
        for s in sorted({r["size_scale"] for r in wall}, reverse=True):
            rs = [r for r in wall if r["size_scale"] == s]
            for m, label in (("none", "none"), ("tapes", "4 tapes"), ("tapes_plane", "+ plane")):
                keys = ("rms_mm", "max_mm", "length_mm", "tag_nees")
                cells = [_mean(rs, f"{m}.{k}", ".1f") for k in keys]
                lines.append(f"| {s:.2f} x | {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\n" + provenance.markdown_footer(data)


def _odometry_lines(rows: list[dict[str, Any]]) -> list[str]:
    """The block with odometry: ATE of all frames and of the far ones, without -> with."""
    if not rows:
        return []
    lines = ["", "## The tracked object with its own odometry (body graph)", ""]
    lines += ["| solve | ATE, mm | far frames, mm | unseen frames, mm | frames with a pose |"]
    lines += ["|---|---|---|---|---|"]
    for key, label in (
        ("none", "no odometry"),
        ("odometry", "odometry"),
        ("odometry_adaptive", "odometry, TagSLAM's adaptive noise"),
        ("amnesia_none", "amnesia, no odometry"),
        ("amnesia_odometry", "amnesia, odometry"),
    ):
        cells = [_mean(rows, f"{key}_{k}", ".2f") for k in ("ate_mm", "far_mm", "unseen_mm")]
        cells.append(_mean(rows, f"{key}_frames", ".0f"))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
        if f"{key}_online_ate_mm" in rows[0]:  # bodies.online: its track as the run knew it
            keys = ("ate_mm", "far_mm", "unseen_mm")
            cells = [_mean(rows, f"{key}_online_{k}", ".2f") for k in keys]
            cells.append(_mean(rows, f"{key}_online_frames", ".0f"))
            lines.append(f"| {label}, online | " + " | ".join(cells) + " |")
    return lines


def _joint_lines(rows: list[dict[str, Any]]) -> list[str]:
    """The moving rig with the block: sequential against joint, per motion model."""
    if not rows:
        return []
    lines = ["", "## A moving rig carrying a block with odometry (sequential vs bodies.joint)", ""]
    lines += ["| block's motion model | solve | rig, mm | rig, wall unseen, mm | block, mm |"]
    lines[-1] += " wall tags, mm | wall tags max, mm | rig NEES | body graph, s |"
    lines += ["|---|---|---|---|---|---|---|---|---|"]
    models = [("odometry", "its odometry"), ("fake", "TagSLAM's fake odometry")]
    models.append(("calibrated", "its odometry, cam1 calibrated"))
    for model, label in models:
        for solve in ("sequential", "joint"):
            keys = ["rig_mm", "rig_blind_mm", "block_mm", "tags_mm", "tags_max_mm", "rig_nees"]
            keys.append("seconds")
            cells = [_mean(rows, f"{model}_{solve}_{k}", ".1f") for k in keys]
            lines.append(f"| {label} | {solve} | " + " | ".join(cells) + " |")
        if f"{model}_online_block_mm" in rows[0]:  # bodies.online, on the map's online rig
            keys = ["rig_mm", "rig_blind_mm", "block_mm"]
            cells = [_mean(rows, f"{model}_online_{k}", ".1f") for k in keys] + ["-"] * 4
            lines.append(f"| {label} | online | " + " | ".join(cells) + " |")
    lines += ["", "cam1 calibrated (given as identity), seeing the wall and the block:", ""]
    lines += ["| solve | error, mm | error, deg | sigma, mm | sigma, deg | NEES |"]
    lines += ["|---|---|---|---|---|---|"]
    for solve in ("sequential", "joint"):
        cols = [("trans_mm", ".2f"), ("rot_deg", ".3f"), ("sigma_trans_mm", ".2f")]
        cols += [("sigma_rot_deg", ".3f"), ("nees", ".1f")]
        cells = [_mean(rows, f"calibrated_{solve}_cam1_{k}", fmt) for k, fmt in cols]
        lines.append(f"| {solve} | " + " | ".join(cells) + " |")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=SCENARIOS)
    ap.add_argument("--seeds", nargs="+", type=int, default=list(range(5)))
    provenance.add_arguments(ap)
    args = ap.parse_args(argv)
    if args.tables_only:
        return provenance.tables_only(args.scratch, "bodies", markdown)
    logging.basicConfig(level=logging.WARNING)
    run = provenance.start(__file__, argv, args.scratch)
    t0 = time.perf_counter()
    rows = [r for sc in args.scenarios for s in args.seeds for r in job(sc, s)]
    data = {
        "scenarios": args.scenarios,
        "seeds": args.seeds,
        "rows": rows,
        "elapsed_s": time.perf_counter() - t0,
    }
    _, md = provenance.write(run, "bodies", data, markdown)
    print(md, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
