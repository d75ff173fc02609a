// Rig page: every servo's state, jog and home with the soft limits shown, the emergency stop's state.
import { call, fmtNum, h, showError, toast } from "../api.js";
import { RIG } from "../endpoints.js";

const AXES = ["alpha", "beta", "gamma", "lambda"];
const AXIS_LABEL = { alpha: "α (platform)", beta: "β (platform)", gamma: "γ (platform)", lambda: "λ (lamp arm)" };
const AXIS_SYMBOL = { alpha: "α", beta: "β", gamma: "γ", lambda: "λ" };

/** Accept the rig's servo list in the shapes it may come in: list, {servos: list}, or {axis: state}. */
export function normaliseServos(body) {
  let list = Array.isArray(body) ? body : body && Array.isArray(body.servos) ? body.servos : null;
  if (!list && body && typeof body === "object") {
    const src = body.servos && typeof body.servos === "object" ? body.servos : body;
    list = Object.entries(src).filter(([, v]) => v && typeof v === "object").map(([axis, v]) => ({ axis, ...v }));
  }
  return (list || []).map((s) => ({
    axis: s.axis ?? s.name ?? "",
    id: s.id ?? s.servo_id,
    present: s.present_position_deg ?? s.present_deg ?? s.position_deg,
    goal: s.goal_position_deg ?? s.goal_deg,
    moving: s.moving,
    torque: s.torque_enabled ?? s.torque,
    temperature: s.temperature_c,
    voltage: s.voltage_v,
    error: s.hardware_error ?? 0,
    errorNames: s.hardware_error_names ?? [],
    min: s.min_deg ?? s.limits?.min_deg,
    max: s.max_deg ?? s.limits?.max_deg,
  }));
}

/** GET /v1/rig, or null when the rig service does not answer it. */
export async function readRig() {
  try { return await call("rig", RIG.rig); } catch { return null; }
}

export const ESTOP_TEXT = "E-STOP in effect: torque is off on every servo. Jog, Home and Start are blocked " +
  "until torque is turned on again.";

export function mount(main) {
  const status = h("p", { class: "muted", id: "rig-status", "aria-live": "polite" }, "Reading the servos…");
  const tbody = h("tbody");
  const table = h("table", { id: "servo-table" },
    h("caption", { class: "muted" }, "Servo states, refreshed every second"),
    h("thead", {}, h("tr", {}, ...["Axis", "ID", "Present °", "Goal °", "Soft limits °", "Moving", "Torque",
      "Temp °C", "Voltage V", "Hardware error", ""].map((t) => h("th", { scope: "col" }, t)))),
    tbody);
  const step = h("select", { id: "jog-step" }, ...[0.5, 1, 5, 10, 30].map((v) =>
    h("option", { value: v, selected: v === 5 }, `${v}°`)));
  const jogBox = h("div", { class: "row", id: "jog" });
  const homeBtn = h("button", { type: "button", id: "home", onclick: askHome }, "Home all axes…");
  step.addEventListener("change", () => renderJog());
  const errEl = h("p", { class: "error", role: "alert", id: "rig-error" });

  // The emergency stop's state stays on screen until torque is on again (not a passing toast).
  const estopText = h("p", { id: "estop-text" });
  const torqueBtn = h("button", { type: "button", class: "primary", id: "torque-on", onclick: torqueOn },
    "Torque on (clear E-STOP)");
  const estopBox = h("div", { class: "estop-state", id: "estop-state", role: "status", hidden: true },
    estopText, torqueBtn);

  const homePose = h("p", { id: "home-pose" });
  const homeDialog = h("dialog", { id: "home-confirm", "aria-labelledby": "home-confirm-title" },
    h("h2", { id: "home-confirm-title" }, "Move every axis home?"),
    homePose,
    h("div", { class: "row" },
      h("button", { type: "button", class: "primary", id: "home-confirm-ok", onclick: () => { homeDialog.close(); home(); } }, "Move all axes"),
      h("button", { type: "button", id: "home-confirm-cancel", onclick: () => homeDialog.close() }, "Cancel")));

  main.append(
    h("h1", {}, "Rig"),
    estopBox,
    h("div", { class: "card" }, status, h("div", { class: "table-wrap" }, table)),
    h("div", { class: "card" },
      h("h2", {}, "Jog and home"),
      h("p", { class: "muted" }, "Each press moves one axis by the step from its commanded angle; moves past a soft limit are refused by the rig before anything is sent."),
      h("div", { class: "row" }, h("label", { for: "jog-step" }, "Step"), step, homeBtn),
      jogBox, errEl),
    homeDialog);

  let servos = [];
  let rigInfo = null; // GET /v1/rig: state, estop, config (home pose)

  // The jog controls are built once and updated in place, so keyboard focus survives the refresh.
  const jogParts = {};
  jogBox.append(...AXES.map((axis) => {
    const legend = h("legend", {}, AXIS_LABEL[axis]);
    const minus = h("button", { type: "button", "aria-label": `jog ${axis} minus`, "data-axis": axis, onclick: () => jog(axis, -1) }, "−");
    const out = h("output", { "aria-label": `${axis} position` }, " – ");
    const plus = h("button", { type: "button", "aria-label": `jog ${axis} plus`, "data-axis": axis, onclick: () => jog(axis, +1) }, "+");
    jogParts[axis] = { legend, minus, out, plus };
    return h("fieldset", { class: "card" }, legend, minus, out, plus);
  }));

  const estopped = () => Boolean(rigInfo && (rigInfo.state === "estopped" || rigInfo.estop));

  function renderJog() {
    const st = Number(step.value);
    const stopped = estopped();
    for (const axis of AXES) {
      const s = servos.find((x) => x.axis === axis) || {};
      const p = jogParts[axis];
      const from = s.goal ?? s.present; // jogs start from the commanded angle
      const known = from !== undefined && s.min !== undefined;
      p.legend.textContent = `${AXIS_LABEL[axis]}${known ? ` [${fmtNum(s.min, 0)}…${fmtNum(s.max, 0)}]` : ""}`;
      p.out.textContent = ` ${fmtNum(s.present, 1)}° `;
      // a step past a soft limit is not offered (the rig would refuse it anyway), nor any while estopped
      p.minus.disabled = stopped || (known && from - st < s.min - 1e-6);
      p.plus.disabled = stopped || (known && from + st > s.max + 1e-6);
    }
    homeBtn.disabled = stopped;
  }

  function renderEstop() {
    const off = servos.filter((s) => s.torque === false).map((s) => AXIS_SYMBOL[s.axis] || s.axis);
    if (estopped()) {
      estopText.textContent = ESTOP_TEXT;
      torqueBtn.textContent = "Torque on (clear E-STOP)";
    } else if (off.length) {
      estopText.textContent = `Torque is off on ${off.join(", ")}: those axes cannot move until torque is on.`;
      torqueBtn.textContent = "Torque on";
    }
    estopBox.hidden = !(estopped() || off.length);
    estopBox.classList.toggle("active", estopped());
  }

  function renderTable() {
    tbody.replaceChildren(...servos.map((s) => h("tr", { "data-axis": s.axis },
      h("th", { scope: "row" }, AXIS_LABEL[s.axis] || s.axis),
      h("td", {}, s.id ?? "–"),
      h("td", {}, fmtNum(s.present, 2)),
      h("td", {}, fmtNum(s.goal, 2)),
      h("td", {}, s.min !== undefined ? `${fmtNum(s.min, 0)} … ${fmtNum(s.max, 0)}` : "–"),
      h("td", {}, s.moving ? "moving" : "still"),
      h("td", { class: s.torque ? "" : "warn" }, s.torque ? "on" : "off"),
      h("td", {}, fmtNum(s.temperature, 0)),
      h("td", {}, fmtNum(s.voltage, 1)),
      h("td", { class: s.error ? "error" : "" }, s.error ? `${s.error}: ${s.errorNames.join(", ")}` : "none"),
      h("td", {}, s.error ? h("button", { type: "button", onclick: () => reboot(s.axis) }, "Reboot") : ""))));
  }

  async function refresh() {
    const [servoAnswer, info] = await Promise.all([call("rig", RIG.servos).catch((e) => e), readRig()]);
    rigInfo = info;
    if (servoAnswer instanceof Error) {
      status.textContent = `Rig service unavailable: ${servoAnswer.message}`;
      status.className = "down-state";
    } else {
      servos = normaliseServos(servoAnswer);
      status.textContent = `${servos.length} servos`;
      status.className = "muted";
      renderTable();
    }
    renderJog();
    renderEstop();
  }

  async function act(fn, okMsg) {
    errEl.textContent = "";
    try { await fn(); if (okMsg) toast(okMsg); } catch (e) { showError(e, errEl); } finally { refresh(); }
  }
  function jog(axis, sign) {
    const delta = sign * Number(step.value);
    return act(() => call("rig", RIG.jog, { body: { pose: { [axis]: delta }, relative: true }, action: true }), `${axis} ${delta > 0 ? "+" : ""}${delta}°`);
  }
  function askHome() {
    const pose = rigInfo?.config?.home;
    homePose.textContent = pose
      ? `Every axis moves at once to ${AXES.filter((a) => a in pose).map((a) => `${AXIS_SYMBOL[a]} ${fmtNum(pose[a], 1)}°`).join(", ")}. Make sure nothing is in the way.`
      : "Every axis moves at once to the configured home pose. Make sure nothing is in the way.";
    homeDialog.showModal();
  }
  function home() { return act(() => call("rig", RIG.home, { body: {}, action: true }), "Homing"); }
  function torqueOn() { return act(() => call("rig", RIG.torque, { body: { on: true }, action: true }), "Torque on"); }
  function reboot(axis) { return act(() => call("rig", RIG.reboot, { body: { axes: [axis] }, action: true }), `Rebooted ${axis}`); }

  renderJog();
  refresh();
  const timer = setInterval(refresh, 1000);
  return () => clearInterval(timer);
}
