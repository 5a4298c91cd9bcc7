// The traffic operator's live picture. No library and no network beyond this api:
// its own Web Mercator canvas map, the bundled Natural Earth basemap, and /v1 only.
"use strict";

const S = {
  key: "", me: null,
  tracks: new Map(),      // id -> track (fields of the frame) + trail
  zones: [],              // deconflict's zones of the last frame
  alerts: [], commands: new Map(), acks: new Map(),
  flights: new Map(), geofences: new Map(), stations: [],
  lastLevel: new Map(),   // drone -> last alert
  view: { x: 0.5, y: 0.3, scale: 4096 },  // mercator centre, pixels per world
  selected: null, frameT: 0, frames: 0, stream: "connecting", dropped: 0,
  replay: null, basemap: null, fitted: false, userMoved: false,
};
const TRAIL = 12;
const AHEAD_S = 20;
const ACTIVE = new Set(["manoeuvring", "probable", "imminent", "returning", "link_lost", "unprotected", "safe_state", "mission_failed"]);

// -- projection ---------------------------------------------------------------------------
const R = 6378137;
function merc(lon, lat) {
  const s = Math.sin(Math.max(-85, Math.min(85, lat)) * Math.PI / 180);
  return [lon / 360 + 0.5, 0.5 - Math.log((1 + s) / (1 - s)) / (4 * Math.PI)];
}
function unmerc(x, y) {
  const lon = (x - 0.5) * 360;
  const lat = 90 - 360 * Math.atan(Math.exp((y - 0.5) * 2 * Math.PI)) / Math.PI;
  return [lon, lat];
}
const canvas = document.getElementById("map");
const ctx = canvas.getContext("2d");
function screen(lon, lat) {
  const [x, y] = merc(lon, lat);
  return [(x - S.view.x) * S.view.scale + canvas.width / 2, (y - S.view.y) * S.view.scale + canvas.height / 2];
}
function metresToPx(m, lat) {
  return m / (2 * Math.PI * R * Math.cos(lat * Math.PI / 180)) * S.view.scale;
}
function fit(latLo, lonLo, latHi, lonHi) {
  const [x0, y1] = merc(lonLo, latLo), [x1, y0] = merc(lonHi, latHi);
  S.view.x = (x0 + x1) / 2; S.view.y = (y0 + y1) / 2;
  S.view.scale = Math.min(canvas.width / Math.max(x1 - x0, 1e-9), canvas.height / Math.max(y1 - y0, 1e-9)) * 0.9;
  dirty(true);
}

// -- api ----------------------------------------------------------------------------------
async function api(path, options = {}) {
  const r = await fetch(path, { ...options, headers: { Authorization: `Bearer ${S.key}`, "Content-Type": "application/json", ...(options.headers || {}) } });
  if (!r.ok) throw new Error(`${path}: ${r.status} ${await r.text()}`);
  return r.json();
}

async function login(key) {
  S.key = key;
  const me = await api("/v1/me");
  if (me.role !== "traffic" && me.role !== "admin") throw new Error("this key is not a traffic operator's");
  S.me = me;
  sessionStorage.setItem("dacm-key", key);
  document.getElementById("login").classList.add("hidden");
  document.getElementById("app").classList.remove("hidden");
  resize();
  if (me.regions && me.regions.length) fitRegions(me.regions);
  start();
}

function fitRegions(regions) {
  let lo = [90, 180], hi = [-90, -180];
  for (const r of regions) {
    const m = /^([ns])(\d+)(?:p(\d+))?([ew])(\d+)(?:p(\d+))?$/.exec(r);
    if (!m) continue;
    const lat = (m[1] === "s" ? -1 : 1) * parseFloat(`${m[2]}.${m[3] || 0}`);
    const lon = (m[4] === "w" ? -1 : 1) * parseFloat(`${m[5]}.${m[6] || 0}`);
    lo = [Math.min(lo[0], lat), Math.min(lo[1], lon)]; hi = [Math.max(hi[0], lat + 1), Math.max(hi[1], lon + 1)];
  }
  if (lo[0] < hi[0]) { fit(lo[0], lo[1], hi[0], hi[1]); S.fitted = true; }
}

async function start() {
  fetch("/dashboard/basemap.json").then(r => r.json()).then(b => { S.basemap = b.lines; dirty(true); });
  const [flights, fences, alerts, commands] = await Promise.all([
    api("/v1/flights?limit=1000"), api("/v1/geofences"), api("/v1/alerts?limit=200"), api("/v1/commands?limit=200")]);
  for (const f of flights) S.flights.set(f.id, f);
  for (const g of fences) S.geofences.set(g.id, g);
  for (const a of alerts.reverse()) onAlert(a);
  for (const c of commands.reverse()) S.commands.set(c.id, c);
  renderLists();
  pollStations();
  setInterval(pollStations, 10000);
  stream();
}

async function pollStations() {
  try { S.stations = await api("/v1/stations"); dirty(true); } catch (e) { console.warn(e); }
}

// Server-sent events over fetch (EventSource cannot send the Authorization header).
async function stream() {
  const kinds = ["alert", "cmd", "cmd_ack", "drone", "flight", "geofence", "traffic"].map(k => `kind=${k}`).join("&");
  for (;;) {
    try {
      S.stream = "connecting";
      const r = await fetch(`/v1/events?${kinds}`, { headers: { Authorization: `Bearer ${S.key}` } });
      if (!r.ok) throw new Error(`stream: ${r.status}`);
      S.stream = "live";
      const reader = r.body.getReader();
      const decoder = new TextDecoder();
      let buf = "";
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buf += decoder.decode(value, { stream: true });
        let cut;
        while ((cut = buf.indexOf("\n\n")) >= 0) {
          const block = buf.slice(0, cut);
          buf = buf.slice(cut + 2);
          let kind = "message", data = "";
          for (const line of block.split("\n")) {
            if (line.startsWith("event: ")) kind = line.slice(7);
            else if (line.startsWith("data: ")) data += line.slice(6);
          }
          if (data) handle(kind, JSON.parse(data));
        }
      }
    } catch (e) {
      console.warn(e);
    }
    S.stream = "reconnecting";
    await new Promise(res => setTimeout(res, 2000));
  }
}

function handle(kind, body) {
  if (kind === "traffic") onFrame(body);
  else if (kind === "alert") { onAlert(body); renderLists(); }
  else if (kind === "cmd") { S.commands.set(body.id, body); renderLists(); }
  else if (kind === "cmd_ack") { S.acks.set(body.id, body); renderLists(); }
  else if (kind === "flight") { body.deleted ? S.flights.delete(body.id) : S.flights.set(body.id, body); dirty(true); }
  else if (kind === "geofence") { body.deleted ? S.geofences.delete(body.id) : S.geofences.set(body.id, body); dirty(true); }
  else if (kind === "dropped") S.dropped += body.count;
}

function onAlert(a) {
  S.alerts.unshift(a);
  if (S.alerts.length > 300) S.alerts.length = 300;
  S.lastLevel.set(a.drone, a);
}

function onFrame(f) {
  const idx = Object.fromEntries(f.fields.map((k, i) => [k, i]));
  const seen = new Set();
  for (const row of f.tracks) {
    const id = row[idx.id];
    seen.add(id);
    let t = S.tracks.get(id);
    if (!t) { t = { trail: [] }; S.tracks.set(id, t); }
    for (const k of f.fields) t[k] = row[idx[k]];
    t.region = f.region; t.t = f.t;
    t.trail.push([t.lon, t.lat]);
    if (t.trail.length > TRAIL) t.trail.shift();
  }
  for (const [id, t] of S.tracks) if (t.region === f.region && !seen.has(id)) S.tracks.delete(id);
  S.zones = f.zones;
  S.frameT = f.t; S.frames += 1;
  // Until the operator moves the map: the registered drones and what is near them (else all).
  if (!S.fitted && !S.userMoved && S.tracks.size) {
    const mine = [...S.tracks.values()].filter(t => t.kind === "registered");
    const pad = mine.length ? 0.25 : 0.01;
    let lo = [90, 180], hi = [-90, -180];
    for (const t of (mine.length ? mine : S.tracks.values())) { lo = [Math.min(lo[0], t.lat), Math.min(lo[1], t.lon)]; hi = [Math.max(hi[0], t.lat), Math.max(hi[1], t.lon)]; }
    fit(lo[0] - pad, lo[1] - pad, hi[0] + pad, hi[1] + pad);
  }
  if (S.selected) showDetails(S.selected);
  dirty(false);
}

// -- filters ------------------------------------------------------------------------------
function filters() {
  const kinds = new Set([...document.querySelectorAll(".kind")].filter(c => c.checked).map(c => c.value));
  return { kinds, lo: parseFloat(document.getElementById("alt-lo").value), hi: parseFloat(document.getElementById("alt-hi").value),
    text: document.getElementById("search").value.trim().toLowerCase() };
}
function visible(t, f) {
  return f.kinds.has(t.kind) && t.alt_m >= f.lo && t.alt_m <= f.hi &&
    (!f.text || t.id.toLowerCase().includes(f.text) || (t.callsign || "").toLowerCase().includes(f.text) || (t.drone || "").toLowerCase().includes(f.text));
}
function visibleTracks() { const f = filters(); return [...S.tracks.values()].filter(t => visible(t, f)); }

// -- drawing ------------------------------------------------------------------------------
let needBase = true, needDraw = true;
const base = document.createElement("canvas");
function dirty(view) { needDraw = true; if (view) needBase = true; }
function altColour(alt) {
  const u = Math.max(0, Math.min(1, Math.log10(Math.max(alt, 10)) / 4));  // 10 m .. 10 km
  return `hsl(${Math.round(230 - 230 * u)}, 85%, 58%)`;
}
function bucket(alt) { return Math.max(0, Math.min(7, Math.floor(Math.log10(Math.max(alt, 10)) * 2))); }

function drawBase() {
  base.width = canvas.width; base.height = canvas.height;
  const b = base.getContext("2d");
  b.fillStyle = "#0d1620"; b.fillRect(0, 0, base.width, base.height);
  if (S.basemap) {
    b.strokeStyle = "#3d5a73"; b.lineWidth = 1; b.beginPath();
    for (const line of S.basemap) {
      for (let i = 0; i < line.length; i += 2) {
        const [x, y] = screen(line[i], line[i + 1]);
        i ? b.lineTo(x, y) : b.moveTo(x, y);
      }
    }
    b.stroke();
  }
  // Region tiles (1 degree) with their names, when they are big enough to read.
  const [lonW, latN] = unmerc(S.view.x - canvas.width / 2 / S.view.scale, S.view.y - canvas.height / 2 / S.view.scale);
  const [lonE, latS] = unmerc(S.view.x + canvas.width / 2 / S.view.scale, S.view.y + canvas.height / 2 / S.view.scale);
  if (lonE - lonW < 40) {
    b.strokeStyle = "rgba(120,160,200,0.25)"; b.fillStyle = "rgba(150,190,230,0.6)"; b.font = "11px sans-serif";
    b.beginPath();
    for (let lon = Math.floor(lonW); lon <= lonE; lon++) { const [x0, y0] = screen(lon, latS); const [, y1] = screen(lon, latN); b.moveTo(x0, y0); b.lineTo(x0, y1); }
    for (let lat = Math.floor(latS); lat <= latN; lat++) { const [x0, y0] = screen(lonW, lat); const [x1] = screen(lonE, lat); b.moveTo(x0, y0); b.lineTo(x1, y0); }
    b.stroke();
    if (lonE - lonW < 12) for (let lon = Math.floor(lonW); lon <= lonE; lon++) for (let lat = Math.floor(latS); lat <= latN; lat++) {
      const [x, y] = screen(lon, lat + 1);
      b.fillText(tileName(lat, lon), x + 4, y + 13);
    }
  }
  needBase = false;
}
function tileName(lat, lon) {
  return `${lat >= 0 ? "n" : "s"}${String(Math.abs(lat)).padStart(2, "0")}${lon >= 0 ? "e" : "w"}${String(Math.abs(lon)).padStart(3, "0")}`;
}

function ring(lon, lat, m, style, dash) {
  const [x, y] = screen(lon, lat), r = metresToPx(m, lat);
  if (r < 1.5) return;
  ctx.strokeStyle = style; ctx.setLineDash(dash || []); ctx.beginPath(); ctx.arc(x, y, r, 0, 2 * Math.PI); ctx.stroke(); ctx.setLineDash([]);
}
function outline(vol, style, fill) {
  // A REST Volume4D or a stream Extent.
  const v = vol.volume || vol;
  let pts = null, circle = null;
  if (v.outline_polygon) pts = v.outline_polygon.vertices.map(p => [p.lng, p.lat]);
  else if (v.polygon && v.polygon.length) pts = v.polygon.map(p => [p[1], p[0]]);
  if (v.outline_circle) circle = [v.outline_circle.center.lng, v.outline_circle.center.lat, v.outline_circle.radius.value];
  else if (v.center) circle = [v.center[1], v.center[0], v.radius_m];
  ctx.strokeStyle = style; ctx.fillStyle = fill;
  if (pts) { ctx.beginPath(); pts.forEach((p, i) => { const [x, y] = screen(p[0], p[1]); i ? ctx.lineTo(x, y) : ctx.moveTo(x, y); }); ctx.closePath(); ctx.fill(); ctx.stroke(); }
  if (circle) { const [x, y] = screen(circle[0], circle[1]); ctx.beginPath(); ctx.arc(x, y, metresToPx(circle[2], circle[1]), 0, 2 * Math.PI); ctx.fill(); ctx.stroke(); }
}

function draw(perItem = true) {
  // perItem: a canvas path per track, ring and trail. Measured faster in chromium's software
  // rasteriser than one huge Path2D per colour (perItem = false, bench/dashboard.py's baseline).
  const started = performance.now();
  if (needBase) drawBase();
  ctx.drawImage(base, 0, 0);
  // Stations: range and health.
  for (const s of S.stations) {
    if (s.lat == null || s.lon == null) continue;
    const healthy = !s.quarantined && s.age_s != null && s.age_s < 10;
    const colour = s.quarantined ? "#ff5050" : healthy ? "#4caf50" : "#ffb300";
    if (s.range_m) ring(s.lon, s.lat, s.range_m, colour + "80", [6, 6]);
    const [x, y] = screen(s.lon, s.lat);
    ctx.fillStyle = colour; ctx.fillRect(x - 4, y - 4, 8, 8);
  }
  for (const g of S.geofences.values()) for (const v of (g.volumes || g.extents || [])) outline(v, "#ff5050", "rgba(255,80,80,0.12)");
  for (const f of S.flights.values()) {
    if (f.state === "Ended") continue;
    for (const v of (f.volumes || [])) outline(v, "rgba(120,200,255,0.25)", "rgba(120,200,255,0.04)");
    const route = f.route || [];
    ctx.strokeStyle = "rgba(120,200,255,0.7)"; ctx.setLineDash([4, 4]); ctx.beginPath();
    route.forEach((w, i) => { const [x, y] = screen(w.lon, w.lat); i ? ctx.lineTo(x, y) : ctx.moveTo(x, y); });
    ctx.stroke(); ctx.setLineDash([]);
  }
  const list = visibleTracks();
  // Trails and heading vectors, one path per altitude bucket (few canvas calls for thousands).
  const paths = new Map();
  const flush = () => {
    for (const p of paths.values()) {
      const c = altColour(p.alt);
      ctx.globalAlpha = 0.35; ctx.strokeStyle = c; ctx.lineWidth = 1; ctx.stroke(p.trail);
      ctx.globalAlpha = 0.9; ctx.stroke(p.ahead);
      ctx.globalAlpha = 1; ctx.fillStyle = c; ctx.fill(p.body);
    }
    paths.clear();
  };
  for (const t of list) {
    const k = bucket(t.alt_m);
    if (!paths.has(k)) paths.set(k, { trail: new Path2D(), ahead: new Path2D(), body: new Path2D(), alt: t.alt_m });
    const p = paths.get(k);
    t.trail.forEach((q, i) => { const [x, y] = screen(q[0], q[1]); i ? p.trail.lineTo(x, y) : p.trail.moveTo(x, y); });
    const [x, y] = screen(t.lon, t.lat);
    const ahead = [t.lon + t.ve * AHEAD_S / (111320 * Math.cos(t.lat * Math.PI / 180)), t.lat + t.vn * AHEAD_S / 110540];
    const [ax, ay] = screen(ahead[0], ahead[1]);
    p.ahead.moveTo(x, y); p.ahead.lineTo(ax, ay);
    const h = Math.atan2(t.ve, t.vn);
    if (t.kind === "manned") {
      p.body.moveTo(x + 7 * Math.sin(h), y - 7 * Math.cos(h));
      p.body.lineTo(x + 5 * Math.sin(h + 2.5), y - 5 * Math.cos(h + 2.5));
      p.body.lineTo(x + 5 * Math.sin(h - 2.5), y - 5 * Math.cos(h - 2.5));
      p.body.closePath();
    } else if (t.kind === "registered") {
      p.body.moveTo(x, y - 6); p.body.lineTo(x + 6, y); p.body.lineTo(x, y + 6); p.body.lineTo(x - 6, y); p.body.closePath();
    } else {
      p.body.moveTo(x + 3.5, y); p.body.arc(x, y, 3.5, 0, 2 * Math.PI);
    }
    if (perItem) flush();
  }
  flush();
  // Zones: every registered drone's ICTZone and PCTZone, and those of the traffic near them.
  const f = filters();
  const rings = { ict: new Path2D(), pct: new Path2D(), box: new Path2D() };
  const addRing = (path, t, m) => {
    const [x, y] = screen(t.lon, t.lat), r = metresToPx(m, t.lat);
    if (r >= 1.5) { path.moveTo(x + r, y); path.arc(x, y, r, 0, 2 * Math.PI); }
  };
  const strokeRings = () => {
    ctx.strokeStyle = "rgba(255,70,70,0.9)"; ctx.stroke(rings.ict);
    ctx.strokeStyle = "rgba(255,170,0,0.7)"; ctx.setLineDash([3, 3]); ctx.stroke(rings.pct); ctx.setLineDash([]);
    ctx.strokeStyle = "#ffffff"; ctx.stroke(rings.box);
    rings.ict = new Path2D(); rings.pct = new Path2D(); rings.box = new Path2D();
  };
  for (const t of list) {
    if (t.kind !== "registered") continue;
    addRing(rings.ict, t, t.ictd_m);
    addRing(rings.pct, t, t.pctd_m);
    const [x, y] = screen(t.lon, t.lat); rings.box.rect(x - 7, y - 7, 14, 14);
    if (perItem) strokeRings();
  }
  for (const z of S.zones) {
    const t = S.tracks.get(z.track);
    if (!t || !visible(t, f)) continue;
    addRing(rings.ict, t, z.ictd_m);
    addRing(rings.pct, t, z.pctd_m);
    if (perItem) strokeRings();
  }
  strokeRings();
  // Command targets (live, or the replay's).
  const cmds = S.replay ? S.replay.shown : [...S.commands.values()].slice(-30);
  for (const c of cmds) {
    if (c.type !== "reposition" && c.type !== "return_to_start") continue;
    const [x, y] = screen(c.lon, c.lat);
    ctx.strokeStyle = "#e040fb"; ctx.beginPath(); ctx.moveTo(x - 5, y - 5); ctx.lineTo(x + 5, y + 5); ctx.moveTo(x + 5, y - 5); ctx.lineTo(x - 5, y + 5); ctx.stroke();
  }
  if (S.selected && S.tracks.has(S.selected)) {
    const t = S.tracks.get(S.selected); const [x, y] = screen(t.lon, t.lat);
    ctx.strokeStyle = "#ffffff"; ctx.lineWidth = 2; ctx.beginPath(); ctx.arc(x, y, 11, 0, 2 * Math.PI); ctx.stroke(); ctx.lineWidth = 1;
  }
  document.getElementById("status").textContent =
    `tracks ${S.tracks.size}  shown ${list.length}  stream ${S.stream}  frames ${S.frames}` +
    (S.frameT ? `  data ${new Date(S.frameT * 1000).toISOString().slice(11, 19)}Z` : "") + (S.dropped ? `  dropped ${S.dropped}` : "");
  needDraw = false;
  S.drawMs = performance.now() - started;
}
function loop() { if (needDraw) draw(); requestAnimationFrame(loop); }

// -- lists and details --------------------------------------------------------------------
function esc(s) { return String(s ?? "").replace(/[&<>"]/g, c => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c])); }
function hhmmss(t) { return new Date(t * 1000).toISOString().slice(11, 19); }
function renderLists() {
  const alerts = S.replay ? S.replay.alerts : S.alerts;
  document.getElementById("alerts").innerHTML = alerts.slice(0, 60).map(a =>
    `<li data-drone="${esc(a.drone)}" data-id="${esc(a.id)}"><span class="lvl lvl-${esc(a.level)}">${esc(a.level)}</span> ${hhmmss(a.t)} ${esc(a.drone)}` +
    (a.p_c ? ` P<sub>c</sub> ${a.p_c.toFixed(2)}` : "") + `<br><small>${esc(a.reason)}</small>` +
    (S.replay || a.acknowledged ? "" : `<button class="ack" data-ack="${esc(a.id)}">ack</button>`) + "</li>").join("");
  const active = [...S.lastLevel.values()].filter(a => ACTIVE.has(a.level));
  document.getElementById("conflicts").innerHTML = active.map(a =>
    `<li data-drone="${esc(a.drone)}"><span class="lvl lvl-${esc(a.level)}">${esc(a.level)}</span> ${esc(a.drone)} with ${esc(a.other)}` +
    (a.p_c ? ` P<sub>c</sub> ${a.p_c.toFixed(2)}` : "") + ` ${a.distance_m ? a.distance_m.toFixed(0) + " m" : ""}</li>`).join("");
  document.getElementById("conflict-count").textContent = String(active.length);
  const cmds = S.replay ? S.replay.shown.slice().reverse() : [...S.commands.values()].reverse();
  document.getElementById("commands").innerHTML = cmds.slice(0, 40).map(c => {
    const ack = S.acks.get(c.id) || (c.acks && c.acks[c.acks.length - 1]);
    return `<li data-drone="${esc(c.drone)}">${hhmmss(c.t)} ${esc(c.drone)} <b>${esc(c.type)}</b> ${ack ? esc(ack.result) : "sent"}<br><small>${esc(c.reason)}</small></li>`;
  }).join("");
}
function showDetails(id) {
  const t = S.tracks.get(id);
  const el = document.getElementById("details");
  if (!t) { el.textContent = `${id}: no longer tracked`; return; }
  const last = t.drone ? S.lastLevel.get(t.drone) : null;
  el.textContent = [`id        ${t.id}`, `kind      ${t.kind}`, t.drone ? `drone     ${t.drone}` : null, t.callsign ? `callsign  ${t.callsign}` : null,
    `position  ${t.lat.toFixed(5)}, ${t.lon.toFixed(5)}`, `altitude  ${t.alt_m.toFixed(0)} m`,
    `speed     ${Math.hypot(t.ve, t.vn).toFixed(1)} m/s  track ${((Math.atan2(t.ve, t.vn) * 180 / Math.PI + 360) % 360).toFixed(0)}`,
    `climb     ${t.vu.toFixed(1)} m/s`, `ICTD/PCTD ${t.ictd_m} / ${t.pctd_m} m`, `sigma     ${t.sigma_h_m} m${t.coasting ? "  (coasting)" : ""}`,
    `region    ${t.region}`, last ? `state     ${last.level}: ${last.reason}` : null].filter(Boolean).join("\n");
}
function select(id) { S.selected = id; showDetails(id); dirty(false); }

// -- replay of the last minutes from the audit history ------------------------------------
async function replay() {
  const since = Date.now() / 1000 - 300;
  const [alerts, commands] = await Promise.all([api(`/v1/alerts?since=${since}&limit=1000`), api(`/v1/commands?since=${since}&limit=1000`)]);
  const events = [...alerts.map(a => ({ t: a.t, a })), ...commands.map(c => ({ t: c.t, c }))].sort((x, y) => x.t - y.t);
  const slider = document.getElementById("replay-slider");
  S.replay = { events, t0: since, t1: Date.now() / 1000, alerts: [], shown: [] };
  slider.disabled = false; slider.value = "0";
  const step = () => {
    if (!S.replay) return;
    const v = parseFloat(slider.value) + 5;
    slider.value = String(Math.min(1000, v));
    seek(); if (v < 1000) setTimeout(step, 100); else endReplay();
  };
  step();
}
function seek() {
  const r = S.replay, slider = document.getElementById("replay-slider");
  const t = r.t0 + (r.t1 - r.t0) * parseFloat(slider.value) / 1000;
  const upto = r.events.filter(e => e.t <= t);
  r.alerts = upto.filter(e => e.a).map(e => e.a).reverse();
  r.shown = upto.filter(e => e.c).map(e => e.c).slice(-30);
  document.getElementById("replay-time").textContent = `replay ${hhmmss(t)}Z: ${r.alerts.length} alerts, ${r.shown.length} commands`;
  renderLists(); dirty(false);
}
function endReplay() { S.replay = null; document.getElementById("replay-slider").disabled = true; document.getElementById("replay-time").textContent = "live"; renderLists(); }

// -- interaction --------------------------------------------------------------------------
function resize() {
  canvas.width = canvas.clientWidth; canvas.height = canvas.clientHeight; dirty(true);
}
window.addEventListener("resize", resize);
let drag = null;
canvas.addEventListener("mousedown", e => { S.userMoved = true; drag = { x: e.clientX, y: e.clientY, vx: S.view.x, vy: S.view.y, moved: false }; });
window.addEventListener("mousemove", e => {
  if (!drag) return;
  const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
  if (Math.abs(dx) + Math.abs(dy) > 3) drag.moved = true;
  S.view.x = drag.vx - dx / S.view.scale; S.view.y = drag.vy - dy / S.view.scale; dirty(true);
});
window.addEventListener("mouseup", e => {
  if (drag && !drag.moved) {
    const rect = canvas.getBoundingClientRect();
    const mx = e.clientX - rect.left, my = e.clientY - rect.top;
    let best = null, bestD = 12;
    for (const t of visibleTracks()) { const [x, y] = screen(t.lon, t.lat); const d = Math.hypot(x - mx, y - my); if (d < bestD) { best = t.id; bestD = d; } }
    if (best) select(best);
  }
  drag = null;
});
canvas.addEventListener("wheel", e => {
  e.preventDefault();
  S.userMoved = true;
  const rect = canvas.getBoundingClientRect();
  const mx = (e.clientX - rect.left - canvas.width / 2) / S.view.scale + S.view.x;
  const my = (e.clientY - rect.top - canvas.height / 2) / S.view.scale + S.view.y;
  const k = Math.exp(-e.deltaY * 0.0015);
  S.view.scale = Math.max(256, Math.min(2 ** 28, S.view.scale * k));
  S.view.x = mx - (e.clientX - rect.left - canvas.width / 2) / S.view.scale;
  S.view.y = my - (e.clientY - rect.top - canvas.height / 2) / S.view.scale;
  dirty(true);
}, { passive: false });
for (const id of ["alt-lo", "alt-hi", "search"]) document.getElementById(id).addEventListener("input", () => dirty(false));
for (const c of document.querySelectorAll(".kind")) c.addEventListener("change", () => dirty(false));
document.querySelector(".side").addEventListener("click", async e => {
  const ack = e.target.getAttribute && e.target.getAttribute("data-ack");
  if (ack) {
    e.stopPropagation();
    try {
      await api(`/v1/alerts/${ack}/ack`, { method: "POST", body: JSON.stringify({ note: "seen on the dashboard" }) });
      for (const a of S.alerts) if (a.id === ack) a.acknowledged = { by: S.me.id, t: Date.now() / 1000 };
      renderLists();
    } catch (err) { console.warn(err); }
    return;
  }
  const li = e.target.closest && e.target.closest("li[data-drone]");
  if (li) {
    const drone = li.getAttribute("data-drone");
    const t = [...S.tracks.values()].find(x => x.drone === drone);
    if (t) { select(t.id); S.view.x = merc(t.lon, t.lat)[0]; S.view.y = merc(t.lon, t.lat)[1]; dirty(true); }
  }
});
document.getElementById("replay-button").addEventListener("click", () => replay().catch(err => console.warn(err)));
document.getElementById("replay-slider").addEventListener("input", () => S.replay && seek());
document.getElementById("login-form").addEventListener("submit", e => {
  e.preventDefault();
  document.getElementById("login-error").textContent = "";
  login(document.getElementById("key").value.trim()).catch(err => { document.getElementById("login-error").textContent = err.message; });
});
const saved = sessionStorage.getItem("dacm-key");
if (saved) login(saved).catch(() => sessionStorage.removeItem("dacm-key"));
requestAnimationFrame(loop);

// For tests and the curious: the live state, read-only by convention.
window.dacm = { S, visibleTracks, select, handle, draw };
