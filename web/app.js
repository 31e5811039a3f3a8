// The technician's page: routing between the New run form, a run (live, then its
// result) and the history; the station panel and history list are always visible.
// Talks only to the public API (service-contract.md, ARCHITECTURE.md).

import { onTokenNeeded } from "./js/api.js";
import { $ } from "./js/dom.js";
import { openDialog } from "./js/modal.js";
import "./js/errors.js";
import { refreshHistory, startHistory } from "./js/history.js";
import { initDesign } from "./js/design.js";
import { applyPlan, initNewRun, refreshPrediction } from "./js/newrun.js";
import { initRun, leaveRun, onRunChange, showRun } from "./js/run.js";
import { showUnit } from "./js/handover.js";
import { onStation, refreshStation, startStation, station } from "./js/station.js";
import { startRunLog } from "./js/runlog.js";
import { initTable } from "./js/table.js";

const VIEWS = ["view-new", "view-run", "view-history", "view-unit"];
let shownRun = null;

function show(view) {
  for (const v of VIEWS) $(`#${v}`).hidden = v !== view;
  $("#nav-new").toggleAttribute("aria-current", view === "view-new");
  $("#nav-history").toggleAttribute("aria-current", view === "view-history");
}

function route() {
  routeView();
  activeRunBanner(station());
}

function routeView() {
  const hash = location.hash || "#/new";
  const m = hash.match(/^#\/runs\/([^/]+)$/);
  if (m) {
    const id = decodeURIComponent(m[1]);
    show("view-run");
    document.title = `Run ${id} · calibration station`;
    if (shownRun !== id) {
      shownRun = id;
      showRun(id);
    }
    return;
  }
  shownRun = null;
  leaveRun();
  const unit = hash.match(/^#\/units\/([^/]+)$/);
  if (unit) {
    const serial = decodeURIComponent(unit[1]);
    show("view-unit");
    document.title = `Unit ${serial} · calibration station`;
    showUnit(serial);
  } else if (hash === "#/history") {
    show("view-history");
    document.title = "History · calibration station";
    refreshHistory();
  } else {
    show("view-new");
    document.title = "New run · calibration station";
    refreshPrediction();
  }
}

function focusMain() {
  const main = $("#main");
  if (main && document.activeElement === document.body) main.focus({ preventScroll: true });
}

// A banner pointing at the active run when the page shows something else.
function activeRunBanner(s) {
  const b = $("#active-run-banner");
  const id = s && s.active_run;
  if (id && shownRun !== String(id)) {
    b.replaceChildren(`Run ${id} is active on the station. `, Object.assign(document.createElement("a"), { href: `#/runs/${encodeURIComponent(id)}`, textContent: "Follow it live" }));
    b.hidden = false;
  } else {
    b.hidden = true;
  }
}
onStation(activeRunBanner);

onTokenNeeded(
  () =>
    new Promise((resolve) => {
      const dlg = $("#token-dialog");
      const input = $("#token-input");
      // A second request needing the token while the dialog is open waits for the same answer.
      if (!dlg.open) {
        input.value = "";
        dlg.returnValue = "";
      }
      dlg.addEventListener("close", () => resolve(dlg.returnValue === "ok" ? input.value.trim() : ""), { once: true });
      openDialog(dlg, "#token-input");
    }),
);
$("#token-cancel").addEventListener("click", () => $("#token-dialog").close("cancel"));
$("#print-run").addEventListener("click", () => window.print());

initNewRun((run) => {
  refreshHistory();
  location.hash = `#/runs/${encodeURIComponent(run.id)}`;
});
initDesign(applyPlan, (run) => {
  refreshHistory();
  location.hash = `#/runs/${encodeURIComponent(run.id)}`;
});
initRun();
onRunChange(() => {
  refreshHistory();
  refreshStation();
});
initTable();
startRunLog();
startStation();
startHistory();
window.addEventListener("hashchange", () => {
  route();
  focusMain();
});
route();
$("#boot-fallback").remove();
document.body.dataset.ready = "true";
