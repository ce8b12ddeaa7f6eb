"""Design optimiser benchmarks (issue 6 targets).

* the default ExtenSA study end to end (target <= 60 s on 2 cores): local process pool
  of 2 processes (the CLI default), and in-process for comparison;
* vectorised metric evaluation (target >= 1e4 designs/s): one numpy call over a batch
  of designs, and, as the peer measured in the same run, the same metrics called one
  design at a time;
* Dask speed-up from 1 to 2 workers: the same study on LocalClusters (127.0.0.1,
  dashboard off) of 1 and 2 single-threaded worker processes, cluster start-up excluded.

    python benchmarks/bench_design.py [--repeat 5] [--no-dask]
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np


def timed(fn, repeat):
    """Best of ``repeat`` wall times (the machine is shared: the minimum is the least
    disturbed run) and the last result."""
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.min(times)), out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-dask", action="store_true")
    args = ap.parse_args(argv)

    from design import study_path
    from design.metrics import ExtensaDesign
    from design.optimiser import run_study
    from design.study import load_study

    study = load_study(study_path("extensa_bending_payload"))
    print(f"study {study.name}: {len(study.integer_combinations())} integer combinations, "
          f"free {', '.join(study.free_names)}")

    t, res = timed(lambda: run_study(study, workers=2), 1)
    print(f"end to end, local process pool (2 processes): {t:6.2f} s  "
          f"({len(res.rows)} designs, {len(res.pareto)} Pareto)   target <= 60 s")
    t1, _ = timed(lambda: run_study(study, workers=1), 1)
    print(f"end to end, in-process (1 worker):            {t1:6.2f} s")

    pb = study.problem()
    rng = np.random.default_rng(0)
    for n_b in (3, 6, 8):
        for batch in (10_000, 100_000):
            vals = {"radius": rng.uniform(0.05, 0.2, batch), "area": rng.uniform(1e-3, 4e-3, batch),
                    "rest_length": 0.25, "stiffness": 1900.0}
            tv, _ = timed(lambda: pb.numeric({"n_bellows": n_b}, vals), args.repeat)
            print(f"vectorised metrics, n_bellows={n_b}, batch {batch:>6}: {batch / tv:10.0f} designs/s"
                  f"   target >= 1e4")
        few = 100
        tl, _ = timed(lambda: [pb.numeric({"n_bellows": n_b},
                                          {"radius": vals["radius"][i], "area": vals["area"][i],
                                           "rest_length": 0.25, "stiffness": 1900.0})
                               for i in range(few)], 1)
        print(f"  peer: same metrics one design per call:          {few / tl:10.0f} designs/s")

    if args.no_dask:
        return
    import warnings

    from distributed import LocalCluster

    # two clusters run side by side (interleaved timing); their schedulers' HTTP health
    # endpoints (dashboard off) share the default port 8787 on 127.0.0.1, and the second
    # one moving to another port is expected here
    warnings.filterwarnings("ignore", message="Port .* is already in use")

    from design.optimiser import evaluate_combination

    # the default study, and a heavier variant (finer grid, 4x the epsilon levels) in
    # which the per-task work outweighs the scheduling overhead
    heavy = dataclasses.replace(
        study, optimiser={**study.optimiser, "epsilon_points": 40},
        variables={**study.variables,
                   "radius": dataclasses.replace(study.variables["radius"], grid=30),
                   "area": dataclasses.replace(study.variables["area"], grid=30)})
    for label, st in (("default study", study), ("heavy variant", heavy)):
        # task sizes, serial: the best a 2-worker schedule of these tasks can do
        sizes = []
        cpu0, wall0 = os.times(), time.perf_counter()
        for combo in st.integer_combinations():
            t0 = time.perf_counter()
            evaluate_combination(st, combo)
            sizes.append(time.perf_counter() - t0)
        cpu1 = os.times()
        share = (cpu1.user + cpu1.system - cpu0.user - cpu0.system) / (time.perf_counter() - wall0)
        loads = [0.0, 0.0]
        for t in sorted(sizes, reverse=True):      # longest-task-first onto 2 workers
            loads[loads.index(min(loads))] += t
        print(f"{label}: {len(sizes)} tasks, serial {sum(sizes):.2f} s, longest {max(sizes):.2f} s; "
              f"ideal 2-worker speed-up {sum(sizes) / max(loads):.2f}x; this process got "
              f"{share:.2f} of a core (other load on the machine)")
        with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                          dashboard_address=None) as c1, \
                LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                             dashboard_address=None) as c2:
            best = {1: float("inf"), 2: float("inf")}
            for c in (c1, c2):                                      # warm the workers
                run_study(st, executor="dask", scheduler=c.scheduler_address)
            for _ in range(args.repeat):                            # interleaved, best of
                for nw, c in ((1, c1), (2, c2)):
                    t, _ = timed(lambda: run_study(st, executor="dask", scheduler=c.scheduler_address), 1)
                    best[nw] = min(best[nw], t)
        print(f"dask LocalCluster, {label}: 1 worker {best[1]:.2f} s, 2 workers {best[2]:.2f} s, "
              f"speed-up {best[1] / best[2]:.2f}x  (load average {os.getloadavg()[0]:.1f} on "
              f"{os.cpu_count()} cores)")


if __name__ == "__main__":
    main()
