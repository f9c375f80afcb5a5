"""Performance figures of a run: step metrics, frequency response and bandwidth (also
gated by the coherence, :meth:`FrequencyResponse.coherent`), per-braking-event KPIs and
estimation error.

Crossing times are linearly interpolated between telemetry samples (5 ms apart), so
they resolve well below the sample period.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from bbw.core.event_kpis import EVENT_KPI_COLUMNS, event_kpis
from bbw.core.telemetry import BrakingEvent, Telemetry

__all__ = [
    "ABOVE_BAND",
    "MAX_DELAY_MS",
    "MIN_COHERENCE",
    "NO_COHERENT_BANDWIDTH",
    "CoherentBandwidth",
    "FrequencyResponse",
    "StepMetrics",
    "braking_events",
    "crossing_time_s",
    "estimation_error_pct",
    "frequency_response",
    "step_metrics",
]

#: Pressure that counts as "the dead zone is crossed", bar.
DEAD_ZONE_CROSSED_BAR = 0.5


def crossing_time_s(t_s: np.ndarray, y: np.ndarray, level: float, *, rising: bool = True) -> float:
    """First time ``y`` crosses ``level`` (linear interpolation); NaN if it never does."""
    hit = y >= level if rising else y <= level
    if not hit.any():
        return float("nan")
    k = int(np.argmax(hit))
    if k == 0:
        return float(t_s[0])
    y0, y1 = y[k - 1], y[k]
    frac = (level - y0) / (y1 - y0) if y1 != y0 else 0.0
    return float(t_s[k - 1] + frac * (t_s[k] - t_s[k - 1]))


@dataclass(frozen=True)
class StepMetrics:
    """Response to one step of the reference from ``p0_bar`` to ``p1_bar``.

    Attributes
    ----------
    rise_ms : float
        10-90 % rise (or fall) time of the step, ms.
    overshoot_pct : float
        Largest excursion beyond ``p1_bar``, in per cent of the step size (0 if none).
    settling_ms : float
        Time after the step from which the response stays within
        ``band_pct`` per cent of ``p1_bar``, ms.
    reach_ms : float
        Time from the step until the response first reaches ``reach_bar``, ms.
    """

    p0_bar: float
    p1_bar: float
    rise_ms: float
    overshoot_pct: float
    settling_ms: float
    reach_ms: float
    band_pct: float

    def as_dict(self) -> dict[str, float]:
        """The metrics as a plain dict."""
        return asdict(self)


def step_metrics(
    t_s: np.ndarray,
    p_bar: np.ndarray,
    *,
    t_step_s: float,
    t_end_s: float,
    p0_bar: float,
    p1_bar: float,
    band_pct: float = 2.0,
    reach_bar: float = DEAD_ZONE_CROSSED_BAR,
) -> StepMetrics:
    """Step metrics of the measured pressure over ``[t_step_s, t_end_s)``."""
    if not (t_end_s > t_step_s):
        raise ValueError(f"t_end_s={t_end_s} must be after t_step_s={t_step_s}")
    if p1_bar == p0_bar:
        raise ValueError(f"p0_bar={p0_bar} and p1_bar={p1_bar} make no step")
    m = (t_s >= t_step_s) & (t_s < t_end_s)
    t = t_s[m] - t_step_s
    y = p_bar[m]
    rising = p1_bar > p0_bar
    span = p1_bar - p0_bar
    t10 = crossing_time_s(t, y, p0_bar + 0.1 * span, rising=rising)
    t90 = crossing_time_s(t, y, p0_bar + 0.9 * span, rising=rising)
    excess = (y.max() - p1_bar) if rising else (p1_bar - y.min())
    outside = np.abs(y - p1_bar) > band_pct / 100 * abs(p1_bar)
    last_out = int(np.flatnonzero(outside)[-1]) if outside.any() else -1
    # NaN when the response is still outside the band at the end of the window
    settling = float(t[last_out + 1]) if last_out + 1 < len(t) else float("nan")
    if last_out < 0:
        settling = 0.0
    return StepMetrics(
        p0_bar=p0_bar,
        p1_bar=p1_bar,
        rise_ms=1e3 * (t90 - t10),
        overshoot_pct=max(0.0, 100 * excess / abs(span)),
        settling_ms=1e3 * settling,
        reach_ms=1e3 * crossing_time_s(t, y, reach_bar, rising=True),
        band_pct=band_pct,
    )


#: Coherence below which a frequency-response estimate is not used.
MIN_COHERENCE = 0.8
#: ``CoherentBandwidth.status`` when the coherence fails before the -3 dB crossing.
NO_COHERENT_BANDWIDTH = "no coherent bandwidth"
#: ``CoherentBandwidth.status`` when the response is coherent over the whole band and
#: never drops 3 dB in it: the bandwidth is above the band.
ABOVE_BAND = "above the band"


@dataclass(frozen=True)
class CoherentBandwidth:
    """Closed-loop bandwidth and resonant peak measured where the coherence holds
    (:meth:`FrequencyResponse.coherent`).

    Attributes
    ----------
    bandwidth_hz : float
        First -3 dB crossing inside the coherent band, Hz; NaN unless ``status`` is
        ``"measured"``.
    peak_db : float
        Largest magnitude over the coherent band above its low-frequency value, dB
        (NaN without a coherent band).
    coherent_to_hz : float
        Highest frequency of the coherent band, Hz (NaN without one).
    status : str
        ``"measured"``, :data:`ABOVE_BAND` or :data:`NO_COHERENT_BANDWIDTH`.
    """

    bandwidth_hz: float
    peak_db: float
    coherent_to_hz: float
    status: str

    def as_dict(self) -> dict[str, float | str]:
        """The record as a plain dict."""
        return asdict(self)


@dataclass(frozen=True)
class FrequencyResponse:
    """Closed-loop frequency response estimated from input/output records.

    ``gain = T_yx / T_xx`` (eq. (10) of the paper) on the frequencies where the input
    carries power.
    """

    f_hz: np.ndarray
    gain: np.ndarray
    coherence: np.ndarray

    @property
    def magnitude_db(self) -> np.ndarray:
        """``20 log10 |G|``, dB."""
        return np.asarray(20 * np.log10(np.abs(self.gain)))

    @property
    def phase_deg(self) -> np.ndarray:
        """Unwrapped phase of ``G``, degrees."""
        return np.asarray(np.degrees(np.unwrap(np.angle(self.gain))))

    def bandwidth_hz(self, *, drop_db: float = 3.0) -> float:
        """First frequency where the magnitude falls ``drop_db`` below its
        low-frequency value (interpolated); NaN if it never does in range."""
        mag = self.magnitude_db - self.magnitude_db[0]
        below = np.flatnonzero(mag <= -drop_db)
        if below.size == 0:
            return float("nan")
        k = int(below[0])
        if k == 0:
            return float(self.f_hz[0])
        f0, f1, m0, m1 = self.f_hz[k - 1], self.f_hz[k], mag[k - 1], mag[k]
        return float(f0 + (-drop_db - m0) / (m1 - m0) * (f1 - f0))

    def peak_db(self) -> float:
        """Largest magnitude above the low-frequency value, dB (resonant peak)."""
        return float(np.max(self.magnitude_db - self.magnitude_db[0]))

    def coherent(self, *, min_coherence: float = MIN_COHERENCE) -> CoherentBandwidth:
        """Bandwidth and resonant peak measured only where the estimate is coherent.

        The coherent band runs from the lowest frequency up to (not including) the
        first whose coherence is below ``min_coherence``. The bandwidth is the first
        ``-3 dB`` crossing (as :meth:`bandwidth_hz`) inside that band, the peak the
        largest magnitude over it. When the coherence fails at the lowest frequency,
        or before the magnitude has dropped 3 dB, the loop is not measured up to its
        bandwidth: the bandwidth is NaN and ``status`` says why.
        """
        if not (0.0 < min_coherence < 1.0):
            raise ValueError(f"min_coherence={min_coherence} must be in (0, 1)")
        bad = np.flatnonzero(self.coherence < min_coherence)
        n = int(bad[0]) if bad.size else self.f_hz.size
        coherent_to = float(self.f_hz[n - 1]) if n else float("nan")
        if n == 0:
            return CoherentBandwidth(float("nan"), float("nan"), coherent_to,
                                     NO_COHERENT_BANDWIDTH)
        band = FrequencyResponse(self.f_hz[:n], self.gain[:n], self.coherence[:n])
        bandwidth = band.bandwidth_hz()
        peak = band.peak_db()
        if math.isfinite(bandwidth):
            return CoherentBandwidth(bandwidth, peak, coherent_to, "measured")
        if n == self.f_hz.size:
            return CoherentBandwidth(bandwidth, peak, coherent_to, ABOVE_BAND)
        return CoherentBandwidth(bandwidth, peak, coherent_to, NO_COHERENT_BANDWIDTH)


def frequency_response(
    u: np.ndarray,
    y: np.ndarray,
    *,
    fs_hz: float,
    f_min_hz: float,
    f_max_hz: float,
    segment_s: float = 2.0,
    periodic: bool = False,
) -> FrequencyResponse:
    """Estimate ``G(j w) = T_yx / T_xx`` with Welch-averaged spectral densities.

    Parameters
    ----------
    u, y : ndarray
        Input and output records (means are removed).
    fs_hz : float
        Sample rate, Hz.
    f_min_hz, f_max_hz : float
        Band to report, Hz.
    segment_s : float
        Welch segment length, s (sets the frequency resolution ``1/segment_s``).
    periodic : bool
        The records are whole periods of a periodic excitation of period
        ``segment_s``: rectangular window, no overlap (no leakage).
    """
    if not (fs_hz > 0):
        raise ValueError(f"fs_hz={fs_hz} must be positive")
    if not (0 < f_min_hz < f_max_hz <= fs_hz / 2):
        raise ValueError(
            f"band [{f_min_hz}, {f_max_hz}] Hz must satisfy 0 < f_min < f_max <= {fs_hz / 2}"
        )
    nperseg = int(round(segment_s * fs_hz))
    if len(u) < nperseg:
        raise ValueError(f"records of {len(u)} samples are shorter than a {nperseg}-sample segment")
    u = u - np.mean(u)
    y = y - np.mean(y)
    opts: dict[str, float | int | str] = {"fs": fs_hz, "nperseg": nperseg}
    if periodic:
        opts.update(window="boxcar", noverlap=0)
    from scipy import signal  # analysis only: a run's KPIs never load scipy.signal

    f, t_xx = signal.welch(u, **opts)
    _, t_yx = signal.csd(u, y, **opts)
    _, coh = signal.coherence(u, y, **opts)
    band = (f >= f_min_hz) & (f <= f_max_hz) & (t_xx > 1e-6 * t_xx.max())
    return FrequencyResponse(f_hz=f[band], gain=t_yx[band] / t_xx[band], coherence=coh[band])


#: Largest delay :func:`braking_events` searches, ms.
MAX_DELAY_MS = 100.0


def braking_events(telemetry: Telemetry) -> list[BrakingEvent]:
    """KPIs of every braking event in a run (see :class:`bbw.core.telemetry.BrakingEvent`).

    An event is every tick whose ``event`` column holds its index, in time order. Its
    delay is the shift of ``p_bar`` behind ``p_ref_bar``, up to :data:`MAX_DELAY_MS`,
    minimising their mean squared difference over the event (parabolic refinement
    between ticks; NaN for an event of fewer than 3 ticks). The figures are computed in
    one compiled pass (:func:`bbw.core.event_kpis.event_kpis`), identical to the NumPy
    definition.

    Parameters
    ----------
    telemetry : Telemetry
        A run's telemetry; its ``event`` column numbers the events (negative: none).

    Returns
    -------
    list of BrakingEvent
        One per event index, in index order; empty for a run of fewer than 2 ticks or
        without an event.
    """
    t = telemetry["t_s"]
    if len(t) < 2:
        return []
    dt = float(t[1] - t[0])
    event = telemetry["event"]
    ticks = np.flatnonzero(event >= 0)
    if len(ticks) == 0:
        return []
    index = event[ticks].astype(np.int64)
    order = np.argsort(index, kind="stable")  # each event's ticks, in time order
    ticks, index = ticks[order], index[order]
    bounds = np.concatenate([[0], np.flatnonzero(np.diff(index)) + 1, [len(ticks)]])
    kpis = event_kpis(
        np.ascontiguousarray(t[ticks]), np.ascontiguousarray(telemetry["p_ref_bar"][ticks]),
        np.ascontiguousarray(telemetry["p_bar"][ticks]), bounds, dt, DEAD_ZONE_CROSSED_BAR,
        int(MAX_DELAY_MS / 1e3 / dt),
    )
    t_start_s = t[ticks[bounds[:-1]]]
    t_end_s = t[ticks[bounds[1:] - 1]] + dt
    return [
        BrakingEvent(event=idx, t_start_s=t0, t_end_s=t1,
                     **dict(zip(EVENT_KPI_COLUMNS, row, strict=True)))
        for idx, t0, t1, row in zip(index[bounds[:-1]].tolist(), t_start_s.tolist(),
                                    t_end_s.tolist(), kpis.tolist(), strict=True)
    ]


def estimation_error_pct(telemetry: Telemetry) -> dict[str, np.ndarray]:
    """Per-tick relative error of the estimates against the plant's map, per cent."""
    return {
        "a_err_pct": 100 * (telemetry["a_hat_bar_per_mm2"] / telemetry["a_true_bar_per_mm2"] - 1),
        "b_err_pct": 100 * (telemetry["b_hat_bar_per_mm"] / telemetry["b_true_bar_per_mm"] - 1),
    }
