"""Sensorless load compensation on the simulated rig of softctl.hardware (hidden per-bellows
offsets, valve lag and dead time, pressure noise and quantisation, noise-free 1 mm encoder),
through the run loop: calibrate, then the paper's two loaded experiments."""
import math

import numpy as np
import pytest

pytest.importorskip("softctl.hardware.sim")
pytest.importorskip("softctl.loop")

from softctl.estimation.experiments import calibrate_on_sim_rig, run_on_sim_rig  # noqa: E402
from softctl.models.extensa import BellowsArm  # noqa: E402

PHASE, SETTLE = 12.0, 5.0


@pytest.fixture(scope="module")
def calibrated():
    cal = calibrate_on_sim_rig(seed=1, duration=60.0)
    return BellowsArm(cal.params), cal


def test_calibration_of_the_rig(calibrated):
    """The rig hides ~2 mm of length model error (per-bellows offsets); the output correction
    brings the residual down to the 1 mm quantiser's 0.29 mm."""
    _, cal = calibrated
    assert cal.names == ["stiffness"]
    assert cal.estimate[0] == pytest.approx(1927.3, abs=3 * cal.std_error[0] + 10)   # rig's mean k_i, seed 1
    c = cal.correction
    assert c.rms_before["length"] > 1.5e-3
    assert c.rms_after["length"] < 0.32e-3
    assert c.rms_after["bx"] < math.radians(1.0)


@pytest.fixture(scope="module")
def runs(calibrated):
    model, cal = calibrated
    return {(name, comp): run_on_sim_rig(name, comp, model, cal.correction, seed=1, dither=1e-3,
                                         phase=PHASE, settle=SETTLE)
            for name in ("bending", "length") for comp in (False, True)}


@pytest.mark.parametrize("name", ["bending", "length"])
@pytest.mark.parametrize("payload", [0.51, 0.9])
def test_compensation_on_the_rig(runs, name, payload):
    off, on = runs[name, False].phase_for(payload), runs[name, True].phase_for(payload)
    assert off.rms_alpha_deg > 0.5 * payload                      # the payload's effect, eq. 19
    assert on.rms_alpha_deg < off.rms_alpha_deg / 3
    assert on.rms_tip_mm < off.rms_tip_mm * 0.7                   # tip error includes the 1 mm dither
    assert abs(on.payload_estimate - payload) < 0.15


def test_without_dither_a_static_light_payload_hides_in_one_count(calibrated):
    """The observability analysis: noise-free 1 mm encoder, static pose -> 0.51 kg (0.38 mm)
    may not change the reading; with the 1 mm dither the estimate is right."""
    model, cal = calibrated
    plain = run_on_sim_rig("length", False, model, cal.correction, seed=1, phase=PHASE, settle=SETTLE)
    est = plain.phase_for(0.51).payload_estimate
    assert abs(est - 0.51) > 0.2
