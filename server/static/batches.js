// Batches: list, progress, per-run results, worst events, submission from the laps table.

import { BASE, RESUBMITTABLE, SESSION_KPIS, $, state, el, fmt, fmtTime, shortId, lapLabel, statusBadge, setMsg, api } from "./lib.js";
import { collectOverrides } from "./params.js";
import { cornerTable } from "./corners.js";
import { sortNewestFirst, resubmit, refresh } from "./dashboard.js";

// ------------------------------------------------------------------ batches

export function renderBatches() {
  const body = $("batches-body");
  const list = sortNewestFirst(state.batches);
  $("batches-count").textContent = `(${list.length})`;
  if (!list.length) {
    body.replaceChildren(el("tr", { class: "empty" }, el("td", { colspan: 7, text: "No batch yet: tick laps above and replay them." })));
    return;
  }
  body.replaceChildren(
    ...list.map((b) => {
      // GET /batches: {id, status, set, grid, total, done, failed, progress, created_at, error, ...}
      const id = b.id;
      const bar = el("progress", { max: b.total || 1, value: b.done, "aria-label": `batch ${id} progress` });
      const overrides = pointLabel({ ...b.set, ...b.grid }) || "defaults";
      return el(
        "tr",
        { dataset: { batchId: id, status: b.status } },
        el("td", {}, el("span", { class: "id", title: id, text: shortId(id) }), el("div", { class: "muted", text: fmtTime(b.created_at) })),
        el("td", {}, statusBadge(b.status), b.error ? el("span", { class: "err-text", text: b.error }) : null),
        el("td", {}, bar, ` ${b.done} / ${b.total}`),
        el("td", { class: "num", text: fmt(b.total) }),
        el("td", { class: "num", text: fmt(b.failed) }),
        el("td", { text: overrides }),
        el(
          "td",
          {},
          el("button", { type: "button", class: "small", "aria-label": `show results of batch ${id}`, text: "Results", onclick: () => showBatch(id) }),
          RESUBMITTABLE.has(b.status) ? [" ", el("button", { type: "button", class: "small", "aria-label": `resubmit batch ${id}`, text: "Resubmit", onclick: (ev) => resubmit("batches", id, ev.currentTarget) })] : null,
        ),
      );
    }),
  );
}

export function pointLabel(point) {
  return Object.entries(point).map(([k, v]) => `${k}=${Array.isArray(v) ? `[${v.join(", ")}]` : v}`).join(", ");
}


export async function showBatch(id) {
  const out = $("batch-detail");
  state.shownBatch = id;
  try {
    // results: [{index, lap_id, grid_point, status, kpis, error, telemetry_mcap}];
    // summary: {grid_points, worst_events: [{lap_id, event, t_start_s, ...}], failures}
    const b = await api("GET", `/batches/${encodeURIComponent(id)}`);
    const rows = b.results.map((r) => {
      const kpis = r.kpis ?? {};
      return el(
        "tr",
        {},
        el("td", { text: lapLabel(r.lap_id) }),
        el("td", { text: pointLabel(r.grid_point) || "defaults" }),
        el("td", {}, statusBadge(r.status), r.error ? el("span", { class: "err-text", text: r.error }) : null),
        SESSION_KPIS.map(([key]) => el("td", { class: "num", text: fmt(kpis[key]) })),
        el("td", {}, r.telemetry_mcap ? el("a", { href: BASE + r.telemetry_mcap, download: "", text: "MCAP" }) : el("span", { class: "muted", text: "—" })),
      );
    });
    const worst = b.summary.worst_events;
    out.replaceChildren(
      el(
        "div",
        { class: "card" },
        el("h3", { text: `Batch ${id}` }),
        el(
          "table",
          { id: "batch-results" },
          el("caption", { class: "visually-hidden", text: "Per-lap results" }),
          el("thead", {}, el("tr", {}, el("th", { scope: "col", text: "Lap" }), el("th", { scope: "col", text: "Grid point" }), el("th", { scope: "col", text: "Status" }), SESSION_KPIS.map(([, h, u]) => el("th", { scope: "col", class: "num", text: `${h} [${u}]` })), el("th", { scope: "col", text: "Telemetry" }))),
          el("tbody", {}, rows.length ? rows : el("tr", { class: "empty" }, el("td", { colspan: 4 + SESSION_KPIS.length, text: "no per-lap result yet" }))),
        ),
        worst.length
          ? [
              el("h3", { text: "Worst braking events (by MSE)" }),
              el(
                "table",
                {},
                el("thead", {}, el("tr", {}, ["Lap", "Event", "Start [s]", "Peak p_ref [bar]", "MSE [bar²]"].map((h, k) => el("th", { scope: "col", class: k > 1 ? "num" : null, text: h })))),
                el(
                  "tbody",
                  {},
                  worst.map((e) => el("tr", {}, el("td", { text: lapLabel(e.lap_id) }), el("td", { text: String(e.event) }), el("td", { class: "num", text: fmt(e.t_start_s) }), el("td", { class: "num", text: fmt(e.peak_p_ref_bar) }), el("td", { class: "num", text: fmt(e.mse_bar2) }))),
                ),
              ),
            ]
          : null,
        b.summary.grid_points
          .filter((p) => p.corners && p.corners.corners.length)
          .map((p) => [
            el("h3", { text: `Per corner (${p.label})` }),
            cornerTable(p.corners, lapLabel, `${p.corners.kpi} of the worst event at each corner; Δ = lap − reference, higher is worse`),
          ]),
      ),
    );
  } catch (err) {
    out.replaceChildren(el("p", { class: "error", text: `Batch ${id}: ${err.message}` }));
  }
}

export async function loadBatches() {
  state.batches = await api("GET", "/batches");
}

export function setupBatchForm() {
  $("batch-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const msg = $("batch-msg");
    const lapIds = [...$("laps-body").querySelectorAll("input[name=batch-lap]:checked")].map((i) => i.value);
    if (!lapIds.length) {
      setMsg(msg, "Tick at least one lap.", false);
      return;
    }
    const body = { lap_ids: lapIds };
    const set = collectOverrides();
    if (Object.keys(set).length) body.set = set;
    const button = $("batch-submit");
    button.disabled = true;
    try {
      const batch = await api("POST", "/batches", body);
      setMsg(msg, `Batch ${batch.id} accepted: ${lapIds.length} lap(s).`, true);
      await refresh();
    } catch (err) {
      setMsg(msg, err.message, false);
    } finally {
      button.disabled = false;
    }
  });
}
