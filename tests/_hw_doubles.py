"""Test doubles shared by the hardware and loop tests (not collected: no test_ prefix)."""
from __future__ import annotations

import numpy as np


class FakeClock:
    """A clock the test moves by hand (s)."""

    def __init__(self, t: float = 0.0):
        self.t = float(t)

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += float(dt)


class ProtocolOnly:
    """A driver with exactly the documented PressureController Protocol and nothing more (no
    ``clock``, ``advance`` or ``reconnects``): what a third-party plug-in may be. ``sent`` holds
    every write's set-points, ``calls`` the calls in order ("open", "write", "vent", "close")."""

    def __init__(self, n: int = 3, p_max: float = 200e3):
        self.n_channels = n
        self.limits = (np.zeros(n), np.full(n, p_max))
        self.setpoint = np.zeros(n)
        self.sent: list[np.ndarray] = []
        self.calls: list[str] = []

    def open(self):
        self.calls.append("open")

    def close(self):
        self.calls.append("close")

    def write(self, p):
        self.setpoint = np.array(p, float)
        self.sent.append(self.setpoint.copy())
        self.calls.append("write")

    def read(self):
        return self.setpoint.copy()

    def vent(self):
        self.setpoint = np.zeros(self.n_channels)
        self.calls.append("vent")


class RecordingController:
    """A PressureController that records every call with the time of its clock.

    ``events`` holds ``(name, value, t)``; ``value`` is the array written (write) or None.
    Faults: ``fail_write_after`` / ``fail_read_after`` (count of successful calls before
    raising ``exc``), ``garble_after`` (read returns NaN / a wrong shape after that many reads).
    """

    def __init__(self, n: int = 4, lo=-50e3, hi=150e3, clock=None, fail_write_after=None,
                 fail_read_after=None, exc=ConnectionError("link down"), garble_after=None,
                 garble="nan", advance=False):
        self.n_channels = n
        self.limits = (np.full(n, float(lo)), np.full(n, float(hi)))
        self.clock_ = clock or FakeClock()
        self.events: list[tuple[str, object, float]] = []
        self.setpoint = np.zeros(n)
        self.fail_write_after = fail_write_after
        self.fail_read_after = fail_read_after
        self.garble_after = garble_after
        self.garble = garble
        self.exc = exc
        self.writes = 0
        self.reads = 0
        if advance:
            self.advance = self._advance
            self.clock = self.clock_

    def _advance(self, dt):
        self.clock_.advance(dt)

    def _log(self, name, value=None):
        self.events.append((name, value, self.clock_()))

    def open(self):
        self._log("open")

    def close(self):
        self._log("close")

    def write(self, p):
        if self.fail_write_after is not None and self.writes >= self.fail_write_after:
            raise self.exc
        self.writes += 1
        self.setpoint = np.array(p, float)
        self._log("write", self.setpoint.copy())

    def read(self):
        if self.fail_read_after is not None and self.reads >= self.fail_read_after:
            raise self.exc
        self.reads += 1
        if self.garble_after is not None and self.reads > self.garble_after:
            return np.full(self.n_channels, np.nan) if self.garble == "nan" else np.zeros(self.n_channels + 1)
        return self.setpoint.copy()

    def vent(self):
        self.setpoint = np.zeros(self.n_channels)
        self._log("vent")

    def names(self):
        return [e[0] for e in self.events]

    def written(self):
        return [e[1] for e in self.events if e[0] == "write"]
