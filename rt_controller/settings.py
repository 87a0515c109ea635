"""Settings of the ``rt-controller`` processes: environment ``RT_*``, overridden by CLI arguments.

One tree: :class:`AdsServerSettings` holds what the ADS server child needs (validated once,
its defaults stated once), and :class:`RtSettings` is it plus what the supervisor and the loop
process need, read from ``RT_<FIELD>`` (every field of both, by the same name). Built by
:func:`build_settings` (never a module-level singleton). The supervisor builds them once and
hands them to its children as JSON (the ADS server child gets :attr:`RtSettings.ads`), so every
process runs with the same values. Units are in the names; the cycle time is not a setting but
read from the machine file.
"""

from __future__ import annotations

import ipaddress
import os
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Annotated, Any

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_settings import BaseSettings, SettingsConfigDict

from rt_controller.ads.admission import check_exposure, is_loopback
from rt_controller.ads.ams import AmsNetId
from rt_controller.ads.dispatch import DEFAULT_MAX_REPLY_BYTES
from rt_controller.ads.framer import DEFAULT_MAX_FRAME_SIZE
from rt_controller.ads.notifications import (
    DEFAULT_BYTES_PER_S,
    DEFAULT_CHECKS_PER_S,
    DEFAULT_FIRST_SAMPLE_DELAY_NS,
    DEFAULT_MAX_CLIENT_BYTES,
    DEFAULT_MAX_NOTIFICATIONS,
    DEFAULT_MAX_SAMPLE_BYTES,
    DEFAULT_MIN_CYCLE_NS,
)
from rt_controller.ads.symbols import (
    DEFAULT_MAX_HANDLES,
    DEFAULT_MAX_NAME_BYTES,
    DEFAULT_PATH_CACHE_ENTRIES,
)
from shared.ads_numbers import AMS_TCP_PORT, MAX_ADS_SUB_COMMANDS
from shared.errors import ConfigError, ContourTwinError
from shared.machine import Machine
from shared.machine_file import load_machine, load_plant
from shared.resources import shipped_file
from shared.settings_errors import format_settings_errors

__all__ = [
    "CLI_OPTIONS",
    "AdsServerSettings",
    "RtSettings",
    "build_ads_settings",
    "build_settings",
    "settings_from_json",
]

PositiveSeconds = Annotated[float, Field(gt=0, allow_inf_nan=False)]
PositiveMs = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Count = Annotated[int, Field(ge=1)]
CLI_OPTIONS = {
    "machine_file": "--machine",
    "plant_file": "--plant",
    "bind_host": "--bind",
    "tcp_port": "--port",
    "ams_net_id": "--net-id",
    "cpu_core": "--cpu",
}
"""Command-line options not spelled ``--field-name`` (``rt-controller`` and
``python -m rt_controller.ads.server``), for the error messages."""


def _net_id(value: str) -> str:
    try:
        return str(AmsNetId.from_str(value))
    except ContourTwinError as exc:
        raise ValueError(str(exc)) from None


class AdsServerSettings(BaseModel):
    """Settings of the ADS server process (docs/ads-interface.md "Limits").

    Attributes
    ----------
    bind_host : str
        IP address to listen on (loopback by default; 127.0.0.2 etc. for a second emulator).
    tcp_port : int
        TCP port, 48898 by default (the AMS router's).
    ams_net_id : str or None
        The server's AMS NetId; None = ``bind_host + ".1.1"``, as TwinCAT derives it.
    max_connections : int
        Connections served at once (see ``evict_idle_s`` for who gives way).
    max_connections_per_host : int
        Connections served at once from one IP address.
    idle_timeout_s : float
        A connection that sends nothing (and takes no notification) for this long is closed.
    evict_idle_s : float
        At a connection limit, a connection idle this long (or that never sent a request)
        makes room for a new one.
    max_frame_bytes : int
        Largest AMS/TCP length field accepted (AMS header + ADS data); a longer frame closes
        the connection (corrupt stream).
    allowed_net_ids : tuple of str
        Source NetIds allowed to send requests; empty = all (others are answered 0x6).
    allowed_hosts : tuple of str
        Client IP addresses allowed to connect; empty = loopback peers only (or any host
        with ``allow_any_host``).
    allow_any_host : bool
        Accept any host when ``allowed_hosts`` is empty: the explicit opt-out a server bound
        beyond loopback needs without an allow-list (logged as a warning at start).
    notification_min_cycle_ms : float
        Shortest notifier cycle; requested cycle times below it (and 0) run at this rate.
    notification_first_delay_ms : float
        Delay of a new notification's first sample (AdsLib registers the callback only after
        the AddDeviceNotification reply).
    max_notifications_per_client : int
        Notifications per connection (Beckhoff: 550 per ADS port); one more answers 0x716.
    max_handles_per_client : int
        Symbol handles open per connection; one more answers 0x716.
    max_sum_commands : int
        Sub-commands per sum request (0xF080-0xF082); more answers 0x70B.
    write_buffer_high_bytes : int
        Transport write-buffer high-water mark: above it the connection answers nothing more,
        reading pauses and its notification samples are dropped until it drains to a quarter.
    max_reply_bytes : int
        Longest reply data; a request whose reply would be longer answers 0x705.
    max_buffered_bytes : int
        What all connections may buffer together (write buffers and frames longer than the
        64 KiB receive buffer); a reply over 64 KiB beyond it answers 0x707, a large frame
        waits (reading paused) until there is room.
    max_frames_per_turn : int
        Frames of one connection answered per event-loop turn; the rest wait for the next.
    max_symbol_name_bytes : int
        Longest symbol or type name in a by-name request; longer answers 0x705.
    symbol_path_cache_entries : int
        Resolved array-element paths cached server-wide (the oldest gives way).
    max_notification_sample_bytes : int
        Longest notification sample; longer answers 0x705.
    max_notification_bytes_per_client : int
        Sum of a connection's notification lengths; beyond answers 0x716.
    notification_bytes_per_s : int
        Sample bytes sent to one connection per second.
    notification_checks_per_s : int
        Notifications examined for one connection per second.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    bind_host: str = "127.0.0.1"
    tcp_port: Annotated[int, Field(ge=1, le=0xFFFF)] = AMS_TCP_PORT
    ams_net_id: str | None = None
    max_connections: Count = 32
    max_connections_per_host: Count = 16
    idle_timeout_s: PositiveSeconds = 60.0
    evict_idle_s: PositiveSeconds = 1.0
    max_frame_bytes: Annotated[int, Field(ge=64)] = DEFAULT_MAX_FRAME_SIZE
    allowed_net_ids: tuple[str, ...] = ()
    allowed_hosts: tuple[str, ...] = ()
    allow_any_host: bool = False
    notification_min_cycle_ms: PositiveMs = DEFAULT_MIN_CYCLE_NS / 1e6
    notification_first_delay_ms: Annotated[float, Field(ge=0, allow_inf_nan=False)] = (
        DEFAULT_FIRST_SAMPLE_DELAY_NS / 1e6
    )
    max_notifications_per_client: Count = DEFAULT_MAX_NOTIFICATIONS
    max_handles_per_client: Count = DEFAULT_MAX_HANDLES
    max_sum_commands: Count = MAX_ADS_SUB_COMMANDS
    write_buffer_high_bytes: Count = 256 << 10
    max_reply_bytes: Count = DEFAULT_MAX_REPLY_BYTES
    max_buffered_bytes: Count = 8 << 20
    max_frames_per_turn: Count = 64
    max_symbol_name_bytes: Count = DEFAULT_MAX_NAME_BYTES
    symbol_path_cache_entries: Annotated[int, Field(ge=0)] = DEFAULT_PATH_CACHE_ENTRIES
    max_notification_sample_bytes: Count = DEFAULT_MAX_SAMPLE_BYTES
    max_notification_bytes_per_client: Count = DEFAULT_MAX_CLIENT_BYTES
    notification_bytes_per_s: Count = DEFAULT_BYTES_PER_S
    notification_checks_per_s: Count = DEFAULT_CHECKS_PER_S

    @field_validator("bind_host")
    @classmethod
    def _ip(cls, value: str) -> str:
        try:
            ipaddress.ip_address(value)
        except ValueError:
            raise ValueError(f"expected an IP address, got {value!r}") from None
        return value

    @field_validator("allowed_hosts")
    @classmethod
    def _ips(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for host in value:
            try:
                ipaddress.ip_address(host)
            except ValueError:
                raise ValueError(f"allowed_hosts entries must be IPs, got {host!r}") from None
        return value

    @field_validator("ams_net_id")
    @classmethod
    def _one_net_id(cls, value: str | None) -> str | None:
        return None if value is None else _net_id(value)

    @field_validator("allowed_net_ids")
    @classmethod
    def _net_ids(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        return tuple(_net_id(n) for n in value)

    @model_validator(mode="after")
    def _exposure(self) -> AdsServerSettings:
        try:
            check_exposure(self.bind_host, self.allowed_hosts, self.allow_any_host)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        return self

    @property
    def net_id(self) -> str:
        """The AMS NetId in force (``ams_net_id`` or ``bind_host + ".1.1"``)."""
        return self.ams_net_id if self.ams_net_id is not None else self.bind_host + ".1.1"

    @property
    def open_to_any_host(self) -> bool:
        """True if a peer beyond loopback may connect with no allow-list (the opt-out)."""
        return self.allow_any_host and not self.allowed_hosts and not is_loopback(self.bind_host)


class RtSettings(BaseSettings, AdsServerSettings):
    """Everything the supervisor, the 2 ms loop process and the ADS server process need: the
    fields of :class:`AdsServerSettings` (the ADS server's, :attr:`ads`) and these.

    Attributes
    ----------
    machine_file, plant_file : Path
        The twin's machine file and the simulated plant's file (``--machine``, ``--plant``), or
        the names of shipped ones (``well_damped_ac_head``, ``mismatch``).
    cycle_time_s : float
        The loop period, s; taken from the machine file by :func:`build_settings`.
    watchdog_s : float
        Watchdog time used when the client leaves ``stParams.fWatchdog_s`` at 0, s.
    spin_us : float
        Busy-wait before each deadline after the sleep, µs (0 = sleep only; never the period).
    cpu_core : int
        Core the loop process is pinned to; -1 = the last core it may run on.
    pin_cpu : bool
        Pin the loop process at all.
    sched_priority : int
        SCHED_FIFO priority of the loop process, 1..99; 0 keeps SCHED_OTHER. Where real-time
        scheduling is not permitted the loop falls back to SCHED_OTHER quietly.
    lock_memory : bool
        ``mlockall`` the loop process where permitted. Off by default: it locks every mapping
        (about 270 MB with numpy and scipy loaded) for little gain on a host without swap.
    lateness_window_s : float
        Window of the status' p99 lateness, s.
    ready_timeout_s : float
        Time both children get to come up, s.
    shutdown_timeout_s : float
        Time each child gets to end after SIGTERM before it is killed, s.
    loop_stall_s : float
        The supervisor treats a loop heartbeat older than this as a failed loop, s.
    stats_file : Path or None
        If set, the loop process writes its lateness record and CPU times there at exit
        (``bench/rt_loop.py``).
    stats_cycles : int
        Cycles of lateness the loop keeps for ``stats_file`` (a ring, preallocated).
    log_level : str
    """

    model_config = SettingsConfigDict(env_prefix="RT_", extra="forbid", frozen=True)

    machine_file: Path
    plant_file: Path
    cycle_time_s: PositiveSeconds = 0.002
    watchdog_s: PositiveSeconds = 1.0
    spin_us: Annotated[float, Field(ge=0, le=1000, allow_inf_nan=False)] = 200.0
    cpu_core: Annotated[int, Field(ge=-1)] = -1
    pin_cpu: bool = True
    sched_priority: Annotated[int, Field(ge=0, le=99)] = 80
    lock_memory: bool = False
    lateness_window_s: PositiveSeconds = 10.0
    ready_timeout_s: PositiveSeconds = 30.0
    shutdown_timeout_s: PositiveSeconds = 5.0
    loop_stall_s: PositiveSeconds = 5.0
    stats_file: Path | None = None
    stats_cycles: Count = 400_000
    log_level: str = "INFO"

    @field_validator("machine_file", "plant_file")
    @classmethod
    def _shipped(cls, value: Path, info: ValidationInfo) -> Path:
        """A file, or the name of a shipped machine or plant (``well_damped_ac_head``)."""
        kind = "machines" if info.field_name == "machine_file" else "plants"
        try:
            return shipped_file(kind, value)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None

    @property
    def ads(self) -> AdsServerSettings:
        """The ADS server's part of the tree (what the supervisor hands its ADS server child)."""
        return AdsServerSettings.model_construct(
            **{name: getattr(self, name) for name in AdsServerSettings.model_fields}
        )

    @property
    def cycle_time_ns(self) -> int:
        return round(self.cycle_time_s * 1e9)

    def loop_cpu(self) -> int | None:
        """The core to pin the loop to, or None (pinning off)."""
        if not self.pin_cpu:
            return None
        if self.cpu_core >= 0:
            return self.cpu_core
        return max(os.sched_getaffinity(0))

    def load_machine(self) -> Machine:
        return load_machine(self.machine_file)


def _config_error(exc: ValidationError, overridden: Collection[str] = ()) -> ConfigError:
    return ConfigError(
        format_settings_errors(exc, env_prefix="RT_", overridden=overridden, options=CLI_OPTIONS)
    )


def build_settings(**overrides: Any) -> RtSettings:
    """Settings from ``RT_*`` environment variables with ``overrides`` (CLI) on top.

    ``None`` overrides are ignored (an option not given on the command line). The machine and
    plant files are loaded once here, so a bad file fails before any process starts, and the
    cycle time comes from the machine file.

    Raises
    ------
    ConfigError
        Invalid settings (each named as the user set it: option, ``RT_*`` variable), or a
        machine/plant file that does not load.
    """
    given = {k: v for k, v in overrides.items() if v is not None}
    given.pop("cycle_time_s", None)
    try:
        first = RtSettings(**given)
    except ValidationError as exc:
        raise _config_error(exc, given) from None
    machine = load_machine(first.machine_file)
    load_plant(first.plant_file, machine)
    return first.model_copy(update={"cycle_time_s": machine.cycle_time_s})


def build_ads_settings(
    base: Mapping[str, Any] | None = None, **overrides: Any
) -> AdsServerSettings:
    """The ADS server's settings from ``base`` (a JSON object handed down by the supervisor, or
    nothing: the defaults) with ``overrides`` (command-line options, ``None`` = not given) on
    top. No environment lookup.

    Raises
    ------
    ConfigError
        Invalid settings, named by option or field.
    """
    given = {k: v for k, v in overrides.items() if v is not None}
    try:
        return AdsServerSettings.model_validate({**(base or {}), **given})
    except ValidationError as exc:
        raise _config_error(exc, given) from None


def settings_from_json(text: str) -> RtSettings:
    """The supervisor's settings as handed to a child (no environment lookup)."""
    try:
        return RtSettings.model_validate_json(text)
    except ValidationError as exc:
        raise _config_error(exc) from None
