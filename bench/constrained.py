"""Constrained pre-compensation compute speed: the default recipe (PDAS solver, friction on).

Per path (S-curve, cone-frustum, circle interpolated on the well-damped machine, a seeded
random 60-s stream): cycles, CPU and wall seconds (median of repeats), real-time factor (motion
seconds per wall second), the first chunk's latency, the model's predicted TTP contour error,
peak limit usage and QPs left to piqp; peak RSS of the process.

    python bench/constrained.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from shared.axes import N_AXES  # noqa: E402
from shared.command_limits import limit_usage  # noqa: E402
from shared.machine import Machine  # noqa: E402
from shared.machine_file import load_machine  # noqa: E402
from twin_server.compensation.constrained import (  # noqa: E402
    compensate_constrained,
    compensate_constrained_chunks,
    lead_cycles,
)
from twin_server.interpolation import interpolate  # noqa: E402
from twin_server.simulation import evaluate  # noqa: E402
from twin_server.toolpath.loader import load_toolpath  # noqa: E402

MACHINE = ROOT / "machines" / "well_damped_ac_head.toml"


def random_stream(machine: Machine, seed: int, n: int) -> np.ndarray:
    """Smooth random axis stream (n, 5), rest to rest, 30-95 % of the limits (as the tests)."""
    rng = np.random.default_rng(seed)
    dt = machine.cycle_time_s
    t = np.arange(n) * dt
    window = np.sin(np.pi * np.arange(n) / (n - 1)) ** 4
    u = np.empty((n, N_AXES))
    for q in range(N_AXES):
        freqs = rng.uniform(0.2, 3.0, 4)
        phases = rng.uniform(0, 2 * np.pi, 4)
        amps = rng.normal(0, 1, 4) / freqs**2
        shape = window * (np.sin(2 * np.pi * freqs[:, None] * t + phases[:, None]).T @ amps)
        u[:, q] = shape - shape[0]
    usage = limit_usage(u, dt, machine.command_limits)
    ratio = np.maximum.reduce([usage.velocity, usage.acceleration, usage.jerk])
    u *= rng.uniform(0.3, 0.95, N_AXES) / ratio
    return u + np.array([0.0, 0.0, 0.0, 0.4, 0.0])


def padded(machine: Machine, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    before, after = lead_cycles(machine, machine.command_limits)
    up = np.vstack([np.repeat(u[:1], before, 0), u, np.repeat(u[-1:], after, 0)])
    tips, oris = machine.kinematics.forward_many(up)
    return up, np.hstack([tips, oris])


def measure(machine: Machine, u_m: np.ndarray, pose: np.ndarray, repeats: int) -> dict:
    limits = machine.command_limits
    cpu, wall = [], []
    res = None
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        res = compensate_constrained(machine, u_m, pose, limits, friction=True)
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    assert res is not None
    w0 = time.perf_counter()
    next(iter(compensate_constrained_chunks(machine, u_m, pose, limits, friction=True)))
    first = time.perf_counter() - w0
    metrics, _ = evaluate(machine, pose[:, :3], pose[:, 3:], res.predicted.position)
    motion_s = u_m.shape[0] * machine.cycle_time_s
    return {
        "cycles": u_m.shape[0],
        "cpu_s": statistics.median(cpu),
        "wall_s": statistics.median(wall),
        "rt": motion_s / statistics.median(wall),
        "first_s": first,
        "ttp_um": metrics.ttp_contour_max_m * 1e6,
        "usage": res.usage.max_ratio,
        "fallbacks": res.fallbacks,
        "status": res.status,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    machine = load_machine(MACHINE)
    paths = {
        name: padded(machine, interpolate(load_toolpath(name).path, machine).axes)
        for name in ("s-curve", "cone-frustum", "circle")
    }
    paths["random 60 s"] = padded(machine, random_stream(machine, 2026, 30_000))
    u, pose = paths["circle"]
    compensate_constrained(machine, u[:300], pose[:300], machine.command_limits)  # compile
    rows = {name: measure(machine, u, pose, args.repeats) for name, (u, pose) in paths.items()}
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"Constrained pre-compensation ({MACHINE.name}, default recipe, friction on)")
    head = f"{'path':<14}{'cycles':>8}{'CPU s':>9}{'wall s':>9}{'x RT':>8}{'1st chunk s':>13}"
    print(head + f"{'TTP µm':>9}{'usage':>10}{'piqp QPs':>10}  status")
    for name, r in rows.items():
        print(
            f"{name:<14}{r['cycles']:>8}{r['cpu_s']:>9.3f}{r['wall_s']:>9.3f}{r['rt']:>8.1f}"
            f"{r['first_s']:>13.3f}{r['ttp_um']:>9.3f}{r['usage']:>10.6f}{r['fallbacks']:>10}"
            f"  {r['status']}"
        )
    print(f"peak RSS {peak:.0f} MiB")
    print(
        json.dumps(
            {
                "constrained_realtime_factor": round(rows["s-curve"]["rt"], 1),
                "constrained_realtime_factor_60s": round(rows["random 60 s"]["rt"], 1),
                "constrained_first_chunk_s": round(rows["random 60 s"]["first_s"], 3),
                "constrained_peak_rss_mib": round(peak, 1),
                "constrained_cpu_s": {k: round(r["cpu_s"], 3) for k, r in rows.items()},
                "constrained_wall_s": {k: round(r["wall_s"], 3) for k, r in rows.items()},
                "constrained_piqp_fallbacks": {k: r["fallbacks"] for k, r in rows.items()},
            }
        )
    )


if __name__ == "__main__":
    main()
