from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from shared.axes import Axis
from shared.machine import Machine, PlantSpec
from shared.plant import Disturbance, DriveLimits, Plant, PlantAxis


def ramp_commands(n: int, v: float = 0.02) -> np.ndarray:
    """Every axis ramps at ``v`` units/s after 100 cycles at rest (2 ms cycles)."""
    u = np.zeros((n, 5))
    t = np.maximum(np.arange(n) - 100, 0) * 0.002
    u[:] = (v * t)[:, None]
    return u


def test_coulomb_friction_holds_against_small_command(damped_machine: Machine) -> None:
    # A command step so small that the steady torque stays below fc: the axis must stick, with
    # zero velocity, until the velocity-loop integrator builds up enough torque.
    plant = damped_machine.model_plant(friction=True)
    u = np.zeros((50, 5))
    u[1:, Axis.X] = 1e-7
    trace = plant.simulate(u)
    assert np.all(trace.velocity[:, Axis.X] == 0.0)
    assert np.all(trace.position_true[:, Axis.X] == 0.0)


def test_friction_does_not_chatter_in_motion(damped_machine: Machine) -> None:
    plant = damped_machine.model_plant(friction=True)
    u = ramp_commands(3000)
    trace = plant.simulate(u)
    v = trace.velocity[600:]
    # Constant-velocity following: no sign change of the sampled velocity, a periodic steady
    # state (the staircase command makes the sampled velocity differ from the mean slightly),
    # and a mean velocity equal to the ramp rate.
    assert np.all(v > 0.0)
    assert_allclose(v[-1], v[-500], rtol=1e-6)
    mean_v = np.diff(trace.position_true[-500:], axis=0) / 0.002
    assert_allclose(mean_v, 0.02, rtol=1e-6)


def test_friction_costs_current_in_motion(damped_machine: Machine) -> None:
    with_f = damped_machine.model_plant(friction=True).simulate(ramp_commands(2000)).current[-1]
    without = damped_machine.model_plant(friction=False).simulate(ramp_commands(2000)).current[-1]
    extra = (with_f - without) * np.array([p.kt for p in damped_machine.servo])
    assert_allclose(extra, [p.fc for p in damped_machine.servo], rtol=1e-3)


def test_encoder_quantisation(damped_machine: Machine) -> None:
    plant = damped_machine.model_plant(quantise=True)
    trace = plant.simulate(ramp_commands(800, v=0.0123))
    res = np.array(damped_machine.encoder_resolution)
    steps = trace.position / res
    assert_allclose(steps, np.round(steps), atol=1e-6)
    assert np.max(np.abs(trace.position - trace.position_true) / res) <= 0.5 + 1e-9


def test_same_seed_same_results_bit_for_bit(mismatch_plant: PlantSpec) -> None:
    u = ramp_commands(1500)
    a = mismatch_plant.build(0.002).simulate(u)
    b = mismatch_plant.build(0.002).simulate(u)
    assert np.array_equal(a.position, b.position)
    assert np.array_equal(a.current, b.current)


def test_step_api_equals_simulate(mismatch_plant: PlantSpec) -> None:
    u = ramp_commands(400)
    batch = mismatch_plant.build(0.002).simulate(u)
    plant = mismatch_plant.build(0.002)
    plant.reset(u[0])
    sensed = [0.0] * 5
    pos, vel, cur = [0.0] * 5, [0.0] * 5, [0.0] * 5
    for k in range(u.shape[0]):
        plant.sense(sensed)
        plant.step(u[k].tolist(), pos, vel, cur)
        assert sensed == pos
        assert pos == batch.position[k].tolist()
        assert cur == batch.current[k].tolist()


def test_disturbance_moves_the_axis(damped_machine: Machine) -> None:
    base = damped_machine.servo[Axis.Y]
    axes = [PlantAxis(servo=p, friction=False) for p in damped_machine.servo]
    axes[Axis.Y] = PlantAxis(servo=base, friction=False, disturbance=Disturbance(constant=50.0))
    trace = Plant(axes, 0.002).simulate(np.zeros((2000, 5)))
    # A constant load deflects the axis transiently; the velocity integrator removes it.
    assert np.max(np.abs(trace.position[:, Axis.Y])) > 1e-6
    assert abs(trace.position[-1, Axis.Y]) < 1e-8
    assert trace.current[-1, Axis.Y] == pytest.approx(50.0 / base.kt, rel=1e-4)


# ---------------------------------------------------------------------------- drive model
def drive_plant(
    machine: Machine, axis: Axis, *, friction: bool = True, **drive: float | bool
) -> Plant:
    """The machine's model with its drives, one axis' drive replaced by ``drive``."""
    axes = []
    for q, servo in enumerate(machine.servo):
        lim = machine.drive(q)
        if q == axis:
            lim = DriveLimits(
                current_max_a=float(drive.get("current_max_a", lim.current_max_a)),
                motor_speed_max=float(drive.get("motor_speed_max", lim.motor_speed_max)),
                following_error_window=float(
                    drive.get("following_error_window", lim.following_error_window)
                ),
                anti_windup=bool(drive.get("anti_windup", True)),
            )
        axes.append(PlantAxis(servo=servo, friction=friction, drive=lim))
    return Plant(axes, machine.cycle_time_s)


def step_commands(n: int, axis: Axis, height: float, at: int = 10) -> np.ndarray:
    u = np.zeros((n, 5))
    u[at:, axis] = height
    return u


def test_shipped_machines_declare_drives(paper_machine: Machine, damped_machine: Machine) -> None:
    for m in (paper_machine, damped_machine):
        assert len(m.drives) == 5
        assert m.drive(Axis.X).current_max_a == 30.0
        assert m.drive(Axis.X).following_error_window == pytest.approx(0.020)
        assert m.drive(Axis.Z).motor_speed_max == pytest.approx(6000 * 2 * np.pi / 60)
        # Every window exceeds the following lag at the axis' velocity limit with margin.
        for axis, rep in m.stability().items():
            lag = m.limits[axis].velocity_max * rep.velocity_lag_s
            assert m.drive(axis).following_error_window > 2.0 * lag


def test_a_step_within_the_window_saturates_the_current_and_settles(
    damped_machine: Machine,
) -> None:
    plant = damped_machine.model_plant(drives=True)
    trace = plant.simulate(step_commands(1500, Axis.X, 0.015))
    i_max = damped_machine.drive(Axis.X).current_max_a
    cur = trace.current[:, Axis.X]
    assert np.max(np.abs(cur)) == i_max
    assert np.count_nonzero(np.abs(cur) == i_max) > 5
    assert not plant.faulted
    assert trace.position[-1, Axis.X] == pytest.approx(0.015, abs=1e-6)


def test_a_step_the_motor_cannot_follow_trips_the_following_error_window(
    damped_machine: Machine,
) -> None:
    plant = damped_machine.model_plant(drives=True)
    u = step_commands(2000, Axis.X, 0.050, at=10)
    trace = plant.simulate(u)
    assert plant.fault_axis == Axis.X
    assert plant.fault_cycle == 10
    assert plant.fault_error == pytest.approx(0.050)
    assert plant.fault_window == pytest.approx(0.020)
    assert plant.fault_text() == "X following error 50.0 mm > window 20.0 mm"
    assert not plant.drive_enabled(Axis.X) and plant.drive_enabled(Axis.Y)
    # Disabled: no current; the axis stays where it was (it was at rest).
    assert np.all(trace.current[10:, Axis.X] == 0.0)
    assert np.all(trace.position_true[10:, Axis.X] == 0.0)
    # The other axes' drives are unaffected; reset re-enables.
    plant.reset()
    assert not plant.faulted and plant.drive_enabled(Axis.X)


def test_a_ramp_too_fast_saturates_then_trips_and_the_axis_coasts_to_rest(
    damped_machine: Machine,
) -> None:
    plant = drive_plant(damped_machine, Axis.X, current_max_a=10.0)
    n = 1500
    u = np.zeros((n, 5))
    u[:, Axis.X] = np.maximum(np.arange(n) - 10, 0) * 0.002 * 1.0  # 1 m/s
    trace = plant.simulate(u)
    k = plant.fault_cycle
    assert plant.fault_axis == Axis.X and k > 20
    assert np.all(np.abs(trace.current[k - 9 : k, Axis.X]) == 10.0)  # at the limit before
    assert plant.fault_text().startswith("X following error 2")
    assert plant.fault_text().endswith(" mm > window 20.0 mm")
    v = trace.velocity[k:, Axis.X]
    assert v[0] > 0.1
    assert v[-1] == 0.0  # friction stops the coasting axis
    assert np.all(np.diff(trace.position_true[k:, Axis.X]) >= 0.0)


@pytest.mark.parametrize("friction", [True, False])
def test_anti_windup_prevents_the_overshoot_after_saturation(
    damped_machine: Machine, friction: bool
) -> None:
    u = step_commands(3000, Axis.X, 0.015)
    runs = {}
    for aw in (True, False):
        plant = drive_plant(
            damped_machine,
            Axis.X,
            friction=friction,
            current_max_a=10.0,
            following_error_window=1.0,
            anti_windup=aw,
        )
        runs[aw] = plant.simulate(u).position_true[:, Axis.X]
    overshoot = {aw: (p.max() - 0.015) for aw, p in runs.items()}
    assert overshoot[True] < 1e-6
    assert overshoot[False] > 0.02  # wound-up integrator: centimetres past the target
    assert runs[True][-1] == pytest.approx(0.015, abs=1e-6)


def test_motor_speed_limit_clamps_the_velocity_command(damped_machine: Machine) -> None:
    w_max = 0.05
    plant = drive_plant(damped_machine, Axis.X, motor_speed_max=w_max)
    trace = plant.simulate(step_commands(3000, Axis.X, 0.015))
    v = trace.velocity[:, Axis.X]
    # The velocity loop (PI) tracks the clamped command with its own small overshoot.
    assert v.max() <= w_max * 1.2
    plateau = v[np.abs(v - w_max) < 0.01 * w_max]
    assert plateau.size > 50  # it runs at the limit for a while
    assert not plant.faulted
    assert trace.position[-1, Axis.X] == pytest.approx(0.015, abs=1e-6)
    free = damped_machine.model_plant(drives=True).simulate(step_commands(3000, Axis.X, 0.015))
    assert free.velocity[:, Axis.X].max() > 5 * w_max


def test_torque_offset_equals_an_equivalent_load(damped_machine: Machine) -> None:
    base = damped_machine.servo[Axis.Y]
    load = 40.0
    axes = [
        PlantAxis(servo=p, drive=damped_machine.drive(q))
        for q, p in enumerate(damped_machine.servo)
    ]
    loaded = list(axes)
    loaded[Axis.Y] = PlantAxis(
        servo=base, drive=axes[Axis.Y].drive, disturbance=Disturbance(constant=load)
    )
    u = ramp_commands(1500)
    with_load = Plant(loaded, 0.002).simulate(u)
    offset = np.zeros((1500, 5))
    offset[:, Axis.Y] = -load
    with_offset = Plant(axes, 0.002).simulate(u, torque_offset=offset)
    assert np.array_equal(with_offset.position_true, with_load.position_true)
    assert np.array_equal(with_offset.velocity, with_load.velocity)
    # The reported current includes the offset's share T_off / Kt.
    assert_allclose(
        with_offset.current[:, Axis.Y], with_load.current[:, Axis.Y] - load / base.kt, atol=1e-9
    )


def test_torque_offset_saturates_with_the_ppi_current(damped_machine: Machine) -> None:
    plant = damped_machine.model_plant(drives=True)
    offset = np.zeros((200, 5))
    offset[50:, Axis.Y] = 5000.0  # far beyond 20 A x 48.6 N/A
    trace = plant.simulate(np.zeros((200, 5)), torque_offset=offset)
    assert np.max(trace.current[:, Axis.Y]) == damped_machine.drive(Axis.Y).current_max_a
    assert plant.fault_axis == Axis.Y  # pushed away until the window trips


def test_step_api_equals_simulate_with_drive_limits_and_offsets(mismatch_plant: PlantSpec) -> None:
    u = step_commands(600, Axis.X, 0.015) + ramp_commands(600)
    rng = np.random.default_rng(3)
    offset = rng.normal(0.0, 5.0, (600, 5))
    batch = mismatch_plant.build(0.002).simulate(u, torque_offset=offset)
    plant = mismatch_plant.build(0.002)
    plant.reset(u[0])
    pos, vel, cur = [0.0] * 5, [0.0] * 5, [0.0] * 5
    for k in range(u.shape[0]):
        plant.step(u[k].tolist(), pos, vel, cur, offset[k].tolist())
        assert pos == batch.position[k].tolist()
        assert vel == batch.velocity[k].tolist()
        assert cur == batch.current[k].tolist()
    assert np.abs(batch.current[:, Axis.X]).max() == mismatch_plant.axes[Axis.X].drive.current_max_a


def quintic_move(n: int, dt: float, distance: float, duration: float) -> np.ndarray:
    x = np.clip(np.arange(n) * dt / duration, 0.0, 1.0)
    return distance * (10 * x**3 - 15 * x**4 + 6 * x**5)


def test_moves_at_the_axis_limits_neither_saturate_nor_trip(
    paper_machine: Machine, damped_machine: Machine, repo_root
) -> None:  # type: ignore[no-untyped-def]
    from shared.machine_file import load_plant

    for machine in (paper_machine, damped_machine):
        dt = machine.cycle_time_s
        u = np.zeros((2500, 5))
        for axis in Axis:
            lim = machine.limits[axis]
            d = 0.5 * (machine.kinematics.travel_max[axis] - machine.kinematics.travel_min[axis])
            t = max(
                1.875 * d / lim.velocity_max,
                np.sqrt(5.774 * d / lim.acceleration_max),
                np.cbrt(60.0 * d / lim.jerk_max),
            )
            u[:, axis] = quintic_move(2500, dt, d, t)
        plants = [machine.model_plant(drives=True)]
        if machine is damped_machine:
            plants += [
                load_plant(p, machine).build(dt)
                for p in sorted((repo_root / "plants").glob("*.toml"))
            ]
        for plant in plants:
            trace = plant.simulate(u)
            assert not plant.faulted, plant.fault_text()
            for q, spec in enumerate(plant.specs):
                assert np.abs(trace.current[:, q]).max() < 0.8 * spec.drive.current_max_a
                assert (
                    np.abs(u[:, q] - trace.position[:, q]).max()
                    < 0.7 * spec.drive.following_error_window
                )
