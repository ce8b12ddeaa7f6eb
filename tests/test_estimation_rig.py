"""Sensorless load compensation on the simulated rig of softctl.hardware (hidden per-bellows
offsets, valve lag and dead time, pressure noise and quantisation, noise-free 1 mm encoder),
through the run loop: calibrate, then the paper's two loaded experiments."""
import math

import numpy as np
import pytest

from softctl.estimation.experiments import calibrate_on_sim_rig, run_mpc_on_sim_rig, run_on_sim_rig
from softctl.models.extensa import BellowsArm

PHASE, SETTLE = 12.0, 5.0


@pytest.fixture(scope="module")
def calibrated():
    cal = calibrate_on_sim_rig(seed=1, duration=60.0)
    return BellowsArm(cal.params), cal


def test_calibration_of_the_rig(calibrated):
    """The rig hides ~2 mm of length model error (per-bellows offsets); the output correction
    brings the residual down to the 1 mm quantiser's 0.29 mm."""
    _, cal = calibrated
    assert cal.names == ["stiffness"]
    from softctl.hardware.sim import SimRig

    true_mean_k = SimRig(seed=1).stiffness.mean()              # the rig's hidden per-bellows k_i
    assert cal.estimate[0] == pytest.approx(true_mean_k, abs=3 * cal.std_error[0] + 10)
    c = cal.correction
    assert c.rms_before["length"] > 1.5e-3
    assert c.rms_after["length"] < 0.32e-3
    assert c.rms_after["bx"] < math.radians(1.0)


@pytest.fixture(scope="module")
def runs(calibrated):
    model, cal = calibrated
    return {(name, comp): run_on_sim_rig(name, comp, model, cal.correction, seed=1, dither=1e-3,
                                         phase=PHASE, settle=SETTLE)
            for name in ("bending", "length") for comp in (False, True)}


@pytest.mark.parametrize("name", ["bending", "length"])
@pytest.mark.parametrize("payload", [0.51, 0.9])
def test_compensation_on_the_rig(runs, name, payload):
    off, on = runs[name, False].phase_for(payload), runs[name, True].phase_for(payload)
    assert off.rms_alpha_deg > 0.5 * payload                      # the payload's effect, eq. 19
    assert on.rms_alpha_deg < off.rms_alpha_deg / 3
    assert on.rms_tip_mm < off.rms_tip_mm * 0.7                   # tip error includes the 1 mm dither
    assert abs(on.payload_estimate - payload) < 0.15


def test_without_dither_a_static_light_payload_hides_in_one_count(calibrated):
    """The observability analysis: a noise-free 1 mm encoder at a static pose reads whole
    counts, so the estimate moves in steps of one count, q / (dl/dm) = q N k / (g cos alpha)
    (1.36 kg at alpha = pi/6 with the calibrated k). Seed 1: the 0.51 kg (0.38 mm) leaves the
    reading on the unloaded count and the estimate where it was; the 0.9 kg (0.66 mm) crosses
    into the next count and the estimate jumps by one count's worth, overshooting."""
    model, cal = calibrated
    plain = run_on_sim_rig("length", False, model, cal.correction, seed=1, phase=PHASE, settle=SETTLE)
    e0, e51, e90 = (plain.phase_for(m).payload_estimate for m in (0.0, 0.51, 0.9))
    count = 1e-3 * 6 * model.params.stiffness / (9.81 * math.cos(math.pi / 6))
    assert abs(e51 - e0) < 0.02                       # same count, same estimate
    assert e90 - e0 == pytest.approx(count, rel=0.03)   # one count up
    assert abs(e51 - 0.51) > 0.4 and e90 - 0.9 > 0.3


def test_ekf_for_plant_reads_the_rig_configuration():
    from softctl.estimation.ekf import PayloadEKF
    from softctl.hardware.plant import HardwarePlant
    from softctl.hardware.safety import SafetyConfig
    from softctl.hardware.sim import SimIMU, SimLengthEncoder, SimRig
    from softctl.loop import run_loop

    rig = SimRig(seed=2, payload=0.9, offset_scale=0.0, rest_length_offset=0.0, dead_time=0.02)
    plant = HardwarePlant(rig, [("enc", SimLengthEncoder(rig, noise=0.5e-3)), ("imu", SimIMU(rig))],
                          rate=100.0, safety=SafetyConfig(thread=False))
    ekf = PayloadEKF.for_plant(BellowsArm(), plant)
    c = ekf.config
    assert c.dt == 0.01 and c.sensors == ("pressures", "length", "imu", "tip")
    assert c.dead_time == pytest.approx(0.02) and c.tau == pytest.approx(0.1) and c.length_noise == 0.5e-3
    assert c.alpha_noise == pytest.approx(math.radians(0.5)) and c.beta_noise == 0.0
    assert c.pressure_noise == pytest.approx(math.sqrt(50 ** 2 + 100 ** 2 / 12))

    class Hold:
        def make_step(self, x):
            return np.array([90e3, 70e3, 30e3, 10e3, 30e3, 70e3])

    rows = []
    run_loop(plant, Hold(), ekf, duration=6.0, observer=rows.append)
    est = [r["est_payload"] for r in rows[-100:]]
    assert abs(np.mean(est) - 0.9) < 0.1
    assert ekf.stats.used["imu"] > 500 and ekf.stats.used["length"] > 500


@pytest.fixture(scope="module")
def mpc_runs(calibrated):
    model, cal = calibrated
    return {comp: run_mpc_on_sim_rig("length", comp, model, cal.correction, seed=1, phase=PHASE,
                                     settle=SETTLE) for comp in (False, True)}


@pytest.mark.parametrize("payload", [0.51, 0.9])
def test_mpc_with_the_estimated_payload(mpc_runs, payload):
    """The MPC (length encoder feedback, calibrated model) with the EKF's payload against the
    MPC assuming 0 kg: the paper's 325 mm / pi/6 / pi experiment with weights added."""
    off, on = mpc_runs[False].phase_for(payload), mpc_runs[True].phase_for(payload)
    assert off.rms_alpha_deg > 0.5 * payload
    assert on.rms_alpha_deg < off.rms_alpha_deg / 4
    assert on.rms_tip_mm < 0.7 * off.rms_tip_mm
    assert abs(on.payload_estimate - payload) < 0.15


def test_track_estimate_payload_cli(tmp_path, capsys):
    import csv
    import json

    from softctl.cli.main import main

    traj = tmp_path / "hold.csv"
    traj.write_text("t,alpha,beta,length\n" + "\n".join(
        f"{t:.2f},{math.pi / 6 + 0.02 * math.sin(6 * t)},{math.pi},{0.325 + 1e-3 * math.sin(12 * t)}"
        for t in np.arange(0, 8.01, 0.02)) + "\n")
    out = {}
    for flag in ([], ["--estimate-payload"]):
        log = tmp_path / f"log{len(flag)}.csv"
        argv = ["track", "extensa", "--trajectory", str(traj), "--sensor", "sim-length",
                "--opt", "payload=0.9", "--opt", "offset_scale=0", "--opt", "rest_length_offset=0",
                "--log", str(log), "--json", *flag]
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 0
        out[bool(flag)] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        header = next(csv.reader(open(log)))
        assert "est_payload" in header and "est_payload_std" in header
    assert out[True]["payload_estimate_kg"] == pytest.approx(0.9, abs=max(0.15, 3 * out[True]["payload_std_kg"]))
    assert out[True]["rms_tip_error_m"] < out[False]["rms_tip_error_m"]
    assert "payload_estimate_kg" not in out[False]
    with pytest.raises(SystemExit) as e:
        main(["track", "foldable", "--duration", "0.1", "--estimate-payload"])
    assert e.value.code == 2
    assert "--estimate-payload needs a model with a payload" in capsys.readouterr().err
