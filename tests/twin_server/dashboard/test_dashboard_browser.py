"""The dashboard in real headless Chromium (Debian's, driven by Playwright) against a real
rt-controller and twin-server: live status rate and charts while a job runs, a malformed G-code
upload, a job started from the page and its comparison view, requests only to the twin server,
tick labels and axis ranges of the job page, feeds in mm/min, the CSV and PNG exports, and the
link turning stale when the controller stops. Screenshots go to tests/artifacts/.

Skipped when /usr/bin/chromium or playwright is missing, except with CI=true (then a failure):
``./scripts/install-browser`` and ``./scripts/bootstrap dev`` install them.
"""

from __future__ import annotations

import csv
import io
import json
import os
import struct
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from twin_server.api.routers import dashboard
from twin_server.app import create_app
from twin_server.demo import Child, free_port
from twin_server.settings import load_settings

ROOT = Path(__file__).resolve().parents[3]
ARTIFACTS = ROOT / "tests" / "artifacts"
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
S_CURVE = ROOT / "twin_server" / "toolpath" / "standard" / "s-curve.json"
MACHINE = ROOT / "machines" / "well_damped_ac_head.toml"
MALFORMED_GCODE = "G90 G21\nG01 X0 Y0 Z0 A0 C0 F3000\nG01 X10 Y0 Z0\nG01 X20 Y#1 Z0\nM30\n"
MALFORMED_LINE = 4
HIGH_K_CE = 3.0
JOB_TIMEOUT_S = 60.0
MIN_STATUS_PER_S = 9.0
RATE_WINDOW_S = 2.0

# A straight line in X with the tool tilted to A = 15 deg: Y, Z, A and C stand still, the case
# whose position plots showed "-72.444, -72.445, -72.445" and "15, 15", and whose side view is flat.
FLAT_GCODE = "G90 G21\nG01 X0 Y0 Z0 A15 C0 F3000\nG01 X10\nG01 X20\nG01 X30\nG01 X40\nM30\n"
S_CURVE_FEED_MM_PER_MIN = "3000"  # 50 mm/s in the JSON file
MIN_SPAN_MM = 2.0  # charts.js MIN_SPAN.mm: the side view of a flat path shows at least ±1 mm
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
POSITION_CHARTS = tuple(f"job-axis-{a}" for a in "XYZAC")

# Per position chart: the tick labels uPlot painted (mirrored into the DOM per axis, charts.js
# tickMirror), the y axis' name, and the finite y values of its series.
AXIS_TICKS_JS = """names => names.map(name => {
    const box = document.getElementById('chart-axis-' + name.slice('job-axis-'.length));
    const axes = [...box.querySelectorAll('.axis-ticks p')].map(p => ({
        name: p.dataset.name, ticks: JSON.parse(p.dataset.ticks || '[]')}));
    const u = window.contourTwin.charts.get(name);
    const ys = u.data.slice(1).flat().filter(Number.isFinite);
    return {name, axes, lo: Math.min(...ys), hi: Math.max(...ys)};
})"""

CHARTS_JS = """() => Object.fromEntries([...window.contourTwin.charts.entries()].map(([k, u]) =>
    [k, {points: u.data[0].length,
         finite: u.data.slice(1).reduce((n, s) => n + s.filter(Number.isFinite).length, 0),
         series: u.data.length - 1}]))"""


def _need(what: str) -> None:
    if os.environ.get("CI") == "true":
        pytest.fail(f"{what} (CI=true: the browser test must run)")
    pytest.skip(what)


def _require_browser() -> None:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        _need("playwright is not installed (./scripts/bootstrap dev)")
    if not CHROMIUM.is_file():
        _need(f"{CHROMIUM} is missing (./scripts/install-browser)")
    missing = [n for n in dashboard.VENDOR_FILES if not (dashboard.VENDOR_DIR / n).is_file()]
    if missing:
        _need(f"charting libraries not installed ({', '.join(missing)}): ./scripts/build-dashboard")


# ---------------------------------------------------------------------------- without a browser
def test_page_and_assets_are_served_with_a_same_origin_policy(tmp_path: Path) -> None:
    settings = load_settings(database_path=tmp_path / "t.sqlite", machines=())
    with TestClient(create_app(settings, migrate=True)) as client:
        page = client.get("/")
        assert page.status_code == 200
        assert page.headers["content-type"].startswith("text/html")
        assert "default-src 'self'" in page.headers["content-security-policy"]
        assert client.get("/static/app.js").headers["content-type"].startswith("text/javascript")
        for bad in ("/static/../app.py", "/static/%2e%2e/%2e%2e/app.py", "/static/nope.js"):
            assert client.get(bad).status_code == 404, bad


def test_missing_vendor_file_is_a_404_naming_the_install_script(tmp_path: Path) -> None:
    settings = load_settings(database_path=tmp_path / "t.sqlite", machines=())
    with TestClient(create_app(settings, migrate=True)) as client:
        r = client.get("/static/vendor/not-installed.js")
        assert r.status_code == 404
        assert "scripts/build-dashboard" in r.json()["detail"]
    text = (dashboard.STATIC_DIR / "app.js").read_text(encoding="utf-8")
    assert "./scripts/build-dashboard" in text  # what the page says without the libraries


def test_fleet_endpoint_in_single_mode_is_the_one_replica_owning_every_machine(
    tmp_path: Path,
) -> None:
    """What the fleet view reads, without processes: the server as its one replica."""
    machines = [
        {"id": f"m{i}", "ams_net_id": f"127.0.0.9.1.{i}", "host": "127.0.0.9", "tcp_port": 9}
        for i in (1, 2)
    ]
    settings = load_settings(
        database_path=tmp_path / "t.sqlite", machines=machines, replica_id="solo-1", workers=3
    )
    with TestClient(create_app(settings, migrate=True)) as client:
        doc = client.get("/api/v1/fleet").json()
    assert doc["mode"] == "single" and doc["replica_id"] == "solo-1"
    assert doc["replicas"] == [
        {
            "id": "solo-1",
            "alive": True,
            "heartbeat_age_ms": 0.0,
            "workers": 3,
            "workers_busy": 0,
            "machines_owned": 2,
        }
    ]
    assert [m["machine_id"] for m in doc["machines"]] == ["m1", "m2"]
    for m in doc["machines"]:
        # No controller answers at 127.0.0.9:9: owned, but no state and the link down.
        assert m["owner_replica"] == "solo-1" and m["lease_expires_in_ms"] is None, m
        assert m["link_ok"] is False and m["state"] is None and m["job_id"] is None, m


# ---------------------------------------------------------------------------- real processes
class Stack:
    """A running rt-controller and twin-server, and the page's origin."""

    def __init__(self, rt: Child, twin: Child, origin: str) -> None:
        self.rt = rt
        self.twin = twin
        self.origin = origin
        self.api = httpx.Client(base_url=f"{origin}/api/v1", timeout=30)
        self.toolpath_id = ""

    def wait_job(self, job_id: str, states: tuple[str, ...], timeout_s: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while True:
            job: dict[str, Any] = self.api.get(f"/jobs/{job_id}").json()
            if job["state"] in states:
                return job
            if job["state"] in ("done", "failed", "cancelled"):
                pytest.fail(f"job {job_id} ended {job['state']}: {job['error']}")
            if time.monotonic() > deadline:
                pytest.fail(f"job {job_id} still {job['state']} after {timeout_s:.0f} s")
            time.sleep(0.05)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    _require_browser()
    tmp = tmp_path_factory.mktemp("dashboard")
    machine = ROOT / "machines" / "well_damped_ac_head.toml"
    ads_port = free_port()
    rt_argv = [sys.executable, "-m", "rt_controller.main", "--machine", str(machine)]
    rt_argv += ["--plant", str(ROOT / "plants" / "mismatch.toml")]
    rt_argv += ["--bind", "127.0.0.1", "--port", str(ads_port)]
    rt = Child("rt-controller", rt_argv, dict(os.environ), tmp / "rt-controller.log")
    twin = None
    try:
        rt.wait_ready("rt-controller ready", 60)
        http_port = free_port()
        env = {k: v for k, v in os.environ.items() if not k.startswith("TWIN_")}
        env["TWIN_DATABASE_PATH"] = str(tmp / "twin.sqlite")
        env["TWIN_MACHINES"] = json.dumps(
            [
                {
                    "id": "m1",
                    "machine_file": str(machine),
                    "ams_net_id": "127.0.0.1.1.1",
                    "host": "127.0.0.1",
                    "tcp_port": ads_port,
                }
            ]
        )
        twin_argv = [sys.executable, "-m", "twin_server.main", "--port", str(http_port)]
        twin = Child("twin-server", [*twin_argv, "--migrate"], env, tmp / "twin-server.log")
        twin.wait_ready("twin-server ready", 60)
        s = Stack(rt, twin, f"http://127.0.0.1:{http_port}")
        r = s.api.post(
            "/toolpaths", content=S_CURVE.read_bytes(), headers={"content-type": "application/json"}
        )
        r.raise_for_status()
        s.toolpath_id = r.json()["id"]
        yield s
        s.api.close()
    finally:
        for child in (twin, rt):
            if child is not None:
                child.stop()  # SIGTERM to its PID, SIGKILL after 15 s


@pytest.fixture(scope="module")
def browser(stack: Stack) -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield b
        b.close()


class Page:
    """A fresh page that records every request URL and page error."""

    def __init__(self, page: Any, origin: str) -> None:
        self.page = page
        self.origin = origin
        self.urls: list[str] = []
        self.errors: list[str] = []
        page.on("request", lambda req: self.urls.append(req.url))
        page.on("pageerror", lambda exc: self.errors.append(str(exc)))

    def open(self, fragment: str) -> None:
        self.page.goto(f"{self.origin}/{fragment}")
        self.page.wait_for_function("() => window.contourTwin && window.contourTwin.view")

    def go(self, fragment: str, view: str) -> None:
        """Switch views inside the loaded page (hash route), as the navigation links do."""
        self.page.evaluate("f => { location.hash = f; }", fragment)
        self.page.wait_for_function("v => window.contourTwin.view === v", arg=view)

    def shot(self, name: str) -> None:
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        self.page.screenshot(path=str(ARTIFACTS / f"dashboard-{name}.png"), full_page=True)

    def charts(self) -> dict[str, dict[str, int]]:
        result: dict[str, dict[str, int]] = self.page.evaluate(CHARTS_JS)
        return result

    def download(self, selector: str) -> bytes:
        """Click the export control `selector` and return the bytes of the download it starts."""
        with self.page.expect_download(timeout=30_000) as info:
            self.page.locator(selector).click()
        download = info.value
        assert download.failure() is None, (selector, download.failure())
        data: bytes = Path(download.path()).read_bytes()
        return data

    def assert_clean(self) -> None:
        # blob: URLs of this origin are the page's own exports (object URLs it created)
        same = (self.origin + "/", f"blob:{self.origin}/")
        foreign = [u for u in self.urls if not u.startswith(same)]
        assert not foreign, f"requests beyond the twin server: {foreign}"
        assert self.urls, "no request recorded"
        assert not self.errors, f"page errors: {self.errors}"


@pytest.fixture()
def page(browser: Any, stack: Stack) -> Iterator[Page]:
    context = browser.new_context(viewport={"width": 1300, "height": 1000})
    p = Page(context.new_page(), stack.origin)
    yield p
    context.close()


@pytest.mark.e2e
def test_machine_view_gets_10_hz_status_and_draws_live_charts(stack: Stack, page: Page) -> None:
    page.open("#/machine/m1")
    r = stack.api.post(
        "/jobs", json={"machine_id": "m1", "toolpath_id": stack.toolpath_id, "mode": "none"}
    )
    assert r.status_code == 201, r.text
    job_id = r.json()["id"]
    stack.wait_job(job_id, ("running",), JOB_TIMEOUT_S)
    page.page.wait_for_timeout(300)  # first samples reach the page
    count_js = (
        "() => [window.contourTwin.stats.status, performance.now(), "
        "document.getElementsByTagName('*').length]"
    )
    n0, t0_ms, nodes0 = page.page.evaluate(count_js)
    page.page.wait_for_timeout(RATE_WINDOW_S * 1000)
    n1, t1_ms, nodes1 = page.page.evaluate(count_js)
    rate = (n1 - n0) / ((t1_ms - t0_ms) / 1000)
    charts = page.charts()
    page.shot("machine-running")
    print(
        f"\nstatus updates: {rate:.1f}/s over {(t1_ms - t0_ms) / 1000:.2f} s; charts {charts}; "
        f"DOM elements {nodes0} -> {nodes1}"
    )
    assert rate >= MIN_STATUS_PER_S, f"{rate:.1f} status updates per second"
    for name in ("live-contour", "live-fe-linear", "live-fe-rotary"):
        assert charts[name]["points"] >= 10, (name, charts[name])
        assert charts[name]["finite"] >= 10 * charts[name]["series"], (name, charts[name])
    assert nodes1 == nodes0, "the machine view grows its DOM while polling"
    status_urls = [u for u in page.urls if u.endswith("/api/v1/machines/m1/status")]
    assert len(status_urls) >= n1 - 1
    assert page.page.locator("#m-job").inner_text() == job_id[:8]
    stack.wait_job(job_id, ("done",), JOB_TIMEOUT_S)
    page.assert_clean()


@pytest.mark.e2e
def test_malformed_gcode_upload_shows_the_line(stack: Stack, page: Page, tmp_path: Path) -> None:
    bad = tmp_path / "bad.nc"
    bad.write_text(MALFORMED_GCODE, encoding="utf-8")
    page.open("#/toolpaths")
    page.page.set_input_files("#upload-file", str(bad))
    page.page.locator("#upload-submit").press("Enter")  # keyboard, as a user without a mouse
    error = page.page.locator("#upload-error")
    error.wait_for(timeout=10_000)
    assert page.page.locator("#upload-where").inner_text() == f"Line {MALFORMED_LINE}"
    assert "not supported" in error.inner_text()  # the server's message, not only the line
    marked = page.page.locator("ol.excerpt li.bad")
    assert marked.get_attribute("value") == str(MALFORMED_LINE)
    assert "Y#1" in marked.inner_text()
    page.shot("upload-error")
    page.assert_clean()


@pytest.mark.e2e
def test_job_started_from_the_page_completes_and_compares(stack: Stack, page: Page) -> None:
    page.open("#/toolpaths")
    p = page.page
    p.wait_for_function(
        f"() => [...document.querySelectorAll('#start-toolpath option')]"
        f".some(o => o.value === '{stack.toolpath_id}')"
    )
    p.select_option("#start-toolpath", stack.toolpath_id)
    p.select_option("#start-mode", "mpcc+feedback")
    p.fill("#start-kce", str(HIGH_K_CE))  # above half the critical gain: the plan warns
    p.locator("#plan-check").click()
    p.locator("#plan-summary .warn").wait_for(timeout=JOB_TIMEOUT_S * 1000)
    assert "critical gain" in p.locator("#plan-summary .warn").inner_text()
    page.shot("start-form")
    p.fill("#start-kce", "0.25")
    p.locator("#plan-check").click()
    p.wait_for_function(
        "() => /Critical K_ce/.test(document.querySelector('#plan-summary')?.textContent) "
        "&& !document.querySelector('#plan-summary .warn')",
        timeout=JOB_TIMEOUT_S * 1000,
    )
    # The default (constrained) plan shows its command-limit use, within every limit.
    assert "planned jerk" in p.locator("#plan-limits").inner_text()
    assert p.locator("#plan-limits td.over").count() == 0
    p.locator("#start-submit").click()
    p.wait_for_url("**/#/jobs/*", timeout=10_000)
    job_id = p.url.rsplit("/", 1)[-1]
    job = stack.api.get(f"/jobs/{job_id}").json()
    assert job["mode"] == "mpcc+feedback" and job["k_ce"] == 0.25
    p.wait_for_function(
        "() => document.querySelector('#job-state [data-state]')?.dataset.state === 'done'",
        timeout=JOB_TIMEOUT_S * 1000,
    )
    p.locator("section.job[data-trace-state=done]").wait_for(timeout=15_000)
    job = stack.api.get(f"/jobs/{job_id}").json()
    assert p.locator("section.job").get_attribute("data-trace-samples") == str(
        job["cycles_received"]
    )
    charts = page.charts()
    for name in ("job-contour", "job-axis-X", "job-axis-C"):
        assert charts[name]["finite"] > 0, (name, charts[name])
    p.locator("#plot-top .scatterlayer .trace").first.wait_for(timeout=15_000)
    assert p.locator("#job-figures").is_visible()
    limits = p.locator("#job-limits").inner_text()
    assert "planned jerk" in limits and "applied jerk" in limits
    applied = job["report"]["command_limits"]["applied"]["jerk"]["C"]
    assert f"{applied:.3f}" in limits
    page.shot("job")

    p.locator("#job-info a", has_text="compare jobs").click()
    p.wait_for_function(
        "() => window.contourTwin.charts.get('compare-ttp')?.data[0].length > 0", timeout=15_000
    )
    charts = page.charts()
    done = [
        j
        for j in stack.api.get("/jobs").json()
        if j["toolpath_id"] == stack.toolpath_id and j["state"] == "done"
    ]
    print(f"\ncomparison of {len(done)} jobs: {charts['compare-ttp']}")
    assert charts["compare-ttp"]["series"] == min(len(done), 6)
    assert charts["compare-ttp"]["finite"] > 0 and charts["compare-tori"]["finite"] > 0
    p.locator("#plot-compare-top .scatterlayer .trace").first.wait_for(timeout=15_000)
    rows = p.locator("#compare-figures tbody tr")
    assert rows.count() == len(done)
    page.shot("compare")
    page.assert_clean()


def _done_job(stack: Stack) -> dict[str, Any]:
    """A finished job on the module's toolpath (run one when the earlier tests did not)."""
    for job in stack.api.get("/jobs").json():
        if job["state"] == "done" and job["toolpath_id"] == stack.toolpath_id:
            return dict(job)
    r = stack.api.post(
        "/jobs", json={"machine_id": "m1", "toolpath_id": stack.toolpath_id, "mode": "mpcc"}
    )
    assert r.status_code == 201, r.text
    return stack.wait_job(r.json()["id"], ("done",), JOB_TIMEOUT_S)


@pytest.mark.e2e
def test_trace_and_plan_commands_agree_with_the_report(stack: Stack) -> None:
    job = _done_job(stack)
    full = stack.api.get(f"/jobs/{job['id']}/trace", params={"max_points": 50_000}).json()
    n = job["cycles_received"]
    assert full["count"] == full["samples"] == n and full["every"] == 1
    measured = job["report"]["measured"]
    # the same evaluation as the report's `measured` (rounded to 3 and 4 decimals)
    assert abs(max(full["ttp_contour_um"]) - measured["ttp_contour_max_um"]) < 1e-3
    assert abs(max(full["tori_contour_mrad"]) - measured["tori_contour_max_mrad"]) < 1e-4
    assert [a["name"] for a in full["axes"]] == ["X", "Y", "Z", "A", "C"]
    small = stack.api.get(f"/jobs/{job['id']}/trace", params={"max_points": 100}).json()
    assert small["count"] <= 100 and small["every"] == -(-n // 100)
    assert len(small["tip_foot_mm"][0]) == len(small["t_s"]) == small["count"]

    plan_id = job["plan_id"]
    r = stack.api.get(
        f"/plans/{plan_id}/commands", params={"every": 100, "fields": "nCycle,fAxisPrecomp"}
    )
    assert r.status_code == 200, r.text
    cmds = r.json()
    assert cmds["cycles"] == job["cycles_planned"]
    assert cmds["count"] == -(-cmds["cycles"] // 100)
    assert cmds["data"]["nCycle"][:3] == [0, 100, 200]
    assert len(cmds["data"]["fAxisPrecomp"][0]) == 5 and set(cmds["data"]) == {
        "nCycle",
        "fAxisPrecomp",
    }
    bad = stack.api.get(f"/plans/{plan_id}/commands", params={"fields": "fNope"})
    assert bad.status_code == 400 and "fAxisCmd" in bad.json()["detail"]
    assert stack.api.get("/plans/nope/commands").status_code == 404


@pytest.mark.e2e
def test_every_view_requests_only_the_twin_server(stack: Stack, page: Page) -> None:
    jobs = stack.api.get("/jobs").json()
    page.open("#/machine")
    views = [("#/jobs", "jobs"), ("#/toolpaths", "toolpaths"), ("#/compare", "compare")]
    if jobs:
        views.append((f"#/jobs/{jobs[-1]['id']}", "job"))
    views.append(("#/machine", "machine"))
    for fragment, view in views:
        page.go(fragment, view)
        page.page.wait_for_timeout(500)
        if view == "jobs":
            page.page.locator("#jobs-table tbody tr").first.wait_for()
            page.shot("jobs")
    assert any("/static/vendor/uPlot.iife.min.js" in u for u in page.urls)
    assert any("/static/vendor/plotly.min.js" in u for u in page.urls)
    page.assert_clean()


SOAK_JS = """async () => {
    const { StripChart } = await import('/static/charts.js');
    const box = document.createElement('div');
    document.body.append(box);
    const c = new StripChart(box, 'soak', {title: 'soak', windowS: 30, capacity: 400,
        series: [{label: 'a', unit: 'µm', scale: 'um', color: '#000'}],
        scales: {um: {label: 'µm'}}});
    const t0 = Date.now() / 1000;
    let most = 0;
    for (let i = 0; i < 36000; i++) {        // an hour of 10-Hz status updates
        c.push(t0 + i / 10, [Math.sin(i / 50)]);
        if (i % 10 === 0) c.draw(t0 + i / 10);
        most = Math.max(most, c.length);
    }
    const kept = c.u.data[0].length;
    c.destroy(); box.remove();
    return {most, kept};
}"""


@pytest.mark.e2e
def test_strip_chart_memory_stays_bounded_over_an_hour_of_updates(stack: Stack, page: Page) -> None:
    page.open("#/jobs")
    result = page.page.evaluate(SOAK_JS)
    assert result["most"] <= 400, result
    # the 30-s window at 10 Hz, one point before it, and up to 10 pushed since the last draw
    assert 290 <= result["kept"] <= 312, result
    page.assert_clean()


@pytest.mark.e2e
def test_without_the_charting_libraries_the_page_says_how_to_install(
    stack: Stack, page: Page
) -> None:
    page.page.route(
        "**/static/vendor/**", lambda route: route.fulfill(status=404, body="not installed")
    )
    page.open("#/machine/m1")
    banner = page.page.locator("#banner")
    banner.wait_for()
    assert "./scripts/build-dashboard" in banner.inner_text()
    page.page.wait_for_function(
        "() => document.querySelector('#m-state').textContent !== '\\u2013'"
    )
    page.errors.clear()  # the missing scripts' load errors are what this test provokes
    page.assert_clean()


# ---------------------------------------------------------------------------- ticks, units, exports
def _csv_rows(data: bytes) -> list[list[str]]:
    return list(csv.reader(io.StringIO(data.decode("utf-8-sig"))))


def _png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == PNG_SIGNATURE, data[:16]
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    return int(width), int(height)


def _number(label: str) -> float:
    return float(label.replace("\u2212", "-"))


TICK_PROPERTY_JS = """async () => {
    const { niceRange, tickValues, tickLabels, MIN_SPAN } = await import('/static/charts.js');
    let seed = 12345;
    const rnd = () => (seed = (seed * 16807) % 2147483647) / 2147483647;
    const bad = [];
    const check = (lo, hi, minSpan) => {
        const r = niceRange(lo, hi, { minSpan });
        const t = tickValues(r.min, r.max, r.step);
        const l = tickLabels(t);
        const ok = new Set(l).size === l.length && t.length >= 3 && t.length <= 7
            && r.min <= lo && r.max >= hi && r.max - r.min >= minSpan * (1 - 1e-9)
            && l.every((s, i) => Math.abs(Number(s) - t[i]) <= 1e-9 * Math.max(1, Math.abs(t[i])));
        if (!ok && bad.length < 5) bad.push({ lo, hi, minSpan, r, l });
        return l;
    };
    for (let i = 0; i < 20000; i++) {     // spans from 1 nm to 100 m, centres up to 1e6
        const span = 10 ** (rnd() * 14 - 9);
        const lo = (rnd() - 0.5) * 10 ** (rnd() * 6) - span * rnd();
        check(lo, lo + span, rnd() < 0.5 ? 0 : 10 ** (rnd() * 4 - 3));
    }
    return { bad, z: check(-72.4446, -72.4444, MIN_SPAN.mm),
             a: check(14.99999, 15.00001, MIN_SPAN.deg), x: check(-300, 280, MIN_SPAN['µm']) };
}"""


@pytest.mark.e2e
def test_tick_labels_never_repeat_and_span_the_data(stack: Stack, page: Page) -> None:
    """The page's own tick functions over 20 000 seeded ranges: distinct labels that read the
    tick values, 3 to 7 ticks, the whole data range and at least the minimum span shown."""
    page.open("#/jobs")
    result = page.page.evaluate(TICK_PROPERTY_JS)
    assert result["bad"] == [], result["bad"]
    print(f"\nZ {result['z']}; A {result['a']}; X diff {result['x']}")
    assert result["z"] == ["-73.5", "-73.0", "-72.5", "-72.0", "-71.5", "-71.0"]
    assert len(set(result["a"])) == len(result["a"]) >= 3
    assert result["x"] == ["-400", "-200", "0", "200", "400"]
    page.assert_clean()


def _run_flat_job(stack: Stack) -> dict[str, Any]:
    r = stack.api.post(
        "/toolpaths", params={"name": "flat-line"}, files={"file": ("flat.nc", FLAT_GCODE)}
    )
    assert r.status_code == 201, r.text
    r = stack.api.post(
        "/jobs", json={"machine_id": "m1", "toolpath_id": r.json()["id"], "mode": "none"}
    )
    assert r.status_code == 201, r.text
    return stack.wait_job(r.json()["id"], ("done",), JOB_TIMEOUT_S)


def _open_done_job(page: Page, job_id: str) -> None:
    page.open(f"#/jobs/{job_id}")
    page.page.locator("section.job[data-trace-state=done]").wait_for(timeout=15_000)
    # attached, not visible: the planned line of a flat path has no height
    page.page.locator("#plot-side .scatterlayer .trace").first.wait_for(
        state="attached", timeout=15_000
    )


def _axis_ticks(page: Page, unit_of: dict[str, str]) -> list[dict[str, Any]]:
    """The position charts' ticks once every chart shows the y unit `unit_of[axis]`."""
    want = {f"job-axis-{a}": f"{a} ({u})" for a, u in unit_of.items()}
    page.page.wait_for_function(
        """want => Object.entries(want).every(([name, label]) => {
            const box = document.getElementById('chart-axis-' + name.slice(9));
            const p = box && box.querySelector('.axis-ticks p[data-axis="1"]');
            return p && p.dataset.name === label && JSON.parse(p.dataset.ticks || '[]').length > 0;
        })""",
        arg=want,
        timeout=10_000,
    )
    charts: list[dict[str, Any]] = page.page.evaluate(AXIS_TICKS_JS, list(want))
    return charts


def _assert_readable(charts: list[dict[str, Any]]) -> None:
    for c in charts:
        for axis in c["axes"]:
            ticks = axis["ticks"]
            assert len(ticks) >= 3, (c["name"], axis)
            assert len(set(ticks)) == len(ticks), f"{c['name']} {axis['name']}: repeated {ticks}"
        y = [_number(t) for t in c["axes"][1]["ticks"]]
        scale = max(abs(c["lo"]), abs(c["hi"]), 1.0)
        # the ticks span the data: the axis ends are labelled ticks
        assert y[0] <= c["lo"] + 1e-9 * scale and y[-1] >= c["hi"] - 1e-9 * scale, (c, y)


@pytest.mark.e2e
def test_position_plots_have_distinct_ticks_over_the_real_range(stack: Stack, page: Page) -> None:
    flat = _run_flat_job(stack)
    _open_done_job(page, flat["id"])
    p = page.page
    linear = {"X": "mm", "Y": "mm", "Z": "mm", "A": "deg", "C": "deg"}
    absolute = _axis_ticks(page, linear)
    _assert_readable(absolute)
    by_axis = {c["name"]: c["axes"][1]["ticks"] for c in absolute}
    print(f"\nflat path, positions: {by_axis}")
    # Y, Z, A stand still: at least the minimum span (2 mm, 2 deg), not µm noise filling it
    for name in ("job-axis-Y", "job-axis-Z", "job-axis-A"):
        ticks = [_number(t) for t in by_axis[name]]
        assert ticks[-1] - ticks[0] >= MIN_SPAN_MM, (name, ticks)
    # the side view of the flat path: at least ±1 mm of Z, in plain mm (no "40µ")
    side = p.evaluate(
        "() => ({range: document.getElementById('plot-side')._fullLayout.yaxis.range, "
        "ticks: [...document.querySelectorAll('#plot-side .ytick text')].map(t => t.textContent)})"
    )
    print(f"side view Z: range {side['range']}, ticks {side['ticks']}")
    assert side["range"][1] - side["range"][0] >= MIN_SPAN_MM - 1e-9, side
    assert side["ticks"] and not any("µ" in t or "e" in t for t in side["ticks"]), side
    page.shot("job-flat")

    p.select_option("#axis-mode", "diff")
    diff = _axis_ticks(page, {"X": "µm", "Y": "µm", "Z": "µm", "A": "mdeg", "C": "mdeg"})
    _assert_readable(diff)
    print(f"flat path, differences: { {c['name']: c['axes'][1]['ticks'] for c in diff} }")

    # a pre-compensated job: several hundred µm of pre-compensation, read off several ticks
    job = _done_job(stack)
    _open_done_job(page, job["id"])
    p.select_option("#axis-mode", "diff")
    diff = _axis_ticks(page, {"X": "µm", "Y": "µm", "Z": "µm", "A": "mdeg", "C": "mdeg"})
    _assert_readable(diff)
    x = next(c for c in diff if c["name"] == "job-axis-X")
    print(
        f"s-curve {job['mode']}, X minus command: data {x['lo']:.1f} to {x['hi']:.1f} µm, "
        f"ticks {x['axes'][1]['ticks']}"
    )
    assert x["hi"] - x["lo"] > 100  # the pre-compensation is there to be read
    page.assert_clean()


@pytest.mark.e2e
def test_feeds_are_shown_in_mm_per_min(stack: Stack, page: Page) -> None:
    job = _done_job(stack)
    page.open("#/toolpaths")
    p = page.page
    row = p.locator("#toolpaths-table tbody tr", has_text="s-curve").first
    row.wait_for()
    headers = p.locator("#toolpaths-table thead th").all_inner_texts()
    feed_col = headers.index("feed (mm/min)")
    assert row.locator("td").nth(feed_col).inner_text() == S_CURVE_FEED_MM_PER_MIN
    assert "mm/s" not in p.locator("main").inner_text()
    _open_done_job(page, job["id"])
    feed = p.locator("#job-feed").inner_text()
    print(f"\njob page feed: {feed}")
    assert f"{S_CURVE_FEED_MM_PER_MIN} mm/min programmed" in feed
    assert "mm/min in the plan" in feed
    assert "mm/s" not in p.locator("main").inner_text()
    page.assert_clean()


@pytest.mark.e2e
def test_job_page_exports_csv_and_png(stack: Stack, page: Page) -> None:
    job = _done_job(stack)
    _open_done_job(page, job["id"])
    p = page.page
    samples = _csv_rows(page.download("[data-export=samples-csv]"))
    assert samples[0][:2] == ["nCycle", "fAxisAct_X"], samples[0]
    assert len(samples) - 1 == job["cycles_received"]
    assert all(len(r) == len(samples[0]) for r in samples)

    figures = _csv_rows(page.download("[data-file$='-figures.csv']"))
    assert figures[0][:2] == ["source", "TTP contour max (µm)"], figures[0]
    assert [r[0].split(" ")[0] for r in figures[1:]] == ["measured", "predicted", "controller"]
    measured = job["report"]["measured"]
    assert float(figures[1][1]) == measured["ttp_contour_max_um"]  # unrounded, not "28.73"
    limits = _csv_rows(page.download("[data-file$='-command-limits.csv']"))
    assert limits[0] == ["limit used (ratio)", "X", "Y", "Z", "A", "C"]
    assert len(limits) == 1 + 6 and limits[6][0] == "applied jerk"
    assert float(limits[6][5]) == job["report"]["command_limits"]["applied"]["jerk"]["C"]
    plotted = _csv_rows(page.download("[data-file$='-plotted.csv']"))
    count = int(p.locator("section.job").get_attribute("data-trace-samples") or 0)
    assert "ttp_contour_um" in plotted[0] and "C_measured_deg" in plotted[0]
    assert len(plotted) - 1 == min(count, 2000) and len(plotted[1]) == len(plotted[0])

    buttons = p.locator("[data-export=png]:visible")
    charts = [buttons.nth(i).get_attribute("data-chart") for i in range(buttons.count())]
    assert set(charts) >= {"plot-top", "plot-side", "job-contour", *POSITION_CHARTS}, charts
    sizes = {}
    for chart in charts:
        png = page.download(f"[data-export=png][data-chart='{chart}']")
        sizes[chart] = _png_size(png)
        assert min(sizes[chart]) > 100, (chart, sizes[chart])
        if chart in ("plot-side", "job-axis-X"):  # one of each library, to look at
            (ARTIFACTS / f"dashboard-export-{chart}.png").write_bytes(png)
    print(f"\nPNG sizes {sizes}; samples CSV {len(samples) - 1} rows x {len(samples[0])} columns")

    page.open("#/toolpaths")
    p.wait_for_function(
        f"() => [...document.querySelectorAll('#start-toolpath option')]"
        f".some(o => o.value === '{stack.toolpath_id}')"
    )
    p.select_option("#start-toolpath", stack.toolpath_id)
    p.select_option("#start-mode", "mpcc")
    p.locator("#plan-check").click()
    p.locator("#plan-predicted").wait_for(timeout=JOB_TIMEOUT_S * 1000)
    assert f"{S_CURVE_FEED_MM_PER_MIN} mm/min programmed" in p.locator("#plan-feed").inner_text()
    predicted = _csv_rows(page.download("[data-file$='-predicted.csv']"))
    assert predicted[0] == ["predicted", "none (interpolated commands)", "mpcc"], predicted[0]
    assert predicted[1][0] == "TTP contour max (µm)" and len(predicted) == 1 + 7
    # the same plan recipe as the finished job's: the same prediction, unrounded
    assert float(predicted[1][2]) == job["report"]["predicted"]["ttp_contour_max_um"]
    plan_limits = _csv_rows(page.download("#plan-summary [data-file$='-command-limits.csv']"))
    assert len(plan_limits) == 1 + 3 and plan_limits[1][0] == "planned velocity"
    page.assert_clean()


@pytest.mark.e2e
def test_machine_and_compare_charts_export_png(stack: Stack, page: Page) -> None:
    job = _done_job(stack)
    page.open("#/machine/m1")
    p = page.page
    p.wait_for_function("() => window.contourTwin.charts.has('live-contour')")
    for chart in ("live-contour", "live-fe-linear", "live-fe-rotary"):
        assert min(_png_size(page.download(f"[data-chart='{chart}']"))) > 100
    page.open(f"#/compare/{job['toolpath_id']}")
    p.wait_for_function(
        "() => window.contourTwin.charts.get('compare-ttp')?.data[0].length > 0", timeout=15_000
    )
    p.locator("#plot-compare-top .scatterlayer .trace").first.wait_for(timeout=15_000)
    for chart in ("compare-ttp", "compare-tori", "plot-compare-top"):
        assert min(_png_size(page.download(f"[data-chart='{chart}']"))) > 100
    figures = _csv_rows(page.download("[data-file$='-figures.csv']"))
    assert figures[0][:3] == ["job", "mode", "TTP max (µm)"] and len(figures) >= 2
    page.assert_clean()


# ---------------------------------------------------------------------------- fleet view
FLEET_ROWS_JS = """() => ({
    machines: [...document.querySelectorAll('#fleet-machines tbody tr')].map(tr => ({
        id: tr.dataset.machine, owner: tr.querySelector('.owner').textContent,
        state: tr.querySelector('.state').textContent,
        link: tr.querySelector('.badge').textContent})),
    replicas: [...document.querySelectorAll('#fleet-replicas tbody tr')].map(tr => ({
        id: tr.dataset.replica, alive: tr.querySelector('.badge').textContent})),
    served: document.getElementById('fleet-replica').textContent,
    polls: window.contourTwin.stats.fleet || 0,
    nodes: document.getElementsByTagName('*').length,
    t: performance.now()})"""


def _fleet_rows(page: Page) -> dict[str, Any]:
    rows: dict[str, Any] = page.page.evaluate(FLEET_ROWS_JS)
    return rows


@pytest.mark.e2e
def test_fleet_view_shows_the_single_server_owning_every_machine(stack: Stack, page: Page) -> None:
    """Single mode: the server is the fleet's one replica and owns m1; 10 Hz, no DOM growth."""
    doc = stack.api.get("/fleet").json()
    assert doc["mode"] == "single" and [m["machine_id"] for m in doc["machines"]] == ["m1"]
    me = doc["replica_id"]
    page.open("#/fleet")
    page.page.wait_for_function(
        "() => document.querySelector('#fleet-machines tr[data-machine=m1] .badge')"
        "?.textContent === 'live'",
        timeout=10_000,
    )
    first = _fleet_rows(page)
    page.page.wait_for_timeout(RATE_WINDOW_S * 1000)
    last = _fleet_rows(page)
    rate = (last["polls"] - first["polls"]) / ((last["t"] - first["t"]) / 1000)
    print(f"\nfleet view: {rate:.1f} updates/s; {last['machines']}; {last['replicas']}")
    page.shot("fleet-single")
    assert rate >= MIN_STATUS_PER_S, f"{rate:.1f} fleet updates per second"
    assert last["nodes"] == first["nodes"], "the fleet view grows its DOM while polling"
    assert last["served"] == me
    (m1,) = last["machines"]
    assert m1["id"] == "m1" and m1["owner"] == me and m1["link"] == "live"
    assert m1["state"] == stack.api.get("/machines/m1/status").json()["status"]["state"]
    assert last["replicas"] == [{"id": me, "alive": "alive"}]
    page.assert_clean()


@pytest.mark.e2e
def test_link_turns_stale_when_the_controller_stops(stack: Stack, page: Page) -> None:
    """Last: it stops the module's rt-controller."""
    page.open("#/machine/m1")
    page.page.wait_for_function("() => document.querySelector('#m-link').textContent === 'live'")
    stack.rt.stop()
    page.page.wait_for_function(
        "() => document.querySelector('section.machine').classList.contains('stale')",
        timeout=10_000,
    )
    assert "STALE" in page.page.locator("#m-link").inner_text()
    page.shot("machine-stale")
    page.assert_clean()


@dataclass
class FleetStack:
    """Two replicas (fleet mode, one PostgreSQL database) and two controllers."""

    replicas: dict[str, Child]
    origins: dict[str, str]
    machines: list[str]


def _start_rt(tmp: Path, bind: str) -> tuple[Child, dict[str, Any]]:
    port = free_port(bind)
    argv = [sys.executable, "-m", "rt_controller.main", "--machine", str(MACHINE)]
    argv += ["--plant", str(ROOT / "plants" / "mismatch.toml"), "--bind", bind, "--port", str(port)]
    env = dict(os.environ, RT_SCHED_PRIORITY="0", RT_SPIN_US="0", RT_PIN_CPU="false")
    child = Child("rt-controller", argv, env, tmp / f"rt-{bind}.log")
    config = {"machine_file": str(MACHINE), "ams_net_id": f"{bind}.1.1", "host": bind}
    return child, {**config, "tcp_port": port}


@pytest.fixture()
def fleet_stack(tmp_path: Path, postgres_url: str) -> Iterator[FleetStack]:
    _require_browser()
    from conftest import fresh_postgres_database

    url = fresh_postgres_database(postgres_url)
    children: list[Child] = []
    try:
        machines = []
        for i, bind in enumerate(("127.0.0.2", "127.0.0.3")):
            child, config = _start_rt(tmp_path, bind)
            children.append(child)
            machines.append({"id": f"f{i + 1}", **config})
        for child in children:
            child.wait_ready("rt-controller ready", 60)
        replicas, origins = {}, {}
        for name in ("replica-a", "replica-b"):
            port = free_port()
            env = {k: v for k, v in os.environ.items() if not k.startswith("TWIN_")}
            env.update(
                TWIN_FLEET="true", TWIN_REPLICA_ID=name, TWIN_DATABASE_URL=url,
                TWIN_MACHINES=json.dumps(machines),
            )  # fmt: skip
            argv = [sys.executable, "-m", "twin_server.main", "--port", str(port)]
            # The first replica migrates; the second starts on the migrated schema.
            argv += ["--migrate"] if name == "replica-a" else []
            twin = Child(name, argv, env, tmp_path / f"{name}.log")
            children.append(twin)
            twin.wait_ready("twin-server ready", 60)
            replicas[name] = twin
            origins[name] = f"http://127.0.0.1:{port}"
        yield FleetStack(replicas, origins, [m["id"] for m in machines])
    finally:
        for child in reversed(children):
            child.stop()  # SIGTERM to its PID, SIGKILL after 15 s


@pytest.mark.e2e
def test_fleet_view_shows_owners_and_the_takeover_after_a_replica_dies(
    fleet_stack: FleetStack, browser: Any
) -> None:
    """Two replicas: the page on either one shows every machine with the owner the database
    has; after one replica is killed, the other's page shows it dead and its machines taken."""
    deadline = time.monotonic() + 60
    contexts = []
    try:
        pages = {}
        for name, origin in fleet_stack.origins.items():
            context = browser.new_context(viewport={"width": 1300, "height": 800})
            contexts.append(context)
            pages[name] = Page(context.new_page(), origin)
            pages[name].open("#/fleet")
        # The owners settle once both replicas have shared the machines out: then each page
        # shows what the database says, read just before.
        while True:
            owner_of = {
                m["machine_id"]: m["owner_replica"]
                for m in httpx.get(
                    f"{fleet_stack.origins['replica-b']}/api/v1/fleet", timeout=10
                ).json()["machines"]
            }
            rows = {n: _fleet_rows(p) for n, p in pages.items()}
            shown = [{m["id"]: m["owner"] for m in r["machines"]} for r in rows.values()]
            if all(s == owner_of for s in shown):
                break
            assert time.monotonic() < deadline, f"pages {shown}, database {owner_of}"
            time.sleep(0.2)
        print(f"\nowners {owner_of}; pages {rows}")
        for name, r in rows.items():
            assert [m["id"] for m in r["machines"]] == fleet_stack.machines, name
            assert r["served"] == name
            assert all(m["link"] == "live" for m in r["machines"]), (name, r["machines"])
            assert {x["id"]: x["alive"] for x in r["replicas"]} == {
                "replica-a": "alive",
                "replica-b": "alive",
            }
        pages["replica-b"].shot("fleet-two-replicas")
        for p in pages.values():
            p.assert_clean()  # before one of the servers is killed under its page

        # Kill the owner of the first machine; the other replica's page must show the takeover.
        dead = str(owner_of[fleet_stack.machines[0]])
        alive = next(n for n in fleet_stack.replicas if n != dead)
        watcher = pages[alive]
        victim = fleet_stack.replicas[dead]
        victim.proc.kill()  # a crash: its leases run out instead of being released
        victim.proc.wait()
        watcher.page.wait_for_function(
            """([dead, alive]) => {
                const row = document.querySelector(`#fleet-replicas tr[data-replica="${dead}"]`);
                const owners = [...document.querySelectorAll('#fleet-machines tbody .owner')];
                // dead, or already pruned from the replicas table
                return (!row || row.querySelector('.badge').textContent === 'dead')
                    && owners.length > 0 && owners.every(o => o.textContent === alive);
            }""",
            arg=[dead, alive],
            timeout=30_000,
        )
        after = _fleet_rows(watcher)
        print(f"{dead} killed: {after['machines']}; {after['replicas']}")
        watcher.shot("fleet-takeover")
        watcher.assert_clean()
    finally:
        for context in contexts:
            context.close()
