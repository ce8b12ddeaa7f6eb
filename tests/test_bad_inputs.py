"""Bad input on every command (issue 12): one line on stderr, exit status 2, no traceback, and
refused at once (before the work the request implies: a size is refused before allocating, an
output path before the run).

Each case is ``softctl ARGS`` run in-process (:func:`softctl.cli.main.main`, the console entry
point itself, so the one-line contract is the real one), from a folder of small input files
(:func:`inputs`). ``{d}`` in an argument is that folder, ``{studies}`` the shipped design
studies. The time bound is generous (a loaded 2-core machine): it catches a request that was
started instead of refused (a 1e12-sample workspace, a 1e9 s run), not slowness.

The example scripts with options (``examples/loaded_experiments.py``,
``examples/calibrate_log.py``) follow the same rule; they run in a subprocess as a user runs
them (:func:`test_example_scripts_refuse_bad_arguments`).
"""
from __future__ import annotations

import csv
import subprocess
import sys
import time
from pathlib import Path

import pytest

from _cli import run
from test_calibration import write_log

ROOT = Path(__file__).resolve().parents[1]
STUDIES = ROOT / "design" / "studies"
BOUND_S = 20.0
BENDING = "{studies}/extensa_bending_payload.toml"
P0 = "0,0,0,0,0,0"
SIM = ["--controller", "sim"]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """A folder of small inputs, good and bad."""
    d = tmp_path_factory.mktemp("inputs")
    (d / "p.csv").write_text("150000,0,0,0,0,0\n0,0,0,0,0,0\n")
    (d / "pnan.csv").write_text("nan,0,0,0,0,0\n")
    (d / "pinf.csv").write_text("0,0,inf,0,0,0\n")
    (d / "ptext.csv").write_text("0,0,abc,0,0,0\n")
    (d / "pshort.csv").write_text("1,2\n")
    (d / "empty.csv").write_text("")
    (d / "path.csv").write_text("t,x,y,z\n0,0,0,0.25\n1,0.01,0,0.25\n")
    (d / "pathbig.csv").write_text("t,x,y,z\n0,0,0,0.25\n1e9,0.01,0,0.25\n")
    (d / "pathnan.csv").write_text("t,x,y,z\n0,0,0,0.25\n1,nan,0,0.25\n")
    (d / "pathdup.csv").write_text("t,x,y,z\n0,0,0,0.25\n0,0.01,0,0.25\n")
    (d / "pathback.csv").write_text("t,x,y,z\n0,0,0,0.25\n2,0,0,0.25\n1,0.01,0,0.25\n")
    (d / "pathcol.csv").write_text("t,x,y\n0,0,0\n1,0.01,0\n")
    (d / "pathfar.csv").write_text("t,x,y,z\n0,0,0,0.25\n1,5,0,0.25\n")
    (d / "bad.toml").write_text("this is = = not toml\n")
    (d / "params_unknown.toml").write_text('model = "extensa"\n\n[params]\nnosuch = 1.0\n')
    (d / "params_neg.toml").write_text('model = "extensa"\n\n[params]\nradius = -0.1\n')
    (d / "chain_bad.toml").write_text('[chain]\norientation = "sideways"\n\n[[segment]]\nmodel = "extensa"\n')
    (d / "existing.png").write_bytes(b"")
    (d / "existing.csv").write_text("x\n")
    (d / "adir").mkdir()
    # calibration logs (the numpy force balance of test_calibration), one good, the rest broken
    good = write_log(d / "cal.csv", payloads=(0.0, 2.0), n=120)
    rows = list(csv.reader(open(good)))
    head = rows[0]

    def broken(name, column, value, row=5):
        r = [list(x) for x in rows]
        r[row][head.index(column)] = value
        with open(d / name, "w", newline="") as f:
            csv.writer(f).writerows(r)

    broken("cal_big.csv", "P3", "1e300")
    broken("cal_inf.csv", "length", "inf")
    broken("cal_text.csv", "alpha", "abc")
    broken("cal_neg_payload.csv", "payload", "-1")
    (d / "cal_head.csv").write_text(",".join(head) + "\n")
    (d / "cal_nolength.csv").write_text("t,P1,P2,P3,P4,P5,P6\n0,0,0,0,0,0,0\n")
    unloaded = write_log(d / "cal_unloaded.csv", payloads=(0.0,), n=120)
    # design studies with one thing wrong each
    base = (STUDIES / "extensa_bending_payload.toml").read_text()
    for name, old, new in (
            ("study_grid.toml", "grid = 12", "grid = 100000"),
            ("study_model.toml", 'model = "extensa"', 'model = "nosuch"'),
            ("study_objective.toml", 'max_bending = "max"        #', 'nosuch = "max"        #'),
            ("study_range.toml", "min = 0.05, max = 0.20", "min = 0.20, max = 0.05"),
            ("study_eps.toml", "epsilon_points = 30", "epsilon_points = -3"),
            ("study_nan.toml", "min = 0.05, max = 0.20", "min = nan, max = 0.20"),
            ("study_dup.toml", "stiffness = 1900.0 ", "stiffness = 1900.0\nstiffness = 1.0\n#")):
        assert old in base, old
        (d / name).write_text(base.replace(old, new, 1))
    assert unloaded.exists()
    return d


# (id, argv, a phrase the one line must contain)
CASES = [
    # -- pose ------------------------------------------------------------------------------
    ("pose-count", ["pose", "extensa", "--pressures", "1,2,3"], "6 channels"),
    ("pose-nan", ["pose", "extensa", "--pressures", "1,2,3,4,5,nan"], "not finite"),
    ("pose-inf", ["pose", "extensa", "--pressures", "1,2,3,4,5,inf"], "not finite"),
    ("pose-text", ["pose", "extensa", "--pressures", "1,2,x,4,5,6"], "not a number"),
    ("pose-huge", ["pose", "extensa", "--pressures", "1e300,0,0,0,0,0"], "outside the limits"),
    ("pose-unit", ["pose", "extensa", "--pressures", P0, "--unit", "psi"], "psi"),
    ("pose-missing-input", ["pose", "extensa", "--input", "{d}/nothere.csv"], "nothere.csv"),
    ("pose-input-nan", ["pose", "extensa", "--input", "{d}/pnan.csv"], "line 1, column 1"),
    ("pose-input-inf", ["pose", "extensa", "--input", "{d}/pinf.csv"], "column 3"),
    ("pose-input-text", ["pose", "extensa", "--input", "{d}/ptext.csv"], "column 3"),
    ("pose-input-short", ["pose", "extensa", "--input", "{d}/pshort.csv"], "expected 6"),
    ("pose-input-empty", ["pose", "extensa", "--input", "{d}/empty.csv"], "no data rows"),
    ("pose-input-dir", ["pose", "extensa", "--input", "{d}/adir"], "adir"),
    ("pose-both", ["pose", "extensa", "--pressures", P0, "--input", "{d}/p.csv"], "exactly one"),
    ("pose-neither", ["pose", "extensa"], "exactly one"),
    ("pose-model", ["pose", "nosuch", "--pressures", "1"], "nosuch"),
    ("pose-payload-nan", ["pose", "extensa", "--pressures", P0, "--payload", "nan"], "not finite"),
    ("pose-payload-neg", ["pose", "extensa", "--pressures", P0, "--payload", "-1"], ">= 0"),
    ("pose-payload-unsupported", ["pose", "foldable", "--pressures", "0,0,0", "--payload", "1"], "foldable"),
    ("pose-payload-model", ["pose", "extensa", "--pressures", P0, "--payload-model", "guess"], "guess"),
    ("pose-param-neg", ["pose", "extensa", "--pressures", P0, "--param", "radius=-1"], "radius"),
    ("pose-param-nan", ["pose", "extensa", "--pressures", P0, "--param", "radius=nan"], "radius"),
    ("pose-param-twice", ["pose", "extensa", "--pressures", P0, "--param", "radius=0.1", "--param", "radius=0.2"],
     "twice"),
    ("pose-param-unknown", ["pose", "extensa", "--pressures", P0, "--param", "nosuch=1"], "nosuch"),
    ("pose-param-form", ["pose", "extensa", "--pressures", P0, "--param", "radius"], "radius"),
    ("pose-params-bad", ["pose", "extensa", "--pressures", P0, "--params", "{d}/bad.toml"], "TOML"),
    ("pose-params-missing", ["pose", "extensa", "--pressures", P0, "--params", "{d}/none.toml"], "none.toml"),
    ("pose-params-unknown", ["pose", "extensa", "--pressures", P0, "--params", "{d}/params_unknown.toml"], "nosuch"),
    ("pose-params-neg", ["pose", "extensa", "--pressures", P0, "--params", "{d}/params_neg.toml"], "radius"),
    ("pose-chain-wrong-model", ["pose", "extensa", "--pressures", P0, "--chain", "{d}/chain_bad.toml"], "--chain"),
    ("pose-chain-missing", ["pose", "chain", "--pressures", "0"], "--chain"),
    ("pose-chain-bad", ["pose", "chain", "--chain", "{d}/chain_bad.toml", "--pressures", P0], "chain_bad.toml"),
    ("pose-option-twice", ["pose", "extensa", "--pressures", P0, "--pressures", P0], "twice"),
    ("pose-unknown-option", ["pose", "extensa", "--pressures", P0, "--bogus"], "--bogus"),
    # -- workspace -------------------------------------------------------------------------
    ("ws-huge", ["workspace", "extensa", "--samples", "1000000000000"], "memory"),
    ("ws-negative", ["workspace", "extensa", "--samples", "-5"], ">= 1"),
    ("ws-zero", ["workspace", "extensa", "--samples", "0"], ">= 1"),
    ("ws-float", ["workspace", "extensa", "--samples", "1e3"], "integer"),
    ("ws-seed", ["workspace", "extensa", "--seed", "-1"], ">= 0"),
    ("ws-plot-ext", ["workspace", "extensa", "--plot", "{d}/x.txt"], ".txt"),
    ("ws-plot-folder", ["workspace", "extensa", "--plot", "{d}/no/such/x.png"], "does not exist"),
    ("ws-plot-exists", ["workspace", "extensa", "--plot", "{d}/existing.png"], "--force"),
    ("ws-plot-dir", ["workspace", "extensa", "--plot", "{d}/adir"], "adir"),
    ("ws-model", ["workspace", "nosuch"], "nosuch"),
    ("ws-samples-twice", ["workspace", "extensa", "--samples", "3", "--samples", "4"], "twice"),
    ("ws-chain-samples", ["workspace", "chain", "--chain", str(ROOT / "examples/chains/manipulator_001.toml"),
                          "--samples", "100000000000"], "memory"),
    # -- track -----------------------------------------------------------------------------
    ("track-rate-huge", ["track", "extensa", "--rate", "1e9"], "1000"),
    ("track-rate-low", ["track", "extensa", "--rate", "10"], "50"),
    ("track-rate-nan", ["track", "extensa", "--rate", "nan"], "rate"),
    ("track-horizon-huge", ["track", "extensa", "--horizon", "1000000"], "2000"),
    ("track-horizon-1", ["track", "extensa", "--horizon", "1"], "2..2000"),
    ("track-duration-huge", ["track", "extensa", "--duration", "1e9"], "memory"),
    ("track-duration-neg", ["track", "extensa", "--duration", "-1"], "> 0"),
    ("track-duration-nan", ["track", "extensa", "--duration", "nan"], "not finite"),
    ("track-duration-inf", ["track", "extensa", "--duration", "inf"], "not finite"),
    ("track-trajectory-name", ["track", "extensa", "--trajectory", "nosuch"], "nosuch"),
    ("track-trajectory-span", ["track", "extensa", "--trajectory", "{d}/pathbig.csv"], "memory"),
    ("track-trajectory-nan", ["track", "extensa", "--trajectory", "{d}/pathnan.csv"], "line 3, column 2"),
    ("track-trajectory-dup-time", ["track", "extensa", "--trajectory", "{d}/pathdup.csv"], "does not increase"),
    ("track-trajectory-back", ["track", "extensa", "--trajectory", "{d}/pathback.csv"], "does not increase"),
    ("track-trajectory-column", ["track", "extensa", "--trajectory", "{d}/pathcol.csv"], "pathcol.csv"),
    ("track-trajectory-empty", ["track", "extensa", "--trajectory", "{d}/empty.csv"], "empty.csv"),
    ("track-plot-ext", ["track", "extensa", "--plot", "{d}/x.txt"], ".txt"),
    ("track-log-ext", ["track", "extensa", "--log", "{d}/x.txt"], ".txt"),
    ("track-log-folder", ["track", "extensa", "--log", "{d}/no/x.csv"], "does not exist"),
    ("track-log-exists", ["track", "extensa", "--log", "{d}/existing.csv"], "--force"),
    ("track-log-is-input", ["track", "extensa", "--trajectory", "{d}/path.csv", "--log", "{d}/path.csv", "--force"],
     "input"),
    ("track-log-plot-same", ["track", "extensa", "--log", "{d}/same.csv", "--plot", "{d}/same.csv"], ".csv"),
    ("track-solver", ["track", "extensa", "--solver", "nosuch"], "nosuch"),
    ("track-backend", ["track", "extensa", "--backend", "fortran"], "fortran"),
    ("track-sensor-twice", ["track", "extensa", "--sensor", "sim-length", "--sensor", "sim-length"], "twice"),
    ("track-sensor-unknown", ["track", "extensa", "--sensor", "nosuch"], "nosuch"),
    ("track-controller-unknown", ["track", "extensa", "--controller", "nosuch"], "nosuch"),
    ("track-safety-wider", ["track", "extensa", "--safety", "p_max=1e9"], "narrow"),
    ("track-safety-unknown", ["track", "extensa", "--safety", "nosuch=1"], "nosuch"),
    ("track-safety-slew", ["track", "extensa", "--safety", "slew_rate=-1"], "slew_rate"),
    ("track-safety-twice", ["track", "extensa", "--safety", "p_max=1e5", "--safety", "p_max=2e5"], "twice"),
    ("track-payload-unsupported", ["track", "foldable", "--payload", "1"], "no payload"),
    ("track-payload-neg", ["track", "extensa", "--payload", "-1"], "payload"),
    ("track-opt-nan", ["track", "extensa", "--opt", "payload=nan"], "payload"),
    ("track-opt-form", ["track", "extensa", "--opt", "payload"], "KEY=VALUE"),
    ("track-opt-twice", ["track", "extensa", "--opt", "payload=1", "--opt", "payload=2"], "twice"),
    ("track-sensor-health", ["track", "extensa", "--sensor-health", "silent_time=-1"], "silent_time"),
    ("track-sensor-health-unknown", ["track", "extensa", "--sensor-health", "nosuch=1"], "nosuch"),
    ("track-model", ["track", "nosuch"], "nosuch"),
    ("track-duration-twice", ["track", "extensa", "--duration", "1", "--duration", "2"], "twice"),
    # -- hw --------------------------------------------------------------------------------
    ("hw-check-rate", ["hw", "check", "--rate", "1e9"], "1000"),
    ("hw-check-settle-neg", ["hw", "check", "--settle", "-1"], "--settle"),
    ("hw-check-settle-huge", ["hw", "check", "--settle", "1e9"], "--settle"),
    ("hw-check-pressure-nan", ["hw", "check", "--pressure", "nan"], "not finite"),
    ("hw-check-pressure-huge", ["hw", "check", "--pressure", "1e9"], "limits"),
    ("hw-check-tolerance-neg", ["hw", "check", "--tolerance", "-1"], ">= 0"),
    ("hw-check-unit", ["hw", "check", "--unit", "psi"], "psi"),
    ("hw-check-controller", ["hw", "check", "--controller", "nosuch"], "nosuch"),
    ("hw-check-sensor-twice", ["hw", "check", "--sensor", "sim-length", "--sensor", "sim-length"], "twice"),
    ("hw-check-opt-twice", ["hw", "check", "--opt", "payload=1", "--opt", "payload=2"], "twice"),
    ("hw-check-opt-form", ["hw", "check", "--opt", "badform"], "KEY=VALUE"),
    ("hw-check-safety-wider", ["hw", "check", "--safety", "p_max=1e9"], "narrow"),
    ("hw-check-safety-slew", ["hw", "check", "--safety", "slew_rate=-1"], "slew_rate"),
    ("hw-check-health", ["hw", "check", "--sensor-health", "silent_time=-1"], "silent_time"),
    ("hw-check-params", ["hw", "check", "--params", "{d}/nothere.toml"], "nothere.toml"),
    ("hw-identify-rate", ["hw", "identify", "extensa", "--rate", "1e9"], "1000"),
    ("hw-identify-settle", ["hw", "identify", "extensa", "--settle", "1e9"], "--settle"),
    ("hw-identify-out-ext", ["hw", "identify", "extensa", "--out", "{d}/x.txt"], ".txt"),
    ("hw-identify-sensor-twice", ["hw", "identify", "extensa", "--sensor", "sim-imu", "--sensor", "sim-imu"],
     "twice"),
    ("hw-identify-model", ["hw", "identify", "nosuch"], "nosuch"),
    ("hw-list-kind", ["hw", "list", "--kind", "nosuch"], "nosuch"),
    # -- calibrate -------------------------------------------------------------------------
    ("cal-big", ["calibrate", "extensa", "{d}/cal_big.csv"], "plausible"),
    ("cal-inf", ["calibrate", "extensa", "{d}/cal_inf.csv"], "not finite"),
    ("cal-text", ["calibrate", "extensa", "{d}/cal_text.csv"], "alpha"),
    ("cal-neg-payload", ["calibrate", "extensa", "{d}/cal_neg_payload.csv"], "payload"),
    ("cal-head-only", ["calibrate", "extensa", "{d}/cal_head.csv"], "no data rows"),
    ("cal-no-measured", ["calibrate", "extensa", "{d}/cal_nolength.csv"], "length"),
    ("cal-missing", ["calibrate", "extensa", "{d}/nothere.csv"], "nothere.csv"),
    ("cal-fit-unknown", ["calibrate", "extensa", "{d}/cal.csv", "--fit", "nosuch"], "nosuch"),
    ("cal-fit-twice", ["calibrate", "extensa", "{d}/cal.csv", "--fit", "A,A"], "twice"),
    ("cal-fit-gravity", ["calibrate", "extensa", "{d}/cal_unloaded.csv", "--fit", "gravity"], "gravity"),
    ("cal-fit-scaled", ["calibrate", "extensa", "{d}/cal.csv", "--fit", "A,k,gravity"], "scale every force"),
    ("cal-fit-none", ["calibrate", "extensa", "{d}/cal.csv", "--fit", "none"], "--correction"),
    ("cal-log-twice", ["calibrate", "extensa", "{d}/cal.csv", "{d}/cal.csv"], "twice"),
    ("cal-validate-fitted", ["calibrate", "extensa", "{d}/cal.csv", "--validate", "{d}/cal.csv"], "fitted"),
    ("cal-length-std-neg", ["calibrate", "extensa", "{d}/cal.csv", "--length-std", "-1"], "length_std"),
    ("cal-length-std-zero", ["calibrate", "extensa", "{d}/cal.csv", "--length-std", "0"], "length_std"),
    ("cal-angle-std-nan", ["calibrate", "extensa", "{d}/cal.csv", "--angle-std", "nan"], "angle_std"),
    ("cal-out-ext", ["calibrate", "extensa", "{d}/cal.csv", "--out", "{d}/x.txt"], ".txt"),
    ("cal-out-is-input", ["calibrate", "extensa", "{d}/cal.csv", "--out", "{d}/cal.csv"], "input"),
    ("cal-out-folder", ["calibrate", "extensa", "{d}/cal.csv", "--out", "{d}/no/arm.toml"], "does not exist"),
    ("cal-pressures", ["calibrate", "extensa", "{d}/cal.csv", "--pressures", "nosuch"], "nosuch"),
    ("cal-unit", ["calibrate", "extensa", "{d}/cal.csv", "--unit", "psi"], "psi"),
    ("cal-payload-twice", ["calibrate", "extensa", "{d}/cal.csv", "--payload", "2"], "payload column"),
    ("cal-model-no-payload", ["calibrate", "foldable", "{d}/cal.csv"], "foldable"),
    ("cal-fit-option-twice", ["calibrate", "extensa", "{d}/cal.csv", "--fit", "A", "--fit", "k"], "twice"),
    ("plan-out-ext", ["calibrate", "plan", "extensa", "--out", "{d}/plan.txt"], ".txt"),
    ("plan-out-missing", ["calibrate", "plan", "extensa"], "--out"),
    ("plan-duration", ["calibrate", "plan", "extensa", "--out", "{d}/p2.csv", "--duration", "1e9"],
     "3600"),
    ("plan-rate", ["calibrate", "plan", "extensa", "--out", "{d}/p2.csv", "--rate", "1e9"], "1000"),
    ("plan-hold", ["calibrate", "plan", "extensa", "--out", "{d}/p2.csv", "--hold", "0"], "hold"),
    ("plan-seed", ["calibrate", "plan", "extensa", "--out", "{d}/p2.csv", "--seed", "-1"], "seed"),
    ("plan-payload-neg", ["calibrate", "plan", "extensa", "--out", "{d}/p2.csv", "--known-payload", "-1"], ">= 0"),
    ("plan-payload-nan", ["calibrate", "plan", "extensa", "--out", "{d}/p2.csv", "--known-payload", "nan"],
     "finite"),
    ("plan-payload-unsupported", ["calibrate", "plan", "foldable", "--out", "{d}/p2.csv", "--known-payload", "1"],
     "no payload"),
    ("plan-safety-wider", ["calibrate", "plan", "extensa", "--out", "{d}/p2.csv", "--safety", "p_max=1e9"],
     "narrow"),
    ("plan-safety-unknown", ["calibrate", "plan", "extensa", "--out", "{d}/p2.csv", "--safety", "nosuch=3"],
     "nosuch"),
    ("plan-out-exists", ["calibrate", "plan", "extensa", "--out", "{d}/existing.csv"], "--force"),
    ("run-duration", ["calibrate", "run", "extensa", *SIM, "--sensor", "sim-length", "--duration", "1e9"], "3600"),
    ("run-rate", ["calibrate", "run", "extensa", *SIM, "--sensor", "sim-length", "--rate", "1e6"], "1000"),
    ("run-sensor-twice", ["calibrate", "run", "extensa", *SIM, "--sensor", "sim-length", "--sensor", "sim-length"],
     "twice"),
    ("run-plan-missing", ["calibrate", "run", "extensa", *SIM, "--sensor", "sim-length", "--plan", "{d}/no.csv"],
     "no.csv"),
    ("run-plan-wrong", ["calibrate", "run", "extensa", *SIM, "--sensor", "sim-length", "--plan", "{d}/path.csv"],
     "P1"),
    ("run-log-ext", ["calibrate", "run", "extensa", *SIM, "--sensor", "sim-length", "--log", "{d}/x.txt"], ".txt"),
    ("run-seed", ["calibrate", "run", "extensa", *SIM, "--sensor", "sim-length", "--seed", "-3"], "seed"),
    ("run-safety-wider", ["calibrate", "run", "extensa", *SIM, "--sensor", "sim-length", "--safety", "p_max=1e9"],
     "narrow"),
    ("run-controller", ["calibrate", "run", "extensa", "--controller", "nosuch"], "nosuch"),
    ("run-correction-twice", ["calibrate", "run", "extensa", *SIM, "--correction", "--no-correction"], "twice"),
    # -- export ----------------------------------------------------------------------------
    ("export-horizon-huge", ["export", "c", "extensa", "--out", "{d}/c", "--horizon", "1000000"], "2000"),
    ("export-horizon-1", ["export", "c", "extensa", "--out", "{d}/c", "--horizon", "1"], "2..2000"),
    ("export-rate-huge", ["export", "c", "extensa", "--out", "{d}/c", "--rate", "1e9"], "100000"),
    ("export-rate-neg", ["export", "c", "extensa", "--out", "{d}/c", "--rate", "-1"], "--rate"),
    ("export-knots-order", ["export", "c", "extensa", "--out", "{d}/c", "--knots", "0,5,3"], "knots"),
    ("export-knots-range", ["export", "c", "extensa", "--out", "{d}/c", "--knots", "0,1,99"], "knots"),
    ("export-knots-text", ["export", "c", "extensa", "--out", "{d}/c", "--knots", "a,b"], "--knots"),
    ("export-knots-dup", ["export", "c", "extensa", "--out", "{d}/c", "--knots", "0,1,1"], "knots"),
    ("export-tau", ["export", "c", "extensa", "--out", "{d}/c", "--tau", "-1"], "--tau"),
    ("export-dead-time", ["export", "c", "extensa", "--out", "{d}/c", "--dead-time", "nan"], "not finite"),
    ("export-rate-limit", ["export", "c", "extensa", "--out", "{d}/c", "--rate-limit", "-3"], "--rate-limit"),
    ("export-out-file", ["export", "c", "extensa", "--out", "{d}/p.csv"], "not a directory"),
    ("export-out-missing", ["export", "c", "extensa"], "--out"),
    ("export-out-twice", ["export", "c", "extensa", "--out", "{d}/c1", "--out", "{d}/c2"], "twice"),
    ("export-model", ["export", "c", "nosuch", "--out", "{d}/c"], "nosuch"),
    # -- design ----------------------------------------------------------------------------
    ("design-grid", ["design", "run", "{d}/study_grid.toml"], "memory"),
    ("design-model", ["design", "run", "{d}/study_model.toml"], "nosuch"),
    ("design-objective", ["design", "run", "{d}/study_objective.toml"], "nosuch"),
    ("design-range", ["design", "run", "{d}/study_range.toml"], "smaller"),
    ("design-eps", ["design", "run", "{d}/study_eps.toml"], "epsilon_points"),
    ("design-nan", ["design", "run", "{d}/study_nan.toml"], "finite"),
    ("design-dup-key", ["design", "run", "{d}/study_dup.toml"], "TOML"),
    ("design-bad-toml", ["design", "run", "{d}/bad.toml"], "TOML"),
    ("design-missing", ["design", "run", "{d}/nosuch.toml"], "nosuch.toml"),
    ("design-out-ext", ["design", "run", BENDING, "--out", "{d}/x.txt"], ".txt"),
    ("design-plot-ext", ["design", "run", BENDING, "--plot", "{d}/x.txt"], ".txt"),
    ("design-workers-0", ["design", "run", BENDING, "--workers", "0"], "--workers"),
    ("design-workers-huge", ["design", "run", BENDING, "--workers", "100000"], "--workers"),
    ("design-executor", ["design", "run", BENDING, "--executor", "nosuch"], "nosuch"),
    ("design-scheduler-local", ["design", "run", BENDING, "--scheduler", "tcp://127.0.0.1:1"], "dask"),
    ("design-out-plot-same", ["design", "run", BENDING, "--out", "{d}/a.csv", "--plot", "{d}/a.csv"], "a.csv"),
    # -- the app itself --------------------------------------------------------------------
    ("models-option", ["models", "--extra"], "--extra"),
    ("unknown-command", ["nosuch"], "nosuch"),
    ("memory-env", ["workspace", "extensa", "--samples", "10", "ENV:SOFTCTL_MEMORY_LIMIT=lots"],
     "SOFTCTL_MEMORY_LIMIT"),
]


def test_the_cases_are_many_and_distinct():
    ids = [c[0] for c in CASES]
    assert len(ids) == len(set(ids)) and len(ids) >= 100
    commands = {c[1][0] if c[1][0] not in ("hw", "calibrate", "export", "design") else " ".join(c[1][:2])
                for c in CASES}
    assert {"pose", "workspace", "track", "hw check", "hw identify", "calibrate plan", "calibrate run",
            "export c", "design run", "models"} <= commands


@pytest.mark.parametrize("argv, phrase", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_and_exit_2(inputs, capsys, monkeypatch, argv, phrase):
    args = []
    for a in argv:
        if a.startswith("ENV:"):
            k, v = a[4:].split("=", 1)
            monkeypatch.setenv(k, v)
            continue
        args.append(a.replace("{d}", str(inputs)).replace("{studies}", str(STUDIES)))
    before = sorted(p.name for p in inputs.iterdir())
    t0 = time.monotonic()
    code, out, err = run(capsys, *args)
    took = time.monotonic() - t0
    assert code == 2, (code, out[-500:], err[-2000:])
    assert "Traceback" not in err and "Traceback" not in out
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("softctl: error: "), lines[0]
    assert phrase in lines[0], lines[0]
    assert took < BOUND_S, f"{took:.1f} s: refused only after work started"
    # refused before any output was written
    assert sorted(p.name for p in inputs.iterdir()) == before


@pytest.mark.parametrize("script, args, phrase", [
    ("loaded_experiments.py", ["--phase", "1e9"], "--phase"),
    ("loaded_experiments.py", ["--seed", "-1"], "--seed"),
    ("loaded_experiments.py", ["--dither", "nan"], "not finite"),
    ("loaded_experiments.py", ["--controller", "x"], "invalid choice"),
    ("loaded_experiments.py", ["--bogus"], "--bogus"),
    ("calibrate_log.py", ["--payload", "-1"], "--payload"),
    ("calibrate_log.py", ["--seed", "-2"], "--seed"),
])
def test_example_scripts_refuse_bad_arguments(tmp_path, script, args, phrase):
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, str(ROOT / "examples" / script), *args, "--out-dir", str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{script}: error: ") and phrase in lines[0], r.stderr
    assert "Traceback" not in r.stderr
    assert time.monotonic() - t0 < 60.0
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("script", ["calibrate_log.py", "loaded_experiments.py"])
def test_example_scripts_refuse_an_output_folder_they_cannot_write(tmp_path, script):
    """A missing parent is not created (a mistyped path never grows a tree), /proc is refused also
    for root: one line, exit 2, before any work."""
    for out in (tmp_path / "no" / "such", "/proc/softctl-example"):
        r = subprocess.run([sys.executable, str(ROOT / "examples" / script), "--out-dir", str(out)],
                           capture_output=True, text=True, timeout=120)
        lines = r.stderr.splitlines()
        assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
        assert lines[0].startswith(f"{script}: error: --out-dir {out}: cannot write there: "), lines
    assert not (tmp_path / "no").exists()
