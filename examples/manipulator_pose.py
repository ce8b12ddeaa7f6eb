"""Multi-DOF manipulator (paper 001): poses for a few pressure sets, and a plot of the backbones.

The pressure sets follow the paper's pick-and-place sequence (section 4.2): rest, gripper
closed, Ch1 of module 2, then Ch4 of module 1 as well, gripper open; plus two- and
three-channel combinations of module 1.

Run:  python examples/manipulator_pose.py [OUT]   (OUT .png, .pdf or .svg; default out/manipulator_pose.png)
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from softctl.cli.common import ExampleParser
from softctl.models.multidof import Manipulator, fit_pressure_law

KPA = 1e3


def main(out: str = "out/manipulator_pose.png") -> None:
    arm = Manipulator()
    names = arm.input_names            # m1.ch1..m1.ch4, m2.ch1..m2.ch3, gripper
    sets = {
        "rest": {},
        "gripper closed": {"gripper": 9.0},
        "m2.ch1 (paper 14c)": {"m2.ch1": 8.0, "gripper": 9.0},
        "+ m1.ch4 (paper 14d)": {"m2.ch1": 8.0, "m1.ch4": 8.0, "gripper": 9.0},
        "m1.ch1+ch2": {"m1.ch1": 9.32, "m1.ch2": 9.32},
        "m1.ch1+ch2+ch3": {"m1.ch1": 9.04, "m1.ch2": 9.04, "m1.ch3": 9.04},
    }
    P = np.zeros((len(sets), arm.n_inputs))
    for i, chans in enumerate(sets.values()):
        for name, kpa in chans.items():
            P[i, names.index(name)] = kpa * KPA
    pose = arm.evaluate(P)
    for label, rec in zip(sets, pose.as_dicts()):
        tip = ", ".join(f"{1e3 * v:7.1f}" for v in rec["tip"])
        print(f"{label:<22s} tip = [{tip}] mm   gripper {'closed' if rec['gripper_closed'] else 'open'}")
        for k, seg in enumerate(rec["segments"], 1):
            print(f"    module {k}: l = {1e3 * seg['length']:6.1f} mm  kappa = {seg['kappa']:6.2f} 1/m  "
                  f"theta = {math.degrees(seg['theta']):6.1f} deg  phi = {math.degrees(seg['phi']):6.1f} deg")

    fit = fit_pressure_law()
    print("\npressure law fitted to the published points (model vs paper):")
    print(fit.table())

    Path(out).parent.mkdir(parents=True, exist_ok=True)
    pose.plot(out, labels=list(sets))
    print(f"\nbackbones written to {out}")


if __name__ == "__main__":
    ap = ExampleParser(__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", default="out/manipulator_pose.png", help="the plot (.png, .pdf or .svg; default out/manipulator_pose.png)")
    main(ap.plot_path(ap.parse().out))
