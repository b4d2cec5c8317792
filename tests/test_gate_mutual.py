"""A frame's agreeing set is mutually consistent: a source within the gate of one member but not
of the others stays out (tagslam.backends.gate_mutual)."""

from __future__ import annotations

import numpy as np

from tagslam.backends.gate import Hypothesis, consensus
from tagslam.backends.gate_mutual import mutual
from tagslam.core.geometry import make_T

CHI2 = 27.86
C = np.diag([1e-6] * 3 + [1e-2] * 3)  # 10 cm: a tag far along a corridor, its carried covariance


def hyp(x: float, tag: int | None, index: int) -> Hypothesis:
    return Hypothesis(make_T(np.eye(3), [x, 0.0, 0.0]), C, tag, index, 0, 0.0)


def test_a_moved_tag_within_the_gate_of_one_neighbour_only_is_rejected():
    # tags 15 and 16 and odometry agree; tag 14, moved, is within the gate of tag 16 (24.5) but
    # not of tag 15 (50) nor of odometry (36): the corridor's moved_tag (seed 1, batch), where
    # such frames took it in 25 times and held the map at its new place (16.2 cm; 7.2 now)
    hyps = [hyp(0.0, 15, 0), hyp(0.3, 16, 1), hyp(1.0, 14, 2), hyp(0.15, None, -1)]
    c = consensus(hyps, CHI2, 0.5, 30.0, mutual=True)
    assert c is not None and c.solutions == {0: 0, 1: 0} and c.odometry and c.conflict
    # the default (backend.gate_mutual false): the set gathered around tag 16 takes it in
    c = consensus(hyps, CHI2, 0.5, 30.0)
    assert c is not None and c.solutions == {0: 0, 1: 0, 2: 0}


def test_odometry_outside_the_gate_of_one_tag_of_a_pair_stays():
    # TagSLAM's test_22: two tags agree, odometry is within the gate of one (there 23.7, here
    # 24.5) and not of the other (29.8; 32): the step stays, no slip (dropping it moved the
    # rig 5.89 -> 7.45 cm from TagSLAM's)
    hyps = [hyp(0.0, 2, 0), hyp(-0.1, 3, 1), hyp(0.7, None, -1)]
    c = consensus(hyps, CHI2, 0.5, 30.0, mutual=True)
    assert c is not None and c.solutions == {0: 0, 1: 0} and c.odometry


def test_mutual_drops_the_member_that_disagrees_with_most_never_the_reference_nor_odometry():
    D = np.array(
        [
            [0.0, 4.0, 50.0, 1.0],
            [4.0, 0.0, 24.5, 1.0],
            [50.0, 24.5, 0.0, 36.0],
            [1.0, 1.0, 36.0, 0.0],
        ]
    )
    assert mutual([0, 1, 2, 3], 1, D, CHI2) == [0, 1, 3]
    # odometry (3) is never dropped, and its disagreements do not count: tag 2 agrees with
    # tag 1 alone, its disagreement with tag 0 decides
    assert mutual([0, 1, 2, 3], 1, D, CHI2, fixed=[3]) == [0, 1, 3]
    D_odo = np.array([[0.0, 0.0, 23.7], [0.0, 0.0, 29.8], [23.7, 29.8, 0.0]])
    assert mutual([0, 1, 2], 0, D_odo, CHI2, fixed=[2]) == [0, 1, 2]
    # two members that disagree only with each other: the farther from the rest goes
    D2 = np.array([[0.0, 1.0, 2.0], [1.0, 0.0, 30.0], [2.0, 30.0, 0.0]])
    assert mutual([0, 1, 2], 0, D2, CHI2) == [0, 1]
    assert mutual([0, 1, 2], 2, D2, CHI2) == [0, 2]
    assert mutual([0, 1], 0, np.array([[0.0, 1.0], [1.0, 0.0]]), CHI2) == [0, 1]
