"""ADS sum commands (ReadWrite with index group 0xF080 / 0xF081 / 0xF082, index offset = the
entry count): the request entries decoded, the replies encoded. Pure: no I/O."""

from __future__ import annotations

import struct
from collections.abc import Iterable, Sequence
from typing import NamedTuple

from rt_controller.ads.constants import MAX_ADS_SUB_COMMANDS
from rt_controller.ads.primitives import ReadableBuffer, expect_min, expect_size
from shared.errors import ProtocolError

__all__ = [
    "SumReadItem",
    "SumReadWriteItem",
    "SumReadWriteReply",
    "SumWriteItem",
    "decode_sum_read_request",
    "decode_sum_read_write_request",
    "decode_sum_write_request",
    "encode_sum_read_response",
    "encode_sum_read_write_response",
    "encode_sum_write_response",
    "sum_read_response_size",
]

_U32 = struct.Struct("<I")
_U32_U32 = struct.Struct("<II")
_IG_IO_LEN = struct.Struct("<III")
_IG_IO_RLEN_WLEN = struct.Struct("<IIII")
_RESULT_OK = _U32.pack(0)


# ============================================================================================
# Sum commands (ReadWrite with index group 0xF080 / 0xF081 / 0xF082, index offset = count)
# ============================================================================================


class SumReadItem(NamedTuple):
    """One sub-request of a sum read (0xF080)."""

    index_group: int
    index_offset: int
    length: int


class SumWriteItem(NamedTuple):
    """One sub-request of a sum write (0xF081)."""

    index_group: int
    index_offset: int
    data: bytes


class SumReadWriteItem(NamedTuple):
    """One sub-request of a sum read-write (0xF082)."""

    index_group: int
    index_offset: int
    read_length: int
    data: bytes


def _check_count(what: str, count: int, max_items: int) -> None:
    if not 1 <= count <= max_items:
        raise ProtocolError(
            f"{what}: sub-command count (index offset) is {count}, expected 1..{max_items}"
        )


def decode_sum_read_request(
    count: int, data: ReadableBuffer, *, max_items: int = MAX_ADS_SUB_COMMANDS
) -> tuple[SumReadItem, ...]:
    """Decode the write data of a sum read: ``count`` x (ig u32, io u32, length u32).

    Parameters
    ----------
    count : int
        The ReadWrite request's index offset.
    data : bytes-like
        The ReadWrite request's write data.
    max_items : int
        Largest accepted ``count`` (Beckhoff: 500).
    """
    what = "sum read (0xF080)"
    _check_count(what, count, max_items)
    expect_size(what, data, 12 * count, f"{count} x (index_group, index_offset, length)")
    return tuple(SumReadItem(*item) for item in _IG_IO_LEN.iter_unpack(data))


def decode_sum_write_request(
    count: int, data: ReadableBuffer, *, max_items: int = MAX_ADS_SUB_COMMANDS
) -> tuple[SumWriteItem, ...]:
    """Decode a sum write: ``count`` x (ig, io, length), then the data blocks in that order."""
    what = "sum write (0xF081)"
    _check_count(what, count, max_items)
    head = 12 * count
    expect_min(what, data, head, f"{count} x (index_group, index_offset, length)")
    view = memoryview(data)
    items: list[SumWriteItem] = []
    pos = head
    for group, offset, length in _IG_IO_LEN.iter_unpack(view[:head]):
        if length > len(data) - pos:
            raise ProtocolError(
                f"{what}: sub-command {len(items)} length is {length} but "
                f"{len(data) - pos} data bytes remain"
            )
        items.append(SumWriteItem(group, offset, bytes(view[pos : pos + length])))
        pos += length
    if pos != len(data):
        raise ProtocolError(f"{what}: {len(data) - pos} trailing bytes after the data blocks")
    return tuple(items)


def decode_sum_read_write_request(
    count: int, data: ReadableBuffer, *, max_items: int = MAX_ADS_SUB_COMMANDS
) -> tuple[SumReadWriteItem, ...]:
    """Decode a sum read-write: ``count`` x (ig, io, rlen, wlen), then the write blocks."""
    what = "sum read-write (0xF082)"
    _check_count(what, count, max_items)
    head = 16 * count
    expect_min(
        what, data, head, f"{count} x (index_group, index_offset, read_length, write_length)"
    )
    view = memoryview(data)
    items_rw: list[SumReadWriteItem] = []
    pos = head
    for group, offset, read_length, write_length in _IG_IO_RLEN_WLEN.iter_unpack(view[:head]):
        if write_length > len(data) - pos:
            raise ProtocolError(
                f"{what}: sub-command {len(items_rw)} write_length is {write_length} but "
                f"{len(data) - pos} data bytes remain"
            )
        items_rw.append(
            SumReadWriteItem(group, offset, read_length, bytes(view[pos : pos + write_length]))
        )
        pos += write_length
    if pos != len(data):
        raise ProtocolError(f"{what}: {len(data) - pos} trailing bytes after the data blocks")
    return tuple(items_rw)


def sum_read_response_size(requests: Sequence[SumReadItem]) -> int:
    """Bytes of the sum-read reply to ``requests`` (known before any entry is executed)."""
    return 4 * len(requests) + sum(r.length for r in requests)


def encode_sum_read_response(
    requests: Sequence[SumReadItem], replies: Iterable[tuple[int, ReadableBuffer]]
) -> bytearray:
    """Read data of a sum-read reply: n x result u32, then n blocks at the *requested* sizes.

    Parameters
    ----------
    requests : sequence of SumReadItem
        The decoded sub-requests.
    replies : iterable of (result, data)
        One per request, taken in order (a generator runs each entry as its turn comes, after
        the reply has been allocated). A successful entry's data is at most ``length`` bytes
        (a shorter value is zero-padded, as TwinCAT pads a STRING read past its size); a
        failed entry's data is ignored and its block is zero-filled (clients index by
        requested size).
    """
    n = len(requests)
    out = bytearray(sum_read_response_size(requests))
    pos = 4 * n
    done = 0
    for i, (request, (result, data)) in enumerate(zip(requests, replies, strict=False)):
        if result == 0:
            if len(data) > request.length:
                raise ProtocolError(
                    f"sum read: entry {i} data is {len(data)} bytes, requested {request.length}"
                )
            out[pos : pos + len(data)] = data
        else:
            _U32.pack_into(out, 4 * i, result)
        pos += request.length
        done = i + 1
    if done != n:
        raise ProtocolError(f"sum read: {done} replies for {n} requests")
    return out


def encode_sum_write_response(results: Iterable[int]) -> bytes:
    """Read data of a sum-write reply: one result u32 per sub-request (taken in order)."""
    return b"".join(_RESULT_OK if r == 0 else _U32.pack(r) for r in results)


class SumReadWriteReply:
    """A sum read-write reply built entry by entry: n x (result u32, length u32), then the data
    blocks at their actual lengths (a failed entry has length 0 and no block).

    The server adds each entry as it runs it and stops as soon as the reply would exceed
    ``max_bytes`` (:class:`ProtocolError`); :attr:`size` is known before :meth:`encode` joins
    the blocks, so a reply bound can be checked before the reply is allocated.

    Parameters
    ----------
    count : int
        Sub-requests (the request's index offset).
    max_bytes : int or None
        Longest reply accepted; None: no bound.
    """

    __slots__ = ("_blocks", "_heads", "_index", "_max_bytes", "size")

    def __init__(self, count: int, max_bytes: int | None = None) -> None:
        self._heads = bytearray(8 * count)
        self._blocks: list[ReadableBuffer] = []
        self._index = 0
        self._max_bytes = max_bytes
        self.size = 8 * count
        """Bytes of the reply so far (heads of every entry and the blocks added)."""
        self._check()

    def _check(self) -> None:
        if self._max_bytes is not None and self.size > self._max_bytes:
            raise ProtocolError(
                f"sum read-write: reply of {self.size} bytes exceeds {self._max_bytes}"
            )

    def add(self, result: int, data: ReadableBuffer = b"") -> None:
        """The next entry's result and, if ``result`` is 0, its data."""
        i = self._index
        if 8 * i >= len(self._heads):
            raise ProtocolError(f"sum read-write: more than {len(self._heads) // 8} replies")
        length = len(data) if result == 0 else 0
        _U32_U32.pack_into(self._heads, 8 * i, result, length)
        self._index = i + 1
        if length:
            self._blocks.append(data)
            self.size += length
            self._check()

    def encode(self) -> bytes:
        """The reply's bytes (every entry added)."""
        count = len(self._heads) // 8
        if self._index != count:
            raise ProtocolError(f"sum read-write: {self._index} replies for {count} requests")
        return b"".join((self._heads, *self._blocks))


def encode_sum_read_write_response(
    requests: Sequence[SumReadWriteItem], replies: Iterable[tuple[int, ReadableBuffer]]
) -> bytes:
    """Read data of a sum read-write reply (see :class:`SumReadWriteReply`).

    A block longer than its sub-request's ``read_length`` is rejected.
    """
    reply = SumReadWriteReply(len(requests))
    for i, (request, (result, data)) in enumerate(zip(requests, replies, strict=False)):
        if result == 0 and len(data) > request.read_length:
            raise ProtocolError(
                f"sum read-write: entry {i} data is {len(data)} bytes, read_length is "
                f"{request.read_length}"
            )
        reply.add(result, data)
    return reply.encode()
