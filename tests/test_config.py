"""Config loading, validation messages and the documented dump."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from r2live_ti import config as C
from r2live_ti.errors import ConfigError


def test_defaults_round_trip_through_dump(tmp_path):
    text = C.dump_yaml()
    path = tmp_path / "c.yaml"
    path.write_text(text)
    assert C.load_config(path) == C.Config()


def test_every_parameter_documented_with_unit_in_dump():
    text = C.dump_yaml()
    docs = C.parameter_docs()
    assert len(docs) > 40
    for key, meta in docs.items():
        assert meta["unit"], key
        assert len(meta["doc"]) > 5, key
        assert f"[{meta['unit']}] {meta['doc']}" in text, key


def test_partial_file_overrides_only_given_keys(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("lidar:\n  knn: 7\nfilter:\n  max_iterations: 3\n")
    cfg = C.load_config(path)
    assert cfg.lidar.knn == 7 and cfg.filter.max_iterations == 3
    assert cfg.lidar.range_noise_m == C.LidarConfig().range_noise_m


@pytest.mark.parametrize("text, key, expected", [
    ("lidar:\n  knn: five\n", "lidar.knn", "int"),
    ("imu:\n  rate_hz: fast\n", "imu.rate_hz", "float"),
    ("lidar:\n  deskew: 1\n", "lidar.deskew", "bool"),
    ("io:\n  imu_topic: 3\n", "io.imu_topic", "str"),
])
def test_wrong_type_names_key_file_and_type(tmp_path, text, key, expected):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        C.load_config(path)
    msg = str(e.value)
    assert key in msg and str(path) in msg and expected in msg


def test_unknown_key_and_section_rejected(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("lidar:\n  knnn: 3\n")
    with pytest.raises(ConfigError, match=r"unknown key 'lidar.knnn'"):
        C.load_config(path)
    path.write_text("lidarr: {}\n")
    with pytest.raises(ConfigError, match=r"unknown key 'lidarr'"):
        C.load_config(path)


def test_range_choice_and_length_checks():
    with pytest.raises(ConfigError, match="lidar.knn.*<= 10"):
        C.from_dict({"lidar": {"knn": 50}})
    with pytest.raises(ConfigError, match="filter.error_state.*one of"):
        C.from_dict({"filter": {"error_state": "se3"}})
    with pytest.raises(ConfigError, match="extrinsic_p_IL.*3 entries"):
        C.from_dict({"lidar": {"extrinsic_p_IL": [0, 0]}})


def test_int_accepted_for_float_but_not_float_for_int():
    assert C.from_dict({"imu": {"rate_hz": 400}}).imu.rate_hz == 400.0
    with pytest.raises(ConfigError):
        C.from_dict({"lidar": {"knn": 5.5}})


def test_invalid_yaml_and_missing_file(tmp_path):
    bad = tmp_path / "x.yaml"
    bad.write_text("lidar: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        C.load_config(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        C.load_config(tmp_path / "missing.yaml")


def test_sections_are_frozen_and_replace_validates():
    cfg = C.Config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.lidar.knn = 3  # type: ignore[misc]
    cfg2 = C.replace(cfg, lidar={"knn": 6})
    assert cfg2.lidar.knn == 6 and cfg.lidar.knn == C.LidarConfig().knn
    with pytest.raises(ConfigError):
        C.replace(cfg, lidar={"knn": "x"})


def test_dump_is_safe_yaml_with_lists():
    d = yaml.safe_load(C.dump_yaml())
    assert d["lidar"]["extrinsic_R_IL"] == [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]


def test_shipped_presets_validate_and_only_override_what_they_say():
    """Every preset under configs/ loads through the validator, and each key it sets differs from
    the default (a preset repeating a default, or naming a renamed key, fails here)."""
    import yaml

    from r2live_ti.config import Config, load_config

    presets = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.yaml"))
    assert presets, "configs/ should ship at least one preset"
    default = Config()
    for p in presets:
        cfg = load_config(p)
        for section, values in yaml.safe_load(p.read_text()).items():
            for key, value in values.items():
                assert getattr(getattr(cfg, section), key) == value
                assert getattr(getattr(default, section), key) != value, f"{p.name}: {section}.{key} is the default"
