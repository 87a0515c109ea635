"""The 2 ms cycle as pure logic: one :meth:`TwinLoop.step` reads and writes the process image.

Timing lives elsewhere (:mod:`rt_controller.rt_process` calls :meth:`TwinLoop.step` on absolute
deadlines); here a cycle is a function of the image, the plant state and the clock value it is
given, so tests drive it cycle by cycle without real time.

A running cycle (state RUNNING, one record waiting) validates the record and hands it to
:class:`shared.online.OnlineCycle`, the per-cycle code the twin's offline runs use too::

    push the reference pose (fTipRef, fOriRef) into the contour estimator
    q_meas = plant.sense()                        encoder reading at the start of cycle k
    foot   = estimate(forward_kinematics(q_meas)) incremental foot-point search (Eq. 5-8)
    du     = feedback.correction(q_meas, foot)    Eq. 26 with the limiter (only if bFeedback)
    u      = record.fAxisPrecomp + du
    plant.step(u)                                 -> sample k (position, velocity, current)

and publishes the sample, then the status. Without a record (underrun), on watchdog, HOLD, STOP
or a fault, the command comes from :class:`~rt_controller.hold.JerkLimitedStop` instead; in IDLE,
DONE and HOLDING the plant keeps being stepped with the held command. The cyclic path allocates
no containers, logs nothing and lets no exception escape: the image is read and written through
``memoryview`` casts at the element indices :mod:`rt_controller.layout` computes once from the
contract.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable

from rt_controller.hold import JerkLimitedStop
from rt_controller.image import LOOP_HEARTBEAT_OFFSET, ProcessImage
from rt_controller.lateness import LatenessWindow
from rt_controller.layout import loop_indices
from shared.ads_contract import (
    ERROR_TEXT_LEN,
    ST_TWIN_STATUS,
    CommandFlag,
    ControlCommand,
    LoopError,
    StatusFlag,
    TwinState,
)
from shared.axes import N_AXES
from shared.errors import ContractError
from shared.feedback import ContourFeedback
from shared.machine import Machine
from shared.online import OnlineCycle
from shared.plant import Plant

ESTIMATOR_CAPACITY = 4096
"""Reference points the loop's contour estimator keeps (the foot must stay within 8.2 s)."""
UNIT_NORM_TOLERANCE = 1e-6
"""A record's ``fOriRef`` must satisfy ``| |O|² - 1 | <= UNIT_NORM_TOLERANCE``."""
DEFAULT_WATCHDOG_S = 1.0
LATENESS_WINDOW_S = 10.0

_IDLE = int(TwinState.IDLE)
_RUNNING = int(TwinState.RUNNING)
_HOLDING = int(TwinState.HOLDING)
_DONE = int(TwinState.DONE)
_FAULT = int(TwinState.FAULT)
_UNDERRUN = int(StatusFlag.UNDERRUN)
_WATCHDOG = int(StatusFlag.WATCHDOG)
_LIMITED = int(StatusFlag.FEEDBACK_LIMITED)
_HOLD_GEN = int(StatusFlag.HOLD_GENERATED)
_CMD_LIMIT = int(StatusFlag.COMMAND_LIMIT)
_LAST = int(CommandFlag.LAST)
_U32_MAX = 0xFFFF_FFFF


class TwinLoop:
    """The controller's cycle over a :class:`ProcessImage`: state machine, plant, statistics.

    Parameters
    ----------
    image : ProcessImage
        The shared block (attached; the loop writes only controller-owned symbols).
    machine : Machine
        The machine file: kinematics, limits (for the controlled stop), cycle time.
    plant : Plant
        The simulated "true" machine (from the plant file), same cycle time.
    watchdog_default_s : float
        Watchdog time used when ``stParams.fWatchdog_s`` is 0 at START, s.
    lateness_window_s : float
        Window of ``fLateP99_us``, s.
    estimator_capacity : int
        Reference points kept by the contour estimator.
    clock_ns : callable
        Clock for the compute time (``time.perf_counter_ns``).

    Attributes
    ----------
    state : int
        The :class:`TwinState` (``stStatus.eState``).
    cycles, overruns, underruns, samples_lost : int
        Counters since construction (as in the status).
    compute_total_ns : int
        Sum of every :meth:`step`'s duration, ns (mean compute time = this / cycles).
    error_text : str
        The last ``sLastError``.

    Notes
    -----
    Call :meth:`step` once per cycle with the cycle's wake-up time and lateness; call
    :meth:`close` before closing the image (it holds ``memoryview`` casts of the block).
    """

    def __init__(
        self,
        image: ProcessImage,
        machine: Machine,
        plant: Plant,
        *,
        watchdog_default_s: float = DEFAULT_WATCHDOG_S,
        lateness_window_s: float = LATENESS_WINDOW_S,
        estimator_capacity: int = ESTIMATOR_CAPACITY,
        clock_ns: Callable[[], int] = time.perf_counter_ns,
    ) -> None:
        if sys.byteorder != "little":  # pragma: no cover - the contract is little-endian
            raise ContractError("the process image views need a little-endian host")
        if plant.dt_s != machine.cycle_time_s:
            raise ContractError(
                f"plant cycle {plant.dt_s} s differs from the machine's {machine.cycle_time_s} s"
            )
        if not (math.isfinite(watchdog_default_s) and watchdog_default_s > 0.0):
            raise ContractError(f"watchdog_default_s: expected > 0, got {watchdog_default_s!r}")
        self.machine = machine
        self.plant = plant
        self.image = image
        self.cycle_time_s = machine.cycle_time_s
        self._cycle_ns = round(machine.cycle_time_s * 1e9)
        self._clock = clock_ns
        self._kin = machine.kinematics
        self._fb = ContourFeedback(machine.kinematics, 0.0, [1.0] * N_AXES)
        self._online = OnlineCycle(
            machine.kinematics,
            plant,
            self._fb,
            estimator_capacity,
            command_limits=machine.command_limits,
        )
        self._stop = JerkLimitedStop(machine.limits, machine.cycle_time_s)
        self._watchdog_default_ns = round(watchdog_default_s * 1e9)
        self._window = LatenessWindow(max(round(lateness_window_s / machine.cycle_time_s), 1))

        # Views of the image: doubles, u64 and u32 at their natural alignment.
        self._d = image.image.cast("d")
        self._q = image.image.cast("Q")
        self._w = image.image.cast("I")
        self._hdr = image.buf[0:64].cast("Q")
        self._hb_slot = LOOP_HEARTBEAT_OFFSET // 8
        self._ix = ix = loop_indices()

        # The status struct is built in a private buffer and published under the seqlock.
        self._status = bytearray(ST_TWIN_STATUS.size)
        self._sd = memoryview(self._status).cast("d")
        self._sq = memoryview(self._status).cast("Q")
        self._sw = memoryview(self._status).cast("I")

        # Per-cycle float buffers (plain lists, reused).
        self._ref = [0.0] * 6
        self._ur = [0.0] * N_AXES
        self._toff = [0.0] * N_AXES
        self._cmd = [0.0] * N_AXES
        self._pos = [0.0] * N_AXES
        self._vel = [0.0] * N_AXES
        self._cur = [0.0] * N_AXES
        self._u1 = [0.0] * N_AXES
        self._u2 = [0.0] * N_AXES
        self._u3 = [0.0] * N_AXES

        # State machine and counters.
        self.state = _IDLE
        self._flags = 0
        self._ack = self._w[ix.ctl_sequence]
        self._hb_last = self._w[ix.heartbeat]
        self._hb_time = 0
        self._watchdog_ns = self._watchdog_default_ns
        self._read_index = self._q[ix.cmd_read_index]
        self._sample_index = self._q[ix.sample_write_index]
        self._fb_on = False
        self._sampling = False
        self._pending_stop = False
        self._hold_flags = 0
        self._dead = False
        self._fault_seen = False
        self._job = 0
        self._run_cycle = 0
        self.cycles = 0
        self.overruns = 0
        self.underruns = 0
        self.samples_lost = 0
        self._fill = 0
        self._ttp = 0.0
        self._tori = 0.0
        self._late_max_us = 0.0
        self._compute_last_us = 0.0
        self._compute_max_us = 0.0
        self.compute_total_ns = 0
        self._last_error = 0
        self.error_text = ""
        self._act = self._pos
        plant.reset()
        plant.sense(self._pos)

    # ------------------------------------------------------------------ read-outs
    @property
    def late_max_us(self) -> float:
        """Largest lateness since start-up or the last RESET, µs."""
        return self._late_max_us

    @property
    def compute_max_us(self) -> float:
        """Largest compute time of one :meth:`step` since start-up or the last RESET, µs."""
        return self._compute_max_us

    @property
    def sample_index(self) -> int:
        """Samples published so far (``nSampleWriteIndex``)."""
        return self._sample_index

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        """Release the views of the image (call before :meth:`ProcessImage.close`)."""
        for view in (self._d, self._q, self._w, self._hdr, self._sd, self._sq, self._sw):
            view.release()

    # ------------------------------------------------------------------ the cycle
    def step(self, now_ns: int, late_ns: int = 0) -> None:
        """Run one cycle.

        Parameters
        ----------
        now_ns : int
            CLOCK_MONOTONIC at the cycle's wake-up, ns (watchdog and loop heartbeat).
        late_ns : int
            How late the wake-up was against its absolute deadline, ns; more than one cycle
            counts as an overrun.
        """
        t0 = self._clock()
        try:
            self._cycle(now_ns)
        except Exception as exc:  # the cycle must go on: a fault, never an escape
            self._on_exception(exc)
        try:
            self._publish(now_ns, late_ns)
        except Exception as exc:  # pragma: no cover - publishing has no failure path
            self._on_exception(exc)
        dt_ns = self._clock() - t0
        self.compute_total_ns += dt_ns
        dt_us = dt_ns * 1e-3
        self._compute_last_us = dt_us
        if dt_us > self._compute_max_us:
            self._compute_max_us = dt_us

    def _cycle(self, now_ns: int) -> None:
        ix = self._ix
        w32 = self._w
        seq = w32[ix.ctl_sequence]
        if seq != self._ack:
            self._control(w32[ix.ctl_command], seq, now_ns)
        hb = w32[ix.heartbeat]
        if hb != self._hb_last:
            self._hb_last = hb
            self._hb_time = now_ns
        stop = self._stop
        if self.state == _RUNNING and not stop.active:
            if now_ns - self._hb_time > self._watchdog_ns:
                self._begin_hold(_WATCHDOG)
            else:
                r = self._read_index
                fill = self._q[ix.cmd_write_index] - r
                if 0 < fill <= ix.command_capacity:
                    if self._consume(r):
                        return
                elif fill == 0:
                    self.underruns += 1
                    self._begin_hold(_UNDERRUN)
                else:
                    self._fault(
                        LoopError.RING_OVERFLOW,
                        f"nCmdWriteIndex {r + fill} vs nCmdReadIndex {r}: ring overflow",
                    )
        if self._dead:
            return
        # No record this cycle: the controlled stop's command, or the held one.
        cmd = self._cmd
        generated = stop.active
        if generated:
            stop.step(cmd)
        else:
            u1 = self._u1
            cmd[0] = u1[0]
            cmd[1] = u1[1]
            cmd[2] = u1[2]
            cmd[3] = u1[3]
            cmd[4] = u1[4]
        if self._sampling:
            # Still inside a run: the reference stands at its last pose, no correction.
            online = self._online
            online.run(cmd, self._ref, False)
            self._shift_history(online.applied)
            est = online.estimate
            self._ttp = est[0]
            self._tori = est[1]
            flags = self._hold_flags if generated else 0
            self._write_sample(flags | _CMD_LIMIT if online.over_limit else flags)
            self._act = online.position
        else:
            self.plant.step(cmd, self._pos, self._vel, self._cur)
            self._shift_history(cmd)
            self._act = self._pos
        if self.plant.fault_axis >= 0 and not self._fault_seen:
            self._drive_fault()
        if not stop.active:
            if self._sampling and self.state != _RUNNING:
                self._sampling = False
            if self._pending_stop:
                self._pending_stop = False
                self._drop_records()
                if self.state == _HOLDING:
                    self.state = _IDLE

    def _consume(self, r: int) -> bool:
        """Apply record ``r``; False if it is malformed (then the stop has begun)."""
        ix = self._ix
        d = self._d
        base = ix.commands + (r % ix.command_capacity) * ix.command_record
        i = base + ix.c_axis_cmd
        total = d[i] + d[i + 1] + d[i + 2] + d[i + 3] + d[i + 4]
        i = base + ix.c_precomp
        a0 = d[i]
        a1 = d[i + 1]
        a2 = d[i + 2]
        a3 = d[i + 3]
        a4 = d[i + 4]
        i = base + ix.c_torque_offset
        t0 = d[i]
        t1 = d[i + 1]
        t2 = d[i + 2]
        t3 = d[i + 3]
        t4 = d[i + 4]
        total += t0 + t1 + t2 + t3 + t4
        i = base + ix.c_tip_ref
        px = d[i]
        py = d[i + 1]
        pz = d[i + 2]
        oi = d[i + 3]
        oj = d[i + 4]
        ok = d[i + 5]
        total += a0 + a1 + a2 + a3 + a4 + px + py + pz + oi + oj + ok
        if total - total != 0.0:  # NaN or inf somewhere (or a sum that overflowed)
            bad = self._non_finite_field(base)
            if bad:
                self._fault(LoopError.NON_FINITE_RECORD, f"record {self._job}: {bad} not finite")
                return False
        job = self._job
        n_cycle = self._q[base + ix.c_cycle]
        if n_cycle != job:
            self._fault(
                LoopError.CYCLE_SEQUENCE,
                f"record at index {r}: nCycle {n_cycle}, expected {job}",
            )
            return False
        n2 = oi * oi + oj * oj + ok * ok
        if abs(n2 - 1.0) > UNIT_NORM_TOLERANCE:
            self._fault(
                LoopError.ORIENTATION_NOT_UNIT,
                f"record {job}: fOriRef not unit, |O| = {math.sqrt(n2):.9g}",
            )
            return False
        # Valid: only now does it become the run's reference and command.
        ur = self._ur
        ur[0] = a0
        ur[1] = a1
        ur[2] = a2
        ur[3] = a3
        ur[4] = a4
        ref = self._ref
        ref[0] = px
        ref[1] = py
        ref[2] = pz
        ref[3] = oi
        ref[4] = oj
        ref[5] = ok
        toff = self._toff
        toff[0] = t0
        toff[1] = t1
        toff[2] = t2
        toff[3] = t3
        toff[4] = t4
        if job == 0:
            self._begin_plant(ur)
        online = self._online
        fb_on = self._fb_on
        online.run(ur, ref, fb_on, toff)
        self._shift_history(online.applied)
        est = online.estimate
        self._ttp = est[0]
        self._tori = est[1]
        flags = _LIMITED if fb_on and self._fb.limited else 0
        self._write_sample(flags | _CMD_LIMIT if online.over_limit else flags)
        self._act = online.position
        r += 1
        self._read_index = r
        self._q[ix.cmd_read_index] = r
        self._job = job + 1
        if self.plant.fault_axis >= 0 and not self._fault_seen:
            self._drive_fault()
            return True
        if self._w[base * 2 + ix.c_flags] & _LAST:
            self.state = _DONE
            self._sampling = False
        return True

    def _shift_history(self, applied: list[float]) -> None:
        u1 = self._u3
        self._u3 = self._u2
        self._u2 = self._u1
        self._u1 = u1
        u1[0] = applied[0]
        u1[1] = applied[1]
        u1[2] = applied[2]
        u1[3] = applied[3]
        u1[4] = applied[4]

    def _write_sample(self, flags: int) -> None:
        ix = self._ix
        d = self._d
        qv = self._q
        idx = self._sample_index
        if idx - qv[ix.sample_read_index] >= ix.sample_capacity:
            self.samples_lost += 1
        base = ix.samples + (idx % ix.sample_capacity) * ix.sample_record
        qv[base + ix.s_cycle] = self._run_cycle
        online = self._online
        x = online.position
        i = base + ix.s_axis_act
        d[i] = x[0]
        d[i + 1] = x[1]
        d[i + 2] = x[2]
        d[i + 3] = x[3]
        d[i + 4] = x[4]
        x = online.velocity
        i = base + ix.s_axis_vel
        d[i] = x[0]
        d[i + 1] = x[1]
        d[i + 2] = x[2]
        d[i + 3] = x[3]
        d[i + 4] = x[4]
        x = online.current
        i = base + ix.s_motor_current
        d[i] = x[0]
        d[i + 1] = x[1]
        d[i + 2] = x[2]
        d[i + 3] = x[3]
        d[i + 4] = x[4]
        x = online.applied
        i = base + ix.s_axis_applied
        d[i] = x[0]
        d[i + 1] = x[1]
        d[i + 2] = x[2]
        d[i + 3] = x[3]
        d[i + 4] = x[4]
        x = online.correction
        i = base + ix.s_feedback
        d[i] = x[0]
        d[i + 1] = x[1]
        d[i + 2] = x[2]
        d[i + 3] = x[3]
        d[i + 4] = x[4]
        d[base + ix.s_ttp_error] = self._ttp
        d[base + ix.s_tori_error] = self._tori
        w32 = self._w
        w32[base * 2 + ix.s_iterations] = int(online.estimate[2])
        w32[base * 2 + ix.s_flags] = flags
        self._flags |= flags
        idx += 1
        self._sample_index = idx
        qv[ix.sample_write_index] = idx
        self._run_cycle += 1

    def _publish(self, now_ns: int, late_ns: int) -> None:
        ix = self._ix
        self.cycles += 1
        if late_ns > self._cycle_ns:
            self.overruns += 1
        late_us = late_ns * 1e-3
        if late_us > self._late_max_us:
            self._late_max_us = late_us
        window = self._window
        window.add(late_ns)
        sq = self._sq
        sd = self._sd
        sw = self._sw
        sq[0] = self.cycles
        sq[1] = self._job
        sq[2] = self.overruns
        sq[3] = 0
        sq[4] = self.samples_lost
        sd[5] = late_us
        sd[6] = self._late_max_us
        sd[7] = window.quantile_us(self._late_max_us)
        sd[8] = self._compute_last_us
        sd[9] = self._compute_max_us
        pos = self._act
        sd[10] = pos[0]
        sd[11] = pos[1]
        sd[12] = pos[2]
        sd[13] = pos[3]
        sd[14] = pos[4]
        sd[15] = self._ttp
        sd[16] = self._tori
        i = ix.status_u32
        sw[i] = self.state
        sw[i + 1] = self._flags
        sw[i + 2] = self.underruns
        fill = self._q[ix.cmd_write_index] - self._read_index
        self._fill = fill
        sw[i + 3] = fill if 0 <= fill <= _U32_MAX else 0
        sw[i + 4] = self._ack
        sw[i + 5] = self._last_error
        n_limit = self._online.limit_cycles
        sw[i + 6] = n_limit if n_limit <= _U32_MAX else _U32_MAX
        self.image.publish_status(self._status)
        self._hdr[self._hb_slot] = now_ns

    # ------------------------------------------------------------------ rare paths
    def _control(self, command: int, seq: int, now_ns: int) -> None:
        self._ack = seq
        state = self.state
        if command == ControlCommand.START:
            self._start(now_ns)
        elif command == ControlCommand.HOLD:
            if state == _RUNNING:
                self._begin_hold(0)
        elif command == ControlCommand.STOP:
            if state == _RUNNING:
                self._begin_hold(0)
                self._pending_stop = True
            elif self._stop.active:
                self._pending_stop = True
            else:
                self._drop_records()
                self._sampling = False
                if state != _FAULT:
                    self.state = _IDLE
        elif command == ControlCommand.RESET:
            if state == _RUNNING:
                self._set_error(LoopError.COMMAND_REFUSED, "RESET refused while RUNNING")
                return
            # RESET empties the command ring (nCmdReadIndex = nCmdWriteIndex): what a hold
            # left queued belongs to the interrupted run, never to the next one. During a
            # controlled stop the axes brake to rest first (HOLDING), then the state is IDLE.
            self._flags = 0
            self._late_max_us = 0.0
            self._compute_max_us = 0.0
            self._job = 0
            self._sampling = False
            self._set_error(LoopError.NONE, "")
            if self._stop.active:
                self.state = _HOLDING
                self._pending_stop = True
            else:
                self._drop_records()
                self.state = _IDLE
                self._pending_stop = False
        elif command != ControlCommand.NONE:
            self._set_error(LoopError.UNKNOWN_COMMAND, f"unknown nCommand {command}")

    def _start(self, now_ns: int) -> None:
        ix = self._ix
        state = self.state
        if state not in (_IDLE, _DONE):
            name = TwinState(state).name
            self._set_error(LoopError.COMMAND_REFUSED, f"START refused in {name} (RESET first)")
            return
        if self._stop.active:
            self._set_error(LoopError.COMMAND_REFUSED, "START refused: axes still stopping")
            return
        fill = self._q[ix.cmd_write_index] - self._read_index
        if fill <= 0:
            self._set_error(LoopError.COMMAND_REFUSED, "START refused: command ring empty")
            return
        if fill > ix.command_capacity:
            self._set_error(LoopError.RING_OVERFLOW, f"START refused: ring fill {fill}")
            return
        d = self._d
        k_ce = d[ix.params_kce]
        du_max = [d[ix.params_du_max + q] for q in range(N_AXES)]
        watchdog_s = d[ix.params_watchdog]
        feedback = self.image.image[ix.params_feedback] != 0
        if not (math.isfinite(watchdog_s) and watchdog_s >= 0.0):
            self._set_error(LoopError.INVALID_PARAMS, f"fWatchdog_s {watchdog_s!r}: need >= 0")
            return
        if feedback:
            if not (math.isfinite(k_ce) and k_ce >= 0.0):
                self._set_error(LoopError.INVALID_PARAMS, f"fKce {k_ce!r}: need finite >= 0")
                return
            for q, v in enumerate(du_max):
                if not (math.isfinite(v) and v > 0.0):
                    self._set_error(LoopError.INVALID_PARAMS, f"fDuMax[{q}] {v!r}: need > 0")
                    return
            self._fb.configure(k_ce, du_max)
        self._fb_on = feedback
        self._watchdog_ns = (
            round(watchdog_s * 1e9) if watchdog_s > 0.0 else self._watchdog_default_ns
        )
        self._online.reset()
        self.state = _RUNNING
        self._job = 0
        self._run_cycle = 0
        self._sampling = True
        self._pending_stop = False
        self._hold_flags = _HOLD_GEN
        self._hb_time = now_ns
        self._set_error(LoopError.NONE, "")

    def _begin_plant(self, q0: list[float]) -> None:
        """First record of a run: the plant at rest at ``u_r(0)``, noise re-seeded."""
        self.plant.reset(q0)
        self._dead = False
        self._fault_seen = False
        for q in range(N_AXES):
            v = q0[q]
            self._u1[q] = v
            self._u2[q] = v
            self._u3[q] = v

    def _begin_hold(self, cause: int) -> None:
        """Controlled stop from the commanded motion; state HOLDING."""
        if not self._stop.active:
            self._stop.start_from_history(self._u1, self._u2, self._u3)
        self._hold_flags = _HOLD_GEN | cause
        self._flags |= cause
        if self.state != _FAULT:
            self.state = _HOLDING

    def _fault(self, code: LoopError, text: str) -> None:
        self._set_error(code, text)
        self._begin_hold(0)
        self.state = _FAULT
        if self._job == 0:
            # Nothing of this run reached the drives: it has no samples (and no reference).
            self._sampling = False

    def _drive_fault(self) -> None:
        """A drive disabled itself on its following-error window: FAULT, the others stop.

        The faulted axis' command follows its actual position (as an NC does for a disabled
        drive), so its part of the controlled stop is a standstill there.
        """
        self._fault_seen = True
        q = self.plant.fault_axis
        actual = self._online.position[q] if self._sampling else self._pos[q]
        self._u1[q] = actual
        self._u2[q] = actual
        self._u3[q] = actual
        self._fault(LoopError.FOLLOWING_ERROR, self.plant.fault_text())

    def _drop_records(self) -> None:
        ix = self._ix
        w = self._q[ix.cmd_write_index]
        self._read_index = w
        self._q[ix.cmd_read_index] = w

    def _set_error(self, code: LoopError, text: str) -> None:
        ix = self._ix
        self._last_error = int(code)
        self.error_text = text
        raw = text.encode("ascii", "replace")[:ERROR_TEXT_LEN]
        off = ix.status_error_text
        self._status[off : off + ERROR_TEXT_LEN + 1] = raw.ljust(ERROR_TEXT_LEN + 1, b"\0")

    def _non_finite_field(self, base: int) -> str:
        ix = self._ix
        d = self._d
        for name, index, count in (
            ("fAxisCmd", ix.c_axis_cmd, N_AXES),
            ("fAxisPrecomp", ix.c_precomp, N_AXES),
            ("fTipRef", ix.c_tip_ref, 3),
            ("fOriRef", ix.c_ori_ref, 3),
            ("fTorqueOffset", ix.c_torque_offset, N_AXES),
        ):
            for j in range(count):
                if not math.isfinite(d[base + index + j]):
                    return f"{name}[{j}] = {d[base + index + j]!r}"
        return ""

    def _on_exception(self, exc: Exception) -> None:
        try:
            self._fault(LoopError.INTERNAL, f"internal {type(exc).__name__}: {exc}")
        except Exception:  # pragma: no cover - last resort: freeze in FAULT
            self.state = _FAULT
        # The plant's state is suspect: freeze it (no stop ramp, no samples) until START.
        self._dead = True
        self._stop.active = False
        self._sampling = False
