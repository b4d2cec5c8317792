"""A result as TagSLAM's bodies (:mod:`tagslam.io.bodies`), and the errors of its factors.

tagslam's map graph has one moving body, the rig the cameras are on (or a static rig), and the
tags of the map, fixed in the world; the body graph adds moving bodies with tags
(``Estimates.body_poses``, :func:`moving_bodies`). :func:`body_layout` names them as the TagSLAM
setup the sequence came from does (its ``bodies``, ``default_body`` and cameras' ``rig_body``),
or ``rig`` and ``world`` for any other sequence. A map tag belongs to the static body that lists
it (or its board generates), else to ``default_body`` if that is static, else to the first
static body. A static body with a pose prior keeps that pose (``T_body_tag = T_world_body^-1
T_world_tag``); one without is the map frame itself. tests/test_export.py reads every file back.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from typing import Any

import numpy as np

from tagslam.core.errors import SequenceError
from tagslam.core.geometry import inv_T, local
from tagslam.core.records import Detection, Estimates, FactorError, Result, Sequence
from tagslam.detection.observe import corner_residuals
from tagslam.io.bodies import (
    FIXED_SIGMA,
    BodyLayout,
    BodyTag,
    CameraPose,
    DynamicBody,
    StaticBody,
)
from tagslam.io.tagslam_setup import SetupBody, body_names

log = logging.getLogger(__name__)

RIG = "rig"
WORLD = "world"


def body_layout(result: Result[Any], stamps: np.ndarray, T_world_rig: np.ndarray) -> BodyLayout:
    """The bodies of ``result``: the rig's trajectory ``(stamps, T_world_rig)``, its cameras,
    the static bodies with the map's tags."""
    seq, est = result.sequence, result.estimates
    bodies, default, rig = _setup_bodies(seq)
    rig = rig or RIG
    layout = BodyLayout(rig=rig)
    bodies_cfg = getattr(result.config, "bodies", None)
    if not (bodies_cfg is not None and bodies_cfg.static_rig):  # a static rig is a static body
        layout.dynamic.append(DynamicBody(rig, np.asarray(stamps), np.asarray(T_world_rig)))
    layout.dynamic += moving_bodies(seq, est)
    fixed = {c.name: c.T_robot_cam for c in seq.cameras}
    for name, T in {**fixed, **est.T_robot_cam}.items():  # a calibrated camera: its estimate
        layout.cameras.append(CameraPose(name, rig, T, est.camera_covariances.get(name)))
    static = [b for b in bodies.values() if b.is_static] or [
        SetupBody(WORLD, True, "simple", seq.tags.default_size, None, ())
    ]
    owner = _tag_owners(static, default, est)
    for b in static:
        T_wb, s_pos, s_rot = b.pose if b.pose is not None else (np.eye(4), 0.0, 0.0)
        T_bw = inv_T(T_wb)
        tags = tuple(
            BodyTag(t, e.size, T_bw @ e.T_world_tag, e.covariance)
            for t, e in sorted(est.tags.items())
            if owner[t] == b.name
        )
        layout.static.append(
            StaticBody(
                b.name,
                T_wb,
                tags,
                default_tag_size=float(b.default_tag_size or seq.tags.default_size),
                sigmas=(s_pos or FIXED_SIGMA, s_rot or FIXED_SIGMA),
                kind=b.kind,
            )
        )
    return layout


def moving_bodies(seq: Sequence, est: Estimates) -> list[DynamicBody]:
    """The moving bodies of the body graph (``Estimates.body_poses``) at their frames' stamps."""
    stamp = {f.index: f.stamp for f in seq.frames}
    out = []
    for name, poses in est.body_poses.items():
        frames = sorted(poses)
        T = np.array([poses[f] for f in frames]).reshape(-1, 4, 4)
        tags = tuple(
            BodyTag(t, seq.tags.size_of(t), T_bt)
            for t, T_bt in sorted(est.body_tags.get(name, {}).items())
        )
        out.append(DynamicBody(name, np.array([stamp[f] for f in frames]), T, tags=tags))
    return out


def _setup_bodies(seq: Sequence) -> tuple[dict[str, SetupBody], str | None, str | None]:
    if seq.setup_root is None:
        return {}, None, None
    try:
        return body_names(seq.setup_root)
    except SequenceError as exc:  # the setup was read when the run began: changed since
        log.warning("%s: bodies not read again (%s); writing them as rig and world", seq, exc)
        return {}, None, None


def _tag_owners(static: list[SetupBody], default: str | None, est: Estimates) -> dict[int, str]:
    listed: dict[int, str] = {}
    for b in static:
        for tid, _, _ in b.tags:
            listed.setdefault(tid, b.name)
    names = [b.name for b in static]
    fallback = default if default in names else names[0]
    return {t: listed.get(t, fallback) for t in est.tags}


def _body_corner_residuals(
    seq: Sequence, est: Estimates, detections: dict[int, list[Detection]]
) -> list[tuple[Detection, np.ndarray]]:
    """:func:`corner_residuals` of the moving bodies' tags, each at its body's pose in the
    detection's frame (``T_world_body T_body_tag``)."""
    on_body = {t: (b, T) for b, tags in est.body_tags.items() for t, T in tags.items()}
    out: list[tuple[Detection, np.ndarray]] = []
    for frame, dets in sorted(detections.items()) if on_body else ():
        mine = [d for d in dets if d.tag_id in on_body and d.tag_id not in est.tags]
        tags: dict[int, tuple[np.ndarray, float]] = {}
        for d in mine:
            body, T_body_tag = on_body[d.tag_id]
            T_world_body = est.body_poses.get(body, {}).get(frame)
            if T_world_body is not None:
                tags[d.tag_id] = (T_world_body @ T_body_tag, seq.tags.size_of(d.tag_id))
        if tags:
            out += corner_residuals(
                [(frame, mine)], seq, est.T_world_robot, tags, est.T_robot_cam, inv_T
            )
    return out


def factor_errors(
    seq: Sequence,
    est: Estimates,
    detections: dict[int, list[Detection]],
    pixel_sigma: float,
    priors: Iterable[tuple[int, np.ndarray, float, float]] = (),
) -> list[FactorError]:
    """The error of every factor TagSLAM's graph would hold for this result: a corner
    projection per detection whose frame and tag (a map tag, or a moving body's tag in that
    frame) were estimated (``0.5 sum |r|^2 / sigma^2``
    over its 8 pixel coordinates, ``pixel_sigma`` px) and a prior per known tag
    ``(id, T_world_tag, sigma_rot rad, sigma_trans m)``."""
    by_index = {f.index: f.stamp for f in seq.frames}
    used = est.corners_used
    rows: list[FactorError] = []
    tags = {t: (e.T_world_tag, e.size) for t, e in est.tags.items()}
    found = corner_residuals(
        sorted(detections.items()), seq, est.T_world_robot, tags, est.T_robot_cam, inv_T
    )
    found += _body_corner_residuals(seq, est, detections)
    for d, res in found:
        cam = seq.camera_for(d.camera)
        r2 = np.sum(res**2, axis=1)
        rows.append(
            FactorError(
                error=float(0.5 * r2.sum() / pixel_sigma**2),
                stamp=by_index[d.frame],
                label=f"proj:{cam.name}-tag:{d.tag_id}",
                kind="projection",
                frame=d.frame,
                camera=cam.name,
                tag_id=d.tag_id,
                rms_px=float(np.sqrt(r2.mean())),
                used=None if used is None else (d.frame, cam.name, d.tag_id) in used,
            )
        )
    for tid, T_prior, s_rot, s_trans in priors:
        if tid not in est.tags:
            continue
        xi = local(T_prior, est.tags[tid].T_world_tag)
        err = 0.5 * (np.sum(xi[:3] ** 2) / s_rot**2 + np.sum(xi[3:] ** 2) / s_trans**2)
        rows.append(FactorError(float(err), 0.0, f"prior:tag:{tid}", "prior", tag_id=tid))
    return rows
