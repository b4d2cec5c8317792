"""The AMCL-style laser baseline: convergence, the corridor's blind axis, recovery, bad input,
its result folder in evaluate."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import one_line_error, run_cli
from tagslam.core.errors import ConfigError
from tagslam.eval.evaluate import load_result
from tagslam.io.formats import read_csv, read_tum
from tagslam.localization.mcl import (
    MclConfig,
    ParticleFilter,
    bin_codes,
    cluster_labels,
    kld_limit,
    mcl_config,
    systematic_indices,
)
from tagslam.pipeline.mcl import run_mcl
from tagslam.sim import simulate as sim


@pytest.fixture(scope="module")
def short_corridor(tmp_path_factory) -> Path:
    """The corridor's first 25 s: 7 m driven along x from x = 2 m, the end walls out of range."""
    return sim.simulate(
        "corridor",
        tmp_path_factory.mktemp("mcl") / "short",
        seed=1,
        frames=250,
        detections_only=True,
        with_laser=True,
    )


@pytest.fixture(scope="module")
def full_corridor(tmp_path_factory) -> Path:
    return sim.simulate(
        "corridor",
        tmp_path_factory.mktemp("mcl") / "full",
        seed=1,
        detections_only=True,
        with_laser=True,
    )


def _errors(seq: Path, res) -> tuple[np.ndarray, np.ndarray]:
    """Position errors (M, 2) and yaw errors (M,) rad of the result against the truth."""
    gs, gT = read_tum(seq / "groundtruth" / "trajectory.tum")
    k = np.searchsorted(gs, res.stamps - 1e-6)
    T = res.T_world_robot
    dyaw = np.arctan2(T[:, 1, 0], T[:, 0, 0]) - np.arctan2(gT[k, 1, 0], gT[k, 0, 0])
    return T[:, :2, 3] - gT[k, :2, 3], np.arctan2(np.sin(dyaw), np.cos(dyaw))


def test_converges_from_the_known_start_but_not_along_the_corridor(short_corridor):
    res = run_mcl(short_corridor, None, MclConfig(), seed=1)
    r = res.report
    assert r["initial_pose"]["known_start"] and r["initial_pose"]["source"] == "groundtruth"
    assert r["counts"]["frames_with_pose"] == r["counts"]["frames"] == 250
    assert r["counts"]["recoveries"] == 0 and r["counts"]["collapses"] == 0
    e, eyaw = _errors(short_corridor, res)
    # Across the corridor the two walls hold y and the heading: the range noise is 1 cm, the
    # heaviest cluster's sigma_y ~6 cm, its mean's error a few mm.
    assert abs(e[-1, 1]) < 0.03 and abs(math.degrees(eyaw[-1])) < 2.0
    # Along it the laser sees nothing (end walls > 8 m away): x is the motion model's, with
    # AMCL's alphas of 0.2 (a translation sd of 45% per update, 100x the simulated odometry's
    # variance); the side walls weed out the particles that drifted across, and those are the
    # ones that travelled furthest, so the cloud lags by 3-4% of the distance. Bound: 6%.
    distance = r["groundtruth"]["final_position"]["distance_m"]
    assert distance == pytest.approx(7.0, abs=0.1)
    assert np.hypot(*e[-1]) < 0.06 * distance
    # The paper's point: the error along the featureless axis exceeds the error across it, and
    # the filter knows: its cloud is long in x and thin in y.
    rms = np.sqrt((e**2).mean(axis=0))
    assert rms[0] > 5 * rms[1]
    assert r["spread"]["sigma_x_m_median"] > 5 * r["spread"]["sigma_y_m_median"]
    assert r["groundtruth"]["alignment"] == "none"
    assert 100 <= r["counts"]["particles"]["min"] <= r["counts"]["particles"]["max"] <= 5000


def test_dead_start_recovers_by_random_particles(full_corridor):
    # Turned round 1 m ahead of the truth: the side walls fit both ways, so the flipped cloud
    # holds until it drives into the west end wall; the scans' likelihood drops, w_fast falls
    # below w_slow and random particles re-localise heading and y (x stays the corridor's blind
    # axis until the east end wall comes in range).
    res = run_mcl(full_corridor, None, mcl_config(initial_pose="3.0,0.0,3.141592653589793"), seed=1)
    r = res.report
    assert not r["initial_pose"]["known_start"] and r["recovery_enabled"]
    rec = r["recoveries"]
    assert rec and r["counts"]["recoveries"] == len(rec)
    assert all(
        isinstance(x["frame"], int) and x["injected"] > 0 and x["cause"] == "likelihood_drop"
        for x in rec
    )
    e, eyaw = _errors(full_corridor, res)
    first = int(np.searchsorted(res.stamps, rec[0]["stamp"]))
    assert abs(math.degrees(eyaw[first - 1])) > 150  # dead until the first recovery
    assert abs(e[-1, 1]) < 0.05 and abs(math.degrees(eyaw[-1])) < 3.0


def test_collapsed_weights_are_reported_as_recoveries(short_corridor):
    cfg = mcl_config({"collapse_ess_fraction": 0.9, "max_particles": 1000})
    r = run_mcl(short_corridor, None, cfg, seed=2).report
    assert r["counts"]["collapses"] == len(r["collapses"]) > 0
    assert all(isinstance(c["frame"], int) for c in r["collapses"])
    assert any(x["cause"] == "collapse" for x in r["recoveries"])


def test_same_seed_same_result_and_nan_ranges_are_counted(short_corridor, tmp_path):
    cfg = mcl_config({"max_particles": 500})
    a = run_mcl(short_corridor, tmp_path / "a", cfg, seed=4, plots=False)
    b = run_mcl(short_corridor, tmp_path / "b", cfg, seed=4, plots=False)
    assert (tmp_path / "a" / "trajectory.tum").read_bytes() == (
        tmp_path / "b" / "trajectory.tum"
    ).read_bytes()
    c = run_mcl(short_corridor, None, cfg, seed=5)
    assert not np.array_equal(a.T_world_robot, c.T_world_robot)
    # NaN and inf ranges are read as max range and counted.
    import shutil

    seq = tmp_path / "nan"
    shutil.copytree(short_corridor, seq)
    scans = seq / "laser" / "scans.csv"
    lines = scans.read_text().splitlines()
    for k in (5, 50):
        parts = lines[k].split(",")
        parts[3], parts[40] = "nan", "inf"
        lines[k] = ",".join(parts)
    scans.write_text("\n".join(lines) + "\n")
    r = run_mcl(seq, None, cfg, seed=4).report
    assert r["counts"]["nan_ranges"] == 4
    assert b.report["counts"]["nan_ranges"] == 0


def test_bad_inputs_are_one_line_errors(short_corridor, tmp_path, capsys):
    plain = sim.simulate("corridor", tmp_path / "plain", frames=20, detections_only=True)
    assert run_cli("baseline", "mcl", plain, "--out", tmp_path / "o1") == 2
    err = one_line_error(capsys)
    assert "laser/laser.yaml: not found" in err and "--with-laser" in err
    import shutil

    nomap = tmp_path / "nomap"
    shutil.copytree(short_corridor, nomap)
    shutil.rmtree(nomap / "map")
    assert run_cli("baseline", "mcl", nomap, "--out", tmp_path / "o2") == 2
    err = one_line_error(capsys)
    assert "map/map.yaml: not found" in err and "--with-laser" in err
    bad = tmp_path / "bad_map.yaml"
    meta = yaml.safe_load((short_corridor / "map" / "map.yaml").read_text())
    bad.write_text(yaml.safe_dump({k: v for k, v in meta.items() if k != "resolution"}))
    assert run_cli("baseline", "mcl", short_corridor, "--out", tmp_path / "o3", "--map", bad) == 2
    err = one_line_error(capsys)
    assert str(bad) in err and "'resolution'" in err
    assert (
        run_cli(
            "baseline", "mcl", short_corridor, "--out", tmp_path / "o4", "--set", "max_particle=10"
        )
        == 2
    )
    assert "mcl.max_particle: unknown key" in one_line_error(capsys)
    assert (
        run_cli(
            "baseline", "mcl", short_corridor, "--out", tmp_path / "o5", "--initial-pose", "1,2"
        )
        == 2
    )
    assert "--initial-pose" in one_line_error(capsys)
    with pytest.raises(ConfigError, match=r"mcl\.max_particles: must be at least min_particles"):
        mcl_config({"max_particles": 50})
    assert not any((tmp_path / f"o{k}").exists() for k in range(1, 6))


def test_tagslam_evaluate_and_compare_take_an_mcl_result(tmp_path, capsys):
    seq = tmp_path / "corridor"
    assert (
        run_cli(
            "simulate",
            "corridor",
            "--out",
            seq,
            "--frames",
            120,
            "--detections-only",
            "--with-laser",
            "--no-progress",
        )
        == 0
    )
    out = tmp_path / "corridor-mcl"
    assert (
        run_cli(
            "baseline",
            "mcl",
            seq,
            "--out",
            out,
            "--set",
            "max_particles=1000",
            "--no-plots",
            "--no-progress",
        )
        == 0
    )
    assert "mcl on corridor" in capsys.readouterr().out
    report = json.loads((out / "report.json").read_text())
    assert report["method"] == report["backend"] == "mcl" and report["map_frame"] == "given_map"
    assert yaml.safe_load((out / "config.resolved.yaml").read_text())["backend"]["name"] == "mcl"
    rows = read_csv(out / "mcl_updates.csv", ["frame", "stamp", "particles", "update_ms"])
    assert len(rows) == report["counts"]["filter_updates"]
    est = load_result(out)
    assert est.method == "mcl" and est.anchored and est.tags == {} and len(est.stamps) == 120
    (out / "evaluation.json").unlink()
    assert run_cli("evaluate", out, "--no-plots") == 0
    ev = json.loads((out / "evaluation.json").read_text())
    assert ev["method"] == "mcl" and ev["alignment"] == "none" and ev["ate"]["poses"] == 120
    assert ev["ate"]["rmse_m"] < 0.3
    # compare: same sequence (the frames' digest), names kept apart by folder.
    other = tmp_path / "corridor-mcl-seed2"
    assert (
        run_cli(
            "baseline",
            "mcl",
            seq,
            "--out",
            other,
            "--seed",
            2,
            "--set",
            "max_particles=1000",
            "--no-plots",
            "--no-progress",
        )
        == 0
    )
    capsys.readouterr()
    assert run_cli("compare", out, other, "--out", tmp_path / "cmp") == 0
    assert "| mcl (corridor-mcl) |" in capsys.readouterr().out


def test_resampling_primitives():
    cfg = MclConfig()
    # AMCL's pf_resample_limit: one bin asks for max_particles, two for the minimum.
    np.testing.assert_array_equal(kld_limit(np.array([1, 2]), cfg), [5000, 100])
    lim = kld_limit(np.arange(2, 400), cfg)
    assert (np.diff(lim) >= 0).all() and lim[-1] == 5000
    rng = np.random.default_rng(0)
    idx = systematic_indices(np.array([0.5, 0.25, 0.25, 0.0]), 1000, rng)
    np.testing.assert_array_equal(np.bincount(idx, minlength=4), [500, 250, 250, 0])
    # Two blobs 3 m apart: two clusters; the estimate is the heavier's mean.
    poses = np.concatenate([np.zeros((30, 3)), np.tile([3.0, 0.0, 0.5], (10, 1))]) + rng.normal(
        0, 0.02, (40, 3)
    )
    assert len(np.unique(cluster_labels(bin_codes(poses, cfg)))) == 2
    pf = ParticleFilter.__new__(ParticleFilter)
    pf.cfg, pf.poses = cfg, poses
    pf.weights = np.r_[np.full(30, 0.2 / 30), np.full(10, 0.8 / 10)]
    h = pf.hypothesis()
    assert h.clusters == 2 and h.weight == pytest.approx(0.8)
    assert h.pose == pytest.approx([3.0, 0.0, 0.5], abs=0.02)
