// The chosen maneuver's series, the paper's Figs. 3-4 as they evolve: C(k); each agent's
// c_i(k); M̄_i(k) (solid) and M_i(k) (dots); P_i(k). The moment of lateral_go is a line.

import { seriesColour } from "./palette.js";

const PANELS = [
  { key: "C", label: "C(k)" },
  { key: "c", label: "c_i(k)" },
  { key: "Mbar", label: "M̄_i(k) line, M_i(k) dots", dots: "M", range: [0, 1] },
  { key: "P", label: "P_i(k)", range: [0, 1] },
];

// The canvas at the screen's pixel ratio, cleared: its context and size in CSS pixels.
function cleared(canvas) {
  const ratio = window.devicePixelRatio || 1;
  const w = canvas.clientWidth;
  const h = canvas.clientHeight;
  canvas.width = Math.round(w * ratio);
  canvas.height = Math.round(h * ratio);
  const ctx = canvas.getContext("2d");
  ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
  ctx.fillStyle = "#111418";
  ctx.fillRect(0, 0, w, h);
  ctx.font = "12px system-ui";
  return { ctx, w, h };
}

export function paintSeries(canvas, series, agents) {
  const { ctx, w, h } = cleared(canvas);
  if (!series || !series.t.length) {
    ctx.fillStyle = "#9aa3ad";
    ctx.fillText("no tick of this maneuver yet", 10, 20);
    return;
  }
  const tMax = Math.max(series.t[series.t.length - 1], 1);
  const panelH = h / PANELS.length;
  PANELS.forEach((panel, i) => {
    const top = i * panelH + 14;
    const bottom = (i + 1) * panelH - 12;
    const lines = panel.key === "C" ? { C: series.C } : series[panel.key];
    const values = Object.values(lines).flat().filter((v) => v !== undefined && Number.isFinite(v));
    let [lo, hi] = panel.range || [Math.min(0, ...values), Math.max(...values, 1e-9)];
    if (hi - lo < 1e-9) hi = lo + 1;
    const px = (t) => 40 + (t / tMax) * (w - 50);
    const py = (v) => bottom - ((v - lo) / (hi - lo)) * (bottom - top);
    ctx.strokeStyle = "#39414b";
    ctx.strokeRect(40, top, w - 50, bottom - top);
    ctx.fillStyle = "#e8eaed";
    ctx.fillText(panel.label, 44, top - 2);
    ctx.fillStyle = "#9aa3ad";
    ctx.fillText(formatTick(hi), 2, top + 10);
    ctx.fillText(formatTick(lo), 2, bottom);
    if (series.lateral_go_t !== null) {
      ctx.strokeStyle = "#009e73";
      ctx.beginPath();
      ctx.moveTo(px(series.lateral_go_t), top);
      ctx.lineTo(px(series.lateral_go_t), bottom);
      ctx.stroke();
    }
    const names = panel.key === "C" ? ["C"] : agents.filter((a) => a in lines);
    names.forEach((name) => {
      const colour = panel.key === "C" ? "#e8eaed" : seriesColour(agents.indexOf(name));
      line(ctx, series.t, lines[name], px, py, colour);
      if (panel.dots && series[panel.dots][name]) dots(ctx, series.t, series[panel.dots][name], px, py, colour);
    });
    if (panel.key === "c") legend(ctx, names, agents, w - 10, top - 2);
  });
  ctx.fillStyle = "#9aa3ad";
  ctx.fillText(`t - t0 [s], 0 … ${tMax.toFixed(1)}`, 44, h - 1);
}

// C(k) of every region of road over time, a line a region (the SP's global cost where
// it is one: docs/service.md, "Regions of road").
export function paintRegions(canvas, regions) {
  const { ctx, w, h } = cleared(canvas);
  const names = Object.keys(regions);
  if (!names.length) {
    ctx.fillStyle = "#9aa3ad";
    ctx.fillText("no maneuver reads a region's C yet", 10, 20);
    return;
  }
  const top = 16;
  const bottom = h - 16;
  const tMax = Math.max(...names.map((n) => regions[n].t[regions[n].t.length - 1]), 1);
  const values = names.flatMap((n) => regions[n].C).filter(Number.isFinite);
  let [lo, hi] = [Math.min(0, ...values), Math.max(...values, 1e-9)];
  if (hi - lo < 1e-9) hi = lo + 1;
  const px = (t) => 40 + (t / tMax) * (w - 50);
  const py = (v) => bottom - ((v - lo) / (hi - lo)) * (bottom - top);
  ctx.strokeStyle = "#39414b";
  ctx.strokeRect(40, top, w - 50, bottom - top);
  ctx.fillStyle = "#e8eaed";
  ctx.fillText("C(k) per region", 44, top - 2);
  ctx.fillStyle = "#9aa3ad";
  ctx.fillText(formatTick(hi), 2, top + 10);
  ctx.fillText(formatTick(lo), 2, bottom);
  names.forEach((name, i) => line(ctx, regions[name].t, regions[name].C, px, py, seriesColour(i)));
  legend(ctx, names, names, w - 10, top - 2);
  ctx.fillStyle = "#9aa3ad";
  ctx.fillText(`t [s], 0 … ${tMax.toFixed(1)}`, 44, h - 1);
}

// The agents' names, right-aligned above the c_i panel, in order; those with no room left
// beside the panel's title are left out.
function legend(ctx, names, agents, right, y) {
  const widths = names.map((name) => ctx.measureText(name).width);
  let shown = names.length;
  while (shown > 0 && widths.slice(0, shown).reduce((a, b) => a + b + 10, 0) > right - 110) shown -= 1;
  let x = right - widths.slice(0, shown).reduce((a, b) => a + b + 10, -10);
  names.slice(0, shown).forEach((name, i) => {
    ctx.fillStyle = seriesColour(agents.indexOf(name));
    ctx.fillText(name, x, y);
    x += widths[i] + 10;
  });
}

function line(ctx, ts, vs, px, py, colour) {
  ctx.strokeStyle = colour;
  ctx.lineWidth = 1.5;
  ctx.beginPath();
  let drawing = false;
  ts.forEach((t, i) => {
    const v = vs[i];
    if (v === undefined || !Number.isFinite(v)) { drawing = false; return; }
    if (drawing) ctx.lineTo(px(t), py(v)); else ctx.moveTo(px(t), py(v));
    drawing = true;
  });
  ctx.stroke();
}

function dots(ctx, ts, vs, px, py, colour) {
  ctx.fillStyle = colour;
  ts.forEach((t, i) => {
    if (vs[i] !== undefined && Number.isFinite(vs[i])) ctx.fillRect(px(t) - 1, py(vs[i]) - 1, 2, 2);
  });
}

function formatTick(v) {
  if (v !== 0 && Math.abs(v) < 0.01) return v.toExponential(1);
  return Math.abs(v) >= 100 ? v.toFixed(0) : v.toFixed(2);
}
