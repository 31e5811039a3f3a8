// History: every run (GET /api/runs, newest first: every station's, on a lab database)
// with label, unit serial, kind, operator, dates, state, verdict and the station that
// made it; each opens the run's page (the serial its unit's). A short list in the
// sidebar, the full table in its own view with a filter box (serial, kind, label,
// operator, verdict, station: every word must match).

import { get } from "./api.js";
import { $, el, fill, stateBadge, when } from "./dom.js";
import { showError } from "./errors.js";

const SIDEBAR_ROWS = 8;
let runs = null;
let failing = false;

function link(r) {
  return el("a", { href: `#/runs/${encodeURIComponent(r.id)}`, class: "run-link" }, r.label ? r.label : `Run ${r.id}`);
}

const KIND = { lever_arm: "lever arm", noise: "noise" };

function verdictCell(v) {
  return v ? el("span", { class: `verdict verdict-${v}`, dataset: { verdict: v } }, String(v).toUpperCase()) : el("span", { class: "muted" }, "—");
}

/** Whether run `r` matches every word of the filter text. */
function matches(r, words) {
  if (!words.length) return true;
  const hay = [r.id, r.label, r.unit && r.unit.serial, r.unit && r.unit.model, r.kind, KIND[r.kind], r.operator, r.state, r.verdict, r.station].filter(Boolean).join(" ").toLowerCase();
  return words.every((w) => hay.includes(w));
}

function table(list, id) {
  return el(
    "table",
    { class: "history-table", id, "data-testid": id },
    el("thead", {}, el("tr", {}, ["Run", "Label", "Serial", "Kind", "Operator", "Created", "Finished", "State", "Verdict", "Station"].map((h) => el("th", { scope: "col" }, h)))),
    el(
      "tbody",
      {},
      list.map((r) => {
        const serial = r.unit && r.unit.serial;
        return el(
          "tr",
          { dataset: { run: r.id, state: r.state, kind: r.kind || "", serial: serial || "", verdict: r.verdict || "", station: r.station || "" } },
          el("td", { class: "num" }, el("a", { href: `#/runs/${encodeURIComponent(r.id)}` }, `#${r.id}`)),
          el("td", {}, r.label || el("span", { class: "muted" }, "(no label)")),
          el("td", { class: "serial" }, serial ? el("a", { href: `#/units/${encodeURIComponent(serial)}` }, serial) : el("span", { class: "muted" }, "—")),
          el("td", { class: "kind" }, KIND[r.kind] || r.kind || "—"),
          el("td", { class: "operator" }, r.operator || el("span", { class: "muted" }, "—")),
          el("td", {}, when(r.created_at)),
          el("td", {}, when(r.finished_at)),
          el("td", {}, stateBadge(r.state)),
          el("td", { class: "verdict-cell" }, verdictCell(r.verdict)),
          el("td", { class: "station" }, r.station || el("span", { class: "muted" }, "—")),
        );
      }),
    ),
  );
}

function filterWords() {
  const box = $("#history-filter");
  return box ? box.value.trim().toLowerCase().split(/\s+/).filter(Boolean) : [];
}

function renderFull() {
  const full = $("#history-full");
  if (!runs.length) {
    fill(full, el("p", { class: "muted" }, "No runs yet."));
    return;
  }
  const words = filterWords();
  const shown = runs.filter((r) => matches(r, words));
  fill(
    full,
    el("p", { class: "muted small", id: "history-count", role: "status" }, words.length ? `${shown.length} of ${runs.length} runs match.` : `${runs.length} runs.`),
    shown.length ? table(shown, "history-table") : el("p", { class: "muted", id: "history-none" }, "No run matches the filter."),
  );
}

function render() {
  if (!runs) return;
  const side = $("#history-body");
  renderFull();
  if (!runs.length) {
    fill(side, el("p", { class: "muted" }, "No runs yet. Start one from the form."));
    return;
  }
  fill(
    side,
    el(
      "ul",
      { class: "history-list", id: "history-list" },
      runs.slice(0, SIDEBAR_ROWS).map((r) =>
        el(
          "li",
          { dataset: { run: r.id } },
          link(r),
          " ",
          stateBadge(r.state),
          el("span", { class: "muted small" }, ` #${r.id} · ${when(r.created_at)}`),
        ),
      ),
    ),
    el("p", {}, el("a", { href: "#/history" }, `All runs (${runs.length})`)),
  );
}

export async function refreshHistory() {
  try {
    const list = await get("/api/runs");
    runs = Array.isArray(list) ? list : [];
    failing = false;
    render();
  } catch (e) {
    if (!failing) showError(e, "Loading the list of runs");
    failing = true;
    if (!runs) fill($("#history-body"), el("p", { class: "bad" }, `The list of runs could not be loaded: ${e.message}`));
  }
}

export function startHistory() {
  const box = $("#history-filter");
  if (box) box.addEventListener("input", () => runs && renderFull());
  refreshHistory();
  setInterval(() => {
    if (!document.hidden) refreshHistory();
  }, 5000);
}
