"""The loop's own bookkeeping: sliding-window lateness percentile, overruns, no allocation."""

from __future__ import annotations

import gc
import math
import random
import sys

import pytest
from rt_loop_helpers import LoopRig, Params, smooth_circle_records

from rt_controller.lateness import N_LATENESS_BINS, LatenessWindow, lateness_bin
from shared.ads_contract import ControlCommand, TwinState
from shared.machine import Machine, PlantSpec


def reference_quantile_bin(values: list[int], q: float = 0.99) -> int:
    bins = sorted(lateness_bin(v) for v in values)
    return bins[math.ceil(q * len(bins)) - 1]


def test_lateness_bins_cover_the_range_monotonically() -> None:
    edges = [-5, 0, 999, 1_000, 99_999, 100_000, 999_999, 1_000_000, 9_999_999, 10_000_000]
    edges += [99_999_999, 100_000_000, 10**12]
    bins = [lateness_bin(v) for v in edges]
    assert bins == sorted(bins)
    assert bins[0] == 0 and bins[-1] == N_LATENESS_BINS - 1
    assert lateness_bin(12_345) == 12
    assert lateness_bin(150_000) == 105
    assert lateness_bin(2_500_000) == 205


@pytest.mark.parametrize("window", [1, 100, 5000])
def test_sliding_p99_matches_a_sorted_reference(window: int) -> None:
    rng = random.Random(window)
    w = LatenessWindow(window)
    seen: list[int] = []
    for k in range(3 * window + 500):
        # Mostly tens of µs, sometimes a ms-scale stall, once in a while a long one.
        r = rng.random()
        late = int(rng.expovariate(1 / 9_000))
        if r < 0.02:
            late = rng.randrange(100_000, 5_000_000)
        elif r < 0.0005:
            late = rng.randrange(10_000_000, 200_000_000)
        w.add(late)
        seen.append(late)
        if k % 37 == 0 or k > 3 * window + 450:
            assert w.quantile_bin == reference_quantile_bin(seen[-window:]), k
    assert w.count == window


def test_window_reports_upper_bin_edges() -> None:
    w = LatenessWindow(100)
    for _ in range(100):
        w.add(20_500)
    assert w.quantile_us(1e9) == 21.0
    assert w.quantile_us(20.5) == 20.5  # never above the maximum seen
    w.add(300_000_000)
    assert w.quantile_us(300_000.0) == 21.0  # one in a hundred: still the 99th percentile
    w.reset()
    assert w.quantile_us(1.0) == 0.0


def test_overruns_count_cycles_late_by_more_than_a_period(
    damped_machine: Machine, mismatch_plant: PlantSpec
) -> None:
    rig = LoopRig(damped_machine, mismatch_plant)
    try:
        for late in (0, 1_999_999, 2_000_000, 2_000_001, 50_000_000, 10):
            rig.loop.step(rig.now_ns, late)
        assert rig.loop.overruns == 2
        assert rig.client.status()["nOverruns"] == 2
    finally:
        rig.close()


def test_steady_cycles_allocate_nothing_that_lasts(
    damped_machine: Machine, mismatch_plant: PlantSpec
) -> None:
    rig = LoopRig(damped_machine, mismatch_plant)
    try:
        records = smooth_circle_records(damped_machine, 7000, last=False)
        rig.client.set_params(Params(feedback=True, watchdog_s=100.0))  # no beats here
        rig.client.write_records(records[:4000])
        rig.client.control(ControlCommand.START)
        loop = rig.loop
        step = loop.step
        now = rig.now_ns
        dt = rig.cycle_ns
        # Warm-up until the contour estimator's ring of 4096 reference points is full (until
        # then each push keeps 6 new floats), past first-run paths and the adaptive interpreter.
        for k in range(4500):
            if k == 3000:
                rig.client.write_records(records[4000:])
            step(now, 1_000)
            now += dt
        gc.collect()
        gc.disable()
        try:
            tracked0 = gc.get_count()[0]
            blocks0 = sys.getallocatedblocks()
            for _ in range(2000):
                step(now, 1_000)
                now += dt
            tracked = gc.get_count()[0] - tracked0
            blocks = sys.getallocatedblocks() - blocks0
        finally:
            gc.enable()
        assert loop.state == TwinState.RUNNING
        # No container survives a cycle (gen-0 count = tracked allocations - deallocations; a
        # handful from the interpreter's own caches, far from one per cycle) and the heap does
        # not grow with the number of cycles.
        assert tracked < 20
        assert blocks < 50
    finally:
        rig.close()
