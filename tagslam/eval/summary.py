"""Human-readable summaries of ``report.json`` dictionaries: one result, or several side by side."""

from __future__ import annotations

import math
from typing import Any


def _get(d: dict[str, Any], path: str) -> Any:
    node: Any = d
    for k in path.split("."):
        if not isinstance(node, dict) or k not in node:
            return None
        node = node[k]
    return node


def _fmt(v: Any, scale: float = 1.0, digits: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, (int, float)):
        return f"{v * scale:.{digits}f}"
    return str(v)


# (label, report path, scale, digits)
ROWS: list[tuple[str, str, float, int]] = [
    ("frames with a pose", "counts.frames_with_pose", 1, 0),
    ("tags in the map", "counts.tags", 1, 0),
    ("observations used", "counts.observations_used", 1, 0),
    ("reprojection RMS (px)", "reprojection.rms_px", 1, 3),
    ("tag map error RMSE (cm)", "groundtruth.tag_map.position_rmse_m", 100, 2),
    ("tag map error max (cm)", "groundtruth.tag_map.position_max_m", 100, 2),
    ("tag rotation RMSE (deg)", "groundtruth.tag_map.rotation_rmse_deg", 1, 2),
    ("ATE RMSE (cm)", "groundtruth.ate.rmse_m", 100, 2),
    ("RPE over 1 m (cm)", "groundtruth.rpe.per_m.trans_rmse_m", 100, 2),
    ("drift, paper's metric (cm/m)", "groundtruth.drift.cm_per_m", 1, 2),
    ("final error (% of distance)", "groundtruth.final_position.percent_of_distance", 1, 2),
    ("detections from", "timings.detection_source", 1, 0),
    ("detection (ms/frame)", "timings.detection_ms_per_frame", 1, 2),
    ("update median (ms/frame)", "timings.update_ms_median", 1, 3),
    ("update p99 (ms/frame)", "timings.update_ms_p99", 1, 3),
    ("total (s)", "timings.total_s", 1, 2),
]


def format_side_by_side(reports: list[dict[str, Any]], names: list[str] | None = None) -> str:
    """A Markdown table with one column per report."""
    names = names or [str(r.get("backend", "?")) for r in reports]
    width = max(len(r[0]) for r in ROWS)
    lines = [
        "| " + "metric".ljust(width) + " | " + " | ".join(n.rjust(10) for n in names) + " |",
        "|" + "-" * (width + 2) + "|" + "|".join("-" * 12 for _ in names) + "|",
    ]
    for label, path, scale, digits in ROWS:
        raw = [_get(r, path) for r in reports]
        if path.startswith("groundtruth.") and all(v is None for v in raw):
            continue  # no ground truth: no rows of dashes
        vals = [_fmt(v, scale, digits).rjust(10) for v in raw]
        lines.append("| " + label.ljust(width) + " | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def format_summary(report: dict[str, Any]) -> str:
    """One screen about one result."""
    c = report.get("counts", {})
    lines = [
        f"tagslam {report.get('backend')} on '{report.get('sequence')}': "
        f"{c.get('frames_with_pose')}/{c.get('frames')} frames with a pose, {c.get('tags')} tags",
        format_side_by_side([report]),
    ]
    rejected = c.get("rejected") or {}
    if rejected:
        lines.append("rejected: " + ", ".join(f"{k} {v}" for k, v in sorted(rejected.items())))
    weak = report.get("least_constrained_tags") or []
    if weak:
        lines.append(
            "least constrained tags (largest position sigma): "
            + ", ".join(
                f"{w['tag']} ({100 * w['sigma_position_m']:.1f} cm, {w['observations']} obs)"
                for w in weak[:3]
            )
        )
    amb = report.get("ambiguity") or {}
    if amb.get("flagged") or amb.get("switched"):
        lines.append(
            f"planar ambiguity: {amb.get('flagged', 0)} flagged; "
            f"{amb.get('switched', 0)} took the other IPPE "
            f"solution (the one the frame's other sources agree with), "
            f"{amb.get('unresolved', 0)} left out"
        )
    gate = report.get("gate") or {}
    if (
        gate.get("rejected")
        or gate.get("odometry_rejected")
        or gate.get("first_sightings_rejected")
    ):
        lines.append(
            f"chi-square gate: {gate.get('rejected', 0)} of {gate.get('checked', 0)} "
            f"observations rejected, {gate.get('odometry_rejected', 0)} odometry steps (slips), "
            f"{gate.get('first_sightings_rejected', 0)} sightings of new tags, "
            f"{gate.get('frames_inconsistent', 0)} frames left out as inconsistent"
        )
    for t in report.get("suspect_tags") or []:
        what = (
            "one id on two physical tags"
            if t["kind"] == "duplicate_id"
            else f"moved at frame {t['frame']}"
        )
        here, there = (
            ", ".join(f"{x:.2f}" for x in t[k]) for k in ("map_position", "other_position")
        )
        if t["kind"] != "duplicate_id":
            place, fate = "map place", "rejected"
        elif t.get("left_out", True):
            place, fate = "first place", "left out of the map"
        else:  # a tag with a prior is never left out
            place, fate = "first place", "kept in the map by its prior"
        lines.append(
            f"tag {t['tag']}: {what}: {place} ({here}), "
            f"{t['sightings']} sightings at ({there}), {fate}"
        )
    lines += measurement_lines(report.get("measurements") or [])
    lines += moving_body_lines(report)
    duplicated = {
        t["tag"]
        for t in report.get("suspect_tags") or []
        if t["kind"] == "duplicate_id" and t.get("left_out", True)
    }
    unconfirmed = set(c.get("unconfirmed_tags") or [])
    if unconfirmed:
        lines.append(
            "left out (too few agreeing sightings): tags "
            + ", ".join(map(str, sorted(unconfirmed)))
        )
    disconnected = [
        t for t in c.get("left_out_tags") or [] if t not in unconfirmed and t not in duplicated
    ]
    if disconnected:
        lines.append(
            "left out (not connected to the map): tags " + ", ".join(map(str, disconnected))
        )
    return "\n".join(lines)


def moving_body_lines(report: dict[str, Any]) -> list[str]:
    """One line per moving body of the body graph (``report.json`` ``moving_bodies``)."""
    bodies = report.get("moving_bodies") or {}
    n_obs = ((report.get("polish") or {}).get("bodies") or {}).get("observations")
    if not bodies:
        return []
    text = "; ".join(
        f"{name} {b['frames']} frames with a pose, {len(b['tags'])} tags on it"
        for name, b in sorted(bodies.items())
    )
    online = report.get("bodies_online")
    ms = (report.get("timings") or {}).get("bodies_online_update_ms_median") or 0.0
    per = "; ".join(f"{n} {k} frames" for n, k in sorted((online or {}).get("frames", {}).items()))
    where = "bodies/<name>_online.tum"
    online_lines = [f"online: {per}, update median {ms:.1f} ms ({where})"] if online else []
    return [
        f"moving bodies: {text} ({n_obs} observations, bodies/<name>.tum)",
        *online_lines,
        *joint_lines(report),
    ]


def joint_lines(report: dict[str, Any]) -> list[str]:
    """The joint final solve (``polish.bodies.joint``), where it ran: its cost, the map's corner
    RMS before and after it and how far it moved the rig (none where it was skipped)."""
    j = ((report.get("polish") or {}).get("bodies") or {}).get("joint") or {}
    if not j.get("ran"):
        return []
    return [
        f"joint final solve (bodies.joint): cost {j['cost_before']:.6g} -> {j['cost_after']:.6g} "
        f"in {j['iterations']} iterations, the map's corner RMS "
        f"{_fmt(j.get('map_corner_rms_px_before'), digits=3)} -> "
        f"{_fmt(j.get('map_corner_rms_px_after'), digits=3)} px, "
        f"the rig moved up to {1000 * j['max_rig_shift_m']:.1f} mm"
    ]


MEASUREMENT_ROWS_SHOWN = 20  # rows of the measurement table printed; report.json has them all


def measurement_lines(rows: list[dict[str, Any]]) -> list[str]:
    """TagSLAM's measurement diagnostics (``report.json`` ``measurements``) as a Markdown table:
    per measurement its name, the measured and optimised value, their difference (optimised -
    measured) and the factor's error (``0.5 (diff/sigma)^2``, TagSLAM's first column), in m."""
    if not rows:
        return []
    diffs = [abs(r["diff"]) for r in rows if r.get("diff") is not None]
    head = f"measurements: {len(rows)} ({len(diffs)} with their tags in the map)"
    if diffs:
        head += (
            f", |optimised - measured| median {100 * sorted(diffs)[len(diffs) // 2]:.2f} cm, "
            f"max {100 * max(diffs):.2f} cm"
        )
    out = [
        head,
        "| measurement | kind | measured (m) | optimised (m) | diff (m) | error | sigma (m) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows[:MEASUREMENT_ROWS_SHOWN]:
        out.append(
            f"| {r['name']} | {r['kind']} | {_fmt(r['measured'], digits=4)} | "
            f"{_fmt(r['optimised'], digits=4)} | {_fmt(r['diff'], digits=4)} | "
            f"{_fmt(r['error'], digits=3)} | {_fmt(r['sigma'], digits=4)} |"
        )
    if len(rows) > MEASUREMENT_ROWS_SHOWN:
        out.append(f"... and {len(rows) - MEASUREMENT_ROWS_SHOWN} more in report.json")
    return out


LOCALIZE_ROWS: list[tuple[str, str, float, int]] = [
    ("frames with a pose", "counts.frames_with_pose", 1, 0),
    ("frames on map tags", "counts.frames_ok", 1, 0),
    ("frames on odometry only", "counts.frames_odometry_only", 1, 0),
    ("ATE RMSE (cm)", "groundtruth.ate.rmse_m", 100, 2),
    ("drift, paper's metric (cm/m)", "groundtruth.drift.cm_per_m", 1, 2),
    ("final error (% of distance)", "groundtruth.final_position.percent_of_distance", 1, 2),
    ("update median (ms/frame)", "timings.update_ms_median", 1, 3),
    ("update p99 (ms/frame)", "timings.update_ms_p99", 1, 3),
    ("total (s)", "timings.total_s", 1, 2),
]


def format_localize_summary(report: dict[str, Any]) -> str:
    """One screen about one localization result."""
    c = report.get("counts", {})
    lines = [
        f"tagslam localize on '{report.get('sequence')}' "
        f"against {report.get('map_tags')} map tags: "
        f"{c.get('frames_with_pose')}/{c.get('frames')} frames with a pose"
    ]
    for label, path, scale, digits in LOCALIZE_ROWS:
        v = _get(report, path)
        if v is not None or not path.startswith("groundtruth."):
            lines.append(f"  {label}: {_fmt(v, scale, digits)}")
    lost = {
        k: c.get(f"frames_{k}")
        for k in ("inconsistent", "lost", "not_localized")
        if c.get(f"frames_{k}")
    }
    if lost:
        lines.append(
            "frames without map tags to use: "
            + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in lost.items())
        )
    rejected = c.get("rejected") or {}
    if rejected:
        lines.append("rejected: " + ", ".join(f"{k} {v}" for k, v in sorted(rejected.items())))
    new = report.get("tags_not_in_map") or []
    if new:
        added = [t["id"] for t in new if t.get("added")]
        lines.append(
            "tags not in the map: "
            + ", ".join(f"{t['id']} ({t['sightings']} sightings)" for t in new[:10])
            + (f" ... ({len(new)} in all)" if len(new) > 10 else "")
            + (f"; added: {', '.join(map(str, added))}" if added else "")
        )
    return "\n".join(lines)


def format_mcl_summary(report: dict[str, Any]) -> str:
    """A few lines for the terminal."""
    c, t = report["counts"], report["timings"]
    p = c["particles"]
    start = report["initial_pose"]
    lines = [
        f"mcl on {report['sequence']}: {c['frames_with_pose']}/{c['frames']} frames, "
        f"{c['filter_updates']} filter updates, "
        f"particles {p['min']}..{p['max']} (median {p['median']:.0f}), "
        f"{c['resamples']} resamples",
        f"start: {'known (ground truth)' if start['known_start'] else 'given'} "
        f"({start['x']:.2f}, {start['y']:.2f}, {math.degrees(start['yaw']):.1f} deg); "
        f"recoveries: {c['recoveries']}"
        + (
            f" at frames {', '.join(str(r['frame']) for r in report['recoveries'][:10])}"
            if c["recoveries"]
            else ""
        )
        + (f"; NaN/inf ranges: {c['nan_ranges']}" if c["nan_ranges"] else ""),
        f"update: median {t['update_ms_median']:.2f} ms, p99 {t['update_ms_p99']:.2f} ms",
    ]
    g = report.get("groundtruth")
    if g:
        lines.append(
            f"vs ground truth: ATE RMSE {g['ate']['rmse_m'] * 100:.1f} cm, "
            f"max {g['ate']['max_m'] * 100:.1f} cm, "
            f"final error {g['final_position']['error_m'] * 100:.1f} cm"
        )
    return "\n".join(lines)
