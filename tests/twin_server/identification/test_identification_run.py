"""Identification through a real run: an rt_controller on the noisy mismatch plant (current
sensor noise, known truth), a twin server on SQLite, one uncompensated job of the S-shaped
path, ``POST /machines/{id}/identify``: X, Y, A, C within 3 % (Jm, Cm) and 10 % (fc)."""

from __future__ import annotations

import io
import time
from pathlib import Path

import pytest

from shared.axes import Axis
from shared.machine_file import load_machine, load_plant
from twin_server.identification.closed_loop import emulator, upload_toolpath

pytestmark = pytest.mark.e2e  # starts processes (rt-controller, twin-server)

ROOT = Path(__file__).resolve().parents[3]
MACHINE_FILE = ROOT / "machines" / "well_damped_ac_head.toml"
PLANT = ROOT / "plants" / "mismatch_noisy.toml"
IDENTIFIABLE_ON_S_CURVE = (Axis.X, Axis.Y, Axis.A, Axis.C)


def test_identification_from_a_stored_real_run(tmp_path: Path) -> None:
    machine = load_machine(MACHINE_FILE)
    plant = load_plant(PLANT, machine)
    with emulator(MACHINE_FILE, PLANT, tmp_path, io.StringIO()) as server, server.client() as c:
        toolpath_id = upload_toolpath(c, "s-curve")
        body = {"machine_id": server.machine_id, "toolpath_id": toolpath_id, "mode": "none"}
        job = c.post("/jobs", json=body).json()
        deadline = time.monotonic() + 120
        while job["state"] not in ("done", "failed", "cancelled"):
            assert time.monotonic() < deadline
            time.sleep(0.2)
            job = c.get(f"/jobs/{job['id']}").json()
        assert job["state"] == "done", job["error"]
        r = c.post(f"/machines/{server.machine_id}/identify", json={"job_ids": [job["id"]]})
        assert r.status_code == 201, r.text
        fit = r.json()["fit"]
    assert fit["cycles"] >= job["cycles_planned"]
    for axis in IDENTIFIABLE_ON_S_CURVE:
        a = fit["axes"][axis.name]
        assert a["status"] == "identified", (axis.name, a["reason"])
        true, model = plant.axes[axis].servo, machine.servo[axis]
        scale = model.kt / true.kt  # identified in the machine file's Kt
        for name, tolerance in (("jm", 0.03), ("cm", 0.03), ("fc", 0.10)):
            value = a["parameters"][name]["value"]
            assert value == pytest.approx(getattr(true, name) * scale, rel=tolerance), (
                axis.name,
                name,
            )
        assert a["current_residual_rms_a"] == pytest.approx(
            plant.axes[axis].current_noise_std, rel=0.2
        )
