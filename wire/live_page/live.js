// The live view: the stream of the SP (mode "live": the token asked once, kept in this
// tab's memory, sent in the WebSocket's subprotocol and the Authorization header, never
// in a URL), or a finished run's frames (mode "replay", served by `ccc view`).
// window.liveView exposes what is drawn, for tests and the benchmark.

import { RoadModel, regionSeriesOf, seriesOf } from "./model.js";
import { RoadView } from "./road.js";
import { paintRegions, paintSeries } from "./series.js";
import { ROLE_COLOURS, probabilityColour } from "./palette.js";
import { Replay } from "./replay.js";

const $ = (id) => document.getElementById(id);
const mode = document.body.dataset.mode;
const MONEY_EVERY_MS = 5000;
const PAINT_DELAYS = 2000; // tick-to-paint samples kept

let model = new RoadModel();
const view = new RoadView($("road"));
let chosen = null;
let token = null;
let seriesVersion = -1;
let replay = null;
let follow = false;
const stats = { paints: 0, total: 0, fps: 0, delays_ms: [], painted: [] };
let pendingTicks = [];

// -- painting ---------------------------------------------------------------------------

function paint() {
  view.paint(model, chosen);
  const now = performance.now();
  for (const t of pendingTicks) {
    stats.delays_ms.push(now - t.received_ms);
    stats.painted.push({ maneuver_id: t.maneuver_id, k: t.k, painted_epoch_ms: performance.timeOrigin + now });
  }
  if (stats.delays_ms.length > PAINT_DELAYS) stats.delays_ms.splice(0, stats.delays_ms.length - PAINT_DELAYS);
  if (stats.painted.length > PAINT_DELAYS) stats.painted.splice(0, stats.painted.length - PAINT_DELAYS);
  pendingTicks = [];
  stats.paints += 1;
  stats.total += 1;
  if (follow && chosen) focusChosen(false);
  if (model.version !== seriesVersion) {
    seriesVersion = model.version;
    showManeuvers();
    showHealth();
    const m = model.maneuvers.get(chosen);
    paintSeries($("series"), m ? seriesOf(m.ticks) : null, m ? agentsOf(m) : []);
    paintRegions($("regions"), regionSeriesOf(model.regions));
    showGo(m);
  }
}

function loop() {
  if (replay) replay.step(performance.now());
  paint();
  requestAnimationFrame(loop);
}

setInterval(() => {
  stats.fps = stats.paints;
  stats.paints = 0;
}, 1000);

function agentsOf(m) {
  const names = new Set();
  for (const r of m.ticks) if (r.assessment) for (const v of Object.keys(r.assessment.agents)) names.add(v);
  return [...names].sort();
}

// Centre the road on the chosen maneuver's participants (fit: zoom to them as well).
function focusChosen(fit) {
  const m = model.maneuvers.get(chosen);
  if (!m) return;
  const xs = m.participants.map((v) => model.vehicles.get(v)).filter((v) => v && v.state).map((v) => v.state.x_m);
  if (!xs.length) return;
  if (fit) view.focus(xs);
  else view.centreX_m = (Math.min(...xs) + Math.max(...xs)) / 2;
}

// -- the side panel ---------------------------------------------------------------------

function showManeuvers() {
  const select = $("maneuver");
  const ids = [...model.maneuvers.keys()].sort();
  if (!chosen && ids.length) choose(ids[0]);
  if (select.options.length !== ids.length) {
    select.replaceChildren(...ids.map((id) => new Option(id, id, false, id === chosen)));
  }
  for (const option of select.options) {
    const record = model.latest(option.value);
    const m = model.maneuvers.get(option.value);
    option.textContent = `${option.value} · ${record ? record.phase : "-"}${m && m.ended ? " (" + m.ended + ")" : ""}`;
  }
  select.value = chosen || "";
  const m = model.maneuvers.get(chosen);
  const record = model.latest(chosen);
  $("maneuver-info").textContent = m && record
    ? `C = ${m.cav_id} · U = ${m.obstacle_id || "lane end"} · pair ${pairText(record.pair)} · k ${record.k} · t_k ${record.time_s.toFixed(2)} s · C(k) ${record.costs_in_force.global_cost.toFixed(3)}${tickHealth(m.health)}`
    : "";
}

function tickHealth(health) {
  if (!health) return "";
  const overran = health.overran ? " · OVERRAN" : "";
  return ` · late ${health.lateness_ms.toFixed(1)} ms, took ${health.duration_ms.toFixed(1)} ms${overran}`;
}

function pairText(pair) {
  if (!pair) return "none";
  return `(${pair.front_id || "0"}, ${pair.rear_id || "M+1"})`;
}

function showGo(m) {
  const banner = $("go-banner");
  const record = m ? m.ticks.find((r) => r.lateral_go) : null;
  banner.hidden = !record;
  if (record) banner.textContent = `lateral_go at t = ${(record.time_s - m.ticks[0].time_s).toFixed(1)} s (k = ${record.k})`;
}

function showHealth() {
  const h = model.health;
  if (!h) return;
  $("h-rate").textContent = h.ticks_per_s.toFixed(1);
  $("h-late").textContent = h.lateness_p99_ms === null ? "-" : `≤ ${h.lateness_p99_ms.toFixed(1)} ms`;
  $("h-overruns").textContent = h.overruns;
  $("h-lost").textContent = h.lost_vehicles;
  $("h-replicas").textContent = h.replicas;
  $("h-viewers").textContent = h.viewers;
}

export function showMoney(money) {
  const rows = money.trips.map((t) => row([`${t.period_id} (${t.status})`, t.committed_tokens, t.forfeited_tokens, t.refunded_tokens]));
  const body = $("money").tBodies[0];
  body.replaceChildren(...rows, row(["all", money.committed_tokens, money.forfeited_tokens, money.refunded_tokens], true));
}

function row(cells, bold = false) {
  const tr = document.createElement("tr");
  for (const c of cells) {
    const td = document.createElement("td");
    td.textContent = String(c);
    if (bold) td.style.fontWeight = "bold";
    tr.append(td);
  }
  return tr;
}

function showLegend() {
  const items = view.colourBy === "role"
    ? Object.entries(ROLE_COLOURS).map(([name, colour]) => [name.replace("_", " "), colour])
    : [["P = 0", probabilityColour(0)], ["0.5", probabilityColour(0.5)], ["P = 1", probabilityColour(1)], ["CAV", ROLE_COLOURS.merging], ["U / truck", ROLE_COLOURS.obstacle]];
  $("legend").replaceChildren(...items.flatMap(([name, colour]) => {
    const swatch = document.createElement("i");
    swatch.style.background = colour;
    return [swatch, document.createTextNode(name)];
  }));
}

function choose(id) {
  chosen = id;
  seriesVersion = -1;
  if (mode === "live" && token) loadTicks(id);
}

// -- the live source --------------------------------------------------------------------

function status(text) { $("status").textContent = text; }

function signIn(message = "") {
  $("signin-error").textContent = message;
  const dialog = $("signin");
  if (!dialog.open) dialog.showModal();
  $("token").focus();
}

$("signin-form").addEventListener("submit", () => {
  token = $("token").value.trim();
  $("token").value = "";
  if (token) connect();
});

function authorized(path) {
  return fetch(path, { headers: { Authorization: `Bearer ${token}` } }).then((r) => {
    if (r.status === 401 || r.status === 403) throw new Error("refused");
    if (!r.ok) throw new Error(`status ${r.status}`);
    return r.json();
  });
}

function connect() {
  const scheme = location.protocol === "https:" ? "wss" : "ws";
  const socket = new WebSocket(`${scheme}://${location.host}/v1/live/stream`, ["bearer", token]);
  status("connecting");
  let admitted = false;
  socket.onmessage = (event) => {
    const frame = JSON.parse(event.data);
    if (!admitted) { // the first frame (the road) comes only to the operator or an auditor
      admitted = true;
      status("live");
      refreshMoney();
      loadManeuvers();
    }
    const received = performance.now();
    model.apply(frame, received);
    if (frame.type === "tick") pendingTicks.push({ maneuver_id: frame.maneuver_id, k: frame.record.k, received_ms: received });
  };
  socket.onclose = (event) => {
    if (event.code === 4401) {
      token = null;
      status("signed out");
      signIn("That token was refused: the operator's or an auditor's token is needed.");
      return;
    }
    status(event.code === 4408 ? "dropped: this view fell behind (reconnecting)" : "disconnected (reconnecting)");
    setTimeout(() => token && connect(), 2000);
  };
}

// The maneuvers the SP knows already (the stream brings their next ticks).
async function loadManeuvers() {
  try {
    const page = await authorized("/v1/live/maneuvers?limit=100");
    for (const m of page.items) model.know(m);
    if (!chosen && page.items.length) choose(page.items[0].maneuver_id);
  } catch (error) {
    // signed out meanwhile: the stream's close says why
  }
}

function refreshMoney() {
  if (!token) return;
  authorized("/v1/live/money").then(showMoney).catch(() => {});
}

setInterval(() => mode === "live" && refreshMoney(), MONEY_EVERY_MS);

// The chosen maneuver's stored ticks, from its first (the stream brings the next ones).
async function loadTicks(id) {
  let after = -1;
  const stored = [];
  try {
    while (after !== null && stored.length < 20000) {
      const page = await authorized(`/v1/maneuvers/${encodeURIComponent(id)}/ticks?after_k=${after}&limit=500`);
      stored.push(...page.items.map((t) => t.record));
      after = page.next_after;
    }
  } catch (error) {
    return;
  }
  const m = model.maneuvers.get(id);
  if (!m) return;
  const byK = new Map(stored.map((r) => [r.k, r]));
  for (const r of m.ticks) byK.set(r.k, r);
  m.ticks = [...byK.values()].sort((a, b) => a.k - b.k);
  model.version += 1;
}

// -- keyboard and mouse -----------------------------------------------------------------

const KEYS = {
  ArrowLeft: () => view.pan(80),
  ArrowRight: () => view.pan(-80),
  "+": () => view.zoom(1.25),
  "=": () => view.zoom(1.25),
  "-": () => view.zoom(0.8),
  0: () => { follow = false; view.fitAll(model); },
  f: () => { follow = !follow; if (follow) focusChosen(true); },
  r: () => { view.colourBy = view.colourBy === "role" ? "compliance" : "role"; showLegend(); },
  n: () => cycle(1),
  p: () => cycle(-1),
  " ": () => replay && replay.toggle(),
  "[": () => replay && replay.faster(0.5),
  "]": () => replay && replay.faster(2),
  ",": () => replay && replay.stepBy(-1),
  ".": () => replay && replay.stepBy(1),
};

function cycle(by) {
  const ids = [...model.maneuvers.keys()].sort();
  if (!ids.length) return;
  const at = Math.max(0, ids.indexOf(chosen));
  choose(ids[(at + by + ids.length) % ids.length]);
}

document.addEventListener("keydown", (event) => {
  const target = event.target;
  if (target instanceof HTMLInputElement && target.type !== "range") return;
  if (target instanceof HTMLSelectElement && event.key.startsWith("Arrow")) return;
  const action = KEYS[event.key];
  if (!action) return;
  event.preventDefault();
  action();
  seriesVersion = -1;
});

$("maneuver").addEventListener("change", (event) => choose(event.target.value));
let dragging = null;
$("road").addEventListener("mousedown", (event) => { dragging = event.clientX; });
window.addEventListener("mouseup", () => { dragging = null; });
window.addEventListener("mousemove", (event) => {
  if (dragging === null) return;
  view.pan(event.clientX - dragging);
  dragging = event.clientX;
});
$("road").addEventListener("wheel", (event) => {
  event.preventDefault();
  view.zoom(event.deltaY < 0 ? 1.2 : 1 / 1.2, event.offsetX);
}, { passive: false });

// -- start ------------------------------------------------------------------------------

window.liveView = {
  mode,
  stats,
  drawn: () => view.drawn,
  model: () => model,
  chosen: () => chosen,
  choose,
  series: () => { const m = model.maneuvers.get(chosen); return m ? seriesOf(m.ticks) : null; },
  regions: () => regionSeriesOf(model.regions),
  replay: () => (replay ? replay.state() : null),
  seek: (index) => replay && replay.seek(index),
};

showLegend();
if (mode === "replay") {
  $("mode-name").textContent = "replay";
  $("replay").hidden = false;
  replay = new Replay({
    slider: $("slider"), when: $("when"), play: $("play"), speed: $("speed"),
    reset: () => { model = new RoadModel(); seriesVersion = -1; return model; },
    model: () => model,
    chosen: () => chosen,
    status,
  });
  $("slower").addEventListener("click", () => replay.faster(0.5));
  $("faster").addEventListener("click", () => replay.faster(2));
  replay.load("/replay/live.jsonl").then(() => fetch("/replay/money.json")).then((r) => (r.ok ? r.json() : null)).then((money) => money && showMoney(money));
} else {
  signIn();
}
requestAnimationFrame(loop);
