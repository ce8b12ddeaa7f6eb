"""Chains under the static inverse, the RTI MPC (Python and generated C) and IPOPT.

Independent references: the chain's numpy equilibrium (Newton on dual numbers, a different
code path from the CasADi expression the controllers differentiate), the closed forms of the
single models' limit rows, and the simulated rig's hidden truth.
"""
import math

import numpy as np
import pytest

from softctl.control.inverse import StaticInverse
from softctl.control.mpc import IpoptController, MPCSettings, RTIController
from softctl.control.prediction import PredictionModel, soft_limits_of
from softctl.interfaces import Estimate
from softctl.models import get_model
from softctl.models.chain import Chain, ChainParams, Rigid, Segment
from softctl.models.extensa import BellowsArmParams

HORIZONTAL = "examples/chains/extensa_two_horizontal.toml"
DT = 0.02


@pytest.fixture(scope="module")
def three():
    """The issue's 18-pressure chain: three ExtenSA modules held out horizontally, 0.5 kg."""
    return Chain(ChainParams(segments=(Segment("extensa"),) * 3, orientation="horizontal", payload=0.5))


@pytest.fixture(scope="module")
def two():
    return Chain.from_file(HORIZONTAL)


# --- the model interface the controllers read ----------------------------------------------

def test_single_models_declare_their_limit_rows_and_outputs_match_them():
    arm = get_model("extensa")
    p = arm.params
    assert arm.limits() == [("length", p.length_min, p.length_max), ("bend_sq", -math.inf, p.alpha_max ** 2)]
    P = np.array([150e3, 0, 20e3, 0, 0, 40e3])
    r = arm.raw(P, payload=0.9)
    np.testing.assert_allclose(r["limits"][0], [r["length"][0], r["alpha"][0] ** 2], rtol=1e-12)
    fold = get_model("foldable")
    assert fold.limits() == [("margin", 0.0, math.inf)]
    rf = fold.raw(np.array([80e3, 0.0, 30e3]))
    assert rf["limits"][0, 0] == rf["margin"][0]
    assert get_model("manipulator").limits() == []
    # the scales the MPC uses: the span, the bound, the margin in the middle of the box
    sl = soft_limits_of(arm)
    assert [s.scale for s in sl] == pytest.approx([p.length_max - p.length_min, p.alpha_max ** 2])
    mid = fold.raw(np.full(3, 0.05e6))["margin"][0]
    assert soft_limits_of(fold)[0].scale == pytest.approx(abs(mid))


def test_prediction_soft_outputs_of_a_chain_are_its_numpy_limit_rows(three):
    pm = PredictionModel(three, DT, 4, compile=False)
    assert [s.name for s in pm.soft_limits] == [n for n, _, _ in three.limits()]
    rng = np.random.default_rng(3)
    lo, hi = three.pressure_limits()
    X = lo + (hi - lo) * rng.uniform(0.2, 0.8, (4, 18))
    tip, jt, cons, jct = pm.evaluate_stages(X, 0.5)
    ref = three.raw(X, payload=0.5)
    np.testing.assert_allclose(tip, ref["tip"], atol=1e-12)
    np.testing.assert_allclose(cons, ref["limits"], rtol=1e-10, atol=1e-12)
    # the tip Jacobian against central differences of the numpy equilibrium
    h = 5.0
    fd = np.stack([(three.raw(X[0] + h * e, payload=0.5)["tip"][0] - three.raw(X[0] - h * e, payload=0.5)["tip"][0])
                   / (2 * h) for e in np.eye(18)])
    np.testing.assert_allclose(jt[0], fd, atol=1e-10)


# --- static inverse ---------------------------------------------------------------------------

def test_inverse_of_the_18_pressure_chain_reaches_forward_tips(three):
    inv = StaticInverse(three)                     # payload: the chain's 0.5 kg
    assert inv.payload == 0.5 and not inv.has_pose and inv.lim_names[0] == "s1.length"
    lo, hi = three.pressure_limits()
    rng = np.random.default_rng(7)
    for _ in range(3):
        p = lo + (hi - lo) * rng.uniform(0.3, 0.7, 18)
        target = three.tip(p)
        r = inv.solve_tip(target)
        assert r.reachable, r.message
        assert np.all(r.pressures >= lo) and np.all(r.pressures <= hi)
        # what the pressures do, by the numpy equilibrium (not the CasADi expression the inverse used)
        pose = three.evaluate(r.pressures)
        assert np.linalg.norm(pose.tip - target) <= 1e-8
        assert pose.within_limits
        assert r.distance == pytest.approx(np.linalg.norm(pose.tip - target), abs=1e-12)


def test_inverse_names_the_segment_limit_that_stops_an_unreachable_chain(two):
    inv = StaticInverse(two, payload=0.5)
    hi = two.pressure_limits()[1]
    beyond = two.evaluate(hi, check_pressures=False)
    assert not beyond.within_limits                          # every bellows at p_max: too long
    r = inv.solve_tip(beyond.tip)
    assert not r.reachable and r.distance > 1e-3
    assert "segment" in r.message and "length" in r.message, r.message
    ok = two.evaluate(r.pressures, payload=0.5)
    assert ok.within_limits                                  # the nearest point keeps the limits
    assert np.linalg.norm(ok.tip - beyond.tip) == pytest.approx(r.distance, rel=1e-9)


# --- RTI and IPOPT on a chain -------------------------------------------------------------------

def _nominal_run(ctl, x0, steps, payload):
    """The controller on the nominal pressure lag; returns the final pressures and whether
    the soft-limit QP was needed at some step."""
    a = math.exp(-DT / 0.1)
    x = x0.copy()
    soft = False
    for k in range(steps):
        u = ctl.make_step(Estimate(t=k * DT, pressures=x, payload=payload))
        soft |= bool(ctl.info.get("soft_qp", False))
        x = a * x + (1 - a) * u
    return x, soft


def test_rti_and_ipopt_reach_a_tip_target_of_the_chain(two):
    """Without the tool (payload 0: the chain still carries its own 1.7 kg): RTI with DAQP and
    with OSQP, and IPOPT, reach the tip of known pressures, measured by the numpy equilibrium."""
    p_goal = np.full(12, 40e3)
    p_goal[[0, 7]] += 50e3
    target = two.tip(p_goal, payload=0.0)
    x0 = np.full(12, 30e3)
    s = MPCSettings(dt=DT, horizon=10, tau=0.1, rate_max=20e3, compile=False)
    short = MPCSettings(dt=DT, horizon=5, tau=0.1, rate_max=20e3, compile=False)    # IPOPT's build time
    for ctl, steps in ((RTIController(two, s, u_init=x0), 60), (RTIController(two, s, u_init=x0, qp_solver="osqp"), 60),
                       (IpoptController(two, short, u_init=x0), 25)):
        ctl.set_target(target)
        x, _ = _nominal_run(ctl, x0, steps, 0.0)
        err = np.linalg.norm(two.tip(x, payload=0.0) - target)
        assert err <= 2e-4, (ctl.name, getattr(ctl, "qp_solver", ""), err)
        assert not ctl.info["fallback"]


def test_rti_soft_limits_pull_every_segment_back_to_its_length_limit(two):
    """A tip target only reachable past the segments' length limits (every bellows at p_max:
    0.545 m each): the soft limits trade the tip error against the slack, so a heavier slack
    weight keeps the segments nearer their 0.5 m limit."""
    hi = two.pressure_limits()[1]
    target = two.evaluate(hi, payload=0.5, check_pressures=False).tip
    lmax = BellowsArmParams().length_max
    longest = {}
    for w in (1e3, 1e5):
        s = MPCSettings(dt=DT, horizon=10, tau=0.1, rate_max=30e3, compile=False, w_slack=w)
        ctl = RTIController(two, s)
        ctl.set_target(target)
        x, soft = _nominal_run(ctl, np.zeros(12), 80, 0.5)
        assert soft, "the soft-limit QP was never needed: the test lost its point"
        pose = two.evaluate(x, payload=0.5)
        longest[w] = max(float(pose.segment(i)["length"]) for i in range(2))
    assert longest[1e5] <= lmax + 0.02 < longest[1e3] <= 0.545, longest


def test_c_step_matches_python_on_a_chain_with_tip_tracker_and_soft_limits():
    from softctl._codegen import find_compiler

    if find_compiler() is None:
        pytest.skip("no C compiler: the C backend cannot be built")
    small = BellowsArmParams(n_bellows=3)
    chain = Chain(ChainParams(segments=(Segment("extensa", small, rigid=Rigid((0, 0, 0.02), mass=0.1)),
                                        Segment("extensa", small)), orientation="horizontal", payload=0.3))
    s = MPCSettings(dt=DT, horizon=8, tau=0.1, rate_max=30e3, compile=False, qp_solver="daqp")
    py = RTIController(chain, s)
    cc = RTIController(chain, s, backend="c")
    target = chain.evaluate(chain.pressure_limits()[1], check_pressures=False).tip     # past the limits
    for c in (py, cc):
        c.set_target(target)
    wrong = Chain(ChainParams(segments=chain.params.segments, orientation="horizontal", payload=0.45))

    def tracker(x, k):
        """A tip tracker on even steps, every segment's encoder and IMU on odd ones."""
        r = wrong.raw(x)
        if k % 2 == 0:
            return dict(zip("xyz", map(float, r["tip"][0])))
        out = {}
        for i in (1, 2):
            b = r[f"s{i}.bend"][0]
            out.update({f"s{i}.length": float(r[f"s{i}.length"][0]), f"s{i}.alpha": float(np.hypot(*b)),
                        f"s{i}.beta": float(np.arctan2(b[1], b[0]))})
        return out

    a = math.exp(-DT / 0.1)
    x = np.zeros(6)
    soft, diff = [], []
    for k in range(60):
        e = Estimate(t=k * DT, pressures=x, payload=0.3, sensors=tracker(x, k))
        u1, u2 = py.make_step(e), cc.make_step(e)
        diff.append(np.max(np.abs(u1 - u2)))
        soft.append((py.info["soft_qp"], cc.info["soft_qp"]))
        x = a * x + (1 - a) * u1
    assert max(diff) <= s.qp_tol * py.pscale
    assert all(p == c for p, c in soft) and any(p for p, _ in soft)
    np.testing.assert_allclose(py.disturbance, cc.disturbance, atol=1e-9)
    assert np.linalg.norm(py.disturbance) > 1e-3       # the heavier true payload was seen
    assert not py.uses_pose_sensors
    assert py.measurement_keys == ("x", "y", "z", "s1.length", "s1.alpha", "s1.beta", "s2.length", "s2.alpha",
                                   "s2.beta")


def test_measured_tip_composes_the_segment_readings_as_the_chain_does(two):
    """Every segment's length and bend (what its encoder and IMU read) and the rigid flange give
    the chain's tip: the same kinematics as its equilibrium's, without the pressures."""
    P = np.linspace(10e3, 150e3, 12)
    r = two.raw(P, payload=0.5)
    sensors = {}
    for i in (1, 2):
        b = r[f"s{i}.bend"][0]
        sensors.update({f"s{i}.length": r[f"s{i}.length"][0], f"s{i}.alpha": np.hypot(*b),
                        f"s{i}.beta": np.arctan2(b[1], b[0])})
    assert set(two.measured_tip_keys()) == set(sensors)
    np.testing.assert_allclose(two.measured_tip(sensors), r["tip"][0], atol=1e-12)
    del sensors["s2.beta"]
    assert two.measured_tip(sensors) is None
    fold = Chain.from_file("examples/chains/foldable_three.toml")
    assert fold.measured_tip_keys() == () and get_model("extensa").measured_tip({"length": 0.3}) is None


def test_c_export_of_a_chain_with_and_without_the_ekf(two, tmp_path):
    from softctl.export import export_c

    # the C EKF's general layout (tests/test_ekf_c_general.py checks it against PayloadEKF)
    assert export_c(two, tmp_path / "e", horizon=6).has_ekf
    tree = export_c(two, tmp_path / "c", horizon=6, ekf=False)     # the MPC step alone
    assert not tree.has_ekf
    cfg = (tree.path / "softctl_mpc_config.h").read_text()
    assert "#define SOFTCTL_NX 12" in cfg and "#define SOFTCTL_NSOFT 4" in cfg and "#define SOFTCTL_TIP_OK 0" in cfg
    assert "softctl_tip_p" in (tree.path / "softctl_model.h").read_text()


# --- closed loop on the chain rig ------------------------------------------------------------------

def test_closed_loop_tracking_on_the_chain_rig_with_an_unknown_tool(two):
    """Two ExtenSA modules held out horizontally, hidden per-segment offsets, the 0.5 kg tool
    unknown to the controller: the payload EKF finds it from the tip tracker and the segment
    encoders, the MPC tracks a circle; errors from the rig's hidden truth."""
    from softctl.control.tracking import run_tracking
    from softctl.control.trajectory import Trajectory
    from softctl.estimation.ekf import PayloadEKF
    from softctl.hardware.sim import sim_options

    # a 40 mm circle in the base x-y plane (x is up: the tool is lifted and lowered) in 4 s
    centre = two.tip(np.full(12, 60e3))
    t = np.arange(0.0, 5.0 + 1e-9, DT)
    w = 2 * math.pi / 4.0
    traj = Trajectory(t, centre + 0.04 * np.stack([np.cos(w * t) - 1, np.sin(w * t), 0 * t], axis=1))
    s = MPCSettings(dt=DT, horizon=10, tau=0.1, dead_time=0.01, rate_max=1e6 * DT, compile=False)
    notes = []
    res = run_tracking(two, traj, settings=s, options=sim_options(two, payload=0.5, seed=0),
                       sensors=["sim-tip", "sim-length"], rate=1 / DT, check_workspace=False,
                       estimator=lambda plant: PayloadEKF.for_plant(two, plant, payload=0.0), notify=notes.append)
    rms, worst = res.settled_error(after=1.0)
    assert rms <= 2.5e-3 and worst <= 5e-3, (rms, worst)
    assert res.fallbacks == 0 and res.constraint_violations == 0
    # biased by the hidden offsets (the model's stiffness is off by ~5 %), but it found the tool
    assert res.payload_est[-1] == pytest.approx(0.5, abs=0.2)
    assert not notes, notes                                  # every sensor key was consumed
