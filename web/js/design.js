// "Design for this unit" in New run: the unit's serial and a time budget; its latest
// noise run (GET /api/units/{serial}/noise) or a form to record one (POST /api/runs
// with "kind": "noise"); the designed plan (POST /api/plan/design) with its predicted
// worst U beside the default plan's and what limits it; one click fills the form.

import { ApiError, get, post } from "./api.js";
import { $, debounce, digitsFor, duration, el, fill, fmt, isNum, when } from "./dom.js";
import { showError } from "./errors.js";

let usePlan = () => {};
let onStarted = () => {};
let designed = null;
let seq = 0;
/** The serial of the last look-up: leaving the field unchanged looks nothing up again. */
let looked = null;

const serial = () => $("#design-serial").value.trim();

const NOISE_TTL_MS = 1000;
const noiseRuns = new Map(); // serial → { at, run: Promise<string|null> }

/**
 * The id of unit `s`'s latest completed noise run, or null (GET /api/runs?serial=, which
 * answers 200 whatever the unit; cached a second, and until the view changes). The prediction and the design
 * both use that run's noise model when there is one (POST …{"serial": s}).
 */
export function noiseRunOf(s) {
  if (!s) return Promise.resolve(null);
  const hit = noiseRuns.get(s);
  if (hit && Date.now() - hit.at < NOISE_TTL_MS) return hit.run;
  const run = get(`/api/runs?serial=${encodeURIComponent(s)}`)
    .then((runs) => {
      const n = (Array.isArray(runs) ? runs : []).find((r) => r.kind === "noise" && r.state === "completed");
      return n ? String(n.id) : null;
    })
    .catch(() => null);
  noiseRuns.set(s, { at: Date.now(), run });
  return run;
}

/** Which noise model a prediction or design used (`noise` of its answer), in words. */
export function noiseSourceText(n) {
  if (!n) return "";
  const figures = `white noise ${fmt(n.white_ug_rthz, 1)} µg/√Hz, bias random walk ${fmt(n.bias_walk_ug_rts, 3)} µg/√s`;
  if (n.source === "noise_run") return `Noise model: the unit's noise run ${n.run} (${figures}).`;
  if (n.source === "request") return `Noise model: as given with the request (${figures}).`;
  return `Noise model: the station's defaults (--noise-* flags: ${figures}); give the unit's serial with a noise run to use its own.`;
}

function status(text, cls = "muted") {
  const p = $("#design-status");
  p.textContent = text;
  p.className = cls;
}

async function lookUp() {
  const my = ++seq;
  designed = null;
  fill($("#design-result"));
  fill($("#design-noise"));
  $("#noise-run-form").hidden = true;
  const s = serial();
  looked = s;
  if (!s) {
    status("Enter the unit's serial to design a plan for its measured noise.");
    return;
  }
  status(`Looking for the latest noise run of ${s}…`);
  try {
    const n = await get(`/api/units/${encodeURIComponent(s)}/noise`);
    if (my !== seq) return;
    const accs = n.result?.accelerometers || [];
    const worstN = Math.max(...accs.map((a) => a.white_ug_rthz));
    const worstK = Math.max(...accs.map((a) => a.bias_walk_ug_rts));
    fill(
      $("#design-noise"),
      "Latest noise run: ",
      el("a", { href: `#/runs/${encodeURIComponent(n.run)}`, id: "design-noise-link" }, `run ${n.run}`),
      ` (${when(n.finished_at)}): white noise ${fmt(worstN, 1)} µg/√Hz, bias random walk ${fmt(worstK, 3)} µg/√s (the worst accelerometer).`,
    );
    status("Ready to design.", "ok");
    $("#design-run").disabled = false;
  } catch (e) {
    if (my !== seq) return;
    if (e instanceof ApiError && e.status === 404) {
      status(`${s} has no completed noise run yet: record one first (the IMU at rest, the table stopped).`, "warn");
      $("#noise-run-form").hidden = false;
      $("#design-run").disabled = true;
    } else {
      status(`Could not look up the unit: ${e.message}`, "bad");
    }
  }
}

async function recordNoise() {
  const s = serial();
  const d = Number($("#noise-duration").value);
  const btn = $("#noise-start");
  btn.disabled = true;
  try {
    const label = $("#run-label").value.trim();
    const run = await post("/api/runs", { kind: "noise", duration_s: d, unit: { serial: s }, ...(label ? { label } : { label: `noise of ${s}` }) });
    onStarted(run);
  } catch (e) {
    status(`Could not start the noise run: ${e.message}`, "bad");
    if (!(e instanceof ApiError && e.status >= 400 && e.status < 500)) showError(e, "Starting the noise run");
  } finally {
    btn.disabled = false;
  }
}

async function design() {
  const s = serial();
  const budget = Number($("#design-budget").value);
  const btn = $("#design-run");
  btn.disabled = true;
  status("Designing…");
  try {
    const imu = readImu();
    const d = await post("/api/plan/design", { time_budget_s: budget, serial: s, ...(imu ? { imu } : {}) });
    designed = d;
    renderDesign(d);
    status("Designed.", "ok");
  } catch (e) {
    status(`No design: ${e.message.replace(/ \(POST [^)]*\)$/, "")}`, e instanceof ApiError && e.status === 422 ? "warn" : "bad");
  } finally {
    btn.disabled = false;
  }
}

/** The IMU layout of the form, when it reads cleanly (else the default layout). */
function readImu() {
  try {
    const rows = Array.from(document.querySelectorAll("#accel-body tr")).map((tr) => Array.from(tr.querySelectorAll(".accel-comp")).map((i) => Number(i.value)));
    const off = ["x", "y", "z"].map((c) => Number($(`#offset-${c}`).value));
    if (!rows.length || rows.flat().some((v) => !Number.isFinite(v)) || off.some((v) => !Number.isFinite(v))) return null;
    return { accelerometers: rows.map((axis) => ({ axis })), reference_offset_mm: off };
  } catch {
    return null;
  }
}

const mm = (v) => (isNum(v) ? `${fmt(v, digitsFor(v))} mm` : "—");

function renderDesign(d) {
  const p = d.plan;
  const def = d.default_plan;
  const table = el(
    "table",
    { class: "result-table", id: "design-table", "data-testid": "design-table" },
    el("caption", {}, "Designed plan beside the default plan, same noise model"),
    el("thead", {}, el("tr", {}, el("th", { scope: "col" }, ""), el("th", { scope: "col" }, "Designed"), el("th", { scope: "col" }, "Default"))),
    el(
      "tbody",
      {},
      el("tr", {}, el("th", { scope: "row" }, "Worst expanded U (k = 2)"), el("td", { class: "num", id: "design-worst-u", "data-testid": "design-worst-u" }, mm(d.worst_expanded_mm)), el("td", { class: "num", id: "default-worst-u", "data-testid": "default-worst-u" }, mm(def.worst_expanded_mm))),
      el("tr", {}, el("th", { scope: "row" }, "Duration"), el("td", { class: "num" }, duration(d.predicted.duration_s)), el("td", { class: "num" }, `${duration(def.duration_s)}${def.fits_budget ? "" : " (over the budget)"}`)),
      el("tr", {}, el("th", { scope: "row" }, "Rate"), el("td", { class: "num" }, `${fmt(p.rate_dps, 0)} °/s × ${p.revolutions} revolutions`), el("td", { class: "num" }, "90 °/s × 64 revolutions")),
      el("tr", {}, el("th", { scope: "row" }, "Static"), el("td", { class: "num" }, `${p.azimuths} azimuths × ${fmt(p.static_dwell_s, 1)} s, settle ${fmt(p.settle_s, 1)} s`), el("td", { class: "num" }, "8 azimuths × 60 s, settle 5 s")),
      el("tr", {}, el("th", { scope: "row" }, "Positions"), el("td", { class: "num" }, `${p.positions.length}${p.positions.length > 5 ? ` (the five default positions, ${p.positions.length / 5} cycles)` : ""}`), el("td", { class: "num" }, "5")),
    ),
  );
  const warnings = Array.isArray(d.warnings) ? d.warnings : [];
  fill(
    $("#design-result"),
    el("p", { id: "design-noise-used", class: "small", dataset: { testid: "design-noise-used", source: d.noise?.source || "", run: d.noise?.run || "" } }, noiseSourceText(d.noise)),
    warnings.length
      ? el("ul", { id: "design-warnings", class: "note", role: "alert", dataset: { testid: "design-warnings" } }, warnings.map((w) => el("li", {}, `${w}.`)))
      : null,
    table,
    el("p", { id: "design-why", "data-testid": "design-why" }, `Why: ${d.limiting.explanation}.`),
    el("button", { type: "button", id: "design-use", class: "primary", onclick: () => usePlan(designed.plan) }, "Use this plan"),
  );
}

/** Wires the panel; `apply(plan)` fills the form, `started(run)` follows a new run. */
export function initDesign(apply, started) {
  usePlan = apply;
  onStarted = started;
  const ifChanged = () => {
    if (serial() !== looked) lookUp();
  };
  $("#design-serial").addEventListener("input", debounce(ifChanged, 400));
  $("#design-serial").addEventListener("change", ifChanged);
  $("#design-run").addEventListener("click", design);
  $("#noise-start").addEventListener("click", recordNoise);
  // Back on New run (after a noise run, say): the unit's latest noise run afresh.
  window.addEventListener("hashchange", () => {
    // A noise run may have ended meanwhile: look the units' noise runs up afresh.
    noiseRuns.clear();
    if (!location.hash || location.hash === "#/new") lookUp();
  });
  lookUp();
}

/** The serial entered for the unit (also sent with a calibration run). */
export const designSerial = () => ($("#design-serial") ? serial() : "");
