"""Run logs as MCAP (``--log run.mcap``): the run loop's rows as typed channels for Foxglove and ROS 2 tools.

Needs the ``mcap`` package (``pip install 'softctl[mcap]'``), imported only when an MCAP log is
written or read.

Encoding: JSON messages with a JSON Schema per channel (MCAP schema encoding ``jsonschema``,
message encoding ``json``). Chosen over ROS 2 message definitions (``mcap-ros2-support``)
because the channels' fields depend on the run (the sensors' keys, the number of bellows,
what the controller reports in ``info``), and a JSON Schema is generated from the first row
as the CSV header is; Foxglove reads JSON channels natively, plots every numeric field, and
needs no ROS installation or message package. Channel metadata ``softctl.units`` (JSON) gives
each field's SI unit where the log knows it (:func:`softctl.loop.column_units`: ``Pa``, ``s``,
``m``, ``rad``, ``kg``).

Schemas are the subset Foxglove's JSON Schema parser reads: every property has ONE type,
``integer`` (``step`` only: Foxglove reads an integer as uint32, so a count that could be negative
or past 2**32 is a number), ``number``, ``boolean`` or ``string``, and an array has one item type
(``number``) and its exact length. A field's type comes from its value in the first row, as the
CSV header does; a field whose first value is None takes its column's kind: ``status``, ``fault``
and ``extra`` are strings, every other field a number. Foxglove has no ``null`` type and JSON no
NaN or infinity, so:

* a scalar that is missing (None, an empty text) or not finite is left out of the message: every
  field is optional, only ``step`` and ``t`` are required (on ``/loop``, both or neither: the
  final fault row has neither);
* an array with an element that is missing or not finite is left out of that step's message
  (a plot shows a gap there); its numeric elements are kept in ``_cells``;
* a value that does not fit its field's type (text where the first row had a number, a number
  where it had a flag) is kept in ``_cells``; a flag in a number field is 0 or 1, as in CSV.

``_cells`` (optional, a string; named ``__cells`` and so on if a field already has that name:
channel metadata ``softctl.cells``) is JSON text ``{column: value}`` of those cells, so that
:func:`read_mcap` gives back every value the CSV log holds except non-finite numbers, which read
back as NaN (a left-out cell is NaN or empty text, as an empty CSV cell).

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
a run is a ``/loop`` message without ``step`` and ``t``.

:func:`read_mcap` (what :func:`softctl.loop.read_log` calls for ``.mcap``) gives back the same
columns as the CSV log of the same run. Channel metadata ``softctl.columns`` (array channels)
and ``softctl.prefix`` (field channels) say which log column each field is; ``softctl.fields``
names the column of a field that would otherwise be called ``step`` or ``t`` (a controller's
``info["t"]`` is the field ``ctrl_t`` of ``/controller``: every message's own ``step`` and ``t``
keep their meaning).

Message log and publish times are nanoseconds: the wall clock when the log was opened plus
``t``, never decreasing (the final fault row, which has no ``t``, takes its wall time or the
last step's time, whichever is later); the message sequence number is the step.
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


#: fields that are text when their first value is None (module docstring); any other is a number
_TEXT_FIELDS = frozenset({"status", "fault", "extra"})
#: the name of the field of cells the typed fields cannot hold (module docstring)
CELLS = "_cells"
_JSON_SCHEMA = "https://json-schema.org/draft/2020-12/schema"


def _kind(field: str, first) -> str:
    """The JSON Schema type of a field whose value in the first row is ``first``."""
    if isinstance(first, (bool, np.bool_)):
        return "boolean"
    if isinstance(first, (int, float, np.integer, np.floating)):
        return "number"
    if first is None:
        return "string" if field in _TEXT_FIELDS else "number"
    return "string"                     # text, or an object written as its text


def _value(v):
    """A cell as a JSON value, or None when it is missing (None, "", NaN, infinity: JSON has no NaN
    or infinity, and an empty text is an empty cell, as in CSV); numpy scalars as Python, other
    objects as their text."""
    if v is None:
        return None
    if isinstance(v, str):
        return v or None
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    return str(v)


def _typed(kind: str, v):
    """``v`` (a :func:`_value`) as a value of JSON Schema type ``kind``, or None if it
    is None or does not fit (a flag fits a number as 0 or 1, as the CSV log writes it)."""
    if kind == "boolean":
        return v if isinstance(v, bool) else None
    if kind == "number":
        return int(v) if isinstance(v, bool) else v if isinstance(v, (int, float)) else None
    return v if isinstance(v, str) else None


def _free(name: str, taken: set) -> str:
    """``name``, or ``_name``, ``__name`` ... if a field is called so; then taken."""
    while name in taken:
        name = "_" + name
    taken.add(name)
    return name


def _object_schema(topic: str, props: dict, required=("step", "t")) -> bytes:
    """A channel's JSON Schema (module docstring): ``props`` optional but ``required``."""
    schema = {"$schema": _JSON_SCHEMA, "title": f"softctl{topic}", "type": "object", "properties": props}
    if topic == LOOP:           # a step (both), or the final fault row (neither)
        schema["dependentRequired"] = {"step": ["t"], "t": ["step"]}
    else:
        schema["required"] = list(required)
    return json.dumps(schema).encode()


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
        self._last_stamp = self._t0        # log times never go back (a fault row's wall clock can)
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
        from .loop import column_units

        w = self._w
        w.start(profile="", library="softctl")
        self.columns = list(columns)
        taken: dict[str, set] = {}            # per topic, the field names the columns give
        for c in self.columns:
            topic, field, _ = _topic_of(c)
            taken.setdefault(topic, {"step", "t"}).add(field)
        groups: dict[str, dict] = {}
        for c in self.columns:
            topic, field, is_array = _topic_of(c)
            if topic not in groups:
                groups[topic] = {"array": None, "fields": [], "columns": [], "kinds": [], "renamed": {},
                                 "cells": _free(CELLS, taken[topic])}
            g = groups[topic]
            g["columns"].append(c)
            if is_array:
                g["array"] = field
            else:
                if topic != LOOP and field in ("step", "t"):
                    # an info key, sensor key or extra named step or t: every message's own step and
                    # t keep their meaning, the value goes under its column's name
                    field = _free(c, taken[topic])
                    g["renamed"][field] = c
                g["fields"].append(field)
                g["kinds"].append("string" if c == "extra" else _kind(field, first_row.get(c)))
        self._plan = []                     # (channel id, topic, array field or None, columns, fields,
        loop_entry = None                   # their kinds, the cells field)
        units = column_units(self.columns)
        for topic, g in groups.items():
            props = {"step": {"type": "integer"}, "t": {"type": "number"}}
            if g["array"] is not None:
                n = len(g["columns"])
                props[g["array"]] = {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n}
                meta = {"softctl.columns": json.dumps(g["columns"])}
                field_units = {g["array"]: units[g["columns"][0]]} if g["columns"][0] in units else {}
            else:
                props.update({f: {"type": k} for f, k in zip(g["fields"], g["kinds"]) if f not in ("step", "t")})
                meta = {"softctl.prefix": "" if topic == LOOP else _prefix_of(topic)}
                if g["renamed"]:
                    meta["softctl.fields"] = json.dumps(g["renamed"])
                field_units = {f: units[c] for f, c in zip(g["fields"], g["columns"])
                               if c in units and f not in ("step", "t")}
            props[g["cells"]] = {"type": "string"}
            meta["softctl.cells"] = g["cells"]
            meta["softctl.units"] = json.dumps({"t": "s", **field_units})
            sid = w.register_schema(f"softctl{topic.replace('/', '.')}", SCHEMA_ENCODING, _object_schema(topic, props))
            cid = w.register_channel(topic, MESSAGE_ENCODING, sid, meta)
            entry = (cid, topic, g["array"], g["columns"], g["fields"], g["kinds"], g["cells"])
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
            props = {"step": {"type": "integer"}, "t": {"type": "number"}, "x": {"type": "number"},
                     "y": {"type": "number"}, "z": {"type": "number"}, "source": {"type": "string"}}
            sid = w.register_schema("softctl.tip", SCHEMA_ENCODING, _object_schema(TIP, props, ("step", "t", "source")))
            cid = w.register_channel(TIP, MESSAGE_ENCODING, sid, {
                "softctl.derived": "true", "softctl.units": json.dumps({"t": "s", "x": "m", "y": "m", "z": "m"})})
            self._tip = (cid, tip_cols, "truth" if tip_cols[0].startswith("true_") else "sensor")
        w.add_metadata("softctl.log", {"columns": json.dumps(self.columns), "format": "2"})
        self._commit()
        self._ends = [self.file.size, self.file.size]
        self._started = True

    def append(self, vals) -> None:
        """One row: a message per topic, ``/loop`` last, written whole."""
        row = dict(zip(self.columns, vals))
        step, t = row.get("step"), row.get("t")
        head = {} if step is None else {"step": int(step)}
        if _value(t) is not None:           # the final fault row has neither step nor t
            head["t"] = float(t)
        clock = t if isinstance(t, (int, float)) and math.isfinite(t) else row.get("wall") or 0.0
        # a final fault row has no t, and its wall clock may be behind the last step's simulated t
        stamp = max(self._t0 + int(round(float(clock) * 1e9)), self._last_stamp)
        self._last_stamp = stamp
        seq = 0 if step is None else int(step)
        w = self._w
        # a final fault row (step null) is a /loop message only: the other topics have no step there
        for cid, topic, array, cols, fields, kinds, cells in (self._plan if step is not None else ()):
            w.add_message(cid, stamp, _message(head, row, array, cols, fields, kinds, cells), stamp, seq)
        if self._tip is not None and step is not None:
            cid, cols, source = self._tip
            xyz = {a: _typed("number", _value(row.get(c))) for a, c in zip("xyz", cols)}
            msg = {**head, **{a: v for a, v in xyz.items() if v is not None}, "source": source}
            w.add_message(cid, stamp, json.dumps(msg).encode(), stamp, seq)
        cid, topic, array, cols, fields, kinds, cells = self._loop
        w.add_message(cid, stamp, _message(head, row, array, cols, fields, kinds, cells), stamp, seq)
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


def _message(head: dict, row: dict, array, cols, fields, kinds, cells: str) -> bytes:
    """One channel's message of a row: ``head`` (step, t), then the array or the fields that have
    a value of their type; the other cells that have a value go to ``cells`` (module docstring)."""
    msg = dict(head)
    rest = {}
    if array is not None:
        vals = [_value(row.get(c)) for c in cols]
        nums = [_typed("number", v) for v in vals]
        if all(v is not None for v in nums):
            msg[array] = nums
        else:
            rest = {c: v for c, v in zip(cols, vals) if v is not None}
    else:
        for f, c, kind in zip(fields, cols, kinds):
            if c in ("step", "t"):
                continue                    # /loop's: the row's own step and t, in head
            v = _value(row.get(c))
            if v is None:
                continue
            typed = _typed(kind, v)
            if typed is None:
                rest[c] = v
            else:
                msg[f] = typed
    if rest:
        msg[cells] = json.dumps(rest)
    return json.dumps(msg).encode()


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
    cells = meta.get("softctl.cells")       # format 2; format 1 has null for a missing value instead
    if cells in msg:
        into.update(json.loads(msg.pop(cells)))
    if "softctl.columns" in meta:
        cols = json.loads(meta["softctl.columns"])
        arr = next((v for k, v in msg.items() if k not in ("step", "t")), [])
        into.update(zip(cols, arr))
        return
    prefix = meta.get("softctl.prefix", "")
    renamed = json.loads(meta["softctl.fields"]) if "softctl.fields" in meta else {}
    for k, v in msg.items():
        if k in renamed:
            into[renamed[k]] = v
        elif prefix and k in ("step", "t"):
            continue
        else:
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
