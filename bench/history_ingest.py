"""Fleet-size sample ingest into partitioned PostgreSQL history: concurrent writers, range queries.

``--machines`` machines (200) each produce samples at ``--rate-hz`` (500 cycles/s) in blocks of
``--block-cycles`` (10: what the job runner reads per 20-ms poll at 500 Hz); ``--writers`` (32)
writers, processes or threads (``--mode``), each own a share of the machines and store them as
the server does: a HistoryWriter per writer, one group commit of all its machines' blocks per
``--flush-s`` (0.2 s, the history_flush_s default); threads sustain about twice what processes
do on this 2-core machine (the writers' work is mostly waiting on the server, and 32 processes
pay for their scheduling). Each machine runs jobs of ``--job-cycles``
(a new jobs row when one is full), so the table holds many jobs. By default the writers offer
as much as they can store (each flush carries ``--flush-s`` worth of its machines' cycles and
the next one is built as soon as it commits): the figure is what the storage sustains.
``--paced`` offers exactly machines x rate instead and reports how far the writers lag behind.
Meanwhile a separate process runs range queries of ``--query-cycles`` (1,000) at random places
of random stored jobs (the product's BlockStore.query) at ``--query-hz``.

PostgreSQL is a throwaway cluster (scripts/pg-throwaway) with its default durability (fsync
on), unless ``--postgres-url`` names a server. Prints a table per minute, then one JSON line.

    python bench/history_ingest.py [--duration-s 600] [--writers 32] [--mode thread|process]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import queue
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import sqlalchemy as sa

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from shared.ads_contract import SAMPLE_DTYPE  # noqa: E402
from shared.axes import Axis  # noqa: E402
from twin_server.db.engine import make_engine, upgrade  # noqa: E402
from twin_server.db.models import JobRow, MachineRow, ToolpathRow  # noqa: E402
from twin_server.history import HistoryMaintenance, HistoryWriter, sample_store  # noqa: E402

TEMPLATE_CYCLES = 4096
TARGET_CYCLES_PER_S = 100_000


@dataclass(frozen=True)
class Load:
    machines: int
    rate_hz: float
    block_cycles: int
    flush_s: float
    job_cycles: int
    paced: bool
    duration_s: float


def machine_template(seed: int) -> np.ndarray:
    """``TEMPLATE_CYCLES`` plausible samples of one machine: smooth axes, noisy currents."""
    rng = np.random.default_rng(seed)
    rec = np.zeros(TEMPLATE_CYCLES, dtype=SAMPLE_DTYPE)
    t = np.arange(TEMPLATE_CYCLES) * 0.002
    for axis in Axis:
        phase = rng.uniform(0, 2 * np.pi)
        rec["fAxisAct"][:, axis] = 0.05 * np.sin(2 * np.pi * 0.5 * t + phase)
        rec["fAxisAct"][:, axis] += rng.normal(scale=1e-7, size=TEMPLATE_CYCLES)
    rec["fAxisApplied"] = rec["fAxisAct"] + rng.normal(scale=1e-6, size=(TEMPLATE_CYCLES, 5))
    rec["fAxisVel"] = np.gradient(rec["fAxisAct"], 0.002, axis=0)
    rec["fMotorCurrent"] = rng.normal(scale=0.5, size=(TEMPLATE_CYCLES, 5))
    rec["fTtpError"] = np.abs(rng.normal(scale=2e-6, size=TEMPLATE_CYCLES))
    rec["fToriError"] = np.abs(rng.normal(scale=1e-5, size=TEMPLATE_CYCLES))
    rec["nIterations"] = rng.integers(1, 4, size=TEMPLATE_CYCLES)
    return rec


def new_job(engine: sa.Engine, machine_id: str) -> str:
    job_id = uuid.uuid4().hex
    with engine.begin() as conn:
        conn.execute(
            sa.insert(JobRow).values(
                id=job_id, machine_id=machine_id, toolpath_id="bench", mode="none",
                state="running", gaps=[], created_at=datetime.now(UTC),
            )
        )  # fmt: skip
    return job_id


def writer_main(index: int, url: str, load: Load, writers: int, out: Any, stop: Any) -> None:
    """One writer: its machines' blocks into one HistoryWriter, a group commit per flush."""
    if threading.current_thread() is threading.main_thread():  # a writer process
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    engine = make_engine(url)
    hw = HistoryWriter(sample_store(engine), max_pending_cycles=10**9)
    mine = [m for m in range(load.machines) if m % writers == index]
    templates = {m: machine_template(m) for m in mine}
    jobs = {m: new_job(engine, f"bm{m:03d}") for m in mine}
    cursor = dict.fromkeys(mine, 0)  # next cycle of the machine's current job
    produced = 0
    t0 = time.monotonic()
    per_flush = max(1, round(load.rate_hz * load.flush_s))
    second_start = time.monotonic()
    stats: dict[str, Any] = {"cycles": 0, "rows": 0, "flush_ms": [], "lag_cycles": 0}
    while not stop.is_set():
        now = time.monotonic()
        if load.paced:
            due = int((now - t0) * load.rate_hz) - produced
            if due <= 0:
                time.sleep(min(load.flush_s, (produced + per_flush) / load.rate_hz - (now - t0)))
                continue
            due = min(due, 10 * per_flush)
        else:
            due = per_flush
        rows = 0
        for m in mine:
            left = due
            while left > 0:
                first = cursor[m]
                if first >= load.job_cycles:
                    jobs[m] = new_job(engine, f"bm{m:03d}")
                    cursor[m] = first = 0
                k = min(load.block_cycles, left, load.job_cycles - first)
                start = first % (TEMPLATE_CYCLES - load.block_cycles)
                block = templates[m][start : start + k].copy()
                block["nCycle"] = np.arange(first, first + k)
                hw.add(jobs[m], first, block)
                cursor[m] = first + k
                left -= k
                rows += 1
        produced += due
        f0 = time.perf_counter()
        n = hw.flush()
        stats["flush_ms"].append((time.perf_counter() - f0) * 1e3)
        if n == 0 and hw.pending_cycles:
            out.put(("error", index, hw.last_error))
            time.sleep(0.5)
            continue
        stats["cycles"] += n
        stats["rows"] += rows
        if time.monotonic() - second_start >= 1.0:
            if load.paced:
                stats["lag_cycles"] = int((time.monotonic() - t0) * load.rate_hz) - produced
            m = random.choice(mine)
            out.put(("stats", index, time.time(), stats, (jobs[m], cursor[m])))
            stats = {"cycles": 0, "rows": 0, "flush_ms": [], "lag_cycles": 0}
            second_start = time.monotonic()
    hw.flush()
    out.put(("stats", index, time.time(), stats, None))
    cpu_s = time.process_time() if threading.current_thread() is threading.main_thread() else 0.0
    out.put(("done", index, hw.pending_cycles, hw.last_error, cpu_s))
    engine.dispose()


def querier_main(url: str, cycles: int, hz: float, jobs_in: Any, out: Any, stop: Any) -> None:
    """Range queries of ``cycles`` cycles at random places of random stored jobs."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    engine = make_engine(url)
    store = sample_store(engine)
    known: dict[str, int] = {}
    rng = random.Random(7)
    period = 1.0 / hz
    next_t = time.monotonic()
    while not stop.is_set():
        try:
            while True:
                job, n = jobs_in.get_nowait()
                known[job] = max(known.get(job, 0), n)
        except queue.Empty:
            pass
        eligible = [j for j, n in known.items() if n >= cycles]
        if eligible:
            job = rng.choice(eligible)
            lo = rng.randrange(0, known[job] - cycles + 1)
            t0 = time.perf_counter()
            rec = store.query(job, lo, lo + cycles)
            ms = (time.perf_counter() - t0) * 1e3
            ok = rec.shape[0] == cycles and int(rec["nCycle"][0]) == lo
            out.put(("query", time.time(), ms, ok))
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
    engine.dispose()


def server_cpu_s(pg_dir: str | None) -> float | None:
    """CPU seconds the PostgreSQL server has used (postmaster, its live children and the
    exited ones it reaped), or None without the data directory."""
    if pg_dir is None:
        return None
    tick = os.sysconf("SC_CLK_TCK")
    pid = int(Path(pg_dir, "data", "postmaster.pid").read_text().split()[0])

    def stat(p: int) -> list[str]:
        return Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()

    fields = stat(pid)
    total = sum(int(fields[i]) for i in (11, 12, 13, 14))  # utime stime cutime cstime
    for child in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
        try:
            f = stat(int(child))
        except FileNotFoundError:
            continue
        total += int(f[11]) + int(f[12])
    return total / tick


def explain_range_query(engine: sa.Engine, cycles: int) -> str:
    """EXPLAIN ANALYZE of the store's range query (its SQL) over ``cycles`` in the middle of
    the oldest full job."""
    with engine.connect() as conn:
        job, created = conn.execute(
            sa.text(
                "SELECT j.id, j.created_at FROM jobs j WHERE EXISTS (SELECT 1 FROM sample_blocks "
                "s WHERE s.job_id = j.id AND s.job_created_at = j.created_at AND s.first_cycle "
                "> :c) ORDER BY j.created_at LIMIT 1"
            ),
            {"c": 3 * cycles},
        ).one()
        lo = cycles + 123
        rows = conn.execute(
            sa.text(
                "EXPLAIN (ANALYZE, BUFFERS) SELECT first_cycle, n_cycles, data FROM sample_blocks "
                "WHERE job_id = :j AND job_created_at = :t AND first_cycle > :lo - 8192 "
                "AND first_cycle < :hi AND first_cycle + n_cycles > :lo ORDER BY first_cycle"
            ),
            {"j": job, "t": created, "lo": lo, "hi": lo + cycles},
        )
        return "\n".join(r[0] for r in rows)


def table_bytes(engine: sa.Engine) -> tuple[int, int]:
    """Total size of the sample partitions (heap, TOAST, indexes) and their count."""
    with engine.connect() as conn:
        row = conn.execute(
            sa.text(
                "SELECT coalesce(sum(pg_total_relation_size(relid)), 0), count(*) FILTER "
                "(WHERE isleaf) FROM pg_partition_tree('sample_blocks')"
            )
        ).one()
    return int(row[0]), int(row[1])


def prepare(url: str, machines: int) -> sa.Engine:
    upgrade(url)
    engine = make_engine(url)
    with engine.begin() as conn:
        conn.execute(
            sa.insert(ToolpathRow).values(
                id="bench", name="bench", format="json", document={}, summary={}
            )
        )
        conn.execute(
            sa.insert(MachineRow),
            [
                {"id": f"bm{m:03d}", "name": f"bm{m:03d}", "machine_file": "-",
                 "ams_net_id": "127.0.0.1.1.1", "host": "127.0.0.1", "tcp_port": 48898}
                for m in range(machines)
            ],
        )  # fmt: skip
    report = HistoryMaintenance(engine, None).run_once()
    print(f"partitions made at start: {', '.join(report.created) or 'none (existed)'}")
    return engine


def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    values = sorted(values)
    return values[min(len(values) - 1, int(q * len(values)))]


def run(url: str, args: argparse.Namespace, pg_dir: str | None) -> dict[str, Any]:
    load = Load(
        args.machines, args.rate_hz, args.block_cycles, args.flush_s, args.job_cycles,
        args.paced, args.duration_s,
    )  # fmt: skip
    engine = prepare(url, args.machines)
    ctx = mp.get_context("fork")
    if args.mode == "process":
        out: Any = ctx.Queue()
        stop: Any = ctx.Event()
    else:
        out = queue.Queue()
        stop = threading.Event()
    jobs_q: Any = ctx.Queue()
    q_stop: Any = ctx.Event()
    q_out: Any = ctx.Queue()
    querier = ctx.Process(
        target=querier_main, args=(url, args.query_cycles, args.query_hz, jobs_q, q_out, q_stop)
    )
    querier.start()
    workers: list[Any] = []
    for i in range(args.writers):
        target_args = (i, url, load, args.writers, out, stop)
        if args.mode == "process":
            w: Any = ctx.Process(target=writer_main, args=target_args)
        else:
            w = threading.Thread(target=writer_main, args=target_args, daemon=True)
        w.start()
        workers.append(w)

    t_start = time.time()
    server_cpu0 = server_cpu_s(pg_dir)
    self_cpu0 = time.process_time()
    client_cpu = 0.0
    minute: dict[str, Any] = {"cycles": 0, "rows": 0, "flush_ms": [], "query_ms": [], "lag": {}}
    totals: dict[str, Any] = {"cycles": 0, "rows": 0, "flush_ms": [], "query_ms": [], "bad": 0}
    per_minute: list[dict[str, Any]] = []
    errors: list[str] = []
    done = 0
    minute_start = t_start
    header = (
        f"{'until s':>7} {'cycles/s':>10} {'blocks/s':>9} {f'machines@{args.rate_hz:g}':>13}"
        f" {'flush p50/p99 ms':>17} {'query p50/p99 ms':>17} {'queries':>8} {'lag cyc':>8}"
        f" {'table MB':>9}"
    )
    print(header)

    def drain_queries() -> None:
        try:
            while True:
                _, _, ms, ok = q_out.get_nowait()
                minute["query_ms"].append(ms)
                totals["query_ms"].append(ms)
                totals["bad"] += 0 if ok else 1
        except queue.Empty:
            pass

    def close_minute(now: float) -> None:
        nonlocal minute_start, minute
        span = now - minute_start
        size, _ = table_bytes(engine)
        row = {
            "minute": len(per_minute) + 1,
            "cycles_per_s": minute["cycles"] / span,
            "rows_per_s": minute["rows"] / span,
            "flush_p50_ms": pct(minute["flush_ms"], 0.5),
            "flush_p99_ms": pct(minute["flush_ms"], 0.99),
            "query_p50_ms": pct(minute["query_ms"], 0.5),
            "query_p99_ms": pct(minute["query_ms"], 0.99),
            "queries": len(minute["query_ms"]),
            "lag_cycles": sum(minute["lag"].values()),
            "table_mb": size / 2**20,
        }
        per_minute.append(row)
        print(
            f"{now - t_start:>7.0f} {row['cycles_per_s']:>10,.0f} {row['rows_per_s']:>9,.0f}"
            f" {row['cycles_per_s'] / args.rate_hz:>13,.0f}"
            f" {row['flush_p50_ms']:>8.1f}/{row['flush_p99_ms']:<8.1f}"
            f" {row['query_p50_ms']:>8.2f}/{row['query_p99_ms']:<8.2f} {row['queries']:>8}"
            f" {row['lag_cycles']:>8} {row['table_mb']:>9,.0f}",
            flush=True,
        )
        minute = {"cycles": 0, "rows": 0, "flush_ms": [], "query_ms": [], "lag": {}}
        minute_start = now

    try:
        while done < args.writers:
            if not stop.is_set() and time.time() - t_start >= args.duration_s:
                stop.set()
                q_stop.set()
            try:
                msg = out.get(timeout=0.5)
            except queue.Empty:
                msg = None
            if msg is not None and msg[0] == "stats":
                _, index, _, stats, job = msg
                for acc in (minute, totals):
                    acc["cycles"] += stats["cycles"]
                    acc["rows"] += stats["rows"]
                    acc["flush_ms"].extend(stats["flush_ms"])
                minute["lag"][index] = stats["lag_cycles"]
                if job is not None:
                    jobs_q.put(job)
            elif msg is not None and msg[0] == "error":
                errors.append(f"writer {msg[1]}: {msg[2]}")
            elif msg is not None and msg[0] == "done":
                done += 1
                client_cpu += msg[4]
                if msg[2]:
                    errors.append(f"writer {msg[1]} kept {msg[2]} cycles: {msg[3]}")
            drain_queries()
            now = time.time()
            if now - minute_start >= args.report_s and not stop.is_set():
                close_minute(now)
        t_end = time.time()
        drain_queries()
        if now - minute_start > 1.0:
            close_minute(time.time())
    finally:
        stop.set()
        q_stop.set()
        for w in workers:
            w.join(timeout=30)
        querier.join(timeout=30)
        if querier.is_alive():
            querier.kill()
            querier.join()
    server_cpu1 = server_cpu_s(pg_dir)
    client_cpu += time.process_time() - self_cpu0  # the collector, and the threads' writers
    size, partitions = table_bytes(engine)
    plan = explain_range_query(engine, args.query_cycles)
    with engine.connect() as conn:
        stored = conn.execute(sa.text("SELECT coalesce(sum(n_cycles), 0) FROM sample_blocks"))
        stored_cycles = int(stored.scalar_one())
        jobs = int(conn.execute(sa.text("SELECT count(*) FROM jobs")).scalar_one())
    engine.dispose()
    elapsed = t_end - t_start
    return {
        "elapsed_s": elapsed,
        "totals": totals,
        "per_minute": per_minute,
        "errors": errors,
        "table_bytes": size,
        "partitions": partitions,
        "stored_cycles": stored_cycles,
        "jobs": jobs,
        "plan": plan,
        "client_cpu_s": client_cpu,
        "server_cpu_s": None if server_cpu0 is None else server_cpu1 - server_cpu0,  # type: ignore[operator]
    }


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=600.0)
    parser.add_argument("--writers", type=int, default=32)
    parser.add_argument("--mode", choices=("process", "thread"), default="thread")
    parser.add_argument("--machines", type=int, default=200)
    parser.add_argument("--rate-hz", type=float, default=500.0)
    parser.add_argument("--block-cycles", type=int, default=10)
    parser.add_argument("--flush-s", type=float, default=0.2)
    parser.add_argument("--job-cycles", type=int, default=30_000)
    parser.add_argument("--paced", action="store_true")
    parser.add_argument("--query-cycles", type=int, default=1000)
    parser.add_argument("--query-hz", type=float, default=20.0)
    parser.add_argument("--report-s", type=float, default=60.0, help="table row period")
    parser.add_argument("--postgres-url")
    args = parser.parse_args()
    if args.writers > args.machines:
        parser.error("--writers must not exceed --machines")

    pg_dir = None
    url = args.postgres_url
    if url is None:
        pg_dir = tempfile.mkdtemp(prefix="ct-pgingest-")
        env = {k: v for k, v in os.environ.items() if k != "PG_THROWAWAY_FAST"}
        script = str(ROOT / "scripts" / "pg-throwaway")
        out = subprocess.run(
            [script, "start", pg_dir, str(free_port())],
            capture_output=True, text=True, check=True, env=env,
        )  # fmt: skip
        url = out.stdout.strip().splitlines()[-1]
    try:
        admin = sa.create_engine(url, isolation_level="AUTOCOMMIT")
        db = f"ingest_{uuid.uuid4().hex[:8]}"
        with admin.connect() as conn:
            conn.execute(sa.text(f'CREATE DATABASE "{db}"'))
        admin.dispose()
        print(
            f"history ingest: {args.writers} writer {args.mode}s, {args.machines} machines at "
            f"{args.rate_hz:g} cycles/s, blocks of {args.block_cycles}, a group commit per "
            f"{args.flush_s:g} s of samples per writer, "
            f"{'paced' if args.paced else 'as fast as stored'}"
            f", {args.duration_s:g} s; range queries of {args.query_cycles} cycles at "
            f"{args.query_hz:g} Hz"
        )
        res = run(url.rsplit("/", 1)[0] + "/" + db, args, pg_dir)
    finally:
        if pg_dir:
            subprocess.run([str(ROOT / "scripts" / "pg-throwaway"), "stop", pg_dir], check=False)

    totals = res["totals"]
    elapsed = res["elapsed_s"]
    cps = totals["cycles"] / elapsed
    for e in res["errors"][:10]:
        print(f"error: {e}")
    print(
        f"stored {res['stored_cycles']:,} cycles of {res['jobs']} jobs in {res['partitions']} "
        f"partitions, {res['table_bytes'] / 2**30:.2f} GiB; {len(totals['query_ms'])} range "
        f"queries ({totals['bad']} wrong); target >= {TARGET_CYCLES_PER_S:,} cycles/s"
    )
    print("range query plan (EXPLAIN ANALYZE, BUFFERS):")
    print(res["plan"])
    minutes = [m["cycles_per_s"] for m in res["per_minute"]]
    figures = {
        "postgres_concurrent_cycles_per_s": round(cps),
        "min_minute_cycles_per_s": round(min(minutes)) if minutes else None,
        "writers": args.writers,
        "writer_mode": args.mode,
        "duration_s": round(elapsed, 1),
        "machines": args.machines,
        "rate_hz": args.rate_hz,
        "block_cycles": args.block_cycles,
        "paced": args.paced,
        "blocks_per_s": round(totals["rows"] / elapsed),
        "flush_p99_ms": round(pct(totals["flush_ms"], 0.99), 1),
        "range_query_p50_ms": round(pct(totals["query_ms"], 0.5), 2),
        "range_query_p99_ms": round(pct(totals["query_ms"], 0.99), 2),
        "range_queries": len(totals["query_ms"]),
        "range_queries_wrong": totals["bad"],
        "stored_cycles": res["stored_cycles"],
        "table_bytes": res["table_bytes"],
        "table_gib": round(res["table_bytes"] / 2**30, 2),
        "partitions": res["partitions"],
        "errors": len(res["errors"]),
        "writers_cpu_s": round(res["client_cpu_s"], 1),
        "server_cpu_s": None if res["server_cpu_s"] is None else round(res["server_cpu_s"], 1),
        "cpu_us_per_cycle": None
        if res["server_cpu_s"] is None or not totals["cycles"]
        else round((res["client_cpu_s"] + res["server_cpu_s"]) / totals["cycles"] * 1e6, 2),
        "load_avg_1m_end": round(os.getloadavg()[0], 2),
    }
    if statistics.fmean(minutes or [0]) and args.paced:
        figures["lag_cycles_end"] = res["per_minute"][-1]["lag_cycles"]
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
