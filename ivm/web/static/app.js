// ivm live view: server-sent events in, DOM and <canvas> out. No dependencies.
// Names are data: every name, message and number goes into the page as text (textContent), never as markup.
"use strict";

const TIMELINE = 300;  // points drawn per camera
const LOG_ABOVE = 10;  // as ivm/plots.py
const cams = new Map();  // name -> {el, points, img state}
let info = {};

function $(sel, root = document) { return root.querySelector(sel); }
function fmt(x, d = 3) { return x === null || x === undefined ? "–" : Number(x).toFixed(d); }
function clock(t) { return t ? new Date(t * 1000).toLocaleTimeString() : "–"; }
function el(tag, cls, text) {
  const e = document.createElement(tag);
  if (cls) e.className = cls;
  if (text !== undefined) e.textContent = String(text);
  return e;
}

function say(text, ok = false) {  // the page's own state (connection, fleet): a line at the top
  const m = $("#message");
  m.textContent = text;
  m.className = ok ? "ok" : "";
  m.hidden = !text;
}

function answer(box, text, kind) {  // the answer to a control, beside it: kind "ok", "bad" or "busy"
  const a = $(".answer", box);
  a.textContent = text;
  a.className = `answer ${kind}`;
  a.hidden = !text;
}

// ---------------------------------------------------------------------------- cameras
function camera(name) {
  let c = cams.get(name);
  if (c) return c;
  const e = $("#camera-template").content.firstElementChild.cloneNode(true);
  e.id = "cam-" + name;
  e.dataset.camera = name;
  $(".name", e).textContent = name;
  const list = $("#cameras");
  const after = [...list.children].find(x => x.dataset.camera > name);
  list.insertBefore(e, after || null);
  list.hidden = false;
  c = {name, el: e, points: [], loading: false, wanted: null, shown: -1, dirty: true};
  const img = $("img", e);
  img.addEventListener("load", () => { c.loading = false; img.dataset.seq = c.shown; next(c); });
  img.addEventListener("error", () => { c.loading = false; next(c); });
  // feedback acts on the frame shown (its seq is set once it has loaded)
  $(".fb-no", e).addEventListener("click", () => feedback(e, name, img.dataset.seq, false));
  $(".fb-yes", e).addEventListener("click", () => feedback(e, name, img.dataset.seq, true));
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

const CONDITION = {streaming: "frames come", starting: "not opened yet", waiting: "nothing received yet",
                   retrying: "cannot be opened or read; the encoder tries again", ended: "the source came to its end"};

function showCamera(s) {
  const c = camera(s.name);
  const word = s.condition || "starting";
  const badge = $(".cstate", c.el);
  badge.textContent = word;
  badge.className = `cstate badge ${word}`;
  badge.title = s.reason ? `${word}: ${s.reason}` : CONDITION[word] || word;
  c.el.dataset.condition = word;
  const counts = Object.entries(s.counts || {}).filter(([, v]) => v > 0).map(([k, v]) => `${v} ${k}`).join(", ");
  $(".state", c.el).textContent = (s.reason ? `${word}: ${s.reason}` : "") + (counts ? `${s.reason ? "; " : ""}frames ${counts}` : "");
  if (s.seq !== null && s.seq !== undefined) showScore({camera: s.name, ...s});
  if (s.frame_seq !== null && s.frame_seq !== undefined) { c.wanted = s.frame_seq; next(c); }
}

function showScore(s) {
  const c = camera(s.camera);
  $(".seq", c.el).textContent = s.seq;
  $(".score", c.el).textContent = fmt(s.score);
  $(".rank", c.el).textContent = s.rank === null ? "–" : `${s.rank}/${s.window}`;
  $(".latency", c.el).textContent = fmt(s.latency_ms, 1);
  if (s.interesting) {
    $(".last-event", c.el).textContent = `last interesting: frame ${s.seq} at ${clock(s.capture_time)}`;
  }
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

// ---------------------------------------------------------------------------- the timeline
function niceStep(span, most) {  // 1, 2 or 5 times a power of ten: at most `most` steps over `span`
  const raw = Math.max(span / Math.max(1, most), 1e-9), p = 10 ** Math.floor(Math.log10(raw));
  return [1, 2, 5, 10].map(m => m * p).find(s => s >= raw);
}

// The canvas is drawn at the size it is shown, times the screen's pixel ratio: its text is never squashed.
function fitCanvas(cv) {
  const dpr = window.devicePixelRatio || 1, w = Math.max(1, cv.clientWidth), h = Math.max(1, cv.clientHeight);
  if (cv.width !== Math.round(w * dpr) || cv.height !== Math.round(h * dpr)) {
    cv.width = Math.round(w * dpr); cv.height = Math.round(h * dpr);
  }
  const g = cv.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  return [g, w, h];
}

function drawTimeline(c) {
  const cv = $("canvas", c.el), pts = c.points;
  const [g, w, h] = fitCanvas(cv);
  cv.dataset.points = pts.length;
  cv.dataset.interesting = pts.filter(p => p.interesting).length;
  g.clearRect(0, 0, w, h);
  if (!pts.length) return;
  const L = 34, R = 8, T = 16, B = 18;  // room for the labels
  const lo = pts[0].seq, hi = Math.max(pts[pts.length - 1].seq, lo + 1);
  const floor = info.floor ?? null;
  const peak = Math.max(1e-6, floor ?? 0, ...pts.map(p => p.score)), low = Math.min(0, ...pts.map(p => p.score));
  // the local preset's scores stay below 10; an unbounded one (the paper preset's) past LOG_ABOVE turns the axis
  // symmetric-log (linear within +-1, a decade per unit beyond), as the demo's timeline.png
  const log = Math.max(peak, -low) > LOG_ABOVE;
  const t = v => (!log || Math.abs(v) <= 1 ? v : Math.sign(v) * (1 + Math.log10(Math.abs(v))));
  const top = t(peak) + 0.08 * (t(peak) - t(low)), bottom = t(low);  // headroom: the floor's label, the peak's dot
  const x = s => L + (w - L - R) * (s - lo) / (hi - lo);
  const y = v => h - B - (h - T - B) * (t(v) - bottom) / (top - bottom || 1);
  cv.dataset.scale = log ? "symlog" : "linear"; cv.dataset.peak = peak;
  g.font = "11px system-ui, sans-serif"; g.lineWidth = 1;
  // score ticks: decades on the log axis, a nice step on the linear one
  const ys = [];
  if (log) { for (let d = 1; d <= peak; d *= 10) ys.push(d); if (low < -1) ys.push(-1); ys.push(0); }
  else { const st = niceStep(peak - low, 4); for (let v = Math.ceil(low / st) * st; v <= peak + 1e-9; v += st) ys.push(+v.toFixed(6)); }
  g.textAlign = "right"; g.textBaseline = "middle";
  for (const v of ys) {
    g.strokeStyle = v === 0 ? "#3a4250" : "#232a33";
    g.beginPath(); g.moveTo(L, y(v)); g.lineTo(w - R, y(v)); g.stroke();
    g.fillStyle = "#9aa3ad"; g.fillText(String(v), L - 4, y(v));
  }
  // frame ticks along the bottom
  const step = niceStep(hi - lo, Math.max(2, Math.floor((w - L - R) / 70)));
  const xs = [];
  g.textAlign = "center"; g.textBaseline = "top";
  for (let s = Math.ceil(lo / step) * step; s <= hi; s += step) {
    xs.push(s);
    g.strokeStyle = "#3a4250"; g.beginPath(); g.moveTo(x(s), h - B); g.lineTo(x(s), h - B + 4); g.stroke();
    g.fillStyle = "#9aa3ad"; g.fillText(String(s), x(s), h - B + 5);
  }
  cv.dataset.ticks = xs.join(",");
  // the interest floor: a frame under it is never interesting
  if (floor !== null) {
    g.strokeStyle = "#e0a030"; g.setLineDash([5, 4]);
    g.beginPath(); g.moveTo(L, y(floor)); g.lineTo(w - R, y(floor)); g.stroke(); g.setLineDash([]);
    g.fillStyle = "#e0a030"; g.textAlign = "right"; g.textBaseline = "bottom";
    g.fillText(`floor ${floor}`, w - R - 2, y(floor) - 1);
    cv.dataset.floor = floor;
  }
  g.strokeStyle = "#6cb4ff"; g.lineWidth = 1.5; g.beginPath();
  pts.forEach((p, i) => (i ? g.lineTo(x(p.seq), y(p.score)) : g.moveTo(x(p.seq), y(p.score))));
  g.stroke();
  g.fillStyle = "#ff4d3d";
  for (const p of pts) if (p.interesting) {
    g.fillRect(x(p.seq) - 0.5, T, 1, h - T - B);
    g.beginPath(); g.arc(x(p.seq), y(p.score), 3.5, 0, 2 * Math.PI); g.fill();
  }
  g.fillStyle = "#9aa3ad"; g.textAlign = "left"; g.textBaseline = "top";
  g.fillText(`score by frame, max ${peak.toFixed(2)}${log ? " (log above 1)" : ""}; red: interesting`, L, 1);
}

function draw() {
  for (const c of cams.values()) {
    const cv = $("canvas", c.el), dpr = window.devicePixelRatio || 1;
    if (c.dirty || cv.width !== Math.round(cv.clientWidth * dpr)) { c.dirty = false; drawTimeline(c); }
  }
  requestAnimationFrame(draw);
}

// ---------------------------------------------------------------------------- the gallery
const tiles = new Map();  // gallery id -> figure

function feedbackButtons(box, cameraName, seq) {
  const fb = el("div", "feedback");
  for (const [cls, label, yes] of [["fb-no", "not interesting", false], ["fb-yes", "interesting", true]]) {
    const b = el("button", cls, label);
    b.addEventListener("click", () => feedback(box, cameraName, seq, yes));
    fb.append(b);
  }
  return fb;
}

function tile(g) {
  let f = tiles.get(g.id);
  if (!f) {
    f = el("figure", "gallery-item");
    f.dataset.camera = g.camera; f.dataset.seq = g.seq;
    f.append(el("div", "noimg"), el("figcaption"), feedbackButtons(f, g.camera, g.seq), el("p", "answer"));
    $(".answer", f).hidden = true; $(".answer", f).setAttribute("role", "status");
    tiles.set(g.id, f);
  }
  if (g.thumb && f.dataset.thumbSeq !== String(g.thumb_seq)) {
    const img = el("img");
    img.src = `/api/thumb/${g.id}.jpg?frame=${g.thumb_seq}`;  // a new picture (its own frame's) is a new address
    img.alt = `${g.camera} frame ${g.thumb_seq}`;
    if (g.thumb_seq !== g.seq) img.title = `frame ${g.thumb_seq}, the first preview after the event (its own picture has not come)`;
    f.dataset.thumbSeq = g.thumb_seq;
    f.classList.toggle("own", g.thumb_seq === g.seq);
    f.firstElementChild.replaceWith(img);
  }
  const span = g.frames > 1 ? `frames ${g.seq}–${g.last_seq}` : `frame ${g.seq}`;
  $("figcaption", f).textContent = `${g.robot} · ${g.camera} · ${span} · ${clock(g.capture_time)} · score ${fmt(g.score)}`;
  return f;
}

function showGallery(items) {
  const box = $("#gallery");
  const keep = new Set(items.map(g => g.id));
  for (const id of [...tiles.keys()]) if (!keep.has(id)) tiles.delete(id);
  box.replaceChildren(...(items.length ? items.map(tile) : [el("p", "muted", "none yet")]));  // tiles move, kept
  $("#gallery-panel").hidden = !!info.fleet && !items.length;
}

// ---------------------------------------------------------------------------- memories
function row(k, v) {
  const tr = document.createElement("tr");
  for (const text of [k, v]) tr.append(el("td", "", text));
  return tr;
}

function memoryCard(m) {
  const box = $("#memories");
  if (!box.querySelector(".memory")) box.replaceChildren();
  const e = $("#memory-template").content.firstElementChild.cloneNode(true);
  e.id = "mem-" + m.name; e.dataset.memory = m.name;
  $("h2", e).textContent = m.name;
  box.append(e);
  if (!info.operator) {  // a viewer gets no controls (and the server refuses its requests anyway)
    $(".controls", e).remove(); $(".confirm", e).remove();
    return e;
  }
  $(".snapshot", e).href = `/api/memory/${encodeURIComponent(m.name)}/snapshot`;
  $(".snapshot", e).addEventListener("click", ev => { ev.preventDefault(); snapshot(e, m.name); });
  // reset asks first, naming the memory and what it loses
  $(".reset", e).addEventListener("click", () => {
    const now = e.memory || m;
    const fb = now.feedback || {};
    $(".what", e).textContent = `Reset memory ${now.name}? It loses everything it learned: its ${now.writes} writes `
      + `and ${now.cubes_in_use} cubes in use, and the operator's feedback (${fb.not_interesting || 0} frames `
      + `taught not interesting, ${fb.interesting || 0} interesting, ${now.pinned || 0} cubes kept). `
      + `${(now.cameras || []).join(", ") || "Its cameras"} start again from an empty memory: every scene is new. `
      + "A snapshot first keeps a copy.";
    $(".confirm-reset", e).textContent = `reset ${now.name}`;
    $(".confirm", e).hidden = false;
    $(".confirm-reset", e).focus();
  });
  $(".cancel-reset", e).addEventListener("click", () => { $(".confirm", e).hidden = true; });
  $(".confirm-reset", e).addEventListener("click", () => {
    $(".confirm", e).hidden = true;
    control(e, m.name, "reset", {});
  });
  $(".rates", e).addEventListener("click", () => {
    const body = {};
    const r = $(".read", e).value, w = $(".write", e).value;
    if (r) body.read_rate = Number(r);
    if (w) body.write_rate = Number(w);
    control(e, m.name, "rates", body);
  });
  return e;
}

function showMemories(list) {
  for (const m of list) {
    const e = document.getElementById("mem-" + m.name) || memoryCard(m);
    e.memory = m;
    e.dataset.writes = m.writes;
    e.dataset.dropped = m.dropped;
    $("table", e).replaceChildren(row("n (cubes)", `${m.n} × ${m.shape.join("×")}`), row("writes", m.writes),
      row("cubes in use", m.cubes_in_use), row("frames", m.frames),
      row("refused / dropped", `${m.refused} / ${m.dropped}`), row("fps", fmt(m.fps, 1)),
      row("latency (ms)", fmt(m.latency_ms, 1)), row("rates γr / γw", `${m.read_rate} / ${m.write_rate}`),
      row("cameras", m.cameras.join(", ") || "–"),
      row("feedback", `${(m.feedback || {}).not_interesting || 0} not interesting, `
            + `${(m.feedback || {}).interesting || 0} interesting (${m.pinned || 0} cubes kept)`));
    e.dataset.feedback = JSON.stringify(m.feedback || {});
  }
  $("#memory-panel").hidden = !!info.fleet && !list.length && !document.querySelector(".memory");
}

// ---------------------------------------------------------------------------- controls: answers beside them
async function feedback(box, cameraName, seq, interesting) {
  if (seq === undefined || seq === null || seq === "") { answer(box, "No frame shown yet: nothing to teach.", "bad"); return; }
  const what = `frame ${seq} of ${cameraName}`;
  answer(box, `Telling the memory that ${what} is ${interesting ? "interesting" : "not interesting"}…`, "busy");
  try {
    const r = await fetch("/api/feedback", {method: "POST", headers: {"Content-Type": "application/json"},
      body: JSON.stringify({camera: cameraName, seq: Number(seq), interesting})});
    const out = await r.json();
    if (!r.ok) { answer(box, `Not taken: ${out.error || "HTTP " + r.status}`, "bad"); return; }
    answer(box, interesting
      ? `Kept: memory ${out.memory} keeps what is in ${what} and never forgets it (${out.pinned} cubes kept in all).`
      : `Learned: memory ${out.memory} now finds ${what} familiar; frames like it stop being flagged.`, "ok");
  } catch (e) { answer(box, `Not sent: ${e}`, "bad"); }
}

async function control(box, name, op, body) {
  answer(box, op === "reset" ? `Resetting memory ${name}…` : `Setting the rates of memory ${name}…`, "busy");
  try {
    const r = await fetch(`/api/memory/${encodeURIComponent(name)}/${op}`, {
      method: "POST", headers: {"Content-Type": "application/json"}, body: JSON.stringify(body)});
    const out = await r.json();
    if (!r.ok) { answer(box, `Not done: ${out.error || "HTTP " + r.status}`, "bad"); return; }
    answer(box, op === "reset" ? `Memory ${name} is reset: empty (writes ${out.writes}), learning again from the next frame.`
      : `Memory ${name} reads at γr ${out.read_rate} and writes at γw ${out.write_rate} now.`, "ok");
  } catch (e) { answer(box, `Not sent: ${e}`, "bad"); }
}

async function snapshot(box, name) {
  answer(box, `Copying memory ${name}…`, "busy");
  try {
    const r = await fetch(`/api/memory/${encodeURIComponent(name)}/snapshot`);
    if (!r.ok) { answer(box, `Not done: ${(await r.json()).error || "HTTP " + r.status}`, "bad"); return; }
    const blob = await r.blob(), a = document.createElement("a");
    a.href = URL.createObjectURL(blob); a.download = `${info.robot}-${name}.ivm`;
    document.body.append(a); a.click(); a.remove();
    setTimeout(() => URL.revokeObjectURL(a.href), 10000);
    answer(box, `Snapshot of memory ${name}: ${blob.size} bytes, saved as ${a.download}.`, "ok");
  } catch (e) { answer(box, `Not done: ${e}`, "bad"); }
}

// ---------------------------------------------------------------------------- a base station's page
// The events its fleet sent, newest first: each one's picture with its novelty map, filtered by robot.
const FLEET_TILES = 200, FLEET_EVERY_MS = 3000;
let fleetTimer = null;
const fleetRobots = new Set(), fleetTiles = new Map();  // "robot/seq" -> figure

function fleetTile(e) {
  const id = `${e.robot}/${e.seq}`;
  let f = fleetTiles.get(id);
  if (f) return f;
  f = el("figure", "gallery-item fleet-item");
  f.dataset.robot = e.robot; f.dataset.camera = e.camera; f.dataset.frame = e.frame; f.dataset.seq = e.seq;
  if (e.jpeg_bytes > 0) {
    const img = el("img");
    img.src = `/api/fleet/${encodeURIComponent(e.robot)}/${e.seq}.jpg`;
    img.alt = `${e.robot} ${e.camera} frame ${e.frame}`;
    f.append(img);
  } else {
    f.append(el("div", "noimg", "no picture (scored while the uplink was down)"));
  }
  f.append(el("figcaption", "", `${e.robot} · ${e.camera} · frame ${e.frame} · ${clock(e.capture_time)} · `
    + `score ${fmt(e.score)}`));
  fleetTiles.set(id, f);
  return f;
}

function showFleet(events) {
  const sel = $("#fleet-robot");
  for (const e of events) {
    if (!fleetRobots.has(e.robot)) {
      fleetRobots.add(e.robot);
      const o = el("option", "", e.robot); o.value = e.robot; sel.append(o);
    }
  }
  const newest = [...events].sort((a, b) => b.capture_time - a.capture_time || b.seq - a.seq).slice(0, FLEET_TILES);
  $("#fleet").replaceChildren(...newest.map(fleetTile));
  $("#fleet-none").hidden = events.length > 0;
}

async function pollFleet() {
  const sel = $("#fleet-robot");
  try {
    const r = await fetch(`/api/events?robot=${encodeURIComponent(sel.value)}`, {cache: "no-store"});
    const body = await r.json();
    if (!r.ok) { say(`fleet: ${body.error || r.status}`); return; }
    say("");
    showFleet(body.events);
  } catch (e) { say(`fleet: ${e}`); }
}

function startFleet() {
  document.body.classList.add("fleet");
  $("#fleet-panel").hidden = false;
  if (!cams.size) $("#cameras").hidden = true;  // a base has no camera of its own: no empty panel
  if (fleetTimer !== null) return;
  $("#fleet-robot").addEventListener("change", pollFleet);
  pollFleet();
  fleetTimer = setInterval(pollFleet, FLEET_EVERY_MS);
}

// ---------------------------------------------------------------------------- the stream of events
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
    const [lo, hi] = info.map_range || [1, 6];
    $("#legend .lo").textContent = `${lo} familiar`; $("#legend .hi").textContent = `${hi}+ new`;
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
