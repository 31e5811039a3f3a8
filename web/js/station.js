// Station panel: table identity/connection and axes, IMU format/rate and counters,
// live from the station's event stream (GET /api/station/events: a `station` event, the
// GET /api/station body, every 100 ms), polled once a second while the stream is down; a
// banner when a device is disconnected, and one in the header while any axis moves.

import { get } from "./api.js";
import { $, el, fill, fmt, isNum } from "./dom.js";

const POLL_MS = 1000;
/** Least time between two full redraws of the panel (the axis values update at every event). */
const REDRAW_MS = 1000;
let last = null;
let unreachable = false;
let timer = 0;
let stream = null;
let streamLive = false;
let lastDraw = 0;
let drawnKey = "";
const listeners = [];

/** Latest /api/station body (or null). */
export const station = () => last;

/** Calls `fn(body)` after every successful poll. */
export function onStation(fn) {
  listeners.push(fn);
}

const yesNo = (v) => (v === true ? "yes" : v === false ? "no" : "—");

function flag(on, label, bad = false) {
  if (on === null || on === undefined) return null;
  return el("span", { class: `flag ${on ? (bad ? "flag-bad" : "flag-on") : "flag-off"}` }, label);
}

function conn(ok) {
  return el("span", { class: ok ? "conn ok" : "conn down" }, ok ? "connected" : "disconnected");
}

// The gimbal (1 outer α, 2 middle β, 3 inner γ) wired to controller axis `n`.
function roleIndex(geometry, n) {
  if (!geometry) return n;
  const i = ["outer", "middle", "inner"].findIndex((r) => geometry[r] && geometry[r].controller_axis === n);
  return i >= 0 ? i + 1 : n;
}

function renderTable(t, geometry) {
  const axes = Array.isArray(t.axes) ? t.axes : [];
  const rows = axes.map((a) =>
    el(
      "tr",
      { dataset: { axis: a.axis } },
      el("th", { scope: "row", title: ["", "outer axis, angle α", "middle axis, angle β", "inner axis (platter), angle γ"][roleIndex(geometry, a.axis)] || "" }, `${a.axis} `, el("span", { class: "muted" }, ["", "α", "β", "γ"][roleIndex(geometry, a.axis)] || "")),
      el("td", { class: "num", dataset: { testid: `axis-${a.axis}-angle` } }, isNum(a.angle_deg) ? `${fmt(a.angle_deg, 3)}°` : "—"),
      el("td", { class: "num", dataset: { testid: `axis-${a.axis}-rate` } }, isNum(a.rate_dps) ? `${fmt(a.rate_dps, 2)} °/s` : "—"),
      el(
        "td",
        { class: "flags" },
        flag(a.enabled, "enabled"),
        flag(a.in_position, "in position"),
        flag(a.at_rate, "at rate"),
        flag(a.moving, "moving"),
        a.fault ? flag(true, "FAULT", true) : null,
        a.mode ? el("span", { class: "muted" }, ` ${a.mode}`) : null,
        Array.isArray(t.interlocks) && t.interlocks[a.axis - 1]
          ? el("span", { class: t.interlocks[a.axis - 1] === "fault" ? "bad" : "muted", dataset: { testid: `axis-${a.axis}-interlock` } }, ` interlock ${t.interlocks[a.axis - 1]}`)
          : null,
      ),
    ),
  );
  return el(
    "div",
    { class: "device" },
    el("h3", {}, "Table ", conn(!!t.connected)),
    el(
      "dl",
      { class: "kv" },
      el("dt", {}, "Identity"),
      el("dd", { id: "table-identity" }, t.identity || "—"),
      el("dt", {}, "Port"),
      el("dd", {}, t.spec || "—"),
      t.dialect ? [el("dt", {}, "Dialect"), el("dd", { id: "table-dialect" }, t.dialect)] : null,
      Array.isArray(t.limits)
        ? [
            el("dt", { title: "the controller's factory ceilings (:LIM:ABS?), read at connect; commands beyond them are refused" }, "Limits"),
            el(
              "dd",
              { id: "table-limits" },
              t.limits.map((l, i) =>
                el(
                  "div",
                  { class: "small" },
                  l
                    ? `axis ${l.axis}: ≤ ${fmt(l.rate_dps, 0)} °/s, ≤ ${fmt(l.accel_dps2, 0)} °/s²` +
                        (isNum(l.low_deg) && isNum(l.high_deg) ? `, ${fmt(l.low_deg, 1)}° … ${fmt(l.high_deg, 1)}°` : ", continuous")
                    : `axis ${i + 1}: —`,
                ),
              ),
            ),
          ]
        : null,
      t.error ? [el("dt", {}, "Last error"), el("dd", { class: "bad" }, t.error)] : null,
    ),
    t.connected === false ? el("p", { class: "warn small" }, "Axis values below are the last known, from before the link was lost.") : null,
    el(
      "table",
      { class: `axes${t.connected === false ? " stale" : ""}`, id: "axes-table" },
      el("caption", { class: "sr" }, "Table axes"),
      el("thead", {}, el("tr", {}, el("th", { scope: "col" }, "Axis"), el("th", { scope: "col" }, "Angle"), el("th", { scope: "col" }, "Rate"), el("th", { scope: "col" }, "Status"))),
      el("tbody", {}, rows.length ? rows : el("tr", {}, el("td", { colspan: 4, class: "muted" }, "no axis data"))),
    ),
  );
}

/** The IMU counters as a definition list (also used by the live run panel). */
export function countersList(c) {
  c = c || {};
  const items = [
    ["frames", "Frames", c.frames, "samples accepted (each delivered to the station)"],
    ["rejected", "Rejected", c.rejected, "frames refused (CRC, checksum, parse, invalid)"],
    ["lost", "Lost", c.lost, "sample-clock slots with no frame (sequence gaps)"],
    ["consumer_full", "Reader waits (queue full)", c.consumer_full, "\"consumer full\": times the IMU reader found the station's sample queue full and waited for it (back-pressure: nothing is dropped). It counts while the station is idle or busy too; not a fault. Lost samples show under Lost."],
    ["skipped_headers", "Other messages", c.skipped_headers, "other recognised messages skipped (KVH Format B/C/BIT, other $VN)"],
    ["discarded_bytes", "Discarded bytes", c.discarded_bytes, "bytes dropped while resynchronising (garbage, partial frames)"],
    ["device_errors", "Device errors", c.device_errors, "$VNERR reports from the IMU"],
  ];
  const reasons = c.rejected_by_reason && typeof c.rejected_by_reason === "object" ? Object.entries(c.rejected_by_reason).filter(([, v]) => v).sort(([a], [b]) => a.localeCompare(b)) : [];
  return [
    ...items.flatMap(([key, label, v, help]) => [
      el("dt", { title: help }, label),
      el("dd", { class: `num${(key === "lost" || key === "rejected") && v > 0 ? " warn" : ""}`, dataset: { counter: key } }, isNum(v) ? v.toLocaleString("en-US") : "—"),
    ]),
    reasons.length ? [el("dt", {}, "Rejected by reason"), el("dd", {}, reasons.map(([k, v]) => `${k} ${v}`).join(", "))] : null,
  ];
}

function renderImu(m) {
  const live = m.live || null;
  return el(
    "div",
    { class: "device" },
    el("h3", {}, "IMU ", conn(!!m.connected)),
    el(
      "dl",
      { class: "kv" },
      el("dt", {}, "Format"),
      el("dd", { id: "imu-format" }, `${m.format || "—"}${m.gyro ? ` (gyro words: ${m.gyro})` : ""}`),
      el("dt", {}, "Rate"),
      el("dd", {}, isNum(m.rate_hz) ? `${m.rate_hz} Hz` : "—"),
      el("dt", {}, "Port"),
      el("dd", {}, m.spec || "—"),
      el("dt", {}, "Last sample"),
      el("dd", { class: "num" }, isNum(m.last_index) ? `#${m.last_index.toLocaleString("en-US")}` : "—"),
      live && Array.isArray(live.accel_mps2)
        ? [el("dt", {}, "Accel, m/s²"), el("dd", { class: "num" }, live.accel_mps2.map((v) => fmt(v, 4)).join("  "))]
        : null,
      live && Array.isArray(live.gyro_radps)
        ? [el("dt", {}, "Gyro, °/s"), el("dd", { class: "num", id: "imu-live-gyro" }, live.gyro_radps.map((v) => fmt((v * 180) / Math.PI, 3)).join("  "))]
        : null,
      live && isNum(live.temperature_c) ? [el("dt", {}, "Temperature"), el("dd", { class: "num", id: "imu-live-temp" }, `${fmt(live.temperature_c, 1)} °C`)] : null,
    ),
    el("dl", { class: "kv counters", id: "imu-counters" }, countersList(m.counters)),
    el("p", { class: "muted small" }, "Reader waits count back-pressure (the station briefly busy), not lost data."),
  );
}

/** What a full redraw shows beyond the axes' angles and rates (those update in place). */
function structureKey(s) {
  const t = s.table || {};
  const m = s.imu || {};
  return JSON.stringify([
    s.simulated,
    s.active_run,
    t.connected,
    t.error,
    t.identity,
    (t.axes || []).map((a) => [a.axis, a.mode, a.enabled, a.in_position, a.at_rate, a.moving, a.fault]),
    m.connected,
    m.error,
    m.format,
    m.rate_hz,
    s.database && s.database.reachable,
    s.database && s.database.error,
  ]);
}

/** The axes' angles and rates in the panel's table, without redrawing it. */
function updateAxes(s) {
  for (const a of (s.table && s.table.axes) || []) {
    const angle = document.querySelector(`#station-body [data-testid=axis-${a.axis}-angle]`);
    const rate = document.querySelector(`#station-body [data-testid=axis-${a.axis}-rate]`);
    if (angle) angle.textContent = isNum(a.angle_deg) ? `${fmt(a.angle_deg, 3)}°` : "—";
    if (rate) rate.textContent = isNum(a.rate_dps) ? `${fmt(a.rate_dps, 2)} °/s` : "—";
  }
}

/** Rates below this, °/s, count as at rest (the controller's at-rate tolerance). */
const REST_DPS = 0.001;

/** "SPINNING axis 1 at 180.0 °/s", "MOVING axis 2": every axis not at rest. */
export function motionText(s) {
  const t = (s && s.table) || {};
  const parts = [];
  for (const a of t.axes || []) {
    const turning = isNum(a.rate_dps) && Math.abs(a.rate_dps) >= REST_DPS;
    if (a.mode === "RATE" && turning) parts.push(`SPINNING axis ${a.axis} at ${fmt(a.rate_dps, 1)} °/s`);
    else if (turning || a.moving) parts.push(`MOVING axis ${a.axis}`);
  }
  if (!parts.length) return "";
  return `${t.connected === false ? "Last known: " : ""}${parts.join(" · ")}`;
}

function motionBanner(s) {
  const b = $("#motion-banner");
  if (!b) return;
  const text = motionText(s);
  if (b.textContent !== text) b.textContent = text;
  b.hidden = !text;
}

function render(s) {
  motionBanner(s);
  const key = structureKey(s);
  const now = Date.now();
  if (key === drawnKey && now - lastDraw < REDRAW_MS) {
    updateAxes(s);
    return;
  }
  drawnKey = key;
  lastDraw = now;
  const body = $("#station-body");
  const t = s.table || {};
  const m = s.imu || {};
  fill(
    body,
    s.simulated ? el("p", { class: "sim-badge" }, "Built-in simulator (no hardware)") : null,
    renderTable(t, s.geometry),
    renderImu(m),
  );
  const problems = [];
  if (t.connected === false) problems.push(`The table controller (${t.spec || "?"}) is disconnected${t.error ? `: ${t.error}` : ""}.`);
  if (m.connected === false || (m.counters && m.counters.disconnected)) problems.push(`The IMU (${m.spec || "?"}) is disconnected: no samples are arriving${m.error ? ` (${m.error})` : ""}.`);
  const faults = (t.axes || []).filter((a) => a.fault).map((a) => a.axis);
  if (faults.length) problems.push(`Table axis ${faults.join(", ")} reports a fault.`);
  const d = s.database;
  if (d && d.reachable === false) problems.push(`The ${d.engine === "postgres" ? "lab database" : "database"} (${d.url || "?"}) does not answer: ${d.error || "unreachable"}. Records are not being kept; the station reconnects on its own.`);
  banner(problems);
  const summary = $("#station-summary");
  summary.textContent = `${s.simulated ? "Simulator" : "Hardware"} · table ${t.connected ? "connected" : "DISCONNECTED"} · IMU ${m.connected ? `${m.format || ""} ${isNum(m.rate_hz) ? m.rate_hz + " Hz" : ""}`.trim() : "DISCONNECTED"}${s.active_run ? ` · run ${s.active_run} active` : ""}`;
}

function banner(problems) {
  const b = $("#device-banner");
  if (!problems.length) {
    b.hidden = true;
    b.replaceChildren();
    return;
  }
  fill(b, el("strong", {}, "Device problem. "), problems.join(" "));
  b.hidden = false;
}

/** A station body, from the stream or a poll: shown, and handed to the listeners. */
function accept(s) {
  last = s;
  if (unreachable) unreachable = false;
  render(s);
  for (const fn of listeners) fn(s);
}

function unreachableNow(message) {
  if (!unreachable) {
    // Logged once per outage; the banner stays while it lasts.
    console.error(`Station status: ${message}`);
    unreachable = true;
  }
  drawnKey = "";
  banner([`Cannot get the station's status: ${message}. Retrying every second.`]);
  $("#station-summary").textContent = "Station unreachable";
}

async function poll() {
  clearTimeout(timer);
  try {
    accept(await get("/api/station"));
  } catch (e) {
    unreachableNow(e.message);
  } finally {
    // While the stream is live it carries the updates; polls are then one-off refreshes.
    clearTimeout(timer);
    if (!streamLive) timer = setTimeout(poll, document.hidden ? POLL_MS * 5 : POLL_MS);
  }
}

function openStream() {
  if (typeof EventSource === "undefined") return;
  const es = new EventSource("/api/station/events");
  stream = es;
  es.addEventListener("open", () => {
    if (stream !== es) return;
    streamLive = true;
    clearTimeout(timer);
  });
  es.addEventListener("station", (ev) => {
    if (stream !== es) return;
    let s;
    try {
      s = JSON.parse(ev.data);
    } catch (e) {
      console.error(`The station sent an unreadable station event: ${e.message}`);
      return;
    }
    streamLive = true;
    accept(s);
  });
  es.addEventListener("error", () => {
    if (stream !== es) return;
    // The browser reconnects by itself (the station restarting, the network); until
    // then, or if it gave up, the panel is polled.
    streamLive = false;
    if (es.readyState === EventSource.CLOSED) {
      stream = null;
      setTimeout(openStream, 5000);
    }
    poll();
  });
}

/** Refreshes now (after a command, a run start or end) instead of waiting for the next update. */
export function refreshStation() {
  poll();
}

export function startStation() {
  poll();
  openStream();
}
