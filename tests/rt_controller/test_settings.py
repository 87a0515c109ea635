"""The rt_controller's one settings tree: its errors name where a value was set, and the ADS
server's entry point takes its part of the tree."""

from __future__ import annotations

import json

import pytest

from rt_controller.ads import server
from rt_controller.settings import RtSettings, build_ads_settings, build_settings
from shared.errors import ConfigError

FILES = {"machine_file": "well_damped_ac_head", "plant_file": "mismatch"}


@pytest.fixture(autouse=True)
def _no_rt_env(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for name in [n for n in os.environ if n.startswith("RT_")]:
        monkeypatch.delenv(name)


def test_an_option_is_named_by_its_spelling() -> None:
    with pytest.raises(ConfigError, match=r"^invalid settings: --port: Input should be less"):
        build_settings(tcp_port=70000, **FILES)
    with pytest.raises(ConfigError, match=r"--spin-us: Input should be less than or equal"):
        build_settings(spin_us=5000.0, **FILES)


def test_an_environment_variable_is_named(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RT_MAX_CONNECTIONS", "0")
    monkeypatch.setenv("RT_ALLOWED_NET_IDS", '["1.2.3"]')
    with pytest.raises(ConfigError) as info:
        build_settings(**FILES)
    text = str(info.value)
    assert "RT_MAX_CONNECTIONS: Input should be greater than or equal to 1" in text
    assert "RT_ALLOWED_NET_IDS: invalid AMS NetId '1.2.3'" in text


def test_exposure_is_one_check_across_fields() -> None:
    with pytest.raises(ConfigError, match="allowed_hosts"):
        build_settings(bind_host="0.0.0.0", **FILES)
    settings = build_settings(bind_host="0.0.0.0", allowed_hosts=("10.0.0.3",), **FILES)
    assert settings.ads.allowed_hosts == ("10.0.0.3",) and not settings.ads.open_to_any_host


def test_the_server_takes_the_supervisors_json_with_options_on_top() -> None:
    rt = RtSettings(max_connections=5, tcp_port=48899, **FILES)  # type: ignore[arg-type]
    base = json.loads(rt.ads.model_dump_json())
    config = build_ads_settings(base, tcp_port=None, max_connections_per_host=2)
    assert (config.tcp_port, config.max_connections, config.max_connections_per_host) == (
        48899,
        5,
        2,
    )


def test_the_server_entry_point_refuses_bad_settings(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        server.main(["--create-image", "--port", "70000"])
    assert info.value.code == 2
    assert "--port: Input should be less than or equal to 65535" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        server.main(["--image", "x", "--settings", '{"max_handles_per_client": 0}'])
    assert "max_handles_per_client: Input should be greater" in capsys.readouterr().err
