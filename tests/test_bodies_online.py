"""The moving bodies' online graph (``bodies.online``, tagslam/backends/bodies_online.py).

Its factor's Jacobians against finite differences; no look-ahead (a frame's online pose is the
same whether or not later frames follow); the simulated block (tagslam/sim/bodies.py) tracked
online within a bound of the truth, with and without its odometry; and on TagSLAM's test_4 (a
wand seen by 8 static cameras) ``bodies/<name>_online.tum`` written and read back, and every
other file of the result byte for byte the same with ``bodies.online`` on and off.
"""

from __future__ import annotations

import json
from pathlib import Path

import gtsam
import numpy as np
import pytest

from tagslam.backends.bodies_online import OnlineBodies, chain_factor
from tagslam.cli.main import main
from tagslam.core.geometry import inv_T, rotation_angle, se3_exp
from tagslam.io.formats import read_tum
from tagslam.sim.bodies import object_config, object_errors_mm, object_scene, online_errors_mm

rerun = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

TEST_4 = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "tagslam_more" / "test_4"


def _pose(rng: np.random.Generator) -> np.ndarray:
    return se3_exp(np.r_[rng.normal(size=3) * 0.5, rng.normal(size=3)])


@pytest.mark.parametrize("with_rig", [True, False])
def test_chain_factor_jacobians_match_finite_differences(with_rig: bool) -> None:
    rng = np.random.default_rng(3)
    P1, P2, P3, P4 = (_pose(rng) for _ in range(4))
    M = inv_T(P2) @ inv_T(P1) @ P3 @ P4 @ se3_exp(rng.normal(size=6) * 0.05)
    keys = (1 if with_rig else -1, 3, 4)
    f = chain_factor(keys, (None if with_rig else P1, P2), M, gtsam.noiseModel.Unit.Create(6))
    values = gtsam.Values()
    for k, P in ((1, P1), (3, P3), (4, P4)):
        if k >= 0 and (k != 1 or with_rig):
            values.insert(k, gtsam.Pose3(P))
    lin = f.linearize(values)
    A, b = lin.jacobian()
    e0 = -b
    numeric = []
    for k in [k for k in keys if k >= 0]:
        for j in range(6):
            v = gtsam.Values(values)
            d = np.zeros(6)
            d[j] = 1e-6
            v.update(k, gtsam.Pose3(values.atPose3(k).matrix() @ se3_exp(d)))
            numeric.append((-f.linearize(v).jacobian()[1] - e0) / 1e-6)
    assert np.allclose(A, np.array(numeric).T, atol=1e-4)


def _track(n_frames: int) -> dict[int, np.ndarray]:
    scene = object_scene(40, 0.5, seed=2)
    T_rig_cam = {c: m.T_robot_cam for c, m in scene.cameras.items()}
    ob = OnlineBodies(object_config(), T_rig_cam, lambda t: "block")
    for f in range(n_frames):
        ob.add_frame(f, None, scene.observations.get(f, []))
    return ob.tracks["block"]


def test_an_online_pose_does_not_change_when_later_frames_follow() -> None:
    short, full = _track(20), _track(40)
    assert len(short) == 20 and len(full) == 40
    for f, T in short.items():
        assert np.array_equal(T, full[f]), f


def test_a_graph_gtsam_cannot_solve_stops_the_online_graph_not_the_run(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    scene = object_scene(20, 0.5, seed=2)
    T_rig_cam = {c: m.T_robot_cam for c, m in scene.cameras.items()}
    ob = OnlineBodies(object_config(), T_rig_cam, lambda t: "block")
    for f in range(10):
        ob.add_frame(f, None, scene.observations.get(f, []))

    def fail(*_: object, **__: object) -> None:
        raise RuntimeError("Indeterminant linear system")

    monkeypatch.setattr(ob, "_update", fail)
    assert ob.add_frame(10, None, scene.observations[10]).poses == {}
    assert ob.add_frame(11, None, scene.observations[11]).poses == {}
    assert len(ob.tracks["block"]) == 10 and ob.report()["stopped_at_frame"] == 10


def test_the_online_track_of_the_simulated_block_is_near_the_truth() -> None:
    """Measured (seeds 0-4, benchmarks/bodies.py): online ATE 1.6-1.7 mm against the body
    graph's 1.4-1.5 mm after the run; bound 3 mm. With its odometry (2 mrad / 1 mm a step) every
    frame after the first has a pose, the unseen ones carried by the odometry."""
    scene = object_scene(120, 0.5, seed=0)
    e = online_errors_mm(scene, object_config())
    assert len(e) == 120
    assert float(np.sqrt(np.mean(np.square(list(e.values()))))) < 3.0
    odo = object_scene(120, 0.5, 0, (0.002, 0.001), unseen_frames=frozenset(range(50, 60)))
    e = object_errors_mm(odo, False, (0.002, 0.001), online=True)
    assert len(e) == 120 and all(f in e for f in range(50, 60))
    assert float(np.sqrt(np.mean(np.square(list(e.values()))))) < 5.0


@pytest.mark.skipif(not TEST_4.is_dir(), reason="TagSLAM's test_4 not in ../shared/data")
def test_test_4_writes_the_online_track_and_leaves_every_other_file_as_it_was(
    tmp_path: Path,
) -> None:
    """The run with bodies.online streams to a rerun recording too: each frame's online pose of
    the wand is logged at ``world/bodies/wand`` as the frame comes."""
    on, off, rrd = tmp_path / "on", tmp_path / "off", tmp_path / "on.rrd"
    for out, flag in ((on, "true"), (off, "false")):
        args = ["-q", "optimize", str(TEST_4), "--out", str(out), "--no-progress", "--no-plots"]
        stream = ["--rerun", "save", str(rrd)] if flag == "true" else []
        assert main([*args, "--set", f"bodies.online={flag}", *stream]) == 0
    report = json.loads((on / "report.json").read_text())
    stamps, T = read_tum(on / "bodies" / "wand_online.tum")
    assert len(stamps) == report["bodies_online"]["frames"]["wand"] > 90
    final = dict(zip(*read_tum(on / "bodies" / "wand.tum"), strict=True))
    assert set(stamps) <= set(final)
    # measured: 4.2 mm median, 6.2 mm largest from the final track (its corner refinement)
    d = [np.linalg.norm(Ti[:3, 3] - final[t][:3, 3]) for t, Ti in zip(stamps, T, strict=True)]
    assert float(np.median(d)) < 0.01
    logged = [
        np.asarray(v[0])
        for chunk in RrdReader(rrd).stream()
        if chunk.entity_path.endswith("world/bodies/wand")
        for v in chunk.to_record_batch().to_pydict().get("Transform3D:translation", [])
        if v is not None
    ]
    assert len(logged) == len(stamps)
    assert np.allclose(logged[-1], T[-1][:3, 3], atol=1e-6)
    assert "bodies_online" not in json.loads((off / "report.json").read_text())
    assert not (off / "bodies" / "wand_online.tum").exists()
    files = {p.relative_to(off) for p in off.rglob("*") if p.is_file()}
    assert files == {p.relative_to(on) for p in on.rglob("*") if p.is_file()} - {
        Path("bodies/wand_online.tum")
    }
    for rel in files - {Path("report.json"), Path("config.resolved.yaml")}:
        assert (on / rel).read_bytes() == (off / rel).read_bytes(), rel


TEST_15 = TEST_4.parent / "test_15"


@pytest.mark.skipif(not TEST_15.is_dir(), reason="the shared TagSLAM data is absent")
def test_with_amnesia_the_online_track_forgets_as_the_final_one_does(tmp_path: Path) -> None:
    """TagSLAM's test_15 (a cube seen by static cameras, amnesia): every frame starts from the
    priors alone in the online graph too, so the online track is the final frame-by-frame
    solve's (which is as causal) but where a single view's two IPPE solutions are decided
    otherwise (the final reprojects corners, the online graph weighs poses). Measured: median
    0.03 cm / 0.02 deg from the final (with the online graph remembering its tags: 7.3 deg)."""
    out = tmp_path / "t15"
    args = ["-q", "optimize", str(TEST_15), "--out", str(out), "--no-progress", "--no-plots"]
    assert main(args) == 0
    online = dict(zip(*read_tum(out / "bodies" / "cube_online.tum"), strict=True))
    final = dict(zip(*read_tum(out / "bodies" / "cube.tum"), strict=True))
    assert set(online) == set(final)
    d = [np.linalg.norm(online[t][:3, 3] - final[t][:3, 3]) for t in final]
    rot = [rotation_angle(online[t][:3, :3].T @ final[t][:3, :3]) for t in final]
    assert float(np.median(d)) < 0.002
    assert float(np.degrees(np.median(rot))) < 0.5
