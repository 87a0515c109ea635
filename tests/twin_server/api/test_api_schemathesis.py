"""Schemathesis over the whole REST API, in-process: every phase (examples, coverage, fuzzing,
stateful), every check, bounded by examples per operation, stateful steps and a request timeout.

The run must find no server error, no conformance failure and no other check failure. The one
allowance: operations whose bodies or queries carry rules JSON Schema cannot state (the NURBS
rules of an upload, "either job ids or a time range", ``to >= from``) may answer schema-valid
data with 400/422 (check ``positive_data_acceptance``), each listed with its rule below; like
any operation they may also answer 409 when valid data meets a resource's state.
"""

from __future__ import annotations

import collections
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

schemathesis = pytest.importorskip("schemathesis")

from schemathesis.config import SchemathesisConfig  # noqa: E402
from schemathesis.engine import events, from_schema  # noqa: E402
from schemathesis.python.asgi import shutdown_lifespans  # noqa: E402

from twin_server.app import create_app  # noqa: E402
from twin_server.settings import load_settings  # noqa: E402

# A controller that is never started: plans need only the machine file; jobs fail to connect.
MACHINES = [{"id": "m1", "ams_net_id": "127.0.0.9.1.1", "host": "127.0.0.9", "tcp_port": 9}]
MAX_EXAMPLES = 25
STATEFUL_STEPS = 20
REQUEST_TIMEOUT_S = 30
# Plans and interpolations stay small (a few seconds of machining) so background plans that the
# run starts do not load the machine.
MAX_CYCLES = 3000
SEED = 20261218
STREAM = "/api/v1/machines/{machine_id}/status/stream"

CROSS_FIELD_RULES = {
    ("POST", "/api/v1/toolpaths"): "knots = points + degree + 1, clamped knots, path length",
    ("POST", "/api/v1/toolpaths/{toolpath_id}/plans"): "compensation agrees with mpcc",
    ("POST", "/api/v1/jobs"): "exactly one of toolpath_id and plan_id",
    ("POST", "/api/v1/machines/{machine_id}/identify"): "job ids or a time range with jobs",
    ("GET", "/api/v1/plans/{plan_id}/commands"): "to >= from, records per request",
    ("GET", "/api/v1/jobs/{job_id}/samples"): "to >= from, cycles per request",
    ("POST", "/api/v1/toolpaths/{toolpath_id}/interpolation"): "cycles at the feed override",
}


def config() -> SchemathesisConfig:
    operations: list[dict[str, Any]] = [
        {
            "include-method": method,
            "include-path": path,
            # 409 as in schemathesis' own default: valid data meeting a resource's state (a plan
            # not done yet, a busy machine, a job already final); typed response bodies let the
            # stateful phase reach such states with real ids.
            "checks": {
                "positive_data_acceptance": {"expected-statuses": ["2xx", 404, 409, 400, 422]}
            },
        }
        for method, path in CROSS_FIELD_RULES
    ]
    # A server-sent event stream never ends by itself: read its first event only.
    operations.append({"include-path": STREAM, "max-stream-events": 1})
    return SchemathesisConfig.from_dict(
        {
            "seed": SEED,
            "request-timeout": REQUEST_TIMEOUT_S,
            "generation": {"max-examples": MAX_EXAMPLES, "mode": "all"},
            "checks": {"enabled": True},
            "phases": {"enabled": True, "stateful": {"max-steps": STATEFUL_STEPS}},
            "operations": operations,
        }
    )


@dataclass
class RunFigures:
    """What one engine run did and found."""

    operations: set[str] = field(default_factory=set)
    scenarios: collections.Counter[str] = field(default_factory=collections.Counter)
    cases: int = 0
    checks: int = 0
    statuses: collections.Counter[int] = field(default_factory=collections.Counter)
    failures: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    stop_reason: str = ""
    seconds: float = 0.0


def run(schema: Any) -> RunFigures:
    figures = RunFigures()
    start = time.monotonic()
    for event in from_schema(schema).execute():
        if isinstance(event, events.ScenarioFinished):
            figures.scenarios[event.phase.value] += 1
            recorder = event.recorder
            figures.cases += len(recorder.cases)
            for case in recorder.cases.values():
                figures.operations.add(case.value.operation.label)
            for interaction in recorder.interactions.values():
                if interaction.response is not None:
                    figures.statuses[interaction.response.status_code] += 1
            for nodes in recorder.checks.values():
                for node in nodes:
                    figures.checks += 1
                    info = node.failure_info
                    if info is not None:
                        f = info.failure
                        figures.failures.append(
                            f"{event.phase.value} {f.code} {node.name} {f.operation}: "
                            f"{f.message[:300]} | {info.code_sample[:300]}"
                        )
        elif isinstance(event, events.NonFatalError):
            figures.errors.append(str(event.info))
        elif isinstance(event, events.FatalError):
            figures.errors.append(str(event.exception))
        elif isinstance(event, events.EngineFinished):
            figures.stop_reason = str(event.stop_reason)
    figures.seconds = time.monotonic() - start
    return figures


def test_schemathesis_all_phases_all_checks_find_nothing(tmp_path: Path) -> None:
    settings = load_settings(
        database_path=tmp_path / "twin.sqlite",
        machines=MACHINES,
        token_file=tmp_path / "api-token",
        max_interpolation_cycles=MAX_CYCLES,
        status_poll_s=10,  # the controller is never there: poll it rarely
    )
    app = create_app(settings, migrate=True)
    schema = schemathesis.openapi.from_asgi("/openapi.json", app, config=config())
    try:
        figures = run(schema)
    finally:
        shutdown_lifespans()  # the app's lifespan (status pollers, job service) ends here
    print(
        f"schemathesis: {len(figures.operations)} operations, {dict(figures.scenarios)} "
        f"scenarios, {figures.cases} cases, {figures.checks} checks, statuses "
        f"{sorted(figures.statuses.items())}, {len(figures.failures)} failures, "
        f"{figures.seconds:.1f} s ({figures.stop_reason})"
    )
    assert not figures.errors, "\n".join(figures.errors)
    assert not figures.failures, "\n".join(sorted(set(figures.failures))[:40])
    assert not [s for s in figures.statuses if s >= 500]
    declared = {
        f"{method.upper()} {path}"
        for path, item in app.openapi()["paths"].items()
        for method in item
        if method in ("get", "post", "put", "patch", "delete")
    }
    assert figures.operations == declared  # every operation of the schema was called
    assert set(figures.scenarios) == {"examples", "coverage", "fuzzing", "stateful"}
    assert figures.statuses[201] > 0  # uploads went through, and the stateful phase used them
