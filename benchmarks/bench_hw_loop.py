"""Run-loop and safety-layer overheads; prints figures (not run by `make test`).

    .venv/bin/python benchmarks/bench_hw_loop.py

1. safety layer: cost of SafeController.write over a bare in-memory driver's write;
2. simulated-time loop on the sim rig (ExtenSA, length encoder + IMU), trivial
   controller: wall time per step and its parts (rig physics, loop + log);
3. wall-clock loop at 500 and 1000 Hz on the sim rig, and at 1000 Hz on an in-memory
   driver (the loop's own capability, without the rig's physics): deadline misses, lateness;
4. soak: >= 1e5 wall-clock steps at 1 kHz on an in-memory driver with a CSV log: achieved rate,
   deadline misses, p99 of the step period, RSS at the start and the end of the run;
5. memory of a long tracking run (MPC, sim rig, 1e5 steps in simulated time): RSS growth with
   ``run_tracking`` as it is (rows streamed to the log, per-step float arrays preallocated)
   against the peer, the same loop keeping every row as a dict (what ``run_tracking`` did before);
6. the 1 kHz tracking loop of ``softctl track extensa --realtime --rate 1000 --backend c`` (and
   ``--backend python``, the dense DAQP path): MPC horizon 20, figure-eight, truth logged, no
   sensors. Per backend, the sim rig's physics as it is (the compiled single-sample equilibrium,
   :func:`softctl.models.extensa.equilibrium_function`) against the peer, the batched numpy
   solve :func:`softctl.models.extensa.equilibrium` called for the one sample (what the rig did
   before), alternating in the same run: the rig's state() per call; the whole step in
   simulated time (loop period as fast as the host runs it: median / p99); and at wall-clock
   time, the deadline-miss rate and the step period p50 / p99. Only the physics differs between
   the two rows of a pair; the loop's other savings are in both. The wall-clock runs wait for
   their ticks as ``wait="auto"`` does at 1 kHz: they spin;
7. how a wall-clock step waits (``HardwarePlant(wait=...)``, ``track --wait``): the same 1 kHz
   tracking run with the C step, ``wait="spin"`` (the default at 1 kHz) against the peer
   ``wait="sleep"`` (the operating system's sleep, what every step did before), alternating
   in the same run: deadline misses and the step period p50 / p99. A third row sleeps under
   the round-robin real-time policy when the process may set it (root), since that is the
   usual remedy for a sleeping loop (``chrt``). The floor of this machine is the last row: the
   generated C tree's own 1 kHz ``loop_example`` (``softctl export c``; no Python, the step in C,
   ``clock_nanosleep`` to each tick), run in turn with the others.

    .venv/bin/python benchmarks/bench_hw_loop.py [--soak-steps N] [--track-steps N] [--rt-seconds S]
        [--quick] [--only-realtime]
"""
from __future__ import annotations

import argparse
import gc
import os
import sys
import tempfile
import time
from pathlib import Path

# one BLAS thread, as the softctl command line sets it (softctl/cli/__init__.py): small matrices
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from _hw_doubles import RecordingController  # noqa: E402

from softctl.hardware import SafeController, SafetyConfig, build_plant  # noqa: E402
from softctl.loop import run_loop  # noqa: E402


class Hold:
    def __init__(self, n):
        self.u = np.full(n, 30e3)

    def make_step(self, x):
        return self.u


def bench_safety(m=100_000):
    rec = RecordingController(6)
    cmds = np.random.default_rng(0).uniform(-2e5, 3e5, (m, 6))
    t = time.perf_counter()
    for c in cmds:
        rec.write(c)
    bare = (time.perf_counter() - t) / m
    rec = RecordingController(6)
    safe = SafeController(rec, SafetyConfig())
    safe.open()
    t = time.perf_counter()
    for c in cmds:
        safe.write(c)
    wrapped = (time.perf_counter() - t) / m
    safe.close()
    print(f"safety layer: write {wrapped * 1e6:.2f} us/command wrapped vs {bare * 1e6:.2f} us bare "
          f"(overhead {(wrapped - bare) * 1e6:.2f} us), {m} commands")


def bench_sim_loop(steps=5000):
    with tempfile.TemporaryDirectory() as d:
        plant = build_plant("sim", {"payload": "0.5"}, ["sim-length", "sim-imu"], rate=1000)
        t = time.perf_counter()
        res = run_loop(plant, Hold(6), steps=steps, log=Path(d) / "log.csv")
        wall = time.perf_counter() - t
    pt = np.median(res.plant_time) * 1e6
    print(f"simulated-time loop, sim rig + 2 sensors + CSV log: {wall / steps * 1e6:.1f} us/step "
          f"({steps / wall:.0f} steps/s; plant step median {pt:.1f} us, of which rig physics is most)")


def bench_realtime(rate, seconds=2.0, driver="sim"):
    with tempfile.TemporaryDirectory() as d:
        if driver == "sim":
            plant = build_plant("sim", {}, ["sim-length"], rate=rate, realtime=True)
        else:
            plant = build_plant(RecordingController(6), rate=rate)
        res = run_loop(plant, Hold(6), duration=seconds, log=Path(d) / "log.csv")
    lat = res.lateness[np.isfinite(res.lateness)] * 1e3
    what = "sim rig + encoder" if driver == "sim" else "in-memory driver (no physics)"
    print(f"wall-clock loop at {rate:g} Hz for {seconds:g} s, {what}: {res.deadline_misses} of {res.rows} "
          f"steps late, lateness p99 {np.percentile(lat, 99):.3f} ms, max {lat.max():.3f} ms; "
          f"skipped ticks {plant.skipped_ticks}")


def rss_mb() -> float:
    """Resident set size now, MB (Linux /proc; elsewhere the peak from getrusage)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
    except OSError:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


class Memory:
    """An in-memory driver that keeps nothing but its set-point (a soak must not measure the double)."""

    n_channels = 6
    limits = (np.full(6, -100e3), np.full(6, 200e3))

    def __init__(self):
        self.p = np.zeros(6)

    def open(self):
        pass

    def close(self):
        pass

    def write(self, p):
        self.p = np.array(p, float)

    def read(self):
        return self.p.copy()

    def vent(self):
        self.p = np.zeros(6)


def bench_soak(steps=100_000, rate=1000.0):
    with tempfile.TemporaryDirectory() as d:
        plant = build_plant(Memory(), rate=rate)
        gc.collect()
        start = rss_mb()
        t = time.perf_counter()
        res = run_loop(plant, Hold(6), steps=steps, log=Path(d) / "soak.csv", record=["wall"])
        wall = time.perf_counter() - t
        gc.collect()
        end = rss_mb()
        size = (Path(d) / "soak.csv").stat().st_size / 2 ** 20
    period = np.diff(res.recorded["wall"]) * 1e3
    print(f"soak at {rate:g} Hz, in-memory driver + CSV log: {res.rows} steps in {wall:.1f} s "
          f"({res.rows / wall:.1f} steps/s), {res.deadline_misses} deadline misses, step period median "
          f"{np.median(period):.3f} ms, p99 {np.percentile(period, 99):.3f} ms, max {period.max():.3f} ms; "
          f"RSS {start:.1f} MB at the start, {end:.1f} MB at the end ({end - start:+.1f} MB; log {size:.0f} MB "
          f"on disk)")


def bench_tracking_memory(steps=100_000):
    from softctl.control import tracking
    from softctl.control.trajectory import builtin
    from softctl.models import get_model

    arm = get_model("extensa")
    rate = 500.0
    traj = builtin("figure8", arm, duration=steps / rate, dt=1.0 / rate)
    import softctl.loop as loop_module

    # warm-up: imports, the MPC's code generation and the first allocations are not run length
    tracking.run_tracking(arm, builtin("figure8", arm, duration=0.4, dt=1.0 / rate), rate=rate,
                          sensors=["sim-length"], check_workspace=False)
    results = {}
    for mode in ("streamed", "rows kept"):
        with tempfile.TemporaryDirectory() as d:
            kept = []

            original = loop_module.run_loop

            def keeping(*a, **kw):
                obs = kw.get("observer")

                def both(row):
                    kept.append(row)
                    if obs is not None:
                        obs(row)

                kw["observer"] = both
                return original(*a, **kw)

            if mode == "rows kept":
                loop_module.run_loop = keeping
            try:
                gc.collect()
                start = rss_mb()
                t = time.perf_counter()
                res = tracking.run_tracking(arm, traj, rate=rate, sensors=["sim-length"], log=Path(d) / "t.csv",
                                            check_workspace=False)
                wall = time.perf_counter() - t
                end = rss_mb()
            finally:
                loop_module.run_loop = original
            results[mode] = (start, end, wall, res.steps)
            del kept
            gc.collect()
    (s0, s1, w, n), (k0, k1, _, _) = results["streamed"], results["rows kept"]
    print(f"tracking memory, MPC on the sim rig, {n} steps at {rate:g} Hz in simulated time: RSS "
          f"{s0:.0f} -> {s1:.0f} MB ({s1 - s0:+.0f} MB, {w:.0f} s) as run_tracking runs now; peer, the same run "
          f"keeping every row (run_tracking before): {k0:.0f} -> {k1:.0f} MB ({k1 - k0:+.0f} MB)")


class ExactPhysics:
    """Peer: the rig's physics as it was, the batched numpy solve for the one sample."""

    fallbacks = 0

    def __init__(self, rig):
        self.rig = rig

    def state(self, P, payload):
        from softctl.models.extensa import equilibrium

        r = self.rig
        e = equilibrium(r.base_params, P, payload, area=r.area, stiffness=r.stiffness, rest_length=r.rest_length)
        return {"length": float(e["length"]), "alpha": float(e["alpha"]), "beta": float(e["beta"]),
                "bend": np.asarray(e["bend"], float), "tip": np.asarray(e["tip"], float)}


def _rig(physics: str):
    from softctl.hardware.sim import SimRig

    rig = SimRig(model="extensa")
    if physics == "numpy":
        rig._physics = ExactPhysics(rig)
    return rig


def _pct(x, q):
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if x.size else float("nan")


def bench_state_call(calls=3000):
    """The rig's state() alone, at pressures that change every call (so nothing is cached)."""
    rng = np.random.default_rng(0)
    P = rng.uniform(-9e4, 1.9e5, (calls, 6))
    out = {}
    for physics in ("compiled", "numpy"):
        rig = _rig(physics)
        rig.open()
        rig.state()                                 # builds the compiled function (cached on disk)
        ph = rig._physics
        t = []
        for p in P:
            t0 = time.perf_counter()
            ph.state(p, 0.5)
            t.append(time.perf_counter() - t0)
        out[physics] = np.array(t)
    c, n = (np.median(out[k]) * 1e6 for k in ("compiled", "numpy"))
    print(f"sim rig physics, one ExtenSA equilibrium (0.5 kg, hidden offsets), {calls} calls: compiled "
          f"{c:.1f} us median (p99 {_pct(out['compiled'], 99) * 1e6:.1f}), numpy exact solve (peer) {n:.1f} us "
          f"median (p99 {_pct(out['numpy'], 99) * 1e6:.1f}): {n / c:.0f}x")


def bench_realtime_tracking(seconds=3.0, backends=("c", "python"), rounds=2):
    """Section 6: the 1 kHz tracking loop, compiled physics vs the numpy solve, alternating."""
    from softctl.control.mpc import MPCSettings, make_controller
    from softctl.control.tracking import run_tracking
    from softctl.control.trajectory import builtin
    from softctl.models import get_model

    rate = 1000.0
    dt = 1.0 / rate
    arm = get_model("extensa")
    settings = MPCSettings(dt=dt, horizon=20, tau=0.1, dead_time=0.01, rate_max=1e6 * dt)
    traj = builtin("figure8", arm, duration=seconds, dt=dt)
    print(f"1 kHz tracking (softctl track extensa --rate 1000, horizon 20, figure-eight, {seconds:g} s, truth "
          f"logged, no sensors), load average {os.getloadavg()[0]:.2f} at start:")
    for backend in backends:
        try:
            make_controller(arm, "rti", settings, backend=backend)          # build / warm the cache
        except Exception as e:  # noqa: BLE001 - no compiler: the row says so
            print(f"  backend {backend}: not available ({e})")
            continue
        acc = {(ph, mode): [] for ph in ("compiled", "numpy") for mode in ("sim", "wall")}
        for _ in range(rounds):
            for physics in ("compiled", "numpy"):
                for mode in ("sim", "wall"):
                    mpc = make_controller(arm, "rti", settings, backend=backend)
                    res = run_tracking(arm, traj, settings=settings, mpc=mpc, rate=rate, controller=_rig(physics),
                                       realtime=(mode == "wall"), check_workspace=False)
                    acc[(physics, mode)].append(res)
        for physics in ("compiled", "numpy"):
            sim_runs, wall_runs = acc[(physics, "sim")], acc[(physics, "wall")]
            step = np.concatenate([np.diff(r.wall) for r in sim_runs]) * 1e6
            ctrl = np.concatenate([r.run.ctrl_time for r in sim_runs]) * 1e6
            per = np.concatenate([np.diff(r.wall) for r in wall_runs]) * 1e3
            misses = sum(r.run.deadline_misses for r in wall_runs)
            rows = sum(r.run.rows for r in wall_runs)
            rms = np.mean([r.summary()["rms_tip_error_m"] for r in sim_runs]) * 1e3
            name = "compiled equilibrium" if physics == "compiled" else "numpy exact solve (peer)"
            print(f"  {backend:<6} rig physics {name:<25}: step (simulated time) median {np.median(step):7.1f} us, "
                  f"p99 {_pct(step, 99):8.1f} us (controller median {np.median(ctrl):6.1f} us); at 1 kHz wall "
                  f"clock: deadline misses {100.0 * misses / max(rows, 1):5.1f} % of {rows}, period p50 "
                  f"{np.median(per):.3f} ms, p99 {_pct(per, 99):.3f} ms; RMS tip error {rms:.3f} mm")
    print("  (figures from a loaded machine are indicative only: the misses there are mostly preemption)")


def _set_rr(on: bool) -> bool:
    """Round-robin real-time policy (priority 50) for this process, or back to normal; False if refused."""
    try:
        if on:
            os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(50))
        else:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, PermissionError, OSError):
        return False
    return True


def bench_wait(seconds=3.0, rounds=3):
    """Section 7: spin against sleep (and sleep under a real-time policy), alternating."""
    from softctl.control.mpc import MPCSettings, make_controller
    from softctl.control.tracking import run_tracking
    from softctl.control.trajectory import builtin
    from softctl.models import get_model

    rate = 1000.0
    dt = 1.0 / rate
    arm = get_model("extensa")
    settings = MPCSettings(dt=dt, horizon=20, tau=0.1, dead_time=0.01, rate_max=1e6 * dt)
    traj = builtin("figure8", arm, duration=seconds, dt=dt)
    try:
        make_controller(arm, "rti", settings, backend="c")
    except Exception as e:  # noqa: BLE001 - no compiler: the line says so
        print(f"wait policy at 1 kHz: the C backend is not available ({e})")
        return
    modes = [("spin", False), ("sleep", False)]
    if _set_rr(True) and _set_rr(False):
        modes.append(("sleep", True))
    acc = {m: [] for m in modes}
    tmp = tempfile.TemporaryDirectory(prefix="softctl-bench-c-")
    example = _c_loop_example(arm, Path(tmp.name))
    c_runs = []
    print(f"wait policy at 1 kHz (track extensa --realtime --rate 1000 --backend c, {seconds:g} s runs, "
          f"{rounds} rounds alternating), load average {os.getloadavg()[0]:.2f} at start:")
    for _ in range(rounds):
        for wait, rr in modes:
            mpc = make_controller(arm, "rti", settings, backend="c")
            if rr:
                _set_rr(True)
            try:
                res = run_tracking(arm, traj, settings=settings, mpc=mpc, rate=rate, controller=_rig("compiled"),
                                   realtime=True, check_workspace=False, wait=wait)
            finally:
                if rr:
                    _set_rr(False)
            acc[(wait, rr)].append(res)
        if example is not None:
            c_runs.append(_run_c_loop(example, seconds))
    for (wait, rr), runs in acc.items():
        per = np.concatenate([np.diff(r.wall) for r in runs]) * 1e3
        each = [100.0 * r.run.deadline_misses / max(r.run.rows, 1) for r in runs]
        rows = sum(r.run.rows for r in runs)
        misses = sum(r.run.deadline_misses for r in runs)
        name = {("spin", False): "spin (softctl default)", ("sleep", False): "sleep (peer)",
                ("sleep", True): "sleep, SCHED_RR 50 (peer)"}[(wait, rr)]
        print(f"  {name:<26}: deadline misses {100.0 * misses / max(rows, 1):5.2f} % of {rows} "
              f"(per run {', '.join(f'{x:.2f}' for x in each)} %), period p50 {np.median(per):.3f} ms, "
              f"p99 {_pct(per, 99):.3f} ms")
    if example is None:
        print("  C loop_example (the machine's floor): not built (no C compiler or make)")
    else:
        misses = sum(m for m, _ in c_runs)
        rows = sum(r for _, r in c_runs)
        print(f"  {'C loop_example (floor)':<26}: deadline misses {100.0 * misses / max(rows, 1):5.2f} % of {rows} "
              f"(per run {', '.join(f'{100.0 * m / max(r, 1):.2f}' for m, r in c_runs)} %) -- NOT the same "
              "problem: the same C step on the example's own pressure lag, no rig, no Python loop, "
              "clock_nanosleep to each tick")
    tmp.cleanup()


def _c_loop_example(arm, out: Path):
    """The exported C tree's 1 kHz loop example (horizon 20, default knots), built with make; None
    when it cannot be built."""
    import shutil
    import subprocess

    from softctl.export import export_c

    if shutil.which("make") is None:
        return None
    try:
        tree = export_c(arm, out / "tree", dt=1e-3, horizon=20)
        r = subprocess.run(["make", "-s", "loop_example"], cwd=tree.path, capture_output=True, text=True,
                           timeout=600)
    except Exception:  # noqa: BLE001 - no compiler: the row says so
        return None
    exe = Path(tree.path) / "loop_example"
    return exe if r.returncode == 0 and exe.exists() else None


def _run_c_loop(exe: Path, seconds: float) -> tuple[int, int]:
    """(deadline misses, steps) of one run of the C loop example."""
    import re
    import subprocess

    r = subprocess.run([str(exe), f"{seconds:g}", "--rate", "1000"], capture_output=True, text=True,
                       timeout=seconds + 60)
    m = re.search(r"steps (\d+) at [\d.]+ Hz: deadline misses (\d+)", r.stdout)
    if m is None:
        raise RuntimeError(f"loop_example printed {r.stdout!r}")
    return int(m.group(2)), int(m.group(1))


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--soak-steps", type=int, default=100_000)
    ap.add_argument("--track-steps", type=int, default=100_000)
    ap.add_argument("--rt-seconds", type=float, default=3.0, help="length of each 1 kHz tracking run (s)")
    ap.add_argument("--quick", action="store_true", help="small runs (a smoke test of the script)")
    ap.add_argument("--only-realtime", action="store_true", help="only the rig physics and sections 6 and 7")
    a = ap.parse_args()
    if a.quick:
        a.soak_steps, a.track_steps, a.rt_seconds = 2000, 2000, 0.5
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} (1 min) at start")
    if a.only_realtime:
        bench_state_call()
        bench_realtime_tracking(a.rt_seconds)
        bench_wait(a.rt_seconds)
        sys.exit(0)
    bench_safety()
    bench_sim_loop()
    bench_realtime(500)
    bench_realtime(1000)
    bench_realtime(1000, driver="memory")
    bench_soak(a.soak_steps)
    bench_tracking_memory(a.track_steps)
    bench_state_call()
    bench_realtime_tracking(a.rt_seconds)
    bench_wait(a.rt_seconds)
