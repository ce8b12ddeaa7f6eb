"""The chain on the command line: track, export c, calibrate plan (and the refusals; calibrate fit and
run of a chain: tests/test_chain_calibration.py).

Checked against what the CLI does not compute itself: the Python API run with the chain's
simulated rig, the chain file read here with tomllib, the chain's own per-segment pose
check (``Chain.evaluate``, the single models' limit rule per segment).
"""
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from _cli import run
from softctl.models.chain import Chain

ROOT = Path(__file__).resolve().parents[1]
TWO = str(ROOT / "examples" / "chains" / "extensa_two_horizontal.toml")


def _track(capsys, *args):
    code, out, err = run(capsys, "track", *args, "--duration", "0.4", "--horizon", "8", "--json")
    assert code == 0, err
    return json.loads(out)


def test_track_chain_json_has_the_single_module_keys_and_matches_the_api(capsys):
    from softctl.control.mpc import MPCSettings
    from softctl.control.tracking import run_tracking
    from softctl.control.trajectory import load
    from softctl.hardware.sim import sim_options

    chain = _track(capsys, "chain", "--chain", TWO)
    single = _track(capsys, "extensa")
    assert set(chain) == set(single)
    m = Chain.from_file(TWO)
    dt = 0.02
    s = MPCSettings(dt=dt, horizon=8, tau=0.1, dead_time=0.01, rate_max=1e6 * dt)
    res = run_tracking(m, load("figure8", m, duration=0.4, dt=dt), settings=s, options=sim_options(m),
                       rate=50.0, duration=0.4, payload=0.5, check_workspace=False)
    ref = res.summary()
    assert chain["steps"] == ref["steps"] == 20
    assert chain["rms_tip_error_m"] == pytest.approx(ref["rms_tip_error_m"], rel=1e-9, abs=1e-12)
    assert chain["max_tip_error_m"] == pytest.approx(ref["max_tip_error_m"], rel=1e-9, abs=1e-12)


def test_track_chain_assumes_the_files_payload_unless_told(capsys):
    payload = tomllib.loads(Path(TWO).read_text())["payload"]
    assert payload == 0.5
    default = _track(capsys, "chain", "--chain", TWO)
    given = _track(capsys, "chain", "--chain", TWO, "--payload", str(payload))
    none = _track(capsys, "chain", "--chain", TWO, "--payload", "0")
    assert default["rms_tip_error_m"] == pytest.approx(given["rms_tip_error_m"], rel=1e-12)
    # the assumption reaches the controller (0.4 s is the approach from rest: no ranking of errors)
    assert abs(none["rms_tip_error_m"] - default["rms_tip_error_m"]) > 1e-6


def test_export_c_of_a_chain_writes_the_mpc_step_over_every_pressure(capsys, tmp_path):
    segs = tomllib.loads(Path(TWO).read_text())["segment"]
    channels = sum(s.get("params", {}).get("n_bellows", 6) for s in segs)
    code, out, err = run(capsys, "export", "c", "chain", "--chain", TWO, "--out", str(tmp_path / "c"),
                         "--horizon", "6", "--rate", "200", "--json")    # dead time 10 ms: 2 steps < 6
    assert code == 0, err
    info = json.loads(out)
    assert info["channels"] == channels == 12
    assert info["ekf"] is False and info["model"] == "chain"
    assert "softctl_mpc.c" in info["files"] and "softctl_ekf.c" not in info["files"]
    cfg = (tmp_path / "c" / "softctl_mpc_config.h").read_text()
    assert "#define SOFTCTL_NU 12" in cfg.replace("  ", " ") or f"SOFTCTL_NU {info['qp_variables']}" in cfg


def test_calibrate_plan_of_a_chain_stays_inside_every_segments_limits(capsys, tmp_path):
    out = tmp_path / "plan.csv"
    code, so, err = run(capsys, "calibrate", "plan", "chain", "--chain", TWO, "--out", str(out),
                        "--duration", "6", "--known-payload", "0.2", "--json")
    assert code == 0, err
    s = json.loads(so)
    assert len(s["bellows"]) == 12 and len(s["segments"]) == 2
    data = np.genfromtxt(out, delimiter=",", names=True)
    P = np.stack([data[f"P{i + 1}"] for i in range(12)], axis=1)
    m = Chain.from_file(TWO)
    lo, hi = m.pressure_limits()
    assert np.all(P >= lo - 1e-9) and np.all(P <= hi + 1e-9)
    assert np.ptp(P, axis=0).min() > 1e4               # every bellows is excited
    for load in np.unique(data["payload"]):
        rows = P[data["payload"] == load]
        pose = m.evaluate(rows, payload=m.params.payload + float(load))     # the tool and the known weight
        assert np.all(pose.within_limits), [v for v in pose.violations if v][:3]


BAD_CHAIN = "[[segment]]\nmodel = \"extensa\"\n[segment.params]\nbogus_key = 1.0\n"


@pytest.mark.parametrize("args, needle", [
    (["track", "chain", "--chain", "BAD"], "bogus_key"),
    (["track", "chain", "--chain", "MISSING"], "MISSING"),
    (["track", "extensa", "--chain", TWO], "--chain is for the model name 'chain'"),
    (["track", "chain"], "needs --chain"),
    (["track", "chain", "--chain", TWO, "--params", TWO], "--params is for single models"),
    (["export", "c", "chain", "--chain", "BAD", "--out", "OUT"], "bogus_key"),
    (["export", "c", "foldable", "--chain", TWO, "--out", "OUT"], "--chain is for the model name"),
    (["calibrate", "chain", "LOG", "--chain", TWO], "calibrate chain needs --fit"),
    (["calibrate", "chain", "LOG", "--chain", TWO, "--fit", "s2.k", "--correction"], "a chain has none"),
    (["calibrate", "fit", "extensa", "LOG", "--chain", TWO], "--chain is for the model name"),
    (["calibrate", "run", "chain", "--controller", "sim", "--chain", TWO], "calibrate chain needs --fit"),
    (["calibrate", "run", "chain", "--controller", "sim", "--chain", TWO, "--fit", "s2.k", "--correction"],
     "a chain has none"),
    (["calibrate", "plan", "chain", "--chain", "BAD", "--out", "OUT.csv"], "bogus_key"),
    (["calibrate", "plan", "extensa", "--chain", TWO, "--out", "OUT.csv"], "--chain is for the model name"),
])
def test_chain_options_that_conflict_or_files_that_are_malformed_give_one_line(capsys, tmp_path, args, needle):
    bad = tmp_path / "bad.toml"
    bad.write_text(BAD_CHAIN)
    log = tmp_path / "log.csv"
    log.write_text("P1,length\n0,0.2\n")
    sub = {"BAD": str(bad), "MISSING": str(tmp_path / "MISSING.toml"), "OUT": str(tmp_path / "out"),
           "OUT.csv": str(tmp_path / "out.csv"), "LOG": str(log)}
    code, out, err = run(capsys, *[sub.get(a, a) for a in args])
    lines = err.strip().splitlines()
    assert code == 2, (out, err)
    assert len(lines) == 1 and lines[0].startswith("softctl: error: "), err
    assert needle.replace("MISSING", str(tmp_path / "MISSING.toml")) in lines[0] or needle in lines[0], lines[0]
    assert "Traceback" not in err
    assert not (tmp_path / "out").exists() and not (tmp_path / "out.csv").exists()


def _readme_chain_blocks():
    """The README's chain commands, per fenced block (a block's commands may use what the ones
    before them wrote: they run in order in one folder)."""
    text = (ROOT / "README.md").read_text()
    out = []
    for b in text.split("```sh\n")[1:]:
        lines = []
        for line in b.split("```", 1)[0].splitlines():
            line = line.split("  #", 1)[0].strip()
            if line.startswith("softctl ") and " chain --chain " in line:
                lines.append(line)
        if lines:
            out.append(lines)
    return out


def _readme_chain_commands():
    return [line for block in _readme_chain_blocks() for line in block]


def test_readme_names_the_chain_commands():
    cmds = _readme_chain_commands()
    for sub in ("track chain", "export c chain", "calibrate plan chain", "workspace chain", "pose chain"):
        assert any(f"softctl {sub} --chain" in c for c in cmds), sub


@pytest.mark.parametrize("block", _readme_chain_blocks(), ids=lambda b: b[0][:60])
def test_readme_chain_commands_run_as_printed(capsys, tmp_path, monkeypatch, block):
    import shlex

    (tmp_path / "examples").symlink_to(ROOT / "examples")
    monkeypatch.chdir(tmp_path)
    for line in block:
        code, out, err = run(capsys, *shlex.split(line)[1:])
        assert code == 0, (line, err)
        assert out.strip()
        assert "Traceback" not in err
