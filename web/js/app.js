// Dashboard shell: hash routing between pages, service health in the header, the e-stop.
import { call, setTokenRequired, showError, toast } from "./api.js";
import { GATEWAY, RIG } from "./endpoints.js";
import * as rig from "./pages/rig.js";
import * as capture from "./pages/capture.js";
import * as jobs from "./pages/jobs.js";
import * as objects from "./pages/objects.js";
import * as render from "./pages/render.js";

const PAGES = { rig, capture, jobs, objects, render };
const SERVICE_LABELS = { rig: "Rig", jobs: "Jobs", render: "Render", dome: "Dome" };

// Shared by every page: gateway config and the latest health of each backend.
export const ctx = {
  config: { mode: "sim", scene: null, token_required: true, backends: {}, truth_available: false },
  health: {},
  onHealth: new Set(),
};

let unmount = null;

function route() {
  const [, name = "rig", ...rest] = (location.hash || "#/rig").split("/");
  const page = PAGES[name] ? name : "rig";
  document.querySelectorAll("nav a").forEach((a) => {
    if (a.dataset.page === page) a.setAttribute("aria-current", "page"); else a.removeAttribute("aria-current");
  });
  if (unmount) { try { unmount(); } catch (e) { console.error(e); } }
  const main = document.getElementById("page");
  main.replaceChildren();
  document.title = `lightdome – ${page}`;
  unmount = PAGES[page].mount(main, ctx, rest.map(decodeURIComponent)) || null;
  main.focus({ preventScroll: true });
}

async function pollHealth() {
  const list = document.getElementById("services");
  const banner = document.getElementById("banner");
  try {
    const r = await fetch(GATEWAY.health, { cache: "no-store" });
    const body = await r.json();
    ctx.health = body.backends || {};
    list.replaceChildren(...Object.entries(ctx.health).map(([name, b]) => {
      const li = document.createElement("li");
      li.className = b.ok ? "up" : "down";
      li.dataset.service = name;
      li.textContent = `${SERVICE_LABELS[name] || name}: ${b.ok ? "up" : "down"}`;
      li.title = b.ok ? `${b.url} (${b.latency_ms} ms)` : (b.detail || "down");
      return li;
    }));
    const down = Object.entries(ctx.health).filter(([, b]) => !b.ok).map(([n]) => SERVICE_LABELS[n] || n);
    if (down.length) {
      banner.textContent = `Service down: ${down.join(", ")}. Pages that need it show what is missing; ` +
        "they recover by themselves when it is back.";
      banner.hidden = false;
    } else banner.hidden = true;
  } catch {
    ctx.health = {};
    list.replaceChildren();
    banner.textContent = "The lightdome gateway is not reachable. Retrying…";
    banner.hidden = false;
  }
  ctx.onHealth.forEach((fn) => fn(ctx.health));
}

async function estop() {
  const btn = document.getElementById("estop");
  btn.disabled = true;
  try {
    await call("rig", RIG.estop, { method: "POST", body: {}, action: true });
    toast("Emergency stop: torque is off on every servo.");
  } catch (e) {
    showError(e);
  } finally {
    btn.disabled = false;
  }
}

async function start() {
  try {
    ctx.config = await call("", GATEWAY.config);
    setTokenRequired(ctx.config.token_required);
  } catch (e) { showError(e); }
  const badge = document.getElementById("mode-badge");
  badge.textContent = ctx.config.mode === "sim" ? "simulated dome" : "hardware";
  document.getElementById("estop").addEventListener("click", estop);
  document.addEventListener("keydown", (ev) => {
    if (ev.altKey && (ev.key === "s" || ev.key === "S")) { ev.preventDefault(); estop(); }
  });
  await pollHealth();
  setInterval(pollHealth, 3000);
  route();
  // only now: a hash change while the shell was still starting is in location.hash, which route() just
  // read; listening earlier mounted the page twice (the first copy got the user's input, the second showed)
  window.addEventListener("hashchange", route);
}

start();
