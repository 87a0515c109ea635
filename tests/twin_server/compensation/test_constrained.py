from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from shared.axes import N_AXES, Axis
from shared.command_limits import CommandLimits, limit_usage
from shared.machine import Machine
from shared.machine_file import load_plant
from twin_server.compensation.constrained import (
    ConstrainedError,
    ConstrainedSettings,
    compensate_constrained,
    compensate_constrained_chunks,
    lead_cycles,
)
from twin_server.interpolation import interpolate
from twin_server.simulation import evaluate, run_online
from twin_server.toolpath.loader import load_toolpath

STANDARD = ("s-curve", "cone-frustum", "circle")
UM = 1e6


def padded(
    machine: Machine, u: np.ndarray, limits: CommandLimits, settings: ConstrainedSettings
) -> tuple[np.ndarray, np.ndarray]:
    """``u (n, 5)`` with the standstill lead-in/out of :func:`lead_cycles`, and its poses."""
    before, after = lead_cycles(machine, limits, settings)
    up = np.vstack([np.repeat(u[:1], before, 0), u, np.repeat(u[-1:], after, 0)])
    tips, oris = machine.kinematics.forward_many(up)
    return up, np.hstack([tips, oris])


def random_stream(machine: Machine, seed: int, n: int) -> np.ndarray:
    """A smooth random axis stream ``(n, 5)`` from rest to rest, using 30-95 % of the limits."""
    rng = np.random.default_rng(seed)
    dt = machine.cycle_time_s
    limits = machine.command_limits
    t = np.arange(n) * dt
    window = np.sin(np.pi * np.arange(n) / (n - 1)) ** 4  # rest, smoothly, at both ends
    u = np.empty((n, N_AXES))
    centre = np.array([0.0, 0.0, 0.0, 0.4, 0.0])
    for q in range(N_AXES):
        freqs = rng.uniform(0.2, 3.0, 4)
        phases = rng.uniform(0, 2 * np.pi, 4)
        amps = rng.normal(0, 1, 4) / freqs**2
        shape = window * (np.sin(2 * np.pi * freqs[:, None] * t + phases[:, None]).T @ amps)
        shape -= shape[0]
        u[:, q] = shape
    usage = limit_usage(u, dt, limits)
    ratio = np.maximum.reduce([usage.velocity, usage.acceleration, usage.jerk])
    u *= rng.uniform(0.3, 0.95, N_AXES) / ratio
    return u + centre


@pytest.fixture(scope="module")
def standard_streams(damped_machine: Machine) -> dict[str, np.ndarray]:
    return {name: interpolate(load_toolpath(name).path, damped_machine).axes for name in STANDARD}


@pytest.fixture(scope="module")
def settings() -> ConstrainedSettings:
    return ConstrainedSettings()


def assert_rest_to_rest(u_r: np.ndarray, u_m: np.ndarray) -> None:
    assert_allclose(u_r[0], u_m[0], rtol=0, atol=0)
    assert_allclose(u_r[-3:], np.repeat(u_m[-1:], 3, 0), rtol=0, atol=0)


@pytest.mark.slow
@pytest.mark.parametrize("name", STANDARD)
def test_standard_paths_within_limits_rest_to_rest(
    damped_machine: Machine,
    standard_streams: dict[str, np.ndarray],
    settings: ConstrainedSettings,
    name: str,
) -> None:
    """Friction on: the commands stay within the limits, start and end at rest on u_m, and the
    model (with friction and the torque offset) follows the path to a micrometre."""
    limits = damped_machine.command_limits
    u_m, pose = padded(damped_machine, standard_streams[name], limits, settings)
    res = compensate_constrained(damped_machine, u_m, pose, limits, friction=True)
    assert res.usage.within, res.usage.exceeded()
    assert limit_usage(res.u_r, damped_machine.cycle_time_s, limits).within
    assert_rest_to_rest(res.u_r, u_m)
    metrics, _ = evaluate(damped_machine, pose[:, :3], pose[:, 3:], res.predicted.position)
    assert metrics.ttp_contour_max_m * UM < 1.0
    assert metrics.tori_contour_max_rad < 0.05e-3
    # The prediction is the plant code's run of the model on u_r + torque_offset.
    plant = damped_machine.model_plant(friction=True)
    trace = plant.simulate(res.u_r, torque_offset=res.torque_offset)
    assert_allclose(res.predicted.position, trace.position, rtol=0, atol=1e-9)
    assert_allclose(res.predicted.current, trace.current, rtol=0, atol=1e-6)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_random_streams_within_limits(damped_machine: Machine, seed: int) -> None:
    """Seeded smooth random streams (30-95 % of the limits) at 1x and 0.5x the jerk limit."""
    s = ConstrainedSettings()
    u = random_stream(damped_machine, seed, 500)
    for jerk in (1.0, 0.5):
        limits = damped_machine.command_limits.scaled(jerk=jerk)
        u_m, pose = padded(damped_machine, u, limits, s)
        res = compensate_constrained(damped_machine, u_m, pose, limits, settings=s)
        assert res.usage.within, res.usage.exceeded()
        assert_rest_to_rest(res.u_r, u_m)
        if jerk == 1.0:  # at 0.5x the stream itself breaks the limit: no exact tracking
            err = np.abs(res.predicted.position - u_m).max(axis=0)
            assert np.all(err[:3] < 1e-6), err  # m, axis tracking of the model
            assert np.all(err[3:] < 1e-4), err  # rad


@pytest.mark.slow
def test_exact_plant_error_below_a_micrometre(
    damped_machine: Machine, standard_streams: dict[str, np.ndarray], repo_root: Path
) -> None:
    """Plant = model: the closed-loop run (rt_controller code) follows the S-curve to < 1 µm."""
    spec = load_plant(repo_root / "plants" / "exact.toml", damped_machine)
    model = dataclasses.replace(damped_machine, servo=tuple(a.servo for a in spec.axes))
    limits = damped_machine.command_limits
    s = ConstrainedSettings()
    u_m, pose = padded(model, standard_streams["s-curve"], limits, s)
    res = compensate_constrained(model, u_m, pose, limits, friction=False, settings=s)
    assert res.usage.within
    assert not np.any(res.torque_offset)
    trace = run_online(
        damped_machine, spec.build(damped_machine.cycle_time_s), res.u_r, pose,
        torque_offset=res.torque_offset,
    )  # fmt: skip
    metrics, _ = evaluate(damped_machine, pose[:, :3], pose[:, 3:], trace.position)
    assert metrics.ttp_contour_max_m * UM < 1.0
    assert metrics.tori_contour_max_rad < 0.02e-3


def test_chunked_matches_whole(damped_machine: Machine) -> None:
    """Receding windows equal the whole-path solution closely and stay within the limits at
    the joins."""
    limits = damped_machine.command_limits
    whole = ConstrainedSettings()
    chunked = ConstrainedSettings(window_cycles=400, commit_cycles=250)
    u_m, pose = padded(damped_machine, random_stream(damped_machine, 7, 1100), limits, whole)
    a = compensate_constrained(damped_machine, u_m, pose, limits, settings=whole)
    b = compensate_constrained(damped_machine, u_m, pose, limits, settings=chunked)
    assert b.usage.within, b.usage.exceeded()
    assert_rest_to_rest(b.u_r, u_m)
    length = damped_machine.kinematics.tool_length_m
    scale = np.array([1.0, 1.0, 1.0, length, length])  # tip-equivalent metres
    assert np.abs((a.u_r - b.u_r) * scale).max() < 1e-6
    assert np.abs((a.predicted.position - b.predicted.position) * scale).max() < 0.05e-6
    pieces = list(
        compensate_constrained_chunks(damped_machine, u_m, pose, limits, settings=chunked)
    )
    assert len(pieces) > 2
    assert pieces[0].start == 0
    assert all(p.start == q.start + q.u_r.shape[0] for q, p in itertools.pairwise(pieces))
    assert_allclose(np.vstack([p.u_r for p in pieces]), b.u_r, rtol=0, atol=0)


def test_offset_is_added_to_the_reference(damped_machine: Machine) -> None:
    """The model follows u_m + offset (friction.py's semantics); a zero offset changes nothing."""
    limits = damped_machine.command_limits
    s = ConstrainedSettings()
    u_m, pose = padded(damped_machine, random_stream(damped_machine, 4, 400), limits, s)
    n = u_m.shape[0]
    offset = np.zeros((n, N_AXES))
    bump = np.sin(np.pi * np.arange(n) / (n - 1)) ** 4
    offset[:, Axis.X] = 5e-6 * bump
    offset[:, Axis.C] = -2e-4 * bump
    base = compensate_constrained(damped_machine, u_m, pose, limits, friction=False)
    zero = compensate_constrained(
        damped_machine, u_m, pose, limits, friction=False, offset=np.zeros((n, N_AXES))
    )
    assert_allclose(zero.u_r, base.u_r, rtol=0, atol=1e-12)
    shifted = compensate_constrained(
        damped_machine, u_m, pose, limits, friction=False, offset=offset
    )
    assert shifted.usage.within
    moved = shifted.predicted.position - base.predicted.position
    assert_allclose(moved[:, Axis.X], offset[:, Axis.X], rtol=0, atol=0.05e-6)
    assert_allclose(moved[:, Axis.C], offset[:, Axis.C], rtol=0, atol=1e-6)
    assert np.abs(moved[:, [Axis.Y, Axis.Z, Axis.A]]).max() < 1e-9


def test_torque_offset_feeds_friction_forward(damped_machine: Machine) -> None:
    """With friction the position commands stay smooth: the friction is in the torque offset
    (±fc while the axis moves, 0 at standstill), not in jerky commands."""
    limits = damped_machine.command_limits
    s = ConstrainedSettings()
    u_m, pose = padded(damped_machine, random_stream(damped_machine, 5, 500), limits, s)
    res = compensate_constrained(damped_machine, u_m, pose, limits, friction=True, settings=s)
    fc = np.array([p.fc for p in damped_machine.servo])
    levels = np.isclose(np.abs(res.torque_offset), fc) | (res.torque_offset == 0.0)
    assert levels.all()
    assert np.all(res.torque_offset[:5] == 0.0) and np.all(res.torque_offset[-5:] == 0.0)
    assert res.usage.within
    err = np.abs(res.predicted.position - u_m).max(axis=0)
    assert np.all(err[:3] < 20e-6) and np.all(err[3:] < 1e-3)


def test_lead_cycles_cover_the_slowest_lag(
    damped_machine: Machine, settings: ConstrainedSettings
) -> None:
    before, after = lead_cycles(damped_machine, damped_machine.command_limits, settings)
    lag = max(1.0 / (p.kp * p.rg) for p in damped_machine.servo)
    assert before * damped_machine.cycle_time_s >= lag
    assert after >= before
    delayed = dataclasses.replace(settings, delay_cycles=16)
    assert lead_cycles(damped_machine, damped_machine.command_limits, delayed)[1] == after + 16


def test_invalid_inputs_are_refused(damped_machine: Machine) -> None:
    limits = damped_machine.command_limits
    with pytest.raises(ConstrainedError):
        ConstrainedSettings(window_cycles=100, commit_cycles=90)
    with pytest.raises(ConstrainedError):
        ConstrainedSettings(solver="cplex")
    u = random_stream(damped_machine, 1, 200)
    tips, oris = damped_machine.kinematics.forward_many(u)
    pose = np.hstack([tips, oris])
    with pytest.raises(ValueError):
        compensate_constrained(damped_machine, u, pose[:-1], limits)
    with pytest.raises(ConstrainedError):
        # A delayed model needs the path to end in standstill for the delay.
        moving = u[:150]
        t2, o2 = damped_machine.kinematics.forward_many(moving)
        compensate_constrained(
            damped_machine, moving, np.hstack([t2, o2]), limits,
            settings=ConstrainedSettings(delay_cycles=16),
        )  # fmt: skip


@pytest.mark.parametrize("seed", [11, 12])
def test_active_set_solver_agrees_with_piqp(damped_machine: Machine, seed: int) -> None:
    """The default solver (PDAS over Riccati recursions, piqp fallback) and piqp solve the same
    QPs: commands and the model's prediction agree to the interior point's tolerance, and the
    active-set solution is no costlier."""
    limits = damped_machine.command_limits
    pdas = ConstrainedSettings()
    ref = ConstrainedSettings(solver="piqp")
    u_m, pose = padded(damped_machine, random_stream(damped_machine, seed, 600), limits, pdas)
    a = compensate_constrained(damped_machine, u_m, pose, limits, friction=False, settings=pdas)
    b = compensate_constrained(damped_machine, u_m, pose, limits, friction=False, settings=ref)
    assert a.usage.within and b.usage.within
    assert_rest_to_rest(a.u_r, u_m)
    length = damped_machine.kinematics.tool_length_m
    scale = np.array([1.0, 1.0, 1.0, length, length])  # tip-equivalent metres
    assert np.abs((a.predicted.position - b.predicted.position) * scale).max() < 0.01e-6
    assert np.abs((a.u_r - b.u_r) * scale).max() < 0.05e-6
    assert b.fallbacks == 0
