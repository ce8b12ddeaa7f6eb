"""Channel maps: parsing, the [wiring] table, the plant applying a map through the safety layer,
1-based log columns, sensor keys learned from readings, and the bellows numbering of the papers."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from _cli import opts, run
from softctl.errors import FileFormatError, InputError, ParameterError, ShapeError
from softctl.hardware import HardwarePlant, SafetyConfig, build_plant
from softctl.hardware.sim import SimLengthEncoder, SimRig
from softctl.hardware.wiring import ChannelMap, load_wiring, resolve_map
from softctl.loop import read_log, run_loop


class Const:
    def __init__(self, u):
        self.u = np.asarray(u, float)
        self.info = {}

    def make_step(self, x):
        return self.u



# -- the map itself ---------------------------------------------------------------------

def test_map_from_labels_expands_and_picks_by_hand():
    m = ChannelMap.from_labels("3,4,1,2,6,5", 8)
    assert m.channels == (2, 3, 0, 1, 5, 4) and m.n_model == 6 and m.unused == (6, 7)
    assert m.labels() == [3, 4, 1, 2, 6, 5] and m.text() == "3,4,1,2,6,5" and not m.is_identity
    u = np.array([10.0, 20, 30, 40, 50, 60])
    # bellows 1 -> channel 3 (index 2), bellows 3 -> channel 1 (index 0), ...; 7 and 8 vented
    np.testing.assert_array_equal(m.expand(u), [30, 40, 10, 20, 60, 50, 0, 0])
    np.testing.assert_array_equal(m.pick(m.expand(u)), u)
    g = ChannelMap.from_labels([3, 4, 1, 2, 6, 5], 8, pressure_gain=(1, 1, -1, 1, 2, 1))
    # bellows 3 (on channel 1) has a sign-flipped sensor, bellows 5 (on channel 6) one reading double
    np.testing.assert_array_equal(g.measured([-30, 40, 10, 20, 60, 100, 0, 0]), [10, 20, 30, 40, 50, 60])
    assert ChannelMap.identity(6).is_identity and ChannelMap.identity(6).unused == ()
    with pytest.raises(ShapeError, match=r"shape \(8,\) but the arm has 6 bellows"):
        m.expand(np.zeros(8))
    assert "bellows 1..6 -> driver channels 3,4,1,2,6,5 of 8; 7, 8 held vented" in m.describe()


@pytest.mark.parametrize("text, n, msg", [
    ("3,3,1", 4, "driver channel 3 is given to bellows 1 and 2"),
    ("1,9", 8, r"bellows 2 -> channel 9 is not a driver channel 1..8"),
    ("0,1", 8, "driver channels are numbered from 1"),
    ("1,x", 8, r"item 2 \('x'\) is not a channel number"),
    ("1.5", 8, "is not a channel number"),
    ("", 8, "is not a channel number"),
])
def test_bad_maps_name_the_item(text, n, msg):
    with pytest.raises(ParameterError, match=msg):
        ChannelMap.from_labels(text, n)


def test_held_limits_vent_the_unused_channels():
    m = ChannelMap.from_labels("2,1", 4)
    lo, hi = m.held_limits(np.full(4, -1e5), np.full(4, 2e5))
    np.testing.assert_array_equal(lo, [-1e5, -1e5, 0, 0])
    np.testing.assert_array_equal(hi, [2e5, 2e5, 0, 0])
    with pytest.raises(ParameterError, match="unused driver channel 3 must be held at 0 Pa"):
        m.held_limits([0, 0, 1e3, 0], [1e5, 1e5, 2e5, 1e5])
    cfg = m.safety_config(SafetyConfig(limits=(-5e4, 1e5)), (np.full(4, -1e5), np.full(4, 2e5)))
    np.testing.assert_array_equal(cfg.limits[0], [-5e4, -5e4, 0, 0])
    np.testing.assert_array_equal(cfg.limits[1], [1e5, 1e5, 0, 0])


def test_resolve_map_defaults_and_refusals():
    assert resolve_map(6, n_inputs=6).is_identity
    with pytest.raises(ParameterError, match=r"16 channels and the model 6 inputs.*--opt channel_map=C1,...,C6"
                                             r".*\[wiring\] table.*softctl hw identify"):
        resolve_map(16, n_inputs=6)
    with pytest.raises(ParameterError, match="fewer than the model's 6 inputs"):
        resolve_map(4, n_inputs=6)
    with pytest.raises(ParameterError, match="names 3 driver channels, but the model has 6 inputs"):
        resolve_map(8, "1,2,3", n_inputs=6)
    table = ChannelMap.from_labels("2,1,3", 4, source="f.toml [wiring]")
    with pytest.raises(ParameterError, match="two channel maps disagree"):
        resolve_map(4, "1,2,3", table, n_inputs=3)
    assert resolve_map(4, "2,1,3", table, n_inputs=3).channels == (1, 0, 2)


def test_wiring_table_round_trip_and_errors(tmp_path):
    m = ChannelMap.from_labels("7,2,9,4,1,6", 10, pressure_gain=(1, 0.5, 1, -1, 1, 1))
    p = tmp_path / "w.toml"
    p.write_text('model = "extensa"\n\n' + m.toml())
    t = load_wiring(p)
    assert t.bind(10) == m
    with pytest.raises(ParameterError, match="driver_channels = 10, but the driver has 16"):
        t.bind(16)
    for body, msg in [("[wiring]\nchannel_map = [1, 1]\n", "gives driver channel 1 to two bellows"),
                      ("[wiring]\nchannel_map = [1, 2]\nwires = 3\n", r"unknown key \[wiring\].wires"),
                      ("[wiring]\ndriver_channels = 4\n", "needs channel_map"),
                      ("[wiring]\nchannel_map = [1, 2.5]\n", "must be a list of integers"),
                      ("[wiring]\nchannel_map = [1, 2]\npressure_gain = [1, 0]\n", "finite and non-zero"),
                      ("[wiring]\nchannel_map = [1, 2, 3]\ndriver_channels = 2\n", "must be an integer >= 3")]:
        p.write_text(body)
        with pytest.raises(FileFormatError, match=msg):
            load_wiring(p)
    p.write_text("[params]\narea = 2.9e-3\n")
    assert load_wiring(p) is None


def test_parameter_file_with_only_a_wiring_table_loads(tmp_path):
    from softctl.models.extensa import BellowsArmParams
    from softctl.params import load_params

    p = tmp_path / "w.toml"
    p.write_text("[wiring]\nchannel_map = [1, 2, 3, 4, 5, 6]\n")
    assert load_params(p, BellowsArmParams(), "extensa") == BellowsArmParams()
    p.write_text("model = 'extensa'\n")
    with pytest.raises(FileFormatError, match=r"missing \[params\] table"):
        load_params(p, BellowsArmParams(), "extensa")


# -- the plant applying it ----------------------------------------------------------------

WIRED = {"channels": "8", "wiring": "3,4,1,2,6,5", "channel_map": "3,4,1,2,6,5",
         "pressure_noise": "0", "pressure_resolution": "0"}


def test_plant_sends_each_bellows_to_its_channel_and_holds_the_rest_vented():
    # the sim rig rejects unknown options, so building it proves channel_map never reached it
    plant = build_plant("sim", WIRED, rate=100, safety=SafetyConfig(thread=False))
    rig = plant.safe.inner
    assert plant.n_channels == 6 and plant.driver_channels == 8 and rig.n_channels == 8
    np.testing.assert_array_equal(plant.safe.limits[0][6:], 0)
    np.testing.assert_array_equal(plant.safe.limits[1][6:], 0)
    np.testing.assert_array_equal(plant.limits[1], 200e3)
    u = np.array([10e3, 20e3, 30e3, 40e3, 50e3, 60e3])
    with plant:
        for _ in range(100):
            y = plant.make_step(u)
        # the rig's bellows i (fed by its hidden wiring) got command i; spare channels stayed at 0
        np.testing.assert_allclose(rig.true_pressures, u, rtol=1e-3)
        np.testing.assert_allclose(rig.channel_pressures, [30e3, 40e3, 10e3, 20e3, 60e3, 50e3, 0, 0], rtol=1e-3)
        assert rig.channel_pressures[6:].tolist() == [0.0, 0.0]
        np.testing.assert_allclose(y.pressures, rig.true_pressures)
        np.testing.assert_allclose(plant.last_command, u)
        assert plant.safe.last_command.shape == (8,) and plant.safe.clamp_counts.shape == (8,)
        with pytest.raises(ShapeError, match="the arm has 6 bellows"):
            plant.write(np.zeros(8))
        # nothing a caller does reaches a spare channel: the safety layer clamps it to 0
        plant.safe.write(np.full(8, 5e3))
        assert plant.safe.last_command[6:].tolist() == [0.0, 0.0] and plant.safe.clamp_counts[6:].tolist() == [1, 1]


def test_wrong_wiring_is_what_identity_would_send():
    """The same command without the map pressurises the wrong bellows (the map matters)."""
    plant = build_plant("sim", {"channels": "6", "wiring": "3,4,1,2,6,5", "pressure_noise": "0"}, rate=100,
                        safety=SafetyConfig(thread=False))
    with plant:
        for _ in range(100):
            plant.make_step(np.array([60e3, 0, 0, 0, 0, 0]))
        np.testing.assert_allclose(plant.safe.inner.true_pressures, [0, 0, 60e3, 0, 0, 0], rtol=1e-3)


def test_plant_refuses_a_wrapped_controller_that_does_not_hold_spares():
    from softctl.hardware.safety import SafeController

    rig = SimRig(channels=8)
    m = ChannelMap.from_labels("1,2,3,4,5,6", 8)
    with pytest.raises(InputError, match="unused driver channel 7 is not held at 0 Pa"):
        HardwarePlant(SafeController(rig, SafetyConfig(thread=False)), channel_map=m)
    safe = SafeController(rig, m.safety_config(SafetyConfig(thread=False), rig.limits))
    assert HardwarePlant(safe, channel_map=m).n_channels == 6


def test_log_has_bellows_and_driver_columns(tmp_path):
    plant = build_plant("sim", WIRED, ["sim-length"], rate=100, safety=SafetyConfig(thread=False))
    res = run_loop(plant, Const([40e3, 0, 0, 0, 0, 0]), steps=60, log=tmp_path / "w.csv")
    d = read_log(res.log_path)
    cols = set(d)
    assert {f"{p}_{i}" for p in ("cmd", "sent", "meas", "est_p", "true_p") for i in range(1, 7)} <= cols
    assert not any(c in cols for c in ("cmd_0", "sent_0", "meas_0", "true_p_0", "sent_7"))
    assert {f"drv_{p}_{c}" for p in ("sent", "meas") for c in range(1, 9)} <= cols
    # bellows 1 is on driver channel 3: the driver columns say so, the bellows columns in bellows order
    assert d["sent_1"][-1] == 40e3 and d["drv_sent_3"][-1] == 40e3 and d["drv_sent_1"][-1] == 0
    assert np.all(d["drv_sent_7"][np.isfinite(d["drv_sent_7"])] == 0)
    assert d["meas_1"][-1] == pytest.approx(40e3, rel=2e-2) and d["drv_meas_3"][-1] == d["meas_1"][-1]
    assert d["true_p_1"][-1] == pytest.approx(d["meas_1"][-1]) and np.all(d["drv_meas_7"] == 0)
    plain = run_loop(build_plant("sim", {}, rate=100), Const(np.zeros(6)), steps=3, log=tmp_path / "p.csv")
    assert not any(c.startswith("drv_") for c in read_log(plain.log_path))


# -- sensors that declare nothing ------------------------------------------------------------

class KeylessLength:
    """A length encoder as a third party writes it: open, close, read; no keys attribute."""

    def __init__(self, rig, noise=0.0):
        self.inner = SimLengthEncoder(rig, noise=noise)
        self.reads = 0

    def open(self):
        self.inner.open()

    def close(self):
        self.inner.close()

    def read(self):
        self.reads += 1
        return self.inner.read()


def test_keys_learned_from_a_probe_reading_and_logged_from_the_first_row(tmp_path):
    rig = SimRig()
    enc = KeylessLength(rig)
    assert not hasattr(enc, "keys")
    plant = HardwarePlant(rig, [("enc", enc)], rate=100, safety=SafetyConfig(thread=False))
    assert plant.sensor_keys() == []
    res = run_loop(plant, Const(np.full(6, 20e3)), steps=20, log=tmp_path / "k.csv")
    assert plant.sensor_keys() == ["length"] and plant.sensor_report() == {"enc": ["length"]}
    with open(res.log_path) as f:
        header = f.readline().strip().split(",")
    assert "sens_length" in header                          # a column, not buried in "extra"
    d = read_log(res.log_path)
    assert np.all(np.isfinite(d["sens_length"]))            # the first row has the probe's value
    assert enc.reads == 21                                  # probe + 20 steps: nothing read twice


def test_ekf_for_plant_uses_a_keyless_length_sensor():
    from softctl.estimation.ekf import PayloadEKF
    from softctl.models import get_model

    rig = SimRig(payload=0.9, offset_scale=0.0, rest_length_offset=0.0, seed=2)
    # 0.5 mm of noise dithers the 1 mm counts (the EKF's default encoder figures)
    plant = HardwarePlant(rig, [("enc", KeylessLength(rig, 0.5e-3))], rate=50, safety=SafetyConfig(thread=False))
    ekf = PayloadEKF.for_plant(get_model("extensa"), plant)
    assert set(ekf.config.sensors) == {"pressures", "length", "imu", "tip"}     # tip: used if x, y, z come
    run_loop(plant, Const([60e3, 0, 0, 0, 0, 0]), ekf, duration=6.0, before_start=lambda p: ekf.check_sensor_keys(
        p.sensor_keys()))
    assert ekf.stats.used["length"] > 200
    x = ekf.estimate()
    assert x.payload == pytest.approx(0.9, abs=0.25)


def test_ekf_refuses_sensor_keys_that_cannot_see_a_payload():
    from softctl.estimation.ekf import PayloadEKF
    from softctl.models import get_model

    ekf = PayloadEKF(get_model("extensa"))
    with pytest.raises(InputError, match=r"not observable with these measurements: pressures and x, y, z"):
        ekf.check_sensor_keys(["x", "y", "z"])
    with pytest.raises(InputError, match="alpha alone is not enough"):
        PayloadEKF(get_model("extensa"), ekf.config.replace(sensors=("pressures", "imu"))).check_sensor_keys(
            ["alpha"])
    ekf.check_sensor_keys(["length"])
    # a sensor without keys has reported by the time the plant is open (else the plant refused it),
    # so no keys at all means no sensor: refused
    with pytest.raises(InputError, match="pressures and no sensor values"):
        ekf.check_sensor_keys([])


def test_run_tracking_refuses_before_anything_is_sent_and_names_unused_keys():
    from softctl.control.tracking import run_tracking
    from softctl.control.trajectory import builtin
    from softctl.estimation.ekf import PayloadEKF
    from softctl.models import get_model

    arm = get_model("extensa")
    traj = builtin("figure8", arm, duration=1.0, dt=0.02)
    rig = SimRig()
    with pytest.raises(InputError, match="payload is not observable"):
        run_tracking(arm, traj, controller=rig, sensors=[],
                     estimator=lambda p: PayloadEKF.for_plant(arm, p))
    assert rig.writes == 0

    class Thermo:
        def open(self):
            pass

        def close(self):
            pass

        def read(self):
            return {"temperature": 293.0}

    notes = []
    res = run_tracking(arm, traj, sensors=[("thermo", Thermo())], notify=notes.append)
    assert res.unused_measurements == ["temperature"]
    assert len(notes) == 1 and "thermo reports temperature" in notes[0] and "sens_temperature" in notes[0]


def test_estimate_at_its_bound_is_flagged(tmp_path, capsys):
    # the rig is 1 cm shorter than the model (a hanging payload would lengthen it): the length says
    # "negative payload", the estimate sits at its bound 0 kg
    rig = tmp_path / "rig.toml"
    rig.write_text("[params]\nrest_length = 0.24\n")
    code, out, err = run(capsys, "track", "extensa", "--duration", "3", "--sensor", "sim-length",
                         "--estimate-payload", "--opt", f"params={rig}", "--opt", "offset_scale=0",
                         "--opt", "rest_length_offset=0", "--json")
    assert code == 0, err
    s = json.loads(out.splitlines()[-1])
    assert s["payload_at_bound"] is True and s["payload_estimate_kg"] == 0.0
    assert "softctl: warning: the payload estimate sat at its lower bound 0 kg" in err


# -- the CLI --------------------------------------------------------------------------------

def test_hw_check_prints_the_map_and_leaves_spares_vented(capsys):
    code, out, err = run(capsys, "hw", "check", *opts(WIRED),
                         "--json")
    assert code == 0, err
    rep = json.loads(out)
    assert rep["n_channels"] == 6 and rep["driver_channels"] == 8
    assert rep["channel_map"]["channel_map"] == [3, 4, 1, 2, 6, 5] and rep["channel_map"]["unused"] == [7, 8]
    assert rep["driver_vented_pa"][6:] == [0.0, 0.0]                  # the spares never saw pressure
    np.testing.assert_allclose(rep["sent_pa"], 10e3)
    assert rep["driver_sent_pa"] == [10e3] * 6 + [0.0, 0.0]
    assert max(abs(v) for v in rep["driver_vented_pa"]) < 500
    code, out, err = run(capsys, "hw", "check", *opts(WIRED))
    assert code == 0 and "channel map: bellows 1..6 -> driver channels 3,4,1,2,6,5 of 8; 7, 8 held vented" in out


def test_track_needs_a_map_for_a_larger_driver_and_uses_one_from_params(tmp_path, capsys):
    code, _, err = run(capsys, "track", "extensa", "--duration", "1", "--opt", "channels=8")
    assert code == 2 and "say which channel feeds which bellows" in err and err.count("\n") == 1
    p = tmp_path / "arm.toml"
    p.write_text("[wiring]\nchannel_map = [3, 4, 1, 2, 6, 5]\ndriver_channels = 8\n")
    code, out, err = run(capsys, "track", "extensa", "--duration", "3", "--opt", "channels=8",
                         "--opt", "wiring=3,4,1,2,6,5", "--params", str(p), "--sensor", "sim-length",
                         "--sensor", "sim-imu", "--json")
    assert code == 0, err
    s = json.loads(out.splitlines()[-1])
    assert s["channel_map"]["channel_map"] == [3, 4, 1, 2, 6, 5] and s["channel_map"]["source"].endswith("[wiring]")
    assert s["constraint_violations"] == 0 and s["max_tip_error_m"] < 0.2


# -- numbering as the paper -----------------------------------------------------------------

def test_paper_bellows_one_bends_the_rig_away_from_60_degrees(tmp_path):
    """ExtenSA eqs. 9-10: bellows i at 2 pi i / N, so pressure on bellows 1 of six bends toward
    60 + 180 = 240 deg; bellows 6 (on +x) toward 180 deg. Checked on the rig's hidden truth
    through the run loop's first pressure column."""
    for k, expect in ((0, 240.0), (5, 180.0), (1, 300.0)):
        u = np.zeros(6)
        u[k] = 80e3
        plant = build_plant("sim", {"offset_scale": "0", "rest_length_offset": "0"}, rate=100)
        res = run_loop(plant, Const(u), steps=100, log=tmp_path / f"b{k}.csv")
        d = read_log(res.log_path)
        assert math.degrees(d["true_beta"][-1]) == pytest.approx(expect, abs=1e-6)
        assert d[f"sent_{k + 1}"][-1] == 80e3


def test_angle_offset_reaches_the_mpc_and_the_rig(tmp_path):
    """A rig mounted turned by 0.5 rad (its parameter file): the MPC tracks it when its model
    says so (``--param angle_offset=0.5``), and misses by the rotation otherwise."""
    from softctl.cli.common import load_model
    from softctl.control.tracking import run_tracking
    from softctl.control.trajectory import builtin

    rig = tmp_path / "rig.toml"
    rig.write_text("[params]\nangle_offset = 0.5\n")
    errs = {}
    for param in ([], ["angle_offset=0.5"]):
        arm = load_model("extensa", param)
        traj = builtin("figure8", arm, duration=3.0, dt=0.02)
        res = run_tracking(arm, traj, options={"params": str(rig), "offset_scale": 0, "rest_length_offset": 0})
        errs[bool(param)] = res.settled_error(1.0)[0]
    assert errs[True] < 2e-3 < 10e-3 < errs[False]


def test_layout_parameters_through_models_param_and_files(tmp_path, capsys):
    code, out, _ = run(capsys, "models", "--json")
    rows = {r["model"]: {p["name"]: p for p in r["params"]} for r in map(json.loads, out.splitlines())}
    assert rows["extensa"]["angle_offset"]["unit"] == "rad" and rows["extensa"]["angles"]["value"] == []
    # bellows 1 of the paper at 60 deg, turned by 0.5 rad: one bellows bends the arm away from it
    code, out, err = run(capsys, "pose", "extensa", "--pressures", "150,0,0,0,0,0", "--unit", "kPa",
                         "--param", "angle_offset=0.5", "--json")
    assert code == 0, err
    assert json.loads(out)["beta"] == pytest.approx((math.radians(240) + 0.5) % (2 * math.pi), abs=1e-12)
    # an uneven but balanced build (two interleaved triangles): explicit angles, by --param and by file
    deg = [0, 120, 240, 50, 170, 290]
    angles = ",".join(repr(math.radians(a)) for a in deg)
    code, out1, err = run(capsys, "pose", "extensa", "--pressures", "0,0,0,100,0,0", "--unit", "kPa",
                          "--param", f"angles={angles}", "--json")
    assert code == 0, err
    pf = tmp_path / "layout.toml"
    pf.write_text(f"[params]\nangles = [{angles}]\n")
    code, out2, err = run(capsys, "pose", "extensa", "--pressures", "0,0,0,100,0,0", "--unit", "kPa",
                          "--params", str(pf), "--json")
    assert code == 0, err
    assert json.loads(out1) == json.loads(out2)
    assert math.degrees(json.loads(out1)["beta"]) == pytest.approx(50 + 180, abs=1e-9)
    pf.write_text("[params]\nangles = [0.0, 0.5, 1.0, 1.5, 2.0, 2.5]\n")
    code, _, err = run(capsys, "pose", "extensa", "--pressures", "0,0,0,0,0,0", "--params", str(pf))
    assert code == 2 and "not balanced" in err


def test_ekf_measurement_model_follows_the_layout():
    from softctl.estimation.ekf import PayloadEKF
    from softctl.models.extensa import BellowsArm, BellowsArmParams

    turned = BellowsArm(BellowsArmParams(angles=tuple(math.radians(a) for a in (0, 120, 240, 50, 170, 290))))
    ekf = PayloadEKF(turned)
    P = np.array([80e3, 0, 20e3, 0, 0, 40e3])
    h, _ = ekf.model_outputs(np.r_[P, 0.9])
    r = turned.raw(P[None, :], payload=0.9)
    np.testing.assert_allclose(h, [r["length"][0], *r["bend"][0]], rtol=1e-9, atol=1e-12)
    h0, _ = PayloadEKF(BellowsArm()).model_outputs(np.r_[P, 0.9])
    assert np.linalg.norm(h0[1:] - h[1:]) > 0.05
