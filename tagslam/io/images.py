"""Images from files, decoded to greyscale by OpenCV quietly (a bad file is a reason, no crash)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def read_gray(path: str | Path) -> tuple[np.ndarray | None, str]:
    """A greyscale image, or ``(None, why)``. Quiet: OpenCV's imread would print to stderr."""
    try:
        buf = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        return None, "file not found"
    except OSError as exc:
        return None, exc.strerror or str(exc)
    if buf.size == 0:
        return None, "empty file"
    try:
        image = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    except cv2.error:
        image = None
    if image is None:
        return None, "not an image OpenCV can decode"
    return image, ""
