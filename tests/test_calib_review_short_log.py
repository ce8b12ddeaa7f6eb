"""A log too short for its coefficients: the significance threshold of the correction terms is
Student's t on the residual degrees of freedom, so that a few samples' noise is not kept as a
"significant" model error (the normal quantile with 8 samples for 7 terms kept every term, the
1 mm encoder fitted to micrometres)."""
import csv
import math

import numpy as np
import pytest
from scipy.stats import t as student_t

from softctl.calibration import calibrate, read_log
from softctl.models.extensa import BellowsArm


def _log(path, seed, n):
    """``n`` rows of the nominal model itself (nothing to correct): a 1 mm encoder with 0.5 mm
    noise, an IMU with 0.5 deg noise on the bend vector, 300 Pa of pressure noise."""
    rng = np.random.default_rng(seed)
    arm = BellowsArm()
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", "P1", "P2", "P3", "P4", "P5", "P6", "length", "alpha", "beta"])
        for k in range(n):
            P = rng.uniform(-60e3, 160e3, 6)
            pose = arm.evaluate(P)
            length = 1e-3 * np.round((pose.length + 0.5e-3 * rng.standard_normal()) / 1e-3)
            bend = pose.alpha * np.array([math.cos(pose.beta), math.sin(pose.beta)])
            bend = bend + math.radians(0.5) * rng.standard_normal(2)
            w.writerow([0.02 * k, *(P + 300.0 * rng.standard_normal(6)), length, math.hypot(*bend),
                        math.atan2(bend[1], bend[0]) % (2 * math.pi)])
    return path


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_short_log_of_an_exact_model_keeps_no_correction_term(tmp_path, seed):
    arm = BellowsArm()
    log = read_log(_log(tmp_path / "short.csv", seed, 12), arm)
    res = calibrate(arm, log, ["none"], correction=True, validate="blocks")
    c = res.correction
    assert res.fit_samples == 8 and len(c.outputs) == 3
    terms = sorted({u for o in c.outputs for u in c.stats[o]})
    assert len(terms) == 7                                   # offset and the six pressure patterns
    # Bonferroni 1 % over 7 terms x 3 outputs, Student's t on 8 - 7 = 1 degree of freedom
    assert c.t_crit == pytest.approx(student_t.ppf(1 - 0.01 / (2 * 21), 1), rel=1e-9)
    assert {o: c.terms[o] for o in c.outputs} == {o: [] for o in c.outputs}
    assert res.rms_after == res.rms_before
