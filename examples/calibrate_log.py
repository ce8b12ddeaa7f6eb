"""Calibrate the ExtenSA model on the simulated rig with the guided calibration run.

1. ``softctl calibrate run extensa --controller sim ...``: an excitation plan (random-level
   steps per bellows, then a segment with a known weight; the simulated rig hangs it
   itself through ``--loaded-opt payload=KG``) played through the safety layer, one log per
   segment, the output correction (and the spring rate jointly, when significant), held-out
   validation, and the parameter file written only if it passes.
2. Compare with the rig's hidden per-bellows values: the model error the correction removes
   at a few poses, measured against the rig's own force balance.
3. Use the file: ``softctl pose --params``, and ``softctl track --estimate-payload`` with an
   unknown weight, with and without it.

Run:  .venv/bin/python examples/calibrate_log.py [--out-dir out] [--seed 1]
"""
from __future__ import annotations


import numpy as np

from softctl.cli.common import ExampleParser
from softctl.cli.main import main as softctl


def main(argv=None):
    ap = ExampleParser(__doc__.splitlines()[0])
    ap.add_argument("--out-dir", default="out")
    ap.add_argument("--seed", type=int, default=1, help="seed of the rig (its hidden offsets and noise)")
    ap.add_argument("--payload", type=float, default=0.9, help="known weight of the plan, kg")
    a = ap.parse(argv, {"--seed": dict(lo=0), "--payload": dict(lo=0, hi=5, lo_open=True, unit="kg")})
    out = ap.out_dir(a.out_dir)
    log, params = out / "calibration.csv", out / "extensa_calibrated.toml"
    rig = ["--controller", "sim", "--opt", f"seed={a.seed}"]
    argv = ["calibrate", "run", "extensa", *rig, "--sensor", "sim-length", "--sensor", "sim-imu",
            "--known-payload", f"{a.payload:g}", "--loaded-opt", f"payload={a.payload:g}", "--log", str(log),
            "--out", str(params), "--force"]
    print("$ softctl " + " ".join(argv))
    _run(argv)

    from softctl.calibration import CalibratedBellowsArm, load_correction
    from softctl.hardware.sim import SimRig
    from softctl.models.extensa import BellowsArm, equilibrium
    from softctl.params import load_params

    truth = SimRig(seed=a.seed)
    p = load_params(params, BellowsArm.default_params(), "extensa")
    corr = load_correction(params, 6)
    calibrated = CalibratedBellowsArm(p, corr) if corr is not None else BellowsArm(p)
    poses = np.array([[0.0] * 6, [100e3, 0, 0, 0, 0, 0], [50e3, 150e3, 0, 0, 80e3, 20e3], [120e3] * 6])
    true = equilibrium(truth.base_params, poses, area=truth.area, stiffness=truth.stiffness,
                       rest_length=truth.rest_length)
    print(f"\nhidden truth: per-bellows area {np.round(truth.area * 1e3, 3).tolist()} 1e-3 m^2, spring rate "
          f"{np.round(truth.stiffness, 0).tolist()} N/m, rest length {np.round(truth.rest_length * 1e3, 1).tolist()} mm")
    print("length error at four poses, mm (nominal model / calibrated model):")
    for P, lt, ln, lc in zip(poses, true["length"], BellowsArm().raw(poses)["length"], calibrated.raw(poses)["length"]):
        print(f"  {np.round(P / 1e3).astype(int).tolist()} kPa: {1e3 * (ln - lt):+.2f} / {1e3 * (lc - lt):+.2f}")

    print(f"\n$ softctl pose extensa --pressures 100,0,0,0,0,0 --unit kPa --params {params}")
    _run(["pose", "extensa", "--pressures", "100,0,0,0,0,0", "--unit", "kPa", "--params", str(params)])
    for extra in ([], ["--params", str(params)]):
        argv = ["track", "extensa", *rig, "--sensor", "sim-length", "--opt", "payload=2", "--estimate-payload",
                "--duration", "8", *extra]
        print("\n$ softctl " + " ".join(argv))
        _run(argv)


def _run(argv):
    try:
        softctl(argv)
    except SystemExit as e:
        if e.code:
            raise


if __name__ == "__main__":
    main()
