"""Braking events placed by distance and corner, and the per-corner table across laps."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from bbw.sessions.circuit import load_track, speed_profile, track_names
from bbw.sessions.corners import (
    ANTICIPATION_S,
    ZONE_LEAD_FRACTION,
    CornerError,
    annotate_events,
    corner_table,
    place_lap,
    reference_label,
)
from bbw.sessions.lapgen import generate_stint, riders


@dataclass
class _Lap:
    """What a lever reader gives that :func:`place_lap` reads (a LeverReference's
    ``t_s`` and ``metadata``, and the coming optional ``distance_m``)."""

    t_s: np.ndarray
    metadata: dict[str, str] = field(default_factory=dict)
    distance_m: np.ndarray | None = None


@pytest.mark.parametrize("name", track_names())
def test_every_lever_application_lands_in_its_braking_zone(name: str) -> None:
    """Corners come from the track's geometry: each of a generated lap's applications is
    placed in (or just before) the braking zone it was drawn for."""
    zones = speed_profile(load_track(name)).zones
    for rider in riders():
        for trace in generate_stint(name, laps=20, rider=rider, seed=23):
            placement = place_lap(_Lap(trace.t_s, trace.metadata()))
            assert placement is not None
            # without its lap time, a whole lap's span stands for it: one sample of
            # travel at most (< 0.2 m at 500 Hz and 300 km/h) moves the placement
            by_span = place_lap(_Lap(trace.t_s, {"track": name}))
            assert by_span is not None
            np.testing.assert_allclose(by_span.distance_m, placement.distance_m, atol=0.2)
            rows = [{"event": k, "t_start_s": e.t_start_s}
                    for k, e in enumerate(trace.braking_events)]
            annotate_events(rows, placement)
            # the placement from the track model is the generator's own distance
            np.testing.assert_allclose(
                [r["distance_m"] for r in rows],
                np.interp([e.t_start_s for e in trace.braking_events], trace.t_s,
                          trace.distance_m), atol=0.05 + 1e-9)  # rounded to 0.1 m
            corners = [r["corner"] for r in rows]
            assert None not in corners, rows
            # one application per zone, in lap order
            assert corners == [z.corner for z in zones][: len(corners)]
            for row, zone in zip(rows, zones, strict=False):
                lead_m = max(zone.v_entry_mps * ANTICIPATION_S,
                             ZONE_LEAD_FRACTION * (zone.s_end_m - zone.s_start_m))
                assert zone.s_start_m - lead_m - 0.05 <= row["distance_m"] <= zone.s_end_m + 0.05


def test_the_lap_s_own_distance_wins_and_an_unknown_track_places_nothing() -> None:
    t_s = np.arange(0.0, 10.0, 0.005)
    own = 50.0 * t_s + 400.0  # starts 400 m in: T1 Faro's braking zone of porto
    placement = place_lap(_Lap(t_s, {"track": "porto"}, own))
    assert placement is not None and placement.distance_at(1.0) == pytest.approx(450.0)
    assert placement.corner_at(450.0) == "T1 Faro"
    assert placement.corner_at(0.0) is None  # on the straight, seconds before any zone
    assert place_lap(_Lap(t_s, {"track": "nowhere"})) is None
    assert place_lap(_Lap(t_s)) is None
    # 10 s of a ~95 s lap of porto, with no lap time to stretch: not placed
    assert place_lap(_Lap(t_s, {"track": "porto"})) is None
    # nor 30 s of a lap that carries the whole lap's metadata
    trace = generate_stint("valle", laps=1, rider=riders()[0], seed=2)[0]
    assert place_lap(_Lap(trace.t_s[trace.t_s < 30.0], trace.metadata())) is None
    rows = [{"event": 0, "t_start_s": 1.0}]
    annotate_events(rows, None)
    assert rows == [{"event": 0, "t_start_s": 1.0, "distance_m": None, "corner": None}]


def _laps() -> list[tuple[str, list[dict]]]:
    return [
        ("a.mcap", [{"corner": "T1", "distance_m": 100.0, "mse_bar2": 0.2},
                    {"corner": "T2", "distance_m": 900.0, "mse_bar2": 0.1},
                    {"corner": "T2", "distance_m": 910.0, "mse_bar2": 0.3}]),
        ("b.mcap", [{"corner": "T1", "distance_m": 104.0, "mse_bar2": 0.5},
                    {"corner": None, "distance_m": 500.0, "mse_bar2": 9.0}]),
        ("c.mcap", [{"corner": "T1", "distance_m": 102.0, "mse_bar2": float("nan")},
                    {"corner": "T2", "distance_m": 905.0, "mse_bar2": 0.4}]),
    ]


def test_corner_table_mean_worst_and_deltas_against_the_reference() -> None:
    table = corner_table(_laps(), reference="b").as_json()
    assert table["reference_lap"] == "b.mcap" and table["laps"] == ["a.mcap", "b.mcap", "c.mcap"]
    t1, t2 = table["corners"]  # in lap order; the event outside every corner is left out
    assert t1["corner"] == "T1" and t1["distance_m"] == pytest.approx(102.0)
    assert t1["per_lap"] == {"a.mcap": 0.2, "b.mcap": 0.5, "c.mcap": None}  # NaN left out
    assert t1["mean"] == pytest.approx(0.35) and (t1["worst"], t1["worst_lap"]) == (0.5, "b.mcap")
    assert t1["delta"] == {"a.mcap": pytest.approx(-0.3), "b.mcap": 0.0, "c.mcap": None}
    # two events of a lap at one corner: the worst counts
    assert t2["per_lap"] == {"a.mcap": 0.3, "b.mcap": None, "c.mcap": 0.4}
    assert t2["reference"] is None and set(t2["delta"].values()) == {None}
    assert corner_table(_laps(), reference=2).reference_lap == "c.mcap"
    assert corner_table(_laps()).reference_lap == "a.mcap"


@pytest.mark.parametrize(
    ("reference", "message"),
    [(3, "out of range: 3 laps ran"), ("d", "'d' is not one of the laps")],
)
def test_a_bad_reference_lap_is_named(reference: str | int, message: str) -> None:
    with pytest.raises(CornerError, match=message):
        reference_label(["a.mcap", "b.mcap", "c.mcap"], reference)


def test_an_unknown_kpi_is_named() -> None:
    with pytest.raises(CornerError, match="kpi='speed'"):
        corner_table(_laps(), kpi="speed")
