// Station panel: table identity/connection and axes, IMU format/rate and counters,
// polled from GET /api/station; a banner when a device is disconnected.

import { get } from "./api.js";
import { $, el, fill, fmt, isNum } from "./dom.js";

const POLL_MS = 1000;
let last = null;
let unreachable = false;
let timer = 0;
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
      el("td", { class: "num" }, isNum(a.rate_dps) ? `${fmt(a.rate_dps, 2)} °/s` : "—"),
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

function render(s) {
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

async function poll() {
  try {
    const s = await get("/api/station");
    last = s;
    if (unreachable) unreachable = false;
    render(s);
    for (const fn of listeners) fn(s);
  } catch (e) {
    if (!unreachable) {
      // Logged once per outage; the banner stays while it lasts.
      console.error(`Station status: ${e.message}`);
      unreachable = true;
    }
    banner([`Cannot get the station's status: ${e.message}. Retrying every second.`]);
    $("#station-summary").textContent = "Station unreachable";
  } finally {
    clearTimeout(timer);
    timer = setTimeout(poll, document.hidden ? POLL_MS * 5 : POLL_MS);
  }
}

/** Polls now (after a run starts or ends) instead of waiting for the next tick. */
export function refreshStation() {
  clearTimeout(timer);
  poll();
}

export function startStation() {
  poll();
}
