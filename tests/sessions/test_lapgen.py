"""Physics-based properties of the circuit model and the synthetic lever references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bbw.sessions import circuit, lapgen
from bbw.sessions.circuit import BikeLimits, load_track, parse_track, speed_profile, track_names
from bbw.sessions.lapgen import (
    HARD_PEAK_NOMINAL_BAR,
    LapTrace,
    Rider,
    generate_lap,
    generate_stint,
    get_rider,
    riders,
)

TRACKS = ("valle", "porto")
RIDERS = riders()
LAPS = 5


@pytest.fixture(scope="module")
def stints() -> dict[tuple[str, str], list[LapTrace]]:
    """Five laps of every rider on every track, seed 7."""
    return {
        (t, r.name): generate_stint(t, laps=LAPS, rider=r, seed=7) for t in TRACKS for r in RIDERS
    }


def all_laps(stints: dict[tuple[str, str], list[LapTrace]]) -> list[LapTrace]:
    return [lap for laps in stints.values() for lap in laps]


def event_slice(lap: LapTrace, t_start_s: float, t_end_s: float) -> np.ndarray:
    return (lap.t_s >= t_start_s) & (lap.t_s <= t_end_s)


def rise_10_90_s(lap: LapTrace, event: lapgen.LeverEvent) -> float:
    """Time from the first crossing of 10 % to the first crossing of 90 % of the peak, s."""
    inside = event_slice(lap, event.t_start_s, event.t_end_s)
    t_s, p_bar = lap.t_s[inside], lap.p_ref_bar[inside]
    return float(
        t_s[np.argmax(p_bar >= 0.9 * event.peak_bar)]
        - t_s[np.argmax(p_bar >= 0.1 * event.peak_bar)]
    )


def test_public_surface_is_exported() -> None:
    for module in (circuit, lapgen):
        for name in module.__all__:
            assert hasattr(module, name), f"{module.__name__}.{name}"


def test_shipped_tracks_are_loaded_with_plausible_lengths() -> None:
    assert set(TRACKS) <= set(track_names())
    # valle is a ~4.5 km flowing circuit, porto a ~3.5 km tight one (±0.25 km).
    assert abs(load_track("valle").length_m - 4500.0) < 250.0
    assert abs(load_track("porto").length_m - 3500.0) < 250.0


def test_unknown_track_is_a_value_error_naming_the_known_ones() -> None:
    with pytest.raises(ValueError, match="nowhere") as info:
        load_track("nowhere")
    for name in track_names():
        assert name in str(info.value)


def test_invalid_track_data_names_the_field() -> None:
    bad = {
        "name": "x",
        "segments": [
            {"type": "straight", "length_m": 300},
            {"type": "corner", "kind": "hairpin", "angle_deg": 90},
        ],
    }
    with pytest.raises(ValueError, match="radius_m"):
        parse_track(bad)
    bad["segments"][1]["radius_m"] = -5.0
    with pytest.raises(ValueError, match="radius_m=-5.0"):
        parse_track(bad)


def corner_track(first_straight_m: float) -> circuit.Track:
    return parse_track(
        {
            "name": "test",
            "segments": [
                {"type": "straight", "length_m": first_straight_m},
                {"type": "corner", "kind": "fast", "radius_m": 150, "angle_deg": 60, "label": "F"},
                {"type": "straight", "length_m": 300},
                {"type": "corner", "kind": "hairpin", "radius_m": 25, "angle_deg": 180},
                {"type": "straight", "length_m": 900 - first_straight_m},
            ],
        }
    )


def test_fast_corner_after_a_long_straight_is_a_hard_stop() -> None:
    # 0.25 g would need > 3 s to lose the ~90 km/h, so the rider stops hard instead.
    zones = speed_profile(corner_track(600.0)).zones
    fast = [z for z in zones if z.corner == "F"]
    assert len(fast) == 1 and fast[0].kind == "hard"
    assert fast[0].speed_drop_mps > BikeLimits().modulation_decel_mps2 * 3.0


def test_start_line_inside_a_braking_zone_is_rejected() -> None:
    with pytest.raises(ValueError, match="start line"):
        speed_profile(corner_track(30.0))


@pytest.mark.parametrize("name", TRACKS)
def test_speed_profile_respects_the_bike_limits(name: str) -> None:
    limits = BikeLimits()
    track = load_track(name)
    profile = speed_profile(track)
    v, s = profile.v_mps, profile.s_m
    assert np.all(np.isfinite(v)) and np.all(v > 0)
    assert v.max() <= limits.top_speed_mps + 1e-9
    # Lean limit in the corners: v²/R <= 1.3 g (to rounding).
    edges = np.cumsum([0.0] + [seg.length_m for seg in track.segments])
    radius = np.array([seg.radius_m for seg in track.segments])[
        np.searchsorted(edges, s, "right") - 1
    ]
    assert np.all(v**2 / radius <= limits.lateral_accel_mps2 * (1 + 1e-9))
    # Longitudinal limits from dv²/ds, with 1 % for the 1 m grid.
    a = np.diff(v**2) / (2.0 * np.diff(s))
    assert a.min() >= -limits.brake_decel_mps2 * 1.01
    assert a.max() <= limits.drive_accel_mps2 * 1.01
    # Braking zones are where the speed falls, and it only falls in them (a drop too
    # small for the brake is a throttle lift).
    in_zone = np.zeros(v.size - 1, dtype=bool)
    for zone in profile.zones:
        idx = (s[:-1] >= zone.s_start_m) & (s[:-1] < zone.s_end_m)
        in_zone |= idx
        assert np.all(np.diff(v)[idx] < 0)
        assert zone.v_entry_mps > zone.v_exit_mps
    dv_outside = np.diff(v)[~in_zone]
    assert dv_outside.min() > -limits.min_speed_drop_mps
    assert profile.lap_time_s == pytest.approx(
        np.trapezoid(1.0 / np.append(v, v[0]), np.append(s, track.length_m)), rel=1e-3
    )


@pytest.mark.parametrize("name", TRACKS)
def test_lap_time_is_a_superbike_lap(stints: dict, name: str) -> None:
    for rider in RIDERS:
        for lap in stints[(name, rider.name)]:
            assert 90.0 <= lap.lap_time_s <= 110.0
            # The trace covers [0, lap_time) at its rate, to one sample.
            assert lap.t_s[0] == 0.0
            assert abs(lap.t_s[-1] + 1.0 / lap.rate_hz - lap.lap_time_s) <= 1.0 / lap.rate_hz
            assert lap.rate_hz == pytest.approx(500.0)


def test_events_per_lap_and_kinds(stints: dict) -> None:
    for lap in all_laps(stints):
        kinds = [e.kind for e in lap.braking_events]
        assert 6 <= len(kinds) <= 14
        assert {"hard", "modulation"} == set(kinds)


def test_hard_stops_peak_and_rise(stints: dict) -> None:
    for lap in all_laps(stints):
        for event in (e for e in lap.braking_events if e.kind == "hard"):
            assert 10.0 <= event.peak_bar <= 14.0
            assert 0.100 <= rise_10_90_s(lap, event) <= 0.250


def test_modulation_peaks_and_slower_ramps(stints: dict) -> None:
    hard_rise, mod_rise = [], []
    for lap in all_laps(stints):
        for event in lap.braking_events:
            (hard_rise if event.kind == "hard" else mod_rise).append(rise_10_90_s(lap, event))
            if event.kind == "modulation":
                assert 1.0 <= event.peak_bar <= 4.0
    # 200-500 ms smooth ramps plus the wave on top: slower than any straight-end stop.
    assert min(mod_rise) >= 0.1 and max(mod_rise) <= 1.0
    assert np.median(mod_rise) > np.median(hard_rise) * 1.3


def test_pressure_is_zero_between_events_and_never_negative(stints: dict) -> None:
    for lap in all_laps(stints):
        p = lap.p_ref_bar
        assert np.all(np.isfinite(p)) and p.min() >= 0.0
        inside = np.zeros(p.size, dtype=bool)
        last_end = 0.0
        for event in lap.braking_events:
            assert last_end < event.t_start_s < event.t_end_s < lap.lap_time_s
            last_end = event.t_end_s
            idx = event_slice(lap, event.t_start_s, event.t_end_s)
            inside |= idx
            assert event.peak_bar == p[idx].max()
        assert np.all(p[~inside] == 0.0)
        # The lever moves continuously: fastest application ~100 bar/s, 0.5 bar per 2 ms.
        assert np.abs(np.diff(p)).max() < 0.5


def test_lever_noise_is_small_and_only_while_braking(stints: dict) -> None:
    # Hand tremor of 0.03-0.08 bar: the residual from a 20 ms moving average stays under
    # 0.1 bar inside the events; between events the reference is exactly 0 (tested above).
    for lap in all_laps(stints):
        p = lap.p_ref_bar
        residual = p - np.convolve(p, np.ones(11) / 11, mode="same")
        assert 0.0 < residual[p > 0].std() < 0.1


def test_pressure_time_area_takes_off_the_speed_drop(stints: dict) -> None:
    # decel = p / bar_per_mps2, so the integral of p over an event is the zone's speed drop
    # times bar_per_mps2; 15 % for the noise and the shortest hold (0.15 s) of small stops.
    bar_per_mps2 = HARD_PEAK_NOMINAL_BAR / BikeLimits().brake_decel_mps2
    for name in TRACKS:
        zones = speed_profile(load_track(name)).zones
        for lap in stints[(name, RIDERS[0].name)]:
            assert len(lap.braking_events) == len(zones)
            for event, zone in zip(lap.braking_events, zones, strict=True):
                idx = event_slice(lap, event.t_start_s, event.t_end_s)
                area = lap.p_ref_bar[idx].sum() / lap.rate_hz
                assert area == pytest.approx(zone.speed_drop_mps * bar_per_mps2, rel=0.15)


def test_same_seed_same_lap_other_seed_other_lap() -> None:
    rider = RIDERS[1]
    a = generate_stint("valle", laps=2, rider=rider, seed=11)
    b = generate_stint("valle", laps=2, rider=rider, seed=11)
    c = generate_stint("valle", laps=2, rider=rider, seed=12)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.p_ref_bar, y.p_ref_bar)
        assert x.braking_events == y.braking_events and x.lap_time_s == y.lap_time_s
    assert not np.array_equal(
        a[0].p_ref_bar[: c[0].p_ref_bar.size], c[0].p_ref_bar[: a[0].p_ref_bar.size]
    )
    assert a[0].braking_events != c[0].braking_events
    # Laps of a stint differ from each other, and lap k does not depend on the stint length.
    assert a[0].braking_events != a[1].braking_events
    longer = generate_stint("valle", laps=4, rider=rider, seed=11)
    np.testing.assert_array_equal(longer[1].p_ref_bar, a[1].p_ref_bar)
    # generate_lap with the same Generator state is reproducible too.
    one = generate_lap("porto", lap_index=0, rider=rider, rng=np.random.default_rng(5))
    two = generate_lap("porto", lap_index=0, rider=rider, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(one.p_ref_bar, two.p_ref_bar)


def test_riders_differ_as_described(stints: dict) -> None:
    # Mean hard-stop peak follows brake_gain; a harder braker starts the stops later.
    by_gain = sorted(RIDERS, key=lambda r: r.brake_gain)
    mean_peak = [
        np.mean(
            [
                e.peak_bar
                for lap in stints[("valle", r.name)]
                for e in lap.braking_events
                if e.kind == "hard"
            ]
        )
        for r in by_gain
    ]
    assert mean_peak == sorted(mean_peak) and mean_peak[-1] - mean_peak[0] > 0.5
    first_stop = [stints[("valle", r.name)][0].braking_events[0].t_start_s for r in by_gain]
    assert first_stop[-1] > first_stop[0]


def test_the_two_tracks_differ(stints: dict) -> None:
    valle, porto = stints[("valle", "Lindqvist")][0], stints[("porto", "Lindqvist")][0]
    assert abs(valle.lap_time_s - porto.lap_time_s) > 0.5
    count = {lap.track: sum(e.kind == "hard" for e in lap.braking_events) for lap in (valle, porto)}
    # The stop-and-go track has more straight-end stops than the flowing one.
    assert count["porto"] > count["valle"]
    assert load_track("valle") != load_track("porto")


def test_metadata_and_read_only_arrays(stints: dict) -> None:
    lap = stints[("porto", "Okafor")][3]
    assert lap.metadata() == {
        "track": "porto", "lap": "3", "rider": "Okafor", "lap_time_s": f"{lap.lap_time_s:.6f}",
    }
    with pytest.raises(ValueError):
        lap.p_ref_bar[0] = 1.0
    with pytest.raises(ValueError):
        lap.distance_m[0] = 1.0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"brake_gain": 2.0}, "brake_gain"),
        ({"onset_ms": 20.0}, "onset_ms"),
        ({"trail_off": -0.1}, "trail_off"),
        ({"noise_bar": math.nan}, "noise_bar"),
    ],
)
def test_rider_rejects_out_of_range_values(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        Rider("x", **kwargs)


def test_bad_requests_are_rejected() -> None:
    rider = get_rider("Lindqvist")
    with pytest.raises(ValueError, match="rate_hz"):
        generate_lap("valle", lap_index=0, rider=rider, rng=np.random.default_rng(0), rate_hz=10)
    with pytest.raises(ValueError, match="laps"):
        generate_stint("valle", laps=0, rider=rider, seed=0)
    with pytest.raises(ValueError, match="Marchetti"):
        get_rider("nobody")


@pytest.mark.parametrize("name", TRACKS)
def test_distance_and_speed_follow_the_track(stints: dict, name: str) -> None:
    length_m = load_track(name).length_m
    for rider in RIDERS:
        for lap in stints[(name, rider.name)]:
            d_m, v_mps = lap.distance_m, lap.speed_m_per_s
            assert d_m[0] == 0.0 and np.all(np.diff(d_m) > 0)
            # the lap ends one sample short of the line: at most one sample of travel
            assert 0.0 < length_m - d_m[-1] <= v_mps[-1] / lap.rate_hz + 1.0
            # speed is the derivative of distance, to what the profile's 1 m grid resolves:
            # the speed change across one cell, at most 1.3 g over the time 1 m takes
            v_num = np.gradient(d_m, lap.t_s)
            cell_dv = BikeLimits().brake_decel_mps2 * 1.0 / v_mps
            assert np.all(np.abs(v_num - v_mps)[1:-1] <= cell_dv[1:-1])
            # a superbike: 50 to 300 km/h
            assert v_mps.min() > 12.0 and v_mps.max() <= 300.0 / 3.6 + 1e-9
            # braking happens while the speed falls
            for event in lap.braking_events:
                if event.kind == "hard":
                    i0, i1 = np.searchsorted(lap.t_s, [event.t_start_s, event.t_end_s])
                    assert v_mps[i1 - 1] < v_mps[i0] - 5.0


def test_stint_levers_are_the_laps_levers_to_the_bit() -> None:
    # what a simulated stint reads: the same lever as the laps, without distance and speed
    rider = RIDERS[2]
    traces = lapgen.iter_stint("porto", laps=3, rider=rider, seed=4, rate_hz=250.0)
    levers = lapgen.iter_stint_levers("porto", laps=3, rider=rider, seed=4, rate_hz=250.0)
    for trace, lever in zip(traces, levers, strict=True):
        assert trace.t_s.tobytes() == lever.t_s.tobytes()
        assert trace.p_ref_bar.tobytes() == lever.p_ref_bar.tobytes()
        assert (trace.braking_events, trace.lap_time_s) == (lever.braking_events,
                                                             lever.lap_time_s)
    with pytest.raises(lapgen.LapGenError, match="rate_hz"):
        lapgen.iter_stint_levers("porto", laps=1, rider=rider, seed=4, rate_hz=20.0)


def _shape_where(plan: lapgen._Plan, tau_s: np.ndarray) -> np.ndarray:
    """The lever shape as first written: every phase's expression on every sample, the
    phase chosen by np.where (the oracle of the phase-by-phase evaluation)."""
    t_release = plan.ramp_s + plan.hold_s

    def held(tau: np.ndarray) -> np.ndarray:
        th = tau - plan.ramp_s
        p = plan.level_bar * (1.0 - plan.drift * th / plan.hold_s)
        for f_hz, a_bar, ph in plan.waves:
            p = p + a_bar * (np.sin(2.0 * np.pi * f_hz * th + ph) - math.sin(ph))
        return p

    u_rise = np.clip(tau_s / plan.ramp_s, 0.0, 1.0)
    u_rel = np.clip((tau_s - t_release) / plan.release_s, 0.0, 1.0)
    p_end = float(held(np.array([t_release]))[0])
    if plan.kind == "hard":
        rise = u_rise - 0.1 * np.sin(2.0 * np.pi * u_rise) / (2.0 * np.pi)
        release = (1.0 - u_rel) ** plan.release_exp
    else:
        rise = 0.5 * (1.0 - np.cos(np.pi * u_rise))
        release = 0.5 * (1.0 + np.cos(np.pi * u_rel))
    p = np.where(tau_s < plan.ramp_s, plan.level_bar * rise,
                 np.where(tau_s < t_release, held(tau_s), p_end * release))
    return np.maximum(p, 0.0)


def test_lever_shape_phase_by_phase_is_the_whole_window_definition() -> None:
    profile = speed_profile(load_track("valle"), BikeLimits())
    rng = np.random.default_rng(9)
    plans = [lapgen._plan(zone, 1.0, RIDERS[0], rng, 1.2) for zone in profile.zones]
    assert {p.kind for p in plans} == {"hard", "modulation"}
    for plan in plans:
        # samples before, on and after each phase boundary
        tau_s = np.sort(np.concatenate([
            np.arange(0.0, plan.t_end_s - plan.t_start_s, 0.002),
            [plan.ramp_s, plan.ramp_s + plan.hold_s],
        ]))
        assert lapgen._shape(plan, tau_s).tobytes() == _shape_where(plan, tau_s).tobytes()
