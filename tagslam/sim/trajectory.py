"""Simulated motion: the robot's path (waypoints joined by arcs, a trapezoidal speed profile)
or a hand-held wander, and its wheel odometry."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tagslam.core.geometry import make_T, rot_z, rpy_to_R, wrap_angle
from tagslam.sim.scenario import OdometrySpec, Scenario


@dataclass(frozen=True)
class Trajectory:
    """``T_world_robot`` (F, 4, 4) at ``stamps`` (F,) s; planar ones also carry (x, y, yaw)."""

    stamps: np.ndarray
    T_world_robot: np.ndarray
    stops: list[tuple[float, float]]
    planar_xy_yaw: np.ndarray | None = None


def _left(d: np.ndarray) -> np.ndarray:
    return np.array([-d[1], d[0]])


def _path_primitives(waypoints: np.ndarray, closed: bool, radius: float) -> list[tuple]:
    """Lines and circular arcs of the rounded polyline, in driving order.

    ``("line", p0, d, length)`` and ``("arc", centre, r, phi0, sweep, length)`` (sweep signed,
    positive = left turn). A closed path runs from the midpoint of the first segment round to it.
    """
    P = [np.asarray(p, float) for p in waypoints]
    if closed:
        mid = 0.5 * (P[0] + P[1])
        seq = [mid, *P[1:], P[0], mid]
    else:
        seq = P
    n = len(seq)
    seg_len = [float(np.linalg.norm(seq[i + 1] - seq[i])) for i in range(n - 1)]
    # Drop zero-length segments (repeated waypoints).
    keep = [0] + [i + 1 for i in range(n - 1) if seg_len[i] > 1e-9]
    seq = [seq[i] for i in keep]
    n = len(seq)
    seg_len = [float(np.linalg.norm(seq[i + 1] - seq[i])) for i in range(n - 1)]
    dirs = [(seq[i + 1] - seq[i]) / seg_len[i] for i in range(n - 1)]
    avail = [seg_len[i] * (1.0 if (i == 0 or i == n - 2) else 0.5) for i in range(n - 1)]
    if n - 1 == 1:
        avail = seg_len[:]
    # (t_in, t_out, arc) per interior point; arc None: no turn
    corners: list[tuple[np.ndarray, np.ndarray, tuple | None]] = []
    for i in range(1, n - 1):
        d_in, d_out = dirs[i - 1], dirs[i]
        turn = math.atan2(d_in[0] * d_out[1] - d_in[1] * d_out[0], float(d_in @ d_out))
        if abs(turn) < 1e-9 or radius <= 0:
            corners.append((seq[i], seq[i], None))
            continue
        half = math.tan(0.5 * abs(turn))
        tl = min(radius * half, avail[i - 1], avail[i])
        r = tl / half
        t_in, t_out = seq[i] - d_in * tl, seq[i] + d_out * tl
        centre = t_in + _left(d_in) * r * math.copysign(1.0, turn)
        phi0 = math.atan2(t_in[1] - centre[1], t_in[0] - centre[0])
        corners.append((t_in, t_out, ("arc", centre, r, phi0, turn, r * abs(turn))))
    prims: list[tuple] = []
    cursor = seq[0]
    for i in range(n - 1):
        end = corners[i][0] if i < n - 2 else seq[-1]
        length = float(np.linalg.norm(end - cursor))
        if length > 1e-12:
            prims.append(("line", cursor, dirs[i], length))
        if i < n - 2:
            corner_arc = corners[i][2]
            if corner_arc is not None:
                prims.append(corner_arc)
            cursor = corners[i][1]
    return prims


def _eval_path(prims: list[tuple], s: np.ndarray) -> np.ndarray:
    """(F, 3) x, y, heading at arc lengths ``s`` (m) along the primitives."""
    lengths = np.array([p[-1] for p in prims])
    starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    idx = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(prims) - 1)
    out = np.zeros((len(s), 3))
    for k, p in enumerate(prims):
        m = idx == k
        if not m.any():
            continue
        u = np.clip(s[m] - starts[k], 0.0, p[-1])
        if p[0] == "line":
            _, p0, d, _ = p
            out[m, 0] = p0[0] + d[0] * u
            out[m, 1] = p0[1] + d[1] * u
            out[m, 2] = math.atan2(d[1], d[0])
        else:
            _, c, r, phi0, sweep, _ = p
            sign = math.copysign(1.0, sweep)
            phi = phi0 + sign * u / r
            out[m, 0] = c[0] + r * np.cos(phi)
            out[m, 1] = c[1] + r * np.sin(phi)
            out[m, 2] = phi + sign * 0.5 * np.pi
    out[:, 2] = np.arctan2(np.sin(out[:, 2]), np.cos(out[:, 2]))
    return out


def _trapezoid(distance: float, v: float, a: float) -> tuple[float, float, float]:
    """``(duration, accel time, peak speed)`` of a rest-to-rest move with a trapezoidal speed."""
    if distance <= v * v / a:
        t_acc = math.sqrt(distance / a)
        return 2.0 * t_acc, t_acc, a * t_acc
    t_acc = v / a
    return 2.0 * t_acc + (distance - v * t_acc) / v, t_acc, v


def _trapezoid_s(tau: np.ndarray, distance: float, v: float, a: float) -> np.ndarray:
    T, t_acc, vp = _trapezoid(distance, v, a)
    tau = np.clip(tau, 0.0, T)
    s = np.where(
        tau < t_acc,
        0.5 * a * tau**2,
        np.where(
            tau <= T - t_acc,
            0.5 * a * t_acc**2 + vp * (tau - t_acc),
            distance - 0.5 * a * (T - tau) ** 2,
        ),
    )
    return np.clip(s, 0.0, distance)


def path_trajectory(s: Scenario) -> tuple[Trajectory, float]:
    """The planar robot's trajectory along the path and its natural duration (s)."""
    p = s.trajectory.path
    assert p is not None
    prims = _path_primitives(np.array(p.waypoints, float), p.closed, p.corner_radius)
    lap = float(sum(q[-1] for q in prims))
    total = lap * p.laps
    if p.stop_every is None:
        marks = [0.0, total]
    else:
        m = math.floor(total / p.stop_every + 1e-9)
        marks = [k * p.stop_every for k in range(m + 1)]
        if total - marks[-1] > 1e-6:
            marks.append(total)
    # Timeline: pause at marks[0], move, pause at marks[1], ..., move, pause at the end.
    # (t0, t1, s_from, s_to) per phase; a pause has s_from == s_to.
    phases: list[tuple[float, float, float, float]] = []
    t = 0.0
    stops: list[tuple[float, float]] = []
    for k, mark in enumerate(marks):
        pause = (
            p.start_pause if k == 0 else (p.end_pause if k == len(marks) - 1 else p.stop_duration)
        )
        if pause > 0:
            phases.append((t, t + pause, mark, mark))
            stops.append((t, t + pause))
            t += pause
        if k < len(marks) - 1:
            t_move, _, _ = _trapezoid(marks[k + 1] - mark, p.speed, p.acceleration)
            phases.append((t, t + t_move, mark, marks[k + 1]))
            t += t_move
    duration = t
    n = min(math.floor(duration * s.frame_rate + 1e-9) + 1, s.max_frames)
    rel = np.arange(n) / s.frame_rate
    arc = np.full(n, total)
    for t0, t1, a, b in phases:
        in_phase = (rel >= t0) & (rel < t1)
        if b == a:
            arc[in_phase] = a
        else:
            arc[in_phase] = a + _trapezoid_s(rel[in_phase] - t0, b - a, p.speed, p.acceleration)
    # A closed path ends where it starts, so the arc length can wrap lap after lap.
    xyh = _eval_path(prims, arc if p.laps == 1 else np.mod(arc, lap))
    T = np.array([make_T(rot_z(h), np.array([x, y, 0.0])) for x, y, h in xyh]).reshape(-1, 4, 4)
    stamps = s.start_stamp + rel
    if not stops or p.stop_every is None:
        stops_out: list[tuple[float, float]] = []
    else:
        stops_out = [(s.start_stamp + a, s.start_stamp + b) for a, b in stops]
    return Trajectory(stamps=stamps, T_world_robot=T, stops=stops_out, planar_xy_yaw=xyh), duration


def handheld_trajectory(s: Scenario, rng: np.random.Generator) -> tuple[Trajectory, float]:
    """A smooth 6-DoF path: per quantity a seeded sum of sinusoids, yaw also turning steadily."""
    h = s.trajectory.handheld
    assert h is not None
    k = h.components
    lo, hi = h.period_range_s
    # Six quantities (x, y, z, yaw wander, pitch, roll), each with k components.
    periods = rng.uniform(lo, hi, size=(6, k))
    phases = rng.uniform(0.0, 2.0 * np.pi, size=(6, k))
    weights = rng.uniform(0.5, 1.0, size=(6, k))
    weights /= weights.sum(axis=1, keepdims=True)
    n = min(math.floor(h.duration * s.frame_rate + 1e-9) + 1, s.max_frames)
    rel = np.arange(n) / s.frame_rate
    angle = 2 * np.pi * rel[None, None, :] / periods[..., None] + phases[..., None]
    waves = np.einsum("qk,qkf->qf", weights, np.sin(angle))  # (6, F), each in [-1, 1]
    pos = np.array(h.center)[:, None] + np.array(h.extent)[:, None] * waves[:3]
    yaw = np.radians(h.yaw_start_deg + h.yaw_rate_deg * rel + h.yaw_wander_deg * waves[3])
    pitch = np.radians(h.pitch_deg) * waves[4]
    roll = np.radians(h.roll_deg) * waves[5]
    T = np.array([make_T(rpy_to_R(roll[i], pitch[i], yaw[i]), pos[:, i]) for i in range(n)])
    T = T.reshape(-1, 4, 4)
    return Trajectory(stamps=s.start_stamp + rel, T_world_robot=T, stops=[]), h.duration


def simulate_odometry(
    xy_yaw: np.ndarray, spec: OdometrySpec, rng: np.random.Generator
) -> np.ndarray:
    """Wheel odometry ``T_odom_robot`` (F, 4, 4), identity at frame 0.

    Each ground-truth step is decomposed into (rot1, trans, rot2) and perturbed as
    ``sample_motion_model_odometry`` (Probabilistic Robotics, table 5.6) with AMCL's "diff"
    parametrisation: sd_rot1 = sqrt(a1 rot1^2 + a2 trans^2), sd_trans = sqrt(a3 trans^2 +
    a4 (rot1^2 + rot2^2)), sd_rot2 = sqrt(a1 rot2^2 + a2 trans^2); then the systematic
    ``trans_scale`` and ``yaw_bias_deg_per_m``. The noise is one (F-1, 3) standard-normal draw,
    so a shorter run has the same first steps.
    """
    a1, a2, a3, a4 = spec.alphas
    x, y, th = xy_yaw[:, 0], xy_yaw[:, 1], xy_yaw[:, 2]
    n = len(x)
    out = np.tile(np.eye(4), (n, 1, 1))
    if n < 2:
        return out
    dx, dy = np.diff(x), np.diff(y)
    trans = np.hypot(dx, dy)
    moving = trans > 1e-9
    rot1 = np.where(moving, wrap_angle(np.arctan2(dy, dx) - th[:-1]), 0.0)
    rot2 = wrap_angle(np.diff(th) - rot1)
    # AMCL: a step backwards is a small rotation plus a negative translation, not a half turn.
    r1n = np.minimum(np.abs(rot1), np.abs(wrap_angle(rot1 - np.pi)))
    r2n = np.minimum(np.abs(rot2), np.abs(wrap_angle(rot2 - np.pi)))
    e = rng.standard_normal((n - 1, 3))
    rot1_hat = rot1 + e[:, 0] * np.sqrt(a1 * r1n**2 + a2 * trans**2)
    trans_hat = trans + e[:, 1] * np.sqrt(a3 * trans**2 + a4 * (r1n**2 + r2n**2))
    rot2_hat = rot2 + e[:, 2] * np.sqrt(a1 * r2n**2 + a2 * trans**2)
    trans_hat *= spec.trans_scale
    rot2_hat += np.radians(spec.yaw_bias_deg_per_m) * trans
    th_o = np.concatenate([[0.0], np.cumsum(rot1_hat + rot2_hat)])
    heading = th_o[:-1] + rot1_hat
    x_o = np.concatenate([[0.0], np.cumsum(trans_hat * np.cos(heading))])
    y_o = np.concatenate([[0.0], np.cumsum(trans_hat * np.sin(heading))])
    c, s_ = np.cos(th_o), np.sin(th_o)
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s_, s_, c
    out[:, 0, 3], out[:, 1, 3] = x_o, y_o
    return out
