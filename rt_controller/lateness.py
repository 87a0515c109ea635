"""The loop's lateness statistics: a fixed-bin histogram over a sliding window of cycles.

``fLateP99_us`` of the status comes from here: :meth:`LatenessWindow.add` is O(1) and allocates
nothing, so the 2 ms loop can call it every cycle.
"""

from __future__ import annotations

import math
from array import array

from shared.errors import ContractError

_BIN_EDGES_NS: tuple[tuple[int, int, int], ...] = (
    # (upper bound ns, bin width ns, first bin index): 1 µs bins to 100 µs, 10 µs to 1 ms,
    # 100 µs to 10 ms, 1 ms to 100 ms, then one overflow bin.
    (100_000, 1_000, 0),
    (1_000_000, 10_000, 100),
    (10_000_000, 100_000, 190),
    (100_000_000, 1_000_000, 280),
)
N_LATENESS_BINS = 371
_OVERFLOW_BIN = N_LATENESS_BINS - 1


def lateness_bin(late_ns: int) -> int:
    """Histogram bin of a lateness in ns (negative: bin 0; >= 100 ms: the overflow bin)."""
    if late_ns < 100_000:
        return late_ns // 1_000 if late_ns > 0 else 0
    if late_ns < 1_000_000:
        return 100 + (late_ns - 100_000) // 10_000
    if late_ns < 10_000_000:
        return 190 + (late_ns - 1_000_000) // 100_000
    if late_ns < 100_000_000:
        return 280 + (late_ns - 10_000_000) // 1_000_000
    return _OVERFLOW_BIN


def _bin_upper_us() -> list[float]:
    edges = [0.0] * N_LATENESS_BINS
    lower = 0
    for upper, width, first in _BIN_EDGES_NS:
        for i in range((upper - lower) // width):
            edges[first + i] = (lower + (i + 1) * width) / 1e3
        lower = upper
    edges[_OVERFLOW_BIN] = math.inf
    return edges


class LatenessWindow:
    """Sliding-window percentile of the cycles' lateness on a preallocated histogram.

    Each :meth:`add` is O(1) amortised and allocates nothing: the window is a ring of bin
    indices, the quantile a pointer into the histogram moved by one bin at a time.

    Parameters
    ----------
    window_cycles : int
        Cycles in the window (10 s at 2 ms: 5000).
    quantile : float
        0 < quantile < 1; the reported value is the upper edge of the smallest bin holding at
        least ``ceil(quantile n)`` of the ``n`` cycles in the window.
    """

    __slots__ = ("_above", "_allow_num", "_b", "_hist", "_n", "_pos", "_ring", "_upper", "_w")

    def __init__(self, window_cycles: int, quantile: float = 0.99) -> None:
        if window_cycles < 1:
            raise ContractError(f"window_cycles: expected >= 1, got {window_cycles}")
        if not 0.0 < quantile < 1.0:
            raise ContractError(f"quantile: expected 0 < q < 1, got {quantile}")
        self._w = window_cycles
        self._ring = array("H", [0] * window_cycles)
        self._hist = [0] * N_LATENESS_BINS
        self._upper = _bin_upper_us()
        self._allow_num = round((1.0 - quantile) * 1_000_000)
        self._n = 0
        self._pos = 0
        self._b = 0
        self._above = 0

    def reset(self) -> None:
        """Empty the window."""
        for i in range(N_LATENESS_BINS):
            self._hist[i] = 0
        self._n = 0
        self._pos = 0
        self._b = 0
        self._above = 0

    def add(self, late_ns: int) -> None:
        """Add one cycle's lateness (ns), dropping the oldest once the window is full."""
        x = lateness_bin(late_ns)
        hist = self._hist
        b = self._b
        above = self._above
        pos = self._pos
        if self._n == self._w:
            y = self._ring[pos]
            hist[y] -= 1
            if y > b:
                above -= 1
        else:
            self._n += 1
        self._ring[pos] = x
        pos += 1
        self._pos = 0 if pos == self._w else pos
        hist[x] += 1
        if x > b:
            above += 1
        allowed = self._n * self._allow_num // 1_000_000
        while above > allowed:
            b += 1
            above -= hist[b]
        while b > 0 and above + hist[b] <= allowed:
            above += hist[b]
            b -= 1
        self._b = b
        self._above = above

    @property
    def count(self) -> int:
        """Cycles in the window."""
        return self._n

    @property
    def quantile_bin(self) -> int:
        """Bin index of the current quantile."""
        return self._b

    def quantile_us(self, max_us: float) -> float:
        """The quantile in µs (upper bin edge; ``max_us`` for the overflow bin or if smaller)."""
        if self._n == 0:
            return 0.0
        upper = self._upper[self._b]
        return max_us if upper > max_us else upper
