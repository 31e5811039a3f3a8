// A noise run's result (GET /api/runs/{id}/result with "kind": "noise"): the fitted
// figures with their uncertainties per accelerometer and gyro, and an Allan plot per
// sensor group (log-log: the overlapping ADEV with its 68 % band and the fitted slopes
// N/√τ, the floor B and K·√(τ/3)).

import { el, fill, fmt, isNum } from "./dom.js";
import { COLORS } from "./plot.js";

const sig = (v, u) => (isNum(v) ? `${fmt(v, digits(u ?? v))}${isNum(u) ? ` ± ${fmt(u, digits(u))}` : ""}` : "—");
const digits = (u) => (!isNum(u) || u <= 0 ? 3 : Math.min(6, Math.max(0, 1 - Math.floor(Math.log10(u)))));

/** Draws series on a log-log canvas: [{points: [[x, y]], band: [[x, lo, hi]], color, dash}]. */
export function drawLogLog(canvas, { series, xLabel, yLabel }) {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth || 640;
  const h = canvas.clientHeight || 360;
  canvas.width = w * dpr;
  canvas.height = h * dpr;
  const g = canvas.getContext("2d");
  g.scale(dpr, dpr);
  g.clearRect(0, 0, w, h);
  const xs = [];
  const ys = [];
  for (const s of series) {
    for (const p of s.points || []) if (p[0] > 0 && p[1] > 0) (xs.push(p[0]), ys.push(p[1]));
    for (const b of s.band || []) if (b[1] > 0 && b[2] > 0) ys.push(b[1], b[2]);
  }
  if (!xs.length) return;
  const lx0 = Math.floor(Math.log10(Math.min(...xs)));
  const lx1 = Math.ceil(Math.log10(Math.max(...xs)));
  const ly0 = Math.floor(Math.log10(Math.min(...ys)));
  const ly1 = Math.ceil(Math.log10(Math.max(...ys)));
  const m = { l: 64, r: 12, t: 12, b: 40 };
  const X = (x) => m.l + ((Math.log10(x) - lx0) / Math.max(1, lx1 - lx0)) * (w - m.l - m.r);
  const Y = (y) => h - m.b - ((Math.log10(y) - ly0) / Math.max(1, ly1 - ly0)) * (h - m.t - m.b);
  g.font = "12px system-ui, sans-serif";
  g.strokeStyle = "#ddd";
  g.fillStyle = "#333";
  g.lineWidth = 1;
  for (let d = lx0; d <= lx1; d++) {
    g.beginPath();
    g.moveTo(X(10 ** d), m.t);
    g.lineTo(X(10 ** d), h - m.b);
    g.stroke();
    g.textAlign = "center";
    g.fillText(`1e${d}`, X(10 ** d), h - m.b + 16);
  }
  for (let d = ly0; d <= ly1; d++) {
    g.beginPath();
    g.moveTo(m.l, Y(10 ** d));
    g.lineTo(w - m.r, Y(10 ** d));
    g.stroke();
    g.textAlign = "right";
    g.fillText(`1e${d}`, m.l - 6, Y(10 ** d) + 4);
  }
  g.textAlign = "center";
  g.fillText(xLabel, (m.l + w - m.r) / 2, h - 6);
  g.save();
  g.translate(14, (m.t + h - m.b) / 2);
  g.rotate(-Math.PI / 2);
  g.fillText(yLabel, 0, 0);
  g.restore();
  for (const s of series) {
    if (s.band?.length) {
      g.fillStyle = s.color + "33";
      g.beginPath();
      s.band.forEach((b, i) => (i ? g.lineTo(X(b[0]), Y(b[2])) : g.moveTo(X(b[0]), Y(b[2]))));
      [...s.band].reverse().forEach((b) => g.lineTo(X(b[0]), Y(Math.max(b[1], 10 ** ly0))));
      g.closePath();
      g.fill();
    }
    const pts = (s.points || []).filter((p) => p[0] > 0 && p[1] > 0);
    if (!pts.length) continue;
    g.strokeStyle = s.color;
    g.lineWidth = s.dash ? 1 : 2;
    g.setLineDash(s.dash ? [5, 4] : []);
    g.beginPath();
    pts.forEach((p, i) => (i ? g.lineTo(X(p[0]), Y(p[1])) : g.moveTo(X(p[0]), Y(p[1]))));
    g.stroke();
    g.setLineDash([]);
  }
}

function fitted(taus, n, b, k) {
  return taus.map((t) => [t, Math.sqrt((n * n) / t + b * b + (k * k * t) / 3)]);
}

function plotSection(title, sensors, { adev, lo, hi, n, b, k, unit, testid }) {
  const canvas = el("canvas", { class: "allan-plot", "data-testid": testid, width: 640, height: 360, role: "img", "aria-label": `${title}: Allan deviation against averaging time, log-log, with the 68 % band and the fitted model` });
  const legend = el("ul", { class: "legend" });
  const series = [];
  sensors.forEach((s, i) => {
    const color = COLORS[i % COLORS.length];
    const pts = (s.allan || []).map((p) => [p.tau_s, p[adev]]);
    series.push({ points: pts, band: (s.allan || []).map((p) => [p.tau_s, p[lo], p[hi]]), color });
    const taus = pts.map((p) => p[0]);
    series.push({ points: fitted(taus, s[n] || 0, s[b] || 0, s[k] || 0), color, dash: true });
    legend.append(el("li", { style: `color:${color}` }, `${title.replace(/s$/, "")} ${s.index}: data (band 68 %), dashed: fit`));
  });
  const redraw = () => drawLogLog(canvas, { series, xLabel: "τ, s", yLabel: `ADEV, ${unit}` });
  const wrap = el("div", { class: "allan" }, canvas, legend);
  wrap.redraw = redraw;
  return wrap;
}

/** Renders a noise result into `node`; returns a redraw function for the canvases. */
export function renderNoiseResult(node, result) {
  const accs = Array.isArray(result.accelerometers) ? result.accelerometers : [];
  const gyros = Array.isArray(result.gyros) ? result.gyros : [];
  const accTable = el(
    "table",
    { class: "result-table", id: "noise-accel-table", "data-testid": "noise-accel-table" },
    el("caption", {}, "Accelerometers: fitted noise (± standard uncertainty, k = 1)"),
    el("thead", {}, el("tr", {}, ["Accelerometer", "White noise N, µg/√Hz", "Bias instability B (ADEV floor), µg", "Bias random walk K, µg/√s"].map((t) => el("th", { scope: "col" }, t)))),
    el(
      "tbody",
      {},
      accs.map((a) =>
        el(
          "tr",
          {},
          el("th", { scope: "row" }, String(a.index)),
          el("td", { class: "num", dataset: { testid: "white" } }, sig(a.white_ug_rthz, a.white_ug_rthz_u)),
          el("td", { class: "num" }, sig(a.bias_instability_ug, a.bias_instability_ug_u)),
          el("td", { class: "num" }, sig(a.bias_walk_ug_rts, a.bias_walk_ug_rts_u)),
        ),
      ),
    ),
  );
  const gyroTable = el(
    "table",
    { class: "result-table", id: "noise-gyro-table" },
    el("caption", {}, "Gyros: fitted noise (± standard uncertainty, k = 1)"),
    el("thead", {}, el("tr", {}, ["Gyro", "Angle random walk, °/√h", "Bias instability, °/h", "Rate random walk, °/h/√h"].map((t) => el("th", { scope: "col" }, t)))),
    el(
      "tbody",
      {},
      gyros.map((a) =>
        el(
          "tr",
          {},
          el("th", { scope: "row" }, String(a.index)),
          el("td", { class: "num" }, sig(a.arw_deg_rth, a.arw_deg_rth_u)),
          el("td", { class: "num" }, sig(a.bias_instability_deg_h, a.bias_instability_deg_h_u)),
          el("td", { class: "num" }, sig(a.rate_random_walk_deg_h_rth, a.rate_random_walk_deg_h_rth_u)),
        ),
      ),
    ),
  );
  const accPlot = plotSection("Accelerometers", accs, { adev: "adev_ug", lo: "adev_low_ug", hi: "adev_high_ug", n: "white_ug_rthz", b: "bias_instability_ug", k: "bias_walk_ug_rts", unit: "µg", testid: "allan-accel" });
  // Gyro fit in °/h units: N (°/√h) × 60 → °/h·√s; K (°/h/√h) / 60 → °/h/√s.
  const gyroUnits = gyros.map((g) => ({ ...g, n_dph: (g.arw_deg_rth || 0) * 60, k_dph: (g.rate_random_walk_deg_h_rth || 0) / 60 }));
  const gyroPlot = plotSection("Gyros", gyroUnits, { adev: "adev_deg_h", lo: "adev_low_deg_h", hi: "adev_high_deg_h", n: "n_dph", b: "bias_instability_deg_h", k: "k_dph", unit: "°/h", testid: "allan-gyro" });
  fill(
    node,
    el("p", { class: "hint" }, `Noise run: ${fmt(result.duration_s, 0)} s at rest at ${fmt(result.rate_hz, 0)} Hz (${result.samples} samples, ${result.lost} lost). Overlapping Allan deviation (IEEE Std 952): ADEV² = N²/τ + B² + K²τ/3, B the flat floor. Designs and predictions for this unit use its accelerometers' largest N and K.`),
    accTable,
    el("h4", {}, "Allan deviation, accelerometers"),
    accPlot,
    gyroTable,
    el("h4", {}, "Allan deviation, gyros"),
    gyroPlot,
  );
  return () => {
    accPlot.redraw();
    gyroPlot.redraw();
  };
}
