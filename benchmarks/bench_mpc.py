"""MPC benchmark: RTI (DAQP, OSQP, generated C), LTV-OSQP, NMPC (IPOPT), a plain nlpsol,
do-mpc 5.x: the same problem, the same run.

Reference problem: ExtenSA defaults (6 bellows), horizon 20, dt = 0.02 s, pressure time
constant 0.1 s, rate bound 20 kPa per step, the 500-step figure-eight inside the
workspace (bending 20-60 deg, length 0.32-0.38 m; softctl.control.trajectory), tip cost
1e4 per m^2, rate penalty 1e-10 per Pa^2, pressure bounds [-100, 200] kPa, soft
length/bending limits. Plant: the nominal model with the exact first-order lag (closed
form), starting at rest (all pressures 0), payload 0.

Sections (each row: per-step time of the controller's whole step, wall clock, median /
p95 / p99 / max, and the thread CPU time; the closed-loop RMS tip error over all 500
steps and over steps 50..499, after the start-up transient from rest):

A. RTI, headline settings (7 knots = 42 QP variables, quadratic + L1 soft-limit
   penalty, one slack per limit side): QP by DAQP (dense, the default), by OSQP, and the
   whole step in generated C through ctypes; the same with every step a knot (120
   variables), and the hand-written LTV-OSQP peer (all steps, states and inputs as
   variables, one sparse QP per step, same costs, bounds and soft limits). The knots'
   effect on tracking is its own line. The C step is also timed inside C
   (``bench_step`` of the exported tree, same figure-eight), and the C and Python EKF steps;
   beside it, how often the host interrupts a busy C loop (gaps > 20 and > 40 us in 1 s), which
   is what sets the p99 of a step of a few microseconds on a shared virtual machine.
B. NMPC on one formulation that softctl, a plain nlpsol and do-mpc can all express:
   every step free, soft limits with one slack per limit side over the horizon and an
   L1 penalty only (softctl ``w_slack = 0``; do-mpc ``nl_cons_single_slack=True``, its
   penalty per stage = softctl's / N, because do-mpc adds it at every stage), evaluated
   at the predicted states x_1..x_N, IPOPT tolerance 1e-8 for all: softctl's
   IpoptController, a plain ``casadi.nlpsol`` on the very NLP softctl builds (IPOPT
   defaults but the tolerance, primal-dual warm start: shifted primal, previous
   multipliers), do-mpc 5.x; and the RTI (DAQP, all steps) on that formulation for the
   RTI/do-mpc ratio. do-mpc has no move blocking: the RTI with knots is compared with
   do-mpc on a different parameterisation, and the line says so.

Then the simulated rig (hidden per-bellows offsets, valve dead time, sensor noise).

Run:  .venv/bin/python benchmarks/bench_mpc.py [--steps 500] [--skip-dompc] [--skip-c] [--skip-rig]
(do-mpc is in the ``bench`` extra: pip install -e '.[bench]'; the C rows need a C compiler).
"""
from __future__ import annotations

import argparse
import math
import os

# one BLAS thread for every peer: the matrices are small, and on a shared 2-core machine
# OpenBLAS's worker threads only wait for each other (set before numpy is imported)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from softctl.control.mpc import IpoptController, MPCSettings, RTIController
from softctl.control.trajectory import builtin
from softctl.interfaces import Estimate
from softctl.models import get_model

DT, N, TAU, RATE, W_TIP, W_RATE = 0.02, 20, 0.1, 20e3, 1e4, 1e-10
BASE = MPCSettings(dt=DT, horizon=N, tau=TAU, rate_max=RATE, w_tip=W_TIP, w_rate=W_RATE)
#: section B's soft-limit formulation: one slack per side, L1 only; IPOPT tolerance
W_L1, IPOPT_TOL = 1e3, 1e-8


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


def softctl_runner(ctl, payload=0.0):
    info = {"fallbacks": 0, "iters": []}

    def step(k, x):
        u = ctl.make_step(Estimate(t=k * DT, pressures=x, payload=payload))
        info["fallbacks"] += bool(ctl.info["fallback"])
        info["iters"].append(ctl.info["qp_iterations"])
        return u
    return step, info


class _Pattern:
    """A sparse matrix of fixed pattern: values given in the order of (rows, cols) land in
    CSC order (so OSQP's update writes values, never a pattern)."""

    def __init__(self, rows, cols, shape):
        import scipy.sparse as sp

        rows, cols = np.asarray(rows), np.asarray(cols)
        M = sp.csc_matrix((np.arange(1, rows.size + 1, dtype=float), (rows, cols)), shape=shape)
        M.sort_indices()
        self.order = M.data.astype(int) - 1
        self.M = M

    def matrix(self, vals):
        M = self.M.copy()
        M.data = np.asarray(vals, float)[self.order]
        return M

    def data(self, vals):
        return np.asarray(vals, float)[self.order]


def ltv_osqp_runner(arm, traj):
    """Hand-written LTV MPC on OSQP: all steps, states and inputs as variables (not condensed),
    the tip linearised along the shifted previous prediction, one QP per step, set up once and
    updated in place; the controller's costs, hard bounds and soft limits (one slack per side)."""
    import osqp

    from softctl.control.prediction import PredictionModel

    n = arm.n_inputs
    a = math.exp(-DT / TAU)
    pm = PredictionModel(arm, DT, N, TAU)
    lims = pm.soft_limits
    sides = [(j, -1) for j, l in enumerate(lims) if math.isfinite(l.lo)] + \
            [(j, 1) for j, l in enumerate(lims) if math.isfinite(l.hi)]
    ns = len(sides)
    lo, hi = (np.asarray(v, float) for v in arm.pressure_limits())
    ps = float(max(abs(lo).max(), abs(hi).max()))
    nuv, nxv = N * n, N * n
    nz = nuv + nxv + ns                      # [u_0..u_{N-1}, x_1..x_N, s] scaled by ps
    iu = lambda k, c: k * n + c              # noqa: E731
    ix = lambda k, c: nuv + (k - 1) * n + c  # noqa: E731  (k = 1..N)
    # P: tip blocks (n x n per stage, upper), rate tridiagonal on u, slack diagonal
    pr, pc = [], []
    for k in range(1, N + 1):
        for c in range(n):
            for d in range(c, n):
                pr.append(ix(k, c)); pc.append(ix(k, d))
    for k in range(N):
        for c in range(n):
            pr.append(iu(k, c)); pc.append(iu(k, c))
            if k + 1 < N:
                pr.append(iu(k, c)); pc.append(iu(k + 1, c))
    for s_ in range(ns):
        pr.append(nuv + nxv + s_); pc.append(nuv + nxv + s_)
    Pp = _Pattern(pr, pc, (nz, nz))
    # A: dynamics (N n), input bounds (N n), rates (N n), soft rows (N ns, n + 1 each), slack >= 0
    ar, ac, av0 = [], [], []
    row = 0
    for k in range(1, N + 1):
        for c in range(n):
            ar += [row, row]; ac += [ix(k, c), iu(k - 1, c)]; av0 += [1.0, -(1 - a)]
            if k > 1:
                ar.append(row); ac.append(ix(k - 1, c)); av0.append(-a)
            row += 1
    r_bnd = row
    for v in range(nuv):
        ar.append(row); ac.append(v); av0.append(1.0); row += 1
    r_rate = row
    for k in range(N):
        for c in range(n):
            ar.append(row); ac.append(iu(k, c)); av0.append(1.0)
            if k > 0:
                ar.append(row); ac.append(iu(k - 1, c)); av0.append(-1.0)
            row += 1
    r_soft = row
    soft_pos = []
    for k in range(1, N + 1):
        for si, (j, sg) in enumerate(sides):
            idx0 = len(av0)
            for c in range(n):
                ar.append(row); ac.append(ix(k, c)); av0.append(1.0)
            ar.append(row); ac.append(nuv + nxv + si); av0.append(-float(sg))
            soft_pos.append((k, si, idx0))
            row += 1
    r_slack = row
    for s_ in range(ns):
        ar.append(row); ac.append(nuv + nxv + s_); av0.append(1.0); row += 1
    m = row
    Ap = _Pattern(ar, ac, (m, nz))
    av = np.array(av0)
    l = np.zeros(m)
    u = np.zeros(m)
    l[r_bnd:r_rate] = np.tile(lo / ps, N)
    u[r_bnd:r_rate] = np.tile(hi / ps, N)
    l[r_rate:r_soft] = -RATE / ps
    u[r_rate:r_soft] = RATE / ps
    l[r_slack:] = 0.0
    u[r_slack:] = np.inf
    wr = W_RATE * ps ** 2
    pv0 = np.zeros(len(pr))
    qp = osqp.OSQP()
    qp.setup(Pp.matrix(np.ones(len(pr)) * 1e-3), np.zeros(nz), Ap.matrix(av), l, u, verbose=False,
             warm_starting=True, polishing=False, eps_abs=BASE.eps, eps_rel=BASE.eps,
             max_iter=BASE.max_iter, check_termination=5, adaptive_rho=True, scaling=0)
    state = {"xbar": np.zeros((N, n)), "u": np.zeros(n), "z": None}
    info = {"fallbacks": 0, "iters": []}
    scale = np.array([lims[j].scale for j, _ in sides])
    slo = np.array([lims[j].lo for j, _ in sides])
    shi = np.array([lims[j].hi for j, _ in sides])
    lim_idx = np.array([j for j, _ in sides])

    def step(k, x0):
        xb = state["xbar"]
        tip, jt, cons, jct = (v.copy() for v in pm.evaluate_stages(xb, 0.0))
        ref = traj.preview(k * DT, DT, N)
        # cost: w_tip |tip_k + J (x_k - xb_k) - r_k|^2 + w_rate |du|^2 + slack penalties (x, u scaled)
        pv = pv0.copy()
        q = np.zeros(nz)
        i = 0
        for kk in range(1, N + 1):
            J = jt[kk - 1].T * ps                   # (3, n) per scaled pressure
            Hk = 2 * W_TIP * J.T @ J
            res = tip[kk - 1] - J @ (xb[kk - 1] / ps) - ref[kk - 1]
            q[nuv + (kk - 1) * n: nuv + kk * n] = 2 * W_TIP * J.T @ res
            for c in range(n):
                for d in range(c, n):
                    pv[i] = Hk[c, d]; i += 1
        for kk in range(N):
            for c in range(n):
                pv[i] = 2 * wr * (2.0 if kk + 1 < N else 1.0); i += 1
                if kk + 1 < N:
                    pv[i] = -2 * wr; i += 1
        q[:n] += -2 * wr * state["u"] / ps
        pv[i:] = 2 * BASE.w_slack
        q[nuv + nxv:] = BASE.w_slack_l1
        # dynamics right-hand side: x_1 = a x0 + (1-a) u_0
        l[:n] = u[:n] = a * x0 / ps
        l[r_rate:r_rate + n] = (state["u"] - RATE) / ps
        u[r_rate:r_rate + n] = (state["u"] + RATE) / ps
        # soft rows: (cons + Jc (x - xb)) / scale, in scaled x
        for (kk, si, idx0) in soft_pos:
            jrow = jct[kk - 1][:, lim_idx[si]] * ps / scale[si]
            av[idx0: idx0 + n] = jrow
            g0 = cons[kk - 1][lim_idx[si]] / scale[si] - jrow @ (xb[kk - 1] / ps)
            r = r_soft + (kk - 1) * ns + si
            if sides[si][1] < 0:
                l[r], u[r] = slo[si] / scale[si] - g0, np.inf
            else:
                l[r], u[r] = -np.inf, shi[si] / scale[si] - g0
        qp.update(Px=Pp.data(pv), Ax=Ap.data(av), q=q, l=l, u=u)
        if state["z"] is not None:
            qp.warm_start(x=state["z"])
        sol = qp.solve(raise_error=False)
        info["iters"].append(sol.info.iter)
        if sol.info.status not in ("solved", "solved inaccurate"):
            info["fallbacks"] += 1
            return state["u"]
        z = sol.x
        U = z[:nuv].reshape(N, n) * ps
        X = z[nuv:nuv + nxv].reshape(N, n) * ps
        state["xbar"] = np.vstack([X[1:], X[-1:]])
        zs = z.copy()
        zs[:nuv] = np.vstack([U[1:], U[-1:]]).ravel() / ps
        zs[nuv:nuv + nxv] = state["xbar"].ravel() / ps
        state["z"] = zs
        un = np.clip(np.clip(U[0], state["u"] - RATE, state["u"] + RATE), lo, hi)
        state["u"] = un
        return un
    return step, info


def nlpsol_peer(ctl):
    """A plain ``casadi.nlpsol`` (IPOPT defaults except the tolerance) on the NLP ``ctl`` builds,
    with a primal-dual warm start: ``ctl``'s own warm start (shifted primal, previous
    multipliers) and step logic, only the solver replaced."""
    import casadi as ca

    plain = ca.nlpsol("plain_peer", "ipopt", ctl.nlp,
                      {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                       "ipopt.tol": IPOPT_TOL, "ipopt.warm_start_init_point": "yes"})
    for key in list(ctl._solvers):
        ctl._solvers[key] = plain
    return ctl


def dompc_runner(arm, traj):
    """Section B's problem in do-mpc 5.x (discrete model, IPOPT)."""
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
    tip, _, _ = f(x, 0.0)
    # soft limits on the next state x_{k+1} = a x_k + (1 - a) u_k: softctl's x_1..x_N
    _, bend1, length1 = f(a * x + (1 - a) * u, 0.0)
    model.set_rhs("p", a * x + (1 - a) * u)
    model.set_rhs("uprev", u)
    model.set_expression("cost", W_TIP * ca.sumsqr(tip - ref))
    model.set_expression("length1", length1)
    model.set_expression("bend1_sq", ca.sumsqr(bend1))
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = N
    mpc.settings.t_step = DT
    mpc.settings.store_full_solution = False
    mpc.settings.nl_cons_single_slack = True
    mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes",
                                "ipopt.tol": IPOPT_TOL}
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
    span = p.length_max - p.length_min
    pen = W_L1 / N      # do-mpc adds the single slack's penalty at each of the N stages
    length1, bend1_sq = model.aux["length1"], model.aux["bend1_sq"]
    mpc.set_nl_cons("len_hi", length1 / span, ub=p.length_max / span, soft_constraint=True,
                    penalty_term_cons=pen)
    mpc.set_nl_cons("len_lo", -length1 / span, ub=-p.length_min / span, soft_constraint=True,
                    penalty_term_cons=pen)
    mpc.set_nl_cons("bend", bend1_sq / p.alpha_max ** 2, ub=1.0, soft_constraint=True,
                    penalty_term_cons=pen)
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
    c = stats_ms(cpu)
    print(f"{name:<34} ms median {s['median']:7.3f} p95 {s['p95']:7.3f} p99 {s['p99']:7.3f} max "
          f"{s['max']:7.3f} | CPU median {c['median']:7.3f} p99 {c['p99']:7.3f} | RMS all "
          f"{np.sqrt(np.mean(err ** 2)) * 1e3:8.4f} mm, 50+ {np.sqrt(np.mean(err[50:] ** 2)) * 1e3:8.5f} mm | "
          f"iters {np.median(info['iters']):.0f} | fallbacks {info['fallbacks']} | viol {viol}/{rate_v}")
    return {"t": s, "cpu": c, "rms": float(np.sqrt(np.mean(err ** 2))),
            "rms50": float(np.sqrt(np.mean(err[50:] ** 2)))}


def run(name, step, info, arm, traj, steps, payload=0.0):
    err, wall, cpu, us = closed_loop(step, arm, traj, steps, payload)
    return report(name, err, wall, cpu, info, us)


def c_inside(arm, traj, steps):
    """The exported tree's own bench_step (timed in C) on the same figure-eight."""
    from softctl._codegen import find_compiler
    from softctl.export import export_c

    if find_compiler() is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        # bench_step reads its table periodically; the table runs N samples past the last
        # step, held at the end as the Python preview holds it, so that no preview wraps
        # around to the start (the figure-eight's lead-in from rest: a jump)
        m = steps + N
        period = m * DT
        ref = traj.at(np.arange(m) * DT)
        tree = export_c(arm, Path(tmp), BASE)
        (tree.path / "softctl_demo_ref.h").write_text(
            f"#define SOFTCTL_DEMO_M {m}\nstatic const double softctl_demo_ref[{ref.size}] = {{"
            + ",".join(repr(float(v)) for v in ref.ravel()) + "};\n")
        src = (tree.path / "bench_step.c").read_text().replace("period = 10.0", f"period = {period!r}")
        (tree.path / "bench_step.c").write_text(src)
        r = subprocess.run(["make", "-j2", "bench_step"], cwd=tree.path, capture_output=True, text=True)
        if r.returncode != 0:
            return f"build failed: {r.stderr[-300:]}"
        out = subprocess.run(["./bench_step", str(steps)], cwd=tree.path, capture_output=True, text=True)
        return out.stdout.strip()


_GAPS_C = r"""
#include <stdio.h>
#include <time.h>
static double now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec + 1e-9 * t.tv_nsec; }
int main(void) {
    double t0 = now(), prev = t0, lost = 0, t;
    long g20 = 0, g40 = 0;
    while ((t = now()) < t0 + 1.0) {
        double g = t - prev;
        if (g > 20e-6) { g20++; lost += g; }
        if (g > 40e-6) g40++;
        prev = t;
    }
    printf("%ld %ld %.6f\n", g20, g40, lost);
    return 0;
}
"""


def host_gaps():
    """The host's interruptions of a running thread: a C loop reads the clock for 1 s and
    counts the gaps longer than 20 and 40 us (a vCPU descheduled, an interrupt). A step of
    constant work that takes ``t`` us contains a 40 us gap with probability ~ rate * t:
    above 1 % that sets the step's p99, whatever the code does. None without a compiler."""
    from softctl._codegen import find_compiler

    cc = find_compiler()
    if cc is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        src, exe = Path(tmp) / "gaps.c", Path(tmp) / "gaps"
        src.write_text(_GAPS_C)
        r = subprocess.run([cc, "-O2", str(src), "-o", str(exe)], capture_output=True, text=True)
        if r.returncode != 0:
            return None
        g20, g40, lost = subprocess.run([str(exe)], capture_output=True, text=True).stdout.split()
    return int(g20), int(g40), float(lost)


def saturating_rows(arm, steps=150):
    """Steps with active rows: from rest to a far target (0.06, -0.03, 0.34) m under a tight
    rate bound (4 kPa per step), the reference settings otherwise; the Python dense step and
    the C step (ctypes) get the same estimates each step (the plant follows the Python
    commands), timed apart, so the steps DAQP solves with rows active are the same steps."""
    s = replace(BASE, rate_max=4e3, qp_solver="daqp")
    py = RTIController(arm, s)
    try:
        cc = RTIController(arm, s, backend="c")
    except Exception as e:  # noqa: BLE001 - no compiler: the row says so
        print(f"   rows active: C backend not available ({e})")
        return
    target = np.array([0.06, -0.03, 0.34])
    for c in (py, cc):
        c.set_target(target)
    a = math.exp(-DT / TAU)
    x = np.zeros(arm.n_inputs)
    tp, tc, active, du = [], [], [], []
    for k in range(steps):
        e = Estimate(t=k * DT, pressures=x, payload=0.0)
        t0 = time.perf_counter()
        u1 = py.make_step(e)
        t1 = time.perf_counter()
        u2 = cc.make_step(e)
        tc.append(time.perf_counter() - t1)
        tp.append(t1 - t0)
        active.append(bool(np.any(py.qp_free.lam != 0)))
        du.append(float(np.max(np.abs(u1 - u2))))
        x = a * x + (1 - a) * u1
    act = np.array(active)
    tp, tc = np.array(tp) * 1e6, np.array(tc) * 1e6
    r = cc.qp_routes()
    for name, t in (("Python dense (DAQP)", tp), ("C step (ctypes)", tc)):
        print(f"   rows active, {name:<19}: {act.sum()} of {steps} steps with active rows, median "
              f"{np.median(t[act]):7.1f} us (the others {np.median(t[~act]):6.1f} us), p99 of all "
              f"{np.percentile(t, 99):7.1f} us")
    print(f"   rows active: C routes {r['least_distance']} least-distance, {r['minimiser']} minimiser, "
          f"{r['daqp']} DAQP's own set-up; largest |u_C - u_Python| {max(du):.2g} Pa")


def ekf_rows(arm, steps):
    """EKF step time: Python (compiled measurement model) and the generated C (ctypes and in C)."""
    from softctl.estimation.ekf import EKFConfig, PayloadEKF
    from softctl.interfaces import Measurement

    rng = np.random.default_rng(1)
    a = math.exp(-DT / TAU)
    x = np.zeros(6)
    ys, us = [], []
    for k in range(steps):
        u = np.clip(6e4 * np.sin(0.05 * k + np.arange(6)) + 4e4, -1e5, 2e5)
        x = a * x + (1 - a) * u
        r = arm.raw(x, payload=0.5)
        ys.append(Measurement(t=k * DT, pressures=x + rng.normal(0, 500, 6),
                              sensors={"length": float(r["length"][0])}))
        us.append(u)
    def timed(est):
        t = []
        for y, u in zip(ys, us):
            t0 = time.perf_counter()
            est.make_step(y, u)
            t.append(time.perf_counter() - t0)
        return np.array(t)

    rows = {"python": timed(PayloadEKF(arm, EKFConfig(dt=DT, tau=TAU), compile="auto"))}
    try:
        from softctl.export import export_c
        from softctl.export.build import build_library, load_library
        from softctl.export.ekf_binding import CPayloadEKF

        with tempfile.TemporaryDirectory() as tmp:
            tree = export_c(arm, Path(tmp), BASE)
            lib = load_library(build_library(tree))
        rows["c (ctypes)"] = timed(CPayloadEKF(lib, 6))
    except Exception as e:        # no compiler: the row says so
        print(f"  C EKF not built: {e}")
    for k, v in rows.items():
        s = stats_ms(v)
        print(f"  EKF step {k:<12} us median {s['median'] * 1e3:7.2f}  p99 {s['p99'] * 1e3:7.2f}")
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--skip-dompc", action="store_true")
    ap.add_argument("--skip-c", action="store_true")
    ap.add_argument("--skip-rig", action="store_true")
    args = ap.parse_args(argv)
    steps = args.steps
    arm = get_model("extensa")
    traj = builtin("figure8", arm, duration=steps * DT, dt=DT, period=steps * DT)
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} "
          f"(1 min) at start; python {sys.version.split()[0]}; OPENBLAS_NUM_THREADS="
          f"{os.environ.get('OPENBLAS_NUM_THREADS')}")
    print(f"problem: extensa, N={N}, dt={DT}, tau={TAU}, rate bound {RATE / 1e3:g} kPa/step, "
          f"{steps} steps figure-eight, w_tip={W_TIP:g}/m^2, w_rate={W_RATE:g}/Pa^2, start at rest")
    R = {}
    print("\nA. RTI, headline settings (quadratic + L1 soft-limit penalty, one slack per side)")
    dense = RTIController(arm, replace(BASE, qp_solver="daqp"), reference=traj)
    print(f"   {dense.K} knots x 6 channels = {dense.K * 6} QP variables; stage function compiled: "
          f"{dense.pred.compiled}; qp_solver='auto' picks {RTIController(arm, BASE).qp_solver}")
    R["dense"] = run("RTI knots, DAQP (default)", *softctl_runner(dense), arm, traj, steps)
    R["osqp"] = run("RTI knots, OSQP",
                    *softctl_runner(RTIController(arm, replace(BASE, qp_solver="osqp"), reference=traj)),
                    arm, traj, steps)
    if not args.skip_c:
        try:
            cc = RTIController(arm, replace(BASE, qp_solver="daqp"), reference=traj, backend="c")
        except Exception as e:
            print(f"   C backend not available: {e}")
        else:
            R["c"] = run("RTI knots, C step (ctypes)", *softctl_runner(cc), arm, traj, steps)
            r = cc.qp_routes()
            print(f"   C step's QP routes over the run: {r['minimiser']} by the unconstrained minimiser, "
                  f"{r['least_distance']} by DAQP on the least-distance form (rows active), {r['daqp']} by "
                  f"DAQP's own set-up; soft-limit QPs {r['soft_least_distance']} least-distance, "
                  f"{r['soft_daqp']} DAQP's own set-up")
    R["dense_all"] = run("RTI all steps, DAQP",
                         *softctl_runner(RTIController(arm, replace(BASE, knots=None, qp_solver="daqp"),
                                                       reference=traj)), arm, traj, steps)
    R["osqp_all"] = run("RTI all steps, OSQP",
                        *softctl_runner(RTIController(arm, replace(BASE, knots=None, qp_solver="osqp"),
                                                      reference=traj)), arm, traj, steps)
    R["ltv"] = run("LTV-OSQP peer, all steps", *ltv_osqp_runner(arm, traj), arm, traj, steps)
    inside = None
    if not args.skip_c:
        inside = c_inside(arm, traj, steps)
        shown = "\n      ".join(inside.splitlines()) if inside else inside
        print(f"   C step timed inside C (bench_step, same figure-eight): {shown}")
        gaps = host_gaps()
        if gaps is not None:
            g20, g40, lost = gaps
            med = float(inside.split("median ")[1].split(" us")[0]) if inside and "median " in inside else None
            hit = f"; a {med:.1f} us step holds one with probability ~{g40 * med * 1e-4:.2f} %" if med else ""
            print(f"   host interruptions of a busy C loop (1 s): {g20} gaps > 20 us, {g40} > 40 us, "
                  f"{lost * 1e3:.1f} ms lost{hit} (above 1 %: the p99 is the host's, not the step's)")
        saturating_rows(arm)
        ekf_rows(arm, steps)

    print(f"\nB. NMPC, all steps free, one slack per limit side with an L1 penalty only, IPOPT tol {IPOPT_TOL:g}")
    sB = replace(BASE, knots=None, w_slack=0.0, w_slack_l1=W_L1)
    R["ipopt"] = run("softctl NMPC (IPOPT)",
                     *softctl_runner(IpoptController(arm, sB, reference=traj, ipopt_options={"tol": IPOPT_TOL})),
                     arm, traj, steps)
    R["peer"] = run("plain nlpsol, same NLP, warm",
                    *softctl_runner(nlpsol_peer(IpoptController(arm, sB, reference=traj))), arm, traj, steps)
    R["dense_B"] = run("RTI all steps, DAQP, this form",
                       *softctl_runner(RTIController(arm, replace(sB, qp_solver="daqp"), reference=traj)),
                       arm, traj, steps)
    if not args.skip_dompc:
        try:
            step, info = dompc_runner(arm, traj)
        except ImportError:
            print("do-mpc not installed (pip install -e '.[bench]'): skipped")
        else:
            R["dompc"] = run("do-mpc 5.x (IPOPT)", step, info, arm, traj, steps)
    step, info = softctl_runner(RTIController(arm, BASE, reference=traj), payload=0.5)
    print()
    run("RTI knots, payload 0.5 kg (exact eq. 19)", step, info, arm, traj, steps, payload=0.5)

    d, o = R["dense"], R["osqp"]
    print("\ntargets and ratios (medians of the whole step; this machine's figures are only indicative "
          "when it is loaded: see the load averages):")
    print(f"  dense RTI (DAQP): median {d['t']['median'] * 1e3:.1f} us (<= 60), p99 {d['t']['p99'] * 1e3:.1f} us "
          f"(<= 200); RMS / OSQP path {d['rms'] / o['rms']:.5f} all steps, {d['rms50'] / o['rms50']:.5f} 50+ "
          f"(within 1 %)")
    print(f"  OSQP / DAQP median step time: {o['t']['median'] / d['t']['median']:.2f}x (7 knots); "
          f"all steps: {R['osqp_all']['t']['median'] / R['dense_all']['t']['median']:.2f}x")
    print(f"  LTV-OSQP peer / RTI DAQP, all steps for both: {R['ltv']['t']['median'] / R['dense_all']['t']['median']:.2f}x; "
          f"LTV-OSQP (all steps) / RTI DAQP (7 knots): {R['ltv']['t']['median'] / d['t']['median']:.2f}x -- NOT the "
          f"same parameterisation (the knots are the RTI's own)")
    if "c" in R:
        lines = (inside or "").splitlines()
        mpc = next((ln for ln in lines if ln.startswith("mpc step")), inside)
        ekf = [ln for ln in lines if ln.startswith("ekf step")]
        print(f"  C step through ctypes: median {R['c']['t']['median'] * 1e3:.1f} us; inside C: {mpc} "
              f"(targets: median <= 20 us, p99 <= 60 us); RMS C / Python dense {R['c']['rms'] / d['rms']:.8f}")
        if ekf:
            print(f"  EKF step inside C: {'; '.join(ekf)} (target: median <= 5 us)")
    print(f"  knots' effect on tracking: RMS 7 knots / all steps (DAQP) {d['rms'] / R['dense_all']['rms']:.4f} "
          f"all, {d['rms50'] / R['dense_all']['rms50']:.4f} 50+; step time all steps / 7 knots "
          f"{R['dense_all']['t']['median'] / d['t']['median']:.2f}x")
    print(f"  NMPC: softctl / plain nlpsol median {R['ipopt']['t']['median'] / R['peer']['t']['median']:.2f}x "
          f"(target <= 1); RMS softctl / plain {R['ipopt']['rms'] / R['peer']['rms']:.6f}")
    if "dompc" in R:
        dm = R["dompc"]
        print(f"  do-mpc / softctl NMPC (same NLP formulation, all steps): {dm['t']['median'] / R['ipopt']['t']['median']:.1f}x; "
              f"RMS do-mpc / NMPC {dm['rms'] / R['ipopt']['rms']:.4f} all, {dm['rms50'] / R['ipopt']['rms50']:.4f} 50+")
        print(f"  do-mpc / RTI all steps (DAQP, same formulation): "
              f"{dm['t']['median'] / R['dense_B']['t']['median']:.0f}x")
        print(f"  do-mpc / RTI 7 knots (DAQP): {dm['t']['median'] / d['t']['median']:.0f}x -- NOT the same "
              f"parameterisation: do-mpc has no move blocking (all 20 steps free vs 7 knots) and the RTI row "
              f"uses the quadratic + L1 soft-limit penalty")

    if not args.skip_rig:
        from softctl.control.tracking import OpenLoopInverse, run_tracking

        print("\nsimulated rig (hidden offsets: area/stiffness 5 %, rest length 1 %; dead time 10 ms;"
              " sensor noise), same figure-eight, 50 Hz:")
        rows = [("MPC (DAQP), length + IMU", dict(sensors=["sim-length", "sim-imu"])),
                ("MPC (DAQP), pressures only", dict()),
                ("open-loop static inverse", dict(mpc=OpenLoopInverse(arm, traj, DT, rate_max=RATE)))]
        for name, kw in rows:
            res = run_tracking(arm, traj, **kw)
            e = res.tip_error
            s = res.summary()
            print(f"  {name:<28} RMS all {s['rms_tip_error_m'] * 1e3:7.3f} mm, steps 50+ "
                  f"{np.sqrt(np.mean(e[50:] ** 2)) * 1e3:7.3f} mm, max (50+) {np.max(e[50:]) * 1e3:7.3f} mm, "
                  f"fallbacks {s['fallbacks']}, violations {s['constraint_violations']}")
    print(f"load average {os.getloadavg()[0]:.2f} (1 min) at the end")


if __name__ == "__main__":
    main()
