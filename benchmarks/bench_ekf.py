"""EKF step time: softctl's PayloadEKF vs filterpy's bare ExtendedKalmanFilter, same sizes.

State: 6 pressures + payload (7). Cases:

* ``length``: predict + update with the length encoder only (dim z = 1);
* ``pressures+length``: predict + update with 6 pressure sensors and the length (dim z = 7).

softctl is timed through its full step interface ``make_step(Measurement, u)`` (which
includes the CasADi model + Jacobian evaluation, the validity checks and building the
Estimate); filterpy's bare ``predict()`` + ``update(z, HJacobian, Hx)`` gets constant
Jacobian / measurement callbacks (no model evaluation at all), measured in the same run.

The three are run interleaved, in rounds of 1000 steps each (the machine's speed drifts
over seconds: shared host), and the figure is the median over all steps of all rounds;
p95 / p99 likewise.

Run: ``.venv/bin/python benchmarks/bench_ekf.py`` (target: softctl median <= 50 us).
"""
from __future__ import annotations

import math
import os
import statistics
import time

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from softctl.estimation.ekf import EKFConfig, PayloadEKF
from softctl.interfaces import Measurement
from softctl.models.extensa import BellowsArm, equilibrium

WARMUP = 200


def _data(n, seed=0):
    rng = np.random.default_rng(seed)
    m = BellowsArm()
    base = np.array([90e3, 70e3, 30e3, 10e3, 30e3, 70e3])
    out = []
    P = base.copy()
    for k in range(n):
        u = base + 20e3 * math.sin(0.01 * k) * np.array([1, -1, 0, 1, -1, 0])
        P = 0.82 * P + 0.18 * u
        length = equilibrium(m.params, P, payload=0.5)["length"] if k % 50 == 0 else out[-1][2]
        out.append((u, P + 500 * rng.standard_normal(6), length + 0.5e-3 * rng.standard_normal()))
    return out


def _stats(samples):
    s = sorted(samples)
    return {"median_us": 1e6 * statistics.median(s), "p95_us": 1e6 * s[int(0.95 * len(s))],
            "p99_us": 1e6 * s[int(0.99 * len(s))]}


def bench_softctl(case, data, compile=False):
    sensors = ("length",) if case == "length" else ("pressures", "length")
    ekf = PayloadEKF(BellowsArm(), EKFConfig(sensors=sensors), compile=compile)
    times = []
    clock = time.perf_counter
    empty = np.empty(0)
    for k, (u, p, length) in enumerate(data):
        y = Measurement(t=0.02 * k, pressures=empty if case == "length" else p,
                        sensors={"length": round(length, 3)})
        t0 = clock()
        ekf.make_step(y, u)
        times.append(clock() - t0)
    return times[WARMUP:]


def bench_filterpy(case, data):
    dim_z = 1 if case == "length" else 7
    f = ExtendedKalmanFilter(dim_x=7, dim_z=dim_z)
    f.x = np.r_[np.full(6, 50e3), 0.5]
    f.P = np.diag(np.r_[np.full(6, 1e8), 1.0])
    f.F = np.diag(np.r_[np.full(6, 0.82), 1.0])
    f.Q = np.diag(np.r_[np.full(6, 5e5), 5e-5])
    H = np.zeros((dim_z, 7))
    H[-1] = np.r_[np.full(6, 2.456e-7), 8.6e-4]
    if dim_z == 7:
        H[:6, :6] = np.eye(6)
    R = np.diag(np.r_[np.full(dim_z - 1, 2.5e5), 3.3e-7])
    f.R = R
    hx = np.zeros(dim_z)
    HJ = lambda x: H
    Hx = lambda x: hx
    times = []
    clock = time.perf_counter
    for u, p, length in data:
        z = np.r_[p, length][-dim_z:]
        hx[:] = H @ f.x
        t0 = clock()
        f.predict()
        f.update(z, HJ, Hx)
        times.append(clock() - t0)
    return times[WARMUP:]


ROUNDS = 6


def main():
    data = _data(1000 + WARMUP)
    print(f"EKF predict + update, 6 pressures + payload, {ROUNDS} interleaved rounds of 1000 steps "
          f"(median / p95 / p99, us)")
    fmt = lambda s: f"{s['median_us']:6.1f} / {s['p95_us']:6.1f} / {s['p99_us']:6.1f}"
    medians = {}
    for case in ("length", "pressures+length"):
        t_vm, t_cc, t_peer = [], [], []
        for _ in range(ROUNDS):
            t_vm += bench_softctl(case, data)
            t_cc += bench_softctl(case, data, compile=True)
            t_peer += bench_filterpy(case, data)
        vm, cc, peer = _stats(t_vm), _stats(t_cc), _stats(t_peer)
        medians[case] = cc["median_us"]
        print(f"  z = {case:<17} softctl make_step (SX VM): {fmt(vm)} | softctl make_step "
              f"(compiled model): {fmt(cc)} | filterpy bare predict+update: {fmt(peer)}")
    # the target: 6 pressures + payload in the state, a length measurement
    for case, m in medians.items():
        tag = "target (issue): " if case == "length" else "beyond the target: "
        print(f"{tag}z = {case}, compiled model, median {m:.1f} us <= 50 us: "
              f"{'met' if m <= 50.0 else 'NOT met'}")
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
