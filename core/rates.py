"""The rates of the controller and of the simulation: one definition of each tick.

The pressure loop, the supervisor, the estimator and the telemetry run at 200 Hz
(:data:`PRESSURE_DT_S`), the position loop at 1 kHz, the plant is integrated at 10 kHz.
"""

from __future__ import annotations

__all__ = [
    "PLANT_DT_S",
    "PLANT_SUBSTEPS",
    "POSITION_DT_S",
    "POSITION_SUBSTEPS",
    "PRESSURE_DT_S",
    "PRESSURE_RATE_HZ",
]

#: Pressure-loop tick, s (200 Hz): also the telemetry's sample interval.
PRESSURE_DT_S = 5e-3
#: Rate of the pressure loop and of the telemetry, Hz.
PRESSURE_RATE_HZ = 1.0 / PRESSURE_DT_S
#: Position-loop ticks per pressure-loop tick (1 kHz).
POSITION_SUBSTEPS = 5
#: Plant integration steps per position-loop tick (10 kHz).
PLANT_SUBSTEPS = 10
#: Position-loop tick, s.
POSITION_DT_S = PRESSURE_DT_S / POSITION_SUBSTEPS
#: Plant integration step, s.
PLANT_DT_S = POSITION_DT_S / PLANT_SUBSTEPS
