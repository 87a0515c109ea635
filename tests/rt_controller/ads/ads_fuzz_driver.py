"""Bounded ADS load and fuzz traffic against a running server, as a separate process:
``python ads_fuzz_driver.py HOST PORT NET_ID SEED SECONDS`` prints one JSON summary line.

Everything is bounded in count (connections, frames per connection, bytes) and in time; the
issue-12 reproducers D1-D5 run alongside random frames, 300+ connections from several loopback
addresses (127.0.0.10 ...) and slow readers that never read. Used by test_ads_fuzz.py.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import random
import struct
import sys
import time
from collections import Counter

AMS_TCP = struct.Struct("<HI")
AMS = struct.Struct("<6sH6sHHHIII")
IMAGE_SIZE = 1_704_296
PLC = 0x4040
SOURCE_NET = bytes([127, 0, 0, 1, 1, 1])

stats: Counter[str] = Counter()


def ams_frame(
    target: bytes,
    command: int,
    data: bytes,
    *,
    port: int = 851,
    invoke: int = 1,
    flags: int = 4,
    length: int | None = None,
) -> bytes:
    head = AMS.pack(
        target, port, SOURCE_NET, 30000, command, flags,
        len(data) if length is None else length, 0, invoke,
    )  # fmt: skip
    return AMS_TCP.pack(0, len(head) + len(data)) + head + data


def read_req(group: int, offset: int, length: int) -> bytes:
    return struct.pack("<III", group, offset, length)


def rw_req(group: int, offset: int, rlen: int, data: bytes) -> bytes:
    return struct.pack("<IIII", group, offset, rlen, len(data)) + data


def note_req(group: int, offset: int, length: int, mode: int = 3, cycle: int = 0) -> bytes:
    return struct.pack("<IIIIII", group, offset, length, mode, 0, cycle) + bytes(16)


_GROUPS = (PLC, 0xF003, 0xF004, 0xF005, 0xF006, 0xF009, 0xF00B, 0xF00E, 0xF00F, 0xF011)
_GROUPS += (0xF080, 0xF081, 0xF082, 0xF100)


def random_frame(rng: random.Random, target: bytes) -> bytes:
    """One frame of a random kind: garbage, random header fields, random valid-looking request."""
    kind = rng.randrange(8)
    if kind == 0:
        return rng.randbytes(rng.randrange(1, 200))
    if kind == 1:  # AMS/TCP prefix with a random (often huge) length and a short body
        command = rng.choice((0, 0x1000, 0x1002, 0x1001, rng.randrange(65536)))
        length = rng.choice((rng.randrange(64), rng.randrange(1 << 32)))
        return AMS_TCP.pack(command, length) + rng.randbytes(rng.randrange(40))
    if kind == 2:  # random command, flags, port, lengths
        return ams_frame(
            rng.choice((target, rng.randbytes(6))),
            rng.randrange(12),
            rng.randbytes(rng.randrange(64)),
            port=rng.choice((851, 10000, rng.randrange(65536))),
            flags=rng.choice((4, 5, rng.randrange(65536))),
            length=rng.choice((None, rng.randrange(1 << 32))),
            invoke=rng.randrange(1 << 32),
        )
    group = rng.choice((*_GROUPS, rng.randrange(1 << 32)))
    offset = rng.choice((0, rng.randrange(IMAGE_SIZE), rng.randrange(1 << 32), rng.randrange(600)))
    length = rng.choice((1, 4, 8, 248, rng.randrange(IMAGE_SIZE + 10), rng.randrange(1 << 32)))
    if kind == 3:
        return ams_frame(target, 2, read_req(group, offset, length))
    if kind == 4:
        return ams_frame(target, 3, read_req(group, offset, 16) + rng.randbytes(16))
    if kind == 5:
        entries = [
            read_req(PLC, rng.randrange(IMAGE_SIZE), rng.randrange(1 << 32))
            for _ in range(rng.randrange(1, 6))
        ]
        sum_group = rng.choice((0xF080, 0xF082))
        body = rw_req(sum_group, rng.randrange(8), rng.randrange(1 << 32), b"".join(entries))
        return ams_frame(target, 9, body)
    if kind == 6:
        name = rng.choice(
            (
                b"GVL_Twin.aCommands[%d].nCycle" % rng.randrange(5000),
                b"GVL_Twin.stStatus",
                rng.randbytes(rng.randrange(300)),
            )
        )
        name_group = rng.choice((0xF003, 0xF004, 0xF009, 0xF011))
        rlen = rng.choice((4, 798, 0xFFFFFFFF))
        return ams_frame(target, 9, rw_req(name_group, 0, rlen, name + b"\0"))
    note = note_req(PLC, rng.randrange(IMAGE_SIZE), length, rng.randrange(6), rng.randrange(100))
    return ams_frame(target, 6, note)


async def connect(
    host: str, port: int, source: str
) -> tuple[asyncio.StreamReader, asyncio.StreamWriter] | None:
    stats["connections"] += 1
    try:
        return await asyncio.wait_for(
            asyncio.open_connection(host, port, local_addr=(source, 0)), 5
        )
    except (TimeoutError, OSError):
        stats["connect_failed"] += 1
        return None


async def drain(reader: asyncio.StreamReader, limit: int, quiet_s: float, total_s: float) -> int:
    """Read up to ``limit`` bytes, for at most ``total_s``, until quiet for ``quiet_s``."""
    got = 0
    deadline = time.monotonic() + total_s
    while got < limit and (left := deadline - time.monotonic()) > 0:
        try:
            chunk = await asyncio.wait_for(reader.read(65536), min(quiet_s, left))
        except (TimeoutError, OSError):
            break
        if not chunk:
            break
        got += len(chunk)
    return got


async def close(writer: asyncio.StreamWriter) -> None:
    writer.close()
    with contextlib.suppress(TimeoutError, OSError):
        await asyncio.wait_for(writer.wait_closed(), 2)


async def random_worker(
    host: str, port: int, target: bytes, seed: int, n_conns: int, w: int, until: float
) -> None:
    """Up to ``n_conns`` connections of random frames, one every 0.1 s, until ``until``."""
    rng = random.Random(seed * 1000 + w)
    for i in range(n_conns):
        if time.monotonic() > until:
            return
        c = await connect(host, port, f"127.0.0.{10 + (w * 7 + i) % 20}")
        if c is None:
            continue
        reader, writer = c
        try:
            for _ in range(rng.randrange(1, 16)):
                writer.write(random_frame(rng, target))
                stats["random_frames"] += 1
            await writer.drain()
            stats["random_reply_bytes"] += await drain(reader, 4 << 20, 0.03, 0.3)
        except OSError:
            stats["random_reset"] += 1
        await close(writer)
        await asyncio.sleep(0.1)


async def d1_sum_read(host: str, port: int, target: bytes, rounds: int) -> None:
    for _ in range(rounds):
        c = await connect(host, port, "127.0.0.80")
        if c is None:
            continue
        reader, writer = c
        try:
            body = read_req(PLC, 0, 64 << 20)
            writer.write(ams_frame(target, 9, rw_req(0xF080, 1, 0xFFFFFFFF, body)))
            head = await asyncio.wait_for(reader.readexactly(6), 5)
            data = await reader.readexactly(AMS_TCP.unpack(head)[1])
            stats[f"d1_result_{struct.unpack_from('<I', data, 32)[0]:#x}"] += 1
        except (TimeoutError, OSError, asyncio.IncompleteReadError):
            stats["d1_failed"] += 1
        await close(writer)


async def d3_long_names(host: str, port: int, target: bytes, names: int) -> None:
    c = await connect(host, port, "127.0.0.81")
    if c is None:
        return
    reader, writer = c
    try:
        for i in range(names):  # distinct names of almost 1 MiB (the frame limit) with "["
            name = b"GVL_Twin.aCommands[" + (b"%07d" % i) * ((1 << 20) // 7 - 16) + b"]\0"
            writer.write(ams_frame(target, 9, rw_req(0xF009, 0, 798, name), invoke=i))
            await writer.drain()
            head = await asyncio.wait_for(reader.readexactly(6), 10)
            data = await reader.readexactly(AMS_TCP.unpack(head)[1])
            stats[f"d3_result_{struct.unpack_from('<I', data, 32)[0]:#x}"] += 1
    except (TimeoutError, OSError, asyncio.IncompleteReadError):
        stats["d3_failed"] += 1
    await close(writer)


async def hold(
    host: str, port: int, source: str, send: bytes, held: list[asyncio.StreamWriter]
) -> None:
    """Open a connection, send ``send`` (may be empty), never read; keep it for the end."""
    c = await connect(host, port, source)
    if c is None:
        return
    _, writer = c
    try:
        if send:
            writer.write(send)
        held.append(writer)
    except OSError:
        stats["hold_reset"] += 1


async def main(host: str, port: int, net_id: str, seed: int, seconds: float) -> None:
    target = bytes(int(p) for p in net_id.split("."))
    start = time.monotonic()
    held: list[asyncio.StreamWriter] = []
    # D2: slow readers: 40 whole-image reads in one 2,000-byte send, never read.
    reads = b"".join(
        ams_frame(target, 2, read_req(PLC, 0, IMAGE_SIZE), invoke=i) for i in range(40)
    )
    for k in range(8):
        await hold(host, port, f"127.0.0.{60 + k}", reads, held)
    # D4: 16 idle connections from one host, then a 17th from it: served once they have been
    # idle evict_idle_s (1 s); tried every 100 ms, at most 50 times.
    for _ in range(16):
        await hold(host, port, "127.0.0.50", b"", held)
    d4_start = time.monotonic()
    for _ in range(50):
        c = await connect(host, port, "127.0.0.50")
        if c is None:
            continue
        reader, writer = c
        writer.write(ams_frame(target, 4, b""))
        try:
            head = await asyncio.wait_for(reader.readexactly(6), 5)
            await reader.readexactly(AMS_TCP.unpack(head)[1])
        except (TimeoutError, OSError, asyncio.IncompleteReadError):
            stats["d4_17th_refused"] += 1
            await close(writer)
            await asyncio.sleep(0.1)
            continue
        stats["d4_17th_served"] += 1
        stats["d4_17th_served_after_ms"] = round((time.monotonic() - d4_start) * 1e3)
        held.append(writer)
        break
    # D5: 20 whole-image notifications (refused) and as many 64 KiB ones as allowed, never read.
    for k in range(4):
        notes = b"".join(
            ams_frame(target, 6, note_req(PLC, 0, IMAGE_SIZE), invoke=i) for i in range(20)
        )
        notes += b"".join(ams_frame(target, 6, note_req(PLC, 65536 * i, 65536), invoke=100 + i)
                          for i in range(20))  # fmt: skip
        await hold(host, port, f"127.0.0.{70 + k}", notes, held)
    # D1, D3 and random frames from 300+ connections, concurrently, bounded in count and time.
    until = start + seconds - 2
    tasks = [
        asyncio.create_task(d1_sum_read(host, port, target, 10)),
        asyncio.create_task(d3_long_names(host, port, target, 64)),
        *(
            asyncio.create_task(random_worker(host, port, target, seed, 100, w, until))
            for w in range(12)
        ),
    ]
    _, pending = await asyncio.wait(tasks, timeout=max(seconds - (time.monotonic() - start), 1))
    for t in pending:
        t.cancel()
    stats["unfinished_tasks"] = len(pending)
    stats["traffic_seconds"] = round(time.monotonic() - start, 1)
    # The slow readers, idle and notification connections stay until ``seconds`` have passed.
    await asyncio.sleep(max(seconds - (time.monotonic() - start), 0))
    stats["seconds"] = round(time.monotonic() - start, 1)
    for writer in held:
        writer.transport.abort()
    print(json.dumps(dict(stats)), flush=True)


if __name__ == "__main__":
    # The load generator must not starve the server it measures of CPU on a 2-core machine:
    # it runs at a lower priority (the server's bounds, not the scheduler, are under test).
    os.nice(10)
    # Writes to connections the server closed are expected here: no asyncio warnings about them.
    logging.getLogger("asyncio").setLevel(logging.ERROR)
    host_, port_, net_, seed_, seconds_ = sys.argv[1:6]
    asyncio.run(main(host_, int(port_), net_, int(seed_), float(seconds_)))
