// The road as the frames of the live stream (or of a replay file) tell it: the road's
// lanes, every vehicle's latest state, each maneuver's ticks, the service's health.
// One model for both sources: the live stream applies frames as they come; the replay
// rebuilds the model at the time it is asked for.

export const MAX_TICKS = 5000; // ticks kept per maneuver (the oldest forgotten first)
export const MAX_MANEUVERS = 200; // maneuvers kept (the oldest ended ones forgotten first)

export class RoadModel {
  constructor() {
    this.road = null;
    this.vehicles = new Map(); // id -> {station_type, proclivity, state}
    this.maneuvers = new Map(); // id -> {cav_id, obstacle_id, participants, ticks, ended}
    this.health = null;
    this.time_s = 0;
    this.version = 0; // bumped on every change: the painter redraws what changed
    this.lastTick = null; // {maneuver_id, k, received_ms}
    this.regions = new Map(); // region id -> Map(t_k -> C(k) in force), from the ticks
  }

  apply(frame, received_ms = performance.now()) {
    switch (frame.type) {
      case "road": this.road = frame; break;
      case "vehicles": this.applyVehicles(frame); break;
      case "tick": this.applyTick(frame, received_ms); break;
      case "ended": this.applyEnded(frame); break;
      case "health": this.health = frame; break;
      default: return;
    }
    this.version += 1;
  }

  applyVehicles(frame) {
    const seen = new Set();
    for (const v of frame.vehicles) {
      seen.add(v.station_id);
      const known = this.vehicles.get(v.station_id);
      const state = { time_s: v.time_s, x_m: v.x_m, y_m: v.y_m, heading_rad: v.heading_rad, speed_mps: v.speed_mps };
      if (known && known.state && known.state.time_s > v.time_s) continue; // a tick told newer
      this.vehicles.set(v.station_id, { station_type: v.station_type, proclivity: v.proclivity, state });
    }
    for (const id of this.vehicles.keys()) if (!seen.has(id)) this.vehicles.delete(id);
    this.time_s = Math.max(this.time_s, frame.time_s);
  }

  applyTick(frame, received_ms) {
    let m = this.maneuvers.get(frame.maneuver_id);
    if (!m) {
      m = { ticks: [], ended: null };
      this.maneuvers.set(frame.maneuver_id, m);
      this.forget();
    }
    m.cav_id = frame.cav_id;
    m.obstacle_id = frame.obstacle_id;
    m.participants = frame.participants;
    const last = m.ticks[m.ticks.length - 1];
    if (last && last.k >= frame.record.k) return; // never backwards
    m.ticks.push(frame.record);
    if (m.ticks.length > MAX_TICKS) m.ticks.shift();
    m.states = frame.states; // where the latest tick put its participants
    m.health = frame.health; // a wall tick's lateness, duration, overrun (null: not known here)
    for (const [id, state] of Object.entries(frame.states)) {
      const known = this.vehicles.get(id);
      if (known && known.state && known.state.time_s > state.time_s) continue;
      const kind = frame.cav_id === id ? "CAV" : frame.obstacle_id === id ? "obstacle" : "HDV";
      this.vehicles.set(id, { station_type: known ? known.station_type : kind, proclivity: known ? known.proclivity : 1, state });
    }
    this.time_s = Math.max(this.time_s, frame.record.time_s);
    this.lastTick = { maneuver_id: frame.maneuver_id, k: frame.record.k, received_ms };
    this.applyRegion(frame.record);
  }

  // A tick of a maneuver that reads its region's C: the region's C(k) at t_k (every
  // maneuver ticked there at t_k reads the same one).
  applyRegion(record) {
    if (!record.region_id) return;
    let series = this.regions.get(record.region_id);
    if (!series) this.regions.set(record.region_id, (series = new Map()));
    series.set(record.time_s, record.costs_in_force.global_cost);
    if (series.size > MAX_TICKS) series.delete(series.keys().next().value);
  }

  // A maneuver as the maneuvers' list has it (its ticks are read or streamed apart).
  know(summary) {
    if (this.maneuvers.has(summary.maneuver_id)) return;
    this.maneuvers.set(summary.maneuver_id, {
      cav_id: summary.cav_id, obstacle_id: summary.obstacle_id, participants: summary.participants,
      ticks: [], ended: summary.ended_reason,
    });
    this.version += 1;
  }

  // Past MAX_MANEUVERS, the oldest that ended (a map keeps the order they came in).
  forget() {
    for (const [id, m] of this.maneuvers) {
      if (this.maneuvers.size <= MAX_MANEUVERS) return;
      const last = m.ticks[m.ticks.length - 1];
      if (m.ended || (last && (last.phase === "completed" || last.phase === "failed"))) this.maneuvers.delete(id);
    }
  }

  applyEnded(frame) {
    const m = this.maneuvers.get(frame.maneuver_id);
    if (m) m.ended = frame.reason;
  }

  latest(maneuverId) {
    const m = this.maneuvers.get(maneuverId);
    return m && m.ticks.length ? m.ticks[m.ticks.length - 1] : null;
  }

  // Each vehicle's role in the maneuver it takes part in (the chosen one first).
  roles(chosen) {
    const roles = new Map();
    const order = [...this.maneuvers.keys()].filter((id) => id !== chosen);
    if (chosen && this.maneuvers.has(chosen)) order.push(chosen);
    for (const id of order) {
      const m = this.maneuvers.get(id);
      const record = this.latest(id);
      if (!record || record.phase === "completed" || record.phase === "failed") continue;
      for (const v of m.participants) roles.set(v, "lane_keeping");
      if (record.pair) {
        if (record.pair.front_id) roles.set(record.pair.front_id, "front");
        if (record.pair.rear_id) roles.set(record.pair.rear_id, "rear");
      }
      roles.set(m.obstacle_id, "obstacle");
      roles.set(m.cav_id, "merging");
    }
    return roles;
  }

  // Each human driver's P_i as the latest assessment of any maneuver has it.
  probabilities() {
    const found = new Map();
    for (const id of this.maneuvers.keys()) {
      const record = this.latest(id);
      const agents = record && record.assessment ? record.assessment.agents : {};
      for (const [v, a] of Object.entries(agents)) found.set(v, a.compliance_probability);
    }
    return found;
  }
}

// x of a longitudinal reference at time t (piecewise-constant acceleration).
export function referenceX(ref, t) {
  let x = ref.x0_m;
  let v = ref.v0_mps;
  let at = ref.start_s;
  for (const a of ref.accel_mps2) {
    if (at >= t) break;
    const h = Math.min(ref.step_s, t - at);
    x += v * h + 0.5 * a * h * h;
    v += a * h;
    at += ref.step_s;
  }
  if (t > at) x += v * (t - at);
  return x;
}

// The series of a maneuver, the paper's Figs. 3-4: C(k), c_i(k), M̄_i(k), M_i(k), P_i(k).
export function seriesOf(ticks) {
  const t0 = ticks.length ? ticks[0].time_s : 0;
  const out = { t: [], C: [], c: {}, Mbar: {}, M: {}, P: {}, lateral_go_t: null };
  for (const r of ticks) {
    if (r.lateral_go && out.lateral_go_t === null) out.lateral_go_t = r.time_s - t0;
    if (!r.assessment) continue;
    const i = out.t.length;
    out.t.push(r.time_s - t0);
    out.C.push(r.costs_in_force.global_cost);
    for (const [v, a] of Object.entries(r.assessment.agents)) {
      for (const [key, value] of [["Mbar", a.compliance_avg], ["M", a.compliance], ["P", a.compliance_probability]]) {
        (out[key][v] ||= []).length = i;
        out[key][v][i] = value;
      }
    }
    for (const [v, c] of Object.entries(r.costs_in_force.individual_cost)) {
      (out.c[v] ||= []).length = i;
      out.c[v][i] = c;
    }
  }
  return out;
}

// C(k) of every region over time, the road's clock from the first instant shown: each
// region's {t, C} in time order.
export function regionSeriesOf(regions) {
  let t0 = Infinity;
  for (const series of regions.values()) for (const t of series.keys()) t0 = Math.min(t0, t);
  const out = {};
  for (const id of [...regions.keys()].sort()) {
    const points = [...regions.get(id).entries()].sort((a, b) => a[0] - b[0]);
    out[id] = { t: points.map(([t]) => t - t0), C: points.map(([, c]) => c) };
  }
  return out;
}
