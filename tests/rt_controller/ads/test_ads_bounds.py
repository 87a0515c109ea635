"""Every resource a peer can make the ADS server spend is bounded before it is spent (issue 12):
replies (D1), a connection's output (D2), symbol names and the path cache (D3), connections
per host, eviction and the idle timeout (D4), notification sizes and budgets (D5), the target
NetId, and the exposure policy. In-process: dispatcher, protocol on a fake transport, and
``serve()`` over loopback sockets; no child processes.
"""

from __future__ import annotations

import asyncio
import struct
import time
import tracemalloc
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from ads_server_helpers import (
    SERVER,
    closed_by_server,
    frame,
    free_port,
    notification_req,
    packet,
    read_req,
    request,
    running,
    rw_req,
)
from pydantic import ValidationError

from rt_controller.ads import codec
from rt_controller.ads.admission import Admission, check_exposure
from rt_controller.ads.codec import AmsNetId
from rt_controller.ads.constants import (
    ADSIGRP_SUMUP_READ,
    ADSIGRP_SUMUP_READWRITE,
    ADSIGRP_SYM_INFOBYNAMEEX,
    ADSTRANS_SERVERCYCLE,
    AdsCommand,
    AdsErrorCode,
)
from rt_controller.ads.dispatch import LARGE_REPLY_BYTES, ConnectionState, Dispatcher
from rt_controller.ads.notifications import NotificationBudget, Notifier
from rt_controller.ads.protocol import AdsProtocol
from rt_controller.ads.symbols import PlcMemory, SymbolTable
from rt_controller.image import ProcessImage
from rt_controller.settings import AdsServerSettings, RtSettings
from shared.ads_contract import IMAGE_SIZE, INDEXGROUP_DATA, symbol
from shared.errors import ConfigError

E = AdsErrorCode
PLC = INDEXGROUP_DATA
MS = 1_000_000
HEARTBEAT = symbol("GVL_Twin.nHeartbeat")
ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture(scope="module")
def image() -> Iterator[ProcessImage]:
    img = ProcessImage.create()
    yield img
    img.close()


def make_dispatcher(image: ProcessImage, **kw: Any) -> Dispatcher:
    table = kw.pop("table", None) or SymbolTable()
    return Dispatcher(PlcMemory(table, image), Notifier(image, first_delay_ns=0), **kw)


def answer(dispatcher: Dispatcher, conn: ConnectionState, request: bytes) -> tuple[int, bytes]:
    """(AMS header error, ADS data) of the reply to one AMS packet."""
    reply = dispatcher.handle_packet(conn, request)
    assert reply is not None
    header, data = codec.decode_ams_packet(bytes(reply)[6:])
    return header.error_code, bytes(data)


def result(data: bytes) -> int:
    return int(struct.unpack_from("<I", data)[0])


# ============================================================================ D1: replies
def test_a_sum_read_asking_64_mib_answers_0x705_without_allocating_it(image: ProcessImage) -> None:
    """The issue's reproducer: one 0xF080 entry of 64 MiB and a 4 GiB read length."""
    dispatcher = make_dispatcher(image)
    conn = dispatcher.new_connection("p")
    body = read_req(PLC, 0, 64 << 20)
    request = packet(AdsCommand.READ_WRITE, rw_req(ADSIGRP_SUMUP_READ, 1, 0xFFFFFFFF, body))
    tracemalloc.start()
    try:
        error, data = answer(dispatcher, conn, request)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert error == 0 and result(data) == E.INVALID_SIZE and len(data) == 8
    assert peak < 256 << 10  # bytes: nothing near the 64 MiB asked for


def test_replies_are_bounded_by_max_reply_bytes_and_the_output_budget(
    image: ProcessImage,
) -> None:
    room = [True]
    dispatcher = make_dispatcher(image, max_reply_bytes=IMAGE_SIZE, reply_room=lambda n: room[0])
    conn = dispatcher.new_connection("p")
    error, data = answer(dispatcher, conn, packet(AdsCommand.READ, read_req(PLC, 0, IMAGE_SIZE)))
    assert (error, result(data), len(data)) == (0, 0, 8 + IMAGE_SIZE)  # the whole image fits
    small = make_dispatcher(image, max_reply_bytes=1 << 20)
    _, data = answer(small, conn, packet(AdsCommand.READ, read_req(PLC, 0, (1 << 20) + 1)))
    assert (result(data), len(data)) == (E.INVALID_SIZE, 8)
    room[0] = False  # the server's output budget is exhausted: large replies wait (0x707)
    _, data = answer(dispatcher, conn, packet(AdsCommand.READ, read_req(PLC, 0, IMAGE_SIZE)))
    assert (result(data), len(data)) == (E.NOT_READY, 8)
    _, data = answer(
        dispatcher, conn, packet(AdsCommand.READ, read_req(PLC, 0, LARGE_REPLY_BYTES + 1))
    )
    assert result(data) == E.NOT_READY
    _, data = answer(dispatcher, conn, packet(AdsCommand.READ, read_req(PLC, 0, 4096)))
    assert (result(data), len(data)) == (0, 8 + 4096)  # small replies are always answered


def test_a_sum_read_write_stops_at_the_reply_bound(image: ProcessImage) -> None:
    dispatcher = make_dispatcher(image, max_reply_bytes=1 << 20)
    conn = dispatcher.new_connection("p")
    entry = struct.pack("<IIII", PLC, 0, 600_000, 0)  # reads 600 kB each: two exceed 1 MiB
    request = packet(
        AdsCommand.READ_WRITE, rw_req(ADSIGRP_SUMUP_READWRITE, 3, 0xFFFFFFFF, entry * 3)
    )
    _, data = answer(dispatcher, conn, request)
    assert (result(data), len(data)) == (E.INVALID_SIZE, 8)
    one = packet(AdsCommand.READ_WRITE, rw_req(ADSIGRP_SUMUP_READWRITE, 1, 0xFFFFFFFF, entry))
    _, data = answer(dispatcher, conn, one)
    assert result(data) == 0 and len(data) == 8 + 8 + 600_000


# ============================================================================ target NetId
def test_a_request_for_another_net_id_answers_0x7_in_the_ams_header(image: ProcessImage) -> None:
    dispatcher = make_dispatcher(image, net_id=SERVER.raw)
    conn = dispatcher.new_connection("p")
    error, data = answer(dispatcher, conn, packet(AdsCommand.READ_STATE))
    assert (error, result(data)) == (0, 0)
    stranger = codec.encode_ams_header(
        codec.AmsHeader(
            AmsNetId.from_str("10.1.2.3.1.1"), 851, SERVER, 30000, AdsCommand.READ, 4, 12, 0, 9
        )
    ) + read_req(PLC, HEARTBEAT.offset, 4)
    error, data = answer(dispatcher, conn, stranger)
    assert (error, data) == (E.TARGET_MACHINE_NOT_FOUND, b"")


# ============================================================================ D2: output
class StuckTransport(asyncio.Transport):
    """A peer that never reads: the write buffer only grows, as asyncio's would."""

    def __init__(self, protocol: AdsProtocol, high: int) -> None:
        super().__init__()
        self.protocol = protocol
        self.high = high
        self.buffer: list[bytes] = []
        self.size = 0
        self.paused = False
        self.reading = True

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        return ("127.0.0.1", 40000) if name == "peername" else default

    def write(self, data: Any) -> None:
        self.buffer.append(bytes(data))
        self.size += len(data)
        if self.size > self.high and not self.paused:
            self.paused = True
            self.protocol.pause_writing()

    def drain(self) -> list[bytes]:
        out, self.buffer, self.size = self.buffer, [], 0
        if self.paused:
            self.paused = False
            self.protocol.resume_writing()
        return out

    def get_write_buffer_size(self) -> int:
        return self.size

    def is_closing(self) -> bool:
        return False

    def pause_reading(self) -> None:
        self.reading = False

    def resume_reading(self) -> None:
        self.reading = True

    def set_write_buffer_limits(self, high: int | None = None, low: int | None = None) -> None:
        pass


@dataclass
class Hooks:
    write_buffer_high_bytes: int = 256 << 10
    max_frame_bytes: int = 1 << 20
    max_frames_per_turn: int = 64
    net_id: AmsNetId = SERVER

    def __post_init__(self) -> None:
        import logging

        from rt_controller.ads.dispatch import RateLimitedLog

        self.rate_log = RateLimitedLog(logging.getLogger("test"))

    def admit(self, protocol: AdsProtocol, host: str) -> bool:
        return True

    def closed(self, protocol: AdsProtocol) -> None:
        pass

    def router_port(self, requested: int) -> int:
        return 40000

    def buffer_room(self, size: int) -> bool:
        return True


def invoke_ids(chunks: list[bytes]) -> list[int]:
    stream = b"".join(chunks)
    ids, pos = [], 0
    while pos < len(stream):
        length = codec.decode_ams_tcp_header(stream, pos).length
        ids.append(codec.decode_ams_header(stream, pos + 6).invoke_id)
        pos += 6 + length
    return ids


def test_a_connection_whose_output_is_full_answers_nothing_more(image: ProcessImage) -> None:
    """The issue's reproducer: 40 whole-image reads in one send, never read by the client."""
    dispatcher = make_dispatcher(image)
    hooks = Hooks()
    protocol = AdsProtocol(dispatcher, hooks)
    transport = StuckTransport(protocol, hooks.write_buffer_high_bytes)
    protocol.connection_made(transport)
    reads = b"".join(
        frame(AdsCommand.READ, read_req(PLC, 0, IMAGE_SIZE), invoke_id=i) for i in range(40)
    )
    assert len(reads) == 40 * 50
    protocol.data_received(reads)
    assert transport.size <= hooks.write_buffer_high_bytes + IMAGE_SIZE + 64
    assert not transport.reading
    answered: list[int] = []
    for _ in range(40):  # each drain lets exactly the held frames that fit through
        chunks = transport.drain()
        answered += invoke_ids(chunks)
        assert transport.size <= hooks.write_buffer_high_bytes + IMAGE_SIZE + 64
        if len(answered) == 40:
            break
    answered += invoke_ids(transport.drain())
    assert answered == list(range(40))  # all answered, in order, one image at a time
    assert transport.reading


# ============================================================================ D3: names
def test_long_names_answer_0x705_and_are_not_cached(image: ProcessImage) -> None:
    """The issue's reproducer, scaled down: distinct 1 MiB names containing ``[``."""
    table = SymbolTable(max_name_bytes=255, path_cache_entries=8)
    dispatcher = make_dispatcher(image, table=table)
    conn = dispatcher.new_connection("p")
    for i in range(4):
        name = b"GVL_Twin.aCommands[" + str(i).encode() * (1 << 20) + b"]\x00"
        request = packet(AdsCommand.READ_WRITE, rw_req(ADSIGRP_SYM_INFOBYNAMEEX, 0, 798, name))
        _, data = answer(dispatcher, conn, request)
        assert result(data) == E.INVALID_SIZE
    assert table.cached_paths == 0
    assert table.lookup(b"GVL_Twin.aCommands[1" + b"0" * 300 + b"]\x00") is None
    for i in range(20):  # misses are not cached, hits are, up to the bound (oldest out)
        assert table.lookup(f"GVL_Twin.aCommands[{i}].nCycle") is not None
        assert table.lookup(f"GVL_Twin.aCommands[{i}].nothing") is None
    assert table.cached_paths == 8
    assert table.lookup("GVL_Twin.aCommands[0].nCycle") is not None  # evicted, still resolved


# ============================================================================ D4: connections
@dataclass(eq=False)
class Peer:
    host: str
    last_active_ns: int = 0


def test_admission_per_host_limit_eviction_and_fair_share() -> None:
    admission = Admission(max_connections=4, max_per_host=2, evict_idle_ns=1000)
    a1, a2 = Peer("127.0.0.1", 100), Peer("127.0.0.1", 200)
    assert admission.admit(a1, 300) == (True, None)
    assert admission.admit(a2, 300) == (True, None)
    # Both active within evict_idle_ns: a third from the same host is refused.
    assert admission.admit(Peer("127.0.0.1", 300), 300) == (False, None)
    # Later a1 has been idle long enough: a newcomer takes its place.
    a3 = Peer("127.0.0.1", 1500)
    assert admission.admit(a3, 1500) == (True, a1)
    assert admission.host_count("127.0.0.1") == 2
    b1, b2 = Peer("127.0.0.2", 1500), Peer("127.0.0.2", 1501)
    assert admission.admit(b1, 1501) == (True, None)
    assert admission.admit(b2, 1501) == (True, None)
    assert len(admission) == 4
    # Total limit, nobody idle: a host with none takes one from a host holding more.
    c1 = Peer("127.0.0.3", 1600)
    admitted, victim = admission.admit(c1, 1600)
    assert admitted and victim is not None and victim.host in ("127.0.0.1", "127.0.0.2")
    assert admission.admit(Peer("127.0.0.3", 1600), 1600) == (False, None)  # no larger share
    # Much later everybody is idle: the least recently active one gives way.
    late = Peer("127.0.0.4", 9000)
    assert admission.admit(late, 9000)[1] in (a2, a3, b1, b2)
    idle = admission.idle(9100, 5000)  # idle for longer than 5000 ns at 9100
    assert len(idle) == 3 and late not in idle and len(admission.idle(20_000, 5000)) == 4


def test_exposure_policy() -> None:
    assert Admission(1, 1, 0).permitted("127.0.0.5")
    assert not Admission(1, 1, 0).permitted("10.0.0.5")
    assert Admission(1, 1, 0, allow_any_host=True).permitted("10.0.0.5")
    assert not Admission(1, 1, 0, allowed_hosts=("10.0.0.6",)).permitted("127.0.0.1")
    check_exposure("127.0.0.1", (), False)
    with pytest.raises(ConfigError, match="allowed_hosts"):
        check_exposure("0.0.0.0", (), False)
    with pytest.raises(ValidationError, match="allow_any_host"):
        AdsServerSettings(bind_host="0.0.0.0")
    assert AdsServerSettings(bind_host="0.0.0.0", allow_any_host=True).open_to_any_host
    assert not AdsServerSettings(bind_host="0.0.0.0", allowed_hosts=("10.0.0.6",)).open_to_any_host
    files = {
        "machine_file": ROOT / "machines/well_damped_ac_head.toml",
        "plant_file": ROOT / "plants/mismatch.toml",
    }
    with pytest.raises(ValidationError, match="allow_any_host"):
        RtSettings(bind_host="0.0.0.0", **files)  # type: ignore[arg-type]
    assert RtSettings(bind_host="0.0.0.0", allow_any_host=True, **files).allow_any_host  # type: ignore[arg-type]


async def read_state(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> int:
    """The ADS result of one ReadState on the connection."""
    _, data = await request(reader, writer, frame(AdsCommand.READ_STATE))
    return result(data)


def test_idle_connections_never_lock_a_new_client_out(image: ProcessImage) -> None:
    """The issue's reproducer: 16 idle connections, then a 17th client from the same host:
    refused while the others are fresh, served once one has been idle ``evict_idle_s``; a
    client from another host is served at once."""
    config = AdsServerSettings(tcp_port=free_port(), max_connections_per_host=16, evict_idle_s=0.3)

    async def main() -> None:
        async with running(config, image):
            opened = time.monotonic()
            idle = [await asyncio.open_connection("127.0.0.1", config.tcp_port) for _ in range(16)]
            other = await asyncio.open_connection(
                "127.0.0.1", config.tcp_port, local_addr=("127.0.0.2", 0)
            )
            assert await read_state(*other) == 0
            served_after = None
            for _ in range(100):  # bounded: one try per 50 ms, 5 s in all
                reader, writer = await asyncio.open_connection("127.0.0.1", config.tcp_port)
                try:
                    if await read_state(reader, writer) == 0:
                        served_after = time.monotonic() - opened
                        break
                except (OSError, asyncio.IncompleteReadError):
                    pass
                writer.close()
                await asyncio.sleep(0.05)
            assert served_after is not None and served_after >= 0.3
            assert await closed_by_server(idle[0][0])  # the least recently active one gave way
            for _, w in [*idle, other, (reader, writer)]:
                w.close()

    asyncio.run(main())


def test_idle_timeout_closes_silent_connections(image: ProcessImage) -> None:
    config = AdsServerSettings(tcp_port=free_port(), idle_timeout_s=0.2)

    async def main() -> None:
        async with running(config, image):
            reader, writer = await asyncio.open_connection("127.0.0.1", config.tcp_port)
            assert await read_state(reader, writer) == 0
            assert await closed_by_server(reader)  # polled: closed once idle beyond 0.2 s
            writer.close()

    asyncio.run(main())


# ============================================================================ D5: notifications
class Counting:
    def __init__(self) -> None:
        self.calls = 0

    def __call__(self) -> bytes:
        self.calls += 1
        return bytes(8)


def test_notification_sizes_are_bounded(image: ProcessImage) -> None:
    budget = NotificationBudget(max_sample_bytes=1024, max_total_bytes=2048)
    dispatcher = Dispatcher(
        PlcMemory(SymbolTable(), image), Notifier(image, first_delay_ns=0, budget=budget)
    )
    conn = dispatcher.new_connection("p")

    def add(length: int) -> int:
        request = packet(
            AdsCommand.ADD_DEVICE_NOTIFICATION,
            notification_req(PLC, 0, length, ADSTRANS_SERVERCYCLE),
        )
        return result(answer(dispatcher, conn, request)[1])

    assert add(IMAGE_SIZE) == E.INVALID_SIZE  # the whole-image notification
    assert add(1025) == E.INVALID_SIZE
    assert [add(1024), add(1024)] == [0, 0]
    assert add(1) == E.NO_MORE_HANDLES  # 2048 bytes in use
    assert conn.notifications.total_bytes == 2048


def test_notification_traffic_is_budgeted_and_full_output_costs_no_sampling(
    image: ProcessImage,
) -> None:
    now = [10_000 * MS]
    budget = NotificationBudget(
        max_sample_bytes=1024, max_total_bytes=8192, bytes_per_s=10_240, checks_per_s=1_000_000
    )
    notifier = Notifier(
        image, min_cycle_ns=MS, first_delay_ns=0, clock=lambda: now[0], budget=budget
    )
    frames: list[bytes] = []
    client = notifier.client(10, lambda f: frames.append(f) is None)
    for _ in range(8):  # 8 x 1 kB every 1 ms would be 8 MB/s
        client.add((SERVER.raw, 30000, SERVER.raw, 851), 0, 1024, ADSTRANS_SERVERCYCLE, 0)
    for _ in range(2000):  # 2 s of simulated time
        notifier.poll(now[0])
        now[0] += MS
    sent = notifier.samples_sent * 1024
    # Unbounded this would be 16 MB; the bucket starts with one second's worth, refills for
    # 2 s, and the last batch may overdraw it by one poll's samples (8 kB).
    assert 2 * 10_240 <= sent <= 10_240 + 2 * 10_240 + 8192
    assert client.held > 0
    # Output full: due samples are counted as dropped without being read or encoded.
    source = Counting()
    paused = notifier.client(10, lambda f: True)
    paused.add((SERVER.raw, 30000, SERVER.raw, 851), 0, 8, ADSTRANS_SERVERCYCLE, 0, source=source)
    paused.pause()
    for _ in range(50):
        notifier.poll(now[0])
        now[0] += MS
    assert source.calls == 0 and paused.dropped >= 40
    paused.resume()
    notifier.poll(now[0])
    assert source.calls == 1


# ============================================================================ CPU per turn
def test_one_turn_answers_at_most_max_frames_per_turn(image: ProcessImage) -> None:
    """A read full of tiny requests is answered over several event-loop turns, in order."""
    dispatcher = make_dispatcher(image)

    async def main() -> None:
        hooks = Hooks(max_frames_per_turn=64)
        protocol = AdsProtocol(dispatcher, hooks)
        transport = StuckTransport(protocol, high=1 << 30)
        protocol.connection_made(transport)
        protocol.data_received(
            b"".join(frame(AdsCommand.READ_STATE, invoke_id=i) for i in range(200))
        )
        assert invoke_ids(transport.buffer) == list(range(64)) and not transport.reading
        for _ in range(10):  # bounded: four turns are needed
            await asyncio.sleep(0)
        assert invoke_ids(transport.buffer) == list(range(200)) and transport.reading

    asyncio.run(main())
