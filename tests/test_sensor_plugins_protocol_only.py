"""Sensor plug-ins that implement only the documented Sensor Protocol (``open``, ``close``,
``read``; no ``keys``, ``noise`` or ``resolution``) are used, or refused loudly, never
silently ignored:

* a sensor that has nothing at the first read (a slower sample rate) is read again at open
  until it reports, so the log's header and the estimator's checks know its keys; one that
  never reports is an error at open, before anything is pressurised;
* the payload EKF uses a tip tracker as soon as it reports ``x, y, z``, declared or not;
* a run whose sensors cannot serve the payload EKF is refused before the first command,
  by the run loop itself (not only by ``softctl track``);
* a key whose readings are all out of the EKF's range (an encoder in mm) is an error, not a
  run whose estimate silently stays at its start;
* calibration refuses sensors that measure nothing the model predicts before the plan runs.
"""
from __future__ import annotations

import numpy as np
import pytest

from softctl.errors import HardwareError, InputError
from softctl.estimation import PayloadEKF
from softctl.hardware import build_plant
from softctl.hardware.safety import SafeController, controller_view
from softctl.hardware.sim import SimRig
from softctl.loop import read_log, run_loop
from softctl.models import get_model

TRUE = 0.9


class Truth:
    """Protocol-only: reports the rig's true length (m) or tip (m), every ``every``-th read."""

    def __init__(self, view, what="length", every=1, scale=1.0, key=None):
        self.view, self.what, self.every, self.scale, self.key = view, what, every, scale, key
        self.k = 0

    def open(self):
        pass

    def close(self):
        pass

    def read(self):
        self.k += 1
        if self.every > 1 and self.k % self.every:
            return {}
        st = self.view.state()
        if self.what == "tip":
            return dict(zip("xyz", map(float, st["tip"])))
        return {self.key or "length": float(st["length"]) * self.scale}


class Hold:
    info = {}

    def make_step(self, x):
        return np.full(6, 80e3)


def _plant(make_sensor, name="s"):
    rig = SimRig(payload=TRUE, offset_scale=0, rest_length_offset=0, seed=1)
    safe = SafeController(rig)
    return rig, build_plant(safe, sensors=[(name, make_sensor(controller_view(safe)))], rate=50)


def test_a_slower_sensor_without_keys_is_learned_at_open_and_used(tmp_path):
    rig, plant = _plant(lambda v: Truth(v, every=3))
    ekf = PayloadEKF.for_plant(get_model("extensa"), plant)
    res = run_loop(plant, Hold(), ekf, duration=4.0, log=tmp_path / "run.csv")
    assert res.steps == 200 and ekf.stats.used["length"] > 50
    assert abs(ekf.estimate().payload - TRUE) < 0.2
    log = read_log(tmp_path / "run.csv")
    assert "sens_length" in log and np.isfinite(log["sens_length"]).sum() > 50     # a column, not 'extra'


def test_a_sensor_that_never_reports_and_declares_no_keys_is_refused_at_open():
    rig, plant = _plant(lambda v: Truth(v, every=10 ** 9), name="quiet")
    with pytest.raises(HardwareError, match=r"^sensor quiet declares no keys and reported nothing in 50 readings "
                                            r"at open .*give its class a `keys` attribute"):
        run_loop(plant, Hold(), None, steps=5)
    assert rig.time == 0.0 and not plant.safe.is_open                    # never stepped, vented


def test_an_undeclared_tip_tracker_feeds_the_payload_ekf():
    rig, plant = _plant(lambda v: Truth(v, what="tip"))
    ekf = PayloadEKF.for_plant(get_model("extensa"), plant)
    run_loop(plant, Hold(), ekf, duration=4.0)
    assert ekf.stats.used["tip"] == 200 and abs(ekf.estimate().payload - TRUE) < 0.15


def test_the_run_loop_refuses_sensors_the_ekf_cannot_use_before_the_first_command(tmp_path):
    rig, plant = _plant(lambda v: Truth(v, key="encoder_length", every=5))
    ekf = PayloadEKF.for_plant(get_model("extensa"), plant)
    with pytest.raises(InputError, match="the payload is not observable with these measurements: pressures and "
                                         "encoder_length"):
        run_loop(plant, Hold(), ekf, steps=50, log=tmp_path / "run.csv")
    assert ekf.stats.steps == 0 and not plant.safe.is_open


def test_an_encoder_in_millimetres_is_refused_not_silently_dropped():
    rig, plant = _plant(lambda v: Truth(v, scale=1e3))
    ekf = PayloadEKF.for_plant(get_model("extensa"), plant)
    with pytest.raises(InputError, match=r"sensor value 'length' = \d+(\.\d+)? is outside the payload EKF's range "
                                         r"\[0.05, 0.6\] m .* in each of its first 20 readings: is the encoder "
                                         r"reporting metres \(not mm\)\?"):
        run_loop(plant, Hold(), ekf, steps=100)
    assert ekf.stats.steps == 20 and not plant.safe.is_open


def test_noise_and_resolution_attributes_each_count_on_their_own():
    class Res(Truth):
        keys = ("length",)
        resolution = 1e-3                                  # no noise attribute

    rig, plant = _plant(lambda v: Res(v))
    ekf = PayloadEKF.for_plant(get_model("extensa"), plant)
    assert ekf.config.length_resolution == 1e-3


def test_calibration_refuses_sensors_that_measure_nothing_it_fits(tmp_path):
    from softctl.calibration import calibration_run, make_plan

    arm = get_model("extensa")
    plan = make_plan(arm, duration=4)
    rigs = []

    def make_plant(seg):
        rig = SimRig(seed=0)
        rigs.append(rig)
        safe = SafeController(rig)
        return build_plant(safe, sensors=[("enc", Truth(controller_view(safe), key="encoder_length"))], rate=50)

    with pytest.raises(InputError, match=r"calibration needs a pose sensor the model predicts: .*length \(length\).*"
                                         r"the sensors report encoder_length \(nothing was pressurised\)"):
        calibration_run(arm, plan, make_plant, [tmp_path / "cal.csv"])
    assert len(rigs) == 1 and rigs[0].time == 0.0
