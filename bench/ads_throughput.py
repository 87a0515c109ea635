"""ADS server throughput: small-read round trips per second and block-read MB/s, side by side
with pyads' bundled test server.

Starts ``python -m rt_controller.ads.server --create-image`` and ``python -m pyads.testserver
--handler basic`` as separate processes on free loopback ports, connects one pyads client to
each (different NetIds: pyads allows one route per NetId) and measures, interleaved so both see
the same machine load:

* small reads: ``Read`` of one UDINT at (0x4040, offset), one round trip each;
* ReadState round trips;
* block reads: ``--records`` command records (144 B each, default 500 = 72 kB) per ``Read``;
* sum reads (this server only): ``read_list_by_name`` of 100 UDINT/ULINT members.

Prints a table (median of ``--repeats`` runs of ``--seconds`` each) and ends with one JSON line
with ``roundtrips_per_s``, ``testserver_roundtrips_per_s``, ``block_read_mb_per_s``, ...

    python bench/ads_throughput.py [--seconds 2] [--repeats 3] [--records 500]
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pyads

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from shared.ads_contract import COMMAND_DTYPE, INDEXGROUP_DATA, symbol  # noqa: E402

OUR_NET_ID = "127.0.0.1.1.1"
TESTSERVER_NET_ID = "10.99.0.1.1.1"
HEARTBEAT = symbol("GVL_Twin.nHeartbeat").offset
COMMANDS = symbol("GVL_Twin.aCommands").offset


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def start(cmd: list[str], ready: str, stream: str, port: int) -> subprocess.Popen[str]:
    """Start a server process; wait for ``ready`` on its stdout/stderr and for ``port``."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        cmd,
        cwd=ROOT,
        env=env,
        text=True,
        stdout=subprocess.PIPE if stream == "stdout" else subprocess.DEVNULL,
        stderr=subprocess.PIPE if stream == "stderr" else subprocess.DEVNULL,
    )
    pipe = proc.stdout if stream == "stdout" else proc.stderr
    assert pipe is not None
    seen = threading.Event()

    def drain() -> None:
        for line in pipe:
            if ready in line:
                seen.set()
        seen.set()

    threading.Thread(target=drain, daemon=True).start()
    deadline = time.monotonic() + 20
    if seen.wait(20) and proc.poll() is None:
        # pyads' test server prints its line before its thread listens: wait for the port.
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                return proc
            except OSError:
                time.sleep(0.05)
    proc.kill()
    raise RuntimeError(f"{cmd} did not start")


def stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def rate(fn: Callable[[], object], seconds: float) -> float:
    """Calls per second of ``fn`` over about ``seconds`` (after a short warm-up)."""
    for _ in range(50):
        fn()
    n = 0
    start = time.perf_counter()
    deadline = start + seconds
    while True:
        for _ in range(20):
            fn()
        n += 20
        now = time.perf_counter()
        if now >= deadline:
            return n / (now - start)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--records", type=int, default=500, help="command records per block read")
    args = parser.parse_args()

    ours_port, ts_port = free_port(), free_port()
    ours = start(
        [
            sys.executable,
            "-m",
            "rt_controller.ads.server",
            "--create-image",
            "--port",
            str(ours_port),
            "--net-id",
            OUR_NET_ID,
        ],
        "ads server listening on",
        "stderr",
        ours_port,
    )
    testserver = start(
        [sys.executable, "-m", "pyads.testserver", "--handler", "basic", "-p", str(ts_port)],
        "Running testserver",
        "stdout",
        ts_port,
    )
    plc = pyads.Connection(OUR_NET_ID, pyads.PORT_TC3PLC1, f"127.0.0.1:{ours_port}")
    ref = pyads.Connection(TESTSERVER_NET_ID, pyads.PORT_TC3PLC1, f"127.0.0.1:{ts_port}")
    block = ctypes.c_ubyte * (args.records * COMMAND_DTYPE.itemsize)
    block_mb = ctypes.sizeof(block) / 1e6
    names = [f"GVL_Twin.aCommands[{i}].nFlags" for i in range(50)] + [
        f"GVL_Twin.aCommands[{i}].nCycle" for i in range(50)
    ]
    results: dict[str, list[float]] = {
        k: []
        for k in (
            "read",
            "ts_read",
            "state",
            "ts_state",
            "block",
            "ts_block",
            "sum",
        )
    }
    try:
        plc.open()
        ref.open()
        for _ in range(args.repeats):
            s = args.seconds
            results["read"].append(
                rate(lambda: plc.read(INDEXGROUP_DATA, HEARTBEAT, pyads.PLCTYPE_UDINT), s)
            )
            results["ts_read"].append(
                rate(lambda: ref.read(INDEXGROUP_DATA, HEARTBEAT, pyads.PLCTYPE_UDINT), s)
            )
            results["state"].append(rate(plc.read_state, s))
            results["ts_state"].append(rate(ref.read_state, s))
            results["block"].append(
                block_mb
                * rate(
                    lambda: plc.read(INDEXGROUP_DATA, COMMANDS, block, return_ctypes=True),
                    s,
                )
            )
            results["ts_block"].append(
                block_mb
                * rate(
                    lambda: ref.read(INDEXGROUP_DATA, COMMANDS, block, return_ctypes=True),
                    s,
                )
            )
            results["sum"].append(rate(lambda: plc.read_list_by_name(names), s))
    finally:
        plc.close()
        ref.close()
        stop(ours)
        stop(testserver)

    med = {k: statistics.median(v) for k, v in results.items()}
    version = getattr(pyads, "__version__", "")
    print(
        f"ADS throughput over loopback, pyads {version} client, "
        f"median of {args.repeats} x {args.seconds:g} s"
    )
    print(f"{'measurement':<44} {'contour-twin':>14} {'pyads testserver':>17}")
    print(f"{'small Read (UDINT), round trips/s':<44} {med['read']:>14.0f} {med['ts_read']:>17.0f}")
    print(f"{'ReadState, round trips/s':<44} {med['state']:>14.0f} {med['ts_state']:>17.0f}")
    label = f"block Read ({args.records} x 144 B = {block_mb * 1e3:.0f} kB), MB/s"
    print(f"{label:<44} {med['block']:>14.1f} {med['ts_block']:>17.1f}")
    per_s = (med["block"] / block_mb, med["ts_block"] / block_mb)
    print(f"{'  same, reads/s':<44} {per_s[0]:>14.0f} {per_s[1]:>17.0f}")
    print(f"{'sum read of 100 members, calls/s':<44} {med['sum']:>14.0f} {'-':>17}")
    print(
        json.dumps(
            {
                "roundtrips_per_s": round(med["read"], 1),
                "testserver_roundtrips_per_s": round(med["ts_read"], 1),
                "block_read_mb_per_s": round(med["block"], 2),
                "testserver_block_read_mb_per_s": round(med["ts_block"], 2),
                "read_state_per_s": round(med["state"], 1),
                "testserver_read_state_per_s": round(med["ts_state"], 1),
                "sum_read_100_per_s": round(med["sum"], 1),
                "block_records": args.records,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
