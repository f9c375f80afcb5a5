"""Identification of the actuator from records (paper Sections III-IV).

- :func:`fit_quasi_static_map`: from a slow current ramp up and down (Fig. 2), the two
  branches, their average at equal pressure, ``x_dz, a, b`` of eq. (11) (nonlinear least
  squares on the average curve) and the hysteresis width (the branches' horizontal gap);
- :func:`estimate_frf`: ``G(jw) = T_yx / T_xx`` of eq. (10) with Welch spectra
  (:func:`bbw.core.metrics.frequency_response`), optionally at the excited lines only;
- :func:`fit_damping`: gray-box ``K_damp`` and mass from current -> position responses
  at several working points, eq. (4) with the a-priori force constant, spring and area
  and the measured hydraulic lag in the pressure force;
- :func:`fit_hammerstein`: reference-position -> pressure responses as the map's slope
  times ``1 / (T_i s + 1)`` (eq. (12)), per working point and jointly.

The design step that turns the identified models into the loops' figures is
:mod:`bbw.core.analysis.design`.

Records are in the telemetry's units (mm, bar, A, s); results carry units in their
field names and convert to plain dicts with ``as_dict()``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bbw.core.errors import CoreError
from bbw.core.metrics import FrequencyResponse, frequency_response
from bbw.core.params import PlantParams

__all__ = [
    "AsDict", "DampingFit", "HammersteinFit", "IdentificationError", "MapFit", "WorkingPointFrf",
    "estimate_frf", "fit_damping", "fit_hammerstein", "fit_quasi_static_map",
    "frf_spread_db", "position_response_model",
]


class IdentificationError(CoreError, ValueError):
    """A record that cannot give the requested model (too short, no excitation, ...)."""


class AsDict:
    """A dataclass record that converts to a plain dict."""

    def as_dict(self) -> dict[str, object]:
        """The fields as a plain dict (tuples as lists)."""
        out = dataclasses.asdict(self)  # type: ignore[call-overload]
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}


def _finite_array(name: str, values: np.ndarray | Sequence[float]) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.ndim != 1:
        raise IdentificationError(f"{name} must be one-dimensional, got shape {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise IdentificationError(f"{name}[{k}]={arr[k]} is not finite")
    return arr


def _moving_average(values: np.ndarray, width: int) -> np.ndarray:
    padded = np.pad(values, (width // 2, width - 1 - width // 2), mode="edge")
    return np.convolve(padded, np.ones(width) / width, mode="valid")


def _rms(parts: list[np.ndarray]) -> float:
    return float(np.sqrt(np.mean(np.concatenate(parts) ** 2)))


def _log_misfit(model: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """Log-magnitude and phase of ``model / measured``, stacked."""
    ratio = model / measured
    return np.concatenate([np.log(np.abs(ratio)), np.angle(ratio)])


def _misfit_db_deg(ratios: list[np.ndarray]) -> tuple[float, float]:
    return (_rms([20 * np.log10(np.abs(r)) for r in ratios]),
            _rms([np.degrees(np.angle(r)) for r in ratios]))


# --- (1) quasi-static map ----------------------------------------------------------------


@dataclass(frozen=True)
class MapFit:
    """The quasi-static map from a current ramp: eq. (11) on the average curve,
    ``p = a (x - x_dz)^2 + b (x - x_dz)``; the mean (and std over the levels) of the
    horizontal gap between the branches (full width: a play of half-width ``h`` gives
    ``2 h``); the fit's RMS pressure residual; the levels and the branches there."""

    x_dz_mm: float
    a_bar_per_mm2: float
    b_bar_per_mm: float
    hysteresis_width_mm: float
    hysteresis_width_std_mm: float
    rms_residual_bar: float
    levels_p_bar: np.ndarray
    x_up_mm: np.ndarray
    x_down_mm: np.ndarray
    x_avg_mm: np.ndarray

    @property
    def play_half_width_mm(self) -> float:
        """Half the hysteresis width: comparable with ``plant.hysteresis_mm``, mm."""
        return 0.5 * self.hysteresis_width_mm

    def slope_bar_per_mm(self, x_mm: np.ndarray | float) -> np.ndarray:
        """``dp/dx = 2 a (x - x_dz) + b`` of the fitted map (``b`` in the dead zone)."""
        return 2 * self.a_bar_per_mm2 * np.maximum(np.asarray(x_mm) - self.x_dz_mm, 0.0) \
            + self.b_bar_per_mm

    def as_dict(self, *, curves: bool = True) -> dict[str, object]:
        """Scalars, plus the branch curves as lists if ``curves``."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["play_half_width_mm"] = self.play_half_width_mm
        for key in ("levels_p_bar", "x_up_mm", "x_down_mm", "x_avg_mm"):
            value = out.pop(key)
            if curves:
                out[key] = value.tolist()
        return out


def _branch_positions(p: np.ndarray, x: np.ndarray, levels: np.ndarray, half: float) -> np.ndarray:
    """A branch's position at each level: local linear regression of x on p within
    ``half`` bar, never down to the dead zone's zero (NaN with fewer than 5 samples)."""
    out = np.full(levels.shape, np.nan)
    for j, level in enumerate(levels):
        m = np.abs(p - level) <= min(half, 0.5 * level)
        if np.count_nonzero(m) >= 5:
            dp = p[m] - level
            out[j] = np.polyfit(dp, x[m], 1)[1] if np.ptp(dp) > 0 else np.mean(x[m])
    return out


def fit_quasi_static_map(
    x_mm: np.ndarray,
    p_bar: np.ndarray,
    i_a: np.ndarray | None = None,
    *,
    n_levels: int = 30,
    p_min_bar: float = 0.5,
    p_max_fraction: float = 0.9,
) -> MapFit:
    """Fit eq. (11) and the hysteresis width to a current ramp up and down (Fig. 2).

    The record is split at the peak of the smoothed current ``i_a`` (of ``x_mm`` if no
    current is given). At ``n_levels`` pressures from ``p_min_bar`` (keep it above the
    sensor noise) to ``p_max_fraction`` of the lower branch maximum (the top, where the
    play is taken up, is left out) each branch's position comes from a local linear
    regression (robust to noise); ``x_dz, a, b`` minimise eq. (11)'s pressure residual
    on the average curve. :class:`IdentificationError` for a record that is too short,
    not finite, not a ramp up and down, or too low.
    """
    from scipy import optimize

    x, p = _finite_array("x_mm", x_mm), _finite_array("p_bar", p_bar)
    if len(x) != len(p):
        raise IdentificationError(f"x_mm has {len(x)} samples; p_bar has {len(p)}")
    if len(x) < 100:
        raise IdentificationError(f"a ramp record needs >= 100 samples, got {len(x)}")
    if not (n_levels >= 5 and 0 < p_max_fraction <= 1):
        raise IdentificationError(
            f"n_levels={n_levels} must be >= 5 and p_max_fraction={p_max_fraction} in (0, 1]")
    driver = x
    if i_a is not None:
        driver = _finite_array("i_a", i_a)
        if len(driver) != len(x):
            raise IdentificationError(f"i_a has {len(driver)} samples; x_mm has {len(x)}")
    k_peak = int(np.argmax(_moving_average(driver, max(len(x) // 100, 1))))
    if k_peak < 20 or k_peak > len(x) - 20:
        raise IdentificationError(
            f"the record is not a ramp up and down: its peak is at sample {k_peak} of {len(x)}")
    up, down = slice(0, k_peak + 1), slice(k_peak, len(x))
    p_top = min(float(np.max(p[up])), float(np.max(p[down])))
    if not (p_max_fraction * p_top > p_min_bar):
        raise IdentificationError(
            f"the ramp reaches {p_top:.3g} bar on both branches; the fit needs more than "
            f"{p_min_bar / p_max_fraction:.3g} bar")
    levels = np.linspace(p_min_bar, p_max_fraction * p_top, n_levels)
    half = 0.5 * (levels[1] - levels[0])
    x_up = _branch_positions(p[up], x[up], levels, half)
    x_down = _branch_positions(p[down], x[down], levels, half)
    ok = np.isfinite(x_up) & np.isfinite(x_down)
    if np.count_nonzero(ok) < 5:
        raise IdentificationError(
            f"only {np.count_nonzero(ok)} pressure levels are crossed by both branches")
    levels, x_up, x_down = levels[ok], x_up[ok], x_down[ok]
    x_avg = 0.5 * (x_up + x_down)

    def residual(theta: np.ndarray) -> np.ndarray:
        d = np.maximum(x_avg - theta[0], 0.0)
        return np.asarray(theta[1] * d**2 + theta[2] * d - levels)

    # start: a quadratic through the average curve, its root below the data as x_dz
    roots = np.roots(np.polyfit(x_avg, levels, 2))
    below = roots[np.isreal(roots)].real
    below = below[below < x_avg.min()]
    x_dz0 = float(below.max()) if below.size else float(x_avg.min()) - 0.1
    d0 = x_avg - x_dz0
    a0, b0 = np.linalg.lstsq(np.column_stack([d0**2, d0]), levels, rcond=None)[0]
    theta0 = np.array([x_dz0, max(a0, 1e-3), max(b0, 1e-3)])
    sol = optimize.least_squares(
        residual, theta0, bounds=([-np.inf, 0.0, 0.0], [x_avg.min(), np.inf, np.inf]),
        x_scale=np.array([1.0, max(theta0[1], 0.1), max(theta0[2], 0.1)]))
    gap = x_up - x_down
    return MapFit(
        x_dz_mm=float(sol.x[0]), a_bar_per_mm2=float(sol.x[1]), b_bar_per_mm=float(sol.x[2]),
        hysteresis_width_mm=float(np.mean(gap)), hysteresis_width_std_mm=float(np.std(gap)),
        rms_residual_bar=float(np.sqrt(np.mean(sol.fun**2))),
        levels_p_bar=levels, x_up_mm=x_up, x_down_mm=x_down, x_avg_mm=x_avg)


# --- (2) frequency responses -------------------------------------------------------------


@dataclass(frozen=True)
class WorkingPointFrf:
    """A frequency response (``T_yx / T_xx`` in ``gain_unit``, e.g. ``"mm/A"``) measured
    around ``working_point_mm``."""

    working_point_mm: float
    response: FrequencyResponse
    gain_unit: str

    @property
    def f_hz(self) -> np.ndarray:
        return self.response.f_hz

    @property
    def gain(self) -> np.ndarray:
        return self.response.gain

    def as_dict(self) -> dict[str, object]:
        r = self.response
        return {"working_point_mm": self.working_point_mm, "gain_unit": self.gain_unit,
                "f_hz": r.f_hz.tolist(), "magnitude_db": r.magnitude_db.tolist(),
                "phase_deg": r.phase_deg.tolist(), "coherence": r.coherence.tolist()}


def estimate_frf(
    u: np.ndarray,
    y: np.ndarray,
    *,
    fs_hz: float,
    f_min_hz: float,
    f_max_hz: float,
    segment_s: float = 1.0,
    lines_hz: np.ndarray | None = None,
    periodic: bool = False,
    min_coherence: float = 0.0,
) -> FrequencyResponse:
    """``G(j w) = T_yx(j w) / T_xx(j w)``, eq. (10), Welch-averaged over ``segment_s``
    (the period of a periodic excitation with ``periodic``: rectangular window, no
    overlap), in ``[f_min_hz, f_max_hz]``; only at ``lines_hz`` (the excited lines) if
    given, and where the coherence reaches ``min_coherence``."""
    u, y = _finite_array("u", u), _finite_array("y", y)
    if len(u) != len(y):
        raise IdentificationError(f"input has {len(u)} samples; output has {len(y)}")
    try:
        fr = frequency_response(u, y, fs_hz=fs_hz, f_min_hz=f_min_hz, f_max_hz=f_max_hz,
                                segment_s=segment_s, periodic=periodic)
    except ValueError as exc:
        raise IdentificationError(str(exc)) from exc
    keep = fr.coherence >= min_coherence
    if lines_hz is not None:
        near = np.min(np.abs(fr.f_hz[:, None] - np.asarray(lines_hz)[None, :]), axis=1)
        keep &= near < 0.25 / segment_s
    if np.count_nonzero(keep) < 2:
        raise IdentificationError(
            f"fewer than 2 frequencies in [{f_min_hz:.3g}, {f_max_hz:.3g}] Hz carry the "
            "excitation")
    return FrequencyResponse(f_hz=fr.f_hz[keep], gain=fr.gain[keep], coherence=fr.coherence[keep])


def frf_spread_db(
    frfs: Sequence[WorkingPointFrf], f_min_hz: float, f_max_hz: float
) -> tuple[float, float]:
    """``(spread_db, f_hz)``: the largest ``max - min`` of ``|G|`` (dB) across the
    responses at the first one's frequencies in the band (the others interpolated), and
    where it occurs; NaN if the band holds no frequency."""
    if len(frfs) < 2:
        raise IdentificationError("a spread needs at least 2 responses")
    f = frfs[0].f_hz
    f = f[(f >= f_min_hz) & (f <= f_max_hz)]
    if f.size == 0:
        return float("nan"), float("nan")
    mags = np.array([np.interp(f, r.f_hz, r.response.magnitude_db) for r in frfs])
    spread = mags.max(axis=0) - mags.min(axis=0)
    k = int(np.argmax(spread))
    return float(spread[k]), float(f[k])


def _in_band(frfs: Sequence[WorkingPointFrf], f_min_hz: float, f_max_hz: float,
             n_min: int, scale: float = 1.0) -> list[tuple[np.ndarray, np.ndarray]]:
    if not frfs:
        raise IdentificationError("no frequency responses to fit")
    if not (0 < f_min_hz < f_max_hz):
        raise IdentificationError(f"band [{f_min_hz}, {f_max_hz}] Hz is empty")
    data = []
    for r in frfs:
        m = (r.f_hz >= f_min_hz) & (r.f_hz <= f_max_hz)
        if np.count_nonzero(m) < n_min:
            raise IdentificationError(
                f"the response at {r.working_point_mm:g} mm has fewer than {n_min} "
                f"frequencies in [{f_min_hz:g}, {f_max_hz:g}] Hz")
        data.append((r.f_hz[m], r.gain[m] * scale))
    return data


# --- (3) gray-box K_damp -----------------------------------------------------------------


@dataclass(frozen=True)
class DampingFit(AsDict):
    """``K_damp`` and the equivalent mass (shared) and the map slope ``p'`` at each
    working point fitted with eq. (4) (``lag_s``: the hydraulic lag in the model, 0 for
    eq. (4) as printed), over ``[f_min_hz, f_max_hz]``, with the RMS misfit in magnitude
    and phase. ``force_per_amp_n_per_a`` is the a-priori ``Q_eq`` they are scaled by."""

    damping_n_s_per_m: float
    mass_kg: float
    force_per_amp_n_per_a: float
    working_points_mm: tuple[float, ...]
    slope_bar_per_mm: tuple[float, ...]
    lag_s: float
    f_min_hz: float
    f_max_hz: float
    rms_error_db: float
    rms_error_deg: float


def position_response_model(
    f_hz: np.ndarray, model: PlantParams, *, damping_n_s_per_m: float, slope_bar_per_mm: float,
    lag_s: float = 0.0, mass_kg: float | None = None,
) -> np.ndarray:
    """Eq. (4) with the pressure force through a lag, m/A:
    ``Q / (M s^2 + c s + K_spring + A p' / (T s + 1))``; ``Q``, ``K_spring``, ``A`` and
    (unless ``mass_kg``) ``M`` from ``model``."""
    s = 2j * np.pi * np.asarray(f_hz, float)
    mass = model.equivalent_mass_kg if mass_kg is None else mass_kg
    stiff = model.master_cylinder_area_m2 * slope_bar_per_mm * 1e8 / (lag_s * s + 1.0)
    return model.force_per_amp_n_per_a / (
        mass * s**2 + damping_n_s_per_m * s + model.spring_n_per_m + stiff)


def fit_damping(
    frfs: Sequence[WorkingPointFrf],
    model: PlantParams,
    *,
    lag_s: float | None = None,
    f_min_hz: float = 1.0,
    f_max_hz: float = 40.0,
    include_lag: bool = True,
) -> DampingFit:
    """Gray-box fit of ``K_damp`` and the mass to current -> position responses (mm/A).

    Only the a-priori ``model`` (``controller.model``: the force constant, spring and
    area of the data sheet, the mass as a starting value) and the measurements are
    used. A current -> position response fixes ``M / Q``, ``c / Q`` and
    ``(K + A p') / Q``: the mass and ``K_damp`` come out in units of the a-priori
    ``Q_eq`` (a force constant 10 % off scales both by 10 %); ``p'`` is free at each
    working point. ``lag_s`` is the hydraulic lag in the pressure force: the measured
    one (:func:`fit_hammerstein` on position -> pressure) or, by default, the model's.
    Without the lag (``include_lag=False``) the pressure force's phase lag reads as a
    damping deficit of about ``A_mc p' T_i`` (25 % at 2.5 mm past the dead zone). The
    misfit is ``log(G_model / G_measured)``; the band stops at 40 Hz: above it the mass
    dominates, the damping shows in a few degrees of phase only, and 0.1 ms of skew
    between the current and position samples (the current moves within a 1 ms tick)
    would read as damping.
    """
    from scipy import optimize

    lag = (model.pressure_lag_s if lag_s is None else float(lag_s)) if include_lag else 0.0
    if not (lag >= 0 and math.isfinite(lag)):
        raise IdentificationError(f"lag_s={lag_s} must be a finite lag >= 0")
    data = _in_band(frfs, f_min_hz, f_max_hz, 4, 1e-3)  # mm/A -> m/A
    q, mass0 = model.force_per_amp_n_per_a, model.equivalent_mass_kg
    slopes0 = []
    for f, g in data:  # static stiffness from the lowest line, less the mass there
        k_est = float(np.real(q / g[0] + mass0 * (2 * np.pi * f[0]) ** 2))
        slopes0.append(max((k_est - model.spring_n_per_m) / model.master_cylinder_area_m2
                           * 1e-8, 0.1))

    def models(theta: np.ndarray) -> list[np.ndarray]:
        return [position_response_model(f, model, damping_n_s_per_m=math.exp(theta[0]),
                                         mass_kg=math.exp(theta[1]),
                                         slope_bar_per_mm=math.exp(ls), lag_s=lag)
                for (f, _), ls in zip(data, theta[2:], strict=True)]

    def residual(theta: np.ndarray) -> np.ndarray:
        return np.concatenate([_log_misfit(m, g) for m, (_, g) in
                               zip(models(theta), data, strict=True)])

    sol = optimize.least_squares(
        residual, np.log([max(model.damping_n_s_per_m, 100.0), mass0, *slopes0]))
    db, deg = _misfit_db_deg([m / g for m, (_, g) in zip(models(sol.x), data, strict=True)])
    return DampingFit(
        damping_n_s_per_m=float(math.exp(sol.x[0])), mass_kg=float(math.exp(sol.x[1])),
        force_per_amp_n_per_a=q,
        working_points_mm=tuple(float(r.working_point_mm) for r in frfs),
        slope_bar_per_mm=tuple(float(math.exp(v)) for v in sol.x[2:]),
        lag_s=lag, f_min_hz=f_min_hz, f_max_hz=f_max_hz, rms_error_db=db, rms_error_deg=deg)


# --- (4) Hammerstein x_ref -> p ----------------------------------------------------------


@dataclass(frozen=True)
class HammersteinFit(AsDict):
    """Position -> pressure responses as ``p'(x) / (T_i s + 1)``: the static gain at
    each working point (the map's slope), ``T_i`` fitted per working point alone and
    jointly (``lag_s``: one lag, a gain each), the band, and the joint fit's misfit."""

    working_points_mm: tuple[float, ...]
    slope_bar_per_mm: tuple[float, ...]
    lag_s_per_point: tuple[float, ...]
    lag_s: float
    f_min_hz: float
    f_max_hz: float
    rms_error_db: float
    rms_error_deg: float

    def as_dict(self) -> dict[str, object]:
        return {**super().as_dict(), "lag_ms": 1e3 * self.lag_s}


def _first_order(
    data: list[tuple[np.ndarray, np.ndarray]], theta: np.ndarray
) -> list[np.ndarray]:
    """``K_j / (T s + 1)`` for ``theta = [log T, log K_1, ...]``."""
    lag = math.exp(theta[0])
    return [math.exp(lk) / (lag * 2j * np.pi * f + 1.0)
            for (f, _), lk in zip(data, theta[1:], strict=True)]


def _fit_first_order(
    data: list[tuple[np.ndarray, np.ndarray]], theta0: np.ndarray
) -> np.ndarray:
    from scipy import optimize

    def residual(theta: np.ndarray) -> np.ndarray:
        return np.concatenate([_log_misfit(m, g) for m, (_, g) in
                               zip(_first_order(data, theta), data, strict=True)])

    return np.asarray(optimize.least_squares(residual, theta0).x)


def fit_hammerstein(
    frfs: Sequence[WorkingPointFrf], *, f_min_hz: float = 1.0, f_max_hz: float = 20.0
) -> HammersteinFit:
    """Fit ``p'(x) / (T_i s + 1)`` to position -> pressure responses (bar/mm).

    The band defaults to the paper's 20 Hz (its data lacked excitation above). From the
    position *reference*, ``T_i`` is the hydraulic lag plus what the position loop adds
    in the band; from the measured position, the hydraulic lag (and the play's lag).
    """
    data = _in_band(frfs, f_min_hz, f_max_hz, 2)
    k0 = [math.log(max(abs(g[0]), 1e-6)) for _, g in data]
    lags = [math.exp(_fit_first_order([item], np.array([math.log(5e-3), lk]))[0])
            for item, lk in zip(data, k0, strict=True)]
    theta = _fit_first_order(data, np.array([math.log(float(np.median(lags))), *k0]))
    db, deg = _misfit_db_deg([m / g for m, (_, g) in
                              zip(_first_order(data, theta), data, strict=True)])
    return HammersteinFit(
        working_points_mm=tuple(float(r.working_point_mm) for r in frfs),
        slope_bar_per_mm=tuple(float(math.exp(v)) for v in theta[1:]),
        lag_s_per_point=tuple(float(v) for v in lags), lag_s=float(math.exp(theta[0])),
        f_min_hz=f_min_hz, f_max_hz=f_max_hz, rms_error_db=db, rms_error_deg=deg)
