"""Open-loop pressure programs: a controller that plays a pressure sequence.

A program is a table of times and pressures, one column per model input, and
optionally the payload (kg) known to hang on the arm during each row (an
identification plan's loaded segment, :mod:`softctl.calibration.plan`). File format
(CSV, SI units)::

    t,P1,P2,P3,P4,P5,P6,payload
    0.0,0.0,0.0,0.0,0.0,0.0,0.0,0.0
    0.02,2400.0,...

``t`` in s, strictly increasing; ``P1..PN`` in Pa (the model's input names: bellows 1
first, as the papers number them); ``payload`` in kg (optional, default 0).

:class:`PressureProgram` plays one on the run loop (:func:`softctl.loop.run_loop`):
``make_step`` returns the program's pressures at the step's time, measured from the
first step of the run, by linear interpolation (so a program that respects a slew
limit at its own sampling still does at any loop rate), and holds the last row after
the end. It is open loop: no feedback, no model; everything it sends passes the
safety layer like any command.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import FileFormatError, InputError, ShapeError


@dataclass(frozen=True)
class Program:
    """A pressure program: ``t`` (T,) s, ``pressures`` (T, N) Pa, ``payload`` (T,) kg."""

    t: np.ndarray
    pressures: np.ndarray
    payload: np.ndarray

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0]) if len(self.t) else 0.0

    def csv(self) -> str:
        """The file text (module docstring)."""
        n = self.pressures.shape[1]
        lines = [",".join(["t"] + [f"P{i + 1}" for i in range(n)] + ["payload"])]
        for t, row, m in zip(self.t, self.pressures, self.payload):
            lines.append(",".join([repr(float(t))] + [repr(float(v)) for v in row] + [repr(float(m))]))
        return "\n".join(lines) + "\n"


def check_program(t, pressures, payload=None, what: str = "program") -> Program:
    """A :class:`Program` from arrays, checked (shapes, finite, increasing time, payload >= 0)."""
    t = np.asarray(t, float)
    P = np.asarray(pressures, float)
    if P.ndim != 2 or t.ndim != 1 or len(t) != P.shape[0] or len(t) < 1:
        raise ShapeError(f"{what}: times {t.shape} and pressures {P.shape} must be (T,) and (T, N), T >= 1")
    m = np.zeros(len(t)) if payload is None else np.asarray(payload, float)
    if m.shape != t.shape:
        raise ShapeError(f"{what}: payload has shape {m.shape}; expected {t.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(P)) and np.all(np.isfinite(m))):
        raise InputError(f"{what}: times, pressures and payloads must be finite")
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        k = int(np.argmax(np.diff(t) <= 0)) + 1
        raise InputError(f"{what}: t must increase; row {k + 1} has t = {t[k]:g} s after {t[k - 1]:g} s")
    if np.any(m < 0):
        raise InputError(f"{what}: payload must be >= 0 kg")
    return Program(t, P, m)


def read_program(path, n_inputs: int) -> Program:
    """Read a program file for a model with ``n_inputs`` inputs (module docstring)."""
    from ..io import read_numeric_csv

    cols = ["t"] + [f"P{i + 1}" for i in range(n_inputs)]
    data, header = read_numeric_csv(path, allow_header=True)
    if header is None:
        raise FileFormatError(f"{path} line 1: a program needs the header {','.join(cols)}[,payload]")
    missing = [c for c in cols if c not in header]
    if missing:
        raise FileFormatError(f"{path} line 1: missing column {missing[0]!r} (a program for {n_inputs} inputs "
                              f"needs {','.join(cols)}[,payload]; have {','.join(header)})")
    extra = [c for c in header if c not in cols and c != "payload"]
    if extra:
        raise FileFormatError(f"{path} line 1: unknown column {extra[0]!r}; allowed: {','.join(cols)},payload")
    col = {c: data[:, header.index(c)] for c in header}
    P = np.stack([col[f"P{i + 1}"] for i in range(n_inputs)], axis=1)
    try:
        return check_program(col["t"], P, col.get("payload"), what=str(path))
    except InputError as e:
        raise FileFormatError(str(e)) from None


class PressureProgram:
    """Open-loop controller playing a :class:`Program` (module docstring).

    Parameters
    ----------
    program : :class:`Program` (its ``t`` is shifted so that it starts at 0)

    Attributes
    ----------
    info : ``status``, ``solve_time``, ``fallback`` (run-loop conventions) and
        ``known_payload``: the program's payload at the step, kg (logged as
        ``ctrl_known_payload``, the known payload of the calibration)
    """

    name = "pressure-program"
    #: an open-loop program reads no pose sensor
    uses_pose_sensors = False
    horizon = 0

    def __init__(self, program: Program):
        self.program = program
        self.t = program.t - program.t[0]
        self.n_inputs = program.pressures.shape[1]
        self._t0: float | None = None
        self.info: dict = {}

    @classmethod
    def from_file(cls, path, n_inputs: int) -> "PressureProgram":
        return cls(read_program(path, n_inputs))

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def at(self, t) -> tuple[np.ndarray, float]:
        """Pressures (N,) Pa and the payload (kg) at program time ``t`` s."""
        P = self.program.pressures
        if len(self.t) == 1 or t <= 0:
            return P[0].copy(), float(self.program.payload[0])
        if t >= self.t[-1]:
            return P[-1].copy(), float(self.program.payload[-1])
        k = int(np.searchsorted(self.t, t, side="right")) - 1
        a = (t - self.t[k]) / (self.t[k + 1] - self.t[k])
        return (1 - a) * P[k] + a * P[k + 1], float(self.program.payload[k])

    def make_step(self, x) -> np.ndarray:
        t = float(x.t)
        if self._t0 is None:
            self._t0 = t
        u, m = self.at(t - self._t0)
        self.info = {"status": "program", "solve_time": 0.0, "fallback": False, "known_payload": m}
        return u
