"""The closed loop offline: plan, run on a plant, identify, re-plan (as ``improve`` does), with
executable commands.

For each standard path (s-curve, cone-frustum, circle) and plant (mismatch, mismatch_hard,
exact) on the well-damped machine, up to ``--runs`` runs of the loop: the default recipe
(constrained pre-compensation with friction compensation, rest to rest) with the current model,
run through the plant with the rt_controller's per-cycle code (drive limits, following-error
window, command limiter), contour error of every cycle (lead-in and lead-out included), then
identification from that run (the torque feed-forward a known input) gives the next model.
This is the code of ``POST /machines/{id}/improve`` without the ADS transport and the database
(``tests/twin_server/services/test_improve.py`` runs that with real processes).

Then the cost of the constraint: the last model's plan with the command jerk limits at 1x, 2x
and 5x the machine file's.

    python bench/closed_loop.py [--runs 3] [--paths s-curve,cone-frustum,circle]

Prints a table and, last, one JSON line: a list of objects with keys path, plant, run,
ttp_contour_max_um, ttp_contour_mean_um, tori_contour_max_mrad, tori_contour_mean_mrad,
command_limit_ratio_max (largest peak usage of any limit of any axis, planned and applied),
drive_faults, seconds (plan + run + identification, CPU-bound, wall clock), jerk_factor.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from shared.command_limits import CommandLimits, limit_usage  # noqa: E402
from shared.machine import Machine, PlantSpec  # noqa: E402
from shared.machine_file import load_machine, load_plant  # noqa: E402
from shared.units import MRAD_PER_RAD, UM_PER_M  # noqa: E402
from twin_server.identification.estimation import RunData, identify  # noqa: E402
from twin_server.planning import PlanRecipe, build_plan  # noqa: E402
from twin_server.simulation import evaluate, run_online  # noqa: E402
from twin_server.toolpath import load_toolpath  # noqa: E402

MACHINE = ROOT / "machines" / "well_damped_ac_head.toml"
PLANTS = ("mismatch", "mismatch_hard", "exact")
PATHS = ("s-curve", "cone-frustum", "circle")
JERK_FACTORS = (1.0, 2.0, 5.0)


def one_run(
    machine: Machine, model: Machine, plant: PlantSpec, path: str, limits: CommandLimits
) -> tuple[dict[str, Any], RunData]:
    """Plan with ``model``, run on ``plant``; figures and the run's data for identification."""
    t0 = time.perf_counter()
    plan = build_plan(load_toolpath(path), model, PlanRecipe(), limits=limits)
    tr = run_online(
        machine,
        plant.build(machine.cycle_time_s),
        plan.u_r,
        plan.pose,
        torque_offset=plan.torque_offset,
    )
    metrics, _ = evaluate(machine, plan.pose[:, :3], plan.pose[:, 3:], tr.position)
    applied = limit_usage(tr.applied, machine.cycle_time_s, machine.command_limits)
    planned = limit_usage(plan.u_r, machine.cycle_time_s, machine.command_limits)
    run = RunData(
        tr.applied, tr.position, tr.velocity, tr.current, torque_offset=plan.torque_offset
    )
    row = {
        "ttp_contour_max_um": round(metrics.ttp_contour_max_m * UM_PER_M, 4),
        "ttp_contour_mean_um": round(metrics.ttp_contour_mean_m * UM_PER_M, 4),
        "tori_contour_max_mrad": round(metrics.tori_contour_max_rad * MRAD_PER_RAD, 5),
        "tori_contour_mean_mrad": round(metrics.tori_contour_mean_rad * MRAD_PER_RAD, 5),
        "command_limit_ratio_max": round(max(applied.max_ratio, planned.max_ratio), 4),
        "drive_faults": int(tr.faulted),
        "cycles": plan.cycles,
        "seconds": time.perf_counter() - t0,
    }
    return row, run


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=3, help="runs of the loop per case (default 3)")
    ap.add_argument("--paths", default=",".join(PATHS), help="comma-separated standard paths")
    ap.add_argument("--plants", default=",".join(PLANTS), help="comma-separated plants/*.toml")
    args = ap.parse_args()
    machine = load_machine(MACHINE)
    rows: list[dict[str, Any]] = []
    header = (
        f"{'path':<13} {'plant':<14} {'run':>3} {'jerk':>4} {'TTP max µm':>10} {'mean µm':>8} "
        f"{'TORI max mrad':>13} {'mean mrad':>9} {'limit ratio':>11} {'faults':>6} {'s':>6}"
    )
    print(header)
    for path in args.paths.split(","):
        for plant_name in args.plants.split(","):
            plant = load_plant(ROOT / "plants" / f"{plant_name}.toml", machine)
            model = machine
            for run in range(1, args.runs + 1):
                row, data = one_run(machine, model, plant, path, machine.command_limits)
                t0 = time.perf_counter()
                if run < args.runs:
                    model = identify(machine, [data], previous=model).model
                row["seconds"] = round(row["seconds"] + time.perf_counter() - t0, 3)
                rows.append(
                    {"path": path, "plant": plant_name, "run": run, "jerk_factor": 1.0, **row}
                )
                print_row(rows[-1])
            for factor in JERK_FACTORS[1:]:
                limits = machine.command_limits.scaled(jerk=factor)
                row, _ = one_run(machine, model, plant, path, limits)
                row["seconds"] = round(row["seconds"], 3)
                # The ratio against the machine file's limits is > 1 by design here.
                entry = {"path": path, "plant": plant_name, "run": args.runs, "jerk_factor": factor}
                rows.append({**entry, **row})
                print_row(rows[-1])
    last = [r for r in rows if r["run"] == args.runs and r["jerk_factor"] == 1.0]
    worst = {
        k: max(r[k] for r in last if r["plant"] != "exact")
        for k in ("ttp_contour_max_um", "ttp_contour_mean_um", "tori_contour_max_mrad")
    }
    exact = [r["ttp_contour_max_um"] for r in last if r["plant"] == "exact"]
    print(
        f"\nlast runs, mismatched plants: worst TTP max {worst['ttp_contour_max_um']} µm "
        f"(target <= 10), mean {worst['ttp_contour_mean_um']} µm (<= 1), TORI max "
        f"{worst['tori_contour_max_mrad']} mrad (<= 0.2); exact plant TTP max "
        f"{max(exact) if exact else None} µm (<= 1); command limit ratio "
        f"{max(r['command_limit_ratio_max'] for r in last)} (<= 1); drive faults "
        f"{sum(r['drive_faults'] for r in last)}"
    )
    print(json.dumps(rows))
    return 0


def print_row(r: dict[str, Any]) -> None:
    print(
        f"{r['path']:<13} {r['plant']:<14} {r['run']:>3} {r['jerk_factor']:>4g} "
        f"{r['ttp_contour_max_um']:>10.3f} {r['ttp_contour_mean_um']:>8.3f} "
        f"{r['tori_contour_max_mrad']:>13.4f} {r['tori_contour_mean_mrad']:>9.4f} "
        f"{r['command_limit_ratio_max']:>11.4f} {r['drive_faults']:>6} {r['seconds']:>6.2f}",
        flush=True,
    )


if __name__ == "__main__":
    sys.exit(main())
