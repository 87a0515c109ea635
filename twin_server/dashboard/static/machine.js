// Machine view: polls GET /machines/{id}/status every 100 ms on absolute deadlines (one request
// in flight at most), shows state, job, buffer fill, link health, axes, and live strip charts of
// the contour error (from the status) and the axis following error (from the running job's
// samples). Every update rewrites fixed elements; the charts hold bounded buffers.

import { get, post, errorText, el, fmt, shortId, modeLabel, ViewLife } from "./api.js";
import { StripChart, AXIS_COLORS } from "./charts.js";
import { exportBar, pngButton } from "./exports.js";

const POLL_MS = 100;
const JOB_POLL_MS = 1000;
const SAMPLES_POLL_MS = 500;
const CLIENT_STALE_S = 0.5; // as the server's status_stale_s default
const WINDOW_S = 30;
const FE_DECIMATE = 10; // every 10th 2-ms cycle: 50 points/s per axis
const MAX_SAMPLE_BACKLOG = 2500; // cycles fetched at most per request (5 s at 2 ms)
const COMMAND_CAPACITY = 4096; // records in the controller's command ring (shared/ads_contract.py)
const LINEAR = ["X", "Y", "Z"];
const ROTARY = ["A", "C"];

export function mountMachine(main, ctx, machineId) {
  const machines = ctx.machines;
  if (!machines.length) {
    main.append(el("section", { class: "view" }, el("h2", {}, "Machine"), el("p", {}, "No machine is configured (setting TWIN_MACHINES).")));
    return null;
  }
  const id = machineId && machines.some((m) => m.id === machineId) ? machineId : machines[0].id;
  const machine = machines.find((m) => m.id === id);
  const dtS = machine.cycle_time_s;

  // ------------------------------------------------------------------ layout
  const f = {}; // fixed output elements, updated in place
  const out = (key, attrs = {}) => (f[key] = el("output", { ...attrs, id: `m-${key}` }, "–"));
  const select = el(
    "select",
    { id: "machine-select", onchange: (e) => (location.hash = `#/machine/${encodeURIComponent(e.target.value)}`) },
    ...machines.map((m) => el("option", { value: m.id, selected: m.id === id }, `${m.id} (${m.name})`)),
  );
  f.progress = el("progress", { id: "m-progress", max: 100, value: 0, "aria-label": "job progress (%)" });
  f.buffer = el("meter", { id: "m-buffer", min: 0, max: COMMAND_CAPACITY, value: 0, "aria-label": "command buffer fill (cycles)" });
  f.jobLink = el("a", { id: "m-job", href: "#/jobs" }, "none");
  f.cancel = el("button", { type: "button", id: "m-cancel", hidden: true }, "Cancel job");
  f.actionMsg = el("p", { class: "msg", role: "status" });
  f.announce = el("span", { class: "sr-only", "aria-live": "polite" });
  f.linkBadge = el("span", { class: "badge", id: "m-link" }, "no data yet");

  const axisRows = [...LINEAR, ...ROTARY].map((a) => {
    const unit = LINEAR.includes(a) ? "mm" : "deg";
    const feUnit = LINEAR.includes(a) ? "µm" : "mdeg";
    f[`pos${a}`] = el("td", { class: "num", id: `m-pos-${a}` }, "–");
    f[`fe${a}`] = el("td", { class: "num", id: `m-fe-${a}` }, "–");
    return el("tr", {}, el("th", { scope: "row" }, a), f[`pos${a}`], el("td", {}, unit), f[`fe${a}`], el("td", {}, feUnit));
  });

  const section = el(
    "section",
    { class: "view machine", "aria-labelledby": "machine-h" },
    el("h2", { id: "machine-h" }, "Machine ", el("label", { class: "sr-only", for: "machine-select" }, "machine"), select),
    el("p", { class: "sub" }, machine.description || "", ` · ADS ${machine.ams_net_id} @ ${machine.host}:${machine.tcp_port} · cycle ${fmt(dtS * 1000, 1, "ms")}`),
    el(
      "div",
      { class: "cards" },
      el("div", { class: "card" }, el("h3", {}, "State"), out("state", { class: "big" }), el("div", {}, "controller cycle ", out("cycle"))),
      el(
        "div",
        { class: "card" },
        el("h3", {}, "Job"),
        el("div", {}, f.jobLink, " ", out("mode")),
        el("div", {}, f.progress, " ", out("progressText")),
        el("div", {}, f.cancel),
      ),
      el("div", { class: "card" }, el("h3", {}, "Command buffer"), f.buffer, el("div", {}, out("bufferText"))),
      el("div", { class: "card link" }, el("h3", {}, "Link"), f.linkBadge, el("div", {}, "data age ", out("age")), el("div", { class: "small" }, out("linkError"))),
      el(
        "div",
        { class: "card" },
        el("h3", {}, "Contour error (latest)"),
        el("div", {}, "TTP ", out("ttp", { class: "big" })),
        el("div", {}, "TORI ", out("tori")),
      ),
      el(
        "div",
        { class: "card" },
        el("h3", {}, "Real time"),
        el("div", {}, "overruns ", out("overruns")),
        el("div", {}, "underruns ", out("underruns")),
        el("div", {}, "wake-up late p99 ", out("late")),
        el("div", {}, "compute ", out("compute")),
      ),
    ),
    f.actionMsg,
    f.announce,
    el(
      "table",
      { class: "axes" },
      el("caption", {}, "Axes: measured position and following error (applied command − measured, latest sample)"),
      el("thead", {}, el("tr", {}, el("th", { scope: "col" }, "axis"), el("th", { scope: "col" }, "position"), el("th", { scope: "col" }, "unit"), el("th", { scope: "col" }, "following error"), el("th", { scope: "col" }, "unit"))),
      el("tbody", {}, ...axisRows),
    ),
    ...[
      ["chart-contour", "live-contour", "contour-error", "the contour error chart"],
      ["chart-fe-linear", "live-fe-linear", "following-error-xyz", "the X, Y, Z following error chart"],
      ["chart-fe-rotary", "live-fe-rotary", "following-error-ac", "the A, C following error chart"],
    ].flatMap(([box, name, file, what]) => [
      el("div", { class: "chart", id: box }),
      exportBar(pngButton(() => chartNamed(name).png(), `machine-${id}-${file}.png`, what, name)),
    ]),
  );
  main.append(section);

  // ------------------------------------------------------------------ charts
  const charts = [];
  if (ctx.libraries?.uPlot) {
    charts.push(
      new StripChart(section.querySelector("#chart-contour"), "live-contour", {
        title: `Contour error, last ${WINDOW_S} s (status, 10 Hz)`,
        series: [
          { label: "TTP", unit: "µm", digits: 2, scale: "um", color: "#d1242f" },
          { label: "TORI", unit: "mrad", digits: 4, scale: "mrad", color: "#1f6feb" },
        ],
        scales: { um: { label: "TTP contour error (µm)", fromZero: true }, mrad: { label: "TORI contour error (mrad)", side: 1, fromZero: true } },
        windowS: WINDOW_S,
        capacity: 400,
      }),
      new StripChart(section.querySelector("#chart-fe-linear"), "live-fe-linear", {
        title: `Following error X, Y, Z, last ${WINDOW_S} s (samples, 50 Hz)`,
        series: LINEAR.map((a) => ({ label: a, unit: "µm", digits: 2, scale: "um", color: AXIS_COLORS[a] })),
        scales: { um: { label: "following error (µm)" } },
        windowS: WINDOW_S,
        capacity: 2000,
      }),
      new StripChart(section.querySelector("#chart-fe-rotary"), "live-fe-rotary", {
        title: `Following error A, C, last ${WINDOW_S} s (samples, 50 Hz)`,
        series: ROTARY.map((a) => ({ label: a, unit: "mdeg", digits: 3, scale: "mdeg", color: AXIS_COLORS[a] })),
        scales: { mdeg: { label: "following error (mdeg)" } },
        windowS: WINDOW_S,
        capacity: 2000,
      }),
    );
  }
  const [contourChart, feLinear, feRotary] = charts;
  function chartNamed(name) {
    const c = charts.find((x) => x.name === name);
    if (!c) throw new Error("the charting library is not installed");
    return c;
  }

  // ------------------------------------------------------------------ state
  const life = new ViewLife();
  let lastOkMs = 0;
  let lastVersion = -1;
  let jobId = null;
  let job = null;
  let jobFetchedMs = 0;
  let anchor = null; // {wallMs, jobCycle}: maps sample cycles to wall time
  let sampleCursor = null;
  let samplesBusy = false;
  let lastSamplesMs = 0;
  let announced = "";

  function announce(text) {
    if (text !== announced) {
      announced = text;
      f.announce.textContent = text;
    }
  }

  function setStale(stale, text) {
    section.classList.toggle("stale", stale);
    f.linkBadge.textContent = text;
    f.linkBadge.className = `badge ${stale ? "bad" : "ok"}`;
  }

  function render(doc) {
    const s = doc.status;
    const link = doc.link;
    const stale = !link.ok || link.stale;
    setStale(stale, !s ? "no data from controller" : stale ? "STALE" : "live");
    f.age.textContent = fmt(link.age_s, 2, "s");
    f.linkError.textContent = link.error || "";
    announce(`${s ? s.state : "no data"}, link ${stale ? "stale" : "live"}`);
    if (!s) return;
    f.state.textContent = s.state;
    f.state.dataset.state = s.state;
    f.cycle.textContent = String(s.cycle);
    f.bufferText.textContent = `${s.buffer_fill_cycles} of ${COMMAND_CAPACITY} cycles (${fmt(s.buffer_fill_cycles * dtS, 2, "s")})`;
    f.buffer.value = s.buffer_fill_cycles;
    for (const [a, v] of Object.entries(s.axes_mm_deg)) {
      f[`pos${a}`].textContent = v.toFixed(4);
    }
    f.ttp.textContent = fmt(s.ttp_contour_um, 2, "µm");
    f.tori.textContent = fmt(s.tori_contour_mrad, 4, "mrad");
    f.overruns.textContent = String(s.overruns);
    f.underruns.textContent = String(s.underruns);
    f.late.textContent = fmt(s.late_p99_us, 0, "µs");
    f.compute.textContent = fmt(s.compute_last_us, 0, "µs");
    if (job && doc.job_id === job.id && job.cycles_planned) {
      const pct = Math.min(100, (100 * s.job_cycle) / job.cycles_planned);
      f.progress.value = pct;
      f.progressText.textContent = `${pct.toFixed(1)} % (${s.job_cycle} of ${job.cycles_planned} cycles)`;
    }
  }

  function renderJob() {
    if (!jobId) {
      f.cancel.hidden = true;
      f.mode.textContent = job ? `last: ${modeLabel(job)}, ${job.state}` : "";
      if (job) {
        f.jobLink.textContent = shortId(job.id);
        f.jobLink.href = `#/jobs/${job.id}`;
        f.progress.value = job.progress_pct ?? 0;
        f.progressText.textContent = fmt(job.progress_pct, 1, "%");
      } else {
        f.jobLink.textContent = "none";
      }
      return;
    }
    f.jobLink.textContent = shortId(jobId);
    f.jobLink.href = `#/jobs/${jobId}`;
    f.cancel.hidden = false;
    if (job && job.id === jobId) {
      f.mode.textContent = `${modeLabel(job)}, ${job.state}`;
      if (!job.cycles_planned) {
        f.progress.value = job.progress_pct ?? 0;
        f.progressText.textContent = `${job.state} ${fmt(job.progress_pct, 1, "%")}`;
      }
    }
  }

  async function fetchJob(id) {
    try {
      job = await get(`/jobs/${id}`, { signal: life.signal });
      jobFetchedMs = performance.now();
      renderJob();
    } catch (err) {
      if (!life.stopped) f.actionMsg.textContent = `job ${shortId(id)}: ${errorText(err)}`;
    }
  }

  function pushContour(doc, nowMs) {
    if (!contourChart || !doc.status || !doc.link.ok || doc.version === lastVersion) return;
    lastVersion = doc.version;
    contourChart.push(nowMs / 1000, [doc.status.ttp_contour_um, doc.status.tori_contour_mrad]);
  }

  async function fetchSamples() {
    if (samplesBusy || !jobId || !anchor) return;
    samplesBusy = true;
    lastSamplesMs = performance.now();
    const id = jobId;
    try {
      const head = anchor.jobCycle;
      if (sampleCursor === null || head - sampleCursor > MAX_SAMPLE_BACKLOG) {
        sampleCursor = Math.max(0, head - MAX_SAMPLE_BACKLOG);
      }
      const from = sampleCursor;
      const r = await get(`/jobs/${id}/samples?from=${from}&to=${from + MAX_SAMPLE_BACKLOG}&fields=nCycle,fAxisApplied,fAxisAct`, { signal: life.signal });
      if (life.stopped || id !== jobId || !r.count) return;
      const cyc = r.data.nCycle;
      const app = r.data.fAxisApplied;
      const act = r.data.fAxisAct;
      let latest = null;
      for (let i = 0; i < cyc.length; i++) {
        if (cyc[i] % FE_DECIMATE !== 0 && i !== cyc.length - 1) continue;
        const tS = (anchor.wallMs - (anchor.jobCycle - cyc[i]) * dtS * 1000) / 1000;
        const fe = app[i].map((v, k) => v - act[i][k]);
        // m -> µm for X, Y, Z; rad -> mdeg for A, C
        const lin = [fe[0] * 1e6, fe[1] * 1e6, fe[2] * 1e6];
        const rot = [(fe[3] * 180e3) / Math.PI, (fe[4] * 180e3) / Math.PI];
        if (cyc[i] % FE_DECIMATE === 0) {
          feLinear?.push(tS, lin);
          feRotary?.push(tS, rot);
        }
        latest = [...lin, ...rot];
      }
      sampleCursor = cyc[cyc.length - 1] + 1;
      if (latest) {
        [...LINEAR, ...ROTARY].forEach((a, k) => (f[`fe${a}`].textContent = latest[k].toFixed(k < 3 ? 2 : 3)));
      }
    } catch (err) {
      if (!life.quiet(err)) f.actionMsg.textContent = `samples: ${errorText(err)}`;
    } finally {
      samplesBusy = false;
    }
  }

  function onStatus(doc) {
    const nowMs = Date.now();
    lastOkMs = performance.now();
    ctx.stats.status += 1;
    if (doc.job_id !== jobId) {
      if (jobId) fetchJob(jobId); // the finished job's final state
      jobId = doc.job_id;
      sampleCursor = null;
      anchor = null;
      if (jobId) fetchJob(jobId);
      renderJob();
    } else if (jobId && performance.now() - jobFetchedMs > JOB_POLL_MS) {
      jobFetchedMs = performance.now();
      fetchJob(jobId);
    }
    if (jobId && doc.status) anchor = { wallMs: nowMs - (doc.link.age_s ?? 0) * 1000, jobCycle: doc.status.job_cycle };
    render(doc);
    pushContour(doc, nowMs);
    if (jobId && performance.now() - lastSamplesMs > SAMPLES_POLL_MS) fetchSamples();
    for (const c of charts) c.draw(nowMs / 1000);
  }

  // ------------------------------------------------------------------ poll loop
  let due = performance.now();
  async function poll() {
    due += POLL_MS;
    try {
      const doc = await get(`/machines/${encodeURIComponent(id)}/status`, { timeoutMs: 2000, signal: life.signal });
      if (!life.stopped) onStatus(doc);
    } catch (err) {
      if (life.quiet(err)) return;
      ctx.stats.statusErrors += 1;
      setStale(true, "server unreachable");
      f.linkError.textContent = errorText(err);
      announce("server unreachable");
    }
    const now = performance.now();
    if (now - due > 1000) due = now; // fell far behind (server stalled): re-anchor, no burst
    life.later(poll, Math.max(0, due - now));
  }

  // The client's own staleness check: no answer at all for a while.
  const watchdog = setInterval(() => {
    if (lastOkMs && (performance.now() - lastOkMs) / 1000 > CLIENT_STALE_S) {
      setStale(true, "STALE (no answer)");
      f.age.textContent = `> ${fmt((performance.now() - lastOkMs) / 1000, 1, "s")}`;
      for (const c of charts) c.draw(Date.now() / 1000);
    }
  }, 250);

  f.cancel.addEventListener("click", async () => {
    if (!jobId) return;
    f.cancel.disabled = true;
    try {
      const j = await post(`/jobs/${jobId}/cancel`);
      f.actionMsg.textContent = `job ${shortId(j.id)}: cancel requested (${j.state})`;
    } catch (err) {
      f.actionMsg.textContent = `cancel: ${errorText(err)}`;
    } finally {
      f.cancel.disabled = false;
    }
  });

  // the most recent job of this machine, for the "last job" line
  get("/jobs?limit=20", { signal: life.signal })
    .then((jobs) => {
      const last = jobs.find((j) => j.machine_id === id);
      if (last && !jobId && !life.stopped) {
        job = last;
        renderJob();
      }
    })
    .catch(() => {});

  poll();
  return () => {
    life.stop();
    clearInterval(watchdog);
    for (const c of charts) c.destroy();
  };
}
