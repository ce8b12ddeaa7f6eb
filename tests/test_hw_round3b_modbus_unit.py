"""The generic ``modbus`` driver's ``pressure_unit``: what one register count is (mbar by default,
kPa, Pa), applied to set-points and readings, checked against a pymodbus server on 127.0.0.1 that
records the registers it receives and answers with readings in its own unit."""
from __future__ import annotations

import numpy as np
import pytest

from _cli import opts, run
from _modbus_peer import ModbusPeer, started, to_int16
from softctl.errors import ParameterError
from softctl.hardware.modbus import ModbusController

pytest.importorskip("pymodbus")

OUT, IN, N = 0, 100, 3


class UnitBoard(ModbusPeer):
    """Set-points at holding 0..2, measurements at input 100..102, both int16 counts of
    ``pa_per_count`` Pa; the measured pressure is the last set-point (an ideal regulator).
    ``received``: every set-point write, as signed counts."""

    def __init__(self, pa_per_count):
        super().__init__()
        self.pa_per_count = pa_per_count
        self.counts = [0] * N
        self.received: list[list[int]] = []

    def simdata(self):
        from pymodbus.simulator import DataType, SimData

        bits = [SimData(0, count=16, datatype=DataType.BITS)]
        return (bits, bits, [SimData(OUT, count=N, values=0, datatype=DataType.REGISTERS)],
                [SimData(IN, count=N, values=0, datatype=DataType.REGISTERS)])

    def on_request(self, fc, start, address, count, regs, values):
        if values is not None:
            self.received.append([to_int16(v) for v in values])
            self.counts[address - OUT:address - OUT + len(values)] = [to_int16(v) for v in values]
            return None
        for a in range(address, address + count):
            if IN <= a < IN + N:
                regs[a - start] = self.counts[a - IN] & 0xFFFF
        return None

    def pressures(self):
        return [c * self.pa_per_count for c in self.counts]


def _driver(port, **kw):
    return ModbusController(host="127.0.0.1", port=port, n_channels=N, output_start=OUT, input_start=IN,
                            timeout=0.5, retries=0, **kw)


@pytest.mark.parametrize("unit, scale", [("kPa", 1e3), ("kpa", 1e3), ("mbar", 100.0), ("Pa", 1.0)])
def test_set_points_and_readings_are_scaled_by_the_register_unit(unit, scale):
    p = np.array([10e3, -20e3, 30e3])
    with started(UnitBoard) as make:
        board = make(pa_per_count=scale)
        d = _driver(board.port, pressure_unit=unit, **({"p_min": -30e3, "p_max": 32e3} if scale == 1 else {}))
        d.open()
        d.write(p)
        assert board.received[-1] == [int(v) for v in p / scale]       # e.g. kPa: [10, -20, 30]
        np.testing.assert_allclose(d.read(), p)
        d.vent()
        assert board.received[-1] == [0, 0, 0]
        d.close()


def test_the_default_is_mbar():
    with started(UnitBoard) as make:
        board = make(pa_per_count=100.0)
        d = _driver(board.port)
        d.open()
        d.write([15e3, 0.0, 150e3])
        assert d.pressure_unit == "mbar" and board.received[-1] == [150, 0, 1500]
        d.close()


@pytest.mark.parametrize("value", ["bar", "psi", "", "KPA2"])
def test_a_unit_that_is_not_allowed_is_named_with_the_allowed_ones(value):
    with pytest.raises(ParameterError, match=rf"pressure_unit={value!r} is not allowed.*allowed: mbar, kPa, Pa$"):
        _driver(1502, pressure_unit=value)


def test_pascal_counts_need_limits_that_int16_can_hold():
    with pytest.raises(ParameterError, match=r"p_min = -100000 Pa \(channel 1\) is not representable with "
                                             r"pressure_unit=Pa \(int16: -32768 \.\. 32767 Pa\)"):
        _driver(1502, pressure_unit="Pa")
    with pytest.raises(ParameterError, match=r"p_max = 700000 Pa \(channel 1\) is not representable"):
        _driver(1502, pressure_unit="Pa", p_min=-30e3)


def test_vtem_and_mpa_keep_their_vendor_unit():
    from softctl.hardware.mpa import MpaController
    from softctl.hardware.vtem import VtemController

    for cls in (VtemController, MpaController):
        with pytest.raises(ParameterError, match="unknown option 'pressure_unit'"):
            cls(host="127.0.0.1", pressure_unit="kPa")


def test_hw_check_on_a_kpa_board(capsys):
    with started(UnitBoard) as make:
        board = make(pa_per_count=1e3)
        code, out, err = run(capsys, "hw", "check", "--controller", "modbus", "--settle", "0.1",
                             *opts({"host": "127.0.0.1", "port": board.port, "n_channels": N,
                                    "output_start": OUT, "input_start": IN, "pressure_unit": "kPa",
                                    "p_max": 200e3}))
        assert code == 0, err
        # the test pressure (10 kPa) reached the board as 10 counts of kPa, not 100
        assert [10, 10, 10] in board.received and board.received[-1] == [0, 0, 0]
