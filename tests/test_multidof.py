"""Multi-DOF module and manipulator (paper 001): tests against independent references.

References used: the paper's eqs. 5, 7, 15, 16 re-implemented here with numpy, a
numerical integration of the constant-curvature backbone ODE, finite differences,
the published characterisation points, and closed forms of the pressure law.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from softctl import kinematics as kin
from softctl.backend import NUMPY
from softctl.errors import GeometryError, InputError, LimitError, ShapeError
from softctl.models import get_model
from softctl.models import multidof as md

RNG_SEED = 20261214


@pytest.fixture(scope="module")
def manip():
    return md.Manipulator()


@pytest.fixture(scope="module")
def module():
    return md.Module()


def _random_pressures(model, rows, seed=RNG_SEED):
    lo, hi = model.pressure_limits()
    rng = np.random.default_rng(seed)
    return lo + (hi - lo) * rng.random((rows, model.n_inputs))


# --- geometry -------------------------------------------------------------------------

def test_channel_offset_from_section_geometry():
    g = md.channel_geometry(0.047, 0.003)
    # outer wall and septum are 3 mm
    assert 0.0235 - (g.flat_distance + g.radius) == pytest.approx(0.003, abs=1e-15)
    assert math.hypot(g.flat_distance - g.radius, g.radius - g.flat_distance) == pytest.approx(0.003)
    assert g.cavity_half_width == pytest.approx(g.flat_distance - 0.003)
    # centroid of the semicircle by brute-force area integration (independent of 4 rho/(3 pi))
    n = 2000
    t = (np.arange(n) + 0.5) / n * g.radius          # distance beyond the flat side
    half_chord = np.sqrt(g.radius ** 2 - t ** 2)
    area = np.sum(2 * half_chord) * (g.radius / n)
    centroid = np.sum(2 * half_chord * t) * (g.radius / n) / area
    assert area == pytest.approx(g.area, rel=1e-5)
    assert g.offset == pytest.approx(g.flat_distance + centroid, rel=1e-6)
    assert g.offset == pytest.approx(0.01521, abs=1e-5)
    assert md.ModuleParams().offset == g.offset == md.ManipulatorParams().offset_1


def test_channel_directions_cancel_exactly():
    for n in (3, 4, 5, 6, 8):
        d = md.channel_directions(n)
        ref = [(math.cos(2 * math.pi * j / n), math.sin(2 * math.pi * j / n)) for j in range(n)]
        assert np.allclose(d, ref, atol=1e-15)
        assert sum(c for c, _ in d) == pytest.approx(0.0, abs=1e-15)
        assert sum(s for _, s in d) == pytest.approx(0.0, abs=1e-15)
    assert md.antagonism_weights(4) == [(0, 2, 1.0), (1, 3, 1.0)]
    assert md.antagonism_weights(3) == [(0, 1, 0.5), (0, 2, 0.5), (1, 2, 0.5)]


# --- least-squares CC map vs the paper's eqs. 5 and 7 ---------------------------------

def _eq7(l1, l2, l3, l4, b):
    """Paper eq. 7, literally."""
    return ((l1 - 3 * l2 + l3 + l4) * np.sqrt((l4 - l2) ** 2 + (l3 - l1) ** 2)
            / (b * (l1 + l2 + l3 + l4) * (l4 - l2)))


def test_eq7_equals_least_squares_kappa_when_opposite_sums_match():
    rng = np.random.default_rng(RNG_SEED)
    b = md.DEFAULT_OFFSET
    l1, l2, l4 = 0.15 + 0.03 * rng.random((3, 200))
    l3 = l2 + l4 - l1                                   # l1 + l3 = l2 + l4
    keep = np.abs(l4 - l2) > 1e-4                        # eq. 7 is singular at l2 = l4
    l, bx, by = md.cc_from_channels(NUMPY, [l1, l2, l3, l4], b)
    _, kappa, _ = md.arc_parameters(NUMPY, l, bx, by)
    assert np.allclose(kappa[keep], np.abs(_eq7(l1, l2, l3, l4, b))[keep], rtol=1e-11)
    # eq. 7 gives the magnitude with the sign of (l1-3l2+l3+l4)/(l4-l2) = 2 > 0 here
    assert np.all(_eq7(l1, l2, l3, l4, b)[keep] > 0)


def test_eq5_phi_agrees():
    rng = np.random.default_rng(RNG_SEED + 1)
    L = 0.15 + 0.03 * rng.random((4, 300))
    l, bx, by = md.cc_from_channels(NUMPY, list(L), md.DEFAULT_OFFSET)
    _, _, phi = md.arc_parameters(NUMPY, l, bx, by)
    l1, l2, l3, l4 = L
    ref = np.mod(np.arctan2(l4 - l2, l3 - l1), 2 * np.pi)  # eq. 5, quadrant resolved
    assert np.allclose(phi, ref, atol=1e-12)
    # the paper's principal-value arctan agrees modulo pi
    d = np.mod(phi - np.arctan((l4 - l2) / (l3 - l1)), np.pi)
    assert np.allclose(np.minimum(d, np.pi - d), 0, atol=1e-9)
    assert np.all((phi >= 0) & (phi < 2 * np.pi))


def test_least_squares_map_is_exact_for_cc_consistent_lengths():
    """Channel lengths generated from eq. 2 are mapped back exactly, for n = 3..6."""
    rng = np.random.default_rng(RNG_SEED + 2)
    for n in (3, 4, 5, 6):
        l, theta, phi, b = 0.1 + 0.05 * rng.random(), 2.5 * rng.random(), 2 * np.pi * rng.random(), 0.015
        lj = [l - theta * b * math.cos(2 * math.pi * j / n - phi) for j in range(n)]
        l_, bx, by = md.cc_from_channels(NUMPY, lj, b)
        th, kap, ph = md.arc_parameters(NUMPY, l_, bx, by)
        assert l_ == pytest.approx(l, rel=1e-13)
        assert th == pytest.approx(theta, rel=1e-12)
        assert kap == pytest.approx(theta / l, rel=1e-12)
        assert ph == pytest.approx(phi, abs=1e-12)


def test_straight_segment_reports_phi_zero(module):
    r = module.raw(np.array([[0.0] * 4, [5e3] * 4, [3e3, 0, 3e3, 0]]))
    assert np.all(r["phi"] == 0.0)
    assert np.all(r["theta"] == 0.0)
    assert np.all(r["bend"] == 0.0)


# --- direction of bending ---------------------------------------------------------------

def test_one_channel_bends_each_module_away_from_it(manip):
    p = manip.params
    splits = [(0, p.channels_1), (p.channels_1, p.channels_2)]
    for mod, (start, n) in enumerate(splits):
        dirs = [(math.cos(2 * math.pi * j / n), math.sin(2 * math.pi * j / n)) for j in range(n)]
        for j in range(n):
            P = np.zeros(manip.n_inputs)
            P[start + j] = 6e3
            r = manip.raw(P)
            bend = r["bend"][0, mod]
            other = r["bend"][0, 1 - mod]
            assert np.linalg.norm(bend) > 0.05
            assert np.dot(bend, dirs[j]) / np.linalg.norm(bend) == pytest.approx(-1.0, abs=1e-12)
            assert np.all(other == 0.0)
            phi = r["phi"][0, mod]
            away = (2 * math.pi * j / n + math.pi) % (2 * math.pi)
            assert min(abs(phi - away), 2 * math.pi - abs(phi - away)) < 1e-12
            if mod == 0:   # module 1 carries the whole chain away from the channel
                assert np.dot(r["tip"][0, :2], dirs[j]) < -0.02


def test_paper_pick_and_place_moves(manip):
    """Section 4.2: Ch1 of module 2 then Ch4 of module 1 swing the tip sideways from rest."""
    rest = manip.tip(np.zeros(8))
    P = np.zeros(8)
    P[4] = 8e3
    a = manip.tip(P)
    P[3] = 8e3
    b = manip.tip(P)
    assert a[0] < rest[0] - 0.01 and abs(a[1]) < 1e-12   # module 2 bends away from its +x channel
    assert b[1] > a[1] + 0.05                            # module 1 bends away from Ch4 (-y)


# --- chain ---------------------------------------------------------------------------

def _law(p, pressures):
    """The pressure law written out independently for one module's pressures (Pa)."""
    u = np.asarray(pressures, float) / 10e3
    n = len(u)
    q = 0.0
    for j in range(n):
        for k in range(j + 1, n):
            q += max(0.0, -math.cos(2 * math.pi * (j - k) / n)) * u[j] * u[k]
    return p.elong_gain * u * np.exp(p.elong_rate * u) / (1 + p.stiffening * q)


def test_straight_chain_is_sum_of_lengths(manip):
    p = manip.params
    for level in (0.0, 4e3, 9e3):
        P = np.full(8, level)
        tip = manip.tip(P)
        e1, e2 = _law(p, P[:4])[0], _law(p, P[4:7])[0]
        expect = p.length_1 * (1 + e1) + p.dead_1 + p.length_2 * (1 + e2) + p.dead_2
        assert tip == pytest.approx([0.0, 0.0, expect], abs=1e-15)
        r = manip.raw(P)
        assert np.allclose(r["rotation"][0], np.eye(3), atol=1e-15)
        assert r["grasp_point"][0] == pytest.approx([0, 0, expect + p.grasp_offset], abs=1e-15)
    assert manip.tip(np.zeros(8))[2] == pytest.approx(0.123 + 0.010 + 0.078 + 0.010)


def _eq15(kappa, phi, theta):
    """Paper eq. 15 with its (3, 3) entry corrected from cos(phi) to cos(theta)."""
    c, s, ct, st = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
    r = 1.0 / kappa
    return np.array([
        [c * c * ct + s * s, c * s * (ct - 1), c * st, r * c * (1 - ct)],
        [c * s * (ct - 1), s * s * ct + c * c, s * st, r * s * (1 - ct)],
        [-c * st, -s * st, ct, r * st],
        [0, 0, 0, 1.0]])


def _eq16(d):
    t = np.eye(4)
    t[2, 3] = d
    return t


def test_eq15_as_printed_is_not_a_rotation_and_corrected_is():
    phi, theta = 0.7, 1.1
    t = _eq15(3.0, phi, theta)
    assert np.allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-14)
    printed = t.copy()
    printed[2, 2] = math.cos(phi)
    assert not np.allclose(printed[:3, :3] @ printed[:3, :3].T, np.eye(3), atol=1e-3)


def test_chain_matches_homogeneous_matrices_of_eqs_15_to_17(manip):
    p = manip.params
    P = _random_pressures(manip, 25)
    r = manip.raw(P)
    for i in range(P.shape[0]):
        T = np.eye(4)
        joints = []
        for m, d in enumerate((p.dead_1, p.dead_2)):
            T = T @ _eq15(r["kappa"][i, m], r["phi"][i, m], r["theta"][i, m])
            joints.append(T[:3, 3].copy())
            T = T @ _eq16(d)
            joints.append(T[:3, 3].copy())
        assert np.allclose(r["tip"][i], T[:3, 3], atol=1e-14)
        assert np.allclose(r["rotation"][i], T[:3, :3], atol=1e-13)
        assert np.allclose(r["joints"][i], joints, atol=1e-14)


def test_chain_matches_integrated_backbone(manip):
    """Integrate dp/ds = R e_z, dR/ds = R [w]x with w = kappa (-sin phi, cos phi, 0)."""
    p = manip.params
    P = _random_pressures(manip, 4, seed=RNG_SEED + 3)
    r = manip.raw(P)

    def rhs(_, y, w):
        R = y[3:].reshape(3, 3)
        W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        return np.concatenate([R[:, 2], (R @ W).ravel()])

    for i in range(P.shape[0]):
        y = np.concatenate([np.zeros(3), np.eye(3).ravel()])
        for m, d in enumerate((p.dead_1, p.dead_2)):
            k, ph = r["kappa"][i, m], r["phi"][i, m]
            w = k * np.array([-math.sin(ph), math.cos(ph), 0.0])
            sol = solve_ivp(rhs, (0, r["lengths"][i, m]), y, args=(w,), rtol=1e-12, atol=1e-14)
            y = sol.y[:, -1]
            y[:3] = y[:3] + d * y[3:].reshape(3, 3)[:, 2]      # eq. 16 along the local z
        assert np.allclose(y[:3], r["tip"][i], atol=1e-9)
        assert np.allclose(y[3:].reshape(3, 3), r["rotation"][i], atol=1e-9)


def test_backbone_ends_at_tip_and_starts_at_origin(manip):
    pose = manip.evaluate(_random_pressures(manip, 3))
    assert np.allclose(pose.backbone[:, 0], 0.0)
    assert np.allclose(pose.backbone[:, -1], pose.tip, atol=1e-15)
    # every backbone point of module 1 lies on its CC arc: distance to the centre = 1/kappa
    for b in range(3):
        k, ph = pose.kappa[b, 0], pose.phi[b, 0]
        centre = np.array([math.cos(ph), math.sin(ph), 0.0]) / k
        pts = pose.backbone[b, :15]
        assert np.allclose(np.linalg.norm(pts - centre, axis=1), 1 / k, rtol=1e-12)


# --- numeric vs CasADi, Jacobians ---------------------------------------------------------

@pytest.mark.parametrize("name", ["manipulator", "module"])
def test_numeric_equals_casadi(name):
    model = get_model(name)
    f = model.casadi_function()
    P = _random_pressures(model, 40)
    num = model.raw(P)
    for i in range(P.shape[0]):
        out = f.call({"p": P[i]})
        for key, val in num.items():
            assert np.allclose(np.asarray(out[key]).ravel(), np.ravel(val[i]), rtol=1e-12,
                               atol=1e-12), key


def test_numeric_equals_casadi_four_plus_four():
    model = md.Manipulator(md.ManipulatorParams(channels_2=4))
    assert model.n_inputs == 9 and model.input_names[-1] == "gripper"
    f = model.casadi_function(["tip", "bend"])
    P = _random_pressures(model, 10)
    num = model.raw(P)
    for i in range(10):
        assert np.allclose(np.asarray(f(P[i])[0]).ravel(), num["tip"][i], rtol=1e-12, atol=1e-12)


def _fd_jacobian(fun, x, h):
    cols = []
    for k in range(x.size):
        e = np.zeros_like(x)
        e[k] = h[k] if np.ndim(h) else h
        cols.append((fun(x + e) - fun(x - e)) / (2 * e[k]))
    return np.stack(cols, axis=1)


def test_casadi_jacobian_matches_finite_differences(manip):
    import casadi as ca

    f = manip.casadi_function(["tip", "grasp_point", "bend", "channel_lengths"])
    P = ca.SX.sym("p", manip.n_inputs)
    outs = f(P)
    J = ca.Function("J", [P], [ca.jacobian(o, P) for o in outs])
    for x in _random_pressures(manip, 5):
        jac = J(x)
        for k, key in enumerate(["tip", "grasp_point", "bend", "channel_lengths"]):
            fd = _fd_jacobian(lambda v: np.ravel(manip.raw(v)[key][0]), x, 1.0)
            assert np.allclose(np.asarray(jac[k]), fd, rtol=1e-6, atol=1e-11), key


def test_symbolic_geometry_parameters(manip):
    import casadi as ca

    names = ["length_1", "length_2", "dead_1", "dead_2", "offset_1", "offset_2",
             "grasp_offset", "elong_gain", "elong_rate", "stiffening"]
    f = manip.casadi_function(["tip", "grasp_point"], symbolic=names)
    base = np.array([getattr(manip.params, n) for n in names])
    x = _random_pressures(manip, 1)[0]
    th = base * (1 + 0.1 * np.random.default_rng(RNG_SEED).standard_normal(base.size))

    def numeric(t):
        m = md.Manipulator(manip.params.replace(**dict(zip(names, map(float, t)))))
        r = m.raw(x)
        return np.concatenate([r["tip"][0], r["grasp_point"][0]])

    out = f(x, th)
    assert np.allclose(np.concatenate([np.asarray(o).ravel() for o in out]), numeric(th), rtol=1e-12, atol=1e-13)
    T = ca.SX.sym("t", len(names))
    J = ca.Function("J", [T], [ca.jacobian(ca.vertcat(*f(x, T)), T)])
    fd = _fd_jacobian(numeric, th, 1e-6 * np.abs(th))
    assert np.allclose(np.asarray(J(th)), fd, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("level", [0.0, 6e3])
def test_gradients_finite_at_zero_pressure_and_zero_bending(manip, level):
    """level 0: zero pressure; 6 kPa on every channel: straight but elongated."""
    import casadi as ca

    keys = ["tip", "rotation", "grasp_point", "bend", "channel_lengths", "lengths"]
    f = manip.casadi_function(keys)
    P = ca.SX.sym("p", manip.n_inputs)
    J = ca.Function("J", [P], [ca.jacobian(o, P) for o in f(P)])
    x = np.full(manip.n_inputs, level)
    for k, jac in enumerate(J(x)):
        jac = np.asarray(jac)
        assert np.all(np.isfinite(jac)), keys[k]
        fd = _fd_jacobian(lambda v: np.ravel(manip.raw(v)[keys[k]][0]), x, 0.5)
        assert np.allclose(jac, fd, rtol=1e-6, atol=1e-11), keys[k]
    # closed form at zero pressure: d eps / dP = a / P_REF, so a single channel of
    # module 1 bends at d theta/dP = (2/n) L1 a / (P_REF b)
    if level == 0.0:
        p = manip.params
        jb = np.asarray(J(x)[3])                         # bend: [bx1, by1, bx2, by2]
        slope = 2 / 4 * p.length_1 * p.elong_gain / (md.P_REF * p.offset_1)
        assert jb[0, 0] == pytest.approx(-slope, rel=1e-12)
        assert jb[1, 1] == pytest.approx(-slope, rel=1e-12)


# --- the fitted pressure law -----------------------------------------------------------------

def test_law_is_the_documented_formula(module):
    rng = np.random.default_rng(RNG_SEED + 4)
    p = module.params
    for P in 10.19e3 * rng.random((20, 4)):
        lengths = module.raw(P)["channel_lengths"][0]
        assert np.allclose(lengths, p.length * (1 + _law(p, P)), rtol=1e-14)


def test_fit_recovers_stored_coefficients_and_residuals():
    fit = md.fit_pressure_law()
    assert fit.success
    assert fit.gain == pytest.approx(md.FIT_GAIN, rel=1e-6)
    assert fit.rate == pytest.approx(md.FIT_RATE, rel=1e-6)
    assert fit.stiffening == pytest.approx(md.FIT_STIFFENING, rel=1e-6)
    # the residual table of the module docstring, derived here: published points (MODELS.md),
    # model values from the law written out in this file and the least-squares CC map
    m = md.Module()
    p = m.params
    published = [((1,), 10.19e3, 123.95), ((1, 2), 9.32e3, 115.0), ((1, 2, 3), 9.04e3, 28.91),
                 ((1,), 10.19e3, 124.5), ((1, 2), 9.32e3, 116.7), ((1, 2, 3), 9.04e3, 29.36)]
    phis = np.arange(4) * math.pi / 2                # channels at 0, 90, 180, 270 deg
    derived = []
    for chans, P, deg in published:
        x = np.zeros(4)
        x[[c - 1 for c in chans]] = P
        lj = p.length * (1 + _law(p, x))
        theta = np.hypot(lj @ np.cos(phis), lj @ np.sin(phis)) * (2 / 4) / p.offset
        derived.append(math.degrees(theta) / deg - 1)
    elong = p.length * _law(p, np.full(4, 10.19e3)).mean()
    derived.append(elong / 14.75e-3 - 1)
    np.testing.assert_allclose([r.relative for r in fit.residuals], derived, rtol=1e-5, atol=1e-9)
    # as printed in the docstring (percent, two decimals)
    assert [round(100 * r, 2) for r in derived] == [+1.00, -0.25, +1.50, +0.55, -1.71, -0.06, -1.10]
    assert fit.rms_relative == pytest.approx(math.sqrt(np.mean(np.square(derived))), rel=1e-5)
    assert fit.rms_relative == pytest.approx(0.0105, abs=5e-5)
    assert fit.max_relative == pytest.approx(max(map(abs, derived)), rel=1e-5)
    # another start reaches the same minimum
    other = md.fit_pressure_law(start=(0.01, 3.0, 1.0))
    assert other.gain == pytest.approx(fit.gain, rel=1e-6)


def test_default_model_reproduces_characterisation_points(module):
    """With the stored defaults, evaluated through the public model API (not the fit code)."""
    published = {(1,): (10.19e3, 123.95, 124.5), (1, 2): (9.32e3, 115.0, 116.7),
                 (1, 2, 3): (9.04e3, 28.91, 29.36)}
    for chans, (P, exp_deg, fem_deg) in published.items():
        x = np.zeros(4)
        x[[c - 1 for c in chans]] = P
        theta = math.degrees(module.evaluate(x).theta[0, 0])
        for ref in (exp_deg, fem_deg):
            assert abs(theta / ref - 1) < 0.0172
    elong = module.evaluate(np.full(4, 10.19e3)).lengths[0, 0] - 0.150
    assert abs(elong / 14.75e-3 - 1) < 0.0172
    # the linear superposition the law replaces: two channels would bend sqrt(2) x one
    th1 = module.raw([9.32e3, 0, 0, 0])["theta"][0]
    th2 = module.raw([9.32e3, 9.32e3, 0, 0])["theta"][0]
    assert th2 / th1 == pytest.approx(math.sqrt(2), rel=1e-12)     # no adjacent stiffening
    th3 = module.raw([9.04e3, 9.04e3, 9.04e3, 0])["theta"][0]
    th1b = module.raw([9.04e3, 0, 0, 0])["theta"][0]
    p = module.params
    assert th3 / th1b == pytest.approx(1 / (1 + p.stiffening * 0.904 ** 2), rel=1e-12)


def test_opposing_channels_only_elongate(module):
    r = module.raw([7e3, 0, 7e3, 0])
    assert np.all(r["bend"] == 0.0)
    assert r["length"][0] > 0.150


# --- inverse (eqs. 8/11/13 corrected) -------------------------------------------------------------

def test_cc_inverse_round_trip():
    rng = np.random.default_rng(RNG_SEED + 5)
    n = 500
    length = 0.05 + 0.2 * rng.random(n)
    theta = np.concatenate([[1e-9, 1e-6], 1.9 * np.pi * rng.random(n - 2)])
    phi = 2 * np.pi * rng.random(n)
    tip = np.stack(kin.cc_tip(NUMPY, length, theta * np.cos(phi), theta * np.sin(phi)), axis=1)
    inv = md.cc_inverse(tip)
    assert np.allclose(inv.theta, theta, rtol=1e-9, atol=1e-12)
    assert np.allclose(inv.kappa, theta / length, rtol=1e-9, atol=1e-12)
    assert np.allclose(inv.length, length, rtol=1e-9)
    d = np.mod(inv.phi - phi, 2 * np.pi)
    assert np.allclose(np.minimum(d, 2 * np.pi - d), 0, atol=1e-9)
    # the corrected eq. 13 literally, where it applies (theta < pi, away from zero)
    rho = np.hypot(tip[:, 0], tip[:, 1])
    ok = (theta < np.pi) & (theta > 1e-3)
    assert np.allclose(np.arccos(1 - inv.kappa * rho)[ok], theta[ok], rtol=1e-8)
    straight = md.cc_inverse([0.0, 0.0, 0.2])
    assert float(straight.theta) == 0.0 and float(straight.length) == 0.2
    assert float(straight.phi) == 0.0


def test_cc_inverse_of_module_tip(module):
    r = module.raw([6e3, 2e3, 0.0, 1e3])
    inv = md.cc_inverse(r["tip"][0])
    assert float(inv.kappa) == pytest.approx(r["kappa"][0], rel=1e-10)
    assert float(inv.phi) == pytest.approx(r["phi"][0], abs=1e-10)
    with pytest.raises(InputError):
        md.cc_inverse([0.0, 0.0])


# --- results, limits, errors --------------------------------------------------------------------

def test_pose_records_format(manip):
    P = np.zeros((2, 8))
    P[1, [3, 4]] = 8e3
    P[1, 7] = 9e3
    recs = manip.pose_records(P)
    assert len(recs) == 2
    json.dumps(recs)
    for rec in recs:
        assert len(rec["tip"]) == 3 and len(rec["segments"]) == 2
        for seg in rec["segments"]:
            assert {"length", "kappa", "phi"} <= set(seg)
            assert 0 <= seg["phi"] < 2 * math.pi
        assert [len(s["channel_lengths"]) for s in rec["segments"]] == [4, 3]
    assert recs[0]["gripper_closed"] is False and recs[1]["gripper_closed"] is True
    assert recs[1]["gripper_closure"] == pytest.approx(9e3 / 8e3)
    seg = recs[1]["segments"][0]
    assert seg["kappa"] == pytest.approx(seg["theta"] / seg["length"])
    pose = manip.evaluate(P)
    assert pose.tip.shape == (2, 3) and pose.bend.shape == (2, 2, 2) and pose.joints.shape == (2, 4, 3)


def test_limits_and_bad_input(manip):
    P = np.zeros(8)
    P[5] = 10.5e3
    with pytest.raises(LimitError, match="m2.ch2"):
        manip.evaluate(P)
    P[5] = -1.0
    with pytest.raises(LimitError, match="m2.ch2"):
        manip.evaluate(P)
    with pytest.raises(ShapeError):
        manip.evaluate(np.zeros(7))
    with pytest.raises(InputError):
        manip.evaluate([np.nan] * 8)
    assert manip.evaluate(P, check_pressures=False).tip.shape == (1, 3)
    with pytest.raises(GeometryError, match="channels_2"):
        md.ManipulatorParams(channels_2=2)
    with pytest.raises(GeometryError, match="p_min"):
        md.ManipulatorParams(p_min=-1e3)
    with pytest.raises(GeometryError):
        md.ModuleParams(offset=0.0)
    lo, hi = manip.pressure_limits()
    assert np.all(lo == 0) and np.all(hi == 10.19e3)


def test_plot_shows_backbones_and_joints(manip, tmp_path):
    P = np.array([np.zeros(8), [0, 0, 0, 8e3, 8e3, 0, 0, 9e3]])
    pose = manip.evaluate(P)
    out = tmp_path / "b.png"
    fig = pose.plot(out, labels=["rest", "bent"])
    assert out.read_bytes()[:4] == b"\x89PNG"
    _, xz, yz = fig.axes
    for axis, (i, j) in ((xz, (0, 2)), (yz, (1, 2))):
        by_label = {ln.get_label(): ln for ln in axis.get_lines() if not ln.get_label().startswith("_")}
        assert set(by_label) == {"rest", "bent"}
        for b, lab in enumerate(("rest", "bent")):
            xy = by_label[lab].get_xydata()
            np.testing.assert_allclose(xy, pose.backbone[b][:, [i, j]] * 1e3, rtol=1e-12)
            # the backbone ends at the tip of eq. 17 and starts at the base
            np.testing.assert_allclose(xy[-1], manip.tip(P[b])[[i, j]] * 1e3, rtol=1e-12)
            np.testing.assert_allclose(xy[0], [0, 0], atol=1e-12)
    assert [t.get_text() for t in xz.get_legend().get_texts()] == ["rest", "bent"]


def test_cli_pose_and_workspace(tmp_path, capsys):
    from softctl.cli.main import main

    with pytest.raises(SystemExit) as e:
        main(["pose", "manipulator", "--pressures", "0,0,0,8,8,0,0,9", "--unit", "kPa", "--json"])
    assert e.value.code == 0
    rec = json.loads(capsys.readouterr().out.strip())
    expect = md.Manipulator().pose_records(np.array([0, 0, 0, 8e3, 8e3, 0, 0, 9e3]))[0]
    assert rec["tip"] == pytest.approx(expect["tip"], abs=1e-15)
    assert rec["tip"][1] > 0.05          # away from m1.ch4 (-y)
    with pytest.raises(SystemExit) as e:
        main(["pose", "manipulator", "--pressures", "0,0,0,12,8,0,0,9", "--unit", "kPa"])
    assert e.value.code == 2
    assert "m1.ch4" in capsys.readouterr().err
    png = tmp_path / "w.png"
    with pytest.raises(SystemExit) as e:
        main(["workspace", "manipulator", "--samples", "556", "--plot", str(png), "--json"])
    assert e.value.code == 0
    s = json.loads(capsys.readouterr().out.strip())
    assert s["bbox"]["max"][2] == pytest.approx(md.Manipulator().tip(np.full(8, 10.19e3))[2])
    # --samples N gives N samples: the 2^8 box corners and 300 seeded random ones
    tips = md.Manipulator().sample_workspace(300, seed=0).tips
    assert s["samples"] == s["requested"] == 556 == 300 + 2 ** 8 and s["corner_samples"] == 2 ** 8
    np.testing.assert_allclose(s["bbox"]["min"], tips.min(axis=0), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(s["bbox"]["max"], tips.max(axis=0), rtol=1e-12, atol=1e-15)
    assert png.read_bytes()[:4] == b"\x89PNG"
