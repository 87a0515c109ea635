"""ADS device notifications: each connection's subscriptions and the server's notifier task.

:class:`ClientNotifications` holds one connection's notifications (added and deleted by the
dispatcher, freed when the connection closes). :class:`Notifier` is the one task per server
that, every cycle, samples what is due: cyclic notifications (transmission mode 3) every
``cycle_time``, on-change ones (mode 4) whenever the bytes differ from the last ones sent,
checked every ``cycle_time``. Samples due in the same cycle go to a connection as one
DeviceNotification frame per AMS route (client address, addressed server address) holding one
FILETIME (UTC) stamp.

The first sample of a new notification (the current value, as TwinCAT sends it) is held back
by ``first_delay_ns``: AdsLib registers its callback only after it has processed the
AddDeviceNotification reply, and drops samples for handles it does not know yet.

What a connection may make the notifier spend is bounded by a :class:`NotificationBudget`:
the size of one sample and of all its samples together (checked when a notification is
added), and per second the bytes it is sent and the notifications examined for it (token
buckets holding one second's worth). A connection out of budget is not looked at until its
buckets have refilled; a connection whose output is full (``paused``) has its due samples
counted as dropped without being sampled or encoded.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeAlias

from rt_controller.ads.codec import (
    ReadableBuffer,
    encode_device_notification_frame,
    filetime_from_unix_ns,
)
from rt_controller.ads.constants import ADSTRANS_SERVERCYCLE, ADSTRANS_SERVERONCHA, AdsErrorCode
from rt_controller.image import ProcessImage
from shared.errors import ConfigError

__all__ = [
    "DEFAULT_BYTES_PER_S",
    "DEFAULT_CHECKS_PER_S",
    "DEFAULT_FIRST_SAMPLE_DELAY_NS",
    "DEFAULT_MAX_CLIENT_BYTES",
    "DEFAULT_MAX_NOTIFICATIONS",
    "DEFAULT_MAX_SAMPLE_BYTES",
    "DEFAULT_MIN_CYCLE_NS",
    "ClientNotifications",
    "Notification",
    "NotificationBudget",
    "Notifier",
    "Route",
]

#: Beckhoff's limit per ADS port (TcAdsDll docs); here per connection.
DEFAULT_MAX_NOTIFICATIONS = 550
#: Shortest notifier cycle, ns.
DEFAULT_MIN_CYCLE_NS = 1_000_000
#: Delay of a new notification's first sample, ns (see module docstring).
DEFAULT_FIRST_SAMPLE_DELAY_NS = 5_000_000

Route: TypeAlias = tuple[bytes, int, bytes, int]
"""(client NetId raw, client AMS port, addressed NetId raw, addressed AMS port)."""

Sink: TypeAlias = Callable[[bytes], bool]
"""Queues one whole frame on the connection; False if the connection cannot take it now."""

#: Defaults of :class:`NotificationBudget`: one sample, all of a connection's samples (bytes),
#: sample bytes sent and notifications examined per connection and second.
DEFAULT_MAX_SAMPLE_BYTES = 64 << 10
DEFAULT_MAX_CLIENT_BYTES = 256 << 10
DEFAULT_BYTES_PER_S = 2 << 20
DEFAULT_CHECKS_PER_S = 5_000

_OK = int(AdsErrorCode.NO_ERROR)
_NS_PER_S = 1_000_000_000


@dataclass(frozen=True, slots=True)
class NotificationBudget:
    """What one connection's notifications may cost (per connection, checked before spending).

    Parameters
    ----------
    max_sample_bytes : int
        Largest sample (AddDeviceNotification length); longer answers 0x705.
    max_total_bytes : int
        Sum of the lengths of a connection's notifications; beyond answers 0x716.
    bytes_per_s : int
        Sample bytes sent per second.
    checks_per_s : int
        Notifications examined (sampled, compared or dropped) per second.
    """

    max_sample_bytes: int = DEFAULT_MAX_SAMPLE_BYTES
    max_total_bytes: int = DEFAULT_MAX_CLIENT_BYTES
    bytes_per_s: int = DEFAULT_BYTES_PER_S
    checks_per_s: int = DEFAULT_CHECKS_PER_S

    def __post_init__(self) -> None:
        for name in ("max_sample_bytes", "max_total_bytes", "bytes_per_s", "checks_per_s"):
            if getattr(self, name) < 1:
                raise ConfigError(f"notification budget {name} must be >= 1")


class Notification:
    """One subscription: where its bytes come from, how often, and what was last sent.

    The value is ``length`` bytes of PLC memory at image ``offset`` (read under the seqlock if
    ``seqlocked``), or, for device-level groups (0xF008, 0xF100), ``source()``.
    """

    __slots__ = (
        "handle",
        "last",
        "length",
        "next_due_ns",
        "offset",
        "on_change",
        "period_ns",
        "route",
        "seqlocked",
        "source",
    )

    def __init__(
        self,
        handle: int,
        route: Route,
        offset: int,
        length: int,
        seqlocked: bool,
        source: Callable[[], bytes] | None,
        on_change: bool,
        period_ns: int,
        next_due_ns: int,
    ) -> None:
        self.handle = handle
        self.route = route
        self.offset = offset
        self.length = length
        self.seqlocked = seqlocked
        self.source = source
        self.on_change = on_change
        self.period_ns = period_ns
        self.next_due_ns = next_due_ns
        self.last: bytes | None = None


class ClientNotifications:
    """The notifications of one connection.

    Parameters
    ----------
    notifier : Notifier
        The server's notifier (assigns handles, samples and sends).
    limit : int
        Most notifications at once; one more answers 0x716.
    sink : callable or None
        Where frames go (set by the protocol once the transport exists).
    """

    __slots__ = (
        "_bytes_cap",
        "_bytes_tokens",
        "_check_tokens",
        "_checks_cap",
        "_notifier",
        "_refilled_ns",
        "dropped",
        "held",
        "limit",
        "notifications",
        "paused",
        "sink",
        "total_bytes",
    )

    def __init__(self, notifier: Notifier, limit: int, sink: Sink | None = None) -> None:
        if limit < 0:
            raise ConfigError(f"notification limit must be >= 0, got {limit}")
        self._notifier = notifier
        self.limit = limit
        self.sink = sink
        self.notifications: dict[int, Notification] = {}
        self.total_bytes = 0
        """Sum of the lengths of the notifications (bounded by ``max_total_bytes``)."""
        self.paused = False
        """True while the connection's output is full: due samples are dropped unsampled."""
        self.dropped = 0
        """Samples not sent because the connection's write buffer was full."""
        self.held = 0
        """Polls skipped because the connection was out of its per-second budget."""
        # Token buckets holding one second's worth, and at least one full poll.
        budget = notifier.budget
        self._bytes_cap = float(max(budget.bytes_per_s, budget.max_total_bytes))
        self._checks_cap = float(max(budget.checks_per_s, limit))
        self._bytes_tokens = self._bytes_cap
        self._check_tokens = self._checks_cap
        self._refilled_ns = notifier.clock()

    def __len__(self) -> int:
        return len(self.notifications)

    def add(
        self,
        route: Route,
        offset: int,
        length: int,
        trans_mode: int,
        cycle_time_100ns: int,
        *,
        seqlocked: bool = False,
        source: Callable[[], bytes] | None = None,
    ) -> tuple[int, int]:
        """Subscribe; returns ``(ADS result, handle)`` (handle 0 on error).

        ``trans_mode`` 3 (cyclic) or 4 (on change), else 0x713; ``cycle_time_100ns`` as on
        the wire (0 = every notifier cycle).
        """
        notifier = self._notifier
        if trans_mode not in (ADSTRANS_SERVERCYCLE, ADSTRANS_SERVERONCHA):
            return int(AdsErrorCode.TRANS_MODE_NOT_SUPPORTED), 0
        if length > notifier.budget.max_sample_bytes:
            return int(AdsErrorCode.INVALID_SIZE), 0
        if (
            len(self.notifications) >= self.limit
            or self.total_bytes + length > notifier.budget.max_total_bytes
        ):
            return int(AdsErrorCode.NO_MORE_HANDLES), 0
        handle = notifier.next_handle()
        period = max(cycle_time_100ns * 100, notifier.min_cycle_ns)
        self.notifications[handle] = Notification(
            handle,
            route,
            offset,
            length,
            seqlocked,
            source,
            trans_mode == ADSTRANS_SERVERONCHA,
            period,
            notifier.clock() + notifier.first_delay_ns,
        )
        self.total_bytes += length
        notifier.attach(self)
        return _OK, handle

    def delete(self, handle: int) -> int:
        """Cancel ``handle``: ADS result (0x714 if it is not one of this connection's)."""
        n = self.notifications.pop(handle, None)
        if n is None:
            return int(AdsErrorCode.NOTIFICATION_HANDLE_INVALID)
        self.total_bytes -= n.length
        return _OK

    def close(self) -> None:
        """Drop every notification and leave the notifier (the connection is gone)."""
        self.notifications.clear()
        self.total_bytes = 0
        self.sink = None
        self._notifier.detach(self)

    def pause(self) -> None:
        """The connection's output is full: drop due samples without sampling them."""
        self.paused = True

    def resume(self) -> None:
        """The output drained: send on-change values again (the client missed changes)."""
        self.paused = False
        for n in self.notifications.values():
            n.last = None
        if self.notifications:
            self._notifier.attach(self)

    def budget_wait(self, now_ns: int) -> int:
        """Refill the buckets; 0 if a poll is affordable now, else when it will be (ns)."""
        budget = self._notifier.budget
        elapsed_s = max(now_ns - self._refilled_ns, 0) / _NS_PER_S
        self._refilled_ns = now_ns
        self._check_tokens = min(
            self._checks_cap, self._check_tokens + elapsed_s * budget.checks_per_s
        )
        self._bytes_tokens = min(
            self._bytes_cap, self._bytes_tokens + elapsed_s * budget.bytes_per_s
        )
        checks_short = len(self.notifications) - self._check_tokens
        bytes_short = -self._bytes_tokens
        if checks_short <= 0 and bytes_short <= 0:
            return 0
        wait_s = max(checks_short / budget.checks_per_s, bytes_short / budget.bytes_per_s)
        return now_ns + max(int(wait_s * _NS_PER_S), 1)

    def charge(self, checks: int, sent_bytes: int) -> None:
        """Take one poll's cost from the buckets (they may go negative by one poll)."""
        self._check_tokens -= checks
        self._bytes_tokens -= sent_bytes


class Notifier:
    """Samples due notifications of every connection and sends them, one frame per route.

    Parameters
    ----------
    image : ProcessImage
        Where the values live.
    min_cycle_ns : int
        Shortest cycle; requested cycle times below it (and 0) run at this rate.
    first_delay_ns : int
        Delay of each new notification's first sample.
    clock : callable
        Monotonic ns (``time.monotonic_ns``); injectable for tests.
    wall_clock_ns : callable
        UTC ns since the Unix epoch for the FILETIME stamps (``time.time_ns``).
    on_error : callable or None
        Told about an exception while sampling (the task keeps running).
    budget : NotificationBudget
        Per-connection bounds (sizes, bytes and checks per second).
    """

    def __init__(
        self,
        image: ProcessImage,
        *,
        min_cycle_ns: int = DEFAULT_MIN_CYCLE_NS,
        first_delay_ns: int = DEFAULT_FIRST_SAMPLE_DELAY_NS,
        clock: Callable[[], int] = time.monotonic_ns,
        wall_clock_ns: Callable[[], int] = time.time_ns,
        on_error: Callable[[BaseException], None] | None = None,
        budget: NotificationBudget | None = None,
    ) -> None:
        if min_cycle_ns <= 0:
            raise ConfigError(f"notifier min cycle must be > 0 ns, got {min_cycle_ns}")
        if first_delay_ns < 0:
            raise ConfigError(f"first-sample delay must be >= 0 ns, got {first_delay_ns}")
        self._image = image
        self._mem = image.image
        self.min_cycle_ns = min_cycle_ns
        self.first_delay_ns = first_delay_ns
        self.clock = clock
        self._wall_clock_ns = wall_clock_ns
        self._on_error = on_error
        self.budget = budget if budget is not None else NotificationBudget()
        self._clients: dict[int, ClientNotifications] = {}
        self._next_handle = 1
        self._waiter: asyncio.Future[None] | None = None
        self._filetime = 0
        self.frames_sent = 0
        self.samples_sent = 0

    # ------------------------------------------------------------------ registry
    def next_handle(self) -> int:
        """A notification handle unique on this server (1, 2, ...; wraps at 2**32, skips 0)."""
        handle = self._next_handle
        self._next_handle = handle + 1 if handle < 0xFFFFFFFF else 1
        return handle

    def client(
        self, limit: int = DEFAULT_MAX_NOTIFICATIONS, sink: Sink | None = None
    ) -> ClientNotifications:
        """The notification set of a new connection."""
        return ClientNotifications(self, limit, sink)

    def attach(self, client: ClientNotifications) -> None:
        """``client`` has notifications: sample it, and reschedule the task now."""
        self._clients[id(client)] = client
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    def detach(self, client: ClientNotifications) -> None:
        self._clients.pop(id(client), None)

    @property
    def client_count(self) -> int:
        return len(self._clients)

    # ------------------------------------------------------------------ sampling
    def poll(self, now_ns: int) -> int | None:
        """Sample and send everything due by ``now_ns``; the next due time (ns) or None.

        Notifications due within half a minimum cycle are taken now, so near-coincident
        cycles share a frame. A failure in one connection's sampling is reported to
        ``on_error`` and does not stop the others.
        """
        horizon = now_ns + self.min_cycle_ns // 2
        next_due: int | None = None
        self._filetime = 0
        for key, client in list(self._clients.items()):
            if not client.notifications:
                del self._clients[key]
                continue
            try:
                due = self._poll_client(client, now_ns, horizon)
            except Exception as exc:
                if self._on_error is None:
                    raise
                self._on_error(exc)
                due = now_ns + self.min_cycle_ns
            if next_due is None or due < next_due:
                next_due = due
        return next_due

    def _poll_client(self, client: ClientNotifications, now_ns: int, horizon: int) -> int:
        notifications = client.notifications
        wait = client.budget_wait(now_ns)
        if wait:
            client.held += 1
            return wait
        sink = None if client.paused else client.sink
        batches: dict[Route, list[tuple[int, bytes]]] | None = None
        next_due = -1
        sent_bytes = 0
        for n in notifications.values():
            due = n.next_due_ns
            if due <= horizon:
                due += n.period_ns
                if due <= now_ns:
                    due = now_ns + n.period_ns
                n.next_due_ns = due
                if sink is not None:
                    data = self._sample(n)
                    if data is not None:
                        if batches is None:
                            batches = {}
                        batches.setdefault(n.route, []).append((n.handle, data))
                        sent_bytes += n.length
                elif client.sink is not None:  # output full: nothing sampled or encoded
                    client.dropped += 1
                    n.last = None
            if next_due < 0 or due < next_due:
                next_due = due
        client.charge(len(notifications), sent_bytes)
        if batches and sink is not None:
            if not self._filetime:
                self._filetime = filetime_from_unix_ns(self._wall_clock_ns())
            for route, samples in batches.items():
                frame = encode_device_notification_frame(
                    route[0], route[1], route[2], route[3], self._filetime, samples
                )
                if sink(frame):
                    self.frames_sent += 1
                    self.samples_sent += len(samples)
                else:
                    client.dropped += len(samples)
                    for handle, _ in samples:  # resend on-change values once writable
                        dropped = notifications.get(handle)
                        if dropped is not None:
                            dropped.last = None
        return next_due

    def _sample(self, n: Notification) -> bytes | None:
        """Current bytes of ``n`` if they are to be sent (always for cyclic ones)."""
        current: ReadableBuffer
        if n.source is not None:
            current = n.source()
        elif n.seqlocked:
            current = self._image.read(n.offset, n.length)
        else:
            current = self._mem[n.offset : n.offset + n.length]
        if n.on_change:
            if n.last is not None and current == n.last:
                return None
            data = bytes(current)
            n.last = data
            return data
        return bytes(current)

    async def run(self) -> None:
        """Sample forever: wake at the earliest due time, or when a notification is added."""
        loop = asyncio.get_running_loop()
        clock = self.clock
        while True:
            try:
                next_due = self.poll(clock())
            except Exception as exc:  # a bug here must not stop notifications for good
                if self._on_error is not None:
                    self._on_error(exc)
                next_due = clock() + self.min_cycle_ns
            waiter: asyncio.Future[None] = loop.create_future()
            self._waiter = waiter
            timer = None
            if next_due is not None:
                delay_s = max(next_due - clock(), 0) / 1e9
                timer = loop.call_later(delay_s, _wake, waiter)
            try:
                await waiter
            finally:
                self._waiter = None
                if timer is not None:
                    timer.cancel()


def _wake(waiter: asyncio.Future[None]) -> None:
    if not waiter.done():
        waiter.set_result(None)
