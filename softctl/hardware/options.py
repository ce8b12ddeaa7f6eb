"""Checks at the driver edge: options (strings from ``--opt KEY=VALUE``, or numbers) and set-points."""
from __future__ import annotations

import math

import numpy as np

from ..errors import LimitError, ParameterError, ShapeError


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


def per_channel(driver: str, name: str, value, n: int, unit: str = "", lo: float | None = None,
                strict: bool = False) -> np.ndarray:
    """One value for every channel, or a comma list / sequence of ``n`` values -> array (n,).

    Every value must be finite and, with ``lo``, ``>= lo`` (``> lo`` with ``strict``);
    the error names the channel (1-based), the value, its unit and the limit.
    """
    items = value.split(",") if isinstance(value, str) else np.atleast_1d(value)
    try:
        arr = np.array([float(v) for v in items], dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"{driver}: option {name}={value!r} must be a number or {n} "
                             "comma-separated numbers") from None
    if arr.size == 1:
        arr = np.full(n, arr[0])
    if arr.shape != (n,):
        raise ParameterError(f"{driver}: option {name} has {arr.size} values, expected 1 or {n}")
    ok = np.isfinite(arr)
    if lo is not None:
        ok &= (arr > lo) if strict else (arr >= lo)
    if not ok.all():
        c = int(np.flatnonzero(~ok)[0])
        limit = f" and {'>' if strict else '>='} {lo:g}" if lo is not None else ""
        raise ParameterError(f"{driver}: {name} of channel {c + 1} = {float(arr[c])} {unit} must be finite{limit}"
                             .replace("  ", " "))
    return arr


def check_setpoints(driver: str, pressures, limits) -> np.ndarray:
    """Set-points (Pa) as an array of the limits' shape, finite and inside ``limits``.

    The safety layer is the main guard; drivers check again so that no caller can send
    what the device must not get. Raises :class:`ShapeError` or :class:`LimitError`
    (naming the channel 1-based).
    """
    lo, hi = limits
    p = np.asarray(pressures, dtype=float)
    if p.shape != np.shape(lo):
        raise ShapeError(f"{driver}: pressures must have shape {np.shape(lo)}, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise LimitError(f"{driver}: pressures must be finite, got {p.tolist()}")
    bad = np.flatnonzero((p < lo) | (p > hi))
    if bad.size:
        i = int(bad[0])
        raise LimitError(f"{driver}: channel {i + 1} set-point {p[i]:g} Pa outside "
                         f"[{lo[i]:g}, {hi[i]:g}] Pa")
    return p


def rated_limits(driver: str, n: int, rated, p_min=None, p_max=None) -> tuple[np.ndarray, np.ndarray]:
    """A driver's ``limits``: the device's rated range, narrowed (never widened) by options.

    Parameters
    ----------
    driver : driver name, for messages
    n : number of channels
    rated : ``(lo, hi)`` the device's rated range, Pa gauge (scalars or (n,) arrays), as the
        driver's documentation or the vendor's data sheet gives it
    p_min, p_max : the user's options (None: the rated value), one value or a comma list /
        sequence of ``n`` values, Pa

    Returns ``(lo, hi)`` arrays of shape (n,). A value outside the rated range raises
    :class:`ParameterError` naming the channel (1-based), the value and the rated limit;
    so does ``p_min >= p_max``.
    """
    rlo = np.broadcast_to(np.asarray(rated[0], float), (n,)).copy()
    rhi = np.broadcast_to(np.asarray(rated[1], float), (n,)).copy()
    lo = rlo if p_min is None else per_channel(driver, "p_min", p_min, n, "Pa")
    hi = rhi if p_max is None else per_channel(driver, "p_max", p_max, n, "Pa")
    for name, v, bad in (("p_min", lo, lo < rlo), ("p_max", hi, hi > rhi),
                         ("p_min", lo, lo > rhi), ("p_max", hi, hi < rlo)):
        if bad.any():
            c = int(np.flatnonzero(bad)[0])
            raise ParameterError(f"{driver}: {name} = {v[c]:g} Pa on channel {c + 1} is outside the device's "
                                 f"rated range [{rlo[c]:g}, {rhi[c]:g}] Pa; options may only narrow it")
    bad = ~(lo < hi)
    if bad.any():
        c = int(np.flatnonzero(bad)[0])
        raise ParameterError(f"{driver}: p_min = {lo[c]:g} Pa must be below p_max = {hi[c]:g} Pa "
                             f"(channel {c + 1})")
    return lo, hi


def index_list(driver: str, name: str, value, n: int) -> tuple[int, ...]:
    """Device addresses (slots, segments) numbered ``0 .. n-1`` as the vendor numbers them:
    ``"0,1,2"``, a range ``"0-2"``, an int or a sequence -> tuple, increasing, without repeats.

    Raises :class:`ParameterError` naming the option, the value and the allowed range. A list
    out of increasing order is refused, not sorted: a driver's channels follow its addresses in
    increasing order, and a user who lists ``2,0`` expects channel 0 on address 2; the order of
    channels to bellows is the channel map's (``--opt channel_map=...``, a ``[wiring]`` table).
    """
    items = []
    parts = value.split(",") if isinstance(value, str) else np.atleast_1d(value).tolist()
    try:
        for part in parts:
            if isinstance(part, str) and "-" in part.strip()[1:]:
                a, b = part.split("-", 1)
                items.extend(range(int(a), int(b) + 1))
            else:
                f = float(part)
                if not f.is_integer():
                    raise ValueError
                items.append(int(f))
    except (TypeError, ValueError):
        raise ParameterError(f"{driver}: option {name}={value!r}: give numbers 0..{n - 1}, "
                             "e.g. 0,1,2 or 0-2") from None
    bad = [s for s in items if not 0 <= s < n]
    if bad or not items:
        raise ParameterError(f"{driver}: option {name}={value!r}: numbered 0..{n - 1}"
                             + (f", got {bad[0]}" if bad else ""))
    if len(set(items)) != len(items):
        raise ParameterError(f"{driver}: option {name}={value!r} names a number twice")
    if items != sorted(items):
        raise ParameterError(f"{driver}: option {name}={value!r} is not in increasing order; the channels "
                             f"follow the {name} in increasing order ({','.join(map(str, sorted(items)))}): "
                             "list them so, and give the order of the bellows with a channel map (channel_map=...)")
    return tuple(items)
