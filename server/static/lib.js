// Shared by the dashboard modules: constants, the page state, DOM and number helpers,
// and the one function that calls the REST API.

export const BASE = document.body.dataset.apiBase || "";
export const TOKEN_KEY = "bbw.apiToken";
export const FAST_MS = 1500; // while anything is queued or running
export const SLOW_MS = 10000; // otherwise, to pick up work submitted elsewhere
// What the service's Python defines, rendered into the page (server/dashboard.py,
// page_facts): the statuses, the KPI columns, the parameter kinds, the session files.
export const FACTS = JSON.parse(document.getElementById("bbw-facts").textContent);
export const ACTIVE = new Set(FACTS.active); // queued or running
export const WITH_FILES = new Set(FACTS.with_files); // done
export const RESUBMITTABLE = new Set(FACTS.resubmittable); // interrupted or failed
export const SESSION_KPIS = FACTS.kpi_columns; // [key, header, unit]
export const EVENT_KPIS = FACTS.event_kpi_columns;
export const PARAMETER_KINDS = new Set(FACTS.parameter_kinds); // float, int, bool, choice
export const SESSION_FILES = FACTS.session_files; // {name, link, label}

export const $ = (id) => document.getElementById(id);
export const state = {
  sessions: [],
  laps: [],
  batches: [],
  params: [], // rows of GET /parameters
  rendered: {}, // last JSON rendered per table, to re-render only on change
  timer: null,
  viewerRunning: false, // from GET /health
  compareTouched: false, // the user picked A or B: stop defaulting to the two newest
  shownBatch: null, // the batch whose results are shown
};

// ------------------------------------------------------------------ small helpers

export function el(tag, attrs, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs || {})) {
    if (value === undefined || value === null || value === false) continue;
    if (key === "class") node.className = value;
    else if (key === "text") node.textContent = value;
    else if (key === "dataset") Object.assign(node.dataset, value);
    else if (key.startsWith("on")) node.addEventListener(key.slice(2), value);
    else node.setAttribute(key, value === true ? "" : String(value));
  }
  for (const child of children.flat(Infinity)) {
    if (child === undefined || child === null || child === false) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

export function fmt(value) {
  // numbers from the API are finite or null: NaN (a dead zone never crossed) comes as null
  if (value === undefined || value === null || value === "") return "—";
  if (typeof value !== "number") return String(value); // faults, choices, booleans
  if (value === 0) return "0";
  if (Math.abs(value) >= 1e5 || Math.abs(value) < 1e-3) return value.toExponential(3);
  return String(parseFloat(value.toPrecision(4)));
}

export function deltaClass(d) {
  // a difference where higher is worse: coloured worse / better (never for null or 0)
  return d === null || d === undefined || d === 0 ? "delta" : d > 0 ? "delta worse" : "delta better";
}

export function fmtDelta(value) {
  if (value === null || !Number.isFinite(value)) return "—";
  const text = fmt(Math.abs(value));
  return value > 0 ? `+${text}` : value < 0 ? `−${text}` : "0";
}

export function fmtTime(value) {
  if (!value) return "—";
  const date = typeof value === "number" ? new Date(value * 1000) : new Date(value);
  if (Number.isNaN(date.getTime())) return String(value);
  const today = new Date().toDateString() === date.toDateString();
  const time = date.toLocaleTimeString([], { hour: "2-digit", minute: "2-digit", second: "2-digit" });
  return today ? time : `${date.toLocaleDateString([], { month: "short", day: "numeric" })}, ${time}`;
}

export function shortId(id) {
  const text = String(id ?? "");
  return text.length > 10 ? text.slice(0, 8) + "…" : text;
}

export function lapLabel(lapId) {
  // the name an uploaded lap was given, once GET /laps has listed it
  const lap = state.laps.find((l) => l.id === lapId);
  return lap ? lap.filename : shortId(lapId);
}

export function statusBadge(status) {
  const text = String(status);
  return el("span", { class: `status ${text.replace(/[^a-z_-]/gi, "")}`, text });
}

export function setMsg(node, text, ok) {
  node.textContent = text || "";
  node.classList.toggle("ok", Boolean(text) && ok === true);
  node.classList.toggle("bad", Boolean(text) && ok === false);
}

export function showGlobalError(text) {
  const box = $("global-error");
  box.textContent = text || "";
  box.hidden = !text;
}

// ------------------------------------------------------------------ the API

export class ApiError extends Error {
  constructor(status, message) {
    super(message);
    this.status = status;
  }
}

export function detailText(data, status, statusText) {
  // the API's error bodies: {detail: "..."} (ErrorPublic), or for a 422
  // {detail: [{loc, msg, type, input}], message: "..."} (ValidationErrorPublic)
  let text;
  if (data && typeof data === "object") text = data.message ?? String(data.detail);
  else text = data || statusText || "request failed"; // not from the API (a proxy, say)
  if (status === 401) {
    text += " — this server needs an API token: enter it under “API token” at the top.";
  }
  return `${status}: ${text}`;
}

export async function api(method, path, body) {
  const headers = { Accept: "application/json" };
  const token = sessionStorage.getItem(TOKEN_KEY);
  if (token) headers.Authorization = `Bearer ${token}`;
  let payload;
  if (body instanceof FormData) payload = body;
  else if (body !== undefined) {
    headers["Content-Type"] = "application/json";
    payload = JSON.stringify(body);
  }
  let response;
  try {
    response = await fetch(BASE + path, { method, headers, body: payload, cache: "no-store" });
  } catch (err) {
    throw new ApiError(0, `cannot reach the service (${err.message})`);
  }
  const text = await response.text();
  let data = null;
  if (text) {
    try {
      data = JSON.parse(text);
    } catch {
      data = text;
    }
  }
  if (!response.ok) throw new ApiError(response.status, detailText(data, response.status, response.statusText));
  return data;
}

export function num(value) {
  if (value === null || value === undefined || value === "") return null;
  const n = Number(value);
  return Number.isFinite(n) ? n : null;
}
