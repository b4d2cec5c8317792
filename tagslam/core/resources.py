"""The data shipped inside the package: config presets and simulator scenarios.

Both are plain YAML folders of the ``tagslam`` package (``tagslam/configs/``,
``tagslam/datasets/``; the repository's top-level ``configs/`` and ``datasets/`` link there), found
with :mod:`importlib.resources` so that an installed wheel has them as a checkout does
(``.ci/wheel-check`` installs the wheel and uses it from outside the checkout).
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path


def _bundled(folder: str) -> Path:
    # tagslam installs as a folder (never zipped), so the resource is a real directory
    return Path(str(files("tagslam").joinpath(folder)))


CONFIG_DIR = _bundled("configs")
DATASETS_DIR = _bundled("datasets")


def names_in(folder: Path) -> list[str]:
    """The ``*.yaml`` files of a bundled folder, by stem, sorted."""
    return sorted(p.stem for p in folder.glob("*.yaml"))
