// Scenarios, parameter rows (GET /parameters) and the session form.

import { PARAMETER_KINDS, $, state, el, setMsg, showGlobalError, api } from "./lib.js";
import { renderLiveParamOptions, refresh } from "./dashboard.js";

// ------------------------------------------------------------------ scenarios, parameters

export async function loadScenarios() {
  const select = $("scenario");
  try {
    const list = await api("GET", "/scenarios"); // [{name, description}]
    if (!list.length) return;
    const previous = select.value || "step";
    select.replaceChildren(...list.map((s) => el("option", { value: s.name, title: s.description, text: `${s.name} — ${s.description}` })));
    if ([...select.options].some((o) => o.value === previous)) select.value = previous;
  } catch (err) {
    showGlobalError(`Could not load the scenarios: ${err.message}`);
  }
}

// A row's kind is its "type" (float, int, bool or choice: FACTS.parameter_kinds), as
// GET /parameters sends it and the page was rendered with: JSON cannot tell 2 from 2.0.
export function checkKind(kind) {
  if (!PARAMETER_KINDS.has(kind)) throw new Error(`unknown parameter kind ${kind}`);
  return kind;
}

export function allowedText(row) {
  if (row.type === "choice") return row.choices.join(" | ");
  if (row.type === "bool") return "true | false";
  return `[${row.min}, ${row.max}]`;
}

export function paramInput(row, previous) {
  const kind = checkKind(row.type);
  let input;
  if (kind === "choice" || kind === "bool") {
    const options = kind === "bool" ? ["true", "false"] : row.choices.map(String);
    input = el(
      "select",
      { class: "param", "aria-label": row.name },
      el("option", { value: "", text: "(default)" }),
      options.map((c) => el("option", { value: c, text: c })),
    );
  } else {
    const unit = row.unit ? ` in ${row.unit}` : "";
    input = el("input", {
      class: "param",
      type: "number",
      min: row.min,
      max: row.max,
      step: kind === "int" ? "1" : "any",
      "aria-label": `${row.name}${unit}, from ${row.min} to ${row.max}`,
    });
  }
  input.dataset.name = row.name;
  input.dataset.kind = kind;
  if (previous) input.value = previous;
  return input;
}

export function renderParams() {
  const body = $("param-body");
  const previous = collectRawOverrides();
  body.replaceChildren(
    ...state.params.map((row) =>
      el(
        "tr",
        { dataset: { name: row.name } },
        el("th", { scope: "row" }, el("code", { text: row.name }), el("div", { class: "doc", text: row.doc })),
        el("td", { text: row.unit ?? "" }),
        el("td", { text: allowedText(row) }),
        el("td", { class: "num" }, String(row.value), row.builtin !== row.value ? el("div", { class: "doc", text: `built-in ${row.builtin}` }) : null),
        el("td", {}, paramInput(row, previous[row.name])),
      ),
    ),
  );
  applyParamFilter();
  updateOverrideCount();
  renderLiveParamOptions();
}

export async function loadParameters() {
  try {
    // {overrides, parameters: [{name, type, value, builtin, unit, min, max, choices, doc}]}
    const data = await api("GET", "/parameters");
    state.params = data.parameters;
    renderParams();
  } catch (err) {
    showGlobalError(`Could not load the parameter defaults: ${err.message}`);
  }
}

export function paramsFromPage() {
  // the rows server-rendered into the page, used until GET /parameters answers
  state.params = [...$("param-body").querySelectorAll("tr[data-name]")].map((tr) => {
    const input = tr.querySelector(".param");
    const type = checkKind(input.dataset.kind);
    const text = tr.children[3].textContent.trim();
    const value = type === "bool" ? text === "True" : type === "choice" ? text : Number(text);
    const row = { name: tr.dataset.name, type, value, builtin: value, unit: tr.children[1].textContent || null, doc: tr.querySelector(".doc").textContent };
    if (type === "choice") row.choices = [...input.options].map((o) => o.value).filter(Boolean);
    else if (type !== "bool") Object.assign(row, { min: Number(input.min), max: Number(input.max) });
    return row;
  });
}

export function collectRawOverrides() {
  const raw = {};
  for (const input of $("param-body").querySelectorAll(".param")) {
    if (input.value !== "") raw[input.dataset.name] = input.value;
  }
  return raw;
}

export function typedValue(kind, text) {
  if (kind === "bool") return text === "true";
  if (kind === "choice") return text;
  return Number(text);
}

export function collectOverrides() {
  const set = {};
  for (const input of $("param-body").querySelectorAll(".param")) {
    if (input.value === "") continue;
    set[input.dataset.name] = typedValue(input.dataset.kind, input.value);
  }
  return set;
}

export function updateOverrideCount() {
  const inputs = [...$("param-body").querySelectorAll(".param")];
  let count = 0;
  for (const input of inputs) {
    const isSet = input.value !== "";
    count += isSet ? 1 : 0;
    input.closest("tr").classList.toggle("set", isSet);
  }
  $("override-count").textContent = count ? `(${count} set)` : "(none set)";
}

export function applyParamFilter() {
  const needle = $("param-filter").value.trim().toLowerCase();
  for (const tr of $("param-body").querySelectorAll("tr[data-name]")) {
    tr.hidden = Boolean(needle) && !tr.textContent.toLowerCase().includes(needle);
  }
}

// ------------------------------------------------------------------ session form

export function setupSessionForm() {
  const form = $("session-form");
  $("scenario").addEventListener("change", () => ($("source-scenario").checked = true));
  $("lap-select").addEventListener("change", () => ($("source-lap").checked = true));
  $("param-filter").addEventListener("input", applyParamFilter);
  $("param-body").addEventListener("input", updateOverrideCount);
  $("param-body").addEventListener("change", updateOverrideCount);
  $("param-reset").addEventListener("click", () => {
    for (const input of $("param-body").querySelectorAll(".param")) input.value = "";
    updateOverrideCount();
  });
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const msg = $("session-form-msg");
    const body = {};
    if (form.elements.source.value === "lap") {
      if (!$("lap-select").value) {
        setMsg(msg, "Choose an uploaded lap first (upload one under Laps).", false);
        return;
      }
      body.lap_id = $("lap-select").value;
    } else {
      body.scenario = $("scenario").value;
    }
    const set = collectOverrides();
    if (Object.keys(set).length) body.set = set;
    if ($("live").checked) body.live = true;
    const button = $("start-session");
    button.disabled = true;
    setMsg(msg, "submitting…");
    try {
      const session = await api("POST", "/sessions", body);
      setMsg(msg, `Session ${session.id} accepted (${session.status}).`, true);
      msg.dataset.sessionId = session.id;
      await refresh();
    } catch (err) {
      setMsg(msg, err.message, false);
    } finally {
      button.disabled = false;
    }
  });
}
