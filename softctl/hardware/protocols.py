"""The hardware interfaces every driver implements (plug-ins included).

Pressures are gauge pressures in Pa as float arrays of shape ``(n_channels,)``.
Unit conversion to the device's units (mbar, kPa, counts) happens inside drivers.

A driver does not need to check limits, validate commands, run a watchdog or be a
context manager: softctl always wraps it in
:class:`softctl.hardware.safety.SafeController`, which does all of that and is a
context manager that vents and closes on exit (also on exceptions and Ctrl-C).
A driver that simulates a rig also implements :class:`SimulatedTime`, so that the
run loop can step it in simulated time.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class PressureController(Protocol):
    """A valve terminal or pressure board.

    Attributes
    ----------
    n_channels : number of pressure channels
    limits : (min, max) arrays of shape (n_channels,), Pa: what the device may be sent
    """

    n_channels: int
    limits: tuple[np.ndarray, np.ndarray]

    def open(self) -> None: ...

    def close(self) -> None: ...

    def write(self, pressures: np.ndarray) -> None:
        """Send set-points, Pa, shape (n_channels,)."""

    def read(self) -> np.ndarray:
        """Measured pressures, Pa, shape (n_channels,)."""

    def vent(self) -> None:
        """All channels to 0 Pa gauge."""


@runtime_checkable
class Sensor(Protocol):
    """A pose sensor (length encoder, IMU, ...): named SI values.

    ``read()`` returns only fresh values: a sensor with nothing new (a slower sample
    rate, a dropped frame) leaves the key out, so estimators skip it. Optional
    attributes the run loop uses: ``keys`` (the names it reports; without it the
    plant reads the sensor when it opens, again until it reports (``PROBE_READS``,
    ``PROBE_TIME`` in :mod:`softctl.hardware.plant`; one that never does is an error),
    and learns the names from what it returns, so the log has their columns from the
    first row either way) and
    ``stuck_after`` (identical readings in a row after which the sensor counts as
    stuck; set it for noisy sensors only). Nothing else depends on ``keys``.
    """

    def open(self) -> None: ...

    def close(self) -> None: ...

    def read(self) -> dict[str, float]: ...


@runtime_checkable
class SimulatedTime(Protocol):
    """Optional, for simulated drivers: time advances only when the loop says so."""

    def advance(self, dt: float) -> None:
        """Integrate the simulated device over ``dt`` s."""

    def clock(self) -> float:
        """Simulated time now, s (the safety layer's slew limit uses it)."""


class VentOnExit:
    """Mixin: a driver usable as ``with driver: ...`` that opens, then vents and closes.

    On exit (normal, exception or Ctrl-C) it vents and always closes; a stop signal that
    arrives meanwhile acts after the close (:func:`softctl.stopping.vent_guard`). A vent that
    fails while an exception is already propagating does not hide that exception;
    on a normal exit it is raised. Drivers override :meth:`_can_vent` when venting
    needs a live link (e.g. the port never opened).
    """

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, exc_type, exc, tb):
        from ..errors import HardwareError
        from ..stopping import vent_guard

        with vent_guard():           # a stop signal acts once the vent and the close are done
            try:
                if self._can_vent():
                    self.vent()
            except HardwareError:
                if exc_type is None:
                    raise
            finally:
                self.close()
        return False

    def _can_vent(self) -> bool:
        return True
