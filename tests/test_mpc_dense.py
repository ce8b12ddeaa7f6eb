"""The dense QP path (DAQP) of the RTI controller against OSQP and against the QP's own
optimality conditions; the solver setting; the lifted NMPC with dead time."""
import math

import numpy as np
import pytest

from softctl.control.mpc import IpoptController, MPCSettings, RTIController, choose_qp_solver
from softctl.control.trajectory import Trajectory, builtin
from softctl.errors import ParameterError
from softctl.interfaces import Estimate
from softctl.models import get_model

DT = 0.02
FAST = dict(compile=False)


@pytest.fixture(scope="module")
def arm():
    return get_model("extensa")


def run(ctl, steps, x0=None, sensors=None, a=math.exp(-DT / 0.1), traj=None, payload=0.0, model=None):
    n = ctl.n
    x = np.zeros(n) if x0 is None else x0.copy()
    us, err = [], []
    for k in range(steps):
        u = ctl.make_step(Estimate(t=k * DT, pressures=x, payload=payload,
                                   sensors=sensors(x) if sensors else {}))
        us.append(u)
        x = a * x + (1 - a) * u
        if traj is not None:
            kw = {"payload": payload} if model.supports_payload else {}
            err.append(np.linalg.norm(model.raw(x, **kw)["tip"][0] - traj.at((k + 1) * DT)[0]))
    return np.array(us), np.array(err)


def test_auto_picks_the_dense_solver_for_these_sizes(arm, monkeypatch):
    assert RTIController(arm, MPCSettings(horizon=20, **FAST)).qp_solver == "daqp"
    assert choose_qp_solver("auto", 42) == "daqp"
    assert choose_qp_solver("auto", 10_000) == "osqp"
    assert choose_qp_solver("osqp", 42) == "osqp"
    import softctl.control.mpc.rti as rti

    monkeypatch.setattr(rti, "daqp_available", lambda: False)
    assert choose_qp_solver("auto", 42) == "osqp"
    with pytest.raises(ParameterError, match="daqp"):
        choose_qp_solver("daqp", 42)
    with pytest.raises(ParameterError, match="qp_solver"):
        MPCSettings(qp_solver="qpoases")


def test_dense_solution_satisfies_the_qp_optimality_conditions(arm):
    # a step whose QP has active rate bounds (the start from rest towards a far target)
    traj = Trajectory(np.array([0.0]), np.array([[0.12, -0.05, 0.42]]))
    ctl = RTIController(arm, MPCSettings(horizon=12, qp_solver="daqp", **FAST), reference=traj)
    q = ctl.qp_free
    seen = {}
    real = q.solve

    def spy(H, g, up, rate0, cs, soft=None):
        out = real(H, g, up, rate0, cs, soft)
        seen.update(H=H.copy(), g=g.copy(), bl=q.bl.copy(), bu=q.bu.copy(), A=q.A.copy(),
                    z=out[1].copy(), lam=q.lam.copy())
        return out

    q.solve = spy
    ctl.make_step(Estimate(t=0.0, pressures=np.zeros(6)))
    H, g, z, lam, A = seen["H"], seen["g"], seen["z"], seen["lam"], seen["A"]
    nz = z.size
    C = np.vstack([np.eye(nz), A])                 # the bounds, then the rate rows
    Cz = C @ z
    bl, bu = seen["bl"], seen["bu"]
    tol = 1e-6
    assert np.all(Cz >= bl - tol) and np.all(Cz <= bu + tol)            # feasible
    assert np.allclose(H @ z + g + C.T @ lam, 0.0, atol=1e-7)          # stationary
    active = np.abs(lam) > 1e-9
    assert active.sum() >= 6                                            # the test has teeth
    # DAQP's sign: positive multipliers on upper bounds, negative on lower ones
    assert np.all(np.abs(Cz[lam > 1e-9] - bu[lam > 1e-9]) < tol)
    assert np.all(np.abs(Cz[lam < -1e-9] - bl[lam < -1e-9]) < tol)


def test_dense_and_osqp_track_alike(arm):
    traj = builtin("figure8", arm, duration=4.0, dt=DT, period=4.0)
    res = {}
    for solver in ("daqp", "osqp"):
        ctl = RTIController(arm, MPCSettings(horizon=20, qp_solver=solver, **FAST), reference=traj)
        us, err = run(ctl, 200, traj=traj, model=arm)
        tips = arm.raw(np.array(us))["tip"]
        res[solver] = (tips, math.sqrt(np.mean(err ** 2)), math.sqrt(np.mean(err[50:] ** 2)))
    (td, rd, rd50), (to, ro, ro50) = res["daqp"], res["osqp"]
    assert rd == pytest.approx(ro, rel=0.01) and rd50 == pytest.approx(ro50, rel=0.01)
    # the tip depends on three combinations of the six pressures; along the other three
    # only the tiny rate and proximal terms decide, so the commands may drift apart
    # there, while the tips they give stay together
    # (during the start from rest the two differ more: OSQP's adaptive proximal weight
    # starts higher than the dense path's)
    assert np.max(np.linalg.norm(td[50:] - to[50:], axis=1)) < 2e-4


@pytest.mark.parametrize("w_slack,w_l1,held,agree", [(1e3, 1e2, 0.5295, 1e-3), (0.0, 1e3, 0.522, 3e-3)])
def test_dense_soft_limits_as_osqp(arm, w_slack, w_l1, held, agree):
    # a reachable target (0.53 m) beyond the 0.5 m length limit: the soft-limit QP holds
    # the arm short of it, alike for both solvers (to OSQP's accuracy); w_slack = 0 is the
    # L1-only penalty (the dense path floors the slack curvature: DenseQP.SLACK_FLOOR)
    target = np.array([0.0, 0.0, 0.53])
    out = {}
    for solver in ("daqp", "osqp"):
        ctl = RTIController(arm, MPCSettings(horizon=10, w_slack=w_slack, w_slack_l1=w_l1, qp_solver=solver,
                                             **FAST))
        ctl.set_target(target)
        us, _ = run(ctl, 80)
        assert ctl.info["soft_qp"] and not ctl.info["fallback"]
        out[solver] = float(arm.raw(us[-1])["length"][0])
    assert out["daqp"] == pytest.approx(out["osqp"], abs=agree)
    assert max(out.values()) < held


def test_previous_active_set_warm_start_saves_iterations(arm):
    # hold a saturated command (rate and pressure bounds active): warm solves need fewer
    # active-set iterations than the same QPs solved cold
    target = np.array([0.2, 0.0, 0.3])
    iters = {}
    for warm in (True, False):
        ctl = RTIController(arm, MPCSettings(horizon=12, qp_solver="daqp", **FAST))
        ctl.set_target(target)
        if not warm:
            ctl.qp_free.accept = lambda: None          # never keep an active set
        its = []
        x = np.zeros(6)
        a = math.exp(-DT / 0.1)
        for k in range(30):
            u = ctl.make_step(Estimate(t=k * DT, pressures=x))
            its.append(ctl.info["qp_iterations"])
            x = a * x + (1 - a) * u
        iters[warm] = sum(its)
    assert iters[True] < iters[False]


def test_lifted_nmpc_with_dead_time_tracks_like_rti(arm):
    # the shape from t = 0 (no approach from rest): the first 20 steps, left out of the error, take
    # up the start; the error after them is what a dead time modelled right or wrong costs
    traj = builtin("figure8", arm, duration=2.0, dt=DT, period=2.0, approach=0.0)
    out = {}
    for cls in (IpoptController, RTIController):
        s = MPCSettings(horizon=10, dead_time=0.03, knots=None, qp_solver="daqp", **FAST)
        ctl = cls(arm, s, reference=traj)
        # the plant has the same lag and 1.5 steps of dead time as the prediction model: both
    # controllers track it to micrometres (a dead time modelled wrong costs millimetres)
        d = ctl.pred.disc
        x = np.zeros(6)
        hist = [np.zeros(6)] * (d.delay_steps + 1)
        err = []
        for k in range(60):
            u = ctl.make_step(Estimate(t=k * DT, pressures=x))
            hist.append(u)
            x = d.a * x + d.b_early * hist[-d.delay_steps - 2] + d.b_late * hist[-d.delay_steps - 1]
            err.append(np.linalg.norm(arm.raw(x)["tip"][0] - traj.at((k + 1) * DT)[0]))
        out[cls.name] = math.sqrt(np.mean(np.square(err[20:])))
    assert out["ipopt"] < 3e-5 and out["rti"] < 3e-5


@pytest.mark.parametrize("dead_time", [0.0, 0.04])
def test_fused_prediction_is_free_response_plus_knot_response(arm, dead_time):
    # the step predicts the pressures with one matmul over [x0, sent commands, knots]; it
    # must equal the free response of MPCBase (apow, Gh) plus the knots' response T
    rng = np.random.default_rng(3)
    ctl = RTIController(arm, MPCSettings(horizon=12, dead_time=dead_time, qp_solver="daqp", **FAST))
    assert ctl.n_hist == 1 + round(dead_time / DT)
    lo, hi = ctl.lo, ctl.hi
    ctl.hist[...] = lo + (hi - lo) * rng.random(ctl.hist.shape)
    ctl.Ubar[...] = (lo + (hi - lo) * rng.random((ctl.K, ctl.n))) / ctl.pscale
    x0 = lo + (hi - lo) * rng.random(ctl.n)
    ctl.condense(x0, np.zeros((ctl.N, 3)), 0.0)
    U = ctl.Ubar * ctl.pscale
    want = ctl.free_response(x0) + np.einsum("kjc,jc->kc", ctl.T, U)
    assert np.allclose(ctl.pred.stage_input(0.0), want, rtol=1e-12, atol=1e-6)


def test_soft_limit_check_matches_the_linearised_limits_stage_by_stage(arm):
    # _soft_violated against the linearised soft outputs written out per soft stage and side
    rng = np.random.default_rng(5)
    ctl = RTIController(arm, MPCSettings(horizon=12, qp_solver="daqp", **FAST))
    lims = ctl.pred.soft_limits
    x0 = ctl.lo + (ctl.hi - ctl.lo) * rng.random(ctl.n)
    _, _, _, (cons, jct) = ctl.condense(x0, np.zeros((ctl.N, 3)), 0.0)
    ub = ctl.Ubar.reshape(-1).copy()
    outcomes = set()
    for scale in (1e-4, 0.3, 1.0, 3.0):
        for _ in range(20):
            z = ub + scale * rng.standard_normal(ub.size)
            dX = np.einsum("kjc,jc->kc", ctl.T * ctl.pscale, (z - ub).reshape(ctl.K, ctl.n))
            bad = False
            for k in ctl.soft_stages:
                for j, lim in enumerate(lims):
                    g = cons[k, j] + jct[k, :, j] @ dX[k]
                    bad |= bool(g < lim.lo - 1e-12 or g > lim.hi + 1e-12)
            assert ctl._soft_violated(z, ub, cons, jct) == bad
            outcomes.add(bad)
    assert outcomes == {False, True}          # both answers were exercised
