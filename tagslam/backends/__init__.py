"""Backends behind one interface (:class:`~tagslam.backends.base.Backend`).

``chain`` is the paper's tag chaining (numpy only); ``isam2`` and ``batch`` solve the factor
graph with GTSAM; ``odometry`` is the dead-reckoning baseline. gtsam is imported only when a graph backend is made.
"""

from __future__ import annotations

from ..config import BACKENDS, Config
from ..records import TagSpec
from .base import Backend, FrameInput, FrameOutput


def make_backend(cfg: Config, tags: TagSpec) -> Backend:
    name = cfg.backend.name
    if name == "chain":
        from .chain import ChainBackend

        return ChainBackend(cfg, tags)
    if name == "isam2":
        from .isam2 import ISAM2Backend

        return ISAM2Backend(cfg, tags)
    if name == "batch":
        from .batch import BatchBackend

        return BatchBackend(cfg, tags)
    if name == "odometry":
        from .odometry import OdometryBackend

        return OdometryBackend(cfg, tags)
    from ..errors import ConfigError

    raise ConfigError(f"backend.name: '{name}' is not one of {', '.join(BACKENDS)}")


__all__ = ["Backend", "FrameInput", "FrameOutput", "make_backend"]
