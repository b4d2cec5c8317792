"""The terminal summaries of report.json (tagslam.eval.summary), and `tagslam demo` end to end."""

from __future__ import annotations

from typing import Any

from conftest import run_cli
from tagslam.eval.summary import format_localize_summary, format_side_by_side, format_summary

REPORT: dict[str, Any] = {
    "backend": "isam2",
    "sequence": "corridor",
    "counts": {
        "frames": 10,
        "frames_with_pose": 9,
        "tags": 4,
        "observations_used": 30,
        "rejected": {"gate_chi2": 2},
        "unconfirmed_tags": [7],
        "left_out_tags": [7, 8, 9],
    },
    "least_constrained_tags": [{"tag": 3, "sigma_position_m": 0.012, "observations": 5}],
    "suspect_tags": [
        {
            "tag": 9,
            "kind": "duplicate_id",
            "frame": 4,
            "map_position": [1.0, 2.0, 0.5],
            "other_position": [4.0, 2.0, 0.5],
            "sightings": 6,
        }
    ],
    "groundtruth": {"tag_map": {"position_rmse_m": 0.0123}, "drift": {"cm_per_m": 0.456}},
    "timings": {"total_s": 1.5},
}


def test_one_result_says_what_was_mapped_and_what_was_left_out_and_why():
    text = format_summary(REPORT)
    assert text.splitlines()[0] == "tagslam isam2 on 'corridor': 9/10 frames with a pose, 4 tags"
    assert "| tag map error RMSE (cm)" in text and "1.23" in text  # metres shown in cm
    assert "rejected: gate_chi2 2" in text
    assert "3 (1.2 cm, 5 obs)" in text
    assert "tag 9: one id on two physical tags" in text and "left out of the map" in text
    assert "left out (too few agreeing sightings): tags 7" in text
    assert "left out (not connected to the map): tags 8" in text  # 9 is the duplicate


def test_results_side_by_side_skip_ground_truth_rows_nobody_has():
    no_truth = {k: v for k, v in REPORT.items() if k != "groundtruth"}
    table = format_side_by_side([no_truth, {**no_truth, "backend": "chain"}])
    assert "isam2" in table.splitlines()[0] and "chain" in table.splitlines()[0]
    assert "tag map error" not in table and "frames with a pose" in table
    table = format_side_by_side([REPORT, no_truth], ["a", "b"])
    row = next(line for line in table.splitlines() if "drift" in line)
    assert "0.46" in row and row.rstrip("| ").endswith("-")


def test_localize_summary_lists_tags_not_in_the_map():
    report = {
        "sequence": "c2",
        "map_tags": 20,
        "counts": {"frames": 5, "frames_with_pose": 5, "frames_ok": 4, "frames_lost": 1},
        "tags_not_in_map": [{"id": 30, "sightings": 3, "added": True}],
        "timings": {},
    }
    text = format_localize_summary(report)
    assert "against 20 map tags: 5/5 frames with a pose" in text
    assert "lost 1" in text and "30 (3 sightings); added: 30" in text
    assert "ATE" not in text  # no ground truth, no row


def test_demo_runs_every_backend_and_compares_them(tmp_path, capsys):
    assert run_cli("demo", "--out", tmp_path, "--frames", 40, "--no-progress") == 0
    out = capsys.readouterr().out
    for backend in ("isam2", "chain", "batch", "odometry"):
        assert (tmp_path / f"corridor-{backend}" / "tags.yaml").is_file(), backend
        assert f"{backend}: " in out
    assert (tmp_path / "corridor-compare" / "compare.md").is_file()
    assert "the paper's chaining vs the factor graph" in out


def test_a_duplicate_kept_by_its_prior_is_said_to_be_kept():
    kept = {**REPORT["suspect_tags"][0], "left_out": False, "has_prior": True}
    text = format_summary({**REPORT, "suspect_tags": [kept]})
    assert "kept in the map by its prior" in text and "left out of the map" not in text


def test_moving_bodies_are_named_with_their_frames_and_tags():
    bodies = {"wand": {"frames": 101, "tags": {"0": {}, "1": {}}}}
    text = format_summary(
        {**REPORT, "moving_bodies": bodies, "polish": {"bodies": {"observations": 612}}}
    )
    assert "moving bodies: wand 101 frames with a pose, 2 tags on it (612 observations" in text
    assert "moving bodies" not in format_summary(REPORT)
    assert "online:" not in text
    online = {
        "bodies_online": {"frames": {"wand": 99}},
        "timings": {"bodies_online_update_ms_median": 4.2},
    }
    text = format_summary({**REPORT, "moving_bodies": bodies, **online})
    assert "online: wand 99 frames, update median 4.2 ms (bodies/<name>_online.tum)" in text


def test_the_measurement_table_is_tagslams_diagnostics():
    rows = [
        {
            "name": "d01",
            "kind": "distance",
            "measured": 6.017,
            "optimised": 6.016,
            "diff": -0.001,
            "error": 1.25,
            "sigma": 0.0002,
        },
        {
            "name": "c9",
            "kind": "coordinate",
            "measured": 0.7,
            "optimised": None,
            "diff": None,
            "error": None,
            "sigma": 0.01,
        },
    ]
    text = format_summary({**REPORT, "measurements": rows})
    assert "measurements: 2 (1 with their tags in the map)" in text
    assert "| d01 | distance | 6.0170 | 6.0160 | -0.0010 | 1.250 | 0.0002 |" in text
    assert "| c9 | coordinate | 0.7000 | - | - | - | 0.0100 |" in text
    assert "measurements" not in format_summary(REPORT)
