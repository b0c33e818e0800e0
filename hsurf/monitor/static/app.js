// H-SURF dashboard client: plain JavaScript, no libraries, nothing from the internet.
// The server pushes {type: "update", state, series} over /ws; the page sends commands back.
"use strict";

const $ = (id) => document.getElementById(id);
const store = { state: null, gen: null, tracks: {}, ranges: {}, errors: {}, events: [],
                bounds: null, boundsFor: null, fits: 0, locked: false, ws: null, live: false,
                mine: new Map(), marked: new Set(), refused: new Map() };
const MAX_POINTS = 4000;

function fmt(v, nd) {
  if (v === null || v === undefined || Number.isNaN(v)) return "—";
  return Number(v).toFixed(nd);
}
function fmtDeg(v) {  // a compass angle in whole degrees, 0..359 (359.6 reads 0, not 360)
  if (v === null || v === undefined || Number.isNaN(v)) return "—";
  return String(((Math.round(Number(v)) % 360) + 360) % 360);
}
function signed(v, nd, pos, neg, unit) {  // 3.0 S, never -3.0 N
  return `${fmt(Math.abs(v), nd)}${unit || ""} ${v < 0 ? neg : pos}`;
}
// Fleet time: simulated seconds, or Unix seconds on hardware (shown as UTC clock time).
const UNIX_T = 1e9;
function clock(t) { return new Date(t * 1000).toISOString().slice(11, 19); }
function tLabel(t) { return t > UNIX_T ? clock(t) : `${Math.round(t)} s`; }
function pct(v) { return v === null || v === undefined ? "—" : (100 * v).toFixed(0) + " %"; }
function el(tag, attrs, text) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}

// ------------------------------------------------------------------ connection
function connect() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const ws = new WebSocket(`${proto}//${location.host}/ws`);
  store.ws = ws;
  ws.onopen = () => setLive(true);
  ws.onclose = () => { setLive(false); setTimeout(connect, 1000); };
  ws.onerror = () => ws.close();
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type === "update") update(msg);
    else if (msg.type === "command") store.mine.set(msg.command.request_id, msg.command);
    else if (msg.type === "error") logLocal("error", msg.error);
  };
}
function setLive(live) {
  store.live = live;
  const c = $("conn");
  c.textContent = live ? "live" : "disconnected";
  c.className = "badge " + (live ? "good" : "bad");
  c.dataset.live = live ? "true" : "false";
}
function send(obj) {
  if (store.ws && store.ws.readyState === WebSocket.OPEN) store.ws.send(JSON.stringify(obj));
  else logLocal("error", "not connected: command not sent");
}
function logLocal(level, text) {
  store.events.push([null, level, text]);
  renderEvents();
}

// ------------------------------------------------------------------ state
function append(dst, src) {
  for (const [node, pts] of Object.entries(src || {})) {
    const arr = dst[node] || (dst[node] = []);
    for (const p of pts) arr.push(p);
    if (arr.length > MAX_POINTS) arr.splice(0, arr.length - MAX_POINTS);
  }
}
function update(msg) {
  const s = msg.state;
  if (msg.full || store.gen !== s.generation) {
    store.tracks = {}; store.ranges = {}; store.errors = {};
    if (msg.full) store.events = [];
    store.gen = s.generation;
    store.bounds = null;
  }
  store.state = s;
  append(store.tracks, msg.series.tracks);
  append(store.ranges, msg.series.ranges);
  append(store.errors, msg.series.errors);
  for (const e of msg.series.events || []) store.events.push(e);
  if (store.events.length > 500) store.events.splice(0, store.events.length - 500);
  render();
}

// ------------------------------------------------------------------ rendering
function render() {
  const s = store.state;
  if (!s) return;
  $("fleet").textContent = s.fleet;
  const role = $("role");
  role.textContent = s.can_command ? s.role : `${s.role}: watching only`;
  role.className = "badge " + (s.can_command ? "good" : "");
  role.dataset.role = s.role;
  const unix = s.t !== null && s.t > UNIX_T;
  $("time").textContent = unix ? clock(s.t) : fmt(s.t, 1);
  $("time-unit").textContent = unix ? " UTC" : " s";
  $("cycle").textContent = fmt(s.schedule.cycle_s, 2);
  const f = s.floater;
  $("floater").textContent = (f.alive === false ? "GONE" : f.alive ? "up" : "?")
    + (f.x !== null ? ` (${signed(f.x, 1, "N", "S")}, ${signed(f.y, 1, "E", "W")}${f.source ? ", " + f.source : ""})` : "")
    + (f.lat !== null && f.lat !== undefined ? ` ${signed(f.lat, 5, "N", "S", "°")} ${signed(f.lon, 5, "E", "W", "°")}` : "")
    + (f.errors ? `, ${f.errors} bad inputs` : "");  // malformed data; refusals are not counted
  const mi = s.mission;
  $("mission").textContent = mi ? `${mi.behaviour} on ${mi.shape}, ${mi.state}` : "—";
  const silent = $("silent");
  if (s.silent_s !== null && s.silent_s > 3) {
    silent.textContent = `no data for ${fmt(s.silent_s, 0)} s`;
    silent.classList.remove("hidden");
  } else silent.classList.add("hidden");
  renderAgents(s);
  renderCommands(s);
  markRefusals(s);
  renderEvents();
  drawMap();
  drawPlot($("plot-range"), store.ranges, "m", false);
  drawPlot($("plot-error"), store.errors, "m", true);
}

function esc(t) {
  return String(t).replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c]));
}
function linkCell(a) {
  // The mark in capitals, the reason in small type under it ("STALE" / "range 2.8 cycles old").
  const m = /^([^(]*)\((.*)\)$/.exec(a.link_text);
  return m ? `${esc(m[1].trim())}<small>${esc(m[2])}</small>` : esc(a.link_text);
}
function renderAgents(s) {
  const tbody = document.querySelector("#agents tbody");
  const rows = new Map([...tbody.children].map((r) => [r.dataset.node, r]));
  for (const a of s.agents) {
    let tr = rows.get(a.node);
    if (!tr) {
      tr = el("tr", { "data-node": a.node });
      tbody.appendChild(tr);
    }
    rows.delete(a.node);
    tr.dataset.link = a.link;
    tr.dataset.stale = a.stale ? "true" : "false";
    tr.className = a.stale ? "stale" : "";
    const cells = [
      [`<span class="swatch" style="background:${a.color}"></span>${a.node}`, "txt", true],
      [linkCell(a), "link " + (a.link === "ok" ? "ok" : a.stale ? "bad" : ""), true],
      [fmt(a.range_m, 2)], [fmt(a.range_rate_mps, 3)], [fmt(a.age_s, 1)],
      [pct(a.success_rate)], [fmt(a.update_rate_hz, 3)],
      [a.behaviour || "—", "txt"], [a.state ? (a.failsafe ? `${a.state} (${a.failsafe})` : a.state) : "—", "txt"],
      [fmtDeg(a.heading_deg)], [fmtDeg(a.heading_cmd_deg)], [fmt(a.depth_m, 1)],
      [a.cmd_seq === null ? "—" : String(a.cmd_seq)],
    ];
    while (tr.children.length < cells.length) tr.appendChild(el("td"));
    cells.forEach(([v, cls, html], i) => {
      const td = tr.children[i];
      if (html) td.innerHTML = v; else td.textContent = v;
      td.className = cls || "";
    });
    tr.children[1].dataset.field = "link";
    tr.children[9].dataset.field = "heading";
  }
  for (const r of rows.values()) r.remove();
  const target = $("cmd-target");
  const want = ["0", ...s.agents.map((a) => String(a.id))];
  if ([...target.options].map((o) => o.value).join() !== want.join()) {
    const cur = target.value;
    target.innerHTML = "";
    target.appendChild(el("option", { value: "0" }, "all agents"));
    for (const a of s.agents) target.appendChild(el("option", { value: String(a.id) }, a.node));
    target.value = want.includes(cur) ? cur : "0";
  }
  // The page never offers what its role cannot do: no command panel unless an operator's.
  $("command-panel").hidden = !s.can_command;
}

function renderCommands(s) {
  const box = $("commands");
  box.innerHTML = "";
  for (const c of s.commands) {
    const d = el("div", { class: "cmd", "data-request-id": c.request_id, "data-status": c.status,
                          "data-all": c.all || "" });
    const args = Object.entries(c.args || {}).map(([k, v]) => `${k}=${v}`).join(" ");
    const label = c.status === "unanswered" ? "NO ANSWER" : c.status.toUpperCase();
    d.appendChild(el("span", { class: "status" }, label));
    d.appendChild(el("span", {}, ` ${c.cmd_seq !== null ? "#" + c.cmd_seq + " " : ""}${c.op}`
      + ` ${c.target ? "agent" + c.target : "all"} ${args}`));
    if (c.reason) d.appendChild(el("div", { class: "reason" }, c.reason));
    const chips = el("div", { class: "chips" });
    for (const [node, st] of Object.entries(c.agents || {}))
      chips.appendChild(el("span", { class: "chip", "data-node": node, "data-state": st },
                           `${node}: ${st}`));
    d.appendChild(chips);
    box.appendChild(d);
  }
}

let renderedEvents = -1;
function renderEvents() {
  if (renderedEvents === store.events.length) return;
  renderedEvents = store.events.length;
  const ol = $("events");
  ol.innerHTML = "";
  for (let i = store.events.length - 1; i >= 0 && i >= store.events.length - 200; i--) {
    const [t, level, text] = store.events[i];
    const li = el("li", { class: level });
    li.appendChild(el("span", { class: "t" }, t === null ? "" : t > UNIX_T ? clock(t) : `t=${fmt(t, 1)}`));
    li.appendChild(document.createTextNode(text));
    ol.appendChild(li);
  }
}

// ------------------------------------------------------------------ map
function niceStep(span) {
  const raw = span / 6, p = Math.pow(10, Math.floor(Math.log10(raw)));
  for (const k of [1, 2, 5, 10]) if (k * p >= raw) return k * p;
  return 10 * p;
}
// Compass labels, never negative: 30 m west of the datum is "30 W", not "-30 E".
function compass(v, pos, neg) {
  const r = Math.round(v);
  return r === 0 ? "0" : `${Math.abs(r)} ${r > 0 ? pos : neg}`;
}
function boundaryKey(s) { return (s.boundaries || []).map((b) => `${b.for}:${b.spec}`).join("|"); }
function mapBounds(s) {
  // [minN, maxN, minE, maxE]: grows to hold everything; a new boundary or "fit" starts again;
  // "lock" keeps the view as it is.
  const fx = s.floater.x || 0, fy = s.floater.y || 0;
  const key = boundaryKey(s);
  if (store.locked && store.bounds) return store.bounds;
  if (store.boundsFor !== key) { store.bounds = null; store.boundsFor = key; store.fits += 1; }
  let b = store.bounds || [fx - 20, fx + 20, fy - 20, fy + 20];
  const grow = (x, y) => { b = [Math.min(b[0], x), Math.max(b[1], x), Math.min(b[2], y), Math.max(b[3], y)]; };
  for (const bd of (s.boundaries || [])) for (const [x, y] of bd.points) grow(fx + x, fy + y);
  for (const a of s.agents) {
    if (a.x !== null) grow(a.x, a.y);
    if (a.range_m !== null && $("show-rings").checked) { grow(fx + a.range_m, fy + a.range_m); grow(fx - a.range_m, fy - a.range_m); }
  }
  store.bounds = b;
  return b;
}
function overlaps(a, b) { return a.x < b.x + b.w && b.x < a.x + a.w && a.y < b.y + b.h && b.y < a.y + a.h; }
function drawMap() {
  const s = store.state, cv = $("map");
  const ctx = cv.getContext("2d");
  const W = cv.width, H = cv.height;
  ctx.clearRect(0, 0, W, H);
  const b = mapBounds(s);
  const margin = 30;
  const spanN = (b[1] - b[0]) * 1.1 + 1, spanE = (b[3] - b[2]) * 1.1 + 1;
  const scale = Math.min((W - 2 * margin) / spanE, (H - 2 * margin) / spanN);
  const cN = (b[0] + b[1]) / 2, cE = (b[2] + b[3]) / 2;
  const X = (e) => W / 2 + (e - cE) * scale;      // east to the right
  const Y = (n) => H / 2 - (n - cN) * scale;      // north up
  // Reserved corners: the scale bar (bottom left) and the north arrow (top right).
  const barM = niceStep(Math.max(spanN, spanE) / 1.5), barPx = barM * scale;
  const scaleBox = { x: 4, y: H - 34, w: Math.max(barPx, 40) + 16, h: 30 };
  const northBox = { x: W - 42, y: 2, w: 40, h: 64 };
  store.frames = (store.frames || 0) + 1;
  const layout = { labels: [], scaleBar: scaleBox, north: northBox, ticks: [], fits: store.fits,
                   locked: store.locked, bounds: b.slice(), scale, frame: store.frames };
  const label = (text, x, y) => {
    const w = ctx.measureText(text).width, r = { x, y: y - 10, w, h: 12 };
    if (overlaps(r, scaleBox) || overlaps(r, northBox) || x < 0 || x + w > W) return;
    ctx.fillText(text, x, y);
    layout.labels.push({ text, ...r });
  };
  // grid: east-west labels along the top, north-south along the left edge
  const step = niceStep(Math.max(spanN, spanE));
  ctx.strokeStyle = "#e4e9ee"; ctx.lineWidth = 1; ctx.fillStyle = "#6b7886"; ctx.font = "10px sans-serif";
  for (let e = Math.ceil((cE - W / 2 / scale) / step) * step; X(e) < W; e += step) {
    ctx.beginPath(); ctx.moveTo(X(e), 0); ctx.lineTo(X(e), H); ctx.stroke();
    label(compass(e, "E", "W"), X(e) + 3, 12);
  }
  for (let n = Math.ceil((cN - H / 2 / scale) / step) * step; Y(n) > 0; n += step) {
    ctx.beginPath(); ctx.moveTo(0, Y(n)); ctx.lineTo(W, Y(n)); ctx.stroke();
    if (Y(n) > 18) label(compass(n, "N", "S"), 3, Y(n) - 3);
  }
  const fx = s.floater.x || 0, fy = s.floater.y || 0;
  // boundary
  ctx.setLineDash([6, 4]); ctx.strokeStyle = "#12263a"; ctx.lineWidth = 2;
  for (const bd of (s.boundaries || [])) {
    ctx.beginPath();
    bd.points.forEach(([x, y], i) => (i ? ctx.lineTo(X(fy + y), Y(fx + x)) : ctx.moveTo(X(fy + y), Y(fx + x))));
    ctx.closePath(); ctx.stroke();
  }
  ctx.setLineDash([]);
  // range rings: thin, dotted, in the agent's colour
  if ($("show-rings").checked) {
    ctx.setLineDash([2, 3]);
    for (const a of s.agents) {
      if (a.range_m === null) continue;
      ctx.strokeStyle = a.color; ctx.globalAlpha = a.stale ? 0.3 : 0.8; ctx.lineWidth = 1;
      ctx.beginPath(); ctx.arc(X(fy), Y(fx), a.range_m * scale, 0, 2 * Math.PI); ctx.stroke();
    }
    ctx.setLineDash([]); ctx.globalAlpha = 1;
  }
  // tracks: solid, with a tick and its time every few minutes of fleet time
  if ($("show-tracks").checked) {
    let t0 = Infinity, t1 = -Infinity;
    for (const tr of Object.values(store.tracks)) if (tr.length) { t0 = Math.min(t0, tr[0][0]); t1 = Math.max(t1, tr[tr.length - 1][0]); }
    const tickS = Number.isFinite(t0) ? niceStep(Math.max(t1 - t0, 30)) : 60;
    const tickLabels = [];
    for (const a of s.agents) {
      const tr = store.tracks[a.node];
      if (!tr || tr.length < 2) continue;
      ctx.strokeStyle = a.color; ctx.globalAlpha = 0.75; ctx.lineWidth = 1.8;
      ctx.beginPath();
      tr.forEach(([, x, y], i) => (i ? ctx.lineTo(X(y), Y(x)) : ctx.moveTo(X(y), Y(x))));
      ctx.stroke();
      ctx.globalAlpha = 1; ctx.fillStyle = a.color; ctx.font = "9px sans-serif";
      let next = Math.ceil(tr[0][0] / tickS) * tickS;
      for (const [t, x, y] of tr) {
        if (t < next) continue;
        next = Math.floor(t / tickS) * tickS + tickS;
        const px = X(y), py = Y(x);
        ctx.beginPath(); ctx.arc(px, py, 2.6, 0, 2 * Math.PI); ctx.fill();
        const text = tLabel(t);
        const r = { x: px + 4, y: py - 12, w: ctx.measureText(text).width, h: 10 };
        if (!tickLabels.some((q) => overlaps(q, r))) {  // a crowded mark keeps its dot only
          ctx.fillStyle = "#34404c"; ctx.fillText(text, px + 4, py - 3); ctx.fillStyle = a.color;
          tickLabels.push(r);
        }
        layout.ticks.push({ node: a.node, t, text });
      }
    }
    ctx.globalAlpha = 1;
  }
  // Floater
  ctx.fillStyle = "#f2b705"; ctx.strokeStyle = "#12263a"; ctx.lineWidth = 1.5;
  ctx.beginPath(); ctx.moveTo(X(fy), Y(fx) - 9); ctx.lineTo(X(fy) + 9, Y(fx));
  ctx.lineTo(X(fy), Y(fx) + 9); ctx.lineTo(X(fy) - 9, Y(fx)); ctx.closePath(); ctx.fill(); ctx.stroke();
  ctx.fillStyle = "#12263a"; ctx.font = "bold 11px sans-serif"; ctx.fillText("Floater", X(fy) + 11, Y(fx) + 4);
  // agents: true position (simulation) or, without truth, the estimate on the range ring
  for (const a of s.agents) {
    let x = a.x, y = a.y, hdg = a.true_heading_deg, estimated = false;
    if (x === null && a.range_m !== null && a.theta_deg !== null) {
      const th = a.theta_deg * Math.PI / 180;
      x = fx + a.range_m * Math.cos(th); y = fy + a.range_m * Math.sin(th);
      hdg = a.heading_deg; estimated = true;
    }
    if (x === null) continue;
    const px = X(y), py = Y(x), h = (hdg || 0) * Math.PI / 180;
    ctx.save(); ctx.translate(px, py); ctx.rotate(h);
    ctx.beginPath(); ctx.moveTo(0, -10); ctx.lineTo(6, 7); ctx.lineTo(0, 3); ctx.lineTo(-6, 7); ctx.closePath();
    ctx.fillStyle = a.stale ? "#9aa4ae" : a.color; ctx.strokeStyle = "#111"; ctx.lineWidth = 1;
    if (estimated) { ctx.setLineDash([2, 2]); ctx.stroke(); } else { ctx.fill(); ctx.stroke(); }
    ctx.restore();
    ctx.fillStyle = a.stale ? "#b3261e" : "#111"; ctx.font = "11px sans-serif";
    ctx.fillText(a.node + (a.stale ? " " + a.link.toUpperCase() : "") + (estimated ? " (est.)" : ""), px + 9, py - 8);
  }
  // north arrow (top right) and scale bar (bottom left), each on its own white card
  ctx.fillStyle = "rgba(255,255,255,0.92)";
  ctx.fillRect(northBox.x, northBox.y, northBox.w, northBox.h);
  ctx.fillRect(scaleBox.x, scaleBox.y, scaleBox.w, scaleBox.h);
  ctx.fillStyle = "#12263a"; ctx.strokeStyle = "#12263a"; ctx.lineWidth = 2;
  ctx.beginPath(); ctx.moveTo(W - 22, 44); ctx.lineTo(W - 22, 14); ctx.stroke();
  ctx.beginPath(); ctx.moveTo(W - 22, 8); ctx.lineTo(W - 28, 20); ctx.lineTo(W - 16, 20); ctx.closePath(); ctx.fill();
  ctx.font = "bold 13px sans-serif"; ctx.fillText("N", W - 27, 60);
  ctx.fillRect(scaleBox.x + 8, H - 12, barPx, 4);
  ctx.fillRect(scaleBox.x + 8, H - 16, 1.5, 8); ctx.fillRect(scaleBox.x + 8 + barPx - 1.5, H - 16, 1.5, 8);
  ctx.font = "11px sans-serif"; ctx.fillText(`${barM} m`, scaleBox.x + 8, H - 18);
  window.hsurfMap = layout;  // what was drawn where (the browser tests read it)
  cv.dataset.fits = String(store.fits);
  renderLegend(s);
}
function renderLegend(s) {
  const box = $("legend");
  const key = s.agents.map((a) => a.node + a.color).join() + ($("show-rings").checked ? "r" : "") + ($("show-tracks").checked ? "t" : "");
  if (box.dataset.key === key) return;
  box.dataset.key = key;
  box.innerHTML = "";
  const item = (cls, text, color) => {
    const d = el("span", { class: "lg " + cls });
    const mark = el("span", { class: "mark" });
    if (color) mark.style.setProperty("--c", color);
    d.appendChild(mark); d.appendChild(document.createTextNode(text));
    box.appendChild(d);
  };
  item("boundary", "boundary (commanded)");
  if ($("show-rings").checked) item("ring", "range ring: the range the Floater measured", "#556");
  if ($("show-tracks").checked) item("track", "true track, dots mark the time (simulation)", "#556");
  item("floater", "Floater");
  for (const a of s.agents) item("agent", a.node, a.color);
}

// ------------------------------------------------------------------ plots
function drawPlot(cv, data, unit, zeroLine) {
  const ctx = cv.getContext("2d"), W = cv.width, H = cv.height;
  ctx.clearRect(0, 0, W, H);
  const s = store.state;
  const colors = Object.fromEntries(s.agents.map((a) => [a.node, a.color]));
  let t0 = Infinity, t1 = -Infinity, v0 = Infinity, v1 = -Infinity;
  for (const pts of Object.values(data)) for (const [t, v] of pts) {
    t0 = Math.min(t0, t); t1 = Math.max(t1, t); v0 = Math.min(v0, v); v1 = Math.max(v1, v);
  }
  ctx.fillStyle = "#667"; ctx.font = "11px sans-serif";
  if (!Number.isFinite(t0) || t1 <= t0) { ctx.fillText("no data yet", W / 2 - 30, H / 2); return; }
  if (zeroLine) { v0 = Math.min(v0, 0); v1 = Math.max(v1, 0); }
  if (v1 - v0 < 1e-6) { v0 -= 1; v1 += 1; }
  const L = 46, R = 10, T = 8, B = 22;
  const X = (t) => L + (t - t0) / (t1 - t0) * (W - L - R);
  const Y = (v) => T + (v1 - v) / (v1 - v0) * (H - T - B);
  ctx.strokeStyle = "#e4e9ee"; ctx.lineWidth = 1;
  const vs = niceStep((v1 - v0) * 1.2);
  for (let v = Math.ceil(v0 / vs) * vs; v <= v1; v += vs) {
    ctx.beginPath(); ctx.moveTo(L, Y(v)); ctx.lineTo(W - R, Y(v)); ctx.stroke();
    ctx.fillText(`${+v.toFixed(2)} ${unit}`, 2, Y(v) + 4);
  }
  const ts = niceStep((t1 - t0) * 1.2);
  const tnd = ts < 1 ? 1 : 0;
  for (let t = Math.ceil(t0 / ts) * ts; t <= t1; t += ts) ctx.fillText(t > UNIX_T ? clock(t) : `${t.toFixed(tnd)} s`, X(t) - (t > UNIX_T ? 22 : 10), H - 6);
  if (zeroLine) { ctx.strokeStyle = "#12263a"; ctx.beginPath(); ctx.moveTo(L, Y(0)); ctx.lineTo(W - R, Y(0)); ctx.stroke(); }
  for (const [node, pts] of Object.entries(data)) {
    if (pts.length < 1) continue;
    ctx.strokeStyle = colors[node] || "#333"; ctx.lineWidth = 1.3;
    ctx.beginPath();
    pts.forEach(([t, v], i) => (i ? ctx.lineTo(X(t), Y(v)) : ctx.moveTo(X(t), Y(v))));
    ctx.stroke();
    if (pts.length < 60) {  // few points: mark each one
      ctx.fillStyle = colors[node] || "#333";
      for (const [t, v] of pts) ctx.fillRect(X(t) - 1.5, Y(v) - 1.5, 3, 3);
    }
  }
}

// ------------------------------------------------------------------ commands
// Which form field holds each argument the Floater may refuse.
const FIELD = { k_deg_per_m: "cmd-k", k_rate_deg_s: "cmd-krate", dpsi_deg: "cmd-dpsi",
                a_m: "cmd-a", b_m: "cmd-b", shape: "cmd-shape", behaviour: "cmd-behaviour",
                direction: "cmd-direction", target: "cmd-target" };
function num(id) { const v = $(id).value; return v === "" ? null : Number(v); }
function refusedInputs(args, target) {
  // Fields of this command still holding a value the Floater refused (not resent as they are).
  const out = [];
  for (const [k, id] of Object.entries(FIELD)) {
    const r = store.refused.get(id);
    if (!r) continue;
    const v = k === "target" ? String(target) : (args[k] === undefined ? null : String(args[k]));
    if (v !== null && v === r.value) out.push([id, r.reason]);
  }
  return out;
}
function command(op, args, target) {
  args = args || {};
  target = target === undefined ? Number($("cmd-target").value) : target;
  const stuck = refusedInputs(args, target);
  if (stuck.length) {
    for (const [id] of stuck) { $(id).classList.remove("flash"); void $(id).offsetWidth; $(id).classList.add("flash"); }
    $("form-note").textContent = `not sent: change the highlighted value first (${stuck[0][1]})`;
    return;
  }
  $("form-note").textContent = "";
  send({ type: "command", op, target, args });
}
function markRefusals(s) {
  // The operator's own refused commands: highlight the refused value in the form.
  for (const c of s.commands) {
    if (c.status !== "refused" || !store.mine.has(c.request_id) || store.marked.has(c.request_id)) continue;
    store.marked.add(c.request_id);
    const id = FIELD[c.refused_field];
    if (!id) continue;
    const sent = store.mine.get(c.request_id);
    const value = c.refused_field === "target" ? String(sent.target) : String(sent.args[c.refused_field]);
    if ($(id).value !== value) continue;  // already changed since
    store.refused.set(id, { value, reason: c.reason });
    $(id).classList.add("refused");
    $(id).title = `refused by the Floater: ${c.reason}`;
    $("form-note").textContent = `refused: ${c.reason}`;
  }
}
function clearRefusal(id) {
  if (!store.refused.has(id)) return;
  store.refused.delete(id);
  $(id).classList.remove("refused", "flash");
  $(id).title = "";
  if (!store.refused.size) $("form-note").textContent = "";
}
function wire() {
  $("btn-start").onclick = () => command("start");
  $("btn-stop").onclick = () => command("stop");
  $("btn-abort").onclick = () => command("abort", {}, 0);
  $("btn-behaviour").onclick = () => {
    const behaviour = $("cmd-behaviour").value;
    const args = { behaviour, direction: Number($("cmd-direction").value), k_deg_per_m: num("cmd-k") };
    if (behaviour === "rvb-milling") args.k_rate_deg_s = num("cmd-krate");
    if (behaviour === "rvb-fencing") args.dpsi_deg = num("cmd-dpsi");
    command("set_behaviour", args);
  };
  $("btn-shape").onclick = () => {
    const shape = $("cmd-shape").value, args = { shape, a_m: num("cmd-a") };
    if (shape === "star" || shape === "ellipse") args.b_m = num("cmd-b");
    command("set_shape", args);
  };
  for (const id of Object.values(FIELD)) {
    $(id).addEventListener("input", () => clearRefusal(id));
    $(id).addEventListener("change", () => clearRefusal(id));
  }
  $("fit").onclick = () => { store.bounds = null; store.locked = false; syncLock(); render(); };
  $("lock").onclick = () => { store.locked = !store.locked; syncLock(); render(); };
  $("show-tracks").onchange = render;
  $("show-rings").onchange = () => { store.bounds = null; render(); };
}
function syncLock() {
  const b = $("lock");
  b.textContent = store.locked ? "unlock view" : "lock view";
  b.classList.toggle("on", store.locked);
  b.setAttribute("aria-pressed", store.locked ? "true" : "false");
}

wire();
connect();
