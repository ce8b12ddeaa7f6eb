"""MPC benchmark: RTI (OSQP) vs full NMPC (IPOPT) vs do-mpc 5.x (IPOPT), same problem, same run.

Reference problem (issue "MPC"): ExtenSA defaults (6 bellows), horizon 20, dt = 0.02 s,
pressure time constant 0.1 s, rate bound 20 kPa per step, the 500-step figure-eight
inside the workspace (bending 20-60 deg, length 0.32-0.38 m; softctl.control.trajectory),
tip cost 1e4 per m^2, rate penalty 1e-10 per Pa^2, pressure bounds [-100, 200] kPa,
soft length/bending limits. Plant: the nominal model with the exact first-order lag
(closed form), starting at rest (all pressures 0), payload 0.

Per controller: per-step solve time (the controller's whole ``make_step``, wall clock:
median / p95 / p99 / max; for RTI also the thread CPU time, which excludes the time the
OS gives to other processes on a loaded machine) and the closed-loop RMS tip error over
all 500 steps and over steps 50..499 (after the start-up transient from rest).

Then the simulated rig (hidden per-bellows offsets of area, spring rate and rest length,
valve dead time, sensor noise): RTI MPC with length encoder + IMU (offset-free), RTI MPC
with pressures only, and the open-loop static inverse, on the same figure-eight.

Run:  .venv/bin/python benchmarks/bench_mpc.py [--steps 500] [--skip-dompc]
(do-mpc is in the ``bench`` extra: pip install -e '.[bench]').
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
import warnings

import numpy as np

from softctl.control.mpc import IpoptController, MPCSettings, RTIController
from softctl.control.trajectory import builtin
from softctl.interfaces import Estimate
from softctl.models import get_model

DT, N, TAU, RATE, W_TIP, W_RATE = 0.02, 20, 0.1, 20e3, 1e4, 1e-10


def stats_ms(x):
    x = np.asarray(x) * 1e3
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95)),
            "p99": float(np.percentile(x, 99)), "max": float(np.max(x))}


def closed_loop(step_fn, arm, traj, steps, payload=0.0):
    """Nominal plant: model + exact ZOH lag. ``step_fn(k, x) -> u``; returns errors, times."""
    a = math.exp(-DT / TAU)
    x = np.zeros(arm.n_inputs)
    f = arm.casadi_function(["tip"], payload_model="exact")
    err, wall, cpu, us = [], [], [], []
    for k in range(steps):
        c0, w0 = time.thread_time(), time.perf_counter()
        u = step_fn(k, x)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.thread_time() - c0)
        us.append(np.array(u, float).ravel())
        x = a * x + (1 - a) * np.asarray(u, float).ravel()
        tip = np.asarray(f(x, payload)).ravel()
        err.append(np.linalg.norm(tip - traj.at((k + 1) * DT)[0]))
    return np.array(err), np.array(wall), np.array(cpu), np.array(us)


def softctl_runner(cls, arm, traj, payload=0.0, **kw):
    s = MPCSettings(dt=DT, horizon=N, tau=TAU, rate_max=RATE, w_tip=W_TIP, w_rate=W_RATE, **kw)
    ctl = cls(arm, s, reference=traj)
    info = {"fallbacks": 0, "iters": []}

    def step(k, x):
        u = ctl.make_step(Estimate(t=k * DT, pressures=x, payload=payload))
        info["fallbacks"] += bool(ctl.info["fallback"])
        info["iters"].append(ctl.info["qp_iterations"])
        return u
    return step, info, ctl


def dompc_runner(arm, traj):
    """The same problem in do-mpc 5.x (discrete model, IPOPT, MA27-free default linear solver)."""
    warnings.filterwarnings("ignore")
    import casadi as ca
    import do_mpc

    n = arm.n_inputs
    a = math.exp(-DT / TAU)
    lo, hi = arm.pressure_limits()
    p = arm.params
    model = do_mpc.model.Model("discrete")
    x = model.set_variable("_x", "p", (n, 1))
    uprev = model.set_variable("_x", "uprev", (n, 1))
    u = model.set_variable("_u", "u", (n, 1))
    ref = model.set_variable("_tvp", "ref", (3, 1))
    # zero payload: the model's own "none" payload branch, as softctl's controllers use
    f = arm.casadi_function(["tip", "bend", "length"], payload_model="none")
    tip, bend, length = f(x, 0.0)
    model.set_rhs("p", a * x + (1 - a) * u)
    model.set_rhs("uprev", u)
    model.set_expression("cost", W_TIP * ca.sumsqr(tip - ref))
    model.set_expression("length", length)
    model.set_expression("bend_sq", ca.sumsqr(bend))
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = N
    mpc.settings.t_step = DT
    mpc.settings.store_full_solution = False
    mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes"}
    mpc.set_objective(lterm=model.aux["cost"], mterm=model.aux["cost"])
    # do-mpc's default rterm acts on the *scaled* inputs (u / scaling): scale the weight back
    mpc.set_rterm(u=W_RATE * 1e5 ** 2)
    mpc.bounds["lower", "_u", "u"] = lo
    mpc.bounds["upper", "_u", "u"] = hi
    mpc.scaling["_x", "p"] = 1e5
    mpc.scaling["_x", "uprev"] = 1e5
    mpc.scaling["_u", "u"] = 1e5
    mpc.set_nl_cons("rate_up", (u - uprev) / 1e5, ub=RATE / 1e5)
    mpc.set_nl_cons("rate_lo", (uprev - u) / 1e5, ub=RATE / 1e5)
    mpc.set_nl_cons("len_hi", model.aux["length"], ub=p.length_max, soft_constraint=True,
                    penalty_term_cons=1e3)
    mpc.set_nl_cons("len_lo", -model.aux["length"], ub=-p.length_min, soft_constraint=True,
                    penalty_term_cons=1e3)
    mpc.set_nl_cons("bend", model.aux["bend_sq"], ub=p.alpha_max ** 2, soft_constraint=True,
                    penalty_term_cons=1e3)
    tvp = mpc.get_tvp_template()

    def tvp_fun(t_now):
        for k in range(N + 1):
            tvp["_tvp", k, "ref"] = traj.at(float(np.ravel(t_now)[0]) + k * DT)[0]
        return tvp

    mpc.set_tvp_fun(tvp_fun)
    mpc.setup()
    state = {"u": np.zeros(n)}
    mpc.x0 = np.zeros(2 * n)
    mpc.u0 = np.zeros(n)
    mpc.set_initial_guess()
    info = {"fallbacks": 0, "iters": []}

    def step(k, xk):
        x0 = np.concatenate([xk, state["u"]])
        u = np.asarray(mpc.make_step(x0)).ravel()
        st = mpc.solver_stats
        info["iters"].append(int(st.get("iter_count", -1)))
        info["fallbacks"] += not bool(st.get("success", False))
        state["u"] = u
        return u
    return step, info


def report(name, err, wall, cpu, info, us):
    s = stats_ms(wall)
    lo, hi = -100e3, 200e3
    viol = int(np.sum(np.any((us < lo - 1) | (us > hi + 1), axis=1)))
    rate_v = int(np.sum(np.any(np.abs(np.diff(us, axis=0)) > RATE + 1, axis=1)))
    print(f"{name:<22} solve ms median {s['median']:8.3f}  p95 {s['p95']:8.3f}  p99 {s['p99']:8.3f}  "
          f"max {s['max']:8.3f} | RMS all {np.sqrt(np.mean(err ** 2)) * 1e3:8.4f} mm, "
          f"steps 50+ {np.sqrt(np.mean(err[50:] ** 2)) * 1e3:8.5f} mm | iters median "
          f"{np.median(info['iters']):.0f} | fallbacks {info['fallbacks']} | bound/rate violations "
          f"{viol}/{rate_v}")
    if cpu is not None:
        c = stats_ms(cpu)
        print(f"{'':<22} thread CPU ms median {c['median']:.3f}  p95 {c['p95']:.3f}  p99 {c['p99']:.3f}  "
              f"max {c['max']:.3f}")
    return s, float(np.sqrt(np.mean(err ** 2))), float(np.sqrt(np.mean(err[50:] ** 2)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--skip-dompc", action="store_true")
    ap.add_argument("--skip-rig", action="store_true")
    args = ap.parse_args(argv)
    arm = get_model("extensa")
    traj = builtin("figure8", arm, duration=args.steps * DT, dt=DT, period=args.steps * DT)
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} "
          f"(1 min) at start; python {sys.version.split()[0]}")
    print(f"problem: extensa, N={N}, dt={DT}, tau={TAU}, rate bound {RATE / 1e3:g} kPa/step, "
          f"{args.steps} steps figure-eight, w_tip={W_TIP:g}/m^2, w_rate={W_RATE:g}/Pa^2, start at rest")
    results = {}
    step, info, ctl = softctl_runner(RTIController, arm, traj)
    print(f"RTI QP: {ctl.K} knots x 6 channels = {ctl.K * 6} variables; P nnz {ctl.qp_free.P_nnz}, "
          f"A nnz {ctl.qp_free.A_nnz}; stage function compiled: {ctl.pred.compiled}")
    err, wall, cpu, us = closed_loop(step, arm, traj, args.steps)
    results["rti"] = report("softctl RTI (OSQP)", err, wall, cpu, info, us)
    step, info, _ = softctl_runner(RTIController, arm, traj, knots=None)
    err, wall, cpu, us = closed_loop(step, arm, traj, args.steps)
    results["rti_full"] = report("softctl RTI, all knots", err, wall, cpu, info, us)
    step, info, _ = softctl_runner(IpoptController, arm, traj)
    err, wall, cpu, us = closed_loop(step, arm, traj, args.steps)
    results["ipopt"] = report("softctl NMPC (IPOPT)", err, wall, None, info, us)
    if not args.skip_dompc:
        try:
            step, info = dompc_runner(arm, traj)
        except ImportError:
            print("do-mpc not installed (pip install -e '.[bench]'): skipped")
        else:
            err, wall, cpu, us = closed_loop(step, arm, traj, args.steps)
            results["dompc"] = report("do-mpc 5.x (IPOPT)", err, wall, None, info, us)
    # RTI with a payload: the exact loaded equilibrium (eq. 19) in the prediction
    step, info, _ = softctl_runner(RTIController, arm, traj, payload=0.5)
    err, wall, cpu, us = closed_loop(step, arm, traj, args.steps, payload=0.5)
    report("RTI, payload 0.5 kg", err, wall, cpu, info, us)

    r, i = results["rti"], results["ipopt"]
    print("\ntargets:")
    print(f"  RTI median {r[0]['median']:.3f} ms (<= 0.25), p99 {r[0]['p99']:.3f} ms (<= 1)")
    print(f"  RMS RTI / IPOPT: all steps {r[1] / i[1]:.4f}, steps 50+ {r[2] / i[2]:.4f} (within 5 %)")
    if "dompc" in results:
        d = results["dompc"]
        print(f"  do-mpc / RTI median solve time: {d[0]['median'] / r[0]['median']:.0f}x (>= 30x); "
              f"RMS do-mpc / IPOPT: {d[1] / i[1]:.4f} (all), {d[2] / i[2]:.4f} (50+)")

    if not args.skip_rig:
        from softctl.control.tracking import OpenLoopInverse, run_tracking

        print("\nsimulated rig (hidden offsets: area/stiffness 5 %, rest length 1 %; dead time 10 ms;"
              " sensor noise), same figure-eight, 50 Hz:")
        rows = [("MPC, length + IMU", dict(sensors=["sim-length", "sim-imu"])),
                ("MPC, pressures only", dict()),
                ("open-loop static inverse", dict(mpc=OpenLoopInverse(arm, traj, DT, rate_max=RATE)))]
        for name, kw in rows:
            res = run_tracking(arm, traj, **kw)
            e = res.tip_error
            s = res.summary()
            print(f"  {name:<26} RMS all {s['rms_tip_error_m'] * 1e3:7.3f} mm, steps 50+ "
                  f"{np.sqrt(np.mean(e[50:] ** 2)) * 1e3:7.3f} mm, max (50+) {np.max(e[50:]) * 1e3:7.3f} mm, "
                  f"fallbacks {s['fallbacks']}, violations {s['constraint_violations']}")
    print(f"load average {os.getloadavg()[0]:.2f} (1 min) at the end")


if __name__ == "__main__":
    main()
