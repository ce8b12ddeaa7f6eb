"""Short logs: the HAC covariance of a few residuals is biased low and itself noisy, so noise
passed as "significant" correction terms (a 16-row log of a rig equal to the model kept
``sin2``). The covariance is leverage-adjusted (HC3 inside the Newey-West sum) and a bandwidth
above 0 is referred to the Bartlett kernel's equivalent degrees of freedom
(:mod:`softctl.calibration.stats`)."""
import numpy as np
from scipy.stats import t as student_t

from softctl.calibration import calibrate, read_log, stats
from softctl.models.extensa import BellowsArm
from test_calib_review_short_log import _log


def test_pure_noise_regression_rejects_at_most_its_level_on_short_samples():
    """7 regressors (offset and six uniform pressures) against pure noise: a two-sided 1 % test
    of each coefficient on Student's t with n - 7 degrees of freedom rejects at most 1 % of the
    time (the uncorrected HAC covariance: 2.6 to 4.1 % at 12 to 24 samples)."""
    level, rejected, tests = 0.01, 0, 0
    for n in (12, 16, 24):
        crit = student_t.ppf(1 - level / 2, n - 7)
        for seed in range(120):
            rng = np.random.default_rng(seed)
            X = np.column_stack([np.ones(n), rng.uniform(-1, 1, (n, 6))])
            b, se, _, _ = stats.linear_fit(X, rng.standard_normal(n), np.zeros(n, int))
            rejected += int(np.sum(np.abs(b / se) > crit))
            tests += 7
    assert rejected / tests <= level


def test_logs_of_a_rig_equal_to_the_model_keep_no_correction_term(tmp_path):
    """20 seeds x 12, 16, 24 and 40 rows (a third held out as time blocks) of the nominal model
    itself: no correction term is kept at the 1 % family-wise level (without the small-sample
    correction 16 rows kept by/sin2 (seed 6) and bx/mean+sin2 (seed 15), 24 rows length/sin2
    (seed 17))."""
    arm = BellowsArm()
    kept = []
    for n in (12, 16, 24, 40):
        for seed in range(20):
            log = read_log(_log(tmp_path / f"n{n}-s{seed}.csv", seed, n), arm)
            c = calibrate(arm, log, ["none"], correction=True, validate="blocks").correction
            kept += [(n, seed, o, c.terms[o]) for o in c.outputs if c.terms[o]]
    assert kept == []
