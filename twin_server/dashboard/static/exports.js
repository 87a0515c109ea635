// Exports from the pages: CSV of tables (the values behind the shown figures, full precision)
// and of plotted data, PNG of charts, and links to the API's own CSV of a job's samples. All is
// built in the page from what it already has, or fetched from this server only.

import { el, shortId } from "./api.js";

/** Cycles per samples CSV file (the API refuses more than TWIN_MAX_SAMPLE_QUERY_CYCLES). */
export const SAMPLES_CSV_PART_CYCLES = 100_000;

/** Offer `blob` as a download named `filename` (an <a download> on an object URL). */
export function saveBlob(blob, filename) {
  const url = URL.createObjectURL(blob);
  const a = el("a", { href: url, download: filename, hidden: true });
  document.body.append(a);
  a.click();
  a.remove();
  // the download has started from the URL by the next task; free it a little later
  setTimeout(() => URL.revokeObjectURL(url), 10_000);
}

function csvField(v) {
  const t = v === null || v === undefined ? "" : String(v);
  return /[",\r\n]/.test(t) ? `"${t.replaceAll('"', '""')}"` : t;
}

/**
 * CSV text (RFC 4180, CRLF) of `rows` (arrays of cells; the first is the header), with a UTF-8
 * byte-order mark so that spreadsheet programs read the units (µm) right.
 */
export function csvText(rows) {
  return "\ufeff" + rows.map((r) => r.map(csvField).join(",")).join("\r\n") + "\r\n";
}

export function csvBlob(rows) {
  return new Blob([csvText(rows)], { type: "text/csv;charset=utf-8" });
}

/** A cell's value for CSV: its `data-value` (unrounded number) if any, else its text; "–" (no
 *  value) becomes empty. */
function cellValue(cell) {
  if (cell.dataset.value !== undefined) return cell.dataset.value;
  const t = cell.textContent.trim();
  return t === "–" ? "" : t;
}

/** The rows of an HTML table (header rows of <thead>, then <tbody>) for csvText. */
export function tableRows(table) {
  return [...table.querySelectorAll("thead tr, tbody tr")].map((tr) => [...tr.cells].map(cellValue));
}

function exportButton(label, title, onClick, attrs) {
  const b = el("button", { type: "button", class: "export-btn", title, "aria-label": title, ...attrs }, label);
  b.addEventListener("click", async () => {
    b.disabled = true;
    try {
      await onClick();
    } catch (err) {
      b.title = `${title}: failed (${err?.message ?? err})`;
      console.error(err);
    } finally {
      b.disabled = false;
    }
  });
  return b;
}

/** A "CSV" button that downloads `table` (an element, or a function returning one). */
export function tableCsvButton(table, filename, what) {
  return exportButton("CSV", `Download ${what} as CSV`, () => {
    const t = typeof table === "function" ? table() : table;
    saveBlob(csvBlob(tableRows(t)), filename);
  }, { "data-export": "csv", "data-file": filename });
}

/** A button (`label`) that downloads `rows()` (arrays, header first) as CSV. */
export function rowsCsvButton(rows, filename, what, label = "CSV") {
  return exportButton(label, `Download ${what} as CSV`, () => saveBlob(csvBlob(rows()), filename), { "data-export": "csv", "data-file": filename });
}

/** A "PNG" button that downloads `png()` (a Promise of a PNG Blob) as `filename`. */
export function pngButton(png, filename, what, chart) {
  return exportButton("PNG", `Download ${what} as PNG`, async () => saveBlob(await png(), filename), {
    "data-export": "png",
    "data-chart": chart,
    "data-file": filename,
  });
}

/** Links to the API's CSV of a job's samples (all ST_TwinSample members, SI units), one per
 *  SAMPLES_CSV_PART_CYCLES cycles. */
export function samplesCsvLinks(api, jobId, cycles) {
  const n = Math.max(1, cycles);
  const parts = Math.ceil(n / SAMPLES_CSV_PART_CYCLES);
  const links = [];
  for (let k = 0; k < parts; k++) {
    const from = k * SAMPLES_CSV_PART_CYCLES;
    const to = Math.min(n, from + SAMPLES_CSV_PART_CYCLES);
    const label = parts === 1 ? "Samples CSV" : `Samples CSV, cycles ${from}–${to - 1}`;
    links.push(
      el(
        "a",
        {
          class: "export-link",
          href: `${api}/jobs/${jobId}/samples?format=csv&from=${from}&to=${to}`,
          download: `job-${shortId(jobId)}-samples${parts === 1 ? "" : `-${from}`}.csv`,
          "data-export": "samples-csv",
        },
        label,
      ),
    );
  }
  return links;
}

/** A row of export controls under a chart or table. */
export function exportBar(...items) {
  return el("div", { class: "export" }, ...items);
}
