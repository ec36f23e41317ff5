// The road on a canvas: its lanes, the lane drop or on-ramp, every vehicle where its state
// puts it, the chosen maneuver's references and C's lateral path. The lateral axis is
// drawn at least MIN_LANE_PX a lane, whatever the zoom, so that a whole road stays legible.

import { KIND_SHAPES, ROLE_COLOURS, probabilityColour } from "./palette.js";
import { referenceX } from "./model.js";

const MIN_LANE_PX = 28;
const LENGTH_M = { CAV: 4.5, HDV: 4.5, obstacle: 12, RSU: 1 };

export class RoadView {
  constructor(canvas) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.centreX_m = 0;
    this.scale = 2; // px per metre along the road
    this.fitted = false;
    this.colourBy = "compliance"; // or "role"
    this.drawn = [];
  }

  resize() {
    const ratio = window.devicePixelRatio || 1;
    const { clientWidth: w, clientHeight: h } = this.canvas;
    if (this.canvas.width !== Math.round(w * ratio) || this.canvas.height !== Math.round(h * ratio)) {
      this.canvas.width = Math.round(w * ratio);
      this.canvas.height = Math.round(h * ratio);
    }
    this.ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
    return [w, h];
  }

  extent(model) {
    let lo = Infinity;
    let hi = -Infinity;
    for (const v of model.vehicles.values()) {
      if (!v.state) continue;
      lo = Math.min(lo, v.state.x_m);
      hi = Math.max(hi, v.state.x_m);
    }
    if (model.road) {
      lo = Math.min(lo, model.road.x_from_m);
      hi = Math.max(hi, model.road.x_to_m);
    }
    return Number.isFinite(lo) ? [lo, hi] : [0, 500];
  }

  fitAll(model) {
    const [lo, hi] = this.extent(model);
    this.centreX_m = (lo + hi) / 2;
    this.scale = Math.max(0.05, (this.canvas.clientWidth - 40) / Math.max(hi - lo, 10));
    this.fitted = true;
  }

  focus(xs) {
    if (!xs.length) return;
    const lo = Math.min(...xs) - 40;
    const hi = Math.max(...xs) + 40;
    this.centreX_m = (lo + hi) / 2;
    this.scale = Math.min(40, (this.canvas.clientWidth - 40) / (hi - lo));
  }

  pan(dx_px) { this.centreX_m -= dx_px / this.scale; }

  zoom(factor, atX_px = this.canvas.clientWidth / 2) {
    const worldX = this.toWorldX(atX_px);
    this.scale = Math.max(0.02, Math.min(80, this.scale * factor));
    this.centreX_m = worldX - (atX_px - this.canvas.clientWidth / 2) / this.scale;
  }

  toWorldX(px) { return this.centreX_m + (px - this.canvas.clientWidth / 2) / this.scale; }

  geometry(model) {
    const lane = model.road ? model.road.lane_width_m : 4;
    const lanes = model.road ? model.road.lanes : 2;
    const laneScale = Math.max(this.scale, MIN_LANE_PX / lane);
    const h = this.canvas.clientHeight;
    const w = this.canvas.clientWidth;
    return {
      lane, lanes, laneScale,
      px: (x) => w / 2 + (x - this.centreX_m) * this.scale,
      py: (y) => h / 2 - (y - (lanes - 1) * lane / 2) * laneScale,
    };
  }

  paint(model, chosen) {
    const [w, h] = this.resize();
    if (!this.fitted && model.vehicles.size) this.fitAll(model);
    const ctx = this.ctx;
    const g = this.geometry(model);
    ctx.fillStyle = "#111418";
    ctx.fillRect(0, 0, w, h);
    this.paintLanes(ctx, g, model, w);
    const roles = model.roles(chosen);
    const probabilities = model.probabilities();
    if (chosen) this.paintReferences(ctx, g, model, chosen);
    this.drawn = [];
    for (const [id, v] of model.vehicles) {
      if (!v.state || v.station_type === "RSU") continue;
      const colour = this.colourOf(id, v, roles, probabilities);
      this.paintVehicle(ctx, g, v, colour, roles.get(id));
      this.drawn.push({ id, x_m: v.state.x_m, y_m: v.state.y_m, px: g.px(v.state.x_m), py: g.py(v.state.y_m), colour, role: roles.get(id) || null });
    }
    this.paintScale(ctx, w, h);
  }

  colourOf(id, v, roles, probabilities) {
    if (this.colourBy === "role") return ROLE_COLOURS[roles.get(id) || "other"];
    if (v.station_type === "obstacle") return ROLE_COLOURS.obstacle;
    if (v.station_type === "CAV") return ROLE_COLOURS.merging;
    return probabilityColour(probabilities.has(id) ? probabilities.get(id) : v.proclivity);
  }

  paintLanes(ctx, g, model, w) {
    const { lane, lanes } = g;
    ctx.fillStyle = "#2b2f36";
    ctx.fillRect(0, g.py((lanes - 0.5) * lane), w, (lanes * lane) * g.laneScale);
    for (const f of (model.road && model.road.features) || []) {
      const x0 = g.px(f.x_from_m);
      const x1 = g.px(f.x_to_m);
      const top = g.py((f.lane + 0.5) * lane);
      ctx.fillStyle = f.kind === "on_ramp" ? "#3a3220" : "#3b2323";
      ctx.fillRect(x0, top, x1 - x0, lane * g.laneScale);
      ctx.fillStyle = "#9aa3ad";
      ctx.font = "12px system-ui";
      ctx.fillText(f.kind.replace("_", " "), Math.max(4, x0 + 2), top - 3);
    }
    ctx.strokeStyle = "#c8ccd2";
    ctx.setLineDash([]);
    ctx.lineWidth = 1.5;
    for (const edge of [-0.5, lanes - 0.5]) {
      ctx.beginPath();
      ctx.moveTo(0, g.py(edge * lane));
      ctx.lineTo(w, g.py(edge * lane));
      ctx.stroke();
    }
    ctx.setLineDash([8, 10]);
    ctx.lineWidth = 1;
    for (let i = 0; i < lanes - 1; i += 1) {
      ctx.beginPath();
      ctx.moveTo(0, g.py((i + 0.5) * lane));
      ctx.lineTo(w, g.py((i + 0.5) * lane));
      ctx.stroke();
    }
    ctx.setLineDash([]);
  }

  paintVehicle(ctx, g, v, colour, role) {
    const s = v.state;
    const lengthPx = Math.max((LENGTH_M[v.station_type] || 4.5) * this.scale, 6);
    // as wide as a car is (about 1.8 m), never wider than half its long side when zoomed out
    const widthPx = Math.max(Math.min(1.8 * g.laneScale, lengthPx * 0.6), 5);
    const x = g.px(s.x_m);
    const y = g.py(s.y_m);
    ctx.save();
    ctx.translate(x, y);
    ctx.rotate(-s.heading_rad * (g.laneScale / this.scale));
    ctx.fillStyle = colour;
    ctx.fillRect(-lengthPx / 2, -widthPx / 2, lengthPx, widthPx);
    ctx.strokeStyle = KIND_SHAPES[v.station_type] === "cav" ? "#ffffff" : "#000000";
    ctx.lineWidth = role === "merging" || role === "front" || role === "rear" ? 2 : 1;
    ctx.strokeRect(-lengthPx / 2, -widthPx / 2, lengthPx, widthPx);
    ctx.restore();
  }

  paintReferences(ctx, g, model, chosen) {
    const m = model.maneuvers.get(chosen);
    const record = model.latest(chosen);
    if (!m || !record) return;
    ctx.strokeStyle = "#f0e442";
    ctx.setLineDash([4, 3]);
    ctx.lineWidth = 1.5;
    for (const [id, ref] of Object.entries(record.references)) {
      const v = model.vehicles.get(id);
      if (!v || !v.state) continue;
      const end = ref.start_s + ref.step_s * ref.accel_mps2.length;
      const xs = [referenceX(ref, record.time_s), referenceX(ref, end)];
      const y = g.py(v.state.y_m);
      ctx.beginPath();
      ctx.moveTo(g.px(xs[0]), y);
      ctx.lineTo(g.px(xs[1]), y);
      ctx.stroke();
      ctx.beginPath();
      ctx.arc(g.px(xs[0]), y, 3, 0, 2 * Math.PI);
      ctx.stroke();
    }
    ctx.setLineDash([]);
    if (record.lateral) {
      ctx.strokeStyle = "#d55e00";
      ctx.lineWidth = 2;
      ctx.beginPath();
      record.lateral.states.forEach(([x, y], i) => (i ? ctx.lineTo(g.px(x), g.py(y)) : ctx.moveTo(g.px(x), g.py(y))));
      ctx.stroke();
    }
  }

  paintScale(ctx, w, h) {
    const metres = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000, 2000, 5000].find((m) => m * this.scale >= 60) || 5000;
    ctx.fillStyle = "#e8eaed";
    ctx.fillRect(w - 20 - metres * this.scale, h - 18, metres * this.scale, 3);
    ctx.font = "12px system-ui";
    ctx.fillText(`${metres} m`, w - 20 - metres * this.scale, h - 24);
  }
}
