"""``calibrate run --json`` stopped by Ctrl-C (SIGINT): the rig is vented, the log of what ran is
kept whole, and stdout still carries one JSON object saying so (as ``hw identify --json`` does), so
a program reading the pipe learns that the run stopped and which logs it left."""
import json
import re
import subprocess
import sys

from _cli import interrupt_when

from softctl.calibration import read_log
from softctl.models.extensa import BellowsArm


def test_an_interrupted_calibration_run_prints_what_ran_and_keeps_its_log(tmp_path):
    log = tmp_path / "cal-1.csv"
    p = subprocess.Popen([sys.executable, "-m", "softctl.cli.main", "calibrate", "run", "extensa", "--controller",
                          "sim", "--sensor", "sim-length", "--sensor", "sim-imu", "--duration", "600", "--log",
                          "cal.csv", "--out", "arm.toml", "--json"], cwd=tmp_path, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    # the rig is being driven once the log has grown
    out, err = interrupt_when(p, lambda: log.exists() and log.stat().st_size > 20_000)
    assert p.returncode == 130, err
    line, = err.splitlines()
    m = re.fullmatch(r"softctl: stopped by SIGINT \(Ctrl-C\) after step \d+ \((\d+) steps ran; vented and closed; "
                     r"log cal-1\.csv: (\d+) rows, the last one the fault\)", line)
    assert m, line
    d = json.loads(out)
    assert d["ok"] is False and d["stop_signal"] == "SIGINT" and d["stopped"].startswith("Interrupted: SIGINT")
    assert d["logs"] == ["cal-1.csv"] and d["segments_started"] == 1 and d["written"] is None
    assert d["last_segment_steps"] == int(m.group(1)) < d["plan"]["rows"]
    assert sorted(q.name for q in tmp_path.iterdir()) == ["cal-1.csv"]          # no arm.toml
    # what ran is a whole log, fitted offline like any other
    assert len(read_log(log, BellowsArm())) == int(m.group(1)) == int(m.group(2))
