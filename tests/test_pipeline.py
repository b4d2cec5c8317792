"""End to end on a seeded rendered corridor: images -> detections -> observations -> backends."""

from __future__ import annotations

import numpy as np
import pytest

from tagslam.core.config import load_config
from tagslam.io.formats import read_tags_yaml, read_tum
from tagslam.io.sequence import read_sequence
from tagslam.pipeline.optimize import optimize


@pytest.fixture(scope="module")
def corridor(rendered_corridor):
    return read_sequence(rendered_corridor)


@pytest.fixture(scope="module")
def results(corridor, tmp_path_factory):
    out = tmp_path_factory.mktemp("r")
    res = {}
    for name in ("chain", "isam2", "batch"):
        cfg = load_config("default", extra={"backend": {"name": name}})
        res[name] = optimize(corridor, cfg, out=out / name)
    return res


def test_every_backend_finishes_with_a_map_and_a_trajectory(results, corridor):
    for name, r in results.items():
        c = r.report["counts"]
        assert c["tags"] >= 5, name
        assert c["frames_with_pose"] >= 0.9 * len(corridor.frames), name
        gt = r.report["groundtruth"]
        assert gt["tag_map"]["position_rmse_m"] is not None
        if name != "chain":  # the chain has no bound: one flipped first sighting carries on
            assert gt["ate"]["rmse_m"] < 0.10, (name, gt["ate"])


def test_graph_map_is_better_than_chain(results):
    err = {n: r.report["groundtruth"]["tag_map"]["position_rmse_m"] for n, r in results.items()}
    assert err["isam2"] < err["chain"], err
    assert err["batch"] < err["chain"], err


def test_written_files_read_back(results):
    r = results["isam2"]
    tags = read_tags_yaml(r.out / "tags.yaml")
    assert set(tags) == set(r.estimates.tags)
    for tid, t in tags.items():
        assert np.allclose(t.T_world_tag, r.estimates.tags[tid].T_world_tag, atol=1e-8)
        assert t.covariance is not None and np.all(np.linalg.eigvalsh(t.covariance) > 0)
    st, _T = read_tum(r.out / "trajectory.tum")
    assert len(st) == r.report["counts"]["frames_with_pose"]


def test_detections_are_cached_and_a_cached_run_repeats_the_detecting_run(corridor, tmp_path):
    cfg = load_config("default")
    cache = tmp_path / "cache"
    first = optimize(corridor, cfg, cache_dir=cache, out=tmp_path / "a", plots=False)
    again = optimize(corridor, cfg, cache_dir=cache, out=tmp_path / "b", plots=False)
    assert first.report["timings"]["detection_source"] == "images"
    assert again.report["timings"]["detection_source"] == "cache"
    assert again.report["counts"]["detections"] == first.report["counts"]["detections"]
    for name in ("tags.yaml", "trajectory.tum", "trajectory_online.tum"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name


def test_same_input_same_result(corridor):
    cfg = load_config("default")
    a, b = optimize(corridor, cfg), optimize(corridor, cfg)
    for tid in a.estimates.tags:
        assert np.array_equal(a.estimates.tags[tid].T_world_tag, b.estimates.tags[tid].T_world_tag)


def test_report_names_the_least_constrained_tags(results):
    weak = results["isam2"].report["least_constrained_tags"]
    sig = [w["sigma_position_m"] for w in weak]
    assert 1 <= len(weak) <= 5 and sig == sorted(sig, reverse=True) and sig[0] > 0
    assert results["chain"].report["least_constrained_tags"] == []  # the chain has no covariances
