"""Real-time behaviour of the 2 ms loop: lateness, overruns, lost cycles, CPU share.

Runs the real ``rt-controller`` processes (supervisor, loop process, ADS server process) twice
for ``--seconds`` each while a feeder process streams an endless path through the command ring
(RUNNING the whole time, feedback on, samples acknowledged):

1. **idle**: nothing else;
2. **load**: a CPU burner saturates every core but the loop's, and ADS clients (pyads, in their
   own processes) hammer the server with ``--requests-per-s`` reads of the status and of sample
   blocks. Without the ADS server (``--no-ads``, or its module missing) the clients hammer the
   shared image directly from other processes instead, and the report says so.

The loop process records every cycle's lateness (``RT_STATS_FILE``); the table gives p50, p99,
p99.9 and max, overruns (cycles started more than one period late), lost cycles (always 0:
late cycles are caught up) and the loop process' CPU share (``os.times`` in the process). The
last line is JSON with the load phase's figures (the idle phase nested under ``"idle"``).

    python bench/rt_loop.py [--seconds 60] [--spin-us 200] [--requests-per-s 500]

Targets (10 minutes, other core loaded): p99 < 100 µs, p99.9 < 1 ms, overruns < 5e-4 of
cycles, zero lost cycles. Figures depend on what else shares the host: print, not assert.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from array import array
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from rt_controller.image import ProcessImage  # noqa: E402
from rt_controller.settings import build_settings  # noqa: E402
from rt_controller.supervisor import Supervisor  # noqa: E402
from shared.ads_contract import (  # noqa: E402
    COMMAND_CAPACITY,
    COMMAND_DTYPE,
    CONTROL_DTYPE,
    INDEXGROUP_DATA,
    PARAMS_DTYPE,
    SAMPLE_DTYPE,
    ControlCommand,
    symbol,
)

MACHINE = ROOT / "machines" / "well_damped_ac_head.toml"
PLANT = ROOT / "plants" / "mismatch.toml"
TARGETS = {"lateness_p99_us": 100.0, "lateness_p999_us": 1000.0, "overrun_ratio": 5e-4}


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


# ============================================================================ child roles
def _u64(image: ProcessImage, name: str) -> int:
    return int(np.frombuffer(image.read(symbol(name).offset, 8), "<u8")[0])


def _put_u64(image: ProcessImage, name: str, value: int) -> None:
    image.write(symbol(name).offset, np.array([value], "<u8").tobytes())


def feeder(image_name: str) -> None:
    """An endless 20 mm circle at 50 mm/s with a swaying tool, fed 1 s ahead, until SIGTERM
    (no record carries CommandFlag.LAST)."""
    from shared.machine_file import load_machine

    machine = load_machine(MACHINE)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    image = ProcessImage.attach(image_name)
    dt = machine.cycle_time_s
    period = 2 * np.pi * 0.02 / 0.05  # one revolution, s
    n_rev = round(period / dt)
    theta = np.arange(n_rev) * 2 * np.pi / n_rev
    tips = np.stack([0.02 * np.cos(theta), 0.02 * np.sin(theta), np.zeros(n_rev)], axis=1)
    tilt = 0.3 + 0.1 * np.sin(theta)
    az = 0.5 * np.sin(2 * theta)
    oris = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)], axis=1)
    q = machine.kinematics.inverse_many(tips, oris)
    rev = np.zeros(n_rev, COMMAND_DTYPE)
    rev["fAxisCmd"] = q
    rev["fAxisPrecomp"] = q
    rev["fTipRef"] = tips
    rev["fOriRef"] = oris
    params = np.zeros(1, PARAMS_DTYPE)
    params["fKce"] = 0.25
    params["fDuMax"] = (2e-5,) * 5
    params["fWatchdog_s"] = 2.0
    params["bFeedback"] = True
    image.write(symbol("GVL_Twin.stParams").offset, params.tobytes())
    written = _u64(image, "GVL_Twin.nCmdWriteIndex")
    base = symbol("GVL_Twin.aCommands").offset
    size = COMMAND_DTYPE.itemsize
    job = 0
    beat = 0

    def top_up(target_fill: int) -> None:
        nonlocal written, job
        fill = written - _u64(image, "GVL_Twin.nCmdReadIndex")
        while fill < target_fill:
            rec = rev[job % n_rev].copy()
            rec["nCycle"] = job
            image.write(base + (written % COMMAND_CAPACITY) * size, rec.tobytes())
            written += 1
            job += 1
            fill += 1
        _put_u64(image, "GVL_Twin.nCmdWriteIndex", written)

    top_up(500)
    ctl = np.zeros(1, CONTROL_DTYPE)
    ctl["nCommand"] = int(ControlCommand.START)
    ctl["nSequence"] = int(
        np.frombuffer(image.read(symbol("GVL_Twin.stControl").offset, 8), CONTROL_DTYPE)[
            "nSequence"
        ][0]
        + 1
    )
    image.write(symbol("GVL_Twin.stControl").offset, ctl.tobytes())
    while not stop:
        beat += 1
        image.write(symbol("GVL_Twin.nHeartbeat").offset, np.array([beat], "<u4").tobytes())
        top_up(500)
        _put_u64(image, "GVL_Twin.nSampleReadIndex", _u64(image, "GVL_Twin.nSampleWriteIndex"))
        time.sleep(0.05)
    image.close()


def hammer_ads(host: str, port: int, net_id: str, rate: float) -> None:
    """ADS reads at ``rate`` per second: status, and 100-sample blocks of the sample ring."""
    import ctypes

    import pyads

    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    plc = pyads.Connection(net_id, pyads.PORT_TC3PLC1, f"{host}:{port}")
    plc.open()
    status = symbol("GVL_Twin.stStatus")
    samples = symbol("GVL_Twin.aSamples")
    st_type = ctypes.c_ubyte * status.size
    blk_type = ctypes.c_ubyte * (100 * SAMPLE_DTYPE.itemsize)
    period = 1.0 / rate
    nxt = time.monotonic()
    k = 0
    while not stop:
        if k % 2:
            plc.read(INDEXGROUP_DATA, status.offset, st_type, return_ctypes=True)
        else:
            plc.read(INDEXGROUP_DATA, samples.offset, blk_type, return_ctypes=True)
        k += 1
        nxt += period
        delay = nxt - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    plc.close()


def hammer_image(image_name: str, rate: float) -> None:
    """Without the server: the same reads straight from the shared image (seqlock included)."""
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    image = ProcessImage.attach(image_name)
    status = symbol("GVL_Twin.stStatus")
    samples = symbol("GVL_Twin.aSamples")
    period = 1.0 / rate
    nxt = time.monotonic()
    k = 0
    while not stop:
        if k % 2:
            image.read(status.offset, status.size)
        else:
            image.read(samples.offset, 100 * SAMPLE_DTYPE.itemsize)
        k += 1
        nxt += period
        delay = nxt - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    image.close()


def burner(cpu: int) -> None:
    os.sched_setaffinity(0, {cpu})
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    x = 0
    while True:
        x += 1


# ============================================================================ orchestration
def _spawn(*args: str) -> subprocess.Popen[bytes]:
    # Quiet helpers (AdsLib prints a line per closed connection).
    return subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve()), "--role", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def _end(procs: list[subprocess.Popen[bytes]]) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def run_phase(name: str, args: argparse.Namespace, use_ads: bool, load: bool) -> dict[str, Any]:
    tmp = Path(tempfile.mkdtemp(prefix="rt_loop_bench_"))
    stats = tmp / "stats.json"
    port = _free_port()
    settings = build_settings(
        machine_file=MACHINE,
        plant_file=PLANT,
        tcp_port=port,
        ams_net_id="127.0.0.1.1.1",
        spin_us=args.spin_us,
        stats_file=stats,
        stats_cycles=round(args.seconds / 0.002) + 10_000,
        log_level="WARNING",
    )
    sup = Supervisor(settings, ads_server=use_ads)
    helpers: list[subprocess.Popen[bytes]] = []
    try:
        sup.start()
        sup.wait_ready()
        assert sup.image is not None and sup.loop_proc is not None
        image_name = sup.image.name
        helpers.append(_spawn("feeder", image_name))
        if load:
            loop_cpu = settings.loop_cpu()
            others = sorted(
                os.sched_getaffinity(0) - ({loop_cpu} if loop_cpu is not None else set())
            )
            helpers += [_spawn("burner", str(c)) for c in others]
            per_client = args.requests_per_s / args.clients
            for _ in range(args.clients):
                if use_ads:
                    helpers.append(
                        _spawn(
                            "hammer-ads", "127.0.0.1", str(port), "127.0.0.1.1.1", str(per_client)
                        )
                    )
                else:
                    helpers.append(_spawn("hammer-image", image_name, str(per_client)))
        t_end = time.monotonic() + args.seconds
        while time.monotonic() < t_end:
            reason = sup.check()
            if reason:
                raise RuntimeError(f"{name}: {reason}")
            time.sleep(0.2)
    finally:
        _end(helpers)
        sup.stop()
    summary = json.loads(stats.read_text())
    late = np.asarray(array("q", Path(summary["lateness_file"]).read_bytes()), dtype=np.float64)
    late_us = late / 1e3
    return {
        "phase": name,
        "cycles": summary["cycles"],
        "lateness_p50_us": float(np.percentile(late_us, 50)),
        "lateness_p99_us": float(np.percentile(late_us, 99)),
        "lateness_p999_us": float(np.percentile(late_us, 99.9)),
        "lateness_max_us": float(late_us.max()),
        "overruns": int(summary["overruns"]),
        "overrun_ratio": summary["overruns"] / max(summary["cycles"], 1),
        "lost_cycles": int(summary["lost_cycles"]),
        "cpu_share": float(summary["cpu_share"]),
        "compute_mean_us": float(summary["compute_mean_us"]),
        "compute_max_us": float(summary["compute_max_us"]),
        "realtime": summary["realtime"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="per phase (600 for record)")
    parser.add_argument("--spin-us", type=float, default=200.0)
    parser.add_argument("--requests-per-s", type=float, default=500.0)
    parser.add_argument("--clients", type=int, default=2)
    parser.add_argument("--no-ads", action="store_true", help="hammer the image, not the server")
    parser.add_argument("--role", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role:
        role, *rest = args.role
        if role == "feeder":
            feeder(rest[0])
        elif role == "hammer-ads":
            hammer_ads(rest[0], int(rest[1]), rest[2], float(rest[3]))
        elif role == "hammer-image":
            hammer_image(rest[0], float(rest[1]))
        elif role == "burner":
            burner(int(rest[0]))
        return

    use_ads = not args.no_ads
    if use_ads:
        try:
            import pyads  # noqa: F401

            import rt_controller.ads.server  # noqa: F401
        except ImportError:
            use_ads = False
    mode = "ADS clients (pyads)" if use_ads else "shared image (no ADS server available)"
    results = [
        run_phase("idle", args, use_ads, load=False),
        run_phase("load", args, use_ads, load=True),
    ]
    print(
        f"rt loop benchmark: {args.seconds:g} s per phase, 2 ms cycle, spin {args.spin_us:g} µs, "
        f"Python {sys.version.split()[0]}, {os.cpu_count()} cores; load = other cores "
        f"saturated + {args.requests_per_s:g} req/s via {mode}"
    )
    print(f"loop process: {results[0]['realtime']}")
    cols = [
        ("phase", "phase", "{}"),
        ("cycles", "cycles", "{:d}"),
        ("p50 µs", "lateness_p50_us", "{:.1f}"),
        ("p99 µs", "lateness_p99_us", "{:.1f}"),
        ("p99.9 µs", "lateness_p999_us", "{:.1f}"),
        ("max µs", "lateness_max_us", "{:.0f}"),
        ("overruns", "overruns", "{:d}"),
        ("ratio", "overrun_ratio", "{:.1e}"),
        ("lost", "lost_cycles", "{:d}"),
        ("cpu %", "cpu_share", "{:.1%}"),
        ("cycle µs", "compute_mean_us", "{:.1f}"),
    ]
    print("".join(f"{h:>11}" for h, _, _ in cols))
    for r in results:
        print("".join(f"{fmt.format(r[k]):>11}" for _, k, fmt in cols))
    load = results[1]
    verdict = [
        f"p99 {'<' if load['lateness_p99_us'] < TARGETS['lateness_p99_us'] else '>='} 100 µs",
        f"p99.9 {'<' if load['lateness_p999_us'] < TARGETS['lateness_p999_us'] else '>='} 1 ms",
        f"overruns {'<' if load['overrun_ratio'] < TARGETS['overrun_ratio'] else '>='} 5e-4",
        f"lost {load['lost_cycles']}",
    ]
    print(f"load phase against the targets: {', '.join(verdict)} (targets apply to 600 s)")
    out = {k: load[k] for k in ("lateness_p50_us", "lateness_p99_us", "lateness_p999_us")}
    out.update(
        lateness_max_us=load["lateness_max_us"],
        overruns=load["overruns"],
        lost_cycles=load["lost_cycles"],
        cpu_share=round(load["cpu_share"], 4),
        cycles=load["cycles"],
        seconds=args.seconds,
        spin_us=args.spin_us,
        hammer="ads" if use_ads else "image",
        compute_mean_us=round(load["compute_mean_us"], 2),
        idle={
            k: (round(v, 4) if isinstance(v, float) else v)
            for k, v in results[0].items()
            if k not in ("phase", "realtime")
        },
    )
    for k in ("lateness_p50_us", "lateness_p99_us", "lateness_p999_us", "lateness_max_us"):
        out[k] = round(out[k], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
