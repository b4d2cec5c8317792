"""The rerun sink: a recording of a short simulated run, read back with rerun's own API.

Every recording is saved to a temporary .rrd (nothing is spawned and nothing leaves the
machine; conftest sets RERUN_ANALYTICS=0) and read back with ``rerun.chunk.RrdReader``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import one_line_error, run_cli

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from tagslam.core.config import load_config  # noqa: E402
from tagslam.io.sequence import read_sequence  # noqa: E402
from tagslam.pipeline.optimize import optimize  # noqa: E402
from tagslam.viz import viewer  # noqa: E402

FRAMES = 120


# --- reading a recording back ----------------------------------------------------------------


def read_rrd(path: Path) -> dict[str, dict[str, list]]:
    """Entity path -> column -> values, over all chunks of the file's recording, ordered by
    ``frame`` (static rows first), then as logged; components as ``Archetype:field``."""
    rows: dict[str, list[dict]] = {}
    for chunk in RrdReader(path).stream():
        data = chunk.to_record_batch().to_pydict()
        n = chunk.num_rows
        for i in range(n):
            rows.setdefault(chunk.entity_path, []).append({k: v[i] for k, v in data.items()})
    out: dict[str, dict[str, list]] = {}
    for path_, rs in rows.items():
        # by frame, then by row id (rerun's row ids increase in logging order)
        rs.sort(
            key=lambda r: (-1 if r.get("frame") is None else r["frame"], r["rerun.controls.RowId"])
        )
        cols = sorted({k for r in rs for k in r})
        out[path_] = {k: [r.get(k) for r in rs] for k in cols}
    return out


def last(entity: dict[str, list], column: str):
    """The last non-null value of a column (latest-at at the end of the timeline)."""
    return next(v for v in reversed(entity[column]) if v is not None)


def last_pose(entity: dict[str, list]) -> np.ndarray:
    """The 4x4 pose of an entity's last Transform3D (rerun keeps 3x3 matrices column-major)."""
    T = np.eye(4)
    T[:3, :3] = np.array(last(entity, "Transform3D:mat3x3")[0]).reshape(3, 3).T
    T[:3, 3] = last(entity, "Transform3D:translation")[0]
    return T


# --- fixtures ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def loop_seq(tmp_path_factory) -> Path:
    from tagslam.sim.simulate import simulate

    return simulate(
        "loop",
        tmp_path_factory.mktemp("viewer") / "loop",
        seed=1,
        frames=FRAMES,
        detections_only=True,
    )


def _run(seq_dir: Path, backend: str, rrd: Path | None, **kw):
    seq = read_sequence(seq_dir)
    cfg = load_config("default", extra={"backend": {"name": backend}})
    rec = None
    if rrd is not None:
        rec = viewer.recording_from_script_args(
            argparse.Namespace(save=str(rrd)), recording_id="test"
        )
    result = optimize(seq, cfg, rerun=rec, **kw)
    if rec is not None:
        viewer.close_recording(rec)
    return seq, result


@pytest.fixture(scope="module")
def isam2_run(loop_seq, tmp_path_factory):
    rrd = tmp_path_factory.mktemp("rrd") / "isam2.rrd"
    seq, result = _run(loop_seq, "isam2", rrd)
    return seq, result, rrd, read_rrd(rrd)


# --- what is logged -------------------------------------------------------------------------


def test_recording_has_the_entities_the_frames_and_the_estimate(isam2_run):
    seq, result, rrd, data = isam2_run
    cam = seq.camera.name
    expected = {
        "/world",
        "/world/robot",
        f"/world/robot/{cam}",
        f"/world/robot/{cam}/detections",
        f"/world/robot/{cam}/reprojected",
        "/world/observations/used",
        "/world/trajectory/online/0",
        "/world/trajectory/smoothed",
        "/world/trajectory/final",
        "/metrics/update_ms",
        "/metrics/tags",
        "/metrics/graph_error",
    } | {f"/world/tags/{t}" for t in result.estimates.tags}
    assert expected <= set(data), sorted(expected - set(data))
    # one row per frame on the frame timeline, and the time timeline from the stamps
    frames = data["/metrics/update_ms"]["frame"]
    assert sorted(frames) == [f.index for f in seq.frames] and len(frames) == FRAMES
    assert pytest.approx([t.total_seconds() for t in data["/metrics/update_ms"]["time"]]) == [
        f.stamp for f in seq.frames
    ]
    # the pinhole of the camera, with its intrinsics (rerun stores the matrix column-major)
    K = np.array(last(data[f"/world/robot/{cam}"], "Pinhole:image_from_camera")[0]).reshape(3, 3).T
    np.testing.assert_allclose(K, seq.camera.K, rtol=1e-6)
    # every tag's last logged pose is the final estimate (float32 in the recording)
    for tid, e in result.estimates.tags.items():
        ent = data[f"/world/tags/{tid}"]
        np.testing.assert_allclose(last_pose(ent), e.T_world_tag, atol=2e-6)
        assert last(ent, "Boxes3D:labels") == [str(tid)]
    # the robot's online pose at the last frame
    robot = data["/world/robot"]
    f_last = max(result.T_world_robot_online)
    i = robot["frame"].index(f_last)
    np.testing.assert_allclose(
        robot["Transform3D:translation"][i][0],
        result.T_world_robot_online[f_last][:3, 3],
        atol=2e-6,
    )
    # the final trajectory, every estimated frame
    final = np.array(last(data["/world/trajectory/final"], "LineStrips3D:strips")[0])
    assert final.shape == (len(result.estimates.T_world_robot), 3)
    subprocess.run(
        [shutil.which("rerun") or viewer.viewer_executable(), "rrd", "verify", str(rrd)],
        check=True,
        capture_output=True,
        timeout=60,
    )


def test_streaming_does_not_change_the_result(loop_seq, isam2_run):
    _, streamed, _, _ = isam2_run
    _, plain = _run(loop_seq, "isam2", None)
    assert set(plain.estimates.tags) == set(streamed.estimates.tags)
    for t, e in plain.estimates.tags.items():
        assert np.array_equal(e.T_world_tag, streamed.estimates.tags[t].T_world_tag)
    for f, T in plain.estimates.T_world_robot.items():
        assert np.array_equal(T, streamed.estimates.T_world_robot[f])
    assert (
        "viewer" not in plain.report["timings"]
        and streamed.report["timings"]["viewer"]["frames"] == FRAMES
    )


def test_rejected_observations_are_logged_with_their_reason(isam2_run):
    seq, result, _, data = isam2_run
    labels = [
        lab
        for row in data[f"/world/robot/{seq.camera.name}/detections"]["LineStrips2D:labels"]
        if row
        for lab in row
    ]
    behind = result.report["counts"]["rejected"].get("behind_camera", 0)
    assert behind > 0  # the loop has tags seen from behind: the observation stage rejects them
    assert sum(": behind_camera" in lab for lab in labels) == behind
    # new tags wait on probation (backend.new_tag_sightings): their edges are 'pending'
    pending = [
        lab
        for row in data["/world/observations/pending"]["LineStrips3D:labels"]
        if row
        for lab in row
    ]
    assert pending and all(
        int(lab) in result.estimates.tags or int(lab) in result.estimates.left_out_tags
        for lab in pending
    )
    assert any("behind_camera" in (row or [""])[0] for row in data["/log"]["TextLog:text"])


def test_a_correction_of_the_past_logs_the_smoothed_trajectory(loop_seq, tmp_path):
    # any move of a probed past pose counts: every iSAM2 update moves them a little
    opts = viewer.StreamOptions(
        refresh_every=10**6, correction_m=0.0, min_refresh_gap=5, probe_every=1
    )
    rrd = tmp_path / "c.rrd"
    _, result = _run(loop_seq, "isam2", rrd, rerun_options=opts)
    stats = result.report["timings"]["viewer"]
    assert (
        stats["corrections"] >= 5 and stats["refreshes"] == stats["corrections"] + 1
    )  # + the first
    data = read_rrd(rrd)
    smoothed = [s for s in data["/world/trajectory/smoothed"]["LineStrips3D:strips"] if s]
    assert len(smoothed) == stats["refreshes"]
    assert len(smoothed[-1][0]) > len(smoothed[0][0])  # the past grows
    assert (
        len([v for v in data["/metrics/correction_m"]["Scalars:scalars"] if v])
        == stats["corrections"]
    )


def test_rendered_images_are_logged(tmp_path):
    from tagslam.sim.simulate import simulate

    seq_dir = simulate("corridor", tmp_path / "c", seed=3, frames=12)
    rrd = tmp_path / "r.rrd"
    seq, _ = _run(seq_dir, "chain", rrd)
    image = read_rrd(rrd)[f"/world/robot/{seq.camera.name}/image"]
    assert len(image["frame"]) == 12 and image["EncodedImage:media_type"][0] == ["image/png"]


def test_chain_and_isam2_in_one_recording_under_their_names(loop_seq, isam2_run, tmp_path):
    _, isam2, _, _ = isam2_run
    _, chain = _run(loop_seq, "chain", None)
    rrd = tmp_path / "both.rrd"
    rec = viewer.recording_from_script_args(argparse.Namespace(save=str(rrd)))
    for root, result in (("chain", chain), ("isam2", isam2)):
        viewer.log_result(rec, result, root=root)
    viewer.close_recording(rec)
    data = read_rrd(rrd)
    for root, result in (("chain", chain), ("isam2", isam2)):
        for tid, e in result.estimates.tags.items():
            np.testing.assert_allclose(
                last_pose(data[f"/{root}/world/tags/{tid}"]), e.T_world_tag, atol=2e-6
            )
        f_last = max(result.estimates.T_world_robot)
        np.testing.assert_allclose(
            last_pose(data[f"/{root}/world/robot"]),
            result.estimates.T_world_robot[f_last],
            atol=2e-6,
        )
        assert sorted(data[f"/{root}/world/robot"]["frame"][1:]) == sorted(
            result.estimates.T_world_robot
        )
    assert RrdReader(rrd).blueprints()  # the side-by-side blueprint went in too


def test_the_recording_is_made_by_rerun_script_arguments_and_is_not_global(tmp_path):
    parser = argparse.ArgumentParser()
    rr.script_add_args(parser)
    args = parser.parse_args(["--save", str(tmp_path / "s.rrd")])
    rec = viewer.recording_from_script_args(args)
    rec.log("x", rr.Scalars(1.0))
    viewer.close_recording(rec)
    assert rr.get_global_data_recording() is None
    assert "/x" in read_rrd(tmp_path / "s.rrd")


def test_blueprint_has_3d_camera_and_time_series_views():
    bp = viewer.default_blueprint({"": ["cam0"]})
    views = _views(bp.root_container)
    assert {type(v).__name__ for v in views} >= {"Spatial3DView", "Spatial2DView", "TimeSeriesView"}
    two = _views(viewer.default_blueprint({"chain": ["cam0"], "isam2": ["cam0"]}).root_container)
    assert sum(type(v).__name__ == "Spatial3DView" for v in two) == 2


def _views(c) -> list:
    return (
        [v for k in c.contents for v in _views(k)] if isinstance(c, rr.blueprint.Container) else [c]
    )


# --- the command line ------------------------------------------------------------------------


def test_optimize_saves_into_the_result_and_view_finds_it(loop_seq, tmp_path, capsys):
    out = tmp_path / "res"
    assert (
        run_cli(
            "optimize",
            loop_seq,
            "--backend",
            "chain",
            "--out",
            out,
            "--rerun",
            "save",
            "--no-progress",
            "--no-plots",
        )
        == 0
    )
    assert (out / viewer.RECORDING_FILE).is_file() and not list(tmp_path.glob(".*part"))
    assert "/world/robot" in read_rrd(out / viewer.RECORDING_FILE)
    copy = tmp_path / "copy.rrd"
    assert run_cli("view", out, "--save", copy) == 0
    assert copy.read_bytes() == (out / viewer.RECORDING_FILE).read_bytes()
    # a later run without a recording takes the stale one away
    assert (
        run_cli(
            "optimize", loop_seq, "--backend", "chain", "--out", out, "--no-progress", "--no-plots"
        )
        == 0
    )
    assert not (out / viewer.RECORDING_FILE).exists()


def test_view_relogs_results_without_a_recording_side_by_side(loop_seq, tmp_path):
    outs = {}
    for b in ("chain", "isam2"):
        outs[b] = tmp_path / b
        assert (
            run_cli(
                "optimize",
                loop_seq,
                "--backend",
                b,
                "--out",
                outs[b],
                "--no-progress",
                "--no-plots",
            )
            == 0
        )
    both = tmp_path / "both.rrd"
    assert run_cli("view", outs["chain"], outs["isam2"], "--save", both) == 0
    data = read_rrd(both)
    for b, out in outs.items():
        tags = json.loads((out / "report.json").read_text())["counts"]["tags"]
        assert sum(p.startswith(f"/{b}/world/tags/") for p in data) == tags
        poses = [
            ln for ln in (out / "trajectory.tum").read_text().splitlines() if not ln.startswith("#")
        ]
        assert len(data[f"/{b}/world/robot"]["frame"]) - 1 == len(poses)  # - the static axes row


def test_save_to_an_unwritable_path_fails_before_any_work(loop_seq, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    out = tmp_path / "res"
    assert (
        run_cli(
            "optimize",
            loop_seq,
            "--out",
            out,
            "--rerun",
            "save",
            blocker / "run.rrd",
            "--no-progress",
        )
        == 2
    )
    assert "cannot write the rerun recording" in one_line_error(capsys) and not out.exists()
    assert (
        run_cli(
            "optimize",
            loop_seq,
            "--out",
            out,
            "--rerun",
            "save",
            tmp_path / "run.txt",
            "--no-progress",
        )
        == 2
    )
    assert ".rrd" in one_line_error(capsys)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_viewer_warns_and_runs_on_or_stops_when_strict(
    loop_seq, tmp_path, capsys, caplog
):
    url = f"rerun+http://127.0.0.1:{_free_port()}/proxy"
    out = tmp_path / "res"
    assert (
        run_cli(
            "optimize",
            loop_seq,
            "--backend",
            "chain",
            "--out",
            out,
            "--rerun",
            "connect",
            url,
            "--no-progress",
            "--no-plots",
        )
        == 0
    )
    warned = [
        r.getMessage() for r in caplog.records if "cannot reach a rerun viewer" in r.getMessage()
    ]
    assert (
        len(warned) == 1
        and "continuing without streaming" in warned[0]
        and (out / "report.json").is_file()
    )
    strict = tmp_path / "strict"
    assert (
        run_cli(
            "optimize",
            loop_seq,
            "--out",
            strict,
            "--rerun",
            "connect",
            url,
            "--rerun-strict",
            "--no-progress",
        )
        == 2
    )
    assert "cannot reach a rerun viewer" in one_line_error(capsys) and not strict.exists()
    assert (
        run_cli(
            "optimize",
            loop_seq,
            "--out",
            strict,
            "--rerun",
            "connect",
            "http://localhost:9876",
            "--no-progress",
        )
        == 2
    )
    assert "not a rerun viewer URL" in one_line_error(capsys)


def test_spawn_without_a_display_warns_or_stops_when_strict(
    loop_seq, tmp_path, capsys, monkeypatch, caplog
):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    out = tmp_path / "res"
    assert (
        run_cli(
            "optimize",
            loop_seq,
            "--backend",
            "chain",
            "--out",
            out,
            "--rerun",
            "spawn",
            "--no-progress",
            "--no-plots",
        )
        == 0
    )
    assert any("no display" in r.getMessage() for r in caplog.records)
    assert (
        run_cli(
            "optimize",
            loop_seq,
            "--out",
            tmp_path / "s",
            "--rerun",
            "spawn",
            "--rerun-strict",
            "--no-progress",
        )
        == 2
    )
    assert "no display" in one_line_error(capsys)
    assert run_cli("view", out) == 2  # the viewer would have to be opened
    assert "no display" in one_line_error(capsys)


def test_view_of_a_folder_without_a_result_is_one_error(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert run_cli("view", tmp_path / "empty", "--save", tmp_path / "x.rrd") == 2
    assert "no tagslam result here" in one_line_error(capsys)
    assert run_cli("view", tmp_path / "absent", "--save", tmp_path / "x.rrd") == 2
    assert "no such result folder" in one_line_error(capsys)
    assert not (tmp_path / "x.rrd").exists()


def test_a_run_that_fails_leaves_no_half_written_recording(loop_seq, tmp_path, monkeypatch, capsys):
    from tagslam.backends.chain import ChainBackend
    from tagslam.core.errors import GraphError

    def boom(self, inp):
        raise GraphError("frame 3: made to fail")

    monkeypatch.setattr(ChainBackend, "add_frame", boom)
    out = tmp_path / "res"
    assert (
        run_cli(
            "optimize",
            loop_seq,
            "--backend",
            "chain",
            "--out",
            out,
            "--rerun",
            "save",
            "--no-progress",
        )
        == 2
    )
    assert "made to fail" in one_line_error(capsys)
    assert not out.exists() and not list(tmp_path.glob(".*"))


def test_a_failed_run_leaves_no_partial_recording_at_an_explicit_save_path(
    loop_seq, tmp_path, monkeypatch, capsys
):
    from tagslam.backends.chain import ChainBackend
    from tagslam.core.errors import GraphError

    def boom(self, inp):
        raise GraphError("frame 3: made to fail")

    rrd = tmp_path / "rec" / "run.rrd"
    assert (
        run_cli(
            "optimize",
            loop_seq,
            "--backend",
            "chain",
            "--out",
            tmp_path / "ok",
            "--rerun",
            "save",
            rrd,
            "--no-progress",
            "--no-plots",
        )
        == 0
    )
    assert rrd.is_file() and not list(rrd.parent.glob(".*"))
    monkeypatch.setattr(ChainBackend, "add_frame", boom)
    rrd2 = tmp_path / "rec" / "failed.rrd"
    assert (
        run_cli(
            "optimize",
            loop_seq,
            "--backend",
            "chain",
            "--out",
            tmp_path / "res",
            "--rerun",
            "save",
            rrd2,
            "--no-progress",
        )
        == 2
    )
    assert "made to fail" in one_line_error(capsys)
    assert not rrd2.exists() and not list(rrd2.parent.glob(".*"))
