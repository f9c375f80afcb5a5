"""``bbw analyze``: the paper's stability analysis and identification (docs/design.md §4.6), and
the robustness campaign (``bbw analyze robustness``, :mod:`bbw.sessions.cli.robustness`).

``bbw analyze stability [--mode continuous|sampled] [--sector LO HI] [--monte-carlo N]
[--hold interpolate|zoh] [--seed N] [--set NAME=VALUE]... [--json]``
``bbw analyze stability --mode sampled --scheduled [--sector LO HI] [--hold ...] [--set ...]
[--json]``

    The circle-criterion certificate for ``k1, k2, k3`` in ``[LO, HI]`` (default the
    paper's ``[0.25, 4]``), the largest certified symmetric sector ``[1/k, k]``, and with
    ``--monte-carlo N`` a cross-check by simulation (the 35 grid points plus ``N`` random
    runs with spreads of ``T_i``, ``K_damp`` and the play) against the sector certified
    over those spreads. ``--json`` prints ``{"mode", "sector", "certified", "margin",
    "largest_certified_sector", "where", ..., "monte_carlo"}``.

    ``--scheduled``: the certificate of the pressure loop's schedule on the estimator's
    confidence (:mod:`bbw.core.analysis.stability_schedule`) for the prior sector
    ``[LO, HI]``: a table of the levels (confidence, the ``k`` interval the estimator cannot
    exclude, the bandwidth, the widest interval certified there, holds), and the largest
    prior sector ``[1/K, K]`` every level holds for. Exit 1 when a level does not hold.
    ``--json`` prints ``{"mode", "prior", "certified", "margin", "levels": [...],
    "largest_certified_prior"}``.

``bbw analyze identify [ramp|frf-position|frf-pressure|design|all] [--from FILE.mcap]
[--seed N] [--set NAME=VALUE]... [--json]``

    Identification as in the paper's Sections III-IV: on the simulated plant (its
    experiments), or ``--from`` a session telemetry MCAP or a lever file that carries
    measured ``/bbw/telemetry`` (``x_mm``, ``p_bar``, ``i_a``; ``x_ref_mm`` for the
    pressure responses, ``t_s``).

Bad usage (a sector with ``LO >= HI``, a negative factor, an unknown part, a log that
lacks a needed column or cannot be read) prints one line on stderr and exits with 2.

Wired into the ``bbw`` parser by ``bbw.sessions.cli.main`` through :func:`add_parser`;
``identify`` runs in :mod:`bbw.sessions.cli.identify`.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import bbw.core.analysis.stability as stab
import bbw.core.analysis.stability_schedule as sched
import bbw.sessions.cli.faults as faults_cli
import bbw.sessions.cli.identify as identify_cli
import bbw.sessions.cli.robustness as robustness_cli
from bbw.core.analysis.monte_carlo import monte_carlo
from bbw.core.errors import ParameterError
from bbw.core.params import Params
from bbw.sessions.cli import common
from bbw.sessions.io.json_safe import dumps

__all__ = ["add_parser", "cmd_stability", "scheduled_document", "stability_document"]

#: Spreads of the Monte-Carlo runs (and of the sector they are checked against).
MC_LAG_SPREAD = (0.8, 1.25)
MC_DAMPING_SPREAD = (0.8, 1.25)
MC_HYSTERESIS_MM = (0.0, 0.02)
#: Proposition 1 of the paper.
PAPER_SECTOR = (0.25, 4.0)


# --- arguments ------------------------------------------------------------------------


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``analyze`` command (``stability``, ``identify``, ``robustness``) to
    ``subparsers``."""
    p = subparsers.add_parser(
        "analyze",
        help="stability certificates, identification (paper Sections III-V), robustness",
        description="Stability of the pressure loop under mismatch, and identification.",
    )
    sub = p.add_subparsers(dest="analyze_command", required=True)

    s = sub.add_parser("stability", help="circle-criterion certificate (Proposition 1)")
    s.add_argument("--mode", metavar="continuous|sampled",
                   help="continuous (default): eq. (20) as in the paper; sampled: the loop as "
                        "it runs (200 Hz PI, hold, inner position loop)")
    s.add_argument("--sector", nargs=2, metavar=("LO", "HI"),
                   help="range of the mismatch factors k1, k2, k3 (default 0.25 4); with "
                        "--scheduled the model's mismatch before any estimator update")
    s.add_argument("--scheduled", action="store_true",
                   help="sampled mode: certify every level of the pressure loop's schedule "
                        "on the estimator's confidence (exit 1 if one fails)")
    s.add_argument("--monte-carlo", default="0", metavar="N",
                   help="cross-check by simulation: the grid plus N random runs (default 0)")
    s.add_argument("--hold", default="interpolate", metavar="interpolate|zoh",
                   help="sampled mode: how the 200 Hz target is held (the kernel interpolates)")
    s.add_argument("--seed", default="0", metavar="N", help="seed of the Monte-Carlo draws")
    common.add_set_option(s, "override a parameter, e.g. --set plant.pressure_lag_s=0.008")
    s.add_argument("--json", action="store_true", help="print one JSON document")
    s.set_defaults(func=cmd_stability)

    i = sub.add_parser("identify", help="identification experiments and fits")
    i.add_argument("part", nargs="?", default="all",
                   metavar="|".join(identify_cli.IDENTIFY_PARTS),
                   help="what to identify (default all)")
    i.add_argument("--from", dest="source", type=Path, metavar="FILE.mcap",
                   help="a session telemetry MCAP (or lever file with measured telemetry) "
                        "instead of the simulated plant's experiments")
    i.add_argument("--seed", default="0", metavar="N", help="seed of the sensor noise")
    common.add_set_option(
        i, "override a parameter (the plant for the experiments, and the "
        "physical parameters the gray-box fits assume)")
    i.add_argument("--json", action="store_true", help="print one JSON document")
    i.set_defaults(func=identify_cli.cmd_identify)

    robustness_cli.add_parser(sub)
    faults_cli.add_parser(sub)
    return p


def _sector_arg(items: list[str] | None) -> tuple[float, float]:
    if items is None:
        return stab.DEFAULT_SECTOR
    try:
        lo, hi = (float(v) for v in items)
    except ValueError:
        raise common.UsageError(f"--sector {' '.join(items)}: LO and HI must be numbers") from None
    try:
        return stab.check_sector((lo, hi))
    except stab.StabilityError as exc:
        raise common.UsageError(f"--sector {' '.join(items)}: {exc}") from None


# --- stability --------------------------------------------------------------------------


def stability_document(
    params: Params,
    *,
    mode: str = "continuous",
    sector: tuple[float, float] = stab.DEFAULT_SECTOR,
    monte_carlo_runs: int = 0,
    hold: str = "interpolate",
    seed: int = 0,
) -> dict[str, Any]:
    """Everything ``bbw analyze stability`` reports, as a JSON-ready dict."""
    cert = stab.certificate(params, sector, mode=mode, hold=hold)
    largest, _ = stab.largest_certified_sector(params, mode=mode, hold=hold)
    paper = cert if cert.sector == PAPER_SECTOR else stab.certificate(
        params, PAPER_SECTOR, mode=mode, hold=hold
    )
    doc: dict[str, Any] = {
        "mode": mode,
        "sector": list(cert.sector),
        "certified": cert.certified,
        "margin": cert.margin,
        "largest_certified_sector": list(largest),
        "where": {"k1": cert.worst_k1, "k2": cert.worst_k2, "k3": cert.worst_k3,
                  "f_hz": cert.worst_f_hz,
                  "slope_bar_per_mm": None if mode == "continuous"
                  else cert.worst_slope_bar_per_mm},
        "nonlinearity_sector": list(cert.nonlinearity_sector),
        "loops_stable": cert.loops_stable,
        "kp_rad_per_s": cert.kp_rad_per_s,
        "lag_ms": 1e3 * cert.lag_s,
        "paper_claim": {
            "statement": "Proposition 1: globally asymptotically stable for all k_i in "
                         "[0.25, 4]",
            "sector": list(PAPER_SECTOR),
            "certified_here": paper.certified,
            "margin": paper.margin,
        },
    }
    if mode == "continuous":
        doc["largest_certified_lag_ms"] = 1e3 * stab.largest_certified_lag_s(params, sector)
    else:
        doc["hold"] = hold
        doc["slopes_bar_per_mm"] = list(cert.slopes_bar_per_mm)
    if monte_carlo_runs > 0:
        plants = stab.spread_plants(params.plant, lag_spread=MC_LAG_SPREAD,
                                    damping_spread=MC_DAMPING_SPREAD)
        robust, _ = stab.largest_certified_sector(params, mode=mode, hold=hold, plants=plants)
        doc["largest_certified_sector_over_spreads"] = list(robust)
        mc = monte_carlo(
            params, n_runs=monte_carlo_runs, sector=sector,
            certified_sector=robust if robust[1] > robust[0] else None, seed=seed,
            lag_spread=MC_LAG_SPREAD, damping_spread=MC_DAMPING_SPREAD,
            hysteresis_mm=MC_HYSTERESIS_MM,
        )
        doc["monte_carlo"] = mc.as_dict()
        doc["monte_carlo"]["spreads"] = {
            "lag_factor": list(MC_LAG_SPREAD), "damping_factor": list(MC_DAMPING_SPREAD),
            "hysteresis_mm": list(MC_HYSTERESIS_MM),
        }
    return doc


def _fmt_sector(sector: list[float]) -> str:
    return f"[{sector[0]:.3g}, {sector[1]:.3g}]"


def _stability_text(doc: dict[str, Any]) -> str:
    w = doc["where"]
    where = f"k1={w['k1']:.3g}, k2={w['k2']:.3g}, k3={w['k3']:.3g}, f={w['f_hz']:.3g} Hz"
    if w["slope_bar_per_mm"] is not None:
        where += f", slope {w['slope_bar_per_mm']:.3g} bar/mm"
    lines = [
        f"mode: {doc['mode']}"
        + (f" (hold: {doc['hold']})" if "hold" in doc else ""),
        f"sector {_fmt_sector(doc['sector'])}: "
        + ("CERTIFIED" if doc["certified"] else "NOT certified")
        + f", margin {doc['margin']:.4g} (closest at {where})",
        f"largest certified symmetric sector: {_fmt_sector(doc['largest_certified_sector'])}",
        "paper's claim [0.25, 4]: "
        + ("holds" if doc["paper_claim"]["certified_here"] else "does NOT hold")
        + f" in this mode (margin {doc['paper_claim']['margin']:.4g})",
    ]
    if "largest_certified_lag_ms" in doc:
        lines.append(f"the continuous proof holds over this sector up to T_i = "
                     f"{doc['largest_certified_lag_ms']:.3g} ms (plant: {doc['lag_ms']:.3g} ms)")
    mc = doc.get("monte_carlo")
    if mc is not None:
        lines += [
            f"largest certified sector over the spreads: "
            f"{_fmt_sector(doc['largest_certified_sector_over_spreads'])}",
            f"Monte Carlo: {mc['n_runs']} runs, {100 * mc['fraction_stable']:.1f} % stable, "
            f"{100 * mc['fraction_bounded']:.1f} % bounded, worst overshoot "
            f"{mc['worst_overshoot_pct']:.3g} % (inside the certified sector: "
            f"{mc['worst_overshoot_inside_pct']:.3g} %)",
            f"Monte Carlo: {mc['message']}",
        ]
    return "\n".join(lines)


def scheduled_document(
    params: Params, *, prior: tuple[float, float] = stab.DEFAULT_SECTOR,
    hold: str = "interpolate",
) -> dict[str, Any]:
    """Everything ``bbw analyze stability --scheduled`` reports, as a JSON-ready dict."""
    cert = sched.scheduled_certificate(params, prior, hold=hold, widest=True)
    largest, _ = sched.largest_scheduled_sector(params, hold=hold)
    return {"mode": "sampled", "hold": hold, **cert.as_dict(),
            "largest_certified_prior": list(largest)}


def _scheduled_text(doc: dict[str, Any]) -> str:
    rows = [("confidence", "caution", "k it cannot exclude", "bandwidth", "certified there",
             "margin", "holds")]
    for lv in doc["levels"]:
        widest = lv["certified_interval"]
        rows.append((f"{lv['confidence']:.2f}", f"{lv['caution']:.3g}",
                     _fmt_sector(lv["k_interval"]), f"{lv['bandwidth_hz']:.3g} Hz",
                     "none" if widest is None else _fmt_sector(widest),
                     f"{lv['margin']:.3g}", "yes" if lv["holds"] else "NO"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    prior = _fmt_sector(doc["prior"])
    lines = [
        f"scheduled sampled-data certificate (hold: {doc['hold']}): model off the plant by "
        f"{prior} before any update, the fit of the data by at most "
        f"{100 * doc['residual']:.3g} %; lag factor k3 over {prior} at every level",
        *("  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in rows),
        f"prior {prior}: "
        + ("CERTIFIED at every level" if doc["certified"] else "NOT certified")
        + f" (worst margin {doc['margin']:.4g} at confidence {doc['worst_confidence']:.2f})",
        f"largest prior sector certified at every level: "
        f"{_fmt_sector(doc['largest_certified_prior'])}",
    ]
    return "\n".join(lines)


def cmd_stability(args: argparse.Namespace) -> int:
    """``bbw analyze stability``."""
    try:
        mode = args.mode or ("sampled" if args.scheduled else "continuous")
        if mode not in ("continuous", "sampled"):
            raise common.UsageError(f"--mode {mode!r}: expected continuous or sampled")
        if args.hold not in ("interpolate", "zoh"):
            raise common.UsageError(f"--hold {args.hold!r}: expected interpolate or zoh")
        sector = _sector_arg(args.sector)
        runs = common.parse_int("--monte-carlo", args.monte_carlo)
        seed = common.parse_int("--seed", args.seed)
        if args.scheduled and mode != "sampled":
            raise common.UsageError("--scheduled certifies the sampled-data loop: "
                                    "use it with --mode sampled")
        if args.scheduled and runs:
            raise common.UsageError("--scheduled has no --monte-carlo cross-check")
        params = identify_cli.params_from(args.set)
        if args.scheduled:
            doc = scheduled_document(params, prior=sector, hold=args.hold)
        else:
            doc = stability_document(params, mode=mode, sector=sector,
                                     monte_carlo_runs=runs, hold=args.hold, seed=seed)
    except (common.UsageError, ParameterError, stab.StabilityError) as exc:
        return identify_cli.usage(str(exc))
    if not args.scheduled:
        print(dumps(doc) if args.json else _stability_text(doc))
        return common.EXIT_OK
    print(dumps(doc) if args.json else _scheduled_text(doc))
    return common.EXIT_OK if doc["certified"] else common.EXIT_FAILED
