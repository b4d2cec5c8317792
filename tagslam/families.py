"""Tag families: tagslam's names and OpenCV's predefined ArUco dictionaries.

The names are the usual ones (AprilTag's ``tag36h11``, ArUco's ``aruco_original``,
``4x4_50`` ...). :func:`aruco_dictionary` imports OpenCV, lazily.
"""

from __future__ import annotations

from typing import Any

from .errors import ConfigError

# tagslam name -> cv2.aruco predefined dictionary attribute
FAMILIES: dict[str, str] = {
    "tag36h11": "DICT_APRILTAG_36h11",
    "tag36h10": "DICT_APRILTAG_36h10",
    "tag25h9": "DICT_APRILTAG_25h9",
    "tag16h5": "DICT_APRILTAG_16h5",
    "aruco_original": "DICT_ARUCO_ORIGINAL",
    "aruco_mip_36h12": "DICT_ARUCO_MIP_36h12",
    "4x4_50": "DICT_4X4_50",
    "4x4_100": "DICT_4X4_100",
    "4x4_250": "DICT_4X4_250",
    "4x4_1000": "DICT_4X4_1000",
    "5x5_50": "DICT_5X5_50",
    "5x5_100": "DICT_5X5_100",
    "5x5_250": "DICT_5X5_250",
    "5x5_1000": "DICT_5X5_1000",
    "6x6_50": "DICT_6X6_50",
    "6x6_100": "DICT_6X6_100",
    "6x6_250": "DICT_6X6_250",
    "6x6_1000": "DICT_6X6_1000",
    "7x7_50": "DICT_7X7_50",
    "7x7_100": "DICT_7X7_100",
    "7x7_250": "DICT_7X7_250",
    "7x7_1000": "DICT_7X7_1000",
}


def check_family(family: str) -> str:
    if family not in FAMILIES:
        raise ConfigError(f"tag family '{family}' is not known (known: {', '.join(FAMILIES)})")
    return family


def aruco_dictionary(family: str) -> Any:
    """The ``cv2.aruco.Dictionary`` of a family name."""
    import cv2

    check_family(family)
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, FAMILIES[family]))


def family_size(family: str) -> int:
    """How many distinct ids the family has."""
    return int(aruco_dictionary(family).bytesList.shape[0])
