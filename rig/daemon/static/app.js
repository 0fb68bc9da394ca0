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
  // the station's locale ([daemon] locale, else the browser's), always 24 h
  if (!iso) return "";
  const locale = (status && status.locale) || undefined;
  return new Date(iso).toLocaleTimeString(locale, {
    hour: "2-digit", minute: "2-digit", hourCycle: "h23"});
}

function startOfToday() {
  // local midnight as a UTC instant: the records are ordered by UTC times
  const now = new Date();
  return new Date(now.getFullYear(), now.getMonth(), now.getDate()).toISOString();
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

function progressOf(run) {
  // how far the step is: poses counted, or (a thermal step: no poses) the probe's temperature
  const p = run && run.progress;
  if (!p || p.step !== run.step) return "";
  if (p.k != null) return ` · pose ${p.k} of ${p.n}${timeLeft()}`;
  if (p.probe_c == null) return "";
  const target = p.target_c == null ? "" : ` → ${p.target_c} °C`;
  return ` · probe ${p.probe_c.toFixed(1)} °C${target}`;
}

function timeLeft() {
  if (!etaAt) return "";
  const left = etaAt.wall_s - (Date.now() - etaAt.at) / 1000;
  return ` · ${duration(left)} left`;
}

function elapsed(run) {
  return run && run.started_at ? ` · ${duration((Date.now() - Date.parse(run.started_at)) / 1000)} elapsed` : "";
}

function stepOf(run) {
  // "step 2 of 5 · capture"
  const step = (run && run.step) || "starting";
  const steps = (run && run.steps) || [];
  const k = steps.indexOf(step);
  return k < 0 ? step : `step ${k + 1} of ${steps.length} · ${step}`;
}

function errorsAgainstLimits(last) {
  // "INC 0.007° / ±0.1° · TF 0.010° / ±0.5° · AZ 0.019° / ±1.5°"
  const limits = (status && status.limits) || {};
  const parts = [];
  for (const [name, key, limit] of [["INC", "max_inc_err_deg", "inclination_deg"],
                                    ["TF", "max_tf_err_deg", "toolface_deg"],
                                    ["AZ", "max_az_err_deg", "azimuth_deg"]]) {
    const v = last[key];
    if (v === null || v === undefined) continue;
    const over = limits[limit] !== undefined && v > limits[limit];
    parts.push(`${name} ${v.toFixed(3)}°${limits[limit] !== undefined ? ` / ±${limits[limit]}°` : ""}${over ? " ✗" : ""}`);
  }
  return parts.join(" · ");
}

// FAIL judges the unit (rework it); ERROR is the station's (call maintenance if the
// instruction does not clear it): their own words and colours
const VERDICT_WORDS = {pass: "PASS", fail: "FAIL", error: "ERROR", aborted: "ABORTED",
                       interrupted: "INTERRUPTED"};
const VERDICT_MEANS = {
  fail: "the unit failed its check",
  error: "a station problem, not the unit's: it was not judged",
  aborted: "stopped: the unit was not judged",
};

function view(s) {
  // what the panel says: [css class, big word, detail line, reason line, instruction]
  const run = s.run, last = s.last_result, probe = s.probe || {};
  switch (s.state) {
    case "running": {
      const detail = stepOf(run) + progressOf(run);
      return ["running", "RUNNING", detail + elapsed(run), (run && run.message) || "", ""];
    }
    case "aborting":
      return ["aborting", "ABORTING", "stopping the stand…", "", ""];
    case "finished":
      return [last.status, VERDICT_WORDS[last.status] || last.status.toUpperCase(),
              `${last.serial || "probe"}${errorsAgainstLimits(last) ? " · " + errorsAgainstLimits(last) : ""}` +
              (VERDICT_MEANS[last.status] ? ` · ${VERDICT_MEANS[last.status]}` : ""),
              last.reason || "", last.instruction || "remove the probe"];
    case "ready":
      return ["idle", "READY", standWarning(s) ? "nothing starts until the stand is reset" :
              waitsForPerson(s) ? "sign in to start" :
              s.auto_start && !probe.note ? "starting…" : "press Start",
              probe.error || probe.note || "", ""];
    case "waiting-for-probe":
      return ["idle", "INSERT PROBE",
              standWarning(s) ? "nothing starts until the stand is reset" :
              waitsForPerson(s) ? "sign in, then insert the probe" :
              s.auto_start ? "the calibration starts by itself" : "then press Start",
              last ? `last: ${last.serial || ""} ${last.status.toUpperCase()}` : "", ""];
    case "device-error": {
      const problems = Object.entries(s.devices)
        .filter(([, d]) => !d.ok).map(([name, d]) => `${name}: ${d.error || "not open"}`);
      return ["device-error", "DEVICE ERROR", "retrying… · the station, not the unit",
              problems.join(" · "), "if it does not clear, call maintenance"];
    }
    default:
      return ["idle", s.state.toUpperCase(), "", "", ""];
  }
}

function waitsForPerson(s) {
  // [operator] require_identity and nobody at the station: nothing starts, by itself or not
  return !!(s.operator && s.operator.required && !s.operator.name);
}

function standWarning(s) {
  // what the idle stand's own status says must be done before the next run
  const stand = (s.devices || {}).stand || {};
  if (stand.estop) {
    return "the emergency stop is pressed: release it and reset the stand's alarm before the next run";
  }
  if (stand.alarm) {
    const which = (stand.alarms || []).join(", ");
    return `the stand is in alarm${which ? ` (${which})` : ""}: reset it before the next run`;
  }
  return "";
}

function render() {
  if (!status) return;
  const [cls, word, detail, reason, said] = view(status);
  const warning = ["ready", "waiting-for-probe", "finished"].includes(status.state)
    ? standWarning(status) : "";
  const instruction = warning && !said.startsWith("release the emergency stop")
    ? (said ? `${warning} · then ${said}` : warning) : said;
  $("panel").className = `panel ${cls}`;
  $("state").textContent = word;
  $("detail").textContent = detail;
  $("reason").textContent = reason;
  $("instruction").textContent = instruction;
  $("instruction").hidden = !instruction;
  const p = status.run && status.run.progress;
  const counted = p && p.k != null && p.n;
  $("bar").hidden = !(status.state === "running" && counted);
  if (counted) $("bar-fill").style.width = `${(100 * p.k) / p.n}%`;
  $("station").textContent = status.station + (status.sim ? " (simulated bench)" : "");
  $("probe").textContent = (status.probe && status.probe.serial) ||
    (status.probe && status.probe.present ? "unidentified" : "—");
  // after a verdict the unit is taken out, or calibrated again only when the operator says so
  // (the API refuses without "again"); after an error or an abort it may start again; with
  // [operator] require_identity, Start waits for someone to be named too
  const again = startAgain(status);
  const unnamed = !operatorName() && status.operator && status.operator.required;
  const idle = status.state === "ready" || status.state === "finished";
  // an e-stop or an alarm still latched: nothing may start (the instruction says what to do)
  const latched = !!standWarning(status);
  // a verdict whose next step is another unit: "again" is there, but not the big green one
  const aside = again && status.last_result.next === "remove";
  $("start").textContent = again === null ? "Start" : aside ? "Calibrate again anyway…" :
    again ? "Calibrate again…" : "Start again";
  $("start").classList.toggle("secondary", !!aside);
  $("start").disabled = !idle || unnamed || latched;
  $("qualify").disabled = !idle || latched;
  // a temperature calibration writes the probe: a fresh insertion (or one not judged yet)
  $("thermal").disabled = !idle || latched || unnamed || again === true;
  $("check").hidden = !(status.checks && status.checks.enabled);
  $("check").disabled = !idle || latched;
  $("abort").disabled = status.state !== "running";
  renderQualification(status.qualification, status.seat_warning, status.checks);
  $("sim").hidden = !status.sim;
  renderOperator();
  renderPrompt();
  renderPromptLeft();
}

function startAgain(s) {
  // null: a first start; true: the unit has a verdict (ask first); false: start again
  if (s.state !== "finished" || !s.last_result) return null;
  return ["pass", "fail"].includes(s.last_result.status);
}

// ------------------------------------------------------------------ who is at the station

let you = {signed_in: false};  // who this browser is signed in as (GET /api/session)

function operatorName() {
  return (status && status.operator && status.operator.name) || null;
}

function accounts() {
  // the station has accounts: people sign in with their badge or name and a PIN
  return !!(status && status.accounts);
}

async function loadYou() {
  const response = await fetch("/api/session");
  if (response.ok) you = await response.json();
  render();
}

function renderOperator() {
  const signedIn = accounts() ? you.signed_in : !!operatorName();
  const name = accounts() ? (you.signed_in ? you.name : null) : operatorName();
  $("who-name").textContent = name ? `signed in: ${name}` :
    accounts() && operatorName() ? `operator ${operatorName()}` : "";
  $("operator").hidden = signedIn;
  $("pin").hidden = signedIn || !accounts();
  $("who-ok").hidden = signedIn;
  $("who-out").hidden = !signedIn;
  $("who").classList.toggle("missing", !operatorName() && !!(status.operator && status.operator.required));
}

function named(doc, key) {
  // without accounts, the operator's name with a request; a session speaks for itself
  if (you.signed_in) return doc;
  const name = operatorName();
  return name ? {...doc, [key]: name} : doc;
}

$("who").onsubmit = async (e) => {
  e.preventDefault();
  const login = $("operator").value.trim();
  if (!login) return;
  if (!accounts()) {
    if (await send("/api/operator", {name: login})) $("operator").value = "";
    return;
  }
  if (!$("pin").value) {  // a badge scanner presses Enter after the badge: the PIN next
    $("pin").focus();
    return;
  }
  const response = await fetch("/api/session", {
    method: "POST", headers: {"Content-Type": "application/json"},
    body: JSON.stringify({login, credential: $("pin").value})});
  const doc = await response.json().catch(() => ({}));
  $("pin").value = "";
  if (!response.ok) {
    $("notice").textContent = doc.detail || `error ${response.status}`;
    return;
  }
  $("notice").textContent = "";
  $("operator").value = "";
  you = doc;
  render();
  loadResults();  // what a row offers depends on who is signed in
};
$("who-out").onclick = async () => {
  if (!accounts()) {
    send("/api/operator", {name: null});
    return;
  }
  await send("/api/session/end", {});
  you = {signed_in: false};
  render();
  loadResults();
};

function renderQualification(q, seatWarning, checks) {
  // the station's qualification: why an EOL is refused (or warned), or how old it is;
  // the seat's watch between qualifications (the magnetometer biases shifted) on top;
  // its intermediate checks: a failed or due check first, else when the next one is due
  const banner = $("qualification");
  if (checks && checks.enabled && (checks.state === "failed" || checks.state === "due")) {
    banner.hidden = false;
    banner.className = `qualification ${checks.refused ? "refused" : "warn"}`;
    banner.textContent = (checks.state === "failed" ? "CHECK FAILED: the EOL is refused"
      : checks.refused ? "CHECK DUE: the EOL is refused" : "check due") + ` — ${checks.reason}`;
    return;
  }
  if (seatWarning) {
    banner.hidden = false;
    banner.className = "qualification warn";
    banner.textContent = seatWarning;
    return;
  }
  if (!q || (q.state === "none" && !q.required)) {
    banner.hidden = true;
    return;
  }
  banner.hidden = false;
  const refused = q.required && q.state !== "valid" && q.on_stale === "refuse";
  banner.className = `qualification ${q.state === "valid" ? "ok" : refused ? "refused" : "warn"}`;
  if (q.state === "valid") {
    banner.textContent = `station qualified ${duration(3600 * q.age_h)} ago` +
      ` (run ${q.run_id}) · valid for ${q.max_age_h} h` + nextCheck(checks);
  } else {
    banner.textContent = `${refused ? "NOT QUALIFIED: the EOL is refused" : "qualification"}` +
      ` — ${q.reason}`;
  }
}

function nextCheck(checks) {
  // when the station's next intermediate check is due ("" without checks)
  if (!checks || checks.state !== "ok") return "";
  const when = [];
  if (checks.runs_left !== null) when.push(`after ${checks.runs_left} more EOLs`);
  if (checks.next_due_at) when.push(`at ${clock(checks.next_due_at)}`);
  return when.length ? ` · next check due ${when.join(" or ")}` : "";
}

// ------------------------------------------------------------------ operator prompts

let shownPrompt = null;  // the id of the question the dialog shows
let promptDeadline = null;  // {id, at}: when the shown question times out (browser clock)

function renderPromptLeft() {
  // the time left to answer, counted down between status updates
  const prompt = status && status.run && status.run.prompt;
  const left = $("prompt-left");
  if (!prompt || !promptDeadline || promptDeadline.id !== prompt.id) {
    left.textContent = "";
    return;
  }
  const seconds = (promptDeadline.at - Date.now()) / 1000;
  left.textContent = `${duration(seconds)} left to answer, then the run is aborted`;
  left.className = seconds < 60 ? "prompt-left urgent" : "prompt-left";
}

function renderPrompt() {
  const prompt = status && status.run && status.run.prompt;
  const dialog = $("prompt-dialog");
  if (!prompt) {
    if (dialog.open) dialog.close();
    shownPrompt = null;
    return;
  }
  if (shownPrompt === prompt.id && dialog.open) return;
  shownPrompt = prompt.id;
  $("prompt-message").textContent = prompt.message;
  $("prompt-error").textContent = "";
  const choices = $("prompt-choices");
  choices.replaceChildren();
  for (const choice of prompt.choices || []) {
    const button = document.createElement("button");
    button.type = "button";
    button.className = "choice";
    button.textContent = choice;
    button.onclick = () => answer(prompt, choice);
    choices.append(button);
  }
  const typed = !(prompt.choices || []).length;
  $("prompt-form").hidden = !typed;
  if (typed) {
    $("prompt-text").value = "";
    $("prompt-text").placeholder = prompt.placeholder || "";
    $("prompt-form").onsubmit = (e) => {
      e.preventDefault();
      answer(prompt, $("prompt-text").value.trim());
    };
  }
  if (!dialog.open) dialog.showModal();
  if (typed) $("prompt-text").focus();
}

async function answer(prompt, text) {
  const run = status && status.run;
  if (!run) return;
  const doc = await send(`/api/runs/${run.run_id}/prompts/${prompt.id}`,
                         named({answer: text}, "by"));
  if (!doc) $("prompt-error").textContent = $("notice").textContent;
}

// ------------------------------------------------------------------ results

async function loadTally() {
  // today's units (not procedures) and their first-pass yield, from the station's stats
  const response = await fetch(`/api/stats?since=${encodeURIComponent(startOfToday())}`);
  if (!response.ok) return;
  const y = (await response.json()).yields;
  const pct = (x) => x === null ? "—" : `${Math.round(100 * x)} %`;
  $("tally").textContent = y.units
    ? `today: ${y.units} unit${y.units === 1 ? "" : "s"} · ${y.calibrated} calibrated · ` +
      `first-pass yield ${pct(y.first_pass_yield)}` : "today: no units yet";
}

function runningRow(body) {
  // the run in progress heads the table, before it has a record to list
  const run = status && status.run;
  if (!run || !run.run_id) return null;
  const row = body.insertRow();
  row.className = "running-row";
  cell(row, clock(run.started_at));
  cell(row, (status.probe && status.probe.serial) || "—");
  cell(row, run.procedure);
  cell(row, "RUNNING", "v-running");
  cell(row, "", "num");
  cell(row, "", "num");
  cell(row, "", "num");
  cell(row, "");
  return run.run_id;
}

async function loadResults() {
  loadTally();
  const response = await fetch(`/api/runs?limit=${RESULT_ROWS + 1}`);
  if (!response.ok) return;
  const runs = await response.json();
  const body = $("runs");
  body.replaceChildren();
  const active = runningRow(body);
  for (const r of runs.filter((r) => r.run_id !== active).slice(0, RESULT_ROWS)) {
    const row = body.insertRow();
    cell(row, clock(r.started_at));
    cell(row, r.serial || "—");
    cell(row, r.procedure);
    cell(row, r.status.toUpperCase(), `v-${r.status}`);
    cell(row, degrees(r.max_inc_err_deg), "num");
    cell(row, degrees(r.max_tf_err_deg), "num");
    cell(row, degrees(r.max_az_err_deg), "num");
    const link = document.createElement("a");
    link.href = r.report;
    link.target = "_blank";
    link.textContent = r.release === "awaiting" ? "certificate (awaiting release)" :
      r.release === "withdrawn" ? "certificate (WITHDRAWN)" : "report";
    if (r.status !== "running") {
      const td = row.insertCell();
      td.append(link);
      if (r.release === "awaiting") td.append(" ", signButton(r, "release"));
      // a quality account signed in may withdraw a certificate (it signs in the dialog)
      if (you.signed_in && you.may_release && r.release !== "withdrawn" &&
          CERTIFIED.includes(r.procedure) && ["pass", "fail"].includes(r.status)) {
        td.append(" ", signButton(r, "withdraw"));
      }
    } else {
      cell(row, "");
    }
  }
}

const CERTIFIED = ["eol", "verify", "thermal"];  // their reports are certificates
// what each signature on a run says; its dialog takes the signer's account, their own
// credential and why (rig.daemon.signatures)
const SIGNATURES = {
  release: {
    button: "Release…", ok: "Sign and release",
    what: (r) => `Release the certificate of ${r.serial || "the probe"}, run ${r.run_id}`,
    meaning: "Signing releases the certificate: you have reviewed the results, and it is " +
      "valid from now. Your own account, not the one who calibrated it.",
    done: (doc) => `released: signed by ${doc.by} (${doc.account}) at ${clock(doc.at)}`,
  },
  withdraw: {
    button: "Withdraw…", ok: "Sign and withdraw",
    what: (r) => `Withdraw the certificate of ${r.serial || "the probe"}, run ${r.run_id}`,
    meaning: "Signing withdraws the certificate: it is no longer valid from now, and " +
      "every page of it says WITHDRAWN. A quality account's signature, with the reason.",
    done: (doc) => `withdrawn: signed by ${doc.withdrawal.name} ` +
      `(${doc.withdrawal.account}) at ${clock(doc.withdrawal.at)}`,
  },
};

function signButton(r, act) {
  // a signature: the signer's own account and credential, and why
  const sign = SIGNATURES[act];
  const button = document.createElement("button");
  button.type = "button";
  button.className = `sign ${act}`;
  button.textContent = sign.button;
  button.onclick = () => {
    const dialog = $("release-dialog");
    $("release-what").textContent = sign.what(r);
    $("release-meaning").textContent = sign.meaning;
    $("release-ok").textContent = sign.ok;
    $("release-by").value = you.signed_in && you.may_release ? you.account : "";
    $("release-credential").value = "";
    $("release-reason").value = "";
    $("release-error").textContent = "";
    $("release-progress").textContent = "";
    $("release-ok").hidden = false;
    $("release-ok").disabled = false;
    $("release-form").onsubmit = async (e) => {
      if (e.submitter && e.submitter.value === "cancel") return;
      e.preventDefault();
      $("release-error").textContent = "";
      $("release-ok").disabled = true;
      $("release-progress").textContent = "signing, and printing the certificate anew…";
      const doc = await send(`/api/runs/${r.run_id}/${act}`, {
        by: $("release-by").value.trim(), credential: $("release-credential").value,
        reason: $("release-reason").value.trim()}, {signing: true});
      $("release-credential").value = "";
      $("release-ok").disabled = false;
      if (!doc) {
        $("release-progress").textContent = "";
        $("release-error").textContent = $("notice").textContent;
        $("notice").textContent = "";
        return;
      }
      $("release-progress").textContent = sign.done(doc);
      $("release-ok").hidden = true;
      loadResults();
    };
    dialog.showModal();
  };
  return button;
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

async function send(path, body, how = {}) {
  // POST as the signed-in person (their session cookie), else with the station token,
  // asked for when the daemon needs one (again if refused); a signature needs neither
  for (let attempt = 0; attempt < 2; attempt++) {
    let token = sessionStorage.getItem(TOKEN_KEY);
    const person = you.signed_in || how.signing;
    if (status && status.token_required && !token && !person) token = await askToken();
    if (status && status.token_required && !token && !person) return null;
    const headers = {"Content-Type": "application/json"};
    if (token && !how.signing) headers.Authorization = `Bearer ${token}`;
    const response = await fetch(path, {method: "POST", headers, body: JSON.stringify(body)});
    if (response.status === 401 && you.signed_in && !token && !how.signing) {
      you = {signed_in: false};  // the session ended (expired, or signed out elsewhere)
      render();
      $("notice").textContent = "your sign-in has ended: sign in again";
      return null;
    }
    if (response.status === 401 && !how.signing) {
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
  unlockSound();
  const again = status ? startAgain(status) : null;
  if (!again) {
    send("/api/runs", named({procedure: "eol"}, "requested_by"));
    return;
  }
  const last = status.last_result;
  $("again-message").textContent = `${last.serial || "This probe"} has a verdict already ` +
    `(${last.status.toUpperCase()}, run ${last.run_id}). Calibrate it again?`;
  $("again-dialog").showModal();
};
$("again-dialog").onclose = () => {
  if ($("again-dialog").returnValue === "again") {
    send("/api/runs", named({procedure: "eol", again: true}, "requested_by"));
  }
};
$("qualify").onclick = () => {
  unlockSound();
  send("/api/runs", named({procedure: "qualify"}, "requested_by"));
};
$("check").onclick = () => {
  // the page asks for the check standard: it is what the check identifies and measures
  unlockSound();
  const standard = (status && status.checks && status.checks.standard) || "";
  $("check-message").textContent = `Put the check standard ${standard} in the fixture and ` +
    "clamp it, then check the station (about a minute of stand time).";
  $("check-dialog").showModal();
};
$("check-dialog").onclose = () => {
  if ($("check-dialog").returnValue === "check") {
    send("/api/runs", named({procedure: "check"}, "requested_by"));
  }
};
$("thermal").onclick = () => {
  unlockSound();
  send("/api/runs", named({procedure: "thermal"}, "requested_by"));
};
$("abort").onclick = () => {
  if (status && status.run && status.run.run_id) {
    send(`/api/runs/${status.run.run_id}/abort`,
         named({reason: "aborted on the operator page"}, "by"));
  }
};
$("sim-insert").onclick = () => {
  send("/api/sim/probe", {action: "insert", serial: $("sim-serial").value.trim()});
};
$("sim-remove").onclick = () => send("/api/sim/probe", {action: "remove"});
$("prompt-abort").onclick = () => $("abort").onclick();

// ------------------------------------------------------------------ the end-of-run sound

let audio = null;  // browsers let a page play sound once a person has pressed something

function unlockSound() {
  if (!audio && window.AudioContext) audio = new AudioContext();
  if (audio && audio.state === "suspended") audio.resume();
}
document.addEventListener("pointerdown", unlockSound);

// [daemon] end_sound: "verdict" (the outcome in tones), "beep" (one tone), "off"
const TONES = {  // [frequency Hz, start s, length s]
  pass: [[660, 0, 0.15], [880, 0.17, 0.3]],
  fail: [[330, 0, 0.25], [330, 0.35, 0.25]],
  other: [[220, 0, 0.7]],
  beep: [[660, 0, 0.3]],
};

function endSound(outcome) {
  const how = (status && status.end_sound) || "verdict";
  if (how === "off") return;
  const tones = how === "beep" ? TONES.beep : TONES[outcome] || TONES.other;
  // what was played, for whoever checks the page (and its tests)
  document.body.dataset.endSound = `${how}:${outcome}`;
  if (!audio && window.AudioContext) audio = new AudioContext();
  if (!audio) return;
  for (const [frequency, start, length] of tones) {
    const osc = audio.createOscillator(), gain = audio.createGain();
    osc.frequency.value = frequency;
    gain.gain.value = 0.25;
    osc.connect(gain).connect(audio.destination);
    osc.start(audio.currentTime + start);
    osc.stop(audio.currentTime + start + length);
  }
}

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
    const prompt = s.run && s.run.prompt;
    if (prompt && typeof prompt.left_s === "number") {
      promptDeadline = {id: prompt.id, at: Date.now() + 1000 * prompt.left_s};
    } else if (!prompt) {
      promptDeadline = null;
    }
    if (wasRunning && !s.run) {
      loadResults();
      if (s.last_result) endSound(s.last_result.status);
    }
  });
  on("run_started", () => loadResults());
  on("step_ended", (e) => { if (e.data.step === "identify") loadResults(); });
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
    etaAt = e.data.eta_wall_s == null ? null : {wall_s: e.data.eta_wall_s, at: Date.now()};
  });
  on("message", (e) => {
    if (status && status.run) status.run.message = e.data.text;
  });
  on("prompt", (e) => {
    if (status && status.run) status.run.prompt = e.data;
  });
  on("prompt_ended", () => {
    if (status && status.run) status.run.prompt = null;
  });
  on("overflow", () => {});  // the stream ends; EventSource reconnects and catches up
}

setInterval(render, 1000);  // the time left counts down between progress events
connect();
loadYou();
loadResults();
