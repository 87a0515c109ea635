"""Every limit holds on seeded random dual-NURBS paths that start, pass near and pass through
the rotary singularity (the generator of bench/interpolation.py, fewer paths); C is brought into
its travel; the grid refined near the singularity pays off and keeps its bound."""

from __future__ import annotations

import numpy as np
import pytest

from shared.axes import Axis
from shared.machine import Machine
from twin_server.interpolation import InterpolationOptions, check_limits, interpolate
from twin_server.interpolation.arclength import ArcLengthTable
from twin_server.interpolation.schedule import PathGrid, PoseEvaluator
from twin_server.toolpath.designs import RANDOM_KINDS, random_path

KINDS = RANDOM_KINDS
# Seeds of the bench's random paths whose C curve left the +-720 deg travel on the principal
# start branch (the first part of issue 15): C spans 637..952 deg there.
LEFT_TRAVEL = (13, 37, 80)


@pytest.mark.parametrize("seed", range(8))
def test_random_paths_meet_every_limit(seed: int, paper_machine: Machine) -> None:
    kind = KINDS[seed % len(KINDS)]
    it = interpolate(random_path(seed, kind), paper_machine)
    rep = check_limits(it, paper_machine)
    assert rep.passed, (kind, rep.violations)
    assert it.orientation_deviation_rad.max() <= it.options.orientation_tolerance_rad
    # C never turns by more than a small step per cycle (no half-turn flips).
    assert np.abs(np.diff(it.axes[:, 4])).max() < 0.05


@pytest.mark.parametrize("seed", LEFT_TRAVEL)
def test_c_is_brought_inside_its_travel(seed: int, damped_machine: Machine) -> None:
    it = interpolate(random_path(seed, KINDS[seed % len(KINDS)]), damped_machine)
    kin = damped_machine.kinematics
    c = it.axes[:, Axis.C]
    assert kin.travel_min[Axis.C] <= c.min() and c.max() <= kin.travel_max[Axis.C]
    assert check_limits(it, damped_machine).passed
    assert np.abs(np.diff(c)).max() < 0.05  # moved as a whole, no flip on the way


def test_refined_grid_is_faster_near_the_singularity(damped_machine: Machine) -> None:
    # A pass beside the C axis: C makes a half turn within a few mm.
    path = random_path(0, "tilted")
    coarse = interpolate(path, damped_machine, InterpolationOptions(grid_refine_max=1))
    fine = interpolate(path, damped_machine)
    assert check_limits(coarse, damped_machine).passed
    assert check_limits(fine, damped_machine).passed
    assert fine.duration_s < 0.8 * coarse.duration_s


def test_grid_refinement_respects_its_point_bound(damped_machine: Machine) -> None:
    path = random_path(0, "tilted")
    opts = InterpolationOptions()
    table = ArcLengthTable.build(path.tip, opts.table_step_m)
    evaluator = PoseEvaluator.build(path)
    args = (path, evaluator, table, damped_machine.kinematics, opts.grid_step_m, 0.035, 0.002)
    coarse = PathGrid.sample(*args, 1, 10**6)
    bounded = PathGrid.sample(*args, 16, 3 * coarse.s.size)
    fine = PathGrid.sample(*args, 16, 10**6)
    assert coarse.s.size < bounded.s.size <= 3 * coarse.s.size < fine.s.size
    assert fine.s.size <= 16 * coarse.s.size
