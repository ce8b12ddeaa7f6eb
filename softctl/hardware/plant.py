"""Hardware as a plant of the one step interface: ``y = plant.make_step(u)``.

:class:`HardwarePlant` holds a pressure controller *inside* a
:class:`~softctl.hardware.safety.SafeController` (it wraps whatever it is given,
so nothing built on the plant can reach the driver around the safety layer) and
any number of pose sensors, and owns the time base:

* simulated time: for a driver with an ``advance(dt)`` method (the simulated
  rig), each step advances the rig by ``dt = 1/rate`` and returns at once;
* wall clock (``realtime=True``, and always for real hardware): each step waits
  until the next tick of a fixed grid ``t0 + k dt``; a step that ends after its
  tick is late, its lateness is recorded, and ticks already missed are skipped so
  the grid keeps its phase. A simulated rig in real-time mode advances by the
  wall time that passed.

How a step waits for its tick (``wait``, :data:`WAITS`): ``"sleep"`` sleeps in the
operating system; ``"spin"`` polls the clock until the tick, yielding the processor
(``sched_yield``, which also lets other Python threads such as the safety watchdog
take the interpreter lock) on every turn, so it costs a busy core. ``"auto"`` (the
default) spins when the period is at most :data:`SPIN_PERIOD` (2 ms, 500 Hz and up)
on the real clock, and sleeps otherwise. The reason is measured, not assumed: on a
shared 2-core virtual machine a 500 us sleep overshot by 115 us median and 400 us
p99, and the step after a sleep ran about 3x slower than after a spin (cold caches,
a descheduled virtual CPU): at 1 kHz with the C controller, sleeping missed 9-24 %
of the ticks and spinning 0.07-0.13 % in alternating runs (in the host's busiest
minutes a spinning loop too missed several percent, and so did the exported C tree's
own loop example, with no Python in it). At 100 Hz the overshoot is a
few percent of the period, and a sleeping loop leaves the core to others. A spin
and a real-time scheduling policy do not mix: the kernel's real-time throttling
stops a busy real-time task for 50 ms of every second.

``make_step(u)`` writes ``u`` (through the safety layer), waits for the tick,
then reads pressures and sensors and returns a
:class:`~softctl.interfaces.Measurement`. Sensor values that are not finite are
left out of the measurement (and counted per sensor and key:
:attr:`HardwarePlant.rejects`), so estimators skip them instead of seeing zeros.

Sensor health (:class:`SensorHealth`, checked on every reading; a failed check raises
:class:`~softctl.errors.SafetyError`, which ends the run and vents):

* *silent*: a sensor that has given no finite value for ``silent_time`` s (default 0.5 s
  of loop time) -- NaN forever, ``{}`` forever, a dead bus -- is a fault. Loop time is
  simulated time on the simulated rig, wall time on hardware.
* *stuck*: a sensor whose every value stays bit-identical for ``stuck_time`` s (default
  2 s) *while the arm moved in a way that sensor must see* is a fault. "Moved" means the
  measured pressures spanned at least ``stuck_motion`` (default 20 kPa) over that time, in
  the pressure pattern the sensor's keys respond to: for a sensor that reports only
  ``length``, the mean pressure (every model's length grows with it: ExtenSA eq. 18,
  ``l = A Phi_p / (N k) + l0``; a change of bending plane at constant mean pressure leaves
  the length alone); for one that reports only ``alpha``/``beta``, the pressures' deviations
  from their mean (a pure extension leaves a straight arm straight); for any other sensor,
  any bellows' pressure. Requiring motion is what keeps a quantised, noise-free sensor (the
  simulated 1 mm length encoder) from false alarms while the arm holds still or turns its
  bending plane, and a real frozen encoder is still caught the first time the arm moves
  the way it measures.
* a sensor's own ``stuck_after`` attribute (readings; or the plant's ``stuck_steps``) adds
  the older, stricter check for noisy sensors (IMU, motion capture): that many identical
  readings in a row, moving or not, mean a dead bus returning a cached value.

Channel map (:mod:`softctl.hardware.wiring`): the plant is on the *model* side
(``n_channels`` inputs, bellows order); the safety layer stays on the *driver* side.
``make_step(u)`` expands ``u`` to the driver's channels (unused ones 0 Pa, and the
safety layer's limits hold them there), and the measured pressures are picked back
in model order, pressure-sensor gains divided out. Without a map the two sides are
the same.

Shut-down time (:meth:`HardwarePlant.close`): the vent is tried by three layers, the driver
(the Modbus drivers: ``retries + 1`` tries of ``timeout`` each, 4 x 0.5 s and their backoff
by default), the safety layer (:data:`~softctl.hardware.safety.VENT_TRIES` = 2) and the
plant (:data:`VENT_PAUSES`, then the close's own vent). Multiplied out against a hung
device (one that accepts the connection and never answers) that was 8 driver vents of
2.7 s each: with the default Modbus options on a loopback peer the close took 23 s, and
30 s passed from the hang to the exit, for an answer (exit status 3, VENT FAILED) that the
first failed vent had already given (with the limit: 3.8 s and 8 s, the rest being the
driver's own budget for the failing write and the safety layer's re-vent after it,
bounded by the watchdog period). The retries after a failed vent are kept,
because they are what saves a vent that fails fast and then works (a plug-in whose link
drops and comes back, a serial board that missed one frame): against such a failure they
cost milliseconds. They are not kept against a vent that failed *slowly*: a
:class:`~softctl.errors.VentError` from the safety layer already means the driver's whole
retry budget was spent, twice, and a hung device fails the next try the same way after the
same time. So the shut-down has a time limit, :data:`SHUTDOWN_TIME` (3 s; ``shutdown_time``):
the first vent try is always made, and a later try only when it would end within the limit,
judged by the slowest failed try so far (:attr:`SafeController.vent_try_time`). The
shut-down's vents then take at most the limit, or one driver vent call when that alone
takes longer (a driver configured with a long retry budget), plus the difference between
one try and the next; the fault that started the shut-down (a write that spent its retry
budget) comes before that.

Sensor keys: a sensor may declare the names it reports (``keys``); one that does not
is read once when the plant opens (a *probe*, before anything is pressurised), and
its keys are learned from what it returns, then from every later reading. That
probe reading is the first measurement's value, so nothing is read twice.
:meth:`HardwarePlant.sensor_keys` lists declared and learned keys.
"""
from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import numpy as np

from ..errors import HardwareError, InputError, LimitError, SafetyError, ShapeError, VentError
from ..interfaces import Measurement
from .safety import SafeController, SafetyConfig
from .wiring import ChannelMap

#: operator messages (vent retries): ``softctl -v``
_log = logging.getLogger(__name__)

RATE_RANGE = (50.0, 1000.0)

#: attempts to vent when the plant closes, and the pause before each (s): a vent that fails
#: (a dropped connection, a plug-in whose vent raises) is tried again before it is reported,
#: as long as the attempt fits in :data:`SHUTDOWN_TIME`
VENT_PAUSES = (0.0, 0.05, 0.2)
#: s: the time limit of the shut-down's vent tries (:meth:`HardwarePlant.close`). The first try
#: is always made; a further one (the plant's retries, the safety layer's second try, the
#: close's own vent) only when it would end within this limit, judged by the slowest failed try
SHUTDOWN_TIME = 3.0
#: allowed range of ``shutdown_time``, s
SHUTDOWN_TIME_RANGE = (0.05, 60.0)


#: how a wall-clock step waits for its tick (module docstring)
WAITS = ("auto", "sleep", "spin")
#: ``wait="auto"`` spins when the period is at most this, s
SPIN_PERIOD = 0.002
#: a sensor without ``keys`` is read at open until it reports (its names are learned from that
#: reading): at most this many reads, and against the wall clock for at most PROBE_TIME s (one
#: read per loop period), since a slower sensor may have nothing new at the first read
PROBE_READS = 50
PROBE_TIME = 1.0


def _sched_yield() -> Callable[[], Any] | None:
    """libc's ``sched_yield`` through ctypes (which releases the interpreter lock for the call),
    or None where there is none (then a spin polls the clock only)."""
    import ctypes
    import ctypes.util

    try:
        name = ctypes.util.find_library("c")
        f = ctypes.CDLL(name).sched_yield if name else None
    except (OSError, AttributeError):
        return None
    if f is not None:
        f.restype = ctypes.c_int
        f.argtypes = []
    return f


def spin_until(deadline: float, clock: Callable[[], float] = time.monotonic,
               yield_: Callable[[], Any] | None = None) -> None:
    """Poll ``clock`` until it reads ``deadline`` (s), calling ``yield_`` on each turn."""
    if yield_ is None:
        while clock() < deadline:
            pass
        return
    while clock() < deadline:
        yield_()


class VentFailed(VentError):
    """Venting failed on shutdown after every retry: the device may still be pressurised.

    The plant-level form of :class:`~softctl.errors.VentError` (what the safety layer raises
    when one vent fails): it counts the plant's retries.

    Attributes
    ----------
    attempts : vents tried
    cause : the last vent's exception
    """

    def __init__(self, message: str, attempts: int = 0, cause: BaseException | None = None):
        super().__init__(message)
        self.attempts = attempts
        self.cause = cause


@dataclass(frozen=True)
class SensorHealth:
    """When a sensor counts as failed (module docstring). Loop-time seconds and Pa.

    Attributes
    ----------
    silent_time : s without any finite value from a sensor before it is a fault
    stuck_time : s a value may stay bit-identical while the pressures move
    stuck_motion : Pa: the span of some bellows' measured pressure over ``stuck_time``
        that counts as moving
    """

    silent_time: float = 0.5
    stuck_time: float = 2.0
    stuck_motion: float = 20e3

    #: allowed ranges; the checks cannot be switched off, only widened this far
    RANGES = {"silent_time": (0.01, 60.0), "stuck_time": (0.05, 600.0), "stuck_motion": (100.0, 1e6)}

    def __post_init__(self):
        for name, (lo, hi) in self.RANGES.items():
            v = getattr(self, name)
            try:
                x = float(v)
            except (TypeError, ValueError):
                raise InputError(f"sensor health {name} = {v!r} must be a number") from None
            if not (math.isfinite(x) and lo <= x <= hi):
                unit = "Pa" if name == "stuck_motion" else "s"
                raise LimitError(f"sensor health {name} = {v!r} {unit} is outside [{lo:g}, {hi:g}] {unit}")
            object.__setattr__(self, name, x)

    @classmethod
    def from_options(cls, options) -> "SensorHealth":
        """From CLI strings (``--sensor-health KEY=VALUE``): ``silent_time``, ``stuck_time`` (s),
        ``stuck_motion`` (Pa)."""
        opts = dict(options or {})
        unknown = sorted(set(opts) - set(cls.RANGES))
        if unknown:
            raise InputError(f"unknown sensor health option {unknown[0]!r}; known: {', '.join(cls.RANGES)}")
        kw = {}
        for k, v in opts.items():
            try:
                kw[k] = float(v)
            except (TypeError, ValueError):
                raise InputError(f"sensor health {k} = {v!r} must be a number") from None
        return cls(**kw)

    def as_dict(self) -> dict:
        return {"silent_time_s": self.silent_time, "stuck_time_s": self.stuck_time,
                "stuck_motion_pa": self.stuck_motion}


def check_rate(rate: float) -> float:
    """Loop rate in Hz, within 50-1000 Hz (the range the loop is specified for)."""
    try:
        r = float(rate)
    except (TypeError, ValueError):
        raise InputError(f"rate = {rate!r} must be a number (Hz)") from None
    lo, hi = RATE_RANGE
    if not (math.isfinite(r) and lo <= r <= hi):
        raise LimitError(f"rate = {rate!r} Hz is outside [{lo:g}, {hi:g}] Hz")
    return r


class HardwarePlant:
    """Pressure controller (behind the safety layer) + sensors + clock, as a Plant.

    Parameters
    ----------
    controller : a PressureController driver, or a SafeController already wrapping one
    sensors : Sensor objects, or ``(name, instance)`` pairs (the name is used in messages)
    rate : loop rate, Hz (50-1000)
    realtime : run against the wall clock; default: False for a simulated driver
        (one with ``advance``), True otherwise (real hardware cannot run in simulated time)
    safety : :class:`SafetyConfig` (ignored when ``controller`` is already a SafeController)
    stuck_steps : override of the sensors' ``stuck_after`` (0 switches that check off)
    health : :class:`SensorHealth` (default: its defaults)
    wall_clock, sleep : injectable for tests
    wait : how a wall-clock step waits for its tick, one of :data:`WAITS` (module docstring):
        ``"auto"`` spins at periods up to :data:`SPIN_PERIOD` when ``wall_clock`` and ``sleep``
        are the defaults, and sleeps otherwise (an injected clock is never spun on unless
        ``wait="spin"`` asks for it)
    channel_map : :class:`~softctl.hardware.wiring.ChannelMap` (default: one to one). With a
        bare driver the safety layer is built with the unused channels' limits narrowed to
        0 Pa; an already wrapped ``controller`` must have them so (else :class:`InputError`).
    shutdown_time : s, the time limit of the vent tries when the plant closes (module
        docstring, "Shut-down time"), within :data:`SHUTDOWN_TIME_RANGE`

    Attributes
    ----------
    safe : the SafeController (driver side: ``safe.n_channels`` driver channels)
    channel_map : the :class:`~softctl.hardware.wiring.ChannelMap`
    dt : step, s
    simulated : True when time is simulated
    lateness : lateness of the last tick, s (0 when on time or simulated)
    wait : ``"sleep"`` or ``"spin"``, how a wall-clock step waits (``"auto"`` resolved)
    sensor_rejects : count of non-finite sensor values left out
    rejects : ``{sensor name: {key: count}}`` of those values
    vent_failure : message of the last shutdown whose vents all failed (None if it vented)
    controller_opened : the last :meth:`open` opened the controller and vented it (False: the
        controller's open, or the vent that follows it, failed: nothing was sent, nothing vented)
    driver_pressures : the last pressure reading of every driver channel, Pa, (driver channels,)
    """

    def __init__(self, controller, sensors: Iterable = (), rate: float = 100.0,
                 realtime: bool | None = None, safety: SafetyConfig | None = None,
                 stuck_steps: int | None = None,
                 wall_clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep,
                 channel_map: ChannelMap | None = None, health: SensorHealth | None = None,
                 wait: str = "auto", shutdown_time: float = SHUTDOWN_TIME):
        if wait not in WAITS:
            raise InputError(f"wait = {wait!r}; allowed: {', '.join(WAITS)}")
        lo, hi = SHUTDOWN_TIME_RANGE
        try:
            st = float(shutdown_time)
        except (TypeError, ValueError):
            raise InputError(f"shutdown_time = {shutdown_time!r} must be a number (s)") from None
        if not (math.isfinite(st) and lo <= st <= hi):
            raise LimitError(f"shutdown_time = {shutdown_time!r} s is outside [{lo:g}, {hi:g}] s")
        self.shutdown_time = st
        if isinstance(controller, SafeController):
            self.safe = controller
            if channel_map is not None:
                _check_held(controller, channel_map)
        else:
            if channel_map is not None:
                _check_driver_count(controller, channel_map)
                safety = channel_map.safety_config(safety, _driver_limits(controller))
            self.safe = SafeController(controller, safety)
        self.channel_map = channel_map if channel_map is not None else ChannelMap.identity(self.safe.n_channels)
        self._mapped = not self.channel_map.is_identity
        if self.channel_map.n_driver != self.safe.n_channels:
            raise InputError(f"channel map is for {self.channel_map.n_driver} driver channels; the controller "
                             f"has {self.safe.n_channels}")
        self.rate = check_rate(rate)
        self.dt = 1.0 / self.rate
        inner = self.safe.inner
        can_simulate = self.safe.simulated
        if realtime is None:
            realtime = not can_simulate
        if not realtime and not can_simulate:
            raise InputError(f"controller {type(inner).__name__} has no simulated time; "
                             "it runs only against the wall clock (realtime=True)")
        self.realtime = bool(realtime)
        self.simulated = not self.realtime
        self._advance = self.safe.advance if can_simulate else None
        self.sensors: list[tuple[str, Any]] = []
        for s in sensors:
            name, obj = s if isinstance(s, tuple) else (type(s).__name__, s)
            self.sensors.append((str(name), obj))
        if stuck_steps is not None and (int(stuck_steps) != stuck_steps or stuck_steps < 0):
            raise InputError(f"stuck_steps = {stuck_steps!r} must be an integer >= 0")
        self.stuck_steps = stuck_steps
        self._wall = wall_clock
        self._sleep = sleep
        if wait == "auto":
            real = wall_clock is time.monotonic and sleep is time.sleep
            wait = "spin" if real and self.dt <= SPIN_PERIOD else "sleep"
        self.wait = wait
        self._yield = _sched_yield() if wait == "spin" else None
        self._t0 = 0.0
        self._deadline = 0.0
        self._last_advance_wall = 0.0
        self._sim_t0 = 0.0
        self.lateness = 0.0
        self.skipped_ticks = 0
        self.sensor_rejects = 0
        self.rejects: dict[str, dict[str, int]] = {}
        self.health = health if health is not None else SensorHealth()
        if not isinstance(self.health, SensorHealth):
            raise InputError(f"health must be a SensorHealth, not {type(self.health).__name__}")
        self._repeat: dict[tuple[str, str], tuple[float, int]] = {}
        self._last_valid: dict[str, float] = {}
        self._same: dict[str, list] = {}
        self.vent_failure: str | None = None
        self.vent_attempts = 0
        self.controller_opened = False
        self._opened_sensors: list = []
        self.driver_pressures = np.full(self.safe.n_channels, np.nan)
        # keys learned from what each sensor returned, in first-seen order
        self._learned: dict[str, list[str]] = {name: [] for name, _ in self.sensors}
        self._probe: dict[str, Mapping] = {}

    @property
    def n_channels(self) -> int:
        """Model-side channels (bellows): the length of a command and of the measured pressures."""
        return self.channel_map.n_model

    @property
    def driver_channels(self) -> int:
        """The driver's channel count (the safety layer's side)."""
        return self.safe.n_channels

    @property
    def limits(self):
        """Model-side limits ``(lo, hi)``, Pa, (n_channels,) each: the safety layer's limits of
        the driver channel that feeds each bellows."""
        lo, hi = self.safe.limits
        if not self._mapped:
            return lo, hi
        return self.channel_map.pick(lo), self.channel_map.pick(hi)

    @property
    def last_command(self) -> np.ndarray:
        """Model-side copy of the safety layer's last sent command, Pa, (n_channels,): NaN before the
        first command (use it as an EKF's ``command_source``)."""
        c = self.safe.last_command
        return self.channel_map.pick(c) if self._mapped else np.array(c, float)

    def declared_keys(self, sensor) -> list[str]:
        """The ``keys`` a sensor declares (empty if it declares none)."""
        ks = getattr(sensor, "keys", ())
        return [str(k) for k in (() if callable(ks) else ks or ())]

    def sensor_keys(self) -> list[str]:
        """Value names the sensors report: declared (``keys``) and learned from their readings, in order."""
        out: list[str] = []
        for name, s in self.sensors:
            for k in self.declared_keys(s) + self._learned.get(name, []):
                if k not in out:
                    out.append(k)
        return out

    def sensor_report(self) -> dict[str, list[str]]:
        """Per sensor name, the keys it declared or was seen to report."""
        return {name: list(dict.fromkeys(self.declared_keys(s) + self._learned.get(name, [])))
                for name, s in self.sensors}

    # -- lifecycle ---------------------------------------------------------------------
    def open(self) -> None:
        """Open the controller (vented) and the sensors; start the clock."""
        self.controller_opened = False
        self.safe.open()
        self.controller_opened = True
        self._probe.clear()
        try:
            for _, s in self.sensors:
                s.open()
                self._opened_sensors.append(s)
            for name, s in self.sensors:
                if not self.declared_keys(s):
                    # nothing declared: learn the keys from its first reading (the arm is vented)
                    r = self._probe_sensor(name, s)
                    self._probe[name] = r
                    self._learn(name, r)
        except BaseException:
            self.close(failing=True)
            raise
        now = self._wall()
        self._t0 = now
        self._deadline = now + self.dt
        self._last_advance_wall = now
        self._sim_t0 = float(self.safe.clock()) if self._advance is not None else 0.0
        self._repeat.clear()
        self._same.clear()
        self._last_valid = {name: 0.0 for name, _ in self.sensors}

    def close(self, failing: bool = False) -> None:
        """Vent (retried, :data:`VENT_PAUSES`) and close the controller, then close the sensors
        (always all of them). No stop signal interrupts this (:func:`softctl.stopping.vent_guard`).

        When every vent failed (the retries and the safety layer's vent on close),
        :attr:`vent_failure` says so and :class:`VentFailed` is raised,
        also when ``failing`` (an exception already on its way: the vent failure is the worse news;
        the first exception is its ``__context__``). A failure to close after a good vent raises
        :class:`~softctl.errors.HardwareError` only when not ``failing``.
        """
        from ..stopping import vent_guard

        with vent_guard():
            was_open = self.safe.is_open
            deadline = self.safe.wall_now() + self.shutdown_time
            vent_error = self._vent_retrying(deadline)
            close_error = None
            # the close's own vent is one more try: made unless it would end past the deadline
            vent_again = vent_error is None or not self._past(deadline, 0.0)
            try:
                if vent_again:
                    self.safe.close(deadline=deadline)   # vents once more, then closes the driver
                else:
                    self.safe._close(vent=False)         # closes the driver (always)
                    _log.info("no vent on close: it would end past the shut-down time limit of %g s",
                              self.shutdown_time)
            except BaseException as e:  # noqa: BLE001 - reported below
                close_error = e
            if vent_error is not None and vent_again and close_error is None and was_open:
                # the close's own vent went through (it raises VentError otherwise): vented after all
                _log.info("vented on close after %d failed vent attempts", self.vent_attempts)
                vent_error, self.vent_failure = None, None
            errors = []
            while self._opened_sensors:
                s = self._opened_sensors.pop()
                try:
                    s.close()
                except Exception as e:  # noqa: BLE001 - keep closing the others
                    errors.append(e)
        if vent_error is not None:
            raise VentFailed(self.vent_failure, self.vent_attempts, vent_error) from vent_error
        if close_error is not None and not failing:
            raise HardwareError(f"closing the controller failed: {close_error}") from close_error
        if errors and not failing:
            raise HardwareError(f"closing a sensor failed: {errors[0]}") from errors[0]

    def _past(self, deadline: float, pause: float) -> bool:
        """A vent try started after ``pause`` s would end past ``deadline`` (judged by the
        slowest failed try, :attr:`SafeController.vent_try_time`)."""
        return self.safe.wall_now() + pause + self.safe.vent_try_time > deadline

    def _vent_retrying(self, deadline: float) -> BaseException | None:
        """Vent until one succeeds, :data:`VENT_PAUSES` is used up or the next attempt would end
        past ``deadline`` (the first is always made); returns the last error."""
        self.vent_failure = None
        self.vent_attempts = 0
        if not self.safe.is_open:
            return None
        error = None
        cut_short = False
        for i, pause in enumerate(VENT_PAUSES):
            if i and self._past(deadline, pause):
                cut_short = True
                break
            if pause:
                self._sleep(pause)
            self.vent_attempts += 1
            try:
                self.safe.vent(deadline=deadline)
                return None
            except BaseException as e:  # noqa: BLE001 - a vent must be retried, whatever it raised
                error = e
                _log.info("vent attempt %d of %d failed (%s: %s)", self.vent_attempts, len(VENT_PAUSES),
                          type(e).__name__, e)
        short = (f"; no further attempt: it would end past the shut-down time limit of {self.shutdown_time:g} s"
                 if cut_short else "")
        self.vent_failure = (f"VENT FAILED, the device may still be pressurised: {self.vent_attempts} "
                             f"attempts to vent failed (last: {type(error).__name__}: {error}){short}")
        return error

    def __enter__(self) -> "HardwarePlant":
        self.open()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(failing=exc is not None)

    # -- time ------------------------------------------------------------------------
    def now(self) -> float:
        """Time since open, s: simulated time, or wall time in real-time mode."""
        if self.simulated:
            return float(self.safe.clock()) - self._sim_t0
        return self._wall() - self._t0

    def tick(self) -> float:
        """Wait for the next step (advance the simulation, or sleep); returns the lateness, s."""
        self._probe.clear()          # a probe reading is fresh only at the instant of open
        if self.simulated:
            self._advance(self.dt)
            self.lateness = 0.0
            return 0.0
        now = self._wall()
        late = now - self._deadline
        if late <= 0:
            if self.wait == "spin":
                spin_until(self._deadline, self._wall, self._yield)
            else:
                self._sleep(-late)
            self.lateness = 0.0
        else:
            self.lateness = late
            skip = int(late // self.dt)
            self.skipped_ticks += skip
            self._deadline += skip * self.dt
        self._deadline += self.dt
        if self._advance is not None:
            w = self._wall()
            self._advance(max(0.0, w - self._last_advance_wall))
            self._last_advance_wall = w
        return self.lateness

    def truth(self) -> dict[str, float]:
        """The driver's hidden truth (a simulated rig's ``truth()``), ``{}`` for real hardware."""
        f = getattr(self.safe.inner, "truth", None)
        return dict(f()) if callable(f) else {}

    # -- one step ----------------------------------------------------------------------
    def write(self, u) -> np.ndarray:
        """Send ``u`` (Pa, (n_channels,), bellows order) through the safety layer; returns what
        was sent, in the same order."""
        if not self._mapped:
            return self.safe.write(u)
        try:
            cmd = np.asarray(u, dtype=float)
        except (TypeError, ValueError):
            raise SafetyError(f"command refused: {u!r} is not an array of numbers; "
                              "holding the last safe command") from None
        if cmd.shape != (self.n_channels,):
            raise ShapeError(f"command refused: shape {cmd.shape} but the arm has {self.n_channels} bellows "
                             f"({self.channel_map.describe()}), shape ({self.n_channels},); "
                             "holding the last safe command")
        return self.channel_map.pick(self.safe.write(self.channel_map.expand(cmd)))

    def _probe_sensor(self, name: str, s) -> Mapping:
        """The first reading of a sensor that declares no ``keys``: read until it reports
        (:data:`PROBE_READS`, :data:`PROBE_TIME`). One that never does is an error: its names
        would be unknown to the log's header and to the estimator's checks, and its values
        would land where nothing reads them."""
        start = self._wall()
        for i in range(PROBE_READS):
            r = self._read_sensor(name, s)
            if r:
                return r
            if self.realtime:
                if self._wall() - start + self.dt > PROBE_TIME:
                    break
                self._sleep(self.dt)
        raise HardwareError(f"sensor {name} declares no keys and reported nothing in {i + 1} readings at open "
                            f"({self._wall() - start:.2f} s): softctl cannot know what it measures (the log's "
                            "columns, the estimator's checks); give its class a `keys` attribute naming the "
                            "values it reports, or check that it is connected")

    def _read_sensor(self, name: str, s) -> Mapping:
        r = s.read()
        if not isinstance(r, Mapping):
            raise HardwareError(f"sensor {name}: read() returned {type(r).__name__}, not a dict")
        return r

    def _learn(self, name: str, r: Mapping) -> None:
        seen = self._learned.setdefault(name, [])
        for k in r:
            if str(k) not in seen:
                seen.append(str(k))

    def measure(self) -> Measurement:
        """Read pressures (model order, sensor gains divided out) and sensors now."""
        raw = self.safe.read()
        self.driver_pressures = raw
        p = self.channel_map.measured(raw) if self._mapped else raw
        values: dict[str, float] = {}
        now = self.now()
        health = self.health
        for name, s in self.sensors:
            r = self._probe.pop(name) if name in self._probe else self._read_sensor(name, s)
            self._learn(name, r)
            limit = self.stuck_steps if self.stuck_steps is not None else getattr(s, "stuck_after", None)
            fresh = {}
            for k, v in r.items():
                try:
                    x = float(v)
                except (TypeError, ValueError):
                    x = math.nan
                if not math.isfinite(x):
                    self.sensor_rejects += 1
                    per = self.rejects.setdefault(name, {})
                    per[str(k)] = per.get(str(k), 0) + 1
                    continue
                fresh[str(k)] = x
                if limit:
                    self._check_stuck(name, k, x, int(limit))
                values[str(k)] = x
            if fresh:
                self._last_valid[name] = now
                self._check_moving(name, fresh, p, now)
            elif now - self._last_valid.get(name, now) >= health.silent_time:
                bad = self.rejects.get(name, {})
                what = (f"{sum(bad.values())} non-finite values rejected" if bad else "nothing returned")
                raise SafetyError(f"sensor {name} is silent: no finite value for "
                                  f"{now - self._last_valid[name]:.3g} s ({what}; limit silent_time "
                                  f"{health.silent_time:g} s)")
        return Measurement(t=now, pressures=p, sensors=values)

    def _check_moving(self, name: str, fresh: dict, p: np.ndarray, now: float) -> None:
        """The stuck-while-moving check of one sensor's finite values (module docstring)."""
        keys = fresh.keys()
        if keys <= {"length"}:
            m, what = np.array([p.mean()]), "mean pressure"
        elif keys <= {"alpha", "beta"}:
            m, what = p - p.mean(), "pressure differences"
        else:
            m, what = p, "pressures"
        st = self._same.get(name)
        if st is None or st[0] != fresh or st[2].shape != m.shape:
            self._same[name] = [fresh, now, m.copy(), m.copy()]
            return
        lo, hi = st[2], st[3]
        np.minimum(lo, m, out=lo)
        np.maximum(hi, m, out=hi)
        h = self.health
        if now - st[1] >= h.stuck_time:
            span = float(np.max(hi - lo)) if hi.size else 0.0
            if span >= h.stuck_motion:
                shown = ", ".join(f"{k} = {v!r}" for k, v in fresh.items())
                raise SafetyError(f"sensor {name} is stuck: {shown} unchanged for {now - st[1]:.3g} s while the "
                                  f"{what} moved by {span / 1e3:.3g} kPa (limits: stuck_time {h.stuck_time:g} s, "
                                  f"stuck_motion {h.stuck_motion / 1e3:g} kPa)")

    def _check_stuck(self, name: str, key: str, x: float, limit: int) -> None:
        last, count = self._repeat.get((name, key), (None, 0))
        count = count + 1 if last == x else 1
        self._repeat[(name, key)] = (x, count)
        if count >= limit:
            raise SafetyError(f"sensor {name} is stuck: {key} = {x!r} identical for {count} "
                              f"readings in a row (limit {limit})")

    def make_step(self, u) -> Measurement:
        """Write ``u``, wait one step, measure (the Plant interface)."""
        self.write(u)
        self.tick()
        return self.measure()


def build_plant(controller: str | Any = "sim", options: Mapping[str, Any] | None = None,
                sensors: Iterable = (), rate: float = 100.0, realtime: bool | None = None,
                safety: SafetyConfig | None = None, stuck_steps: int | None = None,
                channel_map=None, n_inputs: int | None = None,
                health: SensorHealth | None = None, wait: str = "auto") -> HardwarePlant:
    """A :class:`HardwarePlant` from plug-in names.

    Parameters
    ----------
    controller : plug-in name (``softctl.pressure_controllers``) or a driver object
    options : keyword options of the controller (strings are converted). The reserved option
        ``channel_map`` (1-based driver channel of each bellows, ``"3,4,1,2,6,5"``) is taken out
        here and never reaches the driver
    sensors : sensor plug-in names, or ``(name, options)`` pairs, or Sensor objects
    rate, realtime, safety, stuck_steps, health, wait : see :class:`HardwarePlant`
    channel_map : a parameter file's :class:`~softctl.hardware.wiring.WiringTable` (``[wiring]``),
        a :class:`~softctl.hardware.wiring.ChannelMap`, or None
    n_inputs : the model's input count, when a model will drive the plant: without a map, a
        driver with a different channel count is an error that asks for one
        (:func:`softctl.hardware.wiring.resolve_map`)
    """
    from .plugins import create_controller, create_sensor
    from .wiring import resolve_map, split_options

    options, option_map = split_options(options)
    drv = create_controller(controller, options) if isinstance(controller, str) else controller
    n_driver = int(getattr(drv, "n_channels", 0) or 0)
    name = controller if isinstance(controller, str) else type(drv).__name__
    cmap = resolve_map(n_driver, option_map, channel_map, n_inputs, f"controller {name!r}") if n_driver >= 1 \
        else None
    if isinstance(drv, SafeController):
        safe = drv
        if cmap is not None and not cmap.is_identity:
            _check_held(safe, cmap)
    else:
        cfg = cmap.safety_config(safety, _driver_limits(drv)) if cmap is not None and cmap.unused else safety
        safe = SafeController(drv, cfg)
    objs = []
    for s in sensors:
        # sensors that ride on the controller get a read-only view of it (create_sensor makes it)
        if isinstance(s, str):
            objs.append((s, create_sensor(s, None, controller=safe)))
        elif isinstance(s, tuple) and len(s) == 2 and isinstance(s[0], str) and (
                s[1] is None or isinstance(s[1], Mapping)):
            objs.append((s[0], create_sensor(s[0], s[1], controller=safe)))
        else:
            objs.append(s)
    return HardwarePlant(safe, objs, rate=rate, realtime=realtime, stuck_steps=stuck_steps, channel_map=cmap,
                         health=health, wait=wait)


def _driver_limits(drv):
    """A driver's ``(lo, hi)`` as arrays of its channel count (checked again by the safety layer)."""
    n = int(drv.n_channels)
    try:
        lo, hi = drv.limits
        return (np.array(np.broadcast_to(np.asarray(lo, float), (n,))),
                np.array(np.broadcast_to(np.asarray(hi, float), (n,))))
    except (AttributeError, TypeError, ValueError):
        raise HardwareError(f"controller {type(drv).__name__}: limits must be (min, max) arrays of shape "
                            f"({n},) in Pa") from None


def _check_driver_count(drv, cmap: ChannelMap) -> None:
    n = int(getattr(drv, "n_channels", 0) or 0)
    if n != cmap.n_driver:
        raise InputError(f"channel map is for {cmap.n_driver} driver channels; controller "
                         f"{type(drv).__name__} has {n}")


def _check_held(safe: SafeController, cmap: ChannelMap) -> None:
    """An already wrapped controller must hold the map's unused channels at 0 Pa."""
    _check_driver_count(safe, cmap)
    lo, hi = safe.limits
    loose = [c for c in cmap.unused if lo[c] != 0.0 or hi[c] != 0.0]
    if loose:
        c = loose[0]
        raise InputError(f"unused driver channel {c + 1} is not held at 0 Pa by the safety layer (limits "
                         f"[{lo[c]:g}, {hi[c]:g}] Pa); build the SafeController with "
                         "ChannelMap.safety_config(...)")
