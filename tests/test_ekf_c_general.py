"""The generated C EKF step in its general layout (a chain: every segment's length encoder and
IMU, a tip tracker, a segment mass as a parameter state) against the Python PayloadEKF at
every step of a scripted run with missing, stale, NaN and out-of-range values; single
precision; ``softctl export c chain --ekf`` writing a tree that builds and runs; what the
export refuses.

Needs a C compiler; without one the tests skip, saying so.
"""
import json
import math
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest

from _c_alloc import ALLOC_COUNTER

from softctl._codegen import find_compiler
from softctl.estimation.ekf import EKFConfig, PayloadEKF
from softctl.interfaces import Measurement
from softctl.models.chain import Chain

pytestmark = pytest.mark.skipif(find_compiler() is None,
                                reason="no C compiler ($CC, gcc, cc or clang): the C EKF cannot be built")

TWO = "examples/chains/extensa_two_horizontal.toml"
DT = 0.02
#: every kind of measurement of the general layout, a parameter state with a random walk, a
#: dead time of 1.5 steps (command queue and the early/late blend), one pressure sensor
#: missing, and a maximum age for the stamps
CFG = EKFConfig(dt=DT, tau=0.1, dead_time=1.5 * DT, sensors=("pressures", "length", "imu", "tip"),
                pressure_channels=tuple(c for c in range(12) if c != 7), param_states=("s2.mass",),
                param_process_noise=(0.02,), max_age=0.05, gate_sensors=("length", "imu", "tip"))
M_TRUE, MASS2_TRUE = 0.8, 1.1


@pytest.fixture(scope="module")
def two():
    return Chain.from_file(TWO)


@pytest.fixture(scope="module")
def tree(two, tmp_path_factory):
    from softctl.control.mpc import MPCSettings
    from softctl.export import export_c

    return export_c(two, tmp_path_factory.mktemp("c_chain_ekf"), MPCSettings(dt=DT, horizon=4, tau=0.1),
                    ekf_config=CFG)


def _bend(r, i):
    b = r[f"s{i}.bend"][0]
    return float(np.hypot(b[0], b[1])), float(np.arctan2(b[1], b[0]))


def scripted(truth, steps=160, seed=7):
    """``(y, u)`` per step: the true chain (heavier second module, 0.8 kg payload) under bending
    commands, noisy sensors, and at chosen steps the cases the filter must skip or reject."""
    rng = np.random.default_rng(seed)
    a = math.exp(-DT / 0.1)
    x = np.full(12, 3e4)
    out = []
    for k in range(steps):
        u = np.clip(4e4 + 6e4 * np.sin(0.07 * k + 0.9 * np.arange(12)), -1e5, 2e5)
        x = a * x + (1 - a) * u
        r = truth.raw(x, payload=M_TRUE)
        t = k * DT
        p = x + rng.normal(0, 500, 12)
        s = {}
        for i in (1, 2):
            s[f"s{i}.length"] = float(r[f"s{i}.length"][0]) + rng.normal(0, 5e-4)
            al, be = _bend(r, i)
            s[f"s{i}.alpha"], s[f"s{i}.beta"] = al + rng.normal(0, 0.01), be + rng.normal(0, 0.02)
        tip = r["tip"][0] + rng.normal(0, 1e-3, 3)
        s.update(x=tip[0], y=tip[1], z=tip[2])
        # stamps: fresh by default; repeated (stale), or too old (> max_age) at chosen steps
        s["s1.length_t"] = t if k % 7 else t - DT
        s["s2.alpha_t"] = t if k % 5 else t - 0.08
        s["x_t"] = t if k % 3 else (k - 1) * DT
        if k % 4 == 1:
            del s["s2.length"]                          # missing encoder
        if k % 6 == 2:
            del s["s1.beta"]                            # half an IMU pair: skipped
        if k % 9 == 4:
            del s["z"]                                  # partial tip: skipped
        if k == 30:
            s["s2.length"] = math.nan
        if k == 31:
            s["s1.length"] = 0.9                        # outside length_range
        if k == 49:
            s["s1.alpha"] = math.nan
        if k == 51:
            s["s2.alpha"] = -0.2                        # outside 0 <= alpha <= pi
        if k == 52:
            s["s2.beta"] = math.inf
        if k == 61:
            s["y"] = math.nan
        if k == 40:
            p[3] = math.nan
        if k == 41:
            p[5] = 9e5                                  # outside pressure_range
        if k == 44:
            p[7] = math.nan                             # channel 7 has no sensor: never counted
        pressures = None if k in (20, 21) else p
        if k == 70:                                     # nothing at all: predict only
            pressures, s = None, {}
        # the first two steps without a command (random walk), then the command sent
        out.append((Measurement(t=t, pressures=pressures, sensors=s), None if k < 2 else u))
    return out


def lockstep(py, cc, script):
    """Largest differences per quantity, over every step."""
    worst = Counter()
    nan_nis = 0
    for y, u in script:
        e1, e2 = py.make_step(y, u), cc.make_step(y, u)
        worst["pressure"] = max(worst["pressure"], np.max(np.abs(e1.pressures - e2.pressures)) / 1e5)
        worst["payload"] = max(worst["payload"], abs(e1.payload - e2.payload))
        worst["payload_std"] = max(worst["payload_std"], abs(e1.payload_std - e2.payload_std) / e1.payload_std)
        worst["mass"] = max(worst["mass"], abs(e1.extra["s2.mass"] - e2.extra["s2.mass"]))
        worst["mass_std"] = max(worst["mass_std"],
                                abs(e1.extra["s2.mass_std"] - e2.extra["s2.mass_std"]) / e1.extra["s2.mass_std"])
        # the same readings passed on to the controller (the rejected and gated ones left out)
        assert e1.sensors == e2.sensors, (y.t, set(e1.sensors) ^ set(e2.sensors))
        n1, n2 = e1.extra["nis"], e2.extra["nis"]
        if math.isnan(n1) or math.isnan(n2):
            assert math.isnan(n1) and math.isnan(n2), (y.t, n1, n2)
            nan_nis += 1
        else:
            worst["nis"] = max(worst["nis"], abs(n1 - n2) / max(1.0, abs(n1)))
    return worst, nan_nis, e1, e2


def rejected_per_kind(py, reasons=("nan", "range")):
    """Python's rejections per kind, for the given reasons (the C step counts NaN/inf and out of
    range together, gated readings apart)."""
    out = Counter()
    for key, v in py.rejected.items():
        kind, reason = key.split(":")
        if reason in reasons:
            out[kind] += v
    return out


def test_c_ekf_matches_python_on_a_chain_with_every_sensor_and_a_parameter_state(two, tree):
    import dataclasses

    from softctl.export.build import build_library, load_library
    from softctl.export.ekf_binding import CPayloadEKF

    segs = two.params.segments
    truth = Chain(dataclasses.replace(two.params, segments=(segs[0], dataclasses.replace(segs[1],
                                                                                           mass=MASS2_TRUE))))
    cc = CPayloadEKF(load_library(build_library(tree)), 12, max_age=CFG.max_age)
    assert cc.general and cc.length_keys == ("s1.length", "s2.length") and cc.tip_keys == ("x", "y", "z")
    assert cc.imu_keys == (("s1.alpha", "s1.beta"), ("s2.alpha", "s2.beta")) and cc.param_names == ("s2.mass",)
    py = PayloadEKF(two, CFG)
    worst, nan_nis, e1, e2 = lockstep(py, cc, scripted(truth))
    print("largest C - Python differences:", dict(worst))
    # The same double-precision operations in another order (numpy's BLAS products and
    # LAPACK inverse against the C loops and Gauss-Jordan): rounding of ~1e-16, amplified by
    # the innovation covariance's spread of scales (Pa^2 next to m^2 and rad^2) and carried
    # through 160 recursive steps; measured ~1e-13, so 1e-9 is a bound with a wide margin
    # that still catches any difference of equations (a wrong noise term moves them by >1e-3).
    assert max(worst.values()) < 1e-9, dict(worst)
    assert nan_nis == 1                               # step 70, no measurement: no update in either
    c = cc.counters
    assert c["steps"] == py.stats.steps == 160 and c["updates"] == py.stats.updates == 159
    rej = rejected_per_kind(py)
    assert {k: c[k] for k in ("pressure", "length", "imu", "tip")} == {k: rej[k] for k in
                                                                       ("pressure", "length", "imu", "tip")}
    assert rej == Counter(pressure=2, length=2, imu=3, tip=1)      # the script's cases, each counted once
    kinds = ("pressure", "length", "imu", "tip")
    assert c["gate"] == {k: py.rejected[f"{k}:gate"] for k in kinds}
    assert c["reopened"] == {k: py.stats.reopened[k] for k in kinds}
    assert cc.stale == py.stats.stale and set(cc.stale) == {"s1.length", "s2.alpha", "x"}
    # and the filter does its job on this run (the truth is independent of both)
    assert e2.payload == pytest.approx(M_TRUE, abs=0.15)
    assert e2.extra["s2.mass"] == pytest.approx(MASS2_TRUE, abs=0.2)


def test_single_precision_c_ekf_tracks_python(two, tree):
    from softctl.export.build import build_library, load_library
    from softctl.export.ekf_binding import CPayloadEKF

    cc = CPayloadEKF(load_library(build_library(tree, precision="single")), 12, precision="single",
                     max_age=CFG.max_age)
    py = PayloadEKF(two, CFG)
    worst, nan_nis, e1, e2 = lockstep(py, cc, scripted(two, steps=120))
    print("single precision, largest differences:", dict(worst))
    # float carries ~7 digits; the pressure rows (Pa^2 variances) and the pose rows (m^2,
    # rad^2) of S differ by ~1e11 in scale, so the gain loses a few of them: the estimates
    # agree to ~1e-4 of their scale (measured: 0.3 g of payload and of the mass, 3 Pa); the
    # bounds leave a factor ~10 for another compiler's float rounding
    assert worst["pressure"] < 3e-4 and worst["payload"] < 3e-3 and worst["mass"] < 3e-3
    assert worst["payload_std"] < 3e-4 and worst["mass_std"] < 3e-4
    assert nan_nis == 1 and cc.counters["updates"] == py.stats.updates


def test_c_ekf_of_a_chain_without_length_encoders(tmp_path):
    """The foldable three-module arm: IMUs only (no encoder rows, an empty length function)."""
    from softctl.control.mpc import MPCSettings
    from softctl.export import export_c
    from softctl.export.build import build_library, load_library
    from softctl.export.ekf_binding import CPayloadEKF

    fold = Chain.from_file("examples/chains/foldable_three.toml")
    cfg = EKFConfig(dt=DT, tau=0.1, sensors=("pressures", "length", "imu"))
    tree = export_c(fold, tmp_path / "c", MPCSettings(dt=DT, horizon=4, tau=0.1), ekf_config=cfg)
    assert "#define SOFTCTL_EKF_NL 0" in (tree.path / "softctl_ekf_config.h").read_text()
    n = fold.n_inputs
    cc, py = CPayloadEKF(load_library(build_library(tree)), n), PayloadEKF(fold, cfg)
    assert cc.length_keys == () and len(cc.imu_keys) == 3
    lo, hi = fold.pressure_limits()
    rng = np.random.default_rng(2)
    script = []
    for k in range(60):
        u = lo + (hi - lo) * (0.5 + 0.3 * np.sin(0.1 * k + np.arange(n)))
        r = fold.raw(u, payload=0.05)
        s = {}
        for i in (1, 2, 3):
            s[f"s{i}.alpha"], s[f"s{i}.beta"] = _bend(r, i)
        if k % 5 == 3:
            del s["s2.alpha"]
        script.append((Measurement(t=k * DT, pressures=u + rng.normal(0, 500, n), sensors=s), u))
    script.append((Measurement(t=60 * DT, pressures=None, sensors={}), None))
    for y, u in script:
        e1, e2 = py.make_step(y, u), cc.make_step(y, u)
        np.testing.assert_allclose(e2.pressures, e1.pressures, rtol=0, atol=1e-9 * 1e5)
        assert abs(e2.payload - e1.payload) < 1e-9 and abs(e2.payload_std - e1.payload_std) < 1e-9
        assert e2.extra["nis"] == pytest.approx(e1.extra["nis"], rel=1e-9, nan_ok=True)
    assert cc.counters["updates"] == py.stats.updates == 60 and py.stats.used["imu"] == 60


def test_single_layout_tree_keeps_the_scalar_api(tmp_path):
    from softctl.control.mpc import MPCSettings
    from softctl.export import export_c
    from softctl.models import get_model

    tree = export_c(get_model("extensa"), tmp_path / "c", MPCSettings(dt=DT, horizon=4))
    cfg = (tree.path / "softctl_ekf_config.h").read_text()
    assert "#define SOFTCTL_EKF_GENERAL 0" in cfg and "#define SOFTCTL_EKF_NPAR 0" in cfg
    assert "the single layout (length, alpha, beta)" in (tree.path / "softctl_ekf.h").read_text()


C_USER = r'''
#include <stdio.h>
#include <stddef.h>
#include <string.h>
#include "softctl_ekf.h"
''' + ALLOC_COUNTER + r'''static softctl_ekf e;
int main(void) {
    softctl_real p[SOFTCTL_EKF_NP] = {0}, u[SOFTCTL_EKF_NP];
    softctl_ekf_meas y;
    softctl_ekf_estimate est;
    long before, k, c[6];
    int i, dz = 0;
    softctl_ekf_init(&e);
    before = count;
    for (k = 0; k < 200; k++) {
        for (i = 0; i < SOFTCTL_EKF_NP; i++) u[i] = 4e4;
        softctl_ekf_set_command(&e, u);
        memset(&y, 0, sizeof(y));
        y.pressures = p;
        y.has_length[SOFTCTL_EKF_SENSOR_S1_LENGTH] = 1;
        y.length[SOFTCTL_EKF_SENSOR_S1_LENGTH] = 0.27;
        y.has_length[SOFTCTL_EKF_SENSOR_S2_LENGTH] = k % 2;
        y.length[SOFTCTL_EKF_SENSOR_S2_LENGTH] = k == 5 ? 2.0 : 0.27;
        softctl_ekf_step(&e, &y, &est);
        if (k == 3) dz = est.dim_valid;
        for (i = 0; i < SOFTCTL_EKF_NP; i++) p[i] = 0.8 * p[i] + 0.2 * u[i];
    }
    softctl_ekf_counters(&e, c);
    printf("%ld %d %ld %g\n", count - before, dz, c[3], (double)est.payload);
    return 0;
}
'''


def test_cli_export_of_a_chain_with_the_ekf_builds_and_runs(tmp_path):
    out = tmp_path / "ctree"
    r = subprocess.run([sys.executable, "-m", "softctl.cli.main", "export", "c", "chain", "--chain", TWO, "--ekf",
                        "--horizon", "4", "--rate", "100", "--out", str(out), "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["ekf"] is True and info["channels"] == 12 and "softctl_ekf.c" in info["files"]
    hdr = (out / "softctl_ekf.h").read_text()
    assert "length[1], has_length[1]: s2.length (m)" in hdr and "no parameter states" in hdr
    assert "#define SOFTCTL_EKF_GENERAL 1" in (out / "softctl_ekf_config.h").read_text()
    assert "sensors pressures, s1.length, s2.length." in (out / "README.md").read_text()
    r = subprocess.run(["make", "-j2", "libsoftctl.a", "loop_example", "bench_step"], cwd=out,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "warning" not in r.stderr, r.stderr[-2000:]
    b = subprocess.run(["./bench_step", "50"], cwd=out, capture_output=True, text=True, timeout=60)
    assert b.returncode == 0 and "ekf step: median" in b.stdout, b.stdout + b.stderr
    lp = subprocess.run(["./loop_example", "0.2"], cwd=out, capture_output=True, text=True, timeout=60)
    assert lp.returncode == 0 and "steps 20 at 100 Hz" in lp.stdout, lp.stdout + lp.stderr
    # user code on the general API, by the generated index defines: no heap in the steps; the
    # out-of-range encoder value at step 5 rejected; pressures (12) and both lengths valid at step 3 (the
    # gate may drop the fixed 0.27 m lengths, which disagree with the rising pressures: dim_valid counts
    # them before it)
    (out / "user.c").write_text(C_USER)
    r = subprocess.run([find_compiler(), "-O2", "-Wall", "-I.", "-Idaqp/include", "user.c", "libsoftctl.a", "-lm",
                        "-o", "user"], cwd=out, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    res = subprocess.run(["./user"], cwd=out, capture_output=True, text=True, timeout=60)
    during, dz, rej_len, payload = res.stdout.split()
    assert int(during) == 0 and int(dz) == 12 + 2 and int(rej_len) == 1
    assert math.isfinite(float(payload)) and float(payload) >= 0


def test_export_refuses_an_ekf_it_cannot_write(two, tmp_path):
    from softctl.control.mpc import MPCSettings, RTIController
    from softctl.errors import ParameterError
    from softctl.export import write_tree

    ctl = RTIController(two, MPCSettings(dt=DT, horizon=4, qp_solver="daqp", compile=False))
    with pytest.raises(ParameterError, match="lean path"):
        write_tree(ctl, tmp_path / "a", ekf=PayloadEKF(two, CFG, backend="filterpy"))
    assert not any((tmp_path / "a").iterdir())                 # refused before anything is written
