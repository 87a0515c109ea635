"""Malformed records, refused commands and internal errors: FAULT with a clear error, a
controlled hold, and never an exception out of TwinLoop.step."""

from __future__ import annotations

import math
import re
from collections.abc import Iterator

import numpy as np
import pytest
from rt_loop_helpers import LoopRig, Params, smooth_circle_records

from shared.ads_contract import ControlCommand, LoopError, StatusFlag, TwinState, symbol
from shared.machine import Machine, PlantSpec


@pytest.fixture
def rig(damped_machine: Machine, mismatch_plant: PlantSpec) -> Iterator[LoopRig]:
    r = LoopRig(damped_machine, mismatch_plant)
    yield r
    r.close()


def corrupt_nan_precomp(rec: np.ndarray) -> None:
    rec["fAxisPrecomp"][2] = math.nan


def corrupt_inf_tip(rec: np.ndarray) -> None:
    rec["fTipRef"][1] = math.inf


def corrupt_nan_cmd(rec: np.ndarray) -> None:
    rec["fAxisCmd"][0] = -math.inf


def corrupt_cycle(rec: np.ndarray) -> None:
    rec["nCycle"] += 1


def corrupt_orientation(rec: np.ndarray) -> None:
    rec["fOriRef"] = rec["fOriRef"] * 1.001


@pytest.mark.parametrize(
    ("corrupt", "code", "text"),
    [
        (corrupt_nan_precomp, LoopError.NON_FINITE_RECORD, b"record 250: fAxisPrecomp[2] = nan"),
        (corrupt_inf_tip, LoopError.NON_FINITE_RECORD, b"fTipRef[1] = inf not finite"),
        (corrupt_nan_cmd, LoopError.NON_FINITE_RECORD, b"fAxisCmd[0] = -inf"),
        (corrupt_cycle, LoopError.CYCLE_SEQUENCE, b"nCycle 251, expected 250"),
        (corrupt_orientation, LoopError.ORIENTATION_NOT_UNIT, b"fOriRef not unit, |O| = 1.001"),
    ],
)
def test_malformed_record_faults_with_a_controlled_hold(
    rig: LoopRig, corrupt: object, code: LoopError, text: bytes
) -> None:
    records = smooth_circle_records(rig.machine, 600, stop_at_end=False, last=False)
    corrupt(records[250])  # type: ignore[operator]
    rig.client.set_params(Params(feedback=False))
    rig.client.write_records(records)
    rig.client.control(ControlCommand.START)
    rig.run(500)
    status = rig.client.status()
    assert status["eState"] == TwinState.FAULT
    assert status["nLastError"] == code
    assert text in status["sLastError"]
    assert status["nJobCycle"] == 250
    assert rig.client.read_index == 250  # the bad record was not consumed
    samples = rig.all_samples()
    assert np.array_equal(samples["nCycle"], np.arange(len(samples)))
    assert np.all(samples["nFlags"][250:] & StatusFlag.HOLD_GENERATED)
    assert np.all(np.isfinite(samples["fAxisApplied"]))
    assert np.all(np.isfinite(samples["fTtpError"]))
    jerk = np.diff(samples["fAxisApplied"], 3, axis=0) / rig.machine.cycle_time_s**3
    assert np.all(np.abs(jerk[247:]) <= rig.machine.limit_array("jerk_max") * (1 + 1e-6))
    # RESET clears the fault; STOP drops the rest of the records.
    rig.client.control(ControlCommand.RESET)
    rig.run(1)
    status = rig.client.status()
    assert status["eState"] == TwinState.IDLE
    assert status["nLastError"] == 0 and status["sLastError"] == b""
    rig.client.control(ControlCommand.STOP)
    rig.run(1)
    assert rig.client.status()["nCmdFill"] == 0


def test_first_record_malformed_faults_without_samples(rig: LoopRig) -> None:
    records = smooth_circle_records(rig.machine, 10)
    corrupt_nan_precomp(records[0])
    rig.client.set_params(Params())
    rig.client.write_records(records)
    rig.client.control(ControlCommand.START)
    rig.run(20)
    assert rig.client.status()["eState"] == TwinState.FAULT
    assert len(rig.all_samples()) == 0


def test_ring_overflow_faults(rig: LoopRig) -> None:
    records = smooth_circle_records(rig.machine, 100, last=False)
    rig.client.set_params(Params())
    rig.client.write_records(records)
    rig.client.control(ControlCommand.START)
    rig.run(10)
    # A client that wrote past the ring: nCmdWriteIndex far beyond nCmdReadIndex + capacity.
    rig.image.write(symbol("GVL_Twin.nCmdWriteIndex").offset, np.array([10_000], "<u8").tobytes())
    rig.run(5)
    status = rig.client.status()
    assert status["eState"] == TwinState.FAULT
    assert status["nLastError"] == LoopError.RING_OVERFLOW
    assert b"ring overflow" in status["sLastError"]


def test_start_refusals_leave_the_state_unchanged(rig: LoopRig) -> None:
    c = rig.client
    c.set_params(Params())
    c.control(ControlCommand.START)
    rig.run(1)
    status = c.status()
    assert status["eState"] == TwinState.IDLE
    assert status["nLastError"] == LoopError.COMMAND_REFUSED
    assert b"command ring empty" in status["sLastError"]
    c.write_records(smooth_circle_records(rig.machine, 50))
    c.set_params(Params(du_max=(2e-5, 2e-5, 0.0, 2e-5, 2e-5)))
    c.control(ControlCommand.START)
    rig.run(1)
    status = c.status()
    assert status["eState"] == TwinState.IDLE
    assert status["nLastError"] == LoopError.INVALID_PARAMS
    assert b"fDuMax[2]" in status["sLastError"]
    c.set_params(Params(watchdog_s=math.nan))
    c.control(ControlCommand.START)
    rig.run(1)
    assert b"fWatchdog_s" in c.status()["sLastError"]
    # Feedback off: the gain and limits are not looked at.
    c.set_params(Params(k_ce=-1.0, du_max=(0.0,) * 5, feedback=False))
    c.control(ControlCommand.START)
    rig.run(60)
    status = c.status()
    assert status["eState"] == TwinState.DONE
    assert status["nLastError"] == 0


def test_unknown_command_is_reported(rig: LoopRig) -> None:
    off = symbol("GVL_Twin.stControl").offset
    rig.image.write(off, np.array([77, 1], "<u4").tobytes())
    rig.run(1)
    status = rig.client.status()
    assert status["nCommandAck"] == 1
    assert status["nLastError"] == LoopError.UNKNOWN_COMMAND
    assert status["eState"] == TwinState.IDLE


def test_internal_error_is_a_fault_not_an_exception(
    rig: LoopRig, monkeypatch: pytest.MonkeyPatch
) -> None:
    records = smooth_circle_records(rig.machine, 300, last=False)
    rig.client.set_params(Params())
    rig.client.write_records(records)
    rig.client.control(ControlCommand.START)
    rig.run(100)

    def broken(*args: object) -> None:
        raise OverflowError("cannot convert float infinity to integer")

    monkeypatch.setattr(rig.loop.plant, "step", broken)
    rig.run(50)  # must not raise
    status = rig.client.status()
    assert status["eState"] == TwinState.FAULT
    assert status["nLastError"] == LoopError.INTERNAL
    assert b"internal OverflowError: cannot convert" in status["sLastError"]
    assert status["nCycle"] == 150  # the status went on being published
    # A new run resets the plant and works again.
    monkeypatch.undo()
    rig.client.control(ControlCommand.STOP)
    rig.run(1)
    assert rig.client.status()["eState"] == TwinState.FAULT  # STOP drops, RESET clears
    rig.client.control(ControlCommand.RESET)
    rig.run(1)
    rig.client.write_records(smooth_circle_records(rig.machine, 50))
    rig.client.control(ControlCommand.START)
    rig.run(60)
    assert rig.client.status()["eState"] == TwinState.DONE


def test_following_error_faults_the_loop_and_the_others_stop(rig: LoopRig) -> None:
    records = smooth_circle_records(rig.machine, 600, stop_at_end=False, last=False)
    records["fAxisPrecomp"][200:, 0] += 0.050  # a 50 mm step the X motor cannot follow
    rig.client.set_params(Params(feedback=False))
    rig.client.write_records(records)
    rig.client.control(ControlCommand.START)
    rig.run(500)
    status = rig.client.status()
    assert status["eState"] == TwinState.FAULT
    assert status["nLastError"] == LoopError.FOLLOWING_ERROR
    assert re.fullmatch(rb"X following error \d+\.\d mm > window 20\.0 mm", status["sLastError"])
    assert status["nJobCycle"] == 201  # the record that tripped was consumed
    samples = rig.all_samples()
    assert np.array_equal(samples["nCycle"], np.arange(len(samples)))
    assert len(samples) > 210  # the controlled stop is sampled until it ends
    assert np.all(samples["nFlags"][201:] & StatusFlag.HOLD_GENERATED)
    assert np.all(samples["fMotorCurrent"][200:, 0] == 0.0)  # X drive disabled
    assert not rig.loop.plant.drive_enabled(0) and rig.loop.plant.drive_enabled(1)
    # The other axes brake within the limits from the applied motion.
    jerk = np.diff(samples["fAxisApplied"][:, 1:], 3, axis=0) / rig.machine.cycle_time_s**3
    assert np.all(np.abs(jerk[200:]) <= rig.machine.limit_array("jerk_max")[1:] * (1 + 1e-6))
    # RESET clears the error; the next START re-enables the drive (plant reset).
    rig.client.control(ControlCommand.STOP)
    rig.run(1)
    rig.client.control(ControlCommand.RESET)
    rig.run(1)
    rig.client.write_records(smooth_circle_records(rig.machine, 50))
    rig.client.control(ControlCommand.START)
    rig.run(60)
    assert rig.client.status()["eState"] == TwinState.DONE
    assert rig.loop.plant.drive_enabled(0)


def test_cycles_beyond_a_command_limit_are_flagged_and_counted(rig: LoopRig) -> None:
    records = smooth_circle_records(rig.machine, 300)
    records["fAxisPrecomp"][100:, 0] += 1e-6  # 1 µm step: jerk 125, -250, 125 m/s³
    rig.client.set_params(Params(feedback=False))
    rig.client.write_records(records)
    rig.client.control(ControlCommand.START)
    rig.run(320)
    status = rig.client.status()
    assert status["eState"] == TwinState.DONE
    assert status["nCmdLimitCycles"] == 3
    assert status["nFlags"] & StatusFlag.COMMAND_LIMIT
    samples = rig.all_samples()
    flagged = np.nonzero(samples["nFlags"] & StatusFlag.COMMAND_LIMIT)[0]
    assert flagged.tolist() == [100, 101, 102]
    assert np.array_equal(samples["fAxisApplied"], records["fAxisPrecomp"])
    # A new run counts from 0.
    rig.client.write_records(smooth_circle_records(rig.machine, 50))
    rig.client.control(ControlCommand.START)
    rig.run(60)
    assert rig.client.status()["nCmdLimitCycles"] == 0


def test_torque_offset_reaches_the_plant_bit_for_bit(rig: LoopRig) -> None:
    from rt_loop_helpers import assert_bit_equal, offline_run, sample_fields

    records = smooth_circle_records(rig.machine, 400)
    rng = np.random.default_rng(5)
    peak = np.array([s.servo.kt * s.drive.current_max_a for s in rig.spec.axes])
    records["fTorqueOffset"] = rng.normal(0.0, 0.01, (400, 5)) * peak
    params = Params()
    rig.client.set_params(params)
    rig.client.write_records(records)
    rig.client.control(ControlCommand.START)
    rig.run(420)
    assert rig.client.status()["eState"] == TwinState.DONE
    samples = rig.all_samples()
    assert len(samples) == 400
    assert_bit_equal(sample_fields(samples), offline_run(rig.machine, rig.spec, records, params))
    plain = records.copy()
    plain["fTorqueOffset"] = 0.0
    assert not np.array_equal(
        offline_run(rig.machine, rig.spec, plain, params)["act"], sample_fields(samples)["act"]
    )
