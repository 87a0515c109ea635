"""Tests of rt_controller.ads.framer: whole frames, byte-by-byte, many per read, corrupt streams."""

from __future__ import annotations

import contextlib
import itertools
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rt_controller.ads import codec
from rt_controller.ads.constants import AdsCommand, AmsTcpCommand
from rt_controller.ads.framer import (
    DEFAULT_MAX_FRAME_SIZE,
    AmsTcpFrame,
    AmsTcpFramer,
    split_frame,
)
from shared.errors import ConfigError, ProtocolError

FUZZ = settings(max_examples=300, deadline=None, derandomize=True, database=None)

# Client -> server frames captured from pyads 3.6.0 against a throwaway asyncio server on
# 127.0.0.1 (read_device_info, read_state, then read_by_name = 0xF003 handle, Read 0xF005,
# Write 0xF006 release, then read_list_by_name's sum read 0xF080). See test_ads_codec.py.
PYADS_REQUESTS = [
    bytes.fromhex(h)
    for h in (
        "0000200000007f000001010153037f0000010101307501000400000000000000000001000000",
        "0000200000007f000001010153037f0000010101307504000400000000000000000002000000",
        "00003a0000007f000001010153037f00000101013075090004001a000000000000000300000003f0"
        "000000000000040000000a0000004d41494e2e66506f7300",
        "00002c0000007f000001010153037f00000101013075020004000c000000000000000400000005f0"
        "00000001000008000000",
        "0000300000007f000001010153037f000001010130750300040010000000000000000500000006f0"
        "0000000000000400000000010000",
        "0000480000007f000001010153037f000001010130750900040028000000000000000c00000080f0"
        "0000020000001400000018000000404000000000000008000000404000000800000004000000",
    )
]
PYADS_STREAM = b"".join(PYADS_REQUESTS)
PYADS_FRAMES = [AmsTcpFrame(0, raw[6:]) for raw in PYADS_REQUESTS]

# Hand-built: ads-client's port-connect request, AMS/TCP command 0x1000, length 2, port 0.
PORT_CONNECT = bytes.fromhex("0010 02000000 0000")


def _drain(framer: AmsTcpFramer, chunks: list[bytes]) -> list[AmsTcpFrame]:
    frames: list[AmsTcpFrame] = []
    for chunk in chunks:
        framer.feed(chunk)
        frames.extend(framer)
    return frames


def test_whole_frame() -> None:
    framer = AmsTcpFramer()
    framer.feed(PYADS_REQUESTS[0])
    assert list(framer) == [PYADS_FRAMES[0]]
    assert framer.buffered == 0
    assert framer.next_frame() is None
    header, data = codec.decode_ams_packet(PYADS_FRAMES[0].payload)
    assert (header.command_id, len(data)) == (AdsCommand.READ_DEVICE_INFO, 0)


def test_router_frame_is_delivered_with_its_command() -> None:
    framer = AmsTcpFramer()
    framer.feed(PORT_CONNECT + PYADS_REQUESTS[1])
    assert list(framer) == [AmsTcpFrame(AmsTcpCommand.PORT_CONNECT, b"\x00\x00"), PYADS_FRAMES[1]]


def test_several_frames_in_one_read() -> None:
    assert _drain(AmsTcpFramer(), [PYADS_STREAM]) == PYADS_FRAMES


def test_one_byte_at_a_time() -> None:
    chunks = [PYADS_STREAM[i : i + 1] for i in range(len(PYADS_STREAM))]
    assert _drain(AmsTcpFramer(), chunks) == PYADS_FRAMES


@pytest.mark.parametrize("seed", range(20))
def test_random_splits(seed: int) -> None:
    rng = random.Random(seed)
    cuts = sorted(rng.sample(range(1, len(PYADS_STREAM)), rng.randint(1, 30)))
    bounds = [0, *cuts, len(PYADS_STREAM)]
    chunks = [PYADS_STREAM[a:b] for a, b in itertools.pairwise(bounds)]
    assert _drain(AmsTcpFramer(), chunks) == PYADS_FRAMES


def test_partial_frame_waits_and_keeps_later_bytes() -> None:
    framer = AmsTcpFramer()
    framer.feed(PYADS_STREAM[:100])
    assert list(framer) == PYADS_FRAMES[:2]  # 38 + 38 bytes complete, 24 bytes pending
    assert framer.buffered == 100 - 76
    framer.feed(memoryview(PYADS_STREAM)[100:])
    assert list(framer) == PYADS_FRAMES[2:]
    assert framer.buffered == 0


def test_feeding_while_iterating() -> None:
    framer = AmsTcpFramer()
    framer.feed(PYADS_STREAM[:76])
    frames = []
    for frame in framer:
        frames.append(frame)
        if len(frames) == 1:
            framer.feed(PYADS_STREAM[76:])
    assert frames == PYADS_FRAMES


def test_large_frame_over_many_reads() -> None:
    data = bytes(range(256)) * 400
    header = codec.AmsHeader(
        codec.AmsNetId.from_str("127.0.0.1.1.1"),
        851,
        codec.AmsNetId.from_str("127.0.0.1.1.1"),
        30000,
        AdsCommand.WRITE,
        4,
        len(data),
        0,
        1,
    )
    raw = codec.encode_ams_frame(header, data)
    framer = AmsTcpFramer()
    frames = _drain(framer, [raw[i : i + 1000] for i in range(0, len(raw), 1000)])
    assert frames == [AmsTcpFrame(0, raw[6:])]


def test_frame_exactly_at_the_limit_passes() -> None:
    raw = bytes.fromhex("0000 20000000") + bytes(32)  # AMS header only, 32 bytes
    framer = AmsTcpFramer(max_frame_size=32)
    framer.feed(raw)
    assert list(framer) == [AmsTcpFrame(0, bytes(32))]


def test_too_large_length_is_a_corrupt_stream() -> None:
    framer = AmsTcpFramer(max_frame_size=1024)
    framer.feed(bytes.fromhex("0000 01040000"))  # length 1025, only the prefix has arrived
    with pytest.raises(ProtocolError, match="AMS/TCP length 1025 exceeds the maximum frame size"):
        framer.next_frame()
    with pytest.raises(ProtocolError):  # stays broken: the protocol closes the connection
        list(framer)


@pytest.mark.parametrize("length", [0, 1, 31])
def test_ams_packet_shorter_than_its_header_is_a_corrupt_stream(length: int) -> None:
    framer = AmsTcpFramer()
    framer.feed(bytes.fromhex("0000") + length.to_bytes(4, "little") + bytes(length))
    with pytest.raises(ProtocolError, match=f"AMS/TCP length {length} is shorter"):
        framer.next_frame()


def test_a_router_frame_may_be_shorter_than_32() -> None:
    framer = AmsTcpFramer()
    framer.feed(bytes.fromhex("0100 00000000"))  # port close, no payload
    assert list(framer) == [AmsTcpFrame(AmsTcpCommand.PORT_CLOSE, b"")]


def test_invalid_limit_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="max_frame_size"):
        AmsTcpFramer(max_frame_size=31)
    assert AmsTcpFramer().max_frame_size == DEFAULT_MAX_FRAME_SIZE


def test_split_frame_is_pure() -> None:
    assert split_frame(b"", 1024) == (0, None)
    assert split_frame(PYADS_STREAM[:5], 1024) == (0, None)
    assert split_frame(PYADS_STREAM[:37], 1024) == (0, None)
    assert split_frame(PYADS_STREAM, 1024) == (38, PYADS_FRAMES[0])
    assert split_frame(PYADS_STREAM, 1024, offset=38) == (38, PYADS_FRAMES[1])
    assert split_frame(bytearray(PYADS_STREAM), 1024, offset=76) == (64, PYADS_FRAMES[2])


def test_consumed_bytes_are_released() -> None:
    framer = AmsTcpFramer()
    for _ in range(1000):
        framer.feed(PYADS_STREAM + PYADS_STREAM[:10])
        assert len(list(framer)) == len(PYADS_FRAMES)
        framer.feed(PYADS_STREAM[10:])
        assert len(list(framer)) == len(PYADS_FRAMES)
    assert framer.buffered == 0


@FUZZ
@given(st.lists(st.binary(max_size=64), max_size=8), st.integers(32, 200))
def test_arbitrary_bytes_raise_only_protocol_error(chunks: list[bytes], limit: int) -> None:
    framer = AmsTcpFramer(max_frame_size=limit)
    with contextlib.suppress(ProtocolError):
        for chunk in chunks:
            framer.feed(chunk)
            for frame in framer:
                assert len(frame.payload) <= limit


@FUZZ
@given(
    st.lists(
        st.tuples(st.sampled_from([0, 0x0001, 0x1000, 0x1002]), st.binary(max_size=80)),
        min_size=1,
        max_size=6,
    ),
    st.lists(st.integers(1, 40), min_size=1, max_size=20),
)
def test_any_split_of_valid_frames_yields_them_in_order(
    frames: list[tuple[int, bytes]], sizes: list[int]
) -> None:
    expected = [
        AmsTcpFrame(command, payload if command else bytes(32) + payload)
        for command, payload in frames
    ]
    stream = b"".join(codec.encode_ams_tcp_frame(f.command, f.payload) for f in expected)
    chunks = []
    pos = 0
    index = 0
    while pos < len(stream):
        size = sizes[index % len(sizes)]
        chunks.append(stream[pos : pos + size])
        pos += size
        index += 1
    assert _drain(AmsTcpFramer(max_frame_size=200), chunks) == expected
