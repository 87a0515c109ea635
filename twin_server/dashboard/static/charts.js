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

// ---------------------------------------------------------------------------- axis ticks
/**
 * Smallest span an autoscaled axis shows, by unit: a flat or standing signal is drawn as a flat
 * line at this scale (±half of it around its value) instead of magnifying noise to fill the
 * chart. mm: the side view of a flat path shows at least ±1 mm; the differences (µm, mdeg) at
 * least ±1 µm.
 */
export const MIN_SPAN = { mm: 2, deg: 2, "µm": 2, mdeg: 2, mrad: 0.02 };
const TICKS = 5; // ticks aimed at per value axis (1-2-2.5-5 steps give 3 to 7)
const STEPS = [1, 2, 2.5, 5, 10];
const MAX_DECIMALS = 12;

/** The smallest 1-2-2.5-5 step of at least `raw` (> 0). */
export function niceStep(raw) {
  const p = 10 ** Math.floor(Math.log10(raw));
  const m = STEPS.find((s) => s * p >= raw * (1 - 1e-9)) ?? 10;
  return m * p;
}

/** Decimals that write every multiple of `step` exactly (0.25 → 2, 5 → 0, 0.0005 → 4). */
export function stepDecimals(step) {
  for (let d = 0; d < MAX_DECIMALS; d++) {
    const scaled = step * 10 ** d;
    const whole = Math.round(scaled);
    if (whole >= 1 && Math.abs(scaled - whole) < 1e-6 * scaled) return d;
  }
  return MAX_DECIMALS;
}

const roundTo = (v, d) => Number(v.toFixed(Math.min(d + 2, 20)));

/**
 * The range and tick step of an autoscaled axis over data from `lo` to `hi`: at least
 * `minSpan` wide (centred on the data, or from 0 up when `fromZero`), widened to whole ticks so
 * that the ends carry labels and the real range is read off with 3 to 7 ticks.
 * Returns {min, max, step}.
 */
export function niceRange(lo, hi, { minSpan = 0, fromZero = false, ticks = TICKS } = {}) {
  if (!Number.isFinite(lo) || !Number.isFinite(hi)) [lo, hi] = [0, 0];
  if (lo > hi) [lo, hi] = [hi, lo];
  const floor = minSpan > 0 ? minSpan : Math.max(Math.abs(lo), Math.abs(hi), 1) * 1e-6;
  if (fromZero && lo >= 0) {
    lo = 0;
    hi = Math.max(hi, floor);
  } else if (hi - lo < floor) {
    const mid = (lo + hi) / 2;
    [lo, hi] = [mid - floor / 2, mid + floor / 2];
  }
  const step = niceStep((hi - lo) / (ticks - 1));
  const d = stepDecimals(step);
  const min = roundTo(Math.floor(lo / step + 1e-9) * step, d);
  const max = roundTo(Math.ceil(hi / step - 1e-9) * step, d);
  return { min, max, step };
}

/** The multiples of `step` from `min` to `max` (by default a 1-2-2.5-5 step for about TICKS). */
export function tickValues(min, max, step = niceStep((max - min) / (TICKS - 1))) {
  if (!(max > min) || !(step > 0)) return [min];
  const d = stepDecimals(step);
  const out = [];
  for (let k = Math.ceil(min / step - 1e-6); k * step <= max + step * 1e-6 && out.length < 50; k++) out.push(roundTo(k * step, d));
  return out;
}

/**
 * Labels for ticks `values` (ascending): as many decimals as their spacing needs and no more,
 * so that no two labels read the same (-72.4440, -72.4445 rather than -72.444, -72.444).
 */
export function tickLabels(values) {
  const finite = values.filter(Number.isFinite);
  let d = 0;
  for (let i = 1; i < finite.length; i++) {
    const gap = Math.abs(finite[i] - finite[i - 1]);
    if (gap > 0) d = Math.max(d, stepDecimals(roundTo(gap, MAX_DECIMALS)));
  }
  if (finite.length === 1) d = stepDecimals(Math.abs(finite[0]) || 1);
  const write = (v, n) => {
    if (!Number.isFinite(v)) return "";
    const t = v.toFixed(n);
    return Number(t) === 0 ? (0).toFixed(n) : t; // no "-0.00"
  };
  for (; d <= MAX_DECIMALS; d++) {
    const labels = values.map((v) => write(v, d));
    if (new Set(labels).size === labels.length) return labels;
  }
  return values.map((v) => write(v, MAX_DECIMALS));
}

/** uPlot scale and axis settings of a value (y) axis: niceRange, tickValues and tickLabels. */
function valueAxis(s) {
  const opts = { minSpan: s.minSpan ?? MIN_SPAN[s.unit] ?? 0, fromZero: Boolean(s.fromZero) };
  let last = null; // the range last chosen: its ticks use its step
  return {
    scale: {
      auto: true,
      range: (u, lo, hi) => {
        last = niceRange(lo, hi, opts);
        return [last.min, last.max];
      },
    },
    splits: (u, axisIdx, min, max) => tickValues(min, max, last && last.min === min && last.max === max ? last.step : undefined),
    values: (u, splits) => tickLabels(splits),
  };
}

/**
 * The tick labels uPlot painted on its canvas, mirrored into the DOM after each draw (one
 * fixed element per axis, visually hidden): screen readers can read them and tests can check
 * them. `data-ticks` holds the labels as JSON.
 */
function tickMirror(el, axisNames) {
  const box = document.createElement("div");
  box.className = "sr-only axis-ticks";
  const items = axisNames.map((name, i) => {
    const p = document.createElement("p");
    p.dataset.axis = String(i);
    p.dataset.name = name;
    box.append(p);
    return p;
  });
  el.append(box);
  return (u) => {
    u.axes.forEach((a, i) => {
      // uPlot keeps the labels of its last layout in `_values` (not a documented field)
      const labels = (a._values ?? []).map(String);
      const json = JSON.stringify(labels);
      if (items[i] && items[i].dataset.ticks !== json) {
        items[i].dataset.ticks = json;
        items[i].textContent = `${axisNames[i]} ticks: ${labels.join("; ")}`;
      }
    });
  };
}

/**
 * uPlot options shared by both chart kinds: the x scale and axis, one y scale and axis per entry
 * of `scales` ({key: {label, side, unit, minSpan, fromZero}}), and a series per entry of `series`
 * ({label, unit, digits, scale, color}, plus `extra(s)` of the chart kind).
 */
function chartOptions(el, { title, height, xSeries, xAxisLabel, time, scales, axisSize, series, digits, extra }) {
  const scaleOpts = { x: { time } };
  const xAxis = { label: xAxisLabel, labelSize: 18 };
  if (!time) xAxis.values = (u, splits) => tickLabels(splits);
  const axes = [xAxis];
  for (const [key, s] of Object.entries(scales)) {
    const unit = s.unit ?? series.find((x) => x.scale === key)?.unit;
    const v = valueAxis({ ...s, unit });
    scaleOpts[key] = v.scale;
    axes.push({ scale: key, label: s.label, side: s.side ?? 3, grid: { show: (s.side ?? 3) === 3 }, size: axisSize, splits: v.splits, values: v.values });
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
  const mirror = tickMirror(el, opts.axes.map((a) => a.label ?? ""));
  opts.hooks = { ...opts.hooks, draw: [...(opts.hooks?.draw ?? []), mirror] };
  const legend = opts.series.slice(1).map((s) => ({ label: s.label, color: s.stroke, dash: s.dash }));
  const u = new window.uPlot(opts, data, el);
  const unfollow = followWidth(u, el, opts.height);
  registry.set(name, u);
  return {
    u,
    png: () => uplotPng(u, opts.title, legend),
    destroy() {
      unfollow();
      registry.delete(name);
      u.destroy();
      el.replaceChildren();
    },
  };
}

// ---------------------------------------------------------------------------- PNG export
/**
 * A PNG of a uPlot: its canvas (plot, axes, tick labels) under the title and over a legend of
 * the series colours, on white. Resolves to a Blob.
 */
function uplotPng(u, title, legend) {
  const src = u.ctx.canvas;
  const r = src.width / u.width || 1; // device pixels per CSS pixel
  const titleH = title ? 30 * r : 0;
  const rowH = 22 * r;
  const c = document.createElement("canvas");
  const g = c.getContext("2d");
  const font = `${13 * r}px system-ui, "DejaVu Sans", sans-serif`;
  g.font = font;
  // lay the legend out in rows that fit the width
  const rows = [[]];
  let x = 10 * r;
  for (const item of legend) {
    const w = 26 * r + g.measureText(item.label).width + 18 * r;
    if (x + w > src.width && rows[rows.length - 1].length) {
      rows.push([]);
      x = 10 * r;
    }
    rows[rows.length - 1].push({ ...item, x });
    x += w;
  }
  c.width = src.width;
  c.height = titleH + src.height + rows.length * rowH + 6 * r;
  g.fillStyle = "#fff";
  g.fillRect(0, 0, c.width, c.height);
  g.fillStyle = "#1f2328";
  g.textBaseline = "middle";
  if (title) {
    g.font = `600 ${16 * r}px system-ui, "DejaVu Sans", sans-serif`;
    g.textAlign = "center";
    g.fillText(title, c.width / 2, titleH / 2);
  }
  g.drawImage(src, 0, titleH);
  g.font = font;
  g.textAlign = "left";
  rows.forEach((row, k) => {
    const y = titleH + src.height + rowH * (k + 0.5);
    for (const item of row) {
      g.strokeStyle = item.color ?? "#000";
      g.lineWidth = 2 * r;
      g.setLineDash((item.dash ?? []).map((v) => v * r));
      g.beginPath();
      g.moveTo(item.x, y);
      g.lineTo(item.x + 20 * r, y);
      g.stroke();
      g.setLineDash([]);
      g.fillStyle = "#1f2328";
      g.fillText(item.label, item.x + 26 * r, y);
    }
  });
  return new Promise((resolve, reject) => c.toBlob((b) => (b ? resolve(b) : reject(new Error("canvas.toBlob failed"))), "image/png"));
}

/** A PNG of a Plotly figure in `el` (Plotly.toImage at its shown size), as a Blob. */
export async function plotlyPng(el) {
  const url = await window.Plotly.toImage(el, { format: "png", width: el.clientWidth || 800, height: el._fullLayout?.height || 450, scale: 2 });
  const bytes = atob(url.slice(url.indexOf(",") + 1));
  const buf = new Uint8Array(bytes.length);
  for (let i = 0; i < bytes.length; i++) buf[i] = bytes.charCodeAt(i);
  return new Blob([buf], { type: "image/png" });
}

/**
 * A scrolling time chart of the last `windowS` seconds, wall-clock x axis.
 *
 * Memory is bounded: each series holds at most `capacity` points (oldest dropped in chunks)
 * and points older than the window are trimmed on every draw, so an hour of polling holds the
 * same few hundred numbers as the first minute.
 *
 * series: [{label, unit, digits, scale, color}], scales: {name: {label, side, minSpan,
 * fromZero}} (y axes; ticks and minimum span as chartOptions).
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

  /** The chart as a PNG Blob (title, plot, legend). */
  png() {
    return this.plot.png();
  }

  destroy() {
    this.plot.destroy();
  }
}

/**
 * A static uPlot of x (non-time, e.g. job time in s) against one or more series.
 * series: [{label, unit, digits, color, scale, dash}], scales: {key: {label, side, minSpan,
 * fromZero}}. `png()` resolves to the chart as a PNG Blob.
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
    png: plot.png,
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

/**
 * A Plotly axis in mm over the values of `arrays`: autoscaled, but at least MIN_SPAN.mm wide
 * (a flat path's side view shows ±1 mm, not nanometres), plain numbers (no SI prefix such as
 * "40µ" on a mm axis).
 */
export function mmAxis(title, arrays, minSpan = MIN_SPAN.mm) {
  let lo = Infinity;
  let hi = -Infinity;
  for (const a of arrays) {
    for (const v of a) {
      if (v < lo) lo = v;
      if (v > hi) hi = v;
    }
  }
  const axis = { title: { text: title }, exponentformat: "none", separatethousands: false };
  if (Number.isFinite(lo) && hi - lo < minSpan) {
    const mid = (lo + hi) / 2;
    return { ...axis, range: [mid - minSpan / 2, mid + minSpan / 2], autorange: false };
  }
  return { ...axis, autorange: true };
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
