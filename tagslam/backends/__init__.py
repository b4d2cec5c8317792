"""Backends behind one interface (:class:`~tagslam.backends.base.Backend`).

``chain`` is the paper's tag chaining (numpy only); ``isam2`` and ``batch`` solve the factor
graph with GTSAM; ``odometry`` is the dead-reckoning baseline. gtsam is imported only when a
graph backend is made.
"""

from __future__ import annotations

from tagslam.backends.base import Backend, FrameInput, FrameOutput
from tagslam.core.config import BACKENDS, Config
from tagslam.core.records import TagSpec


def make_backend(cfg: Config, tags: TagSpec) -> Backend:
    name = cfg.backend.name
    if name == "chain":
        from tagslam.backends.chain import ChainBackend

        return ChainBackend(cfg, tags)
    if name == "isam2":
        from tagslam.backends.isam2 import ISAM2Backend

        return ISAM2Backend(cfg, tags)
    if name == "batch":
        from tagslam.backends.batch import BatchBackend

        return BatchBackend(cfg, tags)
    if name == "odometry":
        from tagslam.backends.odometry import OdometryBackend

        return OdometryBackend(cfg, tags)
    from tagslam.core.errors import ConfigError

    raise ConfigError(f"backend.name: '{name}' is not one of {', '.join(BACKENDS)}")


__all__ = ["Backend", "FrameInput", "FrameOutput", "make_backend"]
