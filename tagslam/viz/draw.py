"""What a tagslam recording draws and where: entity paths, the blueprint, colours and the rerun
archetypes the live sink (:mod:`tagslam.viz.sink`) and the re-logged results
(:mod:`tagslam.viz.view`) share.

Entity paths (under ``<root>/`` when a root is given, e.g. ``chain/`` and ``isam2/`` side by
side in one recording):

* ``world`` -- the map frame, z up.
* ``world/tags/<id>`` -- ``T_world_tag`` (Transform3D) and a box of the tag's size in the tag
  frame, labelled with the id, coloured by the tag's position uncertainty (green <= 5 mm,
  yellow 2 cm, red >= 10 cm; grey: no covariance). Live, a tag is logged when it joins the map
  and again when it moved by more than ``tag_move_m`` / ``tag_turn_deg``; its colour comes from
  the covariances the backend already holds (the gate's cached marginals); the final one from
  the result's marginals.
* ``world/robot`` -- ``T_world_robot`` now (online) with axes; ``world/robot/<camera>`` --
  ``T_robot_cam`` and the pinhole; under it ``image`` (when the frame has one),
  ``detections`` (the detected corners and the tag quads through them, coloured: used,
  rejected with the reason in the label, pending), and ``reprojected`` (the map's tags projected
  with the robot pose now).
* ``world/trajectory/online/<k>`` -- the online poses so far, in pieces of
  ``trajectory_chunk`` points (so a frame logs O(1) points, not the whole track);
  ``world/trajectory/smoothed`` -- the backend's current estimate of every past pose, logged
  when a correction moved past poses by more than ``correction_m`` (a loop closure) or every
  ``refresh_every`` frames; ``world/trajectory/final`` -- the final trajectory.
* ``world/observations/{used,rejected,pending}`` -- this frame's observation edges, from the
  camera to where the observation puts the tag; rejected ones labelled ``<id>: <reason>``.
* ``metrics/{update_ms,tags,graph_error,correction_m}`` -- scalars; ``log`` -- a text line for
  every frame that rejected something or was not placed.

Timelines: ``frame`` (the frame index, a sequence) and ``time`` (the frame stamp: a timestamp
when the stamps are Unix times, else a duration from 0).
"""

from __future__ import annotations

import functools
from collections.abc import Iterable
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from tagslam.core.camera import CameraModel
from tagslam.core.geometry import inv_T
from tagslam.core.records import Detection

UNIX_STAMPS_FROM = 1e8  # stamps above this (1973) are Unix times, below a duration from 0

# colours (RGB)
USED = (70, 200, 90)
REJECTED = (235, 60, 50)
PENDING = (245, 185, 40)
REPROJECTED = (80, 170, 255)
ONLINE = (255, 140, 30)
SMOOTHED = (90, 150, 255)
FINAL = (235, 235, 235)
NO_COVARIANCE = (160, 160, 175)
SIGMA_GOOD_M, SIGMA_BAD_M = 0.005, 0.10  # tag position sigma: green at or below, red at or above


# --- entity paths and the blueprint ----------------------------------------------------------


def entity_path(root: str, *parts: str) -> str:
    """``root/part/...``; no root (``""``) is the recording's top."""
    return "/".join([root, *parts] if root else parts)


def camera_part(name: str) -> str:
    """A camera's entity path part (an unnamed camera is ``camera``)."""
    return rr.escape_entity_path_part(name or "camera")


def default_blueprint(cameras: dict[str, list[str]]) -> rrb.Blueprint:
    """3D view, camera view and time series, per root (``cameras``: root -> camera names; ""
    is no root). Several roots: their 3D views side by side over their cameras and series."""
    views3d: list[rrb.Spatial3DView] = []
    below: list[rrb.Container | rrb.View] = []
    for root, cams in cameras.items():
        title = root or "tagslam"
        views3d.append(rrb.Spatial3DView(origin=entity_path(root, "world"), name=f"{title}: 3D"))
        for c in cams:
            origin = entity_path(root, "world", "robot", camera_part(c))
            below.append(rrb.Spatial2DView(origin=origin, name=f"{title}: {c or 'camera'}"))
        m = entity_path(root, "metrics")
        below.append(
            rrb.Tabs(
                rrb.TimeSeriesView(origin=f"{m}/update_ms", name=f"{title}: update ms"),
                rrb.TimeSeriesView(origin=f"{m}/tags", name=f"{title}: tags"),
                rrb.TimeSeriesView(origin=f"{m}/graph_error", name=f"{title}: graph error"),
                rrb.TimeSeriesView(origin=f"{m}/correction_m", name=f"{title}: correction m"),
                rrb.TextLogView(origin=entity_path(root, "log"), name=f"{title}: log"),
            )
        )
    layout: rrb.Container
    if len(views3d) == 1:
        layout = rrb.Horizontal(views3d[0], rrb.Vertical(*below), column_shares=[3, 2])
    else:
        layout = rrb.Vertical(rrb.Horizontal(*views3d), rrb.Horizontal(*below), row_shares=[3, 2])
    return rrb.Blueprint(layout, rrb.TimePanel(timeline="frame"), collapse_panels=False)


# --- tags and poses --------------------------------------------------------------------------


def uncertainty_colour(covariance: np.ndarray | None) -> tuple[int, int, int]:
    """Green to yellow to red with the largest position sigma of a [rot; trans] covariance, on a
    log scale from ``SIGMA_GOOD_M`` to ``SIGMA_BAD_M``; grey without one."""
    if covariance is None:
        return NO_COVARIANCE
    C = np.asarray(covariance)[3:, 3:]  # [rot; trans]: the translation block
    sigma = float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (C + C.T)).max(), 0.0)))
    t = float(
        np.clip(
            np.log(max(sigma, 1e-12) / SIGMA_GOOD_M) / np.log(SIGMA_BAD_M / SIGMA_GOOD_M), 0.0, 1.0
        )
    )
    green, yellow, red = np.array([50, 200, 80]), np.array([240, 200, 40]), np.array([230, 50, 40])
    c = green + (yellow - green) * (2 * t) if t < 0.5 else yellow + (red - yellow) * (2 * t - 1)
    return (int(c[0]), int(c[1]), int(c[2]))


def transform(T_parent_child: np.ndarray) -> rr.Transform3D:
    """A pose ``T_parent_child`` as rerun's Transform3D (child to parent, rerun's default)."""
    T = np.asarray(T_parent_child, dtype=np.float64)
    # the rotation matrix as it is: no quaternion ordering to convert, and 4x cheaper to build
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


def tag_box(tag_id: int, size: float, colour: tuple[int, int, int]) -> rr.Boxes3D:
    """A tag of ``size`` (m, the black square's side) as a thin box in its frame, labelled."""
    half = 0.5 * size
    return rr.Boxes3D(half_sizes=[[half, half, 0.02 * size]], labels=[str(tag_id)], colors=[colour])


def tag_corners_m(size: float) -> np.ndarray:
    """4x3 corners of a tag in its frame, in the detections' order (TL, TR, BR, BL)."""
    s = 0.5 * size
    return np.array([[-s, s, 0.0], [s, s, 0.0], [s, -s, 0.0], [-s, -s, 0.0]])


def log_static(rec: rr.RecordingStream, root: str, cameras: Iterable[CameraModel]) -> None:
    """What does not change: the world's axes (z up), the robot's axes, every camera's
    ``T_robot_cam`` and pinhole (OpenCV optical frame: x right, y down, z forward)."""
    rec.log(entity_path(root, "world"), rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log(entity_path(root, "world", "robot"), rr.TransformAxes3D(0.3), static=True)
    for c in cameras:
        pinhole = rr.Pinhole(
            image_from_camera=c.K,
            resolution=[c.width, c.height],
            camera_xyz=rr.ViewCoordinates.RDF,
            image_plane_distance=0.25,
        )
        rec.log(
            entity_path(root, "world", "robot", camera_part(c.name)),
            transform(c.T_robot_cam),
            pinhole,
            static=True,
        )


@functools.cache
def clear_entity() -> rr.Clear:
    """What an entity whose drawing is empty this frame is cleared with (its own data, not its
    children); made once, when first needed (building it imports pandas)."""
    return rr.Clear(recursive=False)


# --- one frame's drawings --------------------------------------------------------------------


def closed(quad: np.ndarray) -> np.ndarray:
    """A polygon's points (n x d) with the first repeated at the end: a closed line strip."""
    return np.vstack([quad, quad[:1]])


def edge_strips(
    strips: list[np.ndarray], labels: list[str], colour: tuple[int, int, int]
) -> rr.LineStrips3D:
    """Observation edges (each 2x3, camera to tag, world frame, m) in one colour."""
    return rr.LineStrips3D(np.stack(strips), labels=labels, colors=[colour], radii=0.004)


def detection_drawing(
    quads: list[np.ndarray],
    labels: list[str],
    colours: list[tuple[int, int, int]],
    detections: list[Detection],
) -> list[Any]:
    """The detected tags' closed quads (px) and their corners, coloured per detection."""
    return [
        rr.LineStrips2D(np.stack(quads), labels=labels, colors=colours, radii=1.0),
        rr.Points2D(
            np.vstack([d.corners_px for d in detections]),
            colors=np.repeat(colours, 4, axis=0),
            radii=2.5,
        ),
    ]


def reprojected_strips(strips: list[np.ndarray], ids: list[int]) -> rr.LineStrips2D:
    """The map's tags as a camera would see them: closed quads (px) labelled with the ids."""
    return rr.LineStrips2D(
        np.stack(strips), labels=list(map(str, ids)), colors=[REPROJECTED], radii=1.0
    )


def reprojected_quads(
    cam: CameraModel, T_world_robot: np.ndarray, ids: list[int], corners_world: np.ndarray
) -> tuple[list[np.ndarray], list[int]]:
    """The closed quads (distorted px) of the tags ``ids`` (their corners: 4n x 3, world, m)
    that ``cam`` sees from ``T_world_robot``, and their ids: tags wholly in front of the camera
    with a corner in the image."""
    T_cam_world = inv_T(T_world_robot @ cam.T_robot_cam)
    p_cam = corners_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    front = (p_cam[:, 2] > 1e-3).reshape(-1, 4).all(axis=1)
    if not front.any():
        return [], []
    keep = np.repeat(front, 4)
    uv, ok = cam.project(p_cam[keep])
    # far off the axis a polynomial distortion folds back into the image: judge by the pinhole
    uv_pin = cam.project_pinhole(p_cam[keep])
    near = (np.abs(uv_pin - [0.5 * cam.width, 0.5 * cam.height]) <= [cam.width, cam.height]).all(
        axis=1
    )
    inside = cam.in_image(uv).reshape(-1, 4).any(axis=1) & (np.asarray(ok) & near).reshape(
        -1, 4
    ).all(axis=1)
    kept_ids = [t for t, f in zip(ids, front) if f]
    quads = uv.reshape(-1, 4, 2)
    return [closed(q) for q, i in zip(quads, inside) if i], [
        t for t, i in zip(kept_ids, inside) if i
    ]
