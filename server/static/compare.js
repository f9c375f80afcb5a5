// Comparison of two sessions: whole-run KPIs and KPI deltas per braking event, and the
// Rerun web viewer on one recording of both overlaid (POST /sessions/compare). When the
// two followed different lever references the page says so and does not colour the
// deltas better or worse: they compare different requests, not controllers.

import { SESSION_KPIS, EVENT_KPIS, $, state, el, fmt, fmtDelta, deltaClass, shortId, setMsg, api, num } from "./lib.js";
import { sessionSource } from "./dashboard.js";

// ------------------------------------------------------------------ comparison

export function eventsOf(session) {
  // GET /sessions/{id}: events [{event, t_start_s, ..., mse_bar2, overshoot_pct, ...}]
  return new Map((session.events ?? []).map((e) => [e.event, e]));
}

const UNJUDGED = "the lever references differ: not better or worse, only different";

function judged(d, judge) {
  // class and title of a difference B − A (higher is worse) when it may be judged
  if (!judge) return ["delta", d === null ? "" : UNJUDGED];
  return [deltaClass(d), d === null ? "" : d > 0 ? "B is higher (worse)" : d < 0 ? "B is lower (better)" : ""];
}

export function deltaCell(a, b, judge = true) {
  const d = a === null || b === null ? null : b - a;
  const [cls, title] = judged(d, judge);
  return el("td", { class: `num ${cls}`, title, text: fmtDelta(d) });
}

export function compareCell(a, b, key, judge = true) {
  // "A → B" over the difference; the colour repeats what the sign says
  const d = a === null || b === null ? null : b - a;
  const [cls, title] = judged(d, judge);
  return el(
    "td",
    { class: "num", dataset: { kpi: key } },
    el("div", { text: `${fmt(a)} → ${fmt(b)}` }),
    el("div", { class: cls, title, text: `Δ ${fmtDelta(d)}` }),
  );
}

function overlayCard(overlay) {
  // overlay: POST /sessions/compare {recording_rrd, recording_viewer_url, timeline, sessions, warning}
  if (!overlay) return null;
  const legend = overlay.sessions.map((s) => s.label).join(", ");
  const link = el("a", { href: overlay.recording_rrd, download: "", text: "download the recording (.rrd)" });
  return el(
    "div",
    { class: "card", id: "compare-overlay" },
    el("h3", { text: `Overlay on ${overlay.timeline}: ${legend}` }),
    overlay.recording_viewer_url
      ? el("iframe", { id: "compare-viewer", src: overlay.recording_viewer_url, title: "Rerun viewer: the sessions overlaid" })
      : el("p", { class: "hint", text: "The Rerun viewer is not running: " }, link),
    overlay.recording_viewer_url ? el("p", { class: "hint" }, link) : null,
  );
}

export function renderComparison(sa, sb, overlay = null) {
  const judge = !(overlay && overlay.references_differ);
  const out = $("compare-result");
  const idA = sa.id;
  const idB = sb.id;
  const kpisA = sa.kpis || {};
  const kpisB = sb.kpis || {};
  const summary = el(
    "table",
    { id: "compare-summary" },
    el("caption", { text: `Whole run: A = ${shortId(idA)} (${sessionSource(sa)}), B = ${shortId(idB)} (${sessionSource(sb)}); Δ = B − A, higher is worse` }),
    el("thead", {}, el("tr", {}, el("th", { scope: "col", text: "KPI" }), el("th", { scope: "col", class: "num", text: "A" }), el("th", { scope: "col", class: "num", text: "B" }), el("th", { scope: "col", class: "num", text: "Δ (B − A)" }))),
    el(
      "tbody",
      {},
      SESSION_KPIS.map(([key, header, unit]) =>
        el("tr", {}, el("th", { scope: "row", text: `${header} [${unit}]` }), el("td", { class: "num", text: fmt(kpisA[key]) }), el("td", { class: "num", text: fmt(kpisB[key]) }), deltaCell(num(kpisA[key]), num(kpisB[key]), judge)),
      ),
    ),
  );
  const eventsA = eventsOf(sa);
  const eventsB = eventsOf(sb);
  const indices = [...new Set([...eventsA.keys(), ...eventsB.keys()])].sort((x, y) => x - y);
  const head = el(
    "tr",
    {},
    el("th", { scope: "col", text: "Event" }),
    el("th", { scope: "col", class: "num", text: "Start A [s]" }),
    el("th", { scope: "col", class: "num", text: "Peak p_ref A [bar]" }),
    EVENT_KPIS.map(([, header, unit]) => el("th", { scope: "col", class: "num" }, `${header} [${unit}]`, el("div", { class: "doc", text: "A → B, Δ" }))),
  );
  const rows = indices.map((k) => {
    const a = eventsA.get(k) || {};
    const b = eventsB.get(k) || {};
    return el(
      "tr",
      {},
      el("th", { scope: "row", text: String(k) }),
      el("td", { class: "num", text: fmt(a.t_start_s ?? b.t_start_s) }),
      el("td", { class: "num", text: fmt(a.peak_p_ref_bar ?? b.peak_p_ref_bar) }),
      EVENT_KPIS.map(([key]) => compareCell(num(a[key]), num(b[key]), key, judge)),
    );
  });
  const perEvent = el(
    "table",
    { id: "compare-events" },
    el("caption", { text: "Per braking event (matched by event index); Δ = B − A, higher is worse" }),
    el("thead", {}, head),
    el("tbody", {}, rows.length ? rows : el("tr", { class: "empty" }, el("td", { colspan: 3 + EVENT_KPIS.length, text: "Neither session has braking events." }))),
  );
  const notes = [];
  const warning = overlay && overlay.warning ? el("p", { class: "warning", id: "compare-warning", role: "alert", text: `A and B ${overlay.warning}.` }) : null;
  if (eventsA.size !== eventsB.size) notes.push(`A has ${eventsA.size} braking events, B has ${eventsB.size}: unmatched events show “—”.`);
  out.replaceChildren(
    el("div", { class: "card" }, warning, el("div", { class: "scroll" }, summary), el("h3", { text: "Per braking event" }), el("div", { class: "scroll" }, perEvent), notes.map((n) => el("p", { class: "hint", text: n }))),
    overlayCard(overlay),
  );
}

export function setupCompare() {
  for (const id of ["compare-a", "compare-b"]) $(id).addEventListener("change", () => (state.compareTouched = true));
  $("compare-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const msg = $("compare-msg");
    const a = $("compare-a").value;
    const b = $("compare-b").value;
    if (!a || !b) {
      setMsg(msg, "Two finished sessions are needed.", false);
      return;
    }
    setMsg(msg, "loading…");
    try {
      const [sa, sb] = await Promise.all([api("GET", `/sessions/${encodeURIComponent(a)}`), api("GET", `/sessions/${encodeURIComponent(b)}`)]);
      const overlay = a === b ? null : await api("POST", "/sessions/compare", { session_ids: [a, b] });
      renderComparison(sa, sb, overlay);
      setMsg(msg, a === b ? "A and B are the same session." : "", a === b ? false : undefined);
    } catch (err) {
      setMsg(msg, err.message, false);
    }
  });
}
