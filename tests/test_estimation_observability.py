"""Smallest observable payload: closed forms, Cramer-Rao bound vs the EKF, quantiser bias."""
import math

import numpy as np
import pytest

from softctl.estimation.compensation import loaded_static_inverse
from softctl.estimation.ekf import EKFConfig, PayloadEKF
from softctl.estimation.observability import payload_observability, quantisation_bias
from softctl.interfaces import Measurement
from softctl.models.extensa import BellowsArm, BellowsArmParams

P0 = BellowsArmParams()
EXP2 = loaded_static_inverse(P0, math.pi / 6, math.pi, 0.325, 0.0)   # paper's second experiment


def test_sensitivity_is_eq21_slope():
    o = payload_observability(BellowsArm(), np.zeros(6))
    assert o.sensitivity == pytest.approx(9.81 / (6 * 1900.0), rel=1e-12)    # 0.86 mm/kg
    o2 = payload_observability(BellowsArm(), EXP2)
    assert o2.sensitivity == pytest.approx(9.81 * math.cos(math.pi / 6) / (6 * 1900.0), rel=1e-9)
    assert o.one_count_payload == pytest.approx(1e-3 * 6 * 1900 / 9.81, rel=1e-12)


def test_quantisation_bias_closed_forms():
    q = 1e-3
    assert quantisation_bias(q, 0.0) == q / 2
    # first Fourier harmonic of the dithered quantiser: (q/pi) exp(-2 pi^2 s^2 / q^2)
    for s in (0.3e-3, 0.4e-3):
        assert quantisation_bias(q, s) == pytest.approx(q / math.pi * math.exp(-2 * math.pi ** 2 * s ** 2 / q ** 2),
                                                        rel=0.02)


def test_cramer_rao_bound_equals_the_ekf_covariance_at_a_static_pose():
    """A filter without process noise and without a command (pressures: unknown constants)
    on a static pose is batch least squares: its payload std after T seconds is the
    Fisher-information bound (the wide prior is negligible)."""
    cfg = EKFConfig(pressure_process_noise=0.0, payload_process_noise=0.0, payload_init_std=30.0,
                    pressure_init_std=1e6)
    o = payload_observability(BellowsArm(), EXP2, config=cfg, duration=10.0)
    ekf = PayloadEKF(BellowsArm(), cfg)
    for k in range(500):
        ekf.make_step(Measurement(0.02 * (k + 1), EXP2, {"length": 0.325}))
    assert ekf.estimate().payload_std == pytest.approx(o.std_after, rel=0.01)
    # closed form without the pressure term: sigma_l / sensitivity / sqrt(n), plus pressures
    A_over = P0.area / (6 * P0.stiffness)
    s_eff = math.sqrt(cfg.length_variance + 6 * (A_over * cfg.pressure_noise) ** 2)
    assert o.std_per_sample == pytest.approx(s_eff / o.sensitivity, rel=1e-9)


def test_steady_state_std_matches_the_random_walk_ekf():
    """Default filter (pressure process noise 5 kPa/sqrt(s) > sensor noise: no averaging of
    the pressures), commanded: its payload std settles at the scalar Riccati solution."""
    cfg = EKFConfig()
    o = payload_observability(BellowsArm(), EXP2, config=cfg)
    ekf = PayloadEKF(BellowsArm(), cfg)
    for k in range(1500):
        ekf.make_step(Measurement(0.02 * (k + 1), EXP2, {"length": 0.325}), EXP2)
    assert ekf.estimate().payload_std == pytest.approx(o.steady_state_std, rel=0.005)


def test_stated_smallest_payload_figures():
    """The figures written in softctl.estimation.observability and the README."""
    m = BellowsArm()
    straight = payload_observability(m, np.zeros(6))
    exp2 = payload_observability(m, EXP2)
    assert straight.smallest_payload == pytest.approx(0.15, abs=0.005)
    assert exp2.smallest_payload == pytest.approx(0.16, abs=0.005)
    undithered = payload_observability(m, np.zeros(6), config=EKFConfig(length_noise=0.0))
    assert undithered.smallest_payload == pytest.approx(0.70, abs=0.01)
    assert undithered.smallest_payload > 0.51 > exp2.smallest_payload
    # a longer average lowers the bound as 1/sqrt(T)
    assert exp2.std_at(40.0, 0.02) == pytest.approx(exp2.std_at(10.0, 0.02) / 2, rel=1e-12)


def test_payload_below_the_figure_is_not_resolved_above_it_is():
    """Same seeded noise: 0.05 kg (below 0.16 kg) is inside 2 sigma of zero; 0.51 kg is far out."""
    from test_estimation import LagRig, run

    res = {}
    for m in (0.05, 0.51):
        rig = LagRig(payload=m, seed=21, p0=EXP2)
        ekf = PayloadEKF(BellowsArm())
        est = run(ekf, rig, EXP2, 400)[-1]
        res[m] = est
    assert res[0.05].payload < 2 * res[0.05].payload_std
    assert res[0.51].payload > 4 * res[0.51].payload_std
