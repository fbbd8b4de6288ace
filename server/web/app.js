// The live view of usmd: the simulations of the server, each watched one drawn to scale from
// the states that /v1/live streams, and the REST API's operations on them. Plain JavaScript,
// no dependencies: the server serves this file as it is.
"use strict";

const $ = (sel, el = document) => el.querySelector(sel);
const WINDOW_S = 60; // the plots' time span
const KEEPALIVE_MS = 10000;

const app = {
  token: localStorage.getItem("usm-token") || "",
  watched: new Set(JSON.parse(localStorage.getItem("usm-watch") || "[]")),
  views: new Map(), // sim id -> view
  ws: null,
  sims: [],
};

function say(text) {
  $("#message").textContent = text;
}

async function api(method, path, body) {
  const headers = {};
  if (body !== undefined) headers["Content-Type"] = "application/json";
  if (app.token && method !== "GET") headers["Authorization"] = "Bearer " + app.token;
  const init = { method, headers };
  if (body !== undefined) init.body = typeof body === "string" ? body : JSON.stringify(body);
  const r = await fetch(path, init);
  const text = await r.text();
  let v = text;
  try { v = text ? JSON.parse(text) : null; } catch (_) { /* not JSON: keep the text */ }
  if (!r.ok) {
    const why = v && v.detail ? v.detail : text;
    throw new Error(`${method} ${path}: ${r.status} ${why}`);
  }
  return v;
}

async function act(what, fn) {
  try {
    const v = await fn();
    say("");
    return v;
  } catch (e) {
    say(`${what}: ${e.message}`);
    return null;
  }
}

// --- lists --------------------------------------------------------------------------------

function cell(tr, text, cls) {
  const td = document.createElement("td");
  td.textContent = text;
  if (cls) td.className = cls;
  tr.appendChild(td);
  return td;
}

function watchBox(id) {
  const box = document.createElement("input");
  box.type = "checkbox";
  box.dataset.sim = id;
  box.checked = app.watched.has(id);
  box.addEventListener("change", () => setWatched(id, box.checked));
  return box;
}

async function refreshSims() {
  let v;
  try { v = await api("GET", "/v1/sims"); } catch (e) { say(e.message); return; }
  app.sims = v.sims;
  $("#server").textContent = `server ${v.server_id}, ${v.sims.length} simulation(s)`;
  const body = $("#sims tbody");
  body.textContent = "";
  for (const s of v.sims) {
    body.appendChild(simRow(s, null));
    const view = app.views.get(s.id);
    if (view) view.summary = s;
  }
}

// A row of a simulation list; `server` is shown when given (a connected server's simulation).
function simRow(s, server) {
  const tr = document.createElement("tr");
  tr.dataset.sim = s.id;
  cell(tr, "").appendChild(watchBox(s.id));
  cell(tr, s.name).title = s.id;
  if (server !== null) cell(tr, server);
  cell(tr, s.status, "status-" + s.status);
  cell(tr, `${s.recent_real_time_factor.toFixed(2)} / ${s.real_time_factor}`);
  cell(tr, String(s.late_steps));
  cell(tr, s.recording ? "\u25cf" : "").title = s.recording || "";
  return tr;
}

// The simulations of the servers this one is connected to over Zenoh: watchable here, but
// controlled on their own servers (REST is each server's own).
async function refreshPeers() {
  let v;
  try { v = await api("GET", "/v1/peers/sims"); } catch (e) { return; }
  $("#peers-section").hidden = v.sims.length === 0;
  const body = $("#peers tbody");
  body.textContent = "";
  for (const s of v.sims) {
    body.appendChild(simRow(s, s.server_id || "replay"));
    const view = app.views.get(s.id);
    if (view) markRemote(view, s);
  }
}

function markRemote(view, s) {
  for (const b of view.el.querySelectorAll(".controls button, .controls input")) {
    b.disabled = true;
    b.title = `on server ${s.server_id || "(a replay)"}: control it there`;
  }
}

async function refreshRecordings() {
  let v;
  try { v = await api("GET", "/v1/recordings"); } catch (_) { return; }
  const body = $("#recordings tbody");
  body.textContent = "";
  for (const r of v.recordings) {
    const tr = document.createElement("tr");
    const a = document.createElement("a");
    a.href = r.url;
    a.textContent = r.name;
    a.setAttribute("download", r.name);
    cell(tr, "").appendChild(a);
    cell(tr, `${(r.size_bytes / 1e6).toFixed(2)} MB${r.open ? " (open)" : ""}`);
    const b = document.createElement("button");
    b.textContent = "Replay";
    b.disabled = r.open;
    b.addEventListener("click", () => act("replay", async () => {
      const rep = await api("POST", "/v1/replays", { recording: r.name });
      setWatched(rep.id, true);
      refreshReplays();
    }));
    cell(tr, "").appendChild(b);
    body.appendChild(tr);
  }
}

async function refreshReplays() {
  let v;
  try { v = await api("GET", "/v1/replays"); } catch (_) { return; }
  const body = $("#replays tbody");
  body.textContent = "";
  for (const r of v) {
    const tr = document.createElement("tr");
    tr.dataset.replay = r.id;
    cell(tr, "").appendChild(watchBox(r.id));
    cell(tr, r.recording).title = r.id;
    cell(tr, `${r.position_s.toFixed(1)} s${r.finished ? " (end)" : ""}`);
    const controls = cell(tr, "");
    const seek = document.createElement("input");
    seek.type = "number"; seek.min = "0"; seek.step = "1"; seek.value = "0"; seek.className = "rtf"; seek.title = "seek to [s]";
    const go = document.createElement("button");
    go.textContent = "Seek";
    go.addEventListener("click", () => act("seek", () =>
      api("POST", `/v1/replays/${r.id}/control`, { action: "seek", time_s: Number(seek.value) })));
    const rate = document.createElement("input");
    rate.type = "number"; rate.min = "0.001"; rate.step = "0.5"; rate.value = "1"; rate.className = "rtf"; rate.title = "rate";
    const setRate = document.createElement("button");
    setRate.textContent = "Rate";
    setRate.addEventListener("click", () => act("rate", () =>
      api("POST", `/v1/replays/${r.id}/control`, { action: "rate", rate: Number(rate.value) })));
    const stop = document.createElement("button");
    stop.textContent = "Stop";
    stop.addEventListener("click", () => act("stop replay", async () => {
      await api("DELETE", `/v1/replays/${r.id}`);
      setWatched(r.id, false);
      refreshReplays();
    }));
    controls.append(seek, go, rate, setRate, stop);
    body.appendChild(tr);
  }
}

// --- creating -----------------------------------------------------------------------------

async function loadShipped() {
  const v = await act("scenarios", () => api("GET", "/v1/scenarios"));
  const sel = $("#shipped");
  for (const s of v || []) {
    const o = document.createElement("option");
    o.value = s.url;
    o.textContent = s.name;
    sel.appendChild(o);
  }
}

async function createFrom(text) {
  const created = await act("create", () => api("POST", "/v1/sims", text));
  if (created) {
    setWatched(created.id, true);
    refreshSims();
  }
}

function setupCreate() {
  $("#create-shipped").addEventListener("click", async () => {
    const url = $("#shipped").value;
    const r = await fetch(url);
    createFrom(await r.text());
  });
  $("#file").addEventListener("change", async (ev) => {
    const f = ev.target.files[0];
    if (f) createFrom(await f.text());
    ev.target.value = "";
  });
  const drop = $("#drop");
  drop.addEventListener("dragover", (ev) => { ev.preventDefault(); drop.classList.add("over"); });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", async (ev) => {
    ev.preventDefault();
    drop.classList.remove("over");
    const f = ev.dataTransfer.files[0];
    if (f) createFrom(await f.text());
  });
}

// --- the page's link: /#watch=ID[,ID2] ------------------------------------------------------
// A bookmark or a shared link opens the page watching those simulations or replays (users'
// bookmarks rely on this form: docs/live-view.md). The hash follows the ticks (replaceState:
// no history entry per tick), and a new hash (edited, or another link) is followed.

// The ids of the hash, or null when it names none (then the page keeps what it watches).
function hashIds() {
  const m = /^#watch=(.*)$/.exec(location.hash);
  if (!m) return null;
  const ids = [];
  for (const part of m[1].split(",")) {
    let id = "";
    try { id = decodeURIComponent(part).trim(); } catch (_) { /* a malformed escape: no id */ }
    if (id && !ids.includes(id)) ids.push(id);
  }
  return ids;
}

function writeHash() {
  const ids = [...app.watched];
  const hash = ids.length ? "#watch=" + ids.map(encodeURIComponent).join(",") : "";
  if (location.hash !== hash) history.replaceState(null, "", location.pathname + location.search + hash);
}

function followHash() {
  const ids = hashIds();
  if (ids === null) return;
  const want = new Set(ids);
  for (const id of [...app.watched]) if (!want.has(id)) setWatched(id, false);
  for (const id of want) if (!app.watched.has(id)) setWatched(id, true);
}

// A watched id the server found no simulation or replay for (a stale bookmark, a finished
// replay): its view says so, and recovers if one appears (the watch is repeated).
function markMissing(view, why) {
  view.el.classList.add("missing");
  const st = $(".status", view.el);
  st.textContent = "not found";
  st.className = "status status-missing";
  $(".clock", view.el).textContent = why;
}

// --- live states --------------------------------------------------------------------------

function setWatched(id, on) {
  if (on) app.watched.add(id); else app.watched.delete(id);
  localStorage.setItem("usm-watch", JSON.stringify([...app.watched]));
  writeHash();
  for (const box of document.querySelectorAll(`input[data-sim="${CSS.escape(id)}"]`)) box.checked = on;
  if (on && !app.views.has(id)) app.views.set(id, makeView(id));
  if (!on && app.views.has(id)) {
    app.views.get(id).el.remove();
    app.views.delete(id);
  }
  $("#hint").hidden = app.views.size > 0;
  sendWatch();
}

function sendWatch() {
  if (app.ws && app.ws.readyState === WebSocket.OPEN) {
    app.ws.send(JSON.stringify({ watch: [...app.watched].slice(0, 16) }));
  }
}

function connect() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const ws = new WebSocket(`${proto}//${location.host}/v1/live`);
  app.ws = ws;
  ws.addEventListener("open", () => { $("#live").classList.add("on"); sendWatch(); });
  ws.addEventListener("close", () => {
    $("#live").classList.remove("on");
    for (const v of app.views.values()) v.model = null; // sent again on the next watch
    setTimeout(connect, 1000);
  });
  ws.addEventListener("message", (ev) => {
    const m = JSON.parse(ev.data);
    const view = app.views.get(m.sim);
    if (m.type === "error") {
      if (view) markMissing(view, m.message); else say(m.message);
      return;
    }
    if (!view) return;
    if (m.type === "model") { view.model = m; view.el.classList.remove("missing"); }
    else if (m.type === "state") addState(view, m);
  });
}

// --- one view -----------------------------------------------------------------------------

function makeView(id) {
  const el = $("#view-template").content.firstElementChild.cloneNode(true);
  el.dataset.sim = id;
  $(".title", el).textContent = id;
  const top = $("canvas.top", el);
  top.id = "top-" + id;
  const view = { id, el, top, plots: {}, model: null, last: null, trail: [], series: [], dirty: false, summary: null };
  for (const c of el.querySelectorAll("canvas.plot")) view.plots[c.dataset.plot] = c;
  for (const b of el.querySelectorAll("button[data-action]")) {
    b.addEventListener("click", () => control(view, b.dataset.action));
  }
  $("#views").appendChild(el);
  return view;
}

async function control(view, action) {
  const id = view.id;
  const path = `/v1/sims/${id}`;
  const ops = {
    pause: () => api("POST", `${path}/pause`),
    resume: () => api("POST", `${path}/resume`),
    reset: () => { view.trail = []; view.series = []; return api("POST", `${path}/reset`); },
    step: () => api("POST", `${path}/step?steps=1`),
    rate: () => api("POST", `${path}/real_time_factor`, { real_time_factor: Number($(".rtf", view.el).value) }),
    record: () => api("POST", `${path}/recording/start`),
    "stop-recording": () => api("POST", `${path}/recording/stop`),
  };
  await act(action, ops[action]);
  refreshSims();
  refreshRecordings();
}

function addState(view, s) {
  if (view.last && s.t < view.last.t) { view.trail = []; view.series = []; } // a reset or a seek back
  view.last = s;
  view.trail.push(s.p);
  view.series.push({ t: s.t, e: s.e, head: s.head, href: s.href, f: s.f, q: s.q });
  const keepFrom = s.t - WINDOW_S;
  while (view.series.length && view.series[0].t < keepFrom) { view.series.shift(); view.trail.shift(); }
  view.dirty = true;
}

function draw() {
  for (const view of app.views.values()) {
    if (!view.dirty || !view.model || !view.last) continue;
    view.dirty = false;
    drawTop(view);
    drawPlots(view);
    const s = view.last;
    const st = $(".status", view.el);
    st.textContent = s.status;
    st.className = "status status-" + s.status;
    $(".title", view.el).textContent = `${view.model.name} (${view.id})`;
    $(".clock", view.el).textContent = `t ${s.t.toFixed(2)} s, step ${s.step}`;
  }
  requestAnimationFrame(draw);
}

function drawTop(view) {
  const c = view.top, g = c.getContext("2d");
  const W = c.width, H = c.height, m = view.model, s = view.last;
  const n = m.links.length;
  const length = m.links.reduce((a, l) => a + 2 * l.half_length, 0);
  const scale = (0.45 * W) / length; // px per m: the robot spans about half the view
  const cx = s.p[0], cy = s.p[1];
  const X = (x) => W / 2 + (x - cx) * scale;
  const Y = (y) => H / 2 - (y - cy) * scale;
  g.fillStyle = "#0b1118";
  g.fillRect(0, 0, W, H);
  // Grid at a round step.
  const stepM = niceStep(W / scale / 8);
  g.strokeStyle = "#1b2633";
  g.lineWidth = 1;
  g.beginPath();
  for (let x = Math.floor((cx - W / 2 / scale) / stepM) * stepM; X(x) < W; x += stepM) { g.moveTo(X(x), 0); g.lineTo(X(x), H); }
  for (let y = Math.floor((cy - H / 2 / scale) / stepM) * stepM; Y(y) > 0; y += stepM) { g.moveTo(0, Y(y)); g.lineTo(W, Y(y)); }
  g.stroke();
  g.fillStyle = "#51657a";
  g.fillText(`grid ${stepM} m`, 6, H - 6);
  // The path.
  if (m.path) {
    const [px, py] = m.path.through, a = m.path.angle, far = 1e3;
    g.strokeStyle = "#3d5a73";
    g.setLineDash([6, 4]);
    g.beginPath();
    g.moveTo(X(px - far * Math.cos(a)), Y(py - far * Math.sin(a)));
    g.lineTo(X(px + far * Math.cos(a)), Y(py + far * Math.sin(a)));
    g.stroke();
    g.setLineDash([]);
  }
  // The CM trail.
  g.strokeStyle = "#5dade2";
  g.beginPath();
  view.trail.forEach(([x, y], i) => (i ? g.lineTo(X(x), Y(y)) : g.moveTo(X(x), Y(y))));
  g.stroke();
  // Links as their ellipses, the head in orange; joints between them.
  for (let i = 0; i < n; i++) {
    const l = m.links[i];
    g.fillStyle = i === n - 1 ? "#ff8c1a" : "#3380e6";
    g.beginPath();
    g.ellipse(X(s.xy[2 * i]), Y(s.xy[2 * i + 1]), l.half_length * scale, Math.max(1.5, l.half_width * scale), -s.psi[i], 0, 2 * Math.PI);
    g.fill();
  }
  g.fillStyle = "#dde6ee";
  for (let i = 0; i < n - 1; i++) {
    const l = m.links[i].half_length;
    const jx = s.xy[2 * i] + l * Math.cos(s.psi[i]), jy = s.xy[2 * i + 1] + l * Math.sin(s.psi[i]);
    g.beginPath();
    g.arc(X(jx), Y(jy), 2, 0, 2 * Math.PI);
    g.fill();
  }
  // Effector forces as arrows from their link's centre, scaled by force.
  const fmax = Math.max(1e-9, ...m.effectors.map((e) => e.max_force || 0), ...s.f.map(Math.abs));
  const perN = (0.35 * length * scale) / fmax;
  g.strokeStyle = "#e74c3c";
  g.fillStyle = "#e74c3c";
  g.lineWidth = 2;
  m.effectors.forEach((e, k) => {
    const f = s.f[k] || 0;
    if (Math.abs(f) < 1e-9) return;
    const a = s.psi[e.link] + e.angle + (f < 0 ? Math.PI : 0);
    arrow(g, X(s.xy[2 * e.link]), Y(s.xy[2 * e.link + 1]), a, Math.abs(f) * perN);
  });
  g.lineWidth = 1;
  // The line-of-sight target.
  if (s.carrot) {
    const x = X(s.carrot[0]), y = Y(s.carrot[1]);
    g.strokeStyle = "#f5b041";
    g.beginPath();
    g.moveTo(x - 6, y - 6); g.lineTo(x + 6, y + 6); g.moveTo(x + 6, y - 6); g.lineTo(x - 6, y + 6);
    g.stroke();
  }
  // The current, in a corner.
  const [vx, vy] = m.current;
  const speed = Math.hypot(vx, vy);
  g.fillStyle = "#8797a8";
  g.fillText(`current ${speed.toFixed(2)} m/s`, 8, 16);
  if (speed > 0) {
    g.strokeStyle = "#48c9b0";
    g.fillStyle = "#48c9b0";
    arrow(g, 40, 40, Math.atan2(vy, vx), 24);
  }
  g.fillStyle = "#8797a8";
  g.fillText(`e ${s.e.toFixed(3)} m`, W - 90, 16);
}

function arrow(g, x, y, angle, len) {
  const ex = x + len * Math.cos(angle), ey = y - len * Math.sin(angle);
  g.beginPath();
  g.moveTo(x, y);
  g.lineTo(ex, ey);
  g.stroke();
  const h = Math.min(8, len / 2);
  g.beginPath();
  g.moveTo(ex, ey);
  g.lineTo(ex - h * Math.cos(angle - 0.4), ey + h * Math.sin(angle - 0.4));
  g.lineTo(ex - h * Math.cos(angle + 0.4), ey + h * Math.sin(angle + 0.4));
  g.closePath();
  g.fill();
}

function niceStep(x) {
  const p = Math.pow(10, Math.floor(Math.log10(x)));
  for (const k of [1, 2, 5, 10]) if (k * p >= x) return k * p;
  return 10 * p;
}

const COLORS = ["#5dade2", "#f5b041", "#ec7063", "#58d68d", "#af7ac5", "#f4d03f", "#48c9b0", "#dc7633"];

function drawPlots(view) {
  const data = view.series;
  if (data.length < 2) return;
  // From the first sample watched, growing to the last WINDOW_S seconds.
  const t1 = data[data.length - 1].t, t0 = Math.max(data[0].t, t1 - WINDOW_S);
  plot(view.plots.e, data, t0, t1, [(d) => d.e]);
  plot(view.plots.heading, data, t0, t1, [(d) => d.head, (d) => d.href]);
  const r = data[data.length - 1].f.length;
  plot(view.plots.f, data, t0, t1, Array.from({ length: r }, (_, k) => (d) => d.f[k]));
  const nj = data[data.length - 1].q.length;
  plot(view.plots.q, data, t0, t1, Array.from({ length: nj }, (_, k) => (d) => d.q[k]));
}

function plot(c, data, t0, t1, series) {
  const g = c.getContext("2d"), W = c.width, H = c.height;
  g.fillStyle = "#0b1118";
  g.fillRect(0, 0, W, H);
  let lo = Infinity, hi = -Infinity;
  for (const d of data) for (const f of series) { const v = f(d); if (v < lo) lo = v; if (v > hi) hi = v; }
  if (!(hi > lo)) { hi = lo + 1; lo -= 1; }
  const pad = 0.08 * (hi - lo);
  lo -= pad; hi += pad;
  const X = (t) => ((t - t0) / (t1 - t0)) * W;
  const Y = (v) => H - ((v - lo) / (hi - lo)) * H;
  if (lo < 0 && hi > 0) {
    g.strokeStyle = "#24313f";
    g.beginPath(); g.moveTo(0, Y(0)); g.lineTo(W, Y(0)); g.stroke();
  }
  series.forEach((f, k) => {
    g.strokeStyle = COLORS[k % COLORS.length];
    g.beginPath();
    data.forEach((d, i) => (i ? g.lineTo(X(d.t), Y(f(d))) : g.moveTo(X(d.t), Y(f(d)))));
    g.stroke();
  });
  g.fillStyle = "#8797a8";
  g.fillText(hi.toFixed(2), 3, 11);
  g.fillText(lo.toFixed(2), 3, H - 3);
}

// --- start ----------------------------------------------------------------------------------

function start() {
  const token = $("#token");
  token.value = app.token;
  token.addEventListener("change", () => { app.token = token.value; localStorage.setItem("usm-token", app.token); });
  setupCreate();
  loadShipped();
  const linked = hashIds();
  if (linked !== null) {
    // A link says what to watch, whatever this browser watched last time.
    app.watched = new Set(linked);
    localStorage.setItem("usm-watch", JSON.stringify(linked));
  }
  for (const id of app.watched) app.views.set(id, makeView(id));
  $("#hint").hidden = app.views.size > 0;
  writeHash();
  window.addEventListener("hashchange", followHash);
  refreshSims();
  refreshPeers();
  refreshRecordings();
  refreshReplays();
  setInterval(refreshSims, 1000);
  setInterval(refreshPeers, 2000);
  setInterval(refreshRecordings, 5000);
  setInterval(refreshReplays, 2000);
  setInterval(sendWatch, KEEPALIVE_MS);
  connect();
  requestAnimationFrame(draw);
}

start();
