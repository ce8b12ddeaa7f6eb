"""Bad option values and CSV headers through the real CLI: one line on stderr, exit 2, no traceback.

* seeds of the simulated rig and of the sim sensors (numpy refuses a negative seed with a
  traceback unless softctl checks it first);
* a malformed ``--scheduler`` address of ``softctl design run --executor dask`` (refused
  from its text alone: nothing is connected to);
* ``softctl pose --input``: a header names the columns (any order), a wrong header is
  refused, a pressure outside the limits is named by its file line and column.

Every case runs ``softctl`` in a subprocess (``python -m softctl.cli.main``), as a user runs it.
"""
from __future__ import annotations

import json

import pytest

from _cli import softctl

TIMEOUT = 60
STUDY = "design/studies/extensa_bending_payload.toml"


def _refused(*args, names: tuple[str, ...]):
    """Run ``softctl ARGS``; assert exit 2, one stderr line naming ``names``, no traceback."""
    r = softctl(*args, timeout=TIMEOUT)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout
    lines = r.stderr.splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("softctl: error: ")
    for n in names:
        assert n in lines[0], (n, lines[0])
    return lines[0]


# -- 1. seeds -------------------------------------------------------------------------------------

@pytest.mark.parametrize("args, names", [
    (["track", "extensa", "--duration", "0.5", "--opt", "seed=-1"], ("sim", "seed=-1", ">= 0")),
    (["track", "extensa", "--duration", "0.5", "--opt", "offset_seed=-1"], ("sim", "offset_seed=-1", ">= 0")),
    (["hw", "check", "--opt", "seed=-1"], ("sim", "seed=-1", ">= 0")),
    (["track", "extensa", "--duration", "0.3", "--sensor", "sim-imu", "--sensor-opt", "seed=-1"],
     ("sim-imu", "seed=-1", ">= 0")),
    (["track", "extensa", "--duration", "0.3", "--sensor", "sim-length", "--sensor-opt", "seed=-5"],
     ("sim-length", "seed=-5", ">= 0")),
    (["track", "extensa", "--duration", "0.3", "--opt", "seed=1.5"], ("seed", "1.5")),
], ids=["track-seed", "track-offset-seed", "hw-check-seed", "sim-imu-seed", "sim-length-seed", "seed-fraction"])
def test_negative_or_fractional_seed_is_one_line(args, names):
    line = _refused(*args, names=names)
    assert all(n in line for n in names)


def test_seed_checks_in_python():
    """The same check for callers of the classes (no CLI conversion in between)."""
    from softctl.errors import ParameterError
    from softctl.hardware.sim import SimIMU, SimRig, SimTipTracker

    with pytest.raises(ParameterError, match=r"sim: option seed=-1 must be an integer >= 0"):
        SimRig(seed=-1)
    with pytest.raises(ParameterError, match=r"sim: option offset_seed=2\.5 must be an integer >= 0"):
        SimRig(offset_seed=2.5)
    with pytest.raises(ParameterError, match=r"sim: option seed=True"):
        SimRig(seed=True)
    rig = SimRig(seed=3, offset_seed=2**70)            # big seeds stay exact
    assert rig.seed == 3
    with pytest.raises(ParameterError, match=r"sim-imu: option seed=-2 must be an integer >= 0"):
        SimIMU(rig, seed=-2)
    with pytest.raises(ParameterError, match=r"sim-tip: option seed='x' must be an integer >= 0"):
        SimTipTracker(rig, seed="x")
    assert SimIMU(rig, seed="7").rig is not None       # an integer string, as from a config file


# -- 2. the Dask scheduler address ----------------------------------------------------------------

@pytest.mark.parametrize("address, why", [
    ("notanaddress", "missing :PORT"),
    ("tcp://10.0.0.5", "missing :PORT"),
    ("tcp://10.0.0.5:port", "port 'port'"),
    ("tcp://10.0.0.5:0", "1..65535"),
    ("tcp://10.0.0.5:70000", "1..65535"),
    ("tcp://:8786", "missing HOST"),
    ("http://10.0.0.5:8786", "unknown scheme 'http'"),
    ("::1:8786", "brackets"),
    ("", "empty"),
])
def test_malformed_scheduler_address_is_one_line(address, why):
    line = _refused("design", "run", STUDY, "--executor", "dask", "--scheduler", address,
                    names=(f"--scheduler {address!r}", why, "tcp://HOST:PORT"))
    assert "connect" not in line                      # refused from its text, not by a connection


def test_scheduler_address_forms():
    """Dask's address forms pass the check (nothing connects: only the text is checked)."""
    from design.executors import TaskRunner, check_scheduler_address
    from softctl.errors import InputError

    for good in ("tcp://127.0.0.1:8786", "127.0.0.1:8786", "tls://sched.lab:8786", "tcp://[::1]:8786",
                 "ws://host:1"):
        assert check_scheduler_address(good) == good
    with pytest.raises(InputError, match=r"'tcp://h:1/x'.*expected tcp://HOST:PORT"):
        TaskRunner("dask", 2, "tcp://h:1/x")


# -- 3. pose --input: header by name, the line of a bad cell ---------------------------------------

def _pose(*args):
    r = softctl("pose", "extensa", "--unit", "kPa", "--json", *args, timeout=TIMEOUT)
    assert r.returncode == 0, r.stderr
    return [json.loads(x) for x in r.stdout.splitlines()]


def test_reversed_header_takes_columns_by_name(tmp_path):
    f = tmp_path / "rev.csv"
    f.write_text("P6,P5,P4,P3,P2,P1\n150,0,0,0,0,0\n0,0,0,0,20,80\n")
    got = _pose("--input", str(f))
    want = _pose("--pressures", "0,0,0,0,0,150") + _pose("--pressures", "80,20,0,0,0,0")
    assert got == want
    assert got != _pose("--pressures", "150,0,0,0,0,0")


def test_no_header_keeps_the_order_p1_to_pn(tmp_path):
    f = tmp_path / "plain.csv"
    f.write_text("150,0,0,0,0,0\n")
    assert _pose("--input", str(f)) == _pose("--pressures", "150,0,0,0,0,0")


def test_header_in_order_as_before(tmp_path):
    f = tmp_path / "ordered.csv"
    f.write_text("P1,P2,P3,P4,P5,P6\n150,0,0,0,0,0\n")
    assert _pose("--input", str(f)) == _pose("--pressures", "150,0,0,0,0,0")


@pytest.mark.parametrize("header, names", [
    ("P6,P5,P4,P3,P2,P7", ("'P7'", "column 6")),
    ("P1,P2,P3,P4,P5,P1", ("'P1'", "twice")),
    ("P1,P2,P3,P4,P5,p6", ("'p6'",)),
    ("P1,P2,P3,P4,P5", ("'P6'", "no column")),
], ids=["unknown", "duplicated", "wrong-case", "missing"])
def test_bad_header_is_one_line(tmp_path, header, names):
    f = tmp_path / "bad.csv"
    f.write_text(header + "\n" + ",".join(["0"] * len(header.split(","))) + "\n")
    line = _refused("pose", "extensa", "--input", str(f), names=(str(f), "line 1", *names))
    assert line.endswith("expected the extensa pressure labels P1, P2, P3, P4, P5, P6 (in any order)"), line


def test_out_of_range_cell_names_its_line_and_column(tmp_path):
    f = tmp_path / "range.csv"
    f.write_text("P6,P5,P4,P3,P2,P1\n0,0,0,0,0,0\n\n0,0,900,0,0,0\n")
    line = _refused("pose", "extensa", "--input", str(f), "--unit", "kPa", names=(str(f),))
    assert line == (f"softctl: error: {f} line 4, column 3: pressure P4 = 900 kPa (900000 Pa) is outside the "
                    "limits [-100000, 200000] Pa"), line
    g = tmp_path / "range_plain.csv"
    g.write_text("0,0,0,0,0,0\n0,0,0,0,0,1e300\n")
    line = _refused("pose", "extensa", "--input", str(g), names=(str(g),))
    assert f"{g} line 2, column 6: pressure P6 = 1e+300 Pa is outside the limits" in line, line
