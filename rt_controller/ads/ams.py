"""AMS/TCP and AMS headers, NetIds and whole frames: the one home of the frame layouts.

The 6-byte AMS/TCP prefix (command u16, length u32), the router control frames the server
answers (0x1000 port connect, 0x1002 get local NetId) and the 32-byte AMS header (target NetId,
target port, source NetId, source port, command id, state flags, data length, error code,
invoke id), as dataclasses for clarity and as raw-field functions for the server's fast paths
(:func:`unpack_ams_header`, :func:`encode_frame_head`, the ``encode_*_reply_frame`` family),
which build whole reply frames with one ``struct`` call. Pure: no I/O.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from rt_controller.ads.constants import ADSSTATEFLAG_REQRESP, STATE_FLAGS_RESPONSE, AmsTcpCommand
from rt_controller.ads.primitives import ReadableBuffer
from shared.errors import ProtocolError

__all__ = [
    "AMS_FRAME_HEAD_SIZE",
    "AMS_HEADER_SIZE",
    "AMS_TCP_HEADER_SIZE",
    "AmsHeader",
    "AmsNetId",
    "AmsTcpHeader",
    "decode_ams_header",
    "decode_ams_packet",
    "decode_ams_tcp_header",
    "decode_port_connect_request",
    "encode_ams_frame",
    "encode_ams_header",
    "encode_ams_tcp_frame",
    "encode_ams_tcp_header",
    "encode_data_reply_frame",
    "encode_frame_head",
    "encode_local_net_id_reply",
    "encode_port_connect_reply",
    "encode_reply_frame",
    "encode_response_frame",
    "encode_response_frame_with_data",
    "encode_result_reply_frame",
    "encode_state_reply_frame",
    "unpack_ams_header",
    "unpack_ams_tcp_header",
]

AMS_TCP_HEADER_SIZE = 6
AMS_HEADER_SIZE = 32
AMS_FRAME_HEAD_SIZE = AMS_TCP_HEADER_SIZE + AMS_HEADER_SIZE

_U32_U32 = struct.Struct("<II")
_AMS_TCP_HEADER = struct.Struct("<HI")
_U16 = struct.Struct("<H")
_PORT_CONNECT_REPLY = struct.Struct("<HI6sH")  # AMS/TCP prefix, NetId, port
_AMS_HEADER = struct.Struct("<6sH6sHHHIII")
_FRAME_HEAD = struct.Struct("<HI6sH6sHHHIII")
# Whole reply frames of the fast paths: frame head, then result (+ length, or + states).
_RESULT_REPLY = struct.Struct("<HI6sH6sHHHIIII")
_STATE_REPLY = struct.Struct("<HI6sH6sHHHIIIIHH")
_DATA_REPLY_HEAD = struct.Struct("<HI6sH6sHHHIIIII")
# Data replies up to this size are built by concatenation, larger ones by one copy.
_SMALL_REPLY = 1024


# ============================================================================================
# Addresses and headers
# ============================================================================================


@dataclass(frozen=True, slots=True)
class AmsNetId:
    """An AMS NetId: six octets, written ``a.b.c.d.e.f``.

    Parameters
    ----------
    raw : bytes
        The six octets as on the wire.
    """

    raw: bytes

    def __post_init__(self) -> None:
        if len(self.raw) != 6:
            raise ProtocolError(f"AMS NetId must be 6 bytes, got {len(self.raw)}")

    @classmethod
    def from_str(cls, text: str) -> AmsNetId:
        """Parse ``"127.0.0.1.1.1"``; raise :class:`ProtocolError` if it is not 6 octets."""
        parts = text.strip().split(".")
        try:
            octets = bytes(int(p, 10) for p in parts)
        except ValueError:
            octets = b""
        if len(parts) != 6 or len(octets) != 6:
            raise ProtocolError(
                f"invalid AMS NetId {text!r}: expected 6 dot-separated integers 0..255"
            )
        return cls(octets)

    def __str__(self) -> str:
        return ".".join(str(b) for b in self.raw)

    def encode(self) -> bytes:
        """The six octets as on the wire."""
        return self.raw


@dataclass(frozen=True, slots=True)
class AmsTcpHeader:
    """The 6-byte AMS/TCP prefix.

    Parameters
    ----------
    command : int
        0 for an AMS packet, else a router control frame (:class:`AmsTcpCommand`).
    length : int
        Bytes that follow this prefix (32 + ADS data length for an AMS packet).
    """

    command: int
    length: int


@dataclass(frozen=True, slots=True)
class AmsHeader:
    """The 32-byte AMS header.

    Parameters
    ----------
    target_net_id, source_net_id : AmsNetId
        Addressed device and sender.
    target_port, source_port : int
        AMS ports (e.g. 851 for the PLC; AdsLib clients use 30000+).
    command_id : int
        ADS command (:class:`AdsCommand`); kept as ``int`` so unknown ids still decode and can
        be answered with ``AdsErrorCode.UNKNOWN_COMMAND_ID``.
    state_flags : int
        0x0004 request, 0x0005 response (0x0040 would mark UDP).
    data_length : int
        Bytes of ADS data after the header.
    error_code : int
        AMS-level error (0 unless routing failed).
    invoke_id : int
        Chosen by the requester; echoed in the response.
    """

    target_net_id: AmsNetId
    target_port: int
    source_net_id: AmsNetId
    source_port: int
    command_id: int
    state_flags: int
    data_length: int
    error_code: int
    invoke_id: int

    @property
    def is_response(self) -> bool:
        """True if the state flags mark this packet as a response."""
        return bool(self.state_flags & ADSSTATEFLAG_REQRESP)

    def response(self, data_length: int, error_code: int = 0) -> AmsHeader:
        """Header answering this request: addresses swapped, same command and invoke id."""
        return AmsHeader(
            self.source_net_id,
            self.source_port,
            self.target_net_id,
            self.target_port,
            self.command_id,
            STATE_FLAGS_RESPONSE,
            data_length,
            error_code,
            self.invoke_id,
        )


def decode_ams_tcp_header(buf: ReadableBuffer, offset: int = 0) -> AmsTcpHeader:
    """Decode the 6-byte AMS/TCP prefix at ``offset``."""
    if len(buf) - offset < AMS_TCP_HEADER_SIZE:
        raise ProtocolError(
            f"AMS/TCP header needs 6 bytes (command u16, length u32), got {len(buf) - offset}"
        )
    command, length = _AMS_TCP_HEADER.unpack_from(buf, offset)
    return AmsTcpHeader(command, length)


def encode_ams_tcp_header(header: AmsTcpHeader) -> bytes:
    """Encode the 6-byte AMS/TCP prefix."""
    return _AMS_TCP_HEADER.pack(header.command, header.length)


def encode_ams_tcp_frame(command: int, payload: ReadableBuffer) -> bytes:
    """A whole AMS/TCP frame: prefix (``command``, ``len(payload)``) then ``payload``.

    For router control replies, e.g. ``AmsTcpCommand.PORT_CONNECT`` with NetId[6] + port u16.
    """
    return _AMS_TCP_HEADER.pack(command, len(payload)) + payload


def unpack_ams_tcp_header(buf: ReadableBuffer, offset: int = 0) -> tuple[int, int]:
    """``(command, length)`` of the AMS/TCP prefix at ``offset`` (at least 6 bytes there): the
    framer's and the protocol's raw-field path."""
    command, length = _AMS_TCP_HEADER.unpack_from(buf, offset)
    return command, length


def decode_port_connect_request(payload: ReadableBuffer) -> int:
    """The AMS port a 0x1000 port-connect frame asks for (u16; 0, or a payload shorter than 2
    bytes: any free port)."""
    return int(_U16.unpack_from(payload)[0]) if len(payload) >= 2 else 0


def encode_port_connect_reply(net_id: bytes, port: int) -> bytes:
    """The whole 0x1000 port-connect reply frame: the client's NetId (6 bytes) and AMS port."""
    return _PORT_CONNECT_REPLY.pack(AmsTcpCommand.PORT_CONNECT, 8, net_id, port)


def encode_local_net_id_reply(net_id: bytes) -> bytes:
    """The whole 0x1002 get-local-NetId reply frame: the router's (server's) NetId."""
    return _AMS_TCP_HEADER.pack(AmsTcpCommand.GET_LOCAL_NETID, len(net_id)) + net_id


def decode_ams_header(buf: ReadableBuffer, offset: int = 0) -> AmsHeader:
    """Decode the 32-byte AMS header at ``offset`` (bytes after it are not looked at)."""
    if len(buf) - offset < AMS_HEADER_SIZE:
        raise ProtocolError(f"AMS header needs 32 bytes, got {len(buf) - offset}")
    target, tport, source, sport, cmd, flags, dlen, err, invoke = _AMS_HEADER.unpack_from(
        buf, offset
    )
    return AmsHeader(
        AmsNetId(target), tport, AmsNetId(source), sport, cmd, flags, dlen, err, invoke
    )


def encode_ams_header(header: AmsHeader) -> bytes:
    """Encode the 32-byte AMS header."""
    return _AMS_HEADER.pack(
        header.target_net_id.raw,
        header.target_port,
        header.source_net_id.raw,
        header.source_port,
        header.command_id,
        header.state_flags,
        header.data_length,
        header.error_code,
        header.invoke_id,
    )


def decode_ams_packet(payload: ReadableBuffer) -> tuple[AmsHeader, memoryview]:
    """Split an AMS packet (the AMS/TCP payload of command 0) into header and ADS data.

    Parameters
    ----------
    payload : bytes-like
        AMS header followed by the ADS data, as yielded by the framer.

    Returns
    -------
    header : AmsHeader
    data : memoryview
        Zero-copy view of the ADS data; valid while ``payload`` is.

    Raises
    ------
    ProtocolError
        Shorter than 32 bytes, or ``data_length`` disagrees with the bytes that follow.
    """
    header = decode_ams_header(payload)
    actual = len(payload) - AMS_HEADER_SIZE
    if header.data_length != actual:
        raise ProtocolError(
            f"AMS header data_length is {header.data_length} but {actual} data bytes follow"
        )
    return header, memoryview(payload)[AMS_HEADER_SIZE:]


def encode_ams_frame(header: AmsHeader, data: ReadableBuffer = b"") -> bytes:
    """A whole wire frame: AMS/TCP prefix (command 0), ``header``, ``data``.

    Raises
    ------
    ProtocolError
        ``header.data_length`` is not ``len(data)``.
    """
    if header.data_length != len(data):
        raise ProtocolError(
            f"header.data_length is {header.data_length} but {len(data)} data bytes given"
        )
    return (
        _FRAME_HEAD.pack(
            AmsTcpCommand.AMS_CMD,
            AMS_HEADER_SIZE + len(data),
            header.target_net_id.raw,
            header.target_port,
            header.source_net_id.raw,
            header.source_port,
            header.command_id,
            header.state_flags,
            header.data_length,
            header.error_code,
            header.invoke_id,
        )
        + data
    )


def encode_response_frame(request: AmsHeader, data: ReadableBuffer, error_code: int = 0) -> bytes:
    """The whole wire frame answering ``request`` (the server's hot path).

    Addresses are swapped, command and invoke id echoed, state flags 0x0005. ``error_code``
    goes in the AMS header: keep it 0 for device errors (those belong in the ADS ``result``)
    and use it for routing errors (0x6) or an unknown command (0x8) with empty ``data``.
    """
    return (
        _FRAME_HEAD.pack(
            AmsTcpCommand.AMS_CMD,
            AMS_HEADER_SIZE + len(data),
            request.source_net_id.raw,
            request.source_port,
            request.target_net_id.raw,
            request.target_port,
            request.command_id,
            STATE_FLAGS_RESPONSE,
            len(data),
            error_code,
            request.invoke_id,
        )
        + data
    )


def encode_response_frame_with_data(
    request: AmsHeader, result: int, data: ReadableBuffer
) -> bytearray:
    """The whole wire frame of a Read / ReadWrite reply (result, length, data) in one copy.

    Equal to ``encode_response_frame(request, encode_read_response(result, data))`` but copies
    ``data`` once, straight into the frame: the server's path for block reads, where ``data``
    may be a view of the process image.
    """
    n = len(data)
    frame = bytearray(AMS_FRAME_HEAD_SIZE + 8 + n)
    _FRAME_HEAD.pack_into(
        frame,
        0,
        AmsTcpCommand.AMS_CMD,
        AMS_HEADER_SIZE + 8 + n,
        request.source_net_id.raw,
        request.source_port,
        request.target_net_id.raw,
        request.target_port,
        request.command_id,
        STATE_FLAGS_RESPONSE,
        8 + n,
        0,
        request.invoke_id,
    )
    _U32_U32.pack_into(frame, AMS_FRAME_HEAD_SIZE, result, n)
    frame[AMS_FRAME_HEAD_SIZE + 8 :] = data
    return frame


# --------------------------------------------------------------------------------------------
# Raw-field fast paths (no header objects)
# --------------------------------------------------------------------------------------------

AmsHeaderFields = tuple[bytes, int, bytes, int, int, int, int, int, int]
"""target NetId, target port, source NetId, source port, command, flags, data length, error
code, invoke id: the AMS header as :func:`unpack_ams_header` returns it."""


def unpack_ams_header(buf: ReadableBuffer) -> AmsHeaderFields:
    """The AMS header at the start of ``buf`` (at least 32 bytes) as a plain tuple."""
    return _AMS_HEADER.unpack_from(buf)


def encode_frame_head(
    target_net_id: bytes,
    target_port: int,
    source_net_id: bytes,
    source_port: int,
    command_id: int,
    state_flags: int,
    data_length: int,
    invoke_id: int,
    error_code: int = 0,
) -> bytes:
    """AMS/TCP prefix (command 0) and AMS header of a frame carrying ``data_length`` bytes."""
    return _FRAME_HEAD.pack(
        AmsTcpCommand.AMS_CMD, AMS_HEADER_SIZE + data_length, target_net_id, target_port,
        source_net_id, source_port, command_id, state_flags, data_length, error_code, invoke_id,
    )  # fmt: skip


def encode_reply_frame(
    request_target: bytes,
    request_target_port: int,
    request_source: bytes,
    request_source_port: int,
    command_id: int,
    invoke_id: int,
    data: ReadableBuffer,
) -> bytes:
    """The response frame to a request given by its raw address fields, carrying ``data``.

    Addresses are swapped (the reply goes to the request's source), flags 0x0005."""
    head = _FRAME_HEAD.pack(
        AmsTcpCommand.AMS_CMD, AMS_HEADER_SIZE + len(data), request_source, request_source_port,
        request_target, request_target_port, command_id, STATE_FLAGS_RESPONSE, len(data), 0,
        invoke_id,
    )  # fmt: skip
    return head + data


def encode_result_reply_frame(
    request_target: bytes,
    request_target_port: int,
    request_source: bytes,
    request_source_port: int,
    command_id: int,
    invoke_id: int,
    result: int,
) -> bytes:
    """The response frame whose data is one u32 result (Write, WriteControl, ...)."""
    return _RESULT_REPLY.pack(
        AmsTcpCommand.AMS_CMD, AMS_HEADER_SIZE + 4, request_source, request_source_port,
        request_target, request_target_port, command_id, STATE_FLAGS_RESPONSE, 4, 0, invoke_id,
        result,
    )  # fmt: skip


def encode_state_reply_frame(
    request_target: bytes,
    request_target_port: int,
    request_source: bytes,
    request_source_port: int,
    command_id: int,
    invoke_id: int,
    result: int,
    ads_state: int,
    device_state: int,
) -> bytes:
    """The ReadState response frame: result u32, adsState u16, deviceState u16."""
    return _STATE_REPLY.pack(
        AmsTcpCommand.AMS_CMD, AMS_HEADER_SIZE + 8, request_source, request_source_port,
        request_target, request_target_port, command_id, STATE_FLAGS_RESPONSE, 8, 0, invoke_id,
        result, ads_state, device_state,
    )  # fmt: skip


def encode_data_reply_frame(
    request_target: bytes,
    request_target_port: int,
    request_source: bytes,
    request_source_port: int,
    command_id: int,
    invoke_id: int,
    result: int,
    data: ReadableBuffer,
) -> bytes | bytearray:
    """The Read / ReadWrite response frame: result u32, length u32, ``data`` (none unless
    ``result`` is 0). ``data`` may be a view of the process image: it is copied once."""
    n = len(data) if result == 0 else 0
    fields = (
        AmsTcpCommand.AMS_CMD, AMS_HEADER_SIZE + 8 + n, request_source, request_source_port,
        request_target, request_target_port, command_id, STATE_FLAGS_RESPONSE, 8 + n, 0,
        invoke_id, result, n,
    )  # fmt: skip
    if n <= _SMALL_REPLY:
        head = _DATA_REPLY_HEAD.pack(*fields)
        return head + data if n else head
    out = bytearray(_DATA_REPLY_HEAD.size + n)
    _DATA_REPLY_HEAD.pack_into(out, 0, *fields)
    out[_DATA_REPLY_HEAD.size :] = data
    return out
