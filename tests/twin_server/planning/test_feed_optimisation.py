"""Feed optimisation offline: re-timing keeps the path and the limits, the feed drops only where
the twin predicts the TTP tolerance would be exceeded, and the plant (the rt_controller's code)
then meets the tolerance; the added machining time is reported."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from shared.contour import contour_errors
from shared.machine import Machine, PlantSpec
from shared.machine_file import load_plant
from twin_server.identification.estimation import RunData, identify
from twin_server.identification.friction import compensate_with_friction
from twin_server.interpolation import Interpolation, interpolate
from twin_server.planning.compensate import CompensatedRun, compensate_interpolation
from twin_server.planning.feed import (
    FeedOptimisationError,
    _ramped,
    optimise_feed,
    retime,
)
from twin_server.planning.recipe import CompensationKind, PlanRecipe
from twin_server.simulation import evaluate, run_online
from twin_server.toolpath import load_toolpath

TOLERANCE_M = 1e-6


@pytest.fixture(scope="module")
def s_curve(damped_machine: Machine) -> Interpolation:
    return interpolate(load_toolpath("s-curve").path, damped_machine)


@pytest.fixture(scope="module")
def identified(
    damped_machine: Machine, mismatch_plant: PlantSpec, s_curve: Interpolation
) -> Machine:
    """The model identified from one friction-compensated run on the mismatched plant."""
    pose = np.hstack([s_curve.tip, s_curve.orientation])
    comp = compensate_with_friction(damped_machine, s_curve.axes, pose)
    tr = run_online(damped_machine, mismatch_plant.build(0.002), comp.u_r, pose)
    run = RunData(tr.applied, tr.position, tr.velocity, tr.current)
    return identify(damped_machine, [run]).model


def measured_ttp(
    machine: Machine, plant: PlantSpec, interp: Interpolation, u_r: np.ndarray
) -> float:
    pose = np.hstack([interp.tip, interp.orientation])
    tr = run_online(machine, plant.build(0.002), u_r, pose)
    return evaluate(machine, interp.tip, interp.orientation, tr.position)[0].ttp_contour_max_m


def test_retime_with_factor_one_is_the_identity(s_curve: Interpolation) -> None:
    same = retime(s_curve, np.ones(s_curve.cycles))
    assert same.cycles == s_curve.cycles
    assert_allclose(same.axes, s_curve.axes, rtol=0, atol=1e-12)
    assert_allclose(same.tip, s_curve.tip, rtol=0, atol=1e-12)


def test_retime_keeps_the_path_and_the_limits(s_curve: Interpolation) -> None:
    factor = np.ones(s_curve.cycles)
    factor[300:700] = 0.5
    slow = retime(s_curve, _ramped(factor, 50))  # raised-cosine ramps of 0.1 s
    assert slow.cycles > s_curve.cycles + 150
    assert slow.limit_report().passed
    # Every new point lies on the original path (its polyline, to the chord error).
    foot = contour_errors(s_curve.tip, s_curve.orientation, slow.tip, slow.orientation)
    assert foot.ttp_error_m.max() < 1e-6
    assert_allclose(slow.tip[-1], s_curve.tip[-1], atol=1e-12)


def test_feed_lowered_locally_meets_tolerance_predicted_and_measured(
    damped_machine: Machine, s_curve: Interpolation, repo_root
) -> None:  # type: ignore[no-untyped-def]
    """With a recipe whose error grows with the feed (the closed-form MPCC, no friction, on a
    plant equal to the model) the feed drops where the tolerance would be exceeded."""
    plant = load_plant(repo_root / "plants" / "exact.toml", damped_machine)
    recipe = PlanRecipe(compensation=CompensationKind.MPCC, friction=False)
    limits = damped_machine.command_limits

    def compensate(it: Interpolation) -> CompensatedRun:
        return compensate_interpolation(it, damped_machine, recipe, limits)

    before = compensate(s_curve)
    tr = run_online(damped_machine, plant.build(0.002), before.u_r, before.pose)
    pose_tip, pose_ori = before.pose[:, :3], before.pose[:, 3:]
    measured = evaluate(damped_machine, pose_tip, pose_ori, tr.position)[0].ttp_contour_max_m
    assert measured > TOLERANCE_M

    result = optimise_feed(s_curve, damped_machine, TOLERANCE_M, compensate=compensate)
    report = result.report()
    assert result.met and report["met_in_prediction"]
    assert result.predicted_ttp_max_m <= TOLERANCE_M
    assert result.original_predicted_ttp_max_m > TOLERANCE_M
    run = result.compensation  # padded to rest by the plan pipeline
    tr = run_online(damped_machine, plant.build(0.002), run.u_r, run.pose)
    pose_tip, pose_ori = run.pose[:, :3], run.pose[:, 3:]
    measured = evaluate(damped_machine, pose_tip, pose_ori, tr.position)[0].ttp_contour_max_m
    assert measured <= TOLERANCE_M
    assert 0.0 < result.added_time_s < 0.5 * result.original_duration_s
    assert report["added_time_s"] == pytest.approx(result.added_time_s, abs=1e-4)
    assert result.duration_s == pytest.approx(result.interpolation.duration_s)
    assert result.limits_passed
    # Local: the feed stays programmed over most of the path.
    assert np.mean(result.factor == 1.0) > 0.5
    assert report["lowered"] and all(s["min_factor"] < 1.0 for s in report["lowered"])


def test_tolerance_already_met_changes_nothing(s_curve: Interpolation, identified: Machine) -> None:
    result = optimise_feed(s_curve, identified, 1e-3)
    assert result.met and result.rounds == 1
    assert result.added_time_s == 0.0 and np.all(result.factor == 1.0)


def test_bad_tolerance_rejected(s_curve: Interpolation, identified: Machine) -> None:
    with pytest.raises(FeedOptimisationError, match="tolerance"):
        optimise_feed(s_curve, identified, 0.0)
