// mvcap live page: 3D markers from the /api/v1/live WebSocket, camera health from /api/v1/status,
// record / stop a take and the take list from /api/v1/recordings. Plain JS, no build step.
"use strict";

const API = "/api/v1";
const $ = (id) => document.getElementById(id);
const view = { yaw: -0.6, pitch: 0.3, dist: 4500, center: null, up: "z" };
let markers = [];
let bodies = [];  // rigid bodies of the last frame: {name, status, p (mm), q [x, y, z, w], rms_mm, markers}
let framesReceived = 0;
let activeTake = null;

// ---- requests ---------------------------------------------------------------------------------------------
function headers(json) {
  const h = {};
  const token = $("token").value.trim();
  if (token) h["Authorization"] = "Bearer " + token;
  if (json) h["Content-Type"] = "application/json";
  return h;
}

// every mutating request says application/json (the server refuses other types: cross-site protection)
async function api(method, path, body) {
  const res = await fetch(API + path, {
    method, headers: headers(method !== "GET"), body: body === undefined ? undefined : JSON.stringify(body),
  });
  const data = res.status === 204 ? null : await res.json().catch(() => null);
  if (!res.ok) throw new Error((data && data.detail) || res.status + " " + res.statusText);
  return data;
}

// ---- live 3D view -----------------------------------------------------------------------------------------
function toViewAxes(p) {
  // world (up axis from config) -> view coordinates with z up
  if (view.up === "y") return [p[0], -p[2], p[1]];
  if (view.up === "x") return [p[1], p[2], p[0]];
  return p;
}

function project(p, w, h) {
  const c = view.center || [0, 0, 900];
  const q = toViewAxes(p);
  const x = q[0] - c[0], y = q[1] - c[1], z = q[2] - c[2];
  const cy = Math.cos(view.yaw), sy = Math.sin(view.yaw), cp = Math.cos(view.pitch), sp = Math.sin(view.pitch);
  const x1 = cy * x - sy * y, y1 = sy * x + cy * y;  // yaw about the up axis
  const depth = cp * y1 + sp * z, up = -sp * y1 + cp * z;  // pitch
  const d = view.dist + depth;
  if (d < 100) return null;
  const f = 1.2 * h;
  return [w / 2 + (f * x1) / d, h / 2 - (f * up) / d, d];
}

function draw() {
  const cv = $("view");
  const ctx = cv.getContext("2d");
  const w = cv.width, h = cv.height;
  ctx.fillStyle = "#0b0e11";
  ctx.fillRect(0, 0, w, h);
  ctx.strokeStyle = "#222c36";
  ctx.lineWidth = 1;
  const c = view.center || [0, 0, 900];
  for (let i = -5; i <= 5; i++) {  // floor grid, 500 mm
    for (const [a, b] of [[[i * 500, -2500], [i * 500, 2500]], [[-2500, i * 500], [2500, i * 500]]]) {
      const p = project(fromView([c[0] + a[0], c[1] + a[1], 0]), w, h);
      const q = project(fromView([c[0] + b[0], c[1] + b[1], 0]), w, h);
      if (!p || !q) continue;
      ctx.beginPath(); ctx.moveTo(p[0], p[1]); ctx.lineTo(q[0], q[1]); ctx.stroke();
    }
  }
  const pts = markers.map((m) => [project(m.p, w, h), m]).filter((x) => x[0]).sort((a, b) => b[0][2] - a[0][2]);
  for (const [s, m] of pts) {
    const r = Math.max(2.5, 16000 / s[2]);
    ctx.fillStyle = m.class === 3 ? "#d29922" : "#58d6ff";
    ctx.beginPath(); ctx.arc(s[0], s[1], r, 0, 2 * Math.PI); ctx.fill();
  }
  drawBodies(ctx, w, h);
  requestAnimationFrame(draw);
}

const AXIS_MM = 150;
const AXIS_COLOURS = ["#ff5f56", "#3fb950", "#4c8dff"];  // body x, y, z: red, green, blue

function rotate(q, v) {  // v rotated by the unit quaternion q = [x, y, z, w]
  const [x, y, z, w] = q;
  const tx = 2 * (y * v[2] - z * v[1]), ty = 2 * (z * v[0] - x * v[2]), tz = 2 * (x * v[1] - y * v[0]);
  return [v[0] + w * tx + (y * tz - z * ty), v[1] + w * ty + (z * tx - x * tz), v[2] + w * tz + (x * ty - y * tx)];
}

function drawBodies(ctx, w, h) {  // each rigid body: three short lines along its axes at its pose
  ctx.lineWidth = 3;
  for (const b of bodies) {
    if (!b.p || !b.q) continue;
    const o = project(b.p, w, h);
    if (!o) continue;
    ctx.globalAlpha = b.status === "measured" ? 1.0 : 0.4;
    for (let k = 0; k < 3; k++) {
      const axis = [0, 0, 0];
      axis[k] = AXIS_MM;
      const d = rotate(b.q, axis);
      const e = project([b.p[0] + d[0], b.p[1] + d[1], b.p[2] + d[2]], w, h);
      if (!e) continue;
      ctx.strokeStyle = AXIS_COLOURS[k];
      ctx.beginPath(); ctx.moveTo(o[0], o[1]); ctx.lineTo(e[0], e[1]); ctx.stroke();
    }
    ctx.globalAlpha = 1.0;
    ctx.fillStyle = "#c9d1d9";
    ctx.fillText(b.name, o[0] + 6, o[1] - 6);
  }
  ctx.lineWidth = 1;
}

function fromView(q) {  // inverse of toViewAxes
  if (view.up === "y") return [q[0], q[2], -q[1]];
  if (view.up === "x") return [q[2], q[0], q[1]];
  return q;
}

function onFrame(msg) {
  framesReceived += 1;
  markers = msg.markers;
  bodies = msg.bodies || [];
  const live = $("live");
  live.dataset.bodies = String(bodies.filter((b) => b.status === "measured").length);
  live.dataset.frames = String(framesReceived);
  live.dataset.frame = String(msg.frame);
  live.dataset.markers = String(markers.length);
  live.dataset.firstP = markers.length ? JSON.stringify(markers[0].p) : "";
  if (markers.length) {  // follow the actor slowly
    let sx = 0, sy = 0, sz = 0;
    for (const m of markers) { const q = toViewAxes(m.p); sx += q[0]; sy += q[1]; sz += q[2]; }
    const n = markers.length, target = [sx / n, sy / n, sz / n];
    view.center = view.center ? view.center.map((v, i) => v + 0.05 * (target[i] - v)) : target;
  }
  if (framesReceived % 10 === 0) {
    $("frames").textContent = String(framesReceived);
    $("nmarkers").textContent = String(markers.length);
  }
}

function base64url(text) {
  const bytes = new TextEncoder().encode(text);
  return btoa(String.fromCharCode(...bytes)).replace(/\+/g, "-").replace(/\//g, "_").replace(/=+$/, "");
}

function connectLive() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  // with a token the WebSocket carries it as a subprotocol (a browser cannot set its headers)
  const token = $("token").value.trim();
  const protocols = token ? ["mvcap.v1", "mvcap.bearer." + base64url(token)] : [];
  const ws = new WebSocket(`${proto}//${location.host}${API}/live?decimation=2`, protocols);
  ws.onopen = () => { $("ws-state").textContent = "WebSocket open"; };
  ws.onmessage = (ev) => onFrame(JSON.parse(ev.data));
  ws.onclose = () => { $("ws-state").textContent = "WebSocket closed, reconnecting…"; setTimeout(connectLive, 1000); };
}

function setupOrbit() {
  const cv = $("view");
  let drag = null;
  cv.addEventListener("pointerdown", (e) => { drag = [e.clientX, e.clientY]; cv.setPointerCapture(e.pointerId); });
  cv.addEventListener("pointerup", () => { drag = null; });
  cv.addEventListener("pointermove", (e) => {
    if (!drag) return;
    view.yaw += (e.clientX - drag[0]) * 0.01;
    view.pitch = Math.max(-1.5, Math.min(1.5, view.pitch + (e.clientY - drag[1]) * 0.01));
    drag = [e.clientX, e.clientY];
  });
  cv.addEventListener("wheel", (e) => {
    e.preventDefault();
    view.dist = Math.max(1000, Math.min(40000, view.dist * (e.deltaY > 0 ? 1.1 : 0.9)));
  }, { passive: false });
}

// ---- status and cameras -----------------------------------------------------------------------------------
function cameraTile(c) {
  const el = document.createElement("div");
  el.className = "camera-tile";
  el.dataset.camera = String(c.id);
  el.dataset.connected = String(c.connected);
  el.innerHTML = `<div class="name"></div><div class="fig"></div>`;
  el.querySelector(".name").textContent = `${c.name} ${c.connected ? "●" : "○ disconnected"}`;
  el.querySelector(".fig").textContent =
    `${c.fps_hz.toFixed(1)} fps · ${c.drops} drops · ${c.reconnects} reconnects` + (c.last_error ? ` · ${c.last_error}` : "");
  el.title = c.url;
  return el;
}

async function refreshStatus() {
  try {
    const s = await api("GET", "/status");
    const st = $("state");
    st.textContent = s.state;
    st.className = "pill " + (s.state.includes("degraded") ? "warn" : s.state === "idle" ? "" : "ok");
    $("rate").textContent = `${s.fps_hz.toFixed(1)} fps · ${s.capture.dropped_sets} sets dropped`;
    const lat = s.latency_ms.exposure_to_sent.n ? s.latency_ms.exposure_to_sent : s.latency_ms.exposure_to_fused;
    $("latency").textContent = lat.n ? `latency p50 ${lat.p50_ms.toFixed(1)} ms · p99 ${lat.p99_ms.toFixed(1)} ms` : "latency –";
    const sync = $("sync");
    sync.textContent = s.trigger.synchronised ? "hardware-synchronised" : "not hardware-synchronised";
    sync.className = "pill " + (s.trigger.synchronised ? "ok" : "warn");
    sync.title = s.trigger.reason || "";
    $("cameras").replaceChildren(...s.cameras.map(cameraTile));
    const take = s.recording.take;
    setRecording(take && s.recording.active ? take.id : null);
    if (!s.recording.active && s.recording.last_event) $("record-msg").textContent = s.recording.last_event;
  } catch (err) {
    $("state").textContent = "unreachable";
    $("state").className = "pill bad";
  }
}

// ---- takes ------------------------------------------------------------------------------------------------
function setRecording(takeId) {
  activeTake = takeId;
  const b = $("record");
  b.dataset.recording = String(!!takeId);
  b.textContent = takeId ? "■ Stop" : "● Record";
}

async function refreshTakes() {
  const takes = await api("GET", "/recordings").catch(() => []);
  const ul = $("takes");
  ul.replaceChildren(...takes.slice().reverse().map((t) => {
    const li = document.createElement("li");
    li.dataset.takeId = t.id;
    li.dataset.state = t.state;
    const a = document.createElement("a");
    a.href = `${API}/recordings/${encodeURIComponent(t.id)}/file`;
    a.textContent = t.name;
    a.setAttribute("download", `${t.id}.mcap`);
    a.addEventListener("click", (ev) => { if ($("token").value.trim()) { ev.preventDefault(); download(a); } });
    const info = document.createElement("div");
    info.className = "dim";
    info.textContent = `${t.state} · ${t.frames} frames · ${t.duration_s.toFixed(1)} s · ${t.drops} drops · ${t.started_at}`;
    li.append(a, info);
    return li;
  }));
}

// a link cannot send the token: with one, fetch the file with it and save that
async function download(a) {
  try {
    const res = await fetch(a.href, { headers: headers(false) });
    if (!res.ok) throw new Error(res.status + " " + res.statusText);
    const url = URL.createObjectURL(await res.blob());
    const tmp = document.createElement("a");
    tmp.href = url;
    tmp.download = a.getAttribute("download");
    tmp.click();
    setTimeout(() => URL.revokeObjectURL(url), 10000);
  } catch (err) {
    $("record-msg").textContent = "download failed: " + err.message;
  }
}

async function onRecord(ev) {
  ev.preventDefault();
  const msg = $("record-msg");
  try {
    if (activeTake) {
      const t = await api("POST", `/recordings/${encodeURIComponent(activeTake)}/stop`);
      msg.textContent = `stopped ${t.name}: ${t.frames} frames`;
      setRecording(null);
    } else {
      const t = await api("POST", "/recordings", { name: $("take-name").value || "take" });
      msg.textContent = `recording ${t.name}`;
      setRecording(t.id);
    }
  } catch (err) {
    msg.textContent = "error: " + err.message;
  }
  refreshTakes();
}

async function init() {
  $("token").value = localStorage.getItem("mvcap-token") || "";
  $("token").addEventListener("change", () => localStorage.setItem("mvcap-token", $("token").value));
  $("record-form").addEventListener("submit", onRecord);
  try { view.up = (await api("GET", "/status")).up_axis || "z"; } catch (err) { /* keep z */ }
  setupOrbit();
  connectLive();
  requestAnimationFrame(draw);
  refreshStatus();
  refreshTakes();
  setInterval(refreshStatus, 1000);
  setInterval(refreshTakes, 3000);
}

init();
