"""Localization against a saved map (fixed-lag smoother) and merging maps."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from conftest import one_line_error, run_cli
from tagslam.core.config import load_config
from tagslam.core.errors import ConfigError, ResultError
from tagslam.core.geometry import make_T, rot_z
from tagslam.core.records import TagEstimate
from tagslam.io.formats import read_tags_yaml, write_tags_yaml
from tagslam.io.sequence import read_detections_csv, read_sequence
from tagslam.localization.maps import load_map, merge_maps
from tagslam.pipeline.localize import localize
from tagslam.pipeline.optimize import optimize
from tagslam.sim.simulate import simulate

# The same building driven again (world_seed: the tags where they were) with another seed (other
# pixel noise, another odometry drift), speed and line.
SECOND_RUN = {"trajectory": {"path": {"speed": 0.4, "waypoints": [[2.0, 0.2], [18.0, 0.2]]}}}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("loc")
    mapping = simulate("corridor", root / "mapping", seed=1, frames=400, detections_only=True)
    second = simulate(
        "corridor",
        root / "second",
        seed=2,
        world_seed=1,
        frames=400,
        detections_only=True,
        overrides=SECOND_RUN,
    )
    m = optimize(read_sequence(mapping), load_config("corridor"), out=root / "map", plots=False)
    return {
        "root": root,
        "mapping": mapping,
        "second": second,
        "map": root / "map" / "tags.yaml",
        "map_result": m,
    }


def test_localize_recovers_a_second_run_against_the_first_runs_map(runs):
    r = localize(
        read_sequence(runs["second"]),
        load_config("corridor"),
        runs["map"],
        out=runs["root"] / "loc",
        plots=False,
    )
    c, gt = r.report["counts"], r.report["groundtruth"]
    assert c["frames_with_pose"] == c["frames"] and c["frames_ok"] > 0.95 * c["frames"]
    # the map is good to ~0.5 cm and each frame sees 2-4 tags at 1.5 m: measured 1.1 cm
    assert gt["ate"]["rmse_m"] < 0.03, gt["ate"]
    # online (filtered) and smoothed trajectories are both written, and latency per frame
    out = runs["root"] / "loc"
    assert (out / "trajectory_online.tum").is_file()
    rows = (out / "latency.csv").read_text().splitlines()
    assert rows[0] == "frame,stamp,update_ms,status" and len(rows) == c["frames"] + 1
    # evaluate/compare read it as a result named 'localize'
    from tagslam.eval.evaluate import load_result

    assert load_result(out).method == "localize"


def test_one_world_seed_is_one_building(runs, tmp_path):
    def poses(seq):
        return {
            t: e.T_world_tag for t, e in read_tags_yaml(seq / "groundtruth" / "tags.yaml").items()
        }

    a, b = poses(runs["mapping"]), poses(runs["second"])
    assert a.keys() == b.keys() and all(np.array_equal(a[t], b[t]) for t in a)
    c = poses(simulate("corridor", tmp_path / "other", seed=2, frames=5, detections_only=True))
    assert not all(np.array_equal(a[t], c[t]) for t in a)  # another seed, another building


def test_the_map_file_round_trips(runs):
    tags = load_map(runs["map"])
    est = runs["map_result"].estimates.tags
    assert set(tags) == set(est)
    for t in tags:
        C_map, C_est = tags[t].covariance, est[t].covariance
        assert C_map is not None and C_est is not None
        assert np.allclose(tags[t].T_world_tag, est[t].T_world_tag, atol=1e-8)
        assert np.allclose(C_map, C_est, rtol=1e-5)
    assert load_map(runs["map"].parent).keys() == tags.keys()  # a result folder works too


def test_frames_without_map_tags_coast_on_odometry_and_new_tags_are_listed_and_placed(
    runs, tmp_path
):
    tags = load_map(runs["map"])
    half = {
        t: e
        for t, e in tags.items()
        if e.T_world_tag[0, 3] < tags[min(tags)].T_world_tag[0, 3] + 6.0
    }
    write_tags_yaml(tmp_path / "half.yaml", half.values())
    cfg = load_config("corridor", ["localize.add_new_tags=true"])
    r = localize(
        read_sequence(runs["second"]),
        cfg,
        tmp_path / "half.yaml",
        out=tmp_path / "loc",
        plots=False,
    )
    c = r.report["counts"]
    assert c["frames_odometry_only"] > 20 and c["frames_with_pose"] == c["frames"]
    odo = [f for f, s in r.frame_status.items() if s == "odometry_only"]
    assert min(odo) > 50  # the far end of the corridor, past the map
    new = r.report["tags_not_in_map"]
    detected = {
        d.tag_id
        for ds in read_detections_csv(runs["second"] / "detections.csv").values()
        for d in ds
    }
    listed = {t["id"] for t in new}
    assert listed and listed <= detected - set(half), (listed, detected - set(half))
    # every tag of the first map past the half that the second run saw is listed
    assert (set(read_tags_yaml(runs["map"])) - set(half)) & detected <= listed
    added = r.report["added_tags"]
    assert added and set(added) <= {t["id"] for t in new}
    out_tags = read_tags_yaml(tmp_path / "loc" / "tags.yaml")
    # placed from poses that coast on drifting odometry, so within decimetres, not millimetres
    for t in added:
        assert np.linalg.norm(out_tags[t].T_world_tag[:3, 3] - tags[t].T_world_tag[:3, 3]) < 0.3, t


def test_the_cost_per_frame_stays_bounded(runs, tmp_path):
    # a detections-only run three times as long: the smoother's window must not grow with it
    long = simulate(
        "corridor",
        tmp_path / "long",
        seed=3,
        world_seed=1,
        detections_only=True,
        overrides={
            **SECOND_RUN,
            "max_frames": 2000,
            "trajectory": {
                "path": {
                    "speed": 0.4,
                    "waypoints": [[2.0, 0.2], [18.0, 0.2], [2.0, 0.2], [18.0, 0.2]],
                }
            },
        },
    )
    r = localize(read_sequence(long), load_config("corridor"), runs["map"], plots=False)
    lag_frames = load_config("corridor").localize.lag_s * 10.0  # 10 Hz
    assert r.report["gate"]["window_max"] <= lag_frames + 2
    # and so its time: the median update of the last third no slower than the first third's
    # (a loose factor for a shared machine; the timing targets are in benchmarks/localize.py)
    ms = np.array([float(row[2]) for row in r.tables["latency.csv"][1]])
    n = len(ms) // 3
    assert np.median(ms[-n:]) < 3.0 * np.median(ms[:n])


def test_bad_maps_and_sequences_get_one_line_errors(runs, tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    text = runs["map"].read_text()
    data = __import__("yaml").safe_load(text)
    data["tags"][3]["position"] = [1.0, 2.0]
    bad.write_text(__import__("yaml").safe_dump(data))
    with pytest.raises(ResultError, match=f"tag {data['tags'][3]['id']}: malformed"):
        load_map(bad)
    other = [dataclasses.replace(e, tag_id=t + 1000) for t, e in load_map(runs["map"]).items()]
    write_tags_yaml(tmp_path / "other.yaml", other)
    assert (
        run_cli(
            "localize",
            runs["second"],
            "--map",
            tmp_path / "other.yaml",
            "--out",
            tmp_path / "x",
            "--no-progress",
        )
        == 2
    )
    assert "share no id with the map" in one_line_error(capsys)
    assert not (tmp_path / "x").exists()
    with pytest.raises(ConfigError, match=r"localize.map_uncertainty"):
        load_config("corridor", ["localize.map_uncertainty=loose"])


# --- merge-maps ---------------------------------------------------------------------------------


def _map(n: int = 8) -> dict[int, TagEstimate]:
    C = np.diag([1e-6] * 3 + [1e-5] * 3)
    return {
        i: TagEstimate(i, "tag36h11", 0.16, make_T(rot_z(0.1 * i), [0.6 * i, 1.5, 0.4]), C, 10)
        for i in range(n)
    }


def test_merge_maps_aligns_on_shared_tags_and_fuses_them():
    truth = _map()
    T_second_first = make_T(rot_z(0.7), [3.0, -2.0, 0.1])  # the second map has its own frame
    first = {i: truth[i] for i in range(5)}
    second = {
        i: dataclasses.replace(truth[i], T_world_tag=T_second_first @ truth[i].T_world_tag)
        for i in range(3, 8)
    }
    m = merge_maps(first, second)
    assert m.shared == [3, 4] and m.added == [5, 6, 7] and not m.conflicting
    assert np.allclose(m.T_first_second, np.linalg.inv(T_second_first), atol=1e-9)
    for i in range(8):
        assert np.allclose(m.tags[i].T_world_tag, truth[i].T_world_tag, atol=1e-9), i
    # two equal covariances fuse to half of one
    assert m.tags[3].covariance is not None and truth[3].covariance is not None
    assert np.allclose(m.tags[3].covariance, 0.5 * truth[3].covariance)


def test_a_shared_tag_that_moved_between_runs_is_reported_and_left_out_of_the_fit():
    truth = _map()
    first = {i: truth[i] for i in range(6)}
    second = {i: truth[i] for i in range(2, 8)}
    second[4] = dataclasses.replace(
        second[4], T_world_tag=make_T(np.eye(3), [0.3, 0, 0]) @ second[4].T_world_tag
    )
    m = merge_maps(first, second)
    assert m.conflicting == [4] and m.residual_m[4] > 0.25
    assert np.allclose(m.tags[4].T_world_tag, first[4].T_world_tag)  # the first map's kept
    assert np.allclose(m.T_first_second, np.eye(4), atol=1e-9)
    with pytest.raises(ResultError, match="shares no tag"):
        merge_maps({0: truth[0]}, {1: truth[1]})


def test_merge_maps_cli_writes_tags_and_report(tmp_path, capsys):
    truth = _map()
    write_tags_yaml(tmp_path / "a.yaml", [truth[i] for i in range(5)])
    write_tags_yaml(tmp_path / "b.yaml", [truth[i] for i in range(3, 8)])
    assert (
        run_cli("merge-maps", tmp_path / "a.yaml", tmp_path / "b.yaml", "--out", tmp_path / "m")
        == 0
    )
    assert set(read_tags_yaml(tmp_path / "m" / "tags.yaml")) == set(range(8))
    rep = json.loads((tmp_path / "m" / "merge.json").read_text())
    assert rep["steps"][0]["shared_tags"] == [3, 4]
    assert (
        run_cli(
            "merge-maps", tmp_path / "a.yaml", tmp_path / "missing.yaml", "--out", tmp_path / "n"
        )
        == 2
    )
    assert "missing.yaml" in one_line_error(capsys)


def test_without_odometry_a_frame_past_the_map_is_lost_not_unlocalized(runs, tmp_path):
    tags = load_map(runs["map"])
    half = {
        t: e
        for t, e in tags.items()
        if e.T_world_tag[0, 3] < tags[min(tags)].T_world_tag[0, 3] + 6.0
    }
    write_tags_yaml(tmp_path / "half.yaml", half.values())
    r = localize(
        read_sequence(runs["second"]),
        load_config("corridor", ["odometry.use=false"]),
        tmp_path / "half.yaml",
    )
    c = r.report["counts"]
    assert c["frames_lost"] > 20 and c["frames_odometry_only"] == 0
    first = min(f for f, s in r.frame_status.items() if s == "ok")
    assert all(s != "not_localized" for f, s in r.frame_status.items() if f > first)
