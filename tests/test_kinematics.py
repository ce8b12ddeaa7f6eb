"""Constant-curvature helpers against closed forms, on both backends."""
import math

import casadi as ca
import numpy as np
import pytest

from softctl import kinematics as kin
from softctl.backend import CASADI, NUMPY


@pytest.mark.parametrize("x", [0.0, 1e-6, 0.01, 0.0316, 0.0317, 0.3, 1.0, 2.5])
def test_series_match_closed_forms(x):
    y = x * x
    if x > 0:
        assert kin.sinc_sq(NUMPY, np.float64(y)) == pytest.approx(math.sin(x) / x, rel=1e-14)
        # 2 sin^2(x/2) / x^2 is the cancellation-free form of (1 - cos x)/x^2
        assert kin.cosc_sq(NUMPY, np.float64(y)) == pytest.approx(2 * math.sin(x / 2) ** 2 / x**2, rel=1e-13)
    else:
        assert kin.sinc_sq(NUMPY, np.float64(0.0)) == 1.0
        assert kin.cosc_sq(NUMPY, np.float64(0.0)) == 0.5
    assert kin.cos_sq(NUMPY, np.float64(y)) == pytest.approx(math.cos(x), abs=1e-15)


def test_dcosc_is_the_derivative():
    for y in [0.0, 5e-4, 2e-3, 0.5, 3.0]:
        h = 1e-6
        fd = (kin.cosc_sq(NUMPY, np.float64(y + h)) - kin.cosc_sq(NUMPY, np.float64(max(y - h, 0.0)))) / (
            (y + h) - max(y - h, 0.0))
        assert kin.dcosc_sq(NUMPY, np.float64(y)) == pytest.approx(fd, rel=1e-5, abs=1e-9)


def test_cc_tip_matches_models_md_formula():
    l, theta, phi = 0.3, 0.8, 2.1
    ref = (l / theta) * np.array([(1 - math.cos(theta)) * math.cos(phi),
                                  (1 - math.cos(theta)) * math.sin(phi), math.sin(theta)])
    got = kin.cc_tip(NUMPY, l, theta * math.cos(phi), theta * math.sin(phi))
    np.testing.assert_allclose(got, ref, rtol=1e-13)
    np.testing.assert_allclose(kin.cc_tip(NUMPY, l, 0.0, 0.0), [0, 0, l])


def test_bend_rotation_is_a_rotation_tilting_z_toward_phi():
    theta, phi = 1.1, -0.7
    R = np.array(kin.bend_rotation(NUMPY, theta * math.cos(phi), theta * math.sin(phi)), float)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 2], [math.sin(theta) * math.cos(phi),
                                         math.sin(theta) * math.sin(phi), math.cos(theta)], atol=1e-14)
    # the axis (-sin phi, cos phi, 0) is fixed
    n = np.array([-math.sin(phi), math.cos(phi), 0.0])
    np.testing.assert_allclose(R @ n, n, atol=1e-14)


def test_cc_tip_gradient_finite_and_exact_at_straight():
    b = ca.SX.sym("b", 2)
    l = ca.SX.sym("l")
    tip = ca.vertcat(*kin.cc_tip(CASADI, l, b[0], b[1]))
    J = ca.Function("J", [l, b], [ca.jacobian(tip, ca.vertcat(l, b))])
    j0 = np.array(J(0.3, [0.0, 0.0]))
    assert np.all(np.isfinite(j0))
    # d tip / d b at zero bend: l * (1/2) in x and y; d z / d l = 1
    np.testing.assert_allclose(j0, [[0, 0.15, 0], [0, 0, 0.15], [1, 0, 0]], atol=1e-14)
