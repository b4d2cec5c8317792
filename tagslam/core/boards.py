"""Boards: tags printed on one rigid sheet, whose poses relative to the sheet are known.

A board's layout is ``T_board_tag`` per tag id. :func:`grid_layout` makes the regular grids that
TagSLAM's ``board`` and ``staggered_board`` bodies describe (and a Kalibr AprilGrid is, up to
where its origin is); :mod:`tagslam.io.tagslam_setup` reads them, and the isam2 and batch
backends estimate a board's pose once any of its tags is seen (``tags.boards``).
"""

from __future__ import annotations

import numpy as np

from tagslam.core.geometry import make_T


def grid_layout(
    start_id: int,
    rows: int,
    columns: int,
    tag_size: float,
    tag_spacing: float,
    staggered: bool = False,
) -> list[tuple[int, np.ndarray]]:
    """``(id, T_board_tag)`` of a grid of equal tags, in id order.

    Every tag has the board frame's orientation; the board origin is the centre of tag
    ``start_id``; the pitch is ``tag_size (1 + tag_spacing)`` (``tag_spacing``: the gap between
    two tags as a fraction of the tag's edge, TagSLAM's and Kalibr's convention). Not staggered:
    row r, column c at ``(c p, r p, 0)``, ids row by row (columns along +x, rows along +y, as a
    Kalibr AprilGrid, whose origin is tag 0's lower-left corner instead: shift by half a tag).
    Staggered (TagSLAM's ``staggered_board``): row r holds the columns ``r mod 2, r mod 2 + 2,
    ...`` at ``(c p, -r p, 0)`` (rows along -y), ids in that order. ``tests/test_boards.py``
    checks both against TagSLAM's test_24 reference poses.
    """
    pitch = float(tag_size) * (1.0 + float(tag_spacing))
    out: list[tuple[int, np.ndarray]] = []
    for r in range(int(rows)):
        if staggered:
            cells = [(c, -r * pitch) for c in range(r % 2, int(columns), 2)]
        else:
            cells = [(c, r * pitch) for c in range(int(columns))]
        for c, y in cells:
            out.append((int(start_id) + len(out), make_T(np.eye(3), [c * pitch, y, 0.0])))
    return out
