"""Corner refinement from the tag's edges: fit a line to each side of the black square, intersect.

OpenCV's ``cornerSubPix`` locates an L-shaped corner from gradients around it, and on a
blurred image that estimate is pulled into the square (0.2-0.3 px inward on our rendered
sequences, more with more blur); the tag then looks ~1% smaller and so ~1% farther. Its
AprilTag refinement fits edges, is unbiased, but costs ~20 ms per 640x480 frame. This does
what AprilTag does, in numpy, for the markers found: along each side, at ``samples`` points,
the image is sampled across the edge and the edge is placed at the centroid of the
gradient magnitude (unbiased for a blurred step whatever the blur); a total-least-squares
line through those points is intersected with its neighbours' lines.

Lines are fitted in the distorted image: over one tag the curvature that lens distortion gives
a side is a small fraction of a pixel for the lenses we simulate; straight lines in the
undistorted image would remove it (left for later).
"""

from __future__ import annotations

import cv2
import numpy as np

# Sample positions along each side (fractions of its length): away from the corners, where the
# neighbouring side's edge would pollute the profile.
_T = np.linspace(0.15, 0.85, 16)


def refine_corners_from_edges(
    image_gray: np.ndarray,
    corners_px: np.ndarray,
    cells: int,
    max_half_width_px: float = 2.5,
    iterations: int = 2,
) -> np.ndarray | None:
    """Refined 4x2 corners (OpenCV order), or None when an edge profile is unusable.

    ``cells`` is the number of cells across the black square (bits + 2 border cells): the
    profile across an edge is kept within about a third of a cell on either side, so that it
    sees the black border and the white quiet zone only. A profile window truncates the
    gradient on the side away from the true edge, which pulls the centroid toward the
    window's centre, i.e. toward the starting corners; a second pass from the first pass's
    lines removes most of that pull (measured: inward bias 0.08 -> see tests).
    """
    image = image_gray if image_gray.dtype == np.float32 else image_gray.astype(np.float32)
    start = np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
    c = start
    for _ in range(iterations):
        c = _refine_once(image, c, cells, max_half_width_px)
        if c is None or np.abs(c - start).max() > max(2.0, 0.5 * cells):
            return None  # the refinement wandered off: keep the detector's corners
    return c


def _refine_once(image: np.ndarray, c: np.ndarray, cells: int, max_half_width_px: float) -> np.ndarray | None:
    side = np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1)  # side k: corner k -> k+1
    if side.min() < 8.0:
        return None
    half = float(min(max_half_width_px, 0.35 * side.min() / cells))
    if half < 0.75:
        return None
    offsets = np.linspace(-half, half, int(np.ceil(2 * half / 0.25)) + 1)  # across the edge, px
    a, b = c, np.roll(c, -1, axis=0)
    d = (b - a) / side[:, None]
    # Outward normal: corners run clockwise on screen (y down), so the outside is to the left
    # of each side's direction, i.e. (dy, -dx).
    n = np.stack([d[:, 1], -d[:, 0]], axis=1)
    base = a[:, None, :] + (b - a)[:, None, :] * _T[None, :, None]  # (4, S, 2)
    pts = base[:, :, None, :] + offsets[None, None, :, None] * n[:, None, None, :]  # (4, S, W, 2)
    map_xy = pts.reshape(-1, len(offsets), 2).astype(np.float32)
    prof = cv2.remap(
        image, map_xy[..., 0], map_xy[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    ).reshape(4, len(_T), len(offsets))
    grad = np.diff(prof, axis=2)  # dark inside -> bright outside: positive across the edge
    grad = np.clip(grad, 0.0, None)
    mass = grad.sum(axis=2)
    strong = mass > 0.25 * np.median(mass[mass > 0]) if np.any(mass > 0) else mass > 0
    mid = 0.5 * (offsets[1:] + offsets[:-1])
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (grad * mid).sum(axis=2) / mass  # centroid of the gradient, px along the normal
    edge = base + s[..., None] * n[:, None, :]
    lines = []
    for k in range(4):
        ok = strong[k] & np.isfinite(s[k])
        if ok.sum() < 4:
            return None
        p = edge[k][ok]
        centre = p.mean(axis=0)
        _, _, vt = np.linalg.svd(p - centre)
        lines.append((centre, vt[0]))  # point, direction
    out = np.empty((4, 2))
    for k in range(4):
        (p1, d1), (p2, d2) = lines[k - 1], lines[k]  # corner k joins side k-1 and side k
        A = np.array([d1, -d2]).T
        if abs(np.linalg.det(A)) < 1e-6:
            return None
        t = np.linalg.solve(A, p2 - p1)
        out[k] = p1 + t[0] * d1
    return out
