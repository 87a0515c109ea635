"""The one wording of settings errors: option, environment variable or config-file key."""

from __future__ import annotations

from typing import Annotated

import pytest
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from shared.settings_errors import format_settings_errors


class Inner(BaseModel):
    id: Annotated[str, Field(min_length=2)]


class Model(BaseModel):
    model_config = ConfigDict(extra="forbid")

    bind_host: str = "127.0.0.1"
    tcp_port: Annotated[int, Field(le=65535)] = 48898
    items: tuple[Inner, ...] = ()


def errors(**values: object) -> ValidationError:
    with pytest.raises(ValidationError) as info:
        Model(**values)
    return info.value


def test_an_option_is_named_as_spelled_on_the_command_line() -> None:
    exc = errors(tcp_port=70000, bind_host=1)
    text = format_settings_errors(
        exc, env_prefix="RT_", overridden={"tcp_port", "bind_host"}, options={"tcp_port": "--port"}
    )
    assert text.startswith("invalid settings: ")
    assert "--port: Input should be less than or equal to 65535" in text
    assert "--bind-host: Input should be a valid string" in text


def test_an_environment_variable_and_a_nested_location() -> None:
    exc = errors(items=[{"id": "x"}])
    text = format_settings_errors(exc, env_prefix="TWIN_", environ={"TWIN_ITEMS": "[...]"})
    assert text == ("invalid settings: TWIN_ITEMS[0].id: String should have at least 2 characters")


def test_a_config_file_key_and_an_unknown_setting() -> None:
    exc = errors(prot=8001, tcp_port=70000)
    text = format_settings_errors(exc, env_prefix="TWIN_", config_file="twin.toml", environ={})
    assert "twin.toml: key prot: unknown setting" in text
    assert "twin.toml: key tcp_port: Input should be" in text
    # Without any source: the field name.
    assert "tcp_port: Input should be" in format_settings_errors(exc, env_prefix="X_", environ={})
