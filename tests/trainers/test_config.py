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


def test_yaml_syntax_errors_name_the_file_line_and_column(tmp_path):
    tabbed = tmp_path / "tabbed.yaml"
    tabbed.write_text("name: x\ntask: volume\nmodel:\n\tname: pointnet2_volume\n")
    with pytest.raises(
        ConfigError, match=r"tabbed.yaml: not valid YAML: .* at line 4, column 1; YAML indents with spaces"
    ):
        load_config(tabbed, Outer)
    broken = tmp_path / "broken.yaml"
    broken.write_text("steps: [3\n")
    with pytest.raises(ConfigError, match=r"broken.yaml: not valid YAML: expected ',' or ']'"):
        load_config(broken, Outer)
    with pytest.raises(ConfigError, match=r"override 'steps=\[1': its value is not valid YAML"):
        apply_overrides({}, ["steps=[1"])


@pytest.mark.parametrize(
    "override, message",
    [
        ("optim.name=adamx", "unknown optim.name 'adamx'"),
        ("optim.lr=-1", "optim.lr must be > 0"),
        ("optim.lr=.nan", "optim.lr must be a finite number"),
        ("optim.momentum=1.5", "optim.momentum must lie in"),
        ("data.batch_size=0", "data.batch_size must be an integer ≥ 1"),
        ("data.num_workers=-1", "data.num_workers must be an integer ≥ 0"),
        ("data.num_points=4", "data.num_points must be an integer ≥ 16"),
    ],
)
def test_a_bad_training_setting_fails_at_load_before_any_data_is_made(override, message, tmp_path, capsys):
    from greenhouse_vision import train

    run = tmp_path / "run"
    assert train.main(["--config", "volume/pointnet2", "--set", override, "--run-dir", str(run)]) == 2
    assert message in capsys.readouterr().err
    assert not run.exists()  # nothing written: a retry is not blocked


def test_bad_mildew_batch_size_fails_at_load():
    from greenhouse_vision.trainers.runner import load_run_config

    with pytest.raises(ValueError, match="data.batch_size must be an integer ≥ 1"):
        load_run_config("mildew/quick", ["data.batch_size=0"])


def test_an_unwritable_run_folder_is_refused_before_any_work(tmp_path, capsys):
    from greenhouse_vision import train

    blocker = tmp_path / "a_file"
    blocker.write_text("")
    code = train.main(["--config", "volume/pointnet2", "--set", f"output_dir={blocker}"])
    assert code == 2 and "cannot be written (Not a directory); nothing was run" in capsys.readouterr().err
