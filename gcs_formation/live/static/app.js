// gcs-formation live view: draws the frames the station pushes over /ws (docs/live-view.md).
// No framework and no CDN: the page must work on a field laptop with no internet.
"use strict";

const ALERT_KINDS = new Set(["safety", "vehicle_lost", "refused", "command_rejected"]);
const COLORS = ["#4ea1ff", "#3ecf8e", "#f5a623", "#c678dd", "#ff7eb6", "#56d4dd", "#e5c07b",
  "#98c379", "#61afef", "#d19a66"];
const PLOT_WINDOW_S = 60;
const TRAIL = 400;

const $ = (id) => document.getElementById(id);
const state = {
  scene: null, frame: null, samples: [], trails: {}, events: [], commands: false,
  mode: "live", bounds: null, lastT: null, ws: null, nextId: 1, alerts: {},
};

function fmt(x, nd = 2, unit = "") {
  return (x === null || x === undefined || Number.isNaN(x)) ? "–" : x.toFixed(nd) + unit;
}
function color(i) { return COLORS[i % COLORS.length]; }

// ------------------------------------------------------------------ connection

function connect() {
  const ws = new WebSocket(`${location.protocol === "https:" ? "wss" : "ws"}://${location.host}/ws`);
  state.ws = ws;
  ws.onopen = () => { $("link").textContent = "connected"; $("link").className = "pill on"; };
  ws.onclose = () => {
    $("link").textContent = "offline (retrying)"; $("link").className = "pill off";
    setTimeout(connect, 1000);
  };
  ws.onmessage = (msg) => {
    const m = JSON.parse(msg.data);
    if (m.type === "hello") onHello(m);
    else if (m.type === "frame") onFrame(m);
    else if (m.type === "event") onEvent(m);
    else if (m.type === "ack") onAck(m);
  };
}

function send(obj) {
  if (state.ws && state.ws.readyState === WebSocket.OPEN) {
    obj.id = state.nextId++;
    state.ws.send(JSON.stringify(obj));
  }
}

function onHello(m) {
  state.scene = m.scene;
  state.mode = m.mode;
  state.commands = m.commands;
  state.samples = (m.history && m.history.samples) || [];
  state.events = [];
  state.alerts = {};
  state.trails = {};
  state.bounds = null;
  state.lastT = null;
  $("events").innerHTML = "";
  for (const ev of (m.history && m.history.events) || []) onEvent(ev);
  $("flight").textContent = m.scene.flight;
  $("mode").textContent = m.mode === "replay" ? "replay" : "live";
  $("sep-limit").textContent = `(collision distance ${fmt(m.scene.collision_distance_m)} m)`;
  $("replay").hidden = m.mode !== "replay";
  $("commands").hidden = m.mode === "replay";
  $("commands-off").hidden = m.commands;
  $("commands-on").hidden = !m.commands;
  const sel = $("target-vehicle");
  sel.innerHTML = '<option value="">all vehicles</option>';
  for (const n of m.scene.vehicles) {
    const o = document.createElement("option"); o.value = n; o.textContent = n; sel.appendChild(o);
  }
  // Only the commands this station takes (fly and demo: the mission's own subset).
  const allowed = m.allowed && m.allowed.length ? new Set(m.allowed) : null;
  for (const b of document.querySelectorAll("button[data-cmd]")) {
    b.hidden = allowed !== null && !allowed.has(b.dataset.cmd);
  }
  buildTable(m.scene.vehicles);
  if (m.replay) showReplay(m.replay);
}

function onFrame(f) {
  if (state.lastT !== null && f.t_s !== null && f.t_s < state.lastT - 1e-6) {
    // Time went back (a replay seek): the past drawn so far is not this one's.
    state.samples = []; state.trails = {};
  }
  state.lastT = f.t_s;
  state.frame = f;
  const fo = f.formation;
  state.samples.push({ t_s: f.t_s, leader: fo.leader_pos_enu_m, err: fo.formation_error_max_m,
    sep: fo.min_separation_m, clr: fo.min_clearance_m });
  if (state.samples.length > 6000) state.samples.splice(0, state.samples.length - 6000);
  for (const v of f.vehicles) {
    if (!v.pos_enu_m) continue;
    const tr = state.trails[v.vehicle] || (state.trails[v.vehicle] = []);
    tr.push(v.pos_enu_m);
    if (tr.length > TRAIL) tr.shift();
  }
  if (f.replay) showReplay(f.replay);
  render();
}

function onEvent(ev) {
  state.events.push(ev);
  const li = document.createElement("li");
  li.dataset.kind = ev.kind;
  const alert = ALERT_KINDS.has(ev.kind);
  if (alert) li.className = "alert";
  const t = document.createElement("span");
  t.className = "t"; t.textContent = `t=${fmt(ev.t_s, 1)}s`;
  li.appendChild(t);
  li.appendChild(document.createTextNode(ev.text));
  const list = $("events");
  list.insertBefore(li, list.firstChild);
  while (list.children.length > 300) list.removeChild(list.lastChild);
  if (alert) {
    const a = $("alert");
    a.hidden = false;
    a.textContent = `⚠ ${ev.text}`;
    a.dataset.kind = ev.kind;
    for (const n of String(ev.vehicle || "").split(",")) if (n) state.alerts[n] = ev.kind;
  }
}

function onAck(m) {
  const p = $("command-reply");
  if (m.kind === "command") p.textContent = m.ok ? `ok (${m.state || ""})` : `refused: ${m.error}`;
  else if (!m.ok) p.textContent = m.error;
}

// ------------------------------------------------------------------ table

function buildTable(names) {
  const body = document.querySelector("#vehicles tbody");
  body.innerHTML = "";
  names.forEach((n, i) => {
    const tr = document.createElement("tr");
    tr.dataset.vehicle = n;
    for (let k = 0; k < 10; k++) tr.appendChild(document.createElement("td"));
    const sw = document.createElement("span"); sw.className = "swatch";
    sw.style.background = color(i);
    tr.children[0].appendChild(sw); tr.children[0].appendChild(document.createTextNode(n));
    body.appendChild(tr);
  });
}

function updateTable(f) {
  const body = document.querySelector("#vehicles tbody");
  body.dataset.tUnix = f.t_unix_s;
  body.dataset.tS = f.t_s;
  for (const v of f.vehicles) {
    const tr = body.querySelector(`tr[data-vehicle="${CSS.escape(v.vehicle)}"]`);
    if (!tr) continue;
    const c = tr.children;
    c[1].textContent = v.state || "–";
    c[2].textContent = v.mode || "–";
    c[3].textContent = v.armed === null || v.armed === undefined ? "–" : (v.armed ? "yes" : "no");
    c[4].textContent = fmt(v.link_age_s, 2, " s");
    c[5].textContent = fmt(v.battery_pct, 0, " %");
    c[6].textContent = fmt(v.formation_error_m, 3, " m");
    c[7].textContent = v.nearest_vehicle ? `${v.nearest_vehicle} ${fmt(v.nearest_vehicle_m, 2)} m` : "–";
    c[8].textContent = fmt(v.clearance_m, 2, " m");
    const p = v.pos_enu_m;
    c[9].textContent = p ? `${p[0].toFixed(2)} / ${p[1].toFixed(2)} / ${p[2].toFixed(2)}` : "–";
    if (p) { tr.dataset.e = p[0]; tr.dataset.n = p[1]; tr.dataset.u = p[2]; }
    const bad = state.alerts[v.vehicle] || ["lost", "out", "held"].includes(v.state) ||
      (v.link_age_s !== null && v.link_age_s > 0.5);
    const low = v.battery_pct !== null && v.battery_pct !== undefined && v.battery_pct < 25;
    tr.className = bad ? "alert" : (low ? "warn" : "");
  }
}

// ------------------------------------------------------------------ map

function growBounds(points) {
  let b = state.bounds;
  for (const [x, y, r] of points) {
    if (!Number.isFinite(x) || !Number.isFinite(y)) continue;
    if (!b) b = state.bounds = { x0: x - r, x1: x + r, y0: y - r, y1: y + r };
    b.x0 = Math.min(b.x0, x - r); b.x1 = Math.max(b.x1, x + r);
    b.y0 = Math.min(b.y0, y - r); b.y1 = Math.max(b.y1, y + r);
  }
}

function sceneBounds(f) {
  const s = state.scene, pts = [];
  const infl = s.influence_m || 0;
  for (const o of s.obstacles) pts.push([o.center_enu_m[0], o.center_enu_m[1], (o.radius_m || 0) + infl]);
  const offs = Object.values(s.offsets_m);
  for (const base of [s.leader_start_enu_m, s.target_enu_m, f.formation.target_enu_m]) {
    if (!base) continue;
    pts.push([base[0], base[1], 1]);
    for (const o of offs) pts.push([base[0] + o[0], base[1] + o[1], 1]);
  }
  for (const v of f.vehicles) if (v.pos_enu_m) pts.push([v.pos_enu_m[0], v.pos_enu_m[1], 1]);
  if (s.geofence && s.geofence.kind === "box" && s.geofence.min_m) {
    pts.push([s.geofence.min_m[0], s.geofence.min_m[1], 0]);
    pts.push([s.geofence.max_m[0], s.geofence.max_m[1], 0]);
  }
  growBounds(pts);
}

function drawMap(f) {
  const cv = $("map"), g = cv.getContext("2d");
  const W = cv.width, H = cv.height, pad = 30;
  g.clearRect(0, 0, W, H);
  sceneBounds(f);
  const b = state.bounds;
  const scale = Math.min((W - 2 * pad) / Math.max(b.x1 - b.x0, 1), (H - 2 * pad) / Math.max(b.y1 - b.y0, 1));
  const cx = (b.x0 + b.x1) / 2, cy = (b.y0 + b.y1) / 2;
  const X = (x) => W / 2 + (x - cx) * scale, Y = (y) => H / 2 - (y - cy) * scale;
  // grid: 1 m or 5 m
  const step = scale > 40 ? 1 : (scale > 8 ? 5 : 25);
  g.strokeStyle = "#222c36"; g.lineWidth = 1; g.beginPath();
  for (let x = Math.floor((cx - W / 2 / scale) / step) * step; X(x) < W; x += step) { g.moveTo(X(x), 0); g.lineTo(X(x), H); }
  for (let y = Math.floor((cy - H / 2 / scale) / step) * step; Y(y) > 0; y += step) { g.moveTo(0, Y(y)); g.lineTo(W, Y(y)); }
  g.stroke();
  g.fillStyle = "#8a96a3"; g.font = "11px system-ui";
  g.fillText(`grid ${step} m   ↑ N   → E`, 8, H - 8);
  const s = state.scene;
  // geofence
  if (s.geofence) {
    g.setLineDash([8, 5]); g.strokeStyle = "#f5a623"; g.lineWidth = 1.5; g.beginPath();
    if (s.geofence.kind === "box" && s.geofence.min_m) {
      const a = s.geofence.min_m, c = s.geofence.max_m;
      g.rect(X(a[0]), Y(c[1]), (c[0] - a[0]) * scale, (c[1] - a[1]) * scale);
    } else if (s.geofence.radius_m) g.arc(X(0), Y(0), s.geofence.radius_m * scale, 0, 2 * Math.PI);
    g.stroke(); g.setLineDash([]);
  }
  // obstacles with their influence range
  const obstacles = (f.formation.obstacles && f.formation.obstacles.length) ? f.formation.obstacles : s.obstacles;
  for (const o of obstacles) {
    const [x, y] = o.center_enu_m, r = o.radius_m || 0;
    g.beginPath(); g.arc(X(x), Y(y), (r + (s.influence_m || 0)) * scale, 0, 2 * Math.PI);
    g.fillStyle = "rgba(255, 77, 79, 0.07)"; g.fill();
    g.setLineDash([4, 4]); g.strokeStyle = "rgba(255, 77, 79, 0.6)"; g.stroke(); g.setLineDash([]);
    g.beginPath(); g.arc(X(x), Y(y), Math.max(r * scale, 4), 0, 2 * Math.PI);
    g.fillStyle = "rgba(255, 77, 79, 0.55)"; g.fill();
  }
  // target
  const tgt = f.formation.target_enu_m || s.target_enu_m;
  if (tgt) {
    g.strokeStyle = "#e5c07b"; g.lineWidth = 2; g.beginPath();
    g.moveTo(X(tgt[0]) - 8, Y(tgt[1]) - 8); g.lineTo(X(tgt[0]) + 8, Y(tgt[1]) + 8);
    g.moveTo(X(tgt[0]) + 8, Y(tgt[1]) - 8); g.lineTo(X(tgt[0]) - 8, Y(tgt[1]) + 8); g.stroke();
    g.fillStyle = "#e5c07b"; g.fillText("target", X(tgt[0]) + 10, Y(tgt[1]) - 6);
  }
  // the leader reference's path
  g.strokeStyle = "rgba(229, 192, 123, 0.8)"; g.lineWidth = 1.5; g.setLineDash([2, 3]); g.beginPath();
  let first = true;
  for (const smp of state.samples) {
    if (!smp.leader) continue;
    if (first) { g.moveTo(X(smp.leader[0]), Y(smp.leader[1])); first = false; }
    else g.lineTo(X(smp.leader[0]), Y(smp.leader[1]));
  }
  g.stroke(); g.setLineDash([]);
  // trails, slots, vehicles
  f.vehicles.forEach((v, i) => {
    const tr = state.trails[v.vehicle];
    if (tr && tr.length > 1) {
      g.strokeStyle = color(i); g.globalAlpha = 0.35; g.lineWidth = 1; g.beginPath();
      g.moveTo(X(tr[0][0]), Y(tr[0][1]));
      for (const p of tr) g.lineTo(X(p[0]), Y(p[1]));
      g.stroke(); g.globalAlpha = 1;
    }
    if (v.slot_enu_m) {
      g.strokeStyle = color(i); g.lineWidth = 1.5; g.beginPath();
      g.arc(X(v.slot_enu_m[0]), Y(v.slot_enu_m[1]), 7, 0, 2 * Math.PI); g.stroke();
      if (v.pos_enu_m) {
        g.setLineDash([2, 2]); g.beginPath(); g.moveTo(X(v.slot_enu_m[0]), Y(v.slot_enu_m[1]));
        g.lineTo(X(v.pos_enu_m[0]), Y(v.pos_enu_m[1])); g.stroke(); g.setLineDash([]);
      }
    }
  });
  const ld = f.formation.leader_pos_enu_m;
  if (ld) {
    g.fillStyle = "#e5c07b"; g.beginPath();
    g.moveTo(X(ld[0]), Y(ld[1]) - 7); g.lineTo(X(ld[0]) + 7, Y(ld[1]));
    g.lineTo(X(ld[0]), Y(ld[1]) + 7); g.lineTo(X(ld[0]) - 7, Y(ld[1])); g.fill();
    g.fillText("leader ref", X(ld[0]) + 9, Y(ld[1]) + 14);
  }
  const crowded = drawVehicles(g, f, X, Y, 6, 16);
  if (crowded) drawInset(g, f, W);
}

// Vehicles as dots (a red ring when in trouble), named unless another is within ``room`` px;
// returns whether some could not be named (the inset then shows the formation up close).
function drawVehicles(g, f, X, Y, r, room) {
  const pts = f.vehicles.map((v) => v.pos_enu_m ? [X(v.pos_enu_m[0]), Y(v.pos_enu_m[1])] : null);
  let crowded = false;
  f.vehicles.forEach((v, i) => {
    const p = pts[i];
    if (!p) return;
    const alert = state.alerts[v.vehicle] || ["lost", "out", "held"].includes(v.state);
    if (alert) { g.strokeStyle = "#ff4d4f"; g.lineWidth = 3; g.beginPath(); g.arc(p[0], p[1], r + 5, 0, 2 * Math.PI); g.stroke(); }
    g.fillStyle = color(i); g.beginPath(); g.arc(p[0], p[1], r, 0, 2 * Math.PI); g.fill();
    const near = pts.some((q, j) => j !== i && q && Math.hypot(q[0] - p[0], q[1] - p[1]) < room);
    if (near) { crowded = true; return; }
    g.fillStyle = "#dde3ea"; g.font = "bold 12px system-ui"; g.fillText(v.vehicle, p[0] + r + 3, p[1] - r - 2);
  });
  g.font = "11px system-ui";
  return crowded;
}

// The formation up close (top left of the map): slots, vehicles, the leader reference.
function drawInset(g, f, W) {
  const S = 230, x0 = 10, y0 = 10;
  const pts = [];
  for (const v of f.vehicles) { if (v.pos_enu_m) pts.push(v.pos_enu_m); if (v.slot_enu_m) pts.push(v.slot_enu_m); }
  if (!pts.length) return;
  let a = [Infinity, Infinity], b = [-Infinity, -Infinity];
  for (const p of pts) { a = [Math.min(a[0], p[0]), Math.min(a[1], p[1])]; b = [Math.max(b[0], p[0]), Math.max(b[1], p[1])]; }
  const span = Math.max(b[0] - a[0], b[1] - a[1], 1) + 1.0;
  const sc = (S - 100) / span, cx = (a[0] + b[0]) / 2 + 25 / ((S - 100) / span), cy = (a[1] + b[1]) / 2;
  const X = (x) => x0 + S / 2 + (x - cx) * sc, Y = (y) => y0 + S / 2 - (y - cy) * sc;
  g.save();
  g.fillStyle = "rgba(15, 20, 25, 0.92)"; g.lineWidth = 1;
  g.fillRect(x0, y0, S, S); g.strokeStyle = "#3a4754"; g.strokeRect(x0, y0, S, S);
  g.beginPath(); g.rect(x0, y0, S, S); g.clip();
  const s = state.scene;
  for (const o of s.obstacles) {
    const r = (o.radius_m || 0) + (s.influence_m || 0);
    g.beginPath(); g.arc(X(o.center_enu_m[0]), Y(o.center_enu_m[1]), r * sc, 0, 2 * Math.PI);
    g.fillStyle = "rgba(255, 77, 79, 0.07)"; g.fill();
    g.beginPath(); g.arc(X(o.center_enu_m[0]), Y(o.center_enu_m[1]), Math.max((o.radius_m || 0) * sc, 3), 0, 2 * Math.PI);
    g.fillStyle = "rgba(255, 77, 79, 0.55)"; g.fill();
  }
  f.vehicles.forEach((v, i) => {
    if (!v.slot_enu_m) return;
    g.strokeStyle = color(i); g.lineWidth = 1.5; g.beginPath();
    g.arc(X(v.slot_enu_m[0]), Y(v.slot_enu_m[1]), 8, 0, 2 * Math.PI); g.stroke();
  });
  const ld = f.formation.leader_pos_enu_m;
  if (ld) {
    g.fillStyle = "#e5c07b"; g.beginPath();
    g.moveTo(X(ld[0]), Y(ld[1]) - 5); g.lineTo(X(ld[0]) + 5, Y(ld[1]));
    g.lineTo(X(ld[0]), Y(ld[1]) + 5); g.lineTo(X(ld[0]) - 5, Y(ld[1])); g.fill();
  }
  drawVehicles(g, f, X, Y, 5, 0);
  g.fillStyle = "#8a96a3"; g.font = "10px system-ui";
  g.fillText(`formation, ${span.toFixed(1)} m across`, x0 + 6, y0 + S - 6);
  g.restore();
}

function drawAltitude(f) {
  const cv = $("alt"), g = cv.getContext("2d");
  const W = cv.width, H = cv.height, top = 24, bottom = 64;
  g.clearRect(0, 0, W, H);
  let zmax = 1;
  for (const v of f.vehicles) {
    if (v.pos_enu_m) zmax = Math.max(zmax, v.pos_enu_m[2]);
    if (v.slot_enu_m) zmax = Math.max(zmax, v.slot_enu_m[2]);
  }
  state.zmax = Math.max(state.zmax || 0, Math.ceil(zmax * 1.15));
  const Z = (z) => H - bottom - (z / state.zmax) * (H - top - bottom);
  g.fillStyle = "#8a96a3"; g.font = "11px system-ui"; g.fillText("altitude (m)", 8, 14);
  g.strokeStyle = "#222c36"; g.beginPath();
  const step = state.zmax > 20 ? 5 : 1;
  for (let z = 0; z <= state.zmax; z += step) { g.moveTo(30, Z(z)); g.lineTo(W, Z(z)); g.fillText(String(z), 6, Z(z) + 4); }
  g.stroke();
  const n = f.vehicles.length, span = (W - 40) / Math.max(n, 1);
  f.vehicles.forEach((v, i) => {
    const x = 40 + span * (i + 0.5);
    if (v.slot_enu_m) { g.strokeStyle = color(i); g.lineWidth = 1.5; g.beginPath(); g.arc(x, Z(v.slot_enu_m[2]), 6, 0, 2 * Math.PI); g.stroke(); }
    if (v.pos_enu_m) { g.fillStyle = color(i); g.beginPath(); g.arc(x, Z(v.pos_enu_m[2]), 5, 0, 2 * Math.PI); g.fill(); }
    g.save(); g.translate(x + 4, H - 4); g.rotate(-Math.PI / 2);
    g.fillStyle = "#dde3ea"; g.fillText(v.vehicle, 0, 0); g.restore();
  });
}

function drawPlot(id, key, limit) {
  const cv = $(id), g = cv.getContext("2d");
  const W = cv.width, H = cv.height, left = 36, pad = 6;
  g.clearRect(0, 0, W, H);
  const s = state.samples;
  if (!s.length) return;
  const t1 = s[s.length - 1].t_s, t0 = t1 - PLOT_WINDOW_S;
  let ymax = limit ? limit * 1.5 : 0.1;
  for (const p of s) if (p.t_s >= t0 && p[key] !== null && p[key] !== undefined) ymax = Math.max(ymax, p[key]);
  ymax *= 1.1;
  const X = (t) => left + ((t - t0) / PLOT_WINDOW_S) * (W - left - pad);
  const Y = (y) => H - pad - (Math.max(y, 0) / ymax) * (H - 2 * pad);
  g.fillStyle = "#8a96a3"; g.font = "10px system-ui";
  g.fillText(ymax.toFixed(ymax < 1 ? 2 : 1), 2, pad + 8); g.fillText("0", 2, H - pad);
  if (limit) {
    g.strokeStyle = "#ff4d4f"; g.setLineDash([4, 3]); g.beginPath();
    g.moveTo(left, Y(limit)); g.lineTo(W, Y(limit)); g.stroke(); g.setLineDash([]);
  }
  g.strokeStyle = "#4ea1ff"; g.lineWidth = 1.5; g.beginPath();
  let pen = false;
  for (const p of s) {
    if (p.t_s < t0) continue;
    const y = p[key];
    if (y === null || y === undefined) { pen = false; continue; }
    if (!pen) { g.moveTo(X(p.t_s), Y(y)); pen = true; } else g.lineTo(X(p.t_s), Y(y));
  }
  g.stroke();
  const last = s[s.length - 1][key];
  g.fillStyle = "#dde3ea"; g.font = "11px system-ui";
  g.fillText(fmt(last, 3, " m"), W - 70, 14);
}

function render() {
  const f = state.frame;
  if (!f || !state.scene) return;
  const fo = f.formation;
  $("phase").textContent = fo.phase;
  $("time").textContent = fmt(f.t_s, 1, " s");
  $("summary").textContent = `${fo.in_formation}/${fo.vehicles} in formation · error max ` +
    `${fmt(fo.formation_error_max_m, 3)} m · min separation ${fmt(fo.min_separation_m, 2)} m · ` +
    `clearance ${fmt(fo.min_clearance_m, 2)} m` + (fo.loop_rate_hz ? ` · loop ${fmt(fo.loop_rate_hz, 1)} Hz` : "");
  updateTable(f);
  drawMap(f);
  drawAltitude(f);
  drawPlot("plot-err", "err", null);
  drawPlot("plot-sep", "sep", state.scene.collision_distance_m);
  drawPlot("plot-clr", "clr", null);
}

// ------------------------------------------------------------------ replay and commands

function showReplay(r) {
  $("play").textContent = r.paused ? "play" : "pause";
  $("play").dataset.paused = r.paused ? "1" : "0";
  const seek = $("seek");
  seek.max = r.duration_s;
  if (document.activeElement !== seek) seek.value = r.position_s;
  $("replay-time").textContent = `${fmt(r.position_s, 1)} / ${fmt(r.duration_s, 1)} s`;
  const sp = $("speed");
  if (document.activeElement !== sp && String(r.speed) !== sp.value) sp.value = String(r.speed);
}

$("play").addEventListener("click", () =>
  send({ type: "control", action: $("play").dataset.paused === "1" ? "play" : "pause" }));
$("speed").addEventListener("change", () =>
  send({ type: "control", action: "speed", value: Number($("speed").value) }));
$("seek").addEventListener("change", () =>
  send({ type: "control", action: "seek", value: Number($("seek").value) }));
for (const b of document.querySelectorAll("button[data-cmd]")) {
  b.addEventListener("click", () => {
    if (!state.commands) { $("command-reply").textContent = "refused: this page is read-only"; }
    send({ type: "command", cmd: b.dataset.cmd, vehicle: $("target-vehicle").value || null,
      token: $("token").value });
  });
}

connect();
