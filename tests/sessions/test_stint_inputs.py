"""The ``stint`` scenario's inputs built lap by lap as the run advances (issue 12): the
run holds about a lap of inputs, and every value is the one the stint built whole gave."""

from __future__ import annotations

import gc
import json
import weakref
from collections.abc import Iterator

import numpy as np
import pytest

from bbw.core.errors import SimulationError
from bbw.core.map_drift import StintDrift
from bbw.core.params import Params, with_overrides
from bbw.core.simulation import Inputs, InputStream, Simulation
from bbw.sessions.lapgen import generate_stint, iter_stint, riders, stint_lap_times_s
from bbw.sessions.runner import StreamingRun, run_scenario
from bbw.sessions.scenarios import get_scenario, stint_dilations

DT_S = 0.005

# The streamed stint was checked bit for bit against the stint built whole before issue 12
# when it was written (sha256 of a 3-lap stint's telemetry, `--json` document and input
# arrays, main at 520b9b1). Golden digests would break with every controller change and
# with another CPU's libm, so the tests below compare the paths with each other and with an
# oracle of the old algorithm, in the same process.


def test_a_streamed_stint_gives_the_events_and_kpis_of_the_whole_run() -> None:
    overrides = {"scenario.laps": 3}
    whole = run_scenario("stint", overrides).as_json()
    run = StreamingRun("stint", overrides)
    while not run.done:
        run.step()
    streamed = run.finish().as_json()
    kpis, whole_kpis = streamed.pop("kpis"), whole.pop("kpis")
    assert json.dumps(streamed, sort_keys=True) == json.dumps(whole, sort_keys=True)
    # the streamed KPIs are sums kept chunk by chunk: the same terms added in another order,
    # so sums of ~1e5 positive terms agree to a few ulp (1e-12 relative), not bit for bit
    assert kpis.keys() == whole_kpis.keys()
    for name, value in whole_kpis.items():
        assert kpis[name] == (pytest.approx(value, rel=1e-12) if isinstance(value, float)
                              else value), name



def _whole_stint(
    laps: list[np.ndarray], seed: int
) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
    """The stint's reference and dilation built whole, as before issue 12 (the oracle),
    and the braking events ``[start, stop)`` that got a knock-off."""
    p = np.concatenate(laps)
    decay = np.exp(-DT_S / 60.0)
    temperature, t = np.empty_like(p), 0.0
    for k, q in enumerate(1.5 * p * DT_S):
        t = t * decay + q
        temperature[k] = t
    dilation = 1.0 + 1.0e-3 * temperature + 2.0e-6 * np.cumsum(p) * DT_S
    on = np.concatenate([[False], p > 0, [False]])
    edges = np.flatnonzero(np.diff(on.astype(int)))
    rng = np.random.default_rng(seed + 7919)
    knocked = []
    for start, stop in zip(edges[::2], edges[1::2], strict=True):
        if rng.random() < 0.05:
            dilation[max(start - 20, 0) : stop + 20] *= 1.25
            knocked.append((start, stop))
    return p, dilation, knocked


def _synthetic_laps(n_laps: int, seed: int) -> list[np.ndarray]:
    """Short laps with braking events 2-15 ticks from both lines (a knock-off's 20-tick
    margin then crosses the line), released at both ends as lapgen's laps are."""
    rng = np.random.default_rng(seed)
    laps = []
    for _ in range(n_laps):
        p = np.zeros(int(rng.integers(120, 200)))
        head, tail = int(rng.integers(2, 15)), int(rng.integers(2, 15))
        p[head : head + 30] = rng.uniform(1.0, 12.0)
        p[60:80] = rng.uniform(1.0, 12.0)
        p[len(p) - tail - 25 : len(p) - tail] = rng.uniform(1.0, 12.0)
        laps.append(p)
    return laps


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stint_dilations_lap_by_lap_are_the_whole_stint_s(seed: int) -> None:
    laps = _synthetic_laps(300, seed)
    p, dilation, knocked = _whole_stint(laps, seed)
    given = list(stint_dilations(iter(laps), seed=seed))
    assert [len(q) for q, _ in given] == [len(q) for q in laps]
    np.testing.assert_array_equal(np.concatenate([q for q, _ in given]), p)
    np.testing.assert_array_equal(np.concatenate([d for _, d in given]), dilation)
    # knock-offs cross the line both ways (else this proves little)
    lines = np.cumsum([len(q) for q in laps])[:-1]
    forward = [(a, b) for a, b in knocked if np.any((b <= lines) & (lines < b + 20))]
    back = [(a, b) for a, b in knocked if np.any((a - 20 < lines) & (lines <= a))]
    assert forward and back, (forward, back)


def test_stint_drift_block_by_block_is_one_pass_over_the_stint() -> None:
    p = np.abs(np.random.default_rng(4).normal(3.0, 4.0, 5000))
    whole, temp_whole = StintDrift(DT_S).advance(p)
    drift = StintDrift(DT_S)
    parts = [drift.advance(b) for b in np.split(p, [1, 2, 700, 701, 3333])]
    np.testing.assert_array_equal(np.concatenate([d for d, _ in parts]), whole)
    np.testing.assert_array_equal(np.concatenate([t for _, t in parts]), temp_whole)
    # heating then cooling: the steady temperature is heat * p * cooling time (1.5 K/(bar s)
    # * 3 bar * 60 s = 270 K); after a 600 s soak at 3 bar, within e^-10 of it
    hot, _ = StintDrift(DT_S).advance(np.full(120_000, 3.0))
    assert StintDrift(DT_S).advance(np.full(120_000, 3.0))[1][-1] == pytest.approx(270.0, rel=1e-4)
    assert hot[-1] == pytest.approx(1.0 + 1e-3 * 270.0 + 2e-6 * 3.0 * 600.0, rel=1e-4)


def test_lap_times_of_a_stint_are_those_of_its_laps() -> None:
    rider = riders()[1]
    laps = generate_stint("porto", laps=4, rider=rider, seed=17)
    assert stint_lap_times_s("porto", laps=4, rider=rider, seed=17) == [t.lap_time_s for t in laps]
    for a, b in zip(iter_stint("porto", laps=4, rider=rider, seed=17), laps, strict=True):
        np.testing.assert_array_equal(a.p_ref_bar, b.p_ref_bar)


def _blocks(lengths: list[int], pulled: list[int]) -> Iterator[Inputs]:
    """Blocks whose reference is the tick number (so a window shows which ticks it holds)."""
    start = 0
    for n in lengths:
        pulled.append(n)
        yield Inputs(np.arange(start, start + n, dtype=float),
                     a_true_bar_per_mm2=np.full(n, 2.0), b_true_bar_per_mm=np.full(n, 1.0))
        start += n


def test_an_input_stream_pulls_blocks_as_the_run_asks_and_drops_those_passed() -> None:
    lengths, pulled = [5, 3, 8, 1, 6], []
    stream = InputStream(sum(lengths), lambda: _blocks(lengths, pulled))
    assert pulled == []  # nothing is built before the run asks
    seen = []
    for lo, hi in ((0, 4), (4, 5), (5, 13), (13, 23)):
        window = stream.window(lo, hi)
        seen.append(window.p_ref_bar)
        assert sum(pulled) == min(b for b in np.cumsum(lengths) if b >= hi)
    np.testing.assert_array_equal(np.concatenate(seen), np.arange(23.0))
    assert stream.window(1, 3).p_ref_bar.tolist() == [1.0, 2.0]  # back: built again
    assert pulled == [5, 3, 8, 1, 6, 5]
    first = stream.window(0, 2)
    ref = weakref.ref(first)
    stream.window(20, 22)
    del first
    gc.collect()
    assert ref() is None  # the window of a passed block is not kept


@pytest.mark.parametrize(
    ("lengths", "n_ticks", "message"),
    [([5, 3], 10, "end at tick 8 of 10"), ([5, 6], 10, "run past the 10 ticks")],
)
def test_an_input_stream_whose_blocks_miss_its_length_says_so(
    lengths: list[int], n_ticks: int, message: str
) -> None:
    stream = InputStream(n_ticks, lambda: _blocks(lengths, []))
    with pytest.raises(SimulationError, match=message):
        stream.window(0, 10)


def test_a_run_on_a_stream_is_the_run_on_the_whole_inputs() -> None:
    params, whole = get_scenario("stint").build(with_overrides(Params(), {"scenario.laps": 2}))
    inputs = whole.window(0, len(whole))
    cuts = [0, 9_000, 9_001, 30_000, len(inputs)]  # blocks unlike the laps
    stream = InputStream(len(inputs), lambda: (inputs.window(a, b) for a, b in zip(
        cuts, cuts[1:], strict=False)))
    expected = Simulation(params, inputs).run()
    sim = Simulation(params, stream)
    parts = []
    while not sim.done:
        parts.append(sim.step(2_999).data)  # chunk edges away from the block edges
    np.testing.assert_array_equal(np.concatenate(parts), expected.data)
