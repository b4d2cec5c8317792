"""The front end every pipeline shares: a sequence's detections and observations, and the counts
of what was dropped on the way (ignored ids, ids twice in a frame, failed observations)."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Generator
from dataclasses import dataclass
from pathlib import Path

from tagslam.core.config import Config
from tagslam.core.records import Detection, Observation, Sequence, TagSpec
from tagslam.detection.detect import DetectionResult, DetectionStream
from tagslam.detection.observe import ObservationResult, log_rejections, observe_frames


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
    """Detect (or read the cached detections), drop ``tags.ignore``, observe: all at once."""
    return FrontStream(
        seq, cfg, cache_dir=cache_dir, overwrite_cache=overwrite_cache, progress=progress
    ).complete()


# Frames observed in one batch as they come from detection: the observation stage's cost per
# call is mostly numpy's per-call overhead, which a batch shares (measured on the rendered
# corridor: frame by frame 3.6 s, all at once 0.55 s; on pipeline_speed's bag, per frame,
# batches of 16 0.86 ms, 32 0.65 ms, 64 0.62 ms: at 32 most of it, in the thread that holds the
# GIL against the detection threads); the backend follows this far behind (~1 s at 30 Hz).
OBSERVE_BATCH = 32


class FrontStream:
    """:func:`run_front_end` frame by frame: :meth:`frames` yields ``(frame, detections,
    observations)`` in ``seq.frames`` order while later images are still being detected (see
    :class:`tagslam.detection.detect.DetectionStream`); once it is exhausted, ``front`` is the
    :class:`FrontEnd`, the same whether the frames were taken one by one or all at once.

    Frames are observed ``OBSERVE_BATCH`` at a time, in the same batches whatever the detection
    threads' timing: the numbers do not depend on it (tests/test_front_stream.py).
    """

    def __init__(
        self,
        seq: Sequence,
        cfg: Config,
        *,
        cache_dir: Path | None = None,
        overwrite_cache: bool = False,
        progress: bool = False,
    ) -> None:
        self.seq, self.cfg = seq, cfg
        self.detections = DetectionStream(
            seq, cfg.detector, cache_dir=cache_dir, overwrite=overwrite_cache, progress=progress
        )
        self.front: FrontEnd | None = None

    def complete(self) -> FrontEnd:
        """Every frame at once: the :class:`FrontEnd`."""
        for _ in self.frames():
            pass
        assert self.front is not None
        return self.front

    def frames(self) -> Generator[tuple[int, list[Detection], list[Observation]], None, None]:
        seq, cfg = self.seq, self.cfg
        ignore = set(cfg.tags.ignore)
        kept: dict[int, list[Detection]] = {}
        observations: dict[int, list[Observation]] = {f.index: [] for f in seq.frames}
        rejected: dict[str, int] = {}
        n_ignored, obs_s = 0, 0.0
        batch: dict[int, list[Detection]] = {}
        for frame, dets in self.detections:
            ok = [d for d in dets if d.tag_id not in ignore] if ignore else dets
            n_ignored += len(dets) - len(ok)
            kept[frame] = batch[frame] = ok
            if len(batch) < OBSERVE_BATCH:
                continue
            obs_s += _observe(batch, seq, cfg, observations, rejected)
            yield from ((f, kept[f], observations[f]) for f in batch)
            batch = {}
        obs_s += _observe(batch, seq, cfg, observations, rejected)
        yield from ((f, kept[f], observations[f]) for f in batch)
        det = self.detections.result
        assert det is not None
        obs = ObservationResult(observations, rejected)
        log_rejections(obs, sum(len(v) for v in kept.values()))
        self.front = FrontEnd(det, kept, n_ignored, obs, obs_s * 1e3)


def _observe(
    batch: dict[int, list[Detection]],
    seq: Sequence,
    cfg: Config,
    observations: dict[int, list[Observation]],
    rejected: dict[str, int],
) -> float:
    """Observe ``batch`` into ``observations`` and ``rejected``; the seconds it took."""
    if not batch:
        return 0.0
    t0 = time.perf_counter()
    res = observe_frames(batch, seq, cfg.observation)
    observations.update(res.observations)
    for k, v in res.rejected.items():
        rejected[k] = rejected.get(k, 0) + v
    return time.perf_counter() - t0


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
