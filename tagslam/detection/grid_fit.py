"""One rigid AprilGrid fitted to several photos of it: a measure of corner accuracy without truth.

Photos of one Kalibr AprilGrid (the same rigid sheet seen from several places) leave, after a fit
of the grid's printed layout (up to its scale: the tag edge is the unit; and its spacing ratio,
Kalibr's ``tagSpacing``), one camera pose per photo and the camera's intrinsics (one focal length,
principal point, radial k1 and k2), a per-corner residual that only corner error (and what the
lens model leaves out) explains. ``benchmarks/corners.py`` compares corner sources with it on the
shared phone photos; ``tests/test_grid_fit.py`` bounds the default engine's residual there and
checks that the fit recovers a rendered grid's camera and spacing.

The fit starts from OpenCV's ``calibrateCamera`` at the starting spacing and then refines
everything, the spacing too, by Levenberg-Marquardt with a Huber weight per corner (``huber_px``:
a corner further off than that counts less, so that one wrong corner does not spread its error
over the others). The layout is :func:`tagslam.core.boards.aprilgrid_layout`'s.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from tagslam.core.boards import aprilgrid_layout
from tagslam.core.errors import DetectionError
from tagslam.detection.observe import tag_corners

# The lens model: k1, k2 free; tangential terms and k3 held at 0 (OpenCV's 5-coefficient order).
_FLAGS = cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3
_N_INTRINSIC = 6  # f, cx, cy, k1, k2, spacing: the parameters shared by every view


@dataclass
class GridFit:
    """The fitted grid: intrinsics, spacing ratio, ``T_cam_board`` per view (board units: the tag
    edge is 1), and the residual norm (px) of every corner used, in ``keys`` order (4 a tag)."""

    K: np.ndarray  # 3x3
    dist: np.ndarray  # OpenCV's 5 coefficients: k1, k2, 0, 0, 0
    spacing: float
    T_cam_board: list[np.ndarray]
    keys: list[tuple[int, int]]  # (view, tag id), 4 corners each in residuals_px
    residuals_px: np.ndarray
    iterations: int

    @property
    def rms_px(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_px**2)))


def board_points(rows: int, cols: int, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """``(points, d_points/d_spacing)``: ``(rows cols) x 4 x 3`` corners on the board, tag ``id``
    at index ``id`` (ids from 0), the tag edge the unit, in detection order (TL TR BR BL)."""
    corners = tag_corners(1.0)
    pts = np.empty((rows * cols, 4, 3))
    d = np.zeros_like(pts)
    pitch = 1.0 + spacing
    for tid, T in aprilgrid_layout(0, rows, cols, 1.0, spacing):
        pts[tid] = corners + T[:3, 3]
        d[tid] = T[:3, 3] / pitch  # the centre moves with the pitch, the corners with it
    return pts, d


def _views(
    views: Sequence[Mapping[int, np.ndarray]], n_tags: int, min_tags: int
) -> list[list[tuple[int, np.ndarray]]]:
    out = []
    for v, tags in enumerate(views):
        seen = sorted((t, np.asarray(c, np.float64)) for t, c in tags.items() if 0 <= t < n_tags)
        if len(seen) < min_tags:
            raise DetectionError(
                f"grid fit: view {v} holds {len(seen)} tags of the grid, at least {min_tags} needed"
            )
        out.append(seen)
    return out


def _start(
    views: list[list[tuple[int, np.ndarray]]],
    pts: np.ndarray,
    image_size: tuple[int, int],
) -> tuple[np.ndarray, list[np.ndarray]]:
    """The start: ``[f, cx, cy, k1, k2]`` and (rvec, tvec) per view from calibrateCamera."""
    obj = [np.concatenate([pts[t] for t, _ in v]).astype(np.float32) for v in views]
    img = [np.concatenate([c for _, c in v]).astype(np.float32) for v in views]
    _, K, dist, rvecs, tvecs = cv2.calibrateCamera(
        obj, img, image_size, np.eye(3), np.zeros(5), flags=_FLAGS
    )
    f = 0.5 * (K[0, 0] + K[1, 1])
    intr = np.array([f, K[0, 2], K[1, 2], dist.ravel()[0], dist.ravel()[1]])
    return intr, [np.concatenate([r.ravel(), t.ravel()]) for r, t in zip(rvecs, tvecs)]


def _camera(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    K = np.array([[x[0], 0.0, x[1]], [0.0, x[0], x[2]], [0.0, 0.0, 1.0]])
    return K, np.array([x[3], x[4], 0.0, 0.0, 0.0])


def _linearise(
    x: np.ndarray, views: list[list[tuple[int, np.ndarray]]], rows: int, cols: int
) -> tuple[np.ndarray, np.ndarray]:
    """Residuals (2 per corner, px) and their Jacobian in ``x`` = intrinsics, spacing, views."""
    K, dist = _camera(x)
    pts, d_pts = board_points(rows, cols, float(x[5]))
    res, jac = [], []
    for v, seen in enumerate(views):
        ids = [t for t, _ in seen]
        obj = pts[ids].reshape(-1, 3)
        meas = np.concatenate([c for _, c in seen])
        p = x[_N_INTRINSIC + 6 * v :][:6]
        uv, J = cv2.projectPoints(obj, p[:3], p[3:], K, dist)
        h = 1e-6  # the spacing moves the object points: a forward difference
        uv_h, _ = cv2.projectPoints(obj + h * d_pts[ids].reshape(-1, 3), p[:3], p[3:], K, dist)
        Jv = np.zeros((2 * len(obj), len(x)))
        Jv[:, 0] = J[:, 6] + J[:, 7]  # one focal length: d/dfx + d/dfy
        Jv[:, 1:3] = J[:, 8:10]
        Jv[:, 3:5] = J[:, 10:12]
        Jv[:, 5] = (uv_h - uv).reshape(-1) / h
        Jv[:, _N_INTRINSIC + 6 * v :][:, :6] = J[:, :6]
        res.append((uv.reshape(-1, 2) - meas).reshape(-1))
        jac.append(Jv)
    return np.concatenate(res), np.concatenate(jac)


def _huber_weights(r: np.ndarray, huber_px: float) -> np.ndarray:
    """One weight per residual coordinate, from its corner's residual norm."""
    norm = np.linalg.norm(r.reshape(-1, 2), axis=1)
    w = np.where(norm <= huber_px, 1.0, huber_px / np.maximum(norm, 1e-12))
    return np.repeat(w, 2)


def _levenberg_marquardt(
    x: np.ndarray,
    views: list[list[tuple[int, np.ndarray]]],
    rows: int,
    cols: int,
    huber_px: float,
    max_iterations: int,
) -> tuple[np.ndarray, int]:
    lam, it = 1e-3, 0
    r, J = _linearise(x, views, rows, cols)
    for it in range(1, max_iterations + 1):
        w = _huber_weights(r, huber_px)
        cost = float(np.sum(w * r**2))
        A = J.T @ (w[:, None] * J)
        g = J.T @ (w * r)
        while True:
            step = np.linalg.solve(A + lam * np.diag(np.diag(A)), -g)
            r_new, J_new = _linearise(x + step, views, rows, cols)
            if float(np.sum(w * r_new**2)) < cost:
                break
            lam *= 10.0
            if lam > 1e12:
                return x, it
        x, r, J, lam = x + step, r_new, J_new, max(lam / 10.0, 1e-9)
        if cost - float(np.sum(w * r**2)) < 1e-10 * cost:
            break
    return x, it


def fit_grid(
    views: Sequence[Mapping[int, np.ndarray]],
    rows: int,
    cols: int,
    image_size: tuple[int, int],
    spacing: float = 0.3,
    huber_px: float = 1.0,
    max_iterations: int = 100,
) -> GridFit:
    """Fit one ``rows x cols`` AprilGrid (ids from 0; ``spacing`` the start of its tagSpacing) to
    ``views``: per photo ``{tag id: 4x2 corners}`` in tagslam's order, distorted pixels, of an
    image ``image_size`` (width, height). Ids off the grid are left out; a view with fewer than 4
    of its tags is a :class:`DetectionError`."""
    seen = _views(views, rows * cols, 4)
    pts, _ = board_points(rows, cols, spacing)
    intr, poses = _start(seen, pts, image_size)
    x0 = np.concatenate([intr, [spacing], *poses])
    x, iterations = _levenberg_marquardt(x0, seen, rows, cols, huber_px, max_iterations)
    r, _ = _linearise(x, seen, rows, cols)
    K, dist = _camera(x)
    T_cam_board = []
    for v in range(len(seen)):
        p = x[_N_INTRINSIC + 6 * v :][:6]
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(p[:3])[0]
        T[:3, 3] = p[3:]
        T_cam_board.append(T)
    return GridFit(
        K=K,
        dist=dist,
        spacing=float(x[5]),
        T_cam_board=T_cam_board,
        keys=[(v, t) for v, s in enumerate(seen) for t, _ in s],
        residuals_px=np.linalg.norm(r.reshape(-1, 2), axis=1),
        iterations=iterations,
    )
