// DOM and formatting helpers shared by the page's modules.

/** Creates an element: el("td", {class: "num", dataset: {x: 1}}, "text", child…). */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") node.className = v;
    else if (k === "dataset") Object.assign(node.dataset, v);
    else if (k.startsWith("on") && typeof v === "function") node.addEventListener(k.slice(2), v);
    else if (k === "text") node.textContent = v;
    // Through the CSSOM: the CSP (style-src 'self') refuses style attributes.
    else if (k === "style") node.style.cssText = String(v);
    else if (v === true) node.setAttribute(k, "");
    else node.setAttribute(k, String(v));
  }
  for (const c of children.flat()) {
    if (c === undefined || c === null || c === false) continue;
    node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return node;
}

export const $ = (sel, root = document) => root.querySelector(sel);
export const $$ = (sel, root = document) => Array.from(root.querySelectorAll(sel));

/** Replaces the children of `node`. */
export function fill(node, ...children) {
  node.replaceChildren();
  for (const c of children.flat()) {
    if (c === undefined || c === null || c === false) continue;
    node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
}

export const isNum = (v) => typeof v === "number" && Number.isFinite(v);

/** A number with `digits` decimals, or "—". Uses a real minus sign. */
export function fmt(v, digits = 3) {
  if (!isNum(v)) return "—";
  const s = v.toFixed(digits);
  return (s.startsWith("-") && Number(s) !== 0 ? "−" + s.slice(1) : s.replace(/^-/, ""));
}

/** Digits enough to show an uncertainty `u` with two significant figures (0..6). */
export function digitsFor(u) {
  if (!isNum(u) || u <= 0) return 3;
  return Math.min(6, Math.max(0, 1 - Math.floor(Math.log10(u))));
}

/** Seconds as "1 h 02 min", "4 min 16 s", "12 s". */
export function duration(s) {
  if (!isNum(s) || s < 0) return "—";
  s = Math.round(s);
  const h = Math.floor(s / 3600);
  const m = Math.floor((s % 3600) / 60);
  const sec = s % 60;
  if (h > 0) return `${h} h ${String(m).padStart(2, "0")} min`;
  if (m > 0) return `${m} min ${String(sec).padStart(2, "0")} s`;
  return `${sec} s`;
}

/** An ISO/RFC 3339 (or SQLite "YYYY-MM-DD HH:MM:SS", UTC) time in the local zone. */
export function when(t) {
  if (!t) return "—";
  let s = String(t);
  if (/^\d{4}-\d\d-\d\d \d\d:\d\d/.test(s)) s = s.replace(" ", "T") + (/[zZ+]/.test(s.slice(10)) ? "" : "Z");
  const d = new Date(s);
  if (Number.isNaN(d.getTime())) return String(t);
  return d.toLocaleString(undefined, {
    year: "numeric",
    month: "short",
    day: "2-digit",
    hour: "2-digit",
    minute: "2-digit",
    second: "2-digit",
  });
}

export const TERMINAL = new Set(["completed", "failed", "aborted", "interrupted"]);
export const ACTIVE = new Set(["pending", "running", "solving"]);

/** A coloured state badge. */
export function stateBadge(state) {
  return el("span", { class: `state state-${state || "unknown"}` }, state || "unknown");
}

/** Debounces `fn` by `ms`. */
export function debounce(fn, ms) {
  let t = 0;
  return (...args) => {
    clearTimeout(t);
    t = setTimeout(() => fn(...args), ms);
  };
}
