// The per-corner table of a batch grid point (GET /batches/{id}: summary.grid_points[].corners):
// per corner the mean and worst over the laps, the reference lap's value and each lap's
// difference from it.

import { el, fmt, fmtDelta, deltaClass } from "./lib.js";

export function cornerTable(table, lapLabel, caption) {
  // table: {kpi, reference_lap, laps: [...], corners: [{corner, distance_m, laps, mean, worst, worst_lap, reference, delta}]}
  const others = table.laps.filter((lap) => lap !== table.reference_lap);
  const head = el(
    "tr",
    {},
    ["Corner", "At [m]", "Laps", "Mean", "Worst", "Worst lap", `Reference (${lapLabel(table.reference_lap)})`].map((h, k) => el("th", { scope: "col", class: k === 0 || k === 5 ? null : "num", text: h })),
    others.map((lap) => el("th", { scope: "col", class: "num", text: `Δ ${lapLabel(lap)}` })),
  );
  const rows = table.corners.map((c) =>
    el(
      "tr",
      { dataset: { corner: c.corner } },
      el("th", { scope: "row", text: c.corner }),
      el("td", { class: "num", text: fmt(c.distance_m) }),
      el("td", { class: "num", text: String(c.laps) }),
      el("td", { class: "num", text: fmt(c.mean) }),
      el("td", { class: "num", text: fmt(c.worst) }),
      el("td", { text: c.worst_lap === null ? "—" : lapLabel(c.worst_lap) }),
      el("td", { class: "num", text: fmt(c.reference) }),
      others.map((lap) => el("td", { class: `num ${deltaClass(c.delta[lap])}`, text: fmtDelta(c.delta[lap]) })),
    ),
  );
  return el(
    "div",
    { class: "scroll" },
    el(
      "table",
      { class: "corner-table" },
      el("caption", { text: caption }),
      el("thead", {}, head),
      el("tbody", {}, rows),
    ),
  );
}
