"""Unit conversion at the edges (CLI, drivers). Inside the library everything is SI: Pa gauge."""
from __future__ import annotations

import numpy as np

from .errors import UnknownNameError

#: Pascal per unit, for every pressure unit accepted at the edges.
PRESSURE_UNITS: dict[str, float] = {"Pa": 1.0, "kPa": 1e3, "MPa": 1e6, "bar": 1e5, "mbar": 1e2}


def pressure_scale(unit: str) -> float:
    """Pascal per ``unit``; raises :class:`UnknownNameError` for an unknown unit."""
    try:
        return PRESSURE_UNITS[unit]
    except KeyError:
        raise UnknownNameError(
            f"unknown pressure unit {unit!r}; allowed: {', '.join(PRESSURE_UNITS)}") from None


def to_pa(value, unit: str):
    """Convert ``value`` given in ``unit`` to Pa (scalars or arrays)."""
    return np.asarray(value, dtype=float) * pressure_scale(unit)


def from_pa(value, unit: str):
    """Convert ``value`` in Pa to ``unit``."""
    return np.asarray(value, dtype=float) / pressure_scale(unit)
