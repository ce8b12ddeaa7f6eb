"""Excitation plans: pressure sequences that let a calibration see every term.

An ordinary tracking log moves only the pressure patterns the controller needs
(:mod:`~.excitation`); a plan moves every bellows on its own. :func:`make_plan`
writes, per *segment* (unloaded; and, with a known weight, a loaded one):

* random-level steps per bellows (a multi-level PRBS): every ``hold`` s (default
  0.6 s, several valve time constants, so the arm is quasi-static as the model is) each
  bellows gets a new level drawn independently and uniformly from its pressure
  range less a 5 % margin at each end, so all patterns (``mean``, ``cos1``, ``sin1``
  and the higher ones) are excited with similar variance and the pressure box is
  covered up to its corners, where an affine correction is largest;
* levels whose pose leaves the arm's limits (length within the inner 90 % of
  ``[length_min, length_max]``, bending below 90 % of ``alpha_max``, evaluated with
  the nominal model and the segment's payload, including every sample of the ramps)
  are drawn again;
* transitions ramped at 90 % of the slew limit (the safety layer's, per bellows), and
  every segment starts and ends at 0 Pa (vented: where a weight can be hung), with
  ``rest`` s at 0 at both ends.

So everything the plan asks for passes the safety layer unchanged: inside the limits,
within the slew limit, starting from the vented state. The file is a pressure program
(:mod:`softctl.control.program`) with the segment's known payload in its ``payload``
column; ``softctl calibrate run`` plays one segment per run of the loop.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..control.program import PressureProgram, Program, check_program, read_program
from ..errors import InputError, LimitError

SIGNALS = ("steps",)
MARGIN = 0.05
SLEW_FRACTION = 0.9
POSE_FRACTION = 0.9
#: plans longer than this are refused (a typo in --duration), s
MAX_DURATION = 3600.0


@dataclass(frozen=True)
class Segment:
    """Rows ``start:stop`` of a plan with one known payload (kg)."""

    index: int
    start: int
    stop: int
    payload: float
    duration: float


@dataclass(frozen=True)
class Plan:
    """An excitation plan: a :class:`~softctl.control.program.Program` cut into segments."""

    program: Program

    @property
    def t(self):
        return self.program.t

    @property
    def pressures(self):
        return self.program.pressures

    @property
    def payload(self):
        return self.program.payload

    @property
    def duration(self) -> float:
        return self.program.duration

    def segments(self) -> list[Segment]:
        """Runs of rows with the same payload, in order."""
        m = self.payload
        brk = np.flatnonzero(np.r_[True, m[1:] != m[:-1]])
        ends = np.r_[brk[1:], len(m)]
        return [Segment(i, int(a), int(b), float(m[a]), float(self.t[b - 1] - self.t[a]))
                for i, (a, b) in enumerate(zip(brk, ends))]

    def controller(self, seg: Segment) -> PressureProgram:
        """The open-loop controller that plays segment ``seg``."""
        p = self.program
        sl = slice(seg.start, seg.stop)
        return PressureProgram(Program(p.t[sl], p.pressures[sl], p.payload[sl]))

    def check(self, lo, hi, slew_rate) -> None:
        """Refuse a plan the safety layer would change: a value outside ``[lo, hi]`` (N,) Pa,
        a step faster than ``slew_rate`` (N,) Pa/s, or a segment that does not start and end
        at 0 Pa (:class:`~softctl.errors.LimitError` naming row and bellows)."""
        P = self.pressures
        lo, hi = (np.broadcast_to(np.asarray(v, float), (P.shape[1],)) for v in (lo, hi))
        slew = np.broadcast_to(np.asarray(slew_rate, float), (P.shape[1],))
        for bad, what in ((P < lo - 1e-6, "below"), (P > hi + 1e-6, "above")):
            if bad.any():
                k, i = np.argwhere(bad)[0]
                lim = lo[i] if what == "below" else hi[i]
                raise LimitError(f"plan row {k + 2} (t = {self.t[k]:g} s): bellows {i + 1} at {P[k, i] / 1e3:.4g} kPa "
                                 f"is {what} its limit {lim / 1e3:.4g} kPa")
        for seg in self.segments():
            sl = slice(seg.start, seg.stop)
            Ps, ts = P[sl], self.t[sl]
            for k in (0, len(Ps) - 1):
                if np.any(Ps[k] != 0):
                    raise LimitError(f"plan segment {seg.index + 1} ({seg.payload:g} kg) must start and end at "
                                     f"0 Pa (vented), row {seg.start + k + 2} has "
                                     f"{np.round(Ps[k] / 1e3, 3).tolist()} kPa")
            if len(Ps) > 1:
                rate = np.abs(np.diff(Ps, axis=0)) / np.diff(ts)[:, None]
                bad = rate > slew * (1 + 1e-9)
                if bad.any():
                    k, i = np.argwhere(bad)[0]
                    raise LimitError(f"plan row {seg.start + k + 3}: bellows {i + 1} changes at "
                                     f"{rate[k, i] / 1e3:.4g} kPa/s, faster than the slew limit "
                                     f"{slew[i] / 1e3:.4g} kPa/s")

    def save(self, path) -> None:
        """Write the plan as a program file (whole or not at all)."""
        from ..io import write_text_atomic

        write_text_atomic(path, self.program.csv())

    def summary(self, model) -> dict:
        """Duration, segments, per-bellows range and largest slope, and the excitation report."""
        from .excitation import excitation
        from .log import RunLog

        P = self.pressures
        rate = (np.abs(np.diff(P, axis=0)) / np.diff(self.t)[:, None]).max(axis=0) if len(P) > 1 \
            else np.zeros(P.shape[1])
        rep = excitation(model, RunLog(pressures=P, pressure_source="commanded", payload=self.payload,
                                       measured={}))
        return {"duration_s": self.duration, "rows": len(P),
                "segments": [{"payload_kg": s.payload, "duration_s": s.duration} for s in self.segments()],
                "bellows": [{"bellows": i + 1, "min_pa": float(P[:, i].min()), "max_pa": float(P[:, i].max()),
                             "max_slope_pa_s": float(rate[i])} for i in range(P.shape[1])],
                "patterns": rep.modes}


def load_plan(path, model) -> Plan:
    """Read a plan (a program file) for ``model``."""
    return Plan(read_program(path, model.n_inputs))


def make_plan(model, duration: float = 20.0, known_payload: float = 0.0, loaded_duration: float | None = None,
              rate: float = 50.0, hold: float = 0.6, rest: float = 0.5, seed: int = 0, limits=None,
              slew_rate=None, signal: str = "steps") -> Plan:
    """An excitation plan for ``model`` (module docstring).

    Parameters
    ----------
    duration : s of the unloaded segment (rests and ramps included)
    known_payload : kg of a known weight for a second, loaded segment (0: none)
    loaded_duration : s of the loaded segment (default: half of ``duration``, at least 6 s)
    rate : samples per second of the file
    hold : s per level; rest : s at 0 Pa at both ends of each segment
    seed : seed of the levels
    limits : ``(lo, hi)`` (N,) Pa, e.g. the plant's (default: the model's pressure limits)
    slew_rate : Pa/s, scalar or (N,) (default: the safety layer's default)
    """
    from ..hardware.safety import DEFAULT_SLEW_RATE

    if signal not in SIGNALS:
        raise InputError(f"signal = {signal!r}; allowed: {', '.join(SIGNALS)}")
    for name, v, lo_, hi_ in (("duration", duration, 2.0, MAX_DURATION), ("rate", rate, 1.0, 1000.0),
                              ("hold", hold, 0.05, 60.0), ("rest", rest, 0.0, 60.0)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and lo_ <= v <= hi_):
            raise LimitError(f"plan {name} = {v!r} is outside [{lo_:g}, {hi_:g}]")
    m = float(known_payload)
    if not (math.isfinite(m) and m >= 0):
        raise InputError(f"known payload = {known_payload!r} kg must be finite and >= 0")
    if m > 0 and not getattr(model, "supports_payload", False):
        raise InputError(f"model {model.name} has no payload: a known weight cannot be part of its plan")
    n = model.n_inputs
    lo, hi = model.pressure_limits() if limits is None else limits
    lo, hi = (np.array(np.broadcast_to(np.asarray(v, float), (n,))) for v in (lo, hi))
    mlo, mhi = model.pressure_limits()
    lo, hi = np.maximum(lo, mlo), np.minimum(hi, mhi)
    if np.any(lo > 0) or np.any(hi < 0):
        raise LimitError("a plan starts and ends vented (0 Pa): the pressure limits must include 0 Pa")
    slew = np.broadcast_to(np.asarray(DEFAULT_SLEW_RATE if slew_rate is None else slew_rate, float), (n,))
    if not np.all(np.isfinite(slew) & (slew > 0)):
        raise LimitError(f"slew rate {slew_rate!r} must be finite and > 0 Pa/s for a plan")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed = {seed!r} must be a whole number >= 0")
    rng = np.random.default_rng(seed)
    parts = [(0.0, float(duration))]
    if m > 0:
        ld = float(loaded_duration) if loaded_duration is not None else max(0.5 * duration, 6.0)
        if not (math.isfinite(ld) and 2.0 <= ld <= MAX_DURATION):
            raise LimitError(f"loaded duration = {loaded_duration!r} s is outside [2, {MAX_DURATION:g}] s")
        parts.append((m, ld))
    ts, Ps, ms = [], [], []
    t0 = 0.0
    for payload, dur in parts:
        P = _steps(model, payload, dur, rate, hold, rest, lo, hi, SLEW_FRACTION * slew, rng)
        t = t0 + np.arange(len(P)) / rate
        ts.append(t), Ps.append(P), ms.append(np.full(len(P), payload))
        t0 = t[-1] + 1.0 / rate
    plan = Plan(check_program(np.concatenate(ts), np.concatenate(Ps), np.concatenate(ms), "plan"))
    plan.check(lo, hi, slew)
    return plan


def _steps(model, payload, duration, rate, hold, rest, lo, hi, slew, rng) -> np.ndarray:
    """One segment of random-level steps (module docstring), (T, N) Pa."""
    n = model.n_inputs
    dt = 1.0 / rate
    T = int(round(duration * rate))
    a, b = lo + MARGIN * (hi - lo), hi - MARGIN * (hi - lo)
    n_rest = int(round(rest * rate))
    # time to ramp down from anywhere to 0 at the slew limit, then rest
    tail = int(math.ceil(float(np.max(np.maximum(np.abs(a), np.abs(b)) / slew)) * rate)) + 1 + n_rest
    body = T - n_rest - tail
    if body < int(round(hold * rate)):
        raise LimitError(f"plan segment of {duration:g} s is too short for one {hold:g} s level after "
                         f"{rest:g} s rests and the ramps; give a longer duration")
    per = max(int(round(hold * rate)), 1)
    k_levels = int(math.ceil(body / per))
    levels = rng.uniform(a, b, (k_levels, n))
    for _ in range(200):
        target = np.zeros((T, n))
        target[n_rest:n_rest + body] = np.repeat(levels, per, axis=0)[:body]
        P = _rate_limit(target, slew * dt)
        bad = _outside_pose(model, P, payload)
        if not bad.any():
            return P
        # redraw the levels whose hold (or the ramp into it) left the pose limits
        rows = np.flatnonzero(bad)
        which = np.unique(np.clip((rows - n_rest) // per, 0, k_levels - 1))
        levels[which] = rng.uniform(a, b, (len(which), n))
        # pull the redrawn levels toward the middle of the box as redraws repeat
        levels[which] = 0.5 * (a + b) + 0.8 * (levels[which] - 0.5 * (a + b))
    raise LimitError("could not draw pressure levels that keep the arm inside its length and bending limits; "
                     "check the pressure limits and the payload")


def _rate_limit(target: np.ndarray, step: np.ndarray) -> np.ndarray:
    """``target`` followed at most ``step`` (N,) per sample, from 0."""
    out = np.empty_like(target)
    p = np.zeros(target.shape[1])
    for k in range(len(target)):
        p = p + np.clip(target[k] - p, -step, step)
        out[k] = p
    return out


def _outside_pose(model, P, payload) -> np.ndarray:
    """(T,) True where the nominal pose leaves the inner part of the arm's limits."""
    p = model.params
    if not hasattr(p, "length_min"):
        return _outside_limits(model, P, payload)
    raw = model.raw(P, payload=payload) if getattr(model, "supports_payload", False) else model.raw(P)
    span = p.length_max - p.length_min
    shrink = 0.5 * (1 - POSE_FRACTION) * span
    length = np.asarray(raw["length"], float).ravel()
    alpha = np.asarray(raw["alpha"], float).ravel()
    return (length < p.length_min + shrink) | (length > p.length_max - shrink) | (alpha > POSE_FRACTION * p.alpha_max)


def _outside_limits(model, P, payload) -> np.ndarray:
    """(T,) True where the nominal pose leaves the inner part of the model-provided limits
    (:meth:`~softctl.models.base.ArmModel.limits`: a chain's per-segment lengths, bends and
    foldable margins). A row bounded on both sides keeps to the inner ``POSE_FRACTION`` of
    its span, as the single arm's length; a row bounded on one side (a bend ``alpha^2`` at
    most ``alpha_max^2``, a margin at least 0) to ``POSE_FRACTION`` of its bound's magnitude
    (0.9 alpha_max^2: alpha within 95 % of alpha_max), a bound at 0 itself. A pose without
    an equilibrium is outside. A model without limits: nothing is outside. A chain carries its
    file's payload (a tool) always: the plan's payload (the known weight) is added to it."""
    import inspect
    import math

    fn = getattr(model, "limits", None)
    rows = list(fn() or []) if callable(fn) else []
    if not rows:
        return np.zeros(len(P), bool)
    tool = float(getattr(model.params, "payload", 0.0) or 0.0)
    opts = {"payload": tool + payload} if getattr(model, "supports_payload", False) else {}
    if "unconverged" in inspect.signature(model.equations).parameters:
        opts["unconverged"] = "nan"
    v = np.asarray(model.raw(P, **opts)["limits"], float).reshape(len(P), -1)
    out = ~np.all(np.isfinite(v), axis=1)
    for j, (_, lo, hi) in enumerate(rows):
        if math.isfinite(lo) and math.isfinite(hi):
            shrink = 0.5 * (1 - POSE_FRACTION) * (hi - lo)
            lo, hi = lo + shrink, hi - shrink
        elif math.isfinite(hi):
            hi = hi - (1 - POSE_FRACTION) * abs(hi)
        elif math.isfinite(lo):
            lo = lo + (1 - POSE_FRACTION) * abs(lo)
        with np.errstate(invalid="ignore"):
            out |= (v[:, j] < lo) | (v[:, j] > hi)
    return out
