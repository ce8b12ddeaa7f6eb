"""``softctl hw identify``: the wiring check recovers a scrambled, partly dead, leaking, sign-flipped
bench exactly; the ground truth is the simulated rig's hidden wiring, given here as its options."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from _cli import opts, run
from softctl.errors import InputError
from softctl.hardware import HardwarePlant, SafetyConfig, build_plant
from softctl.hardware.identify import identify
from softctl.hardware.sim import SimIMU, SimLengthEncoder, SimRig
from softctl.hardware.wiring import load_wiring
from softctl.models import get_model

#: the hidden truth: bellows 1..6 on driver channels 7, 2, 9, 4, 1, 6 of 10; channels 3 and 8 dead
#: (spares), 5 and 10 spare but working; bellows 3's channel 9 leaks 40 %; bellows 4's sensor
#: (channel 4) reads with the wrong sign, bellows 2's (channel 2) half the pressure
BENCH = {"channels": "10", "wiring": "7,2,9,4,1,6", "dead": "3,8", "leak": "9:0.4",
         "pressure_gain": "4:-1,2:0.5"}
TRUE_MAP = [7, 2, 9, 4, 1, 6]




class JournalledRig(SimRig):
    """The simulated rig, keeping every set-point vector it was sent."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.sent = []

    def write(self, pressures):
        super().write(pressures)
        self.sent.append(np.array(pressures, float))


def test_identify_recovers_the_scrambled_bench_exactly():
    kw = {k: v for k, v in BENCH.items()}
    rig = JournalledRig(channels=10, wiring=kw["wiring"], dead=kw["dead"], leak=kw["leak"],
                        pressure_gain=kw["pressure_gain"], seed=4)
    plant = HardwarePlant(rig, [("imu", SimIMU(rig)), ("enc", SimLengthEncoder(rig))], rate=50,
                          safety=SafetyConfig(thread=False))
    res = identify(plant, get_model("extensa"))
    d = res.as_dict()
    assert res.complete and d["channel_map"]["channel_map"] == TRUE_MAP
    assert d["dead"] == [3, 8] and d["unconnected"] == [5, 10] and d["leaking"] == [9]
    assert d["sign_flipped"] == [4] and d["missing_bellows"] == []
    gains = res.channel_map.gains
    assert gains[[0, 2, 4, 5]].tolist() == [1.0] * 4 and gains[3] == -1.0
    assert gains[1] == pytest.approx(0.5, abs=0.08)
    leak = next(f for f in res.findings if f.channel == 8)
    assert leak.delivered == pytest.approx(0.6, abs=0.1)
    # every mapped channel's bend says where its bellows is: the paper's 60 i deg, within a few deg
    for f in res.findings:
        if f.bellows is not None:
            assert math.degrees(f.model_azimuth) == pytest.approx(60.0 * (f.bellows + 1) % 360, abs=1e-9)
            assert abs(math.degrees(f.angle_error)) < 8
    # through the safety layer, one channel at a time, never above the test pressure
    sent = np.array(rig.sent)
    assert rig.out_of_limits == 0 and sent.max() <= 10e3 and sent.min() >= 0
    assert np.all((sent > 0).sum(axis=1) <= 1)
    assert plant.safe.stats()["clamps"] == 0 and not plant.safe.is_open


def test_identify_with_a_tip_tracker_instead_of_an_imu():
    plant = build_plant("sim", {**BENCH, "seed": "5"}, ["sim-tip"], rate=50, safety=SafetyConfig(thread=False))
    res = identify(plant, get_model("extensa"))
    assert res.channel_map is not None and res.channel_map.labels() == TRUE_MAP
    assert res.sensors == ["x", "y", "z"]


def test_a_hold_too_short_for_the_valves_is_refused_not_misread():
    """0.2 s holds on valves with a 0.1 s lag end in the transient (a healthy channel would read as
    leaking or dead): an error naming the channel and --settle, before any result exists."""
    from softctl.errors import InputError

    plant = build_plant("sim", {}, ["sim-imu"], rate=50, safety=SafetyConfig(thread=False))
    with pytest.raises(InputError, match=r"^channel 1's pressure reading was still changing at the end of its "
                                         r"0.2 s hold \(\+\d+ Pa over its last quarter, \d+\.\d % of the 10000 Pa "
                                         r"test pressure\).*give a longer --settle"):
        identify(plant, get_model("extensa"), settle=0.2)
    assert not plant.safe.is_open
    res = identify(build_plant("sim", {}, ["sim-imu"], rate=50, safety=SafetyConfig(thread=False)),
                   get_model("extensa"), settle=0.6)
    assert res.channels_with("ok") == [0, 1, 2, 3, 4, 5]                  # 0-based driver channels


def test_a_length_encoder_alone_finds_faults_but_no_map():
    plant = build_plant("sim", BENCH, ["sim-length"], rate=50, safety=SafetyConfig(thread=False))
    res = identify(plant, get_model("extensa"))
    assert res.channel_map is None and not res.complete
    assert res.channels_with("dead") == [2, 7] and res.channels_with("unconnected") == [4, 9]
    assert any("cannot tell the bellows apart" in p for p in res.problems)


def test_a_rotated_layout_is_measured():
    """The bench mounted turned by 0.2 rad: the map is still 1:1, the rotation is reported."""
    from softctl.models.extensa import BellowsArmParams

    rig = SimRig(params=BellowsArmParams(angle_offset=0.2), offset_scale=0, rest_length_offset=0)
    # 0.1 deg IMU noise: 25 samples of a 2.6 deg bend give each direction to ~0.4 deg
    plant = HardwarePlant(rig, [("imu", SimIMU(rig, noise=math.radians(0.1)))], rate=50,
                          safety=SafetyConfig(thread=False))
    res = identify(plant, get_model("extensa"))
    assert res.channel_map.labels() == [1, 2, 3, 4, 5, 6]
    assert math.degrees(res.layout_rotation) == pytest.approx(math.degrees(0.2), abs=1.0)
    assert "deg from the model's layout" in res.table()


def test_foldable_module_wiring():
    plant = build_plant("sim", {"model": "foldable", "channels": "4", "wiring": "2,4,1"}, ["sim-imu"], rate=50,
                        safety=SafetyConfig(thread=False))
    res = identify(plant, get_model("foldable"))
    assert res.channel_map.labels() == [2, 4, 1] and res.channels_with("unconnected") == [2]


def test_refuses_a_plant_without_pose_sensors_before_pressurising():
    rig = JournalledRig()
    plant = HardwarePlant(rig, [], rate=50, safety=SafetyConfig(thread=False))
    with pytest.raises(InputError, match="needs a pose sensor"):
        identify(plant, get_model("extensa"))
    assert not np.any(rig.sent) and not plant.safe.is_open


def test_cli_table_json_and_out(tmp_path, capsys):
    out = tmp_path / "arm.toml"
    code, text, err = run(capsys, "hw", "identify", *opts(BENCH), "--sensor", "sim-imu", "--out", str(out))
    assert code == 0, err
    assert "channel map: bellows 1..6 -> driver channels 7,2,9,4,1,6 of 10; 3, 5, 8, 10 held vented" in text
    assert "--opt channel_map=7,2,9,4,1,6" in text and f"[wiring] written to {out}" in text
    lines = {int(line.split()[0]): line for line in text.splitlines() if line.split() and line.split()[0].isdigit()}
    assert "dead" in lines[3] and "leaking" in lines[9] and "unconnected" in lines[5] and "wrong sign" in lines[4]
    table = load_wiring(out)
    assert [c + 1 for c in table.channels] == TRUE_MAP and table.driver_channels == 10
    assert table.pressure_gain[3] == -1.0
    assert "dead driver channels: 3, 8" in out.read_text()
    # the file drives the bench: track with --params applies the map
    code, text, err = run(capsys, "track", "extensa", "--duration", "2", *opts(BENCH),
                          "--params", str(out), "--sensor", "sim-imu", "--sensor", "sim-length", "--json")
    assert code == 0, err
    s = json.loads(text.splitlines()[-1])
    assert s["channel_map"]["channel_map"] == TRUE_MAP and s["constraint_violations"] == 0
    # never over an existing file without --force
    code, _, err = run(capsys, "hw", "identify", *opts(BENCH), "--sensor", "sim-imu", "--out", str(out))
    assert code == 2 and "exists; use --force" in err and err.count("\n") == 1


def test_cli_force_keeps_the_rest_of_the_file_and_never_writes_an_input(tmp_path, capsys):
    arm = tmp_path / "arm.toml"
    arm.write_text('model = "extensa"\n\n[params]\nrest_length = 0.25\n\n[wiring]\nchannel_map = [1, 2, 3, 4, 5, 6]\n'
                   'driver_channels = 10\n\n[correction]\nlength = [0, 0, 0, 0, 0, 0, 0]\n')
    code, _, err = run(capsys, "hw", "identify", *opts(BENCH), "--sensor", "sim-imu", "--params", str(arm),
                       "--out", str(arm), "--force")
    assert code == 2 and "is an input of this command" in err
    other = tmp_path / "other.toml"
    other.write_text(arm.read_text())
    code, text, err = run(capsys, "hw", "identify", *opts(BENCH), "--sensor", "sim-imu", "--params", str(arm),
                          "--out", str(other), "--force", "--json")
    assert code == 0, err
    rep = json.loads(text)
    assert rep["written"] == str(other) and rep["current_map"]["channel_map"] == [1, 2, 3, 4, 5, 6]
    assert {"bellows": 1, "was": 1, "now": 7} in rep["swapped"]
    new = other.read_text()
    assert "[params]\nrest_length = 0.25" in new and "[correction]\nlength = [0, 0, 0, 0, 0, 0, 0]" in new
    assert [c + 1 for c in load_wiring(other).channels] == TRUE_MAP and new.count("[wiring]") == 1
    link = tmp_path / "link.toml"
    link.symlink_to(tmp_path / "target.toml")
    code, _, err = run(capsys, "hw", "identify", *opts(BENCH), "--sensor", "sim-imu", "--out", str(link))
    assert code == 2 and "symbolic link" in err and not (tmp_path / "target.toml").exists()


def test_cli_incomplete_map_exits_1_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "arm.toml"
    # channel 9 (bellows 3) dead: no channel drives bellows 3
    code, text, err = run(capsys, "hw", "identify", *opts({**BENCH, "dead": "3,8,9", "leak": ""}), "--sensor",
                          "sim-imu", "--out", str(out), "--json")
    assert code == 1 and not out.exists()
    rep = json.loads(text)
    assert rep["complete"] is False and rep["missing_bellows"] == [3] and rep["channel_map"] is None
    assert "no channel drives bellows 3" in " ".join(rep["problems"]) and "not written" in err
