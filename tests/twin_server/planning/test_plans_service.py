"""The plan service through the work seam: ``create`` stores a queued row and submits its id;
``run_plan`` builds it from stored rows alone, so a service of another process (here: a second
instance with its own caches) can; a promoted model version is found from its row."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from twin_server.app import create_app
from twin_server.identification.estimation import servo_to_json
from twin_server.planning import CompensationKind, PlanRecipe, PlanService, ToolpathLoader
from twin_server.repositories.models import ModelRepository
from twin_server.repositories.plans import PlanRepository, PlanState
from twin_server.settings import load_settings
from twin_server.work import WorkKind, WorkRunner

ROOT = Path(__file__).resolve().parents[3]
S_CURVE = (ROOT / "twin_server" / "toolpath" / "standard" / "s-curve.json").read_bytes()
MACHINES = [{"id": "m1", "ams_net_id": "127.0.0.9.1.1", "host": "127.0.0.9", "tcp_port": 9}]
# No compensation: the build is a fast interpolation plus one simulation.
PLAIN = PlanRecipe(compensation=CompensationKind.NONE, friction=False)


class RecordingDispatcher:
    """A dispatcher that only records what is submitted (a queue nobody serves yet)."""

    def __init__(self) -> None:
        self.runners: dict[WorkKind, WorkRunner] = {}
        self.submitted: list[tuple[WorkKind, str]] = []

    def register(self, kind: WorkKind, run: WorkRunner) -> None:
        self.runners[kind] = run

    def submit(self, kind: WorkKind, item_id: str) -> None:
        self.submitted.append((kind, item_id))


@pytest.fixture()
def app_client(tmp_path: Path) -> Iterator[TestClient]:
    settings = load_settings(database_path=tmp_path / "twin.sqlite", machines=MACHINES)
    with TestClient(create_app(settings, migrate=True)) as client:
        yield client


def plan_service(client: TestClient, dispatcher: RecordingDispatcher | None = None) -> PlanService:
    """A plan service of its own (own caches, own dispatcher) on the app's database."""
    state: Any = client.app.state  # type: ignore[attr-defined]
    return PlanService(
        PlanRepository(state.engine),
        ModelRepository(state.engine),
        state.machines,
        ToolpathLoader(state.toolpath_repository),
        dispatcher=dispatcher,
    )


def upload(client: TestClient) -> str:
    r = client.post(
        "/api/v1/toolpaths", content=S_CURVE, headers={"content-type": "application/json"}
    )
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


def test_create_submits_and_another_service_builds_from_the_rows(app_client: TestClient) -> None:
    toolpath_id = upload(app_client)
    queue = RecordingDispatcher()
    producer = plan_service(app_client, queue)
    assert set(queue.runners) == {WorkKind.PLAN}
    plan_id = producer.create(toolpath_id, "m1", PLAIN, k_ce=4.0)
    assert queue.submitted == [(WorkKind.PLAN, plan_id)]
    stored = producer.record(plan_id)
    assert stored.state is PlanState.QUEUED and stored.result is None
    assert stored.options["recipe"] == PLAIN.to_dict() and stored.options["k_ce"] == 4.0

    worker = plan_service(app_client)  # nothing shared with the producer but the database
    worker.run_plan(plan_id)
    done = producer.record(plan_id)
    assert done.state is PlanState.DONE, done.error
    assert done.result is not None and done.cycles_total == done.result["cycles"] > 1000
    assert done.result["recipe"] == PLAIN.to_dict()
    assert any("critical gain" in w for w in done.result["warnings"])  # k_ce from the row
    assert producer.load(plan_id).cycles == done.cycles_total  # the stored blocks, read back

    worker.run_plan(plan_id)  # delivered twice: built once
    assert producer.record(plan_id) == done


def test_run_plan_uses_the_model_version_of_the_row(app_client: TestClient) -> None:
    toolpath_id = upload(app_client)
    state: Any = app_client.app.state  # type: ignore[attr-defined]
    entry = state.machines.get("m1")
    servo = servo_to_json(entry.machine.servo)
    for axis in servo:
        axis["kp"] *= 0.5  # half the position gain: about twice the predicted tracking error
    version = ModelRepository(state.engine).add(
        "m1", servo=servo, source="identification", fit=None
    )
    producer = plan_service(app_client, RecordingDispatcher())
    file_plan = producer.create(toolpath_id, "m1", PLAIN)
    state.machines.set_model("m1", entry.machine, version.id)  # promoted (model not used)
    version_plan = producer.create(toolpath_id, "m1", PLAIN)
    state.machines.set_model("m1", entry.machine, None)
    assert producer.record(version_plan).model_version_id == version.id

    worker = plan_service(app_client)
    worker.run_plan(file_plan)
    worker.run_plan(version_plan)
    figures = [producer.record(p).result for p in (file_plan, version_plan)]
    assert all(f is not None for f in figures)
    file_error, version_error = (
        f["predicted"]["none"]["ttp_tracking_max_mm"] for f in figures if f
    )
    assert version_error > 1.5 * file_error


def test_a_failed_build_is_reported_in_the_row(app_client: TestClient) -> None:
    toolpath_id = upload(app_client)
    producer = plan_service(app_client, RecordingDispatcher())
    plan_id = producer.create(toolpath_id, "m1", PlanRecipe(learning=True))
    plan_service(app_client).run_plan(plan_id)  # a learned offset never leaves its caller
    failed = producer.record(plan_id)
    assert failed.state is PlanState.FAILED and failed.finished_at is not None
    assert failed.error is not None and "learned correction" in failed.error
