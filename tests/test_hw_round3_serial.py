"""The serial driver against boards whose firmware gets its replies wrong, on a pseudo-terminal.

The boards are the reference :class:`~softctl.hardware.serial_protocol.BoardEmulator` with one
behaviour changed each, the way a firmware bug would change it.
"""
from __future__ import annotations

import pytest

from softctl.errors import HardwareError
from softctl.hardware import serial_protocol as sp
from softctl.hardware.serialboard import SerialBoard
from test_hw_serial import board_on_pty  # noqa: F401 - the fixture

pytest.importorskip("serial")


class OwnHeartbeat(sp.BoardEmulator):
    """A board that ignores the heartbeat timeout HELLO asks for and runs its own (``own`` s; 0: none)."""

    def __init__(self, port, own, **kw):
        super().__init__(port, **kw)
        self.own = own

    def _execute(self, f, now):
        reply = super()._execute(f, now)
        if f.type == sp.MsgType.HELLO and reply[0] == sp.MsgType.INFO:
            self.timeout = self.own if self.own else float("inf")
            info = sp.BoardInfo.decode(reply[1])
            reply = (sp.MsgType.INFO, sp.BoardInfo(info.version, info.n_channels, self.own,
                                                   info.p_min, info.p_max).encode())
        return reply


class AcksTheWrongType(sp.BoardEmulator):
    """A board whose VENT handler is missing: it answers VENT with the ACK of its last SETPOINT."""

    def _execute(self, f, now):
        if f.type == sp.MsgType.VENT:
            self.requests["VENT"] = self.requests.get("VENT", 0) + 1
            return self._ack(sp.MsgType.SETPOINT)    # set-points left as they were
        return super()._execute(f, now)




@pytest.mark.parametrize("own", [2.0, 0.0])
def test_a_board_whose_heartbeat_watchdog_is_longer_than_asked_or_off_is_refused_at_open(board_on_pty, own):
    emu, path = board_on_pty(OwnHeartbeat, own=own)
    b = SerialBoard(port=path, n_channels=3, timeout=0.1, heartbeat_timeout=0.25)
    with pytest.raises(HardwareError, match=r"heartbeat watchdog at .* not within the 250 ms"):
        b.open()
    assert b._serial is None                          # the port is closed again


def test_a_board_that_shortens_the_heartbeat_is_accepted(board_on_pty):
    emu, path = board_on_pty(OwnHeartbeat, own=0.1)
    b = SerialBoard(port=path, n_channels=3, timeout=0.1, heartbeat_timeout=0.25)
    b.open()
    assert b.info.heartbeat_timeout == 0.1
    b.close()


def test_a_vent_answered_by_the_ack_of_another_request_is_not_taken_for_a_vent(board_on_pty):
    emu, path = board_on_pty(AcksTheWrongType)
    b = SerialBoard(port=path, n_channels=3, timeout=0.1)
    b.open()
    try:
        b.write([50e3, 50e3, 50e3])
        with pytest.raises(HardwareError, match="VENT on .* answered by an ACK of SETPOINT"):
            b.vent()
        assert emu.setpoints.tolist() == [50e3] * 3   # what the error is about: still pressurised
        assert emu.requests["VENT"] == 1
    finally:
        b.close()
