// The run page's event log (GET /api/runs/{id}/log): what the station did and saw
// during the run — start, positions, CLR of a latched fault, STOP ALL, re-measured
// positions on resume, parking, the end — newest last. Polled while a run is shown.

import { ApiError, get } from "./api.js";
import { $, el, fill, when } from "./dom.js";

const POLL_MS = 2000;
let timer = 0;
let shown = null;
let lastCount = -1;

function runId() {
  const m = (location.hash || "").match(/^#\/runs\/([^/]+)$/);
  return m ? decodeURIComponent(m[1]) : null;
}

async function poll() {
  clearTimeout(timer);
  const id = runId();
  if (id !== shown) {
    shown = id;
    lastCount = -1;
    if ($("#run-log")) fill($("#run-log"), el("li", { class: "muted" }, "Loading the event log…"));
  }
  if (!id) return;
  try {
    const events = await get(`/api/runs/${encodeURIComponent(id)}/log`);
    if (id === shown && Array.isArray(events) && events.length !== lastCount) {
      lastCount = events.length;
      fill(
        $("#run-log"),
        events.length
          ? events.map((e) => el("li", { dataset: { kind: e.kind } }, el("span", { class: "muted small" }, `${when(e.at)} · ${e.kind} · `), e.message))
          : el("li", { class: "muted" }, "No events yet."),
      );
    }
  } catch (e) {
    // The run view shows the run's own errors; the log says why it has none.
    if (id === shown && lastCount < 0) {
      const missing = e instanceof ApiError && e.status === 404;
      fill($("#run-log"), el("li", { class: missing ? "muted" : "bad" }, missing ? `There is no run ${id}: no event log.` : `The event log could not be loaded: ${e.message}. Retrying.`));
      if (missing) return;
    }
  }
  timer = setTimeout(poll, document.hidden ? POLL_MS * 5 : POLL_MS);
}

export function startRunLog() {
  window.addEventListener("hashchange", poll);
  poll();
}
