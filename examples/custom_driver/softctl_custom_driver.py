"""Example softctl driver: a valve terminal with one pressure channel per valve.

softctl drives any object with this shape (the ``softctl.hardware.PressureController``
protocol; there is nothing to inherit from):

* ``n_channels`` (int) and ``limits`` (``(min, max)`` arrays of shape ``(n_channels,)``, Pa gauge);
* ``open()``, ``close()``, ``write(pressures)``, ``read() -> pressures``, ``vent()``;
  pressures are float arrays of shape ``(n_channels,)`` in Pa gauge.

softctl wraps the driver in its safety layer, so ``write`` only ever receives finite
values inside ``limits`` that change no faster than the slew limit, and only between
``open`` and ``close``; the driver itself converts units and talks to the device.
Raise an exception (any; ``softctl.errors.HardwareError`` if softctl is installed)
when the device does not answer: the run loop then vents and closes. A driver that
reconnects to its device inside a call instead counts it in an int attribute
``reconnects`` (the safety layer then vents and ramps up again from 0 Pa, since the
device may have restarted with other set-points); it never reconnects silently.

Options are the keyword arguments of ``__init__``: ``--opt channels=4`` arrives as
the int 4 because of the annotation.

This example has no hardware behind it: the "device" is a list of integer
set-points in mbar, and the measured pressure follows the set-point with a
first-order lag in wall time, so ``softctl hw check --controller example-valves``
passes on any computer. Replace the three marked places with your device's I/O.
"""
from __future__ import annotations

import math
import time

import numpy as np

_MBAR = 100.0   # Pa per mbar: the device's unit (conversion happens here, at the edge)


class ExampleValves:
    """Example valve terminal (in-memory device, mbar set-points, first-order response)."""

    def __init__(self, channels: int = 4, p_min_kpa: float = -50.0, p_max_kpa: float = 150.0,
                 tau: float = 0.05, address: str = "in-memory"):
        if channels < 1:
            raise ValueError(f"channels = {channels} must be >= 1")
        self.n_channels = int(channels)
        self.limits = (np.full(self.n_channels, p_min_kpa * 1e3), np.full(self.n_channels, p_max_kpa * 1e3))
        self.tau = float(tau)
        self.address = address
        self._connected = False
        self._setpoint_mbar = [0] * self.n_channels
        self._p = np.zeros(self.n_channels)
        self._t = time.monotonic()

    def open(self) -> None:
        # device I/O (1/3): connect to self.address here
        self._connected = True
        self._t = time.monotonic()

    def close(self) -> None:
        self._connected = False

    def write(self, pressures) -> None:
        self._require()
        self._follow()
        # device I/O (2/3): send the set-points in the device's unit
        self._setpoint_mbar = [int(round(p / _MBAR)) for p in np.asarray(pressures, float)]

    def read(self) -> np.ndarray:
        self._require()
        self._follow()
        # device I/O (3/3): read the measured pressures and convert them to Pa
        return np.round(self._p / _MBAR) * _MBAR

    def vent(self) -> None:
        self.write(np.zeros(self.n_channels))

    # -- the in-memory device -----------------------------------------------------------
    def _require(self) -> None:
        if not self._connected:
            raise ConnectionError(f"example valves at {self.address}: not connected")

    def _follow(self) -> None:
        now = time.monotonic()
        target = np.asarray(self._setpoint_mbar, float) * _MBAR
        self._p = target + (self._p - target) * math.exp(-(now - self._t) / self.tau)
        self._t = now
