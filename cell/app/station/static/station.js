// Operator station page: the live behaviour tree, the cameras, production counters and plots,
// controls, and replay of recorded runs. Plain browser JavaScript, no build step and no library:
// the cell has no internet. Talks to `cell serve` (cell/app/station) as its contract describes.
"use strict";

const $ = (id) => document.getElementById(id);
const STATUSES = ["SUCCESS", "FAILURE", "RUNNING", "INVALID"];
const TOKEN_KEY = "cellToken";
const REPLAY_PAGE = 500; // ticks per /api/runs/{name}/ticks request
const LIVE_CYCLES = 500; // cycle records kept for the table and the plots
const STAGE_ORDER = [
  "sense bin", "estimate", "rough grab", "place on tray", "sense tray", "singulate",
  "fine pick", "place in output", "verify placed", "reflow",
];

const live = {
  tree: null, // the /api/tree document
  snapshot: { status: {}, feedback: {}, running: [] }, // the latest tick event
  status: null, // the latest /api/status object
  cycles: [], // CycleRecord dicts, oldest first
  pprg: [], // [cycles, parts per rough grab] as the counters reported them
  connected: false,
  stream: null,
};
let mode = "live"; // or "replay"
let replay = null; // {name, tree, total, pages, index, cycles, timer}
let token = "";
let shownTree = null; // {byName: Map(name -> {node, row, depth})}
let hovered = null; // the node name under the mouse
let tickPending = false;

// ---------------------------------------------------------------- helpers

// Reads need no token on loopback; a server listening beyond it may ask for the token on reads
// too, so every read carries it once it is known (and the stream, which cannot send headers,
// carries it in its query only after a read was refused without it).
let readsNeedToken = false;

function authHeaders() {
  return token ? { Authorization: `Bearer ${token}` } : {};
}

async function getJSON(url) {
  const r = await fetch(url, { cache: "no-store", headers: authHeaders() });
  if (r.status === 401 || r.status === 403) {
    readsNeedToken = true;
    if (r.status === 403) forgetToken();
    showToken();
    say("This station asks for the operator token to read: enter it (top right).", true);
  }
  if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
  return r.json();
}

function el(tag, attrs = {}, text = "") {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text) e.textContent = text;
  return e;
}

function fmt(x, digits = 1) {
  return x === null || x === undefined || Number.isNaN(x) ? "–" : Number(x).toFixed(digits);
}

function esc(s) {
  return String(s).replace(/[&<>"']/g, (c) => `&#${c.charCodeAt(0)};`);
}

// ---------------------------------------------------------------- the tree view

function nodeKind(node) {
  const t = node.type;
  if (t === "Sequence") return ["seq", "→", "Sequence: runs its children in order until one fails"];
  if (t === "Selector") return ["sel", "?", "Selector: tries its children in order until one succeeds"];
  if (t === "Parallel") return ["par", "⇉", "Parallel"];
  if (node.children && node.children.length === 1) return ["dec", "◇", `Decorator (${t})`];
  if (node.children && node.children.length > 1) return ["seq", "→", t];
  return ["leaf", "•", t];
}

// Draws `doc` ({root, nodes}) as an indented tree, depth first in each node's children order.
function renderTree(doc) {
  const box = $("tree");
  box.textContent = "";
  const nodes = new Map(doc.nodes.map((n) => [n.name, n]));
  const byName = new Map();
  const walk = (name, depth) => {
    const node = nodes.get(name);
    if (!node || byName.has(name)) return;
    const [kind, sym] = nodeKind(node);
    const row = el("div", { class: `node st-INVALID k-${kind}`, "data-name": name, "data-st": "INVALID" });
    row.style.setProperty("--depth", depth);
    row.append(el("i", { class: "st" }), el("span", { class: "sym" }, sym), el("span", { class: "name" }, name));
    row.append(el("span", { class: "fb" }));
    box.append(row);
    byName.set(name, { node, row, depth, fb: "" });
    for (const child of node.children || []) walk(child, depth + 1);
  };
  walk(doc.root, 0);
  shownTree = { byName };
}

// Colours the shown tree from a snapshot {status, feedback, running}.
function paintTree(snap) {
  if (!shownTree) return;
  const running = new Set(snap.running || []);
  for (const [name, item] of shownTree.byName) {
    const st = (snap.status && snap.status[name]) || "INVALID";
    const row = item.row;
    if (row.dataset.st !== st) {
      row.classList.remove(`st-${row.dataset.st}`);
      row.classList.add(`st-${st}`);
      row.dataset.st = st;
    }
    row.classList.toggle("branch", running.has(name));
    const fb = (snap.feedback && snap.feedback[name]) || "";
    item.fb = fb;
    const inline = running.has(name) ? fb : "";
    const span = row.lastChild;
    if (span.textContent !== inline) span.textContent = inline;
  }
  if (hovered) showTooltip(hovered);
  // Keep the deepest running node in view (unless the operator is looking around the tree).
  const last = snap.running && snap.running[snap.running.length - 1];
  const item = last && shownTree.byName.get(last);
  if (item && !hovered) {
    const box = $("tree");
    const top = item.row.offsetTop;
    if (top < box.scrollTop || top + item.row.offsetHeight > box.scrollTop + box.clientHeight) {
      box.scrollTop = Math.max(0, top - box.clientHeight / 2);
    }
  }
}

function showTooltip(name, anchor) {
  const item = shownTree && shownTree.byName.get(name);
  const tip = $("tooltip");
  if (!item) {
    tip.hidden = true;
    return;
  }
  const n = item.node;
  const [, , kindText] = nodeKind(n);
  const list = (keys) => (keys && keys.length ? keys.map(esc).join(", ") : "–");
  let html = `<div class="tt-head"><b>${esc(n.name)}</b> <span class="st-label st-${item.row.dataset.st}">${item.row.dataset.st}</span></div>`;
  html += `<div class="muted">${esc(kindText)}</div>`;
  html += `<div class="tt-fb">${item.fb ? esc(item.fb) : '<span class="muted">no feedback message</span>'}</div>`;
  if (n.reads || n.writes) {
    html += `<div class="tt-keys"><span class="muted">reads</span> ${list(n.reads)}</div>`;
    html += `<div class="tt-keys"><span class="muted">writes</span> ${list(n.writes)}</div>`;
  }
  tip.innerHTML = html;
  tip.hidden = false;
  if (anchor) {
    // Beside the node's name, so the rows above and below stay readable.
    const r = anchor.querySelector(".name").getBoundingClientRect();
    const x = Math.min(r.right + 14, window.innerWidth - tip.offsetWidth - 8);
    let y = r.top - 6;
    if (y + tip.offsetHeight > window.innerHeight - 8) y = window.innerHeight - 8 - tip.offsetHeight;
    tip.style.left = `${Math.max(8, x)}px`;
    tip.style.top = `${Math.max(8, y)}px`;
  }
}

function setupTooltip() {
  const box = $("tree");
  box.addEventListener("mouseover", (e) => {
    const row = e.target.closest(".node");
    if (!row) return;
    hovered = row.dataset.name;
    showTooltip(hovered, row);
  });
  box.addEventListener("mouseleave", () => {
    hovered = null;
    $("tooltip").hidden = true;
  });
}

// ---------------------------------------------------------------- live: status, ticks, cycles

function onTick(data) {
  live.snapshot = data;
  if (mode !== "live" || tickPending) return;
  tickPending = true;
  requestAnimationFrame(() => {
    tickPending = false;
    if (mode === "live") paintTree(live.snapshot);
    showProgress();
  });
}

function showProgress() {
  const s = live.status;
  if (!s) return;
  const parts = [];
  const running = s.state === "running" || s.state === "stopping";
  const cycle = running && live.snapshot.cycle !== undefined ? live.snapshot.cycle : s.cycle;
  if (running && cycle !== null && cycle !== undefined) {
    parts.push(s.cycles_requested ? `cycle ${cycle + 1} of ${s.cycles_requested}` : `cycle ${cycle + 1} (until stopped)`);
  }
  const stage = running ? live.snapshot.stage || s.stage : "";
  if (stage) parts.push(stage);
  $("progress").textContent = parts.join(" · ");
}

function applyStatus(s) {
  live.status = s;
  const state = s.state || "idle";
  const badge = $("state");
  badge.textContent = state;
  badge.className = `badge state-${state}`;
  const backends = Object.entries(s.backends || {}).map(([d, b]) => `${d}: ${b}`).join(", ");
  const meta = $("meta");
  const config = String(s.config || "").split(/[\\/]/).pop();
  const hz = s.tick_hz ? `tree ${fmt(s.tick_hz, 0)} ticks/s` : "";
  meta.textContent = [config, s.strategy, s.part, hz].filter(Boolean).join(" · ");
  meta.title = backends ? `backends — ${backends}` : "";
  showProgress();

  const k = s.counters || {};
  $("c-cycles").textContent = k.cycles ?? 0;
  $("c-success").textContent = k.cycles ? `${fmt(100 * k.success_rate, 0)} %` : "–";
  $("c-pph").textContent = k.cycles ? fmt(k.picks_per_hour, 0) : "–";
  $("c-mean").textContent = k.cycles ? `${fmt(k.mean_cycle_s)} s` : "–";
  $("c-pprg").textContent = k.parts_per_rough_grab === null || k.parts_per_rough_grab === undefined ? "–" : fmt(k.parts_per_rough_grab);
  if (k.cycles && k.parts_per_rough_grab !== null && k.parts_per_rough_grab !== undefined) {
    const last = live.pprg[live.pprg.length - 1];
    if (!last || last[0] !== k.cycles) live.pprg.push([k.cycles, k.parts_per_rough_grab]);
    else last[1] = k.parts_per_rough_grab;
  }
  live.stageCounters = k.stage_s || {};
  drawCharts();

  // A request to the operator (the tree waits for the answer).
  const ask = s.operator_request || "";
  $("ask").hidden = !ask;
  $("ask-text").textContent = ask;

  // Faults and safe stops.
  const banner = $("banner");
  const stopMsg = s.safe_stop || "";
  if (stopMsg || state === "safe-stopped" || s.fault || state === "error") {
    const msg = stopMsg || s.fault || "the controller reported an error";
    const cut = msg.search(/[.:;]\s+check\b/i);
    const what = (cut >= 0 ? msg.slice(0, cut) : msg).replace(/^(protective|safe) stop:\s*/i, "");
    const check = cut >= 0 ? msg.slice(cut + 1).trim() : "";
    let title = "Fault";
    if (stopMsg || state === "safe-stopped") title = /protective stop/i.test(msg) ? "PROTECTIVE STOP" : "SAFE STOP";
    else if (state === "error") title = "ERROR";
    $("banner-title").textContent = `${title}: `;
    $("banner-detail").innerHTML = `${esc(what)}${check ? `<br><span class="check">${esc(check[0].toUpperCase() + check.slice(1))}</span>` : ""}`;
    banner.className = `banner ${stopMsg || state === "safe-stopped" || state === "error" ? "banner-stop" : "banner-fault"}`;
    banner.hidden = false;
    $("banner-recover").hidden = !(state === "safe-stopped" || /protective stop/i.test(msg));
  } else {
    banner.hidden = true;
  }

  const busy = state === "running" || state === "stopping";
  $("btn-start").disabled = busy;
  $("btn-stop-after").disabled = state !== "running";
  $("btn-stop-now").disabled = !busy;
  $("btn-recover").disabled = busy;
  $("banner-recover").disabled = busy;
  $("btn-recover").classList.toggle("danger", state === "safe-stopped");
}

function onCycle(rec) {
  live.cycles.push(rec);
  if (live.cycles.length > LIVE_CYCLES) live.cycles.shift();
  drawCycles();
  drawCharts();
  refreshCameras(true);
}

async function resync() {
  try {
    const [status, cycles] = await Promise.all([getJSON("/api/status"), getJSON(`/api/cycles?last=${LIVE_CYCLES}`)]);
    live.cycles = cycles;
    applyStatus(status);
    drawCycles();
    drawCharts();
  } catch (e) {
    console.warn("resync", e);
  }
  try {
    const tree = await getJSON("/api/tree");
    const changed = JSON.stringify(tree) !== JSON.stringify(live.tree);
    live.tree = tree;
    if (changed && mode === "live") {
      renderTree(tree);
      paintTree(live.snapshot);
    }
  } catch (e) {
    console.warn("tree", e);
  }
}

function setConnected(ok) {
  live.connected = ok;
  const b = $("conn");
  b.textContent = ok ? "connected" : "disconnected — reconnecting…";
  b.className = `badge ${ok ? "conn-ok" : "conn-lost"}`;
  document.body.classList.toggle("offline", !ok);
}

function connect() {
  if (live.stream) live.stream.close();
  const es = new EventSource(readsNeedToken && token ? `/api/stream?token=${encodeURIComponent(token)}` : "/api/stream");
  live.stream = es;
  es.onopen = () => {
    setConnected(true);
    resync();
  };
  es.onerror = () => {
    setConnected(false);
    // EventSource retries by itself unless the server answered with an error; then we do.
    if (es.readyState === EventSource.CLOSED) setTimeout(() => live.stream === es && connect(), 3000);
  };
  es.addEventListener("tick", (e) => onTick(JSON.parse(e.data)));
  es.addEventListener("cycle", (e) => onCycle(JSON.parse(e.data)));
  es.addEventListener("status", (e) => applyStatus(JSON.parse(e.data)));
}

// ---------------------------------------------------------------- cycles table

function reasonOf(r) {
  return [r.gave_up && `gave up: ${r.gave_up}`, r.message, r.fault && r.fault !== r.message && `fault: ${r.fault}`]
    .filter(Boolean)
    .join(" · ");
}

function drawCycles() {
  const body = $("cycles").tBodies[0];
  body.textContent = "";
  const rows = live.cycles.slice(-50).reverse();
  if (!rows.length) {
    const tr = el("tr", { class: "empty" });
    tr.append(el("td", { colspan: "7", class: "muted" }, "no cycles yet"));
    body.append(tr);
  }
  for (const r of rows) {
    const tr = el("tr");
    const outcome = el("td");
    outcome.append(el("span", { class: `pill o-${String(r.outcome).replace(/\s+/g, "-")}` }, r.outcome));
    const reason = reasonOf(r);
    tr.append(el("td", { class: "num" }, String(r.cycle + 1)), outcome, el("td", { class: "num" }, fmt(r.sim_s)));
    tr.append(el("td", { class: "num" }, fmt(r.wall_s)));
    tr.append(el("td", { class: "num" }, String(r.rough_grabs ?? "")), el("td", { class: "num" }, String(r.singulations ?? "")));
    const td = el("td", { class: "reason", title: reason }, reason);
    tr.append(td);
    body.append(tr);
  }
  $("cycles-title").textContent = live.cycles.length ? `Last cycles (${Math.min(50, live.cycles.length)} of ${live.cycles.length})` : "Last cycles";
}

// ---------------------------------------------------------------- charts (inline SVG)

function svgSize(svg) {
  const r = svg.getBoundingClientRect();
  return [Math.max(120, Math.round(r.width)), Math.max(60, Math.round(r.height))];
}

function emptyChart(svg, text) {
  const [w, h] = svgSize(svg);
  svg.setAttribute("viewBox", `0 0 ${w} ${h}`);
  svg.innerHTML = `<text x="${w / 2}" y="${h / 2}" class="empty" text-anchor="middle">${esc(text)}</text>`;
}

function drawHistogram() {
  const svg = $("chart-hist");
  const xs = live.cycles.map((r) => r.sim_s).filter((x) => typeof x === "number");
  if (!xs.length) return emptyChart(svg, "no cycles yet");
  const [w, h] = svgSize(svg);
  const pad = { l: 24, r: 6, t: 12, b: 18 };
  let lo = Math.floor(Math.min(...xs));
  let hi = Math.ceil(Math.max(...xs));
  if (hi <= lo) hi = lo + 1;
  const nb = Math.max(3, Math.min(12, Math.ceil(Math.sqrt(xs.length)) + 2));
  const width = (hi - lo) / nb;
  const counts = new Array(nb).fill(0);
  for (const x of xs) counts[Math.min(nb - 1, Math.floor((x - lo) / width))]++;
  const top = Math.max(...counts);
  const bw = (w - pad.l - pad.r) / nb;
  const ih = h - pad.t - pad.b;
  let s = `<line class="axis" x1="${pad.l}" y1="${h - pad.b}" x2="${w - pad.r}" y2="${h - pad.b}"/>`;
  counts.forEach((c, i) => {
    const bh = (ih * c) / top;
    const x = pad.l + i * bw;
    const label = `${fmt(lo + i * width)}–${fmt(lo + (i + 1) * width)} s: ${c} cycle${c === 1 ? "" : "s"}`;
    s += `<rect class="bar" x="${x + 1}" y="${h - pad.b - bh}" width="${Math.max(1, bw - 2)}" height="${bh}"><title>${label}</title></rect>`;
    if (c) s += `<text class="val" x="${x + bw / 2}" y="${h - pad.b - bh - 2}" text-anchor="middle">${c}</text>`;
  });
  s += `<text class="tick" x="${pad.l}" y="${h - 4}" text-anchor="start">${lo}</text>`;
  s += `<text class="tick" x="${w - pad.r}" y="${h - 4}" text-anchor="end">${hi} s</text>`;
  s += `<text class="tick" x="${pad.l - 4}" y="${pad.t + 4}" text-anchor="end">${top}</text>`;
  svg.setAttribute("viewBox", `0 0 ${w} ${h}`);
  svg.innerHTML = s;
}

function drawTrend() {
  const svg = $("chart-pprg");
  const pts = live.pprg;
  if (!pts.length) return emptyChart(svg, "no rough grabs yet");
  const [w, h] = svgSize(svg);
  const pad = { l: 24, r: 8, t: 12, b: 18 };
  const x0 = pts[0][0];
  const x1 = Math.max(pts[pts.length - 1][0], x0 + 1);
  const ys = pts.map((p) => p[1]);
  const y1 = Math.max(1, Math.ceil(Math.max(...ys)));
  const X = (x) => pad.l + ((w - pad.l - pad.r) * (x - x0)) / (x1 - x0);
  const Y = (y) => h - pad.b - ((h - pad.t - pad.b) * y) / y1;
  let s = `<line class="axis" x1="${pad.l}" y1="${h - pad.b}" x2="${w - pad.r}" y2="${h - pad.b}"/>`;
  s += `<line class="grid" x1="${pad.l}" y1="${Y(1)}" x2="${w - pad.r}" y2="${Y(1)}"/>`;
  s += `<polyline class="line" points="${pts.map((p) => `${X(p[0])},${Y(p[1])}`).join(" ")}"/>`;
  for (const p of pts) s += `<circle class="dot" cx="${X(p[0])}" cy="${Y(p[1])}" r="2.5"><title>after ${p[0]} cycles: ${fmt(p[1], 2)}</title></circle>`;
  s += `<text class="tick" x="${pad.l - 4}" y="${pad.t + 4}" text-anchor="end">${y1}</text>`;
  s += `<text class="tick" x="${pad.l - 4}" y="${Y(1) + 3}" text-anchor="end">1</text>`;
  s += `<text class="tick" x="${pad.l}" y="${h - 4}">cycle ${x0}</text>`;
  s += `<text class="tick" x="${w - pad.r}" y="${h - 4}" text-anchor="end">${x1}</text>`;
  svg.setAttribute("viewBox", `0 0 ${w} ${h}`);
  svg.innerHTML = s;
}

// Mean seconds per cycle in each stage, over the cycle records held (the counters' totals when
// no record is held, e.g. before /api/cycles answered).
function stageMeans() {
  const sums = {};
  let n = 0;
  for (const r of live.cycles) {
    if (!r.stage_s) continue;
    n++;
    for (const [k, v] of Object.entries(r.stage_s)) sums[k] = (sums[k] || 0) + v;
  }
  if (n) return Object.fromEntries(Object.entries(sums).map(([k, v]) => [k, v / n]));
  const k = live.status && live.status.counters;
  if (k && k.cycles && k.stage_s) return Object.fromEntries(Object.entries(k.stage_s).map(([s, v]) => [s, v / k.cycles]));
  return {};
}

function drawStages() {
  const svg = $("chart-stage");
  const means = stageMeans();
  const rank = (s) => {
    const i = STAGE_ORDER.findIndex((p) => s.startsWith(p));
    return i < 0 ? STAGE_ORDER.length : i;
  };
  const stages = Object.keys(means).sort((a, b) => rank(a) - rank(b) || a.localeCompare(b));
  if (!stages.length) return emptyChart(svg, "no cycles yet");
  const [w] = svgSize(svg);
  const row = 15;
  const h = stages.length * row + 4;
  svg.style.height = `${h}px`;
  const labelW = Math.min(170, Math.max(80, 8 + 6.2 * Math.max(...stages.map((st) => st.length))));
  const top = Math.max(...stages.map((s) => means[s]));
  const bw = w - labelW - 44;
  let s = "";
  stages.forEach((st, i) => {
    const y = 2 + i * row;
    const len = (bw * means[st]) / top;
    s += `<text class="lab" x="${labelW - 6}" y="${y + 11}" text-anchor="end">${esc(st)}</text>`;
    s += `<rect class="bar s${i % 8}" x="${labelW}" y="${y + 2}" width="${Math.max(1, len)}" height="${row - 4}"/>`;
    s += `<text class="val" x="${labelW + len + 4}" y="${y + 11}">${fmt(means[st], 2)}</text>`;
  });
  svg.setAttribute("viewBox", `0 0 ${w} ${h}`);
  svg.innerHTML = s;
}

function drawCharts() {
  drawHistogram();
  drawTrend();
  drawStages();
}

// ---------------------------------------------------------------- cameras

const cameras = ["bin", "tray"].map((name) => ({ name, img: null, ph: null, url: "", busy: false }));

async function refreshCamera(cam) {
  if (cam.busy) return;
  cam.busy = true;
  try {
    const src = `/api/camera/${cam.name}.png?t=${Date.now()}`;
    const r = await fetch(readsNeedToken && token ? `${src}&token=${encodeURIComponent(token)}` : src, {
      cache: "no-store",
      headers: authHeaders(),
    });
    if (r.ok) {
      const url = URL.createObjectURL(await r.blob());
      await new Promise((resolve) => {
        cam.img.onload = cam.img.onerror = resolve;
        cam.img.src = url;
      });
      if (cam.url) URL.revokeObjectURL(cam.url);
      cam.url = url;
      cam.img.dataset.src = src;
      cam.img.hidden = false;
      cam.ph.hidden = true;
    } else if (!cam.url) {
      cam.ph.textContent = r.status === 404 ? "no frame yet" : `camera: HTTP ${r.status}`;
    }
  } catch (e) {
    if (!cam.url) cam.ph.textContent = "camera unavailable";
  } finally {
    cam.busy = false;
  }
}

let cameraTicks = 0;
function refreshCameras(force = false) {
  cameraTicks++;
  const s = live.status;
  const running = s && (s.state === "running" || s.state === "stopping");
  // ~4 frames a second while running; every 5 s otherwise (a frame may appear from a check).
  if (force || (running && !document.hidden) || cameraTicks % 20 === 0) cameras.forEach(refreshCamera);
}

// ---------------------------------------------------------------- controls and the token

function readToken() {
  const m = location.hash.match(/(?:^#|&)token=([^&]*)/);
  if (m) {
    sessionStorage.setItem(TOKEN_KEY, decodeURIComponent(m[1]));
    history.replaceState(null, "", location.pathname + location.search); // keep it out of the address bar
  }
  return sessionStorage.getItem(TOKEN_KEY) || "";
}

function forgetToken() {
  token = "";
  sessionStorage.removeItem(TOKEN_KEY);
}

function showToken() {
  $("token-form").hidden = !!token;
  $("token-ok").hidden = !token;
}

function say(text, bad = false) {
  const m = $("control-msg");
  m.textContent = text;
  m.classList.toggle("bad", bad);
}

async function control(path, body, what) {
  if (!token) {
    say("Enter the operator token (top right) first.", true);
    $("token-input").focus();
    return false;
  }
  try {
    const r = await fetch(path, {
      method: "POST",
      headers: { "Content-Type": "application/json", Authorization: `Bearer ${token}` },
      body: JSON.stringify(body),
    });
    if (r.status === 401 || r.status === 403) {
      forgetToken();
      showToken();
      say(`${what}: the token was ${r.status === 401 ? "missing" : "rejected"}; enter it again.`, true);
      return false;
    }
    if (!r.ok) {
      let detail = "";
      try {
        const j = await r.json();
        detail = typeof j.detail === "string" ? j.detail : JSON.stringify(j.detail ?? j);
      } catch (e) {
        detail = r.statusText;
      }
      say(`${what}: refused (${r.status}) ${detail}`, true);
      return false;
    }
    say(`${what}: sent.`);
    return true;
  } catch (e) {
    say(`${what}: no answer from the cell (${e.message}).`, true);
    return false;
  } finally {
    resync();
  }
}

async function recover() {
  const msg = (live.status && live.status.safe_stop) || "";
  const ok = window.confirm(
    "Recover from the protective stop?\n\n" +
      (msg ? `${msg}\n\n` : "") +
      "Only continue once the cause is cleared and nobody is inside the cell.",
  );
  if (ok) await control("/api/recover", { confirm: true }, "Recover");
}

function setupControls() {
  const n = $("cycles-n");
  const forever = $("cycles-forever");
  forever.addEventListener("change", () => (n.disabled = forever.checked));
  $("btn-start").addEventListener("click", () => {
    const count = forever.checked ? null : Math.round(Number(n.value));
    if (count !== null && !(count >= 1 && count <= 10000)) return say("Cycles: a whole number from 1 to 10000.", true);
    control("/api/start", { cycles: count }, count === null ? "Start (until stopped)" : `Start ${count} cycle${count === 1 ? "" : "s"}`);
  });
  $("btn-stop-after").addEventListener("click", () => control("/api/stop", { mode: "after_cycle" }, "Stop after this cycle"));
  $("btn-stop-now").addEventListener("click", () => control("/api/stop", { mode: "now" }, "Stop now"));
  $("btn-recover").addEventListener("click", recover);
  $("banner-recover").addEventListener("click", recover);
  $("ask-done").addEventListener("click", () => control("/api/operator", { done: true }, "Answer: done"));
  $("ask-cannot").addEventListener("click", () => control("/api/operator", { done: false }, "Answer: cannot"));
  $("token-form").addEventListener("submit", (e) => {
    e.preventDefault();
    const v = $("token-input").value.trim();
    if (!v) return;
    token = v;
    sessionStorage.setItem(TOKEN_KEY, v);
    $("token-input").value = "";
    showToken();
    say("Token set for this browser tab.");
    if (readsNeedToken) connect();
  });
  $("token-forget").addEventListener("click", () => {
    forgetToken();
    showToken();
  });
}

// ---------------------------------------------------------------- replay

async function listRuns() {
  const sel = $("run-select");
  try {
    const runs = await getJSON("/api/runs");
    // What is selected when the list arrives (the operator may have chosen while it loaded).
    const keep = sel.value;
    sel.textContent = "";
    sel.append(el("option", { value: "" }, runs.length ? "run folder…" : "no recorded runs"));
    for (const r of runs) {
      const o = el("option", { value: r.name }, `${r.name} — ${r.cycles} cycles, ${r.ticks} ticks`);
      o.dataset.ticks = r.ticks;
      sel.append(o);
    }
    if (keep) sel.value = keep;
  } catch (e) {
    console.warn("runs", e);
  }
}

function replayTicks(i) {
  const p = Math.floor(i / REPLAY_PAGE);
  const rp = replay;
  if (!rp.pages.has(p)) {
    const url = `/api/runs/${encodeURIComponent(rp.name)}/ticks?start=${p * REPLAY_PAGE}&count=${REPLAY_PAGE}`;
    const page = getJSON(url).catch((e) => {
      rp.pages.delete(p);
      throw e;
    });
    rp.pages.set(p, page);
  }
  return rp.pages.get(p).then((ticks) => ticks[i - p * REPLAY_PAGE]);
}

async function loadReplay() {
  const sel = $("run-select");
  const name = sel.value;
  if (!name) return;
  const total = Number(sel.selectedOptions[0].dataset.ticks || 0);
  $("run-load").disabled = true;
  try {
    const [tree, cycles] = await Promise.all([
      getJSON(`/api/runs/${encodeURIComponent(name)}/tree`),
      getJSON(`/api/runs/${encodeURIComponent(name)}/cycles`).catch(() => []),
    ]);
    stopPlaying();
    replay = { name, tree, total, pages: new Map(), index: 0, cycles, seq: 0, timer: null };
    mode = "replay";
    document.body.classList.add("replaying");
    const badge = $("mode");
    badge.textContent = `REPLAY · ${name}`;
    badge.className = "badge mode-replay";
    $("run-live").hidden = false;
    $("scrub").hidden = false;
    $("replay-strip").hidden = false;
    $("replay-strip").textContent = `REPLAY of ${name} — loading…`;
    const slider = $("r-slider");
    slider.max = Math.max(0, total - 1);
    slider.value = 0;
    renderTree(tree);
    await showReplay(0);
  } catch (e) {
    say(`Replay: ${e.message}`, true);
  } finally {
    $("run-load").disabled = false;
  }
}

async function showReplay(i) {
  if (!replay) return;
  const rp = replay;
  i = Math.max(0, Math.min(i, Math.max(0, rp.total - 1)));
  rp.index = i;
  $("r-slider").value = i;
  const seq = ++rp.seq;
  let t;
  try {
    t = rp.total ? await replayTicks(i) : null;
  } catch (e) {
    $("r-pos").textContent = `tick ${i}: ${e.message}`;
    return;
  }
  if (seq !== rp.seq || replay !== rp || mode !== "replay") return; // a later request won
  if (!t) {
    $("r-pos").textContent = rp.total ? `tick ${i}: not in the log` : "this run has no ticks";
    paintTree({ status: {}, feedback: {}, running: [] });
    return;
  }
  const running = Object.entries(t.status || {}).filter(([, s]) => s === "RUNNING").map(([n]) => n);
  paintTree({ status: t.status, feedback: t.feedback, running });
  const rec = rp.cycles.find((c) => c.cycle === t.cycle);
  const outcome = rec ? ` → ${rec.outcome}` : "";
  $("r-pos").textContent = `tick ${t.tick} (${i + 1}/${rp.total}) · cycle ${t.cycle + 1}${outcome} · ${fmt(t.time_s, 2)} s`;
  $("replay-strip").textContent = `REPLAY ${rp.name} · tick ${t.tick} · cycle ${t.cycle + 1}${outcome} · ${fmt(t.time_s, 2)} s`;
  $("replay-strip").title = "The tree shows the recorded run; the cameras, counters and table stay live.";
  if (i + 1 < rp.total && (i + 1) % REPLAY_PAGE === 0) replayTicks(i + 1).catch(() => {}); // prefetch
}

function stopPlaying() {
  if (replay && replay.timer) {
    clearInterval(replay.timer);
    replay.timer = null;
  }
  $("r-play").textContent = "▶";
}

function togglePlay() {
  if (!replay) return;
  if (replay.timer) return stopPlaying();
  $("r-play").textContent = "❚❚";
  let busy = false;
  replay.timer = setInterval(async () => {
    if (busy) return;
    if (replay.index + 1 >= replay.total) return stopPlaying();
    busy = true;
    await showReplay(replay.index + 1);
    busy = false;
  }, 50);
}

function backToLive() {
  stopPlaying();
  replay = null;
  mode = "live";
  document.body.classList.remove("replaying");
  $("mode").textContent = "LIVE";
  $("mode").className = "badge mode-live";
  $("run-live").hidden = true;
  $("scrub").hidden = true;
  $("replay-strip").hidden = true;
  if (live.tree) {
    renderTree(live.tree);
    paintTree(live.snapshot);
  }
}

function setupReplay() {
  $("run-refresh").addEventListener("click", listRuns);
  $("run-select").addEventListener("focus", listRuns);
  $("run-load").addEventListener("click", loadReplay);
  $("run-live").addEventListener("click", backToLive);
  $("r-slider").addEventListener("input", (e) => {
    stopPlaying();
    showReplay(Number(e.target.value));
  });
  $("r-first").addEventListener("click", () => (stopPlaying(), showReplay(0)));
  $("r-prev").addEventListener("click", () => replay && (stopPlaying(), showReplay(replay.index - 1)));
  $("r-next").addEventListener("click", () => replay && (stopPlaying(), showReplay(replay.index + 1)));
  $("r-last").addEventListener("click", () => replay && (stopPlaying(), showReplay(replay.total - 1)));
  $("r-play").addEventListener("click", togglePlay);
}

// ---------------------------------------------------------------- start

async function start() {
  token = readToken();
  showToken();
  for (const cam of cameras) {
    cam.img = $(`cam-${cam.name}`);
    cam.ph = $(`ph-${cam.name}`);
  }
  setupTooltip();
  setupControls();
  setupReplay();
  applyStatus({ state: "idle", counters: {} });
  $("state").textContent = "…";
  drawCycles();
  // The tree, once: retry until the server answers.
  for (let wait = 500; !live.tree; wait = Math.min(5000, wait * 2)) {
    try {
      live.tree = await getJSON("/api/tree");
    } catch (e) {
      setConnected(false);
      await new Promise((r) => setTimeout(r, wait));
    }
  }
  if (mode === "live") {
    renderTree(live.tree);
    paintTree(live.snapshot);
  }
  connect();
  listRuns();
  refreshCameras(true);
  setInterval(refreshCameras, 250);
  window.addEventListener("resize", drawCharts);
}

window.station = { live, get mode() { return mode; } }; // for the browser test and the console
start();
