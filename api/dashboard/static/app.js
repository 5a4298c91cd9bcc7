// The traffic operator's live picture. No library and no network beyond this api:
// its own Web Mercator canvas map, the bundled Natural Earth basemap, and /v1 only.
"use strict";

const S = {
  key: "", me: null,
  tracks: new Map(),      // id -> track (fields of the frame) + trail
  zones: [],              // deconflict's zones of the last frame
  bands: new Map(),       // drone -> its guidance bands (deconflict, while it is in an alert state)
  bandsShown: 0,
  alerts: [], commands: new Map(), acks: new Map(),
  flights: new Map(), geofences: new Map(), stations: [],
  lastLevel: new Map(),   // drone -> last alert
  view: { x: 0.5, y: 0.3, scale: 4096 },  // mercator centre, pixels per world
  selected: null, frameT: 0, frames: 0, stream: "connecting", dropped: 0,
  replay: null, basemap: null, fitted: false, userMoved: false,
  opts: { labels: true, rings: false, follow: false, units: "metric", muted: false,
          layers: new Set(["trails", "zones", "bands", "flights", "fences", "stations"]) },
  flightLog: [],          // flight state changes seen live: {t, drone, text}
  sort: { key: "alt", dir: -1 },
  protection: new Map(),  // drone -> its last protection alert (protected, unprotected, safe_state)
  labelsShown: 0, alarms: 0, tableAt: 0,
  flags: [],              // kind=flag: unknown drones, refused or suspect registrations (newest first)
  unknown: new Map(),     // track id -> its last unknown_drone flag (ringed on the map)
};
// Flight-level alerts (conformance monitoring): not a drone's tactical state, kept out of lastLevel.
const FLIGHT_LEVELS = new Set(["nonconforming", "conforming", "contingent", "threatened"]);
const UNPROTECTED = new Set(["unprotected", "safe_state"]);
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

// -- units --------------------------------------------------------------------------------
const FT = 0.3048, KT = 1852 / 3600, NM = 1852;
function aviation() { return S.opts.units === "aviation"; }
function fmtAlt(m) { return aviation() ? `${Math.round(m / FT / 10) * 10} ft` : `${Math.round(m)} m`; }
function fmtSpeed(ms) { return aviation() ? `${Math.round(ms / KT)} kt` : `${ms.toFixed(1)} m/s`; }
function fmtDist(m) {
  if (aviation()) return m >= NM / 2 ? `${+(m / NM).toFixed(m < 10 * NM ? 1 : 0)} NM` : `${Math.round(m / FT)} ft`;
  return m >= 1000 ? `${+(m / 1000).toFixed(m < 10000 ? 1 : 0)} km` : `${Math.round(m)} m`;
}
function niceLength(m) {
  // The largest 1, 2 or 5 x 10^k (metres, or nautical miles in aviation units) not above m.
  const unit = aviation() ? NM : 1;
  const x = m / unit, p = 10 ** Math.floor(Math.log10(x));
  const d = x / p >= 5 ? 5 : x / p >= 2 ? 2 : 1;
  return d * p * unit;
}
function speedOf(t) { return Math.hypot(t.ve, t.vn); }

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
  readHash();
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
  renderProtection();
  renderAltLegend();
  pollStations();
  setInterval(pollStations, 10000);
  stream();
}

async function pollStations() {
  try { S.stations = await api("/v1/stations"); dirty(true); } catch (e) { console.warn(e); }
}

// Server-sent events over fetch (EventSource cannot send the Authorization header).
async function stream() {
  const kinds = ["alert", "cmd", "cmd_ack", "drone", "flight", "geofence", "flag", "traffic", "protection"].map(k => `kind=${k}`).join("&");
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
  else if (kind === "protection") onStatus(body);
  else if (kind === "alert") { const was = unprotectedDrones().length; onAlert(body); renderLists(); if (unprotectedDrones().length > was) alarm(); }
  else if (kind === "cmd") { S.commands.set(body.id, body); renderLists(); }
  else if (kind === "cmd_ack") { S.acks.set(body.id, body); renderLists(); }
  else if (kind === "flight") {
    const before = S.flights.get(body.id);
    if (!body.deleted && (!before || before.state !== body.state)) {
      S.flightLog.push({ t: Date.now() / 1000, drone: body.drone || body.drone_id,
                         text: `flight ${body.id} ${before ? before.state + " -> " : ""}${body.state}` });
      if (S.flightLog.length > 1000) S.flightLog.shift();
    }
    body.deleted ? S.flights.delete(body.id) : S.flights.set(body.id, body); dirty(true);
  }
  else if (kind === "geofence") { body.deleted ? S.geofences.delete(body.id) : S.geofences.set(body.id, body); dirty(true); }
  else if (kind === "flag") onFlag(body);
  else if (kind === "dropped") S.dropped += body.count;
}

function onFlag(f) {
  S.flags.unshift(f);
  if (S.flags.length > 200) S.flags.length = 200;
  if (f.what === "unknown_drone" && f.track) { S.unknown.set(f.track, f); alarm(); }
  renderLists(); dirty(true);
}

function onAlert(a) {
  S.alerts.unshift(a);
  if (S.alerts.length > 300) S.alerts.length = 300;
  if (!FLIGHT_LEVELS.has(a.level)) S.lastLevel.set(a.drone, a);
  if (UNPROTECTED.has(a.level) || a.level === "protected") S.protection.set(a.drone, a);
}
// Deconflict's own judgement, every second per region (kind=protection): who is protected now,
// who is not and why, who is on the ground. Where it is fresh it is what the panel and the banner
// say; the alerts speak for a drone it does not list (or while the stream is away).
S.status = new Map();  // drone -> {state: protected | unprotected | on_ground, cause, t}
function onStatus(b) {
  const was = unprotectedDrones().length;
  for (const [d, st] of S.status) if (st.region === b.region) S.status.delete(d);
  for (const d of b.protected) S.status.set(d, { state: "protected", t: b.t, region: b.region });
  for (const d of b.on_ground) S.status.set(d, { state: "on_ground", t: b.t, region: b.region });
  for (const [d, cause] of Object.entries(b.unprotected)) S.status.set(d, { state: "unprotected", cause, t: b.t, region: b.region });
  renderProtection();
  if (unprotectedDrones().length > was) alarm();
}
function judged(drone) {
  const st = S.status.get(drone);
  return st && Date.now() / 1000 - st.t < 3 ? st : null;
}
function unprotectedDrones() {
  const out = [];
  for (const [d, st] of S.status) if (judged(d) && st.state === "unprotected") out.push({ drone: d, reason: st.cause || "deconflict says so" });
  for (const a of S.protection.values()) if (!judged(a.drone) && UNPROTECTED.has(a.level) && flying(a.drone)) out.push(a);
  return out;
}
function flying(drone) {
  for (const f of S.flights.values()) if ((f.drone_id || f.drone) === drone && f.state !== "Ended") return true;
  return !S.flights.size;  // flights not loaded yet: say what the alerts say
}
function renderProtection() {
  const bad = unprotectedDrones();
  const banner = document.getElementById("banner");
  banner.classList.toggle("hidden", !bad.length);
  document.getElementById("banner-text").textContent = bad.length
    ? `UNPROTECTED (${bad.length}): ` + bad.map(a => `${a.drone}: ${a.reason}`).join("; ") : "";
  const drones = new Set([...S.flights.values()].filter(f => f.state !== "Ended").map(f => f.drone_id || f.drone));
  for (const t of S.tracks.values()) if (t.kind === "registered" && t.drone) drones.add(t.drone);
  for (const d of S.status.keys()) if (judged(d)) drones.add(d);
  const lines = [...drones].sort().map(d => {
    const st = judged(d);
    if (st) return st.state === "unprotected" ? `${d}  NOT PROTECTED (deconflict): ${st.cause}`
      : st.state === "on_ground" ? `${d}  on the ground` : `${d}  protected (deconflict, now)`;
    const a = S.protection.get(d);
    if (!a) return `${d}  no protection alert yet`;
    return UNPROTECTED.has(a.level) ? `${d}  NOT PROTECTED since ${hhmmss(a.t)}Z: ${a.reason}` : `${d}  protected since ${hhmmss(a.t)}Z`;
  });
  document.getElementById("protection").textContent = lines.length ? lines.join("\n") : "No drone flying.";
}
let audio = null;
function alarm() {
  S.alarms += 1;
  if (S.opts.muted) return;
  try {  // a short two-tone beep; a browser that allows no sound stays silent, the banner stays
    audio = audio || new AudioContext();
    for (const [f, at] of [[880, 0], [660, 0.18]]) {
      const o = audio.createOscillator(), g = audio.createGain();
      o.frequency.value = f; g.gain.value = 0.15; o.connect(g); g.connect(audio.destination);
      o.start(audio.currentTime + at); o.stop(audio.currentTime + at + 0.15);
    }
  } catch (e) { console.warn(e); }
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
  for (const [d, b] of S.bands) if (b.region === f.region) S.bands.delete(d);
  for (const b of f.bands || []) S.bands.set(b.drone, b);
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
  if (S.opts.follow && S.selected && S.tracks.has(S.selected)) {
    const t = S.tracks.get(S.selected); [S.view.x, S.view.y] = merc(t.lon, t.lat); dirty(true);
  }
  const now = performance.now();
  if (now - S.tableAt > 500) { S.tableAt = now; renderTable(); renderProtection(); }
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
function dirty(view) { needDraw = true; if (view) { needBase = true; if (S.me) writeHash(); } }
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
  const layer = name => S.opts.layers.has(name);
  for (const s of layer("stations") ? S.stations : []) {
    if (s.lat == null || s.lon == null) continue;
    const healthy = !s.quarantined && s.age_s != null && s.age_s < 10;
    const colour = s.quarantined ? "#ff5050" : healthy ? "#4caf50" : "#ffb300";
    if (s.range_m) ring(s.lon, s.lat, s.range_m, colour + "80", [6, 6]);
    const [x, y] = screen(s.lon, s.lat);
    ctx.fillStyle = colour; ctx.fillRect(x - 4, y - 4, 8, 8);
  }
  const [w0, w1] = airWindow();
  let shownAir = 0;
  S.oddShown = 0;
  for (const g of layer("fences") ? S.geofences.values() : []) for (const v of (g.volumes || g.extents || [])) {
    if (!inWindow(v, w0, w1)) continue;
    outline(v, "#ff5050", "rgba(255,80,80,0.12)"); shownAir += 1;
  }
  for (const f of layer("flights") ? S.flights.values() : []) {
    if (f.state === "Ended") continue;
    if (!inWindow(f, w0, w1)) continue;
    shownAir += 1;
    const odd = f.state === "Nonconforming" || f.state === "Contingent";
    if (odd) S.oddShown += 1;
    for (const v of (f.volumes || [])) outline(v, odd ? "rgba(255,170,0,0.8)" : "rgba(120,200,255,0.25)", odd ? "rgba(255,170,0,0.08)" : "rgba(120,200,255,0.04)");
    if (odd && (f.route || []).length) {
      const [x, y] = screen(f.route[0].lon, f.route[0].lat);
      ctx.fillStyle = "#ffaa00"; ctx.font = "bold 11px sans-serif"; ctx.fillText(f.state.toUpperCase(), x + 6, y - 6);
    }
    const route = f.route || [];
    ctx.strokeStyle = "rgba(120,200,255,0.7)"; ctx.setLineDash([4, 4]); ctx.beginPath();
    route.forEach((w, i) => { const [x, y] = screen(w.lon, w.lat); i ? ctx.lineTo(x, y) : ctx.moveTo(x, y); });
    ctx.stroke(); ctx.setLineDash([]);
  }
  S.airShown = shownAir;
  // Unknown drones (drone-class tracks with no flight): a magenta ring while they are heard.
  S.unknownShown = 0;
  for (const [track, f] of S.unknown) {
    if (Date.now() / 1000 - (f.t || 0) > 120) continue;
    const t = S.tracks.get(track);
    const [x, y] = screen(t ? t.lon : f.lon, t ? t.lat : f.lat);
    ctx.strokeStyle = "#ff40ff"; ctx.lineWidth = 2; ctx.beginPath(); ctx.arc(x, y, 14, 0, 2 * Math.PI); ctx.stroke();
    ctx.lineWidth = 1; ctx.fillStyle = "#ff40ff"; ctx.font = "bold 11px sans-serif"; ctx.fillText("UNKNOWN", x + 16, y + 4);
    S.unknownShown += 1;
  }
  drawFenceDraft();
  const list = visibleTracks();
  // Trails and heading vectors, one path per altitude bucket (few canvas calls for thousands).
  const paths = new Map();
  const flush = () => {
    for (const p of paths.values()) {
      const c = altColour(p.alt);
      ctx.globalAlpha = 0.35; ctx.strokeStyle = c; ctx.lineWidth = 1; if (layer("trails")) ctx.stroke(p.trail);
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
  for (const t of layer("zones") ? list : []) {
    if (t.kind !== "registered") continue;
    addRing(rings.ict, t, t.ictd_m);
    addRing(rings.pct, t, t.pctd_m);
    const [x, y] = screen(t.lon, t.lat); rings.box.rect(x - 7, y - 7, 14, 14);
    if (perItem) strokeRings();
  }
  for (const z of layer("zones") ? S.zones : []) {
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
  S.bandsShown = layer("bands") ? drawBands(list) : 0;
  drawConflicts();
  if (S.opts.rings) drawRangeRings();
  S.labelsShown = S.opts.labels ? drawLabels(list) : 0;
  drawScale();
  document.getElementById("status").textContent =
    `tracks ${S.tracks.size}  shown ${list.length}  stream ${S.stream}  frames ${S.frames}` +
    (S.frameT ? `  data ${new Date(S.frameT * 1000).toISOString().slice(11, 19)}Z` : "") + (S.dropped ? `  dropped ${S.dropped}` : "");
  needDraw = false;
  S.drawMs = performance.now() - started;
}
function loop() { if (needDraw) draw(); requestAnimationFrame(loop); }

// Guidance bands (deconflict's, DAIDALUS-style) as a compass ring around each drone in an
// alert: red where the direction loses separation within the resolution horizon, amber
// within the lookahead, green free, cyan the recovery directions when none is free.
const BAND_COLOURS = { near: "rgba(255,60,60,0.95)", far: "rgba(255,190,0,0.9)", none: "rgba(60,220,90,0.9)",
  recovery: "rgba(0,220,255,0.95)" };
function drawBands(list) {
  let shown = 0;
  const byDrone = new Map(list.filter(t => t.drone).map(t => [t.drone, t]));
  for (const [drone, b] of S.bands) {
    const t = byDrone.get(drone);
    if (!t || S.frameT - b.t > 2.5) continue;
    const [x, y] = screen(t.lon, t.lat);
    ctx.lineWidth = 4;
    for (const r of b.horizontal) {
      // Headings are clockwise from north; the canvas's angles clockwise from east.
      const from = (r.lo - 90) * Math.PI / 180, width = (((r.hi - r.lo) % 360) + 360) % 360 || 360;
      ctx.strokeStyle = BAND_COLOURS[r.region] || "#888";
      ctx.beginPath(); ctx.arc(x, y, 24, from, from + width * Math.PI / 180); ctx.stroke();
    }
    ctx.lineWidth = 1;
    shown += 1;
  }
  return shown;
}
function bandText(b) {
  const runs = (list, region, unit) => list.filter(r => r.region === region).map(r => `${r.lo.toFixed(0)}-${r.hi.toFixed(0)}${unit}`).join(", ");
  const dim = (name, list, unit) => {
    const free = runs(list, "none", unit);
    return `${name} ${free ? "free " + free : "none free" + (runs(list, "recovery", unit) ? ", recovery " + runs(list, "recovery", unit) : "")}`;
  };
  return [`bands     (${b.lookahead_s.toFixed(0)} s ahead)`, "  " + dim("heading", b.horizontal, ""),
    "  " + dim("speed", b.speed, " m/s"), "  " + dim("vertical", b.vertical, " m/s")].join("\n");
}

// Labels: name, altitude and speed beside each symbol, decluttered: placed in order of
// importance (the selected, drones in an alert state, registered drones, the rest) and
// skipped where they would overlap one already placed (a 64 px grid of placed boxes).
const LABEL_W = 96, LABEL_H = 26, CELL = 64;
function labelRank(t) {
  if (t.id === S.selected) return 0;
  const a = t.drone ? S.lastLevel.get(t.drone) : null;
  if (a && ACTIVE.has(a.level)) return 1;
  return t.kind === "registered" ? 2 : t.kind === "drone" ? 3 : 4;
}
function drawLabels(list) {
  const placed = new Map();
  const order = list.length > 3000 ? list : list.slice().sort((a, b) => labelRank(a) - labelRank(b));
  ctx.font = "11px sans-serif"; ctx.textBaseline = "top";
  let shown = 0;
  for (const t of order) {
    const [x, y] = screen(t.lon, t.lat);
    const bx = x + 9, by = y - LABEL_H / 2;
    if (bx > canvas.width || by > canvas.height || bx + LABEL_W < 0 || by + LABEL_H < 0) continue;
    const cells = [];
    let clash = false;
    for (let cx = Math.floor(bx / CELL); cx <= Math.floor((bx + LABEL_W) / CELL) && !clash; cx++) {
      for (let cy = Math.floor(by / CELL); cy <= Math.floor((by + LABEL_H) / CELL); cy++) {
        const key = cx * 100003 + cy;
        cells.push(key);
        for (const [ox, oy] of placed.get(key) || []) {
          if (Math.abs(ox - bx) < LABEL_W && Math.abs(oy - by) < LABEL_H) { clash = true; break; }
        }
        if (clash) break;
      }
    }
    if (clash) continue;
    for (const key of cells) { if (!placed.has(key)) placed.set(key, []); placed.get(key).push([bx, by]); }
    ctx.fillStyle = "rgba(13,22,32,0.7)"; ctx.fillRect(bx - 2, by - 1, LABEL_W, LABEL_H);
    ctx.fillStyle = t.id === S.selected ? "#ffffff" : "#dde6ee";
    ctx.fillText(t.callsign || t.drone || t.id, bx, by);
    ctx.fillStyle = "#9fb8cc";
    ctx.fillText(`${fmtAlt(t.alt_m)}  ${fmtSpeed(speedOf(t))}`, bx, by + 12);
    shown += 1;
  }
  ctx.textBaseline = "alphabetic";
  return shown;
}
// The conflict of every drone in an alert state: the other track, the predicted closest
// approach (both points, the line between them, the time to it and the distance: straight
// lines from the twins' velocities, as deconflict's lookahead), the commanded point and the
// way back to the route after it.
function cpaOf(a, b) {
  const k = 111320 * Math.cos(a.lat * Math.PI / 180);
  const dx = (b.lon - a.lon) * k, dy = (b.lat - a.lat) * 110540, dz = b.alt_m - a.alt_m;
  const vx = b.ve - a.ve, vy = b.vn - a.vn, vz = (b.vu || 0) - (a.vu || 0);
  const vv = vx * vx + vy * vy;
  const t = vv > 1e-9 ? Math.max(0, Math.min(600, -(dx * vx + dy * vy) / vv)) : 0;
  const at = (q, s) => [q.lon + q.ve * s / k, q.lat + q.vn * s / 110540];
  return { t, horizontal: Math.hypot(dx + vx * t, dy + vy * t), vertical: Math.abs(dz + vz * t), p: at(a, t), q: at(b, t) };
}
function drawConflicts() {
  S.cpa = [];
  for (const a of S.lastLevel.values()) {
    if (!ACTIVE.has(a.level) || !a.other) continue;
    const own = [...S.tracks.values()].find(t => t.drone === a.drone), other = S.tracks.get(a.other);
    if (!own || !other) continue;
    const c = cpaOf(own, other);
    const [x1, y1] = screen(own.lon, own.lat), [x2, y2] = screen(other.lon, other.lat);
    const [px, py] = screen(c.p[0], c.p[1]), [qx, qy] = screen(c.q[0], c.q[1]);
    ctx.strokeStyle = "#ff5252"; ctx.lineWidth = 1.5; ctx.setLineDash([5, 3]); ctx.beginPath();
    ctx.moveTo(x1, y1); ctx.lineTo(px, py); ctx.moveTo(x2, y2); ctx.lineTo(qx, qy); ctx.stroke(); ctx.setLineDash([]);
    ctx.beginPath(); ctx.moveTo(px, py); ctx.lineTo(qx, qy); ctx.stroke(); ctx.lineWidth = 1;
    ctx.fillStyle = "#ff5252";
    for (const [x, y] of [[px, py], [qx, qy]]) { ctx.beginPath(); ctx.arc(x, y, 3.5, 0, 2 * Math.PI); ctx.fill(); }
    const text = `CPA in ${Math.round(c.t)} s: ${fmtDist(c.horizontal)}, vertical ${fmtAlt(c.vertical)}`;
    ctx.font = "bold 12px sans-serif"; ctx.fillText(text, (px + qx) / 2 + 8, (py + qy) / 2 - 8);
    S.cpa.push({ drone: a.drone, other: a.other, ...c, text });
    // What the drone was told: the newest command's point, and from there the way back.
    const cmd = [...S.commands.values()].filter(m => m.drone === a.drone && m.type === "reposition").pop();
    if (cmd) {
      const [cx, cy] = screen(cmd.lon, cmd.lat);
      ctx.strokeStyle = "#e040fb"; ctx.lineWidth = 2; ctx.beginPath(); ctx.moveTo(x1, y1); ctx.lineTo(cx, cy); ctx.stroke();
      const flight = [...S.flights.values()].find(f => (f.drone_id || f.drone) === a.drone && f.state !== "Ended");
      const route = (flight && flight.route) || [];
      const back = nearestOnRoute(route, cmd.lon, cmd.lat);
      if (back) {
        const [bx, by] = screen(back.lon, back.lat);
        ctx.setLineDash([6, 4]); ctx.beginPath(); ctx.moveTo(cx, cy); ctx.lineTo(bx, by); ctx.stroke(); ctx.setLineDash([]);
      }
      ctx.lineWidth = 1;
      ctx.fillStyle = "#e040fb"; ctx.font = "11px sans-serif"; ctx.fillText(`told: ${cmd.reason || cmd.type}`.slice(0, 60), cx + 8, cy + 4);
    }
  }
}
function zoomToConflict(drone) {
  // The drone, the other track and their closest approach, with room around them (1.5 km at least).
  draw();
  const c = (S.cpa || []).find(x => x.drone === drone);
  const own = [...S.tracks.values()].find(t => t.drone === drone);
  if (!c || !own) return;
  const other = S.tracks.get(c.other);
  const pts = [[own.lon, own.lat], c.p, c.q, ...(other ? [[other.lon, other.lat]] : [])];
  const lats = pts.map(p => p[1]), lons = pts.map(p => p[0]);
  const pad = 0.007;
  fit(Math.min(...lats) - pad, Math.min(...lons) - pad, Math.max(...lats) + pad, Math.max(...lons) + pad);
  S.userMoved = true;
}
// -- airspace in time: flights and geofences whose time meets the chosen window ---------------
function airWindow() {
  const at = parseFloat(document.getElementById("air-at").value) * 60;
  const span = parseFloat(document.getElementById("air-window").value) * 60;
  const now = Date.now() / 1000;
  return [now + at, now + at + span];
}
function seconds(t) {
  if (t == null) return null;
  if (typeof t === "number") return t;
  const v = t.value !== undefined ? t.value : t;
  const ms = Date.parse(v);
  return Number.isNaN(ms) ? null : ms / 1000;
}
function inWindow(x, w0, w1) {
  // A Volume4D (time_start/time_end {value}), a stream extent or a flight (epoch seconds).
  const start = seconds(x.time_start), end = seconds(x.time_end);
  return (end == null || end >= w0) && (start == null || start <= w1);
}

// -- geofence drawing -------------------------------------------------------------------------
function unscreen(x, y) {
  return unmerc((x - canvas.width / 2) / S.view.scale + S.view.x, (y - canvas.height / 2) / S.view.scale + S.view.y);
}
function startFence(kind) {
  S.drawing = { kind, pts: [] };
  document.getElementById("fence-form").classList.remove("hidden");
  document.getElementById("fence-polygon").setAttribute("aria-pressed", String(kind === "polygon"));
  document.getElementById("fence-circle").setAttribute("aria-pressed", String(kind === "circle"));
  document.getElementById("fence-result").textContent = "";
  dirty(false);
}
function stopFence() {
  S.drawing = null;
  document.getElementById("fence-form").classList.add("hidden");
  for (const id of ["fence-polygon", "fence-circle"]) document.getElementById(id).setAttribute("aria-pressed", "false");
  dirty(false);
}
function fenceClick(x, y) {
  const d = S.drawing;
  const [lon, lat] = unscreen(x, y);
  if (d.kind === "circle" && d.pts.length >= 2) d.pts = [];
  d.pts.push([lon, lat]);
  dirty(false);
}
function drawFenceDraft() {
  const d = S.drawing;
  if (!d || !d.pts.length) return;
  ctx.strokeStyle = "#ffd54f"; ctx.fillStyle = "rgba(255,213,79,0.15)"; ctx.setLineDash([6, 3]); ctx.lineWidth = 2;
  ctx.beginPath();
  if (d.kind === "circle" && d.pts.length === 2) {
    const [c, e] = d.pts, [x, y] = screen(c[0], c[1]);
    ctx.arc(x, y, metresToPx(circleRadius(d), c[1]), 0, 2 * Math.PI);
  } else d.pts.forEach((p, i) => { const [x, y] = screen(p[0], p[1]); i ? ctx.lineTo(x, y) : ctx.moveTo(x, y); });
  if (d.kind === "polygon" && d.pts.length >= 3) ctx.closePath();
  ctx.fill(); ctx.stroke(); ctx.setLineDash([]); ctx.lineWidth = 1;
  for (const p of d.pts) { const [x, y] = screen(p[0], p[1]); ctx.fillStyle = "#ffd54f"; ctx.fillRect(x - 3, y - 3, 6, 6); }
}
function circleRadius(d) {
  const [c, e] = d.pts;
  return Math.hypot((e[0] - c[0]) * 111320 * Math.cos(c[1] * Math.PI / 180), (e[1] - c[1]) * 110540);
}
async function publishFence() {
  const d = S.drawing, out = document.getElementById("fence-result");
  const ok = d && (d.kind === "polygon" ? d.pts.length >= 3 : d.pts.length === 2);
  if (!ok) { out.textContent = d && d.kind === "circle" ? "Click the centre, then a point on the edge." : "Click three corners or more."; return; }
  const num = id => parseFloat(document.getElementById(id).value);
  const start = Date.now() + num("fence-start") * 60000, end = start + num("fence-dur") * 60000;
  const volume = d.kind === "polygon"
    ? { outline_polygon: { vertices: d.pts.map(p => ({ lat: p[1], lng: p[0] })) } }
    : { outline_circle: { center: { lat: d.pts[0][1], lng: d.pts[0][0] }, radius: { value: circleRadius(d), units: "M" } } };
  volume.altitude_lower = { value: num("fence-lo"), reference: "W84", units: "M" };
  volume.altitude_upper = { value: num("fence-hi"), reference: "W84", units: "M" };
  const body = { name: document.getElementById("fence-name").value, reason: `drawn on the dashboard by ${S.me.id}`,
    volumes: [{ volume, time_start: { value: new Date(start).toISOString(), format: "RFC3339" },
                time_end: { value: new Date(end).toISOString(), format: "RFC3339" } }] };
  try {
    const r = await api("/v1/geofences", { method: "POST", body: JSON.stringify(body) });
    S.geofences.set(r.geofence.id, r.geofence);
    out.textContent = `Published ${r.geofence.name} (${r.geofence.id}); ${r.affected_flights.length} live flights affected.`;
    stopFence();
  } catch (err) { out.textContent = `Refused: ${err.message}`; }
}

function nearestOnRoute(route, lon, lat) {
  // The point of the route (flat, locally) nearest to (lon, lat): where the way back rejoins it.
  let best = null, bestD = Infinity;
  const k = Math.cos(lat * Math.PI / 180);
  for (let i = 0; i + 1 < route.length; i++) {
    const a = route[i], b = route[i + 1];
    const ax = (a.lon - lon) * k, ay = a.lat - lat, bx = (b.lon - lon) * k, by = b.lat - lat;
    const dx = bx - ax, dy = by - ay, len = dx * dx + dy * dy;
    const u = len > 0 ? Math.max(0, Math.min(1, -(ax * dx + ay * dy) / len)) : 0;
    const x = ax + u * dx, y = ay + u * dy, d = x * x + y * y;
    if (d < bestD) { bestD = d; best = { lon: lon + x / k, lat: lat + y }; }
  }
  return best;
}
function metresPerPx() {
  const [, lat] = unmerc(S.view.x, S.view.y);
  return 2 * Math.PI * R * Math.cos(lat * Math.PI / 180) / S.view.scale;
}
function drawScale() {
  const mpp = metresPerPx(), len = niceLength(mpp * 150), px = len / mpp;
  const x = 12, y = canvas.height - 40;
  ctx.strokeStyle = "#dde6ee"; ctx.fillStyle = "#dde6ee"; ctx.lineWidth = 2; ctx.beginPath();
  ctx.moveTo(x, y - 6); ctx.lineTo(x, y); ctx.lineTo(x + px, y); ctx.lineTo(x + px, y - 6); ctx.stroke(); ctx.lineWidth = 1;
  ctx.font = "11px sans-serif"; ctx.fillText(fmtDist(len), x + 4, y - 8);
  S.scale = { px, label: fmtDist(len) };
}
function drawRangeRings() {
  // Around the selected track, else the map's centre: four rings at a round step.
  const t = S.selected && S.tracks.get(S.selected);
  const [lon, lat] = t ? [t.lon, t.lat] : unmerc(S.view.x, S.view.y);
  const step = niceLength(metresPerPx() * Math.min(canvas.width, canvas.height) / 10);
  ctx.font = "10px sans-serif";
  for (let k = 1; k <= 4; k++) {
    ring(lon, lat, step * k, "rgba(200,220,240,0.45)", [2, 4]);
    const [x, y] = screen(lon, lat);
    ctx.fillStyle = "rgba(200,220,240,0.8)"; ctx.fillText(fmtDist(step * k), x + 3, y - metresToPx(step * k, lat) - 2);
  }
  S.ringStep = step;
}

// -- the track table ------------------------------------------------------------------------
const SORTS = {
  name: t => (t.callsign || t.drone || t.id).toLowerCase(), kind: t => t.kind, alt: t => t.alt_m,
  speed: t => speedOf(t), state: t => (t.drone && S.lastLevel.get(t.drone)?.level) || "",
};
function renderTable() {
  const key = SORTS[S.sort.key], dir = S.sort.dir;
  const rows = visibleTracks().sort((a, b) => { const x = key(a), y = key(b); return x < y ? -dir : x > y ? dir : 0; });
  document.getElementById("track-count").textContent = String(rows.length);
  const shown = rows.slice(0, 200);
  if (S.selected && !shown.some(t => t.id === S.selected)) { const sel = rows.find(t => t.id === S.selected); if (sel) shown.push(sel); }
  document.querySelector("#tracks-table tbody").innerHTML = shown.map(t => {
    const state = (t.drone && S.lastLevel.get(t.drone)?.level) || "";
    return `<tr tabindex="0" data-id="${esc(t.id)}"${t.id === S.selected ? ' class="sel" aria-selected="true"' : ""}>` +
      `<td>${esc(t.callsign || t.drone || t.id)}</td><td>${esc(t.kind)}</td><td>${fmtAlt(t.alt_m)}</td>` +
      `<td>${fmtSpeed(speedOf(t))}</td><td>${state ? `<span class="lvl lvl-${esc(state)}">${esc(state)}</span>` : ""}</td></tr>`;
  }).join("");
  for (const th of document.querySelectorAll("#tracks-table th")) {
    const b = th.querySelector("button");
    th.setAttribute("aria-sort", b.dataset.sort === S.sort.key ? (S.sort.dir > 0 ? "ascending" : "descending") : "none");
  }
}
function renderAltLegend() {
  const stops = [10, 30, 100, 300, 1000, 3000, 10000];
  document.getElementById("alt-legend").innerHTML = stops.map(m =>
    `<span style="background:${altColour(m)}">${fmtAlt(m).replace(" ", "&nbsp;")}</span>`).join("");
}

// -- the address keeps the view, the filters, the selection and the display options ---------
let hashTimer = null;
function writeHash() {
  // At most 300 ms after the first change (a pending write takes every later change with it:
  // re-arming the timer on each change could put the write off for as long as changes come).
  if (hashTimer) return;
  hashTimer = setTimeout(() => {
    hashTimer = null;
    const [lon, lat] = unmerc(S.view.x, S.view.y), f = filters();
    const q = new URLSearchParams({ lat: lat.toFixed(5), lon: lon.toFixed(5), z: Math.round(S.view.scale),
      k: [...f.kinds].join(","), lo: String(f.lo), hi: String(f.hi), q: f.text, u: S.opts.units,
      lb: S.opts.labels ? "1" : "0", rg: S.opts.rings ? "1" : "0", fo: S.opts.follow ? "1" : "0" });
    if (S.selected) q.set("sel", S.selected);
    history.replaceState(null, "", "#" + q.toString());
  }, 300);
}
function readHash() {
  const q = new URLSearchParams(location.hash.slice(1));
  if (q.has("lat") && q.has("lon") && q.has("z")) {
    const [x, y] = merc(parseFloat(q.get("lon")), parseFloat(q.get("lat")));
    S.view = { x, y, scale: Math.max(256, Math.min(2 ** 28, parseFloat(q.get("z")))) };
    S.fitted = true; S.userMoved = true;
  }
  if (q.has("k")) { const k = new Set(q.get("k").split(",")); for (const c of document.querySelectorAll(".kind")) c.checked = k.has(c.value); }
  if (q.has("lo")) document.getElementById("alt-lo").value = q.get("lo");
  if (q.has("hi")) document.getElementById("alt-hi").value = q.get("hi");
  if (q.has("q")) document.getElementById("search").value = q.get("q");
  if (q.has("u")) S.opts.units = q.get("u") === "aviation" ? "aviation" : "metric";
  if (q.has("lb")) S.opts.labels = q.get("lb") === "1";
  if (q.has("rg")) S.opts.rings = q.get("rg") === "1";
  if (q.has("fo")) S.opts.follow = q.get("fo") === "1";
  if (q.has("sel")) S.selected = q.get("sel");
  syncOptions();
}
function syncOptions() {
  document.getElementById("opt-labels").checked = S.opts.labels;
  document.getElementById("opt-rings").checked = S.opts.rings;
  document.getElementById("opt-follow").checked = S.opts.follow;
  document.getElementById("units").value = S.opts.units;
  const mute = document.getElementById("mute");
  mute.setAttribute("aria-pressed", String(S.opts.muted));
  mute.textContent = S.opts.muted ? "Sound the alarm" : "Mute the alarm";
  renderAltLegend();
  if (S.selected) showDetails(S.selected);
  renderTable();
  dirty(true); writeHash();
}

// -- lists and details --------------------------------------------------------------------
function esc(s) { return String(s ?? "").replace(/[&<>"]/g, c => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c])); }
function hhmmss(t) { return new Date(t * 1000).toISOString().slice(11, 19); }
function noteForm(id, text) {
  return `<div class="row"><input class="ack-note" aria-label="note for the acknowledgement" maxlength="500" value="${esc(text)}">` +
    `<button type="button" class="ack-send" data-send="${esc(id)}">send</button></div>`;
}
document.getElementById("alerts").addEventListener("input", e => {
  if (e.target.classList.contains("ack-note") && S.noting) S.noting.text = e.target.value;
});
function renderLists() {
  const fresh = S.flags.filter(f => Date.now() / 1000 - (f.t || 0) < 300);
  document.getElementById("flag-count").textContent = String(fresh.length);
  document.getElementById("flags").innerHTML = fresh.slice(0, 40).map(f =>
    `<li data-track="${esc(f.track || "")}"><span class="lvl lvl-flag">${esc((f.what || "flag").replace("_", " "))}</span> ` +
    `${hhmmss(f.t)} ${esc(f.track || f.transponder || "")}${f.drone ? " (" + esc(f.drone) + ")" : ""}` +
    `<br><small>${esc(f.reason || f.heard_as || "")}${f.region ? " - " + esc(f.region) : ""}</small></li>`).join("");
  const alerts = S.replay ? S.replay.alerts : S.alerts;
  document.getElementById("alerts").innerHTML = alerts.slice(0, 60).map(a =>
    `<li data-drone="${esc(a.drone)}" data-id="${esc(a.id)}"><span class="lvl lvl-${esc(a.level)}">${esc(a.level)}</span> ${hhmmss(a.t)} ${esc(a.drone)}` +
    (a.p_c ? ` P<sub>c</sub> ${a.p_c.toFixed(2)}` : "") + `<br><small>${esc(a.reason)}</small>` +
    (S.replay || a.acknowledged ? "" : `<button class="ack" data-ack="${esc(a.id)}">ack</button>`) +
    (S.noting && S.noting.id === a.id && !a.acknowledged ? noteForm(a.id, S.noting.text) : "") + "</li>").join("");
  const active = [...S.lastLevel.values()].filter(a => ACTIVE.has(a.level));
  document.getElementById("conflicts").innerHTML = active.map(a =>
    `<li data-drone="${esc(a.drone)}"><span class="lvl lvl-${esc(a.level)}">${esc(a.level)}</span> ${esc(a.drone)} with ${esc(a.other)}` +
    (a.p_c ? ` P<sub>c</sub> ${a.p_c.toFixed(2)}` : "") + ` ${a.distance_m ? a.distance_m.toFixed(0) + " m" : ""}</li>`).join("");
  document.getElementById("conflict-count").textContent = String(active.length);
  renderProtection();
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
    `position  ${t.lat.toFixed(5)}, ${t.lon.toFixed(5)}`, `altitude  ${fmtAlt(t.alt_m)}`,
    `speed     ${fmtSpeed(speedOf(t))}  track ${((Math.atan2(t.ve, t.vn) * 180 / Math.PI + 360) % 360).toFixed(0)}`,
    `climb     ${t.vu.toFixed(1)} m/s`, `ICTD/PCTD ${fmtDist(t.ictd_m)} / ${fmtDist(t.pctd_m)}`, `sigma     ${fmtDist(t.sigma_h_m)}${t.coasting ? "  (coasting)" : ""}`,
    `region    ${t.region}`, last ? `state     ${last.level}: ${last.reason}` : null,
    t.drone && S.bands.has(t.drone) && S.frameT - S.bands.get(t.drone).t <= 2.5 ? bandText(S.bands.get(t.drone)) : null].filter(Boolean).join("\n");
  const actions = document.getElementById("drone-actions");
  if (actions.dataset.drone !== (t.drone || "")) {  // a new drone selected: its button, no timeline yet
    actions.dataset.drone = t.drone || "";
    actions.innerHTML = t.drone ? `<button type="button" id="timeline" data-drone="${esc(t.drone)}">Timeline of ${esc(t.drone)}</button>` : "";
    document.getElementById("timeline-list").innerHTML = "";
  }
}
async function timeline(drone) {
  // A drone's alerts, commands and their results, in time order, newest last.
  const [alerts, commands] = await Promise.all([api(`/v1/alerts?drone=${encodeURIComponent(drone)}&limit=200`),
    api(`/v1/commands?drone=${encodeURIComponent(drone)}&limit=200`)]);
  const rows = [...alerts.map(a => [a.t, `alert ${a.level}: ${a.reason}` + (a.acknowledged ? ` (acknowledged${a.acknowledged.note ? ": " + a.acknowledged.note : ""})` : "")]),
    ...commands.map(c => [c.t, `command ${c.type}: ${c.reason || ""}` + ((c.acks || []).length ? ` -> ${c.acks.map(k => k.result).join(", ")}` : "")])]
    .concat(S.flightLog.filter(x => x.drone === drone).map(x => [x.t, x.text]))
    .sort((x, y) => x[0] - y[0]);
  const el = document.getElementById("timeline-list");
  if (el) el.innerHTML = rows.slice(-100).map(([t, text]) => `<li>${hhmmss(t)}Z ${esc(text)}</li>`).join("") || "<li>nothing yet</li>";
}
function select(id) { S.selected = id; if (id) showDetails(id); else document.getElementById("details").textContent = "Click a track."; renderTable(); dirty(false); writeHash(); }

// -- replay of the last minutes from the audit history ------------------------------------
async function replay() {
  const since = Date.now() / 1000 - 300;
  const [alerts, commands] = await Promise.all([api(`/v1/alerts?since=${since}&limit=1000`), api(`/v1/commands?since=${since}&limit=1000`)]);
  const events = [...alerts.map(a => ({ t: a.t, a })), ...commands.map(c => ({ t: c.t, c }))].sort((x, y) => x.t - y.t);
  const slider = document.getElementById("replay-slider");
  S.replay = { events, t0: since, t1: Date.now() / 1000, alerts: [], shown: [] };
  slider.disabled = false; slider.value = "0";
  // Five minutes played in 20 s of wall time, whatever the timers' lateness on a busy machine
  // (stepping by count made it last as long as the late timers added up to).
  // A late timer advances it by the time that passed, and a drag of the slider goes on from there.
  const playS = 20;
  let last = performance.now();
  const step = () => {
    if (!S.replay) return;
    const now = performance.now();
    const v = Math.min(1000, parseFloat(slider.value) + (now - last) / (playS * 1000) * 1000);
    last = now;
    slider.value = String(v);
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
  if (drag && !drag.moved && S.drawing) {
    const rect = canvas.getBoundingClientRect();
    fenceClick(e.clientX - rect.left, e.clientY - rect.top);
  } else if (drag && !drag.moved) {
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
for (const id of ["alt-lo", "alt-hi", "search"]) document.getElementById(id).addEventListener("input", () => { dirty(false); renderTable(); writeHash(); });
for (const c of document.querySelectorAll(".kind")) c.addEventListener("change", () => { dirty(false); renderTable(); writeHash(); });
document.getElementById("opt-labels").addEventListener("change", e => { S.opts.labels = e.target.checked; syncOptions(); });
document.getElementById("opt-rings").addEventListener("change", e => { S.opts.rings = e.target.checked; syncOptions(); });
document.getElementById("opt-follow").addEventListener("change", e => { S.opts.follow = e.target.checked; syncOptions(); });
document.getElementById("units").addEventListener("change", e => { S.opts.units = e.target.value; syncOptions(); });
document.getElementById("mute").addEventListener("click", () => { S.opts.muted = !S.opts.muted; syncOptions(); });
document.getElementById("fence-polygon").addEventListener("click", () => startFence("polygon"));
for (const c of document.querySelectorAll(".layer")) c.addEventListener("change", () => {
  S.opts.layers = new Set([...document.querySelectorAll(".layer")].filter(x => x.checked).map(x => x.value)); dirty(false);
});
document.getElementById("zoom-in").addEventListener("click", () => { S.view.scale = Math.min(2 ** 28, S.view.scale * 1.5); S.userMoved = true; dirty(true); });
document.getElementById("zoom-out").addEventListener("click", () => { S.view.scale = Math.max(256, S.view.scale / 1.5); S.userMoved = true; dirty(true); });
document.getElementById("fence-circle").addEventListener("click", () => startFence("circle"));
document.getElementById("fence-cancel").addEventListener("click", stopFence);
document.getElementById("fence-publish").addEventListener("click", () => publishFence());
for (const id of ["air-at", "air-window"]) document.getElementById(id).addEventListener("input", () => {
  document.getElementById("air-at-text").textContent = document.getElementById("air-at").value;
  dirty(false); setTimeout(() => { document.getElementById("air-count").textContent = `${S.airShown} flights and geofence volumes in the window`; }, 50);
});
document.querySelector("#tracks-table thead").addEventListener("click", e => {
  const key = e.target.dataset && e.target.dataset.sort;
  if (!key) return;
  S.sort = { key, dir: S.sort.key === key ? -S.sort.dir : (key === "name" || key === "kind" ? 1 : -1) };
  renderTable();
});
const tbody = document.querySelector("#tracks-table tbody");
function pickRow(e) {
  const tr = e.target.closest && e.target.closest("tr[data-id]");
  if (!tr) return;
  const id = tr.getAttribute("data-id"), t = S.tracks.get(id);
  select(id);
  if (t && !S.opts.follow) { [S.view.x, S.view.y] = merc(t.lon, t.lat); dirty(true); }
  const again = document.querySelector(`#tracks-table tr[data-id="${CSS.escape(id)}"]`);
  if (again) again.focus();
}
tbody.addEventListener("click", pickRow);
tbody.addEventListener("keydown", e => { if (e.key === "Enter" || e.key === " ") { e.preventDefault(); pickRow(e); } });
// Keyboard shortcuts (not while typing in a field, except Escape).
document.addEventListener("keydown", e => {
  if (!S.me || e.ctrlKey || e.metaKey || e.altKey) return;
  const typing = /^(INPUT|SELECT|TEXTAREA)$/.test(e.target.tagName);
  if (typing && e.key !== "Escape") return;
  const pan = 80 / S.view.scale;
  const act = {
    l: () => { S.opts.labels = !S.opts.labels; syncOptions(); },
    r: () => { S.opts.rings = !S.opts.rings; syncOptions(); },
    u: () => { S.opts.units = aviation() ? "metric" : "aviation"; syncOptions(); },
    f: () => { S.opts.follow = !S.opts.follow; syncOptions(); },
    m: () => { S.opts.muted = !S.opts.muted; syncOptions(); },
    g: () => startFence("polygon"),
    Escape: () => { if (typing) e.target.blur(); else if (S.drawing) stopFence(); else select(null); },
    "+": () => { S.view.scale = Math.min(2 ** 28, S.view.scale * 1.5); S.userMoved = true; dirty(true); },
    "=": () => { S.view.scale = Math.min(2 ** 28, S.view.scale * 1.5); S.userMoved = true; dirty(true); },
    "-": () => { S.view.scale = Math.max(256, S.view.scale / 1.5); S.userMoved = true; dirty(true); },
    ArrowLeft: () => { S.view.x -= pan; S.userMoved = true; dirty(true); },
    ArrowRight: () => { S.view.x += pan; S.userMoved = true; dirty(true); },
    ArrowUp: () => { S.view.y -= pan; S.userMoved = true; dirty(true); },
    ArrowDown: () => { S.view.y += pan; S.userMoved = true; dirty(true); },
    "/": () => document.getElementById("search").focus(),
  }[e.key.length === 1 ? e.key.toLowerCase() === e.key ? e.key : e.key.toLowerCase() : e.key];
  if (act) { e.preventDefault(); act(); }
});
document.querySelector(".side").addEventListener("click", async e => {
  const ack = e.target.getAttribute && e.target.getAttribute("data-ack");
  if (ack) {
    // First a note (what was done about it), then the acknowledgement with it.
    e.stopPropagation();
    S.noting = { id: ack, text: "seen on the dashboard" };
    renderLists();
    const input = document.querySelector("#alerts .ack-note");
    if (input) { input.focus(); input.select(); }
    return;
  }
  const send = e.target.getAttribute && e.target.getAttribute("data-send");
  if (send) {
    e.stopPropagation();
    const ack = send, note = e.target.closest("li").querySelector(".ack-note").value;
    try {
      await api(`/v1/alerts/${ack}/ack`, { method: "POST", body: JSON.stringify({ note }) });
      for (const a of S.alerts) if (a.id === ack) a.acknowledged = { by: S.me.id, t: Date.now() / 1000, note };
      S.noting = null;
      renderLists();
    } catch (err) { console.warn(err); }
    return;
  }
  if (e.target.id === "timeline") { timeline(e.target.dataset.drone).catch(err => console.warn(err)); return; }
  if (e.target.closest && e.target.closest(".ack-note")) return;
  const li = e.target.closest && e.target.closest("li[data-drone]");
  if (li) {
    const drone = li.getAttribute("data-drone");
    const t = [...S.tracks.values()].find(x => x.drone === drone);
    if (t) { select(t.id); S.view.x = merc(t.lon, t.lat)[0]; S.view.y = merc(t.lon, t.lat)[1]; dirty(true); }
    if (t && li.closest("#conflicts")) zoomToConflict(drone);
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
window.dacm = { S, visibleTracks, select, handle, draw, renderTable, renderProtection, zoomToConflict };
