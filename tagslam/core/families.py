"""Tag families: tagslam's names and OpenCV's predefined ArUco dictionaries.

The names are the usual ones (AprilTag's ``tag36h11``, ArUco's ``aruco_original``,
``4x4_50`` ...). OpenCV's dictionaries themselves are in :mod:`tagslam.detection.aruco`.
"""

from __future__ import annotations

from tagslam.core.errors import ConfigError

# tagslam name -> (cv2.aruco predefined dictionary attribute, number of ids); the sizes are
# checked against OpenCV's dictionaries in tests/test_detect.py
FAMILIES: dict[str, tuple[str, int]] = {
    "tag36h11": ("DICT_APRILTAG_36h11", 587),
    "tag36h10": ("DICT_APRILTAG_36h10", 2320),
    "tag25h9": ("DICT_APRILTAG_25h9", 35),
    "tag16h5": ("DICT_APRILTAG_16h5", 30),
    "aruco_original": ("DICT_ARUCO_ORIGINAL", 1024),
    "aruco_mip_36h12": ("DICT_ARUCO_MIP_36h12", 250),
    "4x4_50": ("DICT_4X4_50", 50),
    "4x4_100": ("DICT_4X4_100", 100),
    "4x4_250": ("DICT_4X4_250", 250),
    "4x4_1000": ("DICT_4X4_1000", 1000),
    "5x5_50": ("DICT_5X5_50", 50),
    "5x5_100": ("DICT_5X5_100", 100),
    "5x5_250": ("DICT_5X5_250", 250),
    "5x5_1000": ("DICT_5X5_1000", 1000),
    "6x6_50": ("DICT_6X6_50", 50),
    "6x6_100": ("DICT_6X6_100", 100),
    "6x6_250": ("DICT_6X6_250", 250),
    "6x6_1000": ("DICT_6X6_1000", 1000),
    "7x7_50": ("DICT_7X7_50", 50),
    "7x7_100": ("DICT_7X7_100", 100),
    "7x7_250": ("DICT_7X7_250", 250),
    "7x7_1000": ("DICT_7X7_1000", 1000),
}


def check_family(family: str) -> str:
    if family not in FAMILIES:
        raise ConfigError(f"tag family '{family}' is not known (known: {', '.join(FAMILIES)})")
    return family


def family_size(family: str) -> int:
    """How many distinct ids the family has."""
    return FAMILIES[check_family(family)][1]
