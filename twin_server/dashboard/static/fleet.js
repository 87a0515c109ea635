// Fleet view: polls GET /fleet every 100 ms on absolute deadlines (one request in flight at most),
// as the machine view polls its status. Every machine with its owner replica, controller state,
// link health, status age and job; the replicas with liveness, heartbeat age and busy workers.
// Rows are keyed by id and updated in place; the tables are rebuilt only when the set changes.

import { get, errorText, el, fmt, shortId, ViewLife } from "./api.js";

const POLL_MS = 100;
const CLIENT_STALE_S = 0.5; // no answer from the server this long: the whole view is stale
const STATUS_STALE_MS = 500; // as the server's status_stale_s default

/** Link health of one machine row: [badge class, text]. */
export function linkHealth(m) {
  if (!m.link_ok) return ["bad", m.status_age_ms === null ? "no data" : "down"];
  if (m.status_age_ms === null || m.status_age_ms > STATUS_STALE_MS) return ["bad", "STALE"];
  return ["ok", "live"];
}

export function mountFleet(main, ctx) {
  const f = {};
  f.mode = el("output", { id: "fleet-mode" }, "–");
  f.served = el("output", { id: "fleet-replica" }, "–");
  f.age = el("output", { id: "fleet-age" }, "–");
  f.badge = el("span", { class: "badge", id: "fleet-link" }, "no data yet");
  f.msg = el("p", { class: "msg", role: "status" });
  f.counts = el("output", { id: "fleet-counts" }, "–");
  f.machineBody = el("tbody");
  f.replicaBody = el("tbody");

  const th = (text, cls) => el("th", { scope: "col", class: cls }, text);
  const section = el(
    "section",
    { class: "view fleet", "aria-labelledby": "fleet-h" },
    el("h2", { id: "fleet-h" }, "Fleet"),
    el(
      "p",
      { class: "sub" },
      "mode ", f.mode, " · answered by replica ", f.served, " · ", f.counts, " · view age ", f.age, " ", f.badge,
    ),
    f.msg,
    el(
      "table",
      { class: "list", id: "fleet-machines" },
      el("caption", {}, "Machines: the replica that owns each (lease), the controller's state and link health"),
      el(
        "thead",
        {},
        el(
          "tr",
          {},
          th("machine"),
          th("owner replica"),
          th("lease expires in (ms)", "num"),
          th("state"),
          th("link"),
          th("status age (ms)", "num"),
          th("job"),
        ),
      ),
      f.machineBody,
    ),
    el(
      "table",
      { class: "list", id: "fleet-replicas" },
      el("caption", {}, "Replicas: twin servers sharing the database"),
      el(
        "thead",
        {},
        el(
          "tr",
          {},
          th("replica"),
          th("alive"),
          th("heartbeat age (ms)", "num"),
          th("workers busy", "num"),
          th("machines owned", "num"),
        ),
      ),
      f.replicaBody,
    ),
  );
  main.append(section);

  // ------------------------------------------------------------------ rows, keyed by id
  let machineKey = "";
  let replicaKey = "";
  const machineRows = new Map();
  const replicaRows = new Map();

  function machineRow(id) {
    const c = {
      owner: el("td", { class: "owner" }, "–"),
      lease: el("td", { class: "num lease" }, "–"),
      state: el("output", { class: "state" }, "–"),
      link: el("span", { class: "badge" }, "–"),
      age: el("td", { class: "num age" }, "–"),
      job: el("a", { href: "#/jobs" }, ""),
    };
    c.row = el(
      "tr",
      { "data-machine": id },
      el("th", { scope: "row" }, el("a", { href: `#/machine/${encodeURIComponent(id)}` }, id)),
      c.owner,
      c.lease,
      el("td", {}, c.state),
      el("td", {}, c.link),
      c.age,
      el("td", {}, c.job),
    );
    return c;
  }

  function replicaRow(id) {
    const c = {
      alive: el("span", { class: "badge" }, "–"),
      heartbeat: el("td", { class: "num" }, "–"),
      busy: el("td", { class: "num" }, "–"),
      owned: el("td", { class: "num" }, "–"),
      name: el("th", { scope: "row" }, id),
    };
    c.row = el("tr", { "data-replica": id }, c.name, el("td", {}, c.alive), c.heartbeat, c.busy, c.owned);
    return c;
  }

  function rebuild(body, rows, ids, make) {
    rows.clear();
    body.replaceChildren(...ids.map((id) => {
      const c = make(id);
      rows.set(id, c);
      return c.row;
    }));
  }

  function render(doc) {
    f.mode.textContent = doc.mode;
    f.served.textContent = doc.replica_id;
    const alive = doc.replicas.filter((r) => r.alive).length;
    f.counts.textContent = `${doc.machines.length} machines, ${alive} of ${doc.replicas.length} replicas alive`;

    const mKey = doc.machines.map((m) => m.machine_id).join("\n");
    if (mKey !== machineKey) {
      machineKey = mKey;
      rebuild(f.machineBody, machineRows, doc.machines.map((m) => m.machine_id), machineRow);
    }
    for (const m of doc.machines) {
      const c = machineRows.get(m.machine_id);
      c.owner.textContent = m.owner_replica ?? "none";
      c.owner.classList.toggle("warn", m.owner_replica === null);
      c.lease.textContent = fmt(m.lease_expires_in_ms, 0);
      c.state.textContent = m.state ?? "–";
      if (m.state) c.state.dataset.state = m.state;
      else delete c.state.dataset.state;
      const [cls, text] = linkHealth(m);
      c.link.className = `badge ${cls}`;
      c.link.textContent = text;
      c.age.textContent = fmt(m.status_age_ms, 0);
      c.row.classList.toggle("stale", cls !== "ok");
      c.job.textContent = m.job_id ? shortId(m.job_id) : "";
      c.job.href = m.job_id ? `#/jobs/${m.job_id}` : "#/jobs";
    }

    const rKey = doc.replicas.map((r) => r.id).join("\n");
    if (rKey !== replicaKey) {
      replicaKey = rKey;
      rebuild(f.replicaBody, replicaRows, doc.replicas.map((r) => r.id), replicaRow);
    }
    for (const r of doc.replicas) {
      const c = replicaRows.get(r.id);
      c.alive.className = `badge ${r.alive ? "ok" : "bad"}`;
      c.alive.textContent = r.alive ? "alive" : "dead";
      c.heartbeat.textContent = fmt(r.heartbeat_age_ms, 0);
      c.busy.textContent = `${r.workers_busy} of ${r.workers}`;
      c.owned.textContent = String(r.machines_owned);
      c.name.textContent = r.id === doc.replica_id ? `${r.id} (this one)` : r.id;
      c.row.classList.toggle("stale", !r.alive);
    }
  }

  function setStale(stale, text) {
    section.classList.toggle("stale", stale);
    f.badge.textContent = text;
    f.badge.className = `badge ${stale ? "bad" : "ok"}`;
  }

  // ------------------------------------------------------------------ poll loop
  const life = new ViewLife();
  let lastOkMs = 0;
  let due = performance.now();
  async function poll() {
    due += POLL_MS;
    try {
      const doc = await get("/fleet", { timeoutMs: 2000, signal: life.signal });
      if (!life.stopped) {
        lastOkMs = performance.now();
        ctx.stats.fleet = (ctx.stats.fleet ?? 0) + 1;
        render(doc);
        setStale(false, "live");
        f.msg.textContent = "";
      }
    } catch (err) {
      if (life.quiet(err)) return;
      ctx.stats.fleetErrors = (ctx.stats.fleetErrors ?? 0) + 1;
      setStale(true, "server unreachable");
      f.msg.textContent = `fleet: ${errorText(err)}`;
    }
    const now = performance.now();
    if (now - due > 1000) due = now; // fell far behind (server stalled): re-anchor, no burst
    life.later(poll, Math.max(0, due - now));
  }

  const watchdog = setInterval(() => {
    if (lastOkMs) {
      const ageS = (performance.now() - lastOkMs) / 1000;
      f.age.textContent = fmt(ageS, 1, "s");
      if (ageS > CLIENT_STALE_S) setStale(true, "STALE (no answer)");
    }
  }, 250);

  poll();
  return () => {
    life.stop();
    clearInterval(watchdog);
  };
}
