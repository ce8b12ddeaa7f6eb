"""``vtem`` driver: Festo VTEM Motion Terminal running Motion App 03 (proportional pressure), Modbus TCP.

The terminal has 8 valve slots (Festo numbers them 0..7) of 2 proportional valves each:
16 pressure channels. The slots in use are an option (``slots``), so a six-bellows
ExtenSA runs on three slots; channel ``2 k`` is set-point 1 and channel ``2 k + 1``
set-point 2 of the k-th slot listed (in increasing order: a list out of order is refused). Channel maps (model input -> driver channel) are
the plant's business (:mod:`softctl.hardware.plant`); this driver exposes the device's
channels as they are.

Sources, and what each decision rests on (``VtemControl.cpp`` is
``tud-cor-sr/ros2-vtem-control`` ``vtem_control_cpp/src/VtemControl.cpp``, commit
``09116de``; the MATLAB class is ``vtem_control_matlab/VtemControl.m``; "Festo Tab."
is Festo's "Motion Terminal VTEM, Description Function", 2021-05f; "MA03" is Festo's
"VTEM-MA03-EN" 2017-12, the Motion App 03 manual):

Process image
    Outputs start at 40001, inputs at 45392 (``VtemControl.cpp`` lines 14-15:
    ``address_input_start = 45392``, ``address_output_start = 40001``; Festo's
    ``festo-cpx-io`` ``cpx_e_modbus_registers.py`` has the same two numbers for the CPX
    process image). The bus node takes the first 2 output and 3 input words (lines
    16-17: ``cpx_input_offset = 3``, ``cpx_output_offset = 2``), then each slot ``i`` has
    3 words: command, set-point 1, set-point 2 from ``40003 + 3 i``, and status, actual 1,
    actual 2 from ``45395 + 3 i`` (``set_single_motion_app``/``set_single_pressure``:
    ``addr = address_output_start + cpx_output_offset + 3*slot_idx [+ 1 + slot_remain]``;
    Festo Tab. 40 and 43: 6 bytes of PDO/PDI per slot in that order).

Addresses on the wire
    As written, not Modicon "subtract one" notation. libmodbus sends the address it is
    given (``modbus-tcp.c`` ``_modbus_tcp_build_request_basis``: ``req[8] = addr >> 8;
    req[9] = addr & 0x00ff``), so ``VtemControl.cpp`` puts 40003 on the wire. The
    MATLAB class uses offsets one higher (``cpx_input_offset_ = 4``,
    ``cpx_output_offset_ = 3``): MATLAB's ``modbus`` ``read``/``write`` count addresses
    from 1 (its documentation reads coils "starting at address 1"), so both presumably
    reach the same register; the stored MATLAB documentation does not state the
    conversion, so this is not verified. This driver follows the C++, whose number is
    the one on the wire.

Function codes
    The C++ reads with ``modbus_read_registers`` (function 3, for the inputs too) and
    writes single words with ``modbus_write_register`` (function 6). This driver reads
    the status and actual values of all used slots in one function-3 request and writes
    each run of adjacent used slots with one function-16 request (command word and both
    set-points, the layout unchanged), so a step costs one request per run, not 4 per slot.

Command and status words
    Command: bits 0-5 valve mode, bits 6-7 app control, byte 1 app option = 0
    (``set_single_motion_app``: ``(app_control << 6) | motion_app_id``, second byte 0;
    Festo Tab. 41). Modes: 3 = Motion App 03, 61 = end app, 62 = acknowledge errors, 63 =
    transfer mode (never sent here) (Festo Tab. 42). Status: bits 0-5 mode echo, bits 6-7
    valve state, byte 1 app state (``get_single_motion_app``: ``status & 0x3F``,
    ``(status >> 6) & 0x03``). Valve state: 0 not ready, 1 ready, 2 running, 3 failure
    (Festo Tab. 46). The comment in ``get_single_motion_app`` that lists the state values
    as valve activity ("00: both valves are inactive ... 03: both valves are active") is a
    copy of the app-control comment and contradicts the same file's code, which waits for
    state 2 after starting (``des_valve_state = 2`` "e.g. running") and 1 after ending
    (``des_valve_state = 1``); this driver follows the code and Festo Tab. 46. The echo
    of command 62 is mode 61 (Festo Tab. 45).

App control
    3 when starting Motion App 03 (``activate_pressure_regulation``: ``des_app_control =
    3``, both valves regulating), 1 with acknowledge (``acknowledge_errors``:
    ``des_app_control = 1``), 0 when ending (``deactivate_pressure_regulation``).

Pressures
    Set-points and actual values in mbar (``input_pressures_sub_node.cpp``:
    ``fluid_pressure / 100``, Pa to mbar; ``valve_test.cpp`` prints them as mbar), signed
    16-bit two's complement: MA03 sec. 2.1 regulates "between -0.9 bar and +7 bar", and
    a vacuum set-point needs a sign. The C++ and MATLAB hold them in ``uint16`` and were
    tested only at 0..1000 mbar (``valve_test.cpp``: "tested 0 to 1000 mbar"), where both
    readings agree. **Rated range -90 kPa .. +700 kPa** (MA03 sec. 2.1); ``p_min``,
    ``p_max`` may only narrow it.

Start-up (``open``)
    For every used slot: command 62 with app control 1 and both set-points 0, then poll
    until the slot is ready (state 1; Festo Tab. 46: "an error that has been detected
    and eliminated is yet to be acknowledged" is what keeps it not ready); then command 3
    with app control 3, set-points still 0, and poll until the status echoes mode 3 and
    state 2 (running) (``activate_pressure_regulation``, which polls the same way).
    Set-points are zeroed *before* the app starts because the output image may still
    hold a previous session's set-points, which the app would regulate to at once. No
    non-zero set-point is sent before every used slot runs: ``write`` refuses it (and
    never sends it) until then. The C++ sleeps 500 ms after acknowledging instead of
    polling; polling waits no longer than needed and notices a slot that stays not ready.
    A slot already running Motion App 03 counts as ready (its set-points were just zeroed).
    A pending stop request (SIGTERM during the wait) ends the start-up at the next poll with
    :class:`softctl.stopping.Interrupted`, after ending the app on every used slot.

Shut-down (``close``)
    Set-points 0 while the app still runs, wait until every actual pressure is within
    ``exhaust_tolerance`` of 0 (at most ``exhaust_timeout``; the C++ always waits its
    ``exhaust_duration = 1`` s), then command 61 with app control 0 and poll until each
    slot reports mode 61 and state 1 (``deactivate_pressure_regulation``). A slot in
    failure counts as ended: its app has stopped (Festo Tab. 46), and the fault was
    already raised by the ``read`` that saw it.

Faults
    Every ``read`` checks the status words: a used slot in state 3 (failure) or no longer
    running Motion App 03 is a fault: the driver vents (set-points 0) and raises
    :class:`~softctl.errors.HardwareError`, so the safety layer and the run loop vent and
    stop. Link failures follow the retry policy of :class:`~softctl.hardware.modbus.ModbusController`.

Unit id
    ``VtemControl.cpp`` never calls ``modbus_set_slave``, so libmodbus sends its TCP
    default 0xFF (``modbus-tcp.h``: ``#define MODBUS_TCP_SLAVE 0xFF``; ``modbus_new_tcp_pi``
    sets ``ctx->slave = MODBUS_TCP_SLAVE``). softctl refuses 248..255 (reserved; issue 10
    item 13) and defaults to 1: the unit pymodbus sends when none is given, which is how
    Festo's ``festo-cpx-io`` talks to a CPX terminal with the same 40001/45392 process
    image (``cpx_base.py`` passes no unit). That the VTEM answers unit 1 is not shown by
    any source in the stored index; if yours does not, set ``unit`` to what it answers.

Options (strings from ``--opt`` are converted):

================= ========== ========================================================
option            default    meaning
================= ========== ========================================================
host              (required) IP address of the terminal
port              502        TCP port
unit              1          Modbus unit id, 1..247 (alias ``device_id``)
slots             0-7        valve slots used, Festo's numbering 0..7: ``0,1,2``,
                             ``0-2``, ``all``; channels ``2 k``, ``2 k + 1`` = slot k
timeout           0.5        connect and reply timeout per request, s
retries           3          reconnect-and-retry attempts after a failed request
backoff           0.1        wait before the first retry, s (doubles, up to backoff_max)
backoff_max       2.0        s
start_timeout     20         wait for ready / running at start-up, s (C++: 20 s)
stop_timeout      10         wait for the app to end at close, s (C++: 10 s)
exhaust_timeout   1.0        longest wait for the pressure to fall at close, s (C++: 1 s)
exhaust_tolerance 2000       "vented" for the shut-down, Pa
poll_interval     0.01       between status polls, s (C++: 100 Hz)
p_min, p_max      rated      limits, Pa gauge, within -90 kPa .. 700 kPa
================= ========== ========================================================
"""
from __future__ import annotations

import time

import numpy as np

from ..errors import HardwareError
from .modbus import ModbusController, _Rejected, pa_to_registers, registers_to_pa
from .options import index_list

#: process image starts (VtemControl.cpp lines 14-15)
OUTPUT_IMAGE, INPUT_IMAGE = 40001, 45392
#: words taken by the bus node before slot 0 (VtemControl.cpp lines 16-17)
NODE_OUTPUT_WORDS, NODE_INPUT_WORDS = 2, 3
#: slots on the terminal, words per slot (command/status, value 1, value 2)
N_SLOTS, SLOT_WORDS = 8, 3
#: valve modes (Festo Tab. 42)
MOTION_APP_03, END_APP, ACKNOWLEDGE, TRANSFER = 3, 61, 62, 63
#: valve states (Festo Tab. 46)
NOT_READY, READY, RUNNING, FAILURE = 0, 1, 2, 3
STATE_NAMES = {NOT_READY: "not ready", READY: "ready", RUNNING: "running", FAILURE: "failure"}
#: rated range of Motion App 03, Pa gauge (MA03 sec. 2.1: -0.9 .. +7 bar)
RATED = (-90e3, 700e3)

_OPTIONS = ("host", "port", "unit", "device_id", "slots", "timeout", "retries", "backoff",
            "backoff_max", "start_timeout", "stop_timeout", "exhaust_timeout", "exhaust_tolerance",
            "poll_interval", "p_min", "p_max")


def command_word(mode: int, app_control: int = 0) -> int:
    """Command word of one slot: valve mode in bits 0-5, app control in bits 6-7, app option 0."""
    return ((app_control & 0x3) << 6) | (mode & 0x3F)


def decode_status(word: int) -> tuple[int, int, int]:
    """Status word -> (valve mode, valve state, app state)."""
    return word & 0x3F, (word >> 6) & 0x3, (word >> 8) & 0xFF


def setpoint_register(channel: int, slots) -> int:
    """Holding register of ``channel``'s set-point (0-based channel, ``slots`` as used)."""
    return OUTPUT_IMAGE + NODE_OUTPUT_WORDS + SLOT_WORDS * slots[channel // 2] + 1 + channel % 2


def actual_register(channel: int, slots) -> int:
    """Register of ``channel``'s actual pressure (0-based channel, ``slots`` as used)."""
    return INPUT_IMAGE + NODE_INPUT_WORDS + SLOT_WORDS * slots[channel // 2] + 1 + channel % 2


def parse_slots(value) -> tuple[int, ...]:
    """``"0,1,2"``, ``"0-2"``, ``"all"``/None, an int or a sequence -> sorted slot numbers 0..7."""
    if value is None or (isinstance(value, str) and value.strip().lower() in ("", "all")):
        return tuple(range(N_SLOTS))
    return index_list("vtem", "slots", value, N_SLOTS)


class VtemController(ModbusController):
    """Festo VTEM Motion Terminal, Motion App 03 (proportional pressure), Modbus TCP.

    A :class:`~softctl.hardware.PressureController` with 2 channels per used slot;
    see the module docstring for the register layout, the start-up and shut-down
    sequences, the options and the source line behind each decision.

    Attributes
    ----------
    slots : used slots, Festo's numbering 0..7
    n_channels : 2 per used slot
    limits, rated : (min, max) arrays (n_channels,), Pa
    running : True between a completed start-up and the shut-down
    status : {slot: (valve mode, valve state, app state)} from the last read
    residual : largest actual pressure left when the last shut-down ended the app, Pa
    last_fault, vent_attempts, reconnects, side_vents : as :class:`ModbusController`
    """

    NAME = "vtem"
    OPTIONS = _OPTIONS

    def __init__(self, host: str | None = None, port: int | str = 502,
                 unit: int | str | None = None, slots: str | None = None,
                 timeout: float | str = 0.5, retries: int | str = 3, backoff: float | str = 0.1,
                 backoff_max: float | str = 2.0, start_timeout: float | str = 20.0,
                 stop_timeout: float | str = 10.0, exhaust_timeout: float | str = 1.0,
                 exhaust_tolerance: float | str = 2e3, poll_interval: float | str = 0.01,
                 p_min: float | str | None = None, p_max: float | str | None = None,
                 device_id: int | str | None = None, **unknown):
        self._setup_link(host, port, unit, device_id, timeout, retries, backoff, backoff_max, unknown)
        self.slots = parse_slots(slots)
        self.n_channels = 2 * len(self.slots)
        self.start_timeout = self._opt("start_timeout", start_timeout, float, 0.0, 3600.0)
        self.stop_timeout = self._opt("stop_timeout", stop_timeout, float, 0.0, 3600.0)
        self.exhaust_timeout = self._opt("exhaust_timeout", exhaust_timeout, float, 0.0, 60.0)
        self.exhaust_tolerance = self._opt("exhaust_tolerance", exhaust_tolerance, float, 0.0)
        self.poll_interval = self._opt("poll_interval", poll_interval, float, 0.0, 1.0)
        self._setup_limits(RATED, p_min, p_max)
        # runs of adjacent used slots: one function-16 request each
        self._runs: list[list[int]] = []
        for s in self.slots:
            if self._runs and self._runs[-1][-1] == s - 1:
                self._runs[-1].append(s)
            else:
                self._runs.append([s])
        self._command = {s: command_word(END_APP) for s in self.slots}
        self.running = False
        self.status: dict[int, tuple[int, int, int]] = {}
        self.residual = float("nan")
        self._poll_sleep = time.sleep

    def __repr__(self):
        return (f"VtemController(host={self.host!r}, port={self.port}, unit={self.unit}, "
                f"slots={','.join(map(str, self.slots))})")

    # -- PressureController ---------------------------------------------------------
    def open(self) -> None:
        """Connect, acknowledge errors, start Motion App 03 on every used slot, wait until it runs."""
        if self.running:
            return
        try:
            self._run("open", self._start, vent_on_failure=False)
        except BaseException:
            self._end_quietly()
            raise
        self._opened = True

    def close(self) -> None:
        """Set-points 0, wait for the pressure to fall, end the app, disconnect."""
        self._opened = False
        try:
            if self.running or self._client is not None:
                self._run("close", self._stop, vent_on_failure=False)
        finally:
            self.running = False
            self._drop()

    def write(self, pressures) -> None:
        """Send set-points, Pa, shape (n_channels,); refused (never sent) before the app runs."""
        words = pa_to_registers(self._check(pressures))
        if not self.running and any(words):
            raise HardwareError(f"vtem {self.host}:{self.port}: set-point refused, not sent: "
                                "Motion App 03 is not running on every used slot")
        self._run("write", lambda c: self._do_write(c, words))

    # -- wire -----------------------------------------------------------------------
    def _do_write(self, client, words: list[int]) -> None:
        if not self.running and any(words):
            # the only path to the wire: nothing non-zero leaves before the app runs
            raise HardwareError("vtem: non-zero set-point before Motion App 03 runs; not sent")
        by_slot = {s: words[2 * k: 2 * k + 2] for k, s in enumerate(self.slots)}
        for run in self._runs:
            values = []
            for s in run:
                values += [self._command[s], *by_slot[s]]
            addr = OUTPUT_IMAGE + NODE_OUTPUT_WORDS + SLOT_WORDS * run[0]
            self._checked(client.write_registers(addr, values, device_id=self.unit),
                          f"write registers {addr}..{addr + len(values) - 1}")

    def _read_image(self, client) -> dict[int, list[int]]:
        """{slot: [status, actual 1, actual 2]} of the used slots, one function-3 request."""
        first, last = self.slots[0], self.slots[-1]
        addr = INPUT_IMAGE + NODE_INPUT_WORDS + SLOT_WORDS * first
        count = SLOT_WORDS * (last - first + 1)
        resp = self._checked(client.read_holding_registers(addr, count=count, device_id=self.unit),
                             f"read registers {addr}..{addr + count - 1}")
        regs = list(resp.registers)
        if len(regs) != count:
            raise _Rejected(f"read returned {len(regs)} registers, expected {count}")
        image = {s: regs[SLOT_WORDS * (s - first): SLOT_WORDS * (s - first + 1)] for s in self.slots}
        self.status = {s: decode_status(image[s][0]) for s in self.slots}
        return image

    def _do_read(self, client) -> np.ndarray:
        image = self._read_image(client)
        if self.running:
            for s in self.slots:
                mode, state, app = self.status[s]
                if state == FAILURE:
                    raise _Rejected(f"slot {s} reports failure (valve state 3, app state 0x{app:02x})")
                if mode != MOTION_APP_03 or state != RUNNING:
                    raise _Rejected(f"slot {s} left Motion App 03 (valve mode {mode}, "
                                    f"state {STATE_NAMES[state]})")
        return registers_to_pa([w for s in self.slots for w in image[s][1:]])

    # -- start-up and shut-down -------------------------------------------------------
    def _command_all(self, client, mode: int, app_control: int) -> None:
        for s in self.slots:
            self._command[s] = command_word(mode, app_control)
        self._do_write(client, [0] * self.n_channels)

    def _poll(self, client, done, timeout: float, what: str) -> dict:
        """Read until ``done(mode, state)`` holds for every used slot, at most ``timeout`` s;
        a slot in failure that is not ``done`` raises at once."""
        deadline = time.monotonic() + timeout
        while True:
            image = self._read_image(client)
            pending = [s for s in self.slots if not done(*self.status[s][:2])]
            failed = [s for s in pending if self.status[s][1] == FAILURE]
            if failed:
                s = failed[0]
                raise _Rejected(f"slot {s} reports failure (valve state 3, app state "
                                f"0x{self.status[s][2]:02x}) while waiting for {what}")
            if not pending:
                return image
            self._check_stop()   # a stop request ends the wait (the start-up may wait 20 s)
            if time.monotonic() >= deadline:
                s = pending[0]
                mode, state, _ = self.status[s]
                raise _Rejected(f"slot {s} did not reach {what} within {timeout:g} s "
                                f"(valve mode {mode}, state {STATE_NAMES[state]})")
            self._poll_sleep(self.poll_interval)

    def _start(self, client) -> None:
        self.running = False
        self._command_all(client, ACKNOWLEDGE, 1)
        self._poll(client, lambda m, st: st == READY or (st == RUNNING and m == MOTION_APP_03),
                   self.start_timeout, "ready after acknowledging errors")
        self._command_all(client, MOTION_APP_03, 3)
        self._poll(client, lambda m, st: st == RUNNING and m == MOTION_APP_03,
                   self.start_timeout, "Motion App 03 running")
        self.running = True

    def _stop(self, client) -> None:
        if self.running:
            self._do_write(client, [0] * self.n_channels)
            deadline = time.monotonic() + self.exhaust_timeout
            while True:
                image = self._read_image(client)
                p = registers_to_pa([w for s in self.slots for w in image[s][1:]])
                self.residual = float(np.max(np.abs(p)))
                if self.residual <= self.exhaust_tolerance or time.monotonic() >= deadline:
                    break
                self._poll_sleep(self.poll_interval)
        self.running = False
        self._command_all(client, END_APP, 0)
        # a slot in failure has stopped its app already (Festo Tab. 46); its fault was reported
        self._poll(client, lambda m, st: (m == END_APP and st == READY) or st == FAILURE,
                   self.stop_timeout, "the app ended (mode 61, ready)")

    def _end_quietly(self) -> None:
        """After a failed start-up: try to end the app on every used slot, never raise."""
        self.running = False
        try:
            from pymodbus.exceptions import ModbusException
        except ImportError:      # nothing was sent without pymodbus
            return
        try:
            self._command_all(self._connect(), END_APP, 0)
        except (_Rejected, ModbusException, OSError, HardwareError):
            pass
        finally:
            self._drop()
