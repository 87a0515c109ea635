// The dashboard's entry: hash routes to views; each view mounts into <main> and returns an
// unmount function that stops its timers and destroys its charts (nothing outlives its view).

import { get, setToken, token, errorText, el } from "./api.js";
import { librariesPresent, ensurePlotly, registry } from "./charts.js";
import { mountMachine } from "./machine.js";
import { mountJobs, mountJob } from "./jobs.js";
import { mountCompare } from "./compare.js";
import { mountToolpaths } from "./actions.js";
import { mountFleet } from "./fleet.js";

const main = document.getElementById("main");
const banner = document.getElementById("banner");
const ctx = { machines: [], stats: { status: 0, statusErrors: 0 } };
let unmount = null;

// For tests and debugging: live chart instances and counters (no data is kept here).
window.contourTwin = { charts: registry, stats: ctx.stats, view: null };

function showBanner(node) {
  banner.replaceChildren(node);
  banner.hidden = false;
}

const missingLibs = new Set();

function reportMissing(name) {
  missingLibs.add(name);
  const missing = [...missingLibs];
  showBanner(
    el(
      "p",
      {},
      `The charting libraries are not installed (${missing.join(", ")} missing from `,
      el("code", {}, "twin_server/dashboard/static/vendor/"),
      "). Run ",
      el("code", {}, "./scripts/build-dashboard"),
      " (or ",
      el("code", {}, "./scripts/bootstrap"),
      ") on the server machine; it needs Node.js and npm. Then reload this page. ",
      "Figures and actions work without them; charts are not drawn.",
    ),
  );
}

function checkLibraries() {
  ctx.libraries = librariesPresent();
  if (!ctx.libraries.uPlot) reportMissing("uPlot");
  // Views that draw paths call ctx.plotly() first; it resolves false when Plotly is missing.
  ctx.plotly = () =>
    ensurePlotly()
      .then(() => (ctx.libraries.Plotly = true))
      .catch(() => {
        reportMissing("Plotly");
        return false;
      });
}

const ROUTES = [
  [/^#\/machine(?:\/([^/]+))?$/, "machine", (m) => mountMachine(main, ctx, m[1] ? decodeURIComponent(m[1]) : null)],
  [/^#\/jobs$/, "jobs", () => mountJobs(main, ctx)],
  [/^#\/jobs\/([0-9a-f]+)$/, "job", (m) => mountJob(main, ctx, m[1])],
  [/^#\/compare(?:\/([0-9a-f]+))?$/, "compare", (m) => mountCompare(main, ctx, m[1] ?? null)],
  [/^#\/toolpaths$/, "toolpaths", () => mountToolpaths(main, ctx)],
  [/^#\/fleet$/, "fleet", () => mountFleet(main, ctx)],
];

function route() {
  const hash = location.hash || "#/machine";
  if (unmount) {
    try {
      unmount();
    } catch (e) {
      console.error(e);
    }
    unmount = null;
  }
  main.replaceChildren();
  for (const [re, name, mount] of ROUTES) {
    const m = hash.match(re);
    if (m) {
      window.contourTwin.view = name;
      for (const a of document.querySelectorAll("[data-nav]")) {
        const on = name.startsWith(a.dataset.nav) || (name === "job" && a.dataset.nav === "jobs");
        if (on) a.setAttribute("aria-current", "page");
        else a.removeAttribute("aria-current");
      }
      unmount = mount(m) || null;
      return;
    }
  }
  main.append(el("p", {}, "No such view. ", el("a", { href: "#/machine" }, "Machine view")));
}

async function start() {
  checkLibraries();
  const input = document.getElementById("api-token");
  input.value = token();
  input.addEventListener("change", () => setToken(input.value.trim()));
  try {
    ctx.machines = await get("/machines");
  } catch (err) {
    showBanner(el("p", {}, `Cannot read the machines: ${errorText(err)}`));
  }
  window.addEventListener("hashchange", route);
  route();
}

start();
