"""Corner-reprojection refinement: the graph re-solved with each detection's 4 corners.

The pose model (``backend.factor_model: pose``) turns each detection into one
``BetweenFactorPose3(x_frame, l_tag, T_robot_tag)`` whose 6x6 covariance is the first-order image
of the pixel noise (:mod:`tagslam.detection.observe`). That is exact only to first order and at the
measured pose; TagSLAM (Pfrommer & Daniilidis 2019) puts the corners themselves in the graph.
``factor_model: corners`` does the same after the backend's own solve, as a refinement:

* the observation factors (``BetweenFactorPose3`` between an ``x`` and an ``l`` key) are taken
  out of the backend's graph, everything else (anchor and known-tag priors, odometry) stays;
* each detection contributes its 8 corner residuals ``r = pi(T_cam_tag p_i) - c_i`` (px, through
  the camera's distortion model), ``T_cam_tag = T_robot_cam^-1 T_world_robot^-1 T_world_tag``,
  ``p_i`` the tag-frame corners (TL, TR, BR, BL = (-s/2, s/2), (s/2, s/2), (s/2, -s/2),
  (-s/2, -s/2)), with isotropic noise ``observation.pixel_sigma``;
* Levenberg-Marquardt from the backend's estimate: each iteration computes every residual and
  its two 8x6 Jacobians in numpy, vectorised over the detections, and hands GTSAM's sparse
  multifrontal solver ``kept.linearize(values)`` plus one ``JacobianFactor(x, A_x, l, A_l, b)``
  per detection and a ``sqrt(lambda) I`` damping factor per variable; the step is retracted
  with ``Values.retract`` (``T Exp(xi)``, xi = [rot; trans] in the body frame, GTSAM's tangent).

Jacobians, right perturbations ``T_world_robot Exp(xi_x)`` and ``T_world_tag Exp(xi_l)``, with
``p_r = T_robot_tag p`` (robot frame) and ``p_c = T_cam_robot p_r`` (camera frame)::

    dp_c/dxi_l = R_cam_tag [-[p]x, I]        dp_c/dxi_x = R_cam_robot [[p_r]x, -I]

(from ``Exp(xi) q ~ q + omega x q + v``), chained with ``d pi / d p_c`` (pinhole, then
``CameraModel.distortion_jacobian``).

The robust kernel (``backend.robust_kernel``/``robust_param``) acts on each whitened pixel
coordinate by iteratively reweighted least squares: one coordinate is one Gaussian measurement,
so ``huber`` at 1.345 keeps its 95 % efficiency (on a corner's 2D norm, or on a detection's 8D
one, the same threshold would down-weight most clean corners). Steps are accepted on the total
cost (kept graph error plus the kernel's ``rho`` summed over the coordinates).

Tag covariances are the marginals of the final linear system (the corner factors are not
nonlinear GTSAM factors, so ``gtsam.Marginals`` takes that ``GaussianFactorGraph``); like the
pose model's they are 6x6 in the right tangent of ``T_world_tag``, [rot; trans].
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np

from tagslam.backends.camera_factors import camera_factor_keys
from tagslam.backends.factors import L, X, explain_gtsam_error, observation_factor_keys
from tagslam.backends.graph_end import sample_frames
from tagslam.backends.wiggle import add_wiggle, without
from tagslam.core.camera import CameraModel
from tagslam.core.config import BackendConfig, Config
from tagslam.core.errors import ConfigError, GraphError
from tagslam.core.geometry import (
    adjoint,
    inv_T_batch,
    mean_pose,
    retract,
    rotation_angle,
    skew_batch,
)
from tagslam.core.records import Detection, Observation

log = logging.getLogger(__name__)

FACTOR_MODELS = ("pose", "corners")

# Tag-frame corners of a tag of edge 1 m in detection order (TL, TR, BR, BL), as observe.py.
_UNIT_CORNERS = np.array([[-0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [0.5, -0.5, 0.0], [-0.5, -0.5, 0.0]])
_MIN_DEPTH_M = 1e-6
_LAMBDA_INITIAL = 1e-5  # GTSAM's LevenbergMarquardtParams defaults (whitened units)
_LAMBDA_MIN = 1e-9
_LAMBDA_MAX = 1e10
# the corner refinement's steps count towards convergence once this little damped
# (:func:`_levenberg_marquardt`): the 300-tag corridor reaches 1e-9 when let run
_SETTLED_LAMBDA = 1e-6


@dataclass
class CornerSet:
    """N detections as arrays: what the corner residuals of one graph need.

    ``x_keys``/``l_keys`` (N,) are the gtsam keys of each detection's robot pose and tag;
    ``camera_index`` (N,) indexes ``cameras`` and ``T_cam_robot`` (C,4,4); ``points_tag``
    (N,4,3) the tag-frame corners (m); ``corners_px`` (N,4,2) the detected distorted pixels;
    ``c_keys`` (N,) the key of the detection's camera where its extrinsic is a variable (a
    camera being calibrated, :mod:`~tagslam.backends.camera_factors`), else -1.
    """

    x_keys: np.ndarray
    l_keys: np.ndarray
    camera_index: np.ndarray
    points_tag: np.ndarray
    corners_px: np.ndarray
    cameras: list[CameraModel]
    T_cam_robot: np.ndarray
    observations: tuple[Observation, ...] = ()  # each detection's, when known (the mirror check)
    c_keys: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.x_keys)


@dataclass
class CornerRefinement:
    """What :func:`refine_with_corners` returns.

    ``values``: the refined estimate (every variable of the input); ``error``: the final total
    cost (kept factors' error plus the corners' robust cost, whitened: not comparable with the
    pose model's graph error); ``info``: what happened (iterations, costs, corner RMS before and
    after, time); ``marginal_covariance(key)`` the 6x6 marginal in the right tangent of that
    variable, [rot; trans] (raises RuntimeError where GTSAM cannot compute one).
    """

    values: gtsam.Values
    error: float
    info: dict = field(default_factory=dict)
    marginal_covariance: Callable[[int], np.ndarray] | None = None
    used: frozenset[tuple[int, str, int]] = frozenset()  # (frame, camera, tag) of cs solved
    # for a solve that adds to it (backends/graph_joint.py, :func:`map_problem`): the problem
    # solved and its solution with every variable (a flexing camera's per-frame ones too)
    problem: _Problem | None = None
    solved: gtsam.Values | None = None


def detections_of(cs: CornerSet) -> frozenset[tuple[int, str, int]]:
    """(frame, camera name, tag id) of each detection of ``cs`` (``x_f``, ``l_t`` keys)."""
    return frozenset(
        (
            int(gtsam.Symbol(int(x)).index()),
            cs.cameras[int(c)].name,
            int(gtsam.Symbol(int(t)).index()),
        )
        for x, t, c in zip(cs.x_keys, cs.l_keys, cs.camera_index, strict=True)
    )


# --- geometry, vectorised over detections ----------------------------------------------------


def corner_residuals(
    cs: CornerSet,
    T_world_robot: np.ndarray,
    T_world_tag: np.ndarray,
    jacobians: bool = True,
    T_cam_robot: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Corner residuals of every detection and their Jacobians (see the module notes).

    ``T_world_robot``/``T_world_tag`` (N,4,4) are each detection's robot pose and tag pose.
    Returns ``r`` (N,8) = predicted - detected pixels (u0, v0, ..., u3, v3), ``valid`` (N,) (all
    four corners in front of the camera; ``r`` is NaN elsewhere) and, with ``jacobians``,
    ``A_x``, ``A_l`` (N,8,6): dr/dxi for ``T_world_robot Exp(xi)`` and ``T_world_tag Exp(xi)``,
    xi = [rot; trans]. ``T_cam_robot`` (N,4,4), if given, is each detection's camera extrinsic
    (a calibrated camera's current estimate), else its camera's fixed one. For a right
    perturbation of ``T_robot_cam`` the Jacobian is ``A_x Ad(T_robot_cam)`` (``X Exp(xi) C =
    X C Exp(Ad(C^-1) xi)``), which :class:`_Problem` forms.
    """
    N = len(cs)
    T_robot_tag = inv_T_batch(T_world_robot) @ T_world_tag
    T_cr = cs.T_cam_robot[cs.camera_index] if T_cam_robot is None else T_cam_robot  # (N,4,4)
    p = cs.points_tag
    p_r = p @ np.swapaxes(T_robot_tag[:, :3, :3], 1, 2) + T_robot_tag[:, None, :3, 3]  # (N,4,3)
    p_c = p_r @ np.swapaxes(T_cr[:, :3, :3], 1, 2) + T_cr[:, None, :3, 3]
    z = p_c[..., 2]
    valid = (z > _MIN_DEPTH_M).all(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_z = np.where(z > _MIN_DEPTH_M, 1.0 / z, np.nan)
    xy = p_c[..., :2] * inv_z[..., None]  # (N,4,2) normalised
    uv = np.full((N, 4, 2), np.nan)
    Jd = np.full((N, 4, 2, 2), np.nan) if jacobians else None
    for c, cam in enumerate(cs.cameras):  # the distortion model is per camera
        idx = np.flatnonzero((cs.camera_index == c) & valid)
        if len(idx) == 0:
            continue
        flat = xy[idx].reshape(-1, 2)
        xy_d = cam.distort_normalized(flat).reshape(-1, 4, 2)
        uv[idx] = xy_d * np.array([cam.fx, cam.fy]) + np.array([cam.cx, cam.cy])
        if Jd is not None:
            Jd[idx] = np.array([cam.fx, cam.fy])[:, None] * cam.distortion_jacobian(flat).reshape(
                -1, 4, 2, 2
            )
    r = (uv - cs.corners_px).reshape(N, 8)
    if not jacobians or Jd is None:
        return r, valid, None, None
    # d(normalised)/d(p_c), the pinhole: [[1/z, 0, -x/z], [0, 1/z, -y/z]]
    dn_dp = np.zeros((N, 4, 2, 3))
    dn_dp[..., 0, 0] = inv_z
    dn_dp[..., 1, 1] = inv_z
    dn_dp[..., 0, 2] = -xy[..., 0] * inv_z
    dn_dp[..., 1, 2] = -xy[..., 1] * inv_z
    duv_dpc = Jd @ dn_dp  # (N,4,2,3); Jd already holds the focal lengths
    R_cr = T_cr[:, None, :3, :3]
    R_ct = (T_cr[:, :3, :3] @ T_robot_tag[:, :3, :3])[:, None]
    dpc_dl = np.empty((N, 4, 3, 6))
    dpc_dl[..., :3] = -R_ct @ skew_batch(p)
    dpc_dl[..., 3:] = R_ct
    dpc_dx = np.empty((N, 4, 3, 6))
    dpc_dx[..., :3] = R_cr @ skew_batch(p_r)
    dpc_dx[..., 3:] = -R_cr
    A_x = (duv_dpc @ dpc_dx).reshape(N, 8, 6)
    A_l = (duv_dpc @ dpc_dl).reshape(N, 8, 6)
    return r, valid, A_x, A_l


def robust_weights(e: np.ndarray, kernel: str, k: float) -> tuple[np.ndarray, np.ndarray]:
    """IRLS weights ``w = rho'(e)/e`` and costs ``rho(e)`` of whitened residuals ``e``.

    ``rho`` as GTSAM's mEstimators define it (``e^2/2`` for ``none``), so that the corners' cost
    adds to ``NonlinearFactorGraph.error`` on the same scale.
    """
    a = np.abs(e)
    if kernel == "none":
        return np.ones_like(e), 0.5 * e * e
    if kernel == "huber":
        inl = a <= k
        w = np.where(inl, 1.0, k / np.maximum(a, 1e-300))
        return w, np.where(inl, 0.5 * e * e, k * a - 0.5 * k * k)
    if kernel == "cauchy":
        q = (e / k) ** 2
        return 1.0 / (1.0 + q), 0.5 * k * k * np.log1p(q)
    if kernel == "tukey":
        inl = a <= k
        q = (e / k) ** 2
        w = np.where(inl, (1.0 - q) ** 2, 0.0)
        return w, np.where(inl, k * k / 6.0 * (1.0 - (1.0 - q) ** 3), k * k / 6.0)
    if kernel == "geman_mcclure":
        c2 = k * k
        return c2 * c2 / (c2 + e * e) ** 2, 0.5 * c2 * e * e / (c2 + e * e)
    raise GraphError(f"backend.robust_kernel: '{kernel}' is not supported by the corner refinement")


# --- the graph -------------------------------------------------------------------------------


def _camera_for(cameras: Mapping[str, CameraModel], name: str) -> CameraModel | None:
    if name in cameras:
        return cameras[name]
    if not name and cameras:  # "" is the sequence's first camera
        return next(iter(cameras.values()))
    return None


def _same(T: np.ndarray | None, measured: np.ndarray) -> bool:
    return T is not None and float(np.abs(T - measured).max()) < 1e-6


def _take_match(candidates: list[Observation], measured: np.ndarray) -> Observation | None:
    """The first of ``candidates`` whose ``T_robot_tag`` (or its other IPPE solution) is the
    factor's ``measured``, taken out of the list; None if none is."""
    for j, o in enumerate(candidates):  # the other solution formed only where needed
        if _same(o.T_robot_tag, measured) or (
            o.T_cam_tag_alt is not None and _same(o.T_robot_tag_alt, measured)
        ):
            return candidates.pop(j)
    return None


def split_graph(
    graph: gtsam.NonlinearFactorGraph,
    observations: Iterable[Observation],
    cameras: Mapping[str, CameraModel],
    camera_keys: Mapping[int, str] | None = None,
) -> tuple[gtsam.NonlinearFactorGraph, CornerSet, int]:
    """The graph without the observation factors that corners replace, and those corners.

    Each ``BetweenFactorPose3(x_f, l_t)`` is matched to the observation of frame f and tag t
    whose ``T_robot_tag`` (or its other IPPE solution: the backend may have flipped it) is the
    factor's measurement; a factor with no such observation, no corners or no camera model
    stays as it is. A calibrated camera's factor ``(x_f, c_k, l_t)`` is matched to the
    observation of frame f and tag t by that camera (``camera_keys``: c key -> camera name).
    Returns (kept graph, corners, number of pose factors kept).
    """
    by_pair: dict[tuple[int, int], list[Observation]] = {}
    for o in observations:
        by_pair.setdefault((o.frame, o.tag_id), []).append(o)
    cam_list: list[CameraModel] = []
    cam_index: dict[str, int] = {}
    kept = gtsam.NonlinearFactorGraph()
    x_keys, l_keys, c_keys, cams, pts, corners = [], [], [], [], [], []
    matched: list[Observation] = []
    n_pose_kept = 0
    for i in range(graph.size()):
        f = graph.at(i)
        if f is None:
            continue
        xl = observation_factor_keys(f)
        xcl = camera_factor_keys(f) if xl is None and camera_keys else None
        if xcl is not None and camera_keys is not None and xcl[1] in camera_keys:
            x_key, c_key, l_key = xcl
            pair = (int(gtsam.Symbol(x_key).index()), int(gtsam.Symbol(l_key).index()))
            m = _take_camera(by_pair.get(pair, []), camera_keys[c_key])
        elif xl is None or not isinstance(f, gtsam.BetweenFactorPose3):
            kept.add(f)
            continue
        else:
            x_key, l_key = xl
            c_key = -1
            pair = (int(gtsam.Symbol(x_key).index()), int(gtsam.Symbol(l_key).index()))
            m = _take_match(by_pair.get(pair, []), f.measured().matrix())
        cam = _camera_for(cameras, m.camera) if m is not None else None
        if m is None or m.corners_px is None or cam is None or not m.tag_size > 0:
            kept.add(f)
            n_pose_kept += 1
            continue
        if cam.name not in cam_index:
            cam_index[cam.name] = len(cam_list)
            cam_list.append(cam)
        x_keys.append(x_key)
        l_keys.append(l_key)
        c_keys.append(c_key)
        cams.append(cam_index[cam.name])
        pts.append(_UNIT_CORNERS * m.tag_size)
        corners.append(np.asarray(m.corners_px, dtype=np.float64).reshape(4, 2))
        matched.append(m)
    T_cam_robot = np.array([np.linalg.inv(c.T_robot_cam) for c in cam_list]).reshape(-1, 4, 4)
    cs = CornerSet(
        x_keys=np.array(x_keys, dtype=np.int64),
        l_keys=np.array(l_keys, dtype=np.int64),
        camera_index=np.array(cams, dtype=np.int64),
        points_tag=np.array(pts).reshape(-1, 4, 3),
        corners_px=np.array(corners).reshape(-1, 4, 2),
        cameras=cam_list,
        T_cam_robot=T_cam_robot,
        observations=tuple(matched),
        c_keys=np.array(c_keys, dtype=np.int64),
    )
    return kept, cs, n_pose_kept


def _take_camera(candidates: list[Observation], camera: str) -> Observation | None:
    """The first of ``candidates`` made by ``camera``, taken out of the list."""
    for j, o in enumerate(candidates):
        if o.camera == camera:
            return candidates.pop(j)
    return None


def _subset(cs: CornerSet, keep: np.ndarray) -> CornerSet:
    n = len(cs.observations)  # the first n detections' (small tags' corners come after)
    obs = tuple(cs.observations[int(i)] for i in np.flatnonzero(keep) if i < n)
    return CornerSet(
        cs.x_keys[keep],
        cs.l_keys[keep],
        cs.camera_index[keep],
        cs.points_tag[keep],
        cs.corners_px[keep],
        cs.cameras,
        cs.T_cam_robot,
        obs,
        cs.c_keys[keep] if cs.c_keys is not None else None,
    )


class _Problem:
    """The kept nonlinear factors plus the corner residuals, at a linearisation point."""

    def __init__(
        self,
        kept: gtsam.NonlinearFactorGraph,
        cs: CornerSet,
        pixel_sigma: float,
        kernel: str,
        k: float,
    ) -> None:
        self.kept, self.cs, self.sigma, self.kernel, self.k = kept, cs, pixel_sigma, kernel, k
        c_keys = cs.c_keys if cs.c_keys is not None else np.full(len(cs), -1, dtype=np.int64)
        self.c_keys = c_keys
        self.has_c = c_keys >= 0  # (N,) detections of a calibrated camera
        keys = np.unique(np.concatenate([cs.x_keys, cs.l_keys, c_keys[self.has_c]]))
        self.keys = keys
        pos = {int(key): i for i, key in enumerate(keys)}
        self.xi = np.array([pos[int(k_)] for k_ in cs.x_keys], dtype=np.int64)
        self.li = np.array([pos[int(k_)] for k_ in cs.l_keys], dtype=np.int64)
        self.ci = np.array([pos.get(int(k_), -1) for k_ in c_keys], dtype=np.int64)
        self.unit8 = gtsam.noiseModel.Unit.Create(8)
        self._rows: np.ndarray | None = None

    def poses(self, values: gtsam.Values) -> np.ndarray:
        """(K,4,4) poses of ``self.keys``, read in one call (``extractPose3``: rows of R row-major
        then t, in ``values.keys()`` order, which is sorted) where every value is a Pose3."""
        P = gtsam.utilities.extractPose3(values)
        if self._rows is None:
            all_keys = np.array(values.keys(), dtype=np.int64)
            ok = len(P) == len(all_keys) and bool(np.all(np.diff(all_keys) > 0))
            self._rows = (
                np.searchsorted(all_keys, self.keys) if ok else np.array([], dtype=np.int64)
            )
        if len(self._rows) != len(self.keys):  # other value types present: one by one
            return np.array([values.atPose3(int(k)).matrix() for k in self.keys]).reshape(-1, 4, 4)
        P = P[self._rows]
        T = np.zeros((len(P), 4, 4))
        T[:, :3, :3] = P[:, :9].reshape(-1, 3, 3)
        T[:, :3, 3] = P[:, 9:]
        T[:, 3, 3] = 1.0
        return T

    def cam_robot(self, T: np.ndarray) -> np.ndarray | None:
        """(N,4,4) ``T_cam_robot`` of every detection at the poses ``T`` of ``self.keys`` (None:
        no calibrated camera, each camera's fixed one)."""
        if not self.has_c.any():
            return None
        out = self.cs.T_cam_robot[self.cs.camera_index].copy()
        out[self.has_c] = inv_T_batch(T[self.ci[self.has_c]])
        return out

    def corner_cost(self, values: gtsam.Values) -> tuple[float, np.ndarray]:
        """The corners' robust cost and the raw residuals (N,8) px; inf if one goes behind."""
        T = self.poses(values)
        r, valid, _, _ = corner_residuals(
            self.cs, T[self.xi], T[self.li], jacobians=False, T_cam_robot=self.cam_robot(T)
        )
        if not valid.all():
            return float("inf"), r
        _, rho = robust_weights(r / self.sigma, self.kernel, self.k)
        return float(rho.sum()), r

    def cost(self, values: gtsam.Values) -> float:
        return float(self.kept.error(values)) + self.corner_cost(values)[0]

    def linearize(self, values: gtsam.Values) -> gtsam.GaussianFactorGraph:
        """``kept.linearize(values)`` plus one whitened, reweighted JacobianFactor per detection."""
        lin = self.kept.linearize(values)
        T = self.poses(values)
        r, _, A_x, A_l = corner_residuals(
            self.cs, T[self.xi], T[self.li], jacobians=True, T_cam_robot=self.cam_robot(T)
        )
        assert A_x is not None and A_l is not None
        e = r / self.sigma
        w, _ = robust_weights(e, self.kernel, self.k)
        s = np.sqrt(w) / self.sigma  # (N,8): whitening and IRLS weight of each row
        A_x = A_x * s[..., None]
        A_l = A_l * s[..., None]
        b = -r * s  # JacobianFactor error is A dx - b, and the residual is r + A dx
        unit, xk, lk = self.unit8, self.cs.x_keys.tolist(), self.cs.l_keys.tolist()
        ck = self.c_keys.tolist()
        for n in range(len(self.cs)):  # constructing the factors; the maths above is vectorised
            if ck[n] >= 0:  # a calibrated camera: its extrinsic's Jacobian is A_x Ad(T_robot_cam)
                A_c = A_x[n] @ adjoint(T[self.ci[n]])
                lin.push_back(
                    gtsam.JacobianFactor(xk[n], A_x[n], ck[n], A_c, lk[n], A_l[n], b[n], unit)
                )
                continue
            lin.push_back(gtsam.JacobianFactor(xk[n], A_x[n], lk[n], A_l[n], b[n], unit))
        return lin


def _damped(
    lin: gtsam.GaussianFactorGraph, keys: Iterable[int], lam: float
) -> gtsam.GaussianFactorGraph:
    """``lin`` plus ``sqrt(lam) I`` on every variable (Levenberg-Marquardt's damping)."""
    g = lin.clone()
    A = np.sqrt(lam) * np.eye(6)
    zero = np.zeros(6)
    unit = gtsam.noiseModel.Unit.Create(6)
    for key in keys:
        g.push_back(gtsam.JacobianFactor(int(key), A, zero, unit))
    return g


def _rms(r: np.ndarray) -> float | None:
    """RMS corner error (px per corner, as observe.py's), over finite residuals."""
    d = np.linalg.norm(r.reshape(-1, 2), axis=1)
    d = d[np.isfinite(d)]
    return float(np.sqrt(np.mean(d**2))) if d.size else None


def _levenberg_marquardt(
    prob: _Problem,
    values: gtsam.Values,
    cost: float,
    all_keys: list[int],
    b: BackendConfig,
    info: dict,
    settled_lambda: float = _LAMBDA_MAX,
) -> tuple[gtsam.Values, float, bool, float]:
    """Levenberg-Marquardt as GTSAM's (lambda I, from 1e-5, x10 per rejected step, /10 per
    accepted one). Some damping is needed even where Gauss-Newton would converge: undamped, the
    weakly constrained directions of a long corridor make its steps overshoot. A relative
    decrease under ``backend.corners_relative_tolerance`` ends it only for a step taken with
    lambda at most ``settled_lambda``: a heavily damped step is small because of the damping,
    not because the minimum is near (the 300-tag corridor stopped at lambda 1e-2, its bend left
    in; ``tests/test_solve.py::test_a_damped_small_step_does_not_end_the_refinement``)."""
    lam = _LAMBDA_INITIAL
    ordering = None
    converged = False
    try:
        for it in range(b.corners_max_iterations):
            lin = prob.linearize(values)
            if ordering is None:
                ordering = gtsam.Ordering.ColamdGaussianFactorGraph(lin)
            accepted = False
            while lam <= _LAMBDA_MAX:
                try:
                    delta = _damped(lin, all_keys, lam).optimize(ordering)
                except RuntimeError:  # too little damping for a poorly conditioned system
                    lam *= 10.0
                    continue
                trial = values.retract(delta)
                new_cost = prob.cost(trial)
                if np.isfinite(new_cost) and new_cost <= cost:
                    accepted = True
                    break
                lam *= 10.0
            info["iterations"] = info.get("iterations", 0) + 1
            if not accepted:
                converged = True  # no step lowers the cost: at the minimum to machine precision
                break
            rel = (cost - new_cost) / max(cost, 1e-300)
            log.debug(
                "corner refinement: iteration %d, cost %.6g -> %.6g, lambda %.3g",
                it + 1,
                cost,
                new_cost,
                lam,
            )
            values, cost = trial, new_cost
            settled = lam <= settled_lambda
            lam = max(lam / 10.0, _LAMBDA_MIN)
            if rel < b.corners_relative_tolerance and settled:
                converged = True
                break
    except RuntimeError as exc:
        raise explain_gtsam_error(exc) from None
    return values, cost, converged, lam


# the same iteration for another problem with cost() and linearize() (backends/graph_bodies.py),
# and its marginals (backends/graph_joint.py)
levenberg_marquardt = _levenberg_marquardt
corner_rms_px = _rms

MIRROR_MIN_DETECTIONS = 6
MIRROR_MIN_DEG = 5.0
# how much better (whitened cost, a log-likelihood ratio) the mirror must fit to turn a tag: a
# frontal tag fits both poses alike, and a gain of 0.1 turned a dozen loop tags for nothing
MIRROR_MIN_GAIN = 5.0
_MIRROR_GN_STEPS = 5


def _turn_mirrored_tags(
    prob: _Problem, values: gtsam.Values
) -> tuple[gtsam.Values, list[int]] | None:
    """Tags that fit their corners better turned over, with the values so changed (None: none).

    A small or frontal tag fits its corners about as well in both planar poses (the IPPE
    ambiguity), so the map can settle in the wrong one: its sightings agree with each other
    there and nothing pulls it out, since the cost has a minimum in each (seen: a room tag 24
    degrees off with 68 detections, its marginal claiming half a degree). For each tag with
    ``MIRROR_MIN_DETECTIONS`` or more, the mirror is the mean of the tag poses its detections'
    *other* IPPE solutions give from the robot poses found (the one farther from the tag's
    estimate); the tag alone is refined there by Gauss-Newton on its corners, robot poses held,
    and it is turned over when that fits its corners better than where it is by
    ``MIRROR_MIN_GAIN``.
    """

    cs = prob.cs
    if not cs.observations:
        return None
    T = prob.poses(values)
    T_x, T_l = T[prob.xi], T[prob.li]
    T_cr = prob.cam_robot(T)
    other, has_alt = _other_tag_poses(cs.observations, T_x, T_l)
    out = None
    turned = []
    for key in np.unique(cs.l_keys):
        idx = np.flatnonzero(cs.l_keys == key)
        if len(idx) < MIRROR_MIN_DETECTIONS:
            continue
        T_tag = T_l[idx[0]]
        idx_obs = idx[idx < len(has_alt)]  # the others: small tags' corners, no observation
        with_alt = idx_obs[has_alt[idx_obs]]
        if len(with_alt) < MIRROR_MIN_DETECTIONS:
            continue
        M = mean_pose(list(other[with_alt]))
        if np.degrees(rotation_angle(M[:3, :3].T @ T_tag[:3, :3])) < MIRROR_MIN_DEG:
            continue
        sub = _subset(cs, cs.l_keys == key)
        cr = T_cr[idx] if T_cr is not None else None
        here = _tag_cost(prob, sub, T_x[idx], T_tag, cr)
        for _ in range(_MIRROR_GN_STEPS):
            M = _tag_step(prob, sub, T_x[idx], M, retract, cr)
        there = _tag_cost(prob, sub, T_x[idx], M, cr)
        if there < here - MIRROR_MIN_GAIN:
            if out is None:
                out = gtsam.Values(values)
            out.update(int(key), gtsam.Pose3(M))
            turned.append(int(gtsam.Symbol(int(key)).index()))
            log.info(
                "tag %d turned over: its corners fit the other planar pose better "
                "(cost %.1f -> %.1f)",
                turned[-1],
                here,
                there,
            )
    return (out, turned) if out is not None else None


def _other_tag_poses(
    observations: Sequence[Observation], T_x: np.ndarray, T_l: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """For the first ``len(observations)`` detections (the others are small tags' corners, no
    observation of them): the tag pose each observation's IPPE solution farther in rotation
    from the tag's estimate ``T_l`` gives from its robot pose ``T_x`` (n,4,4), and whether the
    observation has two solutions (n,); for :func:`_turn_mirrored_tags`, in one batch."""
    n = len(observations)
    has_alt = np.array([o.T_cam_tag_alt is not None for o in observations], dtype=bool)
    other = np.zeros((n, 4, 4))
    k = np.flatnonzero(has_alt)
    if not len(k):
        return other, has_alt
    obs = [observations[int(i)] for i in k]
    T_rt = np.array([o.T_robot_tag for o in obs])
    T_ct = np.array([o.T_cam_tag for o in obs])
    T_ct_alt = np.array([o.T_cam_tag_alt for o in obs])
    a = T_x[k] @ T_rt
    b = T_x[k] @ (T_rt @ np.linalg.inv(T_ct) @ T_ct_alt)  # Observation.T_robot_tag_alt
    R_tag = T_l[k, :3, :3]
    da = _angles(np.swapaxes(a[:, :3, :3], 1, 2) @ R_tag)
    db = _angles(np.swapaxes(b[:, :3, :3], 1, 2) @ R_tag)
    other[k] = np.where((db > da)[:, None, None], b, a)
    return other, has_alt


def _angles(R: np.ndarray) -> np.ndarray:
    """:func:`~tagslam.core.geometry.rotation_angle` of rotations (n,3,3)."""
    vee = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    return np.arctan2(0.5 * np.linalg.norm(vee, axis=1), 0.5 * (np.trace(R, axis1=1, axis2=2) - 1))


def _tag_cost(
    prob: _Problem,
    sub: CornerSet,
    T_x: np.ndarray,
    T_tag: np.ndarray,
    T_cr: np.ndarray | None = None,
) -> float:
    r, valid, _, _ = corner_residuals(
        sub, T_x, np.broadcast_to(T_tag, T_x.shape), jacobians=False, T_cam_robot=T_cr
    )
    if not valid.all():
        return float("inf")
    return float(robust_weights(r / prob.sigma, prob.kernel, prob.k)[1].sum())


def _tag_step(
    prob: _Problem,
    sub: CornerSet,
    T_x: np.ndarray,
    T_tag: np.ndarray,
    retract: Callable[[np.ndarray, np.ndarray], np.ndarray],
    T_cr: np.ndarray | None = None,
) -> np.ndarray:
    """One Gauss-Newton step of one tag's pose on its corners, the robot poses held."""
    r, valid, _, A_l = corner_residuals(
        sub, T_x, np.broadcast_to(T_tag, T_x.shape).copy(), jacobians=True, T_cam_robot=T_cr
    )
    if not valid.all():
        return T_tag
    w, _ = robust_weights(r / prob.sigma, prob.kernel, prob.k)
    A = A_l.reshape(-1, 6)  # type: ignore[union-attr]
    wr = (w / prob.sigma**2).reshape(-1)
    H = A.T @ (A * wr[:, None])
    g = A.T @ (wr * r.reshape(-1))
    try:
        dx = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
    except np.linalg.LinAlgError:
        return T_tag
    return retract(T_tag, dx)


def refine_with_corners(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    observations: Iterable[Observation],
    cameras: Mapping[str, CameraModel],
    cfg: Config,
    covariances: bool = True,
    camera_keys: Mapping[int, str] | None = None,
    small_tags: Sequence[tuple[Detection, float]] = (),
) -> CornerRefinement:
    """Re-solve ``graph`` from ``values`` with corner residuals instead of the observation factors.

    ``graph`` is the backend's whole graph (pose factors ``x_f -> l_t`` plus priors and
    odometry), ``values`` its solution (the starting point), ``observations`` every observation
    the backend was given (matched to the factors, see :func:`split_graph`), ``cameras`` the
    camera models by name. Settings: ``observation.pixel_sigma`` (px), ``backend.robust_kernel``
    and ``robust_param`` (per whitened pixel coordinate), ``backend.corners_max_iterations`` and
    ``corners_relative_tolerance``. A :class:`GraphError` if GTSAM cannot solve a step.
    ``small_tags``: detections (with their tag size, m) kept out of the graph for their small
    area that join the refinement where their frame and tag are estimated
    (``backend.corners_small_tags``, :func:`_with_small_tags`).
    """
    t0 = time.perf_counter()
    b = cfg.backend
    kept, cs, n_pose_kept = split_graph(graph, observations, cameras, camera_keys)
    cs = _with_small_tags(cs, small_tags, values, cameras, camera_keys)
    if n_pose_kept:
        log.warning(
            "corner refinement: %d observation factor(s) without corners, camera model or "
            "trusted corners; they stay pose factors",
            n_pose_kept,
        )
    cs = _in_front_at_start(cs, values, kept)
    info: dict = {"detections": len(cs), "pose_factors_kept": n_pose_kept, "iterations": 0}
    if len(cs) == 0:
        info.update(ran=False, why="no observation with corners and a camera model")
        return CornerRefinement(values, float(graph.error(values)), info, None)
    values, e_keys = _with_wiggle(cfg, kept, values, cs)
    if e_keys:
        info["wiggle_variables"] = len(e_keys)

    prob = _Problem(kept, cs, cfg.observation.pixel_sigma, b.robust_kernel, b.robust_param)
    values, cost = _solve(prob, values, b, info)
    info["solve_s"] = time.perf_counter() - t0
    marginal = _final_marginals(prob, values) if covariances else None
    solved, values = values, without(values, e_keys)
    info["seconds"] = time.perf_counter() - t0
    log.info(
        "corner refinement: %d detections, %d iterations, corner RMS %.3f -> %.3f px, %.2f s",
        len(cs),
        info["iterations"],
        info["corner_rms_px_before"] or float("nan"),
        info["corner_rms_px_after"] or float("nan"),
        info["seconds"],
    )
    return CornerRefinement(values, cost, info, marginal, detections_of(cs), prob, solved)


def map_problem(refined: CornerRefinement) -> tuple[_Problem, gtsam.Values] | None:
    """A fresh copy of the problem ``refined`` solved (its kept factors: the gauge's and known
    tags' priors, the rig's odometry, boards, cameras' priors; its corners) and its solution
    with every variable, for a solve that adds residual blocks to it
    (:mod:`tagslam.backends.graph_joint`); None where the refinement did not run."""
    p = refined.problem
    if p is None or refined.solved is None:
        return None
    return _Problem(p.kept, p.cs, p.sigma, p.kernel, p.k), refined.solved


def _with_small_tags(
    cs: CornerSet,
    small_tags: Sequence[tuple[Detection, float]],
    values: gtsam.Values,
    cameras: Mapping[str, CameraModel],
    camera_keys: Mapping[int, str] | None,
) -> CornerSet:
    """``cs`` with the corners of ``small_tags`` appended (after the matched detections, so
    ``cs.observations`` stays aligned with the first ones): those whose frame and tag are in
    ``values`` and whose camera has a model. TagSLAM's ``minimum_tag_area`` keeps a detection
    from placing a pose, and its factor joins the graph once the poses are placed
    (tagslam.cpp processTags adds it before the area check; graph_updater.cpp activates it)."""
    key_of = {name: key for key, name in (camera_keys or {}).items()}
    rows = []
    for d, size in small_tags:
        x_key, l_key = X(d.frame), L(d.tag_id)
        cam = _camera_for(cameras, d.camera)
        if cam is None or not size > 0 or not (values.exists(x_key) and values.exists(l_key)):
            continue
        c_key = key_of.get(cam.name, -1)
        if c_key >= 0 and not values.exists(c_key):
            continue
        rows.append((x_key, l_key, c_key, cam, size, d.corners_px))
    if not rows:
        return cs
    cams = list(cs.cameras)
    index = {c.name: i for i, c in enumerate(cams)}
    for row in rows:
        if row[3].name not in index:
            index[row[3].name] = len(cams)
            cams.append(row[3])
    c_keys = cs.c_keys if cs.c_keys is not None else np.full(len(cs), -1, dtype=np.int64)
    return CornerSet(
        x_keys=np.r_[cs.x_keys, [r[0] for r in rows]].astype(np.int64),
        l_keys=np.r_[cs.l_keys, [r[1] for r in rows]].astype(np.int64),
        camera_index=np.r_[cs.camera_index, [index[r[3].name] for r in rows]].astype(np.int64),
        points_tag=np.concatenate([cs.points_tag, [_UNIT_CORNERS * r[4] for r in rows]]),
        corners_px=np.concatenate(
            [cs.corners_px, [np.asarray(r[5], dtype=np.float64).reshape(4, 2) for r in rows]]
        ),
        cameras=cams,
        T_cam_robot=np.array([np.linalg.inv(c.T_robot_cam) for c in cams]).reshape(-1, 4, 4),
        observations=cs.observations,
        c_keys=np.r_[c_keys, [r[2] for r in rows]].astype(np.int64),
    )


def _with_wiggle(
    cfg: Config, kept: gtsam.NonlinearFactorGraph, values: gtsam.Values, cs: CornerSet
) -> tuple[gtsam.Values, list[int]]:
    """The per-frame extrinsics of the cameras that flex (:mod:`~tagslam.backends.wiggle`): the
    values with them, ``cs.c_keys`` pointed at them, their ties in ``kept``; and their keys."""
    c_keys = cs.c_keys if cs.c_keys is not None else np.full(len(cs), -1, dtype=np.int64)
    values, cs.c_keys, e_keys = add_wiggle(
        cfg,
        kept,
        values,
        cs.x_keys,
        cs.camera_index,
        [c.name for c in cs.cameras],
        [c.T_robot_cam for c in cs.cameras],
        c_keys,
    )
    return values, e_keys


def _in_front_at_start(
    cs: CornerSet, values: gtsam.Values, kept: gtsam.NonlinearFactorGraph
) -> CornerSet:
    """The detections whose four corners are in front of the camera at ``values`` (the others
    cannot be linearised there: left out, with a warning)."""
    prob = _Problem(kept, cs, 1.0, "none", 1.0)
    T0 = np.array([values.atPose3(int(k)).matrix() for k in prob.keys]).reshape(-1, 4, 4)
    _, valid0, _, _ = corner_residuals(
        cs, T0[prob.xi], T0[prob.li], jacobians=False, T_cam_robot=prob.cam_robot(T0)
    )
    if valid0.all():
        return cs
    log.warning(
        "corner refinement: %d detection(s) behind the camera at the start are left out",
        int((~valid0).sum()),
    )
    return _subset(cs, valid0)


def _solve(
    prob: _Problem, values: gtsam.Values, b: BackendConfig, info: dict
) -> tuple[gtsam.Values, float]:
    """Levenberg-Marquardt from ``values``; again from the mirror of the tags that fit it
    better (:func:`_turn_mirrored_tags`). Returns the result and its total cost; ``info`` gets
    the costs and corner RMS before and after, and how it converged."""
    all_keys = [int(k) for k in values.keys()]
    cost = prob.cost(values)
    c0, r0 = prob.corner_cost(values)
    info.update(ran=True, cost_before=cost, corner_rms_px_before=_rms(r0))
    values, cost, converged, lam = _levenberg_marquardt(
        prob, values, cost, all_keys, b, info, settled_lambda=_SETTLED_LAMBDA
    )
    mirrored = _turn_mirrored_tags(prob, values)
    if mirrored:
        values, cost, converged, lam = _levenberg_marquardt(
            prob,
            mirrored[0],
            prob.cost(mirrored[0]),
            all_keys,
            b,
            info,
            settled_lambda=_SETTLED_LAMBDA,
        )
        info["tags_mirrored"] = mirrored[1]
    c1, r1 = prob.corner_cost(values)
    info.update(
        cost_after=cost,
        corner_cost_before=c0,
        corner_cost_after=c1,
        corner_rms_px_after=_rms(r1),
        converged=converged,
        final_lambda=lam,
    )
    return values, cost


def _final_marginals(prob: _Problem, values: gtsam.Values) -> Callable[[int], np.ndarray] | None:
    """The marginal covariance of each variable of the final linear system at ``values`` (the
    Bayes tree factored once; ``marginalCovariance`` reads it per key), or None with a warning
    when GTSAM cannot factor it."""
    try:
        lin = prob.linearize(values)
        try:
            marginals = gtsam.Marginals(lin, values)
        except RuntimeError:
            # numerically indeterminate (a 1000-tag corridor): a whisper of damping, a prior of
            # 1000 sigma on every variable, conditions it without moving the marginals
            marginals = gtsam.Marginals(_damped(lin, [int(k) for k in values.keys()], 1e-6), values)
    except RuntimeError as exc:
        log.warning("corner refinement: no marginals (%s)", explain_gtsam_error(exc))
        return None
    keys = [int(k) for k in values.keys()]
    x_keys = sample_frames([k for k in keys if _symbol(k) == "x"])
    return _read_jointly(marginals, [k for k in keys if _symbol(k) == "l"] + x_keys)


final_marginals = _final_marginals


def _symbol(key: int) -> str:
    return chr(gtsam.Symbol(key).chr())


def _read_jointly(marginals: gtsam.Marginals, keys: list[int]) -> Callable[[int], np.ndarray]:
    """``marginals.marginalCovariance``, where ``keys`` (the tags, and the robot at the frames
    the result keeps a covariance of, :func:`~tagslam.backends.graph_end.sample_frames`) are
    read from their joint marginal, computed once at the first of them asked: the same blocks
    to ~1e-9, from one elimination with them last, where one at a time reads the Bayes tree
    anew (the 3,000-frame loop: 3.5 s for the 72 tags and 100 frames, 0.55 s jointly;
    ``tests/test_reprojection.py``). Where the joint cannot be computed, each is asked alone
    (and raises where GTSAM cannot give it)."""
    joint: dict[int, np.ndarray] = {}
    wanted = set(keys)

    def marginal(key: int) -> np.ndarray:
        if not joint and key in wanted:
            try:
                J = marginals.jointMarginalCovariance(keys)
                joint.update({k: np.asarray(J.at(k, k)) for k in keys})
            except RuntimeError:
                joint[-1] = np.zeros(0)  # tried: one at a time from now on
        c = joint.get(key)
        return c if c is not None else np.asarray(marginals.marginalCovariance(key))

    return marginal


def refine_if_corners(
    cfg: Config,
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    observations: Iterable[Observation],
    cameras: Mapping[str, CameraModel],
    camera_keys: Mapping[int, str] | None = None,
    small_tags: Sequence[tuple[Detection, float]] = (),
    reselect: Callable[[gtsam.Values], list[Observation]] | None = None,
) -> CornerRefinement | None:
    """The isam2/batch hook: :func:`refine_with_corners` when ``backend.factor_model`` is
    ``corners``, else None. The backend must have been given the camera models (its
    ``cameras`` attribute, by name); without them the pose-factor solution stays, with a warning.
    ``reselect``: the backend's choice of the observations with corners at an estimate
    (``corner_observations``); where the refinement turned a tag over, it is asked again at the
    refined estimate and, if it now gives more, the refinement runs again from there
    (:func:`_again_after_mirror`), where ``MIRROR_MIN_DETECTIONS`` or more join: as many as the
    mirror check needs to judge a tag (a tag that entered the map as its mirror has many views
    switched to it; one or two left beside a turned tag each fit their switched solution badly
    and were judged against their frame's other views).
    """
    model = cfg.backend.factor_model
    if model not in FACTOR_MODELS:
        raise ConfigError(
            f"backend.factor_model: '{model}' is not one of {', '.join(FACTOR_MODELS)}"
        )
    if model != "corners" or values.size() == 0:
        return None
    if not cameras:
        log.debug(
            "backend.factor_model is 'corners' but the backend was given no camera models "
            "(its 'cameras' attribute): keeping the pose-factor solution"
        )
        return None
    observations = list(observations)
    refined = refine_with_corners(
        graph,
        values,
        observations,
        cameras,
        cfg,
        covariances=cfg.backend.covariances and reselect is None,
        camera_keys=camera_keys,
        small_tags=small_tags,
    )
    if reselect is None:
        return refined
    again: list[Observation] = []
    if refined.info.get("tags_mirrored"):
        again = reselect(refined.values)
    before = {id(o) for o in observations}
    joined = sum(1 for o in again if id(o) not in before)
    if joined < MIRROR_MIN_DETECTIONS:  # a few views: their own choice stays in doubt
        if joined:
            refined.info["left_after_mirror"] = joined
        return _with_marginals(refined, cfg.backend.covariances)
    return _again_after_mirror(
        refined,
        joined,
        lambda: refine_with_corners(
            graph,
            refined.values,
            again,
            cameras,
            cfg,
            covariances=cfg.backend.covariances,
            camera_keys=camera_keys,
            small_tags=small_tags,
        ),
    )


def _with_marginals(refined: CornerRefinement, covariances: bool) -> CornerRefinement:
    """``refined`` with the marginals of the problem it solved, read at its solution: the
    refinement ran without them while it was not known whether it would run again."""
    if not covariances or refined.problem is None or refined.solved is None:
        return refined
    t0 = time.perf_counter()
    marginal = _final_marginals(refined.problem, refined.solved)
    refined.info["seconds"] = refined.info.get("seconds", 0.0) + time.perf_counter() - t0
    return dataclasses.replace(refined, marginal_covariance=marginal)


def _again_after_mirror(
    first: CornerRefinement, joined: int, solve: Callable[[], CornerRefinement]
) -> CornerRefinement:
    """The refinement run again after it turned tags over (``first.info["tags_mirrored"]``):
    the views switched to agree with such a tag's mirror kept their pose factors because the
    estimate the refinement started from agreed with them (``EndOfRun.corner_observations``);
    at the turned estimate they no longer do, so by the same rule their ``joined`` corners join
    (``tests/test_reprojection.py::test_views_switched_to_a_mirrored_tag_join_once_it_is_turned``).
    ``info`` keeps the first solve's ``tags_mirrored`` and start, and says how many joined."""
    second = solve()
    info = second.info
    info["tags_mirrored"] = sorted(
        set(first.info["tags_mirrored"]) | set(info.get("tags_mirrored", []))
    )
    info["joined_after_mirror"] = joined
    info["cost_before"] = first.info.get("cost_before")
    info["corner_rms_px_before"] = first.info.get("corner_rms_px_before")
    info["pose_factors_kept_before_mirror"] = first.info.get("pose_factors_kept")
    info["seconds"] = first.info.get("seconds", 0.0) + info.get("seconds", 0.0)
    log.info("corner refinement again after turning tags over: %d views joined", joined)
    return second
