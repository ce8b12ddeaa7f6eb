"""Run logs as the lab's tools read them: the MCAP with the ``mcap`` package's reader (as Foxglove
reads it), the Parquet log with pandas and pyarrow, and softctl's own ``read_log`` for the round
trip (what calibration reads)."""
from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

from softctl.hardware import build_plant
from softctl.loop import read_log, run_loop

pytest.importorskip("mcap")

#: columns that hold wall-clock timings: differ between two runs of the same simulation
TIMING = {"wall", "est_time", "ctrl_time", "plant_time", "compute_time", "lateness", "miss"}


class Const:
    """Constant pressures; its info carries keys named as the messages' own ``t`` and ``step``."""

    def __init__(self, info=None):
        self.info = {}
        self.k = 0
        self._info = info or {}

    def make_step(self, x):
        self.k += 1
        self.info = {"status": "solved", **{key: f(self.k) for key, f in self._info.items()}}
        return np.full(6, 30e3)


def _plant():
    return build_plant("sim", {"seed": "3"}, ["sim-length", "sim-imu"], rate=100)


def _messages(path):
    """``(summary, [(topic, log_time, publish_time, sequence, message)])`` in file order."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        out = [(ch.topic, m.log_time, m.publish_time, m.sequence, json.loads(m.data))
               for _, ch, m in reader.iter_messages(log_time_order=False)]
    return summary, out


def test_a_final_fault_row_is_one_loop_message_and_log_time_never_goes_back(tmp_path):
    """A fault that is not in a step's row (here an observer that fails after step 9 was logged)
    ends the log with a fault row: one ``/loop`` message without step and t (no empty message on
    every other topic, so each of them has exactly one message per step) and a log time not
    before the last step's, although the row has no ``t`` and its wall clock is behind the
    simulated time."""
    def observer(row):
        if row["step"] == 9:
            raise RuntimeError("observer failed")

    path = tmp_path / "f.mcap"
    with pytest.raises(RuntimeError, match="observer failed"):
        run_loop(_plant(), Const(), steps=50, log=path, observer=observer)
    summary, msgs = _messages(path)
    counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    assert counts.pop("/loop") == 11
    assert counts and set(counts.values()) == {10}, counts
    loop = [m for topic, *_, m in msgs if topic == "/loop"]
    assert [m.get("step") for m in loop] == list(range(10)) + [None]
    assert loop[-1]["fault"] == "RuntimeError: observer failed" and "t" not in loop[-1] and "step" not in loop[-1]
    times = [lt for _, lt, *_ in msgs]
    assert all(b >= a for a, b in zip(times, times[1:])), "log times go back"
    assert all(lt == pt for _, lt, pt, *_ in msgs)
    steps = [lt for topic, lt, _, _, m in msgs if topic == "/loop" and "step" in m]
    np.testing.assert_allclose(np.diff(steps), 1e7, atol=1)                  # 10 ms steps, in ns
    d = read_log(path)
    assert d["step"][:10].tolist() == list(range(10)) and np.isnan(d["step"][10])
    assert d["fault"].tolist() == [""] * 10 + ["RuntimeError: observer failed"]


def test_a_fault_row_written_directly_keeps_the_log_time_monotone(tmp_path):
    """The writer itself: a fault row whose wall time is earlier than the last step's loop time
    (a simulated run is faster than real time) is stamped no earlier than that step."""
    from mcap.reader import make_reader

    from softctl.mcap_log import McapRows

    rows = McapRows(tmp_path / "w.mcap")
    cols = ["step", "t", "wall", "meas_1", "fault", "extra"]
    rows.start(cols, {"step": 0, "t": 0.0, "wall": 0.0, "meas_1": 1.0, "fault": None})
    for k in range(5):
        rows.append([k, 0.5 * k, 1e-3 * k, 1e3 * k, None, ""])
    rows.append([None, None, 6e-3, None, "SafetyError: stop", ""])
    rows.close()
    with open(tmp_path / "w.mcap", "rb") as f:
        msgs = [(ch.topic, m.log_time, json.loads(m.data)) for _, ch, m in make_reader(f).iter_messages(
            log_time_order=False)]
    loop = [(lt, m) for topic, lt, m in msgs if topic == "/loop"]
    assert [m.get("step") for _, m in loop] == [0, 1, 2, 3, 4, None]
    assert loop[-1][0] >= loop[-2][0] and loop[-2][0] - loop[0][0] == 2_000_000_000
    assert [m["step"] for topic, _, m in msgs if topic == "/pressure/measured"] == [0, 1, 2, 3, 4]


def test_info_keys_named_t_or_step_keep_their_values_and_the_messages_their_step(tmp_path):
    """A controller reporting ``info["t"]`` (its own clock) and ``info["step"]`` (an iteration):
    in MCAP each ``/controller`` message still carries the loop's step and t, the info values are
    fields of their own, and ``read_log`` gives the CSV log's ``ctrl_t`` and ``ctrl_step``."""
    info = {"t": lambda k: 100.0 + k, "step": lambda k: 7 * k}
    run_loop(_plant(), Const(info), steps=8, log=tmp_path / "run.csv")
    run_loop(_plant(), Const(info), steps=8, log=tmp_path / "run.mcap")
    a, b = read_log(tmp_path / "run.csv"), read_log(tmp_path / "run.mcap")
    assert list(a) == list(b)
    np.testing.assert_array_equal(a["ctrl_t"], 101.0 + np.arange(8))
    for k in a:
        if k in TIMING:
            continue
        if a[k].dtype.kind == "f":
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        else:
            assert a[k].tolist() == b[k].tolist(), k
    _, msgs = _messages(tmp_path / "run.mcap")
    ctrl = [m for topic, *_, m in msgs if topic == "/controller"]
    assert [m["step"] for m in ctrl] == list(range(8))
    assert [m["t"] for m in ctrl] == pytest.approx(0.01 * np.arange(8))
    assert [m["ctrl_t"] for m in ctrl] == [101.0 + k for k in range(8)]
    assert [m["ctrl_step"] for m in ctrl] == [7 * (k + 1) for k in range(8)]


def test_parquet_and_mcap_logs_say_the_unit_of_each_column(tmp_path):
    """pandas reads the Parquet log's units from its attrs (the file's ``PANDAS_ATTRS``), pyarrow
    from each field; the MCAP channels say theirs in their metadata; the values round-trip to the
    CSV log's. pandas is not among the test dependencies: where it is installed, its own reader
    is checked too."""
    pq = pytest.importorskip("pyarrow.parquet")
    run_loop(_plant(), Const(), steps=6, log=tmp_path / "run.parquet")
    run_loop(_plant(), Const(), steps=6, log=tmp_path / "run.csv")
    run_loop(_plant(), Const(), steps=6, log=tmp_path / "run.mcap")
    units = json.loads(pq.read_schema(tmp_path / "run.parquet").metadata[b"PANDAS_ATTRS"])["units"]
    if importlib.util.find_spec("pandas") is not None:
        import pandas as pd

        assert pd.read_parquet(tmp_path / "run.parquet").attrs["units"] == units
    assert {c: units[c] for c in ("t", "meas_1", "sent_6", "cmd_3", "est_p_2", "true_p_4")} == {
        "t": "s", "meas_1": "Pa", "sent_6": "Pa", "cmd_3": "Pa", "est_p_2": "Pa", "true_p_4": "Pa"}
    assert {c: units[c] for c in ("sens_length", "sens_alpha", "true_x", "est_payload", "compute_time")} == {
        "sens_length": "m", "sens_alpha": "rad", "true_x": "m", "est_payload": "kg", "compute_time": "s"}
    assert "step" not in units and "ctrl_status" not in units and "ref_1" not in units
    schema = pq.read_schema(tmp_path / "run.parquet")
    assert schema.field("meas_1").metadata == {b"unit": b"Pa"}
    assert json.loads(schema.metadata[b"softctl.units"]) == units
    csv, parquet = read_log(tmp_path / "run.csv"), read_log(tmp_path / "run.parquet")
    for k in csv:
        if k not in TIMING and csv[k].dtype.kind == "f":
            np.testing.assert_array_equal(csv[k], parquet[k], err_msg=k)
    summary, _ = _messages(tmp_path / "run.mcap")
    meta = {c.topic: json.loads(c.metadata["softctl.units"]) for c in summary.channels.values()}
    assert meta["/pressure/measured"] == {"t": "s", "pressure": "Pa"}
    assert meta["/sensors"] == {"t": "s", "length": "m", "alpha": "rad", "beta": "rad"}
    assert meta["/estimate"] == {"t": "s", "payload": "kg", "payload_std": "kg"}
    assert meta["/tip"] == {"t": "s", "x": "m", "y": "m", "z": "m"}
