"""Boards: tags printed on one rigid sheet, whose poses relative to the sheet are known.

A board's layout is ``T_board_tag`` per tag id. :func:`grid_layout` makes the regular grids that
TagSLAM's ``board`` and ``staggered_board`` bodies describe (and a Kalibr AprilGrid is, up to
where its origin is); :mod:`tagslam.io.tagslam_setup` reads them, and the isam2 and batch
backends estimate a board's pose once any of its tags is seen (``tags.boards``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from tagslam.core.geometry import T_to_pos_quat, make_T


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
    row r, column c at ``(c p, r p, 0)``, ids row by row (columns along +x, rows along +y; a
    Kalibr AprilGrid runs the other way: :func:`aprilgrid_layout`).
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


def aprilgrid_layout(
    start_id: int, rows: int, columns: int, tag_size: float, tag_spacing: float
) -> list[tuple[int, np.ndarray]]:
    """``(id, T_board_tag)`` of a Kalibr AprilGrid (``tagRows``, ``tagCols``, ``tagSize``,
    ``tagSpacing``; ids row by row from ``start_id``, its ``codeOffset``).

    In the tags' own frame (x right, y up as the tag's code reads, :mod:`tagslam.core.geometry`)
    the ids run along -x and the rows along -y: :func:`grid_layout` with x and y negated. Real
    grids say so (EuRoC.png, phone_000.jpg: tag 1 at -0.115 m along tag 0's x, tag 6 at -0.113 m
    along its y, with OpenCV's and ETH's detectors alike); ``tests/test_kalibr_target.py``
    checks it on EuRoC.png.
    """
    out = []
    for tid, T in grid_layout(start_id, rows, columns, tag_size, tag_spacing):
        T = T.copy()
        T[:2, 3] *= -1.0
        out.append((tid, T))
    return out


def board_entry(
    name: str, tags: list[tuple[int, np.ndarray, float, float]]
) -> dict[str, Any] | None:
    """The ``tags.boards`` config entry of a board: ``(id, T_board_tag, sigma_trans m,
    sigma_rot rad)`` per tag, each sigma floored at 1e-6; None for a board without tags."""
    entries = []
    for tid, T_board_tag, s_trans, s_rot in tags:
        p, q = T_to_pos_quat(T_board_tag)
        entries.append(
            {
                "id": int(tid),
                "position": [float(x) for x in p],
                "orientation": [float(x) for x in q],
                "sigma_rot": float(max(s_rot, 1e-6)),
                "sigma_trans": float(max(s_trans, 1e-6)),
            }
        )
    return {"name": name, "tags": entries} if entries else None
