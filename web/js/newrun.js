// New run form: plan presets and custom positions, timing, ПО and accelerometer axes;
// the predicted uncertainty and duration (POST /api/plan/predict, debounced); start
// (POST /api/runs) with 4xx bodies shown next to the field they name.

import { ApiError, post } from "./api.js";
import { $, $$, debounce, digitsFor, duration, el, fill, fmt, isNum } from "./dom.js";
import { showError } from "./errors.js";
import { station } from "./station.js";
import { readHandover, resetHandover } from "./handover.js";
import { designSerial, noiseRunOf, noiseSourceText } from "./design.js";

// calib-solver's Plan::default() and Plan::source_single_axis() (calibration-method.md).
const DEFAULT_TIMING = { azimuths: 8, static_dwell_s: 60, settle_s: 5, rate_dps: 90, revolutions: 64 };
export const PRESETS = {
  default: {
    positions: [
      [0, 0],
      [0, 45],
      [45, 45],
      [0, -45],
      [-45, -45],
    ],
    ...DEFAULT_TIMING,
  },
  source: { positions: [[0, 0]], ...DEFAULT_TIMING, rate_dps: 20, revolutions: 16 },
};
const DEFAULT_AXES = [
  [1, 0, 0],
  [0, 1, 0],
  [0, 0, 1],
];
const CHANNELS = ["x", "y", "z"];

const TIMING_FIELDS = [
  { id: "rate-dps", key: "rate_dps", label: "Rate", integer: false },
  { id: "revolutions", key: "revolutions", label: "Revolutions", integer: true },
  { id: "dwell-s", key: "static_dwell_s", label: "Static dwell", integer: false },
  { id: "settle-s", key: "settle_s", label: "Settle", integer: false },
  { id: "azimuths", key: "azimuths", label: "Static azimuths", integer: true },
];

let onStarted = () => {};
let predictSeq = 0;
let predictAbort = null;

// ---------------------------------------------------------------------------------
// Rows

function positionRow(i, g, b) {
  const k = i + 1;
  return el(
    "tr",
    { dataset: { position: k } },
    el("th", { scope: "row" }, String(k)),
    el("td", {}, el("input", { type: "number", step: "any", id: `pos-${k}-gamma`, class: "pos-gamma", value: g, "aria-label": `γ of position ${k}, degrees`, inputmode: "decimal" })),
    el("td", {}, el("input", { type: "number", step: "any", id: `pos-${k}-beta`, class: "pos-beta", value: b, "aria-label": `β of position ${k}, degrees`, inputmode: "decimal" })),
    el("td", {}, el("button", { type: "button", class: "link remove-position", "aria-label": `Remove position ${k}` }, "Remove")),
  );
}

function setPositions(list) {
  fill($("#positions-body"), list.map(([g, b], i) => positionRow(i, g, b)));
  updateRowButtons();
}

function readPositionRows() {
  return $$("#positions-body tr").map((tr) => [tr.querySelector(".pos-gamma").value, tr.querySelector(".pos-beta").value]);
}

function accelRow(i, axis) {
  const n = i + 1;
  return el(
    "tr",
    { dataset: { accel: n } },
    el("th", { scope: "row" }, `${n}`, el("span", { class: "muted" }, ` (channel ${CHANNELS[i]})`)),
    axis.map((v, c) =>
      el("td", {}, el("input", { type: "number", step: "any", id: `accel-${n}-${CHANNELS[c]}`, class: "accel-comp", value: v, "aria-label": `Accelerometer ${n} axis, ${CHANNELS[c]} component`, inputmode: "decimal" })),
    ),
    el("td", {}, el("button", { type: "button", class: "link remove-accel", "aria-label": `Remove accelerometer ${n}` }, "Remove")),
  );
}

function setAccels(list) {
  fill($("#accel-body"), list.map((a, i) => accelRow(i, a)));
  updateRowButtons();
}

function readAccelRows() {
  return $$("#accel-body tr").map((tr) => $$(".accel-comp", tr).map((i) => i.value));
}

function updateRowButtons() {
  const pos = $$("#positions-body .remove-position");
  pos.forEach((b) => (b.disabled = pos.length <= 1));
  $("#add-position").disabled = pos.length >= 64;
  const acc = $$("#accel-body .remove-accel");
  acc.forEach((b) => (b.disabled = acc.length <= 1));
  $("#add-accel").disabled = acc.length >= 3;
}

function applyPreset(name) {
  const p = PRESETS[name];
  if (!p) return;
  setPositions(p.positions);
  for (const f of TIMING_FIELDS) $(`#${f.id}`).value = p[f.key];
}

// ---------------------------------------------------------------------------------
// Reading and checking the form

function fieldErrorNode(input) {
  let node = document.getElementById(`${input.id}-error`);
  if (!node) {
    node = el("span", { id: `${input.id}-error`, class: "field-error inline", role: "alert" });
    input.insertAdjacentElement("afterend", node);
    input.setAttribute("aria-describedby", node.id);
  }
  return node;
}

/**
 * Clears the form's error messages; a prediction (`keepStart`) keeps the station's
 * answers to the last Start ("Cannot start: run 7 is active", a refused acceptance
 * criterion), which it did not produce and would not show again. A prediction runs on
 * a timer after the view opens or a field changes: it used to clear a refusal just
 * after it appeared. Those answers go with the next Start, an edit of the form
 * ([`clearStartErrors`]) or the view opened afresh.
 */
function clearFieldErrors({ keepStart = false } = {}) {
  for (const n of $$("#new-run .field-error")) {
    if (keepStart && n.dataset.from === "start") continue;
    n.hidden = true;
    n.textContent = "";
    delete n.dataset.from;
  }
  for (const i of $$("#new-run [aria-invalid]")) {
    if (keepStart && i.dataset.invalidFrom === "start") continue;
    i.removeAttribute("aria-invalid");
    delete i.dataset.invalidFrom;
  }
}

/** Clears the answers to the last Start only (the request they answered has changed). */
function clearStartErrors() {
  for (const n of $$('#new-run .field-error[data-from="start"]')) {
    n.hidden = true;
    n.textContent = "";
    delete n.dataset.from;
  }
  for (const i of $$('#new-run [data-invalid-from="start"]')) {
    i.removeAttribute("aria-invalid");
    delete i.dataset.invalidFrom;
  }
}

/**
 * Shows `message` next to the form part `field` (an API field path) names; `from`
 * says who answered (`start`: the station, to Start; else the form or a prediction).
 */
function showFieldError(field, message, from = "form") {
  const f = field || "";
  let target = null;
  let input = null;
  if (f.startsWith("plan.positions")) target = $("#positions-error");
  else if (f.startsWith("imu.accelerometers")) target = $("#accel-error");
  else if (f.startsWith("imu.reference_offset_mm")) target = $("#offset-error");
  else if (f.startsWith("acceptance.nominal_rho_mm") || f === "acceptance") target = $("#nominal-error");
  else {
    input = $(`#new-run input[data-field="${CSS.escape(f)}"]`);
    if (input) target = fieldErrorNode(input);
  }
  if (!target) target = $("#form-error");
  target.textContent = message;
  target.hidden = false;
  target.dataset.from = from;
  if (input) {
    input.setAttribute("aria-invalid", "true");
    input.dataset.invalidFrom = from;
  }
  const m = f.match(/positions\[(\d+)\]\.(gamma|beta)/);
  if (m) $(`#pos-${Number(m[1]) + 1}-${m[2]}`)?.setAttribute("aria-invalid", "true");
  const a = f.match(/accelerometers\[(\d+)\]/);
  if (a) for (const i of $$(`#accel-body tr[data-accel="${Number(a[1]) + 1}"] input`)) i.setAttribute("aria-invalid", "true");
  return target;
}

function num(raw, what, { integer = false } = {}) {
  const s = String(raw).trim();
  if (s === "") throw new FieldProblem(null, `${what}: enter a number`);
  const v = Number(s);
  if (!Number.isFinite(v)) throw new FieldProblem(null, `${what}: "${s}" is not a number`);
  if (integer && !Number.isInteger(v)) throw new FieldProblem(null, `${what}: must be a whole number`);
  return v;
}

class FieldProblem extends Error {
  constructor(field, message) {
    super(message);
    this.field = field;
  }
}

/** The POST /api/runs body from the form; throws FieldProblem naming the field. */
function readRequest() {
  const plan = {};
  for (const f of TIMING_FIELDS) {
    const input = $(`#${f.id}`);
    try {
      plan[f.key] = num(input.value, input.labels[0]?.textContent || f.label, { integer: f.integer });
    } catch (e) {
      e.field = `plan.${f.key}`;
      throw e;
    }
  }
  const rows = readPositionRows();
  if (!rows.length) throw new FieldProblem("plan.positions", "Positions: add at least one position");
  plan.positions = rows.map(([g, b], i) => {
    try {
      return { gamma_deg: num(g, `Position ${i + 1}, γ`), beta_deg: num(b, `Position ${i + 1}, β`) };
    } catch (e) {
      e.field = `plan.positions[${i}]`;
      throw e;
    }
  });
  // Key order as in the contract, for a readable request.
  const orderedPlan = {
    positions: plan.positions,
    azimuths: plan.azimuths,
    static_dwell_s: plan.static_dwell_s,
    settle_s: plan.settle_s,
    rate_dps: plan.rate_dps,
    revolutions: plan.revolutions,
  };
  let offset;
  try {
    offset = ["x", "y", "z"].map((c) => num($(`#offset-${c}`).value, `ПО ${c}`));
  } catch (e) {
    e.field = "imu.reference_offset_mm";
    throw e;
  }
  const accelerometers = readAccelRows().map((vals, i) => {
    try {
      return { axis: vals.map((v, c) => num(v, `Accelerometer ${i + 1}, e${CHANNELS[c]}`)) };
    } catch (e) {
      e.field = `imu.accelerometers[${i}]`;
      throw e;
    }
  });
  if (!accelerometers.length) throw new FieldProblem("imu.accelerometers", "Accelerometers: add at least one");
  const label = $("#run-label").value.trim();
  const handover = readHandover();
  if (handover.problem) throw new FieldProblem(handover.problem.field, handover.problem.message);
  // The unit's serial from the handover fields, else the one the plan was designed for.
  const serial = designSerial();
  const extra = { ...handover.body };
  if (serial && !(extra.unit && extra.unit.serial)) extra.unit = { ...(extra.unit || {}), serial };
  return {
    ...(label ? { label } : {}),
    ...extra,
    plan: orderedPlan,
    imu: { accelerometers, reference_offset_mm: offset },
    ...(allowUnobservable() ? { allow_unobservable: true } : {}),
  };
}

/** The single-axis preset is blind by design; any other plan only with the checkbox. */
function allowUnobservable() {
  return $("#plan-preset").value === "source" || $("#allow-unobservable").checked;
}

const vec = (d) => `(${d.map((v) => fmt(v, 3)).join(", ")})`;

/** The note next to the positions: what an accepted blind plan does and does not see. */
function showBlindNote(p) {
  const note = $("#positions-note");
  const blind = Array.isArray(p.blind) ? p.blind : [];
  if (p.observable !== false || !blind.length) {
    note.hidden = true;
    note.textContent = "";
    return;
  }
  const seen = (Array.isArray(p.accelerometers) ? p.accelerometers : []).flatMap((a) =>
    CHANNELS.filter((_, j) => a.observable?.[j]).map((c) => `accelerometer ${a.index} ρ${c}`),
  );
  const unseen = blind.map((b) => `accelerometer ${b.accelerometer} along ${vec(b.direction)}`);
  note.textContent =
    `This plan observes only ${seen.length ? seen.join(", ") : "no component"}. ` +
    `Not observable (reported as such in the result): ${unseen.join("; ")}.`;
  note.hidden = false;
}

// ---------------------------------------------------------------------------------
// Prediction

function renderPrediction(p) {
  const accs = Array.isArray(p.accelerometers) ? p.accelerometers : [];
  const k = accs.find((a) => isNum(a.coverage_factor))?.coverage_factor ?? 2;
  const table = el(
    "table",
    { class: "result-table", id: "prediction-values", "data-testid": "prediction-values" },
    el("caption", {}, `Predicted expanded uncertainty U (k = ${fmt(k, 2).replace(/\.?0+$/, "")}) and standard uncertainty σ of ρ, mm`),
    el("thead", {}, el("tr", {}, el("th", { scope: "col" }, "Accelerometer"), CHANNELS.map((c) => el("th", { scope: "col" }, `ρ${c}`)))),
    el(
      "tbody",
      {},
      accs.map((a) =>
        el(
          "tr",
          {},
          el("th", { scope: "row" }, `${a.index}`),
          CHANNELS.map((c, j) => {
            const U = a.expanded_mm?.[j];
            const s = a.std_mm?.[j];
            return el(
              "td",
              { class: "num", dataset: { expanded: isNum(U) ? U : "" } },
              isNum(U) ? el("span", { class: "unc-main" }, `± ${fmt(U, digitsFor(U))}`) : el("span", { class: "muted" }, "not observable"),
              isNum(s) ? el("span", { class: "muted small" }, ` σ ${fmt(s, digitsFor(s))}`) : null,
            );
          }),
        ),
      ),
    ),
  );
  fill(
    $("#prediction-table"),
    el("p", { id: "prediction-noise", class: "small", dataset: { testid: "prediction-noise", source: p.noise?.source || "", run: p.noise?.run || "" } }, noiseSourceText(p.noise)),
    table,
  );
  const ends = new Date(Date.now() + (p.duration_s || 0) * 1000);
  fill(
    $("#predicted-duration"),
    duration(p.duration_s),
    el("span", { class: "muted" }, ` (if started now, done about ${ends.toLocaleTimeString(undefined, { hour: "2-digit", minute: "2-digit" })})`),
    el(
      "span",
      { class: "muted small duration-note", dataset: { testid: "duration-note" } },
      station() && station().simulated
        ? " — the time on real hardware; the built-in simulator at its default max speed runs as fast as the station reads, typically in seconds to a few minutes here."
        : " — the time on the table (sample clock), plus moves between positions.",
    ),
  );
  $("#prediction-status").textContent = p.observable === false ? "Some components are not observable with this plan." : "Every component is observable with this plan.";
  $("#prediction-status").className = p.observable === false ? "warn" : "ok";
}

function predictionUnavailable(message, cls = "warn") {
  $("#prediction-status").textContent = message;
  $("#prediction-status").className = cls;
  fill($("#prediction-table"));
  $("#predicted-duration").textContent = "—";
}

async function predictNow() {
  const seq = ++predictSeq;
  clearFieldErrors({ keepStart: true });
  let req;
  try {
    req = readRequest();
  } catch (e) {
    if (!(e instanceof FieldProblem)) throw e;
    showFieldError(e.field, e.message);
    predictionUnavailable(`No prediction until the form is complete: ${e.message}.`);
    return;
  }
  predictAbort?.abort();
  predictAbort = new AbortController();
  showBlindNote({});
  $("#prediction-status").textContent = "Computing…";
  $("#prediction-status").className = "muted";
  try {
    // The run is solved with its unit's latest noise run when it has one: predict with it too.
    const unitSerial = (req.unit && req.unit.serial) || "";
    const noiseRun = await noiseRunOf(unitSerial);
    if (seq !== predictSeq) return;
    const body = { plan: req.plan, imu: req.imu, ...(req.allow_unobservable ? { allow_unobservable: true } : {}), ...(noiseRun ? { serial: unitSerial } : {}) };
    const p = await post("/api/plan/predict", body, { signal: predictAbort.signal });
    if (seq !== predictSeq) return;
    renderPrediction(p);
    showBlindNote(p);
  } catch (e) {
    if (e.name === "AbortError" || seq !== predictSeq) return;
    if (e instanceof ApiError && e.status === 422) {
      // A refused plan (blind or out of range) is an answer, not a page error.
      const message = e.message.replace(/ \(POST [^)]*\)$/, "");
      const hint = /rank-deficient/.test(message) ? " Tick “accept unobservable directions” to run it anyway." : "";
      showFieldError(e.field || "plan.positions", `Refused: ${message}${hint}`);
      predictionUnavailable(`No prediction: the station refuses this plan (the reason is shown next to the ${e.field && !e.field.startsWith("plan.positions") ? "field it names" : "positions"}).`);
    } else {
      predictionUnavailable(`Prediction unavailable: ${e.message}`, "bad");
      showError(e, "Predicting the plan's uncertainty");
    }
  }
}

const predictSoon = debounce(predictNow, 350);

// ---------------------------------------------------------------------------------
// Start

async function start(ev) {
  ev.preventDefault();
  clearFieldErrors();
  let req;
  try {
    req = readRequest();
  } catch (e) {
    if (!(e instanceof FieldProblem)) throw e;
    showFieldError(e.field, e.message);
    return;
  }
  const btn = $("#start-run");
  btn.disabled = true;
  btn.textContent = "Starting…";
  try {
    const run = await post("/api/runs", req);
    onStarted(run);
  } catch (e) {
    const message = e.message;
    if (e instanceof ApiError && e.status === 422) {
      showFieldError(e.field, `Refused: ${message}`, "start").scrollIntoView({ block: "center" });
    } else if (e instanceof ApiError && e.status === 409) {
      showFieldError(null, `Cannot start: ${message}`, "start");
    } else {
      showFieldError(null, `Could not start the run: ${message}`, "start");
      showError(e, "Starting the run");
    }
  } finally {
    btn.disabled = false;
    btn.textContent = "Start run";
  }
}

function resetForm() {
  $("#plan-preset").value = "default";
  $("#allow-unobservable").checked = false;
  applyPreset("default");
  setAccels(DEFAULT_AXES);
  for (const c of ["x", "y", "z"]) $(`#offset-${c}`).value = "0";
  resetHandover();
  predictSoon();
}

/** Wires the form; `started(runBody)` is called after a 201. */
export function initNewRun(started) {
  onStarted = started;
  const form = $("#new-run");
  resetForm();
  form.addEventListener("submit", start);
  form.addEventListener("input", (ev) => {
    clearStartErrors();
    if (ev.target.matches(".pos-gamma, .pos-beta")) $("#plan-preset").value = "custom";
    // The unit's serial chooses the noise model (its latest noise run); the rest of the handover does not.
    if (ev.target.id === "unit-serial" || (ev.target.id !== "run-label" && !ev.target.closest("#handover-fieldset"))) predictSoon();
  });
  $("#plan-preset").addEventListener("change", (ev) => {
    if (ev.target.value !== "custom") applyPreset(ev.target.value);
    predictSoon();
  });
  $("#add-position").addEventListener("click", () => {
    const rows = readPositionRows();
    rows.push(["0", "0"]);
    setPositions(rows);
    $("#plan-preset").value = "custom";
    $(`#pos-${rows.length}-gamma`).focus();
    predictSoon();
  });
  $("#positions-body").addEventListener("click", (ev) => {
    const b = ev.target.closest(".remove-position");
    if (!b) return;
    const k = Number(b.closest("tr").dataset.position);
    const rows = readPositionRows().filter((_, i) => i !== k - 1);
    setPositions(rows);
    $("#plan-preset").value = "custom";
    ($(`#pos-${Math.min(k, rows.length)}-gamma`) || $("#add-position")).focus();
    predictSoon();
  });
  $("#add-accel").addEventListener("click", () => {
    const rows = readAccelRows();
    if (rows.length >= 3) return;
    rows.push(DEFAULT_AXES[rows.length].map(String));
    setAccels(rows);
    $(`#accel-${rows.length}-x`).focus();
    predictSoon();
  });
  $("#accel-body").addEventListener("click", (ev) => {
    const b = ev.target.closest(".remove-accel");
    if (!b) return;
    const n = Number(b.closest("tr").dataset.accel);
    setAccels(readAccelRows().filter((_, i) => i !== n - 1));
    $("#add-accel").focus();
    predictSoon();
  });
  $("#reset-form").addEventListener("click", resetForm);
}

/** Re-runs the prediction (when the form view is shown again). */
/** The form shown afresh (the New run view opened): an earlier Start's answer is stale. */
export function refreshPrediction() {
  clearStartErrors();
  predictSoon();
}

/** Fills the form with `plan` (a designed plan) and predicts it. */
export function applyPlan(plan) {
  $("#plan-preset").value = "custom";
  setPositions(plan.positions.map((p) => [p.gamma_deg, p.beta_deg]));
  for (const f of TIMING_FIELDS) $(`#${f.id}`).value = plan[f.key];
  predictSoon();
}
