// Dialogs that never hide STOP (service-contract.md "STOP is never refused"): a
// confirmation is opened non-modally (`dialog.show()`, not `showModal()`, whose top layer
// makes the whole page inert, the header's STOP button included, and whose Esc only
// cancels the dialog). While one is open the page below is made inert and dimmed by a
// backdrop, except the header: its red STOP stays clickable above the backdrop, and
// Esc (table.js) stops the table and closes every open dialog.

let backdrop = null;
const shown = new Set();

function sync() {
  const any = shown.size > 0;
  if (!backdrop) {
    backdrop = document.createElement("div");
    backdrop.id = "dialog-backdrop";
    backdrop.className = "dialog-backdrop";
    document.body.append(backdrop);
  }
  backdrop.hidden = !any;
  for (const node of document.body.children) {
    if (node === backdrop || node.tagName === "DIALOG" || node.tagName === "SCRIPT" || node.matches("header.top")) continue;
    node.inert = any;
  }
}

/**
 * Opens `dlg` above the page but below the header (its STOP stays usable); focuses
 * `focus` (a selector inside it) or its first button. Already open: left as it is.
 */
export function openDialog(dlg, focus) {
  if (dlg.open) return;
  dlg.classList.add("over-page");
  dlg.show();
  shown.add(dlg);
  dlg.addEventListener(
    "close",
    () => {
      shown.delete(dlg);
      sync();
    },
    { once: true },
  );
  sync();
  const target = (focus && dlg.querySelector(focus)) || dlg.querySelector("[autofocus]") || dlg.querySelector("button, input");
  if (target) target.focus();
}

/** Closes every open dialog as cancelled, except those `keep` accepts. */
export function closeDialogs(keep = () => false) {
  for (const d of document.querySelectorAll("dialog[open]")) if (!keep(d)) d.close("cancel");
}
