"""Run logs as MCAP (``--log run.mcap``): the run loop's rows as typed channels for Foxglove and ROS 2 tools.

Needs the ``mcap`` package (``pip install 'softctl[mcap]'``), imported only when an MCAP log is
written or read.

Encoding: JSON messages with a JSON Schema per channel (MCAP schema encoding ``jsonschema``,
message encoding ``json``). Chosen over ROS 2 message definitions (``mcap-ros2-support``)
because the channels' fields depend on the run (the sensors' keys, the number of bellows,
what the controller reports in ``info``), and a JSON Schema is generated from the first row
as the CSV header is; Foxglove reads JSON channels natively, plots every numeric field, and
needs no ROS installation or message package. Each schema types every field (number, integer,
boolean, string, arrays with their exact length) and allows ``null`` for an empty cell.

Topics (one message per topic per step, all with ``step`` (integer) and ``t`` (s, loop time)):

=====================  ==============================================================
``/pressure/command``  ``pressure``: the controller's request, Pa, bellows 1..N
``/pressure/sent``     ``pressure``: what the safety layer sent, Pa
``/pressure/measured`` ``pressure``: the measured pressures, Pa
``/driver/sent``,      ``pressure`` per *driver* channel, Pa (only with a channel map that
``/driver/measured``   is not one to one)
``/sensors``           one number per sensor key (SI), e.g. ``length``, ``alpha``, ``beta``
``/estimate``          ``payload``, ``payload_std`` (kg) and the estimator's extras
``/estimate/pressure`` ``pressure``: the estimator's pressures, Pa
``/estimator``         the estimator's ``info``
``/reference``         ``value``: the reference at ``t`` (tracking: tip x, y, z, m)
``/tip``               ``x, y, z`` (m) and ``source`` (``truth`` on the simulated rig, else
                       ``sensor``): the tip, when known
``/controller``        ``status``, ``solve_time`` (s), ``fallback`` and the rest of the
                       controller's ``info``: the solver status
``/truth``             a simulated rig's hidden truth
``/loop``              ``wall``, timings (s), ``miss``, ``clamped``, ``slewed``,
                       ``sensor_rejects``, ``fault``, ``extra`` (JSON text of keys first seen
                       after the first row)
=====================  ==============================================================

Row integrity, as for CSV: a step's messages are written with one ``write`` (whole or not at
all, :class:`softctl.loop.RowFile`), ``/loop`` last, so a step is complete exactly when its
``/loop`` message is in the file. The file is not chunked: every step reaches the operating
system when it ends, and the writer keeps no per-message index in memory, so memory does not
grow with the run. A file without its summary (the process was killed) is read linearly; a
cut record or a step without its ``/loop`` message is refused naming it. The final fault row of
a run is a ``/loop`` message with ``step`` null.

:func:`read_mcap` (what :func:`softctl.loop.read_log` calls for ``.mcap``) gives back the same
columns as the CSV log of the same run. Channel metadata ``softctl.columns`` (array channels)
and ``softctl.prefix`` (field channels) say which log column each field is.
"""
from __future__ import annotations

import json
import math
import struct
import time
from pathlib import Path

import numpy as np

from .errors import FileFormatError, ParameterError

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"

# (topic, column prefix, array field or None); the first match wins, so longer prefixes first
_ARRAYS = (("/driver/sent", "drv_sent_", "pressure"), ("/driver/measured", "drv_meas_", "pressure"),
           ("/estimate/pressure", "est_p_", "pressure"), ("/pressure/command", "cmd_", "pressure"),
           ("/pressure/sent", "sent_", "pressure"), ("/pressure/measured", "meas_", "pressure"),
           ("/reference", "ref_", "value"))
_FIELDS = (("/estimator", "estinfo_"), ("/estimate", "est_"), ("/sensors", "sens_"), ("/truth", "true_"),
           ("/controller", "ctrl_"))
LOOP = "/loop"
TIP = "/tip"


def require_mcap() -> None:
    """Raise :class:`~softctl.errors.ParameterError` (one line) if ``mcap`` is not installed."""
    try:
        import mcap  # noqa: F401
    except ImportError:
        raise ParameterError("an MCAP log needs the mcap package (pip install 'softctl[mcap]'); "
                             "or write CSV") from None


#: the run loop's own columns (timings included: ``est_time`` and ``ctrl_time`` are not estimator or
#: controller info)
_LOOP_COLUMNS = frozenset({"step", "t", "wall", "est_time", "ctrl_time", "plant_time", "compute_time",
                           "lateness", "miss", "clamped", "slewed", "sensor_rejects", "fault", "extra"})


def _topic_of(column: str) -> tuple[str, str, bool]:
    """``(topic, field, is_array_element)`` of a log column."""
    if column in _LOOP_COLUMNS:
        return LOOP, column, False
    for topic, prefix, field in _ARRAYS:
        if column.startswith(prefix) and column[len(prefix):].isdigit():
            return topic, field, True
    for topic, prefix in _FIELDS:
        if column.startswith(prefix) and len(column) > len(prefix):
            return topic, column[len(prefix):], False
    return LOOP, column, False


def _json_type(v) -> dict:
    if isinstance(v, (bool, np.bool_)):
        return {"type": ["boolean", "null"]}
    if isinstance(v, (int, float, np.integer, np.floating)):
        return {"type": ["number", "null"]}
    if isinstance(v, str):
        return {"type": ["string", "null"]}
    return {}


def _value(v):
    """A cell as JSON: NaN/inf -> null (JSON has neither), "" -> null (an empty cell, as in CSV),
    numpy scalars as Python."""
    if isinstance(v, str):
        return v or None
    if v is None or isinstance(v, bool):
        return v
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    return str(v)


class _Pending:
    """The stream the mcap writer writes to: bytes collect here until the row is complete."""

    def __init__(self):
        self.parts: list[bytes] = []
        self.pos = 0

    def write(self, b) -> int:
        self.parts.append(bytes(b))
        self.pos += len(b)
        return len(b)

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:
        pass

    def take(self) -> bytes:
        data = b"".join(self.parts)
        self.parts.clear()
        return data

    def drop(self, n: int) -> None:
        """Forget ``n`` bytes that could not be written."""
        self.parts.clear()
        self.pos -= n


class McapRows:
    """Rows of the run loop's log as MCAP messages (module docstring); the interface of
    :class:`softctl.loop.StepLog`'s row writers."""

    def __init__(self, path, overwrite: bool = True):
        require_mcap()
        from mcap.writer import CompressionType, Writer

        from .loop import RowFile

        self.file = RowFile(path, overwrite)
        self._buf = _Pending()
        self._w = Writer(self._buf, compression=CompressionType.NONE, use_chunking=False)
        self._t0 = time.time_ns()
        self._ends = [0, 0]
        self._started = False

    def _commit(self) -> None:
        data = self._buf.take()
        try:
            self.file.append(data)
        except BaseException:
            self._buf.drop(len(data))
            raise
        self._ends = [self._ends[1], self.file.size]

    def start(self, columns: list[str], first_row) -> None:
        """Schemas and channels from the header (the first row's columns and value types)."""
        w = self._w
        w.start(profile="", library="softctl")
        self.columns = list(columns)
        groups: dict[str, dict] = {}
        for c in self.columns:
            topic, field, is_array = _topic_of(c)
            g = groups.setdefault(topic, {"array": None, "fields": [], "columns": [], "types": {}})
            g["columns"].append(c)
            if is_array:
                g["array"] = field
            else:
                g["fields"].append(field)
                g["types"][field] = _json_type(first_row.get(c) if c != "extra" else "")
        self._plan = []                     # (channel id, topic, [(field, column)] or (array, columns))
        loop_entry = None
        for topic, g in groups.items():
            props = {"step": {"type": ["integer", "null"]}, "t": {"type": ["number", "null"]}}
            if g["array"] is not None:
                n = len(g["columns"])
                props[g["array"]] = {"type": "array", "items": {"type": ["number", "null"]},
                                     "minItems": n, "maxItems": n}
                meta = {"softctl.columns": json.dumps(g["columns"])}
            else:
                props.update({f: g["types"][f] for f in g["fields"] if f not in ("step", "t")})
                meta = {"softctl.prefix": "" if topic == LOOP else _prefix_of(topic)}
            schema = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": f"softctl{topic}",
                      "type": "object", "properties": props, "required": ["step", "t"]}
            sid = w.register_schema(f"softctl{topic.replace('/', '.')}", SCHEMA_ENCODING,
                                    json.dumps(schema).encode())
            cid = w.register_channel(topic, MESSAGE_ENCODING, sid, meta)
            entry = (cid, topic, g["array"], g["columns"], g["fields"])
            if topic == LOOP:
                loop_entry = entry          # written last: the step's commit marker
            else:
                self._plan.append(entry)
        self._loop = loop_entry
        self._tip = None
        tip_cols = [c for c in ("true_x", "true_y", "true_z") if c in self.columns]
        if len(tip_cols) < 3:
            tip_cols = [c for c in ("sens_x", "sens_y", "sens_z") if c in self.columns]
        if len(tip_cols) == 3:
            schema = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "softctl/tip",
                      "type": "object", "required": ["step", "t"],
                      "properties": {"step": {"type": ["integer", "null"]}, "t": {"type": ["number", "null"]},
                                     "x": {"type": ["number", "null"]}, "y": {"type": ["number", "null"]},
                                     "z": {"type": ["number", "null"]}, "source": {"type": "string"}}}
            sid = w.register_schema("softctl.tip", SCHEMA_ENCODING, json.dumps(schema).encode())
            cid = w.register_channel(TIP, MESSAGE_ENCODING, sid, {"softctl.derived": "true"})
            self._tip = (cid, tip_cols, "truth" if tip_cols[0].startswith("true_") else "sensor")
        w.add_metadata("softctl.log", {"columns": json.dumps(self.columns), "format": "1"})
        self._commit()
        self._ends = [self.file.size, self.file.size]
        self._started = True

    def append(self, vals) -> None:
        """One row: a message per topic, ``/loop`` last, written whole."""
        row = dict(zip(self.columns, vals))
        step, t = row.get("step"), row.get("t")
        head = {"step": None if step is None else int(step), "t": _value(t)}
        clock = t if isinstance(t, (int, float)) and math.isfinite(t) else row.get("wall") or 0.0
        stamp = self._t0 + int(round(float(clock) * 1e9))
        seq = 0 if step is None else int(step)
        w = self._w
        for cid, topic, array, cols, fields in self._plan:
            msg = dict(head)
            if array is not None:
                msg[array] = [_value(row.get(c)) for c in cols]
            else:
                msg.update({f: _value(row.get(c)) for f, c in zip(fields, cols)})
            w.add_message(cid, stamp, json.dumps(msg).encode(), stamp, seq)
        if self._tip is not None and step is not None:
            cid, cols, source = self._tip
            msg = {**head, **{a: _value(row.get(c)) for a, c in zip("xyz", cols)}, "source": source}
            w.add_message(cid, stamp, json.dumps(msg).encode(), stamp, seq)
        cid, topic, array, cols, fields = self._loop
        msg = {f: _value(row.get(c)) for f, c in zip(fields, cols)}
        msg.update(head)
        w.add_message(cid, stamp, json.dumps(msg).encode(), stamp, seq)
        self._commit()

    def drop_last_row(self) -> bool:
        prev, last = self._ends
        if last <= prev:
            return False
        self.file.drop_last(prev)
        self._buf.pos = prev
        self._ends = [prev, prev]
        return True

    def close(self) -> None:
        """The summary and footer (if the disk takes them: without, the file is still read
        linearly), then close."""
        try:
            if self._started:
                self._w.finish()
                self._commit()
        finally:
            self.file.close()


def _prefix_of(topic: str) -> str:
    for t, prefix in _FIELDS:
        if t == topic:
            return prefix
    return ""


def read_mcap(path) -> dict[str, np.ndarray]:
    """The columns of an MCAP run log (written by :class:`McapRows`), as :func:`softctl.loop.read_log`
    gives them for CSV: numbers as float (null -> nan), text as str.

    Raises
    ------
    FileFormatError
        not an MCAP file, not a softctl log, a cut record (naming the byte offset and the last
        complete step), or a step whose ``/loop`` message is missing.
    """
    require_mcap()
    from mcap.exceptions import EndOfFile, McapError
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    path = Path(path)
    columns: list[str] | None = None
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    rows: list[dict] = []
    current: dict = {}
    last_step = None
    with path.open("rb") as f:
        reader = StreamReader(f)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Metadata) and rec.name == "softctl.log":
                    columns = json.loads(rec.metadata["columns"])
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None:
                        raise FileFormatError(f"{path}: message on unknown channel {rec.channel_id}")
                    _unpack(ch, json.loads(rec.data), current)
                    if ch.topic == LOOP:
                        rows.append(current)
                        last_step = current.get("step")
                        current = {}
        except (McapError, struct.error) as e:   # struct.error: the mcap package on a header cut short
            size = path.stat().st_size
            done = f"the last complete step is {last_step}" if rows else "no complete step"
            # a struct.error is a record header or the summary cut short
            what = "cut" if isinstance(e, (EndOfFile, struct.error)) else f"unreadable ({e})"
            # a file without its summary that ends on a record boundary is whole (killed process)
            if what == "cut" and not current and _ends_on_record(path, size):
                pass
            else:
                raise FileFormatError(f"{path}: record at the end of the file is {what} (file size {size} "
                                      f"bytes; {done}): a partial row, e.g. written when the disk was full") \
                    from None
    if columns is None:
        raise FileFormatError(f"{path}: not a softctl run log (no softctl.log metadata)")
    if current:
        raise FileFormatError(f"{path}: step {current.get('step', '?')} after step {last_step} is incomplete "
                              f"(its /loop message is missing): a partial row")
    out = {}
    for c in columns:
        cells = [r.get(c) for r in rows]
        if all(v is None or isinstance(v, (int, float, bool)) for v in cells):
            out[c] = np.array([np.nan if v is None else float(v) for v in cells])
        else:
            out[c] = np.array(["" if v is None else str(v) for v in cells])
    return out


def _unpack(ch, msg: dict, into: dict) -> None:
    """Message fields back to log columns (channel metadata)."""
    meta = ch.metadata
    if "softctl.derived" in meta:
        return
    if "softctl.columns" in meta:
        cols = json.loads(meta["softctl.columns"])
        arr = next((v for k, v in msg.items() if k not in ("step", "t")), [])
        into.update(zip(cols, arr))
        return
    prefix = meta.get("softctl.prefix", "")
    for k, v in msg.items():
        if prefix and k in ("step", "t"):
            continue
        into[prefix + k] = v


def _ends_on_record(path: Path, size: int) -> bool:
    """True when the file is a sequence of whole records (no footer): read the record lengths."""
    import struct

    with path.open("rb") as f:
        data = f.read()
    pos = 8                                           # the magic
    while pos + 9 <= size:
        length = struct.unpack_from("<Q", data, pos + 1)[0]
        pos += 9 + length
    return pos == size
