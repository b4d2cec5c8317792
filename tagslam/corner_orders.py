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
  ``apriltag_msgs/ApriltagArrayStamped``): counter-clockwise in the image from the bottom-left,
  i.e. the tag-frame points ``(-s/2, -s/2), (s/2, -s/2), (s/2, s/2), (-s/2, s/2)``. Checked on
  TagSLAM's own test data: with this order tagslam's tag poses agree with TagSLAM's
  ``reference.bag`` to 0.04-0.6 cm (``tests/test_tagslam_data.py``); with the three other
  reversed orders tags land 1.2-2 m off, and the four unreversed ones face away from the camera.

``auto`` picks by message type (:data:`BY_MESSAGE_TYPE`). apriltag_ros' ROS2
``AprilTagDetectionArray`` (AprilTag 3) is taken to use the same order, which is what the
AprilTag 3 library documents (counter-clockwise), but no recording with an independent pose was
at hand to check it: a warning says so, and ``input.corner_order`` overrides it.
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


UNVERIFIED = {"apriltag_msgs/msg/AprilTagDetectionArray"}


def order_for(name: str, msgtype: str | None = None) -> str:
    """The concrete order: ``name``, or for ``auto`` the one of ``msgtype`` (else ``opencv``)."""
    if name != "auto":
        return name
    if msgtype in UNVERIFIED:
        import logging

        logging.getLogger(__name__).warning(
            "%s: corner order taken as 'apriltag' (AprilTag 3's documented order), not checked against "
            "an independent pose; set input.corner_order if tags come out turned by 90 or 180 degrees",
            msgtype,
        )
    return BY_MESSAGE_TYPE.get(msgtype or "", "opencv")


def to_opencv(corners_px: np.ndarray, order: str) -> np.ndarray:
    """The 4x2 corners of a detector with corner order ``order``, in OpenCV's order."""
    perm = CORNER_ORDERS[order]
    if perm is None:
        raise ValueError("resolve 'auto' with order_for() first")
    return np.asarray(corners_px)[list(perm)]
