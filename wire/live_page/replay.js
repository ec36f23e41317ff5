// A finished run, played again: its frames (the live stream's, one a line) on a timeline
// of the vehicles frames' times. The slider names a time index; seeking rebuilds the
// road model from the first frame up to that time (forward play applies the next ones).

export class Replay {
  constructor(ui) {
    this.ui = ui;
    this.frames = [];
    this.times = []; // the vehicles frames' times: the slider's steps
    this.index = 0;
    this.applied = 0; // frames applied to the model so far
    this.playing = false;
    this.speed = 1;
    this.clock_s = 0;
    this.last_ms = null;
    ui.slider.addEventListener("input", () => this.seek(Number(ui.slider.value)));
    ui.play.addEventListener("click", () => this.toggle());
  }

  async load(url) {
    const response = await fetch(url);
    if (!response.ok) {
      this.ui.status(`no replay: ${response.status}`);
      return;
    }
    const text = await response.text();
    let time = 0;
    for (const line of text.split("\n")) {
      if (!line.trim()) continue;
      const frame = JSON.parse(line);
      if (frame.type === "vehicles") time = frame.time_s;
      else if (frame.type === "tick") time = frame.record.time_s;
      this.frames.push({ time, frame });
      if (frame.type === "vehicles") this.times.push(frame.time_s);
    }
    this.ui.slider.max = String(Math.max(0, this.times.length - 1));
    this.ui.status(`replay: ${this.times.length} steps`);
    this.seek(0);
  }

  seek(index) {
    const i = Math.max(0, Math.min(this.times.length - 1, Math.round(index)));
    if (i < this.index || this.applied === 0) {
      this.ui.reset();
      this.applied = 0;
    }
    this.index = i;
    this.clock_s = this.times[i] ?? 0;
    const until = this.clock_s;
    const model = this.ui.model();
    while (this.applied < this.frames.length) {
      const { time, frame } = this.frames[this.applied];
      if (time > until + 1e-9 && frame.type !== "road") break;
      model.apply(frame);
      this.applied += 1;
    }
    this.show();
  }

  show() {
    this.ui.slider.value = String(this.index);
    const state = this.state();
    const k = state.k === null ? "" : ` · k = ${state.k}`;
    this.ui.when.textContent = `t = ${state.time_s.toFixed(2)} s${k}`;
  }

  // Where the replay stands: the step, its time and the chosen maneuver's tick in force.
  state() {
    const model = this.ui.model();
    const record = model.latest(this.ui.chosen());
    return { index: this.index, time_s: this.times[this.index] ?? 0, k: record ? record.k : null, steps: this.times.length, playing: this.playing };
  }

  toggle() {
    this.playing = !this.playing;
    this.ui.play.textContent = this.playing ? "pause" : "play";
    this.last_ms = null;
    if (this.playing && this.index >= this.times.length - 1) this.seek(0);
  }

  faster(factor) {
    this.speed = Math.max(0.125, Math.min(32, this.speed * factor));
    this.ui.speed.textContent = `${this.speed}x`;
  }

  stepBy(steps) {
    this.playing = false;
    this.ui.play.textContent = "play";
    this.seek(this.index + steps);
  }

  step(now_ms) {
    if (!this.playing || !this.times.length) return;
    if (this.last_ms !== null) this.clock_s += ((now_ms - this.last_ms) / 1000) * this.speed;
    this.last_ms = now_ms;
    let i = this.index;
    while (i + 1 < this.times.length && this.times[i + 1] <= this.clock_s) i += 1;
    if (i !== this.index) {
      const clock = this.clock_s;
      this.seek(i);
      this.clock_s = clock;
    }
    if (i >= this.times.length - 1) this.toggle();
  }
}
