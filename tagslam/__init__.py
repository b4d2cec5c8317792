"""tagslam: fiducial-marker SLAM with a jointly optimised factor graph (GTSAM iSAM2).

The stages are subpackages, each importing only those below it (``tests/test_layout.py``):

    core/          records, geometry and conventions, typed configuration, errors (numpy only)
    io/            files and recordings: sequences, calibrations, bags, TagSLAM setups, results
    detection/     images -> tag detections -> camera-from-tag observations (OpenCV)
    backends/      observations -> tag map and trajectory (isam2 | batch | chain | odometry; gtsam)
    eval/          metrics, evaluation against ground truth, plots, summaries
    sim/           the seeded simulator: worlds, trajectories, rendered images, faults, laser
    localization/  saved maps (load, merge) and the particle-filter baseline
    viz/           the rerun sink (the one place rerun is imported)
    pipeline/      the only modules that know the whole chain: optimize, localize, mcl
    cli/           the ``tagslam`` command, one module per subcommand

The functions a notebook needs are importable from here; heavy modules (gtsam, OpenCV, rerun)
load only when one of them is first used, so ``import tagslam`` is quick::

    import tagslam
    seq = tagslam.read_sequence("runs/corridor")
    result = tagslam.optimize(seq, tagslam.load_config("default"))
"""

from __future__ import annotations

import importlib
from typing import Any

# public name -> (module, attribute); resolved on first use (PEP 562)
_API = {
    "read_sequence": ("tagslam.io.sequence", "read_sequence"),
    "load_config": ("tagslam.core.config", "load_config"),
    "Config": ("tagslam.core.config", "Config"),
    "optimize": ("tagslam.pipeline.optimize", "optimize"),
    "simulate": ("tagslam.sim.simulate", "simulate"),
    "detect_sequence": ("tagslam.detection.detect", "detect_sequence"),
    "make_observations": ("tagslam.detection.observe", "make_observations"),
    "evaluate_result": ("tagslam.eval.evaluate", "evaluate_result"),
    "compare_results": ("tagslam.eval.evaluate", "compare_results"),
    "localize": ("tagslam.pipeline.localize", "localize"),
    "load_map": ("tagslam.localization.maps", "load_map"),
    "merge_maps": ("tagslam.localization.maps", "merge_maps"),
    "run_mcl": ("tagslam.pipeline.mcl", "run_mcl"),
    "TagslamError": ("tagslam.core.errors", "TagslamError"),
}

__all__ = [*_API, "__version__"]


def package_version() -> str:
    """The installed distribution's version; the one place it is written is pyproject.toml."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("tagslam")
    except PackageNotFoundError:  # a source tree on sys.path without an install
        return "0+unknown"


def __getattr__(name: str) -> Any:
    if name == "__version__":  # read when asked: importlib.metadata costs 0.2 s at import
        return package_version()
    if name in _API:
        module, attr = _API[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'tagslam' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
