"""ExtenSA bellows arm: closed forms of paper 003 (with MODELS.md errata), backends, limits."""
import dataclasses
import math

import casadi as ca
import numpy as np
import pytest

from softctl.backend import NUMPY
from softctl.errors import GeometryError, InputError, LimitError, ParameterError, ShapeError
from softctl.models import get_model
from softctl.models.extensa import (BellowsArm, BellowsArmParams, bellows_angles, equilibrium,
                                    solve_wrench)

P = BellowsArmParams()
G = 9.81


def eq18(p, params=P):
    """Paper eq. 18 written independently of the model code."""
    n = params.n_bellows
    th = 2 * np.pi * np.arange(1, n + 1) / n      # paper eqs. 9-10: bellows i at 2 pi i / N
    pc, ps, pp = p @ np.cos(th), p @ np.sin(th), p.sum(-1)
    c1 = n * params.stiffness * params.radius / (2 * params.area)
    alpha = np.hypot(pc, ps) / c1
    beta = np.mod(np.arctan2(ps, pc) - np.pi, 2 * np.pi)
    length = params.radius * pp / (2 * c1) + params.rest_length
    return alpha, beta, length, c1


def random_pressures(rng, n=6, size=50):
    return rng.uniform(P.p_min, P.p_max, size=(size, n))


def test_unloaded_equals_eq18(rng):
    p = random_pressures(rng)
    pose = BellowsArm().evaluate(p)
    a, b, l, _ = eq18(p)
    np.testing.assert_allclose(pose.alpha, a, rtol=1e-13)
    np.testing.assert_allclose(pose.length, l, rtol=1e-13)
    d = np.angle(np.exp(1j * (pose.beta - b)))
    np.testing.assert_allclose(d, 0, atol=1e-12)
    assert np.all((pose.beta >= 0) & (pose.beta < 2 * np.pi))


def test_paper_numbering_bellows_1_at_60_deg():
    """Eqs. 9-10: bellows i at 2 pi i / N, so the first pressure column (bellows 1) sits at
    60 deg and the arm bends away from it, toward 240 deg; bellows 6 is on +x."""
    np.testing.assert_allclose(np.degrees(bellows_angles(P)), [60, 120, 180, 240, 300, 360])
    m = BellowsArm()
    for i in range(6):
        p = np.zeros(6)
        p[i] = 100e3
        b = m.evaluate(p).beta
        expect = math.radians(60 * (i + 1) + 180) % (2 * math.pi)
        assert abs(np.angle(np.exp(1j * (b - expect)))) < 1e-12


def test_angle_offset_and_explicit_balanced_layout():
    """angle_offset rotates the layout; explicit angles of two interleaved triangles are
    balanced and reproduce eq. 18 with those angles; an unbalanced layout is refused."""
    rot = BellowsArm(P.replace(angle_offset=math.radians(-60)))      # bellows 1 on +x
    p = np.array([100e3, 0, 0, 0, 0, 0])
    assert rot.evaluate(p).beta == pytest.approx(math.pi, abs=1e-12)
    th = np.radians([0, 120, 240, 40, 160, 280])
    arm = BellowsArm(P.replace(angles=tuple(th)))
    q = np.array([50e3, 0, 20e3, 0, 80e3, 10e3])
    pc, ps = q @ np.cos(th), q @ np.sin(th)
    c1 = 6 * P.stiffness * P.radius / (2 * P.area)
    np.testing.assert_allclose(arm.evaluate(q).bend, [-pc / c1, -ps / c1], rtol=1e-12)
    e = equilibrium(arm.params, q)                       # full per-bellows balance, same angles
    np.testing.assert_allclose(e["bend"], arm.evaluate(q).bend, rtol=1e-10)
    with pytest.raises(GeometryError, match="not balanced"):
        P.replace(angles=(0.0, 1.0, 2.0, 3.0, 4.0, 5.0))
    # an evenly spaced layout typed to 7 decimals (rad) is balanced to within the tolerance, and
    # its closed form agrees with the full per-bellows balance; 1e-4 rad off is refused
    typed = (0.0, 1.0471976, 2.0943951, 3.1415927, 4.1887902, 5.2359878)
    arm7 = BellowsArm(P.replace(angles=typed))
    np.testing.assert_allclose(arm7.evaluate(q).bend, equilibrium(arm7.params, q)["bend"], rtol=1e-7)
    with pytest.raises(GeometryError, match=r"not balanced.*to within 2e-07 n = 1.2e-06"):
        P.replace(angles=(1e-4,) + typed[1:])
    with pytest.raises(GeometryError, match="needs 6"):
        P.replace(angles=(0.0, 2.0, 4.0))


# MODELS.md defaults (A and k are not published; chosen near Table I), written here as printed
MODELS_MD = dict(n_bellows=6, radius=0.11, area=2.8e-3, stiffness=1900.0, rest_length=0.25,
                 length_min=0.10, length_max=0.50, alpha_max=math.radians(100.0),
                 p_min=-100e3, p_max=200e3)


def test_defaults_are_the_models_md_values():
    for name, value in MODELS_MD.items():
        assert getattr(P, name) == value, name


def test_table1_length_range_at_the_pressure_limits():
    """Eq. 18 with every bellows at one limit: l = l0 + A p / k (N cancels). By hand:
    0.25 - 2.8e-3 * 1e5 / 1900 = 0.1026316 m and 0.25 + 2.8e-3 * 2e5 / 1900 = 0.5447368 m,
    Table I's 0.1-0.5 m; the long end lies beyond length_max and is reported, not clipped."""
    m = BellowsArm()
    short, long_ = m.evaluate(np.full(6, P.p_min)), m.evaluate(np.full(6, P.p_max))
    assert short.length == pytest.approx(0.10263157894736843, abs=1e-14)
    assert long_.length == pytest.approx(0.5447368421052632, abs=1e-14)
    assert short.alpha == pytest.approx(0.0, abs=1e-15) and long_.alpha == pytest.approx(0.0, abs=1e-15)
    assert short.within_limits and not long_.within_limits
    assert long_.violations == ["length 0.5447 m > length_max 0.5 m"]
    # where the mechanical limits lie in pressure, p = (l - l0) k / A on every bellows:
    # length_max at 169.6 kPa (inside the box), length_min at -101.8 kPa (just below p_min)
    assert m.evaluate(np.full(6, 0.25 * 1900.0 / 2.8e-3)).length == pytest.approx(0.50, abs=1e-14)
    p_short = (0.10 - 0.25) * 1900.0 / 2.8e-3
    assert p_short == pytest.approx(-101785.7142857, rel=1e-12) and p_short < P.p_min


def _corners():
    bits = (np.arange(2 ** 6)[:, None] >> np.arange(6)) & 1
    return np.where(bits == 1, P.p_max, P.p_min)


def test_table1_bending_at_the_pressure_corners():
    """Over the 64 corners of the pressure box the bend is largest with three adjacent
    bellows at 200 kPa and the other three at -100 kPa: |Phi| = 200 (1 + 2 cos 60) +
    100 (1 + 2 cos 60) = 600 kPa, alpha = 600 kPa / C1 = 153.52 deg (C1 = 6 * 1900 * 0.11 /
    (2 * 2.8e-3) = 223928.6 Pa/rad); between two bellows (directions at 30 deg off) |Phi| =
    300 sqrt(3) kPa = 132.95 deg. Table I says bending up to 100 deg: the mechanical limit
    alpha_max bounds the poses, the bare model exceeds it at these corners and says so."""
    c1 = 6 * 1900.0 * 0.11 / (2 * 2.8e-3)
    assert c1 == pytest.approx(223928.57142857142, rel=1e-15)
    pose = BellowsArm().evaluate(_corners())
    deg = np.degrees(pose.alpha)
    assert deg.max() == pytest.approx(math.degrees(600e3 / c1), abs=1e-10)
    assert deg.max() == pytest.approx(153.5197919967756, abs=1e-9)
    # the six "three up, three down" corners reach the maximum, one per bellows direction
    top = np.flatnonzero(np.isclose(deg, deg.max(), rtol=0, atol=1e-9))
    assert len(top) == 6
    q = np.array([P.p_max, P.p_max, P.p_max, P.p_min, P.p_min, P.p_min])     # bellows 1-3 up
    assert math.degrees(BellowsArm().evaluate(q).alpha) == pytest.approx(153.5197919967756, abs=1e-9)
    # beta: away from bellows 2 (at 120 deg), toward 300 deg
    assert math.degrees(BellowsArm().evaluate(q).beta) == pytest.approx(300.0, abs=1e-9)
    # two adjacent bellows up, the opposite two down, the other two anywhere: 132.95 deg
    r = np.array([P.p_max, P.p_max, 0.0, P.p_min, P.p_min, 0.0])             # 1, 2 up; 4, 5 down
    assert math.degrees(BellowsArm().evaluate(r).alpha) == pytest.approx(132.95203985291062, abs=1e-9)
    assert math.degrees(BellowsArm().evaluate(r).beta) == pytest.approx(270.0, abs=1e-9)
    # every corner bending beyond alpha_max is reported outside the limits, never clipped
    over = deg > 100.0
    assert over.sum() > 0
    assert not np.any(pose.within_limits[over])
    assert all(any("alpha_max 100 deg" in v for v in pose.violations[i]) for i in np.flatnonzero(over))
    # just under 100 deg is reachable inside the pressure box and within every limit
    inside = BellowsArm().evaluate(q * (99.9 / 153.5197919967756))
    assert math.degrees(inside.alpha) == pytest.approx(99.9, abs=1e-9) and inside.within_limits


def test_zero_wrench_reduces_eq17_to_eq18(rng):
    p = random_pressures(rng)
    th = bellows_angles(6)
    pc, ps, pp = p @ np.cos(th), p @ np.sin(th), p.sum(-1)
    a, b, l = solve_wrench(NUMPY, pc, ps, pp, P)
    ra, rb, rl, _ = eq18(p)
    np.testing.assert_allclose(a, ra, rtol=1e-13)
    np.testing.assert_allclose(l, rl, rtol=1e-13)
    np.testing.assert_allclose(np.angle(np.exp(1j * (b - rb))), 0, atol=1e-12)


def test_wrench_solution_satisfies_eq16(rng):
    """Substitute the corrected eq. 17 back into eq. 16 (third row divided by A, eq. 4)."""
    p = random_pressures(rng, size=20)
    th = bellows_angles(6)
    pc, ps, pp = p @ np.cos(th), p @ np.sin(th), p.sum(-1)
    ta, tb, f = 3.0, -2.0, 15.0                      # N m, N m, N
    a, b, l = solve_wrench(NUMPY, pc, ps, pp, P, torque_alpha=ta, torque_beta=tb, force=f)
    c1 = 6 * P.stiffness * P.radius / (2 * P.area)
    ar = P.area * P.radius
    np.testing.assert_allclose(pc * np.cos(b) + ps * np.sin(b), ta / ar - c1 * a, rtol=1e-10, atol=1e-6)
    np.testing.assert_allclose(-pc * np.sin(b) + ps * np.cos(b), tb / ar, rtol=1e-10, atol=1e-6)
    np.testing.assert_allclose(pp, (f + 6 * P.stiffness * (l - P.rest_length)) / P.area, rtol=1e-12)


def eq19_residual(alpha0, alpha1, l1, m):
    """Eq. 19 with the left side moved: -m g l' (1 - cos a')/(A R a') - C1 a' + C1 a."""
    c1 = 6 * P.stiffness * P.radius / (2 * P.area)
    return -m * G * l1 * (1 - np.cos(alpha1)) / (P.area * P.radius * alpha1) - c1 * alpha1 + c1 * alpha0


@pytest.mark.parametrize("m", [0.51, 0.9, 5.0, 20.0])
def test_exact_payload_solves_eq19(rng, m):
    p = random_pressures(rng, size=40)
    arm = BellowsArm()
    free = arm.evaluate(p, payload_model="none")
    loaded = arm.evaluate(p, payload=m, payload_model="exact")
    c1 = 6 * P.stiffness * P.radius / (2 * P.area)
    res = eq19_residual(free.alpha, loaded.alpha, loaded.length, m)
    assert np.max(np.abs(res)) < 1e-9 * c1
    np.testing.assert_allclose(loaded.length, free.length + m * G * np.cos(loaded.alpha) / (6 * P.stiffness),
                               rtol=1e-13)
    # the weight straightens the hanging arm; it stretches it while the end plate faces
    # down (alpha < 90 deg) and compresses it past that; beta is unchanged
    assert np.all(loaded.alpha < free.alpha)
    down = loaded.alpha < math.pi / 2
    assert down.sum() > 10
    assert np.all(loaded.length[down] > free.length[down])
    assert np.all(loaded.length[~down] < free.length[~down])
    np.testing.assert_allclose(np.angle(np.exp(1j * (loaded.beta - free.beta))), 0, atol=1e-12)


def test_exact_matches_full_force_balance(rng):
    """The closed-form exact payload against the independent 3x3 Newton force balance."""
    p = random_pressures(rng, size=30)
    for m in (0.0, 0.9, 10.0):
        a = BellowsArm().evaluate(p, payload=m)
        e = equilibrium(P, p, payload=m)
        np.testing.assert_allclose(e["length"], a.length, rtol=1e-11)
        np.testing.assert_allclose(e["bend"], a.bend, atol=1e-11)
        np.testing.assert_allclose(e["tip"], a.tip, atol=1e-12)
        assert np.max(e["residual"]) < 1e-6


def test_offsets_change_the_force_balance_as_expected():
    """Per-bellows offsets: a longer rest length of bellows 6 (the paper's, on the +x axis)
    bends the unpressurised arm away from it, toward -x."""
    l0 = np.full(6, P.rest_length)
    l0[5] += 0.01
    e = equilibrium(P, np.zeros(6), rest_length=l0)
    assert e["bend"][0] < 0 and abs(e["bend"][1]) < 1e-12
    assert e["length"] == pytest.approx(P.rest_length + 0.01 / 6, rel=1e-12)


@pytest.mark.parametrize("m", [0.51, 0.9])
def test_paper_approximation_within_a_few_percent(m):
    """Eqs. 20-21 vs exact eq. 19 at the paper's loaded test pose (325 mm, alpha pi/6, beta pi)."""
    arm = BellowsArm()
    from scipy.optimize import least_squares

    def miss(p):
        q = arm.evaluate(p, check_pressures=False, payload_model="none")
        return [q.bend[0] + math.pi / 6, q.bend[1], q.length - 0.325]

    p = least_squares(miss, np.zeros(6)).x
    ex = arm.evaluate(p, payload=m, payload_model="exact")
    ap = arm.evaluate(p, payload=m, payload_model="approx")
    assert ap.alpha == pytest.approx(ex.alpha, rel=0.03)
    assert ap.length == pytest.approx(ex.length, rel=0.03)
    assert ap.alpha != ex.alpha       # the approximation is an approximation


def test_eq20_eq21_term_by_term_hand_values():
    """Eqs. 20-21 on bellows 6 (the +x axis) alone at p = 0.5 C1, m = 2 kg, by hand:
    alpha = p / C1 = 0.5 rad, beta = pi, l_m = l0 + A p / (N k) = 0.25 + R alpha / 2 = 0.2775 m;
    2 A R C1 = N k R^2 = 137.94 N m, m g l_m = 19.62 * 0.2775 = 5.44455 N m,
    alpha' = 137.94 / 143.38455 * 0.5 = 0.48101416784444 rad;
    l_m' = l_m + m g cos(alpha) / (N k) = 0.2775 + 19.62 * 0.87758256189 / 11400 = 0.27901036577757 m.
    cos(alpha') in eq. 21 would give 0.2790258 m, no cosine 0.2792211 m."""
    arm = BellowsArm()
    c1 = 6 * 1900.0 * 0.11 / (2 * 2.8e-3)
    p = np.zeros(6)
    p[5] = 0.5 * c1
    free = arm.evaluate(p)
    assert free.alpha == pytest.approx(0.5, abs=1e-15)
    assert free.length == pytest.approx(0.2775, abs=1e-15)
    ap = arm.evaluate(p, payload=2.0, payload_model="approx")
    assert 2 * P.area * P.radius * c1 == pytest.approx(137.94, rel=1e-14)          # = N k R^2
    assert 137.94 / (137.94 + 2.0 * 9.81 * 0.2775) * 0.5 == pytest.approx(0.4810141678444435, rel=1e-14)
    assert ap.alpha == pytest.approx(0.4810141678444435, abs=1e-14)
    assert ap.length == pytest.approx(0.27901036577756927, abs=1e-14)
    assert ap.beta == pytest.approx(math.pi, abs=1e-14)
    # the bend vector scales by the eq. 20 factor (direction unchanged)
    np.testing.assert_allclose(ap.bend, [-0.4810141678444435, 0.0], atol=1e-14)
    # and the tip is the constant-curvature tip of (l_m', alpha', beta)
    a, l = 0.4810141678444435, 0.27901036577756927
    np.testing.assert_allclose(ap.tip, [-(l / a) * (1 - math.cos(a)), 0.0, (l / a) * math.sin(a)], atol=1e-14)


def test_bellows_lengths_are_eq2(rng):
    """Eq. 2, l_i = l_m - alpha R cos(theta_i - beta). By hand for bellows 6 (+x) alone at
    p = 0.5 C1: alpha = 0.5 rad, beta = pi, l_m = 0.2775 m, so the pressurised bellows is the
    longest, 0.2775 + 0.5 * 0.11 = 0.3325 m, and bellows 3 opposite it the shortest, 0.2225 m."""
    arm = BellowsArm()
    p = np.zeros(6)
    p[5] = 0.5 * 6 * 1900.0 * 0.11 / (2 * 2.8e-3)
    lengths = arm.raw(p)["bellows_lengths"][0]
    assert lengths[5] == pytest.approx(0.3325, abs=1e-14)
    assert lengths[2] == pytest.approx(0.2225, abs=1e-14)
    np.testing.assert_allclose(lengths[[0, 4]], 0.2775 + 0.055 * 0.5, atol=1e-14)     # 60, 300 deg: 0.305 m
    q = random_pressures(rng, size=20)
    a, b, l, _ = eq18(q)
    th = 2 * np.pi * np.arange(1, 7) / 6
    ref = l[:, None] - a[:, None] * P.radius * np.cos(th[None, :] - b[:, None])
    np.testing.assert_allclose(arm.raw(q)["bellows_lengths"], ref, rtol=1e-12)


@pytest.mark.parametrize("m", [0.51, 0.9, 5.0])
def test_eq20_eq21_on_random_poses(rng, m):
    """Eqs. 20-21 written from the paper on top of the independent eq. 18 (``eq18`` above)."""
    p = random_pressures(rng, size=30)
    a, b, l, c1 = eq18(p)
    ap = BellowsArm().evaluate(p, payload=m, payload_model="approx")
    k20 = 2 * P.area * P.radius * c1
    np.testing.assert_allclose(ap.alpha, k20 / (k20 + m * G * l) * a, rtol=1e-13)
    np.testing.assert_allclose(ap.length, m * G * np.cos(a) / (6 * P.stiffness) + l, rtol=1e-13)
    np.testing.assert_allclose(np.angle(np.exp(1j * (ap.beta - b))), 0, atol=1e-12)


@pytest.mark.parametrize("n", [3, 4, 5, 6, 8])
def test_one_bellows_bends_away_from_it(n):
    arm = BellowsArm(BellowsArmParams(n_bellows=n))
    for i, t in enumerate(bellows_angles(n)):
        p = np.zeros(n)
        p[i] = 50e3
        pose = arm.evaluate(p)
        e = np.array([math.cos(t), math.sin(t)])
        assert pose.bend @ e < 0 and pose.tip[:2] @ e < 0
        assert pose.beta == pytest.approx((t + math.pi) % (2 * math.pi), abs=1e-12)


def test_casadi_matches_numpy(rng):
    arm = BellowsArm()
    outs = ["tip", "bend", "length", "alpha", "beta", "bellows_lengths"]
    for model in ("none", "approx", "exact"):
        f = arm.casadi_function(outs, payload_model=model)
        p = random_pressures(rng, size=20)
        for row in p:
            m = float(rng.uniform(0, 3))
            num = arm.raw(row, payload=m, payload_model=model)
            cas = f(row, m)
            for name, c in zip(outs, cas):
                np.testing.assert_allclose(np.array(c).ravel(), num[name][0].ravel(), rtol=1e-12, atol=1e-15)


def test_casadi_jacobian_matches_finite_differences(rng):
    arm = BellowsArm()
    f = arm.casadi_function(["tip", "length"], payload_model="exact")
    p = ca.SX.sym("p", 6)
    m = ca.SX.sym("m")
    tip, length = f(p, m)
    J = ca.Function("J", [p, m], [ca.jacobian(ca.vertcat(tip, length), ca.vertcat(p, m))])
    for _ in range(5):
        p0 = random_pressures(rng, size=1)[0]
        m0 = 0.9
        jac = np.array(J(p0, m0))
        fd = np.zeros_like(jac)
        for j in range(7):
            h = 10.0 if j < 6 else 1e-4
            dp = np.zeros(7)
            dp[j] = h
            def val(d):
                r = arm.raw(p0 + d[:6], payload=m0 + d[6])
                return np.concatenate([r["tip"][0], r["length"]])
            fd[:, j] = (val(dp) - val(-dp)) / (2 * h)
        np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-12)


def test_gradients_finite_at_zero_pressure_difference():
    arm = BellowsArm()
    for model in ("none", "approx", "exact"):
        f = arm.casadi_function(["tip", "bend", "length"], payload_model=model)
        p = ca.SX.sym("p", 6)
        out = ca.vertcat(*f(p, 0.9))
        J = ca.Function("J", [p], [ca.jacobian(out, p)])
        for level in (0.0, 50e3, -30e3):
            jac = np.array(J(np.full(6, level)))
            assert np.all(np.isfinite(jac)) and np.abs(jac).max() > 0


def test_symbolic_parameters_give_design_gradients():
    """d alpha / d area > 0 and d alpha / d radius < 0 (the paper's design remark on eq. 18)."""
    arm = BellowsArm()
    f = arm.casadi_function(["bend"], symbolic=["area", "radius"], payload_model="none")
    th = ca.SX.sym("th", 2)
    p0 = np.array([0, 0, 0, 100e3, 100e3, 100e3])
    b = f(p0, 0.0, th)
    a2 = ca.sumsqr(b)
    g = ca.Function("g", [th], [ca.gradient(a2, th)])(np.array([P.area, P.radius]))
    assert float(g[0]) > 0 and float(g[1]) < 0


def test_invalid_geometry_and_input_errors():
    with pytest.raises(GeometryError, match="n_bellows = 2"):
        BellowsArmParams(n_bellows=2)
    with pytest.raises(GeometryError, match="n_bellows"):
        BellowsArmParams(n_bellows=6.0)
    with pytest.raises(GeometryError, match="radius = -0.1"):
        BellowsArmParams(radius=-0.1)
    with pytest.raises(GeometryError, match="p_min"):
        BellowsArmParams(p_min=3e5)
    with pytest.raises(ParameterError, match="unknown parameter 'radiu'"):
        P.replace(radiu=0.1)
    arm = BellowsArm()
    with pytest.raises(ShapeError, match=r"shape \(6,\)"):
        arm.evaluate(np.zeros(5))
    with pytest.raises(InputError, match=r"pressures\[2\] = nan"):
        arm.evaluate([0, 0, np.nan, 0, 0, 0])
    with pytest.raises(LimitError, match=r"channel 2 = 250000 Pa is outside the limits \[-100000, 200000\]"):
        arm.evaluate([0, 250e3, 0, 0, 0, 0])
    with pytest.raises(InputError, match="payload"):
        arm.evaluate(np.zeros(6), payload=-1)
    with pytest.raises(ParameterError, match="payload_model"):
        arm.evaluate(np.zeros(6), payload_model="exactly")


def test_limits_reported_not_clipped():
    arm = BellowsArm()
    pose = arm.evaluate(np.full(6, P.p_max))
    assert not pose.within_limits
    assert pose.length > P.length_max                 # reported as computed
    assert any("length_max" in v for v in pose.violations)
    batch = arm.evaluate(np.stack([np.zeros(6), np.full(6, P.p_max)]))
    assert list(batch.within_limits) == [True, False]


def test_params_from_strings_and_registry():
    p = P.with_strings(["radius=0.09", "n_bellows=4"])
    assert p.radius == 0.09 and p.n_bellows == 4 and isinstance(p.n_bellows, int)
    with pytest.raises(ParameterError, match="n_bellows='4.5'"):
        P.with_strings(["n_bellows=4.5"])
    assert isinstance(get_model("extensa"), BellowsArm)
    assert dataclasses.is_dataclass(P)
