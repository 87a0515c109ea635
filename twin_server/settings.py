"""Settings of the twin's server process, from ``TWIN_*`` environment variables or a TOML file.

Built by :func:`load_settings` (or passed to :func:`twin_server.app.create_app`), never held in a
module-level instance, so tests and several apps in one process each get their own. Sources, the
first that sets a field wins: keyword overrides, ``TWIN_<FIELD>`` environment variables (complex
fields such as ``TWIN_MACHINES`` as JSON), then the TOML file named by ``TWIN_CONFIG_FILE``.
"""

from __future__ import annotations

import ipaddress
import os
import socket
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SecretStr,
    ValidationError,
    ValidationInfo,
    field_validator,
)
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

from shared.errors import ConfigError
from shared.resources import default_machine_file, shipped_file
from shared.settings_errors import format_settings_errors

DEFAULT_MACHINE_FILE = default_machine_file()
DATA_DIR = Path("var")
"""Where the SQLite default and a generated token live, relative to the working directory."""
NET_ID_PATTERN = r"^\d{1,3}(\.\d{1,3}){5}$"
ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
"""Machine ids and every id the API hands out (toolpaths, plans, jobs are 32 hex digits)."""
ORIGIN_PATTERN = r"^https?://[^/\s]+$"
REPLICA_ID_PATTERN = r"^[A-Za-z0-9._-]{1,64}$"


def default_replica_id() -> str:
    """``<hostname>-<pid>``, cut to the 64 characters a replica id may have."""
    host = "".join(c if c.isalnum() or c in "._-" else "-" for c in socket.gethostname())
    pid = f"-{os.getpid()}"
    return (host or "replica")[: 64 - len(pid)] + pid


class MachineConfig(BaseModel):
    """One controller the twin manages: its model (machine file) and ADS address."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    id: Annotated[str, Field(pattern=ID_PATTERN)]
    machine_file: Path = DEFAULT_MACHINE_FILE
    ams_net_id: Annotated[str, Field(pattern=NET_ID_PATTERN)]
    host: str = "127.0.0.1"
    tcp_port: Annotated[int, Field(gt=0, lt=65536)] = 48898
    description: str = ""


class TwinSettings(BaseSettings):
    """The server's inputs and limits; each field can be set as ``TWIN_<FIELD>`` (upper case).

    Attributes
    ----------
    host, port : where ``twin-server`` listens (loopback by default).
    database_url : str or None
        SQLAlchemy URL of the history store (``postgresql+psycopg://...``); when unset, SQLite at
        ``database_path``.
    database_path : Path
        The SQLite file used when ``database_url`` is unset.
    machines : tuple of MachineConfig
        The controllers; ``TWIN_MACHINES='[{"id": "m1", "ams_net_id": "127.0.0.2.1.1", ...}]'``.
    api_token : SecretStr or None
        Token for state-changing and costly requests (``Authorization: Bearer ...``), required
        once the server binds beyond loopback. When unset there, one is generated at first start
        and kept in ``token_file`` (mode 600; the log names the file, never the token).
    status_poll_s : float
        Period of each controller's status poll (100 ms).
    status_stale_s : float
        Status older than this counts as stale (link health).
    ads_timeout_ms : int
        ADS request timeout.
    watchdog_s : float
        The controller holds when a running job's heartbeat stops this long.
    history_flush_s : float
        How often buffered samples are written to the database.
    max_pending_cycles : int
        Samples buffered while the database is unavailable before a job fails cleanly.
    history_retention_days : float or None
        Keep the samples of jobs created this many days ago or later (cut at a UTC day
        boundary, never before an unfinished job); older ones are removed (whole day partitions
        on PostgreSQL, bounded batches on SQLite) and their jobs say so. None: keep forever.
    max_sample_query_cycles : int
        Largest cycle range one samples request returns.
    max_upload_bytes : int
        Largest request body for a toolpath upload, bytes (413 beyond). Default 4 MiB.
    max_stored_toolpaths : int
        Toolpaths kept; one more gets 507.
    max_interpolation_cycles : int
        Longest interpolation the API runs, cycles (500,000 cycles are 1000 s at 2 ms).
    machine_file : Path
        The machine file of the twin used for toolpaths without a machine (G-code A/C import,
        interpolation endpoint).
    db_connect_timeout_s : int
        PostgreSQL: longest wait to open a connection (psycopg ``connect_timeout``, >= 2 s).
    db_statement_timeout_s : float
        PostgreSQL: ``statement_timeout`` of every connection (enforced by the server).
    db_pool_timeout_s : float
        Longest wait for a free connection of the pool.
    storage_retry_max_s : float
        Longest pause between two attempts to store queued samples and job states while the
        database is unavailable (the pause doubles from ``history_flush_s`` up to this).
    final_state_wait_s : float
        How long a finished job waits for its final state to be stored before it publishes that
        state from memory (the store keeps retrying; the machine is free either way).
    shutdown_flush_s : float
        At shutdown, how long the server keeps trying to store what is queued; what is left is
        written at the next start (``recover``).
    allowed_hosts : tuple of str
        ``Host`` header names the server answers (400 otherwise: DNS rebinding). Empty (the
        default): the loopback names, Starlette's ``testserver`` and ``host`` itself; any host
        when ``host`` is a wildcard address (0.0.0.0, ::). ``"*"`` accepts every name.
    allowed_origins : tuple of str
        Origins (``https://cam.example:8443``) besides the server's own whose pages may send
        state-changing requests; any other ``Origin`` gets 403 (cross-site requests).
    retry_after_s : int
        ``Retry-After`` of a 503 while the database is unavailable, s.
    fleet : bool
        Run as one replica of a fleet sharing a PostgreSQL database (docs/fleet.md): machines
        are owned through leases, jobs handed over, CPU work queued in the database. False: the
        single server.
    replica_id : str
        This replica's name in the fleet (1-64 characters ``[A-Za-z0-9._-]``), by default
        ``<hostname>-<pid>``.
    lease_ttl_s : float
        How long a machine's lease lasts without renewal: a dead replica's machines are taken
        over after this.
    lease_renew_s : float
        How often a replica renews its leases and heartbeat (less than half ``lease_ttl_s``).
    workers : int
        CPU work items (plans, ...) this replica runs at once.
    work_max_attempts : int
        Claims of one work item before it fails (a replica died with it each time).
    """

    model_config = SettingsConfigDict(env_prefix="TWIN_", frozen=True, extra="forbid")

    host: str = "127.0.0.1"
    port: Annotated[int, Field(gt=0, lt=65536)] = 8000
    database_url: str | None = None
    database_path: Path = DATA_DIR / "contour-twin.sqlite"
    machines: tuple[MachineConfig, ...] = ()
    api_token: SecretStr | None = None
    token_file: Path = DATA_DIR / "api-token"
    status_poll_s: Annotated[float, Field(gt=0, le=10)] = 0.1
    status_stale_s: Annotated[float, Field(gt=0)] = 0.5
    ads_timeout_ms: Annotated[int, Field(ge=50, le=60_000)] = 1000
    watchdog_s: Annotated[float, Field(gt=0, le=60)] = 1.0
    history_flush_s: Annotated[float, Field(gt=0, le=10)] = 0.2
    max_pending_cycles: Annotated[int, Field(gt=0)] = 2_000_000
    history_retention_days: Annotated[float, Field(gt=0)] | None = None
    max_sample_query_cycles: Annotated[int, Field(gt=0)] = 500_000
    max_upload_bytes: Annotated[int, Field(gt=0)] = 4 * 1024 * 1024
    max_stored_toolpaths: Annotated[int, Field(gt=0)] = 1000
    max_interpolation_cycles: Annotated[int, Field(gt=0)] = 500_000
    machine_file: Path = DEFAULT_MACHINE_FILE
    # Storage faults (docs/robustness-recovery.md).
    db_connect_timeout_s: Annotated[int, Field(ge=2, le=600)] = 5
    db_statement_timeout_s: Annotated[float, Field(gt=0, le=3600)] = 30.0
    db_pool_timeout_s: Annotated[float, Field(gt=0, le=600)] = 10.0
    storage_retry_max_s: Annotated[float, Field(gt=0, le=600)] = 5.0
    final_state_wait_s: Annotated[float, Field(ge=0, le=600)] = 5.0
    shutdown_flush_s: Annotated[float, Field(ge=0, le=600)] = 10.0
    # HTTP edge: Host and Origin checks, outage answers (docs/robustness-rest.md).
    allowed_hosts: tuple[Annotated[str, Field(min_length=1, max_length=255)], ...] = ()
    allowed_origins: tuple[Annotated[str, Field(pattern=ORIGIN_PATTERN)], ...] = ()
    retry_after_s: Annotated[int, Field(ge=1, le=3600)] = 2
    # Operation: the twin's own AMS NetId, logging.
    local_ams_net_id: Annotated[str | None, Field(pattern=NET_ID_PATTERN)] = None
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    access_log: bool = True
    link_retry_max_s: Annotated[float, Field(gt=0, le=600)] = 5.0
    # Fleet: replicas on one PostgreSQL database (docs/fleet.md, docs/fleet-core.md).
    fleet: bool = False
    replica_id: Annotated[str, Field(pattern=REPLICA_ID_PATTERN)] = Field(
        default_factory=default_replica_id
    )
    lease_ttl_s: Annotated[float, Field(ge=0.2, le=600)] = 3.0
    lease_renew_s: Annotated[float, Field(ge=0.05, le=300)] = 1.0
    workers: Annotated[int, Field(ge=1, le=256)] = 2
    work_max_attempts: Annotated[int, Field(ge=1, le=100)] = 3

    @field_validator("machine_file")
    @classmethod
    def _shipped_machine(cls, value: Path) -> Path:
        try:
            return shipped_file("machines", value)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None

    @field_validator("lease_renew_s")
    @classmethod
    def _renew_within_ttl(cls, value: float, info: ValidationInfo) -> float:
        ttl = info.data.get("lease_ttl_s")
        if ttl is not None and not value < ttl / 2:
            raise ValueError(
                f"must be less than half of lease_ttl_s ({ttl} s), so that one late renewal "
                "does not lose the leases"
            )
        return value

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        config_file = os.environ.get("TWIN_CONFIG_FILE")
        if config_file:
            if not Path(config_file).is_file():
                raise ConfigError(f"TWIN_CONFIG_FILE={config_file}: no such file")
            sources.append(TomlConfigSettingsSource(settings_cls, toml_file=config_file))
        return tuple(sources)

    @property
    def effective_database_url(self) -> str:
        """``database_url``, or the SQLite URL of ``database_path``."""
        return self.database_url or f"sqlite:///{self.database_path}"

    @property
    def binds_beyond_loopback(self) -> bool:
        """Whether ``host`` accepts connections from other machines."""
        if self.host in ("localhost",):
            return False
        try:
            return not ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return True


def load_settings(**overrides: Any) -> TwinSettings:
    """Settings from the sources above, with ``overrides`` (field name -> value) on top.

    Raises
    ------
    ConfigError
        A setting that does not validate, named as the user set it: the environment variable
        (``TWIN_PORT``), the key of the config file, or the command-line option; or a missing or
        unreadable config file.
    """
    try:
        return TwinSettings(**overrides)
    except ValidationError as exc:
        raise ConfigError(_settings_errors(exc, set(overrides))) from None
    except ConfigError:
        raise
    except (OSError, ValueError) as exc:  # an unreadable or malformed TOML file
        raise ConfigError(f"TWIN_CONFIG_FILE={os.environ.get('TWIN_CONFIG_FILE')}: {exc}") from None


def _settings_errors(exc: ValidationError, overridden: set[str]) -> str:
    """One line per error, naming where the bad value came from."""
    return format_settings_errors(
        exc,
        env_prefix="TWIN_",
        overridden=overridden,
        config_file=os.environ.get("TWIN_CONFIG_FILE"),
    )
