// The cell screen. Everything shown comes from the last answer of GET /api/state, drawn whole each time:
// a run's data is shown only with that run's id, so nothing of a previous run can linger. A page that hears
// nothing for LOST_MS says so, keeps retrying and recovers by itself.
"use strict";

const POLL_MS = 500;
const REQUEST_TIMEOUT_MS = 1500;
const LOST_MS = 1500;           // + one poll interval: a dead server is shown within 2 s
const ABORT_TIMEOUT_MS = 2500;
const $ = (id) => document.getElementById(id);

const token = (() => {
  const params = new URLSearchParams(location.search);
  const t = params.get("token");
  if (t) {
    sessionStorage.setItem("tcpcal-token", t);
    history.replaceState(null, "", location.pathname);  // keep the token out of the address bar and history
  }
  return t || sessionStorage.getItem("tcpcal-token");
})();

const page = {
  state: null,          // the last answer of /api/state
  lastOk: 0,            // performance.now() of that answer
  openedAt: performance.now(),
  lastOkWall: null,     // Date of that answer
  conn: "connecting",   // connecting | live | lost
  serverId: null,
  watchedRunId: null,   // a run this page saw running (to report it if it is lost with the server)
  abort: null,          // {runId, phase: requested|sent|failed|stopped|idle, why}
  historyFor: null,     // the run id/server the history plot was drawn for
  history: [],
  holdTimer: null,
};

// ------------------------------------------------------------------------------------------ requests
async function api(method, path, body) {
  const ctl = new AbortController();
  const timer = setTimeout(() => ctl.abort(), method === "GET" ? REQUEST_TIMEOUT_MS : ABORT_TIMEOUT_MS);
  const headers = {"X-Tcpcal-Request": "1"};
  if (token) headers.Authorization = "Bearer " + token;
  if (body !== undefined) headers["Content-Type"] = "application/json";
  try {
    const r = await fetch(path, {method, headers, signal: ctl.signal, cache: "no-store",
                                 body: body === undefined ? undefined : JSON.stringify(body)});
    let data = {};
    try { data = await r.json(); } catch (e) { /* no JSON body */ }
    return {ok: r.ok, status: r.status, body: data, error: r.ok ? null : (data.error || `HTTP ${r.status}`)};
  } catch (e) {
    return {ok: false, status: 0, body: {}, error: e.name === "AbortError" ? "no answer in time" : "no connection"};
  } finally {
    clearTimeout(timer);
  }
}

async function poll() {
  await fetchState();
  setTimeout(poll, POLL_MS);
}

async function fetchState() {
  const r = await api("GET", "/api/state");
  if (r.ok) {
    page.lastOk = performance.now();
    page.lastOkWall = new Date();
    const restarted = page.serverId !== null && page.serverId !== r.body.server.id;
    page.serverId = r.body.server.id;
    page.state = r.body;
    page.conn = "live";
    if (restarted) onServerRestart(r.body);
    render();
    maybeRefreshHistory();
  } else if (r.status === 401) {
    page.state = null;
    note("notice", "error", "This screen needs its token: open it as http://host:port/?token=…");
  }
}

function tick() {
  const age = performance.now() - (page.lastOk || page.openedAt);  // a page that never got an answer counts too
  const conn = age > LOST_MS ? "lost" : (page.lastOk ? "live" : "connecting");
  if (conn !== page.conn) { page.conn = conn; render(); }
  const secs = age / 1000;
  $("conn-text").textContent = conn === "live" ? `● live · ${secs.toFixed(1)} s`
    : conn === "lost" ? `✕ connection lost · ${Math.round(secs)} s` : "connecting…";
  if (conn === "lost") renderLost(secs);
  renderCountdown();
}

function onServerRestart(s) {
  // the server we were talking to is gone; anything it was running is reported by the new one (lost_runs)
  page.historyFor = null;
  if (page.abort && page.abort.phase !== "failed") page.abort = null;
}

// --------------------------------------------------------------------------------------------- words
const fmtTime = (iso) => {
  if (!iso) return "—";
  const d = new Date(iso);
  const today = new Date().toDateString() === d.toDateString();
  const hm = d.toLocaleTimeString([], {hour: "2-digit", minute: "2-digit", hour12: false});
  return today ? hm : `${d.toLocaleDateString([], {month: "short", day: "numeric"})} ${hm}`;
};
const known = (v) => v !== null && v !== undefined;
const mm = (v, digits = 2) => (v === null || v === undefined ? "—" : v.toFixed(digits));
const deg = (v, digits = 2) => (known(v) ? `${v.toFixed(digits)}°` : "—");
const sigmaDeg = (v) => (known(v) ? `${v.toPrecision(2)}°` : "—");  // a σ to two significant digits
// a value compared with its tolerance: one digit more where rounding would make it look equal to it
const vsTol = (v, tol, d = 2) => (known(v) ? v.toFixed(known(tol) && Math.abs(v - tol) < 0.5 * 10 ** -d ? d + 1 : d) : "—");
const signed = (v, digits = 2) => (v === null || v === undefined ? "—" : (v >= 0 ? "+" : "−") + Math.abs(v).toFixed(digits));
const gateValue = (v, unit, p = 2) => v === null || v === undefined ? "not estimated"
  : `${unit === "%" ? v.toFixed(0) : v.toPrecision(p)}${unit === "°" ? "" : " "}${unit}`;
// what a run was judged by: its own gate's limit (the config may have changed since)
const gateLimit = (c, name) => { const g = c && (c.gates || []).find((x) => x.name === name); return g ? g.limit : null; };
const endingWord = {written: "written", passed: "passed, not written", rejected: "rejected",
  within_tolerance: "within tolerance", drifted: "drifted", controller_differs: "controller differs",
  restored: "restored", busy: "robot busy", failed: "failed quality checks",
  aborted: "aborted", fault: "fault", ok: "written", gates_failed: "failed quality checks",
  interrupted: "aborted", lost: "lost", running: "running"};

function banner(s) {
  const c = s.current;
  const run = c && c.run_id ? `Run #${c.run_id}` : "The run";
  const poses = c && c.poses ? `pose ${c.pose} of ${c.poses}` : "";
  const eta = c && c.eta_s !== null && c.eta_s !== undefined ? ` · about ${Math.round(c.eta_s)} s left` : "";
  const change = c && c.change_norm_mm !== null && c.change_norm_mm !== undefined
    ? `change ${c.change_norm_mm.toFixed(2)} mm` : "";
  const failed = c ? (c.gates || []).filter((g) => !g.passed).map((g) => g.label.toLowerCase()).join(", ") : "";
  switch (s.status) {
    case "ready": return ["●", "Ready", "Nothing is running.", "Press Calibrate to start."];
    case "starting": return ["…", "Starting", `${run}: connecting to the robot`, "The robot will move shortly: keep clear."];
    case "moving": return ["▶", "Robot moving",
      c.step === "locate" ? "Locating the plate" : c.step === "return" ? "Returning to the start pose"
        : `Robot moving — ${poses}${eta}`, "Keep clear of the cell."];
    case "solving": return ["…", "Solving", `Computing the TCP from ${c.poses} poses`, "The robot is still."];
    case "awaiting_decision": return ["?", "Your decision", "Waiting for your decision",
      "Accept writes the TCP to the controller; Reject keeps the current one."];
    case "writing": return ["…", "Writing", "Writing the TCP to the controller and reading it back", ""];
    case "written": return ["✓", "Written", `TCP written — ${change} · ${run} · ${fmtTime(c.finished_utc)}`,
      "Done. Press Calibrate to run again."];
    case "passed": return ["✓", "Passed", `Passed every check, not written — ${change}`, "Nothing was written."];
    case "rejected": return ["✕", "Rejected",
      c.decision === "timeout" ? "Not written: no decision in time" : "Not written: you rejected the result",
      "The controller keeps its TCP. Calibrate again when ready."];
    case "within_tolerance": return ["✓", "Within tolerance",
      `TCP moved ${vsTol(c.deviation_mm, gateLimit(c, "deviation"))} mm` + (known(c.axis_change_deg)
        ? ` · tool axis turned ${vsTol(c.axis_change_deg, gateLimit(c, "axis_change"))}°` : ""), "Nothing to do."];
    case "drifted": return ["!", "Drifted", drifted(s), "Calibrate to re-teach the TCP."];
    case "controller_differs": return ["!", "Controller differs",
      `The tool is where it was calibrated, but the controller holds another TCP (${vsTol(c.deviation_mm,
        gateLimit(c, "deviation"))} mm away)`, "Restore the last calibration: tcpcal restore."];
    case "failed": return ["!", "Failed checks", `Failed quality checks — ${failed || "see below"}; nothing was written`,
      "Check the tool and the plate, then calibrate again."];
    case "aborted": return ["■", "Aborted", `Aborted — robot stopped · ${run}${poses ? " at " + poses : ""}`,
      "Nothing was written. Clear the cause, then calibrate again."];
    case "fault": return ["⚠", "Fault", c.message || "The run stopped on a fault",
      `Fix the cause, then calibrate again (exit code ${c.exit_code ?? "—"}).`];
    default: return ["?", s.status, "", ""];
  }
}

function drifted(s) {
  // what went beyond its tolerance: the TCP, the tool axis, or both
  const c = s.current;
  const tol = gateLimit(c, "deviation") ?? s.screen.tolerance_mm;
  const axisTol = gateLimit(c, "axis_change");
  const tcp = `TCP moved ${vsTol(c.deviation_mm, tol)} mm`;
  const axisBeyond = known(c.axis_change_deg) && known(axisTol) && c.axis_change_deg > axisTol;
  const tcpBeyond = !known(c.deviation_mm) || c.deviation_mm > tol || !axisBeyond;
  const out = [];
  if (tcpBeyond) out.push(`${tcp}, beyond ${tol} mm`);
  if (axisBeyond) {
    out.push(`${tcpBeyond ? "tool axis" : "Tool axis"} turned ${vsTol(c.axis_change_deg, axisTol)}°, beyond ${axisTol}°`);
  }
  if (!tcpBeyond) out.push(`${tcp}, within ${tol} mm`);
  return out.join(" · ");
}

// -------------------------------------------------------------------------------------------- render
function render() {
  const s = page.state;
  document.body.dataset.conn = page.conn;
  if (!s) return;
  const c = s.current;
  const running = s.running;
  if (running && c && c.run_id) page.watchedRunId = c.run_id;
  document.body.dataset.state = s.status;
  renderStatusBar(s);
  if (page.conn !== "lost") {
    const [icon, title, detail, next] = banner(s);
    $("banner-icon").textContent = icon;
    $("banner-title").textContent = title;
    $("banner-detail").textContent = detail;
    $("banner-next").textContent = next;
  }
  const live = page.conn === "live";
  $("abort").disabled = !running;
  $("calibrate").disabled = $("verify").disabled = running || !live;
  $("start-panel").hidden = running;
  $("start-hint").textContent = s.screen.start === "hold"
    ? `Hold Calibrate for ${s.screen.hold_s} s to start: the robot moves.` : "The robot moves only after you confirm.";
  renderProgress(s);
  renderResult(s);
  renderAbortNotice(s);
  renderLostRuns(s);
  drawPlate(s);
  drawResiduals(s);
  drawHistory(s);
  lastKnownRunning = running;
}
let lastKnownRunning = false;

function renderStatusBar(s) {
  const c = s.current;
  const robot = s.robot.connected ? `${s.robot.type} · connected${c && c.run_id ? ` (run #${c.run_id})` : ""}`
    : `${s.robot.type} · not connected (idle)`;
  $("robot-text").textContent = robot + (s.robot.mode ? ` · ${s.robot.mode}` : "");
  const t = s.tool;
  $("tool-text").textContent = `${t.name} · ` + (t.active_tcp_mm
    ? `TCP ${t.active_tcp_mm.map((v) => v.toFixed(2)).join(", ")} mm (read ${fmtTime(t.tcp_read_utc)})`
    : `TCP unknown (${t.tcp_error || "not read"})`);
  const last = s.last_calibration;
  $("last-text").textContent = last ? `${fmtTime(last.finished_utc)} · ${endingWord[last.status] || last.status}`
    + (last.written ? "" : " (not written)") + ` · #${last.run_id}` : "none yet";
  $("sb-button").hidden = !s.button;
  if (s.button) {
    $("button-text").textContent = `${s.button.name} · ` + (s.button.connected === false
      ? `not working (${s.button.error || "no link"})` : "ready");
  }
}

function renderProgress(s) {
  const c = s.current;
  const show = s.running && c && s.status !== "awaiting_decision";
  $("progress-panel").hidden = !show;
  if (!show) return;
  $("progress-title").textContent = `Run #${c.run_id ?? "…"} · ${c.kind} · started by ${c.source} at ${fmtTime(c.started_utc)}`;
  const frac = c.poses ? c.pose / c.poses : 0;
  $("progress-fill").style.width = `${Math.round(100 * frac)}%`;
  $("progress-bar").setAttribute("aria-valuenow", String(c.pose));
  $("progress-bar").setAttribute("aria-valuemax", String(c.poses || 0));
  $("progress-text").textContent = c.poses ? `Pose ${c.pose} of ${c.poses} — ${c.step}` : c.message;
  $("eta").textContent = c.eta_s !== null && c.eta_s !== undefined ? `about ${Math.round(c.eta_s)} s of cell time left` : "";
}

function renderResult(s) {
  const c = s.current;
  const deciding = s.status === "awaiting_decision";
  const has = c && c.result && (deciding || !s.running);
  $("result-panel").hidden = !has;
  $("decide-box").hidden = !deciding;
  $("accept").disabled = $("reject").disabled = !deciding || page.conn !== "live";
  if (!has) { rows($("tcp").tBodies[0], []); rows($("gates").tBodies[0], []); renderAxis(null); return; }
  $("result-title").textContent = deciding ? `Run #${c.run_id}: result for your decision`
    : `Run #${c.run_id}: ${endingWord[c.state] || c.state}`;
  $("result-when").textContent = deciding ? `solved ${fmtTime(s.server.now_utc)}` : `finished ${fmtTime(c.finished_utc)}`;
  const res = c.result;
  const prev = c.previous_tcp_mm;
  rows($("tcp").tBodies[0], ["x", "y", "z"].map((a, k) => [a, mm(res.tcp_mm[k], 3), prev ? mm(prev[k], 3) : "—",
    c.change_mm ? signed(c.change_mm[k]) : "—", res.sigma_mm ? mm(res.sigma_mm[k], 3) : "—"]));
  if (c.kind === "verify" && known(c.deviation_mm)) {
    const tol = gateLimit(c, "deviation") ?? s.screen.tolerance_mm;
    limitLine($("change-line"), "TCP moved", `${vsTol(c.deviation_mm, tol)} mm`, "from the controller's TCP",
      c.deviation_mm, tol, " mm");
  } else {
    $("change-line").textContent = known(c.change_norm_mm)
      ? `Change against the current TCP: ${c.change_norm_mm.toFixed(2)} mm` : "";
  }
  renderAxis(c);
  rows($("gates").tBodies[0], (c.gates || []).map((g) => {
    // a value that rounds to its limit gets a third digit, so "0.50 ≤ 0.50 ✕ FAIL" cannot be shown
    const p = known(g.value) && g.value !== g.limit && gateValue(g.value, g.unit) === gateValue(g.limit, g.unit) ? 3 : 2;
    return [{text: g.label, title: g.meaning}, gateValue(g.value, g.unit, p), `≤ ${gateValue(g.limit, g.unit, p)}`,
      {text: g.passed ? "✓ pass" : "✕ FAIL", cls: g.passed ? "pass" : "fail"}];
  }));
}

function renderAxis(c) {
  // a tool of two or three emitters: its axis (tilt from the flange's z) and roll with their σ; for a verify
  // how far the axis turned. Nothing at all for a one-emitter tool.
  const axis = $("axis-line"), change = $("axis-change-line");
  axis.hidden = !(c && known(c.axis_tilt_deg));
  change.hidden = !(c && c.kind === "verify" && known(c.axis_change_deg));
  if (axis.hidden) axis.replaceChildren();
  else {
    const roll = document.createElement("span");  // three emitters: the roll too, kept on one line
    roll.className = "nowrap";
    roll.textContent = known(c.roll_sigma_deg) ? `· roll ± ${sigmaDeg(c.roll_sigma_deg)} (1σ)` : "";
    axis.replaceChildren(`Tool axis: tilted ${deg(c.axis_tilt_deg)} ± ${sigmaDeg(c.axis_sigma_deg)} (1σ) from the flange z`,
      ...(roll.textContent ? [" ", roll] : []));
  }
  if (change.hidden) change.replaceChildren();
  else {
    const tol = gateLimit(c, "axis_change");
    limitLine(change, "Tool axis turned", `${vsTol(c.axis_change_deg, tol)}°`, "against the reference", c.axis_change_deg,
      tol, "°");
  }
}

function limitLine(p, words, shown, against, value, tol, unit) {
  // "<words> <value> <against> (tolerance …)": the value marked, in colour and words, only beyond the tolerance
  const beyond = known(tol) && value > tol;
  const v = document.createElement("span");
  v.textContent = shown;
  if (beyond) v.className = "beyond";
  p.replaceChildren(`${words} `, v, ` ${against}`
    + (known(tol) ? (beyond ? ` — beyond the ${tol}${unit} tolerance` : ` (tolerance ${tol}${unit})`) : ""));
}

function renderCountdown() {
  const s = page.state;
  if (!s || s.status !== "awaiting_decision" || !s.current) { $("countdown").textContent = ""; return; }
  const left = Math.max(0, s.current.decision_remaining_s - (performance.now() - page.lastOk) / 1000);
  const m = Math.floor(left / 60), sec = Math.floor(left % 60);
  $("countdown").textContent = `Rejected automatically in ${m}:${String(sec).padStart(2, "0")} without a decision`;
}

function renderAbortNotice(s) {
  const a = page.abort;
  const el = $("abort-notice");
  if (!a) { el.hidden = true; return; }
  const c = s ? s.current : null;
  if (a.phase === "sent" && c && c.run_id === a.runId && !s.running) a.phase = c.state === "aborted" ? "stopped" : "ended";
  const text = {
    requested: ["pending", "Stop requested… sending it to tcpcal."],
    sent: ["pending", "Stop sent: the robot was told to stop; waiting for the run to confirm."],
    stopped: ["", `Robot stopped: run #${a.runId} was aborted.`],
    ended: ["", `Run #${a.runId} had already ended (${c ? endingWord[c.state] || c.state : ""}).`],
    idle: ["", "Nothing was running: there was nothing to stop."],
    failed: ["error", `The stop could not be sent to tcpcal (${a.why}). Use the emergency stop.`],
  }[a.phase];
  el.hidden = false;
  el.className = "notice " + text[0];
  el.textContent = text[1];
}

function renderLostRuns(s) {
  const lost = s.lost_runs || [];
  const el = $("lost-notice");
  if (!lost.length || (s.current && s.current.seq > 0)) { el.hidden = true; return; }
  el.hidden = false;
  el.textContent = lost.map((r) => `Run #${r.run_id} (${r.kind}, started ${fmtTime(r.started_utc)}) was lost when the `
    + "server stopped: it is recorded as lost in the history. Check the robot before you start again.").join(" ");
}

function renderLost(secs) {
  $("banner-icon").textContent = "✕";
  $("banner-title").textContent = "Connection lost";
  $("banner-detail").textContent = `No answer from tcpcal for ${Math.round(secs)} s: the state shown below is old. Retrying…`;
  $("banner-next").textContent = "If the robot must stop now, use the emergency stop.";
  document.body.dataset.conn = "lost";
  $("calibrate").disabled = $("verify").disabled = $("accept").disabled = $("reject").disabled = true;
  $("abort").disabled = !lastKnownRunning;
}

function note(id, cls, text) {
  const el = $(id);
  el.hidden = !text;
  el.className = "notice " + (cls || "");
  el.textContent = text || "";
}

function rows(tbody, data) {
  tbody.replaceChildren(...data.map((cells) => {
    const tr = document.createElement("tr");
    for (const c of cells) {
      const td = document.createElement("td");
      if (c !== null && typeof c === "object") {
        td.textContent = c.text;
        if (c.cls) td.className = c.cls;
        if (c.title) td.title = c.title;
      } else td.textContent = c;
      tr.appendChild(td);
    }
    return tr;
  }));
}

// ------------------------------------------------------------------------------------------ actions
async function startRun(kind) {
  note("notice", "", "");
  page.abort = null;
  const r = await api("POST", "/api/calibrate", {kind});
  if (!r.ok) note("notice", "error", `Not started: ${r.error}`);
  fetchState();
}

function askToStart(kind) {
  const s = page.state;
  if (!s || s.running || page.conn !== "live") return;
  const n = s.screen.poses_max;
  $("confirm-title").textContent = kind === "verify" ? "Check the TCP: the robot will move" : "The robot will move";
  $("confirm-text").textContent = kind === "verify"
    ? "The robot will move to a few poses over the plate. Clear the cell."
    : `The robot will move to ${n} poses over the plate. Clear the cell.`;
  $("confirm").dataset.kind = kind;
  $("confirm").showModal();
  $("confirm-cancel").focus();  // the safe choice has the focus
}

async function abortRun() {
  const s = page.state;
  const runId = s && s.current ? s.current.run_id : page.watchedRunId;
  page.abort = {runId, phase: "requested"};
  renderAbortNotice(s);
  const r = await api("POST", "/api/abort");
  if (!r.ok) page.abort = {runId, phase: "failed", why: r.error};
  else page.abort = {runId: r.body.run_id ?? runId, phase: r.body.stop_sent ? "sent" : "idle"};
  renderAbortNotice(page.state);
}

async function decide(accept) {
  const c = page.state && page.state.current;
  if (!c) return;
  $("accept").disabled = $("reject").disabled = true;
  const r = await api("POST", accept ? "/api/accept" : "/api/reject", {run_id: c.run_id});
  if (!r.ok) note("notice", "error", `${accept ? "Accept" : "Reject"} did not reach tcpcal: ${r.error}`);
}

function setupHold(button, kind) {
  const cancel = () => {
    clearInterval(page.holdTimer);
    page.holdTimer = null;
    $("hold-bar").hidden = true;
    $("hold-fill").style.width = "0";
  };
  const begin = (e) => {
    const s = page.state;
    if (!s || s.screen.start !== "hold" || button.disabled || page.holdTimer) return;
    e.preventDefault();
    const t0 = performance.now();
    $("hold-bar").hidden = false;
    page.holdTimer = setInterval(() => {
      const f = (performance.now() - t0) / (1000 * s.screen.hold_s);
      $("hold-fill").style.width = `${Math.min(100, 100 * f)}%`;
      if (f >= 1) { cancel(); startRun(kind); }
    }, 50);
  };
  button.addEventListener("pointerdown", begin);
  for (const ev of ["pointerup", "pointerleave", "pointercancel"]) button.addEventListener(ev, cancel);
  button.addEventListener("keydown", (e) => { if ((e.key === " " || e.key === "Enter") && !e.repeat) begin(e); });
  button.addEventListener("keyup", (e) => { if (e.key === " " || e.key === "Enter") cancel(); });
}

// -------------------------------------------------------------------------------------------- plots
const SVG = "http://www.w3.org/2000/svg";
function el(tag, attrs, text) {
  const e = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}
function niceTicks(lo, hi, n) {
  const span = hi - lo || 1;
  const step0 = span / n;
  const mag = 10 ** Math.floor(Math.log10(step0));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= step0);
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + 1e-9; v += step) out.push(Math.abs(v) < 1e-12 ? 0 : v);
  return out;
}
function message(svg, text, w, h) { svg.appendChild(el("text", {x: w / 2, y: h / 2, "text-anchor": "middle"}, text)); }

function drawPlate(s) {
  const svg = $("plate");
  svg.replaceChildren();
  const W = 400, H = 300, pad = 44;
  const rx = s.plate.receivers_mm;
  const c = s.current;
  const tips = c && (s.running || c.finished_utc) ? c.tips.filter((t) => t.xyz_mm) : [];
  const xs = [...rx.map((r) => r[0]), ...tips.map((t) => t.xyz_mm[0])];
  const ys = [...rx.map((r) => r[1]), ...tips.map((t) => t.xyz_mm[1])];
  let x0 = Math.min(...xs) - 40, x1 = Math.max(...xs) + 40, y0 = Math.min(...ys) - 40, y1 = Math.max(...ys) + 40;
  const scale = Math.min((W - pad - 10) / (x1 - x0), (H - pad - 10) / (y1 - y0));
  const X = (v) => pad + (v - x0) * scale, Y = (v) => H - pad + 10 - (v - y0) * scale;  // y up, like the plate
  for (const t of niceTicks(x0, x1, 5)) {
    svg.appendChild(el("line", {class: "grid", x1: X(t), x2: X(t), y1: Y(y0), y2: Y(y1)}));
    svg.appendChild(el("text", {x: X(t), y: H - pad + 28, "text-anchor": "middle"}, String(t)));
  }
  for (const t of niceTicks(y0, y1, 4)) {
    svg.appendChild(el("line", {class: "grid", x1: X(x0), x2: X(x1), y1: Y(t), y2: Y(t)}));
    svg.appendChild(el("text", {x: pad - 6, y: Y(t) + 4, "text-anchor": "end"}, String(t)));
  }
  svg.appendChild(el("text", {x: W - 8, y: H - 4, "text-anchor": "end"}, "x mm (plate)"));
  svg.appendChild(el("text", {x: 4, y: H - 4}, "y mm ↑"));
  rx.forEach((r, i) => {
    svg.appendChild(el("rect", {x: X(r[0]) - 7, y: Y(r[1]) - 7, width: 14, height: 14, fill: "#444"}));
    svg.appendChild(el("text", {x: X(r[0]) + 10, y: Y(r[1]) - 8}, `R${i + 1}`));
  });
  $("plate-count").textContent = "";
  $("plate-last").textContent = "";
  if (!tips.length) {
    const unheard = c && (s.running || c.finished_utc) && c.tips.length;  // captures, but no tip computed from them
    message(svg, unheard ? `${c.tips.length} captures, no tip position computed from them`
      : c && s.running ? "waiting for the first capture…" : "no run yet: the tip positions appear live", W, 24);
    return;
  }
  tips.forEach((t, i) => {
    const x = X(t.xyz_mm[0]), y = Y(t.xyz_mm[1]);
    const last = i === tips.length - 1 && s.running;
    if (t.purpose === "holdout") {
      svg.appendChild(el("path", {d: `M${x},${y - 6}L${x + 6},${y}L${x},${y + 6}L${x - 6},${y}Z`, fill: "#fff", stroke: "#222",
                                  "stroke-width": 2}));
    } else if (t.purpose === "locate") {
      svg.appendChild(el("path", {d: `M${x},${y - 6}L${x + 6},${y + 5}L${x - 6},${y + 5}Z`, fill: "#888"}));
    } else {
      svg.appendChild(el("circle", {cx: x, cy: y, r: last ? 7 : 4.5, fill: last ? "#0a4f9e" : "#222"}));
    }
  });
  const lt = tips[tips.length - 1];
  $("plate-count").textContent = `${tips.length} captures:`;
  $("plate-last").textContent = s.running ? `· last at x ${lt.xyz_mm[0].toFixed(0)}, y ${lt.xyz_mm[1].toFixed(0)} mm` : "";
}

function drawResiduals(s) {
  const svg = $("residuals");
  svg.replaceChildren();
  const W = 600, H = 240, L = 52, R = 12, T = 16, B = 34;
  const c = s.current;
  const vals = c && c.residuals_us && (!s.running || s.status === "awaiting_decision") ? c.residuals_us : null;
  if (!vals || !vals.length) { message(svg, s.running ? "the residuals appear once the TCP is solved" : "no result yet", W, H); return; }
  const limit = c.residual_limit_us;
  const top = Math.max(limit * 1.15, ...vals.filter((v) => v !== null)) || 1;
  const Y = (v) => H - B - (H - B - T) * v / top;
  for (const t of niceTicks(0, top, 4)) {
    svg.appendChild(el("line", {class: "grid", x1: L, x2: W - R, y1: Y(t), y2: Y(t)}));
    svg.appendChild(el("text", {x: L - 6, y: Y(t) + 4, "text-anchor": "end"}, String(+t.toFixed(2))));
  }
  const w = (W - L - R) / vals.length;
  const rejected = new Set(c.rejected_samples || []);
  vals.forEach((v, i) => {
    const h = v === null ? 0 : H - B - Y(v);
    const bar = el("rect", {x: L + i * w + 1, y: H - B - h, width: Math.max(w - 2, 1), height: h,
                            fill: rejected.has(i) ? "#fff" : v > limit ? "#b3121b" : "#555",
                            stroke: rejected.has(i) ? "#555" : "none", "stroke-dasharray": rejected.has(i) ? "3 2" : ""});
    bar.appendChild(el("title", {}, `sample ${i + 1}: ${v === null ? "not used" : v.toFixed(2) + " µs"}${rejected.has(i) ? " (rejected)" : ""}`));
    svg.appendChild(bar);
  });
  svg.appendChild(el("line", {class: "limit", x1: L, x2: W - R, y1: Y(limit), y2: Y(limit)}));
  svg.appendChild(el("text", {x: W - R, y: Y(limit) - 5, "text-anchor": "end"}, `gate limit ${limit} µs (RMS)`));
  svg.appendChild(el("line", {class: "axis", x1: L, x2: W - R, y1: H - B, y2: H - B}));
  svg.appendChild(el("line", {class: "axis", x1: L, x2: L, y1: T, y2: H - B}));
  const step = Math.max(1, Math.ceil(vals.length / 12));
  for (let i = 0; i < vals.length; i += step) {
    svg.appendChild(el("text", {x: L + (i + 0.5) * w, y: H - B + 16, "text-anchor": "middle"}, String(i + 1)));
  }
  svg.appendChild(el("text", {x: (L + W) / 2, y: H - 2, "text-anchor": "middle"}, "sample"));
  svg.appendChild(el("text", {x: 4, y: 12}, "µs"));
}

async function maybeRefreshHistory() {
  const s = page.state;
  const key = `${s.server.id}:${s.current ? s.current.run_id + ":" + s.current.state : ""}:${s.last_calibration ? s.last_calibration.run_id : ""}`;
  if (page.historyFor === key) return;
  page.historyFor = key;
  const r = await api("GET", "/api/history?limit=60");
  if (r.ok) { page.history = r.body; drawHistory(page.state); }
}

function drawHistory(s) {
  const runs = page.history.filter((r) => r.tcp_mm && r.started_utc).slice(-30);
  const refRun = [...page.history].reverse().find((r) => r.written && r.tcp_mm);
  const ref = s.tool.active_tcp_mm || (refRun && refRun.tcp_mm);
  const when = (r) => new Date(r.finished_utc || r.started_utc).getTime();
  const span = [Math.min(...runs.map(when)), Math.max(...runs.map(when))];  // one time axis for both plots
  const tol = s.screen.tolerance_mm;
  if (!runs.length || !ref) message(clear($("history")), "no calibrations with a result yet", 600, 240);
  else {
    timeline($("history"), runs.map((r) => ({run: r, t: when(r), v: Math.hypot(...r.tcp_mm.map((v, k) => v - ref[k]))})),
      span, {tol, tolText: `tolerance ${tol} mm`, unit: "mm", tip: (v) => `${v.toFixed(2)} mm`});
  }
  drawAxisHistory(s, runs, when, span);
}

function axisTolerance(s) {
  // the verify's axis tolerance: the service's setting, else the one the newest verify was judged by
  if (known(s.screen.axis_tolerance_deg)) return s.screen.axis_tolerance_deg;
  const now = gateLimit(s.current, "axis_change");
  if (known(now)) return now;
  const row = [...page.history].reverse().find((r) => known(r.axis_tolerance_deg));
  return row ? row.axis_tolerance_deg : null;
}

function drawAxisHistory(s, runs, when, span) {
  // only for a tool whose axis is measured (two or three emitters): how far it turned from run to run
  const frame = page.history.some((r) => known(r.axis_tilt_deg)) || (s.current && known(s.current.axis_tilt_deg));
  $("axis-history-panel").hidden = !frame;
  const svg = clear($("axis-history"));
  if (!frame) return;
  const turned = runs.filter((r) => known(r.axis_drift_deg));
  if (!turned.length) { message(svg, "the turn appears from the second run that measures the axis", 600, 240); return; }
  const tol = axisTolerance(s);
  timeline(svg, turned.map((r) => ({run: r, t: when(r), v: r.axis_drift_deg})), span, {
    tol, unit: "°", tolText: known(tol) ? `axis tolerance ${tol}°` : "axis tolerance: shown after the first verify",
    tip: (v, r) => `turned ${deg(v)} · tilt ${deg(r.axis_tilt_deg)} ± ${sigmaDeg(r.axis_sigma_deg)} (1σ)`
      + (known(r.roll_sigma_deg) ? ` · roll ± ${sigmaDeg(r.roll_sigma_deg)}` : "")});
}

function clear(svg) { svg.replaceChildren(); return svg; }

function timeline(svg, pts, span, o) {
  // one mark per run over time, against a tolerance band: ● written, ○ passed not written, ✕ failed, ◆ verify
  svg.replaceChildren();
  const W = 600, H = 240, L = 52, R = 14, T = 16, B = 40;
  const top = (Math.max((o.tol ?? 0) * 1.6, ...pts.map((p) => p.v)) * 1.05) || 1;
  const [t0, t1] = span;
  const X = (t) => (t1 === t0 ? (L + W - R) / 2 : L + 10 + (W - L - R - 20) * (t - t0) / (t1 - t0));
  const Y = (v) => H - B - (H - B - T) * v / top;
  if (known(o.tol)) svg.appendChild(el("rect", {class: "band", x: L, y: Y(o.tol), width: W - L - R, height: Y(0) - Y(o.tol)}));
  svg.appendChild(el("text", {x: W - R - 4, y: known(o.tol) ? Y(o.tol) + 14 : T + 12, "text-anchor": "end"}, o.tolText));
  for (const t of niceTicks(0, top, 4)) {
    svg.appendChild(el("line", {class: "grid", x1: L, x2: W - R, y1: Y(t), y2: Y(t)}));
    svg.appendChild(el("text", {x: L - 6, y: Y(t) + 4, "text-anchor": "end"}, String(+t.toFixed(2))));
  }
  svg.appendChild(el("line", {class: "axis", x1: L, x2: W - R, y1: H - B, y2: H - B}));
  svg.appendChild(el("line", {class: "axis", x1: L, x2: L, y1: T, y2: H - B}));
  const labels = new Set(), placed = [], LABEL_GAP = 48;
  pts.forEach(({run: r, t, v}, i) => {
    const x = X(t), y = Y(v);
    const tip = `#${r.id} ${fmtTime(r.finished_utc || r.started_utc)} · ${r.kind} · ${endingWord[r.status] || r.status}`
      + `${r.written ? " · written" : ""} · ${o.tip(v, r)}`;
    let mark;
    if (r.kind === "verify") mark = el("path", {d: `M${x},${y - 7}L${x + 7},${y}L${x},${y + 7}L${x - 7},${y}Z`, fill: "#333"});
    else if (r.written) mark = el("circle", {cx: x, cy: y, r: 6, fill: "#1a1a1a"});
    else if (r.status === "ok") mark = el("circle", {cx: x, cy: y, r: 6, fill: "#fff", stroke: "#1a1a1a", "stroke-width": 2});
    else mark = el("path", {d: `M${x - 6},${y - 6}L${x + 6},${y + 6}M${x + 6},${y - 6}L${x - 6},${y + 6}`, stroke: "#b3121b",
                            "stroke-width": 3});
    mark.setAttribute("data-run", String(r.id));
    mark.appendChild(el("title", {}, tip));
    svg.appendChild(mark);
    const label = fmtTime(r.finished_utc || r.started_utc);
    const wanted = i === 0 || i === pts.length - 1 || i % Math.ceil(pts.length / 4) === 0;
    if (!labels.has(label) && wanted && placed.every((px) => Math.abs(px - x) >= LABEL_GAP)) {  // never two times on top of each other
      labels.add(label);
      placed.push(x);
      svg.appendChild(el("text", {x, y: H - B + 16, "text-anchor": "middle"}, label));
    }
  });
  svg.appendChild(el("text", {x: 4, y: 12}, o.unit));
  svg.appendChild(el("text", {x: (L + W) / 2, y: H - 4, "text-anchor": "middle"}, "finished (local time)"));
}

// ---------------------------------------------------------------------------------------------- wiring
function wire() {
  const cal = $("calibrate"), ver = $("verify");
  cal.addEventListener("click", () => { if (page.state && page.state.screen.start === "confirm") askToStart("calibrate"); });
  ver.addEventListener("click", () => { if (page.state && page.state.screen.start === "confirm") askToStart("verify"); });
  setupHold(cal, "calibrate");
  setupHold(ver, "verify");
  $("confirm-start").addEventListener("click", () => { $("confirm").close(); startRun($("confirm").dataset.kind); });
  $("confirm-cancel").addEventListener("click", () => $("confirm").close());
  $("abort").addEventListener("click", abortRun);
  $("accept").addEventListener("click", () => decide(true));
  $("reject").addEventListener("click", () => decide(false));
  document.addEventListener("keydown", (e) => {
    if (e.key !== "Escape" || $("confirm").open) return;  // in the start dialog Esc cancels the start
    if (!$("abort").disabled) { e.preventDefault(); abortRun(); }
  });
  if ("serviceWorker" in navigator && window.isSecureContext) {
    navigator.serviceWorker.register("/sw.js").catch(() => { /* the page works without it */ });
  }
  poll();
  setInterval(tick, 250);
}
wire();
