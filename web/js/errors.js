// The page's error area: every failure the technician should know about, in words,
// dismissible. Each one is also logged with console.error (the browser test watches it).

import { el } from "./dom.js";

const recent = new Map();

/** Shows `message` (a string or Error) under the header. `context` says what was being done. */
export function showError(message, context = "") {
  const text = message instanceof Error ? message.message : String(message);
  const full = context ? `${context}: ${text}` : text;
  console.error(full);
  const box = document.getElementById("errors");
  if (!box) return;
  // Collapse repeats of the same message into one line with a count.
  const prev = recent.get(full);
  if (prev && prev.isConnected) {
    prev._count = (prev._count || 1) + 1;
    prev.querySelector(".count").textContent = ` (×${prev._count})`;
    return;
  }
  const item = el(
    "div",
    { class: "error-item", role: "alert" },
    el("span", { class: "msg" }, full),
    el("span", { class: "count" }),
    el(
      "button",
      {
        type: "button",
        class: "link",
        "aria-label": "Dismiss this error",
        onclick: () => {
          item.remove();
          recent.delete(full);
        },
      },
      "Dismiss",
    ),
  );
  recent.set(full, item);
  box.append(item);
}

export function clearErrors() {
  recent.clear();
  const box = document.getElementById("errors");
  if (box) box.replaceChildren();
}

// Last-resort handlers: a bug in the page is shown in words, not as a silent blank.
window.addEventListener("error", (ev) => {
  const box = document.getElementById("errors");
  if (box) {
    box.append(
      el("div", { class: "error-item", role: "alert" }, `Page error: ${ev.message} (${ev.filename || "?"}:${ev.lineno || "?"})`),
    );
  }
});
window.addEventListener("unhandledrejection", (ev) => {
  const r = ev.reason;
  const box = document.getElementById("errors");
  if (box) box.append(el("div", { class: "error-item", role: "alert" }, `Page error: ${r && r.message ? r.message : r}`));
});
