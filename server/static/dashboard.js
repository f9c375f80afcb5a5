// bbw dashboard: plain JavaScript (ES modules, no framework, no build step) against the
// REST API of docs/design.md §4.7 on the same origin. Every value from the server is put in the
// page as text (textContent / attributes), never as HTML.

import { BASE, TOKEN_KEY, FAST_MS, SLOW_MS, ACTIVE, WITH_FILES, RESUBMITTABLE, SESSION_KPIS, SESSION_FILES, $, state, el, fmt, fmtTime, shortId, lapLabel, statusBadge, setMsg, showGlobalError, api, num } from "./lib.js";
import { loadScenarios, allowedText, loadParameters, paramsFromPage, typedValue, setupSessionForm } from "./params.js";
import { setupCompare } from "./compare.js";
import { renderBatches, showBatch, loadBatches, setupBatchForm } from "./batches.js";

// ------------------------------------------------------------------ health and token

export async function loadHealth() {
  const node = $("health");
  try {
    // GET /health: status, version, engine {workers, ...}, viewer {enabled, running, last_error, ...}
    const health = await api("GET", "/health");
    const parts = [`service ${health.status}`];
    const viewer = health.viewer;
    state.viewerRunning = viewer.running === true;
    if (!viewer.enabled) parts.push("viewer off");
    else parts.push(`viewer ${viewer.running ? "running" : "not running"}`);
    if (viewer.enabled && !viewer.running && viewer.last_error) parts.push(`viewer error: ${viewer.last_error}`);
    parts.push(`${health.engine.workers} workers`, `v${health.version}`);
    node.textContent = parts.join(" · ");
    node.className = "health ok";
  } catch (err) {
    node.textContent = `service unreachable: ${err.message}`;
    node.className = "health bad";
  }
}

export function setupToken() {
  const input = $("token-input");
  input.value = sessionStorage.getItem(TOKEN_KEY) || "";
  $("token-form").addEventListener("submit", (ev) => {
    ev.preventDefault();
    const value = input.value.trim();
    if (value) sessionStorage.setItem(TOKEN_KEY, value);
    else sessionStorage.removeItem(TOKEN_KEY);
    setMsg($("token-msg"), value ? "saved for this tab" : "cleared", true);
  });
  $("token-clear").addEventListener("click", () => {
    input.value = "";
    sessionStorage.removeItem(TOKEN_KEY);
    setMsg($("token-msg"), "cleared", true);
  });
}

// ------------------------------------------------------------------ sessions

export function sessionSource(s) {
  return s.lap_id ? `lap ${lapLabel(s.lap_id)}` : s.scenario;
}

export function sortNewestFirst(list) {
  // created_at is an ISO 8601 date-time in every list the API sends
  return [...list].sort((a, b) => Date.parse(b.created_at) - Date.parse(a.created_at));
}

export function sessionFiles(s) {
  if (!WITH_FILES.has(s.status)) return el("span", { class: "muted", text: ACTIVE.has(s.status) ? "when done" : "—" });
  return el(
    "span",
    { class: "files downloads" },
    SESSION_FILES.map((file) =>
      el("a", { href: BASE + s.links[file.link], download: "", title: `download ${file.name}`, "aria-label": `${file.name} of session ${s.id}`, text: file.label }),
    ),
  );
}

export function httpUrl(url) {
  return typeof url === "string" && /^https?:\/\//i.test(url) ? url : null;
}

export function viewerCell(s) {
  const live = httpUrl(s.viewer_url);
  const recording = httpUrl(s.recording_viewer_url);
  if (!live && !recording) {
    const why = ACTIVE.has(s.status) && state.viewerRunning ? "when it streams" : "—";
    return el("span", { class: "muted", title: "no Rerun web viewer for this session (is the viewer running?)", text: why });
  }
  const id = s.id;
  return el(
    "span",
    { class: "files" },
    live
      ? el("a", { class: "viewer-link", href: live, target: "_blank", rel: "noopener", title: "the web viewer on the server's live stream", "aria-label": `open session ${id} in the Rerun web viewer`, text: "Rerun ↗" })
      : null,
    recording
      ? el("a", { class: "recording-link", href: recording, target: "_blank", rel: "noopener", title: "the web viewer on this session's recording.rrd", "aria-label": `open the recording of session ${id} in the Rerun web viewer`, text: "recording ↗" })
      : null,
  );
}

export async function resubmit(kind, id, button) {
  button.disabled = true;
  try {
    await api("POST", `/${kind}/${encodeURIComponent(id)}/resubmit`);
    showGlobalError("");
  } catch (err) {
    showGlobalError(`Resubmit ${id}: ${err.message}`);
  }
  await refresh();
}

export async function stopSession(id, button) {
  button.disabled = true;
  try {
    await api("POST", `/sessions/${encodeURIComponent(id)}/stop`);
    showGlobalError("");
  } catch (err) {
    showGlobalError(`Stop ${id}: ${err.message}`);
  }
  await refresh();
}

export function renderSessions() {
  const body = $("sessions-body");
  const list = sortNewestFirst(state.sessions);
  $("sessions-count").textContent = `(${list.length})`;
  if (!list.length) {
    body.replaceChildren(el("tr", { class: "empty" }, el("td", { colspan: 6 + SESSION_KPIS.length, text: "No session yet: start one above." })));
  } else {
    body.replaceChildren(
      ...list.map((s) => {
        const id = s.id;
        const kpis = s.kpis || {};
        const status = el("td", {}, statusBadge(s.status), s.live ? el("span", { class: "muted", text: s.stopped ? " live, stopped" : " live" }) : null);
        if (ACTIVE.has(s.status) && num(s.progress_t_s) !== null) {
          status.append(el("div", { class: "muted", text: `t = ${fmt(s.progress_t_s)} s` }));
        }
        if (s.error) status.append(el("span", { class: "err-text", text: s.error }));
        const actions = el("td", {});
        if (ACTIVE.has(s.status) && s.live) {
          actions.append(el("button", { type: "button", class: "small", "aria-label": `stop session ${id}`, text: "Stop", onclick: (ev) => stopSession(id, ev.currentTarget) }));
        }
        if (RESUBMITTABLE.has(s.status)) {
          actions.append(el("button", { type: "button", class: "small", "aria-label": `resubmit session ${id}`, text: "Resubmit", onclick: (ev) => resubmit("sessions", id, ev.currentTarget) }));
        }
        return el(
          "tr",
          { dataset: { sessionId: id, status: s.status } },
          el("td", {}, el("span", { class: "id", title: id, text: shortId(id) }), el("div", { class: "muted", text: fmtTime(s.created_at) })),
          el("td", { text: sessionSource(s) }),
          status,
          SESSION_KPIS.map(([key]) => el("td", { class: "num", dataset: { kpi: key }, text: fmt(kpis[key]) })),
          el("td", {}, sessionFiles(s)),
          el("td", {}, viewerCell(s)),
          actions,
        );
      }),
    );
  }
  renderCompareOptions(list);
  renderLiveSessionOptions(list);
}

export function fillSelect(select, options, placeholder) {
  const previous = select.value;
  select.replaceChildren(
    ...(options.length ? options : [{ value: "", text: placeholder }]).map((o) => el("option", { value: o.value, text: o.text })),
  );
  if ([...select.options].some((o) => o.value === previous)) select.value = previous;
}

export function renderCompareOptions(list) {
  const done = list.filter((s) => WITH_FILES.has(s.status));
  const options = done.map((s) => ({ value: s.id, text: `${shortId(s.id)} · ${sessionSource(s)}` }));
  const a = $("compare-a");
  const b = $("compare-b");
  fillSelect(a, options, "(no finished session)");
  fillSelect(b, options, "(no finished session)");
  if (!state.compareTouched && options.length > 1) {
    // default: the two newest sessions, older as the baseline
    a.value = options[1].value;
    b.value = options[0].value;
  }
}

export function renderLiveSessionOptions(list) {
  const running = list.filter((s) => s.live && ACTIVE.has(s.status));
  fillSelect(
    $("live-session"),
    running.map((s) => ({ value: s.id, text: `${shortId(s.id)} · ${sessionSource(s)}` })),
    "(no live session running)",
  );
}

export function renderLiveParamOptions() {
  fillSelect(
    $("live-param"),
    state.params.map((row) => ({ value: row.name, text: row.unit ? `${row.name} [${row.unit}]` : row.name })),
    "(no parameters)",
  );
  updateLiveUnit();
}

export function updateLiveUnit() {
  const row = state.params.find((r) => r.name === $("live-param").value);
  $("live-unit").textContent = row ? `${row.unit ? `[${row.unit}] ` : ""}${allowedText(row)}` : "";
}

export function setupLiveForm() {
  $("live-param").addEventListener("change", updateLiveUnit);
  $("live-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const msg = $("live-msg");
    const id = $("live-session").value;
    const row = state.params.find((r) => r.name === $("live-param").value);
    if (!id || !row) {
      setMsg(msg, "Choose a running live session and a parameter.", false);
      return;
    }
    const value = typedValue(row.type, $("live-value").value.trim());
    try {
      // the change records: [{t_s, name, old, new}]
      const changes = await api("PATCH", `/sessions/${encodeURIComponent(id)}/parameters`, { set: { [row.name]: value } });
      const applied = changes.map((c) => `${c.name}: ${fmt(c.old)} → ${fmt(c.new)} from t = ${fmt(c.t_s)} s`).join("; ");
      setMsg(msg, applied ? `Applied ${applied}.` : `${row.name} = ${value} sent; applied at the next pressure-loop tick.`, true);
    } catch (err) {
      setMsg(msg, err.message, false);
    }
  });
}

// ------------------------------------------------------------------ laps

export function lapMeta(l) {
  // metadata: the bbw.lap record of the file (track, lap, rider, date), possibly empty
  const parts = [l.metadata.track, l.metadata.rider, l.metadata.lap].filter((x) => x !== undefined && x !== "");
  return parts.length ? parts.join(" / ") : "—";
}

export function renderLaps() {
  const body = $("laps-body");
  $("laps-count").textContent = `(${state.laps.length})`;
  const checked = new Set([...body.querySelectorAll("input[name=batch-lap]:checked")].map((i) => i.value));
  if (!state.laps.length) {
    body.replaceChildren(el("tr", { class: "empty" }, el("td", { colspan: 8, text: "No lap uploaded yet." })));
  } else {
    body.replaceChildren(
      ...sortNewestFirst(state.laps).map((l) => {
        const id = l.id;
        const box = el("input", { type: "checkbox", name: "batch-lap", value: id, id: `lap-${id}`, "aria-label": `select lap ${l.filename} for a batch` });
        box.checked = checked.has(String(id));
        return el(
          "tr",
          { dataset: { lapId: id } },
          el("td", {}, box),
          el("td", {}, el("label", { for: `lap-${id}`, class: "id", title: id, text: shortId(id) })),
          el("td", { text: l.filename }),
          el("td", { text: lapMeta(l) }),
          el("td", { class: "num", text: fmt(l.duration_s) }),
          el("td", { class: "num", text: fmt(l.samples) }),
          el("td", {}, el("span", { class: "muted", text: l.has_measured ? "stored, with measured telemetry" : "stored" })),
          el("td", { text: fmtTime(l.created_at) }),
        );
      }),
    );
  }
  fillSelect(
    $("lap-select"),
    sortNewestFirst(state.laps).map((l) => ({ value: l.id, text: `${l.filename} · ${fmt(l.duration_s)} s` })),
    "(no lap uploaded yet)",
  );
}

export function setupLapUpload() {
  $("lap-upload").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const msg = $("lap-upload-msg");
    const file = $("lap-file").files[0];
    if (!file) {
      setMsg(msg, "Choose an MCAP or CSV file first.", false);
      return;
    }
    const data = new FormData();
    data.append("file", file, file.name);
    const button = $("lap-upload-btn");
    button.disabled = true;
    setMsg(msg, `uploading ${file.name}…`);
    try {
      const lap = await api("POST", "/laps", data);
      setMsg(msg, `Lap ${lap.id} stored (${file.name}).`, true);
      $("lap-file").value = "";
      await refresh();
      $("lap-select").value = lap.id;
    } catch (err) {
      setMsg(msg, `Rejected: ${err.message}`, false);
    } finally {
      button.disabled = false;
    }
  });
}

// ------------------------------------------------------------------ refresh loop

export function changed(name, data) {
  const text = JSON.stringify(data);
  if (state.rendered[name] === text) return false;
  state.rendered[name] = text;
  return true;
}

export async function refresh() {
  clearTimeout(state.timer);
  const errors = [];
  const [sessions, laps] = await Promise.allSettled([api("GET", "/sessions"), api("GET", "/laps")]);
  if (laps.status === "fulfilled") state.laps = laps.value;
  else errors.push(`laps: ${laps.reason.message}`);
  if (sessions.status === "fulfilled") state.sessions = sessions.value;
  else errors.push(`sessions: ${sessions.reason.message}`);
  try {
    await loadBatches();
  } catch (err) {
    errors.push(`batches: ${err.message}`);
  }
  if (changed("laps", state.laps)) renderLaps();
  if (changed("sessions", [state.sessions, state.laps.length])) renderSessions();
  if (changed("batches", state.batches)) {
    renderBatches();
    if (state.shownBatch && state.batches.some((b) => b.id === state.shownBatch)) showBatch(state.shownBatch);
  }
  showGlobalError(errors.length ? `Could not refresh — ${errors.join("; ")}` : "");
  const busy = state.sessions.some((s) => ACTIVE.has(s.status)) || state.batches.some((b) => ACTIVE.has(b.status));
  document.body.dataset.busy = busy ? "true" : "false";
  $("last-refresh").textContent = `Last refresh ${new Date().toLocaleTimeString()}${busy ? " (work running)" : ""}.`;
  state.timer = setTimeout(refresh, busy ? FAST_MS : SLOW_MS);
}

// ------------------------------------------------------------------ start

export function start() {
  setupToken();
  paramsFromPage();
  renderLiveParamOptions();
  setupSessionForm();
  setupLiveForm();
  setupCompare();
  setupLapUpload();
  setupBatchForm();
  loadHealth();
  loadScenarios();
  loadParameters();
  refresh();
  setInterval(loadHealth, 15000);
}

start();
