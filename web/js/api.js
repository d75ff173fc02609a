// Talking to the gateway: JSON calls, the token prompt, live streams that reconnect by themselves.
//
// Every backend is reached through this origin: /api/rig/..., /api/jobs/..., /api/render/...
// Reading needs no token. Actions (anything that moves hardware, changes data or costs CPU: renders, truths,
// estimates of inline plans; every non-GET request) send the bearer token kept in sessionStorage; when there
// is none, or the service answers 401, the token dialog asks once.

import { GATEWAY, api } from "./endpoints.js";

const TOKEN_KEY = "lightdome.token";

export class ApiError extends Error {
  constructor(status, message, service) {
    super(message);
    this.status = status;
    this.service = service;
  }
}

// False when the gateway says no token is configured: then actions never prompt (a 401 still would).
let tokenRequired = true;
export function setTokenRequired(v) { tokenRequired = Boolean(v); }

export function getToken() { return sessionStorage.getItem(TOKEN_KEY); }
export function setToken(t) { if (t) sessionStorage.setItem(TOKEN_KEY, t); else sessionStorage.removeItem(TOKEN_KEY); }

// Pydantic names the branch of a union it tried inside `loc` ("str", "function-after[…]", "AxisRange"):
// not a field anyone typed. Such segments are left out, and a branch that only says "Input should be a
// valid string" is left out when another branch of the same union says what is actually wrong.
const BRANCH = /^(str|int|float|bool|none|(list|dict|set|tuple|literal|nullable|union|tagged-union|json-or-python|function-(after|before|wrap|plain))\[.*\]|[A-Z]\w*)$/;
const TYPE_MISMATCH = /^Input should be a valid \w+$/;
const isBranch = (x) => typeof x === "string" && BRANCH.test(x);

function readableErrors(errors) {
  const items = errors.map((d) => ({ loc: Array.isArray(d.loc) ? d.loc.filter((x) => x !== "body") : [], msg: String(d.msg ?? "") }));
  const sameUnionOtherBranch = (a, b, k) => b.loc.length > k && b.loc[k] !== a.loc[k] && a.loc.slice(0, k).every((x, i) => b.loc[i] === x);
  const kept = items.filter((a) => {
    if (!TYPE_MISMATCH.test(a.msg)) return true;
    const k = a.loc.findLastIndex(isBranch);
    return k < 0 || !items.some((b) => b !== a && !TYPE_MISMATCH.test(b.msg) && sameUnionOtherBranch(a, b, k));
  });
  const lines = kept.map((d) => {
    const where = d.loc.filter((x) => !isBranch(x)).join(".");
    const msg = d.msg.replace(/^Value error, /, "");
    return where ? `${where}: ${msg}` : msg;
  });
  return [...new Set(lines)].join("; ");
}

/** Turn FastAPI's detail (string, or a list of pydantic errors) into one readable sentence. */
export function detailText(detail) {
  if (detail == null) return "";
  if (typeof detail === "string") return detail;
  if (Array.isArray(detail)) return readableErrors(detail.map((d) => (d && typeof d === "object" ? d : { msg: JSON.stringify(d) })));
  return JSON.stringify(detail);
}

async function errorFrom(resp, service) {
  let text = `${resp.status} ${resp.statusText}`;
  try {
    const body = await resp.json();
    if (body && body.detail !== undefined) text = detailText(body.detail);
  } catch { /* not JSON */ }
  return new ApiError(resp.status, text, service);
}

// ----- token dialog: one prompt at a time, shared by every action that needs it.
let pendingPrompt = null;
export function promptToken(why) {
  if (pendingPrompt) return pendingPrompt;
  const dlg = document.getElementById("token-dialog");
  const input = document.getElementById("token-input");
  const err = document.getElementById("token-error");
  const form = document.getElementById("token-form");
  const cancel = document.getElementById("token-cancel");
  err.textContent = why || "";
  input.value = "";
  pendingPrompt = new Promise((resolve) => {
    const done = (value) => {
      form.removeEventListener("submit", onSubmit);
      cancel.removeEventListener("click", onCancel);
      dlg.removeEventListener("cancel", onCancel);
      if (dlg.open) dlg.close();
      pendingPrompt = null;
      resolve(value);
    };
    const onSubmit = async (ev) => {
      ev.preventDefault();
      const t = input.value.trim();
      if (!t) return;
      // Check it before keeping it, so a typo is caught here and not by the next action.
      const r = await fetch(GATEWAY.authCheck, { headers: { Authorization: `Bearer ${t}` } });
      if (r.status === 401) { err.textContent = "That token is not right. Try again."; input.select(); return; }
      setToken(t);
      done(t);
    };
    const onCancel = (ev) => { ev.preventDefault(); done(null); };
    form.addEventListener("submit", onSubmit);
    cancel.addEventListener("click", onCancel);
    dlg.addEventListener("cancel", onCancel);
    dlg.showModal();
    input.focus();
  });
  return pendingPrompt;
}

/**
 * Call a backend through the gateway. `service` is "rig" | "jobs" | "render" | "" (the gateway itself).
 * opts: {method, body (JSON-encoded), action (true: needs the token), raw (return the Response), signal}.
 */
export async function call(service, path, opts = {}) {
  const url = service ? api(service, path) : path;
  const method = opts.method || (opts.body !== undefined ? "POST" : "GET");
  const attempt = async () => {
    const headers = { Accept: "application/json" };
    if (opts.body !== undefined) headers["Content-Type"] = "application/json";
    const tok = getToken();
    // every non-GET request needs the token at the services (the gateway's Guard checks it first)
    if (tok && (opts.action || method !== "GET")) headers.Authorization = `Bearer ${tok}`;
    return fetch(url, {
      method, headers, signal: opts.signal,
      body: opts.body !== undefined ? JSON.stringify(opts.body) : undefined,
    });
  };
  if (opts.action && !getToken() && tokenRequired) {
    const t = await promptToken("");
    if (!t) throw new ApiError(401, "cancelled: this action needs the token", service);
  }
  let resp = await attempt();
  if (resp.status === 401 && opts.action) {
    setToken(null);
    const t = await promptToken("The service refused the token. Enter it again.");
    if (!t) throw new ApiError(401, "cancelled: this action needs the token", service);
    resp = await attempt();
  }
  if (!resp.ok) throw await errorFrom(resp, service);
  if (opts.raw) return resp;
  if (resp.status === 204) return null;
  const type = resp.headers.get("content-type") || "";
  return type.includes("json") ? resp.json() : resp.text();
}

/**
 * A live stream (SSE) that reconnects by itself. `handlers` maps event names to callbacks
 * (`message` for unnamed events); `onState(state)` hears "open" | "reconnecting" | "closed".
 * Returns {close()}. EventSource retries on its own; when the browser gives up (the gateway answered
 * an error), we start a fresh one with a growing delay.
 */
export function stream(url, handlers, onState = () => {}) {
  let es = null;
  let closed = false;
  let delay = 500;
  let timer = null;
  const open = () => {
    if (closed) return;
    es = new EventSource(url);
    es.onopen = () => { delay = 500; onState("open"); };
    es.onerror = () => {
      if (closed) return;
      onState("reconnecting");
      if (es.readyState === EventSource.CLOSED) {
        es.close();
        timer = setTimeout(open, delay);
        delay = Math.min(delay * 2, 8000);
      }
    };
    for (const [name, fn] of Object.entries(handlers)) {
      es.addEventListener(name, (ev) => {
        let data = ev.data;
        try { data = JSON.parse(ev.data); } catch { /* plain text */ }
        fn(data, ev);
      });
    }
  };
  open();
  return {
    close() { closed = true; clearTimeout(timer); if (es) es.close(); onState("closed"); },
  };
}

export function toast(message, kind = "") {
  const box = document.getElementById("toasts");
  const el = document.createElement("div");
  el.className = `toast ${kind}`;
  el.textContent = message;
  box.append(el);
  setTimeout(() => el.remove(), kind === "error" ? 8000 : 4000);
}

/** Small DOM helper: h("div", {class: "x", onclick}, child, "text", ...). */
export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k.startsWith("on") && typeof v === "function") el.addEventListener(k.slice(2), v);
    else if (k === "class") el.className = v;
    else if (k === "text") el.textContent = v;
    else if (v === true) el.setAttribute(k, "");
    else el.setAttribute(k, v);
  }
  for (const c of children.flat()) {
    if (c === null || c === undefined || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}

export function fmtSeconds(s) {
  if (s === null || s === undefined || !isFinite(s)) return "–";
  s = Math.max(0, Math.round(s));
  const m = Math.floor(s / 60), sec = s % 60;
  if (m >= 60) return `${Math.floor(m / 60)} h ${m % 60} min`;
  return m ? `${m} min ${sec} s` : `${sec} s`;
}

export function fmtNum(x, digits = 2) {
  return typeof x === "number" && isFinite(x) ? x.toFixed(digits) : "–";
}

/** Show an error where the user is looking: in `el` if given, and as a toast. */
export function showError(err, el) {
  const msg = err instanceof ApiError ? `${err.service ? err.service + ": " : ""}${err.message}` : String(err.message || err);
  if (el) { el.textContent = msg; el.classList.add("error"); }
  toast(msg, "error");
}
