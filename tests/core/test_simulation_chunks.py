"""A run's per-tick arrays are made a chunk at a time: the same numbers as one draw for
the whole run (so results do not depend on how a run is chunked), in bounded memory."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from bbw.core.errors import SimulationError
from bbw.core.params import Params, with_overrides
from bbw.core.rates import POSITION_SUBSTEPS
from bbw.core.simulation import Inputs, Simulation, _NormalStream

N_TICKS = 3000  # 15 s at 200 Hz: three lever pulls and the fault windows below
SEED = 7


def _lever_bar() -> np.ndarray:
    t_s = np.arange(N_TICKS) / 200.0
    return np.clip(60.0 * np.sin(2 * np.pi * 0.4 * t_s), 0.0, None)


def _run(params: Params, inputs: Inputs, chunks: list[int],
         switch: tuple[int, Params] | None = None) -> np.ndarray:
    sim = Simulation(params, inputs)
    parts = []
    for k, n in enumerate(chunks):
        if switch is not None and switch[0] == k:
            sim.set_params(switch[1])
        parts.append(sim.step(n).data)
    assert sim.done
    return np.concatenate(parts)


def test_a_stream_drawn_in_pieces_is_the_stream_of_one_draw() -> None:
    whole = np.random.default_rng(SEED).standard_normal(10 * N_TICKS)
    stream = _NormalStream(SEED, skip=N_TICKS)
    pieces = [stream.draw(0, 5), stream.draw(5, 5), stream.draw(5, 1000),
              stream.draw(70_000 // 7, 20_000)]  # the last skips 9000 values first
    expected = [whole[N_TICKS:N_TICKS + 1000], whole[N_TICKS + 10_000:N_TICKS + 20_000]]
    assert np.array_equal(np.concatenate(pieces[:3]), expected[0])
    assert np.array_equal(pieces[3], expected[1])
    with pytest.raises(SimulationError, match="already drawn"):
        stream.draw(0, 10)


def test_a_stream_scaled_by_zero_draws_nothing_and_stays_the_same_stream() -> None:
    # zero noise costs no draw; noise switched on later gets the values of its ticks
    whole = np.random.default_rng(SEED).standard_normal(2 * N_TICKS)
    stream = _NormalStream(SEED, skip=N_TICKS)
    assert not np.any(stream.scaled(0, 100, 0.0))
    assert stream._drawn == 0
    assert np.array_equal(stream.scaled(100, 300, 2.0), 2.0 * whole[N_TICKS + 100:N_TICKS + 300])


@pytest.mark.parametrize("chunks", [[7, 500, 1, 992, 1500], [1000] * 3])
def test_telemetry_does_not_depend_on_the_chunking(chunks: list[int]) -> None:
    t_s = np.arange(N_TICKS) / 200.0
    inputs = Inputs(_lever_bar(), 0.2 + 0.01 * np.sin(t_s), 1.0 + 0.05 * np.cos(t_s))
    params = with_overrides(Params(), {"scenario.seed": SEED})
    assert np.array_equal(_run(params, inputs, chunks), _run(params, inputs, [N_TICKS]))


def test_position_noise_fault_chosen_mid_run_gets_the_noise_of_its_ticks() -> None:
    # the fault acts from 6 s (tick 1200); choosing it at tick 1000 or from the start
    # must give the same run: its noise stream skips the ticks it was not asked for
    base = with_overrides(Params(), {"scenario.seed": SEED})
    noisy = with_overrides(base, {"fault.kind": "position-noise", "fault.start_s": 6.0,
                                  "fault.duration_s": 4.0, "fault.position_noise_mm": 0.2})
    inputs = Inputs(_lever_bar())
    late = _run(base, inputs, [1000, 2000], switch=(1, noisy))
    assert np.array_equal(late, _run(noisy, inputs, [1000, 2000]))
    assert not np.array_equal(late, _run(base, inputs, [N_TICKS]))  # the fault did act


def test_a_long_run_allocates_per_chunk_not_per_run() -> None:
    # 2e6 ticks (10,000 s): whole-run noise, reference and current arrays were
    # 8 B x (1 + 5 + 1 + 1) per tick = 128 MB; a 2,000-tick chunk needs ~1 MB
    n_ticks = 2_000_000
    inputs = Inputs(np.full(n_ticks, 10.0))
    tracemalloc.start()
    try:
        sim = Simulation(Params(), inputs)
        sim.step(2000)
        _, peak_bytes = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    chunk_bytes = 2000 * 8 * (2 + POSITION_SUBSTEPS) * 4  # a few temporaries per array
    assert peak_bytes < chunk_bytes + 2**16 * 8 * 2, peak_bytes
