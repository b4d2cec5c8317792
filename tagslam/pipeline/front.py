"""The front end every pipeline shares: a sequence's detections and observations, and the counts
of what was dropped on the way (ignored ids, ids twice in a frame, failed observations)."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

from tagslam.core.config import Config
from tagslam.core.records import Detection, Sequence, TagSpec
from tagslam.detection.detect import DetectionResult, detect_sequence
from tagslam.detection.observe import ObservationResult, make_observations


@dataclass
class FrontEnd:
    """Detections (all, and without ``tags.ignore``) and the observations made of them."""

    det: DetectionResult
    detections: dict[int, list[Detection]]  # by frame, ignored ids dropped
    n_ignored: int
    obs: ObservationResult
    obs_ms: float  # observation stage, ms in all

    def rejected(self, backend_rejected: dict[str, int], skip_zero: bool = False) -> dict[str, int]:
        """Rejections by reason: the observation stage's, the backend's (``skip_zero``: a frame
        placed later, revisited, takes its count back), ids twice in a frame, ignored ids."""
        rejected = dict(self.obs.rejected)
        for k, v in backend_rejected.items():
            if v or not skip_zero:
                rejected[k] = rejected.get(k, 0) + v
        if self.det.duplicate_ids:
            rejected["duplicate_id_in_frame"] = (
                rejected.get("duplicate_id_in_frame", 0) + self.det.duplicate_ids
            )
        if self.n_ignored:
            rejected["ignored_tag"] = self.n_ignored
        return rejected


def run_front_end(
    seq: Sequence,
    cfg: Config,
    *,
    cache_dir: Path | None = None,
    overwrite_cache: bool = False,
    progress: bool = False,
) -> FrontEnd:
    """Detect (or read the cached detections), drop ``tags.ignore``, observe."""
    det = detect_sequence(
        seq, cfg.detector, cache_dir=cache_dir, overwrite=overwrite_cache, progress=progress
    )
    detections, n_ignored = drop_ignored(det.detections, set(cfg.tags.ignore))
    t_obs = time.perf_counter()
    obs = make_observations(detections, seq, cfg.observation)
    return FrontEnd(det, detections, n_ignored, obs, (time.perf_counter() - t_obs) * 1e3)


def apply_tags_config(seq: Sequence, cfg: Config) -> Sequence:
    """The sequence with the configuration's tag sizes (``tags.size``, ``tags.sizes``) applied."""
    t = cfg.tags
    if t.size is None and not t.sizes:
        return seq
    spec = TagSpec(
        seq.tags.family,
        t.size if t.size is not None else seq.tags.default_size,
        {**seq.tags.sizes, **t.sizes},
    )
    return dataclasses.replace(seq, tags=spec)


def drop_ignored(
    detections: dict[int, list[Detection]], ignore: set[int]
) -> tuple[dict[int, list[Detection]], int]:
    """Detections without the ids of ``tags.ignore``, and how many were dropped."""
    if not ignore:
        return detections, 0
    kept = {f: [d for d in ds if d.tag_id not in ignore] for f, ds in detections.items()}
    return kept, sum(len(ds) for ds in detections.values()) - sum(len(ds) for ds in kept.values())
