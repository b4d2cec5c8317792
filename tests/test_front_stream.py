"""The streamed front end: detection threads, the feeder and the batches of observations give
what one thread all at once gives, bit for bit, whatever the threads' timing."""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import random
import threading
import time

import numpy as np
import pytest

from conftest import run_cli
from tagslam.core.config import load_config
from tagslam.detection import detect as det_mod
from tagslam.detection.detect import DetectionStream, detect_sequence
from tagslam.detection.observe import make_observations, observe_frames
from tagslam.io.sequence import read_sequence
from tagslam.pipeline.front import FrontStream


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    from tagslam.sim.simulate import simulate

    root = tmp_path_factory.mktemp("stream")
    return simulate("corridor", root / "corridor", seed=3, frames=40)


def _same_detections(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    for f in a:
        assert [(d.tag_id, d.camera) for d in a[f]] == [(d.tag_id, d.camera) for d in b[f]]
        for x, y in zip(a[f], b[f], strict=True):
            assert x.corners_px.tobytes() == y.corners_px.tobytes()


def _same_observations(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for f in a:
        assert [o.tag_id for o in a[f]] == [o.tag_id for o in b[f]]
        for x, y in zip(a[f], b[f], strict=True):
            for name in ("T_cam_tag", "covariance", "T_cam_tag_alt", "covariance_alt"):
                u, v = getattr(x, name), getattr(y, name)
                assert (u is None) == (v is None)
                assert u is None or u.tobytes() == v.tobytes()
            assert x.reprojection_error_px == y.reprojection_error_px


def test_threads_give_the_detections_of_one_thread(rendered, tmp_path):
    seq = read_sequence(rendered)
    cfg = load_config("corridor").detector
    one = detect_sequence(seq, dataclasses.replace(cfg, workers=1, cache=False))
    two = detect_sequence(seq, dataclasses.replace(cfg, workers=2, cache=False))
    _same_detections(one.detections, two.detections)
    assert one.count > 50
    stream = DetectionStream(seq, dataclasses.replace(cfg, workers=2, cache=False))
    assert stream.streamed  # image files: frame by frame
    frames = [f for f, _ in stream]
    assert frames == [f.index for f in seq.frames]
    assert stream.result is not None
    _same_detections(one.detections, stream.result.detections)


def test_observations_in_batches_are_those_of_all_at_once(rendered):
    seq = read_sequence(rendered)
    cfg = load_config("corridor")
    dets = detect_sequence(seq, dataclasses.replace(cfg.detector, cache=False)).detections
    every = make_observations(dets, seq, cfg.observation)
    by_frame = {}
    for f, ds in dets.items():
        by_frame.update(observe_frames({f: ds}, seq, cfg.observation).observations)
    _same_observations(every.observations, by_frame)
    streamed = FrontStream(seq, cfg, cache_dir=None).complete()
    _same_observations(every.observations, streamed.obs.observations)
    assert streamed.obs.rejected == every.rejected


def test_optimize_threaded_unthreaded_and_from_the_cache_are_identical(rendered, tmp_path):
    outs = []
    for name, workers in (("two", 2), ("one", 1), ("cached", 2)):
        out = tmp_path / name
        args = ["-q", "optimize", rendered, "--out", out, "--no-progress", "--no-plots"]
        args += ["--cache-dir", tmp_path / ("cache-" + name if name != "cached" else "cache-two")]
        args += ["--set", f"detector.workers={workers}"]
        if name != "cached":
            args.append("--overwrite")
        assert run_cli(*args) == 0
        outs.append(out)
    for f in ("tags.yaml", "trajectory.tum", "poses.yaml", "factor_errors.csv"):
        texts = [(o / f).read_bytes() for o in outs]
        assert texts[0] == texts[1] == texts[2], f
    caches = [next((tmp_path / c).glob("*.csv")).read_bytes() for c in ("cache-two", "cache-one")]
    assert caches[0] == caches[1]  # detections.csv format, exact corners, same order


def test_results_come_in_job_order_whatever_the_timing():
    rng = random.Random(5)
    delays = [rng.uniform(0.0, 0.004) for _ in range(150)]

    def work(job):
        time.sleep(delays[job[0]])
        return job[0], job[1], [], ""

    jobs = ((k, "", None, "") for k in range(150))
    with cf.ThreadPoolExecutor(max_workers=3) as pool:
        got = [r[0] for r in det_mod._in_order(pool, work, jobs)]
    assert got == list(range(150))


def test_an_error_drawing_the_jobs_comes_after_the_results_before_it():
    def jobs():
        for k in range(5):
            yield k, "", None, ""
        raise ValueError("bad image stream")

    got = []
    with cf.ThreadPoolExecutor(max_workers=2) as pool, pytest.raises(ValueError, match="bad"):
        for r in det_mod._in_order(pool, lambda j: (j[0], "", [], ""), jobs()):
            got.append(r[0])
    assert got == [0, 1, 2, 3, 4]


def test_a_consumer_that_stops_early_stops_the_feeder():
    drawn = []

    def jobs():
        for k in range(10_000):
            drawn.append(k)
            yield k, "", None, ""

    before = threading.active_count()
    with cf.ThreadPoolExecutor(max_workers=2) as pool:
        it = det_mod._in_order(pool, lambda j: (j[0], "", [], ""), jobs())
        assert [next(it)[0] for _ in range(3)] == [0, 1, 2]
        it.close()
    assert len(drawn) < 200  # at most the window ahead, not the whole stream
    assert threading.active_count() <= before
    assert np.all(np.diff(drawn) == 1)


def test_corner_residuals_all_at_once_are_those_one_at_a_time(rendered):
    from tagslam.detection.observe import corner_residuals

    seq = read_sequence(rendered)
    cfg = load_config("corridor")
    front = FrontStream(seq, cfg).complete()
    tags: dict[int, tuple[np.ndarray, float]] = {}
    for obs in front.obs.observations.values():
        for o in obs:
            tags.setdefault(o.tag_id, (o.T_robot_tag, o.tag_size))
    poses = {f.index: np.eye(4) for f in seq.frames}
    every = corner_residuals(front.detections.items(), seq, poses, tags)
    alone = []
    for f, dets in front.detections.items():
        for d in dets:
            alone += corner_residuals([(f, [d])], seq, poses, tags)
    assert len(every) == len(alone) > 20
    for (d1, r1), (d2, r2) in zip(every, alone, strict=True):
        assert d1 is d2
        assert r1.tobytes() == r2.tobytes()
