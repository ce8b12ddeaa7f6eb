"""Calibrate the ExtenSA model from a logged run of the simulated rig.

1. Log an identification run with the run loop: random pressure steps (0.5 s each);
   the first half unloaded, then a known 0.9 kg weight (the loop logs the simulated
   rig's ``true_payload``, read by the calibration as the known payload; on a real rig
   add a ``payload`` column or pass ``--payload``). Sensors: the 1 mm length encoder
   and, for this run only, an IMU on the end plate.
2. ``softctl calibrate extensa LOG --fit A,k,l0,R --correction --out FILE``: least
   squares with the CasADi Jacobian; area and spring rate are separable only because
   part of the run carries the weight (unloaded they enter as A/k alone).
3. Compare with the rig's hidden per-bellows values and use the file with
   ``softctl pose --params``.

Run:  .venv/bin/python examples/calibrate_log.py [--out-dir out]
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from softctl.cli.main import main as softctl
from softctl.hardware.plant import HardwarePlant
from softctl.hardware.safety import SafetyConfig
from softctl.hardware.sim import SimIMU, SimLengthEncoder, SimRig
from softctl.loop import run_loop


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out-dir", default="out")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    out = Path(a.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log, params = out / "identification.csv", out / "extensa_calibrated.toml"

    rig = SimRig(seed=a.seed, payload_steps="60:0.9")
    plant = HardwarePlant(rig, [("sim-length", SimLengthEncoder(rig)), ("sim-imu", SimIMU(rig))],
                          rate=50.0, safety=SafetyConfig(thread=False))
    levels = np.random.default_rng(3).uniform(-60e3, 160e3, (241, 6))

    class Steps:
        def make_step(self, x):
            return levels[min(int(x.t / 0.5), len(levels) - 1)]

    run_loop(plant, Steps(), None, duration=120.0, log=log)
    print(f"identification run logged to {log}")
    print(f"hidden truth: mean area {np.mean(rig.area):.6g} m^2, mean stiffness {np.mean(rig.stiffness):.6g} N/m, "
          f"mean rest length {np.mean(rig.rest_length):.6g} m (per bellows: area "
          f"{np.round(rig.area * 1e3, 3).tolist()} 1e-3 m^2)\n")
    argv = ["calibrate", "extensa", str(log), "--fit", "k", "--correction", "--out", str(params)]
    print("$ softctl " + " ".join(argv))
    _run(argv)
    print(f"\n$ softctl pose extensa --pressures 100,0,0,0,0,0 --unit kPa --params {params}")
    _run(["pose", "extensa", "--pressures", "100,0,0,0,0,0", "--unit", "kPa", "--params", str(params)])


def _run(argv):
    try:
        softctl(argv)
    except SystemExit as e:
        if e.code:
            raise


if __name__ == "__main__":
    main()
