"""A link that comes back: the device may have restarted with other set-points than the last
one sent, so the safety layer vents and ramps up again from 0 Pa when the driver reports a
reconnection (its documented-optional ``reconnects``), and the Modbus driver never sends the
old set-point in the request that reconnected.

The terminal is the pymodbus loopback peer of ``test_hw_modbus`` (127.0.0.1); its restart
(stop, then start on the same port with empty registers) is a power-cycled terminal.
"""
from __future__ import annotations

import logging

import numpy as np
import pytest

from _hw_doubles import FakeClock, ProtocolOnly
from _modbus_peer import started
from softctl.hardware import SafeController, SafetyConfig
from softctl.hardware.modbus import ModbusController
from test_hw_modbus import LoopbackTerminal

SLEW = 2e6


@pytest.fixture
def restartable():
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    with started(LoopbackTerminal) as make:
        yield make(n=3)


def _pressurised(t, retries=4, backoff=0.01):
    """A safety layer over a Modbus driver on the terminal ``t``, ramped to 150 kPa."""
    clock = FakeClock()
    drv = ModbusController(host="127.0.0.1", port=t.port, n_channels=3, timeout=0.2, retries=retries,
                           backoff=backoff)
    safe = SafeController(drv, SafetyConfig(slew_rate=SLEW), clock=clock)
    safe.open()
    for _ in range(8):                               # 8 steps of 10 ms: up to 150 kPa
        clock.advance(0.01)
        safe.write(np.full(3, 150e3))
    assert t.words([0, 1, 2]) == [1500] * 3
    return safe, drv, clock


def _restart_empty(t):
    """The terminal (stopped) starts again with its outputs at 0."""
    t.holding.clear()
    t.measured.clear()
    t._pending.clear()
    t.start()


def _power_cycle(t):
    t.stop()
    _restart_empty(t)


def test_a_read_that_reconnects_vents_and_the_next_command_ramps_from_zero(restartable):
    t = restartable
    safe, drv, clock = _pressurised(t)
    _power_cycle(t)
    np.testing.assert_array_equal(safe.read(), 0.0)
    assert drv.reconnects == 1 and safe.reconnect_vents == 1 and t.words([0, 1, 2]) == [0] * 3
    clock.advance(0.01)
    sent = safe.write(np.full(3, 150e3))
    np.testing.assert_allclose(sent, SLEW * 0.01)    # 20 kPa: ramping again, not 150 kPa at once
    assert t.words([0, 1, 2]) == [200] * 3 and safe.stats()["reconnect_vents"] == 1
    safe.close()


def test_a_write_that_reconnects_sends_zero_not_the_old_set_point(restartable):
    t = restartable
    safe, drv, clock = _pressurised(t)
    _power_cycle(t)
    clock.advance(0.01)
    sent = safe.write(np.full(3, 150e3))             # the request that finds the link gone
    np.testing.assert_array_equal(sent, 0.0)         # vented: the set-point now
    assert drv.reconnects == 1 and safe.reconnect_vents == 1
    # the restarted terminal never held the old set-point: every word it was sent is 0
    assert t.holding and set(t.holding.values()) == {0}, t.holding
    np.testing.assert_array_equal(safe.last_sent, 0.0)
    clock.advance(0.01)
    np.testing.assert_allclose(safe.write(np.full(3, 150e3)), SLEW * 0.01)
    safe.close()


class Counting(ProtocolOnly):
    """Protocol-only valves plus ``reconnects`` (bumped by ``read`` when told to)."""

    def __init__(self, with_count=True):
        super().__init__(2)
        if with_count:
            self.reconnects = 0
        self.bump = False

    def read(self):
        if self.bump:
            self.reconnects += 1
            self.bump = False
        return super().read()


def test_layer_vents_on_a_changed_count_and_a_driver_without_one_is_unaffected():
    clock = FakeClock()
    drv = Counting()
    safe = SafeController(drv, SafetyConfig(thread=False), clock=clock, wall_clock=FakeClock())
    safe.open()
    clock.advance(0.01)
    safe.write([100e3, 100e3])
    safe.read()
    assert safe.reconnect_vents == 0
    drv.bump = True
    safe.read()
    assert safe.reconnect_vents == 1 and drv.calls[-1] == "vent"
    safe.read()                                      # the count did not change again: no vent
    assert safe.reconnect_vents == 1
    plain = Counting(with_count=False)
    assert not hasattr(plain, "reconnects")
    s2 = SafeController(plain, SafetyConfig(thread=False), clock=clock, wall_clock=FakeClock())
    s2.open()
    clock.advance(0.01)
    np.testing.assert_allclose(s2.write([100e3, 100e3]), 2e6 * 0.01)
    s2.read()
    assert s2.reconnect_vents == 0 and plain.calls[-1] == "write"
