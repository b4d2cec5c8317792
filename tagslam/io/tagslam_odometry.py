"""A TagSLAM setup's odometry as TagSLAM pairs it with the frames (numpy only).

TagSLAM's sync (``tagslam.cpp`` ``processTagsAndOdom``, its approximate sync of the tag and
odometry topics) hands each frame one odometry message and takes that message's pose as the
rig's at the *frame's* stamp (``odometry_processor.cpp`` ``process(t, ...)``); it never
interpolates. tagslam interpolates at the frame's stamp (:func:`tagslam.io.sequence.odometry_at`);
with ``input.tagslam_odometry_pairing`` a TagSLAM setup's odometry is paired as TagSLAM's sync
pairs one tag topic with it:

- each frame, in time order, takes the message nearest its stamp;
- where the frame before took that one, the next message, if this frame is nearer to it than
  the frame after is; else none (TagSLAM leaves such a frame out, tagslam interpolates it
  between its neighbours' pairs).

On TagSLAM's test_22 (T265 odometry a median 40 ms before each fisheye frame, a 0.69 s gap after
frame 29) this pairing alone moves tagslam's track from 5.8 cm RMS of TagSLAM's to 0.44 cm, for
a worse corner fit (``docs/real-data.md``, "The rig's track frame by frame";
``tests/test_tagslam_odometry.py``). Several cameras' sets TagSLAM's sync forms by their span,
which this does not model (test_21: 0.20 cm against 0.17 interpolated), hence off by default.
"""

from __future__ import annotations

import numpy as np

from tagslam.core.records import Odometry


def paired_odometry(frame_stamps: np.ndarray, odometry: Odometry) -> Odometry:
    """``odometry`` resampled at the frames it pairs with (see the module notes): one pose per
    paired frame, stamped with the frame's stamp; the frames without a pair are left out."""
    frames = np.asarray(frame_stamps, dtype=float)
    msgs = odometry.stamps
    stamps: list[float] = []
    poses: list[np.ndarray] = []
    taken = -1  # the message the frame before took
    for i, t in enumerate(frames):
        k = int(np.argmin(np.abs(msgs - t)))
        if k <= taken:
            k = taken + 1
            after = frames[i + 1] if i + 1 < len(frames) else np.inf
            if k >= len(msgs) or abs(msgs[k] - t) > abs(after - msgs[k]):
                continue
        taken = k
        stamps.append(float(t))
        poses.append(odometry.T_odom_robot[k])
    if not stamps:
        return odometry
    return Odometry(np.array(stamps), np.array(poses))
