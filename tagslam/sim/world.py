"""The simulated world: tags on walls and segments, the camera rig, and which tags each camera
sees."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tagslam.core.camera import CameraModel
from tagslam.core.errors import CalibrationError, ConfigError
from tagslam.core.families import family_size
from tagslam.core.geometry import inv_T, make_T, rpy_to_R, so3_exp
from tagslam.sim.scenario import DetectionsSpec, Scenario, _resolve_spacing

# Camera-optical axes in a forward-looking body frame (x forward, y left, z up): optical
# x = -y (right), y = -z (down), z = +x (forward).
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class World:
    """The tags (ids (N,), sizes (N,) m, T_world_tag (N, 4, 4)) and occluder edges (E, 2, 2)."""

    family: str
    default_size: float
    tag_ids: np.ndarray
    sizes: np.ndarray
    T_world_tag: np.ndarray
    occluder_edges: np.ndarray

    def corners_world(self) -> np.ndarray:
        """(N, 4, 3) world corners in OpenCV order.

        Tag points (-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2): top-left, top-right,
        bottom-right, bottom-left of the upright marker.
        """
        signs = np.array([[-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]])
        local = signs[None] * (0.5 * self.sizes)[:, None, None]
        R_xy, t = self.T_world_tag[:, :3, :2], self.T_world_tag[:, None, :3, 3]
        return np.einsum("nij,nkj->nki", R_xy, local) + t


def build_world(s: Scenario, rng: np.random.Generator) -> World:
    """Tags along the walls in route order; hand-placement errors from ``rng``."""

    t = s.tags
    poses: list[np.ndarray] = []
    sizes: list[float] = []
    for i, w in enumerate(s.world.walls):
        a, b = np.array(w.start, float), np.array(w.end, float)
        length = float(np.linalg.norm(b - a))
        d = (b - a) / length
        n = np.array([d[1], -d[0]]) if w.facing == "right" else np.array([-d[1], d[0]])
        z_axis = np.array([n[0], n[1], 0.0])
        y_axis = np.array([0.0, 0.0, 1.0])
        R = np.column_stack([np.cross(y_axis, z_axis), y_axis, z_axis])
        spacing = _resolve_spacing(
            w.spacing if w.spacing is not None else t.spacing,
            t.spacings,
            f"world.walls[{i}].spacing",
        )
        margin = t.end_margin if w.end_margin is None else w.end_margin
        usable = length - 2.0 * margin
        if usable < 0:
            raise ConfigError(
                f"world.walls[{i}]: {length:.2f} m is shorter than twice its end margin"
            )
        count = math.floor(usable / spacing + 1e-9) + 1
        first = margin + 0.5 * (usable - (count - 1) * spacing)
        size = t.size if w.size is None else w.size
        for k in range(count):
            xy = a + d * (first + k * spacing)
            for h in w.heights:
                poses.append(make_T(R, np.array([xy[0], xy[1], h])))
                sizes.append(size)
    n_tags = len(poses)
    ids = np.arange(t.first_id, t.first_id + n_tags)
    available = family_size(t.family)
    if ids[-1] >= available:
        raise ConfigError(
            f"tags: {n_tags} tags from id {t.first_id} need ids up to {ids[-1]}, "
            f"but {t.family} has {available} (0..{available - 1}); "
            "use fewer walls, a larger spacing or a lower first_id"
        )
    for tag_id, sz in t.sizes.items():
        hits = np.nonzero(ids == tag_id)[0]
        if hits.size == 0:
            raise ConfigError(
                f"tags.sizes.{tag_id}: no such tag in this world (ids {ids[0]}..{ids[-1]})"
            )
        sizes[int(hits[0])] = sz
    # Hand placement: in-plane offset and in-plane rotation of each tag (drawn for every tag,
    # in id order, so the world does not depend on anything but the scenario and the seed).
    offs = rng.standard_normal((n_tags, 2)) * t.placement_sigma_m
    angs = rng.standard_normal(n_tags) * np.radians(t.placement_sigma_deg)
    T_world_tag = np.array(poses)
    for k in range(n_tags):
        T_in_plane = make_T(
            so3_exp(np.array([0.0, 0.0, angs[k]])), np.array([offs[k, 0], offs[k, 1], 0.0])
        )
        T_world_tag[k] = T_world_tag[k] @ T_in_plane
    edges: list[np.ndarray] = []
    for poly in s.world.occluders:
        pts = np.array(poly, float)
        edges.extend(np.stack([pts, np.roll(pts, -1, axis=0)], axis=1))
    return World(
        family=t.family,
        default_size=t.size,
        tag_ids=ids,
        sizes=np.array(sizes, dtype=np.float64),
        T_world_tag=T_world_tag,
        occluder_edges=np.array(edges, float).reshape(-1, 2, 2),
    )


def laser_segments(s: Scenario, world: World) -> np.ndarray:
    """(S, 2, 2) the walls a laser sees: tag walls, ``world.structure``, occluder edges (m)."""
    segs = [[w.start, w.end] for w in s.world.walls] + [[g.start, g.end] for g in s.world.structure]
    out = np.array(segs, float).reshape(-1, 2, 2)
    return np.concatenate([out, world.occluder_edges.reshape(-1, 2, 2)], axis=0)


def camera_model(s: Scenario) -> CameraModel:
    c = s.camera
    R = rpy_to_R(*np.radians(c.mount.rpy_deg)) @ R_BODY_OPTICAL
    fx, fy, cx, cy = c.intrinsics
    try:
        return CameraModel(
            name=c.name,
            width=c.width,
            height=c.height,
            fx=fx,
            fy=fy,
            cx=cx,
            cy=cy,
            distortion=tuple(c.distortion),
            T_robot_cam=make_T(R, np.asarray(c.mount.position, float)),
        )
    except CalibrationError as exc:
        raise ConfigError(f"camera: {exc}") from None


def _segments_cross(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Whether segments a-b and c-d properly intersect (broadcast over leading axes, last axis
    xy)."""

    def orient(p, q, r):
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (
            r[..., 0] - p[..., 0]
        )

    o1, o2 = orient(a, b, c), orient(a, b, d)
    o3, o4 = orient(c, d, a), orient(c, d, b)
    return (o1 * o2 < 0) & (o3 * o4 < 0)


def project_tags(
    world: World, camera: CameraModel, T_world_cam: np.ndarray, spec: DetectionsSpec
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact corners and visibility of every tag in every frame.

    Returns ``(corners_px (F, N, 4, 2) distorted px, visible (F, N) bool, unoccluded (F, N))``.
    """
    T_cam_world = np.array([inv_T(T) for T in T_world_cam]).reshape(-1, 4, 4)
    corners_w = world.corners_world()  # (N, 4, 3)
    R, t = T_cam_world[:, :3, :3], T_cam_world[:, None, None, :3, 3]
    p = np.einsum("fij,nkj->fnki", R, corners_w) + t  # (F, N, 4, 3) camera frame
    F, N = p.shape[:2]
    uv, _ = camera.project(p.reshape(-1, 3))
    uv = uv.reshape(F, N, 4, 2)
    with np.errstate(invalid="ignore"):
        in_image = camera.in_image(uv.reshape(-1, 2), spec.border_px).reshape(F, N, 4)
    visible = (p[..., 2] > spec.min_depth_m).all(axis=2) & in_image.all(axis=2)
    cam_pos = T_world_cam[:, :3, 3]  # (F, 3)
    centres = world.T_world_tag[:, :3, 3]
    normals = world.T_world_tag[:, :3, 2]
    to_cam = cam_pos[:, None, :] - centres[None]  # (F, N, 3)
    dist = np.maximum(np.linalg.norm(to_cam, axis=2), 1e-12)
    cos_view = np.einsum("fni,ni->fn", to_cam, normals) / dist
    visible &= cos_view > np.cos(np.radians(spec.max_view_angle_deg))
    with np.errstate(invalid="ignore"):
        sides = np.linalg.norm(uv - np.roll(uv, -1, axis=2), axis=3).min(axis=2)
        visible &= sides >= spec.min_side_px
    unoccluded = np.ones((F, N), bool)
    if len(world.occluder_edges):
        e = world.occluder_edges
        hit = _segments_cross(
            cam_pos[:, None, None, :2],
            centres[None, :, None, :2],
            e[None, None, :, 0],
            e[None, None, :, 1],
        )
        unoccluded = np.logical_not(hit.any(axis=2))
        visible &= unoccluded
    return uv, visible, unoccluded
