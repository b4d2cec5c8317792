"""Corner orders of tag detectors, and how each is brought to OpenCV's.

tagslam's :class:`~tagslam.core.records.Detection` holds corners in OpenCV's order: top-left,
top-right, bottom-right, bottom-left of the upright marker, the tag-frame points
``(-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2)`` (x right, y up, z out of the tag), in
pixels whose integer coordinates are pixel centres.

Every cyclic shift or reversal of a square's corners reprojects equally well, so the order
cannot be found from the image; each wrong one turns the pose by 90 or 180 degrees (or mirrors
it). Each order here was established against an independent pose:

* ``opencv``: OpenCV's ArucoDetector (and tagslam's own detections); checked against the
  simulator, whose rendered tags have a known pose (``tests/test_detect.py``).
* ``apriltag``: the detectors TagSLAM records (its MIT detector, in
  ``apriltag_msgs/ApriltagArrayStamped``): counter-clockwise in the image from the bottom-left,
  i.e. the tag-frame points ``(-s/2, -s/2), (s/2, -s/2), (s/2, s/2), (-s/2, s/2)``: OpenCV's
  reversed. Checked on TagSLAM's own test data: with this order tagslam's tag poses agree with
  TagSLAM's ``reference.bag`` to 0.04-0.6 cm (``tests/test_tagslam_data.py``); with the three
  other reversed orders tags land 1.2-2 m off, and the four unreversed ones face away.
* ``apriltag3``: the AprilTag 3 library (``apriltag_detection_t.p``, which ROS2 apriltag_ros
  publishes as ``AprilTagDetectionArray`` corners): counter-clockwise in the image from the
  top-right, i.e. ``(s/2, s/2), (-s/2, s/2), (-s/2, -s/2), (s/2, -s/2)``, with pixel
  coordinates whose origin is the top-left pixel's corner (0.5 px off OpenCV's). Checked by
  running the library (pupil-apriltags) on the simulator's rendered tags: every detection
  matches the true corners with this order and offset, to 0.17 px median
  (``tests/test_corner_orders.py``).

* ``eth``: the ETH AprilTags detector of Kalibr (package ``apriltags2-ethz``,
  ``TagDetection.p``): AprilTag 3's order, counter-clockwise in the image from the top-right,
  but on the pixel-centre grid. Checked on a rendered Kalibr AprilGrid (2-bit borders): every
  detection matches the exact corners with this order, to 0.06 px median
  (``tests/test_corner_orders.py``).
* ``aprilgrid``: the ``aprilgrid`` package (a pure-Python Kalibr-style detector, measured for
  ``tagslam detect`` but not an engine: it found fewer tags and less exact corners than
  ``eth``): the same order and grid as ``eth``; checked the same way.

``auto`` picks by message type (:data:`BY_MESSAGE_TYPE`); a type whose detector has not been
checked (Isaac ROS's) falls back to ``opencv`` with a warning. TagSLAM's UMich detector writes
the same message type as its MIT one; no UMich recording was at hand to check whether its order
is MIT's or AprilTag 3's: if its tags come out turned by 180 degrees, set ``apriltag3``.
"""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)

# (index into the source's corners for each OpenCV corner TL, TR, BR, BL; pixel offset to add)
CORNER_ORDERS: dict[str, tuple[tuple[int, int, int, int], float] | None] = {
    "auto": None,
    "opencv": ((0, 1, 2, 3), 0.0),
    "apriltag": ((3, 2, 1, 0), 0.0),
    "apriltag3": ((1, 0, 3, 2), -0.5),
    "eth": ((1, 0, 3, 2), 0.0),
    "aprilgrid": ((1, 0, 3, 2), 0.0),
}

BY_MESSAGE_TYPE = {
    "apriltag_msgs/msg/ApriltagArrayStamped": "apriltag",
    "apriltag_detector_msgs/msg/ApriltagArrayStamped": "apriltag",
    "apriltag_msgs/msg/AprilTagDetectionArray": "apriltag3",
}
UNCHECKED = {"isaac_ros_apriltag_interfaces/msg/AprilTagDetectionArray"}


def order_for(name: str, msgtype: str | None = None) -> str:
    """The concrete order: ``name``, or for ``auto`` the one of ``msgtype`` (else ``opencv``)."""
    if name != "auto":
        return name
    if msgtype in UNCHECKED:
        log.warning(
            "%s: its detector's corner order has not been checked; taking OpenCV's. Set "
            "input.corner_order if tags come out turned by 90 or 180 degrees",
            msgtype,
        )
    return BY_MESSAGE_TYPE.get(msgtype or "", "opencv")


def to_opencv(corners_px: np.ndarray, order: str) -> np.ndarray:
    """The 4x2 corners of a detector with corner order ``order``, in OpenCV's order and pixels."""
    spec = CORNER_ORDERS[order]
    if spec is None:
        raise ValueError("resolve 'auto' with order_for() first")
    perm, offset = spec
    return np.asarray(corners_px, dtype=np.float64)[list(perm)] + offset


def from_opencv(corners_px: np.ndarray, order: str) -> np.ndarray:
    """The inverse of :func:`to_opencv`: OpenCV-order corners as that detector writes them."""
    spec = CORNER_ORDERS[order]
    if spec is None:
        raise ValueError("resolve 'auto' with order_for() first")
    perm, offset = spec
    out = np.empty((4, 2))
    out[list(perm)] = np.asarray(corners_px, dtype=np.float64) - offset
    return out
