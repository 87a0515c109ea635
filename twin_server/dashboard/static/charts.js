// Chart helpers over the installed libraries: uPlot for time series (live strip charts with
// bounded buffers, static per-job series), Plotly for path views. No drawing code of our own.

export const COLORS = ["#1f6feb", "#d1242f", "#1a7f37", "#9a6700", "#8250df", "#bf3989", "#0a7f8f"];
export const AXIS_COLORS = { X: "#1f6feb", Y: "#d1242f", Z: "#1a7f37", A: "#9a6700", C: "#8250df" };

/** Live charts by name, for the page's own bookkeeping and for tests (window.contourTwin). */
export const registry = new Map();

export const PLOTLY_SRC = "/static/vendor/plotly.min.js";
let plotlyLoading = null;

/** uPlot comes with the page; Plotly is loaded on first use (ensurePlotly). */
export function librariesPresent() {
  return { uPlot: typeof window.uPlot === "function", Plotly: typeof window.Plotly === "object" };
}

/** Load Plotly's bundle once (a classic script from this server); rejects if not installed. */
export function ensurePlotly() {
  if (typeof window.Plotly === "object") return Promise.resolve(window.Plotly);
  if (!plotlyLoading) {
    plotlyLoading = new Promise((resolve, reject) => {
      const s = document.createElement("script");
      s.src = PLOTLY_SRC;
      s.onload = () => (typeof window.Plotly === "object" ? resolve(window.Plotly) : reject(new Error("Plotly did not load")));
      s.onerror = () => {
        plotlyLoading = null;
        s.remove();
        reject(new Error(`${PLOTLY_SRC} is not installed`));
      };
      document.head.append(s);
    });
  }
  return plotlyLoading;
}

function widthOf(el) {
  return Math.max(280, Math.floor(el.clientWidth || el.parentElement?.clientWidth || 600));
}

/** Keep a uPlot as wide as its container. Returns the disconnect function. */
function followWidth(u, el, height) {
  const ro = new ResizeObserver(() => {
    const w = widthOf(el);
    if (Math.abs(w - u.width) > 2) u.setSize({ width: w, height });
  });
  ro.observe(el);
  return () => ro.disconnect();
}

const valueFmt = (digits, unit) => (u, v) => (v === null || v === undefined ? "–" : `${v.toFixed(digits)} ${unit}`);

/**
 * uPlot options shared by both chart kinds: the x scale and axis, one y scale and axis per entry
 * of `scales` ({key: {label, side}}), and a series per entry of `series` ({label, unit, digits,
 * scale, color}, plus `extra(s)` of the chart kind).
 */
function chartOptions(el, { title, height, xSeries, xAxisLabel, time, scales, axisSize, series, digits, extra }) {
  const scaleOpts = { x: { time } };
  const axes = [{ label: xAxisLabel, labelSize: 18 }];
  for (const [key, s] of Object.entries(scales)) {
    scaleOpts[key] = { auto: true };
    axes.push({ scale: key, label: s.label, side: s.side ?? 3, grid: { show: (s.side ?? 3) === 3 }, size: axisSize });
  }
  return {
    title,
    width: widthOf(el),
    height,
    scales: scaleOpts,
    series: [
      xSeries,
      ...series.map((s) => ({ label: `${s.label} (${s.unit})`, scale: s.scale, stroke: s.color, value: valueFmt(s.digits ?? digits, s.unit), ...extra(s) })),
    ],
    axes,
    legend: { live: true },
  };
}

/** A uPlot in `el`, as wide as it and listed in `registry` as `name`; destroy() undoes all. */
function mountPlot(el, name, opts, data) {
  const u = new window.uPlot(opts, data, el);
  const unfollow = followWidth(u, el, opts.height);
  registry.set(name, u);
  return {
    u,
    destroy() {
      unfollow();
      registry.delete(name);
      u.destroy();
    },
  };
}

/**
 * A scrolling time chart of the last `windowS` seconds, wall-clock x axis.
 *
 * Memory is bounded: each series holds at most `capacity` points (oldest dropped in chunks)
 * and points older than the window are trimmed on every draw, so an hour of polling holds the
 * same few hundred numbers as the first minute.
 *
 * series: [{label, unit, digits, scale, color}], scales: {name: {label, side}} (y axes).
 */
export class StripChart {
  constructor(el, name, { title, series, scales, windowS = 30, capacity = 2000, height = 220 }) {
    this.el = el;
    this.name = name;
    this.windowS = windowS;
    this.capacity = capacity;
    this.height = height;
    this.xs = [];
    this.ys = series.map(() => []);
    const opts = chartOptions(el, {
      title,
      height,
      xSeries: { label: "time", value: "{HH}:{mm}:{ss}" },
      xAxisLabel: "time (local clock)",
      time: true,
      scales,
      axisSize: 70,
      series,
      digits: 2,
      extra: () => ({ width: 1.5, spanGaps: false }),
    });
    opts.cursor = { drag: { x: false, y: false } };
    this.plot = mountPlot(el, name, opts, [this.xs, ...this.ys]);
    this.u = this.plot.u;
  }

  /** Append one point at `tS` (unix seconds); `values` one per series (null = gap). */
  push(tS, values) {
    if (this.xs.length && tS <= this.xs[this.xs.length - 1]) return; // out of order: drop
    this.xs.push(tS);
    for (let i = 0; i < this.ys.length; i++) this.ys[i].push(values[i] ?? null);
    if (this.xs.length > this.capacity) this.drop(this.xs.length - Math.floor(this.capacity * 0.75));
  }

  drop(n) {
    this.xs.splice(0, n);
    for (const y of this.ys) y.splice(0, n);
  }

  get length() {
    return this.xs.length;
  }

  /** Trim to the window ending at `nowS` and redraw. */
  draw(nowS) {
    const min = nowS - this.windowS;
    let k = 0;
    while (k < this.xs.length - 1 && this.xs[k + 1] < min) k++;
    if (k > 0) this.drop(k);
    this.u.setData([this.xs, ...this.ys], false);
    this.u.setScale("x", { min, max: nowS });
  }

  destroy() {
    this.plot.destroy();
  }
}

/**
 * A static uPlot of x (non-time, e.g. job time in s) against one or more series.
 * series: [{label, unit, digits, color, scale, dash}], scales: {key: {label, side}}.
 */
export function lineChart(el, name, { title, xLabel, x, series, scales, height = 240 }) {
  const opts = chartOptions(el, {
    title,
    height,
    xSeries: { label: xLabel, value: (u, v) => (v === null || v === undefined ? "–" : v.toFixed(3)) },
    xAxisLabel: xLabel,
    time: false,
    scales,
    axisSize: 75,
    series,
    digits: 3,
    extra: (s) => ({ width: s.width ?? 1.5, dash: s.dash, spanGaps: true }),
  });
  const plot = mountPlot(el, name, opts, [x, ...series.map((s) => s.data)]);
  return {
    u: plot.u,
    setData(xs, ys) {
      plot.u.setData([xs, ...ys]);
    },
    destroy: plot.destroy,
  };
}

/** Align several (x, y...) tables on a common x (uPlot.join); gaps become null. */
export function joinTables(tables) {
  return window.uPlot.join(tables);
}

// ---------------------------------------------------------------------------- Plotly
const PLOTLY_CONFIG = { displaylogo: false, responsive: true, modeBarButtonsToRemove: ["sendDataToCloud"] };

export function webglAvailable() {
  try {
    const c = document.createElement("canvas");
    return Boolean(c.getContext("webgl2") || c.getContext("webgl"));
  } catch {
    return false;
  }
}

/** Draw (or redraw in place) a Plotly figure into `el`; Plotly.purge(el) frees it. */
export function plot(el, traces, layout) {
  window.Plotly.react(el, traces, { margin: { l: 60, r: 20, t: 40, b: 50 }, ...layout }, PLOTLY_CONFIG);
}

// ---------------------------------------------------------------------------- path deviation
/**
 * The actual tool-tip path with its contour deviation (actual − foot point on the reference)
 * drawn `gain` times larger, [x[], y[], z[]] in mm, so that µm errors show at mm scale.
 */
export function exaggerated(trace, gain) {
  const act = trace.tip_act_mm;
  const foot = trace.tip_foot_mm;
  return [0, 1, 2].map((k) => act[k].map((v, n) => foot[k][n] + gain * (v - foot[k][n])));
}

/** A 1-2-5 gain that draws the largest contour deviation of `traces` at ~4 % of the path size. */
export function autoGain(traces) {
  let extent = 0;
  let dev = 0;
  for (const t of traces) {
    for (let k = 0; k < 3; k++) {
      const r = t.tip_foot_mm[k];
      extent = Math.max(extent, Math.max(...r) - Math.min(...r));
    }
    for (let n = 0; n < t.count; n++) {
      let d2 = 0;
      for (let k = 0; k < 3; k++) d2 += (t.tip_act_mm[k][n] - t.tip_foot_mm[k][n]) ** 2;
      dev = Math.max(dev, Math.sqrt(d2));
    }
  }
  if (!(dev > 0) || !(extent > 0)) return 1;
  const raw = (0.04 * extent) / dev;
  const p = 10 ** Math.floor(Math.log10(raw));
  const g = [5, 2, 1].map((m) => m * p).find((v) => v <= raw) ?? p;
  return Math.min(10000, Math.max(1, g));
}

/** The gain <select>: "auto" (autoGain) or a fixed factor. */
export function gainSelect(id, makeEl) {
  return makeEl(
    "select",
    { id },
    makeEl("option", { value: "auto", selected: true }, "auto"),
    ...[1, 10, 100, 1000].map((g) => makeEl("option", { value: g }, `× ${g}`)),
  );
}

export function gainOf(select, traces) {
  return select.value === "auto" ? autoGain(traces) : Number(select.value);
}
