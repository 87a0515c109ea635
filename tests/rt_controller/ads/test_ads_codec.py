"""Golden-byte, captured-frame, round-trip and fuzz tests of rt_controller.ads.codec."""

from __future__ import annotations

import contextlib
import struct
from collections.abc import Callable, Iterator

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rt_controller.ads import codec, constants
from rt_controller.ads.codec import (
    AddDeviceNotificationRequest,
    AdsDataTypeEntry,
    AdsEnumInfo,
    AdsSymbolEntry,
    AmsHeader,
    AmsNetId,
    AmsTcpHeader,
    ArrayInfo,
    DeleteDeviceNotificationRequest,
    NotificationSample,
    NotificationStamp,
    ReadDeviceInfoRequest,
    ReadRequest,
    ReadStateRequest,
    ReadWriteRequest,
    SumReadItem,
    SumReadWriteItem,
    SumWriteItem,
    WriteControlRequest,
    WriteRequest,
)
from rt_controller.ads.constants import (
    ADSDATATYPEFLAG_DATAITEM,
    ADSDATATYPEFLAG_DATATYPE,
    ADSDATATYPEFLAG_ENUMINFOS,
    ADSDATATYPEFLAG_TYPEGUID,
    ADSIGRP_SUMUP_READ,
    ADSIGRP_SUMUP_WRITE,
    ADSIGRP_SYM_HNDBYNAME,
    ADSIGRP_SYM_INFOBYNAMEEX,
    ADSIGRP_SYM_RELEASEHND,
    ADSIGRP_SYM_VALBYHND,
    ADSSYMBOLFLAG_READONLY,
    ADSSYMBOLFLAG_TYPEGUID,
    ADST_BIGTYPE,
    ADST_INT16,
    ADST_INT32,
    ADST_REAL64,
    ADSTRANS_SERVERONCHA,
    INDEXGROUP_DATA,
    AdsCommand,
    AdsErrorCode,
    AdsState,
)
from shared.errors import ProtocolError

# Deterministic fuzzing (seeded by the test), no example database written into the repo.
FUZZ = settings(max_examples=300, deadline=None, derandomize=True, database=None)


def _hex(text: str) -> bytes:
    return bytes.fromhex(text)


# ---------------------------------------------------------------------------------------------
# Frames captured from pyads 3.6.0 (bundled AdsLib) on Linux: a throwaway asyncio TCP server on
# 127.0.0.1:47247 recorded the raw bytes of each AMS/TCP frame while one pyads.Connection(
# "127.0.0.1.1.1", 851, "127.0.0.1:47247") ran read_device_info, read_state, read_by_name,
# write_by_name, read, read_list_by_name, write_list_by_name, write_control,
# add_device_notification, del_device_notification and a read_by_name of a missing symbol.
# The server answered with this codec; every "reply" below was accepted by pyads (values and
# ADSError(1808) came back as expected). pyads' local address was 127.0.0.1.1.1:30000
# (0x7530); invoke ids count up from 1. Each frame arrived in its own TCP segment.
# ---------------------------------------------------------------------------------------------
PYADS: dict[str, bytes] = {
    "read_device_info.request": _hex(
        "0000200000007f000001010153037f0000010101307501000400000000000000000001000000"
    ),
    "read_device_info.reply": _hex(
        "0000380000007f000001010130757f00000101015303010005001800000000000000010000000000"
        "00000301b80f506c6333302041707000000000000000"
    ),
    "read_state.request": _hex(
        "0000200000007f000001010153037f0000010101307504000400000000000000000002000000"
    ),
    "read_state.reply": _hex(
        "0000280000007f000001010130757f00000101015303040005000800000000000000020000000000"
        "000005000000"
    ),
    # read_by_name("MAIN.fPos", PLCTYPE_LREAL) = 0xF003 handle, Read 0xF005, release 0xF006.
    "read_by_name.handle_request": _hex(
        "00003a0000007f000001010153037f00000101013075090004001a000000000000000300000003f0"
        "000000000000040000000a0000004d41494e2e66506f7300"
    ),
    "read_by_name.handle_reply": _hex(
        "00002c0000007f000001010130757f00000101015303090005000c00000000000000030000000000"
        "00000400000000010000"
    ),
    "read_by_name.read_request": _hex(
        "00002c0000007f000001010153037f00000101013075020004000c000000000000000400000005f0"
        "00000001000008000000"
    ),
    "read_by_name.read_reply": _hex(
        "0000300000007f000001010130757f00000101015303020005001000000000000000040000000000"
        "0000080000000000000000002940"
    ),
    "read_by_name.release_request": _hex(
        "0000300000007f000001010153037f000001010130750300040010000000000000000500000006f0"
        "0000000000000400000000010000"
    ),
    "read_by_name.release_reply": _hex(
        "0000240000007f000001010130757f000001010153030300050004000000000000000500000000000000"
    ),
    # write_by_name("MAIN.nCount", 42, PLCTYPE_DINT): the Write by handle 0x101.
    "write_by_name.write_request": _hex(
        "0000300000007f000001010153037f000001010130750300040010000000000000000700000005f0"
        "000001010000040000002a000000"
    ),
    # read(0x4040, 8, PLCTYPE_DINT)
    "read.request": _hex(
        "00002c0000007f000001010153037f00000101013075020004000c00000000000000090000004040"
        "00000800000004000000"
    ),
    "read.reply": _hex(
        "00002c0000007f000001010130757f00000101015303020005000c00000000000000090000000000"
        "0000040000002a000000"
    ),
    # read_list_by_name(["MAIN.fPos", "MAIN.nCount"]): 0xF009 per name, then 0xF080.
    "read_list_by_name.info_request": _hex(
        "00003a0000007f000001010153037f00000101013075090004001a000000000000000a00000009f0"
        "0000000000001e0300000a0000004d41494e2e66506f7300"
    ),
    "read_list_by_name.info_reply": _hex(
        "00005f0000007f000001010130757f00000101015303090005003f000000000000000a0000000000"
        "0000370000003700000040400000000000000800000005000000000000000900050008004d41494e"
        "2e66506f73004c5245414c00636170747572656400"
    ),
    "read_list_by_name.sum_request": _hex(
        "0000480000007f000001010153037f000001010130750900040028000000000000000c00000080f0"
        "0000020000001400000018000000404000000000000008000000404000000800000004000000"
    ),
    "read_list_by_name.sum_reply": _hex(
        "00003c0000007f000001010130757f00000101015303090005001c000000000000000c0000000000"
        "000014000000000000000000000000000000000029402a000000"
    ),
    # write_list_by_name({"MAIN.fPos": 3.25, "MAIN.nCount": -5}) -> 0xF081
    "write_list_by_name.sum_request": _hex(
        "0000540000007f000001010153037f000001010130750900040034000000000000000d00000081f0"
        "00000200000008000000240000004040000000000000080000004040000008000000040000000000"
        "000000000a40fbffffff"
    ),
    "write_list_by_name.sum_reply": _hex(
        "0000300000007f000001010130757f000001010153030900050010000000000000000d0000000000"
        "0000080000000000000000000000"
    ),
    # write_control(ADSSTATE_RUN, 0, 0, PLCTYPE_INT)
    "write_control.request": _hex(
        "00002a0000007f000001010153037f00000101013075050004000a000000000000000e0000000500"
        "0000020000000000"
    ),
    "write_control.reply": _hex(
        "0000240000007f000001010130757f000001010153030500050004000000000000000e00000000000000"
    ),
    # add_device_notification("MAIN.fPos", NotificationAttrib(8, ADSTRANS_SERVERONCHA,
    # max_delay=100 ms, cycle_time=10 ms)) after the 0xF003 handle request (handle 0x100).
    "add_device_notification.request": _hex(
        "0000480000007f000001010153037f000001010130750600040028000000000000001000000005f0"
        "000000010000080000000400000040420f00a086010000000000000000000000000000000000"
    ),
    "add_device_notification.reply": _hex(
        "0000280000007f000001010130757f00000101015303060005000800000000000000100000000000"
        "000001000000"
    ),
    # Server -> client, 50 ms after the reply; pyads' callback got 3.25.
    "device_notification": _hex(
        "0000440000007f000001010130757f00000101015303080004002400000000000000000000002000"
        "000001000000ac98799a788bdd010100000001000000080000000000000000000a40"
    ),
    "del_device_notification.request": _hex(
        "0000240000007f000001010153037f000001010130750700040004000000000000001100000001000000"
    ),
    "del_device_notification.reply": _hex(
        "0000240000007f000001010130757f000001010153030700050004000000000000001100000000000000"
    ),
    # read_by_name("MAIN.nope", ...): 0x710 in the result field -> pyads ADSError(1808).
    "missing.handle_request": _hex(
        "00003a0000007f000001010153037f00000101013075090004001a000000000000001300000003f0"
        "000000000000040000000a0000004d41494e2e6e6f706500"
    ),
    "missing.handle_reply": _hex(
        "0000280000007f000001010130757f00000101015303090005000800000000000000130000001007"
        "000000000000"
    ),
}

LOCAL = AmsNetId.from_str("127.0.0.1.1.1")


def _request(name: str) -> tuple[AmsHeader, codec.AdsRequest]:
    """Strip the 6-byte AMS/TCP prefix of a captured frame and decode header and request."""
    frame = PYADS[name]
    assert codec.decode_ams_tcp_header(frame) == AmsTcpHeader(0, len(frame) - 6)
    header, data = codec.decode_ams_packet(frame[6:])
    return header, codec.decode_request(header.command_id, data)


# =============================================================================================
# Constants
# =============================================================================================


def test_constants_have_pyads_values() -> None:
    pyads_constants = pytest.importorskip("pyads.constants")
    prefixes = ("ADSIGRP_", "ADSIOFFS_", "ADST_", "ADSTRANS_", "ADSSYMBOLFLAG_", "PORT_")
    ours = {n: getattr(constants, n) for n in dir(constants) if n.startswith(prefixes)}
    shared_names = [n for n in ours if hasattr(pyads_constants, n)]
    assert len(shared_names) >= 30
    for name in shared_names:
        assert ours[name] == getattr(pyads_constants, name), name
    assert constants.MAX_ADS_SUB_COMMANDS == pyads_constants.MAX_ADS_SUB_COMMANDS
    assert constants.INDEXGROUP_DATA == pyads_constants.INDEXGROUP_DATA
    for state in AdsState:
        assert getattr(pyads_constants, f"ADSSTATE_{state.name}") == state
    assert {c.value for c in AdsCommand} == {
        getattr(pyads_constants, n) for n in dir(pyads_constants) if n.startswith("ADSCOMMAND_")
    }


def test_constants_required_by_the_server() -> None:
    assert (constants.ADSIGRP_SYM_HNDBYNAME, constants.ADSIGRP_SYM_VALBYNAME) == (0xF003, 0xF004)
    assert (constants.ADSIGRP_SYM_VALBYHND, constants.ADSIGRP_SYM_RELEASEHND) == (0xF005, 0xF006)
    assert constants.ADSIGRP_SYM_VERSION == 0xF008
    assert constants.ADSIGRP_SYM_INFOBYNAMEEX == 0xF009
    assert (constants.ADSIGRP_SYM_UPLOAD, constants.ADSIGRP_SYM_UPLOADINFO) == (0xF00B, 0xF00C)
    assert (constants.ADSIGRP_SYM_DT_UPLOAD, constants.ADSIGRP_SYM_UPLOADINFO2) == (0xF00E, 0xF00F)
    assert constants.ADSIGRP_SYM_DT_INFOBYNAMEEX == 0xF011
    assert (ADSIGRP_SUMUP_READ, ADSIGRP_SUMUP_WRITE) == (0xF080, 0xF081)
    assert constants.ADSIGRP_SUMUP_READWRITE == 0xF082
    assert constants.ADSIGRP_DEVICE_DATA == 0xF100
    assert (constants.PORT_TC3PLC1, constants.PORT_SYSTEMSERVICE) == (851, 10000)
    assert constants.AMS_TCP_PORT == 48898
    assert (constants.STATE_FLAGS_REQUEST, constants.STATE_FLAGS_RESPONSE) == (0x0004, 0x0005)
    assert (AdsCommand.READ_DEVICE_INFO, AdsCommand.READ_WRITE) == (1, 9)
    assert (AdsState.RUN, AdsState.STOP) == (5, 6)
    assert (constants.ADSTRANS_SERVERCYCLE, constants.ADSTRANS_SERVERONCHA) == (3, 4)


def test_error_codes_exist_in_the_official_table() -> None:
    errorcodes = pytest.importorskip("pyads.errorcodes")
    for code in AdsErrorCode:
        assert code.value in errorcodes.ERROR_CODES, code
        assert code.message
    assert AdsErrorCode.SYMBOL_NOT_FOUND == 0x710 == 1808
    assert AdsErrorCode.INVALID_WATCH_SIZE == 0x717  # "size for watch too big"
    assert AdsErrorCode.TIMEOUT == 0x719  # "device has a timeout", not a size error
    assert 0x745 not in AdsErrorCode.__members__.values()  # client-side timeout only


# =============================================================================================
# Addresses and headers
# =============================================================================================


def test_net_id_parses_prints_and_encodes() -> None:
    net_id = AmsNetId.from_str("192.168.10.20.1.1")
    assert str(net_id) == "192.168.10.20.1.1"
    assert net_id.encode() == _hex("c0a80a140101")
    assert AmsNetId(_hex("7f0000010101")) == LOCAL
    assert hash(AmsNetId.from_str(" 127.0.0.1.1.1 ")) == hash(LOCAL)


@pytest.mark.parametrize(
    "text", ["", "1.2.3.4.5", "1.2.3.4.5.6.7", "1.2.3.4.5.256", "1.2.3.4.5.-1", "a.b.c.d.e.f"]
)
def test_net_id_rejects_malformed_text(text: str) -> None:
    with pytest.raises(ProtocolError, match="AMS NetId"):
        AmsNetId.from_str(text)


def test_net_id_rejects_wrong_byte_count() -> None:
    with pytest.raises(ProtocolError, match="6 bytes"):
        AmsNetId(b"\x01\x02")


# Hand-built from the spec: a Read request from 10.0.0.5.1.1:32905 to 127.0.0.1.1.1:851.
READ_HEADER_BYTES = _hex(
    "7f 00 00 01 01 01"  # target NetId 127.0.0.1.1.1
    "53 03"  # target port 851
    "0a 00 00 05 01 01"  # source NetId 10.0.0.5.1.1
    "89 80"  # source port 32905
    "02 00"  # command 2 = Read
    "04 00"  # state flags: request
    "0c 00 00 00"  # data length 12
    "00 00 00 00"  # error code
    "78 56 34 12"  # invoke id 0x12345678
)
READ_HEADER = AmsHeader(
    target_net_id=LOCAL,
    target_port=851,
    source_net_id=AmsNetId.from_str("10.0.0.5.1.1"),
    source_port=32905,
    command_id=AdsCommand.READ,
    state_flags=constants.STATE_FLAGS_REQUEST,
    data_length=12,
    error_code=0,
    invoke_id=0x12345678,
)
READ_PAYLOAD = _hex(
    "40 40 00 00"  # index group 0x4040
    "10 00 00 00"  # index offset 16
    "08 00 00 00"  # length 8
)


def test_ams_header_golden_bytes() -> None:
    assert codec.encode_ams_header(READ_HEADER) == READ_HEADER_BYTES
    assert codec.decode_ams_header(READ_HEADER_BYTES) == READ_HEADER
    assert codec.decode_ams_header(b"\xff" * 3 + READ_HEADER_BYTES, offset=3) == READ_HEADER
    assert not READ_HEADER.is_response


def test_ams_tcp_header_golden_bytes() -> None:
    # command 0x1000 (port connect), length 2
    assert codec.encode_ams_tcp_header(AmsTcpHeader(0x1000, 2)) == _hex("0010 02000000")
    assert codec.decode_ams_tcp_header(_hex("0010 02000000")) == AmsTcpHeader(0x1000, 2)
    # A router reply: AMS/TCP command 0x1000, NetId[6] + port u16.
    assert codec.encode_ams_tcp_frame(0x1000, _hex("7f0000010101 3075")) == _hex(
        "0010 08000000 7f0000010101 3075"
    )


def test_ams_frame_golden_bytes() -> None:
    frame = codec.encode_ams_frame(READ_HEADER, READ_PAYLOAD)
    # AMS/TCP prefix: command 0, length 32 + 12 = 44 (0x2c)
    assert frame == _hex("0000 2c000000") + READ_HEADER_BYTES + READ_PAYLOAD
    with pytest.raises(ProtocolError, match="data_length"):
        codec.encode_ams_frame(READ_HEADER, b"")


def test_decode_ams_packet_splits_header_and_data() -> None:
    header, data = codec.decode_ams_packet(READ_HEADER_BYTES + READ_PAYLOAD)
    assert header == READ_HEADER
    assert bytes(data) == READ_PAYLOAD
    with pytest.raises(ProtocolError, match="data_length is 12 but 11"):
        codec.decode_ams_packet(READ_HEADER_BYTES + READ_PAYLOAD[:-1])
    with pytest.raises(ProtocolError, match="32 bytes"):
        codec.decode_ams_packet(READ_HEADER_BYTES[:31])


def test_response_frame_swaps_addresses_and_echoes_invoke_id() -> None:
    reply = codec.encode_read_response(0, struct.pack("<d", 1.5))
    assert codec.encode_response_frame(READ_HEADER, reply) == _hex(
        "00 00"  # AMS/TCP command 0
        "30 00 00 00"  # length 32 + 16 = 48
        "0a 00 00 05 01 01"  # target = the request's source
        "89 80"  # port 32905
        "7f 00 00 01 01 01"  # source = the request's target
        "53 03"  # port 851
        "02 00"  # command Read
        "05 00"  # state flags: response
        "10 00 00 00"  # data length 16: result + length + 8 data bytes
        "00 00 00 00"  # AMS error 0
        "78 56 34 12"  # invoke id echoed
        "00 00 00 00"  # ADS result 0
        "08 00 00 00"  # length 8
        "00 00 00 00 00 00 f8 3f"  # LREAL 1.5
    )
    response = READ_HEADER.response(data_length=16)
    assert response.is_response
    assert codec.encode_ams_frame(response, reply) == codec.encode_response_frame(
        READ_HEADER, reply
    )


def test_unknown_command_is_answered_in_the_ams_header() -> None:
    request = AmsHeader(LOCAL, 851, LOCAL, 30000, 0x42, 4, 0, 0, 7)
    assert codec.encode_response_frame(
        request, b"", error_code=AdsErrorCode.UNKNOWN_COMMAND_ID
    ) == (
        _hex(
            "0000 20000000"  # AMS/TCP: command 0, length 32
            "7f0000010101 3075"  # target 127.0.0.1.1.1:30000
            "7f0000010101 5303"  # source 127.0.0.1.1.1:851
            "4200 0500"  # command 0x42, response
            "00000000"  # no data
            "08000000"  # AMS error 0x8 unknown command id
            "07000000"  # invoke id 7
        )
    )


# =============================================================================================
# Request decoders, golden bytes built from the spec
# =============================================================================================


def test_decode_read_device_info_and_read_state() -> None:
    assert codec.decode_request(AdsCommand.READ_DEVICE_INFO, b"") == ReadDeviceInfoRequest()
    assert codec.decode_request(AdsCommand.READ_STATE, b"") == ReadStateRequest()


def test_decode_read_request() -> None:
    assert codec.decode_request(AdsCommand.READ, READ_PAYLOAD) == ReadRequest(0x4040, 16, 8)


def test_decode_write_request() -> None:
    payload = _hex(
        "05 f0 00 00"  # index group 0xF005 (value by handle)
        "01 01 00 00"  # index offset = handle 0x101
        "04 00 00 00"  # length 4
        "2a 00 00 00"  # DINT 42
    )
    assert codec.decode_request(AdsCommand.WRITE, payload) == WriteRequest(
        0xF005, 0x101, _hex("2a000000")
    )


def test_decode_read_write_request() -> None:
    payload = _hex(
        "03 f0 00 00"  # index group 0xF003 (handle by name)
        "00 00 00 00"  # index offset 0
        "04 00 00 00"  # read length 4 (u32 handle)
        "0a 00 00 00"  # write length 10
        "4d 41 49 4e 2e 66 50 6f 73 00"  # "MAIN.fPos\0"
    )
    request = codec.decode_request(AdsCommand.READ_WRITE, payload)
    assert request == ReadWriteRequest(0xF003, 0, 4, b"MAIN.fPos\x00")
    assert isinstance(request, ReadWriteRequest)
    assert codec.decode_plc_string(request.data) == "MAIN.fPos"


def test_decode_write_control_request() -> None:
    payload = _hex(
        "05 00"  # ADS state 5 = RUN
        "00 00"  # device state 0
        "02 00 00 00"  # length 2
        "34 12"  # data
    )
    assert codec.decode_request(AdsCommand.WRITE_CONTROL, payload) == WriteControlRequest(
        5, 0, _hex("3412")
    )


def test_decode_add_device_notification_request() -> None:
    payload = _hex(
        "05 f0 00 00"  # index group 0xF005
        "00 01 00 00"  # index offset = handle 0x100
        "08 00 00 00"  # length 8
        "04 00 00 00"  # trans mode 4 = on change
        "40 42 0f 00"  # max delay 1 000 000 x 100 ns = 100 ms
        "a0 86 01 00"  # cycle time 100 000 x 100 ns = 10 ms
    )
    expected = AddDeviceNotificationRequest(0xF005, 0x100, 8, 4, 1_000_000, 100_000)
    assert codec.decode_request(AdsCommand.ADD_DEVICE_NOTIFICATION, payload) == expected
    # With the 16 reserved bytes every client appends.
    reserved = payload + bytes(16)
    assert codec.decode_request(AdsCommand.ADD_DEVICE_NOTIFICATION, reserved) == expected


def test_decode_delete_device_notification_request() -> None:
    assert codec.decode_request(
        AdsCommand.DELETE_DEVICE_NOTIFICATION, _hex("07000000")
    ) == DeleteDeviceNotificationRequest(7)


def test_decoders_accept_memoryview_and_bytearray() -> None:
    for buf in (bytearray(READ_PAYLOAD), memoryview(b"xx" + READ_PAYLOAD)[2:]):
        assert codec.decode_read_request(buf) == ReadRequest(0x4040, 16, 8)


@pytest.mark.parametrize(
    ("command", "payload", "message"),
    [
        (AdsCommand.READ_DEVICE_INFO, b"\x00", "ReadDeviceInfo request: payload is 1 bytes"),
        (AdsCommand.READ_STATE, b"\x00\x00", "ReadState request"),
        (AdsCommand.READ, READ_PAYLOAD[:11], "Read request: payload is 11 bytes, expected 12"),
        (AdsCommand.READ, READ_PAYLOAD + b"\x00", "Read request: payload is 13 bytes"),
        (AdsCommand.WRITE, _hex("0000000000000000"), "Write request: payload is 8 bytes"),
        (AdsCommand.WRITE, _hex("00000000 00000000 05000000 00"), "length field is 5 but 1"),
        (AdsCommand.WRITE_CONTROL, _hex("0500 0000 03000000 00"), "WriteControl request"),
        (AdsCommand.ADD_DEVICE_NOTIFICATION, bytes(23), "AddDeviceNotification request"),
        (AdsCommand.ADD_DEVICE_NOTIFICATION, bytes(41), "at most 40"),
        (AdsCommand.DELETE_DEVICE_NOTIFICATION, bytes(3), "handle"),
        (AdsCommand.READ_WRITE, bytes(15), "ReadWrite request: payload is 15 bytes"),
        (AdsCommand.READ_WRITE, _hex("00000000 00000000 04000000 09000000 00"), "write_length"),
        (AdsCommand.DEVICE_NOTIFICATION, bytes(7), "DeviceNotification"),
        (0, b"", "unknown ADS command id 0"),
        (0x42, b"", "unknown ADS command id 66"),
    ],
)
def test_malformed_requests_name_the_bad_field(command: int, payload: bytes, message: str) -> None:
    with pytest.raises(ProtocolError, match=message):
        codec.decode_request(command, payload)


def test_plc_strings() -> None:
    assert codec.decode_plc_string(b"MAIN.fPos\x00junk") == "MAIN.fPos"
    assert codec.decode_plc_string(b"no-nul") == "no-nul"
    assert codec.decode_plc_string(_hex("c4 00")) == "Ä"  # Windows-1252
    assert codec.encode_plc_string("Ä") == _hex("c4 00")
    with pytest.raises(ProtocolError, match="Windows-1252"):
        codec.decode_plc_string(_hex("81"))  # undefined in cp1252
    with pytest.raises(ProtocolError, match="Windows-1252"):
        codec.encode_plc_string("€ ok, but ☃ is not")
    with pytest.raises(ProtocolError, match="NUL"):
        codec.encode_plc_string("a\x00b")


# =============================================================================================
# Response encoders, golden bytes built from the spec
# =============================================================================================


def test_encode_read_device_info_response() -> None:
    assert codec.encode_read_device_info_response(0, 3, 1, 4024, "Plc30 App") == _hex(
        "00 00 00 00"  # result 0
        "03"  # major 3
        "01"  # minor 1
        "b8 0f"  # build 4024
        "50 6c 63 33 30 20 41 70 70"  # "Plc30 App"
        "00 00 00 00 00 00 00"  # NUL padding to char[16]
    )
    with pytest.raises(ProtocolError, match="at most 15"):
        codec.encode_read_device_info_response(0, 1, 0, 0, "x" * 16)


def test_encode_simple_responses() -> None:
    assert codec.encode_read_state_response(0, AdsState.RUN, 0) == _hex("00000000 0500 0000")
    assert codec.encode_write_response(0) == _hex("00000000")
    assert codec.encode_write_response(AdsErrorCode.INVALID_ACCESS) == _hex("04070000")
    assert codec.encode_write_control_response(0) == _hex("00000000")
    assert codec.encode_delete_device_notification_response(0x714) == _hex("14070000")
    # result 0, handle 1
    assert codec.encode_add_device_notification_response(0, 1) == _hex("00000000 01000000")
    # result 0, length 4, DINT 42
    assert codec.encode_read_write_response(0, _hex("2a000000")) == _hex(
        "00000000 04000000 2a000000"
    )
    assert codec.encode_read_response(0) == _hex("00000000 00000000")
    assert codec.encode_read_response(0, bytearray(b"\x01")) == _hex("00000000 01000000 01")


@pytest.mark.parametrize(
    ("command", "expected"),
    [
        (AdsCommand.READ, "10070000 00000000"),  # result, length 0
        (AdsCommand.READ_WRITE, "10070000 00000000"),  # result, length 0
        (AdsCommand.ADD_DEVICE_NOTIFICATION, "10070000 00000000"),  # result, handle 0
        (AdsCommand.WRITE, "10070000"),
        (AdsCommand.WRITE_CONTROL, "10070000"),
        (AdsCommand.DELETE_DEVICE_NOTIFICATION, "10070000"),
        (AdsCommand.READ_STATE, "10070000 0000 0000"),  # result, ads state, device state
        (AdsCommand.READ_DEVICE_INFO, "10070000 00 00 0000" + "00" * 16),
    ],
)
def test_error_response_has_the_command_reply_shape(command: int, expected: str) -> None:
    assert codec.encode_error_response(command, AdsErrorCode.SYMBOL_NOT_FOUND) == _hex(expected)


@pytest.mark.parametrize("command", [AdsCommand.DEVICE_NOTIFICATION, AdsCommand.INVALID, 0x42])
def test_error_response_refuses_commands_without_reply(command: int) -> None:
    with pytest.raises(ProtocolError, match="no reply payload"):
        codec.encode_error_response(command, AdsErrorCode.SERVICE_NOT_SUPPORTED)


# =============================================================================================
# Device notifications
# =============================================================================================

NOTIFICATION_BYTES = _hex(
    "25 00 00 00"  # length 37 = bytes after this field
    "01 00 00 00"  # 1 stamp
    "00 80 3e d5 de b1 9d 01"  # FILETIME of 1970-01-01T00:00:00Z
    "02 00 00 00"  # 2 samples
    "01 00 00 00"  # handle 1
    "04 00 00 00"  # size 4
    "2a 00 00 00"  # DINT 42
    "02 00 00 00"  # handle 2
    "01 00 00 00"  # size 1
    "01"  # BOOL TRUE
)


def test_encode_device_notification_golden_bytes() -> None:
    stamps = [(codec.FILETIME_UNIX_EPOCH, [(1, _hex("2a000000")), (2, b"\x01")])]
    assert codec.encode_device_notification(stamps) == NOTIFICATION_BYTES
    assert codec.encode_device_notification([]) == _hex("04000000 00000000")


def test_decode_device_notification_golden_bytes() -> None:
    notification = codec.decode_request(AdsCommand.DEVICE_NOTIFICATION, NOTIFICATION_BYTES)
    assert notification == codec.DeviceNotification(
        (
            NotificationStamp(
                codec.FILETIME_UNIX_EPOCH,
                (NotificationSample(1, _hex("2a000000")), NotificationSample(2, b"\x01")),
            ),
        )
    )


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (NOTIFICATION_BYTES[:-1], "length field is 37 but 36"),
        (_hex("10000000 02000000") + bytes(12), "stamp 1 header"),
        (_hex("14000000 01000000") + bytes(8) + _hex("01000000") + bytes(4), "sample 0 header"),
        (_hex("18000000 01000000") + bytes(8) + _hex("01000000 01000000 09000000"), "size is 9"),
        (_hex("08000000 00000000 00000000"), "4 trailing bytes"),
    ],
)
def test_malformed_device_notifications(payload: bytes, message: str) -> None:
    with pytest.raises(ProtocolError, match=message):
        codec.decode_device_notification(payload)


def test_device_data_and_system_state_golden_bytes() -> None:
    # 0xF100: adsState u16 (5 = RUN), deviceState u16.
    assert codec.encode_device_data(AdsState.RUN, 0x0102) == _hex("0500 0201")
    assert len(codec.encode_device_data(0, 0)) == codec.DEVICE_DATA_SIZE == 4
    # Port 10000, IG 0xF0: adsState, deviceState, restartIndex, version, revision, build,
    # platform, osType, flags, reserved.
    state = codec.encode_system_state_ex(AdsState.RUN, 0, (3, 1, 4024), restart_index=2)
    assert state == _hex("0500 0000 0200 03 01 b80f 00 00 0000 0000")
    assert len(state) == codec.SYSTEM_STATE_EX_SIZE == 16


def test_symbol_handle_and_upload_info_golden_bytes() -> None:
    tail = codec.encode_handle_tail(8, "LREAL")
    # size u32, typeDecoration u32, typeNameLen u16, "LREAL" + NUL
    assert tail == _hex("08000000 00000000 0500 4c5245414c00")
    assert codec.encode_handle_reply(0x101) == _hex("01010000")
    assert codec.encode_handle_reply(0x101, tail) == _hex("01010000") + tail
    assert codec.decode_handle(_hex("01010000")) == 0x101
    with pytest.raises(ProtocolError, match="payload is 3 bytes, expected 4"):
        codec.decode_handle(bytes(3))
    assert codec.encode_upload_info(13, 0x1234) == _hex("0d000000 34120000")
    full = codec.encode_upload_info2(13, 0x1234, 7, 0x400, 1252)
    assert full == _hex(
        "0d000000 34120000 07000000 00040000"  # symbols, their bytes, types, their bytes
        "00000000 00000000 00000000 e4040000"  # dynamic symbols (max, used, invalid), cp 1252
        "00000000" + "00000000" * 7  # flags, reserved
    )
    assert codec.encode_upload_info2(13, 0x1234, 7, 0x400, 1252, 63) == full[:24]
    assert codec.encode_upload_info2(13, 0x1234, 7, 0x400, 1252, 8) == full[:8]
    with pytest.raises(ProtocolError, match="below 8 bytes"):
        codec.encode_upload_info2(13, 0x1234, 7, 0x400, 1252, 7)


def test_router_frames_golden_bytes() -> None:
    assert codec.unpack_ams_tcp_header(_hex("0010 02000000 1f00")) == (0x1000, 2)
    assert codec.decode_port_connect_request(_hex("1f00")) == 31
    assert codec.decode_port_connect_request(b"") == 0
    # AMS/TCP prefix (0x1000, length 8), the client's NetId, the port handed out.
    assert codec.encode_port_connect_reply(bytes([127, 0, 0, 1, 1, 1]), 32768) == _hex(
        "0010 08000000 7f0000010101 0080"
    )
    assert codec.encode_local_net_id_reply(bytes([10, 0, 0, 2, 1, 1])) == _hex(
        "0210 06000000 0a0000020101"
    )


def test_filetime_conversions() -> None:
    assert codec.filetime_from_unix_ns(0) == 116_444_736_000_000_000
    # 2024-01-01T00:00:00Z = 1 704 067 200 s after the Unix epoch
    assert codec.filetime_from_unix_ns(1_704_067_200 * 10**9) == 133_485_408_000_000_000
    assert codec.unix_ns_from_filetime(133_485_408_000_000_000) == 1_704_067_200 * 10**9


# =============================================================================================
# Sum commands
# =============================================================================================

SUM_READ_DATA = _hex(
    "40400000 00000000 08000000"  # entry 0: ig 0x4040, io 0, length 8
    "40400000 08000000 04000000"  # entry 1: ig 0x4040, io 8, length 4
)
SUM_READ_ITEMS = (SumReadItem(0x4040, 0, 8), SumReadItem(0x4040, 8, 4))


def test_sum_read_request_and_reply() -> None:
    assert codec.decode_sum_read_request(2, SUM_READ_DATA) == SUM_READ_ITEMS
    replies = [(0, struct.pack("<d", 1.5)), (AdsErrorCode.SYMBOL_NOT_FOUND, b"")]
    assert codec.encode_sum_read_response(SUM_READ_ITEMS, replies) == _hex(
        "00000000"  # result 0
        "10070000"  # result 0x710
        "000000000000f83f"  # block 0: LREAL 1.5
        "00000000"  # block 1: failed, still 4 bytes (the requested size)
    )


def test_sum_read_reply_pads_short_values_and_rejects_long_ones() -> None:
    # A value shorter than requested (a STRING read past its size) is zero-padded in place.
    short = codec.encode_sum_read_response(SUM_READ_ITEMS, [(0, bytes(8)), (0, b"\x07\x08")])
    assert short == _hex("00000000 00000000000000000000000007080000")
    assert codec.sum_read_response_size(SUM_READ_ITEMS) == len(short) == 20
    with pytest.raises(ProtocolError, match="entry 1 data is 5 bytes, requested 4"):
        codec.encode_sum_read_response(SUM_READ_ITEMS, [(0, bytes(8)), (0, bytes(5))])
    with pytest.raises(ProtocolError, match="1 replies for 2 requests"):
        codec.encode_sum_read_response(SUM_READ_ITEMS, [(0, bytes(8))])


def test_sum_read_reply_runs_entries_after_allocating() -> None:
    """The server hands the codec a generator: each entry runs when its turn comes."""
    ran: list[int] = []

    def entries() -> Iterator[tuple[int, bytes]]:
        for i, item in enumerate(SUM_READ_ITEMS):
            ran.append(i)
            yield 0, bytes(item.length)

    assert len(codec.encode_sum_read_response(SUM_READ_ITEMS, entries())) == 20
    assert ran == [0, 1]
    assert codec.encode_sum_write_response(iter([0, 0x704, 0])) == _hex(
        "00000000 04070000 00000000"
    )


def test_sum_read_write_reply_built_entry_by_entry() -> None:
    reply = codec.SumReadWriteReply(2, max_bytes=24)
    reply.add(0, _hex("01010000"))
    reply.add(AdsErrorCode.SYMBOL_NOT_FOUND, b"ignored: failed entries carry no data")
    assert reply.size == 20
    assert reply.encode() == _hex("00000000 0400000010070000 0000000001010000")
    with pytest.raises(ProtocolError, match="reply of 24 bytes exceeds 23"):
        codec.SumReadWriteReply(3, max_bytes=23)  # the heads alone do not fit
    bounded = codec.SumReadWriteReply(1, max_bytes=10)
    with pytest.raises(ProtocolError, match="reply of 11 bytes exceeds 10"):
        bounded.add(0, bytes(3))
    unfinished = codec.SumReadWriteReply(2)
    unfinished.add(0)
    with pytest.raises(ProtocolError, match="1 replies for 2 requests"):
        unfinished.encode()


def test_sum_write_request_and_reply() -> None:
    data = SUM_READ_DATA + struct.pack("<d", 3.25) + struct.pack("<i", -5)
    assert codec.decode_sum_write_request(2, data) == (
        SumWriteItem(0x4040, 0, struct.pack("<d", 3.25)),
        SumWriteItem(0x4040, 8, struct.pack("<i", -5)),
    )
    assert codec.encode_sum_write_response([0, AdsErrorCode.INVALID_ACCESS]) == _hex(
        "00000000 04070000"
    )


def test_sum_read_write_request_and_reply() -> None:
    data = _hex(
        "03f00000 00000000 04000000 0a000000"  # entry 0: 0xF003, rlen 4, wlen 10
        "03f00000 00000000 04000000 0a000000"  # entry 1: 0xF003, rlen 4, wlen 10
        "4d41494e2e66506f7300"  # "MAIN.fPos\0"
        "4d41494e2e6e6f706500"  # "MAIN.nope\0"
    )
    items = codec.decode_sum_read_write_request(2, data)
    assert items == (
        SumReadWriteItem(0xF003, 0, 4, b"MAIN.fPos\x00"),
        SumReadWriteItem(0xF003, 0, 4, b"MAIN.nope\x00"),
    )
    replies = [(0, _hex("01010000")), (AdsErrorCode.SYMBOL_NOT_FOUND, b"")]
    assert codec.encode_sum_read_write_response(items, replies) == _hex(
        "00000000 04000000"  # entry 0: result 0, length 4
        "10070000 00000000"  # entry 1: result 0x710, length 0
        "01010000"  # entry 0 data: handle 0x101
    )
    with pytest.raises(ProtocolError, match="read_length is 4"):
        codec.encode_sum_read_write_response(items, [(0, bytes(5)), (0, b"")])


@pytest.mark.parametrize(
    ("decoder", "count", "data", "message"),
    [
        (codec.decode_sum_read_request, 0, b"", "count .* is 0, expected 1..500"),
        (codec.decode_sum_read_request, 501, bytes(12 * 501), "count .* is 501"),
        (codec.decode_sum_read_request, 2, SUM_READ_DATA[:-1], "payload is 23 bytes"),
        (codec.decode_sum_write_request, 2, SUM_READ_DATA + bytes(11), "length is 4 but 3"),
        (codec.decode_sum_write_request, 2, SUM_READ_DATA + bytes(13), "1 trailing bytes"),
        (codec.decode_sum_write_request, 2, SUM_READ_DATA[:20], "needs at least 24"),
        (codec.decode_sum_read_write_request, 1, bytes(15), "needs at least 16"),
        (
            codec.decode_sum_read_write_request,
            1,
            _hex("00000000 00000000 00000000 02000000 00"),
            "write_length is 2 but 1",
        ),
    ],
)
def test_malformed_sum_requests(
    decoder: Callable[..., object], count: int, data: bytes, message: str
) -> None:
    with pytest.raises(ProtocolError, match=message):
        decoder(count, data)


def test_sum_request_limit_is_a_parameter() -> None:
    with pytest.raises(ProtocolError, match=r"expected 1\.\.1"):
        codec.decode_sum_read_request(2, SUM_READ_DATA, max_items=1)


# =============================================================================================
# Symbol and data type entries
# =============================================================================================

FPOS_SYMBOL = AdsSymbolEntry("MAIN.fPos", "LREAL", INDEXGROUP_DATA, 0, 8, ADST_REAL64)
FPOS_SYMBOL_BYTES = _hex(
    "2f 00 00 00"  # entryLength 47 = 30 + 10 + 6 + 1
    "40 40 00 00"  # index group 0x4040
    "00 00 00 00"  # index offset 0
    "08 00 00 00"  # size 8
    "05 00 00 00"  # data type ADST_REAL64
    "00 00"  # flags
    "00 00"  # array dimensions
    "09 00"  # name length
    "05 00"  # type length
    "00 00"  # comment length
    "4d 41 49 4e 2e 66 50 6f 73 00"  # "MAIN.fPos\0"
    "4c 52 45 41 4c 00"  # "LREAL\0"
    "00"  # "" + NUL
)


def test_symbol_entry_golden_bytes() -> None:
    assert codec.encode_symbol_entry(FPOS_SYMBOL) == FPOS_SYMBOL_BYTES
    assert codec.decode_symbol_entry(FPOS_SYMBOL_BYTES) == (FPOS_SYMBOL, 47)


def test_array_symbol_puts_dimension_count_in_the_upper_flags_half() -> None:
    entry = AdsSymbolEntry(
        "MAIN.aPos",
        "ARRAY [1..3] OF LREAL",
        INDEXGROUP_DATA,
        16,
        24,
        ADST_REAL64,
        flags=ADSSYMBOLFLAG_READONLY,
        comment="mm",
        array_info=(ArrayInfo(1, 3),),
    )
    raw = codec.encode_symbol_entry(entry)
    assert raw[20:24] == _hex("2000 0100")  # flags 0x20, 1 array dimension (ads-client layout)
    assert raw[-8:] == _hex("01000000 03000000")  # lower bound 1, 3 elements
    assert struct.unpack_from("<I", raw)[0] == len(raw) == 30 + 10 + 22 + 3 + 8
    assert codec.decode_symbol_entry(raw) == (entry, len(raw))
    upload = codec.encode_symbol_upload([FPOS_SYMBOL, entry])
    assert codec.decode_symbol_upload(upload) == (FPOS_SYMBOL, entry)


@pytest.mark.parametrize(
    "entry",
    [
        AdsSymbolEntry("a", "INT", 0, 0, 2, ADST_INT16, flags=ADSSYMBOLFLAG_TYPEGUID),
        AdsSymbolEntry("a", "INT", 0, 0, 2, ADST_INT16, flags=0x10000),
        AdsSymbolEntry("a\x00", "INT", 0, 0, 2, ADST_INT16),
        AdsSymbolEntry("☃", "INT", 0, 0, 2, ADST_INT16),
    ],
)
def test_symbol_entry_encoder_rejects_what_clients_would_misread(entry: AdsSymbolEntry) -> None:
    with pytest.raises(ProtocolError):
        codec.encode_symbol_entry(entry)


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        (FPOS_SYMBOL_BYTES[:29], "needs 30 header bytes"),
        (_hex("1d000000") + FPOS_SYMBOL_BYTES[4:], "entryLength 29 outside 30..47"),
        (_hex("30000000") + FPOS_SYMBOL_BYTES[4:], "entryLength 48 outside 30..47"),
        (FPOS_SYMBOL_BYTES[:39] + b"X" + FPOS_SYMBOL_BYTES[40:], "name is not NUL-terminated"),
        (_hex("1e000000") + FPOS_SYMBOL_BYTES[4:30], "name of 9 bytes"),
        (FPOS_SYMBOL_BYTES[:22] + _hex("0100") + FPOS_SYMBOL_BYTES[24:], "1 array dimensions"),
    ],
)
def test_malformed_symbol_entries(raw: bytes, message: str) -> None:
    with pytest.raises(ProtocolError, match=message):
        codec.decode_symbol_entry(raw)


X_ITEM_BYTES = _hex(
    "33000000"  # entryLength 51 = 42 + 2 + 6 + 1
    "01000000"  # version 1
    "00000000"  # hash value
    "00000000"  # type hash value
    "08000000"  # size 8
    "00000000"  # offset 0 in the struct
    "05000000"  # ADST_REAL64
    "02000000"  # flags: data item
    "0100 0500 0000"  # name, type, comment lengths
    "0000 0000"  # array dimensions, sub-items
    "7800"  # "x\0"
    "4c5245414c00"  # "LREAL\0"
    "00"  # comment NUL
)
N_ITEM_BYTES = _hex(
    "32000000 01000000 00000000 00000000"  # entryLength 50, version, hashes
    "04000000 08000000 03000000 02000000"  # size 4, offset 8, ADST_INT32, data item
    "0100 0400 0000 0000 0000"  # lengths 1, 4, 0; no arrays, no sub-items
    "6e00 44494e5400 00"  # "n\0" "DINT\0" ""
)
ST_PAIR = AdsDataTypeEntry(
    "ST_Pair",
    "",
    12,
    ADST_BIGTYPE,
    sub_items=(
        AdsDataTypeEntry("x", "LREAL", 8, ADST_REAL64, flags=ADSDATATYPEFLAG_DATAITEM, offset=0),
        AdsDataTypeEntry("n", "DINT", 4, ADST_INT32, flags=ADSDATATYPEFLAG_DATAITEM, offset=8),
    ),
)
ST_PAIR_BYTES = (
    _hex(
        "99000000"  # entryLength 153 = 42 + 8 + 1 + 1 + 51 + 50
        "01000000 00000000 00000000"  # version 1, hashes 0
        "0c000000"  # size 12
        "00000000"  # offset 0
        "41000000"  # ADST_BIGTYPE
        "01000000"  # flags: data type
        "0700 0000 0000"  # name length 7, empty type and comment
        "0000"  # no array dimensions
        "0200"  # 2 sub-items
        "53545f5061697200"  # "ST_Pair\0"
        "00 00"  # "" + NUL, "" + NUL
    )
    + X_ITEM_BYTES
    + N_ITEM_BYTES
)


def test_struct_data_type_golden_bytes() -> None:
    assert codec.encode_data_type_entry(ST_PAIR.sub_items[0]) == X_ITEM_BYTES
    assert codec.encode_data_type_entry(ST_PAIR.sub_items[1]) == N_ITEM_BYTES
    assert codec.encode_data_type_entry(ST_PAIR) == ST_PAIR_BYTES
    assert codec.decode_data_type_entry(ST_PAIR_BYTES) == (ST_PAIR, 153)
    assert ST_PAIR.flags == ADSDATATYPEFLAG_DATATYPE


E_MODE = AdsDataTypeEntry(
    "E_Mode",
    "INT",
    2,
    ADST_INT16,
    flags=ADSDATATYPEFLAG_DATATYPE | ADSDATATYPEFLAG_ENUMINFOS,
    enum_infos=(AdsEnumInfo("IDLE", 0), AdsEnumInfo("RUN", 1), AdsEnumInfo("FAULT", -1)),
)


def test_enum_data_type_golden_bytes() -> None:
    raw = codec.encode_data_type_entry(E_MODE)
    assert raw[:4] == _hex("50000000")  # entryLength 80
    assert raw[28:32] == _hex("01200000")  # flags: data type | enum infos
    assert raw[-26:] == _hex(
        "0300"  # 3 enumerators
        "04 49444c4500 0000"  # len 4, "IDLE\0", INT 0
        "03 52554e00 0100"  # len 3, "RUN\0", INT 1
        "05 4641554c5400 ffff"  # len 5, "FAULT\0", INT -1
    )
    assert codec.decode_data_type_entry(raw) == (E_MODE, 80)


def test_array_data_type_round_trip_and_upload() -> None:
    array = AdsDataTypeEntry(
        "ARRAY [0..4] OF LREAL", "LREAL", 40, ADST_REAL64, array_info=(ArrayInfo(0, 5),)
    )
    raw = codec.encode_data_type_entry(array)
    assert raw[-8:] == _hex("00000000 05000000")
    upload = codec.encode_data_type_upload([ST_PAIR, array, E_MODE])
    assert codec.decode_data_type_upload(upload) == (ST_PAIR, array, E_MODE)


@pytest.mark.parametrize(
    "entry",
    [
        AdsDataTypeEntry("T", "INT", 2, ADST_INT16, flags=ADSDATATYPEFLAG_TYPEGUID),
        AdsDataTypeEntry("T", "INT", 2, ADST_INT16, flags=ADSDATATYPEFLAG_ENUMINFOS),
        AdsDataTypeEntry("T", "INT", 2, ADST_INT16, enum_infos=(AdsEnumInfo("A", 1),)),
        AdsDataTypeEntry(
            "T",
            "INT",
            2,
            ADST_INT16,
            flags=ADSDATATYPEFLAG_ENUMINFOS,
            enum_infos=(AdsEnumInfo("A", 70000),),
        ),
        AdsDataTypeEntry(
            "T",
            "INT",
            3,
            ADST_INT16,
            flags=ADSDATATYPEFLAG_ENUMINFOS,
            enum_infos=(AdsEnumInfo("A", 1),),
        ),
    ],
)
def test_data_type_encoder_rejects_inconsistent_entries(entry: AdsDataTypeEntry) -> None:
    with pytest.raises(ProtocolError, match="data type 'T'"):
        codec.encode_data_type_entry(entry)


def test_data_type_decoder_bounds_sub_items_and_depth() -> None:
    # A sub-item whose entryLength runs past its parent's.
    bad = bytearray(ST_PAIR_BYTES)
    struct.pack_into("<I", bad, 0, 153 - 1)
    with pytest.raises(ProtocolError, match="entryLength 50 outside"):
        codec.decode_data_type_entry(bytes(bad) + b"\x00")
    nested = AdsDataTypeEntry("leaf", "INT", 2, ADST_INT16)
    for _ in range(40):
        nested = AdsDataTypeEntry("s", "", 2, ADST_BIGTYPE, sub_items=(nested,))
    with pytest.raises(ProtocolError, match="nest deeper than 32"):
        codec.decode_data_type_entry(codec.encode_data_type_entry(nested))


# =============================================================================================
# Frames captured from pyads
# =============================================================================================


def test_captured_read_device_info_and_state() -> None:
    header, request = _request("read_device_info.request")
    assert header == AmsHeader(LOCAL, 851, LOCAL, 30000, AdsCommand.READ_DEVICE_INFO, 4, 0, 0, 1)
    assert request == ReadDeviceInfoRequest()
    reply = codec.encode_read_device_info_response(0, 3, 1, 4024, "Plc30 App")
    assert codec.encode_response_frame(header, reply) == PYADS["read_device_info.reply"]

    header, request = _request("read_state.request")
    assert (header.command_id, header.invoke_id, request) == (4, 2, ReadStateRequest())
    reply = codec.encode_read_state_response(0, AdsState.RUN, 0)
    assert codec.encode_response_frame(header, reply) == PYADS["read_state.reply"]


def test_captured_read_by_name_sequence() -> None:
    header, request = _request("read_by_name.handle_request")
    # pyads asks for a 4-byte handle and sends the name with its NUL.
    assert request == ReadWriteRequest(ADSIGRP_SYM_HNDBYNAME, 0, 4, b"MAIN.fPos\x00")
    reply = codec.encode_read_write_response(0, struct.pack("<I", 0x100))
    assert codec.encode_response_frame(header, reply) == PYADS["read_by_name.handle_reply"]

    header, request = _request("read_by_name.read_request")
    assert request == ReadRequest(ADSIGRP_SYM_VALBYHND, 0x100, 8)
    reply = codec.encode_read_response(0, struct.pack("<d", 12.5))
    assert codec.encode_response_frame(header, reply) == PYADS["read_by_name.read_reply"]

    header, request = _request("read_by_name.release_request")
    # The handle to release travels as write data, index offset 0.
    assert request == WriteRequest(ADSIGRP_SYM_RELEASEHND, 0, struct.pack("<I", 0x100))
    reply = codec.encode_write_response(0)
    assert codec.encode_response_frame(header, reply) == PYADS["read_by_name.release_reply"]


def test_captured_write_and_plain_read() -> None:
    _, request = _request("write_by_name.write_request")
    assert request == WriteRequest(ADSIGRP_SYM_VALBYHND, 0x101, struct.pack("<i", 42))
    header, request = _request("read.request")
    assert request == ReadRequest(INDEXGROUP_DATA, 8, 4)
    reply = codec.encode_read_response(0, struct.pack("<i", 42))
    assert codec.encode_response_frame(header, reply) == PYADS["read.reply"]


def test_captured_symbol_info_and_sum_read() -> None:
    header, request = _request("read_list_by_name.info_request")
    # pyads reads symbol info with rlen 798 (sizeof SAdsSymbolEntry).
    assert request == ReadWriteRequest(ADSIGRP_SYM_INFOBYNAMEEX, 0, 798, b"MAIN.fPos\x00")
    entry = AdsSymbolEntry(
        "MAIN.fPos", "LREAL", INDEXGROUP_DATA, 0, 8, ADST_REAL64, comment="captured"
    )
    reply = codec.encode_read_write_response(0, codec.encode_symbol_entry(entry))
    assert codec.encode_response_frame(header, reply) == PYADS["read_list_by_name.info_reply"]

    header, request = _request("read_list_by_name.sum_request")
    assert isinstance(request, ReadWriteRequest)
    # IO = 2 sub-commands; rlen = 2 x 4 result bytes + 8 + 4 data bytes.
    assert (request.index_group, request.index_offset, request.read_length) == (0xF080, 2, 20)
    items = codec.decode_sum_read_request(request.index_offset, request.data)
    assert items == SUM_READ_ITEMS
    data = codec.encode_sum_read_response(
        items, [(0, struct.pack("<d", 12.5)), (0, struct.pack("<i", 42))]
    )
    reply = codec.encode_read_write_response(0, data)
    assert codec.encode_response_frame(header, reply) == PYADS["read_list_by_name.sum_reply"]


def test_captured_sum_write() -> None:
    header, request = _request("write_list_by_name.sum_request")
    assert isinstance(request, ReadWriteRequest)
    assert (request.index_group, request.index_offset, request.read_length) == (0xF081, 2, 8)
    items = codec.decode_sum_write_request(request.index_offset, request.data)
    assert items == (
        SumWriteItem(INDEXGROUP_DATA, 0, struct.pack("<d", 3.25)),
        SumWriteItem(INDEXGROUP_DATA, 8, struct.pack("<i", -5)),
    )
    reply = codec.encode_read_write_response(0, codec.encode_sum_write_response([0, 0]))
    assert codec.encode_response_frame(header, reply) == PYADS["write_list_by_name.sum_reply"]


def test_captured_write_control() -> None:
    header, request = _request("write_control.request")
    # pyads sends the INT data 0 as 2 bytes even though it is unused.
    assert request == WriteControlRequest(AdsState.RUN, 0, b"\x00\x00")
    reply = codec.encode_write_control_response(0)
    assert codec.encode_response_frame(header, reply) == PYADS["write_control.reply"]


def test_captured_notifications() -> None:
    header, request = _request("add_device_notification.request")
    # 100 ms and 10 ms arrive as 1 000 000 and 100 000 (100 ns units), plus 16 reserved bytes.
    assert request == AddDeviceNotificationRequest(
        ADSIGRP_SYM_VALBYHND, 0x100, 8, ADSTRANS_SERVERONCHA, 1_000_000, 100_000
    )
    assert header.data_length == 40
    reply = codec.encode_add_device_notification_response(0, 1)
    assert codec.encode_response_frame(header, reply) == PYADS["add_device_notification.reply"]

    frame = PYADS["device_notification"]
    note_header, data = codec.decode_ams_packet(frame[6:])
    # Target = the client's address from the request, source = the address it called.
    assert note_header == AmsHeader(LOCAL, 30000, LOCAL, 851, 8, 4, 36, 0, 0)
    notification = codec.decode_device_notification(data)
    ((filetime, samples),) = notification.stamps
    assert samples == (NotificationSample(1, struct.pack("<d", 3.25)),)
    assert codec.encode_ams_frame(
        note_header, codec.encode_device_notification([(filetime, samples)])
    ) == (frame)

    header, request = _request("del_device_notification.request")
    assert request == DeleteDeviceNotificationRequest(1)
    reply = codec.encode_delete_device_notification_response(0)
    assert codec.encode_response_frame(header, reply) == PYADS["del_device_notification.reply"]


def test_captured_symbol_not_found() -> None:
    header, request = _request("missing.handle_request")
    assert request == ReadWriteRequest(ADSIGRP_SYM_HNDBYNAME, 0, 4, b"MAIN.nope\x00")
    reply = codec.encode_error_response(header.command_id, AdsErrorCode.SYMBOL_NOT_FOUND)
    assert codec.encode_response_frame(header, reply) == PYADS["missing.handle_reply"]


# =============================================================================================
# Round trips (property-based)
# =============================================================================================

u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFF_FFFF)
net_ids = st.binary(min_size=6, max_size=6).map(AmsNetId)
# Windows-1252 text without NUL: the characters a PLC name can carry.
plc_text = st.text(alphabet=st.characters(codec="cp1252", exclude_characters="\x00"), max_size=40)
headers = st.builds(AmsHeader, net_ids, u16, net_ids, u16, u16, u16, u32, u32, u32)


@FUZZ
@given(headers)
def test_ams_header_round_trip(header: AmsHeader) -> None:
    assert codec.decode_ams_header(codec.encode_ams_header(header)) == header
    assert str(AmsNetId.from_str(str(header.target_net_id))) == str(header.target_net_id)


@FUZZ
@given(
    st.lists(
        st.tuples(
            st.integers(0, 2**64 - 1),
            st.lists(st.tuples(u32, st.binary(max_size=16)).map(NotificationSample._make)),
        ).map(lambda t: NotificationStamp(t[0], tuple(t[1]))),
        max_size=4,
    )
)
def test_device_notification_round_trip(stamps: list[NotificationStamp]) -> None:
    decoded = codec.decode_device_notification(codec.encode_device_notification(stamps))
    assert decoded.stamps == tuple(stamps)


array_infos = st.lists(st.builds(ArrayInfo, st.integers(-(2**31), 2**31 - 1), u32), max_size=3).map(
    tuple
)
symbols = st.builds(
    AdsSymbolEntry,
    plc_text,
    plc_text,
    u32,
    u32,
    u32,
    u32,
    st.integers(0, 0xFFFF).map(lambda f: f & ~0x9008),  # no GUID/attribute/extended sections
    plc_text,
    array_infos,
)


@FUZZ
@given(st.lists(symbols, max_size=4))
def test_symbol_entries_round_trip(entries: list[AdsSymbolEntry]) -> None:
    assert codec.decode_symbol_upload(codec.encode_symbol_upload(entries)) == tuple(entries)


def _data_types(children: st.SearchStrategy[tuple[AdsDataTypeEntry, ...]]) -> st.SearchStrategy:
    return st.builds(
        AdsDataTypeEntry,
        name=plc_text,
        type_name=plc_text,
        size=u32,
        data_type=u32,
        flags=st.sampled_from([ADSDATATYPEFLAG_DATATYPE, ADSDATATYPEFLAG_DATAITEM, 0]),
        offset=u32,
        comment=plc_text,
        array_info=array_infos,
        sub_items=children,
    )


data_types = st.recursive(
    _data_types(st.just(())),
    lambda inner: _data_types(st.lists(inner, max_size=3).map(tuple)),
    max_leaves=8,
)


@FUZZ
@given(data_types)
def test_data_type_entries_round_trip(entry: AdsDataTypeEntry) -> None:
    raw = codec.encode_data_type_entry(entry)
    assert codec.decode_data_type_entry(raw) == (entry, len(raw))


@FUZZ
@given(
    st.lists(st.builds(SumReadItem, u32, u32, st.integers(0, 16)), min_size=1, max_size=8),
    st.data(),
)
def test_sum_read_round_trip(items: list[SumReadItem], data: st.DataObject) -> None:
    raw = b"".join(struct.pack("<III", *item) for item in items)
    assert codec.decode_sum_read_request(len(items), raw) == tuple(items)
    results = [data.draw(st.sampled_from([0, 0x710])) for _ in items]
    reply = codec.encode_sum_read_response(
        items, [(r, bytes(i.length)) for r, i in zip(results, items, strict=True)]
    )
    assert len(reply) == 4 * len(items) + sum(i.length for i in items)
    assert list(struct.unpack_from(f"<{len(items)}I", reply)) == results


# =============================================================================================
# Fuzzing: arbitrary bytes raise ProtocolError or nothing
# =============================================================================================


@FUZZ
@given(st.integers(-1, 12), st.binary(max_size=120))
def test_decode_request_raises_only_protocol_error(command: int, data: bytes) -> None:
    with contextlib.suppress(ProtocolError):
        codec.decode_request(command, data)


@FUZZ
@given(st.binary(max_size=80))
def test_header_decoders_raise_only_protocol_error(data: bytes) -> None:
    for decode in (codec.decode_ams_packet, codec.decode_ams_tcp_header, codec.decode_plc_string):
        with contextlib.suppress(ProtocolError):
            decode(data)


@FUZZ
@given(st.integers(-3, 600), st.binary(max_size=200))
def test_sum_decoders_raise_only_protocol_error(count: int, data: bytes) -> None:
    for decode in (
        codec.decode_sum_read_request,
        codec.decode_sum_write_request,
        codec.decode_sum_read_write_request,
    ):
        with contextlib.suppress(ProtocolError):
            decode(count, data)


VALID_BLOBS = [
    FPOS_SYMBOL_BYTES,
    ST_PAIR_BYTES,
    codec.encode_data_type_entry(E_MODE),
    NOTIFICATION_BYTES,
]


@FUZZ
@given(st.sampled_from(VALID_BLOBS), st.lists(st.tuples(st.integers(0, 200), st.integers(0, 255))))
def test_entry_decoders_survive_mutated_valid_input(
    blob: bytes, flips: list[tuple[int, int]]
) -> None:
    mutated = bytearray(blob)
    for index, value in flips:
        if index < len(mutated):
            mutated[index] = value
    for decode in (
        codec.decode_symbol_upload,
        codec.decode_data_type_upload,
        codec.decode_device_notification,
    ):
        with contextlib.suppress(ProtocolError):
            decode(bytes(mutated))


@FUZZ
@given(st.binary(max_size=200), st.integers(-2, 210))
def test_entry_decoders_raise_only_protocol_error(data: bytes, offset: int) -> None:
    for decode in (codec.decode_symbol_entry, codec.decode_data_type_entry):
        with contextlib.suppress(ProtocolError):
            decode(data, offset)
