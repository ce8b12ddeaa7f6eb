"""Malformed calibration logs (softctl.calibration.log): a row cut or short or long, a duplicate
column, a file that is not UTF-8, a Parquet or MCAP file that is not one or is cut short. Each
is a FileFormatError naming the file (and for CSV the 1-based line); the CLI prints one line
on stderr and exits 2. Genuinely empty cells (a sensor with nothing fresh) still read."""
from __future__ import annotations

import numpy as np
import pytest

from _cli import run as _run
from _cli import softctl as _softctl
from softctl.calibration import read_log
from softctl.errors import FileFormatError
from softctl.loop import StepLog
from softctl.models.extensa import BellowsArm

N_ROWS = 40
#: the run loop's columns as StepLog writes them here: step, t, wall, meas_1..6, sens_*, fault, extra
WIDTH = 3 + 6 + 3 + 2


def _write(path, n=N_ROWS, empty_every=7):
    """A small run-loop log through the loop's own writer; every ``empty_every``-th row has no
    fresh length (an empty cell in a full-width row)."""
    log = StepLog(path)
    rng = np.random.default_rng(3)
    for k in range(n):
        row = {"step": k, "t": 0.02 * k, "wall": 0.001 * k}
        for i, p in enumerate(rng.uniform(-50e3, 150e3, 6)):
            row[f"meas_{i + 1}"] = float(p)
        row["sens_length"] = None if k % empty_every == 3 else 0.25 + 1e-3 * k
        row["sens_alpha"] = 0.02
        row["sens_beta"] = 1.0
        row["fault"] = ""
        log.write(row)
    return log.close()


def _lines(path):
    return path.read_bytes().decode().split("\r\n")     # csv.writer ends rows with \r\n


def _put(path, lines, end="\r\n"):
    path.write_bytes("\r\n".join(lines).encode() + end.encode())
    return path


def _cli_error(capsys, path):
    """``softctl calibrate extensa PATH`` in-process: the one stderr line (exit status 2)."""
    code, _, err = _run(capsys, "calibrate", "extensa", str(path))
    assert code == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return err.strip()


def _subprocess_error(path):
    """The same in a subprocess, as a user runs it."""
    p = _softctl("calibrate", "extensa", str(path), timeout=120)
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    return p.stderr.strip()


@pytest.fixture
def good(tmp_path):
    return _write(tmp_path / "cal.csv")


def test_the_writers_log_reads_and_empty_cells_are_counted_as_before(good):
    lines = _lines(good)
    assert len(lines[0].split(",")) == WIDTH and lines[-1] == ""
    log = read_log(good, BellowsArm())
    n_empty = len(range(3, N_ROWS, 7))
    assert len(log) == N_ROWS - n_empty
    assert log.skipped == {"empty": n_empty, "nan": 0}
    assert log.lines[0] == 2 and log.lines[-1] == N_ROWS + 1


def test_a_row_cut_in_the_middle_of_the_file_is_refused_naming_file_and_line(good, tmp_path):
    lines = _lines(good)
    lines[11] = ",".join(lines[11].split(",")[:5])                    # line 12: 5 cells
    short = _put(tmp_path / "shortrow.csv", lines[:-1])
    with pytest.raises(FileFormatError, match=rf"shortrow\.csv line 12: 5 values, expected {WIDTH}$"):
        read_log(short, BellowsArm())
    err = _subprocess_error(short)
    assert f"shortrow.csv line 12: 5 values, expected {WIDTH}" in err


def test_a_row_with_extra_cells_is_refused(good, tmp_path):
    lines = _lines(good)
    lines[7] += ",1,2"                                                 # line 8
    long = _put(tmp_path / "longrow.csv", lines[:-1])
    with pytest.raises(FileFormatError, match=rf"longrow\.csv line 8: {WIDTH + 2} values, expected {WIDTH}$"):
        read_log(long, BellowsArm())


def test_a_long_row_through_the_cli(good, tmp_path, capsys):
    lines = _lines(good)
    lines[7] += ",1,2"
    err = _cli_error(capsys, _put(tmp_path / "longrow.csv", lines[:-1]))
    assert err == f"softctl: error: {tmp_path / 'longrow.csv'} line 8: {WIDTH + 2} values, expected {WIDTH}"


@pytest.mark.parametrize("cut", [100, 250, 777, -3, -6])
def test_a_file_cut_part_way_through_its_last_row_is_refused(good, tmp_path, capsys, cut):
    """Cut like a full disk would (``head -c``): the last row is short and has no line end; the
    message names its line. -3 / -6: the line end and the last cells are gone."""
    data = good.read_bytes()
    size = data.index(b"\r\n") + 500 + cut if cut > 0 else len(data) + cut   # in the rows, or at the end
    cut_file = tmp_path / "cut.csv"
    cut_file.write_bytes(data[:size])
    line = data[:size].count(b"\n") + 1
    with pytest.raises(FileFormatError, match=rf"cut\.csv line {line}: \d+ values, expected {WIDTH}: the last row is cut"):
        read_log(cut_file, BellowsArm())
    err = _cli_error(capsys, cut_file)
    assert f"cut.csv line {line}:" in err


def test_a_run_loop_log_without_its_last_line_end_is_cut(good, tmp_path):
    """Whole cells but no line end: the run loop always writes one, so the row is cut (its
    last value may be part of a number); a hand-written table may end without one."""
    noend = tmp_path / "noend.csv"
    noend.write_bytes(good.read_bytes()[:-2])
    with pytest.raises(FileFormatError, match=rf"noend\.csv line {N_ROWS + 1}: the last row is cut"):
        read_log(noend, BellowsArm())
    hand = tmp_path / "hand.csv"
    hand.write_text("P1,P2,P3,P4,P5,P6,length\n" + "\n".join("0,0,0,0,0,0,0.25" for _ in range(5)))
    assert len(read_log(hand, BellowsArm())) == 5


def test_a_duplicate_column_is_refused_naming_it(good, tmp_path, capsys):
    lines = _lines(good)
    lines[0] = lines[0].replace("meas_2", "meas_1")
    dup = _put(tmp_path / "dup.csv", lines[:-1])
    with pytest.raises(FileFormatError, match=r"dup\.csv line 1: column name 'meas_1' appears twice \(columns 4 and 5\)"):
        read_log(dup, BellowsArm())
    assert "dup.csv line 1: column name 'meas_1' appears twice" in _cli_error(capsys, dup)


def test_a_file_that_is_not_utf8_is_refused_naming_the_line(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_bytes(b"P1,P2\n0,1\n\xff\xfe,0\n")
    with pytest.raises(FileFormatError, match=r"bad\.csv line 3: not UTF-8 text"):
        read_log(bad, BellowsArm())
    err = _subprocess_error(bad)
    assert "bad.csv line 3: not UTF-8 text" in err


def test_a_utf8_byte_order_mark_is_no_part_of_the_first_column(good, tmp_path):
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + good.read_bytes())
    assert len(read_log(bom, BellowsArm())) == len(read_log(good, BellowsArm()))


# -- other formats --------------------------------------------------------------------------

@pytest.fixture
def parquet(tmp_path):
    pytest.importorskip("pyarrow")
    return _write(tmp_path / "cal.parquet")


@pytest.mark.parametrize("content", ["garbage", "empty", "cut"])
def test_a_malformed_parquet_file_is_one_line_naming_it(parquet, tmp_path, capsys, content):
    data = {"garbage": b"not parquet", "empty": b"", "cut": parquet.read_bytes()[:-100]}[content]
    bad = tmp_path / "bad.parquet"
    bad.write_bytes(data)
    with pytest.raises(FileFormatError, match=r"bad\.parquet: not a readable Parquet file"):
        read_log(bad, BellowsArm())
    err = _cli_error(capsys, bad)
    assert err.startswith(f"softctl: error: {bad}: not a readable Parquet file (file size {len(data)} bytes")


def test_a_whole_parquet_log_reads_like_the_csv(parquet, good):
    a, b = read_log(parquet, BellowsArm()), read_log(good, BellowsArm())
    np.testing.assert_allclose(a.pressures, b.pressures)
    assert a.skipped == b.skipped


def test_a_parquet_file_cut_short_through_the_cli(parquet, tmp_path):
    bad = tmp_path / "cut.parquet"
    bad.write_bytes(parquet.read_bytes()[:-100])
    assert f"{bad}: not a readable Parquet file" in _subprocess_error(bad)


@pytest.mark.parametrize("keep", [1, 5, 20, -100, -10])
def test_an_mcap_file_cut_anywhere_is_refused_naming_it(tmp_path, capsys, keep):
    """Cut in the magic, a record header or the summary (where the mcap package raises
    struct.error) as well as in a data record: a FileFormatError naming the file."""
    pytest.importorskip("mcap")
    data = _write(tmp_path / "cal.mcap").read_bytes()
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(data[:keep])
    with pytest.raises(FileFormatError, match=r"cut\.mcap: record at the end of the file is cut"):
        read_log(bad, BellowsArm())
    assert f"{bad}: record at the end of the file is cut" in _cli_error(capsys, bad)
