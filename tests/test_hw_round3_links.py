"""Links that fail and come back on a later call, against real peers on 127.0.0.1.

The terminal is the pymodbus loopback peer of ``test_hw_modbus``; its restart (stop, then
start on the same port with empty registers) is a power-cycled terminal whose outputs are 0.
"""
from __future__ import annotations

import numpy as np
import pytest

from softctl.errors import HardwareError
import test_hw_reconnect as reconnect
from test_hw_reconnect import _restart_empty, restartable  # noqa: F401 - the terminal fixture

pytest.importorskip("pymodbus")
SLEW = 2e6


def _pressurised(t):
    return reconnect._pressurised(t, retries=1, backoff=0.0)


def test_a_write_after_a_failed_call_is_a_reconnection_and_sends_zero(restartable):
    # the link is lost for longer than one call's retry budget: that call fails; the terminal
    # then comes back power-cycled (outputs 0). The next write connects on its first try, so
    # within that call nothing looks like a reconnect, yet the terminal's state is unknown:
    # it must not get the old ramp's next step (150 kPa + 20 kPa from 0 Pa in one request)
    t = restartable
    safe, drv, clock = _pressurised(t)
    t.stop()
    clock.advance(0.01)
    with pytest.raises(HardwareError, match="write failed after 2 attempt"):
        safe.write(np.full(3, 150e3))
    _restart_empty(t)
    clock.advance(0.01)
    sent = safe.write(np.full(3, 150e3))
    assert t.holding and set(t.holding.values()) == {0}, t.holding   # never the old set-point
    np.testing.assert_array_equal(sent, 0.0)
    assert drv.reconnects == 1 and safe.reconnect_vents == 1
    clock.advance(0.01)
    np.testing.assert_allclose(safe.write(np.full(3, 150e3)), SLEW * 0.01)   # ramps from 0 Pa
    assert t.words([0, 1, 2]) == [200] * 3 and drv.reconnects == 1
    safe.close()


def test_a_read_after_a_failed_call_is_a_reconnection_and_the_layer_ramps_from_zero(restartable):
    t = restartable
    safe, drv, clock = _pressurised(t)
    t.stop()
    with pytest.raises(HardwareError, match="read failed after 2 attempt"):
        safe.read()
    _restart_empty(t)
    np.testing.assert_array_equal(safe.read(), 0.0)
    assert drv.reconnects == 1 and safe.reconnect_vents == 1
    clock.advance(0.01)
    np.testing.assert_allclose(safe.write(np.full(3, 150e3)), SLEW * 0.01)
    safe.close()


def test_a_refused_write_whose_fail_safe_vent_went_through_makes_the_next_write_ramp_from_zero(restartable):
    # the terminal refuses one request (exception 3) and the driver's fail-safe vent zeroes it:
    # the layer's reference (150 kPa) is then wrong, so the next write must not be 150 kPa + a step
    t = restartable
    safe, drv, clock = _pressurised(t)
    t.reject_above = 1600                             # mbar: the terminal's own range check
    clock.advance(0.01)
    with pytest.raises(HardwareError, match="exception 3.*tried to vent: done"):
        safe.write(np.full(3, 200e3))
    assert t.words([0, 1, 2]) == [0] * 3
    t.reject_above = None
    clock.advance(0.01)
    np.testing.assert_array_equal(safe.write(np.full(3, 150e3)), 0.0)
    assert t.words([0, 1, 2]) == [0] * 3 and safe.reconnect_vents == 1
    clock.advance(0.01)
    np.testing.assert_allclose(safe.write(np.full(3, 150e3)), SLEW * 0.01)
    safe.close()
