"""Dispatcher tests with real encoded frames: every service, every error code, and fuzzing."""

from __future__ import annotations

import struct
from collections.abc import Iterator

import pytest
from ads_server_helpers import (
    CLIENT,
    notification_req,
    packet,
    read_req,
    rw_req,
    write_req,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rt_controller.ads import codec
from rt_controller.ads.codec import AmsHeader, AmsNetId
from rt_controller.ads.constants import (
    ADSIGRP_DEVICE_DATA,
    ADSIGRP_SUMUP_READ,
    ADSIGRP_SUMUP_READWRITE,
    ADSIGRP_SUMUP_WRITE,
    ADSIGRP_SYM_DT_INFOBYNAMEEX,
    ADSIGRP_SYM_DT_UPLOAD,
    ADSIGRP_SYM_HNDBYNAME,
    ADSIGRP_SYM_INFOBYNAMEEX,
    ADSIGRP_SYM_RELEASEHND,
    ADSIGRP_SYM_UPLOAD,
    ADSIGRP_SYM_UPLOADINFO,
    ADSIGRP_SYM_UPLOADINFO2,
    ADSIGRP_SYM_VALBYHND,
    ADSIGRP_SYM_VALBYNAME,
    ADSIGRP_SYM_VERSION,
    ADSTRANS_CLIENTCYCLE,
    ADSTRANS_SERVERCYCLE,
    ADSTRANS_SERVERONCHA,
    PORT_SYSTEMSERVICE,
    PORT_TC3PLC1,
    STATE_FLAGS_RESPONSE,
    AdsCommand,
    AdsErrorCode,
    AdsState,
)
from rt_controller.ads.dispatch import (
    DEVICE_NAME,
    INDEX_GROUP_SYSTEM_STATE_EX,
    ConnectionState,
    Dispatcher,
)
from rt_controller.ads.notifications import Notifier
from rt_controller.ads.symbols import NATURAL_SIZE, PlcMemory, SymbolTable
from rt_controller.image import SERVER_HEARTBEAT_OFFSET, ProcessImage
from shared.ads_contract import IMAGE_SIZE, INDEXGROUP_DATA, symbol

FUZZ = settings(
    max_examples=400,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
E = AdsErrorCode
PLC = INDEXGROUP_DATA
HEARTBEAT = symbol("GVL_Twin.nHeartbeat")
CMD_READ_INDEX = symbol("GVL_Twin.nCmdReadIndex")
COMMANDS = symbol("GVL_Twin.aCommands")
STATUS = symbol("GVL_Twin.stStatus")


class Clock:
    def __init__(self) -> None:
        self.now = 1_000_000_000

    def __call__(self) -> int:
        return self.now


@pytest.fixture(scope="module")
def image() -> Iterator[ProcessImage]:
    img = ProcessImage.create()
    yield img
    img.close()


@pytest.fixture
def dispatcher(image: ProcessImage) -> Dispatcher:
    image.buf[:] = bytes(len(image.buf))
    clock = Clock()
    notifier = Notifier(image, clock=clock, first_delay_ns=0)
    return Dispatcher(
        PlcMemory(SymbolTable(), image),
        notifier,
        max_handles_per_client=4,
        max_notifications_per_client=3,
        clock_ns=clock,
    )


@pytest.fixture
def conn(dispatcher: Dispatcher) -> ConnectionState:
    return dispatcher.new_connection("127.0.0.1:5000")


def ask(
    dispatcher: Dispatcher, conn: ConnectionState, command: int, data: bytes = b"", **kw: int
) -> tuple[AmsHeader, bytes]:
    """Send one request; decode the reply frame and check its framing and addressing."""
    request = packet(command, data, **kw)  # type: ignore[arg-type]
    reply = dispatcher.handle_packet(conn, request)
    assert reply is not None
    reply = bytes(reply)
    tcp = codec.decode_ams_tcp_header(reply)
    assert (tcp.command, tcp.length) == (0, len(reply) - 6)
    header, payload = codec.decode_ams_packet(reply[6:])
    sent = codec.decode_ams_header(request)
    assert header.state_flags == STATE_FLAGS_RESPONSE
    assert header.command_id == command
    assert header.invoke_id == sent.invoke_id
    assert (header.target_net_id, header.target_port) == (sent.source_net_id, sent.source_port)
    assert (header.source_net_id, header.source_port) == (sent.target_net_id, sent.target_port)
    return header, bytes(payload)


def result(payload: bytes) -> int:
    return int(struct.unpack_from("<I", payload)[0])


def read(
    dispatcher: Dispatcher, conn: ConnectionState, group: int, offset: int, length: int, **kw: int
) -> tuple[int, bytes]:
    _, payload = ask(dispatcher, conn, AdsCommand.READ, read_req(group, offset, length), **kw)
    code, n = struct.unpack_from("<II", payload)
    assert len(payload) == 8 + n
    assert n <= length
    if code:
        assert n == 0
    return code, payload[8:]


def write(
    dispatcher: Dispatcher, conn: ConnectionState, group: int, offset: int, data: bytes
) -> int:
    _, payload = ask(dispatcher, conn, AdsCommand.WRITE, write_req(group, offset, data))
    assert len(payload) == 4
    return result(payload)


def rw(
    dispatcher: Dispatcher,
    conn: ConnectionState,
    group: int,
    offset: int,
    read_length: int,
    data: bytes,
) -> tuple[int, bytes]:
    _, payload = ask(
        dispatcher, conn, AdsCommand.READ_WRITE, rw_req(group, offset, read_length, data)
    )
    code, n = struct.unpack_from("<II", payload)
    assert len(payload) == 8 + n
    assert read_length == NATURAL_SIZE or n <= read_length
    return code, payload[8:]


def handle(dispatcher: Dispatcher, conn: ConnectionState, name: str) -> int:
    code, data = rw(dispatcher, conn, ADSIGRP_SYM_HNDBYNAME, 0, 4, name.encode() + b"\x00")
    assert code == 0
    return int(struct.unpack("<I", data)[0])


# =============================================================================================
# Device services
# =============================================================================================


def test_read_device_info_and_state(dispatcher: Dispatcher, conn: ConnectionState) -> None:
    _, payload = ask(dispatcher, conn, AdsCommand.READ_DEVICE_INFO)
    code, *_version, name = struct.unpack("<IBBH16s", payload)
    assert code == 0 and name.rstrip(b"\x00").decode() == DEVICE_NAME
    _, payload = ask(dispatcher, conn, AdsCommand.READ_STATE)
    assert struct.unpack("<IHH", payload) == (0, AdsState.RUN, 0)


def test_write_control_sets_the_reported_state(
    dispatcher: Dispatcher, conn: ConnectionState
) -> None:
    def control(state: int, device_state: int = 0) -> int:
        data = struct.pack("<HHI", state, device_state, 0)
        return result(ask(dispatcher, conn, AdsCommand.WRITE_CONTROL, data)[1])

    assert control(AdsState.STOP, 3) == 0
    assert ask(dispatcher, conn, AdsCommand.READ_STATE)[1] == struct.pack("<IHH", 0, 6, 3)
    assert read(dispatcher, conn, ADSIGRP_DEVICE_DATA, 0, 4) == (0, struct.pack("<HH", 6, 3))
    assert control(AdsState.RUN) == 0
    assert ask(dispatcher, conn, AdsCommand.READ_STATE)[1] == struct.pack("<IHH", 0, 5, 0)
    assert control(AdsState.RESET) == 0  # a reset leaves the runtime stopped
    assert dispatcher.ads_state == AdsState.STOP
    assert control(AdsState.CONFIG) == E.INVALID_PARAMETER
    assert dispatcher.ads_state == AdsState.STOP


def test_device_data_group(dispatcher: Dispatcher, conn: ConnectionState) -> None:
    assert read(dispatcher, conn, ADSIGRP_DEVICE_DATA, 0, 4) == (0, struct.pack("<HH", 5, 0))
    assert read(dispatcher, conn, ADSIGRP_DEVICE_DATA, 2, 2) == (0, b"\x00\x00")
    assert read(dispatcher, conn, ADSIGRP_DEVICE_DATA, 4, 1)[0] == E.INVALID_INDEX_OFFSET
    assert read(dispatcher, conn, ADSIGRP_DEVICE_DATA, 0, 5)[0] == E.INVALID_SIZE
    assert write(dispatcher, conn, ADSIGRP_DEVICE_DATA, 0, b"\x05\x00") == E.SERVICE_NOT_SUPPORTED


def test_system_service_port(dispatcher: Dispatcher, conn: ConnectionState) -> None:
    port = {"target_port": PORT_SYSTEMSERVICE}
    _, payload = ask(dispatcher, conn, AdsCommand.READ_STATE, **port)
    assert struct.unpack("<IHH", payload) == (0, AdsState.RUN, 0)
    code, data = read(dispatcher, conn, INDEX_GROUP_SYSTEM_STATE_EX, 0, 16, **port)
    assert code == 0 and len(data) == 16 and struct.unpack_from("<H", data)[0] == AdsState.RUN
    assert read(dispatcher, conn, INDEX_GROUP_SYSTEM_STATE_EX, 0, 4, **port)[1] == data[:4]
    assert read(dispatcher, conn, 0x4040, 0, 4, **port)[0] == E.INVALID_INDEX_GROUP
    assert read(dispatcher, conn, INDEX_GROUP_SYSTEM_STATE_EX, 1, 4, **port)[0] == (
        E.INVALID_INDEX_OFFSET
    )
    _, payload = ask(dispatcher, conn, AdsCommand.WRITE, write_req(0xF0, 0, b"x"), **port)
    assert result(payload) == E.SERVICE_NOT_SUPPORTED
    _, payload = ask(dispatcher, conn, AdsCommand.READ_DEVICE_INFO, **port)
    assert result(payload) == 0


def test_unknown_port_answers_0x6_in_the_ams_header(
    dispatcher: Dispatcher, conn: ConnectionState
) -> None:
    header, payload = ask(dispatcher, conn, AdsCommand.READ_STATE, target_port=852)
    assert header.error_code == E.TARGET_PORT_NOT_FOUND and payload == b""


def test_unknown_command_answers_0x8(dispatcher: Dispatcher, conn: ConnectionState) -> None:
    for command in (0, 10, 0xFFFF):
        header, payload = ask(dispatcher, conn, command)
        assert header.error_code == E.UNKNOWN_COMMAND_ID and payload == b""


def test_wrong_data_length_answers_0xe(dispatcher: Dispatcher, conn: ConnectionState) -> None:
    request = packet(AdsCommand.READ, read_req(PLC, 0, 4), data_length=99)
    reply = dispatcher.handle_packet(conn, request)
    assert reply is not None
    header, payload = codec.decode_ams_packet(bytes(reply)[6:])
    assert header.error_code == E.INVALID_AMS_LENGTH and bytes(payload) == b""


def test_malformed_payloads_answer_0x705(dispatcher: Dispatcher, conn: ConnectionState) -> None:
    for command, data in (
        (AdsCommand.READ, b"\x00" * 11),
        (AdsCommand.WRITE, struct.pack("<III", PLC, 0, 9) + b"x"),
        (AdsCommand.READ_WRITE, struct.pack("<IIII", PLC, 0, 4, 3)),
        (AdsCommand.READ_STATE, b"x"),
        (AdsCommand.READ_DEVICE_INFO, b"x"),
        (AdsCommand.WRITE_CONTROL, b"\x05"),
        (AdsCommand.ADD_DEVICE_NOTIFICATION, b"\x00" * 10),
        (AdsCommand.DELETE_DEVICE_NOTIFICATION, b"\x00" * 3),
    ):
        header, payload = ask(dispatcher, conn, command, data)
        assert header.error_code == 0
        assert result(payload) == E.INVALID_SIZE, command
        assert codec.encode_error_response(command, E.INVALID_SIZE) == payload


def test_nothing_answers_responses_notifications_and_runts(
    dispatcher: Dispatcher, conn: ConnectionState
) -> None:
    as_response = packet(AdsCommand.READ, read_req(PLC, 0, 4), state_flags=STATE_FLAGS_RESPONSE)
    assert dispatcher.handle_packet(conn, as_response) is None
    assert dispatcher.handle_packet(conn, b"\x00" * 31) is None
    broken = packet(AdsCommand.DEVICE_NOTIFICATION, b"", data_length=5)
    assert dispatcher.handle_packet(conn, broken) is None


def test_device_notification_from_a_client_is_ignored(
    dispatcher: Dispatcher, conn: ConnectionState
) -> None:
    notification = codec.encode_device_notification([(1, [(1, b"abcd")])])
    assert dispatcher.handle_packet(conn, packet(AdsCommand.DEVICE_NOTIFICATION, notification)) is (
        None
    )


def test_source_net_id_allow_list(image: ProcessImage) -> None:
    allowed = AmsNetId.from_str("10.1.2.3.1.1")
    dispatcher = Dispatcher(
        PlcMemory(SymbolTable(), image), Notifier(image), allowed_net_ids=[allowed.raw]
    )
    conn = dispatcher.new_connection("peer")
    header, payload = ask(dispatcher, conn, AdsCommand.READ, read_req(PLC, 0, 4))
    assert header.error_code == E.TARGET_PORT_NOT_FOUND and payload == b""
    header, payload = ask(dispatcher, conn, AdsCommand.READ_STATE)
    assert header.error_code == E.TARGET_PORT_NOT_FOUND
    code, data = read(dispatcher, conn, PLC, 0, 4, source=allowed)  # type: ignore[arg-type]
    assert (code, data) == (0, bytes(4))


def test_every_request_stamps_the_server_heartbeat(
    dispatcher: Dispatcher, conn: ConnectionState, image: ProcessImage
) -> None:
    image.set_u64(SERVER_HEARTBEAT_OFFSET, 0)
    ask(dispatcher, conn, AdsCommand.READ_STATE)
    assert image.get_u64(SERVER_HEARTBEAT_OFFSET) == 1_000_000_000


def test_handler_exception_answers_0x700_and_is_logged_once(
    dispatcher: Dispatcher,
    conn: ConnectionState,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    def boom(*args: object) -> tuple[int, bytes]:
        raise RuntimeError("bug")

    monkeypatch.setattr(PlcMemory, "read", boom)
    monkeypatch.setattr(PlcMemory, "read_write", boom)
    for _ in range(5):
        assert read(dispatcher, conn, PLC, 0, 4)[0] == E.DEVICE_ERROR
    assert rw(dispatcher, conn, 0x1234, 0, 4, b"")[0] == E.DEVICE_ERROR
    monkeypatch.setitem(dispatcher._plc, AdsCommand.WRITE_CONTROL, boom)
    control = struct.pack("<HHI", AdsState.RUN, 0, 0)
    _, payload = ask(dispatcher, conn, AdsCommand.WRITE_CONTROL, control)
    assert payload == struct.pack("<I", E.DEVICE_ERROR)
    bug_lines = [r for r in caplog.records if "answered 0x700" in r.getMessage()]
    assert len(bug_lines) == 3  # one per command id, not one per request


# =============================================================================================
# PLC memory, handles, names
# =============================================================================================


def test_plc_memory_read_write_and_bounds(dispatcher: Dispatcher, conn: ConnectionState) -> None:
    assert write(dispatcher, conn, PLC, HEARTBEAT.offset, struct.pack("<I", 42)) == 0
    assert read(dispatcher, conn, PLC, HEARTBEAT.offset, 4) == (0, struct.pack("<I", 42))
    assert read(dispatcher, conn, PLC, IMAGE_SIZE - 4, 4)[0] == 0
    assert read(dispatcher, conn, PLC, IMAGE_SIZE, 1)[0] == E.INVALID_INDEX_OFFSET
    assert read(dispatcher, conn, PLC, IMAGE_SIZE - 4, 5)[0] == E.INVALID_SIZE
    assert write(dispatcher, conn, PLC, IMAGE_SIZE, b"x") == E.INVALID_INDEX_OFFSET
    assert write(dispatcher, conn, PLC, IMAGE_SIZE - 1, b"xy") == E.INVALID_SIZE
    assert read(dispatcher, conn, PLC, 0, 0) == (0, b"")


def test_writes_to_controller_owned_symbols_are_refused(
    dispatcher: Dispatcher, conn: ConnectionState, image: ProcessImage
) -> None:
    denied = E.INVALID_ACCESS
    assert write(dispatcher, conn, PLC, CMD_READ_INDEX.offset, bytes(8)) == denied
    assert write(dispatcher, conn, PLC, STATUS.offset + 10, b"x") == denied
    # A write straddling a client symbol and a controller one is refused as a whole.
    assert write(dispatcher, conn, PLC, CMD_READ_INDEX.offset - 4, bytes(8)) == denied
    assert image.image[CMD_READ_INDEX.offset - 4 : CMD_READ_INDEX.offset] == bytes(4)
    h = handle(dispatcher, conn, "GVL_Twin.stStatus.nCycle")
    assert write(dispatcher, conn, ADSIGRP_SYM_VALBYHND, h, bytes(8)) == denied
    assert read(dispatcher, conn, ADSIGRP_SYM_VALBYHND, h, 8) == (0, bytes(8))


def test_handles_create_use_release(dispatcher: Dispatcher, conn: ConnectionState) -> None:
    h = handle(dispatcher, conn, "gvl_twin.STPARAMS.fKce")  # names are case-insensitive
    value = struct.pack("<d", 0.25)
    assert write(dispatcher, conn, ADSIGRP_SYM_VALBYHND, h, value) == 0
    assert read(dispatcher, conn, ADSIGRP_SYM_VALBYHND, h, 8) == (0, value)
    assert read(dispatcher, conn, ADSIGRP_SYM_VALBYHND, h, 4) == (0, value[:4])
    assert read(dispatcher, conn, ADSIGRP_SYM_VALBYHND, h, 9)[0] == E.INVALID_SIZE
    assert write(dispatcher, conn, ADSIGRP_SYM_VALBYHND, h, bytes(9)) == E.INVALID_SIZE
    release = struct.pack("<I", h)
    assert write(dispatcher, conn, ADSIGRP_SYM_RELEASEHND, 0, release) == 0
    assert write(dispatcher, conn, ADSIGRP_SYM_RELEASEHND, 0, release) == E.SYMBOL_NOT_FOUND
    assert write(dispatcher, conn, ADSIGRP_SYM_RELEASEHND, 0, b"\x01\x00") == E.INVALID_SIZE
    assert read(dispatcher, conn, ADSIGRP_SYM_VALBYHND, h, 8)[0] == E.SYMBOL_NOT_FOUND
    assert write(dispatcher, conn, ADSIGRP_SYM_VALBYHND, h, value) == E.SYMBOL_NOT_FOUND


def test_handle_errors_and_limit(dispatcher: Dispatcher, conn: ConnectionState) -> None:
    name = b"GVL_Twin.nHeartbeat\x00"
    assert rw(dispatcher, conn, ADSIGRP_SYM_HNDBYNAME, 0, 4, b"GVL_Twin.nope\x00")[0] == (
        E.SYMBOL_NOT_FOUND
    )
    assert rw(dispatcher, conn, ADSIGRP_SYM_HNDBYNAME, 0, 3, name)[0] == E.INVALID_SIZE
    for _ in range(4):  # the fixture's limit
        assert rw(dispatcher, conn, ADSIGRP_SYM_HNDBYNAME, 0, 4, name)[0] == 0
    assert rw(dispatcher, conn, ADSIGRP_SYM_HNDBYNAME, 0, 4, name)[0] == E.NO_MORE_HANDLES
    other = dispatcher.new_connection("other")  # the limit is per connection
    assert rw(dispatcher, other, ADSIGRP_SYM_HNDBYNAME, 0, 4, name)[0] == 0


def test_extended_handle_reply_for_ads_client(
    dispatcher: Dispatcher, conn: ConnectionState
) -> None:
    code, data = rw(
        dispatcher, conn, ADSIGRP_SYM_HNDBYNAME, 0, NATURAL_SIZE, b"GVL_Twin.stStatus.fAxisAct\0"
    )
    assert code == 0
    h, size, decoration, n = struct.unpack_from("<IIIH", data)
    assert size == 40 and decoration == 0
    assert data[14:] == b"ARRAY [0..4] OF LREAL\x00" and n == len("ARRAY [0..4] OF LREAL")
    assert read(dispatcher, conn, ADSIGRP_SYM_VALBYHND, h, 40) == (0, bytes(40))
    # Any rlen with room gets the extended reply (ads-client's sum read-write asks 0xFFFF).
    code, data = rw(dispatcher, conn, ADSIGRP_SYM_HNDBYNAME, 0, 0xFFFF, b"GVL_Twin.nHeartbeat\0")
    assert code == 0 and data[4:] == struct.pack("<IIH", 4, 0, 5) + b"UDINT\0"
    code, data = rw(dispatcher, conn, ADSIGRP_SYM_HNDBYNAME, 0, 19, b"GVL_Twin.nHeartbeat\0")
    assert code == 0 and len(data) == 4


def test_value_by_name(dispatcher: Dispatcher, conn: ConnectionState) -> None:
    write(dispatcher, conn, PLC, HEARTBEAT.offset, struct.pack("<I", 9))
    name = b"GVL_Twin.nHeartbeat\x00"
    assert rw(dispatcher, conn, ADSIGRP_SYM_VALBYNAME, 0, NATURAL_SIZE, name) == (
        0,
        struct.pack("<I", 9),
    )
    assert rw(dispatcher, conn, ADSIGRP_SYM_VALBYNAME, 0, 8, name) == (0, struct.pack("<I", 9))
    assert rw(dispatcher, conn, ADSIGRP_SYM_VALBYNAME, 0, 3, name)[0] == E.INVALID_SIZE
    assert rw(dispatcher, conn, ADSIGRP_SYM_VALBYNAME, 0, 4, b"x\x00")[0] == E.SYMBOL_NOT_FOUND
    assert write(dispatcher, conn, ADSIGRP_SYM_VALBYNAME, 0, name) == E.SERVICE_NOT_SUPPORTED


def test_symbol_info_by_name(dispatcher: Dispatcher, conn: ConnectionState) -> None:
    code, data = rw(dispatcher, conn, ADSIGRP_SYM_INFOBYNAMEEX, 0, 798, b"GVL_Twin.aCommands\0")
    assert code == 0
    entry, end = codec.decode_symbol_entry(data)
    assert end == len(data)  # exactly entryLength (pyads checks)
    assert (entry.index_group, entry.index_offset, entry.size) == (
        PLC,
        COMMANDS.offset,
        COMMANDS.size,
    )
    assert entry.type_name == "ARRAY [0..4095] OF ST_TwinCommand"
    assert rw(dispatcher, conn, ADSIGRP_SYM_INFOBYNAMEEX, 0, 20, b"GVL_Twin.aCommands\0")[0] == (
        E.INVALID_SIZE
    )
    assert rw(dispatcher, conn, ADSIGRP_SYM_INFOBYNAMEEX, 0, 798, b"nope\0")[0] == (
        E.SYMBOL_NOT_FOUND
    )
    assert read(dispatcher, conn, ADSIGRP_SYM_INFOBYNAMEEX, 0, 798)[0] == E.SERVICE_NOT_SUPPORTED


def test_uploads(dispatcher: Dispatcher, conn: ConnectionState) -> None:
    table = dispatcher.memory.table
    for rlen, size in ((1024, 64), (64, 64), (63, 24), (24, 24), (23, 8), (8, 8)):
        code, info = read(dispatcher, conn, ADSIGRP_SYM_UPLOADINFO2, 0, rlen)
        assert code == 0 and len(info) == size
    assert read(dispatcher, conn, ADSIGRP_SYM_UPLOADINFO2, 0, 7)[0] == E.INVALID_SIZE
    code, info = read(dispatcher, conn, ADSIGRP_SYM_UPLOADINFO2, 0, 64)
    n_sym, sym_bytes, n_dt, dt_bytes = struct.unpack_from("<IIII", info)
    assert (n_sym, sym_bytes) == (table.symbol_count, len(table.symbol_upload))
    assert (n_dt, dt_bytes) == (table.data_type_count, len(table.data_type_upload))
    assert read(dispatcher, conn, ADSIGRP_SYM_UPLOADINFO, 0, 8) == (0, info[:8])
    assert read(dispatcher, conn, ADSIGRP_SYM_UPLOADINFO, 0, 4)[0] == E.INVALID_SIZE
    code, symbols = read(dispatcher, conn, ADSIGRP_SYM_UPLOAD, 0, sym_bytes)
    assert code == 0 and len(codec.decode_symbol_upload(symbols)) == n_sym
    assert read(dispatcher, conn, ADSIGRP_SYM_UPLOAD, 0, sym_bytes - 1)[0] == E.INVALID_SIZE
    code, types = read(dispatcher, conn, ADSIGRP_SYM_DT_UPLOAD, 0, dt_bytes + 100)
    assert code == 0 and len(codec.decode_data_type_upload(types)) == n_dt
    assert write(dispatcher, conn, ADSIGRP_SYM_UPLOAD, 0, b"x") == E.SERVICE_NOT_SUPPORTED
    assert read(dispatcher, conn, ADSIGRP_SYM_VERSION, 0, 1) == (0, b"\x01")
    assert read(dispatcher, conn, ADSIGRP_SYM_VERSION, 0, 0)[0] == E.INVALID_SIZE


def test_data_type_info_by_name(dispatcher: Dispatcher, conn: ConnectionState) -> None:
    code, data = rw(
        dispatcher, conn, ADSIGRP_SYM_DT_INFOBYNAMEEX, 0, NATURAL_SIZE, b"st_twincontrol\0"
    )
    assert code == 0
    entry, _ = codec.decode_data_type_entry(data)
    assert [s.name for s in entry.sub_items] == ["nCommand", "nSequence"]
    assert rw(dispatcher, conn, ADSIGRP_SYM_DT_INFOBYNAMEEX, 0, 16, b"ST_TwinControl\0")[0] == (
        E.INVALID_SIZE
    )
    # Elementary types: 0x710, ads-client falls back to its built-ins.
    assert rw(dispatcher, conn, ADSIGRP_SYM_DT_INFOBYNAMEEX, 0, NATURAL_SIZE, b"LREAL\0")[0] == (
        E.SYMBOL_NOT_FOUND
    )


def test_unknown_index_groups(dispatcher: Dispatcher, conn: ConnectionState) -> None:
    assert read(dispatcher, conn, 0x1234, 0, 4)[0] == E.INVALID_INDEX_GROUP
    assert write(dispatcher, conn, 0x1234, 0, b"x") == E.INVALID_INDEX_GROUP
    assert rw(dispatcher, conn, 0x1234, 0, 4, b"x")[0] == E.INVALID_INDEX_GROUP
    assert read(dispatcher, conn, ADSIGRP_SYM_HNDBYNAME, 0, 4)[0] == E.SERVICE_NOT_SUPPORTED
    assert read(dispatcher, conn, ADSIGRP_SUMUP_READ, 1, 4)[0] == E.SERVICE_NOT_SUPPORTED
    assert write(dispatcher, conn, ADSIGRP_SUMUP_WRITE, 1, b"x") == E.SERVICE_NOT_SUPPORTED


def test_read_write_on_memory_writes_then_reads(
    dispatcher: Dispatcher, conn: ConnectionState
) -> None:
    value = struct.pack("<I", 77)
    assert rw(dispatcher, conn, PLC, HEARTBEAT.offset, 4, value) == (0, value)
    assert rw(dispatcher, conn, PLC, CMD_READ_INDEX.offset, 8, bytes(8))[0] == E.INVALID_ACCESS
    assert rw(dispatcher, conn, PLC, HEARTBEAT.offset, 0, b"") == (0, b"")


# =============================================================================================
# Sum commands
# =============================================================================================


def test_sum_read_results_per_entry_at_requested_sizes(
    dispatcher: Dispatcher, conn: ConnectionState
) -> None:
    write(dispatcher, conn, PLC, HEARTBEAT.offset, struct.pack("<I", 5))
    items = [(PLC, HEARTBEAT.offset, 4), (0x1234, 0, 8), (PLC, IMAGE_SIZE, 2), (PLC, 0, 8)]
    body = b"".join(struct.pack("<III", *i) for i in items)
    total = 4 * 4 + 4 + 8 + 2 + 8
    code, data = rw(dispatcher, conn, ADSIGRP_SUMUP_READ, 4, total, body)
    assert code == 0 and len(data) == total
    assert struct.unpack_from("<4I", data) == (0, E.INVALID_INDEX_GROUP, E.INVALID_INDEX_OFFSET, 0)
    assert data[16:20] == struct.pack("<I", 5) and data[20:30] == bytes(10)
    assert rw(dispatcher, conn, ADSIGRP_SUMUP_READ, 4, total - 1, body)[0] == E.INVALID_SIZE
    assert rw(dispatcher, conn, ADSIGRP_SUMUP_READ, 3, total, body)[0] == E.INVALID_SIZE


def test_sum_write_in_order_with_results(
    dispatcher: Dispatcher, conn: ConnectionState, image: ProcessImage
) -> None:
    items = [
        (PLC, HEARTBEAT.offset, struct.pack("<I", 1)),
        (PLC, CMD_READ_INDEX.offset, bytes(8)),
        (PLC, HEARTBEAT.offset, struct.pack("<I", 2)),
    ]
    body = b"".join(struct.pack("<III", g, o, len(d)) for g, o, d in items)
    body += b"".join(d for _, _, d in items)
    code, data = rw(dispatcher, conn, ADSIGRP_SUMUP_WRITE, 3, 12, body)
    assert code == 0 and struct.unpack("<3I", data) == (0, E.INVALID_ACCESS, 0)
    assert bytes(image.image[HEARTBEAT.offset : HEARTBEAT.offset + 4]) == struct.pack("<I", 2)
    assert rw(dispatcher, conn, ADSIGRP_SUMUP_WRITE, 3, 8, body)[0] == E.INVALID_SIZE


def test_sum_read_write_creates_handles_like_ads_client(
    dispatcher: Dispatcher, conn: ConnectionState
) -> None:
    names = [b"GVL_Twin.nHeartbeat\0", b"nope\0", b"GVL_Twin.nCmdWriteIndex\0"]
    body = b"".join(struct.pack("<IIII", ADSIGRP_SYM_HNDBYNAME, 0, 4, len(n)) for n in names)
    body += b"".join(names)
    code, data = rw(dispatcher, conn, ADSIGRP_SUMUP_READWRITE, 3, 8 * 3 + 12, body)
    assert code == 0
    heads = struct.unpack_from("<6I", data)
    assert heads == (0, 4, E.SYMBOL_NOT_FOUND, 0, 0, 4)
    h1, h2 = struct.unpack_from("<II", data, 24)
    assert len(data) == 32
    assert read(dispatcher, conn, ADSIGRP_SYM_VALBYHND, h2, 8) == (0, bytes(8))
    # Nested sums are not served, and the reply must fit the client's buffer.
    nested = struct.pack("<IIII", ADSIGRP_SUMUP_READ, 1, 16, 0)
    code, data = rw(dispatcher, conn, ADSIGRP_SUMUP_READWRITE, 1, 8, nested)
    assert code == 0 and struct.unpack("<II", data) == (E.SERVICE_NOT_SUPPORTED, 0)
    assert rw(dispatcher, conn, ADSIGRP_SUMUP_READWRITE, 3, 8 * 3 + 7, body)[0] == E.INVALID_SIZE
    assert h1 != h2


@pytest.mark.parametrize(
    "group", [ADSIGRP_SUMUP_READ, ADSIGRP_SUMUP_WRITE, ADSIGRP_SUMUP_READWRITE]
)
@pytest.mark.parametrize("count", [0, 501])
def test_sum_sub_command_count_is_limited(
    dispatcher: Dispatcher, conn: ConnectionState, group: int, count: int
) -> None:
    body = struct.pack("<III", PLC, 0, 4) * count
    assert rw(dispatcher, conn, group, count, 1 << 20, body)[0] == E.INVALID_PARAMETER


def test_sum_read_of_500_ring_records(dispatcher: Dispatcher, conn: ConnectionState) -> None:
    size = COMMANDS.size // 4096
    body = b"".join(struct.pack("<III", PLC, COMMANDS.offset + i * size, size) for i in range(500))
    code, data = rw(dispatcher, conn, ADSIGRP_SUMUP_READ, 500, 500 * (4 + size), body)
    assert code == 0 and len(data) == 500 * (4 + size)
    assert data[:2000] == bytes(2000)


# =============================================================================================
# Notifications
# =============================================================================================


def add(
    dispatcher: Dispatcher,
    conn: ConnectionState,
    group: int,
    offset: int,
    length: int,
    mode: int = ADSTRANS_SERVERONCHA,
) -> tuple[int, int]:
    _, payload = ask(
        dispatcher,
        conn,
        AdsCommand.ADD_DEVICE_NOTIFICATION,
        notification_req(group, offset, length, mode, 10_000),
    )
    code, h = struct.unpack("<II", payload)
    return code, h


def delete(dispatcher: Dispatcher, conn: ConnectionState, h: int) -> int:
    payload = ask(dispatcher, conn, AdsCommand.DELETE_DEVICE_NOTIFICATION, struct.pack("<I", h))[1]
    return result(payload)


def test_notifications_add_delete_and_errors(dispatcher: Dispatcher, conn: ConnectionState) -> None:
    code, h = add(dispatcher, conn, PLC, HEARTBEAT.offset, 4)
    assert code == 0 and h != 0
    n = conn.notifications.notifications[h]
    assert n.route == (CLIENT.raw, 30000, CLIENT.raw, PORT_TC3PLC1)
    assert n.period_ns == 1_000_000
    assert add(dispatcher, conn, PLC, 0, 4, ADSTRANS_CLIENTCYCLE)[0] == E.TRANS_MODE_NOT_SUPPORTED
    assert add(dispatcher, conn, PLC, IMAGE_SIZE, 4)[0] == E.INVALID_INDEX_OFFSET
    assert add(dispatcher, conn, PLC, IMAGE_SIZE - 2, 4)[0] == E.INVALID_SIZE
    assert add(dispatcher, conn, PLC, 0, 0)[0] == E.INVALID_SIZE
    assert add(dispatcher, conn, 0x1234, 0, 4)[0] == E.INVALID_INDEX_GROUP
    assert add(dispatcher, conn, ADSIGRP_SYM_VALBYHND, 999, 4)[0] == E.SYMBOL_NOT_FOUND
    hh = handle(dispatcher, conn, "GVL_Twin.nHeartbeat")
    assert add(dispatcher, conn, ADSIGRP_SYM_VALBYHND, hh, 8)[0] == E.INVALID_SIZE
    assert add(dispatcher, conn, ADSIGRP_SYM_VALBYHND, hh, 4, ADSTRANS_SERVERCYCLE)[0] == 0
    assert add(dispatcher, conn, ADSIGRP_SYM_VERSION, 0, 1)[0] == 0
    assert add(dispatcher, conn, ADSIGRP_DEVICE_DATA, 0, 4)[0] == E.NO_MORE_HANDLES  # limit 3
    assert delete(dispatcher, conn, h) == 0
    assert delete(dispatcher, conn, h) == E.NOTIFICATION_HANDLE_INVALID
    assert add(dispatcher, conn, ADSIGRP_DEVICE_DATA, 0, 4)[0] == 0
    assert add(dispatcher, conn, ADSIGRP_DEVICE_DATA, 4, 1)[0] != 0


def test_notifications_are_freed_with_the_connection(
    dispatcher: Dispatcher, conn: ConnectionState
) -> None:
    add(dispatcher, conn, PLC, 0, 8)
    handle(dispatcher, conn, "GVL_Twin.nHeartbeat")
    assert dispatcher.notifier.client_count == 1
    conn.close()
    assert len(conn.notifications) == 0 and len(conn.handles) == 0
    assert dispatcher.notifier.client_count == 0


def test_device_data_notification_follows_the_state(
    dispatcher: Dispatcher, conn: ConnectionState
) -> None:
    frames: list[bytes] = []
    conn.notifications.sink = lambda f: frames.append(f) is None
    assert add(dispatcher, conn, ADSIGRP_DEVICE_DATA, 0, 4)[0] == 0
    dispatcher.notifier.poll(1_000_000_000)
    ask(dispatcher, conn, AdsCommand.WRITE_CONTROL, struct.pack("<HHI", AdsState.STOP, 0, 0))
    dispatcher.notifier.poll(1_100_000_000)
    values = [
        s.data
        for f in frames
        for stamp in codec.decode_device_notification(codec.decode_ams_packet(f[6:])[1]).stamps
        for s in stamp.samples
    ]
    assert values == [struct.pack("<HH", 5, 0), struct.pack("<HH", 6, 0)]


# =============================================================================================
# Fuzzing
# =============================================================================================

GROUPS = st.sampled_from(
    [
        PLC,
        ADSIGRP_SYM_HNDBYNAME,
        ADSIGRP_SYM_VALBYNAME,
        ADSIGRP_SYM_VALBYHND,
        ADSIGRP_SYM_RELEASEHND,
        ADSIGRP_SYM_VERSION,
        ADSIGRP_SYM_INFOBYNAMEEX,
        ADSIGRP_SYM_UPLOAD,
        ADSIGRP_SYM_UPLOADINFO,
        ADSIGRP_SYM_DT_UPLOAD,
        ADSIGRP_SYM_UPLOADINFO2,
        ADSIGRP_SYM_DT_INFOBYNAMEEX,
        ADSIGRP_SUMUP_READ,
        ADSIGRP_SUMUP_WRITE,
        ADSIGRP_SUMUP_READWRITE,
        ADSIGRP_DEVICE_DATA,
        INDEX_GROUP_SYSTEM_STATE_EX,
        0,
        0xFFFFFFFF,
    ]
)
U32 = st.one_of(st.integers(0, 4096), st.integers(0, 0xFFFFFFFF), st.just(NATURAL_SIZE))
SMALL = st.one_of(st.integers(0, 2048), st.just(NATURAL_SIZE), st.integers(0, 0xFFFFFFFF))
NAMES = st.one_of(
    st.sampled_from(
        [b"GVL_Twin.nHeartbeat\0", b"GVL_Twin.aCommands[3].nCycle\0", b"ST_TwinSample\0"]
    ),
    st.binary(max_size=40),
)


@st.composite
def payloads(draw: st.DrawFn, command: int) -> bytes:
    """Mostly well-formed payloads for ``command``, sometimes garbage."""
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=80))
    group, offset = draw(GROUPS), draw(U32)
    if command == AdsCommand.READ:
        return read_req(group, offset, draw(st.integers(0, 4096)))
    if command == AdsCommand.WRITE:
        return write_req(group, offset, draw(st.one_of(NAMES, st.binary(max_size=64))))
    if command == AdsCommand.READ_WRITE:
        if group in (ADSIGRP_SUMUP_READ, ADSIGRP_SUMUP_WRITE, ADSIGRP_SUMUP_READWRITE):
            count = draw(st.integers(0, 4))
            items = b"".join(
                struct.pack("<III", draw(GROUPS), draw(U32), draw(st.integers(0, 64)))
                for _ in range(count)
            )
            return rw_req(group, count, draw(SMALL), items + draw(st.binary(max_size=32)))
        return rw_req(group, offset, draw(SMALL), draw(NAMES))
    if command == AdsCommand.ADD_DEVICE_NOTIFICATION:
        return notification_req(
            group, offset, draw(st.integers(0, 64)), draw(st.integers(0, 5)), draw(U32)
        )
    if command == AdsCommand.DELETE_DEVICE_NOTIFICATION:
        return struct.pack("<I", draw(st.integers(0, 8)))
    if command == AdsCommand.WRITE_CONTROL:
        return struct.pack("<HHI", draw(st.integers(0, 20)), draw(st.integers(0, 9)), 0)
    return b""


@st.composite
def requests(draw: st.DrawFn) -> bytes:
    command = draw(st.one_of(st.integers(1, 9), st.integers(0, 0xFFFF)))
    data = draw(payloads(command))
    header = AmsHeader(
        AmsNetId(draw(st.binary(min_size=6, max_size=6))),
        draw(st.sampled_from([PORT_TC3PLC1, PORT_TC3PLC1, PORT_SYSTEMSERVICE, 0, 852, 0xFFFF])),
        AmsNetId(draw(st.binary(min_size=6, max_size=6))),
        draw(st.integers(0, 0xFFFF)),
        command,
        draw(st.sampled_from([4, 4, 4, 5, 0, 0x44, 0xFFFF])),
        draw(st.sampled_from([len(data)] * 8 + [len(data) + 1, 0])),
        draw(st.integers(0, 0xFFFFFFFF)),
        draw(st.integers(0, 0xFFFFFFFF)),
    )
    return codec.encode_ams_header(header) + data


@FUZZ
@given(stream=st.lists(requests(), min_size=1, max_size=6))
def test_fuzzed_requests_never_raise_and_replies_decode(
    dispatcher: Dispatcher, stream: list[bytes]
) -> None:
    conn = dispatcher.new_connection("fuzz")
    conn.notifications.sink = lambda f: True
    for request in stream:
        reply = dispatcher.handle_packet(conn, request)
        dispatcher.notifier.poll(2_000_000_000)
        sent = codec.decode_ams_header(request)
        if reply is None:
            assert sent.state_flags & 1 or sent.command_id == AdsCommand.DEVICE_NOTIFICATION
            continue
        reply = bytes(reply)
        assert codec.decode_ams_tcp_header(reply).length == len(reply) - 6
        header, data = codec.decode_ams_packet(reply[6:])
        assert header.state_flags == STATE_FLAGS_RESPONSE
        assert header.invoke_id == sent.invoke_id and header.command_id == sent.command_id
        assert header.target_net_id == sent.source_net_id
        assert header.target_port == sent.source_port
        if header.error_code == 0:
            assert len(data) >= 4  # every ADS reply starts with its result
        is_read = sent.command_id in (AdsCommand.READ, AdsCommand.READ_WRITE)
        if header.error_code == 0 and is_read and len(request) >= 44:
            n = struct.unpack_from("<I", data, 4)[0]
            assert len(data) == 8 + n
            assert n <= struct.unpack_from("<I", request, 32 + 8)[0]  # never above rlen
    conn.close()


@FUZZ
@given(data=st.binary(max_size=200))
def test_fuzzed_raw_packets_never_raise(dispatcher: Dispatcher, data: bytes) -> None:
    conn = dispatcher.new_connection("raw")
    reply = dispatcher.handle_packet(conn, data)
    if reply is not None:
        reply = bytes(reply)
        header, _ = codec.decode_ams_packet(reply[6:])
        assert header.state_flags == STATE_FLAGS_RESPONSE
    conn.close()


def test_handle_reads_of_strings_answer_the_string_size(
    dispatcher: Dispatcher, conn: ConnectionState
) -> None:
    # pyads reads STRING symbols into a 1024-byte buffer; TwinCAT answers the symbol's size.
    h = handle(dispatcher, conn, "GVL_Twin.stStatus.sLastError")
    assert read(dispatcher, conn, ADSIGRP_SYM_VALBYHND, h, 1024) == (0, bytes(81))
    assert read(dispatcher, conn, ADSIGRP_SYM_VALBYHND, h, 10) == (0, bytes(10))
    assert add(dispatcher, conn, ADSIGRP_SYM_VALBYHND, h, 1024)[0] == E.INVALID_SIZE
