"""The simulated laser and its occupancy map: ray casting, file round-trips, malformed input."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from tagslam.core.errors import ConfigError, SequenceError
from tagslam.core.geometry import make_T, rot_z
from tagslam.io.formats import read_tum
from tagslam.io.laser import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    LaserInfo,
    read_laser_spec,
    read_occupancy_map,
    read_scans,
    write_occupancy_map,
    write_scans,
)
from tagslam.sim import simulate as sim
from tagslam.sim.laser import cast_rays, rasterize_walls, simulate_scans
from tagslam.sim.scenario import load_scenario


def test_a_beam_at_a_known_wall_reads_its_distance():
    wall = np.array([[[5.0, -5.0], [5.0, 5.0]]])  # x = 5, from y = -5 to 5
    r = cast_rays(
        np.array([[1.0, 0.0]]), np.array([[0.0, math.pi / 4, math.pi / 2, math.pi]]), wall
    )
    assert r[0, 0] == pytest.approx(4.0, abs=1e-12)
    assert r[0, 1] == pytest.approx(4.0 * math.sqrt(2.0), abs=1e-12)
    assert np.isinf(r[0, 2]) and np.isinf(r[0, 3])  # parallel to the wall; away from it
    # Through the laser's mount (0.2 m ahead of the robot, turned 90 deg left), noise-free.
    laser = LaserInfo(
        3, -0.5, 0.5, 0.05, 8.0, 0.0, 0.0, make_T(rot_z(math.pi / 2), [0.2, 0.0, 0.3])
    )
    T_world_robot = make_T(rot_z(-math.pi / 2), [1.0, 0.0, 0.0])[
        None
    ]  # facing -y: the laser faces +x
    rng = np.random.default_rng(0)
    ranges = simulate_scans(T_world_robot, laser, wall, rng, rng)
    # Laser at (1, -0.2): beams at -0.5, 0, 0.5 rad from +x.
    expected = 4.0 / np.cos([-0.5, 0.0, 0.5])
    np.testing.assert_allclose(ranges[0], expected, atol=1e-12)
    # Out of range: the wall beyond range_max reads range_max.
    far = LaserInfo(1, 0.0, 0.1, 0.05, 3.0)
    assert simulate_scans(np.eye(4)[None], far, wall, rng, rng)[0, 0] == 3.0


def _box_with_stub() -> np.ndarray:
    """A 4 m x 2 m room and a 0.5 m stub hanging from the middle of its top wall."""
    corners = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 2.0], [0.0, 2.0]])
    box = np.stack([corners, np.roll(corners, -1, axis=0)], axis=1)
    return np.concatenate([box, [[[2.0, 2.0], [2.0, 1.5]]]])


def test_occupancy_map_round_trips_in_map_server_format(tmp_path):
    import cv2

    grid = rasterize_walls(_box_with_stub(), 0.05, np.array([1.0, 1.0]), margin=0.5)
    path = write_occupancy_map(tmp_path / "map", grid)
    meta = yaml.safe_load(path.read_text())
    assert meta == {
        "image": "map.pgm",
        "resolution": 0.05,
        "origin": [pytest.approx(grid.origin_xy[0]), pytest.approx(grid.origin_xy[1]), 0.0],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.196,
    }
    back = read_occupancy_map(path)
    np.testing.assert_array_equal(back.cells, grid.cells)
    assert back.resolution == 0.05 and back.origin_xy == pytest.approx(grid.origin_xy)
    assert back.value_at(np.array([2.0, 0.0])) == OCCUPIED  # bottom wall
    assert back.value_at(np.array([2.0, 1.75])) == OCCUPIED  # the stub
    assert back.value_at(np.array([1.0, 1.0])) == FREE  # inside
    assert back.value_at(np.array([2.0, -0.3])) == UNKNOWN  # outside the building
    assert back.value_at(np.array([50.0, 50.0])) == UNKNOWN  # off the map
    # The image's first row is the map's top: the stub hangs from the top.
    img = cv2.imread(str(tmp_path / "map" / "map.pgm"), cv2.IMREAD_UNCHANGED)
    assert img is not None
    H = img.shape[0]
    i, j = grid.cell_of(np.array([2.0, 1.75]))
    assert img[H - 1 - j, i] == 0 and img[j, i] == 254
    assert set(np.unique(img)) == {0, 205, 254}


def test_map_yaml_without_resolution_or_readable_image_is_a_one_line_error(tmp_path):
    grid = rasterize_walls(_box_with_stub(), 0.05, np.array([1.0, 1.0]))
    path = write_occupancy_map(tmp_path, grid)
    meta = yaml.safe_load(path.read_text())
    bad = tmp_path / "no_resolution.yaml"
    bad.write_text(yaml.safe_dump({k: v for k, v in meta.items() if k != "resolution"}))
    with pytest.raises(SequenceError) as exc:
        read_occupancy_map(bad)
    msg = str(exc.value)
    assert "\n" not in msg and str(bad) in msg and "'resolution'" in msg
    no_image = tmp_path / "no_image.yaml"
    no_image.write_text(yaml.safe_dump({**meta, "image": "missing.pgm"}))
    with pytest.raises(
        SequenceError, match=r"no_image\.yaml: 'image' 'missing\.pgm' cannot be read"
    ):
        read_occupancy_map(no_image)
    (tmp_path / "junk.pgm").write_bytes(b"not an image")
    junk = tmp_path / "junk.yaml"
    junk.write_text(yaml.safe_dump({**meta, "image": "junk.pgm"}))
    with pytest.raises(SequenceError, match="'image'"):
        read_occupancy_map(junk)


def test_nan_and_inf_ranges_are_counted_and_read_as_max_range(tmp_path):
    path = tmp_path / "scans.csv"
    path.write_text("stamp,r0,r1,r2\n0.0,1.0,nan,2.0\n0.1,inf,1.5,-inf\n0.2,1.0,1.0,1.0\n")
    scans = read_scans(path, range_max=8.0, beams=3)
    assert scans.nonfinite == 3
    np.testing.assert_array_equal(scans.ranges, [[1.0, 8.0, 2.0], [8.0, 1.5, 8.0], [1.0, 1.0, 1.0]])
    np.testing.assert_array_equal(scans.stamps, [0.0, 0.1, 0.2])
    with pytest.raises(SequenceError, match="3 ranges per scan, but the laser has 4 beams"):
        read_scans(path, 8.0, beams=4)
    path.write_text("stamp,r0\n0.1,1.0\n0.1,1.0\n")
    with pytest.raises(SequenceError, match=r"scans\.csv:3: stamps must increase"):
        read_scans(path, 8.0)
    path.write_text("time,a\n0.1,1.0\n")
    with pytest.raises(SequenceError, match="header"):
        read_scans(path, 8.0)
    # A written file reads back to 0.1 mm.
    r = np.random.default_rng(3).uniform(0.05, 8.0, (4, 5))
    write_scans(path, np.arange(4) * 0.1, r)
    np.testing.assert_allclose(read_scans(path, 8.0, 5).ranges, r, atol=5e-5)


@pytest.fixture(scope="module")
def corridor_pair(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("laser")
    plain = sim.simulate("corridor", root / "plain", seed=3, frames=120, detections_only=True)
    laser = sim.simulate(
        "corridor", root / "laser", seed=3, frames=120, detections_only=True, with_laser=True
    )
    return plain, laser


def test_the_laser_changes_no_other_output(corridor_pair):
    plain, laser = corridor_pair
    files = sorted(p.relative_to(plain).as_posix() for p in plain.rglob("*") if p.is_file())
    assert "detections.csv" in files and "odometry.csv" in files
    for name in files:
        if name == "groundtruth/scenario.resolved.yaml":  # says with_laser: true
            continue
        assert (plain / name).read_bytes() == (laser / name).read_bytes(), name
    extra = sorted(
        p.relative_to(laser).as_posix()
        for p in laser.rglob("*")
        if p.is_file() and not (plain / p.relative_to(laser)).exists()
    )
    assert extra == ["laser/laser.yaml", "laser/scans.csv", "map/map.pgm", "map/map.yaml"]
    resolved = yaml.safe_load((laser / "groundtruth" / "scenario.resolved.yaml").read_text())
    assert resolved["simulation"]["with_laser"] is True
    assert len(resolved["world"]["structure"]) == 5


def test_scans_see_the_corridor_walls(corridor_pair, tmp_path):
    _, laser = corridor_pair
    info = read_laser_spec(laser / "laser" / "laser.yaml")
    assert info.beams == 181 and info.angle_min == pytest.approx(-math.pi / 2)
    assert info.angle_increment == pytest.approx(math.pi / 180) and info.range_max == 8.0
    assert info.T_robot_laser[2, 3] == pytest.approx(0.3)
    scans = read_scans(laser / "laser" / "scans.csv", info.range_max, info.beams)
    stamps, _ = read_tum(laser / "groundtruth" / "trajectory.tum")
    np.testing.assert_allclose(scans.stamps, stamps, atol=1e-9)
    assert scans.nonfinite == 0
    # Beams at -90 and +90 deg see the side walls 1.5 m away (noise 1 cm); straight ahead, the
    # east end 16 m or more away is out of range.
    assert np.abs(scans.ranges[:, [0, 180]] - 1.5).max() < 0.05
    assert (scans.ranges[:, 90] == 8.0).all()
    grid = read_occupancy_map(laser / "map" / "map.yaml")
    assert grid.value_at(np.array([10.0, 1.5])) == OCCUPIED  # tag wall
    assert grid.value_at(np.array([1.0, 1.5])) == OCCUPIED  # its untagged extension
    assert grid.value_at(np.array([10.0, -1.5])) == OCCUPIED  # right wall
    assert grid.value_at(np.array([0.0, 0.0])) == OCCUPIED  # west end
    assert grid.value_at(np.array([10.0, 0.0])) == FREE  # the corridor's centre
    assert grid.value_at(np.array([10.0, 2.0])) == UNKNOWN  # behind the wall
    # Truncating the run keeps the first scans.
    short = sim.simulate(
        "corridor", tmp_path / "short", seed=3, frames=60, detections_only=True, with_laser=True
    )
    first = read_scans(short / "laser" / "scans.csv", 8.0, 181)
    np.testing.assert_array_equal(first.ranges, scans.ranges[:60])


def test_laser_needs_a_planar_robot_and_a_well_formed_scenario(tmp_path):
    with pytest.raises(ConfigError, match="scenario room: --with-laser needs a planar robot"):
        sim.simulate("room", tmp_path / "room", frames=5, detections_only=True, with_laser=True)
    assert not (tmp_path / "room").exists()
    with pytest.raises(ConfigError, match=r"world\.structure\[0\]\.end: missing"):
        load_scenario("corridor", {"world": {"structure": [{"start": [0.0, 0.0]}]}})
    with pytest.raises(ConfigError, match=r"laser\.beams: needs at least 2"):
        load_scenario("corridor", {"laser": {"beams": 1}})
    with pytest.raises(ConfigError, match=r"laser\.fovv: unknown key"):
        load_scenario("corridor", {"laser": {"fovv": 90}})
