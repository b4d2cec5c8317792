"""OpenCV's predefined ArUco dictionaries by tagslam's family names (see tagslam.core.families)."""

from __future__ import annotations

import cv2

from tagslam.core.families import FAMILIES, check_family


def aruco_dictionary(family: str) -> cv2.aruco.Dictionary:
    """The ``cv2.aruco.Dictionary`` of a family name."""
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, FAMILIES[check_family(family)][0]))
