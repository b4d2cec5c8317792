"""Agreeing sets made mutually consistent (numpy only): a helper of :mod:`tagslam.backends.gate`.

What agrees with one hypothesis (each source within the gate of it) need not agree with itself:
a moved tag within the gate of one neighbour can be outside that of another. :func:`mutual`
drops such observations until every two left agree, as :func:`~tagslam.backends.gate.consensus`
says its sets do; odometry stays, its disagreement with a tag being the slip rule's.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np


class Source(Protocol):
    """What :func:`mutual_support` reads of a :class:`~tagslam.backends.gate.Hypothesis`."""

    @property
    def tag_id(self) -> int | None: ...
    @property
    def index(self) -> int: ...
    @property
    def solution(self) -> int: ...


# observation index -> the solution of it that agrees, and whether odometry does (gate.Support)
Support = tuple[dict[int, int], bool]


def mutual_support(
    hyps: Sequence[Source], D: np.ndarray, chi2: float, i: int, sup: Support
) -> Support:
    """``sup``, what agrees with hypothesis ``i``, without the observations that disagree with
    another of its observations (:func:`mutual`; ``i`` and odometry stay)."""
    sol, odo = sup
    members = [
        j
        for j, h in enumerate(hyps)
        if (h.tag_id is None and odo) or (h.tag_id is not None and sol.get(h.index) == h.solution)
    ]
    odometry = [j for j in members if hyps[j].tag_id is None]
    left = mutual(members, i, D, chi2, odometry)
    if len(left) == len(members):
        return sup
    kept = {hyps[j].index for j in left if hyps[j].tag_id is not None}
    return {k: v for k, v in sol.items() if k in kept}, odo


def mutual(
    members: list[int], keep: int, D: np.ndarray, chi2: float, fixed: Sequence[int] = ()
) -> list[int]:
    """``members`` (hypothesis indices, ``keep`` among them) without those that disagree with
    another member (squared Mahalanobis distance ``D`` at or over ``chi2``): one at a time the
    member that disagrees with the most others, of those the one farthest from all the rest in
    summed ``D``, never ``keep`` nor one of ``fixed`` (odometry), whose disagreements do not
    count either. The corridor's moved_tag (seed 1, batch): tag 14 after its move, within the
    gate of tag 16 but not of tag 15, entered 25 frames and held the map near its new place,
    16.2 cm tag map error (``tests/test_gate_mutual.py``). Odometry stays: its disagreement
    with a tag is the slip rule's (TagSLAM's test_22, frame 29: odometry within the gate of
    one tag of a pair, outside the other's, rejected as a slip, moved the rig 5.89 -> 7.45 cm)."""
    left = list(members)
    while True:
        sub = D[np.ix_(left, left)]
        tag = np.array([j not in fixed for j in left])
        bad = ((sub >= chi2) & tag[None, :] & tag[:, None]).sum(axis=1)
        if not bad.any():
            return left
        k = max(
            (k for k in range(len(left)) if left[k] != keep and tag[k]),
            key=lambda k: (int(bad[k]), float(sub[k].sum())),
        )
        left.pop(k)
