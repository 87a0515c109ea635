"""Maps decoded ADS requests onto the symbol table, the process image and the notifier.

:meth:`Dispatcher.handle_packet` is a function from (connection state, AMS packet) to the
whole reply frame (or None: DeviceNotifications and responses are not answered). It does no
I/O, so it is tested without sockets; it never raises: every failure is an ADS return code
(a handler bug answers 0x700 and is logged, rate-limited).

Routing by AMS target port: 851 (``PORT_TC3PLC1``) is the PLC runtime with the contract's
symbols; 10000 (``PORT_SYSTEMSERVICE``) answers ReadState (RUN), ReadDeviceInfo and the
extended system state (Read IG 0xF0, IO 0, 16 bytes) that ads-client polls; any other port
answers 0x6 (target port not found) in the AMS header. A request addressed to another AMS
NetId than the server's answers 0x7 (target machine not found, what a TwinCAT router answers
for a NetId it has no route to) in the AMS header. A request whose source NetId is not in the
allow-list answers 0x6 the same way. An unknown ADS command answers 0x8 in the AMS header; a
payload that does not match its command's layout answers 0x705 in the result.

Replies are bounded before they are built: one longer than ``max_reply_bytes`` answers 0x705
(sum reads are checked from their entries' lengths, before anything is allocated); one longer
than ``LARGE_REPLY_BYTES`` is built only if ``reply_room(size)`` says the server's output
budget has room for it, else it answers 0x707 (device not ready: retry).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TypeAlias

from rt_controller.ads.codec import (
    AMS_HEADER_SIZE,
    DEVICE_DATA_SIZE,
    AmsHeader,
    ReadableBuffer,
    SumReadWriteReply,
    decode_add_device_notification_request,
    decode_ams_header,
    decode_delete_device_notification_request,
    decode_read_request,
    decode_read_write_request,
    decode_sum_read_request,
    decode_sum_read_write_request,
    decode_sum_write_request,
    decode_write_control_request,
    decode_write_request,
    encode_add_device_notification_response,
    encode_data_reply_frame,
    encode_delete_device_notification_response,
    encode_device_data,
    encode_error_response,
    encode_read_device_info_response,
    encode_read_state_response,
    encode_reply_frame,
    encode_response_frame,
    encode_response_frame_with_data,
    encode_result_reply_frame,
    encode_state_reply_frame,
    encode_sum_read_response,
    encode_sum_write_response,
    encode_system_state_ex,
    encode_write_control_response,
    encode_write_response,
    sum_read_response_size,
    unpack_ams_header,
    unpack_index_head,
    unpack_read_write_head,
)
from rt_controller.ads.constants import (
    ADSIGRP_DEVICE_DATA,
    ADSIGRP_SUMUP_READ,
    ADSIGRP_SUMUP_READWRITE,
    ADSIGRP_SUMUP_WRITE,
    ADSIGRP_SYM_VALBYHND,
    ADSIGRP_SYM_VERSION,
    ADSSTATEFLAG_REQRESP,
    MAX_ADS_SUB_COMMANDS,
    PORT_SYSTEMSERVICE,
    PORT_TC3PLC1,
    AdsCommand,
    AdsErrorCode,
    AdsState,
)
from rt_controller.ads.notifications import ClientNotifications, Notifier
from rt_controller.ads.symbols import DEFAULT_MAX_HANDLES, SYMBOL_VERSION, HandleTable, PlcMemory
from rt_controller.image import SERVER_HEARTBEAT_OFFSET
from shared.ads_contract import INDEXGROUP_DATA
from shared.errors import ProtocolError

__all__ = [
    "DEFAULT_MAX_REPLY_BYTES",
    "DEVICE_NAME",
    "DEVICE_VERSION",
    "INDEX_GROUP_SYSTEM_STATE_EX",
    "LARGE_REPLY_BYTES",
    "ConnectionState",
    "Dispatcher",
    "RateLimitedLog",
]

log = logging.getLogger(__name__)

#: ReadDeviceInfo name (at most 15 characters) and version (major, minor, build).
DEVICE_NAME = "contour-twin rt"
DEVICE_VERSION = (0, 1, 0)
SYSTEM_DEVICE_NAME = "contour-twin"
#: AMS port 10000: extended TwinCAT system state (ads-client ``readTcSystemExtendedState``).
INDEX_GROUP_SYSTEM_STATE_EX = 0xF0
#: Default for ``max_reply_bytes``: room for a read of the whole process image (1.70 MB).
DEFAULT_MAX_REPLY_BYTES = 2 << 20
#: Replies longer than this ask the server's output budget first (``reply_room``).
LARGE_REPLY_BYTES = 64 << 10

_E = AdsErrorCode
_OK = int(_E.NO_ERROR)
_BAD_SIZE = int(_E.INVALID_SIZE)
_BAD_GROUP = int(_E.INVALID_INDEX_GROUP)
_BAD_OFFSET = int(_E.INVALID_INDEX_OFFSET)
_UNSUPPORTED = int(_E.SERVICE_NOT_SUPPORTED)
_NOT_FOUND = int(_E.SYMBOL_NOT_FOUND)
_BAD_PARAMETER = int(_E.INVALID_PARAMETER)
_DEVICE_ERROR = int(_E.DEVICE_ERROR)
_NO_PORT = int(_E.TARGET_PORT_NOT_FOUND)
_NO_ROUTE = int(_E.TARGET_MACHINE_NOT_FOUND)
_NOT_READY = int(_E.NOT_READY)
_UNKNOWN_COMMAND = int(_E.UNKNOWN_COMMAND_ID)
_BAD_AMS_LENGTH = int(_E.INVALID_AMS_LENGTH)

_READ = int(AdsCommand.READ)
_WRITE = int(AdsCommand.WRITE)
_READ_WRITE = int(AdsCommand.READ_WRITE)
_READ_STATE = int(AdsCommand.READ_STATE)
_READ_DEVICE_INFO = int(AdsCommand.READ_DEVICE_INFO)
# Reads of plain PLC memory up to this size are answered straight from the image.
_FAST_READ_BYTES = 1024
_EMPTY = b""
_Handler: TypeAlias = Callable[["ConnectionState", AmsHeader, ReadableBuffer], bytes | bytearray]
_SUM_GROUPS = (ADSIGRP_SUMUP_READ, ADSIGRP_SUMUP_WRITE, ADSIGRP_SUMUP_READWRITE)


class RateLimitedLog:
    """Logs a message at most once per ``interval_s`` per key, counting what it held back."""

    __slots__ = ("_clock", "_interval_s", "_last", "_logger", "_suppressed")

    def __init__(
        self,
        logger: logging.Logger,
        interval_s: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._logger = logger
        self._interval_s = interval_s
        self._clock = clock
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def __call__(
        self, level: int, key: str, msg: str, *args: object, exc_info: bool = False
    ) -> None:
        now = self._clock()
        last = self._last.get(key)
        if last is not None and now - last < self._interval_s:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        if len(self._last) > 1024:  # keys are bounded by code paths, but stay bounded anyway
            self._last.clear()
        self._last[key] = now
        held = self._suppressed.pop(key, 0)
        if held:
            msg += " (%d similar messages suppressed)"
            args = (*args, held)
        self._logger.log(level, msg, *args, exc_info=exc_info)


@dataclass(slots=True)
class ConnectionState:
    """What the server keeps per TCP connection: its symbol handles and notifications.

    Parameters
    ----------
    peer : str
        ``host:port`` of the client, for log lines.
    handles : HandleTable
    notifications : ClientNotifications
    """

    peer: str
    handles: HandleTable
    notifications: ClientNotifications

    def close(self) -> None:
        """Free the connection's handles and notifications (on disconnect)."""
        self.handles.clear()
        self.notifications.close()


class Dispatcher:
    """Answers AMS packets for the PLC (port 851) and the system service (port 10000).

    Parameters
    ----------
    memory : PlcMemory
        Symbol table bound to the process image.
    notifier : Notifier
        The server's notifier (new connections get their notification set from it).
    allowed_net_ids : iterable of bytes
        Raw 6-byte source NetIds allowed to send requests; empty = all.
    max_handles_per_client, max_notifications_per_client : int
        Per-connection limits (0x716 beyond).
    max_sum_commands : int
        Most sub-commands in one sum request (0xF080-0xF082), Beckhoff: 500.
    net_id : bytes or None
        The server's raw 6-byte AMS NetId: requests addressed elsewhere answer 0x7. None
        accepts any target NetId.
    max_reply_bytes : int
        Longest reply data (result and length fields excluded); longer answers 0x705.
    reply_room : callable or None
        ``reply_room(size)``: True if the server's output budget can take a reply of
        ``size`` bytes now (asked for replies over ``LARGE_REPLY_BYTES``); False answers
        0x707. None: always room.
    clock_ns : callable
        Monotonic ns for the server heartbeat in the image header.
    """

    def __init__(
        self,
        memory: PlcMemory,
        notifier: Notifier,
        *,
        allowed_net_ids: Iterable[bytes] = (),
        max_handles_per_client: int = DEFAULT_MAX_HANDLES,
        max_notifications_per_client: int = 550,
        max_sum_commands: int = MAX_ADS_SUB_COMMANDS,
        net_id: bytes | None = None,
        max_reply_bytes: int = DEFAULT_MAX_REPLY_BYTES,
        reply_room: Callable[[int], bool] | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.memory = memory
        self.notifier = notifier
        self.net_id = net_id
        self.max_reply_bytes = max_reply_bytes
        self._reply_room = reply_room
        self.allowed_net_ids = frozenset(allowed_net_ids)
        self.max_handles_per_client = max_handles_per_client
        self.max_notifications_per_client = max_notifications_per_client
        self.max_sum_commands = max_sum_commands
        self._clock_ns = clock_ns
        self._image = memory.image
        self._mem = memory.image.image
        self._image_size = memory.table.image_size
        self._status_start, self._status_end = memory.status_range
        self._stamp_heartbeat = memory.image.u64_setter(SERVER_HEARTBEAT_OFFSET)
        self.ads_state = int(AdsState.RUN)
        self.device_state = 0
        self.log = RateLimitedLog(log)
        major, minor, build = DEVICE_VERSION
        self._device_info = encode_read_device_info_response(_OK, major, minor, build, DEVICE_NAME)
        self._plc: dict[int, _Handler] = {
            AdsCommand.READ_DEVICE_INFO: self._read_device_info,
            AdsCommand.READ: self._read,
            AdsCommand.WRITE: self._write,
            AdsCommand.READ_STATE: self._read_state,
            AdsCommand.WRITE_CONTROL: self._write_control,
            AdsCommand.ADD_DEVICE_NOTIFICATION: self._add_notification,
            AdsCommand.DELETE_DEVICE_NOTIFICATION: self._delete_notification,
            AdsCommand.READ_WRITE: self._read_write,
        }
        self._system: dict[int, _Handler] = {
            AdsCommand.READ_DEVICE_INFO: self._system_device_info,
            AdsCommand.READ: self._system_read,
            AdsCommand.READ_STATE: self._system_state,
        }

    def new_connection(self, peer: str) -> ConnectionState:
        """State for a newly accepted connection (its notification sink is set later)."""
        return ConnectionState(
            peer,
            HandleTable(self.max_handles_per_client),
            self.notifier.client(self.max_notifications_per_client),
        )

    # ------------------------------------------------------------------ entry points
    def handle_packet(
        self, conn: ConnectionState, packet: ReadableBuffer
    ) -> bytes | bytearray | None:
        """Answer one AMS packet (AMS header + ADS data, the payload of an AMS/TCP frame).

        Returns the whole reply frame, or None if nothing is to be sent. Read, Write and
        ReadWrite to the PLC port take a fast path that builds no header objects.
        """
        size = len(packet) - AMS_HEADER_SIZE
        if size < 0:
            return None  # the framer guarantees 32 bytes; nothing to address a reply to
        tnet, tport, snet, sport, command, flags, dlen, _, invoke = unpack_ams_header(packet)
        self._stamp_heartbeat(self._clock_ns())
        if (
            tport == PORT_TC3PLC1
            and dlen == size
            and not flags & ADSSTATEFLAG_REQRESP
            and (self.net_id is None or tnet == self.net_id)
            and (not self.allowed_net_ids or snet in self.allowed_net_ids)
        ):
            try:
                if command == _READ and size == 12:
                    group, offset, length = unpack_index_head(packet, AMS_HEADER_SIZE)
                    end = offset + length
                    if (
                        group == INDEXGROUP_DATA
                        and end <= self._image_size
                        and length <= _FAST_READ_BYTES
                        and (offset >= self._status_end or end <= self._status_start)
                    ):
                        # Plain PLC memory (not the seqlocked status): straight from the image.
                        return encode_data_reply_frame(
                            tnet, tport, snet, sport, command, invoke, 0, self._mem[offset:end]
                        )
                    code, value = self._fit(*self._read_group(conn, group, offset, length))
                    return encode_data_reply_frame(
                        tnet, tport, snet, sport, command, invoke, code, value
                    )
                if command == _READ_STATE and size == 0:
                    return encode_state_reply_frame(
                        tnet, tport, snet, sport, command, invoke, 0, self.ads_state,
                        self.device_state,
                    )  # fmt: skip
                if command == _WRITE and size >= 12:
                    group, offset, length = unpack_index_head(packet, AMS_HEADER_SIZE)
                    if length == size - 12:
                        data = memoryview(packet)[AMS_HEADER_SIZE + 12 :]
                        code = self._write_group(conn, group, offset, data)
                        return encode_result_reply_frame(
                            tnet, tport, snet, sport, command, invoke, code
                        )
                if command == _READ_WRITE and size >= 16:
                    group, offset, rlen, wlen = unpack_read_write_head(packet, AMS_HEADER_SIZE)
                    if wlen == size - 16:
                        data = memoryview(packet)[AMS_HEADER_SIZE + 16 :]
                        if group in _SUM_GROUPS:
                            code, value = self._sum(conn, group, offset, rlen, data)
                        else:
                            code, value = self._fit(
                                *self._read_write_group(conn, group, offset, rlen, data)
                            )
                        return encode_data_reply_frame(
                            tnet, tport, snet, sport, command, invoke, code, value
                        )
                if command == _READ_DEVICE_INFO and size == 0:
                    return encode_reply_frame(
                        tnet, tport, snet, sport, command, invoke, self._device_info
                    )
            except Exception:
                code = self._bug(conn, command)
                reply = encode_error_response(command, code)
                return encode_response_frame(decode_ams_header(packet), reply)
        header = decode_ams_header(packet)
        if dlen != size:
            if flags & ADSSTATEFLAG_REQRESP or command == AdsCommand.DEVICE_NOTIFICATION:
                return None
            return encode_response_frame(header, _EMPTY, _BAD_AMS_LENGTH)
        return self.handle(conn, header, memoryview(packet)[AMS_HEADER_SIZE:])

    def _bug(self, conn: ConnectionState, command: int) -> int:
        self.log(
            logging.ERROR,
            f"bug:{command}",
            "ads: handler for command %d failed on %s; answered 0x700",
            command,
            conn.peer,
            exc_info=True,
        )
        return _DEVICE_ERROR

    def handle(
        self, conn: ConnectionState, header: AmsHeader, data: ReadableBuffer
    ) -> bytes | bytearray | None:
        """Answer a decoded AMS header and its ADS data; None if no reply is due."""
        if header.state_flags & ADSSTATEFLAG_REQRESP:
            return None  # a response: the server sends no requests, ignore it
        command = header.command_id
        if command == AdsCommand.DEVICE_NOTIFICATION:
            return None
        if self.net_id is not None and header.target_net_id.raw != self.net_id:
            self.log(
                logging.WARNING,
                "target-netid",
                "ads: request for NetId %s on %s: not this server's; answered 0x7",
                header.target_net_id,
                conn.peer,
            )
            return encode_response_frame(header, _EMPTY, _NO_ROUTE)
        if self.allowed_net_ids and header.source_net_id.raw not in self.allowed_net_ids:
            self.log(
                logging.WARNING,
                "netid",
                "ads: refused request from NetId %s on %s (not in allowed_net_ids)",
                header.source_net_id,
                conn.peer,
            )
            return encode_response_frame(header, _EMPTY, _NO_PORT)
        port = header.target_port
        if port == PORT_TC3PLC1:
            handler = self._plc.get(command)
        elif port == PORT_SYSTEMSERVICE:
            handler = self._system.get(command)
            if handler is None and command in self._plc:
                return encode_response_frame(header, encode_error_response(command, _UNSUPPORTED))
        else:
            return encode_response_frame(header, _EMPTY, _NO_PORT)
        if handler is None:
            return encode_response_frame(header, _EMPTY, _UNKNOWN_COMMAND)
        try:
            return handler(conn, header, data)
        except ProtocolError:
            return encode_response_frame(header, encode_error_response(command, _BAD_SIZE))
        except Exception:
            code = self._bug(conn, command)
            return encode_response_frame(header, encode_error_response(command, code))

    # ------------------------------------------------------------------ PLC commands
    def _read_device_info(
        self, conn: ConnectionState, header: AmsHeader, data: ReadableBuffer
    ) -> bytes:
        if data:
            raise ProtocolError("ReadDeviceInfo carries no data")
        major, minor, build = DEVICE_VERSION
        return encode_response_frame(
            header, encode_read_device_info_response(_OK, major, minor, build, DEVICE_NAME)
        )

    def _read_state(self, conn: ConnectionState, header: AmsHeader, data: ReadableBuffer) -> bytes:
        if data:
            raise ProtocolError("ReadState carries no data")
        return encode_response_frame(
            header, encode_read_state_response(_OK, self.ads_state, self.device_state)
        )

    def _write_control(
        self, conn: ConnectionState, header: AmsHeader, data: ReadableBuffer
    ) -> bytes:
        request = decode_write_control_request(data)
        state = request.ads_state
        if state == AdsState.RESET:
            state = AdsState.STOP  # a PLC reset leaves the runtime stopped
        if state not in (AdsState.RUN, AdsState.STOP):
            return encode_response_frame(header, encode_write_control_response(_BAD_PARAMETER))
        if state != self.ads_state:
            self.log(
                logging.INFO,
                f"state:{state}",
                "ads: %s set ADS state %s",
                conn.peer,
                AdsState(state).name,
            )
        self.ads_state = int(state)
        self.device_state = request.device_state
        return encode_response_frame(header, encode_write_control_response(_OK))

    def _read(self, conn: ConnectionState, header: AmsHeader, data: ReadableBuffer) -> bytearray:
        request = decode_read_request(data)
        code, value = self._fit(
            *self._read_group(conn, request.index_group, request.index_offset, request.length)
        )
        return encode_response_frame_with_data(header, code, value if code == _OK else _EMPTY)

    def _write(self, conn: ConnectionState, header: AmsHeader, data: ReadableBuffer) -> bytes:
        request = decode_write_request(data)
        code = self._write_group(conn, request.index_group, request.index_offset, request.data)
        return encode_response_frame(header, encode_write_response(code))

    def _read_write(
        self, conn: ConnectionState, header: AmsHeader, data: ReadableBuffer
    ) -> bytearray:
        request = decode_read_write_request(data)
        group = request.index_group
        if group in _SUM_GROUPS:
            code, value = self._sum(
                conn, group, request.index_offset, request.read_length, request.data
            )
        else:
            code, value = self._fit(
                *self._read_write_group(
                    conn, group, request.index_offset, request.read_length, request.data
                )
            )
        return encode_response_frame_with_data(header, code, value if code == _OK else _EMPTY)

    def _add_notification(
        self, conn: ConnectionState, header: AmsHeader, data: ReadableBuffer
    ) -> bytes:
        request = decode_add_device_notification_request(data)
        group, offset, length = request.index_group, request.index_offset, request.length
        source: Callable[[], bytes] | None = None
        seqlocked = False
        code = _OK
        image_offset = 0
        if length == 0:
            code = _BAD_SIZE
        elif group == INDEXGROUP_DATA:
            code = self.memory.table.check_range(offset, length)
            image_offset = offset
            seqlocked = self.memory.overlaps_status(offset, length)
        elif group == ADSIGRP_SYM_VALBYHND:
            info = conn.handles.get(offset)
            if info is None:
                code = _NOT_FOUND
            elif length > info.size:
                code = _BAD_SIZE
            else:
                image_offset, seqlocked = info.offset, info.seqlocked
        elif group == ADSIGRP_SYM_VERSION:
            version = bytes((SYMBOL_VERSION,)).ljust(length, b"\x00")
            source = version.__bytes__
        elif group == ADSIGRP_DEVICE_DATA:
            if offset + length > DEVICE_DATA_SIZE:
                code = _BAD_SIZE if offset < DEVICE_DATA_SIZE else _BAD_OFFSET
            else:
                source = self._device_data_source(offset, length)
        else:
            code = _BAD_GROUP
        handle = 0
        if code == _OK:
            route = (
                header.source_net_id.raw,
                header.source_port,
                header.target_net_id.raw,
                header.target_port,
            )
            code, handle = conn.notifications.add(
                route,
                image_offset,
                length,
                request.trans_mode,
                request.cycle_time_100ns,
                seqlocked=seqlocked,
                source=source,
            )
        return encode_response_frame(header, encode_add_device_notification_response(code, handle))

    def _device_data_source(self, offset: int, length: int) -> Callable[[], bytes]:
        def device_data() -> bytes:
            return encode_device_data(self.ads_state, self.device_state)[offset : offset + length]

        return device_data

    def _delete_notification(
        self, conn: ConnectionState, header: AmsHeader, data: ReadableBuffer
    ) -> bytes:
        request = decode_delete_device_notification_request(data)
        code = conn.notifications.delete(request.handle)
        return encode_response_frame(header, encode_delete_device_notification_response(code))

    # ------------------------------------------------------------------ reply bounds
    def _reply_code(self, size: int) -> int:
        """ADS result for building a reply of ``size`` data bytes: 0, 0x705 or 0x707."""
        if size > self.max_reply_bytes:
            return _BAD_SIZE
        if size > LARGE_REPLY_BYTES and self._reply_room is not None and not self._reply_room(size):
            return _NOT_READY
        return _OK

    def _fit(self, code: int, value: ReadableBuffer) -> tuple[int, ReadableBuffer]:
        """``(code, value)`` if the reply may be built, else the bound's error and no data.

        ``value`` is still a view of the image (or a small copy) here, so nothing large has
        been allocated yet."""
        if code == _OK and len(value) > LARGE_REPLY_BYTES:
            bound = self._reply_code(len(value))
            if bound:
                return bound, _EMPTY
        return code, value

    # ------------------------------------------------------------------ index groups
    def _read_group(
        self, conn: ConnectionState, group: int, offset: int, length: int
    ) -> tuple[int, ReadableBuffer]:
        if group == ADSIGRP_DEVICE_DATA:
            if offset >= DEVICE_DATA_SIZE:
                return _BAD_OFFSET, _EMPTY
            if offset + length > DEVICE_DATA_SIZE:
                return _BAD_SIZE, _EMPTY
            data = encode_device_data(self.ads_state, self.device_state)
            return _OK, data[offset : offset + length]
        if group in _SUM_GROUPS:
            return _UNSUPPORTED, _EMPTY  # sum commands are ReadWrite requests
        return self.memory.read(conn.handles, group, offset, length)

    def _write_group(
        self, conn: ConnectionState, group: int, offset: int, data: ReadableBuffer
    ) -> int:
        if group == ADSIGRP_DEVICE_DATA or group in _SUM_GROUPS:
            return _UNSUPPORTED
        return self.memory.write(conn.handles, group, offset, data)

    def _read_write_group(
        self, conn: ConnectionState, group: int, offset: int, read_length: int, data: ReadableBuffer
    ) -> tuple[int, ReadableBuffer]:
        if group == ADSIGRP_DEVICE_DATA:
            if data:
                return _UNSUPPORTED, _EMPTY
            return self._read_group(conn, group, offset, read_length)
        if group in _SUM_GROUPS:
            return _UNSUPPORTED, _EMPTY  # no sum inside a sum
        return self.memory.read_write(conn.handles, group, offset, read_length, data)

    # ------------------------------------------------------------------ sum commands
    def _sum(
        self, conn: ConnectionState, group: int, count: int, read_length: int, data: ReadableBuffer
    ) -> tuple[int, ReadableBuffer]:
        """0xF080 / 0xF081 / 0xF082: sub-commands in order, one result per entry."""
        if not 1 <= count <= self.max_sum_commands:
            return _BAD_PARAMETER, _EMPTY
        try:
            if group == ADSIGRP_SUMUP_READ:
                return self._sum_read(conn, count, read_length, data)
            if group == ADSIGRP_SUMUP_WRITE:
                return self._sum_write(conn, count, read_length, data)
            return self._sum_read_write(conn, count, read_length, data)
        except ProtocolError:
            return _BAD_SIZE, _EMPTY

    def _sum_read(
        self, conn: ConnectionState, count: int, read_length: int, data: ReadableBuffer
    ) -> tuple[int, ReadableBuffer]:
        items = decode_sum_read_request(count, data, max_items=self.max_sum_commands)
        total = sum_read_response_size(items)
        if read_length < total:
            return _BAD_SIZE, _EMPTY
        bound = self._reply_code(total)  # before the reply is allocated
        if bound:
            return bound, _EMPTY
        # The entries run one by one as the codec fills the reply it has allocated.
        entries = (self._sum_read_entry(conn, *item) for item in items)
        return _OK, encode_sum_read_response(items, entries)

    def _sum_read_entry(
        self, conn: ConnectionState, group: int, offset: int, length: int
    ) -> tuple[int, ReadableBuffer]:
        code, value = self._read_group(conn, group, offset, length)
        if code == _OK and len(value) > length:
            return _BAD_SIZE, _EMPTY
        return code, value

    def _sum_write(
        self, conn: ConnectionState, count: int, read_length: int, data: ReadableBuffer
    ) -> tuple[int, ReadableBuffer]:
        items = decode_sum_write_request(count, data, max_items=self.max_sum_commands)
        if read_length < 4 * count:
            return _BAD_SIZE, _EMPTY
        results = (self._write_group(conn, group, offset, value) for group, offset, value in items)
        return _OK, encode_sum_write_response(results)

    def _sum_read_write(
        self, conn: ConnectionState, count: int, read_length: int, data: ReadableBuffer
    ) -> tuple[int, ReadableBuffer]:
        items = decode_sum_read_write_request(count, data, max_items=self.max_sum_commands)
        # ProtocolError (answered 0x705) once the reply cannot be sent: no more entries run.
        reply = SumReadWriteReply(count, min(read_length, self.max_reply_bytes))
        for group, offset, rlen, value in items:
            code, result = self._read_write_group(conn, group, offset, rlen, value)
            if code == _OK and len(result) > rlen:
                code = _BAD_SIZE
            reply.add(code, result)
        bound = self._reply_code(reply.size)  # before the blocks are joined
        if bound:
            return bound, _EMPTY
        return _OK, reply.encode()

    # ------------------------------------------------------------------ system service
    def _system_device_info(
        self, conn: ConnectionState, header: AmsHeader, data: ReadableBuffer
    ) -> bytes:
        if data:
            raise ProtocolError("ReadDeviceInfo carries no data")
        major, minor, build = DEVICE_VERSION
        return encode_response_frame(
            header, encode_read_device_info_response(_OK, major, minor, build, SYSTEM_DEVICE_NAME)
        )

    def _system_state(
        self, conn: ConnectionState, header: AmsHeader, data: ReadableBuffer
    ) -> bytes:
        if data:
            raise ProtocolError("ReadState carries no data")
        return encode_response_frame(header, encode_read_state_response(_OK, AdsState.RUN, 0))

    def _system_read(
        self, conn: ConnectionState, header: AmsHeader, data: ReadableBuffer
    ) -> bytearray:
        request = decode_read_request(data)
        if request.index_group != INDEX_GROUP_SYSTEM_STATE_EX:
            return encode_response_frame_with_data(header, _BAD_GROUP, _EMPTY)
        if request.index_offset != 0:
            return encode_response_frame_with_data(header, _BAD_OFFSET, _EMPTY)
        state = encode_system_state_ex(AdsState.RUN, 0, DEVICE_VERSION)
        return encode_response_frame_with_data(header, _OK, state[: request.length])
