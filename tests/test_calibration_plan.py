"""Excitation plans and the pressure-program controller: inside every limit, played through the
safety layer unchanged, and refused before anything is pressurised when they are not."""
from __future__ import annotations

import json

import numpy as np
import pytest

from _cli import run as _run
from softctl.calibration import excitation, read_log
from softctl.calibration.plan import POSE_FRACTION, load_plan, make_plan
from softctl.control.program import PressureProgram, Program, read_program
from softctl.errors import FileFormatError, LimitError
from softctl.interfaces import Estimate
from softctl.models.extensa import BellowsArm


@pytest.mark.parametrize("payload", [0.0, 2.0])
def test_plan_stays_inside_every_limit_and_excites_every_pattern(payload):
    m = BellowsArm()
    plan = make_plan(m, duration=12.0, known_payload=payload, seed=4)
    segs = plan.segments()
    assert [s.payload for s in segs] == ([0.0, payload] if payload else [0.0])
    lo, hi = m.pressure_limits()
    P, t = plan.pressures, plan.t
    assert np.all(P >= lo) and np.all(P <= hi)
    assert np.all(np.diff(t) > 0) and t[0] == 0.0
    for s in segs:
        Ps = P[s.start:s.stop]
        assert np.all(Ps[0] == 0) and np.all(Ps[-1] == 0)                       # from and back to vented
        slope = np.abs(np.diff(Ps, axis=0)) * 50.0
        assert slope.max() <= 0.9 * 2e6 + 1e-6                                    # 90 % of the default slew limit
        # the pose of every sample, from the model itself, inside the inner part of the limits
        pose = m.evaluate(Ps, payload=s.payload)
        p = m.params
        margin = 0.5 * (1 - POSE_FRACTION) * (p.length_max - p.length_min)
        assert np.all(pose.length >= p.length_min + margin - 1e-9) and np.all(pose.length <= p.length_max - margin)
        assert np.all(pose.alpha <= POSE_FRACTION * p.alpha_max)
    from softctl.calibration import RunLog

    rep = excitation(m, RunLog(pressures=P, pressure_source="commanded", payload=plan.payload, measured={}))
    assert rep.excited == ["mean", "cos1", "sin1", "cos2", "sin2", "cos3"] and rep.condition < 10


def test_plan_follows_narrower_limits_and_a_slower_slew_and_refuses_impossible_ones():
    m = BellowsArm()
    plan = make_plan(m, duration=8.0, limits=(np.full(6, -20e3), np.full(6, 80e3)), slew_rate=2e5)
    assert plan.pressures.min() >= -20e3 and plan.pressures.max() <= 80e3
    assert np.abs(np.diff(plan.pressures, axis=0)).max() * 50 <= 0.9 * 2e5 + 1e-6
    with pytest.raises(LimitError, match="must include 0 Pa"):
        make_plan(m, limits=(np.full(6, 10e3), np.full(6, 80e3)))
    with pytest.raises(LimitError, match="duration"):
        make_plan(m, duration=1e9)
    with pytest.raises(LimitError, match="slew limit 100 kPa/s"):
        plan.check(*m.pressure_limits(), slew_rate=1e5)


def test_pressure_program_interpolates_and_holds_the_ends():
    prog = PressureProgram(Program(np.array([1.0, 2.0, 4.0]), np.array([[0.0, 0], [10e3, -10e3], [30e3, 10e3]]),
                                   np.array([0.0, 0.5, 0.5])))
    step = lambda t: prog.make_step(Estimate(t=t, pressures=np.zeros(2)))    # noqa: E731
    np.testing.assert_allclose(step(10.0), [0, 0])                 # first step: program time 0
    np.testing.assert_allclose(step(10.5), [5e3, -5e3])
    np.testing.assert_allclose(step(12.0), [20e3, 0])
    assert prog.info["known_payload"] == 0.5
    np.testing.assert_allclose(step(99.0), [30e3, 10e3])


def test_plan_played_on_the_sim_rig_passes_the_safety_layer_unchanged(tmp_path):
    from softctl.hardware.plant import build_plant
    from softctl.loop import read_log as read_loop_log
    from softctl.loop import run_loop

    m = BellowsArm()
    plan = make_plan(m, duration=6.0, known_payload=0.9, seed=2)
    for seg in plan.segments():
        plant = build_plant("sim", {"payload": seg.payload}, ["sim-length"], rate=50.0)
        log = tmp_path / f"seg{seg.index}.csv"
        res = run_loop(plant, plan.controller(seg), None, steps=int(round(seg.duration * 50)) + 1, log=log)
        assert res.clamps == 0 and res.slew_limited == 0
        d = read_loop_log(log)
        sent = np.stack([d[f"sent_{i}"] for i in range(1, 7)], axis=1)
        np.testing.assert_allclose(sent, plan.pressures[seg.start:seg.stop], atol=1e-6)
        assert np.all(d["ctrl_known_payload"] == seg.payload)
        # the calibration reads the plan's known payload from the log
        assert np.all(read_log(log, m).payload == seg.payload)


def test_plan_file_round_trip_and_errors(tmp_path, capsys):
    out = tmp_path / "plan.csv"
    code, stdout, err = _run(capsys, "calibrate", "plan", "extensa", "--out", str(out), "--duration", "8",
                             "--known-payload", "0.9", "--json")
    assert code == 0, err
    s = json.loads(stdout)
    assert [g["payload_kg"] for g in s["segments"]] == [0.0, 0.9] and all(p["excited"] for p in s["patterns"])
    plan = load_plan(out, BellowsArm())
    assert plan.duration == pytest.approx(s["duration_s"])
    code, _, err = _run(capsys, "calibrate", "plan", "extensa", "--out", str(out))
    assert code == 2 and "exists" in err
    bad = tmp_path / "bad.csv"
    bad.write_text("t,P1,P2,P3,P4,P5\n0,0,0,0,0,0\n")
    with pytest.raises(FileFormatError, match="missing column 'P6'"):
        read_program(bad, 6)
    bad.write_text("t,P1,P2,P3,P4,P5,P6\n0,0,0,0,0,0,0\n0,0,0,0,0,0,0\n")
    with pytest.raises(FileFormatError, match="t must increase; row 2"):
        read_program(bad, 6)


def test_calibrate_run_refuses_a_plan_outside_the_rig_before_pressurising(tmp_path, capsys):
    plan = tmp_path / "fast.csv"
    plan.write_text("t,P1,P2,P3,P4,P5,P6,payload\n0,0,0,0,0,0,0,0\n0.02,0,0,90000,0,0,0,0\n0.04,0,0,0,0,0,0,0\n")
    log = tmp_path / "run.csv"
    code, _, err = _run(capsys, "calibrate", "run", "extensa", "--controller", "sim", "--sensor", "sim-length",
                        "--plan", str(plan), "--log", str(log))
    assert code == 2 and err.count("\n") == 1 and "bellows 3 changes at 4500 kPa/s" in err
    assert not list(tmp_path.glob("run*.csv"))
    code, _, err = _run(capsys, "calibrate", "run", "extensa", "--controller", "sim", "--sensor", "sim-length",
                        "--known-payload", "2", "--log", str(log))
    assert code == 2 and "--loaded-opt payload=2" in err and not list(tmp_path.glob("run*.csv"))
    code, _, err = _run(capsys, "calibrate", "run", "extensa", "--controller", "sim", "--sensor", "sim-length",
                        "--log", str(log), "--out", str(tmp_path / "no" / "arm.toml"))
    assert code == 2 and "does not exist" in err and not list(tmp_path.glob("run*.csv"))
    # a rig that reports its true payload must carry the plan's known weight
    code, _, err = _run(capsys, "calibrate", "run", "extensa", "--controller", "sim", "--sensor", "sim-length",
                        "--duration", "4", "--known-payload", "2", "--loaded-opt", "payload=0.5", "--log", str(log),
                        "--out", str(tmp_path / "arm.toml"))
    assert code == 2 and err.count("\n") == 1
    assert "segment 2: the rig reports a payload of 0.5 kg, but the plan's known weight is 2 kg" in err
    assert not (tmp_path / "arm.toml").exists() and (tmp_path / "run-2.csv").exists()
