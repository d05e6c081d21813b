// ivm live view: server-sent events in, DOM and <canvas> out. No dependencies.
"use strict";

const TIMELINE = 300;  // points drawn per camera
const LOG_ABOVE = 10;  // as ivm/plots.py
const cams = new Map();  // name -> {el, points, img state}
let info = {};

function $(sel, root = document) { return root.querySelector(sel); }
function fmt(x, d = 3) { return x === null || x === undefined ? "–" : Number(x).toFixed(d); }
function clock(t) { return t ? new Date(t * 1000).toLocaleTimeString() : "–"; }

function say(text, ok = false) {
  const m = $("#message");
  m.textContent = text;
  m.className = ok ? "ok" : "";
  m.hidden = !text;
}

function camera(name) {
  let c = cams.get(name);
  if (c) return c;
  const el = $("#camera-template").content.firstElementChild.cloneNode(true);
  el.id = "cam-" + name;
  el.dataset.camera = name;
  $(".name", el).textContent = name;
  const list = $("#cameras");
  const after = [...list.children].find(x => x.dataset.camera > name);
  list.insertBefore(el, after || null);
  c = {name, el, points: [], loading: false, wanted: null, shown: -1, dirty: false};
  const img = $("img", el);
  img.addEventListener("load", () => { c.loading = false; img.dataset.seq = c.shown; next(c); });
  img.addEventListener("error", () => { c.loading = false; next(c); });
  // feedback acts on the frame shown (its seq is set once it has loaded)
  $(".fb-no", el).addEventListener("click", () => feedback(name, img.dataset.seq, false));
  $(".fb-yes", el).addEventListener("click", () => feedback(name, img.dataset.seq, true));
  cams.set(name, c);
  return c;
}

// Latest frame wins: a new preview is fetched only when the previous one has loaded.
function next(c) {
  if (c.loading || c.wanted === null || c.wanted === c.shown) return;
  c.loading = true;
  c.shown = c.wanted;
  $("img", c.el).src = `/api/frame/${encodeURIComponent(c.name)}.jpg?seq=${c.wanted}`;
}

function showCamera(s) {
  const c = camera(s.name);
  const counts = Object.entries(s.counts || {}).filter(([, v]) => v > 0).map(([k, v]) => `${v} ${k}`).join(", ");
  $(".state", c.el).textContent = s.state
    ? `camera ${s.state}${s.status ? " (" + s.status + ")" : ""}${counts ? "; frames " + counts : ""}` : "";
  if (s.seq !== null && s.seq !== undefined) showScore({camera: s.name, ...s});
  if (s.frame_seq !== null && s.frame_seq !== undefined) { c.wanted = s.frame_seq; next(c); }
}

function showScore(s) {
  const c = camera(s.camera);
  $(".seq", c.el).textContent = s.seq;
  $(".score", c.el).textContent = fmt(s.score);
  $(".rank", c.el).textContent = s.rank === null ? "–" : `${s.rank}/${s.window}`;
  $(".latency", c.el).textContent = fmt(s.latency_ms, 1);
  $(".flag", c.el).classList.toggle("on", !!s.interesting);
  c.el.dataset.seq = s.seq;
}

function addPoint(c, p) {
  if (c.points.length && p.seq <= c.points[c.points.length - 1].seq) {
    c.points = c.points.filter(q => q.seq < p.seq);  // a camera that started again
  }
  c.points.push(p);
  if (c.points.length > TIMELINE) c.points.splice(0, c.points.length - TIMELINE);
  c.dirty = true;
}

function draw() {
  for (const c of cams.values()) {
    if (!c.dirty) continue;
    c.dirty = false;
    const cv = $("canvas", c.el), g = cv.getContext("2d"), w = cv.width, h = cv.height, pts = c.points;
    cv.dataset.points = pts.length;
    cv.dataset.interesting = pts.filter(p => p.interesting).length;
    g.clearRect(0, 0, w, h);
    if (!pts.length) continue;
    const lo = pts[0].seq, hi = Math.max(pts[pts.length - 1].seq, lo + 1);
    const peak = Math.max(1e-6, ...pts.map(p => p.score)), low = Math.min(0, ...pts.map(p => p.score));
    // a stream's first frames against an empty memory score in the hundreds, a cut a few units: past LOG_ABOVE the
    // axis is symmetric-log (linear within +-1, a decade per unit beyond), as the demo's timeline.png
    const log = Math.max(peak, -low) > LOG_ABOVE;
    const t = v => (!log || Math.abs(v) <= 1 ? v : Math.sign(v) * (1 + Math.log10(Math.abs(v))));
    const top = t(peak), bottom = t(low);
    const x = s => 4 + (w - 8) * (s - lo) / (hi - lo), y = v => h - 6 - (h - 18) * (t(v) - bottom) / (top - bottom);
    cv.dataset.scale = log ? "symlog" : "linear"; cv.dataset.peak = peak;
    g.strokeStyle = "#2a313b"; g.beginPath(); g.moveTo(0, y(0)); g.lineTo(w, y(0)); g.stroke();
    if (log) {
      g.fillStyle = "#5a6270"; g.font = "10px sans-serif";
      for (let d = 1; d <= peak; d *= 10) {
        g.beginPath(); g.moveTo(0, y(d)); g.lineTo(w, y(d)); g.stroke();
        g.fillText(String(d), w - 24, y(d) - 2);
      }
    }
    g.strokeStyle = "#6cb4ff"; g.lineWidth = 1.5; g.beginPath();
    pts.forEach((p, i) => (i ? g.lineTo(x(p.seq), y(p.score)) : g.moveTo(x(p.seq), y(p.score))));
    g.stroke();
    g.fillStyle = "#ff4d3d";
    for (const p of pts) if (p.interesting) {
      g.fillRect(x(p.seq) - 0.5, 10, 1, h - 16);
      g.beginPath(); g.arc(x(p.seq), y(p.score), 3.5, 0, 2 * Math.PI); g.fill();
    }
    g.fillStyle = "#8a9099"; g.font = "11px sans-serif";
    g.fillText(`frames ${lo}–${pts[pts.length - 1].seq}, max ${peak.toFixed(3)}${log ? ", log above 1" : ""}`, 6, 12);
  }
  requestAnimationFrame(draw);
}

function showGallery(items) {
  const box = $("#gallery");
  box.replaceChildren();
  if (!items.length) { box.innerHTML = '<p class="muted">none yet</p>'; return; }
  for (const g of items) {
    const f = document.createElement("figure");
    f.className = "gallery-item";
    f.dataset.camera = g.camera; f.dataset.seq = g.seq;
    if (g.thumb) {
      const img = document.createElement("img");
      img.src = `/api/thumb/${g.id}.jpg`; img.alt = `${g.camera} frame ${g.seq}`;
      if (g.thumb_seq !== g.seq) img.title = `image of frame ${g.thumb_seq}, the first preview after it`;
      f.append(img);
    } else {
      const d = document.createElement("div"); d.className = "noimg"; f.append(d);
    }
    const cap = document.createElement("figcaption");
    const span = g.frames > 1 ? `frames ${g.seq}–${g.last_seq}` : `frame ${g.seq}`;
    cap.textContent = `${g.robot} · ${g.camera} · ${span} · ${clock(g.capture_time)} · score ${fmt(g.score)}`;
    f.append(cap);
    const fb = document.createElement("div");
    fb.className = "feedback";
    for (const [cls, label, yes] of [["fb-no", "not interesting", false], ["fb-yes", "interesting", true]]) {
      const b = document.createElement("button");
      b.className = cls; b.textContent = label;
      b.addEventListener("click", () => feedback(g.camera, g.seq, yes));
      fb.append(b);
    }
    f.append(fb);
    box.append(f);
  }
}

function row(k, v) {  // names are data: text, never markup
  const tr = document.createElement("tr");
  for (const text of [k, v]) { const td = document.createElement("td"); td.textContent = String(text); tr.append(td); }
  return tr;
}

function showMemories(list) {
  const box = $("#memories");
  for (const m of list) {
    let el = document.getElementById("mem-" + m.name);
    if (!el) {
      if (!box.querySelector(".memory")) box.replaceChildren();
      el = document.createElement("div");
      el.className = "memory"; el.id = "mem-" + m.name; el.dataset.memory = m.name;
      el.innerHTML = `<h2></h2><table></table>` + (!info.operator ? "" : `<div class="controls">
        <button class="reset">reset</button>
        <a class="button snapshot" download>snapshot</a>
        <label>γr <input type="number" class="read" step="0.5" min="0.1"></label>
        <label>γw <input type="number" class="write" step="0.5" min="0.1"></label>
        <button class="rates">set rates</button></div>`);
      $("h2", el).textContent = m.name;
      box.append(el);
      if (info.operator) {  // a viewer gets no controls (and the server refuses its requests anyway)
        $(".snapshot", el).href = `/api/memory/${encodeURIComponent(m.name)}/snapshot`;
        $(".snapshot", el).addEventListener("click", ev => { ev.preventDefault(); snapshot(m.name); });
        $(".reset", el).addEventListener("click", () => control(m.name, "reset", {}));
        $(".rates", el).addEventListener("click", () => {
          const body = {};
          const r = $(".read", el).value, w = $(".write", el).value;
          if (r) body.read_rate = Number(r);
          if (w) body.write_rate = Number(w);
          control(m.name, "rates", body);
        });
      }
    }
    el.dataset.writes = m.writes;
    el.dataset.dropped = m.dropped;
    $("table", el).replaceChildren(row("n (cubes)", `${m.n} × ${m.shape.join("×")}`), row("writes", m.writes),
      row("cubes in use", m.cubes_in_use), row("frames", m.frames),
      row("refused / dropped", `${m.refused} / ${m.dropped}`), row("fps", fmt(m.fps, 1)),
      row("latency (ms)", fmt(m.latency_ms, 1)), row("rates γr / γw", `${m.read_rate} / ${m.write_rate}`),
      row("cameras", m.cameras.join(", ") || "–"),
      row("feedback", `${(m.feedback || {}).not_interesting || 0} not interesting, `
            + `${(m.feedback || {}).interesting || 0} interesting (${m.pinned || 0} cubes kept)`));
    el.dataset.feedback = JSON.stringify(m.feedback || {});
  }
}

async function feedback(camera, seq, interesting) {
  const what = `${camera} frame ${seq}: ${interesting ? "interesting" : "not interesting"}`;
  if (seq === undefined || seq === null || seq === "") { say(`feedback on ${camera}: no frame shown yet`); return; }
  say(`${what}…`, true);
  try {
    const r = await fetch("/api/feedback", {method: "POST", headers: {"Content-Type": "application/json"},
      body: JSON.stringify({camera, seq: Number(seq), interesting})});
    const out = await r.json();
    if (!r.ok) { say(out.error || `feedback: HTTP ${r.status}`); return; }
    const fb = out.feedback || {};
    say(`${what}: ${interesting ? "kept" : "learned"} by memory ${out.memory} (feedback: ${fb.not_interesting || 0} `
        + `not interesting, ${fb.interesting || 0} interesting; ${out.pinned} cubes kept)`, true);
  } catch (e) { say(`${what}: ${e}`); }
}

async function control(name, op, body) {
  say(`${op} of ${name}…`, true);
  try {
    const r = await fetch(`/api/memory/${encodeURIComponent(name)}/${op}`, {
      method: "POST", headers: {"Content-Type": "application/json"}, body: JSON.stringify(body)});
    const out = await r.json();
    if (!r.ok) { say(out.error || `${op}: HTTP ${r.status}`); return; }
    say(`${op} of ${name}: done (writes ${out.writes}, rates ${out.read_rate} / ${out.write_rate})`, true);
  } catch (e) { say(`${op} of ${name}: ${e}`); }
}

async function snapshot(name) {
  say(`snapshot of ${name}…`, true);
  try {
    const r = await fetch(`/api/memory/${encodeURIComponent(name)}/snapshot`);
    if (!r.ok) { say((await r.json()).error || `snapshot: HTTP ${r.status}`); return; }
    const blob = await r.blob(), a = document.createElement("a");
    a.href = URL.createObjectURL(blob); a.download = `${info.robot}-${name}.ivm`;
    document.body.append(a); a.click(); a.remove();
    setTimeout(() => URL.revokeObjectURL(a.href), 10000);
    say(`snapshot of ${name}: ${blob.size} bytes`, true);
  } catch (e) { say(`snapshot of ${name}: ${e}`); }
}

// A base station's page: the events its fleet sent, newest first, one row each, filtered by robot.
const FLEET_ROWS = 200, FLEET_EVERY_MS = 3000;
let fleetTimer = null;
const fleetRobots = new Set();

async function pollFleet() {
  const sel = $("#fleet-robot");
  try {
    const r = await fetch(`/api/events?robot=${encodeURIComponent(sel.value)}`, {cache: "no-store"});
    const body = await r.json();
    if (!r.ok) { say(`fleet: ${body.error || r.status}`); return; }
    showFleet(body.events);
  } catch (e) { say(`fleet: ${e}`); }
}

function showFleet(events) {
  const sel = $("#fleet-robot"), rows = $("#fleet tbody");
  for (const e of events) {
    if (!fleetRobots.has(e.robot)) {
      fleetRobots.add(e.robot);
      const o = document.createElement("option"); o.value = o.textContent = e.robot; sel.append(o);
    }
  }
  rows.replaceChildren();
  for (const e of events.slice(-FLEET_ROWS).reverse()) {
    const tr = document.createElement("tr");
    tr.dataset.robot = e.robot;
    for (const v of [e.robot, e.camera, e.frame, clock(e.capture_time), fmt(e.score), (e.jpeg_bytes / 1000).toFixed(1)]) {
      const td = document.createElement("td"); td.textContent = v; tr.append(td);
    }
    rows.append(tr);
  }
  $("#fleet-none").hidden = events.length > 0;
}

function startFleet() {
  $("#fleet-panel").hidden = false;
  if (fleetTimer !== null) return;
  $("#fleet-robot").addEventListener("change", pollFleet);
  pollFleet();
  fleetTimer = setInterval(pollFleet, FLEET_EVERY_MS);
}

function connect() {
  const es = new EventSource("/api/events");
  const link = $("#link");
  es.onopen = () => { link.textContent = "live"; link.className = "badge live"; };
  es.onerror = () => { link.textContent = "reconnecting"; link.className = "badge off"; };
  const on = (type, f) => es.addEventListener(type, ev => f(JSON.parse(ev.data)));
  on("snapshot", s => {
    info = s.info;
    $("#robot").textContent = info.robot;
    document.title = `ivm: ${info.robot}`;
    $("#who").textContent = (info.user ? `${info.user} (${info.role}) · ` : "")
      + (info.secure ? `identity ${info.identity}${info.operator ? " (operator)" : ""}` : "");
    $("#logout").hidden = !info.user;
    if (info.fleet) startFleet();
    for (const cam of s.cameras) {
      const c = camera(cam.name);
      c.points = [];
      for (const p of s.timelines[cam.name] || []) addPoint(c, p);
      showCamera(cam);
    }
    showGallery(s.gallery);
    showMemories(s.memories);
  });
  on("score", s => { showScore(s); addPoint(camera(s.camera), s); });
  on("frame", f => { const c = camera(f.camera); c.wanted = f.seq; next(c); });
  on("camera", m => showCamera(m.camera));
  on("gallery", m => showGallery(m.gallery));
  on("memory", m => showMemories(m.memories));
}

connect();
requestAnimationFrame(draw);
