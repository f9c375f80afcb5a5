"""The plot of a campaign over a set (``--plot``): every plant drawn, the misses counted
against the targets of the worst-case table."""

from __future__ import annotations

import math

import pytest

from bbw.sessions.figures.campaign import CampaignPoint, campaign_figure


def _point(lag_ms: float, play_mm: float, **figures: float) -> CampaignPoint:
    return CampaignPoint(lag_ms, play_mm, figures)


def test_the_panels_count_the_misses_against_the_tables_targets() -> None:
    """Three plants: the ratio target (1.4) is missed by one, the rise target (40 ms) by
    one, the sweep by the narrow-play plant at 12 Hz (< 15 Hz) and the wide-play plant
    without a coherent band, not by the wide one at 12 Hz (>= 10 Hz); plant 0 overshoots
    3.5 % (> 3 %), the others have no overshoot figures (NaN meets no target)."""
    points = [
        _point(5.0, 0.01, rise_ratio=1.2, rise_5_10_ms=21.0, bandwidth_hz=12.0,
               overshoot_5_10_pct=3.5, first_contact_overshoot_pct=0.0,
               later_overshoot_pct=0.0),
        _point(9.0, 0.04, rise_ratio=1.9, rise_5_10_ms=41.0, bandwidth_hz=12.0),
        _point(3.0, 0.05, rise_ratio=1.3, rise_5_10_ms=20.0, bandwidth_hz=math.nan),
    ]
    fig = campaign_figure(points, "three plants")
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert titles == ["rise ratio: 1 of 3 above 1.4", "rise: 1 of 3 above 40 ms",
                      "sweep: 2 of 3 below target",
                      "overshoots: 3 of 3 plants over a target"]
    ratio_axes = fig.axes[0]
    drawn = ratio_axes.collections[0].get_offsets()
    assert sorted(map(tuple, drawn.tolist())) == [(3.0, 1.3), (5.0, 1.2), (9.0, 1.9)]


def test_an_empty_campaign_is_refused() -> None:
    with pytest.raises(ValueError, match="at least one plant"):
        campaign_figure([], "none")
