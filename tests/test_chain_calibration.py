"""Calibrating a chain: `calibrate run chain` / `calibrate fit chain` against a simulated chain rig
whose truth is a second chain file (segment 2's spring rate 20 % above the model's file, no hidden
offsets), the written chain file read back, and bad inputs.

Independent of the fit: the truth is the rig's (its own chain file and equilibrium), the written
file is read back by the chain file reader, and the comparison with the truth uses the fit's own
stated (HAC) standard errors.
"""
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from _cli import run, softctl
from softctl.calibration import calibrate, read_logs
from softctl.models.chain import Chain, load_chain

ROOT = Path(__file__).resolve().parents[1]
TWO = ROOT / "examples" / "chains" / "extensa_two_horizontal.toml"
K_TRUE = 1.2 * 1900.0                      # segment 2's spring rate on the rig, N/m (the file: default 1900)


def _truth(path: Path) -> Path:
    text = TWO.read_text().rstrip() + f"\n[segment.params]\nstiffness = {K_TRUE!r}\n"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    """One guided run on the rig: 8 s plan, all three sensor kinds, s1 and s2 spring rates fitted."""
    d = tmp_path_factory.mktemp("chaincal")
    truth = _truth(d / "truth.toml")
    args = ["calibrate", "run", "chain", "--chain", str(TWO), "--controller", "sim",
            "--opt", f"params={truth}", "--opt", "offset_scale=0", "--opt", "rest_length_offset=0",
            "--opt", "seed=4", "--sensor", "sim-length", "--sensor", "sim-imu", "--sensor", "sim-tip",
            "--fit", "s2.k,s1.stiffness", "--duration", "8", "--log", str(d / "run.csv"),
            "--out", str(d / "cal.toml"), "--json"]
    proc = softctl(*args)
    assert proc.returncode == 0, proc.stderr
    return {"dir": d, "truth": truth, "res": json.loads(proc.stdout), "err": proc.stderr}


def test_run_recovers_the_rigs_segment_stiffness_within_its_standard_errors(ran):
    res = ran["res"]
    got = {p["name"]: p for p in res["params"]}
    assert list(got) == ["s2.stiffness", "s1.stiffness"]           # the alias s2.k is segment 2's stiffness
    for name, true in (("s2.stiffness", K_TRUE), ("s1.stiffness", 1900.0)):
        p = got[name]
        assert p["unit"] == "N/m" and 0 < p["std_error"] < 0.01 * true
        assert abs(p["estimate"] - true) <= 4 * p["std_error"], p
    assert got["s2.stiffness"]["kept"] and res["accepted"] and res["validation"]["passed"]
    # the start value is far outside those errors: the log did determine it
    assert abs(got["s2.stiffness"]["initial"] - K_TRUE) > 100 * got["s2.stiffness"]["std_error"]
    assert set(res["rms_before"]) == {"s1.length", "s1.bend", "s2.length", "s2.bend", "tip"}
    assert res["rms_after"]["tip"] < 0.2 * res["rms_before"]["tip"]
    assert np.shape(res["correlation"]) == (2, 2) and abs(res["correlation"][0][1]) < 1


def test_written_chain_file_round_trips_and_keeps_the_rest_of_the_input(ran):
    res, path = ran["res"], ran["dir"] / "cal.toml"
    assert res["written"] == str(path)
    back = load_chain(path)
    start = load_chain(TWO)
    est = {p["name"]: p["estimate"] for p in res["params"]}
    # the fitted values exactly (kept ones; a dropped one keeps its start value, as the file's)
    for name, v in est.items():
        assert back.value(name) == v
    # everything else as in the input: the same chain once the fitted values are put into it
    want = start.with_strings([f"{k}={v!r}" for k, v in est.items()])
    assert back == want
    raw_in, raw_out = tomllib.loads(TWO.read_text()), tomllib.loads(path.read_text())
    assert raw_out["base"] == raw_in["base"] and raw_out["payload"] == raw_in["payload"]
    assert raw_out["segment"][0]["rigid"] == raw_in["segment"][0]["rigid"]
    assert raw_out["segment"][1]["params"] == {"stiffness": est["s2.stiffness"]}
    # --chain takes it again: the calibrated chain predicts the rig's truth closer than the nominal one
    P = np.full((1, 12), 60e3)
    true_tip = Chain(load_chain(ran["truth"])).raw(P, payload=0.5)["tip"][0]
    cal_tip = Chain(back).raw(P, payload=0.5)["tip"][0]
    nom_tip = Chain(start).raw(P, payload=0.5)["tip"][0]
    assert np.linalg.norm(cal_tip - true_tip) < 0.02 * np.linalg.norm(nom_tip - true_tip)


def test_offline_fit_of_the_runs_log_is_the_runs_fit(ran, capsys, tmp_path):
    """`calibrate fit chain LOG` on the run's log: the same fit (the CLI and the Python API)."""
    log = ran["dir"] / "run-1.csv"
    code, out, err = run(capsys, "calibrate", "fit", "chain", "--chain", str(TWO), str(log), "--fit",
                         "s2.stiffness,s1.k", "--out", str(tmp_path / "c.toml"), "--json")
    assert code == 0, err
    res = json.loads(out)
    by_run = {p["name"]: p["estimate"] for p in ran["res"]["params"]}
    assert {p["name"]: p["estimate"] for p in res["params"]} == pytest.approx(by_run, rel=1e-9)
    m = Chain.from_file(TWO)
    api = calibrate(m, read_logs([log], m), ["s2.stiffness"], validate="blocks")
    assert api.estimate[0] == pytest.approx(K_TRUE, abs=4 * api.std_error[0])
    assert api.params.value("s2.stiffness") == api.estimate[0]
    assert load_chain(tmp_path / "c.toml").value("s1.stiffness") == pytest.approx(by_run["s1.stiffness"], rel=1e-9)


def test_area_and_stiffness_of_a_segment_are_separated_by_the_tools_weight_at_a_cost(ran, capsys):
    """Unloaded, a bellows segment's A and k enter only as A/k (eq. 18); the chain file's 0.5 kg tool on
    the horizontal arm loads segment 2, so both are fitted, strongly correlated, each within its
    (larger) standard error of the rig's truth."""
    code, out, err = run(capsys, "calibrate", "chain", "--chain", str(TWO), str(ran["dir"] / "run-1.csv"),
                         "--fit", "s2.area,s2.stiffness", "--json")
    assert code == 0, err
    res = json.loads(out)
    got = {p["name"]: p for p in res["params"]}
    assert abs(got["s2.stiffness"]["estimate"] - K_TRUE) <= 4 * got["s2.stiffness"]["std_error"]
    assert abs(got["s2.area"]["estimate"] - 0.0028) <= 4 * got["s2.area"]["std_error"]
    assert abs(res["correlation"][0][1]) > 0.99
    alone = {p["name"]: p for p in ran["res"]["params"]}["s2.stiffness"]["std_error"]
    assert got["s2.stiffness"]["std_error"] > 5 * alone


def test_known_weight_hangs_on_the_tool_and_separates_area_and_stiffness(tmp_path):
    """A plan's known 0.3 kg on the chain's 0.5 kg tool: the rig carries 0.8 kg in the loaded part
    (--loaded-opt payload=0.8, checked against the rig's own report), the log's known payloads are
    0.5 and 0.8 kg, and segment 2's A and k both land within their errors of the rig's truth."""
    truth = _truth(tmp_path / "truth.toml")
    proc = softctl("calibrate", "run", "chain", "--chain", str(TWO), "--controller", "sim",
                   "--opt", f"params={truth}", "--opt", "offset_scale=0", "--opt", "rest_length_offset=0",
                   "--sensor", "sim-length", "--sensor", "sim-imu", "--sensor", "sim-tip", "--fit", "s2.A,s2.k",
                   "--duration", "8", "--known-payload", "0.3", "--loaded-opt", "payload=0.8",
                   "--log", str(tmp_path / "ld.csv"), "--json")
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    assert res["excitation"]["payloads_kg"] == [0.5, pytest.approx(0.8)]
    assert [p["known"] for p in res["validation"]["payload"]] == [0.5, pytest.approx(0.8)]
    got = {p["name"]: p for p in res["params"]}
    assert abs(got["s2.stiffness"]["estimate"] - K_TRUE) <= 4 * got["s2.stiffness"]["std_error"]
    assert abs(got["s2.area"]["estimate"] - 0.0028) <= 4 * got["s2.area"]["std_error"]


def test_foldable_chain_segment_stiffness_from_imus_and_tip(tmp_path):
    """A chain of three foldable modules (no length encoders): segment 2's bending stiffness hidden
    12 % low on the rig (its own offset, read from the rig itself) is recovered from the IMUs and the tip."""
    from softctl.hardware.plugins import create_controller

    chain = ROOT / "examples" / "chains" / "foldable_three.toml"
    rig = {"model": "chain", "params": str(chain), "perturb": "s2.stiffness", "offset_scale": "0.2"}
    true = create_controller("sim", rig).offsets["s2.stiffness"]
    proc = softctl("calibrate", "run", "chain", "--chain", str(chain), "--controller", "sim",
                   "--opt", "perturb=s2.stiffness", "--opt", "offset_scale=0.2", "--sensor", "sim-imu",
                   "--sensor", "sim-tip", "--fit", "s2.k", "--duration", "8", "--log", str(tmp_path / "f.csv"),
                   "--json")
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)
    p = res["params"][0]
    assert p["name"] == "s2.stiffness" and abs(true / p["initial"] - 1) > 0.05
    assert abs(p["estimate"] - true) <= 4 * p["std_error"] and p["std_error"] < 0.01 * true
    assert set(res["rms_before"]) == {"s1.bend", "s2.bend", "s3.bend", "tip"} and res["accepted"]
    assert not any("A/k" in m for m in res["excitation"]["missing"])


def _single_log(path):
    path.write_text("meas_1,length\n0,0.25\n1000,0.26\n")
    return path


@pytest.mark.parametrize("fit,needle", [
    ("s3.stiffness", "unknown parameter 's3.stiffness'"),
    ("s2.bogus", "unknown parameter 's2.bogus'"),
    ("stiffness", "unknown parameter 'stiffness'"),
    ("s2.n_bellows", "'s2.n_bellows' of chain is not a real number"),
    ("payload", "payload is an input"),
    ("s2.k,s2.stiffness", "given twice"),
])
def test_bad_fit_names_give_one_line(ran, capsys, fit, needle):
    code, out, err = run(capsys, "calibrate", "chain", "--chain", str(TWO), str(ran["dir"] / "run-1.csv"),
                         "--fit", fit)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("softctl: error: "), err
    assert needle in lines[0], lines[0]


def test_a_log_without_the_chains_columns_gives_one_line(ran, capsys, tmp_path):
    # a single module's log: neither the chain's 12 pressures nor its sensors
    code, _, err = run(capsys, "calibrate", "chain", "--chain", str(TWO), str(_single_log(tmp_path / "a.csv")),
                       "--fit", "s2.k")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "pressure column of bellows 2" in err, err
    # the chain's pressures, but a single module's sensor columns only
    head = ",".join([f"meas_{i}" for i in range(1, 13)] + ["length", "alpha", "beta"])
    (tmp_path / "b.csv").write_text(head + "\n" + ",".join(["0"] * 15) + "\n")
    code, _, err = run(capsys, "calibrate", "chain", "--chain", str(TWO), str(tmp_path / "b.csv"), "--fit", "s2.k")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "sens_s1.length" in err, err
    # an IMU's alpha without its beta
    head = ",".join([f"meas_{i}" for i in range(1, 13)] + ["sens_s2.alpha"])
    (tmp_path / "c.csv").write_text(head + "\n" + ",".join(["0"] * 13) + "\n")
    code, _, err = run(capsys, "calibrate", "chain", "--chain", str(TWO), str(tmp_path / "c.csv"), "--fit", "s2.k")
    assert code == 2 and "missing column 's2.beta'" in err, err


def test_model_argument_is_a_choice_shown_in_help(capsys):
    for sub in ("fit", "plan", "run"):
        code, out, _ = run(capsys, "calibrate", sub, "--help")
        assert code == 0
        flat = " ".join(out.split())
        assert "extensa" in flat and "chain" in flat and "foldable" in flat, flat
    code, _, err = run(capsys, "calibrate", "fit", "nosuch", "LOG")
    assert code == 2 and "nosuch" in err and "chain" in err
    code, out, _ = run(capsys, "calibrate", "fit", "--help")
    assert "s2.stiffness" in " ".join(out.split())             # the naming of a chain's --fit names


def test_chain_log_payload_is_the_tools_unless_a_column_says(tmp_path):
    """The plan's known weight (ctrl_known_payload) hangs on the chain file's tool; a log without a
    payload column carries the tool; a payload column is the whole weight at the tip."""
    m = Chain.from_file(TWO)
    head = ",".join([f"meas_{i}" for i in range(1, 13)] + ["sens_x", "sens_y", "sens_z"])
    row = ",".join(["0"] * 12 + ["0.1", "0", "0.5"])
    (tmp_path / "a.csv").write_text(f"{head}\n{row}\n")
    (tmp_path / "b.csv").write_text(f"{head},ctrl_known_payload\n{row},0.3\n")
    (tmp_path / "c.csv").write_text(f"{head},payload\n{row},0.3\n")
    assert read_logs([tmp_path / "a.csv"], m).payload.tolist() == [0.5]
    assert read_logs([tmp_path / "b.csv"], m).payload.tolist() == [pytest.approx(0.8)]
    assert read_logs([tmp_path / "c.csv"], m).payload.tolist() == [0.3]
    assert math.isclose(m.params.payload, 0.5)
