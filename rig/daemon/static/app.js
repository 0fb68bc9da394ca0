// The operator page: the station's state, live from /api/events (server-sent events),
// Start and Abort through the API, the latest results with links to their reports.
"use strict";

const $ = (id) => document.getElementById(id);
const TOKEN_KEY = "rig-token";
const RESULT_ROWS = 12;
let status = null;     // the last /api/status document, kept current by the events
let etaAt = null;      // {wall_s, at}: the step's time left when the last progress came

// ------------------------------------------------------------------ formatting

function clock(iso) {
  if (!iso) return "";
  const d = new Date(iso);
  return d.toLocaleTimeString([], {hour: "2-digit", minute: "2-digit"});
}

function duration(seconds) {
  const s = Math.max(0, Math.round(seconds));
  const m = Math.floor(s / 60);
  return m >= 60 ? `${Math.floor(m / 60)} h ${m % 60} min`
                 : `${m}:${String(s % 60).padStart(2, "0")}`;
}

function degrees(value) {
  return value === null || value === undefined ? "—" : value.toFixed(3);
}

function cell(row, text, cls) {
  const td = row.insertCell();
  td.textContent = text;
  if (cls) td.className = cls;
  return td;
}

// ------------------------------------------------------------------ the big state

function timeLeft() {
  if (!etaAt) return "";
  const left = etaAt.wall_s - (Date.now() - etaAt.at) / 1000;
  return ` · ${duration(left)} left`;
}

function view(s) {
  // what the panel says: [css class, big word, detail line, reason line]
  const run = s.run, last = s.last_result, probe = s.probe || {};
  switch (s.state) {
    case "running": {
      const p = run && run.progress;
      const step = (run && run.step) || "starting";
      const detail = p && p.step === step
        ? `${step} · pose ${p.k} of ${p.n}${timeLeft()}` : step;
      return ["running", "RUNNING", detail, (run && run.message) || ""];
    }
    case "aborting":
      return ["aborting", "ABORTING", "stopping the stand…", ""];
    case "finished":
      return [last.status, last.status.toUpperCase(),
              `${last.serial || "probe"} · remove the probe`, last.reason || ""];
    case "ready":
      return ["idle", "READY", s.auto_start && !probe.note ? "starting…" : "press Start",
              probe.error || probe.note || ""];
    case "waiting-for-probe":
      return ["idle", "INSERT PROBE",
              s.auto_start ? "the calibration starts by itself" : "then press Start",
              last ? `last: ${last.serial || ""} ${last.status.toUpperCase()}` : ""];
    case "device-error": {
      const problems = Object.entries(s.devices)
        .filter(([, d]) => !d.ok).map(([name, d]) => `${name}: ${d.error || "not open"}`);
      return ["device-error", "DEVICE ERROR", "retrying…", problems.join(" · ")];
    }
    default:
      return ["idle", s.state.toUpperCase(), "", ""];
  }
}

function render() {
  if (!status) return;
  const [cls, word, detail, reason] = view(status);
  $("panel").className = `panel ${cls}`;
  $("state").textContent = word;
  $("detail").textContent = detail;
  $("reason").textContent = reason;
  const p = status.run && status.run.progress;
  $("bar").hidden = !(status.state === "running" && p);
  if (p) $("bar-fill").style.width = `${(100 * p.k) / p.n}%`;
  $("station").textContent = status.station + (status.sim ? " (simulated bench)" : "");
  $("probe").textContent = (status.probe && status.probe.serial) ||
    (status.probe && status.probe.present ? "unidentified" : "—");
  $("start").disabled = !["ready", "finished"].includes(status.state);
  $("abort").disabled = status.state !== "running";
  $("sim").hidden = !status.sim;
}

// ------------------------------------------------------------------ results

async function loadResults() {
  const response = await fetch("/api/runs?limit=200");
  if (!response.ok) return;
  const runs = await response.json();
  const today = new Date().toDateString();
  const counts = {};
  for (const r of runs) {
    if (new Date(r.started_at).toDateString() === today) {
      counts[r.status] = (counts[r.status] || 0) + 1;
    }
  }
  $("tally").textContent = Object.keys(counts).length
    ? "today: " + Object.entries(counts).map(([k, n]) => `${n} ${k}`).join(" · ") : "";
  const body = $("runs");
  body.replaceChildren();
  for (const r of runs.slice(0, RESULT_ROWS)) {
    const row = body.insertRow();
    cell(row, clock(r.started_at));
    cell(row, r.serial || "—");
    cell(row, r.procedure);
    cell(row, r.status.toUpperCase(), `v-${r.status}`);
    cell(row, degrees(r.max_inc_err_deg), "num");
    cell(row, degrees(r.max_az_err_deg), "num");
    const link = document.createElement("a");
    link.href = r.report;
    link.target = "_blank";
    link.textContent = "report";
    if (r.status !== "running") row.insertCell().append(link); else cell(row, "");
  }
}

// ------------------------------------------------------------------ requests

function askToken() {
  return new Promise((resolve) => {
    const dialog = $("token-dialog");
    $("token").value = "";
    dialog.onclose = () => {
      const token = dialog.returnValue === "ok" ? $("token").value.trim() : "";
      if (token) sessionStorage.setItem(TOKEN_KEY, token);
      resolve(token);
    };
    dialog.showModal();
  });
}

async function send(path, body) {
  // POST with the station token; asks for it when the daemon needs one (again if refused)
  for (let attempt = 0; attempt < 2; attempt++) {
    let token = sessionStorage.getItem(TOKEN_KEY);
    if (status && status.token_required && !token) token = await askToken();
    if (status && status.token_required && !token) return null;
    const headers = {"Content-Type": "application/json"};
    if (token) headers.Authorization = `Bearer ${token}`;
    const response = await fetch(path, {method: "POST", headers, body: JSON.stringify(body)});
    if (response.status === 401) {
      sessionStorage.removeItem(TOKEN_KEY);
      continue;
    }
    const doc = await response.json().catch(() => ({}));
    $("notice").textContent = response.ok ? "" : (doc.detail || `error ${response.status}`);
    return response.ok ? doc : null;
  }
  $("notice").textContent = "the token was refused";
  return null;
}

$("start").onclick = () => {
  send("/api/runs", {procedure: "eol", requested_by: "operator page"});
};
$("abort").onclick = () => {
  if (status && status.run && status.run.run_id) {
    send(`/api/runs/${status.run.run_id}/abort`, {});
  }
};
$("sim-insert").onclick = () => {
  send("/api/sim/probe", {action: "insert", serial: $("sim-serial").value.trim()});
};
$("sim-remove").onclick = () => send("/api/sim/probe", {action: "remove"});

// ------------------------------------------------------------------ live events

function connect() {
  const events = new EventSource("/api/events");
  const on = (kind, handler) => events.addEventListener(kind, (e) => {
    handler(JSON.parse(e.data));
    render();
  });
  events.onopen = () => {
    $("link").textContent = "live";
    $("link").className = "link";
  };
  events.onerror = () => {   // the browser reconnects by itself (Last-Event-ID)
    $("link").textContent = "reconnecting…";
    $("link").className = "link down";
  };
  on("status", (s) => {
    const wasRunning = status && status.run;
    status = s;
    if (!s.run) etaAt = null;
    if (wasRunning && !s.run) loadResults();
  });
  on("run_started", () => loadResults());
  on("step_started", (e) => {
    if (status && status.run) {
      status.run.step = e.data.step;
      status.run.progress = null;
      status.run.message = null;
    }
    etaAt = null;
  });
  on("progress", (e) => {
    if (status && status.run) {
      status.run.progress = e.data;
      status.run.message = null;  // a message stands until the next pose is done
    }
    etaAt = e.data.eta_wall_s === null ? null : {wall_s: e.data.eta_wall_s, at: Date.now()};
  });
  on("message", (e) => {
    if (status && status.run) status.run.message = e.data.text;
  });
  on("overflow", () => {});  // the stream ends; EventSource reconnects and catches up
}

setInterval(render, 1000);  // the time left counts down between progress events
connect();
loadResults();
