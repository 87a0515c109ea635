"""Servo identification on samples of the plant code (the rt_controller's per-cycle code):
accuracy against the known truth with sensor noise, no discretisation bias, the guard against
axes a run does not excite, the drive-gain check, and sensor noise that never moves the axes."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from shared.axes import Axis
from shared.machine import Machine, PlantSpec
from shared.machine_file import load_plant
from shared.plant import Plant
from shared.servo import ServoParams
from twin_server.identification.estimation import (
    NOT_IDENTIFIABLE,
    Identification,
    RunData,
    identify,
    servo_from_json,
)
from twin_server.interpolation import Interpolation, interpolate
from twin_server.simulation import run_online
from twin_server.toolpath import load_toolpath

IDENTIFIABLE_ON_S_CURVE = (Axis.X, Axis.Y, Axis.A, Axis.C)
"""Axes whose Jm, Cm and fc the S-shaped path excites; Z moves 9 mm at under 10 mm/s."""

JM_CM_TOLERANCE = 0.03
FC_TOLERANCE = 0.10


@pytest.fixture(scope="module")
def s_curve(damped_machine: Machine) -> Interpolation:
    return interpolate(load_toolpath("s-curve").path, damped_machine)


@pytest.fixture(scope="module")
def noisy_plant(repo_root: Path, damped_machine: Machine) -> PlantSpec:
    """The mismatch plant's truth with current-sensor noise (plants/mismatch_noisy.toml)."""
    return load_plant(repo_root / "plants" / "mismatch_noisy.toml", damped_machine)


def run_on(plant: Plant, machine: Machine, interp: Interpolation) -> RunData:
    pose = np.hstack([interp.tip, interp.orientation])
    tr = run_online(machine, plant, interp.axes, pose)
    return RunData(tr.applied, tr.position, tr.velocity, tr.current, "offline")


def truth(spec: PlantSpec, machine: Machine, axis: Axis) -> dict[str, float]:
    """True Jm, Cm, fc in the machine file's Kt: currents and motion determine only Jm/Kt,
    Cm/Kt and fc/Kt (the model with these values behaves identically)."""
    true, model = spec.axes[axis].servo, machine.servo[axis]
    scale = model.kt / true.kt
    return {k: getattr(true, k) * scale for k in ("jm", "cm", "fc")}


def relative_errors(ident: Identification, spec: PlantSpec, machine: Machine, axis: Axis) -> dict:
    est = ident.axes[axis].parameters
    t = truth(spec, machine, axis)
    return {k: abs(est[k].value / t[k] - 1.0) for k in t if est[k].value is not None}


@pytest.mark.parametrize("seed", [20261214, 1, 2])
def test_identified_within_3_and_10_percent_with_sensor_noise(
    damped_machine: Machine, noisy_plant: PlantSpec, s_curve: Interpolation, seed: int
) -> None:
    spec = dataclasses.replace(noisy_plant, seed=seed)
    run = run_on(spec.build(damped_machine.cycle_time_s), damped_machine, s_curve)
    # The currents are noisy: about 0.02 A on X, as the plant file says.
    ident = identify(damped_machine, [run])
    assert ident.axes[Axis.X].current_residual_rms_a == pytest.approx(0.02, rel=0.15)
    for axis in IDENTIFIABLE_ON_S_CURVE:
        fit = ident.axes[axis]
        assert fit.status == "identified", (axis.name, fit.reason)
        err = relative_errors(ident, spec, damped_machine, axis)
        assert err["jm"] < JM_CM_TOLERANCE, (axis.name, err)
        assert err["cm"] < JM_CM_TOLERANCE, (axis.name, err)
        assert err["fc"] < FC_TOLERANCE, (axis.name, err)
        # The interval is honest: the truth is within a few standard errors, up to the bias
        # floor of encoder quantisation and quadrature (below 0.1 %, docs/model.md).
        for name, value in truth(spec, damped_machine, axis).items():
            p = fit.parameters[name]
            assert abs(p.estimate - value) < 4.0 * p.std + 1e-3 * value, (axis.name, name)
        assert fit.r2 > 0.99
    # Whatever is reported as identified on Z also meets the tolerance; the rest says so.
    z = ident.axes[Axis.Z]
    for name, err in relative_errors(ident, spec, damped_machine, Axis.Z).items():
        assert err < (FC_TOLERANCE if name == "fc" else JM_CM_TOLERANCE), name
    assert all(
        (p.value is None) == (z.status == NOT_IDENTIFIABLE or name in z.reason)
        for name, p in z.parameters.items()
        if name != "load"
    )


def test_no_discretisation_bias_without_noise(
    damped_machine: Machine, mismatch_plant: PlantSpec, s_curve: Interpolation
) -> None:
    # Same truth, no load noise, no quantisation: the ZOH fit recovers it to rounding.
    axes = tuple(
        dataclasses.replace(a, encoder_resolution=0.0, disturbance=type(a.disturbance)())
        for a in mismatch_plant.axes
    )
    spec = dataclasses.replace(mismatch_plant, axes=axes)
    ident = identify(damped_machine, [run_on(spec.build(0.002), damped_machine, s_curve)])
    for axis in (Axis.X, Axis.Y, Axis.A, Axis.C):
        err = relative_errors(ident, spec, damped_machine, axis)
        assert max(err.values()) < 5e-3, (axis.name, err)


def test_weakly_excited_parameter_is_not_identifiable(
    damped_machine: Machine, mismatch_plant: PlantSpec, s_curve: Interpolation
) -> None:
    # The shipped mismatch plant has 0.5 N load noise on Y; its viscous force on this path is
    # below 0.6 N, so Cm of Y cannot be pinned to 3 %: reported, not guessed, and kept.
    run = run_on(mismatch_plant.build(0.002), damped_machine, s_curve)
    ident = identify(damped_machine, [run])
    y = ident.axes[Axis.Y]
    assert y.status == "partial"
    assert y.parameters["cm"].value is None
    assert "cm" in y.reason
    assert y.servo.cm == damped_machine.servo[Axis.Y].cm
    assert y.parameters["jm"].value is not None
    assert ident.to_dict()["axes"]["Y"]["parameters"]["cm"]["status"] == NOT_IDENTIFIABLE


def test_axis_that_does_not_move_is_not_identifiable(
    damped_machine: Machine, noisy_plant: PlantSpec, s_curve: Interpolation
) -> None:
    held = s_curve.axes.copy()
    held[:, Axis.Z] = held[0, Axis.Z]
    interp = dataclasses.replace(s_curve, axes=held)
    ident = identify(damped_machine, [run_on(noisy_plant.build(0.002), damped_machine, interp)])
    z = ident.axes[Axis.Z]
    assert z.status == NOT_IDENTIFIABLE
    assert "moved" in z.reason
    assert all(p.value is None for p in z.parameters.values())
    assert z.servo == damped_machine.servo[Axis.Z]
    assert ident.axes[Axis.X].status == "identified"


def test_drive_gain_check_flags_a_wrong_machine_file(
    damped_machine: Machine, noisy_plant: PlantSpec, s_curve: Interpolation
) -> None:
    axes = list(noisy_plant.axes)
    axes[Axis.X] = dataclasses.replace(axes[Axis.X], servo=axes[Axis.X].servo.scaled(kv=1.1))
    spec = dataclasses.replace(noisy_plant, axes=tuple(axes))
    ident = identify(damped_machine, [run_on(spec.build(0.002), damped_machine, s_curve)])
    gains = {g.name: g for g in ident.axes[Axis.X].gains}
    assert gains["kv"].status == "differs"
    assert gains["kv"].estimate == pytest.approx(1.1 * damped_machine.servo[Axis.X].kv, rel=0.01)
    # ... and the model uses the identified gain (test_identification_gains.py has more).
    assert ident.model.servo[Axis.X].kv == gains["kv"].estimate
    assert {g.name: g.status for g in ident.axes[Axis.Y].gains} == {
        "kp": "agrees",
        "kv": "agrees",
        "kiv": "agrees",
    }


def test_model_keeps_file_gains_that_agree_and_round_trips(
    damped_machine: Machine, noisy_plant: PlantSpec, s_curve: Interpolation
) -> None:
    ident = identify(damped_machine, [run_on(noisy_plant.build(0.002), damped_machine, s_curve)])
    servo = servo_from_json(ident.servo_json())
    assert servo == ident.model.servo
    for axis in Axis:
        for name in ("kp", "kv", "kiv", "kt", "rg"):
            assert getattr(servo[axis], name) == getattr(damped_machine.servo[axis], name)
    # The identified model reproduces the measured following error better than the file's.
    for fit in ident.following_error_fit_pct.values():
        assert fit["identified"] is not None and fit["previous"] is not None
        assert fit["identified"] >= fit["previous"]


def test_sensor_noise_changes_the_readings_never_the_motion(
    noisy_plant: PlantSpec, s_curve: Interpolation
) -> None:
    quiet = dataclasses.replace(
        noisy_plant,
        axes=tuple(
            dataclasses.replace(a, current_noise_std=0.0, velocity_noise_std=0.0)
            for a in noisy_plant.axes
        ),
    )
    loud = dataclasses.replace(
        noisy_plant,
        axes=tuple(dataclasses.replace(a, velocity_noise_std=1e-4) for a in noisy_plant.axes),
    )
    a = quiet.build(0.002).simulate(s_curve.axes)
    b = loud.build(0.002).simulate(s_curve.axes)
    assert np.array_equal(a.position_true, b.position_true)
    assert np.array_equal(a.position, b.position)
    noise = b.current - a.current
    std = np.array([ax.current_noise_std for ax in noisy_plant.axes])
    assert_allclose(noise.std(axis=0), std, rtol=0.1)
    assert_allclose((b.velocity - a.velocity).std(axis=0), 1e-4, rtol=0.1)
    # Reproducible: the same seed gives the same noise.
    c = loud.build(0.002).simulate(s_curve.axes)
    assert np.array_equal(b.current, c.current)


def test_servo_json_rejects_malformed() -> None:
    from twin_server.identification.estimation import IdentificationError, servo_to_json

    good = servo_to_json([ServoParams(1, 1, 1, 1, 1, 1, 0, 0)] * 5)
    with pytest.raises(IdentificationError):
        servo_from_json(good[:4])
    bad = [dict(r) for r in good]
    del bad[2]["jm"]
    with pytest.raises(IdentificationError, match="axis Z"):
        servo_from_json(bad)


def test_plant_file_sensor_section(
    repo_root: Path, damped_machine: Machine, tmp_path: Path
) -> None:
    from shared.errors import ConfigError, ServoModelError
    from shared.plant import PlantAxis

    spec = load_plant(repo_root / "plants" / "mismatch_noisy.toml", damped_machine)
    assert [a.current_noise_std for a in spec.axes] == [0.02, 0.01, 0.005, 2e-5, 0.02]
    assert all(a.velocity_noise_std == 0.0 for a in spec.axes)
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "b"\n[axes.X.sensor]\ncurrent_noise_a = 0.1\n', encoding="utf-8")
    with pytest.raises(ConfigError, match=r"axes\.X\.sensor\.current_noise_a: unknown key"):
        load_plant(bad, damped_machine)
    with pytest.raises(ServoModelError, match="current_noise_std"):
        PlantAxis(servo=damped_machine.servo[0], current_noise_std=-1.0)
