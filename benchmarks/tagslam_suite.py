#!/usr/bin/env python
"""The TagSLAM regression suite: every shared TagSLAM setup, run as it is, against TagSLAM's result.

    python benchmarks/tagslam_suite.py                        # all 16 setups
    python benchmarks/tagslam_suite.py --setups test_1 test_21 --timeout 120
    python benchmarks/tagslam_suite.py --tables-only

Each setup of ``../shared/data/tagslam_test/`` and ``../shared/data/tagslam_more/`` (their bags
bz2-compressed: tagslam reads them through a decompressed copy in the user's cache) is one
``tagslam optimize SETUP`` process (isam2, the default config), at most ``--timeout`` seconds
(default 300, the limit of issue 16; a run that takes longer is killed and recorded as a
failure). A setup that uses a setting tagslam does not implement stops with a one-line error:
that status and message are recorded, and the setup is run again with ``--allow-unsupported``,
recorded apart (``allow_unsupported``).

Each run that ends with a result is compared with the setup's ``reference.bag`` (TagSLAM's own
result, not ground truth; :mod:`tagslam.io.tagslam_reference`, :mod:`tagslam.eval.agreement`):

- static tags, ``T_map_tag`` composed through their bodies' ``/tf``: median and max position
  difference over the tags without a prior, max rotation difference, the tags tagslam lacks;
  tags with a prior apart (both tools hold them to it);
- cameras: ``T_body_cam`` from ``/tf`` against the extrinsics tagslam used;
- moving bodies (``/tagslam/odom/body_<name>``): the rig's track against tagslam's trajectory,
  every other moving body's against tagslam's ``bodies/<name>.tum`` (coverage, RMS and max);
- frames with a pose in each; corners tagslam used (4 per observation used);
- the reprojection RMS of tagslam's result and of TagSLAM's (its tags, camera extrinsics and rig
  poses from ``reference.bag``) over the same corners: every recorded detection (after the
  setup's filters) of a frame both placed, of a tag both mapped, seen by a camera both have;
- wall time of the process.

Writes ``benchmarks/results/tagslam_suite.json`` and ``.md`` through ``provenance`` (only from a
clean tree, unless ``--scratch DIR`` sends them to DIR).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import logging
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

import provenance

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data"
SETS = ("tagslam_test", "tagslam_more")
DEFAULT_TIMEOUT_S = 300.0
# the end of the one-line error of a setup that needs what tagslam does not implement
# (tagslam.io.tagslam_setup.require_supported)
UNSUPPORTED_MARK = "rerun with --allow-unsupported"
OK, UNSUPPORTED, FAILED, TIMEOUT = "ok", "unsupported", "failed", "timeout"

log = logging.getLogger("benchmarks.tagslam_suite")


def setups(data: Path = DATA, names: list[str] | None = None) -> list[tuple[str, Path]]:
    """``(set, setup folder)`` of every shared setup, in test-number order."""
    found = [
        (s, p)
        for s in SETS
        for p in sorted((data / s).glob("test_*"))
        if (p / "tagslam.yaml").is_file()
    ]
    found.sort(key=lambda sp: int(sp[1].name.split("_")[1]))
    return [sp for sp in found if names is None or sp[1].name in names]


# --- one run -------------------------------------------------------------------------------------


def status_of(returncode: int, message: str, allow_unsupported: bool) -> str:
    """A finished process's status: ``ok``, ``unsupported`` (the setup needs a setting tagslam
    does not implement) or ``failed``."""
    if returncode == 0:
        return OK
    return UNSUPPORTED if UNSUPPORTED_MARK in message and not allow_unsupported else FAILED


def run_tagslam(
    src: Path, out: Path, allow_unsupported: bool, timeout_s: float, sets: tuple[str, ...] = ()
) -> dict[str, Any]:
    """One ``tagslam optimize`` process (``sets``: its ``--set KEY=VALUE``): status, its
    error's last line, wall time."""
    if out.exists():
        shutil.rmtree(out)
    cmd = [sys.executable, "-m", "tagslam", "-q", "optimize", str(src), "--out", str(out)]
    cmd += ["--no-progress", "--no-plots", *(["--allow-unsupported"] if allow_unsupported else [])]
    cmd += [a for kv in sets for a in ("--set", kv)]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        wall = time.perf_counter() - t0
        return {"status": TIMEOUT, "message": f"killed after {timeout_s:g} s", "wall_s": wall}
    wall = time.perf_counter() - t0
    lines = p.stderr.strip().splitlines()
    # the setup's own path would only repeat the row's name
    message = lines[-1].replace(str(src.parent) + "/", "") if p.returncode and lines else ""
    return {
        "status": status_of(p.returncode, message, allow_unsupported),
        "message": message,
        "wall_s": wall,
    }


# --- the comparison ------------------------------------------------------------------------------


def frame_poses(
    frame_stamps: np.ndarray, stamps: np.ndarray, T: np.ndarray
) -> dict[int, np.ndarray]:
    """``frame index -> T`` for the poses whose stamp is a frame's (within 1 ms)."""
    from tagslam.eval.metrics import associate

    i, j = associate(stamps, frame_stamps)
    return {int(f): T[k] for k, f in zip(i, j, strict=True)}


def reference_rig_poses(
    ref: Any, rig: str | None, frame_stamps: np.ndarray
) -> dict[int, np.ndarray]:
    """TagSLAM's ``T_map_rig`` per frame: the rig's track, or a static rig's one pose for all."""
    from tagslam.io.tagslam_reference import frame_in_map

    if rig is None:
        return {}
    if rig in ref.tracks:
        return frame_poses(frame_stamps, *ref.tracks[rig])
    T = frame_in_map(ref, rig)
    return {} if T is None else dict.fromkeys(range(len(frame_stamps)), T)


def camera_names(cameras_yaml: Any) -> list[str]:
    """The cameras a setup's ``cameras.yaml`` lists (with an extrinsic or not)."""
    if not isinstance(cameras_yaml, dict):
        return []
    return sorted(str(k) for k, v in cameras_yaml.items() if isinstance(v, dict))


def compare(src: Path, out: Path, sets: tuple[str, ...] = ()) -> dict[str, Any]:
    """tagslam's result in ``out`` against TagSLAM's ``reference.bag`` beside the setup (the
    setup read with the run's ``--set`` values ``sets``: its frames are the run's)."""
    from tagslam.core.config import load_config
    from tagslam.eval.agreement import (
        Solution,
        camera_agreement,
        shared_reprojection,
        tag_agreement,
        track_agreement,
    )
    from tagslam.io.formats import read_tags_yaml, read_tum
    from tagslam.io.results import calibrated_extrinsics
    from tagslam.io.sources import SourceOptions, open_source
    from tagslam.io.tagslam_reference import (
        read_reference,
        reference_bag,
        reference_cameras,
        reference_tags,
    )
    from tagslam.io.tagslam_settings import CAMERAS_YAML
    from tagslam.io.tagslam_setup import read_tagslam_setup

    bag = reference_bag(src)
    if bag is None:
        return {"error": "no reference.bag"}
    ref = read_reference(bag)
    setup = read_tagslam_setup(src)
    cfg = load_config("default", overrides=["input.allow_unsupported=true", *sets])
    seq, _ = open_source(src, cfg, SourceOptions())
    report = json.loads((out / "report.json").read_text())
    est = read_tags_yaml(out / "tags.yaml")
    stamps, T_est = read_tum(out / "trajectory.tum")
    frame_stamps = np.array([f.stamp for f in seq.frames])

    by_body = reference_tags(ref)
    static = {t: T for t, (b, T) in by_body.items() if b == "map" or b in setup.static_bodies}
    prior = {k["id"] for k in setup.config["tags"]["known"]}
    tags = tag_agreement({t: e.T_world_tag for t, e in est.items()}, static, prior)
    tags["moving"] = len(by_body) - len(static)

    ours_cams = {c.name: c for c in seq.cameras}
    for name, T in calibrated_extrinsics(report).items():  # the run's estimate, not the input's
        if name in ours_cams:
            ours_cams[name] = dataclasses.replace(ours_cams[name], T_robot_cam=T)
    seq_camera = ours_cams.get(seq.camera.name, seq.camera)
    ref_cams = reference_cameras(ref, camera_names(setup.docs[CAMERAS_YAML]))
    cameras = (
        camera_agreement(
            {n: c.T_robot_cam for n, c in ours_cams.items()},
            {n: T for n, (_, T) in ref_cams.items()},
        )
        if ref_cams
        else None
    )

    bodies: dict[str, Any] = {}
    sync = max(setup.sync_tolerance_s, 1e-3)  # s: stamps this close are one frame
    for name, (t_ref, T_ref) in ref.tracks.items():
        body_tum = out / "bodies" / f"{name}.tum"
        if name == setup.rig_body:
            bodies[name] = {"estimated": True, **track_agreement(stamps, T_est, t_ref, T_ref, sync)}
        elif body_tum.is_file():  # a moving body of the body graph (backends/graph_bodies.py)
            b_stamps, b_T = read_tum(body_tum)
            bodies[name] = {
                "estimated": True,
                **track_agreement(b_stamps, b_T, t_ref, T_ref, sync),
            }
        else:
            bodies[name] = {"estimated": False, "reference_poses": len(t_ref)}

    ours = Solution(
        frame_poses(frame_stamps, stamps, T_est),
        {t: (e.T_world_tag, e.size) for t, e in est.items()},
        {**ours_cams, "": seq_camera},
    )
    theirs_cams = {
        n: dataclasses.replace(c, T_robot_cam=ref_cams[n][1])
        for n, c in ours_cams.items()
        if n in ref_cams
    }
    if seq.camera.name in theirs_cams:
        theirs_cams[""] = theirs_cams[seq.camera.name]
    theirs = Solution(
        reference_rig_poses(ref, setup.rig_body, frame_stamps),
        {t: (T, est[t].size) for t, T in static.items() if t in est},
        theirs_cams,
    )
    ours, theirs = _with_body_tags(ours, theirs, out, ref, setup, frame_stamps, report)
    dets = [d for f in sorted(seq.detections or {}) for d in (seq.detections or {})[f]]
    every_frame = shared_reprojection(dets, {"tagslam": ours, "reference": theirs})
    dets = last_graph(dets, setup.config, theirs.T_world_robot)
    c = report["counts"]
    moving = (report.get("polish") or {}).get("bodies") or {}
    return {
        "tags": tags,
        "cameras": cameras,
        "bodies": bodies,
        "frames": {
            "frames": c["frames"],
            "tagslam": c["frames_with_pose"],
            "reference": len(theirs.T_world_robot),
        },
        # the map graph's observations and the body graph's (moving bodies' tags)
        "corners_used": 4 * (c["observations_used"] + int(moving.get("observations", 0))),
        "reprojection": shared_reprojection(dets, {"tagslam": ours, "reference": theirs}),
        # the same over the corners tagslam's final solves used (its gate's rejections out)
        "reprojection_kept": shared_reprojection(
            kept_detections(dets, out), {"tagslam": ours, "reference": theirs}
        ),
        "report_reprojection_rms_px": report["reprojection"]["rms_px"],
        # with amnesia, the reprojection above is over the last graph's frame only
        "reprojection_every_frame": every_frame,
    }


def last_graph(dets: list[Any], config: dict[str, Any], T_ref: dict[int, Any]) -> list[Any]:
    """The detections both results can be compared on. With ``amnesia`` TagSLAM restarts every
    frame from the priors and its result (``reference.bag``'s ``/tf``) holds the tags of its last
    graph, the last frame's: an earlier frame projected through them measures neither tool's
    solve of that frame, so only the last frame with a reference pose is compared (test_18:
    frame 1084, test_15 likewise; tests/test_tagslam_suite.py). Without amnesia, every detection."""
    if not (config.get("bodies") or {}).get("amnesia") or not T_ref:
        return dets
    last = max(T_ref)
    return [d for d in dets if d.frame == last]


def kept_detections(dets: list[Any], out: Path) -> list[Any]:
    """The detections of ``dets`` whose corners tagslam's final solves used: ``used`` 1 in the
    result's ``factor_errors.csv`` (frame, camera, tag); none where the file says nothing."""
    path = out / "factor_errors.csv"
    if not path.is_file():
        return []
    with path.open(newline="") as fh:
        used = {
            (int(r["frame"]), r["camera"], int(r["tag"]))
            for r in csv.DictReader(fh)
            if r.get("used") == "1"
        }
    return [d for d in dets if (d.frame, d.camera, d.tag_id) in used]


def _with_body_tags(
    ours: Any, theirs: Any, out: Path, ref: Any, setup: Any, frame_stamps: np.ndarray, report: dict
) -> tuple[Any, Any]:
    """Both solutions with the tags of moving bodies per frame: tagslam's from
    ``bodies/<name>.tum`` and report.json's ``moving_bodies``, TagSLAM's from its body track and
    its ``/tf`` of each tag on the body."""
    from tagslam.core.geometry import T_from_pos_quat
    from tagslam.io.formats import read_tum

    tags_cfg = setup.config["tags"]
    sizes, default = tags_cfg.get("sizes", {}), tags_cfg.get("size")
    mine: dict[tuple[int, int], tuple[np.ndarray, float]] = {}
    their: dict[tuple[int, int], tuple[np.ndarray, float]] = {}
    for name, entry in (report.get("moving_bodies") or {}).items():
        tum = out / "bodies" / f"{name}.tum"
        if not tum.is_file():
            continue
        poses = frame_poses(frame_stamps, *read_tum(tum))
        ref_poses = frame_poses(frame_stamps, *ref.tracks[name]) if name in ref.tracks else {}
        on_body = {
            int(child[4:]): T
            for child, (parent, T) in ref.transforms.items()
            if parent == name and child.startswith("tag_") and child[4:].isdigit()
        }
        for tid_s, t in entry["tags"].items():
            tid = int(tid_s)
            size = float(sizes.get(tid, default or 0.0))
            T_bt = T_from_pos_quat(np.array(t["position"]), np.array(t["orientation"]))
            for f, T_wb in poses.items():
                mine[(f, tid)] = (T_wb @ T_bt, size)
            if tid in on_body:
                for f, T_wb in ref_poses.items():
                    their[(f, tid)] = (T_wb @ on_body[tid], size)
    return (
        dataclasses.replace(ours, frame_tags=mine),
        dataclasses.replace(theirs, frame_tags=their),
    )


SYNC = "input.tagslam_sync=true"
PAIRING = "input.tagslam_odometry_pairing=true"
MODE_TEXT = {
    "allow_unsupported": "--allow-unsupported",
    "tagslam_sync": "TagSLAM's frames",
    "tagslam_pairing": "TagSLAM's odometry pairing",
}


def run_setup(
    name: str, src: Path, work: Path, timeout_s: float, sets: tuple[str, ...] = ()
) -> list[dict[str, Any]]:
    """The runs of one setup: as it is, and when that stops for a setting tagslam does not
    implement, again with ``--allow-unsupported``; where TagSLAM's synchroniser drops frames
    (:func:`sync_drops_frames`), again on TagSLAM's frames alone; where the rig has an odometry
    topic, again with its messages paired with the frames as TagSLAM's sync pairs them
    (:func:`has_odometry_topic`); each compared with TagSLAM's where it ended with a result."""
    runs = [_run(name, src, work / name, "default", False, timeout_s, sets)]
    if runs[-1]["status"] == UNSUPPORTED:
        out = work / (name + "-allow-unsupported")
        runs.append(_run(name, src, out, "allow_unsupported", True, timeout_s, sets))
    last = work / (name + ("-allow-unsupported" if len(runs) > 1 else ""))
    if runs[-1]["status"] == OK and sync_drops_frames(src, last, sets):
        out = work / (name + "-tagslam-sync")  # the same input as TagSLAM's
        allow = len(runs) > 1
        runs.append(_run(name, src, out, "tagslam_sync", allow, timeout_s, (*sets, SYNC)))
    if runs[0]["status"] in (OK, UNSUPPORTED) and has_odometry_topic(src):
        out = work / (name + "-tagslam-pairing")  # the odometry TagSLAM's frames were given
        allow = runs[0]["status"] == UNSUPPORTED
        runs.append(_run(name, src, out, "tagslam_pairing", allow, timeout_s, (*sets, PAIRING)))
    return runs


def has_odometry_topic(src: Path) -> bool:
    """Whether the setup's rig has an odometry topic (``odom_topic``; not fake odometry), whose
    messages TagSLAM pairs one per frame (``input.tagslam_odometry_pairing``)."""
    from tagslam.io.tagslam_setup import read_tagslam_setup

    return bool(read_tagslam_setup(src, allow_unsupported=True).odometry_topic)


def _run(
    name: str,
    src: Path,
    out: Path,
    mode: str,
    allow: bool,
    timeout_s: float,
    sets: tuple[str, ...],
) -> dict[str, Any]:
    """One run of ``mode`` (:data:`MODE_TEXT`; ``allow``: with ``--allow-unsupported``) and,
    where it ended with a result, its comparison with TagSLAM's."""
    r: dict[str, Any] = {"mode": mode} | run_tagslam(src, out, allow, timeout_s, sets)
    if r["status"] == OK:
        try:
            r["comparison"] = compare(src, out, sets)
        except Exception as exc:  # a comparison that fails is a row, not the end of the suite
            log.exception("%s: comparison failed", name)
            r["comparison"] = {"error": f"{type(exc).__name__}: {exc}"}
    log.info("%s %s: %s %.1f s %s", name, mode, r["status"], r["wall_s"], r["message"])
    return r


def sync_drops_frames(src: Path, out: Path, sets: tuple[str, ...] = ()) -> bool:
    """Whether TagSLAM's exact-time synchroniser (``input.tagslam_sync``) leaves out frames of
    the run in ``out`` (its report's frame count; test_2: 333 of 1,111;
    tests/test_tagslam_suite.py)."""
    from tagslam.core.config import load_config
    from tagslam.io.sources import SourceOptions, open_source

    frames = json.loads((out / "report.json").read_text())["counts"]["frames"]
    cfg = load_config("default", overrides=["input.allow_unsupported=true", *sets, SYNC])
    return len(open_source(src, cfg, SourceOptions())[0].frames) < int(frames)


# --- the report ----------------------------------------------------------------------------------


def fmt(v: Any, scale: float = 1.0, digits: int = 2) -> str:
    """A number for a table ("-" for none)."""
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    if isinstance(v, bool) or not isinstance(v, float | int):
        return str(v)
    return str(v) if isinstance(v, int) and scale == 1.0 else f"{v * scale:.{digits}f}"


def _missing(tags: dict[str, Any]) -> str:
    miss = tags.get("missing") or []
    if not miss:
        return "0"
    shown = ", ".join(map(str, miss[:6])) + (", ..." if len(miss) > 6 else "")
    return f"{len(miss)} ({shown})"


def _track(bodies: dict[str, Any]) -> str:
    cells = []
    for name, b in sorted(bodies.items(), key=lambda nb: (not nb[1].get("estimated"), nb[0])):
        if not b.get("estimated"):
            cells.append(f"{name}: not estimated")
        else:
            cells.append(
                f"{name}: {fmt(b.get('rms_m'), 100)} / {fmt(b.get('max_m'), 100)} "
                f"({fmt(b.get('coverage'), 100, 0)}%)"
            )
    return "; ".join(cells) or "-"


def summary(run: dict[str, Any]) -> dict[str, str]:
    """The cells of one run's row (``-`` where the run made no result to compare)."""
    cmp = run.get("comparison") or {}
    tags, rep = cmp.get("tags") or {}, cmp.get("reprojection") or {}
    cams, frames = cmp.get("cameras") or {}, cmp.get("frames") or {}
    ok = bool(tags)
    return {
        "tags": f"{tags.get('free', 0)} + {tags.get('prior', 0)} prior / {tags.get('reference')}"
        if ok
        else "-",
        "median_max": f"{fmt(tags.get('median_m'), 100)} / {fmt(tags.get('max_m'), 100)}"
        if ok
        else "-",
        "rot": fmt(tags.get("rot_max_deg")) if ok else "-",
        "missing": _missing(tags) if ok else "-",
        "prior": fmt(tags.get("prior_max_m"), 100) if ok else "-",
        "cameras": (
            f"{fmt(cams.get('max_m'), 100)} / {fmt(cams.get('max_deg'))}"
            + (f", {len(cams['missing'])} missing" if cams.get("missing") else "")
            if cams
            else "-"
        ),
        "track": _track(cmp.get("bodies") or {}) if ok else "-",
        "frames": f"{frames.get('tagslam')} / {frames.get('reference')} of {frames.get('frames')}"
        if frames
        else "-",
        "corners": f"{fmt(cmp.get('corners_used'))} / {fmt(rep.get('corners'))}" if ok else "-",
        "reproj": (
            f"{fmt((rep.get('tagslam') or {}).get('rms_px'), digits=3)} / "
            f"{fmt((rep.get('reference') or {}).get('rms_px'), digits=3)}"
            if ok
            else "-"
        ),
        "reproj_kept": _rms_pair(cmp.get("reprojection_kept"), interval=True) if ok else "-",
        "reproj_median": (
            f"{fmt((rep.get('tagslam') or {}).get('median_px'), digits=3)} / "
            f"{fmt((rep.get('reference') or {}).get('median_px'), digits=3)}"
            if ok
            else "-"
        ),
        "wall": fmt(run.get("wall_s"), digits=1),
    }


def _rms_pair(rep: dict[str, Any] | None, interval: bool = False) -> str:
    """``tagslam / TagSLAM`` RMS (px) of a shared reprojection, ``-`` where there is none;
    ``interval``: with the 95 % interval of their difference over the detections resampled."""
    if not rep or not rep.get("corners"):
        return "-"
    out = (
        f"{fmt((rep.get('tagslam') or {}).get('rms_px'), digits=3)} / "
        f"{fmt((rep.get('reference') or {}).get('rms_px'), digits=3)}"
    )
    ci = rep.get("difference_interval_px")
    return f"{out} ({ci[0]:+.3f} to {ci[1]:+.3f})" if interval and ci else out


def status_text(run: dict[str, Any]) -> str:
    s = run["status"]
    if s == OK and "error" in (run.get("comparison") or {}):
        return "ok (comparison failed)"
    return s


def _sets_text(data: dict[str, Any]) -> str:
    """The runs' ``--set`` values, as the tables' header names them (none: empty)."""
    sets = data.get("sets") or []
    return "".join(f" `--set {kv}`" for kv in sets)


def markdown(data: dict[str, Any]) -> str:
    """tagslam_suite.md from tagslam_suite.json."""
    lines = [
        "# TagSLAM regression suite",
        "",
        f"{provenance.machine_line(data)}. Every shared TagSLAM setup, one `tagslam optimize "
        f"SETUP` process each (isam2, default config{_sets_text(data)}, at most "
        f"{data['timeout_s']:g} s), against "
        "TagSLAM's own result (`reference.bag`, not ground truth). A setup that needs a setting "
        "tagslam does not implement stops (`unsupported`) and is run again with "
        "`--allow-unsupported` (rows marked so). Where TagSLAM's exact-time synchroniser "
        "leaves out frames tagslam uses (a frame without a message of every tag topic), the "
        "setup runs again on TagSLAM's frames alone (`--set input.tagslam_sync=true`, rows "
        "\"TagSLAM's frames\"): the same input as TagSLAM's. Where the rig has an odometry "
        "topic, tagslam interpolates it at each frame's stamp, TagSLAM's sync hands each frame "
        "one message and takes its pose at the frame's stamp: the setup runs again with the "
        "odometry paired as TagSLAM pairs it (`--set input.tagslam_odometry_pairing=true`, rows "
        '"TagSLAM\'s odometry pairing"; docs/real-data.md, test_22, says which is nearer the '
        "data).",
        "",
        "Tags: static tags compared (without prior + with prior / TagSLAM's static tags); "
        "median / max position difference (cm) and max rotation (deg) over the tags without a "
        "prior; the largest difference of a tag with a prior (cm); TagSLAM's static tags "
        "tagslam lacks. Cameras: largest `T_body_cam` difference (cm / deg). Tracks: each "
        "moving body's RMS / max position difference (cm) and coverage. Frames with a pose: "
        "tagslam / TagSLAM of all. Corners: used by tagslam / compared. Reprojection RMS (px) "
        "and median of tagslam / of TagSLAM over the same compared corners (TagSLAM's rig poses "
        "are its `/tagslam/odom` track as recorded); the RMS again over the compared corners "
        "tagslam's final solves used (`factor_errors.csv` `used`: what its gate rejected left "
        "out of both), with the 95 % interval of tagslam's less TagSLAM's over those "
        "detections resampled (paired, seeded). With `amnesia` (test_15, test_18) TagSLAM's "
        "result holds its last graph's tags, so both are compared on that graph's frame; "
        "every frame's figures follow the table.",
        "",
        "| setup | run | status | tags | median / max (cm) | rot (deg) | missing | prior max (cm) "
        "| cameras (cm / deg) | tracks RMS / max (cm) | frames with a pose | corners "
        "| reproj. RMS tagslam / TagSLAM (px) | over tagslam's kept corners (px) "
        "| reproj. median tagslam / TagSLAM (px) | wall (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    messages, amnesia = [], []
    for row in data["rows"]:
        for run in row["runs"]:
            c = summary(run)
            comp = run.get("comparison") or {}
            every = comp.get("reprojection_every_frame")
            if every and every.get("corners") != (comp.get("reprojection") or {}).get("corners"):
                amnesia.append(f"- {row['setup']}: {_rms_pair(every)} px over {every['corners']}")
            mode = MODE_TEXT.get(run["mode"], "as is")
            lines.append(
                f"| {row['setup']} | {mode} | {status_text(run)} | {c['tags']} "
                f"| {c['median_max']} | {c['rot']} | {c['missing']} | {c['prior']} "
                f"| {c['cameras']} | {c['track']} | {c['frames']} | {c['corners']} "
                f"| {c['reproj']} | {c['reproj_kept']} | {c['reproj_median']} | {c['wall']} |"
            )
            err = (run.get("comparison") or {}).get("error")
            if run.get("message") or err:
                messages.append(f"- {row['setup']} ({mode}): {run.get('message') or err}")
    if amnesia:
        head = "Reprojection RMS tagslam / TagSLAM over every frame's corners:"
        lines += ["", head, "", *amnesia]
    if messages:
        lines += ["", "Messages of the runs that stopped:", "", *messages]
    if data.get("skipped"):
        lines += ["", "Skipped: " + "; ".join(data["skipped"])]
    return "\n".join(lines) + "\n" + provenance.markdown_footer(data)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--setups", nargs="+", help="only these setups (e.g. test_1 test_21)")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="s per run")
    p.add_argument("--work", default=str(ROOT / "benchmarks" / "data" / "tagslam_suite"))
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="passed to every run (e.g. input.tagslam_sync=true); the tables name them",
    )
    provenance.add_arguments(p)
    args = p.parse_args(argv)
    if args.tables_only:
        return provenance.tables_only(args.scratch, "tagslam_suite", markdown)
    bench_run = provenance.start(__file__, argv, args.scratch)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("tagslam").setLevel(logging.ERROR)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    found = setups(DATA, args.setups)
    skipped = [f"{s}: {DATA / s} is absent" for s in SETS if not (DATA / s).is_dir()]
    sets = tuple(args.set)
    rows = [
        {"setup": src.name, "set": s, "runs": run_setup(src.name, src, work, args.timeout, sets)}
        for s, src in found
    ]
    data = {"timeout_s": args.timeout, "rows": rows, "skipped": skipped, "sets": list(sets)}
    _, md = provenance.write(bench_run, "tagslam_suite", data, markdown)
    print(md, end="")
    return 0 if rows else 1


if __name__ == "__main__":
    sys.exit(main())
