"""Performance figures on signals whose answers are known in closed form.

Signals are sampled at the telemetry rate, 200 Hz, unless said otherwise: the
interpolated crossing times must resolve well below the 5 ms sample period.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from bbw.core.metrics import (
    DEAD_ZONE_CROSSED_BAR,
    braking_events,
    crossing_time_s,
    estimation_error_pct,
    frequency_response,
    step_metrics,
)
from bbw.core.telemetry import COLUMN_INDEX, COLUMNS, ZONE_DEAD, ZONE_OPERATIVE, Telemetry

FS_HZ = 200.0
DT_S = 1.0 / FS_HZ


# ---------------------------------------------------------------------------------------
# crossing times


def test_crossing_time_is_exact_on_a_linear_ramp() -> None:
    t = np.arange(200) * DT_S
    y = 1.0 + 2.0 * t  # bar, 2 bar/s
    for level in (1.0013, 1.4, 1.77777, 2.5):
        # linear interpolation of a linear signal: exact up to rounding (1e-12 s)
        assert crossing_time_s(t, y, level) == pytest.approx((level - 1.0) / 2.0, abs=1e-12)
        assert crossing_time_s(t, -y, -level, rising=False) == pytest.approx(
            (level - 1.0) / 2.0, abs=1e-12
        )
    assert math.isnan(crossing_time_s(t, y, 10.0)), "never crossed: NaN"
    assert crossing_time_s(t, y, 0.5) == t[0], "already above at the first sample"
    # first crossing, not the last: a signal that crosses the level twice
    tri = np.concatenate([np.linspace(0, 4, 41), np.linspace(4, 0, 41)[1:]])
    tt = np.arange(len(tri)) * DT_S
    assert crossing_time_s(tt, tri, 2.05) == pytest.approx(20.5 * DT_S, abs=1e-12)


# ---------------------------------------------------------------------------------------
# step metrics


def _first_order(tau_s: float, p0: float, p1: float, t_step_s: float = 0.1, t_end_s: float = 1.0):
    t = np.arange(0.0, t_end_s, DT_S)
    y = np.where(t >= t_step_s, p1 + (p0 - p1) * np.exp(-(t - t_step_s) / tau_s), p0)
    return t, y


@pytest.mark.parametrize(("p0", "p1"), [(0.0, 10.0), (5.0, 10.0), (10.0, 5.0)])
def test_step_metrics_of_a_first_order_response(p0: float, p1: float) -> None:
    tau = 0.02  # 20 ms: a hydraulic lag of the order of T_i
    t, y = _first_order(tau, p0, p1)
    m = step_metrics(t, y, t_step_s=0.1, t_end_s=1.0, p0_bar=p0, p1_bar=p1)
    # 10-90 % of 1 - exp(-t/tau) takes ln(9) tau = 43.9 ms; within 1 % (measured 0.1 %:
    # linear interpolation on an exponential sampled every tau/4)
    assert m.rise_ms == pytest.approx(1e3 * math.log(9) * tau, rel=0.01)
    assert m.overshoot_pct == 0.0, "a first-order response does not overshoot"
    # 2 % band around p1: |p0 - p1| e^{-t/tau} = 0.02 |p1|; settling is reported at the
    # first sample inside the band, so within one sample period above the exact value
    exact_ms = 1e3 * tau * math.log(abs(p0 - p1) / (0.02 * abs(p1)))
    assert exact_ms <= m.settling_ms + 1e-9 <= exact_ms + 1e3 * DT_S + 1e-9
    assert (m.p0_bar, m.p1_bar, m.band_pct) == (p0, p1, 2.0)
    if p0 == 0.0:
        # 0.5 bar of a 10 bar exponential: -tau ln(0.95) = 1.03 ms; the interpolation
        # between the first two samples (0 and 2.2 bar) is off by at most ~0.1 ms
        assert m.reach_ms == pytest.approx(-1e3 * tau * math.log(1 - 0.05), abs=0.15)


def _second_order(zeta: float, f_n_hz: float, p0: float, p1: float, t_step_s: float = 0.1):
    t = np.arange(0.0, 2.0, DT_S)
    wn = 2 * math.pi * f_n_hz
    wd = wn * math.sqrt(1 - zeta**2)
    tt = np.maximum(t - t_step_s, 0.0)
    unit = 1 - np.exp(-zeta * wn * tt) / math.sqrt(1 - zeta**2) * np.sin(wd * tt + math.acos(zeta))
    return t, p0 + (p1 - p0) * np.where(t >= t_step_s, unit, 0.0)


@pytest.mark.parametrize("zeta", [0.2, 0.37, 0.6])
@pytest.mark.parametrize(("p0", "p1"), [(5.0, 10.0), (10.0, 5.0)])
def test_step_metrics_of_an_overshooting_second_order_response(
    zeta: float, p0: float, p1: float
) -> None:
    # 4.4 Hz, zeta = 0.37 is the bare plant around 10 bar (docs/design.md §3: ~40 % overshoot)
    t, y = _second_order(zeta, 4.4, p0, p1)
    m = step_metrics(t, y, t_step_s=0.1, t_end_s=2.0, p0_bar=p0, p1_bar=p1)
    expected = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    # within 0.5 %-points: the sampled peak misses the true one by ~(w_d dt)^2/2 of it
    assert m.overshoot_pct == pytest.approx(expected, abs=0.5)
    assert m.settling_ms > m.rise_ms > 0


def test_step_metrics_rejects_degenerate_windows() -> None:
    t, y = _first_order(0.02, 0.0, 10.0)
    with pytest.raises(ValueError, match="t_end_s"):
        step_metrics(t, y, t_step_s=0.5, t_end_s=0.5, p0_bar=0.0, p1_bar=10.0)
    with pytest.raises(ValueError, match="no step"):
        step_metrics(t, y, t_step_s=0.1, t_end_s=1.0, p0_bar=3.0, p1_bar=3.0)
    # a response that has not settled by the end of the window: settling is NaN
    m = step_metrics(t, y, t_step_s=0.1, t_end_s=0.15, p0_bar=0.0, p1_bar=10.0)
    assert math.isnan(m.settling_ms)


# ---------------------------------------------------------------------------------------
# frequency response


def _first_order_bandwidth_hz(alpha: float, fs_hz: float) -> float:
    """-3 dB point of (1 - alpha) / (1 - alpha z^-1): |1 - alpha e^{-j th}|^2 = 2 (1-alpha)^2."""
    cos_th = (1 + alpha**2 - 2 * (1 - alpha) ** 2) / (2 * alpha)
    return math.acos(cos_th) * fs_hz / (2 * math.pi)


def _h(alpha: float, f_hz: np.ndarray) -> np.ndarray:
    z = np.exp(2j * np.pi * f_hz / FS_HZ)
    return (1 - alpha) / (1 - alpha / z)


def test_frequency_response_of_a_first_order_filter_on_white_noise() -> None:
    alpha = math.exp(-2 * math.pi * 15.0 / FS_HZ)  # ~15 Hz, the racing bandwidth spec
    expected_bw = _first_order_bandwidth_hz(alpha, FS_HZ)
    u = np.random.default_rng(0).standard_normal(int(120 * FS_HZ))  # 2 minutes
    y = signal.lfilter([1 - alpha], [1, -alpha], u)
    fr = frequency_response(u, y, fs_hz=FS_HZ, f_min_hz=0.5, f_max_hz=60.0)
    # noiseless output: Welch's H1 estimate is biased only by the filter's memory
    # leaking across 2 s segments (tau ~ 10 ms): within 5 % (measured below 1 %)
    assert fr.bandwidth_hz() == pytest.approx(expected_bw, rel=0.05)
    np.testing.assert_allclose(fr.magnitude_db, 20 * np.log10(np.abs(_h(alpha, fr.f_hz))),
                               atol=0.2)
    # phase: a causal lag, -45 deg near the corner; the sign convention of T_yx matters
    np.testing.assert_allclose(fr.phase_deg, np.degrees(np.angle(_h(alpha, fr.f_hz))), atol=2.0)
    assert np.all(fr.coherence > 0.99)
    assert fr.peak_db() < 0.05, "a first-order filter has no resonance"
    assert fr.f_hz.min() >= 0.5 and fr.f_hz.max() <= 60.0


def test_frequency_response_of_a_pure_delay() -> None:
    u = np.random.default_rng(1).standard_normal(int(60 * FS_HZ))
    y = np.concatenate([[0.0, 0.0], u[:-2]])  # two samples: 10 ms
    fr = frequency_response(u, y, fs_hz=FS_HZ, f_min_hz=1.0, f_max_hz=40.0)
    np.testing.assert_allclose(fr.magnitude_db, 0.0, atol=0.1)
    np.testing.assert_allclose(fr.phase_deg, -360.0 * fr.f_hz * 2 * DT_S, atol=1.0)
    assert math.isnan(fr.bandwidth_hz()), "an all-pass never drops 3 dB"


def test_frequency_response_of_a_periodic_multisine() -> None:
    alpha = math.exp(-2 * math.pi * 15.0 / FS_HZ)
    period_s = 2.0
    n_per = int(period_s * FS_HZ)
    lines = np.arange(1, 81)  # 0.5 .. 40 Hz every 0.5 Hz (docs/design.md §4.5 sweep: 1-40 Hz)
    phases = np.random.default_rng(2).uniform(0, 2 * np.pi, len(lines))  # random phases
    k = np.arange(n_per * 11)
    u = np.sum(np.cos(2 * np.pi * np.outer(k, lines) / n_per + phases), axis=1)
    y = signal.lfilter([1 - alpha], [1, -alpha], u)
    u, y = u[n_per:], y[n_per:]  # drop the transient period: steady state
    fr = frequency_response(u, y, fs_hz=FS_HZ, f_min_hz=0.5, f_max_hz=40.0,
                            segment_s=period_s, periodic=True)
    np.testing.assert_allclose(fr.f_hz, lines * 0.5)
    # whole periods, boxcar window: exact at the excited lines (filter decay over one
    # period alpha^400 ~ 0), so 1e-9 relative
    np.testing.assert_allclose(fr.gain, _h(alpha, fr.f_hz), rtol=1e-9)
    # the bandwidth interpolates in dB between 0.5 Hz lines: within 5 % (measured ~0.1 %)
    assert fr.bandwidth_hz() == pytest.approx(_first_order_bandwidth_hz(alpha, FS_HZ), rel=0.05)


def test_frequency_response_validates_its_arguments() -> None:
    u = np.zeros(1000)
    with pytest.raises(ValueError, match="fs_hz"):
        frequency_response(u, u, fs_hz=float("nan"), f_min_hz=1, f_max_hz=10)
    with pytest.raises(ValueError, match="band"):
        frequency_response(u, u, fs_hz=FS_HZ, f_min_hz=10, f_max_hz=150)
    with pytest.raises(ValueError, match="segment"):
        frequency_response(u[:100], u[:100], fs_hz=FS_HZ, f_min_hz=1, f_max_hz=10)


# ---------------------------------------------------------------------------------------
# braking events


def _telemetry(p_ref: np.ndarray, p: np.ndarray, event: np.ndarray) -> Telemetry:
    n = len(p_ref)
    data = np.zeros((n, len(COLUMNS)))
    data[:, COLUMN_INDEX["t_s"]] = np.arange(n) * DT_S
    data[:, COLUMN_INDEX["p_ref_bar"]] = p_ref
    data[:, COLUMN_INDEX["p_bar"]] = p
    data[:, COLUMN_INDEX["event"]] = event
    data[:, COLUMN_INDEX["zone"]] = np.where(event >= 0, ZONE_OPERATIVE, ZONE_DEAD)
    data[:, COLUMN_INDEX["a_true_bar_per_mm2"]] = 2.0
    data[:, COLUMN_INDEX["b_true_bar_per_mm"]] = 2.0
    data[:, COLUMN_INDEX["a_hat_bar_per_mm2"]] = 2.2
    data[:, COLUMN_INDEX["b_hat_bar_per_mm"]] = 1.9
    return Telemetry(data)


def _trapezoid(n: int, rise: int, peak: float) -> np.ndarray:
    """0 -> peak in `rise` ticks, hold, back to 0 in `rise` ticks (piecewise linear, so
    interpolated crossings are exact)."""
    up = np.linspace(0.0, peak, rise + 1)[1:]
    return np.concatenate([up, np.full(n - 2 * rise, peak), up[::-1]])


def test_braking_event_kpis_on_synthetic_telemetry() -> None:
    gap = np.zeros(40)
    shift = 4  # 20 ms
    # event 0: the measurement is the reference delayed by a pure 20 ms shift
    ref0 = _trapezoid(120, 20, 10.0)
    meas0 = np.concatenate([np.zeros(shift), ref0[:-shift]])
    # event 1: the measurement is the reference plus 0.3 bar: MSE 0.09, 3 % overshoot
    ref1 = _trapezoid(100, 10, 10.0)
    meas1 = ref1 + 0.3
    # event 2: a light touch that never builds 0.5 bar
    ref2 = _trapezoid(30, 5, 0.4)
    meas2 = 0.5 * ref2
    # event 3: perfect tracking of a ramp that starts at 0.2 bar, 0.4 bar per tick
    ref3 = np.concatenate([np.linspace(0.2, 4.2, 11), np.full(20, 4.2)])
    meas3 = ref3.copy()
    p_ref = np.concatenate([gap, ref0, gap, ref1, gap, ref2, gap, ref3, gap])
    p = np.concatenate([gap, meas0, gap, meas1, gap, meas2, gap, meas3, gap])
    event = np.concatenate([gap - 1, np.zeros(120), gap - 1, np.ones(100), gap - 1,
                            np.full(30, 2.0), gap - 1, np.full(31, 3.0), gap - 1])
    events = braking_events(_telemetry(p_ref, p, event))
    assert [e.event for e in events] == [0, 1, 2, 3]
    e0, e1, e2, e3 = events

    # boundaries: first tick of the event to one tick after its last
    assert e0.t_start_s == pytest.approx(40 * DT_S)
    assert e0.t_end_s == pytest.approx(160 * DT_S)
    assert e0.peak_p_ref_bar == 10.0
    # a pure shift of a piecewise-linear signal: the least-squares shift is 20 ms,
    # within one sample (brief: "delay of a pure shift within one sample")
    assert e0.delay_ms == pytest.approx(1e3 * shift * DT_S, abs=1e3 * DT_S)
    # the ramp (0.5 bar per tick) requests 0.5 bar in the event's first tick; the
    # measurement shows it `shift` ticks later: 20 ms, exact for a piecewise-linear signal
    assert e0.dead_zone_crossing_ms == pytest.approx(1e3 * shift * DT_S, abs=1e-9)
    assert e0.overshoot_pct == 0.0
    assert e0.mse_bar2 == pytest.approx(np.mean((ref0 - meas0) ** 2), rel=1e-12)

    # a constant 0.3 bar offset: MSE = 0.3^2, overshoot 0.3/10 = 3 %
    assert e1.mse_bar2 == pytest.approx(0.09, rel=1e-12)
    assert e1.overshoot_pct == pytest.approx(3.0, rel=1e-12)
    assert e1.delay_ms == pytest.approx(0.0, abs=1e3 * DT_S)
    # 1.3 bar measured in the event's first tick: crossed at once
    assert e1.dead_zone_crossing_ms == 0.0

    assert math.isnan(e2.dead_zone_crossing_ms), "0.5 bar never reached: NaN"
    assert e2.peak_p_ref_bar == pytest.approx(0.4)
    assert DEAD_ZONE_CROSSED_BAR == 0.5

    # 0.2 -> 0.6 bar over the first tick: 0.5 bar at 0.75 tick = 3.75 ms (interpolated)
    assert e3.dead_zone_crossing_ms == pytest.approx(0.75 * 1e3 * DT_S, abs=1e-9)
    assert e3.mse_bar2 == 0.0 and e3.overshoot_pct == 0.0
    assert e3.delay_ms == pytest.approx(0.0, abs=1e-9)

    record = e1.as_dict()
    assert set(record) == {"event", "t_start_s", "t_end_s", "peak_p_ref_bar", "mse_bar2",
                           "dead_zone_crossing_ms", "overshoot_pct", "delay_ms"}


def test_braking_events_of_a_run_without_events() -> None:
    n = 50
    assert braking_events(_telemetry(np.zeros(n), np.zeros(n), np.full(n, -1.0))) == []
    assert braking_events(_telemetry(np.zeros(1), np.zeros(1), np.zeros(1))) == []


def test_estimation_error_pct() -> None:
    n = 10
    err = estimation_error_pct(_telemetry(np.zeros(n), np.zeros(n), np.full(n, -1.0)))
    np.testing.assert_allclose(err["a_err_pct"], 10.0, rtol=1e-12)  # 2.2 against 2
    np.testing.assert_allclose(err["b_err_pct"], -5.0, rtol=1e-12)  # 1.9 against 2


# ---------------------------------------------------------------------------------------
# coherence-gated bandwidth


def _multisine_record(b: np.ndarray, a: np.ndarray, *, noise_rms: float = 0.0,
                      seed: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Ten steady periods (2 s) of a 1-40 Hz multisine through the filter ``b/a``, the
    output with white noise of ``noise_rms`` (the sweep scenario's layout)."""
    n_per = int(2.0 * FS_HZ)
    lines = np.arange(2, 81)  # 1 .. 40 Hz every 0.5 Hz
    phases = np.random.default_rng(seed).uniform(0, 2 * np.pi, len(lines))
    k = np.arange(n_per * 11)
    u = np.sum(np.cos(2 * np.pi * np.outer(k, lines) / n_per + phases), axis=1)
    u *= 0.5 / np.max(np.abs(u))  # +-0.5 bar, as the sweep
    y = signal.lfilter(b, a, u) + noise_rms * np.random.default_rng(seed + 1).standard_normal(
        u.size)
    return u[n_per:], y[n_per:]


def _resonant(f_n_hz: float, zeta: float) -> tuple[np.ndarray, np.ndarray]:
    """A unit-DC-gain second-order low-pass, discretised (bilinear, prewarped at f_n)."""
    wn = 2 * math.pi * f_n_hz
    return signal.bilinear([wn**2], [1, 2 * zeta * wn, wn**2], fs=FS_HZ)


def test_coherent_bandwidth_of_a_clean_resonant_loop_is_its_bandwidth() -> None:
    b, a = _resonant(25.0, 0.5)
    u, y = _multisine_record(b, a)
    fr = frequency_response(u, y, fs_hz=FS_HZ, f_min_hz=1.0, f_max_hz=40.0, segment_s=2.0,
                            periodic=True)
    c = fr.coherent()
    assert c.status == "measured"
    assert c.coherent_to_hz == 40.0, "noise-free and linear: coherent everywhere"
    # the same numbers as the ungated estimate, and those of the filter itself: the
    # -3 dB point from its exact response on a 0.01 Hz grid (within 1 %: the estimate
    # interpolates between 0.5 Hz lines)
    assert c.bandwidth_hz == fr.bandwidth_hz()
    f = np.linspace(1.0, 40.0, 3901)
    _, h = signal.freqz(b, a, worN=f, fs=FS_HZ)
    mag = 20 * np.log10(np.abs(h))
    exact = f[np.argmax(mag - mag[0] <= -3.0)]
    assert c.bandwidth_hz == pytest.approx(exact, rel=0.01)
    # zeta = 0.5: peak 1.25 dB at f_n sqrt(1 - 2 zeta^2); the 0.5 Hz lines catch it to 0.05 dB
    assert c.peak_db == pytest.approx(float(np.max(mag - mag[0])), abs=0.05)


def test_noise_that_drowns_the_response_leaves_no_coherent_bandwidth() -> None:
    b, a = _resonant(25.0, 0.5)
    # output noise of 0.3 bar RMS against a 0.5 bar multisine of 79 lines (each line
    # ~0.06 bar, so the per-line signal-to-noise ratio is well under 1 over 10 periods)
    u, y = _multisine_record(b, a, noise_rms=0.3)
    fr = frequency_response(u, y, fs_hz=FS_HZ, f_min_hz=1.0, f_max_hz=40.0, segment_s=2.0,
                            periodic=True)
    c = fr.coherent()
    assert c.status == "no coherent bandwidth"
    assert math.isnan(c.bandwidth_hz)
    # the coherence fails before the loop rolls off (here at the first line: NaN)
    assert not c.coherent_to_hz >= 20.0
    assert np.median(fr.coherence) < 0.8


def test_mild_noise_keeps_the_bandwidth_and_a_wide_loop_is_above_the_band() -> None:
    b, a = _resonant(25.0, 0.5)
    clean = frequency_response(*_multisine_record(b, a), fs_hz=FS_HZ, f_min_hz=1.0,
                               f_max_hz=40.0, segment_s=2.0, periodic=True).coherent()
    # 0.002 bar RMS: per-line SNR ~ 30 dB, coherence > 0.99 up to the bandwidth
    noisy = frequency_response(*_multisine_record(b, a, noise_rms=0.002), fs_hz=FS_HZ,
                               f_min_hz=1.0, f_max_hz=40.0, segment_s=2.0,
                               periodic=True).coherent()
    assert noisy.status == "measured"
    assert noisy.bandwidth_hz == pytest.approx(clean.bandwidth_hz, rel=0.02)
    wide_b, wide_a = _resonant(90.0, 0.7)  # -3 dB far above 40 Hz
    wide = frequency_response(*_multisine_record(wide_b, wide_a), fs_hz=FS_HZ, f_min_hz=1.0,
                              f_max_hz=40.0, segment_s=2.0, periodic=True).coherent()
    assert wide.status == "above the band" and math.isnan(wide.bandwidth_hz)
    assert wide.coherent_to_hz == 40.0
    wide_fr = frequency_response(*_multisine_record(wide_b, wide_a), fs_hz=FS_HZ,
                                 f_min_hz=1.0, f_max_hz=40.0, segment_s=2.0, periodic=True)
    with pytest.raises(ValueError, match="min_coherence"):
        wide_fr.coherent(min_coherence=1.5)
