"""A stop request that arrives while the plant opens, or during a run that then fails on its own,
ends the run as that stop (exit status 128 + signal), not as the other fault; and the result
says whether the controller ever opened (nothing vented when it did not).

The plug-ins here implement only the documented Protocols (``_hw_doubles.ProtocolOnly``, a sensor
with ``keys``, ``open``, ``close``, ``read``); each sends the signal to its own process at the
moment under test (the run loop records it: :func:`softctl.stopping.deferred`). The CLI cases run
``softctl track`` against a TCP peer on 127.0.0.1 that accepts and never answers.
"""
from __future__ import annotations

import logging
import signal
import socket
import subprocess
import sys
import threading

import numpy as np
import pytest

from _cli import interrupt_when
from _hw_doubles import ProtocolOnly
from softctl import stopping
from softctl.hardware import SafetyConfig
from softctl.hardware.plant import HardwarePlant
from softctl.loop import read_log, run_loop


class Const:
    def __init__(self, u):
        self.u = np.asarray(u, float)

    def make_step(self, x):
        return self.u


class OpenHitBySigterm(ProtocolOnly):
    """Valves whose ``open`` is interrupted by SIGTERM (recorded) and then times out itself."""

    def open(self):
        self.calls.append("open")
        signal.raise_signal(signal.SIGTERM)
        raise ConnectionError("no answer from the valve terminal")


class SignalAt:
    """A sensor (Protocol only): read ``at`` gets ``signum`` (the loop records it), then fails on
    its own when ``fails`` (an encoder bus error), else reads on."""

    keys = ("length",)

    def __init__(self, at, signum=signal.SIGTERM, fails=True):
        self.at, self.n, self.signum, self.fails = at, 0, signum, fails

    def open(self):
        pass

    def close(self):
        pass

    def read(self):
        self.n += 1
        if self.n == self.at:
            signal.raise_signal(self.signum)
            if self.fails:
                raise RuntimeError("encoder bus error")
        return {"length": 0.2 + 1e-4 * self.n}


def _plant(drv, sensors=()):
    return HardwarePlant(drv, sensors, rate=100, safety=SafetyConfig(slew_rate=1e8), wait="sleep")


def test_sigterm_during_a_failing_open_ends_the_run_as_sigterm_and_nothing_was_vented(tmp_path):
    drv = OpenHitBySigterm(3)
    with pytest.raises(stopping.Interrupted) as ei:
        run_loop(_plant(drv), Const(np.full(3, 5e3)), steps=5, log=tmp_path / "o.csv")
    e = ei.value
    assert e.signum == signal.SIGTERM and e.exit_status == 143
    assert "while the controller opened" in str(e) and "ConnectionError: no answer" in str(e)
    assert isinstance(e.__context__, ConnectionError)
    res = e.run_result
    assert res.stop_signal == "SIGTERM" and res.steps == 0
    assert res.opened is False                       # nothing was sent, nothing vented
    assert "vent" not in drv.calls and "write" not in drv.calls
    assert stopping.pending() is None                # acted on, not left for the next run


def test_sigterm_during_a_step_that_then_fails_ends_the_run_as_sigterm_after_venting(tmp_path):
    drv = ProtocolOnly(3)
    sensor = SignalAt(at=4)
    with pytest.raises(stopping.Interrupted) as ei:
        run_loop(_plant(drv, [("enc", sensor)]), Const(np.full(3, 5e3)), steps=20, log=tmp_path / "s.csv")
    e = ei.value
    assert e.exit_status == 143 and "RuntimeError: encoder bus error" in str(e)
    res = e.run_result
    assert res.opened is True and res.vent_failure is None and res.stop_signal == "SIGTERM"
    assert drv.calls[-2:] == ["vent", "close"] and drv.setpoint.tolist() == [0.0] * 3
    d = read_log(tmp_path / "s.csv")
    # the failed step's row names its own fault, the final fault row the stop
    assert d["fault"][-2].startswith("RuntimeError: encoder bus error")
    assert d["fault"][-1].startswith("Interrupted: SIGTERM")


def test_a_run_that_opened_says_so():
    res = run_loop(_plant(ProtocolOnly(3)), Const(np.full(3, 5e3)), steps=3)
    assert res.opened is True and res.stop_signal is None and res.fault is None


@pytest.fixture
def hung_peer():
    """127.0.0.1: accepts every connection and never answers a byte."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    conns = []

    def accept():
        while True:
            try:
                conns.append(srv.accept()[0])
            except OSError:
                return

    threading.Thread(target=accept, daemon=True).start()
    yield srv.getsockname()[1], conns
    srv.close()
    for c in conns:
        c.close()


@pytest.mark.parametrize("driver", ["modbus", "vtem"])
def test_softctl_track_stopped_while_the_driver_opens_a_hung_peer_exits_143(hung_peer, driver):
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    pytest.importorskip("pymodbus")
    port, conns = hung_peer
    # one try of 1 s, no retries: the open fails by itself after the stop request arrived
    args = [sys.executable, "-m", "softctl.cli.main", "track", "extensa", "--duration", "1",
            "--controller", driver, "--opt", "host=127.0.0.1", "--opt", f"port={port}",
            "--opt", "timeout=1.0", "--opt", "retries=0"] + (["--opt", "slots=0-2"] if driver == "vtem" else [])
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out, err = interrupt_when(proc, lambda: bool(conns), signal.SIGTERM, wait=30, timeout=30)
    lines = err.strip().splitlines()
    assert proc.returncode == 143, err
    assert len(lines) == 1 and lines[0].startswith("softctl: stopped by SIGTERM"), err
    # the controller never opened: the line must not claim a vent
    assert "the controller never opened: nothing sent, nothing vented" in lines[0], err
    assert "vented and closed" not in lines[0], err


def test_a_request_after_a_run_stopped_does_not_replace_its_stop(tmp_path):
    # as the softctl command has it: the stop handlers installed around the run loop; a second
    # Ctrl-C arriving once the run has stopped (vented) and its Interrupted is unwinding must
    # not raise a bare Interrupted without the run's result (the command's line lost its tail)
    drv = ProtocolOnly(3)
    undo = stopping.install()
    try:
        with pytest.raises(stopping.Interrupted) as ei:
            try:
                run_loop(_plant(drv, [("enc", SignalAt(at=3, signum=signal.SIGINT, fails=False))]), Const(np.full(3, 5e3)), steps=50)
            finally:
                signal.raise_signal(signal.SIGINT)      # the second press, while unwinding
        assert ei.value.run_result.stop_signal == "SIGINT"
        assert drv.calls[-2:] == ["vent", "close"]
        assert stopping.take_pending() == signal.SIGINT         # recorded, not raised
    finally:
        undo()
    # a new outermost install starts afresh: a request raises at once again
    undo = stopping.install()
    try:
        with pytest.raises(stopping.Interrupted) as ei:
            signal.raise_signal(signal.SIGINT)
        assert getattr(ei.value, "run_result", None) is None
    finally:
        undo()
