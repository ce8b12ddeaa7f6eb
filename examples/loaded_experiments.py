"""The two loaded experiments of the ExtenSA paper (section IV-E) on the simulated rig,
with and without sensorless load compensation.

1. Calibrate: an identification run (random pressure steps, the second half with a
   known 0.9 kg weight, a lab IMU on the end plate for this run only), fitted by
   ``softctl.calibration``: the spring rate jointly with the affine output correction
   for the rig's hidden per-bellows offsets.
2. Run each experiment twice on the rig (pressures + 1 mm length encoder only, no IMU;
   weights of 0.51 kg and 0.9 kg hung at 20 s and 40 s, unknown to the controller),
   for each of two controllers: the open-loop model inverse, and the MPC (RTI, with the
   length encoder as its feedback sensor) -- once assuming 0 kg, once with the EKF's
   payload estimate (exact loaded equilibrium, eq. 19). Both use the calibrated model.
3. Print the bending-angle and tip errors per payload and write the plots.

The rig's encoder has no noise by default, so a static length is always read as the
same count and a light payload can hide inside one count (see
``softctl.estimation.observability``: 0.70-0.80 kg undithered vs 0.15-0.16 kg with
0.5 mm of noise). The controller therefore adds a 1 mm, 2 Hz length dither
(``--dither``); ``--dither 0`` shows what happens without it.

Run:  .venv/bin/python examples/loaded_experiments.py [--controller inverse|mpc|both] [--out-dir out]
"""
from __future__ import annotations

import time

from softctl.cli.common import ExampleParser
from softctl.estimation.experiments import (calibrate_on_sim_rig, plot_runs, run_mpc_on_sim_rig,
                                            run_on_sim_rig)
from softctl.models.extensa import BellowsArm
from softctl.progress import Progress


#: the experiments as the README table names them
EXPERIMENTS = {"bending": "sinusoidal bending 30 +- 15 deg, l = 350 mm, beta = pi",
               "length": "l = 325 mm, alpha = pi/6, beta = pi"}


def main(argv=None):
    ap = ExampleParser(__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1, help="seed of the rig (its hidden offsets and noise)")
    ap.add_argument("--dither", type=float, default=1e-3, help="length dither amplitude, m (0: off)")
    ap.add_argument("--encoder-noise", type=float, default=0.0, help="encoder noise std before 1 mm steps, m")
    ap.add_argument("--phase", type=float, default=20.0, help="seconds per payload phase")
    ap.add_argument("--controller", default="both", choices=["inverse", "mpc", "both"])
    ap.add_argument("--out-dir", default="out", help="plots: loaded_experiments_<controller>.png")
    # sizes checked before the calibration starts: a phase of 6 s .. 1 h (a run is 3 phases)
    a = ap.parse(argv, {"--seed": dict(lo=0), "--dither": dict(lo=0, hi=0.05, unit="m"),
                        "--encoder-noise": dict(lo=0, hi=0.05, unit="m"), "--phase": dict(lo=6, hi=3600, unit="s")})
    out = ap.out_dir(a.out_dir)                # before the calibration: a folder it cannot write is refused first

    t0 = time.perf_counter()
    cal = calibrate_on_sim_rig(seed=a.seed, encoder_noise=a.encoder_noise)
    print(f"calibration ({cal.samples} samples, known 0.9 kg in the second half, lab IMU): "
          f"stiffness {cal.estimate[0]:.5g} +- {cal.std_error[0]:.2g} N/m + affine output correction")
    c = cal.correction
    print(f"  output correction: length residual {1e3 * c.rms_before['length']:.2f} -> "
          f"{1e3 * c.rms_after['length']:.2f} mm, bend residual "
          f"{57.2958 * c.rms_before['bx']:.2f} -> {57.2958 * c.rms_after['bx']:.2f} deg")
    model = BellowsArm(cal.params)
    kinds = ["inverse", "mpc"] if a.controller == "both" else [a.controller]
    table = []
    bar = Progress("loaded experiments", 4 * len(kinds), "runs")     # on stderr, only on a terminal
    for kind in kinds:
        runs = []
        for name in ("bending", "length"):
            for comp in (False, True):
                if kind == "inverse":
                    runs.append(run_on_sim_rig(name, comp, model, c, seed=a.seed, encoder_noise=a.encoder_noise,
                                               dither=a.dither, phase=a.phase))
                else:
                    runs.append(run_mpc_on_sim_rig(name, comp, model, c, seed=a.seed,
                                                   encoder_noise=a.encoder_noise, dither=a.dither,
                                                   phase=a.phase))
                bar(bar.done + 1)
        bar.close()
        label = "open-loop model inverse" if kind == "inverse" else "MPC (RTI, length feedback)"
        print(f"\n{label}; sensors: pressures + length encoder (1 mm, noise {a.encoder_noise * 1e3:g} mm), "
              f"dither {a.dither * 1e3:g} mm; rms errors after {runs[0].settle:g} s in each phase")
        print(f"{'experiment':<10} {'payload':>7} | {'bending error, deg':>22} | {'tip error, mm':>19} | "
              f"{'EKF payload, kg':>16}")
        print(f"{'':<10} {'kg':>7} | {'without':>10} {'with':>11} | {'without':>9} {'with':>9} | "
              f"{'mean':>7} {'2 sigma':>8}")
        for name in ("bending", "length"):
            off = next(r for r in runs if r.name == name and not r.compensate)
            on = next(r for r in runs if r.name == name and r.compensate)
            for m in (0.0, 0.51, 0.9):
                p0, p1 = off.phase_for(m), on.phase_for(m)
                if m:
                    first = not any(r[0] == kind for r in table)
                    table.append((kind, "" if not first else ("model inverse" if kind == "inverse" else "MPC"),
                                  EXPERIMENTS[name] if m == 0.51 else "", m, p0, p1))
                print(f"{name:<10} {m:>7.2f} | {p0.rms_alpha_deg:>10.3f} {p1.rms_alpha_deg:>11.3f} | "
                      f"{p0.rms_tip_mm:>9.2f} {p1.rms_tip_mm:>9.2f} | {p1.payload_estimate:>7.3f} "
                      f"{2 * p1.payload_std:>8.3f}")
        path = out / f"loaded_experiments_{kind}.png"
        plot_runs(runs, path, title=f"ExtenSA loaded experiments on the simulated rig (seed {a.seed}): {label}, "
                                    f"payload 0 kg assumed vs EKF estimate (pressures + length encoder)")
        print(f"plot written to {path}")
    print("\nREADME table (section \"Sensorless load compensation: the paper's loaded experiments\"):\n")
    print("| controller | experiment | payload | bending error, deg: without / with | tip error, mm: without / with "
          "| EKF estimate, kg (2 sigma) |")
    print("|---|---|---|---|---|---|")
    for _, label, experiment, m, p0, p1 in table:
        print(f"| {label} | {experiment} | {m:g} kg | {p0.rms_alpha_deg:.3f} / {p1.rms_alpha_deg:.3f} | "
              f"{p0.rms_tip_mm:.2f} / {p1.rms_tip_mm:.2f} | {p1.payload_estimate:.3f} ({2 * p1.payload_std:.3f}) |")
    print(f"\n({time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
