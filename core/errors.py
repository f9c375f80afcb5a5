"""Exception tree of the ``core`` package.

Every error raised on purpose by ``core`` derives from :class:`CoreError`, so a caller
can catch the whole family in one place (the CLI exits 2 on a :class:`ParameterError`
and 1 on any other, the API answers a :class:`ParameterError` with HTTP 422).
"""

from __future__ import annotations

__all__ = ["CoreError", "ParameterError", "SimulationError"]


class CoreError(Exception):
    """Root of every error raised on purpose by :mod:`bbw.core`."""


class ParameterError(CoreError, ValueError):
    """A parameter name or value that the parameter tree does not accept.

    Parameters
    ----------
    name : str
        Dotted name of the parameter, e.g. ``"plant.x_dz_mm"``.
    value : object
        The value that was rejected, as given.
    allowed : str
        What would have been accepted, e.g. ``"0.5 <= value <= 5 mm"``.
    """

    def __init__(self, name: str, value: object, allowed: str) -> None:
        self.name = name
        self.value = value
        self.allowed = allowed
        super().__init__(f"{name}={value!r} is not allowed: {allowed}")


class SimulationError(CoreError):
    """A simulation that cannot be run with the inputs it was given."""
