"""Corner refinement from the tag's edges: fit a line to each side of the black square, intersect.

OpenCV's ``cornerSubPix`` locates an L-shaped corner from gradients around it, and on a
blurred image that estimate is pulled into the square (0.2-0.3 px inward on our rendered
sequences, more with more blur); the tag then looks ~1% smaller and so ~1% farther. Its
AprilTag refinement fits edges, is unbiased, but costs ~20 ms per 640x480 frame. This does
what AprilTag does, in numpy, for the markers found: along each side, at ``samples`` points,
the image is sampled across the edge and the edge is placed at the centroid of the
gradient magnitude (unbiased for a blurred step whatever the blur); a total-least-squares
line through those points is intersected with its neighbours' lines.

Each pass samples around the previous pass's lines; how many passes each engine's corners get
is :func:`tagslam.detection.detect.edge_passes`.

The window across an edge must hold the edge's blur: a window narrower than the blur truncates
the gradient and leaves the edge between the start and the true edge. It is 2.5 px on either
side (``max_half_width_px``) where that holds the blur, and 1.5 times (``blur_widths``) the
marker's measured edge width (:func:`edge_width_px`, the blur's sigma) where its edges are
blurred wider, always within a third of a cell
(``tests/test_corners.py::test_the_window_widens_to_a_blurred_edge``). 1.5 widths hold 87 % of
a Gaussian edge's gradient; wider windows gather more noise and neighbouring structure, and
fitted the real photos worse (docs/configuration.md).

Lines are fitted in the distorted image, each along the middle 70 % of its side: over one tag
the curvature that lens distortion gives a side is a small fraction of a pixel for the lenses
we simulate (0.12 px at the middle of pytagmapper's 150-390 px sides, median), and curved sides,
or lines fitted to the part of each side nearest the corner, gained on pytagmapper's markers and
lost on the phone AprilGrid photos and the rendered sets (docs/configuration.md).

A fit that moves a corner more than :func:`wander_limit_px` from the detector's is refused and
the detector's corners kept: half a cell, at least ``max(2, cells / 2)`` px.
"""

from __future__ import annotations

import cv2
import numpy as np

# Sample positions along each side (fractions of its length): away from the corners, where the
# neighbouring side's edge would pollute the profile.
_T = np.linspace(0.15, 0.85, 16)
# The widest window (px either side) in which an edge's width is measured, and its samples.
_WIDTH_WINDOW_PX = 12.0
_WIDTH_UNIT = np.linspace(-1.0, 1.0, 49)


def refine_corners_from_edges(
    image_gray: np.ndarray,
    corners_px: np.ndarray,
    cells: int,
    max_half_width_px: float = 2.5,
    iterations: int = 2,
    blur_widths: float = 1.5,
) -> np.ndarray | None:
    """Refined 4x2 corners (OpenCV order), or None when an edge profile is unusable.

    ``cells`` is the number of cells across the black square (bits + 2 border cells): the
    profile across an edge is kept within about a third of a cell on either side, so that it
    sees the black border and the white quiet zone only. A profile window truncates the
    gradient on the side away from the true edge, which pulls the centroid toward the
    window's centre, i.e. toward the starting corners; a second pass from the first pass's
    lines removes most of that pull (measured: inward bias 0.08 -> see tests).
    """
    out, ok = refine_corners_batch(
        image_gray,
        np.asarray(corners_px, dtype=np.float64).reshape(1, 4, 2),
        cells,
        max_half_width_px,
        iterations,
        blur_widths=blur_widths,
    )
    return out[0] if ok[0] else None


def refine_corners_batch(
    image_gray: np.ndarray,
    corners_px: np.ndarray,
    cells: int,
    max_half_width_px: float = 2.5,
    iterations: int = 2,
    converged_px: float = 0.0,
    blur_widths: float = 1.5,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`refine_corners_from_edges` of every marker of one image at once: ``corners_px``
    (N,4,2) -> (refined (N,4,2), ok (N,) bool); where not ok the refined corners are NaN.

    At most ``iterations`` passes; a marker whose corners moved by at most ``converged_px`` in
    a pass takes no more (0: every marker takes them all). The window: ``max_half_width_px``
    or, wider where the marker's edges are blurred wider, ``blur_widths`` times their width
    (0: never wider); a third of a cell at most."""
    image = image_gray if image_gray.dtype == np.float32 else image_gray.astype(np.float32)
    start = np.asarray(corners_px, dtype=np.float64).reshape(-1, 4, 2)
    half_px = np.full(len(start), float(max_half_width_px))
    if blur_widths > 0:
        room = 0.35 * _shortest_side(start) / cells  # NaN for a failed start
        wide = np.flatnonzero(room > max_half_width_px)  # room for a wider window
        if len(wide):
            width = edge_width_px(image, start[wide], cells)
            half_px[wide] = np.fmax(half_px[wide], blur_widths * width)
    c = start.copy()
    ok = np.ones(len(start), dtype=bool)
    active = ok.copy()
    limit = wander_limit_px(start, cells)
    for _ in range(iterations):
        if not active.any():
            break
        new, ok_now = _refine_once(image, c, active, cells, half_px)
        ok &= ~active | ok_now
        with np.errstate(invalid="ignore"):
            moved = _inf_nan(np.abs(new - c)).max(axis=(1, 2))
            c = np.where(active[:, None, None], new, c)
            # the refinement wandered off: keep the detector's corners
            ok &= ~(_inf_nan(np.abs(c - start)).max(axis=(1, 2)) > limit)
        active &= ok & (moved > converged_px)
    c[~ok] = np.nan
    return c, ok


# How far a corner may move from the detector's before the fit counts as wandered off, in
# cells of the marker: see wander_limit_px.
_WANDER_CELLS = 0.5


def wander_limit_px(start: np.ndarray, cells: int) -> np.ndarray:
    """(N,): how far (px, either coordinate) the fit may move a corner of each marker (N,4,2)
    from the detector's before it counts as wandered off (the detector's corners are kept):
    half a cell, or ``max(2, cells / 2)`` px where that is more (small markers).

    Beyond half a cell a corner is nearer the next edge parallel to a side (the border's inner
    edge, a bit's edge, a cell away) than its own. A fixed limit in px refused the fit on large
    markers whose detector corner was a few px off
    (``tests/test_corners.py::test_a_large_tag_s_corner_far_off_is_refined_not_refused``)."""
    cell = np.nan_to_num(_shortest_side(start)) / cells
    return np.fmax(max(2.0, 0.5 * cells), _WANDER_CELLS * cell)


# Each corner's neighbours: corner k's side runs to corner k+1; corner k joins sides k-1 and k.
# Indexing instead of np.roll: the same numbers, a fraction of the calls' overhead (this runs
# once per image in the detection threads, where numpy's per-call cost holds the GIL).
_NEXT = np.array([1, 2, 3, 0])
_PREV = np.array([3, 0, 1, 2])


def _shortest_side(c: np.ndarray) -> np.ndarray:
    """(N,): each marker's shortest side (px), NaN where its corners are."""
    v = c[:, _NEXT] - c
    return np.sqrt((v * v).sum(axis=2)).min(axis=1)


def edge_width_px(image: np.ndarray, corners_px: np.ndarray, cells: int) -> np.ndarray:
    """(N,): how wide the edges of each marker (N,4,2) are blurred, px: the median over its
    profiles of the gradient's standard deviation across the edge, each profile in a window a
    third of a cell (at most 12 px) either side of the side's line; NaN without a profile.

    Noise and texture in the window add to it (a flat window reads as its uniform width)."""
    image = image if image.dtype == np.float32 else image.astype(np.float32)
    c = np.asarray(corners_px, dtype=np.float64).reshape(-1, 4, 2)
    h = np.minimum(_WIDTH_WINDOW_PX, 0.35 * _shortest_side(c) / cells)
    offsets = _WIDTH_UNIT[None, :] * np.where(np.isnan(h), 0.0, h)[:, None]
    grad, mid, _ = _gradients(image, c, offsets)
    # weighted by the squared gradient, where noise weighs little against the edge: for a
    # Gaussian blur that weight is a Gaussian sqrt(2) narrower than the gradient
    grad *= grad
    mass = grad.sum(axis=3)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (grad * mid).sum(axis=3) / mass
        var = 2.0 * (grad * (mid - mean[..., None]) ** 2).sum(axis=3) / mass
    sd = np.sqrt(var).reshape(len(c), -1)
    sd[~np.isfinite(sd)] = np.inf  # no gradient: no width; a marker without any: NaN
    med = np.median(sd, axis=1)
    return np.where(np.isfinite(med), med, np.nan)


def _refine_once(
    image: np.ndarray, c: np.ndarray, ok: np.ndarray, cells: int, half_px: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """One pass over the markers still ``ok``: (new corners (N,4,2), ok (N,)); ``half_px``
    (N,) each marker's window before the cell's limit."""
    out = np.full_like(c, np.nan)
    ok = ok.copy()
    side = _shortest_side(c)  # (N,): NaN if failed
    ok &= side >= 8.0
    half = np.minimum(half_px, 0.35 * np.where(np.isnan(side), 0.0, side) / cells)
    ok &= half >= 0.75
    idx = np.flatnonzero(ok)
    if len(idx):
        # the samples across the edge, every 0.25 px; a marker with fewer than the most repeats
        # its last one, which adds a zero gradient: the same result as sampling it alone
        h = half[idx]
        w = np.ceil(2 * h / 0.25).astype(int) + 1
        j = np.arange(int(w.max()))[None, :]
        start, step = -h[:, None], (2 * h / (w - 1))[:, None]
        offsets = np.where(
            j < w[:, None] - 1, j * step + start, h[:, None]
        )  # np.linspace's arithmetic
        res, good = _refine_group(image, c[idx], offsets)
        out[idx] = res
        ok[idx] &= good
    return out, ok


def _refine_group(
    image: np.ndarray, c: np.ndarray, offsets: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The markers ``c`` (n,4,2) sampled at ``offsets`` (n,W) px across their edges."""
    n = len(c)
    grad, mid, (base, nrm) = _gradients(image, c, offsets)
    mass = grad.sum(axis=3)  # (n,4,S)
    med = _median_of_positive(mass.reshape(n, -1))
    strong = mass > 0.25 * med[:, None, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (grad * mid).sum(axis=3) / mass  # centroid of the gradient, px
    edge = base + s[..., None] * nrm[:, :, None, :]  # (n,4,S,2)
    use = strong & np.isfinite(s)
    good = (use.sum(axis=2) >= 4).all(axis=1)
    # a total-least-squares line through each side's edge points: the principal axis
    wgt = use[..., None].astype(np.float64)
    cnt = np.maximum(wgt.sum(axis=2), 1.0)
    centre = _zero_nan(edge * wgt).sum(axis=2) / cnt  # (n,4,2)
    dev = _zero_nan((edge - centre[:, :, None, :]) * wgt)
    scatter = np.einsum("nksi,nksj->nkij", dev, dev)
    direction = np.linalg.eigh(scatter)[1][..., :, -1]  # (n,4,2), the largest eigenvalue's
    # corner k joins side k-1 and side k
    p1, d1 = centre[:, _PREV], direction[:, _PREV]
    p2, d2 = centre, direction
    A = np.empty((n, 4, 2, 2))  # columns d1 and -d2
    A[..., 0], A[..., 1] = d1, -d2
    det = A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0]
    good &= (np.abs(det) >= 1e-6).all(axis=1)
    A[~good] = np.eye(2)
    t = np.linalg.solve(A, (p2 - p1)[..., None])[..., 0]
    out = p1 + t[..., :1] * d1
    out[~good] = np.nan
    return out, good


def _samples(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The sample points along each side of the markers ``c`` (n,4,2) (n,4,S,2) and the sides'
    outward normals (n,4,2)."""
    ab = c[:, _NEXT] - c
    d = ab / np.sqrt((ab * ab).sum(axis=2))[..., None]
    # Outward normal: corners run clockwise on screen (y down), so the outside is to the left
    # of each side's direction, i.e. (dy, -dx).
    nrm = np.empty_like(d)
    nrm[..., 0], nrm[..., 1] = d[..., 1], -d[..., 0]
    return c[:, :, None, :] + ab[:, :, None, :] * _T[None, None, :, None], nrm


def _gradients(
    image: np.ndarray, c: np.ndarray, offsets: np.ndarray
) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """The dark-to-bright gradient across the edges of the markers ``c`` (n,4,2), sampled at
    ``offsets`` (n,W) px along the outward normals: (n,4,S,W-1), where each value sits
    (n,1,1,W-1), and :func:`_samples`' points and normals."""
    n, w = len(c), offsets.shape[1]
    base, nrm = _samples(c)
    pts = (
        base[:, :, :, None, :] + offsets[:, None, None, :, None] * nrm[:, :, None, None, :]
    )  # (n,4,S,W,2)
    map_xy = pts.reshape(-1, w, 2).astype(np.float32)
    prof = cv2.remap(image, map_xy, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    prof = prof.reshape(n, 4, len(_T), w)
    grad = prof[..., 1:] - prof[..., :-1]
    np.maximum(grad, 0.0, out=grad)  # dark inside -> bright outside: positive
    mid = 0.5 * (offsets[:, 1:] + offsets[:, :-1])  # (n, W-1)
    return grad, mid[:, None, None, :], (base, nrm)


def _inf_nan(x: np.ndarray) -> np.ndarray:
    """``x`` with its NaNs set to inf, in place: for comparisons, as ``np.nan_to_num(x,
    nan=np.inf)`` (which also turns inf into the largest float: the same comparisons with a
    finite bound) without its per-call overhead, ~15 us, twice a pass in the detection
    threads, where it holds the GIL."""
    x[np.isnan(x)] = np.inf
    return x


def _zero_nan(x: np.ndarray) -> np.ndarray:
    """``x`` with its NaNs set to 0, in place (np.nan_to_num without its per-call overhead)."""
    x[np.isnan(x)] = 0.0
    return x


def _median_of_positive(x: np.ndarray) -> np.ndarray:
    """Per row of (n,m) ``x``, the median of its positive entries (inf where there is none)."""
    v = np.sort(np.where(x > 0, x, np.inf), axis=1)
    k = (x > 0).sum(axis=1)
    rows = np.arange(len(x))
    lo, hi = (
        v[rows, np.maximum((k - 1) // 2, 0)],
        v[rows, np.maximum(k // 2, 0) if x.shape[1] else 0],
    )
    hi = np.where(k % 2 == 1, lo, hi)
    return np.where(k > 0, 0.5 * (lo + hi), np.inf)
