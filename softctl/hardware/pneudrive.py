"""``pneudrive`` driver: the HKU PneuDrive board (the ExtenSA group's), over SPI from a Raspberry Pi.

The Raspberry Pi is the SPI master; the board (an STM32 running the PneuDrive firmware)
is the slave and answers every transfer, full duplex, with a fixed frame. One transfer
sends the commands of every bellows and receives, in the same clock cycles, the
pressure, rope-encoder distance and IMU quaternion of every bellows node. The board
has no watchdog and no CRC of its own: the host-side safety layer's watchdog covers it
(:class:`~softctl.hardware.safety.SafeController`), and this driver checks every reply
for plausibility (length, a silent bus, ranges, a frozen board).

Sources (``myData.h`` and ``spi_node.cpp`` are ``XiaojiaoChen/origarm_ros``
``include/myData.h`` and ``src/spi_node.cpp``, the ROS host of the same group, running
on the Raspberry Pi; ``SoftArm.cpp`` is ``XiaojiaoChen/PneuDriveRaspberryPi``
``User/SoftArm.cpp``, the board's firmware):

Frame (``myData.h``)
    ``SEGMENTNUM = 9`` segments x ``BELLOWNUM = 6`` bellows, then ``char infos[10]``.
    Host -> board, per bellows (``COMMANDDATA``): ``int16_t values[5]; uint16_t
    commandType``; board -> host (``SENSORDATA``): ``int16_t pressure; distance;
    int16_t imuData[4]`` (``QUATERNION``). Both records are 12 bytes, so both directions
    are 9 * 6 * 12 + 10 = 658 bytes (``spi_node.cpp``: ``transfer(fd, &commandData,
    &sensorData, sizeof(SPIDATA_R))``), little-endian as the Pi and the STM32 store them
    (the structs are copied raw).
    ``distance`` is ``int16_t`` in one stored version of ``myData.h`` (commit 015e5fb)
    and ``uint16_t`` in another; the later ``State_Estimator.cpp`` (commit c0ce929)
    reads it as ``uint16_t distancer``. Decision: unsigned.
SPI settings (``spi_node.cpp``)
    ``/dev/spidev0.0``, ``mode = 0x1`` ("default would be 0x0, not working though"), 8
    bits per word, ``speed = 5000000`` Hz.
Commands
    ``commandType`` 1 = pressure, 0 = valve opening (``enum COMMAND_MODE
    {openingCommandType, pressureCommandType}``); the pressure goes in ``values[0]``
    (``writeCommand``), in **hPa gauge**: ``ABL_controller.cpp`` publishes
    ``pressureD[i][j]/100`` "send hPa to spi_node", where ``pressureD`` is the model's
    gauge pressure in Pa. This driver sends only pressure commands, ``values[1..4] = 0``,
    and 0 hPa (vent) to every bellows of a segment it does not use, so nothing in the
    frame is left pressurised.
Replies
    Pressure in hPa. The firmware reads the same sensor data as absolute pressure and
    subtracts an atmosphere: ``SoftArm.cpp`` (commit cf34834) ``pressure*100 - 101325``,
    hPa absolute; another stored version (1120e5e) ``pressure*1000 - 97000``, kPa
    absolute. Decision: hPa absolute, gauge = ``hPa * 100 - ambient`` with option
    ``ambient`` (Pa, default 101325, the cf34834 constant; ``ambient=0`` for a board that
    reports gauge). The quaternion is ``imuData / 32768`` in the order w, x, y, z
    (``spi_node.cpp``: ``orientation.w = imuData[0]/32768.0`` ... ``z = imuData[3]``).
    Distance: the ExtenSA paper's rope encoder has "an accuracy of 1mm" (paper 003,
    sec. V); no source states the unit of the field. Decision: 1 count = 1 mm (option
    ``scale`` of the length sensor).
Plausibility (the frame has no CRC and no counter)
    A reply of the wrong length, all 0x00 or all 0xFF (no board driving MISO), or with a
    pressure of a used channel outside :data:`PLAUSIBLE` (-120 .. 380 kPa gauge: below
    full vacuum, or far above the sensors' top) is refused; the transfer is repeated up to ``retries`` times
    (it re-sends the same commands), then :class:`~softctl.errors.HardwareError`, after
    venting. A reply that stays bit-identical for ``stale_timeout`` seconds means the
    board's DMA stopped refreshing its buffer: a fault. An IMU whose quaternion did not
    change since the previous transfer has nothing new (``spi_node.cpp`` ``ActiveIMU``
    compares the four components the same way); the IMU sensor then reports nothing.
Vented at open (the firmware's unit)
    The plausibility window cannot tell the two firmware versions apart: a board running
    the kPa-absolute version sends about 101 counts at atmosphere, which this driver reads
    as 101 hPa absolute, ``10.1 kPa - ambient`` = about -91 kPa gauge, a vacuum the
    sensors can measure; every reading of that firmware (0 .. ~400 kPa absolute) lands at
    -101 .. -61 kPa gauge, inside :data:`PLAUSIBLE`. One frame cannot tell either: an arm
    left at -91 kPa by a run that crashed reads the same. What does tell is venting:
    ``open`` sends 0 hPa gauge to every bellows and repeats the transfer until every used
    channel reads within :data:`VENTED` (-50 .. +50 kPa gauge), for at most ``open_settle``
    seconds (default 2 s); a channel still outside then fails ``open`` with a message naming
    it, its reading and the window. Below the window, the message names the kPa-absolute
    firmware (or a wrong ``ambient``): no atmosphere on Earth's surface reads below -50 kPa
    gauge with the default ``ambient`` (50 kPa absolute is 5500 m up), while the
    kPa-absolute firmware reads below -90 kPa at any atmosphere above 10 kPa; above it,
    the valves did not vent. This assumes the kPa-absolute firmware vents on a 0 command
    or at least does not report near 0 gauge, which the stored sources do not settle; it does
    not need to know the firmware's command unit, since nothing but zeros is sent before
    the check.
Rated range
    -100 kPa .. +300 kPa gauge: the range of the bellows' pressure sensors on the
    ExtenSA rig (paper 003, sec. V: "pressure sensors with a gauge range from -100KPa to
    300KPa"); the board cannot regulate what it cannot measure. ``p_min``/``p_max``
    narrow it (the arm itself works at -100 .. 200 kPa, paper 003 Table I).

Channels: the used segments (``segments``, the firmware's numbering 0..8, "segNum(0-8)
and bellowNum(0-5)" in ``SoftArm.cpp``), 6 bellows each: channel ``6 k + b`` is bellows
``b`` of the k-th segment listed (in increasing order: a list out of order is refused).

Options (strings from ``--opt`` are converted):

============== ================ ======================================================
option         default          meaning
============== ================ ======================================================
device         /dev/spidev0.0   spidev device ``/dev/spidevB.C`` (bus B, chip select C)
segments       0                segments used, 0..8: ``0``, ``0,1``, ``0-2``
speed_hz       5000000          SPI clock, Hz
mode           1                SPI mode (CPOL, CPHA)
ambient        101325           subtracted from the reported absolute pressure, Pa
open_settle    2.0              s ``open`` waits for every channel to read vented, 0.05..30
retries        2                repeated transfers after an implausible reply
stale_timeout  1.0              a reply unchanged this long is a fault, s (0: off)
p_min, p_max   rated            limits, Pa gauge, within -100 kPa .. 300 kPa
transport      spidev           (Python only) an object with ``open``, ``close``,
                                ``transfer(bytes) -> bytes``, e.g. an emulated board
============== ================ ======================================================

Sensors riding on the driver read its last decoded frame through
:meth:`PneuDrive.latest_frame` (public, read-only): ``pneudrive-length``
(:class:`PneuDriveLength`) and ``pneudrive-imu`` (:class:`PneuDriveIMU`).

spidev is imported when the driver opens, not at module import (``pip install
'softctl[pneudrive]'``).
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import HardwareError, ParameterError
from .options import check_setpoints, index_list, number, rated_limits
from .protocols import VentOnExit

#: operator messages (repeated transfers): ``softctl -v``
_log = logging.getLogger(__name__)

SEGMENTS, BELLOWS = 9, 6
INFO_BYTES = 10
#: host -> board record (myData.h COMMANDDATA)
COMMAND_DTYPE = np.dtype([("values", "<i2", (5,)), ("command_type", "<u2")])
#: board -> host record (myData.h SENSORDATA)
SENSOR_DTYPE = np.dtype([("pressure", "<i2"), ("distance", "<u2"), ("quaternion", "<i2", (4,))])
#: bytes per transfer, both directions
FRAME_BYTES = SEGMENTS * BELLOWS * COMMAND_DTYPE.itemsize + INFO_BYTES
OPENING_COMMAND, PRESSURE_COMMAND = 0, 1
#: Pa per count of the pressure fields (hPa)
PA_PER_COUNT = 100.0
#: counts per unit quaternion component (spi_node.cpp: imuData / 32768.0)
QUATERNION_SCALE = 32768.0
#: rated range, Pa gauge (paper 003 sec. V, the bellows' pressure sensors)
RATED = (-100e3, 300e3)
#: readings outside this window are implausible, Pa gauge: 20 kPa below full vacuum (more than
#: any sensor offset), 20 % of the sensors' span above their top
PLAUSIBLE = (RATED[0] - 20e3, RATED[1] + 0.2 * (RATED[1] - RATED[0]))
#: what every used channel must read at open once vented, Pa gauge (module docstring)
VENTED = (-50e3, 50e3)
#: s between the transfers while ``open`` waits for the vented readings
OPEN_POLL = 0.01

_OPTIONS = ("device", "segments", "speed_hz", "mode", "ambient", "retries", "stale_timeout",
            "p_min", "p_max", "transport", "open_settle")


def encode_commands(hpa) -> bytes:
    """Pressure commands, hPa gauge, shape (9, 6) -> the 658-byte host frame."""
    rec = np.zeros((SEGMENTS, BELLOWS), COMMAND_DTYPE)
    rec["values"][..., 0] = np.asarray(hpa, np.int16)
    rec["command_type"] = PRESSURE_COMMAND
    return rec.tobytes() + bytes(INFO_BYTES)


def decode_reply(data: bytes) -> np.ndarray:
    """The board's 658-byte frame -> structured array (9, 6) of :data:`SENSOR_DTYPE`."""
    if len(data) != FRAME_BYTES:
        raise ValueError(f"reply has {len(data)} bytes, expected {FRAME_BYTES}")
    n = SEGMENTS * BELLOWS * SENSOR_DTYPE.itemsize
    return np.frombuffer(bytes(data[:n]), SENSOR_DTYPE).reshape(SEGMENTS, BELLOWS).copy()


def parse_segments(value) -> tuple[int, ...]:
    """``"0"``, ``"0,1"``, ``"0-2"``, an int or a sequence -> sorted segment numbers 0..8."""
    return index_list("pneudrive", "segments", value, SEGMENTS)


@dataclass(frozen=True)
class PneuDriveFrame:
    """One decoded reply of the board (every segment, every bellows node).

    Attributes
    ----------
    seq : number of this transfer since the driver opened (1, 2, ...)
    t : monotonic time of the transfer, s
    segments : the segments the driver uses (its channels), firmware numbering
    pressure : (9, 6) gauge pressure per node, Pa
    distance : (9, 6) rope-encoder distance per node, counts (raw ``uint16``)
    quaternion : (9, 6, 4) IMU orientation per node, (w, x, y, z), ``raw / 32768``
    imu_fresh : (9, 6) bool, the node's quaternion changed since the previous transfer
    """

    seq: int
    t: float
    segments: tuple[int, ...]
    pressure: np.ndarray
    distance: np.ndarray
    quaternion: np.ndarray
    imu_fresh: np.ndarray


@runtime_checkable
class SpiTransport(Protocol):
    """A full-duplex SPI link: ``transfer`` clocks out ``data`` and returns as many bytes read."""

    def open(self) -> None: ...

    def close(self) -> None: ...

    def transfer(self, data: bytes) -> bytes: ...


class SpidevTransport:
    """:class:`SpiTransport` on Linux spidev (``pip install 'softctl[pneudrive]'``).

    Parameters
    ----------
    device : ``/dev/spidevB.C``
    speed_hz : SPI clock, Hz
    mode : SPI mode 0..3
    """

    def __init__(self, device: str = "/dev/spidev0.0", speed_hz: int = 5_000_000, mode: int = 1):
        self.device, self.speed_hz, self.mode = device, int(speed_hz), int(mode)
        name = device.rsplit("/", 1)[-1]
        try:
            if not name.startswith("spidev"):
                raise ValueError
            bus, cs = (int(x) for x in name[len("spidev"):].split("."))
        except ValueError:
            raise ParameterError(f"pneudrive: option device={device!r}; expected /dev/spidevB.C, "
                                 "e.g. /dev/spidev0.0") from None
        self.bus, self.cs = bus, cs
        self._spi = None

    def open(self) -> None:
        try:
            import spidev
        except ImportError:
            raise HardwareError("pneudrive: the spidev package is not installed; "
                                "pip install 'softctl[pneudrive]'") from None
        spi = spidev.SpiDev()
        try:
            spi.open(self.bus, self.cs)
            spi.mode = self.mode
            spi.bits_per_word = 8
            spi.max_speed_hz = self.speed_hz
        except OSError as e:
            spi.close()
            raise HardwareError(f"pneudrive: cannot open {self.device}: {e}") from None
        self._spi = spi

    def close(self) -> None:
        if self._spi is not None:
            try:
                self._spi.close()
            finally:
                self._spi = None

    def transfer(self, data: bytes) -> bytes:
        if self._spi is None:
            raise OSError(f"{self.device} is not open")
        return bytes(self._spi.xfer2(list(data)))


class PneuDrive(VentOnExit):
    """HKU PneuDrive board (ExtenSA's) over SPI: pressure commands in hPa, 6 bellows per segment.

    A :class:`~softctl.hardware.PressureController`; see the module docstring for the
    frame, the options and the source line behind each decision.

    Attributes
    ----------
    segments : used segments (firmware numbering 0..8)
    n_channels : 6 per used segment
    limits, rated : (min, max) arrays (n_channels,), Pa
    transfers : transfers made since open
    bad_replies : replies refused as implausible
    last_error : why the last reply was refused ("" if none)
    """

    #: what sensors riding on the board may read (softctl.hardware.safety.ControllerView)
    sensor_attributes = ("latest_frame",)

    def __init__(self, device: str = "/dev/spidev0.0", segments: str | None = "0",
                 speed_hz: int | str = 5_000_000, mode: int | str = 1,
                 ambient: float | str = 101325.0, retries: int | str = 2,
                 stale_timeout: float | str = 1.0, p_min: float | str | None = None,
                 p_max: float | str | None = None, transport=None, open_settle: float | str = 2.0,
                 **unknown):
        if unknown:
            raise ParameterError(f"pneudrive: unknown option {sorted(unknown)[0]!r}; "
                                 f"known: {', '.join(_OPTIONS)}")
        self.segments = parse_segments("0" if segments is None else segments)
        self.n_channels = BELLOWS * len(self.segments)
        self.ambient = number("pneudrive", "ambient", ambient, float, 0.0, 200e3)
        self.retries = number("pneudrive", "retries", retries, int, 0, 100)
        self.stale_timeout = number("pneudrive", "stale_timeout", stale_timeout, float, 0.0, 3600.0)
        self.open_settle = number("pneudrive", "open_settle", open_settle, float, 0.05, 30.0)
        speed = number("pneudrive", "speed_hz", speed_hz, int, 1, 100_000_000)
        spi_mode = number("pneudrive", "mode", mode, int, 0, 3)
        if transport is None:
            transport = SpidevTransport(str(device), speed, spi_mode)
        for m in ("open", "close", "transfer"):
            if not callable(getattr(transport, m, None)):
                raise ParameterError(f"pneudrive: transport {type(transport).__name__} has no {m}()")
        self.transport = transport
        lo, hi = rated_limits("pneudrive", self.n_channels, RATED, p_min, p_max)
        self.rated = (np.full(self.n_channels, RATED[0]), np.full(self.n_channels, RATED[1]))
        self.limits = (lo, hi)
        self._hpa = np.zeros((SEGMENTS, BELLOWS), np.int16)
        self._seg = np.repeat(np.asarray(self.segments), BELLOWS)
        self._node = np.tile(np.arange(BELLOWS), len(self.segments))
        self._lock = threading.RLock()      # one transfer at a time (the watchdog vents from its thread)
        self._open = False
        self._frame: PneuDriveFrame | None = None
        self._last_raw: bytes | None = None
        self._same_since = 0.0
        self._last_quat: np.ndarray | None = None
        self.transfers = 0
        self.bad_replies = 0
        self.last_error = ""

    def __repr__(self):
        return f"PneuDrive(segments={','.join(map(str, self.segments))}, n_channels={self.n_channels})"

    # -- PressureController ---------------------------------------------------------
    def open(self) -> None:
        """Open the SPI link and exchange one frame of zero commands (the board must answer)."""
        with self._lock:
            if self._open:
                return
            try:
                self.transport.open()
            except OSError as e:
                raise HardwareError(f"pneudrive: cannot open the SPI link: {e}") from None
            self._open = True
            self._hpa[:] = 0
            self.transfers = 0
            self._last_raw = None
            self._last_quat = None
            try:
                self._check_vented(self._exchange("open"))
            except BaseException:
                self.close()
                raise

    def close(self) -> None:
        """Close the SPI link (no vent: the context manager and the safety layer vent first)."""
        with self._lock:
            self._open = False
            self.transport.close()

    def write(self, pressures) -> None:
        """Send set-points, Pa gauge, shape (n_channels,), as hPa; NaN, shape or limits raise."""
        p = check_setpoints("pneudrive", pressures, self.limits)
        hpa = np.rint(p / PA_PER_COUNT)
        with self._lock:
            self._require_open("write")
            self._hpa[self._seg, self._node] = hpa.astype(np.int16)
            self._exchange("write")

    def read(self) -> np.ndarray:
        """Measured pressures, Pa gauge, shape (n_channels,), from a fresh transfer."""
        with self._lock:
            self._require_open("read")
            frame = self._exchange("read")
        return frame.pressure[self._seg, self._node].copy()

    def vent(self) -> None:
        """Every bellows of the frame to 0 hPa gauge (sent even when the reply is implausible)."""
        with self._lock:
            self._require_open("vent")
            self._hpa[:] = 0
            self._transfer_once()

    def latest_frame(self) -> PneuDriveFrame | None:
        """The last plausible reply, decoded (read-only; None before the first transfer)."""
        return self._frame

    def _can_vent(self) -> bool:
        return self._open

    # -- internals ------------------------------------------------------------------
    def _require_open(self, what: str) -> None:
        if not self._open:
            raise HardwareError(f"pneudrive: {what} before open()")

    def _check_vented(self, frame: PneuDriveFrame) -> None:
        """Repeat the zero-command transfer until every used channel reads within
        :data:`VENTED`, for at most ``open_settle`` s; else :class:`HardwareError` (module
        docstring, "Vented at open")."""
        start = time.monotonic()
        lo, hi = VENTED
        while True:
            p = frame.pressure[self._seg, self._node]
            out = np.flatnonzero((p < lo) | (p > hi))
            if not out.size:
                return
            waited = time.monotonic() - start
            if waited >= self.open_settle:
                break
            time.sleep(min(OPEN_POLL, max(0.0, self.open_settle - waited)))
            # a reply that stays the same is what is waited out here (open_settle bounds it),
            # not a frozen board: the stale check restarts with each of these transfers
            self._last_raw = None
            frame = self._exchange("open")
        c = int(out[0])
        where = f"channel {c + 1} (segment {self._seg[c]}, bellows {self._node[c]})"
        why = (f"a board that counts kPa absolute (the kPa-absolute firmware, SoftArm.cpp 1120e5e) reads "
               f"about {(101325 / 1000 * PA_PER_COUNT - self.ambient) / 1e3:.0f} kPa here; this driver needs "
               f"the hPa-absolute firmware (cf34834), or check ambient={self.ambient:g} Pa"
               if p[c] < lo else "the valves did not vent")
        raise HardwareError(f"pneudrive: open: {where} reads {p[c] / 1e3:.1f} kPa gauge after {waited:.2g} s "
                            f"of 0 hPa commands; a vented board reads {lo / 1e3:g} .. {hi / 1e3:g} kPa gauge "
                            f"(open_settle {self.open_settle:g} s): {why}")

    def _transfer_once(self) -> bytes:
        tx = encode_commands(self._hpa)
        try:
            rx = bytes(self.transport.transfer(tx))
        except OSError as e:
            raise HardwareError(f"pneudrive: SPI transfer failed: {e}") from None
        self.transfers += 1
        return rx

    def _exchange(self, operation: str) -> PneuDriveFrame:
        """Transfer the current commands; retry an implausible reply; vent and raise if it stays so."""
        why = ""
        for attempt in range(self.retries + 1):
            rx = self._transfer_once()
            why = self._implausible(rx)
            if not why:
                return self._accept(rx)
            self.bad_replies += 1
            self.last_error = why
            if attempt < self.retries:
                _log.info("pneudrive: %s: implausible reply (%s); repeating the transfer (retry %d of %d)",
                          operation, why, attempt + 1, self.retries)
        vented = self._vent_after_fault()
        raise HardwareError(f"pneudrive: {operation} failed after {self.retries + 1} transfer(s): "
                            f"{why}; tried to vent: {vented}")

    def _implausible(self, rx: bytes) -> str:
        """Why the reply cannot be a frame of a working board ("" if it can)."""
        if len(rx) != FRAME_BYTES:
            return f"reply has {len(rx)} bytes, expected {FRAME_BYTES}"
        if rx.count(0) == len(rx) or rx.count(0xFF) == len(rx):
            return f"reply is all 0x{rx[0]:02X}: no board answering on the SPI bus"
        rec = decode_reply(rx)
        p = rec["pressure"][self._seg, self._node].astype(float) * PA_PER_COUNT - self.ambient
        bad = np.flatnonzero((p < PLAUSIBLE[0]) | (p > PLAUSIBLE[1]))
        if bad.size:
            c = int(bad[0])
            return (f"channel {c + 1} (segment {self._seg[c]}, bellows {self._node[c]}) reports "
                    f"{p[c]:g} Pa gauge, outside the plausible {PLAUSIBLE[0]:g} .. {PLAUSIBLE[1]:g} Pa")
        now = time.monotonic()
        if rx == self._last_raw:
            if self.stale_timeout and now - self._same_since > self.stale_timeout:
                return (f"the board's reply has not changed for {now - self._same_since:.3g} s "
                        f"(> stale_timeout {self.stale_timeout:g} s): the board stopped updating")
        else:
            self._same_since = now
        return ""

    def _accept(self, rx: bytes) -> PneuDriveFrame:
        rec = decode_reply(rx)
        quat_raw = rec["quaternion"]
        fresh = (np.ones((SEGMENTS, BELLOWS), bool) if self._last_quat is None
                 else np.any(quat_raw != self._last_quat, axis=-1))
        self._last_quat = quat_raw.copy()
        self._last_raw = rx
        arrays = (rec["pressure"].astype(float) * PA_PER_COUNT - self.ambient,
                  rec["distance"].astype(np.int64), quat_raw.astype(float) / QUATERNION_SCALE, fresh)
        for a in arrays:
            a.setflags(write=False)
        self._frame = PneuDriveFrame(self.transfers, time.monotonic(), self.segments, *arrays)
        return self._frame

    def _vent_after_fault(self) -> str:
        self._hpa[:] = 0
        try:
            self._transfer_once()
            return "done (zeros sent; the reply was not checked)"
        except HardwareError:
            return "failed, pressures unknown"


# -- sensors riding on the driver ------------------------------------------------------------

def _frame_source(controller, who: str):
    """``latest_frame`` of the pneudrive driver behind ``controller``: the driver itself, or the
    read-only sensor view the plant gives sensors (the driver lists it in ``sensor_attributes``)."""
    f = getattr(controller, "latest_frame", None)
    if callable(f):
        return f
    raise ParameterError(f"{who} reads the PneuDrive board's frames and needs --controller "
                         f"pneudrive (got {type(controller).__name__})")


def _node_index(who: str, name: str, value, allow_all: bool) -> slice | int:
    if allow_all and (value is None or str(value).strip().lower() == "all"):
        return slice(None)
    return number(who, name, value, int, 0, BELLOWS - 1)


class _FrameSensor:
    """A sensor on the frames of the ``pneudrive`` driver: fresh values only (one per transfer)."""

    NAME = "pneudrive"

    def __init__(self, controller, segment):
        self._source = _frame_source(controller, self.NAME)
        self.segment = None if segment is None else number(self.NAME, "segment", segment, int,
                                                           0, SEGMENTS - 1)
        self._seq = None
        self.rejected = 0

    def open(self) -> None:
        self._seq = None

    def close(self) -> None:
        pass

    def _fresh(self):
        """(frame, segment) of a transfer this sensor has not seen yet, or None."""
        f = self._source()
        if f is None or f.seq == self._seq:
            return None
        self._seq = f.seq
        return f, (f.segments[0] if self.segment is None else self.segment)


class PneuDriveLength(_FrameSensor):
    """Rope-encoder length from the PneuDrive board's frames: length in m.

    Parameters
    ----------
    controller : the ``pneudrive`` driver (given by the loop)
    segment : segment whose nodes report the distance (default: the driver's first)
    nodes : ``all`` (mean of the segment's six distances, as ``origarm_ros``
        ``State_Estimator.cpp`` ``dist2Length`` does) or one node 0..5 (a rig with a single
        rope encoder, as ExtenSA's)
    scale : m per count (default 1 mm: the paper's encoder accuracy, see the driver docstring)
    offset : length at a reading of 0 counts, m (``dist0`` in the source)
    max_length : readings beyond this (or below 0) are refused as implausible, m

    Reports only fresh values: nothing when no transfer happened since the last read.
    ``rejected`` counts refused readings; ``resolution`` (= ``scale``, m) and ``noise``
    (0: quantisation only) tell the payload EKF what the reading is worth.
    """

    NAME = "pneudrive-length"
    keys = ("length",)
    noise = 0.0

    def __init__(self, controller=None, segment: int | str | None = None, nodes: str = "all",
                 scale: float | str = 1e-3, offset: float | str = 0.0,
                 max_length: float | str = 5.0):
        super().__init__(controller, segment)
        self.nodes = _node_index(self.NAME, "nodes", nodes, True)
        self.scale = number(self.NAME, "scale", scale, float, 0.0)
        if not self.scale > 0:
            raise ParameterError(f"pneudrive-length: option scale={scale!r} must be > 0 m per count")
        self.resolution = self.scale
        self.offset = number(self.NAME, "offset", offset, float)
        self.max_length = number(self.NAME, "max_length", max_length, float, 0.0)

    def read(self) -> dict[str, float]:
        got = self._fresh()
        if got is None:
            return {}
        f, seg = got
        length = float(np.mean(f.distance[seg, self.nodes])) * self.scale + self.offset
        if not 0.0 <= length <= self.max_length:
            self.rejected += 1
            return {}
        return {"length": length}


def quaternion_multiply(a, b) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` of quaternions (w, x, y, z), shape (..., 4)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, float), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, float), -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def plate_angles(q, q0=(1.0, 0.0, 0.0, 0.0)) -> tuple[float, float]:
    """Bending angle ``alpha`` and bending-plane angle ``beta`` (rad) of the end plate.

    ``q`` is the IMU's orientation (w, x, y, z; sensor frame -> world), ``q0`` its reading
    with the arm straight. The plate normal in the base frame is ``R(q0* ⊗ q) e_z`` (the
    paper "rotat[es] the normal vector of the ending plate with the instant quaternion",
    paper 003 sec. V-B); ``alpha = angle(normal, z)``, ``beta = atan2(n_y, n_x)`` in
    [0, 2 pi), 0 when straight, as :class:`softctl.hardware.sim.SimIMU` reports them.
    """
    q = np.asarray(q, float) / np.linalg.norm(q)
    q0 = np.asarray(q0, float) / np.linalg.norm(q0)
    w, x, y, z = quaternion_multiply(q0 * [1, -1, -1, -1], q)
    n = (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))
    lateral = math.hypot(n[0], n[1])
    alpha = math.atan2(lateral, n[2])
    beta = math.atan2(n[1], n[0]) % (2 * math.pi) if lateral > 1e-12 else 0.0
    return float(alpha), float(beta)


class PneuDriveIMU(_FrameSensor):
    """End-plate IMU from the PneuDrive board's frames: bending angle alpha and plane beta in rad.

    Parameters
    ----------
    controller : the ``pneudrive`` driver (given by the loop)
    segment : segment of the IMU's node (default: the driver's first)
    node : node 0..5 whose IMU sits on the end plate (default 0; ExtenSA has one IMU "at
        the center of the plate", paper 003 sec. V, on whichever node it is wired to)
    q0 : the IMU's quaternion ``w,x,y,z`` with the arm straight (default identity: IMU axes
        aligned with the arm's, as on the paper's rig)
    tolerance : allowed deviation of ``|q|`` from 1; beyond it the reading is refused

    Reports only fresh values: nothing when the node's quaternion did not change since
    the previous transfer (as ``spi_node.cpp`` ``ActiveIMU``). ``rejected`` counts refused
    readings.
    """

    NAME = "pneudrive-imu"
    keys = ("alpha", "beta")

    def __init__(self, controller=None, segment: int | str | None = None, node: int | str = 0,
                 q0: str | None = None, tolerance: float | str = 0.05):
        super().__init__(controller, segment)
        self.node = _node_index(self.NAME, "node", node, False)
        ref = (1.0, 0.0, 0.0, 0.0) if q0 is None else q0
        try:
            items = ref.split(",") if isinstance(ref, str) else list(ref)
            self.q0 = np.array([float(v) for v in items], float)
        except (TypeError, ValueError):
            raise ParameterError(f"pneudrive-imu: option q0={q0!r}: give w,x,y,z") from None
        if self.q0.shape != (4,) or not np.all(np.isfinite(self.q0)) or \
                abs(np.linalg.norm(self.q0) - 1.0) > 0.05:
            raise ParameterError(f"pneudrive-imu: option q0={q0!r} must be a unit quaternion w,x,y,z")
        self.tolerance = number(self.NAME, "tolerance", tolerance, float, 0.0, 1.0)

    def read(self) -> dict[str, float]:
        got = self._fresh()
        if got is None:
            return {}
        f, seg = got
        if not f.imu_fresh[seg, self.node]:
            return {}
        q = f.quaternion[seg, self.node]
        if abs(float(np.linalg.norm(q)) - 1.0) > self.tolerance:
            self.rejected += 1
            return {}
        alpha, beta = plate_angles(q, self.q0)
        return {"alpha": alpha, "beta": beta}


__all__ = ["PneuDrive", "PneuDriveFrame", "PneuDriveIMU", "PneuDriveLength", "SpiTransport",
           "SpidevTransport", "decode_reply", "encode_commands", "plate_angles"]
