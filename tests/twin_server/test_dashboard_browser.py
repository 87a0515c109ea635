"""The dashboard in real headless Chromium (Debian's, driven by Playwright) against a real
rt-controller and twin-server: live status rate and charts while a job runs, a malformed G-code
upload, a job started from the page and its comparison view, requests only to the twin server,
and the link turning stale when the controller stops. Screenshots go to tests/artifacts/.

Skipped when /usr/bin/chromium or playwright is missing, except with CI=true (then a failure):
``./scripts/install-browser`` and ``./scripts/bootstrap dev`` install them.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from twin_server.api.routers import dashboard
from twin_server.app import create_app
from twin_server.demo import Child, free_port
from twin_server.settings import load_settings

ROOT = Path(__file__).resolve().parents[2]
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
MALFORMED_GCODE = "G90 G21\nG01 X0 Y0 Z0 A0 C0 F3000\nG01 X10 Y0 Z0\nG01 X20 Y#1 Z0\nM30\n"
MALFORMED_LINE = 4
HIGH_K_CE = 3.0
JOB_TIMEOUT_S = 60.0
MIN_STATUS_PER_S = 9.0
RATE_WINDOW_S = 2.0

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

    def assert_clean(self) -> None:
        foreign = [u for u in self.urls if not u.startswith(self.origin + "/")]
        assert not foreign, f"requests beyond the twin server: {foreign}"
        assert self.urls, "no request recorded"
        assert not self.errors, f"page errors: {self.errors}"


@pytest.fixture()
def page(browser: Any, stack: Stack) -> Iterator[Page]:
    context = browser.new_context(viewport={"width": 1300, "height": 1000})
    p = Page(context.new_page(), stack.origin)
    yield p
    context.close()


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


def test_strip_chart_memory_stays_bounded_over_an_hour_of_updates(stack: Stack, page: Page) -> None:
    page.open("#/jobs")
    result = page.page.evaluate(SOAK_JS)
    assert result["most"] <= 400, result
    # the 30-s window at 10 Hz, one point before it, and up to 10 pushed since the last draw
    assert 290 <= result["kept"] <= 312, result
    page.assert_clean()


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
