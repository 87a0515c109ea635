"""Interpolator benchmark: compute throughput and machining time against a time-optimal bound.

For each standard toolpath (``s-curve``, ``cone-frustum``, ``circle``, all at 50 mm/s) on
``machines/well_damped_ac_head.toml`` it interpolates the path (jerk limits on), checks every
limit, and computes a time-optimal lower bound for the same path under the same velocity and
acceleration limits with TOPP-RA (toppra): programmed feed and chord-error speed bound on the
path speed, per-axis velocity and acceleration of X, Y, Z, A, C, and the norm of the tool-tip
acceleration (a 32-sided polygon around the disc, so still a relaxation; until issue 15's third
part each Cartesian component, which let the tip use up to sqrt(2) of its limit in the plane of
the curve). No jerk limit, no planning margin: the bound is below any feasible schedule.
Throughput is measured on a 100 s helix with a swaying tool (the target: >= 2,000,000 cycles of
compute per CPU second, i.e. <= 25 ms for 100 s).
``--random N`` adds N seeded random dual-NURBS paths near the rotary singularity (ratio median,
p90 and max; a path without a schedule is printed with the error that says why).

    .venv/bin/python bench/interpolation.py [--repeats 5] [--random 100]

Prints a table; the last line is JSON with ``cycles_per_s`` (the 100 s path, median wall time),
``cycles_per_cpu_s`` (the same per second of process CPU time, less sensitive to other load on a
shared machine) and ``time_ratio`` (path name -> interpolated time / lower bound).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import toppra  # type: ignore[import-untyped]
import toppra.algorithm  # type: ignore[import-untyped]
import toppra.constraint  # type: ignore[import-untyped]
from scipy.interpolate import make_interp_spline

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from shared.machine import Machine  # noqa: E402
from shared.machine_file import load_machine  # noqa: E402
from twin_server.interpolation import (  # noqa: E402
    Interpolation,
    InterpolationOptions,
    check_limits,
    interpolate,
)
from twin_server.interpolation.interpolator import path_grid  # noqa: E402
from twin_server.toolpath import (  # noqa: E402
    DualNurbsPath,
    Nurbs,
    OrientationForm,
    load_toolpath,
    standard_toolpath_names,
)
from twin_server.toolpath.designs import RANDOM_KINDS, random_path  # noqa: E402

MACHINE = ROOT / "machines" / "well_damped_ac_head.toml"
BOUND_STEP_M = 2.5e-4  # arc-length spacing of the waypoints handed to TOPP-RA
BOUND_GRIDPOINTS = 4000
TIP_NORM_DIRECTIONS = 32
"""Facets of the polygon that stands for the disc |tip acceleration| <= a_max in the bound: an
outer polygon (a relaxation by at most 1 / cos(pi / 32) - 1 = 0.48 %), so the bound stays below
any schedule that holds the norm."""


class TipAccelerationNormConstraint(toppra.constraint.LinearConstraint):
    """``|P' s_dd + P'' s_d²| <= a_max`` for the tip joints of the bound's path (a polygon).

    The tip acceleration lies in the plane of the tangent T and the normal N of the spline at
    each grid point, so the disc is cut by the lines ``(cos t T + sin t N) . a <= a_max``.
    """

    def __init__(self, tip_joints: slice, a_max: float) -> None:
        super().__init__()
        self.tip_joints = tip_joints
        self.a_max = a_max

    def compute_constraint_params(self, path, gridpoints):  # type: ignore[no-untyped-def]
        ps = np.asarray(path(gridpoints, 1))[:, self.tip_joints]
        pss = np.asarray(path(gridpoints, 2))[:, self.tip_joints]
        t = ps / np.linalg.norm(ps, axis=1)[:, None]
        normal = pss - np.einsum("ij,ij->i", pss, t)[:, None] * t
        nn = np.linalg.norm(normal, axis=1)
        # A straight stretch has no normal: any unit vector across the tangent will do.
        other = np.where(np.abs(t[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        fallback = other - np.einsum("ij,ij->i", other, t)[:, None] * t
        normal = np.where(nn[:, None] > 1e-9, normal, fallback)
        normal /= np.linalg.norm(normal, axis=1)[:, None]
        theta = 2.0 * np.pi * np.arange(TIP_NORM_DIRECTIONS) / TIP_NORM_DIRECTIONS
        f = (
            np.cos(theta)[None, :, None] * t[:, None, :]
            + np.sin(theta)[None, :, None] * (normal[:, None, :])
        )
        g = np.full((gridpoints.size, TIP_NORM_DIRECTIONS), self.a_max)
        return ps, pss, np.zeros_like(ps), f, g, None, None


def helix_path(duration_s: float = 100.0, feed_m_per_s: float = 0.05) -> DualNurbsPath:
    """A helix (r = 20 mm, 2 mm pitch) whose tool sways in tilt and azimuth, ~duration long."""
    radius = 0.02
    turns = int(np.ceil(duration_s * feed_m_per_s / (2 * np.pi * radius)))
    a = np.linspace(0.0, 2 * np.pi * turns, 16 * turns + 1)
    tips = np.stack([radius * np.cos(a), radius * np.sin(a), 0.002 * a / (2 * np.pi)], axis=1)
    tilt = 0.3 + 0.1 * np.sin(a / 3)
    azimuth = 0.3 * np.sin(a / 5) + 1.5 * np.sin(a / 40)
    oris = np.stack(
        [np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)], axis=1
    )
    x = np.linspace(0.0, 1.0, a.size)
    bt = make_interp_spline(x, tips, k=3)
    bo = make_interp_spline(x, oris, k=3)
    return DualNurbsPath(
        Nurbs(3, bt.t, bt.c), Nurbs(3, bo.t, bo.c), OrientationForm.VECTOR, feed_m_per_s
    )


def time_optimal_bound_s(
    path: DualNurbsPath, machine: Machine, opts: InterpolationOptions
) -> float:
    """TOPP-RA minimum time of ``path`` under velocity/acceleration limits only, s."""
    # The axes as the interpolator commands them (C planned near the singularity).
    table, evaluator, grid = path_grid(path, machine, opts)
    n = int(np.ceil(table.length_m / BOUND_STEP_M))
    s = np.linspace(0.0, table.length_m, n + 1)
    tip, ori = evaluator.pose(table.u_of_s(s))
    q = grid.rotary.axes(s, tip, ori)
    # Joints: X, Y, Z, A, C, then s itself (its velocity is the path speed) and the tip x, y, z.
    way = np.column_stack([q, s, tip])
    spline = toppra.SplineInterpolator(s, way)
    lin = [0, 1, 2]
    tip_acc = opts.tip_acceleration_max_m_per_s2 or float(
        machine.limit_array("acceleration_max")[lin].min()
    )
    feed = path.feed_m_per_s * opts.feed_override
    big = 1e3
    vmax = np.concatenate([machine.limit_array("velocity_max"), [feed], [big] * 3])
    # The tip's own joints get no box: its acceleration norm is the polygon constraint below.
    amax = np.concatenate([machine.limit_array("acceleration_max"), [tip_acc], [big] * 3])
    # Chord error: v <= 2/dt sqrt(2 rho delta - delta^2) on the path speed (joint 5).
    dt = machine.cycle_time_s
    delta = opts.chord_error_max_m
    grid_s = np.linspace(0.0, table.length_m, BOUND_GRIDPOINTS + 1)
    curvature = np.linalg.norm(spline(grid_s, 2)[:, 6:9], axis=1)
    with np.errstate(divide="ignore"):
        rho = 1.0 / curvature
    chord_v = np.where(
        rho > delta, 2.0 / dt * np.sqrt(np.maximum(2 * rho * delta - delta**2, 0)), big
    )

    def vlim(s_query: float) -> np.ndarray:
        lim = vmax.copy()
        lim[5] = min(feed, float(np.interp(s_query, grid_s, chord_v)))
        return np.column_stack([-lim, lim])

    constraints = [
        toppra.constraint.JointVelocityConstraintVarying(vlim),
        toppra.constraint.JointAccelerationConstraint(np.column_stack([-amax, amax])),
        TipAccelerationNormConstraint(slice(6, 9), tip_acc),
    ]
    algo = toppra.algorithm.TOPPRA(constraints, spline, gridpoints=grid_s)
    result = algo.compute_parameterization(0.0, 0.0)
    sd = np.asarray(result[1])
    if sd is None or not np.all(np.isfinite(sd)):
        raise RuntimeError("TOPP-RA found no feasible parameterisation")
    return float(np.sum(2.0 * np.diff(grid_s) / (sd[:-1] + sd[1:])))


def random_ratios(machine: Machine, count: int) -> tuple[list[float], int, int, float]:
    """Time ratios of ``count`` seeded random paths, failures, limit failures, deviation max."""
    opts = InterpolationOptions()
    ratios: list[float] = []
    failed = limit_failed = 0
    deviation = 0.0
    for seed in range(count):
        kind = RANDOM_KINDS[seed % len(RANDOM_KINDS)]
        path = random_path(seed, kind)
        try:
            res = interpolate(path, machine, opts)
        except Exception as exc:  # reported and counted, not raised
            print(f"  random {seed} ({kind}): {type(exc).__name__}: {exc}")
            failed += 1
            continue
        if not check_limits(res, machine).passed:
            limit_failed += 1
        deviation = max(deviation, float(res.orientation_deviation_rad.max()))
        bound = time_optimal_bound_s(path, machine, opts)
        ratios.append(res.duration_s / bound)
    return ratios, failed, limit_failed, deviation


def timed(
    path: DualNurbsPath, machine: Machine, repeats: int
) -> tuple[float, float, Interpolation]:
    """Median wall time and median process CPU time of ``interpolate`` (after one warm-up)."""
    result = interpolate(path, machine)
    wall = []
    cpu = []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        result = interpolate(path, machine)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu), result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per path (median)")
    parser.add_argument(
        "--random", type=int, default=100, help="seeded random dual-NURBS paths (0: none)"
    )
    args = parser.parse_args(argv)
    toppra.setup_logging("WARNING")
    machine = load_machine(MACHINE)
    opts = InterpolationOptions()
    rows = []
    ratios: dict[str, float] = {}
    cases = [(name, load_toolpath(name).path) for name in standard_toolpath_names()]
    cases.append(("helix-100s", helix_path()))
    long_rate = long_cpu_rate = float("nan")
    for name, path in cases:
        wall, cpu, res = timed(path, machine, args.repeats)
        rep = check_limits(res, machine)
        summ = res.summary()
        bound = time_optimal_bound_s(path, machine, opts)
        ratio = summ.duration_s / bound
        rate = summ.cycles / wall
        if name == "helix-100s":
            long_rate = rate
            long_cpu_rate = summ.cycles / cpu
        else:
            ratios[name] = round(ratio, 4)
        usage = max(
            float(np.max(rep.velocity_usage)),
            float(np.max(rep.acceleration_usage)),
            float(np.max(rep.jerk_usage)),
        )
        rows.append(
            {
                "path": name,
                "length_mm": round(summ.path_length_m * 1e3, 2),
                "cycles": summ.cycles,
                "time_s": round(summ.duration_s, 3),
                "bound_s": round(bound, 3),
                "ratio": round(ratio, 4),
                "compute_ms": round(wall * 1e3, 2),
                "cpu_ms": round(cpu * 1e3, 2),
                "cycles_per_s": int(rate),
                "max_axis_usage_pct": round(usage * 100, 1),
                "tip_jerk_pct": round(rep.tip_jerk_usage * 100, 1),
                "chord_um": round(summ.chord_error_max_m * 1e6, 4),
                "feed_dev_pct": round(summ.max_feed_deviation * 100, 5),
                "limits": "pass" if rep.passed else "FAIL",
            }
        )
    keys = list(rows[0])
    widths = [max(len(k), *(len(str(r[k])) for r in rows)) for k in keys]
    print(f"machine {machine.name}, cycle {machine.cycle_time_s * 1e3:g} ms, jerk limits on")
    print("  ".join(k.rjust(w) for k, w in zip(keys, widths, strict=True)))
    for r in rows:
        print("  ".join(str(r[k]).rjust(w) for k, w in zip(keys, widths, strict=True)))
    print(
        f"throughput on the 100 s path: {long_rate:,.0f} cycles per s of wall time "
        f"({long_cpu_rate:,.0f} per s of process CPU time; target 2,000,000)"
    )
    print("ratio = interpolated time / TOPP-RA velocity+acceleration bound (target <= 1.10)")
    print(
        "random-path targets: ratio median <= 1.10, max <= 1.25; every path scheduled and "
        "within every limit"
    )
    report: dict[str, object] = {
        "cycles_per_s": round(long_rate),
        "cycles_per_cpu_s": round(long_cpu_rate),
        "time_ratio": ratios,
    }
    if args.random > 0:
        rr, failed, limit_failed, dev = random_ratios(machine, args.random)
        arr = np.asarray(rr)
        print(
            f"{args.random} random paths: {failed} without a schedule, {limit_failed} over a "
            f"limit; ratio median {np.median(arr):.4f}, p90 {np.quantile(arr, 0.9):.4f}, "
            f"max {arr.max():.4f}; orientation deviation max {dev * 1e3:.4f} mrad"
        )
        report.update(
            random_paths=args.random,
            random_failed=failed,
            random_limit_failed=limit_failed,
            random_time_ratio_median=round(float(np.median(arr)), 4),
            random_time_ratio_p90=round(float(np.quantile(arr, 0.9)), 4),
            random_time_ratio_max=round(float(arr.max()), 4),
            orientation_deviation_max_mrad=round(dev * 1e3, 4),
        )
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
