"""Bad files and failing outputs end a command with one line and exit 2, and a run's results
are never lost to an output that fails after the work is done.

* an input that is not UTF-8 text (a binary file, a Latin-1 spreadsheet export) names its file
  and line;
* ``--json`` is never invalid JSON: a model driven out of its numerical range (NaN/inf in the
  result) is an error naming the key, with no numpy warning lines;
* an output folder that cannot be written is refused before any work, also for root (for whom
  ``os.access`` says yes to everything): /proc;
* a plot that fails while being written (a file size limit) comes after the summary / JSON.
"""
from __future__ import annotations

import json
import resource
import subprocess
import sys

import pytest

from _cli import run


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_non_utf8_csv_and_toml_inputs_name_file_and_line(capsys, tmp_path):
    csv = tmp_path / "latin1.csv"
    csv.write_bytes("P1,P2,P3,P4,P5,P6\n0,0,0,0,0,0\n10\xb5,0,0,0,0,0\n".encode("latin-1"))
    code, out, err = run(capsys, "pose", "extensa", "--input", str(csv))
    assert code == 2 and out == ""
    assert _one_line(err) == f"softctl: error: {csv} line 3: not UTF-8 text (byte 0xb5); save it as UTF-8"
    toml = tmp_path / "params.toml"
    toml.write_bytes(b"[params]\narea = 1\n# \xff\n")
    code, out, err = run(capsys, "pose", "extensa", "--pressures", "0,0,0,0,0,0", "--params", str(toml))
    assert code == 2 and "params.toml line 3: not UTF-8 text (byte 0xff)" in _one_line(err)


@pytest.mark.parametrize("args, key", [
    (["pose", "extensa", "--pressures", "100,0,0,0,0,0", "--unit", "kPa", "--param", "area=1e300"], "(alpha)"),
    (["workspace", "module", "--samples", "20", "--param", "elong_rate=1000"], "(bbox.min[0])"),
])
def test_json_is_never_invalid_a_non_finite_result_is_one_error_line(capsys, args, key):
    code, out, err = run(capsys, *args, "--json")
    assert code == 2 and out == ""
    line = _one_line(err)                              # no RuntimeWarning lines from numpy
    assert line.startswith("softctl: error: the result is not finite ") and key in line, line


def test_an_unwritable_output_folder_is_refused_before_the_run(capsys):
    code, out, err = run(capsys, "track", "extensa", "--duration", "1", "--plot", "/proc/x.png", "--json")
    assert code == 2 and out == ""
    assert _one_line(err).startswith("softctl: error: --plot /proc/x.png: folder /proc is not writable")


def test_a_plot_that_fails_to_write_comes_after_the_runs_json(tmp_path):
    """A file size limit of 16 KiB: the PNG cannot be written (EFBIG; Python ignores SIGXFSZ)."""
    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (16 * 1024, 16 * 1024))

    plot = tmp_path / "run.png"
    r = subprocess.run([sys.executable, "-m", "softctl.cli.main", "track", "extensa", "--duration", "1",
                        "--plot", str(plot), "--json"], capture_output=True, text=True, timeout=300,
                       preexec_fn=limit, cwd=tmp_path)
    assert r.returncode == 2, (r.stdout, r.stderr)
    summary = json.loads(r.stdout)                     # the run's results are there
    assert summary["steps"] == 50 and summary["rms_tip_error_m"] > 0
    line = _one_line(r.stderr)
    assert line.startswith(f"softctl: error: --plot {plot}: could not be written (File too large)"), line
    assert not plot.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_a_trajectory_in_millimetres_is_refused_one_far_away_is_a_warning(capsys, tmp_path):
    """Far outside: a warning, the run tracks as close as it can. More than ten times the arm's
    size from anything reachable (a file in mm read as m, a broken value): refused before the run."""
    mm = tmp_path / "mm.csv"
    mm.write_text("t,x,y,z\n0,0,0,250\n1,0,0,300\n")
    code, out, err = run(capsys, "track", "extensa", "--trajectory", str(mm), "--json")
    assert code == 2 and out == ""
    line = _one_line(err)
    assert "target [0.0, 0.0, 300.0] m at t = 1.000 s is 299.5 m from the nearest reachable tip" in line
    assert "more than 10 times the arm's size (0.5 m): is the trajectory in metres (not mm)?" in line
    huge = tmp_path / "huge.csv"
    huge.write_text("t,x,y,z\n0,0,0,0.25\n1,0,0,1e300\n")
    code, out, err = run(capsys, "track", "extensa", "--trajectory", str(huge), "--json")
    assert code == 2 and out == "" and "is inf m from the nearest reachable tip" in _one_line(err)
    far = tmp_path / "far.csv"
    far.write_text("t,x,y,z\n0,0,0,0.25\n1,0,0,5\n")
    code, out, err = run(capsys, "track", "extensa", "--trajectory", str(far), "--json")
    assert code == 0 and json.loads(out)["steps"] == 50
    assert _one_line(err).startswith("softctl: warning: trajectory leaves the workspace")


def test_messages_name_the_value_that_broke_the_rule(capsys):
    code, _, err = run(capsys, "pose", "extensa", "--pressures", "200.0000001,0,0,0,0,0", "--unit", "kPa")
    assert code == 2 and _one_line(err) == ("softctl: error: pressure of channel 1 = 200000.0001 Pa is outside "
                                            "the limits [-100000, 200000] Pa")
    code, _, err = run(capsys, "hw", "check", "--opt", "pressure_gain=1:nan")
    assert code == 2 and _one_line(err) == "softctl: error: sim: pressure_gain of channel 1 = nan must be finite"
    code, _, err = run(capsys, "track", "extensa", "--trajectory", "")
    assert code == 2 and _one_line(err).startswith("softctl: error: trajectory '' is empty: give a built-in")


def test_a_chain_orientation_with_nan_names_the_cell():
    from softctl.errors import GeometryError
    from softctl.models.chain.params import _rotation

    q = [[1.0, 0.0, 0.0], [0.0, float("nan"), 0.0], [0.0, 0.0, 1.0]]
    with pytest.raises(GeometryError, match=r"finite numbers; row 2, column 2 is nan$"):
        _rotation(q)


def test_a_module_with_too_many_channels_is_one_short_line(capsys):
    code, _, err = run(capsys, "pose", "module", "--pressures", "0", "--param", "n_channels=100000")
    line = _one_line(err)
    assert code == 2 and len(line) < 200
    assert line == "softctl: error: n_channels = 100000 is above the limit 64 of the model (the published module has 4 channels)"


@pytest.mark.parametrize("args, msg", [
    (["hw", "check", "--tolerance", "1e9"],
     "--tolerance 1e+09 kPa is not below the test pressure 10 kPa: a channel that reads 0 would pass"),
    (["track", "extensa", "--duration", "0.3", "--opt", "payload_steps=nan:1"], "payload_steps time = nan s"),
    (["track", "extensa", "--duration", "0.3", "--opt", "payload_steps=-1:1"], "payload_steps time = -1.0 s"),
    (["track", "extensa", "--duration", "0.3", "--sensor", "sim-length", "--sensor-opt", "freeze_at=-1"],
     "sim-length: freeze_at = -1.0 s must be finite and >= 0"),
])
def test_values_that_would_switch_a_check_off_or_mean_nothing_are_refused(capsys, args, msg):
    code, out, err = run(capsys, *args)
    assert code == 2 and msg in _one_line(err)


def test_a_trajectory_file_is_read_whole_and_its_end_is_named(capsys, tmp_path):
    extra = tmp_path / "extra.csv"
    extra.write_text("t,x,y,z,alpha\n0,0,0,0.25,0\n1,0,0,0.3,0\n")
    code, _, err = run(capsys, "track", "extensa", "--trajectory", str(extra))
    assert code == 2 and "line 1: column 'alpha' is not a trajectory column" in _one_line(err)
    short = tmp_path / "short.csv"
    short.write_text("t,x,y,z\n0,0,0,0.25\n1,0,0,0.3\n")
    code, out, err = run(capsys, "track", "extensa", "--trajectory", str(short), "--duration", "2", "--json")
    assert code == 0 and json.loads(out)["steps"] == 100
    assert _one_line(err) == (f"softctl: warning: --duration 2 s runs past the end of {short} (t = 1 s): its last "
                              "point is held for the last 1 s")


def test_a_study_that_names_a_value_twice_is_refused(capsys, tmp_path):
    from pathlib import Path

    src = (Path(__file__).resolve().parents[1] / "design" / "studies" / "lab_six_or_eight.toml").read_text()
    study = tmp_path / "twice.toml"
    study.write_text(src.replace("n_bellows = { values = [6, 8] }", "n_bellows = { values = [6, 6] }"))
    code, _, err = run(capsys, "design", "run", str(study))
    assert code == 2 and "[variables].n_bellows.values = [6, 6] names 6 twice; give each value once" in _one_line(err)


def test_a_chain_study_without_equilibria_is_quiet_and_says_why(tmp_path):
    """Five modules of the shipped chain study have no equilibrium in the sag pose: IPOPT meets NaN
    (it shortens its steps), no CasADi warning line reaches stderr, and the report says the limit
    could not be evaluated rather than showing a best value of '-'."""
    from pathlib import Path

    src = (Path(__file__).resolve().parents[1] / "design" / "studies" / "foldable_chain_reach_sag.toml").read_text()
    study = tmp_path / "five.toml"
    study.write_text(src.replace("n_segments = { values = [1, 2, 3] }", "n_segments = { values = [5] }"))
    assert "values = [5]" in study.read_text()
    r = subprocess.run([sys.executable, "-m", "softctl.cli.main", "design", "run", str(study)], capture_output=True,
                       text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 1 and r.stderr == "", r.stderr[:500]
    assert "no feasible design" in r.stdout
    assert "validity_margin >= 0 (model validity D <= a^2): rules out" in r.stdout
    assert "no design could be evaluated on it (no equilibrium: NaN)" in r.stdout


def test_a_study_csv_that_fails_to_write_comes_after_the_summary_and_leaves_no_half_file(tmp_path):
    from pathlib import Path

    study = Path(__file__).resolve().parents[1] / "design" / "studies" / "lab_six_or_eight.toml"

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (2048, 2048))

    out = tmp_path / "designs.csv"
    r = subprocess.run([sys.executable, "-m", "softctl.cli.main", "design", "run", str(study), "--out", str(out),
                        "--json"], capture_output=True, text=True, timeout=300, preexec_fn=limit, cwd=tmp_path)
    assert r.returncode == 2, (r.stdout[-300:], r.stderr)
    assert json.loads(r.stdout)["study"] == "lab_six_or_eight"
    assert _one_line(r.stderr) == (f"softctl: error: --out {out}: could not be written (File too large); the study "
                                   "ran and its summary is above")
    assert not out.exists()


def test_a_utf8_byte_order_mark_is_no_part_of_the_header(capsys, tmp_path):
    """Spreadsheets save UTF-8 CSV with a byte-order mark: the first column is still P6."""
    f = tmp_path / "bom.csv"
    f.write_bytes(b"\xef\xbb\xbfP6,P5,P4,P3,P2,P1\n150,0,0,0,0,0\n")
    code, out, err = run(capsys, "pose", "extensa", "--input", str(f), "--unit", "kPa", "--json")
    _, ref, _ = run(capsys, "pose", "extensa", "--pressures", "0,0,0,0,0,150", "--unit", "kPa", "--json")
    assert code == 0 and err == "" and json.loads(out) == json.loads(ref)
