// Colour-blind-safe colours: Okabe and Ito's qualitative palette for roles and series,
// and a blue-to-yellow ramp (cividis's ends and middle) for the compliance probability:
// both readable with every common colour-vision deficiency, and in grey.

export const OKABE_ITO = ["#e69f00", "#56b4e9", "#009e73", "#f0e442", "#0072b2", "#d55e00", "#cc79a7", "#ffffff"];

export const ROLE_COLOURS = {
  merging: "#d55e00", // C: vermilion
  obstacle: "#7f7f7f", // U: grey
  front: "#0072b2", // i*: blue
  rear: "#cc79a7", // i*+1: reddish purple
  lane_keeping: "#56b4e9", // the rest of S(t): sky blue
  other: "#c8ccd2", // not in a maneuver: light grey
};

export const KIND_SHAPES = { CAV: "cav", HDV: "hdv", obstacle: "truck", RSU: "rsu" };

const RAMP = [[0, 34, 78], [124, 123, 120], [255, 234, 70]]; // cividis 0, 0.5, 1

export function probabilityColour(p) {
  const t = Math.max(0, Math.min(1, p));
  const [a, b] = t < 0.5 ? [RAMP[0], RAMP[1]] : [RAMP[1], RAMP[2]];
  const u = t < 0.5 ? t / 0.5 : (t - 0.5) / 0.5;
  const mix = a.map((c, i) => Math.round(c + (b[i] - c) * u));
  return `rgb(${mix[0]},${mix[1]},${mix[2]})`;
}

export function seriesColour(i) {
  return OKABE_ITO[i % OKABE_ITO.length];
}
