"""The [rtde] configuration section and RTDEClient.from_config."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest

from drivers.robot import DEFAULT_MAX_ACCEL_RAD_S2, DEFAULT_MAX_COMMAND_TIME_S
from drivers.rtde.client import RTDEClient, RTDEInUseError
from drivers.rtde.control_script import RegisterMap
from vscbf_service.config import RtdeConfig, VscbfConfig, config_dir, config_from_mapping, load_config
from vscbf_service.config import schema as config_module
from vscbf_service.errors import ConfigError


def _refusal(tmp_path: Path, text: str, key: str) -> ConfigError:
    path = tmp_path / "bad_rtde.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    error = info.value
    assert error.key == key, str(error)
    assert key in str(error) and str(path) in str(error)
    return error


def test_core_toml_has_the_rtde_section_and_its_values_load():
    with open(config_dir() / "core.toml", "rb") as fh:
        raw = tomllib.load(fh)["rtde"]
    cfg = load_config().rtde
    assert set(raw) == {f.name for f in dataclasses.fields(RtdeConfig)}
    for name, value in raw.items():
        assert getattr(cfg, name) == value, name
    assert cfg.register_base == 24 and cfg.host == "127.0.0.1"


def test_missing_section_takes_the_defaults():
    assert config_from_mapping({}).rtde == RtdeConfig()


def test_unknown_key_is_refused(tmp_path):
    error = _refusal(tmp_path, "[rtde]\nregister_offset = 24\n", "rtde.register_offset")
    assert "known keys here" in str(error) and "register_base" in str(error)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ('rtde_port = "30004"', "rtde.rtde_port"),
        ("register_base = 24.0", "rtde.register_base"),
        ("host = 127", "rtde.host"),
        ("frequency_hz = true", "rtde.frequency_hz"),
        ('stall_margin_s = "0.1"', "rtde.stall_margin_s"),
        ("watchdog_hz = [10]", "rtde.watchdog_hz"),
    ],
)
def test_wrong_type_is_refused(tmp_path, text, key):
    _refusal(tmp_path, f"[rtde]\n{text}\n", key)


@pytest.mark.parametrize("base", [-1, 8, 16, 23, 25, 40, 41, 48])
def test_register_base_other_than_0_or_24_is_refused(tmp_path, base):
    error = _refusal(tmp_path, f"[rtde]\nregister_base = {base}\n", "rtde.register_base")
    assert "0–23" in str(error) and "24–47" in str(error)


@pytest.mark.parametrize("base", [0, 24])
def test_register_base_0_and_24_are_accepted(base):
    assert config_from_mapping({"rtde": {"register_base": base}}).rtde.register_base == base


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("rtde_port = 0", "rtde.rtde_port"),
        ("secondary_port = 70000", "rtde.secondary_port"),
        ("dashboard_port = -1", "rtde.dashboard_port"),
        ('host = ""', "rtde.host"),
        ("frequency_hz = 600.0", "rtde.frequency_hz"),
        ("frequency_hz = -1.0", "rtde.frequency_hz"),
        ("stall_margin_s = -0.1", "rtde.stall_margin_s"),
        ("speedj_acceleration_rad_s2 = 0.0", "rtde.speedj_acceleration_rad_s2"),
        ("speedj_acceleration_rad_s2 = 20.0", "rtde.speedj_acceleration_rad_s2"),
        ("speedj_time_s = 0.0", "rtde.speedj_time_s"),
        ("speedj_time_s = 0.6", "rtde.speedj_time_s"),
        ("watchdog_hz = 0.0", "rtde.watchdog_hz"),
        ("watchdog_hz = 100.0", "rtde.watchdog_hz"),
    ],
)
def test_out_of_range_values_are_refused(tmp_path, text, key):
    _refusal(tmp_path, f"[rtde]\n{text}\n", key)


def test_config_limits_are_the_drivers_command_limits():
    # the config schema does not import the drivers; its copies of their limits must agree
    assert config_module._MAX_SPEEDJ_ACCEL_RAD_S2 == DEFAULT_MAX_ACCEL_RAD_S2
    assert config_module._MAX_SPEEDJ_TIME_S == DEFAULT_MAX_COMMAND_TIME_S


def test_from_config_carries_every_key_and_the_operating_speed_limits():
    cfg = config_from_mapping(
        {
            "robot": {"operating_speed_limits_rad_s": [0.5, 0.5, 0.5, 1.0, 1.0, 1.0]},
            "rtde": {
                "host": "192.168.0.10",
                "rtde_port": 30014,
                "secondary_port": 30012,
                "dashboard_port": 29998,
                "frequency_hz": 125.0,
                "register_base": 0,
                "stall_margin_s": 0.05,
                "speedj_acceleration_rad_s2": 2.0,
                "speedj_time_s": 0.2,
                "watchdog_hz": 20.0,
            },
        }
    )
    client = RTDEClient.from_config(cfg)
    c = client.config
    assert (c.host, c.port, c.secondary_port) == ("192.168.0.10", 30014, 30012)
    assert c.frequency_hz == 125.0 and c.registers == RegisterMap(0)
    assert c.stall_margin_s == 0.05 and c.watchdog_min_hz == 20.0
    assert c.keepalive_s < 1 / 20.0
    assert (c.speedj_acceleration_rad_s2, c.speedj_time_s) == (2.0, 0.2)
    assert client.limits.speed_limits_rad_s == (0.5, 0.5, 0.5, 1.0, 1.0, 1.0)
    assert not client.is_connected  # building does not connect


def test_from_config_frequency_0_takes_the_controllers():
    assert RTDEClient.from_config(VscbfConfig()).config.frequency_hz is None


def test_from_config_refuses_a_speedj_time_shorter_than_the_loop_period():
    cfg = config_from_mapping({"loop": {"rate_hz": 5.0}, "rtde": {"speedj_time_s": 0.1}})
    with pytest.raises(ConfigError) as info:
        RTDEClient.from_config(cfg)
    assert info.value.key == "rtde.speedj_time_s" and "loop.rate_hz" in str(info.value)


def test_in_use_error_names_the_config_key():
    for base in (0, 24):
        error = RTDEInUseError([f"input_int_register_{base}"], RegisterMap(base))
        assert "rtde.register_base" in str(error)
