"""The command limiter: Eq. 26's correction reaches the drives within the command limits."""

from __future__ import annotations

import numpy as np
import pytest

from shared.axes import Axis
from shared.command_limits import limit_usage
from shared.feedback import CommandLimiter
from shared.machine import Machine, PlantSpec

DU_MAX = [2e-5, 2e-5, 2e-5, 0.02, 0.02]


def run(limiter: CommandLimiter, u_r: np.ndarray, target: np.ndarray) -> np.ndarray:
    out = np.empty_like(u_r)
    row = [0.0] * 5
    limiter.start(u_r[0].tolist())
    for k in range(u_r.shape[0]):
        limiter.apply(u_r[k].tolist(), target[k].tolist(), DU_MAX, row)
        out[k] = row
    return out


def moving_u_r(machine: Machine, n: int) -> np.ndarray:
    """Every axis out and back on quintic moves of 0.4 s using 90 % of its jerk limit."""
    dt = machine.cycle_time_s
    t = np.arange(n) * dt
    duration = 0.4

    def s(t0: float) -> np.ndarray:
        x = np.clip((t - t0) / duration, 0.0, 1.0)
        return 10 * x**3 - 15 * x**4 + 6 * x**5

    u = np.zeros((n, 5))
    for axis in Axis:
        d = 0.9 * machine.command_limits.jerk[axis] * duration**3 / 60.0
        u[:, axis] = d * (s(0.2) - s(1.2))
    return u


def test_zero_correction_passes_u_r_bit_for_bit(damped_machine: Machine) -> None:
    lim = CommandLimiter(damped_machine.command_limits, damped_machine.cycle_time_s)
    u_r = moving_u_r(damped_machine, 1500)
    assert limit_usage(u_r, 0.002, damped_machine.command_limits).within
    assert np.array_equal(run(lim, u_r, np.zeros_like(u_r)), u_r)
    out = [0.0] * 5
    lim.pass_through(u_r[7].tolist(), out)
    assert out == u_r[7].tolist()


def test_a_step_of_the_correction_is_followed_within_the_limits(damped_machine: Machine) -> None:
    limits = damped_machine.command_limits
    lim = CommandLimiter(limits, damped_machine.cycle_time_s)
    u_r = moving_u_r(damped_machine, 1500)
    target = np.zeros_like(u_r)
    step = np.array([2e-5, 2e-5, 2e-5, 1e-3, 1e-3])  # A, C: 1 mrad (slew V1 = 3.7 mrad/s)
    target[100:, :] = step
    target[700:, :] = 0.0
    u = run(lim, u_r, target)
    delta = u - u_r
    assert limit_usage(u, 0.002, limits).within
    # It reaches the target, never overshoots it, and returns to exactly zero: no wind-up.
    assert np.all(np.abs(delta) <= np.array(DU_MAX) * (1 + 1e-9))
    assert np.allclose(delta[650], step, rtol=1e-3)
    assert np.all(delta[100:700] >= -1e-12)
    assert np.all(np.abs(delta[-200:]) < 1e-9 * np.array(DU_MAX))


def test_noisy_correction_stays_within_limits_and_band(damped_machine: Machine) -> None:
    limits = damped_machine.command_limits
    lim = CommandLimiter(limits, damped_machine.cycle_time_s)
    u_r = moving_u_r(damped_machine, 2000)
    rng = np.random.default_rng(11)
    target = np.clip(rng.normal(0.0, 1.0, u_r.shape) * DU_MAX, -np.array(DU_MAX), DU_MAX)
    u = run(lim, u_r, target)
    usage = limit_usage(u[:-1], 0.002, limits)
    # Within the run (the rest after the last cycle is the controller's business).
    v, a, j = (np.abs(np.diff(u, k, axis=0)) / 0.002**k for k in (1, 2, 3))
    assert np.all(j <= np.array(limits.jerk) * (1 + 2e-6))
    assert np.all(a <= np.array(limits.acceleration) * (1 + 2e-6))
    assert np.all(v <= np.array(limits.velocity) * (1 + 2e-6))
    assert np.all(np.abs(u - u_r) <= np.array(DU_MAX) * (1 + 1e-9))
    assert usage.velocity.max() <= 1.0


def test_a_plan_beyond_its_limits_is_not_made_worse(damped_machine: Machine) -> None:
    limits = damped_machine.command_limits
    lim = CommandLimiter(limits, damped_machine.cycle_time_s)
    u_r = moving_u_r(damped_machine, 1500)
    u_r[400:, Axis.X] += 1e-6  # a 1 µm step: 375 m/s³ of jerk
    u = run(lim, u_r, np.zeros_like(u_r))
    assert np.array_equal(u, u_r)  # passed through unchanged, and counted
    target = np.zeros_like(u_r)
    target[380:, Axis.X] = 2e-5
    u = run(lim, u_r, target)
    ratio_u = limit_usage(u, 0.002, limits).jerk[Axis.X]
    ratio_r = limit_usage(u_r, 0.002, limits).jerk[Axis.X]
    assert ratio_u <= ratio_r * (1 + 1e-6)


@pytest.fixture(scope="module")
def s_curve(damped_machine: Machine) -> tuple[np.ndarray, np.ndarray]:
    from twin_server.interpolation import interpolate
    from twin_server.toolpath.loader import load_toolpath

    interp = interpolate(load_toolpath("s-curve").path, damped_machine)
    return interp.axes, np.hstack([interp.tip, interp.orientation])


def test_k_ce_025_on_the_s_curve_stays_within_the_limits(
    damped_machine: Machine, mismatch_plant: PlantSpec, s_curve, monkeypatch
) -> None:  # type: ignore[no-untyped-def]
    import twin_server.simulation as simulation
    from shared.online import OnlineCycle

    u_r, pose = s_curve
    limits = damped_machine.command_limits
    assert limit_usage(u_r, 0.002, limits).within
    kw = {"k_ce": 0.25, "du_max": tuple(DU_MAX)}
    plain = simulation.run_online(damped_machine, mismatch_plant.build(0.002), u_r, pose)
    assert np.array_equal(plain.applied, u_r)  # feedback off: u_r unchanged
    assert plain.command_limit_cycles is not None and plain.command_limit_cycles[-1] == 0
    fb = simulation.run_online(
        damped_machine, mismatch_plant.build(0.002), u_r, pose, feedback=True, **kw
    )
    assert fb.command_limit_cycles is not None and fb.command_limit_cycles[-1] == 0
    usage = limit_usage(fb.applied, 0.002, limits)
    # Within the run; the stop after its last cycle (rest) adds at most a few per cent of jerk.
    assert usage.velocity.max() <= 1.0 + 1e-6 and usage.acceleration.max() <= 1.0 + 1e-6
    assert usage.jerk.max() <= 1.05
    assert np.all(np.abs(fb.correction) <= np.array(DU_MAX) * (1 + 1e-9))

    # Without the limiter (the correction applied as Eq. 26 gives it) the jerk is tens of times
    # the limit.
    class Unlimited(OnlineCycle):
        __slots__ = ()

        def __init__(self, kin, plant, feedback, command_limits=None) -> None:  # type: ignore[no-untyped-def]
            super().__init__(kin, plant, feedback)

    monkeypatch.setattr(simulation, "OnlineCycle", Unlimited)
    raw = simulation.run_online(
        damped_machine, mismatch_plant.build(0.002), u_r, pose, feedback=True, **kw
    )
    assert limit_usage(raw.applied, 0.002, limits).jerk.max() > 10.0
