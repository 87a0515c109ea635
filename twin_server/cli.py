"""``contour-twin``: the user's command line (machine report, demo, interpolate; more per issue)."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from shared.axes import LINEAR_AXES, Axis
from shared.errors import ContourTwinError
from shared.machine import Machine
from shared.machine_file import load_machine, load_plant
from shared.resources import default_machine_file, default_plant_file, shipped_file
from shared.units import MRAD_PER_RAD, UM_PER_M

DEFAULT_MACHINE = default_machine_file()
DEFAULT_PLANT = default_plant_file()


def stability_rows(machine: Machine) -> list[dict[str, object]]:
    """Stability figures per axis, display units (Hz, dB, ms)."""
    rows: list[dict[str, object]] = []
    for axis, rep in machine.stability().items():
        rows.append(
            {
                "axis": axis.name,
                "stable": rep.stable,
                "damping_ratio": round(rep.damping_ratio, 4),
                "resonance_hz": round(rep.resonance_hz, 3),
                "bandwidth_3db_hz": round(rep.bandwidth_3db_hz, 3),
                "peak_gain_db": round(rep.peak_gain_db, 2),
                "velocity_lag_ms": round(rep.velocity_lag_s * 1e3, 3),
                "max_pole_abs": round(float(np.abs(rep.poles_discrete).max()), 6),
            }
        )
    return rows


def drive_rows(machine: Machine) -> list[dict[str, object]]:
    """Drive limits per axis in display units (A, m/s or rpm, mm or deg), with the following
    lag at the axis' velocity limit against the window."""
    rows: list[dict[str, object]] = []
    for axis, rep in machine.stability().items():
        drive = machine.drive(axis)
        linear = axis in LINEAR_AXES
        unit = 1e3 if linear else 180.0 / math.pi
        direct = machine.servo[axis].rg == 1.0 and linear
        speed = drive.motor_speed_max if direct else drive.motor_speed_max * 60.0 / (2 * math.pi)
        lag = machine.limits[axis].velocity_max * rep.velocity_lag_s * unit
        rows.append(
            {
                "axis": axis.name,
                "current_max_a": round(drive.current_max_a, 3),
                "motor_speed_max": f"{speed:g} {'m/s' if direct else 'rpm'}",
                "fe_window": f"{drive.following_error_window * unit:g} {'mm' if linear else 'deg'}",
                "lag_at_v_max": f"{lag:.3g} {'mm' if linear else 'deg'}",
            }
        )
    return rows


def print_table(rows: list[dict[str, object]]) -> None:
    """Print dict rows as an aligned text table."""
    if not rows:
        return
    keys = list(rows[0])
    widths = [max(len(k), *(len(str(r[k])) for r in rows)) for k in keys]
    print("  ".join(k.rjust(w) for k, w in zip(keys, widths, strict=True)))
    for r in rows:
        print("  ".join(str(r[k]).rjust(w) for k, w in zip(keys, widths, strict=True)))


def cmd_machine(args: argparse.Namespace) -> int:
    machine = load_machine(args.machine_file)
    rows = stability_rows(machine)
    if args.plant:
        spec = load_plant(args.plant, machine)
        for row, ax in zip(rows, spec.axes, strict=True):
            base = machine.servo[Axis[str(row["axis"])]]
            row["plant_jm_ratio"] = round(ax.servo.jm / base.jm, 4)
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"machine {machine.name}: {machine.description}")
    print(
        f"cycle {machine.cycle_time_s * 1e3:g} ms, "
        f"tool length {machine.kinematics.tool_length_m * 1e3:g} mm"
    )
    print_table(rows)
    if machine.drives:
        print("drives:")
        print_table(drive_rows(machine))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from twin_server.demo import run_demo

    run_demo(
        args.machine, args.plant, args.dir, wait=not args.no_wait, realtime=not args.no_realtime
    )
    return 0


def cmd_cases(args: argparse.Namespace) -> int:
    from twin_server.cases import critical_warnings, reductions, run_cases
    from twin_server.simulation import critical_gain
    from twin_server.toolpath import load_toolpath

    machine = load_machine(args.machine)
    plant = load_plant(args.plant, machine)
    toolpath = load_toolpath(args.toolpath)
    results = run_cases(machine, plant, toolpath, k_ce=tuple(args.k_ce))
    rows = [r.to_row() for r in results]
    warnings = critical_warnings(machine, tuple(args.k_ce))
    warnings += [f"case {r.case}: " + "; ".join(r.flags) for r in results if r.flags]
    if args.json:
        print(json.dumps(rows))
        for w in warnings:
            print(f"warning: {w}", file=sys.stderr)
        return 0
    k_crit = critical_gain(machine)
    print(
        f"cases on {toolpath.name}, machine {machine.name}, plant {plant.name} (rest to rest, "
        "every cycle evaluated); critical K_ce per axis "
        + ", ".join(f"{a} {k:.3g}" for a, k in zip("XYZAC", k_crit, strict=True))
    )
    tracking = ["case", "k_ce", "ttp_tracking_max_mm", "ttp_tracking_mean_mm"]
    tracking += ["tori_tracking_max_mrad", "tori_tracking_mean_mrad"]
    contour = ["case", "k_ce", "ttp_contour_max_um", "ttp_contour_mean_um"]
    contour += ["tori_contour_max_mrad", "tori_contour_mean_mrad", "mean_iterations", "flagged"]
    print("\ntool tracking error (Table 2):")
    print_table([{k: r[k] for k in tracking} for r in rows])
    print("\ntool contour error (Tables 3 and 4):")
    print_table([{k: r[k] for k in contour} for r in rows])
    print("\nreduction against case 1 (%):")
    print_table(reductions(results))
    for w in warnings:
        print(f"warning: {w}")
    return 0


def cmd_interpolate(args: argparse.Namespace) -> int:
    # Imported here: the interpolator and importers are not needed by the other subcommands.
    from twin_server.services.interpolation import interpolate_toolpath, interpolation_npz
    from twin_server.toolpath import GcodeOptions, VectorConvention, load_toolpath, summarize

    machine = load_machine(args.machine)
    options = GcodeOptions(
        kinematics=machine.kinematics, vector_convention=VectorConvention(args.vector_convention)
    )
    toolpath = load_toolpath(args.toolpath, args.format, options=options)
    result = interpolate_toolpath(toolpath, machine, feed_override=args.feed_override)
    summary = result.summary().to_dict()
    if args.out:
        args.out.write_bytes(interpolation_npz(result))
    if args.json:
        print(json.dumps({"toolpath": toolpath.name, "machine": machine.name, **summary}))
        return 0
    planned = summarize(toolpath)
    print(f"toolpath {toolpath.name} on machine {machine.name}")
    print(
        f"length {planned.length_m * 1e3:.3f} mm, programmed feed "
        f"{planned.feed_m_per_s * 1e3:g} mm/s ({planned.machining_time_s:.3f} s at that feed)"
    )
    if toolpath.fit is not None:
        fit = toolpath.fit
        print(
            f"fit: {fit.n_points} points -> {fit.n_control_points} control points, tip error "
            f"{fit.tip_error_max_m * UM_PER_M:.3f} um, orientation error "
            f"{fit.orientation_error_max_rad * MRAD_PER_RAD:.4f} mrad"
        )
    for key, value in summary.items():
        if not isinstance(value, dict):
            print(f"{key}: {value}")
    usage = ("velocity_usage_pct", "acceleration_usage_pct", "jerk_usage_pct")
    print_table([{"axis": a, **{k: summary[k][a] for k in usage}} for a in summary[usage[0]]])
    if args.out:
        print(f"arrays written to {args.out}")
    return 0


def _server_or_emulator(args: argparse.Namespace) -> Any:
    """A context manager giving the twin server to use: ``--url`` + ``--machine-id`` (a running
    server), or without ``--machine-id`` an emulator of its own (rt_controller + twin server)."""
    from contextlib import nullcontext

    from twin_server.identification.closed_loop import Server, emulator

    if args.machine_id is None:
        return emulator(args.machine, args.plant, args.dir, sys.stdout)
    token = args.token or os.environ.get("TWIN_API_TOKEN") or None
    return nullcontext(
        Server(base_url=args.url.rstrip("/"), machine_id=args.machine_id, token=token)
    )


def cmd_improve(args: argparse.Namespace) -> int:
    from twin_server.identification.closed_loop import run_improve, run_summary

    with _server_or_emulator(args) as server:
        session = run_improve(
            server, args.path, args.runs, mode=args.mode, k_ce=args.k_ce, learning=args.learning
        )
    runs = run_summary(session)
    if args.json:
        print(json.dumps(runs))
    return 0


def cmd_optimize_feed(args: argparse.Namespace) -> int:
    from twin_server.identification.closed_loop import run_optimize_feed

    identify_runs = args.identify_runs
    if identify_runs is None:
        identify_runs = 1 if args.machine_id is None else 0
    with _server_or_emulator(args) as server:
        result = run_optimize_feed(
            server, args.path, args.tolerance_um, identify_runs=identify_runs
        )
    if args.json:
        print(json.dumps(result))
    return 0 if result["met_measured"] else 1


# ---------------------------------------------------------------------------- argument types
def _number(
    kind: Callable[[str], float], test: Callable[[float], bool], need: str
) -> Callable[[str], Any]:
    """An argparse type: ``kind(text)`` that must pass ``test``; the message says ``need``."""

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number ({need})") from None
        if not (math.isfinite(value) and test(value)):
            raise argparse.ArgumentTypeError(f"{text!r}: need {need}")
        return value

    return parse


POSITIVE_INT = _number(int, lambda v: v > 0, "an integer > 0")
NON_NEGATIVE_INT = _number(int, lambda v: v >= 0, "an integer >= 0")
POSITIVE_FLOAT = _number(float, lambda v: v > 0, "a number > 0")
NON_NEGATIVE_FLOAT = _number(float, lambda v: v >= 0, "a number >= 0")
FEED_OVERRIDE = _number(float, lambda v: 0 < v <= 2, "a factor in (0, 2]")


def plant_file(text: str) -> Path:
    """An argparse type: a plant file, or the name of a shipped one (``mismatch``)."""
    try:
        return shipped_file("plants", text)
    except ContourTwinError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def machine_file(text: str) -> Path:
    """A machine file or the name of a shipped one; the message points to ``--machine-id`` for a
    server's machine id."""
    try:
        return shipped_file("machines", text)
    except ContourTwinError as exc:
        raise argparse.ArgumentTypeError(
            f"{exc} (a machine id on a twin server goes in --machine-id)"
        ) from None


def output_file(text: str) -> Path:
    """An argparse type: a file to write, in a directory that exists."""
    path = Path(text)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"directory {parent} does not exist")
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a directory")
    return path


def package_version() -> str:
    try:
        return version("contour-twin")
    except PackageNotFoundError:  # pragma: no cover - running from a checkout without install
        return "unknown"


class _Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows every option's default (unless it is None or a flag)."""


def _subparser(sub: Any, name: str, help_text: str) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = sub.add_parser(
        name, help=help_text, description=help_text, formatter_class=_Formatter, allow_abbrev=False
    )
    return p


def _machine_argument(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "--machine", type=machine_file, default=DEFAULT_MACHINE, metavar="FILE",
        help=f"machine file (TOML), or the name of a shipped one (machines/): {what}",
    )  # fmt: skip


def _closed_loop_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", metavar="PATH", help="s-curve, cone-frustum, circle or a toolpath file")
    p.add_argument(
        "--machine-id", metavar="ID", help="machine id on the server at --url (default: start an "
        "emulator of its own: rt_controller on --plant and a twin server, as the demo does)",
    )  # fmt: skip
    p.add_argument("--url", default="http://127.0.0.1:8000", help="twin server (with --machine-id)")
    p.add_argument("--token", help="API token (default: the TWIN_API_TOKEN variable)")
    _machine_argument(p, "the emulator's model")
    p.add_argument("--plant", type=plant_file, default=DEFAULT_PLANT, metavar="FILE",
                   help="plant file (TOML) or shipped name (plants/), emulator")  # fmt: skip
    p.add_argument("--dir", type=Path, help="emulator: keep database and logs here")
    p.add_argument("--json", action="store_true", help="last line: the result as JSON")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="contour-twin",
        description="contour-twin command line: machine files, the demo, offline cases, "
        "interpolation, and closed-loop runs against a twin server. "
        "Machine files are --machine FILE everywhere; a twin server's machine is --machine-id ID.",
        allow_abbrev=False,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = _subparser(sub, "machine", "validate a machine file and print its servo stability report")
    p.add_argument("machine_file", type=machine_file, metavar="MACHINE_FILE", help="machine file")
    p.add_argument("--plant", type=plant_file, metavar="FILE",
                   help="also load and check a plant file against it")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=cmd_machine)
    p = _subparser(
        sub, "demo", "the main job: rt_controller + twin server, S-shaped path run three times"
    )
    _machine_argument(p, "the twin's model")
    p.add_argument("--plant", type=plant_file, default=DEFAULT_PLANT, metavar="FILE",
                   help="plant file (TOML) of the simulated machine")  # fmt: skip
    p.add_argument("--dir", type=Path, help="keep the database and logs here (default: temp)")
    p.add_argument("--no-wait", action="store_true", help="stop both processes at the end")
    p.add_argument(
        "--no-realtime", action="store_true",
        help="run the rt_controller's loop without SCHED_FIFO priority and busy-wait (as root it "
        "otherwise takes SCHED_FIFO 80 and spins 200 us before each deadline on one core)",
    )  # fmt: skip
    p.set_defaults(func=cmd_demo)
    p = _subparser(
        sub, "cases", "the paper's experiment offline: cases 1-6 on a plant unlike the model"
    )
    p.add_argument(
        "toolpath", metavar="PATH_OR_NAME", help="s-curve, cone-frustum, circle or a file"
    )
    _machine_argument(p, "the twin's model")
    p.add_argument("--plant", type=plant_file, default=DEFAULT_PLANT, metavar="FILE",
                   help="plant file (TOML) the cases run on")  # fmt: skip
    p.add_argument(
        "--k-ce", type=NON_NEGATIVE_FLOAT, nargs="+", default=[0.1, 0.2, 0.25, 0.3],
        metavar="K", help="online feedback gains of cases 3 and up",
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the cases as one JSON list")
    p.set_defaults(func=cmd_cases)
    p = _subparser(sub, "interpolate", "interpolate a toolpath (standard name, .json or G-code)")
    p.add_argument(
        "toolpath", metavar="PATH_OR_NAME", help="s-curve, cone-frustum, circle or a file"
    )
    _machine_argument(p, "axis limits and kinematics")
    p.add_argument(
        "--format", default="auto", choices=("auto", "json", "g06.2", "g01"), help="source format"
    )
    p.add_argument(
        "--vector-convention",
        default="tip_to_pivot",
        choices=("tip_to_pivot", "pivot_to_tip"),
        help="sign of the program's tool vectors (tip_to_pivot: the paper's, A = 0 is (0, 0, -1))",
    )
    p.add_argument("--feed-override", type=FEED_OVERRIDE, default=1.0, metavar="F",
                   help="factor on the programmed feed, (0, 2]")  # fmt: skip
    p.add_argument("--out", type=output_file, metavar="FILE.npz",
                   help="write the per-cycle arrays (SI units) to this file")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    p.set_defaults(func=cmd_interpolate)
    p = _subparser(
        sub, "improve", "run a path, identify the servo model from the run, re-plan, run again"
    )
    _closed_loop_arguments(p)
    p.add_argument("--runs", type=POSITIVE_INT, default=3, metavar="K", help="number of runs")
    p.add_argument("--mode", default="mpcc", choices=("mpcc", "mpcc+feedback"),
                   help="compensation of the runs")  # fmt: skip
    p.add_argument("--k-ce", type=NON_NEGATIVE_FLOAT, metavar="K",
                   help="online feedback gain (mode mpcc+feedback)")  # fmt: skip
    p.add_argument(
        "--learning", action="store_true",
        help="also correct each run's commands by the filtered measured error of the last",
    )  # fmt: skip
    p.set_defaults(func=cmd_improve)
    p = _subparser(
        sub, "optimize-feed",
        "lower the feed where the twin predicts the TTP tolerance is exceeded, then run it",
    )  # fmt: skip
    _closed_loop_arguments(p)
    p.add_argument("--tolerance-um", type=POSITIVE_FLOAT, default=10.0, metavar="UM",
                   help="largest tool-tip contour error allowed, um")  # fmt: skip
    p.add_argument(
        "--identify-runs", type=NON_NEGATIVE_INT, metavar="K",
        help="improve runs (with identification) first; default 1 with the emulator, else 0",
    )  # fmt: skip
    p.set_defaults(func=cmd_optimize_feed)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point: exit 0 on success, 1 when a run missed its target, 2 on an error
    (one line on stderr, never a traceback), 130 on Ctrl-C."""
    import httpx

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except ContourTwinError as exc:
        return _fail(str(exc))
    except BrokenPipeError:
        # The reader went away (``| head``): stop quietly, as a Unix filter does.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except httpx.HTTPStatusError as exc:
        body = exc.response.text.strip()[:300]
        return _fail(
            f"twin server answered {exc.response.status_code} to {exc.request.url}: {body}"
        )
    except httpx.RequestError as exc:
        return _fail(
            f"cannot reach the twin server at {exc.request.url}: {exc or type(exc).__name__}"
        )
    except OSError as exc:
        name = f": {exc.filename}" if exc.filename else ""
        return _fail(f"{exc.strerror or exc}{name}")
    except KeyboardInterrupt:
        return 130


def _fail(message: str) -> int:
    print(f"contour-twin: error: {message}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
