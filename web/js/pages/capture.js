// Capture page: scene and plan, the estimate before starting, session control, live progress and frames.
import { call, fmtNum, fmtSeconds, h, showError, stream } from "../api.js";
import { RIG, api } from "../endpoints.js";
import { ESTOP_TEXT, readRig } from "./rig.js";

const ACTIVE = new Set(["running", "pausing", "paused", "aborting", "starting"]);
const WATCHED_KEY = "lightdome.capture.session"; // the session shown, kept while the tab lives
// Thumbnails on one page of the frame grid: a 2,016-frame session is 21 pages of images, never 2,016 at once.
export const FRAMES_PAGE = 96;

export const sessionName = (s) => s.name ?? s.id ?? s.session_id ?? s.session;

// The time scales offered (virtual seconds per real second); the rig's present one is added when it is another.
const TIME_SCALES = [[0, "0 (instant)"], [1, "1× (real time)"], [5, "5×"], [20, "20×"], [100, "100×"]];
const fmtTimeScale = (ts) => (typeof ts === "number" ? (ts === 0 ? "0 (instant)" : `${fmtNum(ts, ts < 10 ? 1 : 0)}×`) : "–");

export function mount(main, ctx, [linked] = []) {
  // The dome's scene is fixed when the dome starts (`lightdome sim dome --scene`): shown, not chosen.
  const sceneOut = h("output", { id: "scene" }, ctx.config.scene || "unknown");
  const planSel = h("select", { id: "plan" });
  const planText = h("textarea", { id: "plan-json", rows: 5, cols: 40, placeholder: '{"grid": ...}  (optional: a plan as JSON instead of a built-in)' });
  const nameIn = h("input", { id: "session-name", type: "text", placeholder: "automatic", pattern: "[A-Za-z0-9][A-Za-z0-9._-]{0,63}" });
  const estimate = h("p", { id: "estimate", "aria-live": "polite" }, "Pick a plan to see its frame count and duration.");
  const startBtn = h("button", { type: "button", class: "primary", id: "start", onclick: start }, "Start capture");
  const formErr = h("p", { class: "error", role: "alert", id: "capture-error" });
  // The time scale is the whole simulated stack's (servo emulator, dome, rig): the rig forwards a new one to
  // the dome (PUT /v1/rig/time_scale); not while a session is active, and only with the simulated dome.
  const timeScale = h("output", { id: "time-scale" }, "–");
  const tsChoice = h("select", { id: "time-scale-choice", "aria-label": "new time scale" },
    ...TIME_SCALES.map(([v, label]) => h("option", { value: String(v) }, label)));
  const tsSet = h("button", { type: "button", id: "time-scale-set", onclick: setTimeScale }, "Set");
  const tsNote = h("span", { class: "muted", id: "time-scale-note" });
  const tsErr = h("p", { class: "error", role: "alert", id: "time-scale-error" });
  const estopBox = h("div", { class: "estop-state active", id: "capture-estop", role: "status", hidden: true },
    h("p", {}, ESTOP_TEXT), h("a", { href: "#/rig" }, "Clear it on the Rig page"));

  const stateEl = h("span", { class: "state", id: "session-state" }, "idle");
  const progress = h("progress", { id: "progress", max: 1, value: 0, "aria-label": "capture progress" });
  const progText = h("p", { id: "progress-text", "aria-live": "polite" }, "No session running.");
  const reason = h("p", { id: "session-reason", class: "error", role: "alert" });
  // the next step once a session has succeeded: the Jobs page's Process form with this session chosen
  const nextStep = h("a", { class: "next", id: "process-next", hidden: true }, "Process →");
  const streamState = h("span", { class: "muted", id: "stream-state" });
  const pauseBtn = h("button", { type: "button", id: "pause", onclick: () => action("pause") }, "Pause");
  const resumeBtn = h("button", { type: "button", id: "resume", onclick: () => action("resume") }, "Resume");
  const abortBtn = h("button", { type: "button", id: "abort", onclick: () => action("abort") }, "Abort");
  const latest = h("figure", { class: "latest", id: "latest" }, h("figcaption", {}, "Latest frame"));
  const grid = h("div", { class: "frames", id: "frames", "aria-label": "frames captured so far" });
  const prevPage = h("button", { type: "button", id: "frames-prev", onclick: () => goPage(page - 1) }, "‹ Earlier");
  const nextPage = h("button", { type: "button", id: "frames-next", onclick: () => goPage(page + 1) }, "Later ›");
  const pageText = h("span", { id: "frames-page", class: "muted", "aria-live": "polite" });
  const pager = h("div", { class: "row", id: "frames-pager", hidden: true }, prevPage, pageText, nextPage);
  const sessions = h("tbody", { id: "sessions" });

  const simOnly = ctx.config.mode === "sim";
  main.append(
    h("h1", {}, "Capture"),
    estopBox,
    h("div", { class: "grid" },
      h("div", { class: "card" },
        h("h2", {}, "New session"),
        simOnly ? h("p", {}, h("label", { for: "scene" }, "Scene (simulated dome) "), sceneOut) : h("p", { class: "muted" }, "Object: whatever is on the platform."),
        h("p", {}, h("label", { for: "plan" }, "Plan "), planSel),
        h("p", {}, h("label", { for: "plan-json" }, "Or a plan as JSON"), h("br"), planText),
        h("p", {}, h("label", { for: "session-name" }, "Session name "), nameIn),
        simOnly ? h("div", { id: "time-scale-control" },
          h("p", { class: "row" }, h("span", {}, "Time scale ", timeScale), h("label", { for: "time-scale-choice" }, "change to"),
            tsChoice, tsSet, tsNote),
          h("p", { class: "muted" }, "Virtual seconds per real second for the whole simulated stack (servo emulator, dome, rig)."),
          tsErr) : null,
        estimate, h("div", { class: "row" }, startBtn), formErr),
      h("div", { class: "card", id: "session-card" },
        h("h2", {}, "Session ", h("span", { id: "session-id" }, ""), " ", stateEl, " ", streamState),
        progress, progText, reason, nextStep,
        h("div", { class: "row" }, pauseBtn, resumeBtn, abortBtn),
        latest)),
    h("div", { class: "card" }, h("h2", {}, "Frames so far"), pager, grid),
    h("div", { class: "card" }, h("h2", {}, "Sessions"),
      h("div", { class: "table-wrap" }, h("table", {},
        h("thead", {}, h("tr", {}, ...["Session", "State", "Frames", "Reason", ""].map((t) => h("th", { scope: "col" }, t)))),
        sessions))));

  let current = null;    // session id shown
  let live = null;       // SSE subscription to the rig's events
  let shownFrames = 0;   // frames known to be written (the grid shows one page of them)
  let page = 0;          // the grid's page
  let follow = true;     // the grid shows the last page, and moves on with the capture
  let nFrames = 0;
  let pollTimer = null;
  let estopped = false;

  async function refreshRig() {
    const info = await readRig();
    estopped = Boolean(info && (info.state === "estopped" || info.estop));
    estopBox.hidden = !estopped;
    startBtn.disabled = estopped;
    startBtn.title = estopped ? "blocked while the E-STOP is in effect" : "";
    showTimeScale(info);
  }

  let tsChosen = false; // the user picked a value not set yet: the poll leaves the choice alone
  function showTimeScale(info) {
    const ts = info?.config?.time_scale;
    timeScale.textContent = fmtTimeScale(ts);
    if (typeof ts === "number" && !tsChosen) {
      if (![...tsChoice.options].some((o) => Number(o.value) === ts)) tsChoice.append(h("option", { value: String(ts) }, fmtTimeScale(ts)));
      tsChoice.value = [...tsChoice.options].find((o) => Number(o.value) === ts).value;
    }
    // refused by the rig anyway; said here before anyone tries
    const why = !info ? "the rig service is unavailable"
      : info.config?.camera?.kind !== "sim" ? "this rig has no simulated dome (camera kind " + (info.config?.camera?.kind ?? "?") + ")"
      : info.active_session ? `blocked while session ${info.active_session} is active`
      : "";
    tsChoice.disabled = tsSet.disabled = Boolean(why);
    tsNote.textContent = why;
    tsSet.title = why;
  }

  async function setTimeScale() {
    tsErr.textContent = "";
    tsSet.disabled = true;
    try {
      const info = await call("rig", RIG.timeScale, { method: "PUT", body: { time_scale: Number(tsChoice.value) }, action: true });
      tsChosen = false;
      showTimeScale(info);
    } catch (e) {
      showError(e, tsErr);
      await refreshRig();
    }
  }

  function planBody() {
    const txt = planText.value.trim();
    if (txt) {
      try { return JSON.parse(txt); } catch (e) { throw new Error(`the plan is not valid JSON: ${e.message}`); }
    }
    return planSel.value;
  }

  let estimateSeq = 0; // only the answer to the latest question is shown (answers can overtake)
  async function updateEstimate() {
    const seq = ++estimateSeq;
    try {
      const plan = planBody();
      // a built-in plan's estimate is cached by the rig and open; an inline plan's costs CPU: the token
      const est = typeof plan === "string" ? await call("rig", RIG.planEstimate(plan))
        : await call("rig", RIG.estimate, { body: { plan }, action: true });
      if (seq !== estimateSeq) return;
      const frames = est.frames ?? est.n_frames ?? est.frame_count;
      const dur = est.total_s ?? est.duration_s;
      estimate.textContent = `${frames} frames, about ${fmtSeconds(dur)}.`;
      estimate.className = "";
      estimate.dataset.frames = frames;
    } catch (e) {
      if (seq !== estimateSeq) return;
      estimate.textContent = `Cannot estimate: ${e.message}`;
      estimate.className = "error";
    }
  }

  async function loadChoices() {
    try {
      const plans = await call("rig", RIG.plans);
      // {name: description} (the rig service), or a list of names / {name} objects
      const planList = Array.isArray(plans) ? plans.map((p) => (typeof p === "string" ? [p, ""] : [p.name, p.description || ""]))
        : Object.entries(plans);
      planSel.replaceChildren(...planList.map(([n, d]) => h("option", { value: n, title: d }, d ? `${n} – ${d}` : n)));
      updateEstimate();
    } catch (e) {
      estimate.textContent = `Rig service unavailable: ${e.message}`;
      estimate.className = "down-state";
    }
  }

  async function start() {
    formErr.textContent = "";
    try {
      const name = nameIn.value.trim() || `s-${new Date().toISOString().replace(/[-:]/g, "").replace("T", "-").slice(0, 15)}`;
      const body = { name, plan: planBody() };
      startBtn.disabled = true;
      const s = await call("rig", RIG.sessions, { body, action: true });
      watch(sessionName(s) || name, s);
      refreshRig(); // the time scale is fixed while it runs
    } catch (e) {
      showError(e, formErr);
    } finally {
      startBtn.disabled = estopped;
    }
  }

  async function action(a) {
    if (!current) return;
    reason.textContent = "";
    try {
      const s = await call("rig", RIG.sessionAction(current, a), { body: {}, action: true });
      if (s && typeof s === "object") show(s);
    } catch (e) { showError(e, reason); }
  }

  function frameUrl(i, thumb) { return api("rig", thumb ? RIG.thumbnail(current, i) : RIG.frame(current, i)); }

  const thumb = (i) => h("img", { src: frameUrl(i, true), alt: `frame ${i + 1}`, loading: "lazy", "data-index": i });
  const lastPage = () => Math.max(0, Math.ceil(shownFrames / FRAMES_PAGE) - 1);

  function drawPage() {
    const a = page * FRAMES_PAGE, b = Math.min(shownFrames, a + FRAMES_PAGE);
    const imgs = [];
    for (let i = a; i < b; i++) imgs.push(thumb(i));
    grid.replaceChildren(...imgs);
    updatePager();
  }

  function updatePager() {
    const pages = lastPage() + 1;
    const a = page * FRAMES_PAGE, b = Math.min(shownFrames, a + FRAMES_PAGE);
    pager.hidden = pages <= 1;
    pageText.textContent = ` frames ${a + 1}–${b} of ${shownFrames} (page ${page + 1} of ${pages}) `;
    prevPage.disabled = page <= 0;
    nextPage.disabled = page >= pages - 1;
  }

  function goPage(p) {
    page = Math.min(Math.max(0, p), lastPage());
    follow = page === lastPage();
    drawPage();
  }

  function addFrames(upTo) {
    if (upTo <= shownFrames) return;
    const before = shownFrames;
    shownFrames = upTo;
    latest.replaceChildren(h("img", { id: "latest-img", src: frameUrl(upTo - 1, false), alt: `latest frame, ${upTo}` }),
      h("figcaption", {}, `Latest frame: ${upTo} of ${nFrames}`));
    if (follow && page !== lastPage()) { page = lastPage(); drawPage(); return; }
    // the new frames that fall on the page shown (none when the user went back to an earlier, full page)
    for (let i = Math.max(before, page * FRAMES_PAGE); i < Math.min(upTo, (page + 1) * FRAMES_PAGE); i++) grid.append(thumb(i));
    updatePager();
  }

  /** Show a session's status (SessionInfo of the rig service). */
  function show(s) {
    const state = s.state ?? s.status;
    const p = s.progress || s;
    const done = p.frame ?? p.frames_done ?? 0;
    nFrames = p.total ?? p.n_frames ?? nFrames;
    const exit = s.exit_status;
    stateEl.textContent = exit ? `${state}: ${exit}` : state;
    stateEl.className = `state ${exit || state}`;
    progress.max = Math.max(1, nFrames);
    progress.value = done;
    const active = ACTIVE.has(state);
    progText.textContent = `Frame ${done} of ${nFrames}` + (active ? ` · ETA ${fmtSeconds(p.eta_s)}` : "");
    reason.textContent = s.reason ? `Reason: ${s.reason}` : "";
    nextStep.hidden = exit !== "success" || !s.name;
    if (s.name) nextStep.href = `#/jobs/${encodeURIComponent(s.name)}`;
    pauseBtn.disabled = state !== "running";
    resumeBtn.disabled = !(state === "paused" || exit === "fail" || exit === "abort");
    abortBtn.disabled = !active;
    addFrames(done);
  }

  let updateSeq = 0; // answers can overtake each other: show only the latest
  async function update() {
    if (!current) return;
    const mine = ++updateSeq;
    try {
      const s = await call("rig", RIG.session(current));
      if (mine === updateSeq) show(s);
    } catch (e) {
      if (mine !== updateSeq) return;
      if (e.status === 404 && sessionStorage.getItem(WATCHED_KEY) === current) sessionStorage.removeItem(WATCHED_KEY);
      reason.textContent = e.message;
    }
  }

  function watch(id, initial) {
    if (current !== id) { grid.replaceChildren(); shownFrames = 0; page = 0; follow = true; updatePager(); }
    current = id;
    sessionStorage.setItem(WATCHED_KEY, id);
    document.getElementById("session-id").textContent = id;
    if (initial && initial.state) show(initial);
    update();
    refreshSessions();
  }

  async function refreshSessions() {
    try {
      const body = await call("rig", RIG.sessions);
      const list = Array.isArray(body) ? body : body.sessions || [];
      sessions.replaceChildren(...list.map((s) => {
        const id = sessionName(s);
        const p = s.progress || {};
        return h("tr", { "data-session": id },
          h("td", {}, id), h("td", {}, `${s.state ?? ""} ${s.exit_status ?? ""}`),
          h("td", {}, `${p.frame ?? 0} / ${p.total ?? "?"}`),
          h("td", {}, s.reason || ""),
          h("td", {}, h("button", { type: "button", onclick: () => watch(id) }, "Show")));
      }));
      // Pick up a session started elsewhere (another browser, the CLI) when nothing is shown.
      if (!current) {
        const running = list.find((s) => ACTIVE.has(s.state));
        if (running) {
          watch(sessionName(running));
          refreshRig(); // the time scale is fixed while it runs: say so now, not at the next poll
        }
      }
    } catch { /* the service banner says it is down */ }
  }

  planSel.addEventListener("change", () => { planText.value = ""; updateEstimate(); });
  planText.addEventListener("change", updateEstimate);
  tsChoice.addEventListener("change", () => { tsChosen = true; tsErr.textContent = ""; });
  pauseBtn.disabled = resumeBtn.disabled = abortBtn.disabled = true;
  loadChoices();
  refreshRig();
  const remembered = linked || sessionStorage.getItem(WATCHED_KEY);
  if (remembered) watch(remembered); else refreshSessions();
  // Events say *that* something changed; the status call says what, so a missed event loses nothing.
  let lastState = null;
  live = stream(api("rig", RIG.events), {
    // a session started elsewhere (the CLI, another browser) announces itself with its first progress
    progress: () => { if (current) update(); else refreshSessions(); },
    state: () => { update(); refreshSessions(); refreshRig(); }, fault: update,
    estop: () => { update(); refreshRig(); },
  }, (st) => {
    streamState.textContent = st === "open" ? "· live" : st === "reconnecting" ? "· reconnecting…" : "";
    if (st === "open" && lastState === "reconnecting") { update(); refreshSessions(); }
    lastState = st;
  });
  pollTimer = setInterval(() => { if (current) update(); refreshSessions(); refreshRig(); }, 5000);
  return () => { if (live) live.close(); clearInterval(pollTimer); };
}
