"""The hardware interfaces every driver implements (plug-ins included).

Pressures are gauge pressures in Pa as float arrays of shape ``(n_channels,)``.
Unit conversion to the device's units (mbar, kPa, counts) happens inside drivers.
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
    """A pose sensor (length encoder, IMU, ...): named SI values."""

    def open(self) -> None: ...

    def close(self) -> None: ...

    def read(self) -> dict[str, float]: ...
