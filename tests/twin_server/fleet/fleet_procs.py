"""Processes for the fleet tests: ``python fleet_procs.py COMMAND URL REPLICA OUT ...``.

- ``leases URL REPLICA OUT SECONDS SEED``: acquire and renew the leases of machines m0..m2 in a
  bounded loop with random pauses, some longer than the TTL (so leases change hands); one JSON
  line per successful acquire or renew (times from the database clock) in OUT.
- ``claim URL REPLICA OUT THREADS GATE``: once connected, write OUT.ready and wait for the file
  GATE (so that every claimer starts at once), then THREADS threads claim work items until none
  is left; one line per claim (the item id) in OUT.
- ``hold URL REPLICA OUT COUNT``: claim COUNT items, write their ids to OUT, then wait to be
  killed (a replica that dies holding work).
"""

from __future__ import annotations

import json
import random
import sys
import threading
import time
from pathlib import Path

from twin_server.db.engine import make_engine
from twin_server.repositories.leases import Lease, LeaseRepository
from twin_server.repositories.work import WorkRepository

MACHINES = ("m0", "m1", "m2")
LEASE_TTL_S = 0.15
MAX_OPS = 4000


def _record(out: list[str], op: str, lease: Lease) -> None:
    out.append(
        json.dumps(
            {
                "op": op, "machine": lease.machine_id, "owner": lease.owner,
                "epoch": lease.epoch, "acquired_at": lease.acquired_at.isoformat(),
                "expires_at": lease.expires_at.isoformat(), "db_now": lease.db_now.isoformat(),
            }
        )
    )  # fmt: skip


def leases(url: str, replica: str, out_path: str, seconds: str, seed: str) -> None:
    rng = random.Random(int(seed))
    repo = LeaseRepository(make_engine(url))
    held: dict[str, int] = {}
    lines: list[str] = []
    deadline = time.monotonic() + float(seconds)
    for _ in range(MAX_OPS):
        if time.monotonic() > deadline:
            break
        renewed = repo.renew(replica, held, LEASE_TTL_S)
        for lease in renewed.values():
            _record(lines, "renew", lease)
        held = {m: lease.epoch for m, lease in renewed.items()}
        for machine in MACHINES:
            if machine not in held and (lease := repo.acquire(machine, replica, LEASE_TTL_S)):
                _record(lines, "acquire", lease)
                held[machine] = lease.epoch
        # Mostly well within the TTL; sometimes past it, so the other process takes over.
        time.sleep(rng.uniform(0.25, 0.4) if rng.random() < 0.2 else rng.uniform(0.0, 0.05))
    Path(out_path).write_text("\n".join(lines) + "\n")


def claim(url: str, replica: str, out_path: str, threads: str, gate: str) -> None:
    engine = make_engine(url)
    with engine.connect():
        pass  # connected: the start below costs no connection set-up
    repo = WorkRepository(engine)
    Path(out_path + ".ready").write_text("ready\n")
    deadline = time.monotonic() + 120.0
    while not Path(gate).exists():
        if time.monotonic() > deadline:
            raise SystemExit("claim: the start gate never opened")
        time.sleep(0.01)
    claimed: list[str] = []
    lock = threading.Lock()

    def work() -> None:
        for _ in range(MAX_OPS):
            got = repo.claim(replica, ["plan"])
            if got is None:
                return
            with lock:
                claimed.append(got.item_id)

    pool = [threading.Thread(target=work) for _ in range(int(threads))]
    for t in pool:
        t.start()
    for t in pool:
        t.join()
    Path(out_path).write_text("\n".join(claimed) + "\n")


def hold(url: str, replica: str, out_path: str, count: str) -> None:
    repo = WorkRepository(make_engine(url))
    ids = [c.item_id for _ in range(int(count)) if (c := repo.claim(replica, ["plan"]))]
    Path(out_path).write_text("\n".join(ids) + "\n")
    print("holding", flush=True)
    time.sleep(600)  # killed by the test


if __name__ == "__main__":
    command, *args = sys.argv[1:]
    {"leases": leases, "claim": claim, "hold": hold}[command](*args)
