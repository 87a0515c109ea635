"""Helpers of the loop tests: a synthetic path, a client working directly on the process image,
and the offline reference run that drives the same Plant / estimator / feedback code.

The client follows the ring protocol exactly as an ADS client does (records first, then
``nCmdWriteIndex``; control word = command, then ``nSequence + 1``), only without the network.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from rt_controller.image import ProcessImage
from shared.ads_contract import (
    COMMAND_CAPACITY,
    COMMAND_DTYPE,
    CONTROL_DTYPE,
    PARAMS_DTYPE,
    SAMPLE_CAPACITY,
    SAMPLE_DTYPE,
    STATUS_DTYPE,
    CommandFlag,
    ControlCommand,
    symbol,
)
from shared.contour import IncrementalContourEstimator
from shared.feedback import CommandLimiter, ContourFeedback
from shared.machine import Machine, PlantSpec

U64 = np.dtype("<u8")
U32 = np.dtype("<u4")


def smooth_circle_records(
    machine: Machine,
    n: int,
    *,
    radius_m: float = 0.02,
    feed_m_per_s: float = 0.05,
    ramp_s: float = 0.2,
    stop_at_end: bool = True,
    last: bool = True,
    centre_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> NDArray[np.void]:
    """``n`` command records of a circle with a swaying tool, started (and optionally ended)
    with a smooth feed ramp, so the commands' jerk stays far below the machine's limits."""
    dt = machine.cycle_time_s
    t = np.arange(n) * dt
    x = np.clip(t / ramp_s, 0.0, 1.0)
    # Feed rises with a quintic smoothstep (continuous acceleration and jerk); arc length is its
    # integral, computed exactly per cycle.
    speed = feed_m_per_s * (10 * x**3 - 15 * x**4 + 6 * x**5)
    if stop_at_end:
        y = np.clip((t[-1] - t) / ramp_s, 0.0, 1.0)
        speed = speed * (10 * y**3 - 15 * y**4 + 6 * y**5)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * dt)])
    theta = s / radius_m
    tips = np.stack(
        [
            centre_m[0] + radius_m * np.cos(theta),
            centre_m[1] + radius_m * np.sin(theta),
            np.full(n, centre_m[2]),
        ],
        axis=1,
    )
    tilt = 0.3 + 0.1 * np.sin(theta)
    azimuth = 0.5 * np.sin(2 * theta)
    oris = np.stack(
        [np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)], axis=1
    )
    q = machine.kinematics.inverse_many(tips, oris)
    rec = np.zeros(n, dtype=COMMAND_DTYPE)
    rec["nCycle"] = np.arange(n)
    rec["fAxisCmd"] = q
    rec["fAxisPrecomp"] = q
    rec["fTipRef"] = tips
    rec["fOriRef"] = oris
    if last:
        rec["nFlags"][-1] = int(CommandFlag.LAST)
    return rec


@dataclass
class Params:
    k_ce: float = 0.25
    du_max: tuple[float, ...] = (2e-5,) * 5
    watchdog_s: float = 1.0
    feedback: bool = True


class ImageClient:
    """The twin's side of the ring protocol, written straight into a :class:`ProcessImage`."""

    def __init__(self, image: ProcessImage) -> None:
        self.image = image
        self.written = int(self._u64("GVL_Twin.nCmdWriteIndex"))
        self.samples_read = int(self._u64("GVL_Twin.nSampleWriteIndex"))
        self._write_u64("GVL_Twin.nSampleReadIndex", self.samples_read)
        self.heartbeat = 0

    def _u64(self, name: str) -> int:
        off = symbol(name).offset
        return int(np.frombuffer(self.image.read(off, 8), dtype=U64)[0])

    def _write_u64(self, name: str, value: int) -> None:
        self.image.write(symbol(name).offset, np.array([value], dtype=U64).tobytes())

    @property
    def read_index(self) -> int:
        return self._u64("GVL_Twin.nCmdReadIndex")

    def free(self) -> int:
        return COMMAND_CAPACITY - (self.written - self.read_index)

    def write_records(self, records: NDArray[np.void]) -> None:
        """Records into their slots (wrapping), then advance ``nCmdWriteIndex``."""
        base = symbol("GVL_Twin.aCommands").offset
        size = COMMAND_DTYPE.itemsize
        for i, rec in enumerate(records):
            slot = (self.written + i) % COMMAND_CAPACITY
            self.image.write(base + slot * size, rec.tobytes())
        self.written += len(records)
        self._write_u64("GVL_Twin.nCmdWriteIndex", self.written)

    def set_params(self, params: Params) -> None:
        p = np.zeros(1, dtype=PARAMS_DTYPE)
        p["fKce"] = params.k_ce
        p["fDuMax"] = params.du_max
        p["fWatchdog_s"] = params.watchdog_s
        p["bFeedback"] = params.feedback
        self.image.write(symbol("GVL_Twin.stParams").offset, p.tobytes())

    def control(self, command: ControlCommand) -> int:
        """Issue ``command`` with the next sequence number; returns that number."""
        off = symbol("GVL_Twin.stControl").offset
        cur = np.frombuffer(self.image.read(off, CONTROL_DTYPE.itemsize), dtype=CONTROL_DTYPE)
        seq = int(cur["nSequence"][0]) + 1
        c = np.zeros(1, dtype=CONTROL_DTYPE)
        c["nCommand"] = int(command)
        c["nSequence"] = seq
        self.image.write(off, c.tobytes())
        return seq

    def beat(self) -> None:
        self.heartbeat = (self.heartbeat + 1) & 0xFFFF_FFFF
        self.image.write(
            symbol("GVL_Twin.nHeartbeat").offset, np.array([self.heartbeat], U32).tobytes()
        )

    def status(self) -> np.void:
        sym = symbol("GVL_Twin.stStatus")
        return np.frombuffer(self.image.read(sym.offset, sym.size), dtype=STATUS_DTYPE)[0]

    def read_samples(self, ack: bool = True) -> NDArray[np.void]:
        """Samples published since the last call (oldest first), then acknowledge them."""
        head = self._u64("GVL_Twin.nSampleWriteIndex")
        start = max(self.samples_read, head - SAMPLE_CAPACITY)
        base = symbol("GVL_Twin.aSamples").offset
        size = SAMPLE_DTYPE.itemsize
        out = np.empty(head - start, dtype=SAMPLE_DTYPE)
        for i, idx in enumerate(range(start, head)):
            slot = idx % SAMPLE_CAPACITY
            out[i] = np.frombuffer(self.image.read(base + slot * size, size), SAMPLE_DTYPE)[0]
        self.samples_read = head
        if ack:
            self._write_u64("GVL_Twin.nSampleReadIndex", head)
        return out


def offline_run(
    machine: Machine,
    spec: PlantSpec,
    records: NDArray[np.void],
    params: Params,
    capacity: int = 4096,
) -> dict[str, NDArray[np.float64]]:
    """The loop's arithmetic without the loop: one cycle per record, from rest at u_r(0)."""
    plant = spec.build(machine.cycle_time_s)
    kin = machine.kinematics
    est = IncrementalContourEstimator(capacity)
    fb = ContourFeedback(kin, params.k_ce, params.du_max)
    limiter = CommandLimiter(machine.command_limits, machine.cycle_time_s)
    u_r = records["fAxisPrecomp"].tolist()
    offsets = records["fTorqueOffset"].tolist()
    refs = np.hstack([records["fTipRef"], records["fOriRef"]]).tolist()
    plant.reset(records["fAxisPrecomp"][0])
    n = len(records)
    out: dict[str, NDArray[np.float64]] = {
        k: np.empty((n, 5)) for k in ("act", "vel", "cur", "applied", "feedback")
    }
    ttp = np.empty(n)
    tori = np.empty(n)
    sensed, pose, foot = [0.0] * 5, [0.0] * 6, [0.0] * 6
    du, u = [0.0] * 5, [0.0] * 5
    pos, vel, cur = [0.0] * 5, [0.0] * 5, [0.0] * 5
    limiter.start(u_r[0])
    for k in range(n):
        plant.sense(sensed)
        kin.forward_into(sensed, pose)
        est.push(refs[k])
        est.estimate(pose, foot)
        if params.feedback:
            fb.correction(sensed, foot, du)
            limiter.apply(u_r[k], du, params.du_max, u)
            for q in range(5):
                du[q] = u[q] - u_r[k][q]
        else:
            limiter.pass_through(u_r[k], u)
        plant.step(u, pos, vel, cur, offsets[k])
        out["act"][k] = pos
        out["vel"][k] = vel
        out["cur"][k] = cur
        out["applied"][k] = u
        out["feedback"][k] = du
        ttp[k] = est.result[0]
        tori[k] = est.result[1]
    out["ttp"] = ttp
    out["tori"] = tori
    return out


def sample_fields(samples: NDArray[np.void]) -> dict[str, NDArray[np.float64]]:
    """The offline_run keys from published samples."""
    return {
        "act": samples["fAxisAct"],
        "vel": samples["fAxisVel"],
        "cur": samples["fMotorCurrent"],
        "applied": samples["fAxisApplied"],
        "feedback": samples["fFeedback"],
        "ttp": samples["fTtpError"],
        "tori": samples["fToriError"],
    }


def assert_bit_equal(
    online: dict[str, NDArray[np.float64]], offline: dict[str, NDArray[np.float64]]
) -> None:
    for key, ref in offline.items():
        got = online[key]
        assert got.shape == ref.shape, key
        # Bit for bit: compare the raw float64 bytes (also distinguishes -0.0 from 0.0).
        same = got.view(np.uint64) == np.ascontiguousarray(ref).view(np.uint64)
        if not np.all(same):
            first = np.argwhere(~same)[0]
            raise AssertionError(
                f"{key} differs first at {tuple(first)}: {got[tuple(first)]!r}"
                f" vs {ref[tuple(first)]!r}"
            )


class LoopRig:
    """A :class:`TwinLoop` on a fresh image with a client and a synthetic clock."""

    def __init__(self, machine: Machine, spec: PlantSpec, **loop_kwargs: object) -> None:
        from rt_controller.loop import TwinLoop

        self.machine = machine
        self.spec = spec
        self.image = ProcessImage.create()
        self.loop = TwinLoop(self.image, machine, spec.build(machine.cycle_time_s), **loop_kwargs)  # type: ignore[arg-type]
        self.client = ImageClient(self.image)
        self.cycle_ns = round(machine.cycle_time_s * 1e9)
        self.now_ns = 1_000_000_000
        self.samples: list[NDArray[np.void]] = []

    def run(
        self, cycles: int, *, beat: bool = True, late_ns: int = 3_000, read_every: int = 50
    ) -> None:
        """Step ``cycles`` times on the synthetic clock; beat and read samples like a client."""
        for k in range(cycles):
            if beat and k % 25 == 0:
                self.client.beat()
            self.loop.step(self.now_ns, late_ns)
            self.now_ns += self.cycle_ns
            if read_every and k % read_every == read_every - 1:
                self.samples.append(self.client.read_samples())
        if read_every:
            self.samples.append(self.client.read_samples())

    def all_samples(self) -> NDArray[np.void]:
        return np.concatenate(self.samples) if self.samples else np.empty(0, SAMPLE_DTYPE)

    def close(self) -> None:
        self.loop.close()
        self.image.close()
