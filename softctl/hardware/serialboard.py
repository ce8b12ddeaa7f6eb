"""``serial`` driver: a microcontroller pressure board on a serial line (pyserial).

Speaks the softctl serial protocol, specified in :mod:`softctl.hardware.serial_protocol`
(frames with sequence number and CRC-16/CCITT-FALSE, set-points and measurements as
int32 Pa, ACK/NACK, heartbeat watchdog on the board). pyserial is imported by
:meth:`SerialBoard.open`, not at module import.

Options (keyword strings from ``--opt KEY=VALUE`` are converted):

==================== ========== ===========================================================
option               default    meaning
==================== ========== ===========================================================
port                 (required) device or pyserial URL: ``/dev/ttyACM0``, ``COM3``,
                                ``/dev/pts/5``, ``loop://`` ...
baud                 115200     baud rate
timeout              0.1        reply timeout per try, s
retries              2          retransmissions of a request (same SEQ) before failing
heartbeat_timeout    0.25       board watchdog timeout sent in HELLO, s; open fails
                                when the board's INFO reports a longer one, or none
n_channels           6          channels expected; the board's INFO must agree
                                (6: the default model, ExtenSA, has six bellows)
p_min, p_max         -100e3,    limits, Pa gauge (scalar or comma list per channel); the
                     200e3      defaults are the ExtenSA model's pressure limits. They may
                                only narrow the protocol's rated range :data:`RATED`
                                (-100 kPa .. 1 MPa; else ParameterError) and must lie
                                within the board's own limits (INFO), else open fails
==================== ========== ===========================================================

Every ACK must acknowledge the request it answers (its acked TYPE): an ACK of another type
raises :class:`~softctl.errors.HardwareError`, so a VENT the board did not execute never
passes for a vent.
"""
from __future__ import annotations

import logging
import threading
import time
from functools import partial

import numpy as np

from ..errors import HardwareError, ParameterError
from .options import check_setpoints, number as _opt_number, rated_limits
from . import serial_protocol as sp
from .protocols import VentOnExit

#: operator messages (retransmissions): ``softctl -v``
_log = logging.getLogger(__name__)

_OPTIONS = ("port", "baud", "timeout", "retries", "heartbeat_timeout", "n_channels",
            "p_min", "p_max")


_number = partial(_opt_number, "serial")

#: rated range of a board speaking protocol v1, Pa gauge: -100 kPa (about vacuum) to 1 MPa. The
#: driver's limits may only narrow it; each board reports its own, narrower or equal, range in INFO.
RATED = (-100e3, 1e6)


class SerialBoard(VentOnExit):
    """Microcontroller pressure board on a serial line (softctl serial protocol v1).

    A :class:`~softctl.hardware.PressureController`. Parameters: see the module docstring (all accept strings).

    Attributes
    ----------
    n_channels : int
    limits : (min, max) arrays (n_channels,), Pa; open() checks them against the board's
    info : :class:`~softctl.hardware.serial_protocol.BoardInfo` from the last HELLO
    last_ack : the last :class:`~softctl.hardware.serial_protocol.Ack`
    retransmissions, stale_replies : link statistics
    """

    # The annotations tell the plug-in loader (softctl.hardware.plugins) to hand strings
    # through where a plain type would reject a valid value ("5e4,6e4"); this class
    # converts and checks every option itself.
    def __init__(self, port: str | None = None, baud: int | str = 115200,
                 timeout: float | str = 0.1, retries: int | str = 2,
                 heartbeat_timeout: float | str = 0.25, n_channels: int | str = 6,
                 p_min: float | str = -100e3, p_max: float | str = 200e3, **unknown):
        if unknown:
            raise ParameterError(f"serial: unknown option {sorted(unknown)[0]!r}; "
                                 f"known: {', '.join(_OPTIONS)}")
        if port is None or str(port).strip() == "":
            raise ParameterError("serial: option port is required (e.g. port=/dev/ttyACM0)")
        self.port = str(port)
        self.baud = _number("baud", baud, int, lo=1)
        self.timeout = _number("timeout", timeout, lo=1e-3)
        self.retries = _number("retries", retries, int, lo=0)
        self.heartbeat_timeout = _number("heartbeat_timeout", heartbeat_timeout, lo=0.001)
        if self.heartbeat_timeout > 65.535:
            raise ParameterError(f"serial: heartbeat_timeout={heartbeat_timeout} s exceeds 65.535 s")
        self.n_channels = _number("n_channels", n_channels, int, lo=1)
        if self.n_channels > sp.MAX_PAYLOAD // 4:
            raise ParameterError(f"serial: n_channels={self.n_channels} exceeds {sp.MAX_PAYLOAD // 4}")
        self.limits = rated_limits("serial", self.n_channels, RATED, p_min, p_max)
        self.info: sp.BoardInfo | None = None
        self.last_ack: sp.Ack | None = None
        self.retransmissions = 0
        self.stale_replies = 0
        self._serial = None
        self._decoder = self._new_decoder()
        self._seq = 0
        self._lock = threading.RLock()  # one request at a time on the line

    def _new_decoder(self) -> sp.FrameDecoder:
        # only replies of their exact lengths: any other header is a false start, dropped at once
        return sp.FrameDecoder(accept=sp.reply_lengths(self.n_channels))

    def __repr__(self):
        return f"SerialBoard(port={self.port!r}, baud={self.baud}, n_channels={self.n_channels})"

    # -- PressureController ---------------------------------------------------------
    def open(self) -> None:
        """Open the port, send HELLO (arms the board, sets its watchdog), check INFO."""
        if self._serial is None:
            import serial  # pyserial, only when the driver is used

            try:
                self._serial = serial.serial_for_url(
                    self.port, baudrate=self.baud, timeout=min(self.timeout, 0.01),
                    write_timeout=max(self.timeout, 0.1))
            except (serial.SerialException, OSError, ValueError) as e:
                raise HardwareError(f"serial: cannot open {self.port}: {e}") from None
        try:
            self.info = self._hello()
        except BaseException:
            self.close()
            raise

    def _hello(self) -> sp.BoardInfo:
        # a new session: late replies of the old one must not be taken for INFO
        self._serial.reset_input_buffer()
        self._decoder = self._new_decoder()
        reply = self._transact(sp.MsgType.HELLO, sp.encode_hello(self.heartbeat_timeout),
                               sp.MsgType.INFO, new_session=True)
        info = sp.BoardInfo.decode(reply.payload)
        if info.version != sp.PROTOCOL_VERSION:
            raise HardwareError(f"serial: board speaks protocol version {info.version}, "
                                f"this driver version {sp.PROTOCOL_VERSION}")
        if info.n_channels != self.n_channels:
            raise HardwareError(f"serial: board on {self.port} has {info.n_channels} channels, "
                                f"n_channels={self.n_channels} expected")
        # the board's watchdog is what vents a host that stalls inside a call (the safety layer's
        # vent waits for the request in progress): one longer than asked for, or none (0 ms), is
        # not the guarantee the options promise (INFO counts whole ms: 1 ms of rounding)
        hb = info.heartbeat_timeout
        if not 0.0 < hb <= self.heartbeat_timeout + 1e-3:
            raise HardwareError(
                f"serial: board on {self.port} runs its heartbeat watchdog at {hb * 1000:g} ms"
                f"{' (none)' if hb == 0 else ''}, not within the {self.heartbeat_timeout * 1000:g} ms "
                "asked for in HELLO: it would not vent a stalled host in time; fix the firmware or "
                "set the option heartbeat_timeout to what the board accepts")
        lo, hi = self.limits
        bad = np.flatnonzero((lo < info.p_min) | (hi > info.p_max))
        if bad.size:
            # The safety layer reads `limits` once, before open: narrowing them now would
            # leave it clamping to the wrong range, so a mismatch is an error.
            c = int(bad[0])
            raise HardwareError(
                f"serial: board on {self.port} allows [{info.p_min:g}, {info.p_max:g}] Pa, "
                f"narrower than the driver's limits [{lo[c]:g}, {hi[c]:g}] Pa on channel {c + 1}; "
                f"set the options p_min and p_max within the board's range")
        return info

    def close(self) -> None:
        """Close the port (no vent: the context manager vents; the board's watchdog vents anyway)."""
        with self._lock:
            if self._serial is not None:
                try:
                    self._serial.close()
                finally:
                    self._serial = None

    def write(self, pressures) -> None:
        """Send set-points, Pa, shape (n_channels,); NaN, wrong shape or beyond limits raise."""
        p = self._check(pressures)
        self._expect_ack(sp.MsgType.SETPOINT, sp.encode_pressures(p))

    def read(self) -> np.ndarray:
        """Measured pressures, Pa, shape (n_channels,)."""
        reply = self._transact(sp.MsgType.READ, b"", sp.MsgType.PRESSURES)
        return sp.decode_pressures(reply.payload, self.n_channels)

    def vent(self) -> None:
        """All channels to 0 Pa gauge.

        Thread-safe: called from another thread (the safety layer's watchdog) while a
        request is in progress, it waits for that request, at most ``(retries + 1) *
        timeout``, so frames never interleave on the line; the board's heartbeat covers
        a host that hangs for longer.
        """
        self._expect_ack(sp.MsgType.VENT, b"")

    def heartbeat(self) -> None:
        """Feed the board's watchdog; raises HardwareError if the board is no longer armed."""
        ack = self._expect_ack(sp.MsgType.HEARTBEAT, b"")
        if not ack.armed:
            raise HardwareError(f"serial: board on {self.port} is not armed"
                                f"{' (heartbeat watchdog vented it)' if ack.tripped else ''}; "
                                "open() again to re-arm")

    def _can_vent(self) -> bool:
        return self._serial is not None

    # -- internals ------------------------------------------------------------------
    def _check(self, pressures) -> np.ndarray:
        return check_setpoints("serial", pressures, self.limits)

    def _expect_ack(self, msg_type: int, payload: bytes) -> sp.Ack:
        reply = self._transact(msg_type, payload, sp.MsgType.ACK)
        ack = sp.Ack.decode(reply.payload)
        self.last_ack = ack
        if ack.acked != msg_type:
            # an ACK of another request (a firmware that mixes up its replies): a VENT that the
            # board did not execute must never pass for one that it did
            name = sp.MsgType(msg_type).name
            raise HardwareError(f"serial: {name} on {self.port} answered by an ACK of "
                                f"{sp._type_name(ack.acked)}, not of {name}")
        return ack

    def _transact(self, msg_type: int, payload: bytes, expect: int, new_session: bool = False):
        """Send one request, wait for its reply; retransmit (same SEQ) on timeout or damage."""
        with self._lock:
            return self._transact_locked(msg_type, payload, expect, new_session)

    def _transact_locked(self, msg_type, payload, expect, new_session):
        if self._serial is None:
            raise HardwareError(f"serial: {sp.MsgType(msg_type).name} before open() on {self.port}")
        self._seq = 0 if new_session else (self._seq + 1) % 256
        seq = self._seq
        frame = sp.encode_frame(seq, msg_type, payload)
        name = sp.MsgType(msg_type).name
        why = "no reply"
        for attempt in range(self.retries + 1):
            if attempt:
                # whatever the decoder holds (a false start waiting for bytes, half a late
                # reply) belongs to the failed try: start clean, the board repeats its reply
                self.retransmissions += 1
                _log.info("serial %s: %s: %s; retransmitting (retry %d of %d)", self.port, name, why, attempt,
                          self.retries)
                self._decoder.reset()
            try:
                if attempt:
                    self._serial.reset_input_buffer()
                self._serial.write(frame)
                reply, why = self._await(seq)
            except OSError as e:  # pyserial's SerialException subclasses OSError
                raise HardwareError(f"serial: {name} on {self.port} failed: {e}") from None
            if reply is None:
                continue
            if reply.type == sp.MsgType.NACK:
                code, _ = sp.decode_nack(reply.payload)
                if code == sp.ErrorCode.BAD_CRC:
                    why = "board NACK BAD_CRC"
                    continue
                raise HardwareError(f"serial: board on {self.port} refused {name} (seq {seq}): "
                                    f"NACK {sp.error_name(code)}")
            if reply.type != expect:
                raise HardwareError(f"serial: {name} (seq {seq}) answered by "
                                    f"{sp._type_name(reply.type)}, expected {sp.MsgType(expect).name}")
            return reply
        raise HardwareError(f"serial: {name} (seq {seq}) on {self.port} failed after "
                            f"{self.retries + 1} tries of {self.timeout:g} s: {why}")

    def _await(self, seq: int):
        """(reply frame or None, reason) for the request ``seq``, within ``timeout``."""
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            data = self._serial.read(max(1, self._serial.in_waiting))
            if not data:
                continue
            for item in self._decoder.feed(data):
                if isinstance(item, sp.BadFrame):
                    if item.seq == seq:
                        return None, "reply failed its CRC"
                    continue
                if item.seq != seq:
                    self.stale_replies += 1
                    continue
                return item, ""
        return None, f"read timeout ({self.timeout:g} s)"
