"""The compiled per-event KPIs against their straightforward NumPy definition, to the bit.

The definition below is what ``braking_events`` computed before the compiled pass: one
NumPy call per event and per lag. Both must give the same floats (NaN where the
definition gives NaN), on events with noise, on the edge cases (no event, an event
still open at the end of the run, events of one to three ticks, NaN samples, an event
whose ticks are not contiguous, a zero peak) and on a closed-loop lap.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bbw.core.event_kpis import pairwise_sum
from bbw.core.metrics import (
    DEAD_ZONE_CROSSED_BAR,
    MAX_DELAY_MS,
    braking_events,
    crossing_time_s,
)
from bbw.core.telemetry import COLUMN_INDEX, COLUMNS, BrakingEvent, Telemetry

DT_S = 0.005


def _delay_ms_reference(p_ref: np.ndarray, p: np.ndarray, dt_s: float) -> float:
    n = len(p_ref)
    max_lag = min(int(MAX_DELAY_MS / 1e3 / dt_s), n - 2)
    if max_lag < 1:
        return float("nan")
    cost = np.array([np.mean((p_ref[: n - k] - p[k:]) ** 2) for k in range(max_lag + 1)])
    k = int(np.argmin(cost))
    shift = float(k)
    if 0 < k < max_lag:
        c0, c1, c2 = cost[k - 1], cost[k], cost[k + 1]
        curvature = c0 - 2 * c1 + c2
        if curvature > 0:
            shift += 0.5 * (c0 - c2) / curvature
    return 1e3 * shift * dt_s


def _events_reference(telemetry: Telemetry) -> list[BrakingEvent]:
    t = telemetry["t_s"]
    if len(t) < 2:
        return []
    dt = float(t[1] - t[0])
    event = telemetry.event_index
    p_ref, p = telemetry["p_ref_bar"], telemetry["p_bar"]
    out = []
    for idx in np.unique(event[event >= 0]):
        k = np.flatnonzero(event == idx)
        ref, meas, tt = p_ref[k], p[k], t[k]
        peak = float(ref.max())
        crossing = crossing_time_s(tt, meas, DEAD_ZONE_CROSSED_BAR) - tt[0]
        out.append(BrakingEvent(
            event=int(idx), t_start_s=float(tt[0]), t_end_s=float(tt[-1] + dt),
            peak_p_ref_bar=peak, mse_bar2=float(np.mean((ref - meas) ** 2)),
            dead_zone_crossing_ms=1e3 * float(crossing),
            overshoot_pct=max(0.0, 100 * float(meas.max() - peak) / peak) if peak > 0 else 0.0,
            delay_ms=_delay_ms_reference(ref, meas, dt),
        ))
    return out


def _telemetry(p_ref: np.ndarray, p: np.ndarray, event: np.ndarray) -> Telemetry:
    data = np.zeros((len(p_ref), len(COLUMNS)))
    data[:, COLUMN_INDEX["t_s"]] = np.arange(len(p_ref)) * DT_S
    data[:, COLUMN_INDEX["p_ref_bar"]] = p_ref
    data[:, COLUMN_INDEX["p_bar"]] = p
    data[:, COLUMN_INDEX["event"]] = event
    return Telemetry(data)


def _assert_identical(telemetry: Telemetry) -> list[BrakingEvent]:
    got, want = braking_events(telemetry), _events_reference(telemetry)
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        for name, value in w.as_dict().items():
            other = g.as_dict()[name]
            assert other == value or (math.isnan(other) and math.isnan(value)), (name, g, w)
    return got


def _events_with_noise(rng: np.random.Generator, lengths: list[int]) -> tuple[np.ndarray, ...]:
    """Lever applications of ``lengths`` ticks, 30 ticks apart, tracked with a lag and
    noise; the event column as the kernel writes it (-1 between)."""
    p_ref, p, event = [np.zeros(30)], [np.zeros(30)], [np.full(30, -1.0)]
    for k, n in enumerate(lengths):
        ref = 12.0 * np.sin(np.pi * (np.arange(n) + 0.5) / n) ** 2
        meas = np.concatenate([np.zeros(3), ref[:-3]])[:n] + 0.05 * rng.standard_normal(n)
        p_ref += [ref, np.zeros(30)]
        p += [meas, np.zeros(30)]
        event += [np.full(n, float(k)), np.full(30, -1.0)]
    return tuple(np.concatenate(v) for v in (p_ref, p, event))


def test_pairwise_sum_is_numpys_sum_to_the_bit() -> None:
    rng = np.random.default_rng(3)
    # the leaf sizes (< 8, <= 128), the splits (129, 136, ...) and long runs
    for n in [*range(1, 300), 1000, 1023, 4097, 30_001]:
        x = rng.standard_normal(n + 5) * 10.0 ** rng.uniform(-3, 3, n + 5)
        assert 0.0 + pairwise_sum(x, 2, n) == np.sum(x[2 : 2 + n]), n


def test_event_kpis_are_the_numpy_definition_on_noisy_events() -> None:
    rng = np.random.default_rng(12)
    lengths = [int(n) for n in rng.integers(3, 700, 25)] + [1, 2, 3, 4, 23]
    events = _assert_identical(_telemetry(*_events_with_noise(rng, lengths)))
    assert len(events) == len(lengths)
    # the delay found is the 3-tick (15 ms) lag of the measurement, on the long events,
    # within half a tick (2.5 ms): the parabolic refinement between ticks on a noisy mean
    # squared difference moves it by less than that
    long_delays = [e.delay_ms for e, n in zip(events, lengths, strict=True) if n > 200]
    assert np.allclose(long_delays, 15.0, atol=2.5), long_delays
    # events of 1 or 2 ticks have no shift to search
    assert [math.isnan(e.delay_ms) for e in events[-5:-2]] == [True, True, False]


def test_event_kpis_edge_cases_match_the_definition() -> None:
    rng = np.random.default_rng(5)
    p_ref, p, event = _events_with_noise(rng, [80, 60, 120])
    # no event at all
    assert braking_events(_telemetry(p_ref, p, np.full(len(p), -1.0))) == []
    # the run ends inside the last event
    cut = len(p) - 30 - 50
    open_end = _assert_identical(_telemetry(p_ref[:cut], p[:cut], event[:cut]))
    assert open_end[-1].t_end_s == pytest.approx(cut * DT_S, abs=1e-12)
    # NaN in an event's measurement and in another's reference
    p_nan, ref_nan = p.copy(), p_ref.copy()
    p_nan[30 + 40] = np.nan
    ref_nan[30 + 80 + 30 + 10] = np.nan
    nan_events = _assert_identical(_telemetry(ref_nan, p_nan, event))
    assert math.isnan(nan_events[0].mse_bar2) and math.isnan(nan_events[1].peak_p_ref_bar)
    # an event whose ticks are split (the zone left the operative zone for a while)
    split = event.copy()
    split[30 + 20 : 30 + 30] = -1.0
    _assert_identical(_telemetry(p_ref, p, split))
    # a zero reference (peak 0: no overshoot) and a measurement that never reaches 0.5 bar
    zero = _assert_identical(_telemetry(np.where(event == 1, 0.0, p_ref),
                                        np.where(event == 2, 0.2, p), event))
    assert zero[1].overshoot_pct == 0.0 and math.isnan(zero[2].dead_zone_crossing_ms)


def test_event_kpis_of_a_closed_loop_lap_match_the_definition() -> None:
    from bbw.core.params import Params
    from bbw.core.simulation import Inputs, simulate

    t_s = np.arange(0.0, 6.0, DT_S)
    ref = np.where((t_s % 2.0) < 1.2, 10.0 * np.clip((t_s % 2.0) / 0.2, 0.0, 1.0), 0.0)
    events = _assert_identical(simulate(Params(), Inputs(ref)))
    assert len(events) == 3
