"""The asyncio protocol of one ADS/TCP connection: transport and framer buffer, nothing else.

``data_received`` feeds the framer, hands each AMS packet to the dispatcher and writes the
replies (whole frames, collected into one ``write`` of up to ``FLUSH_BYTES``). Router control
frames are answered here: 0x1000 port connect (reply: NetId + port), 0x1002 get local NetId,
0x0001 port close (the connection is closed), 0x1001 router note (ignored). A corrupt stream
(the framer raises :class:`~shared.errors.ProtocolError`) closes this connection only.

Flow control: when the transport's write buffer passes its high-water mark, the connection
stops answering (the frames not yet answered stay in the framer), reading pauses, and its
notification samples are dropped unsampled, until the buffer drains; then the held frames are
answered first. A connection's output is so bounded by the mark plus one flush of small replies
(``FLUSH_BYTES``) plus one large reply, which the dispatcher builds only within the server's
output budget. A frame longer than the receive buffer is buffered only once the server's
budget has room for it (``hooks.buffer_room``); until then reading pauses and the budget is
asked again every ``INPUT_RETRY_S``. CPU: one turn of the event loop answers at most
``hooks.max_frames_per_turn`` frames of a connection; the rest wait (reading paused) for the
next turn, so a read full of tiny requests cannot stall the other connections.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import logging
import socket
import time
from typing import Protocol, cast

from rt_controller.ads.admission import normalise_host
from rt_controller.ads.codec import (
    AMS_FRAME_HEAD_SIZE,
    AMS_TCP_HEADER_SIZE,
    AmsNetId,
    decode_port_connect_request,
    encode_local_net_id_reply,
    encode_port_connect_reply,
    unpack_ams_tcp_header,
)
from rt_controller.ads.constants import AmsTcpCommand
from rt_controller.ads.dispatch import ConnectionState, Dispatcher, RateLimitedLog
from rt_controller.ads.framer import AmsTcpFramer
from shared.errors import ProtocolError

__all__ = [
    "FIRST_ROUTER_PORT",
    "FLUSH_BYTES",
    "INPUT_RETRY_S",
    "RECEIVE_BUFFER_BYTES",
    "AdsProtocol",
    "ConnectionHooks",
]

log = logging.getLogger(__name__)

#: Bytes received per socket read (a larger frame is assembled over several reads).
RECEIVE_BUFFER_BYTES = 1 << 16
#: First AMS port handed out by 0x1000 port-connect (the TwinCAT router's dynamic range).
FIRST_ROUTER_PORT = 32768
#: Replies to one read are collected up to this many bytes, then written (and the write
#: buffer's mark checked) before the next frame is answered.
FLUSH_BYTES = 1 << 16
#: How often a connection waiting for buffer budget for a large frame asks again, s.
INPUT_RETRY_S = 0.02


class ConnectionHooks(Protocol):
    """What the protocol asks of the server that owns it."""

    max_frame_bytes: int
    write_buffer_high_bytes: int
    max_frames_per_turn: int
    net_id: AmsNetId
    rate_log: RateLimitedLog

    def admit(self, protocol: AdsProtocol, host: str) -> bool:
        """True to serve a new connection from ``host``; False closes it."""

    def closed(self, protocol: AdsProtocol) -> None:
        """The connection is gone."""

    def router_port(self, requested: int) -> int:
        """AMS port to hand out for a 0x1000 port-connect request."""

    def buffer_room(self, size: int) -> bool:
        """True if the server's buffer budget can take ``size`` more bytes now."""


class AdsProtocol(asyncio.BufferedProtocol):
    """One client connection.

    A buffered protocol: the transport receives into one preallocated buffer per connection
    (``receive_buffer_bytes``), so a read allocates nothing before it is framed.

    Parameters
    ----------
    dispatcher : Dispatcher
    hooks : ConnectionHooks
        Admission, limits and the server's NetId.
    """

    def __init__(self, dispatcher: Dispatcher, hooks: ConnectionHooks) -> None:
        self._dispatcher = dispatcher
        self._hooks = hooks
        self._framer = AmsTcpFramer(hooks.max_frame_bytes)
        self._receive = memoryview(bytearray(RECEIVE_BUFFER_BYTES))
        self._transport: asyncio.Transport | None = None
        self._conn: ConnectionState | None = None
        self._writing_paused = False
        self._reading = True
        self._held = False  # complete frames left for later: output full, or the turn is over
        self._input_reserved = 0  # budget granted to the large frame being received
        self._input_timer: asyncio.TimerHandle | None = None
        self._next_turn: asyncio.Handle | None = None  # more frames to answer next turn
        self.peer = "?"
        self.host = ""
        self.last_active_ns = time.monotonic_ns()
        """Monotonic ns of the accept, the last bytes received or notification the peer took."""

    def buffered_bytes(self) -> int:
        """Bytes this connection holds: write buffer plus framer (or its granted reservation)."""
        transport = self._transport
        pending = transport.get_write_buffer_size() if transport is not None else 0
        return pending + max(self._framer.buffered, self._input_reserved)

    @property
    def connection(self) -> ConnectionState | None:
        """The dispatcher's state of this connection (None before it was admitted)."""
        return self._conn

    @property
    def transport(self) -> asyncio.Transport | None:
        return self._transport

    # ------------------------------------------------------------------ lifecycle
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        transport = cast(asyncio.Transport, transport)
        peername = transport.get_extra_info("peername")
        if isinstance(peername, tuple) and len(peername) >= 2:
            self.host, self.peer = normalise_host(str(peername[0])), f"{peername[0]}:{peername[1]}"
        if not self._hooks.admit(self, self.host):
            transport.abort()
            return
        self._transport = transport
        sock = transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError):  # not TCP (e.g. a socketpair in tests)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        high = self._hooks.write_buffer_high_bytes
        transport.set_write_buffer_limits(high=high, low=high // 4)
        conn = self._dispatcher.new_connection(self.peer)
        conn.notifications.sink = self._send_notification
        self._conn = conn

    def connection_lost(self, exc: Exception | None) -> None:
        conn, self._conn = self._conn, None
        for pending in (self._input_timer, self._next_turn):
            if pending is not None:
                pending.cancel()
        self._input_timer = self._next_turn = None
        if conn is not None:
            conn.close()
            self._hooks.closed(self)
        self._transport = None

    def pause_writing(self) -> None:
        self._writing_paused = True
        if self._conn is not None:
            self._conn.notifications.pause()
        self._update_reading()

    def resume_writing(self) -> None:
        self._writing_paused = False
        transport, conn = self._transport, self._conn
        if conn is not None:
            conn.notifications.resume()
        if self._held and transport is not None and conn is not None:
            self.data_received(b"")  # answer the held frames first (may pause again)
        self._update_reading()

    def _update_reading(self) -> None:
        """Read while the output has room, no large frame waits for buffer budget and no frames
        wait for the next turn."""
        transport = self._transport
        if transport is None or transport.is_closing():
            return
        want = not self._writing_paused and self._input_timer is None and self._next_turn is None
        if want != self._reading:
            self._reading = want
            if want:
                transport.resume_reading()
            else:
                transport.pause_reading()

    def _send_notification(self, frame: bytes) -> bool:
        transport = self._transport
        if transport is None or self._writing_paused or transport.is_closing():
            return False
        if not transport.get_write_buffer_size():  # the peer has taken everything sent so far
            self.last_active_ns = time.monotonic_ns()
        transport.write(frame)
        return True

    # ------------------------------------------------------------------ data
    def get_buffer(self, sizehint: int) -> memoryview:
        return self._receive

    def buffer_updated(self, nbytes: int) -> None:
        self.last_active_ns = time.monotonic_ns()
        with self._receive[:nbytes] as data:
            self.data_received(data)

    def data_received(self, data: bytes | memoryview) -> None:
        """Frame ``data``, dispatch each AMS packet and write the replies (also for tests)."""
        transport, conn = self._transport, self._conn
        if transport is None or conn is None or transport.is_closing():
            return
        try:
            self._received(transport, conn, data)
        except Exception:  # a bug here must cost this connection only, and be seen once
            self._hooks.rate_log(
                logging.ERROR, "protocol-bug", "ads: closing %s after an error", self.peer,
                exc_info=True,
            )  # fmt: skip
            transport.abort()

    def _received(
        self, transport: asyncio.Transport, conn: ConnectionState, data: bytes | memoryview
    ) -> None:
        framer = self._framer
        handle_packet = self._dispatcher.handle_packet
        if not framer.buffered and not self._held and len(data) >= AMS_FRAME_HEAD_SIZE:
            # Common case: the read is exactly one AMS packet. Answer it straight from the
            # receive buffer (nothing the dispatcher returns refers to it); anything else,
            # including every malformed stream, goes through the framer.
            command, length = unpack_ams_tcp_header(data)
            if (
                command == 0
                and length == len(data) - AMS_TCP_HEADER_SIZE
                and length <= framer.max_frame_size
            ):
                reply = handle_packet(conn, data[AMS_TCP_HEADER_SIZE:])
                if reply is not None:
                    transport.write(reply)
                return
        if data:
            framer.feed(data)
        if self._writing_paused:
            self._held = True  # output full: answer nothing more until it drains
            return
        replies: list[bytes | bytearray] = []
        pending = 0
        turn = self._hooks.max_frames_per_turn
        self._held = False
        try:
            while (frame := framer.next_frame()) is not None:
                if frame.command == AmsTcpCommand.AMS_CMD:
                    reply = handle_packet(conn, frame.payload)
                    if reply is not None:
                        replies.append(reply)
                        pending += len(reply)
                elif not self._router_frame(frame.command, frame.payload, replies):
                    return
                if pending >= FLUSH_BYTES:
                    _write(transport, replies)
                    pending = 0
                    if transport.is_closing():  # the write failed: the peer is gone
                        return
                    if self._writing_paused:  # write() passed the high-water mark
                        self._held = True
                        return
                turn -= 1
                if turn <= 0 and framer.buffered and self._yield_turn():
                    break
        except ProtocolError as exc:
            self._corrupt(transport, exc, replies)
            return
        _write(transport, replies)
        self._budget_input()

    def _yield_turn(self) -> bool:
        """Answer the rest of the buffered frames in the next event-loop turn (False: no loop)."""
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # no event loop (unit tests drive the protocol by hand)
            return False
        self._held = True
        self._next_turn = loop.call_soon(self._take_turn)
        self._update_reading()
        return True

    def _take_turn(self) -> None:
        self._next_turn = None
        if self._held and not self._writing_paused:
            self.data_received(b"")
        self._update_reading()

    def _budget_input(self) -> None:
        """Grant a large frame being received its buffer budget, or pause until there is room."""
        framer = self._framer
        need = framer.next_frame_size
        granted = True
        if need <= RECEIVE_BUFFER_BYTES:
            self._input_reserved = 0
        elif need > self._input_reserved:
            granted = self._hooks.buffer_room(need - framer.buffered)
            if granted:
                self._input_reserved = need
        if granted:
            if self._input_timer is not None:
                self._input_timer.cancel()
                self._input_timer = None
            self._update_reading()
        elif self._input_timer is None:
            try:
                loop = asyncio.get_running_loop()
            except RuntimeError:  # no event loop (unit tests drive the protocol by hand)
                return
            self._input_timer = loop.call_later(INPUT_RETRY_S, self._retry_input)
            self._update_reading()

    def _retry_input(self) -> None:
        self._input_timer = None
        if self._transport is not None:
            self._budget_input()

    def _corrupt(
        self, transport: asyncio.Transport, exc: ProtocolError, replies: list[bytes | bytearray]
    ) -> None:
        """The stream cannot be resynchronised: answer what was complete, then close."""
        self._hooks.rate_log(
            logging.WARNING,
            "corrupt",
            "ads: closing %s: corrupt AMS/TCP stream (%s)",
            self.peer,
            exc,
        )
        _write(transport, replies)
        transport.close()

    def _router_frame(self, command: int, payload: bytes, replies: list[bytes | bytearray]) -> bool:
        """Answer an AMS/TCP router frame; False once the connection is to be closed."""
        if command == AmsTcpCommand.PORT_CONNECT:
            port = self._hooks.router_port(decode_port_connect_request(payload))
            replies.append(encode_port_connect_reply(self._client_net_id(), port))
            return True
        if command == AmsTcpCommand.GET_LOCAL_NETID:
            replies.append(encode_local_net_id_reply(self._hooks.net_id.raw))
            return True
        if command == AmsTcpCommand.PORT_CLOSE:
            transport = self._transport
            if transport is not None:
                _write(transport, replies)
                transport.close()
            return False
        self._hooks.rate_log(
            logging.INFO,
            f"router:{command}",
            "ads: ignored AMS/TCP command 0x%04X from %s",
            command,
            self.peer,
        )
        return True

    def _client_net_id(self) -> bytes:
        """NetId handed to a port-connecting client: its IPv4 address + .1.1 (AdsLib's rule)."""
        try:
            address = ipaddress.ip_address(self.host)
        except ValueError:
            return self._hooks.net_id.raw
        if isinstance(address, ipaddress.IPv4Address):
            return address.packed + b"\x01\x01"
        return self._hooks.net_id.raw


def _write(transport: asyncio.Transport, replies: list[bytes | bytearray]) -> None:
    """Write the collected replies as one buffer and empty the list."""
    if replies:
        transport.write(replies[0] if len(replies) == 1 else b"".join(replies))
        replies.clear()
