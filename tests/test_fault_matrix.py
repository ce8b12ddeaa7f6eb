"""The fault matrix (issue 10): every way a hardware run can end badly, run as a user runs it.

Each case starts ``softctl track`` (or ``hw check`` / ``hw identify``) in a subprocess on the
``modbus`` driver against a real pymodbus server on 127.0.0.1 (:class:`JournalTerminal`), injects
one fault, and asserts from the *device side* -- the terminal's own journal of every register
write, stamped with the system-wide monotonic clock -- that it was vented and how long after the
fault the vent arrived, then that the log parses and is complete up to a final fault row, the
exit status, and the one line on stderr.

Stated bounds (README "Stops, faults and the log"):

* a stop signal: the vent is sent at most one step after the request: within ``dt`` plus the
  step's compute time, which the loop caps at ``overrun_limit`` (default the watchdog period,
  1 s), plus the driver's call: ``VENT_BOUND_STOP = dt + 1 s``;
* a silent sensor (NaN or nothing, forever): within ``silent_time`` (0.5 s) of its last
  finite value, plus one step;
* a stuck sensor: ``stuck_time`` (2 s) after it froze once the arm has moved as it measures
  (``stuck_motion``, 20 kPa of mean pressure for a length encoder), plus one step;
* a fault raised in a step (a plug-in's exception, a full disk): at once, within one step plus
  the vent's own retries (:data:`softctl.hardware.plant.VENT_PAUSES`);
* a sensor read that hangs: the safety layer's watchdog thread, 1-1.25 watchdog periods after
  the last command.

Sensor faults come from a throwaway sensor plug-in registered through an entry point
(a ``.dist-info`` folder on ``PYTHONPATH``, as an installed package would be), which journals
when its fault began.
"""
from __future__ import annotations

import json
import logging
import os
import resource
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from _modbus_peer import ModbusPeer

pytest.importorskip("pymodbus")
logging.getLogger("pymodbus").setLevel(logging.CRITICAL)

ROOT = Path(__file__).resolve().parents[1]
N = 6
RATE = 50.0
DT = 1.0 / RATE
WATCHDOG = 1.0                       # the safety layer's default period: the loop's overrun limit
VENT_BOUND_STOP = DT + WATCHDOG      # a stop request: at most one step, capped by the overrun limit
SILENT_TIME, STUCK_TIME = 0.5, 2.0   # the sensor-health defaults
SLACK = 0.5                          # a loaded machine: the driver's call and the scheduler


class JournalTerminal(ModbusPeer):
    """A six-channel valve terminal (holding registers 0..5 in, input registers 0..5 out: the
    set-point in mbar, reached at once) that journals every write with ``time.monotonic()``.

    ``refuse_vents``: all-zero writes refused (Modbus exception 4) this many times once the
    terminal has been pressurised (``float("inf")``: always), a terminal that cannot vent.
    """

    def __init__(self, refuse_vents: float = 0):
        super().__init__(unit=1)
        self.writes: list[tuple[float, tuple[int, ...]]] = []
        self.refused = 0
        self.refuse_vents = refuse_vents
        self.holding = [0] * N
        self.armed = False
        self._lock = threading.Lock()

    def simdata(self):
        from pymodbus.simulator import DataType, SimData

        bits = [SimData(0, count=16, datatype=DataType.BITS)]
        regs = [SimData(0, count=64, values=0, datatype=DataType.REGISTERS)]
        return (bits, list(bits), list(regs), [SimData(0, count=64, datatype=DataType.REGISTERS)])

    def on_request(self, fc, start, address, count, regs, values):
        from pymodbus.constants import ExcCodes

        with self._lock:
            if values is not None and fc in (6, 16):
                new = list(self.holding)
                for k, v in enumerate(values):
                    if address + k < N:
                        new[address + k] = v
                if not any(new) and self.armed and self.refused < self.refuse_vents:
                    self.refused += 1
                    return ExcCodes.DEVICE_FAILURE
                self.holding = new
                self.armed |= any(new)
                self.writes.append((time.monotonic(), tuple(new)))
            elif fc == 4:
                for a in range(address, address + count):
                    regs[a - start] = self.holding[a] if a < N else 0
        return None

    def vents(self, after: float = -1.0) -> list[float]:
        """Times of the writes that set every channel to 0 after a pressurised state."""
        out, prev = [], None
        for t, v in self.writes:
            if not any(v) and prev is not None and any(prev) and t > after:
                out.append(t)
            prev = v
        return out

    @property
    def vented(self) -> bool:
        return not any(self.holding)


@pytest.fixture
def terminal():
    made = []

    def make(**kw):
        t = JournalTerminal(**kw).start()
        made.append(t)
        return t

    yield make
    for t in made:
        t.stop()


_SENSOR = '''
"""Fault-injection length encoder (test plug-in): the length of an ExtenSA arm with the measured
pressures (eq. 18, nominal parameters, 1 mm steps) until ``at`` s after open, then the fault
named by ``mode``; journals the monotonic time the fault began, the time of the last good
reading and the time its value last changed before that (a 1 mm encoder can hold one value for
a while before the fault)."""
import time


class FaultSensor:
    def __init__(self, controller=None, mode: str = "ok", at: float = 1.0, journal: str = ""):
        self.controller = controller
        self.mode, self.at, self.journal = mode, float(at), journal
        self.t0 = None
        self.began = False
        self.last = 0.25
        self.changed = self.good = None

    def _length(self):
        p = self.controller.read()
        return round((0.25 + 2.8e-3 * float(sum(p)) / (6 * 1900.0)) * 1000) / 1000

    def open(self):
        self.t0 = time.monotonic()

    def close(self):
        pass

    def read(self):
        t = time.monotonic() - self.t0
        if t < self.at or self.mode == "ok":
            x = self._length()
            if x != self.last or self.changed is None:
                self.changed = time.monotonic()
            self.last, self.good = x, time.monotonic()
            return {"length": self.last}
        if not self.began:
            self.began = True
            if self.journal:
                with open(self.journal, "w") as f:
                    f.write(f"{time.monotonic()!r} {self.good!r} {self.changed!r}")
        if self.mode == "nan":
            return {"length": float("nan")}
        if self.mode == "silent":
            return {}
        if self.mode == "stuck":
            return {"length": self.last}
        if self.mode == "raise":
            raise RuntimeError("sensor bus error 0x5a")
        if self.mode == "hang":
            self.mode = "ok"
            time.sleep(1.6)
            return {"length": self.last}
        raise ValueError(self.mode)
'''


@pytest.fixture(scope="module")
def plugin_path(tmp_path_factory):
    """A folder with the sensor module and a ``.dist-info`` registering it as ``fault-length``."""
    d = tmp_path_factory.mktemp("plugin")
    (d / "softctl_faultsensor.py").write_text(_SENSOR)
    info = d / "softctl_faultsensor-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: softctl-faultsensor\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[softctl.sensors]\nfault-length = softctl_faultsensor:FaultSensor\n")
    return d


def _modbus(t) -> list[str]:
    return ["--controller", "modbus", "--opt", "host=127.0.0.1", "--opt", f"port={t.port}",
            "--opt", "timeout=0.3", "--opt", "retries=0", "--opt", "backoff=0.01"]


def _start(args, plugin_path=None, fsize=None):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(p) for p in (plugin_path, ROOT) if p is not None] + [os.environ.get("PYTHONPATH", "")]))

    def limit():
        if fsize is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))

    return subprocess.Popen([sys.executable, "-m", "softctl.cli.main", *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=limit)


def _wait_rows(log: Path, rows: int, proc, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            out, err = proc.communicate()
            raise AssertionError(f"exited early ({proc.returncode}): {err}")
        if log.exists() and log.read_bytes().count(b"\n") > rows:
            return
        time.sleep(0.02)
    raise AssertionError("the run did not start in time")


def _finish(proc, timeout: float = 60.0):
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, out, err


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]


def _track(t, log, *extra, duration=60):
    return ["track", "extensa", *_modbus(t), "--rate", f"{RATE:g}", "--duration", str(duration),
            "--log", str(log), "--json", *extra]


def _check_log(log: Path, fault_start: str, fault_rows: int = 1) -> dict:
    """The log parses (whole rows), its steps run 0, 1, ... and it ends on the fault row(s)."""
    from softctl.loop import read_log

    d = read_log(log)
    steps = d["step"][np.isfinite(d["step"])]
    np.testing.assert_array_equal(steps, np.arange(steps.size))     # whole, in order
    assert str(d["fault"][-1]).startswith(fault_start), d["fault"][-1]
    assert all(f == "" for f in d["fault"][:-fault_rows])
    return d


# -- stop signals ---------------------------------------------------------------------------

@pytest.mark.parametrize("sig, presses", [(signal.SIGINT, 1), (signal.SIGTERM, 1), (signal.SIGHUP, 1),
                                          (signal.SIGINT, 2)])
def test_stop_signal_vents_logs_and_reports(terminal, tmp_path, sig, presses):
    t = terminal()
    log = tmp_path / "run.csv"
    proc = _start(_track(t, log))
    _wait_rows(log, 40, proc)
    sent = time.monotonic()
    for _ in range(presses):
        proc.send_signal(sig)
        time.sleep(0.002)
    code, out, err = _finish(proc)
    name = signal.Signals(sig).name
    assert code == 128 + sig
    line = _one_line(err)
    assert line.startswith(f"softctl: stopped by {name}") and "vented and closed" in line and str(log) in line
    assert t.vented
    vents = t.vents(after=sent)
    assert vents and vents[0] - sent <= VENT_BOUND_STOP + SLACK, vents[0] - sent
    d = _check_log(log, f"Interrupted: {name}")
    s = json.loads(out)
    assert s["stop_signal"] == name and s["steps"] > 0 and s["vent_failure"] is None
    assert s["log_rows"] == len(d["step"])
    if presses == 1:
        assert line.startswith(f"softctl: stopped by {name}") and " after step " in line


def _sigterm_once_pressurised(t, proc):
    """SIGTERM 0.2 s after the terminal first held a pressure; returns (sent, code, out, err)."""
    deadline = time.monotonic() + 60
    while not any(any(v) for _, v in t.writes) and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.2)
    sent = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    return (sent, *_finish(proc))


def test_sigterm_during_hw_check_vents_and_reports(terminal):
    t = terminal()
    proc = _start(["hw", "check", *_modbus(t), "--settle", "30", "--json"])
    sent, code, out, err = _sigterm_once_pressurised(t, proc)
    assert code == 143
    assert _one_line(err).startswith("softctl: stopped by SIGTERM")
    assert t.vented and t.vents(after=sent)[0] - sent <= VENT_BOUND_STOP + SLACK
    rep = json.loads(out)
    assert rep["ok"] is False and rep["stop_signal"] == "SIGTERM" and rep["opened"]


def test_sigterm_during_hw_identify_vents_and_reports(terminal, plugin_path):
    t = terminal()
    proc = _start(["hw", "identify", "extensa", *_modbus(t), "--sensor", "fault-length", "--settle", "3",
                   "--json"], plugin_path)
    sent, code, out, err = _sigterm_once_pressurised(t, proc)
    assert code == 143
    assert _one_line(err).startswith("softctl: stopped by SIGTERM")
    assert t.vented and t.vents(after=sent)[0] - sent <= VENT_BOUND_STOP + SLACK
    rep = json.loads(out)
    assert rep["stop_signal"] == "SIGTERM" and rep["channels_started"] >= 1


# -- faults in a step -----------------------------------------------------------------------

@pytest.mark.parametrize("mode, start, bound, match", [
    ("nan", "SafetyError: sensor fault-length is silent", SILENT_TIME + DT, "is silent"),
    ("silent", "SafetyError: sensor fault-length is silent", SILENT_TIME + DT, "is silent"),
    ("stuck", "SafetyError: sensor fault-length is stuck", STUCK_TIME + 2.0, "is stuck"),
    ("raise", "RuntimeError: sensor bus error", DT, "RuntimeError: sensor bus error 0x5a"),
    # a read that hangs 1.6 s: the watchdog thread vents 1-1.25 periods after the last command
    ("hang", "SafetyError: command refused: the watchdog vented", 1.25 * WATCHDOG + DT, "the watchdog vented"),
])
def test_sensor_and_step_faults_vent_within_their_bound(terminal, tmp_path, plugin_path, mode, start, bound,
                                                        match):
    t = terminal()
    log, began = tmp_path / "run.csv", tmp_path / "began"
    proc = _start(_track(t, log, "--sensor", "fault-length", "--sensor-opt", f"mode={mode}",
                         "--sensor-opt", "at=1.5", "--sensor-opt", f"journal={began}"), plugin_path)
    code, out, err = _finish(proc, timeout=120)
    assert code == 2, err
    line = _one_line(err)
    assert line.startswith("softctl: error: ") and match in line and "vented and closed" in line
    assert t.vented
    t_fault, t_good, t_changed = map(float, began.read_text().split())
    vent = t.vents(after=t_fault)[0]
    assert vent - t_fault <= bound + SLACK, vent - t_fault
    if mode in ("nan", "silent"):
        # not before the stated time either, timed from the last good reading
        assert vent - t_good >= SILENT_TIME - DT
    if mode == "stuck":
        # the health check times a value from when it last changed, which may be before the fault
        assert vent - t_changed >= STUCK_TIME - DT
    d = _check_log(log, start)
    s = json.loads(out)
    assert s["fault"].startswith(start) and s["steps"] >= 60
    if mode == "nan":
        rejected = int(np.nansum(np.isnan(d["sens_length"][d["t"] >= 1.5])))
        assert s["sensor_rejects"] == s["sensor_rejects_by_key"]["fault-length.length"] >= rejected - 1
        assert d["sensor_rejects"][-2] == s["sensor_rejects"] or d["sensor_rejects"][-1] == s["sensor_rejects"]


def test_full_disk_row_writes_whole_vents_and_ends_as_a_fault(terminal, tmp_path):
    t = terminal()
    log = tmp_path / "run.csv"
    proc = _start(_track(t, log), fsize=60_000)
    code, out, err = _finish(proc, timeout=120)
    assert code == 2, err
    line = _one_line(err)
    assert line.startswith(f"softctl: error: {log}: writing the log failed: File too large")
    assert t.vented and t.vents()
    d = _check_log(log, "LogWriteError")          # whole rows, then the fault row (it fits: it is short)
    assert log.stat().st_size <= 60_000 and np.isnan(d["step"][-1])
    assert json.loads(out)["fault"].startswith("LogWriteError")


# -- vents that fail ------------------------------------------------------------------------

def test_a_vent_that_never_succeeds_is_said_loudly(terminal, tmp_path):
    t = terminal(refuse_vents=float("inf"))
    log = tmp_path / "run.csv"
    proc = _start(_track(t, log))
    _wait_rows(log, 30, proc)
    proc.send_signal(signal.SIGTERM)
    code, out, err = _finish(proc)
    assert code == 3
    line = _one_line(err)
    assert line.startswith("softctl: error: VENT FAILED, the device may still be pressurised: 3 attempts")
    assert "Interrupted: SIGTERM" in line
    assert not t.vented and t.refused >= 4           # 3 retried vents + the close's own
    d = _check_log(log, "VentFailed: VENT FAILED", fault_rows=2)
    assert str(d["fault"][-2]).startswith("Interrupted: SIGTERM")
    s = json.loads(out)
    assert s["vent_failure"].startswith("VENT FAILED") and s["stop_signal"] == "SIGTERM"


def test_a_vent_refused_twice_is_retried_and_the_device_vented(terminal, tmp_path):
    t = terminal(refuse_vents=2)
    log = tmp_path / "run.csv"
    proc = _start(_track(t, log))
    _wait_rows(log, 30, proc)
    sent = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    code, out, err = _finish(proc)
    assert code == 143 and t.refused == 2 and t.vented
    assert t.vents(after=sent)[0] - sent <= VENT_BOUND_STOP + 0.05 + 0.2 + SLACK   # the retries' pauses
    assert _one_line(err).startswith("softctl: stopped by SIGTERM")
    _check_log(log, "Interrupted: SIGTERM")


def test_terminal_gone_mid_run_is_a_loud_vent_failure(terminal, tmp_path):
    t = terminal()
    log = tmp_path / "run.csv"
    proc = _start(_track(t, log))
    _wait_rows(log, 30, proc)
    t.stop()
    code, out, err = _finish(proc)
    assert code == 3
    line = _one_line(err)
    assert line.startswith("softctl: error: VENT FAILED") and "modbus" in line
    d = _check_log(log, "VentFailed: VENT FAILED", fault_rows=2)
    assert str(d["fault"][-2]).startswith("HardwareError")       # the step that lost the terminal
    assert json.loads(out)["vent_failure"].startswith("VENT FAILED")
