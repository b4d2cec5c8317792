"""``input.tagslam_sync``: a TagSLAM setup's frames only where every tag topic has a message.

TagSLAM's exact-time synchroniser (``tagslam.cpp`` ``subscribe``) hands it a set of messages
only when every tag topic has one at that stamp; a frame that lacks one camera's message is never
processed. (With ``use_approximate_sync`` ROS's policy forms sets by span, not modelled: the
option then keeps every frame.) tagslam uses every frame by default; the
option keeps only those sets (``tagslam.io.sources.tagslam_synced``), to compare with TagSLAM on
the same input.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tagslam.core.config import load_config
from tagslam.io.sources import SourceOptions, open_source, tagslam_synced

TEST_2 = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "tagslam_test" / "test_2"
CORNERS = np.zeros((4, 2))


def _msgs() -> list[tuple[float, str, list[tuple[int, np.ndarray]]]]:
    """Four frames of two cameras: both at 1.0 and 3.0, /a alone at 2.0, /b alone at 4.0
    (3.0's /b message empty: an empty message is a message)."""
    return [
        (1.0, "/a", [(1, CORNERS)]),
        (2.0, "/a", [(2, CORNERS), (3, CORNERS)]),
        (3.0, "/a", [(1, CORNERS)]),
        (4.0, "/b", [(4, CORNERS)]),
        (1.0, "/b", [(1, CORNERS)]),
        (3.004, "/b", []),
    ]


def test_only_the_frames_with_a_message_of_every_topic_are_kept() -> None:
    kept = tagslam_synced(Path("x.bag"), _msgs(), ["/a", "/b"], 0.0)
    assert [(t, topic) for t, topic, _ in kept] == [(1.0, "/a"), (1.0, "/b")]
    # a sync tolerance (input.sync_tolerance_s): 3.0 and 3.004 are one frame, of both topics;
    # the messages stay in their order
    kept = tagslam_synced(Path("x.bag"), _msgs(), ["/a", "/b"], 0.02)
    assert [(t, topic) for t, topic, _ in kept] == [
        (1.0, "/a"),
        (3.0, "/a"),
        (1.0, "/b"),
        (3.004, "/b"),
    ]
    # use_approximate_sync: ROS's sets by span are not modelled, every message stays
    assert tagslam_synced(Path("x.bag"), _msgs(), ["/a", "/b"], 0.02, approximate=True) == _msgs()
    # one camera: every frame has its message
    one = [m for m in _msgs() if m[1] == "/a"]
    assert tagslam_synced(Path("x.bag"), one, ["/a"], 0.0) == one


@pytest.mark.skipif(not TEST_2.is_dir(), reason="the shared TagSLAM data is absent")
def test_test_2_keeps_the_frames_tagslam_processed() -> None:
    """test_2: 333 of 1,111 frames lack one of the two cameras' messages (1,436 detections);
    TagSLAM's result (reference.bag) has poses for 461 frames, all among the 778 kept."""
    counts = {}
    for sync in (False, True):
        cfg = load_config("default", overrides=[f"input.tagslam_sync={str(sync).lower()}"])
        seq, _ = open_source(TEST_2, cfg, SourceOptions())
        n = sum(len(v) for v in (seq.detections or {}).values())
        counts[sync] = (len(seq.frames), n)
    assert counts[False] == (1111, 5712)
    assert counts[True] == (778, 5712 - 1436)


def test_no_frame_with_every_topic_is_one_line_error_not_an_empty_result() -> None:
    """Cameras that never publish together (/a alone at 2.0, /b alone at 4.0): TagSLAM would
    process no frame; an empty result that looks complete would hide it."""
    from tagslam.core.errors import SequenceError

    alone = [m for m in _msgs() if m[0] in (2.0, 4.0)]
    with pytest.raises(SequenceError, match=r"x.bag: input.tagslam_sync: none of its 2 frames"):
        tagslam_synced(Path("x.bag"), alone, ["/a", "/b"], 0.0)
