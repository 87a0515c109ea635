// Actions: upload a toolpath (JSON form or G-code; an error is shown at its line or field, with
// the offending lines of the file), check a plan (predicted figures, the critical-gain warning
// for K_ce), start a job with a compensation mode and K_ce.

import { get, post, errorText, ApiError, el, fmt, fmtFeed, numCell, feedMmPerMin, shortId, localTime, limitTable, ViewLife } from "./api.js";
import { exportBar, tableCsvButton } from "./exports.js";

const PLAN_POLL_MS = 400;
const EXCERPT_LINES = 3; // lines shown around an offending G-code line

function lineOf(where) {
  const m = /^line (\d+)$/.exec(where ?? "");
  return m ? Number(m[1]) : null;
}

/** The lines around `line` (1-based) of `text`, the offending one marked. */
function excerpt(text, line) {
  const lines = text.split(/\r?\n/);
  const first = Math.max(1, line - EXCERPT_LINES);
  const last = Math.min(lines.length, line + EXCERPT_LINES);
  const items = [];
  for (let n = first; n <= last; n++) {
    const bad = n === line;
    items.push(el("li", { class: bad ? "bad" : null, "aria-current": bad ? "true" : null, value: n }, el("code", {}, lines[n - 1] || " ")));
  }
  return el("ol", { class: "excerpt", start: first, "aria-label": `file lines ${first} to ${last}` }, ...items);
}

export function mountToolpaths(main, ctx) {
  const life = new ViewLife();
  const signal = life.signal;
  let toolpaths = [];
  let checked = null; // {plan, toolpathId, mpcc, kce}

  // ------------------------------------------------------------------ upload
  const file = el("input", { type: "file", id: "upload-file", name: "file", accept: ".json,.nc,.ngc,.gcode,.tap,.cnc,.mpf,.txt", required: true });
  const uname = el("input", { type: "text", id: "upload-name", maxlength: 100, placeholder: "from the file" });
  const uploadBtn = el("button", { type: "submit", id: "upload-submit" }, "Upload");
  const uploadResult = el("div", { id: "upload-result", "aria-live": "assertive" });
  const uploadForm = el(
    "form",
    { id: "upload-form", class: "form" },
    el("div", {}, el("label", { for: "upload-file" }, "Toolpath file: JSON form, G06.2 NURBS or G01 program (mm, deg)"), file),
    el("div", {}, el("label", { for: "upload-name" }, "Name (optional)"), uname),
    el("div", {}, uploadBtn),
    uploadResult,
  );

  // ------------------------------------------------------------------ toolpath list
  const tpBody = el("tbody");
  const tpTable = el(
    "table",
    { class: "list", id: "toolpaths-table" },
    el("caption", {}, "Stored toolpaths"),
    el("thead", {}, el("tr", {}, ...["name", "id", "format", "length (mm)", "machining time (s)", "feed (mm/min)", "uploaded", ""].map((h) => el("th", { scope: "col" }, h)))),
    tpBody,
  );

  // ------------------------------------------------------------------ start job
  const machineSel = el("select", { id: "start-machine" }, ...ctx.machines.map((m) => el("option", { value: m.id }, `${m.id} (${m.name})`)));
  const tpSel = el("select", { id: "start-toolpath" });
  const modeSel = el(
    "select",
    { id: "start-mode" },
    el("option", { value: "none" }, "none (interpolated commands)"),
    el("option", { value: "mpcc", selected: true }, "mpcc (pre-compensation in the twin)"),
    el("option", { value: "mpcc+feedback" }, "mpcc+feedback (plus online contour-error feedback)"),
  );
  const kce = el("input", { type: "number", id: "start-kce", min: 0, max: 100, step: 0.01, value: 0.25, disabled: true, "aria-describedby": "kce-help" });
  const checkBtn = el("button", { type: "button", id: "plan-check" }, "Check plan");
  const startBtn = el("button", { type: "submit", id: "start-submit" }, "Start job");
  const planResult = el("div", { id: "plan-result", "aria-live": "polite" });
  const startResult = el("div", { id: "start-result", "aria-live": "assertive" });
  const startForm = el(
    "form",
    { id: "start-form", class: "form" },
    el("div", {}, el("label", { for: "start-machine" }, "Machine"), machineSel),
    el("div", {}, el("label", { for: "start-toolpath" }, "Toolpath"), tpSel),
    el("div", {}, el("label", { for: "start-mode" }, "Compensation"), modeSel),
    el(
      "div",
      {},
      el("label", { for: "start-kce" }, "K_ce (online feedback gain, dimensionless)"),
      kce,
      el("span", { id: "kce-help", class: "small" }, " used with mpcc+feedback only; 0 to 100"),
    ),
    el("div", {}, checkBtn, " ", startBtn),
    planResult,
    startResult,
  );

  main.append(
    el(
      "section",
      { class: "view toolpaths", "aria-labelledby": "tp-h" },
      el("h2", { id: "tp-h" }, "Toolpaths & start a job"),
      el("div", { class: "two" }, el("div", {}, el("h3", {}, "Upload a toolpath"), uploadForm), el("div", {}, el("h3", {}, "Start a job"), startForm)),
      tpTable,
    ),
  );

  function formK() {
    return modeSel.value === "mpcc+feedback" ? Number(kce.value) : null;
  }

  function renderToolpaths() {
    tpBody.replaceChildren(
      ...toolpaths
        .slice()
        .reverse()
        .map((t) =>
          el(
            "tr",
            {},
            el("td", {}, t.name),
            el("td", {}, el("code", {}, shortId(t.id))),
            el("td", {}, t.source_format),
            el("td", { class: "num" }, fmt(t.summary.length_mm, 1)),
            el("td", { class: "num" }, fmt(t.summary.machining_time_s, 2)),
            el("td", { class: "num", "data-value": feedMmPerMin(t.summary.feed_mm_per_s) }, fmtFeed(t.summary.feed_mm_per_s, false)),
            el("td", {}, localTime(t.created_at)),
            el(
              "td",
              {},
              el(
                "button",
                {
                  type: "button",
                  onclick: () => {
                    tpSel.value = t.id;
                    tpSel.focus();
                  },
                },
                `Select ${t.name}`,
              ),
              " ",
              el("a", { href: `#/compare/${t.id}` }, "compare jobs"),
            ),
          ),
        ),
    );
    if (!toolpaths.length) tpBody.append(el("tr", {}, el("td", { colspan: 8 }, "No toolpath stored yet.")));
    const keep = tpSel.value;
    tpSel.replaceChildren(...toolpaths.slice().reverse().map((t) => el("option", { value: t.id }, `${t.name} (${fmt(t.summary.length_mm, 1, "mm")}, ${shortId(t.id)})`)));
    if (keep && toolpaths.some((t) => t.id === keep)) tpSel.value = keep;
  }

  async function loadToolpaths(select) {
    try {
      toolpaths = await get("/toolpaths", { signal });
      if (life.stopped) return;
      renderToolpaths();
      if (select) tpSel.value = select;
    } catch (err) {
      if (!life.quiet(err)) startResult.replaceChildren(el("p", { class: "error" }, errorText(err)));
    }
  }

  // ------------------------------------------------------------------ handlers
  uploadForm.addEventListener("submit", async (e) => {
    e.preventDefault();
    const f = file.files[0];
    if (!f) return;
    uploadBtn.disabled = true;
    uploadResult.replaceChildren(el("p", {}, `Uploading ${f.name}…`));
    const text = await f.text();
    const body = new FormData();
    body.append("file", f, f.name);
    const q = uname.value.trim() ? `?name=${encodeURIComponent(uname.value.trim())}` : "";
    try {
      const t = await post(`/toolpaths${q}`, body, { timeoutMs: 60000 });
      uploadResult.replaceChildren(
        el("p", { class: "ok", id: "upload-ok" }, `Stored “${t.name}” (${shortId(t.id)}): ${fmt(t.summary.length_mm, 1, "mm")}, ${fmt(t.summary.machining_time_s, 2, "s")} at ${fmtFeed(t.summary.feed_mm_per_s)}.`),
      );
      await loadToolpaths(t.id);
    } catch (err) {
      const line = err instanceof ApiError ? lineOf(err.where) : null;
      const where =
        line !== null
          ? el("strong", { class: "where", id: "upload-where" }, `Line ${line}`)
          : err instanceof ApiError && err.where
            ? el("strong", { class: "where", id: "upload-where" }, `Field ${err.where}`)
            : null;
      // the detail of a G-code error starts with "line N: " itself
      const detail = err instanceof ApiError ? err.detail.replace(/^line \d+: /, "") : errorText(err);
      uploadResult.replaceChildren(
        el("div", { class: "error", role: "alert", id: "upload-error" }, el("p", {}, `${f.name} was not stored. `, where, where ? ": " : "", detail), line !== null ? excerpt(text, line) : null),
      );
    } finally {
      uploadBtn.disabled = false;
    }
  });

  modeSel.addEventListener("change", () => {
    kce.disabled = modeSel.value !== "mpcc+feedback";
  });

  function renderPlan(p) {
    const r = p.result;
    if (p.state === "failed") return planResult.replaceChildren(el("p", { class: "error" }, `Plan failed: ${p.error}`));
    if (!r) return planResult.replaceChildren(el("p", {}, `Planning ${shortId(p.id)}: ${p.state} ${fmt(p.progress_pct, 0, "%")}`));
    const gains = Object.entries(r.critical_k_ce);
    const [axis, kmin] = gains.reduce((a, b) => (b[1] < a[1] ? b : a));
    const pred = r.predicted.mpcc ?? r.predicted.none;
    const tp = toolpaths.find((t) => t.id === p.toolpath_id);
    const feed = r.interpolation?.tip_feed_max_mm_per_s;
    const predicted = predictedTable(r);
    const limits = r.command_limits ? limitTable("plan-limits", `Command limits (${r.recipe?.compensation ?? "plan"}): peak use per axis`, [["planned", r.command_limits]]) : null;
    const short = shortId(p.id);
    planResult.replaceChildren(
      el(
        "div",
        { class: "plan", id: "plan-summary" },
        el("p", {}, `Plan ${short}: ${r.cycles} cycles, ${fmt(r.duration_s, 2, "s")}. Predicted TTP contour max ${fmt(pred.ttp_contour_max_um, 2, "µm")} (${r.mpcc ? "with MPCC" : "without MPCC"}; without: ${fmt(r.predicted.none.ttp_contour_max_um, 2, "µm")}).`),
        el("p", { id: "plan-feed" }, `Feed: ${tp ? `${fmtFeed(tp.summary.feed_mm_per_s)} programmed; ` : ""}tool-tip feed up to ${fmtFeed(feed)} in the plan.`),
        el("p", {}, `Critical K_ce: ${kmin.toFixed(4)} (axis ${axis}).`),
        ...r.warnings.map((w) => el("p", { class: "warn", role: "alert" }, `Warning: ${w}`)),
        predicted,
        exportBar(tableCsvButton(predicted, `plan-${short}-predicted.csv`, "the predicted figures")),
        ...(limits ? [limits, exportBar(tableCsvButton(limits, `plan-${short}-command-limits.csv`, "the plan's command-limit use"))] : []),
      ),
    );
  }

  /** The plan's predicted figures, one row per figure, one column per command stream (without
   *  and, when planned, with MPCC): narrow enough for the form's column. */
  function predictedTable(r) {
    const figures = [
      ["ttp_contour_max_um", "TTP contour max (µm)", 2],
      ["ttp_contour_mean_um", "TTP contour mean (µm)", 2],
      ["tori_contour_max_mrad", "TORI contour max (mrad)", 4],
      ["tori_contour_mean_mrad", "TORI contour mean (mrad)", 4],
      ["ttp_tracking_max_mm", "TTP tracking max (mm)", 4],
      ["mean_iterations", "foot-point iterations (mean)", 2],
    ];
    const streams = Object.entries(r.predicted);
    const rows = figures.map(([k, label, d]) => el("tr", {}, el("th", { scope: "row" }, label), ...streams.map(([, f]) => numCell(f?.[k], d))));
    rows.push(el("tr", {}, el("th", { scope: "row" }, "oscillating"), ...streams.map(([, f]) => el("td", { class: "num" }, f && "oscillating" in f ? (f.oscillating ? "yes" : "no") : "–"))));
    return el(
      "table",
      { class: "list figures", id: "plan-predicted" },
      el("caption", {}, "Predicted by the twin (plan check)"),
      el("thead", {}, el("tr", {}, el("th", { scope: "col" }, "predicted"), ...streams.map(([mode]) => el("th", { scope: "col", class: "num" }, mode === "none" ? "none (interpolated commands)" : mode)))),
      el("tbody", {}, ...rows),
    );
  }

  async function pollPlan(id) {
    try {
      const p = await get(`/plans/${id}`, { signal });
      if (life.stopped) return;
      renderPlan(p);
      if (checked?.plan.id === id) checked.plan = p;
      if (p.state !== "done" && p.state !== "failed") life.later(() => pollPlan(id), PLAN_POLL_MS);
    } catch (err) {
      if (!life.quiet(err)) planResult.replaceChildren(el("p", { class: "error" }, errorText(err)));
    }
  }

  checkBtn.addEventListener("click", async () => {
    if (!tpSel.value) return;
    checkBtn.disabled = true;
    try {
      const mpcc = modeSel.value !== "none";
      const p = await post(`/toolpaths/${tpSel.value}/plans`, { machine_id: machineSel.value, mpcc, k_ce: formK() });
      checked = { plan: p, toolpathId: tpSel.value, machineId: machineSel.value, mpcc, kce: formK() };
      renderPlan(p);
      pollPlan(p.id);
    } catch (err) {
      planResult.replaceChildren(el("p", { class: "error" }, errorText(err)));
    } finally {
      checkBtn.disabled = false;
    }
  });

  startForm.addEventListener("submit", async (e) => {
    e.preventDefault();
    if (!tpSel.value) {
      startResult.replaceChildren(el("p", { class: "error" }, "Upload or select a toolpath first."));
      return;
    }
    if (modeSel.value === "mpcc+feedback" && !kce.checkValidity()) {
      startResult.replaceChildren(el("p", { class: "error" }, "K_ce must be a number from 0 to 100."));
      kce.focus();
      return;
    }
    const mpcc = modeSel.value !== "none";
    const body = { machine_id: machineSel.value, mode: modeSel.value, k_ce: formK() };
    const reuse =
      checked && checked.plan.state === "done" && checked.toolpathId === tpSel.value && checked.machineId === machineSel.value && checked.mpcc === mpcc && checked.kce === formK();
    if (reuse) body.plan_id = checked.plan.id;
    else body.toolpath_id = tpSel.value;
    startBtn.disabled = true;
    try {
      const job = await post("/jobs", body);
      startResult.replaceChildren(el("p", { class: "ok" }, "Started job ", el("a", { href: `#/jobs/${job.id}` }, shortId(job.id)), "."));
      location.hash = `#/jobs/${job.id}`;
    } catch (err) {
      const busy = err instanceof ApiError && err.status === 409;
      startResult.replaceChildren(el("p", { class: "error", role: "alert" }, busy ? `Machine busy: ${err.detail}` : errorText(err)));
    } finally {
      startBtn.disabled = false;
    }
  });

  loadToolpaths();
  return () => life.stop();
}
