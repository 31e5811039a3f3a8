// What a run hands over, on the page: the unit / operator / acceptance fields of the
// New run form, the run's metadata line with the certificate and calibration-file
// links, the verdict and goodness-of-fit words under the result, and one unit's view
// (#/units/{serial}: GET /api/units/{serial}/repeatability, its runs side by side with
// their stations and verdicts, the En numbers between runs of different stations, a
// trend plot of each ρ component ± U across the runs, and the unit's runs from
// GET /api/runs?serial=, noise runs among them). The result's error model is
// drawn by model.js; its Kalibr file is linked beside the calibration file.

import { get } from "./api.js";
import { $, el, fill, fmt, isNum, stateBadge, when } from "./dom.js";
import { showError } from "./errors.js";
import { modelSection } from "./model.js";
import { COLORS, draw } from "./plot.js";

const COMP = ["x", "y", "z"];

// ---------------------------------------------------------------------------------
// New run form

/**
 * The handover part of the POST /api/runs body from the form: `{ body }`, or
 * `{ problem: { field, message } }` when the nominal ρ cannot be read.
 */
export function readHandover() {
  const body = {};
  const model = $("#unit-model").value.trim();
  const serial = $("#unit-serial").value.trim();
  if (model || serial) body.unit = { ...(model ? { model } : {}), ...(serial ? { serial } : {}) };
  const operator = $("#operator").value.trim();
  if (operator) body.operator = operator;
  const tol = $("#tolerance-mm").value.trim();
  const nominalText = $("#nominal-rho").value.trim();
  if (tol || nominalText) {
    const rows = nominalText
      .split("\n")
      .map((l) => l.trim())
      .filter((l) => l !== "");
    const nominal = [];
    for (const [i, line] of rows.entries()) {
      const vals = line.split(/[\s,;]+/).filter((v) => v !== "");
      const nums = vals.map(Number);
      if (vals.length !== 3 || nums.some((v) => !Number.isFinite(v)))
        return { problem: { field: "acceptance.nominal_rho_mm", message: `Nominal ρ, line ${i + 1}: enter three numbers (x y z, mm), got "${line}"` } };
      nominal.push(nums);
    }
    const t = Number(tol);
    if (tol === "" || !Number.isFinite(t)) return { problem: { field: "acceptance.tolerance_mm", message: "Tolerance: enter a number of mm" } };
    body.acceptance = { nominal_rho_mm: nominal, tolerance_mm: t };
  }
  return { body };
}

/** Clears the handover fields (Reset). */
export function resetHandover() {
  for (const id of ["unit-model", "unit-serial", "operator", "tolerance-mm", "nominal-rho"]) $(`#${id}`).value = "";
}

// ---------------------------------------------------------------------------------
// Run page

const unitHref = (serial) => `#/units/${encodeURIComponent(serial)}`;

/** The run's unit / operator line and the handover links (shown once completed). */
export function renderHandoverRun(run) {
  const parts = [];
  const u = run.unit || {};
  if (run.station) parts.push(el("span", {}, "station ", el("span", { "data-testid": "run-station" }, run.station)));
  if (u.model) parts.push(`unit ${u.model}`);
  if (u.serial) parts.push(el("span", {}, "serial ", el("a", { href: unitHref(u.serial), "data-testid": "unit-link" }, u.serial)));
  if (run.operator) parts.push(`operator ${run.operator}`);
  if (run.acceptance) parts.push(`acceptance ±${fmt(run.acceptance.tolerance_mm, 3)} mm about the nominal ρ`);
  const meta = $("#run-meta");
  const children = [];
  parts.forEach((p, i) => {
    if (i) children.push(" · ");
    children.push(p);
  });
  fill(meta, ...children);
  meta.hidden = parts.length === 0;
  const done = run.state === "completed";
  const id = encodeURIComponent(run.id);
  const cert = $("#download-certificate");
  const cal = $("#download-calibration");
  cert.href = `/api/runs/${id}/certificate.pdf`;
  cal.href = `/api/runs/${id}/calibration.json`;
  cal.setAttribute("download", `run-${run.id}-calibration.json`);
  cert.hidden = !done;
  cal.hidden = !done;
  // Kalibr's IMU file takes its noise from the unit's latest noise run.
  const kalibr = $("#download-kalibr");
  kalibr.href = `/api/runs/${id}/kalibr-imu.yaml`;
  kalibr.setAttribute("download", `run-${run.id}-kalibr-imu.yaml`);
  kalibr.hidden = !(done && run.kind !== "noise" && u.serial);
}

function verdictBadge(v) {
  return el("span", { class: `verdict verdict-${v}`, "data-testid": "verdict", "data-verdict": v }, String(v).toUpperCase());
}

/** The verdict table and the goodness-of-fit words, above the result's tables. */
export function handoverResultSection(result) {
  const out = [];
  const a = result.acceptance;
  if (a) {
    const rows = (a.components || []).map((c) =>
      el(
        "tr",
        { dataset: { verdict: c.verdict } },
        el("th", { scope: "row" }, `${c.accelerometer} ${c.component}`),
        el("td", {}, fmt(c.nominal_mm, 3)),
        el("td", {}, fmt(c.measured_mm, 3)),
        el("td", {}, fmt(c.deviation_mm, 3)),
        el("td", {}, isNum(c.expanded_mm) ? fmt(c.expanded_mm, 3) : "n/o"),
        el("td", {}, verdictBadge(c.verdict)),
      ),
    );
    out.push(
      el(
        "section",
        { id: "acceptance", class: "acceptance", "aria-labelledby": "acceptance-h" },
        el("h4", { id: "acceptance-h" }, "Acceptance: ", verdictBadge(a.verdict)),
        el("p", { class: "hint", id: "acceptance-rule" }, `${a.rule}. Tolerance ±${fmt(a.tolerance_mm, 3)} mm.`),
        el(
          "table",
          { class: "grid-table", id: "acceptance-table" },
          el("thead", {}, el("tr", {}, ...["Accel. / comp.", "nominal, mm", "ρ, mm", "ρ − nominal, mm", "U, mm", "verdict"].map((h) => el("th", { scope: "col" }, h)))),
          el("tbody", {}, ...rows),
        ),
      ),
    );
  }
  const g = result.goodness_of_fit;
  if (g) {
    out.push(
      el(
        "section",
        { id: "goodness-of-fit", class: "fit", "aria-labelledby": "fit-h" },
        el("h4", { id: "fit-h" }, "Goodness of fit"),
        el("p", { id: "fit-summary", "data-testid": "fit-summary" }, g.summary || ""),
        el(
          "ul",
          { id: "fit-list" },
          ...(g.accelerometers || []).map((c) => el("li", { dataset: { accelerometer: c.index, p: isNum(c.p_value) ? c.p_value : "" } }, c.words)),
        ),
      ),
    );
  }
  out.push(modelSection(result));
  return el("div", { id: "handover-result" }, ...out);
}

// ---------------------------------------------------------------------------------
// One unit

/** Shows #/units/{serial}: the unit's completed runs side by side, mean ± std. */
let unitSeq = 0;

function verdictOf(v) {
  return v ? verdictBadge(v) : el("span", { class: "muted" }, "no criterion");
}

/** The unit's noise runs (every state), newest first, from its run list. */
function noiseSection(list) {
  const noise = list.filter((r) => r.kind === "noise");
  return el(
    "section",
    { id: "unit-noise", "aria-labelledby": "unit-noise-h" },
    el("h3", { id: "unit-noise-h" }, "Noise runs"),
    noise.length
      ? el(
          "ul",
          { id: "unit-noise-list", class: "history-list" },
          noise.map((r) =>
            el("li", { dataset: { run: r.id, state: r.state } }, el("a", { href: `#/runs/${encodeURIComponent(r.id)}` }, `run ${r.id}`), " ", stateBadge(r.state), el("span", { class: "muted small" }, ` ${when(r.finished_at || r.created_at)}${r.label ? ` · ${r.label}` : ""}`)),
          ),
        )
      : el("p", { class: "muted", id: "unit-noise-none" }, "No noise run of this unit: its plans and uncertainties use the station's default noise model."),
  );
}

/** The En numbers between runs of different stations (nothing when one station made them all). */
function enSection(en) {
  if (!en.length) return el("p", { class: "muted", id: "unit-en-none" }, "All these runs were made by one station: no comparison between stations.");
  const cell = (v) => el("td", { class: isNum(v) && Math.abs(v) > 1 ? "bad" : "", dataset: { en: isNum(v) ? v : "" } }, isNum(v) ? fmt(v, 2) : "n/o");
  return el(
    "section",
    { id: "unit-en-section", "aria-labelledby": "unit-en-h" },
    el("h3", { id: "unit-en-h" }, "Between stations (En)"),
    el("p", { class: "hint" }, "En = (ρa − ρb) / √(Ua² + Ub²) per component: |En| ≤ 1 when two stations agree within their expanded uncertainties; beyond it is marked."),
    el(
      "table",
      { class: "grid-table", id: "unit-en" },
      el("thead", {}, el("tr", {}, ...["Runs", "Stations", "Accel.", "En x", "En y", "En z"].map((h) => el("th", { scope: "col" }, h)))),
      el(
        "tbody",
        {},
        ...en.map((p) =>
          el(
            "tr",
            { dataset: { runs: p.runs.join(","), accelerometer: p.accelerometer } },
            el("td", {}, el("a", { href: `#/runs/${encodeURIComponent(p.runs[0])}` }, `run ${p.runs[0]}`), " / ", el("a", { href: `#/runs/${encodeURIComponent(p.runs[1])}` }, `run ${p.runs[1]}`)),
            el("td", {}, `${p.stations[0]} / ${p.stations[1]}`),
            el("td", {}, String(p.accelerometer)),
            ...p.en.map(cell),
          ),
        ),
      ),
    ),
  );
}

/** ρ ± U of each component across the runs (oldest first), one panel per component. */
function trendPlot(runs, accIndexes) {
  const canvas = el("canvas", { id: "unit-trend", width: 720, height: 480, role: "img", "aria-label": "Trend of each lever-arm component ρ with its expanded uncertainty U across the unit's runs" });
  const xs = runs.map((_, i) => i + 1);
  const redraw = () =>
    draw(canvas, {
      xLabel: runs.length <= 8 ? `run (oldest first): ${runs.map((r, i) => `${i + 1} = #${r.id}`).join(", ")}` : "run, oldest first (the table above names them)",
      xRange: [0.5, runs.length + 0.5],
      xTicks: xs,
      panels: COMP.map((c, j) => ({
        yLabel: `ρ${c}, mm`,
        series: accIndexes.map((index, k) => ({
          label: `accelerometer ${index}`,
          color: COLORS[k % COLORS.length],
          marker: true,
          line: true,
          points: runs
            .map((r, i) => {
              const a = (r.accelerometers || []).find((x) => x.index === index);
              const v = a?.rho_mm?.[j];
              const u = a?.expanded_mm?.[j];
              return isNum(v) ? { x: i + 1, y: v, err: isNum(u) ? u : undefined } : null;
            })
            .filter(Boolean),
        })),
      })),
    });
  return { canvas, redraw };
}

export async function showUnit(serial) {
  const my = ++unitSeq;
  $("#unit-serial-text").textContent = serial;
  const body = $("#unit-body");
  fill(body, el("p", { class: "muted" }, "Loading the unit's runs…"));
  let rep;
  let list = [];
  try {
    [rep, list] = await Promise.all([get(`/api/units/${encodeURIComponent(serial)}/repeatability`), get(`/api/runs?serial=${encodeURIComponent(serial)}`)]);
  } catch (e) {
    if (my !== unitSeq) return;
    fill(body, el("p", { class: "bad" }, e.status === 404 ? `No run names the unit ${serial}.` : `The unit's history could not be loaded: ${e.message}`));
    if (e.status !== 404) showError(e, `Loading unit ${serial}`);
    return;
  }
  if (my !== unitSeq) return;
  list = Array.isArray(list) ? list : [];
  const verdicts = new Map(list.map((r) => [String(r.id), r.verdict]));
  const stations = rep.run_stations || {};
  const runs = rep.per_run || [];
  if (!runs.length) {
    fill(body, el("p", { class: "muted" }, `The unit ${serial} has no completed calibration run yet.`), noiseSection(list));
    return;
  }
  const head = el(
    "tr",
    {},
    el("th", { scope: "col" }, "ρ, mm"),
    ...runs.map((r) => el("th", { scope: "col", dataset: { run: r.id } }, el("a", { href: `#/runs/${encodeURIComponent(r.id)}` }, `run ${r.id}`), el("br"), el("span", { class: "muted" }, r.finished_at ? when(r.finished_at) : ""), el("br"), el("span", { class: "unit-station", dataset: { testid: "unit-station", run: r.id } }, stations[r.id] || "—"), el("br"), el("span", { class: "unit-verdict", dataset: { testid: "unit-verdict", run: r.id } }, verdictOf(verdicts.get(String(r.id)))))),
    el("th", { scope: "col" }, "mean ± std"),
    el("th", { scope: "col" }, "n"),
  );
  const rows = [];
  for (const a of rep.accelerometers || []) {
    COMP.forEach((c, j) => {
      const cells = runs.map((r) => {
        const ra = (r.accelerometers || []).find((x) => x.index === a.index);
        const v = ra?.rho_mm?.[j];
        const u = ra?.expanded_mm?.[j];
        return el("td", { dataset: { value: isNum(v) ? v : "" } }, isNum(v) ? `${fmt(v, 3)}${isNum(u) ? ` ± ${fmt(u, 3)}` : ""}` : "—");
      });
      const mean = a.mean_mm?.[j];
      const std = a.std_mm?.[j];
      rows.push(
        el(
          "tr",
          { dataset: { accelerometer: a.index, component: c } },
          el("th", { scope: "row" }, `${a.index} ${c}`),
          ...cells,
          el("td", { class: "mean", "data-testid": "unit-mean", dataset: { mean: isNum(mean) ? mean : "", std: isNum(std) ? std : "" } }, `${fmt(mean, 3)} ± ${isNum(std) ? fmt(std, 3) : "—"}`),
          el("td", {}, String(a.n)),
        ),
      );
    });
  }
  const trend = trendPlot(runs, (rep.accelerometers || []).map((a) => a.index));
  fill(
    body,
    el("p", { class: "hint" }, `${runs.length} completed lever-arm run${runs.length === 1 ? "" : "s"}: each cell is ρ ± U of that run, under it the station that made it and the run's verdict; the last columns are the mean over the runs ± the sample standard deviation across them (shown from two runs).`),
    el("table", { class: "grid-table", id: "unit-table" }, el("thead", {}, head), el("tbody", {}, ...rows)),
    enSection(rep.en || []),
    el("h3", {}, "Trend across runs"),
    el("p", { class: "hint" }, "Each point is one run's ρ component, its bar ± U (expanded, k ≈ 2); a unit that holds its calibration stays within the bars."),
    trend.canvas,
    noiseSection(list),
  );
  // Canvases need layout before they know their width.
  requestAnimationFrame(trend.redraw);
}
