"""A PneuDrive board whose firmware counts kPa absolute (``SoftArm.cpp`` 1120e5e) reads about
-91 kPa gauge at atmosphere through a driver that expects hPa absolute: inside the plausibility
window, so only the vented reading at open can tell. The emulated board (``_pneudrive_peer``) is
told to report kPa, or to hold its pressure whatever it is commanded."""
from __future__ import annotations

import numpy as np
import pytest

from _pneudrive_peer import BEL, SEG, SEN, PneuDrivePeer
from softctl.errors import HardwareError
from softctl.hardware.pneudrive import PneuDrive


class KpaFirmware(PneuDrivePeer):
    """The same board, its pressure field in kPa absolute instead of hPa absolute."""

    def _sensor_frame(self):
        out = bytearray()
        for s in range(SEG):
            for b in range(BEL):
                out += SEN.pack(int(round((self.pressure[s, b] + self.ambient) / 1000.0)), 0, 0, 0, 0, 0)
        return bytes(out) + bytes(10)


class StuckValves(PneuDrivePeer):
    """A board whose valves ignore the commands: the bellows hold 150 kPa."""

    def transfer(self, data):
        reply = super().transfer(data)
        self.pressure[:] = 150e3
        self._reply = self._sensor_frame()
        return reply


def test_a_kpa_absolute_firmware_fails_open_naming_the_reading_and_the_range():
    board = KpaFirmware()
    d = PneuDrive(transport=board, open_settle=0.2)
    with pytest.raises(HardwareError, match=r"channel 1 \(segment 0, bellows 0\) reads -91\.\d kPa gauge after "
                                            r"0\.2\d* s of 0 hPa commands; a vented board reads -50 \.\. 50 kPa "
                                            r"gauge .*kPa-absolute firmware") as ei:
        d.open()
    assert "\n" not in str(ei.value)
    assert not board.is_open                          # the link is closed again
    assert all((c[0] == 0).all() for c in board.commands)      # nothing but zeros was ever sent


def test_valves_that_do_not_vent_fail_open():
    board = StuckValves()
    board.pressure[:] = 150e3
    board._reply = board._sensor_frame()
    with pytest.raises(HardwareError, match=r"reads 150\.0 kPa gauge .*: the valves did not vent"):
        PneuDrive(transport=board, open_settle=0.1).open()


def test_an_arm_left_under_vacuum_vents_within_open_settle_and_opens():
    board = PneuDrivePeer()
    board.pressure[0] = -91e3                          # what a crashed run can leave behind
    board._reply = board._sensor_frame()
    d = PneuDrive(transport=board)
    d.open()
    assert np.all(np.abs(d.read()) < 50e3) and board.transfers > 2
    d.close()
