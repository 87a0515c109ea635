"""Who may connect to the ADS server and how many: exposure policy, per-host and total limits.

ADS has no authentication, so exposure is decided here: a server bound to loopback accepts
loopback peers only (unless ``allowed_hosts`` names others); a server bound beyond loopback
needs an ``allowed_hosts`` list or the explicit ``allow_any_host`` opt-out, which is logged
loudly at start (:func:`check_exposure`).

:class:`Admission` keeps the open connections per host. A new connection beyond
``max_connections_per_host`` (or ``max_connections``) takes the place of the least recently
active connection of that host (of the whole server) if that one has been idle for
``evict_idle_ns`` (a connection that never sent anything counts from its accept); at the total
limit a host holding fewer connections than the largest one takes a connection from that one
(fair share). Otherwise the new connection is refused. So idle or abandoned connections lock a
new client out for at most ``evict_idle_ns``, another host never, and a busy client is not
displaced by a newcomer from the same host.
"""

from __future__ import annotations

import ipaddress
from collections.abc import Iterable, Iterator
from typing import Protocol

from shared.errors import ConfigError

__all__ = ["Admission", "Peer", "check_exposure", "is_loopback"]


class Peer(Protocol):
    """What admission reads of a connection."""

    @property
    def host(self) -> str:
        """The peer's IP address (normalised text)."""

    @property
    def last_active_ns(self) -> int:
        """Monotonic ns of the accept, the last bytes received or notification the peer took."""


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and IPv4-mapped loopback addresses."""
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        return False
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        address = address.ipv4_mapped
    return address.is_loopback


def check_exposure(bind_host: str, allowed_hosts: Iterable[str], allow_any_host: bool) -> None:
    """Refuse a server bound beyond loopback without an allow-list or the explicit opt-out.

    Raises
    ------
    ConfigError
        ``bind_host`` is not a loopback address, ``allowed_hosts`` is empty and
        ``allow_any_host`` is False.
    """
    if is_loopback(bind_host) or tuple(allowed_hosts) or allow_any_host:
        return
    raise ConfigError(
        f"ADS server bound to {bind_host} (beyond loopback) has no authentication: set "
        "allowed_hosts (RT_ALLOWED_HOSTS) to the client addresses, or allow_any_host "
        "(RT_ALLOW_ANY_HOST=true) to accept any host"
    )


class Admission:
    """Open connections by host, with the limits and the eviction rule of the module docstring.

    Parameters
    ----------
    max_connections : int
        Connections served at once.
    max_per_host : int
        Connections served at once from one IP address.
    evict_idle_ns : int
        A connection idle this long may be replaced by a new one.
    allowed_hosts : iterable of str
        IP addresses allowed to connect; empty = loopback peers only, unless ``allow_any_host``.
    allow_any_host : bool
        Accept every host when ``allowed_hosts`` is empty.
    """

    def __init__(
        self,
        max_connections: int,
        max_per_host: int,
        evict_idle_ns: int,
        allowed_hosts: Iterable[str] = (),
        allow_any_host: bool = False,
    ) -> None:
        if min(max_connections, max_per_host) < 1 or evict_idle_ns < 0:
            raise ConfigError(
                "admission limits must be >= 1 and evict_idle_ns >= 0, got "
                f"{max_connections}, {max_per_host}, {evict_idle_ns}"
            )
        self.max_connections = max_connections
        self.max_per_host = max_per_host
        self.evict_idle_ns = evict_idle_ns
        self.allowed_hosts = frozenset(normalise_host(h) for h in allowed_hosts)
        self.allow_any_host = allow_any_host
        self._by_host: dict[str, set[Peer]] = {}
        self._count = 0

    def __len__(self) -> int:
        return self._count

    def __iter__(self) -> Iterator[Peer]:
        for peers in self._by_host.values():
            yield from peers

    def host_count(self, host: str) -> int:
        return len(self._by_host.get(host, ()))

    def permitted(self, host: str) -> bool:
        """True if ``host`` may connect at all (allow-list or loopback policy)."""
        if self.allowed_hosts:
            return host in self.allowed_hosts
        return self.allow_any_host or is_loopback(host)

    def admit(self, peer: Peer, now_ns: int) -> tuple[bool, Peer | None]:
        """Count ``peer`` in if a slot is free or can be freed.

        Returns ``(admitted, victim)``: the victim (already removed from the books) is the
        connection to close to make room, or None.
        """
        host = peer.host
        victim: Peer | None = None
        mine = self._by_host.get(host, set())
        if len(mine) >= self.max_per_host:
            victim = self._replaceable(mine, now_ns)
            if victim is None:
                return False, None
        elif self._count >= self.max_connections:
            victim = self._replaceable(self, now_ns)
            if victim is None:
                largest = max(self._by_host.values(), key=len)
                if len(largest) > len(mine) + 1:
                    victim = min(largest, key=_activity)
            if victim is None:
                return False, None
        if victim is not None:
            self.remove(victim)
        self._by_host.setdefault(host, set()).add(peer)
        self._count += 1
        return True, victim

    def remove(self, peer: Peer) -> None:
        """Forget ``peer`` (idempotent)."""
        peers = self._by_host.get(peer.host)
        if peers is None or peer not in peers:
            return
        peers.discard(peer)
        self._count -= 1
        if not peers:
            del self._by_host[peer.host]

    def idle(self, now_ns: int, timeout_ns: int) -> list[Peer]:
        """Connections without activity for longer than ``timeout_ns``."""
        return [p for p in self if now_ns - p.last_active_ns > timeout_ns]

    def _replaceable(self, peers: Iterable[Peer], now_ns: int) -> Peer | None:
        candidates = [p for p in peers if now_ns - p.last_active_ns >= self.evict_idle_ns]
        return min(candidates, key=_activity) if candidates else None


def _activity(peer: Peer) -> int:
    return peer.last_active_ns


def normalise_host(host: str) -> str:
    """``host`` as :mod:`ipaddress` spells it (IPv4-mapped IPv6 as IPv4); unchanged if not an IP."""
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        return host
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        return str(address.ipv4_mapped)
    return str(address)
