"""The payload EKF's innovation gate: a length spike is dropped and counted instead of moving the
payload; a true payload step (0 -> 0.5 kg on the simulated rig) that the gate first takes for
an outlier is followed once the sensor has disagreed ``gate_patience`` readings in a row; the
thresholds are the chi-square quantiles of ``gate_probability``; the generated C step gates the
same readings with the same results (spikes, a payload step, IMU pairs) step by step."""
from __future__ import annotations

import math

import numpy as np
import pytest

from softctl.errors import ParameterError
from softctl.estimation.ekf import GATE_PROBABILITY, EKFConfig, PayloadEKF
from softctl.interfaces import Measurement
from softctl.models import get_model

DT = 0.02


@pytest.fixture(scope="module")
def arm():
    return get_model("extensa")


def _spike_run(arm, cfg, spike_at=250, steps=300, spike=0.03):
    """Noisy pressures and 1 mm encoder readings of a slowly moving arm, no payload; one reading
    ``spike`` m too long. The payload estimate (kg) per step and the EKF."""
    ekf = PayloadEKF(arm, cfg)
    rng = np.random.default_rng(0)
    a = math.exp(-DT / 0.1)
    x = np.zeros(6)
    m = []
    for k in range(steps):
        u = np.full(6, 5e4) + 2e4 * np.sin(0.03 * k + np.arange(6))
        x = a * x + (1 - a) * u
        length = round((float(arm.raw(x)["length"][0]) + rng.normal(0, 5e-4)) / 1e-3) * 1e-3
        if k == spike_at:
            length += spike
        e = ekf.make_step(Measurement(t=k * DT, pressures=x + rng.normal(0, 500, 6), sensors={"length": length}), u)
        m.append(e.payload)
    return np.array(m), ekf


def test_a_length_spike_is_gated_and_counted_not_taken_for_a_payload(arm):
    m, ekf = _spike_run(arm, EKFConfig())
    # the spike: dropped and counted, the estimate does not move (without the gate it jumps by
    # ~0.35 kg, 5 sigma, and is still 0.25 kg off 50 steps later: the gate_probability=0 run)
    assert ekf.rejected["length:gate"] == 1 and sum(ekf.rejected.values()) == 1
    assert abs(m[250] - m[249]) < 0.02 and abs(m[299]) < 0.1
    m0, ekf0 = _spike_run(arm, EKFConfig(gate_probability=0.0))
    assert m0[250] - m0[249] > 0.25 and ekf0.rejected["length:gate"] == 0


def test_a_sensors_first_reading_passes_the_gate(arm):
    """Start-up: with the pressures measured, the prior of the length is the payload's 1 kg std
    (0.9 mm); a true 8 kg payload is 7 mm, 6 sigma. The encoder's first reading is used without
    the gate, and the readings after it are within it: the estimate finds the 8 kg at once."""
    ekf = PayloadEKF(arm, EKFConfig())
    rng = np.random.default_rng(4)
    x = np.full(6, 5e4)
    true = float(arm.raw(x, payload=8.0)["length"][0])
    for k in range(25):
        ekf.make_step(Measurement(t=k * DT, pressures=x + rng.normal(0, 500, 6),
                                  sensors={"length": true + rng.normal(0, 5e-4)}), x)
    assert ekf.rejected["length:gate"] == 0 and ekf.stats.used["length"] == 25
    assert ekf.estimate().payload == pytest.approx(8.0, abs=0.3)
    # the gate is on from the second reading: a spike now is dropped
    ekf.make_step(Measurement(t=0.5, pressures=x, sensors={"length": true + 0.03}), x)
    assert ekf.rejected["length:gate"] == 1


def test_thresholds_are_the_chi_square_quantiles(arm):
    thr = EKFConfig().gate_thresholds()
    # closed forms of the chi-square upper tail: 1 dof erfc(sqrt(x/2)), 2 dof exp(-x/2),
    # 3 dof erfc(sqrt(x/2)) + sqrt(2x/pi) exp(-x/2)
    p = GATE_PROBABILITY
    assert thr[1] == pytest.approx(100.0, rel=1e-9)          # the default: a 10-sigma reading
    assert math.erfc(math.sqrt(thr[1] / 2)) == pytest.approx(p, rel=1e-9)
    assert math.exp(-thr[2] / 2) == pytest.approx(p, rel=1e-9)
    x = thr[3]
    assert math.erfc(math.sqrt(x / 2)) + math.sqrt(2 * x / math.pi) * math.exp(-x / 2) == pytest.approx(p, rel=1e-9)
    tight = EKFConfig(gate_probability=1e-6).gate_thresholds()
    assert math.exp(-tight[2] / 2) == pytest.approx(1e-6, rel=1e-9)
    assert np.all(np.isinf(EKFConfig(gate_probability=0.0).gate_thresholds()))
    for bad in ({"gate_probability": 1.0}, {"gate_probability": -1e-3}, {"gate_patience": 0},
                {"gate_patience": 2.5}, {"gate_sensors": ("lenght",)}):
        with pytest.raises(ParameterError, match="gate_"):
            EKFConfig(**bad)


class _FineEncoder:
    """Protocol-only length sensor on the simulated rig: the true length with 0.05 mm noise,
    fine enough that a 0.5 kg payload step (0.43 mm) is an innovation of ~8 sigma."""

    def __init__(self, view, seed=5):
        self.view, self.rng = view, np.random.default_rng(seed)

    def open(self):
        pass

    def close(self):
        pass

    def read(self):
        return {"length": float(self.view.state()["length"]) + float(self.rng.normal(0, 5e-5))}


class _Hold:
    info = {}

    def make_step(self, x):
        return np.full(6, 80e3)


@pytest.mark.parametrize("patience", [10, 10 ** 6])
def test_a_true_payload_step_is_followed_after_gate_patience_readings(arm, patience):
    from softctl.hardware import build_plant
    from softctl.hardware.safety import SafeController, controller_view
    from softctl.hardware.sim import SimRig
    from softctl.loop import run_loop

    rig = SimRig(payload=0.0, payload_steps="2:0.5", offset_scale=0, rest_length_offset=0, seed=2)
    safe = SafeController(rig)
    plant = build_plant(safe, sensors=[("fine", _FineEncoder(controller_view(safe)))], rate=50)
    # a statistical gate (1e-6, not the default glitch gate) on a 0.05 mm encoder: the payload
    # step trips it, which is what the patience rule is for
    ekf = PayloadEKF.for_plant(arm, plant, length_noise=5e-5, length_resolution=1e-6, gate_patience=patience,
                               gate_probability=1e-6)
    trace = []

    class Record:
        def __getattr__(self, name):
            return getattr(ekf, name)

        def make_step(self, y):
            e = ekf.make_step(y)
            trace.append(e.payload)
            return e

    run_loop(plant, _Hold(), Record(), duration=4.0)
    m = np.array(trace)                            # step k at t = 0.02 k; the payload step at k = 100
    assert abs(m[90]) < 0.05                       # before the step: no payload
    assert ekf.rejected["length:gate"] >= 10       # the step looked like an outlier at first
    assert abs(m[-25:] - 0.5).max() < 0.06         # and in the end it is followed (0.5 s on)
    if patience == 10:
        # re-opened after 10 gated readings: followed within 0.3 s, and nothing gated after
        assert ekf.stats.reopened["length"] == 1 and ekf.rejected["length:gate"] == 10
        assert abs(m[115] - 0.5) < 0.06
    else:
        # what the patience rule saves: a gate that never gives in waits for the payload's random
        # walk to widen it (~1 s here, longer with a finer encoder), holding the old payload
        assert ekf.stats.reopened["length"] == 0 and m[115] < 0.1 and ekf.rejected["length:gate"] > 20


def _script(arm, steps=240, seed=11):
    """``(y, u)`` of an ExtenSA under bending commands; a payload 0 -> 0.5 kg at step 120; length
    spikes (single at 40, three in a row at 60-62), an IMU spike at 81 (every 3rd step before 110
    has an IMU pair; none after, so the length encoder alone sees the step), a NaN length at 100;
    fine length and pressure noise, so the payload step trips the gate."""
    rng = np.random.default_rng(seed)
    a = math.exp(-DT / 0.1)
    x = np.full(6, 3e4)
    out = []
    for k in range(steps):
        u = np.clip(5e4 + 4e4 * np.sin(0.02 * k + 0.9 * np.arange(6)), -1e5, 2e5)
        x = a * x + (1 - a) * u
        r = arm.raw(x, payload=0.5 if k >= 120 else 0.0)
        s = {"length": float(r["length"][0]) + rng.normal(0, 5e-5)}
        if k % 3 == 0 and k < 110:
            s.update(alpha=float(r["alpha"][0]) + rng.normal(0, 0.01), beta=float(r["beta"][0]) + rng.normal(0, 0.02))
        if k in (40, 60, 61, 62):
            s["length"] += 0.03
        if k == 81:
            s["alpha"] += 0.4
        if k == 100:
            s["length"] = math.nan
        out.append((Measurement(t=k * DT, pressures=x + rng.normal(0, 50, 6), sensors=s), u))
    return out


def test_c_ekf_gates_like_python_through_spikes_and_a_payload_step(arm, tmp_path):
    from softctl._codegen import find_compiler

    if find_compiler() is None:
        pytest.skip("no C compiler ($CC, gcc, cc or clang): the C EKF cannot be built")
    from softctl.control.mpc import MPCSettings
    from softctl.export import export_c
    from softctl.export.build import build_library, load_library
    from softctl.export.ekf_binding import CPayloadEKF

    cfg = EKFConfig(dt=DT, tau=0.1, sensors=("pressures", "length", "imu"), length_noise=5e-5, pressure_noise=50.0,
                    length_resolution=1e-6, gate_patience=6, gate_probability=1e-6)
    tree = export_c(arm, tmp_path / "c", MPCSettings(dt=DT, horizon=4, tau=0.1), ekf_config=cfg)
    cc, py = CPayloadEKF(load_library(build_library(tree)), 6), PayloadEKF(arm, cfg)
    worst = 0.0
    for y, u in _script(arm):
        e1, e2 = py.make_step(y, u), cc.make_step(y, u)
        worst = max(worst, np.max(np.abs(e1.pressures - e2.pressures)) / 1e5, abs(e1.payload - e2.payload),
                    abs(e1.payload_std - e2.payload_std) / e1.payload_std)
        assert e1.extra["nis"] == pytest.approx(e2.extra["nis"], rel=1e-9, abs=1e-12, nan_ok=True)
        assert e1.sensors == e2.sensors, y.t            # the same readings passed on
    assert worst < 1e-9
    c = cc.counters
    kinds = ("pressure", "length", "imu", "tip")
    assert c["gate"] == {k: py.rejected[f"{k}:gate"] for k in kinds}
    assert c["reopened"] == {k: py.stats.reopened[k] for k in kinds}
    # the script's cases happened: four spikes and the IMU spike gated, the step re-opened
    assert py.rejected["length:gate"] >= 4 + 6 and py.rejected["imu:gate"] >= 1
    assert py.stats.reopened["length"] >= 1 and c["length"] == py.rejected["length:nan"] == 1
    assert e2.payload == pytest.approx(0.5, abs=0.05)


def test_the_gate_statistic_is_the_nis_after_an_update_with_the_other_rows():
    """The gate's NIS of a sensor's rows given all the other rows equals the NIS those rows have
    after an update with the others alone (functional twin: Joseph-form update, then the NIS)."""
    from softctl.estimation import functional as fn

    rng = np.random.default_rng(8)
    n, d = 5, 5
    L = rng.normal(size=(n, n))
    P = L @ L.T + np.eye(n)
    H, R = rng.normal(size=(d, n)), np.diag(rng.uniform(0.5, 2.0, d))
    x, z, hx = rng.normal(size=n), rng.normal(size=d), rng.normal(size=d)
    Si = np.linalg.inv(H @ P @ H.T + R)
    w = Si @ (z - hx)
    for rows in ([2], [3, 4], [0, 1, 2]):
        b = np.zeros(d, bool)
        b[rows] = True
        a = ~b
        x1, P1 = fn.update(x, P, z[a], hx[a], H[a], R[np.ix_(a, a)])
        hb = hx[b] + H[b] @ (x1 - x)                 # the linearised prediction after the others
        assert fn.deletion_nis(w, Si, rows) == pytest.approx(fn.nis(z[b], hb, H[b], P1, R[np.ix_(b, b)]),
                                                             rel=1e-9)
