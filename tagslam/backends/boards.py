"""The boards of a config as the factor graph holds them: a key per board, each one's layout.

The graph's part is :mod:`~tagslam.backends.graph_boards`; :class:`BoardLayouts` is the state it
keeps in :class:`~tagslam.backends.graph_state.BuilderState`.
"""

from __future__ import annotations

import gtsam
import numpy as np

from tagslam.core.config import Config
from tagslam.core.geometry import T_from_pos_quat

# The layout factors' sigmas are held at least this (rad, m): a between factor of 1e-6 rad across
# a board's lever arm makes iSAM2's Cholesky report an indeterminate system and fall back to QR
# (measured: 3e-6 and 1e-5 solve, tests/test_boards.py); 1e-5 is still 100x below what a view
# of a tag measures, so the board stays as rigid as its layout says.
MIN_LAYOUT_SIGMA = 1e-5


def B(board: int) -> int:
    """The key of a board's pose ``T_world_board``."""
    return gtsam.symbol("b", board)


class BoardLayouts:
    """The boards of a config: each one's name, ``T_board_tag`` and layout sigmas (rad, m; at
    least ``MIN_LAYOUT_SIGMA``) per tag, which board each tag is on, and which boards are in the
    graph (``placed``)."""

    def __init__(self, cfg: Config) -> None:
        self.names: list[str] = []
        self.layouts: list[dict[int, np.ndarray]] = []
        self.sigmas: list[dict[int, tuple[float, float]]] = []
        self.board_of: dict[int, int] = {}
        self.placed: set[int] = set()
        for i, b in enumerate(cfg.tags.boards):
            self.names.append(b.name or f"board {i}")
            layout, sigmas = {}, {}
            for k in b.tags:
                assert k.id is not None and k.position is not None  # Config.validate checks
                tid = int(k.id)
                layout[tid] = T_from_pos_quat(np.array(k.position), np.array(k.orientation))
                sigmas[tid] = (
                    max(float(k.sigma_rot), MIN_LAYOUT_SIGMA),
                    max(float(k.sigma_trans), MIN_LAYOUT_SIGMA),
                )
                self.board_of[tid] = i
            self.layouts.append(layout)
            self.sigmas.append(sigmas)
