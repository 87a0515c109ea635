"""Controlled stops of the TwinLoop: underrun, watchdog, HOLD / STOP / RESET, DONE."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from rt_loop_helpers import LoopRig, Params, smooth_circle_records

from shared.ads_contract import ControlCommand, LoopError, StatusFlag, TwinState
from shared.machine import Machine, PlantSpec

HOLD_GEN = int(StatusFlag.HOLD_GENERATED)


@pytest.fixture
def rig(damped_machine: Machine, mismatch_plant: PlantSpec) -> Iterator[LoopRig]:
    r = LoopRig(damped_machine, mismatch_plant)
    yield r
    r.close()


def start(rig: LoopRig, records: np.ndarray, params: Params | None = None) -> None:
    rig.client.set_params(params or Params())
    rig.client.write_records(records)
    rig.client.control(ControlCommand.START)


def check_smooth_stop(machine: Machine, applied: np.ndarray, hold_start: int) -> None:
    """Position, velocity and acceleration continuous, jerk within the machine's limit from the
    first generated command on, and at rest at the end."""
    dt = machine.cycle_time_s
    vel = np.diff(applied, axis=0) / dt
    acc = np.diff(vel, axis=0) / dt
    jerk = np.diff(acc, axis=0) / dt
    j_max = machine.limit_array("jerk_max")
    a_max = machine.limit_array("acceleration_max")
    v_max = machine.limit_array("velocity_max")
    # jerk[i] involves applied[i .. i+3]; from the first generated command on: i >= start - 3.
    assert np.all(np.abs(jerk[hold_start - 3 :]) <= j_max * (1 + 1e-6))
    assert np.all(np.abs(acc) <= a_max)
    assert np.all(np.abs(vel) <= v_max)  # no jump: a jump would be a huge velocity
    assert np.all(vel[-1] == 0.0) and np.all(acc[-1] == 0.0)


@pytest.mark.parametrize("feedback", [False, True])
def test_underrun_stops_smoothly(rig: LoopRig, feedback: bool) -> None:
    # The path is still at full feed when the records run out.
    records = smooth_circle_records(rig.machine, 600, stop_at_end=False, last=False)
    start(rig, records, Params(feedback=feedback))
    rig.run(600 + 400)
    samples = rig.all_samples()
    generated = (samples["nFlags"] & HOLD_GEN) != 0
    first = int(np.argmax(generated))
    assert first == len(records)
    assert np.all(generated[first:])
    assert np.all(samples["nFlags"][first:] & StatusFlag.UNDERRUN)
    assert np.array_equal(samples["nCycle"], np.arange(len(samples)))  # contiguous through it
    assert len(samples) < len(records) + 200  # the stop ended and so did the samples
    check_smooth_stop(rig.machine, samples["fAxisApplied"], first)
    # The plant followed without a jump either.
    step = np.abs(np.diff(samples["fAxisAct"], axis=0)) / rig.machine.cycle_time_s
    assert np.all(step <= rig.machine.limit_array("velocity_max"))
    status = rig.client.status()
    assert status["eState"] == TwinState.HOLDING
    assert status["nUnderruns"] == 1
    assert status["nFlags"] & StatusFlag.UNDERRUN
    assert not status["nFlags"] & StatusFlag.WATCHDOG
    # Held: the command no longer moves.
    assert np.all(samples["fAxisApplied"][-1] == samples["fAxisApplied"][-2])


def test_paused_client_trips_the_watchdog(rig: LoopRig) -> None:
    records = smooth_circle_records(rig.machine, 2000, stop_at_end=False, last=False)
    start(rig, records, Params(watchdog_s=0.2))
    rig.run(300)
    assert rig.client.status()["eState"] == TwinState.RUNNING
    # The client stops feeding, polling and beating; the ring still holds 1700 records.
    rig.run(500, beat=False, read_every=0)
    status = rig.client.status()
    assert status["eState"] == TwinState.HOLDING
    assert status["nFlags"] & StatusFlag.WATCHDOG
    assert not status["nFlags"] & StatusFlag.UNDERRUN
    assert status["nUnderruns"] == 0
    samples = rig.client.read_samples()
    tripped = int(np.argmax(samples["nFlags"] & StatusFlag.WATCHDOG))
    # Last beat at cycle 275 of the first batch; 0.2 s = 100 cycles later the hold begins.
    assert samples["nCycle"][tripped] == 275 + 101
    assert status["nJobCycle"] == samples["nCycle"][tripped]
    all_applied = np.concatenate([rig.all_samples(), samples])["fAxisApplied"]
    check_smooth_stop(rig.machine, all_applied, int(samples["nCycle"][tripped]))


def test_heartbeat_keeps_the_watchdog_quiet(rig: LoopRig) -> None:
    records = smooth_circle_records(rig.machine, 800)
    start(rig, records, Params(watchdog_s=0.1))
    rig.run(850)
    status = rig.client.status()
    assert status["eState"] == TwinState.DONE
    assert not status["nFlags"] & StatusFlag.WATCHDOG


def test_hold_then_stop_then_a_new_run(rig: LoopRig) -> None:
    records = smooth_circle_records(rig.machine, 1000, stop_at_end=False, last=False)
    start(rig, records)
    rig.run(200)
    seq = rig.client.control(ControlCommand.HOLD)
    rig.run(300)
    status = rig.client.status()
    assert status["nCommandAck"] == seq
    assert status["eState"] == TwinState.HOLDING
    assert not status["nFlags"] & (StatusFlag.UNDERRUN | StatusFlag.WATCHDOG)
    samples = rig.all_samples()
    first = int(np.argmax(samples["nFlags"] & HOLD_GEN))
    assert first == 200
    check_smooth_stop(rig.machine, samples["fAxisApplied"], first)
    # START is refused while holding; STOP drops the rest of the records and returns to IDLE.
    rig.client.control(ControlCommand.START)
    rig.run(1)
    status = rig.client.status()
    assert status["eState"] == TwinState.HOLDING
    assert status["nLastError"] == LoopError.COMMAND_REFUSED
    assert b"RESET" in status["sLastError"]
    rig.client.control(ControlCommand.STOP)
    rig.run(1)
    status = rig.client.status()
    assert status["eState"] == TwinState.IDLE
    assert status["nCmdFill"] == 0
    assert rig.client.read_index == rig.client.written
    # A new run starts from rest at its first record.
    again = smooth_circle_records(rig.machine, 300, centre_m=(0.01, 0.0, 0.0))
    start(rig, again)
    rig.run(320)
    status = rig.client.status()
    assert status["eState"] == TwinState.DONE
    assert status["nJobCycle"] == 300
    assert status["nLastError"] == 0


def test_stop_while_running_ends_in_idle_after_the_ramp(rig: LoopRig) -> None:
    records = smooth_circle_records(rig.machine, 1000, stop_at_end=False, last=False)
    start(rig, records)
    rig.run(300)
    rig.client.control(ControlCommand.STOP)
    rig.run(1)
    assert rig.client.status()["eState"] == TwinState.HOLDING  # still braking
    rig.run(300)
    status = rig.client.status()
    assert status["eState"] == TwinState.IDLE
    assert status["nCmdFill"] == 0
    samples = rig.all_samples()
    check_smooth_stop(rig.machine, samples["fAxisApplied"], 300)


def test_reset_clears_sticky_flags_and_maxima(rig: LoopRig) -> None:
    records = smooth_circle_records(rig.machine, 300, stop_at_end=False, last=False)
    start(rig, records)
    rig.run(450, late_ns=50_000)
    status = rig.client.status()
    assert status["nFlags"] & StatusFlag.UNDERRUN and status["fLateMax_us"] == 50.0
    rig.client.control(ControlCommand.RESET)
    rig.run(1, late_ns=1_000)
    status = rig.client.status()
    assert status["eState"] == TwinState.IDLE
    assert status["nFlags"] == 0
    assert status["fLateMax_us"] == 1.0
    assert status["nUnderruns"] == 1  # counts stay
    # RESET is refused while running.
    rig.client.control(ControlCommand.STOP)
    rig.run(1)
    start(rig, smooth_circle_records(rig.machine, 500, last=False))
    rig.run(10)
    rig.client.control(ControlCommand.RESET)
    rig.run(1)
    status = rig.client.status()
    assert status["eState"] == TwinState.RUNNING
    assert status["nLastError"] == LoopError.COMMAND_REFUSED


def test_done_holds_the_last_command(rig: LoopRig) -> None:
    records = smooth_circle_records(rig.machine, 400)
    start(rig, records)
    rig.run(1400)
    status = rig.client.status()
    assert status["eState"] == TwinState.DONE
    assert len(rig.all_samples()) == 400
    # The plant kept running on the held command (the last one applied) and settled onto it.
    held = rig.all_samples()["fAxisApplied"][-1]
    # Within one encoder count (C: 2 pi / 2^17 = 48 µrad) plus what friction leaves.
    tol = np.array(rig.machine.encoder_resolution) + 2e-6
    assert np.all(np.abs(status["fAxisAct"] - held) <= tol)


def test_control_commands_are_acted_on_once_per_sequence(rig: LoopRig) -> None:
    records = smooth_circle_records(rig.machine, 500, last=False)
    start(rig, records)
    rig.run(20)
    assert rig.client.status()["nJobCycle"] == 20
    rig.run(20)  # the same sequence number again: not a second START
    status = rig.client.status()
    assert status["nJobCycle"] == 40 and status["nLastError"] == 0
    rig.client.control(ControlCommand.NONE)
    rig.run(1)
    assert rig.client.status()["eState"] == TwinState.RUNNING


def test_reset_after_a_watchdog_hold_empties_the_ring(rig: LoopRig) -> None:
    # The twin died mid-run: the watchdog held the axes with 1700 records still queued.
    records = smooth_circle_records(rig.machine, 2000, stop_at_end=False, last=False)
    start(rig, records, Params(watchdog_s=0.2))
    rig.run(300)
    rig.run(500, beat=False, read_every=0)
    status = rig.client.status()
    assert status["eState"] == TwinState.HOLDING and status["nCmdFill"] > 1000
    rig.client.control(ControlCommand.RESET)
    rig.run(1)
    status = rig.client.status()
    assert status["eState"] == TwinState.IDLE
    assert status["nCmdFill"] == 0 and rig.client.read_index == rig.client.written
    # The next run starts from its own first record.
    again = smooth_circle_records(rig.machine, 300, centre_m=(0.01, 0.0, 0.0))
    start(rig, again)
    rig.run(320)
    status = rig.client.status()
    assert status["eState"] == TwinState.DONE and status["nJobCycle"] == 300
    assert status["nLastError"] == 0


def test_reset_during_a_controlled_stop_waits_for_rest(rig: LoopRig) -> None:
    records = smooth_circle_records(rig.machine, 1000, stop_at_end=False, last=False)
    start(rig, records)
    rig.run(200)
    rig.client.control(ControlCommand.HOLD)
    rig.run(1)
    assert rig.loop._stop.active  # braking from full feed
    rig.client.control(ControlCommand.RESET)
    rig.run(1)
    status = rig.client.status()
    assert status["eState"] == TwinState.HOLDING  # the axes brake to rest first
    rig.run(300)
    status = rig.client.status()
    assert status["eState"] == TwinState.IDLE and status["nCmdFill"] == 0
    assert status["nFlags"] == 0 and status["nLastError"] == 0
    assert not rig.loop._stop.active  # IDLE only once the axes are at rest
