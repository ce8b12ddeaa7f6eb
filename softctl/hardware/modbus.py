"""``modbus`` driver: a generic valve terminal over Modbus TCP (pymodbus client), Festo VTEM-style.

One channel per valve port. Set-points go to holding registers (function 16, write
multiple registers), measured pressures come from input registers (function 4; or
holding registers, function 3, with ``inputs=holding``). Both are **signed int16 in
mbar** by default (two's complement in the 16-bit register; a negative value is vacuum), so
the resolution is 100 Pa. A board whose registers count another unit is set with
``pressure_unit`` (:data:`REGISTER_UNITS`): ``kPa`` (resolution 1 kPa, range +-32.7 MPa),
``mbar`` (the default) or ``Pa`` (resolution 1 Pa, but int16 then spans only
-32768 .. 32767 Pa, so ``p_min``/``p_max`` must narrow the limits to that, else the driver
refuses to start). The scale applies to set-points and readings alike; a wrong one is a
factor of 10 or more on every set-point, so check it against the board's manual (with
``softctl hw check`` at a small pressure). ``bar`` is refused: a whole-bar count
(100 kPa) is no resolution to control with, and rounding a set-point to it could
exceed the limits by 50 kPa. Set-points are rounded to the nearest count (half a count:
50 Pa in mbar, 500 Pa in kPa). The option is the generic driver's only: the ``vtem`` and
``mpa`` drivers' units are fixed by the vendor's register map (mbar). The conversion
and its range check happen here, at the edge: a value that is not representable raises
:class:`~softctl.errors.LimitError`, it is never wrapped or clipped.

Register map: addresses go on the wire **as written**, the number given here is the
number in the request (pymodbus, like libmodbus, sends the address it is given). Do not
subtract 1 from a Festo address: Festo's CPX/VTEM manuals and every source that drives
those terminals (``tud-cor-sr/ros2-vtem-control`` ``VtemControl.cpp``,
``srl-ethz/mobilerack-interface`` ``MPA.cpp``, Festo's own ``festo-cpx-io``
``cpx_e_modbus_registers.py``) send 40001 as 40001; subtracting 1 would put every
register off by one. For a Festo VTEM or CPX-MPA use the ``vtem`` or ``mpa`` driver,
which know their layout. The start registers depend on the modules fitted to the
terminal, so here they are options:

============== ========= ===============================================================
option         default   meaning
============== ========= ===============================================================
host           (required) IP address or host name of the terminal
port           502       TCP port
unit           1         Modbus unit / device id (alias ``device_id``), 1..247
pressure_unit  mbar      what one register count is: ``mbar``, ``kPa`` or ``Pa``
n_channels     6         number of valve ports driven, channel i = i-th port
                         (6: the default model, ExtenSA, has six bellows)
output_start   0         holding register of channel 0's set-point
output_stride  1         registers from one channel's set-point to the next
input_start    0         register of channel 0's measured pressure
input_stride   1         registers from one channel's measurement to the next
inputs         input     ``input`` (function 4) or ``holding`` (function 3) registers
timeout        0.5       connect and reply timeout per try, s
retries        3         reconnect-and-retry attempts after a failed request
backoff        0.1       wait before the first retry, s; doubles each retry ...
backoff_max    2.0       ... up to this, s
p_min, p_max   rated     limits, Pa gauge (scalar or comma list per channel), within
                         the rated range; default: the rated range itself
============== ========= ===============================================================

**Rated range** ``-100 kPa .. +700 kPa`` (:data:`RATED`): full vacuum (the physical floor
of a gauge pressure) to 7 bar, the top of the proportional range of the Festo VTEM this
driver is styled on (Festo VTEM-MA03-EN 2017-12, sec. 2.1: "regulated between -0.9 bar
and +7 bar"). ``p_min``/``p_max`` may only narrow it (``--opt p_max=3.2e6`` is refused):
:func:`softctl.hardware.options.rated_limits`. Narrow it to your arm's limits, e.g.
``--opt p_max=200e3`` for ExtenSA.

**Unit id** 1..247: 0 is the broadcast address (a write no device answers, so a lost
set-point is never noticed) and 248..255 are reserved in the Modbus serial line spec; the
driver refuses them before anything is sent (libmodbus does the same for 248..254,
``modbus-tcp.c`` ``_modbus_set_slave``).

Channel i's set-point is register ``output_start + i * output_stride``; with stride 1
all set-points go out in one request, otherwise one request per channel. The
measurements are read in one request spanning ``input_start ..
input_start + (n_channels - 1) * input_stride``.

Failure handling: a request that fails (connection refused or lost, no reply within
``timeout``) is retried up to ``retries`` times, each after closing the socket,
waiting the backoff and reconnecting. When the budget is spent, or the terminal
answers with a Modbus exception (wrong address or unit: retrying cannot help), the
driver tries once to vent (zeros to every set-point) and raises
:class:`~softctl.errors.HardwareError`; the message says whether venting worked, and
``last_fault`` holds the details. A link that comes back is no proof that the terminal
kept its set-points (it may have restarted with its outputs at 0): a write that needed a
reconnect sends 0 Pa to every channel instead of its command, the driver counts the
reconnection in ``reconnects``, and the safety layer, seeing that count change, vents and
ramps up again from 0 Pa (:mod:`softctl.hardware.safety`, "Links that come back"). The same
holds across calls: after a call that failed (the link stayed down for its whole budget, or
the terminal refused a request and the driver's fail-safe vent zeroed it), the terminal's
set-points are unknown, so the next ``write`` or ``read`` that gets through counts as a
reconnection too, and that ``write`` sends 0 Pa instead of its command.

Stop requests: the run loop defers SIGINT/SIGTERM/SIGHUP to the end of the step
(:func:`softctl.stopping.deferred`). A pending one ends an ``open``, ``write`` or ``read``
that is retrying (and the VTEM start-up that polls for its slots) before its next try, with
:class:`softctl.stopping.Interrupted`, so the process vents and exits at once instead of
after the whole retry budget; vents and the shut-down are never cut short.

pymodbus is imported when the driver connects, not at module import. The client calls
use the ``device_id=`` keyword of pymodbus >= 3.10 (before 3.10 it was ``slave=``, before
3.0 ``unit=``); the ``hardware`` extra pins ``pymodbus>=3.13,<3.17``, the versions the test
suite ran on (3.13.1, 3.14.0, 3.15.0, 3.16.1; its loopback server needs the SimDevice
API of >= 3.13).
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

from .. import stopping
from ..errors import HardwareError, LimitError, ParameterError
from ..units import pressure_scale
from .protocols import VentOnExit
from .options import check_setpoints, number as _opt_number, rated_limits

#: operator messages (reconnects, retries, side vents): ``softctl -v``
_log = logging.getLogger(__name__)

#: what one register count may be (option ``pressure_unit`` of the generic driver): units of
#: :data:`softctl.units.PRESSURE_UNITS`, whose Pa per unit is the Pa per count
REGISTER_UNITS = ("mbar", "kPa", "Pa")
#: Pa per register count (1 mbar): the vendor maps' unit and the generic driver's default
PA_PER_COUNT = pressure_scale("mbar")
INT16_MIN, INT16_MAX = -32768, 32767
#: rated range of the generic driver, Pa gauge: full vacuum .. 7 bar (see the module docstring)
RATED = (-100e3, 700e3)
#: unit ids that may go on the wire: 0 is broadcast, 248..255 are reserved
UNIT_RANGE = (1, 247)

_OPTIONS = ("host", "port", "unit", "device_id", "n_channels", "output_start", "output_stride",
            "input_start", "input_stride", "inputs", "timeout", "retries", "backoff",
            "backoff_max", "p_min", "p_max", "pressure_unit")


def check_unit(driver: str, unit) -> int:
    """A Modbus unit id that may be sent: an integer 1..247.

    0 (broadcast: no device answers, so a lost write goes unnoticed) and 248..255
    (reserved) raise :class:`ParameterError` naming the value and the allowed range.
    """
    u = _opt_number(driver, "unit", unit, int)
    lo, hi = UNIT_RANGE
    if not lo <= u <= hi:
        why = "0 is the broadcast address" if u == 0 else (
            "248..255 are reserved" if 248 <= u <= 255 else "a unit id is one byte")
        raise ParameterError(f"{driver}: option unit={unit!r} is not allowed ({why}); "
                             f"use {lo}..{hi}")
    return u


def check_pressure_unit(driver: str, value) -> str:
    """``pressure_unit`` as one of :data:`REGISTER_UNITS` (case does not matter: ``kpa`` is
    ``kPa``); anything else raises :class:`ParameterError` naming the value and the allowed ones."""
    text = str(value).strip()
    for name in REGISTER_UNITS:
        if text.casefold() == name.casefold():
            return name
    why = (" (a whole-bar count resolves only 100 kPa; a board in 0.01 bar counts is kPa, "
           "one in 0.001 bar counts is mbar)" if text.casefold() == "bar" else "")
    raise ParameterError(f"{driver}: option pressure_unit={value!r} is not allowed{why}; "
                         f"allowed: {', '.join(REGISTER_UNITS)}")


def pa_to_registers(pressures, pa_per_count: float = PA_PER_COUNT, unit: str = "mbar") -> list[int]:
    """Pa gauge (n,) -> register words (0..65535): counts of ``unit`` (``pa_per_count`` Pa
    each; default mbar) as two's-complement int16.

    Rounds to the nearest count. NaN/inf or a value outside the int16 range (mbar:
    -3276800 .. 3276700 Pa) raises :class:`LimitError` (never wrapped).
    """
    p = np.asarray(pressures, dtype=float)
    if not np.all(np.isfinite(p)):
        raise LimitError(f"modbus: pressures must be finite, got {p.tolist()}")
    counts = np.rint(p / pa_per_count)
    bad = np.flatnonzero((counts < INT16_MIN) | (counts > INT16_MAX))
    if bad.size:
        i = int(bad[0])
        raise LimitError(f"modbus: set-point {p.flat[i]:g} Pa is not representable as int16 {unit} "
                         f"({INT16_MIN * pa_per_count:g} .. {INT16_MAX * pa_per_count:g} Pa)")
    return [int(c) & 0xFFFF for c in counts.ravel()]


def registers_to_pa(words, pa_per_count: float = PA_PER_COUNT) -> np.ndarray:
    """Register words (0..65535), two's-complement int16 counts of ``pa_per_count`` Pa (default
    mbar) -> Pa gauge, float array."""
    w = np.asarray(words, dtype=np.int64)
    if np.any((w < 0) | (w > 0xFFFF)):
        raise HardwareError(f"modbus: register values {w.tolist()} outside 0..65535")
    return np.where(w >= 0x8000, w - 0x10000, w).astype(float) * pa_per_count


@dataclass(frozen=True)
class ModbusFault:
    """What went wrong in the last failed operation.

    Attributes
    ----------
    operation : ``"write"``, ``"read"``, ``"vent"`` or ``"open"``
    attempts : tries made (1 + retries at most)
    error : the last error, as text
    vent_attempted : whether the driver then tried to vent
    vent_ok : whether that vent succeeded (None when not attempted)
    """

    operation: str
    attempts: int
    error: str
    vent_attempted: bool
    vent_ok: bool | None


class _Rejected(Exception):
    """The terminal answered with a Modbus exception response (not a link problem)."""


class _StopRequested(Exception):
    """A stop request (SIGINT/SIGTERM/SIGHUP) is pending while a call retries or polls."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum

#: operations a pending stop request cuts short (never a vent, never the shut-down)
_STOPPABLE = ("open", "write", "read")


def _quiet_pymodbus() -> None:
    """Give pymodbus's logger a NullHandler, as a library's logger should have.

    Without one, Python's last-resort handler prints every pymodbus warning to stderr
    ("Connection to ... failed"), doubling the one-line error the CLI prints. Records
    still propagate to handlers an application configures.
    """
    logger = logging.getLogger("pymodbus")
    if not any(isinstance(h, logging.NullHandler) for h in logger.handlers):
        logger.addHandler(logging.NullHandler())


class ModbusController(VentOnExit):
    """Generic Modbus TCP valve terminal: int16 set-points and readings (mbar, or ``pressure_unit``)
    at configurable registers.

    A :class:`~softctl.hardware.PressureController`. Parameters: see the module docstring
    (all accept strings, as ``--opt`` gives them).

    Attributes
    ----------
    n_channels : int
    limits : (min, max) arrays (n_channels,), Pa: the rated range, narrowed by options
    rated : (min, max) arrays (n_channels,), Pa: the device's rated range
    last_fault : :class:`ModbusFault` of the last failed operation, or None
    vent_attempts : how often the fail-safe path tried to vent
    reconnects : successful reconnections after a failure (a write that reconnected sent 0 Pa
        instead of its command; the safety layer then vents and ramps up from 0 Pa)
    side_vents : vents sent on a second connection while another call was in progress
    """

    #: name in messages (subclasses: their plug-in name)
    NAME = "modbus"
    #: accepted options, for the message on an unknown one
    OPTIONS = _OPTIONS
    #: what one register count is, and its size in Pa (the vendor maps: mbar; the generic
    #: driver: option ``pressure_unit``)
    pressure_unit = "mbar"
    pa_per_count = PA_PER_COUNT

    # The annotations tell the plug-in loader (softctl.hardware.plugins) to hand strings
    # through where a plain type would reject a valid value ("5e4,6e4"); this class
    # converts and checks every option itself.
    def __init__(self, host: str | None = None, port: int | str = 502,
                 unit: int | str | None = None, n_channels: int | str = 6,
                 output_start: int | str = 0, output_stride: int | str = 1,
                 input_start: int | str = 0, input_stride: int | str = 1, inputs: str = "input",
                 timeout: float | str = 0.5, retries: int | str = 3, backoff: float | str = 0.1,
                 backoff_max: float | str = 2.0, p_min: float | str | None = None,
                 p_max: float | str | None = None, device_id: int | str | None = None,
                 pressure_unit: str = "mbar", **unknown):
        self._setup_link(host, port, unit, device_id, timeout, retries, backoff, backoff_max, unknown)
        self.pressure_unit = check_pressure_unit(self.NAME, pressure_unit)
        self.pa_per_count = pressure_scale(self.pressure_unit)
        self._setup_map(n_channels, output_start, output_stride, input_start, input_stride, inputs)
        self._setup_limits(RATED, p_min, p_max)

    # -- construction, shared with the presets (mpa) and the vtem driver ----------------
    def _opt(self, name, value, kind=float, lo=None, hi=None):
        return _opt_number(self.NAME, name, value, kind, lo, hi)

    def _setup_link(self, host, port, unit, device_id, timeout, retries, backoff, backoff_max,
                    unknown) -> None:
        """Connection options and state: host, port, unit id, timeout and retry policy."""
        if unknown:
            raise ParameterError(f"{self.NAME}: unknown option {sorted(unknown)[0]!r}; "
                                 f"known: {', '.join(self.OPTIONS)}")
        if host is None or str(host).strip() == "":
            raise ParameterError(f"{self.NAME}: option host is required (e.g. host=192.168.0.1)")
        if unit is not None and device_id is not None and str(unit) != str(device_id):
            raise ParameterError(f"{self.NAME}: unit={unit!r} and device_id={device_id!r} disagree")
        self.host = str(host).strip()
        self.port = self._opt("port", port, int, 1, 65535)
        self.unit = check_unit(self.NAME, unit if unit is not None else
                               (device_id if device_id is not None else 1))
        self.timeout = self._opt("timeout", timeout, float, 1e-3)
        self.retries = self._opt("retries", retries, int, 0, 100)
        self.backoff = self._opt("backoff", backoff, float, 0.0)
        self.backoff_max = self._opt("backoff_max", backoff_max, float, 0.0)
        self.last_fault: ModbusFault | None = None
        self.vent_attempts = 0
        self.reconnects = 0
        self._client = None
        self._opened = False
        self.side_vents = 0
        self._sleep = time.sleep  # replaceable in tests to record the backoff
        self._lock = threading.Lock()  # one call at a time on the connection
        self._vent_gen = 0             # counts vents made on a second connection
        # a call failed: the device's state is unknown (the link dropped, the terminal may have
        # restarted, the fail-safe vent may have zeroed it), so the next call that gets through
        # is a reconnection, counted as one; set by _fail, cleared by the next successful call
        self._lost = False
        self._operation = ""           # the call in progress on the connection, for _check_stop

    def _setup_map(self, n_channels, output_start, output_stride, input_start, input_stride,
                   inputs) -> None:
        """The strided register map (see the module docstring)."""
        self.n_channels = self._opt("n_channels", n_channels, int, 1, 123)
        self.output_start = self._opt("output_start", output_start, int, 0, 65535)
        self.output_stride = self._opt("output_stride", output_stride, int, 1, 65535)
        self.input_start = self._opt("input_start", input_start, int, 0, 65535)
        self.input_stride = self._opt("input_stride", input_stride, int, 1, 65535)
        span_in = (self.n_channels - 1) * self.input_stride + 1
        if self.output_start + (self.n_channels - 1) * self.output_stride > 65535 \
                or self.input_start + span_in - 1 > 65535:
            raise ParameterError(f"{self.NAME}: register map runs past register 65535")
        if span_in > 125:
            raise ParameterError(f"{self.NAME}: reading {span_in} input registers in one request "
                                 "exceeds the Modbus limit of 125")
        self.inputs = str(inputs).strip().lower()
        if self.inputs not in ("input", "holding"):
            raise ParameterError(f"{self.NAME}: option inputs={inputs!r}; allowed: input, holding")

    def _setup_limits(self, rated, p_min, p_max) -> None:
        """``limits``: the rated range narrowed by ``p_min``/``p_max``; both representable."""
        lo, hi = rated_limits(self.NAME, self.n_channels, rated, p_min, p_max)
        self.rated = (np.broadcast_to(np.asarray(rated[0], float), (self.n_channels,)).copy(),
                      np.broadcast_to(np.asarray(rated[1], float), (self.n_channels,)).copy())
        pa_to_registers(np.concatenate([self.rated[0], self.rated[1]]))  # a rated range must fit int16 mbar
        if self.pa_per_count != PA_PER_COUNT:
            # the limits (the commands the safety layer lets through) must fit this unit's int16
            reach = (INT16_MIN * self.pa_per_count, INT16_MAX * self.pa_per_count)
            for name, a, bad in (("p_min", lo, lo < reach[0]), ("p_max", hi, hi > reach[1])):
                if np.any(bad):
                    c = int(np.flatnonzero(bad)[0])
                    raise ParameterError(f"{self.NAME}: {name} = {a[c]:g} Pa (channel {c + 1}) is not representable "
                                         f"with pressure_unit={self.pressure_unit} (int16: {reach[0]:g} .. "
                                         f"{reach[1]:g} Pa); give p_min/p_max within that range")
        self.limits = (lo, hi)

    def __repr__(self):
        return (f"{type(self).__name__}(host={self.host!r}, port={self.port}, unit={self.unit}, "
                f"n_channels={self.n_channels})")

    # -- PressureController ---------------------------------------------------------
    def open(self) -> None:
        """Connect and read the measurements once (checks the register map and unit id)."""
        self._opened = True
        self._lost = False
        self._run("open", self._do_read, vent_on_failure=False)

    def close(self) -> None:
        """Close the connection (no vent here: the context manager vents first)."""
        self._opened = False
        self._drop()

    def write(self, pressures) -> None:
        """Send set-points, Pa, shape (n_channels,); NaN, wrong shape or beyond limits raise."""
        words = pa_to_registers(self._check(pressures), self.pa_per_count, self.pressure_unit)
        self._run("write", lambda c: self._do_write(c, words))

    def read(self) -> np.ndarray:
        """Measured pressures, Pa, shape (n_channels,), from the input registers."""
        return self._run("read", self._do_read)

    def vent(self) -> None:
        """All set-points to 0 Pa gauge (with the full retry budget).

        Safe to call from another thread while a call is in progress (the safety layer's
        watchdog does when a call hangs): the vent then goes out on a second connection
        at once, and the interrupted write raises :class:`HardwareError` after venting
        again on its own connection, so the last word is always the vent.
        """
        if self._lock.locked():  # another thread's call holds the connection
            self._side_vent()
            return
        zeros = [0] * self.n_channels
        self._run("vent", lambda c: self._do_write(c, zeros), vent_on_failure=False)

    # -- internals ------------------------------------------------------------------
    def _check(self, pressures) -> np.ndarray:
        if not self._opened:
            raise HardwareError(f"{self.NAME}: command before open() on {self.host}:{self.port}")
        return check_setpoints(self.NAME, pressures, self.limits)

    def _connect(self):
        from pymodbus.client import ModbusTcpClient
        from pymodbus.exceptions import ConnectionException

        _quiet_pymodbus()
        if self._client is None:
            # retries=0: this driver owns the retry policy (reconnect + backoff)
            self._client = ModbusTcpClient(self.host, port=self.port, timeout=self.timeout,
                                           retries=0)
        if not self._client.connect():
            raise ConnectionException(f"cannot connect to {self.host}:{self.port}")
        return self._client

    def _drop(self) -> None:
        if self._client is not None:
            try:
                self._client.close()
            finally:
                self._client = None

    def _checked(self, response, what: str):
        if response is None or response.isError():
            code = getattr(response, "exception_code", None)
            raise _Rejected(f"{what} (unit {self.unit}) answered with Modbus exception "
                            f"{code if code is not None else response}")
        return response

    def _do_write(self, client, words: list[int]) -> None:
        if self.output_stride == 1:
            self._checked(client.write_registers(self.output_start, words, device_id=self.unit),
                          f"write registers {self.output_start}..{self.output_start + len(words) - 1}")
            return
        for i, w in enumerate(words):
            addr = self.output_start + i * self.output_stride
            self._checked(client.write_registers(addr, [w], device_id=self.unit),
                          f"write register {addr}")

    def _do_read(self, client) -> np.ndarray:
        count = (self.n_channels - 1) * self.input_stride + 1
        fn = client.read_input_registers if self.inputs == "input" else client.read_holding_registers
        resp = self._checked(fn(self.input_start, count=count, device_id=self.unit),
                             f"read {self.inputs} registers {self.input_start}.."
                             f"{self.input_start + count - 1}")
        regs = list(resp.registers)
        if len(regs) != count:
            raise _Rejected(f"read returned {len(regs)} registers, expected {count}")
        return registers_to_pa(regs[::self.input_stride], self.pa_per_count)

    def _attempts(self, fn, connect, drop, abandon=None, retry_fn=None, stoppable=False):
        """Run ``fn(client)`` with the retry policy: (ok, result, attempts, last error);
        the retries run ``retry_fn`` instead when given; ``stoppable``: a pending stop request
        raises :class:`_StopRequested` before a retry."""
        from pymodbus.exceptions import ModbusException

        error = "not attempted"
        attempts = 0
        for attempt in range(self.retries + 1):
            if attempt:
                if stoppable:
                    self._check_stop()
                self._sleep(min(self.backoff * 2 ** (attempt - 1), self.backoff_max))
                if stoppable:
                    self._check_stop()
                if abandon is not None and abandon():
                    return False, None, attempts, f"{error}; abandoned: vented meanwhile"
            attempts += 1
            try:
                return True, (fn if not attempt or retry_fn is None else retry_fn)(connect()), attempts, ""
            except _Rejected as e:
                return False, None, attempts, str(e)
            except (ModbusException, OSError) as e:
                error = f"{type(e).__name__}: {e}"
                drop()
                if attempt < self.retries:
                    _log.info("%s %s:%s: %s; reconnecting (retry %d of %d)", self.NAME, self.host,
                              self.port, error, attempt + 1, self.retries)
        return False, None, attempts, error

    def _run(self, operation: str, fn, vent_on_failure: bool = True):
        # a write that has to reconnect sends 0 Pa, not the command: the terminal may have
        # restarted with its outputs at 0, and the old set-point in one request would be a
        # jump; the safety layer sees `reconnects` change and ramps up again from 0 Pa
        retry = (lambda c: self._do_write(c, [0] * self.n_channels)) if operation == "write" else None
        with self._lock:
            gen = self._vent_gen
            vented_meanwhile = lambda: self._vent_gen != gen  # noqa: E731
            # after a failed call the first try of this one is a reconnection as well: a write
            # then sends 0 Pa too, and a read or write that gets through is counted
            after_loss = self._lost and operation in ("write", "read")
            self._operation = operation
            try:
                ok, result, attempts, error = self._attempts(
                    retry if after_loss and retry is not None else fn, self._connect, self._drop,
                    abandon=vented_meanwhile if operation == "write" else None, retry_fn=retry,
                    stoppable=True)
            except _StopRequested as e:
                # retrying or polling on would only delay the vent that the stop brings
                self._drop()
                self._lost = True
                self.last_fault = ModbusFault(operation, 0, "stop requested", False, None)
                raise stopping.Interrupted(e.signum, f"during the {self.NAME} {operation} on "
                                           f"{self.host}:{self.port} (abandoned it)") from None
            finally:
                self._operation = ""
            if ok and operation == "write" and vented_meanwhile():
                # the set-points may have landed after the vent on the second connection
                ok, error = False, "a vent ran on a second connection while this write was in flight"
            if ok:
                self._lost = False
                if attempts > 1 or after_loss:
                    self.reconnects += 1
                    _log.info("%s %s:%s: %s succeeded after reconnecting (%d attempts)%s", self.NAME,
                              self.host, self.port, operation, attempts,
                              "; sent 0 Pa, not the command" if retry is not None else "")
                return result
            self._fail(operation, attempts, error, vent_on_failure)

    def _check_stop(self) -> None:
        """Raise :class:`_StopRequested` when a stop request is pending (the run loop defers
        one to the end of its step) and the call in progress is one a stop may cut short."""
        if self._operation in _STOPPABLE:
            signum = stopping.pending()
            if signum is not None:
                raise _StopRequested(signum)

    def _side_vent(self) -> None:
        """Vent on a second connection: another thread's call holds the first one.

        That call may block for the whole retry budget (a hung terminal), and the
        safety layer's watchdog vents without waiting for it. A write that was in flight
        notices the vent, vents again on its own connection and raises.
        """
        from pymodbus.client import ModbusTcpClient
        from pymodbus.exceptions import ConnectionException

        self._vent_gen += 1
        self.side_vents += 1
        _log.info("%s %s:%s: venting on a second connection (another call holds the first)",
                  self.NAME, self.host, self.port)
        side = []

        def connect():
            if not side:
                side.append(ModbusTcpClient(self.host, port=self.port, timeout=self.timeout,
                                            retries=0))
            if not side[0].connect():
                raise ConnectionException(f"cannot connect to {self.host}:{self.port}")
            return side[0]

        def drop():
            while side:
                side.pop().close()

        try:
            ok, _, attempts, error = self._attempts(
                lambda c: self._do_write(c, [0] * self.n_channels), connect, drop)
        finally:
            drop()
        if not ok:
            raise HardwareError(f"{self.NAME} {self.host}:{self.port}: vent on a second connection failed "
                                f"after {attempts} attempt(s): {' '.join(error.split())}")

    def _fail(self, operation: str, attempts: int, error: str, vent: bool):
        self._lost = True
        vent_ok = None
        if vent:
            self.vent_attempts += 1
            vent_ok = self._try_vent_once()
        self.last_fault = ModbusFault(operation, attempts, error, vent, vent_ok)
        vented = ("" if not vent else
                  "; tried to vent: " + ("done" if vent_ok else "failed, pressures unknown"))
        raise HardwareError(f"{self.NAME} {self.host}:{self.port}: {operation} failed after "
                            f"{attempts} attempt(s): {' '.join(error.split())}{vented}")

    def _try_vent_once(self) -> bool:
        from pymodbus.exceptions import ModbusException

        try:
            self._do_write(self._connect(), [0] * self.n_channels)
            return True
        except (_Rejected, ModbusException, OSError):
            self._drop()
            return False
