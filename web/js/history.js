// History: every run (GET /api/runs, newest first) with label, date and state; each
// opens the run's page. A short list in the sidebar, the full table in its own view.

import { get } from "./api.js";
import { $, el, fill, stateBadge, when } from "./dom.js";
import { showError } from "./errors.js";

const SIDEBAR_ROWS = 8;
let runs = null;
let failing = false;

function link(r) {
  return el("a", { href: `#/runs/${encodeURIComponent(r.id)}`, class: "run-link" }, r.label ? r.label : `Run ${r.id}`);
}

function table(list, id) {
  return el(
    "table",
    { class: "history-table", id, "data-testid": id },
    el("thead", {}, el("tr", {}, ["Run", "Label", "Created", "Finished", "State"].map((h) => el("th", { scope: "col" }, h)))),
    el(
      "tbody",
      {},
      list.map((r) =>
        el(
          "tr",
          { dataset: { run: r.id, state: r.state } },
          el("td", { class: "num" }, el("a", { href: `#/runs/${encodeURIComponent(r.id)}` }, `#${r.id}`)),
          el("td", {}, r.label || el("span", { class: "muted" }, "(no label)")),
          el("td", {}, when(r.created_at)),
          el("td", {}, when(r.finished_at)),
          el("td", {}, stateBadge(r.state)),
        ),
      ),
    ),
  );
}

function render() {
  if (!runs) return;
  const side = $("#history-body");
  if (!runs.length) {
    fill(side, el("p", { class: "muted" }, "No runs yet. Start one from the form."));
    fill($("#history-full"), el("p", { class: "muted" }, "No runs yet."));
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
  fill($("#history-full"), table(runs, "history-table"));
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
  refreshHistory();
  setInterval(() => {
    if (!document.hidden) refreshHistory();
  }, 5000);
}
