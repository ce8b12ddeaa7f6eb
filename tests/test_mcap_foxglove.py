"""MCAP run logs as Foxglove reads them: every channel's JSON Schema is one that Foxglove's
schema parser accepts, and every message conforms to its channel's schema (no NaN, no null, a
missing or non-finite value left out), while ``read_log`` still gives the CSV log's columns."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from softctl.cli.main import main
from softctl.hardware import build_plant
from softctl.loop import StepLog, read_log, run_loop

pytest.importorskip("mcap")

#: columns that hold wall-clock timings: differ between two runs of the same simulation
TIMING = {"wall", "est_time", "ctrl_time", "plant_time", "compute_time", "lateness", "miss"}

#: the JSON Schema types Foxglove maps to a field type (property and array item)
_FOXGLOVE_TYPES = ("boolean", "string", "number", "integer", "object")


def _foxglove_problems(schema, where: str = "") -> list[str]:
    """Why Foxglove's JSON Schema parser would refuse ``schema`` (empty: it is accepted).

    The rules of ``parseJsonSchema`` in foxglove/studio, packages/mcap-support/src/parseJsonSchema.ts
    at commit 9abf66535509a1bc62df53a3508e627415a620e3 (the same in lichtblick-suite/lichtblick):
    the schema is ``"type": "object"`` with ``properties``; each property either has ``oneOf``
    alternatives that all have a number ``const``, or ONE string ``type``: ``boolean``,
    ``string`` (``contentEncoding`` absent or ``base64``), ``number``, ``integer``, ``object``
    (the same rules, recursively) or ``array``, whose ``items`` has one of the types ``boolean``,
    ``string`` (no ``contentEncoding``), ``number``, ``integer`` or ``object`` (recursively).
    Anything else (a list of types, no type, ``null``) is "Unsupported type".
    """
    if not isinstance(schema, dict) or schema.get("type") != "object":
        return [f"{where or 'schema'}: type is {schema.get('type') if isinstance(schema, dict) else schema!r}, "
                "not 'object'"]
    if not isinstance(schema.get("properties"), dict):
        return [f"{where or 'schema'}: no properties"]
    out = []
    for name, prop in schema["properties"].items():
        at = f"{where}.{name}" if where else name
        if not isinstance(prop, dict):
            out.append(f"{at}: not a schema ({prop!r})")
            continue
        if isinstance(prop.get("oneOf"), list):
            if not all(isinstance(a, dict) and isinstance(a.get("const"), (int, float))
                       and not isinstance(a.get("const"), bool) for a in prop["oneOf"]):
                out.append(f"{at}: oneOf alternatives must have number values")
            continue
        kind = prop.get("type")
        if kind == "string":
            if prop.get("contentEncoding") not in (None, "base64"):
                out.append(f"{at}: unsupported contentEncoding {prop['contentEncoding']!r}")
        elif kind == "object":
            out += _foxglove_problems(prop, at)
        elif kind == "array":
            items = prop.get("items")
            item_kind = items.get("type") if isinstance(items, dict) else None
            if item_kind not in _FOXGLOVE_TYPES:
                out.append(f"{at}: unsupported type {item_kind!r} for array item")
            elif item_kind == "string" and items.get("contentEncoding") is not None:
                out.append(f"{at}: unsupported contentEncoding for array item")
            elif item_kind == "object":
                out += _foxglove_problems(items, at)
        elif kind not in ("boolean", "number", "integer"):
            out.append(f"{at}: unsupported type {kind!r}")
    return out


def _fits(kind: str, v) -> bool:
    """``v`` (parsed JSON) is of JSON Schema type ``kind``; an ``integer`` also fits Foxglove's
    uint32, which is what Foxglove reads it as."""
    if kind == "boolean":
        return isinstance(v, bool)
    if kind == "string":
        return isinstance(v, str)
    if kind == "number":
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    if kind == "integer":
        return isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 2 ** 32
    if kind == "object":
        return isinstance(v, dict)
    if kind == "array":
        return isinstance(v, list)
    return False


def _message_problems(schema: dict, msg, where: str = "") -> list[str]:
    """Why ``msg`` does not conform to ``schema``: the JSON Schema keywords softctl's schemas use
    (``type``, ``properties``, ``required``, ``dependentRequired``, ``items``, ``minItems``,
    ``maxItems``), and no key that is not a declared property (Foxglove's datatypes would not
    show it)."""
    at = where or "message"
    kind = schema.get("type")
    if not isinstance(kind, str) or not _fits(kind, msg):
        return [f"{at}: {msg!r} is not of type {kind!r}"]
    out = []
    if kind == "object":
        props = schema.get("properties", {})
        out += [f"{at}: {k!r} is required" for k in schema.get("required", []) if k not in msg]
        out += [f"{at}: {k!r} is required with {key!r}" for key, ks in schema.get("dependentRequired", {}).items()
                if key in msg for k in ks if k not in msg]
        out += [f"{at}: {k!r} is not a declared property" for k in msg if k not in props]
        for k, v in msg.items():
            if k in props:
                out += _message_problems(props[k], v, f"{at}.{k}")
    if kind == "array":
        if not schema.get("minItems", 0) <= len(msg) <= schema.get("maxItems", len(msg)):
            out.append(f"{at}: {len(msg)} items, not {schema.get('minItems')}..{schema.get('maxItems')}")
        for j, v in enumerate(msg):
            out += _message_problems(schema["items"], v, f"{at}[{j}]")
    return out


def _no_constant(name):
    raise ValueError(f"{name} in a JSON message (JSON has no NaN or infinity)")


def _foxglove_read(path):
    """``({topic: schema}, {topic: [message]}, {topic: (message encoding, schema encoding)})`` of
    an MCAP log, as Foxglove gets them (a message with NaN or Infinity is refused)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = summary.channels.values()
        schemas = {c.topic: json.loads(summary.schemas[c.schema_id].data) for c in channels}
        encodings = {c.topic: (c.message_encoding, summary.schemas[c.schema_id].encoding) for c in channels}
        msgs: dict[str, list] = {t: [] for t in schemas}
        for _, ch, m in reader.iter_messages(log_time_order=False):
            msgs[ch.topic].append(json.loads(m.data, parse_constant=_no_constant))
    return schemas, msgs, encodings


def _problems(path) -> list[str]:
    """Every channel Foxglove would not read as JSON with a JSON Schema, every schema its parser
    would refuse and every message that does not conform, by topic."""
    schemas, msgs, encodings = _foxglove_read(path)
    out = [f"{t}: encodings {e}" for t, e in encodings.items() if e != ("json", "jsonschema")]
    out += [f"{t} schema: {p}" for t, s in schemas.items() for p in _foxglove_problems(s)]
    for t, ms in msgs.items():
        for m in ms:
            out += [f"{t} step {m.get('step')}: {p}" for p in _message_problems(schemas[t], m)]
    return out


def test_the_checker_refuses_what_foxglove_refuses():
    """The rule function itself (so the tests below can fail): type lists, a missing type,
    ``null``, an array without a single item type, an object without properties."""
    ok = {"type": "object", "properties": {
        "a": {"type": "number"}, "b": {"type": "string", "contentEncoding": "base64"},
        "c": {"type": "array", "items": {"type": "integer"}},
        "d": {"type": "object", "properties": {"e": {"type": "boolean"}}},
        "f": {"oneOf": [{"title": "A", "const": 1}, {"title": "B", "const": 2}]}}}
    assert _foxglove_problems(ok) == []
    bad = {"list": {"type": ["number", "null"]}, "none": {}, "null": {"type": "null"},
           "items": {"type": "array", "items": {"type": ["number", "null"]}}, "noitems": {"type": "array"},
           "noprops": {"type": "object"}, "enc": {"type": "string", "contentEncoding": "hex"}}
    for name, prop in bad.items():
        assert _foxglove_problems({"type": "object", "properties": {name: prop}}), name
    schema = {"type": "object", "properties": {"step": {"type": "integer"}, "v": {"type": "number"}},
              "required": ["step"]}
    assert _message_problems(schema, {"step": 3, "v": 0.5}) == []
    for msg in ({"v": 0.5}, {"step": -1}, {"step": 2 ** 32}, {"step": 1, "v": None}, {"step": 1, "w": 1.0},
                {"step": 1, "v": True}):
        assert _message_problems(schema, msg), msg
    both = {"type": "object", "properties": {"step": {"type": "integer"}, "t": {"type": "number"}},
            "dependentRequired": {"step": ["t"], "t": ["step"]}}
    assert _message_problems(both, {}) == [] and _message_problems(both, {"step": 1})


def test_every_channel_of_a_softctl_track_log_is_read_by_foxglove(tmp_path, capsys):
    """``softctl track extensa --log run.mcap``: Foxglove accepts every channel's schema and
    every message conforms to it (the first step's payload_std, not yet estimated, is left out)."""
    log = tmp_path / "run.mcap"
    with pytest.raises(SystemExit) as ex:
        main(["track", "extensa", "--duration", "0.2", "--log", str(log), "--json"])
    assert ex.value.code == 0, capsys.readouterr().err
    schemas, msgs, _ = _foxglove_read(log)
    assert {"/pressure/command", "/pressure/sent", "/pressure/measured", "/estimate", "/estimate/pressure",
            "/reference", "/tip", "/controller", "/truth", "/loop"} <= set(schemas)
    assert _problems(log) == []
    assert all(len(m) == 10 for m in msgs.values())
    loop = schemas["/loop"]["properties"]
    assert (loop["step"], loop["fault"], loop["miss"]) == ({"type": "integer"}, {"type": "string"},
                                                           {"type": "boolean"})
    assert "payload_std" not in msgs["/estimate"][0] and "fault" not in msgs["/loop"][0]
    d = read_log(log)
    assert np.isnan(d["est_payload_std"][0]) and np.isnan(d["fault"]).all()     # as an empty CSV column


class InfoLater:
    """Constant pressures; the first step's info has no status and no gain (None), later ones a
    status, a gain, a non-finite residual and an iteration count."""

    def __init__(self):
        self.k = 0
        self.info = {}

    def make_step(self, x):
        self.k += 1
        first = self.k == 1
        self.info = {"status": None if first else "solved", "gain": None if first else 0.5 * self.k,
                     "residual": math.inf if self.k % 3 == 0 else 1e-3 * self.k, "iterations": self.k}
        return np.full(6, 30e3)


def _reference(t):
    """Tip x, y, z, m; z is NaN from 0.05 s on (a reference cut short)."""
    t = np.asarray(t, float)
    return np.stack([0 * t, 0.01 + 0 * t, np.where(t < 0.05 - 1e-9, 0.3, np.nan)], axis=1)


def _observer(row):
    if row["step"] == 7:
        raise RuntimeError("observer failed")


def _run(path):
    plant = build_plant("sim", {"seed": "2"}, ["sim-length", "sim-imu"], rate=100)
    with pytest.raises(RuntimeError, match="observer failed"):
        run_loop(plant, InfoLater(), steps=20, log=path, reference=_reference, observer=_observer)


def test_missing_and_non_finite_values_are_left_out_and_read_back_as_in_the_csv_log(tmp_path):
    """Fields first None get their column's type (status: string, gain: number); a missing or
    non-finite scalar and an array with a non-finite element are left out of the message; the
    final fault row is a ``/loop`` message without step and t. ``read_log`` gives the columns of
    the CSV log of the same run."""
    _run(tmp_path / "run.mcap")
    _run(tmp_path / "run.csv")
    assert _problems(tmp_path / "run.mcap") == []
    schemas, msgs, _ = _foxglove_read(tmp_path / "run.mcap")
    ctrl = schemas["/controller"]["properties"]
    assert (ctrl["status"], ctrl["gain"], ctrl["residual"]) == ({"type": "string"}, {"type": "number"},
                                                               {"type": "number"})
    assert schemas["/reference"]["properties"]["value"]["items"] == {"type": "number"}
    c = msgs["/controller"]
    assert "status" not in c[0] and "gain" not in c[0] and (c[1]["status"], c[1]["gain"]) == ("solved", 1.0)
    assert "residual" not in c[2] and c[3]["residual"] == pytest.approx(4e-3)
    assert [m["value"] for m in msgs["/reference"][:5]] == [[0.0, 0.01, 0.3]] * 5
    assert all("value" not in m for m in msgs["/reference"][5:])
    loop = msgs["/loop"]
    assert [m.get("step") for m in loop] == list(range(8)) + [None]
    assert "t" not in loop[-1] and loop[-1]["fault"] == "RuntimeError: observer failed"
    a, b = read_log(tmp_path / "run.csv"), read_log(tmp_path / "run.mcap")
    assert list(a) == list(b)
    for k in a:
        if k in TIMING:
            continue
        assert a[k].dtype.kind == b[k].dtype.kind, k
        if a[k].dtype.kind == "f":             # JSON has no infinity: left out, read as NaN
            np.testing.assert_array_equal(np.where(np.isfinite(a[k]), a[k], np.nan), b[k], err_msg=k)
        else:
            assert a[k].tolist() == b[k].tolist(), k
    assert b["ref_1"][5:8].tolist() == [0.0] * 3 and np.isnan(b["ref_3"][5:8]).all()
    assert np.isinf(a["ctrl_residual"][2]) and np.isnan(b["ctrl_residual"][2])


def test_a_value_that_does_not_fit_its_field_keeps_its_value(tmp_path):
    """A field's type comes from the first row; a later value of another type (text where the
    first row had a number, a number where it had a flag or none at all) still conforms and reads
    back as the CSV log of the same rows reads it."""
    cols = ["step", "t", "ctrl_status", "ctrl_note", "ctrl_flag", "sens_q", "meas_1", "meas_2"]
    first = {"step": 0, "t": 0.0, "ctrl_status": None, "ctrl_note": 1.5, "ctrl_flag": True, "sens_q": None,
             "meas_1": 1.0, "meas_2": 2.0}
    later = [{"step": 1, "t": 0.1, "ctrl_status": "ok", "ctrl_note": "diverged", "ctrl_flag": 2.5, "sens_q": 4,
              "meas_1": math.nan, "meas_2": 3.0},
             {"step": 2, "t": 0.2, "ctrl_status": 7, "ctrl_note": 2.0, "ctrl_flag": False, "sens_q": "bad",
              "meas_1": 5.0, "meas_2": -math.inf}]
    for name in ("rows.csv", "rows.mcap"):
        log = StepLog(tmp_path / name)
        for row in [first, *later]:
            log.write({c: row[c] for c in cols})
        log.write_fault("SafetyError: stop", 0.3)
        log.close()
    assert _problems(tmp_path / "rows.mcap") == []
    a, b = read_log(tmp_path / "rows.csv"), read_log(tmp_path / "rows.mcap")
    assert list(a) == list(b) == cols + ["extra"]
    for k in a:
        assert a[k].dtype.kind == b[k].dtype.kind, k
        if a[k].dtype.kind == "f":             # JSON has no infinity: left out, read as NaN
            np.testing.assert_array_equal(np.where(np.isfinite(a[k]), a[k], np.nan), b[k], err_msg=k)
        else:
            assert a[k].tolist() == b[k].tolist(), k
    assert b["ctrl_note"].tolist() == ["1.5", "diverged", "2.0", ""]
    np.testing.assert_array_equal(b["meas_1"], [1.0, np.nan, 5.0, np.nan])
    np.testing.assert_array_equal(b["meas_2"], [2.0, 3.0, np.nan, np.nan])
