"""The closed loop with real processes: an rt_controller on the shipped mismatched plant and a
twin server on SQLite in a temporary directory (started as ``contour-twin improve`` starts
them). Run, identify, re-plan, run again: the second run's measured contour error is lower.
Then a feed-optimised plan meets a TTP tolerance in the prediction and in the measured run."""

from __future__ import annotations

import io
import json
from collections.abc import Iterator
from contextlib import redirect_stdout
from pathlib import Path
from typing import Any

import pytest

from twin_server import cli
from twin_server.identification.closed_loop import (
    RUN_KEYS,
    Server,
    emulator,
    run_improve,
    run_optimize_feed,
    run_summary,
)

pytestmark = pytest.mark.e2e  # starts processes (rt-controller, twin-server)

ROOT = Path(__file__).resolve().parents[3]
MACHINE_FILE = ROOT / "machines" / "well_damped_ac_head.toml"
PLANT = ROOT / "plants" / "mismatch.toml"
TOLERANCE_UM = 10.0


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    workdir = tmp_path_factory.mktemp("improve")
    with emulator(MACHINE_FILE, PLANT, workdir, io.StringIO()) as srv:
        yield srv


@pytest.fixture(scope="module")
def improved(server: Server) -> dict[str, Any]:
    out = io.StringIO()
    session = run_improve(server, "s-curve", 2, out=out)
    session["printed"] = out.getvalue()
    return session


def test_second_run_after_identification_is_better(improved: dict[str, Any]) -> None:
    first, second = improved["runs"]
    assert (first["model_version"], second["model_version"]) == (0, 1)
    assert second["ttp_contour_max_um"] < first["ttp_contour_max_um"]
    assert second["ttp_contour_mean_um"] < first["ttp_contour_mean_um"]
    assert second["tori_contour_mean_mrad"] < first["tori_contour_mean_mrad"]
    # With the identified model the twin predicts what the machine does, down to what its model
    # leaves out: encoder quantisation and load noise (about 2 µm of TTP error on this plant).
    assert second["predicted_ttp_contour_max_um"] == pytest.approx(
        second["ttp_contour_max_um"], rel=0.1, abs=2.5
    )
    assert second["ttp_contour_max_um"] <= TOLERANCE_UM
    status = improved["versions"][0]["status"]
    assert status["X"] == "identified" and status["A"] == "identified"
    assert "run 2: model version 1" in improved["printed"]


def test_cli_improve_json_against_a_running_server(
    server: Server, improved: dict[str, Any]
) -> None:
    out = io.StringIO()
    argv = ["improve", "s-curve", "--machine-id", server.machine_id, "--url", server.base_url]
    with redirect_stdout(out):
        assert cli.main([*argv, "--runs", "1", "--json"]) == 0
    runs = json.loads(out.getvalue().strip().splitlines()[-1])
    assert len(runs) == 1 and set(RUN_KEYS) <= set(runs[0])
    assert runs[0]["model_version"] == 1  # the version the improve session promoted
    assert runs == run_summary({"runs": [dict(runs[0], **{"run": 1})]})


def test_feed_optimisation_meets_tolerance_measured(
    server: Server, improved: dict[str, Any]
) -> None:
    out = io.StringIO()
    result = run_optimize_feed(server, "s-curve", TOLERANCE_UM, out=out)
    assert result["met_in_prediction"]
    assert result["predicted_ttp_contour_max_um"] <= TOLERANCE_UM
    assert result["measured_ttp_contour_max_um"] <= TOLERANCE_UM
    # The constrained, friction-compensated plan meets 10 µm at the programmed feed already:
    # nothing is slowed down (tests/twin_server/planning/test_feed_optimisation.py lowers a feed).
    assert 0.0 <= result["added_time_s"] < 0.5 * result["original_duration_s"]
    assert result["duration_s"] == pytest.approx(
        result["original_duration_s"] + result["added_time_s"], abs=1e-3
    )
    assert "machining time" in out.getvalue() and "tolerance met" in out.getvalue()
