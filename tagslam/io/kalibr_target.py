"""Kalibr calibration targets (``--target aprilgrid.yaml``): one rigid board of known layout.

Kalibr's target file (``target_type: aprilgrid``, ``tagCols``, ``tagRows``, ``tagSize`` the
black square's edge in m, ``tagSpacing`` the gap between two tags as a fraction of ``tagSize``,
optional ``codeOffset`` the first tag's id) becomes a config fragment: the grid as one of
``tags.boards`` (:func:`tagslam.core.boards.aprilgrid_layout`, ids row by row from ``codeOffset``),
its tags' size in ``tags.sizes``, and the detector's family and border (tag36h11 with a 2-bit
border, as Kalibr prints them). The isam2 and batch backends then estimate one board pose, so a
few views of a few tags place the whole grid. Other target types (checkerboard, circlegrid)
have no tags and are an error naming the file (``tests/test_kalibr_target.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tagslam.core.boards import aprilgrid_layout, board_entry
from tagslam.core.errors import ConfigError
from tagslam.io.formats import read_yaml

# The layout's sigma (m and rad) in the graph: Kalibr takes the printed grid as exact; 1e-5 is
# the tightest the board factors solve with Cholesky (tagslam.backends.boards.MIN_LAYOUT_SIGMA).
TARGET_SIGMA = 1e-5


@dataclass(frozen=True)
class AprilGridTarget:
    """A Kalibr AprilGrid's layout."""

    rows: int
    cols: int
    tag_size: float  # m, the black square's edge
    tag_spacing: float  # the gap between two tags / tag_size
    code_offset: int = 0  # the id of the first tag
    name: str = "aprilgrid"

    @property
    def ids(self) -> range:
        return range(self.code_offset, self.code_offset + self.rows * self.cols)


def _positive(doc: dict, key: str, path: Path, kind: type) -> Any:
    if key not in doc:
        raise ConfigError(f"{path}: a Kalibr aprilgrid target needs {key!r}")
    v = doc[key]
    ok = isinstance(v, int | float) and not isinstance(v, bool) and v > 0
    if kind is int:
        ok = ok and float(v).is_integer()
    if not ok:
        what = "a whole number above 0" if kind is int else "a number above 0"
        raise ConfigError(f"{path}: {key} must be {what}, got {v!r}")
    return kind(v)


def read_kalibr_target(path: Path) -> AprilGridTarget:
    """The AprilGrid of Kalibr target file ``path``; anything else a one-line ConfigError."""
    path = Path(path)
    doc = read_yaml(path, ConfigError)
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: not a Kalibr target (expected a mapping with target_type)")
    kind = doc.get("target_type")
    if kind != "aprilgrid":
        raise ConfigError(
            f"{path}: target_type {kind!r}: only Kalibr's 'aprilgrid' has tags tagslam can map"
        )
    spacing = doc.get("tagSpacing")
    if not isinstance(spacing, int | float) or isinstance(spacing, bool) or spacing < 0:
        raise ConfigError(f"{path}: tagSpacing must be a number of 0 or more, got {spacing!r}")
    offset = doc.get("codeOffset", 0)
    if not isinstance(offset, int) or isinstance(offset, bool) or offset < 0:
        raise ConfigError(f"{path}: codeOffset must be a whole number of 0 or more, got {offset!r}")
    return AprilGridTarget(
        rows=_positive(doc, "tagRows", path, int),
        cols=_positive(doc, "tagCols", path, int),
        tag_size=_positive(doc, "tagSize", path, float),
        tag_spacing=float(spacing),
        code_offset=offset,
        name=path.stem,
    )


def target_config(target: AprilGridTarget) -> dict[str, Any]:
    """The config fragment of ``target``: its board, its tags' size, the detector's family."""
    layout = aprilgrid_layout(
        target.code_offset, target.rows, target.cols, target.tag_size, target.tag_spacing
    )
    board = board_entry(target.name, [(t, T, TARGET_SIGMA, TARGET_SIGMA) for t, T in layout])
    return {
        "detector": {"family": "tag36h11", "marker_border_bits": 2},
        "tags": {"sizes": dict.fromkeys(target.ids, target.tag_size), "boards": [board]},
    }
