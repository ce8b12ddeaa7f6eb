"""How a wall-clock step waits for its tick: ``HardwarePlant(wait=...)`` and ``track --wait``."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest

from softctl.errors import InputError
from softctl.hardware import HardwarePlant
from softctl.hardware import plant as plant_mod
from softctl.interfaces import Estimate
from softctl.loop import run_loop

from _cli import run
from _hw_doubles import RecordingController


class PollClock:
    """A wall clock that moves ``step`` s each time it is read (a spin polls it forward)."""

    def __init__(self, step: float = 1e-5):
        self.t, self.step, self.reads = 0.0, step, 0

    def __call__(self) -> float:
        self.reads += 1
        self.t += self.step
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


class Const:
    """A controller that sends the same command; ``work(call)`` runs inside each step."""

    def __init__(self, u, work=None):
        self.u, self.calls, self.work = np.asarray(u, float), 0, work

    def make_step(self, x: Estimate):
        if self.work is not None:
            self.work(self.calls)
        self.calls += 1
        return self.u


def _no_sleep(s):
    raise AssertionError(f"a spinning plant slept {s} s")


def test_the_cli_choices_mirror_the_library():
    """The CLI keeps copies of the choice lists (it starts without importing the library)."""
    from softctl.cli import track
    from softctl.control.mpc import CONTROLLERS
    from softctl.control.mpc.rti import BACKENDS

    assert track.WAITS == plant_mod.WAITS
    assert track.BACKENDS == BACKENDS
    assert track.SOLVERS == tuple(CONTROLLERS)


def test_an_unknown_wait_is_refused_with_the_choices():
    with pytest.raises(InputError, match=r"wait = 'busy'; allowed: auto, sleep, spin"):
        HardwarePlant(RecordingController(2), rate=100, wait="busy")


@pytest.mark.parametrize("rate, expected", [(1000, "spin"), (500, "spin"), (499, "sleep"), (100, "sleep")])
def test_auto_spins_from_500_hz_on_the_real_clock(rate, expected):
    assert plant_mod.SPIN_PERIOD == 0.002
    assert HardwarePlant(RecordingController(2), rate=rate).wait == expected


def test_auto_never_spins_on_an_injected_clock():
    """A test's clock may not move by itself: spinning on it would never end."""
    clock = PollClock()
    assert HardwarePlant(RecordingController(2), rate=1000, wall_clock=clock, sleep=clock.advance).wait == "sleep"
    assert HardwarePlant(RecordingController(2), rate=1000, wall_clock=clock).wait == "sleep"
    assert HardwarePlant(RecordingController(2), rate=1000, wall_clock=clock, sleep=clock.advance,
                         wait="spin").wait == "spin"


def test_a_spinning_step_polls_the_clock_to_its_tick_and_never_sleeps():
    clock = PollClock(1e-5)
    plant = HardwarePlant(RecordingController(2), rate=1000, realtime=True, wall_clock=clock, sleep=_no_sleep,
                          wait="spin")
    res = run_loop(plant, Const(np.zeros(2)), steps=6)
    assert res.deadline_misses == 0 and res.wait == "spin" and res.summary()["wait"] == "spin"
    # six ticks of 1 ms, each reached by polling in steps of 10 us (a few reads past the last one)
    assert 0.006 <= clock.t < 0.0062
    assert clock.reads > 500


def test_a_spinning_loop_keeps_the_grid_and_skips_missed_ticks():
    """The same lateness rule as a sleeping loop: a step that overruns by 1.5 periods is late
    by about 1.5 ms, one tick is skipped, and the next step is on the grid again."""
    clock = PollClock(1e-6)

    def work(call):
        clock.advance(0.0025 if call == 3 else 0.0003)

    plant = HardwarePlant(RecordingController(2), rate=1000, realtime=True, wall_clock=clock, sleep=_no_sleep,
                          wait="spin")
    res = run_loop(plant, Const(np.zeros(2), work), steps=8)
    assert res.deadline_misses == 1 and plant.skipped_ticks == 1
    late = np.asarray(res.lateness)
    assert late[3] == pytest.approx(0.0015, abs=5e-5)
    assert np.all(np.delete(late, 3) == 0)
    assert clock.t == pytest.approx(0.009, abs=5e-5)


def test_spin_until_yields_on_every_turn():
    clock = PollClock(1.0)
    yields = []
    plant_mod.spin_until(5.0, clock, lambda: yields.append(clock.t))
    assert clock.t == 5.0 and yields == [1.0, 2.0, 3.0, 4.0]
    clock = PollClock(1.0)
    plant_mod.spin_until(3.0, clock)            # no yield function: polls only
    assert clock.t == 3.0


def test_sched_yield_is_libc_s_on_linux():
    import sys

    f = plant_mod._sched_yield()
    if sys.platform.startswith("linux"):
        assert f is not None and f() == 0


def test_a_real_spinning_loop_reaches_every_tick_on_time_or_counts_it():
    """On the real clock at 1 kHz: the ticks are 1 ms apart on average and every late one is counted."""
    plant = HardwarePlant(RecordingController(2), rate=1000, realtime=True)
    assert plant.wait == "spin"
    t0 = time.monotonic()
    res = run_loop(plant, Const(np.zeros(2)), steps=50)
    elapsed = time.monotonic() - t0
    assert res.wait == "spin" and res.steps == 50
    assert elapsed >= 0.049
    assert res.deadline_misses == int(np.count_nonzero(np.asarray(res.lateness) > 0))


def test_track_reports_how_its_steps_waited(capsys):
    code, out, err = run(capsys, "track", "extensa", "--realtime", "--rate", "1000", "--duration", "0.05",
                         "--json")
    assert code == 0, err
    assert json.loads(out)["realtime"]["wait"] == "spin"
    code, out, err = run(capsys, "track", "extensa", "--realtime", "--rate", "1000", "--duration", "0.05",
                         "--wait", "sleep", "--json")
    assert code == 0, err
    assert json.loads(out)["realtime"]["wait"] == "sleep"
    code, out, err = run(capsys, "track", "extensa", "--realtime", "--rate", "100", "--duration", "0.1")
    assert code == 0, err
    assert "waits: sleep" in out


def test_track_says_wait_has_no_effect_in_simulated_time(capsys):
    code, out, err = run(capsys, "track", "extensa", "--duration", "0.1", "--wait", "spin", "--json")
    assert code == 0
    assert "softctl: warning: --wait has no effect: the simulated rig runs in simulated time" in err
    assert "realtime" not in json.loads(out)


def test_track_refuses_an_unknown_wait_in_one_line(capsys):
    code, out, err = run(capsys, "track", "extensa", "--realtime", "--wait", "busy")
    assert code == 2 and err.count("\n") == 1 and "busy" in err and "Traceback" not in err
