// Render page: sliders for bend, twist, lamp and an orbiting camera; the image follows as you drag.
//
// Requests are coalesced: at most one render is in flight; while it runs, slider moves only replace
// the *next* request, so a drag never queues stale renders and the last position is always rendered.
// In simulated mode the ground truth is rendered for the same request beside it, with the difference
// image and the scores computed here from the two RGBA PNGs (web/js/metrics.js): object-pixel PSNR and
// SSIM over the object's box first, whole-frame PSNR as a secondary figure. The render service's
// X-Lightdome-Coverage header says whether the camera or a lamp lies outside the captured directions.
import { ApiError, call, fmtNum, h, showError } from "../api.js";
import { COVERAGE_HEADER, DOME, RENDER, api } from "../endpoints.js";
import { drawDifference, scores } from "../metrics.js";
import { decodePng } from "../png.js";
import { objectId } from "./objects.js";

const BUSY_RETRIES = 4; // 503 answers (render queue or truth renderer busy) retried after 1, 2, 3, 4 s

// [key, label, min, max, initial, unit, step]
const SLIDERS = [
  ["bend", "Bend", -90, 90, 0, "°"],
  ["twist", "Twist", -180, 180, 0, "°"],
  ["cam_az", "Camera orbit", -180, 180, 0, "°"],
  ["cam_el", "Camera elevation", -60, 80, 15, "°"],
  ["cam_dist", "Camera distance", 150, 1500, 500, " mm", 10],
  ["fov", "Field of view", 5, 90, 30, "°"],
];
export const MAX_LAMPS = 3;
// the first lamp is the capture's default; lamps added later start elsewhere and dimmer
const LAMP_DEFAULTS = [
  { kind: "distant", az: 30, el: 40, intensity: 1, distance: 500 },
  { kind: "distant", az: -60, el: 30, intensity: 0.5, distance: 500 },
  { kind: "point", az: 150, el: 20, intensity: 0.5, distance: 400 },
];
const LAMP_SLIDERS = [
  ["az", "azimuth", -180, 180, "°", 1], ["el", "elevation", 0, 89, "°", 1],
  ["intensity", "intensity", 0, 2, "", 0.05], ["distance", "distance", 100, 2000, " mm", 10],
];

const rad = (d) => d * Math.PI / 180;
function onSphere(azDeg, elDeg, r) {
  const az = rad(azDeg), el = rad(elDeg);
  return [r * Math.sin(az) * Math.cos(el), r * Math.sin(el), r * Math.cos(az) * Math.cos(el)];
}

/** A lamp of the page ({kind: point|distant, az, el, intensity, distance mm}) as a LightSpec. */
export function lightOf(l) {
  const intensity = Number(l.intensity ?? 1);
  return l.kind === "point" ? { position: onSphere(l.az, l.el, Number(l.distance ?? 500)), intensity }
    : { direction: onSphere(l.az, l.el, 1), intensity };
}

/** The render request (models/render_request.py) for slider values `v` (v.lamps: up to three lamps; without
 * it one distant lamp at v.lamp_az, v.lamp_el). */
export function buildRequest(v, size = 256) {
  const deformation = [];
  if (Number(v.bend) !== 0) deformation.push({ op: "bend", angle_deg: Number(v.bend), axis: [1, 0, 0] });
  if (Number(v.twist) !== 0) deformation.push({ op: "twist", angle_deg: Number(v.twist), axis: [0, 1, 0] });
  const lamps = v.lamps ?? [{ kind: "distant", az: v.lamp_az, el: v.lamp_el, intensity: 1 }];
  return {
    camera: { position: onSphere(v.cam_az, v.cam_el, Number(v.cam_dist ?? 500)), look_at: [0, 0, 0], up: [0, 1, 0],
      fov_deg: Number(v.fov ?? 30), width: size, height: size },
    lights: lamps.map(lightOf),
    falloff: "inverse",
    deformation,
    background: [0, 0, 0],
  };
}

/** Keeps one request in flight; `submit` replaces what runs next. `run(req)` returns a Blob. */
export class Coalescer {
  constructor(run, onResult, onError) {
    Object.assign(this, { run, onResult, onError, busy: false, next: null, sent: 0 });
  }
  submit(req) {
    this.next = req;
    if (!this.busy) this.pump();
  }
  async pump() {
    while (this.next) {
      const req = this.next;
      this.next = null;
      this.busy = true;
      this.sent += 1;
      try { this.onResult(await this.run(req), req); } catch (e) { this.onError(e, req); }
    }
    this.busy = false;
  }
}

/** Scores of render `a` against truth `b` (decoded PNGs or ImageData) and the difference image into
 * `canvas` (when given): see web/js/metrics.js. */
export function compare(a, b, canvas) {
  const s = scores(a, b);
  if (canvas) drawDifference(a, b, s.coverage ? s.mask : null, canvas);
  return s;
}

/** The X-Lightdome-Coverage header ("view=3.2; light=23.1,4.0; pair=…; threshold=25; outside=true") as
 * {view, light: [], pair: [], threshold, outside}; null when absent or unreadable. */
export function parseCoverage(text) {
  if (!text) return null;
  const kv = Object.fromEntries(text.split(";").map((p) => p.trim().split("=")).filter((p) => p.length === 2));
  const list = (v) => (v ? v.split(",").map(Number) : []);
  const out = { view: Number(kv.view), light: list(kv.light), pair: list(kv.pair), threshold: Number(kv.threshold), outside: kv.outside === "true" };
  return isFinite(out.view) && isFinite(out.threshold) ? out : null;
}

/** Sentences for a coverage: what lies beyond the threshold, or null when everything is inside. */
export function coverageWarnings(c) {
  if (!c) return null;
  const deg = (x) => `${Math.round(x)}°`;
  const out = [];
  if (c.view > c.threshold) out.push(`The camera is ${deg(c.view)} from any captured view direction: the render extrapolates.`);
  c.light.forEach((x, i) => {
    if (x > c.threshold) out.push(`Lamp ${i + 1} is ${deg(x)} from any captured lamp direction: the render extrapolates.`);
    else if ((c.pair[i] ?? 0) > c.threshold && c.view <= c.threshold) {
      out.push(`Lamp ${i + 1} with this camera is ${deg(c.pair[i])} from any captured lamp–camera pair: the render extrapolates.`);
    }
  });
  return out.length ? out : null;
}

export function mount(main, ctx, args) {
  const objSel = h("select", { id: "render-object" });
  const sizeSel = h("select", { id: "render-size" }, ...[128, 256, 512].map((s) => h("option", { value: s, selected: s === 256 }, `${s}×${s}`)));
  const values = { lamps: [{ ...LAMP_DEFAULTS[0] }] };
  /** label, range input and its output; `set(value)` hears each move. */
  function slider(id, text, min, max, init, unit, step, set) {
    const out = h("output", { for: id, id: `${id}-value` }, `${init}${unit}`);
    const input = h("input", { id, type: "range", min, max, step, value: init });
    input.addEventListener("input", () => { set(Number(input.value)); out.textContent = `${input.value}${unit}`; request(); });
    return [h("label", { for: id }, text), input, out];
  }
  const sliders = h("div", { class: "sliders" }, ...SLIDERS.flatMap(([key, text, min, max, init, unit, step = 1]) => {
    values[key] = init;
    return slider(`slider-${key}`, text, min, max, init, unit, step, (x) => { values[key] = x; });
  }));
  const lampsBox = h("div", { id: "lamps" });
  const addLamp = h("button", { type: "button", id: "add-lamp", onclick: () => {
    values.lamps.push({ ...LAMP_DEFAULTS[values.lamps.length] });
    drawLamps(); request();
  } }, "Add lamp");
  // lamp 1 keeps the ids slider-lamp_az / slider-lamp_el; lamp n > 1: slider-lamp<n>_az …
  function drawLamps() {
    lampsBox.replaceChildren(...values.lamps.map((l, i) => {
      const prefix = i === 0 ? "lamp" : `lamp${i + 1}`;
      const kind = h("select", { id: `${prefix}-kind`, "aria-label": `lamp ${i + 1} kind` },
        h("option", { value: "distant", selected: l.kind === "distant" }, "distant (direction)"),
        h("option", { value: "point", selected: l.kind === "point" }, "point (position)"));
      kind.addEventListener("change", () => { l.kind = kind.value; drawLamps(); request(); });
      const rows = LAMP_SLIDERS.filter(([k]) => k !== "distance" || l.kind === "point").flatMap(([k, text, min, max, unit, step]) =>
        slider(`slider-${prefix}_${k}`, `Lamp ${i + 1} ${text}`, min, max, l[k], unit, step, (x) => { l[k] = x; }));
      const remove = values.lamps.length > 1 ? h("button", { type: "button", id: `remove-lamp-${i + 1}`, onclick: () => {
        values.lamps.splice(i, 1); drawLamps(); request();
      } }, `Remove lamp ${i + 1}`) : null;
      return h("fieldset", { class: "lamp", "data-lamp": i + 1 }, h("legend", {}, `Lamp ${i + 1}`),
        h("div", { class: "row" }, kind, remove), h("div", { class: "sliders" }, ...rows));
    }));
    addLamp.disabled = values.lamps.length >= MAX_LAMPS;
    addLamp.title = addLamp.disabled ? `at most ${MAX_LAMPS} lamps` : "";
  }
  drawLamps();
  const status = h("p", { id: "render-status", "aria-live": "polite", class: "muted" }, "");
  const img = h("img", { id: "render-img", alt: "rendered object" });
  const download = h("a", { id: "download", download: "render.png", href: "#", "aria-disabled": "true" }, "Download PNG");
  const coverageBox = h("p", { id: "coverage", "aria-live": "polite", class: "muted small" });
  const truthImg = h("img", { id: "truth-img", alt: "ground truth from the simulator" });
  const diff = h("canvas", { id: "diff", role: "img", "aria-label": "difference between render and truth" });
  const psnr = h("p", { id: "psnr", class: "headline", "aria-live": "polite" });
  const psnrFrame = h("p", { id: "psnr-frame", class: "muted small" });
  const truthFig = h("figure", { hidden: !ctx.config.truth_available }, truthImg, h("figcaption", {}, "Ground truth (simulator)"));
  const diffFig = h("figure", { hidden: !ctx.config.truth_available }, diff,
    h("figcaption", {}, "Difference ×4 (dark blue: background in both)"));
  const scoresBox = h("div", { id: "scores", hidden: !ctx.config.truth_available, role: "group", "aria-label": "render against the ground truth" },
    psnr, psnrFrame);

  // three cards: on a narrow window the render comes first, then the controls, then the comparison
  main.append(h("h1", {}, "Render"),
    h("div", { class: "render-layout" },
      h("div", { class: "card render-controls", id: "render-controls" },
        h("p", {}, h("label", { for: "render-object" }, "Object "), objSel, " ", h("label", { for: "render-size" }, "Size "), sizeSel),
        sliders, lampsBox, h("p", {}, addLamp), status, h("p", {}, download)),
      h("div", { class: "card render-view", id: "render-view" },
        h("figure", {}, img, h("figcaption", {}, "Render (BTF store)"), coverageBox)),
      h("div", { class: "card render-compare", hidden: !ctx.config.truth_available }, scoresBox,
        h("div", { class: "renders" }, truthFig, diffFig))));

  let objects = [];
  let renderPng = null, truthPng = null, renderReq = null, truthReq = null;
  let renders = 0;

  const sceneOf = (id) => {
    const o = objects.find((x) => objectId(x) === id) || {};
    return o.scene_name ?? o.scene ?? o.provenance?.scene ?? ctx.config.scene ?? null;
  };

  /** POST `body` to `url`; the PNG decoded exactly (png.js) and the coverage header. */
  async function fetchPng(url, body) {
    // renders and truths cost CPU: token. A busy service answers 503 ("retry shortly"): wait and retry a
    // few times rather than show an error for what is only a queue
    let resp;
    for (let attempt = 0; ; attempt++) {
      try {
        resp = await call("", url, { body, raw: true, action: true });
        break;
      } catch (e) {
        if (!(e instanceof ApiError) || e.status !== 503 || attempt >= BUSY_RETRIES) throw e;
        status.textContent = "Busy: retrying…";
        await new Promise((r) => setTimeout(r, 1000 * (attempt + 1)));
      }
    }
    const blob = await resp.blob();
    return { blob, png: await decodePng(blob), coverage: parseCoverage(resp.headers.get(COVERAGE_HEADER)) };
  }

  /** Remove the figures of an earlier pair, so nothing on the page scores images it does not show. */
  function clearScores(message) {
    psnr.textContent = message;
    psnrFrame.textContent = "";
    for (const k of ["psnr", "ssim", "psnrFrame", "objectPixels"]) delete psnr.dataset[k];
    diff.width = 0; diff.height = 0;
  }

  function showCoverage(c) {
    const warnings = coverageWarnings(c);
    coverageBox.dataset.outside = warnings ? "true" : "false";
    if (warnings) {
      coverageBox.className = "coverage-warning";
      coverageBox.setAttribute("role", "alert");
      coverageBox.textContent = warnings.join(" ");
    } else {
      coverageBox.className = "muted small";
      coverageBox.removeAttribute("role");
      coverageBox.textContent = c ? `Within the captured directions: camera ${Math.round(c.view)}°, ` +
        c.light.map((x, i) => `lamp ${i + 1} ${Math.round(x)}°`).join(", ") + ` from the nearest (limit ${c.threshold}°).` : "";
    }
  }

  function updateDiff() {
    // Compare only images of the same request, so the figures never mix two slider positions.
    if (!renderPng || !truthPng) return;
    if (renderReq !== truthReq) { clearScores("Comparing…"); return; }
    const [a, b] = [renderPng, truthPng];
    if (a.width !== b.width || a.height !== b.height) { clearScores("The render and the truth differ in size."); return; }
    const s = compare(a, b, diff);
    const db = (x) => (x === Infinity ? "∞" : fmtNum(x, 2));
    if (s.psnrObject === null) {
      psnr.textContent = s.coverage ? "No object in view: no object PSNR." : "The images carry no coverage: no object PSNR.";
    } else {
      psnr.textContent = `Object PSNR ${db(s.psnrObject)} dB · SSIM ${s.ssimObject === null ? "–" : fmtNum(s.ssimObject, 4)}`;
      psnr.dataset.psnr = s.psnrObject;
      if (s.ssimObject !== null) psnr.dataset.ssim = s.ssimObject;
      psnr.dataset.objectPixels = s.objectPixels;
    }
    psnr.title = "PSNR over the pixels where the render or the truth shows the object; SSIM over the object's bounding box";
    psnrFrame.textContent = `Whole frame ${db(s.psnrFrame)} dB (includes the black background both images share; ${s.objectPixels} object pixels of ${a.width * a.height})`;
    psnr.dataset.psnrFrame = s.psnrFrame;
  }

  const renderQ = new Coalescer(
    (req) => fetchPng(api("render", `${RENDER.renders(objSel.value)}?alpha=true`), req),
    ({ blob, png, coverage }, req) => {
      renders += 1;
      renderPng = png; renderReq = req;
      const url = URL.createObjectURL(blob);
      img.src = url;
      img.dataset.renders = renders;
      download.href = url;
      download.removeAttribute("aria-disabled");
      status.textContent = `Rendered (${renders} so far).`;
      status.className = "muted";
      showCoverage(coverage);
      updateDiff();
    },
    (e) => {
      // nothing may keep scoring or warning about an image that is not the current request's
      renderPng = null; renderReq = null;
      img.removeAttribute("src");
      download.href = "#"; download.setAttribute("aria-disabled", "true");
      showCoverage(null);
      clearScores("No comparison: the render failed.");
      showError(e, status);
    });
  const truthQ = new Coalescer(
    (req) => fetchPng(api("dome", `${DOME.truth}?alpha=true`), { scene: sceneOf(objSel.value), request: req }),
    ({ blob, png }, req) => {
      truthPng = png; truthReq = req; truthImg.src = URL.createObjectURL(blob); updateDiff();
    },
    (e) => { truthPng = null; truthReq = null; truthImg.removeAttribute("src"); clearScores(`No ground truth: ${e.message}`); });

  function request() {
    if (!objSel.value) return;
    const req = buildRequest(values, Number(sizeSel.value));
    status.textContent = "Rendering…";
    renderQ.submit(req);
    if (ctx.config.truth_available) truthQ.submit(req);
  }

  async function loadObjects() {
    try {
      const body = await call("render", RENDER.objects);
      objects = Array.isArray(body) ? body : body.objects || [];
      const want = args[0];
      objSel.replaceChildren(...objects.map((o) => { const id = objectId(o); return h("option", { value: id, selected: id === want }, id); }));
      if (!objects.length) { status.textContent = "No objects yet: process a capture on the Jobs page."; return; }
      request();
    } catch (e) {
      status.textContent = `Render service unavailable: ${e.message}`;
      status.className = "down-state";
    }
  }
  objSel.addEventListener("change", request);
  sizeSel.addEventListener("change", request);
  loadObjects();
  // inspected by the browser tests: requests sent, and the request of the image on show
  window.lightdomeRender = { renderQ, truthQ, shown: () => renderReq };
  return () => { delete window.lightdomeRender; };
}
