"""ADS command payloads: requests (client -> server) decoded into frozen dataclasses,
responses (server -> client) encoded, and DeviceNotification streams with FILETIME stamps.

Every decoder raises only :class:`~shared.errors.ProtocolError`; ``result`` fields are ADS
return codes. Pure: no I/O.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple, TypeAlias

from rt_controller.ads.ams import encode_frame_head
from rt_controller.ads.constants import STATE_FLAGS_REQUEST, AdsCommand
from rt_controller.ads.primitives import ReadableBuffer, encode_text, expect_min, expect_size
from shared.errors import ProtocolError

__all__ = [
    "DEVICE_DATA_SIZE",
    "FILETIME_UNIX_EPOCH",
    "SYSTEM_STATE_EX_SIZE",
    "AddDeviceNotificationRequest",
    "AdsRequest",
    "DeleteDeviceNotificationRequest",
    "DeviceNotification",
    "NotificationSample",
    "NotificationStamp",
    "ReadDeviceInfoRequest",
    "ReadRequest",
    "ReadStateRequest",
    "ReadWriteRequest",
    "WriteControlRequest",
    "WriteRequest",
    "decode_add_device_notification_request",
    "decode_delete_device_notification_request",
    "decode_device_notification",
    "decode_read_device_info_request",
    "decode_read_request",
    "decode_read_state_request",
    "decode_read_write_request",
    "decode_request",
    "decode_write_control_request",
    "decode_write_request",
    "encode_add_device_notification_response",
    "encode_delete_device_notification_response",
    "encode_device_data",
    "encode_device_notification",
    "encode_device_notification_frame",
    "encode_error_response",
    "encode_read_device_info_response",
    "encode_read_response",
    "encode_read_state_response",
    "encode_read_write_response",
    "encode_system_state_ex",
    "encode_write_control_response",
    "encode_write_response",
    "filetime_from_unix_ns",
    "unix_ns_from_filetime",
    "unpack_index_head",
    "unpack_read_write_head",
]

#: FILETIME (100 ns ticks since 1601-01-01 UTC) of the Unix epoch.
FILETIME_UNIX_EPOCH = 116_444_736_000_000_000

_DEVICE_NAME_SIZE = 16
_NOTIFICATION_RESERVED_SIZE = 16

_U32 = struct.Struct("<I")
_IG_IO_LEN = struct.Struct("<III")
_IG_IO_RLEN_WLEN = struct.Struct("<IIII")
_WRITE_CONTROL_HEAD = struct.Struct("<HHI")
_ADD_NOTIFICATION = struct.Struct("<IIIIII")
_U32_U32 = struct.Struct("<II")
_READ_STATE_REPLY = struct.Struct("<IHH")
_DEVICE_INFO_REPLY = struct.Struct("<IBBH16s")
_STAMP_HEAD = struct.Struct("<QI")
_DEVICE_DATA = struct.Struct("<HH")
# adsState, deviceState, restartIndex, version, revision, build, platform, osType, flags, spare
_SYSTEM_STATE_EX = struct.Struct("<HHHBBHBBHH")

#: Bytes of index group 0xF100 (device data): adsState u16 at 0, deviceState u16 at 2.
DEVICE_DATA_SIZE = _DEVICE_DATA.size
#: Bytes of the extended system state (port 10000, index group 0xF0, offset 0).
SYSTEM_STATE_EX_SIZE = _SYSTEM_STATE_EX.size

# Shared immutable replies: the common "OK" answers allocate nothing.
_RESULT_OK = _U32.pack(0)
_READ_OK_EMPTY = _U32_U32.pack(0, 0)


# ============================================================================================
# Requests (client -> server)
# ============================================================================================


@dataclass(frozen=True, slots=True)
class ReadDeviceInfoRequest:
    """Command 1: no payload."""


@dataclass(frozen=True, slots=True)
class ReadRequest:
    """Command 2: read ``length`` bytes at (``index_group``, ``index_offset``)."""

    index_group: int
    index_offset: int
    length: int


@dataclass(frozen=True, slots=True)
class WriteRequest:
    """Command 3: write ``data`` at (``index_group``, ``index_offset``)."""

    index_group: int
    index_offset: int
    data: bytes


@dataclass(frozen=True, slots=True)
class ReadStateRequest:
    """Command 4: no payload."""


@dataclass(frozen=True, slots=True)
class WriteControlRequest:
    """Command 5: request ADS state ``ads_state`` / device state, with optional ``data``."""

    ads_state: int
    device_state: int
    data: bytes


@dataclass(frozen=True, slots=True)
class AddDeviceNotificationRequest:
    """Command 6: subscribe to ``length`` bytes at (``index_group``, ``index_offset``).

    ``trans_mode`` is ``ADSTRANS_SERVERCYCLE`` (3) or ``ADSTRANS_SERVERONCHA`` (4); the two
    times are in 100 ns units as on the wire (pyads and ads-client send ms x 10 000).
    """

    index_group: int
    index_offset: int
    length: int
    trans_mode: int
    max_delay_100ns: int
    cycle_time_100ns: int


@dataclass(frozen=True, slots=True)
class DeleteDeviceNotificationRequest:
    """Command 7: cancel the notification ``handle``."""

    handle: int


class NotificationSample(NamedTuple):
    """One sample of a device notification: ``data`` of notification ``handle``."""

    handle: int
    data: bytes


class NotificationStamp(NamedTuple):
    """Samples taken at one instant, ``filetime`` in 100 ns ticks since 1601 UTC."""

    filetime: int
    samples: Sequence[tuple[int, bytes]]


@dataclass(frozen=True, slots=True)
class DeviceNotification:
    """Command 8 (server -> client, never answered): the decoded stamp list."""

    stamps: tuple[NotificationStamp, ...]


@dataclass(frozen=True, slots=True)
class ReadWriteRequest:
    """Command 9: write ``data`` then read up to ``read_length`` bytes.

    ``read_length == 0xFFFFFFFF`` means "natural size" (ads-client for 0xF003/0xF009/...).
    """

    index_group: int
    index_offset: int
    read_length: int
    data: bytes


AdsRequest: TypeAlias = (
    ReadDeviceInfoRequest
    | ReadRequest
    | WriteRequest
    | ReadStateRequest
    | WriteControlRequest
    | AddDeviceNotificationRequest
    | DeleteDeviceNotificationRequest
    | DeviceNotification
    | ReadWriteRequest
)

_READ_DEVICE_INFO_REQUEST = ReadDeviceInfoRequest()
_READ_STATE_REQUEST = ReadStateRequest()


def decode_read_device_info_request(data: ReadableBuffer) -> ReadDeviceInfoRequest:
    """Decode command 1 (empty payload)."""
    expect_size("ReadDeviceInfo request", data, 0, "no payload")
    return _READ_DEVICE_INFO_REQUEST


def decode_read_request(data: ReadableBuffer) -> ReadRequest:
    """Decode command 2: index_group u32, index_offset u32, length u32."""
    expect_size("Read request", data, 12, "index_group, index_offset, length")
    return ReadRequest(*_IG_IO_LEN.unpack_from(data))


def decode_write_request(data: ReadableBuffer) -> WriteRequest:
    """Decode command 3: index_group u32, index_offset u32, length u32, data[length]."""
    expect_min("Write request", data, 12, "index_group, index_offset, length")
    group, offset, length = _IG_IO_LEN.unpack_from(data)
    if length != len(data) - 12:
        raise ProtocolError(
            f"Write request: length field is {length} but {len(data) - 12} data bytes follow"
        )
    return WriteRequest(group, offset, bytes(data[12:]))


def decode_read_state_request(data: ReadableBuffer) -> ReadStateRequest:
    """Decode command 4 (empty payload)."""
    expect_size("ReadState request", data, 0, "no payload")
    return _READ_STATE_REQUEST


def decode_write_control_request(data: ReadableBuffer) -> WriteControlRequest:
    """Decode command 5: ads_state u16, device_state u16, length u32, data[length]."""
    expect_min("WriteControl request", data, 8, "ads_state, device_state, length")
    ads_state, device_state, length = _WRITE_CONTROL_HEAD.unpack_from(data)
    if length != len(data) - 8:
        raise ProtocolError(
            f"WriteControl request: length field is {length} but {len(data) - 8} data bytes follow"
        )
    return WriteControlRequest(ads_state, device_state, bytes(data[8:]))


def decode_add_device_notification_request(data: ReadableBuffer) -> AddDeviceNotificationRequest:
    """Decode command 6: ig, io, length, trans_mode, max_delay, cycle_time (u32 each).

    The 16 reserved bytes that pyads and ads-client append are accepted but not required.
    """
    expect_min(
        "AddDeviceNotification request",
        data,
        24,
        "index_group, index_offset, length, trans_mode, max_delay, cycle_time",
    )
    if len(data) > 24 + _NOTIFICATION_RESERVED_SIZE:
        raise ProtocolError(
            f"AddDeviceNotification request: payload is {len(data)} bytes, at most 40 allowed "
            "(24 bytes of fields + 16 reserved)"
        )
    return AddDeviceNotificationRequest(*_ADD_NOTIFICATION.unpack_from(data))


def decode_delete_device_notification_request(
    data: ReadableBuffer,
) -> DeleteDeviceNotificationRequest:
    """Decode command 7: handle u32."""
    expect_size("DeleteDeviceNotification request", data, 4, "handle")
    return DeleteDeviceNotificationRequest(_U32.unpack_from(data)[0])


def decode_read_write_request(data: ReadableBuffer) -> ReadWriteRequest:
    """Decode command 9: ig u32, io u32, read_length u32, write_length u32, data[write_length]."""
    expect_min(
        "ReadWrite request", data, 16, "index_group, index_offset, read_length, write_length"
    )
    group, offset, read_length, write_length = _IG_IO_RLEN_WLEN.unpack_from(data)
    if write_length != len(data) - 16:
        raise ProtocolError(
            f"ReadWrite request: write_length field is {write_length} but {len(data) - 16} "
            "data bytes follow"
        )
    return ReadWriteRequest(group, offset, read_length, bytes(data[16:]))


def decode_device_notification(data: ReadableBuffer) -> DeviceNotification:
    """Decode command 8: length u32, stamps u32, per stamp FILETIME u64 + samples u32, ...

    ``length`` must count the bytes after itself (AdsLib's convention).
    """
    what = "DeviceNotification"
    expect_min(what, data, 8, "length, stamps")
    length, n_stamps = _U32_U32.unpack_from(data)
    if length != len(data) - 4:
        raise ProtocolError(f"{what}: length field is {length} but {len(data) - 4} bytes follow")
    pos = 8
    end = len(data)
    stamps = []
    for i in range(n_stamps):
        if end - pos < 12:
            raise ProtocolError(f"{what}: stamp {i} header (filetime, samples) truncated")
        filetime, n_samples = _STAMP_HEAD.unpack_from(data, pos)
        pos += 12
        samples = []
        for j in range(n_samples):
            if end - pos < 8:
                raise ProtocolError(f"{what}: stamp {i} sample {j} header (handle, size) truncated")
            handle, size = _U32_U32.unpack_from(data, pos)
            pos += 8
            if size > end - pos:
                raise ProtocolError(
                    f"{what}: stamp {i} sample {j} size is {size} but {end - pos} bytes remain"
                )
            samples.append(NotificationSample(handle, bytes(data[pos : pos + size])))
            pos += size
        stamps.append(NotificationStamp(filetime, tuple(samples)))
    if pos != end:
        raise ProtocolError(f"{what}: {end - pos} trailing bytes after {n_stamps} stamps")
    return DeviceNotification(tuple(stamps))


_REQUEST_DECODERS: dict[int, Callable[[ReadableBuffer], AdsRequest]] = {
    AdsCommand.READ_DEVICE_INFO: decode_read_device_info_request,
    AdsCommand.READ: decode_read_request,
    AdsCommand.WRITE: decode_write_request,
    AdsCommand.READ_STATE: decode_read_state_request,
    AdsCommand.WRITE_CONTROL: decode_write_control_request,
    AdsCommand.ADD_DEVICE_NOTIFICATION: decode_add_device_notification_request,
    AdsCommand.DELETE_DEVICE_NOTIFICATION: decode_delete_device_notification_request,
    AdsCommand.DEVICE_NOTIFICATION: decode_device_notification,
    AdsCommand.READ_WRITE: decode_read_write_request,
}


def decode_request(command_id: int, data: ReadableBuffer) -> AdsRequest:
    """Decode the ADS data of a request with ADS command ``command_id`` (1..9).

    Raises
    ------
    ProtocolError
        Unknown command id (check ``command_id in AdsCommand`` first to answer 0x8), or a
        payload that does not match the command's layout.
    """
    decoder = _REQUEST_DECODERS.get(command_id)
    if decoder is None:
        raise ProtocolError(f"unknown ADS command id {command_id}")
    return decoder(data)


# ============================================================================================
# Responses (server -> client)
# ============================================================================================


def encode_read_device_info_response(
    result: int, major: int, minor: int, build: int, name: str
) -> bytes:
    """Command 1 reply: result u32, major u8, minor u8, build u16, name char[16].

    ``name`` (at most 15 characters, so it stays NUL-terminated) is NUL-padded to 16 bytes.
    """
    raw = encode_text("device name", name)
    if len(raw) >= _DEVICE_NAME_SIZE:
        raise ProtocolError(f"device name {name!r} is {len(raw)} bytes, at most 15 allowed")
    return _DEVICE_INFO_REPLY.pack(result, major, minor, build, raw)


def encode_read_response(result: int, data: ReadableBuffer = b"") -> bytes:
    """Command 2 reply: result u32, length u32, data. On error pass ``data=b""``."""
    if not data and result == 0:
        return _READ_OK_EMPTY
    return _U32_U32.pack(result, len(data)) + data


def encode_write_response(result: int) -> bytes:
    """Command 3 reply: result u32."""
    return _RESULT_OK if result == 0 else _U32.pack(result)


def encode_read_state_response(result: int, ads_state: int, device_state: int) -> bytes:
    """Command 4 reply: result u32, ads_state u16 (5 = RUN), device_state u16."""
    return _READ_STATE_REPLY.pack(result, ads_state, device_state)


def encode_write_control_response(result: int) -> bytes:
    """Command 5 reply: result u32."""
    return _RESULT_OK if result == 0 else _U32.pack(result)


def encode_add_device_notification_response(result: int, handle: int) -> bytes:
    """Command 6 reply: result u32, handle u32 (pass 0 as handle on error)."""
    return _U32_U32.pack(result, handle)


def encode_delete_device_notification_response(result: int) -> bytes:
    """Command 7 reply: result u32."""
    return _RESULT_OK if result == 0 else _U32.pack(result)


def encode_read_write_response(result: int, data: ReadableBuffer = b"") -> bytes:
    """Command 9 reply: result u32, length u32, data. Never longer than the request's rlen."""
    if not data and result == 0:
        return _READ_OK_EMPTY
    return _U32_U32.pack(result, len(data)) + data


def encode_device_data(ads_state: int, device_state: int) -> bytes:
    """Index group 0xF100 (device data, what ``ADSIOFFS_DEVDATA_*`` index): adsState u16,
    deviceState u16; a Read of it answers a slice of these ``DEVICE_DATA_SIZE`` bytes."""
    return _DEVICE_DATA.pack(ads_state, device_state)


def encode_system_state_ex(
    ads_state: int,
    device_state: int,
    version: tuple[int, int, int],
    *,
    restart_index: int = 0,
    platform: int = 0,
    os_type: int = 0,
    flags: int = 0,
) -> bytes:
    """The extended TwinCAT system state (port 10000, Read of index group 0xF0, offset 0, what
    ads-client's ``readTcSystemExtendedState`` asks): adsState u16, deviceState u16,
    restartIndex u16, version u8, revision u8, build u16, platform u8, osType u8, flags u16,
    reserved u16 (``SYSTEM_STATE_EX_SIZE`` bytes)."""
    major, minor, build = version
    return _SYSTEM_STATE_EX.pack(
        ads_state, device_state, restart_index, major, minor, build, platform, os_type, flags, 0
    )


def encode_error_response(command_id: int, result: int) -> bytes:
    """The ADS data of a failed reply to ``command_id``, with ``result`` in the result field.

    The shape is the command's normal reply with zeroed fields (Read/ReadWrite carry
    ``length = 0``), so any client can parse it. The AMS header error stays 0.

    Raises
    ------
    ProtocolError
        ``command_id`` is DeviceNotification (never answered) or unknown; answer an unknown
        command with :func:`encode_response_frame` and ``error_code=0x8`` instead.
    """
    if command_id in (AdsCommand.READ, AdsCommand.READ_WRITE, AdsCommand.ADD_DEVICE_NOTIFICATION):
        return _U32_U32.pack(result, 0)
    if command_id in (
        AdsCommand.WRITE,
        AdsCommand.WRITE_CONTROL,
        AdsCommand.DELETE_DEVICE_NOTIFICATION,
    ):
        return _U32.pack(result)
    if command_id == AdsCommand.READ_STATE:
        return _READ_STATE_REPLY.pack(result, 0, 0)
    if command_id == AdsCommand.READ_DEVICE_INFO:
        return _DEVICE_INFO_REPLY.pack(result, 0, 0, 0, b"")
    raise ProtocolError(f"ADS command {command_id} has no reply payload")


def filetime_from_unix_ns(unix_ns: int) -> int:
    """FILETIME (100 ns ticks since 1601-01-01 UTC) of a Unix time in ns (``time.time_ns()``)."""
    return FILETIME_UNIX_EPOCH + unix_ns // 100


def unix_ns_from_filetime(filetime: int) -> int:
    """Unix time in ns of a FILETIME; inverse of :func:`filetime_from_unix_ns` to 100 ns."""
    return (filetime - FILETIME_UNIX_EPOCH) * 100


def encode_device_notification(
    stamps: Sequence[NotificationStamp | tuple[int, Sequence[tuple[int, bytes]]]],
) -> bytes:
    """Command 8 payload (server -> client) from ``(filetime, ((handle, data), ...))`` stamps.

    Layout: length u32 (bytes after this field), stamps u32, per stamp FILETIME u64 +
    samples u32, per sample handle u32 + size u32 + data. Plain tuples are accepted so a cyclic
    notifier need not build dataclasses. Each sample's size must equal the length the client
    asked for in AddDeviceNotification (AdsLib drops other sizes); that is the caller's job.
    """
    parts: list[bytes] = [b""]
    size = 4  # the stamp count after the length field
    for filetime, samples in stamps:
        parts.append(_STAMP_HEAD.pack(filetime, len(samples)))
        size += 12
        for handle, data in samples:
            parts.append(_U32_U32.pack(handle, len(data)))
            parts.append(data)
            size += 8 + len(data)
    parts[0] = _U32_U32.pack(size, len(stamps))
    return b"".join(parts)


def encode_device_notification_frame(
    target_net_id: bytes,
    target_port: int,
    source_net_id: bytes,
    source_port: int,
    filetime: int,
    samples: Sequence[tuple[int, ReadableBuffer]],
    invoke_id: int = 0,
) -> bytes:
    """A whole DeviceNotification wire frame (server -> client) holding one stamp.

    Parameters
    ----------
    target_net_id, target_port : bytes, int
        The client's NetId (6 raw octets) and AMS port, i.e. the *source* of its
        AddDeviceNotification request.
    source_net_id, source_port : bytes, int
        The address the client addressed (e.g. the server's NetId and 851): AdsLib files
        notifications under it.
    filetime : int
        Stamp time, 100 ns ticks since 1601-01-01 UTC.
    samples : sequence of (handle, data)
        Each ``data`` exactly as long as the client requested.
    invoke_id : int
        Free; 0.
    """
    size = 16  # length field, stamp count, stamp header (filetime u64 + samples u32) minus 4
    for _, data in samples:
        size += 8 + len(data)
    parts: list[ReadableBuffer] = [
        encode_frame_head(
            target_net_id,
            target_port,
            source_net_id,
            source_port,
            AdsCommand.DEVICE_NOTIFICATION,
            STATE_FLAGS_REQUEST,
            4 + size,
            invoke_id,
        ),
        _U32_U32.pack(size, 1),
        _STAMP_HEAD.pack(filetime, len(samples)),
    ]
    for handle, data in samples:
        parts.append(_U32_U32.pack(handle, len(data)))
        parts.append(data)
    return b"".join(parts)


def unpack_index_head(buf: ReadableBuffer, offset: int) -> tuple[int, int, int]:
    """(index group, index offset, length) of a Read or Write request at ``buf[offset:]``, as a
    plain tuple for the server's fast path (the caller checks there are 12 bytes)."""
    return _IG_IO_LEN.unpack_from(buf, offset)


def unpack_read_write_head(buf: ReadableBuffer, offset: int) -> tuple[int, int, int, int]:
    """(index group, index offset, read length, write length) of a ReadWrite request at
    ``buf[offset:]``, as a plain tuple (the caller checks there are 16 bytes)."""
    return _IG_IO_RLEN_WLEN.unpack_from(buf, offset)
