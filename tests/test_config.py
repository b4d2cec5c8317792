"""Typed configuration: presets, unknown keys, wrong types, --set overrides."""

from __future__ import annotations

import pytest

from tagslam.core.config import CONFIG_DIR, Config, load_config, preset_names
from tagslam.core.errors import ConfigError


def test_every_preset_loads():
    names = preset_names()
    assert "default" in names
    for name in names:
        assert isinstance(load_config(name), Config)


def test_default_preset_equals_dataclass_defaults():
    assert load_config("default").to_dict() == Config().to_dict()


def test_unknown_key_names_its_path(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("backend:\n  robust_kernal: huber\n")
    with pytest.raises(ConfigError, match=r"backend\.robust_kernal: unknown key"):
        load_config(p)


def test_wrong_type_names_its_path(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("observation:\n  pixel_sigma: lots\n")
    with pytest.raises(ConfigError, match=r"observation\.pixel_sigma: expected a finite number"):
        load_config(p)


def test_set_overrides_and_validation():
    cfg = load_config(
        "default", overrides=["backend.robust_kernel=cauchy", "observation.pixel_sigma=0.5"]
    )
    assert cfg.backend.robust_kernel == "cauchy"
    assert cfg.observation.pixel_sigma == 0.5
    with pytest.raises(ConfigError, match=r"backend.robust_kernel"):
        load_config("default", overrides=["backend.robust_kernel=l2"])
    with pytest.raises(ConfigError, match="key=value"):
        load_config("default", overrides=["backend.name"])
    with pytest.raises(ConfigError, match=r"backend\.nme: unknown key"):
        load_config("default", overrides=["backend.nme=chain"])
    with pytest.raises(ConfigError, match="must be positive"):
        load_config("default", overrides=["observation.pixel_sigma=0"])


@pytest.mark.parametrize(
    "bounds", [["acceleration_min=-1", "acceleration_max=-0.5"], ["angular_acceleration_min=60"]]
)
def test_adaptive_odometry_bounds_must_be_ordered_and_positive(bounds):
    """A negative bound was GTSAM's traceback, min > max a silent clamp to the max."""
    on = ["odometry.adaptive=true"]
    with pytest.raises(ConfigError, match=r"odometry\.\w*acceleration_min .* 0 < min <= max"):
        load_config("default", overrides=on + [f"odometry.{b}" for b in bounds])
    load_config("default", overrides=[f"odometry.{b}" for b in bounds])  # unused without adaptive


def test_anchor_tag_id_accepts_null_and_int():
    assert load_config("default", overrides=["anchor.tag_id=7"]).anchor.tag_id == 7
    assert load_config("default", overrides=["anchor.tag_id=null"]).anchor.tag_id is None


def test_unknown_preset_lists_presets():
    with pytest.raises(ConfigError, match=r"presets: .*default"):
        load_config("no-such-preset")


def test_malformed_yaml(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("backend: [unclosed\n")
    with pytest.raises(ConfigError, match="malformed YAML"):
        load_config(p)


def test_config_dir_is_the_repo_configs():
    assert (CONFIG_DIR / "default.yaml").is_file()


def test_a_float_in_exponent_notation_is_a_number():
    """YAML 1.1 reads ``1e-7`` (no dot) as a string; a float setting takes it as the number, in
    --set and in a file alike. A word is still an error naming the key."""
    cfg = load_config("default", overrides=["backend.corners_relative_tolerance=1e-7"])
    assert cfg.backend.corners_relative_tolerance == 1e-7
    with pytest.raises(ConfigError, match="corners_relative_tolerance"):
        load_config("default", overrides=["backend.corners_relative_tolerance=small"])
