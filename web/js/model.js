// The IMU's error model on the run page (result.model, service-contract.md "The IMU's
// whole error model"): each sensor's bias, scale factor and axis with U and k, n/o with
// the reason where the plan did not observe a figure, and the per-sensor fit.

import { el, fmt, isNum } from "./dom.js";

const figure = (v, d) => (isNum(v) ? fmt(v, d) : "n/o");

function sensorRows(kind, s, biasKey, biasUnit, biasDecimals) {
  const k = fmt(s.coverage_factor, 2);
  const no = s.not_observed || {};
  const row = (name, value, u, why) =>
    el(
      "tr",
      { dataset: { sensor: kind, index: s.index, figure: name } },
      el("th", { scope: "row" }, `${kind} ${s.index}`),
      el("td", {}, name),
      el("td", { class: "model-value" }, value),
      el("td", { class: "model-u" }, u),
      el("td", {}, k),
      el("td", { class: "muted small" }, why || ""),
    );
  const axis = Array.isArray(s.axis) ? `(${s.axis.map((a) => fmt(a, 6)).join(", ")})` : "n/o";
  return [
    row(`bias, ${biasUnit}`, figure(s[biasKey], biasDecimals), figure(s[biasKey.replace("bias_", "bias_expanded_")], biasDecimals), no[biasKey]),
    row("scale factor, ppm", figure(s.scale_factor_ppm, 1), figure(s.scale_factor_expanded_ppm, 1), no.scale_factor_ppm),
    row("axis (U: 95 % cone, mrad)", axis, figure(s.axis_cone95_mrad, 3), no.axis),
  ];
}

/** The model's section of the run's result (nothing for a result without one). */
export function modelSection(result) {
  const m = result.model;
  if (!m) return el("div", { hidden: true });
  const rows = [
    ...(m.accelerometers || []).flatMap((a) => sensorRows("accelerometer", a, "bias_mps2", "m/s²", 6)),
    ...(m.gyros || []).flatMap((g) => sensorRows("gyro", g, "bias_dph", "°/h", 3)),
  ];
  const fits = (m.goodness_of_fit || []).map((f) =>
    el("li", { dataset: { sensor: f.sensor, index: f.index } }, `${f.sensor} ${f.index}: χ² = ${fmt(f.chi2, 2)} on ${f.dof} dof (${f.fit})`),
  );
  const north = isNum(m.north_deg) ? `north on the table ${fmt(m.north_deg, 1)}° ± ${fmt(m.north_std_deg, 1)}° (a check)` : "north not resolved";
  const lat = isNum(m.earth_rate?.site_latitude_deg) ? `site latitude ${fmt(m.earth_rate.site_latitude_deg, 4)}°` : "no site latitude (gyro biases n/o)";
  return el(
    "section",
    { id: "model", class: "model", "aria-labelledby": "model-h" },
    el("h4", { id: "model-h" }, "The IMU's error model"),
    el("p", { class: "hint" }, "A sensor reads bias + (1 + scale factor)·(axis · x), instrument frame. U = k·u (≈ 95 %); n/o: not observed by the plan, with the reason.", ` Earth's rate: ${lat}; ${north}.`),
    el(
      "table",
      { class: "grid-table", id: "model-table" },
      el("thead", {}, el("tr", {}, ...["sensor", "figure", "value", "U", "k", "not observed"].map((h) => el("th", { scope: "col" }, h)))),
      el("tbody", {}, ...rows),
    ),
    fits.length ? el("ul", { id: "model-fit" }, ...fits) : null,
  );
}
