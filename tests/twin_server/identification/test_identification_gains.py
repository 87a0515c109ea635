"""Drive-gain identification and the identifiability verdict, on samples of the plant code:
a drive whose Kv is 10 % below the machine file (plants/mismatch_hard.toml) is identified from
the currents and carried into the model version; an axis the run does not excite is reported
"not identifiable", without an interval, and keeps the previous model's values."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from shared.axes import Axis
from shared.machine import Machine, PlantSpec
from shared.machine_file import load_plant
from shared.servo import stability_report
from twin_server.identification.estimation import (
    DRIVE_GAINS,
    NOT_IDENTIFIABLE,
    Z_95,
    IdentificationOptions,
    RunData,
    _covariance,
    identify,
    model_with_servo,
    servo_from_json,
)
from twin_server.interpolation import Interpolation, interpolate
from twin_server.simulation import run_online
from twin_server.toolpath import load_toolpath

GAIN_TOLERANCE = 0.02
"""Identified drive gains within 2 % of the truth."""

JM_TOLERANCE = 0.03
FC_TOLERANCE = 0.10

KV_LOW_AXES = (Axis.X, Axis.Y)
"""Axes whose drive Kv is 10 % below the machine file in plants/mismatch_hard.toml."""

CURRENT_NOISE_A = (0.02, 0.01, 0.005, 2e-5, 0.02)
"""Current-sensor noise added to the hard plant (as plants/mismatch_noisy.toml)."""


@pytest.fixture(scope="module")
def s_curve(damped_machine: Machine) -> Interpolation:
    return interpolate(load_toolpath("s-curve").path, damped_machine)


@pytest.fixture(scope="module")
def hard_plant(repo_root: Path, damped_machine: Machine) -> PlantSpec:
    """plants/mismatch_hard.toml (friction 1.6x, Kv 10 % low on X and Y) with noisy currents."""
    spec = load_plant(repo_root / "plants" / "mismatch_hard.toml", damped_machine)
    axes = tuple(
        dataclasses.replace(a, current_noise_std=std)
        for a, std in zip(spec.axes, CURRENT_NOISE_A, strict=True)
    )
    return dataclasses.replace(spec, axes=axes)


def run_on(spec: PlantSpec, machine: Machine, interp: Interpolation) -> RunData:
    pose = np.hstack([interp.tip, interp.orientation])
    tr = run_online(machine, spec.build(machine.cycle_time_s), interp.axes, pose)
    return RunData(tr.applied, tr.position, tr.velocity, tr.current, "offline")


def test_mismatch_hard_plant_file(repo_root: Path, damped_machine: Machine) -> None:
    spec = load_plant(repo_root / "plants" / "mismatch_hard.toml", damped_machine)
    mismatch = load_plant(repo_root / "plants" / "mismatch.toml", damped_machine)
    for axis in Axis:
        true, file, soft = spec.axes[axis].servo, damped_machine.servo[axis], mismatch.axes[axis]
        assert true.fc == pytest.approx(1.6 * file.fc, rel=1e-12)
        kv_factor = 0.9 if axis in KV_LOW_AXES else 1.0
        assert true.kv == pytest.approx(kv_factor * file.kv, rel=1e-12)
        for name in ("kp", "kiv", "kt", "rg", "jm", "cm"):
            assert getattr(true, name) == getattr(soft.servo, name), (axis.name, name)
        assert spec.axes[axis].disturbance == soft.disturbance
        assert spec.axes[axis].encoder_resolution == soft.encoder_resolution
        assert stability_report(true, damped_machine.cycle_time_s).stable, axis.name


@pytest.fixture(scope="module")
def hard_identification(
    damped_machine: Machine, hard_plant: PlantSpec, s_curve: Interpolation
) -> tuple:
    run = run_on(hard_plant, damped_machine, s_curve)
    return run, identify(damped_machine, [run])


def test_kv_error_is_identified_and_carried_into_the_model(
    damped_machine: Machine, hard_plant: PlantSpec, hard_identification: tuple
) -> None:
    _, ident = hard_identification
    for axis in Axis:
        true, file = hard_plant.axes[axis].servo, damped_machine.servo[axis]
        gains = {g.name: g for g in ident.axes[axis].gains}
        for name in DRIVE_GAINS:
            g = gains[name]
            assert g.estimate == pytest.approx(getattr(true, name), rel=GAIN_TOLERANCE)
            # Honest interval: the truth within it, up to the quadrature/quantisation floor.
            assert abs(g.estimate - getattr(true, name)) < Z_95 * g.std, (axis.name, name)
            expect = "differs" if (axis in KV_LOW_AXES and name == "kv") else "agrees"
            assert g.status == expect, (axis.name, name, g.estimate / g.machine_file)
        model = ident.model.servo[axis]
        if axis in KV_LOW_AXES:
            # The model takes the identified Kv; Kp, Kiv agree and stay the file's.
            assert model.kv == gains["kv"].value == gains["kv"].estimate
            assert model.kv == pytest.approx(true.kv, rel=GAIN_TOLERANCE)
            assert "kv" in ident.axes[axis].reason
        else:
            assert model.kv == file.kv
        assert model.kp == file.kp and model.kiv == file.kiv
        assert model.kt == file.kt and model.rg == file.rg


def test_corrected_gains_give_the_true_mechanics(
    damped_machine: Machine, hard_plant: PlantSpec, hard_identification: tuple
) -> None:
    # With the file's Kv, Jm of X and Y came out 7-8 % high; with the identified one, within 3 %.
    _, ident = hard_identification
    for axis in (Axis.X, Axis.Y, Axis.A, Axis.C):
        true, file = hard_plant.axes[axis].servo, damped_machine.servo[axis]
        scale = file.kt / true.kt
        params = ident.axes[axis].parameters
        jm, fc = params["jm"], params["fc"]
        assert jm.value == pytest.approx(true.jm * scale, rel=JM_TOLERANCE), axis.name
        assert fc.value == pytest.approx(true.fc * scale, rel=FC_TOLERANCE), axis.name
        # The interval (with the gains' uncertainty propagated) covers the truth.
        assert abs(jm.estimate - true.jm * scale) < 4 * jm.std + 1e-3 * jm.estimate, axis.name
        assert ident.axes[axis].servo.jm == jm.value
    for fit in ident.following_error_fit_pct.values():
        assert fit["identified"] is not None and fit["previous"] is not None
        assert fit["identified"] >= fit["previous"]


def test_model_version_carries_the_identified_gains(
    damped_machine: Machine, hard_identification: tuple
) -> None:
    # What services/models.py stores (servo_json) and promotes (model_with_servo) for plans.
    _, ident = hard_identification
    stored = json.loads(json.dumps(ident.servo_json()))
    promoted = model_with_servo(damped_machine, servo_from_json(stored))
    assert promoted == ident.model
    for axis in KV_LOW_AXES:
        assert promoted.servo[axis].kv == pytest.approx(0.9 * damped_machine.servo[axis].kv, 0.02)
        # The next plan's MPCC model is built from these matrices.
        new, old = promoted.discrete_servos()[axis], damped_machine.discrete_servos()[axis]
        assert not np.allclose(new.a, old.a, rtol=1e-3)
    doc = json.loads(json.dumps(ident.to_dict(), allow_nan=False))
    kv = doc["axes"]["X"]["drive_gains"]["kv"]
    assert kv["status"] == "differs" and kv["value"] == kv["estimate"]
    assert kv["ci95"][0] < kv["estimate"] < kv["ci95"][1]
    assert kv["ratio_to_machine_file"] == pytest.approx(0.9, rel=0.02)


def test_gain_that_agrees_with_the_previous_model_keeps_it(
    damped_machine: Machine, hard_identification: tuple
) -> None:
    # A second identification on a model that already has the right Kv keeps that model's value
    # (no churn by noise), while still reporting that it differs from the machine file.
    run, first = hard_identification
    second = identify(damped_machine, [run], previous=first.model)
    for axis in KV_LOW_AXES:
        kv = {g.name: g for g in second.axes[axis].gains}["kv"]
        assert kv.status == "differs"
        assert kv.value == kv.previous == first.model.servo[axis].kv


def test_axis_not_excited_is_not_identifiable_and_keeps_the_previous_model(
    damped_machine: Machine, hard_plant: PlantSpec, s_curve: Interpolation
) -> None:
    held = s_curve.axes.copy()
    held[:, Axis.Z] = held[0, Axis.Z]
    run = run_on(hard_plant, damped_machine, dataclasses.replace(s_curve, axes=held))
    # The model in use differs from the file on Z: it is what Z keeps.
    servo = list(damped_machine.servo)
    servo[Axis.Z] = servo[Axis.Z].scaled(jm=1.05, kv=1.01, fc=1.2)
    previous = model_with_servo(damped_machine, servo)
    ident = identify(damped_machine, [run], previous=previous)
    z = ident.axes[Axis.Z]
    assert z.status == NOT_IDENTIFIABLE and "moved" in z.reason
    assert z.servo == previous.servo[Axis.Z]
    doc = json.loads(json.dumps(ident.to_dict(), allow_nan=False))["axes"]["Z"]
    for name in ("jm", "cm", "fc", "load"):
        p = doc["parameters"][name]
        assert p["status"] == NOT_IDENTIFIABLE, name
        assert p["value"] is None and p["ci95"] is None and p["relative_ci95_pct"] is None
        assert p["reason"]
    for name in DRIVE_GAINS:
        g = doc["drive_gains"][name]
        assert g["status"] == NOT_IDENTIFIABLE, name
        assert g["ci95"] is None and g["estimate"] is None
        assert g["value"] == getattr(previous.servo[Axis.Z], name)
    assert ident.axes[Axis.X].status == "identified"


def test_weak_parameter_has_no_interval(
    damped_machine: Machine, mismatch_plant: PlantSpec, s_curve: Interpolation
) -> None:
    # Y's Cm on the S-shaped path with 0.5 N load noise (docs/model.md): reported, no interval.
    ident = identify(damped_machine, [run_on(mismatch_plant, damped_machine, s_curve)])
    cm = ident.to_dict()["axes"]["Y"]["parameters"]["cm"]
    assert cm["status"] == NOT_IDENTIFIABLE
    assert cm["ci95"] is None and cm["value"] is None
    assert "half-width" in cm["reason"] or "not determined" in cm["reason"]


def test_rank_deficient_direction_has_infinite_variance() -> None:
    rng = np.random.default_rng(7)
    a = rng.normal(size=200)
    jac = np.column_stack((a, 2.0 * a, rng.normal(size=200), np.zeros(200)))
    _, var, cond = _covariance(jac, rng.normal(size=200), 1e-10)
    assert np.isinf(var[[0, 1, 3]]).all()
    assert np.isfinite(var[2])
    assert np.isinf(cond)


def test_saturated_cycles_are_left_out(
    damped_machine: Machine, hard_plant: PlantSpec, s_curve: Interpolation
) -> None:
    # A drive whose peak current is 80 % of what the path asks: the cycles at the limit break
    # the linear current law (and anti-windup holds the integrator). Left out, and the run split
    # there, the gains and Jm still come out right.
    import shared.plant

    limits = getattr(shared.plant, "DriveLimits", None)
    if limits is None:
        pytest.skip("shared.plant has no DriveLimits (current saturation) yet")
    peak = np.abs(run_on(hard_plant, damped_machine, s_curve).current).max(axis=0)
    current_max = tuple(float(v) for v in 0.8 * peak)
    axes = tuple(
        dataclasses.replace(a, drive=limits(current_max_a=c))
        for a, c in zip(hard_plant.axes, current_max, strict=True)
    )
    run = run_on(dataclasses.replace(hard_plant, axes=axes), damped_machine, s_curve)
    opts = IdentificationOptions(current_limit_a=current_max)
    ident = identify(damped_machine, [run], options=opts)
    for axis in (Axis.X, Axis.Y, Axis.C):
        fit, true = ident.axes[axis], hard_plant.axes[axis].servo
        assert fit.saturated_cycles > 0, axis.name
        for g in fit.gains:
            assert g.estimate == pytest.approx(getattr(true, g.name), rel=GAIN_TOLERANCE)
        scale = damped_machine.servo[axis].kt / true.kt
        assert fit.parameters["jm"].estimate == pytest.approx(true.jm * scale, rel=JM_TOLERANCE)
