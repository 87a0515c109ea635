// Comparison of several jobs on one toolpath (the paper's Fig. 16 as a live page): contour error
// over time of each job on shared axes, the actual paths overlaid, and the headline figures with
// the reduction against the uncompensated run. New finished jobs appear as they complete.

import { get, errorText, el, numCell, shortId, modeLabel, localTime, toolpathNames, ViewLife } from "./api.js";
import { lineChart, joinTables, plot, plotlyPng, mmAxis, exaggerated, gainSelect, gainOf, COLORS } from "./charts.js";
import { exportBar, pngButton, tableCsvButton } from "./exports.js";

const REFRESH_MS = 3000;
const MAX_SHOWN = 6;
const TRACE_POINTS = 1500;

export function mountCompare(main, ctx, toolpathId) {
  const life = new ViewLife();
  const signal = life.signal;
  let timer = null;
  let names = new Map();
  let tp = toolpathId;
  let jobs = [];
  const chosen = new Set();
  const traces = new Map(); // job id -> trace (only for chosen jobs)
  let charts = [];
  let drawnKey = "";

  const select = el("select", { id: "compare-toolpath", onchange: (e) => (location.hash = `#/compare/${e.target.value}`) });
  const msg = el("p", { class: "msg", role: "status", id: "compare-msg" });
  const picks = el("fieldset", { id: "compare-jobs" }, el("legend", {}, `Jobs on this toolpath (finished; up to ${MAX_SHOWN} shown)`));
  const table = el("div", { id: "compare-figures" });
  const ttpBox = el("div", { class: "chart", id: "chart-compare-ttp" });
  const toriBox = el("div", { class: "chart", id: "chart-compare-tori" });
  const overlay = el("div", { class: "plotly", id: "plot-compare-top", role: "img", "aria-label": "top view of the actual paths of the compared jobs" });
  const gain = gainSelect("compare-gain", el);
  const file = (what, ext) => `compare-${shortId(tp)}-${what}.${ext}`;
  const chartPng = (name, what) =>
    pngButton(
      () => {
        const c = charts.find((x) => x.name === name);
        if (!c) throw new Error("the chart is not drawn yet");
        return c.png();
      },
      file(name.replace("compare-", ""), "png"),
      what,
      name,
    );
  main.append(
    el(
      "section",
      { class: "view compare", "aria-labelledby": "compare-h" },
      el("h2", { id: "compare-h" }, "Compare jobs on one toolpath"),
      el("p", {}, el("label", { for: "compare-toolpath" }, "Toolpath "), select),
      msg,
      picks,
      table,
      exportBar(tableCsvButton(() => table.querySelector("table"), file("figures", "csv"), "the compared figures")),
      ttpBox,
      exportBar(chartPng("compare-ttp", "the TTP contour error chart")),
      toriBox,
      exportBar(chartPng("compare-tori", "the TORI contour error chart")),
      el("h3", {}, "Actual tool-tip paths, top view"),
      el("p", { class: "controls" }, el("label", { for: "compare-gain" }, "Contour deviation drawn "), gain),
      overlay,
      exportBar(pngButton(() => plotlyPng(overlay), file("top-view", "png"), "the top view", "plot-compare-top")),
    ),
  );

  function label(j) {
    return `${modeLabel(j)} · ${shortId(j.id)}`;
  }

  let picksKey = null;
  function renderPicks() {
    const done = jobs.filter((j) => j.state === "done");
    const key = done.map((j) => j.id).join(",");
    if (key === picksKey) return; // keep the checkboxes (and keyboard focus) as they are
    picksKey = key;
    const rows = done.map((j) =>
      el(
        "label",
        { class: "pick" },
        el("input", {
          type: "checkbox",
          value: j.id,
          checked: chosen.has(j.id),
          onchange: (e) => {
            if (e.target.checked) chosen.add(j.id);
            else chosen.delete(j.id);
            update();
          },
        }),
        ` ${label(j)} (${localTime(j.finished_at)})`,
      ),
    );
    picks.replaceChildren(picks.firstChild, ...(rows.length ? rows : [el("p", {}, "No finished job on this toolpath yet.")]));
  }

  function renderTable(shown) {
    const base = shown.find((j) => j.mode === "none")?.report?.measured;
    const red = (v, b) => {
      const pct = b && v !== undefined ? 100 * (1 - v / b) : null;
      return el("td", { class: "num", "data-value": pct }, pct === null ? "–" : `${pct.toFixed(1)} %`);
    };
    table.replaceChildren(
      el(
        "table",
        { class: "list" },
        el("caption", {}, "Measured contour error (twin evaluation of the stored samples); reduction against the uncompensated job"),
        el(
          "thead",
          {},
          el("tr", {}, ...["job", "mode", "TTP max (µm)", "TTP mean (µm)", "TORI max (mrad)", "TORI mean (mrad)", "TTP max reduction (%)", "TTP mean reduction (%)", "oscillating"].map((h) => el("th", { scope: "col" }, h))),
        ),
        el(
          "tbody",
          {},
          ...shown.map((j) => {
            const m = j.report?.measured ?? {};
            return el(
              "tr",
              {},
              el("td", {}, el("a", { href: `#/jobs/${j.id}` }, shortId(j.id))),
              el("td", {}, modeLabel(j)),
              numCell(m.ttp_contour_max_um, 2),
              numCell(m.ttp_contour_mean_um, 2),
              numCell(m.tori_contour_max_mrad, 4),
              numCell(m.tori_contour_mean_mrad, 4),
              j.mode === "none" ? el("td", { class: "num" }, "–") : red(m.ttp_contour_max_um, base?.ttp_contour_max_um),
              j.mode === "none" ? el("td", { class: "num" }, "–") : red(m.ttp_contour_mean_um, base?.ttp_contour_mean_um),
              el("td", {}, m.oscillating ? "yes" : "no"),
            );
          }),
        ),
      ),
    );
  }

  async function draw(shown) {
    const key = shown.map((j) => j.id).join(",") + `|${gain.value}`;
    if (key === drawnKey) return;
    drawnKey = key;
    for (const c of charts) c.destroy();
    charts = [];
    const withData = shown.filter((j) => traces.get(j.id)?.count);
    if (!withData.length) return;
    if (ctx.libraries?.uPlot) {
      for (const [box, name, field, unit, digits, title] of [
        [ttpBox, "compare-ttp", "ttp_contour_um", "µm", 2, "TTP contour error over time"],
        [toriBox, "compare-tori", "tori_contour_mrad", "mrad", 4, "TORI contour error over time"],
      ]) {
        const joined = joinTables(withData.map((j) => [traces.get(j.id).t_s, traces.get(j.id)[field]]));
        const chart = lineChart(box, name, {
          title,
          xLabel: "job time (s)",
          x: joined[0],
          series: withData.map((j, n) => ({ label: label(j), unit, digits, scale: "y", color: COLORS[n % COLORS.length], data: joined[n + 1] })),
          scales: { y: { label: `${field.startsWith("ttp") ? "TTP" : "TORI"} contour error (${unit})`, fromZero: true } },
          height: 260,
        });
        charts.push({ ...chart, name });
      }
    }
    if ((await ctx.plotly()) && !life.stopped) {
      const g = gainOf(gain, withData.map((j) => traces.get(j.id)));
      const first = traces.get(withData[0].id);
      const data = [{ type: "scatter", mode: "lines", x: first.tip_ref_mm[0], y: first.tip_ref_mm[1], name: "planned", line: { color: "#777", width: 1 } }];
      withData.forEach((j, n) => {
        const ex = exaggerated(traces.get(j.id), g);
        data.push({ type: "scatter", mode: "lines", x: ex[0], y: ex[1], name: label(j), line: { color: COLORS[n % COLORS.length], width: 1.5 } });
      });
      plot(overlay, data, {
        height: 460,
        title: { text: `Top view, contour deviation drawn × ${g}` },
        xaxis: mmAxis("X (mm)", data.map((d) => d.x)),
        yaxis: { ...mmAxis("Y (mm)", data.map((d) => d.y)), scaleanchor: "x" },
        legend: { orientation: "h", y: -0.2 },
      });
    }
  }

  async function update() {
    const shown = jobs.filter((j) => chosen.has(j.id));
    for (const id of [...traces.keys()]) if (!chosen.has(id)) traces.delete(id);
    for (const j of shown) {
      if (!traces.has(j.id)) traces.set(j.id, await get(`/jobs/${j.id}/trace?max_points=${TRACE_POINTS}`, { signal }));
      if (life.stopped) return;
    }
    renderTable(shown);
    await draw(shown);
  }

  async function refresh() {
    life.cancel(timer);
    try {
      const all = await get("/jobs?limit=1000", { signal });
      if (life.stopped) return;
      if (!tp) tp = all.find((j) => j.state === "done" && j.toolpath_id)?.toolpath_id ?? null;
      const ids = new Set(all.map((j) => j.toolpath_id).filter(Boolean));
      if (tp) ids.add(tp);
      const want = [...ids];
      if (select.options.length !== want.length) {
        select.replaceChildren(...want.map((id) => el("option", { value: id, selected: id === tp }, names.get(id) ?? shortId(id))));
      }
      if (!tp) {
        msg.textContent = "No job has run yet: start one from “Toolpaths & start”.";
      } else {
        const before = new Set(jobs.filter((j) => j.state === "done").map((j) => j.id));
        jobs = all.filter((j) => j.toolpath_id === tp);
        for (const j of jobs) {
          if (j.state === "done" && !before.has(j.id) && chosen.size < MAX_SHOWN) chosen.add(j.id);
        }
        renderPicks();
        await update();
        msg.textContent = "";
      }
    } catch (err) {
      if (!life.quiet(err)) msg.textContent = errorText(err);
    }
    if (!life.stopped) timer = life.later(refresh, REFRESH_MS);
  }

  gain.addEventListener("change", () => draw(jobs.filter((j) => chosen.has(j.id))));
  toolpathNames(signal).then((n) => {
    names = n;
    refresh();
  });
  return () => {
    life.stop();
    for (const c of charts) c.destroy();
    if (window.Plotly) window.Plotly.purge(overlay);
  };
}
