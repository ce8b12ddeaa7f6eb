"""The serial protocol and the ``serial`` driver, against the reference BoardEmulator on a pty pair."""
from __future__ import annotations

import binascii
import os
import struct
import tty

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from softctl.errors import HardwareError, LimitError, ParameterError, ShapeError
from softctl.hardware import PressureController
from softctl.hardware import serial_protocol as sp
from softctl.hardware.serialboard import SerialBoard

pytest.importorskip("serial")


# -- CRC and framing (no I/O) -----------------------------------------------------------

def test_crc_check_value():
    # CRC-16/CCITT-FALSE catalogue check value and two more known values
    assert sp.crc16(b"123456789") == 0x29B1
    assert sp.crc16(b"") == 0xFFFF
    assert sp.crc16(b"A") == 0xB915


def _crc_bitwise(data: bytes) -> int:
    """CRC-16/CCITT-FALSE straight from its definition (poly 0x1021, init 0xFFFF, MSB first)."""
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


@settings(derandomize=True, max_examples=200)
@given(st.binary(max_size=200), st.integers(0, 200))
def test_crc_matches_the_definition_and_continues_over_pieces(data, cut):
    assert sp.crc16(data) == _crc_bitwise(data)
    assert sp.crc16(data[cut:], sp.crc16(data[:cut])) == sp.crc16(data)


def test_frame_layout_byte_by_byte():
    payload = struct.pack("<3i", 1000, -2000, 0)
    f = sp.encode_frame(7, sp.MsgType.SETPOINT, payload)
    assert f[:4] == bytes([0xA5, 12, 7, 0x02])
    assert f[4:16] == bytes.fromhex("e8030000" "30f8ffff" "00000000")
    assert len(f) == 12 + sp.OVERHEAD
    assert f[16:] == binascii.crc_hqx(f[1:16], 0xFFFF).to_bytes(2, "little")


def test_encode_rejects_bad_fields():
    with pytest.raises(LimitError, match="256"):
        sp.encode_frame(256, sp.MsgType.READ)
    with pytest.raises(LimitError, match="MAX_PAYLOAD"):
        sp.encode_frame(0, sp.MsgType.SETPOINT, bytes(sp.MAX_PAYLOAD + 1))
    with pytest.raises(LimitError, match="int32"):
        sp.encode_pressures([3e9])
    with pytest.raises(LimitError, match="finite"):
        sp.encode_pressures([np.nan])


_frames = st.lists(st.tuples(st.integers(0, 255), st.integers(0, 255),
                             st.binary(max_size=sp.MAX_PAYLOAD)), max_size=8)
_junk = st.binary(max_size=40).map(lambda b: b.replace(b"\xa5", b"\x5a"))


@settings(derandomize=True, max_examples=300)
@given(_frames, st.lists(_junk, min_size=9, max_size=9), st.integers(1, 64))
def test_decoder_recovers_every_frame_between_junk_and_any_chunking(frames, junk, chunk):
    stream = b"".join(junk[i] + sp.encode_frame(*f) for i, f in enumerate(frames)) + junk[-1]
    dec = sp.FrameDecoder()
    out = []
    for i in range(0, len(stream), chunk):
        out += dec.feed(stream[i:i + chunk])
    assert out == [sp.Frame(*f) for f in frames]
    assert dec.dropped_bytes == sum(len(j) for j in junk[:len(frames)]) + len(junk[-1])


def test_decoder_resyncs_after_false_start_and_damaged_frame():
    good1 = sp.encode_frame(1, sp.MsgType.READ)
    good2 = sp.encode_frame(2, sp.MsgType.SETPOINT, b"\xa5\xa5\xa5\xa5")  # SOF inside payload
    damaged = bytearray(sp.encode_frame(3, sp.MsgType.VENT, b"xyz"))
    damaged[5] ^= 0x01
    # false SOF whose LEN swallows the start of good1; oversized LEN; damaged frame
    stream = b"\xa5\x05\x09" + good1 + b"\xa5\xf0" + bytes(damaged) + good2
    dec = sp.FrameDecoder()
    out = dec.feed(stream)
    good = [x for x in out if isinstance(x, sp.Frame)]
    assert good == [sp.Frame(1, sp.MsgType.READ, b""), sp.Frame(2, sp.MsgType.SETPOINT, b"\xa5" * 4)]
    assert sp.BadFrame(3, sp.MsgType.VENT) in out  # the damaged frame is reported, by its seq
    # fed at once, the false start is complete too and fails its CRC; the oversized LEN goes at once
    assert dec.crc_errors >= 2 and dec.false_starts >= 1 and dec.pending == 0


# -- false starts (issue 10 item 8) ---------------------------------------------------------

_false_start = st.binary(max_size=3).map(lambda b: b"\xa5" + b)       # e.g. A5 80
_noise = st.lists(st.one_of(_junk, _false_start), max_size=4).map(b"".join)


def _replies(n_channels):
    lengths = sp.reply_lengths(n_channels)
    return st.lists(st.tuples(st.integers(0, 255), st.sampled_from(sorted(lengths)))
                    .flatmap(lambda f: st.tuples(st.just(f[0]), st.just(f[1]),
                                                 st.binary(min_size=lengths[f[1]][0],
                                                           max_size=lengths[f[1]][0]))),
                    max_size=6)


def _every_frame_when_its_last_byte_arrives(dec, frames, noise, chunk):
    """Feed noise + frame ... in chunks; after the chunk holding a frame's last byte, that
    frame (and all before it) must be out: no false start holds a good frame back. Returns
    every frame decoded, in order."""
    stream, ends = b"", []
    for f, junk in zip(frames, noise):
        stream += junk + sp.encode_frame(*f)
        ends.append(len(stream))
    stream += noise[-1]
    got = []
    for i in range(0, len(stream), chunk):
        got += [x for x in dec.feed(stream[i:i + chunk]) if isinstance(x, sp.Frame)]
        done = sum(e <= i + chunk for e in ends)
        assert got[:done] == [sp.Frame(*f) for f in frames[:done]], (i, got)
    return got


@settings(derandomize=True, max_examples=300)
@given(_replies(3), st.lists(_noise, min_size=7, max_size=7), st.integers(1, 24))
def test_host_decoder_with_false_starts_never_waits(frames, noise, chunk):
    dec = sp.FrameDecoder(accept=sp.reply_lengths(3))
    got = _every_frame_when_its_last_byte_arrives(dec, frames, noise, chunk)
    assert got == [sp.Frame(*f) for f in frames]


@settings(derandomize=True, max_examples=300)
@given(_frames, st.lists(_noise, min_size=9, max_size=9), st.integers(1, 64))
def test_any_decoder_with_false_starts_never_waits(frames, noise, chunk):
    got = _every_frame_when_its_last_byte_arrives(sp.FrameDecoder(), frames, noise, chunk)
    assert got == [sp.Frame(*f) for f in frames]


def test_a_flood_of_false_starts_costs_no_crc_and_no_buffer():
    """10000 times A5 80 (LEN 128): the old decoder waited 134 bytes on each and ran the CRC
    over it; now each is one header look-up, nothing is buffered, a good frame follows at once."""
    for board in (False, True):
        dec = sp.FrameDecoder(accept="requests" if board else sp.reply_lengths(6))
        flood = b"\xa5\x80" * 10000
        for i in range(0, len(flood), 7):
            assert dec.feed(flood[i:i + 7]) == []
            assert dec.pending <= 3
        assert dec.crc_errors == 0 and dec.false_starts == 9999     # the last one waits for its header
        ack = sp.encode_frame(9, sp.MsgType.ACK, sp.Ack(2, 1, 0).encode())
        hello = sp.encode_frame(9, sp.MsgType.HELLO, sp.encode_hello(0.25))
        frame = hello if board else ack
        out = dec.feed(frame)
        assert [x for x in out if isinstance(x, sp.Frame)] == sp.FrameDecoder().feed(frame)


def test_each_start_byte_is_checked_at_most_once():
    """A flood of start bytes with a plausible LEN (the board's decoder accepts any request):
    every candidate is CRC-checked once at most, never re-scanned."""
    dec = sp.FrameDecoder(accept="requests")
    n = 5000
    out = []
    for _ in range(n):
        out += dec.feed(b"\xa5\x05\x00\x01")          # LEN 5, HELLO
    assert dec.crc_errors + dec.false_starts <= n and dec.pending <= 4 * 3
    assert len(out) <= dec.crc_errors                    # one report per damaged region at most


# -- board logic with an explicit clock (no threads) ------------------------------------

def _reply(board, now, seq, t, payload=b""):
    items = sp.FrameDecoder().feed(board.handle(sp.encode_frame(seq, t, payload), now=now))
    assert len(items) == 1 and isinstance(items[0], sp.Frame) and items[0].seq == seq
    return items[0]


def test_board_watchdog_vents_after_timeout_only():
    b = sp.BoardEmulator(n_channels=2, clock=lambda: 0.0)
    info = sp.BoardInfo.decode(_reply(b, 0.0, 0, sp.MsgType.HELLO, sp.encode_hello(0.1)).payload)
    assert info.heartbeat_timeout == pytest.approx(0.1) and info.n_channels == 2
    _reply(b, 0.01, 1, sp.MsgType.SETPOINT, sp.encode_pressures([5e4, 6e4]))
    b.poll(now=0.105)  # 95 ms after the last request: still armed
    assert b.armed and b.watchdog_vents == 0 and b.setpoints.tolist() == [5e4, 6e4]
    b.poll(now=0.115)  # 105 ms: vented
    assert not b.armed and b.tripped and b.watchdog_vents == 1 and b.vented_by_watchdog.is_set()
    assert b.setpoints.tolist() == [0.0, 0.0]
    r = _reply(b, 0.12, 2, sp.MsgType.SETPOINT, sp.encode_pressures([1e4, 1e4]))
    assert r.type == sp.MsgType.NACK and sp.decode_nack(r.payload)[0] == sp.ErrorCode.NOT_ARMED
    ack = sp.Ack.decode(_reply(b, 0.13, 3, sp.MsgType.HEARTBEAT).payload)
    assert not ack.armed and ack.tripped
    _reply(b, 0.14, 0, sp.MsgType.HELLO, sp.encode_hello(0.1))
    assert _reply(b, 0.15, 1, sp.MsgType.SETPOINT, sp.encode_pressures([1e4, 1e4])).type == sp.MsgType.ACK


def test_board_duplicates_gaps_and_nacks():
    b = sp.BoardEmulator(n_channels=2, p_max=1e5, clock=lambda: 0.0)
    _reply(b, 0.0, 0, sp.MsgType.HELLO, sp.encode_hello(1.0))
    req = sp.encode_frame(1, sp.MsgType.SETPOINT, sp.encode_pressures([1e3, 2e3]))
    r1, r2 = b.handle(req, now=0.01), b.handle(req, now=0.02)
    assert r1 == r2 and b.duplicates == 1 and b.requests["SETPOINT"] == 1
    _reply(b, 0.03, 5, sp.MsgType.READ)  # seq 2..4 lost
    assert b.gaps == 1
    for payload, code in [(sp.encode_pressures([1e3]), sp.ErrorCode.BAD_LENGTH),
                          (sp.encode_pressures([1e3, 2e5]), sp.ErrorCode.OUT_OF_RANGE)]:
        r = _reply(b, 0.04, 6, sp.MsgType.SETPOINT, payload)
        assert sp.decode_nack(r.payload) == (code, sp.MsgType.SETPOINT)
    assert b.setpoints.tolist() == [1e3, 2e3]  # refused set-points leave the old ones
    r = _reply(b, 0.05, 7, 0x33)
    assert sp.decode_nack(r.payload) == (sp.ErrorCode.UNKNOWN_TYPE, 0x33)
    damaged = bytearray(sp.encode_frame(8, sp.MsgType.READ))
    damaged[-1] ^= 0x40
    r = sp.FrameDecoder().feed(b.handle(bytes(damaged), now=0.06))[0]
    assert (r.seq, sp.decode_nack(r.payload)) == (8, (sp.ErrorCode.BAD_CRC, sp.MsgType.READ))


# -- the driver over a pseudo-terminal ----------------------------------------------------

@pytest.fixture
def board_on_pty():
    """Factory: ``make(emulator=BoardEmulator, **emulator_options) -> (emulator, pty path)``;
    the emulator (the reference board, or a subclass that changes one behaviour) runs in a thread."""
    made = []

    def make(emulator=sp.BoardEmulator, **kw):
        kw.setdefault("n_channels", 3)
        master, slave = os.openpty()
        tty.setraw(slave)
        emu = emulator(master, **kw).start()
        made.append((emu, master, slave))
        return emu, os.ttyname(slave)

    yield make
    for emu, master, slave in made:
        emu.stop()
        os.close(master)
        os.close(slave)


def _open(path, **kw):
    kw.setdefault("timeout", 0.1)
    kw.setdefault("n_channels", 3)
    b = SerialBoard(port=path, **kw)
    b.open()
    return b


def test_round_trip_and_protocol_conformance(board_on_pty):
    emu, path = board_on_pty(n_channels=3, p_max=150e3)
    wide = SerialBoard(port=path, n_channels=3, timeout=0.1)  # default p_max 200 kPa > board's
    with pytest.raises(HardwareError, match="narrower"):
        wide.open()
    assert wide._serial is None  # a failed open leaves the port closed
    b = _open(path, p_max=150e3)
    try:
        assert isinstance(b, PressureController)
        assert b.info.p_max == 150e3 and b.info.n_channels == 3
        b.write([12345.4, -50e3, 0.0])
        assert emu.setpoints.tolist() == [12345.0, -50e3, 0.0]  # int32 Pa on the wire
        np.testing.assert_array_equal(b.read(), [12345.0, -50e3, 0.0])
        b.vent()
        assert emu.setpoints.tolist() == [0.0, 0.0, 0.0]
        assert b.last_ack.armed and emu.gaps == 0 and b.retransmissions == 0
    finally:
        b.close()


class _FdPort:
    """A pyserial-like object (read with a timeout, write) over a file descriptor."""

    def __init__(self, fd):
        self.fd = fd

    def read(self, n):
        import select

        return os.read(self.fd, n) if select.select([self.fd], [], [], 0.005)[0] else b""

    def write(self, data):
        os.write(self.fd, data)


def test_emulator_on_a_port_object():
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        with sp.BoardEmulator(_FdPort(master), n_channels=2) as emu:
            b = _open(os.ttyname(slave), n_channels=2)
            b.write([1e3, -1e3])
            np.testing.assert_array_equal(b.read(), [1e3, -1e3])
            b.close()
        assert emu.requests == {"HELLO": 1, "SETPOINT": 1, "READ": 1}
    finally:
        os.close(master)
        os.close(slave)


def test_options_as_strings_and_bad_options(board_on_pty):
    emu, path = board_on_pty(n_channels=2)
    b = SerialBoard(port=path, baud="57600", timeout="0.05", retries="1", n_channels="2",
                    p_min="-1e4", p_max="5e4,6e4", heartbeat_timeout="0.5")
    assert (b.baud, b.retries, b.n_channels) == (57600, 1, 2)
    assert b.limits[1].tolist() == [5e4, 6e4]
    b.open()
    assert emu.timeout == pytest.approx(0.5)
    b.close()
    with pytest.raises(ParameterError, match="baudrate"):
        SerialBoard(port=path, baudrate=9600)
    with pytest.raises(ParameterError, match="port"):
        SerialBoard()
    with pytest.raises(ParameterError, match="retries"):
        SerialBoard(port=path, retries="two")
    with pytest.raises(HardwareError, match="2 channels"):
        _open(path, n_channels=3)


def test_driver_edge_rejects_nan_shape_and_limits(board_on_pty):
    emu, path = board_on_pty(n_channels=3)
    b = _open(path)
    try:
        b.write([1e3, 1e3, 1e3])
        for bad, err in [([np.nan, 0, 0], LimitError), ([1e3, 1e3], ShapeError),
                         ([np.inf, 0, 0], LimitError), ([0, 0, 2.5e5], LimitError)]:
            with pytest.raises(err):
                b.write(bad)
        assert emu.requests["SETPOINT"] == 1 and emu.setpoints.tolist() == [1e3] * 3
    finally:
        b.close()


def test_damaged_reply_is_retransmitted_or_raises(board_on_pty):
    emu, path = board_on_pty()
    b = _open(path, retries=1)
    emu.corrupt_replies = 1
    b.write([2e4, 2e4, 2e4])  # damaged ACK -> same frame again -> stored reply, not re-executed
    assert b.retransmissions == 1 and emu.duplicates == 1 and emu.requests["SETPOINT"] == 1
    b.close()
    b = _open(path, retries=0)
    emu.corrupt_replies = 1
    with pytest.raises(HardwareError, match="CRC"):
        b.read()
    b.close()


def test_damaged_request_gets_nack_then_retransmission(board_on_pty):
    emu, path = board_on_pty()
    b = _open(path, retries=0)
    emu.corrupt_requests = 1
    with pytest.raises(HardwareError, match="BAD_CRC"):
        b.write([1e4, 1e4, 1e4])
    assert emu.crc_errors == 1 and emu.setpoints.tolist() == [0.0] * 3
    b.close()
    b = _open(path, retries=2)
    emu.corrupt_requests = 1
    b.write([1e4, 1e4, 1e4])
    assert emu.crc_errors == 2 and emu.setpoints.tolist() == [1e4] * 3 and b.retransmissions == 1
    b.close()


def test_garbled_bytes_both_ways_resync(board_on_pty):
    emu, path = board_on_pty()
    b = _open(path, retries=0)
    try:
        emu.prefix_garbage = b"\x00\xff\xa5\x03\xee\x99\x13\xa5"  # false SOFs before the reply
        b.write([3e4, 3e4, 3e4])
        b._serial.write(b"\x11\xa5\x02\xee\xa5")  # junk towards the board, with a false SOF
        np.testing.assert_array_equal(b.read(), [3e4] * 3)
        assert b._decoder.dropped_bytes > 0 and emu.decoder.dropped_bytes > 0
        assert b.retransmissions == 0
    finally:
        b.close()


@pytest.mark.parametrize("towards", ["host", "board"])
def test_stray_a5_80_on_the_line_costs_nothing(board_on_pty, towards):
    """Issue 10 item 8: two stray bytes on the line used to make the next writes fail."""
    emu, path = board_on_pty()
    b = _open(path, retries=0)
    try:
        for k in range(5):
            if towards == "host":
                emu.prefix_garbage = b"\xa5\x80"     # before the reply
            else:
                b._serial.write(b"\xa5\x80")         # before the request
            b.write(np.full(3, 1e3 * k))
        assert emu.setpoints.tolist() == [4e3] * 3 and b.retransmissions == 0
        assert (b._decoder if towards == "host" else emu.decoder).dropped_bytes >= 5
    finally:
        b.close()


def test_a_cut_reply_is_dropped_on_retransmission(board_on_pty):
    """Half a reply, then silence: the retransmission starts with a clean decoder, so the
    board's repeated reply is taken at once (one retransmission, not a failure)."""
    emu, path = board_on_pty()
    b = _open(path, timeout=0.05, retries=1)
    try:
        emu.truncate_replies = 1
        b.write(np.full(3, 2e3))
        assert b.retransmissions == 1 and emu.duplicates == 1 and emu.requests["SETPOINT"] == 1
        np.testing.assert_array_equal(b.read(), [2e3] * 3)
    finally:
        b.close()


def test_read_timeout_raises_after_bounded_retries(board_on_pty):
    emu, path = board_on_pty()
    b = _open(path, timeout=0.05, retries=1)
    emu.drop_replies = 10
    with pytest.raises(HardwareError, match="2 tries.*read timeout"):
        b.read()
    assert emu.requests["READ"] == 1 and emu.duplicates == 1  # one request, one retransmission
    b.close()


def test_vent_from_another_thread_waits_for_the_request_in_progress(board_on_pty):
    import threading

    emu, path = board_on_pty()
    b = _open(path, timeout=0.1, retries=1)
    b.write([3e4, 3e4, 3e4])
    emu.drop_replies = 1  # the next read needs its retransmission, 0.1 s later
    got = []
    th = threading.Thread(target=lambda: got.append(b.read()))
    th.start()
    while emu.requests.get("READ", 0) == 0:
        pass
    b.vent()  # as the safety layer's watchdog thread would
    th.join(5.0)
    np.testing.assert_array_equal(got[0], [3e4] * 3)  # the read finished first, then the vent
    assert emu.requests["VENT"] == 1 and emu.crc_errors == 0 and emu.setpoints.tolist() == [0.0] * 3
    b.close()


def test_host_silence_makes_the_board_vent(board_on_pty):
    emu, path = board_on_pty()
    b = _open(path, heartbeat_timeout=0.05)
    try:
        b.write([4e4, 5e4, 6e4])
        assert emu.setpoints.tolist() == [4e4, 5e4, 6e4]
        assert emu.vented_by_watchdog.wait(2.0)  # the host says nothing
        assert emu.setpoints.tolist() == [0.0] * 3
        np.testing.assert_array_equal(b.read(), [0.0] * 3)
        with pytest.raises(HardwareError, match="NOT_ARMED"):
            b.write([1e4, 1e4, 1e4])
        with pytest.raises(HardwareError, match="watchdog"):
            b.heartbeat()
        b.heartbeat_timeout = 5.0
        b.open()  # HELLO re-arms
        b.write([1e4, 1e4, 1e4])
        assert emu.armed and emu.setpoints.tolist() == [1e4] * 3
    finally:
        b.close()


def test_sequence_numbers_wrap_without_gaps(board_on_pty):
    emu, path = board_on_pty()
    b = _open(path)
    try:
        for k in range(150):  # 300 requests after HELLO: the 8-bit SEQ wraps once
            p = np.array([k, -k, 2 * k]) * 100.0
            b.write(p)
            np.testing.assert_array_equal(b.read(), p)
        assert b._seq == 300 % 256
        assert emu.gaps == 0 and emu.duplicates == 0 and emu.requests["SETPOINT"] == 150
    finally:
        b.close()


def test_context_manager_vents_and_closes_on_exception(board_on_pty):
    emu, path = board_on_pty()
    with pytest.raises(RuntimeError, match="boom"):
        with SerialBoard(port=path, timeout=0.1, n_channels=3) as b:
            b.write([7e4, 7e4, 7e4])
            raise RuntimeError("boom")
    assert emu.setpoints.tolist() == [0.0] * 3 and emu.requests["VENT"] == 1
    assert b._serial is None
    with pytest.raises(HardwareError, match="before open"):
        b.read()


def test_unopenable_port_is_a_hardware_error(tmp_path):
    with pytest.raises(HardwareError, match="cannot open"):
        SerialBoard(port=str(tmp_path / "no-such-tty")).open()
# -- end to end: safety layer, run loop and CLI of the hardware branch ------------------------

class _Hold:
    """Controller: a constant command; from step ``mute_at`` on the board stops answering."""

    def __init__(self, target, mute_at, board):
        self.target, self.mute_at, self.board, self.k = np.asarray(target, float), mute_at, board, 0

    def make_step(self, x):
        if self.k == self.mute_at:
            self.board.drop_replies = 10 ** 6  # it still hears and obeys, but its replies are lost
        self.k += 1
        return self.target


def test_run_loop_on_the_serial_board_then_its_replies_stop(board_on_pty, tmp_path):
    from softctl.hardware.plant import HardwarePlant
    from softctl.hardware.safety import SLEW_RATE_RANGE, SafetyConfig
    from softctl.loop import read_log, run_loop

    emu, path = board_on_pty(n_channels=3)
    drv = SerialBoard(port=path, n_channels=3, timeout=0.03, retries=1)
    plant = HardwarePlant(drv, rate=200, safety=SafetyConfig(slew_rate=SLEW_RATE_RANGE[1]))
    log = tmp_path / "run.csv"
    with pytest.raises(HardwareError, match="read timeout"):
        run_loop(plant, _Hold([4e4, 0.0, -2e4], mute_at=5, board=emu), steps=50, log=log)
    # the vent of the shutdown reached the board although its ACK was lost
    assert emu.setpoints.tolist() == [0.0] * 3 and emu.requests["VENT"] >= 2
    assert not plant.safe.is_open and drv._serial is None
    rows = read_log(log)
    assert list(rows["step"][:6]) == list(range(6))
    np.testing.assert_array_equal(rows["meas_1"][1:5], [4e4] * 4)
    assert "read timeout" in str(rows["fault"][5])
    # no vent was acknowledged, so softctl cannot know it arrived: the final row says so
    assert len(rows["step"]) == 7 and str(rows["fault"][6]).startswith("VentFailed: VENT FAILED")


def test_cli_hw_check_against_the_emulated_board(board_on_pty):
    import json
    import subprocess
    import sys

    emu, path = board_on_pty(n_channels=3)
    r = subprocess.run([sys.executable, "-m", "softctl.cli.main", "hw", "check", "--controller",
                        "serial", "--opt", f"port={path}", "--opt", "n_channels=3",
                        "--settle", "0.1", "--json"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["ok"] and emu.requests["SETPOINT"] >= 1
    np.testing.assert_array_equal(rep["readback_pa"], rep["target_pa"])  # 1 Pa resolution
    assert emu.setpoints.tolist() == [0.0] * 3
