// The twin server's REST API (same origin only), error bodies, display formatting, and the
// lifetime of a mounted view (its requests and timers): the helpers every view shares.

export const API = "/api/v1";
const TOKEN_KEY = "contour-twin.api-token";

/** An error answer of the API: {detail, where} and the HTTP status. */
export class ApiError extends Error {
  constructor(status, detail, where) {
    super(detail);
    this.detail = detail;
    this.status = status;
    this.where = where ?? null;
  }
}

export function token() {
  return sessionStorage.getItem(TOKEN_KEY) || "";
}

export function setToken(value) {
  if (value) sessionStorage.setItem(TOKEN_KEY, value);
  else sessionStorage.removeItem(TOKEN_KEY);
}

/**
 * fetch `API + path` and parse JSON. `opts.timeoutMs` aborts a hanging request; `opts.signal`
 * cancels it (view left). Throws ApiError on an error status.
 */
export async function request(path, opts = {}) {
  const { method = "GET", body, headers = {}, timeoutMs = 10000, signal } = opts;
  const ctrl = new AbortController();
  const timer = setTimeout(() => ctrl.abort(new DOMException("timeout", "TimeoutError")), timeoutMs);
  const onAbort = () => ctrl.abort(signal.reason);
  if (signal) signal.addEventListener("abort", onAbort, { once: true });
  const h = { ...headers };
  if (method !== "GET" && token()) h.Authorization = `Bearer ${token()}`;
  let init = { method, headers: h, signal: ctrl.signal, cache: "no-store" };
  if (body instanceof FormData) init.body = body;
  else if (body !== undefined) {
    h["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  try {
    const res = await fetch(API + path, init);
    const text = await res.text();
    let doc = null;
    try {
      doc = text ? JSON.parse(text) : null;
    } catch {
      doc = { detail: text };
    }
    if (!res.ok) {
      throw new ApiError(res.status, doc?.detail ?? res.statusText, doc?.where);
    }
    return doc;
  } finally {
    clearTimeout(timer);
    if (signal) signal.removeEventListener("abort", onAbort);
  }
}

export const get = (path, opts) => request(path, opts);
export const post = (path, body, opts = {}) => request(path, { ...opts, method: "POST", body });

/** A user-facing text for an error, naming the HTTP status and the location. */
export function errorText(err) {
  if (err instanceof ApiError) {
    const hint = err.status === 401 ? " Enter the API token (top right)." : "";
    const where = err.where ? ` [at ${err.where}]` : "";
    return `HTTP ${err.status}: ${err.detail}${where}${hint}`;
  }
  if (err?.name === "TimeoutError") return "the twin server did not answer in time";
  return `the twin server is unreachable (${err?.message ?? err})`;
}

// ---------------------------------------------------------------------------- formatting
/** `value` with `digits` decimals and its unit, or an en dash when missing. */
export function fmt(value, digits, unit = "") {
  if (value === null || value === undefined || Number.isNaN(value)) return "–";
  const text = typeof value === "number" ? value.toFixed(digits) : String(value);
  return unit ? `${text} ${unit}` : text;
}

/** A table cell of a number shown with `digits` decimals; `data-value` keeps the unrounded number
 *  for the CSV export. */
export function numCell(value, digits, cls = "num") {
  const raw = typeof value === "number" && Number.isFinite(value) ? String(value) : null;
  return el("td", { class: cls, "data-value": raw }, fmt(value, digits));
}

/** mm/min per mm/s: the API and the twin keep feeds in mm/s (SI at the edge: mm); CNC users and
 *  the G-code F word read mm/min, so every feed is shown in it. */
export const MM_PER_MIN_PER_MM_PER_S = 60;

/** A feed given in mm/s, in mm/min (no decimals from 100 mm/min up, as an F word). */
export function feedMmPerMin(mmPerS) {
  if (typeof mmPerS !== "number" || !Number.isFinite(mmPerS)) return null;
  return mmPerS * MM_PER_MIN_PER_MM_PER_S;
}

export function fmtFeed(mmPerS, withUnit = true) {
  const v = feedMmPerMin(mmPerS);
  return fmt(v, v !== null && Math.abs(v) < 100 ? 1 : 0, withUnit ? "mm/min" : "");
}

export function shortId(id) {
  return id ? id.slice(0, 8) : "–";
}

export function modeLabel(job) {
  if (!job) return "–";
  return job.mode === "mpcc+feedback" ? `mpcc+feedback (K_ce ${job.k_ce})` : job.mode;
}

export function localTime(iso) {
  return iso ? new Date(iso).toLocaleString() : "–";
}

/** Create an element: el("td", {class: "num"}, "text", child, ...). */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === null || v === undefined || v === false) continue;
    if (k === "class") node.className = v;
    else if (k === "text") node.textContent = v;
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children) {
    if (c === null || c === undefined) continue;
    node.append(c instanceof Node ? c : String(c));
  }
  return node;
}

export const TERMINAL = new Set(["done", "failed", "cancelled"]);

/** Stored toolpaths by id ({name, summary, ...}); a failed request leaves the map empty (they
 *  label and annotate, nothing depends on them). */
export async function toolpathsById(signal) {
  const byId = new Map();
  try {
    for (const t of await get("/toolpaths", { signal })) byId.set(t.id, t);
  } catch {
    /* labels are cosmetic */
  }
  return byId;
}

/** Toolpath names by id, for labels. */
export async function toolpathNames(signal) {
  return new Map([...(await toolpathsById(signal))].map(([id, t]) => [id, t.name]));
}

// ---------------------------------------------------------------------------- view lifetime
/**
 * What a mounted view owns until it is unmounted: the AbortSignal of its requests and its
 * timers. `later(fn, ms)` runs `fn` only if the view is still mounted by then; `stop()`, called
 * by the view's unmount function, aborts the requests and clears the timers.
 */
export class ViewLife {
  constructor() {
    this.aborter = new AbortController();
    this.timers = new Set();
    this.stopped = false;
  }

  get signal() {
    return this.aborter.signal;
  }

  /** Run `fn` after `ms` unless the view is gone; returns the timer for `cancel`. */
  later(fn, ms) {
    const t = setTimeout(() => {
      this.timers.delete(t);
      if (!this.stopped) fn();
    }, ms);
    this.timers.add(t);
    return t;
  }

  cancel(t) {
    clearTimeout(t);
    this.timers.delete(t);
  }

  /** Whether `err` only says the view went away (unmounted, request aborted): show nothing. */
  quiet(err) {
    return this.stopped || err?.name === "AbortError";
  }

  stop() {
    this.stopped = true;
    this.aborter.abort();
    for (const t of this.timers) clearTimeout(t);
    this.timers.clear();
  }
}

/** A ratio up to 1 + this counts as within its limit (shared/command_limits.py USAGE_SLACK). */
const LIMIT_SLACK = 1e-6;

/** Per-axis peak usage of the command limits (ratio to the limit) of one or more streams:
 *  rows [[label, usage]] with usage = {velocity: {X: r, ...}, acceleration, jerk, max_ratio}. */
export function limitTable(id, caption, rows) {
  const axes = ["X", "Y", "Z", "A", "C"];
  const kinds = ["velocity", "acceleration", "jerk"];
  const body = [];
  for (const [label, usage] of rows) {
    if (!usage) continue;
    for (const kind of kinds) {
      body.push(
        el(
          "tr",
          {},
          el("th", { scope: "row" }, `${label} ${kind}`),
          ...axes.map((a) => {
            const r = usage[kind]?.[a];
            return numCell(r, 3, r > 1 + LIMIT_SLACK ? "num over" : "num");
          }),
        ),
      );
    }
  }
  return el(
    "table",
    { class: "list figures", id },
    el("caption", {}, caption),
    el("thead", {}, el("tr", {}, el("th", { scope: "col" }, "limit used (ratio)"), ...axes.map((a) => el("th", { scope: "col", class: "num" }, a)))),
    el("tbody", {}, ...body),
  );
}
