"""Trajectories (built-ins, CSV files and their errors), the workspace report, tracking on the
sim rig through the run loop, and the ``softctl track`` command."""
import json
import math

import numpy as np
import pytest

from softctl.cli.main import main
from softctl.control.trajectory import Trajectory, builtin, from_csv, load
from softctl.control.tracking import OpenLoopInverse, run_tracking
from softctl.control.workspace_check import check_trajectory
from softctl.errors import FileFormatError, UnknownNameError
from softctl.models import get_model


#: the keys of ``softctl track --json`` (README)
SUMMARY_KEYS = {"rms_tip_error_m", "max_tip_error_m", "solve_ms", "constraint_violations", "fallbacks",
                "disturbance_rejects", "steps",
                "channel_map", "unused_measurements", "fault", "stop_signal", "vent_failure", "sensor_rejects",
                "sensor_rejects_by_key", "log_rows", "fault_row_lost", "late_steps", "keeps_real_time"}


@pytest.fixture(scope="module")
def arm():
    return get_model("extensa")


def test_figure8_is_the_benchmark_shape(arm):
    tr = builtin("figure8", arm, duration=10.0, dt=0.02, approach=0.0)
    bx, by, length = tr.pose.T
    alpha = np.degrees(np.hypot(bx, by))
    assert alpha.min() == pytest.approx(20.0, abs=0.05) and alpha.max() == pytest.approx(60.0, abs=0.05)
    assert length.min() == pytest.approx(0.32, abs=1e-4) and length.max() == pytest.approx(0.38, abs=1e-4)
    assert tr.t.size == 501
    # every sample is reachable, and the static-inverse pressures reproduce its tip
    rep = check_trajectory(arm, tr.resample(0.5))
    assert rep.inside
    assert np.allclose(arm.raw(rep.pressures)["tip"], tr.resample(0.5).tip, atol=1e-9)


def test_interpolation_and_preview():
    tr = Trajectory(np.array([0.0, 1.0, 3.0]), np.array([[0, 0, 0.3], [1, 0, 0.3], [1, 2, 0.3]], float))
    assert np.allclose(tr.at([0.5, 2.0, 9.0]), [[0.5, 0, 0.3], [1, 1, 0.3], [1, 2, 0.3]])
    assert np.allclose(tr.preview(0.0, 0.5, 2), [[0.5, 0, 0.3], [1, 0, 0.3]])
    # the uniform-grid fast path of preview gives the values of at()
    u = builtin("figure8", get_model("extensa"), duration=2.0, dt=0.02)
    for t0 in (-0.5, 0.0, 0.013, 1.0, 1.99, 3.0):
        steps = 0.02 * np.arange(1, 21)
        assert np.allclose(u.preview(t0, 0.02, 20), u.at(t0 + steps), rtol=0, atol=1e-15)
    # a preview step of two samples from a sample time is every second sample (a read-only
    # view); from between samples, or running past the end, it interpolates and holds
    for t0 in (0.0, 0.48, 0.5, 0.51, 1.7):
        p = u.preview(t0, 0.04, 10)
        assert np.allclose(p, u.at(t0 + 0.04 * np.arange(1, 11)), rtol=0, atol=1e-15)
    assert not u.preview(0.48, 0.04, 10).flags.writeable



def test_at_on_a_uniform_grid_is_linear_interpolation():
    """The uniform-grid path of at() against np.interp per coordinate (held at the ends),
    at sample instants, between them and outside the trajectory."""
    u = builtin("figure8", get_model("extensa"), duration=2.0, dt=0.001)
    assert u._grid() is not None
    rng = np.random.default_rng(4)
    times = np.concatenate([rng.uniform(-0.5, 2.5, 400), u.t[::37], [0.0, 2.0, 1e-12, 2.0 - 1e-12]])
    expect = np.stack([np.interp(times, u.t, u.tip[:, j]) for j in range(3)], axis=1)
    np.testing.assert_allclose(u.at(times), expect, rtol=0, atol=1e-15)
    # a non-uniform trajectory keeps the searched path
    tr = Trajectory(np.array([0.0, 1.0, 3.0, 3.5]), np.arange(12.0).reshape(4, 3))
    assert tr._grid() is None
    np.testing.assert_allclose(tr.at(times), np.stack([np.interp(times, tr.t, tr.tip[:, j])
                                                       for j in range(3)], axis=1), rtol=0, atol=1e-14)


def _write(tmp_path, text, name="t.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_csv_xyz_and_pose(tmp_path, arm):
    tr = from_csv(_write(tmp_path, "t,x,y,z\n0,0,0,0.3\n1,0.01,0,0.3\n"))
    assert np.allclose(tr.at(0.5), [[0.005, 0, 0.3]])
    tr = from_csv(_write(tmp_path, "t,alpha,beta,length\n0,0,0,0.3\n1,0.5,1.0,0.35\n"), arm)
    a, b, l = 0.5, 1.0, 0.35        # CC tip by hand
    expect = [l * (1 - math.cos(a)) / a * math.cos(b), l * (1 - math.cos(a)) / a * math.sin(b),
              l * math.sin(a) / a]
    assert np.allclose(tr.tip[1], expect, atol=1e-12)


@pytest.mark.parametrize("text, match", [
    ("t,x,y\n0,0,0\n", r"line 1: missing column 'z'"),
    ("t,x,y,z\n0,0,0,0.3\n1,0,zz,0.3\n", r"line 3, column 3: 'zz' is not a number"),
    ("t,x,y,z\n0,0,0,0.3\n1,0,0,0.3\n1,0,0,0.3\n", r"line 4, column 1: time 1 s does not increase"),
    ("0,0,0,0.3\n", r"header"),
])
def test_malformed_files_name_line_and_column(tmp_path, text, match):
    with pytest.raises(FileFormatError, match=match):
        from_csv(_write(tmp_path, text))


def test_unknown_trajectory_name(arm):
    with pytest.raises(UnknownNameError, match="figure8"):
        load("spiral", arm)


def test_outside_workspace_report(arm):
    # a straight-up line that leaves the length limit (0.5 m) after t = 1/3 s
    t = np.linspace(0, 1, 11)
    tr = Trajectory(t, np.stack([0 * t, 0 * t, 0.4 + 0.3 * t], axis=1))
    rep = check_trajectory(arm, tr)
    assert not rep.inside
    assert rep.n_outside == 7                       # t = 0.4 .. 1.0: z = 0.52 .. 0.70
    assert rep.worst_time == pytest.approx(1.0)
    assert rep.worst_distance == pytest.approx(0.2, abs=1e-6)
    assert rep.first_time == pytest.approx(0.4)
    msg = rep.message()
    assert "200.00 mm" in msg and "length" in msg and "t = 1.000 s" in msg
    assert check_trajectory(arm, builtin("figure8", arm, duration=2.0, dt=0.1)).inside


def test_tracking_on_sim_rig_beats_open_loop(arm):
    tr = builtin("figure8", arm, duration=3.0, dt=0.02, period=6.0)
    mpc = run_tracking(arm, tr, sensors=["sim-length", "sim-imu"])
    ol = run_tracking(arm, tr, mpc=OpenLoopInverse(arm, tr, 0.02, rate_max=20e3))
    s = mpc.summary()
    assert set(s) == SUMMARY_KEYS
    assert s["channel_map"] is None and s["unused_measurements"] == []
    assert s["fault"] is None and s["stop_signal"] is None and s["vent_failure"] is None
    assert s["sensor_rejects"] == 0 and s["sensor_rejects_by_key"] == {}
    assert s["steps"] == 150 and s["constraint_violations"] == 0
    e_mpc = math.sqrt(np.mean(mpc.tip_error[75:] ** 2))
    e_ol = math.sqrt(np.mean(ol.tip_error[75:] ** 2))
    assert e_mpc < 0.3 * e_ol                        # rig with hidden offsets: feedback wins


def test_cli_track_json(tmp_path):
    plot = tmp_path / "p.png"
    with pytest.raises(SystemExit) as ex:
        main(["track", "extensa", "--duration", "1", "--json", "--plot", str(plot)])
    assert ex.value.code == 0
    assert plot.stat().st_size > 1000


def test_cli_track_json_output(capsys):
    with pytest.raises(SystemExit):
        main(["track", "foldable", "--duration", "0.6", "--json"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(out) == SUMMARY_KEYS
    assert set(out["solve_ms"]) == {"median", "p95", "p99", "max"}
    assert out["steps"] == 30 and out["fallbacks"] == 0


def test_cli_track_bad_file_one_line(tmp_path, capsys):
    p = _write(tmp_path, "t,x,y,z\n0,0,0,0.3\n1,0,abc,0.3\n")
    with pytest.raises(SystemExit) as ex:
        main(["track", "extensa", "--trajectory", str(p), "--json"])
    assert ex.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "line 3, column 3" in err[0]


def test_cli_track_reports_outside_before_run(tmp_path, capsys):
    p = _write(tmp_path, "t,x,y,z\n0,0,0,0.45\n0.4,0,0,0.7\n")
    with pytest.raises(SystemExit):
        main(["track", "extensa", "--trajectory", str(p), "--json"])
    err = capsys.readouterr().err
    assert "leaves the workspace" in err and "length" in err


def test_pick_and_place_example_grips_at_a(tmp_path):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "pick_and_place.py"
    spec = importlib.util.spec_from_file_location("pick_and_place", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    res = mod.main(out=str(tmp_path / "p.png"), duration=4.0)
    assert (tmp_path / "p.png").stat().st_size > 1000
    g = get_model("manipulator").gripper_index
    close = get_model("manipulator").params.grip_close_pressure
    t, cmd = res.t, res.commands[:, g]
    assert np.all(cmd[t < 2.99] == 0.0)                    # open on the way to A
    assert cmd[-1] == pytest.approx(close)                  # closed at A (ramped at the rate bound)
    at_a = (t >= 3.0) & (t < 4.0)
    # the tip holds above A while the gripper closes (sim rig with hidden offsets and noise)
    assert np.max(np.linalg.norm(res.tip[at_a] - res.points["A"], axis=1)) < 6e-3
    assert res.summary()["fallbacks"] == 0 and res.summary()["constraint_violations"] == 0


def test_settled_error_leaves_out_the_start_from_rest():
    from softctl.control.tracking import TrackingResult

    t = np.arange(0, 3, 0.5)
    ref = np.zeros((t.size, 3))
    tip = np.zeros((t.size, 3))
    tip[0, 0] = 0.1            # the start transient
    tip[3:, 1] = 0.002         # 2 mm later on
    r = TrackingResult(t=t, ref=ref, tip=tip, commands=np.zeros((t.size, 6)), solve_time=np.zeros(t.size),
                       fallbacks=0, steps=t.size, constraint_violations=0, lo=np.zeros(6), hi=np.ones(6))
    rms, mx = r.settled_error(1.0)
    assert mx == pytest.approx(0.002) and rms == pytest.approx(0.002 * np.sqrt(3 / 4))
    assert r.summary()["max_tip_error_m"] == pytest.approx(0.1)


@pytest.mark.parametrize("args, msg", [
    (["--log", "{d}/params.toml"], "--log {d}/params.toml: unsupported extension '.toml'"),
    (["--plot", "{d}/x.txt"], "--plot {d}/x.txt: unsupported extension '.txt'; use .png, .pdf, .svg"),
    (["--log", "{d}/old.csv"], "--log {d}/old.csv exists; use --force to replace it"),
    (["--log", "{d}/link.csv"], "--log {d}/link.csv is a symbolic link; refusing to write through it"),
    (["--log", "{d}/none/run.csv"], "--log {d}/none/run.csv: folder {d}/none does not exist"),
    (["--log", "{d}/traj.csv", "--trajectory", "{d}/traj.csv"], "it is an input of this command"),
    (["--log", "{d}/a.png", "--plot", "{d}/a.png"], "--log {d}/a.png: it is another output of this command"),
    (["--log", "{d}/a.csv", "--plot", "{d}/b.png", "--trajectory", "{d}/b.png"], "--plot {d}/b.png: it is an input"),
    (["--sensor-health", "silent_time=0"], "sensor health silent_time = 0.0 s is outside [0.01, 60] s"),
])
def test_cli_track_outputs_checked_before_the_run(tmp_path, capsys, args, msg):
    d = str(tmp_path)
    (tmp_path / "params.toml").write_text("k = 1900.0\n")
    (tmp_path / "old.csv").write_text("precious\n")
    (tmp_path / "traj.csv").write_text("t,x,y,z\n0,0,0,0.3\n1,0,0,0.31\n")
    (tmp_path / "link.csv").symlink_to(tmp_path / "params.toml")
    with pytest.raises(SystemExit) as ex:
        main(["track", "extensa", "--duration", "0.2", *[a.format(d=d) for a in args]])
    err = capsys.readouterr().err
    assert ex.value.code == 2 and err.count("\n") == 1 and err.startswith("softctl: error: ")
    assert msg.format(d=d) in err
    assert (tmp_path / "old.csv").read_text() == "precious\n"            # nothing clobbered
    assert (tmp_path / "params.toml").read_text() == "k = 1900.0\n"
    assert (tmp_path / "traj.csv").read_text().startswith("t,x,y,z")


def test_cli_track_force_replaces_and_writes_mcap(tmp_path, capsys):
    pytest.importorskip("mcap")
    from softctl.loop import read_log

    log, plot = tmp_path / "run.mcap", tmp_path / "run.svg"
    log.write_text("old")
    with pytest.raises(SystemExit) as ex:
        main(["track", "extensa", "--duration", "0.4", "--log", str(log), "--plot", str(plot), "--force",
              "--json"])
    assert ex.value.code == 0, capsys.readouterr().err
    s = json.loads(capsys.readouterr().out)
    d = read_log(log)
    assert len(d["step"]) == s["steps"] == s["log_rows"] == 20
    assert plot.read_bytes().lstrip().startswith(b"<?xml")


def test_cli_track_stopped_by_a_fault_still_writes_summary_json_and_plot(tmp_path, capsys, monkeypatch):
    """An exception in the middle of the run (here the MPC's own, at step 12): vented, the
    summary and the plot of the 12 steps that ran, one line, exit 2."""
    from softctl.control import mpc as mpc_module

    real = mpc_module.make_controller

    def failing(*a, **kw):
        ctrl = real(*a, **kw)
        step = ctrl.make_step

        def make_step(x):
            if float(x.t) >= 0.24 - 1e-9:
                raise RuntimeError("solver workspace corrupted")
            return step(x)

        ctrl.make_step = make_step
        return ctrl

    monkeypatch.setattr("softctl.control.tracking.make_controller", failing)
    log, plot = tmp_path / "run.csv", tmp_path / "run.png"
    with pytest.raises(SystemExit) as ex:
        main(["track", "extensa", "--duration", "1", "--log", str(log), "--plot", str(plot), "--json"])
    out, err = capsys.readouterr()
    assert ex.value.code == 2
    assert err.count("\n") == 1 and err.startswith("softctl: error: RuntimeError: solver workspace corrupted")
    assert "12 steps ran; vented and closed" in err
    s = json.loads(out)
    assert s["steps"] == 12 and s["fault"] == "RuntimeError: solver workspace corrupted"
    assert plot.stat().st_size > 1000
    from softctl.loop import read_log

    d = read_log(log)
    assert len(d["step"]) == 13 and d["fault"][-1] == "RuntimeError: solver workspace corrupted"


def test_violation_counter_counts_each_kind_once_per_row(arm):
    from softctl.control.tracking import _ViolationCounter

    lo, hi = np.full(6, -100e3), np.full(6, 200e3)
    vc = _ViolationCounter(arm, lo, hi, 5e3, 6)
    ok = {"step": 0, "true_length": 0.3, "true_alpha": 0.5, **{f"cmd_{i + 1}": 1e3 for i in range(6)}}
    rows = [
        (ok, 0),
        ({**ok, "cmd_3": 200e3 + 2.0}, 1),                 # above the bound (and a rate jump)
        ({**ok, "cmd_3": 1e3}, 1),                          # back: a rate jump of ~199 kPa
        ({**ok, "cmd_1": 1e3 + 4e3}, 0),                    # within the rate bound
        ({**ok, "cmd_2": float("nan")}, 0),                 # no command value: nothing to judge
        ({**ok, "true_length": 0.55}, 1),                   # beyond length_max
        ({**ok, "true_alpha": math.radians(101)}, 1),       # beyond alpha_max
        ({**ok, "cmd_6": -100e3 - 0.5}, 1),                 # 0.5 Pa below: tolerated; rate jump counted
        ({"step": None, "cmd_1": 1e9}, 0),                  # a fault row
    ]
    total = 0
    for row, expect in rows:
        before = vc.count
        vc(row)
        assert vc.count - before == expect, row
        total += expect
    assert vc.count == total == 5
