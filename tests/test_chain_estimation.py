"""The payload EKF over chains: its measurement model against the chain's numpy equilibrium
and finite differences, an unknown payload and a segment mass found on the simulated chain
rig, the sensor keys it needs, and what it refuses."""
import dataclasses
import math

import numpy as np
import pytest

from softctl.errors import InputError, ParameterError
from softctl.estimation.ekf import EKFConfig, PayloadEKF
from softctl.hardware import SafetyConfig, build_plant
from softctl.interfaces import Measurement
from softctl.loop import run_loop
from softctl.models.chain import Chain, ChainParams, Segment

HORIZONTAL = "examples/chains/extensa_two_horizontal.toml"


@pytest.fixture(scope="module")
def two():
    return Chain.from_file(HORIZONTAL)


@pytest.fixture(scope="module")
def mixed():
    """ExtenSA + silicone module, hanging: one length encoder per segment, different laws."""
    return Chain(ChainParams(segments=(Segment("extensa"), Segment("module")), orientation="hanging"))


class Sweep:
    """Open-loop pressures that bend both segments back and forth (the payload shows in the bend)."""

    def __init__(self, n, amp=60e3):
        self.n, self.k, self.amp = n, 0, amp

    def make_step(self, x):
        self.k += 1
        t = 0.02 * self.k
        u = np.full(self.n, 40e3)
        u[0] += self.amp * math.sin(1.1 * t)
        u[self.n // 2 + 1] += self.amp * math.sin(0.7 * t + 1.0)
        return u


def test_measurement_model_is_the_numpy_chain_and_its_jacobian_finite_differences(mixed):
    cfg = EKFConfig(sensors=("pressures", "length", "imu", "tip"), param_states=("s2.mass",))
    ekf = PayloadEKF(mixed, cfg)
    assert ekf.measurement_keys == ("s1.length", "s2.length", "s1.alpha", "s1.beta", "s2.alpha", "s2.beta",
                                    "x", "y", "z")
    assert ekf.pose_layout == "general"
    lo, hi = mixed.pressure_limits()
    P = lo + (hi - lo) * np.random.default_rng(5).uniform(0.2, 0.8, mixed.n_inputs)
    m2 = 0.2
    x = np.r_[P, 0.3, m2]
    h, H = ekf.model_outputs(x)
    heavy = Chain(dataclasses.replace(mixed.params, segments=(mixed.params.segments[0],
                                                              dataclasses.replace(mixed.params.segments[1], mass=m2))))
    r = heavy.raw(P, payload=0.3)
    np.testing.assert_allclose(h, np.r_[r["s1.length"][0], r["s2.length"][0], r["s1.bend"][0], r["s2.bend"][0]],
                               rtol=1e-10, atol=1e-13)
    ht, Ht = ekf.tip_outputs(x)
    np.testing.assert_allclose(ht, r["tip"][0], atol=1e-13)

    def numeric(xv):
        c = Chain(dataclasses.replace(mixed.params, segments=(
            mixed.params.segments[0], dataclasses.replace(mixed.params.segments[1], mass=float(xv[-1])))))
        q = c.raw(xv[:-2], payload=float(xv[-2]))
        return np.r_[q["s1.length"][0], q["s2.length"][0], q["s1.bend"][0], q["s2.bend"][0], q["tip"][0]]

    steps = np.r_[np.full(mixed.n_inputs, 20.0), 1e-4, 1e-4]
    fd = np.stack([(numeric(x + s * e) - numeric(x - s * e)) / (2 * s) for s, e in zip(steps, np.eye(x.size))],
                  axis=1)
    np.testing.assert_allclose(np.vstack([H, Ht]), fd, rtol=1e-5, atol=1e-9)


def test_ekf_finds_an_unknown_payload_on_the_chain_rig(two):
    """True 1.2 kg at the tip (the model's file says 0.5, the filter starts at 0), no hidden
    offsets: segment encoders and IMUs only, the keys the rig's sensors report."""
    plant = build_plant("sim", {"model": "chain", "params": HORIZONTAL, "payload": "1.2", "offset_scale": "0",
                                "rest_length_offset": "0"}, ["sim-length", "sim-imu"], rate=50,
                        safety=SafetyConfig(thread=False))
    ekf = PayloadEKF.for_plant(two, plant, payload=0.0)
    run_loop(plant, Sweep(12), ekf, steps=250, before_start=lambda p: ekf.check_sensor_keys(p.sensor_keys()))
    assert ekf.stats.used["tip"] == 0                        # no tip tracker: its rows are skipped
    assert set(plant.sensor_keys()) == {"s1.length", "s2.length", "s1.alpha", "s1.beta", "s2.alpha", "s2.beta"}
    e = ekf.estimate()
    assert e.payload == pytest.approx(1.2, abs=0.05)
    assert e.payload_std < 0.05
    assert ekf.stats.used["length"] == ekf.stats.used["imu"] == 250


def test_ekf_tells_a_segment_mass_from_the_payload(two):
    """The rig's second module weighs 1.4 kg (the model says 0.8) and carries 0.3 kg: with
    every segment's encoder and IMU and a tip tracker the filter finds both."""
    segs = two.params.segments
    truth = dataclasses.replace(two.params, segments=(segs[0], dataclasses.replace(segs[1], mass=1.4)))
    plant = build_plant("sim", {"model": "chain", "params": truth, "payload": 0.3, "offset_scale": 0,
                                "rest_length_offset": 0}, ["sim-length", "sim-imu", "sim-tip"], rate=50,
                        safety=SafetyConfig(thread=False))
    ekf = PayloadEKF.for_plant(two, plant, payload=0.0, param_states=("s2.mass",))
    assert ekf.x[ekf.i_params[0]] == pytest.approx(0.8)      # starts at the model's value
    assert "tip" in ekf.config.sensors and ekf.config.tip_noise == pytest.approx(1e-3)
    run_loop(plant, Sweep(12), ekf, steps=300)
    e = ekf.estimate()
    assert e.extra["s2.mass"] == pytest.approx(1.4, abs=0.1)
    assert e.payload == pytest.approx(0.3, abs=0.08)
    assert e.extra["s2.mass_std"] < 0.1


def test_sensor_keys_a_chain_ekf_needs_and_what_it_skips(two):
    ekf = PayloadEKF(two)                                    # pressures + every segment's encoder
    with pytest.raises(InputError) as err:
        ekf.check_sensor_keys(["s1.alpha"])
    msg = str(err.value)
    assert "'s1.length' or 's2.length'" in msg and "s1.alpha alone is not enough" in msg
    ekf.check_sensor_keys(["s2.length"])
    # a stale encoder value is skipped and counted, a NaN rejected, the fresh one used
    y = lambda t, v, stamp: Measurement(t=t, pressures=np.zeros(12), sensors={"s1.length": v, "s1.length_t": stamp})  # noqa: E731
    ekf.make_step(y(0.0, 0.3, 0.0), np.zeros(12))
    ekf.make_step(y(0.02, 0.3, 0.0), np.zeros(12))
    ekf.make_step(y(0.04, math.nan, 0.04), np.zeros(12))
    assert ekf.stats.used["length"] == 1 and ekf.stats.stale["s1.length"] == 1
    assert ekf.rejected["length:nan"] == 1


def test_chain_ekf_refuses_what_it_cannot_model(two):
    with pytest.raises(ParameterError, match="rest_length"):
        PayloadEKF(two, EKFConfig(estimate_rest_length=True))
    with pytest.raises(ParameterError, match="not a float parameter"):
        PayloadEKF(two, EKFConfig(param_states=("s3.mass",)))
    with pytest.raises(ParameterError, match="one per parameter"):
        EKFConfig(param_states=("s1.mass", "s2.mass"), param_init_std=(0.1,))
