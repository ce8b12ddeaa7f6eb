"""Logs from other tools: a spreadsheet's export separated by ';' or tabs (a locale with decimal
commas) is refused naming the separator, not reported as missing the P1 its header shows."""
import csv

import numpy as np
import pytest

from softctl.calibration import read_log
from softctl.errors import FileFormatError
from softctl.models.extensa import BellowsArm

from _cli import run


def _export(path, delimiter, decimal):
    """What a spreadsheet in a German or French locale saves as "CSV": a byte-order mark, CRLF line
    ends, ``delimiter`` between the cells and ``decimal`` as the decimal mark."""
    rng = np.random.default_rng(3)
    arm = BellowsArm()
    with open(path, "w", newline="", encoding="utf-8-sig") as f:
        w = csv.writer(f, delimiter=delimiter, lineterminator="\r\n")
        w.writerow(["t", "P1", "P2", "P3", "P4", "P5", "P6", "length", "alpha", "beta"])
        for k in range(40):
            P = rng.uniform(-50e3, 150e3, 6)
            pose = arm.evaluate(P)
            cells = [0.02 * k, *P, pose.length, pose.alpha, pose.beta]
            w.writerow([f"{v:.6g}".replace(".", decimal) for v in cells])
    return path


@pytest.mark.parametrize("delimiter, shown", [(";", "';'"), ("\t", "tabs")])
def test_a_spreadsheet_export_with_another_separator_is_named(tmp_path, capsys, delimiter, shown):
    path = _export(tmp_path / "bench.csv", delimiter, ",")
    with pytest.raises(FileFormatError) as e:
        read_log(path, BellowsArm())
    assert f"{path} line 1: the header is one column " in str(e.value)
    assert f"the file is separated by {shown}, not commas" in str(e.value)
    code, out, err = run(capsys, "calibrate", "extensa", str(path), "--correction", "--json")
    assert code == 2 and out == ""
    names = ["t", "P1", "P2", "P3", "P4", "P5", "P6", "length", "alpha", "beta"]
    first = (";" if delimiter == ";" else r"\t").join(names)
    assert err == (f"softctl: error: {path} line 1: the header is one column '{first}': the file is separated by "
                   f"{shown}, not commas (a spreadsheet's export?); save it as CSV with ',' between the values and "
                   "'.' as the decimal point\n")


def test_rows_out_of_time_order_are_refused_naming_the_line(tmp_path, capsys):
    """A spreadsheet sorted by a pressure column, or two runs pasted one after the other: the
    fit's time blocks would be pressure ranges, its noise correlation over unrelated rows."""
    timed = _export(tmp_path / "timed.csv", ",", ".")
    assert len(read_log(timed, BellowsArm())) == 40            # in time order it is read
    with open(timed, encoding="utf-8-sig", newline="") as f:
        header, *rows = list(csv.reader(f))
    rows.sort(key=lambda r: float(r[1]))                        # sorted by P1
    by_p1 = tmp_path / "sorted.csv"
    with open(by_p1, "w", newline="") as f:
        csv.writer(f).writerows([header, *rows])
    k = next(i for i in range(1, len(rows)) if float(rows[i][0]) < float(rows[i - 1][0]))
    msg = (f"{by_p1} line {k + 2}, column 1 (t): t = {float(rows[k][0]):g} s comes after t = "
           f"{float(rows[k - 1][0]):g} s (line {k + 1}): the rows are not in time order (sorted by another "
           "column, or two runs in one file?); the fit holds out time blocks of consecutive rows: sort the rows "
           "by t, or give each run as its own log")
    with pytest.raises(FileFormatError) as e:
        read_log(by_p1, BellowsArm())
    assert str(e.value) == msg
    code, out, err = run(capsys, "calibrate", "extensa", str(by_p1), "--correction", "--json")
    assert code == 2 and out == "" and err == f"softctl: error: {msg}\n"
