"""A tracking run names the sensor readings nothing in the loop can use, and only those, on a chain.

The MPC reconstructs a chain's tip from its segments' readings only when it has all of them
(every ``s<i>.length``, ``s<i>.alpha``, ``s<i>.beta``: ``Chain.measured_tip``): an IMU alone (or
length encoders alone) on an ExtenSA chain gives the controller nothing, and without an
estimator that reads them the run must say so. The IMU here is a plug-in with only the
documented Sensor protocol (open, close, read; no ``keys``, no ``stuck_after``), so the plant
learns its keys from its first reading.
"""
import math

import numpy as np
import pytest

from softctl.control.mpc import make_controller
from softctl.control.tracking import run_tracking
from softctl.control.trajectory import load
from softctl.estimation.ekf import PayloadEKF
from softctl.hardware.protocols import Sensor
from softctl.hardware.sim import sim_options
from softctl.models.chain import Chain, ChainParams, Segment
from softctl.models.extensa import BellowsArm

RATE = 50.0
DURATION = 0.1
IMU_KEYS = ["s1.alpha", "s1.beta", "s2.alpha", "s2.beta"]


class ProtocolIMU:
    """Segment IMUs of a two-segment chain: only what the Sensor protocol asks for."""

    def __init__(self, keys=tuple(IMU_KEYS)):
        self._keys = tuple(keys)
        self._rng = np.random.default_rng(7)

    def open(self) -> None:
        pass

    def close(self) -> None:
        pass

    def read(self) -> dict[str, float]:
        return {k: (0.05 if k.endswith("alpha") else 1.0) + 1e-3 * float(self._rng.standard_normal())
                for k in self._keys}


def _chain():
    return Chain(ChainParams(segments=(Segment("extensa"), Segment("extensa")), gravity=0.0))


def _run(model, sensors, estimator=None):
    notes = []
    res = run_tracking(model, load("circle", model, duration=DURATION), rate=RATE, duration=DURATION,
                       options=sim_options(model, seed=0), sensors=sensors, check_workspace=False,
                       estimator=estimator, notify=notes.append)
    return res, [n for n in notes if "which neither the controller" in n]


def test_the_plug_in_has_only_the_protocol():
    imu = ProtocolIMU()
    assert isinstance(imu, Sensor)
    assert not hasattr(imu, "keys") and not hasattr(imu, "stuck_after")


def test_imu_alone_on_an_extensa_chain_is_named_unused():
    res, notes = _run(_chain(), [ProtocolIMU()])
    assert res.unused_measurements == sorted(IMU_KEYS)
    assert len(notes) == 1 and notes[0].startswith("sensor ProtocolIMU reports "), notes
    assert all(k in notes[0] and f"sens_{k}" in notes[0] for k in IMU_KEYS), notes[0]


def test_length_encoders_alone_on_an_extensa_chain_are_named_unused():
    res, notes = _run(_chain(), ["sim-length"])
    assert res.unused_measurements == ["s1.length", "s2.length"]
    assert len(notes) == 1 and notes[0].startswith("sensor sim-length reports s1.length, s2.length"), notes


def test_imu_of_one_segment_with_every_length_is_still_incomplete():
    res, _ = _run(_chain(), ["sim-length", ProtocolIMU(("s1.alpha", "s1.beta"))])
    assert res.unused_measurements == ["s1.alpha", "s1.beta", "s1.length", "s2.length"]


def test_imu_with_the_length_encoders_is_used_by_the_controller():
    model = _chain()
    res, notes = _run(model, ["sim-length", ProtocolIMU()])
    assert res.unused_measurements == [] and notes == []
    # what the controller does with the complete set: the tip of the two CC segments
    reading = {"s1.length": 0.3, "s2.length": 0.28, **ProtocolIMU().read()}
    tip = make_controller(model, "rti", None).measured_tip(reading)
    frames = []
    for i in (1, 2):
        length, a, b = reading[f"s{i}.length"], reading[f"s{i}.alpha"], reading[f"s{i}.beta"]
        p = length / a * np.array([(1 - math.cos(a)) * math.cos(b), (1 - math.cos(a)) * math.sin(b), math.sin(a)])
        k = np.array([-math.sin(b), math.cos(b), 0.0])            # bend axis
        kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        frames.append((np.eye(3) + math.sin(a) * kx + (1 - math.cos(a)) * kx @ kx, p))
    (r1, p1), (_, p2) = frames
    assert tip is not None and np.allclose(tip, p1 + r1 @ p2, atol=1e-12)


def test_imu_alone_is_used_when_the_estimator_reads_it():
    model = _chain()
    res, notes = _run(model, [ProtocolIMU()], estimator=lambda plant: PayloadEKF.for_plant(model, plant))
    assert res.unused_measurements == [] and notes == []


@pytest.mark.parametrize("sensors", [["sim-imu"], ["sim-length"]])
def test_a_single_arm_uses_a_partial_pose(sensors):
    res, notes = _run(BellowsArm(), sensors)
    assert res.unused_measurements == [] and notes == []
