import pytest

from companion.config import Config, dump_config, from_dict, load_config
from companion.errors import ConfigError
from companion.vio.config import COPTER_WINDOW_SIZE, vio_config_for


def test_defaults_load_and_dump_round_trip(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text(dump_config(Config()))
    assert load_config(p) == Config()


def test_unknown_key_is_named(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("vehicle:\n  kind: rover\n  wheels: 4\n")
    with pytest.raises(ConfigError, match=r"vehicle: unknown key\(s\) \['wheels'\]"):
        load_config(p)


def test_wrong_type_and_literal_are_named():
    with pytest.raises(ConfigError, match=r"config.vehicle.max_speed_m_s: must be a number"):
        from_dict(Config, {"vehicle": {"max_speed_m_s": "fast"}})
    with pytest.raises(ConfigError, match=r"must be one of \['rover', 'copter'\]"):
        from_dict(Config, {"vehicle": {"kind": "boat"}})
    with pytest.raises(ConfigError, match=r"must have 3 items"):
        from_dict(Config, {"camera": {"position_body_m": [1, 2]}})


def test_validate_rejects_impossible_values():
    with pytest.raises(ConfigError, match="footprint_radius_m must be > 0"):
        from_dict(Config, {"vehicle": {"footprint_radius_m": -1.0}})
    with pytest.raises(ConfigError, match=r"speedup must be in \(0, 100\] \(1 on a vehicle\), got 0.0"):
        from_dict(Config, {"mavlink": {"speedup": 0.0}})
    with pytest.raises(ConfigError, match="clock_rate_tol must be in"):
        from_dict(Config, {"mavlink": {"clock_rate_tol": 1.5}})


def test_bad_yaml_and_missing_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("vehicle: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(p)
    with pytest.raises(ConfigError, match="cannot read config file"):
        load_config(tmp_path / "missing.yaml")


def test_shipped_example_config_loads_and_matches_the_defaults():
    from pathlib import Path

    example = Path(__file__).resolve().parents[2] / "systemd" / "config.example.yaml"
    assert load_config(example) == Config(), "stale: companion config --example > systemd/config.example.yaml"


def test_config_command_prints_a_loadable_file(tmp_path, capsys):
    from companion.config import main

    assert main(["--example"]) == 0
    p = tmp_path / "c.yaml"
    p.write_text(capsys.readouterr().out)
    assert load_config(p) == Config()
    bad = tmp_path / "bad.yaml"
    bad.write_text("planning: {replan_hz: fast}\n")
    assert main(["--file", str(bad)]) == 2
    assert "planning.replan_hz: must be a number" in capsys.readouterr().err


def test_a_copter_gets_the_shorter_estimator_window_and_keeps_everything_else():
    base = Config().vio
    base.source = "ekf"
    copter = vio_config_for("copter", base)
    assert copter.estimator.window_size == COPTER_WINDOW_SIZE < base.estimator.window_size
    assert copter.source == "ekf" and copter.frontend == base.frontend
    assert vio_config_for("rover", base) == base
