from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml

from greenhouse_vision.resources import config_dir, find_config, list_configs
from greenhouse_vision.trainers.config import ConfigError, apply_overrides, from_dict, load_config, save_config, to_dict
from greenhouse_vision.trainers.fit_study import FitStudyConfig

CONFIGS = sorted((Path(__file__).resolve().parents[2] / "configs" / "fit").glob("*.yaml"))


@dataclass
class Inner:
    rate: float = 0.1
    sizes: tuple[int, ...] = (1, 2)
    name: str | None = None


@dataclass
class Outer:
    steps: int = 3
    enabled: bool = True
    inner: Inner = field(default_factory=Inner)


def test_from_dict_validates_and_converts():
    config = from_dict(Outer, {"steps": 5, "inner": {"rate": 1, "sizes": [4, 5]}})
    assert config.steps == 5 and config.inner.rate == 1.0 and config.inner.sizes == (4, 5)
    expected = r"unknown key\(s\) \['stepz'\] \(did you mean 'steps' for 'stepz'\?\); "
    expected += r"valid keys: \['steps', 'enabled', 'inner'\]"
    with pytest.raises(ConfigError, match=expected):
        from_dict(Outer, {"stepz": 1})
    with pytest.raises(ConfigError, match=r"config.inner: unknown key\(s\) \['lr'\]"):
        from_dict(Outer, {"inner": {"lr": 1}})
    with pytest.raises(ConfigError, match="expected an integer"):
        from_dict(Outer, {"steps": 1.5})
    with pytest.raises(ConfigError, match="expected true or false"):
        from_dict(Outer, {"enabled": "yes"})
    with pytest.raises(ConfigError, match="null is not allowed"):
        from_dict(Outer, {"steps": None})


def test_overrides_are_typed():
    data = apply_overrides(
        {"steps": 1, "inner": {"rate": 0.1}},
        ["inner.rate=0.5", "steps=7", "inner.sizes=[3]", "enabled=false", "inner.name=abc"],
    )
    config = from_dict(Outer, data)
    assert config.inner.rate == 0.5 and config.steps == 7 and config.inner.sizes == (3,)
    assert config.enabled is False and config.inner.name == "abc"
    with pytest.raises(ConfigError, match="dotted.key=value"):
        apply_overrides({}, ["steps"])


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_every_fit_config_loads_and_round_trips(path, tmp_path):
    config = load_config(path, FitStudyConfig, ["data.count=2"])
    assert config.data.count == 2
    saved = save_config(config, tmp_path)
    assert from_dict(FitStudyConfig, yaml.safe_load(saved.read_text())) == config
    assert to_dict(config)["data"]["count"] == 2


def test_missing_config_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="neither a file nor a shipped config"):
        load_config(tmp_path / "nope.yaml", FitStudyConfig)


def test_shipped_configs_are_found_by_name_from_any_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name in ("fit/quick", "fit/quick.yaml", "configs/fit/quick.yaml"):
        assert find_config(name) == config_dir() / "fit" / "quick.yaml"
    assert find_config("robot_laptop", group="profiles").name == "robot_laptop.yaml"
    assert "volume/pointnet2" in list_configs("volume") and "mildew/pointnet2" not in list_configs()
    with pytest.raises(FileNotFoundError, match="did you mean 'volume/pointnet2'"):
        find_config("volume/pointnet")
