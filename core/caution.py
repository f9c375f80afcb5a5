"""Caution of the tuned preset: the map the controller plans against while the
estimator has not earned its confidence.

The estimator's confidence (``S_CONFIDENCE`` in :mod:`bbw.core.kernel_state`, in
[0, 1]) grows by ``confidence_rate`` of what is left with every estimator update and
falls to 0 on a map change the supervisor reports. At zero confidence the controller
plans, inverts and feeds forward with a map ``caution_stiffness`` times the estimate
(a first contact against a stiffer map than expected does not over-brake), relaxing
to the estimate itself as the confidence grows; the correction PI's bandwidth rises
with it from ``corr_caution_ratio`` of its own. At the start of a braking event the
confidence is cut in proportion to how much the estimate softened during the last one;
when it softened by more than :data:`KNOCK_OFF_SOFTENING` from estimates the
estimator had earned (a knock-off it followed, which the next application undoes), the
event starts from those estimates instead, with the information of a fresh start so
that a softening that stays is re-learnt within the rise (and accepted the next time).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from bbw.core.kernel_state import S_CONFIDENCE, S_MAP_EVENT_START, S_P_EVENT_START, KernelConfig
from bbw.core.supervisor import COMPARE_TRAVEL_MM

#: Softening of the estimate over one event (at COMPARE_TRAVEL_MM) beyond which the
#: next event starts from the estimates of the last one's start. The knock-off's 1.4x
#: travel softens the nominal map there by 42 %; a stint's heating (bbw.core.map_drift:
#: 1.5 K per bar s, 1e-3 travel per K) softens it by about 2.5 % over a 10 bar, 1 s event.
KNOCK_OFF_SOFTENING = 0.2
#: Confidence the estimates at the last event's start must have had to be restored (a
#: first event softens the model's prior, which is no knock-off).
KNOCK_OFF_TRUST = 0.5

__all__ = [
    "KNOCK_OFF_SOFTENING",
    "KNOCK_OFF_TRUST",
    "begin_event_caution",
    "caution_factor",
    "correction_scale",
    "gain_confidence",
]


@njit(cache=True)
def begin_event_caution(state: np.ndarray, cfg: KernelConfig, rls: np.ndarray) -> None:
    """At the start of a braking event: if the estimate softened during the last one,
    lose confidence in proportion, so that this event is planned against a stiffer map;
    after a knock-off (module docstring) restore the estimates of the last event's start
    instead. ``rls`` is the estimator's slots of ``state``."""
    d = COMPARE_TRAVEL_MM
    last = state[S_MAP_EVENT_START : S_MAP_EVENT_START + 3]
    p_now = rls[0] * d + rls[1] * d * d
    p_start = state[S_P_EVENT_START]
    restored = False
    if p_start > p_now > 0.0:
        drop = 1.0 - p_now / p_start
        if drop > KNOCK_OFF_SOFTENING and last[2] >= KNOCK_OFF_TRUST:
            # a knock-off: the earned estimates from before it are back, re-learnt quickly
            # should the softer map stay
            rls[0] = last[0]
            rls[1] = last[1]
            rls[2] = cfg.est_information0
            rls[3] = 0.0
            rls[4] = cfg.est_information0
            p_now = p_start
            restored = True
        else:
            state[S_CONFIDENCE] *= 1.0 - min(drop / cfg.caution_softening, 1.0)
    state[S_P_EVENT_START] = p_now
    last[0] = rls[0]
    last[1] = rls[1]
    # restored estimates are not restored twice: a softening that stays is accepted
    last[2] = 0.0 if restored else state[S_CONFIDENCE]


@njit(cache=True, inline="always")
def gain_confidence(state: np.ndarray, cfg: KernelConfig) -> None:
    """After an estimator update: ``confidence_rate`` of the confidence still missing."""
    state[S_CONFIDENCE] += (1.0 - state[S_CONFIDENCE]) * cfg.confidence_rate


@njit(cache=True)
def correction_scale(state: np.ndarray, cfg: KernelConfig) -> float:
    """Factor on the correction PI's gains (its bandwidth): ``corr_caution_ratio`` at
    zero confidence, where the mismatch the estimator cannot exclude is widest and the
    sampled-data certificate needs the lower bandwidth, rising to 1 with the confidence."""
    return float(cfg.corr_caution_ratio + (1.0 - cfg.corr_caution_ratio) * state[S_CONFIDENCE])


@njit(cache=True)
def caution_factor(state: np.ndarray, cfg: KernelConfig) -> float:
    """Factor on the estimated map the controller plans, inverts and feeds forward with:
    ``caution_stiffness`` at zero confidence, relaxing to 1 as the estimator gains it."""
    return float(1.0 + (cfg.caution_stiffness - 1.0) * (1.0 - state[S_CONFIDENCE]))
