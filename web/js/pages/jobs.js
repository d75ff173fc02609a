// Jobs page: processing jobs with stages, progress, timings and errors; cancel, retry; the quality report.
import { call, fmtNum, fmtSeconds, h, showError, stream } from "../api.js";
import { GATEWAY, JOBS, RENDER, RIG, api } from "../endpoints.js";
import { hemisphere, histogram, rankHeatmap } from "../charts.js";

const ACTIVE = new Set(["queued", "running"]);

export function jobId(j) { return j.id ?? j.job_id; }

/** Object name of a job: its output store's name without ".zarr". */
export function objectOf(j) {
  const out = j.request?.out ?? j.object ?? "";
  return out.split("/").filter(Boolean).pop()?.replace(/\.zarr$/, "") ?? "";
}

/** Draw the report's pictures and figures into `box`. Fields are described in docs/dashboard.md. */
export function renderReport(box, report) {
  box.replaceChildren();
  if (!report) { box.append(h("p", { class: "muted" }, "No quality report yet.")); return; }
  const ipp = report.images_per_patch || {};
  const hist = report.residual_histogram || report.residuals?.histogram;
  const ranks = report.rank_per_patch || report.ranks || report.pca?.rank_per_patch;
  const layout = report.patch_layout || report.layout;
  const cov = report.coverage || {};
  const c1 = h("canvas", { class: "chart", id: "chart-residuals", role: "img", "aria-label": "histogram of residual error" });
  const c2 = h("canvas", { class: "chart", id: "chart-ranks", role: "img", "aria-label": "PCA rank per patch on the texture layout" });
  const c3 = h("canvas", { class: "chart", id: "chart-view", role: "img", "aria-label": "coverage of local view directions" });
  const c4 = h("canvas", { class: "chart", id: "chart-light", role: "img", "aria-label": "coverage of local light directions" });
  box.append(
    h("dl", { class: "kv" },
      h("dt", {}, "Images per patch (fit / PCA / total)"), h("dd", {}, `${fmtNum(ipp.fit)} / ${fmtNum(ipp.pca)} / ${fmtNum(ipp.total)}`),
      h("dt", {}, "Compression ratio"), h("dd", {}, fmtNum(report.compression_ratio, 1)),
      h("dt", {}, "Silhouette IoU / hull IoU"), h("dd", {}, `${fmtNum(report.silhouette_iou, 3)} / ${fmtNum(report.hull_iou, 3)}`),
      report.alignment ? [h("dt", {}, "Alignment error"), h("dd", {}, `${fmtNum(report.alignment.rotation_error_deg, 3)}° · ${fmtNum(report.alignment.translation_error_mm, 3)} mm`)] : [],
      // the store's reconstruction against the samples it was built from, over observed object texels:
      // a fit figure, not a render's score against the truth (the Render page has that), never whole-frame
      typeof report.fit_psnr_object_db === "number" ? [
        h("dt", {}, "fit PSNR (captured samples, object texels)"),
        h("dd", { id: "fit-psnr", title: "PSNR of the store's reconstruction against the captured samples, over the object texels that were observed" }, `${fmtNum(report.fit_psnr_object_db, 2)} dB`)] : []),
    h("div", { class: "grid" },
      h("figure", {}, c1, h("figcaption", {}, "Residual error histogram (8-bit units)")),
      h("figure", {}, c2, h("figcaption", {}, "PCA rank per patch on the texture layout")),
      h("figure", {}, h("div", { class: "row" }, c3, c4), h("figcaption", {}, "Coverage of the local view (left) and light (right) hemispheres"),
        h("p", { class: "small muted", id: "coverage-legend" }, "Each disc is a hemisphere seen from above the surface: the centre is " +
          "along the normal (θ 0°), the rings are θ 30°, 60° and 90° (grazing), the angle around is φ (0° to the right); " +
          "a dot is a captured direction, from purple (few samples) to yellow (most)."))));
  histogram(c1, hist);
  rankHeatmap(c2, ranks, layout);
  hemisphere(c3, cov.view, "view θv, φv");
  hemisphere(c4, cov.light, "light θl, φl");
}

// The pipeline's stages in order (lightdome.models.jobs.STAGES).
const STAGES = ["prepare", "silhouettes", "carve", "align", "patches", "blocks", "fill", "finalise"];

/** Stage rows from a JobStatus that names only the current stage; timings from the report if any. */
export function deriveStages(j) {
  const cur = STAGES.indexOf(j.stage);
  const timings = j.report?.timings_s || j.timings_s || {};
  return STAGES.map((name, i) => {
    let state = "waiting";
    if (j.state === "succeeded" || i < cur) state = "done";
    else if (i === cur) state = j.state === "running" ? "running" : j.state;
    const percent = state === "done" ? 100 : i === cur && name === "blocks" && j.n_blocks ? 100 * j.blocks_done / j.n_blocks : state === "running" ? null : 0;
    return { name, state, percent, duration_s: timings[name] };
  });
}

/** The next step after a job that succeeded: render its object (nothing for any other state). */
export function renderLink(j, id) {
  const obj = objectOf(j);
  if (j.state !== "succeeded" || !obj) return null;
  return h("a", { href: `#/render/${encodeURIComponent(obj)}`, class: "next", id, "data-render": obj }, "Render →");
}

// #/jobs/<session>: the Process form opens with that finished session chosen (the Capture page's next step)
export function mount(main, ctx, args = []) {
  const captureSel = h("select", { id: "job-capture" });
  const objectIn = h("input", { id: "job-object", type: "text", placeholder: "same as the session", pattern: "[A-Za-z0-9][A-Za-z0-9._-]{0,63}" });
  const paramsIn = h("input", { id: "job-params", type: "text", size: 40, placeholder: '{"max_rank": 16}  (optional; defaults follow the capture)' });
  const submitBtn = h("button", { type: "button", class: "primary", id: "submit-job", onclick: submit }, "Process");
  // an existing object is replaced only when asked (the old store stays until the new one is complete)
  const replaceIn = h("input", { type: "checkbox", id: "job-replace" });
  const formErr = h("p", { class: "error", role: "alert", id: "job-error" });
  const tbody = h("tbody", { id: "jobs" });
  const listState = h("p", { class: "muted", id: "jobs-state" });
  const detail = h("div", { class: "card", id: "job-detail" }, h("p", { class: "muted" }, "Select a job to see its stages."));

  main.append(
    h("h1", {}, "Jobs"),
    h("div", { class: "card" }, h("h2", {}, "Process a capture"),
      h("div", { class: "row" },
        h("label", { for: "job-capture" }, "Capture session"), captureSel,
        h("label", { for: "job-object" }, "Object name"), objectIn,
        h("label", { for: "job-params" }, "Pipeline parameters (JSON)"), paramsIn,
        h("label", { for: "job-replace" }, replaceIn, " Replace the existing object"), submitBtn), formErr),
    h("div", { class: "card" }, h("h2", {}, "All jobs"), listState,
      h("div", { class: "table-wrap" }, h("table", {},
        h("thead", {}, h("tr", {}, ...["Job", "Object", "State", "Stage", "Progress", "ETA", "Error", ""].map((t) => h("th", { scope: "col" }, t)))),
        tbody))),
    detail);

  let selected = null;
  let live = null;

  async function loadCaptures() {
    try {
      const body = await call("rig", RIG.sessions);
      const list = (Array.isArray(body) ? body : body.sessions || []).filter((s) => s.state === "finished" && s.exit_status === "success");
      captureSel.replaceChildren(...list.map((s) => { const id = s.name ?? s.id; return h("option", { value: id, selected: id === args[0] }, id); }));
      if (args[0] && captureSel.value !== args[0]) formErr.textContent = `Session ${args[0]} is not a finished capture that can be processed.`;
    } catch { captureSel.replaceChildren(h("option", { value: "" }, "rig service unavailable")); }
  }

  async function submit() {
    formErr.textContent = "";
    if (!captureSel.value) { formErr.textContent = "Choose a finished capture session first."; return; }
    try {
      submitBtn.disabled = true;
      // The gateway turns a session name into the job API's request (it knows where stores live).
      const body = { session: captureSel.value };
      if (objectIn.value.trim()) body.object = objectIn.value.trim();
      if (replaceIn.checked) body.replace = true;
      if (paramsIn.value.trim()) {
        try { body.params = JSON.parse(paramsIn.value); } catch (e) { throw new Error(`parameters are not valid JSON: ${e.message}`); }
      }
      const j = await call("", GATEWAY.process, { body, action: true });
      await refresh();
      select(jobId(j));
    } catch (e) { showError(e, formErr); } finally { submitBtn.disabled = false; }
  }

  async function refresh() {
    try {
      const body = await call("jobs", JOBS.jobs);
      const list = Array.isArray(body) ? body : body.jobs || [];
      // the list is the backstop for the details: a missed event is caught here within 3 s
      const sel = list.find((j) => jobId(j) === selected);
      if (sel && detail.dataset.shown !== `${sel.state}:${sel.percent}`) {
        call("jobs", JOBS.job(selected)).then((j) => { if (jobId(j) === selected) showJob(j); }).catch(() => {});
      }
      listState.textContent = list.length ? "" : "No jobs yet.";
      listState.className = "muted";
      tbody.replaceChildren(...list.map((j) => h("tr", { "data-job": jobId(j) },
        h("td", {}, jobId(j)), h("td", {}, objectOf(j)),
        h("td", {}, h("span", { class: `state ${j.state}` }, j.state)),
        h("td", {}, j.stage ?? ""), h("td", {}, `${fmtNum(j.percent, 0)} %`), h("td", {}, ACTIVE.has(j.state) ? fmtSeconds(j.eta_s) : ""),
        h("td", { class: "error" }, j.error ?? ""),
        h("td", {}, h("span", { class: "row" }, h("button", { type: "button", onclick: () => select(jobId(j)) }, "Details"),
          renderLink(j))))));
    } catch (e) {
      listState.textContent = `Job service unavailable: ${e.message}`;
      listState.className = "down-state";
    }
  }

  async function jobAction(id, a) {
    try { await call("jobs", JOBS.action(id, a), { body: {}, action: true }); await refresh(); select(id); } catch (e) { showError(e); }
  }

  function showJob(j) {
    const stages = j.stages || deriveStages(j);
    detail.dataset.shown = `${j.state}:${j.percent}`;
    const reportBox = h("div", { id: "report" });
    detail.replaceChildren(
      h("h2", {}, `Job ${jobId(j)} `, h("span", { class: `state ${j.state}`, id: "job-state" }, j.state)),
      h("progress", { max: 100, value: j.percent ?? 0, "aria-label": "job progress" }),
      h("p", {}, `Stage: ${j.stage ?? "–"} · ${fmtNum(j.percent, 0)} %` + (ACTIVE.has(j.state) ? ` · ETA ${fmtSeconds(j.eta_s)}` : "")),
      j.error ? h("p", { class: "error", role: "alert", id: "job-failure" }, `Error: ${j.error}`) : "",
      j.state === "succeeded" ? h("p", { class: "next-step" }, `Next: the object ${objectOf(j)} is ready. `, renderLink(j, "job-render-link"),
        " · ", h("a", { href: `#/objects/${encodeURIComponent(objectOf(j))}` }, "Object details")) : "",
      h("div", { class: "row" },
        h("button", { type: "button", id: "cancel-job", disabled: !ACTIVE.has(j.state), onclick: () => jobAction(jobId(j), "cancel") }, "Cancel"),
        h("button", { type: "button", id: "retry-job", disabled: !(j.state === "failed" || j.state === "cancelled"), onclick: () => jobAction(jobId(j), "retry") }, "Retry")),
      h("div", { class: "table-wrap" }, h("table", {},
        h("thead", {}, h("tr", {}, ...["Stage", "State", "Progress", "Time"].map((t) => h("th", { scope: "col" }, t)))),
        h("tbody", {}, ...stages.map((s) => h("tr", {},
          h("td", {}, s.name), h("td", {}, s.state ?? ""), h("td", {}, s.percent == null ? "…" : `${fmtNum(s.percent, 0)} %`),
          h("td", {}, s.duration_s != null ? `${fmtNum(s.duration_s, 2)} s` : "")))))),
      h("h2", {}, "Quality report"), reportBox);
    if (j.state === "succeeded") {
      const rep = j.report ?? null;
      if (!rep) { // the report (with the stage timings) comes from the store: fetch it, then redraw
        loadReport(j).then((r) => { if (selected === jobId(j)) { j.report = r; showJob(j); } })
          .catch((e) => { reportBox.textContent = `No report yet: ${e.message}`; });
        renderReport(reportBox, null);
        return;
      }
      renderReport(reportBox, rep);
    } else renderReport(reportBox, null);
  }

  /** Figures from the BTF store's quality report (the render service's object, `quality`), pictures'
   * data from the render service too (GET /v1/objects/{id}/quality). The job API keeps no report of its own: the store is where it lives. */
  async function loadReport(j) {
    const obj = objectOf(j);
    const [figures, pictures] = await Promise.all([
      call("render", RENDER.object(obj)).then((o) => o.quality || {}),
      call("render", RENDER.quality(obj)).catch(() => ({})),
    ]);
    return { ...figures, ...pictures };
  }

  async function select(id) {
    selected = id;
    if (live) { live.close(); live = null; }
    try { showJob(await call("jobs", JOBS.job(id))); } catch (e) { showError(e); return; }
    let seq = 0; // answers can overtake each other: show only the latest
    const update = async () => {
      const mine = ++seq;
      try {
        const j = await call("jobs", JOBS.job(id));
        if (mine !== seq) return;
        if (selected === id) showJob(j);
        if (!ACTIVE.has(j.state) && live) { live.close(); live = null; refresh(); }
      } catch { /* shown by the banner */ }
    };
    // Events say *that* something changed; the status call says what, so a missed event loses nothing.
    live = stream(api("jobs", JOBS.events(id)), { message: update, state: update, stage: update, block: update, error: update });
  }

  loadCaptures();
  refresh();
  const timer = setInterval(refresh, 3000);
  return () => { clearInterval(timer); if (live) live.close(); };
}
