"""The offset-free correction against absurd sensor readings, in Python and in the C step.

A finite but implausible measured tip (a glitching tracker's 1e30 m) is rejected for its
step: the controller then does exactly what it does on a step with no measurement (the
oracle here: a second controller that never saw the glitch), counts the reject and logs it,
and tracks on. NaN/inf readings were already no measurement; they stay so, in both backends
and in the C step called directly. The disturbance estimate stays within the bound.

The C half needs a C compiler (gcc is on every CI machine); without one those tests skip.
"""
import ctypes
import logging
import math

import numpy as np
import pytest

from softctl._codegen import find_compiler
from softctl.control.mpc import MPCSettings, RTIController
from softctl.errors import ParameterError
from softctl.interfaces import Estimate
from softctl.models import get_model

DT = 0.02
A = math.exp(-DT / 0.1)
SETTINGS = dict(dt=DT, horizon=12, tau=0.1, rate_max=20e3, w_tip=1e4, w_rate=1e-10, qp_solver="daqp")
TARGET = np.array([0.05, 0.02, 0.40])
needs_cc = pytest.mark.skipif(find_compiler() is None,
                              reason="no C compiler ($CC, gcc, cc or clang): the C backend cannot be built")
BACKENDS = ["python", pytest.param("c", marks=needs_cc)]
LOGGER = "softctl.control.mpc.base"


@pytest.fixture(scope="module")
def arm():
    return get_model("extensa")


def controller(arm, backend, **overrides):
    c = RTIController(arm, MPCSettings(**dict(SETTINGS, **overrides)), backend=backend)
    c.set_target(TARGET)
    return c


def tracker(arm, x, payload=0.9):
    """A tip tracker on a plant heavier than the controllers assume (0.3 kg)."""
    tip = arm.raw(x, payload=payload)["tip"][0]
    return {"x": float(tip[0]), "y": float(tip[1]), "z": float(tip[2])}


def run(arm, ctls, readings, steps=120, payload=0.3):
    """Every controller gets the same estimates; the plant follows the first one.
    ``readings(k, x)`` gives each controller's sensors at step k (a list, one per controller).
    Returns the commands (controllers, steps, n) and the infos."""
    x = np.zeros(arm.n_inputs)
    us = [[] for _ in ctls]
    infos = [[] for _ in ctls]
    for k in range(steps):
        sens = readings(k, x)
        for i, c in enumerate(ctls):
            us[i].append(c.make_step(Estimate(t=k * DT, pressures=x, payload=payload, sensors=sens[i])))
            infos[i].append(dict(c.info))
        x = A * x + (1 - A) * us[0][-1]
    return np.array(us), infos, x


GLITCHES = {40: {"x": 1e30, "y": 0.0, "z": 0.0}, 41: {"x": 0.0, "y": 0.0, "z": -1e30},
            42: {"x": -3e29, "y": 2e29, "z": 1e29}}


def test_glitching_tracker_is_rejected_and_the_controller_tracks_on(arm):
    backends = ["python"] + (["c"] if find_compiler() else [])
    ctls = []
    for b in backends:
        ctls += [controller(arm, b), controller(arm, b)]        # with the glitch, and its oracle

    def readings(k, x):
        good = tracker(arm, x)
        bad = GLITCHES.get(k, good)
        # the oracle has no measurement at the glitch steps: what a rejected step must equal
        oracle = {} if k in GLITCHES else good
        return [bad, oracle] * len(backends)

    us, infos, x = run(arm, ctls, readings)
    for b, j in zip(backends, range(0, len(ctls), 2)):
        g, o = infos[j], infos[j + 1]
        # rejected = no measurement, to the last bit, in either backend
        assert np.array_equal(us[j], us[j + 1]), b
        assert np.array_equal(ctls[j].disturbance, ctls[j + 1].disturbance), b
        assert not any(i["fallback"] for i in g), f"{b}: fell back at steps " \
            f"{[k for k, i in enumerate(g) if i['fallback']]}"
        assert [k for k, i in enumerate(g) if i["disturbance_rejected"]] == sorted(GLITCHES), b
        assert g[-1]["disturbance_rejects"] == ctls[j].disturbance_rejects == 3, b
        assert o[-1]["disturbance_rejects"] == 0, b
        assert g[40]["disturbance_innovation_m"] == pytest.approx(1e30, rel=1e-6), b
        assert g[39]["disturbance_innovation_m"] < 0.05             # the real mismatch: centimetres
        assert o[40]["disturbance_innovation_m"] is None, b
        assert np.linalg.norm(g[-1]["disturbance"]) < ctls[j].innovation_max
    # and it still removes the offset: the heavy plant's true tip on the target
    err = np.linalg.norm(arm.raw(x, payload=0.9)["tip"][0] - TARGET)
    assert np.linalg.norm(ctls[0].disturbance) > 1e-3 and err < 0.05 * np.linalg.norm(ctls[0].disturbance)
    if len(backends) == 2:                # the C step against Python: commands and counts
        assert np.max(np.abs(us[0] - us[2])) <= ctls[0].settings.qp_tol * ctls[2].pscale
        assert np.allclose(ctls[0].disturbance, ctls[2].disturbance, atol=1e-9)
        assert [i["disturbance_rejected"] for i in infos[0]] == [i["disturbance_rejected"] for i in infos[2]]
        assert [i["disturbance_rejects"] for i in infos[0]] == [i["disturbance_rejects"] for i in infos[2]]


@pytest.mark.parametrize("backend", BACKENDS)
def test_glitching_length_encoder_is_rejected(arm, backend):
    # the pose path: a length of 1e30 m puts the measured tip 1e30 m away
    wrong = get_model("extensa").__class__(arm.params.replace(rest_length=0.255))
    ctls = [controller(arm, backend), controller(arm, backend)]

    def readings(k, x):
        r = wrong.raw(x, payload=0.3)
        pose = {"length": float(r["length"][0]), "alpha": float(r["alpha"][0]), "beta": float(r["beta"][0])}
        if k == 30:
            return [dict(pose, length=1e30), {}]
        return [pose, pose]

    us, infos, _ = run(arm, ctls, readings, steps=60)
    assert np.array_equal(us[0], us[1])
    assert [k for k, i in enumerate(infos[0]) if i["disturbance_rejected"]] == [30]
    assert infos[0][-1]["disturbance_rejects"] == 1 and not any(i["fallback"] for i in infos[0])
    assert np.linalg.norm(ctls[0].disturbance) > 1e-3               # the 5 mm longer arm was seen


NON_FINITE = {20: {"x": math.nan, "y": 0.0, "z": 0.4}, 21: {"x": math.inf, "y": 0.0, "z": 0.4},
              22: {"x": 0.0, "y": -math.inf, "z": math.nan}}


@pytest.mark.parametrize("backend", BACKENDS)
def test_non_finite_tip_readings_are_no_measurement(arm, backend):
    ctls = [controller(arm, backend), controller(arm, backend)]

    def readings(k, x):
        good = tracker(arm, x)
        return [NON_FINITE.get(k, good), {} if k in NON_FINITE else good]

    us, infos, _ = run(arm, ctls, readings, steps=40)
    assert np.array_equal(us[0], us[1])
    assert all(infos[0][k]["disturbance_innovation_m"] is None for k in NON_FINITE)
    # not a reject: there was no reading to judge (the run loop counts them as sensor_rejects)
    assert infos[0][-1]["disturbance_rejects"] == 0
    assert not any(i["fallback"] for i in infos[0])


def c_step_raw(ctl, x, t, tip=None, length=None):
    """``softctl_mpc_step`` called directly with the given sensor fields, past the Python
    binding's own filtering (which never hands a NaN tip to the C step)."""
    c = ctl._c
    c._x0[:] = x
    c._ref[...] = ctl.reference.preview(t, ctl.settings.dt, ctl.N)
    s = c._sens
    s.has_length = s.has_alpha = s.has_beta = s.has_tip = 0
    if tip is not None:
        s.has_tip = 1
        s.tip[:] = list(tip)
    if length is not None:
        s.has_length, s.length = 1, length
    sp = ctypes.addressof(s) if (tip is not None or length is not None) else None
    rc = c._step(c._m, c._x0.ctypes.data, 0.0, c._ref.ctypes.data, sp, c._u.ctypes.data,
                 ctypes.addressof(c._info))
    return rc, np.array(c._u, float), c._info


@needs_cc
def test_c_step_itself_ignores_nan_and_inf_and_rejects_the_absurd(arm):
    a, b = controller(arm, "c"), controller(arm, "c")
    x = np.zeros(6)
    cases = {5: ((math.nan, 0.0, 0.4), None), 6: ((0.0, math.inf, 0.4), None), 7: (None, math.nan),
             8: (None, -math.inf), 9: ((1e30, 0.0, 0.0), None), 10: (None, 1e30)}
    rejects = 0
    for k in range(16):
        tip = arm.raw(x, payload=0.9)["tip"][0]
        tip_k, len_k = cases.get(k, (tuple(tip), None))
        rc1, u1, i1 = c_step_raw(a, x, k * DT, tip=tip_k, length=len_k)
        absurd = k in (9, 10)
        rejects += absurd
        assert rc1 == 0 and i1.disturbance_rejected == int(absurd) and i1.disturbance_rejects == rejects
        assert (i1.innovation < 0) == (k in cases and not absurd), k   # NaN/inf: no innovation at all
        d1 = np.array(i1.disturbance)
        rc2, u2, i2 = c_step_raw(b, x, k * DT, tip=None if k in cases else tuple(tip))
        assert rc2 == 0 and np.array_equal(u1, u2) and np.array_equal(d1, np.array(i2.disturbance)), k
        x = A * x + (1 - A) * u1


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_bound_can_be_set_and_is_kept_by_both(arm, backend):
    # no model mismatch, but a tracker 3 cm off: a plausible offset for a 5 cm bound, a
    # glitch for a 2 cm one
    def readings(k, x):
        tip = arm.raw(x, payload=0.3)["tip"][0] + [0.03, 0.0, 0.0]
        s = {"x": float(tip[0]), "y": float(tip[1]), "z": float(tip[2])}
        return [s, s]

    loose, tight = controller(arm, backend, innovation_max=0.05), controller(arm, backend, innovation_max=0.02)
    _, infos, _ = run(arm, [loose, tight], readings, steps=60)
    assert loose.innovation_max == 0.05 and tight.innovation_max == 0.02
    assert infos[0][-1]["disturbance_rejects"] == 0
    assert loose.disturbance[0] == pytest.approx(0.03, abs=1e-3)
    assert infos[1][-1]["disturbance_rejects"] == 60 and np.all(tight.disturbance == 0)


def test_the_default_bound_is_the_models_reach():
    # against the model's own sampled workspace (the batched numeric model, not the stage function)
    for name in ("extensa", "module", "manipulator", "foldable"):
        m = get_model(name)
        c = RTIController(m, MPCSettings(dt=DT, horizon=4))
        ws = m.sample_workspace(2000, seed=1).summary()["max_reach_m"]
        assert c.innovation_max == c.reach == pytest.approx(ws, rel=1e-3), name
    assert 0.5 < RTIController(get_model("extensa"), MPCSettings(horizon=4)).reach < 0.6


def test_disturbance_estimate_is_bounded(arm):
    c = controller(arm, "python")
    e = Estimate(t=0.0, pressures=np.zeros(6), payload=0.0)
    c.disturbance = np.array([30.0, 0.0, -40.0])        # e.g. a state restored from elsewhere
    c.make_step(e)
    assert np.linalg.norm(c.disturbance) == pytest.approx(c.innovation_max, rel=1e-12)
    assert np.allclose(c.disturbance / np.linalg.norm(c.disturbance), [0.6, 0.0, -0.8])
    assert not c.info["fallback"]
    c.disturbance = np.array([math.nan, 0.0, 0.0])
    c.make_step(e)
    assert np.all(c.disturbance == 0) and not c.info["fallback"]
    c.disturbance = np.array([1e300, 1e300, 0.0])        # its square overflows: still scaled, not zeroed
    c.make_step(e)
    assert np.allclose(c.disturbance, c.innovation_max * np.array([1, 1, 0]) / math.sqrt(2), rtol=1e-12)


@pytest.mark.parametrize("bad", [0, -0.1, math.inf, math.nan, True, "0.5"])
def test_innovation_max_setting_is_checked(bad):
    with pytest.raises(ParameterError, match="innovation_max"):
        MPCSettings(innovation_max=bad)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_run_of_rejects_is_logged_once_and_the_recovery_too(arm, backend, caplog):
    c = controller(arm, backend)
    x = np.zeros(6)
    with caplog.at_level(logging.INFO, logger=LOGGER):
        for k in range(12):
            s = {"x": 1e30, "y": 0.0, "z": 0.0} if 3 <= k < 8 else tracker(arm, x)
            x = A * x + (1 - A) * c.make_step(Estimate(t=k * DT, pressures=x, payload=0.3, sensors=s))
    recs = [r for r in caplog.records if r.name == LOGGER]
    warn = [r for r in recs if r.levelno == logging.WARNING]
    info = [r for r in recs if r.levelno == logging.INFO]
    assert len(warn) == 1 and "1e+30 m" in warn[0].getMessage() and "innovation_max 0.545 m" in warn[0].getMessage()
    assert len(info) == 1 and "after 5 rejected" in info[0].getMessage()
    assert c.disturbance_rejects == 5


def test_rejects_are_in_the_run_log(arm, tmp_path):
    from softctl.control.trajectory import builtin
    from softctl.control.tracking import run_tracking
    from softctl.hardware.plugins import create_controller
    from softctl.hardware.sim import SimTipTracker
    from softctl.loop import read_log

    class GlitchingTracker(SimTipTracker):
        """A marker that a reflection makes jump to 1e30 m on three reads."""

        reads = 0

        def _sample(self, state):
            self.reads += 1
            out = super()._sample(state)
            return {"x": 1e30, "y": 0.0, "z": 0.0} if self.reads in (20, 21, 50) else out

    rig = create_controller("sim", {"model": "extensa"})
    traj = builtin("circle", arm, duration=2.0, dt=DT)
    s = MPCSettings(dt=DT, horizon=12, tau=0.1, dead_time=0.01, rate_max=1e6 * DT, qp_solver="daqp")
    res = run_tracking(arm, traj, controller=rig, sensors=[GlitchingTracker(rig, noise=0.0)],
                       mpc=RTIController(arm, s), settings=s, rate=1 / DT, log=tmp_path / "run.csv",
                       notify=lambda msg: None)
    log = read_log(tmp_path / "run.csv")
    assert log["ctrl_disturbance_rejects"][-1] == 3
    assert int(np.nansum(log["ctrl_disturbance_rejected"])) == 3
    assert res.fallbacks == 0 and res.summary()["rms_tip_error_m"] < 5e-3
