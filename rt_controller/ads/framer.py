"""Split an AMS/TCP byte stream into frames by the 6-byte AMS/TCP header's length field.

Pure and I/O-free: the asyncio protocol feeds whatever ``data_received`` got and drains frames.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

from rt_controller.ads.codec import (
    AMS_HEADER_SIZE,
    AMS_TCP_HEADER_SIZE,
    ReadableBuffer,
    unpack_ams_tcp_header,
)
from rt_controller.ads.constants import AmsTcpCommand
from shared.errors import ConfigError, ProtocolError

__all__ = ["DEFAULT_MAX_FRAME_SIZE", "AmsTcpFrame", "AmsTcpFramer", "split_frame"]

#: Default for ``max_frame_size``: 1 MiB of AMS header + ADS data, far above a 500-entry sum
#: request of typical PLC values yet small enough to bound a connection's buffer.
DEFAULT_MAX_FRAME_SIZE = 1 << 20


@dataclass(frozen=True, slots=True)
class AmsTcpFrame:
    """One complete AMS/TCP frame.

    Parameters
    ----------
    command : int
        The AMS/TCP header's first field: 0 (``AmsTcpCommand.AMS_CMD``) for an AMS packet, else
        a router control frame (0x1000 port connect, 0x0001 port close, ...).
    payload : bytes
        The bytes after the 6-byte prefix: AMS header + ADS data for command 0 (feed it to
        :func:`rt_controller.ads.codec.decode_ams_packet`).
    """

    command: int
    payload: bytes


def split_frame(
    buffer: ReadableBuffer, max_frame_size: int, offset: int = 0
) -> tuple[int, AmsTcpFrame | None]:
    """Take one frame from ``buffer[offset:]`` if it is complete.

    Parameters
    ----------
    buffer : bytes-like
        Received stream bytes.
    max_frame_size : int
        Largest accepted AMS/TCP length field (AMS header + ADS data), bytes.
    offset : int
        Where the next frame starts in ``buffer``.

    Returns
    -------
    consumed : int
        Bytes the frame occupies (prefix included), 0 if incomplete.
    frame : AmsTcpFrame or None
        The frame, or None while more bytes are needed.

    Raises
    ------
    ProtocolError
        The length field exceeds ``max_frame_size``, or an AMS packet (command 0) is shorter
        than its 32-byte AMS header: the stream cannot be resynchronised, close it.
    """
    available = len(buffer) - offset
    if available < AMS_TCP_HEADER_SIZE:
        return 0, None
    command, length = unpack_ams_tcp_header(buffer, offset)
    if length > max_frame_size:
        raise ProtocolError(
            f"AMS/TCP length {length} exceeds the maximum frame size {max_frame_size}"
        )
    if command == AmsTcpCommand.AMS_CMD and length < AMS_HEADER_SIZE:
        raise ProtocolError(
            f"AMS/TCP length {length} is shorter than the 32-byte AMS header (command 0)"
        )
    end = AMS_TCP_HEADER_SIZE + length
    if available < end:
        return 0, None
    start = offset + AMS_TCP_HEADER_SIZE
    with memoryview(buffer) as view:
        payload = bytes(view[start : offset + end])
    return end, AmsTcpFrame(command, payload)


class AmsTcpFramer:
    """Reassemble AMS/TCP frames from arbitrarily split reads.

    Bytes are appended to one internal ``bytearray``; frames are taken by advancing a read
    position, and consumed bytes are dropped once per :meth:`feed`, so a read holding many
    frames, or a frame spread over many reads, costs linear time.

    Parameters
    ----------
    max_frame_size : int
        Largest accepted AMS/TCP length field (AMS header + ADS data), bytes; at least 32.

    Examples
    --------
    >>> framer = AmsTcpFramer(max_frame_size=65536)
    >>> framer.feed(bytes.fromhex("0010 02000000 0000"))   # port-connect request
    >>> [(f.command, f.payload) for f in framer]
    [(4096, b'\\x00\\x00')]

    After a :class:`ProtocolError` the stream is unusable: every later call raises again.
    """

    __slots__ = ("_buffer", "_max_frame_size", "_pos")

    def __init__(self, max_frame_size: int = DEFAULT_MAX_FRAME_SIZE) -> None:
        if max_frame_size < AMS_HEADER_SIZE:
            raise ConfigError(
                f"max_frame_size must be at least {AMS_HEADER_SIZE} bytes, got {max_frame_size}"
            )
        self._max_frame_size = max_frame_size
        self._buffer = bytearray()
        self._pos = 0

    @property
    def max_frame_size(self) -> int:
        """Largest accepted AMS/TCP length field, bytes."""
        return self._max_frame_size

    @property
    def buffered(self) -> int:
        """Received bytes not yet returned as frames."""
        return len(self._buffer) - self._pos

    @property
    def next_frame_size(self) -> int:
        """Bytes (prefix included) of the frame at the head of the buffer, once its 6-byte
        AMS/TCP header has arrived; 0 before. Lets the owner budget a large frame before it
        has been received."""
        if len(self._buffer) - self._pos < AMS_TCP_HEADER_SIZE:
            return 0
        return AMS_TCP_HEADER_SIZE + unpack_ams_tcp_header(self._buffer, self._pos)[1]

    def feed(self, data: ReadableBuffer) -> None:
        """Append bytes received from the socket."""
        if self._pos:
            # Drop consumed frames here, once per read, not once per frame.
            del self._buffer[: self._pos]
            self._pos = 0
        self._buffer += data

    def next_frame(self) -> AmsTcpFrame | None:
        """The next complete frame, or None until more bytes are fed.

        Raises
        ------
        ProtocolError
            Corrupt stream (see :func:`split_frame`).
        """
        consumed, frame = split_frame(self._buffer, self._max_frame_size, self._pos)
        if frame is None:
            return None
        self._pos += consumed
        if self._pos == len(self._buffer):
            self._buffer.clear()
            self._pos = 0
        return frame

    def frames(self) -> Iterator[AmsTcpFrame]:
        """Yield every complete frame buffered so far."""
        while (frame := self.next_frame()) is not None:
            yield frame

    def __iter__(self) -> Iterator[AmsTcpFrame]:
        return self.frames()
