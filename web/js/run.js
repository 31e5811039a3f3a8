// One run: the live view over SSE (GET /api/runs/{id}/events: `progress`, `end`) with
// steps, progress, time remaining, live accelerometer plot and counters, Abort/Resume;
// then the result (GET /api/runs/{id}/result) with tables, budget and plots.

import { ApiError, get, post } from "./api.js";
import { $, ACTIVE, digitsFor, duration, el, fill, fmt, isNum, stateBadge, when } from "./dom.js";
import { showError } from "./errors.js";
import { openDialog } from "./modal.js";
import { COLORS, draw } from "./plot.js";
import { countersList } from "./station.js";
import { handoverResultSection, renderHandoverRun } from "./handover.js";
import { renderNoiseResult } from "./allan.js";

const LIVE_POINTS = 600;
const COMP = ["x", "y", "z"];

let current = null; // { id, es, run, steps, live: [], stepIndex, pollTimer, plotQueued, resultShown }
let onChange = () => {};

/** `fn()` is called when a run starts or ends (the history refreshes). */
export function onRunChange(fn) {
  onChange = fn;
}

function close() {
  if (!current) return;
  current.closed = true;
  current.es?.close();
  clearTimeout(current.pollTimer);
  current = null;
}

export function leaveRun() {
  close();
}

// ---------------------------------------------------------------------------------
// Header, progress, steps

function renderRun(run) {
  const c = current;
  c.run = run;
  $("#run-id").textContent = run.id;
  $("#run-label-text").textContent = run.label ? `· ${run.label}` : "";
  fill($("#run-state"), stateBadge(run.state));
  $("#run-state").dataset.state = run.state;
  const times = [`created ${when(run.created_at)}`];
  if (run.started_at) times.push(`started ${when(run.started_at)}`);
  if (run.finished_at) times.push(`finished ${when(run.finished_at)}`);
  const plan = run.plan || {};
  if (Array.isArray(plan.positions))
    times.push(
      `${plan.positions.length} position${plan.positions.length === 1 ? "" : "s"}, ${plan.azimuths} azimuths × ${plan.static_dwell_s} s, ${plan.revolutions} rev at ${plan.rate_dps} °/s`,
    );
  $("#run-times").textContent = times.join(" · ");
  renderHandoverRun(run);

  const p = run.progress || {};
  const frac = isNum(p.fraction) ? Math.min(1, Math.max(0, p.fraction)) : 0;
  const bar = $("#progress");
  bar.value = frac;
  bar.dataset.fraction = String(frac);
  $("#progress-pct").textContent = `${(frac * 100).toFixed(1)} %`;
  $("#progress-text").textContent = p.step || run.state;
  const active = ACTIVE.has(run.state);
  $("#eta").textContent = active
    ? isNum(p.eta_s)
      ? `about ${duration(p.eta_s)} remaining`
      : "time remaining unknown"
    : run.state === "completed"
      ? "done"
      : `stopped (${run.state})`;

  const err = $("#run-error");
  if (run.error) {
    err.textContent = `${run.state === "failed" ? "The run failed" : "Note"}: ${run.error}`;
    err.hidden = false;
  } else {
    err.hidden = true;
  }
  $("#abort-run").hidden = !active;
  // The server resumes interrupted and failed runs from their first incomplete step.
  $("#resume-run").hidden = !(run.state === "interrupted" || run.state === "failed");
  const samples = $("#download-samples");
  samples.href = `/api/runs/${encodeURIComponent(run.id)}/samples.csv`;
  samples.setAttribute("download", `run-${run.id}-samples.csv`);
  const parquet = $("#download-samples-parquet");
  parquet.href = `/api/runs/${encodeURIComponent(run.id)}/samples.parquet`;
  parquet.setAttribute("download", `run-${run.id}-samples.parquet`);
  $("#live-panel").hidden = !active && !c.live.length;
}

function stepText(s) {
  const pos = `k = ${s.position} (γ ${fmt(s.gamma_deg, 1)}°, β ${fmt(s.beta_deg, 1)}°)`;
  if (s.kind === "rotation") {
    const plan = current?.run?.plan || {};
    return `${pos} · rotation${isNum(plan.revolutions) ? `, ${plan.revolutions} rev at ${plan.rate_dps} °/s` : ""}`;
  }
  return `${pos} · static, azimuth ${isNum(s.azimuth_deg) ? fmt(s.azimuth_deg, 1) + "°" : "?"}`;
}

function renderSteps() {
  const c = current;
  const list = $("#steps");
  const idx = c.run?.progress?.step_index;
  const active = ACTIVE.has(c.run?.state);
  if (!c.steps.length) {
    fill(list, el("li", { class: "muted" }, "No steps recorded."));
    return;
  }
  let currentLi = null;
  // An ended run that did not complete stopped at its first step not done.
  const stopAt = !active && c.run && c.run.state !== "completed" ? c.steps.find((s) => s.state !== "done")?.index : undefined;
  fill(
    list,
    c.steps.map((s) => {
      // The SSE step index is fresher than the last /steps reply.
      let state = s.state;
      if (active && isNum(idx)) state = s.index < idx ? "done" : s.index === idx ? "running" : state === "done" ? "done" : "pending";
      const isCurrent = active && s.index === idx;
      const li = el(
        "li",
        {
          class: `step step-${state}${isCurrent ? " current" : ""}`,
          "aria-current": isCurrent ? "step" : null,
          dataset: { index: s.index, state },
        },
        el("span", { class: "step-mark", "aria-hidden": "true" }, state === "done" ? "✓" : isCurrent ? "▶" : "·"),
        el("span", { class: "step-text" }, stepText(s)),
        el(
          "span",
          { class: "step-meta muted" },
          state === "running" && active ? "in progress" : s.index === stopAt ? `stopped here (run ${c.run?.state || "ended"})` : state,
          s.samples ? ` · ${s.samples.toLocaleString("en-US")} samples` : "",
          s.lost ? el("span", { class: "warn" }, ` · ${s.lost} lost`) : "",
        ),
      );
      if (isCurrent) currentLi = li;
      return li;
    }),
  );
  // The list is the items' offset parent (position: relative): keep the current step in view.
  if (currentLi) list.scrollTop = Math.max(0, currentLi.offsetTop - list.clientHeight / 3);
}

async function loadSteps() {
  const c = current;
  try {
    const steps = await get(`/api/runs/${encodeURIComponent(c.id)}/steps`);
    if (c !== current) return;
    c.steps = Array.isArray(steps) ? steps : [];
    renderSteps();
  } catch (e) {
    if (c === current) showError(e, `Loading the steps of run ${c.id}`);
  }
}

// ---------------------------------------------------------------------------------
// Live

function queuePlot() {
  const c = current;
  if (c.plotQueued) return;
  c.plotQueued = true;
  requestAnimationFrame(() => {
    c.plotQueued = false;
    if (c !== current) return;
    drawLive();
  });
}

function drawLive() {
  const pts = current.live;
  draw($("#live-plot"), {
    xLabel: "sample index",
    empty: "Waiting for live samples…",
    panels: [0, 1, 2].map((i) => ({
      yLabel: `a${COMP[i]}, m/s²`,
      series: [{ color: COLORS[i], points: pts.map((p) => ({ x: p.x, y: p.a[i] })) }],
    })),
  });
}

function onProgress(body) {
  const c = current;
  const prevIdx = c.run?.progress?.step_index;
  const prevState = c.run?.state;
  renderRun(body);
  const live = body.live;
  if (live && isNum(live.index) && Array.isArray(live.accel_mps2)) {
    const last = c.live[c.live.length - 1];
    if (!last || live.index > last.x) {
      c.live.push({ x: live.index, a: live.accel_mps2 });
      if (c.live.length > LIVE_POINTS) c.live.splice(0, c.live.length - LIVE_POINTS);
      queuePlot();
    }
  }
  if (body.counters) fill($("#live-counters"), countersList(body.counters));
  if (body.progress?.step_index !== prevIdx || body.state !== prevState) {
    renderSteps();
    loadSteps();
  }
}

async function onEnd(body) {
  const c = current;
  c.es?.close();
  c.es = null;
  $("#sse-status").textContent = "";
  renderRun(body);
  await loadSteps();
  onChange();
  if (body.state === "completed") await loadResult();
}

function openEvents() {
  const c = current;
  const es = new EventSource(`/api/runs/${encodeURIComponent(c.id)}/events`);
  c.es = es;
  const parse = (ev) => {
    try {
      return JSON.parse(ev.data);
    } catch (e) {
      showError(`The station sent an unreadable ${ev.type} event: ${e.message}`, `Run ${c.id}`);
      return null;
    }
  };
  es.addEventListener("open", () => {
    if (c === current) $("#sse-status").textContent = "live";
  });
  es.addEventListener("progress", (ev) => {
    if (c !== current) return;
    const b = parse(ev);
    if (b) onProgress(b);
  });
  es.addEventListener("end", (ev) => {
    if (c !== current) return;
    const b = parse(ev);
    if (b) onEnd(b);
  });
  es.addEventListener("error", () => {
    if (c !== current || c.es !== es) return;
    if (es.readyState === EventSource.CLOSED) {
      // The browser gave up (e.g. a 4xx): poll the run instead.
      c.es = null;
      $("#sse-status").textContent = "live updates lost; polling every 2 s";
      pollRun();
    } else {
      $("#sse-status").textContent = "live connection interrupted; reconnecting…";
    }
  });
}

async function pollRun() {
  const c = current;
  if (!c || c.closed) return;
  try {
    const run = await get(`/api/runs/${encodeURIComponent(c.id)}`);
    if (c !== current) return;
    if (ACTIVE.has(run.state)) {
      onProgress(run);
      c.pollTimer = setTimeout(pollRun, 2000);
    } else {
      onEnd(run);
    }
  } catch (e) {
    if (c !== current) return;
    showError(e, `Following run ${c.id}`);
    c.pollTimer = setTimeout(pollRun, 5000);
  }
}

// ---------------------------------------------------------------------------------
// Result

function valueCell(v, U, s, testid, observable) {
  if (!observable || !isNum(v)) {
    return el("td", { class: "num value-cell unobservable", dataset: { testid, value: "", expanded: "" } }, el("span", { class: "muted" }, "not observable"));
  }
  const d = digitsFor(U);
  return el(
    "td",
    { class: "num value-cell", dataset: { testid, value: v, expanded: isNum(U) ? U : "", std: isNum(s) ? s : "" } },
    el("span", { class: "val" }, fmt(v, d)),
    " ",
    el("span", { class: "unc" }, isNum(U) ? `± ${fmt(U, d)}` : "± —"),
    isNum(s) ? el("span", { class: "std muted" }, `σ ${fmt(s, digitsFor(s))}`) : null,
  );
}

function resultTable(accs, key, id, caption, testid) {
  return el(
    "table",
    { class: "result-table", id, "data-testid": id },
    el("caption", {}, caption),
    el(
      "thead",
      {},
      el("tr", {}, el("th", { scope: "col" }, "Accelerometer (axis)"), COMP.map((c) => el("th", { scope: "col" }, `${key === "rho_mm" ? "ρ" : "ρ0"}${c}, mm`)), el("th", { scope: "col" }, "k")),
    ),
    el(
      "tbody",
      {},
      accs.map((a) =>
        el(
          "tr",
          { dataset: { accel: a.index } },
          el("th", { scope: "row" }, `${a.index} `, el("span", { class: "muted" }, `(${(a.axis || []).map((v) => fmt(v, 3)).join(", ")})`)),
          COMP.map((_, j) => valueCell(a[key]?.[j], a.expanded_mm?.[j], a.std_mm?.[j], testid, a.observable ? a.observable[j] !== false : true)),
          el("td", { class: "num" }, isNum(a.coverage_factor) ? fmt(a.coverage_factor, 2) : "—"),
        ),
      ),
    ),
  );
}

function budgetTables(result) {
  const budgets = Array.isArray(result.budget) ? result.budget : [];
  if (!budgets.length) return el("p", { class: "muted" }, "The result has no uncertainty budget.");
  const byIndex = new Map((result.accelerometers || []).map((a) => [a.index, a]));
  return el(
    "div",
    { class: "budget-grid", id: "budget" },
    budgets.map((b) => {
      const acc = byIndex.get(b.index) || {};
      return el(
        "table",
        { class: "budget-table", dataset: { accel: b.index } },
        el("caption", {}, `Accelerometer ${b.index}: standard uncertainty contributions, mm`),
        el("thead", {}, el("tr", {}, el("th", { scope: "col" }, "Source"), el("th", { scope: "col" }, "Type"), COMP.map((c) => el("th", { scope: "col" }, c)), el("th", { scope: "col" }, "ν"))),
        el(
          "tbody",
          {},
          (b.terms || []).map((t) =>
            el(
              "tr",
              {},
              el("th", { scope: "row" }, t.name),
              el("td", {}, t.type ?? t.kind ?? ""),
              COMP.map((_, j) => el("td", { class: "num" }, isNum(t.std_mm?.[j]) ? fmt(t.std_mm[j], digitsFor(t.std_mm[j])) : "—")),
              el("td", { class: "num" }, isNum(t.dof) ? fmt(t.dof, 0) : "∞"),
            ),
          ),
        ),
        el(
          "tfoot",
          {},
          el(
            "tr",
            {},
            el("th", { scope: "row" }, "Combined σ"),
            el("td", {}, ""),
            COMP.map((_, j) => el("td", { class: "num" }, isNum(acc.std_mm?.[j]) ? fmt(acc.std_mm[j], digitsFor(acc.std_mm[j])) : "—")),
            el("td", { class: "num" }, ""),
          ),
          el(
            "tr",
            {},
            el("th", { scope: "row" }, `Expanded U (k = ${isNum(acc.coverage_factor) ? fmt(acc.coverage_factor, 2) : "2"})`),
            el("td", {}, ""),
            COMP.map((_, j) => el("td", { class: "num" }, isNum(acc.expanded_mm?.[j]) ? fmt(acc.expanded_mm[j], digitsFor(acc.expanded_mm[j])) : "—")),
            el("td", { class: "num" }, ""),
          ),
        ),
      );
    }),
  );
}

function positionLabel(result, k) {
  const r = (result.residuals || []).find((p) => p.position === k);
  return r ? `k = ${k} (γ ${fmt(r.gamma_deg, 0)}°, β ${fmt(r.beta_deg, 0)}°)` : `k = ${k}`;
}

function perRevolutionSection(result) {
  const per = Array.isArray(result.per_revolution) ? result.per_revolution : [];
  const accs = result.accelerometers || [];
  if (!per.length || !accs.length) return el("p", { class: "muted" }, "No per-revolution estimates in this result.");
  const canvas = el("canvas", { id: "per-rev-plot", width: 900, height: 520, role: "img", "aria-label": "Per-revolution estimates of the lever-arm projection at each position" });
  const select = el(
    "select",
    { id: "per-rev-accel", class: "inline-select" },
    accs.map((a) => el("option", { value: a.index }, `Accelerometer ${a.index}`)),
  );
  const redraw = () => {
    const n = Number(select.value);
    const ai = accs.findIndex((a) => a.index === n);
    const rho0 = accs[ai]?.rho0_mm;
    const panels = per
      .filter((p) => p.directions?.[ai])
      .map((p, pi) => {
        const dir = p.directions[ai];
        const pts = (p.revolutions || []).map((r) => ({ x: r.revolution, y: r.projection_mm?.[ai] }));
        const solved = Array.isArray(rho0) ? rho0[0] * dir[0] + rho0[1] * dir[1] + rho0[2] * dir[2] : NaN;
        const xs = pts.map((q) => q.x);
        return {
          yLabel: `k = ${p.position}, mm`,
          series: [
            { label: "one revolution", color: COLORS[pi % COLORS.length], points: pts, marker: true, line: true, width: 1 },
            {
              label: "the solution (ρ0 · Ŵ)",
              color: "#333",
              dash: [5, 4],
              points: isNum(solved) ? [{ x: Math.min(...xs), y: solved }, { x: Math.max(...xs), y: solved }] : [],
            },
          ],
        };
      });
    draw(canvas, {
      xLabel: "revolution",
      empty: "This accelerometer has no per-revolution projection (blind at every position).",
      panels,
    });
  };
  select.addEventListener("change", redraw);
  const scatter = el(
    "table",
    { class: "small-table" },
    el("caption", {}, "Scatter of the per-revolution projections (sample standard deviation), mm"),
    el("thead", {}, el("tr", {}, el("th", { scope: "col" }, "Position"), accs.map((a) => el("th", { scope: "col" }, `#${a.index}`)), el("th", { scope: "col" }, "Lost samples"))),
    el(
      "tbody",
      {},
      per.map((p) =>
        el(
          "tr",
          {},
          el("th", { scope: "row" }, positionLabel(result, p.position)),
          accs.map((_, i) => el("td", { class: "num" }, isNum(p.scatter_mm?.[i]) ? fmt(p.scatter_mm[i], digitsFor(p.scatter_mm[i])) : "—")),
          el("td", { class: `num${p.lost_samples ? " warn" : ""}` }, String(p.lost_samples ?? "—")),
        ),
      ),
    ),
  );
  const node = el(
    "div",
    {},
    el("p", { class: "hint" }, "Each point is the lever arm's projection (ρ0, Ŵ) measured from one revolution alone at that position; the dashed line is the final solution's projection."),
    el("label", { for: "per-rev-accel", class: "inline-label" }, "Show"),
    select,
    canvas,
    scatter,
  );
  node.redraw = redraw;
  return node;
}

function staticFitSection(result) {
  const fits = Array.isArray(result.static_fit) ? result.static_fit : [];
  if (!fits.length) return el("p", { class: "muted" }, "No static azimuth fits in this result.");
  const canvas = el("canvas", { id: "static-fit-plot", width: 900, height: 460, role: "img", "aria-label": "Static accelerometer readings against azimuth with the fitted sinusoid" });
  const select = el(
    "select",
    { id: "static-fit-position", class: "inline-select" },
    fits.map((f) => el("option", { value: f.position }, positionLabel(result, f.position))),
  );
  const redraw = () => {
    const f = fits.find((x) => x.position === Number(select.value)) || fits[0];
    const curve = (h) => {
      const pts = [];
      for (let d = 0; d <= 360; d += 3) {
        const r = (d * Math.PI) / 180;
        pts.push({ x: d, y: (h.cos_mps2 * Math.cos(r) + h.sin_mps2 * Math.sin(r)) * 1000 });
      }
      return pts;
    };
    draw(canvas, {
      xLabel: "azimuth α, degrees",
      xRange: [-10, 370],
      xTicks: [0, 45, 90, 135, 180, 225, 270, 315, 360],
      panels: (f.accelerometers || []).map((h, i) => ({
        yLabel: `#${h.index} − c, mm/s²`,
        series: [
          {
            label: "azimuth mean − c",
            color: COLORS[i % COLORS.length],
            line: false,
            marker: true,
            points: (h.azimuth_deg || []).map((az, j) => ({ x: az, y: (h.azimuth_means_mps2[j] - h.constant_mps2) * 1000, err: isNum(h.residual_std_mps2) && h.residual_std_mps2 > 0 ? h.residual_std_mps2 * 1000 : undefined })),
          },
          { label: "fitted a·cos α + b·sin α", color: "#333", points: curve(h), width: 1.2 },
        ],
      })),
    });
  };
  select.addEventListener("change", redraw);
  const rows = fits.flatMap((f) =>
    (f.accelerometers || []).map((h) =>
      el(
        "tr",
        {},
        el("th", { scope: "row" }, positionLabel(result, f.position)),
        el("td", { class: "num" }, `${h.index}`),
        el("td", { class: "num" }, `${fmt(h.constant_mps2, 5)} ± ${fmt(h.constant_std_mps2, 1 + digitsFor(h.constant_std_mps2 || 1e-6))}`),
        el("td", { class: "num" }, fmt(h.amplitude_mps2 * 1000, 3)),
        el("td", { class: "num" }, fmt(h.phase_deg, 1)),
        el("td", { class: "num" }, fmt(h.residual_std_mps2 * 1000, 4)),
      ),
    ),
  );
  const t = result.tilt;
  const tilt = t
    ? el(
        "p",
        { id: "tilt", class: "tilt" },
        el("strong", {}, "Table tilt (outer axis from vertical): "),
        `${fmt(t.tilt_arcsec, 1)}″ ± ${fmt(t.tilt_std_arcsec, 1)}″ towards ${fmt(t.direction_deg, 1)}° ± ${fmt(t.direction_std_deg, 1)}° (from X_B towards Z_B); components x ${fmt(t.x_arcsec, 1)}″, z ${fmt(t.z_arcsec, 1)}″.`,
      )
    : el("p", { id: "tilt", class: "muted" }, "Table tilt: not estimable from this plan.");
  const node = el(
    "div",
    {},
    tilt,
    el("p", { class: "hint" }, "Points: the mean of each static azimuth window minus the fitted constant c (= Â0); line: the fitted first harmonic, whose amplitude comes from the table tilt. Error bars: the residual scatter about the fit."),
    el("label", { for: "static-fit-position", class: "inline-label" }, "Position"),
    select,
    canvas,
    el(
      "details",
      {},
      el("summary", {}, "Fit coefficients"),
      el(
        "table",
        { class: "small-table" },
        el("thead", {}, el("tr", {}, ["Position", "#", "c, m/s²", "amplitude, mm/s²", "phase, °", "residual σ, mm/s²"].map((h) => el("th", { scope: "col" }, h)))),
        el("tbody", {}, rows),
      ),
    ),
  );
  node.redraw = redraw;
  return node;
}

function extrasSection(result) {
  const parts = [];
  const chi2 = result.chi2;
  if (chi2 && isNum(chi2.value)) {
    parts.push(
      el(
        "p",
        { id: "chi2" },
        el("strong", {}, "Goodness of fit: "),
        `χ² = ${fmt(chi2.value, 2)} for ${chi2.dof} degrees of freedom`,
        chi2.dof > 0 ? ` (χ²/ν = ${fmt(chi2.value / chi2.dof, 2)})` : "",
        Array.isArray(chi2.accelerometers) && chi2.accelerometers.length
          ? `; per accelerometer ${chi2.accelerometers.map((c) => `#${c.index}: ${fmt(c.chi2, 2)}/${c.dof}`).join(", ")}`
          : "",
        ".",
      ),
    );
  }
  const res = Array.isArray(result.residuals) ? result.residuals : [];
  if (res.length) {
    parts.push(
      el(
        "details",
        {},
        el("summary", {}, "Residuals per position (Â − Â0 against the fit)"),
        el(
          "table",
          { class: "small-table" },
          el("thead", {}, el("tr", {}, ["Position", "#", "Â − Â0, mm/s²", "fitted, mm/s²", "residual, mm/s²", "σ, mm/s²"].map((h) => el("th", { scope: "col" }, h)))),
          el(
            "tbody",
            {},
            res.flatMap((p) =>
              (p.accelerometers || []).map((a) =>
                el(
                  "tr",
                  {},
                  el("th", { scope: "row" }, positionLabel(result, p.position)),
                  el("td", { class: "num" }, `${a.index}`),
                  ...[a.delta_mps2, a.fitted_mps2, a.residual_mps2, a.std_mps2].map((v) => el("td", { class: "num" }, fmt(v * 1000, 4))),
                ),
              ),
            ),
          ),
        ),
      ),
    );
  }
  const axes = Array.isArray(result.sensitive_axes) ? result.sensitive_axes : [];
  if (axes.length) {
    parts.push(
      el(
        "details",
        {},
        el("summary", {}, "Sensitive axes (from the static constants)"),
        el(
          "table",
          { class: "small-table" },
          el("thead", {}, el("tr", {}, ["#", "estimated", "vector", "scale error, ppm", "misalignment, mrad"].map((h) => el("th", { scope: "col" }, h)))),
          el(
            "tbody",
            {},
            axes.map((a) =>
              el(
                "tr",
                {},
                el("th", { scope: "row" }, `${a.index}`),
                el("td", {}, a.estimated ? "yes" : "no (nominal)"),
                el("td", { class: "num" }, (a.vector || []).map((v) => fmt(v, 5)).join(", ")),
                el("td", { class: "num" }, fmt(a.scale_error_ppm, 0)),
                el("td", { class: "num" }, fmt(a.misalignment_mrad, 3)),
              ),
            ),
          ),
        ),
      ),
    );
  }
  const rel = Array.isArray(result.relative_arms) ? result.relative_arms : [];
  if (rel.length) {
    parts.push(
      el(
        "details",
        {},
        el("summary", {}, "Relative lever arms (ρ_to − ρ_from)"),
        el(
          "table",
          { class: "small-table" },
          el("thead", {}, el("tr", {}, ["from → to", ...COMP.map((c) => `Δ${c}, mm`)].map((h) => el("th", { scope: "col" }, h)))),
          el(
            "tbody",
            {},
            rel.map((r) =>
              el(
                "tr",
                {},
                el("th", { scope: "row" }, `${r.from} → ${r.to}`),
                COMP.map((_, j) => el("td", { class: "num" }, `${fmt(r.delta_mm?.[j], 3)}${isNum(r.std_mm?.[j]) ? ` (σ ${fmt(r.std_mm[j], digitsFor(r.std_mm[j]))})` : ""}`)),
              ),
            ),
          ),
        ),
      ),
    );
  }
  return parts;
}

function renderResult(result) {
  if (result.kind === "noise") {
    const redraw = renderNoiseResult($("#result-body"), result);
    $("#result").hidden = false;
    requestAnimationFrame(redraw);
    return;
  }
  const accs = Array.isArray(result.accelerometers) ? result.accelerometers : [];
  const perRev = perRevolutionSection(result);
  const stat = staticFitSection(result);
  fill(
    $("#result-body"),
    handoverResultSection(result),
    el("p", { class: "hint" }, "Each value is the lever arm in the instrument frame ± its expanded uncertainty U (coverage factor k, about 95 %); σ is the combined standard uncertainty."),
    resultTable(accs, "rho_mm", "result-table", "ρ: each accelerometer's position relative to П (the instrument reference point), mm", "rho-value"),
    resultTable(accs, "rho0_mm", "result-table-o", "ρ0: relative to O (the table centre), mm", "rho0-value"),
    el("h4", {}, "Uncertainty budget"),
    budgetTables(result),
    el("h4", {}, "Per-revolution estimates"),
    perRev,
    el("h4", {}, "Static readings against azimuth"),
    stat,
    el("h4", {}, "Checks"),
    extrasSection(result),
  );
  $("#result").hidden = false;
  // Canvases need layout before they know their width.
  requestAnimationFrame(() => {
    perRev.redraw?.();
    stat.redraw?.();
  });
}

async function loadResult() {
  const c = current;
  const link = $("#download-result");
  link.href = `/api/runs/${encodeURIComponent(c.id)}/result`;
  link.setAttribute("download", `run-${c.id}-result.json`);
  fill($("#result-body"), el("p", { class: "muted" }, "Loading the result…"));
  $("#result").hidden = false;
  try {
    const result = await get(`/api/runs/${encodeURIComponent(c.id)}/result`);
    if (c !== current) return;
    renderResult(result);
  } catch (e) {
    if (c !== current) return;
    fill($("#result-body"), el("p", { class: "bad" }, `The result could not be loaded: ${e.message}`));
    showError(e, `Loading the result of run ${c.id}`);
  }
}

// ---------------------------------------------------------------------------------
// Entry

export async function showRun(id) {
  close();
  current = { id, es: null, run: null, steps: [], live: [], plotQueued: false, closed: false };
  const c = current;
  $("#result").hidden = true;
  fill($("#result-body"));
  fill($("#steps"), el("li", { class: "muted" }, "Loading steps…"));
  fill($("#live-counters"));
  $("#run-error").hidden = true;
  $("#run-id").textContent = id;
  $("#run-label-text").textContent = "";
  // Nothing of the run shown before stays beside this one (its dates, badge, unit, links).
  $("#run-times").textContent = "";
  fill($("#run-state"));
  $("#run-state").dataset.state = "";
  fill($("#run-meta"));
  $("#run-meta").hidden = true;
  for (const sel of ["#abort-run", "#resume-run", "#download-certificate", "#download-calibration"]) $(sel).hidden = true;
  $("#download-samples").hidden = false;
  $("#live").hidden = false;
  $("#live-grid").hidden = false;
  $("#eta").textContent = "time remaining unknown";
  $("#progress").value = 0;
  $("#progress-pct").textContent = "";
  $("#progress-text").textContent = "Loading…";
  $("#sse-status").textContent = "";
  drawLive();
  let run;
  try {
    run = await get(`/api/runs/${encodeURIComponent(id)}`);
  } catch (e) {
    if (c !== current) return;
    const missing = e instanceof ApiError && e.status === 404;
    const msg = missing ? `There is no run ${id} on this station.` : `Run ${id} could not be loaded: ${e.message}`;
    $("#progress-text").textContent = msg;
    $("#run-error").textContent = msg;
    $("#run-error").hidden = false;
    fill($("#steps"));
    if (missing) {
      // No progress, samples, steps or plot for a run that does not exist.
      $("#live").hidden = true;
      $("#live-grid").hidden = true;
    }
    if (!(e instanceof ApiError && e.status === 404)) showError(e, `Opening run ${id}`);
    return;
  }
  if (c !== current) return;
  renderRun(run);
  await loadSteps();
  if (c !== current) return;
  if (ACTIVE.has(run.state)) openEvents();
  else if (run.state === "completed") await loadResult();
}

async function abortRun() {
  const c = current;
  if (!c) return;
  const dlg = $("#abort-dialog");
  dlg.returnValue = "";
  openDialog(dlg, "#abort-cancel");
  dlg.addEventListener(
    "close",
    async () => {
      if (dlg.returnValue !== "abort" || c !== current) return;
      const btn = $("#abort-run");
      btn.disabled = true;
      try {
        const run = await post(`/api/runs/${encodeURIComponent(c.id)}/abort`);
        if (c === current && run && run.state) renderRun(run);
        onChange();
      } catch (e) {
        showError(e, `Aborting run ${c.id}`);
      } finally {
        btn.disabled = false;
      }
    },
    { once: true },
  );
}

async function resumeRun() {
  const c = current;
  if (!c) return;
  const btn = $("#resume-run");
  btn.disabled = true;
  try {
    const run = await post(`/api/runs/${encodeURIComponent(c.id)}/resume`);
    if (c !== current) return;
    renderRun(run);
    onChange();
    if (!c.es) openEvents();
  } catch (e) {
    showError(e, `Resuming run ${c.id}`);
  } finally {
    btn.disabled = false;
  }
}

export function initRun() {
  $("#abort-run").addEventListener("click", abortRun);
  $("#resume-run").addEventListener("click", resumeRun);
}
