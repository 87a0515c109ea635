"""One wording for settings that do not validate, in every process: each error names the value
where the user set it (the command-line option, the environment variable, the config file's
key) and says what was expected."""

from __future__ import annotations

import os
from collections.abc import Collection, Mapping

from pydantic import ValidationError

__all__ = ["format_settings_errors"]


def format_settings_errors(
    exc: ValidationError,
    *,
    env_prefix: str,
    overridden: Collection[str] = (),
    options: Mapping[str, str] | None = None,
    config_file: str | None = None,
    environ: Mapping[str, str] | None = None,
) -> str:
    """``"invalid settings: WHERE: WHAT; ..."``, one entry per error of ``exc``.

    Parameters
    ----------
    exc : ValidationError
        From constructing a ``pydantic-settings`` model.
    env_prefix : str
        The model's environment prefix (``"RT_"``, ``"TWIN_"``).
    overridden : collection of str
        Fields given on the command line (keyword overrides): named by their option.
    options : mapping or None
        Field -> option spelling where it is not ``--field-name`` (``{"bind_host": "--bind"}``).
    config_file : str or None
        The config file the model read, if any: a field set neither on the command line nor
        in the environment is named by its key there.
    environ : mapping or None
        The environment (default ``os.environ``).

    Returns
    -------
    str
        E.g. ``invalid settings: --port: Input should be less than or equal to 65535;
        RT_ALLOWED_HOSTS[0]: allowed_hosts entries must be IP addresses``. Nested locations
        follow the field: ``machines[0].id``.
    """
    env = os.environ if environ is None else environ
    options = options or {}
    lines = []
    for err in exc.errors():
        loc = [str(p) for p in err["loc"]]
        field = loc[0] if loc else ""
        rest = "".join(f"[{p}]" if p.isdigit() else f".{p}" for p in loc[1:])
        name = f"{env_prefix}{field.upper()}"
        if not field:
            where = ""  # a check across fields: its message names them
        elif field in overridden:
            where = options.get(field, f"--{field.replace('_', '-')}")
        elif name in env:
            where = f"{name}{rest}"
        elif config_file:
            where = f"{config_file}: key {field}{rest}"
        else:
            where = f"{field}{rest}"
        message = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            message = "unknown setting"
            if config_file and name not in env and field not in overridden:
                where = f"{config_file}: key {field}"
        lines.append(f"{where}: {message}" if where else message)
    return "invalid settings: " + "; ".join(lines)
