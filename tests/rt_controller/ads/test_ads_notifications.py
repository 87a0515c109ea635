"""The notifier: on-change and cyclic sampling, batching per route, first-sample delay,
back-pressure, deletion, and the asyncio task."""

from __future__ import annotations

import asyncio
import struct
import time
from collections.abc import Callable, Iterator

import pytest

from rt_controller.ads import codec
from rt_controller.ads.codec import FILETIME_UNIX_EPOCH, DeviceNotification
from rt_controller.ads.constants import (
    ADSTRANS_CLIENT1REQ,
    ADSTRANS_SERVERCYCLE,
    ADSTRANS_SERVERONCHA,
    AdsCommand,
    AdsErrorCode,
)
from rt_controller.ads.notifications import ClientNotifications, Notifier, Route
from rt_controller.image import ProcessImage
from shared.ads_contract import ST_TWIN_STATUS, symbol
from shared.errors import ConfigError

MS = 1_000_000
HEARTBEAT = symbol("GVL_Twin.nHeartbeat").offset
ROUTE_A: Route = (bytes([127, 0, 0, 1, 1, 1]), 30000, bytes([127, 0, 0, 1, 1, 1]), 851)
ROUTE_B: Route = (bytes([127, 0, 0, 1, 1, 1]), 30001, bytes([10, 0, 0, 1, 1, 1]), 851)


class Clock:
    def __init__(self) -> None:
        self.now = 10_000 * MS

    def __call__(self) -> int:
        return self.now


@pytest.fixture
def image() -> Iterator[ProcessImage]:
    img = ProcessImage.create()
    yield img
    img.close()


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def notifier(image: ProcessImage, clock: Clock) -> Notifier:
    return Notifier(
        image,
        min_cycle_ns=MS,
        first_delay_ns=5 * MS,
        clock=clock,
        wall_clock_ns=lambda: 1_700_000_000 * 10**9,
    )


class Sink:
    def __init__(self) -> None:
        self.frames: list[bytes] = []
        self.accept = True

    def __call__(self, frame: bytes) -> bool:
        if self.accept:
            self.frames.append(frame)
        return self.accept

    def take(self) -> list[tuple[codec.AmsHeader, DeviceNotification]]:
        out = []
        for f in self.frames:
            assert codec.decode_ams_tcp_header(f).length == len(f) - 6
            header, data = codec.decode_ams_packet(f[6:])
            out.append((header, codec.decode_device_notification(data)))
        self.frames.clear()
        return out


def samples(decoded: list[tuple[codec.AmsHeader, DeviceNotification]]) -> list[tuple[int, bytes]]:
    return [(s.handle, s.data) for _, n in decoded for st in n.stamps for s in st.samples]


def put_u32(image: ProcessImage, offset: int, value: int) -> None:
    image.write(offset, struct.pack("<I", value))


def test_on_change_sends_the_current_value_after_the_first_delay_then_changes(
    notifier: Notifier, clock: Clock, image: ProcessImage
) -> None:
    sink = Sink()
    client = notifier.client(10, sink)
    put_u32(image, HEARTBEAT, 7)
    code, h = client.add(ROUTE_A, HEARTBEAT, 4, ADSTRANS_SERVERONCHA, 0)
    assert code == 0 and h > 0
    notifier.poll(clock.now)
    assert sink.frames == []  # held back: AdsLib registers the callback after the reply
    clock.now += 5 * MS
    notifier.poll(clock.now)
    decoded = sink.take()
    assert samples(decoded) == [(h, struct.pack("<I", 7))]
    header, note = decoded[0]
    assert header.command_id == AdsCommand.DEVICE_NOTIFICATION and header.state_flags == 4
    assert (header.target_net_id.raw, header.target_port) == ROUTE_A[:2]
    assert (header.source_net_id.raw, header.source_port) == ROUTE_A[2:]
    assert note.stamps[0].filetime == FILETIME_UNIX_EPOCH + 1_700_000_000 * 10**7
    for _ in range(5):
        clock.now += MS
        notifier.poll(clock.now)
    assert sink.frames == []  # unchanged: nothing sent
    put_u32(image, HEARTBEAT, 8)
    clock.now += MS
    notifier.poll(clock.now)
    assert samples(sink.take()) == [(h, struct.pack("<I", 8))]


def test_cyclic_sends_every_cycle_time(notifier: Notifier, clock: Clock) -> None:
    sink = Sink()
    client = notifier.client(10, sink)
    _, h = client.add(ROUTE_A, HEARTBEAT, 4, ADSTRANS_SERVERCYCLE, 100_000)  # 10 ms
    clock.now += 5 * MS
    sent = 0
    for _ in range(100):  # 100 ms in 1 ms steps
        notifier.poll(clock.now)
        sent += len(sink.take())
        clock.now += MS
    assert sent == 10
    assert client.notifications[h].period_ns == 10 * MS


def test_cycle_times_below_the_minimum_run_at_the_minimum(notifier: Notifier) -> None:
    client = notifier.client(10, Sink())
    _, h0 = client.add(ROUTE_A, 0, 8, ADSTRANS_SERVERCYCLE, 0)
    _, h1 = client.add(ROUTE_A, 0, 8, ADSTRANS_SERVERCYCLE, 1)
    assert client.notifications[h0].period_ns == MS == client.notifications[h1].period_ns


def test_samples_due_together_share_a_frame_per_route(notifier: Notifier, clock: Clock) -> None:
    sink = Sink()
    client = notifier.client(10, sink)
    _, a = client.add(ROUTE_A, HEARTBEAT, 4, ADSTRANS_SERVERCYCLE, 10_000)
    _, b = client.add(ROUTE_A, 0, 8, ADSTRANS_SERVERCYCLE, 10_000)
    _, c = client.add(ROUTE_B, 0, 8, ADSTRANS_SERVERONCHA, 10_000)
    clock.now += 5 * MS
    notifier.poll(clock.now)
    decoded = sink.take()
    assert len(decoded) == 2
    by_port = {h.target_port: n for h, n in decoded}
    assert [s.handle for s in by_port[30000].stamps[0].samples] == [a, b]
    assert len(by_port[30000].stamps) == 1
    assert [s.handle for s in by_port[30001].stamps[0].samples] == [c]


def test_next_due_time_and_the_half_cycle_horizon(notifier: Notifier, clock: Clock) -> None:
    client = notifier.client(10, Sink())
    assert notifier.poll(clock.now) is None
    client.add(ROUTE_A, 0, 8, ADSTRANS_SERVERCYCLE, 100_000)
    start = clock.now
    assert notifier.poll(clock.now) == start + 5 * MS
    # 0.4 ms early is within half a cycle: taken now, next due one period after the due time.
    assert notifier.poll(start + 5 * MS - 400_000) == start + 15 * MS


def test_missed_cycles_are_not_caught_up(notifier: Notifier, clock: Clock) -> None:
    sink = Sink()
    client = notifier.client(10, sink)
    client.add(ROUTE_A, 0, 8, ADSTRANS_SERVERCYCLE, 10_000)
    clock.now += 50 * MS
    assert notifier.poll(clock.now) == clock.now + MS
    assert len(sink.take()) == 1


def test_deleted_notifications_stop(notifier: Notifier, clock: Clock) -> None:
    sink = Sink()
    client = notifier.client(10, sink)
    _, h = client.add(ROUTE_A, 0, 8, ADSTRANS_SERVERCYCLE, 10_000)
    clock.now += 5 * MS
    notifier.poll(clock.now)
    assert len(sink.take()) == 1
    assert client.delete(h) == 0
    assert client.delete(h) == AdsErrorCode.NOTIFICATION_HANDLE_INVALID
    clock.now += 5 * MS
    assert notifier.poll(clock.now) is None
    assert sink.frames == [] and notifier.client_count == 0


def test_limits_and_modes(notifier: Notifier) -> None:
    client = notifier.client(2, Sink())
    assert client.add(ROUTE_A, 0, 8, ADSTRANS_CLIENT1REQ, 0)[0] == (
        AdsErrorCode.TRANS_MODE_NOT_SUPPORTED
    )
    assert client.add(ROUTE_A, 0, 8, ADSTRANS_SERVERCYCLE, 0)[0] == 0
    assert client.add(ROUTE_A, 0, 8, ADSTRANS_SERVERCYCLE, 0)[0] == 0
    assert client.add(ROUTE_A, 0, 8, ADSTRANS_SERVERCYCLE, 0) == (AdsErrorCode.NO_MORE_HANDLES, 0)
    other = notifier.client(2, Sink())
    _, h = other.add(ROUTE_A, 0, 8, ADSTRANS_SERVERCYCLE, 0)
    assert h not in client.notifications  # handles are unique on the server


def test_back_pressure_drops_samples_and_resends_changes(
    notifier: Notifier, clock: Clock, image: ProcessImage
) -> None:
    sink = Sink()
    client = notifier.client(10, sink)
    _, h = client.add(ROUTE_A, HEARTBEAT, 4, ADSTRANS_SERVERONCHA, 0)
    put_u32(image, HEARTBEAT, 1)
    sink.accept = False
    clock.now += 5 * MS
    notifier.poll(clock.now)
    assert client.dropped == 1
    sink.accept = True
    clock.now += MS
    notifier.poll(clock.now)  # unchanged, but the dropped value is sent once writable
    assert samples(sink.take()) == [(h, struct.pack("<I", 1))]


def test_close_detaches_and_a_missing_sink_sends_nothing(notifier: Notifier, clock: Clock) -> None:
    client = ClientNotifications(notifier, 5)
    client.add(ROUTE_A, 0, 8, ADSTRANS_SERVERCYCLE, 0)
    clock.now += 10 * MS
    assert notifier.poll(clock.now) is not None
    client.close()
    assert len(client) == 0 and notifier.client_count == 0


def test_status_is_sampled_under_the_seqlock(
    notifier: Notifier, clock: Clock, image: ProcessImage
) -> None:
    sink = Sink()
    client = notifier.client(10, sink)
    _, h = client.add(ROUTE_A, 0, 8, ADSTRANS_SERVERONCHA, 0, seqlocked=True)
    status = bytearray(ST_TWIN_STATUS.size)
    struct.pack_into("<Q", status, 0, 99)
    image.publish_status(status)
    clock.now += 5 * MS
    notifier.poll(clock.now)
    assert samples(sink.take()) == [(h, struct.pack("<Q", 99))]


def test_virtual_sources(notifier: Notifier, clock: Clock) -> None:
    sink = Sink()
    client = notifier.client(10, sink)
    value = [b"\x05\x00\x00\x00"]
    _, h = client.add(ROUTE_A, 0, 4, ADSTRANS_SERVERONCHA, 0, source=lambda: value[0])
    clock.now += 5 * MS
    notifier.poll(clock.now)
    value[0] = b"\x06\x00\x00\x00"
    clock.now += MS
    notifier.poll(clock.now)
    assert samples(sink.take()) == [(h, b"\x05\x00\x00\x00"), (h, b"\x06\x00\x00\x00")]


def test_settings_are_validated(image: ProcessImage) -> None:
    with pytest.raises(ConfigError):
        Notifier(image, min_cycle_ns=0)
    with pytest.raises(ConfigError):
        Notifier(image, first_delay_ns=-1)
    with pytest.raises(ConfigError):
        ClientNotifications(Notifier(image), -1)


async def until(predicate: Callable[[], bool], timeout_s: float = 10.0) -> None:
    """Poll ``predicate`` on the event loop until it holds (AssertionError after the timeout)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        await asyncio.sleep(0.005)


def test_the_task_delivers_and_survives_errors(image: ProcessImage) -> None:
    errors: list[BaseException] = []

    async def main() -> tuple[int, int]:
        notifier = Notifier(image, first_delay_ns=2 * MS, on_error=errors.append)
        sink = Sink()
        task = asyncio.create_task(notifier.run())
        await asyncio.sleep(0.01)  # idle: waits for a notification
        broken = notifier.client(10, sink)

        def bug() -> bytes:
            raise ZeroDivisionError

        broken.add(ROUTE_B, 0, 8, ADSTRANS_SERVERCYCLE, 20_000, source=bug)
        client = notifier.client(10, sink)
        client.add(ROUTE_A, 0, 8, ADSTRANS_SERVERCYCLE, 20_000)  # 2 ms
        # The broken client is polled first: the other still gets data.
        await until(lambda: len(sink.frames) >= 10 and bool(errors))
        during = len(sink.frames)
        broken.close()
        before = len(sink.frames)
        await until(lambda: len(sink.frames) - before >= 10)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        return during, before, len(sink.frames)

    during, before, after = asyncio.run(main())
    assert errors and isinstance(errors[0], ZeroDivisionError)
    assert during >= 10
    assert after - before >= 10
