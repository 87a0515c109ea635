"""The rt_controller's ADS server process: admission, the listening socket, its entry point.

``python -m rt_controller.ads.server --image NAME`` attaches the process image by name and
serves until SIGTERM/SIGINT; the supervisor starts it so, with ``--settings`` (the JSON of
:class:`~rt_controller.settings.AdsServerSettings`, the ADS part of the controller's settings)
and ``--parent``. ``--create-image`` instead creates (and at exit removes) an image of its own,
for tests and benchmarks, configured by the defaults and the options. ``serve(config, image)``
is the coroutine underneath. When it listens it logs one line ``ads server listening on
HOST:PORT net id X``. Every client request stamps the image's server heartbeat
(``SERVER_HEARTBEAT_OFFSET``, ``time.monotonic_ns()``).

Admission (:mod:`rt_controller.ads.admission`): with no ``allowed_hosts`` only loopback peers
are accepted, unless ``allow_any_host``; a server bound beyond loopback needs one of the two
(else the settings do not validate), and the opt-out is logged as a warning at start. Beyond
``max_connections_per_host`` or ``max_connections`` a new connection replaces an idle one (or
one from a host holding more) or is closed; a connection idle for ``idle_timeout_s`` is closed
(all logged, rate-limited). A request whose source NetId is outside ``allowed_net_ids`` is
answered with AMS error 0x6 (target port not found) and the connection stays open (closing it
would cut every other AMS port multiplexed on it).

Memory: every resource a peer can make the server spend has a bound in
:class:`~rt_controller.settings.AdsServerSettings`; what the connections buffer together (write
buffers and large frames being received) is bounded by ``max_buffered_bytes``
(docs/robustness-ads.md).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import os
import signal
import sys
import time
from collections.abc import Sequence
from typing import Any, cast

from rt_controller.ads.admission import Admission
from rt_controller.ads.codec import AmsNetId
from rt_controller.ads.dispatch import Dispatcher, RateLimitedLog
from rt_controller.ads.notifications import NotificationBudget, Notifier
from rt_controller.ads.protocol import FIRST_ROUTER_PORT, AdsProtocol
from rt_controller.ads.symbols import PlcMemory, SymbolTable
from rt_controller.image import ProcessImage
from rt_controller.settings import AdsServerSettings, build_ads_settings
from shared.errors import ConfigError
from shared.logs import configure_logging
from shared.process import die_with_parent

__all__ = ["main", "serve"]

log = logging.getLogger("rt_controller.ads.server")


class _Server:
    """Connection bookkeeping: the :class:`~rt_controller.ads.protocol.ConnectionHooks`."""

    def __init__(self, config: AdsServerSettings, image: ProcessImage) -> None:
        self.config = config
        self.net_id = AmsNetId.from_str(config.net_id)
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
    config: AdsServerSettings, image: ProcessImage, stop: asyncio.Event | None = None
) -> None:
    """Serve ADS on ``config.bind_host:config.tcp_port`` until ``stop`` is set (or cancelled).

    Parameters
    ----------
    config : AdsServerSettings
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
    log.info("ads server listening on %s:%d net id %s", host, port, config.net_id)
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


async def _serve_until_signal(config: AdsServerSettings, image: ProcessImage) -> None:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    # A signal set to SIG_IGN (the server started by the supervisor ignores SIGINT, so Ctrl-C
    # reaches only the supervisor) stays ignored.
    signals = [s for s in (signal.SIGTERM, signal.SIGINT) if signal.getsignal(s) != signal.SIG_IGN]
    for sig in signals:
        loop.add_signal_handler(sig, stop.set)
    try:
        await serve(config, image, stop)
    finally:
        for sig in signals:
            loop.remove_signal_handler(sig)


def _parser() -> argparse.ArgumentParser:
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
    parser.add_argument("--settings", help="AdsServerSettings as JSON (from the supervisor)")
    parser.add_argument("--parent", type=int, default=0, help="die with this parent process")
    parser.add_argument("--bind", dest="bind_host", help="IP to listen on (127.0.0.1)")
    parser.add_argument("--port", dest="tcp_port", type=int, help="TCP port (48898)")
    parser.add_argument("--net-id", dest="ams_net_id", help="AMS NetId (default: BIND.1.1)")
    parser.add_argument("--max-connections", type=int)
    parser.add_argument("--max-connections-per-host", type=int)
    parser.add_argument(
        "--allow-any-host",
        action="store_true",
        default=None,
        help="accept any host when bound beyond loopback without an allow-list",
    )
    parser.add_argument("--log-level", default="INFO")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """The ADS server process: serve ``--image NAME`` (the supervisor's child) or a
    ``--create-image`` of its own until SIGTERM/SIGINT. Exit code 0 after a clean stop, 2 for
    bad settings."""
    parser = _parser()
    args = parser.parse_args(argv)
    configure_logging(args.log_level)
    if args.parent:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the supervisor's to handle
        die_with_parent(args.parent)
    try:
        base: dict[str, Any] = json.loads(args.settings) if args.settings else {}
        config = build_ads_settings(
            base,
            bind_host=args.bind_host,
            tcp_port=args.tcp_port,
            ams_net_id=args.ams_net_id,
            max_connections=args.max_connections,
            max_connections_per_host=args.max_connections_per_host,
            allow_any_host=args.allow_any_host,
        )
    except (ConfigError, ValueError) as exc:
        parser.error(str(exc))
    if args.create_image:
        image = ProcessImage.create(f"ct_ads_{os.getpid()}_{time.monotonic_ns() & 0xFFFFFF:06x}")
        log.info("created process image %s", image.name)
    else:
        image = ProcessImage.attach(args.image)
    try:
        asyncio.run(_serve_until_signal(config, image))
    finally:
        image.close()
    log.info("ads server stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
