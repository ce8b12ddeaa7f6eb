"""A stop signal that arrives while softctl vents on exit acts only once the vent and the
close are done: in a script that never installed softctl's signal handlers (Python's
default Ctrl-C handler, or the script's own) as in the ``softctl`` command.

The drivers here implement only the documented Protocol; each one's ``vent`` raises the
signal itself (``signal.raise_signal``), so the signal lands inside the vent every time.
"""
from __future__ import annotations

import signal

import numpy as np
import pytest

from _hw_doubles import ProtocolOnly
from softctl.hardware import SafeController, SafetyConfig
from softctl.hardware.plant import HardwarePlant
from softctl.hardware.protocols import VentOnExit


class SignalInVent(ProtocolOnly):
    """Protocol-only valves whose ``vent`` is hit by ``signum`` before the zeros land."""

    def __init__(self, signum=signal.SIGINT, n=3):
        super().__init__(n)
        self.signum = signum
        self.armed = False

    def vent(self):
        if self.armed:
            signal.raise_signal(self.signum)   # the handler runs here, before the zeros land
        super().vent()


def _pressurise(safe, drv):
    safe.write(np.full(drv.n_channels, 150e3))
    assert drv.setpoint.max() > 0
    drv.armed = True


def test_ctrl_c_during_the_exit_vent_of_a_safe_controller_acts_after_vent_and_close():
    drv = SignalInVent()
    safe = SafeController(drv, SafetyConfig(slew_rate=1e8, slew_window=1.0))
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    with pytest.raises(KeyboardInterrupt):
        with safe:
            _pressurise(safe, drv)
    assert drv.setpoint.tolist() == [0.0] * 3
    assert drv.calls[-1] == "close" and drv.calls[-2] == "vent", drv.calls
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler   # the script's handler is back


def test_a_scripts_own_sigterm_handler_runs_after_the_vent():
    drv = SignalInVent(signal.SIGTERM)
    seen = []
    previous = signal.signal(signal.SIGTERM, lambda s, f: seen.append((s, list(drv.calls), drv.setpoint.max())))
    try:
        with SafeController(drv, SafetyConfig(slew_rate=1e8, slew_window=1.0)) as safe:
            _pressurise(safe, drv)
        assert len(seen) == 1
        signum, calls, p_max = seen[0]
        assert signum == signal.SIGTERM and calls[-1] == "close" and p_max == 0.0, seen
    finally:
        signal.signal(signal.SIGTERM, previous)


def test_ctrl_c_during_a_driver_context_manager_exit_vents_first():
    class Driver(VentOnExit, SignalInVent):
        pass

    drv = Driver()
    with pytest.raises(KeyboardInterrupt):
        with drv:
            drv.write(np.full(3, 150e3))
            drv.armed = True
    assert drv.setpoint.tolist() == [0.0] * 3 and drv.calls[-2:] == ["vent", "close"], drv.calls


def test_ctrl_c_during_a_plants_close_in_a_script_vents_first():
    drv = SignalInVent()
    plant = HardwarePlant(drv, rate=100.0, wait="sleep")
    plant.open()
    _pressurise(plant.safe, drv)
    with pytest.raises(KeyboardInterrupt):
        plant.close()
    assert drv.setpoint.tolist() == [0.0] * 3 and drv.calls[-1] == "close", drv.calls


def test_no_vent_failure_is_reported_when_the_vent_on_close_goes_through():
    """The plant's vent attempts (3, each tried twice by the layer) all fail, the layer's own
    vent on close succeeds: the device is vented, so no ``VentFailed`` and no VENT FAILED."""
    from softctl.hardware import plant as plant_mod
    from softctl.loop import run_loop

    attempts = len(plant_mod.VENT_PAUSES) * 2          # the plant's attempts x the layer's tries

    class FlakyVent(SignalInVent):
        fails_left = 0

        def vent(self):
            if self.fails_left:
                self.fails_left -= 1
                raise ConnectionError("vent lost")
            super().vent()

    drv = FlakyVent(n=3)

    class Ctrl:
        k = 0

        def make_step(self, x):
            self.k += 1
            if self.k == 3:
                drv.fails_left = attempts
            return np.full(3, 10e3)

    plant = HardwarePlant(drv, rate=100.0, wait="sleep")
    res = run_loop(plant, Ctrl(), steps=3)
    assert drv.fails_left == 0 and drv.setpoint.tolist() == [0.0] * 3 and drv.calls[-2:] == ["vent", "close"]
    assert plant.vent_failure is None and res.vent_failure is None
