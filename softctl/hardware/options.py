"""Checking driver options, which arrive as strings from ``--opt KEY=VALUE`` or as numbers."""
from __future__ import annotations

import math

import numpy as np

from ..errors import ParameterError


def number(driver: str, name: str, value, kind=float, lo=None, hi=None):
    """``value`` as a float (or int with ``kind=int``) inside ``[lo, hi]``.

    Raises :class:`ParameterError` naming the driver, option, value and the limits.
    """
    try:
        v = float(value)
        if kind is int:
            if not v.is_integer():
                raise ValueError
            v = int(v)
    except (TypeError, ValueError):
        raise ParameterError(f"{driver}: option {name}={value!r} is not "
                             f"{'an integer' if kind is int else 'a number'}") from None
    if not math.isfinite(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
        lims = f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
        raise ParameterError(f"{driver}: option {name}={value!r} must be finite and within {lims}")
    return v


def per_channel(driver: str, name: str, value, n: int) -> np.ndarray:
    """One value for every channel, or a comma list / sequence of ``n`` values -> array (n,)."""
    items = value.split(",") if isinstance(value, str) else np.atleast_1d(value)
    arr = np.array([number(driver, name, v) for v in items], dtype=float)
    if arr.size == 1:
        arr = np.full(n, arr[0])
    if arr.shape != (n,):
        raise ParameterError(f"{driver}: option {name} has {arr.size} values, expected 1 or {n}")
    return arr
