"""Run loop: stepping, logging, reference preview, deadline statistics, fault injection."""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
from _cli import interrupt_when

from softctl.errors import HardwareError, InputError, LimitError, SafetyError
from softctl.hardware import HardwarePlant, SafetyConfig, build_plant
from softctl.interfaces import Estimate
from softctl.loop import read_log, run, run_loop

from _hw_doubles import FakeClock, RecordingController


class Const:
    """Controller sending a fixed command, with the info convention."""

    def __init__(self, u):
        self.u = np.asarray(u, float)
        self.info = {}
        self.calls = 0

    def make_step(self, x: Estimate):
        self.calls += 1
        self.info = {"status": "ok", "solve_time": 1e-4 * self.calls, "fallback": self.calls % 5 == 0,
                     "iterations": 3}
        return self.u


def rec_plant(n=3, sensors=(), rate=100.0, **kw):
    rec = RecordingController(n, clock=FakeClock(), advance=True, **kw)
    return rec, HardwarePlant(rec, sensors, rate=rate, safety=SafetyConfig(thread=False))


def test_sim_run_logs_every_step(tmp_path):
    log = tmp_path / "run.csv"
    plant = build_plant("sim", {"payload": "0.5"}, ["sim-length", "sim-imu"], rate=200)
    res = run_loop(plant, Const(np.full(6, 40e3)), duration=1.0, log=log)
    assert res.steps == res.rows == 200
    assert res.fault is None and not res.realtime
    d = read_log(log)
    assert len(d["step"]) == 200
    np.testing.assert_allclose(d["t"], np.arange(200) / 200, atol=1e-12)   # simulated time
    assert np.all(d["cmd_1"] == 40e3)
    # slew limit 2 MPa/s at 200 Hz: 10 kPa per step, so the command ramps 0, 10, 20, 30, 40 kPa
    np.testing.assert_allclose(d["sent_1"][:6], [0, 10e3, 20e3, 30e3, 40e3, 40e3])
    assert d["meas_1"][-1] == pytest.approx(40e3, abs=500)
    assert np.all(np.isfinite(d["sens_length"])) and np.all(np.isfinite(d["sens_alpha"]))
    assert d["sens_length"][-1] > d["sens_length"][0]
    np.testing.assert_allclose(d["ctrl_solve_time"], 1e-4 * np.arange(1, 201))
    assert d["ctrl_status"][0] == "ok"
    assert np.all(d["ctrl_iterations"] == 3)
    assert res.fallbacks == 40 == int(np.nansum(d["ctrl_fallback"]))
    assert res.slew_limited == int(np.nansum(d["slewed"])) == 4 * 6
    assert res.summary()["solve_ms"]["max"] == pytest.approx(20.0)
    assert plant.safe.inner.writes == 200 and not plant.safe.is_open


def test_reference_preview_given_to_controller(tmp_path):
    class Previewing(Const):
        horizon = 4

        def __init__(self):
            super().__init__(np.zeros(3))
            self.seen = []

        def set_reference(self, times, values):
            self.seen.append((np.array(times), np.array(values)))

    rec, plant = rec_plant()
    c = Previewing()
    ref = lambda t: np.stack([np.sin(t), np.cos(t)], axis=1)  # noqa: E731
    run_loop(plant, c, steps=10, reference=ref, log=tmp_path / "r.csv")
    assert len(c.seen) == 10
    times, vals = c.seen[3]
    np.testing.assert_allclose(times, 0.03 + 0.01 * np.arange(5))
    np.testing.assert_allclose(vals, ref(times))
    d = read_log(tmp_path / "r.csv")
    np.testing.assert_allclose(d["ref_1"], np.sin(np.arange(10) * 0.01))
    np.testing.assert_allclose(d["ref_2"], np.cos(np.arange(10) * 0.01))


def test_estimator_payload_and_extra_logged(tmp_path):
    class Est:
        info = {"nis": 1.5}

        def make_step(self, y):
            return Estimate(t=y.t, pressures=y.pressures, payload=0.4, payload_std=0.05,
                            extra={"rest_length_offset": 1e-3})

    rec, plant = rec_plant()
    run_loop(plant, Const([1e3, 1e3, 1e3]), Est(), steps=5, log=tmp_path / "e.csv")
    d = read_log(tmp_path / "e.csv")
    assert np.all(d["est_payload"] == 0.4) and np.all(d["est_payload_std"] == 0.05)
    assert np.all(d["est_rest_length_offset"] == 1e-3) and np.all(d["estinfo_nis"] == 1.5)


def test_deadline_misses_counted_in_simulated_time():
    class Slow(Const):
        def make_step(self, x):
            if self.calls in (2, 5):
                time.sleep(0.012)          # longer than dt = 10 ms
            return super().make_step(x)

    rec, plant = rec_plant()
    res = run_loop(plant, Slow(np.zeros(3)), steps=8)
    assert res.deadline_misses >= 2
    assert np.all(res.compute_time[[2, 5]] > 0.01)


def test_realtime_sim_follows_the_wall_clock():
    plant = build_plant("sim", {}, rate=100, realtime=True)
    opened = []                            # the wall clock once the rig is open (its time starts there)
    res = run_loop(plant, Const(np.zeros(6)), steps=20, before_start=lambda p: opened.append(time.monotonic()))
    wall = time.monotonic() - opened[0]
    assert res.realtime
    assert wall >= 0.19                    # 20 ticks of 10 ms cannot take less
    # the rig's simulated time advanced with the wall clock, not by a fixed dt
    assert plant.safe.inner.time == pytest.approx(wall, abs=0.1)


def test_hardware_without_simulated_time_runs_realtime_only():
    rec = RecordingController(2)
    with pytest.raises(InputError, match="wall clock"):
        HardwarePlant(rec, realtime=False)
    assert HardwarePlant(rec).realtime


@pytest.mark.parametrize("bad", [10, 5000, math.nan])
def test_rate_range(bad):
    with pytest.raises((LimitError, InputError)):
        HardwarePlant(RecordingController(2), rate=bad)


def test_arguments_checked():
    rec, plant = rec_plant()
    with pytest.raises(InputError, match="exactly one"):
        run_loop(plant, Const(np.zeros(3)))
    with pytest.raises(InputError, match="steps"):
        run_loop(plant, Const(np.zeros(3)), steps=0)


def test_bare_driver_is_wrapped_in_the_safety_layer(tmp_path):
    rec = RecordingController(2, hi=10e3, clock=FakeClock(), advance=True)
    res = run_loop(rec, Const([1e9, -1e9]), steps=5, rate=100, log=tmp_path / "w.csv")
    assert res.clamps == 10
    assert all(np.all(v <= 10e3) and np.all(v >= -50e3) for v in rec.written())
    assert rec.names()[-2:] == ["vent", "close"]


def test_parquet_log(tmp_path):
    pytest.importorskip("pyarrow")
    rec, plant = rec_plant()
    res = run_loop(plant, Const([1e3, 2e3, 3e3]), steps=7, log=tmp_path / "run.parquet")
    d = read_log(res.log_path)
    assert res.log_path.suffix == ".parquet" and len(d["step"]) == 7
    assert d["ctrl_status"][0] == "ok"
    assert not (tmp_path / "run.parquet.journal.csv").exists()


def test_plot(tmp_path):
    class Est:
        def make_step(self, y):
            return Estimate(t=y.t, pressures=y.pressures, payload=0.4, payload_std=0.05)

    plant = build_plant("sim", {"payload": "0.5"}, ["sim-length"], rate=100)
    res = run_loop(plant, Const(np.full(6, 20e3)), Est(), steps=30, log=tmp_path / "p.csv")
    out = res.plot(tmp_path / "p.png")
    assert out.exists() and out.read_bytes()[:4] == b"\x89PNG"


# --- fault injection ---------------------------------------------------------------------

class CheckFlush(Const):
    """At step k, the log on disk must already hold rows 0..k-1 (flushed per step)."""

    def __init__(self, u, path):
        super().__init__(u)
        self.path = path
        self.rows_seen = []

    def make_step(self, x):
        with open(self.path) as f:
            self.rows_seen.append(max(0, sum(1 for _ in f) - 1))
        return super().make_step(x)


def _assert_fault_handled(rec, log, k_fault, exc_type, res_or_exc):
    assert rec.names()[-2:] == ["vent", "close"], rec.names()[-4:]
    d = read_log(log)
    assert len(d["step"]) == k_fault + 1                 # every step up to and including the fault
    np.testing.assert_array_equal(d["step"], np.arange(k_fault + 1))
    assert d["fault"][-1].startswith(exc_type)
    assert all(f == "" for f in d["fault"][:-1])


@pytest.mark.parametrize("case", ["disconnect", "read_timeout", "garbled", "controller_exception",
                                  "keyboard_interrupt"])
def test_fault_injection_vents_and_keeps_log(tmp_path, case):
    log = tmp_path / f"{case}.csv"
    kw = {}
    if case == "disconnect":
        kw = dict(fail_write_after=6, exc=ConnectionError("cable pulled"))
        k, exc_type = 6, "ConnectionError"
    elif case == "read_timeout":
        kw = dict(fail_read_after=6, exc=TimeoutError("no answer in 50 ms"))
        k, exc_type = 5, "TimeoutError"          # read 0 is the initial measurement
    elif case == "garbled":
        kw = dict(garble_after=4)
        k, exc_type = 3, "HardwareError"
    else:
        k = 7
        exc_type = "RuntimeError" if case == "controller_exception" else "KeyboardInterrupt"
    rec, plant = rec_plant(**kw)

    class Ctrl(CheckFlush):
        def make_step(self, x):
            u = super().make_step(x)
            if case == "controller_exception" and self.calls == 8:
                raise RuntimeError("solver crashed")
            if case == "keyboard_interrupt" and self.calls == 8:
                raise KeyboardInterrupt
            return u

    c = Ctrl(np.full(3, 5e3), log)
    expect = {"disconnect": ConnectionError, "read_timeout": TimeoutError, "garbled": HardwareError,
              "controller_exception": RuntimeError, "keyboard_interrupt": KeyboardInterrupt}[case]
    with pytest.raises(expect) as ei:
        run_loop(plant, c, steps=20, log=log)
    _assert_fault_handled(rec, log, k, exc_type, ei.value)
    assert c.rows_seen == list(range(len(c.rows_seen)))   # flushed before the next step
    if case != "keyboard_interrupt":
        assert ei.value.run_result.rows == k + 1


def test_fault_return_mode_gives_the_partial_result(tmp_path):
    rec, plant = rec_plant(fail_write_after=3)
    res = run_loop(plant, Const(np.zeros(3)), steps=10, log=tmp_path / "f.csv", on_fault="return")
    assert res.fault.startswith("ConnectionError") and res.steps == 3 and res.rows == 4
    assert rec.names()[-2:] == ["vent", "close"]


def test_deadline_overrun_aborts_before_sending(tmp_path):
    """Against the wall clock a step slower than the overrun limit is a fault: its late
    command never reaches the valves."""
    class Hang(Const):
        def make_step(self, x):
            if self.calls == 4:
                time.sleep(0.3)
            return super().make_step(x)

    log = tmp_path / "overrun.csv"
    rec = RecordingController(3)
    plant = HardwarePlant(rec, rate=100, realtime=True)
    with pytest.raises(SafetyError, match="deadline overrun at step 4"):
        run_loop(plant, Hang(np.full(3, 1e3)), steps=10, log=log, overrun_limit=0.2)
    _assert_fault_handled(rec, log, 4, "SafetyError", None)
    assert rec.writes == 4                       # the late command of step 4 was not sent
    assert np.isnan(read_log(log)["sent_1"][-1])


def test_slow_step_in_simulated_time_is_counted_not_fatal(tmp_path):
    """In simulated time nothing waits for the controller: a step slower than the overrun
    limit (the first IPOPT solve, a loaded machine) is a late step, and the summary says the
    controller did not keep up with real time."""
    class Hang(Const):
        def make_step(self, x):
            if self.calls == 4:
                time.sleep(0.3)
            return super().make_step(x)

    rec, plant = rec_plant()
    res = run_loop(plant, Hang(np.full(3, 1e3)), steps=10, log=tmp_path / "slow.csv", overrun_limit=0.2)
    assert res.fault is None and res.steps == 10 and rec.writes == 10
    assert res.deadline_misses >= 1 and res.compute_time[4] > 0.2
    s = res.summary()
    assert s["late_steps"] == res.deadline_misses and s["keeps_real_time"] is False
    assert "could not keep up with real time" in res.real_time_note()
    assert read_log(tmp_path / "slow.csv")["miss"][4] == 1


def test_stuck_sensor_detected(tmp_path):
    class Stuck:
        keys = ("alpha",)
        stuck_after = 5

        def __init__(self):
            self.n = 0

        def open(self):
            pass

        def close(self):
            self.closed = True

        def read(self):
            self.n += 1
            return {"alpha": 0.1 + 1e-3 * self.n if self.n < 4 else 0.2}

    s = Stuck()
    rec, plant = rec_plant(sensors=[("imu", s)])
    log = tmp_path / "stuck.csv"
    with pytest.raises(SafetyError, match="sensor imu is stuck"):
        run_loop(plant, Const(np.zeros(3)), steps=30, log=log)
    # reads 4..8 are identical: the fifth identical reading (the 8th read) trips, after step 6
    _assert_fault_handled(rec, log, 6, "SafetyError", None)
    assert s.closed


def test_non_finite_sensor_values_skipped_not_zeroed():
    class Flaky:
        keys = ("length",)

        def __init__(self):
            self.n = 0

        def open(self):
            pass

        def close(self):
            pass

        def read(self):
            self.n += 1
            return {"length": math.nan if self.n % 2 else 0.3}

    rec, plant = rec_plant(sensors=[Flaky()])
    with plant:
        y1 = plant.measure()
        y2 = plant.measure()
    assert "length" not in y1.sensors and y2.sensors["length"] == 0.3
    assert plant.sensor_rejects == 1


def test_run_convenience_uses_the_sim_by_default(tmp_path):
    res = run(Const(np.full(6, 10e3)), options={"seed": "1"}, sensors=["sim-tip"], steps=10,
              log=tmp_path / "c.csv")
    assert res.steps == 10
    assert "sens_x" in read_log(tmp_path / "c.csv")


def test_garbage_controller_never_reaches_the_rig_outside_limits(tmp_path):
    """A controller emitting huge, negative and occasionally NaN commands: the rig sees only safe values."""
    rng = np.random.default_rng(5)

    class Garbage(Const):
        def make_step(self, x):
            super().make_step(x)
            return rng.choice([1e12, -1e12, 3e5, -2e5, 0.0], size=6) * rng.uniform(0, 1, 6)

    plant = build_plant("sim", {"seed": "2"}, rate=500)
    res = run_loop(plant, Garbage(np.zeros(6)), steps=1000, log=tmp_path / "g.csv")
    rig = plant.safe.inner
    assert rig.writes == 1000 and rig.out_of_limits == 0
    assert res.clamps > 0
    d = read_log(tmp_path / "g.csv")
    sent = np.stack([d[f"sent_{i + 1}"] for i in range(6)], axis=1)
    assert np.all(sent <= 200e3) and np.all(sent >= -100e3)
    assert np.all(np.abs(np.diff(sent, axis=0)) <= 2e6 / 500 + 1e-6)   # slew 2 MPa/s at 500 Hz


def test_truth_columns_and_observer(tmp_path):
    rows = []
    plant = build_plant("sim", {"payload": "0.9", "pressure_noise": "0"}, ["sim-length"], rate=100)
    run_loop(plant, Const(np.full(6, 30e3)), steps=50, log=tmp_path / "t.csv", observer=rows.append)
    d = read_log(tmp_path / "t.csv")
    assert [r["step"] for r in rows] == list(range(50))
    assert np.all(d["true_payload"] == 0.9)
    # the encoder reads the true length to within half its 1 mm resolution
    assert np.all(np.abs(d["sens_length"] - d["true_length"]) <= 0.5e-3 + 1e-12)
    # tip on the constant-curvature arc: |tip| <= length
    tip = np.stack([d["true_x"], d["true_y"], d["true_z"]], axis=1)
    assert np.all(np.linalg.norm(tip, axis=1) <= d["true_length"] + 1e-12)
    assert rows[-1]["true_p_1"] == pytest.approx(d["true_p_1"][-1])
    res = run_loop(build_plant("sim", {}, rate=100), Const(np.zeros(6)), steps=3,
                   log=tmp_path / "n.csv", log_truth=False)
    assert not any(k.startswith("true_") for k in read_log(res.log_path))


def test_wall_clock_grid_lateness_and_skipped_ticks():
    """Fake wall clock: a step that overruns by 1.5 periods is late by 15 ms, one tick is
    skipped, and the grid keeps its phase (ticks stay on multiples of dt)."""
    wall = FakeClock()

    class Work(Const):
        def make_step(self, x):
            wall.advance(0.025 if self.calls == 3 else 0.003)
            return super().make_step(x)

    rec = RecordingController(2)
    plant = HardwarePlant(rec, rate=100, realtime=True, wall_clock=wall, sleep=wall.advance)
    res = run_loop(plant, Work(np.zeros(2)), steps=8)
    assert res.deadline_misses == 1 and plant.skipped_ticks == 1
    np.testing.assert_allclose(res.lateness, [0, 0, 0, 0.015, 0, 0, 0, 0], atol=1e-12)
    # step 3 should end on the tick at 0.04 s, ends at 0.055 s (tick 0.05 skipped), step 4 on 0.06 s
    assert wall.t == pytest.approx(0.09)


def test_real_ctrl_c_vents_closes_and_keeps_the_log(tmp_path):
    """SIGINT to a process running a wall-clock loop: vent and close reach the driver, the log
    holds every step up to the interrupted one."""
    import os
    import subprocess
    import sys
    import textwrap

    journal, log = tmp_path / "journal.txt", tmp_path / "run.csv"
    script = textwrap.dedent(f"""
        import numpy as np
        from softctl.loop import run_loop

        class Journal:
            n_channels = 2
            limits = (np.zeros(2), np.full(2, 1e5))
            def _j(self, s):
                with open({str(journal)!r}, "a") as f:
                    f.write(s + "\\n")
            def open(self): self._j("open")
            def close(self): self._j("close")
            def write(self, p): self._j("write")
            def read(self): return np.zeros(2)
            def vent(self): self._j("vent")

        class C:
            def make_step(self, x):
                return np.full(2, 1e4)

        run_loop(Journal(), C(), steps=100000, rate=100, log={str(log)!r})
        """)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.Popen([sys.executable, "-c", script], env=env, stderr=subprocess.PIPE, text=True)
    _, err = interrupt_when(proc, lambda: log.exists() and log.read_text().count("\n") > 10, wait=30, timeout=30)
    assert proc.returncode != 0 and "Interrupted: SIGINT (Ctrl-C) after step" in err
    calls = journal.read_text().split()
    assert calls[:2] == ["open", "vent"] and calls[-2:] == ["vent", "close"]
    d = read_log(log)
    n = len(d["step"])
    assert n > 10
    np.testing.assert_array_equal(d["step"], np.arange(n))
    assert d["fault"][-1] == f"Interrupted: SIGINT (Ctrl-C) after step {n - 1}"
    assert calls.count("write") == n                 # the interrupted step finished and was logged


@pytest.mark.parametrize("presses", [1, 2])
def test_ctrl_c_in_process_first_finishes_the_step_second_interrupts(tmp_path, presses):
    import os
    import signal

    class Presser(Const):
        def make_step(self, x):
            if self.calls == 5:
                for _ in range(presses):
                    os.kill(os.getpid(), signal.SIGINT)
                    time.sleep(0.01)           # let the handler run
            return super().make_step(x)

    rec, plant = rec_plant()
    handler_before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        run_loop(plant, Presser(np.zeros(3)), steps=50, log=tmp_path / "i.csv")
    assert signal.getsignal(signal.SIGINT) is handler_before
    d = read_log(tmp_path / "i.csv")
    assert len(d["step"]) == 6 and rec.names()[-2:] == ["vent", "close"]
    if presses == 1:     # step 5 completed: command sent, then stopped
        assert d["fault"][-1] == "Interrupted: SIGINT (Ctrl-C) after step 5"
        assert rec.writes == 6
    else:                # the second press interrupted step 5 inside the controller
        assert d["fault"][-1] == "Interrupted: SIGINT (Ctrl-C), a second request: interrupted at once"
        assert rec.writes == 5


def test_keys_first_seen_later_go_to_the_extra_column(tmp_path):
    import json as _json

    class Growing(Const):
        def make_step(self, x):
            u = super().make_step(x)
            if self.calls > 2:
                self.info["late_key"] = self.calls
            return u

    rec, plant = rec_plant()
    run_loop(plant, Growing(np.zeros(3)), steps=4, log=tmp_path / "x.csv")
    d = read_log(tmp_path / "x.csv")
    assert "ctrl_late_key" not in d
    assert d["extra"][:2].tolist() == ["", ""]
    assert [_json.loads(e)["ctrl_late_key"] for e in d["extra"][2:]] == [3, 4]


def test_example_open_loop_script_runs(tmp_path):
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "ex.png"
    r = subprocess.run([sys.executable, str(root / "examples" / "sim_rig_open_loop.py"), str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert out.exists() and r.stdout.startswith("1200 steps, ")
    tip_err_mm = float(r.stdout.split("tip error     median ")[1].split(" mm")[0])
    assert 0.5 < tip_err_mm < 50          # the hidden payload and offsets are visible, not absurd


def test_a_plant_runs_twice_time_restarts_rig_time_continues(tmp_path):
    plant = build_plant("sim", {}, ["sim-length"], rate=100)
    run_loop(plant, Const(np.full(6, 20e3)), steps=10)
    res = run_loop(plant, Const(np.full(6, 20e3)), steps=10, log=tmp_path / "2.csv")
    d = read_log(res.log_path)
    np.testing.assert_allclose(d["t"], np.arange(10) * 0.01, atol=1e-12)
    assert plant.safe.inner.time == pytest.approx(0.2)
    # the second run starts vented and ramps again (slew 2 MPa/s: 20 kPa per 10 ms step)
    assert d["sent_1"][0] == 0.0 and d["sent_1"][1] == pytest.approx(20e3)


# --- stops, vents, sensor health, log integrity (issue 10) ----------------------------------

@pytest.mark.parametrize("signame", ["SIGTERM", "SIGHUP"])
def test_sigterm_and_sighup_stop_like_ctrl_c_after_the_step(tmp_path, signame):
    import os
    import signal

    from softctl.stopping import Interrupted

    sig = getattr(signal, signame)

    class Killer(Const):
        def make_step(self, x):
            if self.calls == 3:
                os.kill(os.getpid(), sig)
                time.sleep(0.01)
            return super().make_step(x)

    rec, plant = rec_plant()
    before = signal.getsignal(sig)
    with pytest.raises(Interrupted) as ei:
        run_loop(plant, Killer(np.full(3, 1e3)), steps=50, log=tmp_path / "s.csv")
    assert ei.value.signum == sig and ei.value.exit_status == 128 + sig
    assert signal.getsignal(sig) is before
    res = ei.value.run_result
    assert res.stop_signal == signame and res.steps == 4 and res.vent_failure is None
    d = read_log(tmp_path / "s.csv")
    assert d["fault"][-1] == f"Interrupted: {signame} after step 3" and len(d["step"]) == 4
    assert rec.names()[-2:] == ["vent", "close"]


class VentFails(RecordingController):
    """A driver whose vent raises the first ``fails`` times after it was pressurised."""

    def __init__(self, fails, **kw):
        super().__init__(3, clock=FakeClock(), advance=True, **kw)
        self.fails = fails

    def vent(self):
        if np.any(self.setpoint) and self.fails > 0:
            self.fails -= 1
            self._log("vent-failed")
            raise HardwareError("valve driver did not answer")
        super().vent()


def test_a_failing_vent_is_retried_until_it_succeeds(tmp_path):
    rec = VentFails(2)
    plant = HardwarePlant(rec, rate=100, safety=SafetyConfig(thread=False), sleep=lambda s: None)
    res = run_loop(plant, Const(np.full(3, 5e3)), steps=5, log=tmp_path / "v.csv")
    assert rec.names()[-4:] == ["vent-failed", "vent-failed", "vent", "vent"] and rec.names()[-1:] == ["close"] \
        or rec.names()[-5:] == ["vent-failed", "vent-failed", "vent", "vent", "close"]
    # the safety layer tries each vent twice (VENT_TRIES): the plant's first attempt saw both
    # failures, its second went through
    assert np.all(rec.setpoint == 0) and res.vent_failure is None and plant.vent_attempts == 2


def test_a_vent_that_always_fails_is_said_loudly(tmp_path):
    from softctl.hardware.plant import VentFailed

    rec = VentFails(10 ** 6)
    plant = HardwarePlant(rec, rate=100, safety=SafetyConfig(thread=False), sleep=lambda s: None)
    with pytest.raises(VentFailed, match=r"VENT FAILED, the device may still be pressurised: 3 attempts") as ei:
        run_loop(plant, Const(np.full(3, 5e3)), steps=5, log=tmp_path / "v.csv")
    from softctl.hardware.plant import VENT_PAUSES
    from softctl.hardware.safety import VENT_TRIES

    # the plant's attempts, each tried VENT_TRIES times by the safety layer, then close's own vent
    assert rec.names().count("vent-failed") == VENT_TRIES * (len(VENT_PAUSES) + 1) and rec.names()[-1] == "close"
    res = ei.value.run_result
    assert res.vent_failure.startswith("VENT FAILED") and res.steps == 5
    d = read_log(tmp_path / "v.csv")
    assert d["step"][:5].tolist() == [0, 1, 2, 3, 4] and np.isnan(d["step"][5])
    assert d["fault"][-1].startswith("VentFailed: VENT FAILED") and all(f == "" for f in d["fault"][:-1])


class Scripted:
    """A sensor returning ``script(n)`` on read n (declares ``keys``)."""

    def __init__(self, keys, script):
        self.keys, self.script, self.n = keys, script, 0

    def open(self):
        pass

    def close(self):
        pass

    def read(self):
        self.n += 1
        return self.script(self.n)


@pytest.mark.parametrize("script, what", [
    (lambda n: {"length": 0.3 + 1e-3 * n} if n < 20 else {"length": math.nan}, "5 non-finite values"),
    (lambda n: {"length": 0.3 + 1e-3 * n} if n < 20 else {}, "nothing returned"),
])
def test_a_silent_sensor_is_a_fault_after_silent_time(tmp_path, script, what):
    from softctl.hardware.plant import SensorHealth

    s = Scripted(("length",), script)
    rec = RecordingController(3, clock=FakeClock(), advance=True)
    plant = HardwarePlant(rec, [("enc", s)], rate=100, safety=SafetyConfig(thread=False),
                          health=SensorHealth(silent_time=0.05))
    log = tmp_path / "silent.csv"
    with pytest.raises(SafetyError, match=r"sensor enc is silent: no finite value for 0.05 s") as ei:
        run_loop(plant, Const(np.zeros(3)), steps=100, log=log)
    # read 19 (t = 0.18 s) was the last good one; reads 20..24 are bad, and read 24 (the end of
    # step 22, t = 0.23 s) is 0.05 s later: step 22 sent its command, then the fault
    d = read_log(log)
    assert ei.value.run_result.steps == len(d["step"]) == 23
    assert d["fault"][-1].startswith("SafetyError: sensor enc is silent") and d["fault"][-2] == ""
    assert np.isnan(d["sens_length"][19:]).all() and np.isfinite(d["sens_length"][:19]).all()
    assert what in str(ei.value)
    if what.endswith("values"):
        assert ei.value.run_result.sensor_rejects_by_key == {"enc.length": 5}
        assert d["sensor_rejects"][-1] == 5 and d["sensor_rejects"][17:19].tolist() == [0, 1]   # read 20: NaN
    assert rec.names()[-2:] == ["vent", "close"]


def test_a_frozen_encoder_is_caught_once_the_arm_moves_the_way_it_measures(tmp_path):
    """The sim rig's 1 mm length encoder frozen at 0.5 s: no alarm while the arm only turns its
    bending plane at constant mean pressure (the length really does not change), a fault once
    the mean pressure moves by stuck_motion."""
    def cmd(t):
        phase = 2 * np.pi * np.arange(6) / 6 + 4 * t
        ramp = 0.0 if t < 3.0 else 40e3 * (t - 3.0)         # from 3 s on the mean pressure rises
        return 60e3 + 50e3 * np.cos(phase) + ramp

    class Program(Const):
        def make_step(self, x):
            super().make_step(x)
            return cmd(float(x.t))

    plant = build_plant("sim", {"seed": "4"}, [("sim-length", {"freeze_at": "0.5"})], rate=100)
    log = tmp_path / "frozen.csv"
    with pytest.raises(SafetyError, match="sensor sim-length is stuck: length = .* unchanged .* mean pressure"):
        run_loop(plant, Program(np.zeros(6)), duration=8.0, log=log)
    d = read_log(log)
    t_fault = d["t"][-1]
    # stuck_motion 20 kPa of mean pressure at 40 kPa/s: 0.5 s into the ramp (plus the valves' lag)
    assert 3.4 < t_fault < 4.2
    # the same program with a working encoder runs to the end
    plant = build_plant("sim", {"seed": "4"}, ["sim-length"], rate=100)
    res = run_loop(plant, Program(np.zeros(6)), duration=8.0)
    assert res.fault is None and res.steps == 800


def test_sensor_health_settings_have_ranges():
    from softctl.hardware.plant import SensorHealth

    assert SensorHealth() == SensorHealth(0.5, 2.0, 20e3)
    for kw, match in [({"silent_time": 0}, "silent_time = 0"), ({"stuck_time": math.inf}, "stuck_time = inf"),
                      ({"stuck_motion": 1.0}, r"stuck_motion = 1.0 Pa is outside \[100, 1e\+06\] Pa")]:
        with pytest.raises(LimitError, match=match):
            SensorHealth(**kw)
    with pytest.raises(InputError, match="unknown sensor health option 'silent'"):
        SensorHealth.from_options({"silent": "1"})
    assert SensorHealth.from_options({"stuck_time": "5"}).stuck_time == 5.0


def test_read_log_refuses_a_cut_or_short_last_row_naming_its_line(tmp_path):
    from softctl.errors import FileFormatError

    rec, plant = rec_plant()
    run_loop(plant, Const(np.zeros(3)), steps=4, log=tmp_path / "ok.csv")
    text = (tmp_path / "ok.csv").read_bytes()
    assert len(read_log(tmp_path / "ok.csv")["step"]) == 4
    cut = tmp_path / "cut.csv"
    cut.write_bytes(text[:-25])
    with pytest.raises(FileFormatError, match=r"cut.csv line 5: the last row is cut"):
        read_log(cut)
    short = tmp_path / "short.csv"
    short.write_bytes(text + b"4,0.04\r\n")
    with pytest.raises(FileFormatError, match=r"short.csv line 6: 2 cells, the header has"):
        read_log(short)


def test_log_rows_are_whole_at_a_file_size_limit(tmp_path):
    """A real file-size limit (RLIMIT_FSIZE, in a subprocess): the file ends on a whole row, the
    run stops as a fault and vents, and the final fault row took the place of the cut one."""
    import subprocess
    import sys
    import textwrap

    log = tmp_path / "full.csv"
    script = textwrap.dedent(f"""
        import resource, sys
        import numpy as np
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from _hw_doubles import FakeClock, RecordingController
        from softctl.hardware import HardwarePlant, SafetyConfig
        from softctl.loop import LogWriteError, run_loop

        class C:
            def make_step(self, x):
                return np.full(3, 1e3)

        rec = RecordingController(3, clock=FakeClock(), advance=True)
        plant = HardwarePlant(rec, rate=100, safety=SafetyConfig(thread=False))
        resource.setrlimit(resource.RLIMIT_FSIZE, (5000, 5000))
        try:
            run_loop(plant, C(), steps=1000, log={str(log)!r})
        except LogWriteError as e:
            print(e.run_result.steps, rec.names()[-2:], e)
        """)
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                       env={**__import__("os").environ, "PYTHONPATH": str(Path(__file__).parents[1])})
    assert r.returncode == 0, r.stderr
    assert "['vent', 'close']" in r.stdout and "File too large" in r.stdout
    d = read_log(log)
    assert log.stat().st_size <= 5000
    steps = d["step"][:-1]
    np.testing.assert_array_equal(steps, np.arange(steps.size))
    assert np.isnan(d["step"][-1]) and d["fault"][-1].startswith("LogWriteError")


def test_log_paths_never_through_a_link_nor_a_missing_folder_nor_an_existing_file(tmp_path):
    rec, plant = rec_plant()
    target = tmp_path / "params.toml"
    target.write_text("keep = 1\n")
    link = tmp_path / "link.csv"
    link.symlink_to(target)
    with pytest.raises(InputError, match="symbolic link"):
        run_loop(plant, Const(np.zeros(3)), steps=2, log=link)
    with pytest.raises(InputError, match="folder .* does not exist"):
        run_loop(plant, Const(np.zeros(3)), steps=2, log=tmp_path / "nope" / "run.csv")
    run_loop(plant, Const(np.zeros(3)), steps=2, log=tmp_path / "run.csv")
    with pytest.raises(InputError, match="exists"):
        run_loop(plant, Const(np.zeros(3)), steps=2, log=tmp_path / "run.csv", overwrite=False)
    assert target.read_text() == "keep = 1\n" and rec.writes == 2       # nothing ran for the refusals


def test_recorded_columns_are_the_logged_values(tmp_path):
    rec, plant = rec_plant()
    res = run_loop(plant, Const(np.full(3, 2e3)), steps=30, log=tmp_path / "r.csv",
                   record=["t", "sent_1", "ctrl_solve_time", "nonexistent"])
    d = read_log(tmp_path / "r.csv")
    assert res.recorded["t"].dtype == np.float64 and res.recorded["sent_1"].dtype == np.float32
    np.testing.assert_array_equal(res.recorded["t"], d["t"])
    np.testing.assert_allclose(res.recorded["sent_1"], d["sent_1"], rtol=1e-7)
    np.testing.assert_allclose(res.recorded["ctrl_solve_time"], d["ctrl_solve_time"], rtol=1e-6)
    assert np.all(np.isnan(res.recorded["nonexistent"]))


def test_a_wall_clock_run_freezes_the_heap_it_started_with_and_only_that_run():
    """loop._freeze_heap: during a wall-clock run the objects alive at its start are frozen
    (collections scan only what the loop allocates); afterwards nothing stays frozen; a
    simulated-time run, or a program that froze its own heap, is left alone."""
    import gc

    class Probe(Const):
        seen: list = []

        def make_step(self, x):
            Probe.seen.append(gc.get_freeze_count())
            return super().make_step(x)

    assert gc.get_freeze_count() == 0
    Probe.seen = []
    run_loop(build_plant("sim", {}, rate=100, realtime=True), Probe(np.zeros(6)), steps=3)
    assert len(Probe.seen) == 3 and min(Probe.seen) > 0
    assert gc.get_freeze_count() == 0

    Probe.seen = []
    run_loop(build_plant("sim", {}, rate=100), Probe(np.zeros(6)), steps=3)
    assert Probe.seen == [0, 0, 0]

    gc.freeze()                            # the program's own policy
    try:
        Probe.seen = []
        run_loop(build_plant("sim", {}, rate=100, realtime=True), Probe(np.zeros(6)), steps=3)
        # still frozen at the end: the run did not unfreeze what it had not frozen
        assert min(Probe.seen) > 0 and gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()
