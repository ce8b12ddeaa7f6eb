"""The generated C step against the Python step: the 500-step reference run, the simulated
rig, single precision, pins, the payload EKF step, no heap allocation in the step, the
Makefile and loop example, ``softctl export c``.

Needs a C compiler (gcc is on every CI machine); without one the tests skip, saying so.
"""
import ctypes
import json
import math
import shutil
import subprocess
import sys

import numpy as np
import pytest

from _c_alloc import ALLOC_COUNTER

from softctl._codegen import find_compiler
from softctl.control.mpc import MPCSettings, RTIController
from softctl.control.trajectory import builtin
from softctl.errors import ParameterError
from softctl.interfaces import Estimate, Measurement
from softctl.models import get_model

pytestmark = pytest.mark.skipif(find_compiler() is None,
                                reason="no C compiler ($CC, gcc, cc or clang): the C backend cannot be built")

DT = 0.02
REF = dict(dt=DT, horizon=20, tau=0.1, rate_max=20e3, w_tip=1e4, w_rate=1e-10, qp_solver="daqp")


@pytest.fixture(scope="module")
def arm():
    return get_model("extensa")


@pytest.fixture(scope="module")
def figure8(arm):
    return builtin("figure8", arm, duration=500 * DT, dt=DT, period=500 * DT)


def lockstep(py, cc, plant_step, x0, steps, t_dt=DT, sensors=None, payload=0.0):
    """Both controllers get the same estimate each step; the plant follows the Python one."""
    x = x0.copy()
    du, up, uc, info = [], [], [], []
    for k in range(steps):
        e = Estimate(t=k * t_dt, pressures=x, payload=payload,
                     sensors=sensors(x) if sensors else {})
        u1 = py.make_step(e)
        u2 = cc.make_step(e)
        du.append(np.max(np.abs(u1 - u2)))
        up.append(u1)
        uc.append(u2)
        info.append((py.info["fallback"], cc.info["fallback"], py.info["soft_qp"], cc.info["soft_qp"]))
        x = plant_step(x, u1)
    return np.array(du), np.array(up), np.array(uc), info


def lag(a):
    return lambda x, u: a * x + (1 - a) * u


def tracking_rms(arm, traj, us, payload=0.0):
    a = math.exp(-DT / 0.1)
    x = np.zeros(arm.n_inputs)
    err = []
    for k, u in enumerate(us):
        x = a * x + (1 - a) * u
        tip = arm.raw(x, payload=payload)["tip"][0]
        err.append(np.linalg.norm(tip - traj.at((k + 1) * DT)[0]))
    return float(np.sqrt(np.mean(np.square(err))))


def test_c_step_matches_python_on_the_500_step_reference_run(arm, figure8):
    s = MPCSettings(**REF)
    py = RTIController(arm, s, reference=figure8)
    cc = RTIController(arm, s, reference=figure8, backend="c")
    du, up, uc, info = lockstep(py, cc, lag(math.exp(-DT / 0.1)), np.zeros(6), 500)
    # DAQP's primal tolerance is qp_tol on variables scaled by pscale (200 kPa): 0.2 Pa;
    # both solve the same QP from the same data, so they agree far inside it
    tol = s.qp_tol * cc.pscale
    assert du.max() <= tol, f"largest difference {du.max():.3g} Pa at step {int(du.argmax())}"
    assert all(a == b and c == d for a, b, c, d in info)
    # the same tracking error: each command sequence applied to the nominal plant
    r_py, r_c = tracking_rms(arm, figure8, up), tracking_rms(arm, figure8, uc)
    assert r_c == pytest.approx(r_py, rel=1e-6)
    # the C backend keeps the controller's public state in step
    assert np.allclose(cc.u_last, uc[-1]) and cc.steps == 500
    assert cc.info["backend"] == "c" and not cc.info["fallback"]


def test_c_step_matches_python_with_payload_sensors_and_soft_limits(arm):
    # a target beyond the length limit (soft QP active) with pose sensors (disturbance
    # estimate) and a 0.6 kg payload (the exact loaded model in the stage function)
    target = np.array([0.05, 0.02, 0.56])
    s = MPCSettings(**dict(REF, horizon=12))
    py = RTIController(arm, s)
    cc = RTIController(arm, s, backend="c")
    for c in (py, cc):
        c.set_target(target)
    wrong = get_model("extensa").__class__(arm.params.replace(rest_length=0.255))

    def sensors(x):
        r = wrong.raw(x, payload=0.6)
        return {"length": float(r["length"][0]), "alpha": float(r["alpha"][0]), "beta": float(r["beta"][0])}

    du, up, uc, info = lockstep(py, cc, lag(math.exp(-DT / 0.1)), np.zeros(6), 120, sensors=sensors,
                                payload=0.6)
    assert any(i[2] for i in info), "the soft-limit QP was never needed: the test lost its point"
    assert all(a == b and c == d for a, b, c, d in info)
    assert du.max() <= s.qp_tol * cc.pscale
    assert np.allclose(py.disturbance, cc.disturbance, atol=1e-9)
    assert np.linalg.norm(py.disturbance) > 1e-3          # the correction did something
    # the soft-limit QPs went the least-distance route, from the limit-free QP's factorisation
    routes = cc.qp_routes()
    assert routes["soft_least_distance"] == sum(i[3] for i in info) and routes["soft_daqp"] == 0, routes


def _target_pair(arm):
    """The settings and a Python and a C controller (horizon 12) with the same fixed target."""
    s = MPCSettings(**dict(REF, horizon=12))
    py, cc = RTIController(arm, s), RTIController(arm, s, backend="c")
    for c in (py, cc):
        c.set_target(np.array([0.05, 0.02, 0.40]))
    return s, py, cc


def test_c_step_matches_python_with_a_tip_tracker(arm):
    # a tip tracker on a plant heavier than the model (0.9 kg, the controller assumes 0.3):
    # the C step's tip-tracker correction is the Python one; the tracker wins over the pose
    s, py, cc = _target_pair(arm)

    def sensors(x):
        tip = arm.raw(x, payload=0.9)["tip"][0]
        return {"x": tip[0], "y": tip[1], "z": tip[2], "length": 0.3}

    du, up, uc, info = lockstep(py, cc, lag(math.exp(-DT / 0.1)), np.zeros(6), 80, sensors=sensors,
                                payload=0.3)
    assert du.max() <= s.qp_tol * cc.pscale
    assert np.allclose(py.disturbance, cc.disturbance, atol=1e-9)
    x = np.zeros(6)
    a = math.exp(-DT / 0.1)
    for u in up:
        x = a * x + (1 - a) * u
    # offset-free: the heavier true tip reaches the target although the model's is off
    err = np.linalg.norm(arm.raw(x, payload=0.9)["tip"][0] - [0.05, 0.02, 0.40])
    assert np.linalg.norm(py.disturbance) > 1e-3 and err < 0.05 * np.linalg.norm(py.disturbance)


def test_c_step_matches_python_through_glitching_and_missing_sensor_values(arm):
    # the offset-free correction's plausibility rule in both backends: a tracker on a plant
    # heavier than the model that jumps to 1e30 m, reads NaN and inf, a length encoder that
    # jumps to 1e30 m; every step the same command, disturbance, verdict and count
    s, py, cc = _target_pair(arm)
    bad = {30: {"x": 1e30, "y": 0.0, "z": 0.0}, 31: {"x": math.nan, "y": 0.0, "z": 0.4},
           32: {"x": 0.0, "y": math.inf, "z": 0.4}, 33: {"length": 1e30}, 34: {"x": 0.0, "y": 0.0, "z": -1e30},
           35: {"length": math.nan}}
    a = math.exp(-DT / 0.1)
    x = np.zeros(6)
    for k in range(90):
        tip = arm.raw(x, payload=0.9)["tip"][0]
        e = Estimate(t=k * DT, pressures=x, payload=0.3,
                     sensors=bad.get(k, {"x": tip[0], "y": tip[1], "z": tip[2]}))
        u1, u2 = py.make_step(e), cc.make_step(e)
        assert np.max(np.abs(u1 - u2)) <= s.qp_tol * cc.pscale, k
        assert np.allclose(py.disturbance, cc.disturbance, atol=1e-9), k
        for key in ("fallback", "disturbance_rejected", "disturbance_rejects"):
            assert py.info[key] == cc.info[key], (k, key)
        i1, i2 = py.info["disturbance_innovation_m"], cc.info["disturbance_innovation_m"]
        assert (i1 is None and i2 is None) or i1 == pytest.approx(i2, rel=1e-9, abs=1e-12), k
        assert not py.info["fallback"], k
        x = a * x + (1 - a) * u1
    assert py.disturbance_rejects == cc.disturbance_rejects == 3         # 30, 33, 34; NaN/inf are no reading
    assert np.linalg.norm(py.disturbance) > 1e-3                         # and the correction works on


def test_c_step_matches_python_on_the_simulated_rig(arm):
    from softctl.control.tracking import run_tracking

    traj = builtin("figure8", arm, duration=4.0, dt=DT, period=4.0)
    s = MPCSettings(dt=DT, horizon=20, tau=0.1, dead_time=0.01, rate_max=1e6 * DT, qp_solver="daqp")
    res = {}
    for backend in ("python", "c"):
        ctl = RTIController(arm, s, backend=backend)
        res[backend] = run_tracking(arm, traj, mpc=ctl, sensors=["sim-length", "sim-imu"], rate=1 / DT,
                                    settings=s)
    a, b = res["python"], res["c"]
    # the rig is deterministic (seeded noise): the same commands give the same run
    assert np.max(np.abs(a.commands - b.commands)) <= s.qp_tol * 2e5
    assert b.summary()["rms_tip_error_m"] == pytest.approx(a.summary()["rms_tip_error_m"], rel=1e-6)
    assert b.fallbacks == a.fallbacks == 0 and b.constraint_violations == 0


def test_c_unconstrained_shortcut_and_daqp_agree_with_python_across_active_rows(arm):
    # From rest to a far target under a tight rate bound: the first steps saturate the
    # rate rows and knot 0's bound (the C step's own unconstrained minimiser is rejected
    # and DAQP solves with active rows), then the arm settles and no row is active (the
    # minimiser is accepted without DAQP). Both branches must give Python's commands.
    target = np.array([0.06, -0.03, 0.34])
    s = MPCSettings(**dict(REF, horizon=12, rate_max=4e3, knots=(0, 1, 3, 6, 11)))
    py = RTIController(arm, s)
    cc = RTIController(arm, s, backend="c")
    for c in (py, cc):
        c.set_target(target)
    x = np.zeros(6)
    a = math.exp(-DT / 0.1)
    du, iters, active = [], [], []
    for k in range(150):
        e = Estimate(t=k * DT, pressures=x, payload=0.0)
        u1, u2 = py.make_step(e), cc.make_step(e)
        du.append(np.max(np.abs(u1 - u2)))
        iters.append((py.info["qp_iterations"], cc.info["qp_iterations"]))
        active.append(bool(np.any(py.qp_free.lam != 0)))
        x = a * x + (1 - a) * u1
    du = np.array(du)
    assert du.max() <= s.qp_tol * cc.pscale, f"largest difference {du.max():.3g} Pa at step {int(du.argmax())}"
    # both branches ran: steps with active rows (DAQP iterates) and steps without (one iteration)
    assert sum(active) >= 5 and len(active) - sum(active) >= 20, (sum(active), len(active))
    # with active rows both ran DAQP from the same warm start; without, the C step took the
    # minimiser (one iteration) where Python's warm-started DAQP may first drop rows
    for (ip, ic), act in zip(iters, active):
        assert ic == (ip if act else 1)
    # the steps with active rows went the least-distance route (the minimiser's own
    # factorisation), none to DAQP's own set-up
    routes = cc.qp_routes()
    assert routes["least_distance"] == sum(active) and routes["daqp"] == 0, routes
    assert routes["minimiser"] == len(active) - sum(active), routes
    with pytest.raises(ParameterError, match="backend is 'python'"):
        py.qp_routes()


def test_single_precision_c_step_tracks_like_double(arm, figure8):
    s = MPCSettings(**REF)
    py = RTIController(arm, s, reference=figure8)
    cc = RTIController(arm, s, reference=figure8, backend="c", c_options={"precision": "single"})
    du, up, uc, info = lockstep(py, cc, lag(math.exp(-DT / 0.1)), np.zeros(6), 200)
    r_py, r_c = tracking_rms(arm, figure8, up), tracking_rms(arm, figure8, uc)
    print("single precision: median/max |du| Pa", np.median(du), du.max(), "rms", r_py, r_c)
    # float has ~7 digits, and the Gauss-Newton Hessian's condition number takes ~3 of
    # them: the commands agree to ~0.1 % of the 300 kPa pressure span
    assert np.median(du) < 300.0 and du.max() < 1000.0
    assert r_c == pytest.approx(r_py, rel=0.01)


def test_pinned_channel_in_c_as_in_python():
    m = get_model("manipulator")
    lo, hi = m.pressure_limits()
    rate = 0.1 * float(np.max(hi - lo))
    traj = builtin("figure8", m, duration=2.0, dt=DT, period=2.0)
    s = MPCSettings(dt=DT, horizon=10, rate_max=rate, qp_solver="daqp")
    py = RTIController(m, s, reference=traj)
    cc = RTIController(m, s, reference=traj, backend="c")
    grip = m.n_inputs - 1
    for c in (py, cc):
        c.pin_channel(grip, float(hi[grip]))
    x0 = np.clip(np.zeros(m.n_inputs), lo, hi)
    du, up, uc, _ = lockstep(py, cc, lag(math.exp(-DT / 0.1)), x0, 40)
    assert du.max() <= s.qp_tol * cc.pscale
    assert uc[-1, grip] == pytest.approx(hi[grip])          # ramped to the pin and held
    # a pin is a pair of equal bounds: DAQP holds it as an equality on the least-distance form
    assert cc.qp_routes()["least_distance"] == 40 and cc.qp_routes()["daqp"] == 0
    assert np.all(np.abs(np.diff(uc[:, grip])) <= rate + 1e-6)


def test_c_backend_refuses_what_it_cannot_do(arm):
    from softctl.errors import ParameterError

    with pytest.raises(ParameterError, match="osqp"):
        RTIController(arm, MPCSettings(horizon=4, qp_solver="osqp"), backend="c")
    with pytest.raises(ParameterError, match="deadline"):
        RTIController(arm, MPCSettings(horizon=4, deadline_s=0.01), backend="c")
    with pytest.raises(ParameterError, match="backend"):
        RTIController(arm, MPCSettings(horizon=4), backend="fortran")
    cc = RTIController(arm, MPCSettings(horizon=4), backend="c")
    cc.set_target([0, 0, 0.3])
    from softctl.errors import InputError

    with pytest.raises(InputError, match="NaN"):
        cc.make_step(Estimate(t=0.0, pressures=np.full(6, np.nan)))


@pytest.fixture(scope="module")
def exported(arm, tmp_path_factory):
    from softctl.export import export_c

    out = tmp_path_factory.mktemp("c_extensa")
    tree = export_c(arm, out, dt=DT, horizon=20)
    return tree


def test_c_ekf_step_matches_python_payload_ekf(arm, exported):
    from softctl.estimation.ekf import EKFConfig, PayloadEKF
    from softctl.export.build import build_library, load_library
    from softctl.export.ekf_binding import CPayloadEKF

    lib = load_library(build_library(exported))
    cekf = CPayloadEKF(lib, 6)
    pek = PayloadEKF(arm, EKFConfig(dt=DT, tau=0.1), compile=False)
    rng = np.random.default_rng(3)
    a = math.exp(-DT / 0.1)
    x = np.zeros(6)
    m_true = 0.8
    worst = 0.0
    for k in range(300):
        u = np.clip(6e4 * np.sin(0.05 * k + np.arange(6)) + 4e4, -1e5, 2e5)
        x = a * x + (1 - a) * u
        r = arm.raw(x, payload=m_true)
        meas = x + rng.normal(0, 500, 6)
        if k == 40:
            meas[2] = np.nan                      # a rejected pressure value
        sens = {"length": float(r["length"][0]) + rng.normal(0, 5e-4)}
        if k % 3 == 0:
            sens.update(alpha=float(r["alpha"][0]), beta=float(r["beta"][0]))
        y = Measurement(t=k * DT, pressures=meas, sensors=sens)
        e1 = pek.make_step(y, u)
        e2 = cekf.make_step(y, u)
        worst = max(worst, np.max(np.abs(e1.pressures - e2.pressures)) / 1e5,
                    abs(e1.payload - e2.payload), abs(e1.payload_std - e2.payload_std))
    assert worst < 1e-9
    assert abs(e2.payload - m_true) < 0.1                   # and it estimates the payload


def test_makefile_loop_example_and_no_heap_in_the_step(exported, tmp_path):
    tree = exported.path
    work = tmp_path / "tree"
    shutil.copytree(tree, work)
    r = subprocess.run(["make", "-j2", "libsoftctl.a", "loop_example", "bench_step"], cwd=work,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    out = subprocess.run(["./loop_example", "0.3", "--rate", "1000"], cwd=work, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "deadline misses" in out.stdout
    assert "steps 300 at 1000 Hz" in out.stdout
    # a harness that interposes malloc/calloc/realloc and counts the calls made during
    # the steps (after init): the step must make none
    (work / "alloc_check.c").write_text(r'''
#include <stdio.h>
#include <stddef.h>
#include "softctl_mpc.h"
#include "softctl_ekf.h"
''' + ALLOC_COUNTER + r'''static softctl_mpc m; static softctl_ekf e;
int main(void) {
    softctl_real x[SOFTCTL_NX] = {0}, ref[SOFTCTL_N * 3], u[SOFTCTL_NX];
    long before, k; int i;
    if (softctl_mpc_init(&m, NULL)) return 2;
    softctl_ekf_init(&e);
    before = count;
    for (k = 0; k < 400; k++) {
        softctl_ekf_meas y = {x, 1, 0, 0.3, 0, 0}; softctl_ekf_estimate est;
        for (i = 0; i < SOFTCTL_N; i++) { ref[3*i] = 0.1 * (k % 50 < 25); ref[3*i+1] = 0.0; ref[3*i+2] = 0.40; }
        softctl_ekf_step(&e, &y, &est);
        softctl_mpc_step(&m, x, 0.0, ref, NULL, u, NULL);
        softctl_ekf_set_command(&e, u);
        for (i = 0; i < SOFTCTL_NX; i++) x[i] = 0.8 * x[i] + 0.2 * u[i];
    }
    printf("%ld %ld\n", before, count - before);
    return 0;
}
''')
    cc = find_compiler()
    r = subprocess.run([cc, "-O2", "-I.", "-Idaqp/include", "alloc_check.c", "libsoftctl.a", "-lm", "-o",
                        "alloc_check"], cwd=work, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    out = subprocess.run(["./alloc_check"], cwd=work, capture_output=True, text=True, timeout=60)
    before, during = map(int, out.stdout.split())
    assert before > 0          # the harness does see DAQP's set-up allocations
    assert during == 0


def test_cached_library_is_checked_before_loading(exported, tmp_path, monkeypatch):
    import os

    from softctl.export.build import CompileError, build_library, load_library

    monkeypatch.setenv("SOFTCTL_CACHE", str(tmp_path / "cache"))
    lib = build_library(exported)
    assert (os.stat(lib.parent).st_mode & 0o777) == 0o700
    load_library(lib)                                 # as built: loads
    data = lib.read_bytes()
    lib.write_bytes(data + b"\0")                    # changed after the build
    with pytest.raises(CompileError, match="checks"):
        load_library(lib)
    assert build_library(exported) == lib             # rebuilt over it, and verified again
    load_library(lib)
    os.chmod(lib.parent, 0o777)                       # our cache opened to others: made private again
    load_library(lib)
    assert (os.stat(lib.parent).st_mode & 0o777) == 0o700
    os.chmod(lib, 0o777)                              # a library others could have rewritten
    with pytest.raises(CompileError, match="checks"):
        load_library(lib)


def test_library_is_built_for_this_processor_and_keyed_by_it(exported, tmp_path, monkeypatch):
    import os

    from softctl._codegen import find_compiler
    from softctl.export import build
    from softctl.export.build import NATIVE, CompileError, build_library, load_library, native_target

    monkeypatch.setenv("SOFTCTL_CACHE", str(tmp_path / "cache"))
    cc = find_compiler()
    target = native_target(cc)
    if target is None:                    # e.g. clang on arm64 before it knew -march=native
        pytest.skip(f"{cc} does not resolve {NATIVE}")
    assert "native" not in target, target          # resolved to this processor's name
    lib = build_library(exported)
    # another processor (a cache shared over a network home): another library, not this one
    monkeypatch.setattr(build, "native_target", lambda c, flags=(NATIVE,): target.replace("-m", "-mno-", 1))
    assert build_library(exported) != lib
    # a compiler that refuses the flag: the library is built without it
    fake = tmp_path / "cc-no-native"
    fake.write_text(f'#!/bin/sh\nfor a in "$@"; do [ "$a" = "{NATIVE}" ] && exit 1; done\nexec {cc} "$@"\n')
    os.chmod(fake, 0o755)
    monkeypatch.undo()
    monkeypatch.setenv("SOFTCTL_CACHE", str(tmp_path / "cache"))
    assert native_target(str(fake)) is None
    other = build_library(exported, compiler=str(fake))
    assert other != lib and other.exists()
    # one that resolves it but cannot build the step with it: built again without
    half = tmp_path / "cc-half-native"
    half.write_text(f'#!/bin/sh\nn=0; m=0\nfor a in "$@"; do [ "$a" = "{NATIVE}" ] && n=1; '
                    f'case "$a" in *softctl_mpc.c) m=1;; esac; done\n'
                    f'[ $n = 1 ] && [ $m = 1 ] && exit 1\nexec {cc} "$@"\n')
    os.chmod(half, 0o755)
    assert native_target(str(half)) is not None
    load_library(build_library(exported, compiler=str(half)))
    # a processor-dependent flag the compiler does not resolve is refused, not keyed blindly
    with pytest.raises(CompileError, match="does not resolve"):
        build_library(exported, compiler=str(fake), cflags=("-O2", NATIVE))


def test_tree_sources_compile_in_parallel_and_a_failure_stops_the_build(exported, tmp_path, monkeypatch):
    import os

    from softctl._codegen import find_compiler
    from softctl.export.build import CompileError, build_library, load_library

    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one core: the sources compile one after another")
    monkeypatch.setenv("SOFTCTL_CACHE", str(tmp_path / "cache"))
    cc = find_compiler()
    marks = tmp_path / "marks"
    marks.mkdir()
    # each compile says it started, and the first waits (at most 10 s) for a second to start:
    # an overlap mark is written only by a compile that saw another running beside it
    fake = tmp_path / "cc-rendezvous"
    fake.write_text(f'#!/bin/sh\nd={marks}\ntouch "$d/start.$$"\ni=0\n'
                    f'while [ $(ls "$d" | grep -c "^start") -lt 2 ] && [ $i -lt 200 ]; do sleep 0.05; i=$((i+1)); done\n'
                    f'[ $(ls "$d" | grep -c "^start") -ge 2 ] && touch "$d/overlap.$$"\n'
                    f'exec {cc} "$@"\n')
    os.chmod(fake, 0o755)
    lib = build_library(exported, compiler=str(fake), cflags=("-O0",))
    load_library(lib)
    starts = list(marks.glob("start.*"))
    assert len(starts) == len(exported.sources) + 1          # every source, then the link
    assert list(marks.glob("overlap.*")), "no two compiles ran at the same time"
    # a compiler that fails on the model's code (the largest source, so compiled first):
    # CompileError naming it, no library linked, and no compile starts after the failure
    libs = sorted((tmp_path / "cache" / "c").glob("*.so"))
    bad = tmp_path / "cc-no-model"
    bad.write_text(f'#!/bin/sh\nfor a in "$@"; do case "$a" in *softctl_model.c) echo "model refused" >&2; exit 1;; esac; done\n'
                   f'echo "$@" >> {tmp_path}/bad.log\nexec {cc} "$@"\n')
    os.chmod(bad, 0o755)
    with pytest.raises(CompileError, match="compiling softctl_model.c failed: model refused"):
        build_library(exported, compiler=str(bad), cflags=("-O1",))
    assert sorted((tmp_path / "cache" / "c").glob("*.so")) == libs
    others = (tmp_path / "bad.log").read_text().splitlines() if (tmp_path / "bad.log").exists() else []
    assert len(others) < len(exported.sources) - 1, others


def test_cli_export_c(tmp_path):
    out = tmp_path / "ctree"
    r = subprocess.run([sys.executable, "-m", "softctl.cli.main", "export", "c", "extensa", "--horizon", "10",
                        "--knots", "0,1,2,4,9", "--rate", "100", "--out", str(out), "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["horizon"] == 10 and info["knots"] == [0, 1, 2, 4, 9] and info["ekf"] is True
    cfg = (out / "softctl_mpc_config.h").read_text()
    assert "#define SOFTCTL_N 10" in cfg and "#define SOFTCTL_K 5" in cfg
    assert "softctl_dt = 0.01;" in (out / "softctl_mpc_data.c").read_text()
    assert (out / "daqp" / "LICENSE").read_text().startswith("MIT License")
    bad = subprocess.run([sys.executable, "-m", "softctl.cli.main", "export", "c", "extensa", "--knots", "1,5",
                          "--out", str(tmp_path / "x")], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.startswith("softctl: error:") and "knots" in bad.stderr
