// mvcap operator page: the 3D view (live from /api/v1/live, or a take's replay), every camera's 2D view with its
// blobs, the fused markers reprojected and its reflection mask, camera settings, the guided wand calibration
// with coverage, recording and the takes. Plain JS, no build step, no library.
"use strict";

const API = "/api/v1";
const $ = (id) => document.getElementById(id);
const view = { yaw: -0.6, pitch: 0.3, dist: 6500, center: null, up: "z" };
const TRAIL_MS = 1000;             // trails: the last second
const THUMB_PERIOD_MS = 1000;      // one greyscale thumbnail per second in all, cameras in turn (off the hot path:
                                   // ~7 ms of appliance CPU each, bench/page_thumbnails.py)
const COLOURS = { pass: "#3fb950", warn: "#d29922", fail: "#f85149" };

let rig = null;                    // {cameras: [{name, id, image_size, K, dist, R, t}], up_axis}
let cameras = [];                  // GET /cameras
let masks = [];                    // per camera index: [[x, y, r], ...]
let markers = [];
let bodies = [];
let blobsByCamera = new Map();     // rig camera id -> {xy: [[x, y]], r: [radius]}
const trails = new Map();          // marker id -> [[t_ms, p]]
let framesReceived = 0;
let activeTake = null;
let detailCamera = null;           // index of the enlarged camera, or null
let hover = null;                  // mouse position over the 3D view
let replay = null;                 // {take, frames, rate_hz, index, playing, t0}
const thumbs = new Map();          // camera index -> HTMLImageElement (last greyscale frame)
let thumbTurn = 0;
// What the page did, for the browser test and bench/page_smoothness.py (cheap: a few counters and a ring of times).
const pageStats = {
  draws: 0, drawTimes: new Float64Array(4096),  // requestAnimationFrame draws and their times, ms (ring)
  drawBusyMs: 0, messages: 0, messageBusyMs: 0,  // time spent drawing / parsing and taking in messages
  bodies: [],                                    // the rigid bodies the last draw drew: {name, frame, origin, axes}
};
window.mvcapPage = pageStats;

// ---- requests and errors ----------------------------------------------------------------------------------
function headers(json) {
  const h = {};
  const token = $("token").value.trim();
  if (token) h["Authorization"] = "Bearer " + token;
  if (json) h["Content-Type"] = "application/json";
  return h;
}

function banner(text) {
  const b = $("api-banner");
  b.hidden = !text;
  b.textContent = text || "";
  b.dataset.kind = text ? (text.startsWith("API unreachable") ? "unreachable" : "token") : "";
}

class ApiError extends Error {
  constructor(status, message) { super(message); this.status = status; }
}

// every mutating request says application/json (the server refuses other types: cross-site protection)
async function api(method, path, body) {
  let res;
  try {
    res = await fetch(API + path, {
      method, headers: headers(method !== "GET"), body: body === undefined ? undefined : JSON.stringify(body),
    });
  } catch (err) {
    banner("API unreachable: the appliance does not answer at " + location.host + " (is mvcap running?)");
    $("state").textContent = "unreachable"; // whichever request finds it first, the pill agrees with the banner
    $("state").className = "pill bad";
    throw new ApiError(0, "API unreachable");
  }
  const data = res.status === 204 ? null : await res.json().catch(() => null);
  if (res.status === 401) {
    banner("The API token is " + ($("token").value.trim() ? "wrong" : "missing") +
      ": enter the token of the config's [server] section in the header.");
  } else if ($("api-banner").dataset.kind === "unreachable" || (res.ok && method !== "GET")) {
    banner("");
  }
  if (!res.ok) {
    let detail = data && data.detail;
    if (Array.isArray(detail)) detail = detail.map((d) => `${(d.loc || []).slice(1).join(".")}: ${d.msg}`).join("; ");
    throw new ApiError(res.status, detail || res.status + " " + res.statusText);
  }
  return data;
}

async function saveBlob(res, name) {
  const url = URL.createObjectURL(await res.blob());
  const tmp = document.createElement("a");
  tmp.href = url;
  tmp.download = name;
  document.body.append(tmp);
  tmp.click();
  tmp.remove();
  setTimeout(() => URL.revokeObjectURL(url), 10000);
}

// ---- geometry: the rig's cameras (OpenCV model, as mvcap.geometry) ------------------------------------------
function camProject(cam, p) {  // world mm -> distorted pixel [u, v], or null behind the camera
  const R = cam.R, t = cam.t;
  const x = R[0][0] * p[0] + R[0][1] * p[1] + R[0][2] * p[2] + t[0];
  const y = R[1][0] * p[0] + R[1][1] * p[1] + R[1][2] * p[2] + t[1];
  const z = R[2][0] * p[0] + R[2][1] * p[1] + R[2][2] * p[2] + t[2];
  if (z <= 1) return null;
  const a = x / z, b = y / z, d = cam.dist.concat([0, 0, 0, 0, 0]);
  const r2 = a * a + b * b, radial = 1 + d[0] * r2 + d[1] * r2 * r2 + d[4] * r2 * r2 * r2;
  const xd = a * radial + 2 * d[2] * a * b + d[3] * (r2 + 2 * a * a);
  const yd = b * radial + d[2] * (r2 + 2 * b * b) + 2 * d[3] * a * b;
  const K = cam.K;
  return [K[0][0] * xd + K[0][1] * yd + K[0][2], K[1][1] * yd + K[1][2]];
}

function camCentre(cam) {  // -R^T t
  const R = cam.R, t = cam.t;
  return [0, 1, 2].map((j) => -(R[0][j] * t[0] + R[1][j] * t[1] + R[2][j] * t[2]));
}

function camRay(cam, u, v) {  // world direction through pixel (u, v), distortion ignored (drawing only)
  const K = cam.K, R = cam.R;
  const a = (u - K[0][2]) / K[0][0], b = (v - K[1][2]) / K[1][1];
  return [0, 1, 2].map((j) => R[0][j] * a + R[1][j] * b + R[2][j]);
}

// ---- the 3D view ------------------------------------------------------------------------------------------
function toViewAxes(p) {  // world (up axis from the rig) -> view coordinates with z up
  if (view.up === "y") return [p[0], -p[2], p[1]];
  if (view.up === "x") return [p[1], p[2], p[0]];
  return p;
}

function fromView(q) {  // inverse of toViewAxes
  if (view.up === "y") return [q[0], q[2], -q[1]];
  if (view.up === "x") return [q[2], q[0], q[1]];
  return q;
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

function line(ctx, a, b, w, h) {
  const p = project(a, w, h), q = project(b, w, h);
  if (!p || !q) return;
  ctx.beginPath(); ctx.moveTo(p[0], p[1]); ctx.lineTo(q[0], q[1]); ctx.stroke();
}

function drawGrid(ctx, w, h) {  // the floor, 500 mm cells
  ctx.strokeStyle = "#222c36";
  ctx.lineWidth = 1;
  for (let i = -6; i <= 6; i++) {
    line(ctx, fromView([i * 500, -3000, 0]), fromView([i * 500, 3000, 0]), w, h);
    line(ctx, fromView([-3000, i * 500, 0]), fromView([3000, i * 500, 0]), w, h);
  }
  ctx.lineWidth = 2;  // world axes at the origin
  ["#ff5f56", "#3fb950", "#4c8dff"].forEach((colour, k) => {
    const e = [0, 0, 0]; e[k] = 300;
    ctx.strokeStyle = colour;
    line(ctx, [0, 0, 0], e, w, h);
  });
}

function drawFrusta(ctx, w, h) {  // each camera: a pyramid 400 mm deep through its image corners, and its name
  if (!rig) return;
  ctx.lineWidth = 1;
  for (const cam of rig.cameras) {
    const c = camCentre(cam), [iw, ih] = cam.image_size;
    const corners = [[0, 0], [iw, 0], [iw, ih], [0, ih]].map(([u, v]) => {
      const d = camRay(cam, u, v);
      return [c[0] + 400 * d[0], c[1] + 400 * d[1], c[2] + 400 * d[2]];
    });
    ctx.strokeStyle = "#6e7681";
    for (let k = 0; k < 4; k++) { line(ctx, c, corners[k], w, h); line(ctx, corners[k], corners[(k + 1) % 4], w, h); }
    const s = project(c, w, h);
    if (s) { ctx.fillStyle = "#8b949e"; ctx.fillText(cam.name, s[0] + 4, s[1] - 4); }
  }
}

function drawTrails(ctx, w, h, now) {
  ctx.lineWidth = 1.5;
  for (const [id, pts] of trails) {
    while (pts.length && now - pts[0][0] > TRAIL_MS) pts.shift();
    if (pts.length < 2) { if (!pts.length) trails.delete(id); continue; }
    ctx.strokeStyle = "rgba(88, 214, 255, 0.45)";
    ctx.beginPath();
    let started = false;
    for (const [, p] of pts) {
      const s = project(p, w, h);
      if (!s) continue;
      if (started) ctx.lineTo(s[0], s[1]); else { ctx.moveTo(s[0], s[1]); started = true; }
    }
    ctx.stroke();
  }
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
  const drawn = [];
  for (const b of bodies) {
    if (!b.p || !b.q) continue;
    const o = project(b.p, w, h);
    if (!o) continue;
    ctx.globalAlpha = b.status === undefined || b.status === "measured" ? 1.0 : 0.4;
    const ends = [];
    for (let k = 0; k < 3; k++) {
      const axis = [0, 0, 0];
      axis[k] = AXIS_MM;
      const d = rotate(b.q, axis);
      const tip = [b.p[0] + d[0], b.p[1] + d[1], b.p[2] + d[2]];
      ctx.strokeStyle = AXIS_COLOURS[k];
      line(ctx, b.p, tip, w, h);
      const s = project(tip, w, h);
      ends.push(s ? [s[0], s[1]] : null);
    }
    drawn.push({ name: b.name, frame: replay ? replay.frames[replay.index].frame : Number($("live").dataset.frame),
                 origin: [o[0], o[1]], axes: ends });
    ctx.globalAlpha = 1.0;
    ctx.fillStyle = "#c9d1d9";
    ctx.fillText(b.name, o[0] + 6, o[1] - 6);
  }
  ctx.lineWidth = 1;
  pageStats.bodies = drawn;
}

function draw(now) {  // at the display's rate, whatever the WebSocket's: from the latest message only
  const t0 = performance.now();
  pageStats.drawTimes[pageStats.draws % pageStats.drawTimes.length] = now;
  pageStats.draws += 1;
  const cv = $("view");
  const ctx = cv.getContext("2d");
  const w = cv.width, h = cv.height;
  ctx.fillStyle = "#0b0e11";
  ctx.fillRect(0, 0, w, h);
  ctx.font = "12px system-ui, sans-serif";
  if (replay) stepReplay(now);
  drawGrid(ctx, w, h);
  drawFrusta(ctx, w, h);
  drawTrails(ctx, w, h, replay ? replayClock() : performance.now());
  const pts = markers.map((m) => [project(m.p, w, h), m]).filter((x) => x[0]).sort((a, b) => b[0][2] - a[0][2]);
  let nearest = null, best = 144;  // hover: the nearest marker within 12 px
  for (const [s, m] of pts) {
    const r = Math.max(2.5, 24000 / s[2]);
    ctx.fillStyle = m.class === 3 ? "#d29922" : "#58d6ff";
    ctx.beginPath(); ctx.arc(s[0], s[1], r, 0, 2 * Math.PI); ctx.fill();
    if (hover) {
      const d2 = (s[0] - hover[0]) ** 2 + (s[1] - hover[1]) ** 2;
      if (d2 < best) { best = d2; nearest = [s, m]; }
    }
  }
  drawBodies(ctx, w, h);
  const label = nearest ? `${nearest[1].label} (id ${nearest[1].id})` : "";
  if (nearest) {
    ctx.fillStyle = "#e6e9ec";
    ctx.fillText(label, nearest[0][0] + 8, nearest[0][1] - 8);
  }
  if ($("hover-label").textContent !== label) $("hover-label").textContent = label;
  if (!$("screen-cameras").hidden) drawCameraViews();
  pageStats.drawBusyMs += performance.now() - t0;
  requestAnimationFrame(draw);
}

function addToTrails(list, t) {
  for (const m of list) {
    let pts = trails.get(m.id);
    if (!pts) { pts = []; trails.set(m.id, pts); }
    pts.push([t, m.p]);
  }
}

function setupOrbit() {
  const cv = $("view");
  let drag = null;
  cv.addEventListener("pointerdown", (e) => { drag = [e.clientX, e.clientY]; cv.setPointerCapture(e.pointerId); });
  cv.addEventListener("pointerup", () => { drag = null; });
  cv.addEventListener("pointerleave", () => { hover = null; });
  cv.addEventListener("pointermove", (e) => {
    const r = cv.getBoundingClientRect();
    hover = [(e.clientX - r.left) * cv.width / r.width, (e.clientY - r.top) * cv.height / r.height];
    if (!drag) return;
    view.yaw += (e.clientX - drag[0]) * 0.01;
    view.pitch = Math.max(-1.5, Math.min(1.5, view.pitch + (e.clientY - drag[1]) * 0.01));
    drag = [e.clientX, e.clientY];
  });
  cv.addEventListener("wheel", (e) => {
    e.preventDefault();
    zoom(e.deltaY > 0 ? 1.1 : 0.9);
  }, { passive: false });
  cv.addEventListener("keydown", (e) => {  // keyboard: arrows orbit, +/- zoom
    const keys = { ArrowLeft: () => { view.yaw -= 0.1; }, ArrowRight: () => { view.yaw += 0.1; },
      ArrowUp: () => { view.pitch = Math.min(1.5, view.pitch + 0.1); },
      ArrowDown: () => { view.pitch = Math.max(-1.5, view.pitch - 0.1); },
      "+": () => zoom(0.9), "=": () => zoom(0.9), "-": () => zoom(1.1) };
    if (keys[e.key]) { e.preventDefault(); keys[e.key](); }
  });
}

function zoom(f) { view.dist = Math.max(1000, Math.min(40000, view.dist * f)); }

// ---- live ------------------------------------------------------------------------------------------------
function onFrame(msg) {
  framesReceived += 1;
  const live = $("live");
  live.dataset.frames = String(framesReceived);
  if (msg.blobs) {
    blobsByCamera = new Map(msg.blobs.map((b) => [b.camera, { xy: b.xy_px, r: b.radius_px || [] }]));
    live.dataset.blobs = String(msg.blobs.reduce((n, b) => n + b.xy_px.length, 0));
  }
  if (replay) return;  // replaying a take: the live stream only feeds the camera views
  markers = msg.markers;
  bodies = msg.bodies || [];
  addToTrails(markers, performance.now());
  live.dataset.bodies = String(bodies.filter((b) => b.status === "measured").length);
  live.dataset.frame = String(msg.frame);
  live.dataset.markers = String(markers.length);
  live.dataset.firstP = markers.length ? JSON.stringify(markers[0].p) : "";
  followMarkers(markers);
  if (framesReceived % 10 === 0) {
    $("frames").textContent = String(framesReceived);
    $("nmarkers").textContent = String(markers.length);
  }
}

function followMarkers(list) {  // follow the markers slowly
  if (!list.length) return;
  let sx = 0, sy = 0, sz = 0;
  for (const m of list) { const q = toViewAxes(m.p); sx += q[0]; sy += q[1]; sz += q[2]; }
  const n = list.length, target = [sx / n, sy / n, sz / n];
  view.center = view.center ? view.center.map((v, i) => v + 0.05 * (target[i] - v)) : target;
}

function base64url(text) {
  const bytes = new TextEncoder().encode(text);
  return btoa(String.fromCharCode(...bytes)).replace(/\+/g, "-").replace(/\//g, "_").replace(/=+$/, "");
}

let ws = null;
// Every camera's blobs are most of a message and of what it costs the appliance to send (halving its fused rate
// at 240 fps on a loaded 2-core machine: bench/page_smoothness.py): asked for only while the camera views show.
function wantBlobs() { return !$("screen-cameras").hidden; }

function syncLiveBlobs() {  // on a screen change: the stream again, with or without blobs, at once
  if (!ws || ws.mvcapBlobs === wantBlobs()) return;
  const old = ws;
  old.onclose = null;
  old.close();
  connectLive();
}

function connectLive() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  // with a token the WebSocket carries it as a subprotocol (a browser cannot set its headers)
  const token = $("token").value.trim();
  const protocols = token ? ["mvcap.v1", "mvcap.bearer." + base64url(token)] : [];
  const blobs = wantBlobs();
  if (!blobs) blobsByCamera = new Map();
  ws = new WebSocket(`${proto}//${location.host}${API}/live?decimation=2&blobs=${blobs}`, protocols);
  ws.mvcapBlobs = blobs;
  let opened = false;
  ws.onopen = () => { opened = true; $("ws-state").textContent = "WebSocket open"; };
  ws.onmessage = (ev) => {  // only takes the message in: drawing is draw()'s, at the display's rate
    const t0 = performance.now();
    onFrame(JSON.parse(ev.data));
    pageStats.messages += 1;
    pageStats.messageBusyMs += performance.now() - t0;
  };
  ws.onclose = () => {
    $("ws-state").textContent = opened ? "WebSocket closed, reconnecting…" : "WebSocket refused, retrying…";
    setTimeout(connectLive, 1000);
  };
}

// ---- camera views -----------------------------------------------------------------------------------------
function cameraTile(c) {  // the health tile in the side panel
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

function buildCameraViews() {  // one canvas per camera, built once the cameras are known
  const grid = $("camera-views");
  if (grid.children.length === cameras.length) return;
  grid.replaceChildren(...cameras.map((c, i) => {
    const fig = document.createElement("figure");
    fig.className = "cam-view";
    fig.dataset.camera = String(i);
    fig.tabIndex = 0;
    fig.setAttribute("role", "button");
    fig.setAttribute("aria-label", `camera ${c.name}: enlarge`);
    const cv = document.createElement("canvas");
    const [w, h] = c.image_size;
    cv.width = 376; cv.height = Math.round(376 * h / w);
    const cap = document.createElement("figcaption");
    cap.textContent = c.name;
    fig.append(cv, cap);
    const open = () => openDetail(i);
    fig.addEventListener("click", open);
    fig.addEventListener("keydown", (e) => { if (e.key === "Enter" || e.key === " ") { e.preventDefault(); open(); } });
    return fig;
  }));
}

function drawCamera(cv, i) {  // thumbnail, mask discs, blobs at their sizes, fused markers reprojected
  const cam = rig && rig.cameras[i], info = cameras[i];
  if (!info) return { blobs: 0 };
  const ctx = cv.getContext("2d");
  const [iw, ih] = info.image_size;
  const s = cv.width / iw;
  ctx.fillStyle = "#000";
  ctx.fillRect(0, 0, cv.width, cv.height);
  const img = thumbs.get(i);
  if (img && img.complete && img.naturalWidth) ctx.drawImage(img, 0, 0, cv.width, cv.height);
  ctx.lineWidth = 1;
  ctx.fillStyle = "rgba(248, 81, 73, 0.35)";
  ctx.strokeStyle = "#f85149";
  for (const [x, y, r] of masks[i] || []) {
    ctx.beginPath(); ctx.arc(x * s, y * s, Math.max(r * s, 1), 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
  }
  const b = cam ? blobsByCamera.get(cam.id) : null;
  ctx.strokeStyle = "#58a6ff";
  ctx.lineWidth = 1.5;
  for (let k = 0; b && k < b.xy.length; k++) {
    const r = Math.max((b.r[k] || 2) * s, 2);
    ctx.beginPath(); ctx.arc(b.xy[k][0] * s, b.xy[k][1] * s, r + 1.5, 0, 2 * Math.PI); ctx.stroke();
  }
  ctx.strokeStyle = "#e3b341";
  ctx.lineWidth = 1;
  if (cam) {
    for (const m of markers) {
      const uv = camProject(cam, m.p);
      if (!uv || uv[0] < 0 || uv[1] < 0 || uv[0] > iw || uv[1] > ih) continue;
      const x = uv[0] * s, y = uv[1] * s;
      ctx.beginPath(); ctx.moveTo(x - 4, y); ctx.lineTo(x + 4, y); ctx.moveTo(x, y - 4); ctx.lineTo(x, y + 4); ctx.stroke();
    }
  }
  return { blobs: b ? b.xy.length : 0 };
}

function drawCameraViews() {
  for (const fig of $("camera-views").children) {
    const i = Number(fig.dataset.camera);
    const r = drawCamera(fig.querySelector("canvas"), i);
    fig.dataset.blobs = String(r.blobs);
    fig.dataset.discs = String((masks[i] || []).length);
  }
  if (detailCamera !== null) {
    const r = drawCamera($("detail-view"), detailCamera);
    $("camera-detail").dataset.blobs = String(r.blobs);
  }
}

function refreshThumb(i) {  // one JPEG from /cameras/{i}/image, decoded by the browser
  if (!cameras[i]) return;
  const img = new Image();
  img.onload = () => { thumbs.set(i, img); };
  const token = $("token").value.trim();
  if (token) {  // an <img> cannot send the token
    fetch(`${API}/cameras/${i}/image?quality=60`, { headers: headers(false) })
      .then((r) => (r.ok ? r.blob() : null)).then((b) => { if (b) img.src = URL.createObjectURL(b); }).catch(() => {});
  } else {
    img.src = `${API}/cameras/${i}/image?quality=60&t=${Date.now()}`;
  }
}

function thumbTick() {  // only while the camera screen is shown: cameras in turn, the enlarged one every other
  if ($("screen-cameras").hidden || !cameras.length) return;
  thumbTurn += 1;
  if (detailCamera !== null && thumbTurn % 2 === 0) refreshThumb(detailCamera);
  else refreshThumb(Math.floor(thumbTurn / (detailCamera !== null ? 2 : 1)) % cameras.length);
}

function openDetail(i) {
  detailCamera = i;
  const c = cameras[i];
  $("camera-detail").hidden = false;
  $("camera-detail").dataset.camera = String(i);
  $("detail-title").textContent = `camera ${c.name} · ${c.url}`;
  const cv = $("detail-view");
  cv.width = c.image_size[0]; cv.height = c.image_size[1];
  renderSettings(c);
  refreshThumb(i);
  $("detection-info").textContent = `measured ${c.fps_hz} Hz · threshold: the grey level a pixel must exceed ` +
    "to be part of a blob (this camera's detection)";
  cv.focus();
}

const SETTING_LABELS = { exposure_us: "exposure µs", gain_db: "gain dB", fps_hz: "frame rate Hz",
  threshold: "threshold" };

function renderSettings(c) {  // one number field per setting the camera reports a range for; read-only ones say why
  const fields = $("settings-fields");
  const ranges = c.setting_ranges || {};
  fields.replaceChildren(...Object.keys(ranges).map((key) => {
    const r = ranges[key];
    const label = document.createElement("label");
    label.textContent = (SETTING_LABELS[key] || key) + " ";
    const input = document.createElement("input");
    input.type = "number";
    input.name = key;
    input.id = "setting-" + key;
    if (r.min !== null && r.min !== undefined) input.min = r.min;
    if (r.max !== null && r.max !== undefined) input.max = r.max;
    input.step = key === "threshold" ? "1" : "any";
    const v = r.read_only ? r.min : c.settings[key];
    input.value = v === null || v === undefined ? "" : String(v);
    const hint = document.createElement("span");
    hint.className = "dim";
    hint.id = "setting-" + key + "-hint";
    input.setAttribute("aria-describedby", hint.id);
    if (r.read_only) {  // still focusable (and read by a screen reader), never sent
      input.readOnly = true;
      input.dataset.readOnly = "true";
      hint.textContent = ` read-only: ${r.read_only}`;
      hint.className = "dim read-only";
    } else {
      hint.textContent = ` ${r.min ?? "–"} … ${r.max ?? "–"} ${r.unit || ""}`;
    }
    label.append(input, hint);
    return label;
  }));
  if (!Object.keys(ranges).length) fields.textContent = "this camera's driver reports no adjustable settings";
}

async function onSettings(ev) {
  ev.preventDefault();
  const i = detailCamera;
  if (i === null) return;
  const body = {};
  for (const input of $("settings-fields").querySelectorAll("input")) {
    if (input.readOnly) continue;
    if (input.value !== "" && Number(input.value) !== cameras[i].settings[input.name]) body[input.name] = Number(input.value);
  }
  const msg = $("settings-msg");
  if (!Object.keys(body).length) { msg.textContent = "nothing changed"; return; }
  const persist = $("settings-persist").checked ? "?persist=true" : "";
  try {
    const c = await api("PATCH", `/cameras/${i}${persist}`, body);
    cameras[i] = c;
    msg.textContent = "applied: " + Object.entries(body).map(([k, v]) => `${k} ${v}`).join(", ") + (persist ? " (kept)" : "");
    msg.dataset.ok = "true";
  } catch (err) {
    msg.textContent = "refused: " + err.message;
    msg.dataset.ok = "false";
  }
}

async function putMask(i, discs) {
  const m = await api("PUT", `/cameras/${i}/mask`, { discs: discs.map(([x, y, r]) => ({ x_px: x, y_px: y, r_px: r })) });
  masks[i] = m.discs_px;
}

function setupDetail() {
  const cv = $("detail-view");
  cv.addEventListener("click", async (e) => {  // click adds a disc, shift-click removes the nearest
    const i = detailCamera;
    if (i === null) return;
    const rect = cv.getBoundingClientRect();
    const x = (e.clientX - rect.left) * cv.width / rect.width, y = (e.clientY - rect.top) * cv.height / rect.height;
    let discs = (masks[i] || []).slice();
    if (e.shiftKey) {
      let best = -1, bd = Infinity;
      discs.forEach(([dx, dy], k) => { const d = (dx - x) ** 2 + (dy - y) ** 2; if (d < bd) { bd = d; best = k; } });
      if (best >= 0) discs.splice(best, 1);
    } else {
      discs.push([x, y, Number($("mask-radius").value) || 8]);
    }
    try { await putMask(i, discs); } catch (err) { $("mask-state").textContent = "mask: " + err.message; }
  });
  $("mask-clear").addEventListener("click", async () => {
    if (detailCamera === null) return;
    try { masks[detailCamera] = (await api("DELETE", `/cameras/${detailCamera}/mask`)).discs_px; }
    catch (err) { $("mask-state").textContent = "mask: " + err.message; }
  });
  $("detail-close").addEventListener("click", () => {
    const i = detailCamera;
    detailCamera = null;
    $("camera-detail").hidden = true;
    const fig = document.querySelector(`.cam-view[data-camera="${i}"]`);
    if (fig) fig.focus();
  });
  $("settings-form").addEventListener("submit", onSettings);
  $("camera-detail").addEventListener("keydown", (e) => { if (e.key === "Escape") $("detail-close").click(); });
}

// ---- reflection masks ---------------------------------------------------------------------------------------
function showMasks(m) {
  masks = m.cameras.map((c) => c.discs_px);
  const l = m.learning, st = $("mask-state");
  st.dataset.state = l.state;
  st.dataset.discs = String(masks.reduce((n, d) => n + d.length, 0));
  st.textContent = l.state === "learning" ? `masking: ${l.frames}/${l.target_frames} frame sets — keep the volume empty`
    : `${st.dataset.discs} masked discs` + (l.state === "done" ? ` · ${l.message}` : "") + (m.saved_to ? " · saved" : "");
}

async function refreshMasks() {
  try { showMasks(await api("GET", "/masks")); } catch (err) { /* banner says why */ }
}

async function onLearn() {
  try {
    await api("POST", "/masks/learn", { frames: Number($("mask-frames").value) || 60, margin_px: Number($("mask-margin").value) || 0 });
    refreshMasks();
  } catch (err) { $("mask-state").textContent = "masking refused: " + err.message; }
}

async function onSaveMasks() {
  try { showMasks(await api("POST", "/masks/save")); } catch (err) { $("mask-state").textContent = "save failed: " + err.message; }
}

// ---- guided calibration -------------------------------------------------------------------------------------
function heat(v, max) {  // 0 -> dark, max -> bright yellow
  if (!v) return "#161b22";
  const t = Math.min(1, Math.log1p(v) / Math.log1p(max));
  return `hsl(${Math.round(220 - 170 * t)}, 80%, ${Math.round(25 + 35 * t)}%)`;
}

function showCoverage(cov) {
  const box = $("coverage");
  if (box.children.length !== cov.cameras.length) {
    box.replaceChildren(...cov.cameras.map((c) => {
      const fig = document.createElement("figure");
      fig.className = "coverage-cam";
      const cv = document.createElement("canvas");
      cv.width = 160; cv.height = Math.round(160 * c.image_size[1] / c.image_size[0]);
      const cap = document.createElement("figcaption");
      fig.append(cv, cap);
      return fig;
    }));
  }
  cov.cameras.forEach((c, k) => {
    const fig = box.children[k];
    const cv = fig.querySelector("canvas"), ctx = cv.getContext("2d");
    const cw = cv.width / cov.columns, ch = cv.height / cov.rows;
    const max = Math.max(1, ...c.cells.flat());
    c.cells.forEach((row, y) => row.forEach((v, x) => {
      ctx.fillStyle = heat(v, max);
      ctx.fillRect(x * cw, y * ch, cw - 1, ch - 1);
    }));
    fig.dataset.samples = String(c.samples);
    fig.dataset.fraction = String(c.fraction);
    fig.querySelector("figcaption").textContent = `${c.name}: ${c.samples} samples · ${Math.round(100 * c.fraction)} % of cells`;
  });
}

function statusBadge(st) {
  const s = document.createElement("span");
  s.className = "badge " + st;
  s.textContent = st;
  return s;
}

function pairStatus(p, th) {  // the report gives pairs figures, not a verdict: judge them by the thresholds
  const bad = (v, warn, fail) => (v > fail ? "fail" : v > warn ? "warn" : "pass");
  const order = { pass: 0, warn: 1, fail: 2 };
  const a = Number.isFinite(p.rms_px) ? bad(p.rms_px, th.rms_px_warn, th.rms_px_fail) : "warn";
  const b = Number.isFinite(p.wand_length_sd_mm) ? bad(p.wand_length_sd_mm, th.wand_sd_mm_warn, th.wand_sd_mm_fail) : "pass";
  const c = p.points < th.points_fail ? "fail" : p.points < th.points_warn ? "warn" : "pass";
  return [a, b, c].reduce((x, y) => (order[y] > order[x] ? y : x));
}

function fmt(v, d = 3) { return v === null || v === undefined || !Number.isFinite(v) ? "–" : v.toFixed(d); }

function showReport(rep) {
  const box = $("cal-report");
  if (!rep) { box.replaceChildren(); box.dataset.status = ""; return; }
  box.dataset.status = rep.status;
  const head = document.createElement("p");
  head.append(statusBadge(rep.status), ` reprojection RMS ${fmt(rep.reprojection_rms_px)} px over ${rep.points} points · ` +
    `3D residual ${fmt(rep.residual_3d_mean_mm)} mm` + (rep.wand ? ` · wand SD ${fmt(rep.wand.length_sd_mm)} mm` : ""));
  const table = document.createElement("table");
  table.innerHTML = "<thead><tr><th>camera / pair</th><th>verdict</th><th>RMS px</th><th>points</th><th>coverage / wand SD</th></tr></thead>";
  const body = document.createElement("tbody");
  for (const [name, c] of Object.entries(rep.cameras)) {
    const tr = document.createElement("tr");
    tr.dataset.camera = name;
    tr.innerHTML = `<td>camera ${name}</td><td></td><td>${fmt(c.rms_px)}</td><td>${c.points}</td><td>${Math.round(100 * c.image_coverage)} %</td>`;
    tr.children[1].append(statusBadge(c.status));
    body.append(tr);
  }
  for (const [name, p] of Object.entries(rep.pairs)) {
    const tr = document.createElement("tr");
    tr.dataset.pair = name;
    tr.innerHTML = `<td>pair ${name}</td><td></td><td>${fmt(p.rms_px)}</td><td>${p.points}</td><td>${fmt(p.wand_length_sd_mm)} mm</td>`;
    tr.children[1].append(statusBadge(pairStatus(p, rep.thresholds)));
    body.append(tr);
  }
  table.append(body);
  const advice = document.createElement("ul");
  advice.className = "advice";
  for (const c of rep.checks.filter((c) => c.status !== "pass")) {
    const li = document.createElement("li");
    li.append(statusBadge(c.status), " " + c.message);
    advice.append(li);
  }
  if (!advice.children.length) advice.innerHTML = "<li>every check passed</li>";
  box.replaceChildren(head, table, advice);
}

let lastCalState = "";
async function refreshCalibration() {
  try {
    const s = await api("GET", "/calibration/status");
    const el = $("cal-state");
    el.dataset.state = s.state;
    el.dataset.samples = String(s.wand_frames);
    if (s.state !== "solved") { delete el.dataset.applied; delete el.dataset.rig; }
    el.textContent = el.dataset.applied === "true" ? `calibration applied: rig ${el.dataset.rig} is live`
      : `calibration: ${s.state} · ${s.message} · ${s.wand_frames} wand samples of ${s.framesets} frame sets` +
        (s.error ? ` · ${s.error}` : "");
    $("cal-progress").value = s.state === "solving" ? s.fraction : s.state === "solved" ? 1 : 0;
    $("cal-start").disabled = s.state === "capturing" || s.state === "solving";
    $("cal-stop").disabled = s.state !== "capturing";
    $("cal-solve").disabled = s.state !== "captured";
    $("cal-apply").disabled = s.state !== "solved";
    if (s.state === "capturing" || lastCalState !== s.state) showCoverage(await api("GET", "/calibration/coverage"));
    if (lastCalState !== s.state && (s.state === "solved" || s.state === "failed" || s.state === "idle")) {
      showReport((await api("GET", "/calibration/report")).report);
    }
    lastCalState = s.state;
    showGround(await api("GET", "/calibration/ground"));
  } catch (err) { /* banner says why */ }
}

let lastGroundState = "idle";
function showGround(g) {
  const el = $("ground-state");
  el.dataset.state = g.state;
  el.textContent = g.state === "recording" ? `floor: recording ${g.frames}/${g.target_frames} frame sets — keep the L-frame still`
    : `floor: ${g.message}` + (g.fit_mm !== null ? ` (fit ${g.fit_mm.toFixed(2)} mm, rotated ${g.rotation_deg.toFixed(2)}°)` : "");
  if (g.state === "done" && lastGroundState !== "done") loadRig();
  lastGroundState = g.state;
}

async function onGround() {
  try { showGround(await api("POST", "/calibration/ground", { frames: Number($("ground-frames").value) || 30 })); }
  catch (err) { $("ground-state").textContent = "floor: " + err.message; }
}

async function calAction(path, body) {
  try { await api("POST", path, body); } catch (err) { $("cal-state").textContent = "calibration: " + err.message; }
  refreshCalibration();
}

async function onApply() {
  try {
    const a = await api("POST", "/calibration/apply");
    $("cal-state").dataset.applied = "true";
    $("cal-state").dataset.rig = a.rig_name;
    $("cal-state").textContent = `calibration applied: rig ${a.rig_name} is live`;
    await loadRig();
  } catch (err) { $("cal-state").textContent = "apply refused: " + err.message; }
}

// ---- status, recording and takes ----------------------------------------------------------------------------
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
    cameras = s.cameras.map((c, i) => ({ ...(cameras[i] || {}), ...c }));
    $("cameras").replaceChildren(...s.cameras.map(cameraTile));
    buildCameraViews();
    const take = s.recording.take;
    setRecording(take && s.recording.active ? take.id : null);
    if (!s.recording.active && s.recording.last_event) $("record-msg").textContent = s.recording.last_event;
  } catch (err) {
    $("state").textContent = err.status === 0 ? "unreachable" : err.status === 401 ? "token needed" : "error";
    $("state").className = "pill bad";
  }
}

function setRecording(takeId) {
  activeTake = takeId;
  const b = $("record");
  b.dataset.recording = String(!!takeId);
  b.textContent = takeId ? "■ Stop" : "● Record";
}

function takeButton(text, title, onClick) {
  const b = document.createElement("button");
  b.type = "button";
  b.textContent = text;
  b.title = title;
  b.addEventListener("click", onClick);
  return b;
}

async function refreshTakes() {
  let takes;
  try { takes = await api("GET", "/recordings"); } catch (err) { return; }
  const ul = $("takes");
  ul.replaceChildren(...takes.slice().reverse().map((t) => {
    const li = document.createElement("li");
    li.dataset.takeId = t.id;
    li.dataset.state = t.state;
    const a = document.createElement("a");
    a.href = `${API}/recordings/${encodeURIComponent(t.id)}/file`;
    a.textContent = t.name;
    a.setAttribute("download", `${t.id}.mcap`);
    a.title = "download the MCAP file";
    a.addEventListener("click", (ev) => { if ($("token").value.trim()) { ev.preventDefault(); download(a); } });
    const info = document.createElement("div");
    info.className = "dim";
    info.textContent = `${t.state} · ${t.frames} frames · ${t.duration_s.toFixed(1)} s · ${t.drops} drops · ${t.started_at}`;
    li.append(a, info);
    if (t.state !== "recording") {
      const row = document.createElement("div");
      row.className = "take-actions";
      row.append(takeButton("▶ Replay", "replay in the 3D view", () => openReplay(t.id)));
      for (const fmtName of ["c3d", "trc", "csv"]) {
        const b = takeButton(fmtName.toUpperCase(), `export and download ${fmtName.toUpperCase()}`, () => exportTake(t.id, fmtName));
        b.className = "export-" + fmtName;
        row.append(b);
      }
      row.append(takeButton("Rename", "rename this take", () => renameTake(t)));
      const del = takeButton("Delete", "delete this take and its files", () => deleteTake(t));
      del.className = "danger";
      row.append(del);
      li.append(row);
    }
    return li;
  }));
}

function takesMsg(text) { $("record-msg").textContent = text; }

// a link cannot send the token: with one, fetch the file with it and save that
async function download(a) {
  try {
    const res = await fetch(a.href, { headers: headers(false) });
    if (!res.ok) throw new Error(res.status + " " + res.statusText);
    await saveBlob(res, a.getAttribute("download"));
  } catch (err) {
    takesMsg("download failed: " + err.message);
  }
}

async function exportTake(id, format) {
  try {
    const res = await fetch(`${API}/recordings/${encodeURIComponent(id)}/export`, {
      method: "POST", headers: headers(true), body: JSON.stringify({ format }),
    });
    if (res.status === 401) banner("The API token is wrong or missing: exports need it.");
    if (!res.ok) throw new Error(((await res.json().catch(() => null)) || {}).detail || res.status);
    await saveBlob(res, `${id}.${format}`);
    takesMsg(`exported ${id}.${format}`);
    document.body.dataset.lastExport = `${id}.${format}`;
  } catch (err) {
    takesMsg("export failed: " + err.message);
  }
}

async function renameTake(t) {
  const name = prompt(`New name for ${t.name}`, t.name);
  if (!name || name === t.name) return;
  try { await api("PATCH", `/recordings/${encodeURIComponent(t.id)}`, { name }); takesMsg(`renamed to ${name}`); }
  catch (err) { takesMsg("rename failed: " + err.message); }
  refreshTakes();
}

async function deleteTake(t) {
  if (!confirm(`Delete take ${t.name} and its files?`)) return;
  try { await api("DELETE", `/recordings/${encodeURIComponent(t.id)}`); takesMsg(`deleted ${t.name}`); }
  catch (err) { takesMsg("delete failed: " + err.message); }
  refreshTakes();
}

async function onRecord(ev) {
  ev.preventDefault();
  try {
    if (activeTake) {
      const t = await api("POST", `/recordings/${encodeURIComponent(activeTake)}/stop`);
      takesMsg(`stopped ${t.name}: ${t.frames} frames`);
      setRecording(null);
    } else {
      const t = await api("POST", "/recordings", { name: $("take-name").value || "take" });
      takesMsg(`recording ${t.name}`);
      setRecording(t.id);
    }
  } catch (err) {
    takesMsg("error: " + err.message);
  }
  refreshTakes();
}

// ---- replay -----------------------------------------------------------------------------------------------
async function openReplay(id) {
  try {
    const r = await api("GET", `/recordings/${encodeURIComponent(id)}/replay?max_frames=5000`);
    if (!r.frames.length) { takesMsg(`take ${id} has no fused frames`); return; }
    replay = { take: id, frames: r.frames, rate: r.rate_hz / r.step, index: 0, playing: true, t0: performance.now() };
    trails.clear();
    const scrub = $("replay-scrub");
    scrub.max = String(r.frames.length - 1);
    scrub.value = "0";
    $("replay").hidden = false;
    $("replay").dataset.take = id;
    $("live").dataset.mode = "replay";
    $("replay-play").textContent = "❚❚ Pause";
    selectTab("tab-live");
    showReplayFrame(0);
    $("replay-scrub").focus();
  } catch (err) {
    takesMsg("replay failed: " + err.message);
  }
}

function replayClock() {  // the take's time of the shown frame, ms (trails use it as their clock)
  return replay ? (replay.frames[replay.index].t_s || 0) * 1000 : 0;
}

function showReplayFrame(i) {
  replay.index = Math.max(0, Math.min(replay.frames.length - 1, i));
  const f = replay.frames[replay.index];
  markers = f.markers.map((m) => ({ ...m, class: 1 }));
  bodies = f.bodies;
  trails.clear();  // the last second of the take before this frame
  const lo = Math.max(0, replay.index - Math.ceil(replay.rate * TRAIL_MS / 1000));
  for (let k = lo; k <= replay.index; k++) addToTrails(replay.frames[k].markers, replay.frames[k].t_s * 1000);
  followMarkers(markers);
  $("replay-scrub").value = String(replay.index);
  $("replay-time").textContent = `${(f.t_s || 0).toFixed(2)} s · frame ${f.frame}`;
  const el = $("replay");
  el.dataset.frame = String(f.frame);
  el.dataset.index = String(replay.index);
  el.dataset.markers = String(markers.length);
}

function stepReplay(now) {
  if (!replay.playing) return;
  const i = Math.floor(((now - replay.t0) / 1000) * replay.rate);
  if (i >= replay.frames.length) { replay.playing = false; $("replay-play").textContent = "▶ Play"; return; }
  if (i !== replay.index) showReplayFrame(i);
}

function setupReplay() {
  $("replay-scrub").addEventListener("input", (e) => {
    if (!replay) return;
    replay.playing = false;
    $("replay-play").textContent = "▶ Play";
    showReplayFrame(Number(e.target.value));
  });
  $("replay-play").addEventListener("click", () => {
    if (!replay) return;
    replay.playing = !replay.playing;
    if (replay.playing) {
      if (replay.index >= replay.frames.length - 1) replay.index = 0;
      replay.t0 = performance.now() - (replay.index / replay.rate) * 1000;
    }
    $("replay-play").textContent = replay.playing ? "❚❚ Pause" : "▶ Play";
  });
  $("replay-exit").addEventListener("click", () => {
    replay = null;
    trails.clear();
    markers = [];  // the take's frame is not drawn against the live blobs: live markers come with the next message
    bodies = [];
    $("replay").hidden = true;
    $("live").dataset.mode = "live";
  });
}

// ---- tabs (WAI-ARIA: arrows move between tabs) ---------------------------------------------------------------
function selectTab(id) {
  for (const tab of document.querySelectorAll('[role="tab"]')) {
    const on = tab.id === id;
    tab.setAttribute("aria-selected", String(on));
    tab.tabIndex = on ? 0 : -1;
    $(tab.getAttribute("aria-controls")).hidden = !on;
  }
  if (id === "tab-cameras") { refreshMasks(); thumbTick(); }
  if (id === "tab-calibration") refreshCalibration();
  syncLiveBlobs();
}

function setupTabs() {
  const tabs = [...document.querySelectorAll('[role="tab"]')];
  tabs.forEach((tab, k) => {
    tab.addEventListener("click", () => selectTab(tab.id));
    tab.addEventListener("keydown", (e) => {
      const d = e.key === "ArrowRight" ? 1 : e.key === "ArrowLeft" ? -1 : 0;
      if (!d) return;
      const next = tabs[(k + d + tabs.length) % tabs.length];
      selectTab(next.id);
      next.focus();
    });
  });
}

async function loadRig() {
  try {
    const r = await api("GET", "/rig");
    rig = r.rig;
    view.up = r.up_axis || "z";
  } catch (err) { /* keep the previous rig */ }
}

async function loadCameras() {
  try { cameras = await api("GET", "/cameras"); buildCameraViews(); } catch (err) { /* status retries */ }
}

async function init() {
  $("token").value = localStorage.getItem("mvcap-token") || "";
  $("token").addEventListener("change", () => {
    localStorage.setItem("mvcap-token", $("token").value);
    banner("");
    if (ws) ws.close();
    refreshStatus();
  });
  $("record-form").addEventListener("submit", onRecord);
  $("mask-learn").addEventListener("click", onLearn);
  $("mask-save").addEventListener("click", onSaveMasks);
  $("cal-start").addEventListener("click", () => calAction("/calibration/wand/start"));
  $("cal-stop").addEventListener("click", () => calAction("/calibration/wand/stop"));
  $("cal-solve").addEventListener("click", () => calAction("/calibration/wand/solve",
    { use_initial_poses: true, refine_intrinsics: $("cal-refine").checked }));
  $("cal-apply").addEventListener("click", onApply);
  $("ground-start").addEventListener("click", onGround);
  setupTabs();
  setupOrbit();
  setupDetail();
  setupReplay();
  await loadRig();
  await loadCameras();
  connectLive();
  requestAnimationFrame(draw);
  refreshStatus();
  refreshTakes();
  setInterval(refreshStatus, 1000);
  setInterval(refreshTakes, 3000);
  setInterval(thumbTick, THUMB_PERIOD_MS);
  setInterval(() => { if (!$("screen-cameras").hidden) refreshMasks(); }, 1000);
  setInterval(() => { if (!$("screen-calibration").hidden) refreshCalibration(); }, 500);
}

init();
