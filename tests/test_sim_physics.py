"""The simulated rig's fast ExtenSA physics (one compiled Newton solve per step) against the
batched numpy solve, an independent per-bellows force balance and the closed form."""
import math

import numpy as np
import pytest

from softctl.hardware import sim
from softctl.hardware.sim import SimRig, _ExtensaPhysics
from softctl.models import get_model
from softctl.models.extensa import BellowsArmParams, equilibrium

P0 = BellowsArmParams()


def offsets(seed, n=6, s=0.05, sl=0.01):
    rng = np.random.default_rng(seed)
    z = lambda: np.clip(rng.standard_normal(n), -3, 3)   # noqa: E731
    return P0.area * (1 + s * z()), P0.stiffness * (1 + s * z()), P0.rest_length * (1 + sl * z())


def force_balance(P, payload, A, k, l0, st):
    """Residual of eqs. 1-2 with the hanging payload, per bellows, written out here (N, N m)."""
    n = P.size
    th = 2 * np.pi * np.arange(1, n + 1) / n
    l, (bx, by) = st["length"], st["bend"]
    li = l - P0.radius * (bx * np.cos(th) + by * np.sin(th))
    F = P * A - k * (li - l0)
    a = math.hypot(bx, by)
    mg = payload * P0.gravity
    lever = mg * l * (1 - math.cos(a)) / a ** 2 if a > 1e-8 else mg * l * 0.5
    return np.array([F.sum() + mg * math.cos(a),
                     (F * P0.radius * np.cos(th)).sum() + lever * bx,
                     (F * P0.radius * np.sin(th)).sum() + lever * by])


def same(st, ref, i=None, atol=1e-12):
    pick = (lambda v: v[i]) if i is not None else (lambda v: v)
    for key in ("length", "alpha", "bend", "tip"):
        np.testing.assert_allclose(st[key], pick(ref[key]), rtol=0, atol=atol, err_msg=key)
    if st["alpha"] > 1e-9:                     # beta is undefined at a straight arm
        d = abs((st["beta"] - pick(ref["beta"]) + math.pi) % (2 * math.pi) - math.pi)
        assert d < 1e-9


@pytest.mark.parametrize("compile", ["auto", False])
@pytest.mark.parametrize("payload", [0.0, 0.5, 5.0, 20.0])
def test_fast_physics_matches_the_numpy_solve(compile, payload):
    rng = np.random.default_rng([11, int(payload * 10)])
    A, k, l0 = offsets(int(payload * 10) + 1)
    ph = _ExtensaPhysics(P0, A, k, l0, compile=compile)
    P = rng.uniform(P0.p_min, P0.p_max, (60, 6))
    ref = equilibrium(P0, P, payload, area=A, stiffness=k, rest_length=l0)
    for i in range(P.shape[0]):
        st = ph.state(P[i], payload)
        same(st, ref, i)
        # the force balance itself, written out independently of both solvers
        assert np.max(np.abs(force_balance(P[i], payload, A, k, l0, st))) < 1e-8
    assert ph.fallbacks == 0


def test_fast_physics_matches_the_closed_form_without_offsets():
    """Uniform bellows: the closed form of the model (eq. 19 solved exactly) is the equilibrium."""
    arm = get_model("extensa")
    ph = _ExtensaPhysics(P0, np.full(6, P0.area), np.full(6, P0.stiffness), np.full(6, P0.rest_length))
    rng = np.random.default_rng(5)
    for payload in (0.3, 2.0, 10.0):
        P = rng.uniform(P0.p_min, P0.p_max, (20, 6))
        r = arm.raw(P, payload=payload, payload_model="exact")
        for i in range(P.shape[0]):
            st = ph.state(P[i], payload)
            np.testing.assert_allclose(st["tip"], r["tip"][i], rtol=0, atol=1e-10)
            np.testing.assert_allclose(st["length"], r["length"][i], rtol=0, atol=1e-10)


def test_far_apart_consecutive_states_and_payload_changes():
    """Every call solves from the unloaded start, so the previous call does not matter: jumps
    across the whole pressure box and payload changes give the numpy solve's pose each time."""
    A, k, l0 = offsets(3)
    ph = _ExtensaPhysics(P0, A, k, l0)
    corners = [np.full(6, P0.p_max), np.full(6, P0.p_min), np.array([2e5, 2e5, -1e5, -1e5, -1e5, 2e5]),
               np.zeros(6), np.array([2e5, -1e5, 2e5, -1e5, 2e5, -1e5])]
    for j, (P, m) in enumerate(zip(corners * 2, [0.0, 12.0, 0.5, 20.0, 3.0, 20.0, 0.0, 7.0, 15.0, 0.2])):
        same(ph.state(P, m), equilibrium(P0, P, m, area=A, stiffness=k, rest_length=l0))
    assert ph.fallbacks == 0


def test_non_convergence_falls_back_to_the_numpy_solve(monkeypatch):
    # 80 kg on a strongly bent arm: 8 unrolled Newton steps are not enough there, the numpy
    # solve (up to 50) converges
    ph = _ExtensaPhysics(P0, np.full(6, P0.area), np.full(6, P0.stiffness), np.full(6, P0.rest_length))
    P = np.array([2e5, 2e5, -1e5, -1e5, -1e5, 2e5])
    ref = equilibrium(P0, P, 80.0)
    assert ref["residual"] < 1e-9
    st = ph.state(P, 80.0)
    assert ph.fallbacks == 1
    same(st, ref)
    # any result the tolerance test refuses is replaced by the numpy solve's
    monkeypatch.setattr(_ExtensaPhysics, "TOL", 0.0)
    A, k, l0 = offsets(7)
    ph = _ExtensaPhysics(P0, A, k, l0)
    P = np.array([5e4, 1e5, -2e4, 0.0, 3e4, 1.5e5])
    same(ph.state(P, 0.5), equilibrium(P0, P, 0.5, area=A, stiffness=k, rest_length=l0), atol=0)
    assert ph.fallbacks == 1


def test_non_finite_result_falls_back(monkeypatch):
    A, k, l0 = offsets(9)
    ph = _ExtensaPhysics(P0, A, k, l0)
    real_call = ph.fun.__call__

    class Broken:
        inputs, outputs = ph.fun.inputs, ph.fun.outputs

        def __call__(self):
            out = real_call()
            out[0][0, 5] = np.nan           # a NaN in the tip
            return out

    ph.fun = Broken()
    P = np.full(6, 4e4)
    same(ph.state(P, 1.0), equilibrium(P0, P, 1.0, area=A, stiffness=k, rest_length=l0), atol=0)
    assert ph.fallbacks == 1


def test_rig_state_over_a_run_matches_the_numpy_solve():
    """The rig's state through valve dynamics, vents and a payload schedule (the truth the run
    loop logs) is the numpy solve's at the rig's true pressures, at every step."""
    rig = SimRig(payload=0.4, payload_steps="0.05:3.0,0.1:0.0", offset_seed=4)
    rig.open()
    rng = np.random.default_rng(2)
    for step in range(150):
        if step % 40 == 39:
            rig.vent()
        elif step % 10 == 0:
            rig.write(rng.uniform(-9e4, 1.9e5, 6))
        rig.advance(1e-3)
        st = rig.state()
        ref = equilibrium(P0, rig.true_pressures, rig.payload, area=rig.area, stiffness=rig.stiffness,
                          rest_length=rig.rest_length)
        same(st, ref)
        assert st["payload"] == rig.payload
    assert rig._physics.fallbacks == 0


def test_equilibrium_code_is_shared_between_rigs():
    sim._equilibrium_casadi.cache_clear()
    a, b = SimRig(offset_seed=1), SimRig(offset_seed=2)
    for r in (a, b):
        r.open()
        r.write(np.full(6, 5e4))
        r.advance(0.3)
    sa, sb = a.state(), b.state()
    assert sim._equilibrium_casadi.cache_info().misses == 1
    assert a._physics.fun.inputs[0] is not b._physics.fun.inputs[0]   # buffers are per rig
    for r, s in ((a, sa), (b, sb)):
        same(s, equilibrium(P0, r.true_pressures, 0.0, area=r.area, stiffness=r.stiffness,
                            rest_length=r.rest_length))


@pytest.mark.parametrize("params", [BellowsArmParams(n_bellows=3), BellowsArmParams(n_bellows=8),
                                    BellowsArmParams(n_bellows=6, angle_offset=0.4),
                                    BellowsArmParams(n_bellows=4, angles=(0.1, 0.1 + np.pi / 2, 0.1 + np.pi,
                                                                          0.1 + 1.5 * np.pi))])
def test_other_layouts_match_the_numpy_solve(params):
    n = params.n_bellows
    rng = np.random.default_rng(n)
    A = params.area * (1 + 0.05 * rng.standard_normal(n))
    k = params.stiffness * (1 + 0.05 * rng.standard_normal(n))
    l0 = params.rest_length * (1 + 0.01 * rng.standard_normal(n))
    ph = _ExtensaPhysics(params, A, k, l0)
    P = rng.uniform(params.p_min, params.p_max, (15, n))
    for m in (0.0, 2.0):
        ref = equilibrium(params, P, m, area=A, stiffness=k, rest_length=l0)
        for i in range(P.shape[0]):
            same(ph.state(P[i], m), ref, i)
    assert ph.fallbacks == 0
