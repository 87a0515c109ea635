"""The rt_controller's ADS server process: settings, admission, the listening socket.

``run_server(config, image_name)`` attaches the process image by name and serves until
SIGTERM/SIGINT; ``serve(config, image)`` is the coroutine underneath. When it listens it logs
one line ``ads server listening on HOST:PORT net id X``. Every client request stamps the
image's server heartbeat (``SERVER_HEARTBEAT_OFFSET``, ``time.monotonic_ns()``).

Admission (:mod:`rt_controller.ads.admission`): with no ``allowed_hosts`` only loopback peers
are accepted, unless ``allow_any_host``; a server bound beyond loopback needs one of the two
(else :class:`ConfigError`), and the opt-out is logged as a warning at start. Beyond
``max_connections_per_host`` or ``max_connections`` a new connection replaces an idle one (or
one from a host holding more) or is closed; a connection idle for ``idle_timeout_s`` is closed
(all logged, rate-limited). A request whose source NetId is outside ``allowed_net_ids`` is
answered with AMS error 0x6 (target port not found) and the connection stays open (closing it
would cut every other AMS port multiplexed on it).

Memory: every resource a peer can make the server spend has a bound in
:class:`AdsServerConfig`; what the connections buffer together (write buffers and large
frames being received) is bounded by ``max_buffered_bytes`` (docs/robustness-ads.md).

For tests and benchmarks, ``python -m rt_controller.ads.server --create-image [--bind
127.0.0.1] [--port N]`` creates (and at exit removes) its own image; in the product the
supervisor creates it.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import ipaddress
import logging
import os
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

from rt_controller.ads.admission import Admission, check_exposure, is_loopback
from rt_controller.ads.codec import AmsNetId
from rt_controller.ads.constants import AMS_TCP_PORT, MAX_ADS_SUB_COMMANDS
from rt_controller.ads.dispatch import DEFAULT_MAX_REPLY_BYTES, Dispatcher, RateLimitedLog
from rt_controller.ads.framer import DEFAULT_MAX_FRAME_SIZE
from rt_controller.ads.notifications import (
    DEFAULT_BYTES_PER_S,
    DEFAULT_CHECKS_PER_S,
    DEFAULT_MAX_CLIENT_BYTES,
    DEFAULT_MAX_NOTIFICATIONS,
    DEFAULT_MAX_SAMPLE_BYTES,
    NotificationBudget,
    Notifier,
)
from rt_controller.ads.protocol import FIRST_ROUTER_PORT, AdsProtocol
from rt_controller.ads.symbols import (
    DEFAULT_MAX_HANDLES,
    DEFAULT_MAX_NAME_BYTES,
    DEFAULT_PATH_CACHE_ENTRIES,
    PlcMemory,
    SymbolTable,
)
from rt_controller.image import ProcessImage
from shared.errors import ConfigError, ContourTwinError
from shared.logs import configure_logging

__all__ = ["AdsServerConfig", "main", "run_server", "serve"]

log = logging.getLogger("rt_controller.ads.server")


@dataclass(frozen=True)
class AdsServerConfig:
    """Settings of the ADS server (validated at construction; raise :class:`ConfigError`).

    Parameters
    ----------
    bind_host : str
        IP address to listen on (loopback by default; 127.0.0.2 etc. for a second emulator).
    tcp_port : int
        TCP port, 48898 by default (0 = any free port, logged when listening).
    ams_net_id : str or None
        The server's AMS NetId; None = ``bind_host + ".1.1"``.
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
    max_notifications_per_client : int
        Notifications per connection (Beckhoff: 550 per ADS port); one more answers 0x716.
    allowed_net_ids : tuple of str
        Source NetIds allowed to send requests; empty = all.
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
    max_handles_per_client : int
        Symbol handles open per connection; one more answers 0x716.
    max_sum_commands : int
        Sub-commands per sum request (0xF080-0xF082); more answers 0x70B.
    write_buffer_high_bytes : int
        Transport write-buffer high-water mark: above it the connection answers nothing more,
        reading pauses and its notification samples are dropped until it drains to a quarter.
    max_reply_bytes : int
        Longest reply data; a request whose reply would be longer answers 0x705.
    max_frames_per_turn : int
        Frames of one connection answered per event-loop turn; the rest wait for the next.
    max_buffered_bytes : int
        What all connections may buffer together (write buffers and frames longer than the
        64 KiB receive buffer); a reply over 64 KiB beyond it answers 0x707, a large frame
        waits (reading paused) until there is room.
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

    bind_host: str = "127.0.0.1"
    tcp_port: int = AMS_TCP_PORT
    ams_net_id: str | None = None
    max_connections: int = 32
    max_connections_per_host: int = 16
    idle_timeout_s: float = 60.0
    evict_idle_s: float = 1.0
    max_frame_bytes: int = DEFAULT_MAX_FRAME_SIZE
    max_notifications_per_client: int = DEFAULT_MAX_NOTIFICATIONS
    allowed_net_ids: tuple[str, ...] = ()
    allowed_hosts: tuple[str, ...] = ()
    allow_any_host: bool = False
    notification_min_cycle_ms: float = 1.0
    notification_first_delay_ms: float = 5.0
    max_handles_per_client: int = DEFAULT_MAX_HANDLES
    max_sum_commands: int = MAX_ADS_SUB_COMMANDS
    write_buffer_high_bytes: int = 256 << 10
    max_reply_bytes: int = DEFAULT_MAX_REPLY_BYTES
    max_buffered_bytes: int = 8 << 20
    max_frames_per_turn: int = 64
    max_symbol_name_bytes: int = DEFAULT_MAX_NAME_BYTES
    symbol_path_cache_entries: int = DEFAULT_PATH_CACHE_ENTRIES
    max_notification_sample_bytes: int = DEFAULT_MAX_SAMPLE_BYTES
    max_notification_bytes_per_client: int = DEFAULT_MAX_CLIENT_BYTES
    notification_bytes_per_s: int = DEFAULT_BYTES_PER_S
    notification_checks_per_s: int = DEFAULT_CHECKS_PER_S

    def __post_init__(self) -> None:
        try:
            ipaddress.ip_address(self.bind_host)
        except ValueError:
            raise ConfigError(f"bind_host must be an IP address, got {self.bind_host!r}") from None
        if not 0 <= self.tcp_port <= 0xFFFF:
            raise ConfigError(f"tcp_port must be 0..65535, got {self.tcp_port}")
        net_id_text = self.ams_net_id if self.ams_net_id is not None else self.bind_host + ".1.1"
        try:
            net_id = AmsNetId.from_str(net_id_text)
            allowed = tuple(AmsNetId.from_str(n) for n in self.allowed_net_ids)
        except ContourTwinError as exc:
            raise ConfigError(f"ADS server settings: {exc}") from None
        for host in self.allowed_hosts:
            try:
                ipaddress.ip_address(host)
            except ValueError:
                raise ConfigError(f"allowed_hosts entries must be IPs, got {host!r}") from None
        for name in (
            "max_connections",
            "max_connections_per_host",
            "max_notifications_per_client",
            "max_handles_per_client",
            "max_sum_commands",
            "write_buffer_high_bytes",
            "max_reply_bytes",
            "max_buffered_bytes",
            "max_frames_per_turn",
            "max_symbol_name_bytes",
            "max_notification_sample_bytes",
            "max_notification_bytes_per_client",
            "notification_bytes_per_s",
            "notification_checks_per_s",
        ):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.symbol_path_cache_entries < 0:
            raise ConfigError(
                f"symbol_path_cache_entries must be >= 0, got {self.symbol_path_cache_entries}"
            )
        for name in ("idle_timeout_s", "evict_idle_s"):
            value = getattr(self, name)
            if not (value > 0 and value < float("inf")):
                raise ConfigError(f"{name} must be a finite number > 0 s, got {value}")
        try:
            check_exposure(self.bind_host, self.allowed_hosts, self.allow_any_host)
        except ConfigError as exc:
            raise ConfigError(f"ADS server settings: {exc}") from None
        if self.max_frame_bytes < 64:
            raise ConfigError(f"max_frame_bytes must be at least 64, got {self.max_frame_bytes}")
        if not self.notification_min_cycle_ms > 0:
            raise ConfigError(
                f"notification_min_cycle_ms must be > 0, got {self.notification_min_cycle_ms}"
            )
        if not self.notification_first_delay_ms >= 0:
            raise ConfigError(
                f"notification_first_delay_ms must be >= 0, got {self.notification_first_delay_ms}"
            )
        object.__setattr__(self, "ams_net_id", str(net_id))
        object.__setattr__(self, "allowed_net_ids", tuple(str(n) for n in allowed))

    @property
    def net_id(self) -> AmsNetId:
        """``ams_net_id`` parsed."""
        return AmsNetId.from_str(str(self.ams_net_id))

    @property
    def open_to_any_host(self) -> bool:
        """True if a peer beyond loopback may connect with no allow-list (the opt-out)."""
        return self.allow_any_host and not self.allowed_hosts and not is_loopback(self.bind_host)


class _Server:
    """Connection bookkeeping: the :class:`~rt_controller.ads.protocol.ConnectionHooks`."""

    def __init__(self, config: AdsServerConfig, image: ProcessImage) -> None:
        self.config = config
        self.net_id = config.net_id
        self.max_frame_bytes = config.max_frame_bytes
        self.write_buffer_high_bytes = config.write_buffer_high_bytes
        self.max_buffered_bytes = config.max_buffered_bytes
        self.max_frames_per_turn = config.max_frames_per_turn
        self.rate_log = RateLimitedLog(log)
        self.admission = Admission(
            config.max_connections,
            config.max_connections_per_host,
            round(config.evict_idle_s * 1e9),
            config.allowed_hosts,
            config.allow_any_host,
        )
        self.notifier = Notifier(
            image,
            min_cycle_ns=round(config.notification_min_cycle_ms * 1e6),
            first_delay_ns=round(config.notification_first_delay_ms * 1e6),
            on_error=self._notifier_error,
            budget=NotificationBudget(
                max_sample_bytes=config.max_notification_sample_bytes,
                max_total_bytes=config.max_notification_bytes_per_client,
                bytes_per_s=config.notification_bytes_per_s,
                checks_per_s=config.notification_checks_per_s,
            ),
        )
        table = SymbolTable(
            max_name_bytes=config.max_symbol_name_bytes,
            path_cache_entries=config.symbol_path_cache_entries,
        )
        self.dispatcher = Dispatcher(
            PlcMemory(table, image),
            self.notifier,
            allowed_net_ids=(AmsNetId.from_str(n).raw for n in config.allowed_net_ids),
            max_handles_per_client=config.max_handles_per_client,
            max_notifications_per_client=config.max_notifications_per_client,
            max_sum_commands=config.max_sum_commands,
            net_id=self.net_id.raw,
            max_reply_bytes=config.max_reply_bytes,
            reply_room=self.buffer_room,
        )
        self.connections: set[AdsProtocol] = set()
        self._next_port = FIRST_ROUTER_PORT

    def protocol(self) -> AdsProtocol:
        return AdsProtocol(self.dispatcher, self)

    def admit(self, protocol: AdsProtocol, host: str) -> bool:
        admission = self.admission
        if not admission.permitted(host):
            self.rate_log(
                logging.WARNING,
                "host",
                "ads: refused connection from %s (%s)",
                protocol.peer,
                "not in allowed_hosts" if admission.allowed_hosts else "not a loopback peer",
            )
            return False
        admitted, victim = admission.admit(protocol, time.monotonic_ns())
        if not admitted:
            self.rate_log(
                logging.WARNING,
                "too-many",
                "ads: closed new connection from %s: %d connections from it, %d in all, "
                "none idle (max_connections_per_host %d, max_connections %d)",
                protocol.peer,
                admission.host_count(host),
                len(admission),
                admission.max_per_host,
                admission.max_connections,
            )
            return False
        if victim is not None:
            evicted = cast(AdsProtocol, victim)
            self.rate_log(
                logging.WARNING,
                "evicted",
                "ads: closed %s to make room for %s (connection limit)",
                evicted.peer,
                protocol.peer,
            )
            self._drop(evicted)
        self.connections.add(protocol)
        return True

    def closed(self, protocol: AdsProtocol) -> None:
        self.connections.discard(protocol)
        self.admission.remove(protocol)

    def _drop(self, protocol: AdsProtocol) -> None:
        """Close ``protocol`` now and forget it (its ``connection_lost`` comes later)."""
        self.closed(protocol)
        if protocol.transport is not None:
            protocol.transport.abort()

    def buffered_bytes(self) -> int:
        """Bytes all connections buffer now (write buffers, frames being received)."""
        return sum(p.buffered_bytes() for p in self.connections)

    def buffer_room(self, size: int) -> bool:
        return self.buffered_bytes() + size <= self.max_buffered_bytes

    def close_idle(self) -> int:
        """Close connections idle beyond ``idle_timeout_s``; how many were closed."""
        idle = self.admission.idle(time.monotonic_ns(), round(self.config.idle_timeout_s * 1e9))
        for peer in idle:
            protocol = cast(AdsProtocol, peer)
            self.rate_log(
                logging.INFO,
                "idle",
                "ads: closed %s: idle for more than %g s (idle_timeout_s)",
                protocol.peer,
                self.config.idle_timeout_s,
            )
            self._drop(protocol)
        return len(idle)

    async def sweep_idle(self) -> None:
        """Close idle connections, forever (a few times per ``idle_timeout_s``)."""
        period_s = min(self.config.idle_timeout_s / 4, 1.0)
        while True:
            await asyncio.sleep(period_s)
            self.close_idle()

    def router_port(self, requested: int) -> int:
        if requested:
            return requested
        port = self._next_port
        self._next_port = port + 1 if port < 0xFFFF else FIRST_ROUTER_PORT
        return port

    def _notifier_error(self, exc: BaseException) -> None:
        self.rate_log(
            logging.ERROR, "notifier", "ads: notifier cycle failed: %r", exc, exc_info=False
        )

    def close_connections(self) -> None:
        for protocol in list(self.connections):
            transport = protocol.transport
            if transport is not None:
                transport.abort()


async def serve(
    config: AdsServerConfig, image: ProcessImage, stop: asyncio.Event | None = None
) -> None:
    """Serve ADS on ``config.bind_host:config.tcp_port`` until ``stop`` is set (or cancelled).

    Parameters
    ----------
    config : AdsServerConfig
    image : ProcessImage
        Attached process image (the caller closes it).
    stop : asyncio.Event or None
        Set it to shut down; None serves until the task is cancelled.
    """
    loop = asyncio.get_running_loop()
    state = _Server(config, image)
    server = await loop.create_server(
        state.protocol, config.bind_host, config.tcp_port, reuse_address=True
    )
    notifier = asyncio.create_task(state.notifier.run(), name="ads-notifier")
    sweeper = asyncio.create_task(state.sweep_idle(), name="ads-idle-sweeper")
    host, port = server.sockets[0].getsockname()[:2]
    if config.open_to_any_host:
        log.warning(
            "ads server on %s accepts connections from ANY host (allow_any_host, no "
            "allowed_hosts): ADS has no authentication, anyone who reaches TCP %d can write "
            "the command ring",
            host,
            port,
        )
    log.info("ads server listening on %s:%d net id %s", host, port, config.ams_net_id)
    try:
        if stop is None:
            await asyncio.Future()
        else:
            await stop.wait()
    finally:
        server.close()
        state.close_connections()
        for task in (notifier, sweeper):
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        await server.wait_closed()
        # Let connection_lost callbacks run before the caller releases the image.
        await asyncio.sleep(0)


def _ensure_logging() -> None:
    configure_logging("INFO")


async def _serve_until_signal(config: AdsServerConfig, image: ProcessImage) -> None:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    # A signal the parent set to SIG_IGN (the supervisor ignores SIGINT in its children, so
    # Ctrl-C reaches only the supervisor) stays ignored.
    signals = [s for s in (signal.SIGTERM, signal.SIGINT) if signal.getsignal(s) != signal.SIG_IGN]
    for sig in signals:
        loop.add_signal_handler(sig, stop.set)
    try:
        await serve(config, image, stop)
    finally:
        for sig in signals:
            loop.remove_signal_handler(sig)


def run_server(config: AdsServerConfig, image_name: str) -> None:
    """Process entry point: attach the image ``image_name``, serve until SIGTERM/SIGINT.

    Configures logging (INFO to stderr) only if the process has none yet. A signal already
    set to ``SIG_IGN`` stays ignored.
    """
    _ensure_logging()
    image = ProcessImage.attach(image_name)
    try:
        asyncio.run(_serve_until_signal(config, image))
    finally:
        image.close()
    log.info("ads server stopped")


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m rt_controller.ads.server``: serve ``--image NAME`` or a ``--create-image``."""
    parser = argparse.ArgumentParser(
        prog="python -m rt_controller.ads.server", description="contour-twin ADS server"
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--image", help="attach the process image with this name")
    source.add_argument(
        "--create-image",
        action="store_true",
        help="create a zeroed process image of its own (tests, benchmarks); removed at exit",
    )
    parser.add_argument("--bind", default="127.0.0.1", help="IP to listen on (127.0.0.1)")
    parser.add_argument("--port", type=int, default=AMS_TCP_PORT, help="TCP port (48898)")
    parser.add_argument("--net-id", default=None, help="AMS NetId (default: BIND.1.1)")
    parser.add_argument("--max-connections", type=int, default=32)
    parser.add_argument("--max-connections-per-host", type=int, default=16)
    parser.add_argument(
        "--allow-any-host",
        action="store_true",
        help="accept any host when bound beyond loopback without an allow-list",
    )
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(argv)
    configure_logging(args.log_level)
    try:
        config = AdsServerConfig(
            bind_host=args.bind,
            tcp_port=args.port,
            ams_net_id=args.net_id,
            max_connections=args.max_connections,
            max_connections_per_host=args.max_connections_per_host,
            allow_any_host=args.allow_any_host,
        )
    except ConfigError as exc:
        parser.error(str(exc))
    if not args.create_image:
        run_server(config, args.image)
        return 0
    image = ProcessImage.create(f"ct_ads_{os.getpid()}_{time.monotonic_ns() & 0xFFFFFF:06x}")
    log.info("created process image %s", image.name)
    try:
        asyncio.run(_serve_until_signal(config, image))
    finally:
        image.close()
    log.info("ads server stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
