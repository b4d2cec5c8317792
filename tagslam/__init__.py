"""tagslam: fiducial-marker SLAM with a jointly optimised factor graph (GTSAM iSAM2).

Heavy modules (gtsam, OpenCV, rerun) are imported lazily, so ``import tagslam`` is quick.
The stage functions are re-exported here for notebook use::

    import tagslam
    seq = tagslam.read_sequence("runs/corridor")
    result = tagslam.optimize(seq, tagslam.load_config("default"))
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

_LAZY = {
    "read_sequence": ("tagslam.sequence", "read_sequence"),
    "load_config": ("tagslam.config", "load_config"),
    "Config": ("tagslam.config", "Config"),
    "optimize": ("tagslam.pipeline", "optimize"),
    "simulate": ("tagslam.simulate", "simulate"),
    "detect_sequence": ("tagslam.detect", "detect_sequence"),
    "make_observations": ("tagslam.observe", "make_observations"),
    "evaluate_result": ("tagslam.evaluate", "evaluate_result"),
    "compare_results": ("tagslam.evaluate", "compare_results"),
    "TagslamError": ("tagslam.errors", "TagslamError"),
}

__all__ = list(_LAZY) + ["__version__"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'tagslam' has no attribute {name!r}")
