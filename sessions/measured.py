"""Simulated against measured: the RMS pressure and position differences of a replay whose
lever file carried measured ``/bbw/telemetry`` (``bbw replay``, per event and overall)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypedDict

import numpy as np

from bbw.core.telemetry import BrakingEvent, Telemetry

__all__ = ["EventComparison", "MeasuredComparison", "compare_measured"]


class EventComparison(TypedDict):
    """Simulated against measured over one braking event."""

    event: int
    rms_p_error_bar: float | None
    rms_x_error_mm: float | None


class MeasuredComparison(TypedDict):
    """What :func:`compare_measured` gives."""

    events: list[EventComparison]
    rms_p_error_bar: float | None
    rms_x_error_mm: float | None
    ticks_compared: int


def _rms(err: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(err**2))) if err.size else None


def _measured_on(t_s: np.ndarray, measured: dict[str, np.ndarray], name: str) -> np.ndarray | None:
    """Measured column ``name`` interpolated at ``t_s`` (NaN outside its span), or None."""
    if name not in measured:
        return None
    t_m, y_m = measured["t_s"], measured[name]
    keep = np.isfinite(t_m) & np.isfinite(y_m)
    t_m, y_m = t_m[keep], y_m[keep]
    if t_m.size < 2:
        return None
    order = np.argsort(t_m, kind="stable")
    t_m, y_m = t_m[order], y_m[order]
    out: np.ndarray = np.interp(t_s, t_m, y_m)
    out[(t_s < t_m[0]) | (t_s > t_m[-1])] = np.nan
    return out


def compare_measured(
    telemetry: Telemetry, events: Sequence[BrakingEvent], measured: dict[str, np.ndarray]
) -> MeasuredComparison:
    """RMS differences between simulated and measured pressure and position.

    The measured columns (``t_s``, ``p_bar``, ``x_mm``, as read from a lever file's
    ``/bbw/telemetry``) are interpolated linearly at the simulated ticks; samples that
    are ``null`` and ticks outside the measured span are left out.

    Returns
    -------
    MeasuredComparison
        ``events``: per braking event ``{"event", "rms_p_error_bar", "rms_x_error_mm"}``
        over the ticks of the event; ``rms_p_error_bar``, ``rms_x_error_mm``: over the
        ticks of all events; ``ticks_compared``: the number of those ticks with a
        measured pressure. A figure is None if the file has no such column or no
        sample overlaps.
    """
    t_s = telemetry["t_s"]
    sim = {"p_bar": telemetry["p_bar"], "x_mm": telemetry["x_mm"]}
    err: dict[str, np.ndarray | None] = {}
    for name, values in sim.items():
        on_ticks = _measured_on(t_s, measured, name)
        err[name] = None if on_ticks is None else values - on_ticks
    in_event = telemetry.event_index >= 0

    def rms_where(name: str, mask: np.ndarray) -> float | None:
        e = err[name]
        if e is None:
            return None
        e = e[mask]
        return _rms(e[np.isfinite(e)])

    rows = []
    for event in events:
        mask = (t_s >= event.t_start_s) & (t_s <= event.t_end_s)
        rows.append(EventComparison(
            event=event.event, rms_p_error_bar=rms_where("p_bar", mask),
            rms_x_error_mm=rms_where("x_mm", mask),
        ))
    p_err = err["p_bar"]
    compared = 0 if p_err is None else int(np.count_nonzero(np.isfinite(p_err[in_event])))
    return MeasuredComparison(
        events=rows, rms_p_error_bar=rms_where("p_bar", in_event),
        rms_x_error_mm=rms_where("x_mm", in_event), ticks_compared=compared,
    )
