"""ADS sum commands (ReadWrite with index group 0xF080 / 0xF081 / 0xF082, index offset = the
entry count): the request entries decoded, the replies encoded. Pure: no I/O."""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import NamedTuple

from rt_controller.ads.constants import MAX_ADS_SUB_COMMANDS
from rt_controller.ads.primitives import ReadableBuffer, expect_min, expect_size
from shared.errors import ProtocolError

__all__ = [
    "SumReadItem",
    "SumReadWriteItem",
    "SumWriteItem",
    "decode_sum_read_request",
    "decode_sum_read_write_request",
    "decode_sum_write_request",
    "encode_sum_read_response",
    "encode_sum_read_write_response",
    "encode_sum_write_response",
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


def encode_sum_read_response(
    requests: Sequence[SumReadItem], replies: Sequence[tuple[int, ReadableBuffer]]
) -> bytes:
    """Read data of a sum-read reply: n x result u32, then n blocks at the *requested* sizes.

    Parameters
    ----------
    requests : sequence of SumReadItem
        The decoded sub-requests.
    replies : sequence of (result, data)
        One per request. A successful entry's data must be exactly ``length`` bytes; a failed
        entry's data is ignored and its block is zero-filled (clients index by requested size).
    """
    n = len(requests)
    if len(replies) != n:
        raise ProtocolError(f"sum read: {len(replies)} replies for {n} requests")
    out = bytearray(4 * n + sum(r.length for r in requests))
    pos = 4 * n
    for i, (request, (result, data)) in enumerate(zip(requests, replies, strict=True)):
        _U32.pack_into(out, 4 * i, result)
        if result == 0:
            if len(data) != request.length:
                raise ProtocolError(
                    f"sum read: entry {i} data is {len(data)} bytes, requested {request.length}"
                )
            out[pos : pos + request.length] = data
        pos += request.length
    return bytes(out)


def encode_sum_write_response(results: Sequence[int]) -> bytes:
    """Read data of a sum-write reply: one result u32 per sub-request."""
    return b"".join(_RESULT_OK if r == 0 else _U32.pack(r) for r in results)


def encode_sum_read_write_response(
    requests: Sequence[SumReadWriteItem], replies: Sequence[tuple[int, ReadableBuffer]]
) -> bytes:
    """Read data of a sum read-write reply: n x (result u32, length u32), then the data blocks.

    Blocks are at their actual lengths (a failed entry has length 0 and no block). A block
    longer than its sub-request's ``read_length`` is rejected.
    """
    n = len(requests)
    if len(replies) != n:
        raise ProtocolError(f"sum read-write: {len(replies)} replies for {n} requests")
    heads: list[bytes] = []
    blocks: list[ReadableBuffer] = []
    for i, (request, (result, data)) in enumerate(zip(requests, replies, strict=True)):
        length = len(data) if result == 0 else 0
        if length > request.read_length:
            raise ProtocolError(
                f"sum read-write: entry {i} data is {length} bytes, read_length is "
                f"{request.read_length}"
            )
        heads.append(_U32_U32.pack(result, length))
        if length:
            blocks.append(data)
    return b"".join(heads) + b"".join(blocks)
