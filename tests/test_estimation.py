"""Payload EKF: Jacobians, filterpy / functional-twin agreement, convergence, consistency,
payload steps, rejection of bad measurements.

The plant here is built from the numpy force balance ``equilibrium`` (independent of
the CasADi model the filter uses), a first-order pressure lag, noisy pressure
sensors and a 1 mm quantised length encoder with noise.
"""
import math

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from softctl.errors import InputError, ParameterError, ShapeError
from softctl.estimation import functional as fn
from softctl.estimation.ekf import EKFConfig, PayloadEKF
from softctl.interfaces import Measurement
from softctl.models.extensa import BellowsArm, BellowsArmParams, equilibrium

P0 = BellowsArmParams()
G = 9.81
BENT = np.array([90e3, 70e3, 30e3, 10e3, 30e3, 70e3])      # alpha ~ 30 deg, l ~ 0.33 m
STRAIGHT = np.full(6, 40e3)


class LagRig:
    """Stand-in rig: lag + dead time, force balance with optional per-bellows offsets,
    pressure noise, length quantisation + noise, optional IMU, optional pressure process noise."""

    def __init__(self, payload=0.0, dt=0.02, tau=0.1, dead_steps=0, seed=0, offsets=None,
                 pressure_noise=500.0, length_noise=0.5e-3, resolution=1e-3, imu=False,
                 pressure_walk=0.0, p0=None):
        self.p = P0
        self.payload, self.dt, self.a = payload, dt, math.exp(-dt / tau)
        self.rng = np.random.default_rng(seed)
        self.P = np.zeros(6) if p0 is None else np.array(p0, float)
        self.queue = [self.P.copy()] * dead_steps
        self.kw = offsets or {}
        self.pn, self.ln, self.q, self.imu, self.walk = pressure_noise, length_noise, resolution, imu, pressure_walk
        self.t = 0.0

    def make_step(self, u):
        self.queue.append(np.asarray(u, float))
        ue = self.queue.pop(0)
        self.P = self.a * self.P + (1 - self.a) * ue + self.walk * math.sqrt(self.dt) * self.rng.standard_normal(6)
        self.t += self.dt
        eq = self.true_pose()
        l = eq["length"] + self.ln * self.rng.standard_normal()
        s = {"length": self.q * np.round(l / self.q) if self.q else l}
        if self.imu:
            s["alpha"] = abs(eq["alpha"] + math.radians(1) * self.rng.standard_normal())
            s["beta"] = eq["beta"] + math.radians(2) * self.rng.standard_normal()
        return Measurement(t=self.t, pressures=self.P + self.pn * self.rng.standard_normal(6), sensors=s)

    def true_pose(self):
        return equilibrium(self.p, self.P, payload=self.payload, **self.kw)


def run(ekf, rig, u, steps, u_of_k=None):
    out = []
    for k in range(steps):
        uk = u_of_k(k) if u_of_k else u
        out.append(ekf.make_step(rig.make_step(uk), uk))
    return out


# --- model and Jacobians ------------------------------------------------------------------

@pytest.mark.parametrize("pressures", [STRAIGHT, BENT, np.zeros(6)])
@pytest.mark.parametrize("payload", [0.0, 0.9])
def test_measurement_jacobian_matches_finite_differences(pressures, payload):
    ekf = PayloadEKF(BellowsArm(), EKFConfig(estimate_rest_length=True, sensors=("length", "imu")))
    x = np.r_[pressures, payload, 1e-3]
    h, H = ekf.model_outputs(x)
    steps = np.r_[np.full(6, 10.0), 1e-5, 1e-7]
    fd = np.empty_like(H)
    for j in range(len(x)):
        e = np.zeros(len(x))
        e[j] = steps[j]
        fd[:, j] = (ekf.model_outputs(x + e)[0] - ekf.model_outputs(x - e)[0]) / (2 * steps[j])
    np.testing.assert_allclose(H, fd, rtol=1e-6, atol=1e-12)
    # h agrees with the independent numpy force balance (rest length shifted by the offset)
    eq = equilibrium(P0, pressures, payload=payload, rest_length=np.full(6, P0.rest_length + 1e-3))
    np.testing.assert_allclose(h, np.r_[eq["length"], eq["bend"]], rtol=1e-10, atol=1e-13)


def test_length_sensitivity_is_eq21_at_zero_payload():
    ekf = PayloadEKF(BellowsArm())
    _, H = ekf.model_outputs(np.r_[BENT, 0.0])
    alpha = BellowsArm().evaluate(BENT).alpha
    assert H[0, 6] == pytest.approx(G * math.cos(alpha) / (6 * P0.stiffness), rel=1e-10)
    np.testing.assert_allclose(H[0, :6], P0.area / (6 * P0.stiffness), rtol=1e-10)


# --- the filterpy class, its lean path and the functional twin -------------------------

def _measurements(seed=2, steps=60):
    rig = LagRig(payload=0.6, imu=True, seed=seed, pressure_walk=3e3)
    us = [BENT + 20e3 * math.sin(0.2 * k) * np.array([1, -1, 0, 1, -1, 0]) for k in range(steps)]
    return [(u, rig.make_step(u)) for u in us]


def _scaled(P):
    d = np.sqrt(np.diag(P))
    return P / np.outer(d, d), d


def test_lean_filterpy_and_functional_twin_agree():
    cfg = EKFConfig(sensors=("pressures", "length", "imu"), estimate_rest_length=True)
    lean = PayloadEKF(BellowsArm(), cfg)
    fp = PayloadEKF(BellowsArm(), cfg, backend="filterpy")
    assert isinstance(lean, ExtendedKalmanFilter)
    data = _measurements()
    x = P = None
    for k, (u, y) in enumerate(data):
        el, ef = lean.make_step(y, u), fp.make_step(y, u)
        if k == 0:
            x, P = lean.x.copy(), lean.P.copy()
        else:
            x, P = fn.predict(x, P, u, lean.Q, 6, lean.a)
            h, H = lean.model_outputs(x)
            a, b = y.sensors["alpha"], y.sensors["beta"]
            z = np.r_[y.pressures, y.sensors["length"], a * math.cos(b), a * math.sin(b)]
            hx = np.r_[x[:6], h]
            Hf = np.vstack([np.eye(6, 8), H])
            R = np.zeros((9, 9))
            R[:6, :6] = np.eye(6) * cfg.pressure_noise ** 2
            R[6, 6] = cfg.length_variance
            u_r = np.array([math.cos(b), math.sin(b)])
            u_t = np.array([-math.sin(b), math.cos(b)])
            R[7:, 7:] = (cfg.alpha_noise ** 2 * np.outer(u_r, u_r)
                         + max(a * cfg.beta_noise, cfg.alpha_noise) ** 2 * np.outer(u_t, u_t))
            x, P = fn.update(x, P, z, hx, Hf, R)
            x = fn.project_nonnegative(x, P, 6)
        for other in (fp, None):
            xo, Po = (other.x, other.P) if other is not None else (x, P)
            sl, d = _scaled(lean.P)
            np.testing.assert_allclose(lean.x / d, xo / d, rtol=0, atol=1e-7)
            np.testing.assert_allclose(sl, Po / np.outer(d, d), rtol=0, atol=1e-8)
        assert el.payload == pytest.approx(ef.payload, abs=1e-9)
    assert lean.x[6] > 0.2        # the run moved the payload away from its prior of 0


def test_predict_x_is_the_lag_model_not_filterpys_linear_default():
    ekf = PayloadEKF(BellowsArm(), EKFConfig(dt=0.02, tau=0.1))
    ekf.x = np.r_[np.full(6, 10e3), 0.4]
    u = np.full(6, 50e3)
    ekf.set_command(u)
    ekf.predict_x()
    a = math.exp(-0.2)
    np.testing.assert_allclose(ekf.x[:6], a * 10e3 + (1 - a) * 50e3)
    assert ekf.x[6] == 0.4
    # filterpy's default would have left x unchanged (F = I, B = 0)
    base = ExtendedKalmanFilter(7, 1)
    base.x = np.r_[np.full(6, 10e3), 0.4]
    base.predict_x()
    assert base.x[0] == 10e3


def test_dead_time_delays_the_command():
    ekf = PayloadEKF(BellowsArm(), EKFConfig(dt=0.02, dead_time=0.04))
    assert ekf.config.dead_steps == 2 and ekf.config.dead_fraction == 0.0
    cmds = [np.full(6, v) for v in (1e3, 2e3, 3e3, 4e3)]
    seen = []
    for c in cmds:
        ekf.set_command(c)
        seen.append(ekf._command[0])
    assert seen == [1e3, 1e3, 1e3, 2e3]


def test_fractional_dead_time_matches_exact_integration():
    """Half a step of dead time: the pressure after a command step, integrated exactly
    (old command for dt/2, new one for dt/2), equals the filter's prediction."""
    dt, tau = 0.02, 0.1
    ekf = PayloadEKF(BellowsArm(), EKFConfig(dt=dt, tau=tau, dead_time=0.01))
    ekf.x[:6] = 0.0
    ekf._initialised = True
    ekf.set_command(np.zeros(6))
    ekf.predict()
    ekf.set_command(np.full(6, 100e3))
    ekf.predict()
    h = math.exp(-dt / 2 / tau)
    exact = (1 - h) * 100e3                      # 0 Pa for dt/2, then toward 100 kPa for dt/2
    np.testing.assert_allclose(ekf.x[:6], exact, rtol=1e-12)
    ekf.set_command(np.full(6, 100e3))
    ekf.predict()
    np.testing.assert_allclose(ekf.x[:6], 100e3 + (exact - 100e3) * math.exp(-dt / tau), rtol=1e-12)


# --- behaviour on the simulated plant --------------------------------------------------------

@pytest.mark.parametrize("payload", [0.51, 0.9])
@pytest.mark.parametrize("pose", ["straight", "bent"])
def test_payload_converges(payload, pose):
    """From a prior of 0 +- 1 kg the estimate is within 0.2 kg (and 3 sigma) of the truth
    after 5 s at 50 Hz, and stays there until 10 s."""
    u = STRAIGHT if pose == "straight" else BENT
    rig = LagRig(payload=payload, seed=7, p0=u)
    ekf = PayloadEKF(BellowsArm())
    est = run(ekf, rig, u, 500)
    late = est[250:]
    errs = np.array([e.payload - payload for e in late])
    stds = np.array([e.payload_std for e in late])
    assert np.max(np.abs(errs)) < 0.2
    assert np.all(np.abs(errs) < 3 * stds + 0.02)
    assert 0.05 < stds[-1] < 0.1


def test_nis_inside_chi_square_bounds():
    """Rig noise matched to the filter: mean NIS inside its two-sided 99 % chi-square bounds."""
    cfg = EKFConfig(pressure_process_noise=4e3, length_noise=0.6e-3)
    rig = LagRig(payload=0.5, seed=11, pressure_walk=4e3, length_noise=0.6e-3, p0=BENT)
    ekf = PayloadEKF(BellowsArm(), cfg, record_nis=True)
    cmd = lambda k: BENT + 30e3 * math.sin(0.05 * k) * np.array([1, 0.5, -0.5, -1, -0.5, 0.5])
    run(ekf, rig, None, 2000, cmd)
    nis, dof = np.array(ekf.stats.nis[20:]), np.array(ekf.stats.dof[20:])
    total = dof.sum()
    lo, hi = chi2.ppf(0.005, total), chi2.ppf(0.995, total)
    assert lo < nis.sum() < hi, (nis.sum() / len(nis), dof.mean())
    # and the fraction of single-step NIS above the 95 % point is about 5 %
    frac = np.mean(nis > chi2.ppf(0.95, dof))
    assert 0.02 < frac < 0.09


def test_payload_step_is_tracked():
    rig = LagRig(payload=0.51, seed=5, p0=BENT)
    ekf = PayloadEKF(BellowsArm())
    before = run(ekf, rig, BENT, 500)
    rig.payload = 0.9
    after = run(ekf, rig, BENT, 500)
    assert abs(np.mean([e.payload for e in before[250:]]) - 0.51) < 0.08
    mid = np.argmax(np.array([e.payload for e in after]) > 0.705)      # halfway, steps
    assert 0 < mid * 0.02 < 2.5
    assert np.max(np.abs([e.payload - 0.9 for e in after[250:]])) < 0.2   # within 5 s of the step
    assert abs(np.mean([e.payload for e in after[250:]]) - 0.9) < 0.08


def test_payload_never_negative_and_projection_closed_form():
    """No payload: the unconstrained update goes negative now and then (8 % of the steps); the state
    itself (not only the reported estimate, which is clipped) is projected onto m = 0."""
    rig = LagRig(payload=0.0, seed=3, p0=STRAIGHT)
    ekf = PayloadEKF(BellowsArm())
    states = []
    for _ in range(300):
        ekf.make_step(rig.make_step(STRAIGHT), STRAIGHT)
        states.append(ekf.x[6])
    states = np.array(states)
    assert states.min() == 0.0
    assert 0.02 < np.mean(states == 0.0) < 0.9       # the projection was active, not always
    # the projection: x' on the constraint, x' - x along P e_m
    P = np.array([[4.0, 1.0, 0.5], [1.0, 2.0, -0.3], [0.5, -0.3, 1.0]])
    x = np.array([1.0, -0.5, 2.0])
    xp = fn.project_nonnegative(x, P, 1)
    assert xp[1] == 0.0
    np.testing.assert_allclose(xp - x, P[:, 1] * 0.5 / 2.0)
    assert np.array_equal(fn.project_nonnegative(np.array([1.0, 0.2, 0.0]), P, 1), [1.0, 0.2, 0.0])


def test_bad_measurements_rejected_counted_and_skipped():
    """NaN / out-of-range values are counted and leave the filter exactly as if the
    value had been absent (skipped, never fed as zero)."""
    cfg = EKFConfig(sensors=("pressures", "length", "imu"))
    data = _measurements(seed=4, steps=40)
    bad = PayloadEKF(BellowsArm(), cfg)
    ref = PayloadEKF(BellowsArm(), cfg)
    for k, (u, y) in enumerate(data):
        p = np.array(y.pressures)
        s = dict(y.sensors)
        pr = p
        sr = dict(s)
        if k % 5 == 1:
            s["length"] = math.nan
            del sr["length"]
        if k % 5 == 2:
            s["length"] = 2.5                       # outside length_range
            del sr["length"]
        if k % 5 == 3:
            p[2] = math.nan
            p[4] = 1e6                              # outside pressure_range
        if k % 5 == 4:
            s["alpha"] = math.nan
            del sr["alpha"]
        bad.make_step(Measurement(y.t, p, s), u)
        # the reference sees the same data with the bad items removed
        if k % 5 == 3:
            ref_ch = ref.pressure_channels
            ref.pressure_channels = np.array([0, 1, 3, 5])     # reads only the good channels
            ref.make_step(Measurement(y.t, np.where(np.isfinite(p) & (p < 3e5), p, 0.0), sr), u)
            ref.pressure_channels = ref_ch
        else:
            ref.make_step(Measurement(y.t, pr, sr), u)
        np.testing.assert_allclose(bad.x, ref.x, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(bad.P, ref.P, rtol=1e-10, atol=1e-18)
    assert bad.rejected == {"length:nan": 8, "length:range": 8, "pressure:nan": 8,
                            "pressure:range": 8, "imu:nan": 8}
    assert sum(ref.rejected.values()) == 0


def test_missing_length_is_a_pure_predict_plus_pressure_update():
    data = _measurements(seed=6, steps=20)
    a = PayloadEKF(BellowsArm())
    b = PayloadEKF(BellowsArm(), EKFConfig(sensors=("pressures",)))
    for u, y in data[:10]:
        a.make_step(y, u)
        b.make_step(y, u)
        b.x, b.P = a.x.copy(), a.P.copy()
    for u, y in data[10:]:
        a.make_step(Measurement(y.t, y.pressures, {}), u)    # encoder silent: key absent
        b.make_step(y, u)                                    # b never uses the length
        np.testing.assert_allclose(a.x, b.x, rtol=1e-12)
    assert a.stats.used["length"] == 10


def test_stale_values_skipped_and_counted():
    ekf = PayloadEKF(BellowsArm(), EKFConfig(max_age=0.05))
    u = BENT
    for k, (t, stamp) in enumerate([(0.02, 0.02), (0.04, 0.02), (0.06, 0.06), (0.20, 0.10)]):
        ekf.make_step(Measurement(t, u, {"length": 0.33, "length_t": stamp}), u)
    assert ekf.stats.stale["length"] == 2              # repeated stamp, and 0.1 s old
    assert ekf.stats.used["length"] == 2


def test_imu_adds_payload_information():
    stds = {}
    for sensors in [("pressures", "length"), ("pressures", "length", "imu")]:
        rig = LagRig(payload=0.5, seed=9, imu=True, p0=BENT)
        ekf = PayloadEKF(BellowsArm(), EKFConfig(sensors=sensors))
        stds[len(sensors)] = run(ekf, rig, BENT, 200)[-1].payload_std
    assert stds[3] < 0.95 * stds[2]


def test_tip_tracker_rows_and_a_payload_from_the_tip_alone():
    """``"tip"`` in the sensors: the tip rows against the numpy force balance (value and
    finite-difference Jacobian), and a payload found from a tip tracker without an encoder."""
    ekf = PayloadEKF(BellowsArm(), EKFConfig(sensors=("pressures", "tip"), tip_noise=0.5e-3))
    assert ekf.measurement_keys == ("x", "y", "z") and ekf.pose_layout == "general"
    x = np.r_[BENT, 0.9]
    ht, Ht = ekf.tip_outputs(x)
    np.testing.assert_allclose(ht, equilibrium(P0, BENT, payload=0.9)["tip"], atol=1e-12)
    steps = np.r_[np.full(6, 10.0), 1e-5]
    fd = np.stack([(equilibrium(P0, x[:6] + s * e[:6], payload=x[6] + s * e[6])["tip"]
                    - equilibrium(P0, x[:6] - s * e[:6], payload=x[6] - s * e[6])["tip"]) / (2 * s)
                   for s, e in zip(steps, np.eye(7))], axis=1)
    np.testing.assert_allclose(Ht, fd, rtol=1e-6, atol=1e-12)
    rig = LagRig(payload=0.7, seed=4)
    rng = np.random.default_rng(9)
    for k in range(200):
        y = rig.make_step(BENT)
        tip = rig.true_pose()["tip"] + 0.5e-3 * rng.standard_normal(3)
        e = ekf.make_step(Measurement(t=y.t, pressures=y.pressures, sensors=dict(zip("xyz", tip))), BENT)
    assert e.payload == pytest.approx(0.7, abs=0.05) and ekf.stats.used["tip"] == 200
    ekf.check_sensor_keys(["x", "y", "z"])                  # observable with the tracker
    with pytest.raises(InputError, match="not observable"):
        PayloadEKF(BellowsArm()).check_sensor_keys(["x", "y", "z"])     # not configured: not used


def test_for_plant_uses_a_tip_tracker_declared_or_not():
    """The tip rows are always there (skipped while no x, y, z come, like any measurement): a
    tracker that declares no keys is used as soon as it reports; a declared one's noise counts."""
    from softctl.hardware import SafetyConfig, build_plant

    plant = build_plant("sim", {"payload": "0.5"}, ["sim-length"], rate=50, safety=SafetyConfig(thread=False))
    ekf = PayloadEKF.for_plant(BellowsArm(), plant)
    assert ekf.config.sensors == ("pressures", "length", "imu", "tip")
    assert ekf.config.tip_noise == EKFConfig().tip_noise
    plant = build_plant("sim", {"payload": "0.5"}, ["sim-length", ("sim-tip", {"noise": "0.002"})], rate=50,
                        safety=SafetyConfig(thread=False))
    ekf = PayloadEKF.for_plant(BellowsArm(), plant)
    assert "tip" in ekf.config.sensors and ekf.config.tip_noise == pytest.approx(2e-3)
    assert ekf.measurement_keys == ("length", "alpha", "beta", "x", "y", "z")


def test_imu_at_the_straight_pose_is_well_posed():
    rig = LagRig(payload=0.3, seed=1, imu=True, p0=STRAIGHT)
    ekf = PayloadEKF(BellowsArm(), EKFConfig(sensors=("pressures", "length", "imu")))
    est = run(ekf, rig, STRAIGHT, 200)
    assert all(np.isfinite(e.payload) and np.isfinite(e.payload_std) for e in est)
    assert np.linalg.eigvalsh(ekf.P).min() > 0
    assert abs(est[-1].payload - 0.3) < 0.25


def test_configuration_errors():
    with pytest.raises(ParameterError, match="sensors"):
        EKFConfig(sensors=("gps",))
    with pytest.raises(ParameterError, match="tau"):
        EKFConfig(tau=0.0)
    with pytest.raises(ParameterError, match="pressure_channels"):
        PayloadEKF(BellowsArm(), EKFConfig(pressure_channels=(0, 7)))
    with pytest.raises(ShapeError, match=r"\(6,\)"):
        PayloadEKF(BellowsArm()).set_command(np.zeros(5))
    with pytest.raises(ParameterError, match="unknown EKF option"):
        EKFConfig().replace(bogus=1)


@pytest.mark.skipif(__import__("shutil").which("gcc") is None and __import__("shutil").which("cc") is None,
                    reason="no C compiler")
def test_compiled_model_equals_the_virtual_machine(tmp_path, monkeypatch):
    monkeypatch.setenv("SOFTCTL_CACHE", str(tmp_path))
    for sensors in (("pressures", "length", "imu"), ("pressures", "length")):
        cfg = EKFConfig(sensors=sensors)
        vm, cc = PayloadEKF(BellowsArm(), cfg), PayloadEKF(BellowsArm(), cfg, compile=True)
        assert cc.compiled and len(list(tmp_path.glob("*.so"))) == 2
        for u, y in _measurements(seed=8, steps=30):
            vm.make_step(y, u)
            cc.make_step(y, u)
        np.testing.assert_allclose(cc.x, vm.x, rtol=1e-12, atol=1e-12)
    h1, H1 = vm.model_outputs(vm.x)
    h2, H2 = cc.model_outputs(vm.x)
    np.testing.assert_allclose(h2, h1, rtol=1e-14)
    np.testing.assert_allclose(H2, H1, rtol=1e-12, atol=1e-20)


def test_calibrated_output_correction_removes_the_offset_bias():
    """Per-bellows offsets bias the payload by (length model error) / (0.86 mm/kg); the affine
    correction fitted on an unloaded identification run removes it."""
    from softctl.calibration import RunLog, fit_correction

    offsets = {"area": P0.area * np.array([0.95, 1.04, 1.02, 0.97, 1.06, 0.98]),
               "stiffness": P0.stiffness * np.array([1.03, 0.98, 1.01, 0.97, 1.02, 0.99]),
               "rest_length": P0.rest_length + 1e-3 * np.array([2.0, -0.5, 1.5, 3.0, -0.5, 1.0])}
    rng = np.random.default_rng(4)
    ident = LagRig(offsets=offsets, seed=2)
    P, L = [], []
    for level in rng.uniform(-60e3, 160e3, (60, 6)):
        for _ in range(10):
            y = ident.make_step(level)
        P.append(y.pressures)
        L.append(y.sensors["length"])
    log = RunLog(pressures=np.array(P), pressure_source="measured", payload=np.zeros(len(P)),
                 measured={"length": np.array(L)})
    corr = fit_correction(BellowsArm(), log, select=False)     # every term: the affine form is exact
    assert corr.rms_before["length"] > 1e-3 and corr.rms_after["length"] < 0.65e-3   # noise: 0.58 mm
    est = {}
    for c in (None, corr):
        rig = LagRig(payload=0.51, offsets=offsets, seed=8, p0=BENT)
        est[c is None] = run(PayloadEKF(BellowsArm(), correction=c), rig, BENT, 500)[-1]
    assert abs(est[False].payload - 0.51) < 0.15
    # uncorrected, the estimate is the payload that makes the model's length equal the true
    # (offset) arm's: the per-bellows force balance at BENT, solved for m in the plain model
    from scipy.optimize import brentq

    true_length = equilibrium(P0, BENT, payload=0.51, **offsets)["length"]
    explains = brentq(lambda m: BellowsArm().evaluate(BENT, payload=m).length - true_length, 0.0, 20.0)
    assert explains > 1.0                                   # ~0.65 mm of model error = ~0.8 kg
    assert est[True].payload == pytest.approx(explains, abs=max(0.05, est[True].payload_std))
