"""Observations: from a tag's four corners to a camera-from-tag pose with a 6x6 covariance.

Per detection (vectorised over all detections of a sequence where it matters):

1. The corners (distorted pixels) are undistorted to the pixels an ideal pinhole with the same
   ``K`` would see, and ``cv2.solvePnPGeneric(..., SOLVEPNP_IPPE_SQUARE)`` gives the two IPPE
   solutions (Collins & Bartoli 2014, "Infinitesimal Plane-Based Pose Estimation") for the
   object points ``(-s/2, s/2, 0), (s/2, s/2, 0), (s/2, -s/2, 0), (-s/2, -s/2, 0)``: tag frame
   x right, y up, z out of the face towards the camera; corner order TL, TR, BR, BL as OpenCV's
   ArUco detector returns them.
2. Both solutions are scored by their RMS reprojection error in the *detected* (distorted)
   pixels, ``sqrt(mean_i |uv_i - c_i|^2)`` over the 4 corners (px per corner; OpenCV's own
   figure divides by the 2N coordinates instead, i.e. it is ours / sqrt 2). The better one is
   ``T_cam_tag``, the other ``T_cam_tag_alt`` (the planar ambiguity).
3. The best solution is refined by a few Gauss-Newton steps on the same reprojection error (IPPE
   is a closed form from the homography, not the least-squares pose; the refinement makes the
   estimate the one whose covariance step 4 describes: without it the Monte Carlo NEES of a
   close frontal tag is ~7.3 instead of 6). The alternative is refined the same way (a backend
   may take it instead, see ``observation.ambiguity_ratio``); should it then fit better, the two
   change places.
4. Covariance, first order (Hartley & Zisserman 2004, sec. 5.2, backward propagation):
   ``Sigma = pixel_sigma^2 (J^T J)^-1`` with ``J`` (8x6) the derivative of the 4 distorted
   corner pixels with respect to a *right* perturbation ``T_cam_tag * Exp(xi)``,
   ``xi = [omega; v]`` in GTSAM's order and in the tag's own frame. With
   ``p_cam = R p_tag + t``, ``dp_cam/dxi = R [-[p_tag]x, I]``, chained with the pinhole and the
   radial-tangential distortion derivatives (so ``pixel_sigma`` is the noise of the detected
   pixels). GTSAM expresses a ``BetweenFactorPose3``'s error in the tangent space of the
   measured pose ([rot; trans], in the tag's own frame), so this is directly the space the
   backend needs: a covariance computed with a left (camera-frame) perturbation
   ``Exp(xi_l) T_cam_tag`` would have to be carried over by the adjoint,
   ``Sigma_r = Ad_{T^-1} Sigma_l Ad_{T^-1}^T``
   (:func:`tagslam.core.geometry.covariance_left_to_right`), which gives the same matrix (see
   :func:`pnp_covariance` and its test). A floor
   ``diag(min_sigma_rot^2 I3, min_sigma_trans^2 I3)`` is added so that a very close tag cannot
   claim impossible precision. Far tags get a larger covariance from the Jacobian itself, steep
   ones a larger one along their foreshortened direction; a steep tag's *rotation* is better
   determined than a frontal one's, which sits near the IPPE ambiguity.
5. ``T_robot_tag = T_robot_cam @ T_cam_tag``, with the same right-tangent covariance (see
   :func:`_build_observation`).

Rejections are short reason strings (the ``REJECT_*`` constants), counted by
:func:`make_observations`: ``small_area`` (below ``min_tag_area_px``), ``pnp_failed``,
``behind_camera`` (a corner at z <= 0), ``facing_away`` (the camera behind the tag's face: what
corners in the mirrored order give), ``reprojection_error`` (best RMS above
``max_reprojection_error_px``), ``steep_view`` (the line of sight closer to the tag's plane than
``min_view_angle_deg``), ``degenerate_covariance`` (singular ``J^T J``).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import cv2
import numpy as np

from tagslam.core.camera import CameraModel
from tagslam.core.config import ObservationConfig
from tagslam.core.errors import ObservationError
from tagslam.core.geometry import skew_batch
from tagslam.core.records import Detection, Observation, Sequence, TagSpec

log = logging.getLogger(__name__)

REJECT_SMALL_AREA = "small_area"
REJECT_PNP_FAILED = "pnp_failed"
REJECT_BEHIND_CAMERA = "behind_camera"
REJECT_FACING_AWAY = "facing_away"
REJECT_REPROJECTION = "reprojection_error"
REJECT_DEGENERATE = "degenerate_covariance"
REJECT_STEEP_VIEW = "steep_view"

# Tag-frame corners of a tag of edge 1 m, in OpenCV's ArUco order (TL, TR, BR, BL), which is
# the object-point order SOLVEPNP_IPPE_SQUARE requires.
_UNIT_CORNERS = np.array(
    [[-0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [0.5, -0.5, 0.0], [-0.5, -0.5, 0.0]], dtype=np.float64
)
_REFINE_ITERATIONS = 3


def tag_corners(tag_size: float) -> np.ndarray:
    """4x3 tag-frame corners (m) of a tag of edge ``tag_size``, in detection order (TL TR BR BL)."""
    return _UNIT_CORNERS * float(tag_size)


# --- batched small-matrix helpers ------------------------------------------------------------


def _so3_exp_batch(omega: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for rotation vectors of shape (..., 3) -> (..., 3, 3)."""
    theta = np.linalg.norm(omega, axis=-1)[..., None, None]
    K = skew_batch(omega)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(safe) / safe)
    b = np.where(small, 0.5, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def _distortion_jacobian(camera: CameraModel, xy: np.ndarray) -> np.ndarray:
    """d(distorted normalised)/d(normalised) for Nx2 points -> Nx2x2 (the camera's own model)."""
    return camera.distortion_jacobian(xy)


def _project_batch(
    camera: CameraModel,
    R: np.ndarray,
    t: np.ndarray,
    points_tag: np.ndarray,
    perturbation: str | None = "right",
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Project tag points through M poses with the full (distorted) camera model.

    ``R`` (M,3,3), ``t`` (M,3) are ``T_cam_tag``; ``points_tag`` (M,P,3). Returns the pixels
    (M,P,2), the depths (M,P) and, unless ``perturbation`` is None, the Jacobian (M,2P,6) of the
    pixels with respect to ``xi = [omega; v]`` of ``T Exp(xi)`` ("right", tag frame) or
    ``Exp(xi) T`` ("left", camera frame).
    """
    M, P = points_tag.shape[:2]
    p = np.einsum("mij,mpj->mpi", R, points_tag) + t[:, None, :]
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_z = 1.0 / z
    xy = p[..., :2] * inv_z[..., None]
    xy_flat = xy.reshape(-1, 2)
    xy_d = camera.distort_normalized(xy_flat).reshape(M, P, 2)
    f = np.array([camera.fx, camera.fy])
    uv = xy_d * f + np.array([camera.cx, camera.cy])
    if perturbation is None:
        return uv, z, None
    # d(normalised)/d(p_cam), the pinhole part: [[1/z, 0, -x/z], [0, 1/z, -y/z]].
    dn_dp = np.zeros((M, P, 2, 3))
    dn_dp[..., 0, 0] = inv_z
    dn_dp[..., 1, 1] = inv_z
    dn_dp[..., 0, 2] = -xy[..., 0] * inv_z
    dn_dp[..., 1, 2] = -xy[..., 1] * inv_z
    Jd = _distortion_jacobian(camera, xy_flat).reshape(M, P, 2, 2)
    duv_dp = f[:, None] * (Jd @ dn_dp)  # (M,P,2,3)
    dp_dxi = np.zeros((M, P, 3, 6))
    if perturbation == "right":
        # p = R (Exp(omega) q + v) + t  =>  dp/domega = -R [q]x, dp/dv = R
        dp_dxi[..., :3] = -R[:, None] @ skew_batch(points_tag)
        dp_dxi[..., 3:] = R[:, None]
    elif perturbation == "left":
        # p = Exp(omega) p0 + v  =>  dp/domega = -[p0]x, dp/dv = I
        dp_dxi[..., :3] = -skew_batch(p)
        dp_dxi[..., 3:] = np.eye(3)
    else:
        raise ValueError(f"perturbation must be 'right' or 'left', got {perturbation!r}")
    J = (duv_dp @ dp_dxi).reshape(M, 2 * P, 6)
    return uv, z, J


def corner_jacobian(
    camera: CameraModel, T_cam_tag: np.ndarray, tag_size: float, perturbation: str = "right"
) -> np.ndarray:
    """8x6 Jacobian of the 4 distorted corner pixels (u0, v0, ..., u3, v3) of a tag at T_cam_tag.

    ``perturbation="right"``: with respect to ``xi`` of ``T_cam_tag @ Exp(xi)`` (tag frame, the
    tangent GTSAM uses); ``"left"``: of ``Exp(xi) @ T_cam_tag`` (camera frame). [rot; trans].
    """
    T = np.asarray(T_cam_tag, dtype=np.float64)
    _, _, J = _project_batch(
        camera, T[None, :3, :3], T[None, :3, 3], tag_corners(tag_size)[None], perturbation
    )
    assert J is not None
    return J[0]


def pnp_covariance(
    camera: CameraModel,
    T_cam_tag: np.ndarray,
    tag_size: float,
    pixel_sigma: float,
    perturbation: str = "right",
) -> np.ndarray:
    """First-order 6x6 covariance ``pixel_sigma^2 (J^T J)^-1`` of a tag pose from its 4 corners.

    No floor is added (see :func:`observe_detection`). With ``perturbation="left"`` the result is
    in the camera-frame tangent; ``geometry.covariance_left_to_right(T_cam_tag, that)`` equals the
    ``"right"`` result, because ``J_right = J_left Ad_T``.
    """
    J = corner_jacobian(camera, T_cam_tag, tag_size, perturbation)
    return pixel_sigma**2 * np.linalg.inv(J.T @ J)


# --- the batched core --------------------------------------------------------------------------


@dataclass
class _Solved:
    """Arrays for N detections; ``reason[i] == ""`` where detection i was accepted."""

    reason: np.ndarray  # (N,) object: "" or a REJECT_* string
    T_cam_tag: np.ndarray  # (N,4,4)
    T_cam_tag_alt: np.ndarray  # (N,4,4), NaN where IPPE gave only one solution
    error_px: np.ndarray  # (N,)
    error_alt_px: np.ndarray  # (N,), inf where there is no alternative
    covariance: np.ndarray  # (N,6,6)
    covariance_alt: np.ndarray  # (N,6,6), NaN where the alternative is not a real pose


def _rms(uv: np.ndarray, corners: np.ndarray) -> np.ndarray:
    return np.sqrt(np.mean(np.sum((uv - corners) ** 2, axis=-1), axis=-1))


def _shoelace_area(corners: np.ndarray) -> np.ndarray:
    x, y = corners[..., 0], corners[..., 1]
    return 0.5 * np.abs(
        np.sum(x * np.roll(y, -1, axis=-1), axis=-1) - np.sum(y * np.roll(x, -1, axis=-1), axis=-1)
    )


def small_tag_detections(
    detections: dict[int, list[Detection]], tags: TagSpec, cfg: ObservationConfig
) -> list[tuple[Detection, float]]:
    """The detections the observation stage rejects as ``small_area`` (below
    ``cfg.min_tag_area_px``), each with its tag's size (m), for ``backend.corners_small_tags``."""
    out = []
    for frame in sorted(detections):
        for d in detections[frame]:
            if float(_shoelace_area(np.asarray(d.corners_px))) < cfg.min_tag_area_px:
                out.append((d, tags.size_of(d.tag_id)))
    return out


def steep_view_observations(
    detections: dict[int, list[Detection]], seq: Sequence, cfg: ObservationConfig
) -> dict[int, list[Observation]]:
    """The detections the observation stage rejects as ``steep_view`` (a line of sight closer
    than ``cfg.min_view_angle_deg`` to the tag's plane), observed without that check, by frame:
    for ``backend.corners_steep_views``. Empty where the check is off."""
    if cfg.min_view_angle_deg <= 0:
        return {}
    everything = make_observations(
        detections, seq, dataclasses.replace(cfg, min_view_angle_deg=0.0)
    )
    sin_min = np.sin(np.radians(cfg.min_view_angle_deg))
    out: dict[int, list[Observation]] = {}
    for frame, obs in everything.observations.items():
        for o in obs:
            t = o.T_cam_tag[:3, 3]
            # the angle _rejections measures: line of sight against the tag's plane
            sin_view = -float(o.T_cam_tag[:3, 2] @ t) / max(float(np.linalg.norm(t)), 1e-12)
            if sin_view < sin_min:
                out.setdefault(frame, []).append(o)
    return out


def _gauss_newton(
    camera: CameraModel,
    Rb: np.ndarray,
    tb: np.ndarray,
    err: np.ndarray,
    pts: np.ndarray,
    c: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A few Gauss-Newton steps on the reprojection error of M poses (R (M,3,3), t (M,3), their
    RMS errors (M,), inf where unusable); a step is kept only where it lowers the error."""
    ahead = np.isfinite(err)
    # Gauss-Newton on the reprojection error, right perturbation: T <- T Exp(-(J^T J)^-1 J^T r).
    # The translation step is taken to first order (t += R v): the fixed point is the same.
    for _ in range(_REFINE_ITERATIONS):
        if not ahead.any():
            break
        a = np.flatnonzero(ahead)
        uv_b, _, J = _project_batch(camera, Rb[a], tb[a], pts[a], "right")
        assert J is not None
        r = (uv_b - c[a]).reshape(len(a), 8)
        H = np.einsum("nki,nkj->nij", J, J)
        g = np.einsum("nki,nk->ni", J, r)
        ok = np.linalg.cond(H) < 1e12
        a, H, g = a[ok], H[ok], g[ok]
        if len(a) == 0:
            break
        step = -np.linalg.solve(H, g[..., None])[..., 0]
        R_new = Rb[a] @ _so3_exp_batch(step[:, :3])
        t_new = tb[a] + np.einsum("nij,nj->ni", Rb[a], step[:, 3:])
        with np.errstate(all="ignore"):
            uv_new, _, _ = _project_batch(camera, R_new, t_new, pts[a], None)
            err_new = _rms(uv_new, c[a])
        better = np.isfinite(err_new) & (err_new <= err[a])
        b = a[better]
        Rb[b], tb[b], err[b] = R_new[better], t_new[better], err_new[better]

    return Rb, tb, err


def _solve_batch(
    corners_px: np.ndarray, sizes: np.ndarray, camera: CameraModel, cfg: ObservationConfig
) -> _Solved:
    """Steps 1-4 of the module notes for N detections: corners (N,4,2) distorted px, sizes (N,)
    m. Rejected detections keep NaN poses and their reason; the rest have ``reason == ""``."""
    N = len(corners_px)
    corners_px = np.asarray(corners_px, dtype=np.float64).reshape(N, 4, 2)
    sizes = np.asarray(sizes, dtype=np.float64).reshape(N)
    out = _Solved(
        reason=np.full(N, "", dtype=object),
        T_cam_tag=np.full((N, 4, 4), np.nan),
        T_cam_tag_alt=np.full((N, 4, 4), np.nan),
        error_px=np.full(N, np.inf),
        error_alt_px=np.full(N, np.inf),
        covariance=np.full((N, 6, 6), np.nan),
        covariance_alt=np.full((N, 6, 6), np.nan),
    )
    reason = out.reason
    reason[_shoelace_area(corners_px) < cfg.min_tag_area_px] = REJECT_SMALL_AREA

    live = np.flatnonzero(reason == "")
    rvecs, tvecs = _ippe_solutions(corners_px[live], sizes[live], camera)
    solved = np.isfinite(rvecs[:, 0]).all(axis=1) & np.isfinite(tvecs[:, 0]).all(axis=1)
    reason[live[~solved]] = REJECT_PNP_FAILED
    live, rvecs, tvecs = live[solved], rvecs[solved], tvecs[solved]
    if len(live) == 0:
        return out
    c = corners_px[live]
    pts = _UNIT_CORNERS[None] * sizes[live, None, None]  # (M,4,3)

    R, t, err, has_alt = _ranked_solutions(camera, rvecs, tvecs, pts, c)
    Rb, tb = _refine_both(camera, R, t, err, pts, c)
    why = _rejections(Rb, tb, err, pts, cfg)
    cov, cov_alt = _covariances(camera, Rb, tb, R[:, 1], t[:, 1], err, has_alt, pts, why, cfg)
    reason[live] = why

    T = np.tile(np.eye(4), (len(live), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = Rb, tb
    T_alt = np.tile(np.eye(4), (len(live), 1, 1))
    T_alt[:, :3, :3], T_alt[:, :3, 3] = R[:, 1], t[:, 1]
    T_alt[~has_alt] = np.nan
    out.T_cam_tag[live], out.T_cam_tag_alt[live] = T, T_alt
    out.error_px[live], out.error_alt_px[live] = err[:, 0], np.where(has_alt, err[:, 1], np.inf)
    out.covariance[live] = cov
    out.covariance_alt[live] = cov_alt
    return out


def _ippe_solutions(
    corners_px: np.ndarray, sizes: np.ndarray, camera: CameraModel
) -> tuple[np.ndarray, np.ndarray]:
    """IPPE's solutions for L detections (corners (L,4,2) distorted px, sizes (L,) m): rvecs
    and tvecs (L,2,3) of ``T_cam_tag``, NaN where OpenCV gave fewer than two (or failed)."""
    undistorted = camera.undistort_pixels(corners_px.reshape(-1, 2)).reshape(-1, 4, 2)
    K = camera.K
    rvecs = np.full((len(corners_px), 2, 3), np.nan)
    tvecs = np.full((len(corners_px), 2, 3), np.nan)
    for j in range(len(corners_px)):
        try:
            n, rs, ts, _ = cv2.solvePnPGeneric(
                _UNIT_CORNERS * sizes[j], undistorted[j], K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE
            )
        except cv2.error:
            n = 0
        for k in range(min(n, 2)):
            rvecs[j, k] = np.asarray(rs[k]).reshape(3)
            tvecs[j, k] = np.asarray(ts[k]).reshape(3)
    return rvecs, tvecs


def _ranked_solutions(
    camera: CameraModel, rvecs: np.ndarray, tvecs: np.ndarray, pts: np.ndarray, c: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Both IPPE solutions of M detections scored in the detected (distorted) pixels ``c``
    (M,4,2) and ordered better first: R (M,2,3,3), t (M,2,3), RMS errors (M,2) px (inf: behind
    the camera or no alternative), and which detections have an alternative (M,)."""
    has_alt = np.isfinite(rvecs[:, 1]).all(axis=1) & np.isfinite(tvecs[:, 1]).all(axis=1)
    rvecs[~has_alt, 1], tvecs[~has_alt, 1] = rvecs[~has_alt, 0], tvecs[~has_alt, 0]
    M = len(rvecs)
    R = _so3_exp_batch(rvecs)  # (M,2,3,3)
    t = tvecs
    with np.errstate(all="ignore"):  # a solution behind the camera projects to NaN: scored inf
        uv, _, _ = _project_batch(
            camera, R.reshape(-1, 3, 3), t.reshape(-1, 3), np.repeat(pts, 2, axis=0), None
        )
        err = _rms(uv.reshape(M, 2, 4, 2), c[:, None])
    err = np.where(np.isfinite(err), err, np.inf)
    err[~has_alt, 1] = np.inf
    swap = (err[:, 1] < err[:, 0]).astype(int)
    order = np.stack([swap, 1 - swap], axis=1)
    rows = np.arange(M)[:, None]
    return R[rows, order], t[rows, order], err[rows, order], has_alt


def _refine_both(
    camera: CameraModel,
    R: np.ndarray,
    t: np.ndarray,
    err: np.ndarray,
    pts: np.ndarray,
    c: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton on both ranked solutions; the best's refined (R (M,3,3), t (M,3)) returned.

    Both are refined: the alternative is the measurement whenever a backend resolves an
    ambiguity in its favour, so it must be the least-squares pose of its basin too. Should the
    refined alternative fit better, the two change places. ``err`` (M,2) and the alternative
    ``R[:, 1]``, ``t[:, 1]`` are updated in place (``R[:, 0]`` keeps the unrefined best).
    """
    Rb, tb, err[:, 0] = _gauss_newton(
        camera, R[:, 0].copy(), t[:, 0].copy(), err[:, 0].copy(), pts, c
    )
    R_alt, t_alt, err[:, 1] = _gauss_newton(
        camera, R[:, 1].copy(), t[:, 1].copy(), err[:, 1].copy(), pts, c
    )
    swap = err[:, 1] < err[:, 0]
    Rb[swap], R_alt[swap] = R_alt[swap].copy(), Rb[swap].copy()
    tb[swap], t_alt[swap] = t_alt[swap].copy(), tb[swap].copy()
    err[swap] = err[swap][:, ::-1]
    R[:, 1], t[:, 1] = R_alt, t_alt
    return Rb, tb


def _rejections(
    Rb: np.ndarray, tb: np.ndarray, err: np.ndarray, pts: np.ndarray, cfg: ObservationConfig
) -> np.ndarray:
    """Why each of M best poses (``T_cam_tag`` as R (M,3,3), t (M,3)) is refused, "" if it is
    not: a corner behind the camera, the tag facing away, too steep a view, too large an error."""
    M = len(Rb)
    z = np.einsum("mj,mpj->mp", Rb[:, 2], pts) + tb[:, 2:3]
    why = np.full(M, "", dtype=object)
    why[~(z > 1e-9).all(axis=1)] = REJECT_BEHIND_CAMERA
    # The camera must be on the tag's front side: its centre, -R^T t in the tag frame, has z > 0.
    # Corners given in the mirrored order (another detector's winding) fit exactly with the tag
    # turned over; this is where they end.
    facing_away = np.einsum("mi,mi->m", Rb[:, :, 2], tb) >= 0.0
    why[(why == "") & facing_away] = REJECT_FACING_AWAY
    if cfg.min_view_angle_deg > 0:
        # angle between the line of sight (tag centre to camera) and the tag's plane
        sin_view = -np.einsum("mi,mi->m", Rb[:, :, 2], tb) / np.maximum(
            np.linalg.norm(tb, axis=1), 1e-12
        )
        steep = sin_view < np.sin(np.radians(cfg.min_view_angle_deg))
        why[(why == "") & steep] = REJECT_STEEP_VIEW
    why[(why == "") & ~(err[:, 0] <= cfg.max_reprojection_error_px)] = REJECT_REPROJECTION
    return why


def _covariances(
    camera: CameraModel,
    Rb: np.ndarray,
    tb: np.ndarray,
    R_alt: np.ndarray,
    t_alt: np.ndarray,
    err: np.ndarray,
    has_alt: np.ndarray,
    pts: np.ndarray,
    why: np.ndarray,
    cfg: ObservationConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """The right-tangent covariances (M,6,6) of the accepted best poses and of their
    alternatives where those are real poses (NaN elsewhere); a degenerate best pose is marked
    in ``why`` (in place)."""
    M = len(Rb)
    ok = np.flatnonzero(why == "")
    cov = np.full((M, 6, 6), np.nan)
    cov_alt = np.full((M, 6, 6), np.nan)
    if not len(ok):
        return cov, cov_alt
    C, well = _pose_covariance(camera, Rb[ok], tb[ok], pts[ok], cfg)
    cov[ok[well]] = C
    why[ok[~well]] = REJECT_DEGENERATE
    # The other solution's, where it is a real pose (in front, facing the camera, fitting
    # within max_reprojection_error_px): a backend may take it instead (the gate).
    z_alt = np.einsum("mj,mpj->mp", R_alt[:, 2], pts) + t_alt[:, 2:3]
    real = (
        has_alt
        & (z_alt > 1e-9).all(axis=1)
        & (np.einsum("mi,mi->m", R_alt[:, :, 2], t_alt) < 0.0)
        & (err[:, 1] <= cfg.max_reprojection_error_px)
        & (why == "")
    )
    alt = np.flatnonzero(real)
    if len(alt):
        C, well = _pose_covariance(camera, R_alt[alt], t_alt[alt], pts[alt], cfg)
        cov_alt[alt[well]] = C
    return cov, cov_alt


def _pose_covariance(
    camera: CameraModel, R: np.ndarray, t: np.ndarray, pts: np.ndarray, cfg: ObservationConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel noise through the reprojection Jacobian, floored: the covariances of the poses
    whose information matrix is well conditioned, and which those are (a singular or
    numerically singular one is a degenerate view)."""
    _, _, J = _project_batch(camera, R, t, pts, "right")
    assert J is not None
    info = np.einsum("nki,nkj->nij", J, J)
    well = np.isfinite(info).all(axis=(1, 2))
    well[well] = np.linalg.cond(info[well]) < 1e14
    floor = np.diag([cfg.min_sigma_rot**2] * 3 + [cfg.min_sigma_trans**2] * 3)
    C = cfg.pixel_sigma**2 * np.linalg.inv(info[well]) + floor
    return 0.5 * (C + np.swapaxes(C, 1, 2)), well


def _observation_fields(
    det: Detection, camera: CameraModel, tag_size: float, s: _Solved, i: int
) -> dict[str, object]:
    """The fields of detection ``i``'s :class:`Observation` (``Observation.many`` makes it)."""
    T_cam_tag = s.T_cam_tag[i]
    # T_robot_tag Exp(xi) = T_robot_cam (T_cam_tag Exp(xi)): a constant left factor does not
    # change the right (tag-frame) tangent, so the covariance carries over unchanged.
    T_robot_tag = camera.T_robot_cam @ T_cam_tag
    alt = s.T_cam_tag_alt[i]
    has_alt = bool(np.isfinite(alt).all())
    return {
        "frame": det.frame,
        "tag_id": det.tag_id,
        "camera": camera.name,
        "T_cam_tag": T_cam_tag,
        "T_robot_tag": T_robot_tag,
        "covariance": s.covariance[i],
        "reprojection_error_px": float(s.error_px[i]),
        "T_cam_tag_alt": alt if has_alt else None,
        "reprojection_error_alt_px": float(s.error_alt_px[i]) if has_alt else float("inf"),
        "tag_size": float(tag_size),
        "corners_px": det.corners_px,
        "covariance_alt": s.covariance_alt[i]
        if has_alt and np.isfinite(s.covariance_alt[i]).all()
        else None,
    }


def _build_observation(
    det: Detection, camera: CameraModel, tag_size: float, s: _Solved, i: int
) -> Observation:
    return Observation(**_observation_fields(det, camera, tag_size, s, i))  # type: ignore[arg-type]


def _ambiguous(row: dict[str, object], cfg: ObservationConfig) -> bool:
    """Whether an observation (its fields) is ambiguous: its two IPPE solutions reproject about
    equally well (ratio of errors >= ``cfg.ambiguity_ratio``) and the other one is a real pose
    (it has a covariance)."""
    if row["covariance_alt"] is None:
        return False
    alt = float(row["reprojection_error_alt_px"])  # type: ignore[arg-type]
    ratio = float(row["reprojection_error_px"]) / alt if np.isfinite(alt) and alt > 0 else 0.0  # type: ignore[arg-type]
    return ratio >= cfg.ambiguity_ratio


def _check_size(tag_id: int, tag_size: float) -> float:
    s = float(tag_size)
    if not np.isfinite(s) or s <= 0:
        raise ObservationError(
            f"tag {tag_id}: size is {s:g} m (zero or unknown); give it one: --tag-size, or "
            f"tags.size or tags.sizes: {{{tag_id}: <edge in m>}} in the config or the sequence.yaml"
        )
    return s


def observe_detection(
    det: Detection, camera: CameraModel, tag_size: float, cfg: ObservationConfig
) -> Observation | str:
    """The pose observation of one detection, or a short rejection reason (a ``REJECT_*`` string).

    ``tag_size`` is the edge of the black square (m). ``det.corners_px`` are distorted pixels in
    OpenCV's order (TL, TR, BR, BL). The Observation's covariance is in the right (tag-frame)
    tangent of ``T_cam_tag`` and equally of ``T_robot_tag``, [rot; trans]; see the module notes.
    A zero or non-finite ``tag_size`` is an :class:`ObservationError` naming the tag.
    """
    size = _check_size(det.tag_id, tag_size)
    s = _solve_batch(det.corners_px[None], np.array([size]), camera, cfg)
    if s.reason[0]:
        return str(s.reason[0])
    return _build_observation(det, camera, size, s, 0)


@dataclass
class ObservationResult:
    """Observations per frame (every frame of the sequence is a key) and rejection counts."""

    observations: dict[int, list[Observation]]
    rejected: dict[str, int] = field(default_factory=dict)

    @property
    def count(self) -> int:
        return sum(len(v) for v in self.observations.values())


def make_observations(
    detections: dict[int, list[Detection]], seq: Sequence, cfg: ObservationConfig
) -> ObservationResult:
    """Observe every detection with its camera (``Detection.camera``) and the tag sizes of
    ``seq.tags``.

    A tag whose size is zero or unknown is an :class:`ObservationError` naming it (raised before
    any work). Rejected detections are counted by reason in ``rejected``.
    """
    res = observe_frames(detections, seq, cfg)
    observations: dict[int, list[Observation]] = {f.index: [] for f in seq.frames}
    observations.update(res.observations)
    log_rejections(res, sum(len(v) for v in detections.values()))
    return ObservationResult(observations=observations, rejected=res.rejected)


def observe_frames(
    detections: dict[int, list[Detection]], seq: Sequence, cfg: ObservationConfig
) -> ObservationResult:
    """:func:`make_observations` of the frames of ``detections`` only (each a key), unlogged.

    The detections of one camera are solved in one batch; each detection's numbers do not
    depend on the batch it is in (tests/test_front_stream.py checks frame by frame against all
    at once), so a sequence observed in pieces, as the streamed front end does, gives the same
    observations bit for bit.
    """
    flat = [d for frame in sorted(detections) for d in detections[frame]]
    sizes_by_id: dict[int, float] = {}
    for tag_id in sorted({d.tag_id for d in flat}):
        sizes_by_id[tag_id] = _check_size(tag_id, seq.tags.size_of(tag_id))

    observations: dict[int, list[Observation]] = {frame: [] for frame in detections}
    rejected: dict[str, int] = {}
    by_camera: dict[str, list[Detection]] = {}
    for d in flat:
        by_camera.setdefault(d.camera, []).append(d)
    for cam_name in sorted(by_camera):
        dets = by_camera[cam_name]
        camera = seq.camera_for(cam_name)
        corners = np.stack([d.corners_px for d in dets])
        sizes = np.array([sizes_by_id[d.tag_id] for d in dets])
        s = _solve_batch(corners, sizes, camera, cfg)
        rows = []
        for i, det in enumerate(dets):
            why = str(s.reason[i])
            if why:
                rejected[why] = rejected.get(why, 0) + 1
                log.debug("frame %d, tag %d: observation rejected (%s)", det.frame, det.tag_id, why)
                continue
            row = _observation_fields(det, camera, sizes_by_id[det.tag_id], s, i)
            row["ambiguous"] = _ambiguous(row, cfg)
            rows.append(row)
        for o in Observation.many(rows):
            observations[o.frame].append(o)
    for obs in observations.values():
        obs.sort(key=lambda o: (o.tag_id, o.camera))
    return ObservationResult(observations=observations, rejected=rejected)


def log_rejections(res: ObservationResult, n_detections: int) -> None:
    """One info line: how many of ``n_detections`` were rejected, by reason."""
    if res.rejected:
        log.info(
            "%d of %d detections rejected: %s",
            n_detections - res.count,
            n_detections,
            ", ".join(f"{k} {v}" for k, v in sorted(res.rejected.items())),
        )


def corner_residuals(
    detections: Iterable[tuple[int, list[Detection]]],
    seq: Sequence,
    T_world_robot: dict[int, np.ndarray],
    tags: dict[int, tuple[np.ndarray, float]],
    T_robot_cam: dict[str, np.ndarray] | None = None,
    inverse: Callable[[np.ndarray], np.ndarray] = np.linalg.inv,
) -> list[tuple[Detection, np.ndarray]]:
    """``(detection, detected - projected corners (4,2) px)`` of every detection whose frame and
    tag were estimated and whose four corners are in front of the camera, in the order of
    ``detections`` (frame, detections) pairs. Projected through
    ``T_cam_tag = inverse(T_robot_cam) inverse(T_world_robot) T_world_tag`` (``T_robot_cam``:
    the run's estimate by camera name, else the camera's own); ``tags``: id -> (T_world_tag,
    size). All the detections of a camera are projected at once; the numbers are those of one
    detection at a time (the same products and inverses, tests/test_front_stream.py)."""
    chosen: list[tuple[Detection, np.ndarray]] = []  # with their frame's inverse(T_world_robot)
    inverses: dict[int, np.ndarray] = {}
    for frame, dets in detections:
        T_wr = T_world_robot.get(frame)
        if T_wr is None:
            continue
        for d in dets:
            if d.tag_id in tags:
                if frame not in inverses:
                    inverses[frame] = inverse(T_wr)
                chosen.append((d, inverses[frame]))
    by_camera: dict[str, list[int]] = {}
    for k, (d, _) in enumerate(chosen):
        by_camera.setdefault(d.camera, []).append(k)
    residual = np.full((len(chosen), 4, 2), np.nan)
    in_front = np.zeros(len(chosen), dtype=bool)
    for name, ks in by_camera.items():
        cam = seq.camera_for(name)
        T_rc = (T_robot_cam or {}).get(cam.name, cam.T_robot_cam)
        T_rw = np.stack([chosen[k][1] for k in ks])
        T_wt = np.stack([tags[chosen[k][0].tag_id][0] for k in ks])
        sizes = np.array([float(tags[chosen[k][0].tag_id][1]) for k in ks])
        T_ct = inverse(T_rc) @ T_rw @ T_wt
        corners = _UNIT_CORNERS[None] * sizes[:, None, None]
        p = corners @ np.swapaxes(T_ct[:, :3, :3], 1, 2) + T_ct[:, None, :3, 3]
        uv, front = cam.project(p.reshape(-1, 3))
        detected = np.stack([chosen[k][0].corners_px for k in ks])
        residual[ks] = uv.reshape(-1, 4, 2) - detected
        in_front[ks] = front.reshape(-1, 4).all(axis=1)
    return [(chosen[k][0], residual[k]) for k in np.flatnonzero(in_front)]


def map_reprojection_error(
    detections: dict[int, list[Detection]],
    seq: Sequence,
    T_world_robot: dict[int, np.ndarray],
    tags: dict[int, tuple[np.ndarray, float]],
) -> dict[str, float | int | None]:
    """How well the final map and trajectory explain the detected corners: every corner of every
    detection whose frame and tag were estimated, projected through
    ``T_cam_tag = T_robot_cam^-1 T_world_robot^-1 T_world_tag``; the pixel distance's RMS,
    median, 95th percentile and max. ``tags``: id -> (T_world_tag, size)."""
    found = corner_residuals(detections.items(), seq, T_world_robot, tags)
    if not found:
        return {"corners": 0, "rms_px": None, "median_px": None, "p95_px": None, "max_px": None}
    e = np.linalg.norm(np.concatenate([r for _, r in found]), axis=1)
    return {
        "corners": int(e.size),
        "rms_px": float(np.sqrt(np.mean(e**2))),
        "median_px": float(np.median(e)),
        "p95_px": float(np.percentile(e, 95)),
        "max_px": float(e.max()),
    }
