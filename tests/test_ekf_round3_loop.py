"""The payload EKF in the tracking loop: readings it rejected do not reach the MPC (a length
encoder that reads 0.0 m in 10 % of its samples, a sensor implementing only the documented
Protocol); the tracking summary reports the EKF's rejections by reason; an early stop makes
no at-bound claim without an estimate; ``softctl track --ekf-opt NAME=VALUE``."""
from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

from _cli import run

from softctl.control.trajectory import builtin
from softctl.control.tracking import run_tracking
from softctl.estimation.ekf import EKFConfig, PayloadEKF
from softctl.interfaces import Measurement
from softctl.models import get_model


@pytest.fixture(scope="module")
def arm():
    return get_model("extensa")


def test_the_estimate_carries_only_the_readings_the_ekf_used(arm):
    ekf = PayloadEKF(arm, EKFConfig(sensors=("pressures", "length", "imu")))
    x = np.full(6, 5e4)
    r = arm.raw(x)
    good = {"length": float(r["length"][0]), "alpha": float(r["alpha"][0]), "beta": float(r["beta"][0]),
            "length_t": 0.0, "temperature": 21.0}
    for k in range(30):
        e = ekf.make_step(Measurement(t=0.02 * k, pressures=x, sensors=dict(good, length_t=0.02 * k)), x)
    assert e.sensors == dict(good, length_t=0.02 * 29)                # all used: passed as measured
    cases = {"length": 0.0, "alpha": math.nan}                          # out of range; a NaN IMU pair
    e = ekf.make_step(Measurement(t=0.6, pressures=x, sensors=dict(good, length_t=0.6, **cases)), x)
    # the length and both IMU keys left out; what the EKF does not judge passes
    assert e.sensors == {"length_t": 0.6, "temperature": 21.0}
    e = ekf.make_step(Measurement(t=0.62, pressures=x, sensors=dict(good, length_t=0.62, length=good["length"] + 0.03)), x)
    assert "length" not in e.sensors and "alpha" in e.sensors and ekf.rejected["length:gate"] == 1
    e = ekf.make_step(Measurement(t=0.64, pressures=x, sensors=dict(good, length_t=0.62)), x)    # a stale stamp
    assert "length" not in e.sensors and ekf.stats.stale["length"] == 1


class Glitchy:
    """Protocol-only length encoder (``open``, ``close``, ``read``; no ``keys``, ``noise`` or
    ``resolution``) on the simulated rig: the true length, or 0.0 m in ``rate`` of its samples."""

    def __init__(self, view, rate, seed=3):
        self.view, self.rate, self.rng = view, rate, np.random.default_rng(seed)

    def open(self):
        pass

    def close(self):
        pass

    def read(self):
        length = float(self.view.state()["length"])
        return {"length": 0.0 if self.rng.random() < self.rate else length}


def _glitch_run(arm, rate):
    from softctl.hardware.safety import SafeController, controller_view
    from softctl.hardware.sim import SimRig

    rig = SimRig(offset_scale=0, rest_length_offset=0, seed=1)
    safe = SafeController(rig)
    ekfs = []

    def make(plant):
        ekfs.append(PayloadEKF.for_plant(arm, plant))
        return ekfs[0]

    traj = builtin("figure8", arm, duration=4.0, dt=0.02)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")          # the notice that the payload estimate sits at 0 kg
        res = run_tracking(arm, traj, controller=safe, sensors=[("glitchy", Glitchy(controller_view(safe), rate))],
                           estimator=make)
    return res, ekfs[0]


def test_length_glitches_the_ekf_rejected_do_not_move_the_mpc(arm):
    clean, _ = _glitch_run(arm, 0.0)
    glitchy, ekf = _glitch_run(arm, 0.1)
    e0, e1 = clean.summary()["rms_tip_error_m"], glitchy.summary()["rms_tip_error_m"]
    # without the fix ~26 mm (each 0.0 m reading pulls the offset-free correction by the arm's length)
    assert e0 < 0.5e-3 and e1 < e0 * 1.2 + 0.02e-3, (e0, e1)
    n = ekf.rejected["length:range"]
    assert 10 <= n <= 40
    # and the summary (softctl track --json) reports what the EKF rejected, by reason
    s = glitchy.summary()
    assert s["ekf_rejects"] == n and s["ekf_rejects_by_reason"] == {"length:range": n}
    assert s["sensor_rejects"] == 0                   # 0.0 is finite: the plant passed it on
    assert clean.summary()["ekf_rejects"] == 0 and clean.summary()["ekf_rejects_by_reason"] == {}


def test_no_payload_estimate_at_the_end_makes_no_at_bound_claim(arm):
    class DiesAt:
        """The EKF, failing at its 120th step (the run stops early there)."""

        def __init__(self, ekf):
            self.ekf, self.k = ekf, 0

        def __getattr__(self, name):
            return getattr(self.ekf, name)

        def make_step(self, y):
            self.k += 1
            if self.k == 120:
                raise RuntimeError("estimator failed")
            return self.ekf.make_step(y)

    # the EKF's model 5 mm longer than the rig: every length reads short, the payload sits at 0 kg
    long = type(arm)(arm.params.replace(rest_length=arm.params.rest_length + 5e-3))
    traj = builtin("figure8", arm, duration=3.0, dt=0.02)
    with pytest.raises(RuntimeError) as ei:
        run_tracking(arm, traj, sensors=["sim-length"], estimator=lambda p: DiesAt(PayloadEKF.for_plant(long, p)))
    res = ei.value.tracking_result
    # at 0 kg until the stop, and the last step has no estimate: the summary's payload_estimate_kg
    # is null, so no claim about it
    assert math.isnan(res.payload_est[-1]) and np.all(res.payload_est[50:-1] < 1e-3)
    assert res.payload_at_bound is False
    # the same run without the failure, as long as the steps that ran, makes the claim
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        full = run_tracking(arm, traj, sensors=["sim-length"], estimator=lambda p: PayloadEKF.for_plant(long, p),
                            duration=0.02 * (res.steps - 1))
    assert full.payload_at_bound is True and 0.0 <= full.payload_est[-1] < 1e-3


TRACK = ("track", "extensa", "--duration", "1.5", "--sensor", "sim-length", "--estimate-payload", "--json")


def test_cli_ekf_opt_sets_the_ekf_noise_figures(capsys):
    code, out, err = run(capsys, *TRACK)
    assert code in (0, None), err
    base = json.loads(out)
    code, out, err = run(capsys, *TRACK, "--ekf-opt", "length_noise=0.01", "--ekf-opt", "length_resolution=1e-4")
    assert code in (0, None), err
    wide = json.loads(out)
    # a 10 mm encoder tells the payload ~15x less: its std stays near the prior's walk
    assert wide["payload_std_kg"] > 5 * base["payload_std_kg"]
    # the rig's hidden offsets put the model a few mm off: the default gate (10 sigma, a glitch
    # gate) drops none of its honest readings; a statistical 1e-6 gate drops tens of them (the
    # summary says so, one reason), which cost the lab study's closed loop a third of its
    # payload compensation; gate_probability=0 turns the gate off
    assert base["ekf_rejects"] == 0 and base["ekf_rejects_by_reason"] == {}
    code, out, err = run(capsys, *TRACK, "--ekf-opt", "gate_probability=1e-6")
    assert code in (0, None), err
    tight = json.loads(out)
    assert tight["ekf_rejects"] >= 10 and set(tight["ekf_rejects_by_reason"]) == {"length:gate"}
    code, out, err = run(capsys, *TRACK, "--ekf-opt", "gate_probability=0")
    assert code in (0, None), err
    s = json.loads(out)
    assert s["ekf_rejects"] == 0 and s["ekf_rejects_by_reason"] == {}


@pytest.mark.parametrize("item, says", [
    ("lenght_noise=0.001", "--ekf-opt lenght_noise: unknown EKF option; allowed: tau, "),
    ("length_noise=abc", "--ekf-opt length_noise 'abc' is not a number"),
    ("length_noise=nan", "--ekf-opt length_noise 'nan' is not finite"),
    ("length_noise=-1", "--ekf-opt length_noise=-1: EKFConfig.length_noise = -1.0 must be finite and >= 0"),
    ("dt=0.1", "--ekf-opt dt: set by --rate"),
    ("length_noise", "--ekf-opt 'length_noise' is not of the form KEY=VALUE"),
])
def test_cli_ekf_opt_refuses_a_bad_item_in_one_line(capsys, item, says):
    code, out, err = run(capsys, *TRACK, "--ekf-opt", item)
    assert code == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and says in lines[0], err
    if "allowed" in says:
        assert "length_noise" in lines[0] and "gate_probability" in lines[0] and "dt," not in lines[0]
