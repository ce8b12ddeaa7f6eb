"""Holes of issue 10 in the safety layer, each attacked as a hostile caller or a bad day would.

Every check is made on what the recording transport received (or on its clock), not on
the layer's own bookkeeping: limits cannot be widened from outside (item 2), the watchdog
races (item 4: slew reference after an emergency vent, a write in flight during the vent,
the time to vent), settings that would switch safety off (item 5), failed vents (item 7).
"""
from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from softctl.errors import InputError, SafetyError, VentError
from softctl.hardware import HardwarePlant, SafeController, SafetyConfig, build_plant
from softctl.hardware.safety import (SLEW_RATE_RANGE, VENT_TRIES, WATCHDOG_RANGE, VentFailure,
                                     shutdown)

from _hw_doubles import FakeClock, RecordingController


def fake(n=3, slew=1e6, watchdog=1.0, window=1.0, **kw):
    """Fake clocks that step by up to a second: the slew window at its widest (1 s), see make()."""
    clock, wall = FakeClock(), FakeClock()
    rec = RecordingController(n, clock=clock, **kw)
    safe = SafeController(rec, SafetyConfig(slew_rate=slew, watchdog=watchdog, thread=False,
                                            slew_window=window), wall_clock=wall, clock=clock)
    return safe, rec, clock, wall


# -- item 2: limits cannot be widened from outside -----------------------------------------

def test_limits_handed_out_are_read_only_copies():
    safe, rec, clock, _ = fake(slew=SLEW_RATE_RANGE[1])
    lo, hi = safe.limits
    with pytest.raises(ValueError, match="read-only"):
        hi *= 10                                   # the attack of the issue
    hi2 = np.array(hi)                             # a writable copy changes nothing either
    hi2 *= 10
    forced = safe.limits[1]
    forced.setflags(write=True)                    # a copy: even forcing it writable does not reach the layer
    forced[:] = 1e9
    safe.open()
    for _ in range(200):
        clock.advance(0.01)
        safe.write(np.full(3, 1e9))
    sent = np.array(rec.written())
    assert sent.max() == 150e3 and np.all(safe.limits[1] == 150e3)


def test_nothing_can_be_rebound_after_construction():
    safe, rec, clock, _ = fake()
    for name, value in [("limits", (np.zeros(3), np.full(3, 1e9))), ("slew_rate", np.full(3, 1e12)),
                        ("watchdog", 1e10), ("config", SafetyConfig()), ("n_channels", 1),
                        ("last_sent", np.full(3, 1e5)), ("inner", None),
                        ("_hi", np.full(3, 1e9)), ("_rate", np.full(3, 1e12)), ("_inner", None),
                        ("_clock", lambda: 1e9), ("_watchdog", 1e10)]:
        with pytest.raises(AttributeError):
            setattr(safe, name, value)
    safe.open()
    clock.advance(10.0)
    np.testing.assert_array_equal(safe.write(np.full(3, 1e9)), 150e3)


def test_plant_limits_are_copies_too():
    plant = build_plant("sim", {"pressure_noise": "0"}, rate=100)
    lo, hi = plant.limits
    with pytest.raises(ValueError):
        hi *= 10
    with pytest.raises(AttributeError):
        plant.safe.limits = (lo, hi * 10)
    with plant:
        for _ in range(200):
            plant.make_step(np.full(6, 1e9))
    assert plant.safe.inner.out_of_limits == 0
    np.testing.assert_array_equal(plant.safe.last_command, 200e3)


# -- item 4: watchdog races -----------------------------------------------------------------

class Gate(RecordingController):
    """A driver whose next write or read blocks until released (a hung transport)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.block = None                 # "write" or "read"
        self.entered, self.release = threading.Event(), threading.Event()
        self.vent_times: list[float] = []

    def _hold(self, what):
        if self.block == what:
            self.block = None
            self.entered.set()
            assert self.release.wait(10)

    def write(self, p):
        self._hold("write")
        super().write(p)

    def read(self):
        self._hold("read")
        return super().read()

    def vent(self):
        self.vent_times.append(time.monotonic())
        super().vent()


def _wait_for(cond, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.002)
    return cond()


def test_emergency_vent_resets_the_slew_reference():
    """After a vent made while a read hung, the first command after reset_watchdog ramps from
    0 Pa (20 kPa in 10 ms at 2 MPa/s), not from the 150 kPa sent before the vent."""
    clock = FakeClock()
    drv = Gate(3, clock=clock)
    safe = SafeController(drv, SafetyConfig(slew_rate=2e6, watchdog=0.1), clock=clock)
    safe.open()
    clock.advance(1.0)
    safe.write(np.full(3, 150e3))
    drv.block = "read"
    reader = threading.Thread(target=safe.read)
    reader.start()
    assert drv.entered.wait(5)
    assert _wait_for(lambda: safe.emergency_vents == 1)
    drv.release.set()
    reader.join(5)
    assert np.all(drv.setpoint == 0) and safe.tripped
    safe.reset_watchdog()
    clock.advance(0.01)
    np.testing.assert_allclose(safe.write(np.full(3, 150e3)), 20e3)
    np.testing.assert_allclose(drv.written()[-1], 20e3)
    safe.close()


def test_write_in_flight_during_the_vent_is_vented_again_and_latched():
    """The write that blocked past the watchdog lands after the emergency vent: the layer
    vents again, stays latched and raises, so the device ends vented."""
    clock = FakeClock()
    drv = Gate(3, clock=clock)
    safe = SafeController(drv, SafetyConfig(slew_rate=SLEW_RATE_RANGE[1], watchdog=0.1), clock=clock)
    safe.open()
    clock.advance(1.0)
    safe.write(np.full(3, 10e3))
    drv.block = "write"
    errors = []

    def hung_write():
        try:
            clock.advance(0.01)
            safe.write(np.full(3, 100e3))
        except SafetyError as e:
            errors.append(e)

    w = threading.Thread(target=hung_write)
    w.start()
    assert drv.entered.wait(5)
    assert _wait_for(lambda: safe.emergency_vents == 1)
    assert np.all(drv.setpoint == 0)                 # vented while the write hangs ...
    drv.release.set()
    w.join(5)
    assert drv.names()[-2:] == ["write", "vent"]     # ... which then lands, and is vented again
    assert np.all(drv.setpoint == 0) and safe.revents == 1 and safe.tripped
    assert errors and "in flight" in str(errors[0])
    with pytest.raises(SafetyError, match="watchdog"):
        safe.write(np.full(3, 100e3))
    safe.close()


def test_time_to_vent_is_within_the_period_even_while_a_call_hangs():
    """The layer calls vent() within the watchdog period of the last command (the README's
    promise; before: 1.00-1.25 periods), also while a driver call holds the lock."""
    wd = 0.4
    grace = min(wd / 8, 0.05)
    slack = 0.03                                     # thread wake-up on a loaded test machine
    drv = Gate(2)
    safe = SafeController(drv, SafetyConfig(watchdog=wd))
    safe.open()
    latencies, trips = [], []
    pattern = (False, True, False, False, True, False)
    for hang in pattern:
        safe.reset_watchdog()
        n_vents = len(drv.vent_times)
        safe.write([1e3, 1e3])
        t_cmd = time.monotonic()
        if hang:
            drv.block, drv.entered = "read", threading.Event()
            drv.release = threading.Event()
            reader = threading.Thread(target=safe.read)
            reader.start()
        assert _wait_for(lambda: len(drv.vent_times) > n_vents)
        latencies.append(drv.vent_times[n_vents] - t_cmd)
        if hang:
            drv.release.set()
            reader.join(5)
        trips.append(getattr(safe, "last_trip", None))
    safe.close()
    assert all(wd - grace - 5e-3 <= lat <= wd + slack for lat in latencies), latencies
    assert safe.vent_bound == wd and safe.trip_after == pytest.approx(wd - grace)
    for trip, lat, hang in zip(trips, latencies, pattern):
        assert trip.reason == "watchdog" and trip.emergency == hang
        assert trip.latency == pytest.approx(lat, abs=0.01)


def test_trip_from_another_thread_vents_without_waiting_for_the_loop():
    drv = Gate(2)
    safe = SafeController(drv, SafetyConfig(watchdog=5.0))
    safe.open()
    safe.write([1e3, 1e3])
    drv.block = "read"
    reader = threading.Thread(target=safe.read)
    reader.start()
    assert drv.entered.wait(5)
    t0 = time.monotonic()
    safe.trip("SIGTERM")                              # what a signal handler would call
    assert _wait_for(lambda: np.all(drv.setpoint == 0))
    assert time.monotonic() - t0 < 1.0                # the grace time (50 ms), far below the 5 s period
    drv.release.set()
    reader.join(5)
    with pytest.raises(SafetyError, match=r"vented \(SIGTERM\)"):
        safe.write([1e3, 1e3])
    assert safe.last_trip.reason == "SIGTERM"
    safe.close()


def test_trip_without_a_thread_vents_on_the_next_call():
    safe, rec, clock, wall = fake()
    safe.open()
    safe.write(np.zeros(3))
    safe.trip("stop")
    assert safe.poll() and rec.names()[-1] == "vent"


# -- item 5: settings that would switch safety off ---------------------------------------------

@pytest.mark.parametrize("kw, match", [
    ({"slew_rate": math.inf}, "slew_rate = inf Pa/s is outside"),
    ({"slew_rate": math.nan}, "slew_rate = nan"),
    ({"slew_rate": 1e12}, r"outside \[1000, 1e\+08\] Pa/s"),
    ({"slew_rate": 0.0}, "slew_rate = 0 Pa/s"),
    ({"slew_rate": (2e6, math.inf)}, "slew_rate = inf"),
    ({"watchdog": math.inf}, "watchdog = inf s is outside"),
    ({"watchdog": 1e10}, r"watchdog = 1e\+10 s is outside \[0.01, 10\] s"),
    ({"watchdog": 0.0}, "watchdog = 0 s"),
    ({"thread": "no"}, "thread"),
])
def test_settings_outside_their_ranges_are_refused(kw, match):
    with pytest.raises(InputError, match=match):
        SafetyConfig(**kw)


def test_ranges_are_finite_and_their_ends_accepted():
    assert all(math.isfinite(v) for v in SLEW_RATE_RANGE + WATCHDOG_RANGE)
    SafetyConfig(slew_rate=SLEW_RATE_RANGE[0], watchdog=WATCHDOG_RANGE[0])
    cfg = SafetyConfig(slew_rate=(SLEW_RATE_RANGE[1], 1e4), watchdog=WATCHDOG_RANGE[1])
    assert cfg.slew_rate == (1e8, 1e4)
    with pytest.raises(InputError, match="thread='maybe' is not a boolean"):
        SafetyConfig.from_options({"thread": "maybe"})


def test_close_is_prompt_with_the_longest_watchdog():
    rec = RecordingController(2)
    safe = SafeController(rec, SafetyConfig(watchdog=WATCHDOG_RANGE[1]))
    safe.open()
    safe.write([0.0, 0.0])
    t0 = time.monotonic()
    safe.close()
    assert time.monotonic() - t0 < 1.0 and rec.names()[-1] == "close"


def test_thread_false_only_in_simulated_time_or_with_an_injected_clock():
    with pytest.raises(InputError, match="thread=false.*RecordingController"):
        SafeController(RecordingController(2), SafetyConfig(thread=False))
    SafeController(RecordingController(2, advance=True), SafetyConfig(thread=False))    # simulated time
    SafeController(RecordingController(2), SafetyConfig(thread=False), wall_clock=FakeClock())
    build_plant("sim", safety=SafetyConfig.from_options({"thread": "false"}))


class ClockedDriver(RecordingController):
    """A real-time driver (no advance) with its own clock()."""

    def __init__(self, tick, **kw):
        super().__init__(3, **kw)
        self.tick = tick

    def clock(self):
        return self.tick()


def test_driver_clock_must_be_finite_and_never_go_back():
    with pytest.raises(SafetyError, match="not finite seconds"):
        SafeController(ClockedDriver(lambda: math.nan))
    with pytest.raises(SafetyError, match="not seconds"):
        SafeController(ClockedDriver(lambda: "soon"))
    t = FakeClock(5.0)
    wall = FakeClock()
    drv = ClockedDriver(t)
    safe = SafeController(drv, SafetyConfig(thread=False), wall_clock=wall)
    safe.open()
    t.advance(0.01)
    wall.advance(0.01)
    safe.write(np.full(3, 1e3))
    t.t -= 1.0
    wall.advance(0.01)
    with pytest.raises(SafetyError, match="went back"):
        safe.write(np.full(3, 1e3))
    assert drv.writes == 1


def test_a_driver_clock_in_milliseconds_is_not_trusted_and_then_vents():
    """A clock counting ms would let the slew limit allow 1000x the step; the layer gives a
    step no more time than the wall clock saw, and after 1 s of wall time vents and latches."""
    wall = FakeClock()
    drv = ClockedDriver(lambda: 1000.0 * wall())
    safe = SafeController(drv, SafetyConfig(slew_rate=1e6, thread=False), wall_clock=wall)
    safe.open()
    for _ in range(99):
        wall.advance(0.01)
        safe.write(np.full(3, 150e3))
    steps = np.diff(np.array([np.zeros(3)] + drv.written()), axis=0)
    assert np.all(steps <= 1e6 * 0.01 + 1e-6)                    # 10 kPa per 10 ms, not 10 MPa
    wall.advance(0.02)
    with pytest.raises(SafetyError, match="must count seconds"):
        safe.write(np.full(3, 150e3))
    assert drv.names()[-1] == "vent" and safe.tripped


def test_a_slow_driver_clock_vents_too():
    wall = FakeClock()
    drv = ClockedDriver(lambda: wall() / 60.0)                 # minutes
    safe = SafeController(drv, SafetyConfig(thread=False), wall_clock=wall)
    safe.open()
    wall.advance(1.5)
    with pytest.raises(SafetyError, match="must count seconds"):
        safe.write(np.zeros(3))


# -- item 7: a failed vent is never silent ---------------------------------------------------------

class FlakyVent(RecordingController):
    def __init__(self, *a, fail_vents=0, **kw):
        super().__init__(*a, **kw)
        self.fail_vents = fail_vents
        self.vent_calls = 0

    def vent(self):
        self.vent_calls += 1
        if self.vent_calls > 1 and self.fail_vents:       # the vent at open works
            self.fail_vents -= 1
            raise ConnectionError("vent lost")
        super().vent()


def _pressurised(fail_vents):
    """A SafeController on a FlakyVent driver, open, with 5 kPa on both channels."""
    clock = FakeClock()
    drv = FlakyVent(2, clock=clock, fail_vents=fail_vents)
    safe = SafeController(drv, SafetyConfig(thread=False), wall_clock=FakeClock(), clock=clock)
    safe.open()
    clock.advance(1.0)
    safe.write([5e3, 5e3])
    return safe, drv


def test_a_vent_that_fails_once_is_retried():
    safe, drv = _pressurised(fail_vents=1)
    safe.close()
    assert drv.vent_calls == 3 and np.all(drv.setpoint == 0) and not safe.vent_failures


def test_a_vent_that_keeps_failing_is_raised_recorded_and_the_driver_closed():
    safe, drv = _pressurised(fail_vents=100)
    with pytest.raises(VentError, match="failed 2 times.*vent lost.*may still be pressurised"):
        safe.close()
    assert drv.vent_calls == 1 + VENT_TRIES and drv.names()[-1] == "close" and not safe.is_open
    rec = safe.last_vent_failure
    assert isinstance(rec, VentFailure) and rec.reason == "close" and rec.tries == VENT_TRIES
    assert "ConnectionError: vent lost" in rec.error and safe.stats()["vent_failures"] == 1


def test_shutdown_raises_the_vent_failure_over_the_error_that_stopped_the_run():
    safe, drv = _pressurised(fail_vents=100)
    with pytest.raises(VentError, match="shutdown.*stopping because of RuntimeError: solver died"):
        try:
            raise RuntimeError("solver died")
        finally:
            shutdown(safe, True)
    assert drv.names()[-1] == "close"


def test_a_vent_that_failed_in_the_watchdog_thread_is_retried_and_raised_by_the_next_call():
    drv = FlakyVent(2, fail_vents=3)         # the watchdog's two tries fail, its retry works
    safe = SafeController(drv, SafetyConfig(watchdog=0.05))
    safe.open()
    safe.write([5e3, 5e3])
    assert _wait_for(lambda: safe.vent_failures)
    assert safe.last_vent_failure.reason == "watchdog"
    assert _wait_for(lambda: np.all(drv.setpoint == 0))       # retried by the thread
    with pytest.raises(SafetyError, match="watchdog"):
        safe.write([5e3, 5e3])
    safe.close()
    drv2 = FlakyVent(2, fail_vents=10**6)
    safe2 = SafeController(drv2, SafetyConfig(watchdog=0.05))
    safe2.open()
    safe2.write([5e3, 5e3])
    assert _wait_for(lambda: safe2.vent_failures)
    with pytest.raises(VentError, match="may still be pressurised"):
        safe2.write([5e3, 5e3])
    with pytest.raises(VentError):
        safe2.close()
    assert drv2.names()[-1] == "close"


def test_the_plant_reports_a_failed_vent_on_close():
    clock = FakeClock()
    drv = FlakyVent(2, clock=clock, fail_vents=100, advance=True)
    plant = HardwarePlant(drv, rate=100, safety=SafetyConfig(thread=False))
    with pytest.raises(VentError):
        with plant:
            plant.make_step([1e3, 1e3])
    assert drv.names()[-1] == "close"


def test_messages_use_1_based_channels():
    safe, rec, clock, _ = fake()
    safe.open()
    with pytest.raises(SafetyError, match="channel 2 = nan"):
        safe.write([0.0, np.nan, 0.0])
    with pytest.raises(InputError, match="no allowed pressure on channel 1"):
        SafeController(RecordingController(2), SafetyConfig(limits=(3e5, 4e5)))
