"""Hardware I/O: the pressure-controller and sensor interfaces and their drivers."""
from .protocols import PressureController, Sensor

__all__ = ["PressureController", "Sensor"]
