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
    "localize": ("tagslam.localize", "localize"),
    "load_map": ("tagslam.maps", "load_map"),
    "merge_maps": ("tagslam.maps", "merge_maps"),
    "run_mcl": ("tagslam.mcl", "run_mcl"),
    "TagslamError": ("tagslam.errors", "TagslamError"),
}

__all__ = list(_LAZY) + ["__version__"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'tagslam' has no attribute {name!r}")


def callable_module(module_name: str, function_name: str) -> None:
    """Make the module ``module_name`` callable as its function ``function_name``.

    ``tagslam.simulate`` and ``tagslam.localize`` name both a function of the API and a submodule:
    once the submodule is imported, ``tagslam.simulate`` *is* the module (the import binds it
    there), so the API's second call would call a module. Calling the module calls the function,
    and ``import tagslam.simulate as sim`` still gives the module.
    """
    import sys
    import types

    module = sys.modules[module_name]

    class _CallableModule(types.ModuleType):
        def __call__(self, *args: Any, **kwargs: Any) -> Any:
            return getattr(self, function_name)(*args, **kwargs)

    module.__class__ = _CallableModule
