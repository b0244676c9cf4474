"""Configuration: TOML, env overrides, and errors that name the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from companiond.cli import main
from companiond.config import ConfigError, load_settings

GOOD = """
[vehicle]
connection = "udpin://127.0.0.1:14540"

[[sensors]]
name = "weathershield"
port = "/dev/ttyUSB0"
baudrate = 9600

[[sensors]]
name = "sonar"
port = "socket://127.0.0.1:7000"

[mqtt]
host = "127.0.0.1"
port = 1883
vehicle_id = "jetyak1"

[control]
mode = "reactive"
rate_hz = 10

[recorder]
dir = "/var/lib/companiond/logs"
"""


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "companiond.toml"
    p.write_text(text)
    return p


def test_contract_example_loads(tmp_path: Path) -> None:
    s = load_settings(write(tmp_path, GOOD))
    assert s.vehicle.connection == "udpin://127.0.0.1:14540"
    assert [x.name for x in s.sensors] == ["weathershield", "sonar"]
    assert s.sensors[0].baudrate == 9600
    assert s.mqtt.prefix == "companiond/jetyak1"
    assert s.control.rate_hz == 10.0
    assert s.recorder.dir == Path("/var/lib/companiond/logs")


def test_defaults_without_a_file() -> None:
    s = load_settings(None)
    assert s.control.mode == "reactive"
    assert s.mqtt.telemetry_hz == 5.0


def test_env_overrides_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COMPANIOND_MQTT__PORT", "18830")
    monkeypatch.setenv("COMPANIOND_CONTROL__MODE", "off")
    s = load_settings(write(tmp_path, GOOD))
    assert s.mqtt.port == 18830
    assert s.control.mode == "off"
    assert s.mqtt.host == "127.0.0.1"  # untouched keys keep the file's value


def test_unknown_key_is_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as ei:
        load_settings(write(tmp_path, GOOD.replace("rate_hz = 10", "rate_hz = 10\nrat_hz = 3")))
    assert "control.rat_hz: unknown key" in str(ei.value)


def test_bad_values_name_their_path(tmp_path: Path) -> None:
    bad = GOOD.replace('mode = "reactive"', 'mode = "turbo"').replace("port = 1883", "port = 0")
    with pytest.raises(ConfigError) as ei:
        load_settings(write(tmp_path, bad))
    text = str(ei.value)
    assert "control.mode:" in text
    assert "'off', 'reactive', 'predictive' or 'shadow'" in text
    assert "mqtt.port:" in text


def test_bad_env_override_is_named(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COMPANIOND_CONTROL__RATE_HZ", "fast")
    with pytest.raises(ConfigError, match=r"control\.rate_hz"):
        load_settings(None)


def test_invalid_toml_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_settings(write(tmp_path, "[vehicle\n"))
    with pytest.raises(ConfigError, match="no such file"):
        load_settings(tmp_path / "nope.toml")


def test_a_directory_or_a_non_utf8_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="a directory, not a configuration file"):
        load_settings(tmp_path)
    latin1 = tmp_path / "latin1.toml"
    latin1.write_bytes(b'[vehicle]\nname = "K\xe4pt\xe4n"\n')
    with pytest.raises(ConfigError, match=r"not UTF-8 text \(byte 19\)"):
        load_settings(latin1)


@pytest.mark.parametrize("rate", ["1e-9", "0.5", "51", "inf"])
def test_a_control_rate_that_could_not_steer_is_refused(tmp_path: Path, rate: str) -> None:
    with pytest.raises(ConfigError, match=r"control\.rate_hz"):
        load_settings(write(tmp_path, GOOD.replace("rate_hz = 10", f"rate_hz = {rate}")))


def test_semantic_checks(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="needs a host"):
        load_settings(write(tmp_path, '[vehicle]\nconnection = "udpin://:14540"\n'))
    dup = '[[sensors]]\nname="a"\nport="/dev/x"\n[[sensors]]\nname="a"\nport="/dev/y"\n'
    with pytest.raises(ConfigError, match="repeated: a"):
        load_settings(write(tmp_path, dup))
    with pytest.raises(ConfigError, match="geofence"):
        load_settings(write(tmp_path, "[mission]\ngeofence = [[0.0, 0.0], [1.0, 1.0]]\n"))
    with pytest.raises(ConfigError, match="min_speed_m_s <= cruise"):
        load_settings(write(tmp_path, "[control]\ncruise_speed_m_s = 9.0\n"))


def test_password_never_in_repr(tmp_path: Path) -> None:
    s = load_settings(write(tmp_path, '[mqtt]\nusername = "boat"\npassword = "hunter2"\n'))
    assert "hunter2" not in repr(s)
    assert s.mqtt.password is not None
    assert s.mqtt.password.get_secret_value() == "hunter2"


def test_config_check_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["config", "check", str(write(tmp_path, GOOD))]) == 0
    assert "OK" in capsys.readouterr().out
    assert main(["config", "check", str(write(tmp_path, "[mqtt]\nprot = 1\n"))]) == 2
    assert "mqtt.prot: unknown key" in capsys.readouterr().err


def test_the_default_models_leeway_is_the_configs(tmp_path: Path) -> None:
    from companiond.boat.compose import load_model
    from companiond.control.effect import DefaultEffectModel

    s = load_settings(
        write(
            tmp_path,
            "[control]\nleeway_coeff = 0.05\napparent_leeway_s_m = 0.004\n"
            "[adaptive]\nenabled = false\n",
        )
    )
    model, error = load_model(s)
    assert error is None
    assert isinstance(model, DefaultEffectModel)
    assert (model.leeway_coeff, model.apparent_leeway) == (0.05, 0.004)
    assert (
        main(["config", "check", str(write(tmp_path, "[control]\napparent_leeway_s_m = 0.5\n"))])
        == 2
    )
