"""The one step interface shared by every block of the control loop (do-mpc style).

A loop reads::

    y = plant.make_step(u)        # hardware or simulated rig: command -> Measurement
    x = estimator.make_step(y)    # Measurement -> Estimate
    u = controller.make_step(x)   # Estimate -> pressure command (Pa, shape (n,))

so a simulated plant swaps for real hardware in one line, and an estimator can be
left out with :class:`PassThrough`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Measurement:
    """What the plant reports after one step.

    Attributes
    ----------
    t : time, s
    pressures : (n_channels,) measured gauge pressures, Pa
    sensors : named SI values from pose sensors, e.g. ``length`` (m), ``alpha``,
        ``beta`` (rad). A sensor that has no fresh value leaves its key out.
    """

    t: float
    pressures: np.ndarray
    sensors: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Estimate:
    """What an estimator hands to a controller.

    Attributes
    ----------
    t : time, s
    pressures : (n_channels,) estimated gauge pressures, Pa
    payload : estimated payload, kg
    payload_std : standard deviation of ``payload``, kg (nan when not estimated)
    sensors : the sensor values the estimator accepted this step (readings it rejected left out),
        passed on for the offset-free correction
    extra : further named estimates (e.g. ``rest_length_offset`` in m)
    """

    t: float
    pressures: np.ndarray
    payload: float = 0.0
    payload_std: float = math.nan
    sensors: Mapping[str, float] = field(default_factory=dict)
    extra: Mapping[str, float] = field(default_factory=dict)


@runtime_checkable
class Plant(Protocol):
    def make_step(self, u: np.ndarray) -> Measurement: ...


@runtime_checkable
class Estimator(Protocol):
    def make_step(self, y: Measurement) -> Estimate: ...


@runtime_checkable
class Controller(Protocol):
    def make_step(self, x: Estimate) -> np.ndarray: ...


class PassThrough:
    """Estimator that forwards measured pressures and sensors, with a fixed payload (kg)."""

    def __init__(self, payload: float = 0.0):
        self.payload = float(payload)

    def make_step(self, y: Measurement) -> Estimate:
        return Estimate(t=y.t, pressures=np.asarray(y.pressures, float), payload=self.payload,
                        sensors=dict(y.sensors))
