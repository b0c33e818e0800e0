// H-SURF dashboard client: plain JavaScript, no libraries, nothing from the internet.
// The server pushes {type: "update", state, series} over /ws; the page sends commands back.
"use strict";

const $ = (id) => document.getElementById(id);
const store = { state: null, gen: null, tracks: {}, ranges: {}, errors: {}, events: [],
                bounds: null, ws: null, live: false };
const MAX_POINTS = 4000;

function fmt(v, nd) {
  if (v === null || v === undefined || Number.isNaN(v)) return "—";
  return Number(v).toFixed(nd);
}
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
  role.textContent = s.role;
  role.className = "badge " + (s.role === "operator" ? "good" : "");
  $("time").textContent = fmt(s.t, 1);
  $("cycle").textContent = fmt(s.schedule.cycle_s, 2);
  const f = s.floater;
  $("floater").textContent = (f.alive === false ? "GONE" : f.alive ? "up" : "?")
    + (f.x !== null ? ` (${fmt(f.x, 1)} N, ${fmt(f.y, 1)} E${f.source ? ", " + f.source : ""})` : "")
    + (f.lat !== null && f.lat !== undefined ? ` ${fmt(f.lat, 5)}° N ${fmt(f.lon, 5)}° E` : "")
    + (f.errors ? `, ${f.errors} bad inputs` : "");
  const mi = s.mission;
  $("mission").textContent = mi ? `${mi.behaviour} on ${mi.shape}, ${mi.state}` : "—";
  const silent = $("silent");
  if (s.silent_s !== null && s.silent_s > 3) {
    silent.textContent = `no data for ${fmt(s.silent_s, 0)} s`;
    silent.classList.remove("hidden");
  } else silent.classList.add("hidden");
  renderAgents(s);
  renderCommands(s);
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
      [fmt(a.heading_deg, 0)], [fmt(a.heading_cmd_deg, 0)], [fmt(a.depth_m, 1)],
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
  const viewer = s.role !== "operator";
  for (const b of document.querySelectorAll("#command-panel button")) b.disabled = viewer;
  $("cmd-note").textContent = viewer ? "viewer: watching only" : "";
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
    li.appendChild(el("span", { class: "t" }, t === null ? "" : `t=${fmt(t, 1)}`));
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
function mapBounds(s) {
  // [minN, maxN, minE, maxE]: grows to hold everything; "fit" starts again.
  const fx = s.floater.x || 0, fy = s.floater.y || 0;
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
  // grid
  const step = niceStep(Math.max(spanN, spanE));
  ctx.strokeStyle = "#e4e9ee"; ctx.lineWidth = 1; ctx.fillStyle = "#8a97a6"; ctx.font = "10px sans-serif";
  for (let e = Math.ceil((cE - W / 2 / scale) / step) * step; X(e) < W; e += step) {
    ctx.beginPath(); ctx.moveTo(X(e), 0); ctx.lineTo(X(e), H); ctx.stroke();
    ctx.fillText(`${e.toFixed(0)} E`, X(e) + 2, H - 4);
  }
  for (let n = Math.ceil((cN - H / 2 / scale) / step) * step; Y(n) > 0; n += step) {
    ctx.beginPath(); ctx.moveTo(0, Y(n)); ctx.lineTo(W, Y(n)); ctx.stroke();
    ctx.fillText(`${n.toFixed(0)} N`, 2, Y(n) - 2);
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
  // range rings
  if ($("show-rings").checked) {
    for (const a of s.agents) {
      if (a.range_m === null) continue;
      ctx.strokeStyle = a.color; ctx.globalAlpha = a.stale ? 0.25 : 0.55; ctx.lineWidth = 1.2;
      ctx.beginPath(); ctx.arc(X(fy), Y(fx), a.range_m * scale, 0, 2 * Math.PI); ctx.stroke();
    }
    ctx.globalAlpha = 1;
  }
  // tracks
  if ($("show-tracks").checked) {
    for (const a of s.agents) {
      const tr = store.tracks[a.node];
      if (!tr || tr.length < 2) continue;
      ctx.strokeStyle = a.color; ctx.globalAlpha = 0.7; ctx.lineWidth = 1.5;
      ctx.beginPath();
      tr.forEach(([, x, y], i) => (i ? ctx.lineTo(X(y), Y(x)) : ctx.moveTo(X(y), Y(x))));
      ctx.stroke();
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
  // north arrow and scale bar
  ctx.fillStyle = "#12263a"; ctx.strokeStyle = "#12263a"; ctx.lineWidth = 2;
  ctx.beginPath(); ctx.moveTo(W - 24, 44); ctx.lineTo(W - 24, 14); ctx.stroke();
  ctx.beginPath(); ctx.moveTo(W - 24, 8); ctx.lineTo(W - 30, 20); ctx.lineTo(W - 18, 20); ctx.closePath(); ctx.fill();
  ctx.font = "bold 13px sans-serif"; ctx.fillText("N", W - 29, 60);
  const barM = niceStep(Math.max(spanN, spanE) / 1.5), barPx = barM * scale;
  ctx.fillRect(12, H - 22, barPx, 4);
  ctx.font = "11px sans-serif"; ctx.fillText(`${barM} m`, 12, H - 26);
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
  for (let t = Math.ceil(t0 / ts) * ts; t <= t1; t += ts) ctx.fillText(`${t.toFixed(tnd)} s`, X(t) - 10, H - 6);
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
function num(id) { const v = $(id).value; return v === "" ? null : Number(v); }
function command(op, args) {
  send({ type: "command", op, target: Number($("cmd-target").value), args: args || {} });
}
function wire() {
  $("btn-start").onclick = () => command("start");
  $("btn-stop").onclick = () => command("stop");
  $("btn-abort").onclick = () => send({ type: "command", op: "abort", target: 0, args: {} });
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
  $("fit").onclick = () => { store.bounds = null; render(); };
  $("show-tracks").onchange = render;
  $("show-rings").onchange = () => { store.bounds = null; render(); };
}

wire();
connect();
