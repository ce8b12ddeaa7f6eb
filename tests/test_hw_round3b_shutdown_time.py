"""The shut-down's vent tries against a hung device (it accepts the connection and never answers)
are bounded by the plant's shut-down time limit, not multiplied out over the three layers that
retry (driver, safety layer, plant); a vent that fails fast is still retried.

The peer is a raw Modbus TCP socket on 127.0.0.1 (``test_hw_round3_signals.RawPeer``); the
driver's timeouts are small so that one driver vent call takes about 0.2 s: multiplied out
(3 plant attempts x 2 layer tries, then the close's own 2) that was about 1.9 s, the limit here
is 0.5 s.
"""
from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from softctl.errors import LimitError
from softctl.hardware import SafeController, SafetyConfig
from softctl.hardware.modbus import ModbusController
from softctl.hardware.plant import SHUTDOWN_TIME, HardwarePlant, VentFailed
from test_hw_round3_signals import RawPeer

pytest.importorskip("pymodbus")


@pytest.fixture
def peer():
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    p = RawPeer()
    yield p
    p.close()


def _writes(peer):
    return sum(1 for fc, *_ in peer.log if fc == 16)


def test_a_hung_device_fails_the_shutdown_within_its_time_limit(peer):
    drv = ModbusController(host="127.0.0.1", port=peer.port, n_channels=3, timeout=0.1, retries=1,
                           backoff=0.0)
    plant = HardwarePlant(SafeController(drv, SafetyConfig(watchdog=10.0, slew_rate=1e8)), rate=50,
                          wait="sleep")
    plant.shutdown_time = 0.5
    plant.open()
    plant.write(np.full(3, 10e3))
    peer.silent = True                               # from now on nothing is answered
    before = _writes(peer)
    t0 = time.monotonic()
    with pytest.raises(VentFailed) as ei:
        plant.close()
    took = time.monotonic() - t0
    # one driver vent call is 2 tries x 0.1 s: the limit lets two start, never the eight of before
    assert took < 1.2, took
    assert "no further attempt: it would end past the shut-down time limit of 0.5 s" in str(ei.value)
    assert _writes(peer) - before >= 2               # the vent was tried, every try on the wire
    assert plant.vent_failure.startswith("VENT FAILED") and ei.value.attempts == 1
    assert not plant.safe.is_open and drv._client is None       # closed all the same


def test_the_default_limit_is_a_few_seconds_and_has_a_range():
    assert 1.0 <= SHUTDOWN_TIME <= 5.0
    with pytest.raises(LimitError, match=r"shutdown_time = 0 s is outside \[0.05, 60\] s"):
        HardwarePlant(ModbusController(host="127.0.0.1", n_channels=3), shutdown_time=0)


class FastFailingVent:
    """Protocol-only valves whose vent fails ``fails`` times at once (a link that drops and
    comes back), then works."""

    def __init__(self, fails):
        self.n_channels, self.limits = 3, (np.zeros(3), np.full(3, 200e3))
        self.fails, self.vent_calls, self.setpoint = fails, 0, np.zeros(3)

    def open(self):
        pass

    def close(self):
        pass

    def write(self, p):
        self.setpoint = np.array(p, float)

    def read(self):
        return self.setpoint.copy()

    def vent(self):
        self.vent_calls += 1
        if self.fails:
            self.fails -= 1
            raise ConnectionError("link dropped")
        self.setpoint = np.zeros(3)


def test_a_vent_that_fails_fast_still_gets_every_retry_within_the_limit():
    drv = FastFailingVent(fails=0)
    plant = HardwarePlant(drv, rate=50, safety=SafetyConfig(slew_rate=1e8), wait="sleep")
    plant.open()
    plant.write(np.full(3, 10e3))
    drv.vent_calls, drv.fails = 0, 5                 # of the plant's 3 attempts x 2 tries = 6
    plant.close()
    assert drv.vent_calls >= 6 and drv.setpoint.tolist() == [0.0] * 3 and plant.vent_failure is None


class BlockingWriteSlowVent:
    """Protocol-only valves: the ``block``-th write hangs ``hang`` s (the link stalled); every
    vent fails after ``vent_time`` s. ``main_vents``: vents called from the main thread."""

    def __init__(self, hang=0.5, vent_time=0.15):
        self.n_channels, self.limits = 3, (np.zeros(3), np.full(3, 200e3))
        self.hang, self.vent_time, self.writes, self.main_vents = hang, vent_time, 0, 0
        self.failing = False

    def open(self):
        pass

    def close(self):
        pass

    def write(self, p):
        self.writes += 1
        if self.writes == 2:
            self.failing = True
            time.sleep(self.hang)

    def read(self):
        return np.zeros(3)

    def vent(self):
        import threading

        if not self.failing:
            return
        if threading.current_thread() is threading.main_thread():
            self.main_vents += 1
        time.sleep(self.vent_time)
        raise ConnectionError("no answer")


def test_the_vent_after_an_in_flight_write_is_not_retried_past_the_watchdog_period():
    from softctl.errors import VentError

    drv = BlockingWriteSlowVent()
    safe = SafeController(drv, SafetyConfig(watchdog=0.1, slew_rate=1e8))
    safe.open()
    try:
        safe.write(np.full(3, 1e3))                  # arms the watchdog
        with pytest.raises(VentError, match="no further try"):
            safe.write(np.full(3, 2e3))              # hangs; the watchdog vents meanwhile (fails)
        # the re-vent under the lock: one try of 0.15 s, a second would end past the 0.1 s period
        assert drv.main_vents == 1, drv.main_vents
    finally:
        safe._close(vent=False)
