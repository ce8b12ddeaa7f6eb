"""Issue 18's tests: calibration never makes a good model worse, on the simulated rig and on
a six-bellows bench written outside softctl (installed as a plug-in, no ``keys``, numbered
as the paper, its own physics from the exact loaded equilibrium).

(a) rig equal to the model: calibrating from an ordinary tracking log changes the payload
    estimate of 2 kg by at most 0.1 kg (the same log fitted with every affine term, as
    softctl did before, moves it by more: the issue's 2.78 kg);
(b) rig with per-bellows mismatch: ``calibrate run`` (plan + fit) improves the held-out length
    and bend residuals and the payload estimate against the nominal model, and
    ``track --estimate-payload`` with the written file estimates 2 kg better than without;
(c) a log without excitation is refused, naming the missing excitation.

The payload estimates are the payload EKF's in closed loop (``softctl track
--estimate-payload``, length encoder only), as the issue measured them.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from _cli import pip as _pip
from _cli import run as _run
from _cli import softctl as _softctl

EQUAL = ["--opt", "offset_scale=0", "--opt", "rest_length_offset=0"]      # the sim rig = the nominal model
PAYLOAD = 2.0


def _last_json(text: str) -> dict:
    return json.loads(text.strip().splitlines()[-1])


def _estimate(run, sensor, *extra, duration=6.0) -> float:
    """The EKF's payload estimate at the end of a figure-eight with an unknown 2 kg payload,
    the length encoder ``sensor`` its only pose sensor (8 s on the bench, whose valves and
    noise run in wall time, so that run-to-run differences stay well inside 0.1 kg)."""
    code, out, err = run("track", "extensa", "--sensor", sensor, "--opt", f"payload={PAYLOAD:g}",
                         "--estimate-payload", "--duration", f"{duration:g}", "--json", *extra)
    assert code == 0, err
    return _last_json(out)["payload_estimate_kg"]


def _hold_trajectory(path: Path) -> Path:
    """A pose near rest held for the run: the pressures hardly move."""
    path.write_text("t,alpha,beta,length\n0,0.03,3.14159,0.26\n3,0.03,3.14159,0.26\n")
    return path


# -- the simulated rig ----------------------------------------------------------------------

def test_sim_rig_equal_to_the_model_calibration_keeps_the_payload_estimate(tmp_path, capsys):
    """(a) on the simulated rig: ordinary 10 s tracking log, encoder + IMU, --correction."""
    from softctl.calibration import calibrate, fit_correction, pressure_modes, read_log
    from softctl.models.extensa import BellowsArm

    run = lambda *a: _run(capsys, *a)                                       # noqa: E731
    log, arm = tmp_path / "ordinary.csv", tmp_path / "arm.toml"
    code, _, err = run("track", "extensa", "--sensor", "sim-length", "--sensor", "sim-imu", *EQUAL,
                       "--duration", "10", "--log", str(log), "--json")
    assert code == 0, err
    code, out, err = run("calibrate", "extensa", str(log), "--correction", "--out", str(arm), "--json")
    d = _last_json(out)
    assert d["excitation"]["modes"][3]["excited"] is False          # cos2: a tracking log never moves it
    if code == 1:                   # refused for --out: write it anyway, it must still be harmless
        assert not arm.exists() and not d["accepted"]
        code, out, err = run("calibrate", "extensa", str(log), "--correction", "--out", str(arm), "--force")
    assert code == 0 and arm.exists(), err
    text = arm.read_text()                                  # the file says what was kept
    assert "output correction: no term kept" in text or "# length: kept" in text
    nominal = _estimate(run, "sim-length", *EQUAL)
    calibrated = _estimate(run, "sim-length", *EQUAL, "--params", str(arm))
    assert abs(nominal - PAYLOAD) < 0.15
    assert abs(calibrated - nominal) <= 0.1, (nominal, calibrated, d["correction"])
    # what softctl did before: every affine term fitted to the same log. Its gains on the patterns
    # the log does not move are fitted to pressure-sensor noise: millimetres of length at the
    # pressure limits (1 mm is ~1.2 kg of payload), where the significance rule keeps none
    m = BellowsArm()
    every = fit_correction(m, read_log(log, m), select=False, modes=pressure_modes(m)[0])
    lo, hi = m.pressure_limits()
    corners = np.array([[hi[i] if (k >> i) & 1 else lo[i] for i in range(6)] for k in range(64)])
    reach = np.max(np.abs(every.apply(corners)["length"]))
    assert reach > 1e-3, reach
    kept = calibrate(m, read_log(log, m), ["none"], correction=True, validate="blocks").correction
    assert kept.empty or np.max(np.abs(kept.apply(corners)["length"])) < 0.2 * reach


def test_sim_rig_with_mismatch_calibrate_run_improves_held_out_residuals_and_payload(tmp_path, capsys):
    """(b) on the simulated rig (hidden per-bellows offsets): plan + fit + validation + file."""
    run = lambda *a: _run(capsys, *a)                                       # noqa: E731
    arm = tmp_path / "arm.toml"
    code, out, err = run("calibrate", "run", "extensa", "--controller", "sim", "--sensor", "sim-length",
                         "--sensor", "sim-imu", "--duration", "10", "--known-payload", f"{PAYLOAD:g}",
                         "--loaded-opt", f"payload={PAYLOAD:g}", "--log", str(tmp_path / "cal.csv"),
                         "--out", str(arm), "--json")
    assert code == 0, err
    d = _last_json(out)
    assert d["written"] == str(arm) and [Path(p).exists() for p in d["logs"]] == [True, True]
    v = d["validation"]
    assert v["passed"] and v["source"] == "time blocks"
    assert v["rms_calibrated"]["length"] < 0.5 * v["rms_nominal"]["length"]
    assert v["rms_calibrated"]["bend"] < 0.5 * v["rms_nominal"]["bend"]
    (p,) = v["payload"]
    assert p["known"] == PAYLOAD and abs(p["calibrated"] - PAYLOAD) < abs(p["nominal"] - PAYLOAD)
    # the plan went through the safety layer unchanged
    assert all(s["clamps"] == 0 and s["slew_limited"] == 0 for s in d["segments"])
    nominal = _estimate(run, "sim-length")
    calibrated = _estimate(run, "sim-length", "--params", str(arm))
    assert abs(calibrated - PAYLOAD) < 0.2 < abs(nominal - PAYLOAD), (nominal, calibrated)


def test_sim_rig_log_without_excitation_is_refused_naming_what_is_missing(tmp_path, capsys):
    """(c) on the simulated rig: a held pose, and an ordinary log asked for the spring rate."""
    run = lambda *a: _run(capsys, *a)                                       # noqa: E731
    held = tmp_path / "held.csv"
    code, _, err = run("track", "extensa", "--trajectory", str(_hold_trajectory(tmp_path / "pose.csv")),
                       "--sensor", "sim-length", "--sensor", "sim-imu", "--log", str(held), "--json")
    assert code == 0, err
    code, out, err = run("calibrate", "extensa", str(held), "--correction", "--out", str(tmp_path / "a.toml"))
    assert code == 2 and err.count("\n") == 1 and not (tmp_path / "a.toml").exists()
    assert err.startswith("softctl: error: the log does not excite the model: no pressure pattern is excited")
    assert "softctl calibrate plan" in err
    ordinary = tmp_path / "ordinary.csv"
    code, _, err = run("track", "extensa", "--sensor", "sim-length", "--duration", "4", "--log", str(ordinary),
                       "--json")
    assert code == 0, err
    code, out, err = run("calibrate", "extensa", str(ordinary), "--fit", "A,k", "--out", str(tmp_path / "b.toml"))
    assert code == 2 and "stiffness" in err and "known payload" in err and err.count("\n") == 1


# -- a bench written outside softctl ---------------------------------------------------------

_MISMATCHED = '''

class MismatchedBench(Bench):
    """The bench with per-bellows area, spring rate and rest length (test plug-in)."""

    AREA = (0.95, 1.04, 1.02, 0.97, 1.06, 0.98)
    STIFFNESS = (1.05, 0.97, 1.01, 0.94, 1.03, 1.02)
    REST = (2.0e-3, -1.5e-3, 0.5e-3, 3.0e-3, -2.5e-3, 1.0e-3)

    def state(self):
        if self._state is None:
            p = self.params
            r = equilibrium(p, self._p, self.payload, area=p.area * np.array(self.AREA),
                            stiffness=p.stiffness * np.array(self.STIFFNESS),
                            rest_length=p.rest_length + np.array(self.REST))
            self._state = (float(r["length"]), np.asarray(r["bend"], float), np.asarray(r["tip"], float))
        return self._state
'''


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """The third-party bench package of tests/test_third_party_rig.py, plus a mismatched bench."""
    from test_third_party_rig import PKG, _write_pkg

    tag = f"c{os.getpid()}"
    root = tmp_path_factory.mktemp("bench")
    mod = _write_pkg(root / "pkg", tag)
    assert mod == PKG.format(tag=tag)
    init = root / "pkg" / mod / "__init__.py"
    init.write_text(init.read_text() + _MISMATCHED)
    toml = root / "pkg" / "pyproject.toml"
    toml.write_text(toml.read_text().replace(f'bench-{tag} = "{mod}:Bench"',
                                             f'bench-{tag} = "{mod}:Bench"\nmismatched-{tag} = "{mod}:MismatchedBench"'))
    r = _pip("install", "--quiet", "--no-build-isolation", "--no-deps", "--no-index", str(root / "pkg"))
    assert r.returncode == 0, r.stderr
    try:
        yield tag, root
    finally:
        _pip("uninstall", "--yes", "--quiet", f"softctl-bench3p-{tag}")


def _sub(*args):
    r = _softctl(*args)
    return r.returncode, r.stdout, r.stderr


def _journal_writes(path: Path) -> np.ndarray:
    calls = [json.loads(line) for line in path.read_text().splitlines()]
    return np.array([c["p"] for c in calls if c["call"] == "write"])


def test_third_party_bench_equal_to_the_model_calibration_keeps_the_payload_estimate(bench):
    """(a) on the plug-in bench (its physics is the nominal model exactly)."""
    tag, root = bench
    log, arm = root / "a_ordinary.csv", root / "a_arm.toml"
    code, _, err = _sub("track", "extensa", "--controller", f"bench-{tag}", "--opt", f"journal={root / 'a.jsonl'}",
                        "--sensor", f"length-{tag}", "--sensor", f"imu-{tag}", "--duration", "6", "--log", str(log),
                        "--json")
    assert code == 0, err
    code, out, err = _sub("calibrate", "extensa", str(log), "--correction", "--out", str(arm), "--force", "--json")
    assert code == 0 and arm.exists(), err
    d = _last_json(out)
    assert set(d["correction"]["not_excited"]) >= {"sin2"}
    bench_opts = ("--controller", f"bench-{tag}", "--opt", f"journal={root / 'a_est.jsonl'}")
    nominal = _estimate(_sub, f"length-{tag}", *bench_opts, duration=8.0)
    calibrated = _estimate(_sub, f"length-{tag}", *bench_opts, "--params", str(arm), duration=8.0)
    assert abs(nominal - PAYLOAD) < 0.15
    assert abs(calibrated - nominal) <= 0.1, (nominal, calibrated)


def test_third_party_bench_with_mismatch_calibrate_run_improves_held_out_residuals_and_payload(bench):
    """(b) on the mismatched plug-in bench: plan + fit + validation, from the bench's own journal too."""
    tag, root = bench
    arm = root / "b_arm.toml"
    journals = root / "b_unloaded.jsonl", root / "b_loaded.jsonl"
    code, out, err = _sub("calibrate", "run", "extensa", "--controller", f"mismatched-{tag}", "--opt",
                          f"journal={journals[0]}", "--sensor", f"length-{tag}", "--sensor", f"imu-{tag}",
                          "--duration", "8", "--known-payload", f"{PAYLOAD:g}", "--loaded-duration", "6",
                          "--loaded-opt", f"payload={PAYLOAD:g}", "--loaded-opt", f"journal={journals[1]}",
                          "--log", str(root / "b.csv"), "--out", str(arm), "--json")
    assert code == 0, err
    d = _last_json(out)
    v = d["validation"]
    assert v["passed"] and d["written"] == str(arm)
    assert v["rms_calibrated"]["length"] < 0.5 * v["rms_nominal"]["length"]
    assert v["rms_calibrated"]["bend"] < 0.7 * v["rms_nominal"]["bend"]
    (p,) = v["payload"]
    assert abs(p["calibrated"] - PAYLOAD) < abs(p["nominal"] - PAYLOAD)
    # what the bench itself was sent: inside its limits, slew-limited, starting and ending vented
    for j in journals:
        w = _journal_writes(j)
        assert len(w) > 100 and np.all(w >= -100e3) and np.all(w <= 200e3)
        assert np.max(np.abs(np.diff(w, axis=0))) <= 2e6 / 50 * 1.5 and np.allclose(w[0], 0, atol=2e6 / 50)
        assert np.allclose(w[-1], 0)
    bench_opts = ("--controller", f"mismatched-{tag}", "--opt", f"journal={root / 'b_est.jsonl'}")
    nominal = _estimate(_sub, f"length-{tag}", *bench_opts, duration=8.0)
    calibrated = _estimate(_sub, f"length-{tag}", *bench_opts, "--params", str(arm), duration=8.0)
    assert abs(calibrated - PAYLOAD) < abs(nominal - PAYLOAD), (nominal, calibrated)
    assert abs(calibrated - PAYLOAD) < 0.25


def test_third_party_bench_log_without_excitation_is_refused(bench, tmp_path):
    """(c) on the plug-in bench: a held pose."""
    tag, root = bench
    held = root / "c_held.csv"
    code, _, err = _sub("track", "extensa", "--controller", f"bench-{tag}", "--opt", f"journal={root / 'c.jsonl'}",
                        "--trajectory", str(_hold_trajectory(tmp_path / "pose.csv")), "--sensor", f"length-{tag}",
                        "--sensor", f"imu-{tag}", "--log", str(held), "--json")
    assert code == 0, err
    code, out, err = _sub("calibrate", "extensa", str(held), "--out", str(root / "c.toml"))
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert "no pressure pattern is excited" in err and not (root / "c.toml").exists()
