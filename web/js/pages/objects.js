// Objects page: the BTF stores, their provenance and their compression table beside the paper's.
import { call, fmtNum, h } from "../api.js";
import { GATEWAY, RENDER } from "../endpoints.js";
import { renderReport } from "./jobs.js";

// The paper's can (72 images): images per patch and channel.
export const PAPER = { fit: 2, pca: 4.96, total: 6.96, no_clamp: 8.96, pca_only: 6.95 };
const ROWS = [
  ["fit", "Phong fit"], ["pca", "PCA eigen-images"], ["total", "Total (clamped residuals)"],
  ["no_clamp", "Total without clamping"], ["pca_only", "PCA alone (no Phong)"],
];

export function objectId(o) { return typeof o === "string" ? o : o.id ?? o.object_id ?? o.name; }

export function mount(main) {
  const list = h("ul", { id: "objects" });
  const state = h("p", { class: "muted", id: "objects-state" }, "Loading…");
  const detail = h("div", { class: "card", id: "object-detail" }, h("p", { class: "muted" }, "Select an object."));
  main.append(h("h1", {}, "Objects"),
    h("div", { class: "grid" }, h("div", { class: "card" }, h("h2", {}, "BTF stores"), state, list), detail));

  async function show(id) {
    detail.replaceChildren(h("p", { class: "muted" }, `Loading ${id}…`));
    try {
      const o = await call("render", RENDER.object(id));
      const q = o.quality || o.report || {};
      const ipp = q.images_per_patch || {};
      const prov = o.provenance || o.attrs?.provenance || {};
      const pictures = h("div", { id: "object-quality" });
      detail.replaceChildren(
        h("h2", {}, o.id ?? id),
        h("p", {}, h("a", { href: `#/render/${encodeURIComponent(id)}` }, "Render this object")),
        h("h2", {}, "Compression (images per patch and channel)"),
        h("table", { id: "compression-table" },
          h("thead", {}, h("tr", {}, h("th", { scope: "col" }, ""), h("th", { scope: "col" }, "This store"), h("th", { scope: "col" }, "Paper (can, 72 images)"))),
          h("tbody", {}, ...ROWS.map(([k, label]) => h("tr", {}, h("th", { scope: "row" }, label),
            h("td", {}, fmtNum(ipp[k])), h("td", {}, fmtNum(PAPER[k])))))),
        h("p", {}, `Compression ratio: ${fmtNum(q.compression_ratio, 1)} · patches: ${o.n_patches ?? q.n_patches ?? "–"} of ${o.patch_size ?? "?"}×${o.patch_size ?? "?"} texels · samples: ${o.n_samples ?? "–"}` + (o.scene_name ? ` · scene: ${o.scene_name}` : "")),
        h("h2", {}, "Provenance"),
        h("dl", { class: "kv", id: "provenance" }, ...Object.entries(prov).flatMap(([k, v]) =>
          [h("dt", {}, k), h("dd", {}, typeof v === "object" ? JSON.stringify(v) : String(v))])),
        h("h2", {}, "Quality"), pictures);
      const pics = await call("", GATEWAY.quality(id)).catch(() => ({}));
      renderReport(pictures, { ...q, ...pics });
    } catch (e) {
      detail.replaceChildren(h("p", { class: "down-state" }, `Cannot load ${id}: ${e.message}`));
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
  const t = setInterval(refresh, 5000);
  return () => clearInterval(t);
}
