"""Five-axis plant simulator: PPI servo axes with Coulomb friction, encoder quantisation, load.

One code path serves both the twin's offline simulation (:meth:`Plant.simulate`) and the
rt_controller's 2 ms loop (:meth:`Plant.sense` + :meth:`Plant.step`, plain floats, no arrays
allocated per cycle), so both give bit-identical results for the same inputs.

Per cycle and axis, with the ZOH matrices of :mod:`shared.servo`:

1. Encoder: ``p_meas = res * round(p / res)`` (``res = 0``: no quantisation). The drive's
   position loop sees ``p_meas``; since ``Kp (u - p_meas) = Kp ((u + p - p_meas) - p)`` this is
   the command ``u_eff = u + (p - p_meas)`` held over the cycle.
2. Load: ``T_load = T_dist + T_fric``; the disturbance is constant + sine + Gaussian noise
   (seeded), held over the cycle.
3. Coulomb friction, implicit (time-stepping, no smoothing parameter). An axis at rest
   (``w = 0``) stays stuck while the drive torque ``Kt i - T_dist`` stays within ``fc``: then
   ``p`` and ``w`` keep their values and only the integrator runs, ``o += Kiv Kp (u_eff - p) T``.
   Otherwise, with
   ``x_free = A x + B u_eff + F T_dist`` and ``F[1] < 0`` the velocity change a full friction
   torque causes over one cycle, the friction torque is ``fc sign(w_free)`` if
   ``|w_free| > -F[1] fc`` and otherwise exactly the torque that stops the motor
   (``w(k+1) = 0``, stiction). This is Coulomb friction evaluated at the end-of-step velocity,
   so it neither chatters nor needs a smoothing velocity.
4. Sensors (optional): Gaussian noise on the reported motor current and axis velocity, from a
   generator of its own, so it changes what is measured and never how the axis moves.
5. Drive (:class:`DriveLimits`, docs/model.md "Drive model"), decided on the values at the start
   of the cycle and held over it like the command: following-error monitoring
   (``|u - p_meas| > window`` is a drive fault: the axis' drive is disabled, no torque, it coasts
   to rest on friction and damping while the load keeps acting, until :meth:`Plant.reset`); the
   speed limit (``w_cmd = Kp (u_eff - p)`` clamped to ``±w_max``: exact ZOH of the velocity loop
   with the constant command ``±w_max``); the peak current (``i = Kv e + o + T_off / Kt``
   saturates at ``±i_max``: exact ZOH of the mechanics under the constant torque
   ``±Kt i_max``, with conditional integration as anti-windup: the integrator holds while its
   error would drive the current further into the limit). Coulomb friction is evaluated at the
   end-of-step velocity in every mode, with that mode's gain from load torque to velocity.
   Within the limits the linear path is the one above, unchanged.

The torque offset ``T_off`` (N m, or N; the CiA 402 0x60B2 / ``MC_ExtSetPointGenFeedWithTorque``
analogue) is an additive feed-forward at the current controller's input: within the current
limit it acts exactly as a load ``-T_off``.
"""

from __future__ import annotations

import math
import random
from collections.abc import MutableSequence, Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from shared.axes import AXIS_NAMES, LINEAR_AXES, N_AXES
from shared.errors import ServoModelError
from shared.servo import ServoParams, discretize
from shared.validate import as_float_array


@dataclass(frozen=True, slots=True)
class Disturbance:
    """Load torque (N m, or N for linear direct drives) added on the motor side of one axis.

    ``T = constant + sine_amplitude sin(2 pi sine_hz t) + N(0, noise_std)``.
    """

    constant: float = 0.0
    sine_amplitude: float = 0.0
    sine_hz: float = 0.0
    noise_std: float = 0.0

    def __post_init__(self) -> None:
        for name in ("constant", "sine_amplitude", "sine_hz", "noise_std"):
            if not math.isfinite(getattr(self, name)):
                raise ServoModelError(f"disturbance {name}: expected a finite value")
        if self.noise_std < 0 or self.sine_hz < 0:
            raise ServoModelError("disturbance noise_std and sine_hz must be >= 0")

    @property
    def active(self) -> bool:
        """True if any term is non-zero."""
        return bool(self.constant or self.sine_amplitude or self.noise_std)


@dataclass(frozen=True, slots=True)
class DriveLimits:
    """What the drive of one axis allows (``math.inf``: no limit).

    Attributes
    ----------
    current_max_a : float
        Peak motor current, A; the PPI current saturates at ``±current_max_a``.
    motor_speed_max : float
        Maximum motor speed in motor units: m/s for a linear motor (``rg = 1``), rad/s for a
        rotary one. The velocity command ``Kp (p_cmd - p)`` is clamped to it.
    following_error_window : float
        Largest ``|command - encoder position|`` in axis units (m or rad) before the drive
        faults and disables itself.
    anti_windup : bool
        Conditional integration while the current is at its limit (what real drives do);
        False lets the integrator run on, for comparison only.
    """

    current_max_a: float = math.inf
    motor_speed_max: float = math.inf
    following_error_window: float = math.inf
    anti_windup: bool = True

    def __post_init__(self) -> None:
        for name in ("current_max_a", "motor_speed_max", "following_error_window"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or math.isnan(value) or value <= 0.0:
                raise ServoModelError(f"drive {name}: expected a value > 0, got {value!r}")


@dataclass(frozen=True, slots=True)
class PlantAxis:
    """What the simulator needs of one axis.

    Attributes
    ----------
    servo : ServoParams
        True servo parameters of this axis (may differ from the twin's model).
    encoder_resolution : float
        Position quantum in axis units (m or rad); 0 disables quantisation.
    friction : bool
        Whether Coulomb friction ``servo.fc`` acts.
    disturbance : Disturbance
        Extra load torque.
    current_noise_std : float
        Standard deviation of the noise on the reported motor current, A (0: none).
    velocity_noise_std : float
        Standard deviation of the noise on the reported axis velocity, m/s or rad/s (0: none).
    drive : DriveLimits
        Peak current, speed limit and following-error window (default: none).
    """

    servo: ServoParams
    encoder_resolution: float = 0.0
    friction: bool = True
    disturbance: Disturbance = field(default_factory=Disturbance)
    current_noise_std: float = 0.0
    velocity_noise_std: float = 0.0
    drive: DriveLimits = field(default_factory=DriveLimits)

    def __post_init__(self) -> None:
        if not math.isfinite(self.encoder_resolution) or self.encoder_resolution < 0:
            raise ServoModelError(
                f"encoder_resolution: expected a finite value >= 0, got {self.encoder_resolution!r}"
            )
        for name in ("current_noise_std", "velocity_noise_std"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise ServoModelError(f"{name}: expected a finite value >= 0, got {value!r}")


@dataclass(frozen=True, slots=True)
class PlantTrace:
    """Result of :meth:`Plant.simulate`, all ``(n, 5)``, row k = during cycle k.

    ``position`` is the encoder reading at the start of cycle k (what the controller sees),
    ``position_true`` the exact one, ``velocity`` the axis velocity (m/s, rad/s) at the start of
    the cycle, ``current`` the motor current (A) commanded during the cycle.
    """

    position: NDArray[np.float64]
    position_true: NDArray[np.float64]
    velocity: NDArray[np.float64]
    current: NDArray[np.float64]


class _AxisState:
    """Floats of one axis: matrices unrolled, state, parameters (no arrays in the cycle)."""

    __slots__ = (
        "a00",
        "a01",
        "a02",
        "a10",
        "a11",
        "a12",
        "a20",
        "a21",
        "a22",
        "anti_windup",
        "b0",
        "b1",
        "b2",
        "c_a01",
        "c_a02",
        "c_a11",
        "c_a12",
        "c_a21",
        "c_a22",
        "c_b0",
        "c_b1",
        "c_b2",
        "c_cap",
        "c_f0",
        "c_f1",
        "c_f2",
        "cap",
        "d_amp",
        "d_const",
        "d_omega",
        "d_std",
        "enabled",
        "f0",
        "f1",
        "f2",
        "fc",
        "fe_window",
        "i_max",
        "i_std",
        "kiv_dt",
        "kp",
        "kt",
        "kv",
        "o",
        "p",
        "res",
        "rg",
        "s_a01",
        "s_a11",
        "s_b0",
        "s_b1",
        "v_std",
        "w",
        "w_max",
    )  # fmt: skip

    def __init__(self, spec: PlantAxis, dt_s: float) -> None:
        d = discretize(spec.servo, dt_s)
        (self.a00, self.a01, self.a02), (self.a10, self.a11, self.a12), (
            self.a20, self.a21, self.a22) = d.a.tolist()  # fmt: skip
        self.b0, self.b1, self.b2 = d.b.tolist()
        self.f0, self.f1, self.f2 = d.f.tolist()
        if not self.f1 < 0.0:
            raise ServoModelError("ZOH disturbance gain F[1] must be negative (check jm)")
        self.kp = spec.servo.kp
        self.kv = spec.servo.kv
        self.kiv_dt = spec.servo.kiv * dt_s
        self.kt = spec.servo.kt
        self.rg = spec.servo.rg
        self.fc = spec.servo.fc if spec.friction else 0.0
        self.cap = -self.f1 * self.fc
        self.res = spec.encoder_resolution
        dist = spec.disturbance
        self.d_const = dist.constant
        self.d_amp = dist.sine_amplitude
        self.d_omega = 2.0 * math.pi * dist.sine_hz
        self.d_std = dist.noise_std
        self.i_std = spec.current_noise_std
        self.v_std = spec.velocity_noise_std
        s = spec.servo
        # Speed-limited velocity loop: input the constant velocity command w_c, load T.
        clamp = _zoh(
            np.array(
                [
                    [0.0, s.rg, 0.0],
                    [0.0, -(s.kv * s.kt + s.cm) / s.jm, s.kt / s.jm],
                    [0.0, -s.kiv, 0.0],
                ]
            ),
            np.array([[0.0, 0.0], [s.kv * s.kt / s.jm, -1.0 / s.jm], [s.kiv, 0.0]]),
            dt_s,
        )
        (_, self.c_a01, self.c_a02), (_, self.c_a11, self.c_a12), (_, self.c_a21, self.c_a22) = (
            clamp[0].tolist()
        )
        (self.c_b0, self.c_f0), (self.c_b1, self.c_f1), (self.c_b2, self.c_f2) = clamp[1].tolist()
        self.c_cap = -self.c_f1 * self.fc
        # Mechanics alone under a constant net torque (current limit, or drive disabled).
        sat = _zoh(
            np.array([[0.0, s.rg], [0.0, -s.cm / s.jm]]), np.array([[0.0], [1.0 / s.jm]]), dt_s
        )
        self.s_a01 = float(sat[0][0, 1])
        self.s_a11 = float(sat[0][1, 1])
        self.s_b0 = float(sat[1][0, 0])
        self.s_b1 = float(sat[1][1, 0])
        drive = spec.drive
        self.i_max = drive.current_max_a
        self.w_max = drive.motor_speed_max
        self.fe_window = drive.following_error_window
        self.anti_windup = drive.anti_windup
        self.enabled = True
        self.p = 0.0
        self.w = 0.0
        self.o = 0.0


def _zoh(
    a_c: NDArray[np.float64], b_c: NDArray[np.float64], dt_s: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """ZOH ``A (n, n)``, ``B (n, m)`` of ``x' = a_c x + b_c u`` (one augmented expm)."""
    n, m = b_c.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = a_c
    aug[:n, n:] = b_c
    phi = scipy.linalg.expm(aug * dt_s)
    return phi[:n, :n].copy(), phi[:n, n:].copy()


SENSOR_SEED_OFFSET = 0x5E5
"""The sensor noise's generator is seeded with ``seed + SENSOR_SEED_OFFSET``."""


class Plant:
    """The simulated five-axis machine.

    Parameters
    ----------
    axes : sequence of 5 PlantAxis
        Order X, Y, Z, A, C.
    dt_s : float
        Cycle time, s.
    seed : int
        Seed of the disturbance noise (and, through :data:`SENSOR_SEED_OFFSET`, of the sensor
        noise); the same seed and inputs give the same results.

    Attributes
    ----------
    fault_axis : int
        Axis index of the first drive fault since :meth:`reset` (following error), -1: none.
    fault_cycle : int
        Cycle of that fault (``cycle`` when it was detected), -1: none.
    fault_error : float
        The following error that tripped, ``u - p_meas`` (m or rad, signed).
    fault_window : float
        The window it exceeded (m or rad).
    """

    def __init__(self, axes: Sequence[PlantAxis], dt_s: float, seed: int = 0) -> None:
        if len(axes) != N_AXES:
            raise ServoModelError(f"expected {N_AXES} plant axes, got {len(axes)}")
        self.dt_s = dt_s
        self.specs = tuple(axes)
        self._axes = tuple(_AxisState(spec, dt_s) for spec in axes)
        self._seed = seed
        self._rng = random.Random(seed)
        self._any_dist = any(s.disturbance.active for s in axes)
        self._sensor_rng = random.Random(seed + SENSOR_SEED_OFFSET)
        self._any_sensor = any(s.current_noise_std or s.velocity_noise_std for s in axes)
        self.cycle = 0
        self.fault_axis = -1
        self.fault_cycle = -1
        self.fault_error = 0.0
        self.fault_window = 0.0

    @property
    def faulted(self) -> bool:
        """True once a drive has faulted (since :meth:`reset`)."""
        return self.fault_axis >= 0

    def fault_text(self) -> str:
        """The first drive fault in words, ``"X following error 12.3 mm > window 10.0 mm"``
        (mm or deg); ``""`` if none. Allocates: call it on the fault path only."""
        q = self.fault_axis
        if q < 0:
            return ""
        scale, unit = (1e3, "mm") if q in LINEAR_AXES else (180.0 / math.pi, "deg")
        return (
            f"{AXIS_NAMES[q]} following error {abs(self.fault_error) * scale:.1f} {unit}"
            f" > window {self.fault_window * scale:.1f} {unit}"
        )

    def drive_enabled(self, axis: int) -> bool:
        """Whether the drive of ``axis`` is enabled (False after its fault, until reset)."""
        return self._axes[axis].enabled

    def reset(self, q0: ArrayLike | None = None) -> None:
        """Every axis at rest at ``q0 (5,)`` (default 0), drives enabled and fault-free, cycle 0,
        noise re-seeded."""
        q = np.zeros(N_AXES) if q0 is None else as_float_array("q0", q0, (N_AXES,))
        for ax, value in zip(self._axes, q.tolist(), strict=True):
            ax.p = value
            ax.w = 0.0
            ax.o = 0.0
            ax.enabled = True
        self._rng = random.Random(self._seed)
        self._sensor_rng = random.Random(self._seed + SENSOR_SEED_OFFSET)
        self.cycle = 0
        self.fault_axis = -1
        self.fault_cycle = -1
        self.fault_error = 0.0
        self.fault_window = 0.0

    def sense(self, out: MutableSequence[float]) -> None:
        """Encoder readings of the current state (5 floats) into ``out``."""
        for q, ax in enumerate(self._axes):
            res = ax.res
            out[q] = res * round(ax.p / res) if res > 0.0 else ax.p

    def step(
        self,
        u: Sequence[float],
        position: MutableSequence[float],
        velocity: MutableSequence[float],
        current: MutableSequence[float],
        torque_offset: Sequence[float] | None = None,
    ) -> None:
        """Apply commands ``u`` (5 floats) for one cycle and advance the state.

        ``position``, ``velocity``, ``current`` receive this cycle's encoder reading, axis
        velocity and motor current (the values at the start of the cycle, before advancing; the
        current includes the offset's share and is the limited one). ``torque_offset`` (5
        floats, N m or N, motor side; None: zeros) is added at the current controller's input
        as the current ``T_off / Kt``, saturating together with the PPI current.
        """
        t = self.cycle * self.dt_s
        any_dist = self._any_dist
        rng = self._rng
        any_sensor = self._any_sensor
        sensor_rng = self._sensor_rng
        for q, ax in enumerate(self._axes):
            p = ax.p
            w = ax.w
            o = ax.o
            res = ax.res
            p_meas = res * round(p / res) if res > 0.0 else p
            u_eff = u[q] + (p - p_meas)
            position[q] = p_meas
            velocity[q] = ax.rg * w
            t_off = torque_offset[q] if torque_offset is not None else 0.0
            if any_dist:
                d = ax.d_const
                if ax.d_amp:
                    d += ax.d_amp * math.sin(ax.d_omega * t)
                if ax.d_std:
                    d += rng.gauss(0.0, ax.d_std)
            else:
                d = 0.0
            enabled = ax.enabled
            if enabled:
                fe = u[q] - p_meas
                if fe > ax.fe_window or fe < -ax.fe_window:
                    # Following-error monitor: the drive faults and disables itself.
                    enabled = ax.enabled = False
                    ax.o = o = 0.0
                    if self.fault_axis < 0:
                        self.fault_axis = q
                        self.fault_cycle = self.cycle
                        self.fault_error = fe
                        self.fault_window = ax.fe_window
            if not enabled:
                current[q] = 0.0
                if any_sensor:
                    self._sensor_noise(q, ax, velocity, current, sensor_rng)
                self._coast(ax, p, w, -d)
                continue
            w_cmd = ax.kp * (u[q] - p_meas)
            w_max = ax.w_max
            clamped = w_cmd > w_max or w_cmd < -w_max
            if clamped:
                w_cmd = w_max if w_cmd > 0.0 else -w_max
            i_cmd = ax.kv * (w_cmd - w) + o
            if t_off:
                i_cmd += t_off / ax.kt
            i_max = ax.i_max
            saturated = i_cmd > i_max or i_cmd < -i_max
            current[q] = (i_max if i_cmd > 0.0 else -i_max) if saturated else i_cmd
            if any_sensor:
                self._sensor_noise(q, ax, velocity, current, sensor_rng)
            if t_off:
                d -= t_off  # within the current limit the offset acts as a negative load
            cap = ax.cap
            if w == 0.0 and cap > 0.0:
                # Stuck: static friction holds while the drive torque stays within fc; the axis
                # does not move and only the velocity-loop integrator runs (exact, w = 0).
                e = ax.kp * (u_eff - p)
                if e > w_max or e < -w_max:
                    e = w_max if e > 0.0 else -w_max
                o_n = o + ax.kiv_dt * e
                i_s = ax.kv * e + o_n
                i_tot = i_s + t_off / ax.kt
                if i_tot > i_max or i_tot < -i_max:
                    # Anti-windup: the integrator holds while the current is at the limit.
                    if ax.anti_windup:
                        o_n = o
                    i_s = (i_max if i_tot > 0.0 else -i_max) - t_off / ax.kt
                if abs(ax.kt * i_s - d) <= ax.fc:
                    ax.o = o_n
                    continue
            if saturated:
                # Current limit: constant motor torque over the cycle; conditional integration
                # (the integrator runs only while its error would pull the current back).
                e = w_cmd - w
                if not ax.anti_windup or ((e < 0.0) if i_cmd > 0.0 else (e > 0.0)):
                    ax.o = o + ax.kiv_dt * e
                i_lim = i_max if i_cmd > 0.0 else -i_max
                # d already holds -T_off: undo it, the offset is inside the limited current.
                self._coast(ax, p, w, ax.kt * i_lim - (d + t_off))
                continue
            if clamped:
                p_n = p + ax.c_a01 * w + ax.c_a02 * o + ax.c_b0 * w_cmd + ax.c_f0 * d
                w_n = ax.c_a11 * w + ax.c_a12 * o + ax.c_b1 * w_cmd + ax.c_f1 * d
                o_n = ax.c_a21 * w + ax.c_a22 * o + ax.c_b2 * w_cmd + ax.c_f2 * d
                self._land(ax, p_n, w_n, o_n, ax.c_cap, ax.c_f0, ax.c_f1, ax.c_f2)
                continue
            p_n = ax.a00 * p + ax.a01 * w + ax.a02 * o + ax.b0 * u_eff + ax.f0 * d
            w_n = ax.a10 * p + ax.a11 * w + ax.a12 * o + ax.b1 * u_eff + ax.f1 * d
            o_n = ax.a20 * p + ax.a21 * w + ax.a22 * o + ax.b2 * u_eff + ax.f2 * d
            self._land(ax, p_n, w_n, o_n, cap, ax.f0, ax.f1, ax.f2)
        self.cycle += 1

    @staticmethod
    def _land(
        ax: _AxisState,
        p_n: float,
        w_n: float,
        o_n: float,
        cap: float,
        f0: float,
        f1: float,
        f2: float,
    ) -> None:
        """Store the free step's state with Coulomb friction at the end-of-step velocity
        (module docstring, step 3); ``f0, f1, f2`` are the disturbance column of the matrices
        the free step used (normal or speed-clamped), ``cap = -f1 fc``."""
        if cap > 0.0:
            if w_n > cap:
                tf = ax.fc
            elif w_n < -cap:
                tf = -ax.fc
            else:
                tf = w_n / -f1
            p_n += f0 * tf
            w_n += f1 * tf
            o_n += f2 * tf
        ax.p = p_n
        ax.w = w_n
        ax.o = o_n

    @staticmethod
    def _sensor_noise(
        q: int,
        ax: _AxisState,
        velocity: MutableSequence[float],
        current: MutableSequence[float],
        sensor_rng: random.Random,
    ) -> None:
        if ax.i_std:
            current[q] += sensor_rng.gauss(0.0, ax.i_std)
        if ax.v_std:
            velocity[q] += sensor_rng.gauss(0.0, ax.v_std)

    @staticmethod
    def _coast(ax: _AxisState, p: float, w: float, torque: float) -> None:
        """Mechanics alone for one cycle under the net ``torque`` (motor torque - load), with
        Coulomb friction at the end-of-step velocity; the integrator is left as it is."""
        w_n = ax.s_a11 * w + ax.s_b1 * torque
        p_n = p + ax.s_a01 * w + ax.s_b0 * torque
        fc = ax.fc
        if fc > 0.0:
            cap = ax.s_b1 * fc
            if w == 0.0 and -fc <= torque <= fc:
                return  # static friction holds
            if w_n > cap:
                tf = fc
            elif w_n < -cap:
                tf = -fc
            else:
                tf = w_n / ax.s_b1
            w_n -= ax.s_b1 * tf
            p_n -= ax.s_b0 * tf
        ax.p = p_n
        ax.w = w_n

    def simulate(
        self, u: ArrayLike, q0: ArrayLike | None = None, torque_offset: ArrayLike | None = None
    ) -> PlantTrace:
        """Run commands ``u (n, 5)`` from rest at ``q0`` (default: ``u[0]``).

        ``torque_offset (n, 5)`` (N m or N, None: zeros) is the per-cycle torque feed-forward.
        Uses the same per-cycle code as the 2 ms loop; returns a :class:`PlantTrace`.
        """
        ua = as_float_array("u", u, (None, N_AXES))
        n = ua.shape[0]
        offsets = (
            None
            if torque_offset is None
            else as_float_array("torque_offset", torque_offset, (n, N_AXES)).tolist()
        )
        self.reset(ua[0] if (q0 is None and n) else q0)
        pos = np.empty((n, N_AXES))
        true = np.empty((n, N_AXES))
        vel = np.empty((n, N_AXES))
        cur = np.empty((n, N_AXES))
        p_row = [0.0] * N_AXES
        v_row = [0.0] * N_AXES
        c_row = [0.0] * N_AXES
        axes = self._axes
        for k, row in enumerate(ua.tolist()):
            true[k] = [ax.p for ax in axes]
            self.step(row, p_row, v_row, c_row, None if offsets is None else offsets[k])
            pos[k] = p_row
            vel[k] = v_row
            cur[k] = c_row
        return PlantTrace(position=pos, position_true=true, velocity=vel, current=cur)
