"""The safety layer that wraps every pressure controller.

:class:`SafeController` sits between everything that produces commands (the run
loop, ``softctl hw check``, user scripts) and a driver implementing
:class:`~softctl.hardware.PressureController`. It is itself a
``PressureController``, so code that works with a driver works with the wrapped
driver; the run loop only ever talks to hardware through it (see
:class:`softctl.hardware.plant.HardwarePlant`). Sensor plug-ins never get it: they
get a :class:`ControllerView`, which cannot write (see below).

Guarantees, for every value that reaches the driver's ``write``:

* it has shape ``(n_channels,)`` and is finite: a command with the wrong shape
  raises :class:`~softctl.errors.ShapeError`, one with NaN/inf raises
  :class:`~softctl.errors.SafetyError`; in both cases nothing is sent, so the
  device holds the last safe command;
* it lies inside the per-channel limits (the driver's ``limits``, optionally
  narrowed by the user, never widened): values outside are clamped, and every
  clamped channel is counted in :attr:`SafeController.clamp_counts`. The limits are
  fixed at construction: :attr:`SafeController.limits` hands out read-only copies and
  cannot be rebound, nor can the slew rate, the watchdog period or the configuration;
* it differs from the previous value sent by at most
  ``slew_rate * min(elapsed, slew_window)`` (Pa/s times seconds of the controller's time
  base since the previous command or vent, at most :data:`DEFAULT_SLEW_WINDOW` = 20 ms by
  default, the period of the slowest run loop) on every channel: time without a command
  (setting up before the first one, a slow step) is not saved up into one jump; venting
  is the one allowed jump (to 0 Pa gauge), and the slew limit then ramps up from 0,
  every vent included (the watchdog's, one made while a driver call blocked, the
  vent at ``open``); on a channel whose limits exclude 0 Pa, the limits win: the
  first command after a vent jumps to the nearest limit and ramps from there;
* it is sent only between :meth:`~SafeController.open` and
  :meth:`~SafeController.close` (otherwise :class:`~softctl.errors.SafetyError`).

Links that come back: a driver that re-establishes a lost link by itself (the Modbus
drivers reconnect within a call) may find a device that restarted with other set-points
than the last one sent (a power blip, a re-plugged cable, a fieldbus fail-safe that zeroed
its outputs), so the layer's slew reference would be wrong. Such a driver counts its
reconnections in an integer attribute ``reconnects`` (documented-optional: a driver that
never reconnects by itself has none). When a call changes that count, the layer vents at
once (reason ``"reconnect"``, counted in :attr:`SafeController.reconnect_vents`) and the next
command ramps up from 0 Pa, as after any vent; a ``write`` that changed it returns 0 Pa.
A driver that reconnects without counting it is outside this guarantee: it must raise
instead.

Settings have finite ranges (:data:`SLEW_RATE_RANGE`, :data:`WATCHDOG_RANGE`): no
setting switches a check off. ``thread=False`` (no watchdog thread: the watchdog is
checked only on calls and :meth:`SafeController.poll`) is accepted only for a driver
in simulated time (one with ``advance()``, like the simulated rig) or with an
injected wall clock (tests that drive the watchdog themselves).

Watchdog: the device is vented within ``watchdog`` seconds of wall time of the last
valid command (refused commands do not count: a controller that only produces NaN
is vented too), and the layer latches; the next ``write`` raises
:class:`~softctl.errors.SafetyError` until :meth:`~SafeController.reset_watchdog`.
To keep that promise the layer trips after :attr:`SafeController.trip_after`
``= watchdog - grace`` seconds without a command, ``grace = min(watchdog / 8, 50 ms)``
being the time a driver call that holds the lock gets to finish. A background thread
sleeps until the moment the watchdog falls due (it does not poll on a grid), because a
check made only on the next call cannot vent while the host loop hangs (a solver
stuck for seconds, a blocked sensor read), which is exactly when venting matters;
every call checks it again with the same clock, which keeps the behaviour
deterministic with a fake clock and ``thread=False``. The watchdog starts counting at
the first command after ``open`` (setting up a controller may take long; the device
is vented then).

All driver calls are serialised by one lock, so the thread's vent normally never
interleaves with a write on the same transport. One exception, chosen because a
vented arm matters more than a clean transport: when the watchdog is due and a
driver call still holds the lock after the grace time, the thread calls the
driver's ``vent()`` without the lock (counted in :attr:`SafeController.emergency_vents`).
A command that was in flight then (a ``write`` blocked in the driver) can reach the
device after that vent; when it returns, the layer vents again under the lock, keeps
the fault latched and raises, so the vent is always the device's last word. A driver
for which a concurrent vent is unsafe should guard ``vent`` with its own lock or use
a second connection; a driver whose vent blocks as well needs a device-side
heartbeat (the serial board has one).

Time to vent, precisely: the layer calls the driver's ``vent()`` between
``trip_after`` and :attr:`SafeController.vent_bound` ``= watchdog`` seconds after the
last accepted command, plus the time the operating system takes to wake a thread
(well under a millisecond on an idle machine, some milliseconds under heavy load);
the device is vented when the driver's ``vent()`` returns (a driver with retries
takes longer when its link is down). With ``thread=False`` the vent happens at the
next call. Each trip is recorded in :attr:`SafeController.last_trip`.

A failed vent is never silent: the layer tries :data:`VENT_TRIES` times, then
records a :class:`VentFailure` in :attr:`SafeController.vent_failures` and raises
:class:`~softctl.errors.VentError`; a vent that failed in the watchdog thread is
retried by the thread and raised by the next call. A caller with a time limit (the
plant's shut-down, :data:`softctl.hardware.plant.SHUTDOWN_TIME`) gives ``vent`` and
``close`` a ``deadline``: the first try is always made, a further one only when it
would end by the deadline, judged by the slowest failed try since the last vent that
went through (:attr:`SafeController.vent_try_time`). Against a hung device every try
fails after the driver's whole retry budget, so a retry there only adds that budget again. :func:`shutdown` raises it even
while another exception is propagating (that one becomes its ``__context__``).
:meth:`SafeController.trip` latches a fault and has the thread vent at once; it takes
no lock, so a signal handler or another thread may call it.

Two clocks: the watchdog always uses wall time (``time.monotonic``); the slew
limit uses the driver's own time base if it has one (a ``clock()`` method, as the
simulated rig does, whose time advances by ``dt`` per loop step however fast the
loop runs), else ``time.monotonic``. A driver's clock is checked before the slew
limit trusts it: it must return finite seconds that never decrease (else the
command is refused); for a driver in real time (no ``advance()``) a step never gets
more time than the wall clock says passed, and a clock that runs at less than half
or more than twice the wall clock's rate (over at least :data:`CLOCK_CHECK_AFTER` s;
milliseconds, minutes) vents and latches.

Sensors: :func:`controller_view` gives a read-only :class:`ControllerView` of a
controller (what :func:`softctl.hardware.plugins.create_sensor` passes to a sensor
that takes a ``controller``). It offers ``n_channels``, ``limits``, ``read()`` (the
measured pressures, checked by the layer), ``clock()`` and ``driver_type``, plus the
attributes the driver lists in its class attribute ``sensor_attributes`` (a tuple of
names; data attributes and methods alike). Values are handed out as copies (numpy
arrays read-only); only numbers, strings, bytes, numpy arrays and tuples (NamedTuples
keep their type), lists, dicts or frozen dataclasses of them can be shared, so no
result holds a reference to the driver. Names that
start with ``_`` or that command the device (``write``, ``vent``, ``open``,
``close``, ``advance``, ...) cannot be shared. This closes the handles Python code
reaches by ordinary means (attributes, results); it is not a sandbox: plug-ins run
in the same interpreter, and code that digs through interpreter internals (``gc``,
closures) is outside any guarantee.
"""
from __future__ import annotations

import logging
import contextlib
import dataclasses
import math
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ..errors import HardwareError, InputError, SafetyError, ShapeError, VentError

#: operator messages (trips and vents): ``softctl -v``
_log = logging.getLogger(__name__)

#: default slew-rate limit, Pa/s: 2 MPa/s = 40 kPa per 20 ms step, twice the MPC's rate bound.
DEFAULT_SLEW_RATE = 2e6
#: allowed slew rates, Pa/s: from 1 kPa/s (a 100 kPa move takes 100 s) to 100 kPa/ms, about the
#: fastest set-point change a proportional pneumatic valve can follow; never off
SLEW_RATE_RANGE = (1e3, 1e8)
#: longest time a command's slew allowance counts, s: 20 ms, the period of the run loop's slowest
#: rate (50 Hz), so a loop at its rate is never held back by it, while set-up time before the first
#: command or a slow step cannot be saved up into one jump (at 2 MPa/s: at most 40 kPa per command)
DEFAULT_SLEW_WINDOW = 0.02
#: allowed slew windows, s: 1 ms (a 1 kHz loop) to 1 s
SLEW_WINDOW_RANGE = (1e-3, 1.0)
#: default watchdog period, s of wall time
DEFAULT_WATCHDOG = 1.0
#: allowed watchdog periods, s: from 10 ms (a loop at 100 Hz or faster) to 10 s
WATCHDOG_RANGE = (0.01, 10.0)
#: how often the layer tries a vent before it reports the failure
VENT_TRIES = 2
#: wall time after which a real-time driver's clock rate is checked against the wall clock, s
CLOCK_CHECK_AFTER = 1.0
_CLOCK_RATE_RANGE = (0.5, 2.0)


def _check_narrows(ulo, uhi, lo, hi, name: str) -> None:
    """Refuse finite safety limits outside the driver's own ``[lo, hi]`` (they would change nothing)."""
    for what, user, own, wider in (("p_min", ulo, lo, ulo < lo), ("p_max", uhi, hi, uhi > hi)):
        bad = np.flatnonzero(np.isfinite(user) & wider)
        if bad.size:
            c = int(bad[0])
            raise InputError(f"safety {what} = {user[c]:g} Pa is outside controller {name}'s own limits "
                             f"[{lo[c]:g}, {hi[c]:g}] Pa on channel {c + 1}: safety limits may only narrow "
                             "them; give a value within them or leave it out")


def _in_range(value, what: str, unit: str, rng: tuple[float, float]) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{what} = {value!r} is not a number ({unit})") from None
    lo, hi = rng
    if not (math.isfinite(v) and lo <= v <= hi):
        raise InputError(f"{what} = {v:g} {unit} is outside [{lo:g}, {hi:g}] {unit}; "
                         "the safety layer cannot be switched off")
    return v


@dataclass(frozen=True)
class SafetyConfig:
    """Settings of the safety layer (SI units), checked when created.

    Attributes
    ----------
    limits : optional (min, max) per channel, Pa, arrays of shape (n_channels,) or
        scalars; they can only narrow the driver's own limits, never widen them
    slew_rate : largest rate of change of a command, Pa/s, scalar or one per channel,
        each within :data:`SLEW_RATE_RANGE` (1e3 .. 1e8 Pa/s)
    slew_window : longest time since the previous command (or vent) that a command's slew
        allowance counts, s, within :data:`SLEW_WINDOW_RANGE` (1 ms .. 1 s): a command moves
        each channel by at most ``slew_rate * min(elapsed, slew_window)``. Default 20 ms, the
        period of the run loop's slowest rate; a script that commands less often than that
        ramps more slowly than ``slew_rate`` unless it raises the window
    watchdog : s of wall time after the last command within which the layer has vented
        (it trips ``min(watchdog / 8, 50 ms)`` earlier), within :data:`WATCHDOG_RANGE` (0.01 .. 10 s)
    thread : run the watchdog thread; False (checked only on calls and
        :meth:`SafeController.poll`) only for a driver in simulated time or with an
        injected wall clock (tests)
    only_narrow : a finite ``limits`` value outside the driver's own limits is an error
        rather than left without effect (the CLI's ``--safety p_min/p_max``, which a user
        gives to narrow the limits: a wider one would change nothing)
    """

    limits: tuple | None = None
    slew_rate: float | tuple = DEFAULT_SLEW_RATE
    watchdog: float = DEFAULT_WATCHDOG
    slew_window: float = DEFAULT_SLEW_WINDOW
    thread: bool = True
    only_narrow: bool = False

    def __post_init__(self):
        rates = np.atleast_1d(np.asarray(self.slew_rate, dtype=object))
        if rates.ndim != 1 or rates.size == 0:
            raise InputError(f"slew_rate = {self.slew_rate!r} must be a number or one number per channel")
        checked = tuple(_in_range(r, "slew_rate", "Pa/s", SLEW_RATE_RANGE) for r in rates)
        object.__setattr__(self, "slew_rate", checked[0] if np.ndim(self.slew_rate) == 0 else checked)
        object.__setattr__(self, "watchdog", _in_range(self.watchdog, "watchdog", "s", WATCHDOG_RANGE))
        object.__setattr__(self, "slew_window",
                           _in_range(self.slew_window, "slew_window", "s", SLEW_WINDOW_RANGE))
        if not isinstance(self.thread, (bool, np.bool_)):
            raise InputError(f"thread = {self.thread!r} must be True or False")
        object.__setattr__(self, "thread", bool(self.thread))
        if self.limits is not None and (not isinstance(self.limits, (tuple, list)) or len(self.limits) != 2):
            raise InputError(f"safety limits = {self.limits!r} must be (min, max) in Pa")

    @classmethod
    def from_options(cls, options: dict[str, str]) -> "SafetyConfig":
        """From CLI-style strings: ``slew_rate`` (Pa/s), ``slew_window`` (s), ``watchdog`` (s),
        ``p_min``, ``p_max`` (Pa), ``thread``."""
        opts = dict(options)
        kw: dict[str, Any] = {}
        try:
            if "slew_rate" in opts:
                kw["slew_rate"] = float(opts.pop("slew_rate"))
            if "watchdog" in opts:
                kw["watchdog"] = float(opts.pop("watchdog"))
            if "slew_window" in opts:
                kw["slew_window"] = float(opts.pop("slew_window"))
            if "p_min" in opts or "p_max" in opts:
                kw["limits"] = (float(opts.pop("p_min", "-inf")), float(opts.pop("p_max", "inf")))
        except ValueError as e:
            raise InputError(f"safety option: {e}") from None
        if "thread" in opts:
            v = str(opts.pop("thread")).strip().lower()
            if v not in ("1", "true", "yes", "on", "0", "false", "no", "off"):
                raise InputError(f"safety option thread={v!r} is not a boolean (true/false)")
            kw["thread"] = v in ("1", "true", "yes", "on")
        if opts:
            raise InputError(f"unknown safety option {sorted(opts)[0]!r}; known: "
                             "slew_rate, slew_window, watchdog, p_min, p_max, thread")
        return cls(**kw)


@dataclass(frozen=True)
class VentFailure:
    """A vent that failed :data:`VENT_TRIES` times (what the run loop logs as a fault row).

    Attributes
    ----------
    wall_time : ``time.monotonic()``-based wall time of the last try, s
    reason : why the layer vented ("close", "watchdog", "open", "request", ...)
    tries : attempts made
    error : the driver's last exception, as ``Type: message``
    cut_short : fewer than :data:`VENT_TRIES` tries were made because another would have
        ended past the caller's deadline (the plant's shut-down time limit)
    """

    wall_time: float
    reason: str
    tries: int
    error: str
    cut_short: bool = False

    def message(self, driver: str = "the controller") -> str:
        short = "; no further try: it would end past the shut-down time limit" if self.cut_short else ""
        return (f"venting {driver} failed {self.tries} times ({self.reason}): {self.error}{short}; "
                "the device may still be pressurised")


@dataclass(frozen=True)
class TripRecord:
    """One latched fault of the layer and its vent.

    Attributes
    ----------
    reason : "watchdog", "clock", or the reason given to :meth:`SafeController.trip`
    last_command : wall time of the last accepted command, s (None if none since open)
    vent_time : wall time at which the driver's ``vent()`` was called, s
    emergency : the vent was made without the lock, while a driver call blocked
    """

    reason: str
    last_command: float | None
    vent_time: float
    emergency: bool

    @property
    def latency(self) -> float:
        """Seconds from the last accepted command to the vent (nan without a command)."""
        return math.nan if self.last_command is None else self.vent_time - self.last_command


def _channel_array(value, n: int, what: str) -> np.ndarray:
    try:
        arr = np.array(np.broadcast_to(np.asarray(value, dtype=float), (n,)), dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{what} = {value!r} must be a number or {n} numbers") from None
    return arr


def _frozen(a: np.ndarray) -> np.ndarray:
    out = np.array(a, dtype=float)
    out.setflags(write=False)
    return out


class SafeController:
    """A :class:`~softctl.hardware.PressureController` wrapped in the safety checks.

    Parameters
    ----------
    inner : the driver (any object with ``n_channels``, ``limits``, ``open``,
        ``close``, ``write``, ``read``, ``vent``)
    config : :class:`SafetyConfig` (default: defaults)
    wall_clock : monotonic wall clock for the watchdog, s (injectable for tests;
        default ``time.monotonic``)
    clock : time base of the slew limit, s (default: ``inner.clock`` if the driver
        has one, else ``time.monotonic``)

    Attributes
    ----------
    limits : ((n,), (n,)) read-only copies of the effective limits, Pa
    slew_rate : (n,) read-only, Pa/s
    watchdog : period, s: the device is vented within it (see ``vent_bound``, ``trip_after``)
    clamp_counts : (n_channels,) int, channel values clamped to the limits so far
    slew_counts : (n_channels,) int, channel values held back by the slew limit
    rejected : number of commands refused (shape, NaN/inf, closed, watchdog, clock)
    commands : number of commands sent to the driver
    watchdog_trips : number of times the watchdog vented
    emergency_vents : watchdog vents made while a driver call was blocking (see the module docstring)
    revents : vents repeated because a command was in flight during an emergency vent
    reconnect_vents : vents made because the driver reconnected during a call (``reconnects``)
    vents : successful vents
    vent_failures : list of :class:`VentFailure` (the latest 100)
    last_trip : :class:`TripRecord` of the last latched fault, or None
    last_sent : (n_channels,) copy of the driver's set-point now: the last command sent, 0 after a vent, Pa
    last_command : (n_channels,) copy of the last command sent by ``write`` (not reset by a vent), Pa
    last_clamped, last_slewed : channels changed by the last command (counts)
    """

    _SEALED = frozenset({"_inner", "_config", "_n", "_lo", "_hi", "_rate", "_window", "_watchdog", "_grace",
                         "_trip_after",
                         "_clock", "_wall", "_lock", "_check_clock_rate"})

    def __init__(self, inner, config: SafetyConfig | None = None,
                 wall_clock: Callable[[], float] | None = None,
                 clock: Callable[[], float] | None = None):
        if isinstance(inner, SafeController):
            raise SafetyError("controller is already wrapped in a SafeController")
        if isinstance(inner, ControllerView):
            raise SafetyError("a ControllerView is read-only and cannot be wrapped for writing")
        self._inner = inner
        self._config = config or SafetyConfig()
        name = type(inner).__name__
        try:
            n = int(inner.n_channels)
        except (AttributeError, TypeError, ValueError):
            raise HardwareError(f"controller {name} has no valid n_channels") from None
        if n < 1:
            raise HardwareError(f"controller {name} has n_channels = {n}; need >= 1")
        self._n = n
        lo, hi = self._check_limits(inner, n)
        if self._config.limits is not None:
            ulo = _channel_array(self._config.limits[0], n, "safety limit min")
            uhi = _channel_array(self._config.limits[1], n, "safety limit max")
            if np.isnan(ulo).any() or np.isnan(uhi).any():
                raise InputError(f"safety limits {self._config.limits!r} must not be NaN")
            if self._config.only_narrow:
                _check_narrows(ulo, uhi, lo, hi, name)
            lo, hi = np.maximum(lo, ulo), np.minimum(hi, uhi)
            bad = np.flatnonzero(~(lo <= hi))
            if bad.size:
                c = int(bad[0])
                raise InputError(f"safety limits leave no allowed pressure on channel {c + 1}: "
                                 f"[{lo[c]:.6g}, {hi[c]:.6g}] Pa")
        self._lo, self._hi = _frozen(lo), _frozen(hi)
        self._rate = _frozen(_channel_array(self._config.slew_rate, n, "slew_rate"))
        self._window = float(self._config.slew_window)
        self._watchdog = float(self._config.watchdog)
        # the time a driver call holding the lock gets before the layer vents without it; the
        # watchdog trips that much before its period ends, so that the vent is within the period
        self._grace = min(self._watchdog / 8, 0.05)
        self._trip_after = self._watchdog - self._grace
        simulated = callable(getattr(inner, "advance", None))
        if not self._config.thread and not simulated and wall_clock is None:
            raise InputError(f"safety option thread=false switches the watchdog thread off; allowed only "
                             f"for a driver in simulated time (one with advance(), like the sim rig) or "
                             f"with an injected wall clock (tests), not for controller {name}")
        self._wall = wall_clock or time.monotonic
        inner_clock = getattr(inner, "clock", None)
        if clock is None and inner_clock is not None:
            if not callable(inner_clock):
                raise HardwareError(f"controller {name}: clock must be a method returning seconds")
            self._read_clock(inner_clock, name)
        self._clock = clock or (inner_clock if inner_clock is not None else time.monotonic)
        # a real-time driver's own clock: never trusted beyond the wall clock, and its rate is checked
        self._check_clock_rate = clock is None and inner_clock is not None and not simulated
        self._lock = threading.RLock()
        self._open = False
        self._tripped = False
        self._trip_reason = ""
        self._trip_requested: str | None = None
        self._vent_pending: str | None = None
        self._last_vent_try = -math.inf
        self._slowest_vent_try = 0.0       # s, the slowest failed driver vent since one went through
        self._gen = 0                      # vent generation: bumped by every vent
        self._last_cmd_wall: float | None = None
        self._ref = np.zeros(n)            # slew reference: the set-point now
        self._ref_t = 0.0
        self._ref_wall = 0.0
        self._clock0 = (0.0, 0.0)
        self._last_vent_wall = math.nan
        self._last_command = np.full(n, np.nan)
        self.clamp_counts = np.zeros(n, dtype=np.int64)
        self.slew_counts = np.zeros(n, dtype=np.int64)
        self.last_clamped = 0
        self.last_slewed = 0
        self.rejected = 0
        self.commands = 0
        self.watchdog_trips = 0
        self.emergency_vents = 0
        self.revents = 0
        self.reconnect_vents = 0
        self._reconnects = self._reconnect_count()
        self.vents = 0
        self.vent_failures: deque[VentFailure] = deque(maxlen=100)
        self.last_trip: TripRecord | None = None
        self._wake = threading.Event()
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._sealed = True

    def __setattr__(self, name, value):
        if name in SafeController._SEALED and self.__dict__.get("_sealed"):
            raise AttributeError(f"SafeController.{name} is fixed at construction")
        object.__setattr__(self, name, value)

    # -- helpers ----------------------------------------------------------------------
    @staticmethod
    def _check_limits(inner, n):
        try:
            lo, hi = inner.limits
            lo = np.array(np.broadcast_to(np.asarray(lo, float), (n,)))
            hi = np.array(np.broadcast_to(np.asarray(hi, float), (n,)))
        except (AttributeError, TypeError, ValueError):
            raise HardwareError(f"controller {type(inner).__name__}: limits must be (min, max) "
                                f"arrays of shape ({n},) in Pa") from None
        bad = np.flatnonzero(~(np.isfinite(lo) & np.isfinite(hi) & (lo <= hi)))
        if bad.size:
            c = int(bad[0])
            raise HardwareError(f"controller {type(inner).__name__}: limits of channel {c + 1} "
                                f"[{lo[c]}, {hi[c]}] Pa must be finite with min <= max")
        return lo, hi

    def _reconnect_count(self) -> int | None:
        """The driver's ``reconnects`` count, or None when it keeps none (documented-optional)."""
        v = getattr(self._inner, "reconnects", None)
        return int(v) if isinstance(v, (int, np.integer)) and not isinstance(v, bool) else None

    def _reconnected_locked(self) -> bool:
        """After a driver call: vent when the call reconnected (the device's set-point is unknown)."""
        if self._reconnects is None:
            return False
        count = self._reconnect_count()
        if count == self._reconnects:
            return False
        self._reconnects = count
        self.reconnect_vents += 1
        _log.info("safety layer: controller %s reconnected (reconnects = %s): venting, the next command "
                  "ramps up from 0 Pa", type(self._inner).__name__, count)
        self._vent("reconnect")
        return True

    @staticmethod
    def _read_clock(clock, name: str) -> float:
        raw = clock()
        try:
            t = float(raw)
        except (TypeError, ValueError, OverflowError):
            raise SafetyError(f"controller {name}: clock() returned {raw!r}, not seconds as a float") from None
        if not math.isfinite(t):
            raise SafetyError(f"controller {name}: clock() returned {t!r}, not finite seconds")
        return t

    @property
    def inner(self):
        """The wrapped driver, for trusted code only (writing to it bypasses the checks;
        sensor plug-ins get a :class:`ControllerView` instead)."""
        return self._inner

    @property
    def config(self) -> SafetyConfig:
        return self._config

    @property
    def n_channels(self) -> int:
        return self._n

    @property
    def limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(min, max) arrays (n,), Pa: read-only copies; the layer's own cannot be changed."""
        return _frozen(self._lo), _frozen(self._hi)

    @property
    def slew_rate(self) -> np.ndarray:
        """(n,) slew-rate limit, Pa/s (a read-only copy)."""
        return _frozen(self._rate)

    @property
    def slew_window(self) -> float:
        """Longest time since the previous command that a command's slew allowance counts, s."""
        return self._window

    @property
    def watchdog(self) -> float:
        """Watchdog period, s of wall time."""
        return self._watchdog

    @property
    def vent_bound(self) -> float:
        """Latest time after the last accepted command at which the watchdog calls the driver's
        ``vent()``, s: the watchdog period (plus the thread's wake-up latency)."""
        return self._watchdog

    @property
    def trip_after(self) -> float:
        """Time without an accepted command after which the watchdog trips, s:
        ``watchdog - min(watchdog / 8, 50 ms)`` (the rest of the period is the grace time of a
        driver call that holds the lock)."""
        return self._trip_after

    @property
    def last_sent(self) -> np.ndarray:
        """(n,) the driver's set-point now, Pa: the last command sent, 0 after a vent (a copy)."""
        return self._ref.copy()

    @property
    def last_command(self) -> np.ndarray:
        """(n,) the last command sent by ``write``, Pa (not reset by a vent; a copy)."""
        return self._last_command.copy()

    @property
    def is_open(self) -> bool:
        return self._open

    @property
    def tripped(self) -> bool:
        """True after the layer vented on a fault (watchdog, clock, :meth:`trip`), until :meth:`reset_watchdog`."""
        return self._tripped

    @property
    def clock(self) -> Callable[[], float]:
        """The slew limit's time base (s)."""
        return self._clock

    @property
    def last_vent_failure(self) -> VentFailure | None:
        return self.vent_failures[-1] if self.vent_failures else None

    @property
    def vent_pending(self) -> bool:
        """True while the last vent failed and has not succeeded since."""
        return self._vent_pending is not None

    # -- PressureController ---------------------------------------------------------
    def open(self) -> None:
        """Open the driver and vent it, so that the first command ramps up from 0 Pa."""
        with self._lock:
            if self._open:
                return
            self._inner.open()
            self._open = True
            self._tripped = False
            self._trip_requested = None
            self._last_cmd_wall = None
            try:
                self._vent("open")
            except BaseException:
                self._open = False
                self._close_inner_quietly()
                raise
            self._clock0 = (self._ref_t, self._wall())
        if self._config.thread:
            self._stopping = False
            self._wake.clear()
            self._thread = threading.Thread(target=self._watch, name="softctl-watchdog", daemon=True)
            self._thread.start()

    def close(self, *, deadline: float | None = None) -> None:
        """Vent (:data:`VENT_TRIES` tries; ``deadline`` as for :meth:`vent`), then close the
        driver. Idempotent; the driver is closed even if venting fails (then
        :class:`~softctl.errors.VentError` is raised)."""
        self._close(vent=True, deadline=deadline)

    def _close(self, vent: bool, deadline: float | None = None) -> None:
        self._stop_thread()
        with self._lock:
            if not self._open:
                return
            try:
                if vent:
                    self._vent("close", deadline)
            finally:
                self._open = False
                self._inner.close()

    def _stop_thread(self) -> None:
        self._stopping = True
        self._wake.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            # bounded: a thread stuck in a driver's vent() must not keep the driver open
            t.join(timeout=1.0 + self._grace)
        self._thread = None

    def write(self, pressures) -> np.ndarray:
        """Check, clamp and slew-limit a command, send it; returns what was sent (Pa, (n,))."""
        with self._lock:
            if not self._open:
                self.rejected += 1
                raise SafetyError("command refused: the controller is not open "
                                  "(commands are accepted only between open() and close())")
            self._check_watchdog_locked()
            # An emergency vent latches the trip first, then bumps the generation: read here,
            # before the trip check, a vent by the watchdog thread from now on is seen below.
            gen = self._gen
            if self._tripped:
                self.rejected += 1
                raise SafetyError(f"command refused: {self._trip_message()}; "
                                  "call reset_watchdog() to resume")
            cmd = self._checked_command(pressures)
            lo, hi = self._lo, self._hi
            clamped = np.minimum(np.maximum(cmd, lo), hi)
            nclamp = clamped != cmd
            elapsed, now = self._elapsed_locked()
            # time without a command counts up to the window only: never one jump after a pause
            step = self._rate * min(elapsed, self._window)
            prev = self._ref
            out = np.minimum(np.maximum(clamped, prev - step), prev + step)
            # limits before slew: after a vent a channel whose limits exclude 0 Pa jumps to them
            out = np.minimum(np.maximum(out, lo), hi)
            nslew = out != clamped
            try:
                self._inner.write(out.copy())
            except BaseException:
                if self._gen != gen:
                    self._revent_locked()
                raise
            if self._gen != gen:
                self._revent_locked()
                raise SafetyError("command was in flight while the watchdog vented: vented again and "
                                  f"latched ({self._trip_message()}); call reset_watchdog() to resume")
            wall = self._wall()
            arming = self._last_cmd_wall is None
            np.add(self.clamp_counts, nclamp, out=self.clamp_counts)
            np.add(self.slew_counts, nslew, out=self.slew_counts)
            # one update of the instance dict: the bookkeeping skips the per-attribute seal check
            vars(self).update(_ref=out, _last_command=out, _ref_t=now, _ref_wall=wall, _last_cmd_wall=wall,
                              last_clamped=int(np.count_nonzero(nclamp)),
                              last_slewed=int(np.count_nonzero(nslew)),
                              commands=self.commands + 1)
            if arming:                     # the thread sleeps while disarmed: give it the deadline
                self._wake.set()
            if self._reconnects is not None and self._reconnected_locked():
                return self._ref.copy()    # vented: the set-point now is 0 Pa
            return out.copy()

    def _checked_command(self, pressures) -> np.ndarray:
        try:
            cmd = np.asarray(pressures, dtype=float)
        except (TypeError, ValueError):
            self.rejected += 1
            raise SafetyError(f"command refused: {pressures!r} is not an array of numbers; "
                              "holding the last safe command") from None
        if cmd.shape != (self._n,):
            self.rejected += 1
            raise ShapeError(f"command refused: shape {cmd.shape} but the controller has "
                             f"{self._n} channels, shape ({self._n},); "
                             "holding the last safe command")
        if not all(map(math.isfinite, cmd.tolist())):
            self.rejected += 1
            c = int(np.flatnonzero(~np.isfinite(cmd))[0])
            raise SafetyError(f"command refused: channel {c + 1} = {cmd[c]} is not finite; "
                              "holding the last safe command")
        return cmd

    def _elapsed_locked(self) -> tuple[float, float]:
        """(seconds of the slew time base since the reference was set, its time now), checked."""
        name = type(self._inner).__name__
        try:
            now = self._read_clock(self._clock, name)
        except SafetyError:
            self.rejected += 1
            raise
        if now < self._ref_t:
            self.rejected += 1
            raise SafetyError(f"command refused: clock() of controller {name} went back from "
                              f"{self._ref_t!r} to {now!r} s; holding the last safe command")
        elapsed = now - self._ref_t
        if self._check_clock_rate:
            wall = self._wall()
            elapsed = min(elapsed, max(0.0, wall - self._ref_wall))
            c0, w0 = self._clock0
            if wall - w0 >= CLOCK_CHECK_AFTER:
                rate = (now - c0) / (wall - w0)
                if not _CLOCK_RATE_RANGE[0] <= rate <= _CLOCK_RATE_RANGE[1]:
                    self.rejected += 1
                    self._trip_locked("clock")
                    raise SafetyError(f"clock() of controller {name} advanced {now - c0:.6g} in "
                                      f"{wall - w0:.6g} s of wall time: it must count seconds; vented")
        return elapsed, now

    def read(self) -> np.ndarray:
        """Measured pressures from the driver, checked: shape (n,), finite (else HardwareError)."""
        with self._lock:
            if not self._open:
                raise SafetyError("read refused: the controller is not open")
            self._check_watchdog_locked()
            raw = self._inner.read()
            if self._reconnects is not None:
                self._reconnected_locked()
        try:
            p = np.asarray(raw, dtype=float)
        except (TypeError, ValueError):
            raise HardwareError(f"garbled pressure reading {raw!r}: not numbers") from None
        if p.shape != (self._n,):
            raise HardwareError(f"garbled pressure reading: shape {p.shape}, expected "
                                f"({self._n},)")
        bad = np.flatnonzero(~np.isfinite(p))
        if bad.size:
            c = int(bad[0])
            raise HardwareError(f"garbled pressure reading: channel {c + 1} = {p[c]} is not finite")
        return p

    def vent(self, reason: str = "request", *, deadline: float | None = None) -> None:
        """All channels to 0 Pa gauge (allowed whenever the driver is open); a vent that fails
        :data:`VENT_TRIES` times raises :class:`~softctl.errors.VentError` (``reason`` goes into
        its message and the :class:`VentFailure` record). ``deadline`` (s, on
        :meth:`wall_now`'s clock): no try after the first that would end past it (module
        docstring)."""
        with self._lock:
            if self._open:
                self._vent(reason, deadline)

    def wall_now(self) -> float:
        """The layer's wall clock now, s (``time.monotonic`` unless one was injected): the
        clock of a ``deadline``."""
        return self._wall()

    @property
    def vent_try_time(self) -> float:
        """s: the slowest failed try of the driver's ``vent()`` since the last vent that went
        through (0 when none failed): what the next try is expected to take."""
        return self._slowest_vent_try

    @property
    def simulated(self) -> bool:
        """True if the driver keeps simulated time (has ``advance(dt)``, like the simulated rig)."""
        return callable(getattr(self._inner, "advance", None))

    def advance(self, dt: float) -> None:
        """Advance a simulated driver's time by ``dt`` s, under the same lock as every other call."""
        if not self.simulated:
            raise HardwareError(f"controller {type(self._inner).__name__} has no simulated time")
        with self._lock:
            self._inner.advance(dt)

    # -- watchdog and faults -------------------------------------------------------------
    def poll(self) -> bool:
        """Check the watchdog now; True if the layer is (or just became) tripped."""
        with self._lock:
            if self._open:
                self._check_watchdog_locked()
            return self._tripped

    def trip(self, reason: str = "stop requested") -> None:
        """Latch a fault and vent as soon as possible: at once by the watchdog thread (with
        the lock, or without it after the grace time), else on the next call.

        Takes none of the layer's locks, so another thread or a signal handler may call it;
        commands are refused from now on until :meth:`reset_watchdog`.
        """
        self._trip_requested = str(reason)
        self._wake.set()

    def reset_watchdog(self) -> None:
        """Accept commands again after a trip (the next command ramps up from 0 Pa).

        A vent that failed is tried again first; if it fails, :class:`~softctl.errors.VentError`.
        """
        with self._lock:
            if self._vent_pending is not None and self._open:
                self._vent(self._vent_pending)
            self._tripped = False
            self._trip_requested = None
            self._last_cmd_wall = None
            self._ref_t = self._clock_or(self._ref_t)
            self._ref_wall = self._wall()

    def _trip_message(self) -> str:
        if self._trip_reason == "watchdog":
            return f"the watchdog vented after {self._trip_after:g} s without a command"
        return f"the safety layer vented ({self._trip_reason})"

    def _check_watchdog_locked(self) -> None:
        if self._vent_pending is not None:
            self._vent(self._vent_pending)
        if self._trip_requested is not None and not self._tripped:
            self._trip_locked(self._trip_requested)
            return
        if self._tripped or self._last_cmd_wall is None:
            return
        if self._wall() - self._last_cmd_wall > self._trip_after:
            self.watchdog_trips += 1
            self._trip_locked("watchdog")

    def _trip_locked(self, reason: str, emergency: bool = False) -> None:
        self._tripped = True
        self._trip_reason = reason
        last = self._last_cmd_wall
        try:
            self._vent(reason)
        finally:
            self.last_trip = TripRecord(reason, last, self._last_vent_wall, emergency)
            # after the vent, never before it: a blocked stderr must not delay venting
            _log.info("safety layer: %s: vented every channel%s", reason,
                      " (without waiting for a driver call that hangs)" if emergency else "")

    def _due_in(self) -> float:
        """Seconds until the thread has something to do (0: now)."""
        if self._vent_pending is not None:
            return max(0.0, self._last_vent_try + self._grace - self._wall())
        if self._trip_requested is not None and not self._tripped:
            return 0.0
        last = self._last_cmd_wall
        if self._tripped or last is None:
            return self._trip_after        # woken earlier by the arming command or trip()
        remaining = last + self._trip_after - self._wall()
        # just past the deadline: the check is "more than trip_after seconds"
        return 0.0 if remaining < 0 else remaining + 1e-4

    def _watch(self) -> None:
        while not self._stopping:
            self._wake.clear()
            wait = self._due_in() if self._open else self._watchdog
            if wait > 0:
                self._wake.wait(wait)
                continue
            try:
                if self._lock.acquire(timeout=self._grace):
                    try:
                        if self._open and not self._stopping:
                            self._check_watchdog_locked()
                    finally:
                        self._lock.release()
                elif not self._stopping:
                    self._emergency_vent()
            except Exception:  # noqa: BLE001 - recorded in vent_failures; the next call raises it
                self._wake.wait(self._grace)

    def _emergency_vent(self) -> None:
        """A driver call has held the lock past the grace time while a vent is due: vent without it."""
        if not self._open:
            return
        if self._vent_pending is not None:
            self._vent(self._vent_pending)
            return
        if self._trip_requested is not None and not self._tripped:
            self.emergency_vents += 1
            self._trip_locked(self._trip_requested, emergency=True)
            return
        last = self._last_cmd_wall
        if not self._tripped and last is not None and self._wall() - last > self._trip_after:
            self.watchdog_trips += 1
            self.emergency_vents += 1
            self._trip_locked("watchdog", emergency=True)

    def _revent_locked(self) -> None:
        """The vent after a command that was in flight during an emergency vent: its retry
        only when it ends within the watchdog period (the shut-down that follows tries again)."""
        self.revents += 1
        self._tripped = True
        self._vent(self._trip_reason or "re-vent", self._wall() + self._watchdog)

    def _vent(self, reason: str, deadline: float | None = None) -> None:
        """Vent with retries; the slew reference is 0 Pa from now on, whatever the outcome.
        ``deadline``: no try after the first that would end past it (module docstring).

        Called with the lock held, except by the watchdog thread's emergency vent.
        """
        self._gen += 1
        self._ref = np.zeros(self._n)
        self._ref_t = self._clock_or(self._ref_t)
        self._ref_wall = self._wall()
        err = None
        tries = 0
        cut_short = False
        for i in range(VENT_TRIES):
            if i and deadline is not None and self._wall() + self._slowest_vent_try > deadline:
                cut_short = True
                break
            self._last_vent_wall = self._last_vent_try = start = self._wall()
            tries += 1
            try:
                self._inner.vent()
            except Exception as e:  # noqa: BLE001 - retried, then reported
                err = e
                self._slowest_vent_try = max(self._slowest_vent_try, self._wall() - start)
                continue
            self._slowest_vent_try = 0.0
            self.vents += 1
            self._vent_pending = None
            self._reconnects = self._reconnect_count()   # the vent's own reconnects need no second vent
            # after the vent, never before it (a blocked stderr must not delay venting); routine
            # vents (open, close) at debug level (-vv), the faults' own message is info (-v)
            _log.debug("safety layer: vented every channel (%s)", reason)
            return
        failure = VentFailure(self._wall(), reason, tries, f"{type(err).__name__}: {err}", cut_short)
        self.vent_failures.append(failure)
        self._vent_pending = reason
        raise VentError(failure.message(f"controller {type(self._inner).__name__}")) from err

    def _clock_or(self, default: float) -> float:
        """The slew clock now; ``default`` when it is broken (a vent must not depend on it)."""
        try:
            t = float(self._clock())
        except Exception:  # noqa: BLE001 - the next write reports the broken clock
            return default
        return t if math.isfinite(t) and t >= default else default

    def _close_inner_quietly(self) -> None:
        try:
            self._inner.close()
        except Exception:  # noqa: BLE001 - already failing; keep the first error
            pass

    # -- context manager ---------------------------------------------------------------
    def __enter__(self) -> "SafeController":
        self.open()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        shutdown(self, exc if exc is not None else False)

    def stats(self) -> dict:
        """JSON-ready counters of the layer."""
        return {"clamps": int(self.clamp_counts.sum()), "slew_limited": int(self.slew_counts.sum()),
                "rejected": self.rejected, "watchdog_trips": self.watchdog_trips,
                "emergency_vents": self.emergency_vents, "revents": self.revents,
                "reconnect_vents": self.reconnect_vents, "vents": self.vents,
                "vent_failures": len(self.vent_failures)}


def shutdown(ctrl: SafeController, failing: bool | BaseException) -> None:
    """Vent and close ``ctrl``; no stop signal cuts the vent short, and it always closes.

    A stop signal (Ctrl-C, SIGTERM, SIGHUP) that arrives while it vents and closes acts
    once both are done (:func:`softctl.stopping.vent_guard`, also in a script that never
    installed softctl's handlers).
    ``failing``: an exception is already propagating (True, or the exception itself).
    A vent that did not complete is raised as :class:`~softctl.errors.VentError` in
    every case (the propagating exception, named in its message when given, becomes
    its context); a failure to close is raised only when nothing else is.
    """
    from ..stopping import vent_guard

    if failing is True:              # called in an except/finally block or __exit__: name it
        failing = sys.exc_info()[1] or True
    vent_error: BaseException | None = None
    close_error = None
    with vent_guard():
        for _ in range(2):           # a KeyboardInterrupt raised inside the driver: try once more
            try:
                ctrl.vent("shutdown")
                vent_error = None
                break
            except BaseException as e:  # noqa: BLE001 - reported below, after closing
                vent_error = e
                if not isinstance(e, KeyboardInterrupt):
                    break
        try:
            ctrl._close(vent=vent_error is None)
        except Exception as e:  # noqa: BLE001
            close_error = e
    if vent_error is not None:
        cause = (f"; stopping because of {type(failing).__name__}: {failing}"
                 if isinstance(failing, BaseException) else "")
        if isinstance(vent_error, VentError):
            msg = str(vent_error)
        else:
            how = "was interrupted" if isinstance(vent_error, KeyboardInterrupt) else "failed"
            msg = (f"venting controller {type(ctrl.inner).__name__} {how}: "
                   f"{type(vent_error).__name__}: {vent_error}; the device may still be pressurised")
        raise VentError(msg + cause) from vent_error
    if close_error is not None and not failing:
        raise HardwareError(f"closing the controller failed: {close_error}") from close_error


# -- the read-only view that sensor plug-ins get ---------------------------------------------

#: what every view offers, whatever the driver declares
VIEW_BASE = ("n_channels", "limits", "read", "clock")
_NEVER_SHARED = frozenset({"write", "vent", "open", "close", "advance", "heartbeat", "inner",
                           "reset_watchdog", "trip"})
_SCALARS = (type(None), bool, int, float, complex, str, bytes, np.generic)


def _share(value, what: str, depth: int = 0):
    """A copy of ``value`` that holds no object with methods (arrays read-only)."""
    if depth > 8:
        raise HardwareError(f"{what}: nested too deeply to share with sensors")
    if isinstance(value, _SCALARS):
        if isinstance(value, np.generic) and value.dtype == object:
            raise HardwareError(f"{what}: object values cannot be shared with sensors")
        return value
    if isinstance(value, np.ndarray):
        if value.dtype == object:
            raise HardwareError(f"{what}: object arrays cannot be shared with sensors")
        out = value.copy()
        out.setflags(write=False)
        return out
    if isinstance(value, dict):
        return {_share(k, what, depth + 1): _share(v, what, depth + 1) for k, v in value.items()}
    if isinstance(value, tuple) and hasattr(type(value), "_fields"):        # a NamedTuple
        return type(value)._make(_share(v, what, depth + 1) for v in value)
    if isinstance(value, (tuple, list)):
        return tuple(_share(v, what, depth + 1) for v in value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type) \
            and value.__dataclass_params__.frozen:
        # a frozen record of shareable fields (e.g. a decoded frame): a copy of the same type
        return dataclasses.replace(value, **{f.name: _share(getattr(value, f.name), what, depth + 1)
                                             for f in dataclasses.fields(value) if f.init})
    raise HardwareError(f"{what} is a {type(value).__name__}; only numbers, strings, bytes, numpy "
                        "arrays, and tuples, lists, dicts or frozen dataclasses of them can be shared "
                        "with sensors")


class ControllerView:
    """Read-only view of a pressure controller: what a sensor plug-in gets.

    Members: ``n_channels``, ``limits`` (read-only copies, Pa), ``read()`` (measured
    pressures, Pa, (n,), read-only), ``clock()`` (s), ``driver_type`` (the driver's
    class, e.g. to check that a sensor rides on the right driver), plus every name in
    the driver's ``sensor_attributes`` (data attributes are read on each access;
    methods are called with the arguments given). Results are copies (see
    :func:`controller_view`). Nothing can be assigned.
    """

    __slots__ = ("_members", "_driver_type")

    def __init__(self, driver_type: type, members: dict[str, Callable[[], Any]]):
        object.__setattr__(self, "_driver_type", driver_type)
        object.__setattr__(self, "_members", dict(members))

    @property
    def driver_type(self) -> type:
        return self._driver_type

    def __getattr__(self, name: str):
        members = object.__getattribute__(self, "_members")
        get = members.get(name)
        if get is None:
            raise AttributeError(
                f"a sensor's view of {self._driver_type.__name__} offers {', '.join(sorted(members))}; "
                f"not {name!r} (a driver lists what it shares with sensors in sensor_attributes)")
        return get()

    def __setattr__(self, name, value):
        raise AttributeError(f"the controller view is read-only (cannot set {name!r})")

    def __delattr__(self, name):
        raise AttributeError(f"the controller view is read-only (cannot delete {name!r})")

    def __dir__(self):
        return sorted(set(object.__getattribute__(self, "_members")) | {"driver_type"})

    def __repr__(self) -> str:
        return f"ControllerView({self._driver_type.__name__}: {', '.join(sorted(self._members))})"


def controller_view(controller) -> ControllerView:
    """The read-only :class:`ControllerView` of a driver or a :class:`SafeController`.

    A view of a view is the view itself. Through a SafeController, ``read()`` is the
    layer's checked read, ``limits`` its effective limits, ``clock()`` its slew time
    base, and every call into the driver holds the layer's lock. The driver's class
    attribute ``sensor_attributes`` (tuple of names) adds members; a name that starts
    with ``_`` or commands the device raises :class:`~softctl.errors.HardwareError`.
    """
    if isinstance(controller, ControllerView):
        return controller
    safe = controller if isinstance(controller, SafeController) else None
    drv = safe.inner if safe is not None else controller
    name = type(drv).__name__
    declared = getattr(type(drv), "sensor_attributes", ())
    if isinstance(declared, str) or not all(isinstance(a, str) for a in declared):
        raise HardwareError(f"controller {name}: sensor_attributes must be a tuple of attribute names")
    for a in declared:
        if a.startswith("_") or a in _NEVER_SHARED or not a.isidentifier():
            raise HardwareError(f"controller {name}: sensor_attributes names {a!r}, which cannot be shared "
                                "with sensors (private, or it commands the device)")
    lock = safe._lock if safe is not None else contextlib.nullcontext()
    members: dict[str, Callable[[], Any]] = {}
    n = int(safe.n_channels if safe is not None else drv.n_channels)
    lims = safe.limits if safe is not None else SafeController._check_limits(drv, n)
    lims = (_frozen(lims[0]), _frozen(lims[1]))
    members["n_channels"] = lambda: n
    members["limits"] = lambda: (_frozen(lims[0]), _frozen(lims[1]))
    reader = safe.read if safe is not None else drv.read
    members["read"] = lambda: lambda: _share(np.asarray(reader(), float), f"{name}.read()")
    if safe is not None:
        tick = safe.clock
    else:
        c = getattr(drv, "clock", None)
        tick = c if callable(c) else time.monotonic
    members["clock"] = lambda: lambda: float(tick())

    def shared(attr: str) -> Callable[[], Any]:
        def get():
            with lock:
                value = getattr(drv, attr)
            if not callable(value):
                return _share(value, f"{name}.{attr}")

            def call(*args, **kwargs):
                with lock:
                    result = value(*args, **kwargs)
                return _share(result, f"{name}.{attr}()")
            call.__name__ = attr
            call.__doc__ = getattr(value, "__doc__", None)
            return call
        return get

    for a in declared:
        if a not in members:
            members[a] = shared(a)
    return ControllerView(type(drv), members)
