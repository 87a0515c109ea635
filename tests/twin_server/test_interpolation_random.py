"""Every limit holds on seeded random dual-NURBS paths that start, pass near and pass through
the rotary singularity (the generator of bench/interpolation.py, fewer paths)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import make_interp_spline

from shared.machine import Machine
from twin_server.interpolation import check_limits, interpolate
from twin_server.toolpath import DualNurbsPath, Nurbs, OrientationForm

KINDS = ("tilted", "start-vertical", "near", "through")


def random_path(seed: int, kind: str, n: int = 10) -> DualNurbsPath:
    """Random-walk tip (~10 mm steps), tool tilting up to 0.6 rad; ``kind`` as in the bench."""
    rng = np.random.default_rng(seed)
    tips = np.cumsum(rng.normal(scale=0.01, size=(n, 3)), axis=0)
    tilt = rng.uniform(0.05, 0.6, n) * rng.choice([-1.0, 1.0], n)
    azimuth = np.cumsum(rng.normal(scale=0.5, size=n))
    if kind == "start-vertical":
        tilt[0] = 0.0
    elif kind == "through":
        azimuth[:] = azimuth[0]
        tilt = np.linspace(-1.0, 1.0, n) * rng.uniform(0.1, 0.5) + rng.normal(scale=0.05, size=n)
    oris = np.stack(
        [np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)], axis=1
    )
    if kind == "near":
        k = n // 2
        oris[:, :2] -= oris[k, :2] - rng.uniform(5e-4, 5e-3) * np.array([1.0, 0.0])
        oris /= np.linalg.norm(oris, axis=1)[:, None]
    feed = float(rng.uniform(0.01, 0.25))
    x = np.linspace(0.0, 1.0, n)
    bt = make_interp_spline(x, tips, k=3)
    bo = make_interp_spline(x, oris, k=3)
    return DualNurbsPath(Nurbs(3, bt.t, bt.c), Nurbs(3, bo.t, bo.c), OrientationForm.VECTOR, feed)


@pytest.mark.parametrize("seed", range(8))
def test_random_paths_meet_every_limit(seed: int, paper_machine: Machine) -> None:
    kind = KINDS[seed % len(KINDS)]
    it = interpolate(random_path(seed, kind), paper_machine)
    rep = check_limits(it, paper_machine)
    assert rep.passed, (kind, rep.violations)
    assert it.orientation_deviation_rad.max() <= it.options.orientation_tolerance_rad
    # C never turns by more than a small step per cycle (no half-turn flips).
    assert np.abs(np.diff(it.axes[:, 4])).max() < 0.05
