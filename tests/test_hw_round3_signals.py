"""Stop signals while a Modbus driver connects, retries, polls or blocks in a read.

The run loop defers a stop request to the end of the step (:func:`softctl.stopping.deferred`),
and it opens the plant inside that: a driver that keeps retrying or polling then holds the
stop for its whole budget (the VTEM start-up polls up to 20 s). Peers are real sockets on
127.0.0.1: the VTEM emulator and a raw Modbus TCP peer whose timing the test controls.
"""
from __future__ import annotations

import logging
import os
import signal
import socket
import struct
import threading
import time

import pytest

from _modbus_peer import VtemEmulator, started
from softctl import stopping
from softctl.errors import HardwareError
from softctl.hardware.modbus import ModbusController
from softctl.hardware.vtem import VtemController

pytest.importorskip("pymodbus")


class RawPeer:
    """A Modbus TCP peer on a socket of its own: function 3/4 and 16 on a register dict.

    ``silent``: requests are read and never answered (a hung terminal); ``read_delay``: the
    reply to a read goes out this many seconds late. ``log``: (function, address, payload).
    """

    def __init__(self):
        self.srv = socket.socket()
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(8)
        self.port = self.srv.getsockname()[1]
        self.regs: dict[int, int] = {}
        self.log: list[tuple] = []
        self.silent = False
        self.read_delay = 0.0
        self.read_arrived = threading.Event()
        self._conns: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        while True:
            try:
                c, _ = self.srv.accept()
            except OSError:
                return
            self._conns.append(c)
            threading.Thread(target=self._serve, args=(c,), daemon=True).start()

    @staticmethod
    def _recv(c, n):
        b = b""
        while len(b) < n:
            x = c.recv(n - len(b))
            if not x:
                raise ConnectionError("peer closed")
            b += x
        return b

    def _serve(self, c):
        try:
            while True:
                tid, _, length, unit = struct.unpack(">HHHB", self._recv(c, 7))
                pdu = self._recv(c, length - 1)
                fc = pdu[0]
                if fc in (3, 4):
                    addr, cnt = struct.unpack(">HH", pdu[1:5])
                    self.log.append((fc, addr, cnt))
                    self.read_arrived.set()
                    body = bytes([fc, 2 * cnt]) + b"".join(
                        struct.pack(">H", self.regs.get(addr + i, 0)) for i in range(cnt))
                    delay = self.read_delay
                elif fc == 16:
                    addr, cnt, _ = struct.unpack(">HHB", pdu[1:6])
                    values = list(struct.unpack(f">{cnt}H", pdu[6:6 + 2 * cnt]))
                    self.log.append((fc, addr, values))
                    if not self.silent:
                        for i, v in enumerate(values):
                            self.regs[addr + i] = v
                    body = bytes([fc]) + struct.pack(">HH", addr, cnt)
                    delay = 0.0
                else:
                    body, delay = bytes([fc | 0x80, 1]), 0.0
                if self.silent:
                    continue
                if delay:
                    time.sleep(delay)
                c.sendall(struct.pack(">HHHB", tid, 0, len(body) + 1, unit) + body)
        except OSError:
            pass

    def close(self):
        self.srv.close()
        for c in self._conns:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            c.close()


@pytest.fixture
def peer():
    p = RawPeer()
    yield p
    p.close()


@pytest.fixture
def deferring():
    """The run loop's signal handling in this (main) thread: stop requests are recorded."""
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    undo = stopping.install()
    stopping.take_pending()
    try:
        with stopping.deferred():
            yield
    finally:
        stopping.take_pending()
        undo()


def _sigterm_in(seconds: float) -> threading.Timer:
    t = threading.Timer(seconds, os.kill, (os.getpid(), signal.SIGTERM))
    t.start()
    return t


def test_sigterm_during_a_vtem_start_up_that_waits_ends_it_at_once_and_ends_the_app(deferring):
    with started(VtemEmulator) as make:
        e = make()
        e.stuck_not_ready.add(1)                       # slot 1 never gets ready: open polls on
        d = VtemController(host="127.0.0.1", port=e.port, slots="0-2", timeout=0.3, retries=1,
                           backoff=0.01, start_timeout=6.0, poll_interval=0.005)
        timer = _sigterm_in(0.3)
        t0 = time.monotonic()
        with pytest.raises(stopping.Interrupted, match="SIGTERM during the vtem open") as ei:
            d.open()
        took = time.monotonic() - t0
        timer.join()
        assert ei.value.exit_status == 143
        assert took < 2.0, took                        # not the 6 s start-up budget
        assert not d.running and d._client is None
        # what a failed start-up sends: every used slot ends its app with its set-points at 0
        assert {(s, m) for s, m, _ in e.commands[-3:]} == {(0, 61), (1, 61), (2, 61)}
        assert all(e.setpoints_mbar(s) == [0, 0] for s in range(3))


def test_sigterm_while_open_retries_a_hung_terminal_stops_the_retries(peer, deferring):
    peer.silent = True
    d = ModbusController(host="127.0.0.1", port=peer.port, n_channels=3, timeout=0.1, retries=30,
                         backoff=0.05, backoff_max=0.05)
    timer = _sigterm_in(0.3)
    t0 = time.monotonic()
    with pytest.raises(stopping.Interrupted, match="SIGTERM during the modbus open"):
        d.open()
    took = time.monotonic() - t0
    timer.join()
    assert took < 1.5, took                            # the budget is 31 tries: about 4.6 s
    assert d._client is None and d.last_fault.error == "stop requested"
    assert stopping.pending() == signal.SIGTERM        # still there for the loop to act on


def test_a_pending_stop_never_cuts_a_vent_short(peer, deferring):
    d = ModbusController(host="127.0.0.1", port=peer.port, n_channels=3, timeout=0.1, retries=3,
                         backoff=0.01)
    d.open()
    d.write([1e4, 1e4, 1e4])
    peer.silent = True
    os.kill(os.getpid(), signal.SIGTERM)               # recorded: the loop is deferring
    assert stopping.pending() == signal.SIGTERM
    with pytest.raises(HardwareError, match="vent failed after 4 attempt"):
        d.vent()                                       # every try made, none skipped
    assert sum(1 for fc, *_ in peer.log if fc == 16) == 1 + 4


def test_ctrl_c_inside_a_blocking_read_leaves_no_late_reply_for_the_vent(peer):
    # Python's own SIGINT handler (a script, no softctl handlers): KeyboardInterrupt is raised
    # inside the client's blocking read; the read's reply arrives later. The vent that follows
    # (a context manager's exit) must not take it for its own reply (pymodbus drops a reply
    # whose transaction id is not the one it waits for)
    d = ModbusController(host="127.0.0.1", port=peer.port, n_channels=3, timeout=1.0, retries=0)
    d.open()
    d.write([1e4, 1e4, 1e4])
    peer.read_delay = 0.3
    peer.read_arrived.clear()
    timer = threading.Timer(0.1, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    with pytest.raises(KeyboardInterrupt):
        d.read()
    timer.join()
    time.sleep(0.3)                                    # the late reply is on its way now
    d.vent()                                           # retries=0: one try, it must go through
    assert [peer.regs.get(i) for i in range(3)] == [0, 0, 0]
    assert d.last_fault is None
    d.close()
