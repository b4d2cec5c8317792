"""Detections drawn on their image (``tagslam detect --draw``): what a bug report attaches.

Each tag's quad in green, its first corner (tagslam's top-left) as a filled red dot, so that a
wrong corner order shows as a dot in the wrong place; its id at the centre.
"""

from __future__ import annotations

import cv2
import numpy as np

from tagslam.core.records import Detection


def draw_detections(image: np.ndarray, detections: list[Detection]) -> np.ndarray:
    """A BGR copy of ``image`` (grey or BGR) with ``detections`` drawn on it."""
    out = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    scale = max(1, round(max(out.shape[:2]) / 800))  # line widths that stay visible when large
    for d in detections:
        c = np.asarray(d.corners_px, dtype=np.float64).reshape(4, 2)
        pts = np.round(c).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [pts], True, (0, 200, 0), scale, cv2.LINE_AA)
        x0, y0 = (int(v) for v in pts[0, 0])
        cv2.circle(out, (x0, y0), 2 * scale + 1, (0, 0, 255), -1, cv2.LINE_AA)
        text = str(d.tag_id)
        font, size = cv2.FONT_HERSHEY_SIMPLEX, 0.45 * scale
        (tw, th), _ = cv2.getTextSize(text, font, size, scale)
        cx, cy = c.mean(axis=0)
        org = (int(cx - tw / 2), int(cy + th / 2))
        cv2.putText(out, text, org, font, size, (255, 255, 255), 3 * scale, cv2.LINE_AA)
        cv2.putText(out, text, org, font, size, (200, 0, 0), scale, cv2.LINE_AA)
    return out
