"""The paper's experiment offline on the S-shaped path (issue: MPCC "must be true" figures)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from numpy.testing import assert_allclose

from shared.machine import Machine, PlantSpec
from shared.machine_file import load_plant
from twin_server.cases import CaseResult, case_plans, critical_warnings, run_cases
from twin_server.simulation import critical_gain, run_online
from twin_server.toolpath.loader import load_toolpath
from twin_server.toolpath.model import Toolpath, ToolpathLimits


@pytest.fixture(scope="module")
def s_curve() -> Toolpath:
    return load_toolpath("s-curve")


@pytest.fixture(scope="module")
def exact_plant_damped(damped_machine: Machine, repo_root) -> PlantSpec:  # type: ignore[no-untyped-def]
    return load_plant(repo_root / "plants" / "exact.toml", damped_machine)


@pytest.fixture(scope="module")
def cases_exact(damped_machine, exact_plant_damped, s_curve) -> list[CaseResult]:  # type: ignore[no-untyped-def]
    return run_cases(damped_machine, exact_plant_damped, s_curve)


@pytest.fixture(scope="module")
def cases_mismatch(damped_machine, mismatch_plant, s_curve) -> list[CaseResult]:  # type: ignore[no-untyped-def]
    return run_cases(damped_machine, mismatch_plant, s_curve)


def reduction(results: list[CaseResult], case: int) -> float:
    return 1.0 - results[case - 1].metrics.ttp_contour_max_m / results[0].metrics.ttp_contour_max_m


def test_mpcc_removes_95_percent_with_exact_plant(cases_exact: list[CaseResult]) -> None:
    assert reduction(cases_exact, 2) >= 0.95


def test_mpcc_removes_70_percent_with_mismatched_plant(cases_mismatch: list[CaseResult]) -> None:
    assert reduction(cases_mismatch, 2) >= 0.70


def test_feedback_improves_on_mpcc_without_oscillating(cases_mismatch: list[CaseResult]) -> None:
    case2 = cases_mismatch[1].metrics
    for r in cases_mismatch[2:]:
        assert r.k_ce is not None and r.k_ce <= 0.3
        assert r.metrics.ttp_contour_max_m < case2.ttp_contour_max_m
        assert r.metrics.ttp_contour_mean_m < case2.ttp_contour_mean_m
        assert not r.metrics.oscillating
    # The effect grows with the gain (paper Table 3).
    means = [r.metrics.ttp_contour_mean_m for r in cases_mismatch[2:]]
    assert means == sorted(means, reverse=True)


def test_oscillation_flags_gains_beyond_critical(
    damped_machine, exact_plant_damped, s_curve
) -> None:  # type: ignore[no-untyped-def]
    k_crit = min(critical_gain(damped_machine))
    res = run_cases(
        damped_machine, exact_plant_damped, s_curve, k_ce=(0.3, 1.1 * k_crit, 1.5 * k_crit)
    )
    assert [r.metrics.oscillating for r in res[2:]] == [False, True, True]
    assert [bool(r.flags) for r in res[2:]] == [False, True, True]
    assert "critical gain" in res[3].flags[0]
    warnings = critical_warnings(damped_machine, (0.3, 1.1 * k_crit))
    assert len(warnings) == 1 and "exceeds the critical gain" in warnings[0]


def test_paper_machine_feedback_above_critical_is_flagged(
    paper_machine: Machine, repo_root
) -> None:  # type: ignore[no-untyped-def]
    """Table 1 as printed: K_ce 0.25 is far above X's critical gain 0.015; the cases say so
    and the sustained mode on the exact plant is seen in the correction itself."""
    plant = load_plant(repo_root / "plants" / "exact.toml", paper_machine)
    res = run_cases(paper_machine, plant, load_toolpath("circle"), k_ce=(0.25,))
    flags = res[2].flags
    assert any("critical gain" in f for f in flags)
    assert any("sustained feedback mode" in f for f in flags)
    assert any("raises the contour error" in f for f in flags)
    assert not res[1].flags


def test_cases_run_rest_to_rest_on_the_toolpath_limits(
    damped_machine: Machine, exact_plant_damped: PlantSpec, s_curve: Toolpath
) -> None:
    none, mpcc = case_plans(damped_machine, s_curve)
    for plan in (none, mpcc):
        tr = run_online(damped_machine, exact_plant_damped.build(0.002), plan.u_r, plan.pose)
        assert_allclose(tr.position[0], plan.u_m[0], atol=1e-7)
        assert_allclose(tr.position[-1], plan.u_m[-1], atol=5e-5)  # stiction: within 0.05 mrad
        assert np.abs(tr.velocity[-1]).max() < 1e-4
    assert mpcc.lead_in > 0
    assert_allclose(mpcc.u_r[0], mpcc.u_m[0], rtol=0, atol=1e-12)
    # A toolpath's own limits are honoured: a lower tip acceleration makes a longer plan.
    limits = ToolpathLimits(tip_acceleration_max_m_per_s2=0.2)
    slow = dataclasses.replace(s_curve, limits=limits)
    assert case_plans(damped_machine, slow)[0].cycles > none.cycles


def test_iterations_drop_after_mpcc(
    cases_exact: list[CaseResult], cases_mismatch: list[CaseResult]
) -> None:
    for results in (cases_exact, cases_mismatch):
        assert results[1].metrics.mean_iterations < 0.5 * results[0].metrics.mean_iterations
