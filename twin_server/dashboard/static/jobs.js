// Jobs view (list with headline figures) and the job page: planned vs actual tool-tip path
// (top and side view, 3-D with WebGL), contour error along the path and over time, and per
// axis the command, pre-compensated command, applied command and measured position.

import { API, get, post, errorText, el, fmt, fmtFeed, numCell, shortId, modeLabel, localTime, TERMINAL, limitTable, toolpathNames, toolpathsById, ViewLife } from "./api.js";
import { lineChart, plot, plotlyPng, mmAxis, webglAvailable, exaggerated, gainSelect, gainOf } from "./charts.js";
import { exportBar, pngButton, rowsCsvButton, samplesCsvLinks, tableCsvButton } from "./exports.js";

const LIST_REFRESH_MS = 2000;
const JOB_REFRESH_MS = 1000;
const TRACE_REFRESH_MS = 2000;
const TRACE_POINTS = 2000;
const PLANNED_POINTS = 2000;
const ROLE_COLORS = { command: "#8c959f", precomp: "#8250df", applied: "#bc4c00", measured: "#0969da" };

/** `chart` once drawn; an export before the first trace arrives says so. */
function drawn(chart) {
  if (!chart) throw new Error("the chart is not drawn yet");
  return chart;
}

function stateBadge(state) {
  const cls = state === "done" ? "ok" : state === "failed" ? "bad" : state === "cancelled" ? "warn" : "busy";
  return el("span", { class: `badge ${cls}`, "data-state": state }, state);
}

// ---------------------------------------------------------------------------- list
export function mountJobs(main, ctx) {
  const life = new ViewLife();
  let timer = null;
  let names = new Map();
  const tbody = el("tbody");
  const msg = el("p", { class: "msg", role: "status" });
  const filter = el("select", { id: "jobs-filter", onchange: () => refresh() }, el("option", { value: "" }, "all toolpaths"));
  const section = el(
    "section",
    { class: "view jobs", "aria-labelledby": "jobs-h" },
    el("h2", { id: "jobs-h" }, "Jobs"),
    el("p", {}, el("label", { for: "jobs-filter" }, "Toolpath "), filter, " ", el("a", { href: "#/toolpaths" }, "Upload a toolpath or start a job")),
    msg,
    el(
      "table",
      { class: "list", id: "jobs-table" },
      el("caption", {}, "Jobs, newest first; contour errors measured from the stored samples"),
      el(
        "thead",
        {},
        el(
          "tr",
          {},
          ...["created", "job", "toolpath", "machine", "mode", "state", "progress (%)", "TTP max (µm)", "TTP mean (µm)", "TORI max (mrad)", "overruns", "duration (s)", "compare"].map((h) =>
            el("th", { scope: "col" }, h),
          ),
        ),
      ),
      tbody,
    ),
  );
  main.append(section);

  async function refresh() {
    life.cancel(timer);
    try {
      const jobs = await get("/jobs?limit=200", { signal: life.signal });
      if (life.stopped) return;
      const want = filter.value;
      const rows = jobs
        .filter((j) => !want || j.toolpath_id === want)
        .map((j) => {
          const m = j.report?.measured;
          return el(
            "tr",
            { "data-job": j.id },
            el("td", {}, localTime(j.created_at)),
            el("td", {}, el("a", { href: `#/jobs/${j.id}` }, shortId(j.id))),
            el("td", {}, names.get(j.toolpath_id) ?? shortId(j.toolpath_id)),
            el("td", {}, j.machine_id),
            el("td", {}, modeLabel(j)),
            el("td", {}, stateBadge(j.state)),
            el("td", { class: "num" }, fmt(j.progress_pct, 1)),
            el("td", { class: "num" }, fmt(m?.ttp_contour_max_um, 2)),
            el("td", { class: "num" }, fmt(m?.ttp_contour_mean_um, 2)),
            el("td", { class: "num" }, fmt(m?.tori_contour_max_mrad, 4)),
            el("td", { class: "num" }, fmt(j.report?.overruns, 0)),
            el("td", { class: "num" }, fmt(j.report?.duration_s, 2)),
            el("td", {}, j.toolpath_id ? el("a", { href: `#/compare/${j.toolpath_id}` }, "compare") : "–"),
          );
        });
      tbody.replaceChildren(...rows);
      if (!rows.length) tbody.append(el("tr", {}, el("td", { colspan: 13 }, "No jobs yet.")));
      const seen = new Set(jobs.map((j) => j.toolpath_id).filter(Boolean));
      const have = new Set([...filter.options].map((o) => o.value));
      for (const t of seen) if (!have.has(t)) filter.append(el("option", { value: t }, names.get(t) ?? shortId(t)));
      msg.textContent = "";
    } catch (err) {
      if (!life.quiet(err)) msg.textContent = errorText(err);
    }
    if (!life.stopped) timer = life.later(refresh, LIST_REFRESH_MS);
  }

  toolpathNames(life.signal).then((n) => {
    names = n;
    refresh();
  });
  return () => life.stop();
}

// ---------------------------------------------------------------------------- job page
function figuresTable(report) {
  const cols = [
    ["ttp_contour_max_um", "TTP contour max (µm)", 2],
    ["ttp_contour_mean_um", "TTP contour mean (µm)", 2],
    ["tori_contour_max_mrad", "TORI contour max (mrad)", 4],
    ["tori_contour_mean_mrad", "TORI contour mean (mrad)", 4],
    ["ttp_tracking_max_mm", "TTP tracking max (mm)", 4],
    ["mean_iterations", "foot-point iterations (mean)", 2],
  ];
  const rows = [
    ["measured (twin evaluation of the samples)", report?.measured],
    ["predicted by the twin (plan)", report?.predicted],
    ["controller estimate (online)", report?.controller_estimate],
  ];
  return el(
    "table",
    { class: "list figures", id: "job-figures" },
    el("caption", {}, "Headline figures"),
    el("thead", {}, el("tr", {}, el("th", { scope: "col" }, "source"), ...cols.map(([, h]) => el("th", { scope: "col" }, h)), el("th", { scope: "col" }, "oscillating"))),
    el(
      "tbody",
      {},
      ...rows.map(([label, r]) =>
        el(
          "tr",
          {},
          el("th", { scope: "row" }, label),
          ...cols.map(([k, , d]) => numCell(r?.[k], d)),
          el("td", {}, r && "oscillating" in r ? (r.oscillating ? "yes" : "no") : "–"),
        ),
      ),
    ),
  );
}

export function mountJob(main, ctx, jobId) {
  const life = new ViewLife();
  const signal = life.signal;
  let job = null;
  let plan = null;
  let planned = null;
  let trace = null;
  let traceMs = 0;
  let axisCharts = [];
  let contourChart = null;

  const badge = el("span", { id: "job-state" }, "…");
  const head = el("h2", { id: "job-h" }, `Job ${shortId(jobId)} `, badge);
  const cancel = el("button", { type: "button", id: "job-cancel", hidden: true }, "Cancel job");
  const msg = el("p", { class: "msg", role: "status", id: "job-msg" });
  const info = el("dl", { class: "info", id: "job-info" });
  const warnings = el("div", { id: "job-warnings", role: "alert" });
  const figures = el("div", { id: "job-figures-box" });
  const gain = gainSelect("path-gain", el);
  const show3d = el("input", { type: "checkbox", id: "path-3d", disabled: !webglAvailable() });
  const diffMode = el("select", { id: "axis-mode" }, el("option", { value: "abs" }, "positions (mm, deg)"), el("option", { value: "diff" }, "minus the interpolated command (µm, mdeg)"));
  const top = el("div", { class: "plotly", id: "plot-top", role: "img", "aria-label": "top view of planned and actual tool-tip path" });
  const side = el("div", { class: "plotly", id: "plot-side", role: "img", "aria-label": "side view of planned and actual tool-tip path" });
  const view3d = el("div", { class: "plotly", id: "plot-3d", role: "img", "aria-label": "3-D view of the tool-tip path" });
  const contourBox = el("div", { class: "chart", id: "chart-job-contour" });
  const axesBox = el("div", { class: "axis-charts", id: "job-axis-charts" });
  const pathNote = el("p", { class: "small", id: "path-note" });
  const short = shortId(jobId);
  const dataExports = el("div", { class: "export", id: "job-exports" });
  const plotlyButton = (node, name, what) => pngButton(() => plotlyPng(node), `job-${short}-${name}.png`, what, node.id);
  const view3dBox = el("div", { hidden: true }, view3d, exportBar(plotlyButton(view3d, "3d-view", "the 3-D view")));

  const section = el(
    "section",
    { class: "view job", "aria-labelledby": "job-h" },
    head,
    el("p", {}, el("a", { href: "#/jobs" }, "← all jobs"), " ", cancel),
    msg,
    info,
    warnings,
    figures,
    el("h3", {}, "Data"),
    dataExports,
    el("h3", {}, "Tool-tip path: planned vs actual, coloured by TTP contour error"),
    el(
      "p",
      { class: "controls" },
      el("label", { for: "path-gain" }, "Contour deviation of the actual path drawn "),
      gain,
      " ",
      el("label", { for: "path-3d" }, show3d, " 3-D view", webglAvailable() ? "" : " (needs WebGL, not available here)"),
    ),
    pathNote,
    el(
      "div",
      { class: "two" },
      el("div", {}, top, exportBar(plotlyButton(top, "top-view", "the top view"))),
      el("div", {}, side, exportBar(plotlyButton(side, "side-view", "the side view"))),
    ),
    view3dBox,
    el("h3", {}, "Contour error over time"),
    contourBox,
    exportBar(pngButton(() => drawn(contourChart).png(), `job-${short}-contour-error.png`, "the contour error chart", "job-contour")),
    el("h3", {}, "Axes: command, pre-compensated command, applied command, measured"),
    el("p", { class: "controls" }, el("label", { for: "axis-mode" }, "Show "), diffMode),
    axesBox,
  );
  main.append(section);

  function feedText(tp) {
    const programmed = tp?.summary?.feed_mm_per_s;
    const peak = plan?.result?.interpolation?.tip_feed_max_mm_per_s;
    const parts = [];
    if (programmed !== undefined) parts.push(`${fmtFeed(programmed)} programmed`);
    if (peak !== undefined) parts.push(`tool-tip feed up to ${fmtFeed(peak)} in the plan`);
    return parts.length ? parts.join(" · ") : "–";
  }

  function renderInfo(tps) {
    const row = (k, v) => [el("dt", {}, k), el("dd", {}, v)];
    const tp = tps.get(job.toolpath_id);
    badge.replaceChildren(stateBadge(job.state));
    info.replaceChildren(
      ...row("toolpath", job.toolpath_id ? el("a", { href: `#/compare/${job.toolpath_id}` }, `${tp?.name ?? shortId(job.toolpath_id)} (compare jobs)`) : "–"),
      ...row("machine", el("a", { href: `#/machine/${job.machine_id}` }, job.machine_id)),
      ...row("mode", modeLabel(job)),
      ...row("feed", el("span", { id: "job-feed" }, feedText(tp))),
      ...row("plan", job.plan_id ? `${shortId(job.plan_id)}${job.model_version_id ? ` (model version ${job.model_version_id})` : ""}` : "–"),
      ...row("progress", `${fmt(job.progress_pct, 1, "%")} · ${job.cycles_received ?? 0} of ${job.cycles_planned ?? "?"} cycles received`),
      ...row("gaps (cycles)", job.gaps?.length ? JSON.stringify(job.gaps) : "none"),
      ...row("created", localTime(job.created_at)),
      ...row("started", localTime(job.started_at)),
      ...row("finished", localTime(job.finished_at)),
      ...row("duration", fmt(job.report?.duration_s, 3, "s")),
      ...row("overruns", fmt(job.report?.overruns, 0)),
      ...(job.error ? row("error", job.error) : []),
    );
    cancel.hidden = TERMINAL.has(job.state);
    if (job.report) {
      const lim = job.report.command_limits;
      const table = figuresTable(job.report);
      const limits = lim
        ? limitTable("job-limits", "Command limits: peak use per axis (> 1 exceeds the limit)", [
            ["planned", lim.planned],
            ["applied", lim.applied],
          ])
        : null;
      figures.replaceChildren(
        table,
        exportBar(tableCsvButton(table, `job-${short}-figures.csv`, "the headline figures")),
        ...(limits ? [limits, exportBar(tableCsvButton(limits, `job-${short}-command-limits.csv`, "the command-limit use"))] : []),
      );
    }
    renderExports();
  }

  let exportsKey = "";
  function renderExports() {
    const cycles = Math.max(job.cycles_planned ?? 0, job.cycles_received ?? 0);
    const key = `${cycles}|${Boolean(trace?.count)}`;
    if (key === exportsKey) return; // keep the links (and keyboard focus) as they are
    exportsKey = key;
    const items = [];
    if (cycles > 0) {
      items.push(...samplesCsvLinks(API, jobId, cycles), el("span", { class: "small" }, " every stored cycle, all ST_TwinSample members, SI units (m, rad, s) "));
    }
    if (trace?.count) {
      items.push(rowsCsvButton(traceRows, `job-${short}-plotted.csv`, "the plotted data", "Plotted data CSV"), el("span", { class: "small" }, " the plotted points: tool tip, contour error and axes in mm, deg, µm, mrad"));
    }
    dataExports.replaceChildren(...(items.length ? items : [el("span", { class: "small" }, "No samples yet.")]));
  }

  /** The plotted trace as rows (header first): job time, cycle, tool tip (reference, actual,
   *  foot point), contour error and per axis the four commands and positions. */
  function traceRows() {
    const t = trace;
    const xyz = ["X", "Y", "Z"];
    const header = ["t_s", "cycle"];
    const cols = [t.t_s, t.cycle];
    for (const [key, name] of [["tip_ref_mm", "ref"], ["tip_act_mm", "act"], ["tip_foot_mm", "foot"]]) {
      xyz.forEach((a, k) => {
        header.push(`tip_${name}_${a}_mm`);
        cols.push(t[key][k]);
      });
    }
    header.push("ttp_contour_um", "tori_contour_mrad");
    cols.push(t.ttp_contour_um, t.tori_contour_mrad);
    for (const a of t.axes) {
      for (const k of ["command", "precomp", "applied", "actual"]) {
        header.push(`${a.name}_${k === "actual" ? "measured" : k}_${a.unit}`);
        cols.push(a[k]);
      }
    }
    const rows = [header];
    for (let n = 0; n < t.count; n++) rows.push(cols.map((c) => c[n]));
    return rows;
  }

  function renderWarnings() {
    const items = [];
    const r = plan?.result;
    if (r) {
      for (const w of r.warnings) items.push(el("li", { class: "warn" }, w));
      const gains = Object.entries(r.critical_k_ce);
      const [axis, kmin] = gains.reduce((a, b) => (b[1] < a[1] ? b : a));
      items.push(el("li", {}, `critical K_ce (online feedback becomes unstable): smallest ${kmin.toFixed(4)} on axis ${axis}; all: ${gains.map(([a, k]) => `${a} ${k.toFixed(3)}`).join(", ")}`));
    }
    warnings.replaceChildren(items.length ? el("ul", {}, ...items) : "");
  }

  function pathTraces(axes2, g) {
    const [i, j] = axes2;
    const ex = exaggerated(trace, g);
    const p = planned ?? trace.tip_ref_mm;
    const names = ["X", "Y", "Z"];
    return [
      { type: "scatter", mode: "lines", x: p[i], y: p[j], name: "planned (reference)", line: { color: "#777", width: 1 }, hoverinfo: "skip" },
      {
        type: "scatter",
        mode: "markers",
        x: ex[i],
        y: ex[j],
        name: `actual (deviation × ${g})`,
        marker: { size: 4, color: trace.ttp_contour_um, colorscale: "Viridis", showscale: true, colorbar: { title: { text: "TTP (µm)" } } },
        customdata: trace.t_s,
        hovertemplate: `${names[i]} %{x:.4f} mm<br>${names[j]} %{y:.4f} mm<br>TTP %{marker.color:.2f} µm<br>t %{customdata:.3f} s<extra></extra>`,
      },
    ];
  }

  async function drawPaths() {
    if (!trace?.count || !(await ctx.plotly()) || life.stopped) return;
    const common = { height: 420, legend: { orientation: "h", y: -0.2 } };
    const g = gainOf(gain, [trace]);
    const ex = exaggerated(trace, g);
    const p = planned ?? trace.tip_ref_mm;
    const axis = (k, title) => mmAxis(title, [p[k], ex[k]]);
    plot(top, pathTraces([0, 1], g), { ...common, title: { text: "Top view (X–Y)" }, xaxis: axis(0, "X (mm)"), yaxis: { ...axis(1, "Y (mm)"), scaleanchor: "x" } });
    plot(side, pathTraces([0, 2], g), { ...common, title: { text: "Side view (X–Z)" }, xaxis: axis(0, "X (mm)"), yaxis: axis(2, "Z (mm)") });
    pathNote.textContent = `${trace.count} of ${trace.samples} samples (one in ${trace.every}). The actual path is drawn with its contour deviation (from the nearest point of the reference path) × ${g}, so that µm errors show at mm scale.`;
    view3dBox.hidden = !show3d.checked;
    if (show3d.checked) {
      plot(
        view3d,
        [
          { type: "scatter3d", mode: "lines", x: p[0], y: p[1], z: p[2], name: "planned", line: { color: "#777", width: 2 } },
          { type: "scatter3d", mode: "lines", x: ex[0], y: ex[1], z: ex[2], name: `actual (× ${g})`, line: { color: trace.ttp_contour_um, colorscale: "Viridis", width: 5, showscale: true, colorbar: { title: { text: "TTP (µm)" } } } },
        ],
        { height: 520, title: { text: "3-D" }, legend: { orientation: "h", y: -0.05 }, scene: { xaxis: { title: { text: "X (mm)" } }, yaxis: { title: { text: "Y (mm)" } }, zaxis: { title: { text: "Z (mm)" } }, aspectmode: "data" } },
      );
    }
  }

  function drawContour() {
    if (!trace?.count || !ctx.libraries?.uPlot) return;
    const ys = [trace.ttp_contour_um, trace.tori_contour_mrad];
    if (contourChart) return contourChart.setData(trace.t_s, ys);
    contourChart = lineChart(contourBox, "job-contour", {
      title: "TTP and TORI contour error (twin evaluation of the measured axes)",
      xLabel: "job time (s)",
      x: trace.t_s,
      series: [
        { label: "TTP", unit: "µm", digits: 2, scale: "um", color: "#d1242f", data: ys[0] },
        { label: "TORI", unit: "mrad", digits: 4, scale: "mrad", color: "#1f6feb", data: ys[1] },
      ],
      scales: { um: { label: "TTP contour error (µm)", fromZero: true }, mrad: { label: "TORI contour error (mrad)", side: 1, fromZero: true } },
    });
  }

  function axisSeries(a) {
    const diff = diffMode.value === "diff";
    const unit = diff ? (a.unit === "mm" ? "µm" : "mdeg") : a.unit;
    const k = 1000; // mm -> µm, deg -> mdeg
    const rel = (arr) => (diff ? arr.map((v, n) => (v - a.command[n]) * k) : arr);
    const digits = diff ? 2 : 4;
    const list = [
      ["applied", a.applied, ROLE_COLORS.applied, [2, 3]],
      ["pre-compensated", a.precomp, ROLE_COLORS.precomp, [7, 3]],
      ["measured", a.actual, ROLE_COLORS.measured, undefined],
    ];
    if (!diff) list.unshift(["command", a.command, ROLE_COLORS.command, undefined]);
    return { unit, series: list.map(([label, data, color, dash]) => ({ label, unit, digits, scale: "y", color, dash, data: rel(data) })) };
  }

  function drawAxes(rebuild) {
    if (!trace?.count || !ctx.libraries?.uPlot) return;
    if (rebuild) {
      for (const c of axisCharts) c.destroy();
      axisCharts = [];
      axesBox.replaceChildren();
    }
    trace.axes.forEach((a, n) => {
      const { unit, series } = axisSeries(a);
      if (axisCharts[n]) return axisCharts[n].setData(trace.t_s, series.map((s) => s.data));
      const box = el("div", { class: "chart", id: `chart-axis-${a.name}` });
      const name = `job-axis-${a.name}`;
      axesBox.append(box, exportBar(pngButton(() => drawn(axisCharts[n]).png(), `job-${short}-axis-${a.name}.png`, `the axis ${a.name} chart`, name)));
      axisCharts[n] = lineChart(box, name, {
        title: `Axis ${a.name}`,
        xLabel: "job time (s)",
        x: trace.t_s,
        series,
        scales: { y: { label: `${a.name} (${unit})`, unit } },
        height: 220,
      });
    });
  }

  function redrawAll(rebuildAxes = false) {
    drawPaths();
    drawContour();
    drawAxes(rebuildAxes);
  }

  async function loadPlanned() {
    if (planned || !job?.plan_id || !plan || plan.state !== "done") return;
    const every = Math.max(1, Math.ceil((plan.cycles_total || 1) / PLANNED_POINTS));
    const r = await get(`/plans/${job.plan_id}/commands?every=${every}&fields=fTipRef`, { signal });
    const tips = r.data.fTipRef;
    planned = [0, 1, 2].map((k) => tips.map((p) => p[k] * 1000));
  }

  let tps = new Map();
  async function refresh() {
    try {
      job = await get(`/jobs/${jobId}`, { signal });
      if (life.stopped) return;
      renderInfo(tps);
      if (job.plan_id && (!plan || plan.state !== "done" || plan.id !== job.plan_id)) {
        plan = await get(`/plans/${job.plan_id}`, { signal });
        renderWarnings();
        renderInfo(tps); // the plan's feed
      }
      await loadPlanned();
      const terminal = TERMINAL.has(job.state);
      // a long job's trace costs the server a contour evaluation of every sample: refresh it
      // less often as it grows (0.1 ms per sample, at least every TRACE_REFRESH_MS)
      const every = Math.max(TRACE_REFRESH_MS, 0.1 * (trace?.samples ?? 0));
      const due = performance.now() - traceMs > every;
      if (plan?.state === "done" && (due || (terminal && trace?.state !== job.state))) {
        traceMs = performance.now();
        trace = await get(`/jobs/${jobId}/trace?max_points=${TRACE_POINTS}`, { signal });
        if (life.stopped) return;
        redrawAll();
        renderExports();
        section.dataset.traceState = trace.state; // what the plots show, for tests
        section.dataset.traceSamples = String(trace.samples ?? 0);
      }
      msg.textContent = "";
      const settled = terminal && (plan?.state !== "done" || trace?.state === job.state);
      if (!settled) life.later(refresh, JOB_REFRESH_MS);
    } catch (err) {
      if (life.quiet(err)) return;
      msg.textContent = errorText(err);
      if (err?.status !== 404) life.later(refresh, 3 * JOB_REFRESH_MS);
    }
  }

  gain.addEventListener("change", () => drawPaths());
  show3d.addEventListener("change", () => {
    if (!show3d.checked && window.Plotly) window.Plotly.purge(view3d);
    drawPaths();
  });
  diffMode.addEventListener("change", () => drawAxes(true));
  cancel.addEventListener("click", async () => {
    cancel.disabled = true;
    try {
      const j = await post(`/jobs/${jobId}/cancel`);
      msg.textContent = `cancel requested (${j.state})`;
    } catch (err) {
      msg.textContent = `cancel: ${errorText(err)}`;
    } finally {
      cancel.disabled = false;
    }
  });

  toolpathsById(signal).then((t) => {
    tps = t;
    refresh();
  });
  return () => {
    life.stop();
    contourChart?.destroy();
    for (const c of axisCharts) c.destroy();
    if (window.Plotly) for (const p of [top, side, view3d]) window.Plotly.purge(p);
  };
}
