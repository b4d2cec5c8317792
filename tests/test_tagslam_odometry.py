"""A TagSLAM setup's odometry paired with the frames as TagSLAM's sync pairs it
(:mod:`tagslam.io.tagslam_odometry`)."""

from __future__ import annotations

import numpy as np

from tagslam.core.geometry import make_T
from tagslam.core.records import Odometry
from tagslam.io.tagslam_odometry import paired_odometry


def odometry(stamps: list[float]) -> Odometry:
    """Messages at ``stamps``, message k at x = k m (so a pose names its message)."""
    return Odometry(
        np.array(stamps), np.array([make_T(np.eye(3), [k, 0, 0]) for k in range(len(stamps))])
    )


def message_of(odo: Odometry) -> list[int]:
    return [round(float(T[0, 3])) for T in odo.T_odom_robot]


def test_each_frame_takes_its_nearest_message_at_its_own_stamp():
    frames = np.array([0.0, 0.2, 0.4])
    out = paired_odometry(frames, odometry([-0.05, 0.15, 0.38, 0.6]))
    assert np.allclose(out.stamps, frames) and message_of(out) == [0, 1, 2]


def test_a_frame_whose_nearest_was_taken_takes_the_next_only_if_nearer_than_the_frame_after():
    # test_22's frame 30: its nearest message went to frame 29, it takes the next (0.44 s on),
    # which frame 31 is farther from (0.49 s)
    out = paired_odometry(np.array([0.0, 0.24, 1.17]), odometry([-0.011, 0.68, 1.17]))
    assert np.allclose(out.stamps, [0.0, 0.24, 1.17]) and message_of(out) == [0, 1, 2]
    # test_22's frame 11: the next message is nearer the frame after; the frame gets none
    out = paired_odometry(np.array([0.0, 0.2, 0.45, 1.0]), odometry([-0.05, 0.19, 0.75, 0.98]))
    assert np.allclose(out.stamps, [0.0, 0.2, 1.0]) and message_of(out) == [0, 1, 3]
