"""MPC: discretisation, prediction, RTI vs IPOPT, hard bounds, in-place QP updates, fallback,
offset-free correction, payload from the estimate, all three models."""
import math

import numpy as np
import pytest

from softctl.control.mpc import IpoptController, MPCSettings, RTIController, make_controller
from softctl.control.prediction import (PredictionModel, default_knots, discretise_lag,
                                        knot_matrix)
from softctl.control.trajectory import builtin
from softctl.errors import InputError, ParameterError, UnknownNameError
from softctl.interfaces import Estimate
from softctl.models import get_model
from softctl.models.extensa import bellows_angles

FAST = dict(compile=False)
OSQP = dict(compile=False, qp_solver="osqp")


@pytest.fixture(scope="module")
def arm():
    return get_model("extensa")


def start_pressures(arm, traj):
    """Pressures of the first reference pose (eq. 18 by hand, pseudo-inverse)."""
    p = arm.params
    bx, by, length = traj.pose[0]
    c1 = 6 * p.stiffness * p.radius / (2 * p.area)
    phi = np.array([-c1 * bx, -c1 * by, (length - p.rest_length) * 6 * p.stiffness / p.area])
    th = bellows_angles(6)
    return np.linalg.pinv(np.stack([np.cos(th), np.sin(th), np.ones(6)])) @ phi


class NominalPlant:
    """Model + exact ZOH first-order lag (closed form, not python-control), optional delay."""

    def __init__(self, model, dt, tau, x0, payload=0.0, delay_steps=0, params=None):
        self.model = model if params is None else type(model)(params)
        self.a = math.exp(-dt / tau)
        self.x = np.array(x0, float)
        self.payload = payload
        self.queue = [self.x.copy()] * delay_steps

    def step(self, u):
        self.queue.append(np.asarray(u, float))
        v = self.queue.pop(0)
        self.x = self.a * self.x + (1 - self.a) * v
        return self.x

    def tip(self):
        kw = {"payload": self.payload} if self.model.supports_payload else {}
        return self.model.raw(self.x, **kw)["tip"][0]

    def pose(self):
        r = self.model.raw(self.x, payload=self.payload)
        return {"length": float(r["length"][0]), "alpha": float(r["alpha"][0]),
                "beta": float(r["beta"][0])}


def closed_loop(ctl, plant, traj, steps, dt, sensors=False, payload_est=0.0, check=None):
    errs, us = [], []
    for k in range(steps):
        est = Estimate(t=k * dt, pressures=plant.x.copy(), payload=payload_est,
                       sensors=plant.pose() if sensors else {})
        u = ctl.make_step(est)
        if check:
            check(ctl, u)
        us.append(u)
        plant.step(u)
        errs.append(np.linalg.norm(plant.tip() - traj.at((k + 1) * dt)[0]))
    return np.array(errs), np.array(us)


# -- discretisation ----------------------------------------------------------------------

def test_c2d_matches_closed_form():
    d = discretise_lag(0.1, 0.02, 0.0, n=3)
    assert np.allclose(d.a, math.exp(-0.2), rtol=1e-12)
    assert np.allclose(d.b_late, 1 - math.exp(-0.2), rtol=1e-12)
    assert np.allclose(d.b_early, 0.0) and d.delay_steps == 0


def test_c2d_fractional_dead_time_closed_form():
    tau = np.array([0.05, 0.1, 0.2])
    dt, dead = 0.02, 0.03             # one whole step and half a step
    d = discretise_lag(tau, dt, dead, n=3)
    delta = dead - dt
    assert d.delay_steps == 1
    assert np.allclose(d.a, np.exp(-dt / tau), rtol=1e-12)
    assert np.allclose(d.b_late, 1 - np.exp(-(dt - delta) / tau), rtol=1e-12)
    assert np.allclose(d.b_early, np.exp(-(dt - delta) / tau) * (1 - np.exp(-delta / tau)), rtol=1e-12)
    # unit DC gain
    assert np.allclose(d.a + d.b_late + d.b_early, 1.0)


@pytest.mark.parametrize("tau,dt,dead", [(0.1, 0.02, 0.0), (np.array([0.05, 0.1, 0.2]), 0.02, 0.03),
                                         (np.array([1e-3, 0.5, 20.0]), 0.001, 0.0105)])
def test_closed_form_zoh_matches_python_control(tau, dt, dead):
    # the prediction model discretises without python-control; control.c2d is the reference
    import control

    n = np.size(tau)
    tv = np.broadcast_to(np.asarray(tau, float), (n,))
    d = discretise_lag(tau, dt, dead, n=n)
    delta = dead - d.delay_steps * dt

    def c2d(h):
        sys = control.ss(np.diag(-1.0 / tv), np.diag(1.0 / tv), np.eye(n), np.zeros((n, n)))
        r = control.c2d(sys, h, method="zoh")
        return np.diag(np.asarray(r.A)), np.diag(np.asarray(r.B))

    a, _ = c2d(dt)
    a_late, b_late = c2d(dt - delta)
    b_early = a_late * c2d(delta)[1] if delta > 0 else np.zeros(n)
    assert np.allclose(d.a, a, rtol=1e-12, atol=0)
    assert np.allclose(d.b_late, b_late, rtol=1e-10, atol=0)
    assert np.allclose(d.b_early, b_early, rtol=1e-10, atol=1e-300)


def test_mpc_does_not_import_python_control():
    import subprocess
    import sys

    code = ("import sys; from softctl.control.mpc import RTIController, MPCSettings; "
            "from softctl.models import get_model; "
            "RTIController(get_model('extensa'), MPCSettings(horizon=4, compile=False)); "
            "print('control' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_c2d_rejects_bad_values():
    with pytest.raises(InputError, match="tau"):
        discretise_lag(-0.1, 0.02)
    with pytest.raises(InputError, match="dead_time"):
        discretise_lag(0.1, 0.02, -1.0)


def test_response_matrices_reproduce_the_recursion(arm, rng):
    pm = PredictionModel(arm, 0.02, 8, tau=0.07, dead_time=0.03, **FAST)
    apow, G = pm.response_matrices()
    d = pm.disc
    hist = rng.uniform(-5e4, 5e4, (d.delay_steps + 1, 6))
    U = rng.uniform(-5e4, 5e4, (8, 6))
    x0 = rng.uniform(-5e4, 5e4, 6)
    w = np.vstack([hist, U])
    x, xs = x0.copy(), []
    for k in range(8):          # x_{k+1} = a x_k + b_early u_{k-d-1} + b_late u_{k-d}
        x = d.a * x + d.b_early * w[k] + d.b_late * w[k + 1]
        xs.append(x)
    pred = apow * x0 + np.einsum("ckm,mc->kc", G, w)
    assert np.allclose(pred, np.array(xs), rtol=1e-12, atol=1e-6)


def test_knot_matrix_interpolates():
    B, k = knot_matrix(20, default_knots(20))
    assert k[0] == 0 and k[-1] == 19
    assert np.allclose(B.sum(axis=1), 1.0) and np.all(B >= 0)
    assert np.allclose(B[k], np.eye(k.size))
    with pytest.raises(InputError):
        knot_matrix(20, [1, 19])


def test_stage_jacobians_match_finite_differences(arm, rng):
    pm = PredictionModel(arm, 0.02, 4, **FAST)
    X = rng.uniform(-5e4, 1.5e5, (4, 6))
    for payload in (0.0, 0.7):
        tip, jt, cons, jct = (a.copy() for a in pm.evaluate_stages(X, payload))
        h = 1.0
        for c in range(6):
            Xp, Xm = X.copy(), X.copy()
            Xp[:, c] += h
            Xm[:, c] -= h
            tp = arm.raw(Xp, payload=payload)["tip"]
            tm = arm.raw(Xm, payload=payload)["tip"]
            assert np.allclose(jt[:, c, :], (tp - tm) / (2 * h), rtol=1e-5, atol=1e-13)
        assert np.allclose(tip, arm.raw(X, payload=payload)["tip"], atol=1e-14)
        assert np.allclose(cons[:, 0], arm.raw(X, payload=payload)["length"], atol=1e-14)


def test_compiled_stage_agrees_with_sx(arm, rng):
    from softctl._codegen import find_compiler

    if find_compiler() is None:
        pytest.skip("no C compiler")
    a = PredictionModel(arm, 0.02, 3, compile="auto")
    b = PredictionModel(arm, 0.02, 3, **FAST)
    assert a.compiled and not b.compiled
    X = rng.uniform(-5e4, 1.5e5, (3, 6))
    for payload in (0.0, 0.5):
        ra = [v.copy() for v in a.evaluate_stages(X, payload)]
        rb = [v.copy() for v in b.evaluate_stages(X, payload)]
        for u, v in zip(ra, rb):
            assert np.allclose(u, v, rtol=1e-12, atol=1e-15)


# -- closed loop: RTI vs IPOPT ---------------------------------------------------------------

def test_rti_rms_close_to_ipopt(arm):
    dt = 0.02
    traj = builtin("figure8", arm, duration=3.0, dt=dt, period=3.0)
    x0 = start_pressures(arm, traj)
    res = {}
    # same problem (every step free): one RTI iteration per step tracks like the converged NLP;
    # default knots (coarse later in the horizon) cost some accuracy on this fast figure
    for cls, knots in ((RTIController, None), (IpoptController, None), (RTIController, "default")):
        ctl = cls(arm, MPCSettings(horizon=10, knots=knots, **FAST), reference=traj, u_init=x0)
        plant = NominalPlant(arm, dt, 0.1, x0)
        e, _ = closed_loop(ctl, plant, traj, 60, dt)
        res[(cls.name, knots)] = math.sqrt(np.mean(e[10:] ** 2))
    ref = res[("ipopt", None)]
    assert ref < 2e-5                        # micrometres on the nominal plant
    assert res[("rti", None)] == pytest.approx(ref, rel=0.01)
    assert ref <= res[("rti", "default")] < 1.3 * ref


def _bounds_checker(lo, hi, rmax):
    state = {"prev": None}

    def check(ctl, u):
        assert np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9)
        if state["prev"] is not None:
            assert np.all(np.abs(u - state["prev"]) <= rmax + 1e-6)
        state["prev"] = u.copy()
        check.calls += 1
    check.calls = 0
    return check


@pytest.mark.parametrize("cls", [RTIController, IpoptController])
def test_hard_bounds_never_violated_on_random_closed_loop(arm, cls):
    rng = np.random.default_rng(7)
    dt, steps = 0.02, 40 if cls is RTIController else 12
    # random targets, some far outside the workspace, changing every few steps
    pts = rng.uniform([-0.4, -0.4, 0.0], [0.4, 0.4, 0.7], (steps // 4 + 2, 3))
    from softctl.control.trajectory import Trajectory

    traj = Trajectory(np.arange(pts.shape[0]) * 4 * dt, pts)
    s = MPCSettings(horizon=8, rate_max=15e3, **FAST)
    ctl = cls(arm, s, reference=traj)
    lo, hi = arm.pressure_limits()
    plant = NominalPlant(arm, dt, 0.1, np.zeros(6))
    noise = rng.normal(0, 2e3, (steps, 6))
    check = _bounds_checker(lo, hi, s.rate_max)
    for k in range(steps):
        u = ctl.make_step(Estimate(t=k * dt, pressures=np.clip(plant.x + noise[k], lo, hi)))
        check(ctl, u)
        plant.step(u)
    assert check.calls == steps


# -- the QP is updated in place ------------------------------------------------------------

def test_qp_updated_in_place_with_fixed_pattern(arm, monkeypatch):
    dt = 0.02
    traj = builtin("figure8", arm, duration=2.0, dt=dt)
    ctl = RTIController(arm, MPCSettings(horizon=10, **OSQP), reference=traj)
    ctl.qp_free.fast = False            # through the public OSQP API, to watch the updates
    qp = ctl.qp
    P0 = ctl.qp._derivative_cache["P"].copy()
    A0 = ctl.qp._derivative_cache["A"].copy()
    calls = []
    real = qp.update

    def spy(**kw):
        calls.append({k: np.array(v, copy=True) for k, v in kw.items()})
        return real(**kw)

    monkeypatch.setattr(qp, "update", spy)
    monkeypatch.setattr(qp, "setup", lambda *a, **k: pytest.fail("QP set up again"))
    plant = NominalPlant(arm, dt, 0.1, np.zeros(6))
    pxs = []
    for k in range(5):
        plant.step(ctl.make_step(Estimate(t=k * dt, pressures=plant.x)))
        pxs.append(calls[-1]["Px"])
    assert ctl.qp is qp and len(calls) == 5
    for c in calls:
        assert "Px_idx" not in c and "Ax_idx" not in c
        assert c["Px"].shape == (P0.nnz,)
    # the Hessian values change from step to step (linearisation), the pattern does not
    assert not np.allclose(pxs[0], pxs[-1])
    P1 = ctl.qp._derivative_cache["P"]
    assert np.array_equal(P1.indices, P0.indices) and np.array_equal(P1.indptr, P0.indptr)
    A1 = ctl.qp._derivative_cache["A"]
    assert np.array_equal(A1.indices, A0.indices) and np.array_equal(A1.indptr, A0.indptr)
    # P is the dense upper triangle of the knot Hessian (no slacks in the limit-free QP)
    r, _ = np.triu_indices(ctl.K * 6)
    assert P0.nnz == r.size


# -- fallback ---------------------------------------------------------------------------------

def test_fast_osqp_path_gives_the_same_commands(arm):
    dt = 0.02
    traj = builtin("figure8", arm, duration=2.0, dt=dt)
    us = []
    for fast in (True, False):
        ctl = RTIController(arm, MPCSettings(horizon=10, **OSQP), reference=traj)
        assert ctl.qp_free.fast            # osqp 1.x: the solver object is used directly
        ctl.qp_free.fast = fast
        plant = NominalPlant(arm, dt, 0.1, np.zeros(6))
        us.append(closed_loop(ctl, plant, traj, 20, dt)[1])
    assert np.allclose(us[0], us[1], rtol=0, atol=1e-6)


def test_fallback_sends_previous_plan_and_flags_it(arm, monkeypatch):
    dt = 0.02
    traj = builtin("figure8", arm, duration=2.0, dt=dt)
    x0 = start_pressures(arm, traj)
    ctl = RTIController(arm, MPCSettings(horizon=10, **FAST), reference=traj, u_init=x0)
    plant = NominalPlant(arm, dt, 0.1, x0)
    for k in range(5):
        plant.step(ctl.make_step(Estimate(t=k * dt, pressures=plant.x)))
    assert not ctl.info["fallback"]
    plan = ctl.plan.copy()

    def fail(*a, **k):
        return False, np.full(ctl.qp_free.nz, np.nan), "forced failure", 0

    monkeypatch.setattr(ctl.qp_free, "solve", fail)
    u1 = ctl.make_step(Estimate(t=5 * dt, pressures=plant.x))
    assert ctl.info["fallback"] and ctl.info["status"] == "forced failure"
    assert np.allclose(u1, plan[1])
    u2 = ctl.make_step(Estimate(t=6 * dt, pressures=plant.x))
    assert ctl.info["fallback"] and np.allclose(u2, plan[2])
    monkeypatch.undo()
    ctl.make_step(Estimate(t=7 * dt, pressures=plant.x))
    assert not ctl.info["fallback"]


def test_late_solve_falls_back(arm):
    traj = builtin("figure8", arm, duration=1.0, dt=0.02)
    ctl = RTIController(arm, MPCSettings(horizon=6, deadline_s=1e-9, **FAST), reference=traj)
    u = ctl.make_step(Estimate(t=0.0, pressures=np.zeros(6)))
    assert ctl.info["fallback"]
    assert "late" in ctl.info["status"] or "time limit" in ctl.info["status"]
    assert np.allclose(u, 0.0)          # no plan yet: hold the last command


def test_ipopt_fallback_on_failure(arm, monkeypatch):
    traj = builtin("figure8", arm, duration=1.0, dt=0.02)
    x0 = start_pressures(arm, traj)
    ctl = IpoptController(arm, MPCSettings(horizon=6, **FAST), reference=traj, u_init=x0)
    ctl.make_step(Estimate(t=0.0, pressures=x0))
    plan = ctl.plan.copy()
    monkeypatch.setattr(ctl, "_solve", lambda F, ref, payload: (False, np.zeros(36), "Infeasible", 3))
    u = ctl.make_step(Estimate(t=0.02, pressures=x0))
    assert ctl.info["fallback"] and np.allclose(u, plan[1])


# -- offset-free correction and payload --------------------------------------------------------

def test_pose_sensors_remove_steady_offset(arm):
    dt = 0.02
    target_p = np.array([60e3, 20e3, 0, 0, 0, 40e3])
    target = arm.raw(target_p)["tip"][0]
    wrong = arm.params.replace(rest_length=0.26, stiffness=1800.0)     # plant differs from model
    out = {}
    for sensors in (False, True):
        ctl = RTIController(arm, MPCSettings(horizon=10, **FAST))
        ctl.set_target(target)
        plant = NominalPlant(arm, dt, 0.1, np.zeros(6), params=wrong)
        from softctl.control.trajectory import Trajectory

        traj = Trajectory(np.array([0.0]), target[None, :])
        e, _ = closed_loop(ctl, plant, traj, 150, dt, sensors=sensors)
        out[sensors] = e[-1]
    assert out[False] > 5e-3                  # model mismatch: millimetres of offset
    assert out[True] < 0.02 * out[False]      # offset-free with length + IMU


@pytest.mark.parametrize("name", ["extensa", "foldable"])
def test_tip_tracker_removes_steady_offset_for_any_model(name):
    """A tip tracker (x, y, z) feeds the offset-free correction of every model, also one whose
    tip is not the CC tip of a measured pose (the foldable: no pose sensors)."""
    from softctl.control.trajectory import Trajectory

    m = get_model(name)
    dt = 0.02
    lo, hi = (np.asarray(v, float) for v in m.pressure_limits())
    target = m.raw(lo + np.array([0.3, 0.1, 0.5, 0.2, 0.1, 0.4])[: m.n_inputs] * (hi - lo))["tip"][0]
    wrong = (m.params.replace(rest_length=0.26, stiffness=1800.0) if name == "extensa"
             else m.params.replace(stiffness=21000.0, arm_length=0.43))
    out = {}
    for tracker in (False, True):
        ctl = RTIController(m, MPCSettings(horizon=10, rate_max=0.1 * float(np.max(hi - lo)), **FAST))
        assert ctl.measurement_keys[:3] == ("x", "y", "z")
        ctl.set_target(target)
        plant = NominalPlant(m, dt, 0.1, lo.copy(), params=wrong)
        for k in range(150):
            tip = plant.tip()
            sens = {"x": tip[0], "y": tip[1], "z": tip[2]} if tracker else {}
            plant.step(ctl.make_step(Estimate(t=k * dt, pressures=plant.x.copy(), sensors=sens)))
        out[tracker] = np.linalg.norm(plant.tip() - target)
    assert out[False] > 2e-3                  # model mismatch: millimetres of offset
    assert out[True] < 0.02 * out[False]      # offset-free with the tip tracker


def test_payload_taken_from_the_estimate(arm):
    dt = 0.02
    target = arm.raw(np.array([80e3, 0, 0, 0, 0, 80e3]), payload=0.9)["tip"][0]
    from softctl.control.trajectory import Trajectory

    traj = Trajectory(np.array([0.0]), target[None, :])
    out = {}
    for m_est in (0.0, 0.9):
        ctl = RTIController(arm, MPCSettings(horizon=10, **FAST))
        ctl.set_target(target)
        plant = NominalPlant(arm, dt, 0.1, np.zeros(6), payload=0.9)
        e, _ = closed_loop(ctl, plant, traj, 80, dt, payload_est=m_est)
        out[m_est] = e[-1]
    assert out[0.9] < 1e-5 and out[0.0] > 1e-3


def test_dead_time_in_prediction_helps(arm):
    dt = 0.02
    traj = builtin("figure8", arm, duration=3.0, dt=dt, period=3.0)
    x0 = start_pressures(arm, traj)
    rms = {}
    for dead in (0.0, 0.04):
        ctl = RTIController(arm, MPCSettings(horizon=12, dead_time=dead, **FAST), reference=traj,
                            u_init=x0)
        plant = NominalPlant(arm, dt, 0.1, x0, delay_steps=2)
        e, _ = closed_loop(ctl, plant, traj, 80, dt)
        rms[dead] = math.sqrt(np.mean(e[20:] ** 2))
    assert rms[0.04] < 0.5 * rms[0.0]


@pytest.mark.parametrize("name", ["foldable", "manipulator"])
def test_other_models_track(name):
    m = get_model(name)
    dt = 0.02
    traj = builtin("figure8", m, duration=2.0, dt=dt, period=2.0)
    lo, hi = m.pressure_limits()
    rate = 0.1 * float(np.max(hi - lo))
    ctl = RTIController(m, MPCSettings(horizon=10, rate_max=rate, **FAST), reference=traj)
    plant = NominalPlant(m, dt, 0.1, np.clip(np.zeros(m.n_inputs), lo, hi))
    e, us = closed_loop(ctl, plant, traj, 100, dt, check=_bounds_checker(lo, hi, rate))
    assert math.sqrt(np.mean(e[50:] ** 2)) < 5e-4


def test_loop_style_reference_grid(arm):
    # the run loop calls set_reference(times, values) with t_k + dt * arange(H + 1)
    ctl = RTIController(arm, MPCSettings(horizon=5, **FAST))
    times = 0.3 + 0.02 * np.arange(6)
    vals = np.column_stack([times, 2 * times, 0.3 + 0 * times])
    ctl.set_reference(times, vals)
    assert np.allclose(ctl.reference.preview(0.3, 0.02, 5), vals[1:])
    # another grid: interpolated, held at the end
    assert np.allclose(ctl.reference.preview(0.31, 0.02, 5)[0], [0.33, 0.66, 0.3])
    assert np.allclose(ctl.reference.preview(0.31, 0.02, 5)[-1], vals[-1])


def test_settings_and_names_are_checked(arm):
    with pytest.raises(ParameterError, match="horizon"):
        MPCSettings(horizon=1)
    with pytest.raises(ParameterError, match="rate_max"):
        MPCSettings(rate_max=-1)
    with pytest.raises(UnknownNameError, match="rti"):
        make_controller(arm, "qpoases")
    ctl = RTIController(arm, MPCSettings(horizon=4, **FAST))
    with pytest.raises(InputError, match="reference"):
        ctl.make_step(Estimate(t=0.0, pressures=np.zeros(6)))
    ctl.set_target([0, 0, 0.3])
    with pytest.raises(InputError, match="shape"):
        ctl.make_step(Estimate(t=0.0, pressures=np.zeros(5)))
    with pytest.raises(InputError, match="NaN"):
        ctl.make_step(Estimate(t=0.0, pressures=np.full(6, np.nan)))
