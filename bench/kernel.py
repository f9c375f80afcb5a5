"""Benchmark of the simulation kernel against a python-control peer.

Run from the repository root::

    .venv/bin/python bench/kernel.py            # table
    .venv/bin/python bench/kernel.py --json     # one JSON document
    .venv/bin/python bench/kernel.py --cold     # also a true JIT compile (empty cache dir)

What it measures
----------------
1. *First call*: in a fresh subprocess, the wall time of the first ``simulate`` on a
   1 s input (numba compile or cache load included), then of the second call. The
   normal run uses the project's numba cache as it is (nothing is cleared); ``--cold``
   adds a run with ``NUMBA_CACHE_DIR`` pointing to an empty temporary directory, which
   forces a real compile without touching ``core/__pycache__``.
2. *Steady state*: ``simulate(params, inputs)`` of the ``lap`` scenario's reference
   truncated or zero-padded to 60 s (12,000 pressure ticks), best of N, as x real time on
   one core (BLAS pinned to one thread, see ``--blas-threads``); plus a breakdown of the
   cost: Inputs, Simulation.__init__ (kernel_config with the PID design: the plant's
   exact zero-order hold, ``bbw.core.zoh``), the sensor-noise draws of a run with noise
   (none without), advance alone (its arguments captured from a real ``Simulation.run``),
   advance on one tick (dispatch), the plant substeps alone, and the lap advanced in 1 s
   chunks as is and with subnormal state entries flushed to zero between chunks (the
   pressure decays geometrically into subnormals between braking events, which makes
   those seconds ~10x slower).
3. *Peer*: the same closed loop written with python-control: a discrete ``nlsys``
   plant (eq. (1) with the 100 Hz current loop, play, hydraulic lag and end stops,
   10 substeps of 0.1 ms per 1 ms update) and a discrete ``nlsys`` controller at 1 ms
   (the position PID of ``design_position_controller``, the paper's pressure PI with
   map inversion and integrator freeze at 200 Hz, the dead/operative-zone FSM; no
   planner, no RLS), joined with ``control.interconnect`` and simulated with
   ``control.input_output_response``. Its pressure is checked against our kernel in the
   matching configuration (``controller.preset=paper``, ``estimator.enabled=false``)
   on a 2 s step so that the speed ratio compares like with like. The same update
   functions called from a plain Python loop (no python-control machinery) are timed
   as well, to show what the library itself costs.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

LAP_TICKS = 12_000  # 60 s at 200 Hz
TARGET_X_REAL_TIME = 2000.0
TARGET_RATIO = 50.0


# --------------------------------------------------------------------------------------
# 1. first call in a fresh process
# --------------------------------------------------------------------------------------


def _first_call_child() -> None:
    """Body of the subprocess: print one JSON line with the first/second call times."""
    t0 = time.perf_counter()
    import numpy as np

    from bbw.core.params import Params
    from bbw.core.simulation import Inputs, simulate
    from bbw.sessions.scenarios import get_scenario

    t_import = time.perf_counter() - t0
    params, inputs = get_scenario("lap").build(Params())
    short = Inputs(np.asarray(inputs.p_ref_bar[:200]))  # 1 s
    t1 = time.perf_counter()
    simulate(params, short)
    first = time.perf_counter() - t1
    t2 = time.perf_counter()
    simulate(params, short)
    second = time.perf_counter() - t2
    from bbw.core.kernel import advance

    stats = advance.stats
    print(
        json.dumps(
            {
                "import_s": t_import,
                "first_call_s": first,
                "second_call_s": second,
                "advance_cache_hits": sum(stats.cache_hits.values()),
                "advance_cache_misses": sum(stats.cache_misses.values()),
                "cache_path": stats.cache_path,
            }
        )
    )


def first_call(cold: bool) -> dict:
    """Run :func:`_first_call_child` in a fresh interpreter."""
    env = dict(os.environ)
    tmp = None
    if cold:
        tmp = tempfile.TemporaryDirectory(prefix="bbw-numba-cold-")
        env["NUMBA_CACHE_DIR"] = tmp.name
    try:
        out = subprocess.run(
            [sys.executable, str(Path(__file__).resolve()), "--_first-call"],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
    finally:
        if tmp is not None:
            tmp.cleanup()
    return json.loads(out.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------------------
# 2. steady state of our kernel
# --------------------------------------------------------------------------------------


def _best(fn, repeat: int) -> float:
    best = math.inf
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def lap_60s():
    import numpy as np

    from bbw.core.params import Params
    from bbw.core.simulation import Inputs
    from bbw.sessions.scenarios import get_scenario

    params, inputs = get_scenario("lap").build(Params())
    p = np.asarray(inputs.p_ref_bar, dtype=float)
    if len(p) >= LAP_TICKS:
        p = p[:LAP_TICKS].copy()
    else:
        p = np.concatenate([p, np.zeros(LAP_TICKS - len(p))])
    return params, Inputs(p), len(inputs)


def capture_advance_args(params, inputs) -> tuple:
    """The arguments ``Simulation.run`` hands to ``bbw.core.kernel.advance`` (with the state
    as it was before the call), captured by wrapping the kernel for one run. This keeps
    the advance-only timings independent of ``Simulation``'s private attributes."""
    import bbw.core.simulation as simulation_mod

    original = simulation_mod.advance
    captured = []

    def spy(state, *rest):
        captured.append((state.copy(), *rest))
        return original(state, *rest)

    simulation_mod.advance = spy
    try:
        simulation_mod.Simulation(params, inputs).run()
    finally:
        simulation_mod.advance = original
    if len(captured) != 1:
        raise RuntimeError(f"Simulation.run called advance {len(captured)} times, expected 1")
    return captured[0]


def steady_state(repeat: int) -> dict:
    import numpy as np

    from bbw.core.kernel import advance
    from bbw.core.params import with_overrides
    from bbw.core.position_loop import design_position_controller
    from bbw.core.rates import POSITION_SUBSTEPS, PRESSURE_DT_S
    from bbw.core.simulation import Inputs, Simulation, kernel_config, simulate
    from bbw.core.telemetry import COLUMNS, Telemetry

    params, inputs, lap_ticks = lap_60s()
    duration = len(inputs) * PRESSURE_DT_S
    simulate(params, inputs)  # warm up (JIT already loaded by now)

    total = _best(lambda: simulate(params, inputs), repeat)

    # per-call pieces
    p = inputs.p_ref_bar
    t_inputs = _best(lambda: Inputs(p), repeat)
    t_init = _best(lambda: Simulation(params, inputs), repeat)
    t_cfg = _best(lambda: kernel_config(params), repeat)
    model = params.controller.model
    xo = params.controller.position_crossover_hz
    t_design = _best(lambda: design_position_controller(model, crossover_hz=xo), repeat)

    args = capture_advance_args(params, inputs)
    state0, rest = args[0], args[1:]
    n = len(inputs)

    def kernel_only(state0=state0, rest=rest):
        advance(state0.copy(), *rest)

    t_adv = _best(kernel_only, repeat)
    t_tel = _best(lambda: Telemetry(np.empty((n, len(COLUMNS)))), repeat)

    # per-call overhead of advance on a 1-tick input (dispatch + argument unboxing)
    cfg, scfg, coef, p_ref, i_ol, a_pa, b_pa, noise_p, noise_x, p_off, p_stuck, i_lim, out = rest
    one = (cfg, scfg, coef, p_ref[:1], i_ol[:1], a_pa[:1], b_pa[:1], noise_p[:1],
           noise_x[:POSITION_SUBSTEPS], p_off[:1], p_stuck[:1], i_lim[:1], out[:1])  # fmt: skip
    t_one = _best(lambda: advance(state0.copy(), *one), max(repeat, 200))
    plant_steps = n * 50

    # the sensor-noise draws of a run with noise (a run without noise draws none)
    def noise():
        rng = np.random.default_rng(0)
        rng.standard_normal(n)
        rng.standard_normal(n * POSITION_SUBSTEPS)

    t_noise = _best(noise, repeat)

    # advance alone under other configurations: what the tuned preset's planner and
    # the estimator cost
    variants = {}
    for label, over in (
        ("tuned, estimator off", {"estimator.enabled": False}),
        (
            "paper, estimator off (peer config)",
            {"controller.preset": "paper", "estimator.enabled": False},
        ),
    ):
        v_args = capture_advance_args(with_overrides(params, over), inputs)

        def run_variant(v_args=v_args):
            advance(v_args[0].copy(), *v_args[1:])

        t_v = _best(run_variant, repeat)
        variants[label] = {"advance_s": t_v, "x_real_time": duration / t_v}
    # the peer's configuration end to end on the same 60 s input
    pcfg = with_overrides(params, {"controller.preset": "paper", "estimator.enabled": False})
    simulate(pcfg, inputs)
    t_paper = _best(lambda: simulate(pcfg, inputs), repeat)
    t_plant = _time_plant_only(state0, cfg, a_pa[0], b_pa[0], n, repeat, 3.0)
    t_plant_sub = _time_plant_only(state0, cfg, a_pa[0], b_pa[0], n, repeat, 0.0)
    subn = subnormal_profile(params, inputs, max(3, repeat // 5))
    return {
        "input": f"lap scenario p_ref, first {n} ticks of {lap_ticks} (60 s)",
        "sim_s": duration,
        "repeat": repeat,
        "simulate_best_s": total,
        "x_real_time": duration / total,
        "advance_only_best_s": t_adv,
        "advance_x_real_time": duration / t_adv,
        "ns_per_plant_substep_advance": 1e9 * t_adv / plant_steps,
        "inputs_init_s": t_inputs,
        "simulation_init_s": t_init,
        "kernel_config_s": t_cfg,
        "design_position_controller_s": t_design,
        "telemetry_init_s": t_tel,
        "advance_1_tick_s": t_one,
        "noise_draws_s": t_noise,
        "advance_variants": variants,
        "simulate_peer_config_best_s": t_paper,
        "simulate_peer_config_x_real_time": duration / t_paper,
        "plant_substeps_only_s": t_plant,
        "plant_substeps_only_subnormal_s": t_plant_sub,
        "subnormals": subn,
    }


def _time_plant_only(
    state0, cfg, a_pa: float, b_pa: float, n_ticks: int, repeat: int, i_low_a: float
) -> float:
    """``bbw.core.kernel._plant_substeps`` alone, called as often as in ``n_ticks`` ticks
    (5 position ticks x 10 substeps each), driven by a 6 A / ``i_low_a`` square wave of
    2 s period. With ``i_low_a = 0`` the piston returns into the dead zone and the
    hydraulic lag decays the pressure geometrically into subnormal numbers; with 3 A
    the piston stays in the operative zone and every number stays normal."""
    from numba import njit

    from bbw.core.kernel import _plant_substeps
    from bbw.core.rates import POSITION_SUBSTEPS

    @njit(cache=False)
    def loop(state, cfg, n, a, b, i_low):
        acc = 0.0
        for k in range(n):
            i_ref = 6.0 if (k // 2000) % 2 == 0 else i_low
            _plant_substeps(state, cfg, i_ref, cfg.current_limit_a, a, b)
            acc += state[3]
        return acc

    a, b = float(a_pa), float(b_pa)
    n_pos = n_ticks * POSITION_SUBSTEPS
    loop(state0.copy(), cfg, 10, a, b, i_low_a)  # compile
    return _best(lambda: loop(state0.copy(), cfg, n_pos, a, b, i_low_a), repeat)


def subnormal_profile(params, inputs, repeat: int) -> dict:
    """Where ``advance`` spends its time on the lap: 1 s chunks, each timed, with the
    number of subnormal entries left in the state; and the same run with entries below
    1e-200 flushed to 0 between chunks (what a flush-to-zero in the kernel would give;
    1e-200 cannot decay to a subnormal within one chunk, so no subnormal is computed)."""
    import numpy as np

    import bbw.core.kernel_state as kernel_mod
    from bbw.core.simulation import Simulation

    names = {
        getattr(kernel_mod, n): n
        for n in dir(kernel_mod)
        if n.startswith("S_") and isinstance(getattr(kernel_mod, n), int)
    }
    tiny = np.finfo(float).tiny

    def run(flush: bool):
        sim = Simulation(params, inputs)
        per_chunk, subnormal, which, p_bar = [], [], set(), []
        t0 = time.perf_counter()
        while not sim.done:
            t = time.perf_counter()
            p_bar.append(sim.step(200)["p_bar"])
            per_chunk.append(time.perf_counter() - t)
            a = np.abs(sim.state)
            sub = np.flatnonzero((a > 0) & (a < tiny))
            subnormal.append(len(sub))
            for idx in sub:
                base = max(k for k in names if k <= idx)
                which.add(names[base] + (f"+{idx - base}" if idx > base else ""))
            if flush:
                sim.state[a < 1e-200] = 0.0
        elapsed = time.perf_counter() - t0
        return elapsed, np.array(per_chunk), np.array(subnormal), which, np.concatenate(p_bar)

    best_plain = best_flush = math.inf
    for _ in range(repeat):
        tp, chunks, sub, which, p_plain = run(False)
        best_plain = min(best_plain, tp)
        tf, _, _, _, p_flush = run(True)
        best_flush = min(best_flush, tf)
    slow = sub > 0
    return {
        "chunked_1s_plain_s": best_plain,
        "chunked_1s_flushed_s": best_flush,
        "seconds_with_subnormal_state": int(slow.sum()),
        "ms_per_second_with_subnormals": float(1e3 * np.median(chunks[slow]))
        if slow.any()
        else None,
        "ms_per_second_without": float(1e3 * np.median(chunks[~slow])),
        "subnormal_state_entries": sorted(which),
        "flush_changes_p_bar_by": float(np.max(np.abs(p_plain - p_flush))),
    }


# --------------------------------------------------------------------------------------
# 3. the python-control peer
# --------------------------------------------------------------------------------------


def peer_constants(params) -> dict:
    """Plant and controller numbers from the parameter tree (SI)."""
    from bbw.core.position_loop import design_position_controller
    from bbw.core.rates import PLANT_DT_S, PRESSURE_DT_S

    plant, ctrl, model = params.plant, params.controller, params.controller.model
    dt_sub = PLANT_DT_S
    pid = design_position_controller(model, crossover_hz=ctrl.position_crossover_hz)
    k_p = 2 * math.pi * ctrl.pressure_bandwidth_hz
    return {
        # plant truth
        "M": plant.equivalent_mass_kg,
        "Q": plant.force_per_amp_n_per_a,
        "c": plant.damping_n_s_per_m,
        "k": plant.spring_n_per_m,
        "A": plant.master_cylinder_area_m2,
        "x_dz": plant.x_dz_mm * 1e-3,
        "stroke": plant.stroke_mm * 1e-3,
        "h": plant.hysteresis_mm * 1e-3,
        "a": plant.a_bar_per_mm2 * 1e11,
        "b": plant.b_bar_per_mm * 1e8,
        "lag_alpha": 1 - math.exp(-dt_sub / plant.pressure_lag_s),
        "cur_alpha": 1 - math.exp(-dt_sub * 2 * math.pi * plant.current_bandwidth_hz),
        "i_max": plant.current_limit_a,
        "dt_sub": dt_sub,
        "dt_pressure": PRESSURE_DT_S,
        # controller (model side)
        "pid": pid.coefficients(),
        "m_i_max": model.current_limit_a,
        "m_x_dz": model.x_dz_mm * 1e-3,
        "m_a": model.a_bar_per_mm2 * 1e11,
        "m_b": model.b_bar_per_mm * 1e8,
        "pi_kp": k_p * model.pressure_lag_s,
        "pi_ki": k_p,
        "p_on": ctrl.p_on_bar * 1e5,
        "p_off": 0.5 * ctrl.p_on_bar * 1e5,
    }


def make_peer(params):
    """The closed loop as python-control discrete nlsys blocks (dt = 1 ms)."""
    import control
    import numpy as np

    from bbw.core.rates import POSITION_DT_S

    c = peer_constants(params)
    dt = POSITION_DT_S

    def plant_update(t, x, u, prm):
        # eq. (1): M x'' = Q i - c x' - k x - A p(x), with the 100 Hz current loop,
        # the play of the map and the first-order hydraulic lag; 10 x 0.1 ms Euler
        pos, vel, cur, prs, xh = x
        i_cmd = min(max(u[0], -c["i_max"]), c["i_max"])
        h = c["h"]
        for _ in range(10):
            cur += (i_cmd - cur) * c["cur_alpha"]
            if pos > xh + h:
                xh = pos - h
            elif pos < xh - h:
                xh = pos + h
            d = xh - c["x_dz"]
            p_static = (c["a"] * d + c["b"]) * d if d > 0 else 0.0
            prs += (p_static - prs) * c["lag_alpha"]
            force = c["Q"] * cur - c["c"] * vel - c["k"] * pos - c["A"] * prs
            vel += force / c["M"] * c["dt_sub"]
            pos += vel * c["dt_sub"]
            if pos < 0.0:
                pos, vel = 0.0, max(vel, 0.0)
            elif pos > c["stroke"]:
                pos, vel = c["stroke"], min(vel, 0.0)
        return np.array([pos, vel, cur, prs, xh])

    def plant_output(t, x, u, prm):
        return np.array([x[0], x[3]])  # measured position (m), pressure (Pa)

    plant = control.nlsys(
        plant_update,
        plant_output,
        dt=dt,
        name="plant",
        inputs=["i_ref"],
        outputs=["x_m", "p_pa"],
        states=["x", "v", "i", "p", "x_h"],
    )

    kp, ki_half, f1b0, f1b1, f1a1, f2b0, f2b1, f2a1 = c["pid"]

    def controller_step(xc, u):
        """(current reference, next controller state) for inputs u = [p_ref, x, p]."""
        (e1, f1m, f2m, integ, sat, pi_int, x_target, target_prev, zone, tick, sat_acc, sat_prev) = (
            xc
        )
        p_ref, x_meas, p_meas = u
        j = int(round(tick)) % 5
        if j == 0:  # pressure loop and FSM at 200 Hz
            sat_prev, sat_acc = sat_acc, 0.0
            target_prev = x_target
            if zone == 0.0 and p_ref > c["p_on"]:
                zone, pi_int = 1.0, 0.0
            elif zone == 1.0 and p_ref <= c["p_off"]:
                zone = 0.0
            if zone == 1.0:
                # paper PI (zero on the hydraulic pole), frozen while the current
                # saturates and until the dead zone is crossed; map inversion eq. (13)
                error = p_ref - p_meas
                if sat_prev == 0.0 and x_meas > c["m_x_dz"]:
                    pi_int += c["pi_ki"] * error * c["dt_pressure"]
                pu = max(c["pi_kp"] * error + pi_int, 0.0)
                a, b = c["m_a"], c["m_b"]
                d = 2 * pu / (b + math.sqrt(b * b + 4 * a * pu)) if pu > 0 else 0.0
                x_target = c["m_x_dz"] + d
            else:
                x_target, pi_int = 0.0, 0.0
        # first-order hold of the 200 Hz target over the 1 kHz ticks
        x_ref = target_prev + (x_target - target_prev) * (j + 1) / 5
        # position PID at 1 kHz (bbw.core.position_loop.position_step)
        err = x_ref - x_meas
        f1 = f1b0 * err + f1b1 * e1 - f1a1 * f1m
        f2 = f2b0 * f1 + f2b1 * f1m - f2a1 * f2m
        inc = kp * ki_half * (f2 + f2m)
        new_int = integ + inc
        raw = kp * f2 + new_int
        lim = c["m_i_max"]
        i_ref, sat = raw, 0.0
        if raw > lim:
            i_ref, sat = lim, 1.0
            if inc > 0:
                new_int = integ
        elif raw < -lim:
            i_ref, sat = -lim, 1.0
            if inc < 0:
                new_int = integ
        sat_acc = max(sat_acc, sat)
        nxt = np.array(
            [
                err,
                f1,
                f2,
                new_int,
                sat,
                pi_int,
                x_target,
                target_prev,
                zone,
                tick + 1,
                sat_acc,
                sat_prev,
            ]
        )
        return i_ref, nxt

    ctrl = control.nlsys(
        lambda t, x, u, prm: controller_step(x, u)[1],
        lambda t, x, u, prm: np.array([controller_step(x, u)[0]]),
        dt=dt,
        name="ctrl",
        inputs=["p_ref_pa", "x_m", "p_pa"],
        outputs=["i_ref"],
        states=[
            "e1",
            "f1",
            "f2",
            "integ",
            "sat",
            "pi_int",
            "x_target",
            "target_prev",
            "zone",
            "tick",
            "sat_acc",
            "sat_prev",
        ],
    )
    loop = control.interconnect(
        [plant, ctrl],
        inplist=["ctrl.p_ref_pa"],
        inputs=["p_ref_pa"],
        outlist=["plant.p_pa", "plant.x_m", "ctrl.i_ref"],
        outputs=["p_pa", "x_m", "i_ref"],
        dt=dt,
        name="closed_loop",
    )
    return loop, plant, ctrl, controller_step, plant_update


def step_reference_2s():
    """The first 2 s of the ``step`` scenario, p_ref in bar at 200 Hz (0->10->5 bar)."""
    import numpy as np

    from bbw.core.params import Params
    from bbw.sessions.scenarios import get_scenario

    _, inputs = get_scenario("step").build(Params())
    return np.asarray(inputs.p_ref_bar[:400], dtype=float)


def peer_bench(repeat: int, kernel_x_rt: float, peer_cfg_x_rt: float) -> dict:
    import control
    import numpy as np

    from bbw.core.params import Params, with_overrides
    from bbw.core.rates import POSITION_SUBSTEPS, PRESSURE_DT_S
    from bbw.core.simulation import Inputs, simulate

    params = with_overrides(Params(), {"controller.preset": "paper", "estimator.enabled": False})
    loop, plant, ctrl, controller_step, plant_update = make_peer(params)
    p200 = step_reference_2s()
    n_pos = POSITION_SUBSTEPS * len(p200)
    t = np.arange(n_pos) * 1e-3
    u = np.repeat(p200, 5) * 1e5  # zero-order hold of the 200 Hz reference, Pa
    x0 = np.zeros(loop.nstates)
    duration = n_pos * 1e-3

    result = {}

    def run_iosys():
        result["resp"] = control.input_output_response(loop, t, u, x0)

    t_io = _best(run_iosys, repeat)
    resp = result["resp"]
    p_peer = np.asarray(resp.outputs[0])[::5] * 1e-5  # at the pressure ticks, bar

    # the same update functions in a plain Python loop (no python-control machinery)
    def run_loop():
        xp = np.zeros(5)
        xc = np.zeros(12)
        p_out = np.empty(n_pos)
        for k in range(n_pos):
            p_out[k] = xp[3]
            i_ref, xc = controller_step(xc, (u[k], xp[0], xp[3]))
            xp = plant_update(None, xp, (i_ref,), None)
        result["loop"] = p_out

    t_loop = _best(run_loop, repeat)
    p_loop = result["loop"][::5] * 1e-5

    # our kernel, same configuration, same input
    tel = simulate(params, Inputs(p200))
    p_ours = tel["p_bar"]
    ours_cfg_s = _best(lambda: simulate(params, Inputs(p200)), 20)

    def at(p, t_s):
        return float(p[int(round(t_s / PRESSURE_DT_S)) - 1])

    checks = []
    for t_s, label in ((1.2, "0->10 bar step, at 1.195 s"), (2.0, "10->5 bar step, at 1.995 s")):
        ours, peer = at(p_ours, t_s), at(p_peer, t_s)
        checks.append(
            {"what": label, "ours_bar": ours, "peer_bar": peer, "diff_pct": 100 * (peer / ours - 1)}
        )
    return {
        "peer_input": "step scenario, first 2 s (0->10 bar at 0.2 s, 10->5 bar at 1.2 s)",
        "peer_config": "controller.preset=paper, estimator.enabled=false (ours and peer)",
        "python_control": control.__version__,
        "repeat": repeat,
        "sim_s": duration,
        "iosys_best_s": t_io,
        "iosys_x_real_time": duration / t_io,
        "plain_loop_best_s": t_loop,
        "plain_loop_x_real_time": duration / t_loop,
        "ours_same_config_same_input_s": ours_cfg_s,
        "ours_same_config_x_real_time": duration / ours_cfg_s,
        "checks": checks,
        "max_abs_diff_bar": float(np.max(np.abs(p_peer - p_ours))),
        "rms_diff_bar": float(np.sqrt(np.mean((p_peer - p_ours) ** 2))),
        "plain_loop_vs_iosys_max_abs_diff_bar": float(np.max(np.abs(p_loop - p_peer))),
        "ratio_lap_vs_iosys": kernel_x_rt / (duration / t_io),
        "ratio_lap_vs_plain_loop": kernel_x_rt / (duration / t_loop),
        "ratio_peer_config_60s_vs_iosys": peer_cfg_x_rt / (duration / t_io),
    }


# --------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON document")
    ap.add_argument("--repeat", type=int, default=30, help="runs of the 60 s lap (best of)")
    ap.add_argument("--peer-repeat", type=int, default=3, help="runs of the peer (best of)")
    ap.add_argument("--cold", action="store_true", help="also time a real JIT compile")
    ap.add_argument(
        "--blas-threads",
        type=int,
        default=1,
        help="OpenBLAS/OpenMP threads (default 1: one core; 0: leave the environment as is)",
    )
    ap.add_argument("--_first-call", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._first_call:
        _first_call_child()
        return 0

    report = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        "load_average_1min": os.getloadavg()[0],
        "first_call_warm_cache": first_call(cold=False),
    }
    if args.cold:
        report["first_call_cold_compile"] = first_call(cold=True)
    report["steady_state"] = ss = steady_state(args.repeat)
    report["peer"] = peer = peer_bench(
        args.peer_repeat, ss["x_real_time"], ss["simulate_peer_config_x_real_time"]
    )
    report["targets"] = {
        "x_real_time_ge": TARGET_X_REAL_TIME,
        "x_real_time_met": ss["x_real_time"] >= TARGET_X_REAL_TIME,
        "ratio_ge": TARGET_RATIO,
        "ratio_met": peer["ratio_lap_vs_iosys"] >= TARGET_RATIO,
        "agreement_within_5pct": all(abs(c["diff_pct"]) <= 5 for c in peer["checks"]),
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0

    def row(label, value):
        print(f"  {label:<52} {value}")

    print(
        f"bbw kernel benchmark (Python {report['python']}, {report['cpus']} CPUs, "
        f"OPENBLAS_NUM_THREADS={report['openblas_num_threads']}, "
        f"load {report['load_average_1min']:.2f})"
    )
    fc = report["first_call_warm_cache"]
    print("first call, fresh process, numba cache as found (1 s input)")
    row("import core + sessions", f"{fc['import_s']:.3f} s")
    row("first simulate (incl. compile/cache load)", f"{fc['first_call_s']:.3f} s")
    row("second simulate (steady)", f"{1e3 * fc['second_call_s']:.2f} ms")
    row(
        "advance: cache hits / misses", f"{fc['advance_cache_hits']} / {fc['advance_cache_misses']}"
    )
    if args.cold:
        cc = report["first_call_cold_compile"]
        print("first call, fresh process, empty NUMBA_CACHE_DIR (real compile)")
        row("first simulate (incl. compile)", f"{cc['first_call_s']:.3f} s")
        row("second simulate (steady)", f"{1e3 * cc['second_call_s']:.2f} ms")
    print(f"steady state: {ss['input']}, best of {ss['repeat']}")
    row(
        "simulate(params, inputs)",
        f"{1e3 * ss['simulate_best_s']:.2f} ms = "
        f"{ss['x_real_time']:.0f}x real time (target >= {TARGET_X_REAL_TIME:.0f}x)",
    )
    row(
        "  advance() alone",
        f"{1e3 * ss['advance_only_best_s']:.2f} ms = "
        f"{ss['advance_x_real_time']:.0f}x "
        f"({ss['ns_per_plant_substep_advance']:.1f} ns/plant step)",
    )
    row("  Simulation.__init__ (kernel_config)", f"{1e3 * ss['simulation_init_s']:.3f} ms")
    row("    kernel_config (incl. PID design, ZOH)", f"{1e3 * ss['kernel_config_s']:.3f} ms")
    row("      design_position_controller", f"{1e3 * ss['design_position_controller_s']:.3f} ms")
    row("  Inputs(p_ref) validation", f"{1e3 * ss['inputs_init_s']:.3f} ms")
    row("  Telemetry(out)", f"{1e3 * ss['telemetry_init_s']:.4f} ms")
    row("  sensor-noise draws if noisy (6 n normals)", f"{1e3 * ss['noise_draws_s']:.3f} ms")
    row("  advance() on 1 tick (dispatch overhead)", f"{1e6 * ss['advance_1_tick_s']:.1f} us")
    for label, v in ss["advance_variants"].items():
        row(
            f"  advance() alone, {label}",
            f"{1e3 * v['advance_s']:.2f} ms = {v['x_real_time']:.0f}x",
        )
    row(
        "  plant substeps alone, 600k x 0.1 ms, 6/3 A",
        f"{1e3 * ss['plant_substeps_only_s']:.2f} ms (all numbers normal)",
    )
    row(
        "  plant substeps alone, 600k x 0.1 ms, 6/0 A",
        f"{1e3 * ss['plant_substeps_only_subnormal_s']:.2f} ms (pressure decays to subnormals)",
    )
    sn = ss["subnormals"]
    row(
        "  lap in 1 s chunks: as is / subnormals flushed",
        f"{1e3 * sn['chunked_1s_plain_s']:.2f} ms / {1e3 * sn['chunked_1s_flushed_s']:.2f} ms "
        f"= {60 / sn['chunked_1s_plain_s']:.0f}x / {60 / sn['chunked_1s_flushed_s']:.0f}x",
    )
    per = sn["ms_per_second_with_subnormals"]
    row(
        "    seconds with subnormal state / cost each",
        f"{sn['seconds_with_subnormal_state']} of 60; "
        + (f"{per:.2f} ms vs {sn['ms_per_second_without']:.2f} ms" if per else "-"),
    )
    row("    subnormal state entries", ", ".join(sn["subnormal_state_entries"]) or "none")
    row("    flush changes p_bar by (max abs)", f"{sn['flush_changes_p_bar_by']:.3g} bar")
    row(
        "simulate(), peer config, same 60 s input",
        f"{1e3 * ss['simulate_peer_config_best_s']:.2f} ms = "
        f"{ss['simulate_peer_config_x_real_time']:.0f}x real time",
    )
    print(f"peer: python-control {peer['python_control']} discrete nlsys, {peer['peer_input']}")
    print(f"      config: {peer['peer_config']}")
    row(
        "input_output_response (interconnect)",
        f"{peer['iosys_best_s']:.3f} s = {peer['iosys_x_real_time']:.2f}x real time",
    )
    row(
        "same update functions, plain Python loop",
        f"{peer['plain_loop_best_s']:.3f} s = {peer['plain_loop_x_real_time']:.2f}x real time",
    )
    row(
        "ours, same config and input",
        f"{1e3 * peer['ours_same_config_same_input_s']:.2f} ms = "
        f"{peer['ours_same_config_x_real_time']:.0f}x real time",
    )
    for c in peer["checks"]:
        row(
            f"p: {c['what']}",
            f"ours {c['ours_bar']:.3f} bar, peer {c['peer_bar']:.3f} bar ({c['diff_pct']:+.2f} %)",
        )
    row(
        "p trace: max |diff| / rms diff",
        f"{peer['max_abs_diff_bar']:.4f} / {peer['rms_diff_bar']:.4f} bar",
    )
    row(
        "speed ratio: ours (60 s lap) / peer (iosys)",
        f"{peer['ratio_lap_vs_iosys']:.0f}x (target >= {TARGET_RATIO:.0f}x)",
    )
    row(
        "speed ratio: ours, peer config (60 s) / peer (iosys)",
        f"{peer['ratio_peer_config_60s_vs_iosys']:.0f}x",
    )
    row(
        "speed ratio: ours (60 s lap) / peer (plain loop)",
        f"{peer['ratio_lap_vs_plain_loop']:.0f}x",
    )
    tg = report["targets"]
    print(
        f"targets: x real time {'met' if tg['x_real_time_met'] else 'NOT met'}, "
        f"ratio {'met' if tg['ratio_met'] else 'NOT met'}, "
        f"agreement {'ok' if tg['agreement_within_5pct'] else 'NOT ok'}"
    )
    return 0


def _pin_blas_threads(argv: list[str]) -> None:
    """Set the BLAS thread count before numpy/scipy are first imported.

    ``kernel_config`` takes the plant's zero-order hold (``scipy.linalg.expm`` on a small
    matrix) at every ``Simulation``; with multi-threaded OpenBLAS on a loaded machine
    each tiny LAPACK call could take ~7 ms instead of ~0.3 ms (the worker threads wait
    for a CPU; measured when the design called ``control.c2d``, which multiplied
    ``kernel_config`` by 6-8). The benchmark is defined on one core.
    """
    n = 1
    for k, arg in enumerate(argv):
        if arg == "--blas-threads" and k + 1 < len(argv):
            n = int(argv[k + 1])
        elif arg.startswith("--blas-threads="):
            n = int(arg.split("=", 1)[1])
    if n > 0:
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[var] = str(n)


if __name__ == "__main__":
    _pin_blas_threads(sys.argv[1:])
    raise SystemExit(main())
