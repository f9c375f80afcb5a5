"""The Python layer around the kernel: inputs, configuration, chunked stepping.

:class:`Simulation` advances the compiled kernel chunk by chunk (:meth:`Simulation.step`),
deriving each chunk's per-tick arrays (reference in Pa, noise, open-loop current) only for
that chunk; :func:`simulate` runs a whole input in one call. The inputs are either held
whole (:class:`Inputs`) or produced block by block as the run asks for them
(:class:`InputStream`): a long run then holds one block and one chunk.
Parameters may change between chunks (:meth:`Simulation.set_params`): the state is kept,
gains and model are rebuilt, the change takes effect at the next pressure-loop tick.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, fields

import numpy as np

from bbw.core.baselines import design_direct_pid, preload_travel_m
from bbw.core.errors import ParameterError, SimulationError
from bbw.core.estimator import rls_init
from bbw.core.fault_injection import inject
from bbw.core.kernel import advance
from bbw.core.kernel_state import (
    S_EVENT,
    S_LAG_S,
    S_PLAY_H,
    S_PLAY_M,
    S_RLS,
    S_SUP,
    STATE_SIZE,
    KernelConfig,
)
from bbw.core.params import Params
from bbw.core.position_loop import design_position_controller
from bbw.core.rates import (
    PLANT_DT_S,
    POSITION_SUBSTEPS,
    PRESSURE_DT_S,
    PRESSURE_RATE_HZ,
)
from bbw.core.strategies import STRATEGY_CODES, strategy_named
from bbw.core.supervisor import SUP_STATE_SIZE, SupervisorConfig, initial_supervisor_state
from bbw.core.telemetry import COLUMN_INDEX, COLUMNS, ZONE_DEAD, Telemetry

__all__ = [
    "PRESSURE_RATE_HZ",
    "InputSource",
    "InputStream",
    "Inputs",
    "Simulation",
    "kernel_config",
    "simulate",
    "supervisor_config",
]

# Initial information of the estimator (bar, mm units): little trust in the model map.
_RLS_INFORMATION0 = 0.01
# Information floor of the regularised forgetting (see bbw.core.estimator).
_RLS_INFORMATION_FLOOR = 2.0
# Fraction of the pressure correction integrator kept at each estimator update.
_CORRECTION_HANDOVER = 0.9


@dataclass(frozen=True)
class Inputs:
    """Everything that drives a run, one value per pressure-loop tick (200 Hz).

    Parameters
    ----------
    p_ref_bar : ndarray, shape (n,)
        Lever pressure reference, bar.
    a_true_bar_per_mm2, b_true_bar_per_mm : ndarray, shape (n,), optional
        The plant's map per tick; default: the plant's constant a and b.
    i_open_loop_a : ndarray, shape (n,), optional
        If given, the loops are bypassed and this current reference drives the plant.
    """

    p_ref_bar: np.ndarray
    a_true_bar_per_mm2: np.ndarray | None = None
    b_true_bar_per_mm: np.ndarray | None = None
    i_open_loop_a: np.ndarray | None = None

    def __post_init__(self) -> None:
        names = [field.name for field in fields(self)]  # every field is an array
        for name in names:
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, np.asarray(value, dtype=float))
        n = len(self.p_ref_bar)
        if n == 0:
            raise SimulationError("p_ref_bar is empty: nothing to simulate")
        for name in names:
            value = getattr(self, name)
            if value is None:
                continue
            if len(value) != n:
                raise SimulationError(f"{name} has {len(value)} samples; p_ref_bar has {n}")
            if not np.all(np.isfinite(value)):
                k = int(np.flatnonzero(~np.isfinite(value))[0])
                raise SimulationError(f"{name}[{k}]={value[k]} is not finite")
        if np.any(self.p_ref_bar < 0):
            k = int(np.flatnonzero(self.p_ref_bar < 0)[0])
            raise SimulationError(f"p_ref_bar[{k}]={self.p_ref_bar[k]} is negative")

    def __len__(self) -> int:
        return len(self.p_ref_bar)

    @property
    def duration_s(self) -> float:
        """Length of the run, s."""
        return len(self) * PRESSURE_DT_S

    @property
    def open_loop(self) -> bool:
        """Whether an open-loop current drives the plant (``i_open_loop_a`` given)."""
        return self.i_open_loop_a is not None

    def window(self, start: int, stop: int) -> Inputs:
        """The inputs of ticks ``start:stop`` (``self`` when that is all of them)."""
        if (start, stop) == (0, len(self)):
            return self
        # slices of checked arrays pass the checks: built without them (a live run takes
        # a window per chunk, and the checks cost as much as a second of the kernel)
        part = object.__new__(Inputs)
        for name in (field.name for field in fields(self)):
            value = getattr(self, name)
            object.__setattr__(part, name, None if value is None else value[start:stop])
        if len(part) == 0:
            raise SimulationError("p_ref_bar is empty: nothing to simulate")
        return part

    def optional_arrays(self) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        """``a_true_bar_per_mm2``, ``b_true_bar_per_mm``, ``i_open_loop_a``."""
        return self.a_true_bar_per_mm2, self.b_true_bar_per_mm, self.i_open_loop_a

    @staticmethod
    def joined(parts: list[Inputs]) -> Inputs:
        """Consecutive inputs (all with the same optional arrays) as one."""
        optional = zip(*(part.optional_arrays() for part in parts), strict=True)
        return Inputs(np.concatenate([part.p_ref_bar for part in parts]),
                      *(None if v[0] is None else np.concatenate(v) for v in optional))


class InputStream:
    """The inputs of a run produced block by block as the run advances.

    :meth:`window` pulls blocks from ``blocks()`` only as far as the ticks it is asked
    for and drops those it has passed, so a run of any length holds about one block. The
    windows of a run come in order; asking for ticks already passed starts ``blocks()``
    again from the beginning (a second run of the same stream).

    Parameters
    ----------
    n_ticks : int
        Ticks of the whole run (the blocks' lengths add up to it).
    blocks : callable
        ``blocks()`` iterates the consecutive blocks (:class:`Inputs`, each checked when it
        is built), all with the same optional arrays.
    open_loop : bool
        Whether the blocks carry an open-loop current (:attr:`Inputs.open_loop`).
    """

    def __init__(
        self, n_ticks: int, blocks: Callable[[], Iterable[Inputs]], *, open_loop: bool = False
    ) -> None:
        if n_ticks <= 0:
            raise SimulationError(f"n_ticks={n_ticks}: nothing to simulate")
        self._n = n_ticks
        self._blocks = blocks
        self.open_loop = open_loop
        self._restart()

    def _restart(self) -> None:
        self._iter: Iterator[Inputs] = iter(self._blocks())
        self._pending: list[Inputs] = []  # blocks not yet passed, in order
        self._start = 0  # tick of the first pending block's first value
        self._end = 0  # ticks pulled so far
        self._given: list[bool] | None = None  # which optional arrays the blocks have

    def _pull(self) -> None:
        block = next(self._iter, None)
        if block is None:
            raise SimulationError(f"the input blocks end at tick {self._end} of {self._n}")
        given = [v is not None for v in block.optional_arrays()]
        self._given = self._given or given
        if given != self._given or block.open_loop != self.open_loop:
            raise SimulationError(f"the input block at tick {self._end} has other arrays")
        self._pending.append(block)
        self._end += len(block)
        if self._end > self._n:
            raise SimulationError(f"the input blocks run past the {self._n} ticks of the run")

    def __len__(self) -> int:
        return self._n

    @property
    def duration_s(self) -> float:
        """Length of the run, s."""
        return self._n * PRESSURE_DT_S

    def window(self, start: int, stop: int) -> Inputs:
        """The inputs of ticks ``start:stop``, ``0 <= start < stop <= len(self)``."""
        if not 0 <= start < stop <= self._n:
            raise SimulationError(f"ticks {start}:{stop} are not in the run's 0:{self._n}")
        if start < self._start:
            self._restart()
        while self._end < stop:
            self._pull()
        while self._start + len(self._pending[0]) <= start:  # passed: dropped
            self._start += len(self._pending.pop(0))
        if self._start + len(self._pending[0]) >= stop:  # within one block
            return self._pending[0].window(start - self._start, stop - self._start)
        parts, at = [], self._start
        for block in self._pending:
            lo, hi = max(start - at, 0), min(stop - at, len(block))
            if lo < hi:
                parts.append(block.window(lo, hi))
            at += len(block)
        return Inputs.joined(parts)


#: The inputs a :class:`Simulation` runs on: held whole or produced block by block.
InputSource = Inputs | InputStream


def kernel_config(params: Params) -> tuple[KernelConfig, np.ndarray]:
    """Derive the kernel's configuration and the position controller's coefficients.

    The map estimator runs under the strategies that have it
    (:attr:`bbw.core.strategies.Strategy.estimator`: ``direct-pid`` and ``hybrid``, the
    designs of refs. [18], [19], do not adapt); ``no-retract`` is the adaptive cascade with its rest
    position at ``x_dz`` plus the model-map travel of ``no_retract_preload_bar``.
    """
    plant, ctrl, est = params.plant, params.controller, params.estimator
    model = ctrl.model
    strategy = ctrl.strategy
    dpid_kp = dpid_ki = dpid_kd = dpid_tf = 0.0
    if strategy == "direct-pid":
        try:
            dpid = design_direct_pid(
                model,
                bandwidth_hz=ctrl.direct_pid_bandwidth_hz,
                working_point_bar=ctrl.direct_pid_working_point_bar,
            )
        except ValueError as exc:
            raise ParameterError(
                "controller.direct_pid_bandwidth_hz", ctrl.direct_pid_bandwidth_hz,
                f"a bandwidth the direct PID can reach on the controller's model ({exc})",
            ) from None
        dpid_kp, dpid_ki, dpid_kd, dpid_tf = (
            dpid.kp_a_per_pa, dpid.ki_a_per_pa_s, dpid.kd_a_s_per_pa, dpid.tf_s
        )
    rest_position_m = 0.0
    if strategy == "no-retract":
        rest_position_m = model.x_dz_mm * 1e-3 + preload_travel_m(
            model, ctrl.no_retract_preload_bar
        )
    adapts = est.enabled and strategy_named(strategy).estimator
    dt_plant = PLANT_DT_S
    pid = design_position_controller(model, crossover_hz=ctrl.position_crossover_hz)
    k_p = 2 * math.pi * ctrl.pressure_bandwidth_hz
    k_c = 2 * math.pi * ctrl.correction_bandwidth_hz
    lead_alpha = math.exp(-PRESSURE_DT_S / ctrl.lead_filter_s)
    cfg = KernelConfig(
        mass_kg=plant.equivalent_mass_kg,
        force_per_amp_n_per_a=plant.force_per_amp_n_per_a,
        damping_n_s_per_m=plant.damping_n_s_per_m,
        spring_n_per_m=plant.spring_n_per_m,
        area_m2=plant.master_cylinder_area_m2,
        x_dz_m=plant.x_dz_mm * 1e-3,
        stroke_m=plant.stroke_mm * 1e-3,
        hysteresis_m=plant.hysteresis_mm * 1e-3,
        lag_alpha=1.0 - math.exp(-dt_plant / plant.pressure_lag_s),
        current_alpha=1.0 - math.exp(-dt_plant * 2 * math.pi * plant.current_bandwidth_hz),
        current_limit_a=plant.current_limit_a,
        p_quantum_pa=plant.pressure_quantum_bar * 1e5,
        x_quantum_m=plant.position_quantum_mm * 1e-3,
        m_mass_kg=model.equivalent_mass_kg,
        m_force_per_amp_n_per_a=model.force_per_amp_n_per_a,
        m_damping_n_s_per_m=model.damping_n_s_per_m,
        m_spring_n_per_m=model.spring_n_per_m,
        m_area_m2=model.master_cylinder_area_m2,
        m_x_dz_m=model.x_dz_mm * 1e-3,
        m_lag_s=model.pressure_lag_s,
        lag_estimation=1.0 if ctrl.preset == "tuned" and ctrl.lag_estimation else 0.0,
        play_estimation=1.0 if ctrl.preset == "tuned" and ctrl.play_estimation else 0.0,
        m_current_limit_a=model.current_limit_a,
        m_hysteresis_m=model.hysteresis_mm * 1e-3,
        play_rate=ctrl.play_compensation_rate if ctrl.preset == "tuned" else 0.0,
        tuned=1.0 if ctrl.preset == "tuned" else 0.0,
        # the caution relaxes with the estimator's updates: without an estimator, none
        caution_stiffness=ctrl.caution_stiffness if ctrl.preset == "tuned" and adapts else 1.0,
        confidence_rate=ctrl.confidence_rate,
        caution_softening=ctrl.caution_softening,
        pi_kp=k_p * model.pressure_lag_s,
        pi_ki=k_p,
        corr_kp=k_c * model.pressure_lag_s,
        corr_ki=k_c,
        # scheduled on the estimator's confidence, like the caution: without one, none
        corr_caution_ratio=(
            ctrl.cautious_correction_bandwidth_hz / ctrl.correction_bandwidth_hz
            if ctrl.preset == "tuned" and adapts else 1.0
        ),
        corr_handover=_CORRECTION_HANDOVER if ctrl.preset == "tuned" else 1.0,
        lead_alpha=lead_alpha,
        lead_gain=ctrl.lead_time_factor * model.pressure_lag_s / PRESSURE_DT_S * (1 - lead_alpha),
        lead_max_pa=ctrl.lead_max_bar * 1e5,
        planning_force_n=min(ctrl.planning_current_a, model.current_limit_a)
        * model.force_per_amp_n_per_a,
        approach_time_s=ctrl.approach_time_s,
        p_on_pa=ctrl.p_on_bar * 1e5,
        p_off_pa=0.5 * ctrl.p_on_bar * 1e5,
        est_enabled=1.0 if adapts else 0.0,
        est_information0=_RLS_INFORMATION0,
        est_mu=est.forgetting,
        est_floor=_RLS_INFORMATION_FLOOR,
        est_deadband_bar=est.deadband_bar,
        est_error_scale_bar=est.error_forgetting_bar if ctrl.preset == "tuned" else 0.0,
        est_min_p_bar=est.min_pressure_bar,
        est_min_spread_mm2=est.min_excitation_mm**2,
        est_b_min=est.b_min_bar_per_mm,
        est_b_max=est.b_max_bar_per_mm,
        est_a_min=est.a_min_bar_per_mm2,
        est_a_max=est.a_max_bar_per_mm2,
        open_loop=0.0,
        strategy=STRATEGY_CODES[strategy],
        dpid_kp=dpid_kp,
        dpid_ki_dt=dpid_ki * PRESSURE_DT_S,
        dpid_kd_gain=dpid_kd / (dpid_tf + PRESSURE_DT_S),
        dpid_alpha=dpid_tf / (dpid_tf + PRESSURE_DT_S),
        hyb_switch_fraction=ctrl.hybrid_switch_fraction,
        hyb_switch_min_pa=ctrl.hybrid_switch_min_bar * 1e5,
        hyb_release_pa=ctrl.hybrid_release_bar * 1e5,
        rest_position_m=rest_position_m,
    )
    return cfg, pid.coefficients()


def supervisor_config(params: Params) -> SupervisorConfig:
    """The fault supervisor's thresholds in SI units and ticks (:mod:`bbw.core.supervisor`)."""
    sup, model = params.supervisor, params.controller.model
    return SupervisorConfig(
        enabled=1.0 if sup.enabled else 0.0,
        ref_min_pa=-0.5e5,
        ref_max_pa=sup.max_reference_bar * 1e5,
        ref_timeout_ticks=sup.reference_timeout_s / PRESSURE_DT_S,
        ref_release_pa_per_tick=sup.release_rate_bar_per_s * 1e5 * PRESSURE_DT_S,
        p_min_pa=-2e5,
        p_max_pa=sup.max_pressure_bar * 1e5,
        p_step_pa=sup.pressure_step_bar * 1e5,
        stuck_samples=float(sup.stuck_samples),
        stuck_travel_m=sup.stuck_travel_mm * 1e-3,
        obs_w_rad_per_s=2 * math.pi * sup.observer_bandwidth_hz,
        obs_zeta=0.8,
        force_thr_pa=sup.force_residual_bar * 1e5,
        force_rel=sup.force_residual_fraction,
        force_damping_tol=sup.damping_tolerance,
        force_mass_tol=sup.mass_tolerance,
        force_gain_tol=sup.force_constant_tolerance,
        # supervisor.force_noise_sigmas RMS of M w^2 s / A, s = sqrt(SUP_XNOISE_SLOW / 6)
        force_noise_pa_per_m=sup.force_noise_sigmas * model.equivalent_mass_kg
        * (2 * math.pi * sup.observer_bandwidth_hz) ** 2
        / (model.master_cylinder_area_m2 * math.sqrt(6.0)),
        x_min_m=-0.5e-3,
        x_max_m=(model.stroke_mm + 0.5) * 1e-3,
        x_jump_m=sup.position_jump_mm * 1e-3,
        x_noise_m=sup.position_noise_mm * 1e-3,
        x_noise_alpha=0.05,
        x_filter_alpha=1.0 - math.exp(-2 * math.pi * sup.position_filter_hz * PRESSURE_DT_S
                                      / POSITION_SUBSTEPS),
        i_err_a=sup.current_error_a,
        i_flat_a=0.1,
        i_samples=float(sup.current_samples),
        i_fault_a=sup.current_fault_fraction * model.current_limit_a,
        map_thr_pa=sup.map_residual_bar * 1e5,
        map_rel=sup.map_residual_fraction,
        map_ticks=float(sup.map_ticks),
        hold_ticks=sup.hold_s / PRESSURE_DT_S,
    )


def initial_state(params: Params) -> np.ndarray:
    """State at rest: piston retracted, no pressure, estimates = the controller's model."""
    state = np.zeros(STATE_SIZE)
    state[S_EVENT] = -1.0
    state[S_LAG_S] = params.controller.model.pressure_lag_s
    state[S_PLAY_M] = state[S_PLAY_H] = params.controller.model.hysteresis_mm * 1e-3
    model = params.controller.model
    state[S_RLS : S_RLS + 5] = rls_init(model.b_bar_per_mm, model.a_bar_per_mm2, _RLS_INFORMATION0)
    state[S_SUP : S_SUP + SUP_STATE_SIZE] = initial_supervisor_state(
        model.b_bar_per_mm, model.a_bar_per_mm2, model.current_limit_a
    )
    assert ZONE_DEAD == 0
    return state


#: Most unit normals drawn at once when a stream skips ahead (bounds the memory of a skip).
_SKIP_DRAWS = 1 << 16


class _NormalStream:
    """Unit normals of one seeded generator, drawn in order a slice at a time.

    ``draw(start, stop)`` returns the values ``start:stop`` of the sequence the generator
    would give in one call (numpy's ``Generator.standard_normal`` keeps no buffered
    value, so drawing in pieces continues the same stream); values before ``start`` not
    yet drawn are drawn and dropped. Slices must be asked for in increasing order.

    Parameters
    ----------
    seed : int or sequence of int
        Seed of ``numpy.random.default_rng``.
    skip : int
        Values drawn and dropped first (the stream starts after them).
    """

    def __init__(self, seed: int | list[int], skip: int = 0) -> None:
        self._rng = np.random.default_rng(seed)
        self._drawn = 0  # the skipped values are drawn with the first slice
        self._origin = skip

    def _skip_to(self, position: int) -> None:
        while self._drawn < position:
            k = min(position - self._drawn, _SKIP_DRAWS)
            self._rng.standard_normal(k)
            self._drawn += k

    def draw(self, start: int, stop: int) -> np.ndarray:
        """Values ``start:stop`` of the stream (``start`` at or after the last ``stop``)."""
        if start + self._origin < self._drawn:
            raise SimulationError(f"noise values from {start} were already drawn")
        self._skip_to(start + self._origin)
        self._drawn += stop - start
        return self._rng.standard_normal(stop - start)

    def scaled(self, start: int, stop: int, std: float) -> np.ndarray:
        """Values ``start:stop`` of the stream times ``std``; zeros for ``std`` 0, without
        drawing them (a later :meth:`draw` draws and drops them: the stream is the same)."""
        if std == 0.0:
            return np.zeros(stop - start)
        return self.draw(start, stop) * std


class Simulation:
    """A closed-loop run that can be advanced chunk by chunk.

    Parameters
    ----------
    params : Params
        The parameter tree.
    inputs : Inputs or InputStream
        Reference and plant-map schedules, one value per pressure-loop tick.
    """

    def __init__(self, params: Params, inputs: InputSource) -> None:
        self.inputs = inputs
        n = len(inputs)
        # unit-variance noise, drawn a chunk at a time and scaled by the parameters in
        # force at each step: one generator gives the pressure noise of every tick, then
        # the position noise of every position tick (the streams of a single draw of each)
        seed = params.scenario.seed
        self._noise_p = _NormalStream(seed)
        self._noise_x = _NormalStream(seed, skip=n)
        # the noise of an injected position-noise fault, drawn only while that is the fault kind
        self._noise_fault = _NormalStream([seed, 1])
        self.state = initial_state(params)
        self.tick = 0
        self.params = params
        self.set_params(params)

    def set_params(self, params: Params) -> None:
        """Use ``params`` from the next pressure-loop tick on; the state is kept.

        A change of the controller's model map (``controller.model.a_bar_per_mm2``,
        ``controller.model.b_bar_per_mm``) re-seeds the estimates with it.
        """
        cfg, coef = kernel_config(params)
        if self.inputs.open_loop:
            cfg = cfg._replace(open_loop=1.0)
        self._scfg = supervisor_config(params)
        old, new = self.params.controller.model, params.controller.model
        if (old.a_bar_per_mm2, old.b_bar_per_mm) != (new.a_bar_per_mm2, new.b_bar_per_mm):
            self.state[S_RLS] = new.b_bar_per_mm
            self.state[S_RLS + 1] = new.a_bar_per_mm2
        self.params = params
        self._cfg = cfg
        self._coef = coef

    def _fault_unit_noise(self, sub: slice) -> np.ndarray:
        """Unit-variance noise of the position ticks ``sub`` for
        ``fault.kind=position-noise`` (empty for any other fault)."""
        if self.params.fault.kind != "position-noise":
            return np.zeros(0)
        return self._noise_fault.draw(sub.start, sub.stop)

    @property
    def done(self) -> bool:
        """True once every tick of the input has been simulated."""
        return self.tick >= len(self.inputs)

    def step(self, n_ticks: int) -> Telemetry:
        """Advance by up to ``n_ticks`` pressure-loop ticks and return their telemetry."""
        if n_ticks < 0:
            raise SimulationError(f"n_ticks={n_ticks} must be non-negative")
        lo = self.tick
        hi = min(lo + n_ticks, len(self.inputs))
        n = hi - lo
        out = np.empty((n, len(COLUMNS)))
        if n == 0:
            return Telemetry(out)
        inputs = self.inputs.window(lo, hi)
        plant = self.params.plant
        a, b = inputs.a_true_bar_per_mm2, inputs.b_true_bar_per_mm
        a_pa = np.full(n, plant.a_bar_per_mm2 * 1e11) if a is None else a * 1e11
        b_pa = np.full(n, plant.b_bar_per_mm * 1e8) if b is None else b * 1e8
        sub = slice(lo * POSITION_SUBSTEPS, hi * POSITION_SUBSTEPS)
        noise_x = self._noise_x.scaled(sub.start, sub.stop, plant.position_noise_mm * 1e-3)
        i_ol = inputs.i_open_loop_a
        fault = inject(
            self.params.fault, np.arange(lo, hi) * PRESSURE_DT_S,
            np.ascontiguousarray(inputs.p_ref_bar, dtype=np.float64) * 1e5,
            plant.current_limit_a, POSITION_SUBSTEPS, self._fault_unit_noise(sub),
        )
        advance(
            self.state,
            self._cfg,
            self._scfg,
            self._coef,
            fault.p_ref_pa,
            np.zeros(n) if i_ol is None else np.ascontiguousarray(i_ol),
            a_pa if fault.map_factor is None else a_pa * fault.map_factor,
            b_pa if fault.map_factor is None else b_pa * fault.map_factor,
            self._noise_p.scaled(lo, hi, plant.pressure_noise_bar * 1e5),
            noise_x if fault.x_error_m is None else noise_x + fault.x_error_m,
            fault.p_offset_pa,
            fault.p_stuck,
            fault.i_limit_a,
            out,
        )
        out[:, COLUMN_INDEX["fault_injected"]] = fault.injected
        self.tick = hi
        return Telemetry(out)

    def run(self) -> Telemetry:
        """Advance to the end of the input."""
        return self.step(len(self.inputs) - self.tick)


def simulate(params: Params, inputs: InputSource) -> Telemetry:
    """Run ``inputs`` through the closed loop in one call."""
    return Simulation(params, inputs).run()
