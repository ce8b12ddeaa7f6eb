"""MCAP run logs: read with the mcap package's own reader, the same columns as the CSV log of the
same run, typed JSON schemas, and the CSV log's row-integrity rules."""
from __future__ import annotations

import json

import numpy as np
import pytest

from softctl.errors import FileFormatError
from softctl.hardware import build_plant
from softctl.loop import read_log, run_loop

pytest.importorskip("mcap")

#: columns that hold wall-clock timings: differ between two runs of the same simulation
TIMING = {"wall", "est_time", "ctrl_time", "plant_time", "compute_time", "lateness", "miss"}


class Const:
    def __init__(self):
        self.info = {}

    def make_step(self, x):
        self.info = {"status": "solved", "solve_time": 2e-4, "fallback": False, "iterations": 3}
        return np.full(6, 30e3)


def _run(path, steps=40, **kw):
    plant = build_plant("sim", {"seed": "1"}, ["sim-length", "sim-imu", "sim-tip"], rate=100)
    ref = lambda t: np.stack([0 * t, 0 * t, 0.3 + 0 * t], axis=1)  # noqa: E731
    return run_loop(plant, Const(), steps=steps, log=path, reference=ref, **kw)


def test_mcap_log_reads_back_as_the_csv_log_of_the_same_run(tmp_path):
    _run(tmp_path / "run.csv")
    _run(tmp_path / "run.mcap")
    a, b = read_log(tmp_path / "run.csv"), read_log(tmp_path / "run.mcap")
    assert list(a) == list(b)                                  # the same columns, in order
    for k in a:
        if k in TIMING:
            continue
        assert a[k].dtype.kind == b[k].dtype.kind, k
        if a[k].dtype.kind == "f":
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        else:
            assert a[k].tolist() == b[k].tolist(), k


def test_mcap_log_is_read_by_the_mcap_reader_with_typed_schemas(tmp_path):
    from mcap.reader import make_reader

    path = tmp_path / "run.mcap"
    _run(path, steps=25)
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert {"/pressure/command", "/pressure/sent", "/pressure/measured", "/sensors", "/estimate",
                "/estimate/pressure", "/reference", "/tip", "/controller", "/truth", "/loop"} <= set(topics)
        assert all(c.message_encoding == "json" for c in topics.values())
        schemas = {s.id: s for s in summary.schemas.values()}
        assert {s.encoding for s in schemas.values()} == {"jsonschema"}
        sens = json.loads(schemas[topics["/sensors"].schema_id].data)
        assert sens["properties"]["length"] == {"type": "number"} and sens["required"] == ["step", "t"]
        assert set(sens["properties"]) == {"step", "t", "length", "alpha", "beta", "x", "y", "z", "_cells"}
        cmd = json.loads(schemas[topics["/pressure/command"].schema_id].data)["properties"]["pressure"]
        assert (cmd["minItems"], cmd["maxItems"], cmd["type"], cmd["items"]) == (6, 6, "array", {"type": "number"})
        ctrl = json.loads(schemas[topics["/controller"].schema_id].data)["properties"]
        assert ctrl["status"] == {"type": "string"} and ctrl["fallback"] == {"type": "boolean"}
        assert ctrl["iterations"] == {"type": "number"}         # Foxglove reads an integer as uint32
        assert summary.statistics.message_count == 25 * len(topics)
        by_topic: dict[str, list] = {}
        for _, ch, msg in reader.iter_messages():
            by_topic.setdefault(ch.topic, []).append(json.loads(msg.data))
    csv = _run(tmp_path / "run.csv", steps=25).load_log()
    sent = np.array([m["pressure"] for m in by_topic["/pressure/sent"]])
    np.testing.assert_array_equal(sent[:, 0], csv["sent_1"])
    assert [m["step"] for m in by_topic["/loop"]] == list(range(25))
    assert by_topic["/controller"][0] == {"step": 0, "t": 0.0, "status": "solved", "solve_time": 2e-4,
                                          "fallback": False, "iterations": 3}
    tip = by_topic["/tip"][-1]
    assert tip["source"] == "truth" and tip["z"] == pytest.approx(csv["true_z"][-1])
    assert by_topic["/reference"][1]["value"] == [0.0, 0.0, 0.3]


def test_a_cut_mcap_log_is_refused_naming_the_last_complete_step(tmp_path):
    path = tmp_path / "run.mcap"
    _run(path, steps=20)
    data = path.read_bytes()
    d = read_log(path)
    assert len(d["step"]) == 20
    # the summary cut off (a killed process): the steps are whole, still readable
    cut = tmp_path / "nosummary.mcap"
    cut.write_bytes(data[:_last_loop_end(data)])
    assert len(read_log(cut)["step"]) == 20
    # cut inside a record: refused, naming the last complete step
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(data[:_last_loop_end(data) - 7])
    with pytest.raises(FileFormatError, match="cut .*the last complete step is 18"):
        read_log(bad)


def _last_loop_end(data: bytes) -> int:
    """Offset just past the last /loop message record (walk the records)."""
    import struct

    pos, last, loop_channel = 8, 0, None
    while pos + 9 <= len(data):
        op, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        body = data[pos + 9:pos + 9 + length]
        if op == 0x04:                        # channel: id, schema id, topic
            cid = struct.unpack_from("<H", body, 0)[0]
            n = struct.unpack_from("<I", body, 4)[0]
            if body[8:8 + n] == b"/loop":
                loop_channel = cid
        elif op == 0x05 and struct.unpack_from("<H", body, 0)[0] == loop_channel:
            last = pos + 9 + length
        elif op == 0x0F:
            break
        pos += 9 + length
    return last


def test_an_mcap_run_that_faults_ends_with_a_fault_message(tmp_path):
    from _hw_doubles import FakeClock, RecordingController
    from softctl.hardware import HardwarePlant, SafetyConfig

    rec = RecordingController(3, clock=FakeClock(), advance=True, fail_write_after=5)
    plant = HardwarePlant(rec, rate=100, safety=SafetyConfig(thread=False))

    class Ctrl:
        def make_step(self, x):
            return np.full(3, 1e3)

    with pytest.raises(ConnectionError):
        run_loop(plant, Ctrl(), steps=20, log=tmp_path / "f.mcap")
    d = read_log(tmp_path / "f.mcap")
    assert d["step"].tolist() == list(range(6))
    assert d["fault"][-1].startswith("ConnectionError") and all(f == "" for f in d["fault"][:-1])
