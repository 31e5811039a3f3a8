// The technician's table panel (service-contract.md "The table outside a run"):
// per-axis angle and rate entry with large Move / Spin / Stop / Home buttons, Park,
// live angle and rate, the wiring in force, and a STOP that is always there: the
// header button and the Escape key, anywhere on the page (during a run it aborts the
// run). Controls are disabled, with the reason, while a run is active or the table is
// disconnected. Spinning asks for confirmation first.

import { post } from "./api.js";
import { $, el, fill, fmt, isNum } from "./dom.js";
import { showError } from "./errors.js";
import { closeDialogs, openDialog } from "./modal.js";
import { onStation, refreshStation, station } from "./station.js";

const ROLE = { outer: "outer (α, spun)", middle: "middle (β)", inner: "inner (γ, platter)" };
let built = false;
let spinDialog = null;
let geometryShown = "";

function status(text) {
  const s = $("#table-status");
  if (s) s.textContent = text;
}

async function send(path, body, what) {
  try {
    const r = await post(path, body);
    status(`${what}: accepted (${(r.commands || []).join("; ")})${r.aborted_run ? ` — run ${r.aborted_run} aborted` : ""}.`);
    refreshStation();
    return r;
  } catch (e) {
    status(`${what}: refused.`);
    showError(e, what);
    return null;
  }
}

/**
 * STOP: every axis, controlled; aborts the active run. Never asks: an open Spin or
 * Abort confirmation is closed as cancelled (the token dialog stays: STOP may need it).
 */
export function stopAll() {
  const sent = send("/api/table/stop", {}, "Stop every axis");
  closeDialogs((d) => d.id === "token-dialog");
  return sent;
}

function numberIn(id) {
  const v = $(`#${id}`).value.trim();
  if (v === "") return null;
  const n = Number(v);
  return Number.isFinite(n) ? n : NaN;
}

/** The role (outer/middle/inner) wired to controller axis `n`, from the geometry. */
function roleOf(geometry, n) {
  if (!geometry) return ["", "outer", "middle", "inner"][n];
  for (const r of ["outer", "middle", "inner"]) if (geometry[r] && geometry[r].controller_axis === n) return r;
  return "";
}

function confirmSpin(axis, dps) {
  return new Promise((resolve) => {
    $("#spin-what").textContent = `Spin controller axis ${axis} at ${fmt(dps, 2)} °/s?`;
    spinDialog.returnValue = "";
    spinDialog.addEventListener("close", () => resolve(spinDialog.returnValue === "spin"), { once: true });
    openDialog(spinDialog, "#spin-cancel");
  });
}

async function move(axis) {
  const deg = numberIn(`axis-${axis}-deg`);
  if (deg === null || Number.isNaN(deg)) {
    showError(`Axis ${axis}: enter the target angle in degrees`, "Move");
    $(`#axis-${axis}-deg`).focus();
    return;
  }
  await send("/api/table/move", { axis, deg }, `Move axis ${axis} to ${fmt(deg, 3)}°`);
}

async function spin(axis) {
  const dps = numberIn(`axis-${axis}-dps`);
  if (dps === null || Number.isNaN(dps)) {
    showError(`Axis ${axis}: enter the rate in °/s`, "Spin");
    $(`#axis-${axis}-dps`).focus();
    return;
  }
  if (!(await confirmSpin(axis, dps))) {
    status(`Spin axis ${axis}: cancelled.`);
    return;
  }
  await send("/api/table/rate", { axis, dps }, `Spin axis ${axis} at ${fmt(dps, 2)} °/s`);
}

function axisBlock(n) {
  return el(
    "fieldset",
    { class: "axis-ctl", id: `axis-${n}-ctl` },
    el("legend", {}, `Axis ${n} `, el("span", { class: "muted", id: `axis-${n}-role` })),
    el(
      "p",
      { class: "axis-live", "aria-live": "off" },
      el("span", { class: "big num", id: `axis-${n}-live-angle`, dataset: { testid: `table-axis-${n}-angle` } }, "—"),
      " ",
      el("span", { class: "num", id: `axis-${n}-live-rate`, dataset: { testid: `table-axis-${n}-rate` } }, "—"),
      " ",
      el("span", { class: "muted small", id: `axis-${n}-live-flags` }),
    ),
    el(
      "div",
      { class: "ctl-row" },
      el("label", { for: `axis-${n}-deg` }, "Angle, °"),
      el("input", { id: `axis-${n}-deg`, type: "number", step: "any", inputmode: "decimal", class: "ctl" }),
      el("button", { type: "button", class: "big-btn primary", id: `axis-${n}-move`, onclick: () => move(n) }, "Move"),
    ),
    el(
      "div",
      { class: "ctl-row" },
      el("label", { for: `axis-${n}-dps` }, "Rate, °/s"),
      el("input", { id: `axis-${n}-dps`, type: "number", step: "any", inputmode: "decimal", class: "ctl" }),
      el("button", { type: "button", class: "big-btn secondary", id: `axis-${n}-spin`, onclick: () => spin(n) }, "Spin…"),
    ),
    el(
      "div",
      { class: "ctl-row" },
      el("button", { type: "button", class: "big-btn danger", id: `axis-${n}-stop`, onclick: () => send("/api/table/stop", { axis: n }, `Stop axis ${n}`) }, `Stop axis ${n}`),
      el("button", { type: "button", class: "big-btn secondary", id: `axis-${n}-home`, onclick: () => send("/api/table/home", { axis: n }, `Home axis ${n}`) }, `Home axis ${n}`),
    ),
  );
}

function build() {
  const panel = $("#table-panel");
  if (!panel) return;
  fill(
    panel,
    el("h2", { id: "table-panel-h" }, "Table, manual control"),
    el(
      "p",
      { class: "hint" },
      "Angles are controller angles. ",
      el("strong", {}, "Esc"),
      " anywhere on this page (a dialog open too), or the red STOP button at the top, stops every axis (and aborts a run).",
    ),
    el("p", { id: "table-disabled", class: "note", role: "status", hidden: true }),
    el("div", { id: "table-axes" }, [1, 2, 3].map(axisBlock)),
    el(
      "div",
      { class: "ctl-row" },
      el("button", { type: "button", class: "big-btn secondary", id: "table-park", onclick: () => send("/api/table/park", {}, "Park") }, "Park"),
      el("button", { type: "button", class: "big-btn secondary", id: "table-home-all", onclick: () => send("/api/table/home", {}, "Home every axis") }, "Home all"),
    ),
    el("p", { id: "table-status", class: "muted small", role: "status", "aria-live": "polite" }),
    el("h3", { class: "sub" }, "Wiring in force"),
    el("dl", { class: "kv", id: "table-geometry" }),
  );
  spinDialog = el(
    "dialog",
    { id: "spin-dialog", "aria-labelledby": "spin-h" },
    el(
      "form",
      { method: "dialog" },
      el("h2", { id: "spin-h" }, "Spin the table?"),
      el("p", { id: "spin-what" }),
      el("p", {}, "Check that the unit is fastened and that nobody is within reach of the table. Esc or STOP stops it."),
      el(
        "div",
        { class: "actions" },
        el("button", { value: "cancel", id: "spin-cancel", class: "secondary big-btn" }, "Cancel"),
        el("button", { value: "spin", id: "spin-confirm", class: "primary big-btn" }, "Spin"),
      ),
    ),
  );
  document.body.append(spinDialog);
  built = true;
}

function render(s) {
  if (!built) return;
  const t = (s && s.table) || {};
  const g = s && s.geometry;
  let reason = "";
  if (t.connected === false) reason = `Controls disabled: the table is disconnected${t.error ? ` (${t.error})` : ""}.`;
  else if (s && s.active_run) reason = `Controls disabled: run ${s.active_run} is active and owns the table. STOP (or Esc) aborts it.`;
  const note = $("#table-disabled");
  note.textContent = reason;
  note.hidden = !reason;
  for (const b of document.querySelectorAll("#table-panel button, #table-panel input")) b.disabled = !!reason;
  $("#table-panel").dataset.disabled = reason ? "true" : "false";
  for (const a of t.axes || []) {
    const n = a.axis;
    if (!$(`#axis-${n}-live-angle`)) continue;
    $(`#axis-${n}-live-angle`).textContent = isNum(a.angle_deg) ? `${fmt(a.angle_deg, 3)}°` : "—";
    $(`#axis-${n}-live-rate`).textContent = isNum(a.rate_dps) ? `${fmt(a.rate_dps, 2)} °/s` : "—";
    const flags = [a.mode, a.in_position ? "in position" : null, a.at_rate ? "at rate" : null, a.moving ? "moving" : null, a.fault ? "FAULT" : null].filter(Boolean);
    $(`#axis-${n}-live-flags`).textContent = flags.join(" · ");
    const role = roleOf(g, n);
    $(`#axis-${n}-role`).textContent = role ? ROLE[role] : "";
  }
  const park = t.park_deg;
  if (Array.isArray(park)) $("#table-park").textContent = `Park (${park.map((v) => `${fmt(v, 1)}°`).join(", ")})`;
  // The wiring changes only with a restart: drawn once, not at every live update.
  const gKey = g ? JSON.stringify(g) : "";
  if (g && gKey !== geometryShown) {
    geometryShown = gKey;
    fill(
      $("#table-geometry"),
      ["outer", "middle", "inner"].flatMap((r) => {
        const m = g[r] || {};
        return [
          el("dt", {}, ROLE[r]),
          el("dd", { dataset: { role: r } }, `controller axis ${m.controller_axis}, sign ${m.sign > 0 ? "+1" : "−1"}, zero ${fmt(m.zero_offset_deg, 3)}°`),
        ];
      }),
    );
  }
}

export function initTable() {
  build();
  const stop = $("#table-stop-all");
  if (stop) stop.addEventListener("click", () => stopAll());
  // Esc anywhere, a dialog open or not, stops the table (and aborts a run) and closes
  // every dialog: seen in the capture phase, before any field or dialog handles it.
  document.addEventListener(
    "keydown",
    (ev) => {
      if (ev.key !== "Escape" || ev.repeat) return;
      ev.preventDefault();
      send("/api/table/stop", {}, "Stop every axis (Esc)");
      closeDialogs();
    },
    { capture: true },
  );
  onStation(render);
  render(station());
}
