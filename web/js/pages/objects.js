// Objects page: the BTF stores, their provenance and their compression table beside the paper's; rename and
// delete (token; each asks first in a dialog, and the render service refuses while a job writes the object);
// export, a plain download link of the store as a zip.
import { call, fmtNum, h, toast } from "../api.js";
import { RENDER, api } from "../endpoints.js";
import { renderReport } from "./jobs.js";

// The paper's can (72 images): images per patch and channel.
export const PAPER = { fit: 2, pca: 4.96, total: 6.96, no_clamp: 8.96, pca_only: 6.95 };
const ROWS = [
  ["fit", "Phong fit"], ["pca", "PCA eigen-images"], ["total", "Total (clamped residuals)"],
  ["no_clamp", "Total without clamping"], ["pca_only", "PCA alone (no Phong)"],
];
const NAME_PATTERN = "[A-Za-z0-9][A-Za-z0-9._\\-]{0,63}";

export function objectId(o) { return typeof o === "string" ? o : o.id ?? o.object_id ?? o.name; }

/** "capture_session" -> "Capture session", "timings_s" -> "Timings (s)". */
const UNITS = { s: "s", mm: "mm", deg: "°", db: "dB" };
const label = (k) => {
  const m = String(k).match(/^(.*)_(s|mm|deg|db)$/);
  const text = (m ? m[1] : String(k)).replace(/_/g, " ").replace(/^./, (c) => c.toUpperCase());
  return m ? `${text} (${UNITS[m[2]]})` : text;
};

function cell(v, depth) {
  if (v === null || v === undefined) return "–";
  if (typeof v === "number") return Number.isInteger(v) ? String(v) : String(Number(v.toPrecision(4)));
  if (Array.isArray(v)) return v.every((x) => typeof x !== "object") ? v.join(", ") : JSON.stringify(v);
  if (typeof v === "object") return depth < 2 ? provenanceTable(v, depth + 1) : JSON.stringify(v);
  return String(v);
}

/** Provenance (and any nested record: parameters, versions, timings) as a two-column table. */
export function provenanceTable(prov, depth = 0) {
  const entries = Object.entries(prov || {});
  if (!entries.length) return h("p", { class: "muted" }, "No provenance recorded.");
  return h("table", { class: depth ? "kv-table nested" : "kv-table", id: depth ? null : "provenance" },
    h("tbody", {}, ...entries.map(([k, v]) => h("tr", { "data-key": k },
      h("th", { scope: "row" }, label(k)), h("td", {}, cell(v, depth))))));
}

/** A modal dialog that asks first: resolves when `act(input value)` succeeded, or null on cancel. A
 * refusal (409: a job writes the object, the name is taken) is shown in the dialog, which stays open. */
function ask({ title, text, button, name }) {
  const input = name !== undefined ? h("input", { id: "object-new-name", type: "text", value: name, required: true,
    pattern: NAME_PATTERN, "aria-describedby": "object-dialog-text", autocomplete: "off" }) : null;
  const err = h("p", { class: "error", role: "alert", id: "object-dialog-error" });
  const ok = h("button", { type: "submit", class: button === "Delete" ? "danger" : "primary", id: "object-dialog-ok" }, button);
  const cancel = h("button", { type: "button", id: "object-dialog-cancel" }, "Cancel");
  const form = h("form", { method: "dialog", novalidate: true }, h("h2", { id: "object-dialog-title" }, title),
    h("p", { id: "object-dialog-text" }, text),
    input ? [h("label", { for: "object-new-name" }, "New name"), input] : null, err, h("div", { class: "row" }, ok, cancel));
  const dlg = h("dialog", { id: "object-dialog", "aria-labelledby": "object-dialog-title" }, form);
  document.body.append(dlg);
  return (act) => new Promise((resolve) => {
    const done = (v) => { dlg.close(); dlg.remove(); resolve(v); };
    cancel.addEventListener("click", () => done(null));
    dlg.addEventListener("cancel", (ev) => { ev.preventDefault(); done(null); });
    form.addEventListener("submit", async (ev) => {
      ev.preventDefault();
      if (input && !input.checkValidity()) { err.textContent = "Use 1-64 letters, digits, '.', '_' or '-', starting with a letter or digit."; return; }
      ok.disabled = true;
      try { done(await act(input ? input.value.trim() : null)); } catch (e) { err.textContent = e.message; } finally { ok.disabled = false; }
    });
    dlg.showModal();
    (input || cancel).focus();
  });
}

export function mount(main, ctx, args = []) {
  const list = h("ul", { id: "objects" });
  const state = h("p", { class: "muted", id: "objects-state" }, "Loading…");
  const detail = h("div", { class: "card", id: "object-detail" }, h("p", { class: "muted" }, "Select an object."));
  main.append(h("h1", {}, "Objects"),
    h("div", { class: "grid" }, h("div", { class: "card" }, h("h2", {}, "BTF stores"), state, list), detail));
  let shown = null;

  async function remove(id) {
    const r = await ask({ title: `Delete ${id}?`, button: "Delete",
      text: `The BTF store ${id}.zarr is removed from the disk. This cannot be undone.` })(
      () => call("render", RENDER.object(id), { method: "DELETE", action: true }));
    if (!r) return;
    toast(`Deleted ${id}.`);
    shown = null;
    detail.replaceChildren(h("p", { class: "muted", id: "object-gone" }, `${id} was deleted.`));
    await refresh();
  }

  async function rename(id) {
    const r = await ask({ title: `Rename ${id}`, button: "Rename", name: id,
      text: "The store keeps its contents; renders and links use the new name. An existing object is never replaced." })(
      (name) => call("render", RENDER.rename(id), { body: { name }, action: true }));
    if (!r) return;
    toast(`Renamed ${id} to ${r.id}.`);
    await refresh();
    show(r.id);
  }

  async function show(id) {
    shown = id;
    detail.replaceChildren(h("p", { class: "muted" }, `Loading ${id}…`));
    const actions = h("div", { class: "row actions" },
      h("a", { href: `#/render/${encodeURIComponent(id)}`, id: "render-link" }, "Render this object →"),
      h("a", { href: api("render", RENDER.exportZip(id)), download: `${id}.zarr.zip`, id: "export-object" }, "Export (zip)"),
      h("button", { type: "button", id: "rename-object", onclick: () => rename(id) }, "Rename…"),
      h("button", { type: "button", id: "delete-object", class: "danger", onclick: () => remove(id) }, "Delete…"));
    try {
      const o = await call("render", RENDER.object(id));
      if (shown !== id) return;
      const q = o.quality || o.report || {};
      const ipp = q.images_per_patch || {};
      const prov = o.provenance || o.attrs?.provenance || {};
      const pictures = h("div", { id: "object-quality" });
      detail.replaceChildren(
        h("h2", { id: "object-title" }, o.id ?? id), actions,
        h("h2", {}, "Compression (images per patch and channel)"),
        h("table", { id: "compression-table" },
          h("thead", {}, h("tr", {}, h("th", { scope: "col" }, ""), h("th", { scope: "col" }, "This store"), h("th", { scope: "col" }, "Paper (can, 72 images)"))),
          h("tbody", {}, ...ROWS.map(([k, text]) => h("tr", {}, h("th", { scope: "row" }, text),
            h("td", {}, fmtNum(ipp[k])), h("td", {}, fmtNum(PAPER[k])))))),
        h("p", {}, `Compression ratio: ${fmtNum(q.compression_ratio, 1)} · patches: ${o.n_patches ?? q.n_patches ?? "–"} of ${o.patch_size ?? "?"}×${o.patch_size ?? "?"} texels · samples: ${o.n_samples ?? "–"}` + (o.scene_name ? ` · scene: ${o.scene_name}` : "")),
        h("h2", {}, "Provenance"), h("div", { class: "table-wrap" }, provenanceTable(prov)),
        h("h2", {}, "Quality"), pictures);
      const pics = await call("render", RENDER.quality(id)).catch(() => ({}));
      renderReport(pictures, { ...q, ...pics });
    } catch (e) {
      // a damaged store cannot be shown, but it can still be renamed or deleted
      detail.replaceChildren(h("h2", { id: "object-title" }, id), actions,
        h("p", { class: "down-state" }, `Cannot load ${id}: ${e.message}`));
    }
  }

  async function refresh() {
    try {
      const body = await call("render", RENDER.objects);
      const objs = Array.isArray(body) ? body : body.objects || [];
      state.textContent = objs.length ? "" : "No objects yet: process a capture on the Jobs page.";
      state.className = "muted";
      list.replaceChildren(...objs.map((o) => {
        const id = objectId(o);
        const damaged = o.status === "damaged"; // the render service cannot read it: say why, by name
        return h("li", {}, h("button", { type: "button", "data-object": id, onclick: () => show(id) }, id),
          damaged ? h("span", { class: "down-state", "data-damaged": id }, ` damaged: ${o.reason || ""}`) : null);
      }));
    } catch (e) {
      state.textContent = `Render service unavailable: ${e.message}`;
      state.className = "down-state";
    }
  }
  refresh();
  if (args[0]) show(args[0]);
  const t = setInterval(refresh, 5000);
  return () => { clearInterval(t); document.getElementById("object-dialog")?.remove(); };
}
