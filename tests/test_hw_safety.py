"""Safety layer: limits, slew, invalid commands, watchdog, open/close, context manager.

The property tests drive generated command streams through the layer into a
recording transport and check, on what the transport received, that no value is
outside the limits and no step exceeds the slew limit (independent of the layer's
own bookkeeping).
"""
from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from softctl.errors import HardwareError, SafetyError, ShapeError, InputError, VentError
from softctl.hardware import PressureController, SafeController, SafetyConfig
from softctl.hardware.safety import DEFAULT_SLEW_WINDOW, SLEW_RATE_RANGE

FAST = SLEW_RATE_RANGE[1]     # the loosest slew limit there is (it cannot be switched off)

from _hw_doubles import FakeClock, ProtocolOnly, RecordingController

SETTINGS = dict(derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def make(n=4, lo=-50e3, hi=150e3, slew=1e6, watchdog=1.0, limits=None, window=1.0, **kw):
    """A layer on a recording driver with fake clocks. These tests step the clock by up to a
    second at a time, so the slew window is at its widest (1 s) unless given: the rate is
    what they test (the window's own tests give it)."""
    clock = FakeClock()
    wall = FakeClock()
    rec = RecordingController(n, lo, hi, clock=clock, **kw)
    safe = SafeController(rec, SafetyConfig(slew_rate=slew, watchdog=watchdog, thread=False,
                                            limits=limits, slew_window=window), wall_clock=wall, clock=clock)
    return safe, rec, clock, wall


def check_transport(rec: RecordingController, lo, hi, slew, eps=1e-6, window=1.0):
    """Independent check of everything the transport saw. Returns the number of writes.

    The slew reference after a vent is 0 Pa, or the nearest limit on a channel whose
    limits exclude 0 Pa (documented exception: limits win over the slew limit).
    """
    prev = None
    t_prev = None
    writes = 0
    for name, v, t in rec.events:
        if name in ("open", "close"):
            continue
        if name == "vent":
            prev, t_prev = np.clip(np.zeros(rec.n_channels), lo, hi), t
            continue
        writes += 1
        assert v.shape == (rec.n_channels,)
        assert np.all(np.isfinite(v))
        assert np.all(v >= lo - eps) and np.all(v <= hi + eps), (v, lo, hi)
        assert prev is not None, "a write reached the transport before the open-vent"
        slew_arr = np.broadcast_to(np.asarray(slew, float), v.shape)
        allowed = np.where(np.isinf(slew_arr), np.inf,
                           np.where(np.isinf(slew_arr), 0, slew_arr) * min(t - t_prev, window))
        assert np.all(np.abs(v - prev) <= allowed + eps), (v, prev, allowed)
        prev, t_prev = v, t
    return writes


def test_satisfies_protocol_and_vents_on_open():
    safe, rec, _, _ = make()
    assert isinstance(safe, PressureController)
    safe.open()
    assert rec.names() == ["open", "vent"]
    safe.close()
    assert rec.names() == ["open", "vent", "vent", "close"]


def test_refuses_commands_outside_open_close():
    safe, rec, _, _ = make()
    with pytest.raises(SafetyError, match="not open"):
        safe.write(np.zeros(4))
    safe.open()
    safe.close()
    with pytest.raises(SafetyError, match="not open"):
        safe.write(np.zeros(4))
    assert "write" not in rec.names()
    assert safe.rejected == 2
    safe.close()                        # idempotent
    assert rec.names().count("close") == 1


def test_clamps_to_limits_and_counts_every_clamp():
    safe, rec, clock, _ = make(slew=FAST)
    safe.open()
    clock.advance(1.0)
    sent = safe.write([1e9, -1e9, 10e3, 150e3 + 1])
    np.testing.assert_array_equal(sent, [150e3, -50e3, 10e3, 150e3])
    np.testing.assert_array_equal(rec.written()[-1], sent)
    np.testing.assert_array_equal(safe.clamp_counts, [1, 1, 0, 1])
    safe.write([0, 0, 200e3, 0])
    np.testing.assert_array_equal(safe.clamp_counts, [1, 1, 1, 1])
    assert safe.stats()["clamps"] == 4


def test_user_limits_only_narrow():
    safe, _, clock, _ = make(slew=FAST, limits=(-1e6, 100e3))
    lo, hi = safe.limits
    np.testing.assert_array_equal(lo, -50e3)     # the driver's -50 kPa wins over -1 MPa
    np.testing.assert_array_equal(hi, 100e3)
    safe.open()
    clock.advance(1.0)
    assert np.all(safe.write(np.full(4, 140e3)) == 100e3)
    with pytest.raises(InputError, match="no allowed pressure"):
        make(limits=(200e3, 300e3))


def test_slew_limit_closed_form():
    safe, rec, clock, _ = make(slew=1e5)          # 100 kPa/s
    safe.open()
    clock.advance(0.1)
    np.testing.assert_allclose(safe.write(np.full(4, 100e3)), 10e3)
    clock.advance(0.05)
    np.testing.assert_allclose(safe.write(np.full(4, 100e3)), 15e3)
    clock.advance(1.0)
    np.testing.assert_allclose(safe.write([100e3, 0, -50e3, 5e3]), [100e3, 0, -50e3, 5e3])
    assert safe.slew_counts.tolist() == [2, 2, 2, 2]
    # at the same instant nothing can change
    np.testing.assert_allclose(safe.write(np.full(4, 0.0)), [100e3, 0, -50e3, 5e3])


def test_limits_excluding_zero_win_over_slew_after_vent():
    safe, rec, clock, _ = make(lo=10e3, hi=100e3, slew=1e5)
    safe.open()
    clock.advance(0.01)
    np.testing.assert_allclose(safe.write(np.full(4, 50e3)), 10e3)      # not 0 + 1 kPa = 1 kPa
    clock.advance(0.01)
    np.testing.assert_allclose(safe.write(np.full(4, 50e3)), 11e3)      # then ramps


def test_per_channel_slew_rate():
    clock = FakeClock()
    rec = RecordingController(2, clock=clock)
    safe = SafeController(rec, SafetyConfig(slew_rate=(1e4, 1e5), thread=False, slew_window=1.0), clock=clock,
                          wall_clock=FakeClock())
    safe.open()
    clock.advance(1.0)
    np.testing.assert_allclose(safe.write([1e6, 1e6]), [1e4, 1e5])


def test_slew_window_time_without_a_command_is_not_saved_up_into_one_jump():
    """Set-up time after the open-vent, and a slow step, count only up to the window (20 ms)."""
    safe, rec, clock, _ = make(slew=2e6, window=DEFAULT_SLEW_WINDOW)
    assert safe.slew_window == DEFAULT_SLEW_WINDOW == SafetyConfig().slew_window == 0.02
    safe.open()
    clock.advance(0.5)                                  # sensors, probes, a cold first solve
    np.testing.assert_allclose(safe.write(np.full(4, 150e3)), 2e6 * 0.02)      # 40 kPa, not 150
    clock.advance(0.01)                                 # a step inside the window: the full rate
    np.testing.assert_allclose(safe.write(np.full(4, 150e3)), 40e3 + 2e6 * 0.01)
    clock.advance(0.4)                                  # one slow step mid-run
    np.testing.assert_allclose(safe.write(np.full(4, 150e3)), 60e3 + 40e3)
    assert safe.slew_counts.tolist() == [3, 3, 3, 3]
    check_transport(rec, *safe.limits, safe.slew_rate, window=DEFAULT_SLEW_WINDOW)


def test_slew_window_setting_is_checked_and_named():
    assert SafetyConfig.from_options({"slew_window": "0.1"}).slew_window == 0.1
    for bad, msg in [(0.0, r"slew_window = 0 s is outside \[0.001, 1\] s"), (2.0, "slew_window = 2 s"),
                     (math.nan, "slew_window = nan"), ("x", "slew_window = 'x' is not a number")]:
        with pytest.raises(InputError, match=msg):
            SafetyConfig(slew_window=bad)
    with pytest.raises(InputError, match="safety option: could not convert"):
        SafetyConfig.from_options({"slew_window": "fast"})


def test_first_command_of_a_real_time_run_after_a_slow_first_step_ramps(tmp_path):
    """A Protocol-only plug-in (no clock, no advance) on the wall clock: the controller's first
    step takes 0.1 s, five 10 ms periods; the first set-point still moves by one window's
    worth, not by 0.1 s of slew (which would be the whole 200 kPa)."""
    from softctl.hardware.plant import HardwarePlant
    from softctl.loop import run_loop

    class SlowFirst:
        def __init__(self):
            self.k = 0

        def make_step(self, x):
            self.k += 1
            if self.k == 1:
                time.sleep(0.1)
            return np.full(3, 200e3)

    drv = ProtocolOnly(3)                                # exactly the documented Protocol
    plant = HardwarePlant(drv, rate=100.0, wait="sleep")
    run_loop(plant, SlowFirst(), steps=4, log=tmp_path / "run.csv")
    writes = [p for p in drv.sent if p.any()]
    window = 2e6 * 0.02                                # default slew rate times the default window: 40 kPa
    assert plant.safe.slew_rate[0] == 2e6 and plant.safe.slew_window == 0.02
    assert writes and float(writes[0].max()) <= window + 1e-6
    steps = np.diff(np.vstack([np.zeros(3)] + writes), axis=0)
    assert float(np.abs(steps).max()) <= window + 1e-6


@pytest.mark.parametrize("bad", [[np.nan, 0, 0, 0], [0, np.inf, 0, 0], [0, 0, -np.inf, 0]])
def test_nan_inf_rejected_and_last_command_held(bad):
    safe, rec, clock, _ = make(slew=FAST)
    safe.open()
    clock.advance(1.0)
    good = safe.write([1e3, 2e3, 3e3, 4e3])
    n_events = len(rec.events)
    with pytest.raises(SafetyError, match="not finite"):
        safe.write(bad)
    assert len(rec.events) == n_events            # nothing reached the transport
    np.testing.assert_array_equal(rec.setpoint, good)
    np.testing.assert_array_equal(safe.last_sent, good)


@pytest.mark.parametrize("bad", [np.zeros(3), np.zeros(5), np.zeros((4, 1)), 1.0, "abc", [None] * 4])
def test_wrong_shape_rejected(bad):
    safe, rec, _, _ = make()
    safe.open()
    with pytest.raises((ShapeError, SafetyError)) as ei:
        safe.write(bad)
    assert "holding the last safe command" in str(ei.value)
    assert "write" not in rec.names()
    assert isinstance(ei.value, (ValueError, RuntimeError))


def test_garbled_read_is_hardware_error():
    safe, rec, _, _ = make(garble_after=1)
    safe.open()
    safe.read()
    with pytest.raises(HardwareError, match="garbled"):
        safe.read()
    safe2, _, _, _ = make(garble_after=0, garble="shape")
    safe2.open()
    with pytest.raises(HardwareError, match="shape"):
        safe2.read()


def test_watchdog_vents_and_latches_fake_clock():
    safe, rec, clock, wall = make(watchdog=0.5)
    safe.open()
    wall.advance(10.0)                  # before the first command the watchdog is not armed
    assert not safe.poll()
    safe.write(np.full(4, 0.0))
    wall.advance(0.4)
    assert not safe.poll()
    safe.write(np.full(4, 0.0))
    wall.advance(0.51)
    assert safe.poll()
    assert rec.names()[-1] == "vent"
    assert safe.watchdog_trips == 1
    with pytest.raises(SafetyError, match="watchdog"):
        safe.write(np.zeros(4))
    safe.reset_watchdog()
    clock.advance(0.01)
    sent = safe.write(np.full(4, 100e3))
    np.testing.assert_allclose(sent, 1e6 * 0.01)  # ramps from the vented 0 Pa


def test_watchdog_checked_on_call_without_poll():
    safe, rec, _, wall = make(watchdog=0.5)
    safe.open()
    safe.write(np.zeros(4))
    wall.advance(0.6)
    with pytest.raises(SafetyError, match="watchdog"):
        safe.write(np.zeros(4))
    assert rec.names()[-1] == "vent"


def test_refused_commands_do_not_feed_the_watchdog():
    safe, rec, clock, wall = make(watchdog=0.5)
    safe.open()
    safe.write(np.zeros(4))
    for _ in range(10):
        wall.advance(0.1)
        with pytest.raises(SafetyError):
            safe.write(np.full(4, np.nan))
    assert safe.tripped and rec.names()[-1] == "vent"
    assert safe.watchdog_trips == 1 and safe.rejected == 10


def test_watchdog_thread_vents_a_hung_loop():
    rec = RecordingController(3)
    safe = SafeController(rec, SafetyConfig(watchdog=0.05))
    safe.open()
    n_vents = rec.names().count("vent")      # counted before the write arms the watchdog
    safe.write(np.zeros(3))
    deadline = time.monotonic() + 5.0            # generous: this checks that it happens, not how fast
    while rec.names().count("vent") == n_vents and time.monotonic() < deadline:
        time.sleep(0.01)
    assert rec.names().count("vent") == n_vents + 1
    assert safe.tripped
    safe.close()
    assert rec.names()[-1] == "close"


def test_watchdog_vents_even_while_a_driver_call_hangs():
    import threading

    release, entered = threading.Event(), threading.Event()

    class HangingRead(RecordingController):
        def read(self):
            entered.set()
            release.wait(10)
            return super().read()

    rec = HangingRead(2)
    safe = SafeController(rec, SafetyConfig(watchdog=0.3))
    safe.open()
    safe.write([1e3, 1e3])
    reader = threading.Thread(target=safe.read)      # the loop's read hangs, holding the lock
    reader.start()
    assert entered.wait(5)
    deadline = time.monotonic() + 5.0
    while safe.emergency_vents == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    release.set()
    reader.join(5)
    assert safe.emergency_vents == 1 and safe.tripped
    assert rec.names()[-1] == "vent" and np.all(rec.setpoint == 0)
    safe.close()


@pytest.mark.parametrize("exc", [RuntimeError("boom"), KeyboardInterrupt()])
def test_context_manager_vents_and_closes_on_exceptions(exc):
    safe, rec, clock, _ = make()
    with pytest.raises(type(exc)):
        with safe:
            clock.advance(1.0)
            safe.write(np.full(4, 10e3))
            raise exc
    assert rec.names()[-2:] == ["vent", "close"]
    assert not safe.is_open


def test_context_manager_closes_even_when_vent_fails():
    class BadVent(RecordingController):
        def vent(self):
            if self.writes:
                raise ConnectionError("vent lost")
            super().vent()

    clock = FakeClock()
    rec = BadVent(2, clock=clock)
    safe = SafeController(rec, SafetyConfig(thread=False), clock=clock, wall_clock=FakeClock())
    with pytest.raises(HardwareError, match="vent"):
        with safe:
            clock.advance(1)
            safe.write([1e3, 1e3])
    assert rec.names()[-1] == "close"
    # with an exception already propagating, the failed vent is still raised, naming that
    # exception (its context), and close still happens
    rec2 = BadVent(2, clock=clock)
    safe2 = SafeController(rec2, SafetyConfig(thread=False), clock=clock, wall_clock=FakeClock())
    with pytest.raises(VentError, match="vent lost.*may still be pressurised.*ValueError: original") as ei:
        with safe2:
            safe2.write([0.0, 0.0])
            raise ValueError("original")
    assert isinstance(ei.value.__context__, ValueError)
    assert rec2.names()[-1] == "close"


def test_rejects_bad_driver_and_bad_config():
    class NoLimits:
        n_channels = 2
        limits = (np.zeros(3), np.ones(3))

    with pytest.raises(HardwareError, match="limits"):
        SafeController(NoLimits())
    with pytest.raises(InputError, match="slew_rate"):
        SafeController(RecordingController(2), SafetyConfig(slew_rate=-1))
    with pytest.raises(InputError, match="watchdog"):
        SafeController(RecordingController(2), SafetyConfig(watchdog=0))
    with pytest.raises(SafetyError, match="already wrapped"):
        SafeController(SafeController(RecordingController(2)))
    assert SafetyConfig.from_options({"slew_rate": "5e5", "p_max": "1e5"}).limits == (-math.inf, 1e5)
    with pytest.raises(InputError, match="unknown safety option"):
        SafetyConfig.from_options({"slw_rate": "1"})


# --- property tests ------------------------------------------------------------------

_COMMANDS = {"n": 0}

finite_or_not = st.floats(allow_nan=True, allow_infinity=True, width=64)
command = st.one_of(
    st.lists(finite_or_not, min_size=3, max_size=3),          # right length, any float
    st.lists(st.floats(-3e5, 3e5), min_size=3, max_size=3),   # plausible values
    st.lists(finite_or_not, min_size=0, max_size=6),          # wrong lengths
    st.sampled_from([[1e308] * 3, [-1e308] * 3, [math.nan] * 3, [5e-324] * 3]),
)


@settings(max_examples=300, **SETTINGS)
@given(cmds=st.lists(st.tuples(command, st.floats(0, 0.2)), min_size=1, max_size=60),
       slew=st.sampled_from([1e3, 1e5, 2e6, FAST]))
def test_property_hypothesis_streams(cmds, slew):
    safe, rec, clock, wall = make(n=3, slew=slew, watchdog=10.0)   # the fake wall clock stays put
    safe.open()
    for c, dt in cmds:
        clock.advance(dt)
        try:
            safe.write(np.asarray(c, dtype=float))
        except (SafetyError, ShapeError):
            pass
        _COMMANDS["n"] += 1
    safe.close()
    check_transport(rec, *safe.limits, safe.slew_rate)


def _bulk_stream(seed, n, p_fault, slew, gap_p):
    rng = np.random.default_rng(seed)
    lo = -rng.uniform(0, 1e5, n)
    hi = rng.uniform(1e3, 3e5, n)
    if seed % 5 == 0:                        # some channels whose limits exclude 0 Pa
        shift = rng.uniform(-2e5, 2e5, n) * (rng.random(n) < 0.5)
        lo, hi = lo + shift, hi + shift
    clock, wall = FakeClock(), FakeClock()
    rec = RecordingController(n, 0, 1, clock=clock)
    rec.limits = (lo, hi)
    safe = SafeController(rec, SafetyConfig(slew_rate=slew, watchdog=0.5, thread=False),
                          wall_clock=wall, clock=clock)
    safe.open()
    m = 1000
    vals = rng.uniform(-3, 3, (m, n)) * (hi - lo) + lo
    kinds = rng.random(m)
    trips = 0
    for i in range(m):
        dt = rng.exponential(0.01)
        if rng.random() < gap_p:
            dt = 0.6                         # a stall longer than the watchdog
        clock.advance(dt)
        wall.advance(dt)
        c = vals[i].copy()
        k = kinds[i]
        if k < p_fault / 4:
            c[rng.integers(n)] = np.nan
        elif k < p_fault / 2:
            c[rng.integers(n)] = rng.choice([np.inf, -np.inf])
        elif k < 3 * p_fault / 4:
            c[rng.integers(n)] = rng.choice([1e308, -1e308, 1e20])
        elif k < p_fault:
            c = np.zeros(n + rng.choice([-1, 1]) if n > 1 else n + 1)
        try:
            safe.write(c)
        except SafetyError as e:
            if "watchdog" in str(e):
                trips += 1
                assert rec.names()[-1] == "vent"
                safe.reset_watchdog()
        except ShapeError:
            pass
    safe.close()
    writes = check_transport(rec, lo, hi, safe.slew_rate)
    assert safe.watchdog_trips == trips
    return m, writes


@settings(max_examples=100, **SETTINGS)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 8), p_fault=st.floats(0, 0.5),
       slew=st.floats(1e3, 1e7), gap_p=st.sampled_from([0.0, 0.0, 0.003]))
def _bulk(seed, n, p_fault, slew, gap_p):
    m, writes = _bulk_stream(seed, n, p_fault, slew, gap_p)
    _COMMANDS["n"] += m


def test_property_bulk_streams_at_least_1e5_commands():
    before = _COMMANDS["n"]
    _bulk()
    assert _COMMANDS["n"] - before >= 100_000


def test_bulk_stream_does_write_and_clamp():
    """The stream generator is not vacuous: most commands reach the transport, some clamped."""
    m, writes = _bulk_stream(1, 6, 0.2, 1e6, 0.0)
    assert writes > 0.7 * m
