"""``softctl hw list`` and ``softctl hw check`` (in-process)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from softctl.cli.main import main


def run(capsys, *args):
    with pytest.raises(SystemExit) as ei:
        main(list(args))
    out = capsys.readouterr()
    return ei.value.code, out.out, out.err


def test_hw_list_json_one_object_per_line(capsys):
    code, out, _ = run(capsys, "hw", "list", "--json")
    assert code == 0
    rows = [json.loads(line) for line in out.splitlines()]
    assert {"sim", "sim-length", "sim-imu", "sim-tip"} <= {r["name"] for r in rows}
    assert all(set(r) == {"name", "kind", "target", "distribution", "summary", "error"} for r in rows)
    code, out, _ = run(capsys, "hw", "list", "--kind", "sensor")
    assert code == 0 and "sim-imu" in out and "controller" not in out


def test_hw_check_sim_json(capsys):
    code, out, err = run(capsys, "hw", "check", "--opt", "payload=0.51", "--opt", "seed=3",
                         "--sensor", "sim-length", "--sensor", "sim-imu", "--json")
    assert code == 0, err
    rep = json.loads(out)
    assert rep["ok"] and rep["opened"] and rep["closed"] and rep["simulated_time"]
    np.testing.assert_allclose(rep["target_pa"], 10e3)          # 10 % of 200 kPa, capped at 10 kPa
    np.testing.assert_allclose(rep["readback_pa"], 10e3, atol=500)
    np.testing.assert_allclose(rep["vented_pa"], 0, atol=500)
    # a hanging payload and 10 kPa in every bellows lengthen the arm
    assert rep["readback_sensors"]["length"] > rep["initial_sensors"]["length"]
    assert rep["safety"]["clamps"] == 0 and rep["safety"]["slew_limited"] == 6


def test_hw_check_fails_with_status_1_when_readback_is_off(capsys):
    # a 10 s valve time constant cannot reach the set-point within 0.2 s
    code, out, _ = run(capsys, "hw", "check", "--opt", "tau=10", "--settle", "0.2")
    assert code == 1 and "check FAILED" in out


@pytest.mark.parametrize("args, msg", [
    (("--controller", "nope"), "unknown controller 'nope'"),
    (("--opt", "payload"), "is not of the form KEY=VALUE"),
    (("--opt", "tau=-1"), "tau of channel 1 = -1.0 s must be finite and > 0"),
    (("--pressure", "500"), "--pressure 500 kPa is outside the limits of channel 1: [-100, 200] kPa"),
    (("--rate", "5"), "rate = 5.0 Hz is outside [50, 1000] Hz"),
    (("--sensor", "sim-nothing"), "unknown sensor 'sim-nothing'"),
    (("--safety", "watchdog=0"), "watchdog = 0 s is outside [0.01, 10] s"),
])
def test_hw_check_errors_are_one_line_exit_2(capsys, args, msg):
    code, out, err = run(capsys, "hw", "check", *args)
    assert code == 2
    assert err.startswith("softctl: error: ") and err.count("\n") == 1
    assert msg in err


def test_sensor_options_routed_by_name_and_by_key(capsys):
    from softctl.cli.hw import sensor_options
    from softctl.errors import ParameterError

    got = sensor_options(["sim-length", "sim-imu"], ["noise=0.01", "sim-length.resolution=0.002", "seed=4"])
    assert got == [("sim-length", {"noise": "0.01", "resolution": "0.002", "seed": "4"}),
                   ("sim-imu", {"noise": "0.01", "seed": "4"})]
    # the named option wins for its sensor, in either order on the command line
    for items in (["noise=0.05", "sim-length.noise=0"], ["sim-length.noise=0", "noise=0.05"]):
        assert sensor_options(["sim-length", "sim-imu"], items) == [("sim-length", {"noise": "0"}),
                                                                    ("sim-imu", {"noise": "0.05"})]
    with pytest.raises(ParameterError, match="no sensor given accepts it"):
        sensor_options(["sim-imu"], ["resolution=0.002"])
    with pytest.raises(ParameterError, match="no --sensor 'sim-tip'"):
        sensor_options(["sim-imu"], ["sim-tip.noise=0"])
    code, out, err = run(capsys, "hw", "check", "--sensor", "sim-length", "--sensor-opt",
                         "sim-length.resolution=0.01", "--json")
    rep = json.loads(out)
    assert code == 0 and round(rep["readback_sensors"]["length"] / 0.01, 6).is_integer()
