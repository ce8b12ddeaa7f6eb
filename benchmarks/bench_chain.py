"""Chain pose and Jacobian: 3 segments under gravity, per call and batched, against peers in the same run.

Chains (softctl.models.chain): ``3 x extensa`` (18 pressures, base horizontal, 0.5 kg at the tip)
and ``mixed`` (extensa + foldable + module, 13 pressures, hanging, 0.2 kg). Every figure solves
the same equilibrium (3 loads per segment, residual ``w - W(pose(w))``) to machine precision:

* ``casadi vm`` / ``casadi C``: the model's CasADi function (Newton unrolled, 6 steps) giving
  the tip and its exact Jacobian d tip / d p (3 x n); SX virtual machine, and compiled C
  (softctl._codegen, when a C compiler is found), called on preallocated buffers;
* ``numpy``: the model's numpy side (Newton with dual-number Jacobians), tip only;
* peer ``scipy root``: the same residual (the chain's own numpy kinematics) solved per sample
  by MINPACK ``hybr`` (finite-difference Jacobian of the 3 S unknowns, xtol 1e-13), tip only;
  ``scipy root + FD``: its tip Jacobian by central differences (2 n more solves);
* batched: numpy on a batch, the CasADi function mapped over the batch (2 threads), and the
  scipy peer in a loop (fewer samples, rate per sample).

A single ExtenSA module with the exact eq. 19 payload (tip + Jacobian, CasADi) is printed for scale.

RTI step (``--rti-steps``, 0 skips it): the whole ``RTIController.make_step`` (linearisation
of the chain's equilibrium at every horizon stage, condensing, DAQP with the soft limits of
every segment, the command clip) on the 18-pressure chain, and, in the same run with the same
settings (dt 20 ms, horizon 20, the default 7 knots, tau 0.1 s, rate bound 20 kPa/step,
compiled stage function), on the single ExtenSA module (6 pressures, eq. 19 payload 0.5 kg),
both with the Python dense path and the generated C step (``backend="c"``). Each runs closed
loop on its own nominal pressure lag, tracking its model's built-in ``circle`` (a pose-space
circle for the single module, a pressure-space Lissajous for the chain: the problems differ
in size, not in settings); per-step median and 95th percentile after 20 warm-up steps.
Target: the chain's median <= 1 ms on a quiet machine.

Medians of repeated runs; figures from a loaded machine are indicative only.

    python benchmarks/bench_chain.py [--repeat 7] [--batch 2000] [--rti-steps 300]
"""
from __future__ import annotations

import argparse
import os
import time

# one BLAS thread for every line (as bench_mpc.py): the matrices are small (the chain's RTI
# condensing is 126 x 60), and on a shared 2-core machine OpenBLAS's worker threads only wait
# for each other -- with them the Python RTI step on the chain takes ~10x longer (set before
# numpy is imported)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def median_time(fn, repeat, inner=1):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        times.append((time.perf_counter() - t0) / inner)
    return float(np.median(times))


def chains():
    from softctl.models.chain import Chain, ChainParams, Segment
    from softctl.models.foldable import FoldableParams

    ext = Chain(ChainParams(segments=(Segment("extensa"),) * 3, orientation="horizontal"))
    mixed = Chain(ChainParams(segments=(Segment("extensa"), Segment("foldable", FoldableParams(n_slices=8)),
                                        Segment("module")), orientation="hanging"))
    return [("3 x extensa", ext, 0.5), ("mixed", mixed, 0.2)]


def tip_and_jacobian(model, **options):
    """CasADi function p, payload -> (tip, d tip / d p)."""
    import casadi as ca

    f = model.casadi_function(["tip"], **options)
    P, m = ca.SX.sym("p", model.n_inputs), ca.SX.sym("m")
    tip = f(P, m)
    return ca.Function("tip_jac", [P, m], [tip, ca.densify(ca.jacobian(tip, P))])


def scipy_peer(model, payload):
    """Solve the chain's load equations with scipy root per sample (the peer)."""
    from scipy.optimize import root

    from softctl.backend import NUMPY
    from softctl.models.chain.equilibrium import _forward, _split_pressures

    pv = model.params.view()
    n = 3 * len(pv.segments)

    def solve(p):
        groups = _split_pressures(list(p), pv)

        def resid(w):
            return np.asarray(w) - np.asarray(_forward(NUMPY, pv, groups, list(w), payload).loads, float)

        w0 = np.asarray(_forward(NUMPY, pv, groups, [0.0] * n, payload).loads, float)
        sol = root(resid, w0, method="hybr", options={"xtol": 1e-13})
        return np.asarray(_forward(NUMPY, pv, groups, list(sol.x), payload).tip, float)

    def with_jacobian(p):
        h = 1e-3 * np.maximum(np.abs(p), 1e3)
        cols = [(solve(p + h[i] * e) - solve(p - h[i] * e)) / (2 * h[i]) for i, e in enumerate(np.eye(len(p)))]
        return solve(p), np.stack(cols, axis=1)

    return solve, with_jacobian


def rti_step_times(model, payload, steps, backend):
    """Per-step times (s) of the RTI controller on ``model``'s nominal lag, tracking its circle;
    also the fraction of steps that needed the soft-limit QP and the fallbacks."""
    import math

    from softctl.control.mpc import MPCSettings, RTIController
    from softctl.control.trajectory import builtin
    from softctl.interfaces import Estimate

    dt = 0.02
    s = MPCSettings(dt=dt, horizon=20, tau=0.1, rate_max=20e3, qp_solver="daqp")
    traj = builtin("circle", model, duration=steps * dt, dt=dt, period=4.0)
    ctl = RTIController(model, s, reference=traj, backend=backend)
    a = math.exp(-dt / 0.1)
    x = np.clip(np.zeros(model.n_inputs), *model.pressure_limits())
    times, soft, fallbacks = [], 0, 0
    for k in range(steps + 20):
        t0 = time.perf_counter()
        u = ctl.make_step(Estimate(t=k * dt, pressures=x, payload=payload))
        el = time.perf_counter() - t0
        x = a * x + (1 - a) * u
        if k >= 20:
            times.append(el)
            soft += bool(ctl.info.get("soft_qp"))
            fallbacks += bool(ctl.info.get("fallback"))
    return np.array(times), soft / steps, fallbacks, ctl


def rti_section(steps):
    from softctl._codegen import find_compiler
    from softctl.models.chain import Chain, ChainParams, Segment
    from softctl.models.extensa import BellowsArm

    print(f"\nRTI step (whole make_step), same settings, closed loop, {steps} steps after 20 warm-up:")
    cases = [("single extensa, 6 p, 0.5 kg", BellowsArm(), 0.5),
             ("3 x extensa horizontal, 18 p, 0.5 kg",
              Chain(ChainParams(segments=(Segment("extensa"),) * 3, orientation="horizontal", payload=0.5)), 0.5)]
    backends = ["python"] + (["c"] if find_compiler() else [])
    for name, model, payload in cases:
        for backend in backends:
            t, soft, fb, ctl = rti_step_times(model, payload, steps, backend)
            print(f"  {name:<38} {backend:<6} median {np.median(t) * 1e3:7.3f} ms   p95 "
                  f"{np.percentile(t, 95) * 1e3:7.3f} ms   ({ctl.K * ctl.n} knot variables, "
                  f"{len(ctl.pred.soft_limits)} soft limits, soft QP {soft:4.0%} of steps, {fb} fallbacks)")
    if len(backends) == 1:
        print("  (no C compiler: the C step was not measured)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--batch", type=int, default=2000)
    ap.add_argument("--rti-steps", type=int, default=300)
    a = ap.parse_args()
    from softctl._codegen import FastFunction
    from softctl.models.extensa import BellowsArm

    rng = np.random.default_rng(0)
    print(f"median of {a.repeat} runs; same equilibrium, machine precision, in every line; "
          f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}")
    arm = BellowsArm()
    f1 = tip_and_jacobian(arm, payload_model="exact")
    p1 = rng.uniform(-50e3, 150e3, 6)
    ff1 = FastFunction(f1)
    ff1.inputs[0][:] = p1
    ff1.inputs[1][:] = 0.9
    t_vm = median_time(lambda: f1(p1, 0.9), a.repeat, 200)
    t_c = median_time(ff1, a.repeat, 2000)
    print(f"single extensa (6 p, eq. 19 payload)  tip + Jacobian per call: casadi vm {t_vm * 1e6:8.1f} us   "
          f"casadi C {t_c * 1e6:8.2f} us{'' if ff1.compiled else ' (no C compiler: vm)'}")

    for name, model, payload in chains():
        n = model.n_inputs
        lo, hi = model.pressure_limits()
        P = lo + (hi - lo) * rng.uniform(0.2, 0.8, (a.batch, n))
        p = P[0]
        fj = tip_and_jacobian(model)
        fast = FastFunction(fj)
        fast.inputs[0][:] = p
        fast.inputs[1][:] = payload
        tip, jac = fj(p, payload)
        solve, solve_jac = scipy_peer(model, payload)
        tip_peer, jac_peer = solve_jac(p)
        ref = model.raw(p, payload=payload)["tip"][0]
        print(f"\n{name} ({n} pressures, {len(model.params.segments)} segments): agreement, m: "
              f"casadi-numpy {np.max(np.abs(np.asarray(tip).ravel() - ref)):.1e}, "
              f"scipy-numpy {np.max(np.abs(tip_peer - ref)):.1e}; Jacobian casadi vs scipy FD "
              f"{np.max(np.abs(np.asarray(jac) - jac_peer)) / np.abs(jac_peer).max():.1e} (relative)")
        t_vm = median_time(lambda: fj(p, payload), a.repeat, 20)
        t_c = median_time(fast, a.repeat, 200)
        t_np = median_time(lambda: model.raw(p, payload=payload), a.repeat, 3)
        t_sp = median_time(lambda: solve(p), a.repeat, 3)
        t_spj = median_time(lambda: solve_jac(p), 3, 1)
        print(f"  per call, tip + Jacobian:  casadi vm {t_vm * 1e6:9.1f} us   casadi C {t_c * 1e6:9.1f} us"
              f"{'' if fast.compiled else ' (vm)'}   | peer scipy root + FD {t_spj * 1e3:8.1f} ms "
              f"(ratio {t_spj / t_c:7.0f}x)")
        print(f"  per call, tip only:        numpy     {t_np * 1e6:9.1f} us                          "
              f"| peer scipy root      {t_sp * 1e3:8.2f} ms (ratio {t_sp / t_np:7.1f}x)")
        mapped = fj.map(a.batch, "thread", 2)
        Pt = P.T.copy()
        t_map = median_time(lambda: mapped(Pt, payload), a.repeat)
        t_nb = median_time(lambda: model.raw(P, payload=payload), a.repeat)
        k = max(10, a.batch // 100)
        t_loop = median_time(lambda: [solve(q) for q in P[:k]], 3) / k
        print(f"  batch {a.batch}: numpy tip {a.batch / t_nb:10.0f} /s   casadi map tip + J {a.batch / t_map:10.0f} /s"
              f"   | peer scipy root loop tip {1 / t_loop:8.0f} /s (ratio numpy / peer {t_loop * a.batch / t_nb:6.0f}x)")
    if a.rti_steps > 0:
        rti_section(a.rti_steps)


if __name__ == "__main__":
    main()
