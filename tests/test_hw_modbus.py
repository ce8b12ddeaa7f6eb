"""The ``modbus`` driver against a real pymodbus TCP server on 127.0.0.1 (no mocked client)."""
from __future__ import annotations

import logging
import socket
import struct
import subprocess
import sys
import threading

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from softctl.errors import HardwareError, LimitError, ParameterError, ShapeError
from softctl.hardware import PressureController
from softctl.hardware.modbus import ModbusController, pa_to_registers, registers_to_pa

from _modbus_peer import SENTINEL, ModbusPeer, started

pytest.importorskip("pymodbus")
logging.getLogger("pymodbus").setLevel(logging.CRITICAL)

class LoopbackTerminal(ModbusPeer):
    """A generic valve terminal on 127.0.0.1 (pymodbus server, see ``tests/_modbus_peer.py``).

    Channel i's input register (``input_start + i * input_stride``) reports what was
    last written to its holding register (``output_start + i * output_stride``), after
    ``lag_reads`` further reads of the input registers (a slow pressure loop).
    """

    def __init__(self, n=3, output_start=0, output_stride=1, input_start=0, input_stride=1,
                 unit=1, lag_reads=0, size=200, reject_above=None):
        super().__init__(unit)
        self.chan_of = {output_start + i * output_stride: input_start + i * input_stride
                        for i in range(n)}
        self.n, self.lag_reads, self.size = n, lag_reads, size
        self.reject_above = reject_above  # mbar: the terminal's own range check
        self.holding: dict[int, int] = {}   # raw words written, by address
        self.measured: dict[int, int] = {}  # raw words reported, by input address
        self._pending: list[tuple[int, dict[int, int]]] = []
        self.reads = 0

    def simdata(self):
        from pymodbus.simulator import DataType, SimData

        bits = [SimData(0, count=16, datatype=DataType.BITS)]
        return (bits, list(bits),
                [SimData(0, count=self.size, values=SENTINEL, datatype=DataType.REGISTERS)],
                [SimData(0, count=self.size, datatype=DataType.REGISTERS)])

    def on_request(self, fc, start, address, count, regs, values):
        if values is not None and fc in (6, 16):
            if self.reject_above is not None and any(
                    (v - 0x10000 if v >= 0x8000 else v) > self.reject_above for v in values):
                from pymodbus.constants import ExcCodes

                return ExcCodes.ILLEGAL_VALUE
            update = {}
            for k, v in enumerate(values):
                self.holding[address + k] = v
                if address + k in self.chan_of:
                    update[self.chan_of[address + k]] = v
            self._pending.append((self.reads + self.lag_reads, update))
        if fc == 4:
            for due, update in [p for p in self._pending if p[0] <= self.reads]:
                self.measured.update(update)
                self._pending.remove((due, update))
            self.reads += 1
            for a in range(address, address + count):
                regs[a - start] = self.measured.get(a, 0)
        return None

    def words(self, addrs):
        return [self.holding.get(a, SENTINEL) for a in addrs]


@pytest.fixture
def terminal():
    with started(LoopbackTerminal) as make:
        yield make


def _driver(t, **kw):
    kw = {"unit": t.unit, "n_channels": t.n, "timeout": 0.2, "retries": 2, "backoff": 0.01, **kw}
    return ModbusController(host="127.0.0.1", port=t.port, **kw)


# -- the int16 mbar edge ------------------------------------------------------------------

def test_int16_mbar_conversion_boundaries():
    assert pa_to_registers([-3276800.0, 3276700.0, -100.0, 0.0, 149.0, 151.0]) == \
        [0x8000, 0x7FFF, 0xFFFF, 0, 1, 2]
    np.testing.assert_array_equal(registers_to_pa([0x8000, 0x7FFF, 0xFFFF, 0xFE0C]),
                                  [-3276800.0, 3276700.0, -100.0, -50000.0])
    for bad in ([3276800.0], [-3276900.0], [np.nan], [np.inf]):
        with pytest.raises(LimitError):
            pa_to_registers(bad)


@settings(derandomize=True, max_examples=300)
@given(st.integers(-32768, 32767))
def test_int16_conversion_matches_struct(mbar):
    # struct's two's-complement packing is the independent reference
    (word,) = struct.unpack(">H", struct.pack(">h", mbar))
    assert pa_to_registers([mbar * 100.0]) == [word]
    assert registers_to_pa([word])[0] == mbar * 100.0


# -- against the server ---------------------------------------------------------------------

def test_write_read_round_trip_in_mbar(terminal):
    t = terminal()
    d = _driver(t)
    assert isinstance(d, PressureController)
    d.open()
    d.write([12340.0, -50e3, 150e3])  # 123.4 mbar rounds to 123
    assert t.words([0, 1, 2]) == [123, 0x10000 - 500, 1500]
    np.testing.assert_array_equal(d.read(), [12300.0, -50e3, 150e3])
    d.close()


def test_register_map_offsets_and_strides(terminal):
    t = terminal(n=4, output_start=40, output_stride=2, input_start=7, input_stride=3)
    d = _driver(t, n_channels=4, output_start=40, output_stride=2, input_start=7, input_stride=3)
    d.open()
    d.write([1e3, -2e3, 3e3, -4e3])
    assert t.words([40, 42, 44, 46]) == [10, 0x10000 - 20, 30, 0x10000 - 40]
    assert t.words([39, 41, 43, 45, 47]) == [SENTINEL] * 5  # registers between ports untouched
    np.testing.assert_array_equal(d.read(), [1e3, -2e3, 3e3, -4e3])
    assert t.measured == {7: 10, 10: 0x10000 - 20, 13: 30, 16: 0x10000 - 40}
    d.close()
    # a terminal that reports through holding registers: read back the set-points
    h = _driver(t, n_channels=4, output_start=40, output_stride=2, input_start=40,
                input_stride=2, inputs="holding")
    h.open()
    np.testing.assert_array_equal(h.read(), [1e3, -2e3, 3e3, -4e3])
    h.close()


def test_read_reports_the_measured_registers_not_the_command(terminal):
    t = terminal(lag_reads=1)
    with _driver(t) as d:
        d.write([5e4, 6e4, 7e4])
        np.testing.assert_array_equal(d.read(), [0.0, 0.0, 0.0])  # the loop has not followed yet
        np.testing.assert_array_equal(d.read(), [5e4, 6e4, 7e4])


def test_vent_writes_zeros(terminal):
    t = terminal()
    d = _driver(t)
    d.open()
    d.write([1e5, -3e4, 2e4])
    d.vent()
    assert t.words([0, 1, 2]) == [0, 0, 0]
    d.close()


def test_out_of_range_and_bad_commands_never_reach_the_terminal(terminal):
    t = terminal()
    d = _driver(t, p_min=-5e4, p_max=1e5)
    d.open()
    before = t.write_requests
    for bad, err in [([0, 0, 1.5e5], LimitError), ([-6e4, 0, 0], LimitError),
                     ([np.nan, 0, 0], LimitError), ([0, 0], ShapeError), ([[0, 0, 0]], ShapeError)]:
        with pytest.raises(err):
            d.write(bad)
    assert t.write_requests == before and t.words([0, 1, 2]) == [SENTINEL] * 3
    d.close()
    with pytest.raises(ParameterError, match="rated range"):
        _driver(t, p_max=4e6)  # beyond the rated range (and int16 mbar): refused before anything is sent


@pytest.mark.parametrize("p_min,p_max,match", [
    (None, "3.2e6", r"p_max = 3.2e\+06 Pa on channel 1 is outside the device's rated range \[-100000, 700000\]"),
    ("-1.5e5", None, r"p_min = -150000 Pa on channel 1"),
    (None, "1e5,2e5,8e5", r"p_max = 800000 Pa on channel 3"),
])
def test_options_may_only_narrow_the_rated_range(p_min, p_max, match):
    with pytest.raises(ParameterError, match=match):
        ModbusController(host="127.0.0.1", n_channels=3, p_min=p_min, p_max=p_max)
    d = ModbusController(host="127.0.0.1", n_channels=3)           # default: the rated range
    assert d.limits[0].tolist() == [-100e3] * 3 and d.limits[1].tolist() == [700e3] * 3
    d = ModbusController(host="127.0.0.1", n_channels=3, p_max="2e5")
    assert d.limits[1].tolist() == [200e3] * 3 and d.rated[1].tolist() == [700e3] * 3


@pytest.mark.parametrize("unit,why", [(0, "broadcast"), (248, "reserved"), (255, "reserved"),
                                      (256, "one byte"), (-1, "one byte")])
def test_unit_ids_0_and_248_to_255_are_refused_before_anything_is_sent(terminal, unit, why):
    t = terminal(unit=1)
    with pytest.raises(ParameterError, match=rf"unit={unit}.*{why}.*1\.\.247"):
        ModbusController(host="127.0.0.1", port=t.port, unit=unit)
    with pytest.raises(ParameterError, match="not allowed"):
        ModbusController(host="127.0.0.1", port=t.port, device_id=str(unit))
    assert t.write_requests == 0 and t.reads == 0
    assert ModbusController(host="127.0.0.1", unit=247).unit == 247


def test_options_as_strings(terminal):
    t = terminal(unit=7)
    d = ModbusController(host="127.0.0.1", port=str(t.port), device_id="7", n_channels="3",
                         timeout="0.2", retries="1", backoff="0.01", p_min="-5e4",
                         p_max="1e5,1.5e5,2e5")
    assert (d.port, d.unit, d.retries) == (t.port, 7, 1)
    assert d.limits[1].tolist() == [1e5, 1.5e5, 2e5]
    with d:
        d.write([1e5, 1.5e5, 2e5])
        np.testing.assert_array_equal(d.read(), [1e5, 1.5e5, 2e5])
    with pytest.raises(ParameterError, match="slave"):
        ModbusController(host="127.0.0.1", slave=1)
    with pytest.raises(ParameterError, match="port"):
        ModbusController(host="127.0.0.1", port="http")
    with pytest.raises(ParameterError, match="host"):
        ModbusController()
    with pytest.raises(ParameterError, match="inputs"):
        ModbusController(host="127.0.0.1", inputs="coils")


def test_wrong_unit_id_fails_at_open_without_retries(terminal):
    t = terminal(unit=3)
    d = _driver(t, unit=4, retries=3)
    with pytest.raises(HardwareError, match="exception"):
        d.open()
    assert d.last_fault.attempts == 1 and d.last_fault.operation == "open"


def test_terminal_refusal_fails_safe_with_a_successful_vent(terminal):
    t = terminal(reject_above=1000)  # the terminal refuses more than 1 bar
    d = _driver(t, retries=3)
    d.open()
    d.write([5e4, 5e4, 5e4])
    with pytest.raises(HardwareError, match=r"exception 3.*tried to vent: done"):
        d.write([5e4, 1.5e5, 5e4])
    f = d.last_fault
    assert (f.attempts, f.vent_attempted, f.vent_ok) == (1, True, True)  # refusals are not retried
    assert t.words([0, 1, 2]) == [0, 0, 0]
    d.close()


def test_server_dies_bounded_retries_then_vent_attempt_and_error(terminal):
    t = terminal()
    d = _driver(t, retries=3, backoff=0.01, backoff_max=0.03)
    sleeps = []
    d._sleep = sleeps.append
    d.open()
    d.write([1e4, 1e4, 1e4])
    t.stop()
    with pytest.raises(HardwareError, match=r"write failed after 4 attempt.*tried to vent: failed"):
        d.write([2e4, 2e4, 2e4])
    assert sleeps == [0.01, 0.02, 0.03]  # exponential backoff, capped
    f = d.last_fault
    assert (f.operation, f.attempts, f.vent_attempted, f.vent_ok) == ("write", 4, True, False)
    assert d.vent_attempts == 1
    with pytest.raises(HardwareError, match="read failed after 4"):
        d.read()
    assert d.vent_attempts == 2
    d.close()


def test_reconnects_after_a_brief_server_restart(terminal):
    t = terminal()
    d = _driver(t, retries=4, backoff=0.01)
    d.open()
    d.write([1e4, 1e4, 1e4])
    t.stop()
    t.holding.clear()

    def sleep_and_restart(s):
        if len(restarts) == 1:  # the server is back before the second retry
            t.start()
        restarts.append(s)

    restarts = []
    d._sleep = sleep_and_restart
    d.write([3e4, -3e4, 0.0])
    # it reached the restarted server, as 0 Pa: after a reconnect the terminal's state is unknown,
    # so the write vents instead of sending the command (the safety layer then ramps up from 0)
    assert t.holding and set(t.holding.values()) == {0} and t.words([0, 1, 2]) == [0, 0, 0]
    assert d.reconnects == 1 and d.last_fault is None and len(restarts) == 2
    np.testing.assert_array_equal(d.read(), [0.0, 0.0, 0.0])
    d.write([3e4, -3e4, 0.0])                               # the link holds: the command goes out
    assert t.words([0, 1, 2]) == [300, 0x10000 - 300, 0] and d.reconnects == 1
    d.close()


def test_vent_from_another_thread_during_a_hung_write_goes_out_at_once(terminal):
    t = terminal()
    d = _driver(t, timeout=2.0, retries=0)
    d.open()
    d.write([1e4, 1e4, 1e4])
    t.slow_writes = 0.4
    errors = []

    def write():
        try:
            d.write([5e4, 5e4, 5e4])
        except HardwareError as e:
            errors.append(e)

    th = threading.Thread(target=write)
    th.start()
    assert t.write_started.wait(2.0)
    d.vent()  # the safety layer's watchdog thread does this when a call hangs
    assert d.side_vents == 1
    assert t.words([0, 1, 2]) == [0, 0, 0] and th.is_alive()  # vented while the write still hangs
    th.join(5.0)
    assert len(errors) == 1 and "second connection" in str(errors[0]) and "tried to vent: done" in str(errors[0])
    assert t.words([0, 1, 2]) == [0, 0, 0]  # the late set-points were vented again
    d.close()


def test_context_manager_vents_and_closes_on_exception(terminal):
    t = terminal()
    with pytest.raises(KeyError):
        with _driver(t) as d:
            d.write([9e4, 9e4, 9e4])
            raise KeyError("in the loop")
    assert t.words([0, 1, 2]) == [0, 0, 0]
    with pytest.raises(HardwareError, match="before open"):
        d.write([0.0, 0.0, 0.0])


def test_importing_softctl_and_the_drivers_imports_neither_pymodbus_nor_pyserial():
    code = ("import sys, softctl, softctl.hardware, softctl.hardware.modbus, "
            "softctl.hardware.serialboard, softctl.hardware.serial_protocol; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('pymodbus', 'serial')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_a_peer_that_never_answers_times_out_within_the_retry_budget():
    # a TCP listener that accepts but never replies: a hung terminal or a wrong port
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(4)
        port = srv.getsockname()[1]
        d = ModbusController(host="127.0.0.1", port=port, n_channels=3, timeout=0.05, retries=1,
                             backoff=0.0)
        with pytest.raises(HardwareError, match="open failed after 2 attempt"):
            d.open()
        assert d.last_fault.attempts == 2 and not d.last_fault.vent_attempted
# -- end to end: safety layer, run loop and CLI of the hardware branch ------------------------

class _Hold:
    """Controller: a constant command; kills the terminal's server after ``kill_at`` steps."""

    def __init__(self, target, kill_at=None, terminal=None):
        self.target, self.kill_at, self.terminal, self.k = np.asarray(target, float), kill_at, terminal, 0

    def make_step(self, x):
        if self.k == self.kill_at:
            self.terminal.stop()
        self.k += 1
        return self.target


def test_run_loop_on_modbus_then_the_server_dies(terminal, tmp_path):
    from softctl.hardware.plant import HardwarePlant
    from softctl.hardware.safety import SLEW_RATE_RANGE, SafetyConfig
    from softctl.loop import read_log, run_loop

    t = terminal()
    drv = _driver(t, retries=2, backoff=0.01)
    plant = HardwarePlant(drv, rate=200, safety=SafetyConfig(slew_rate=SLEW_RATE_RANGE[1]))
    ctrl = _Hold([2e4, -1e4, 3e4], kill_at=6, terminal=t)
    log = tmp_path / "run.csv"
    from softctl.hardware.plant import VentFailed

    # the server is gone, so no vent can reach it: said loudly, after the plant's retries
    with pytest.raises(VentFailed, match="VENT FAILED.*tried to vent") as ei:
        run_loop(plant, ctrl, steps=50, log=log)
    assert ei.value.attempts == 3 and ei.value.run_result.vent_failure.startswith("VENT FAILED")
    assert t.words([0, 1, 2]) == [200, 0x10000 - 100, 300]  # what reached the terminal in mbar
    assert drv.vent_attempts == 1                  # the driver's own fail-safe vent, then ...
    assert drv.last_fault.operation == "vent"      # ... the safety layer's vents on close: all tried
    assert not plant.safe.is_open and drv._client is None     # closed after the fault
    rows = read_log(log)
    assert list(rows["step"][:7]) == list(range(7))           # every step up to the fault logged
    np.testing.assert_array_equal(rows["sent_1"][:6], [2e4] * 6)
    np.testing.assert_array_equal(rows["meas_3"][1:6], [3e4] * 5)  # read back from input registers
    assert "HardwareError" in str(rows["fault"][6]) and "tried to vent" in str(rows["fault"][6])
    # then the final fault row: the vent failure
    assert len(rows["step"]) == 8 and np.isnan(rows["step"][7])
    assert str(rows["fault"][7]).startswith("VentFailed: VENT FAILED")


def _softctl(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "softctl.cli.main", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_cli_hw_check_against_the_loopback_terminal(terminal):
    import json

    listed = [json.loads(line) for line in _softctl("hw", "list", "--json").stdout.splitlines()]
    assert {p["name"]: p["error"] for p in listed if p["name"] in ("modbus", "serial")} == \
        {"modbus": "", "serial": ""}
    t = terminal(n=6)  # the driver's default channel count
    r = _softctl("hw", "check", "--controller", "modbus", "--opt", "host=127.0.0.1",
                 "--opt", f"port={t.port}", "--settle", "0.1", "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["ok"] and rep["n_channels"] == 6
    np.testing.assert_allclose(rep["readback_pa"], rep["target_pa"], atol=100.0)  # 1 mbar
    assert t.words(range(6)) == [0] * 6                                          # vented at the end
    assert t.write_requests >= 3  # vent at open, the test pressure, the vents at the end
    t.stop()
    r = _softctl("hw", "check", "--controller", "modbus", "--opt", "host=127.0.0.1",
                 "--opt", f"port={t.port}", "--opt", "retries=1", "--opt", "backoff=0.01")
    assert r.returncode == 2 and r.stderr.startswith("softctl: error: modbus 127.0.0.1")
    assert len(r.stderr.strip().splitlines()) == 1


def test_safety_watchdog_vents_a_hung_terminal_on_a_second_connection(terminal):
    from softctl.hardware.safety import SLEW_RATE_RANGE, SafeController, SafetyConfig

    t = terminal()
    d = _driver(t, timeout=3.0, retries=0)
    safe = SafeController(d, SafetyConfig(watchdog=0.1, slew_rate=SLEW_RATE_RANGE[1]))
    safe.open()
    safe.write([1e4, 1e4, 1e4])
    t.slow_writes = 0.8  # the next write hangs far beyond the watchdog period
    with pytest.raises(HardwareError, match="second connection"):
        safe.write([2e4, 2e4, 2e4])
    assert safe.emergency_vents == 1 and d.side_vents == 1
    assert t.words([0, 1, 2]) == [0, 0, 0]
    safe.close()
    assert d._client is None


def test_cli_refuses_widening_the_rated_range_and_reserved_unit_ids(terminal):
    t = terminal(n=6)
    for opt, match in [("p_max=3.2e6", "softctl: error: modbus: p_max = 3.2e+06 Pa on channel 1 is outside "
                                       "the device's rated range"),
                       ("unit=0", "softctl: error: modbus: option unit=0 is not allowed")]:
        r = _softctl("hw", "check", "--controller", "modbus", "--opt", "host=127.0.0.1",
                     "--opt", f"port={t.port}", "--opt", opt)
        assert r.returncode == 2 and r.stderr.startswith(match), r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
    assert t.requests == {}          # nothing reached the terminal
