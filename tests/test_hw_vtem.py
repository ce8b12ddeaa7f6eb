"""The ``vtem`` driver against an emulated Festo VTEM (pymodbus server on 127.0.0.1).

The emulator (``tests/_modbus_peer.py``) is written from the public sources, not from
the driver: ``tud-cor-sr/ros2-vtem-control`` ``VtemControl.cpp`` for the process image,
Festo's VTEM function description (Tab. 41-46) for the command/status words and the
valve-state machine.
"""
from __future__ import annotations

import json
import logging
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from softctl.errors import HardwareError, LimitError, ParameterError
from softctl.hardware import PressureController
from softctl.hardware.vtem import VtemController, actual_register, parse_slots, setpoint_register

from _modbus_peer import FAILURE, NOT_READY, READY, RUNNING, VtemEmulator, started

pytest.importorskip("pymodbus")
logging.getLogger("pymodbus").setLevel(logging.CRITICAL)

FAST = {"timeout": 0.3, "retries": 1, "backoff": 0.01, "start_timeout": 2.0, "stop_timeout": 2.0,
        "exhaust_timeout": 0.5, "poll_interval": 0.002}


@pytest.fixture
def vtem():
    with started(VtemEmulator) as make:
        yield make


def _driver(e, **kw):
    return VtemController(host="127.0.0.1", port=e.port, unit=e.unit, **{**FAST, **kw})


def _settled_read(d, target, atol=100.0, within=2.0):
    """Read until the pressures are within ``atol`` of ``target`` (the first-order response), at most ``within`` s."""
    deadline = time.monotonic() + within
    while True:
        p = d.read()
        if np.all(np.abs(p - np.asarray(target)) <= atol) or time.monotonic() > deadline:
            return p


def _softctl(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "softctl.cli.main", *args], capture_output=True,
                          text=True, timeout=timeout)


# -- the emulator follows the source, driven the way VtemControl.cpp drives it ---------------------

def test_the_emulator_runs_the_sequence_of_the_reference_implementation(vtem):
    """Single-register writes (function 6) and reads (function 3) at the addresses of
    VtemControl.cpp: acknowledge (62, app control 1), start (3, app control 3), poll for
    mode 3 / state 2, set-point 450 mbar on valve 0, end (61, 0), poll for 61 / state 1."""
    from pymodbus.client import ModbusTcpClient

    e = vtem()
    c = ModbusTcpClient("127.0.0.1", port=e.port, timeout=1)
    assert c.connect()
    slot = 2
    cmd_addr, status_addr = 40001 + 2 + 3 * slot, 45392 + 3 + 3 * slot

    def status():
        w = c.read_holding_registers(status_addr, count=1, device_id=1).registers[0]
        return w & 0x3F, (w >> 6) & 0x3

    assert status() == (61, NOT_READY)                          # slots boot not ready
    c.write_register(cmd_addr + 1, 450, device_id=1)            # ignored: the app does not run
    c.write_register(cmd_addr, (3 << 6) | 3, device_id=1)       # start from not ready: refused
    assert [status() for _ in range(4)][-1] == (61, NOT_READY)
    c.write_register(cmd_addr, (1 << 6) | 62, device_id=1)      # acknowledge errors
    assert [status() for _ in range(4)][-1] == (61, READY)      # the echo of 62 is 61 (Tab. 45)
    c.write_register(cmd_addr, (3 << 6) | 3, device_id=1)
    assert [status() for _ in range(4)][-1] == (3, RUNNING)
    assert e.early == [(slot, 0, 450)]                          # the write before running was seen
    c.write_register(cmd_addr + 1, 450, device_id=1)
    first = c.read_holding_registers(status_addr + 1, count=1, device_id=1).registers[0]
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        p = c.read_holding_registers(status_addr + 1, count=1, device_id=1).registers[0]
        if abs(p - 450) <= 1:
            break
    assert first < 450 and abs(p - 450) <= 1                    # mbar, first-order response
    c.write_register(cmd_addr, 61, device_id=1)
    assert [status() for _ in range(4)][-1] == (61, READY)
    c.close()


# -- register map and conversions ------------------------------------------------------------------

def test_register_map_is_the_sources():
    # VtemControl.cpp: address_output_start + cpx_output_offset + 3*slot + 1 + valve (40001, 2),
    # address_input_start + cpx_input_offset + 3*slot + 1 + valve (45392, 3)
    assert setpoint_register(0, (0,)) == 40004 and setpoint_register(1, (0,)) == 40005
    assert setpoint_register(0, (7,)) == 40001 + 2 + 21 + 1
    assert actual_register(1, (0,)) == 45397 and actual_register(3, (0, 5)) == 45392 + 3 + 15 + 2
    assert parse_slots("0-2") == (0, 1, 2) and parse_slots("1,5") == (1, 5)
    assert parse_slots(None) == tuple(range(8)) and parse_slots("all") == tuple(range(8))
    # channel 2k is the k-th slot listed: a list out of order would be re-sorted under the user's
    # feet (channel 0 on slot 1 where "5,1" asks for slot 5), so it is refused
    for bad, match in [("8", "0..7"), ("1,1", "twice"), ("x", "give numbers 0..7"), ("1.5", "give numbers"),
                       ("5,1", r"slots='5,1' is not in increasing order.*\(1,5\).*channel_map=")]:
        with pytest.raises(ParameterError, match=match):
            parse_slots(bad)


def test_options_rated_range_and_unit_ids():
    d = VtemController(host="10.0.0.2")
    assert isinstance(d, PressureController)
    assert d.n_channels == 16 and d.unit == 1 and d.port == 502
    np.testing.assert_array_equal(d.limits[0], [-90e3] * 16)     # MA03: -0.9 .. +7 bar
    np.testing.assert_array_equal(d.limits[1], [700e3] * 16)
    d = VtemController(host="10.0.0.2", slots="0,1,2", p_max="150e3")
    assert d.n_channels == 6 and d.limits[1].tolist() == [150e3] * 6
    for kw, match in [({"p_max": "7.5e5"}, "rated range"), ({"p_min": "-1e5"}, "rated range"),
                      ({"unit": 0}, "broadcast"), ({"unit": 255}, "reserved"), ({"unit": 248}, "reserved"),
                      ({"slot": 1}, "unknown option 'slot'"), ({"start_timeout": -1}, "start_timeout")]:
        with pytest.raises(ParameterError, match=match):
            VtemController(host="10.0.0.2", **kw)


# -- start-up: nothing non-zero before the app runs ------------------------------------------------

def test_start_up_acknowledges_then_starts_and_no_setpoint_reaches_a_slot_before_it_runs(vtem):
    e = vtem(delay_reads=3)
    d = _driver(e, slots="1,3,4")
    with pytest.raises(HardwareError, match="before open"):
        d.write([1e3] * 6)
    assert e.write_requests == 0
    d.open()
    assert d.running and all(e.slots[s].state == RUNNING and e.slots[s].mode == 3 for s in (1, 3, 4))
    assert all(e.slots[s].state == NOT_READY for s in (0, 2, 5, 6, 7))   # unused slots untouched
    used = [(s, m, c) for s, m, c in e.commands]
    assert {s for s, _, _ in used} == {1, 3, 4}
    for s in (1, 3, 4):
        seq = [(m, c) for slot, m, c in used if slot == s]
        first_start = seq.index((3, 3))
        assert seq[0] == (62, 1) and all(x == (62, 1) for x in seq[:first_start])
    d.write([10e3, -20e3, 30e3, 40e3, 50e3, 60e3])
    assert e.setpoints_mbar(1) == [100, -200] and e.setpoints_mbar(3) == [300, 400]
    assert e.setpoints_mbar(4) == [500, 600]
    assert e.early == []                       # no non-zero set-point reached a slot before it ran
    before = [(s, v, mbar) for s, v, mbar, state in e.setpoint_log if state != RUNNING]
    assert before and all(mbar == 0 for _, _, mbar in before)      # zeroed before the app started
    assert e.stray == []                                             # nothing outside the slots' words
    d.close()


def test_a_slot_that_never_gets_ready_fails_the_start_up_and_nothing_non_zero_is_sent(vtem):
    e = vtem()
    e.stuck_not_ready.add(1)
    d = _driver(e, slots="0,1", start_timeout=0.2)
    with pytest.raises(HardwareError, match=r"slot 1 did not reach ready.*not ready"):
        d.open()
    assert not d.running and d.last_fault.operation == "open" and d.last_fault.attempts == 1
    with pytest.raises(HardwareError, match="before open"):
        d.write([1e3, 0, 0, 0])
    assert e.early == [] and all(mbar == 0 for *_, mbar, _ in e.setpoint_log)
    assert e.commands[-1][1] == 61                      # the half-started app was ended


def test_a_slot_in_failure_at_start_up_is_named(vtem):
    e = vtem()
    e.fail(2, app_state=0x2A)
    d = _driver(e, slots="2")
    with pytest.raises(HardwareError, match=r"slot 2 reports failure \(valve state 3, app state 0x2a\)"):
        d.open()


def test_write_refused_and_not_sent_while_the_app_is_not_running(vtem):
    e = vtem()
    d = _driver(e, slots="0")
    d.open()
    d.running = False        # as after the app stopped
    before = e.write_requests
    with pytest.raises(HardwareError, match="not sent"):
        d.write([5e3, 0.0])
    d.vent()                 # zeros are allowed at any time
    assert e.write_requests == before + 1 and e.early == []
    d.running = True
    d.close()


# -- running: round trip, status faults --------------------------------------------------------------

def test_set_points_in_mbar_signed_and_read_back_after_the_first_order_response(vtem):
    e = vtem(tau=0.01)
    with _driver(e, slots="0,1") as d:
        d.write([12340.0, -50e3, 150e3, 0.0])           # 123.4 mbar rounds to 123
        assert e.setpoints_mbar(0) == [123, -500] and e.setpoints_mbar(1) == [1500, 0]
        assert e.slots[0].setpoints[1] == 0x10000 - 500   # two's complement on the wire
        p = _settled_read(d, [12300.0, -50e3, 150e3, 0.0])
        np.testing.assert_allclose(p, [12300.0, -50e3, 150e3, 0.0], atol=100.0)
        with pytest.raises(LimitError):
            d.write([8e5, 0, 0, 0])
    assert all(e.slots[s].mode == 61 and e.slots[s].state == READY for s in (0, 1))


@pytest.mark.parametrize("fault", ["failure", "ended"])
def test_a_slot_that_fails_or_leaves_the_app_is_a_fault_that_vents(vtem, fault):
    e = vtem()
    d = _driver(e, slots="0,1")
    d.open()
    d.write([20e3, 20e3, 20e3, 20e3])
    if fault == "failure":
        e.fail(1)
        match = r"slot 1 reports failure.*tried to vent: done"
    else:
        e.end_externally(0)
        match = r"slot 0 left Motion App 03 \(valve mode 61, state ready\).*tried to vent: done"
    with pytest.raises(HardwareError, match=match):
        d.read()
    assert e.setpoints_mbar(0) == [0, 0] and e.setpoints_mbar(1) == [0, 0]
    assert d.last_fault.vent_ok
    d.close()                                   # the shut-down still ends the app where it runs
    assert all(e.slots[s].mode == 61 or e.slots[s].state == FAILURE for s in (0, 1))
    assert not d.running and d._client is None


def test_safety_layer_vents_on_a_failure_state(vtem):
    from softctl.hardware.plant import HardwarePlant
    from softctl.hardware.safety import SLEW_RATE_RANGE, SafetyConfig

    e = vtem()
    plant = HardwarePlant(_driver(e, slots="0"), rate=100,
                          safety=SafetyConfig(slew_rate=SLEW_RATE_RANGE[1]))
    with pytest.raises(HardwareError, match="failure"):
        with plant:
            plant.make_step(np.array([30e3, 30e3]))
            e.fail(0)
            plant.make_step(np.array([30e3, 30e3]))
    assert e.setpoints_mbar(0) == [0, 0] and not plant.safe.is_open


# -- shut-down ------------------------------------------------------------------------------------

def test_close_vents_while_running_waits_for_the_pressure_then_ends_the_app(vtem):
    e = vtem(tau=0.02)
    d = _driver(e, slots="0")
    d.open()
    d.write([40e3, 40e3])
    _settled_read(d, [40e3, 40e3])
    n_log = len(e.setpoint_log)
    d.close()
    tail = e.setpoint_log[n_log:]
    assert tail and all(mbar == 0 for _, _, mbar, _ in tail)
    zero_while_running = [state for _, _, _, state in tail]
    assert zero_while_running[0] == RUNNING                         # vented while the app still ran
    assert d.residual <= d.exhaust_tolerance                         # waited for the pressure to fall
    assert e.commands[-1][1:] == (61, 0)
    assert (e.slots[0].mode, e.slots[0].state) == (61, READY)
    assert not d.running and d._client is None


# -- the CLI: hw check and track on the emulator --------------------------------------------------

def test_cli_hw_check_writes_10_kpa_as_100_mbar_and_ends_vented_with_the_app_ended(vtem):
    listed = {p["name"]: p for p in map(json.loads, _softctl("hw", "list", "--json").stdout.splitlines())}
    for name in ("vtem", "mpa", "pneudrive", "pneudrive-length", "pneudrive-imu"):
        assert listed[name]["error"] == "" and listed[name]["summary"]
    e = vtem(tau=0.01)
    r = _softctl("hw", "check", "--controller", "vtem", "--opt", "host=127.0.0.1",
                 "--opt", f"port={e.port}", "--opt", "poll_interval=0.002", "--settle", "0.2", "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["ok"] and rep["n_channels"] == 16
    np.testing.assert_allclose(rep["target_pa"], [10e3] * 16)
    written = {(s, v): mbar for s, v, mbar, _ in e.setpoint_log if mbar}
    assert set(written.values()) == {100} and len(written) == 16       # 10 kPa as 100 mbar, every valve
    assert e.early == []
    assert all(e.setpoints_mbar(s) == [0, 0] for s in range(8))         # vented ...
    assert all((sl.mode, sl.state) == (61, READY) for sl in e.slots)    # ... and the app ended
    assert max(abs(p) for sl in e.slots for p in sl.pressure) < 2e3


def test_cli_hw_check_refuses_a_reserved_unit_id_before_connecting(vtem):
    e = vtem()
    r = _softctl("hw", "check", "--controller", "vtem", "--opt", "host=127.0.0.1",
                 "--opt", f"port={e.port}", "--opt", "unit=255")
    assert r.returncode == 2 and r.stderr.startswith("softctl: error: vtem: option unit=255")
    assert len(r.stderr.strip().splitlines()) == 1 and e.requests == {}


def test_cli_track_extensa_on_three_slots(vtem, tmp_path):
    from softctl.loop import read_log

    e = vtem(tau=0.02)
    log = tmp_path / "run.csv"
    r = _softctl("track", "extensa", "--controller", "vtem", "--opt", "host=127.0.0.1",
                 "--opt", f"port={e.port}", "--opt", "slots=0-2", "--opt", "poll_interval=0.002",
                 "--duration", "0.4", "--rate", "50", "--horizon", "5", "--log", str(log), "--json")
    assert r.returncode == 0, r.stderr
    rows = read_log(log)
    sent = np.stack([rows[f"sent_{i + 1}"] for i in range(6)], axis=1)
    assert len(rows["step"]) == 20 and np.all(np.isfinite(sent))
    lo, hi = -90e3, 700e3
    assert np.all((sent >= lo) & (sent <= hi)) and np.any(sent != 0)
    # what the terminal received is what the log says was sent, in mbar
    last = [mbar for s in range(3) for mbar in e.setpoints_mbar(s)]
    assert last == [0] * 6 and e.early == []
    got = {(s, v) for s, v, mbar, state in e.setpoint_log if mbar and state == RUNNING}
    assert got == {(s, v) for s in range(3) for v in range(2)}
    assert all((e.slots[s].mode, e.slots[s].state) == (61, READY) for s in range(3))
    assert all(e.slots[s].state == NOT_READY for s in range(3, 8))


# -- the Modbus driver's fault tests, on the vtem driver -----------------------------------------

def test_wrong_unit_id_fails_at_open_without_retries(vtem):
    e = vtem(unit=3)
    d = VtemController(host="127.0.0.1", port=e.port, unit=4, slots="0", **{**FAST, "retries": 3})
    with pytest.raises(HardwareError, match="exception"):
        d.open()
    assert d.last_fault.attempts == 1 and d.last_fault.operation == "open"


def test_server_dies_bounded_retries_then_vent_attempt_and_error(vtem):
    e = vtem()
    d = _driver(e, slots="0", retries=3, backoff=0.01, backoff_max=0.03)
    sleeps = []
    d._sleep = sleeps.append
    d.open()
    d.write([10e3, 10e3])
    e.stop()
    with pytest.raises(HardwareError, match=r"write failed after 4 attempt.*tried to vent: failed"):
        d.write([20e3, 20e3])
    assert sleeps == [0.01, 0.02, 0.03]
    f = d.last_fault
    assert (f.operation, f.attempts, f.vent_attempted, f.vent_ok) == ("write", 4, True, False)
    with pytest.raises(HardwareError, match="read failed after 4"):
        d.read()
    with pytest.raises(HardwareError, match="close failed"):
        d.close()
    assert d._client is None and not d.running


def test_reconnects_after_a_brief_server_restart(vtem):
    e = vtem()
    d = _driver(e, slots="0", retries=4)
    d.open()
    d.write([10e3, 10e3])
    e.stop()
    calls = []

    def sleep_and_restart(s):
        if len(calls) == 1:
            e.start()            # the terminal is back (still running the app) before the 2nd retry
        calls.append(s)

    d._sleep = sleep_and_restart
    d.write([30e3, -30e3])
    # the write that reconnected sends 0 Pa, not the command: the terminal's state after the outage
    # is unknown (the safety layer then ramps up from 0); the next write goes out as given
    assert e.setpoints_mbar(0) == [0, 0] and d.reconnects == 1
    d.write([30e3, -30e3])
    assert e.setpoints_mbar(0) == [300, -300] and d.reconnects == 1
    d.close()


def test_vent_from_another_thread_during_a_hung_write_goes_out_at_once(vtem):
    e = vtem()
    d = _driver(e, slots="0", timeout=2.0, retries=0)
    d.open()
    d.write([10e3, 10e3])
    e.slow_writes = 0.4
    errors = []

    def write():
        try:
            d.write([50e3, 50e3])
        except HardwareError as err:
            errors.append(err)

    th = threading.Thread(target=write)
    th.start()
    assert e.write_started.wait(2.0)
    d.vent()
    assert d.side_vents == 1 and th.is_alive()
    th.join(5.0)
    assert len(errors) == 1 and "second connection" in str(errors[0])
    assert e.setpoints_mbar(0) == [0, 0]       # the late set-points were vented again
    e.slow_writes = 0.0
    d.close()


def test_context_manager_vents_and_ends_the_app_on_exception(vtem):
    e = vtem()
    with pytest.raises(KeyError):
        with _driver(e, slots="0,1") as d:
            d.write([9e3] * 4)
            raise KeyError("in the loop")
    assert e.setpoints_mbar(0) == [0, 0] and e.setpoints_mbar(1) == [0, 0]
    assert (e.slots[0].mode, e.slots[0].state) == (61, READY)
    with pytest.raises(HardwareError, match="before open"):
        d.write([0.0] * 4)


def test_a_peer_that_never_answers_times_out_within_the_retry_budget():
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(4)
        d = VtemController(host="127.0.0.1", port=srv.getsockname()[1], slots="0",
                           timeout=0.05, retries=1, backoff=0.0)
        with pytest.raises(HardwareError, match="open failed after 2 attempt"):
            d.open()
        assert d.last_fault.attempts == 2 and not d.last_fault.vent_attempted


def test_importing_the_new_drivers_imports_neither_pymodbus_nor_spidev():
    code = ("import sys, softctl.hardware.vtem, softctl.hardware.mpa, softctl.hardware.pneudrive; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('pymodbus', 'spidev')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_failure_constant_matches_festo_table_46():
    from softctl.hardware import vtem as v

    assert (v.NOT_READY, v.READY, v.RUNNING, v.FAILURE) == (NOT_READY, READY, RUNNING, FAILURE) == (0, 1, 2, 3)
    assert v.command_word(3, 3) == 0xC3 and v.command_word(62, 1) == 0x7E and v.command_word(61) == 61
    assert v.decode_status((0x2A << 8) | (3 << 6) | 3) == (3, 3, 0x2A)
