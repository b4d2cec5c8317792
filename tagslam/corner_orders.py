"""Corner orders of tag detectors, and the permutation that brings each to OpenCV's.

tagslam's :class:`~tagslam.records.Detection` holds corners in OpenCV's order: top-left,
top-right, bottom-right, bottom-left of the upright marker, the tag-frame points
``(-s/2, s/2), (s/2, s/2), (s/2, -s/2), (-s/2, -s/2)`` (x right, y up, z out of the tag).

Every cyclic shift or reversal of a square's corners reprojects equally well, so the order
cannot be found from the image; each wrong one turns the pose by 90 or 180 degrees (or mirrors
it). Each order here was established against an independent pose:

* ``opencv``: OpenCV's ArucoDetector (and tagslam's own detections); checked by the simulator,
  whose rendered tags have a known pose (``tests/test_detect.py``).
* ``apriltag``: the AprilTag detectors TagSLAM records (MIT and UMich, in
  ``apriltag_msgs/ApriltagArrayStamped``) and AprilTag 3 / apriltag_ros (``apriltag_msgs/
  AprilTagDetectionArray``): counter-clockwise in the image from the bottom-left, i.e. the
  tag-frame points ``(-s/2, -s/2), (s/2, -s/2), (s/2, s/2), (-s/2, s/2)``. Checked on TagSLAM's
  own test data: with this order tagslam's tag poses agree with TagSLAM's ``reference.bag``
  (``tests/test_tagslam_data.py``), and with the other seven they do not.

``auto`` picks by message type (:data:`BY_MESSAGE_TYPE`).
"""

from __future__ import annotations

import numpy as np

# index into the source's corners, for each OpenCV corner (TL, TR, BR, BL)
CORNER_ORDERS: dict[str, tuple[int, int, int, int] | None] = {
    "auto": None,
    "opencv": (0, 1, 2, 3),
    "apriltag": (3, 2, 1, 0),
}

BY_MESSAGE_TYPE = {
    "apriltag_msgs/msg/ApriltagArrayStamped": "apriltag",
    "apriltag_msgs/msg/AprilTagDetectionArray": "apriltag",
}


def order_for(name: str, msgtype: str | None = None) -> str:
    """The concrete order: ``name``, or for ``auto`` the one of ``msgtype`` (else ``opencv``)."""
    if name != "auto":
        return name
    return BY_MESSAGE_TYPE.get(msgtype or "", "opencv")


def to_opencv(corners_px: np.ndarray, order: str) -> np.ndarray:
    """The 4x2 corners of a detector with corner order ``order``, in OpenCV's order."""
    perm = CORNER_ORDERS[order]
    if perm is None:
        raise ValueError("resolve 'auto' with order_for() first")
    return np.asarray(corners_px)[list(perm)]
