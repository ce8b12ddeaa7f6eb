"""The safety layer that wraps every pressure controller.

:class:`SafeController` sits between everything that produces commands (the run
loop, ``softctl hw check``, user scripts) and a driver implementing
:class:`~softctl.hardware.PressureController`. It is itself a
``PressureController``, so code that works with a driver works with the wrapped
driver; the run loop only ever talks to hardware through it (see
:class:`softctl.hardware.plant.HardwarePlant`).

Guarantees, for every value that reaches the driver's ``write``:

* it has shape ``(n_channels,)`` and is finite: a command with the wrong shape
  raises :class:`~softctl.errors.ShapeError`, one with NaN/inf raises
  :class:`~softctl.errors.SafetyError`; in both cases nothing is sent, so the
  device holds the last safe command;
* it lies inside the per-channel limits (the driver's ``limits``, optionally
  narrowed by the user): values outside are clamped, and every clamped channel is
  counted in :attr:`SafeController.clamp_counts`;
* it differs from the previous value sent by at most ``slew_rate * elapsed``
  (Pa/s times seconds of the controller's time base) on every channel; venting
  is the one allowed jump (to 0 Pa gauge), and the slew limit then ramps up from 0
  (on a channel whose limits exclude 0 Pa, the limits win: the first command after
  a vent jumps to the nearest limit and ramps from there);
* it is sent only between :meth:`~SafeController.open` and
  :meth:`~SafeController.close` (otherwise :class:`~softctl.errors.SafetyError`).

Watchdog: if no new valid command arrives within ``watchdog`` seconds of wall
time (refused commands do not count: a controller that only produces NaN is
vented too), the layer vents and latches; the next ``write`` raises
:class:`~softctl.errors.SafetyError` until :meth:`~SafeController.reset_watchdog`.
It is enforced in two ways, on purpose: a background thread polls every
``watchdog / 4`` s, because a check made only on the next call cannot vent while
the host loop hangs (a solver stuck for seconds, a blocked sensor read), which is
exactly when venting matters; and every call checks it again with the monotonic
clock, which makes the behaviour deterministic even when the thread is late (the
GIL, a loaded machine) and lets tests drive it with a fake clock and
``thread=False``. The watchdog starts counting at the first command after
``open`` (setting up a controller may take long; the device is vented then).
All driver calls are serialised by one lock, so the thread's vent normally never
interleaves with a write on the same transport. One exception, chosen because a
vented arm matters more than a clean transport: when a driver call has held the
lock for longer than the watchdog period (a read that hangs) and the watchdog is
due, the thread calls the driver's ``vent()`` without the lock (counted in
:attr:`SafeController.emergency_vents`). A driver for which a concurrent vent is
unsafe should guard ``vent`` with its own lock or use a second connection; a
driver whose vent blocks as well needs a device-side heartbeat (the serial board
has one).

Two clocks: the watchdog always uses wall time (``time.monotonic``); the slew
limit uses the driver's own time base if it has one (a ``clock()`` method, as the
simulated rig does, whose time advances by ``dt`` per loop step however fast the
loop runs), else ``time.monotonic``.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import HardwareError, InputError, SafetyError, ShapeError

#: default slew-rate limit, Pa/s: 2 MPa/s = 40 kPa per 20 ms step, twice the MPC's rate bound.
DEFAULT_SLEW_RATE = 2e6
#: default watchdog period, s of wall time
DEFAULT_WATCHDOG = 1.0


@dataclass(frozen=True)
class SafetyConfig:
    """Settings of the safety layer (SI units).

    Attributes
    ----------
    limits : optional (min, max) per channel, Pa, arrays of shape (n_channels,) or
        scalars; they can only narrow the driver's own limits, never widen them
    slew_rate : largest rate of change of a command, Pa/s (scalar or per channel);
        ``inf`` switches the slew limit off
    watchdog : s of wall time without a new command after which the layer vents;
        ``inf`` switches the watchdog off (not recommended on hardware)
    thread : run the watchdog thread (False: checked only on calls and :meth:`SafeController.poll`)
    """

    limits: tuple | None = None
    slew_rate: float | tuple = DEFAULT_SLEW_RATE
    watchdog: float = DEFAULT_WATCHDOG
    thread: bool = True

    @classmethod
    def from_options(cls, options: dict[str, str]) -> "SafetyConfig":
        """From CLI-style strings: ``slew_rate``, ``watchdog``, ``p_min``, ``p_max`` (Pa), ``thread``."""
        opts = dict(options)
        kw = {}
        try:
            if "slew_rate" in opts:
                kw["slew_rate"] = float(opts.pop("slew_rate"))
            if "watchdog" in opts:
                kw["watchdog"] = float(opts.pop("watchdog"))
            if "thread" in opts:
                kw["thread"] = opts.pop("thread").lower() in ("1", "true", "yes", "on")
            if "p_min" in opts or "p_max" in opts:
                kw["limits"] = (float(opts.pop("p_min", "-inf")), float(opts.pop("p_max", "inf")))
        except ValueError as e:
            raise InputError(f"safety option: {e}") from None
        if opts:
            raise InputError(f"unknown safety option {sorted(opts)[0]!r}; known: "
                             "slew_rate, watchdog, p_min, p_max, thread")
        return cls(**kw)


def _channel_array(value, n: int, what: str) -> np.ndarray:
    try:
        arr = np.array(np.broadcast_to(np.asarray(value, dtype=float), (n,)), dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{what} = {value!r} must be a number or {n} numbers") from None
    return arr


class SafeController:
    """A :class:`~softctl.hardware.PressureController` wrapped in the safety checks.

    Parameters
    ----------
    inner : the driver (any object with ``n_channels``, ``limits``, ``open``,
        ``close``, ``write``, ``read``, ``vent``)
    config : :class:`SafetyConfig` (default: defaults)
    wall_clock : monotonic wall clock for the watchdog, s (injectable for tests)
    clock : time base of the slew limit, s (default: ``inner.clock`` if the driver
        has one, else ``time.monotonic``)

    Attributes
    ----------
    clamp_counts : (n_channels,) int, channel values clamped to the limits so far
    slew_counts : (n_channels,) int, channel values held back by the slew limit
    rejected : number of commands refused (shape, NaN/inf, closed, watchdog)
    commands : number of commands sent to the driver
    watchdog_trips : number of times the watchdog vented
    emergency_vents : watchdog vents made while a driver call was blocking (see the module docstring)
    last_sent : (n_channels,) the driver's set-point now: the last command sent, 0 after a vent, Pa
    last_command : (n_channels,) the last command sent by ``write`` (not reset by a vent), Pa
    last_clamped, last_slewed : channels changed by the last command (counts)
    """

    def __init__(self, inner, config: SafetyConfig | None = None,
                 wall_clock: Callable[[], float] = time.monotonic,
                 clock: Callable[[], float] | None = None):
        if isinstance(inner, SafeController):
            raise SafetyError("controller is already wrapped in a SafeController")
        self._inner = inner
        self.config = config or SafetyConfig()
        try:
            n = int(inner.n_channels)
        except (AttributeError, TypeError, ValueError):
            raise HardwareError(f"controller {type(inner).__name__} has no valid n_channels") from None
        if n < 1:
            raise HardwareError(f"controller {type(inner).__name__} has n_channels = {n}; need >= 1")
        self.n_channels = n
        lo, hi = self._check_limits(inner)
        if self.config.limits is not None:
            ulo = _channel_array(self.config.limits[0], n, "safety limit min")
            uhi = _channel_array(self.config.limits[1], n, "safety limit max")
            lo, hi = np.maximum(lo, ulo), np.minimum(hi, uhi)
            bad = np.flatnonzero(~(lo <= hi))
            if bad.size:
                c = int(bad[0])
                raise InputError(f"safety limits leave no allowed pressure on channel {c}: "
                                 f"[{lo[c]:.6g}, {hi[c]:.6g}] Pa")
        self.limits = (lo, hi)
        self.slew_rate = _channel_array(self.config.slew_rate, n, "slew_rate")
        if np.any(~(self.slew_rate > 0)):
            raise InputError(f"slew_rate = {self.config.slew_rate!r} Pa/s must be > 0")
        self._unlimited = np.isinf(self.slew_rate)
        self._finite_rate = np.where(self._unlimited, 0.0, self.slew_rate)
        wd = float(self.config.watchdog)
        if not wd > 0:
            raise InputError(f"watchdog = {self.config.watchdog!r} s must be > 0")
        self.watchdog = wd
        self._wall = wall_clock
        inner_clock = getattr(inner, "clock", None)
        self._clock = clock or (inner_clock if callable(inner_clock) else time.monotonic)
        self._lock = threading.RLock()
        self._open = False
        self._tripped = False
        self._last_cmd_wall: float | None = None
        self._last_sent_t = 0.0
        self.last_sent = np.zeros(n)
        self.last_command = np.full(n, np.nan)
        self.clamp_counts = np.zeros(n, dtype=np.int64)
        self.slew_counts = np.zeros(n, dtype=np.int64)
        self.last_clamped = 0
        self.last_slewed = 0
        self.rejected = 0
        self.commands = 0
        self.watchdog_trips = 0
        self.emergency_vents = 0
        self.vents = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- helpers ----------------------------------------------------------------------
    @staticmethod
    def _check_limits(inner):
        n = int(inner.n_channels)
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
            raise HardwareError(f"controller {type(inner).__name__}: limits of channel {c} "
                                f"[{lo[c]}, {hi[c]}] Pa must be finite with min <= max")
        return lo, hi

    @property
    def inner(self):
        """The wrapped driver (read-only use: writing to it directly bypasses the checks)."""
        return self._inner

    @property
    def is_open(self) -> bool:
        return self._open

    @property
    def tripped(self) -> bool:
        """True after the watchdog vented, until :meth:`reset_watchdog`."""
        return self._tripped

    @property
    def clock(self) -> Callable[[], float]:
        """The slew limit's time base (s)."""
        return self._clock

    # -- PressureController ---------------------------------------------------------
    def open(self) -> None:
        """Open the driver and vent it, so that the first command ramps up from 0 Pa."""
        with self._lock:
            if self._open:
                return
            self._inner.open()
            self._open = True
            self._tripped = False
            self._last_cmd_wall = None
            try:
                self._vent_locked()
            except BaseException:
                self._open = False
                self._close_inner_quietly()
                raise
        if self.config.thread and math.isfinite(self.watchdog):
            self._stop.clear()
            self._thread = threading.Thread(target=self._watch, name="softctl-watchdog", daemon=True)
            self._thread.start()

    def close(self) -> None:
        """Vent, then close the driver. Idempotent; the driver is closed even if venting fails."""
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=max(1.0, self.watchdog))
        self._thread = None
        with self._lock:
            if not self._open:
                return
            try:
                self._vent_locked()
            finally:
                self._open = False
                self._inner.close()

    def write(self, pressures) -> np.ndarray:
        """Check, clamp and slew-limit a command, send it; returns what was sent (Pa, (n,))."""
        with self._lock:
            if not self._open:
                self.rejected += 1
                raise SafetyError("command refused: the controller is not open "
                                  "(commands are accepted only between open() and close())")
            self._check_watchdog_locked()
            if self._tripped:
                self.rejected += 1
                raise SafetyError(f"command refused: the watchdog vented after {self.watchdog:g} s "
                                  "without a command; call reset_watchdog() to resume")
            try:
                cmd = np.asarray(pressures, dtype=float)
            except (TypeError, ValueError):
                self.rejected += 1
                raise SafetyError(f"command refused: {pressures!r} is not an array of numbers; "
                                  "holding the last safe command") from None
            if cmd.shape != (self.n_channels,):
                self.rejected += 1
                raise ShapeError(f"command refused: shape {cmd.shape} but the controller has "
                                 f"{self.n_channels} channels, shape ({self.n_channels},); "
                                 "holding the last safe command")
            bad = np.flatnonzero(~np.isfinite(cmd))
            if bad.size:
                self.rejected += 1
                c = int(bad[0])
                raise SafetyError(f"command refused: channel {c} = {cmd[c]} is not finite; "
                                  "holding the last safe command")
            lo, hi = self.limits
            clamped = np.minimum(np.maximum(cmd, lo), hi)
            nclamp = clamped != cmd
            now = float(self._clock())
            elapsed = max(0.0, now - self._last_sent_t)
            # inf * 0 would be nan: an unlimited channel may always move
            step = self._finite_rate * elapsed
            step[self._unlimited] = np.inf
            prev = self.last_sent
            out = np.minimum(np.maximum(clamped, prev - step), prev + step)
            # limits before slew: after a vent a channel whose limits exclude 0 Pa jumps to them
            out = np.minimum(np.maximum(out, lo), hi)
            nslew = out != clamped
            self._inner.write(out.copy())
            self.last_sent = out
            self.last_command = out
            self._last_sent_t = now
            self._last_cmd_wall = self._wall()
            self.clamp_counts += nclamp
            self.slew_counts += nslew
            self.last_clamped = int(nclamp.sum())
            self.last_slewed = int(nslew.sum())
            self.commands += 1
            return out.copy()

    def read(self) -> np.ndarray:
        """Measured pressures from the driver, checked: shape (n,), finite (else HardwareError)."""
        with self._lock:
            if not self._open:
                raise SafetyError("read refused: the controller is not open")
            self._check_watchdog_locked()
            raw = self._inner.read()
        try:
            p = np.asarray(raw, dtype=float)
        except (TypeError, ValueError):
            raise HardwareError(f"garbled pressure reading {raw!r}: not numbers") from None
        if p.shape != (self.n_channels,):
            raise HardwareError(f"garbled pressure reading: shape {p.shape}, expected "
                                f"({self.n_channels},)")
        bad = np.flatnonzero(~np.isfinite(p))
        if bad.size:
            c = int(bad[0])
            raise HardwareError(f"garbled pressure reading: channel {c} = {p[c]} is not finite")
        return p

    def vent(self) -> None:
        """All channels to 0 Pa gauge (allowed whenever the driver is open)."""
        with self._lock:
            if self._open:
                self._vent_locked()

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

    # -- watchdog ----------------------------------------------------------------------
    def poll(self) -> bool:
        """Check the watchdog now; True if it is (or just became) tripped."""
        with self._lock:
            if self._open:
                self._check_watchdog_locked()
            return self._tripped

    def reset_watchdog(self) -> None:
        """Accept commands again after a watchdog trip (the next command ramps up from 0 Pa)."""
        with self._lock:
            self._tripped = False
            self._last_cmd_wall = None

    def _check_watchdog_locked(self) -> None:
        if self._tripped or self._last_cmd_wall is None:
            return
        if self._wall() - self._last_cmd_wall > self.watchdog:
            self._tripped = True
            self.watchdog_trips += 1
            self._vent_locked()

    def _watch(self) -> None:
        while not self._stop.wait(self.watchdog / 4):
            try:
                if self._lock.acquire(timeout=self.watchdog):
                    try:
                        if self._open:
                            self._check_watchdog_locked()
                    finally:
                        self._lock.release()
                else:
                    self._emergency_vent()
            except Exception:  # noqa: BLE001 - the thread must not die; the next call re-raises
                pass

    def _emergency_vent(self) -> None:
        """A driver call has blocked for longer than the watchdog period: vent without the lock."""
        due = (self._open and not self._tripped and self._last_cmd_wall is not None
               and self._wall() - self._last_cmd_wall > self.watchdog)
        if due:
            self._tripped = True
            self.watchdog_trips += 1
            self.emergency_vents += 1
            self._inner.vent()

    def _vent_locked(self) -> None:
        self.vents += 1
        self.last_sent = np.zeros(self.n_channels)
        self._last_sent_t = float(self._clock())
        self._inner.vent()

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
        shutdown(self, exc is not None)

    def stats(self) -> dict:
        """JSON-ready counters of the layer."""
        return {"clamps": int(self.clamp_counts.sum()), "slew_limited": int(self.slew_counts.sum()),
                "rejected": self.rejected, "watchdog_trips": self.watchdog_trips,
                "emergency_vents": self.emergency_vents, "vents": self.vents}


def shutdown(ctrl: SafeController, failing: bool) -> None:
    """Vent and close ``ctrl``; survives one Ctrl-C during the vent and always closes.

    ``failing``: an exception is already propagating, so a vent error is not raised
    over it (the close still happens).
    """
    vent_error = None
    for _ in range(2):               # a second Ctrl-C while venting: try once more
        try:
            ctrl.vent()
            vent_error = None
            break
        except KeyboardInterrupt as e:
            vent_error = e
        except Exception as e:  # noqa: BLE001 - reported below
            vent_error = e
            break
    try:
        ctrl.close()
    except Exception as e:  # noqa: BLE001
        if vent_error is None:
            vent_error = e
    if vent_error is not None and not failing:
        if isinstance(vent_error, KeyboardInterrupt):
            raise vent_error
        raise HardwareError(f"venting or closing the controller failed: {vent_error}") from vent_error
