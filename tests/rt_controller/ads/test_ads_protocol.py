"""The asyncio protocol on a fake transport: framing (whole, byte by byte, several per read),
router frames, corrupt streams, back-pressure, admission and cleanup."""

from __future__ import annotations

import asyncio
import logging
import struct
from collections.abc import Iterator
from typing import Any

import pytest
from ads_server_helpers import frame, read_req, rw_req, write_req

from rt_controller.ads import codec
from rt_controller.ads.codec import AmsNetId
from rt_controller.ads.constants import (
    ADSIGRP_SYM_HNDBYNAME,
    ADSTRANS_SERVERCYCLE,
    AdsCommand,
    AmsTcpCommand,
)
from rt_controller.ads.dispatch import Dispatcher, RateLimitedLog
from rt_controller.ads.notifications import Notifier
from rt_controller.ads.protocol import FIRST_ROUTER_PORT, AdsProtocol
from rt_controller.ads.symbols import PlcMemory, SymbolTable
from rt_controller.image import ProcessImage
from shared.ads_contract import INDEXGROUP_DATA, symbol

HEARTBEAT = symbol("GVL_Twin.nHeartbeat").offset


class FakeTransport(asyncio.Transport):
    def __init__(self, peer: tuple[str, int] = ("127.0.0.1", 40000)) -> None:
        super().__init__()
        self.peer = peer
        self.written: list[bytes] = []
        self.closed = False
        self.aborted = False
        self.reading = True
        self.limits: tuple[int, int] | None = None

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        return self.peer if name == "peername" else default

    def write(self, data: bytes | bytearray | memoryview) -> None:
        assert not self.closed
        self.written.append(bytes(data))

    def is_closing(self) -> bool:
        return self.closed

    def close(self) -> None:
        self.closed = True

    def abort(self) -> None:
        self.closed = self.aborted = True

    def pause_reading(self) -> None:
        self.reading = False

    def resume_reading(self) -> None:
        self.reading = True

    def set_write_buffer_limits(self, high: int | None = None, low: int | None = None) -> None:
        self.limits = (high or 0, low or 0)

    def get_write_buffer_size(self) -> int:
        return 0  # everything written is taken at once


class Hooks:
    max_frame_bytes = 4096
    write_buffer_high_bytes = 1 << 16
    max_frames_per_turn = 64
    net_id = AmsNetId.from_str("10.0.0.9.1.1")

    def __init__(self, admit: bool = True) -> None:
        self.rate_log = RateLimitedLog(logging.getLogger("test"))
        self._admit = admit
        self.closed_protocols: list[AdsProtocol] = []
        self.port = FIRST_ROUTER_PORT

    def admit(self, protocol: AdsProtocol, host: str) -> bool:
        return self._admit

    def closed(self, protocol: AdsProtocol) -> None:
        self.closed_protocols.append(protocol)

    def router_port(self, requested: int) -> int:
        if requested:
            return requested
        self.port += 1
        return self.port - 1

    def buffer_room(self, size: int) -> bool:
        return True


@pytest.fixture(scope="module")
def image() -> Iterator[ProcessImage]:
    img = ProcessImage.create()
    yield img
    img.close()


@pytest.fixture
def dispatcher(image: ProcessImage) -> Dispatcher:
    return Dispatcher(PlcMemory(SymbolTable(), image), Notifier(image, first_delay_ns=0))


def connect(
    dispatcher: Dispatcher, hooks: Hooks | None = None
) -> tuple[AdsProtocol, FakeTransport]:
    protocol = AdsProtocol(dispatcher, hooks or Hooks())
    transport = FakeTransport()
    protocol.connection_made(transport)
    return protocol, transport


def replies(transport: FakeTransport) -> list[tuple[int, bytes]]:
    """Split everything written into AMS/TCP frames: (AMS/TCP command, payload)."""
    stream = b"".join(transport.written)
    out = []
    pos = 0
    while pos < len(stream):
        head = codec.decode_ams_tcp_header(stream, pos)
        out.append((head.command, stream[pos + 6 : pos + 6 + head.length]))
        pos += 6 + head.length
    assert pos == len(stream)
    return out


REQUESTS = [
    frame(AdsCommand.READ_STATE, invoke_id=1),
    frame(AdsCommand.READ, read_req(INDEXGROUP_DATA, HEARTBEAT, 4), invoke_id=2),
    frame(AdsCommand.WRITE, write_req(INDEXGROUP_DATA, HEARTBEAT, b"\x01\0\0\0"), invoke_id=3),
    frame(AdsCommand.READ_DEVICE_INFO, invoke_id=4),
]


def invoke_ids(transport: FakeTransport) -> list[int]:
    return [codec.decode_ams_header(p).invoke_id for c, p in replies(transport) if c == 0]


@pytest.mark.parametrize("split", ["whole", "bytes", "all-at-once", "odd"])
def test_frames_however_they_arrive(dispatcher: Dispatcher, split: str) -> None:
    protocol, transport = connect(dispatcher)
    stream = b"".join(REQUESTS)
    if split == "whole":
        chunks = REQUESTS
    elif split == "bytes":
        chunks = [stream[i : i + 1] for i in range(len(stream))]
    elif split == "all-at-once":
        chunks = [stream]
    else:
        chunks = [stream[i : i + 7] for i in range(0, len(stream), 7)]
    for chunk in chunks:
        protocol.data_received(chunk)
    assert invoke_ids(transport) == [1, 2, 3, 4]
    if split == "all-at-once":
        assert len(transport.written) == 1  # one write per read, whole frames only


def test_router_frames(dispatcher: Dispatcher) -> None:
    protocol, transport = connect(dispatcher)
    protocol.data_received(codec.encode_ams_tcp_frame(AmsTcpCommand.PORT_CONNECT, b"\0\0"))
    protocol.data_received(codec.encode_ams_tcp_frame(AmsTcpCommand.PORT_CONNECT, b"\x89\x80"))
    protocol.data_received(codec.encode_ams_tcp_frame(AmsTcpCommand.GET_LOCAL_NETID, b""))
    protocol.data_received(codec.encode_ams_tcp_frame(AmsTcpCommand.ROUTER_NOTE, b"xx"))
    got = replies(transport)
    assert got[0] == (
        AmsTcpCommand.PORT_CONNECT,
        bytes([127, 0, 0, 1, 1, 1]) + struct.pack("<H", FIRST_ROUTER_PORT),
    )
    assert got[1] == (AmsTcpCommand.PORT_CONNECT, bytes([127, 0, 0, 1, 1, 1]) + b"\x89\x80")
    assert got[2] == (AmsTcpCommand.GET_LOCAL_NETID, Hooks.net_id.raw)
    assert len(got) == 3 and not transport.closed
    protocol.data_received(
        REQUESTS[0] + codec.encode_ams_tcp_frame(AmsTcpCommand.PORT_CLOSE, b"") + REQUESTS[1]
    )
    assert transport.closed and invoke_ids(transport) == [1]  # answered up to the close
    protocol.data_received(REQUESTS[2])  # closing: ignored
    assert invoke_ids(transport) == [1]


def test_port_connect_from_a_non_ipv4_peer_gets_the_server_net_id(dispatcher: Dispatcher) -> None:
    protocol = AdsProtocol(dispatcher, Hooks())
    transport = FakeTransport(("::1", 40000))
    protocol.connection_made(transport)
    protocol.data_received(codec.encode_ams_tcp_frame(AmsTcpCommand.PORT_CONNECT, b"\0\0"))
    assert replies(transport)[0][1][:6] == Hooks.net_id.raw


@pytest.mark.parametrize(
    "garbage",
    [
        b"\x00\x00" + struct.pack("<I", 0xFFFFFFFF),  # longer than max_frame_bytes
        b"\x00\x00" + struct.pack("<I", 10) + bytes(10),  # AMS packet shorter than its header
    ],
)
def test_a_corrupt_stream_closes_the_connection(
    dispatcher: Dispatcher, garbage: bytes, caplog: pytest.LogCaptureFixture
) -> None:
    protocol, transport = connect(dispatcher)
    protocol.data_received(REQUESTS[0] + garbage)
    assert transport.closed
    assert invoke_ids(transport) == [1]  # what came before is still answered
    assert any("corrupt" in r.getMessage() for r in caplog.records)
    protocol.connection_lost(None)
    other, other_transport = connect(dispatcher)  # other connections are unaffected
    other.data_received(REQUESTS[0])
    assert invoke_ids(other_transport) == [1]


def test_garbage_as_a_single_read_closes_too(dispatcher: Dispatcher) -> None:
    protocol, transport = connect(dispatcher)
    protocol.data_received(b"\x00\x00" + struct.pack("<I", 1 << 30))
    assert transport.closed and transport.written == []


def test_connection_lost_frees_handles_and_notifications(dispatcher: Dispatcher) -> None:
    hooks = Hooks()
    protocol, _transport = connect(dispatcher, hooks)
    name = b"GVL_Twin.nHeartbeat\0"
    protocol.data_received(frame(AdsCommand.READ_WRITE, rw_req(ADSIGRP_SYM_HNDBYNAME, 0, 4, name)))
    note = struct.pack("<IIIIII", INDEXGROUP_DATA, 0, 8, ADSTRANS_SERVERCYCLE, 0, 0)
    protocol.data_received(frame(AdsCommand.ADD_DEVICE_NOTIFICATION, note + bytes(16)))
    conn = protocol.connection
    assert conn is not None and len(conn.handles) == 1 and len(conn.notifications) == 1
    assert dispatcher.notifier.client_count == 1
    protocol.connection_lost(None)
    assert len(conn.handles) == 0 and len(conn.notifications) == 0
    assert dispatcher.notifier.client_count == 0
    assert hooks.closed_protocols == [protocol] and protocol.connection is None


def test_notifications_reach_the_transport(dispatcher: Dispatcher) -> None:
    protocol, transport = connect(dispatcher)
    note = struct.pack("<IIIIII", INDEXGROUP_DATA, 0, 8, ADSTRANS_SERVERCYCLE, 0, 0)
    protocol.data_received(frame(AdsCommand.ADD_DEVICE_NOTIFICATION, note + bytes(16)))
    transport.written.clear()
    dispatcher.notifier.poll(dispatcher.notifier.clock() + 10**9)
    ((_command, payload),) = replies(transport)
    assert codec.decode_ams_header(payload).command_id == AdsCommand.DEVICE_NOTIFICATION


def test_back_pressure_pauses_reading_and_drops_notifications(dispatcher: Dispatcher) -> None:
    protocol, transport = connect(dispatcher)
    assert transport.limits == (1 << 16, 1 << 14)
    note = struct.pack("<IIIIII", INDEXGROUP_DATA, 0, 8, ADSTRANS_SERVERCYCLE, 0, 0)
    protocol.data_received(frame(AdsCommand.ADD_DEVICE_NOTIFICATION, note + bytes(16)))
    transport.written.clear()
    protocol.pause_writing()
    assert not transport.reading
    dispatcher.notifier.poll(dispatcher.notifier.clock() + 10**9)
    conn = protocol.connection
    assert conn is not None and transport.written == [] and conn.notifications.dropped == 1
    protocol.resume_writing()
    assert transport.reading


def test_refused_connections_are_aborted(dispatcher: Dispatcher) -> None:
    protocol, transport = connect(dispatcher, Hooks(admit=False))
    assert transport.aborted and protocol.connection is None
    protocol.data_received(REQUESTS[0])
    assert transport.written == []
    protocol.connection_lost(None)


def test_an_unexpected_error_closes_only_this_connection(
    dispatcher: Dispatcher, caplog: pytest.LogCaptureFixture
) -> None:
    class Broken(Hooks):
        def router_port(self, requested: int) -> int:
            raise RuntimeError("bug")

    protocol, transport = connect(dispatcher, Broken())
    protocol.data_received(codec.encode_ams_tcp_frame(AmsTcpCommand.PORT_CONNECT, b"\0\0"))
    assert transport.aborted
    assert any("after an error" in r.getMessage() for r in caplog.records)
    other, other_transport = connect(dispatcher)
    other.data_received(REQUESTS[0])
    assert invoke_ids(other_transport) == [1]


def test_buffered_reads_go_through_the_receive_buffer(dispatcher: Dispatcher) -> None:
    protocol, transport = connect(dispatcher)
    stream = b"".join(REQUESTS)
    for i in range(0, len(stream), 13):  # as the transport delivers: recv_into, then updated
        chunk = stream[i : i + 13]
        buffer = protocol.get_buffer(-1)
        buffer[: len(chunk)] = chunk
        protocol.buffer_updated(len(chunk))
    assert invoke_ids(transport) == [1, 2, 3, 4]
