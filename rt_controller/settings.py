"""Settings of the ``rt-controller`` processes: environment ``RT_*``, overridden by CLI arguments.

Built by :func:`build_settings` (never a module-level singleton). The supervisor builds them once
and hands them to its children as JSON, so every process runs with the same values. Units are in
the names; the cycle time is not a setting but read from the machine file.
"""

from __future__ import annotations

import ipaddress
import os
from pathlib import Path
from typing import Annotated, Any

from pydantic import Field, ValidationError, ValidationInfo, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from rt_controller.ads.admission import check_exposure
from shared.errors import ConfigError
from shared.machine import Machine
from shared.machine_file import load_machine, load_plant
from shared.resources import shipped_file

PositiveSeconds = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class RtSettings(BaseSettings):
    """Everything the supervisor, the 2 ms loop process and the ADS server process need.

    Attributes
    ----------
    machine_file, plant_file : Path
        The twin's machine file and the simulated plant's file (``--machine``, ``--plant``), or
        the names of shipped ones (``well_damped_ac_head``, ``mismatch``).
    cycle_time_s : float
        The loop period, s; taken from the machine file by :func:`build_settings`.
    bind_host : str
        IP address the ADS server listens on (loopback by default).
    tcp_port : int
        ADS TCP port (48898, the AMS router's).
    ams_net_id : str or None
        AMS NetId of the target; None = ``bind_host + ".1.1"``, as TwinCAT derives it.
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
    max_connections, max_connections_per_host, max_frame_bytes : int
        ADS server limits (see ``AdsServerConfig``, docs/robustness-ads.md).
    idle_timeout_s, evict_idle_s : float
        ADS connection idle timeout and the idle time after which a connection gives way to
        a new one at a connection limit, s.
    allowed_net_ids, allowed_hosts : tuple of str
        ADS admission lists; empty NetIds = all, empty hosts = loopback peers only.
    allow_any_host : bool
        Accept ADS connections from any host without an allow-list (needed to bind beyond
        loopback without ``allowed_hosts``; logged as a warning).
    max_notifications_per_client, max_handles_per_client, max_sum_commands : int
        ADS per-connection and per-request counts.
    write_buffer_high_bytes, max_reply_bytes, max_buffered_bytes : int
        ADS output bounds: per connection, per reply, server-wide.
    max_frames_per_turn : int
        ADS frames of one connection answered per event-loop turn.
    max_symbol_name_bytes, symbol_path_cache_entries : int
        Longest name in a by-name request; array-element paths cached.
    max_notification_sample_bytes, max_notification_bytes_per_client : int
        ADS notification sizes: one sample, all of a connection's.
    notification_bytes_per_s, notification_checks_per_s : int
        ADS notification budget per connection and second.
    notification_min_cycle_ms, notification_first_delay_ms : float
        Shortest ADS notification cycle; delay of a new notification's first sample, ms.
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
    bind_host: str = "127.0.0.1"
    tcp_port: Annotated[int, Field(ge=1, le=0xFFFF)] = 48898
    ams_net_id: str | None = None
    watchdog_s: PositiveSeconds = 1.0
    spin_us: Annotated[float, Field(ge=0, le=1000, allow_inf_nan=False)] = 200.0
    cpu_core: Annotated[int, Field(ge=-1)] = -1
    pin_cpu: bool = True
    sched_priority: Annotated[int, Field(ge=0, le=99)] = 80
    lock_memory: bool = False
    lateness_window_s: PositiveSeconds = 10.0
    max_connections: Annotated[int, Field(ge=1)] = 32
    max_connections_per_host: Annotated[int, Field(ge=1)] = 16
    idle_timeout_s: PositiveSeconds = 60.0
    evict_idle_s: PositiveSeconds = 1.0
    max_frame_bytes: Annotated[int, Field(ge=64)] = 1 << 20
    max_notifications_per_client: Annotated[int, Field(ge=1)] = 550
    max_handles_per_client: Annotated[int, Field(ge=1)] = 1000
    max_sum_commands: Annotated[int, Field(ge=1)] = 500
    write_buffer_high_bytes: Annotated[int, Field(ge=1)] = 256 << 10
    max_reply_bytes: Annotated[int, Field(ge=1)] = 2 << 20
    max_buffered_bytes: Annotated[int, Field(ge=1)] = 8 << 20
    max_frames_per_turn: Annotated[int, Field(ge=1)] = 64
    max_symbol_name_bytes: Annotated[int, Field(ge=1)] = 255
    symbol_path_cache_entries: Annotated[int, Field(ge=0)] = 4096
    max_notification_sample_bytes: Annotated[int, Field(ge=1)] = 64 << 10
    max_notification_bytes_per_client: Annotated[int, Field(ge=1)] = 256 << 10
    notification_bytes_per_s: Annotated[int, Field(ge=1)] = 2 << 20
    notification_checks_per_s: Annotated[int, Field(ge=1)] = 5000
    allowed_net_ids: tuple[str, ...] = ()
    allowed_hosts: tuple[str, ...] = ()
    allow_any_host: bool = False
    notification_min_cycle_ms: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 1.0
    notification_first_delay_ms: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 5.0
    ready_timeout_s: PositiveSeconds = 30.0
    shutdown_timeout_s: PositiveSeconds = 5.0
    loop_stall_s: PositiveSeconds = 5.0
    stats_file: Path | None = None
    stats_cycles: Annotated[int, Field(ge=1)] = 400_000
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

    @field_validator("bind_host")
    @classmethod
    def _ip(cls, value: str) -> str:
        ipaddress.ip_address(value)
        return value

    @model_validator(mode="after")
    def _exposure(self) -> RtSettings:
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


def build_settings(**overrides: Any) -> RtSettings:
    """Settings from ``RT_*`` environment variables with ``overrides`` (CLI) on top.

    ``None`` overrides are ignored (an option not given on the command line). The machine and
    plant files are loaded once here, so a bad file fails before any process starts, and the
    cycle time comes from the machine file.

    Raises
    ------
    ConfigError
        Invalid settings, or a machine/plant file that does not load.
    """
    given = {k: v for k, v in overrides.items() if v is not None}
    given.pop("cycle_time_s", None)
    try:
        first = RtSettings(**given)
    except ValidationError as exc:
        raise ConfigError(_format(exc)) from None
    machine = load_machine(first.machine_file)
    load_plant(first.plant_file, machine)
    return first.model_copy(update={"cycle_time_s": machine.cycle_time_s})


def settings_from_json(text: str) -> RtSettings:
    """The supervisor's settings as handed to a child (no environment lookup)."""
    try:
        return RtSettings.model_validate_json(text)
    except ValidationError as exc:
        raise ConfigError(_format(exc)) from None


def _format(exc: ValidationError) -> str:
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "(settings)"
        lines.append(f"setting {loc} (env RT_{loc.upper()}): {err['msg']}")
    return "\n".join(lines)
