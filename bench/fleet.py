"""Fleet figures with real processes: two twin-server replicas on one PostgreSQL, N controllers.

A throwaway PostgreSQL cluster (scripts/pg-throwaway, default durability), ``--controllers``
rt-controllers (default 8, started without real-time spin so that they share the cores, each on
its own loopback address), ``--replicas`` twin-server replicas with ``TWIN_FLEET=true`` and the
same machine list (the first applies the migrations, the others start once it is ready).

1. Every machine gets a plan of the S-shaped path (default recipe, posted to the replicas in
   turn: the work queue decides which replica computes each).
2. *idle*: ``--idle-s`` of the status polling below with no job running (the latency without
   job load, on this shared host). *steady*: ``--rounds`` times, a job on every machine at
   once (each posted to the replica after the one that owns the machine, so that every start
   is handed over through the database), while a client process polls every machine's status
   at 10 Hz through the replicas' REST in turn (asyncio, raw keep-alive HTTP, so that the
   client costs little CPU).
3. *failover*: a job on every machine again; once every controller has run ``--kill-at`` % of
   its job (read over ADS), the replica that owns the most machines is SIGKILLed.
   ``failover_s`` is the time from the kill until the survivors' ``GET /fleet`` shows every one
   of its machines owned by a live replica; ``jobs_failed_cleanly`` counts its jobs that ended
   ``failed`` with a report and every sample the controller wrote for them stored
   (``killed_jobs_clean`` also counts those the controller finished before its watchdog
   tripped, which end ``done``).

``samples_lost`` compares, for every job, the samples stored (distinct ``nCycle``) with what the
controller itself wrote for the run (its ``nSampleWriteIndex`` after the run minus the job's
``sample_base_index``) and, for jobs that ended done, with the planned cycles; plus the
controllers' own ``nSamplesLost`` (ring overruns). ``ingest_cycles_per_s`` is the stored cycles
of the steady rounds over the time from the first job's start to the last one's end (the jobs'
own database times): all machines together, idle gaps between rounds included.

Prints a table per phase and one JSON line last. Every process it starts is stopped (by PID).
``--single`` runs one replica without fleet mode (today's single server; no failover phase).

    python bench/fleet.py [--controllers 8] [--replicas 2] [--rounds 2] [--kill-at 30]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import multiprocessing as mp
import os
import queue
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import sqlalchemy as sa

ROOT = Path(__file__).resolve().parent.parent
SERVICES_TESTS = ROOT / "tests" / "twin_server" / "services"
sys.path[:0] = [str(ROOT), str(ROOT / "bench"), str(ROOT / "tests"), str(SERVICES_TESTS)]

from fault_stack import poll  # noqa: E402  (the suite's deadline loop, as bench/faults.py)
from status import RawHttpClient  # noqa: E402  (bench/status.py)

from shared.ads_contract import SYM_SAMPLE_WRITE_INDEX, TwinState  # noqa: E402
from twin_server.controller.link import ControllerLink, LinkAddress  # noqa: E402
from twin_server.demo import Child, free_port  # noqa: E402

MACHINE = ROOT / "machines" / "well_damped_ac_head.toml"
PLANT = ROOT / "plants" / "mismatch.toml"
S_CURVE = (ROOT / "twin_server" / "toolpath" / "standard" / "s-curve.json").read_bytes()
TERMINAL = ("done", "failed", "cancelled")
STATUS_RATE_HZ = 10.0
STATUS_P99_TARGET_MS = 20.0
FAILOVER_TARGET_S = 5.0
FIRST_HOST = 11
"""Controller i binds 127.0.0.(11 + i): its own address and AMS net id (pyads keeps one
connection per host)."""
READY_TIMEOUT_S = 120.0
JOB_TIMEOUT_S = 300.0


# ---------------------------------------------------------------------------- processes
@dataclass
class Controller:
    child: Child
    host: str
    port: int

    @property
    def net_id(self) -> str:
        return f"{self.host}.1.1"

    def link(self) -> ControllerLink:
        return ControllerLink(LinkAddress(self.net_id, self.host, self.port), 2000)


@dataclass
class Replica:
    name: str
    child: Child
    port: int
    alive: bool = True

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}/api/v1"


@dataclass
class Fleet:
    """The processes of one run; :meth:`close` stops every one still running (by PID)."""

    workdir: Path
    fleet_mode: bool
    pg_dir: Path | None = None
    database_url: str = ""
    controllers: list[Controller] = field(default_factory=list)
    replicas: list[Replica] = field(default_factory=list)
    clients: dict[str, httpx.Client] = field(default_factory=dict)

    def start_postgres(self) -> None:
        self.pg_dir = self.workdir / "pg"
        proc = subprocess.run(
            [str(ROOT / "scripts" / "pg-throwaway"), "start", str(self.pg_dir), str(free_port())],
            capture_output=True,
            text=True,
            check=False,
        )
        if proc.returncode != 0:
            raise RuntimeError(f"pg-throwaway: {proc.stderr.strip()[-300:]}")
        self.database_url = proc.stdout.strip().splitlines()[-1]

    def start_controllers(self, n: int) -> None:
        env = dict(os.environ, RT_SCHED_PRIORITY="0", RT_SPIN_US="0", RT_PIN_CPU="false")
        for i in range(n):
            host = f"127.0.0.{FIRST_HOST + i}"
            port = free_port(host)
            argv = [
                sys.executable, "-m", "rt_controller.main", "--machine", str(MACHINE),
                "--plant", str(PLANT), "--bind", host, "--port", str(port),
            ]  # fmt: skip
            child = Child(f"rt-{i + 1}", argv, env, self.workdir / f"rt-{i + 1}.log")
            self.controllers.append(Controller(child, host, port))
        for c in self.controllers:  # started together, waited for one by one
            c.child.wait_ready("rt-controller ready", READY_TIMEOUT_S)

    def machines(self) -> list[dict[str, Any]]:
        return [
            {
                "id": f"m{i + 1}",
                "machine_file": str(MACHINE),
                "ams_net_id": c.net_id,
                "host": c.host,
                "tcp_port": c.port,
            }
            for i, c in enumerate(self.controllers)
        ]

    def start_replica(self, name: str, migrate: bool) -> Replica:
        env = {k: v for k, v in os.environ.items() if not k.startswith("TWIN_")}
        env.update(
            TWIN_MACHINES=json.dumps(self.machines()),
            TWIN_DATABASE_URL=self.database_url,
            TWIN_ACCESS_LOG="false",
        )
        if self.fleet_mode:
            env.update(TWIN_FLEET="true", TWIN_REPLICA_ID=name)
        port = free_port()
        argv = [sys.executable, "-m", "twin_server.main", "--port", str(port)]
        argv += ["--migrate"] if migrate else []
        child = Child(name, argv, env, self.workdir / f"{name}.log")
        replica = Replica(name, child, port)
        self.replicas.append(replica)
        child.wait_ready("twin-server ready", READY_TIMEOUT_S)
        self.clients[name] = httpx.Client(base_url=replica.base, timeout=30)
        return replica

    def client(self, i: int = 0) -> httpx.Client:
        """A client of the i-th live replica (in turn)."""
        live = [r for r in self.replicas if r.alive]
        return self.clients[live[i % len(live)].name]

    def kill(self, replica: Replica) -> None:
        replica.alive = False
        replica.child.proc.kill()  # SIGKILL: a crash, no lease released
        replica.child.proc.wait()

    def close(self) -> None:
        for client in self.clients.values():
            client.close()
        for r in reversed(self.replicas):
            r.child.stop()  # SIGTERM to its PID, SIGKILL after 15 s
        for c in reversed(self.controllers):
            c.child.stop()
        if self.pg_dir is not None:
            subprocess.run([str(ROOT / "scripts" / "pg-throwaway"), "stop", str(self.pg_dir)])


# ---------------------------------------------------------------------------- status clients
PHASES = ("start", "idle", "steady", "between", "failover", "after")
SLOWEST_KEPT = 12


class StatusPolling:
    """Every machine's status at 10 Hz through the live replicas in turn, from a process of its
    own (an asyncio loop; the orchestration's work in this process must not delay the clock of
    the measurement); latencies (ms) and errors are kept per phase."""

    def __init__(self, fleet: Fleet, machine_ids: list[str]) -> None:
        ctx = mp.get_context("spawn")
        self._fleet = fleet
        self._phase = ctx.Value("i", 0)
        self._alive = ctx.Array("b", [1] * len(fleet.replicas))
        self._stop = ctx.Event()
        self._ready = ctx.Event()
        self._out: Any = ctx.Queue()
        ports = [r.port for r in fleet.replicas]
        self._proc = ctx.Process(
            target=_polling_process,
            args=(machine_ids, ports, self._phase, self._alive, self._stop, self._ready, self._out),
            daemon=True,
        )
        self.latencies: dict[str, list[float]] = {}
        self.slowest: dict[str, list[tuple[float, float, int]]] = {}
        """Per phase the slowest requests: (monotonic time of the request, ms, replica index)."""
        self.errors: dict[str, list[str]] = {}
        self._stopped = False

    def start(self) -> None:
        """Start the process; returns once every machine has had its first answer."""
        self._proc.start()
        if not self._ready.wait(READY_TIMEOUT_S):
            raise RuntimeError("the status polling process did not start")

    def set_phase(self, phase: str) -> None:
        self._phase.value = PHASES.index(phase)

    def replica_down(self, index: int) -> None:
        """Stop sending requests to replica ``index`` (before it is killed)."""
        self._alive[index] = 0

    def stop(self) -> None:
        """Stop the polling process (by its PID) and collect its figures."""
        if self._proc.pid is None or self._stopped:
            return
        self._stopped = True
        self._stop.set()
        with contextlib.suppress(queue.Empty):  # a crashed poller: no figures
            self.latencies, self.slowest, self.errors = self._out.get(timeout=30)
        self._proc.join(timeout=10)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()


def _polling_process(
    ids: list[str], ports: list[int], phase: Any, alive: Any, stop: Any, ready: Any, out: Any
) -> None:
    latencies: dict[str, list[float]] = {}
    timed: dict[str, list[tuple[float, float, int]]] = {}
    errors: dict[str, list[str]] = {}
    answered: set[str] = set()

    async def machine(index: int, machine_id: str) -> None:
        period = 1.0 / STATUS_RATE_HZ
        path = f"/api/v1/machines/{machine_id}/status"
        conns: dict[int, RawHttpClient] = {}
        # The machines' polls spread over the period, as independent dashboards would.
        next_t = time.monotonic() + period * index / len(ids)
        k = index
        try:
            while not stop.is_set():
                await asyncio.sleep(max(0.0, next_t - time.monotonic()))
                next_t += period
                live = [i for i in range(len(ports)) if alive[i]]
                target = live[k % len(live)]
                k += 1
                label = PHASES[phase.value]
                conn = conns.get(target)
                if conn is None:
                    conn = conns[target] = RawHttpClient("127.0.0.1", ports[target])
                t0 = time.perf_counter()
                try:
                    status, _ = await asyncio.wait_for(conn.get(path), 5.0)
                    if machine_id not in answered:
                        answered.add(machine_id)
                        if len(answered) == len(ids):
                            ready.set()
                    if status != 200:
                        errors.setdefault(label, []).append(f"replica {target}: {status}")
                    else:
                        ms = (time.perf_counter() - t0) * 1e3
                        latencies.setdefault(label, []).append(ms)
                        timed.setdefault(label, []).append((time.monotonic(), ms, target))
                except (OSError, asyncio.IncompleteReadError, TimeoutError) as exc:
                    errors.setdefault(label, []).append(f"replica {target}: {type(exc).__name__}")
                    conns.pop(target).close()
        finally:
            for conn in conns.values():
                conn.close()

    async def main() -> None:
        await asyncio.gather(*(machine(i, m) for i, m in enumerate(ids)))

    asyncio.run(main())
    slowest = {k: sorted(v, key=lambda x: -x[1])[:SLOWEST_KEPT] for k, v in timed.items()}
    out.put((latencies, slowest, errors))


def latency_row(lat: list[float], errors: list[str], seconds: float) -> dict[str, Any]:
    a = np.asarray(lat) if lat else np.zeros(1)
    return {
        "requests": len(lat),
        "req_per_s": round(len(lat) / seconds, 1) if seconds > 0 else 0.0,
        "errors": len(errors),
        "p50_ms": round(float(np.percentile(a, 50)), 2),
        "p99_ms": round(float(np.percentile(a, 99)), 2),
        "max_ms": round(float(a.max()), 2),
    }


# ---------------------------------------------------------------------------- jobs and samples
def fleet_view(client: httpx.Client) -> dict[str, Any]:
    r = client.get("/fleet", timeout=5)
    r.raise_for_status()
    doc: dict[str, Any] = r.json()
    return doc


def owners(client: httpx.Client) -> dict[str, str | None]:
    return {m["machine_id"]: m["owner_replica"] for m in fleet_view(client)["machines"]}


def make_plans(fleet: Fleet, toolpath: str, machine_ids: list[str]) -> dict[str, str]:
    plans = {}
    for i, m in enumerate(machine_ids):
        r = fleet.client(i).post(f"/toolpaths/{toolpath}/plans", json={"machine_id": m})
        if r.status_code not in (200, 201, 202):
            raise RuntimeError(f"plan for {m}: {r.status_code} {r.text}")
        plans[m] = str(r.json()["id"])

    def all_done() -> bool:
        docs = [fleet.client(0).get(f"/plans/{p}").json() for p in plans.values()]
        failed = [d for d in docs if d["state"] == "failed"]
        if failed:
            raise RuntimeError(f"plan failed: {failed[0]['error']}")
        return all(d["state"] == "done" for d in docs)

    poll("plans done", all_done, JOB_TIMEOUT_S, 0.5)
    return plans


def start_jobs(
    fleet: Fleet, plans: dict[str, str], owner_of: dict[str, str | None]
) -> dict[str, str]:
    """A job on every machine, each posted to a replica that does not own it (when there is
    one): the start is handed over through the database."""
    names = [r.name for r in fleet.replicas if r.alive]
    jobs = {}
    for m, plan in plans.items():
        owner = owner_of.get(m)
        target = (names.index(owner) + 1) % len(names) if owner in names else 0
        body = {"machine_id": m, "plan_id": plan, "mode": "mpcc+feedback", "k_ce": 0.25}
        r = fleet.client(target).post("/jobs", json=body)
        if r.status_code != 201:
            raise RuntimeError(f"job on {m}: {r.status_code} {r.text}")
        jobs[m] = str(r.json()["id"])
    return jobs


def job_docs(fleet: Fleet, jobs: dict[str, str]) -> dict[str, dict[str, Any]]:
    """The documents of ``jobs`` (machine -> job id) in one request (they are the newest)."""
    r = fleet.client(0).get("/jobs", params={"limit": 2 * len(jobs)})
    r.raise_for_status()
    by_id = {d["id"]: d for d in r.json()}
    return {m: by_id[j] for m, j in jobs.items()}


def wait_terminal(fleet: Fleet, jobs: dict[str, str]) -> dict[str, dict[str, Any]]:
    docs: dict[str, dict[str, Any]] = {}

    def check() -> bool:
        docs.update(job_docs(fleet, jobs))
        return all(d["state"] in TERMINAL for d in docs.values())

    poll("jobs ended", check, JOB_TIMEOUT_S, 0.25)
    return docs


def wait_controller_progress(fleet: Fleet, jobs: dict[str, str], pct: float) -> list[float]:
    """Once every controller has run ``pct`` % of its job (its own ``nJobCycle``, read over ADS:
    the progress in the database lags by up to a flush), each one's progress in %. A job that
    ended before (a controller no longer running) counts as 100 %."""
    docs = poll(
        "every job started (or ended)",
        lambda: (
            (d := job_docs(fleet, jobs))
            and all(
                (x["state"] == "running" and x["cycles_planned"]) or x["state"] in TERMINAL
                for x in d.values()
            )
            and d
        ),
        JOB_TIMEOUT_S,
        0.05,
    )
    planned = [max(int(docs[m]["cycles_planned"]), 1) for m in jobs]
    links = [c.link() for c in fleet.controllers]
    try:
        for link in links:
            link.open()

        def progress() -> list[float] | None:
            done = []
            for link, n in zip(links, planned, strict=True):
                status = link.read_status()
                running = int(status["eState"]) == TwinState.RUNNING
                done.append(100.0 * int(status["nJobCycle"]) / n if running else 100.0)
            return done if min(done) >= pct else None

        result: list[float] = poll(f"every job at {pct} %", progress, JOB_TIMEOUT_S, 0.01)
        return result
    finally:
        for link in links:
            link.close()


def controller_counts(fleet: Fleet) -> list[tuple[int, int]]:
    """Per controller: ``nSampleWriteIndex`` and ``nSamplesLost`` (ring overruns)."""
    out = []
    for c in fleet.controllers:
        with c.link() as link:
            out.append(
                (link.read_u64(SYM_SAMPLE_WRITE_INDEX), int(link.read_status()["nSamplesLost"]))
            )
    return out


def sample_check(
    fleet: Fleet, jobs: dict[str, str], docs: dict[str, dict[str, Any]]
) -> dict[str, dict[str, Any]]:
    """Per machine: samples the controller wrote for the run, stored, lost, contiguous."""
    engine = sa.create_engine(fleet.database_url)
    try:
        with engine.connect() as conn:
            base: dict[str, int | None] = dict(
                conn.execute(
                    sa.text("SELECT id, sample_base_index FROM jobs WHERE id = ANY(:ids)"),
                    {"ids": list(jobs.values())},
                ).all()
            )
    finally:
        engine.dispose()
    counts = controller_counts(fleet)
    out = {}
    for i, (m, job_id) in enumerate(jobs.items()):
        doc = docs[m]
        r = fleet.client(0).get(f"/jobs/{job_id}/samples", params={"fields": "nCycle"})
        r.raise_for_status()
        cycles = np.unique(np.asarray(r.json()["data"]["nCycle"], dtype=np.int64))
        write_index, ring_lost = counts[i]
        b = base.get(job_id)
        wrote = write_index - int(b) if b is not None else 0
        expected = max(wrote, int(doc["cycles_planned"]) if doc["state"] == "done" else 0)
        stored = int(np.count_nonzero(cycles < expected))
        out[m] = {
            "job": job_id,
            "state": doc["state"],
            "error": doc["error"],
            "report": doc["report"] is not None,
            "planned": int(doc["cycles_planned"]),
            "controller_wrote": wrote,
            "stored": int(cycles.size),
            "lost": expected - stored + ring_lost,
            "contiguous": cycles.tolist() == list(range(cycles.size)),
        }
    return out


def print_jobs(title: str, rows: dict[str, dict[str, Any]], owner_of: dict[str, Any]) -> None:
    print(f"\n{title}")
    cols = ("machine", "owner", "job", "state", "planned", "ctrl wrote", "stored", "lost", "report")
    print("".join(f"{c:>11}" for c in cols))
    for m, r in rows.items():
        values = [m, owner_of.get(m) or "-", r["job"][:8], r["state"], r["planned"]]
        values += [r["controller_wrote"], r["stored"], r["lost"], r["report"]]
        print("".join(f"{v!s:>11}" for v in values))


def _count(values: Iterable[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in values:
        out[v] = out.get(v, 0) + 1
    return out


def lease_epochs(fleet: Fleet) -> dict[str, int]:
    """Each machine's lease epoch (grows by one on every change of owner); empty when single."""
    if not fleet.fleet_mode:
        return {}
    engine = sa.create_engine(fleet.database_url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(sa.text("SELECT machine_id, epoch FROM machine_leases")).all()
    finally:
        engine.dispose()
    return {str(m): int(e) for m, e in rows}


def job_end_times(fleet: Fleet, job_ids: list[str], t_ref: float) -> list[float]:
    """The jobs' ``finished_at`` as seconds after the monotonic time ``t_ref`` (the database's
    clock mapped through this host's wall clock: same host, so within milliseconds)."""
    engine = sa.create_engine(fleet.database_url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(
                sa.text(
                    "SELECT extract(epoch FROM finished_at) FROM jobs "
                    "WHERE id = ANY(:ids) AND finished_at IS NOT NULL"
                ),
                {"ids": job_ids},
            ).all()
    finally:
        engine.dispose()
    wall_minus_mono = time.time() - time.monotonic()
    return sorted(float(r[0]) - wall_minus_mono - t_ref for r in rows)


def _after(ends: list[float], t: float) -> float | None:
    """Seconds since the latest job end before ``t`` (None if none ended before)."""
    before = [e for e in ends if e <= t]
    return round(t - before[-1], 2) if before else None


def job_span_s(fleet: Fleet, job_ids: list[str]) -> float:
    """Seconds from the first job's start to the last one's end (the database's times)."""
    engine = sa.create_engine(fleet.database_url)
    try:
        with engine.connect() as conn:
            t0, t1 = conn.execute(
                sa.text("SELECT min(started_at), max(finished_at) FROM jobs WHERE id = ANY(:ids)"),
                {"ids": job_ids},
            ).one()
    finally:
        engine.dispose()
    return float((t1 - t0).total_seconds())


# ---------------------------------------------------------------------------- the run
def run(args: argparse.Namespace, workdir: Path) -> dict[str, Any]:
    fleet = Fleet(workdir, fleet_mode=not args.single)
    out: dict[str, Any] = {}
    polling: StatusPolling | None = None
    try:
        t0 = time.monotonic()
        load_start = os.getloadavg()[0]  # the host is shared: what else ran
        fleet.start_postgres()
        fleet.start_controllers(args.controllers)
        n_replicas = 1 if args.single else args.replicas
        for k in range(n_replicas):
            fleet.start_replica(f"twin-{chr(ord('a') + k)}", migrate=k == 0)
        machine_ids = [m["id"] for m in fleet.machines()]
        poll(
            "every machine owned and linked",
            lambda: all(
                m["owner_replica"] and m["link_ok"] for m in fleet_view(fleet.client(0))["machines"]
            ),
            60,
            0.2,
        )
        print(
            f"started PostgreSQL, {args.controllers} controllers, {n_replicas} replicas "
            f"in {time.monotonic() - t0:.1f} s"
        )
        r = fleet.client(0).post(
            "/toolpaths", content=S_CURVE, headers={"content-type": "application/json"}
        )
        r.raise_for_status()
        t_plan = time.monotonic()
        plans = make_plans(fleet, str(r.json()["id"]), machine_ids)
        plan_s = time.monotonic() - t_plan
        print(f"{len(plans)} plans (S-shaped path, default recipe) in {plan_s:.1f} s")

        polling = StatusPolling(fleet, machine_ids)
        polling.start()
        # The same polling with every machine idle first: the latency without job load.
        polling.set_phase("idle")
        time.sleep(args.idle_s)
        polling.set_phase("steady")
        t_steady = time.monotonic()
        steady_ids: list[str] = []
        steady_rows: dict[str, dict[str, Any]] = {}
        jobs_done = 0
        samples_lost = 0
        epochs_before = lease_epochs(fleet)
        for k in range(args.rounds):
            owner_of = owners(fleet.client(0))
            jobs = start_jobs(fleet, plans, owner_of)
            docs = wait_terminal(fleet, jobs)
            rows = sample_check(fleet, jobs, docs)
            print_jobs(f"steady round {k + 1}: a job on every machine at once", rows, owner_of)
            steady_ids += list(jobs.values())
            jobs_done += sum(1 for d in docs.values() if d["state"] == "done")
            samples_lost += sum(r["lost"] for r in rows.values())
            steady_rows.update({f"{m}#{k + 1}": r for m, r in rows.items()})
        steady_s = time.monotonic() - t_steady
        polling.set_phase("between")
        epochs_after = lease_epochs(fleet)
        span = job_span_s(fleet, steady_ids)
        stored = sum(r["stored"] for r in steady_rows.values())
        phase_s = {"idle": args.idle_s, "steady": steady_s}
        load = os.getloadavg()[0]
        out.update(
            machines=len(machine_ids),
            replicas=n_replicas,
            jobs_done=jobs_done,
            jobs_steady=len(steady_ids),
            jobs_steady_states=_count(r["state"] for r in steady_rows.values()),
            ownership_changes_steady=sum(
                epochs_after.get(m, 0) - epochs_before.get(m, 0) for m in machine_ids
            ),
            ingest_cycles_per_s=round(stored / span, 1),
            ingest_span_s=round(span, 2),
            load_avg_1min_start=round(load_start, 2),
            load_avg_1min_steady_end=round(load, 2),
        )

        if not args.single and n_replicas > 1:
            polling.set_phase("failover")
            t_failover = time.monotonic()
            owner_of = owners(fleet.client(0))
            jobs = start_jobs(fleet, plans, owner_of)
            at_kill = wait_controller_progress(fleet, jobs, args.kill_at)
            owner_of = owners(fleet.client(0))
            by_owner: dict[str, list[str]] = {}
            for m, o in owner_of.items():
                by_owner.setdefault(str(o), []).append(m)
            victim = max(fleet.replicas, key=lambda r: len(by_owner.get(r.name, [])))
            lost_machines = by_owner.get(victim.name, [])
            victim_pct = [at_kill[list(jobs).index(m)] for m in lost_machines]
            polling.replica_down(fleet.replicas.index(victim))
            fleet.kill(victim)
            t_kill = time.monotonic()
            survivor = fleet.client(0)

            def taken_over() -> bool:
                try:
                    view = owners(survivor)
                except httpx.HTTPError:
                    return False
                live = {r.name for r in fleet.replicas if r.alive}
                return all(view.get(m) in live for m in lost_machines)

            poll("takeover", taken_over, 60, 0.05)
            failover_s = time.monotonic() - t_kill

            def fresh() -> bool:
                view = {m["machine_id"]: m for m in fleet_view(survivor)["machines"]}
                return all(
                    view[m]["link_ok"] and (view[m]["status_age_ms"] or 1e9) < 500
                    for m in lost_machines
                )

            poll("status polled again", fresh, 60, 0.05)
            fresh_s = time.monotonic() - t_kill
            docs = wait_terminal(fleet, jobs)
            phase_s["failover"] = time.monotonic() - t_failover
            polling.set_phase("after")
            rows = sample_check(fleet, jobs, docs)
            print_jobs(
                f"failover: {victim.name} (owner of {len(lost_machines)} machines) killed at "
                f"{args.kill_at} %",
                rows,
                owner_of,
            )
            victims = [rows[m] for m in lost_machines]
            # Clean: a final state with its report and every sample the controller wrote. A job
            # the controller finished before its watchdog tripped ends done, also cleanly.
            clean = [r for r in victims if r["report"] and r["lost"] == 0 and r["contiguous"]]
            cleanly = [r for r in clean if r["state"] == "failed"]
            others_done = sum(
                1 for m, r in rows.items() if m not in lost_machines and r["state"] == "done"
            )
            jobs_done += others_done
            samples_lost += sum(r["lost"] for r in rows.values())
            out.update(
                jobs_done=jobs_done,
                killed_replica=victim.name,
                machines_taken_over=len(lost_machines),
                failover_s=round(failover_s, 3),
                status_fresh_after_kill_s=round(fresh_s, 3),
                killed_jobs=len(victims),
                jobs_failed_cleanly=len(cleanly),
                killed_jobs_clean=len(clean),
                killed_jobs_states=_count(r["state"] for r in victims),
                killed_jobs_progress_pct=[round(min(victim_pct), 1), round(max(victim_pct), 1)],
                surviving_jobs_done=others_done,
                surviving_jobs_states=_count(
                    r["state"] for m, r in rows.items() if m not in lost_machines
                ),
            )
        out["samples_lost"] = samples_lost
        out["controller_ring_overruns"] = sum(lost for _, lost in controller_counts(fleet))
        polling.stop()
        for phase, seconds in phase_s.items():
            lat, errors = polling.latencies.get(phase, []), polling.errors.get(phase, [])
            out[f"status_{phase}"] = latency_row(lat, errors, seconds)
            if errors:
                out[f"status_{phase}"]["first_errors"] = errors[:3]
        # When the slowest steady answers came, against the jobs' ends (for the diagnosis).
        ends = job_end_times(fleet, steady_ids, t_steady)
        out["status_steady_slowest"] = [
            {
                "t_s": round(t - t_steady, 2),
                "ms": round(ms, 1),
                "replica": fleet.replicas[r].name,
                "after_job_end_s": _after(ends, t - t_steady),
            }
            for t, ms, r in polling.slowest.get("steady", [])[:8]
        ]
        out["status_p99_ms"] = out["status_steady"]["p99_ms"]
    finally:
        if polling is not None:
            polling.stop()
        fleet.close()
    return out


def print_summary(out: dict[str, Any]) -> None:
    print("\nstatus polling at 10 Hz per machine through the replicas' REST")
    cols = ("phase", "requests", "req/s", "errors", "p50 ms", "p99 ms", "max ms")
    print("".join(f"{c:>10}" for c in cols))
    for phase in ("idle", "steady", "failover"):
        row = out.get(f"status_{phase}")
        if row:
            keys = ("requests", "req_per_s", "errors", "p50_ms", "p99_ms", "max_ms")
            values = (phase, *(row[k] for k in keys))
            print("".join(f"{v!s:>10}" for v in values))
    print(
        f"\nmachines {out['machines']}, replicas {out['replicas']}, jobs done {out['jobs_done']}, "
        f"samples lost {out['samples_lost']}, ingest {out['ingest_cycles_per_s']} cycles/s "
        f"(all machines, {out['ingest_span_s']} s of steady rounds)"
    )
    p99 = out["status_p99_ms"]
    verdict = "met" if p99 <= STATUS_P99_TARGET_MS else "NOT met"
    print(f"target status p99 <= {STATUS_P99_TARGET_MS:g} ms: {p99} ms ({verdict})")
    if "failover_s" in out:
        fo = out["failover_s"]
        print(
            f"failover: {out['killed_replica']} killed, {out['machines_taken_over']} machines "
            f"taken over in {fo} s (target <= {FAILOVER_TARGET_S:g} s: "
            f"{'met' if fo <= FAILOVER_TARGET_S else 'NOT met'}), status live again after "
            f"{out['status_fresh_after_kill_s']} s; its {out['killed_jobs']} jobs: "
            f"{out['jobs_failed_cleanly']} failed cleanly, {out['killed_jobs_clean']} ended "
            f"cleanly in all ({out['killed_jobs_states']}); the other replica's jobs done: "
            f"{out['surviving_jobs_done']}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--controllers", type=int, default=8)
    parser.add_argument("--replicas", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=2, help="steady rounds of jobs")
    parser.add_argument(
        "--kill-at", type=float, default=30.0, help="the controllers' job progress at the kill, %%"
    )
    parser.add_argument(
        "--idle-s", type=float, default=10.0, help="status polling with no job first, s"
    )
    parser.add_argument("--single", action="store_true", help="one replica, fleet mode off")
    parser.add_argument("--keep", type=Path, help="keep the logs in this directory")
    args = parser.parse_args()
    if args.controllers < 1 or args.replicas < 1 or args.rounds < 1:
        parser.error("--controllers, --replicas and --rounds must be at least 1")
    if args.idle_s < 0:
        parser.error("--idle-s must be >= 0")
    if not 0 < args.kill_at < 100:
        parser.error("--kill-at must be within (0, 100)")
    if args.keep:
        args.keep.mkdir(parents=True, exist_ok=True)
        out = run(args, args.keep)
    else:
        with tempfile.TemporaryDirectory(prefix="ct-bench-fleet-") as tmp:
            os.chmod(tmp, 0o755)  # the postgres user must reach the cluster directory inside
            out = run(args, Path(tmp))
    print_summary(out)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
